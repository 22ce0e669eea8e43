"""Controller options, declared once: one frozen dataclass per registered controller.

Each field of an options dataclass *is* the option: its name, its type (the annotation), its
default, its help and its valid values (`option`).  Everything else is derived from it:

* the registry's option table (`ControllerOptions.table`, `beliefcert.control.registry`),
  `resolve_options` and the validation of `make(name, problem, **options)`;
* the controller's factory, which receives the validated dataclass (or builds it from plain
  keyword arguments with the same checks: `ControllerOptions.build`);
* `beliefcert list NAME` (default, valid values, help, command-line flag);
* the command line's controller flags (`--bclf`, `--eta`, `--c`, ...; `cli_flags`): a field
  declared with ``cli=True`` gets the flag ``--<name>`` (underscores as dashes); every other
  option is given with ``--opt KEY=VALUE``.  A flag means one thing: every controller that
  accepts it inherits the same field (`cli_flags` refuses two declarations of one flag).

=========  ===============  =====================================================================
name       dataclass        fields
=========  ===============  =====================================================================
ref        `RefOptions`     (none)
ref+bcbf   `RefBCBFOptions` delta_a_bar, gamma (`FilterOptions`), delta_a, horizon_intervals
ref+bclf   `RefBCLFOptions` model, act_particles, subsets, relocalize (`BCLFViewOptions`),
                            bclf, eta, c, conflict_time, conflict_tol
ours       `OursOptions`    those of ref+bclf and of `FilterOptions`
sc         `SCOptions`      `BCLFViewOptions` and `FilterOptions`
cpomcpow   `CPOMCPOWOptions` `PlannerOptions` (dt, queries, depth, ucb_c, ...) and final_tol
cpft-dpw   `CPFTDPWOptions` `PlannerOptions` and n_belief
=========  ===============  =====================================================================

Where a class keyword differs from the option name, the one mapping is the dataclass method
that hands the options over (`RefBCLFOptions.controller_kwargs`: ``bclf`` -> ``condition`` of
`BCLFController`; `FilterOptions.filter_kwargs`: ``gamma`` -> ``alpha`` of `BeliefCBF`, whose
``alpha`` also takes a callable alpha_3).  The planners' UCB exploration constant is ``ucb_c``
everywhere (option, `SearchConfig.ucb_c`, flag ``--ucb-c``); ``c`` is the BCLF coefficient of
Def. BCLF only, and an old ``c=`` given to a planner is refused with a message naming ``ucb_c``
(`ControllerOptions.renamed`).

This module imports nothing heavy (no torch, numba or the planners), so the registry, the
command line and `beliefcert list` read every table without loading a controller.
"""
from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import numpy as np

from .. import validate
from ..errors import InvalidParameterError

__all__ = ["Option", "option", "ControllerOptions", "RefOptions", "FilterOptions",
           "RefBCBFOptions", "BCLFViewOptions", "RefBCLFOptions", "OursOptions", "SCOptions",
           "PlannerOptions", "CPOMCPOWOptions", "CPFTDPWOptions", "options_class", "cli_flags"]

#: BCLF decrease conditions (option ``bclf``): Def. FTBCLF and Def. BCLF
CONDITIONS = ("finite", "asymptotic")
#: default number of particle-subset views of the BCLF (option ``subsets``; 0: all particles)
SUBSETS = 0
#: largest accepted gamma of the BCBF (h^2 alpha_3(h) stays far from float overflow)
MAX_GAMMA = 1e12
#: largest accepted number M of measurement intervals of a mission risk
MAX_INTERVALS = 10**9
#: the planners' planning step of the authors' scripts (the paper also runs dt = 1)
DEFAULT_DT = 0.1
#: largest accepted queries per planning call and tree depth (the planners preallocate
#: queries x depth particle slots)
MAX_QUERIES = 1_000_000
MAX_DEPTH = 100
#: the planners' generative models (option ``kernel``)
KERNELS = ("auto", "generic", "compiled")


def flag(value) -> bool:
    """A boolean option: True/False, 1/0, or the strings 1/true/yes/on and 0/false/no/off."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("1", "true", "yes", "on"):
            return True
        if v in ("0", "false", "no", "off"):
            return False
        raise ValueError(value)
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    raise ValueError(value)


# ------------------------------------------------------------------------- one option
@dataclass(frozen=True)
class Option:
    """One controller option: converter, default, help and its documented valid values.

    ``type`` float: a finite number in [lo, hi] (open ends as flagged; ``inf_ok`` also admits
    +inf); ``type`` int: an integer in [lo, hi] (a float only when integral: 2.0, not 1.5);
    ``type`` str: a string (one of ``choices`` if given); any other ``type`` is a converter
    (e.g. a boolean flag).  ``None`` always means "the default" (which may be resolved from
    the problem by the factory).  `check` raises `InvalidParameterError` naming the option,
    the value and the range.  ``cli``: the option has its own command-line flag
    ``--<name>`` (underscores as dashes; every option can be given as ``--opt KEY=VALUE``).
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
    cli: bool = False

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
        if self.type is flag:
            return "a boolean (1/0, true/false, yes/no, on/off)"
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
            try:
                value = validate.real(label, value, lo=self.lo, hi=self.hi, lo_open=self.lo_open,
                                      hi_open=self.hi_open)
            except InvalidParameterError:
                if not self.inf_ok:
                    raise
                raise InvalidParameterError(f"{label} must be {self.describe()}, got {value!r}") from None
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


def option(default, help: str, *, type: Callable | None = None, choices: tuple | None = None,
           lo: float | None = None, hi: float | None = None, lo_open: bool = False,
           hi_open: bool = False, inf_ok: bool = False, cli: bool = False):
    """A field of an options dataclass: its default and its `Option` metadata.

    ``type`` defaults to the field's annotation (``float``, ``int`` or ``str``, ``| None``
    allowed: None means the default, resolved by the factory where the default is None)."""
    meta = Option(type, default, help, choices=choices, lo=lo, hi=hi, lo_open=lo_open,
                  hi_open=hi_open, inf_ok=inf_ok, cli=cli)
    return field(default=default, metadata={"option": meta})


_TABLES: dict[type, dict[str, Option]] = {}


def _annotated_type(cls, name: str):
    hint = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(hint) if a is not type(None)] \
        if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union else [hint]
    if len(args) != 1 or args[0] not in (float, int, str):
        raise TypeError(f"{cls.__name__}.{name}: annotate float, int or str (optionally | None), "
                        f"or give option(type=...)")
    return args[0]


# ------------------------------------------------------------------------- the dataclasses
@dataclass(frozen=True)
class ControllerOptions:
    """Base of the options dataclasses: construction validates every field.

    ``Options(eta=2.0)`` converts and checks each value against its `Option` (a string
    "2.5" becomes 2.5; an out-of-range value raises `InvalidParameterError` naming the
    option, the value and the valid range); None means the field's default.  `build` makes
    one from a plain dict or keyword arguments (unknown names refused, listing the valid
    ones); `as_dict` gives the resolved options back as a plain dict.
    """

    #: the registered controller these options belong to (in messages)
    controller: ClassVar[str] = "?"
    #: old option name -> new name: refused with a message naming the new one
    renamed: ClassVar[dict] = {}
    #: option added after results were first recorded -> the value that gives the behaviour
    #: from before it existed (NOT necessarily its default: if the default changes later, this
    #: stays), so `from_record` can read an older record that lacks it
    added: ClassVar[dict] = {}

    def __post_init__(self):
        table = self.table()
        for name, opt in table.items():
            value = getattr(self, name)
            value = opt.default if value is None else opt.check(self._label(name), value)
            object.__setattr__(self, name, value)

    @classmethod
    def _label(cls, name: str, controller: str | None = None) -> str:
        return f"option {name!r} of {controller or cls.controller!r}"

    @classmethod
    def table(cls) -> dict[str, Option]:
        """The option table ``{name: Option}`` in field order (derived from the fields)."""
        if cls not in _TABLES:
            out = {}
            for f in dataclasses.fields(cls):
                opt = f.metadata.get("option")
                if opt is None:
                    raise TypeError(f"{cls.__name__}.{f.name} is not declared with option(...)")
                if opt.type is None:
                    opt = dataclasses.replace(opt, type=_annotated_type(cls, f.name))
                out[f.name] = opt
            _TABLES[cls] = out
        return _TABLES[cls]

    @classmethod
    def defaults(cls) -> dict:
        return {k: o.default for k, o in cls.table().items()}

    @classmethod
    def build(cls, options=None, /, *, controller: str | None = None, **values):
        """A validated instance from an instance, a dict and/or keyword arguments (later
        ones win; None values mean 'the default').  Unknown names raise
        `InvalidParameterError` listing the valid ones; a renamed one names its new name."""
        if isinstance(options, cls) and not values:
            return options
        merged: dict = {}
        if isinstance(options, ControllerOptions):
            merged.update(options.as_dict())
        elif options is not None:
            if not isinstance(options, dict):
                raise InvalidParameterError(
                    f"options of {controller or cls.controller!r} must be a dict or "
                    f"{cls.__name__}, got {type(options).__name__}")
            merged.update(options)
        merged.update(values)
        table = cls.table()
        name = controller or cls.controller
        checked = {}
        for key, value in merged.items():
            if key not in table:
                raise InvalidParameterError(cls.unknown(key, name))
            if value is not None:
                checked[key] = table[key].check(cls._label(key, name), value)
        return cls(**checked)

    @classmethod
    def unknown(cls, key, controller: str | None = None) -> str:
        """The message for an option the controller does not have."""
        name = controller or cls.controller
        new = cls.renamed.get(key)
        if new is not None:
            opt = cls.table()[new]
            cli = f"--{new.replace('_', '-')} VALUE or " if opt.cli else ""
            return (f"option {key!r} of {name!r} is now called {new!r}: {opt.help}; give "
                    f"{new}=VALUE (command line: {cli}--opt {new}=VALUE)")
        valid = ", ".join(sorted(cls.table())) or "(none)"
        return f"controller {name!r} has no option {key!r}; valid: {valid}"

    def as_dict(self) -> dict:
        """The resolved options, a plain dict in field order."""
        return {k: getattr(self, k) for k in self.table()}

    @classmethod
    def from_record(cls, recorded: dict) -> dict:
        """The resolved options that ``recorded`` (an `as_dict` written by an earlier version,
        e.g. a cached cell's ``result.options``) stands for today: a renamed option under its
        new name (`renamed`), an option added since at the value that reproduces the behaviour
        from before it existed (`added`, merged over the class hierarchy).  Nothing else is
        filled in, so a record made under other defaults still differs from today's `as_dict`
        (`beliefcert.experiments.runner.cell_key` relies on that)."""
        renamed, added = {}, {}
        for k in reversed(cls.__mro__):
            renamed.update(k.__dict__.get("renamed", {}))
            added.update(k.__dict__.get("added", {}))
        out = {renamed.get(k, k): v for k, v in recorded.items()}
        for name, value in added.items():
            if name in cls.table():
                out.setdefault(name, value)
        return out


@dataclass(frozen=True)
class RefOptions(ControllerOptions):
    """``ref``: no options."""

    controller: ClassVar[str] = "ref"


@dataclass(frozen=True)
class FilterOptions(ControllerOptions):
    """The BCBF safety filter (Algorithm 1, Eq. ConformalQP) of ``ref+bcbf``, ``ours``, ``sc``."""

    delta_a_bar: float | None = option(
        None, "per-interval avoid risk of the BCBF in (0, 1) (default: the problem's, 0.01 or "
        "0.1 on bumper)", lo=0.0, hi=1.0, lo_open=True, hi_open=True, cli=True)
    gamma: float | None = option(
        None, "slope gamma > 0 of the BCBF's class-kappa alpha_3(h) = gamma h of Def. RCBF "
        "(default: the problem's cbf_gamma, else 10)", lo=0.0, hi=MAX_GAMMA, lo_open=True)

    def filter_kwargs(self) -> dict:
        """Keywords of `BeliefCBF`: ``gamma`` is its ``alpha`` (a number gamma means
        alpha_3(h) = gamma h; the class also accepts a callable alpha_3)."""
        return {"delta_a_bar": self.delta_a_bar, "alpha": self.gamma}


@dataclass(frozen=True)
class RefBCBFOptions(FilterOptions):
    """``ref+bcbf``: the reference controller behind the BCBF filter."""

    controller: ClassVar[str] = "ref+bcbf"
    delta_a: float | None = option(
        None, "mission avoid risk in (0, 1); converted per interval by Proposition 1 "
        "(exclusive with delta_a_bar)", lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    horizon_intervals: int | None = option(
        None, "number M >= 1 of measurement intervals for delta_a (default: horizon / "
        "meas_period)", lo=1, hi=MAX_INTERVALS)

    def filter_kwargs(self) -> dict:
        return {**super().filter_kwargs(), "delta_a": self.delta_a,
                "horizon_intervals": self.horizon_intervals}


@dataclass(frozen=True)
class BCLFViewOptions(ControllerOptions):
    """The learned BCLF (`LearnedBCLF`): checkpoint, how it looks at a belief, hysteresis."""

    model: str | None = option(None, "BCLF checkpoint path (default: the shipped "
                               "models/<env>.pt)", cli=True)
    act_particles: int = option(0, "particles >= 0 fed to the BCLF per view (0: all; with "
                                "subsets > 0: the training size)", lo=0)
    subsets: int = option(SUBSETS, "views >= 0 the BCLF averages per decision: K random "
                          "particle subsets of the training size in one forward pass (0: one "
                          "pass on act_particles / all particles)", lo=0)
    relocalize: float | None = option(
        None, "hysteresis in metres, >= 0 or inf: once localised, gather information again only "
        "when R_eps > relocalize (0: the per-step rule of Eq. LyapControl; inf: never; default: "
        "the problem's ig_hysteresis)", lo=0.0, inf_ok=True)
    #: subsets (b276e07): 0, one pass on all particles, was the only view before
    added: ClassVar[dict] = {"subsets": 0}

    def bclf_kwargs(self) -> dict:
        """Keywords of `LearnedBCLF` (besides the checkpoint ``model``)."""
        return {"act_particles": self.act_particles, "subsets": self.subsets}


@dataclass(frozen=True)
class RefBCLFOptions(BCLFViewOptions):
    """``ref+bclf``: reference + minimum-deviation BCLF information gathering (Eq. LyapControl)."""

    controller: ClassVar[str] = "ref+bclf"
    #: depart (DepartureRule, issue 10 item 7): None, the problem's ``departure_slack``, which
    #: is inf (the rule off, the only behaviour before) on every problem that does not declare
    #: one; a problem that declares one (Antenna) changed its parameter hash with it, so its
    #: older cells are recomputed anyway
    added: ClassVar[dict] = {"depart": None}
    bclf: str = option("finite", "BCLF decrease condition: finite-time (Def. FTBCLF, uses eta) "
                       "or asymptotic (Def. BCLF, uses c)", choices=CONDITIONS, cli=True)
    eta: float = option(1.5, "finite-time BCLF coefficient eta > 0 of Def. FTBCLF (larger: more "
                        "information gathering)", lo=0.0, lo_open=True, cli=True)
    c: float = option(0.95, "asymptotic BCLF coefficient c in (0, 1) of Def. BCLF (smaller: more "
                      "information gathering)", lo=0.0, hi=1.0, lo_open=True, hi_open=True,
                      cli=True)
    conflict_time: float = option(1.0, "seconds >= 0 without a W_b decrease before switching to "
                                  "the max-decrease input (Section conflict; 0: off)", lo=0.0)
    conflict_tol: float = option(0.02, "relative W_b drop in [0, 1] that counts as progress for "
                                 "the monitor", lo=0.0, hi=1.0)
    depart: float | None = option(
        None, "horizon-aware IG (DepartureRule), seconds >= 0 or inf: hold the belief localised "
        "with the greedy BCLF input until t + (the reference's travel time) + depart reaches the "
        "horizon (inf: off, Eq. LyapControl as written; default: the problem's departure_slack)",
        lo=0.0, inf_ok=True)

    def controller_kwargs(self) -> dict:
        """Keywords of `BCLFController` (besides ``relocalize``, resolved with the problem):
        ``bclf`` is its ``condition``."""
        return {"condition": self.bclf, "eta": self.eta, "c": self.c,
                "conflict_time": self.conflict_time, "conflict_tol": self.conflict_tol}


@dataclass(frozen=True)
class OursOptions(FilterOptions, RefBCLFOptions):
    """``ours``: reference + BCLF + BCBF (the full architecture)."""

    controller: ClassVar[str] = "ours"


@dataclass(frozen=True)
class SCOptions(FilterOptions, BCLFViewOptions):
    """``sc``: the switching controller of Section AblationCoeff behind the BCBF."""

    controller: ClassVar[str] = "sc"


@dataclass(frozen=True)
class PlannerOptions(ControllerOptions):
    """The constrained tree-search planners (CPOMCPOW, CPFT-DPW; Jamgochian et al. 2023).

    Options left at None (queries, depth, budget, gamma; the leaf at ``auto``) resolve from
    the problem's `PlannerSettings`."""

    renamed: ClassVar[dict] = {"c": "ucb_c"}
    #: kernel (7da0759): before it, the planners ran the compiled kernel where a problem had
    #: one, else the generic model, which is what "auto" does
    added: ClassVar[dict] = {"kernel": "auto"}
    dt: float = option(DEFAULT_DT, "planning time step [s] > 0, a whole multiple of the "
                       "problem's dt (the paper compares 1 and 0.1); the planner re-plans every "
                       "dt, the outer filter still updates at the sensor rate", lo=0.0, hi=1e6,
                       lo_open=True, cli=True)
    queries: int | None = option(None, "simulations per planning call, in [1, 1e6] (default: the "
                                 "problem's planner settings; paper 1e4 Lightdark / 1e3 Antenna, "
                                 "else 1e3)", lo=1, hi=MAX_QUERIES, cli=True)
    depth: int | None = option(None, "max tree depth in [1, 100] (default: the problem's planner "
                               "settings; paper 10 Lightdark / 20 Antenna, else 10)", lo=1,
                               hi=MAX_DEPTH, cli=True)
    ucb_c: float = option(90.0, "UCB exploration constant >= 0 of the tree search (named c "
                          "before; c is the BCLF coefficient of ref+bclf / ours)", lo=0.0, cli=True)
    k_obs: float = option(5.0, "progressive widening k > 0: a new child while #children <= k "
                          "n^alpha", lo=0.0, lo_open=True)
    alpha_obs: float = option(1.0 / 15, "progressive widening alpha in [0, 1)", lo=0.0, hi=1.0,
                              hi_open=True)
    dual_step: float = option(0.5, "constant dual-ascent step size on lambda, >= 0", lo=0.0)
    budget: float | None = option(None, "expected discounted cost budget tau_0 >= 0 (default: the "
                                  "problem's planner settings; 0.5 Lightdark, else 0)", lo=0.0)
    budget_eps: float = option(1e-3, "eps >= 0 added to the budget after every real step", lo=0.0)
    gamma: float | None = option(None, "discount per planning step in (0, 1) (default: the "
                                 "problem's planner settings; 0.99 Antenna, else 0.95)", lo=0.0,
                                 hi=1.0, lo_open=True, hi_open=True)
    cost: str = option("indicator", "cost per step: indicator of S_a, or depth inside S_a",
                       choices=("indicator", "depth"))
    leaf: str = option("auto", "leaf estimator (auto: the problem's planner settings; the "
                       "anchors' choice on Lightdark / Antenna, else zero)",
                       choices=("auto", "zero", "true-cost", "heuristic", "random"))
    stop: bool = option(True, "offer the terminal stop action where the problem's planner "
                        "settings have one (Lightdark, Antenna)", type=flag)
    time_limit: float = option(0.0, "wall-clock budget per planning call [s], >= 0; 0 = none",
                               lo=0.0)
    kernel: str = option("auto", "generative model: auto (the problem's compiled kernel where it "
                         "declares one, else the generic model from its contract), generic, or "
                         "compiled", choices=KERNELS)

    def model_kwargs(self) -> dict:
        """Keywords of `generative_model` (besides the problem and ``dt``)."""
        return {"cost": self.cost, "stop": self.stop, "gamma": self.gamma,
                "budget": self.budget, "kernel": self.kernel}


@dataclass(frozen=True)
class CPOMCPOWOptions(PlannerOptions):
    """``cpomcpow``: constrained POMCPOW."""

    controller: ClassVar[str] = "cpomcpow"
    final_tol: float = option(0.1, "final action: uniform among root scores within this (>= 0) "
                              "of the best", lo=0.0)


@dataclass(frozen=True)
class CPFTDPWOptions(PlannerOptions):
    """``cpft-dpw``: constrained particle filter tree with double progressive widening."""

    controller: ClassVar[str] = "cpft-dpw"
    n_belief: int = option(10, "particles per belief node (bootstrap filter size), in [1, 1e5]",
                           lo=1, hi=100_000)


# ------------------------------------------------------------------------- helpers
def options_class(name: str, table: dict[str, Option]) -> type[ControllerOptions]:
    """An options dataclass made from a plain ``{name: Option}`` table (for a controller
    registered with a dict: it gets the same validation and listing as the built-ins)."""
    fields = []
    for key, opt in table.items():
        if not isinstance(opt, Option):
            raise InvalidParameterError(f"option {key!r} of {name!r} must be an Option, got {opt!r}")
        fields.append((key, Any, field(default=opt.default, metadata={"option": opt})))
    ident = "".join(ch if ch.isalnum() else "_" for ch in name)
    cls = dataclasses.make_dataclass(f"Options_{ident}", fields,
                                     bases=(ControllerOptions,), frozen=True)
    cls.controller = name
    return cls


def cli_flags(classes: dict[str, type[ControllerOptions]]) -> dict[str, tuple[Option, list[str]]]:
    """``{option name: (Option, [controllers])}`` of the options declared with ``cli=True``.

    A flag means one thing: two controllers may share a flag only through the same
    declaration (an equal `Option`); otherwise `ValueError`."""
    out: dict[str, tuple[Option, list[str]]] = {}
    for controller, cls in classes.items():
        for key, opt in cls.table().items():
            if not opt.cli:
                continue
            if key in out and out[key][0] != opt:
                raise ValueError(f"--{key.replace('_', '-')} would mean two things: option {key!r} "
                                 f"of {out[key][1]} and of {controller!r} are declared differently")
            out.setdefault(key, (opt, []))[1].append(controller)
    return out
