#!/usr/bin/env bash
# The main job end to end: generate the built-in fixture (if missing) and run the whole DAG
# on it (manifests/fixture.yaml, the default manifest) through the report — it prints where
# index.html is and Table 1 — then the DAG and the cache status. A second run does no work.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --locked --bin rhpipe
./target/debug/rhpipe run "$@"
./target/debug/rhpipe dag "$@"
./target/debug/rhpipe status "$@"
