//! MOPO's premise: the penalty u(s, a) should track the model's true error. Both are min-max
//! normalised to [0, 1] over the sample, a least-squares line error = a·penalty + b is fitted,
//! and R² is reported.
use std::path::Path;

use anyhow::{Context, bail};

use super::plot;
use crate::io::write_text;
use crate::run::ERRORS_CSV;

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PenaltyFit {
    pub n: usize,
    pub slope: f64,
    pub intercept: f64,
    pub r2: f64,
    /// Pearson correlation of the raw (unnormalised) values.
    pub correlation: f64,
    pub points: Vec<(f64, f64)>,
}

fn normalise(v: &[f64]) -> Vec<f64> {
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let span = if hi > lo { hi - lo } else { 1.0 };
    v.iter().map(|x| (x - lo) / span).collect()
}

pub fn fit(penalty: &[f64], error: &[f64]) -> PenaltyFit {
    let keep: Vec<(f64, f64)> = penalty
        .iter()
        .zip(error)
        .map(|(&p, &e)| (p, e))
        .filter(|(p, e)| p.is_finite() && e.is_finite())
        .collect();
    let p: Vec<f64> = keep.iter().map(|x| x.0).collect();
    let e: Vec<f64> = keep.iter().map(|x| x.1).collect();
    let (x, y) = (normalise(&p), normalise(&e));
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let syy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
    let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    let intercept = my - slope * mx;
    let ss_res: f64 = x
        .iter()
        .zip(&y)
        .map(|(a, b)| (b - (slope * a + intercept)).powi(2))
        .sum();
    let r2 = if syy > 0.0 { 1.0 - ss_res / syy } else { 0.0 };
    let correlation = if sxx > 0.0 && syy > 0.0 {
        sxy / (sxx * syy).sqrt()
    } else {
        0.0
    };
    PenaltyFit {
        n: x.len(),
        slope,
        intercept,
        r2,
        correlation,
        points: x.into_iter().zip(y).collect(),
    }
}

// ---- `eval penalty`: the fit of a train-policy run's samples, as JSON and a plot.

#[derive(serde::Deserialize)]
struct ErrRow {
    #[allow(dead_code)]
    epoch: u64,
    penalty: f64,
    obs_rmse: f64,
}

/// `eval penalty`: the fit of a train-policy run's penalty-vs-error samples, as fit.json and
/// a scatter plot in `out`.
pub(crate) fn eval_penalty(run: &Path, out: &Path) -> anyhow::Result<()> {
    let p = run.join(ERRORS_CSV);
    let mut r = csv::Reader::from_path(&p).with_context(|| format!("reading {}", p.display()))?;
    let rows: Vec<ErrRow> = r
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("parsing {}", p.display()))?;
    if rows.len() < 2 {
        bail!(
            "{}: needs at least 2 samples, found {}",
            p.display(),
            rows.len()
        );
    }
    std::fs::create_dir_all(out)?;
    let f = fit(
        &rows.iter().map(|r| r.penalty).collect::<Vec<_>>(),
        &rows.iter().map(|r| r.obs_rmse).collect::<Vec<_>>(),
    );
    let j = serde_json::json!({"run": run, "n": f.n, "slope": f.slope, "intercept": f.intercept, "r2": f.r2, "correlation": f.correlation});
    write_text(&out.join("fit.json"), &serde_json::to_string_pretty(&j)?)?;
    let pts: Vec<(f64, f64)> = f
        .points
        .iter()
        .step_by((f.points.len() / 5000).max(1))
        .copied()
        .collect();
    plot::scatter_fit(
        &out.join("penalty_vs_error"),
        &format!("MOPO penalty vs true model error (R² = {:.3})", f.r2),
        "penalty (normalised)",
        "true one-step RMSE (normalised)",
        &pts,
        (f.slope, f.intercept),
    )
    .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    println!(
        "{}: n = {}, slope {:.3}, intercept {:.3}, R² = {:.3}, correlation {:.3}",
        run.display(),
        f.n,
        f.slope,
        f.intercept,
        f.r2,
        f.correlation
    );
    println!("wrote {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_and_noisy_fits() {
        let p = [1.0, 2.0, 3.0, 5.0];
        let e = [10.0, 20.0, 30.0, 50.0];
        let f = fit(&p, &e);
        assert!(
            (f.slope - 1.0).abs() < 1e-12
                && f.intercept.abs() < 1e-12
                && (f.r2 - 1.0).abs() < 1e-12
        );
        // Hand example: x = (0, 0.5, 1), y = (0, 1, 0.5) → slope 0.5, intercept 0.25, R² = 0.25.
        let f = fit(&[0.0, 1.0, 2.0], &[0.0, 2.0, 1.0]);
        assert!(
            (f.slope - 0.5).abs() < 1e-12
                && (f.intercept - 0.25).abs() < 1e-12
                && (f.r2 - 0.25).abs() < 1e-12,
            "{f:?}"
        );
    }
}
