#!/usr/bin/env bash
# Quick start: set up the environment, write a demo map, and exercise the format tools on it.
# Usage: bash examples/quickstart.sh [OUT_DIR]      (default: out/quickstart)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-out/quickstart}"
if [ ! -x .venv/bin/sfmap ]; then
  python3 -m venv .venv
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e '.[dev]'
fi
mkdir -p "$OUT"
.venv/bin/python examples/format_tour.py "$OUT"
.venv/bin/sfmap validate "$OUT/demo.sfmap.h5"
.venv/bin/sfmap info "$OUT/demo.sfmap.h5"
.venv/bin/sfmap convert "$OUT/demo.sfmap.h5" "$OUT/demo.sfmap.zip" --overwrite
.venv/bin/sfmap validate "$OUT/demo.sfmap.zip"
.venv/bin/sfmap frames "$OUT/demo.sfmap.zip" --csv -o "$OUT/frames.csv" --overwrite
.venv/bin/sfmap extract "$OUT/demo.sfmap.zip" drive-0000010 -o "$OUT/frames" --overwrite
echo "quick start done: outputs in $OUT"
