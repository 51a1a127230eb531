//! How per-domain risks become one loss: ERM (MOPO), V-REx, MM-REx and Group DRO
//! (docs/METHOD.md §4). Each returns the loss value and ∂loss/∂R_e for every domain present. The
//! trainer applies them per ensemble member, to that member's own risks (as the thesis's code,
//! `bnn.py` `_compile_losses`, does).
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, Validate, finite, non_negative, positive};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// V-REx when the training data holds two or more domains, ERM with one (the thesis's
    /// individual-demonstrator models are plain MOPO).
    Auto,
    /// MOPO's loss: the NLL averaged over the whole minibatch, one phase.
    Erm,
    /// Σ_e R_e + β·Var_e(R_e) (population variance), after an ERM phase.
    Vrex,
    /// (1 − M·λ_min)·max_e R_e + λ_min·Σ_e R_e, after an ERM phase.
    Mmrex,
    /// Σ_e q_e R_e with exponentiated-gradient weights q, after an ERM phase.
    Groupdro,
}

impl Objective {
    /// The objective a run on `domains` training domains uses: `Auto` resolved.
    pub fn resolve(self, domains: usize) -> Objective {
        match self {
            Objective::Auto if domains >= 2 => Objective::Vrex,
            Objective::Auto => Objective::Erm,
            o => o,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Objective::Auto => "auto",
            Objective::Erm => "erm",
            Objective::Vrex => "vrex",
            Objective::Mmrex => "mmrex",
            Objective::Groupdro => "groupdro",
        }
    }
}

/// Which weights each member ends with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Selection {
    /// The thesis's code (`bnn.py` `_save_best`/`_set_state`): every member's weights are
    /// snapshotted whenever its holdout metric improves by more than 1 % — Σ_e MSE_e in phase 1,
    /// Σ_e MSE_e + β·Var_e(MSE_e) in phase 2, against the best so far of either phase — and each
    /// member ends on its best snapshot. A member whose phase-2 metric never beats its phase-1
    /// best keeps its phase-1 weights.
    Best,
    /// Phase 1's best weights, then the last weights of phase 2 whatever their metric.
    Last,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RexConfig {
    pub objective: Objective,
    /// V-REx penalty weight β.
    pub beta: f64,
    /// Scale τ of the whole phase-2 loss.
    pub tau: f64,
    /// Phase 2 runs this many times the phase-1 epoch count (the study: 1 or 3).
    pub rex_epochs_multiplier: f64,
    /// MM-REx λ_min (may be negative: extrapolation).
    pub lambda_min: f64,
    /// Group DRO step size η.
    pub eta: f64,
    /// Equal rows per domain in every minibatch.
    pub stratified: bool,
    /// β (or the MM-REx / Group DRO strength) ramps linearly over this many phase-2 epochs:
    /// 1/n of it in the first, all of it from the n-th on (0 = no ramp).
    pub penalty_warmup_epochs: usize,
    /// Fresh Adam moments at the phase switch (as DomainBed does at its penalty jump). The
    /// thesis's code keeps one Adam for both phases.
    pub reset_optimizer: bool,
    /// Model selection; see [`Selection`].
    pub selection: Selection,
}

impl Default for RexConfig {
    fn default() -> RexConfig {
        RexConfig {
            objective: Objective::Auto,
            beta: 0.0,
            tau: 1.0,
            rex_epochs_multiplier: 1.0,
            lambda_min: -1.0,
            eta: 0.01,
            stratified: false,
            penalty_warmup_epochs: 0,
            reset_optimizer: false,
            selection: Selection::Best,
        }
    }
}

impl Validate for RexConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        non_negative("rex.beta", self.beta)?;
        positive("rex.tau", self.tau)?;
        non_negative("rex.rex_epochs_multiplier", self.rex_epochs_multiplier)?;
        // Negative λ_min is MM-REx's extrapolation, so only finiteness is required.
        finite("rex.lambda_min", self.lambda_min)?;
        non_negative("rex.eta", self.eta)
    }
}

/// Population mean and variance of the risks.
pub(crate) fn mean_var(risks: &BTreeMap<i32, f64>) -> (f64, f64) {
    let m = risks.len().max(1) as f64;
    let mean = risks.values().sum::<f64>() / m;
    let var = risks.values().map(|r| (r - mean).powi(2)).sum::<f64>() / m;
    (mean, var)
}

/// V-REx: loss Σ R_e + β·Var, and ∂/∂R_e = 1 + β·2(R_e − R̄)/M.
pub fn vrex(risks: &BTreeMap<i32, f64>, beta: f64) -> (f64, BTreeMap<i32, f64>) {
    let (mean, var) = mean_var(risks);
    let m = risks.len().max(1) as f64;
    let loss = risks.values().sum::<f64>() + beta * var;
    let w = risks
        .iter()
        .map(|(&e, &r)| (e, 1.0 + beta * 2.0 * (r - mean) / m))
        .collect();
    (loss, w)
}

/// MM-REx: (1 − Mλ)·max R + λ·Σ R.
pub(crate) fn mmrex(risks: &BTreeMap<i32, f64>, lambda_min: f64) -> (f64, BTreeMap<i32, f64>) {
    let m = risks.len() as f64;
    let (&arg, &max) = risks
        .iter()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .expect("at least one domain");
    let loss = (1.0 - m * lambda_min) * max + lambda_min * risks.values().sum::<f64>();
    let w = risks
        .keys()
        .map(|&e| {
            (
                e,
                lambda_min + if e == arg { 1.0 - m * lambda_min } else { 0.0 },
            )
        })
        .collect();
    (loss, w)
}

/// Group DRO: q_e ← q_e·exp(η R_e), normalised; loss Σ q_e R_e with q held constant.
pub(crate) fn group_dro(
    risks: &BTreeMap<i32, f64>,
    q: &mut BTreeMap<i32, f64>,
    eta: f64,
) -> (f64, BTreeMap<i32, f64>) {
    for &e in risks.keys() {
        q.entry(e).or_insert(1.0);
    }
    for (e, r) in risks {
        *q.get_mut(e).unwrap() *= (eta * r).exp();
    }
    let z: f64 = q.values().sum();
    q.values_mut().for_each(|v| *v /= z);
    let loss = risks.iter().map(|(e, r)| q[e] * r).sum();
    let w = risks.keys().map(|e| (*e, q[e])).collect();
    (loss, w)
}

/// What one epoch trains with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpochPlan {
    pub phase: u8,
    pub objective: Objective,
    pub strength: f64,
    pub tau: f64,
}

/// Loss and ∂loss/∂R_e of one member under `obj` at `strength`.
fn member_objective(
    obj: Objective,
    risks: &BTreeMap<i32, f64>,
    strength: f64,
    rex: &RexConfig,
    q_dro: &mut BTreeMap<i32, f64>,
) -> (f64, BTreeMap<i32, f64>) {
    match obj {
        Objective::Mmrex => {
            // Ramp from the mean of the risks (λ_min = 1/M) to the configured λ_min.
            let mm = risks.len() as f64;
            let lam = 1.0 / mm + strength * (rex.lambda_min - 1.0 / mm);
            mmrex(risks, lam)
        }
        Objective::Groupdro => group_dro(risks, q_dro, rex.eta * strength),
        _ => vrex(risks, strength),
    }
}

/// One minibatch's objective Σ_m L_m from every member's per-row losses `ell` (`[E, B]`) and
/// the rows' domains, with ∂(τ·Σ_m L_m)/∂ℓ for every (member, row) and each member's risks.
pub fn batch_objective(
    ell: &[f32],
    row_domains: &[Vec<i32>],
    plan: EpochPlan,
    rex: &RexConfig,
    q_dro: &mut [BTreeMap<i32, f64>],
) -> (f64, Vec<f32>, Vec<BTreeMap<i32, f64>>) {
    let b = row_domains.first().map_or(0, |r| r.len());
    let mut obj_loss = 0.0f64;
    let mut row_w = Vec::with_capacity(ell.len());
    let mut risks = Vec::with_capacity(row_domains.len());
    for (e, doms) in row_domains.iter().enumerate() {
        let (l, w, r) =
            member_rows_objective(&ell[e * b..(e + 1) * b], doms, plan, rex, &mut q_dro[e]);
        obj_loss += l;
        row_w.extend(w);
        risks.push(r);
    }
    (obj_loss, row_w, risks)
}

/// One member's part of [`batch_objective`]: its L_m, ∂(τ·L_m)/∂ℓ of its rows, and its risks
/// R_e^m (the mean ℓ of domain e's rows in its minibatch).
pub(super) fn member_rows_objective(
    ell: &[f32],
    doms: &[i32],
    plan: EpochPlan,
    rex: &RexConfig,
    q_dro: &mut BTreeMap<i32, f64>,
) -> (f64, Vec<f32>, BTreeMap<i32, f64>) {
    let b = doms.len();
    let tau = plan.tau;
    let mut counts: BTreeMap<i32, usize> = BTreeMap::new();
    let mut risks: BTreeMap<i32, f64> = BTreeMap::new();
    for (i, &d) in doms.iter().enumerate() {
        *risks.entry(d).or_insert(0.0) += ell[i] as f64;
        *counts.entry(d).or_insert(0) += 1;
    }
    for (d, v) in risks.iter_mut() {
        *v /= counts[d] as f64;
    }
    if plan.objective == Objective::Erm {
        let l = ell.iter().map(|&x| x as f64).sum::<f64>() / b as f64;
        return (l, vec![(tau / b as f64) as f32; b], risks);
    }
    let (l, w) = member_objective(plan.objective, &risks, plan.strength, rex, q_dro);
    let row_w = doms
        .iter()
        .map(|d| (tau * w[d] / counts[d] as f64) as f32)
        .collect();
    (l, row_w, risks)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn risks(v: &[f64]) -> BTreeMap<i32, f64> {
        v.iter().enumerate().map(|(i, &r)| (i as i32, r)).collect()
    }

    #[test]
    fn vrex_penalty_is_zero_for_equal_risks_and_gradients_are_right() {
        let (l, w) = vrex(&risks(&[2.0, 2.0, 2.0]), 10.0);
        assert_eq!(l, 6.0);
        assert!(w.values().all(|&x| x == 1.0));
        let r = risks(&[1.0, 3.0]);
        let (l, w) = vrex(&r, 10.0);
        assert!((l - (4.0 + 10.0 * 1.0)).abs() < 1e-12);
        // Finite differences of the loss in each risk.
        for e in 0..2 {
            let mut up = r.clone();
            *up.get_mut(&e).unwrap() += 1e-6;
            let num = (vrex(&up, 10.0).0 - l) / 1e-6;
            assert!((num - w[&e]).abs() < 1e-4, "{num} vs {}", w[&e]);
        }
    }

    #[test]
    fn mmrex_two_domains_is_erm_plus_abs_difference() {
        let (l, w) = mmrex(&risks(&[1.0, 3.0]), -1.0);
        // ½(R1+R2)·... : (1 + 2)·3 − 4 = 5 = mean·2·… check the closed form for m = 2:
        // (1 − 2λ)max + λΣ = 3·3 − 4 = 5.
        assert!((l - 5.0).abs() < 1e-12);
        assert_eq!((w[&0], w[&1]), (-1.0, 2.0));
    }

    #[test]
    fn group_dro_upweights_the_worst_domain() {
        let mut q = BTreeMap::new();
        let r = risks(&[1.0, 3.0]);
        for _ in 0..50 {
            group_dro(&r, &mut q, 0.1);
        }
        assert!(q[&1] > 0.99 * (q[&0] + q[&1]) - 0.2 && q[&1] > q[&0]);
        assert!((q.values().sum::<f64>() - 1.0).abs() < 1e-12);
    }
}

#[cfg(test)]
mod validate_tests {
    use super::*;

    fn err(f: impl FnOnce(&mut RexConfig)) -> String {
        let mut c = RexConfig::default();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    }

    #[test]
    fn every_rule_names_its_key_and_value() {
        assert!(RexConfig::default().validate().is_ok());
        let e = err(|c| c.beta = -1.0);
        assert_eq!(e, "`rex.beta` = -1: must be ≥ 0");
        let e = err(|c| c.beta = f64::INFINITY);
        assert!(
            e.contains("`rex.beta` = inf") && e.contains("finite"),
            "{e}"
        );
        let e = err(|c| c.tau = 0.0);
        assert!(e.contains("`rex.tau` = 0") && e.contains("> 0"), "{e}");
        let e = err(|c| c.rex_epochs_multiplier = -1.0);
        assert!(e.contains("`rex.rex_epochs_multiplier` = -1"), "{e}");
        let e = err(|c| c.lambda_min = f64::NAN);
        assert!(e.contains("`rex.lambda_min` = NaN"), "{e}");
        let e = err(|c| c.eta = -0.1);
        assert!(e.contains("`rex.eta` = -0.1"), "{e}");
        let neg = RexConfig {
            lambda_min: -3.0,
            ..RexConfig::default()
        };
        assert!(neg.validate().is_ok(), "negative λ_min extrapolates");
    }
}
