#!/usr/bin/env bash
# Sets up and runs the main job on a fresh Debian 12 machine.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p runs/quickstart
./target/release/mopo-rex collect --policy random --episodes 10 --seed 0 --out runs/quickstart/random.h5
./target/release/mopo-rex data info runs/quickstart/random.h5
./target/release/mopo-rex data verify runs/quickstart/random.h5
