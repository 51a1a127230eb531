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
        self.update_decayed(params, grads, threads, &[]);
    }

    /// Counts one more step and returns its scalars (bias corrections folded in; no decay):
    /// for an update whose element-wise passes run elsewhere, as in a train step's jobs.
    pub fn next_coef(&mut self) -> super::simd::AdamCoef {
        self.step += 1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        super::simd::AdamCoef {
            b1,
            b2,
            step_size: self.lr / bc1,
            inv_sqrt_bc2: 1.0 / bc2.sqrt(),
            eps,
            decay: 0.0,
        }
    }

    /// [`update_threads`](Self::update_threads) on `grads` + c·params within each of the
    /// disjoint `decay` ranges (the same numbers as adding c·params into `grads` first, one
    /// pass over memory fewer). Returns, for each decay range, Σ params² before the step: the
    /// value of the decay term without a pass of its own, in blocks of [`SUMSQ_BLOCK`] from
    /// the range's start added in order (the bits of [`sum_squares_blocked`]).
    pub fn update_decayed(
        &mut self,
        params: &mut [f32],
        grads: &[f32],
        threads: usize,
        decay: &[(std::ops::Range<usize>, f32)],
    ) -> Vec<f64> {
        assert_eq!(params.len(), self.m.len());
        assert_eq!(grads.len(), self.m.len());
        let super::simd::AdamCoef {
            b1,
            b2,
            step_size,
            inv_sqrt_bc2,
            eps,
            ..
        } = self.next_coef();
        let cuts = segment_ends(params.len(), threads, decay);
        let n_blocks = cuts.iter().filter(|&&c| c > 0).count();
        let mut sums = vec![0.0f64; n_blocks];
        let mut block_of = Vec::with_capacity(n_blocks);
        let mut jobs: Vec<Segment> = Vec::with_capacity(n_blocks);
        let (mut p, mut m, mut v, mut g) = (params, &mut self.m[..], &mut self.v[..], grads);
        let mut sum_slots = &mut sums[..];
        let mut at = 0;
        for &end in cuts.iter().filter(|&&c| c > 0) {
            let n = end - at;
            let (p0, p1) = p.split_at_mut(n);
            let (m0, m1) = m.split_at_mut(n);
            let (v0, v1) = v.split_at_mut(n);
            let (g0, g1) = g.split_at(n);
            let (slot, rest) = sum_slots.split_first_mut().expect("a slot per segment");
            sum_slots = rest;
            let (range, c) = range_at(decay, at);
            block_of.push(range);
            jobs.push(Segment {
                p: p0,
                g: g0,
                m: m0,
                v: v0,
                decay: c,
                sumsq: range.map(|_| slot),
            });
            (p, m, v, g) = (p1, m1, v1, g1);
            at = end;
        }
        super::par::run_on(jobs, threads, |s| {
            let coef = super::simd::AdamCoef {
                b1,
                b2,
                step_size,
                inv_sqrt_bc2,
                eps,
                decay: s.decay,
            };
            match s.sumsq {
                // The decay term's Σ p² in the same pass as the step.
                Some(slot) => *slot = super::simd::adam_step_sumsq(s.p, s.g, s.m, s.v, coef).0,
                None => super::simd::adam_step(s.p, s.g, s.m, s.v, coef),
            }
        });
        let mut per_range = vec![0.0f64; decay.len()];
        for (range, s) in block_of.into_iter().zip(sums) {
            if let Some(r) = range {
                per_range[r] += s;
            }
        }
        per_range
    }
}

/// The ends of the segments of [`Adam::update_decayed`] over `len` parameters: the
/// sum-of-squares blocks of the decay ranges, and the rest cut into each thread's share. The
/// threads take segments one at a time: with a fixed split at a segment end, the thread
/// holding the ensemble's later layers lags far behind the other in every 2-thread step.
fn segment_ends(len: usize, threads: usize, decay: &[(std::ops::Range<usize>, f32)]) -> Vec<usize> {
    let mut cuts = Vec::new();
    for (r, _) in decay {
        assert!(r.end <= len, "decay range out of bounds");
        cuts.extend((r.start..r.end).step_by(SUMSQ_BLOCK));
        cuts.push(r.end);
    }
    cuts.push(len);
    cuts.extend(
        super::par::blocks(len, threads, 1 << 16)
            .into_iter()
            .map(|r| r.end)
            .filter(|&at| !decay.iter().any(|(r, _)| r.start < at && at < r.end)),
    );
    cuts.sort_unstable();
    cuts.dedup();
    cuts
}

/// (range index, coefficient) of the segment of [`Adam::update_decayed`] starting at `at`.
fn range_at(decay: &[(std::ops::Range<usize>, f32)], at: usize) -> (Option<usize>, f32) {
    decay
        .iter()
        .enumerate()
        .find(|(_, (r, _))| r.contains(&at))
        .map(|(i, &(_, c))| (Some(i), c))
        .unwrap_or((None, 0.0))
}

/// One segment of [`Adam::update_decayed`]: its parameters, gradients, moments and decay.
struct Segment<'a> {
    p: &'a mut [f32],
    g: &'a [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
    decay: f32,
    /// Where Σ p² of this block goes (decay ranges' blocks only).
    sumsq: Option<&'a mut f64>,
}

/// Elements per block of a blocked sum of squares: blocks are summed on their own (on any
/// thread) and added in order, so the value does not depend on the thread count.
pub(crate) const SUMSQ_BLOCK: usize = 1 << 16;

/// Σ x² in blocks of [`SUMSQ_BLOCK`] on `threads` threads, added in block order: what
/// [`Adam::update_decayed`] returns for a decay range, without a step.
pub fn sum_squares_blocked(x: &[f32], threads: usize) -> f64 {
    let mut partial = vec![0.0f64; x.len().div_ceil(SUMSQ_BLOCK)];
    let jobs: Vec<_> = partial.iter_mut().zip(x.chunks(SUMSQ_BLOCK)).collect();
    super::par::run_on(jobs, threads, |(s, x)| *s = super::simd::sum_squares_f64(x));
    partial.iter().sum()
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
        // The sums of squares it returns are those of the weights before the step, the bits
        // of a blocked sum on its own.
        let want_sums: Vec<f64> = decay
            .iter()
            .map(|(r, _)| sum_squares_blocked(&p0[r.clone()], 1))
            .collect();
        for threads in [1, 2, 3] {
            let mut got = p0.clone();
            let sums = Adam::new(n, 1e-3).update_decayed(&mut got, &g, threads, &decay);
            assert_eq!(got, want, "{threads} threads");
            assert_eq!(sums, want_sums, "{threads} threads");
            assert_eq!(
                sum_squares_blocked(&p0[1000..150_000], threads),
                want_sums[0]
            );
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
