#!/bin/bash
# GPU benchmark batch (device tool): the full scripts/bench.py set. Usage: bash scripts/device/bench.sh $OUT
set -u
OUT=${1:-${OUT:-/tmp/out}}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
timeout 580 python scripts/bench.py --device cuda --out "$OUT" --only ${BENCH_ONLY:-steps,case3,large,variants,front,3d,pw,nbrs,split} > "$OUT/bench.log" 2>&1
echo "rc=$?" >> "$OUT/bench.log"
