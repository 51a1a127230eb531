//! Ensemble speed: one training step (7 members, batch 256) and inference of 50,000 rows
//! through all members with MOPO sampling and penalty — the workloads of the PyTorch peer.
use std::time::Instant;

use crate::bench::Spread;
use crate::dynamics::ensemble::{
    EnsembleConfig, EnsembleGrads, GaussianEnsemble, RowCache, RowsPass, RowsStep,
};
use crate::nn::backend::{Backend, Unavailable};
use crate::nn::gemm::mlp_flops;
use crate::nn::{Adam, Cache};
use crate::rng::Rng;

#[derive(Clone, Debug, serde::Serialize)]
pub struct EnsembleBench {
    pub backend: Backend,
    pub train_step_median_ms: f64,
    pub train_step_mean_ms: f64,
    pub train_step_p10_ms: f64,
    pub train_step_p90_ms: f64,
    /// Timed train steps, after `warmup` untimed ones.
    pub steps: usize,
    pub warmup: usize,
    pub inference_50k_median_s: f64,
    pub inference_50k_p10_s: f64,
    pub inference_50k_p90_s: f64,
    /// Timed inference passes, after `inference_warmup` untimed ones.
    pub inference_passes: usize,
    pub inference_warmup: usize,
    pub inference_rows: usize,
    /// Threads of the train step and of inference.
    pub threads: usize,
    /// Matrix-product FLOPs of one train step (forward + backward) and of one inference pass.
    pub train_step_flop: f64,
    pub inference_flop: f64,
}

/// What [`bench_ensemble`] times: `steps` train steps after `warmup` untimed ones, then
/// `passes` inference passes of `rows` rows after `pass_warmup` untimed ones (at least one
/// pass runs). The CLI's defaults are the PyTorch peer's counts (`torch_bench.py`: 200 + 2000
/// steps, 2 + 10 passes), so that both sides' medians cover windows of about the same length
/// on a host whose speed drifts from one second to the next.
#[derive(Clone, Copy, Debug)]
pub struct EnsembleBenchPlan {
    pub steps: usize,
    pub warmup: usize,
    pub passes: usize,
    pub pass_warmup: usize,
    pub rows: usize,
}

/// On `Backend::Burn` the training step is burn's forward and autodiff plus the native Adam
/// (as `train-model --backend burn` trains), and inference is burn's forward followed by the
/// native sampling; burn runs on one thread whatever `threads` says.
pub fn bench_ensemble(
    plan: EnsembleBenchPlan,
    threads: usize,
    backend: Backend,
) -> Result<EnsembleBench, Unavailable> {
    backend.require()?;
    let mut rng = Rng::new(0);
    let mut model = GaussianEnsemble::new(EnsembleConfig::default(), OD, AD, &mut rng);
    model.threads = threads;
    let e_n = model.cfg.members;
    let EnsembleBenchPlan {
        steps,
        warmup,
        passes,
        pass_warmup,
        rows,
    } = plan;
    let times = time_train_steps(&mut model, backend, steps + warmup, threads, &mut rng);
    let times = times[warmup..].to_vec();
    let passes = passes.max(1);
    let inf = time_inference(&model, backend, rows, passes + pass_warmup, &mut rng);
    let inf = inf[pass_warmup..].to_vec();
    let (st, si) = (Spread::of(&times), Spread::of(&inf));
    Ok(EnsembleBench {
        backend,
        train_step_median_ms: st.median,
        train_step_mean_ms: st.mean,
        train_step_p10_ms: st.p10,
        train_step_p90_ms: st.p90,
        steps,
        warmup,
        inference_50k_median_s: si.median,
        inference_50k_p10_s: si.p10,
        inference_50k_p90_s: si.p90,
        inference_passes: passes,
        inference_warmup: pass_warmup,
        inference_rows: rows,
        threads: match backend {
            Backend::Native => threads,
            Backend::Burn => 1,
        },
        train_step_flop: mlp_flops(&model.net.sizes, e_n, BS, true, Some((true, false))),
        inference_flop: mlp_flops(&model.net.sizes, e_n, rows, true, None),
    })
}

/// The bench's observation and action sizes (HalfCheetah's) and its training batch.
const OD: usize = 17;
const AD: usize = 6;
const BS: usize = 256;

/// The wall time (ms) of each of `n` training steps of `model` on random rows.
fn time_train_steps(
    model: &mut GaussianEnsemble,
    backend: Backend,
    n: usize,
    threads: usize,
    rng: &mut Rng,
) -> Vec<f64> {
    let e_n = model.cfg.members;
    let (din, dout) = (OD + AD, OD + 1);
    let mut opt = Adam::new(model.net.params.len(), 1e-3);
    let mut grads = EnsembleGrads::default();
    let mut cache = Cache::with_threads(threads);
    let mut keep = RowCache::default();
    let x: Vec<f32> = (0..e_n * BS * din).map(|_| rng.normal() as f32).collect();
    let t: Vec<f32> = (0..e_n * BS * dout).map(|_| rng.normal() as f32).collect();
    let w = vec![1.0 / BS as f32; BS];
    let mut times = Vec::new();
    for _ in 0..n {
        let t0 = Instant::now();
        match backend {
            Backend::Native => {
                // The path of train-model's steps, with ERM's weights: the Adam step (with the
                // decay term's gradient and value) in the same pass.
                model.zero_grads(&mut grads);
                let mut states = vec![(); e_n];
                let weights = |_: usize, _: &[f32], _: &mut ()| w.clone();
                let (c, k) = (&mut cache, &mut keep);
                let pass = RowsPass {
                    x: &x,
                    t: &t,
                    batch: BS,
                    weights,
                };
                let step = RowsStep {
                    opt: &mut opt,
                    decay_scale: 1.0,
                    step_if: &|_| true,
                };
                let (ell, decay) = model.train_rows_step(pass, c, k, &mut grads, &mut states, step);
                std::hint::black_box((&ell, decay));
            }
            #[cfg(feature = "burn")]
            Backend::Burn => {
                grads = burn_train_step(model, &x, &t, BS);
                opt.update_threads(&mut model.net.params, &grads.net, threads);
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => unreachable!("required above"),
        }
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times
}

/// The wall time (s) of each of `n` model steps of `model` on `rows` random rows.
fn time_inference(
    model: &GaussianEnsemble,
    backend: Backend,
    rows: usize,
    n: usize,
    rng: &mut Rng,
) -> Vec<f64> {
    let obs: Vec<f32> = (0..rows * OD).map(|_| rng.normal() as f32).collect();
    let act: Vec<f32> = (0..rows * AD)
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    let mut inf = Vec::new();
    for _ in 0..n {
        let t0 = Instant::now();
        let s = match backend {
            Backend::Native => model.step(&obs, &act, rows, rng),
            #[cfg(feature = "burn")]
            Backend::Burn => {
                use crate::dynamics::burn_ensemble::{BurnEnsemble, infer_device};
                let be = BurnEnsemble::from_native(model, &infer_device());
                let (mean, logvar) = be.predict(model, &obs, &act, rows, BURN_CHUNK);
                model.step_from(&obs, &mean, &logvar, rows, rng)
            }
            #[cfg(not(feature = "burn"))]
            Backend::Burn => unreachable!("required above"),
        };
        std::hint::black_box(&s);
        inf.push(t0.elapsed().as_secs_f64());
    }
    inf
}

/// Rows per burn inference call: large, because each burn op has a fixed cost that small
/// chunks would pay many times.
#[cfg(feature = "burn")]
const BURN_CHUNK: usize = 8192;

/// One ERM step's gradients on burn (row weights 1/B, as the native arm).
#[cfg(feature = "burn")]
fn burn_train_step(model: &GaussianEnsemble, x: &[f32], t: &[f32], bs: usize) -> EnsembleGrads {
    use crate::dynamics::burn_ensemble::{BurnEnsemble, train_device};
    use crate::dynamics::objective::{EpochPlan, Objective, RexConfig};
    let plan = EpochPlan {
        phase: 1,
        objective: Objective::Erm,
        strength: 0.0,
        tau: 1.0,
    };
    let doms = vec![vec![0; bs]; model.cfg.members];
    let mut q = vec![Default::default(); model.cfg.members];
    let be = BurnEnsemble::from_native(model, &train_device());
    let rows = crate::dynamics::minibatch::Batch {
        x,
        t,
        b: bs,
        row_domains: &doms,
    };
    be.minibatch(model, rows, plan, &RexConfig::default(), &mut q)
        .1
}
