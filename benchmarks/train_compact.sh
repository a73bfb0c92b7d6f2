#!/usr/bin/env bash
# Reproduces the shipped compact SeFlow++ model (himo_lib/models/weights/seflowpp-compact.{pt,onnx}).
# Self-supervised only: the training scenes are auto-labelled (DUFOMap + HDBSCAN + NND); their
# ground truth is never read. Validation (CDE/MPE per epoch) uses two simulated scenes of seeds
# the benchmarks do not use (benchmarks/estimators.py uses seeds 0..N-1).
#
#   bash benchmarks/train_compact.sh [DATA_DIR] [RUN_DIR]
#
# Three stages (docs/RESULTS.md, "SeFlow++"):
#   1. 8 epochs from random weights on 16 scenes (seeds 1000-1003) -> $RUN/stage1 (the first
#      shipped model, 2026-12-18; sha256 of its .pt 1d13f25c66a0...);
#   2. 14 epochs fine-tuning stage 1 (--init) on 24 scenes (seeds 1000-1005) with the reference's
#      augmentations -> $RUN/stage2 (shipped 2026-12-22 as last.pt, epoch 14; it was run as 10
#      epochs, then --resume --epochs 14, which gives the same weights; .pt sha256 a6ab6826...);
#   3. 8 epochs fine-tuning stage 2 (--init) on 36 scenes (stage 2's plus highway seeds 1006-1011,
#      both rigs) -> $RUN; the shipped model since 2026-12-22 (seventh session) is its best.pt
#      (epoch 3 by validation MPE; .pt sha256 6f4776b24aa4...).
# Cost on the 2-core development VM: auto-labelling 3.5-4.5 s/frame (240 frames: ~16 min here, ~10 min
# when two scenes are labelled at a time),
# stage 1 45 min, stage 2 58 min (2.3 s per iteration of 2 windows), stage 3 53 min (2.6 s per iteration).
set -euo pipefail
HIMO=${HIMO:-.venv/bin/himo}
D=${1:-train_data}
RUN=${2:-runs/compact}
mkdir -p "$D"
for seed in 1000 1001 1002 1003 1004 1005; do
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
# stage 3 adds highway scenes of both rigs (seeds 1006-1011): the fast movers are on the highway
for seed in 1006 1007 1008 1009 1010 1011; do
  for rig in av2 truck; do
    lab="$D/lab_highway_${rig}_${seed}.h5"
    [ -f "$lab" ] && continue
    "$HIMO" simulate -o "$D/highway_${rig}_${seed}.h5" --rig "$rig" --frames 10 --seed "$seed" --scenario highway
    "$HIMO" autolabel "$D/highway_${rig}_${seed}.h5" -o "$lab"
    rm "$D/highway_${rig}_${seed}.h5"
  done
done
for sc in highway urban; do
  [ -f "$D/val_${sc}_av2_2000.h5" ] || "$HIMO" simulate -o "$D/val_${sc}_av2_2000.h5" --rig av2 --frames 5 --seed 2000 --scenario "$sc"
done
VAL=(--val "$D/val_highway_av2_2000.h5" --val "$D/val_urban_av2_2000.h5")
[ -f "$RUN/stage1/best.pt" ] || "$HIMO" train "$D"/lab_*_100[0-3].h5 "${VAL[@]}" \
  -o "$RUN/stage1" --preset compact --epochs 8 --batch-size 2 --lr 5e-4 --lr-step 3 --gamma 0.5 --threads 2 --seed 42069
STAGE2=("$D"/lab_*_100[0-5].h5)
[ -f "$RUN/stage2/last.pt" ] || "$HIMO" train "${STAGE2[@]}" "${VAL[@]}" -o "$RUN/stage2" --preset compact --epochs 14 \
  --batch-size 2 --lr 3e-4 --lr-step 4 --gamma 0.5 --threads 2 --seed 42069 --augment --init "$RUN/stage1/best.pt"
"$HIMO" train "$D"/lab_*.h5 "${VAL[@]}" -o "$RUN" --preset compact --epochs 8 --batch-size 2 --lr 1.5e-4 \
  --lr-step 3 --gamma 0.5 --threads 2 --seed 42069 --augment --init "$RUN/stage2/last.pt"
"$HIMO" export-onnx "$RUN/best.pt" -o "$RUN/best.onnx"
