"""Mutation-killing tests for evaluate.py (docs/mutation.md).

The rates are computed on hand-made episode records in which reach, avoid, success and
reach-first all differ, so that a rate reading the wrong field, or a path-length mean over the
wrong episodes, changes a number.  The worker path, the progress bar and the argument checks are
each reached once.
"""
import importlib
import math
import sys

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.errors import InvalidParameterError
from beliefcert.sim import EpisodeMetrics

ev = importlib.import_module("beliefcert.evaluate")   # the module (bc.evaluate is the function)


def _ep(seed, reached, avoided, path, entered=False, n_inf=0, n_rec=0):
    return EpisodeMetrics(seed=seed, reached=reached, avoided=avoided, success=reached and avoided,
                          path_length=path, duration=1.0, terminated="timeout", n_measurements=5,
                          n_recoveries=n_rec, n_infeasible=n_inf, n_filter_modified=0, wall_time=0.1,
                          entered_goal=entered, t_goal=0.5 if entered else None)


def _result(eps):
    return ev.EvaluationResult(env="lightdark", controller="ref", episodes=len(eps), seed=0,
                               options={}, env_overrides={}, per_episode=eps)


EPS = [_ep(1, True, True, 2.0, entered=True, n_inf=1), _ep(2, True, False, 10.0, n_rec=2),
       _ep(3, False, True, 30.0, n_inf=4), _ep(4, True, True, 4.0, entered=True),
       _ep(5, False, False, 50.0, entered=True)]


def test_rates_read_their_own_fields():
    r = _result(EPS)
    assert r.reach == pytest.approx(3 / 5)
    assert r.avoid == pytest.approx(3 / 5)
    assert r.success == pytest.approx(2 / 5)
    assert r.reach_first == pytest.approx(3 / 5)
    r2 = _result(EPS[1:])              # reach 2/4, avoid 2/4, success 1/4, reach-first 2/4
    assert (r2.reach, r2.avoid, r2.success, r2.reach_first) == pytest.approx((0.5, 0.5, 0.25, 0.5))
    r3 = _result(EPS[2:4])             # reach 1/2, avoid 1, success 1/2, reach-first 1/2
    assert (r3.reach, r3.avoid, r3.success) == pytest.approx((0.5, 1.0, 0.5))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")                 # no "mean of empty slice" warning
        assert math.isnan(_result([]).reach) and math.isnan(_result([]).success)


def test_path_lengths_of_successful_or_all_episodes():
    r = _result(EPS)
    assert r.path_lengths().tolist() == [2.0, 4.0]
    assert r.path_lengths(successful_only=False).tolist() == [2.0, 10.0, 30.0, 4.0, 50.0]


def test_json_summary_of_hand_made_episodes():
    js = _result(EPS).to_json()
    assert js["path_length_mean"] == pytest.approx(3.0) and js["path_length_std"] == pytest.approx(1.0)
    assert js["n_infeasible"] == 5 and js["n_recoveries"] == 2
    assert (js["reach"], js["avoid"], js["success"], js["reach_first"]) == pytest.approx((0.6, 0.6, 0.4, 0.6))
    assert [e["seed"] for e in js["per_episode"]] == [1, 2, 3, 4, 5]
    assert all("wall_time" not in e and "path_length" in e for e in js["per_episode"])
    assert js["env"] == "lightdark" and js["controller"] == "ref" and js["episodes"] == 5
    assert js["env_overrides"] == {} and js["options"] == {} and js["seed"] == 0
    none = _result([EPS[1], EPS[2]]).to_json()     # no successful episode
    assert none["path_length_mean"] is None and none["path_length_std"] is None


def test_episode_seeds_are_the_published_ones():
    # the per-episode seeds printed in every results table; a change would silently re-seed them
    assert ev.episode_seeds(0, 3) == [3757552657, 673228719, 3241444873]
    assert ev.episode_seeds(11, 2) == [213907198, 1982228470]
    assert ev.episode_seeds(0, 5)[:3] == ev.episode_seeds(0, 3)


def test_argument_checks_at_their_boundaries():
    with pytest.raises(InvalidParameterError, match=r"^episodes must be an integer >= 1, got 0$"):
        bc.evaluate("lightdark", "ref", episodes=0)
    with pytest.raises(InvalidParameterError, match=r"^workers must be an integer >= 1, got 0$"):
        bc.evaluate("lightdark", "ref", episodes=1, workers=0)
    with pytest.raises(InvalidParameterError, match="unknown parameter 'nope'"):
        bc.evaluate("lightdark", "ref", episodes=1, env_overrides={"nope": 1.0})
    with pytest.raises(InvalidParameterError, match="too few"):     # n_particles reaches simulate
        bc.evaluate("lightdark", "ref", episodes=1, n_particles=20, env_overrides={"horizon": 0.2})
    r = bc.evaluate("toy1d", "ref", episodes=1, seed=3, env_overrides={"horizon": 0.2})
    assert r.episodes == 1 and r.seed == 3 and r.per_episode[0].seed == ev.episode_seeds(3, 1)[0]


def test_overrides_options_and_progress_bar(capsys):
    r = bc.evaluate("lightdark", "ref+bcbf", episodes=2, seed=1, options={"gamma": 0.5},
                    env_overrides={"horizon": 0.4}, progress=True)
    assert r.options["gamma"] == 0.5 and r.env_overrides == {"horizon": 0.4}
    assert ev._WORKER["stack"].options["gamma"] == 0.5          # the episodes' controller has it
    assert ev._WORKER["problem"].horizon == 0.4
    assert all(e.duration <= 0.4 + 1e-9 for e in r.per_episode)
    err = capsys.readouterr().err
    assert "lightdark/ref+bcbf" in err and "2/2" in err
    assert r.to_json()["options"]["gamma"] == 0.5


def test_start_method_avoids_fork_once_torch_is_loaded(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", sys.modules.get("torch", object()))
    assert ev._start_method() == "spawn"
    monkeypatch.delitem(sys.modules, "torch")
    assert ev._start_method() == "fork"


def test_two_workers_give_the_one_worker_episodes(monkeypatch):
    monkeypatch.setattr(ev, "_start_method", lambda: "fork")
    kw = dict(episodes=3, seed=2, env_overrides={"horizon": 0.3})
    ev._WORKER.clear()                  # forked workers must build their own (initializer)
    two = bc.evaluate("toy1d", "ref", workers=2, **kw).to_json()["per_episode"]
    one = bc.evaluate("toy1d", "ref", **kw).to_json()["per_episode"]
    assert two == one and len(two) == 3


class _SerialPool:
    """Stands in for ProcessPoolExecutor: records how the pool is built and what each
    submitted chunk holds, and runs the chunks serially in this process."""

    made = []

    def __init__(self, **kw):
        self.kw, self.chunks = kw, []
        _SerialPool.made.append(self)
        ev._WORKER.clear()
        *args, in_worker = kw["initargs"]
        assert in_worker is True                     # real workers ignore SIGINT ...
        kw["initializer"](*args)                     # ... this process must not

    def submit(self, fn, indices):
        from concurrent.futures import Future

        self.chunks.append(list(indices))
        fut = Future()
        fut.set_result(fn(indices))
        return fut

    def shutdown(self, wait=True, cancel_futures=False):
        self.closed = True


def test_pool_wiring_start_method_and_chunks(monkeypatch, capsys):
    methods = []
    real = ev.mp.get_context
    monkeypatch.setattr(ev.mp, "get_context", lambda m=None: methods.append(m) or real(m))
    monkeypatch.setattr(ev, "ProcessPoolExecutor", lambda **kw: _SerialPool(**kw))
    monkeypatch.setattr(ev, "_start_method", lambda: "spawn")
    _SerialPool.made.clear()
    for episodes, workers, chunk in ((3, 2, 1), (48, 2, 3), (48, 3, 2)):
        r = bc.evaluate("toy1d", "ref", episodes=episodes, workers=workers, progress=True,
                        env_overrides={"horizon": 0.02})
        pool = _SerialPool.made[-1]
        assert pool.kw["max_workers"] == workers and pool.kw["initializer"] is ev._init_worker
        assert pool.kw["mp_context"].get_start_method() == "spawn" and pool.closed
        assert {len(c) for c in pool.chunks} == {chunk}                 # even chunks ...
        assert [i for c in pool.chunks for i in c] == list(range(episodes))   # ... in order, once
        assert pool.kw["initargs"][:5] == ("toy1d", {"horizon": 0.02}, "ref", {}, None)
        assert r.episodes == episodes == len(r.per_episode) and r.env == "toy1d"
    assert methods == ["spawn"] * 3
    import re
    err = capsys.readouterr().err
    assert [c for c in re.findall(r"(\d+)/48", err)][-1] == "48" and "49/48" not in err
    assert re.search(r"ep/s|s/ep", err)


def test_progress_counts_each_episode_once(capsys):
    import re
    bc.evaluate("toy1d", "ref", episodes=3, progress=True, env_overrides={"horizon": 0.02})
    err = capsys.readouterr().err
    assert re.findall(r"(\d+)/3", err)[-1] == "3" and "4/3" not in err and "6/3" not in err
    assert re.search(r"ep/s|s/ep", err)


def test_defaults():
    r = bc.evaluate("toy1d", env_overrides={"horizon": 0.02})
    assert r.controller == "ref" and r.episodes == 100 and r.seed == 0
    assert [e.seed for e in r.per_episode[:3]] == [3757552657, 673228719, 3241444873]


def test_defaults_print_no_progress(capsys):
    bc.evaluate("toy1d", episodes=2, env_overrides={"horizon": 0.02})
    assert capsys.readouterr().err == ""


def test_problem_overrides_are_checked_before_the_options():
    with pytest.raises(InvalidParameterError, match="unknown parameter 'nope'"):
        bc.evaluate("lightdark", "ref", episodes=1, options={"zz": 1}, env_overrides={"nope": 1.0})


def test_worker_initialiser_limits_openmp_threads(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    ev._init_worker("toy1d", {"horizon": 0.1}, "ref", {}, 321)
    assert ev.os.environ["OMP_NUM_THREADS"] == "1"
    assert ev._WORKER["n_particles"] == 321 and ev._WORKER["problem"].horizon == 0.1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")           # a user's setting is kept
    ev._init_worker("toy1d", {}, "ref", {}, None)
    assert ev.os.environ["OMP_NUM_THREADS"] == "3"
