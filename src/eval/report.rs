//! The study's tables and figures from run directories alone: from the runs as
//! [`super::gather`] reads them (`run.json`, `config.toml`, `metrics.csv`, `summary.json`,
//! `inputs.json`, snapshots and `eval` outputs) it groups runs by their resolved configs and
//! writes `report.md`, one CSV per table and PNG/SVG plots. Nothing is retrained.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::gather::{
    ModelIndex, ModelRow, PolicyRun, RunEntry, eval_scores, model_groups, policy_runs,
    scan_with_problems, set_score,
};
use super::model_eval::{ModelSummary, SetScore, summarize};
use super::plot;
use crate::env::{MAX_EPISODE_STEPS, Task};
use crate::io::table::{Cell, Col, TypedTable, mean_std};
use crate::policy::online::DemoConfig;
use crate::policy::snapshot::PolicySnapshot;
use crate::run::RunStatus;
use crate::run::records::{self, DemoStepRecord, ModelEpochRecord, PolicyEpochRecord, RecordError};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {problem}")]
    Run { path: PathBuf, problem: String },
    #[error("plot {name}: {problem}")]
    Plot { name: String, problem: String },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

fn read_toml<T: serde::de::DeserializeOwned>(dir: &Path) -> Result<T, ReportError> {
    crate::config::load(&dir.join(crate::run::CONFIG_TOML)).map_err(|e| ReportError::Run {
        path: dir.to_path_buf(),
        problem: e.to_string(),
    })
}

impl From<RecordError> for ReportError {
    fn from(e: RecordError) -> ReportError {
        ReportError::Run {
            path: e.path,
            problem: e.problem,
        }
    }
}

pub struct Report {
    pub markdown: String,
    pub tables: BTreeMap<String, TypedTable>,
    /// Model groups (data, β) whose every completed model kept no REx-phase weights.
    pub erm_only: std::collections::BTreeSet<(String, String)>,
}

fn plot_err(name: &str) -> impl Fn(Box<dyn std::error::Error + Send + Sync>) -> ReportError + '_ {
    move |e| ReportError::Plot {
        name: name.to_string(),
        problem: e.to_string(),
    }
}

/// Builds every table and plot into `out` (a fresh directory): one section after another.
pub fn build(root: &Path, out: &Path) -> Result<Report, ReportError> {
    std::fs::create_dir_all(out.join("plots"))?;
    let (mut runs, unreadable) = scan_with_problems(root);
    for p in &unreadable {
        eprintln!("warning: skipping a run with an unreadable run.json: {p}");
    }
    let problems = fail_unreadable_outputs(&mut runs);
    let mut rep = Report {
        markdown: format!(
            "# mopo-rex report\n\nRuns found under `{}`: {}.\n\n",
            root.display(),
            runs.len()
        ),
        tables: BTreeMap::new(),
        erm_only: Default::default(),
    };
    if !unreadable.is_empty() {
        rep.markdown.push_str(&format!(
            "**Skipped, unreadable run.json**: {}.\n\n",
            unreadable.join("; ")
        ));
    }
    if !problems.is_empty() {
        rep.markdown.push_str(&format!(
            "**Problems** (runs recorded as completed whose files do not read; counted as failed in the tables): {}.\n\n",
            problems.join("; ")
        ));
    }
    rep.markdown.push_str(&run_notes(&runs));
    demonstrators(&runs, out, &mut rep)?;
    let models = model_training(&runs, out, &mut rep)?;
    model_accuracy(&runs, &models, out, &mut rep)?;
    policies(&runs, out, &mut rep)?;
    policy_evaluations(&runs, &mut rep);
    let skips = skipped(root);
    not_run_here(&skips, &mut rep);
    beside_the_thesis(&runs, &skips, &mut rep)?;
    let tidy = |e: csv::Error| ReportError::Run {
        path: out.to_path_buf(),
        problem: format!("writing the long-form CSVs: {e}"),
    };
    super::tidy::write_runs(root, &runs, out).map_err(tidy)?;
    super::tidy::write_metrics_long(root, &runs, out).map_err(tidy)?;
    rep.markdown.push_str("\n## Long-form files\n\n`runs.csv` lists every run (kind, task, config hash, seed, status, inputs); `metrics_long.csv` holds every training run's metrics one value a row (`run, kind, stage, seed, step, metric, member, domain, value`), per-member and per-domain columns as rows of their own.\n");
    Ok(rep)
}

/// A run counts as completed only when its files read: one whose weights, summary or metrics
/// are broken is counted as failed, and named (the returned problems).
fn fail_unreadable_outputs(runs: &mut [RunEntry]) -> Vec<String> {
    let mut problems = Vec::new();
    for r in runs.iter_mut() {
        if let Some(p) = crate::eval::gather::output_problem(r) {
            eprintln!("warning: {}: {p}; counted as failed", r.dir.display());
            problems.push(format!("`{}`: {p}", r.dir.display()));
            r.info.status = crate::run::RunStatus::Failed;
            r.info.message = format!("its files do not read: {p}");
        }
    }
    problems
}

/// The notes on runs that are still running, interrupted, or ended without their result.
fn run_notes(runs: &[RunEntry]) -> String {
    use crate::run::Observed;
    let mut md = String::new();
    let at_step = |r: &RunEntry| format!("`{}` (step {})", r.dir.display(), r.info.step);
    let live: Vec<String> = runs
        .iter()
        .filter(|r| r.info.observed() == Observed::Recorded(RunStatus::Running))
        .map(at_step)
        .collect();
    if !live.is_empty() {
        md.push_str(&format!(
            "**Still running** (counted as attempted, not completed, until they end): {}.\n\n",
            live.join(", ")
        ));
    }
    let interrupted: Vec<String> = runs
        .iter()
        .filter(|r| r.info.observed() == Observed::Interrupted)
        .map(at_step)
        .collect();
    if !interrupted.is_empty() {
        md.push_str(&format!(
            "**Interrupted runs** (status running, process gone; continue them with `--resume`): {}.\n\n",
            interrupted.join(", ")
        ));
    }
    // Failed and diverged runs count in the tables' completed/attempted; here they are named.
    let ended: Vec<String> = runs
        .iter()
        .filter(|r| {
            matches!(
                r.info.observed(),
                Observed::Recorded(RunStatus::Failed | RunStatus::Diverged)
            )
        })
        .map(|r| {
            let why = r.info.message.trim();
            format!(
                "`{}` ({}{}{})",
                r.dir.display(),
                r.info.status,
                if why.is_empty() { "" } else { ": " },
                why
            )
        })
        .collect();
    if !ended.is_empty() {
        md.push_str(&format!(
            "**Runs that ended without their result** (failed or diverged; counted as attempted in the tables): {}.

",
            ended.join("; ")
        ));
    }
    md
}

/// D4RL's normalised score is defined for 1000-step episodes (its reference returns are).
const D4RL_EPISODE_STEPS: usize = MAX_EPISODE_STEPS;
const SHORT_EPISODES_MARK: &str = "†";

/// The D4RL score of `task`'s mean return `m` over `steps`-step episodes, marked (and the
/// table given a footnote) when the episodes are not 1000 steps long.
pub(crate) fn d4rl_cell(t: &mut TypedTable, task: Task, m: f64, steps: usize) -> Cell {
    if !m.is_finite() {
        return Cell::missing();
    }
    let c = Cell::Fixed(task.d4rl_score(m), 1);
    if steps == D4RL_EPISODE_STEPS {
        return c;
    }
    t.note(format!(
        "{SHORT_EPISODES_MARK} computed on episodes of {steps} steps, not 1000: D4RL scores are \
         defined for 1000-step episodes (their reference returns are), so these are not \
         comparable with published ones."
    ));
    Cell::Marked(Box::new(c), SHORT_EPISODES_MARK.into())
}

/// A demonstrator's name from its run directory (`demo-NAME-sSEED` as the pipeline names it).
fn demo_name(dir: &Path, seed: u64) -> String {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let short = name.strip_prefix("demo-").unwrap_or(&name);
    let short = short.strip_suffix(&format!("-s{seed}")).unwrap_or(short);
    if short.is_empty() {
        name
    } else {
        short.to_string()
    }
}

/// Number of distinct values.
fn distinct<T: Ord + Clone>(xs: impl IntoIterator<Item = T>) -> usize {
    xs.into_iter()
        .collect::<std::collections::BTreeSet<T>>()
        .len()
}

/// Demonstrator snapshots' returns by demonstrator, flavour and step, and their learning
/// curves.
fn demonstrators(runs: &[RunEntry], out: &Path, rep: &mut Report) -> Result<(), ReportError> {
    let md = &mut rep.markdown;
    let tables = &mut rep.tables;
    // (demonstrator, flavour, step) → (seed, return, episode steps) per run.
    type Key = (String, String, u64);
    let mut demo: BTreeMap<Key, Vec<(u64, f64, usize, Task)>> = BTreeMap::new();
    let mut curves = Vec::new();
    for r in runs.iter().filter(|r| r.info.kind == "train-demo") {
        let Ok(cfg) = read_toml::<DemoConfig>(&r.dir) else {
            continue;
        };
        let (flavour, seed) = (cfg.train.flavour.name().to_string(), cfg.train.seed);
        let name = demo_name(&r.dir, seed);
        if let Ok(rd) = std::fs::read_dir(r.dir.join("snapshots")) {
            for e in rd.filter_map(|e| e.ok()) {
                if let Ok(s) = PolicySnapshot::load(&e.path()) {
                    demo.entry((name.clone(), flavour.clone(), s.meta.training_steps))
                        .or_default()
                        .push((
                            seed,
                            s.meta.eval_return_mean,
                            cfg.train.max_episode_steps,
                            cfg.train.env,
                        ));
                }
            }
        }
        let m: Vec<DemoStepRecord> = records::read(&r.dir.join(crate::run::METRICS_CSV))?;
        let pts: Vec<(f64, f64)> = m
            .iter()
            .filter_map(|row| Some((row.step as f64, row.eval_return_mean?)))
            .collect();
        curves.push((format!("{name} ({flavour}, seed {seed})"), pts));
    }
    let mut t = TypedTable::new(vec![
        Col::new("demonstrator", "demonstrator"),
        Col::new("flavour", "flavour"),
        Col::key("snapshot step", "snapshot_step"),
        Col::mean_std("eval return (mean ± std over runs)", "eval_return"),
        Col::new("D4RL score", "d4rl_score"),
        Col::new("episode steps", "episode_steps"),
        Col::new("seeds", "seeds"),
        Col::new("runs", "runs"),
    ]);
    for ((name, fl, step), v) in &demo {
        let rets: Vec<f64> = v.iter().map(|x| x.1).collect();
        let (m, _) = mean_std(&rets);
        // Runs of one demonstrator share their config, so one episode length.
        let steps = v.iter().map(|x| x.2).max().unwrap_or(D4RL_EPISODE_STEPS);
        let task = v.first().map(|x| x.3).unwrap_or_default();
        let score = d4rl_cell(&mut t, task, m, steps);
        t.push(vec![
            name.as_str().into(),
            fl.as_str().into(),
            Cell::Int(*step as i64),
            Cell::mean_std(&rets, Some(1)),
            score,
            Cell::Int(steps as i64),
            Cell::Int(distinct(v.iter().map(|x| x.0)) as i64),
            Cell::Int(v.len() as i64),
        ]);
    }
    md.push_str(
        "## Demonstrators\n\nDeterministic evaluation return of each snapshot (mean over its evaluation episodes), mean ± std over runs; seeds counts the distinct seeds among them.\n\n",
    );
    md.push_str(&t.to_markdown());
    if !curves.is_empty() {
        plot::lines(
            &out.join("plots/demo_learning_curves"),
            "Demonstrator training (SAC, deterministic evaluation)",
            "env steps",
            "return (mean over evaluation episodes)",
            &curves,
        )
        .map_err(plot_err("demo"))?;
        md.push_str("\n![demonstrator learning curves](plots/demo_learning_curves.png)\n");
    }
    tables.insert("demonstrators".to_string(), t);

    Ok(())
}

/// Per epoch, the mean over `rows` of `value`.
fn epoch_curve(rows: &[&ModelRow], value: impl Fn(&ModelEpochRecord) -> f64) -> Vec<(f64, f64)> {
    let mut by_epoch: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for r in rows {
        for m in &r.metrics {
            by_epoch.entry(m.epoch).or_default().push(value(m));
        }
    }
    by_epoch
        .into_iter()
        .map(|(e, v)| (e as f64, mean_std(&v).0))
        .collect()
}

/// The mean of an epoch's per-member holdout MSEs.
fn member_mean(m: &ModelEpochRecord) -> f64 {
    m.holdout_mse.iter().sum::<f64>() / m.holdout_mse.len().max(1) as f64
}

fn model_training_table() -> TypedTable {
    TypedTable::new(vec![
        Col::new("data", "data"),
        Col::new("objective", "objective"),
        Col::new("β", "beta"),
        Col::new("k", "rex_epochs_multiplier"),
        Col::new("seeds", "seeds"),
        Col::new("runs", "runs"),
        Col::new("epochs (ERM + REx)", "epochs_mean"),
        Col::mean_std("elite holdout MSE", "elite_holdout_mse"),
        Col::new("members on phase-1 weights", "phase1_members_mean"),
        Col::completed(),
    ])
}

/// One group's row of the training table, from its runs `v` and the completed ones among them.
fn model_training_row(key: [&str; 4], v: &[ModelRow], done: &[&ModelRow]) -> Vec<Cell> {
    let [data, obj, beta, k] = key;
    let (em, _) = mean_std(&done.iter().map(|x| x.epochs).collect::<Vec<_>>());
    let mses: Vec<f64> = done.iter().map(|x| x.elite_mse).collect();
    let (p1, _) = mean_std(&done.iter().map(|x| x.phase1_members).collect::<Vec<_>>());
    let opt = |x: f64| {
        if x.is_finite() {
            Cell::Fixed(x, 1)
        } else {
            Cell::missing()
        }
    };
    vec![
        data.into(),
        obj.into(),
        beta.into(),
        k.into(),
        Cell::Int(distinct(v.iter().map(|x| x.seed)) as i64),
        Cell::Int(v.len() as i64),
        opt(em),
        Cell::mean_std(&mses, None),
        opt(p1),
        Cell::Count {
            done: done.len(),
            of: v.len(),
        },
    ]
}

/// Model training runs grouped by (data, objective, β, k): epochs, elite holdout MSE, members
/// kept on phase-1 weights, and the loss terms and holdout MSE per epoch through the phase
/// switch.
fn model_training(
    runs: &[RunEntry],
    out: &Path,
    rep: &mut Report,
) -> Result<ModelIndex, ReportError> {
    let md = &mut rep.markdown;
    let mut t = model_training_table();
    let (groups, index) = model_groups(runs)?;
    let (mut sums, mut vars, mut holdout) = (Vec::new(), Vec::new(), Vec::new());
    for ((data, obj, beta, k), v) in &groups {
        let done: Vec<&ModelRow> = v
            .iter()
            .filter(|x| x.status == RunStatus::Completed)
            .collect();
        t.push(model_training_row([data, obj, beta, k], v, &done));
        let label = format!("{data} {obj} β={beta} k={k}");
        let band = |value: fn(&ModelEpochRecord) -> f64| plot::Band {
            name: format!("{label} (n = {})", done.len()),
            color: holdout.len(),
            dashed: false,
            pts: epoch_curve(&done, value)
                .into_iter()
                .map(|(x, y)| (x, y, 0.0))
                .collect(),
            n: 1,
        };
        sums.push(band(|m| m.sum_risks));
        vars.push(band(|m| m.var_risks));
        holdout.push((label, epoch_curve(&done, member_mean)));
    }
    md.push_str("\n## Dynamics models: training\n\nMembers on phase-1 weights: how many of the ensemble's members end on a phase-1 snapshot because their phase-2 holdout metric (Σ_e MSE_e + β·Var_e MSE_e) never beat their phase-1 best (mean over seeds).\n\n");
    md.push_str(&t.to_markdown());
    for ((data, obj, beta, k), v) in &groups {
        let done: Vec<&ModelRow> = v
            .iter()
            .filter(|x| x.status == RunStatus::Completed)
            .collect();
        let all_phase1 = !done.is_empty()
            && done
                .iter()
                .all(|x| x.members > 0.0 && x.phase1_members == x.members);
        if all_phase1 && beta != "0" && obj != "erm" {
            let (which, are) = if done.len() == 1 {
                ("the completed model".to_string(), "it is an ERM model")
            } else {
                (
                    format!("all {} completed models", done.len()),
                    "they are ERM models",
                )
            };
            rep.markdown.push_str(&format!(
                "\n**{data} {obj} β = {beta} (k = {k})**: every member of {which} kept its \
                 phase-1 (ERM) weights — the REx phase never beat a member's phase-1 holdout \
                 metric, so {are}, and the policies trained on it test ERM, not β = {beta}.\n"
            ));
            rep.erm_only.insert((data.clone(), beta.clone()));
        }
    }
    rep.tables.insert("model_training".to_string(), t);
    if holdout.iter().any(|s| !s.1.is_empty()) {
        // The two terms differ by orders of magnitude: a panel each, so neither hides.
        plot::panels(
            &out.join("plots/model_loss_terms"),
            "Model training: risk terms per epoch (mean over members and seeds)",
            "epoch (phase 1, then phase 2)",
            "per-member risk term (Gaussian NLL, MOPO form)",
            &[
                plot::Panel {
                    title: "sum of risks Σ_e R_e".into(),
                    bands: sums,
                },
                plot::Panel {
                    title: "variance of risks Var_e R_e".into(),
                    bands: vars,
                },
            ],
        )
        .map_err(plot_err("model_loss_terms"))?;
        plot::lines(
            &out.join("plots/model_holdout_mse"),
            "Model training: pooled holdout MSE (mean over members and seeds)",
            "epoch (phase 1, then phase 2)",
            "holdout MSE",
            &holdout,
        )
        .map_err(plot_err("model_holdout_mse"))?;
        rep.markdown.push_str("\n![model loss terms](plots/model_loss_terms.png)\n\n![model holdout MSE](plots/model_holdout_mse.png)\n");
    }

    Ok(index)
}

/// Per model group (its data and β), the mean log-likelihood on each of `sets` (x = its index).
fn loglik_series(
    scores: &[SetScore],
    index: &ModelIndex,
    sets: &[String],
) -> Vec<(String, Vec<(f64, f64)>)> {
    let mut plane: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    for s in scores {
        let beta = index.beta.get(&s.model).map(|x| x.1).unwrap_or_default();
        let data = index.data.get(&s.model).cloned().unwrap_or_default();
        plane
            .entry(format!("{data} β = {beta}"))
            .or_default()
            .entry(s.set.clone())
            .or_default()
            .push(s.log_likelihood);
    }
    plane
        .iter()
        .map(|(b, per)| {
            (
                b.clone(),
                sets.iter()
                    .enumerate()
                    .filter_map(|(i, s)| per.get(s).map(|v| (i as f64, mean_std(v).0)))
                    .collect(),
            )
        })
        .collect()
}

/// Every model's ID/OOD accuracy (from `eval models` outputs), and the per-set plot.
fn model_accuracy(
    runs: &[RunEntry],
    index: &ModelIndex,
    out: &Path,
    rep: &mut Report,
) -> Result<(), ReportError> {
    let scores: Vec<SetScore> = eval_scores(runs)?.iter().map(set_score).collect();
    if scores.is_empty() {
        return Ok(());
    }
    let mut cols = vec![
        Col::new("model", "model"),
        Col::new("objective", "objective"),
        Col::new("β", "beta"),
    ];
    cols.extend(ModelSummary::columns());
    let mut t = TypedTable::new(cols);
    let mut summaries = summarize(&scores);
    summaries.sort_by(|a, b| a.model.cmp(&b.model));
    for m in summaries {
        let (obj, beta) = index.beta.get(&m.model).cloned().unwrap_or_default();
        let mut row = vec![m.model.as_str().into(), obj.into(), beta.to_string().into()];
        row.extend(m.typed_cells());
        t.push(row);
    }
    let mut sets: Vec<String> = scores.iter().map(|s| s.set.clone()).collect();
    sets.sort();
    sets.dedup();
    let md = &mut rep.markdown;
    md.push_str("\n## Dynamics models: accuracy on evaluation sets\n\nMSE = mean over elites of each elite's MSE of (Δobs, reward), as the thesis's scoring (the MSE of the elites' mean prediction is in eval-models/scores.csv, `mse_of_elite_mean`); log-likelihood = per row Σ over the obs + 1 outputs (18 for HalfCheetah and Walker2d, 12 for Hopper) of log N(t; μ_e, σ_e²), mean over elites and rows. ID = the set's demonstrator is among the model's training domains.\n\n");
    md.push_str(&t.to_markdown());
    rep.tables.insert("model_accuracy".to_string(), t);
    plot::category_points_symlog(
        &out.join("plots/loglik_per_set"),
        "Log-likelihood per evaluation set (mean over seeds)",
        &super::model_eval::id_labels(&sets, &scores),
        "log-likelihood per row (nats, symmetric log axis)",
        &loglik_series(&scores, index, &sets),
    )
    .map_err(plot_err("loglik_per_set"))?;
    md.push_str("\n![log-likelihood per evaluation set](plots/loglik_per_set.png)\n");
    Ok(())
}

type PolicyKey = (String, String, String, usize, String);

fn policies_table() -> TypedTable {
    TypedTable::new(vec![
        Col::new("dataset", "dataset"),
        Col::new("λ", "lambda"),
        Col::key("h", "horizon"),
        Col::new("β", "beta"),
        Col::mean_std("final return (mean ± std)", "final_return"),
        Col::new("D4RL score", "d4rl_score"),
        Col::new("episode steps", "episode_steps"),
        Col::new("seeds", "seeds"),
        Col::completed(),
        Col::new("Q blow-ups", "q_blowups"),
    ])
}

fn policies_ood_table() -> TypedTable {
    TypedTable::new(vec![
        Col::new("dataset", "dataset"),
        Col::new("rollout starts", "rollout_starts"),
        Col::new("λ", "lambda"),
        Col::key("h", "horizon"),
        Col::new("β", "beta"),
        Col::mean_std("final return (mean ± std)", "final_return"),
        Col::new("seeds", "seeds"),
        Col::completed(),
        Col::new("Q blow-ups", "q_blowups"),
    ])
}

/// One group's row: of `t` when its rollouts start from its own data, else of `t_ood`.
fn push_policy_row(t: &mut TypedTable, t_ood: &mut TypedTable, key: &PolicyKey, v: &[&PolicyRun]) {
    let (data, start, lambda, h, beta) = key;
    let done: Vec<f64> = v
        .iter()
        .filter(|p| p.status == RunStatus::Completed)
        .map(|p| p.final_return)
        .collect();
    let (m, _) = mean_std(&done);
    let ca = Cell::Count {
        done: done.len(),
        of: v.len(),
    };
    let qb = Cell::Int(v.iter().filter(|p| p.q_blowup).count() as i64);
    let seeds = Cell::Int(distinct(v.iter().map(|p| p.seed)) as i64);
    if data == start {
        let steps = v
            .iter()
            .map(|p| p.episode_steps)
            .max()
            .unwrap_or(D4RL_EPISODE_STEPS);
        let task = v.first().map(|p| p.task).unwrap_or_default();
        let score = d4rl_cell(t, task, m, steps);
        t.push(vec![
            data.as_str().into(),
            lambda.as_str().into(),
            Cell::Int(*h as i64),
            beta.as_str().into(),
            Cell::mean_std(&done, Some(1)),
            score,
            Cell::Int(steps as i64),
            seeds,
            ca,
            qb,
        ]);
    } else {
        t_ood.push(vec![
            data.as_str().into(),
            start.as_str().into(),
            lambda.as_str().into(),
            Cell::Int(*h as i64),
            beta.as_str().into(),
            Cell::mean_std(&done, Some(1)),
            seeds,
            ca,
            qb,
        ]);
    }
}

/// The traces plotted per policy group: (value, title, file, y label).
type Trace = (
    fn(&PolicyEpochRecord) -> f64,
    &'static str,
    &'static str,
    &'static str,
);

const TRACES: [Trace; 3] = [
    (
        |m| m.q_mean,
        "Mean Q-value during training",
        "trace_q",
        "mean Q-value",
    ),
    (
        |m| m.penalty_mean,
        "Mean MOPO penalty (unscaled) of the rollouts",
        "trace_penalty",
        "mean penalty u(s, a) (unscaled)",
    ),
    (
        |m| m.penalised_reward_mean,
        "Mean penalised reward of the rollouts",
        "trace_penalised_reward",
        "mean penalised reward r − λu",
    ),
];

/// The learning curves and the Q, penalty and penalised-reward traces of the groups, each as
/// small multiples (see [`curve_panels`]).
fn policy_plots(
    groups: &BTreeMap<PolicyKey, Vec<&PolicyRun>>,
    out: &Path,
    md: &mut String,
) -> Result<(), ReportError> {
    let steps = groups
        .values()
        .flatten()
        .map(|p| p.episode_steps)
        .max()
        .unwrap_or(D4RL_EPISODE_STEPS);
    plot::panels(
        &out.join("plots/policy_learning_curves"),
        "MOPO learning curves (mean ± std over seeds; dashed: λ = 0, MBPO)",
        "SAC updates",
        &format!("return ({steps}-step episodes)"),
        &curve_panels(groups, |m| m.eval_return_mean),
    )
    .map_err(plot_err("policy curves"))?;
    md.push_str("\n![policy learning curves](plots/policy_learning_curves.png)\n");
    for (value, title, file, y_label) in TRACES {
        plot::panels(
            &out.join(format!("plots/{file}")),
            &format!("{title} (mean ± std over seeds; dashed: λ = 0)"),
            "SAC updates",
            y_label,
            &curve_panels(groups, value),
        )
        .map_err(plot_err(file))?;
        md.push_str(&format!("\n![{title}](plots/{file}.png)\n"));
    }
    Ok(())
}

/// Policy runs grouped by (data, starts, λ, h, β): final returns, learning curves, traces.
fn policies(runs: &[RunEntry], out: &Path, rep: &mut Report) -> Result<(), ReportError> {
    let pruns = policy_runs(runs)?;
    let mut groups: BTreeMap<PolicyKey, Vec<&PolicyRun>> = BTreeMap::new();
    for p in &pruns {
        groups
            .entry((
                p.dataset.clone(),
                p.start.clone(),
                format!("{}", p.lambda),
                p.horizon,
                format!("{}", p.beta),
            ))
            .or_default()
            .push(p);
    }
    let (mut t, mut t_ood) = (policies_table(), policies_ood_table());
    for (key, v) in &groups {
        push_policy_row(&mut t, &mut t_ood, key, v);
    }
    let md = &mut rep.markdown;
    md.push_str("\n## Policies (MOPO; λ = 0 is MBPO)\n\nFinal-epoch return in the real env (deterministic evaluation episodes of the run), mean ± std over the completed runs; seeds counts the distinct seeds among the attempted runs; completed/attempted counts as not completed the runs whose policy can no longer act (non-finite parameters, actions or losses: the thesis's rule); a run whose Q values ran away but still acted completed and is counted under Q blow-ups.\n\n");
    md.push_str(&t.to_markdown());
    for line in policy_notes(&groups, &rep.erm_only) {
        rep.markdown.push_str(&line);
    }
    let md = &mut rep.markdown;
    md.push_str("\n## Policies with out-of-distribution rollout starts\n\n");
    md.push_str(&t_ood.to_markdown());
    rep.tables.insert("policies".to_string(), t);
    rep.tables.insert("policies_ood_starts".to_string(), t_ood);
    if !groups.is_empty() {
        policy_plots(&groups, out, md)?;
    }
    Ok(())
}

/// Curves of an epoch metric as small multiples: a panel per data set (and rollout starts), a
/// colour per β, dashed for λ = 0 (MBPO), each arm's mean over seeds with a ±std band.
fn curve_panels(
    groups: &BTreeMap<PolicyKey, Vec<&PolicyRun>>,
    value: fn(&PolicyEpochRecord) -> f64,
) -> Vec<plot::Panel> {
    let mut betas: Vec<f64> = groups.keys().filter_map(|k| k.4.parse().ok()).collect();
    betas.sort_by(f64::total_cmp);
    betas.dedup();
    let mut panels: BTreeMap<(String, String), Vec<plot::Band>> = BTreeMap::new();
    for ((data, start, lambda, h, beta), v) in groups {
        let color = beta
            .parse::<f64>()
            .ok()
            .and_then(|b| betas.iter().position(|&x| x == b))
            .unwrap_or(0);
        let n = distinct(v.iter().map(|p| p.seed));
        panels
            .entry((data.clone(), start.clone()))
            .or_default()
            .push(plot::Band {
                name: format!("β = {beta}, λ = {lambda}, h = {h} (n = {n})"),
                color,
                dashed: lambda == "0",
                pts: step_band(v, value),
                n,
            });
    }
    panels
        .into_iter()
        .map(|((data, start), bands)| plot::Panel {
            title: if data == start {
                format!("data {data}")
            } else {
                format!("data {data}, rollout starts {start}")
            },
            bands,
        })
        .collect()
}

/// Per step, the mean and std over `runs` of `value`.
fn step_band(runs: &[&PolicyRun], value: fn(&PolicyEpochRecord) -> f64) -> Vec<(f64, f64, f64)> {
    let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for p in runs {
        for row in &p.metrics {
            by_step.entry(row.step).or_default().push(value(row));
        }
    }
    by_step
        .into_iter()
        .map(|(k, v)| {
            let (m, s) = mean_std(&v);
            (k as f64, m, if s.is_finite() { s } else { 0.0 })
        })
        .collect()
}

/// What the policy table cannot say: groups trained on models that kept no REx-phase weights,
/// and groups whose MOPO penalty did not move over training (the model's variance bounds
/// saturated: λ·u then lowers every model reward alike and steers the policy nowhere).
fn policy_notes(
    groups: &BTreeMap<PolicyKey, Vec<&PolicyRun>>,
    erm_only: &std::collections::BTreeSet<(String, String)>,
) -> Vec<String> {
    let mut out = Vec::new();
    for ((data, start, lambda, h, beta), v) in groups {
        let group = format!("{data} λ = {lambda} h = {h} β = {beta}");
        let group = if data == start {
            group
        } else {
            format!("{group} (starts {start})")
        };
        if erm_only.contains(&(data.clone(), beta.clone())) {
            out.push(format!(
                "\n**{group}**: trained on β = {beta} models that kept only ERM weights (see \
                 the models' training above): its row compares ERM models, not REx.\n"
            ));
        }
        let penalties: Vec<f64> = v
            .iter()
            .flat_map(|p| p.metrics.iter().map(|m| m.penalty_mean))
            .filter(|x| x.is_finite())
            .collect();
        let lo = penalties.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = penalties.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if penalties.len() >= 2 && lambda != "0" && hi - lo <= 1e-4 * hi.abs().max(1e-12) {
            out.push(format!(
                "\n**{group}**: the MOPO penalty stayed at {hi:.4} over every epoch and run: \
                 the model's variances sit at their bounds, so λ·u lowers every model reward \
                 alike and does not keep the policy from uncertain states (λ > 0 acts here as \
                 MBPO with a reward offset).\n"
            ));
        }
    }
    out
}

/// What `pipeline` recorded as not run (D4RL stages without the files).
fn skipped(root: &Path) -> Vec<crate::run::Skip> {
    let path = root.join(crate::run::SKIPPED_CSV);
    let Ok(mut r) = csv::Reader::from_path(&path) else {
        return Vec::new();
    };
    r.deserialize().filter_map(|x| x.ok()).collect()
}

fn not_run_here(skips: &[crate::run::Skip], rep: &mut Report) {
    if skips.is_empty() {
        return;
    }
    let md = &mut rep.markdown;
    md.push_str(
        "
## Not run here

Parts of the study that `pipeline` skipped; the cells they feed are marked below.

| stage | what | feeds | why |
|---|---|---|---|
",
    );
    for s in skips {
        md.push_str(&format!(
            "| {} | {} | {} | {} |
",
            s.stage, s.what, s.feeds, s.why
        ));
    }
}

/// The thesis's published values beside this run's (Tables 3.1–6.4, B.1).
fn beside_the_thesis(
    runs: &[RunEntry],
    skips: &[crate::run::Skip],
    rep: &mut Report,
) -> Result<(), ReportError> {
    let tables: std::collections::BTreeSet<String> = skips
        .iter()
        .flat_map(|s| super::thesis::table_ids(&s.feeds))
        .collect();
    let ood_without_d4rl = skips.iter().any(|s| s.stage == "eval");
    let t = super::thesis::beside_with_skips(
        &super::thesis::cells_from_runs(runs)?,
        &tables,
        ood_without_d4rl,
    );
    if t.rows.is_empty() {
        return Ok(());
    }
    rep.markdown.push_str("\n## Beside the thesis\n\nEach cell of this run that the thesis published (`assets/thesis_tables.toml`), with the difference in units of the pooled standard deviation √((s_run² + s_thesis²)/2): |difference| ≲ 1 reproduces within the spread. The thesis's numbers come from its full scale (3 seeds, 0.5M-update policies, 0.1M-row datasets); a reduced run is expected to differ where scale matters.\n\n");
    rep.markdown.push_str(&t.to_markdown());
    rep.tables.insert("thesis_comparison".to_string(), t);
    Ok(())
}

/// `eval policies` outputs, pasted as they are.
fn policy_evaluations(runs: &[RunEntry], rep: &mut Report) {
    let md = &mut rep.markdown;
    for r in runs.iter().filter(|r| r.info.kind == "eval-policies") {
        if let Ok(text) = std::fs::read_to_string(r.dir.join("policies.md")) {
            md.push_str(&format!("\n## Policy evaluation: `{}`\n\nReturns in the real env, in the policy's own model (learned reward, and the true reward of the predicted transitions).\n\n", r.dir.display()));
            md.push_str(&text);
        }
    }
}

/// The list of files the last report wrote into its folder, one relative path a line.
pub(crate) const MANIFEST: &str = "manifest.txt";

/// Builds the report in a temporary sibling directory, then moves each of its files into
/// `out` (one rename each) and lists them in [`MANIFEST`]. A file an earlier report wrote
/// (its manifest lists it) that this one does not is removed, so no table or plot of an
/// earlier study is left beside the new report; every other file of `out` is left alone. A
/// run's own folder is refused.
pub fn write(root: &Path, out: &Path) -> Result<Report, ReportError> {
    if out.join(crate::run::RUN_JSON).exists() {
        return Err(ReportError::Run {
            path: out.to_path_buf(),
            problem: "is a run directory (it has a run.json); write the report elsewhere".into(),
        });
    }
    let tmp = crate::io::atomic::temp_path_for(out);
    let report = match build(root, &tmp) {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    let moved = (|| -> Result<(), ReportError> {
        for (name, t) in &report.tables {
            t.write_csv(&tmp.join(format!("{name}.csv")))?;
            crate::io::atomic::write_bytes(
                &tmp.join(format!("{name}_long.csv")),
                t.to_long_csv().as_bytes(),
            )?;
        }
        crate::io::atomic::write_bytes(&tmp.join("report.md"), report.markdown.as_bytes())?;
        std::fs::create_dir_all(out.join("plots"))?;
        let mut written = std::collections::BTreeSet::new();
        for sub in ["", "plots"] {
            for e in std::fs::read_dir(tmp.join(sub))? {
                let e = e?;
                if e.file_type()?.is_file() {
                    std::fs::rename(e.path(), out.join(sub).join(e.file_name()))?;
                    let name = e.file_name().to_string_lossy().into_owned();
                    written.insert(if sub.is_empty() {
                        name
                    } else {
                        format!("{sub}/{name}")
                    });
                }
            }
        }
        let earlier = std::fs::read_to_string(out.join(MANIFEST)).unwrap_or_default();
        for old in earlier.lines().map(str::trim).filter(|l| !l.is_empty()) {
            // Only plain names of the two folders a report writes: a hand-edited manifest
            // cannot reach outside `out`.
            let safe = !old.starts_with('/') && !old.split('/').any(|c| c == ".." || c.is_empty());
            if safe && !written.contains(old) {
                let _ = std::fs::remove_file(out.join(old));
            }
        }
        let list: String = written.iter().map(|w| format!("{w}\n")).collect();
        crate::io::atomic::write_bytes(&out.join(MANIFEST), list.as_bytes())?;
        Ok(())
    })();
    // Only the temporary directory, which this call made, is removed.
    let _ = std::fs::remove_dir_all(&tmp);
    moved.map(|()| report)
}
