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
# Node.js + npm for the Khronos glTF validator the export test runs (any install will do:
# Debian's packages only when the commands are missing).
command -v node >/dev/null 2>&1 || missing+=(nodejs)
command -v npm >/dev/null 2>&1 || missing+=(npm)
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
# The golden metric values' references (scikit-image, scipy) come from tests/golden.
if ! .venv/bin/python -c "import pyarrow, polars, duckdb, PIL, skimage, scipy" 2>/dev/null; then
  .venv/bin/pip install -q --disable-pip-version-check -r scripts/requirements.txt -r tests/golden/requirements.txt
fi

# The Khronos glTF validator (npm `gltf-validator`, pinned) for the blendshape export test.
if [ ! -f .tools/node_modules/gltf-validator/package.json ]; then
  npm install --silent --no-audit --no-fund --prefix .tools gltf-validator@2.0.0-dev.3.10 >/dev/null
fi
