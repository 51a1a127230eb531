//! Time of one SAC update (critic + actor + α + Polyak, batch 256) on HalfCheetah-sized nets,
//! the same workload as `../shared/peers/torch_bench.py`'s SAC case.
use std::time::Instant;

use super::replay::{Batch, Replay};
use super::sac::{Sac, SacConfig};
use crate::rng::Rng;

#[derive(Clone, Debug, serde::Serialize)]
pub struct SacBench {
    pub median_ms: f64,
    pub mean_ms: f64,
    pub p10_ms: f64,
    pub p90_ms: f64,
    pub updates: usize,
}

pub fn bench_sac_update(updates: usize, warmup: usize) -> SacBench {
    let (od, ad, n) = (17, 6, 100_000);
    let mut rng = Rng::new(0);
    let mut replay = Replay::new(od, ad, n);
    for _ in 0..n {
        let o: Vec<f32> = (0..od).map(|_| rng.normal() as f32).collect();
        let a: Vec<f32> = (0..ad)
            .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
            .collect();
        let no: Vec<f32> = (0..od).map(|_| rng.normal() as f32).collect();
        replay.push(&o, &a, rng.normal() as f32, &no, rng.uniform() < 0.01);
    }
    let cfg = SacConfig::default();
    let bs = cfg.batch_size;
    let mut sac = Sac::new(cfg, od, ad, &mut rng);
    let mut batch = Batch::default();
    let mut times = Vec::with_capacity(updates);
    for it in 0..updates + warmup {
        let t = Instant::now();
        batch.clear();
        replay.sample_into(bs, &mut rng, &mut batch);
        let s = sac.update(&batch, &mut rng);
        std::hint::black_box(s);
        if it >= warmup {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    SacBench {
        median_ms: sorted[sorted.len() / 2],
        mean_ms: times.iter().sum::<f64>() / times.len() as f64,
        p10_ms: sorted[sorted.len() / 10],
        p90_ms: sorted[9 * sorted.len() / 10],
        updates,
    }
}
