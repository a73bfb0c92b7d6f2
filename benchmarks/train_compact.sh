#!/usr/bin/env bash
# Reproduces the shipped compact SeFlow++ model (himo_lib/models/weights/seflowpp-compact.{pt,onnx}).
# Self-supervised only: the training scenes are auto-labelled (DUFOMap + HDBSCAN + NND); their
# ground truth is never read. Validation (CDE/MPE per epoch) uses two simulated scenes of seeds
# the benchmarks do not use (benchmarks/estimators.py uses seeds 0..N-1).
#
#   bash benchmarks/train_compact.sh [DATA_DIR] [RUN_DIR]
#
# Cost on the 2-core development VM (2026-12-18): auto-labelling ~3 s/frame (160 frames), training
# see docs/RESULTS.md ("SeFlow++").
set -euo pipefail
HIMO=${HIMO:-.venv/bin/himo}
D=${1:-train_data}
RUN=${2:-runs/compact}
mkdir -p "$D"
for seed in 1000 1001 1002 1003; do
  for sc in highway urban; do
    for rig in av2 truck; do
      lab="$D/lab_${sc}_${rig}_${seed}.h5"
      [ -f "$lab" ] && continue
      "$HIMO" simulate -o "$D/${sc}_${rig}_${seed}.h5" --rig "$rig" --frames 10 --seed "$seed" --scenario "$sc"
      "$HIMO" autolabel "$D/${sc}_${rig}_${seed}.h5" -o "$lab"
      rm "$D/${sc}_${rig}_${seed}.h5"
    done
  done
done
for sc in highway urban; do
  [ -f "$D/val_${sc}_av2_2000.h5" ] || "$HIMO" simulate -o "$D/val_${sc}_av2_2000.h5" --rig av2 --frames 5 --seed 2000 --scenario "$sc"
done
"$HIMO" train "$D"/lab_*.h5 --val "$D/val_highway_av2_2000.h5" --val "$D/val_urban_av2_2000.h5" \
  -o "$RUN" --preset compact --epochs 8 --batch-size 2 --lr 5e-4 --lr-step 3 --gamma 0.5 --threads 2 --seed 42069
"$HIMO" export-onnx "$RUN/best.pt" -o "$RUN/best.onnx"
