"""Learning the belief control Lyapunov function (Section "Learning a Belief CLF").

* `belief_env`: the belief MDP (gymnasium) with reward r(b, u) = -1 - R_eps(b);
* `vec_env`: B episodes of it stepped together (a stable-baselines3 VecEnv, `--envs B`);
* `network`: the permutation-invariant Q-network (Fig. CLFArch) and the two-particle MLP;
* `train`: DQN training (stable-baselines3), resumable, exporting safe checkpoints;
* `checkpoint`: the versioned checkpoint format (`load_checkpoint`, `CheckpointError`);
* `two_particle`: the two-particle analysis (Fig. BCLF, Table BCLFConditions).

torch / stable-baselines3 are imported by the submodules only, so importing this package
is cheap.
"""
from __future__ import annotations

__all__ = ["belief_env", "vec_env", "network", "train", "checkpoint", "two_particle"]
