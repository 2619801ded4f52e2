#!/usr/bin/env bash
# Every test, on a fresh machine: installs what is needed, starts a single-node Slurm for
# the cluster tests (and stops it afterwards), then every test of the workspace (one profile:
# the dev profile, with dependencies optimised; see Cargo.toml).
set -euo pipefail
cd "$(dirname "$0")/.."
# What compiling needs first; the rest (Chromium, Node.js and Python tools, the LPIPS
# weights, Slurm: ~2 min of downloads on a fresh machine) installs while the test binaries
# compile, and is waited for before they run.
bash scripts/setup.sh build
mkdir -p target
(bash scripts/setup.sh tools && bash scripts/slurm.sh install) >target/setup-tools.log 2>&1 &
tools=$!
# Formatting (rustfmt.toml) and lints ([workspace.lints] in Cargo.toml): a warning fails.
cargo fmt --all --check
# Clippy is the compiler of the workspace's own crates for every build below (what `cargo
# clippy` sets up, in build mode): the lints come with the test build, of every target and
# of the no-torch build too, instead of a `cargo clippy` that type-checks every dependency a
# second time (~7 min of CI on 2 cores). A plain `cargo build` afterwards rebuilds only the
# workspace's crates.
RUSTC_WORKSPACE_WRAPPER="$(command -v clippy-driver)" \
  || { echo "test.sh: clippy-driver not found (rustup component add clippy)" >&2; exit 1; }
export RUSTC_WORKSPACE_WRAPPER
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
export RHPIPE_PYTHON="$PWD/.venv/bin/python"
cargo test --locked --workspace --no-run
wait "$tools" || { cat target/setup-tools.log >&2; echo "test.sh: installing the test tools failed" >&2; exit 1; }
eval "$(bash scripts/slurm.sh start)"
trap 'bash scripts/slurm.sh stop' EXIT
# Every test binary of the workspace, three at a time (scripts/run_tests.py: `cargo test`'s
# binaries one by one leave a core idle); arguments go to each binary (a name filter, ...).
python3 scripts/run_tests.py "$@"
# The orchestrator without libtorch (cargo feature `torch` off): it must build, link no
# libtorch, and run a small fixture's DAG through evaluate and the report (`identity` at
# 64 px: ~8 s; in its own folder, so the demo's fixture and report stay), whose LPIPS
# column says the build has none; then the default binary the tests ran is put back (a copy:
# rebuilding it in the dev profile costs a fresh clone a minute, the test build's is another
# profile's).
notorch="$(mktemp -d)"
cp target/debug/rhpipe "$notorch/rhpipe-torch"
cargo build --locked --no-default-features --bin rhpipe
if ldd target/debug/rhpipe | grep -q libtorch; then echo "test.sh: the no-torch build links libtorch" >&2; exit 1; fi
fx="$notorch/fx"
notorch_out="$(./target/debug/rhpipe run stage=report cache="$notorch/cache" report.out="$notorch/report" \
  fixture.out="$fx" fixture.identities=4 fixture.resolution=40 fixture.image_size=64 ingest.root="$fx/release" \
  import.root="$fx/meshes" "filter.annotations=[$fx/annotations.csv]" register.ground_truth="$fx/ground_truth" \
  'register.methods=[identity]' evaluate.image_size=64 2>&1)" \
  || { echo "$notorch_out" >&2; echo "test.sh: the no-torch build failed on the fixture DAG" >&2; exit 1; }
if ! grep -q 'LPIPS missing: this rhpipe was built without the `torch` feature' <<<"$notorch_out"; then
  echo "$notorch_out" >&2; echo "test.sh: the no-torch build does not report LPIPS as unavailable" >&2; exit 1
fi
# (Removed first: the file is a hard link to cargo's own copy of the no-torch build.)
rm -f target/debug/rhpipe && mv "$notorch/rhpipe-torch" target/debug/rhpipe
rm -rf "$notorch"
