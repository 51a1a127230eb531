//! Adam with PyTorch's semantics (bias-corrected moments, ε outside the square root), over a
//! flat parameter vector.
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub step: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    pub fn new(n: usize, lr: f32) -> Adam {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// One update of `params` with `grads`.
    pub fn update(&mut self, params: &mut [f32], grads: &[f32]) {
        self.update_threads(params, grads, 1)
    }

    /// [`update`](Self::update) with the parameters split into blocks over `threads` workers
    /// (element-wise, so the result does not depend on the split).
    pub fn update_threads(&mut self, params: &mut [f32], grads: &[f32], threads: usize) {
        assert_eq!(params.len(), self.m.len());
        assert_eq!(grads.len(), self.m.len());
        self.step += 1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        let inv_sqrt_bc2 = 1.0 / bc2.sqrt();
        let blocks = super::par::blocks(params.len(), threads, 1 << 16);
        let mut jobs = Vec::with_capacity(blocks.len());
        let (mut p, mut m, mut v, mut g) = (params, &mut self.m[..], &mut self.v[..], grads);
        for r in blocks {
            let (p0, p1) = p.split_at_mut(r.len());
            let (m0, m1) = m.split_at_mut(r.len());
            let (v0, v1) = v.split_at_mut(r.len());
            let (g0, g1) = g.split_at(r.len());
            jobs.push((p0, g0, m0, v0));
            (p, m, v, g) = (p1, m1, v1, g1);
        }
        super::par::run(jobs, |(p, g, m, v)| {
            super::simd::adam_step(p, g, m, v, b1, b2, step_size, inv_sqrt_bc2, eps)
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_param_by_lr() {
        let mut opt = Adam::new(3, 0.1);
        let mut p = vec![1.0, -2.0, 0.5];
        opt.update(&mut p, &[3.0, -0.01, 100.0]);
        // With bias correction the first step is lr·sign(g) (up to ε).
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-5 && (p[2] - 0.4).abs() < 1e-6
        );
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut opt = Adam::new(2, 0.05);
        let mut p = vec![3.0f32, -4.0];
        for _ in 0..2000 {
            let g = vec![2.0 * (p[0] - 1.0), 2.0 * (p[1] + 0.5)];
            opt.update(&mut p, &g);
        }
        assert!(
            (p[0] - 1.0).abs() < 1e-3 && (p[1] + 0.5).abs() < 1e-3,
            "{p:?}"
        );
    }
}
