"""Learning the belief control Lyapunov function (Section "Learning a Belief CLF").

* `belief_env`: the belief MDP (gymnasium) with reward r(b, u) = -1 - R_eps(b);
* `network`: the permutation-invariant Q-network (Fig. CLFArch) and the two-particle MLP;
* `train`: DQN training (stable-baselines3), resumable, exporting safe checkpoints;
* `checkpoint`: the versioned checkpoint format (`load_checkpoint`, `CheckpointError`);
* `two_particle`: the two-particle analysis (Fig. BCLF, Table BCLFConditions).

torch / stable-baselines3 are imported by the submodules only, so importing this package
is cheap.
"""
from __future__ import annotations

__all__ = ["belief_env", "network", "train", "checkpoint", "two_particle"]
