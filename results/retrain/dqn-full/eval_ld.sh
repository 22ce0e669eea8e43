#!/bin/bash
# closed-loop evaluation of ours on lightdark, 100 episodes, evaluation seed 7100, branch code
cd /tmp/dqncheck
for m in "$@"; do
  PYTHONPATH=/work/wt-dqn/src nice -n 15 /work/main/.venv/bin/python -m beliefcert evaluate --env lightdark --controller ours \
    --model $m.pt --episodes 100 --seed 7100 --workers 1 --json eval-$m-ours-s7100.json --quiet > eval-$m.log 2>&1
done
