#!/usr/bin/env bash
# Rebuilds the reachability-v2 candidate networks (obstacle velocity and friction as inputs) in this
# folder: vh.onnx, qh.onnx, manifest.json and calibration.json, from nothing: the dataset (static
# obstacles and lead cars, mu 0.7-0.95; about 1.5 min on 2 cores), the training (30 min wall on the
# shared 2 cores, 10 min of CPU) and the calibration. Re-running it resumes an interrupted training
# from runs/reach2-seed0 and reuses a finished dataset. Not the shipped default: see docs/reachability.md.
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=models/candidates/v2
DATA=data/reach2
GEN="reachsteer dataset generate --out $DATA --episodes 30000 --seed 0 --workers 2"
TRAIN="reachsteer train-reach --dataset $DATA --out $OUT --config $OUT/train_reach.json --seed 0 --run-dir runs/reach2-seed0"
CAL="reachsteer calibrate --models $OUT --no-deploy"
[ -f "$DATA/manifest.json" ] || $GEN
$TRAIN --recipe "bash $OUT/reproduce.sh, i.e. $GEN && $TRAIN && $CAL"
$CAL
