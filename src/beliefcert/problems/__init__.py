"""Registry of the environments: `make(name, **overrides)`, `names()`, `register(spec)`.

Each shipped environment is one module here holding its problem class (physics, sensor, sets,
tuning fields, reference gains and its declarations: training config, planner settings and
kernel, plot decorations, fast paths) and its registry entry ``SPEC``
(`beliefcert.spec.EnvSpec`).  Registering a spec is the one step that adds an environment's
name; see `beliefcert.spec` for where each per-environment setting is declared.
"""
from __future__ import annotations

from typing import Callable

from ..errors import InvalidParameterError, UnknownNameError
from ..problem import ReachAvoidProblem
from ..spec import EnvSpec
from . import antenna, bumper, lightdark, space, toy1d
from .antenna import Antenna
from .bumper import Bumper
from .lightdark import Lightdark
from .space import SpacePlatform
from .toy1d import Toy1D

_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec | str, factory: Callable[[], ReachAvoidProblem] | None = None,
             summary: str = "") -> EnvSpec:
    """Register an environment: ``register(SPEC)`` with an `EnvSpec`, or the short form
    ``register(name, factory, summary)``.  A later registration of a name replaces the
    earlier one.  Returns the spec."""
    if isinstance(spec, str):
        spec = EnvSpec(spec, factory, summary)
    elif factory is not None:
        raise InvalidParameterError("register(spec) takes an EnvSpec alone, or (name, factory, summary)")
    if not isinstance(spec, EnvSpec):
        raise InvalidParameterError(f"register needs an EnvSpec or a name, got {spec!r}")
    _REGISTRY[spec.name] = spec
    return spec


def names() -> list[str]:
    return sorted(_REGISTRY)


def summaries() -> dict[str, str]:
    return {k: v.summary for k, v in sorted(_REGISTRY.items())}


def spec(name: str) -> EnvSpec:
    """The registered `EnvSpec` of ``name`` (`UnknownNameError` listing the names otherwise)."""
    if name not in _REGISTRY:
        raise UnknownNameError("environment", name, names())
    return _REGISTRY[name]


def make(name: str, /, **overrides) -> ReachAvoidProblem:
    """Build a registered problem; overrides replace documented fields and are validated.

    ``name`` is positional-only, so an override called ``name`` reaches `with_overrides`
    (which refuses it with `InvalidParameterError`) instead of a ``TypeError``.  The valid
    values of every field are declared with it (`beliefcert.problem.Param`; see
    `parameter_table`)."""
    return spec(name).make(**overrides)


for _module in (toy1d, lightdark, antenna, bumper, space):
    register(_module.SPEC)
register(space.GOAL_SPEC)

__all__ = ["make", "names", "register", "spec", "summaries", "EnvSpec", "Antenna", "Bumper",
           "Lightdark", "SpacePlatform", "Toy1D"]
