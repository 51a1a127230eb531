//! Twin Q-functions as one 2-member ensemble over the shared input [s, a]: each layer is one
//! batched computation for both critics.
use crate::io::tensors::{NamedTensors, transposed};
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

    /// The twin critics (or their targets) as two PyTorch `nn.Sequential(Linear, ReLU, …)`:
    /// `{prefix}.q{1,2}.{2l}.weight` `[out, in]` and `.bias` `[out]`, input concat(obs, act).
    pub fn named_tensors(net: &EnsembleMlp, prefix: &str, t: &mut NamedTensors) {
        for e in 0..net.members {
            for l in 0..net.n_layers() {
                let (din, dout) = (net.sizes[l], net.sizes[l + 1]);
                let w = transposed(net.member_weights(l, e), din, dout);
                t.f32(
                    &format!("{prefix}.q{}.{}.weight", e + 1, 2 * l),
                    &[dout, din],
                    &w,
                );
                t.f32(
                    &format!("{prefix}.q{}.{}.bias", e + 1, 2 * l),
                    &[dout],
                    net.member_biases(l, e),
                );
            }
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
