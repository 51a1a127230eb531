//! Ensemble speed: one training step (7 members, batch 256) and inference of 50,000 rows
//! through all members with MOPO sampling and penalty — the workloads of the PyTorch peer.
use std::time::Instant;

use super::ensemble::{EnsembleConfig, EnsembleGrads, GaussianEnsemble, RowCache};
use crate::nn::gemm::mlp_flops;
use crate::nn::{Adam, Cache};
use crate::rng::Rng;

#[derive(Clone, Debug, serde::Serialize)]
pub struct EnsembleBench {
    pub train_step_median_ms: f64,
    pub inference_50k_median_s: f64,
    pub inference_rows: usize,
    /// Threads of the train step and of inference.
    pub threads: usize,
    /// Matrix-product FLOPs of one train step (forward + backward) and of one inference pass.
    pub train_step_flop: f64,
    pub inference_flop: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn bench_ensemble(
    steps: usize,
    inference_reps: usize,
    rows: usize,
    threads: usize,
) -> EnsembleBench {
    let (od, ad, bs) = (17, 6, 256);
    let mut rng = Rng::new(0);
    let mut model = GaussianEnsemble::new(EnsembleConfig::default(), od, ad, &mut rng);
    let e_n = model.cfg.members;
    let (din, dout) = (od + ad, od + 1);
    let mut opt = Adam::new(model.net.params.len(), 1e-3);
    let mut grads = EnsembleGrads::default();
    let mut cache = Cache::with_threads(threads);
    let mut keep = RowCache::default();
    let x: Vec<f32> = (0..e_n * bs * din).map(|_| rng.normal() as f32).collect();
    let t: Vec<f32> = (0..e_n * bs * dout).map(|_| rng.normal() as f32).collect();
    let w = vec![1.0 / bs as f32; e_n * bs];
    let mut times = Vec::new();
    for i in 0..steps + 10 {
        let t0 = Instant::now();
        let ell = model.forward_rows(&x, &t, bs, &mut cache, &mut keep);
        std::hint::black_box(&ell);
        model.zero_grads(&mut grads);
        model.backward_rows(&mut cache, &keep, &w, &mut grads);
        model.decay(Some(&mut grads.net), 1.0);
        opt.update_threads(&mut model.net.params, &grads.net, threads);
        if i >= 10 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    let obs: Vec<f32> = (0..rows * od).map(|_| rng.normal() as f32).collect();
    let act: Vec<f32> = (0..rows * ad)
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    model.threads = threads;
    let mut inf = Vec::new();
    for _ in 0..inference_reps.max(1) {
        let t0 = Instant::now();
        let s = model.step(&obs, &act, rows, &mut rng);
        std::hint::black_box(&s);
        inf.push(t0.elapsed().as_secs_f64());
    }
    EnsembleBench {
        train_step_median_ms: median(times),
        inference_50k_median_s: median(inf),
        inference_rows: rows,
        threads,
        train_step_flop: mlp_flops(&model.net.sizes, e_n, bs, true, Some((true, false))),
        inference_flop: mlp_flops(&model.net.sizes, e_n, rows, true, None),
    }
}
