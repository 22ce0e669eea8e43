"""How far the fast DQN update drifts from SB3's stock update (not a benchmark: not collected
by ``beliefcert bench``; run ``PYTHONPATH=src python benchmarks/check_dqn_update_drift.py``).

Three copies of the Antenna config's DQN over the same replay data (1600 real transitions,
`bench_train._update_model`): ours (`sb3.BeliefDQN`, `network.encode_max`, fused Adam), SB3's
stock update from the same weights, and the stock update from weights nudged by a relative
1e-7 (rounding size).  The same numpy seed before every update, a target sync every 500.
Printed: the mean |Q| difference on 256 fixed observations, ours vs stock and nudged vs stock,
and the share of equal greedy actions.  If the fast update computed anything but the stock
update up to rounding, ours-vs-stock would exceed the nudge's drift.
"""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_train  # noqa: E402


def main(updates: int = 600) -> None:
    torch.set_num_threads(1)
    ours, _ = bench_train._update_model(False, fill=1600)
    stock, _ = bench_train._update_model(True, fill=1600)
    nudged, _ = bench_train._update_model(True, fill=1600)
    sd = ours.policy.state_dict()
    stock.policy.load_state_dict(sd)
    g = torch.Generator().manual_seed(0)
    nudged.policy.load_state_dict({k: v * (1 + 1e-7 * torch.randn(v.shape, generator=g))
                                   for k, v in sd.items()})
    np.random.seed(123)
    probe = stock.replay_buffer.sample(256).observations

    def q(m):
        with torch.no_grad():
            return m.q_net(probe)

    for k in range(1, updates + 1):
        for m in (ours, stock, nudged):
            np.random.seed(1000 + k)
            m.train(1, 64)
            if k % 500 == 0:
                m.policy.q_net_target.load_state_dict(m.policy.q_net.state_dict())
        if k in (1, 10, 50, 100, 200, 400, 600) or k == updates:
            qs, qo, qn = q(stock), q(ours), q(nudged)
            print(f"update {k:4d}: ours-stock {(qo - qs).abs().mean().item():.2e}  "
                  f"nudged-stock {(qn - qs).abs().mean().item():.2e}  |Q| "
                  f"{qs.abs().mean().item():.3f}  equal greedy actions: ours "
                  f"{(qo.argmax(1) == qs.argmax(1)).float().mean().item():.3f}, nudged "
                  f"{(qn.argmax(1) == qs.argmax(1)).float().mean().item():.3f}")


if __name__ == "__main__":
    main()
