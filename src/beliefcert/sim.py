"""Multi-rate closed-loop simulation of one episode (the data flow of DESIGN.md).

Time is owned here.  With fine step ``dt`` (the safety-filter rate), at fine step k:

1. every ``ig_period``: ``u_ref = reference(mean, t)`` (the stack's reference law); ``u_ig = ig.act(belief, u_ref, t)``
   (the nominal input is held between IG updates);
2. every step: ``u = filter.certify(belief, u_ig).u`` (or u_ig without a filter);
3. the true state takes an Euler-Maruyama step of the SDE under u (its own noise), the
   belief propagates every particle under the same u;
4. every ``meas_period``: a measurement of the true state updates the belief; the episode
   ends as soon as the belief is in the belief goal set S_b (``terminated = "belief-goal"``),
   or at the timeout (``"timeout"``).  Stopping is decided on the belief, scoring on the true
   state (below), so a "belief-goal" episode can still be not *reached*.

Steps 3 and 4 are `beliefcert.closed_loop.ClosedLoop.step`, shared with the BCLF's RL
environment (`beliefcert.learning.belief_env.BeliefEnv`).

Scoring (Section "Evaluation"): *reached* = the true state is in S_g at the end; *avoided* =
the true state was never in S_a at any fine step; *success* = both; *path length* = length of
the polyline through the true positions at the measurement instants (the path length of an SDE
sample path itself grows without bound as dt -> 0, so it is measured at the sensor rate).  Four independent generator streams (true motion, measurement noise,
belief, controller) are spawned from the episode seed, so a seed fixes the whole episode.
"""
from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from .belief import ParticleBelief
from .control import registry
from .control.types import ControlStack, Decision
from . import resources, validate
from .errors import InvalidParameterError
from .closed_loop import ClosedLoop
from .conformal import goal_test
from .problem import ReachAvoidProblem, rate_steps


#: `EpisodeMetrics.terminated` when the belief entered S_b (not: the true state reached S_g)
BELIEF_GOAL = "belief-goal"
#: the same event's value in records written before it was renamed (2026-12-22)
BELIEF_GOAL_LEGACY = "goal"


@dataclass(frozen=True)
class EpisodeMetrics:
    seed: int
    reached: bool
    avoided: bool
    success: bool
    path_length: float
    duration: float              #: simulated time at the end [s]
    #: why the episode stopped: "belief-goal" (the *belief* entered S_b, the paper's stopping
    #: rule) or "timeout".  It says nothing about the true state: a "belief-goal" episode with
    #: ``reached`` false is a false localisation (S_b holds the true state in S_g only with
    #: probability about 1 - eps).  Records written before 2026-12-22 say "goal" for
    #: "belief-goal" (`BELIEF_GOAL_LEGACY`; `beliefcert.stream` reads it as "belief-goal").
    terminated: str
    n_measurements: int
    n_recoveries: int            #: impossible measurements (update skipped)
    n_infeasible: int            #: safety-filter QPs that were infeasible
    n_filter_modified: int       #: fine steps where the filter changed the input
    wall_time: float             #: seconds of computation
    #: diagnostic (not the paper's scoring): the true state entered S_g at some fine step
    #: before it ever entered S_a (classic reach-avoid "reach first"); ``t_goal`` = first entry
    entered_goal: bool = False
    t_goal: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Trajectory:
    """Time series at the measurement rate plus the true path at the fine rate."""

    problem: ReachAvoidProblem
    controller: str
    t: np.ndarray                #: (K,) times of the records (0 and each measurement)
    true_state: np.ndarray       #: (K, n)
    mean: np.ndarray             #: (K, n)
    std: np.ndarray              #: (K, n) empirical standard deviation of the particles
    R_eps: np.ndarray            #: (K,)
    u: np.ndarray                #: (K, m) input applied just before each record
    W: np.ndarray                #: (K,) W_b(b) reported by the IG layer (NaN if none)
    mode: list                   #: (K,) IG mode
    t_fine: np.ndarray           #: (T,) fine time grid
    x_fine: np.ndarray           #: (T, n) true state at the fine rate
    particles: list              #: snapshots (subsampled particles) at each record, or []
    filter_status: dict          #: counts of SafeAction statuses
    metrics: EpisodeMetrics

    def to_json(self) -> dict:
        return {
            "env": self.problem.name,
            "controller": self.controller,
            "metrics": self.metrics.to_dict(),
            "filter_status": dict(self.filter_status),
            "t": self.t.tolist(),
            "true_state": self.true_state.tolist(),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "R_eps": [None if not math.isfinite(r) else r for r in self.R_eps.tolist()],
            "u": self.u.tolist(),
            "W": [None if not math.isfinite(w) else w for w in self.W.tolist()],
            "mode": list(self.mode),
        }


def episode_streams(seed: int) -> tuple[np.random.Generator, ...]:
    """(true motion, measurement, belief, controller) generators of an episode seed."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(4))


def simulate(problem: ReachAvoidProblem, controller: ControlStack | str = "ref", *,
             seed: int = 0, n_particles: int | None = None, record_particles: int = 0,
             controller_options: dict | None = None, initial_state: np.ndarray | None = None,
             initial_particles: np.ndarray | None = None) -> Trajectory:
    """Run one closed-loop episode and return its `Trajectory` (with `EpisodeMetrics`).

    ``record_particles`` > 0 stores that many particles per record for plots/animations.
    ``initial_state`` / ``initial_particles`` override the problem's samplers.

    Checked before the episode starts (`InvalidParameterError`): ``problem`` is a
    `ReachAvoidProblem`; ``controller`` a registered name or a `ControlStack` (and
    ``controller_options`` only go with a name); ``seed`` an integer in [0, 2**63 - 1];
    ``n_particles`` >= 1 or None; ``record_particles`` >= 0; and the episode's estimated
    memory (`beliefcert.resources.check_episode`) fits in the memory available.
    """
    if not isinstance(problem, ReachAvoidProblem):
        raise InvalidParameterError(
            f"problem must be a ReachAvoidProblem (e.g. beliefcert.make('lightdark')), got {problem!r}")
    if not isinstance(controller, (str, ControlStack)):
        raise InvalidParameterError(
            "controller must be a controller name (a string, see `beliefcert list`) or a "
            f"beliefcert.control.types.ControlStack, got {controller!r}")
    if controller_options is not None and not isinstance(controller_options, dict):
        raise InvalidParameterError(
            f"controller_options must be a dict of option -> value, got {controller_options!r}")
    if controller_options and not isinstance(controller, str):
        raise InvalidParameterError(
            "controller_options apply only to a controller given by name; a ControlStack is "
            f"already built (got options {sorted(controller_options)})")
    seed = validate.seed(seed)
    if n_particles is not None:
        n_particles = validate.count("n_particles", n_particles)
    record_particles = validate.count("record_particles", record_particles, lo=0)
    N = n_particles
    if initial_particles is not None:     # (its shape is checked by ParticleBelief)
        try:
            N = len(initial_particles)
        except TypeError:
            N = 0
    resources.check_episode(problem, N, filtered=False, record_particles=record_particles)
    if isinstance(controller, str):
        stack = registry.make(controller, problem, **(controller_options or {}))
    else:
        stack = controller
    if stack.filter is not None:   # the safety filter's rows need more memory per particle
        resources.check_episode(problem, N, filtered=True, record_particles=record_particles)
    wall0 = time.perf_counter()
    r_true, r_meas, r_belief, r_ctrl = episode_streams(seed)
    dt = problem.dt
    rate_steps(problem.meas_period, dt, "meas_period")     # (checked before any work)
    k_ig = rate_steps(stack.ig_period or problem.ig_period, dt, "ig_period")
    n_steps = int(round(problem.horizon / dt))

    x = problem.initial_state(r_true) if initial_state is None else np.asarray(initial_state, float)
    if x.shape != (problem.n,) or not np.isfinite(x).all():
        raise InvalidParameterError(f"initial state must be a finite ({problem.n},) array")
    track = stack.filter is not None
    if initial_particles is None:
        belief = ParticleBelief.initial(problem, r_belief, n_particles, track_history=track)
    else:
        belief = ParticleBelief(problem, initial_particles, r_belief, track_history=track)
    stack.reset(problem, r_ctrl)

    rec_t, rec_x, rec_mean, rec_std, rec_R, rec_u, rec_W, rec_mode, snaps = [], [], [], [], [], [], [], [], []
    status = Counter()
    n_infeasible = n_modified = 0
    xs = np.empty((n_steps + 1, problem.n))
    xs[0] = x
    loc = list(problem.loc_dims)
    path = 0.0
    decision = Decision(np.zeros(problem.m))
    u = np.zeros(problem.m)

    def record(t: float) -> bool:
        """Append a record; returns whether the belief is in S_b (`ParticleBelief.in_goal_set`,
        decided from the mean and R_eps just recorded rather than computing them again)."""
        mean, R = belief.mean, belief.uncertainty()
        rec_t.append(t)
        rec_x.append(x.copy())
        rec_mean.append(mean)
        rec_std.append(belief.std)
        rec_R.append(R)
        rec_u.append(u.copy())
        rec_W.append(decision.value)
        rec_mode.append(decision.mode)
        if record_particles:
            step = max(1, belief.N // record_particles)
            snaps.append(belief.X[::step][:record_particles].copy())
        return goal_test(problem, mean, R)

    loop = ClosedLoop(problem, x, belief, r_true, r_meas)
    terminated = BELIEF_GOAL if record(0.0) else "timeout"
    k = 0
    while terminated != BELIEF_GOAL and k < n_steps:
        t = k * dt
        if k % k_ig == 0:
            u_ref = stack.reference_input(problem, belief.mean, t)
            decision = stack.ig.act(belief, u_ref, t) if stack.ig is not None else Decision(u_ref)
        u_nom = np.asarray(decision.u, dtype=float)
        if stack.filter is not None:
            action = stack.filter.certify(belief, u_nom)
            u = np.asarray(action.u, dtype=float)
            status[action.status] += 1
            n_infeasible += action.status == "infeasible"
            n_modified += bool(action.modified)
        else:
            u = np.clip(u_nom, problem.u_low, problem.u_high)
        z = loop.step(u)                    # true state, belief, and a measurement if due
        x = loop.x
        k += 1
        xs[k] = x
        if z is not None:
            path += float(np.linalg.norm(x[loc] - rec_x[-1][loc]))
            if record(k * dt):
                terminated = BELIEF_GOAL

    reached = bool(problem.in_goal(x[None])[0])
    path_x = xs[: k + 1]
    # avoided: the true state was in S_a at no fine step (the initial state included); one
    # batched ``in_unsafe`` over the fine path (a row-wise test) instead of one call per step
    in_goal, in_bad = problem.in_goal(path_x), problem.in_unsafe(path_x)
    unsafe = bool(np.any(in_bad))
    first_goal = int(np.argmax(in_goal)) if in_goal.any() else None
    first_bad = int(np.argmax(in_bad)) if in_bad.any() else None
    entered = first_goal is not None and (first_bad is None or first_goal < first_bad)
    metrics = EpisodeMetrics(
        seed=int(seed), reached=reached, avoided=not unsafe, success=reached and not unsafe,
        path_length=path, duration=k * dt, terminated=terminated,
        n_measurements=belief.n_updates, n_recoveries=belief.n_recoveries,
        n_infeasible=int(n_infeasible), n_filter_modified=int(n_modified),
        wall_time=time.perf_counter() - wall0, entered_goal=bool(entered),
        t_goal=None if first_goal is None else first_goal * dt)
    return Trajectory(
        problem=problem, controller=stack.name, t=np.array(rec_t), true_state=np.array(rec_x),
        mean=np.array(rec_mean), std=np.array(rec_std), R_eps=np.array(rec_R), u=np.array(rec_u),
        W=np.array(rec_W, dtype=float), mode=rec_mode, t_fine=np.arange(k + 1) * dt,
        x_fine=xs[: k + 1].copy(), particles=snaps, filter_status=dict(status), metrics=metrics)
