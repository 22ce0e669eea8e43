"""Registry of the paper's environments: `make(name, **overrides)` and `names()`."""
from __future__ import annotations

from typing import Callable

from ..errors import UnknownNameError
from ..problem import ReachAvoidProblem, with_overrides
from .antenna import Antenna
from .bumper import Bumper
from .lightdark import Lightdark
from .space import SpacePlatform
from .toy1d import Toy1D

_REGISTRY: dict[str, tuple[Callable[[], ReachAvoidProblem], str]] = {}


def register(name: str, factory: Callable[[], ReachAvoidProblem], summary: str) -> None:
    """Register an environment factory under a name (later registrations replace earlier)."""
    _REGISTRY[name] = (factory, summary)


def names() -> list[str]:
    return sorted(_REGISTRY)


def summaries() -> dict[str, str]:
    return {k: v[1] for k, v in sorted(_REGISTRY.items())}


def make(name: str, /, **overrides) -> ReachAvoidProblem:
    """Build a registered problem; overrides replace documented fields and are validated.

    ``name`` is positional-only, so an override called ``name`` reaches `with_overrides`
    (which refuses it with `InvalidParameterError`) instead of a ``TypeError``.  The valid
    values of every field are declared with it (`beliefcert.problem.Param`; see
    `parameter_table`)."""
    if name not in _REGISTRY:
        raise UnknownNameError("environment", name, names())
    return with_overrides(_REGISTRY[name][0](), **overrides)


register("toy1d", Toy1D, "Example 1: 1-D robot, binary sensing region |x| <= 0.1 (Fig. UQ)")
register("lightdark", Lightdark, "Constrained Lightdark: 1-D, noise grows away from x = 10, unsafe x >= 10")
register("antenna", Antenna, "Constrained Antenna: 2-D, range to an antenna, wall with a corridor")
register("bumper", Bumper, "Constrained Bumper: 2-D room, binary bump sensor (1% wrong), avoid disc")
register("space", SpacePlatform, "Space platform, narrow-corridor repair station (Fig. SpaceExperiment)")
register("space-goal", lambda: SpacePlatform(name="space-goal", scenario="goal_avoid"),
         "Space platform, goal and avoid region (Fig. FirstPage)")

__all__ = ["make", "names", "register", "summaries", "Antenna", "Bumper", "Lightdark",
           "SpacePlatform", "Toy1D"]
