#!/bin/sh
# ours (finite-time BCLF, eta = 1: the table-bumper cell "eta=1"), 100 episodes, seed 0, both models

PY="nice -n 10 /work/main/.venv/bin/python -m beliefcert"
[ -z "$1" ] && $PY evaluate --env bumper --controller ours --bclf finite --eta 1 --episodes 100 --seed 0 --workers 2 --model results/retrain/bumper-vec.pt --json results/retrain/eval-bumper-vec-ours-eta1.json --quiet
[ -z "$1" ] && $PY evaluate --env bumper --controller ours --bclf finite --eta 1 --episodes 100 --seed 0 --workers 2 --model models/bumper.pt --json results/retrain/eval-bumper-shipped-ours-eta1.json --quiet
# the variant with batch 256 and 1 update per 16 transitions (train('bumper', seed=0, n_envs=16, batch_size=256, train_freq=16, ...))
[ "$1" = "b256" ] && $PY evaluate --env bumper --controller ours --bclf finite --eta 1 --episodes 100 --seed 0 --workers 2 --model results/retrain/bumper-vec-b256.pt --json results/retrain/eval-bumper-vec-b256-ours-eta1.json --quiet
