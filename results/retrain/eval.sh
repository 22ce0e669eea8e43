#!/bin/sh
# ours (finite-time BCLF, eta = 1: the table-bumper cell "eta=1"), 100 episodes, seed 0, both models
set -e
PY="nice -n 10 /work/main/.venv/bin/python -m beliefcert"
$PY evaluate --env bumper --controller ours --bclf finite --eta 1 --episodes 100 --seed 0 --workers 2 --model results/retrain/bumper-vec.pt --json results/retrain/eval-bumper-vec-ours-eta1.json --quiet
$PY evaluate --env bumper --controller ours --bclf finite --eta 1 --episodes 100 --seed 0 --workers 2 --model models/bumper.pt --json results/retrain/eval-bumper-shipped-ours-eta1.json --quiet
