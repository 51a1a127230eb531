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
    let counts = |jobs: &[mopo_rex::pipeline::jobs::Job]| {
        Stage::ALL.map(|s| jobs.iter().filter(|j| j.stage == s).count())
    };
    let jobs = expand(&cfg).unwrap();
    // 2 flavours × 3 seeds. Data: 12 demonstrator sets + 3 random + 1 short + 13 evaluation
    // sets + 11 1M-row sets. Novice and Mixed. Models: 4 Novice/Mixed groups × 5 β × 3 seeds,
    // 11 demonstrators × (0.1M, 1M) × 3 seeds, 5 D3RLPY 4×-epoch groups × 3, Fig 5.4's 2 × 3.
    // Policies: Table 6.3's 2 × (3 λ × 2 h × 5 β × 3 seeds); Table 6.4's 2 start sets × 2 h ×
    // 2 β × 3; Tables 6.1/B.1: 11 × (3 λ × 3 + 2 λ × 3); Table 6.2: 5 × 2 start sets × 3.
    assert_eq!(counts(&jobs), [6, 40, 2, 147, 399, 2, 1]);
    // With D4RL's files: 4 file checks, Table 3.1's 4 × 6 models and policies, and the
    // medium-replay starts of Tables 6.4 (12) and 6.2 (15).
    let mut with = cfg.clone();
    with.d4rl.dir = "/data/d4rl".into();
    let (all, skips) = mopo_rex::pipeline::jobs::expand_with_skips(&with).unwrap();
    assert!(skips.is_empty(), "{skips:?}");
    assert_eq!(counts(&all), [6, 44, 2, 171, 450, 2, 1]);
    let (_, skips) = mopo_rex::pipeline::jobs::expand_with_skips(&cfg).unwrap();
    assert_eq!(skips.len(), 18, "{skips:?}");
    let jobs = all;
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
    // The policies' evaluation is older than the resumed policy now: it runs again.
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml"])
        .assert()
        .success()
        .stdout(contains("2 ran, 12 already complete"));
    // A changed config reruns what it changes and everything after it; the old runs are moved
    // aside and left out of the report.
    let changed = CI.replace("\"train.max_epochs=2\"", "\"train.max_epochs=3\"");
    assert_ne!(changed, CI);
    std::fs::write(d.join("ci2.toml"), changed).unwrap();
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci2.toml", "--dry-run"])
        .assert()
        .success()
        .stdout(contains("[stale  ] model/mix-vrex-b0-s0"))
        .stdout(contains("[done   ] mix/mix"));
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci2.toml"])
        .assert()
        .success()
        .stdout(contains("9 ran, 5 already complete"));
    let model = d.join("runs/ci/model-mix-vrex-b0-s0");
    let toml = std::fs::read_to_string(model.join("config.toml")).unwrap();
    assert!(toml.contains("max_epochs = 3"), "{toml}");
    let aside = std::fs::read_dir(d.join("runs/ci"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("model-mix-vrex-b0-s0.replaced-")
        })
        .count();
    assert_eq!(aside, 1);
    let report = std::fs::read_to_string(d.join("runs/ci/report/report.md")).unwrap();
    assert!(
        report.contains("| mix | vrex | 0 | 1 | 1 | 1 |"),
        "moved-aside runs counted: {report}"
    );
}

#[test]
fn only_a_stage_whose_inputs_are_missing_is_blocked_not_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("ci.toml"), CI).unwrap();
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml", "--only", "model"])
        .assert()
        .failure()
        .stderr(contains("its dependency mix/mix is not complete"))
        .stdout(contains("0 ran, 0 already complete, 0 failed, 2 blocked"));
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
    // A warning signal before the time limit, handed to the job, then a requeue.
    assert!(demo.contains("#SBATCH --signal=B:USR1@300") && demo.contains("#SBATCH --requeue"));
    assert!(demo.contains("trap 'kill -USR1") && demo.contains("scontrol requeue"));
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
    // The cluster-made runs are complete in the local runner's eyes; the policies' evaluation
    // is older than the policy the requeued task finished, so it runs again (with the report).
    bin()
        .current_dir(d)
        .args(["pipeline", "--config", "ci.toml"])
        .assert()
        .success()
        .stdout(contains("2 ran, 12 already complete"));
}

/// Rewrites one of our dataset files the way D4RL ships HalfCheetah: float64 arrays, `(N, 1)`
/// rewards, and neither `next_observations` nor `timeouts` (1000-step episodes implied).
fn write_d4rl_layout(ours: &std::path::Path, out: &std::path::Path) {
    let ds = mopo_rex::data::hdf5_io::read(ours).unwrap();
    let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let f = mopo_rex::io::h5::create(out).unwrap();
    crate::util::write_d4rl_arrays(
        &f,
        &f64s(&ds.observations),
        &f64s(&ds.actions),
        &f64s(&ds.rewards),
        &vec![false; ds.len()],
    );
}

const D4RL_STUDY: &str = r#"
name = "d4rl"
runs_dir = "runs/with"

[[models]]
name = "d4rl-medium-replay"
feeds = "Table 3.1 (medium-replay)"
data = ["d4rl-medium-replay"]
objective = "erm"
betas = [0.0]
seeds = [0]
set = ["train.max_epochs=2", "ensemble.hidden=[32, 32]", "ensemble.weight_decay=[0.0, 0.0, 0.0]"]

[[policies]]
name = "d4rl-medium-replay"
feeds = "Table 3.1 (medium-replay)"
model = "d4rl-medium-replay"
data = "d4rl-medium-replay"
lambdas = [1.0]
horizons = [5]
seeds = [0]
steps = 400
set = ["mopo.rollout_batch=200", "mopo.epoch_length=200", "sac.hidden=[32, 32]", "sac.batch_size=64", "mopo.eval_episodes=1", "mopo.error_samples=20"]

[eval]
model_sets = ["d4rl-medium-replay"]
"#;

#[test]
fn d4rl_stages_run_on_a_d4rl_layout_file_and_are_marked_without_one() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Two 1000-step random episodes (real physics), rewritten in D4RL's own layout.
    let ours = crate::util::random_dataset(d, "ours.h5", 2, 1000, 4);
    std::fs::create_dir(d.join("d4rl")).unwrap();
    write_d4rl_layout(&ours, &d.join("d4rl/halfcheetah-medium-replay-v2.hdf5"));
    std::fs::write(d.join("study.toml"), D4RL_STUDY).unwrap();

    bin()
        .args(["pipeline", "--config", "study.toml", "--jobs", "1"])
        .args(["--set", "d4rl.dir=d4rl"])
        .current_dir(d)
        .assert()
        .success();
    let report = std::fs::read_to_string(d.join("runs/with/report/report.md")).unwrap();
    assert!(
        report.contains("| 3.1 | dataset=medium_replay | repro_norm_score |"),
        "{report}"
    );
    assert!(!report.contains("needs D4RL files"), "{report}");

    // Without the folder: said once, nothing trains, the report marks Table 3.1's cells.
    let out = bin()
        .args(["pipeline", "--config", "study.toml", "--jobs", "1"])
        .args(["--set", "runs_dir=runs/without"])
        .current_dir(d)
        .assert()
        .success();
    let err = String::from_utf8_lossy(&out.get_output().stderr).into_owned();
    assert!(err.contains("3 part(s) of this study are skipped"), "{err}");
    assert_eq!(err.matches("d4rl.dir=DIR").count(), 1, "{err}");
    assert!(
        !d.join("runs/without/model-d4rl-medium-replay-erm-b0-s0")
            .exists()
    );
    let report = std::fs::read_to_string(d.join("runs/without/report/report.md")).unwrap();
    assert!(report.contains("## Not run here"), "{report}");
    for set in ["random", "medium", "medium_replay", "medium_expert"] {
        assert!(
            report.contains(&format!(
                "| 3.1 | dataset={set} | repro_raw_return | — (needs D4RL files) |"
            )),
            "{set}: {report}"
        );
    }
}

#[test]
fn a_second_emission_keeps_the_first_whole() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("ci.toml"), CI).unwrap();
    let emit = || {
        bin()
            .current_dir(d)
            .args([
                "pipeline", "--config", "ci.toml", "--emit", "slurm", "slurm",
            ])
            .assert()
            .success()
    };
    emit();
    std::fs::write(
        d.join("slurm/submit.sh"),
        "# the first emission's, edited\n",
    )
    .unwrap();
    emit().stderr(contains("held an earlier emission"));
    let kept: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("slurm.replaced-")
        })
        .collect();
    assert_eq!(kept.len(), 1);
    assert_eq!(
        std::fs::read_to_string(kept[0].path().join("submit.sh")).unwrap(),
        "# the first emission's, edited\n"
    );
    assert!(
        std::fs::read_to_string(d.join("slurm/submit.sh"))
            .unwrap()
            .contains("sbatch")
    );
}

/// Every training job gets `--threads N`, accepted by its command (fresh or resumed);
/// no other job does.
#[test]
fn training_jobs_get_the_thread_count() {
    let jobs = expand(&config::parse::<StudyConfig>(CI, "ci.toml").unwrap()).unwrap();
    for j in &jobs {
        let c = j.command_with_threads(3);
        let training = ["train-demo", "train-model", "train-policy"].contains(&c[0].as_str());
        assert_eq!(
            c.ends_with(&["--threads".into(), "3".into()]),
            training,
            "{}",
            j.id
        );
        mopo_rex::cli::check_command(&c).unwrap();
        if let Some(r) = &j.resume_args {
            let mut r = r.clone();
            r.extend(["--threads".into(), "3".into()]);
            if training {
                mopo_rex::cli::check_command(&r).unwrap();
            }
        }
    }
    assert!(jobs.iter().any(|j| j.args[0] == "train-model"));
}

#[test]
fn the_plan_measures_this_machine_once_and_sizes_the_slurm_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cache = d.join("cache");
    let plan = |extra: &[&str]| {
        let mut c = bin();
        c.current_dir(d)
            .env_remove("MOPO_REX_RATES")
            .env("MOPO_REX_CACHE_DIR", &cache)
            .args(["pipeline", "--dry-run"])
            .args(extra);
        c.assert().success()
    };
    // No cached rates: the dry run measures them and caches them per CPU.
    let first = plan(&[]);
    let err = String::from_utf8_lossy(&first.get_output().stderr).into_owned();
    assert!(err.contains("measuring this machine's rates"), "{err}");
    let files: Vec<_> = std::fs::read_dir(&cache).unwrap().flatten().collect();
    assert_eq!(files.len(), 1);
    let name = files[0].file_name().to_string_lossy().into_owned();
    assert!(
        name.starts_with("rates-") && name.ends_with(".json"),
        "{name}"
    );
    let rates: mopo_rex::pipeline::plan::Rates =
        serde_json::from_str(&std::fs::read_to_string(files[0].path()).unwrap()).unwrap();
    for r in [
        rates.demo_step_s,
        rates.sac_update_s,
        rates.model_row_s,
        rates.model_train_row_s,
        rates.collect_row_s,
        rates.eval_step_s,
    ] {
        assert!(r.is_finite() && r > 0.0 && r < 1.0, "{rates:?}");
    }
    assert!(rates.two_thread_factor > 0.0 && rates.two_thread_factor <= 1.0);
    let out = String::from_utf8_lossy(&first.get_output().stdout).into_owned();
    assert!(
        out.contains("rates measured on this machine's CPU"),
        "{out}"
    );
    assert!(out.contains("wall time here: ≈"), "{out}");
    // The second uses the cache; --calibrate measures again.
    let second = plan(&[]);
    assert!(!String::from_utf8_lossy(&second.get_output().stderr).contains("measuring"));
    let again = plan(&["--calibrate"]);
    assert!(String::from_utf8_lossy(&again.get_output().stderr).contains("measuring"));
    // Without `[slurm] mem` or a stage's time, the sbatch scripts take them from the plan.
    let study = CI.replace("mem = \"4G\"\n", "");
    std::fs::write(d.join("ci.toml"), study).unwrap();
    bin()
        .current_dir(d)
        .args([
            "pipeline", "--config", "ci.toml", "--emit", "slurm", "slurm",
        ])
        .assert()
        .success();
    let model = std::fs::read_to_string(d.join("slurm/model.sbatch")).unwrap();
    assert!(model.contains("#SBATCH --mem=1024M"), "{model}");
    assert!(model.contains("#SBATCH --time=0-00:30:00"), "{model}");
    // A stage's time the config sets wins.
    let demo = std::fs::read_to_string(d.join("slurm/demo.sbatch")).unwrap();
    assert!(demo.contains("#SBATCH --time=0:10:00"), "{demo}");
}
