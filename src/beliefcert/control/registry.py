"""Registry of controller stacks (the names the CLI and `evaluate` accept).

Each entry names a factory ``factory(problem, options) -> ControlStack`` by module path, so
heavy dependencies (torch for the BCLF, the planners) load only when that controller is used,
and the controller's options dataclass (`beliefcert.control.options`): its fields are the
options, declared once with type, default, valid range and help.  The option table,
`resolve_options`, the validation in `make` and `beliefcert list` all derive from it; unknown
or ill-typed options raise `InvalidParameterError` listing the valid ones.  New controllers
add one `register` call (with an options dataclass, or a plain ``{name: Option}`` dict for a
factory that takes keyword arguments).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from ..errors import InvalidParameterError, UnknownNameError
from .options import (ControllerOptions, CPFTDPWOptions, CPOMCPOWOptions, Option, OursOptions,
                      RefBCBFOptions, RefBCLFOptions, RefOptions, SCOptions, options_class)
from .reference import reference_input  # noqa: F401  (re-exported for convenience)
from .types import ControlStack

__all__ = ["Option", "ControllerSpec", "register", "names", "spec", "resolve_options", "make",
           "make_ref"]


@dataclass(frozen=True)
class ControllerSpec:
    """A registered controller.

    ``declared``: its options dataclass (the factory is called as ``factory(problem,
    options)``), a ``{name: Option}`` dict (the factory is called with keyword arguments;
    the dict becomes an options dataclass for validation and listing), or None: read the
    factory's ``options`` attribute (either of those) when first needed."""

    name: str
    target: str                      #: "module:function" of the factory
    summary: str
    declared: type | dict | None = None

    def factory(self) -> Callable[..., ControlStack]:
        module, func = self.target.split(":")
        return getattr(importlib.import_module(module), func)

    def _declared(self):
        if self.declared is not None:
            return self.declared
        return getattr(self.factory(), "options", {})

    @property
    def options_class(self) -> type[ControllerOptions]:
        """The options dataclass (made from the dict for a dict-declared controller)."""
        d = self._declared()
        if isinstance(d, type) and issubclass(d, ControllerOptions):
            return d
        key = (self.name, id(d))
        if key not in _MADE or _MADE[key][0] is not d:
            _MADE[key] = (d, options_class(self.name, dict(d)))
        return _MADE[key][1]

    @property
    def takes_options(self) -> bool:
        """True when the factory receives the options dataclass (else keyword arguments)."""
        d = self._declared()
        return isinstance(d, type) and issubclass(d, ControllerOptions)

    @property
    def options(self) -> dict[str, Option]:
        """The option table ``{name: Option}`` (derived from the dataclass)."""
        return self.options_class.table()


_REGISTRY: dict[str, ControllerSpec] = {}
_MADE: dict = {}


def register(name: str, target: str, summary: str, options: type | dict | None = None) -> None:
    """Register controller ``name`` built by ``target`` ("module:function").

    ``options``: a `ControllerOptions` dataclass (the factory receives an instance), a dict
    of `Option` (the factory receives keyword arguments), or None (the factory's ``options``
    attribute, either of those; no attribute: no options)."""
    if isinstance(options, dict):
        options = dict(options)
    elif options is not None and not (isinstance(options, type) and issubclass(options, ControllerOptions)):
        raise InvalidParameterError(f"options of controller {name!r} must be a ControllerOptions "
                                    f"dataclass or a dict of Option, got {options!r}")
    _REGISTRY[name] = ControllerSpec(name, target, summary, options)


def names() -> list[str]:
    return list(_REGISTRY)


def spec(name: str) -> ControllerSpec:
    if name not in _REGISTRY:
        raise UnknownNameError("controller", name, names())
    return _REGISTRY[name]


def build_options(name: str, /, **options) -> ControllerOptions:
    """The validated options dataclass of controller ``name`` (None values mean 'use the
    default'; an unknown name, NaN, inf, a wrong type or a value out of range raises
    `InvalidParameterError`)."""
    return spec(name).options_class.build(options, controller=name)


def resolve_options(name: str, /, **options) -> dict:
    """Defaults merged with validated user options, as a plain dict (`build_options`)."""
    return build_options(name, **options).as_dict()


def make(name: str, problem, /, **options) -> ControlStack:
    """Build the named controller stack for a problem (``options``: plain keyword values)."""
    s = spec(name)
    opts = build_options(name, **options)
    factory = s.factory()
    stack = factory(problem, opts) if s.takes_options else factory(problem, **opts.as_dict())
    stack.options = opts.as_dict()
    return stack


# ---------------------------------------------------------------------------- built-ins
def make_ref(problem, options=None, /, **values) -> ControlStack:
    """u_ref only: the state-based reference on the mean, no IG layer, no safety filter."""
    RefOptions.build(options, **values)
    return ControlStack(name="ref")


register("ref", "beliefcert.control.registry:make_ref",
         "reference controller on the belief mean only (no information gathering, no filter)", RefOptions)
register("ref+bcbf", "beliefcert.control.barrier:make_ref_bcbf",
         "reference controller behind the BCBF horizon safety filter (Algorithm 1)", RefBCBFOptions)
register("ref+bclf", "beliefcert.control.lyapunov:make_ref_bclf",
         "reference + minimum-deviation BCLF information gathering (Eq. LyapControl), no filter",
         RefBCLFOptions)
register("ours", "beliefcert.control.lyapunov:make_ours",
         "the full architecture: reference + BCLF + BCBF at their own rates", OursOptions)
register("sc", "beliefcert.control.lyapunov:make_sc",
         "switching controller: max-information policy until R_eps <= 0, then reference (+BCBF)",
         SCOptions)
register("cpomcpow", "beliefcert.planners.cpomcpow:make_cpomcpow",
         "constrained POMCPOW with dual ascent (Jamgochian et al. 2023)", CPOMCPOWOptions)
register("cpft-dpw", "beliefcert.planners.cpft_dpw:make_cpft_dpw",
         "constrained particle filter tree with double progressive widening (Jamgochian et al. 2023)",
         CPFTDPWOptions)
