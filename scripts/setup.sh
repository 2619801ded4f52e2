#!/usr/bin/env bash
# Installs what rhpipe's build, demo and tests need on a fresh Debian machine (as root),
# from the package registries only. Idempotent: a second run does nothing new.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: Embree 3 for the renderer (Debian 12 ships 3.13.5).
APT_PACKAGES=(libembree-dev)
missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq "${missing[@]}"
fi

# Python tools for the interoperability tests (outputs must open in pyarrow, polars and
# duckdb unchanged) and the Python reference of the benchmarks; pinned, in .venv.
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import pyarrow, polars, duckdb, PIL" 2>/dev/null; then
  .venv/bin/pip install -q --disable-pip-version-check -r scripts/requirements.txt
fi
