"""Registry of controller stacks (the names the CLI and `evaluate` accept).

Each entry names a factory ``factory(problem, **options) -> ControlStack`` by module path, so
heavy dependencies (torch for the BCLF, the planners) load only when that controller is used.
Options are declared with type, default and help; unknown or ill-typed options raise
`InvalidParameterError` listing the valid ones.  New controllers add one `register` call.
"""
from __future__ import annotations

import importlib
import math
import os
from dataclasses import dataclass, field
from typing import Any, Callable

from .. import validate
from ..errors import InvalidParameterError, UnknownNameError
from .reference import reference_input  # noqa: F401  (re-exported for convenience)
from .types import ControlStack


@dataclass(frozen=True)
class Option:
    """One controller option: converter, default, help and its documented valid values.

    ``type`` float: a finite number in [lo, hi] (open ends as flagged; ``inf_ok`` also admits
    +inf); ``type`` int: an integer in [lo, hi] (a float only when integral: 2.0, not 1.5);
    ``type`` str: a string (one of ``choices`` if given); any other ``type`` is a converter
    (e.g. a boolean flag).  ``None`` always means "the default" (which may be resolved from
    the problem by the factory).  `check` raises `InvalidParameterError` naming the option,
    the value and the range.
    """

    type: Callable[[Any], Any]
    default: Any
    help: str
    choices: tuple | None = None
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    inf_ok: bool = False

    def describe(self) -> str:
        """The valid values in words."""
        if self.choices is not None:
            return "one of " + ", ".join(map(str, self.choices))
        if self.type is float:
            text = validate._range_text(self.lo, self.hi, self.lo_open, self.hi_open, "a finite number")
            return text + (" or inf" if self.inf_ok else "")
        if self.type is int:
            return validate._range_text(self.lo, self.hi, False, False, "an integer")
        if self.type is str:
            return "a string"
        return f"a value for {getattr(self.type, '__name__', self.type)}"

    def check(self, label: str, value):
        """``value`` converted and checked (`InvalidParameterError` otherwise)."""
        if self.type is float:
            if self.inf_ok and not isinstance(value, bool):
                try:
                    if float(value) == math.inf:
                        return math.inf
                except (TypeError, ValueError):
                    pass
            value = validate.real(label, value, lo=self.lo, hi=self.hi, lo_open=self.lo_open,
                                  hi_open=self.hi_open)
        elif self.type is int:
            value = validate.integer(label, value, lo=self.lo, hi=self.hi)
        elif self.type is str:
            if isinstance(value, os.PathLike):
                value = os.fspath(value)
            if not isinstance(value, str):
                raise InvalidParameterError(f"{label} must be {self.describe()}, got {value!r}")
        else:
            try:
                value = self.type(value)
            except (TypeError, ValueError) as exc:
                raise InvalidParameterError(f"{label}: invalid value {value!r}") from exc
        if self.choices is not None and value not in self.choices:
            raise InvalidParameterError(f"{label} must be {self.describe()}, got {value!r}")
        return value


def check_options(table: dict, controller: str, **values) -> dict:
    """Keyword arguments of a controller factory checked against its option table (for
    factories called directly from Python; None passes through as 'the default')."""
    return {k: v if v is None or k not in table else table[k].check(f"option {k!r} of {controller!r}", v)
            for k, v in values.items()}


@dataclass(frozen=True)
class ControllerSpec:
    """A registered controller.  ``options=None`` means: read the factory's ``options``
    attribute (a dict of `Option`) when first needed, so option tables live beside the code."""

    name: str
    target: str                      #: "module:function" of the factory
    summary: str
    declared: dict | None = None

    def factory(self) -> Callable[..., ControlStack]:
        module, func = self.target.split(":")
        return getattr(importlib.import_module(module), func)

    @property
    def options(self) -> dict:
        if self.declared is not None:
            return self.declared
        return dict(getattr(self.factory(), "options", {}))


_REGISTRY: dict[str, ControllerSpec] = {}


def register(name: str, target: str, summary: str, options: dict | None = None) -> None:
    _REGISTRY[name] = ControllerSpec(name, target, summary, None if options is None else dict(options))


def names() -> list[str]:
    return list(_REGISTRY)


def spec(name: str) -> ControllerSpec:
    if name not in _REGISTRY:
        raise UnknownNameError("controller", name, names())
    return _REGISTRY[name]


def resolve_options(name: str, /, **options) -> dict:
    """Defaults merged with validated user options (None values mean 'use the default').

    Every value is checked against its `Option` (type and documented range); an unknown name,
    NaN, inf, a wrong type or a value out of range raises `InvalidParameterError`."""
    table = spec(name).options
    out = {k: o.default for k, o in table.items()}
    for key, value in options.items():
        if value is None:
            continue
        if key not in table:
            valid = ", ".join(sorted(table)) or "(none)"
            raise InvalidParameterError(f"controller {name!r} has no option {key!r}; valid: {valid}")
        value = table[key].check(f"option {key!r} of {name!r}", value)
        out[key] = value
    return out


def make(name: str, problem, /, **options) -> ControlStack:
    """Build the named controller stack for a problem."""
    s = spec(name)
    opts = resolve_options(name, **options)
    stack = s.factory()(problem, **opts)
    stack.options = opts
    return stack


# ---------------------------------------------------------------------------- built-ins
def make_ref(problem) -> ControlStack:
    """u_ref only: the state-based reference on the mean, no IG layer, no safety filter."""
    return ControlStack(name="ref")


register("ref", "beliefcert.control.registry:make_ref",
         "reference controller on the belief mean only (no information gathering, no filter)", {})
register("ref+bcbf", "beliefcert.control.barrier:make_ref_bcbf",
         "reference controller behind the BCBF horizon safety filter (Algorithm 1)")
register("ref+bclf", "beliefcert.control.lyapunov:make_ref_bclf",
         "reference + minimum-deviation BCLF information gathering (Eq. LyapControl), no filter")
register("ours", "beliefcert.control.lyapunov:make_ours",
         "the full architecture: reference + BCLF + BCBF at their own rates")
register("sc", "beliefcert.control.lyapunov:make_sc",
         "switching controller: max-information policy until R_eps <= 0, then reference (+BCBF)")
register("cpomcpow", "beliefcert.planners.cpomcpow:make_cpomcpow",
         "constrained POMCPOW with dual ascent (Jamgochian et al. 2023)")
register("cpft-dpw", "beliefcert.planners.cpft_dpw:make_cpft_dpw",
         "constrained particle filter tree with double progressive widening (Jamgochian et al. 2023)")
