#!/usr/bin/env bash
# Sets up a fresh Debian 12 machine and runs the main job: the embedded quickstart study
# (demonstrators → datasets → V-REx ensembles → MOPO/MBPO → evaluation → report).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
./target/release/mopo-rex pipeline "$@"
