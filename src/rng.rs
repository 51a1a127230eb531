//! The project's random number generator: `rand`'s xoshiro256++ (from `rand_xoshiro`) with
//! `rand_distr`'s samplers behind a small, stable API.
//!
//! Why the versions of `rand`, `rand_xoshiro` and `rand_distr` are pinned exactly in Cargo.toml:
//! a seed must give the same stream forever, or a resumed run, a regenerated dataset or a
//! test's expected value silently stop matching. `rand` documents that value-stability of its
//! samplers is only promised within a patch series, so an upgrade is a deliberate change that
//! moves every number; make it in its own commit and update the tests that notice.
//!
//! The whole state is xoshiro256++'s four `u64`s, serialised through `rand_xoshiro`'s `serde`
//! feature, so checkpoints restore a stream exactly. Normals come from `rand_distr`'s ziggurat,
//! which keeps no cached value between calls, so there is no hidden state to save. Streams for
//! parallel work are derived with [`Rng::derive`], so a result depends on the seed and the
//! item index, never on the thread that ran it.
use rand::seq::SliceRandom;
use rand::{Rng as _, RngExt as _, SeedableRng as _};
use rand_distr::{Distribution as _, StandardNormal};
use rand_xoshiro::{SplitMix64, Xoshiro256PlusPlus};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rng {
    core: Xoshiro256PlusPlus,
}

impl Rng {
    /// A stream seeded through SplitMix64 (`rand_xoshiro`'s `seed_from_u64`), so nearby seeds
    /// give unrelated streams.
    pub fn new(seed: u64) -> Rng {
        Rng {
            core: Xoshiro256PlusPlus::seed_from_u64(seed),
        }
    }

    /// An independent stream for item `index` of the work seeded by `seed` (e.g. episode i).
    /// The three numbers are hashed through SplitMix64 rather than jumped to, so deriving item
    /// 10⁶ costs the same as item 0.
    pub fn derive(seed: u64, stream: u64, index: u64) -> Rng {
        let mix = |x: u64| SplitMix64::seed_from_u64(x).next_u64();
        let s = mix(seed) ^ stream.wrapping_mul(0xD134_2543_DE82_EF95);
        let s = mix(s) ^ index.wrapping_mul(0xA24B_AED4_963E_E407);
        Rng::new(mix(s))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.core.next_u64()
    }

    /// Uniform in [0, 1) with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        self.core.random::<f64>()
    }

    /// Uniform in [lo, hi); `lo` when the range is empty (rand would panic on it).
    #[inline]
    pub fn uniform_range(&mut self, lo: f64, hi: f64) -> f64 {
        if hi > lo {
            self.core.random_range(lo..hi)
        } else {
            lo
        }
    }

    /// Uniform integer in [0, n), without modulo bias.
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        assert!(n > 0, "Rng::below(0)");
        self.core.random_range(0..n)
    }

    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.core)
    }

    /// Uniform random permutation (Fisher–Yates).
    pub fn shuffle<T>(&mut self, xs: &mut [T]) {
        xs.shuffle(&mut self.core);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_state_round_trips() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        a.normal();
        let saved = serde_json::to_string(&a).unwrap();
        let mut c: Rng = serde_json::from_str(&saved).unwrap();
        assert_eq!(a.normal(), c.normal());
        assert_eq!(a.next_u64(), c.next_u64());
    }

    /// The pinned versions give this exact stream; if it moves, a dependency changed under the
    /// project (see the module doc).
    #[test]
    fn the_stream_is_pinned() {
        let mut r = Rng::new(42);
        let got = [r.next_u64(), r.below(1000) as u64, r.uniform().to_bits()];
        assert_eq!(got, PINNED_42, "{got:?}");
    }
    const PINNED_42: [u64; 3] = [15021278609987233951, 318, 4607037350363628701];

    #[test]
    fn moments_are_right() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let (mut s, mut s2, mut u) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let z = r.normal();
            s += z;
            s2 += z * z;
            u += r.uniform();
        }
        assert!((s / n as f64).abs() < 0.01);
        assert!((s2 / n as f64 - 1.0).abs() < 0.01);
        assert!((u / n as f64 - 0.5).abs() < 0.005);
        let mut counts = [0usize; 3];
        for _ in 0..30_000 {
            counts[r.below(3)] += 1;
        }
        assert!(
            counts.iter().all(|&c| (9_500..10_500).contains(&c)),
            "{counts:?}"
        );
    }

    #[test]
    fn derived_streams_differ() {
        let a = Rng::derive(1, 0, 0).next_u64();
        let b = Rng::derive(1, 0, 1).next_u64();
        let c = Rng::derive(1, 1, 0).next_u64();
        let d = Rng::derive(2, 0, 0).next_u64();
        assert!(a != b && a != c && a != d && b != c);
    }
}
