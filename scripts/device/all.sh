#!/bin/bash
# Device calls (<= 10 min each). Usage: bash scripts/device/all.sh $OUT STEP [STEP ...]
# BUDGET=s caps the whole call (each step's timeout is cut to what is left); bench takes what is
# left minus BENCH_RESERVE unless BENCH_TMO is set.
# Steps: build (torchsph's CUDA extensions, the two in parallel: put it first on a fresh machine, BUILD_TMO,
# default 420 s;
# the other steps then load the cached build in seconds), tc_build (torch-cluster's radius op, in the
# background), check_fused, vdb3d, bench, sw_db, sw_tg, sw_pw (GPU multiruns for
# scripts/speed_vs_error.py), hydro, kcount, check_e2e. Default: all but hydro and kcount, in that order.
# On 2026-12-15 a call without the build step lost every step: the first step's 100 s ran out inside
# the nvcc build, and torch's stale lock file then hung every later load (torchsph.cuda_ext.build_lock
# now removes such a lock). The parallel build took 68 s on a fresh H100 machine (2026-12-15 18:27 UTC:
# neighbours 52 s, interactions 61 s).
# The device tool returns at most 8 files, so $OUT holds only the result files and logs.tar.gz,
# which every step refreshes (all logs, CSVs, pictures and side files): whatever the call's time
# limit cuts off, what ran so far comes back. A failed step prints its log's tail to stdout.
set -u
OUT=${1:-${OUT:-/tmp/out}}
shift || true
STEPS=${*:-build tc_build check_fused vdb3d bench sw_db sw_tg sw_pw check_e2e}
W=/tmp/devwork
mkdir -p "$OUT" "$W"
export PYTHONUNBUFFERED=1
log() { echo "[$(date +%T)] $*"; }
pack() { tar -czf "$OUT/logs.tar.gz.tmp" -C "$W" . 2>/dev/null && mv "$OUT/logs.tar.gz.tmp" "$OUT/logs.tar.gz"; }
END=$((SECONDS + ${BUDGET:-100000}))  # BUDGET: seconds for the whole call; no step runs past it
left() { echo $((END - SECONDS)); }
step() {
  local name=$1 tmo=$2; shift 2
  [ "$tmo" -gt "$(left)" ] && tmo=$(left)
  [ "$tmo" -lt 15 ] && { log "SKIP $name (no time left)"; return; }
  log "START $name (timeout ${tmo}s)"
  timeout "$tmo" "$@" > "$W/$name.log" 2>&1; local rc=$?
  echo "rc=$rc" >> "$W/$name.log"; log "END $name rc=$rc"
  [ $rc -ne 0 ] && { echo "---- tail of $name.log"; tail -40 "$W/$name.log"; echo "----"; }
  pack
}
keep() { for f in "$@"; do [ -f "$W/$f" ] && cp "$W/$f" "$OUT/$f"; done; pack; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$W/gpu.txt"; cat "$W/gpu.txt"
SITE=${SITE:-/tmp/site}
for s in $STEPS; do case $s in
build)  # the two extensions in parallel (separate build directories, so separate torch locks)
  step build ${BUILD_TMO:-420} env TORCHSPH_VERBOSE_BUILD=${TORCHSPH_VERBOSE_BUILD:-0} python -c "
import time
from concurrent.futures import ProcessPoolExecutor
def one(what):
    from torchsph import cuda_ext, fused
    t = time.perf_counter()
    cuda_ext.load() if what == 'neighbours' else fused.load(cuda=True)
    return what + ' extension ready in ' + str(round(time.perf_counter() - t, 1)) + ' s'
if __name__ == '__main__':
    with ProcessPoolExecutor(2) as ex:
        for line in ex.map(one, ['neighbours', 'interactions']): print(line, flush=True)
"
  cat "$W/build.log" ;;
tc_build)  # ~1-2 min of nvcc; runs beside the correctness steps, finished before bench times anything
  log "START tc_build (background)"
  ( python scripts/device/build_torch_cluster_radius.py --sdist .whl/torch_cluster-1.6.3.tar.gz --target "$SITE" \
      > "$W/tc_build.log" 2>&1; echo "rc=$?" >> "$W/tc_build.log" ) &
  TC_PID=$! ;;
check_fused)
  step check_fused ${FUSED_TMO:-150} python scripts/gpu_check_fused.py --out "$W" --tpr ${FUSED_TPR:-1,2,4,8}
  keep gpu_check_fused.json ;;
vdb3d)
  step vdb3d ${V3D_TMO:-200} python scripts/validate_dam_break_3d.py --device cuda --resolutions ${V3D_RES:-20} \
      --t-end ${V3D_TEND:-1.5} --outdir /tmp/v3d --report "$W/validation_dam_break_3d"
  for r in ${V3D_RES:-20}; do cp /tmp/v3d/res$r/diagnostics.csv "$W/v3d_res${r}_diagnostics.csv" 2>/dev/null; done
  keep validation_dam_break_3d.json validation_dam_break_3d.md validation_dam_break_3d.png ;;
bench)
  if [ -n "${TC_PID:-}" ]; then log "waiting for tc_build"; wait $TC_PID; tail -2 "$W/tc_build.log"; fi
  python -c "import torch_cluster, torch; print('torch_cluster', torch_cluster.__version__, torch_cluster.__file__)" 2>&1 | tail -1
  step bench ${BENCH_TMO:-$(( $(left) - ${BENCH_RESERVE:-0} ))} python scripts/bench.py --device cuda --out "$W" \
      --only ${BENCH_ONLY:-steps,case3,case3_step,large,variants,pw,3d,nbrs,split}
  keep benchmarks.json benchmarks.md ;;
sw_db|sw_tg|sw_pw)  # speed_vs_error rows on the GPU (Hydra multiruns, default solver settings: compiled + graphs)
  C="device=cuda output.trajectory=false output.plots=false output.progress=false"
  case $s in
  sw_db) step sw_db ${SW_TMO:-200} python -m torchsph -m scene=dam_break scene.H_over_dx=${SW_DB_RES:-40,80,160} $C hydra.sweep.dir=$W/sw/db ;;
  sw_tg) step sw_tg ${SW_TMO:-200} python -m torchsph -m scene=taylor_green scene.resolution=${SW_TG_RES:-50,100,200} scene.t_end=0.4 \
      solver.kernel=${SW_TG_KERNEL:-cubic_spline} $C hydra.sweep.dir=$W/sw/tg ;;
  sw_pw) step sw_pw ${SW_TMO:-200} python -m torchsph -m scene=pressure_wave scene.dx=${SW_PW_DX:-0.001,0.0005,0.00025} $C \
      hydra.sweep.dir=$W/sw/pw ;;
  esac ;;
hydro)  # the long hydrostatic tank at a resolution the CPU cannot afford (t* = 100)
  step hydro ${HY_TMO:-150} python -m torchsph scene=hydrostatic scene.resolution=${HY_RES:-40} scene.t_star_end=100 \
      device=cuda output.trajectory=false output.plots=false output.progress=false output.dir=$W/hydro ${HY_ARGS:-} ;;
kcount)  # kernels one step launches per compile scope (scripts/count_step_kernels.py on the GPU, ~1 min)
  step kcount ${KC_TMO:-120} python scripts/count_step_kernels.py --device cuda --report "$W/step_kernel_counts_gpu"
  keep step_kernel_counts_gpu.json step_kernel_counts_gpu.md ;;
check_e2e)
  step check_e2e ${E2E_TMO:-200} python scripts/gpu_checks.py --out "$W" --t-end ${E2E_TEND:-0.9} --frames 9 \
      --paths ${E2E_PATHS:-graphs,step,eager} --dtypes ${E2E_DTYPES:-float64,float32} ${E2E_FLAGS:-}
  keep gpu_checks.json ;;
esac; done
log done
