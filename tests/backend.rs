//! `--backend`: burn and the native core train the same model file, and each evaluates the
//! other's; a build without burn says how to get it.
use crate::util::bin;

#[cfg(not(feature = "burn"))]
#[test]
fn backend_burn_asks_for_a_rebuild_with_the_feature() {
    use predicates::prelude::PredicateBooleanExt;
    use predicates::str::contains;

    let dir = tempfile::tempdir().unwrap();
    bin()
        .args([
            "train-model",
            "--data",
            "missing.h5",
            "--backend",
            "burn",
            "--out",
        ])
        .arg(dir.path().join("m"))
        .assert()
        .failure()
        .stderr(contains("--backend burn").and(contains("--features burn")));
    bin()
        .args(["bench", "ensemble", "--backend", "burn", "--steps", "1"])
        .assert()
        .failure()
        .stderr(contains("--features burn"));
    bin()
        .args(["train-policy", "--print-config", "--backend", "burn"])
        .assert()
        .failure()
        .stderr(contains("--backend burn").and(contains("--features burn")));
    bin()
        .args([
            "train-policy",
            "--print-config",
            "--set",
            "sac.backend=\"burn\"",
        ])
        .assert()
        .failure()
        .stderr(contains("sac.backend").and(contains("--features burn")));
    bin()
        .args(["bench", "sac", "--backend", "burn", "--updates", "1"])
        .assert()
        .failure()
        .stderr(contains("--features burn"));
}

/// `--backend burn` reaches SAC's config and its bench (the gradients' agreement with the
/// native ones is tested in src/policy/burn_sac.rs).
#[cfg(feature = "burn")]
#[test]
fn train_policy_and_bench_sac_take_the_burn_backend() {
    use predicates::str::contains;

    bin()
        .args(["train-policy", "--print-config", "--backend", "burn"])
        .assert()
        .success()
        .stdout(contains("backend = \"burn\""));
    bin()
        .args([
            "bench",
            "sac",
            "--backend",
            "burn",
            "--updates",
            "3",
            "--warmup",
            "1",
        ])
        .assert()
        .success()
        .stdout(contains("SAC update (batch 256, burn)"));
}

#[cfg(feature = "burn")]
#[test]
fn a_burn_trained_model_matches_the_native_one_and_each_evaluates_with_the_other() {
    use mopo_rex::dynamics::GaussianEnsemble;
    use mopo_rex::dynamics::burn_ensemble::{BurnEnsemble, infer_device};
    use mopo_rex::rng::Rng;

    let dir = tempfile::tempdir().unwrap();
    let data = crate::util::random_dataset(dir.path(), "d.h5", 2, 150, 1);
    let train = |backend: &str| {
        let out = dir.path().join(backend);
        bin()
            .args(["train-model", "--max-epochs", "3", "--seed", "3"])
            .args(["--set", "ensemble.hidden=[16, 16]"])
            .args(["--set", "ensemble.weight_decay=[1e-4, 1e-4, 1e-4]"])
            .args(["--backend", backend, "--data"])
            .arg(&data)
            .arg("--out")
            .arg(&out)
            .assert()
            .success();
        GaussianEnsemble::load(&out.join("model.h5")).unwrap()
    };
    let (native, burn) = (train("native"), train("burn"));
    // The same start and bootstrap, a few Adam steps apart only in float rounding (the
    // per-step agreement is tested in src/dynamics/burn_ensemble.rs).
    let scale = native.net.params.iter().fold(0.0f32, |a, p| a.max(p.abs()));
    let worst = native
        .net
        .params
        .iter()
        .zip(&burn.net.params)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-4 * scale, "max |Δparam| {worst}, scale {scale}");
    assert_eq!(native.elites, burn.elites);

    // The burn-trained file through the native forward pass and the native-trained one
    // through burn's.
    let mut rng = Rng::new(2);
    let b = 50;
    let obs: Vec<f32> = (0..b * 17).map(|_| rng.normal() as f32).collect();
    let act: Vec<f32> = (0..b * 6)
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    for m in [&native, &burn] {
        let (mn, lvn) = m.predict(&obs, &act, b);
        let be = BurnEnsemble::from_native(m, &infer_device());
        let (mb, lvb) = be.predict(m, &obs, &act, b, 64);
        for (x, y) in mn.iter().chain(&lvn).zip(mb.iter().chain(&lvb)) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "{x} vs {y}");
        }
    }
    // And the CLI's model evaluation reads the burn-trained run directory.
    bin()
        .args(["eval", "models", "--models"])
        .arg(dir.path().join("burn"))
        .arg("--datasets")
        .arg(&data)
        .arg("--out")
        .arg(dir.path().join("eval"))
        .assert()
        .success();
}

#[test]
fn an_unavailable_burn_device_is_named_with_what_to_do() {
    for (device, wanted) in [
        ("tpu", "expected flex, wgpu or cuda"),
        ("cuda", "burn-wgpu"),
    ] {
        let out = bin()
            .args(["bench", "env", "--steps", "10", "--repeats", "1"])
            .env("MOPO_REX_BURN_DEVICE", device)
            .assert()
            .failure();
        let err = String::from_utf8_lossy(&out.get_output().stderr).into_owned();
        assert!(err.contains(wanted), "{err}");
    }
}
