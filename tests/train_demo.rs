//! train-demo through the real binary, at tiny sizes: resume, snapshots, divergence, collect.
use std::path::Path;

use mopo_rex::data::hdf5_io;
use mopo_rex::io::store::StoreReader;
use mopo_rex::policy::snapshot::PolicySnapshot;
use mopo_rex::run::RunInfo;
use predicates::str::contains;

use crate::util::bin;

const TINY: &[&str] = &[
    "--set",
    "sac.hidden=[32, 32]",
    "--set",
    "sac.batch_size=32",
    "--set",
    "train.warmup_steps=300",
    "--set",
    "train.max_episode_steps=250",
    "--set",
    "train.checkpoint_every=500",
    "--set",
    "train.eval_every=500",
    "--set",
    "train.eval_episodes=2",
    "--set",
    "train.log_every=250",
];

fn demo(out: &Path, steps: u64, extra: &[&str]) {
    bin()
        .args([
            "train-demo",
            "--steps",
            &steps.to_string(),
            "--snapshots",
            "500",
            "--seed",
            "3",
            "--out",
        ])
        .arg(out)
        .args(TINY)
        .args(extra)
        .assert()
        .success();
}

fn params(p: &Path, key: &str) -> Vec<f32> {
    StoreReader::open(p).unwrap().f32(key, None).unwrap()
}

/// Metrics without the wall-clock columns.
fn metrics(dir: &Path) -> Vec<Vec<String>> {
    let mut r = csv::Reader::from_path(dir.join("metrics.csv")).unwrap();
    let h = r.headers().unwrap().clone();
    let keep: Vec<usize> = (0..h.len())
        .filter(|&i| !["updates_per_s", "env_steps_per_s", "wall_s"].contains(&&h[i]))
        .collect();
    r.records()
        .map(|rec| {
            keep.iter()
                .map(|&i| rec.as_ref().unwrap()[i].to_string())
                .collect()
        })
        .collect()
}

#[test]
fn resumed_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    demo(&a, 1500, &[]);
    demo(&b, 1000, &[]);
    bin()
        .args(["train-demo", "--steps", "1500", "--resume"])
        .arg(&b)
        .assert()
        .success();
    for key in ["sac/actor", "sac/critic", "sac/target"] {
        assert_eq!(
            params(&a.join("checkpoint.h5"), key),
            params(&b.join("checkpoint.h5"), key),
            "{key}"
        );
    }
    assert_eq!(
        params(&a.join("policy.h5"), "actor/params"),
        params(&b.join("policy.h5"), "actor/params")
    );
    assert_eq!(metrics(&a), metrics(&b));
    assert_eq!(metrics(&a).len(), 6);
    // The final policy carries its last evaluation (step 1500), also after a resume.
    let last = mopo_rex::policy::snapshot::last_eval(&a.join("metrics.csv")).unwrap();
    for d in [&a, &b] {
        let m = PolicySnapshot::load(d).unwrap().meta;
        assert_eq!((m.eval_return_mean, m.eval_return_std), last);
        assert!(d.join("policy.safetensors").exists());
    }
    assert_ne!(last.0, 0.0);
    let info = RunInfo::read(&b).unwrap();
    assert_eq!((info.status.as_str(), info.step), ("completed", 1500));
    // A second start into the same directory is refused rather than overwriting it.
    bin()
        .args(["train-demo", "--steps", "10", "--snapshots", "10"])
        .args(["--set", "train.warmup_steps=5", "--out"])
        .arg(&a)
        .assert()
        .failure()
        .stderr(contains("--resume"));
}

#[test]
fn snapshots_load_and_collect_writes_their_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    demo(&run, 500, &["--flavour", "delayed"]);
    let snap_dir = run.join("snapshots/500");
    let snap = PolicySnapshot::load(&snap_dir).unwrap();
    assert_eq!(snap.meta.training_steps, 500);
    assert_eq!(snap.meta.flavour, "delayed");
    // Save → load → identical deterministic actions.
    let again_dir = dir.path().join("again");
    std::fs::create_dir_all(&again_dir).unwrap();
    snap.save(&again_dir).unwrap();
    let again = PolicySnapshot::load(&again_dir).unwrap();
    let obs: Vec<f32> = (0..17 * 5).map(|i| (i as f32 * 0.1).sin()).collect();
    assert_eq!(
        snap.actor.act_deterministic_batch(&obs, 5),
        again.actor.act_deterministic_batch(&obs, 5)
    );

    let out = dir.path().join("demo.h5");
    bin()
        .args(["collect", "--policy"])
        .arg(&snap_dir)
        .args([
            "--episodes",
            "2",
            "--steps-per-episode",
            "50",
            "--seed",
            "9",
            "--domain",
            "4",
            "--out",
        ])
        .arg(&out)
        .assert()
        .success();
    let ds = hdf5_io::read(&out).unwrap();
    assert_eq!(ds.len(), 100);
    assert_eq!(ds.domain_ids(), vec![4]);
    let m = &ds.metadata;
    assert_eq!(
        (m.algorithm.as_str(), m.flavour.as_str(), m.training_steps),
        ("SAC", "delayed", 500)
    );
    assert_eq!(m.demonstrator, "sac-delayed-s3-500");
    assert_eq!(ds.domain_name(4), "sac-delayed-s3-500");
    assert!(!m.deterministic);
    bin().args(["data", "verify"]).arg(&out).assert().success();
}

#[test]
fn divergence_is_recorded_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("div");
    bin()
        .args([
            "train-demo",
            "--steps",
            "1000",
            "--snapshots",
            "1000",
            "--out",
        ])
        .arg(&run)
        .args(TINY)
        .args(["--set", "train.max_abs_q=1e-6"])
        .assert()
        .success()
        .stdout(contains("diverged at step 301"));
    let info = RunInfo::read(&run).unwrap();
    assert_eq!((info.status.as_str(), info.step), ("diverged", 301));
    assert!(info.message.contains("max_abs_q"));
    assert!(!run.join("checkpoint.h5").exists());
}
