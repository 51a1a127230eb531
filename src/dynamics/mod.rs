//! Stage 3 — learned dynamics: the probabilistic ensemble (MOPO), its training objectives (ERM,
//! V-REx, MM-REx, Group DRO) and trainer. Uses `data`, `nn`; knows nothing of policies.
pub mod bench;
pub mod ensemble;
pub mod normalizer;
pub mod objective;
pub mod trainer;

pub use ensemble::{EnsembleConfig, GaussianEnsemble, ModelStep};
pub use objective::{Objective, RexConfig};
pub use trainer::{DynTrainConfig, ModelConfig, TrainData, TrainSummary, train_ensemble};
