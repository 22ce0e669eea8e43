"""One place per environment (issue 9 item 1): `EnvSpec`, the declarations of `beliefcert.spec`.

What each test catches:
* registering an `EnvSpec` is the one step that makes a name work everywhere names work
  (`make`, the CLI, `beliefcert list`, the training config it declares);
* every optional declaration is read where the library uses it (a declared training config is
  what `train` uses, a declared decoration is what a figure draws, a declared gamma is the
  BCBF's), and a malformed one is refused by `check_problem`, naming the member;
* no algorithm module looks an environment up by name or probes a problem with getattr /
  hasattr (a source scan: a new probe fails it, naming the line).
"""
from __future__ import annotations

import ast
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import problems, spec
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError, UnknownNameError
from test_entry_points import Rail

SRC = Path(__file__).resolve().parents[1] / "src" / "beliefcert"


@dataclass(frozen=True, eq=False)
class DecoratedRail(Rail):
    """Rail with every optional declaration of `beliefcert.spec`."""

    name: str = "decorated-rail"
    cbf_gamma: float = 123.0
    ig_hysteresis: float = 0.05
    bclf_model: str = "rail"

    def train_config(self):
        from beliefcert.learning.train import TrainConfig

        return TrainConfig(steps=77, head_hidden=(16,), latent=4)

    def map_decorations(self):
        return (spec.Marker(0.5, 0.0, "beacon"), spec.Curve1D(lambda X: 1.0 + X[:, 0] ** 2,
                                                               "noise std", "std [m]"))


@pytest.fixture
def registered(monkeypatch):
    """A private registry, so a test's registration does not leak into others."""
    monkeypatch.setattr(problems, "_REGISTRY", dict(problems._REGISTRY))
    return problems.register(spec.EnvSpec("decorated-rail", DecoratedRail, "a rail with extras"))


def test_registering_a_spec_is_the_one_step(registered, capsys):
    from beliefcert.cli import main

    assert "decorated-rail" in bc.env_names()
    p = bc.make("decorated-rail", noise=0.3)
    assert isinstance(p, DecoratedRail) and p.noise == 0.3
    with pytest.raises(InvalidParameterError, match="noise"):
        bc.make("decorated-rail", noise=float("nan"))
    assert main(["list", "decorated-rail"]) == 0
    out = capsys.readouterr().out
    assert "a rail with extras" in out
    assert "77 steps, Q head [16]" in out and "marker 'beacon'" in out
    assert "cbf_gamma        123" in out
    rc = main(["simulate", "--env", "decorated-rail", "--controller", "ref", "--seed", "1"])
    assert rc == 0 and "decorated-rail / ref" in capsys.readouterr().out


def test_the_registry_refuses_what_is_not_a_spec(monkeypatch):
    monkeypatch.setattr(problems, "_REGISTRY", dict(problems._REGISTRY))
    with pytest.raises(InvalidParameterError, match="EnvSpec or a name"):
        problems.register(DecoratedRail)
    with pytest.raises(InvalidParameterError, match="factory must be callable"):
        spec.EnvSpec("x", 3)
    with pytest.raises(InvalidParameterError, match="environment name"):
        spec.EnvSpec("bad name!", DecoratedRail)
    with pytest.raises(UnknownNameError, match="decorated-rail"):
        problems.spec("decorated-rail")
    problems.register("short-form", DecoratedRail, "the three-argument form")   # still accepted
    assert problems.summaries()["short-form"] == "the three-argument form"
    problems.register(spec.EnvSpec("not-a-problem", lambda: object()))
    with pytest.raises(ProblemDefinitionError, match="does not satisfy"):
        bc.make("not-a-problem")


def test_the_shipped_specs_are_their_modules_entries():
    """Each shipped name is registered from its environment module's SPEC, and the module's
    problem declares the environment's settings (not a table elsewhere)."""
    from beliefcert.problems import antenna, bumper, lightdark, space, toy1d

    for mod in (toy1d, lightdark, antenna, bumper, space):
        assert problems.spec(mod.SPEC.name) is mod.SPEC
    assert problems.spec("space-goal") is space.GOAL_SPEC
    # the settings that differ per environment really differ (a table lookup by a wrong name
    # would give the default TrainConfig / gamma 10 / no decorations)
    d = {n: spec.declarations(bc.make(n)) for n in problems.names()}
    assert d["lightdark"]["train_config"].head_hidden == (128, 128, 128)
    assert d["antenna"]["train_config"].guide == "range-descent"
    assert d["antenna"]["cbf_gamma"] == 8000.0 and d["bumper"]["cbf_gamma"] == spec.DEFAULT_GAMMA
    assert d["bumper"]["ig_hysteresis"] == 0.15
    assert d["space-goal"]["bclf_model"] == "space"
    assert d["space-goal"]["train_config"] == d["space"]["train_config"]
    assert d["space"]["fused_step"] and not d["antenna"]["fused_step"]
    assert d["lightdark"]["planner_kernel"] and not d["toy1d"]["planner_kernel"]
    assert [type(x) for x in d["antenna"]["map_decorations"]] == [spec.Marker]
    assert [type(x) for x in d["bumper"]["map_decorations"]] == [spec.Block]
    assert [type(x) for x in d["lightdark"]["map_decorations"]] == [spec.Curve1D]


def test_declared_settings_are_the_ones_used(monkeypatch, tmp_path):
    import importlib

    from beliefcert.control.barrier import BeliefCBF
    from beliefcert.control.lyapunov import _hysteresis
    from beliefcert.learning.checkpoint import default_model_path

    p = DecoratedRail()
    assert BeliefCBF(p).alpha(np.array([2.0]))[0] == pytest.approx(246.0)
    assert BeliefCBF(Rail()).alpha(np.array([2.0]))[0] == pytest.approx(2 * spec.DEFAULT_GAMMA)
    assert _hysteresis(p, None) == 0.05 and _hysteresis(p, 0.2) == 0.2 and _hysteresis(Rail(), None) == 0
    assert default_model_path(p).name == "rail.pt"
    T = importlib.import_module("beliefcert.learning.train")
    seen = {}
    monkeypatch.setattr(T, "_train", lambda env, seed, out, work, cfg, *a: seen.update(cfg=cfg))
    monkeypatch.chdir(tmp_path)
    T.train(p, progress=False, out=tmp_path / "r.pt")
    assert seen["cfg"].steps == 77 and seen["cfg"].head_hidden == (16,)


def test_figures_draw_the_declared_decorations(tmp_path):
    """A declared Marker is drawn at its place on a 2-D map and named in the legend; a declared
    Curve1D is drawn over a 1-D problem; nothing is drawn for a problem declaring none."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from beliefcert import plots

    fig, ax = plt.subplots()
    plots.draw_map(ax, bc.make("antenna"))
    marks = [ln for ln in ax.lines if ln.get_marker() == "x"]
    assert len(marks) == 1 and tuple(marks[0].get_xydata()[0]) == (0.0, 0.8)
    fig2, ax2 = plt.subplots()
    plots.draw_map(ax2, bc.make("antenna", antenna_x=0.4))
    assert tuple([ln for ln in ax2.lines if ln.get_marker() == "x"][0].get_xydata()[0]) == (0.4, 0.8)
    assert [h.get_label() for h in plots._decoration_handles(bc.make("bumper"))] == ["solid notch (wall)"]
    assert plots._decoration_handles(bc.make("toy1d")) == []
    plt.close("all")
    p = DecoratedRail()
    X = p.sample_initial(50, np.random.default_rng(0))
    out = tmp_path / "envs.png"
    plots.plot_envs([{"problem": p, "particles": X, "state": X[0]}], str(out))
    assert out.stat().st_size > 0


@pytest.mark.parametrize("member, value, message", [
    ("train_config", lambda self: {"steps": 5}, "train_config"),
    ("map_decorations", lambda self: ("antenna",), "map_decorations"),
    ("cbf_gamma", -1.0, "cbf_gamma"),
    ("ig_hysteresis", float("nan"), "ig_hysteresis"),
    ("departure_slack", -0.5, "departure_slack"),
    ("roughening", -0.1, "roughening"),
    ("roughening", float("inf"), "roughening"),
    ("bclf_model", "../../etc/passwd", "bclf_model"),
    ("barrier_all", 5, "barrier_all must be a method"),
])
def test_check_problem_refuses_a_malformed_declaration(member, value, message):
    bc.check_problem(DecoratedRail())                       # the well-formed one passes
    if callable(value):
        bad = type("Bad", (DecoratedRail,), {member: value})()
    else:                                                   # a field: set on the instance
        bad = DecoratedRail()
        object.__setattr__(bad, member, value)
    with pytest.raises(ProblemDefinitionError, match=message):
        bc.check_problem(bad)


# --------------------------------------------------------------------------- no name lookups
#: modules that define or resolve environments (allowed to name them / read their members)
_EXEMPT = {"spec.py", "problem.py", "cli.py"}
_ALGORITHMS = ("belief.py", "conformal.py", "closed_loop.py", "sim.py", "evaluate.py",
               "resampling.py", "geometry.py", "geometry_kernel.py", "plots.py", "control",
               "planners", "learning")
_PROBLEM_NAMES = {"problem", "prob", "p", "world", "env"}


def _algorithm_files():
    for entry in _ALGORITHMS:
        path = SRC / entry
        yield from (sorted(path.rglob("*.py")) if path.is_dir() else [path])


def _is_problem(node) -> bool:
    if isinstance(node, ast.Name):
        return node.id in _PROBLEM_NAMES
    return isinstance(node, ast.Attribute) and node.attr == "problem" \
        and isinstance(node.value, ast.Name) and node.value.id == "self"


def _lookups(source: str, where: str, env_names: set) -> list[str]:
    """Every getattr / hasattr probe of a problem and every comparison, subscript or dict
    naming an environment in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                and node.func.id in ("getattr", "hasattr") and node.args \
                and _is_problem(node.args[0]) and not (
                    len(node.args) > 1 and isinstance(node.args[1], ast.Constant)
                    and node.args[1].value == "name"):
            found.append(f"{where}:{node.lineno} {ast.unparse(node)}")
        if isinstance(node, (ast.Compare, ast.Subscript, ast.Dict)):
            consts = [c.value for c in ast.walk(node)
                      if isinstance(c, ast.Constant) and isinstance(c.value, str)]
            hit = env_names.intersection(consts)
            if hit:
                found.append(f"{where}:{node.lineno} names {sorted(hit)}: {ast.unparse(node)[:80]}")
    return found


def test_no_algorithm_probes_a_problem_or_branches_on_an_environment_name():
    env_names = set(problems.names())
    found = [hit for path in _algorithm_files()
             for hit in _lookups(path.read_text(), str(path.relative_to(SRC)), env_names)]
    assert not found, "environment lookups outside beliefcert.spec:\n" + "\n".join(found)


def test_the_scan_sees_a_probe():
    """The scan above is not vacuous: it flags each kind of line it forbids, and only those."""
    src = ("def f(problem, self=None):\n    g = getattr(problem, 'cbf_gamma', 10)\n"
           "    h = hasattr(self.problem, 'light')\n    n = getattr(problem, 'name')\n"
           "    c = {'antenna': 1}\n"
           "    return 1 if problem.name == 'antenna' else 2\n")
    hits = _lookups(src, "x.py", {"antenna"})
    assert [h.split(" ")[0] for h in hits] == ["x.py:2", "x.py:3", "x.py:5", "x.py:6"], hits
    assert sum(1 for _ in _algorithm_files()) > 20
