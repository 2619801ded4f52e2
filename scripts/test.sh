#!/usr/bin/env bash
# Every test, on a fresh machine: installs what is needed, then `cargo test --workspace`
# (one profile: the dev profile, with dependencies optimised; see Cargo.toml).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RHPIPE_PYTHON="$PWD/.venv/bin/python"
cargo test --locked --workspace "$@"
