#!/usr/bin/env bash
# CI for the Python package, run from the repository root after the s3slam binary is built
# (`cargo build --release -p s3slam-cli`; the tests compare against it): a fresh venv,
# `pip install ./python` (maturin builds the native module from source), pytest.
# Needs only Python >= 3.9 with pip and venv, Rust, and PyPI/crates.io access.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV="${S3SLAM_VENV:-/tmp/s3slam-venv}"
export S3SLAM_BIN="${S3SLAM_BIN:-$PWD/target/release/s3slam}"
export S3SLAM_DATA="${S3SLAM_DATA:-$(cd .. && pwd)/shared/data}"
if [ ! -x "$S3SLAM_BIN" ]; then
  echo "error: $S3SLAM_BIN is missing; build it first: cargo build --release -p s3slam-cli" >&2
  exit 1
fi

python3 -m venv "$VENV"
PY="$VENV/bin/python"
"$PY" -m pip install --quiet --upgrade pip

t0=$(date +%s)
"$PY" -m pip install ./python
t1=$(date +%s)
"$PY" -m pip install --quiet pytest numpy
t2=$(date +%s)
rc=0
"$PY" -m pytest python/tests -v || rc=$?
t3=$(date +%s)

echo "python: pip install ./python took $((t1 - t0)) s, tests took $((t3 - t2)) s (pytest exit $rc)"
exit "$rc"
