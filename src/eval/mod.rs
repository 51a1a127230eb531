//! Stage 5 — measurement and reporting: model accuracy in and out of distribution, policy
//! returns in the real env and in learned models, the penalty-vs-error fit, and the study's
//! tables and plots. Uses every stage above; reads run directories, writes tables and plots.
pub mod gather;
pub mod model_eval;
pub mod pdf;
pub mod penalty;
pub mod plot;
pub mod policy_eval;
pub mod predict;
pub mod report;
pub mod thesis;
pub mod tidy;
