#!/bin/bash
# The surrogate's GPU steps, one after another, each under its own timeout (from the repository root):
#
#   bash scripts/benchmarks/run_surrogate_gpu.sh DATASET_DIR OUTDIR [STEP ...]
#
# Steps (default: steptime train rollout vs_sph):
#   steptime  scripts/benchmarks/surrogate_step_time.py: training step and forward time, eager /
#             compiled, fp32 / bf16 -> OUTDIR/step_time.json
#   train     python -m torchsph.surrogate.train for TRAIN_MIN minutes (default 9), resuming from
#             OUTDIR/run/last.ckpt when it exists -> OUTDIR/run (last.ckpt, learning_curve.csv, logs)
#   rollout   python -m torchsph.surrogate.rollout on the test split, 20 steps -> OUTDIR/rollout20;
#             and the full trajectories (ROLLOUT_FULL=1) -> OUTDIR/rollout_full
#   vs_sph    scripts/benchmarks/surrogate_vs_sph.py (RESOLUTIONS, default "50 25 12.5"; FRAMES, default
#             all) -> OUTDIR/vs_sph
# Options: STEP_TMO (seconds per step, default 590), PRECISION (bf16-mixed), VAL_EVERY (5000),
#          TRAIN_ARGS (extra overrides for train, e.g. "trainer.max_steps=500000").
set -u
DATA=${1:?dataset folder}; OUT=${2:?output folder}; shift 2
STEPS=${*:-steptime train rollout vs_sph}
TMO=${STEP_TMO:-590}
mkdir -p "$OUT"
for s in $STEPS; do
  echo "== $s ($(date -u +%H:%M:%S))"
  case $s in
    steptime) timeout "$TMO" python scripts/benchmarks/surrogate_step_time.py --dataset "$DATA" --out "$OUT/step_time.json" ;;
    train) timeout "$TMO" python -m torchsph.surrogate.train dataset="$DATA" output.dir="$OUT/run" ckpt_path=auto \
             trainer.max_time="${TRAIN_MIN:-9}" trainer.precision="${PRECISION:-bf16-mixed}" \
             trainer.val_check_interval="${VAL_EVERY:-5000}" train.num_workers=4 ${TRAIN_ARGS:-} ;;
    rollout) timeout "$TMO" python -m torchsph.surrogate.rollout ckpt="$OUT/run/last.ckpt" dataset="$DATA" split=test \
               rollout.steps=20 output.dir="$OUT/rollout20"
             if [ "${ROLLOUT_FULL:-0}" = 1 ]; then
               timeout "$TMO" python -m torchsph.surrogate.rollout ckpt="$OUT/run/last.ckpt" dataset="$DATA" split=test \
                 rollout.steps=-1 rollout.sinkhorn_stride=10 output.dir="$OUT/rollout_full"
             fi ;;
    vs_sph) timeout "$TMO" python scripts/benchmarks/surrogate_vs_sph.py --ckpt "$OUT/run/last.ckpt" --dataset "$DATA" \
              --resolutions ${RESOLUTIONS:-50 25 12.5} ${FRAMES:+--frames $FRAMES} --out "$OUT/vs_sph" ;;
    *) echo "unknown step $s"; exit 2 ;;
  esac
  echo "== $s: exit $?"
done
