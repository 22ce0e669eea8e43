"""Your own problem with a barrier built from the library's geometry primitives (fast path).

`custom_problem.BeaconWorld` writes its barrier by hand (h, gradient, Hessian in numpy); the
BCBF filter then builds the full (N, n, n) Hessian at every step.  Here the avoid set is a disc
*and* a box, and the barrier is declared once as a tree of `beliefcert.geometry` nodes:

    h = smin( ||x - O|| - r ,  smooth-max over the box's faces )

`geo.GeometricBarrier` derives ``barrier``, ``barrier_grad``, ``barrier_hess`` and the BCBF's
fast paths from ``barrier_geometry()``: the tree is compiled into one numba kernel that returns
h, grad h and tr(sigma sigma^T hess h) for all particles (compiled once per tree structure and
cached on disk), and `check_problem` compares that kernel with the tree's numpy evaluation.
The script checks the problem, times one filter call at 8000 particles both ways (compiled
tree vs the same tree in numpy with full Hessians) and runs one episode of ``ref+bcbf``.

    python examples/geometry_problem.py [--particles N]
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import beliefcert as bc
from beliefcert import geometry as geo
from beliefcert.bench import measure
from beliefcert.control.barrier import BeliefCBF
from beliefcert.problem import check_problem

sys.path.insert(0, str(Path(__file__).resolve().parent))
from custom_problem import BeaconWorld  # noqa: E402  (the same robot, sensor and goal)


@dataclass(frozen=True, eq=False)
class BoxBeaconWorld(geo.GeometricBarrier, BeaconWorld):
    """BeaconWorld plus a box [box_lo, box_hi] to avoid; the barrier is a geometry tree.

    `GeometricBarrier` comes first so that its barrier methods replace BeaconWorld's."""

    name: str = "box-beacon-world"
    box_x0: float = 1.2
    box_x1: float = 1.8
    box_y0: float = 0.9
    box_y1: float = 1.5
    smooth: float = 40.0             # sharpness k of the smooth min (1/m); band log(2)/k
    blend: float = 0.05              # blending width of the polynomial smooth max over the faces (m)

    def barrier_geometry(self) -> geo.Node:
        disc = geo.Disc(self.obstacle, self.obstacle_r)                       # > 0 outside the disc
        box = geo.box_outside([self.box_x0, self.box_y0], [self.box_x1, self.box_y1], self.blend)
        return geo.SmoothMin([disc, box], self.smooth)                         # <= both: conservative

    def in_unsafe(self, X):
        in_box = ((X[:, 0] >= self.box_x0) & (X[:, 0] <= self.box_x1)
                  & (X[:, 1] >= self.box_y0) & (X[:, 1] <= self.box_y1))
        return (np.linalg.norm(X - self.obstacle, axis=1) < self.obstacle_r) | in_box


class _NumpyBarrier:
    """The same problem with the tree evaluated in numpy (full Hessians): the slow path."""

    barrier_with_trace = None
    barrier_geometry = None

    def __init__(self, inner):
        self._inner, self._expr = inner, inner.barrier_geometry()

    def __getattr__(self, item):
        return getattr(self._inner, item)

    def barrier_all(self, X):
        return self._expr.field(X)


def main(particles: int = 8000) -> dict:
    world = BoxBeaconWorld()
    check_problem(world)                       # includes: compiled kernel == numpy tree
    rng = np.random.default_rng(0)
    belief = bc.ParticleBelief(world, world.sample_initial(particles, rng), rng)
    u = np.array([1.0, 0.5])
    fast, slow = BeliefCBF(world), BeliefCBF(_NumpyBarrier(world))
    assert np.array_equal(fast.certify(belief, u).u, slow.certify(belief, u).u)
    t_fast = measure(lambda: fast.certify(belief, u), repeat=50)["median_s"]
    t_slow = measure(lambda: slow.certify(belief, u), repeat=10)["median_s"]
    print(f"certify at N = {particles}: compiled tree {1e3 * t_fast:.2f} ms, numpy tree "
          f"{1e3 * t_slow:.2f} ms ({t_slow / t_fast:.1f}x)")
    traj = bc.simulate(world, "ref+bcbf", seed=0)
    print("one episode:", traj.metrics)
    return {"compiled_s": t_fast, "numpy_s": t_slow, "episode": traj.metrics}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=8000)
    main(ap.parse_args().particles)
