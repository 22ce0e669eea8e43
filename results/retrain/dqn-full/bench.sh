#!/bin/bash
# old (main) then new (h-dqn) train_steps benchmarks in the same session
cd /tmp/dqncheck
date -u +%T > bench.times; uptime >> bench.times
(cd /tmp/olddqn && PYTHONPATH=/tmp/olddqn/src /work/main/.venv/bin/python -m beliefcert bench --only train_steps_per_s_antenna_single train_steps_per_s_antenna_vec --json /tmp/dqncheck/bench-old.json) > bench-old.log 2>&1
date -u +%T >> bench.times; uptime >> bench.times
(cd /work/wt-dqn && PYTHONPATH=/work/wt-dqn/src /work/main/.venv/bin/python -m beliefcert bench --only train_steps_per_s_antenna_single train_steps_per_s_antenna_vec --json /tmp/dqncheck/bench-new.json) > bench-new.log 2>&1
date -u +%T >> bench.times; uptime >> bench.times
