//! The learned model as an environment: a batch of (state, action) pairs steps through the
//! ensemble (MOPO's step: per-row random elite, sampled next state and reward, the penalty),
//! and the task's termination and true-reward functions, injected, are applied to the
//! predicted transitions. MOPO's rollouts and the evaluation of policies in learned models
//! both step through here.
use super::GaussianEnsemble;
use crate::rng::Rng;

/// Whether a transition (obs, action, next obs) ends the episode.
pub(crate) type TerminationFn = fn(&[f32], &[f32], &[f32]) -> bool;
/// The task's reward of a transition, computed from the predicted next observation and action.
pub(crate) type RewardFn = fn(&[f32], &[f32]) -> f64;

/// One batch of model transitions, row-major.
#[derive(Clone, Debug, Default)]
pub struct ModelTransitions {
    /// `[B, obs]`
    pub next_obs: Vec<f32>,
    /// The model's own (learned) reward, `[B]`.
    pub reward: Vec<f32>,
    /// MOPO's uncertainty u = max over all members of ‖σ‖₂, `[B]`.
    pub penalty: Vec<f32>,
    /// The task's reward of the predicted transition, `[B]`.
    pub true_reward: Vec<f64>,
    pub terminal: Vec<bool>,
}

pub struct ModelEnv<'a> {
    pub model: &'a GaussianEnsemble,
    pub terminal: TerminationFn,
    pub true_reward: RewardFn,
}

impl<'a> ModelEnv<'a> {
    /// HalfCheetah in a learned model: never terminates; true reward from the predicted state.
    pub fn half_cheetah(model: &'a GaussianEnsemble) -> ModelEnv<'a> {
        ModelEnv {
            model,
            terminal: crate::env::half_cheetah::never_terminates,
            true_reward: crate::env::half_cheetah::reward_from_obs,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.model.obs_dim
    }

    /// Steps `batch` rows of `obs` (`[B, obs]`) with `act` (`[B, act]`).
    pub fn step(&self, obs: &[f32], act: &[f32], batch: usize, rng: &mut Rng) -> ModelTransitions {
        let (o, a) = (self.model.obs_dim, self.model.act_dim);
        let s = self.model.step(obs, act, batch, rng);
        let mut true_reward = Vec::with_capacity(batch);
        let mut terminal = Vec::with_capacity(batch);
        for i in 0..batch {
            let (oi, ai) = (&obs[i * o..(i + 1) * o], &act[i * a..(i + 1) * a]);
            let ni = &s.next_obs[i * o..(i + 1) * o];
            true_reward.push((self.true_reward)(ni, ai));
            terminal.push((self.terminal)(oi, ai, ni));
        }
        ModelTransitions {
            next_obs: s.next_obs,
            reward: s.reward,
            penalty: s.penalty,
            true_reward,
            terminal,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{ACT_DIM, OBS_DIM};

    #[test]
    fn steps_like_the_ensemble_and_applies_the_injected_functions() {
        let model = crate::dynamics::ensemble::tiny_for_tests(3, 2);
        let obs = vec![0.2f32; 4 * OBS_DIM];
        let act = vec![0.5f32; 4 * ACT_DIM];
        let env = ModelEnv {
            model: &model,
            terminal: |_, _, next| next[0] > 0.0,
            true_reward: crate::env::half_cheetah::reward_from_obs,
        };
        let t = env.step(&obs, &act, 4, &mut Rng::new(2));
        let raw = model.step(&obs, &act, 4, &mut Rng::new(2));
        assert_eq!(t.next_obs, raw.next_obs);
        assert_eq!(t.reward, raw.reward);
        assert_eq!(t.penalty, raw.penalty);
        for i in 0..4 {
            let next = &t.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM];
            assert_eq!(t.terminal[i], next[0] > 0.0);
            let want = next[8] as f64 - 0.1 * 6.0 * 0.25;
            assert!((t.true_reward[i] - want).abs() < 1e-9);
        }
    }
}
