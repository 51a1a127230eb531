#!/usr/bin/env bash
# Installs what mopo-rex needs on Debian 12 (idempotent) and builds the release binary.
#   bash scripts/setup.sh             # packages + release build
#   bash scripts/setup.sh --deps-only # packages only
set -euo pipefail
cd "$(dirname "$0")/.."

PKGS=(libmujoco-dev libhdf5-dev libclang-dev clang pkg-config)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
fi
command -v cargo >/dev/null || { echo "setup: cargo not found; install Rust (rustup) first" >&2; exit 1; }

if [ "${1:-}" != "--deps-only" ]; then
  cargo build --release --locked
fi
