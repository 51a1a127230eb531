//! What a batch job shows: plain progress lines when stdout is not a terminal, TensorBoard
//! event files, `--print-config`, and the deprecated `--steps` names with their notice.
use std::path::{Path, PathBuf};

use mopo_rex::io::tensorboard::read_events;
use predicates::prelude::PredicateBooleanExt;
use predicates::str::contains;

use crate::util::{bin, random_dataset};

/// The one event file in `dir`, and every (tag, step, value) in it.
fn scalars(dir: &Path) -> (PathBuf, Vec<(String, i64, f32)>) {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_str().unwrap().to_string();
    assert!(name.starts_with("events.out.tfevents."), "{name}");
    let ev = read_events(&files[0]).unwrap();
    assert_eq!(ev[0].file_version.as_deref(), Some("brain.Event:2"));
    let mut out = Vec::new();
    for e in &ev {
        for (t, v) in &e.scalars {
            out.push((t.clone(), e.step, *v));
        }
    }
    (files[0].clone(), out)
}

fn tags(s: &[(String, i64, f32)]) -> Vec<&str> {
    let mut t: Vec<&str> = s.iter().map(|(t, _, _)| t.as_str()).collect();
    t.sort();
    t.dedup();
    t
}

#[test]
fn train_demo_logs_plain_lines_and_tensorboard_scalars() {
    let dir = tempfile::tempdir().unwrap();
    let tb = dir.path().join("tb");
    let out = bin()
        .args(["train-demo", "--env-steps", "1000", "--snapshots", "500"])
        .args(["--seed", "1", "--threads", "1", "--out"])
        .arg(dir.path().join("run"))
        .arg("--tensorboard")
        .arg(&tb)
        .args([
            "--set",
            "sac.hidden=[16, 16]",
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
            "train.eval_episodes=1",
            "--set",
            "train.log_every=250",
        ])
        .assert()
        .success()
        .get_output()
        .stdout
        .clone();
    let log = String::from_utf8(out).unwrap();
    // One line every 50 steps (a twentieth), the snapshot and the checkpoints between them.
    assert!(log.contains("train-demo step 100/1000 (10.0%) "), "{log}");
    assert!(log.contains(" steps/s elapsed "), "{log}");
    assert!(log.contains("snapshot 500: eval return"), "{log}");
    assert!(log.contains("train-demo checkpoint at step 500"), "{log}");
    assert!(log.contains("train-demo step 1000/1000 (100.0%)"), "{log}");
    assert!(log.contains("train-demo: completed 1000 steps"), "{log}");
    let (_, s) = scalars(&tb);
    let t = tags(&s);
    for want in [
        "charts/SPS",
        "charts/episodic_return",
        "charts/eval_return",
        "charts/q_mean",
        "losses/actor_loss",
        "losses/alpha",
        "losses/alpha_loss",
        "losses/qf_loss",
    ] {
        assert!(t.contains(&want), "{want} missing from {t:?}");
    }
    // One row per log_every, as metrics.csv; no loss before the warm-up ends.
    let steps: Vec<i64> = s
        .iter()
        .filter(|(t, _, _)| t == "charts/SPS")
        .map(|x| x.1)
        .collect();
    assert_eq!(steps, [250, 500, 750, 1000]);
    assert!(
        !s.iter()
            .any(|(t, st, _)| t == "losses/qf_loss" && *st == 250),
        "{s:?}"
    );
    let evals: Vec<i64> = s
        .iter()
        .filter(|(t, _, _)| t == "charts/eval_return")
        .map(|x| x.1)
        .collect();
    assert_eq!(evals, [500, 1000]);
}

#[test]
fn train_model_and_policy_log_phases_checkpoints_and_scalars() {
    let dir = tempfile::tempdir().unwrap();
    let a = random_dataset(dir.path(), "a.h5", 2, 100, 1);
    let m = dir.path().join("m");
    let tb = dir.path().join("tb-model");
    let out = bin()
        .args(["train-model", "--data"])
        .arg(&a)
        .arg("--out")
        .arg(&m)
        .arg("--tensorboard")
        .arg(&tb)
        .args(["--objective", "erm", "--max-epochs", "3"])
        .args(["--set", "ensemble.hidden=[16, 16]"])
        .args(["--set", "ensemble.weight_decay=[0.0, 0.0, 0.0]"])
        .args(["--set", "train.checkpoint_every=2"])
        .assert()
        .success()
        .get_output()
        .stdout
        .clone();
    let log = String::from_utf8(out).unwrap();
    assert!(
        log.contains("train-model: phase 1 (maximum likelihood"),
        "{log}"
    );
    assert!(log.contains("train-model checkpoint at epoch 2"), "{log}");
    assert!(log.contains("train-model epoch "), "{log}");
    assert!(log.contains(" epochs/s elapsed "), "{log}");
    let (_, s) = scalars(&tb);
    let t = tags(&s);
    for want in [
        "charts/holdout_mse",
        "losses/sum_risks",
        "losses/train_loss",
        "losses/var_risks",
    ] {
        assert!(t.contains(&want), "{want} missing from {t:?}");
    }
    assert!(t.iter().any(|t| t.starts_with("losses/risk_")), "{t:?}");

    let tb = dir.path().join("tb-policy");
    let out = bin()
        .args(["train-policy", "--model"])
        .arg(&m)
        .arg("--data")
        .arg(&a)
        .arg("--out")
        .arg(dir.path().join("p"))
        .arg("--tensorboard")
        .arg(&tb)
        .args(["--updates", "400", "--horizon", "2"])
        .args([
            "--set",
            "mopo.rollout_batch=100",
            "--set",
            "mopo.epoch_length=200",
        ])
        .args(["--set", "sac.hidden=[16, 16]", "--set", "sac.batch_size=32"])
        .args([
            "--set",
            "mopo.eval_episodes=1",
            "--set",
            "mopo.max_episode_steps=20",
        ])
        .args(["--set", "mopo.error_samples=5"])
        .args(["--set", "mopo.checkpoint_every_epochs=1"])
        .assert()
        .success()
        .stderr(contains("note:").not())
        .get_output()
        .stdout
        .clone();
    let log = String::from_utf8(out).unwrap();
    assert!(
        log.contains("train-policy: λ = 1, h = 2, updates 0..400"),
        "{log}"
    );
    assert!(log.contains("train-policy step 200/400 (50.0%) "), "{log}");
    assert!(log.contains(" updates/s elapsed "), "{log}");
    assert!(log.contains(" eval "), "{log}");
    assert!(
        log.contains("train-policy checkpoint at step 400 (epoch 2)"),
        "{log}"
    );
    let (_, s) = scalars(&tb);
    let t = tags(&s);
    for want in [
        "charts/SPS",
        "charts/eval_return",
        "charts/model_reward_mean",
        "charts/penalty_mean",
        "charts/q_mean",
        "losses/actor_loss",
        "losses/alpha",
        "losses/qf_loss",
    ] {
        assert!(t.contains(&want), "{want} missing from {t:?}");
    }
    let steps: Vec<i64> = s
        .iter()
        .filter(|(t, _, _)| t == "charts/penalty_mean")
        .map(|x| x.1)
        .collect();
    assert_eq!(steps, [200, 400]);
}

#[test]
fn print_config_prints_the_resolved_toml_and_does_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .current_dir(dir.path())
        .args(["train-demo", "--print-config", "--env-steps", "5000"])
        .args([
            "--snapshots",
            "5000",
            "--flavour",
            "d3rlpy",
            "--warmup-steps",
            "77",
        ])
        .assert()
        .success()
        .get_output()
        .stdout
        .clone();
    let c: mopo_rex::policy::online::DemoConfig =
        toml::from_str(&String::from_utf8(out).unwrap()).unwrap();
    assert_eq!(
        (c.train.steps, c.train.warmup_steps, c.train.snapshots),
        (5000, 77, vec![5000])
    );
    assert_eq!(c.train.flavour, mopo_rex::policy::sac::Flavour::D3rlpy);

    let out = bin()
        .current_dir(dir.path())
        .args(["train-policy", "--print-config", "--updates", "150"])
        .args(["--set", "mopo.epoch_length=100", "--lambda", "0.5"])
        .assert()
        .success()
        .stderr(contains("150 rounded up to 200"))
        .get_output()
        .stdout
        .clone();
    let c: mopo_rex::policy::mopo::PolicyConfig =
        toml::from_str(&String::from_utf8(out).unwrap()).unwrap();
    assert_eq!((c.mopo.steps, c.mopo.lambda), (200, 0.5));

    let out = bin()
        .current_dir(dir.path())
        .args([
            "train-model",
            "--print-config",
            "--beta",
            "2.5",
            "--seed",
            "9",
        ])
        .assert()
        .success()
        .get_output()
        .stdout
        .clone();
    let c: mopo_rex::dynamics::ModelConfig =
        toml::from_str(&String::from_utf8(out).unwrap()).unwrap();
    assert_eq!((c.rex.beta, c.train.seed), (2.5, 9));
    // Nothing was written, and a bad value is still refused.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    bin()
        .args(["train-model", "--print-config", "--beta=-1"])
        .assert()
        .failure()
        .stderr(contains("rex.beta"));
}

#[test]
fn the_old_steps_flags_still_work_with_a_notice() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .current_dir(dir.path())
        .args([
            "train-demo",
            "--print-config",
            "--steps",
            "2000",
            "--snapshots",
            "10",
            "--warmup-steps",
            "500",
        ])
        .assert()
        .success()
        .stderr(contains(
            "note: --steps is now --env-steps; the old name goes in the next release",
        ))
        .get_output()
        .stdout
        .clone();
    assert!(String::from_utf8(out).unwrap().contains("steps = 2000"));
    bin()
        .args(["train-policy", "--print-config", "--steps", "3000"])
        .assert()
        .success()
        .stdout(contains("steps = 3000"))
        .stderr(contains(
            "note: --steps is now --updates; the old name goes in the next release",
        ));
    // The deprecated and the current name together are a usage error.
    bin()
        .args([
            "train-policy",
            "--print-config",
            "--steps",
            "3000",
            "--updates",
            "2000",
        ])
        .assert()
        .code(2);
    // The deprecated names stay out of --help; the defaults are in it.
    bin()
        .args(["train-policy", "--help"])
        .assert()
        .success()
        .stdout(contains("--updates"))
        .stdout(contains("--steps ").not())
        .stdout(contains("[default: 500000]"))
        .stdout(contains("--threads <THREADS>"));
    bin()
        .args(["train-demo", "--help"])
        .assert()
        .success()
        .stdout(contains("--env-steps"))
        .stdout(contains("[default: 1000000]"))
        .stdout(contains("--threads"));
    bin()
        .args(["eval", "policies", "--help"])
        .assert()
        .success()
        .stdout(contains("--steps-per-episode <STEPS_PER_EPISODE>"))
        .stdout(contains("[default: 1000]"));
}
