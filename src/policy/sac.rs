//! Soft Actor-Critic (Haarnoja et al. 2018, softlearning's defaults): tanh-Gaussian actor, twin
//! critics with Polyak-averaged targets, learned temperature.
//!
//! One update, on a minibatch (s, a, r, s', d):
//! 1. y = r·scale + γ(1 − d)(min_i Q̄_i(s', a') − α log π(a'|s')), a' ~ π(·|s')
//! 2. critics: q_loss_scale · Σ_i mean (Q_i(s, a) − y)²
//! 3. actor (every `policy_delay`-th update, `policy_delay` times, as CleanRL):
//!    mean(α log π(ã|s) − min_i Q_i(s, ã)), ã ~ π(·|s) reparameterised
//! 4. temperature: −mean(log α · (log π(ã|s) + target_entropy))
//! 5. targets: Q̄ ← τ Q + (1 − τ) Q̄
//!
//! softlearning (MOPO's `_do_training`) runs the training ops of 2–4 in one `session.run`, so
//! every loss comes from the parameters the update started with; the critics' and the actor's
//! gradient passes are then independent, and run on two threads when there are two. The other
//! flavours step the actor after the critics (`actor_after_critic`).
//!
//! The `d3rlpy` flavour follows the author's d3rlpy fork (`d3rlpy/algos/torch/sac_impl.py`, as
//! `dogo/sac_trainer/sac_trainer.py` ran it): the temperature first, on a fresh sample, with
//! loss −mean(α·(log π + target_entropy)); then the critics (with the new α, loss Σ_i MSE, no ½);
//! then the actor; then the targets — every part on every update.
use serde::Serialize;

use super::actor::{Actor, ActorConfig, ActorSample};
#[cfg(feature = "burn")]
use super::burn_sac::BurnSac;
use super::critic::TwinCritic;
use super::replay::Batch;
pub use super::sac_config::{Flavour, SacConfig, SacView, TemperatureRule};
use crate::io::store::{StoreError, StoreReader, StoreWriter};
use crate::nn::backend::Backend;
#[cfg(not(feature = "burn"))]
use crate::nn::backend::Unavailable;
use crate::nn::{Adam, Cache, EnsembleMlp, polyak};
use crate::rng::Rng;

/// What one update measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SacStats {
    pub critic_loss: f32,
    /// NaN on updates that did not update the actor.
    pub actor_loss: f32,
    pub alpha_loss: f32,
    pub alpha: f32,
    pub q_mean: f32,
    pub log_prob_mean: f32,
}

impl SacStats {
    pub fn is_finite(&self) -> bool {
        self.critic_loss.is_finite()
            && self.q_mean.is_finite()
            && self.alpha.is_finite()
            && (self.actor_loss.is_finite()
                || self.actor_loss.is_nan() && self.log_prob_mean.is_nan())
    }

    /// Why this update counts as divergence — non-finite, or |mean Q| above `max_abs_q` — or
    /// `None`.
    pub fn divergence(&self, max_abs_q: f32) -> Option<String> {
        if !self.is_finite() {
            Some(format!(
                "non-finite update: critic loss {}, actor loss {}, mean Q {}",
                self.critic_loss, self.actor_loss, self.q_mean
            ))
        } else if self.q_mean.abs() > max_abs_q {
            Some(format!(
                "|mean Q| = {:.3e} exceeds max_abs_q = {:.1e}",
                self.q_mean, max_abs_q
            ))
        } else {
            None
        }
    }
}

/// The buffers of the critics' gradient pass (steps 1–2).
#[derive(Default)]
struct CriticScratch {
    actor_cache: Cache,
    critic_cache: Cache,
    target_cache: Cache,
    sample: ActorSample,
    input: Vec<f32>,
    grads: Vec<f32>,
}

/// The buffers of the actor's gradient pass (step 3, and d3rlpy's first temperature sample):
/// apart from the critics', so that both passes can run at once.
#[derive(Default)]
struct ActorScratch {
    actor_cache: Cache,
    critic_cache: Cache,
    /// The critics' activations of the rows each one's backward takes.
    min_cache: Cache,
    sample: ActorSample,
    input: Vec<f32>,
    grads: Vec<f32>,
}

#[derive(Default)]
struct Scratch {
    critic: CriticScratch,
    actor: ActorScratch,
}

impl Scratch {
    /// Every pass of an update on `threads` workers: the twin critics and their targets split
    /// by member, the actor's forward by rows and its backward into weight and input units.
    fn use_threads(&mut self, threads: usize) {
        for c in [
            &mut self.critic.actor_cache,
            &mut self.critic.critic_cache,
            &mut self.critic.target_cache,
            &mut self.actor.actor_cache,
            &mut self.actor.critic_cache,
            &mut self.actor.min_cache,
        ] {
            c.threads = threads;
        }
    }
}

pub struct Sac {
    pub cfg: SacConfig,
    pub actor: Actor,
    pub critic: TwinCritic,
    pub target: EnsembleMlp,
    pub log_alpha: f32,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub alpha_opt: Adam,
    pub updates: u64,
    /// Worker threads of an update: the twin critics (and their targets) run concurrently and
    /// Adam splits its parameters; the results are the same for any count.
    pub threads: usize,
    scratch: Scratch,
}

/// Every loss of one update with its gradient in the native flat layout ([`Sac::gradients`]).
#[derive(Clone, Debug, Default)]
pub struct UpdateGrads {
    pub critic_loss: f32,
    pub q_mean: f32,
    /// ∂critic loss/∂critic parameters.
    pub critic: Vec<f32>,
    pub actor_loss: f32,
    pub log_prob_mean: f32,
    /// ∂actor loss/∂actor parameters.
    pub actor: Vec<f32>,
    pub alpha_loss: f32,
    /// ∂α loss/∂log α.
    pub log_alpha: f32,
}

impl Sac {
    pub fn new(cfg: SacConfig, obs_dim: usize, act_dim: usize, rng: &mut Rng) -> Sac {
        let acfg = ActorConfig {
            obs_dim,
            act_dim,
            hidden: cfg.hidden.clone(),
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
        };
        let actor = Actor::new(acfg, rng);
        let critic = TwinCritic::new(obs_dim, act_dim, &cfg.hidden, rng);
        let target = critic.net.clone();
        Sac {
            actor_opt: Adam::new(actor.net.params.len(), cfg.actor_lr),
            critic_opt: Adam::new(critic.net.params.len(), cfg.critic_lr),
            alpha_opt: Adam::new(1, cfg.alpha_lr),
            log_alpha: cfg.init_log_alpha,
            actor,
            critic,
            target,
            cfg,
            updates: 0,
            threads: 1,
            scratch: Scratch::default(),
        }
    }

    pub fn alpha(&self) -> f32 {
        self.log_alpha.exp()
    }

    /// The networks and temperature a gradient pass reads.
    pub fn view(&self) -> SacView<'_> {
        SacView {
            cfg: &self.cfg,
            actor: &self.actor,
            critic: &self.critic,
            target: &self.target,
            log_alpha: self.log_alpha,
        }
    }

    /// FLOPs of the matrix products of one update on `batch` rows, averaged over
    /// `policy_delay` updates (forward and backward; see [`crate::nn::gemm::mlp_flops`]).
    pub fn update_flops(&self, batch: usize) -> f64 {
        let on = |rows: usize, n: &EnsembleMlp, fw: bool, bw: Option<(bool, bool)>| {
            crate::nn::gemm::mlp_flops(&n.sizes, n.members, rows, fw, bw)
        };
        let f = |n: &EnsembleMlp, fw: bool, bw: Option<(bool, bool)>| on(batch, n, fw, bw);
        let (a, c) = (&self.actor.net, &self.critic.net);
        // 1–2: a' ~ π(s'), target critics, critics forward + weight gradients.
        let critics = f(a, true, None) + f(c, true, None) + f(c, true, Some((true, false)));
        // 3: ã ~ π(s), critics forward, ∂/∂a through each row's smaller Q (half the rows per
        // critic, as the batch's rows divide evenly on average), actor weight gradients.
        let actor = f(a, true, None)
            + f(c, true, None)
            + on(batch.div_ceil(2), c, false, Some((false, true)))
            + f(a, false, Some((true, false)));
        let first = if self.cfg.temperature == TemperatureRule::FirstScaled {
            f(a, true, None)
        } else {
            0.0
        };
        critics + actor + first
    }

    /// Samples stochastic actions for a batch of observations (rollouts, exploration), on
    /// `self.threads` threads; the same actions for any count.
    pub fn sample_actions(&self, obs: &[f32], batch: usize, rng: &mut Rng) -> Vec<f32> {
        let eps = self.actor.noise(batch, rng);
        self.actor.sample_actions(obs, batch, &eps, self.threads)
    }

    /// One SAC update on `b`; returns what it measured. Non-finite values are reported, not
    /// hidden: the caller decides to stop. The noise comes from `rng` and the optimisers and
    /// targets are native whatever backend (`cfg.backend`) computes the gradients.
    pub fn update(&mut self, b: &Batch, rng: &mut Rng) -> SacStats {
        let n = b.len;
        let backend = self.cfg.backend;
        self.scratch.use_threads(self.threads);
        let first_alpha_loss = if self.cfg.temperature == TemperatureRule::FirstScaled {
            let eps = self.actor.noise(n, rng);
            let (loss, g) = self.first_temperature_grad(backend, b, &eps);
            self.step_temperature(g);
            Some(loss)
        } else {
            None
        };
        let alpha = self.alpha();
        let threads = self.threads;

        let mut stats = SacStats {
            critic_loss: f32::NAN,
            actor_loss: f32::NAN,
            alpha_loss: first_alpha_loss.unwrap_or(f32::NAN),
            alpha,
            q_mean: f32::NAN,
            log_prob_mean: f32::NAN,
        };
        let delay = self.cfg.policy_delay.max(1) as u64;
        let actor_turn = self.updates.is_multiple_of(delay);
        // 1–2. Targets and critics; under softlearning's order the first actor step's
        // gradient comes from the same parameters, computed beside them.
        let eps_next = self.actor.noise(n, rng);
        let mut pending_actor = None;
        if actor_turn && !self.cfg.actor_after_critic {
            let eps = self.actor.noise(n, rng);
            let ((cl, qm), (al, lp)) = self.both_grads(backend, b, &eps_next, &eps);
            (stats.critic_loss, stats.q_mean) = (cl, qm);
            pending_actor = Some((al, lp));
        } else {
            (stats.critic_loss, stats.q_mean) = self.critic_grads(backend, b, &eps_next);
        }
        self.critic_opt.update_threads(
            &mut self.critic.net.params,
            &self.scratch.critic.grads,
            threads,
        );

        // 3–4. Actor and temperature.
        if actor_turn {
            self.actor_steps(b, rng, pending_actor, &mut stats);
        }

        // 5. Targets.
        polyak(
            &mut self.target.params,
            &self.critic.net.params,
            self.cfg.tau,
        );
        self.updates += 1;
        stats
    }

    /// The policy delay's actor steps on `b` (the first from `pending`, where the critics' pass
    /// computed it), each followed by a temperature step unless the temperature stepped first.
    fn actor_steps(
        &mut self,
        b: &Batch,
        rng: &mut Rng,
        mut pending: Option<(f32, f32)>,
        stats: &mut SacStats,
    ) {
        let backend = self.cfg.backend;
        let after = self.cfg.temperature != TemperatureRule::FirstScaled;
        for _ in 0..self.cfg.policy_delay.max(1) as u64 {
            let (al, lp) = match pending.take() {
                Some(done) => done,
                None => {
                    let eps = self.actor.noise(b.len, rng);
                    self.actor_grads(backend, b, &eps)
                }
            };
            self.actor_opt.update_threads(
                &mut self.actor.net.params,
                &self.scratch.actor.grads,
                self.threads,
            );
            stats.actor_loss = al;
            stats.log_prob_mean = lp;
            if !after {
                continue;
            }
            let (loss, g) = self.temperature_grad(backend, lp);
            stats.alpha_loss = loss;
            self.step_temperature(g);
        }
    }

    /// One Adam step of log α along `g`.
    fn step_temperature(&mut self, g: f32) {
        let mut la = [self.log_alpha];
        self.alpha_opt.update(&mut la, &[g]);
        self.log_alpha = la[0];
    }

    /// Every loss of one update and its gradient from the current state, none applied: the
    /// critics' with next-state noise `eps_next`, the actor's with `eps`, the temperature's
    /// after-actor loss on the actor's log π — or, under [`TemperatureRule::FirstScaled`], on a
    /// sample with `eps_first`. What the backends' equivalence tests compare.
    pub fn gradients(
        &mut self,
        backend: Backend,
        b: &Batch,
        eps_first: &[f32],
        eps_next: &[f32],
        eps: &[f32],
    ) -> UpdateGrads {
        self.scratch.use_threads(self.threads);
        let ((critic_loss, q_mean), (actor_loss, log_prob_mean)) =
            self.both_grads(backend, b, eps_next, eps);
        let (alpha_loss, log_alpha) = match self.cfg.temperature {
            TemperatureRule::FirstScaled => self.first_temperature_grad(backend, b, eps_first),
            TemperatureRule::AfterActor => self.temperature_grad(backend, log_prob_mean),
        };
        UpdateGrads {
            critic_loss,
            q_mean,
            critic: self.scratch.critic.grads.clone(),
            actor_loss,
            log_prob_mean,
            actor: self.scratch.actor.grads.clone(),
            alpha_loss,
            log_alpha,
        }
    }

    /// Steps 1–2 on `b` with a' = tanh(m + σ·`eps`) at s': critic loss and mean Q; the critics'
    /// gradient goes to `scratch.critic.grads`.
    fn critic_grads(&mut self, backend: Backend, b: &Batch, eps: &[f32]) -> (f32, f32) {
        let alpha = self.alpha();
        match backend {
            Backend::Native => critic_grads_native(
                &self.actor,
                &self.critic,
                &self.target,
                &self.cfg,
                alpha,
                b,
                eps,
                &mut self.scratch.critic,
            ),
            #[cfg(feature = "burn")]
            Backend::Burn => {
                let (loss, q_mean, g) = {
                    let v = self.view();
                    BurnSac::from_native(&v).critic_step(&v, b, eps)
                };
                self.scratch.critic.grads = g;
                (loss, q_mean)
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => unreachable!("{}", Unavailable(Backend::Burn)),
        }
    }

    /// Step 3 with ã = tanh(m + σ·`eps`) at s: actor loss and mean log π; the actor's
    /// gradient goes to `scratch.actor.grads`.
    fn actor_grads(&mut self, backend: Backend, b: &Batch, eps: &[f32]) -> (f32, f32) {
        match backend {
            Backend::Native => actor_grads_native(
                &self.actor,
                &self.critic,
                self.alpha(),
                b,
                eps,
                &mut self.scratch.actor,
            ),
            #[cfg(feature = "burn")]
            Backend::Burn => {
                let (loss, lp, g) = {
                    let v = self.view();
                    BurnSac::from_native(&v).actor_step(&v, b, eps)
                };
                self.scratch.actor.grads = g;
                (loss, lp)
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => unreachable!("{}", Unavailable(Backend::Burn)),
        }
    }

    /// Step 4 (softlearning) from the actor step's mean log π: (loss, ∂/∂log α) of
    /// −log α·(log π + H̄).
    fn temperature_grad(&self, backend: Backend, lp: f32) -> (f32, f32) {
        match backend {
            // ∂/∂log α of −log α (log π + H̄) is −(log π + H̄).
            Backend::Native => (
                -self.log_alpha * (lp + self.cfg.target_entropy),
                -(lp + self.cfg.target_entropy),
            ),
            #[cfg(feature = "burn")]
            Backend::Burn => {
                let v = self.view();
                BurnSac::from_native(&v).temperature(&v, lp, false)
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => unreachable!("{}", Unavailable(Backend::Burn)),
        }
    }

    /// d3rlpy's temperature step, before the critics: (loss, ∂/∂log α) of
    /// −mean(α·(log π(ã|s) + H̄)) on a fresh sample ã = tanh(m + σ·`eps`) of the batch states.
    fn first_temperature_grad(&mut self, backend: Backend, b: &Batch, eps: &[f32]) -> (f32, f32) {
        match backend {
            Backend::Native => {
                let n = b.len;
                let s = &mut self.scratch.actor;
                self.actor
                    .sample_with(&b.obs, n, eps, &mut s.actor_cache, &mut s.sample);
                let lp =
                    (s.sample.log_probs.iter().map(|&x| x as f64).sum::<f64>() / n as f64) as f32;
                let h = lp + self.cfg.target_entropy;
                // ∂/∂log α of −α·h is −α·h.
                (-self.alpha() * h, -self.alpha() * h)
            }
            #[cfg(feature = "burn")]
            Backend::Burn => {
                let v = self.view();
                let burn = BurnSac::from_native(&v);
                let lp = burn.mean_log_prob(&v, b, eps);
                burn.temperature(&v, lp, true)
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => unreachable!("{}", Unavailable(Backend::Burn)),
        }
    }

    /// The critics' gradient (steps 1–2, noise `eps_next`) and the actor's (step 3, noise
    /// `eps`), both from the current parameters. Natively the two passes are independent jobs,
    /// on two threads when there are two (each pass then on one): the same bits either way.
    fn both_grads(
        &mut self,
        backend: Backend,
        b: &Batch,
        eps_next: &[f32],
        eps: &[f32],
    ) -> ((f32, f32), (f32, f32)) {
        if backend != Backend::Native || self.threads < 2 {
            let critic = self.critic_grads(backend, b, eps_next);
            return (critic, self.actor_grads(backend, b, eps));
        }
        let alpha = self.alpha();
        let Sac {
            actor,
            critic,
            target,
            cfg,
            scratch,
            ..
        } = self;
        scratch.use_threads(1);
        let (mut c_out, mut a_out) = ((f32::NAN, f32::NAN), (f32::NAN, f32::NAN));
        enum Job<'a> {
            Critic(&'a mut CriticScratch, &'a mut (f32, f32)),
            Actor(&'a mut ActorScratch, &'a mut (f32, f32)),
        }
        let jobs = vec![
            Job::Critic(&mut scratch.critic, &mut c_out),
            Job::Actor(&mut scratch.actor, &mut a_out),
        ];
        let (actor, critic, target, cfg) = (&*actor, &*critic, &*target, &*cfg);
        // The two sides take about the same time at the default sizes, so neither waits long.
        crate::nn::par::run(jobs, |job| match job {
            Job::Critic(s, out) => {
                *out = critic_grads_native(actor, critic, target, cfg, alpha, b, eps_next, s)
            }
            Job::Actor(s, out) => *out = actor_grads_native(actor, critic, alpha, b, eps, s),
        });
        scratch.use_threads(self.threads);
        (c_out, a_out)
    }

    pub fn params_finite(&self) -> bool {
        self.actor
            .net
            .params
            .iter()
            .chain(&self.critic.net.params)
            .chain(&self.target.params)
            .all(|x| x.is_finite())
            && self.log_alpha.is_finite()
    }

    /// Everything an exact resume needs, under `prefix/`.
    pub fn save_into(&self, w: &mut StoreWriter, prefix: &str) {
        w.f32(&format!("{prefix}/actor"), &self.actor.net.params)
            .f32(&format!("{prefix}/critic"), &self.critic.net.params)
            .f32(&format!("{prefix}/target"), &self.target.params)
            .json(&format!("{prefix}/log_alpha"), &self.log_alpha)
            .json(&format!("{prefix}/updates"), &self.updates)
            .json(&format!("{prefix}/config"), &self.cfg);
        // The networks again by name and shape, for outside readers (h5py); not read back.
        let mut t = crate::io::tensors::NamedTensors::new();
        self.actor.named_tensors(&mut t);
        TwinCritic::named_tensors(&self.critic.net, "critic", &mut t);
        TwinCritic::named_tensors(&self.target, "target", &mut t);
        t.add_to_store(w, &format!("{prefix}/tensors"));
        // Adam's moments as arrays and its step as a scalar; lr and β come from the config.
        for (name, opt) in self.optimisers() {
            w.f32(&format!("{prefix}/optim/{name}/m"), &opt.m)
                .f32(&format!("{prefix}/optim/{name}/v"), &opt.v)
                .u64(&format!("{prefix}/optim/{name}/step"), opt.step);
        }
    }

    fn optimisers(&self) -> [(&'static str, &Adam); 3] {
        [
            ("actor", &self.actor_opt),
            ("critic", &self.critic_opt),
            ("alpha", &self.alpha_opt),
        ]
    }

    pub fn load_from(
        r: &StoreReader,
        prefix: &str,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Sac, StoreError> {
        let cfg: SacConfig = r.json(&format!("{prefix}/config"))?;
        // The networks' sizes come from the file: checked before they are built.
        let count = |members: usize, input: Option<usize>, out: Option<usize>| {
            let (i, o) = (input?, out?);
            crate::nn::mlp::param_count(members, &[&[i][..], &cfg.hidden, &[o]].concat())
        };
        let actor_len = count(1, Some(obs_dim), act_dim.checked_mul(2));
        let critic_len = count(2, obs_dim.checked_add(act_dim), Some(1));
        r.expect_len(&format!("{prefix}/actor"), actor_len)?;
        r.expect_len(&format!("{prefix}/critic"), critic_len)?;
        r.expect_len(&format!("{prefix}/target"), critic_len)?;
        let mut sac = Sac::new(cfg, obs_dim, act_dim, &mut Rng::new(0));
        sac.actor.net.params =
            r.f32(&format!("{prefix}/actor"), Some(sac.actor.net.params.len()))?;
        sac.critic.net.params = r.f32(
            &format!("{prefix}/critic"),
            Some(sac.critic.net.params.len()),
        )?;
        sac.target.params = r.f32(&format!("{prefix}/target"), Some(sac.target.params.len()))?;
        if r.has(&format!("{prefix}/optim")) {
            for (name, opt) in [
                ("actor", &mut sac.actor_opt),
                ("critic", &mut sac.critic_opt),
                ("alpha", &mut sac.alpha_opt),
            ] {
                let key = format!("{prefix}/optim/{name}");
                // Lengths are checked below, as are the JSON-text format's.
                opt.m = r.f32(&format!("{key}/m"), None)?;
                opt.v = r.f32(&format!("{key}/v"), None)?;
                opt.step = r.u64(&format!("{key}/step"))?;
            }
        } else {
            // A checkpoint of an older version, without the arrays, holds each Adam as JSON
            // text.
            sac.actor_opt = r.json(&format!("{prefix}/actor_opt"))?;
            sac.critic_opt = r.json(&format!("{prefix}/critic_opt"))?;
            sac.alpha_opt = r.json(&format!("{prefix}/alpha_opt"))?;
        }
        sac.log_alpha = r.json(&format!("{prefix}/log_alpha"))?;
        sac.updates = r.json(&format!("{prefix}/updates"))?;
        for (key, opt, n) in [
            ("actor_opt", &sac.actor_opt, sac.actor.net.params.len()),
            ("critic_opt", &sac.critic_opt, sac.critic.net.params.len()),
            ("alpha_opt", &sac.alpha_opt, 1),
        ] {
            if opt.m.len() != n || opt.v.len() != n {
                return Err(r.invalid(
                    &format!("{prefix}/{key}"),
                    format!(
                        "moments of {} and {} values, the parameters have {n}",
                        opt.m.len(),
                        opt.v.len()
                    ),
                ));
            }
        }
        Ok(sac)
    }
}

/// Steps 1–2 natively: critic loss and mean Q, the critics' gradient into `s.grads`.
#[allow(clippy::too_many_arguments)] // the nets are borrowed apart from the scratch they write
fn critic_grads_native(
    actor: &Actor,
    critic: &TwinCritic,
    target: &EnsembleMlp,
    cfg: &SacConfig,
    alpha: f32,
    b: &Batch,
    eps: &[f32],
    s: &mut CriticScratch,
) -> (f32, f32) {
    let n = b.len;

    // 1. Targets from the target critics at (s', a' ~ π).
    actor.sample_with(&b.next_obs, n, eps, &mut s.actor_cache, &mut s.sample);
    critic.input(&b.next_obs, &s.sample.actions, n, &mut s.input);
    target.infer(&s.input, true, n, &mut s.target_cache);
    let tq = s.target_cache.output();
    let y: Vec<f32> = (0..n)
        .map(|i| {
            let min_q = tq[i].min(tq[n + i]);
            let not_done = if b.done[i] { 0.0 } else { 1.0 };
            cfg.reward_scale * b.rew[i]
                + cfg.gamma * not_done * (min_q - alpha * s.sample.log_probs[i])
        })
        .collect();

    // 2. Critics.
    critic.input(&b.obs, &b.act, n, &mut s.input);
    critic.forward(&s.input, n, &mut s.critic_cache);
    let q = s.critic_cache.output();
    let mut d_q = vec![0.0f32; 2 * n];
    let mut critic_loss = 0.0f64;
    let mut q_sum = 0.0f64;
    for e in 0..2 {
        for i in 0..n {
            let diff = q[e * n + i] - y[i];
            critic_loss += (cfg.q_loss_scale * diff * diff) as f64 / n as f64;
            d_q[e * n + i] = 2.0 * cfg.q_loss_scale * diff / n as f32;
            q_sum += q[e * n + i] as f64;
        }
    }
    // Overwritten by the backward pass: no zeroing, and the products do not read it.
    s.grads.resize(critic.net.params.len(), 0.0);
    critic
        .net
        .backward_set(&mut s.critic_cache, &d_q, &mut s.grads, None);
    (critic_loss as f32, (q_sum / (2 * n) as f64) as f32)
}

/// Step 3 natively: the actor step's loss and mean log π, its gradient into `s.grads`.
fn actor_grads_native(
    actor: &Actor,
    critic: &TwinCritic,
    alpha: f32,
    b: &Batch,
    eps: &[f32],
    s: &mut ActorScratch,
) -> (f32, f32) {
    let n = b.len;
    let (od, ad) = (critic.obs_dim, critic.act_dim);
    actor.sample_with(&b.obs, n, eps, &mut s.actor_cache, &mut s.sample);
    critic.input(&b.obs, &s.sample.actions, n, &mut s.input);
    critic.forward(&s.input, n, &mut s.critic_cache);
    let q = s.critic_cache.output();
    // ∂L/∂a flows through a row's smaller Q only: mine[e] are the rows where critic e's is.
    let mut mine: [Vec<usize>; 2] = [Vec::with_capacity(n), Vec::with_capacity(n)];
    let mut loss = 0.0f64;
    let mut lp_sum = 0.0f64;
    for i in 0..n {
        let (q1, q2) = (q[i], q[n + i]);
        let lp = s.sample.log_probs[i];
        loss += (alpha * lp - q1.min(q2)) as f64 / n as f64;
        lp_sum += lp as f64;
        // Ties go to the first critic, a pair with a NaN to the second.
        mine[if q1 <= q2 { 0 } else { 1 }].push(i);
    }
    // Through the critics (their weights are not updated here), each critic's backward on
    // just its rows: half the work, and the same values (the other critic's part of a row is
    // exact zeros).
    let m = critic
        .net
        .gather_rows(&s.critic_cache, &[&mine[0], &mine[1]], &mut s.min_cache);
    let mut d_min = vec![0.0f32; 2 * m];
    for (e, r) in mine.iter().enumerate() {
        d_min[e * m..e * m + r.len()].fill(-1.0 / n as f32);
    }
    let mut d_in = vec![0.0f32; 2 * m * (od + ad)];
    critic
        .net
        .backward(&mut s.min_cache, &d_min, None, Some(&mut d_in));
    let mut d_act = vec![0.0f32; n * ad];
    for (e, r) in mine.iter().enumerate() {
        for (j, &i) in r.iter().enumerate() {
            let at = (e * m + j) * (od + ad) + od;
            d_act[i * ad..(i + 1) * ad].copy_from_slice(&d_in[at..at + ad]);
        }
    }
    let d_logp = vec![alpha / n as f32; n];
    s.grads.resize(actor.net.params.len(), 0.0);
    actor.backward(&mut s.actor_cache, &s.sample, &d_act, &d_logp, &mut s.grads);
    (loss as f32, (lp_sum / n as f64) as f32)
}

#[cfg(test)]
mod tests;
