#!/usr/bin/env bash
# The main job end to end on the committed sample release: ingest, then show the table.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --locked --bin rhpipe
./target/debug/rhpipe run manifest=manifests/reghead-samples.yaml stage=catalog "$@"
./target/debug/rhpipe dag manifest=manifests/reghead-samples.yaml "$@"
./target/debug/rhpipe show manifest=manifests/reghead-samples.yaml stage=ingest limit=5 "$@"
