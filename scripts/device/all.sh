#!/bin/bash
# One device call (<= 10 min), by priority: fused-kernel check, benchmarks, 3D dam break against
# experiment, Taylor-Green 100^2, end-to-end GPU-vs-CPU check. Usage: bash scripts/device/all.sh $OUT
set -u
OUT=${1:-${OUT:-/tmp/out}}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
log() { echo "[$(date +%T)] $*"; }
step() { local name=$1 tmo=$2; shift 2; log "START $name"; timeout "$tmo" "$@" > "$OUT/$name.log" 2>&1; echo "rc=$?" >> "$OUT/$name.log"; log "END $name $(tail -1 $OUT/$name.log)"; }
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/gpu.txt"
step check_fused 150 python scripts/gpu_check_fused.py --out "$OUT"
step bench 300 python scripts/bench.py --device cuda --out "$OUT" --only ${BENCH_ONLY:-steps,case3,large,variants,pw,3d,front,split,nbrs}
step vdb3d 75 python scripts/validate_dam_break_3d.py --device cuda --resolutions 20 --outdir /tmp/v3d --report "$OUT/validation_dam_break_3d"
cp /tmp/v3d/res20/diagnostics.csv "$OUT/v3d_res20_diagnostics.csv" 2>/dev/null
step tg100 45 python -m torchsph scene=taylor_green scene.resolution=100 device=cuda dtype=float64 output.dir=/tmp/tg/r100 output.trajectory=false output.plots=false output.progress=false
cp /tmp/tg/r100/diagnostics.csv "$OUT/tg_r100_diagnostics.csv" 2>/dev/null
step check_e2e 60 python scripts/gpu_checks.py --out "$OUT"
log done
