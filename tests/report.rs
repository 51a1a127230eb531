//! A report built from run directories written by the real commands at tiny sizes.
use std::path::Path;

use crate::util::bin;

fn ok(args: &[&str], cwd: &Path) {
    bin().current_dir(cwd).args(args).assert().success();
}

#[test]
fn report_has_every_table_with_the_right_counts() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir_all(d.join("runs")).unwrap();
    ok(
        &[
            "train-demo",
            "--out",
            "runs/demo",
            "--steps",
            "500",
            "--snapshots",
            "250,500",
            "--set",
            "sac.hidden=[16]",
            "--set",
            "sac.batch_size=32",
            "--set",
            "train.warmup_steps=200",
            "--set",
            "train.max_episode_steps=250",
            "--set",
            "train.eval_episodes=2",
            "--set",
            "train.log_every=250",
            "--set",
            "train.eval_every=250",
        ],
        d,
    );
    ok(
        &[
            "collect",
            "--policy",
            "runs/demo/snapshots/500",
            "--episodes",
            "2",
            "--steps-per-episode",
            "100",
            "--seed",
            "1",
            "--domain",
            "1",
            "--out",
            "data.h5",
        ],
        d,
    );
    ok(
        &[
            "collect",
            "--policy",
            "random",
            "--episodes",
            "2",
            "--steps-per-episode",
            "100",
            "--seed",
            "2",
            "--out",
            "random.h5",
        ],
        d,
    );
    for beta in ["0", "10"] {
        ok(
            &[
                "train-model",
                "--data",
                "data.h5",
                "--beta",
                beta,
                "--max-epochs",
                "2",
                "--set",
                "ensemble.hidden=[16]",
                "--set",
                "ensemble.weight_decay=[0.0, 0.0]",
                "--out",
                &format!("runs/model-b{beta}"),
            ],
            d,
        );
    }
    let policy = |out: &str, beta: &str, extra: &[&str]| {
        let mut a = ["train-policy", "--model", &format!("runs/model-b{beta}")]
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>();
        for s in [
            "--data",
            "data.h5",
            "--steps",
            "400",
            "--set",
            "mopo.rollout_batch=100",
            "--set",
            "mopo.epoch_length=200",
            "--set",
            "sac.hidden=[16]",
            "--set",
            "sac.batch_size=32",
            "--set",
            "mopo.eval_episodes=2",
            "--set",
            "mopo.max_episode_steps=50",
            "--set",
            "mopo.error_samples=5",
            "--out",
            out,
        ] {
            a.push(s.to_string());
        }
        a.extend(extra.iter().map(|s| s.to_string()));
        bin().current_dir(d).args(&a).assert().success();
    };
    policy("runs/pol-b0-s0", "0", &["--seed", "0"]);
    policy(
        "runs/pol-b0-s1",
        "0",
        &["--seed", "1", "--set", "sac.critic_lr=1e38"],
    ); // diverges: the policy can no longer act
    policy("runs/pol-b10-s0", "10", &["--seed", "0"]);
    policy(
        "runs/pol-b10-ood",
        "10",
        &["--seed", "0", "--start-data", "random.h5"],
    );
    ok(
        &[
            "eval",
            "models",
            "--models",
            "runs/model-b0",
            "runs/model-b10",
            "--datasets",
            "data.h5",
            "random.h5",
            "--out",
            "runs/eval-models",
        ],
        d,
    );
    ok(
        &[
            "eval",
            "policies",
            "--policies",
            "runs/pol-b0-s0",
            "runs/pol-b0-s1",
            "--models",
            "runs/model-b0",
            "--episodes",
            "2",
            "--steps",
            "50",
            "--out",
            "runs/eval-policies",
        ],
        d,
    );
    let pe = std::fs::read_to_string(d.join("runs/eval-policies/policies.md")).unwrap();
    assert!(pe.contains("pol-b0-s1 | — (diverged)"), "{pe}");
    ok(&["report", "runs", "--out", "report"], d);

    let rows = |name: &str| -> Vec<Vec<String>> {
        let mut r = csv::Reader::from_path(d.join("report").join(format!("{name}.csv"))).unwrap();
        r.records()
            .map(|x| x.unwrap().iter().map(|s| s.to_string()).collect())
            .collect()
    };
    let demo = rows("demonstrators");
    assert_eq!(demo.len(), 2);
    // demonstrator, flavour, snapshot_step, then the return's mean, std and n.
    assert_eq!((demo[0][2].as_str(), demo[1][2].as_str()), ("250", "500"));
    assert!(demo[0][3].parse::<f64>().is_ok(), "{:?}", demo[0]);
    assert_eq!(rows("model_training").len(), 2);
    let acc = rows("model_accuracy");
    assert_eq!(acc.len(), 2);
    assert_eq!(acc[0].len(), 9);
    let pol = rows("policies");
    assert_eq!(pol.len(), 2);
    // ..., completed and attempted as integer columns (10, 11).
    let b0 = pol.iter().find(|r| r[3] == "0").unwrap();
    assert_eq!((b0[10].as_str(), b0[11].as_str()), ("1", "2"));
    let b10 = pol.iter().find(|r| r[3] == "10").unwrap();
    assert_eq!((b10[10].as_str(), b10[11].as_str()), ("1", "1"));
    let ood = rows("policies_ood_starts");
    assert_eq!(ood.len(), 1);
    assert_eq!(ood[0][1], "random");
    let md = std::fs::read_to_string(d.join("report/report.md")).unwrap();
    // A β > 0 model whose members all kept their phase-1 weights is said to be an ERM model,
    // beside its row and beside its policies' rows.
    let mut r = csv::Reader::from_path(d.join("report/model_training.csv")).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (beta, p1, obj) = (col("beta"), col("phase1_members_mean"), col("objective"));
    let b10_all_phase1 = r
        .records()
        .map(|x| x.unwrap())
        .find(|x| &x[beta] == "10")
        .map(|x| x[p1].parse::<f64>().unwrap() == 7.0 && &x[obj] != "erm")
        .unwrap();
    assert_eq!(
        md.contains("kept its phase-1 (ERM) weights"),
        b10_all_phase1,
        "{md}"
    );
    assert_eq!(md.contains("kept only ERM weights"), b10_all_phase1, "{md}");
    // The long-form files read back with their types (every value a float).
    use mopo_rex::eval::tidy::{MetricRow, RunRow};
    let runs: Vec<RunRow> = csv::Reader::from_path(d.join("report/runs.csv"))
        .unwrap()
        .deserialize()
        .map(|r| r.unwrap())
        .collect();
    assert!(
        runs.iter()
            .any(|r| r.kind == "train-policy" && r.inputs.contains("model-b10"))
    );
    assert!(
        runs.iter()
            .all(|r| r.kind != "train-model" || r.config_hash.len() == 16)
    );
    let long: Vec<MetricRow> = csv::Reader::from_path(d.join("report/metrics_long.csv"))
        .unwrap()
        .deserialize()
        .map(|r| r.unwrap())
        .collect();
    let members: std::collections::BTreeSet<u32> = long
        .iter()
        .filter(|m| m.metric == "holdout_mse")
        .filter_map(|m| m.member)
        .collect();
    assert_eq!(members.len(), 7);
    assert!(
        long.iter()
            .any(|m| m.metric == "risk" && !m.domain.is_empty())
    );
    assert!(
        long.iter()
            .any(|m| m.metric == "elite" && m.stage.starts_with("phase"))
    );
    assert!(
        long.iter()
            .any(|m| m.kind == "train-policy" && m.metric == "eval_return_mean")
    );
    // Every table in long form too, its keys typed as the wide table's.
    #[derive(serde::Deserialize)]
    struct PolicyLong {
        dataset: String,
        lambda: f64,
        horizon: u64,
        beta: f64,
        metric: String,
        value: f64,
    }
    let pl: Vec<PolicyLong> = csv::Reader::from_path(d.join("report/policies_long.csv"))
        .unwrap()
        .deserialize()
        .map(|r| r.unwrap())
        .collect();
    assert!(
        pl.iter()
            .any(|r| r.metric == "attempted" && r.beta == 0.0 && r.value == 2.0)
    );
    assert!(
        pl.iter()
            .all(|r| !r.dataset.is_empty() && r.lambda >= 0.0 && r.horizon > 0)
    );
    let text = std::fs::read_to_string(d.join("report/metrics_long.csv")).unwrap();
    let value_col = text
        .lines()
        .next()
        .unwrap()
        .split(',')
        .position(|c| c == "value")
        .unwrap();
    assert!(
        text.lines()
            .skip(1)
            .all(|l| l.rsplit(',').next().unwrap().contains(['.', 'e', 'N', 'i'])),
        "a value written as an integer (column {value_col})"
    );
    for h in [
        "## Demonstrators",
        "## Dynamics models: training",
        "## Dynamics models: accuracy",
        "## Policies (MOPO",
        "out-of-distribution rollout starts",
    ] {
        assert!(md.contains(h), "missing section {h}");
    }
    for p in [
        "demo_learning_curves",
        "loglik_per_set",
        "policy_learning_curves",
        "trace_q",
        "trace_penalty",
        "trace_penalised_reward",
    ] {
        for ext in ["png", "svg", "pdf"] {
            let f = d.join(format!("report/plots/{p}.{ext}"));
            assert!(f.exists(), "{p}.{ext}");
        }
        let pdf = std::fs::read(d.join(format!("report/plots/{p}.pdf"))).unwrap();
        assert!(
            pdf.starts_with(b"%PDF-") && pdf.ends_with(b"%%EOF\n"),
            "{p}.pdf"
        );
        assert!(md.contains(&format!("plots/{p}.png")));
    }
}

#[test]
fn report_and_eval_never_touch_other_files_or_runs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let runs = d.join("runs");
    let run = runs.join("model-x");
    std::fs::create_dir_all(&run).unwrap();
    mopo_rex::run::RunInfo::new("train-model", 0, 1)
        .finish(
            &run,
            &mopo_rex::run::Ending::Completed,
            3,
            std::time::Instant::now(),
        )
        .unwrap();
    std::fs::write(run.join("model.h5"), b"not read here").unwrap();
    std::fs::write(runs.join("notes.txt"), b"mine").unwrap();
    // `report runs --out runs` only adds its files: the run folders and other files stay.
    ok(&["report", "runs", "--out", "runs"], d);
    assert!(run.join("model.h5").exists() && runs.join("notes.txt").exists());
    assert!(runs.join("report.md").exists() && runs.join("plots").is_dir());
    ok(&["report", "runs", "--out", "runs"], d);
    // A run's own folder is not a report folder, nor an eval output folder.
    bin()
        .current_dir(d)
        .args(["report", "runs", "--out", "runs/model-x"])
        .assert()
        .failure()
        .stderr(predicates::str::contains("run directory"));
    bin()
        .current_dir(d)
        .args([
            "eval",
            "models",
            "--models",
            "runs/model-x",
            "--datasets",
            "x.h5",
        ])
        .args(["--out", "runs/model-x"])
        .assert()
        .failure()
        .stderr(predicates::str::contains("holds a train-model run"));
    assert!(!d.join("runs/model-x/scores.csv").exists());
    assert!(run.join("model.h5").exists());
    let info = mopo_rex::run::RunInfo::read(&run).unwrap();
    assert_eq!(
        (info.kind.as_str(), info.status.as_str()),
        ("train-model", "completed")
    );
}

#[test]
fn the_report_checks_what_it_reads_and_replaces_only_its_own_files() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let runs = d.join("runs");
    // A model run recorded as completed whose files do not read.
    let broken = runs.join("model-broken");
    std::fs::create_dir_all(&broken).unwrap();
    mopo_rex::run::RunInfo::new("train-model", 0, 1)
        .finish(
            &broken,
            &mopo_rex::run::Ending::Completed,
            3,
            std::time::Instant::now(),
        )
        .unwrap();
    std::fs::write(broken.join("model.h5"), b"cut short").unwrap();
    // A policy run still being written by a live process (this test's).
    let live = runs.join("policy-live");
    std::fs::create_dir_all(&live).unwrap();
    mopo_rex::run::RunInfo::new("train-policy", 0, 1)
        .write(&live)
        .unwrap();
    let report = d.join("report");
    std::fs::create_dir_all(report.join("plots")).unwrap();
    std::fs::write(report.join("plots/mine.png"), b"mine").unwrap();
    ok(&["report", "runs", "--out", "report"], d);
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        md.contains("**Problems**") && md.contains("model.h5"),
        "{md}"
    );
    assert!(
        md.contains("**Still running**") && md.contains("policy-live"),
        "{md}"
    );
    let first: Vec<String> = std::fs::read_to_string(report.join("manifest.txt"))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    assert!(first.iter().any(|f| f == "report.md"));
    // A file the last report wrote and this one does not is removed; the user's is not.
    std::fs::write(report.join("stale_table.csv"), b"a\n1\n").unwrap();
    let mut listed = first.clone();
    listed.push("stale_table.csv".into());
    listed.push("../outside.txt".into());
    std::fs::write(d.join("outside.txt"), b"keep").unwrap();
    std::fs::write(report.join("manifest.txt"), listed.join("\n")).unwrap();
    ok(&["report", "runs", "--out", "report"], d);
    assert!(!report.join("stale_table.csv").exists());
    assert!(report.join("plots/mine.png").exists() && d.join("outside.txt").exists());
    for f in &first {
        assert!(report.join(f).exists(), "{f}");
    }
}
