#!/usr/bin/env bash
# Speed, side by side on this machine: mopo-rex's benchmarks, each followed by its peer's
# measurement in PyTorch or Stable-Baselines3 (the scripts in benches/peers/, whose README.md
# says what each measures), then every ratio of the speed targets at 1 and 2 threads.
# Run it on an otherwise idle machine:
#   bash scripts/bench.sh                        # results in bench-out/ (OUT names another)
#   OUT=bench-out-3 ROUNDS=3 bash scripts/bench.sh
#   PEERS=0 bash scripts/bench.sh                # mopo-rex's figures alone
#   bash scripts/bench.sh setup                  # only make the peers' environment ready
# The peers run in a virtual environment in target/peers-venv (PEERS_VENV names another
# folder), which the script creates on first use (python3 -m venv, then pip install -r
# benches/peers/requirements.txt, with torch first from PyTorch's CPU wheel index, TORCH_INDEX,
# or from PyPI where that cannot be reached) and brings up to date when requirements.txt
# changes. Where python3 lacks venv's pip it installs python3-venv with apt-get as root, and
# otherwise says what to install.
# ROUNDS=N repeats the timed part N times (into $OUT/round1..N) and prints each ratio's median
# over the rounds beside every round's value: on a noisy host, figures taken minutes apart move
# by 10-20 %. Within a round each mopo-rex figure is taken right before its peer's. REPS=N
# repeats each peer measurement N times within a round (their median). MEMORY=1 adds the memory
# figures (a 1M-row set). BENCH_NO_WAIT=1 skips every wait for an idle machine; QUICK=1 runs
# every part with a few iterations, to check the script and the peers' environment (its figures
# mean nothing).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${OUT:-bench-out}
# B: the binary (a build with --no-default-features has no AVX-512 GEMM; MOPO_REX_ISA=avx2
# caps the element-wise kernels, and is passed on from the environment).
B=${B:-./target/release/mopo-rex}
PEERS=${PEERS:-1}
PEERS_DIR=$ROOT/benches/peers
PEERS_VENV=${PEERS_VENV:-target/peers-venv}
case $PEERS_VENV in /*) ;; *) PEERS_VENV=$ROOT/$PEERS_VENV ;; esac
PY=$PEERS_VENV/bin/python
TORCH_INDEX=${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
REPS=${REPS:-1}
ROUNDS=${ROUNDS:-1}
QUICK=${QUICK:-0}

# The counts of each part: the peers' (torch_bench.py, sb3_bench.py), or a few under QUICK=1.
# E2E_*: train-demo's env steps, warm-up steps and the logged steps its rate is read between.
if [ "$QUICK" = 1 ]; then
  ENV_ARGS=(--steps 2000 --repeats 1)
  SAC_ARGS=(--updates 20 --warmup 2)
  ENS_ARGS=(--steps 20 --warmup 2 --reps 2 --warmup-reps 1 --rows 5000)
  EPOCH_ARGS=(--rollout-batch 2000 --updates 20)
  E2E_STEPS=600 E2E_WARMUP=100 E2E_LOG=100 E2E_FROM=100 E2E_TO=500
  MEM_EPISODES=5 MEM_SET=random-quick.h5 MEM_UPDATES=50 MEM_LABEL="quick dataset (5 episodes)"
  PEER_ARGS=(--quick)
else
  ENV_ARGS=() SAC_ARGS=() ENS_ARGS=() EPOCH_ARGS=()
  E2E_STEPS=6000 E2E_WARMUP=1000 E2E_LOG=1000 E2E_FROM=1000 E2E_TO=5000
  MEM_EPISODES=1000 MEM_SET=random-1M.h5 MEM_UPDATES=5000 MEM_LABEL="1M-row dataset"
  PEER_ARGS=()
fi

# setup_peers: the peers' virtual environment, made (or brought up to date) from requirements.txt.
setup_peers() {
  local req=$PEERS_DIR/requirements.txt
  if [ -x "$PY" ] && cmp -s "$req" "$PEERS_VENV/requirements.txt"; then return 0; fi
  echo "peers: preparing $PEERS_VENV from benches/peers/requirements.txt"
  if ! "$PY" -m pip --version > /dev/null 2>&1; then
    if ! python3 -m venv "$PEERS_VENV"; then
      # Debian and Ubuntu ship venv's pip (ensurepip) apart, in python3-venv.
      if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        echo "peers: installing python3-venv"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv
        python3 -m venv "$PEERS_VENV"
      else
        echo "bench: python3 cannot make a virtual environment here; install python3-venv" \
          "(sudo apt-get install python3-venv), or run with PEERS=0 for mopo-rex's figures alone" >&2
        exit 1
      fi
    fi
  fi
  local pip=("$PY" -m pip install --no-cache-dir --disable-pip-version-check)
  local torch_req
  torch_req=$(grep -E '^torch[=<>~!]' "$req")
  # torch's CPU-only build where the index answers; otherwise requirements.txt takes PyPI's.
  if ! "${pip[@]}" --retries 1 --index-url "$TORCH_INDEX" "$torch_req"; then
    echo "peers: no $torch_req from $TORCH_INDEX; taking PyPI's build (with CUDA libraries, several GB)"
  fi
  "${pip[@]}" -r "$req"
  cp "$req" "$PEERS_VENV/requirements.txt"
}
have_peers() { [ "$PEERS" != 0 ]; }
if [ $# -gt 0 ] && [ "$1" != setup ]; then
  echo "usage: bash scripts/bench.sh [setup]   (settings in the environment: see the top of this script)" >&2
  exit 2
fi
if [ "${1:-}" = setup ]; then
  setup_peers
  "$PY" -c "import torch, stable_baselines3, gymnasium, mujoco; print('peers: torch', torch.__version__, '| stable-baselines3', stable_baselines3.__version__, '| gymnasium', gymnasium.__version__, '| mujoco', mujoco.__version__)"
  exit 0
fi
mkdir -p "$OUT"
have_peers && setup_peers

echo "machine: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores, $(uname -sr); MOPO_REX_ISA=${MOPO_REX_ISA:-unset}"
$B bench env "${ENV_ARGS[@]}" --json | tee "$OUT/env.json"
# Each measurement of mopo-rex waits for an idle machine as the peers' scripts do before each of
# theirs (benches/peers/hostload.py: 1-min load < 1.2, 5-s CPU busy < 25 %), and each is
# followed by its peer: a ratio's two sides minutes apart would carry the host's drift (10-20 %
# here).
idle() { python3 "$PEERS_DIR/hostload.py" wait 2>/dev/null || sleep 5; }
# peer NAME SCRIPT ARGS...: runs a peer script in $R/NAME/, its results there (and MuJoCo's
# MUJOCO_LOG.TXT, which lands in the working folder).
peer() {
  local name=$1 script=$2; shift 2
  mkdir -p "$R/$name"
  (cd "$R/$name" && OUT=. "$PY" "$PEERS_DIR/$script" "$@" "${PEER_ARGS[@]}" > /dev/null)
}
dirs=()
for r in $(seq "$ROUNDS"); do
  R="$OUT"
  [ "$ROUNDS" -gt 1 ] && R="$OUT/round$r" && echo "round $r of $ROUNDS"
  mkdir -p "$R"
  dirs+=("$R")
  # 1 thread: the SAC update, then the ensemble step and inference, each beside its peer.
  idle; $B bench sac "${SAC_ARGS[@]}" --threads 1 --json | tee "$R/sac_t1.json"
  have_peers && peer torch-sac-t1 torch_bench.py --threads 1 --which sac --reps "$REPS"
  idle; $B bench ensemble "${ENS_ARGS[@]}" --threads 1 --json | tee "$R/ensemble_t1.json"
  have_peers && peer torch-dyn-t1 torch_bench.py --threads 1 --which dyn,inf --reps "$REPS"
  # The MOPO epoch on 2 threads, right after the PyTorch 1-thread figures its peer loop is
  # made of; on 1 thread for reference.
  idle; $B bench mopo-epoch "${EPOCH_ARGS[@]}" --threads 2 --json | tee "$R/mopo_epoch_t2.json"
  idle; $B bench mopo-epoch "${EPOCH_ARGS[@]}" --threads 1 --json | tee "$R/mopo_epoch_t1.json"
  # 2 threads: SAC, ensemble step and inference, then PyTorch's on 2 threads.
  idle; $B bench sac "${SAC_ARGS[@]}" --threads 2 --json | tee "$R/sac_t2.json"
  idle; $B bench ensemble "${ENS_ARGS[@]}" --threads 2 --json | tee "$R/ensemble_t2.json"
  have_peers && peer torch-t2 torch_bench.py --threads 2 --reps "$REPS"
  # Whether the two threads still had two physical cores after PyTorch's run (each mopo-rex
  # 2-thread figure reads this before and after itself): a VM's two virtual CPUs are at times
  # two hardware threads of one core, and then two threads have one core's FMA units.
  $B bench fma --threads 2 --json > "$R/fma_t2_after_peer.json"
  # End to end: 5000 env steps + 5000 updates after 1000 warm-up steps, as sb3_bench.py measures
  # (the rate is read between the logged steps 1000 and 5000).
  for t in 1 2; do
    rm -rf "$R/demo-e2e-t$t"
    idle
    $B train-demo --out "$R/demo-e2e-t$t" --threads $t --env-steps $E2E_STEPS --snapshots $E2E_STEPS \
      --set train.warmup_steps=$E2E_WARMUP --set train.eval_every=0 --set train.log_every=$E2E_LOG > /dev/null
  done
  have_peers && peer sb3-t1 sb3_bench.py --threads 1 --reps "$REPS"
  python3 - "$R" "$E2E_FROM" "$E2E_TO" <<'PY'
import csv, json, os, sys
r, a, b = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
for t in (1, 2):
    rows = list(csv.DictReader(open(f"{r}/demo-e2e-t{t}/metrics.csv")))
    w = {int(x["step"]): float(x["wall_s"]) for x in rows}
    sps = (b - a) / (w[b] - w[a])
    json.dump({"env_steps_per_s_after_warmup": sps}, open(f"{r}/train_demo_e2e_t{t}.json", "w"))
    print(f"train-demo end to end: {sps:.1f} env steps/s after warm-up ({t} thread(s))")
# The peers' pieces, merged into the files of one run of each script.
if os.path.isdir(f"{r}/torch-sac-t1"):
    t1 = json.load(open(f"{r}/torch-sac-t1/torch_bench_t1.json"))
    t1.update({k: v for k, v in json.load(open(f"{r}/torch-dyn-t1/torch_bench_t1.json")).items()
               if k in ("dyn", "inf")})
    json.dump(t1, open(f"{r}/torch_bench_t1.json", "w"), indent=1)
    for src, name in (("torch-t2", "torch_bench_t2.json"), ("sb3-t1", "sb3_bench_t1.json")):
        os.replace(f"{r}/{src}/{name}", f"{r}/{name}")
PY
done

# Memory (MEMORY=1): a 1M-row dataset in memory against its arrays, and the peak resident set
# of train-model on it (one epoch) and of a train-policy run (5 epochs: the model pool full).
if [ "${MEMORY:-0}" = 1 ]; then
  [ -f "$OUT/$MEM_SET" ] || $B collect --policy random --episodes $MEM_EPISODES --seed 5 --out "$OUT/$MEM_SET" > /dev/null
  $B bench memory --data "$OUT/$MEM_SET" --json | tee "$OUT/memory.json"
  rm -rf "$OUT/model-1M" "$OUT/policy-mem"
  $B train-model --data "$OUT/$MEM_SET" --out "$OUT/model-1M" --threads 1 --set train.max_epochs=1 > /dev/null
  $B train-policy --model "$OUT/model-1M" --data "$OUT/$MEM_SET" --out "$OUT/policy-mem" --threads 1 \
    --updates $MEM_UPDATES --set mopo.eval_episodes=1 > /dev/null
  python3 - "$OUT" "$MEM_LABEL" <<'PY'
import json, sys
o, label = sys.argv[1], sys.argv[2]
m = json.load(open(f"{o}/memory.json"))
print(f"{label}: arrays {m['array_mib']:.0f} MiB, resident {m['resident_mib']:.0f} MiB ({m['resident_over_arrays']:.2f}x, target <= 1.2)")
for d in ("model-1M", "policy-mem"):
    r = json.load(open(f"{o}/{d}/run.json"))
    print(f"peak RSS {r['kind']:<12} {r['peak_rss_mib']:.0f} MiB ({d})")
PY
fi

python3 - "$PEERS" "${dirs[@]}" <<'PY'
import json, os, statistics, sys
peers, dirs = sys.argv[1], sys.argv[2:]
j = lambda o, n: json.load(open(f"{o}/{n}"))
m = j(dirs[0], "sac_t1.json")["machine"]
print(f"\nmachine: {m['cpu']} ({m['cores']} cores); kernels: element-wise {m['elementwise_isa']}, "
      f"GEMM {m['gemm_isa']}; SGEMM {m['sgemm_n']}³ peak {m['sgemm_peak_gflops']:.1f} GFLOP/s (1 thread)"
      + (f"; FMA ceiling {m['fma_peak_gflops']:.1f} GFLOP/s" if "fma_peak_gflops" in m else ""))
# A train-model epoch on 100k rows: each member's bootstrap of the 99k training rows (the
# holdout is 20 % capped at 1000 rows) in minibatches of 256, i.e. this many ensemble steps;
# estimated from the step time (holdout evaluation left out).
steps_100k = -(-99_000 // 256)
rounds = []
shared_rounds = []
p10s = []
for o in dirs:
    f = {}
    sac = {t: j(o, f"sac_t{t}.json") for t in (1, 2)}
    ens = {t: j(o, f"ensemble_t{t}.json") for t in (1, 2)}
    mopo = {t: j(o, f"mopo_epoch_t{t}.json") for t in (1, 2)}
    e2e = {t: j(o, f"train_demo_e2e_t{t}.json")["env_steps_per_s_after_warmup"] for t in (1, 2)}
    # Each figure against the SGEMM peak its own process measured (the host's speed drifts).
    pk = lambda d: d["machine"]["sgemm_peak_gflops"]
    print(f"\nmopo-rex in {o} (GFLOP/s and % of the 1-thread SGEMM peak measured beside it):")
    for t in (1, 2):
        print(f"  {t} thread(s): SAC update {sac[t]['median_ms']:.2f} ms ({sac[t]['update_gflops']:.1f}, {100*sac[t]['update_gflops']/pk(sac[t]):.0f} % of {pk(sac[t]):.0f})"
              f"  ensemble step {ens[t]['train_step_median_ms']:.2f} ms ({ens[t]['train_step_gflops']:.1f}, {100*ens[t]['train_step_gflops']/pk(ens[t]):.0f} % of {pk(ens[t]):.0f})"
              f"  50k inference {ens[t]['inference_50k_median_s']:.3f} s ({ens[t]['inference_gflops']:.1f}, {100*ens[t]['inference_gflops']/pk(ens[t]):.0f} %)"
              f"  MOPO epoch {mopo[t]['epoch_s']:.2f} s  train-demo {e2e[t]:.1f} steps/s")
    if not (os.path.exists(f"{o}/torch_bench_t1.json") and os.path.exists(f"{o}/torch_bench_t2.json")):
        continue
    # The 2-thread FMA ceiling around each 2-thread figure, in units of the 1-thread one.
    probes = [("SAC", sac[2]["machine"]), ("ensemble", ens[2]["machine"]),
              ("MOPO epoch", mopo[2]["machine"])]
    if os.path.exists(f"{o}/fma_t2_after_peer.json"):
        probes.append(("after PyTorch's 2-thread run", j(o, "fma_t2_after_peer.json")))
    shared = {name: bool(pm.get("shared_cores")) for name, pm in probes}
    if any("fma_together_gflops" in pm for _, pm in probes):
        print("  2 threads' FMA ceiling at once (× 1 thread's), before / after each: " + "; ".join(
            f"{name} " + " / ".join(f"{g / pm['fma_peak_gflops']:.2f}" for g in pm.get("fma_together_gflops", []))
            for name, pm in probes)
            + (" (under 1.5: the two threads shared a physical core)" if any(shared.values()) else ""))
    # The train-model ratio's two sides: our ensemble step and PyTorch's 2-thread run after it.
    shared_round = shared.get("ensemble", False) or shared.get("after PyTorch's 2-thread run", False)
    tt = {t: j(o, f"torch_bench_t{t}.json") for t in (1, 2)}
    sb3 = j(o, "sb3_bench_t1.json")["median_steps_per_s"]
    ts = {t: tt[t]["sac"]["median_of_reps_ms"] for t in (1, 2)}
    td = {t: tt[t]["dyn"]["median_of_reps_ms"] for t in (1, 2)}
    ti = {t: tt[t]["inf"]["full_median_of_reps_ms"] / 1e3 for t in (1, 2)}
    tepoch = {t: ts[t] * 1000 / 1e3 + 5 * ti[t] for t in (1, 2)}
    # The quietest tenth of each side's 2-thread steps: what the host's bursts move least.
    p10s.append((ens[2]["train_step_p10_ms"],
                 statistics.median(run["p10_ms"] for run in tt[2]["dyn"]["runs"])))
    # (label, ours, peer, unit, target, better)
    shared_rounds.append(shared_round)
    rounds.append([
        ("SAC update, 1 thread vs PyTorch 1", sac[1]["median_ms"], ts[1], "ms", 0.45, "<="),
        ("ensemble step, 1 thread vs PyTorch 1", ens[1]["train_step_median_ms"], td[1], "ms", 0.6, "<="),
        ("50k inference, 1 thread vs PyTorch 1", ens[1]["inference_50k_median_s"], ti[1], "s", 0.4, "<="),
        ("MOPO epoch, 2 threads vs PyTorch 1 loop", mopo[2]["epoch_s"], tepoch[1], "s", 0.3, "<="),
        (f"train-model epoch 100k ({steps_100k} steps), 2 vs PyTorch 2",
         steps_100k * ens[2]["train_step_median_ms"] / 1e3, steps_100k * td[2] / 1e3, "s", 0.5, "<="),
        ("train-demo, 2 threads vs SB3 1 (steps/s)", e2e[2], sb3, "st/s", 2.5, ">="),
        ("SAC update, 2 threads vs PyTorch 2", sac[2]["median_ms"], ts[2], "ms", None, ""),
        ("ensemble step, 2 threads vs PyTorch 2", ens[2]["train_step_median_ms"], td[2], "ms", None, ""),
        ("50k inference, 2 threads vs PyTorch 2", ens[2]["inference_50k_median_s"], ti[2], "s", None, ""),
        ("MOPO epoch, 2 threads vs PyTorch 2 loop", mopo[2]["epoch_s"], tepoch[2], "s", None, ""),
    ])
if not rounds:
    print("no peer figures" + (" (PEERS=0)" if peers == "0" else "") + "; mopo-rex figures only")
    sys.exit(0)
print(f"\nratios (each round's figures measured together; {len(rounds)} round(s), the median of their ratios):")
for i, (what, ours, peer, unit, target, better) in enumerate(rounds[0]):
    if i == 6:
        print("against PyTorch on 2 threads (no target):")
    rs = [r[i][1] / r[i][2] for r in rounds]
    r = statistics.median(rs)
    verdict = ""
    if target is not None:
        ok = r <= target if better == "<=" else r >= target
        verdict = f"(target {better} {target}) {'ok' if ok else 'MISSED'}"
    two = "PyTorch 2" in what
    mark = lambda k: "s" if two and shared_rounds[k] else ""
    each = f"  rounds: {' '.join(f'{x:.2f}{mark(k)}' for k, x in enumerate(rs))}" if len(rs) > 1 else ""
    print(f"{what:<48} mopo-rex {ours:9.3f} {unit:<5} peer {peer:9.3f} {unit:<5} ratio {r:5.2f} {verdict}{each}")
if len(rounds) > 1:
    print("(the mopo-rex and peer columns are round 1's)")
rp = [o / p for o, p in p10s]
print(f"2-thread ensemble step, p10 against PyTorch's p10 (no target; the quietest tenth of each "
      f"side's steps): ratio {statistics.median(rp):.2f}"
      + (f"  rounds: {' '.join(f'{x:.2f}' for x in rp)}" if len(rp) > 1 else "")
      + f"  (round 1: {p10s[0][0]:.2f} ms against {p10s[0][1]:.2f} ms)")
if any(shared_rounds):
    print("s: a round where a reading of the two threads' FMA ceiling at once, around the ensemble "
          "step or after PyTorch's 2-thread run, fell under 1.5 × one thread's: the two virtual "
          "CPUs shared a physical core for part of that round at least (60-ms readings; the "
          "host moves them within seconds, so an unmarked round may have shared one too)")
PY
