#!/usr/bin/env bash
# Speed, side by side on this machine: mopo-rex's benchmarks, then the peers' scripts in
# ../shared/peers (PyTorch, Stable-Baselines3, Gymnasium) when their virtual environment exists
# (python3 -m venv /tmp/peers && /tmp/peers/bin/pip install "gymnasium[mujoco]" torch
# stable-baselines3). Run it on an otherwise idle machine; results go to $OUT (default
# bench-out/). Ratios are printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-bench-out}
mkdir -p "$OUT"
B=./target/release/mopo-rex
PEERS=${PEERS:-../shared/peers}
PY=${PY:-/tmp/peers/bin/python}
REPS=${REPS:-1}

$B bench env --json | tee "$OUT/env.json"
$B bench sac --json | tee "$OUT/sac.json"
$B bench ensemble --json | tee "$OUT/ensemble.json"
$B bench mopo-epoch --json | tee "$OUT/mopo_epoch.json"
# End to end: 5000 env steps + 5000 updates after 1000 warm-up steps, as sb3_bench.py measures.
rm -rf "$OUT/demo-e2e"
$B train-demo --out "$OUT/demo-e2e" --env-steps 6000 --snapshots 6000 --set train.warmup_steps=1000 \
  --set train.eval_every=0 --set train.log_every=1000 > /dev/null
python3 - "$OUT" <<'PY'
import csv, json, sys
rows = list(csv.DictReader(open(f"{sys.argv[1]}/demo-e2e/metrics.csv")))
w = {int(r["step"]): float(r["wall_s"]) for r in rows}
sps = 4000 / (w[5000] - w[1000])
json.dump({"env_steps_per_s_after_warmup": sps}, open(f"{sys.argv[1]}/train_demo_e2e.json", "w"))
print(f"train-demo end to end: {sps:.1f} env steps/s after warm-up (1 thread)")
PY

if [ -x "$PY" ] && [ -d "$PEERS" ]; then
  (cd "$PEERS" && OUT="$(cd - >/dev/null; cd "$OUT"; pwd)" "$PY" torch_bench.py --threads 1 --reps "$REPS" > /dev/null)
  (cd "$PEERS" && OUT="$(cd - >/dev/null; cd "$OUT"; pwd)" "$PY" sb3_bench.py --threads 1 --reps "$REPS" > /dev/null)
  python3 - "$OUT" <<'PY'
import json, sys
o = sys.argv[1]
j = lambda n: json.load(open(f"{o}/{n}"))
t, sb3 = j("torch_bench_t1.json"), j("sb3_bench_t1.json")
sac, ens, mopo, e2e = j("sac.json"), j("ensemble.json"), j("mopo_epoch.json"), j("train_demo_e2e.json")
torch_sac = t["sac"]["median_of_reps_ms"]
torch_dyn = t["dyn"]["median_of_reps_ms"]
torch_inf = t["inf"]["full_median_of_reps_ms"] / 1e3
torch_epoch = torch_sac * 1000 / 1e3 + 5 * torch_inf
print(f"SAC update:        mopo-rex {sac['median_ms']:.2f} ms  PyTorch {torch_sac:.2f} ms  ratio {sac['median_ms']/torch_sac:.2f} (target <= 0.5)")
print(f"ensemble step:     mopo-rex {ens['train_step_median_ms']:.2f} ms  PyTorch {torch_dyn:.2f} ms  ratio {ens['train_step_median_ms']/torch_dyn:.2f} (target <= 1.0)")
print(f"50k inference:     mopo-rex {ens['inference_50k_median_s']:.3f} s  PyTorch {torch_inf:.3f} s  ratio {ens['inference_50k_median_s']/torch_inf:.2f} (target <= 0.5)")
print(f"MOPO epoch:        mopo-rex {mopo['epoch_s']:.2f} s  PyTorch (1000 updates + 5 passes) {torch_epoch:.2f} s  ratio {mopo['epoch_s']/torch_epoch:.2f} (target <= 0.5)")
print(f"train-demo e2e:    mopo-rex {e2e['env_steps_per_s_after_warmup']:.1f} steps/s  SB3 {sb3['median_steps_per_s']:.1f} steps/s  ratio {e2e['env_steps_per_s_after_warmup']/sb3['median_steps_per_s']:.2f} (target >= 2)")
PY
else
  echo "peers not installed ($PY); mopo-rex figures only"
fi
