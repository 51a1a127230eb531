//! `pipeline --dry-run`'s plan: per stage spec, how many jobs, which thesis table or figure it
//! feeds, and an estimate of its CPU-hours, so a user can size a cluster allocation before
//! submitting. The estimate multiplies each job's work by this project's own benchmark rates
//! (`mopo-rex bench …`, one thread; see docs/BENCHMARKS.md); it is a planning figure, good to
//! a factor of about two, not a promise.
use std::collections::BTreeMap;

use super::config::{ModelSpec, PolicySpec, StudyConfig};
use crate::config::apply_overrides;
use crate::dynamics::ModelConfig;
use crate::policy::mopo::PolicyConfig;

/// Seconds of one core per unit of work, measured with `mopo-rex bench` on a 2-core Intel Xeon
/// (AVX-512) of this project's machine kind. An AVX2-only core is slower on the network-bound
/// rates by more than the estimate's factor of two.
pub mod rate {
    /// One env step of train-demo, SAC update included (the end-to-end rate).
    pub const DEMO_STEP_S: f64 = 1.0 / 183.0;
    /// One SAC update, batch 256, 256×256 networks.
    pub const SAC_UPDATE_S: f64 = 5.58e-3;
    /// One row × 7 members of ensemble inference + sampling + penalty (a 50k-row pass's time
    /// over its rows).
    pub const MODEL_ROW_S: f64 = 1.151 / 50_000.0;
    /// One ensemble training row (a train step's time, 7 members × minibatch 256, over its 256
    /// rows).
    pub const MODEL_TRAIN_ROW_S: f64 = 17.85e-3 / 256.0;
    /// One collected row (env step + actor forward).
    pub const COLLECT_ROW_S: f64 = 1.0 / 20_000.0;
    /// One env step of evaluation (deterministic actor).
    pub const EVAL_STEP_S: f64 = 1.0 / 25_000.0;
}

/// Phase-1 epochs a model is planned with when it has no `train.max_epochs` cap (the thesis's
/// early-stopped models ran ≈ 220 epochs on 0.1M rows).
pub(crate) const UNCAPPED_EPOCHS: f64 = 220.0;

/// One line of the plan.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanLine {
    pub stage: &'static str,
    pub name: String,
    pub feeds: String,
    pub jobs: usize,
    pub cpu_hours: f64,
}

/// Rows of a dataset or mix by name (mix parts `NAME[:episodes=E,steps=S]`).
fn rows_by_name(cfg: &StudyConfig) -> BTreeMap<String, f64> {
    let mut rows: BTreeMap<String, (f64, f64)> = cfg
        .datasets
        .iter()
        .map(|d| {
            (
                d.name.clone(),
                (d.episodes as f64, d.steps_per_episode as f64),
            )
        })
        .collect();
    for m in &cfg.mixes {
        let mut total = 0.0;
        for part in &m.parts {
            let (name, opts) = part.split_once(':').unwrap_or((part, ""));
            let (mut eps, mut steps) = rows.get(name).copied().unwrap_or((0.0, 0.0));
            for kv in opts.split(',') {
                match kv.split_once('=') {
                    Some(("episodes", v)) => eps = v.parse().unwrap_or(eps),
                    Some(("steps", v)) => steps = v.parse().unwrap_or(steps),
                    _ => {}
                }
            }
            total += eps * steps;
        }
        rows.insert(m.name.clone(), (total, 1.0));
    }
    let mut rows: BTreeMap<String, f64> = rows.into_iter().map(|(k, (e, s))| (k, e * s)).collect();
    // D4RL's HalfCheetah v2 files, by their row counts.
    for (set, n) in [
        ("random", 1.0e6),
        ("medium", 1.0e6),
        ("expert", 1.0e6),
        ("medium-replay", 2.02e5),
        ("medium-expert", 2.0e6),
    ] {
        rows.insert(format!("d4rl-{set}"), n);
    }
    rows
}

/// The plan of a study, stage by stage.
pub fn plan(cfg: &StudyConfig) -> Vec<PlanLine> {
    let rows = rows_by_name(cfg);
    let mut out = Vec::new();
    for d in &cfg.demonstrators {
        let evals = d.snapshots.len() as f64 * 10.0 * 1000.0 * rate::EVAL_STEP_S;
        out.push(PlanLine {
            stage: "demo",
            name: d.name.clone(),
            feeds: d.feeds.clone(),
            jobs: d.seeds.len(),
            cpu_hours: d.seeds.len() as f64 * (d.steps as f64 * rate::DEMO_STEP_S + evals) / 3600.0,
        });
    }
    let collect: f64 = cfg
        .datasets
        .iter()
        .map(|d| (d.episodes * d.steps_per_episode) as f64 * rate::COLLECT_ROW_S)
        // From +0: f64's `sum` of nothing is −0.0, which the plan printed as "-0.00".
        .fold(0.0, |a, b| a + b);
    out.push(PlanLine {
        stage: "data",
        name: "datasets and mixes".into(),
        feeds: String::new(),
        jobs: cfg.datasets.len() + cfg.mixes.len(),
        cpu_hours: collect / 3600.0,
    });
    out.extend(cfg.models.iter().map(|m| model_line(m, &rows)));
    out.extend(cfg.policies.iter().map(|p| policy_line(cfg, p)));
    out
}

fn model_line(m: &ModelSpec, rows: &BTreeMap<String, f64>) -> PlanLine {
    let mc: ModelConfig = apply_overrides(&ModelConfig::default(), &m.set).unwrap_or_default();
    let n: f64 = m.data.iter().filter_map(|d| rows.get(d)).sum();
    let p1 = if mc.train.max_epochs > 0 {
        (mc.train.max_epochs as f64).min(UNCAPPED_EPOCHS)
    } else {
        UNCAPPED_EPOCHS
    };
    let two_phase = m.objective != crate::dynamics::Objective::Erm;
    let epochs = p1
        * (1.0
            + if two_phase {
                m.rex_epochs_multiplier
            } else {
                0.0
            });
    let members = mc.ensemble.members as f64 / 7.0;
    let jobs = m.betas.len() * m.seeds.len();
    PlanLine {
        stage: "model",
        name: m.name.clone(),
        feeds: m.feeds.clone(),
        jobs,
        cpu_hours: jobs as f64 * n * epochs * members * rate::MODEL_TRAIN_ROW_S / 3600.0,
    }
}

fn policy_line(cfg: &StudyConfig, p: &PolicySpec) -> PlanLine {
    let pc: PolicyConfig = apply_overrides(&PolicyConfig::default(), &p.set).unwrap_or_default();
    let betas = if p.betas.is_empty() {
        cfg.models
            .iter()
            .find(|m| m.name == p.model)
            .map_or(1, |m| m.betas.len())
    } else {
        p.betas.len()
    };
    let starts = p.start_data.len().max(1);
    let jobs = starts * p.lambdas.len() * p.horizons.len() * betas * p.seeds.len();
    let epochs = p.steps as f64 / pc.mopo.epoch_length.max(1) as f64;
    let width = pc.sac.hidden.iter().map(|&h| h as f64).sum::<f64>() / 512.0;
    let update = rate::SAC_UPDATE_S * (pc.sac.batch_size as f64 / 256.0) * width * width;
    // Model rows per epoch (rollouts × h), averaged over the stage's horizons.
    let mean_rows = p
        .horizons
        .iter()
        .map(|&h| {
            let mut m = pc.mopo.clone();
            m.horizon = h;
            (m.rollouts_per_epoch() * h) as f64
        })
        .sum::<f64>()
        / p.horizons.len().max(1) as f64;
    let per_epoch = pc.mopo.epoch_length as f64 * update
        + mean_rows * rate::MODEL_ROW_S
        + (pc.mopo.eval_episodes * pc.mopo.max_episode_steps) as f64 * rate::EVAL_STEP_S;
    PlanLine {
        stage: "policy",
        name: p.name.clone(),
        feeds: p.feeds.clone(),
        jobs,
        cpu_hours: jobs as f64 * epochs * per_epoch / 3600.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_study_plan_is_dominated_by_its_policies() {
        let cfg: StudyConfig =
            crate::config::parse(include_str!("../../configs/study.toml"), "study.toml").unwrap();
        let p = plan(&cfg);
        let by = |s: &str| -> f64 { p.iter().filter(|l| l.stage == s).map(|l| l.cpu_hours).sum() };
        assert!(by("policy") > by("model") && by("model") > by("data"));
        // 450 policies of 0.5M updates at `SAC_UPDATE_S` each: hundreds of CPU-hours. The plan
        // counts the whole grid, D4RL's stages included (the CLI zeroes what it skips).
        assert!(
            by("policy") > 100.0 && by("policy") < 5000.0,
            "{}",
            by("policy")
        );
        assert_eq!(
            p.iter()
                .filter(|l| l.stage == "policy")
                .map(|l| l.jobs)
                .sum::<usize>(),
            450
        );
    }

    #[test]
    fn every_shipped_study_config_is_valid_and_plans() {
        use crate::config::Validate;
        for (name, text) in [
            ("ci.toml", include_str!("../../configs/ci.toml")),
            (
                "quickstart.toml",
                include_str!("../../configs/quickstart.toml"),
            ),
            ("study.toml", include_str!("../../configs/study.toml")),
            (
                "repro-small.toml",
                include_str!("../../configs/repro-small.toml"),
            ),
        ] {
            let cfg: StudyConfig = crate::config::parse(text, name).unwrap();
            cfg.validate().unwrap();
            crate::pipeline::expand(&cfg).unwrap();
            let total: f64 = plan(&cfg).iter().map(|l| l.cpu_hours).sum();
            assert!(total.is_finite() && total > 0.0, "{name}: {total}");
        }
        // The reduced reproduction fits a 2-core machine's afternoon by its own estimate.
        let small: StudyConfig =
            crate::config::parse(include_str!("../../configs/repro-small.toml"), "r").unwrap();
        let h: f64 = plan(&small).iter().map(|l| l.cpu_hours).sum();
        assert!(h / 2.0 < 3.0, "{h} CPU-hours");
    }
}
