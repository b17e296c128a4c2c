#!/bin/bash
# The surrogate's GPU measurements in one go, each step under its own timeout, every step writing
# into OUTDIR and the next step running whatever happened to the last (from the repository root):
#
#   bash scripts/benchmarks/run_surrogate_gpu.sh OUTDIR [STEP ...]
#
# Steps (default: dataset profile steptime train rollout vs_sph):
#   dataset   python -m torchsph.dataset dataset=dam_break_2d device=$DEVICE -> OUTDIR/data/<folder>
#             (the full recipe: 50/25/25 trajectories x 401 frames, 5,570 particles); skipped when
#             DATA, or a folder under OUTDIR/data, already holds a finished dataset (metadata.json)
#   profile   scripts/benchmarks/surrogate_profile.py (GNS-10-128, batch 1, windows on the device)
#             -> OUTDIR/profile/profile.{md,json}
#   steptime  scripts/benchmarks/surrogate_step_time.py: training step and forward, eager / compiled,
#             fp32 / bf16 -> OUTDIR/step_time.json (with the GPU name)
#   probe     scripts/benchmarks/surrogate_capture_probe.py: which part of the training step a CUDA
#             graph records (graph, features, forward, backward, optimizer, the whole step plain and
#             as train.cuda_graph records it) -> OUTDIR/capture_probe.json
#   train     python -m torchsph.surrogate.train for TRAIN_MIN minutes of wall time
#             (trainer.max_time), ckpt_path=auto: a second call continues the same run
#             -> OUTDIR/run (last.ckpt, best.ckpt, learning_curve.csv, logs)
#   rollout   python -m torchsph.surrogate.rollout of OUTDIR/run/best.ckpt (else last.ckpt) on the
#             test split, 20 steps -> OUTDIR/rollout20/metrics.json (mse5, mse20, ..., the GPU name);
#             ROLLOUT_FULL=1: also the whole trajectories -> OUTDIR/rollout_full
#   vs_sph    scripts/benchmarks/surrogate_vs_sph.py (RESOLUTIONS, default "50 25 12.5"; FRAMES,
#             default all) -> OUTDIR/vs_sph
# Environment (defaults in brackets):
#   DEVICE [cuda]   cpu runs every step on the CPU (trainer.accelerator=cpu)
#   DATA            dataset folder (default: the one the dataset step writes under OUTDIR/data)
#   STEP_TMO [590]  seconds per step; DATASET_TMO, PROFILE_TMO, STEPTIME_TMO, PROBE_TMO, TRAIN_TMO, ROLLOUT_TMO,
#                   VS_SPH_TMO override it per step
#   TRAIN_MIN [8]   trainer.max_time of the train step (minutes; "90s" also works)
#   PRECISION [32-true], VAL_EVERY [5000], WINDOWS_ON_DEVICE [1] (train.windows_on_device)
#   DATASET_ARGS, PROFILE_ARGS, STEPTIME_ARGS, PROBE_ARGS, TRAIN_ARGS, ROLLOUT_ARGS, VS_SPH_ARGS: extra
#                   arguments / overrides of each step (e.g. TRAIN_ARGS="model=gns_small")
# OUTDIR/summary.txt lists each step's exit status (124: its timeout); OUTDIR/<step>.log its output.
# The exit status is the number of steps that failed.
set -u
OUTDIR=${1:?output folder}; shift
STEPS=${*:-dataset profile steptime train rollout vs_sph}
DEVICE=${DEVICE:-cuda}
TMO=${STEP_TMO:-590}
if [ "$DEVICE" = cpu ]; then ACCEL=cpu; else ACCEL=gpu; fi
WOD=$([ "${WINDOWS_ON_DEVICE:-1}" = 1 ] && echo true || echo false)
mkdir -p "$OUTDIR"
OUTDIR=$(cd "$OUTDIR" && pwd)
: > "$OUTDIR/summary.txt"
python - "$DEVICE" > "$OUTDIR/env.json" <<'EOF'
import json, sys, time
import torch
dev = sys.argv[1]
gpu = torch.cuda.get_device_name() if dev.startswith("cuda") and torch.cuda.is_available() else None
print(json.dumps({"device": dev, "gpu": gpu, "torch": torch.__version__, "cuda": torch.version.cuda,
                  "date": time.strftime("%Y-%m-%d %H:%M:%S")}))
EOF

dataset_dir() {  # the dataset folder: DATA, else the first folder with metadata.json under OUTDIR/data
  if [ -n "${DATA:-}" ]; then echo "$DATA"; return; fi
  local m
  m=$(ls -d "$OUTDIR"/data/*/metadata.json 2>/dev/null | head -n 1)
  [ -n "$m" ] && dirname "$m"
}
ckpt() { if [ -f "$OUTDIR/run/best.ckpt" ]; then echo "$OUTDIR/run/best.ckpt"; else echo "$OUTDIR/run/last.ckpt"; fi; }
tmo() { local v="${1}_TMO"; echo "${!v:-$TMO}"; }

failed=0
for s in $STEPS; do
  echo "== $s ($(date -u +%H:%M:%S))"
  D=$(dataset_dir)
  if [ "$s" != dataset ] && [ -z "$D" ]; then
    echo "$s: no dataset (run the dataset step or set DATA)"; echo "$s 2 no-dataset" >> "$OUTDIR/summary.txt"
    failed=$((failed + 1)); continue
  fi
  t0=$(date +%s)
  case $s in
    dataset)
      if [ -n "$D" ] && [ -f "$D/metadata.json" ]; then echo "dataset: using $D"; rc=0
      else
        timeout "$(tmo DATASET)" python -m torchsph.dataset dataset=dam_break_2d device="$DEVICE" \
          output.dir="$OUTDIR/data" ${DATASET_ARGS:-} > "$OUTDIR/dataset.log" 2>&1; rc=$?
      fi ;;
    profile)
      timeout "$(tmo PROFILE)" python scripts/benchmarks/surrogate_profile.py --dataset "$D" --device "$DEVICE" \
        --windows-on-device --out "$OUTDIR/profile" ${PROFILE_ARGS:-} > "$OUTDIR/profile.log" 2>&1; rc=$? ;;
    probe)
      timeout "$(tmo PROBE)" python scripts/benchmarks/surrogate_capture_probe.py --dataset "$D" \
        --out "$OUTDIR/capture_probe.json" ${PROBE_ARGS:-} > "$OUTDIR/probe.log" 2>&1; rc=$? ;;
    steptime)
      timeout "$(tmo STEPTIME)" python scripts/benchmarks/surrogate_step_time.py --dataset "$D" --device "$DEVICE" \
        --out "$OUTDIR/step_time.json" ${STEPTIME_ARGS:-} > "$OUTDIR/steptime.log" 2>&1; rc=$? ;;
    train)
      timeout "$(tmo TRAIN)" python -m torchsph.surrogate.train dataset="$D" output.dir="$OUTDIR/run" ckpt_path=auto \
        trainer.accelerator="$ACCEL" trainer.max_time="${TRAIN_MIN:-8}" trainer.precision="${PRECISION:-32-true}" \
        trainer.val_check_interval="${VAL_EVERY:-5000}" trainer.progress=false train.windows_on_device="$WOD" \
        train.num_workers=$([ "$WOD" = true ] && echo 0 || echo 4) ${TRAIN_ARGS:-} > "$OUTDIR/train.log" 2>&1; rc=$? ;;
    rollout)
      timeout "$(tmo ROLLOUT)" python -m torchsph.surrogate.rollout ckpt="$(ckpt)" dataset="$D" split=test \
        device="$DEVICE" rollout.steps=20 output.dir="$OUTDIR/rollout20" ${ROLLOUT_ARGS:-} > "$OUTDIR/rollout.log" 2>&1; rc=$?
      if [ "$rc" = 0 ] && [ "${ROLLOUT_FULL:-0}" = 1 ]; then
        timeout "$(tmo ROLLOUT)" python -m torchsph.surrogate.rollout ckpt="$(ckpt)" dataset="$D" split=test \
          device="$DEVICE" rollout.steps=-1 rollout.sinkhorn_stride=10 output.dir="$OUTDIR/rollout_full" \
          ${ROLLOUT_ARGS:-} >> "$OUTDIR/rollout.log" 2>&1; rc=$?
      fi ;;
    vs_sph)
      timeout "$(tmo VS_SPH)" python scripts/benchmarks/surrogate_vs_sph.py --ckpt "$(ckpt)" --dataset "$D" \
        --device "$DEVICE" --resolutions ${RESOLUTIONS:-50 25 12.5} ${FRAMES:+--frames $FRAMES} \
        --out "$OUTDIR/vs_sph" ${VS_SPH_ARGS:-} > "$OUTDIR/vs_sph.log" 2>&1; rc=$? ;;
    *) echo "unknown step $s"; rc=2 ;;
  esac
  echo "$s $rc $(( $(date +%s) - t0 ))s" >> "$OUTDIR/summary.txt"
  echo "== $s: exit $rc after $(( $(date +%s) - t0 )) s"
  [ "$rc" = 0 ] || { failed=$((failed + 1)); tail -n 5 "$OUTDIR/$s.log" 2>/dev/null; }
done
cat "$OUTDIR/summary.txt"
exit $failed
