//! Stage 4 — control: SAC (tanh-Gaussian actor, twin critics, learned temperature), its replay
//! buffer, online training on the real env (the demonstrators), and policy snapshots. Uses
//! `nn`, `env`, `data`.
pub mod actor;
#[cfg(feature = "burn")]
pub mod burn_sac;
pub mod critic;
pub mod demo_run;
pub mod evaluate;
pub mod mopo;
pub mod online;
pub mod replay;
pub mod sac;
pub mod sac_config;
pub mod snapshot;
pub mod train_run;

/// What a training loop's sink (the files it writes to) may fail with.
pub type SinkError = Box<dyn std::error::Error + Send + Sync>;
