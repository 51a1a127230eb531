//! Policy returns: in the real env, and in learned models (the policy's own model =
//! self-evaluation, any other model = the cross-model matrix). Model episodes start from the real
//! env's initial-state distribution (episode i from reset stream i), act deterministically,
//! and step through the ensemble (per-row random elite, as during training).
//!
//! "True reward" scores a model rollout with HalfCheetah's reward computed from the predicted
//! transition: forward velocity of the predicted next state (obs[8], rootx velocity) − 0.1·Σa².
use std::sync::Arc;

use crate::dynamics::GaussianEnsemble;
use crate::env::half_cheetah::CTRL_COST_WEIGHT;
use crate::env::mujoco::Model;
use crate::env::{ACT_DIM, HalfCheetah, OBS_DIM};
use crate::policy::actor::Actor;
use crate::policy::evaluate::EvalResult;
use crate::rng::Rng;

const START_STREAM: u64 = 0xE7A1;

/// Returns (learned-reward returns, true-reward returns) of `episodes` model episodes.
pub fn model_returns(
    actor: &Actor,
    model: &GaussianEnsemble,
    sim: &Arc<Model>,
    episodes: usize,
    steps: usize,
    seed: u64,
) -> (EvalResult, EvalResult) {
    let mut env = HalfCheetah::from_model(sim.clone());
    let mut obs = Vec::with_capacity(episodes * OBS_DIM);
    for i in 0..episodes {
        let o = env.reset_with(&mut Rng::derive(seed, START_STREAM, i as u64));
        obs.extend(o.iter().map(|&x| x as f32));
    }
    let mut rng = Rng::derive(seed, 0x40DE1, 0);
    let (mut learned, mut truth) = (vec![0.0f64; episodes], vec![0.0f64; episodes]);
    for _ in 0..steps {
        let act = actor.act_deterministic_batch(&obs, episodes);
        let s = model.step(&obs, &act, episodes, &mut rng);
        for i in 0..episodes {
            learned[i] += s.reward[i] as f64;
            let ctrl: f64 = act[i * ACT_DIM..(i + 1) * ACT_DIM]
                .iter()
                .map(|&a| (a as f64).powi(2))
                .sum();
            truth[i] += s.next_obs[i * OBS_DIM + 8] as f64 - CTRL_COST_WEIGHT * ctrl;
        }
        obs = s.next_obs;
    }
    (
        EvalResult::from_returns(learned),
        EvalResult::from_returns(truth),
    )
}
