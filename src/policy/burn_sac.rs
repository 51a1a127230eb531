//! SAC's networks as burn modules (`--features burn`), differentiated by burn's autodiff
//! instead of the hand-written backward passes of [`Actor`](super::actor::Actor) and
//! [`TwinCritic`](super::critic::TwinCritic).
//!
//! In: a [`Sac`] (its actor, twin critics, target critics and log α are copied in, so both
//! backends share one checkpoint), a minibatch and the noise ε `[B, A]` that the native side
//! drew. Out: each loss of [`Sac::update`]'s steps, the statistic it reports and ∂loss/∂parameter
//! in the native flat layout, which the native Adam applies. The noise, the optimisers, the
//! targets' Polyak averaging and the update schedule stay the native ones, so a run does not
//! depend on the backend beyond float rounding.
//!
//! The math is the module doc of [`super::sac`] and [`super::actor`]: a = tanh(m + σε) with
//! log σ clipped, log π = Σ_j [−½ε² − log σ − ½ log 2π − 2(log 2 − u − softplus(−2u))].
use burn::module::{Module, Param};
use burn::tensor::activation::{relu, softplus};
use burn::tensor::{Device, Gradients, Tensor};

use super::actor::Actor;
use super::critic::TwinCritic;
use super::replay::Batch;
use super::sac_config::{SacView, TemperatureRule};
use crate::dynamics::burn_ensemble::{tensor, train_device, values};
use crate::nn::EnsembleMlp;

const HALF_LOG_2PI: f32 = 0.918_938_5;
const LN_2: f32 = std::f32::consts::LN_2;

/// An [`EnsembleMlp`] with ReLU between layers: layer l is h ↦ h·W_l + b_l for every member.
#[derive(Module, Debug)]
pub struct BurnMlp {
    /// `[E, in_l, out_l]`, member-major exactly as the native flat vector.
    weights: Vec<Param<Tensor<3>>>,
    /// `[E, 1, out_l]` (the native `[E, out_l]`, broadcast over rows).
    biases: Vec<Param<Tensor<3>>>,
}

impl BurnMlp {
    /// `net`'s parameters on `device`.
    pub fn from_native(net: &EnsembleMlp, device: &Device) -> BurnMlp {
        let e = net.members;
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for l in 0..net.n_layers() {
            let (i, o) = (net.sizes[l], net.sizes[l + 1]);
            weights.push(Param::from_tensor(tensor(
                &net.params[net.weight_range(l)],
                [e, i, o],
                device,
            )));
            biases.push(Param::from_tensor(tensor(
                &net.params[net.bias_range(l)],
                [e, 1, o],
                device,
            )));
        }
        BurnMlp { weights, biases }
    }

    /// Writes the parameters into `net` (same architecture): the inverse of
    /// [`from_native`](Self::from_native).
    pub fn write_native(&self, net: &mut EnsembleMlp) {
        for l in 0..self.weights.len() {
            let (wr, br) = (net.weight_range(l), net.bias_range(l));
            net.params[wr].copy_from_slice(&values(self.weights[l].val()));
            net.params[br].copy_from_slice(&values(self.biases[l].val()));
        }
    }

    /// Every member's output `[E, B, out]` of a shared input `x` `[B, in]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<3> {
        let e = self.weights[0].val().dims()[0];
        let [b, i] = x.dims();
        let last = self.weights.len() - 1;
        let mut h = x.reshape([1, b, i]).expand([e as i64, -1, -1]);
        for (l, (w, bias)) in self.weights.iter().zip(&self.biases).enumerate() {
            h = h.matmul(w.val()) + bias.val();
            if l < last {
                h = relu(h);
            }
        }
        h
    }

    /// ∂/∂parameter from `grads` in the native flat layout (zeros where none reached it).
    pub fn grads(&self, grads: &Gradients) -> Vec<f32> {
        let mut out = Vec::new();
        for (w, b) in self.weights.iter().zip(&self.biases) {
            for p in [w.val(), b.val()] {
                let n = p.shape().num_elements();
                out.extend(p.grad(grads).map(values).unwrap_or_else(|| vec![0.0; n]));
            }
        }
        out
    }
}

/// The actor, twin critics, target critics and log α of one [`Sac`] on burn's autodiff CPU
/// device.
#[derive(Debug)]
pub struct BurnSac {
    pub actor: BurnMlp,
    pub critic: BurnMlp,
    pub target: BurnMlp,
    /// `[1]`
    pub log_alpha: Param<Tensor<1>>,
}

impl BurnSac {
    /// `sac`'s current networks (the weights move every update because Adam is native).
    pub fn from_native(sac: &SacView) -> BurnSac {
        let device = train_device();
        BurnSac {
            actor: BurnMlp::from_native(&sac.actor.net, &device),
            critic: BurnMlp::from_native(&sac.critic.net, &device),
            target: BurnMlp::from_native(sac.target, &device),
            log_alpha: Param::from_tensor(tensor(&[sac.log_alpha], [1], &device)),
        }
    }

    /// Writes every network into the native ones and returns log α: the inverse of
    /// [`from_native`](Self::from_native).
    pub fn write_native(
        &self,
        actor: &mut Actor,
        critic: &mut TwinCritic,
        target: &mut EnsembleMlp,
    ) -> f32 {
        self.actor.write_native(&mut actor.net);
        self.critic.write_native(&mut critic.net);
        self.target.write_native(target);
        values(self.log_alpha.val())[0]
    }

    fn device(&self) -> Device {
        self.log_alpha.val().device()
    }

    /// a = tanh(m + σε) `[B, A]` and log π(a|s) `[B, 1]` for states `obs` `[B, obs]` and noise
    /// `eps` `[B, A]`.
    /// `actor` is [`Self::actor`] or, where no gradient is wanted, its `valid()` copy (an
    /// autodiff graph that is never consumed would be kept alive).
    pub fn sample(
        &self,
        actor: &BurnMlp,
        sac: &SacView,
        obs: Tensor<2>,
        eps: &[f32],
    ) -> (Tensor<2>, Tensor<2>) {
        let c = &sac.actor.cfg;
        let [b, _] = obs.dims();
        let a_n = c.act_dim;
        let y = actor.forward(obs).reshape([b, 2 * a_n]);
        let mean = y.clone().narrow(1, 0, a_n);
        let log_std = y.narrow(1, a_n, a_n).clamp(c.log_std_min, c.log_std_max);
        let eps = tensor(eps, [b, a_n], &self.device());
        let u = mean + log_std.clone().exp() * eps.clone();
        // log(1 − tanh² u) = 2(log 2 − u − softplus(−2u)).
        let log1m_tanh2 = (u.clone().neg().add_scalar(LN_2)
            - softplus(u.clone().mul_scalar(-2.0), 1.0))
        .mul_scalar(2.0);
        let log_prob = (eps.square().mul_scalar(-0.5) - log_std - log1m_tanh2)
            .add_scalar(-HALF_LOG_2PI)
            .sum_dim(1);
        (u.tanh(), log_prob)
    }

    /// min(Q₁, Q₂) `[B, 1]` of `net` (critics or targets) at (obs, act).
    fn min_q(net: &BurnMlp, obs: Tensor<2>, act: Tensor<2>) -> (Tensor<2>, Tensor<3>) {
        let [b, _] = obs.dims();
        let q = net.forward(Tensor::cat(vec![obs, act], 1)); // [2, B, 1]
        let q1 = q.clone().narrow(0, 0, 1).reshape([b, 1]);
        let q2 = q.clone().narrow(0, 1, 1).reshape([b, 1]);
        (q1.min_pair(q2), q)
    }

    fn states(&self, v: &[f32], b: usize) -> Tensor<2> {
        tensor(v, [b, v.len() / b], &self.device())
    }

    /// Steps 1–2: (critic loss, mean Q, ∂loss/∂critic parameters) with next-state noise `eps`.
    pub fn critic_step(&self, sac: &SacView, b: &Batch, eps: &[f32]) -> (f32, f32, Vec<f32>) {
        let (n, cfg) = (b.len, &sac.cfg);
        let device = self.device();
        let next = self.states(&b.next_obs, n);
        // The targets y are constants: no graph through the actor or the target critics.
        let (a_next, lp_next) = self.sample(&self.actor.valid(), sac, next.clone(), eps);
        let (tq, _) = Self::min_q(&self.target.valid(), next, a_next);
        let rew = tensor(&b.rew, [n, 1], &device);
        let not_done: Vec<f32> = b.done.iter().map(|&d| if d { 0.0 } else { 1.0 }).collect();
        let not_done = tensor(&not_done, [n, 1], &device);
        let y = (rew.mul_scalar(cfg.reward_scale)
            + (not_done * (tq - lp_next.mul_scalar(sac.alpha()))).mul_scalar(cfg.gamma))
        .detach()
        .reshape([1, n, 1]);
        let q = self.critic.forward(Tensor::cat(
            vec![self.states(&b.obs, n), self.states(&b.act, n)],
            1,
        ));
        let q_mean = values(q.clone().mean())[0];
        let loss = (q - y)
            .square()
            .mean_dim(1)
            .sum()
            .mul_scalar(cfg.q_loss_scale);
        let grads = loss.backward();
        (values(loss)[0], q_mean, self.critic.grads(&grads))
    }

    /// Step 3: (actor loss, mean log π, ∂loss/∂actor parameters) of mean(α log π − min Q)
    /// with noise `eps`; the critics are held constant.
    pub fn actor_step(&self, sac: &SacView, b: &Batch, eps: &[f32]) -> (f32, f32, Vec<f32>) {
        let n = b.len;
        let obs = self.states(&b.obs, n);
        let (act, log_prob) = self.sample(&self.actor, sac, obs.clone(), eps);
        let (q, _) = Self::min_q(&self.critic.valid(), obs, act);
        let lp_mean = values(log_prob.clone().mean())[0];
        let loss = (log_prob.mul_scalar(sac.alpha()) - q).mean();
        let grads = loss.backward();
        (values(loss)[0], lp_mean, self.actor.grads(&grads))
    }

    /// Mean log π(ã|s) of the batch states with noise `eps` (d3rlpy's temperature sample).
    pub fn mean_log_prob(&self, sac: &SacView, b: &Batch, eps: &[f32]) -> f32 {
        let (_, log_prob) = self.sample(&self.actor.valid(), sac, self.states(&b.obs, b.len), eps);
        values(log_prob.mean())[0]
    }

    /// Step 4: (α loss, ∂/∂log α) from a mean log π `lp`: −log α·(lp + H̄), or under
    /// [`TemperatureRule::FirstScaled`] (`first`) −α·(lp + H̄).
    pub fn temperature(&self, sac: &SacView, lp: f32, first: bool) -> (f32, f32) {
        debug_assert_eq!(first, sac.cfg.temperature == TemperatureRule::FirstScaled);
        let h = lp + sac.cfg.target_entropy;
        let la = self.log_alpha.val();
        let factor = if first { la.clone().exp() } else { la.clone() };
        let loss = factor.mul_scalar(-h);
        let grads = loss.backward();
        let g = la.grad(&grads).map(values).expect("log α is a parameter")[0];
        (values(loss)[0], g)
    }
}

/// burn's autodiff as the oracle of SAC's hand-written backward passes: same weights, batch
/// and noise on both backends, every loss and gradient compared; then whole runs of updates.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::backend::Backend;
    use crate::policy::sac::{Flavour, Sac, SacConfig, SacStats};
    use crate::rng::Rng;

    /// f32 tolerance of one value against the native one, as the ensemble's tests:
    /// |a − b| ≤ REL·(|b| + scale), `scale` the largest |b| of the tensor it belongs to.
    const REL: f64 = 1e-5;

    /// Worst |a − b| / (|b| + scale) of a tensor; asserts it is within `rel`.
    fn close(what: &str, got: &[f32], want: &[f32], rel: f64) -> f64 {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        let scale = want.iter().fold(0.0f64, |m, &w| m.max((w as f64).abs()));
        let mut worst = 0.0f64;
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let err = (g as f64 - w as f64).abs();
            let r = err / ((w as f64).abs() + scale).max(1e-30);
            worst = worst.max(r);
            assert!(
                r <= rel,
                "{what}[{i}]: burn {g} vs native {w} (scale {scale})"
            );
        }
        worst
    }

    /// Obs 5, act 3, two hidden layers; log α off its initial 0 so α ≠ 1 weighs the entropy
    /// terms. `clip` narrows log σ's range so that some entries are clipped (no gradient).
    fn sac(flavour: Flavour, clip: bool) -> Sac {
        let mut cfg = SacConfig::for_flavour(flavour);
        cfg.hidden = vec![24, 16];
        cfg.batch_size = 32;
        cfg.init_log_alpha = -0.7;
        cfg.target_entropy = -3.0;
        if clip {
            cfg.log_std_min = -0.15;
            cfg.log_std_max = 0.1;
        }
        Sac::new(cfg, 5, 3, &mut Rng::new(11))
    }

    fn batch(n: usize, seed: u64) -> Batch {
        let mut rng = Rng::new(seed);
        let mut v = |k: usize, s: f64| (0..k).map(|_| (s * rng.normal()) as f32).collect();
        let obs: Vec<f32> = v(n * 5, 1.0);
        let act = v(n * 3, 0.5).iter().map(|a: &f32| a.tanh()).collect();
        let rew = v(n, 1.0);
        let next_obs = v(n * 5, 1.0);
        Batch {
            len: n,
            obs,
            act,
            rew,
            next_obs,
            // Every fifth transition terminal: its bootstrap is masked.
            done: (0..n).map(|i| i % 5 == 0).collect(),
        }
    }

    #[test]
    fn weights_map_to_burn_and_back_exactly() {
        let mut s = sac(Flavour::Softlearning, false);
        s.log_alpha = -0.3;
        let burn = BurnSac::from_native(&s.view());
        let mut back = sac(Flavour::Softlearning, false);
        for p in [
            &mut back.actor.net.params,
            &mut back.critic.net.params,
            &mut back.target.params,
        ] {
            p.iter_mut().for_each(|x| *x = f32::NAN);
        }
        back.log_alpha = burn.write_native(&mut back.actor, &mut back.critic, &mut back.target);
        assert_eq!(back.actor, s.actor);
        assert_eq!(back.critic, s.critic);
        assert_eq!(back.target, s.target);
        assert_eq!(back.log_alpha, s.log_alpha);
    }

    #[test]
    fn every_loss_and_gradient_agrees() {
        let mut worst = [0.0f64; 2];
        for flavour in [Flavour::Softlearning, Flavour::Delayed, Flavour::D3rlpy] {
            for clip in [false, true] {
                let what = format!("{} clip {clip}", flavour.name());
                let mut s = sac(flavour, clip);
                // Targets apart from the critics, as after some updates.
                let mut rng = Rng::new(12);
                s.target
                    .params
                    .iter_mut()
                    .for_each(|p| *p += 0.05 * rng.normal() as f32);
                let b = batch(32, 13);
                let noise: Vec<Vec<f32>> = (0..3).map(|_| s.actor.noise(b.len, &mut rng)).collect();
                let n = s.gradients(Backend::Native, &b, &noise[0], &noise[1], &noise[2]);
                let g = s.gradients(Backend::Burn, &b, &noise[0], &noise[1], &noise[2]);
                let scalars = |u: &UpdateGrads| {
                    [
                        u.critic_loss,
                        u.q_mean,
                        u.actor_loss,
                        u.log_prob_mean,
                        u.alpha_loss,
                        u.log_alpha,
                    ]
                };
                for (k, (x, y)) in scalars(&g).iter().zip(scalars(&n)).enumerate() {
                    let r = close(&format!("{what}: scalar {k}"), &[*x], &[y], REL);
                    worst[0] = worst[0].max(r);
                }
                for (name, x, y) in [
                    ("critic", &g.critic, &n.critic),
                    ("actor", &g.actor, &n.actor),
                ] {
                    // Layer by layer, weights and biases apart (each its own scale).
                    let net = if name == "critic" {
                        &s.critic.net
                    } else {
                        &s.actor.net
                    };
                    for l in 0..net.n_layers() {
                        for r in [net.weight_range(l), net.bias_range(l)] {
                            let w = close(
                                &format!("{what}: ∂{name}/∂params[{r:?}]"),
                                &x[r.clone()],
                                &y[r],
                                REL,
                            );
                            worst[1] = worst[1].max(w);
                        }
                    }
                }
            }
        }
        eprintln!(
            "worst relative difference: losses {:.1e}, gradients {:.1e}",
            worst[0], worst[1]
        );
    }

    use super::super::sac::UpdateGrads;

    /// Largest |burn − native| over the parameters after `RUN_UPDATES` updates, relative to
    /// the largest |native| parameter of that network, and of each update's losses relative to
    /// |native| + 1e-3.
    const RUN_REL: f64 = 1e-4;
    const RUN_UPDATES: usize = 100;

    #[test]
    fn a_hundred_updates_agree() {
        for flavour in [Flavour::Softlearning, Flavour::Delayed, Flavour::D3rlpy] {
            let run = |backend| {
                let mut s = sac(flavour, false);
                s.cfg.backend = backend;
                let mut rng = Rng::new(21);
                let stats: Vec<SacStats> = (0..RUN_UPDATES)
                    .map(|i| s.update(&batch(32, 100 + (i % 10) as u64), &mut rng))
                    .collect();
                (s, stats)
            };
            let (n, sn) = run(Backend::Native);
            let (g, sg) = run(Backend::Burn);
            let mut worst_w = 0.0f64;
            for (name, x, y) in [
                ("actor", &g.actor.net.params, &n.actor.net.params),
                ("critic", &g.critic.net.params, &n.critic.net.params),
                ("target", &g.target.params, &n.target.params),
            ] {
                let scale = y.iter().fold(0.0f64, |m, &w| m.max((w as f64).abs()));
                let d = x
                    .iter()
                    .zip(y.iter())
                    .map(|(a, b)| (a - b).abs() as f64)
                    .fold(0.0, f64::max);
                assert!(
                    d <= RUN_REL * scale,
                    "{}: {name} max |Δ| {d} vs scale {scale}",
                    flavour.name()
                );
                worst_w = worst_w.max(d / scale);
            }
            let dla = (g.log_alpha - n.log_alpha).abs() as f64;
            assert!(
                dla <= RUN_REL * n.log_alpha.abs().max(1.0) as f64,
                "log α {} vs {}",
                g.log_alpha,
                n.log_alpha
            );
            let mut worst_l = 0.0f64;
            for (i, (a, b)) in sg.iter().zip(&sn).enumerate() {
                for (x, y) in [
                    (a.critic_loss, b.critic_loss),
                    (a.actor_loss, b.actor_loss),
                    (a.alpha_loss, b.alpha_loss),
                    (a.q_mean, b.q_mean),
                ] {
                    if y.is_nan() {
                        assert!(x.is_nan(), "update {i}: burn {x} where native skipped");
                        continue;
                    }
                    let r = (x - y).abs() as f64 / (y.abs() as f64 + 1e-3);
                    assert!(
                        r <= RUN_REL,
                        "{} update {i}: burn {x} vs native {y}",
                        flavour.name()
                    );
                    worst_l = worst_l.max(r);
                }
            }
            eprintln!(
                "{}: after {RUN_UPDATES} updates worst |Δparam|/scale {worst_w:.1e}, |Δlog α| {dla:.1e}, worst loss rel {worst_l:.1e}",
                flavour.name()
            );
        }
    }
}
