//! The tanh-squashed Gaussian actor: an MLP maps an observation to the mean and log-std of a
//! Gaussian over pre-squash actions u; the action is a = tanh(u).
//!
//! log π(a|s) = Σ_j [ −½ε_j² − log σ_j − ½ log 2π − log(1 − tanh² u_j) ], with
//! log(1 − tanh² u) = 2(log 2 − u − softplus(−2u)) for stability (as TF-Probability's tanh
//! bijector). The backward pass is written out by hand (reparameterised: ε is held fixed).
use serde::{Deserialize, Serialize};

use crate::io::tensors::{NamedTensors, transposed};
use crate::nn::{Activation, Cache, EnsembleMlp};
use crate::rng::Rng;

const HALF_LOG_2PI: f32 = 0.918_938_5;
const LN_2: f32 = std::f32::consts::LN_2;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    /// log σ is clipped to [min, max] (softlearning: [−20, 2]); no gradient outside.
    pub log_std_min: f32,
    pub log_std_max: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Actor {
    pub cfg: ActorConfig,
    pub net: EnsembleMlp,
}

/// A batch of sampled actions with what the backward pass needs.
#[derive(Clone, Debug, Default)]
pub struct ActorSample {
    pub batch: usize,
    /// a = tanh(u), `[B, A]`.
    pub actions: Vec<f32>,
    /// log π(a|s), `[B]`.
    pub log_probs: Vec<f32>,
    eps: Vec<f32>,
    std: Vec<f32>,
    /// Whether log σ was inside the clip range (gradient passes).
    std_free: Vec<bool>,
}

/// log(1 − tanh²(u)), stable for large |u|.
#[inline]
pub(crate) fn log1m_tanh2(u: f32) -> f32 {
    2.0 * (LN_2 - u - crate::nn::softplus(-2.0 * u))
}

impl Actor {
    pub fn new(cfg: ActorConfig, rng: &mut Rng) -> Actor {
        let mut sizes = vec![cfg.obs_dim];
        sizes.extend(&cfg.hidden);
        sizes.push(2 * cfg.act_dim);
        let mut net = EnsembleMlp::new(1, &sizes, Activation::Relu);
        net.init_glorot_uniform(rng);
        Actor { cfg, net }
    }

    /// Same architecture, given parameters (checked by the caller's loader).
    pub fn with_params(cfg: ActorConfig, params: Vec<f32>) -> Actor {
        let mut a = Actor::new(cfg, &mut Rng::new(0));
        assert_eq!(a.net.params.len(), params.len(), "actor parameter count");
        a.net.params = params;
        a
    }

    /// Samples a ~ π(·|s) for a batch `[B, obs]`, keeping the forward pass in `cache`.
    pub fn sample(
        &self,
        obs: &[f32],
        batch: usize,
        rng: &mut Rng,
        cache: &mut Cache,
        out: &mut ActorSample,
    ) {
        let eps = self.noise(batch, rng);
        self.sample_with(obs, batch, &eps, cache, out);
    }

    /// Actions tanh(m + σ·`eps`) for many rows (a model rollout's start states), without what
    /// a backward pass needs: the network runs over chunks of rows that stay in cache, split
    /// over `threads` threads. Each action is the one [`sample_with`](Self::sample_with) gives.
    pub fn sample_actions(
        &self,
        obs: &[f32],
        batch: usize,
        eps: &[f32],
        threads: usize,
    ) -> Vec<f32> {
        /// Rows per chunk: its two hidden activations (2 × 512 × 256 floats) and the weights
        /// fit a 2 MiB L2.
        const CHUNK: usize = 512;
        let a_n = self.cfg.act_dim;
        assert_eq!(eps.len(), batch * a_n, "noise shape");
        let y = self.net.predict_par(obs, true, batch, CHUNK, threads);
        let mut actions = vec![0.0f32; batch * a_n];
        for ((row, a), e) in y
            .chunks_exact(2 * a_n)
            .zip(actions.chunks_exact_mut(a_n))
            .zip(eps.chunks_exact(a_n))
        {
            for j in 0..a_n {
                a[j] = self.pre_squash(row[j], row[a_n + j], e[j]).2.tanh();
            }
        }
        actions
    }

    /// From a row's mean, raw log-std and noise: the clipped log σ, σ and u = m + σε (the
    /// action is tanh u), one formula for every sampling path.
    #[inline]
    fn pre_squash(&self, mean: f32, raw_log_std: f32, eps: f32) -> (f32, f32, f32) {
        let ls = raw_log_std.clamp(self.cfg.log_std_min, self.cfg.log_std_max);
        let std = ls.exp();
        (ls, std, mean + std * eps)
    }

    /// The ε ~ N(0, I) of one [`sample`](Self::sample) of `batch` rows, `[B, A]` row-major:
    /// drawn once here so that either network backend can be handed the same draws.
    pub fn noise(&self, batch: usize, rng: &mut Rng) -> Vec<f32> {
        (0..batch * self.cfg.act_dim)
            .map(|_| rng.normal() as f32)
            .collect()
    }

    /// [`sample`](Self::sample) with given noise `eps` `[B, A]`: u = m + σε, a = tanh(u).
    pub fn sample_with(
        &self,
        obs: &[f32],
        batch: usize,
        eps: &[f32],
        cache: &mut Cache,
        out: &mut ActorSample,
    ) {
        let a_n = self.cfg.act_dim;
        assert_eq!(eps.len(), batch * a_n, "noise shape");
        self.net.forward(obs, true, batch, cache);
        let y = cache.output();
        out.batch = batch;
        out.actions.resize(batch * a_n, 0.0);
        out.log_probs.resize(batch, 0.0);
        out.eps.resize(batch * a_n, 0.0);
        out.std.resize(batch * a_n, 0.0);
        out.std_free.resize(batch * a_n, true);
        for b in 0..batch {
            let row = &y[b * 2 * a_n..(b + 1) * 2 * a_n];
            let mut lp = 0.0;
            for j in 0..a_n {
                let raw = row[a_n + j];
                let i = b * a_n + j;
                let eps = eps[i];
                let (ls, std, u) = self.pre_squash(row[j], raw, eps);
                out.actions[i] = u.tanh();
                out.eps[i] = eps;
                out.std[i] = std;
                out.std_free[i] = raw >= self.cfg.log_std_min && raw <= self.cfg.log_std_max;
                lp += -0.5 * eps * eps - ls - HALF_LOG_2PI - log1m_tanh2(u);
            }
            out.log_probs[b] = lp;
        }
    }

    /// Backward of a loss L(a, log π) through the last `sample`. `d_actions` = ∂L/∂a `[B, A]`,
    /// `d_logp` = ∂L/∂log π `[B]`. Parameter gradients are written to `grads` (its old values
    /// are neither read nor kept).
    pub fn backward(
        &self,
        cache: &mut Cache,
        s: &ActorSample,
        d_actions: &[f32],
        d_logp: &[f32],
        grads: &mut [f32],
    ) {
        let a_n = self.cfg.act_dim;
        let mut d_out = vec![0.0f32; s.batch * 2 * a_n];
        for b in 0..s.batch {
            for j in 0..a_n {
                let i = b * a_n + j;
                let a = s.actions[i];
                // ∂L/∂u: through a = tanh(u), and through −log(1 − tanh² u) in log π.
                let du = d_actions[i] * (1.0 - a * a) + d_logp[b] * 2.0 * a;
                d_out[b * 2 * a_n + j] = du;
                // u = m + σε, σ = exp(ls): ∂u/∂ls = σε; plus log π's direct −ls term.
                d_out[b * 2 * a_n + a_n + j] = if s.std_free[i] {
                    du * s.std[i] * s.eps[i] - d_logp[b]
                } else {
                    0.0
                };
            }
        }
        self.net.backward_set(cache, &d_out, grads, None);
    }

    /// The actor as a PyTorch `nn.Sequential(Linear, ReLU, …, Linear)` named `actor`: layer l
    /// is `actor.{2l}.weight` `[out, in]` (as `nn.Linear`) and `actor.{2l}.bias` `[out]`. The
    /// last layer has 2·act_dim outputs: the mean, then the unclipped log-std. The architecture
    /// goes into the metadata.
    pub fn named_tensors(&self, t: &mut NamedTensors) {
        let net = &self.net;
        let mut layers = Vec::new();
        for l in 0..net.n_layers() {
            let (din, dout) = (net.sizes[l], net.sizes[l + 1]);
            let w = transposed(net.member_weights(l, 0), din, dout);
            t.f32(&format!("actor.{}.weight", 2 * l), &[dout, din], &w);
            t.f32(
                &format!("actor.{}.bias", 2 * l),
                &[dout],
                net.member_biases(l, 0),
            );
            layers.push(format!("Linear({din}, {dout})"));
        }
        let c = &self.cfg;
        t.meta("network", "actor")
            .meta(
                "layers",
                format!("Sequential({})", layers.join(", ReLU(), ")),
            )
            .meta_json("sizes", &net.sizes)
            .meta("activation", "relu")
            .meta_json("obs_dim", &c.obs_dim)
            .meta_json("act_dim", &c.act_dim)
            .meta_json("hidden", &c.hidden)
            .meta_json("log_std_min", &c.log_std_min)
            .meta_json("log_std_max", &c.log_std_max)
            .meta(
                "weight_layout",
                "actor.{2l}.weight is [out, in] as torch.nn.Linear: y = x @ W.T + b",
            )
            .meta(
                "output",
                "y = actor(obs); mean = y[..., :act_dim]; \
                 log_std = clamp(y[..., act_dim:], log_std_min, log_std_max)",
            )
            .meta(
                "action",
                "deterministic: tanh(mean); stochastic: tanh(mean + exp(log_std) * eps), \
                 eps ~ N(0, I)",
            );
    }

    /// Deterministic action tanh(mean) for one observation (evaluation).
    pub fn act_deterministic(&self, obs: &[f32], cache: &mut Cache) -> Vec<f32> {
        self.net.forward(obs, true, 1, cache);
        cache.output()[..self.cfg.act_dim]
            .iter()
            .map(|m| m.tanh())
            .collect()
    }

    /// Deterministic actions for a batch `[B, obs]`.
    pub fn act_deterministic_batch(&self, obs: &[f32], batch: usize) -> Vec<f32> {
        let y = self.net.predict(obs, true, batch, 4096);
        let a_n = self.cfg.act_dim;
        (0..batch)
            .flat_map(|b| {
                y[b * 2 * a_n..b * 2 * a_n + a_n]
                    .iter()
                    .map(|m| m.tanh())
                    .collect::<Vec<_>>()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ActorConfig {
        ActorConfig {
            obs_dim: 3,
            act_dim: 2,
            hidden: vec![8, 8],
            log_std_min: -20.0,
            log_std_max: 2.0,
        }
    }

    /// Standard normal CDF via erf's series-free Abramowitz–Stegun 7.1.26 would be too coarse;
    /// integrate the density of a = tanh(u) numerically instead.
    #[test]
    fn log_prob_is_the_density_of_the_squashed_gaussian() {
        // 1-D: p(a) = N(atanh a; m, σ) / (1 − a²). Check log π against it, and that it
        // integrates to one over (−1, 1).
        let (m, ls) = (0.3f64, -0.4f64);
        let s = ls.exp();
        let density = |a: f64| {
            let u = a.atanh();
            (-(u - m).powi(2) / (2.0 * s * s)).exp()
                / (s * (2.0 * std::f64::consts::PI).sqrt())
                / (1.0 - a * a)
        };
        for &eps in &[-2.0f32, -0.5, 0.0, 0.7, 1.9] {
            let u = m as f32 + s as f32 * eps;
            let lp = -0.5 * eps * eps - ls as f32 - HALF_LOG_2PI - log1m_tanh2(u);
            let want = density((u as f64).tanh()).ln();
            assert!((lp as f64 - want).abs() < 1e-4, "eps {eps}: {lp} vs {want}");
        }
        let n = 200_000;
        let total: f64 = (0..n)
            .map(|i| density(-1.0 + (i as f64 + 0.5) * 2.0 / n as f64) * 2.0 / n as f64)
            .sum();
        assert!((total - 1.0).abs() < 1e-3, "{total}");
        // Far in the tails the stable form stays finite.
        assert!(log1m_tanh2(30.0).is_finite() && log1m_tanh2(-30.0).is_finite());
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = Rng::new(4);
        let actor = Actor::new(cfg(), &mut rng);
        let batch = 4;
        let obs: Vec<f32> = (0..batch * 3).map(|_| rng.normal() as f32).collect();
        let wa: Vec<f32> = (0..batch * 2).map(|_| rng.normal() as f32).collect();
        let wl: Vec<f32> = (0..batch).map(|_| rng.normal() as f32).collect();
        // L = Σ wa·a + Σ wl·logπ with the same noise (same rng state) every time.
        let loss = |a: &Actor| -> f64 {
            let mut c = Cache::default();
            let mut s = ActorSample::default();
            a.sample(&obs, batch, &mut Rng::new(99), &mut c, &mut s);
            s.actions
                .iter()
                .zip(&wa)
                .map(|(x, w)| (x * w) as f64)
                .sum::<f64>()
                + s.log_probs
                    .iter()
                    .zip(&wl)
                    .map(|(x, w)| (x * w) as f64)
                    .sum::<f64>()
        };
        let mut c = Cache::default();
        let mut s = ActorSample::default();
        actor.sample(&obs, batch, &mut Rng::new(99), &mut c, &mut s);
        let mut grads = vec![0.0; actor.net.params.len()];
        actor.backward(&mut c, &s, &wa, &wl, &mut grads);
        let h = 1e-3;
        let mut checked = 0;
        for i in (0..grads.len()).step_by(5) {
            let mut p = actor.clone();
            p.net.params[i] += h;
            let up = loss(&p);
            p.net.params[i] -= 2.0 * h;
            let num = (up - loss(&p)) / (2.0 * h as f64);
            assert!(
                (num - grads[i] as f64).abs() < 3e-2 * (1.0 + num.abs()),
                "param {i}: {num} vs {}",
                grads[i]
            );
            checked += 1;
        }
        assert!(checked > 20);
    }

    /// The rollout's actions: chunked and split over threads, they are the bits of one
    /// whole-batch `sample_with`, on the SAC architecture (256-wide layers, which take the
    /// `gemm` crate's kernels) and a batch that is no multiple of the chunk.
    #[test]
    fn rollout_actions_are_sample_with_actions_on_any_thread_count() {
        let c = ActorConfig {
            obs_dim: 17,
            act_dim: 6,
            hidden: vec![256, 256],
            log_std_min: -20.0,
            log_std_max: 2.0,
        };
        let mut rng = Rng::new(6);
        let actor = Actor::new(c, &mut rng);
        let batch = 2_345;
        let obs: Vec<f32> = (0..batch * 17).map(|_| rng.normal() as f32).collect();
        let eps = actor.noise(batch, &mut rng);
        let (mut cache, mut s) = (Cache::default(), ActorSample::default());
        actor.sample_with(&obs, batch, &eps, &mut cache, &mut s);
        for threads in [1, 2, 3] {
            let a = actor.sample_actions(&obs, batch, &eps, threads);
            assert!(a == s.actions, "{threads} thread(s)");
        }
    }

    #[test]
    fn clipped_log_std_gets_no_gradient() {
        let mut rng = Rng::new(5);
        let mut c = cfg();
        c.log_std_max = -50.0; // every log σ is clipped
        c.log_std_min = -60.0;
        let actor = Actor::new(c, &mut rng);
        let obs = vec![0.5f32; 3];
        let mut cache = Cache::default();
        let mut s = ActorSample::default();
        actor.sample(&obs, 1, &mut rng, &mut cache, &mut s);
        assert!(s.std_free.iter().all(|f| !f));
    }
}
