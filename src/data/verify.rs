//! Re-simulating a dataset: set each row's recorded state, step its recorded action, and
//! compare with the recorded next observation and reward. Catches a wrong model file, a wrong
//! observation layout and broken files (D4RL once shipped wrong qpos/qvel fields).
use std::sync::Arc;

use super::dataset::{DataError, Dataset};
use crate::env::{HalfCheetah, NQ, NV, OBS_DIM};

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

pub fn verify(
    ds: &Dataset,
    file: &std::path::Path,
    threads: usize,
) -> Result<VerifyReport, DataError> {
    let (Some(qpos), Some(qvel)) = (&ds.qpos, &ds.qvel) else {
        return Err(DataError::invalid(
            file,
            "infos/qpos",
            "missing: this file records no simulator state to re-simulate",
        ));
    };
    let model = Arc::new(HalfCheetah::load_model()?);
    let n = ds.len();
    let threads = threads.clamp(1, n.max(1));
    let chunk = n.div_ceil(threads).max(1);
    let parts: Vec<VerifyReport> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .step_by(chunk)
            .map(|start| {
                let model = model.clone();
                s.spawn(move || {
                    let mut env = HalfCheetah::from_model(model);
                    let mut r = VerifyReport::default();
                    for i in start..(start + chunk).min(n) {
                        let (q, v) = (&qpos[i * NQ..(i + 1) * NQ], &qvel[i * NV..(i + 1) * NV]);
                        env.set_state(q, v);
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
                        if d > r.max_reward_dev {
                            r.max_reward_dev = d;
                            r.worst_reward_row = i;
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
    }
    for ep in ds.episodes() {
        for i in ep.start..ep.end.saturating_sub(1) {
            for j in 0..OBS_DIM {
                let d = (ds.next_obs(i)[j] - ds.obs(i + 1)[j]).abs() as f64;
                report.max_chain_dev = report.max_chain_dev.max(d);
            }
        }
    }
    Ok(report)
}
