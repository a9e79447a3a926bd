#!/usr/bin/env bash
# Rebuilds models/vh.onnx, models/qh.onnx and models/manifest.json from nothing: the dataset
# (about 1 min on 2 cores) and the training (see docs/reachability.md for times). Re-running it
# resumes an interrupted training from runs/reach-seed0 and reuses a finished dataset.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=data/reach30k
GEN="reachsteer dataset generate --out $DATA --episodes 30000 --seed 0"
TRAIN="reachsteer train-reach --dataset $DATA --out models --config models/train_reach.json --seed 0"
[ -f "$DATA/manifest.json" ] || $GEN
$TRAIN --recipe "bash models/reproduce.sh, i.e. $GEN && $TRAIN"
