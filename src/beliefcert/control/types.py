"""The small interfaces between the layers of the architecture (Fig. ControlStructure).

* an `InfoPolicy` (information-gathering layer: a BCLF controller, an MCTS planner, ...)
  runs at its own period and maps (belief, u_ref, t) to a `Decision`;
* a `SafetyFilter` (the BCBF) runs at the fine rate and maps (belief, u_nominal) to a
  `SafeAction`.
Both are plain objects satisfying these Protocols; nothing subclasses anything.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from ..errors import InvalidParameterError


@dataclass(frozen=True)
class Decision:
    """Output of an information-gathering layer."""

    u: np.ndarray                 #: the nominal input handed to the safety layer
    value: float = math.nan       #: W_b(b) when the layer knows it (BCLF), else NaN
    mode: str = "ref"             #: which branch produced u (e.g. "ref", "ig", "descent", "conflict")


@dataclass(frozen=True)
class SafeAction:
    """Output of a safety filter (Algorithm 1)."""

    u: np.ndarray                 #: the certified input
    status: str = "optimal"       #: "optimal" | "infeasible" | "inactive" (no constraint needed)
    p: int = 0                    #: number of conformal top-p particles constrained
    bound: float = math.nan       #: conformal bound C = rho_(p) of the history scores
    active: int = 0               #: number of active constraints at u
    modified: bool = False        #: whether u differs from the nominal input


@runtime_checkable
class InfoPolicy(Protocol):
    def reset(self, problem, rng: np.random.Generator) -> None: ...
    def act(self, belief, u_ref: np.ndarray, t: float) -> Decision: ...


@runtime_checkable
class SafetyFilter(Protocol):
    def certify(self, belief, u_nominal: np.ndarray) -> SafeAction: ...


@dataclass
class ControlStack:
    """A reference controller (always: it acts on the mean), optionally an information layer
    run every ``ig_period`` seconds (None: the problem's), optionally a safety filter run at
    every fine step.  The simulator owns the clock; the stack owns no time."""

    name: str
    ig: InfoPolicy | None = None
    filter: SafetyFilter | None = None
    ig_period: float | None = None
    options: dict = field(default_factory=dict)
    #: the state-based reference law ``reference(problem, mean, t) -> u`` (None: the library's
    #: `beliefcert.control.reference.reference_input`, which drives the mean to the goal
    #: centre).  A new task with the same sensing (e.g. tracking a circle instead of reaching
    #: a goal, Section ablationReuse) swaps only this and the problem's barrier; the BCLF and
    #: the BCBF stay as they are.  The result is saturated at the problem's input bounds.
    reference: Callable[..., np.ndarray] | None = None

    def reference_input(self, problem, mean: np.ndarray, t: float) -> np.ndarray:
        """u_ref at time ``t`` for the belief mean ``mean`` (saturated at the input box)."""
        if self.reference is None:
            from .reference import reference_input
            return reference_input(problem, mean)
        out = self.reference(problem, mean, t)
        try:
            u = np.asarray(out, dtype=float)
        except (TypeError, ValueError):
            u = None
        if u is None or u.shape != (problem.m,) or not np.isfinite(u).all():
            raise InvalidParameterError(
                f"the reference law of {self.name!r} returned {out!r} at t = {t:g}; it must return "
                f"a finite ({problem.m},) input")
        return np.clip(u, problem.u_low, problem.u_high)

    def reset(self, problem, rng: np.random.Generator) -> None:
        if self.ig is not None:
            self.ig.reset(problem, rng)
        reset = getattr(self.filter, "reset", None)
        if callable(reset):
            reset(problem, rng)
