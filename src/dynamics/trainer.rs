//! Training the ensemble (MOPO's recipe, docs/METHOD.md §3) and, after it, the REx phase (§4),
//! as the thesis's code (`thatscotdatasci/mopo`, `bnn.py`) does.
//!
//! Holdout = min(20 %, 1000) rows; inputs standardised on the training split; each member
//! trains on its own bootstrap resample; one Adam. Every minibatch, member m's risks R_e^m are
//! the mean NLL of domain e's rows in m's batch, and m's loss applies the objective to its own
//! risks (V-REx: Σ_e R_e^m + β·Var_e R_e^m). After every epoch each member's holdout metric is
//! Σ_e MSE_e (phase 1) or Σ_e MSE_e + β·Var_e MSE_e (phase 2 of V-REx); a member is snapshotted
//! when that improves by more than 1 % on its best; phase 1 stops once no member has improved
//! for more than `patience` epochs; phase 2 runs k × the phase-1 epoch count with no early stop.
//! Each member ends on its best snapshot, and the elites are the members with the lowest final
//! metric. [`Selection::Last`] instead keeps phase 1's best weights, then phase 2's last.
//!
//! One epoch is a handful of named steps: [`Trainer::plan`], [`Trainer::train_epoch`],
//! [`Trainer::evaluate`], [`Trainer::keep_best`] / the phase switch, and [`Trainer::finish`].
use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::ensemble::{EnsembleConfig, EnsembleGrads, GaussianEnsemble, RowCache, select_elites};
use super::normalizer::Normalizer;
use super::objective::{
    EpochPlan, Objective, RexConfig, Selection, mean_var, member_rows_objective,
};
use crate::config::{ConfigError, Validate, at_least, check, non_negative, positive};
use crate::data::Dataset;
use crate::io::store::{StoreError, StoreReader, StoreWriter};
use crate::nn::backend::Backend;
use crate::nn::{Adam, Cache};
use crate::rng::Rng;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynTrainConfig {
    pub batch_size: usize,
    pub lr: f32,
    pub holdout_ratio: f64,
    pub max_holdout: usize,
    /// Relative holdout-metric improvement that counts (MOPO: 1 %).
    pub improvement: f64,
    /// Phase 1 stops once no member has improved for more than this many epochs (MOPO's
    /// `max_epochs_since_update`; with `rex.selection = "last"`, after this many).
    pub patience: usize,
    /// Cap on phase-1 epochs (0 = none, as MOPO).
    pub max_epochs: usize,
    pub seed: u64,
    /// Write the full training state to checkpoint.h5 every this many epochs (and at the
    /// phase switch); 0 = never.
    pub checkpoint_every: usize,
    /// Who computes the gradients (`--backend`); the optimiser and everything else is shared.
    pub backend: Backend,
}

impl Default for DynTrainConfig {
    fn default() -> DynTrainConfig {
        DynTrainConfig {
            batch_size: 256,
            lr: 1e-3,
            holdout_ratio: 0.2,
            max_holdout: 1000,
            improvement: 0.01,
            patience: 5,
            max_epochs: 0,
            seed: 0,
            checkpoint_every: 10,
            backend: Backend::Native,
        }
    }
}

/// The resolved config of a `train-model` run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    #[serde(default)]
    pub ensemble: EnsembleConfig,
    #[serde(default)]
    pub train: DynTrainConfig,
    #[serde(default)]
    pub rex: RexConfig,
}

impl Validate for DynTrainConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        at_least("train.batch_size", self.batch_size, 1)?;
        positive("train.lr", self.lr)?;
        // An empty holdout scores every member 0.0, so elites and early stopping would be
        // arbitrary; an all-holdout split leaves nothing to train on.
        check(
            self.holdout_ratio > 0.0 && self.holdout_ratio < 1.0,
            "train.holdout_ratio",
            self.holdout_ratio,
            "in (0, 1)",
        )?;
        at_least("train.max_holdout", self.max_holdout, 1)?;
        check(
            self.backend.available(),
            "train.backend",
            self.backend,
            Backend::MISSING_BURN,
        )?;
        non_negative("train.improvement", self.improvement)
    }
}

impl Validate for ModelConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        self.ensemble.validate()?;
        self.train.validate()?;
        self.rex.validate()
    }
}

/// Rows for model learning: inputs (obs ++ act), targets (Δobs ++ reward), domain ids.
#[derive(Clone, Debug, Default)]
pub struct TrainData {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub inputs: Vec<f32>,
    pub targets: Vec<f32>,
    pub domains: Vec<i32>,
}

impl TrainData {
    pub fn from_datasets(sets: &[&Dataset]) -> TrainData {
        let (o, a) = (crate::env::OBS_DIM, crate::env::ACT_DIM);
        let mut d = TrainData {
            obs_dim: o,
            act_dim: a,
            ..Default::default()
        };
        for ds in sets {
            for i in 0..ds.len() {
                d.inputs.extend_from_slice(ds.obs(i));
                d.inputs.extend_from_slice(ds.action(i));
                ds.push_model_target(i, &mut d.targets);
                d.domains.push(ds.domains[i]);
            }
        }
        d
    }

    pub fn len(&self) -> usize {
        self.domains.len()
    }
    pub fn is_empty(&self) -> bool {
        self.domains.is_empty()
    }
    pub fn in_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }
    pub fn out_dim(&self) -> usize {
        self.obs_dim + 1
    }
}

/// One row of `metrics.csv`. Risks are per member; the columns hold their mean over members
/// and over the epoch's minibatches.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EpochMetrics {
    pub phase: u8,
    pub epoch: usize,
    /// Penalty strength in force (β, or the MM-REx/Group-DRO ramp factor).
    pub strength: f64,
    /// The loss minimised: τ·(Σ_m L_m + decay + bound).
    pub loss: f64,
    /// Σ_e R_e^m, mean over members.
    pub sum_risks: f64,
    /// Var_e R_e^m (population variance over the domains in m's minibatch), mean over members.
    pub var_risks: f64,
    /// R_e^m per domain e, mean over members.
    pub risks: BTreeMap<i32, f64>,
    pub decay: f64,
    pub bound: f64,
    /// Pooled holdout MSE of every member (mean over rows and outputs).
    pub holdout_mse: Vec<f64>,
    /// Every member's selection metric on the holdout (Σ_e MSE_e, + β·Var_e MSE_e in phase 2).
    pub holdout_metric: Vec<f64>,
    pub epoch_s: f64,
}

pub use crate::run::{TrainSummary, WeightSource};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("dynamics training diverged in phase {phase}, epoch {epoch}: {reason}")]
    Diverged {
        phase: u8,
        epoch: usize,
        reason: String,
    },
    #[error("{0}")]
    Invalid(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A signal asked the run to stop; the checkpoint after `epoch` epochs is written.
    #[error("interrupted by signal {signal} after {epoch} epochs")]
    Interrupted { epoch: usize, signal: i32 },
}

fn gather(src: &[f32], dim: usize, rows: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows.len() * dim);
    for &r in rows {
        out.extend_from_slice(&src[r * dim..(r + 1) * dim]);
    }
    out
}

/// Per member and domain, the holdout MSE (mean over the domain's rows and the outputs), and
/// per member the pooled MSE over all rows.
pub fn holdout_errors(
    model: &GaussianEnsemble,
    x_norm: &[f32],
    t: &[f32],
    domains: &[i32],
) -> (Vec<BTreeMap<i32, f64>>, Vec<f64>) {
    let rows = domains.len();
    let d = model.out_dim();
    let y = model
        .net
        .predict_par(x_norm, true, rows, 4096, model.threads);
    let mut per = Vec::with_capacity(model.cfg.members);
    let mut pooled = Vec::with_capacity(model.cfg.members);
    for e in 0..model.cfg.members {
        let mut sums: BTreeMap<i32, (f64, usize)> = BTreeMap::new();
        let mut all = 0.0f64;
        for r in 0..rows {
            let yr = &y[(e * rows + r) * 2 * d..(e * rows + r) * 2 * d + d];
            let mut se = 0.0f64;
            for j in 0..d {
                se += ((yr[j] - t[r * d + j]) as f64).powi(2);
            }
            all += se;
            let s = sums.entry(domains[r]).or_insert((0.0, 0));
            s.0 += se / d as f64;
            s.1 += 1;
        }
        per.push(
            sums.into_iter()
                .map(|(k, (v, c))| (k, v / c as f64))
                .collect(),
        );
        pooled.push(all / (rows * d).max(1) as f64);
    }
    (per, pooled)
}

/// Holdout MSE of every member (mean over rows and outputs of (μ − t)²).
pub fn holdout_mse(model: &GaussianEnsemble, x_norm: &[f32], t: &[f32], rows: usize) -> Vec<f64> {
    holdout_errors(model, x_norm, t, &vec![0; rows]).1
}

/// The selection metric of one member from its per-domain holdout MSEs: Σ_e MSE_e, plus
/// β·Var_e(MSE_e) when `beta` > 0 (phase 2 of V-REx).
pub fn selection_metric(per_domain: &BTreeMap<i32, f64>, beta: f64) -> f64 {
    let sum: f64 = per_domain.values().sum();
    if beta > 0.0 {
        sum + beta * mean_var(per_domain).1
    } else {
        sum
    }
}

/// The loss terms of one minibatch (before τ), either backend.
#[derive(Clone, Debug, Default)]
pub struct MinibatchTerms {
    /// Σ_m L_m.
    pub objective: f64,
    /// The weight-decay term of the weights before the step.
    pub decay: f64,
    pub bound: f64,
    /// Each member's risks R_e^m.
    pub risks: Vec<BTreeMap<i32, f64>>,
}

/// Activations the native backward pass keeps, reused across minibatches.
#[derive(Default)]
pub struct NativeScratch {
    cache: Cache,
    keep: RowCache,
}

/// One minibatch on the native backend: ∂(τ·loss)/∂parameters into `grads` (overwritten),
/// and the loss terms. `x` is `[E, B, in]`
/// standardised, `t` `[E, B, d]`, `row_domains` `[E][B]`.
#[allow(clippy::too_many_arguments)]
pub fn native_minibatch(
    model: &GaussianEnsemble,
    x: &[f32],
    t: &[f32],
    b: usize,
    row_domains: &[Vec<i32>],
    plan: EpochPlan,
    rex: &RexConfig,
    q_dro: &mut [BTreeMap<i32, f64>],
    scratch: &mut NativeScratch,
    grads: &mut EnsembleGrads,
) -> MinibatchTerms {
    let (x, t) = (
        Batch {
            x,
            t,
            b,
            row_domains,
        },
        (rex, q_dro, scratch, grads),
    );
    native_minibatch_with(Model::Read(model), x, plan, t)
}

/// One minibatch's inputs: `x` `[E, B, in]`, `t` `[E, B, d]`, `row_domains` `[E][B]`.
struct Batch<'a> {
    x: &'a [f32],
    t: &'a [f32],
    b: usize,
    row_domains: &'a [Vec<i32>],
}

/// The model of a native minibatch: read only, or with the network's Adam step taken in the
/// same pass (each member whose loss is finite; see [`GaussianEnsemble::train_rows_step`]).
enum Model<'m> {
    Read(&'m GaussianEnsemble),
    Step(&'m mut GaussianEnsemble, &'m mut Adam),
}

/// [`native_minibatch`], the decay's gradient added into `grads`; with [`Model::Step`] the
/// network is stepped here instead, the decay's gradient added in the step.
fn native_minibatch_with(
    model: Model,
    batch: Batch,
    plan: EpochPlan,
    (rex, q_dro, scratch, grads): (
        &RexConfig,
        &mut [BTreeMap<i32, f64>],
        &mut NativeScratch,
        &mut EnsembleGrads,
    ),
) -> MinibatchTerms {
    let Batch {
        x,
        t,
        b,
        row_domains,
    } = batch;
    let tau = plan.tau;
    // Each member's DRO weights, then its loss and risks, summed in member order afterwards.
    let mut members: Vec<_> = q_dro
        .iter_mut()
        .map(|q| (q, 0.0f64, BTreeMap::new()))
        .collect();
    let weights = |e: usize, ell: &[f32], (q, l, r): &mut (&mut BTreeMap<i32, f64>, f64, _)| {
        let (loss, w, risks) = member_rows_objective(ell, &row_domains[e], plan, rex, q);
        (*l, *r) = (loss, risks);
        w
    };
    let (cache, keep) = (&mut scratch.cache, &mut scratch.keep);
    let (model, decay) = match model {
        Model::Read(model) => {
            model.zero_grads(grads);
            model.train_rows(x, t, b, cache, keep, grads, &mut members, weights);
            let decay = model.decay(Some(&mut grads.net[..]), tau as f32);
            (model, decay)
        }
        Model::Step(model, opt) => {
            model.zero_grads(grads);
            // A member whose loss is not finite keeps its weights (the trainer then stops).
            let finite = |m: &(&mut BTreeMap<i32, f64>, f64, _)| m.1.is_finite();
            let (_, decay) = model.train_rows_step(
                x,
                t,
                b,
                cache,
                keep,
                grads,
                &mut members,
                weights,
                opt,
                tau as f32,
                &finite,
            );
            (&*model, decay)
        }
    };
    let obj_loss = members.iter().fold(0.0f64, |acc, m| acc + m.1);
    let risks: Vec<_> = members.into_iter().map(|m| m.2).collect();
    let bound = model.bound_term();
    let c = model.cfg.logvar_bound_coef * tau as f32;
    grads.max_logvar.iter_mut().for_each(|g| *g += c);
    grads.min_logvar.iter_mut().for_each(|g| *g -= c);
    MinibatchTerms {
        objective: obj_loss,
        decay,
        bound,
        risks,
    }
}

/// The state of one ensemble training, between epochs.
pub struct Trainer<'a> {
    data: &'a TrainData,
    cfg: ModelConfig,
    objective: Objective,
    pub model: GaussianEnsemble,
    rng: Rng,
    x_all: Vec<f32>,
    x_hold: Vec<f32>,
    t_hold: Vec<f32>,
    d_hold: Vec<i32>,
    n_train: usize,
    holdout_rows: usize,
    boot: Vec<Vec<usize>>,
    domain_ids: Vec<i32>,
    opt_net: Adam,
    opt_bounds: Adam,
    grads: EnsembleGrads,
    scratch: NativeScratch,
    /// Worker threads of the train step and holdout evaluation (members are split across
    /// them; results do not depend on it).
    threads: usize,
    /// Group DRO weights, per member.
    q_dro: Vec<BTreeMap<i32, f64>>,
    best_metric: Vec<f64>,
    best: crate::nn::EnsembleMlp,
    source: Vec<WeightSource>,
    stale: usize,
    pub phase: u8,
    pub epoch: usize,
    phase1_epochs: usize,
    phase2_target: usize,
    phase2_done: usize,
}

impl<'a> Trainer<'a> {
    /// Splits off the holdout, standardises the inputs and draws every member's bootstrap.
    pub fn new(
        data: &'a TrainData,
        cfg: &ModelConfig,
        domain_names: BTreeMap<i32, String>,
    ) -> Result<Trainer<'a>, TrainError> {
        let tc = &cfg.train;
        let n = data.len();
        if n < 2 {
            return Err(TrainError::Invalid(format!(
                "need at least 2 rows to train a model, got {n}"
            )));
        }
        let mut rng = Rng::new(tc.seed);
        let mut model =
            GaussianEnsemble::new(cfg.ensemble.clone(), data.obs_dim, data.act_dim, &mut rng);
        model.domain_names = domain_names;
        Trainer::with_model(data, cfg, model, rng, true)
    }

    /// A trainer that goes on from an already trained `model` (its weights, bounds and elites;
    /// a fresh optimiser), on new `data`: the holdout split and bootstrap are drawn from
    /// `cfg.train.seed`, and with `refit_normaliser` the inputs are standardised to the new
    /// training split (the thesis code's policy-time preparation) instead of the model's own
    /// normaliser.
    pub fn for_loaded(
        data: &'a TrainData,
        cfg: &ModelConfig,
        model: GaussianEnsemble,
        refit_normaliser: bool,
    ) -> Result<Trainer<'a>, TrainError> {
        if data.len() < 2 {
            return Err(TrainError::Invalid(format!(
                "need at least 2 rows to prepare a model, got {}",
                data.len()
            )));
        }
        if (model.obs_dim, model.act_dim) != (data.obs_dim, data.act_dim) {
            return Err(TrainError::Invalid(format!(
                "the model has obs/act dims {}/{}, the data {}/{}",
                model.obs_dim, model.act_dim, data.obs_dim, data.act_dim
            )));
        }
        let rng = Rng::new(cfg.train.seed);
        Trainer::with_model(data, cfg, model, rng, refit_normaliser)
    }

    fn with_model(
        data: &'a TrainData,
        cfg: &ModelConfig,
        mut model: GaussianEnsemble,
        mut rng: Rng,
        refit_normaliser: bool,
    ) -> Result<Trainer<'a>, TrainError> {
        let tc = &cfg.train;
        let n = data.len();
        let domain_ids: Vec<i32> = {
            let mut v = data.domains.clone();
            v.sort_unstable();
            v.dedup();
            v
        };
        let objective = cfg.rex.objective.resolve(domain_ids.len());
        let (din, dout, e_n) = (data.in_dim(), data.out_dim(), cfg.ensemble.members);
        let mut perm: Vec<usize> = (0..n).collect();
        rng.shuffle(&mut perm);
        let n_hold = ((n as f64 * tc.holdout_ratio) as usize)
            .min(tc.max_holdout)
            .min(n - 1);
        let (holdout, train) = (perm[..n_hold].to_vec(), perm[n_hold..].to_vec());
        if refit_normaliser {
            model.norm = Normalizer::fit(&gather(&data.inputs, din, &train), din);
        }
        let mut x_all = data.inputs.clone();
        model.norm.apply(&mut x_all);
        let n_train = train.len();
        let boot: Vec<Vec<usize>> = (0..e_n)
            .map(|_| (0..n_train).map(|_| train[rng.below(n_train)]).collect())
            .collect();
        Ok(Trainer {
            x_hold: gather(&x_all, din, &holdout),
            t_hold: gather(&data.targets, dout, &holdout),
            d_hold: holdout.iter().map(|&r| data.domains[r]).collect(),
            holdout_rows: holdout.len(),
            n_train,
            boot,
            domain_ids,
            opt_net: Adam::new(model.net.params.len(), tc.lr),
            opt_bounds: Adam::new(2 * dout, tc.lr),
            grads: EnsembleGrads::default(),
            scratch: NativeScratch::default(),
            threads: 1,
            q_dro: vec![BTreeMap::new(); e_n],
            best_metric: vec![1e10; e_n],
            best: model.net.clone(),
            source: vec![WeightSource::default(); e_n],
            stale: 0,
            phase: 1,
            epoch: 0,
            phase1_epochs: 0,
            phase2_target: 0,
            phase2_done: 0,
            x_all,
            model,
            rng,
            objective,
            data,
            cfg: cfg.clone(),
        })
    }

    /// Runs the train step (forward, backward, Adam) and holdout inference on `threads`
    /// workers; every result is the same for any count.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
        self.scratch.cache.threads = self.threads;
        self.model.threads = self.threads;
    }

    fn two_phase(&self) -> bool {
        self.objective != Objective::Erm
    }

    /// The objective, strength and τ of the coming epoch.
    pub fn plan(&self) -> EpochPlan {
        let rex = &self.cfg.rex;
        if self.phase == 1 {
            return EpochPlan {
                phase: 1,
                objective: if self.two_phase() {
                    Objective::Vrex
                } else {
                    Objective::Erm
                },
                strength: 0.0,
                tau: 1.0,
            };
        }
        let ramp = if rex.penalty_warmup_epochs == 0 {
            1.0
        } else {
            ((self.phase2_done + 1) as f64 / rex.penalty_warmup_epochs as f64).min(1.0)
        };
        EpochPlan {
            phase: 2,
            objective: self.objective,
            strength: match self.objective {
                Objective::Vrex => rex.beta * ramp,
                _ => ramp,
            },
            tau: rex.tau,
        }
    }

    /// Every member's rows of minibatch `bi`.
    fn minibatch_rows(
        &self,
        bi: usize,
        strata: &Option<Vec<BTreeMap<i32, Vec<usize>>>>,
    ) -> Vec<Vec<usize>> {
        let bs = self.cfg.train.batch_size;
        match strata {
            None => self
                .boot
                .iter()
                .map(|r| r[bi * bs..((bi + 1) * bs).min(self.n_train)].to_vec())
                .collect(),
            Some(st) => st
                .iter()
                .map(|per| {
                    let k = (bs / per.len()).max(1);
                    per.values()
                        .flat_map(|v| (0..k).map(move |j| v[(bi * k + j) % v.len()]))
                        .collect()
                })
                .collect(),
        }
    }

    /// One pass over every member's bootstrap in minibatches.
    pub fn train_epoch(&mut self, plan: EpochPlan) -> Result<EpochMetrics, TrainError> {
        let data = self.data;
        let (din, dout) = (data.in_dim(), data.out_dim());
        let e_n = self.cfg.ensemble.members;
        let n_batches = self.n_train.div_ceil(self.cfg.train.batch_size);
        for b in self.boot.iter_mut() {
            self.rng.shuffle(b);
        }
        let strata: Option<Vec<BTreeMap<i32, Vec<usize>>>> =
            if self.cfg.rex.stratified && self.domain_ids.len() > 1 {
                Some(
                    self.boot
                        .iter()
                        .map(|rows| {
                            let mut m: BTreeMap<i32, Vec<usize>> = BTreeMap::new();
                            for &r in rows {
                                m.entry(data.domains[r]).or_default().push(r);
                            }
                            m
                        })
                        .collect(),
                )
            } else {
                None
            };
        let mut m = EpochMetrics {
            phase: plan.phase,
            epoch: self.epoch,
            strength: plan.strength,
            ..Default::default()
        };
        let mut risk_sums: BTreeMap<i32, (f64, usize)> = BTreeMap::new();
        let tau = plan.tau;
        for bi in 0..n_batches {
            let rows = self.minibatch_rows(bi, &strata);
            let b = rows[0].len();
            let mut x = Vec::with_capacity(e_n * b * din);
            let mut t = Vec::with_capacity(e_n * b * dout);
            for r in &rows {
                debug_assert_eq!(r.len(), b);
                for &i in r {
                    x.extend_from_slice(&self.x_all[i * din..(i + 1) * din]);
                    t.extend_from_slice(&data.targets[i * dout..(i + 1) * dout]);
                }
            }
            let row_domains: Vec<Vec<i32>> = rows
                .iter()
                .map(|r| r.iter().map(|&i| data.domains[i]).collect())
                .collect();
            let MinibatchTerms {
                objective: obj_loss,
                decay,
                bound,
                risks,
            } = self.minibatch_gradients(&x, &t, b, &row_domains, plan)?;
            let epoch = self.epoch;
            let diverged = |loss: f64| TrainError::Diverged {
                phase: plan.phase,
                epoch,
                reason: format!("non-finite loss {loss} at minibatch {bi}"),
            };
            // Checked before the bounds' step (and burn's), so that a diverged model keeps
            // finite weights: the native pass stepped only the members whose loss is finite.
            let loss = tau * (obj_loss + decay + bound);
            if !loss.is_finite() {
                return Err(diverged(loss));
            }
            self.step_optimizers();

            let nb = n_batches as f64;
            m.loss += loss / nb;
            m.decay += decay / nb;
            m.bound += bound / nb;
            for r in &risks {
                let (_, var) = mean_var(r);
                m.sum_risks += r.values().sum::<f64>() / (nb * e_n as f64);
                m.var_risks += var / (nb * e_n as f64);
                for (&d, &v) in r {
                    let s = risk_sums.entry(d).or_insert((0.0, 0));
                    s.0 += v;
                    s.1 += 1;
                }
            }
        }
        m.risks = risk_sums
            .into_iter()
            .map(|(d, (s, c))| (d, s / c as f64))
            .collect();
        Ok(m)
    }

    /// ∂(τ·loss)/∂parameters of one minibatch into `self.grads`, by the configured backend,
    /// and the loss terms.
    fn minibatch_gradients(
        &mut self,
        x: &[f32],
        t: &[f32],
        b: usize,
        row_domains: &[Vec<i32>],
        plan: EpochPlan,
    ) -> Result<MinibatchTerms, TrainError> {
        match self.cfg.train.backend {
            Backend::Native => Ok(native_minibatch_with(
                Model::Step(&mut self.model, &mut self.opt_net),
                Batch {
                    x,
                    t,
                    b,
                    row_domains,
                },
                plan,
                (
                    &self.cfg.rex,
                    &mut self.q_dro,
                    &mut self.scratch,
                    &mut self.grads,
                ),
            )),
            #[cfg(feature = "burn")]
            Backend::Burn => {
                use super::burn_ensemble::{BurnEnsemble, train_device};
                // The weights move in every step because the optimiser is the native Adam.
                let be = BurnEnsemble::from_native(&self.model, &train_device());
                let (l, g) = be.minibatch(
                    &self.model,
                    x,
                    t,
                    b,
                    row_domains,
                    plan,
                    &self.cfg.rex,
                    &mut self.q_dro,
                );
                self.grads = g;
                Ok(MinibatchTerms {
                    objective: l.objective,
                    decay: l.decay,
                    bound: l.bound,
                    risks: l.risks,
                })
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => Err(TrainError::Invalid(format!(
                "train.backend = burn: must be {}",
                Backend::MISSING_BURN
            ))),
        }
    }

    /// The rest of one optimiser step: the log-variance bounds', and on burn the network's
    /// (burn's gradients hold the decay term). The native backend steps the network in the
    /// minibatch's pass (`Model::Step`), with the decay gradient added there.
    fn step_optimizers(&mut self) {
        let dout = self.data.out_dim();
        if self.cfg.train.backend != Backend::Native {
            self.opt_net
                .update_threads(&mut self.model.net.params, &self.grads.net, self.threads);
            self.model.net.forget_transposes();
        }
        let mut bounds: Vec<f32> = self
            .model
            .max_logvar
            .iter()
            .chain(&self.model.min_logvar)
            .copied()
            .collect();
        let gb: Vec<f32> = self
            .grads
            .max_logvar
            .iter()
            .chain(&self.grads.min_logvar)
            .copied()
            .collect();
        self.opt_bounds.update(&mut bounds, &gb);
        self.model.max_logvar.copy_from_slice(&bounds[..dout]);
        self.model.min_logvar.copy_from_slice(&bounds[dout..]);
    }

    /// β of the phase-2 selection metric (V-REx only).
    fn metric_beta(&self, phase: u8) -> f64 {
        if phase == 2 && self.objective == Objective::Vrex {
            self.cfg.rex.beta
        } else {
            0.0
        }
    }

    /// Holdout MSE and selection metric of every member, into `m`.
    pub fn evaluate(&self, m: &mut EpochMetrics) -> Result<(), TrainError> {
        let (per, pooled) = holdout_errors(&self.model, &self.x_hold, &self.t_hold, &self.d_hold);
        let beta = self.metric_beta(m.phase);
        m.holdout_metric = per.iter().map(|p| selection_metric(p, beta)).collect();
        m.holdout_mse = pooled;
        if m.holdout_mse.iter().any(|x| !x.is_finite()) {
            return Err(TrainError::Diverged {
                phase: m.phase,
                epoch: m.epoch,
                reason: "non-finite holdout MSE".into(),
            });
        }
        Ok(())
    }

    /// Every member's holdout MSE per domain and pooled, on its current weights.
    pub fn holdout_errors(&self) -> (Vec<BTreeMap<i32, f64>>, Vec<f64>) {
        holdout_errors(&self.model, &self.x_hold, &self.t_hold, &self.d_hold)
    }

    /// Rows of the training split and of the holdout.
    pub fn split_rows(&self) -> (usize, usize) {
        (self.n_train, self.holdout_rows)
    }

    /// The model as it is now (current weights, not the best snapshots).
    pub fn into_model(self) -> GaussianEnsemble {
        self.model
    }

    /// Snapshots every member whose metric improved by more than `improvement`; returns whether
    /// any did.
    pub fn keep_best(&mut self, metric: &[f64]) -> bool {
        let mut improved = false;
        for (e, &cur) in metric.iter().enumerate() {
            let b = self.best_metric[e];
            if (b - cur) / b.abs() > self.cfg.train.improvement {
                self.best_metric[e] = cur;
                self.best.copy_member_from(&self.model.net, e);
                self.source[e] = WeightSource {
                    phase: self.phase,
                    epoch: self.epoch,
                };
                improved = true;
            }
        }
        improved
    }

    /// Bookkeeping after an evaluated epoch: snapshots, early stop, the phase switch. Returns
    /// whether training goes on.
    pub fn after_epoch(&mut self, m: &EpochMetrics) -> bool {
        let selection = self.cfg.rex.selection;
        let tc = self.cfg.train.clone();
        let metric = match selection {
            Selection::Best => &m.holdout_metric,
            Selection::Last => &m.holdout_mse,
        };
        let metric = metric.clone();
        let more = if self.phase == 1 {
            let improved = self.keep_best(&metric);
            self.stale = if improved { 0 } else { self.stale + 1 };
            let stop = match selection {
                Selection::Best => self.stale > tc.patience,
                Selection::Last => self.stale >= tc.patience,
            };
            let capped = tc.max_epochs > 0 && self.epoch + 1 >= tc.max_epochs;
            if stop || capped {
                self.switch_phase()
            } else {
                true
            }
        } else {
            if selection == Selection::Best {
                self.keep_best(&metric);
            }
            self.phase2_done += 1;
            self.phase2_done < self.phase2_target
        };
        self.epoch += 1;
        more
    }

    /// End of phase 1: on to phase 2 (k × the phase-1 epochs) or the end.
    fn switch_phase(&mut self) -> bool {
        self.phase1_epochs = self.epoch + 1;
        if self.cfg.rex.selection == Selection::Last {
            // Every member back to its best phase-1 epoch before phase 2.
            self.model.net = self.best.clone();
        }
        if !self.two_phase() {
            return false;
        }
        self.phase2_target =
            (self.cfg.rex.rex_epochs_multiplier * self.phase1_epochs as f64).round() as usize;
        if self.phase2_target == 0 {
            return false;
        }
        self.phase = 2;
        if self.cfg.rex.reset_optimizer {
            self.opt_net = Adam::new(self.model.net.params.len(), self.cfg.train.lr);
            self.opt_bounds = Adam::new(2 * self.data.out_dim(), self.cfg.train.lr);
        }
        true
    }

    /// Everything that changes during training, under `trainer/` of a checkpoint. The holdout
    /// split, the normaliser and the data are not saved: [`Trainer::new`] rebuilds them from
    /// the same data and seed.
    pub fn save_state(&self, w: &mut StoreWriter) {
        let counters = (
            self.stale,
            self.phase,
            self.epoch,
            self.phase1_epochs,
            self.phase2_target,
            self.phase2_done,
        );
        w.f32("trainer/net", &self.model.net.params)
            .f32("trainer/best", &self.best.params)
            .f32("trainer/max_logvar", &self.model.max_logvar)
            .f32("trainer/min_logvar", &self.model.min_logvar)
            .json("trainer/counters", &counters)
            .json("trainer/best_metric", &self.best_metric)
            .json("trainer/source", &self.source)
            .json("trainer/q_dro", &self.q_dro)
            .json("trainer/rng", &self.rng);
        for (name, opt) in [("net", &self.opt_net), ("bounds", &self.opt_bounds)] {
            w.f32(&format!("trainer/adam_{name}/m"), &opt.m)
                .f32(&format!("trainer/adam_{name}/v"), &opt.v)
                .json(&format!("trainer/adam_{name}/step"), &opt.step);
        }
        for (e, b) in self.boot.iter().enumerate() {
            let idx: Vec<u32> = b.iter().map(|&i| i as u32).collect();
            w.u32s(&format!("trainer/boot/{e}"), &idx);
        }
    }

    /// Continues from a state written by [`save_state`](Self::save_state) for the same data and
    /// config.
    pub fn restore_state(&mut self, r: &StoreReader) -> Result<(), StoreError> {
        let np = self.model.net.params.len();
        let d = self.data.out_dim();
        self.model.net.params = r.f32("trainer/net", Some(np))?;
        self.model.net.forget_transposes();
        self.best.params = r.f32("trainer/best", Some(np))?;
        self.best.forget_transposes();
        self.model.max_logvar = r.f32("trainer/max_logvar", Some(d))?;
        self.model.min_logvar = r.f32("trainer/min_logvar", Some(d))?;
        (
            self.stale,
            self.phase,
            self.epoch,
            self.phase1_epochs,
            self.phase2_target,
            self.phase2_done,
        ) = r.json("trainer/counters")?;
        self.best_metric = r.json("trainer/best_metric")?;
        self.source = r.json("trainer/source")?;
        self.q_dro = r.json("trainer/q_dro")?;
        self.rng = r.json("trainer/rng")?;
        for (name, opt) in [("net", &mut self.opt_net), ("bounds", &mut self.opt_bounds)] {
            let n = opt.m.len();
            opt.m = r.f32(&format!("trainer/adam_{name}/m"), Some(n))?;
            opt.v = r.f32(&format!("trainer/adam_{name}/v"), Some(n))?;
            opt.step = r.json(&format!("trainer/adam_{name}/step"))?;
        }
        let n_train = self.n_train;
        for (e, b) in self.boot.iter_mut().enumerate() {
            let idx = r.u32s(&format!("trainer/boot/{e}"), n_train)?;
            if let Some(&bad) = idx.iter().find(|&&i| i as usize >= self.data.len()) {
                return Err(StoreError::Key {
                    file: std::path::PathBuf::new(),
                    key: format!("trainer/boot/{e}"),
                    problem: format!("row {bad} beyond the data's {} rows", self.data.len()),
                });
            }
            *b = idx.into_iter().map(|i| i as usize).collect();
        }
        if self.best_metric.len() != self.cfg.ensemble.members
            || self.source.len() != self.cfg.ensemble.members
        {
            return Err(StoreError::Key {
                file: std::path::PathBuf::new(),
                key: "trainer/best_metric".into(),
                problem: "member count differs from the config's".into(),
            });
        }
        Ok(())
    }

    /// Final weights per the selection rule, and elites on the final metric.
    pub fn finish(mut self) -> (GaussianEnsemble, TrainSummary) {
        let e_n = self.cfg.ensemble.members;
        let last_epoch = self.epoch.saturating_sub(1);
        let source = match self.cfg.rex.selection {
            Selection::Best => {
                self.model.net = self.best.clone();
                self.source.clone()
            }
            // Phase-1 best when phase 2 did not run; otherwise the last epoch's weights.
            Selection::Last if self.phase2_done == 0 => {
                self.model.net = self.best.clone();
                self.source.clone()
            }
            Selection::Last => vec![
                WeightSource {
                    phase: 2,
                    epoch: last_epoch
                };
                e_n
            ],
        };
        let (per, mse) = holdout_errors(&self.model, &self.x_hold, &self.t_hold, &self.d_hold);
        // As the thesis's code, elites are ranked with the phase-2 form of the metric.
        let beta = self.metric_beta(if self.two_phase() { 2 } else { 1 });
        let metric: Vec<f64> = match self.cfg.rex.selection {
            Selection::Best => per.iter().map(|p| selection_metric(p, beta)).collect(),
            Selection::Last => mse.clone(),
        };
        let elites = select_elites(&metric, self.cfg.ensemble.elites);
        self.model.elites = elites.clone();
        self.model.holdout_mse = mse.clone();
        let elite_mse = elites.iter().map(|&e| mse[e]).sum::<f64>() / elites.len() as f64;
        let summary = TrainSummary {
            phase1_epochs: self.phase1_epochs,
            phase2_epochs: self.phase2_done,
            holdout_mse: mse,
            holdout_metric: metric,
            elites,
            elite_holdout_mse: elite_mse,
            weight_source: source,
            train_rows: self.n_train,
            holdout_rows: self.holdout_rows,
        };
        (self.model, summary)
    }
}

/// Trains an ensemble on `data`. `on_epoch` sees every epoch's metrics.
pub fn train_ensemble(
    data: &TrainData,
    cfg: &ModelConfig,
    domain_names: BTreeMap<i32, String>,
    on_epoch: &mut dyn FnMut(&EpochMetrics),
) -> Result<(GaussianEnsemble, TrainSummary), TrainError> {
    train_ensemble_resumable(data, cfg, domain_names, None, 1, on_epoch, &mut |_| Ok(()))
}

/// As [`train_ensemble`], continuing from `resume` when given, and handing the trainer to
/// `checkpoint` every `train.checkpoint_every` epochs and at the phase switch, on `threads`
/// workers (see [`Trainer::set_threads`]).
pub fn train_ensemble_resumable(
    data: &TrainData,
    cfg: &ModelConfig,
    domain_names: BTreeMap<i32, String>,
    resume: Option<&StoreReader>,
    threads: usize,
    on_epoch: &mut dyn FnMut(&EpochMetrics),
    checkpoint: &mut dyn FnMut(&Trainer) -> Result<(), String>,
) -> Result<(GaussianEnsemble, TrainSummary), TrainError> {
    let mut t = Trainer::new(data, cfg, domain_names)?;
    t.set_threads(threads);
    if let Some(r) = resume {
        t.restore_state(r)
            .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    }
    let every = cfg.train.checkpoint_every;
    loop {
        let t0 = Instant::now();
        let plan = t.plan();
        let mut m = t.train_epoch(plan)?;
        t.evaluate(&mut m)?;
        m.epoch_s = t0.elapsed().as_secs_f64();
        on_epoch(&m);
        let phase = t.phase;
        if !t.after_epoch(&m) {
            break;
        }
        let signal = crate::run::signals::requested();
        if signal.is_some() || every > 0 && (t.epoch.is_multiple_of(every) || t.phase != phase) {
            checkpoint(&t).map_err(TrainError::Checkpoint)?;
        }
        if let Some(signal) = signal {
            return Err(TrainError::Interrupted {
                epoch: t.epoch,
                signal,
            });
        }
    }
    Ok(t.finish())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::objective::{batch_objective, vrex};

    fn small_cfg(seed: u64) -> ModelConfig {
        ModelConfig {
            ensemble: EnsembleConfig {
                members: 4,
                elites: 2,
                hidden: vec![32, 32],
                weight_decay: vec![1e-5, 1e-5, 1e-5],
                ..EnsembleConfig::default()
            },
            train: DynTrainConfig {
                batch_size: 64,
                max_epochs: 300,
                seed,
                ..DynTrainConfig::default()
            },
            rex: RexConfig {
                objective: Objective::Erm,
                ..RexConfig::default()
            },
        }
    }

    /// t = A·x + N(0, σ²) with obs_dim 3, act_dim 1 (targets: 3 Δobs + 1 reward).
    fn linear_gaussian(n: usize, sigma: f32, rng: &mut Rng) -> TrainData {
        let mut d = TrainData {
            obs_dim: 3,
            act_dim: 1,
            ..Default::default()
        };
        for _ in 0..n {
            let x: Vec<f32> = (0..4).map(|_| rng.normal() as f32).collect();
            for j in 0..4 {
                let mean: f32 = (0..4)
                    .map(|k| ((j * 4 + k) as f32 * 0.7).sin() * x[k])
                    .sum();
                d.targets.push(mean + sigma * rng.normal() as f32);
            }
            d.inputs.extend(x);
            d.domains.push(0);
        }
        d
    }

    #[test]
    fn learns_a_linear_gaussian_system_and_its_noise() {
        let data = linear_gaussian(4000, 0.1, &mut Rng::new(1));
        let mut epochs = 0;
        let (model, summary) =
            train_ensemble(&data, &small_cfg(0), BTreeMap::new(), &mut |_| epochs += 1).unwrap();
        assert!(summary.phase1_epochs < 300, "early stopping never stopped");
        assert_eq!(summary.phase1_epochs, epochs);
        assert!(
            summary.elite_holdout_mse < 0.0125,
            "holdout MSE {} vs σ² = 0.01",
            summary.elite_holdout_mse
        );
        // Learned σ on fresh inputs.
        let probe = linear_gaussian(500, 0.1, &mut Rng::new(2));
        let obs: Vec<f32> = probe
            .inputs
            .chunks(4)
            .flat_map(|r| r[..3].to_vec())
            .collect();
        let act: Vec<f32> = probe.inputs.chunks(4).map(|r| r[3]).collect();
        let (_, logvar) = model.predict(&obs, &act, 500);
        let mut s = 0.0;
        for &e in &model.elites {
            s += logvar[e * 500 * 4..(e + 1) * 500 * 4]
                .iter()
                .map(|lv| (0.5 * lv).exp() as f64)
                .sum::<f64>()
                / 2000.0;
        }
        let sigma = s / model.elites.len() as f64;
        assert!((sigma - 0.1).abs() < 0.02, "learned σ {sigma}");
        // Elites are the best members by holdout MSE.
        let mut order: Vec<usize> = (0..4).collect();
        order.sort_by(|&a, &b| summary.holdout_mse[a].total_cmp(&summary.holdout_mse[b]));
        let mut best: Vec<usize> = order[..2].to_vec();
        best.sort_unstable();
        assert_eq!(model.elites, best);
        // Save → load → identical predictions.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.h5");
        model.save(&p, &serde_json::json!({})).unwrap();
        let back = GaussianEnsemble::load(&p).unwrap();
        assert_eq!(
            back.predict(&obs, &act, 500),
            model.predict(&obs, &act, 500)
        );
        assert_eq!(back.elites, model.elites);
    }

    /// Two domains with different input ranges and noise levels.
    fn two_domains(rng: &mut Rng) -> TrainData {
        let mut d = TrainData {
            obs_dim: 1,
            act_dim: 1,
            ..Default::default()
        };
        for i in 0..3000 {
            let dom = i % 2;
            let (lo, hi, sigma) = if dom == 0 {
                (-1.0, 1.0, 0.05)
            } else {
                (2.0, 4.0, 0.3)
            };
            let x = [
                rng.uniform_range(lo, hi) as f32,
                rng.uniform_range(-1.0, 1.0) as f32,
            ];
            d.targets
                .push((x[0] * 1.5).sin() + 0.3 * x[1] + sigma * rng.normal() as f32);
            d.targets.push(x[0] * x[1] + sigma * rng.normal() as f32);
            d.inputs.extend(x);
            d.domains.push(dom);
        }
        d
    }

    #[test]
    fn rex_phase_lowers_the_variance_of_domain_risks() {
        let data = two_domains(&mut Rng::new(3));
        let run = |beta: f64| {
            let mut cfg = small_cfg(5);
            cfg.train.max_epochs = 15;
            cfg.rex = RexConfig {
                objective: Objective::Vrex,
                beta,
                ..RexConfig::default()
            };
            let mut last = EpochMetrics::default();
            let (_, s) =
                train_ensemble(&data, &cfg, BTreeMap::new(), &mut |m| last = m.clone()).unwrap();
            (s, last)
        };
        let (s0, erm) = run(0.0);
        let (s10, rex) = run(10.0);
        assert_eq!(s0.phase1_epochs, s10.phase1_epochs);
        assert_eq!(s0.phase2_epochs, s10.phase2_epochs);
        assert!(s10.phase2_epochs > 0);
        assert_eq!((erm.phase, rex.phase), (2, 2));
        assert!(
            rex.var_risks < 0.5 * erm.var_risks,
            "Var(R_e): β=10 {} vs β=0 {}",
            rex.var_risks,
            erm.var_risks
        );
    }

    #[test]
    fn stratified_batches_and_other_objectives_run() {
        let data = two_domains(&mut Rng::new(4));
        for obj in [Objective::Mmrex, Objective::Groupdro] {
            let mut cfg = small_cfg(1);
            cfg.train.max_epochs = 2;
            cfg.rex = RexConfig {
                objective: obj,
                stratified: true,
                penalty_warmup_epochs: 2,
                ..RexConfig::default()
            };
            let mut phases = Vec::new();
            let (m, s) =
                train_ensemble(&data, &cfg, BTreeMap::new(), &mut |e| phases.push(e.phase))
                    .unwrap();
            assert_eq!(phases, vec![1, 1, 2, 2]);
            assert!(s.holdout_mse.iter().all(|x| x.is_finite()));
            assert_eq!(m.elites.len(), 2);
        }
    }

    #[test]
    fn vrex_is_taken_per_member_with_the_hand_computed_loss_and_gradient() {
        // Member 0: domains [0, 0, 1, 1], ℓ = [1, 3, 2, 6] → R = (2, 4), Σ 6, Var 1.
        // Member 1: domains [0, 1, 1, 1], ℓ = [5, 1, 2, 3] → R = (5, 2), Σ 7, Var 2.25.
        let ell = [1.0f32, 3.0, 2.0, 6.0, 5.0, 1.0, 2.0, 3.0];
        let doms = vec![vec![0, 0, 1, 1], vec![0, 1, 1, 1]];
        let plan = EpochPlan {
            phase: 2,
            objective: Objective::Vrex,
            strength: 10.0,
            tau: 1.0,
        };
        let rex = RexConfig::default();
        let mut q = vec![BTreeMap::new(); 2];
        let (loss, w, risks) = batch_objective(&ell, &doms, plan, &rex, &mut q);
        assert!(
            (loss - ((6.0 + 10.0) + (7.0 + 22.5))).abs() < 1e-9,
            "{loss}"
        );
        assert_eq!(risks[1][&0], 5.0);
        // ∂L_m/∂ℓ_i = (1 + β·2(R_e − R̄)/M) / n_e for row i of domain e.
        let want = [
            -4.5,
            -4.5,
            5.5,
            5.5,
            16.0,
            -14.0 / 3.0,
            -14.0 / 3.0,
            -14.0 / 3.0,
        ];
        for (g, w) in w.iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-5, "{g} vs {w}");
        }
        // The same against finite differences of the loss in each ℓ.
        for k in 0..ell.len() {
            let mut up = ell;
            up[k] += 1e-3;
            let (l2, ..) = batch_objective(&up, &doms, plan, &rex, &mut q);
            assert!(((l2 - loss) / 1e-3 - w[k] as f64).abs() < 1e-2);
        }
        // Risks summed over members, with one variance over them, make a different loss.
        let summed: BTreeMap<i32, f64> = [(0, 2.0 + 5.0), (1, 4.0 + 2.0)].into();
        let (old, _) = vrex(&summed, 10.0);
        assert!((old - 15.5).abs() < 1e-12);
        assert!((old - loss).abs() > 1.0);
        // τ scales every row's weight.
        let (_, w2, _) = batch_objective(&ell, &doms, EpochPlan { tau: 0.5, ..plan }, &rex, &mut q);
        assert!((w2[0] - 0.5 * w[0]).abs() < 1e-6);
    }

    #[test]
    fn one_domain_trains_erm_by_default() {
        assert_eq!(Objective::Auto.resolve(1), Objective::Erm);
        assert_eq!(Objective::Auto.resolve(2), Objective::Vrex);
        let data = linear_gaussian(600, 0.1, &mut Rng::new(7));
        let mut cfg = small_cfg(0);
        cfg.rex = RexConfig::default();
        cfg.train.max_epochs = 3;
        let (_, s) = train_ensemble(&data, &cfg, BTreeMap::new(), &mut |_| {}).unwrap();
        assert_eq!((s.phase1_epochs, s.phase2_epochs), (3, 0));
    }

    #[test]
    fn members_keep_their_best_snapshot_across_both_phases() {
        let data = two_domains(&mut Rng::new(3));
        let run = |beta: f64, selection: Selection| {
            let mut cfg = small_cfg(5);
            cfg.train.max_epochs = 6;
            cfg.rex = RexConfig {
                objective: Objective::Vrex,
                beta,
                selection,
                ..RexConfig::default()
            };
            let mut rows = Vec::new();
            let (m, s) =
                train_ensemble(&data, &cfg, BTreeMap::new(), &mut |e| rows.push(e.clone()))
                    .unwrap();
            (m, s, rows)
        };
        // A phase-2 metric Σ + β·Var with a huge β never beats the phase-1 best Σ: every member
        // ends on phase-1 weights, at the epoch of its best phase-1 metric.
        let (_, s, rows) = run(1e9, Selection::Best);
        assert_eq!(s.phase2_epochs, 6);
        assert!(
            s.weight_source.iter().all(|w| w.phase == 1),
            "{:?}",
            s.weight_source
        );
        for (e, w) in s.weight_source.iter().enumerate() {
            let best = rows[..6]
                .iter()
                .map(|r| r.holdout_metric[e])
                .fold(f64::INFINITY, f64::min);
            assert!(rows[w.epoch].holdout_metric[e] <= best * 1.0101);
        }
        // Phase 2 rows carry the phase-2 form of the metric; phase 1 rows Σ_e MSE_e.
        assert!(rows[6].holdout_metric[0] > 1e3 && rows[0].holdout_metric[0] < 1e3);
        // With β = 0 phase 2 keeps improving some members; "last" takes phase 2's last epoch.
        let (_, s0, _) = run(0.0, Selection::Best);
        assert!(s0.weight_source.iter().any(|w| w.phase == 2));
        let (_, sl, _) = run(0.0, Selection::Last);
        assert!(
            sl.weight_source
                .iter()
                .all(|w| (w.phase, w.epoch) == (2, 11))
        );
        // Elites are the best members on the final metric.
        assert_eq!(s0.elites, select_elites(&s0.holdout_metric, 2));
    }

    /// The train step is bit-identical for 1, 2 and 3 threads: a default-sized 7-member
    /// ensemble (large enough that its members really are split across threads) trained for
    /// two epochs — one ERM/phase-1, one V-REx with β = 10, whose penalty couples the members'
    /// minibatch risks through scalars — gives the same weights, log-variance bounds,
    /// optimiser state and epoch metrics.
    #[test]
    fn train_step_does_not_depend_on_the_thread_count() {
        let mut rng = Rng::new(11);
        let mut data = linear_gaussian(700, 0.1, &mut rng);
        data.domains = (0..700).map(|i| i % 2).collect();
        let cfg = ModelConfig {
            ensemble: EnsembleConfig::default(),
            train: DynTrainConfig {
                batch_size: 256,
                ..DynTrainConfig::default()
            },
            rex: RexConfig {
                objective: Objective::Vrex,
                beta: 10.0,
                ..RexConfig::default()
            },
        };
        let run = |threads: usize| {
            let mut t = Trainer::new(&data, &cfg, BTreeMap::new()).unwrap();
            t.set_threads(threads);
            let p1 = t.plan();
            let mut m1 = t.train_epoch(p1).unwrap();
            t.evaluate(&mut m1).unwrap();
            let p2 = EpochPlan {
                phase: 2,
                objective: Objective::Vrex,
                strength: 10.0,
                tau: 1.0,
            };
            let m2 = t.train_epoch(p2).unwrap();
            (
                t.model.net.params.clone(),
                t.model.max_logvar.clone(),
                t.model.min_logvar.clone(),
                t.opt_net.clone(),
                m1,
                m2,
            )
        };
        let one = run(1);
        assert!(one.0.iter().all(|x| x.is_finite()));
        assert!(one.5.var_risks > 0.0, "the V-REx penalty was exercised");
        assert_eq!(run(2), one);
        assert_eq!(run(3), one);
    }
}

#[cfg(test)]
mod validate_tests {
    use super::*;

    fn err(f: impl FnOnce(&mut ModelConfig)) -> String {
        let mut c = ModelConfig::default();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    }

    #[test]
    fn every_rule_names_its_key_and_value() {
        assert!(ModelConfig::default().validate().is_ok());
        let e = err(|c| c.train.batch_size = 0);
        assert_eq!(e, "`train.batch_size` = 0: must be ≥ 1");
        let e = err(|c| c.train.lr = -1e-3);
        assert!(
            e.contains("`train.lr` = -0.001") && e.contains("> 0"),
            "{e}"
        );
        let e = err(|c| c.train.holdout_ratio = 0.0);
        assert!(
            e.contains("`train.holdout_ratio` = 0") && e.contains("(0, 1)"),
            "{e}"
        );
        let e = err(|c| c.train.holdout_ratio = 1.0);
        assert!(e.contains("`train.holdout_ratio` = 1"), "{e}");
        let e = err(|c| c.train.max_holdout = 0);
        assert!(e.contains("`train.max_holdout` = 0"), "{e}");
        let e = err(|c| c.train.improvement = -0.01);
        assert!(e.contains("`train.improvement` = -0.01"), "{e}");
        // The sections are checked too.
        let e = err(|c| c.ensemble.members = 0);
        assert!(e.contains("`ensemble.members`"), "{e}");
        let e = err(|c| c.rex.beta = -1.0);
        assert!(e.contains("`rex.beta` = -1"), "{e}");
    }
}
