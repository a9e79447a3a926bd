#!/usr/bin/env bash
# Rebuilds the shipped networks in models/ from nothing (reachability v3, docs/reachability.md):
# oracle labels (the graded rollout-oracle value of 1,200 random body states x 3,000 poses), the
# regression of V_h and then Q_h, the export and the calibration (models/calibration.json and the
# calibrated [authority] keys of deploy/controller.toml). No transition dataset is needed.
# Re-running it reuses the labels in runs/reach3-seed0/labels.npz when the label config is unchanged.
# The first (Bellman-learned, 8-input) networks and their policy: models/candidates/v1.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=models
TRAIN="reachsteer train-reach-oracle --out $OUT --config $OUT/train_reach_oracle.json --seed 0 --workers 2 --label-cache runs/reach3-seed0/labels.npz"
CAL="reachsteer calibrate --models $OUT --deploy deploy/controller.toml"
OMP_NUM_THREADS=1 $TRAIN --recipe "bash $OUT/reproduce.sh, i.e. $TRAIN && $CAL"
$CAL
# No policy is exported here: the SAC policy trained against these networks with the same command
# (reachsteer train-rl --seed 2 --method reach --total-timesteps 100000 --out-dir runs/rl/policy
# --no-progress --export DIR) collides in both HIL scenarios (docs/rl.md). The shipped policy is the one
# trained against the first networks, models/candidates/v1.
