//! The study declared once: demonstrators, datasets, mixes, models, policies, evaluation. Every
//! entry expands into jobs that run ordinary `mopo-rex` commands, so a local run and a cluster
//! run execute the same command lines.
use serde::{Deserialize, Serialize};

use crate::dynamics::Objective;
use crate::policy::sac::Flavour;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyConfig {
    pub name: String,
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
    pub slurm: SlurmSpec,
}

/// SAC demonstrators: one run per seed, snapshotted at `snapshots`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSpec {
    pub name: String,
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
    pub name: String,
    pub policy: String,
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
    pub name: String,
    pub parts: Vec<String>,
}

/// Dynamics models: one run per β × seed, trained on the named datasets.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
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

/// Resources per stage for `--emit slurm`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlurmSpec {
    pub partition: String,
    pub cpus_per_task: usize,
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
            mem: "8G".into(),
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
