#!/bin/bash
# The GPU benchmark and validation steps, one after another, each under its own timeout.
#
#   bash scripts/benchmarks/run_gpu_suite.sh OUTDIR [STEP ...]          (from the repository root)
#
# Steps (default: build check_fused check_e2e vdb3d bench sw_db sw_tg sw_pw):
#   build        build the two CUDA extensions (neighbour list, fused interactions) in parallel; put it
#                first on a fresh machine so that later steps load the cached build in seconds
#   check_fused  tests/gpu/gpu_check_fused.py: fused kernels against the pair path and the CPU build
#   check_nbrs   tests/gpu/gpu_check_neighbors.py: cuda neighbour lists against the torch backend, timed
#   check_e2e    tests/gpu/gpu_checks.py: the 2D dam break on the GPU against the CPU
#   vdb3d        scripts/validation/validate_dam_break_3d.py on the GPU
#   bench        scripts/benchmarks/bench.py (the set in BENCH_ONLY)
#   kcount       scripts/benchmarks/count_step_kernels.py on the GPU
#   sw_db sw_tg sw_pw   GPU multiruns of the dam break, Taylor-Green vortex and pressure wave for
#                scripts/benchmarks/speed_vs_error.py (folders OUTDIR/sweeps/{db,tg,pw})
#   hydro        the hydrostatic tank to t* = 100 at resolution HY_RES
#   dataset      scripts/benchmarks/dataset_speed.py --full: solo and batched step times, then the whole
#                dam_break_2d recipe (and DS_RECIPES) from the command to a checked dataset
#                (DS_BATCHES, empty for the whole recipes alone; DS_STEPS, DS_RECIPES; DS_ARGS: more
#                arguments, e.g. --profile)
#   spray        scripts/benchmarks/spray_speed.py: the 2D dam break to t = 4 s at H/dx = SPRAY_RES
#                (100,50), the spray model (scene.ambient_spray=true) and the elastic one (the
#                scene's default) side by side: the largest fluid speed, where (neighbours), retired particles
#                (OUTDIR/spray/spray_speed.json; SPRAY_ARGS: more arguments, e.g. --set scene.beta=1)
#
# Options (environment variables, all optional):
#   TOTAL_S=s     no step runs past s seconds from the start (each step's timeout is cut to what is left)
#   STEP_TMO=s    default timeout of every step (600); per step: BUILD_TMO, FUSED_TMO, NBRS_TMO,
#                 E2E_TMO, V3D_TMO, BENCH_TMO, KC_TMO, SW_TMO, HY_TMO
#   BENCH_ONLY    cases of bench.py (default steps,case3,case3_step,large,variants,pw,3d,nbrs,split)
#   FUSED_TPR     threads per neighbour row to check (default 1,2,4,8)
#   E2E_TEND, E2E_PATHS, E2E_DTYPES   end time, GPU paths and dtypes of check_e2e (0.9, graphs,step,eager,
#                 float64,float32)
#   V3D_RES, V3D_TEND                 resolutions and end time of vdb3d (20, 1.5)
#   SW_DB_RES, SW_TG_RES, SW_PW_DX    sweep values (40,80,160 / 50,100,200 / 0.001,0.0005,0.00025)
#   HY_RES        resolution of the hydro step (40)
#   ARCHIVE=path.tar.gz   (outside OUTDIR) after every step, refresh a gzipped tar of OUTDIR there (a
#                 temporary file, then renamed), to collect everything as one file
#
# Every step writes its log to OUTDIR/logs/STEP.log and its result files into OUTDIR as soon as it
# finishes, so whatever an outer time limit cuts off, the steps that ran have left their results.
# A failed step prints the tail of its log. Exit status: the number of failed steps (0: all passed).
set -u
if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
  sed -n '2,/^set -u/p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'
  exit 2
fi
OUT=$1
shift
STEPS=${*:-build check_fused check_e2e vdb3d bench sw_db sw_tg sw_pw}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
cd "$ROOT" || exit 2
mkdir -p "$OUT/logs" || exit 2
OUT=$(cd "$OUT" && pwd)
LOGS=$OUT/logs
export PYTHONUNBUFFERED=1
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
FAILED=0
log() { echo "[$(date -u +%T)] $*"; }
END=$((SECONDS + ${TOTAL_S:-1000000}))
left() { echo $((END - SECONDS)); }
step() {  # step NAME TIMEOUT COMMAND...
  local name=$1 tmo=$2
  shift 2
  [ "$tmo" -gt "$(left)" ] && tmo=$(left)
  if [ "$tmo" -lt 15 ]; then log "SKIP $name (TOTAL_S reached)"; return; fi
  log "START $name (timeout ${tmo} s)"
  timeout "$tmo" "$@" > "$LOGS/$name.log" 2>&1
  local rc=$?
  echo "rc=$rc" >> "$LOGS/$name.log"
  log "END $name rc=$rc"
  if [ $rc -ne 0 ]; then
    FAILED=$((FAILED + 1))
    echo "---- tail of $LOGS/$name.log"; tail -40 "$LOGS/$name.log"; echo "----"
  fi
  pack
}
pack() {  # ARCHIVE: one file holding OUTDIR as it is now
  [ -n "${ARCHIVE:-}" ] || return 0
  tar -czf "$ARCHIVE.tmp" --exclude=full -C "$OUT" . 2>/dev/null && mv "$ARCHIVE.tmp" "$ARCHIVE"
}
T=${STEP_TMO:-600}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
for s in $STEPS; do
  case $s in
  build)
    step build "${BUILD_TMO:-$T}" python -c "
import time
from concurrent.futures import ProcessPoolExecutor
def one(what):
    from torchsph import cuda_ext, fused
    t = time.perf_counter()
    cuda_ext.load() if what == 'neighbours' else fused.load(cuda=True)
    return what + ' extension ready in ' + str(round(time.perf_counter() - t, 1)) + ' s'
if __name__ == '__main__':
    with ProcessPoolExecutor(2) as ex:
        for line in ex.map(one, ['neighbours', 'interactions']):
            print(line, flush=True)
"
    cat "$LOGS/build.log" ;;
  check_fused)
    step check_fused "${FUSED_TMO:-$T}" python tests/gpu/gpu_check_fused.py --out "$OUT" --tpr "${FUSED_TPR:-1,2,4,8}" ;;
  check_nbrs)
    step check_nbrs "${NBRS_TMO:-$T}" python tests/gpu/gpu_check_neighbors.py --out "$OUT" ;;
  check_e2e)
    step check_e2e "${E2E_TMO:-$T}" python tests/gpu/gpu_checks.py --out "$OUT" --t-end "${E2E_TEND:-0.9}" --frames 9 \
      --paths "${E2E_PATHS:-graphs,step,eager}" --dtypes "${E2E_DTYPES:-float64,float32}" ;;
  vdb3d)
    step vdb3d "${V3D_TMO:-$T}" python scripts/validation/validate_dam_break_3d.py --device cuda \
      --resolutions ${V3D_RES:-20} --t-end "${V3D_TEND:-1.5}" --outdir "$OUT/runs/vdb3d" \
      --report "$OUT/validation_dam_break_3d_gpu" ;;
  bench)
    step bench "${BENCH_TMO:-$T}" python scripts/benchmarks/bench.py --device cuda --out "$OUT" \
      --only "${BENCH_ONLY:-steps,case3,case3_step,large,variants,pw,3d,nbrs,split}" ;;
  kcount)
    step kcount "${KC_TMO:-$T}" python scripts/benchmarks/count_step_kernels.py --device cuda \
      --report "$OUT/step_kernel_counts_gpu" ;;
  sw_db|sw_tg|sw_pw)  # default solver settings on the GPU: compiled, CUDA graphs
    C="device=cuda output.trajectory=false output.plots=false output.progress=false"
    case $s in
    sw_db) step sw_db "${SW_TMO:-$T}" python -m torchsph -m scene=dam_break "scene.H_over_dx=${SW_DB_RES:-40,80,160}" \
        $C "hydra.sweep.dir=$OUT/sweeps/db" ;;
    sw_tg) step sw_tg "${SW_TMO:-$T}" python -m torchsph -m scene=taylor_green "scene.resolution=${SW_TG_RES:-50,100,200}" \
        scene.t_end=0.4 $C "hydra.sweep.dir=$OUT/sweeps/tg" ;;
    sw_pw) step sw_pw "${SW_TMO:-$T}" python -m torchsph -m scene=pressure_wave "scene.dx=${SW_PW_DX:-0.001,0.0005,0.00025}" \
        $C "hydra.sweep.dir=$OUT/sweeps/pw" ;;
    esac ;;
  hydro)
    step hydro "${HY_TMO:-$T}" python -m torchsph scene=hydrostatic "scene.resolution=${HY_RES:-40}" scene.t_star_end=100 \
      device=cuda output.trajectory=false output.plots=false output.progress=false "output.dir=$OUT/runs/hydro" ;;
  dataset)
    step dataset "${DS_TMO:-$T}" python scripts/benchmarks/dataset_speed.py --out "$OUT/dataset_speed" \
      --batches "${DS_BATCHES-1,8,32,100}" --steps "${DS_STEPS:-300}" --full \
      --full-recipes "${DS_RECIPES:-dam_break_2d,dam_break_3d}" ${DS_ARGS:-} ;;
  spray)
    SPRAY_RES=${SPRAY_RES:-100,50}
    step spray "${SPRAY_TMO:-$T}" python scripts/benchmarks/spray_speed.py --out "$OUT/spray" --device cuda \
      --res ${SPRAY_RES//,/ } --variants ambient_spray elastic --t-end 4.0 ${SPRAY_ARGS:-} ;;
  *)
    log "unknown step '$s' (see bash $0 --help)"; FAILED=$((FAILED + 1)) ;;
  esac
done
pack
log "done: $FAILED failed step(s); results in $OUT"
exit "$FAILED"
