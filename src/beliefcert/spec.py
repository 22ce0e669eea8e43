"""One place per environment: the `EnvSpec` registry entry and every optional declaration.

An environment is one module (the shipped ones: `beliefcert.problems.<name>`; a user's: any
importable module) holding everything the library knows about it:

========================================  ===============================================
what                                      where it is declared (in the environment module)
========================================  ===============================================
factory, name, one-line summary           ``SPEC = EnvSpec(name, factory, summary)``
physics, sensor, goal / avoid sets        the problem class (`ReachAvoidProblem`)
tuning: BCBF gamma, relocalisation        fields ``cbf_gamma``, ``ig_hysteresis``,
margin, departure slack, default BCLF     ``departure_slack``, ``bclf_model``,
checkpoint, belief-filter roughening      ``roughening`` (overridable, validated)
reference controller and its gains        by structure (`problem.reference_law`): fields
                                          ``ref_gain`` (n == m) or ``kp``, ``kd`` (n == 2m)
BCLF training config                      ``train_config() -> TrainConfig``
MCTS settings and compiled kernel         ``planner_settings()``, ``planner_kernel()``
plot decorations                          ``map_decorations() -> (Marker | Block | Curve1D, ...)``
fast paths (compiled step / barrier)      ``fused_step``, ``barrier_with_trace``,
                                          ``barrier_all``, ``barrier_geometry``
========================================  ===============================================

Registering the spec (``beliefcert.problems.register(SPEC)``) is the one step that adds an
environment to the names the CLI and the experiment configs accept; a problem *object* goes
through every entry point without being registered at all.

Why the per-environment settings sit on the problem class and not in the `EnvSpec` record:
algorithms receive problem objects (built by a user, overridden with ``make(name, **kw)``,
or never registered), and they must find the environment's settings on the object itself,
never by looking its name up in a table.  The spec is the registry entry that names the
module's factory.

Nothing in an algorithm probes a problem with ``getattr`` or branches on its name: every
optional member is read through the functions of this module (and
`beliefcert.planners.settings` for the planners' declarations), each one the single place that
member is resolved, with its documented default, and validated.  Each optional member is a
`typing.Protocol` here or in `beliefcert.problem` (`FAST_PATHS`), and `check_problem`
verifies every declared one (fast paths against the generic path to 1e-10).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol, runtime_checkable

import numpy as np

from .errors import InvalidParameterError, ProblemDefinitionError
from .problem import (_NAME_RE, DEFAULT_GAMMA, FAST_PATHS, ReachAvoidProblem, fast_path,
                      with_overrides)

if TYPE_CHECKING:                                   # pragma: no cover
    from .learning.train import TrainConfig

__all__ = ["EnvSpec", "Marker", "Block", "Curve1D", "DeclaresTrainConfig",
           "DeclaresMapDecorations", "DEFAULT_GAMMA", "cbf_gamma", "relocalization_margin",
           "roughening", "bclf_model", "declared_dz", "train_config", "map_decorations", "fast_path",
           "declarations"]



# --------------------------------------------------------------------------- the registry entry
@dataclass(frozen=True)
class EnvSpec:
    """The registry entry of one environment: its name, its factory and a one-line summary.

    ``factory()`` builds the problem with its defaults (a class is a factory); `make` applies
    validated overrides (`beliefcert.problem.with_overrides`).  Everything else the library
    needs is declared by the problem itself (module docstring)."""

    name: str
    factory: Callable[[], ReachAvoidProblem]
    summary: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not _NAME_RE.fullmatch(self.name):
            raise InvalidParameterError(
                f"an environment name must be 1-64 characters [A-Za-z0-9_.+-] starting with a "
                f"letter or digit, got {self.name!r}")
        if not callable(self.factory):
            raise InvalidParameterError(f"{self.name}: factory must be callable, got {self.factory!r}")
        if not isinstance(self.summary, str):
            raise InvalidParameterError(f"{self.name}: summary must be a string, got {self.summary!r}")

    def make(self, **overrides) -> ReachAvoidProblem:
        """The problem with ``overrides`` applied (each validated; unknown names refused)."""
        problem = self.factory()
        if not isinstance(problem, ReachAvoidProblem):
            raise ProblemDefinitionError(
                f"{self.name}: the factory returned {type(problem).__name__}, which does not "
                f"satisfy the ReachAvoidProblem contract (run beliefcert.check_problem on it)")
        return with_overrides(problem, **overrides)


# --------------------------------------------------------------------------- plot decorations
@dataclass(frozen=True)
class Marker:
    """A point feature drawn on 2-D maps (e.g. Antenna's antenna): ``x``, ``y`` in metres."""

    x: float
    y: float
    label: str
    color: str = "#dc214d"


@dataclass(frozen=True)
class Block:
    """A solid rectangular region (a wall the robot cannot enter, e.g. Bumper's notch):
    lower-left corner ``(x, y)``, width ``w`` and height ``h`` in metres, drawn grey."""

    x: float
    y: float
    w: float
    h: float
    label: str


@dataclass(frozen=True)
class Curve1D:
    """A function of the state drawn over the axis of a 1-D problem on a twin axis (e.g.
    Lightdark's measurement noise std): ``fn(X (K, n)) -> (K,)``."""

    fn: Callable[[np.ndarray], np.ndarray]
    label: str
    ylabel: str
    color: str = "#ff7f0e"


DECORATIONS = (Marker, Block, Curve1D)


# --------------------------------------------------------------------------- optional members
@runtime_checkable
class DeclaresTrainConfig(Protocol):
    """Optional: ``train_config() -> beliefcert.learning.train.TrainConfig``, the DQN settings
    of this environment's BCLF (default ``TrainConfig()``)."""

    def train_config(self) -> "TrainConfig": ...


@runtime_checkable
class DeclaresMapDecorations(Protocol):
    """Optional: ``map_decorations() -> tuple of Marker | Block | Curve1D``, what the figures
    draw besides the goal set, the avoid set and the barrier's zero level (default none)."""

    def map_decorations(self) -> tuple: ...


def _label(problem) -> str:
    return str(getattr(problem, "name", type(problem).__name__))


def cbf_gamma(problem, given=None):
    """The BCBF's alpha_3 (Eq. RCBF): ``given`` when not None, else the problem's
    ``cbf_gamma`` field (a number in (0, 1e12] or a callable), else `DEFAULT_GAMMA`."""
    if given is not None:
        return given
    gamma = getattr(problem, "cbf_gamma", DEFAULT_GAMMA)
    if callable(gamma):
        return gamma
    ok = isinstance(gamma, (int, float, np.integer, np.floating)) and not isinstance(gamma, bool)
    if not ok or not (0.0 < float(gamma) <= 1e12):
        raise ProblemDefinitionError(
            f"{_label(problem)}: cbf_gamma must be a number in (0, 1e12] or a callable "
            f"alpha_3(h), got {gamma!r}")
    return float(gamma)


def _nonnegative_or_inf(problem, field: str, default: float, given, rule: str) -> float:
    """``given`` when not None, else the problem's ``field`` (else ``default``), as a float
    >= 0 (inf allowed); otherwise `ProblemDefinitionError` with ``rule`` in the message."""
    v = getattr(problem, field, default) if given is None else given
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    if isinstance(v, bool) or not (f >= 0.0):
        raise ProblemDefinitionError(f"{_label(problem)}: {field} must be {rule}, got {v!r}")
    return f


def relocalization_margin(problem, given=None) -> float:
    """The BCLF relocalisation margin of `RelocalizationGate`: ``given`` when not None, else
    the problem's ``ig_hysteresis`` (>= 0; inf: never relocalise), else 0."""
    return _nonnegative_or_inf(problem, "ig_hysteresis", 0.0, given,
                               "a number >= 0 (inf: never relocalise)")


def departure_slack(problem, given=None) -> float:
    """The slack (seconds) of the horizon-aware `DepartureRule` of the BCLF controllers:
    ``given`` when not None, else the problem's ``departure_slack``, else inf (off: Eq.
    LyapControl as written)."""
    return _nonnegative_or_inf(problem, "departure_slack", math.inf, given,
                               "a number of seconds >= 0 (inf: off)")


def roughening(problem) -> float:
    """The belief filter's roughening scale (`beliefcert.resampling.roughen`, applied by
    `ParticleBelief.update` after every resampling): the problem's ``roughening`` field, a
    finite number >= 0 in units of the regularised particle filter's optimal bandwidth, else 0
    (off: the plain bootstrap filter, no extra random draws)."""
    v = getattr(problem, "roughening", 0.0)
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    if isinstance(v, bool) or not (0.0 <= f < math.inf):
        raise ProblemDefinitionError(
            f"{_label(problem)}: roughening must be a finite number >= 0 (0: off), got {v!r}")
    return f


def bclf_model(problem) -> str:
    """The name of the shipped BCLF checkpoint the problem uses (``models/<name>.pt``): its
    ``bclf_model`` field (a second task on the same dynamics shares one), else its name."""
    v = getattr(problem, "bclf_model", None)
    if v is None:
        return _label(problem)
    if not isinstance(v, str) or not _NAME_RE.fullmatch(v):
        raise ProblemDefinitionError(
            f"{_label(problem)}: bclf_model must be a checkpoint name [A-Za-z0-9_.+-] or None, "
            f"got {v!r}")
    return v


def declared_dz(problem) -> int | None:
    """The problem's declared measurement width ``dz`` (a positive int), or None where it
    declares none (then `beliefcert.belief.measurement_dim` measures one measurement)."""
    v = getattr(problem, "dz", None)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 1:
        raise ProblemDefinitionError(f"{_label(problem)}: dz must be a positive integer, got {v!r}")
    return int(v)


def train_config(problem) -> "TrainConfig":
    """The problem's declared `TrainConfig` (`DeclaresTrainConfig`), else ``TrainConfig()``."""
    from .learning.train import TrainConfig

    if not isinstance(problem, DeclaresTrainConfig):
        return TrainConfig()
    cfg = problem.train_config()
    if not isinstance(cfg, TrainConfig):
        raise ProblemDefinitionError(
            f"{_label(problem)}: train_config() must return a beliefcert.learning.train."
            f"TrainConfig, got {cfg!r}")
    return cfg


def map_decorations(problem) -> tuple:
    """The problem's declared plot decorations (`DeclaresMapDecorations`), else ``()``."""
    if not isinstance(problem, DeclaresMapDecorations):
        return ()
    items = problem.map_decorations()
    try:
        items = tuple(items)
    except TypeError:
        items = (items,)
    bad = [d for d in items if not isinstance(d, DECORATIONS)]
    if bad:
        raise ProblemDefinitionError(
            f"{_label(problem)}: map_decorations() must return Marker / Block / Curve1D items "
            f"(beliefcert.spec), got {bad[0]!r}")
    return items


def declarations(problem) -> dict[str, Any]:
    """Everything this problem declares beyond the required contract, resolved as the library
    uses it (defaults filled in), e.g. for ``beliefcert list`` or a test: ``{member: value}``;
    fast paths as ``True`` / ``False`` (declared or not)."""
    from .planners.settings import DeclaresPlannerKernel, planner_settings

    out: dict[str, Any] = {
        "cbf_gamma": cbf_gamma(problem),
        "ig_hysteresis": relocalization_margin(problem),
        "departure_slack": departure_slack(problem),
        "roughening": roughening(problem),
        "bclf_model": bclf_model(problem),
        "train_config": train_config(problem),
        "planner_settings": planner_settings(problem),
        "planner_kernel": isinstance(problem, DeclaresPlannerKernel),
        "map_decorations": map_decorations(problem),
    }
    for name in FAST_PATHS:
        out[name] = fast_path(problem, name) is not None
    return out


def describe_declarations(problem) -> list[tuple[str, str]]:
    """`declarations` in words, one ``(member, text)`` per line of ``beliefcert list NAME``."""
    d = declarations(problem)
    cfg, ps = d["train_config"], d["planner_settings"]
    gamma = d["cbf_gamma"]
    fast = [k for k in FAST_PATHS if d[k]]
    return [
        ("module", f"{type(problem).__module__}.{type(problem).__qualname__}"),
        ("cbf_gamma", f"{gamma:g}" if not callable(gamma) else repr(gamma)),
        ("ig_hysteresis", f"{d['ig_hysteresis']:g}"),
        ("departure_slack", "inf (off: information gathering ends at the first localisation)"
                            if math.isinf(d["departure_slack"]) else
                            f"{d['departure_slack']:g} s (hold localised until the reference's "
                            "travel time + slack before the horizon)"),
        ("roughening", f"{d['roughening']:g}" + (" (off)" if d["roughening"] == 0 else
                       " x the optimal bandwidth, after every resampling")),
        ("bclf_model", f"models/{d['bclf_model']}.pt"),
        ("train_config", f"{cfg.steps:,} steps, Q head {list(cfg.head_hidden)}, n_steps {cfg.n_steps}"
                         + (f", guide {cfg.guide}" if cfg.guide else "")),
        ("planner", f"{len(ps.action_table(problem))} actions"
                    + (" (its ig_actions)" if ps.actions is None else "") + ", "
                    f"{ps.queries:,} queries of depth {ps.depth}; generative model: "
                    + ("compiled kernel" if d["planner_kernel"] else "generic (from the contract)")),
        ("fast paths", ", ".join(fast) if fast else "none (generic numpy paths)"),
        ("decorations", ", ".join(f"{type(x).__name__.lower()} '{x.label}'" for x in d["map_decorations"])
                        or "none"),
    ]
