//! Stage 1 — simulation. MuJoCo 2.2 over FFI and the HalfCheetah task on top of it.
//! Tensor-free; uses only `std` and `rng`.
pub mod half_cheetah;
pub mod mujoco;

pub use half_cheetah::{ACT_DIM, Action, HalfCheetah, NQ, NV, OBS_DIM, Obs, Step, StepInfo};
