#!/bin/bash
# GPU validation batch (device tool): 2D dam break H/40 + H/80, 3D dam break vs Kleefsman,
# hydrostatic tank to t* = 100, Taylor-Green at 100^2; first the fused/neighbour/end-to-end GPU checks.
# Usage (device machine, repo root): bash scripts/device/validation.sh $OUT
set -u
OUT=${1:-${OUT:-/tmp/out}}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
log() { echo "[$(date +%T)] $*"; }
step() { local name=$1 tmo=$2; shift 2; log "START $name"; timeout "$tmo" "$@" > "$OUT/$name.log" 2>&1; echo "rc=$?" >> "$OUT/$name.log"; log "END $name $(tail -1 $OUT/$name.log)"; }
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/gpu.txt"
step check_fused 240 python scripts/gpu_check_fused.py --out "$OUT"
step check_nbrs 120 python scripts/gpu_check_neighbors.py --quick
step check_e2e 150 python scripts/gpu_checks.py --out "$OUT"
step vdb2d 200 python scripts/validate_dam_break.py --device cuda --resolutions 40 80 --outdir /tmp/vdb --report "$OUT/validation_dam_break"
for H in 40 80; do for f in /tmp/vdb/H$H/*.png /tmp/vdb/H$H/diagnostics.csv; do [ -f "$f" ] && cp "$f" "$OUT/vdb_H${H}_$(basename $f)"; done; done
step vdb3d 180 python scripts/validate_dam_break_3d.py --device cuda --resolutions 20 40 --outdir /tmp/v3d --report "$OUT/validation_dam_break_3d"
for n in 20 40; do cp /tmp/v3d/res$n/diagnostics.csv "$OUT/v3d_res${n}_diagnostics.csv" 2>/dev/null; done
for n in 20; do
  step hydro$n 150 python -m torchsph scene=hydrostatic scene.resolution=$n scene.t_star_end=100 device=cuda output.dir=/tmp/hy/r$n output.trajectory=false output.plots=false output.progress=false
  cp /tmp/hy/r$n/diagnostics.csv "$OUT/hydro_r${n}_diagnostics.csv" 2>/dev/null
done
for n in 100; do
  step tg$n 60 python -m torchsph scene=taylor_green scene.resolution=$n device=cuda dtype=float64 output.dir=/tmp/tg/r$n output.trajectory=false output.plots=false output.progress=false
  cp /tmp/tg/r$n/diagnostics.csv "$OUT/tg_r${n}_diagnostics.csv" 2>/dev/null
done
log done
