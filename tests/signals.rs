//! SIGTERM / SIGINT to the real binary: the trainers checkpoint, record the run as interrupted,
//! exit 143 / 130, and `--resume` ends on the bits of an uninterrupted run.
use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use mopo_rex::io::store::StoreReader;
use mopo_rex::run::RunInfo;

use crate::util::{bin, random_dataset};

/// The binary under test as a plain std Command (assert_cmd's cannot be spawned and signalled).
fn exe() -> Command {
    Command::new(assert_cmd::cargo::cargo_bin("mopo-rex"))
}

/// Rows of a CSV file (without its header); 0 while it does not exist.
fn csv_rows(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .map(|s| s.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

/// Starts `cmd`, sends `signal` once `ready()` holds, and returns the exit status and stdout.
fn signal_when(mut cmd: Command, signal: &str, ready: impl Fn() -> bool) -> (ExitStatus, String) {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !ready() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before the signal"
        );
        assert!(t0.elapsed() < Duration::from_secs(120), "never got ready");
        std::thread::sleep(Duration::from_millis(10));
    }
    let sent = Command::new("kill")
        .args(["-s", signal, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let out = child.wait_with_output().unwrap();
    (
        out.status,
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
    )
}

fn policy_args(model: &Path, data: &Path, out: &Path, updates: &str) -> Vec<String> {
    let mut v: Vec<String> = ["train-policy", "--model"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.push(model.display().to_string());
    v.extend(["--data".to_string(), data.display().to_string()]);
    v.extend(["--out".to_string(), out.display().to_string()]);
    for s in [
        "--updates",
        updates,
        "--threads",
        "1",
        "--horizon",
        "2",
        "--set",
        "mopo.rollout_batch=200",
        "--set",
        "mopo.epoch_length=200",
        "--set",
        "sac.hidden=[16, 16]",
        "--set",
        "sac.batch_size=64",
        "--set",
        "mopo.eval_episodes=1",
        "--set",
        "mopo.max_episode_steps=50",
        "--set",
        "mopo.error_samples=0",
        "--set",
        "mopo.checkpoint_every_epochs=1000",
    ] {
        v.push(s.to_string());
    }
    v
}

fn params(file: &Path, key: &str) -> Vec<f32> {
    StoreReader::open(file).unwrap().f32(key, None).unwrap()
}

#[test]
fn sigterm_checkpoints_a_policy_run_and_its_resume_ends_on_the_same_bits() {
    let dir = tempfile::tempdir().unwrap();
    let data = random_dataset(dir.path(), "d.h5", 2, 100, 3);
    let m = dir.path().join("m");
    bin()
        .args(["train-model", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&m)
        .args(["--max-epochs", "2", "--objective", "erm"])
        .args(["--set", "ensemble.hidden=[16, 16]"])
        .args(["--set", "ensemble.weight_decay=[0.0, 0.0, 0.0]"])
        .assert()
        .success();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let updates = "20000";
    bin()
        .args(policy_args(&m, &data, &a, updates))
        .assert()
        .success();
    let mut cmd = exe();
    cmd.args(policy_args(&m, &data, &b, updates));
    let metrics = b.join("metrics.csv");
    let (st, log) = signal_when(cmd, "TERM", || csv_rows(&metrics) >= 2);
    assert_eq!(st.code(), Some(143), "{log}");
    assert!(log.contains("SIGTERM at step"), "{log}");
    assert!(log.contains("--resume"), "{log}");
    let info = RunInfo::read(&b).unwrap();
    assert_eq!(info.status, "interrupted");
    assert!(info.step >= 400 && info.step < 20000, "{}", info.step);
    assert!(b.join("checkpoint.h5").exists());
    // A new run may not take the folder without --overwrite; --resume continues it.
    bin()
        .args(policy_args(&m, &data, &b, updates))
        .assert()
        .failure();
    bin()
        .args(["train-policy", "--resume"])
        .arg(&b)
        .assert()
        .success();
    assert_eq!(
        params(&a.join("policy.h5"), "actor/params"),
        params(&b.join("policy.h5"), "actor/params")
    );
    assert_eq!(RunInfo::read(&b).unwrap().status, "completed");
}

#[test]
fn sigint_checkpoints_a_model_run_and_its_resume_ends_on_the_same_bits() {
    let dir = tempfile::tempdir().unwrap();
    let data = random_dataset(dir.path(), "d.h5", 10, 200, 4);
    let args = |out: &Path| -> Vec<String> {
        let mut v = vec![
            "train-model".to_string(),
            "--data".into(),
            data.display().to_string(),
            "--out".into(),
            out.display().to_string(),
        ];
        for s in [
            "--objective",
            "erm",
            "--threads",
            "1",
            "--max-epochs",
            "60",
            "--set",
            "train.patience=1000",
            "--set",
            "train.checkpoint_every=1000",
            "--set",
            "ensemble.hidden=[64, 64]",
            "--set",
            "ensemble.weight_decay=[0.0, 0.0, 0.0]",
        ] {
            v.push(s.into());
        }
        v
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    bin().args(args(&a)).assert().success();
    let mut cmd = exe();
    cmd.args(args(&b));
    let metrics = b.join("metrics.csv");
    let (st, log) = signal_when(cmd, "INT", || csv_rows(&metrics) >= 2);
    assert_eq!(st.code(), Some(130), "{log}");
    assert!(log.contains("SIGINT at step"), "{log}");
    let info = RunInfo::read(&b).unwrap();
    assert_eq!(info.status, "interrupted");
    assert!(!b.join("model.h5").exists());
    bin()
        .args(["train-model", "--resume"])
        .arg(&b)
        .assert()
        .success();
    assert_eq!(
        params(&a.join("model.h5"), "net/params"),
        params(&b.join("model.h5"), "net/params")
    );
}

#[test]
fn sigterm_stops_a_demonstrator_at_its_episode_end_and_the_resume_ends_on_the_same_bits() {
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path| -> Vec<String> {
        let mut v: Vec<String> = [
            "train-demo",
            "--env-steps",
            "6000",
            "--snapshots",
            "500",
            "--seed",
            "3",
            "--threads",
            "1",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(["--out".into(), out.display().to_string()]);
        for s in [
            "--set",
            "sac.hidden=[16, 16]",
            "--set",
            "sac.batch_size=32",
            "--set",
            "train.warmup_steps=300",
            "--set",
            "train.max_episode_steps=100",
            "--set",
            "train.checkpoint_every=100000",
            "--set",
            "train.eval_every=500",
            "--set",
            "train.eval_episodes=1",
            "--set",
            "train.log_every=100",
        ] {
            v.push(s.into());
        }
        v
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    bin().args(args(&a)).assert().success();
    let mut cmd = exe();
    cmd.args(args(&b));
    let metrics = b.join("metrics.csv");
    let (st, log) = signal_when(cmd, "TERM", || csv_rows(&metrics) >= 8);
    assert_eq!(st.code(), Some(143), "{log}");
    let info = RunInfo::read(&b).unwrap();
    assert_eq!(info.status, "interrupted");
    // Checkpoints are taken at episode ends (100 steps here).
    assert!(
        info.step.is_multiple_of(100) && info.step < 6000,
        "{}",
        info.step
    );
    bin()
        .args(["train-demo", "--resume"])
        .arg(&b)
        .assert()
        .success();
    assert_eq!(
        params(&a.join("policy.h5"), "actor/params"),
        params(&b.join("policy.h5"), "actor/params")
    );
}

#[test]
fn sigterm_to_the_pipeline_reaches_its_job_which_checkpoints_and_resumes_on_the_next_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("s.toml"),
        r#"name = "sig"
runs_dir = "runs/sig"

[[demonstrators]]
name = "sac"
flavour = "softlearning"
steps = 6000
snapshots = [500]
seeds = [0]
set = ["sac.hidden=[16, 16]", "sac.batch_size=32", "train.warmup_steps=300", "train.max_episode_steps=100", "train.eval_episodes=1", "train.eval_every=500", "train.log_every=100", "train.checkpoint_every=100000"]
"#,
    )
    .unwrap();
    let mut cmd = exe();
    cmd.current_dir(d)
        .args(["pipeline", "--config", "s.toml", "--jobs", "1"]);
    let run = d.join("runs/sig/demo-sac-s0");
    let metrics = run.join("metrics.csv");
    let (st, log) = signal_when(cmd, "TERM", || csv_rows(&metrics) >= 8);
    assert_eq!(st.code(), Some(143), "{log}");
    assert!(log.contains("interrupted"), "{log}");
    let info = RunInfo::read(&run).unwrap();
    assert_eq!(info.status, "interrupted");
    // The job's process ended with the pipeline: no orphan keeps training.
    assert!(!Path::new(&format!("/proc/{}", info.pid)).exists());
    let job_log = d.join("runs/sig/logs/demo__sac-s0.log");
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "s.toml", "--jobs", "1"])
        .assert()
        .success();
    assert_eq!(RunInfo::read(&run).unwrap().status, "completed");
    // The job's log keeps both runs: appended, never replaced.
    let text = std::fs::read_to_string(job_log).unwrap();
    assert_eq!(text.matches("=== unix time").count(), 2, "{text}");
    assert!(text.contains("SIGTERM at step"), "{text}");
}

#[test]
fn a_training_run_whose_stdout_reader_goes_away_finishes_its_work() {
    let dir = tempfile::tempdir().unwrap();
    let data = random_dataset(dir.path(), "d.h5", 2, 100, 3);
    let m = dir.path().join("m");
    bin()
        .args(["train-model", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&m)
        .args(["--max-epochs", "2", "--objective", "erm"])
        .args(["--set", "ensemble.hidden=[16, 16]"])
        .args(["--set", "ensemble.weight_decay=[0.0, 0.0, 0.0]"])
        .assert()
        .success();
    let p = dir.path().join("p");
    // As `train-policy … | head -1`: the reader takes one line and closes the pipe.
    let mut child = exe()
        .args(policy_args(&m, &data, &p, "4000"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = child.stdout.take().unwrap();
    let mut first = [0u8; 1];
    std::io::Read::read_exact(&mut out, &mut first).unwrap();
    drop(out);
    let st = child.wait().unwrap();
    assert!(st.success(), "{st}");
    assert!(p.join("policy.h5").exists());
    assert_eq!(RunInfo::read(&p).unwrap().status, "completed");
}

/// What a preempted Slurm task leaves: a run recorded as running by a process on another node.
/// It counts as live while that node's heartbeat is fresh, and resumes once it is stale.
#[test]
fn a_run_left_running_on_another_host_resumes_once_its_heartbeat_is_stale() {
    let dir = tempfile::tempdir().unwrap();
    let data = random_dataset(dir.path(), "d.h5", 4, 100, 4);
    let out = dir.path().join("m");
    let mut cmd = exe();
    cmd.args(["train-model", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .args([
            "--objective",
            "erm",
            "--threads",
            "1",
            "--max-epochs",
            "400",
        ])
        .args([
            "--set",
            "train.patience=1000",
            "--set",
            "train.checkpoint_every=1",
        ])
        .args(["--set", "ensemble.hidden=[16, 16]"])
        .args(["--set", "ensemble.weight_decay=[0.0, 0.0, 0.0]"]);
    let ck = out.join("checkpoint.h5");
    let (st, log) = signal_when(cmd, "KILL", || ck.exists());
    assert_eq!(st.code(), None, "{log}");
    let rj = out.join("run.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rj).unwrap()).unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs();
    let left_by = |v: &mut serde_json::Value, beat: u64| {
        v["status"] = "running".into();
        v["host"] = "node-17".into();
        // A pid alive here means nothing for a process on another node.
        v["pid"] = std::process::id().into();
        v["heartbeat_unix"] = beat.into();
        std::fs::write(&rj, v.to_string()).unwrap();
        std::fs::write(out.join("heartbeat"), format!("{beat}\n")).unwrap();
    };
    left_by(&mut v, now);
    bin()
        .args(["train-model", "--resume"])
        .arg(&out)
        .assert()
        .code(1)
        .stderr(predicates::str::contains("live run"))
        .stderr(predicates::str::contains("node-17"));
    left_by(&mut v, now - 600);
    bin()
        .args(["train-model", "--resume"])
        .arg(&out)
        .assert()
        .success();
    assert_eq!(RunInfo::read(&out).unwrap().status, "completed");
}
