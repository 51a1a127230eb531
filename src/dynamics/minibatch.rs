//! One minibatch of ensemble training on the native backend: every member's forward pass, the
//! per-member objective of docs/METHOD.md §4, the weight decay and log-variance bounds, and the
//! backward pass into the gradients (or, fused, the members' Adam steps). The burn backend's
//! counterpart is `burn_ensemble.rs`; [`crate::dynamics::trainer`] picks one.
use std::collections::BTreeMap;

use super::ensemble::{EnsembleGrads, GaussianEnsemble, RowCache, RowsPass, RowsStep};
use super::objective::{EpochPlan, RexConfig, member_rows_objective};
use crate::nn::{Adam, Cache};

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
    pub(super) cache: Cache,
    keep: RowCache,
}

/// One minibatch on the native backend: ∂(τ·loss)/∂parameters into `grads` (overwritten),
/// and the loss terms.
pub fn native_minibatch(
    model: &GaussianEnsemble,
    batch: Batch,
    plan: EpochPlan,
    rex: &RexConfig,
    q_dro: &mut [BTreeMap<i32, f64>],
    scratch: &mut NativeScratch,
    grads: &mut EnsembleGrads,
) -> MinibatchTerms {
    native_minibatch_with(
        Model::Read(model),
        batch,
        plan,
        (rex, q_dro, scratch, grads),
    )
}

/// One minibatch's inputs: `x` `[E, B, in]` standardised, `t` `[E, B, d]`, `row_domains`
/// `[E][B]`.
#[derive(Clone, Copy)]
pub struct Batch<'a> {
    pub x: &'a [f32],
    pub t: &'a [f32],
    pub b: usize,
    pub row_domains: &'a [Vec<i32>],
}

/// The model of a native minibatch: read only, or with the network's Adam step taken in the
/// same pass (each member whose loss is finite; see [`GaussianEnsemble::train_rows_step`]).
pub(super) enum Model<'m> {
    Read(&'m GaussianEnsemble),
    Step(&'m mut GaussianEnsemble, &'m mut Adam),
}

/// [`native_minibatch`], the decay's gradient added into `grads`; with [`Model::Step`] the
/// network is stepped here instead, the decay's gradient added in the step.
pub(super) fn native_minibatch_with(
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
            let pass = RowsPass {
                x,
                t,
                batch: b,
                weights,
            };
            model.train_rows(pass, cache, keep, grads, &mut members);
            let decay = model.decay(Some(&mut grads.net[..]), tau as f32);
            (model, decay)
        }
        Model::Step(model, opt) => {
            model.zero_grads(grads);
            // A member whose loss is not finite keeps its weights (the trainer then stops).
            let finite = |m: &(&mut BTreeMap<i32, f64>, f64, _)| m.1.is_finite();
            let pass = RowsPass {
                x,
                t,
                batch: b,
                weights,
            };
            let step = RowsStep {
                opt,
                decay_scale: tau as f32,
                step_if: &finite,
            };
            let (_, decay) = model.train_rows_step(pass, cache, keep, grads, &mut members, step);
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
