//! The pipeline: grid expansion, the CI-sized study end to end, skip/resume, failures, Slurm.
use mopo_rex::config;
use mopo_rex::pipeline::jobs::{JobState, Output};
use mopo_rex::pipeline::{Stage, StudyConfig, expand};
use predicates::str::contains;

use crate::util::bin;

const CI: &str = include_str!("../configs/ci.toml");

#[test]
fn study_grid_expands_to_the_studys_job_counts_in_dependency_order() {
    let cfg: StudyConfig = config::parse(mopo_rex::pipeline::config::STUDY, "study.toml").unwrap();
    let jobs = expand(&cfg).unwrap();
    let count = |s: Stage| jobs.iter().filter(|j| j.stage == s).count();
    // 2 flavours × 3 seeds; 12 demonstrator sets + 3 random + 1 short + 13 evaluation sets;
    // Novice and Mixed; 4 model groups × 5 β × 3 seeds; 2 × (3 λ × 2 h × 5 β × 3 seeds) +
    // OOD starts (2 sets × 2 λ × 5 β × 3 seeds).
    assert_eq!(
        (
            count(Stage::Demo),
            count(Stage::Data),
            count(Stage::Mix),
            count(Stage::Model),
            count(Stage::Policy),
            count(Stage::Eval),
            count(Stage::Report)
        ),
        (6, 29, 2, 60, 240, 2, 1)
    );
    let mut seen = std::collections::BTreeSet::new();
    for j in &jobs {
        for d in &j.deps {
            assert!(
                seen.contains(d),
                "{} depends on {d}, which comes later",
                j.id
            );
        }
        seen.insert(j.id.clone());
    }
    assert_eq!(seen.len(), jobs.len(), "job ids are unique");
    let quick: StudyConfig =
        config::parse(mopo_rex::pipeline::config::QUICKSTART, "quickstart").unwrap();
    // One demonstrator run, five data sets (the 30k one only for evaluation), one mix, two
    // models, four policies, two evaluations, the report.
    assert_eq!(expand(&quick).unwrap().len(), 16);
}

#[test]
fn unknown_study_key_is_named() {
    let bad = CI.replace("policy_episodes = 2", "policy_episode = 2");
    let e = config::parse::<StudyConfig>(&bad, "bad.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bad.toml") && e.contains("policy_episode"),
        "{e}"
    );
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.toml"), bad).unwrap();
    bin()
        .current_dir(dir.path())
        .args(["pipeline", "--config", "bad.toml"])
        .assert()
        .failure()
        .stderr(contains("policy_episode"));
}

#[test]
fn ci_study_runs_end_to_end_skips_what_is_done_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("ci.toml"), CI).unwrap();
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml", "--jobs", "2"])
        .assert()
        .success()
        .stdout(contains("14 ran, 0 already complete, 0 failed"));
    assert!(d.join("runs/ci/report/report.md").exists());
    assert!(d.join("runs/ci/eval-policies/policies.md").exists());
    // Everything but the report is complete now.
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml"])
        .assert()
        .success()
        .stdout(contains("1 ran, 13 already complete"));
    // An interrupted policy run resumes from its checkpoint.
    let mut cfg: StudyConfig = config::parse(CI, "ci").unwrap();
    cfg.runs_dir = d.join("runs/ci").display().to_string();
    let jobs = expand(&cfg).unwrap();
    let pol = jobs.iter().find(|j| j.stage == Stage::Policy).unwrap();
    let Output::RunDir(run) = &pol.output else {
        panic!()
    };
    let info = std::fs::read_to_string(d.join(run).join("run.json"))
        .unwrap()
        .replace("\"completed\"", "\"running\"");
    std::fs::write(d.join(run).join("run.json"), info).unwrap();
    assert_eq!(pol.state(), JobState::Resumable);
    assert!(pol.command().contains(&"--resume".to_string()));
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml", "--only", "policy"])
        .assert()
        .success()
        .stdout(contains("1 ran"));
}

#[test]
fn a_failing_job_does_not_stop_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The β = 10 model cannot create its run directory (a file is in the way: a failure no
    // up-front check can see) and fails; its policies are blocked; the β = 0 chain still
    // completes; the exit code says something failed.
    let bad = CI.replace(
        "betas = [0.0, 10.0]\nseeds = [0]\nset = [\"train.max_epochs=2\"",
        "betas = [0.0]\nseeds = [0]\nset = [\"train.max_epochs=2\"",
    ) + "\n[[models]]\nname = \"broken\"\ndata = [\"mix\"]\nobjective = \"vrex\"\nbetas = [10.0]\nseeds = [0]\nset = [\"train.max_epochs=2\"]\n\n[[policies]]\nname = \"broken\"\nmodel = \"broken\"\ndata = \"mix\"\nlambdas = [1.0]\nhorizons = [2]\nseeds = [0]\nsteps = 200\n";
    std::fs::write(d.join("bad.toml"), bad).unwrap();
    std::fs::create_dir_all(d.join("runs/ci")).unwrap();
    std::fs::write(d.join("runs/ci/model-broken-vrex-b10-s0"), "in the way").unwrap();
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "bad.toml", "--jobs", "2"])
        .assert()
        .failure()
        .stdout(contains("failed:  model/broken-vrex-b10-s0"))
        .stdout(contains("blocked: policy/broken"));
    assert!(
        d.join("runs/ci/policy-mix-mix-l1-h2-b0-ms0-s0/policy.h5")
            .exists()
    );
}

#[test]
fn slurm_scripts_chain_stages_and_their_commands_run_locally() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("ci.toml"), CI).unwrap();
    bin()
        .current_dir(d)
        .args([
            "pipeline", "--config", "ci.toml", "--emit", "slurm", "slurm",
        ])
        .assert()
        .success();
    let submit = std::fs::read_to_string(d.join("slurm/submit.sh")).unwrap();
    for s in ["demo", "data", "mix", "model", "policy", "eval", "report"] {
        assert!(submit.contains(&format!("{s}.sbatch")), "{s}");
    }
    assert!(submit.contains("--dependency=afterok:$prev"));
    let demo = std::fs::read_to_string(d.join("slurm/demo.sbatch")).unwrap();
    assert!(
        demo.contains("#SBATCH --array=0-0")
            && demo.contains("#SBATCH --time=0:10:00")
            && demo.contains("#SBATCH --mem=4G")
    );
    let data = std::fs::read_to_string(d.join("slurm/data.sbatch")).unwrap();
    assert!(data.contains("#SBATCH --array=0-2"));
    let policy = std::fs::read_to_string(d.join("slurm/policy.jobs")).unwrap();
    assert_eq!(policy.lines().count(), 4);
    // Every array task, run the way its sbatch script runs it, succeeds locally.
    let exe = assert_cmd::cargo::cargo_bin("mopo-rex");
    for s in ["demo", "data", "mix", "model", "policy", "eval", "report"] {
        let n = std::fs::read_to_string(d.join(format!("slurm/{s}.jobs")))
            .unwrap()
            .lines()
            .count();
        for task in 0..n {
            let st = std::process::Command::new("bash")
                .current_dir(d)
                .env("MOPO_REX", &exe)
                .env("SLURM_ARRAY_TASK_ID", task.to_string())
                .arg(format!("slurm/{s}.sbatch"))
                .output()
                .unwrap();
            assert!(
                st.status.success(),
                "{s} task {task}: {}",
                String::from_utf8_lossy(&st.stderr)
            );
        }
    }
    assert!(d.join("runs/ci/report/report.md").exists());
    let task = |stage: &str, i: usize| {
        std::process::Command::new("bash")
            .current_dir(d)
            .env("MOPO_REX", &exe)
            .env("SLURM_ARRAY_TASK_ID", i.to_string())
            .arg(format!("slurm/{stage}.sbatch"))
            .output()
            .unwrap()
    };
    // A resubmitted task whose job is complete does nothing.
    let again = task("policy", 0);
    assert!(again.status.success());
    assert!(String::from_utf8_lossy(&again.stdout).contains("already complete"));
    // A requeued task whose run was killed (status running, its process gone) resumes it from
    // its checkpoint instead of failing with "already holds a run".
    let first = std::fs::read_to_string(d.join("slurm/policy.jobs")).unwrap();
    let id = first.lines().next().unwrap();
    let run = d.join("runs/ci").join(id.replace("policy/", "policy-"));
    let mut info = mopo_rex::run::RunInfo::read(&run).unwrap();
    info.status = mopo_rex::run::RunStatus::Running;
    info.pid = 0;
    info.write(&run).unwrap();
    std::fs::remove_file(run.join("policy.h5")).unwrap();
    let requeued = task("policy", 0);
    assert!(
        requeued.status.success(),
        "{}",
        String::from_utf8_lossy(&requeued.stderr)
    );
    assert!(String::from_utf8_lossy(&requeued.stdout).contains("--resume"));
    assert!(run.join("policy.h5").exists());
    // The cluster-made runs are complete in the local runner's eyes.
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml"])
        .assert()
        .success()
        .stdout(contains("13 already complete"));
}
