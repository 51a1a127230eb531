//! The benchmarks behind `mopo-rex bench`: each stage's timed loop (the environment, a dataset
//! in memory, the ensemble's train step and inference, SAC's update and a MOPO epoch), built on
//! the stages' public API so that no stage carries benchmark code, and [`Spread`], the summary
//! of timed loops: the median the ratios use, with the spread beside it, as the peer scripts
//! (benches/peers/) report theirs.
pub mod calibrate;
pub mod data;
pub mod dynamics;
pub mod env;
pub mod peak;
pub mod policy;

/// The CPU's model name from /proc/cpuinfo.
pub(crate) fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// Median, mean and 10th/90th percentiles of a set of timings (in the caller's unit); NaN
/// throughout when nothing was timed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Spread {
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
