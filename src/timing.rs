//! Summaries of timed loops for the `bench` commands: the median the ratios use, with the
//! spread beside it, as the peers' scripts report theirs (the PyTorch peer script of the README's Benchmarks).

/// Median, mean and 10th/90th percentiles of a set of timings (in the caller's unit); NaN
/// throughout when nothing was timed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spread {
    pub median: f64,
    pub mean: f64,
    pub p10: f64,
    pub p90: f64,
}

impl Spread {
    pub fn of(times: &[f64]) -> Self {
        let mut s = times.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |i: usize| s.get(i).copied().unwrap_or(f64::NAN);
        let n = s.len();
        Spread {
            median: at(n / 2),
            mean: if n == 0 {
                f64::NAN
            } else {
                s.iter().sum::<f64>() / n as f64
            },
            p10: at(n / 10),
            p90: at(9 * n / 10),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_of_ten_and_of_none() {
        let t: Vec<f64> = (1..=10).rev().map(f64::from).collect();
        let s = Spread::of(&t);
        assert_eq!((s.median, s.mean, s.p10, s.p90), (6.0, 5.5, 2.0, 10.0));
        assert!(Spread::of(&[]).median.is_nan());
    }
}
