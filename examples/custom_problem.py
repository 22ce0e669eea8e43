"""Your own problem: a 2-D robot, a beacon it can range to, and a disc it must avoid.

Written only against the documented contract (`beliefcert.problem.ReachAvoidProblem`): a
frozen dataclass of constants plus vectorised functions of all particles ``X`` (N, n).  The
script checks it (`check_problem`), runs one episode of the reference controller behind the
BCBF safety filter, evaluates it over a few episodes with two workers, trains a BCLF for it
(briefly), evaluates the full architecture `ours` with that model and runs the constrained
MCTS baseline `cpomcpow` on it (the generic generative model), passing the problem
object itself to every entry point (no registration needed; the same works on the command line
as ``beliefcert evaluate --env custom_problem:BeaconWorld`` from this folder).

    python examples/custom_problem.py [--episodes K] [--train-steps S] [--out DIR]
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import beliefcert as bc
from beliefcert.problem import check_problem


def _a(*v):
    return np.array(v, dtype=float)


@dataclass(frozen=True, eq=False)
class BeaconWorld:
    name: str = "beacon-world"
    n: int = 2                       # state: position (x, y)
    m: int = 2                       # input: velocity
    dt: float = 0.05
    meas_period: float = 0.1
    ig_period: float = 0.2
    horizon: float = 8.0
    n_particles: int = 500
    eps: float = 0.2                 # localisation ball radius
    delta_l: float = 0.05
    delta_a_bar: float = 0.05
    ref_gain: float = 1.0            # u = ref_gain (goal - mean), what the reference controller needs
    beacon: np.ndarray = field(default_factory=lambda: _a(0.0, 2.0))
    obstacle: np.ndarray = field(default_factory=lambda: _a(1.5, 0.0))
    obstacle_r: float = 0.5
    u_low: np.ndarray = field(default_factory=lambda: _a(-1.0, -1.0))
    u_high: np.ndarray = field(default_factory=lambda: _a(1.0, 1.0))
    sigma: np.ndarray = field(default_factory=lambda: 0.02 * np.eye(2))
    G: np.ndarray = field(default_factory=lambda: np.eye(2))
    bounds: np.ndarray = field(default_factory=lambda: np.array([[-1.0, 4.0], [-2.5, 2.5]]))
    loc_dims: tuple = (0, 1)
    goal_center: np.ndarray = field(default_factory=lambda: _a(3.0, 0.0))
    ig_actions: np.ndarray = field(default_factory=lambda: np.array(
        [[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=float))

    def drift(self, X):
        return np.zeros_like(X)

    def input_matrix(self, X):
        return np.broadcast_to(self.G, (X.shape[0], 2, 2)).copy()

    def _range(self, X):
        return np.linalg.norm(X - self.beacon, axis=1)

    def measure(self, X, rng):      # range to the beacon, noise grows with the range
        r = self._range(X)
        return (r + (0.05 + 0.2 * r) * rng.standard_normal(X.shape[0]))[:, None]

    def log_likelihood(self, z, X):
        r = self._range(X)
        s = 0.05 + 0.2 * r
        return -0.5 * ((z[0] - r) / s) ** 2 - np.log(s)

    def barrier(self, X):           # h = |x - c|^2 - r^2: h < 0 exactly inside the disc
        d = X - self.obstacle
        return np.einsum("ij,ij->i", d, d) - self.obstacle_r ** 2

    def barrier_grad(self, X):
        return 2.0 * (X - self.obstacle)

    def barrier_hess(self, X):
        return np.broadcast_to(2.0 * np.eye(2), (X.shape[0], 2, 2)).copy()

    def in_unsafe(self, X):
        return np.linalg.norm(X - self.obstacle, axis=1) < self.obstacle_r

    def goal_margin(self, X):
        return 0.4 - np.linalg.norm(X - self.goal_center, axis=1)

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def constrain(self, X):
        return X

    def sample_initial(self, N, rng):
        return np.column_stack([rng.uniform(-0.5, 0.5, N), rng.uniform(-1.0, 1.0, N)])

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]


def main(episodes: int = 10, train_steps: int = 3000, out: str | None = None) -> dict:
    world = BeaconWorld()
    check_problem(world)                                    # raises naming what is wrong
    traj = bc.simulate(world, "ref+bcbf", seed=0)
    print("one episode:", traj.metrics)
    # the object goes to the workers once each (pickled: a module-level class, as here)
    res = bc.evaluate(world, "ref+bcbf", episodes=episodes, seed=0, workers=2)
    print(f"ref+bcbf over {episodes} episodes on {res.env}: reach {res.reach:.2f} "
          f"avoid {res.avoid:.2f} success {res.success:.2f}")
    out_dict = {"episode": traj.metrics, "evaluation": res}
    if train_steps > 0:
        # a short BCLF training on the object itself (DQN over beliefs; TrainConfig() defaults,
        # fewer steps -- a real model wants 50k-150k), then the full architecture with it
        import tempfile
        from beliefcert.learning.train import train

        folder = Path(out) if out else Path(tempfile.mkdtemp(prefix="beacon-bclf-"))
        model = folder / "beacon-world.pt"
        train(world, steps=train_steps, out=model, work_dir=folder / "run", progress=False,
              learning_starts=min(500, train_steps // 2), eval_every=0, checkpoint_every=0,
              exploration_fraction=0.5)
        ours = bc.evaluate(world, "ours", episodes=episodes, seed=0, workers=2,
                           options={"model": str(model)})
        print(f"ours ({train_steps}-step BCLF {model}) over {episodes} episodes: reach "
              f"{ours.reach:.2f} avoid {ours.avoid:.2f} success {ours.success:.2f}")
        out_dict["ours"] = ours
    # the constrained MCTS baseline on the same object: the generic generative model built from
    # the contract (no compiled kernel needed; small budgets: about 500 queries/s here)
    mcts = bc.evaluate(world, "cpomcpow", episodes=min(episodes, 2), seed=0,
                       options={"queries": 50, "dt": 0.5})
    print(f"cpomcpow (50 queries every 0.5 s) over {mcts.episodes} episodes: reach "
          f"{mcts.reach:.2f} avoid {mcts.avoid:.2f} success {mcts.success:.2f}")
    out_dict["cpomcpow"] = mcts
    # the name-based alternative (for `beliefcert reproduce`-style configs that name problems):
    # bc.register(bc.EnvSpec("beacon", BeaconWorld, "2-D robot, range beacon, disc obstacle"))
    # bc.evaluate(world.name, "ref+bcbf", ...)
    return out_dict


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes per controller")
    ap.add_argument("--train-steps", type=int, default=3000,
                    help="BCLF training steps (0: skip training and `ours`)")
    ap.add_argument("--out", default=None, help="folder for the trained BCLF (default: a temporary one)")
    a = ap.parse_args()
    main(a.episodes, a.train_steps, a.out)
