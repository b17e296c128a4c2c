#!/bin/bash
# One device call (<= 10 min), by priority: fused-kernel check, benchmarks, 3D dam break against
# experiment, Taylor-Green 100^2, end-to-end GPU-vs-CPU check. Usage: bash scripts/device/all.sh $OUT
# The device tool returns at most 8 files, so $OUT holds only the result files (benchmarks.json/.md,
# gpu_check_fused.json, gpu_checks.json, validation_dam_break_3d.json/.md) and logs.tar.gz, which
# every step refreshes (all logs, CSVs, pictures and side files): whatever the call's time limit cuts
# off, what ran so far comes back.
set -u
OUT=${1:-${OUT:-/tmp/out}}
W=/tmp/devwork
mkdir -p "$OUT" "$W"
export PYTHONUNBUFFERED=1
log() { echo "[$(date +%T)] $*"; }
pack() { tar -czf "$OUT/logs.tar.gz.tmp" -C "$W" . 2>/dev/null && mv "$OUT/logs.tar.gz.tmp" "$OUT/logs.tar.gz"; }
step() { local name=$1 tmo=$2; shift 2; log "START $name"; timeout "$tmo" "$@" > "$W/$name.log" 2>&1; echo "rc=$?" >> "$W/$name.log"; log "END $name $(tail -1 $W/$name.log)"; pack; }
keep() { for f in "$@"; do [ -f "$W/$f" ] && cp "$W/$f" "$OUT/$f"; done; pack; }
nvidia-smi --query-gpu=name,memory.total --format=csv > "$W/gpu.txt"
step check_fused 150 python scripts/gpu_check_fused.py --out "$W"
keep gpu_check_fused.json
step bench 300 python scripts/bench.py --device cuda --out "$W" --only ${BENCH_ONLY:-steps,case3,large,variants,pw,3d,front,split,nbrs}
keep benchmarks.json benchmarks.md
step vdb3d 90 python scripts/validate_dam_break_3d.py --device cuda --resolutions 20 --outdir /tmp/v3d --report "$W/validation_dam_break_3d"
cp /tmp/v3d/res20/diagnostics.csv "$W/v3d_res20_diagnostics.csv" 2>/dev/null
keep validation_dam_break_3d.json validation_dam_break_3d.md
step tg100 90 python -m torchsph scene=taylor_green scene.resolution=100 device=cuda dtype=float64 output.dir=/tmp/tg/r100 output.trajectory=false output.plots=false output.progress=false
cp /tmp/tg/r100/diagnostics.csv "$W/tg_r100_diagnostics.csv" 2>/dev/null; pack
step check_e2e 90 python scripts/gpu_checks.py --out "$W"
keep gpu_checks.json
log done
