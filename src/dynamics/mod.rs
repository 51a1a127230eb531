//! Stage 3 — learned dynamics: the probabilistic ensemble (MOPO), its training objectives (ERM,
//! V-REx, MM-REx, Group DRO), trainer, the train-model run directory and β selection by
//! cross-validation. Uses `data`, `nn`; knows nothing of policies.
pub mod accuracy;
#[cfg(feature = "burn")]
pub mod burn_ensemble;
pub mod ensemble;
pub mod minibatch;
pub mod model_env;
pub mod normalizer;
pub mod objective;
pub mod prep;
pub mod select_beta;
pub mod train_config;
pub mod train_run;
pub mod trainer;

pub use ensemble::{EnsembleConfig, GaussianEnsemble, ModelStep, load_model, select_elites};
pub use model_env::{ModelEnv, ModelTransitions};
pub use objective::{Objective, RexConfig};
pub use trainer::{DynTrainConfig, ModelConfig, TrainData, TrainSummary, train_ensemble};
