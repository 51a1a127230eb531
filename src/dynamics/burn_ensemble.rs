//! The dynamics ensemble as a burn module (`--features burn`), differentiated by burn's
//! autodiff instead of the hand-written backward pass of [`GaussianEnsemble`].
//!
//! In: a [`GaussianEnsemble`] (its weights are copied in, so both backends share one model.h5
//! and a model trained with either evaluates with the other), per-member minibatches
//! `[E, B, in]`, targets `[E, B, d]`, each row's domain. Out: means and bounded log-variances,
//! every loss term of the MOPO/V-REx objective, and ∂loss/∂parameter in the native flat
//! layout ([`EnsembleGrads`]), which the trainer's Adam applies. The optimiser, bootstrap,
//! checkpoints and model selection stay the trainer's own, so a run's state does not depend
//! on the backend beyond float rounding.
//!
//! The math is the module doc of [`super::ensemble`]: ℓ = mean_d [(μ − t)² e^{−lv} + lv],
//! lv = min + softplus(max − softplus(max − raw) − min); V-REx per member
//! L_m = Σ_e R_e^m + β·Var_e R_e^m over the domains in m's batch; decay Σ_l c_l·½‖W_l‖²; bound
//! penalty coef·(Σ max − Σ min); total τ·(Σ_m L_m + decay + bound).
use std::collections::BTreeMap;

use burn::module::{Module, Param};
use burn::tensor::activation::{silu, softplus};
use burn::tensor::{Device, Gradients, Tensor, TensorData};

use super::ensemble::{EnsembleGrads, GaussianEnsemble};
use super::minibatch::Batch;
use super::objective::{EpochPlan, Objective, RexConfig, batch_objective};

/// The CPU device training uses: Flex with autodiff (burn 0.22's recommended CPU backend,
/// single-threaded without rayon).
pub(crate) fn train_device() -> Device {
    base_device().autodiff()
}

/// The device inference uses: the same, without autodiff.
pub fn infer_device() -> Device {
    base_device()
}

/// burn's device: Flex on the CPU by default; `MOPO_REX_BURN_DEVICE=wgpu` picks a GPU in a
/// binary built with `--features burn-wgpu`.
fn base_device() -> Device {
    match crate::nn::backend::burn_device() {
        crate::nn::backend::BurnDevice::Flex => Device::flex(),
        #[cfg(feature = "burn-wgpu")]
        crate::nn::backend::BurnDevice::Wgpu => Device::wgpu(Default::default()),
        #[allow(unreachable_patterns)]
        other => panic!("{}", crate::nn::backend::DeviceUnavailable(other)),
    }
}

/// Layer l is h ↦ h·W_l + b_l for every member at once, swish after all but the last.
#[derive(Module, Debug)]
pub struct BurnEnsemble {
    /// `[E, in_l, out_l]`, member-major exactly as the native flat vector.
    weights: Vec<Param<Tensor<3>>>,
    /// `[E, 1, out_l]` (broadcast over rows).
    biases: Vec<Param<Tensor<3>>>,
    /// `[d]`
    max_logvar: Param<Tensor<1>>,
    /// `[d]`
    min_logvar: Param<Tensor<1>>,
}

/// Every loss term of one minibatch, as f64 for comparison with the native backend.
#[derive(Clone, Debug, Default)]
pub struct BurnLosses {
    /// ℓ per (member, row), `[E, B]`.
    pub ell: Vec<f32>,
    /// Each member's objective L_m (before τ).
    pub per_member: Vec<f64>,
    /// Σ_m L_m.
    pub objective: f64,
    pub decay: f64,
    pub bound: f64,
    /// τ·(objective + decay + bound).
    pub total: f64,
    /// Each member's risks R_e^m.
    pub risks: Vec<BTreeMap<i32, f64>>,
}

pub(crate) fn tensor<const D: usize>(v: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), device)
}

pub(crate) fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("burn tensors here are f32")
}

fn scalar(t: Tensor<1>) -> f64 {
    values(t)[0] as f64
}

impl BurnEnsemble {
    /// The native model's parameters on `device` (use [`train_device`] to differentiate).
    pub fn from_native(m: &GaussianEnsemble, device: &Device) -> BurnEnsemble {
        let net = &m.net;
        let e = net.members;
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for l in 0..net.n_layers() {
            let (i, o) = (net.sizes[l], net.sizes[l + 1]);
            let w = tensor(&net.params[net.weight_range(l)], [e, i, o], device);
            let b = tensor(&net.params[net.bias_range(l)], [e, 1, o], device);
            weights.push(Param::from_tensor(w));
            biases.push(Param::from_tensor(b));
        }
        let d = m.out_dim();
        BurnEnsemble {
            weights,
            biases,
            max_logvar: Param::from_tensor(tensor(&m.max_logvar, [d], device)),
            min_logvar: Param::from_tensor(tensor(&m.min_logvar, [d], device)),
        }
    }

    /// Writes this module's parameters into `m` (same architecture): the inverse of
    /// [`from_native`](Self::from_native).
    pub fn write_native(&self, m: &mut GaussianEnsemble) {
        for l in 0..self.weights.len() {
            let w = values(self.weights[l].val());
            let b = values(self.biases[l].val());
            let (wr, br) = (m.net.weight_range(l), m.net.bias_range(l));
            m.net.params[wr].copy_from_slice(&w);
            m.net.params[br].copy_from_slice(&b);
        }
        m.max_logvar = values(self.max_logvar.val());
        m.min_logvar = values(self.min_logvar.val());
    }

    /// Means and bounded log-variances, each `[E, B, d]`, of standardised per-member inputs
    /// `x` `[E, B, in]`.
    pub fn forward(&self, x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let last = self.weights.len() - 1;
        let mut h = x;
        for (l, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            h = h.matmul(w.val()) + b.val();
            if l < last {
                h = silu(h);
            }
        }
        let [_, _, two_d] = h.dims();
        let d = two_d / 2;
        let mean = h.clone().narrow(2, 0, d);
        let raw = h.narrow(2, d, d);
        let max = self.max_logvar.val().reshape([1, 1, d]);
        let min = self.min_logvar.val().reshape([1, 1, d]);
        let lv1 = max.clone() - softplus(max - raw, 1.0);
        let lv = min.clone() + softplus(lv1 - min, 1.0);
        (mean, lv)
    }

    /// ℓ per (member, row), `[E, B]`.
    pub fn row_losses(&self, x: Tensor<3>, t: Tensor<3>) -> Tensor<2> {
        let (mean, lv) = self.forward(x);
        let [e, b, _] = mean.dims();
        let nll = (mean - t).square() * lv.clone().neg().exp() + lv;
        nll.mean_dim(2).reshape([e, b])
    }

    /// Σ_l c_l·½‖W_l‖² over all members, `[1]`.
    pub fn decay(&self, coefs: &[f32]) -> Tensor<1> {
        self.weights
            .iter()
            .zip(coefs)
            .map(|(w, &c)| w.val().square().sum().mul_scalar(0.5 * c))
            .reduce(|a, b| a + b)
            .expect("at least one layer")
    }

    /// coef·(Σ max_logvar − Σ min_logvar), `[1]`.
    pub fn bound_term(&self, coef: f32) -> Tensor<1> {
        (self.max_logvar.val().sum() - self.min_logvar.val().sum()).mul_scalar(coef)
    }

    /// Every member's objective, `[E]`, from ℓ `[E, B]` and each row's domain. ERM: the mean ℓ
    /// of the member's rows. V-REx: Σ_e R_e + β·Var_e R_e with R_e the mean ℓ of domain e's
    /// rows in the member's batch and the population variance over the domains present there.
    pub fn member_objectives(
        ell: Tensor<2>,
        row_domains: &[Vec<i32>],
        objective: Objective,
        beta: f64,
    ) -> Tensor<1> {
        let [e_n, b] = ell.dims();
        let device = ell.device();
        if objective == Objective::Erm {
            return ell.mean_dim(1).reshape([e_n]);
        }
        let ids: Vec<i32> = {
            let mut v: Vec<i32> = row_domains.iter().flatten().copied().collect();
            v.sort_unstable();
            v.dedup();
            v
        };
        let k_n = ids.len();
        // pick[e, i, k] = 1/count(e, k) when row i of member e is in domain k, so that
        // ℓ·pick sums to each domain's mean.
        let mut pick = vec![0.0f32; e_n * b * k_n];
        let mut present = vec![0.0f32; e_n * k_n];
        let mut m_e = vec![0.0f32; e_n];
        for (e, doms) in row_domains.iter().enumerate() {
            let mut counts = vec![0usize; k_n];
            let col: Vec<usize> = doms
                .iter()
                .map(|d| ids.binary_search(d).expect("listed domain"))
                .collect();
            col.iter().for_each(|&k| counts[k] += 1);
            for (i, &k) in col.iter().enumerate() {
                pick[(e * b + i) * k_n + k] = 1.0 / counts[k] as f32;
            }
            for k in 0..k_n {
                present[e * k_n + k] = (counts[k] > 0) as u8 as f32;
            }
            m_e[e] = counts.iter().filter(|&&c| c > 0).count() as f32;
        }
        let pick = tensor(&pick, [e_n, b, k_n], &device);
        let present = tensor(&present, [e_n, k_n], &device);
        let inv_m = tensor(
            &m_e.iter().map(|m| 1.0 / m).collect::<Vec<_>>(),
            [e_n, 1],
            &device,
        );
        let risks = (ell.reshape([e_n, b, 1]) * pick)
            .sum_dim(1)
            .reshape([e_n, k_n]);
        let sum = risks.clone().sum_dim(1); // [E, 1]; absent domains are 0
        let mean = sum.clone() * inv_m.clone();
        let var = ((risks - mean).square() * present).sum_dim(1) * inv_m;
        (sum + var.mul_scalar(beta)).reshape([e_n])
    }

    /// Loss terms and gradients of one minibatch under `plan`, as the trainer's native step
    /// computes them. MM-REx and Group DRO differentiate the surrogate Σ w·ℓ with the native
    /// per-row weights w = ∂loss/∂ℓ (a max's subgradient and Group DRO's q held constant have
    /// no smooth form to write twice); ERM and V-REx go through autodiff end to end.
    pub fn minibatch(
        &self,
        model: &GaussianEnsemble,
        batch: Batch,
        plan: EpochPlan,
        rex: &RexConfig,
        q_dro: &mut [BTreeMap<i32, f64>],
    ) -> (BurnLosses, EnsembleGrads) {
        let Batch {
            x,
            t,
            b: batch,
            row_domains,
        } = batch;
        let device = self.max_logvar.val().device();
        let (e_n, din, d) = (model.cfg.members, model.in_dim(), model.out_dim());
        let xt = tensor(x, [e_n, batch, din], &device);
        let tt = tensor(t, [e_n, batch, d], &device);
        let ell = self.row_losses(xt, tt);
        let ell_v = values(ell.clone());
        // The native objective on burn's ℓ: risks for the metrics, and the row weights of the
        // surrogate objectives.
        let (native_obj, row_w, risks) = batch_objective(&ell_v, row_domains, plan, rex, q_dro);
        let (per_member, objective) = match plan.objective {
            Objective::Erm | Objective::Vrex | Objective::Auto => {
                let pm = Self::member_objectives(ell, row_domains, plan.objective, plan.strength);
                let obj = pm.clone().sum();
                (pm, obj)
            }
            Objective::Mmrex | Objective::Groupdro => {
                let w = tensor(&row_w, [e_n, batch], &device).div_scalar(plan.tau);
                let pm = (ell * w).sum_dim(1).reshape([e_n]);
                (pm, tensor(&[native_obj as f32], [1], &device))
            }
        };
        let decay = self.decay(&model.cfg.weight_decay);
        let bound = self.bound_term(model.cfg.logvar_bound_coef);
        let total = (objective.clone() + decay.clone() + bound.clone()).mul_scalar(plan.tau);
        // The surrogate's value is not the objective's; its gradient is.
        let to_diff = match plan.objective {
            Objective::Mmrex | Objective::Groupdro => {
                (per_member.clone().sum() + decay.clone() + bound.clone()).mul_scalar(plan.tau)
            }
            _ => total.clone(),
        };
        let grads = to_diff.backward();
        let losses = BurnLosses {
            ell: ell_v,
            per_member: values(per_member).into_iter().map(f64::from).collect(),
            objective: scalar(objective),
            decay: scalar(decay),
            bound: scalar(bound),
            total: scalar(total),
            risks,
        };
        (losses, self.grads(&grads))
    }

    /// ∂/∂parameter from `grads`, in the native flat layout (zeros where a parameter got none).
    pub fn grads(&self, grads: &Gradients) -> EnsembleGrads {
        let get = |p: &Tensor<3>| p.grad(grads).map(values);
        let mut net = Vec::new();
        for (w, b) in self.weights.iter().zip(&self.biases) {
            let (wv, bv) = (w.val(), b.val());
            let (wn, bn) = (wv.shape().num_elements(), bv.shape().num_elements());
            net.extend(get(&wv).unwrap_or_else(|| vec![0.0; wn]));
            net.extend(get(&bv).unwrap_or_else(|| vec![0.0; bn]));
        }
        let bound = |p: &Param<Tensor<1>>| {
            let v = p.val();
            let n = v.shape().num_elements();
            v.grad(grads).map(values).unwrap_or_else(|| vec![0.0; n])
        };
        EnsembleGrads {
            net,
            max_logvar: bound(&self.max_logvar),
            min_logvar: bound(&self.min_logvar),
        }
    }

    /// Per-member mean and log-variance for raw `obs`, `act` (`[B, ·]`), `[E, B, d]` each:
    /// [`GaussianEnsemble::predict`] on burn. `chunk` rows at a time bound the activations.
    pub fn predict(
        &self,
        model: &GaussianEnsemble,
        obs: &[f32],
        act: &[f32],
        batch: usize,
        chunk: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let device = self.max_logvar.val().device();
        let (e_n, din, d) = (model.cfg.members, model.in_dim(), model.out_dim());
        let x = model.inputs(obs, act, batch);
        let mut mean = vec![0.0f32; e_n * batch * d];
        let mut logvar = vec![0.0f32; e_n * batch * d];
        let mut start = 0;
        while start < batch {
            let n = chunk.min(batch - start);
            let xs = tensor(&x[start * din..(start + n) * din], [1, n, din], &device);
            let (m, lv) = self.forward(xs.expand([e_n as i64, -1, -1]));
            let (m, lv) = (values(m), values(lv));
            for e in 0..e_n {
                let dst = (e * batch + start) * d..(e * batch + start + n) * d;
                mean[dst.clone()].copy_from_slice(&m[e * n * d..(e + 1) * n * d]);
                logvar[dst].copy_from_slice(&lv[e * n * d..(e + 1) * n * d]);
            }
            start += n;
        }
        (mean, logvar)
    }
}

/// burn's autodiff as the oracle of the hand-written backward pass: same weights and batch,
/// both backends, every output, loss term and gradient compared.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::ensemble::EnsembleConfig;
    use crate::dynamics::objective::vrex;
    use crate::dynamics::trainer::{
        ModelConfig, NativeScratch, TrainData, Trainer, native_minibatch,
    };
    use crate::rng::Rng;

    /// f32 tolerance of one value against the native one: |a − b| ≤ REL·(|b| + scale), where
    /// `scale` is the largest |b| of the tensor it belongs to (so entries near zero are held to
    /// the tensor's own precision, not to 0). Measured worst on this machine: 6e-7 (∂/∂min_logvar
    /// under V-REx β = 10); 1e-5 leaves room for another CPU's summation order.
    const REL: f64 = 1e-5;

    fn close(what: &str, got: &[f32], want: &[f32]) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        let scale = want.iter().fold(0.0f64, |m, &w| m.max((w as f64).abs()));
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let err = (g as f64 - w as f64).abs();
            assert!(
                err <= REL * ((w as f64).abs() + scale),
                "{what}[{i}]: burn {g} vs native {w} (scale {scale})"
            );
        }
    }

    fn close64(what: &str, got: f64, want: f64) {
        assert!(
            (got - want).abs() <= REL * want.abs().max(1e-3),
            "{what}: burn {got} vs native {want}"
        );
    }

    /// 3 members, 3 domains, two hidden layers, every loss coefficient non-zero, and trained
    /// bounds (max/min moved off their initial values so their gradients are not trivial).
    fn model() -> GaussianEnsemble {
        let cfg = EnsembleConfig {
            members: 3,
            elites: 2,
            hidden: vec![16, 12],
            weight_decay: vec![2.5e-3, 5e-3, 1e-2],
            max_logvar_init: 0.5,
            min_logvar_init: -3.0,
            logvar_bound_coef: 0.05,
        };
        let mut m = GaussianEnsemble::new(cfg, 4, 2, &mut Rng::new(3));
        let mut rng = Rng::new(4);
        for b in m.net.params.iter_mut() {
            *b += 0.05 * rng.normal() as f32;
        }
        for (i, v) in m.max_logvar.iter_mut().enumerate() {
            *v = -0.2 + 0.1 * i as f32;
        }
        for (i, v) in m.min_logvar.iter_mut().enumerate() {
            *v = -2.0 - 0.3 * i as f32;
        }
        m
    }

    /// `[E, B, in]`, `[E, B, d]` and row domains (member 2 never sees domain 7, so members'
    /// domain counts differ).
    fn batch(m: &GaussianEnsemble, b: usize) -> (Vec<f32>, Vec<f32>, Vec<Vec<i32>>) {
        let mut rng = Rng::new(5);
        let e = m.cfg.members;
        let x = (0..e * b * m.in_dim())
            .map(|_| rng.normal() as f32)
            .collect();
        let t = (0..e * b * m.out_dim())
            .map(|_| 0.7 * rng.normal() as f32)
            .collect();
        let doms = (0..e)
            .map(|k| {
                (0..b)
                    .map(|i| {
                        if k == 2 {
                            [1, 3][i % 2]
                        } else {
                            [1, 3, 7][i % 3]
                        }
                    })
                    .collect()
            })
            .collect();
        (x, t, doms)
    }

    fn plans() -> Vec<(EpochPlan, RexConfig)> {
        let plan = |objective, strength, tau| EpochPlan {
            phase: 2,
            objective,
            strength,
            tau,
        };
        let rex = RexConfig::default();
        vec![
            (plan(Objective::Erm, 0.0, 1.0), rex.clone()),
            (plan(Objective::Vrex, 0.0, 1.0), rex.clone()),
            (plan(Objective::Vrex, 10.0, 0.5), rex.clone()),
            (plan(Objective::Mmrex, 1.0, 0.5), rex.clone()),
            (plan(Objective::Groupdro, 1.0, 1.0), rex),
        ]
    }

    #[test]
    fn weights_map_to_burn_and_back_exactly() {
        let m = model();
        let mut back = m.clone();
        back.net.params.iter_mut().for_each(|p| *p = f32::NAN);
        BurnEnsemble::from_native(&m, &infer_device()).write_native(&mut back);
        assert_eq!(back, m);
    }

    #[test]
    fn forward_outputs_agree() {
        let m = model();
        let b = 37;
        let mut rng = Rng::new(6);
        let obs: Vec<f32> = (0..b * 4).map(|_| rng.normal() as f32).collect();
        let act: Vec<f32> = (0..b * 2)
            .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
            .collect();
        let (mn, lvn) = m.predict(&obs, &act, b);
        let be = BurnEnsemble::from_native(&m, &infer_device());
        // A chunk that does not divide the batch exercises the stitching.
        let (mb, lvb) = be.predict(&m, &obs, &act, b, 16);
        close("mean", &mb, &mn);
        close("logvar", &lvb, &lvn);
    }

    #[test]
    fn every_loss_term_and_gradient_agrees() {
        let m = model();
        let b = 24;
        let (x, t, doms) = batch(&m, b);
        for (plan, rex) in plans() {
            let what = format!("{:?} β={} τ={}", plan.objective, plan.strength, plan.tau);
            let mut q_n = vec![BTreeMap::new(); m.cfg.members];
            let mut q_b = q_n.clone();
            let mut g_n = EnsembleGrads::default();
            let rows = Batch {
                x: &x,
                t: &t,
                b,
                row_domains: &doms,
            };
            let mut scratch = NativeScratch::default();
            let n = native_minibatch(&m, rows, plan, &rex, &mut q_n, &mut scratch, &mut g_n);
            let be = BurnEnsemble::from_native(&m, &train_device());
            let (l, g_b) = be.minibatch(&m, rows, plan, &rex, &mut q_b);

            let (obj_n, decay_n, bound_n, risks_n) = (n.objective, n.decay, n.bound, n.risks);
            let mut keep = Default::default();
            let ell_n = m.forward_rows(&x, &t, b, &mut Default::default(), &mut keep);
            close(&format!("{what}: ℓ"), &l.ell, &ell_n);
            if plan.objective == Objective::Vrex {
                for (e, r) in risks_n.iter().enumerate() {
                    let want = vrex(r, plan.strength).0;
                    close64(
                        &format!("{what}: V-REx of member {e}"),
                        l.per_member[e],
                        want,
                    );
                }
            }
            close64(&format!("{what}: objective"), l.objective, obj_n);
            close64(&format!("{what}: decay"), l.decay, decay_n);
            close64(&format!("{what}: bound"), l.bound, bound_n);
            let total_n = plan.tau * (obj_n + decay_n + bound_n);
            close64(&format!("{what}: total"), l.total, total_n);
            for l_ in 0..m.net.n_layers() {
                for r in [m.net.weight_range(l_), m.net.bias_range(l_)] {
                    close(
                        &format!("{what}: ∂/∂params[{r:?}]"),
                        &g_b.net[r.clone()],
                        &g_n.net[r],
                    );
                }
            }
            close(
                &format!("{what}: ∂/∂max_logvar"),
                &g_b.max_logvar,
                &g_n.max_logvar,
            );
            close(
                &format!("{what}: ∂/∂min_logvar"),
                &g_b.min_logvar,
                &g_n.min_logvar,
            );
        }
    }

    /// Two domains of a noisy linear system, for whole-epoch training.
    fn data(n: usize) -> TrainData {
        let mut rng = Rng::new(8);
        let (o, a) = (3, 2);
        let mut d = TrainData {
            obs_dim: o,
            act_dim: a,
            ..Default::default()
        };
        for i in 0..n {
            let dom = (i % 2) as i32;
            let x: Vec<f32> = (0..o + a).map(|_| rng.normal() as f32).collect();
            for j in 0..=o {
                let s = 0.3 * x[j % (o + a)] - 0.2 * x[(j + 1) % (o + a)];
                let noise = (0.05 + 0.1 * dom as f32) * rng.normal() as f32;
                d.targets.push(s + dom as f32 * 0.3 + noise);
            }
            d.inputs.extend(x);
            d.domains.push(dom);
        }
        d
    }

    /// Largest |burn − native| over the parameters after training, relative to the largest
    /// |native| parameter. Measured: 3e-6 after 8 Adam steps (rounding differences that Adam's
    /// normalisation turns into step-sized ones where a gradient is near 0).
    const EPOCH_REL: f64 = 1e-4;

    #[test]
    fn one_epoch_of_training_agrees() {
        let d = data(600);
        let mut cfg = ModelConfig::default();
        cfg.ensemble.hidden = vec![32, 32];
        cfg.ensemble.weight_decay = vec![2.5e-5, 5e-5, 1e-4];
        cfg.train.batch_size = 64;
        cfg.rex.beta = 5.0;
        let names: BTreeMap<i32, String> = [(0, "a".into()), (1, "b".into())].into();
        let run = |backend, phase2: bool| {
            let mut c = cfg.clone();
            c.train.backend = backend;
            let mut tr = Trainer::new(&d, &c, names.clone()).unwrap();
            let mut plan = tr.plan();
            if phase2 {
                // The V-REx phase's plan from the same start: β = 5 on both backends.
                plan.phase = 2;
                plan.strength = c.rex.beta;
            }
            let m = tr.train_epoch(plan).unwrap();
            (tr.model.clone(), m)
        };
        for phase2 in [false, true] {
            let (mn, metn) = run(crate::nn::backend::Backend::Native, phase2);
            let (mb, metb) = run(crate::nn::backend::Backend::Burn, phase2);
            let scale = mn.net.params.iter().fold(0.0f32, |a, p| a.max(p.abs())) as f64;
            let worst = mn
                .net
                .params
                .iter()
                .zip(&mb.net.params)
                .chain(mn.max_logvar.iter().zip(&mb.max_logvar))
                .chain(mn.min_logvar.iter().zip(&mb.min_logvar))
                .map(|(a, b)| (a - b).abs() as f64)
                .fold(0.0, f64::max);
            assert!(
                worst <= EPOCH_REL * scale,
                "phase2 {phase2}: max |Δparam| {worst} vs scale {scale}"
            );
            close64("epoch loss", metb.loss, metn.loss);
            close64("epoch Var risks", metb.var_risks, metn.var_risks.max(1e-9));
        }
    }
}
