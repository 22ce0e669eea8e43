"""Every entry point takes a problem object or a name (issue 9, item 3).

`Rail` below is defined only here (a module-level dataclass, never registered): it goes
through `simulate`, `evaluate` (in this process and in a 2-worker pool), a stream resume,
`train` and the CLI's ``--env MODULE:FACTORY``; a registered name keeps main's results.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.errors import CheckpointError, InvalidParameterError

SRC = str(Path(__file__).resolve().parents[1] / "src")


@dataclass(frozen=True, eq=False)
class Rail:
    """1-D robot on a rail: position sensor with noise, goal at x = 1, wall at x = -1."""

    name: str = "rail"
    n: int = 1
    m: int = 1
    dt: float = 0.05
    meas_period: float = 0.1
    ig_period: float = 0.2
    horizon: float = 1.5
    n_particles: int = 100
    eps: float = 0.3
    delta_l: float = 0.1
    delta_a_bar: float = 0.05
    ref_gain: float = 1.0
    noise: float = 0.2
    u_low: np.ndarray = field(default_factory=lambda: np.array([-1.0]))
    u_high: np.ndarray = field(default_factory=lambda: np.array([1.0]))
    sigma: np.ndarray = field(default_factory=lambda: np.array([[0.02]]))
    G: np.ndarray = field(default_factory=lambda: np.eye(1))
    bounds: np.ndarray = field(default_factory=lambda: np.array([[-2.0, 2.0]]))
    loc_dims: tuple = (0,)
    goal_center: np.ndarray = field(default_factory=lambda: np.array([1.0]))
    ig_actions: np.ndarray = field(default_factory=lambda: np.array([[0.0], [1.0], [-1.0]]))

    def drift(self, X):
        return np.zeros_like(X)

    def input_matrix(self, X):
        return np.ones((X.shape[0], 1, 1))

    def measure(self, X, rng):
        return X + self.noise * rng.standard_normal(X.shape)

    def log_likelihood(self, z, X):
        return -0.5 * ((z[0] - X[:, 0]) / self.noise) ** 2

    def barrier(self, X):               # h = x + 1 >= 0 outside the wall
        return X[:, 0] + 1.0

    def barrier_grad(self, X):
        return np.ones_like(X)

    def barrier_hess(self, X):
        return np.zeros((X.shape[0], 1, 1))

    def in_unsafe(self, X):
        return X[:, 0] < -1.0

    def goal_margin(self, X):
        return 0.2 - np.abs(X[:, 0] - 1.0)

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def constrain(self, X):
        return X

    def sample_initial(self, N, rng):
        return rng.uniform(-0.3, 0.3, (N, 1))

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]


@dataclass(frozen=True, eq=False)
class Rail2(Rail):
    """Same parameters, another class: a stream of Rail must not resume as Rail2."""


def _eps(res):
    return [{k: v for k, v in e.to_dict().items() if k != "wall_time"} for e in res.per_episode]


def test_check_and_simulate_an_unregistered_problem():
    from beliefcert import problems
    from beliefcert.problem import check_problem

    assert "rail" not in problems.names()
    check_problem(Rail())
    traj = bc.simulate(Rail(), "ref+bcbf", seed=3)
    assert traj.metrics.avoided and traj.metrics.duration > 0


def test_evaluate_an_object_with_one_and_two_workers_gives_identical_episodes():
    one = bc.evaluate(Rail(), "ref+bcbf", episodes=4, seed=11, workers=1)
    two = bc.evaluate(Rail(), "ref+bcbf", episodes=4, seed=11, workers=2)
    assert one.env == two.env == "rail"
    assert _eps(one) == _eps(two)
    from beliefcert.evaluate import episode_seed
    assert [e.seed for e in one.per_episode] == [episode_seed(11, i) for i in range(4)]
    assert len({e["path_length"] for e in _eps(one)}) > 1    # episodes differ (seeds used)


def test_env_overrides_on_an_object_apply_with_overrides():
    res = bc.evaluate(Rail(), "ref", episodes=2, seed=0, env_overrides={"horizon": 0.4})
    assert all(e.duration <= 0.4 + 1e-9 for e in res.per_episode)
    assert res.env_overrides == {"horizon": 0.4}
    with pytest.raises(InvalidParameterError, match="nonexistent"):
        bc.evaluate(Rail(), "ref", episodes=1, env_overrides={"nonexistent": 1})


def test_evaluate_a_shipped_problem_object_equals_its_name():
    by_name = bc.evaluate("toy1d", "ref", episodes=2, seed=4, env_overrides={"horizon": 2.0})
    by_obj = bc.evaluate(bc.make("toy1d", horizon=2.0), "ref", episodes=2, seed=4)
    assert by_obj.env == "toy1d"
    assert _eps(by_name) == _eps(by_obj)


def test_a_registered_name_keeps_mains_per_episode_results():
    """Pinned from main (before this change): antenna, ref+bcbf, seed 7, horizon 5 (and the
    reference gain 1 of that time; Antenna declares 3 since issue 10 item 7)."""
    res = bc.evaluate("antenna", "ref+bcbf", episodes=3, seed=7,
                      env_overrides={"horizon": 5.0, "ref_gain": 1.0})
    got = [(e.seed, e.reached, e.avoided, round(e.path_length, 9)) for e in res.per_episode]
    assert got == [(1201125462, False, True, 2.495523242), (3618983171, False, True, 1.903572695),
                   (3831650445, True, True, 3.721000405)]
    assert res.per_episode[0].n_infeasible == 17 and res.per_episode[0].n_filter_modified == 241


def test_stream_headers_for_names_are_unchanged_and_objects_record_their_class():
    from beliefcert.control import registry
    from beliefcert.evaluate import stream_config

    opts = registry.resolve_options("ref+bcbf")
    named = stream_config("antenna", "ref+bcbf", opts, {"horizon": 5.0}, 7, 3, None)
    assert named["fingerprint"] == {"version": bc.__version__, "problem": "c54e7efb27095162"}
    # main's header, bit for bit (pinned hash; ade9f384183d89ea before Antenna's
    # departure_slack and ref_gain = 3, issue 10 item 7)
    assert named["env"] == "antenna"
    obj = stream_config(bc.make("antenna", horizon=5.0), "ref+bcbf", opts, {}, 7, 3, None)
    assert obj["fingerprint"]["problem"] == "c54e7efb27095162"
    assert obj["fingerprint"]["class"] == "beliefcert.problems.antenna:Antenna"
    rail = stream_config(Rail(), "ref", {}, {}, 0, 3, None)
    assert rail["env"] == "rail" and rail["fingerprint"]["class"].endswith(":Rail")
    assert stream_config(Rail(noise=0.3), "ref", {}, {}, 0, 3, None) != rail


def test_stream_of_an_object_resumes_and_refuses_another_problem(tmp_path):
    path = tmp_path / "rail.jsonl"
    full = bc.evaluate(Rail(), "ref", episodes=3, seed=2)
    first = bc.evaluate(Rail(), "ref", episodes=3, seed=2, stream=path)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n")          # header + one episode kept
    resumed = bc.evaluate(Rail(), "ref", episodes=3, seed=2, stream=path)
    assert _eps(resumed) == _eps(first) == _eps(full)
    with pytest.raises(InvalidParameterError, match="another configuration"):
        bc.evaluate(Rail2(), "ref", episodes=3, seed=2, stream=path)        # other class
    with pytest.raises(InvalidParameterError, match="another configuration"):
        bc.evaluate(Rail(noise=0.25), "ref", episodes=3, seed=2, stream=path)   # other params


def test_unpicklable_problem_is_refused_for_workers_with_a_clear_message():
    @dataclass(frozen=True, eq=False)
    class Local(Rail):
        pass

    bc.evaluate(Local(), "ref", episodes=1, workers=1)         # in process: fine
    with pytest.raises(InvalidParameterError, match="module level") as exc:
        bc.evaluate(Local(), "ref", episodes=2, workers=2)
    assert "'rail'" in str(exc.value) and "Local" in str(exc.value)


def test_not_a_problem_and_overrides_on_a_non_dataclass_are_refused():
    with pytest.raises(InvalidParameterError, match="problem object"):
        bc.evaluate(object(), "ref", episodes=1)
    with pytest.raises(InvalidParameterError, match="problem object"):
        bc.evaluate(3, "ref", episodes=1)

    class Plain:                                  # a problem, but not a dataclass
        def __init__(self):
            self.__dict__.update({f: getattr(Rail(), f) for f in Rail.__dataclass_fields__})

        def __getattr__(self, item):
            return getattr(Rail(), item)

    bc.evaluate(Plain(), "ref", episodes=1)
    with pytest.raises(InvalidParameterError, match="dataclass"):
        bc.evaluate(Plain(), "ref", episodes=1, env_overrides={"horizon": 1.0})


def test_experiment_cells_accept_a_problem_object(tmp_path):
    from beliefcert.experiments import Cell
    from beliefcert.experiments.runner import cell_key, fingerprint

    named = Cell("antenna", "ref+bcbf", "R", env_overrides={"horizon": 5.0})
    assert fingerprint(named) == {"version": bc.__version__, "problem": "c54e7efb27095162"}
    cell = Cell(Rail(), "ref", "R")
    key = cell_key(cell, 3, 0)
    assert key["fingerprint"]["class"].endswith(":Rail")
    assert cell_key(Cell(Rail(noise=0.3), "ref", "R"), 3, 0) != key


def test_train_an_object_gives_a_loadable_checkpoint_whose_ours_stack_runs(tmp_path):
    from beliefcert.learning.checkpoint import load_checkpoint
    from beliefcert.learning.train import TrainConfig, train

    cfg = TrainConfig(steps=200, learning_starts=50, eval_every=0, head_hidden=(16,),
                      enc_hidden=(8,), latent=4, obs_particles=16, train_particles=50,
                      buffer_size=1000, checkpoint_every=0, log_every=10_000)
    out, work = tmp_path / "rail.pt", tmp_path / "run"
    r = train(Rail(), config=cfg, out=out, work_dir=work, progress=False)
    assert r.env == "rail" and r.steps == 200 and out.is_file()
    ck = load_checkpoint(out)
    assert ck.env == "rail"
    traj = bc.simulate(Rail(), "ours", seed=0, controller_options={"model": str(out)})
    assert traj.metrics.duration > 0
    # every registered controller runs on this problem defined only here, the BCLF ones with
    # the checkpoint just trained, the planners on the generic generative model
    from beliefcert.control import registry

    tiny = {"dt": 0.2, "queries": 30, "depth": 3}
    ran = set()
    for name in registry.names():
        opts = registry.spec(name).options
        kw = {"model": str(out)} if "model" in opts else tiny if "queries" in opts else {}
        t = bc.simulate(Rail(), name, seed=1, controller_options=kw)
        assert t.metrics.duration > 0 and len(t.u) >= 2 and np.isfinite(t.u).all(), name
        ran.add(name)
    assert {"ref", "ref+bcbf", "ref+bclf", "ours", "sc", "cpomcpow", "cpft-dpw"} <= ran
    run = json.loads((work / "state.json").read_text())["run"]
    assert run["env"] == "rail" and run["problem"]["class"].endswith(":Rail")
    # the resume state refuses another problem with the same name
    with pytest.raises(CheckpointError, match="another problem"):
        train(Rail2(), config=cfg, out=out, work_dir=work, progress=False, resume=True, steps=250)
    with pytest.raises(CheckpointError, match="another problem"):
        train(Rail(noise=0.3), config=cfg, out=out, work_dir=work, progress=False, resume=True,
              steps=250)


def test_train_config_for_an_object_default_or_its_names_config(monkeypatch, tmp_path):
    """An object trains with TrainConfig() unless it declares train_config() (or config= is
    given); default paths use its name."""
    import importlib

    T = importlib.import_module("beliefcert.learning.train")
    seen = {}

    def fake_train(env, seed, out, work, cfg, state, say, env_overrides):
        seen.update(cfg=cfg, out=out, work=work)
        return None

    monkeypatch.setattr(T, "_train", fake_train)
    monkeypatch.chdir(tmp_path)
    T.train(Rail(), progress=False, out=tmp_path / "r.pt")
    assert seen["cfg"] == T.TrainConfig() and seen["work"].name == "train-rail-s0"
    T.train(bc.make("lightdark"), progress=False, out=tmp_path / "l.pt")
    assert seen["cfg"] == bc.make("lightdark").train_config() != T.TrainConfig()
    assert seen["cfg"].head_hidden == (128, 128, 128)           # the paper's Lightdark head
    T.train(Rail(), progress=False, out=tmp_path / "r.pt", config=T.TrainConfig(steps=7))
    assert seen["cfg"].steps == 7
    T.train(Rail(), progress=False, work_dir=tmp_path / "w")
    assert seen["out"].name == "rail.pt"


# ------------------------------------------------------------------ CLI: --env MODULE:FACTORY
FACTORY = '''
from dataclasses import dataclass
from test_entry_points import Rail, Rail2

def make_rail():
    return Rail(horizon=0.6, n_particles=200)   # >= the default obs_particles (128)

def make_rail2():
    return Rail2(horizon=0.6, n_particles=200)

def broken():
    raise RuntimeError("no beacon today")

def not_a_problem():
    return 42

VALUE = 3
'''


def _cli(args, tmp_path, cwd=None):
    env = dict(os.environ, MPLBACKEND="Agg",
               PYTHONPATH=os.pathsep.join([SRC, str(tmp_path), str(Path(__file__).parent)]))
    return subprocess.run([sys.executable, "-m", "beliefcert", *args], capture_output=True,
                          text=True, timeout=240, env=env, cwd=cwd or tmp_path)


@pytest.fixture
def factory_dir(tmp_path):
    (tmp_path / "railfactory.py").write_text(textwrap.dedent(FACTORY))
    return tmp_path


def test_cli_simulate_and_evaluate_a_module_factory(factory_dir):
    js = factory_dir / "ev.json"
    r = _cli(["simulate", "--env", "railfactory:make_rail", "--controller", "ref+bcbf"],
             factory_dir)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("rail / ")
    r = _cli(["evaluate", "--env", "railfactory:make_rail", "--controller", "ref", "--episodes",
              "2", "--workers", "2", "--quiet", "--set", "horizon=0.4", "--json", str(js)],
             factory_dir)
    assert r.returncode == 0, r.stderr
    out = json.loads(js.read_text())
    assert out["env"] == "rail" and out["env_overrides"] == {"horizon": "0.4"}   # as typed
    assert all(e["duration"] <= 0.4 + 1e-9 for e in out["per_episode"])
    lib = bc.evaluate(Rail(horizon=0.6, n_particles=200), "ref", episodes=2, seed=0,
                      env_overrides={"horizon": 0.4})
    assert out["per_episode"] == json.loads(json.dumps(lib.to_json()))["per_episode"]


def test_cli_train_a_module_factory_and_refuse_resuming_another_problem(factory_dir):
    out, work = factory_dir / "rail.pt", factory_dir / "run"
    r = _cli(["train", "--env", "railfactory:make_rail", "--steps", "60", "--out", str(out),
              "--work-dir", str(work), "--quiet"], factory_dir)
    assert r.returncode == 0, r.stderr
    assert "rail, 60 steps" in r.stdout and out.is_file()
    r = _cli(["train", "--env", "railfactory:make_rail2", "--steps", "80", "--out", str(out),
              "--work-dir", str(work), "--resume", "--quiet"], factory_dir)
    assert r.returncode == 2 and "another problem named 'rail'" in r.stderr, r.stderr
    r = _cli(["train", "--env", "railfactory:make_rail", "--seeds", "0-1"], factory_dir)
    assert r.returncode == 2 and "--seeds sweeps a registered environment" in r.stderr


@pytest.mark.parametrize("value, needle", [
    ("nosuchmodule_xyz:make", "cannot import module 'nosuchmodule_xyz'"),
    ("railfactory:missing", "has no attribute 'missing'"),
    ("railfactory:broken", "no beacon today"),
    ("railfactory:not_a_problem", "not a problem"),
    ("railfactory:VALUE", "not callable"),
    ("./railfactory.py:make_rail", "not a file path"),
])
def test_cli_module_factory_errors_exit_2_naming_what(factory_dir, value, needle):
    r = _cli(["simulate", "--env", value], factory_dir)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_help_documents_module_factory():
    from beliefcert.cli import build_parser

    text = build_parser()._subparsers._group_actions[0].choices["simulate"].format_help()
    assert "MODULE:FACTORY" in text and "runs its code" in " ".join(text.split())


def test_pool_with_the_spawn_start_method_ships_the_object(monkeypatch):
    """Spawned workers receive the problem in the initializer's arguments (pickled once per
    worker) and import its class; the episodes equal the in-process ones."""
    import importlib
    E = importlib.import_module("beliefcert.evaluate")   # (bc.evaluate is the function)

    monkeypatch.setattr(E, "_start_method", lambda: "spawn")
    spawned = bc.evaluate(Rail(noise=0.15), "ref", episodes=3, seed=5, workers=2)
    here = bc.evaluate(Rail(noise=0.15), "ref", episodes=3, seed=5, workers=1)
    assert _eps(spawned) == _eps(here)


def test_ray_task_runs_a_problem_object_shipped_by_cloudpickle():
    """What a Ray task does with the spec (without starting Ray: ~10 s): the spec holding the
    object goes through Ray's serializer, the task body builds the stack once per process and
    runs episode i with the evaluation's seed i; results equal the in-process evaluation."""
    pytest.importorskip("ray")
    from ray import cloudpickle

    from beliefcert import executors as X
    from beliefcert.control import registry

    spec = X.EvalSpec(env=Rail(), env_overrides={"horizon": 1.0}, controller="ref+bcbf",
                      options=registry.resolve_options("ref+bcbf"), n_particles=None, seed=11)
    shipped = cloudpickle.loads(cloudpickle.dumps(spec))
    got = [X._ray_episode(shipped, i) for i in range(2)]
    ref = bc.evaluate(Rail(), "ref+bcbf", episodes=2, seed=11, env_overrides={"horizon": 1.0})
    assert [i for i, _ in got] == [0, 1]
    assert [{k: v for k, v in m.to_dict().items() if k != "wall_time"} for _, m in got] == _eps(ref)


def test_load_factory_finds_modules_in_the_current_directory(factory_dir, monkeypatch):
    """The console script has no cwd on sys.path (unlike python -m): load_factory adds it."""
    from beliefcert.cli import load_factory

    monkeypatch.chdir(factory_dir)
    monkeypatch.setattr(sys, "path", [p for p in sys.path
                                      if p not in ("", str(factory_dir), os.getcwd())])
    monkeypatch.delitem(sys.modules, "railfactory", raising=False)
    problem = load_factory("railfactory:make_rail")
    assert problem.name == "rail" and problem.horizon == 0.6 and problem.n_particles == 200
    assert str(factory_dir) in sys.path


def test_experiment_figure_accepts_a_problem_object(tmp_path):
    from beliefcert.experiments import Figure
    from beliefcert.experiments.runner import run_figure

    fig = Figure("rail-fig", "Rail", Rail(), "ref+bcbf", seed=3, env_overrides={"horizon": 0.6})
    js = run_figure(fig, tmp_path, echo=lambda s: None)
    assert (tmp_path / "rail-fig.png").is_file() and (tmp_path / "rail-fig.json").is_file()
    assert js["env"] == "rail" and js["metrics"]["duration"] <= 0.6 + 1e-9   # overrides applied
