use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::Subcommand;

use crate::data::hdf5_io;
use crate::dynamics::GaussianEnsemble;
use crate::env::HalfCheetah;
use crate::env::half_cheetah::d4rl_score;
use crate::eval::model_eval::{ModelSummary, SetScore, is_in_distribution, score, summarize};
use crate::eval::penalty::fit;
use crate::eval::plot;
use crate::eval::policy_eval::{model_returns, model_returns_counted};
use crate::eval::table::{Table, num, pm};
use crate::policy::evaluate::evaluate;
use crate::policy::snapshot::PolicySnapshot;
use crate::run_dir::{RunInfo, write_text};

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Model accuracy on evaluation sets: MSE of the elite-mean prediction of (Δobs, reward) and
    /// the Gaussian log-likelihood of the truth (per row: sum over the 18 outputs of
    /// log N(t; μ_e, σ_e²), averaged over elites and rows). A set is in-distribution when its
    /// demonstrators are among the model's training domains.
    Models {
        /// Model run directories (or model.h5 files).
        #[arg(long, num_args = 1.., required = true)]
        models: Vec<PathBuf>,
        /// Evaluation datasets.
        #[arg(long, num_args = 1.., required = true)]
        datasets: Vec<PathBuf>,
        /// Output directory (scores.csv, models.csv/.md, plots).
        #[arg(long)]
        out: PathBuf,
    },
    /// Policy returns in the real env, in the policy's own model (learned and true reward), and
    /// in every given model (the cross-model matrix), with D4RL-normalised scores.
    Policies {
        /// train-policy run directories (or policy.h5 files / snapshot directories).
        #[arg(long, num_args = 1.., required = true)]
        policies: Vec<PathBuf>,
        /// Models for the cross-model matrix (default: each policy's own model).
        #[arg(long, num_args = 1..)]
        models: Vec<PathBuf>,
        /// Episodes per evaluation.
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Steps per episode.
        #[arg(long, default_value_t = 1000)]
        steps: usize,
        /// Seed of the start states.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory (policies.csv/.md, cross_model.csv, heatmap).
        #[arg(long)]
        out: PathBuf,
    },
    /// MOPO penalty against the true model error of a train-policy run: both normalised to
    /// [0, 1], least-squares line and R², scatter plot.
    Penalty {
        /// A train-policy run directory (reads penalty_error.csv).
        #[arg(long)]
        policy_run: PathBuf,
        /// Output directory (default: RUN/penalty_fit).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

pub fn run(c: EvalCommand) -> anyhow::Result<()> {
    match c {
        EvalCommand::Models {
            models,
            datasets,
            out,
        } => eval_models(&models, &datasets, &out),
        EvalCommand::Policies {
            policies,
            models,
            episodes,
            steps,
            seed,
            out,
        } => eval_policies(&policies, &models, episodes, steps, seed, &out),
        EvalCommand::Penalty { policy_run, out } => {
            let out = out.unwrap_or_else(|| policy_run.join("penalty_fit"));
            eval_penalty(&policy_run, &out)
        }
    }
}

/// A run's display name: its directory name.
pub fn run_name(p: &Path) -> String {
    let dir = if p.is_dir() {
        p
    } else {
        p.parent().unwrap_or(p)
    };
    dir.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

fn set_name(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn start(out: &Path, kind: &str) -> anyhow::Result<RunInfo> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let info = RunInfo::new(kind, 0, 1);
    info.write(out)?;
    Ok(info)
}

fn finish(out: &Path, mut info: RunInfo) -> anyhow::Result<()> {
    info.status = "completed".into();
    info.finished_unix = Some(crate::run_dir::now_unix());
    info.write(out)?;
    Ok(())
}

fn model_summary_table(scores: &[SetScore]) -> Table {
    let mut hdr = vec!["model"];
    hdr.extend(ModelSummary::HEADERS);
    let mut t = Table::new(&hdr);
    for m in summarize(scores) {
        let mut row = vec![m.model.clone()];
        row.extend(m.cells());
        t.push(row);
    }
    t
}

fn eval_models(models: &[PathBuf], datasets: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let info = start(out, "eval-models")?;
    let loaded: Vec<(String, GaussianEnsemble)> = models
        .iter()
        .map(|p| Ok((run_name(p), super::train_model::load_model(p)?)))
        .collect::<anyhow::Result<_>>()?;
    let sets: Vec<(String, crate::data::Dataset)> = datasets
        .iter()
        .map(|p| {
            Ok((
                set_name(p),
                hdf5_io::read(p).with_context(|| format!("reading {}", p.display()))?,
            ))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut scores = Vec::new();
    for (mname, m) in &loaded {
        for (sname, ds) in &sets {
            let (mse, ll, var) = score(m, ds);
            scores.push(SetScore {
                model: mname.clone(),
                set: sname.clone(),
                in_distribution: is_in_distribution(m, ds),
                rows: ds.len(),
                mse,
                log_likelihood: ll,
                mean_variance: var,
            });
        }
    }
    let mut matrix = Table::new(&[
        "model",
        "set",
        "split",
        "rows",
        "mse",
        "log_likelihood",
        "mean_variance",
    ]);
    for s in &scores {
        matrix.push(vec![
            s.model.clone(),
            s.set.clone(),
            if s.in_distribution {
                "ID".into()
            } else {
                "OOD".into()
            },
            s.rows.to_string(),
            s.mse.to_string(),
            s.log_likelihood.to_string(),
            s.mean_variance.to_string(),
        ]);
    }
    matrix.write_csv(&out.join("scores.csv"))?;
    let summary = model_summary_table(&scores);
    summary.write_csv(&out.join("models.csv"))?;
    write_text(&out.join("models.md"), &summary.to_markdown())?;
    let cats: Vec<String> = sets.iter().map(|s| s.0.clone()).collect();
    let series = |f: fn(&SetScore) -> f64| -> Vec<(String, Vec<(f64, f64)>)> {
        loaded
            .iter()
            .map(|(m, _)| {
                (
                    m.clone(),
                    scores
                        .iter()
                        .filter(|s| &s.model == m)
                        .enumerate()
                        .map(|(i, s)| (i as f64, f(s)))
                        .collect(),
                )
            })
            .collect()
    };
    plot::category_lines(
        &out.join("loglik_per_set"),
        "Log-likelihood per evaluation set",
        &cats,
        "log-likelihood",
        &series(|s| s.log_likelihood),
    )
    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    plot::category_lines(
        &out.join("variance_per_set"),
        "Mean predicted variance per evaluation set",
        &cats,
        "mean σ²",
        &series(|s| s.mean_variance),
    )
    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    println!("{}", summary.to_markdown());
    println!("wrote {}", out.display());
    finish(out, info)
}

/// A return with its D4RL-normalised score.
fn with_score(r: f64) -> String {
    if r.is_finite() {
        format!("{r:.1} ({:.1})", d4rl_score(r))
    } else {
        "—".into()
    }
}

/// The model a train-policy run was trained on (from its inputs.json).
fn own_model(policy_run: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(policy_run.join("inputs.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("model").and_then(|m| m.as_str()).map(PathBuf::from)
}

fn eval_policies(
    policies: &[PathBuf],
    models: &[PathBuf],
    episodes: usize,
    steps: usize,
    seed: u64,
    out: &Path,
) -> anyhow::Result<()> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let info = start(out, "eval-policies")?;
    let sim = Arc::new(HalfCheetah::load_model()?);
    let cross: Vec<(String, GaussianEnsemble)> = models
        .iter()
        .map(|p| Ok((run_name(p), super::train_model::load_model(p)?)))
        .collect::<anyhow::Result<_>>()?;
    let mut table = Table::new(&[
        "policy",
        "real return",
        "D4RL score",
        "own model, learned reward (D4RL)",
        "own model, true reward (D4RL)",
        "own model − real",
        "model episodes ended (state beyond ±100)",
    ]);
    let mut matrix: Vec<Vec<f64>> = Vec::new();
    let mut names = Vec::new();
    for p in policies {
        // A diverged run has no final policy: it is listed as such, not an error.
        if p.is_dir() && !p.join(crate::policy::snapshot::POLICY_FILE).exists() {
            let status = RunInfo::read(p)
                .map(|i| i.status)
                .unwrap_or_else(|_| "unknown".into());
            println!(
                "skipping {}: no policy.h5 (run status: {status})",
                p.display()
            );
            let mut row = vec![run_name(p)];
            row.extend(std::iter::repeat_n(
                format!("— ({status})"),
                table.headers.len() - 1,
            ));
            table.push(row);
            continue;
        }
        let snap =
            PolicySnapshot::load(p).with_context(|| format!("loading policy {}", p.display()))?;
        let name = run_name(p);
        let real = evaluate(&snap.actor, &sim, episodes, steps, seed);
        let (own_l, own_t, ended) = match own_model(p) {
            Some(mp) => {
                let m = super::train_model::load_model(&mp)?;
                let (l, t, ended) =
                    model_returns_counted(&snap.actor, &m, &sim, episodes, steps, seed);
                (l.mean, t.mean, format!("{ended}/{episodes}"))
            }
            None => (f64::NAN, f64::NAN, "—".into()),
        };
        table.push(vec![
            name.clone(),
            pm(real.mean, real.std),
            format!("{:.1}", d4rl_score(real.mean)),
            with_score(own_l),
            with_score(own_t),
            num(own_l - real.mean),
            ended,
        ]);
        matrix.push(
            cross
                .iter()
                .map(|(_, m)| {
                    model_returns(&snap.actor, m, &sim, episodes, steps, seed)
                        .0
                        .mean
                })
                .collect(),
        );
        names.push(name);
    }
    table.write_csv(&out.join("policies.csv"))?;
    write_text(&out.join("policies.md"), &table.to_markdown())?;
    if !cross.is_empty() {
        let cols: Vec<String> = cross.iter().map(|c| c.0.clone()).collect();
        let mut hdr = vec!["policy"];
        hdr.extend(cols.iter().map(|s| s.as_str()));
        let mut t = Table::new(&hdr);
        for (n, row) in names.iter().zip(&matrix) {
            let mut r = vec![n.clone()];
            r.extend(row.iter().map(|v| v.to_string()));
            t.push(r);
        }
        t.write_csv(&out.join("cross_model.csv"))?;
        plot::heatmap(
            &out.join("cross_model"),
            "Return of each policy in each learned model",
            &names,
            &cols,
            &matrix,
        )
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    }
    println!("{}", table.to_markdown());
    println!("wrote {}", out.display());
    finish(out, info)
}

#[derive(serde::Deserialize)]
struct ErrRow {
    #[allow(dead_code)]
    epoch: u64,
    penalty: f64,
    obs_rmse: f64,
}

fn eval_penalty(run: &Path, out: &Path) -> anyhow::Result<()> {
    let p = run.join(super::train_policy::ERRORS_CSV);
    let mut r = csv::Reader::from_path(&p).with_context(|| format!("reading {}", p.display()))?;
    let rows: Vec<ErrRow> = r
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("parsing {}", p.display()))?;
    if rows.len() < 2 {
        bail!(
            "{}: needs at least 2 samples, found {}",
            p.display(),
            rows.len()
        );
    }
    std::fs::create_dir_all(out)?;
    let f = fit(
        &rows.iter().map(|r| r.penalty).collect::<Vec<_>>(),
        &rows.iter().map(|r| r.obs_rmse).collect::<Vec<_>>(),
    );
    let j = serde_json::json!({"run": run, "n": f.n, "slope": f.slope, "intercept": f.intercept, "r2": f.r2, "correlation": f.correlation});
    write_text(&out.join("fit.json"), &serde_json::to_string_pretty(&j)?)?;
    let pts: Vec<(f64, f64)> = f
        .points
        .iter()
        .step_by((f.points.len() / 5000).max(1))
        .copied()
        .collect();
    plot::scatter_fit(
        &out.join("penalty_vs_error"),
        &format!("MOPO penalty vs true model error (R² = {:.3})", f.r2),
        "penalty (normalised)",
        "true one-step RMSE (normalised)",
        &pts,
        (f.slope, f.intercept),
    )
    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    println!(
        "{}: n = {}, slope {:.3}, intercept {:.3}, R² = {:.3}, correlation {:.3}",
        run.display(),
        f.n,
        f.slope,
        f.intercept,
        f.r2,
        f.correlation
    );
    Ok(())
}
