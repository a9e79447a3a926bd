#!/usr/bin/env bash
# Rebuilds the reachability-v3 candidate networks in this folder (vh.onnx, qh.onnx, manifest.json,
# calibration.json) from nothing: oracle labels (graded rollout-oracle value of 1,200 random body
# states x 3,000 poses), the regression of V_h and then Q_h, the export and the calibration. No
# dataset: the labels are made on the fly (docs/reachability.md, "Reachability v3"). Not the shipped
# default: the integrator decides after the shared-control harness (reachsteer evaluate --models).
# Re-running it reuses the labels in runs/reach3-seed0/labels.npz when the label config is unchanged.
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=models/candidates/v3
TRAIN="reachsteer train-reach-oracle --out $OUT --config $OUT/train_reach_oracle.json --seed 0 --workers 2 --label-cache runs/reach3-seed0/labels.npz"
CAL="reachsteer calibrate --models $OUT --no-deploy"
OMP_NUM_THREADS=1 $TRAIN --recipe "bash $OUT/reproduce.sh, i.e. $TRAIN && $CAL"
$CAL
