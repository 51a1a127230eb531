//! Training the ensemble (MOPO's recipe, REFERENCE §1.2) and, after it, the REx phase.
//!
//! Holdout = min(20 %, 1000) rows; inputs standardised on the training split; each member
//! trains on its own bootstrap resample; Adam; after every epoch the holdout MSE per member;
//! a member's best weights are kept when it improves by more than 1 %, and phase 1 stops after
//! `patience` epochs in which no member did. Every member is restored to its best epoch. Phase 2
//! (V-REx / MM-REx / Group DRO) then runs k × the phase-1 epoch count. Elites = the members
//! with the lowest final holdout MSE.
use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::ensemble::{EnsembleConfig, EnsembleGrads, GaussianEnsemble, RowCache};
use super::normalizer::Normalizer;
use super::objective::{Objective, RexConfig, group_dro, mean_var, mmrex, vrex};
use crate::data::Dataset;
use crate::nn::{Adam, Cache};
use crate::rng::Rng;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynTrainConfig {
    pub batch_size: usize,
    pub lr: f32,
    pub holdout_ratio: f64,
    pub max_holdout: usize,
    /// Relative holdout-MSE improvement that counts (MOPO: 1 %).
    pub improvement: f64,
    /// Stop phase 1 after this many epochs without an improving member.
    pub patience: usize,
    /// Cap on phase-1 epochs (0 = none, as MOPO).
    pub max_epochs: usize,
    pub seed: u64,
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

/// One row of `metrics.csv`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EpochMetrics {
    pub phase: u8,
    pub epoch: usize,
    /// Penalty strength in force (β, or the MM-REx/Group-DRO ramp factor).
    pub strength: f64,
    pub loss: f64,
    pub sum_risks: f64,
    pub var_risks: f64,
    pub risks: BTreeMap<i32, f64>,
    pub decay: f64,
    pub bound: f64,
    pub holdout_mse: Vec<f64>,
    pub epoch_s: f64,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub phase1_epochs: usize,
    pub phase2_epochs: usize,
    pub holdout_mse: Vec<f64>,
    pub elites: Vec<usize>,
    pub elite_holdout_mse: f64,
    pub train_rows: usize,
    pub holdout_rows: usize,
}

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
}

struct Split {
    train: Vec<usize>,
    holdout: Vec<usize>,
}

fn gather(src: &[f32], dim: usize, rows: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows.len() * dim);
    for &r in rows {
        out.extend_from_slice(&src[r * dim..(r + 1) * dim]);
    }
    out
}

/// Holdout MSE of every member (mean over rows and outputs of (μ − t)²).
pub fn holdout_mse(model: &GaussianEnsemble, x_norm: &[f32], t: &[f32], rows: usize) -> Vec<f64> {
    let d = model.out_dim();
    let y = model.net.predict(x_norm, true, rows, 4096);
    (0..model.cfg.members)
        .map(|e| {
            let mut s = 0.0f64;
            for r in 0..rows {
                let yr = &y[(e * rows + r) * 2 * d..(e * rows + r) * 2 * d + d];
                for j in 0..d {
                    s += ((yr[j] - t[r * d + j]) as f64).powi(2);
                }
            }
            s / (rows * d).max(1) as f64
        })
        .collect()
}

/// Trains an ensemble on `data`. `on_epoch` sees every epoch's metrics.
pub fn train_ensemble(
    data: &TrainData,
    cfg: &ModelConfig,
    domain_names: BTreeMap<i32, String>,
    on_epoch: &mut dyn FnMut(&EpochMetrics),
) -> Result<(GaussianEnsemble, TrainSummary), TrainError> {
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
    let (din, dout, e_n, bs) = (
        data.in_dim(),
        data.out_dim(),
        cfg.ensemble.members,
        tc.batch_size,
    );

    // Split and standardise.
    let mut perm: Vec<usize> = (0..n).collect();
    rng.shuffle(&mut perm);
    let n_hold = ((n as f64 * tc.holdout_ratio) as usize)
        .min(tc.max_holdout)
        .min(n - 1);
    let split = Split {
        holdout: perm[..n_hold].to_vec(),
        train: perm[n_hold..].to_vec(),
    };
    let x_train_raw = gather(&data.inputs, din, &split.train);
    model.norm = Normalizer::fit(&x_train_raw, din);
    let mut x_all = data.inputs.clone();
    model.norm.apply(&mut x_all);
    let x_hold = gather(&x_all, din, &split.holdout);
    let t_hold = gather(&data.targets, dout, &split.holdout);
    let n_train = split.train.len();

    // Bootstrap resample per member (positions into split.train).
    let mut boot: Vec<Vec<usize>> = (0..e_n)
        .map(|_| {
            (0..n_train)
                .map(|_| split.train[rng.below(n_train)])
                .collect()
        })
        .collect();
    let domain_ids: Vec<i32> = {
        let mut v = data.domains.clone();
        v.sort_unstable();
        v.dedup();
        v
    };

    let mut opt_net = Adam::new(model.net.params.len(), tc.lr);
    let mut opt_bounds = Adam::new(2 * dout, tc.lr);
    let mut grads = EnsembleGrads::default();
    let mut cache = Cache::default();
    let mut keep = RowCache::default();
    let mut q_dro: BTreeMap<i32, f64> = BTreeMap::new();
    let n_batches = n_train.div_ceil(bs);
    let two_phase = cfg.rex.objective != Objective::Erm;

    let mut best_mse = vec![1e10f64; e_n];
    let mut best = model.net.clone();
    let mut stale = 0usize;
    let mut phase: u8 = 1;
    let mut epoch = 0usize;
    let mut phase1_epochs = 0usize;
    let mut phase2_target = 0usize;
    let mut phase2_done = 0usize;

    loop {
        let t0 = Instant::now();
        // Strength of the phase-2 penalty this epoch (linear warm-up).
        let ramp = if cfg.rex.penalty_warmup_epochs == 0 {
            1.0
        } else {
            ((phase2_done + 1) as f64 / cfg.rex.penalty_warmup_epochs as f64).min(1.0)
        };
        let (obj, strength, tau) = match phase {
            1 if two_phase => (Objective::Vrex, 0.0, 1.0),
            1 => (Objective::Erm, 0.0, 1.0),
            _ => (
                cfg.rex.objective,
                match cfg.rex.objective {
                    Objective::Vrex => cfg.rex.beta * ramp,
                    _ => ramp,
                },
                cfg.rex.tau,
            ),
        };
        for b in boot.iter_mut() {
            rng.shuffle(b);
        }
        let strata: Option<Vec<BTreeMap<i32, Vec<usize>>>> =
            if cfg.rex.stratified && domain_ids.len() > 1 {
                Some(
                    boot.iter()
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
            phase,
            epoch,
            strength,
            ..Default::default()
        };
        let mut risk_sums: BTreeMap<i32, (f64, usize)> = BTreeMap::new();
        for bi in 0..n_batches {
            // Rows of this minibatch for every member.
            let rows: Vec<Vec<usize>> = match &strata {
                None => boot
                    .iter()
                    .map(|r| r[bi * bs..((bi + 1) * bs).min(n_train)].to_vec())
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
            };
            let b = rows[0].len();
            let mut x = Vec::with_capacity(e_n * b * din);
            let mut t = Vec::with_capacity(e_n * b * dout);
            for r in &rows {
                debug_assert_eq!(r.len(), b);
                x.extend(
                    r.iter()
                        .flat_map(|&i| x_all[i * din..(i + 1) * din].iter().copied()),
                );
                t.extend(
                    r.iter()
                        .flat_map(|&i| data.targets[i * dout..(i + 1) * dout].iter().copied()),
                );
            }
            let ell = model.forward_rows(&x, &t, b, &mut cache, &mut keep);

            // Per-member, per-domain means; R_e sums them over members.
            let mut sums: Vec<BTreeMap<i32, (f64, usize)>> = vec![BTreeMap::new(); e_n];
            for (e, r) in rows.iter().enumerate() {
                for (i, &row) in r.iter().enumerate() {
                    let s = sums[e].entry(data.domains[row]).or_insert((0.0, 0));
                    s.0 += ell[e * b + i] as f64;
                    s.1 += 1;
                }
            }
            let mut risks: BTreeMap<i32, f64> = BTreeMap::new();
            for s in &sums {
                for (&d, &(v, c)) in s {
                    *risks.entry(d).or_insert(0.0) += v / c as f64;
                }
            }
            let (obj_loss, weights): (f64, BTreeMap<i32, f64>) = match obj {
                Objective::Erm => {
                    let total = ell.iter().map(|&x| x as f64).sum::<f64>() / b as f64;
                    (total, BTreeMap::new())
                }
                Objective::Vrex => vrex(&risks, strength),
                Objective::Mmrex => {
                    // Ramp from plain Σ R_e (λ_min = 1/M) to the configured λ_min.
                    let mm = risks.len() as f64;
                    let lam = 1.0 / mm + strength * (cfg.rex.lambda_min - 1.0 / mm);
                    mmrex(&risks, lam)
                }
                Objective::Groupdro => group_dro(&risks, &mut q_dro, cfg.rex.eta * strength),
            };
            let mut row_w = vec![0.0f32; e_n * b];
            for (e, r) in rows.iter().enumerate() {
                for (i, &row) in r.iter().enumerate() {
                    row_w[e * b + i] = match obj {
                        Objective::Erm => (tau / b as f64) as f32,
                        _ => {
                            let d = data.domains[row];
                            (tau * weights[&d] / sums[e][&d].1 as f64) as f32
                        }
                    };
                }
            }
            model.zero_grads(&mut grads);
            model.backward_rows(&mut cache, &keep, &row_w, &mut grads);
            let decay = model.decay(Some(&mut grads.net), tau as f32);
            let bound = model.bound_term();
            let c = model.cfg.logvar_bound_coef * tau as f32;
            grads.max_logvar.iter_mut().for_each(|g| *g += c);
            grads.min_logvar.iter_mut().for_each(|g| *g -= c);
            let loss = tau * (obj_loss + decay + bound);
            if !loss.is_finite() {
                return Err(TrainError::Diverged {
                    phase,
                    epoch,
                    reason: format!("non-finite loss {loss} at minibatch {bi}"),
                });
            }
            opt_net.update(&mut model.net.params, &grads.net);
            let mut bounds: Vec<f32> = model
                .max_logvar
                .iter()
                .chain(&model.min_logvar)
                .copied()
                .collect();
            let gb: Vec<f32> = grads
                .max_logvar
                .iter()
                .chain(&grads.min_logvar)
                .copied()
                .collect();
            opt_bounds.update(&mut bounds, &gb);
            model.max_logvar.copy_from_slice(&bounds[..dout]);
            model.min_logvar.copy_from_slice(&bounds[dout..]);

            let (_, var) = mean_var(&risks);
            m.loss += loss / n_batches as f64;
            m.sum_risks += risks.values().sum::<f64>() / n_batches as f64;
            m.var_risks += var / n_batches as f64;
            m.decay += decay / n_batches as f64;
            m.bound += bound / n_batches as f64;
            for (d, r) in risks {
                let s = risk_sums.entry(d).or_insert((0.0, 0));
                s.0 += r;
                s.1 += 1;
            }
        }
        m.risks = risk_sums
            .into_iter()
            .map(|(d, (s, c))| (d, s / c as f64))
            .collect();
        m.holdout_mse = holdout_mse(&model, &x_hold, &t_hold, split.holdout.len());
        if m.holdout_mse.iter().any(|x| !x.is_finite()) {
            return Err(TrainError::Diverged {
                phase,
                epoch,
                reason: "non-finite holdout MSE".into(),
            });
        }
        m.epoch_s = t0.elapsed().as_secs_f64();
        on_epoch(&m);
        epoch += 1;

        if phase == 1 {
            let mut improved = false;
            for e in 0..e_n {
                let cur = m.holdout_mse[e];
                if (best_mse[e] - cur) / best_mse[e] > tc.improvement {
                    best_mse[e] = cur;
                    best.copy_member_from(&model.net, e);
                    improved = true;
                }
            }
            stale = if improved { 0 } else { stale + 1 };
            let capped = tc.max_epochs > 0 && epoch >= tc.max_epochs;
            if stale >= tc.patience || capped {
                // Every member back to its best epoch.
                model.net = best.clone();
                phase1_epochs = epoch;
                if !two_phase {
                    break;
                }
                phase2_target =
                    (cfg.rex.rex_epochs_multiplier * phase1_epochs as f64).round() as usize;
                if phase2_target == 0 {
                    break;
                }
                phase = 2;
                if cfg.rex.reset_optimizer {
                    opt_net = Adam::new(model.net.params.len(), tc.lr);
                    opt_bounds = Adam::new(2 * dout, tc.lr);
                }
            }
        } else {
            phase2_done += 1;
            if phase2_done >= phase2_target {
                break;
            }
        }
    }

    let mse = holdout_mse(&model, &x_hold, &t_hold, split.holdout.len());
    let mut order: Vec<usize> = (0..e_n).collect();
    order.sort_by(|&a, &b| mse[a].total_cmp(&mse[b]));
    model.elites = order[..cfg.ensemble.elites].to_vec();
    model.elites.sort_unstable();
    model.holdout_mse = mse.clone();
    let elite_mse = model.elites.iter().map(|&e| mse[e]).sum::<f64>() / model.elites.len() as f64;
    Ok((
        model.clone(),
        TrainSummary {
            phase1_epochs,
            phase2_epochs: phase2_done,
            holdout_mse: mse,
            elites: model.elites.clone(),
            elite_holdout_mse: elite_mse,
            train_rows: n_train,
            holdout_rows: split.holdout.len(),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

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
            let dom = (i % 2) as i32;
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
}
