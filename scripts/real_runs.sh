#!/usr/bin/env bash
# The real (not CI-sized) runs behind the documentation's real-run results, in order. Long: run
# it in the background, e.g. `nohup bash scripts/real_runs.sh runs/real > real.log 2>&1 &`.
#   1. SAC demonstrators: softlearning to 150k steps, delayed to 100k (learning curves).
#   2. Datasets: random 100×1000, SAC-0.1M snapshot 100×1000 (+ 10-episode evaluation sets).
#   3. Ensembles with MOPO's recipe (ERM) on each 100k-row set; V-REx β = 0 / 10 on a mix.
#   4. MOPO h = 5, λ = 1 for 50k steps on the SAC-0.1M model and dataset.
#   5. Evaluation and the report.
set -euo pipefail
R=${1:-runs/real}
B=${MOPO_REX:-./target/release/mopo-rex}
mkdir -p "$R/data"
$B train-demo --out "$R/demo-softlearning-s0" --env-steps 150000 --snapshots 20000,50000,100000,150000 --flavour softlearning --seed 0 &
$B train-demo --out "$R/demo-delayed-s0" --env-steps 100000 --snapshots 20000,50000,100000 --flavour delayed --seed 0 &
wait
$B collect --policy random --episodes 100 --seed 100 --out "$R/data/random-100x1000.h5" --name random
$B collect --policy "$R/demo-softlearning-s0/snapshots/100000" --episodes 100 --seed 101 --domain 1 --out "$R/data/sac-0.1M-100x1000.h5"
$B collect --policy random --episodes 10 --seed 200 --out "$R/data/random-eval.h5" --name random
$B collect --policy "$R/demo-softlearning-s0/snapshots/100000" --episodes 10 --seed 201 --domain 1 --out "$R/data/sac-0.1M-eval.h5"
$B collect --policy "$R/demo-delayed-s0/snapshots/50000" --episodes 10 --seed 202 --domain 2 --out "$R/data/delayed-50k-eval.h5"
$B train-model --data "$R/data/random-100x1000.h5" --objective erm --seed 0 --out "$R/models/erm-random-s0" &
$B train-model --data "$R/data/sac-0.1M-100x1000.h5" --objective erm --seed 0 --out "$R/models/erm-sac0.1M-s0" &
wait
$B train-policy --model "$R/models/erm-sac0.1M-s0" --data "$R/data/sac-0.1M-100x1000.h5" --horizon 5 --lambda 1 --updates 50000 --seed 0 --out "$R/policies/mopo-sac0.1M-h5-l1-s0"
$B eval models --models "$R/models/erm-random-s0" "$R/models/erm-sac0.1M-s0" --datasets "$R/data/random-eval.h5" "$R/data/sac-0.1M-eval.h5" "$R/data/delayed-50k-eval.h5" --out "$R/eval-models"
$B eval policies --policies "$R/policies/mopo-sac0.1M-h5-l1-s0" --models "$R/models/erm-random-s0" "$R/models/erm-sac0.1M-s0" --episodes 10 --out "$R/eval-policies"
$B eval penalty --policy-run "$R/policies/mopo-sac0.1M-h5-l1-s0"
$B report "$R" --out "$R/report"
