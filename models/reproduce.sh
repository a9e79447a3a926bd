#!/usr/bin/env bash
# Rebuilds models/vh.onnx, models/qh.onnx, models/manifest.json and models/calibration.json from
# nothing: the dataset (static obstacles and lead cars, mu 0.7-0.95; about 1.5 min on 2 cores), the
# training (see docs/reachability.md for times) and the calibration of the controller's thresholds
# (which also rewrites deploy/controller.toml's [authority] values). Re-running it resumes an
# interrupted training from runs/reach2-seed0 and reuses a finished dataset.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=data/reach2
GEN="reachsteer dataset generate --out $DATA --episodes 30000 --seed 0 --workers 2"
TRAIN="reachsteer train-reach --dataset $DATA --out models --config models/train_reach.json --seed 0 --run-dir runs/reach2-seed0"
CAL="reachsteer calibrate --models models --deploy deploy/controller.toml"
[ -f "$DATA/manifest.json" ] || $GEN
$TRAIN --recipe "bash models/reproduce.sh, i.e. $GEN && $TRAIN && $CAL"
$CAL
