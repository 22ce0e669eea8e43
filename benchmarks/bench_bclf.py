"""Latency of one BCLF information-gathering decision (Eq. LyapControl) on the space platform.

``bclf_act_space_N8000``: `BCLFController.act` with 8000 particles (the hardware setting of
Section "Hardware Experiments": IG at 10 Hz, so the budget is 100 ms; goal <= 5 ms median).
One decision = R_eps(b) (conformal radius, O(N) selection), the set network on all 8000
particles (one torch thread, inference mode, in-place activations), the decrease check of the
9 inputs and the minimum-deviation choice.  The alternative in the same run is the obvious
implementation: the same network with autograd enabled, normalisation in float64 numpy, a fresh
tensor per activation (``nn.Sequential``) and torch's default thread count.

``bclf_act_subsets16_<env>_N<N>``: the same decision with the subset view of the BCLF
(option ``subsets`` = 16: 16 random 128-particle subsets, one batched forward pass, Q and W
averaged), beside the default view on all N particles in the same run (``ratio`` = all /
subsets; > 1 means the subset view is faster).
"""
from __future__ import annotations

import numpy as np

from beliefcert.bench import measure


def _setup():
    import beliefcert as bc
    from beliefcert.control.lyapunov import BCLFController, LearnedBCLF
    from beliefcert.control.reference import reference_input

    p = bc.make("space")
    rng = np.random.default_rng(0)
    b = bc.ParticleBelief.initial(p, rng, 8000, track_history=False)
    for _ in range(10):                      # a belief that has moved a little
        b.propagate(np.array([0.1, 0.1]), p.dt)
    f = LearnedBCLF.for_problem(p)
    ctrl = BCLFController(f, condition="finite", eta=1.0, conflict_time=0.0)
    return p, b, f, ctrl, reference_input(p, b.mean)


def bclf_act_space_N8000() -> dict:
    import torch

    p, b, f, ctrl, u_ref = _setup()
    default_threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        fast = measure(lambda: ctrl.act(b, u_ref, 0.0), repeat=200, max_time=5.0)
        net_only = measure(lambda: f.q_values(b.X), repeat=200, max_time=5.0)
        torch.set_num_threads(default_threads)
        net = f.net
        lo, hi = p.bounds[:, 0], p.bounds[:, 1]

        def naive():
            x = torch.tensor(2.0 * (b.X - lo) / (hi - lo) - 1.0, dtype=torch.float32)
            q = net.head(net.encoder(x).amax(dim=0)).detach().numpy()
            R = b.uncertainty()
            E = (-1.0 - R - q) / f.gamma
            W = -q.max()
            ok = E - W <= -min(W, 1.0)
            d = np.linalg.norm(f.actions - u_ref, axis=1)
            d[~ok] = np.inf
            return f.actions[int(np.argmin(d))]

        slow = measure(naive, repeat=200, max_time=5.0)
    finally:
        torch.set_num_threads(default_threads)
    return {"name": "bclf_act_space_N8000", "median_s": fast["median_s"], "min_s": fast["min_s"],
            "repeats": fast["repeats"], "network_median_s": net_only["median_s"],
            "naive_median_s": slow["median_s"], "ratio": slow["median_s"] / fast["median_s"],
            "naive_threads": default_threads, "goal_s": 0.005}


def _views(env: str, N: int, k: int = 16) -> dict:
    """One IG decision with the subset view (``subsets`` = k, k x 128 particles in one batched
    pass) beside the same decision on all N particles (the default view), same belief."""
    import torch

    import beliefcert as bc
    from beliefcert.control.lyapunov import BCLFController, LearnedBCLF
    from beliefcert.control.reference import reference_input

    p = bc.make(env)
    b = bc.ParticleBelief.initial(p, np.random.default_rng(0), N, track_history=False)
    u_ref = reference_input(p, b.mean)
    times = {}
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        for view in (0, k):
            ctrl = BCLFController(LearnedBCLF.for_problem(p, subsets=view), conflict_time=0.0)
            times[view] = measure(lambda: ctrl.act(b, u_ref, 0.0), repeat=300, max_time=5.0)
    finally:
        torch.set_num_threads(threads)
    return {"name": f"bclf_act_subsets{k}_{env}_N{N}", "median_s": times[k]["median_s"],
            "min_s": times[k]["min_s"], "repeats": times[k]["repeats"],
            "all_particles_median_s": times[0]["median_s"],
            "ratio": times[0]["median_s"] / times[k]["median_s"]}


def bclf_act_subsets16_lightdark_N1000() -> dict:
    return _views("lightdark", 1000)


def bclf_act_subsets16_space_N8000() -> dict:
    return _views("space", 8000)


BENCHMARKS = {"bclf_act_space_N8000": bclf_act_space_N8000,
              "bclf_act_subsets16_lightdark_N1000": bclf_act_subsets16_lightdark_N1000,
              "bclf_act_subsets16_space_N8000": bclf_act_subsets16_space_N8000}
