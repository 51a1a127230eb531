#!/usr/bin/env bash
# The project's test command: installs missing system packages, then runs every test
# (unit + end-to-end through the real binary, on real MuJoCo and HDF5), once on the default
# build and once with the burn backend, whose equivalence tests check the native gradients.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --deps-only
cargo test --release --locked "$@"
# The burn build runs the tests that use burn (the rest is the same code as above).
cargo test --release --locked --features burn -- burn backend::
# The GPU path (burn on wgpu) must compile; no CI machine has a GPU to run it.
cargo check --release --locked --features burn-wgpu
# The Slurm path on a real one-node cluster: submit, requeue, resume (about 1.5 minutes).
bash scripts/slurm-check.sh
