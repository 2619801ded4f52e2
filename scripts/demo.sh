#!/usr/bin/env bash
# The main job end to end: generate the built-in fixture (if missing) and run the whole DAG
# on it (manifests/fixture.yaml, the default manifest) through the report — it prints where
# index.html is and Table 1, with `reghead` and `reghead_fit` beside `identity` and
# `optim` — then the DAG and the cache status, and the viewer's site beside the report.
# A second run does no work.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --locked --bin rhpipe
# The learned method too, from the committed weights (stages/reghead/weights/), and
# `reghead_fit` (its prediction refined towards the surface at optim's K): the fixture
# manifest keeps the two that need no weights.
methods='register.methods=[identity,optim,reghead,reghead_fit]'
./target/debug/rhpipe run "$methods" "$@"
./target/debug/rhpipe dag "$methods" "$@"
./target/debug/rhpipe status "$methods" "$@"
# The blendshapes to look at: the viewer's site beside the report (its path and how to
# serve it: `rhpipe view serve=true` prints the URL to open).
./target/debug/rhpipe view "$methods" "$@"
