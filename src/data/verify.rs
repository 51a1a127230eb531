//! Re-simulating a dataset: set each row's recorded state, step its recorded action, and
//! compare with the recorded next observation, reward and terminal flag. Catches a wrong model
//! file, a wrong observation layout, wrong episode ends and broken files (D4RL once shipped
//! wrong qpos/qvel fields).
//!
//! Terminal flags are checked exactly, against the task's healthy check of the recorded next
//! state, so that they do not depend on how closely this MuJoCo reproduces the file's (Hopper's
//! contact margin is treated differently after MuJoCo 2.2; docs/METHOD.md §1).

use super::dataset::{DataError, Dataset};
use crate::env::{Env, Sim, Task};

/// Deviations are |recorded − simulated| / max(1, |simulated|): float32 storage alone gives
/// at most ~6e-8.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct VerifyReport {
    pub rows: usize,
    pub max_next_obs_dev: f64,
    pub worst_next_obs_row: usize,
    pub max_reward_dev: f64,
    pub worst_reward_row: usize,
    /// Recorded observation against qpos[1:] ++ qvel of the recorded state.
    pub max_obs_state_dev: f64,
    /// next_observations[i] against observations[i+1] inside episodes.
    pub max_chain_dev: f64,
    /// Rows whose `terminals` flag is not what the task's termination says of the recorded
    /// next state, and the first of them.
    pub terminal_mismatches: usize,
    pub first_terminal_mismatch: Option<usize>,
}

/// The largest deviation [`verify`] accepts by default for a task's files when they come from
/// another MuJoCo build. HalfCheetah and Walker2d step alike on every MuJoCo version to ~1e-6;
/// Hopper's geoms carry `margin="0.001"`, whose contacts MuJoCo after 2.2 treats differently,
/// so a Hopper step from another version deviates by up to ~0.2 (docs/METHOD.md §1).
pub fn default_tolerance(task: Task) -> f64 {
    match task {
        Task::HalfCheetah | Task::Walker2d => 1e-5,
        Task::Hopper => 0.25,
    }
}

/// Gymnasium's termination of a recorded next observation: the healthy check on
/// qpos[1..] = obs[..nq−1] and on the (clipped) velocities.
fn recorded_terminal(task: Task, next_obs: &[f32]) -> bool {
    let mut env_free = vec![0.0f64; task.nq()];
    for (q, &x) in env_free[1..].iter_mut().zip(next_obs) {
        *q = x as f64;
    }
    let qvel: Vec<f64> = next_obs[task.nq() - 1..]
        .iter()
        .map(|&x| x as f64)
        .collect();
    !task.is_healthy(&env_free, &qvel)
}

impl VerifyReport {
    pub fn max_dev(&self) -> f64 {
        self.max_next_obs_dev
            .max(self.max_reward_dev)
            .max(self.max_obs_state_dev)
            .max(self.max_chain_dev)
    }
}

fn dev(recorded: f32, sim: f64) -> f64 {
    (recorded as f64 - sim).abs() / sim.abs().max(1.0)
}

/// Re-simulates `ds` on its task's standard model.
pub fn verify(
    ds: &Dataset,
    file: &std::path::Path,
    threads: usize,
) -> Result<VerifyReport, DataError> {
    verify_on(ds, file, threads, &Sim::new(ds.task)?)
}

/// Re-simulates `ds` on `sim` (a model file of the same task, e.g. one edited to test a
/// hypothesis about how the file was made).
pub fn verify_on(
    ds: &Dataset,
    file: &std::path::Path,
    threads: usize,
    sim: &Sim,
) -> Result<VerifyReport, DataError> {
    let (Some(qpos), Some(qvel)) = (&ds.qpos, &ds.qvel) else {
        return Err(DataError::invalid(
            file,
            "infos/qpos",
            "missing: this file records no simulator state to re-simulate",
        ));
    };
    let task = ds.task;
    if sim.task != task {
        return Err(DataError::invalid(
            file,
            "metadata/env_id",
            format!("the data is {task}'s, the model file is {}'s", sim.task),
        ));
    }
    let (nq, nv) = (task.nq(), task.nv());
    let model = sim.model.clone();
    let n = ds.len();
    let threads = threads.clamp(1, n.max(1));
    let chunk = n.div_ceil(threads).max(1);
    let parts: Vec<VerifyReport> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .step_by(chunk)
            .map(|start| {
                let model = model.clone();
                s.spawn(move || {
                    let mut env = Env::from_model(task, model);
                    let mut r = VerifyReport::default();
                    for i in start..(start + chunk).min(n) {
                        let (q, v) = (&qpos[i * nq..(i + 1) * nq], &qvel[i * nv..(i + 1) * nv]);
                        // From a fresh simulator: each row's check is the same whichever
                        // worker, after whichever rows, runs it.
                        env.restart_at(q, v);
                        let o = env.obs();
                        for (j, &x) in ds.obs(i).iter().enumerate() {
                            r.max_obs_state_dev = r.max_obs_state_dev.max(dev(x, o[j]));
                        }
                        let a: Vec<f64> = ds.action(i).iter().map(|&x| x as f64).collect();
                        let step = env.step(&a);
                        for (j, &x) in ds.next_obs(i).iter().enumerate() {
                            let d = dev(x, step.obs[j]);
                            if d > r.max_next_obs_dev || d.is_nan() {
                                r.max_next_obs_dev = if d.is_nan() { f64::INFINITY } else { d };
                                r.worst_next_obs_row = i;
                            }
                        }
                        let d = dev(ds.rewards[i], step.reward);
                        if d > r.max_reward_dev || d.is_nan() {
                            r.max_reward_dev = if d.is_nan() { f64::INFINITY } else { d };
                            r.worst_reward_row = i;
                        }
                        // The velocity bounds (Hopper's ±100) apply to the unclipped velocities,
                        // which only the simulator has.
                        let fell = recorded_terminal(task, ds.next_obs(i))
                            || !task.velocities_healthy(env.qvel());
                        if fell != ds.terminals[i] {
                            r.terminal_mismatches += 1;
                            r.first_terminal_mismatch.get_or_insert(i);
                        }
                    }
                    r
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("verify worker panicked"))
            .collect()
    });
    let mut report = VerifyReport {
        rows: n,
        ..Default::default()
    };
    for p in parts {
        if p.max_next_obs_dev > report.max_next_obs_dev {
            report.max_next_obs_dev = p.max_next_obs_dev;
            report.worst_next_obs_row = p.worst_next_obs_row;
        }
        if p.max_reward_dev > report.max_reward_dev {
            report.max_reward_dev = p.max_reward_dev;
            report.worst_reward_row = p.worst_reward_row;
        }
        report.max_obs_state_dev = report.max_obs_state_dev.max(p.max_obs_state_dev);
        report.terminal_mismatches += p.terminal_mismatches;
        report.first_terminal_mismatch =
            match (report.first_terminal_mismatch, p.first_terminal_mismatch) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
    }
    for ep in ds.episodes() {
        for i in ep.start..ep.end.saturating_sub(1) {
            for j in 0..ds.obs_dim() {
                let d = (ds.next_obs(i)[j] - ds.obs(i + 1)[j]).abs() as f64;
                report.max_chain_dev = report.max_chain_dev.max(d);
            }
        }
    }
    Ok(report)
}
