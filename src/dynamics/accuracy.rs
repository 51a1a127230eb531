//! A model's accuracy on a dataset (the study's Tables 5.1/5.2), as the thesis's scoring code
//! (`dogo/scoring/score_model.py`) computes it. The target of every row is t = (Δobs, reward),
//! 18 values; predictions are the members' means. **MSE** is the mean over the elites of each
//! elite's own MSE (mean over rows and outputs of (μ_e − t)²); the MSE of the elites' mean
//! prediction μ̄ is kept beside it. The **log-likelihood** is, per row, Σ over outputs of
//! log N(t; μ_e, σ_e²) (constant included), averaged over the elites and the rows; the **mean
//! variance** is the mean of σ_e² over elites, rows and outputs.
use super::GaussianEnsemble;
use crate::data::Dataset;

pub(crate) const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// One model on one dataset.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accuracy {
    /// Mean over elites of each elite's MSE (the thesis's MSE).
    pub mse: f64,
    /// MSE of the elites' mean prediction.
    pub mse_of_mean: f64,
    pub log_likelihood: f64,
    pub mean_variance: f64,
}

/// The accuracy of `model` on `ds`, in chunks to bound memory.
pub fn score(model: &GaussianEnsemble, ds: &Dataset) -> Accuracy {
    let (o, a, d) = (model.obs_dim, model.act_dim, model.out_dim());
    let n = ds.len();
    let (mut se, mut ll, mut var) = (0.0f64, 0.0f64, 0.0f64);
    let mut se_each = 0.0f64;
    let chunk = 10_000;
    let ne = model.elites.len() as f64;
    let mut start = 0;
    let mut tf = Vec::with_capacity(d);
    while start < n {
        let end = (start + chunk).min(n);
        let rows = end - start;
        let obs = &ds.observations[start * o..end * o];
        let act = &ds.actions[start * a..end * a];
        let (mean, logvar) = model.predict(obs, act, rows);
        for r in 0..rows {
            let i = start + r;
            tf.clear();
            ds.push_model_target(i, &mut tf);
            let t: Vec<f64> = tf.iter().map(|&x| x as f64).collect();
            let mut mbar = vec![0.0f64; d];
            for &e in &model.elites {
                let base = (e * rows + r) * d;
                for j in 0..d {
                    let mu = mean[base + j] as f64;
                    let lv = logvar[base + j] as f64;
                    mbar[j] += mu / ne;
                    se_each += (t[j] - mu).powi(2) / (ne * d as f64);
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
    Accuracy {
        mse: se_each / n,
        mse_of_mean: se / n,
        log_likelihood: ll / n,
        mean_variance: var / n,
    }
}
