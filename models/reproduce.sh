#!/usr/bin/env bash
# Rebuilds models/vh.onnx, models/qh.onnx and models/manifest.json from nothing: the dataset
# (about 1 min on 2 cores) and the training (see docs/reachability.md for times). Re-running it
# resumes an interrupted training from runs/reach-seed0 and reuses a finished dataset. These first
# (8-input, static-obstacle) networks were made at the git commit their manifest records; run this
# script (without its last line) at that commit to rebuild them bit for bit (today's generator makes the reachability-v2
# data: models/candidates/v2/reproduce.sh). The last step derives models/calibration.json and the
# thresholds in deploy/controller.toml from them (works at any commit since reachability v2).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=data/reach30k
GEN="reachsteer dataset generate --out $DATA --episodes 30000 --seed 0"
TRAIN="reachsteer train-reach --dataset $DATA --out models --config models/train_reach.json --seed 0"
[ -f "$DATA/manifest.json" ] || $GEN
$TRAIN --recipe "bash models/reproduce.sh, i.e. $GEN && $TRAIN"
reachsteer calibrate --models models --deploy deploy/controller.toml
# The SAC policy of the machine action (docs/rl.md), trained against the V_h/Q_h above (a retrained
# V_h drops it: the policy takes V_h as an input) and exported into models/ (policy.onnx, the
# manifest's policy entry). The shipped one is seed 2 of the seed x method sweep of docs/rl.md
# (100,000 steps per run; this seed's run was the 100,000-step checkpoint of a 150,000-step sweep
# run), exported from that checkpoint with `train-rl --resume --export`. A sweep run equals the
# single run of its seed, and a run's checkpoint at k steps the end of a k-step run
# (tests/training/test_rl_sweep.py): this line trains it from nothing (about 2 min of an idle
# core, 5-10 min on a loaded one; without --resume it starts over).
POLICY="reachsteer train-rl --seed 2 --method reach --total-timesteps 100000 --out-dir runs/rl/policy --no-progress --export models"
$POLICY --recipe "bash models/reproduce.sh, i.e. $POLICY"
