//! Policy returns: in the real env, and in learned models (the policy's own model =
//! self-evaluation, any other model = the cross-model matrix). Model episodes start from the real
//! env's initial-state distribution (episode i from reset stream i), act deterministically,
//! and step through the ensemble (per-row random elite, as during training).
//!
//! A model episode whose state leaves the box |x| ≤ 100 or becomes non-finite ends there (the
//! learned model has blown up; OfflineRL-Kit's HalfCheetah termination uses the same bound),
//! so a return cannot run off to infinity; `model_returns` counts such episodes.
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

/// Bound on every state component of a model rollout.
pub const STATE_BOUND: f32 = 100.0;

/// Returns (learned-reward returns, true-reward returns) of `episodes` model episodes.
pub fn model_returns(
    actor: &Actor,
    model: &GaussianEnsemble,
    sim: &Arc<Model>,
    episodes: usize,
    steps: usize,
    seed: u64,
) -> (EvalResult, EvalResult) {
    let (l, t, _) = model_returns_counted(actor, model, sim, episodes, steps, seed);
    (l, t)
}

/// As [`model_returns`], plus how many episodes ended early because the model blew up.
pub fn model_returns_counted(
    actor: &Actor,
    model: &GaussianEnsemble,
    sim: &Arc<Model>,
    episodes: usize,
    steps: usize,
    seed: u64,
) -> (EvalResult, EvalResult, usize) {
    let mut env = HalfCheetah::from_model(sim.clone());
    let mut obs = Vec::with_capacity(episodes * OBS_DIM);
    for i in 0..episodes {
        let o = env.reset_with(&mut Rng::derive(seed, START_STREAM, i as u64));
        obs.extend(o.iter().map(|&x| x as f32));
    }
    let mut rng = Rng::derive(seed, 0x40DE1, 0);
    let (mut learned, mut truth) = (vec![0.0f64; episodes], vec![0.0f64; episodes]);
    let mut alive = vec![true; episodes];
    for _ in 0..steps {
        let act = actor.act_deterministic_batch(&obs, episodes);
        let s = model.step(&obs, &act, episodes, &mut rng);
        for i in 0..episodes {
            if !alive[i] {
                continue;
            }
            let next = &s.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM];
            if !s.reward[i].is_finite()
                || next.iter().any(|x| !x.is_finite() || x.abs() > STATE_BOUND)
            {
                alive[i] = false;
                continue;
            }
            learned[i] += s.reward[i] as f64;
            let ctrl: f64 = act[i * ACT_DIM..(i + 1) * ACT_DIM]
                .iter()
                .map(|&a| (a as f64).powi(2))
                .sum();
            truth[i] += next[8] as f64 - CTRL_COST_WEIGHT * ctrl;
        }
        // Ended episodes keep stepping from a clamped state so the batch stays finite.
        obs = s
            .next_obs
            .iter()
            .map(|x| {
                if x.is_finite() {
                    x.clamp(-STATE_BOUND, STATE_BOUND)
                } else {
                    0.0
                }
            })
            .collect();
        if !alive.iter().any(|&a| a) {
            break;
        }
    }
    let ended = alive.iter().filter(|a| !**a).count();
    (
        EvalResult::from_returns(learned),
        EvalResult::from_returns(truth),
        ended,
    )
}
