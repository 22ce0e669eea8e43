"""Reuse the shipped Bumper BCLF for a new task: track a circle (Section ablationReuse, Fig. NewTask).

The paper adapts the architecture to "a completely different reach-avoid task": on the same
Constrained Bumper map the robot must follow a circle while avoiding unsafe areas, using
*exactly the same* learned BCLF and changing only the state-based reference controller and
the BCBF, from two Gaussian initial beliefs that training never saw (training always starts
from the uniform belief of Fig. envs).  Written with the public API only, as a user would:

* the new problem is a subclass of `beliefcert.problems.bumper.Bumper` (same room, walls,
  bump sensor, eps, periods and input set, so the shipped checkpoint `models/bumper.pt` fits
  it: ``bclf_model = "bumper"``) with *new avoid regions* -- a pillar at the circle's centre
  and a post touching the circle on its right -- and therefore a new barrier and a new BCBF.
  The barrier is the smooth minimum of the two disc distances, declared as a geometry tree
  (`beliefcert.geometry`, compiled into one kernel for the filter); it is below the exact
  minimum, so the smoothed unsafe set contains the true one (the safe side).
  There is no goal set (the task is to track, not to arrive), so an episode runs its horizon;
* the new reference law tracks the moving point ``p*(t)`` on the circle with feed-forward:
  ``u = v*(t) + k (p*(t) - mean)``, handed to the stack as ``ControlStack.reference``;
* the BCLF (information gathering by bumping into walls) and the conflict monitor are the
  shipped ``ours`` stack, unchanged.

Scoring (our choice; the paper shows the two runs only): an episode *tracks* when the true
position stays within ``track_tol`` = 0.3 m of ``p*(t)`` on average over the second half of the
horizon (after the robot has had time to localise and join the circle); it *avoids* when the
true state never enters an avoid region.  The table also gives the mean tracking error over
the second half and the fraction of measurement instants with R_eps(b) <= 0.

    python examples/reuse_circle.py [--episodes K] [--horizon T] [--out DIR]

``beliefcert reproduce fig-reuse`` runs this file's `reproduce` (figure + 20-episode table per
initial condition).
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import beliefcert as bc
from beliefcert import geometry as geo
from beliefcert.control import make as make_controller
from beliefcert.problem import positive, real_param
from beliefcert.problems.bumper import Bumper


@dataclass(frozen=True, eq=False)
class CircleBumper(Bumper):
    """The Bumper room with a circle to track and two new avoid discs (no goal set)."""

    name: str = "bumper-circle"
    horizon: float = positive(25.0)           #: about 1.3 laps at circle_speed
    circle_x: float = real_param(1.5)         #: circle centre and radius (m): it runs 5 cm
    circle_y: float = real_param(1.5)         #: beyond the left, bottom and top walls, so the
    circle_r: float = positive(1.55)          #: robot slides along them (and bumps) each lap
    circle_speed: float = positive(0.5)       #: speed of the tracked point along the circle (m/s)
    track_gain: float = positive(1.5)         #: k of the tracking law (1/s)
    pillar_r: float = positive(0.35)          #: avoid disc at the circle's centre
    post_x: float = real_param(3.2)           #: avoid disc touching the circle on its right
    post_y: float = real_param(1.5)
    post_r: float = positive(0.15)
    barrier_k: float = positive(40.0)         #: sharpness of the smooth min (1/m)

    bclf_model = "bumper"                     # the shipped Bumper BCLF, unchanged

    # --- the new task's avoid set and barrier (hence a new BCBF) ---------------------------
    def _discs(self):
        return [(np.array([self.circle_x, self.circle_y]), self.pillar_r),
                (np.array([self.post_x, self.post_y]), self.post_r)]

    def barrier_geometry(self):
        """The barrier as a geometry tree: Bumper is a `GeometricBarrier`, so declaring the tree
        replaces its disc everywhere (compiled ``barrier``, the BCBF's ``barrier_with_trace``,
        the numpy gradient and Hessian that `check_problem` compares them with)."""
        return geo.SmoothMin([geo.Disc(c, r) for c, r in self._discs()], self.barrier_k)

    def in_unsafe(self, X):
        return np.any([np.hypot(X[:, 0] - c[0], X[:, 1] - c[1]) < r for c, r in self._discs()], axis=0)

    # --- no goal set: the episode runs its horizon ------------------------------------------
    def goal_margin(self, X):
        return np.full(X.shape[0], -1.0)

    def in_goal(self, X):
        return np.zeros(X.shape[0], dtype=bool)

    # --- the tracked point -------------------------------------------------------------------
    def target(self, t):
        """p*(t) and v*(t): counter-clockwise from the circle's bottom point."""
        w = self.circle_speed / self.circle_r
        a = w * np.asarray(t, dtype=float) - math.pi / 2
        p = np.stack([self.circle_x + self.circle_r * np.cos(a), self.circle_y + self.circle_r * np.sin(a)], -1)
        v = np.stack([-self.circle_speed * np.sin(a), self.circle_speed * np.cos(a)], -1)
        return p, v


def track_circle(problem, mean, t):
    """The new reference law: feed-forward plus proportional tracking of p*(t)."""
    p, v = problem.target(t)
    return v + problem.track_gain * (p - np.asarray(mean)[:2])


#: the two Gaussian initial beliefs (mean, standard deviation per axis), never seen in training
INITIAL_CONDITIONS = {
    "IC1": (np.array([0.8, 0.7]), 0.25),
    "IC2": (np.array([2.6, 2.4]), 0.25),
}


def gaussian_start(problem, mean, std, n, seed):
    """Particles N(mean, std^2 I) kept inside the room, and a true state drawn from the same law."""
    rng = np.random.default_rng(seed)
    pts = problem.constrain(mean + std * rng.standard_normal((n + 1, 2)))
    return pts[0], pts[1:]


def controller(problem, **options):
    """The shipped ``ours`` stack (BCLF + conflict monitor + BCBF) with the new reference."""
    stack = make_controller("ours", problem, **options)
    stack.reference = track_circle
    return stack


def run_episode(problem, ic, seed, record_particles=0):
    mean, std = INITIAL_CONDITIONS[ic]
    x0, particles = gaussian_start(problem, mean, std, problem.n_particles, seed)
    return bc.simulate(problem, controller(problem), seed=seed, initial_state=x0,
                       initial_particles=particles, record_particles=record_particles)


def score(problem, traj, track_tol=0.3):
    """(tracked, avoided, mean tracking error over the second half, localised fraction)."""
    t, x = traj.t_fine, traj.x_fine[:, :2]
    p, _ = problem.target(t)
    err = np.linalg.norm(x - p, axis=1)
    late = t >= problem.horizon / 2
    e = float(err[late].mean()) if late.any() else float("nan")
    localised = float(np.mean(np.nan_to_num(traj.R_eps, nan=np.inf) <= 0))
    return {"tracked": bool(e <= track_tol), "avoided": bool(traj.metrics.avoided),
            "track_error": e, "localised": localised}


#: episode seeds: the figure uses seed FIGURE_SEED for both ICs; the table seeds are
#: TABLE_SEED0 + i.  The geometry was changed once, on the figure seed: a first circle of
#: radius 0.8 m in the middle of the room left the robot without wall contact for long
#: stretches, so it drove back to a wall to relocalise every few seconds and tracked in neither
#: run; the circle now grazes three walls.  The table seeds were first run after that change and
#: nothing was tuned on them; the track tolerance is the eps-ball radius (eps = 0.3 m).
FIGURE_SEED = 0
TABLE_SEED0 = 100


def table(problem, episodes=20, progress=False):
    rows = {}
    for ic in INITIAL_CONDITIONS:
        eps = []
        it = range(episodes)
        if progress:
            from tqdm.auto import tqdm
            it = tqdm(it, desc=f"fig-reuse {ic}", unit="ep")
        for i in it:
            eps.append(score(problem, run_episode(problem, ic, TABLE_SEED0 + i)))
        rows[ic] = {
            "episodes": episodes,
            "tracked": float(np.mean([e["tracked"] for e in eps])),
            "avoided": float(np.mean([e["avoided"] for e in eps])),
            "track_error_mean": float(np.mean([e["track_error"] for e in eps])),
            "localised_fraction": float(np.mean([e["localised"] for e in eps])),
            "per_episode": eps,
        }
    return rows


def plot(problem, trajs, path):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from beliefcert.plots import draw_map

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.4), gridspec_kw={"width_ratios": [1.25, 1]})
    draw_map(ax, problem)
    p, _ = problem.target(np.linspace(0, 2 * math.pi * problem.circle_r / problem.circle_speed, 200))
    ax.plot(p[:, 0], p[:, 1], ":", color="k", lw=1.2, label="circle to track")
    colours = {"IC1": "#1f77b4", "IC2": "#d62728"}
    for ic, traj in trajs.items():
        c = colours[ic]
        if traj.particles:
            P = traj.particles[0]
            ax.scatter(P[:, 0], P[:, 1], s=3, color=c, alpha=0.35)
        s = score(problem, traj)
        ax.plot(traj.x_fine[:, 0], traj.x_fine[:, 1], color=c, lw=1.3,
                label=f"{ic} true path ({'tracked' if s['tracked'] else 'not tracked'}, "
                      f"{'avoided' if s['avoided'] else 'ENTERED avoid set'})")
        ax2.plot(traj.t, traj.R_eps, color=c, label=f"{ic}: R_eps(b)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Circle tracking with the shipped Bumper BCLF (initial beliefs dotted)")
    ax.legend(loc="upper left", fontsize=7)
    ax2.axhline(0.0, color="k", lw=0.8, ls="--")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("R_eps(b) [m]  (<= 0: localised)")
    ax2.set_title("conformal uncertainty over time")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    from beliefcert.io import atomic_path
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png", dpi=130)
    plt.close(fig)


def reproduce(out, episodes=20, horizon=None, progress=False):
    """Figure (both ICs from FIGURE_SEED) and the per-IC table; returns the table dict."""
    from beliefcert.io import atomic_write_text

    problem = CircleBumper() if horizon is None else CircleBumper(horizon=horizon)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trajs = {ic: run_episode(problem, ic, FIGURE_SEED, record_particles=300) for ic in INITIAL_CONDITIONS}
    plot(problem, trajs, out / "fig-reuse.png")
    rows = table(problem, episodes, progress=progress)
    result = {"name": "fig-reuse", "horizon": problem.horizon, "figure_seed": FIGURE_SEED,
              "table_seeds": [TABLE_SEED0, TABLE_SEED0 + episodes - 1],
              "figure": {ic: score(problem, t) for ic, t in trajs.items()}, "table": rows}
    atomic_write_text(out / "fig-reuse.json", json.dumps(result, indent=1))
    md = ["| initial belief | episodes | tracked | avoided | mean tracking error (2nd half) [m] | time localised |",
          "|---|---|---|---|---|---|"]
    for ic, r in rows.items():
        md.append(f"| {ic} N({INITIAL_CONDITIONS[ic][0].tolist()}, {INITIAL_CONDITIONS[ic][1]}^2 I) | "
                  f"{r['episodes']} | {r['tracked']:.2f} | {r['avoided']:.2f} | "
                  f"{r['track_error_mean']:.3f} | {r['localised_fraction']:.2f} |")
    atomic_write_text(out / "fig-reuse.md", "\n".join(md) + "\n")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="table episodes per initial condition")
    ap.add_argument("--horizon", type=float, default=None, help="episode length [s] (default 20)")
    ap.add_argument("--out", default="reuse-circle", help="output folder")
    a = ap.parse_args()
    res = reproduce(a.out, a.episodes, a.horizon, progress=True)
    for ic, r in res["table"].items():
        print(f"{ic}: tracked {r['tracked']:.2f}  avoided {r['avoided']:.2f}  "
              f"error {r['track_error_mean']:.3f} m  localised {r['localised_fraction']:.2f}")
