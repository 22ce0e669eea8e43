"""Information gathering with a learned belief CLF (Section "Belief Space Lyapunov Control").

The BCLF is the negative optimal value of the belief MDP of `beliefcert.learning.belief_env`:
``W_b(b) = -max_u Q(b, u)`` (Theorems BCLF_value / FBCLF_value and the remark after them).
The Bellman equation gives the expected next value *without propagating the belief*::

    E{W_b(F(b, u))} = (r(b, u) - Q(b, u)) / gamma,    r(b, u) = -1 - R_eps(b)   (Eq. reward)

and with it the decrease conditions, checked for every discrete input u:

* asymptotic (Def. BCLF):   E{W_b(F(b, u))} <= c W_b(b),               c in (0, 1);
* finite-time (Def. FTBCLF): E{W_b(F(b, u))} - W_b(b) <= -min(W_b(b), eta),  eta > 0.

Controllers (all act on *all* particles; the max-pooled network is permutation invariant):

* `BCLFController` - the minimum-deviation law Eq. LyapControl: the constraint applies only
  when R_eps(b) > 0 (then: the admissible input closest to u_ref, or the steepest-descent input
  when none is admissible); when R_eps(b) <= 0 it returns u_ref.  Plus the conflict monitor of
  Section "Using the BCLF to resolve conflict": if W_b has not decreased for ``conflict_time``
  seconds, it applies the direction of maximum decrease until W_b decreases again (in ``ours``
  previewed through the safety filter: the input whose *filtered* version decreases W_b most).
  Optional relocalisation hysteresis (`RelocalizationGate`, option ``relocalize``) and the
  horizon-aware hold-then-depart rule (`DepartureRule`, option ``depart``; not in the paper,
  off unless the problem declares ``departure_slack``: Antenna).
* `SwitchingController` - SC of Section AblationCoeff:
  ``u = argmax_u E{V*(F(b,u))}`` while R_eps(b) > 0, u_ref afterwards.

Continuous u_ref and a discrete Q.  Q is learned only at the K discrete inputs.  We extend it
piecewise-constantly to the input box: an input u "is" its nearest discrete input.  Hence u_ref
itself is admissible (and returned unchanged, zero deviation) iff its nearest discrete input
satisfies the decrease condition; otherwise the answer is the admissible *discrete* input
closest to u_ref (the representative whose Q is known, not a boundary point of its cell).

Why R_eps(b) <= 0 rather than b in S_b for the switch: Eq. LyapControl imposes the constraint
"if R_eps(b) > 0", and Def. BCLF's goal set is {R_eps <= 0}; S_b adds the goal-position
condition, which is the reference controller's job (and the simulator ends the episode in S_b).

Registry factories: `make_ref_bclf` ("ref+bclf"), `make_ours` ("ours": + BCBF), `make_sc` ("sc").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import spec
from ..errors import CheckpointError, InvalidParameterError
from .options import CONDITIONS, SUBSETS, OursOptions, RefBCLFOptions, SCOptions  # noqa: F401
from .types import ControlStack, Decision


# --------------------------------------------------------------------------- the conditions
def expected_next_value(Q: np.ndarray, r: float, gamma: float) -> np.ndarray:
    """E{W_b(F(b, u))} = (r(b, u) - Q(b, u)) / gamma for every input (Bellman, no propagation)."""
    return (float(r) - np.asarray(Q, dtype=float)) / float(gamma)


def decrease_satisfied(expected_next: np.ndarray, W: float, *, condition: str = "finite",
                       c: float = 0.95, eta: float = 1.0) -> np.ndarray:
    """Which inputs satisfy the BCLF decrease condition (Def. BCLF or Def. FTBCLF)."""
    E = np.asarray(expected_next, dtype=float)
    if condition == "asymptotic":
        return E <= float(c) * W
    if condition == "finite":
        return E - W <= -min(W, float(eta))
    raise InvalidParameterError(f"condition must be one of {', '.join(CONDITIONS)}, got {condition!r}")


def nearest_action(actions: np.ndarray, u: np.ndarray) -> int:
    """Index of the discrete input nearest to u (Euclidean)."""
    d = np.asarray(actions, float) - np.asarray(u, float).reshape(1, -1)
    return int(np.argmin(np.einsum("ki,ki->k", d, d)))


def min_deviation(actions: np.ndarray, admissible: np.ndarray, u_ref: np.ndarray,
                  expected_next: np.ndarray) -> tuple[np.ndarray, str]:
    """Eq. LyapControl over the discrete inputs (see the module doc for the continuous u_ref).

    Returns ``(u, mode)``: ``(u_ref, "ig-ref")`` when u_ref's nearest input is admissible, the
    closest admissible input ``"ig"``, or the steepest-descent input ``"descent"`` when no
    input satisfies the condition.
    """
    actions = np.asarray(actions, float)
    u_ref = np.asarray(u_ref, float).reshape(actions.shape[1])
    ok = np.asarray(admissible, bool)
    if ok[nearest_action(actions, u_ref)]:
        return u_ref.copy(), "ig-ref"
    if ok.any():
        d = np.einsum("ki,ki->k", actions - u_ref, actions - u_ref)
        d[~ok] = np.inf
        return actions[int(np.argmin(d))].copy(), "ig"
    return actions[int(np.argmin(expected_next))].copy(), "descent"


# --------------------------------------------------------------------------- the function
@dataclass(frozen=True)
class BCLFEval:
    """The learned BCLF at one belief."""

    Q: np.ndarray              #: (K,) Q(b, u) for every discrete input
    W: float                   #: W_b(b) = -max_u Q(b, u)
    R_eps: float               #: R_eps(b)
    r: float                   #: r(b, u) = -1 - R_eps(b) (independent of u)
    expected_next: np.ndarray  #: (K,) E{W_b(F(b, u))} = (r - Q) / gamma


class LearnedBCLF:
    """W_b and Q from a `BCLFCheckpoint` with the set network.

    How the network looks at a belief (the *view*):

    * ``subsets`` = 0, ``act_particles`` = 0: one pass on every particle (the max-pooled
      network is permutation invariant, so it accepts any number of particles);
    * ``subsets`` = 0, ``act_particles`` = n > 0: one pass on one random subset of n particles;
    * ``subsets`` = K > 0: K random subsets of ``act_particles`` particles each (0: the
      training size, the checkpoint's ``obs_particles`` = 128), all K in one batched forward
      pass; ``Q(b, u) = mean_k Q(o_k, u)`` and ``W_b(b) = mean_k (-max_u Q(o_k, u))``.

    Why subsets: DQN fitted ``Q(o, u) ~ E[r + gamma max_a Q(o', a)]`` where o and o' are
    random 128-particle subsets of the belief (`BeliefEnv` observations).  Averaging over
    subsets gives the function that Bellman equation is about: ``mean_k Q(o_k, u)`` estimates
    ``E_o Q(o, u)`` and ``mean_k (-max_a Q(o_k, a))`` estimates ``E_o' W(o')``, the value the
    target bootstraps from, so ``E{W_b(F(b,u))} = (r - Q(b,u)) / gamma`` holds for this W_b.
    On all 1000 particles the max-pool sees more extreme particles than it was trained on,
    and the prediction is biased (docs/bclf.md, "A faithful decrease test").  Subsets of one
    permutation of the particles are disjoint; K * n > N draws further permutations.
    Inference runs under ``torch.inference_mode`` on one torch thread.
    """

    def __init__(self, checkpoint, *, act_particles: int = 0, subsets: int = 0):
        from ..learning.network import Normaliser

        if checkpoint.arch.get("kind") != "set":
            raise CheckpointError(f"{checkpoint.path!r} is not a particle-set BCLF "
                                  f"(network kind {checkpoint.arch.get('kind')!r})")
        if not (isinstance(subsets, (int, np.integer)) and not isinstance(subsets, bool)
                and subsets >= 0):
            raise InvalidParameterError(f"subsets must be an integer >= 0 (0: one pass), got {subsets!r}")
        if not (isinstance(act_particles, (int, np.integer)) and not isinstance(act_particles, bool)
                and act_particles >= 0):
            raise InvalidParameterError(f"act_particles must be an integer >= 0 (0: all), got {act_particles!r}")
        self.checkpoint = checkpoint
        self.net = checkpoint.net
        self.actions = np.asarray(checkpoint.actions, float)
        self.gamma = float(checkpoint.gamma)
        self.normalise = Normaliser(checkpoint.bounds)
        self.act_particles = int(act_particles)
        self.subsets = int(subsets)
        #: particles per subset in the subset view
        self.subset_size = self.act_particles or int(checkpoint.obs_particles)
        self.rng = np.random.default_rng(0)

    @classmethod
    def for_problem(cls, problem, model: str | None = None, **kwargs) -> "LearnedBCLF":
        """Load ``model`` (default: the shipped models/<env>.pt) and check it fits ``problem``."""
        return cls(_load_cached(problem, model), **kwargs)

    @property
    def view(self) -> str:
        """The view in words: ``all``, ``one subset of n`` or ``K subsets of n``."""
        if self.subsets:
            return f"{self.subsets} subsets of {self.subset_size}"
        return f"one subset of {self.act_particles}" if self.act_particles else "all"

    def _index(self, N: int) -> np.ndarray | None:
        """Row indices (V, n) of the views of an N-particle belief, or None for all of them."""
        rng = self.rng
        if self.subsets:
            s = self.subset_size
            if s >= N:
                return None
            per = N // s
            perms = -(-self.subsets // per)
            idx = np.concatenate([rng.permutation(N)[: per * s] for _ in range(perms)])
            return idx[: self.subsets * s].reshape(self.subsets, s)
        if 0 < self.act_particles < N:
            return rng.choice(N, self.act_particles, replace=False)[None]
        return None

    def _forward(self, x: np.ndarray) -> np.ndarray:
        """The network on a float32 array (..., n_particles, n): float64 (..., K_actions).

        The forward pass runs on one torch thread (the caller's setting is restored after):
        the network is small, and a second OpenMP thread competing with the simulation, the
        numba kernels or other processes for the cores is what makes it slow -- on the space
        platform at 8000 particles one decision took 3.3 ms on one thread and 219 ms on two
        with the 2 cores busy.  The Q-values are bitwise the same for any thread count (each
        particle's row is computed alone; checked on the four shipped models)."""
        import torch

        threads = torch.get_num_threads()
        if threads != 1:
            torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                q = self.net(torch.from_numpy(np.ascontiguousarray(x)))
        finally:
            if threads != 1:
                torch.set_num_threads(threads)
        return q.numpy().astype(float)

    def view_q(self, X: np.ndarray) -> np.ndarray:
        """Q of every view of the particle set X (N, n): float64 (V, K_actions) (V = 1 unless
        ``subsets`` > 0), one forward pass."""
        X = np.asarray(X)
        idx = self._index(X.shape[0])
        x = self.normalise(X) if idx is None else self.normalise(X[idx.ravel()]).reshape(
            idx.shape + (X.shape[1],))
        return self._forward(x if idx is not None else x[None])

    def view_q_many(self, Xs: np.ndarray) -> np.ndarray:
        """`view_q` of B beliefs with the same number of particles, (B, N, n) -> (B, V, K)
        in one forward pass (the Monte Carlo of `beliefcert.learning.decrease_test`)."""
        Xs = np.asarray(Xs)
        B, N, n = Xs.shape
        idx = [self._index(N) for _ in range(B)]
        if idx[0] is None:
            x = self.normalise(Xs.reshape(B * N, n)).reshape(B, 1, N, n)
        else:
            rows = np.concatenate([i.ravel() + b * N for b, i in enumerate(idx)])
            x = self.normalise(Xs.reshape(B * N, n)[rows]).reshape((B,) + idx[0].shape + (n,))
        return self._forward(x)

    @staticmethod
    def reduce(qv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, W) from per-view Q-values (..., V, K): ``Q = mean_v Q_v`` and
        ``W = mean_v (-max_u Q_v)`` (for one view: Q and -max_u Q)."""
        qv = np.asarray(qv, float)
        return qv.mean(axis=-2), (-qv.max(axis=-1)).mean(axis=-1)

    def q_values(self, X: np.ndarray) -> np.ndarray:
        """Q(b, .) for the particle set X (N, n), float64 (K,) (the mean over the views)."""
        return self.view_q(X).mean(axis=0)

    def value(self, X: np.ndarray) -> float:
        """W_b(b): -max_u Q(b, u) for one view, the mean over views of -max_u Q otherwise."""
        return float(self.reduce(self.view_q(X))[1])

    def evaluate(self, belief) -> BCLFEval:
        Q, W = self.reduce(self.view_q(belief.X))
        R = float(belief.uncertainty())
        r = -1.0 - R if math.isfinite(R) else -math.inf
        return BCLFEval(Q=Q, W=float(W), R_eps=R, r=r,
                        expected_next=expected_next_value(Q, r, self.gamma))


# --------------------------------------------------------------------------- controllers
class RelocalizationGate:
    """When the information-gathering constraint is active: ``R_eps(b) > 0``, with hysteresis.

    Eq. LyapControl applies the BCLF constraint whenever ``R_eps(b) > 0``.  With ``margin`` = 0
    (default) that is exactly the rule.  With ``margin`` > 0, once the belief has been localised
    (``R_eps <= 0``) the constraint stays off until ``R_eps > margin``, i.e. until the conformal
    radius exceeds ``eps + margin`` metres; then information gathering resumes until
    ``R_eps <= 0`` again.  ``margin = inf`` gives the one-way switch "gather information until
    localised, then follow the reference" of the SC description (Section AblationCoeff).

    Why: Eq. LyapControl's theorem assumes the reference keeps the estimation error within eps.
    Where the goal lies in the dark (Antenna: no usable measurement near the goal, process noise
    0.04), the conformal radius grows during every drive to the goal as
    ``sqrt(eps^2 + (3.03 * 0.04)^2 T)``, so ``R_eps > 0`` soon after
    leaving the sensor and the per-step rule sends the robot back to the sensor for ever.
    """

    def __init__(self, margin: float = 0.0):
        margin = float(margin)
        if not margin >= 0:
            raise InvalidParameterError(f"relocalize must be >= 0 metres (0: off; inf: never), got {margin!r}")
        self.margin = margin
        self.localised = False

    def reset(self) -> None:
        self.localised = False

    def constrained(self, R_eps: float) -> bool:
        """True when the BCLF constraint applies to a belief with this R_eps."""
        if R_eps <= 0:
            self.localised = True
            return False
        if self.localised and R_eps <= self.margin:
            return False
        self.localised = False
        return True


class DepartureRule:
    """Horizon-aware information gathering: keep the belief localised until it is time to go.

    Eq. LyapControl stops gathering information at the first ``R_eps(b) <= 0`` and hands the
    belief to u_ref.  Where the goal lies in the dark (Antenna: the range noise equals the
    range, and at the goal a stationary robot measures only its range, so the error across
    the antenna-goal direction grows as ``0.04 sqrt(t)`` from the last informative
    measurement on), a robot that localises early and parks at the goal drifts out of it
    before the horizon T.  With ``slack`` finite the IG layer *holds* instead: until the
    departure time it applies the BCLF's greedy input ``argmin_u E{W_b(F(b, u))}`` (SC's input,
    the maximum expected decrease), whether or not the belief is localised: a moving robot
    near an informative region keeps every coordinate observed, and with time left before
    the horizon, deviating from u_ref costs nothing.  The departure time is the first IG
    decision at which ``t + tau(mean) + slack >= T``, where ``tau`` is the time the reference
    law needs, on the noise-free dynamics from the belief mean (Euler at the problem's dt,
    u_ref held over each IG period as in the closed loop), until the mean's eps-ball fits the
    goal set (``goal_margin(mean) >= eps``); if it does not get there in the time left, the
    robot departs at once.  From the departure on the controller is Eq. LyapControl
    unchanged (with its relocalisation gate), and the rule never holds again in that episode.

    ``slack = inf`` (the default of every problem that does not declare ``departure_slack``)
    is Eq. LyapControl as written.  The slack is seconds the reference needs beyond the
    noise-free estimate (the safety filter slows it near constraints) plus the dwell at the
    goal; it is a per-problem tuning choice (Antenna: module doc).  The rule is outside the
    paper, which gives no horizon-aware switch; see docs/bclf.md ("Antenna: hold, then depart").
    """

    def __init__(self, slack: float = math.inf):
        slack = float(slack)
        if not slack >= 0:
            raise InvalidParameterError(f"depart must be >= 0 seconds (inf: off), got {slack!r}")
        self.slack = slack
        #: ``reference(problem, mean, t) -> u``: the stack's law (set by the factories); None:
        #: the library's `beliefcert.control.reference.reference_input`
        self.reference = None
        self.problem = None
        self.departed = not self.active     #: no hold: off, or the episode has departed

    @property
    def active(self) -> bool:
        return math.isfinite(self.slack)

    def reset(self, problem) -> None:
        self.problem, self.departed = problem, not self.active

    def travel_time(self, mean: np.ndarray, t: float, budget: float) -> float:
        """Seconds the reference needs from ``mean`` at time ``t`` until ``goal_margin >= eps``
        on the noise-free dynamics; ``inf`` when that takes more than ``budget`` seconds.

        Cost: one Euler step of one state per fine step of the travel, in numpy (about 15 us
        on the shipped problems: 1.8 s of Antenna travel 0.7 ms, 17 s of space-platform travel
        13 ms), once per IG decision while the rule holds."""
        from ..problem import clip_input, input_effect, rate_steps

        p, ref = self.problem, self.reference
        if ref is None:
            from .reference import reference_input

            def ref(problem, mean, _t):
                return reference_input(problem, mean)
        dt, eps, G = float(p.dt), float(p.eps), p.G
        per = rate_steps(float(p.ig_period), dt, "ig_period")
        x = np.array(mean, dtype=float).reshape(1, -1)
        k, n_max = 0, int(math.floor(budget / dt + 1e-9))
        while True:                # the goal test at each IG decision, as in the closed loop
            if float(p.goal_margin(x)[0]) >= eps:
                return k * dt
            if k + per > n_max:    # the next decision lies beyond the budget
                break
            u = clip_input(p, ref(p, x[0], t + k * dt))
            gu = None if G is None else (G @ u)[None]      # constant over the period
            for _ in range(per):
                effect = input_effect(p, x, u) if gu is None else gu
                x = p.constrain(x + (p.drift(x) + effect) * dt)
            k += per
        return math.inf

    def holding(self, belief, t: float) -> bool:
        """True while the robot should hold (before the departure time); latches to False."""
        if self.departed:
            return False
        mean = belief.mean
        budget = float(self.problem.horizon) - t - self.slack
        if budget <= 0 or not math.isfinite(self.travel_time(mean, t, budget)):
            self.departed = True
            return False
        return True


class BCLFController:
    """Minimum-deviation information gathering (Eq. LyapControl) + conflict monitor."""

    def __init__(self, bclf: LearnedBCLF, *, condition: str = "finite", eta: float = 1.5,
                 c: float = 0.95, conflict_time: float = 1.0, conflict_tol: float = 0.02,
                 relocalize: float = 0.0, depart: float = math.inf):
        if condition not in CONDITIONS:
            raise InvalidParameterError(f"bclf must be one of {', '.join(CONDITIONS)}, got {condition!r}")
        if not (math.isfinite(eta) and eta > 0):
            raise InvalidParameterError(f"eta must be a positive number, got {eta!r}")
        if not (0.0 < c < 1.0):
            raise InvalidParameterError(f"c must lie in (0, 1), got {c!r}")
        if not conflict_time >= 0:
            raise InvalidParameterError(f"conflict_time must be >= 0 (0: off), got {conflict_time!r}")
        self.bclf, self.condition, self.eta, self.c = bclf, condition, float(eta), float(c)
        self.conflict_time, self.conflict_tol = float(conflict_time), float(conflict_tol)
        self.gate = RelocalizationGate(relocalize)
        self.departure = DepartureRule(depart)
        self.safety = None          #: the stack's safety filter (set by `make_ours`), or None
        self._W_ref = self._t_ref = None

    def reset(self, problem, rng: np.random.Generator) -> None:
        self._W_ref = self._t_ref = None
        self.gate.reset()
        self.departure.reset(problem)
        self.bclf.rng = rng

    def admissible(self, ev: BCLFEval) -> np.ndarray:
        return decrease_satisfied(ev.expected_next, ev.W, condition=self.condition, c=self.c,
                                  eta=self.eta)

    def act(self, belief, u_ref: np.ndarray, t: float) -> Decision:
        ev = self.bclf.evaluate(belief)
        u_ref = np.asarray(u_ref, dtype=float)
        constrained = self.gate.constrained(ev.R_eps)
        hold = self.departure.holding(belief, t)
        if not constrained:
            self._W_ref = self._t_ref = None
            if not hold:                                     # constraint inactive: u_ref
                return Decision(u_ref.copy(), ev.W, "ref")
        elif self._stuck(ev.W, t):
            return Decision(self.resolve_conflict(belief, ev), ev.W, "conflict")
        if hold:                                             # DepartureRule: greedy IG
            return Decision(self.bclf.actions[int(np.argmin(ev.expected_next))].copy(), ev.W, "hold")
        u, mode = min_deviation(self.bclf.actions, self.admissible(ev), u_ref, ev.expected_next)
        return Decision(u, ev.W, mode)

    def resolve_conflict(self, belief, ev: BCLFEval) -> np.ndarray:
        """The input of maximum BCLF decrease, as the safety filter will let it through.

        Without a filter (``ref+bclf``): ``argmin_u E{W_b(F(b, u))}`` (Section conflict).  With
        one (``ours``), the greedy input is often the very one the filter blocks (that is the
        conflict), so "resample a new IG input" (Section conflict) is done on what the filter
        would let through: every discrete input is previewed through the filter, and among
        the *moving* inputs that pass (the filtered input keeps at least half the speed and
        the direction within 45 degrees) the one with the lowest E{W_b(F(b, u))} is applied.
        Standing still is not a candidate: W_b has already stagnated under the current
        inputs.  When no moving input passes, the input whose filtered version has the lowest
        expected value (of its nearest discrete input) is applied.
        """
        A = self.bclf.actions
        E = np.asarray(ev.expected_next, dtype=float)
        if self.safety is None:
            return A[int(np.argmin(E))].copy()
        applied = self.safety.preview(belief, A)
        speed = np.linalg.norm(A, axis=1)
        kept = np.einsum("ki,ki->k", applied, A)
        passes = (speed > 0) & (kept >= 0.5 * speed ** 2) & \
            (kept >= np.cos(np.pi / 4) * speed * np.linalg.norm(applied, axis=1))
        if passes.any():
            return A[int(np.argmin(np.where(passes, E, np.inf)))].copy()
        score = np.array([E[nearest_action(A, u)] for u in applied])
        return A[int(np.argmin(score))].copy()

    def _stuck(self, W: float, t: float) -> bool:
        """True when W_b has not dropped by a fraction ``conflict_tol`` for ``conflict_time`` s."""
        if self.conflict_time <= 0:
            return False
        if self._t_ref is None or W < self._W_ref - self.conflict_tol * abs(self._W_ref):
            self._W_ref, self._t_ref = W, t
            return False
        return t - self._t_ref >= self.conflict_time - 1e-9


class SwitchingController:
    """SC (Section AblationCoeff): the max-information input while R_eps > 0, then u_ref."""

    def __init__(self, bclf: LearnedBCLF, *, relocalize: float = 0.0):
        self.bclf = bclf
        self.gate = RelocalizationGate(relocalize)

    def reset(self, problem, rng: np.random.Generator) -> None:
        self.gate.reset()
        self.bclf.rng = rng

    def act(self, belief, u_ref: np.ndarray, t: float) -> Decision:
        ev = self.bclf.evaluate(belief)
        if not self.gate.constrained(ev.R_eps):
            return Decision(np.asarray(u_ref, dtype=float).copy(), ev.W, "ref")
        # argmax_u E{V*(F(b,u))} = argmin_u E{W_b(F(b,u))} = argmax_u Q(b,u)
        return Decision(self.bclf.actions[int(np.argmin(ev.expected_next))].copy(), ev.W, "ig")


# --------------------------------------------------------------------------- factories
_CACHE: dict = {}


def _load_cached(problem, model: str | None):
    from ..learning.checkpoint import default_model_path, load_checkpoint

    path = Path(model).expanduser() if model else default_model_path(problem)
    try:
        key = (str(path.resolve()), path.stat().st_mtime_ns, problem.name)
    except OSError:
        key = None
    if key is not None and key in _CACHE:
        return _CACHE[key]
    ck = load_checkpoint(path, problem)
    if key is not None:
        _CACHE[key] = ck
    return ck


def _hysteresis(problem, relocalize) -> float:
    """The relocalisation margin: the option, else the problem's ``ig_hysteresis`` (else 0;
    `beliefcert.spec.relocalization_margin`)."""
    return spec.relocalization_margin(problem, relocalize)


def _bclf(problem, o) -> LearnedBCLF:
    return LearnedBCLF.for_problem(problem, o.model, **o.bclf_kwargs())


def _controller(problem, o: RefBCLFOptions) -> BCLFController:
    return BCLFController(_bclf(problem, o), **o.controller_kwargs(),
                          relocalize=_hysteresis(problem, o.relocalize),
                          depart=spec.departure_slack(problem, o.depart))


def _bind_reference(ig: BCLFController, stack: ControlStack) -> ControlStack:
    """The departure rule estimates travel times with the stack's own reference law (looked
    up at call time, so a reference swapped in later is the one used)."""
    ig.departure.reference = stack.reference_input
    return stack


def make_ref_bclf(problem, options: RefBCLFOptions | dict | None = None, /, **values) -> ControlStack:
    """ref+bclf: reference + minimum-deviation BCLF information gathering, no safety filter.

    ``options``: a `RefBCLFOptions` (or a dict), and/or its fields as keywords (validated)."""
    o = RefBCLFOptions.build(options, **values)
    ig = _controller(problem, o)
    return _bind_reference(ig, ControlStack(name="ref+bclf", ig=ig, filter=None, ig_period=None))


def make_ours(problem, options: OursOptions | dict | None = None, /, **values) -> ControlStack:
    """ours: reference + BCLF (IG period) + BCBF safety filter (every fine step).

    ``options``: an `OursOptions` (or a dict), and/or its fields as keywords (validated)."""
    from .barrier import BeliefCBF

    o = OursOptions.build(options, **values)
    ig = _controller(problem, o)
    ig.safety = BeliefCBF(problem, **o.filter_kwargs())   # previewed by the monitor
    return _bind_reference(ig, ControlStack(name="ours", ig=ig, filter=ig.safety, ig_period=None))


def make_sc(problem, options: SCOptions | dict | None = None, /, **values) -> ControlStack:
    """sc: max-information policy until R_eps <= 0, then the reference; behind the BCBF.

    ``options``: an `SCOptions` (or a dict), and/or its fields as keywords (validated)."""
    from .barrier import BeliefCBF

    o = SCOptions.build(options, **values)
    ig = SwitchingController(_bclf(problem, o), relocalize=_hysteresis(problem, o.relocalize))
    return ControlStack(name="sc", ig=ig, filter=BeliefCBF(problem, **o.filter_kwargs()),
                        ig_period=None)
