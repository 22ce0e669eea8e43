"""Prototype (not a shipped controller): localise late on Antenna, then drive to the goal.

Evidence for issue 10 item 7 (docs/bclf.md, "Antenna: the drift after parking").  The
shipped `ours` localises at about 3 s and then parks at the goal, where the range sensor says
nothing across the antenna-goal direction, so the true state drifts out of the 0.2 m disc
before t = 10 s.  This prototype keeps the robot at the antenna until a departure time
``t_dep``: while ``R_eps > 0`` it takes the BCLF's greedy input (argmin E W_b), once localised
it circles the antenna at 0.1 m (moving past the antenna keeps both coordinates observed:
the range *rate* along a known motion measures the bearing); from ``t_dep`` on the stack is
the shipped `ours` unchanged.  The circling is hand-written and uses the antenna's position:
it shows what a horizon-aware information-gathering rule could reach, not a method.

    python tools/antenna_late_localisation.py T_DEP EPISODES SEED

Run only on tuning seeds (6000-6999 for Antenna; docs/bclf.md lists the report seeds).
Superseded by the shipped `beliefcert.control.lyapunov.DepartureRule` (docs/bclf.md, "Antenna:
hold, then depart"); kept as the record of the probe, so it runs the stack it was measured
with: reference gain 1 and `ours` without the departure rule.
"""
from __future__ import annotations

import sys

import numpy as np

import beliefcert as bc
from beliefcert.control import registry
from beliefcert.control.types import Decision
from beliefcert.evaluate import episode_seeds


def late_localisation_stack(problem, t_dep: float, radius: float = 0.1):
    stack = registry.make("ours", problem, depart=float("inf"))
    ig, shipped = stack.ig, stack.ig.act
    antenna = np.array([problem.antenna_x, problem.antenna_y], dtype=float)

    def act(belief, u_ref, t):
        if t >= t_dep:
            return shipped(belief, u_ref, t)
        ev = ig.bclf.evaluate(belief)
        if ev.R_eps > 0:
            E = np.asarray(ev.expected_next)
            return Decision(ig.bclf.actions[int(np.argmin(E))].copy(), ev.W, "ig")
        d = belief.mean - antenna
        r = max(float(np.linalg.norm(d)), 1e-9)
        u = np.array([-d[1], d[0]]) / r - d / r * (r - radius) * 5.0
        return Decision(np.clip(u, problem.u_low, problem.u_high), ev.W, "ig")

    ig.act = act
    return stack


def main(t_dep: float, episodes: int, seed: int) -> dict:
    p = bc.make("antenna", ref_gain=1.0, departure_slack=float("inf"))
    stack = late_localisation_stack(p, t_dep)
    m = [bc.simulate(p, stack, seed=int(s)).metrics for s in episode_seeds(seed, episodes)]
    return {"t_dep": t_dep, "episodes": episodes, "seed": seed,
            "success": float(np.mean([x.success for x in m])),
            "reached": float(np.mean([x.reached for x in m])),
            "avoided": float(np.mean([x.avoided for x in m]))}


if __name__ == "__main__":
    print(main(float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])))
