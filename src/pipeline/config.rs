//! The study declared once: demonstrators, datasets, mixes, models, policies, evaluation. Every
//! entry expands into jobs that run ordinary `mopo-rex` commands, so a local run and a cluster
//! run execute the same command lines.
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, Validate, at_least, check, non_negative};
use crate::dynamics::Objective;
use crate::env::Task;
use crate::policy::sac::Flavour;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyConfig {
    pub name: String,
    /// The study's task: its demonstrators', its random datasets' and its D4RL files'
    /// (`hopper-medium-v2.hdf5`), unless an entry names its own.
    #[serde(default)]
    pub env: Task,
    /// Where run directories go (relative to the working directory).
    pub runs_dir: String,
    #[serde(default)]
    pub demonstrators: Vec<DemoSpec>,
    #[serde(default)]
    pub datasets: Vec<DatasetSpec>,
    #[serde(default)]
    pub mixes: Vec<MixSpec>,
    #[serde(default)]
    pub models: Vec<ModelSpec>,
    #[serde(default)]
    pub policies: Vec<PolicySpec>,
    #[serde(default)]
    pub eval: EvalSpec,
    #[serde(default)]
    pub d4rl: D4rlSpec,
    #[serde(default)]
    pub slurm: SlurmSpec,
}

/// D4RL's files of the study's task, which cannot be downloaded here. Any stage may name a
/// D4RL set as `d4rl-random`, `d4rl-medium`, `d4rl-expert`, `d4rl-medium-replay` or
/// `d4rl-medium-expert`; those stages run when `dir` holds the matching
/// `<task>-<set>-v2.hdf5` (e.g. `halfcheetah-medium-v2.hdf5`) and are skipped, with a note,
/// when `dir` is empty.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct D4rlSpec {
    /// Folder holding the D4RL files (`--set d4rl.dir=…` on the command line).
    #[serde(default)]
    pub dir: String,
}

/// The study's own values; each job's command line is then checked as its command would check
/// it (`pipeline` does both before anything runs). An empty list would silently drop its
/// part of the grid, so lists must be non-empty.
impl Validate for StudyConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(
            !self.runs_dir.is_empty(),
            "runs_dir",
            "\"\"",
            "a non-empty path",
        )?;
        for (i, d) in self.demonstrators.iter().enumerate() {
            let key = |f: &str| format!("demonstrators[{i}].{f}");
            at_least(&key("steps"), d.steps, 1)?;
            non_empty(&key("seeds"), &d.seeds)?;
            for (k, &s) in d.snapshots.iter().enumerate() {
                check(
                    (1..=d.steps).contains(&s),
                    &key(&format!("snapshots[{k}]")),
                    s,
                    format!("in [1, {}] (steps)", d.steps),
                )?;
            }
        }
        for (i, d) in self.datasets.iter().enumerate() {
            at_least(&format!("datasets[{i}].episodes"), d.episodes, 1)?;
            at_least(
                &format!("datasets[{i}].steps_per_episode"),
                d.steps_per_episode,
                1,
            )?;
        }
        for (i, m) in self.mixes.iter().enumerate() {
            non_empty(&format!("mixes[{i}].parts"), &m.parts)?;
        }
        for (i, m) in self.models.iter().enumerate() {
            let key = |f: &str| format!("models[{i}].{f}");
            non_empty(&key("data"), &m.data)?;
            non_empty(&key("betas"), &m.betas)?;
            for (k, &b) in m.betas.iter().enumerate() {
                non_negative(&key(&format!("betas[{k}]")), b)?;
            }
            non_empty(&key("seeds"), &m.seeds)?;
            non_negative(&key("rex_epochs_multiplier"), m.rex_epochs_multiplier)?;
        }
        for (i, p) in self.policies.iter().enumerate() {
            let key = |f: &str| format!("policies[{i}].{f}");
            non_empty(&key("lambdas"), &p.lambdas)?;
            for (k, &l) in p.lambdas.iter().enumerate() {
                non_negative(&key(&format!("lambdas[{k}]")), l)?;
            }
            non_empty(&key("horizons"), &p.horizons)?;
            for (k, &h) in p.horizons.iter().enumerate() {
                at_least(&key(&format!("horizons[{k}]")), h, 1)?;
            }
            non_empty(&key("seeds"), &p.seeds)?;
            at_least(&key("steps"), p.steps, 1)?;
        }
        at_least("slurm.cpus_per_task", self.slurm.cpus_per_task, 1)
    }
}

fn non_empty<T>(key: &str, v: &[T]) -> Result<(), ConfigError> {
    check(!v.is_empty(), key, "[]", "a non-empty list")
}

/// SAC demonstrators: one run per seed, snapshotted at `snapshots`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSpec {
    /// The thesis table or figure this stage feeds (shown by `--dry-run`), e.g. "Table 6.3".
    #[serde(default)]
    pub feeds: String,
    pub name: String,
    /// Its task (default: the study's `env`).
    #[serde(default)]
    pub env: Option<Task>,
    pub flavour: Flavour,
    pub steps: u64,
    pub snapshots: Vec<u64>,
    pub seeds: Vec<u64>,
    /// Extra `--set key=value` overrides for train-demo.
    #[serde(default)]
    pub set: Vec<String>,
}

/// A dataset collected from a demonstrator snapshot (`policy = "NAME@STEP"`, seed `demo_seed`)
/// or from the uniform-random policy (`policy = "random"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// The thesis table or figure this stage feeds (shown by `--dry-run`), e.g. "Table 6.3".
    #[serde(default)]
    pub feeds: String,
    pub name: String,
    pub policy: String,
    /// The task of a `random` dataset (default: the study's `env`); a demonstrator's dataset
    /// is of its demonstrator's task.
    #[serde(default)]
    pub env: Option<Task>,
    #[serde(default)]
    pub demo_seed: u64,
    pub episodes: usize,
    #[serde(default = "thousand")]
    pub steps_per_episode: usize,
    pub seed: u64,
    #[serde(default)]
    pub domain: i32,
}

fn thousand() -> usize {
    1000
}

/// A multi-demonstrator set: `parts` are `DATASET[:episodes=E,steps=S,domain=D]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixSpec {
    /// The thesis table or figure this stage feeds (shown by `--dry-run`), e.g. "Table 6.3".
    #[serde(default)]
    pub feeds: String,
    pub name: String,
    pub parts: Vec<String>,
}

/// Dynamics models: one run per β × seed, trained on the named datasets.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// The thesis table or figure this stage feeds (shown by `--dry-run`), e.g. "Table 6.3".
    #[serde(default)]
    pub feeds: String,
    pub name: String,
    pub data: Vec<String>,
    pub objective: Objective,
    pub betas: Vec<f64>,
    pub seeds: Vec<u64>,
    #[serde(default = "one")]
    pub rex_epochs_multiplier: f64,
    #[serde(default)]
    pub set: Vec<String>,
}

fn one() -> f64 {
    1.0
}

/// MOPO policies on the models of a model group: start set × λ × h × β × seed, policy seed k
/// trained on model seed k of that β.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// The thesis table or figure this stage feeds (shown by `--dry-run`), e.g. "Table 6.3".
    #[serde(default)]
    pub feeds: String,
    pub name: String,
    /// A `models` entry's name.
    pub model: String,
    /// Dataset of real transitions.
    pub data: String,
    /// Rollout start sets (default: `data`).
    #[serde(default)]
    pub start_data: Vec<String>,
    pub lambdas: Vec<f32>,
    pub horizons: Vec<usize>,
    /// The model group's β values to train on (default: all of them).
    #[serde(default)]
    pub betas: Vec<f64>,
    pub seeds: Vec<u64>,
    pub steps: u64,
    #[serde(default)]
    pub set: Vec<String>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Datasets every model is scored on (ID/OOD tables).
    #[serde(default)]
    pub model_sets: Vec<String>,
    /// Episodes per policy evaluation (0 = skip `eval policies`).
    #[serde(default)]
    pub policy_episodes: usize,
}

/// Resources per stage for `--emit slurm`. Memory and a stage's wall time the config leaves
/// out come from the plan (`plan::stage_resources`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlurmSpec {
    pub partition: String,
    pub cpus_per_task: usize,
    /// Memory of every task, e.g. "8G"; empty: each stage's from the plan.
    pub mem: String,
    /// Wall-time per stage, e.g. { demo = "3-00:00:00" }.
    pub time: std::collections::BTreeMap<String, String>,
    pub extra_lines: Vec<String>,
}

impl Default for SlurmSpec {
    fn default() -> SlurmSpec {
        SlurmSpec {
            partition: String::new(),
            cpus_per_task: 1,
            mem: String::new(),
            time: Default::default(),
            extra_lines: Vec::new(),
        }
    }
}

/// The embedded quickstart: the whole chain at laptop size.
pub const QUICKSTART: &str = include_str!("../../configs/quickstart.toml");
/// The study's full grid.
pub const STUDY: &str = include_str!("../../configs/study.toml");

#[cfg(test)]
mod tests {
    use clap::ValueEnum;

    use super::*;

    const CI: &str = include_str!("../../configs/ci.toml");

    fn with(key: &str, from: &str, to: &str) -> String {
        CI.replacen(
            &format!("{key} = \"{from}\""),
            &format!("{key} = \"{to}\""),
            1,
        )
    }

    #[test]
    fn flavour_and_objective_take_the_names_their_commands_take() {
        // Jobs pass these on as `--flavour` / `--objective`, so every name clap accepts must
        // also be the TOML name.
        for f in Flavour::value_variants() {
            let name = f.to_possible_value().unwrap();
            let toml = with("flavour", "softlearning", name.get_name());
            let cfg: StudyConfig = crate::config::parse(&toml, "ci.toml").unwrap();
            assert_eq!(cfg.demonstrators[0].flavour, *f);
        }
        for o in Objective::value_variants() {
            let name = o.to_possible_value().unwrap();
            let toml = with("objective", "vrex", name.get_name());
            let cfg: StudyConfig = crate::config::parse(&toml, "ci.toml").unwrap();
            assert_eq!(cfg.models[0].objective, *o);
        }
    }

    #[test]
    fn study_values_are_validated_with_their_keys() {
        for (text, name) in [(CI, "ci"), (QUICKSTART, "quickstart"), (STUDY, "study")] {
            let cfg: StudyConfig = crate::config::parse(text, name).unwrap();
            cfg.validate().unwrap();
        }
        let ci: StudyConfig = crate::config::parse(CI, "ci.toml").unwrap();
        let err = |f: &dyn Fn(&mut StudyConfig)| {
            let mut c = ci.clone();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        let e = err(&|c| c.policies[0].horizons = vec![2, 0]);
        assert_eq!(e, "`policies[0].horizons[1]` = 0: must be ≥ 1");
        let e = err(&|c| c.policies[0].horizons.clear());
        assert!(e.contains("`policies[0].horizons` = []"), "{e}");
        let e = err(&|c| c.policies[0].lambdas = vec![-1.0]);
        assert!(e.contains("`policies[0].lambdas[0]` = -1"), "{e}");
        let e = err(&|c| c.policies[0].seeds.clear());
        assert!(e.contains("`policies[0].seeds`"), "{e}");
        let e = err(&|c| c.policies[0].steps = 0);
        assert!(e.contains("`policies[0].steps` = 0"), "{e}");
        let e = err(&|c| c.models[0].betas = vec![0.0, -10.0]);
        assert!(e.contains("`models[0].betas[1]` = -10"), "{e}");
        let e = err(&|c| c.models[0].seeds.clear());
        assert!(e.contains("`models[0].seeds`"), "{e}");
        let e = err(&|c| c.models[0].rex_epochs_multiplier = -1.0);
        assert!(e.contains("`models[0].rex_epochs_multiplier` = -1"), "{e}");
        let e = err(&|c| c.datasets[1].episodes = 0);
        assert!(e.contains("`datasets[1].episodes` = 0"), "{e}");
        let e = err(&|c| c.datasets[0].steps_per_episode = 0);
        assert!(e.contains("`datasets[0].steps_per_episode` = 0"), "{e}");
        let e = err(&|c| c.demonstrators[0].steps = 0);
        assert!(e.contains("`demonstrators[0].steps` = 0"), "{e}");
        let e = err(&|c| c.demonstrators[0].snapshots = vec![1000, 2000]);
        assert!(e.contains("`demonstrators[0].snapshots[1]` = 2000"), "{e}");
        let e = err(&|c| c.mixes[0].parts.clear());
        assert!(e.contains("`mixes[0].parts`"), "{e}");
        let e = err(&|c| c.slurm.cpus_per_task = 0);
        assert!(e.contains("`slurm.cpus_per_task` = 0"), "{e}");
    }

    #[test]
    fn unknown_flavour_or_objective_is_named_with_the_choices() {
        let e = crate::config::parse::<StudyConfig>(
            &with("flavour", "softlearning", "soft"),
            "ci.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("ci.toml") && e.contains("`soft`") && e.contains("delayed"),
            "{e}"
        );
        let e = crate::config::parse::<StudyConfig>(&with("objective", "vrex", "rex"), "ci.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`rex`") && e.contains("groupdro"), "{e}");
    }
}
