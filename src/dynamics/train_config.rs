//! The config of a `train-model` run: the training schedule (`[train]`), with the ensemble's
//! (`[ensemble]`) and the objective's (`[rex]`), and their validation.
use serde::{Deserialize, Serialize};

use super::ensemble::EnsembleConfig;
use super::objective::RexConfig;
use crate::config::{ConfigError, Validate, at_least, check, non_negative, positive};
use crate::nn::backend::Backend;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynTrainConfig {
    pub batch_size: usize,
    pub lr: f32,
    pub holdout_ratio: f64,
    pub max_holdout: usize,
    /// Relative holdout-metric improvement that counts (MOPO: 1 %).
    pub improvement: f64,
    /// Phase 1 stops once no member has improved for more than this many epochs (MOPO's
    /// `max_epochs_since_update`; with `rex.selection = "last"`, after this many).
    pub patience: usize,
    /// Cap on phase-1 epochs (0 = none, as MOPO).
    pub max_epochs: usize,
    pub seed: u64,
    /// Write the full training state to checkpoint.h5 every this many epochs (and at the
    /// phase switch); 0 = never.
    pub checkpoint_every: usize,
    /// Who computes the gradients (`--backend`); the optimiser and everything else is shared.
    pub backend: Backend,
}

impl Default for DynTrainConfig {
    fn default() -> DynTrainConfig {
        DynTrainConfig {
            batch_size: 256,
            lr: 1e-3,
            holdout_ratio: 0.2,
            max_holdout: 1000,
            improvement: 0.01,
            patience: 5,
            max_epochs: 0,
            seed: 0,
            checkpoint_every: 10,
            backend: Backend::Native,
        }
    }
}

/// The resolved config of a `train-model` run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    #[serde(default)]
    pub ensemble: EnsembleConfig,
    #[serde(default)]
    pub train: DynTrainConfig,
    #[serde(default)]
    pub rex: RexConfig,
}

impl Validate for DynTrainConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        at_least("train.batch_size", self.batch_size, 1)?;
        positive("train.lr", self.lr)?;
        // An empty holdout scores every member 0.0, so elites and early stopping would be
        // arbitrary; an all-holdout split leaves nothing to train on.
        check(
            self.holdout_ratio > 0.0 && self.holdout_ratio < 1.0,
            "train.holdout_ratio",
            self.holdout_ratio,
            "in (0, 1)",
        )?;
        at_least("train.max_holdout", self.max_holdout, 1)?;
        check(
            self.backend.available(),
            "train.backend",
            self.backend,
            Backend::MISSING_BURN,
        )?;
        non_negative("train.improvement", self.improvement)
    }
}

impl Validate for ModelConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        self.ensemble.validate()?;
        self.train.validate()?;
        self.rex.validate()
    }
}

#[cfg(test)]
mod validate_tests {
    use super::*;

    fn err(f: impl FnOnce(&mut ModelConfig)) -> String {
        let mut c = ModelConfig::default();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    }

    #[test]
    fn every_rule_names_its_key_and_value() {
        assert!(ModelConfig::default().validate().is_ok());
        let e = err(|c| c.train.batch_size = 0);
        assert_eq!(e, "`train.batch_size` = 0: must be ≥ 1");
        let e = err(|c| c.train.lr = -1e-3);
        assert!(
            e.contains("`train.lr` = -0.001") && e.contains("> 0"),
            "{e}"
        );
        let e = err(|c| c.train.holdout_ratio = 0.0);
        assert!(
            e.contains("`train.holdout_ratio` = 0") && e.contains("(0, 1)"),
            "{e}"
        );
        let e = err(|c| c.train.holdout_ratio = 1.0);
        assert!(e.contains("`train.holdout_ratio` = 1"), "{e}");
        let e = err(|c| c.train.max_holdout = 0);
        assert!(e.contains("`train.max_holdout` = 0"), "{e}");
        let e = err(|c| c.train.improvement = -0.01);
        assert!(e.contains("`train.improvement` = -0.01"), "{e}");
        // The sections are checked too.
        let e = err(|c| c.ensemble.members = 0);
        assert!(e.contains("`ensemble.members`"), "{e}");
        let e = err(|c| c.rex.beta = -1.0);
        assert!(e.contains("`rex.beta` = -1"), "{e}");
    }
}
