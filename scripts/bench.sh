#!/usr/bin/env bash
# Speed, side by side on this machine: mopo-rex's benchmarks, then the peers' scripts in
# ../shared/peers (PyTorch, Stable-Baselines3, Gymnasium) when their virtual environment exists
# (python3 -m venv /tmp/peers && /tmp/peers/bin/pip install "gymnasium[mujoco]" torch
# stable-baselines3). Run it on an otherwise idle machine; results go to $OUT (default
# bench-out/). Ratios are printed at the end. MEMORY=1 adds the memory figures (a 1M-row set).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-bench-out}
mkdir -p "$OUT"
# B: the binary (a build with --no-default-features has no AVX-512 GEMM; MOPO_REX_ISA=avx2
# caps the element-wise kernels, and is passed on from the environment).
B=${B:-./target/release/mopo-rex}
PEERS=${PEERS:-../shared/peers}
PY=${PY:-/tmp/peers/bin/python}
REPS=${REPS:-1}

echo "machine: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores, $(uname -sr); MOPO_REX_ISA=${MOPO_REX_ISA:-unset}"
$B bench env --json | tee "$OUT/env.json"
for t in 1 2; do
  $B bench sac --threads $t --json | tee "$OUT/sac_t$t.json"
  $B bench ensemble --threads $t --json | tee "$OUT/ensemble_t$t.json"
done
$B bench mopo-epoch --threads 1 --json | tee "$OUT/mopo_epoch_t1.json"
$B bench mopo-epoch --threads 2 --json | tee "$OUT/mopo_epoch_t2.json"
# End to end: 5000 env steps + 5000 updates after 1000 warm-up steps, as sb3_bench.py measures.
for t in 1 2; do
  rm -rf "$OUT/demo-e2e-t$t"
  $B train-demo --out "$OUT/demo-e2e-t$t" --threads $t --env-steps 6000 --snapshots 6000 \
    --set train.warmup_steps=1000 --set train.eval_every=0 --set train.log_every=1000 > /dev/null
done
python3 - "$OUT" <<'PY'
import csv, json, sys
for t in (1, 2):
    rows = list(csv.DictReader(open(f"{sys.argv[1]}/demo-e2e-t{t}/metrics.csv")))
    w = {int(r["step"]): float(r["wall_s"]) for r in rows}
    sps = 4000 / (w[5000] - w[1000])
    json.dump({"env_steps_per_s_after_warmup": sps}, open(f"{sys.argv[1]}/train_demo_e2e_t{t}.json", "w"))
    print(f"train-demo end to end: {sps:.1f} env steps/s after warm-up ({t} thread(s))")
PY

# Memory (MEMORY=1): a 1M-row dataset in memory against its arrays, and the peak resident set
# of train-model on it (one epoch) and of a train-policy run (5 epochs: the model pool full).
if [ "${MEMORY:-0}" = 1 ]; then
  [ -f "$OUT/random-1M.h5" ] || $B collect --policy random --episodes 1000 --seed 5 --out "$OUT/random-1M.h5" > /dev/null
  $B bench memory --data "$OUT/random-1M.h5" --json | tee "$OUT/memory.json"
  rm -rf "$OUT/model-1M" "$OUT/policy-mem"
  $B train-model --data "$OUT/random-1M.h5" --out "$OUT/model-1M" --threads 1 --set train.max_epochs=1 > /dev/null
  $B train-policy --model "$OUT/model-1M" --data "$OUT/random-1M.h5" --out "$OUT/policy-mem" --threads 1 \
    --updates 5000 --set mopo.eval_episodes=1 > /dev/null
  python3 - "$OUT" <<'PY'
import json, sys
o = sys.argv[1]
m = json.load(open(f"{o}/memory.json"))
print(f"1M-row dataset: arrays {m['array_mib']:.0f} MiB, resident {m['resident_mib']:.0f} MiB ({m['resident_over_arrays']:.2f}x, target <= 1.2)")
for d in ("model-1M", "policy-mem"):
    r = json.load(open(f"{o}/{d}/run.json"))
    print(f"peak RSS {r['kind']:<12} {r['peak_rss_mib']:.0f} MiB ({d})")
PY
fi

if [ -x "$PY" ] && [ -d "$PEERS" ]; then
  for t in 1 2; do
    (cd "$PEERS" && OUT="$(cd - >/dev/null; cd "$OUT"; pwd)" "$PY" torch_bench.py --threads $t --reps "$REPS" > /dev/null)
  done
  (cd "$PEERS" && OUT="$(cd - >/dev/null; cd "$OUT"; pwd)" "$PY" sb3_bench.py --threads 1 --reps "$REPS" > /dev/null)
fi
python3 - "$OUT" "$PY" <<'PY'
import json, os, sys
o = sys.argv[1]
j = lambda n: json.load(open(f"{o}/{n}"))
m = j("sac_t1.json")["machine"]
print(f"\nmachine: {m['cpu']} ({m['cores']} cores); kernels: element-wise {m['elementwise_isa']}, "
      f"GEMM {m['gemm_isa']}; SGEMM {m['sgemm_n']}³ peak {m['sgemm_peak_gflops']:.1f} GFLOP/s (1 thread)")
sac = {t: j(f"sac_t{t}.json") for t in (1, 2)}
ens = {t: j(f"ensemble_t{t}.json") for t in (1, 2)}
mopo = {t: j(f"mopo_epoch_t{t}.json") for t in (1, 2)}
e2e = {t: j(f"train_demo_e2e_t{t}.json")["env_steps_per_s_after_warmup"] for t in (1, 2)}
peak = m["sgemm_peak_gflops"]
# A train-model epoch on 100k rows: each member's bootstrap of the 99k training rows (the
# holdout is 20 % capped at 1000 rows) in minibatches of 256, i.e. this many ensemble steps;
# estimated from the step time (holdout evaluation left out).
steps_100k = -(-99_000 // 256)
print("\nmopo-rex (GFLOP/s and % of the 1-thread SGEMM peak):")
for t in (1, 2):
    print(f"  {t} thread(s): SAC update {sac[t]['median_ms']:.2f} ms ({sac[t]['update_gflops']:.1f}, {100*sac[t]['update_gflops']/peak:.0f} %)"
          f"  ensemble step {ens[t]['train_step_median_ms']:.2f} ms ({ens[t]['train_step_gflops']:.1f}, {100*ens[t]['train_step_gflops']/peak:.0f} %)"
          f"  50k inference {ens[t]['inference_50k_median_s']:.3f} s ({ens[t]['inference_gflops']:.1f}, {100*ens[t]['inference_gflops']/peak:.0f} %)"
          f"  MOPO epoch {mopo[t]['epoch_s']:.2f} s  train-demo {e2e[t]:.1f} steps/s")
if not (os.path.exists(f"{o}/torch_bench_t1.json") and os.path.exists(f"{o}/torch_bench_t2.json")):
    print(f"peers not installed ({sys.argv[2]}); mopo-rex figures only")
    sys.exit(0)
tt = {t: j(f"torch_bench_t{t}.json") for t in (1, 2)}
sb3 = j("sb3_bench_t1.json")["median_steps_per_s"]
ts = {t: tt[t]["sac"]["median_of_reps_ms"] for t in (1, 2)}
td = {t: tt[t]["dyn"]["median_of_reps_ms"] for t in (1, 2)}
ti = {t: tt[t]["inf"]["full_median_of_reps_ms"] / 1e3 for t in (1, 2)}
tepoch = {t: ts[t] * 1000 / 1e3 + 5 * ti[t] for t in (1, 2)}
def line(what, ours, peer, unit, target=None, better="<="):
    r = ours / peer
    verdict = ""
    if target is not None:
        ok = r <= target if better == "<=" else r >= target
        verdict = f"(target {better} {target}) {'ok' if ok else 'MISSED'}"
    print(f"{what:<48} mopo-rex {ours:9.3f} {unit:<5} peer {peer:9.3f} {unit:<5} ratio {r:5.2f} {verdict}")
print("\nratios (same sitting):")
line("SAC update, 1 thread vs PyTorch 1", sac[1]["median_ms"], ts[1], "ms", 0.45)
line("ensemble step, 1 thread vs PyTorch 1", ens[1]["train_step_median_ms"], td[1], "ms", 0.6)
line("50k inference, 1 thread vs PyTorch 1", ens[1]["inference_50k_median_s"], ti[1], "s", 0.4)
line("MOPO epoch, 2 threads vs PyTorch 1 loop", mopo[2]["epoch_s"], tepoch[1], "s", 0.3)
line(f"train-model epoch 100k ({steps_100k} steps), 2 vs PyTorch 2",
     steps_100k * ens[2]["train_step_median_ms"] / 1e3, steps_100k * td[2] / 1e3, "s", 0.5)
line("train-demo, 2 threads vs SB3 1 (steps/s)", e2e[2], sb3, "st/s", 2.5, ">=")
print("against PyTorch on 2 threads (no target):")
line("SAC update, 2 threads vs PyTorch 2", sac[2]["median_ms"], ts[2], "ms")
line("ensemble step, 2 threads vs PyTorch 2", ens[2]["train_step_median_ms"], td[2], "ms")
line("50k inference, 2 threads vs PyTorch 2", ens[2]["inference_50k_median_s"], ti[2], "s")
line("MOPO epoch, 2 threads vs PyTorch 2 loop", mopo[2]["epoch_s"], tepoch[2], "s")
PY
