"""Registry of controller stacks (the names the CLI and `evaluate` accept).

Each entry names a factory ``factory(problem, **options) -> ControlStack`` by module path, so
heavy dependencies (torch for the BCLF, the planners) load only when that controller is used.
Options are declared with type, default and help; unknown or ill-typed options raise
`InvalidParameterError` listing the valid ones.  New controllers add one `register` call.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

from ..errors import InvalidParameterError, UnknownNameError
from .reference import reference_input  # noqa: F401  (re-exported for convenience)
from .types import ControlStack


@dataclass(frozen=True)
class Option:
    type: Callable[[Any], Any]
    default: Any
    help: str
    choices: tuple | None = None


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


def resolve_options(name: str, **options) -> dict:
    """Defaults merged with validated user options (None values mean 'use the default')."""
    table = spec(name).options
    out = {k: o.default for k, o in table.items()}
    for key, value in options.items():
        if value is None:
            continue
        if key not in table:
            valid = ", ".join(sorted(table)) or "(none)"
            raise InvalidParameterError(f"controller {name!r} has no option {key!r}; valid: {valid}")
        opt = table[key]
        try:
            value = opt.type(value)
        except (TypeError, ValueError) as exc:
            raise InvalidParameterError(f"option {key!r} of {name!r}: invalid value {value!r}") from exc
        if opt.choices is not None and value not in opt.choices:
            raise InvalidParameterError(
                f"option {key!r} of {name!r} must be one of {', '.join(map(str, opt.choices))}, got {value!r}")
        out[key] = value
    return out


def make(name: str, problem, **options) -> ControlStack:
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
