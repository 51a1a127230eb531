//! Policy evaluation in the real env: N episodes stepped in lockstep so the actor runs on a
//! batch. Episode i always starts from the reset noise of stream (seed, i), so successive
//! evaluations of a run compare policies on the same start states.
use std::sync::Arc;

use super::actor::Actor;
use crate::env::mujoco::Model;
use crate::env::{ACT_DIM, HalfCheetah, OBS_DIM};
use crate::rng::Rng;

use crate::env::half_cheetah::RESET_STREAM as EVAL_STREAM;

#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct EvalResult {
    pub returns: Vec<f64>,
    pub mean: f64,
    pub std: f64,
}

impl EvalResult {
    pub fn from_returns(returns: Vec<f64>) -> EvalResult {
        let n = returns.len().max(1) as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        EvalResult { returns, mean, std }
    }
}

/// Runs `episodes` deterministic (tanh of the mean) episodes of `max_steps` steps.
pub(crate) fn evaluate(
    actor: &Actor,
    model: &Arc<Model>,
    episodes: usize,
    max_steps: usize,
    seed: u64,
) -> EvalResult {
    let mut envs: Vec<HalfCheetah> = (0..episodes)
        .map(|_| HalfCheetah::from_model(model.clone()).with_max_episode_steps(max_steps))
        .collect();
    let mut obs: Vec<f32> = Vec::with_capacity(episodes * OBS_DIM);
    for (i, env) in envs.iter_mut().enumerate() {
        let o = env.reset_with(&mut Rng::derive(seed, EVAL_STREAM, i as u64));
        obs.extend(o.iter().map(|&x| x as f32));
    }
    let mut returns = vec![0.0; episodes];
    let mut action = [0.0f64; ACT_DIM];
    for _ in 0..max_steps {
        let acts = actor.act_deterministic_batch(&obs, episodes);
        for (i, env) in envs.iter_mut().enumerate() {
            for j in 0..ACT_DIM {
                action[j] = acts[i * ACT_DIM + j] as f64;
            }
            let s = env.step(&action);
            returns[i] += s.reward;
            for j in 0..OBS_DIM {
                obs[i * OBS_DIM + j] = s.obs[j] as f32;
            }
        }
    }
    EvalResult::from_returns(returns)
}
