//! The whole study as one command: a declared grid (`configs/study.toml`, or the embedded
//! quickstart) expanded into jobs with dependencies, run locally with parallel workers (skipping
//! finished jobs, resuming interrupted ones, going on past failures) or emitted as Slurm arrays.
//! Jobs are `mopo-rex` command lines, so both ways run identical commands.
pub mod config;
pub mod job_state;
pub mod jobs;
pub mod lock;
pub mod plan;
pub mod runner;
pub mod slurm;

pub use config::StudyConfig;
pub use jobs::{Job, Stage, expand};
