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
        self.update_decayed(params, grads, threads, &[])
    }

    /// [`update_threads`](Self::update_threads) on `grads` + c·params within each of the
    /// disjoint `decay` ranges (the same numbers as adding c·params into `grads` first, one
    /// pass over memory fewer).
    pub fn update_decayed(
        &mut self,
        params: &mut [f32],
        grads: &[f32],
        threads: usize,
        decay: &[(std::ops::Range<usize>, f32)],
    ) {
        assert_eq!(params.len(), self.m.len());
        assert_eq!(grads.len(), self.m.len());
        self.step += 1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        let inv_sqrt_bc2 = 1.0 / bc2.sqrt();
        // Cut points: the blocks of the threads and the ends of the decay ranges.
        let block_ends: Vec<usize> = super::par::blocks(params.len(), threads, 1 << 16)
            .into_iter()
            .map(|r| r.end)
            .collect();
        let mut cuts = block_ends.clone();
        for (r, _) in decay {
            assert!(r.end <= params.len(), "decay range out of bounds");
            cuts.extend([r.start, r.end]);
        }
        cuts.sort_unstable();
        cuts.dedup();
        let coef = |at: usize| {
            decay
                .iter()
                .find(|(r, _)| r.contains(&at))
                .map_or(0.0, |&(_, c)| c)
        };
        type Segment<'a> = (&'a mut [f32], &'a [f32], &'a mut [f32], &'a mut [f32], f32);
        let mut jobs: Vec<Vec<Segment>> = Vec::with_capacity(block_ends.len());
        let (mut p, mut m, mut v, mut g) = (params, &mut self.m[..], &mut self.v[..], grads);
        let (mut at, mut job) = (0, Vec::new());
        for &end in cuts.iter().filter(|&&c| c > 0) {
            let n = end - at;
            let (p0, p1) = p.split_at_mut(n);
            let (m0, m1) = m.split_at_mut(n);
            let (v0, v1) = v.split_at_mut(n);
            let (g0, g1) = g.split_at(n);
            job.push((p0, g0, m0, v0, coef(at)));
            (p, m, v, g) = (p1, m1, v1, g1);
            at = end;
            if block_ends.contains(&end) {
                jobs.push(std::mem::take(&mut job));
            }
        }
        super::par::run(jobs, |segments| {
            for (p, g, m, v, c) in segments {
                super::simd::adam_step(p, g, m, v, b1, b2, step_size, inv_sqrt_bc2, eps, c)
            }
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
    fn decay_in_the_update_matches_decay_added_to_the_gradient() {
        let n = 300_000;
        let p0: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
        let g: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
        let decay = [
            (1000..150_000, 0.25f32),
            (150_000..150_500, 0.0),
            (200_000..n, 1e-4),
        ];
        let mut g_added = g.clone();
        for (r, c) in &decay {
            for i in r.clone() {
                g_added[i] += c * p0[i];
            }
        }
        let mut want = p0.clone();
        Adam::new(n, 1e-3).update(&mut want, &g_added);
        for threads in [1, 2, 3] {
            let mut got = p0.clone();
            Adam::new(n, 1e-3).update_decayed(&mut got, &g, threads, &decay);
            assert_eq!(got, want, "{threads} threads");
        }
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
