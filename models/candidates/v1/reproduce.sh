#!/usr/bin/env bash
# The first shipped networks (reachability v1: Bellman-learned, 8 inputs, static obstacles) and the
# SAC policy trained against them, kept for comparison (docs/reachability.md, docs/shared_control.md).
# They were made in models/ at the git commits their manifest records, by the models/reproduce.sh
# of that commit: check that commit out and run it (without its calibration line) to rebuild them
# bit for bit; today's generator makes other data (the v2 data: models/candidates/v2/reproduce.sh).
# At any commit this script rebuilds them into this folder; its policy line needs the networks'
# calibration (models/candidates/v1/calibration.json), which `reachsteer calibrate --no-deploy` writes.
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=models/candidates/v1
DATA=data/reach30k
GEN="reachsteer dataset generate --out $DATA --episodes 30000 --seed 0"
TRAIN="reachsteer train-reach --dataset $DATA --out $OUT --config $OUT/train_reach.json --seed 0"
[ -f "$DATA/manifest.json" ] || $GEN
$TRAIN --recipe "bash $OUT/reproduce.sh, i.e. $GEN && $TRAIN"
reachsteer calibrate --models $OUT --no-deploy
POLICY="reachsteer train-rl --seed 2 --method reach --total-timesteps 100000 --out-dir runs/rl/policy-v1 --no-progress --models-dir $OUT --export $OUT"
$POLICY --recipe "bash $OUT/reproduce.sh, i.e. $POLICY"
