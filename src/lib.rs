//! mopo-rex: offline model-based RL with Risk-Extrapolated dynamics, in one process.
//!
//! Data flows one way: [`env`] (MuJoCo HalfCheetah) → [`data`] (D4RL-layout HDF5 datasets,
//! collection, combination, verification) → [`dynamics`] (the Gaussian ensemble and its
//! ERM/V-REx training) → [`policy`] (SAC demonstrators, MOPO) → [`eval`] (scores, returns,
//! the report). The `mopo-rex` binary is a thin CLI ([`cli`]) over this library; [`pipeline`]
//! drives whole studies and [`bench`] times the stages. Beside the stages: [`nn`] (the
//! batched MLPs, GEMM and SIMD kernels, Adam), [`io`] (atomic writes, HDF5, the tensor store,
//! CSV logs), [`run`] (run directories, their typed files and the shared run driver),
//! [`config`] and [`rng`].
//!
//! The public surface is what a caller outside the crate builds on: each stage's data types
//! (`env::HalfCheetah`, `data::Dataset`, `dynamics::ensemble::GaussianEnsemble`,
//! `policy::sac::Sac`, `policy::replay::Replay`), its configs and entry points (`train_model`,
//! `train_policy_run`, `train_demo_run`, `eval_models`, `eval_policies`), the kernels the examples time, and
//! `cli::main`. Helpers that only the crate itself calls are `pub(crate)`.
pub mod bench;
pub mod cli;
pub mod config;
pub mod data;
pub mod dynamics;
pub mod env;
pub mod eval;
pub mod io;
pub mod nn;
pub mod pipeline;
pub mod policy;
pub mod rng;
pub mod run;
