//! `pipeline --dry-run`'s plan: per stage spec, how many jobs, which thesis table or figure it
//! feeds, an estimate of its CPU-hours and of one job's time and memory, and the wall time of
//! the local runner — so a user can size a cluster allocation before submitting, and
//! `--emit slurm` can ask for each stage's time and memory. The estimate multiplies each job's
//! work by per-unit [`Rates`]: measured on the machine at hand (`crate::bench::calibrate`), or
//! this project's reference figures where none were measured.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::config::{ModelSpec, PolicySpec, StudyConfig};
use crate::config::apply_overrides;
use crate::dynamics::ModelConfig;
use crate::policy::mopo::PolicyConfig;

/// Seconds of one core per unit of work, and how much a second thread helps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rates {
    /// One env step of train-demo, SAC update included (the end-to-end rate).
    pub demo_step_s: f64,
    /// One SAC update, batch 256, 256×256 networks.
    pub sac_update_s: f64,
    /// One row × 7 members of ensemble inference + sampling + penalty (a 50k-row pass's time
    /// over its rows).
    pub model_row_s: f64,
    /// One ensemble training row (a train step's time, 7 members × minibatch 256, over its 256
    /// rows).
    pub model_train_row_s: f64,
    /// One collected row (env step + actor forward).
    pub collect_row_s: f64,
    /// One env step of evaluation (deterministic actor).
    pub eval_step_s: f64,
    /// A training job's time on two threads over its time on one (the SAC update's ratio).
    pub two_thread_factor: f64,
    /// Where the figures come from: the CPU they were measured on, or "reference".
    pub source: String,
}

impl Rates {
    /// Measured with `mopo-rex bench …` on one thread of a 2-core Intel Xeon (AVX-512); the
    /// two-thread factor is the MOPO epoch's on an AMD EPYC Zen 5. An AVX2-only core is slower
    /// on the network-bound rates by more than a factor of two.
    pub fn reference() -> Rates {
        Rates {
            demo_step_s: 1.0 / 183.0,
            sac_update_s: 5.58e-3,
            model_row_s: 1.151 / 50_000.0,
            model_train_row_s: 17.85e-3 / 256.0,
            collect_row_s: 1.0 / 20_000.0,
            eval_step_s: 1.0 / 25_000.0,
            two_thread_factor: 0.85,
            source: "reference".into(),
        }
    }

    /// Time of a job on `threads` threads over its time on one: each doubling of the threads
    /// multiplies it by the two-thread factor.
    pub fn thread_factor(&self, threads: usize) -> f64 {
        if threads <= 1 {
            1.0
        } else {
            self.two_thread_factor
                .clamp(0.05, 1.0)
                .powf((threads as f64).log2())
        }
    }
}

/// Peak memory of a job, MiB: a base, then KiB per row held. Fitted to the `peak_rss_mib` that
/// runs record (run.json) for the quickstart's and repro-medium's jobs.
mod mem {
    pub const DEMO_BASE_MIB: f64 = 90.0;
    /// Per replay row of train-demo.
    pub const DEMO_ROW_KIB: f64 = 0.33;
    pub const DATA_BASE_MIB: f64 = 80.0;
    /// Per collected or mixed row.
    pub const DATA_ROW_KIB: f64 = 0.5;
    pub const MODEL_BASE_MIB: f64 = 110.0;
    /// Per training row of train-model (7 members' bootstrap indices included).
    pub const MODEL_ROW_KIB: f64 = 0.55;
    pub const POLICY_BASE_MIB: f64 = 160.0;
    /// Per row of the policy's dataset, and per row of its model buffer.
    pub const POLICY_DATA_ROW_KIB: f64 = 0.55;
    pub const POLICY_BUFFER_ROW_KIB: f64 = 0.2;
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
    /// The longest of its jobs, on one thread.
    pub job_hours: f64,
    /// The largest of its jobs' peak memory.
    pub job_mem_mib: f64,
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

/// The plan of a study, stage by stage, at `rates`.
pub fn plan(cfg: &StudyConfig, rates: &Rates) -> Vec<PlanLine> {
    let rows = rows_by_name(cfg);
    let mut out = Vec::new();
    for d in &cfg.demonstrators {
        let dc: crate::policy::online::DemoConfig = apply_overrides(
            &crate::policy::online::DemoConfig::for_flavour(d.flavour),
            &d.set,
        )
        .unwrap_or_default();
        let t = &dc.train;
        let evals = (d.steps / t.eval_every.max(1) + d.snapshots.len() as u64) as f64
            * (t.eval_episodes * t.max_episode_steps) as f64;
        let job_s = d.steps as f64 * rates.demo_step_s + evals * rates.eval_step_s;
        let replay = (d.steps as f64).min(t.replay_size as f64);
        out.push(PlanLine {
            stage: "demo",
            name: d.name.clone(),
            feeds: d.feeds.clone(),
            jobs: d.seeds.len(),
            cpu_hours: d.seeds.len() as f64 * job_s / 3600.0,
            job_hours: job_s / 3600.0,
            job_mem_mib: mem::DEMO_BASE_MIB + replay * mem::DEMO_ROW_KIB / 1024.0,
        });
    }
    let collect: Vec<f64> = cfg
        .datasets
        .iter()
        .map(|d| (d.episodes * d.steps_per_episode) as f64)
        .collect();
    let largest = cfg
        .mixes
        .iter()
        .filter_map(|m| rows.get(&m.name).copied())
        .chain(collect.iter().copied())
        .fold(0.0, f64::max);
    out.push(PlanLine {
        stage: "data",
        name: "datasets and mixes".into(),
        feeds: String::new(),
        jobs: cfg.datasets.len() + cfg.mixes.len(),
        // From +0: f64's `sum` of nothing is −0.0, which the plan printed as "-0.00".
        cpu_hours: collect.iter().fold(0.0, |a, r| a + r * rates.collect_row_s) / 3600.0,
        job_hours: collect
            .iter()
            .fold(0.0, |a: f64, r| a.max(r * rates.collect_row_s))
            / 3600.0,
        job_mem_mib: mem::DATA_BASE_MIB + largest * mem::DATA_ROW_KIB / 1024.0,
    });
    out.extend(cfg.models.iter().map(|m| model_line(m, &rows, rates)));
    out.extend(
        cfg.policies
            .iter()
            .map(|p| policy_line(cfg, p, &rows, rates)),
    );
    out
}

fn model_line(m: &ModelSpec, rows: &BTreeMap<String, f64>, rates: &Rates) -> PlanLine {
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
    let width = mc.ensemble.hidden.iter().map(|&h| h as f64).sum::<f64>() / 800.0;
    let jobs = m.betas.len() * m.seeds.len();
    let job_s = n * epochs * members * width * width * rates.model_train_row_s;
    PlanLine {
        stage: "model",
        name: m.name.clone(),
        feeds: m.feeds.clone(),
        jobs,
        cpu_hours: jobs as f64 * job_s / 3600.0,
        job_hours: job_s / 3600.0,
        job_mem_mib: mem::MODEL_BASE_MIB + n * members * mem::MODEL_ROW_KIB / 1024.0,
    }
}

fn policy_line(
    cfg: &StudyConfig,
    p: &PolicySpec,
    rows: &BTreeMap<String, f64>,
    rates: &Rates,
) -> PlanLine {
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
    let update = rates.sac_update_s * (pc.sac.batch_size as f64 / 256.0) * width * width;
    // Model rows per epoch (rollouts × h) of each horizon: the longest job, and the mean.
    let rows_of: Vec<f64> = p
        .horizons
        .iter()
        .map(|&h| {
            let mut m = pc.mopo.clone();
            m.horizon = h;
            (m.rollouts_per_epoch() * h) as f64
        })
        .collect();
    let per_epoch = |model_rows: f64| {
        pc.mopo.epoch_length as f64 * update
            + model_rows * rates.model_row_s
            + (pc.mopo.eval_episodes * pc.mopo.max_episode_steps) as f64 * rates.eval_step_s
    };
    let mean_rows = rows_of.iter().sum::<f64>() / rows_of.len().max(1) as f64;
    let max_rows = rows_of.iter().copied().fold(0.0, f64::max);
    let data_rows = rows.get(&p.data).copied().unwrap_or(0.0);
    let buffer_rows = max_rows * pc.mopo.retain_epochs as f64;
    PlanLine {
        stage: "policy",
        name: p.name.clone(),
        feeds: p.feeds.clone(),
        jobs,
        cpu_hours: jobs as f64 * epochs * per_epoch(mean_rows) / 3600.0,
        job_hours: epochs * per_epoch(max_rows) / 3600.0,
        job_mem_mib: mem::POLICY_BASE_MIB
            + (data_rows * mem::POLICY_DATA_ROW_KIB + buffer_rows * mem::POLICY_BUFFER_ROW_KIB)
                / 1024.0,
    }
}

/// Wall hours of the local runner on `cores` cores with `workers` jobs at once: stage after
/// stage, each stage's jobs placed longest first on the free slots, a job that has the
/// machine to itself sped up by its extra threads ([`Rates::thread_factor`]). Stages overlap
/// a little when run (a policy starts once its own model is done), which this leaves out.
pub fn wall_hours(lines: &[PlanLine], workers: usize, cores: usize, rates: &Rates) -> f64 {
    let mut total = 0.0;
    for stage in ["demo", "data", "model", "policy"] {
        let mut jobs: Vec<f64> = lines
            .iter()
            .filter(|l| l.stage == stage)
            .flat_map(|l| {
                // A line's jobs differ (horizons, dataset sizes): its CPU-hours spread evenly,
                // its longest job kept as it is.
                let rest = (l.cpu_hours - l.job_hours).max(0.0) / (l.jobs.max(2) - 1) as f64;
                (0..l.jobs).map(move |i| if i == 0 { l.job_hours } else { rest })
            })
            .collect();
        if jobs.is_empty() {
            continue;
        }
        jobs.sort_by(|a, b| b.total_cmp(a));
        let slots = workers.min(cores).max(1);
        let mut free = vec![0.0f64; slots];
        let n = jobs.len();
        for (i, h) in jobs.into_iter().enumerate() {
            // The jobs still to start share the cores; the last ones get more than one each.
            let threads = (cores / slots.min(n - i)).max(1);
            let k = (0..slots)
                .min_by(|&a, &b| free[a].total_cmp(&free[b]))
                .unwrap_or(0);
            free[k] += h * rates.thread_factor(threads);
        }
        total += free.iter().copied().fold(0.0, f64::max);
    }
    total
}

/// A stage's Slurm request for each of its tasks.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskResources {
    /// `--time`, D-HH:MM:SS.
    pub time: String,
    /// `--mem`, in MiB.
    pub mem_mib: u64,
}

/// Each stage's task request from the plan: twice the longest job's estimate on `cpus` threads
/// plus a quarter hour, in whole quarter hours (a task that runs out is requeued and resumes),
/// and 1.5 × the largest job's peak memory in whole 256 MiB, at least 1 GiB. The evaluation and
/// report stages, which the plan does not estimate, get 2 h and 1 h.
pub fn stage_resources(
    lines: &[PlanLine],
    cpus: usize,
    rates: &Rates,
) -> BTreeMap<&'static str, TaskResources> {
    let of = |stage: &str| {
        lines
            .iter()
            .filter(|l| l.stage == stage)
            .fold((0.0f64, 0.0f64), |(h, m), l| {
                (h.max(l.job_hours), m.max(l.job_mem_mib))
            })
    };
    let request = |hours: f64, mem: f64| {
        let minutes = (hours * 4.0).ceil() as u64 * 15;
        TaskResources {
            time: format!(
                "{}-{:02}:{:02}:00",
                minutes / (24 * 60),
                minutes / 60 % 24,
                minutes % 60
            ),
            mem_mib: (((mem * 1.5) / 256.0).ceil() as u64 * 256).max(1024),
        }
    };
    let job = |stage: &str| {
        let (hours, mem) = of(stage);
        request(hours * rates.thread_factor(cpus) * 2.0 + 0.25, mem)
    };
    let trained = of("model").1.max(of("policy").1);
    let mut out = BTreeMap::new();
    for stage in ["demo", "data", "model", "policy"] {
        out.insert(stage, job(stage));
    }
    out.insert("mix", job("data"));
    out.insert("eval", request(2.0, trained + 512.0));
    out.insert("report", request(1.0, 512.0));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_study_plan_is_dominated_by_its_policies() {
        let cfg: StudyConfig =
            crate::config::parse(include_str!("../../configs/study.toml"), "study.toml").unwrap();
        let p = plan(&cfg, &Rates::reference());
        let by = |s: &str| -> f64 { p.iter().filter(|l| l.stage == s).map(|l| l.cpu_hours).sum() };
        assert!(by("policy") > by("model") && by("model") > by("data"));
        // 450 policies of 0.5M updates at the reference SAC update's time each: hundreds of CPU-hours. The plan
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

    fn line(stage: &'static str, jobs: usize, job_hours: f64) -> PlanLine {
        PlanLine {
            stage,
            name: stage.into(),
            feeds: String::new(),
            jobs,
            cpu_hours: jobs as f64 * job_hours,
            job_hours,
            job_mem_mib: 700.0,
        }
    }

    #[test]
    fn the_wall_time_packs_each_stage_and_speeds_up_a_lone_job() {
        let rates = Rates {
            two_thread_factor: 0.5,
            ..Rates::reference()
        };
        // A lone demo on both cores, then four policies two at a time.
        let lines = [line("demo", 1, 1.0), line("policy", 4, 1.0)];
        assert!((wall_hours(&lines, 2, 2, &rates) - 2.5).abs() < 1e-12);
        // One worker: every job in turn, each on both cores.
        assert!((wall_hours(&lines, 1, 2, &rates) - 2.5).abs() < 1e-12);
        // Three uneven jobs on two slots: 3 alone, 2 then 1 beside it; the last on both cores.
        let uneven = [PlanLine {
            cpu_hours: 6.0,
            job_hours: 3.0,
            ..line("model", 3, 3.0)
        }];
        assert!((wall_hours(&uneven, 2, 2, &rates) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn slurm_requests_leave_room_and_round_up() {
        let r = stage_resources(&[line("policy", 4, 1.0)], 1, &Rates::reference());
        // 2 × 1 h + a quarter hour; 1.5 × 700 MiB in whole 256 MiB.
        assert_eq!(r["policy"].time, "0-02:15:00");
        assert_eq!(r["policy"].mem_mib, 1280);
        // A stage without jobs still gets the minimum request.
        assert_eq!(r["demo"].time, "0-00:15:00");
        assert_eq!(r["demo"].mem_mib, 1024);
        let long = stage_resources(&[line("model", 1, 20.0)], 1, &Rates::reference());
        assert_eq!(long["model"].time, "1-16:15:00");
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
            (
                "slurm-check.toml",
                include_str!("../../configs/slurm-check.toml"),
            ),
        ] {
            let cfg: StudyConfig = crate::config::parse(text, name).unwrap();
            cfg.validate().unwrap();
            crate::pipeline::expand(&cfg).unwrap();
            let total: f64 = plan(&cfg, &Rates::reference())
                .iter()
                .map(|l| l.cpu_hours)
                .sum();
            assert!(total.is_finite() && total > 0.0, "{name}: {total}");
        }
        // The reduced reproduction fits a 2-core machine's afternoon by its own estimate.
        let small: StudyConfig =
            crate::config::parse(include_str!("../../configs/repro-small.toml"), "r").unwrap();
        let h: f64 = plan(&small, &Rates::reference())
            .iter()
            .map(|l| l.cpu_hours)
            .sum();
        assert!(h / 2.0 < 3.0, "{h} CPU-hours");
    }
}
