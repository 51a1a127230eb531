//! Twin Q-functions as one 2-member ensemble over the shared input [s, a]: each layer is one
//! batched computation for both critics.
use crate::nn::{Activation, Cache, EnsembleMlp};
use crate::rng::Rng;

#[derive(Clone, Debug, PartialEq)]
pub struct TwinCritic {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub net: EnsembleMlp,
}

impl TwinCritic {
    pub fn new(obs_dim: usize, act_dim: usize, hidden: &[usize], rng: &mut Rng) -> TwinCritic {
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend(hidden);
        sizes.push(1);
        let mut net = EnsembleMlp::new(2, &sizes, Activation::Relu);
        net.init_glorot_uniform(rng);
        TwinCritic {
            obs_dim,
            act_dim,
            net,
        }
    }

    /// Builds the `[B, obs + act]` input.
    pub fn input(&self, obs: &[f32], act: &[f32], batch: usize, out: &mut Vec<f32>) {
        out.clear();
        for b in 0..batch {
            out.extend_from_slice(&obs[b * self.obs_dim..(b + 1) * self.obs_dim]);
            out.extend_from_slice(&act[b * self.act_dim..(b + 1) * self.act_dim]);
        }
    }

    /// Q-values `[2, B]` (critic 1's batch, then critic 2's) in `cache.output()`.
    pub fn forward(&self, input: &[f32], batch: usize, cache: &mut Cache) {
        self.net.forward(input, true, batch, cache);
    }
}
