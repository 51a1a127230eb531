//! Input standardisation fitted on the training split (MOPO: inputs only, targets raw).
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalizer {
    /// Population mean and std per column of `x` (`[N, D]`); std < 1e-12 becomes 1.
    pub fn fit(x: &[f32], dim: usize) -> Normalizer {
        let n = (x.len() / dim).max(1);
        let mut mean = vec![0.0f64; dim];
        for row in x.chunks_exact(dim) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0.0f64; dim];
        for row in x.chunks_exact(dim) {
            for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        let std = var
            .iter()
            .map(|s| (s / n as f64).sqrt())
            .map(|s| if s < 1e-12 { 1.0 } else { s as f32 })
            .collect();
        Normalizer {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    pub fn identity(dim: usize) -> Normalizer {
        Normalizer {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    pub fn apply(&self, x: &mut [f32]) {
        let d = self.mean.len();
        for row in x.chunks_exact_mut(d) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardises_and_guards_constant_columns() {
        let x = vec![1.0, 5.0, 3.0, 5.0, 5.0, 5.0];
        let n = Normalizer::fit(&x, 2);
        assert_eq!(n.mean, vec![3.0, 5.0]);
        assert!((n.std[0] - (8.0f32 / 3.0).sqrt()).abs() < 1e-6);
        assert_eq!(n.std[1], 1.0);
        let mut y = x.clone();
        n.apply(&mut y);
        assert!((y[0] + y[2] + y[4]).abs() < 1e-6);
        assert_eq!(y[1], 0.0);
    }
}
