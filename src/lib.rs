//! mopo-rex: offline model-based RL with Risk-Extrapolated dynamics, in one process.
//!
//! Data flows one way: [`env`] (MuJoCo HalfCheetah) → [`data`] (D4RL-layout HDF5 datasets,
//! collection, combination, verification) → dynamics → policy → eval. The `mopo-rex` binary is a
//! thin CLI ([`cli`]) over this library. Beside the stages: [`io`] (atomic writes, HDF5, the
//! tensor store, CSV logs) and [`run`] (the layout of run directories and their typed files).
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
