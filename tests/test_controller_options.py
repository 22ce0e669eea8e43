"""Controller options declared once (issue 9 item 6): one frozen dataclass per controller, from
which the registry's table, validation, the factories, the CLI flags and `beliefcert list` come;
no flag with two meanings (``--c`` is the BCLF coefficient, the planners' UCB constant is
``ucb_c``)."""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.belief import ParticleBelief
from beliefcert.cli import main
from beliefcert.control import registry
from beliefcert.control.options import (ControllerOptions, OursOptions, RefBCBFOptions,
                                        RefOptions, cli_flags, option)
from beliefcert.errors import InvalidParameterError

README = Path(__file__).resolve().parents[1] / "README.md"


def _kw_factory(problem, **options):
    """A factory registered with a plain dict table (keyword arguments)."""
    stack = registry.make_ref(problem)
    stack.seen = options
    return stack


@pytest.fixture
def scratch_registry():
    added = []

    def reg(name, *args, **kw):
        registry.register(name, *args, **kw)
        added.append(name)

    yield reg
    for name in added:
        registry._REGISTRY.pop(name, None)


# ------------------------------------------------------------------ tables come from the dataclass
def test_every_registered_table_is_its_dataclass():
    for name in registry.names():
        cls = registry.spec(name).options_class
        assert dataclasses.is_dataclass(cls) and issubclass(cls, ControllerOptions), name
        assert cls.__dataclass_params__.frozen, name
        fields = dataclasses.fields(cls)
        table = registry.spec(name).options
        assert list(table) == [f.name for f in fields], name
        for f in fields:
            assert table[f.name].default == f.default and table[f.name].help, (name, f.name)
        assert registry.resolve_options(name) == cls().as_dict() == cls.defaults(), name
        assert cls.controller == name


def test_a_field_added_to_a_dataclass_is_listed_flagged_and_validated(scratch_registry, capsys):
    @dataclass(frozen=True)
    class WithExtra(RefOptions):
        controller: ClassVar[str] = "x-extra"
        extra_gain: float = option(0.25, "a gain added in the test", lo=0.0, hi=1.0, cli=True)
        steps: int = option(3, "a count added in the test", lo=1)

    scratch_registry("x-extra", "beliefcert.control.registry:make_ref", "test controller", WithExtra)
    assert main(["list", "x-extra"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("extra_gain "))
    assert "default 0.25" in line and "[0, 1]" in line and "[--extra-gain]" in line
    assert "a gain added in the test" in out and "steps" in out
    assert main(["list"]) == 0
    assert "extra_gain, steps" in capsys.readouterr().out
    # validation uses the declared range, naming the option, the value and the range
    with pytest.raises(InvalidParameterError,
                       match=r"^option 'extra_gain' of 'x-extra' must be a finite number in \[0, 1\], got 1\.5$"):
        registry.resolve_options("x-extra", extra_gain=1.5)
    with pytest.raises(InvalidParameterError, match=r"option 'steps' of 'x-extra' must be an integer >= 1"):
        registry.resolve_options("x-extra", steps=0)
    assert registry.resolve_options("x-extra", extra_gain="0.5") == {"extra_gain": 0.5, "steps": 3}
    # the flag it declared is on the command line, and it reaches the options
    from beliefcert import cli

    args = cli.build_parser().parse_args(["simulate", "--env", "toy1d", "--extra-gain", "0.75"])
    assert cli._controller_options(args) == {"extra_gain": 0.75}


def test_a_dict_table_still_registers_with_the_same_checks(scratch_registry):
    table = {"k": registry.Option(float, 2.0, "a number", lo=0.0, lo_open=True)}
    scratch_registry("x-dict", f"{__name__}:_kw_factory", "dict-declared", table)
    stack = registry.make("x-dict", bc.make("toy1d"), k="3")
    assert stack.seen == {"k": 3.0} and stack.options == {"k": 3.0}
    with pytest.raises(InvalidParameterError, match=r"^option 'k' of 'x-dict' must be a finite number > 0, got -1$"):
        registry.make("x-dict", bc.make("toy1d"), k=-1)


# ------------------------------------------------------------------ each dataclass rejects out-of-range values
def _out_of_range(opt):
    """Values outside an Option's documented range (numbers) or choices (strings)."""
    if opt.choices is not None:
        return ["not-a-choice"]
    bad = []
    if opt.type in (float, int):
        if opt.lo is not None:
            bad.append(opt.lo if (opt.lo_open and opt.type is float) else opt.lo - 1)
        if opt.hi is not None:
            bad.append(opt.hi if (opt.hi_open and opt.type is float) else opt.hi + 1)
        if opt.type is float:
            bad.append(math.nan)
        else:
            bad.append(1.5)
    return bad


def test_each_dataclass_rejects_out_of_range_values_naming_field_value_and_range():
    checked = 0
    for name in registry.names():
        cls = registry.spec(name).options_class
        for key, opt in cls.table().items():
            for value in _out_of_range(opt):
                with pytest.raises(InvalidParameterError) as err:
                    cls(**{key: value})
                msg = str(err.value)
                assert msg.startswith(f"option {key!r} of {name!r} must be "), msg
                assert repr(value) in msg or str(value) in msg, msg
                if not (isinstance(value, float) and math.isnan(value)) and value != 1.5:
                    assert opt.describe().split(" or ")[0] in msg, (msg, opt.describe())
                # the same through the registry and through the plain-dict API
                with pytest.raises(InvalidParameterError, match=re.escape(f"option {key!r} of {name!r}")):
                    registry.resolve_options(name, **{key: value})
                checked += 1
    assert checked > 40


def test_construction_converts_and_none_means_the_default():
    o = OursOptions(eta="2.5", c=None, bclf="asymptotic", relocalize="inf")
    assert o.eta == 2.5 and type(o.eta) is float and o.c == 0.95 and o.relocalize == math.inf
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.eta = 1.0
    assert OursOptions.build({"eta": 2.0}, c=0.5) == OursOptions(eta=2.0, c=0.5)
    with pytest.raises(InvalidParameterError, match=r"^controller 'ours' has no option 'zz'; valid: "):
        OursOptions.build(zz=1)


# ------------------------------------------------------------------ factories take the dataclass
def test_factories_take_the_dataclass_a_dict_or_keywords():
    from beliefcert.control.barrier import make_ref_bcbf
    from beliefcert.control.lyapunov import make_ours

    p = bc.make("lightdark")
    a = make_ours(p, OursOptions(bclf="asymptotic", c=0.8, gamma=7.0, delta_a_bar=0.05))
    b = make_ours(p, bclf="asymptotic", c=0.8, gamma=7.0, delta_a_bar=0.05)
    c = registry.make("ours", p, **{"bclf": "asymptotic", "c": 0.8, "gamma": 7.0, "delta_a_bar": 0.05})
    for s in (a, b, c):
        # the one renaming each: bclf -> condition, gamma -> alpha (of alpha_3(h) = gamma h)
        assert s.ig.condition == "asymptotic" and s.ig.c == 0.8
        assert s.filter.alpha.gamma == 7.0 and s.filter.delta_a_bar == 0.05
    f = make_ref_bcbf(p, RefBCBFOptions(delta_a=0.1, horizon_intervals=4))
    assert f.filter.delta_a_bar == pytest.approx(1 - 0.9 ** 0.25)


# ------------------------------------------------------------------ one meaning per flag
def test_no_cli_flag_has_two_meanings():
    classes = {n: registry.spec(n).options_class for n in registry.names()}
    flags = cli_flags(classes)
    assert flags["c"][1] == ["ref+bclf", "ours"]                 # the BCLF coefficient only
    assert flags["ucb_c"][1] == ["cpomcpow", "cpft-dpw"]
    assert "c" not in classes["cpomcpow"].table() and "c" not in classes["cpft-dpw"].table()
    for key, (opt, controllers) in flags.items():
        assert all(classes[c].table()[key] == opt for c in controllers), key

    @dataclass(frozen=True)
    class Clash(ControllerOptions):
        c: float = option(1.0, "another c", lo=0.0, cli=True)

    with pytest.raises(ValueError, match=r"--c would mean two things"):
        cli_flags({**classes, "clash": Clash})


def test_c_on_a_planner_is_refused_naming_ucb_c(capsys):
    p = bc.make("lightdark", horizon=0.2)
    for name in ("cpomcpow", "cpft-dpw"):
        with pytest.raises(InvalidParameterError,
                           match=rf"^option 'c' of '{name}' is now called 'ucb_c': UCB exploration.*--ucb-c"):
            registry.resolve_options(name, c=5.0)
        with pytest.raises(InvalidParameterError, match="ucb_c"):
            bc.evaluate(p, name, episodes=1, options={"c": 5.0})
    from beliefcert.planners import make_cpomcpow

    with pytest.raises(InvalidParameterError, match="is now called 'ucb_c'"):
        make_cpomcpow(p, c=5.0)
    rc = main(["simulate", "--env", "lightdark", "--controller", "cpomcpow", "--set", "horizon=0.2",
               "--queries", "4", "--depth", "2", "--c", "5"])
    err = capsys.readouterr().err
    assert rc == 2 and "ucb_c" in err and "--ucb-c" in err and len(err.strip().splitlines()) == 1
    # --c still sets the BCLF coefficient of the BCLF controllers
    from beliefcert import cli

    args = cli.build_parser().parse_args(["simulate", "--env", "lightdark", "--controller", "ours",
                                          "--c", "0.9", "--ucb-c", "3"])
    assert cli._controller_options(args) == {"c": 0.9, "ucb_c": 3.0}
    assert registry.resolve_options("ours", c=0.9)["c"] == 0.9


def _root_visits(name: str, ucb_c: float) -> np.ndarray:
    p = bc.make("lightdark")
    stack = registry.make(name, p, queries=400, depth=4, ucb_c=ucb_c)
    assert stack.ig.config.ucb_c == ucb_c and stack.options["ucb_c"] == ucb_c
    stack.ig.reset(p, np.random.default_rng(5))
    belief = ParticleBelief.initial(p, np.random.default_rng(6), 200)
    stack.ig.act(belief, np.zeros(p.m), 0.0)
    return np.asarray(stack.ig.last.N, dtype=float)


@pytest.mark.parametrize("name", ["cpomcpow", "cpft-dpw"])
def test_ucb_c_reaches_the_search(name):
    """No exploration bonus concentrates the root visits on the greedy action; a huge one spreads
    them almost uniformly over the actions (UCB's c sqrt(ln N / n) dominates)."""
    greedy, spread = _root_visits(name, 0.0), _root_visits(name, 1e6)
    assert greedy.sum() > 0 and spread.sum() > 0
    share = lambda n: n.max() / n.sum()                         # noqa: E731
    assert share(greedy) > share(spread)
    assert spread.max() - spread.min() <= 0.1 * spread.sum() / len(spread) + 1


# ------------------------------------------------------------------ README shows real output
def test_readme_list_excerpt_is_real_output(capsys):
    text = README.read_text(encoding="utf-8")
    block = text.split("$ beliefcert list ours\n", 1)[1].split("```", 1)[0]
    assert main(["list", "ours"]) == 0
    out = capsys.readouterr().out.splitlines()
    shown = [ln for ln in block.splitlines() if ln.strip() and ln.strip() != "..."]
    assert shown and all(ln in out for ln in shown), [ln for ln in shown if ln not in out]
