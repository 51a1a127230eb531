//! Dynamics accuracy on evaluation sets.
//!
//! For every row the target is t = (Δobs, reward) (18 values). **MSE** is the mean over rows and
//! the 18 outputs of (μ̄ − t)², μ̄ the mean prediction of the elites. **Log-likelihood** is, per
//! row, Σ over the 18 outputs of log N(t; μ_e, σ_e²) (constant included), averaged over the
//! elites and the rows. **Mean variance** is the mean of σ_e² over elites, rows and outputs.
//! A set is in-distribution (ID) when every demonstrator in it is among the model's training
//! domains (compared by name); otherwise it is out-of-distribution (OOD).
use crate::data::Dataset;
use crate::dynamics::GaussianEnsemble;

const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SetScore {
    pub model: String,
    pub set: String,
    pub in_distribution: bool,
    pub rows: usize,
    pub mse: f64,
    pub log_likelihood: f64,
    pub mean_variance: f64,
}

/// One model's row of the study's tables 5.1/5.2.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelSummary {
    pub model: String,
    pub id_mse: f64,
    pub ood_mse_avg: f64,
    pub ood_mse_worst: f64,
    pub id_ll: f64,
    pub ood_ll_avg: f64,
    pub ood_ll_worst: f64,
}

impl ModelSummary {
    pub const HEADERS: [&'static str; 6] = [
        "ID MSE",
        "OOD MSE (avg)",
        "OOD MSE (worst)",
        "ID log-lik",
        "OOD log-lik (avg)",
        "OOD log-lik (worst)",
    ];

    pub fn cells(&self) -> Vec<String> {
        use super::table::num;
        [
            self.id_mse,
            self.ood_mse_avg,
            self.ood_mse_worst,
            self.id_ll,
            self.ood_ll_avg,
            self.ood_ll_worst,
        ]
        .into_iter()
        .map(num)
        .collect()
    }
}

/// Per model (in first-seen order): ID average, OOD average and OOD worst (max MSE, min
/// log-likelihood) over its evaluation sets; NaN where a split has no set.
pub fn summarize(scores: &[SetScore]) -> Vec<ModelSummary> {
    let mut names: Vec<&str> = Vec::new();
    for s in scores {
        if !names.contains(&s.model.as_str()) {
            names.push(&s.model);
        }
    }
    names
        .into_iter()
        .map(|m| {
            let of = |id: bool, f: fn(&SetScore) -> f64| -> Vec<f64> {
                scores
                    .iter()
                    .filter(|s| s.model == m && s.in_distribution == id)
                    .map(f)
                    .collect()
            };
            let avg = |v: Vec<f64>| {
                if v.is_empty() {
                    f64::NAN
                } else {
                    v.iter().sum::<f64>() / v.len() as f64
                }
            };
            ModelSummary {
                model: m.to_string(),
                id_mse: avg(of(true, |s| s.mse)),
                ood_mse_avg: avg(of(false, |s| s.mse)),
                ood_mse_worst: of(false, |s| s.mse).into_iter().fold(f64::NAN, f64::max),
                id_ll: avg(of(true, |s| s.log_likelihood)),
                ood_ll_avg: avg(of(false, |s| s.log_likelihood)),
                ood_ll_worst: of(false, |s| s.log_likelihood)
                    .into_iter()
                    .fold(f64::NAN, f64::min),
            }
        })
        .collect()
}

/// Whether all of `ds`'s demonstrators are among the model's training domains.
pub fn is_in_distribution(model: &GaussianEnsemble, ds: &Dataset) -> bool {
    ds.domain_ids().iter().all(|&id| {
        model
            .domain_names
            .values()
            .any(|n| *n == ds.domain_name(id))
    })
}

/// (MSE, log-likelihood, mean variance) of `model` on `ds`, in chunks to bound memory.
pub fn score(model: &GaussianEnsemble, ds: &Dataset) -> (f64, f64, f64) {
    let (o, a, d) = (model.obs_dim, model.act_dim, model.out_dim());
    let n = ds.len();
    let (mut se, mut ll, mut var) = (0.0f64, 0.0f64, 0.0f64);
    let chunk = 10_000;
    let ne = model.elites.len() as f64;
    let mut start = 0;
    while start < n {
        let end = (start + chunk).min(n);
        let rows = end - start;
        let obs = &ds.observations[start * o..end * o];
        let act = &ds.actions[start * a..end * a];
        let (mean, logvar) = model.predict(obs, act, rows);
        for r in 0..rows {
            let i = start + r;
            let t: Vec<f64> = (0..d)
                .map(|j| {
                    if j < o {
                        (ds.next_obs(i)[j] - ds.obs(i)[j]) as f64
                    } else {
                        ds.rewards[i] as f64
                    }
                })
                .collect();
            let mut mbar = vec![0.0f64; d];
            for &e in &model.elites {
                let base = (e * rows + r) * d;
                for j in 0..d {
                    let mu = mean[base + j] as f64;
                    let lv = logvar[base + j] as f64;
                    mbar[j] += mu / ne;
                    ll += (-HALF_LOG_2PI - 0.5 * lv - 0.5 * (t[j] - mu).powi(2) * (-lv).exp()) / ne;
                    var += lv.exp() / (ne * d as f64);
                }
            }
            se += mbar
                .iter()
                .zip(&t)
                .map(|(m, t)| (m - t).powi(2))
                .sum::<f64>()
                / d as f64;
        }
        start = end;
    }
    let n = n.max(1) as f64;
    (se / n, ll / n, var / n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Metadata, dataset::Row};
    use crate::dynamics::EnsembleConfig;
    use crate::rng::Rng;

    #[test]
    fn id_ood_split_follows_domain_names() {
        let cfg = EnsembleConfig {
            members: 1,
            elites: 1,
            hidden: vec![],
            weight_decay: vec![0.0],
            ..Default::default()
        };
        let mut m = GaussianEnsemble::new(cfg, 17, 6, &mut Rng::new(0));
        m.domain_names = [(0, "random".to_string()), (1, "sac-100000".to_string())]
            .into_iter()
            .collect();
        let set = |pairs: &[(i32, &str)]| {
            let mut ds = Dataset::empty(Metadata::default());
            for &(id, name) in pairs {
                ds.push(Row {
                    obs: &[0.0; 17],
                    action: &[0.0; 6],
                    reward: 0.0,
                    next_obs: &[0.0; 17],
                    terminal: false,
                    timeout: true,
                    domain: id,
                    qpos: &[0.0; 9],
                    qvel: &[0.0; 9],
                });
                ds.metadata.domain_names.insert(id, name.to_string());
            }
            ds
        };
        // Ids do not matter, names do: an evaluation set of the same demonstrator under id 7 is ID.
        assert!(is_in_distribution(&m, &set(&[(7, "sac-100000")])));
        assert!(is_in_distribution(
            &m,
            &set(&[(0, "random"), (1, "sac-100000")])
        ));
        assert!(!is_in_distribution(
            &m,
            &set(&[(0, "random"), (2, "sac-250000")])
        ));
        assert!(!is_in_distribution(&m, &set(&[(1, "delayed-20000")])));
    }

    /// A hand-built ensemble whose output is its bias alone: μ = c, lv = ℓ for every input.
    #[test]
    fn metrics_match_hand_computed_values() {
        let cfg = EnsembleConfig {
            members: 2,
            elites: 2,
            hidden: vec![],
            weight_decay: vec![0.0],
            max_logvar_init: 50.0,
            min_logvar_init: -50.0,
            ..Default::default()
        };
        let mut m = GaussianEnsemble::new(cfg, 17, 6, &mut Rng::new(0));
        m.net.params.iter_mut().for_each(|p| *p = 0.0);
        let b = m.net.bias_range(0);
        // Member 0: μ = 0.1 everywhere, raw lv = 0; member 1: μ = 0.3, raw lv = −1.
        let mut bias = vec![0.1f32; 18];
        bias.extend(vec![0.0f32; 18]);
        bias.extend(vec![0.3f32; 18]);
        bias.extend(vec![-1.0f32; 18]);
        m.net.params[b].copy_from_slice(&bias);
        let mut ds = Dataset::empty(Metadata::default());
        let obs = [0.0f64; 17];
        let next = [0.5f64; 17];
        ds.push(Row {
            obs: &obs,
            action: &[0.0; 6],
            reward: 0.5,
            next_obs: &next,
            terminal: false,
            timeout: true,
            domain: 0,
            qpos: &[0.0; 9],
            qvel: &[0.0; 9],
        });
        let (mse, ll, var) = score(&m, &ds);
        // Target 0.5 everywhere; elite mean 0.2 → MSE 0.09.
        assert!((mse - 0.09).abs() < 1e-6, "{mse}");
        let lv0 = crate::dynamics::ensemble::soft_bound(0.0, 50.0, -50.0).0 as f64;
        let lv1 = crate::dynamics::ensemble::soft_bound(-1.0, 50.0, -50.0).0 as f64;
        let l = |mu: f64, lv: f64| {
            18.0 * (-HALF_LOG_2PI - 0.5 * lv - 0.5 * (0.5 - mu).powi(2) / lv.exp())
        };
        let want = 0.5 * (l(0.1, lv0) + l(0.3, lv1));
        assert!((ll - want).abs() < 1e-4, "{ll} vs {want}");
        assert!((var - 0.5 * (lv0.exp() + lv1.exp())).abs() < 1e-5);
    }
}
