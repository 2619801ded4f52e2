#!/usr/bin/env bash
# Every test, on a fresh machine: installs what is needed, starts a single-node Slurm for
# the cluster tests (and stops it afterwards), then `cargo test --workspace` (one profile:
# the dev profile, with dependencies optimised; see Cargo.toml).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RHPIPE_PYTHON="$PWD/.venv/bin/python"
eval "$(bash scripts/slurm.sh start)"
trap 'bash scripts/slurm.sh stop' EXIT
cargo test --locked --workspace "$@"
