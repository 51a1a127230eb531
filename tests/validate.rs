//! Bad config values fail before any work starts: exit 1, the key named, nothing written.
use predicates::str::contains;

use crate::util::bin;

const CI: &str = include_str!("../configs/ci.toml");

#[test]
fn train_commands_reject_bad_values_before_creating_their_run_directory() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The data need not exist: validation comes before anything is read or written.
    let cases: [(&[&str], &str); 6] = [
        (
            &[
                "train-model",
                "--data",
                "missing.h5",
                "--set",
                "train.batch_size=0",
            ],
            "`train.batch_size` = 0: must be ≥ 1",
        ),
        (
            &[
                "train-model",
                "--data",
                "missing.h5",
                "--set",
                "ensemble.hidden=[]",
            ],
            "`ensemble.hidden` = []",
        ),
        (
            &["train-model", "--data", "missing.h5", "--beta=-1"],
            "`rex.beta` = -1: must be ≥ 0",
        ),
        (
            &["train-policy", "--model", "m", "--data", "missing.h5"],
            "`mopo.real_ratio` = 2: must be in [0, 1]",
        ),
        (
            &["train-demo", "--steps", "1000", "--snapshots", "500,2000"],
            "`train.snapshots[1]` = 2000: must be in [1, 1000]",
        ),
        (
            &["train-demo", "--set", "train.replay_size=0"],
            "`train.replay_size` = 0",
        ),
    ];
    for (i, (args, want)) in cases.iter().enumerate() {
        let out = d.join(format!("run{i}"));
        let mut c = bin();
        c.current_dir(d).args(*args).arg("--out").arg(&out);
        if args[0] == "train-policy" {
            c.args(["--set", "mopo.real_ratio=2"]);
        }
        c.assert().code(1).stderr(contains(*want));
        assert!(!out.exists(), "{args:?} created {}", out.display());
    }
}

/// Every command that takes `--threads` refuses 0 (a usage error, exit 2) before it writes
/// anything, rather than running on one thread without a word.
#[test]
fn every_threads_flag_refuses_zero() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cases: [&[&str]; 12] = [
        &["train-demo"],
        &["collect", "--policy", "random", "--episodes", "1"],
        &["train-model", "--data", "missing.h5"],
        &["select-beta", "--data", "missing.h5"],
        &["train-policy", "--model", "m", "--data", "missing.h5"],
        &["pipeline", "--dry-run"],
        &["data", "verify", "missing.h5"],
        &["bench", "sac"],
        &["bench", "ensemble"],
        &["bench", "mopo-epoch"],
        &["bench", "fma"],
        &["train-model", "--data", "missing.h5", "--threads", "two"],
    ];
    for (i, args) in cases.iter().enumerate() {
        let out = d.join(format!("run{i}"));
        let mut c = bin();
        c.current_dir(d).args(*args);
        if !args.contains(&"two") {
            c.args(["--threads", "0"]);
        }
        if !matches!(args[0], "bench" | "data" | "pipeline") {
            c.arg("--out").arg(&out);
        }
        c.assert()
            .code(2)
            .stderr(contains("'--threads <THREADS>'"))
            .stderr(contains("at least 1"));
        assert!(!out.exists(), "{args:?} created {}", out.display());
    }
}

#[test]
fn pipeline_dry_run_checks_the_study_and_every_jobs_config() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dry = |name: &str, text: String| {
        std::fs::write(d.join(name), text).unwrap();
        let mut c = bin();
        c.current_dir(d)
            .args(["pipeline", "--config", name, "--dry-run"]);
        c
    };
    dry("ok.toml", CI.to_string()).assert().success();
    dry("h0.toml", CI.replace("horizons = [2]", "horizons = [0]"))
        .assert()
        .code(1)
        .stderr(contains("`policies[0].horizons[0]` = 0: must be ≥ 1"));
    // A `--set` value and an unknown `--set` key are caught as the job itself would catch them.
    dry(
        "ratio.toml",
        CI.replace("\"mopo.error_samples=20\"", "\"mopo.real_ratio=2\""),
    )
    .assert()
    .code(1)
    .stderr(contains("job policy/mix-mix-l1-h2-b0-ms0-s0"))
    .stderr(contains("`mopo.real_ratio` = 2"));
    dry(
        "key.toml",
        CI.replace("\"train.max_epochs=2\"", "\"train.max_epoch=2\""),
    )
    .assert()
    .code(1)
    .stderr(contains("job model/mix-vrex-b0-s0"))
    .stderr(contains("train.max_epoch"));
    // Policy steps that are not whole epochs are rounded up, with the notice the job prints.
    dry("steps.toml", CI.replace("steps = 400", "steps = 300"))
        .assert()
        .success()
        .stderr(contains(
            "300 rounded up to 400, a multiple of mopo.epoch_length = 200",
        ));
    assert!(!d.join("runs").exists(), "a dry run writes nothing");
}

#[test]
fn train_policy_rounds_steps_up_to_whole_epochs_with_a_notice() {
    let dir = tempfile::tempdir().unwrap();
    // The run itself then fails on the missing model; the notice comes first.
    bin()
        .current_dir(dir.path())
        .args(["train-policy", "--model", "missing", "--data", "missing.h5"])
        .args([
            "--out",
            "run",
            "--steps",
            "150",
            "--set",
            "mopo.epoch_length=100",
        ])
        .assert()
        .code(1)
        .stderr(contains(
            "note: mopo.steps (--updates) 150 rounded up to 200, a multiple of \
             mopo.epoch_length = 100",
        ));
}

#[test]
fn seeds_past_2_63_and_tolerances_that_compare_false_are_refused_up_front() {
    for cmd in [
        vec!["train-policy", "--print-config", "--set", "mopo.lambda=2"],
        vec!["train-model", "--print-config"],
        vec!["train-demo", "--print-config"],
    ] {
        bin()
            .args(&cmd)
            .args(["--seed", "9223372036854775808"])
            .assert()
            .code(2)
            .stderr(predicates::str::contains("at most 9223372036854775807"));
        bin()
            .args(&cmd)
            .args(["--seed", "9223372036854775807"])
            .assert()
            .success();
    }
    let dir = tempfile::tempdir().unwrap();
    let f = crate::util::random_dataset(dir.path(), "d.h5", 1, 20, 1);
    for tol in ["NaN", "-1", "inf"] {
        bin()
            .args(["data", "verify"])
            .arg(&f)
            .args(["--tol", tol])
            .assert()
            .code(2)
            .stderr(predicates::str::contains("a finite number ≥ 0"));
    }
}

#[test]
fn an_output_path_that_is_not_utf8_is_refused_before_anything_is_made() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join(std::ffi::OsStr::from_bytes(b"bad\xff"));
    for cmd in [
        vec!["train-demo", "--env-steps", "10", "--snapshots", "10"],
        vec!["train-model", "--data", "no-such.h5"],
        vec!["collect", "--policy", "random", "--episodes", "1"],
    ] {
        bin()
            .args(&cmd)
            .arg("--out")
            .arg(&bad)
            .assert()
            .code(1)
            .stderr(contains("is not valid UTF-8"));
        assert!(!bad.exists(), "{cmd:?}");
    }
}

/// Values that would run for hours before failing, or finish having done nothing, are refused
/// up front with the key, the value and the rule.
#[test]
fn runs_that_could_not_do_what_they_say_are_refused_before_they_start() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cases: [(&[&str], &str); 3] = [
        (
            &["train-demo", "--env-steps", "1000", "--snapshots", "1000"],
            "`train.steps` = 1000: must be more than train.warmup_steps = 10000",
        ),
        (
            &[
                "train-policy",
                "--model",
                "m",
                "--data",
                "d.h5",
                "--horizon",
                "1000000",
            ],
            "`mopo.horizon` = 1000000: must be in [1, 1000]",
        ),
        (
            &[
                "train-policy",
                "--model",
                "m",
                "--data",
                "d.h5",
                "--horizon",
                "1000",
            ],
            "= 250000000 rows",
        ),
    ];
    for (i, (args, want)) in cases.iter().enumerate() {
        let out = d.join(format!("run{i}"));
        bin()
            .current_dir(d)
            .args(*args)
            .arg("--out")
            .arg(&out)
            .assert()
            .code(1)
            .stderr(contains(*want));
        assert!(!out.exists(), "{args:?} created {}", out.display());
    }
}
