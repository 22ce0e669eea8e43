"""Simulator and evaluation: metrics, multi-rate loop, reproducibility for any worker count."""
import json

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.control.types import ControlStack, Decision
from beliefcert.errors import InvalidParameterError
from beliefcert.evaluate import episode_seeds


def test_simulate_is_reproducible_and_seed_sensitive():
    p = bc.make("antenna", horizon=2.0)
    a = bc.simulate(p, "ref", seed=3)
    b = bc.simulate(p, "ref", seed=3)
    c = bc.simulate(p, "ref", seed=4)
    assert np.array_equal(a.x_fine, b.x_fine) and np.array_equal(a.mean, b.mean)
    assert not np.array_equal(a.x_fine, c.x_fine)


def test_records_at_measurement_rate_and_metrics_consistent():
    p = bc.make("lightdark", horizon=2.0)
    tr = bc.simulate(p, "ref", seed=0)
    assert np.allclose(np.diff(tr.t), p.meas_period)
    assert len(tr.t_fine) == len(tr.x_fine) == int(round(tr.metrics.duration / p.dt)) + 1
    m = tr.metrics
    assert m.success == (m.reached and m.avoided)
    assert m.reached == bool(p.in_goal(tr.x_fine[-1:])[0])
    assert m.avoided == (not p.in_unsafe(tr.x_fine).any())
    expected_pl = np.abs(np.diff(tr.true_state[:, 0])).sum()
    assert m.path_length == pytest.approx(expected_pl)


class _Spy:
    """An information layer that records when it is called."""

    def __init__(self):
        self.calls = []

    def reset(self, problem, rng):
        self.calls.clear()

    def act(self, belief, u_ref, t):
        self.calls.append(t)
        return Decision(np.array([10.0]), value=1.0, mode="spy")


def test_ig_layer_runs_at_its_own_period_and_input_is_held():
    p = bc.make("lightdark", horizon=1.0)
    spy = _Spy()
    tr = bc.simulate(p, ControlStack("spy", ig=spy, ig_period=0.4), seed=0, initial_state=np.array([-9.0]))
    assert np.allclose(spy.calls, [0.0, 0.4, 0.8])
    # u = +10 held all the time: the true state moves 10 m/s minus noise
    assert tr.x_fine[-1, 0] == pytest.approx(1.0, abs=0.1)
    assert set(tr.mode[1:]) == {"spy"}


def test_episode_ends_when_belief_enters_goal_set():
    p = bc.make("lightdark")
    X0 = np.random.default_rng(0).normal(0.0, 0.01, (500, 1))
    tr = bc.simulate(p, "ref", seed=0, initial_state=np.array([0.0]), initial_particles=X0)
    assert tr.metrics.terminated == "belief-goal" and tr.metrics.duration == 0.0 and tr.metrics.success


def test_a_false_localisation_stops_as_belief_goal_and_is_not_reached():
    """The stop is decided on the belief, the score on the true state: a belief in S_b around
    the goal while the true state is 5 m away ends the episode at once as "belief-goal"
    (not "goal", which read as if the goal were reached) with ``reached`` false."""
    p = bc.make("lightdark")
    X0 = np.random.default_rng(0).normal(0.0, 0.01, (500, 1))
    tr = bc.simulate(p, "ref", seed=0, initial_state=np.array([5.0]), initial_particles=X0)
    m = tr.metrics
    assert m.terminated == "belief-goal" and m.duration == 0.0
    assert not m.reached and not m.success and not bool(p.in_goal(np.array([[5.0]]))[0])


def test_a_stream_line_written_before_the_rename_reads_as_belief_goal():
    from beliefcert.stream import metrics_from, plain_metrics
    m = bc.simulate(bc.make("lightdark"), "ref", seed=0, initial_state=np.array([0.0]),
                    initial_particles=np.random.default_rng(0).normal(0.0, 0.01, (500, 1))).metrics
    d = plain_metrics(m)
    old = metrics_from({**d, "terminated": "goal"}, "line 2")
    assert old.terminated == "belief-goal" and old == m         # one label in a resumed cell
    assert metrics_from({**d, "terminated": "timeout"}, "line 2").terminated == "timeout"


def test_evaluate_same_seed_same_json_and_workers_do_not_matter():
    a = bc.evaluate("lightdark", "ref", episodes=6, seed=11, env_overrides={"horizon": 2.0})
    b = bc.evaluate("lightdark", "ref", episodes=6, seed=11, env_overrides={"horizon": 2.0})
    c = bc.evaluate("lightdark", "ref", episodes=6, seed=11, workers=2, env_overrides={"horizon": 2.0})
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())
    assert a.to_json()["per_episode"] == c.to_json()["per_episode"]
    assert [e["seed"] for e in a.to_json()["per_episode"]] == episode_seeds(11, 6)


def test_per_episode_seed_replays_the_episode():
    res = bc.evaluate("antenna", "ref", episodes=3, seed=5, env_overrides={"horizon": 2.0})
    ep = res.per_episode[1]
    tr = bc.simulate(bc.make("antenna", horizon=2.0), "ref", seed=ep.seed)
    assert tr.metrics.path_length == ep.path_length and tr.metrics.reached == ep.reached


def test_bad_arguments():
    with pytest.raises(InvalidParameterError):
        bc.evaluate("lightdark", "ref", episodes=0)
    with pytest.raises(bc.UnknownNameError):
        bc.evaluate("lightdark", "nope", episodes=1)
    with pytest.raises(InvalidParameterError, match="multiple"):
        bc.simulate(bc.make("lightdark", meas_period=0.03), "ref")
    with pytest.raises(InvalidParameterError, match="no option"):
        bc.simulate(bc.make("lightdark"), "ref", controller_options={"eta": 1.0})


def test_evaluate_with_workers_from_a_plain_script(tmp_path):
    """A user script without an `if __name__ == "__main__"` guard can use workers > 1."""
    import subprocess
    import sys

    script = tmp_path / "plain.py"
    script.write_text("import beliefcert as bc\n"
                      "r = bc.evaluate('lightdark', 'ref', episodes=2, workers=2, env_overrides={'horizon': 0.4})\n"
                      "print('episodes', r.episodes)\n")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "episodes 2" in out.stdout


def test_reproduce_caches_cells_and_recomputes_when_the_fingerprint_changes(tmp_path):
    import json
    from beliefcert.experiments import Cell, Table
    from beliefcert.experiments.runner import fingerprint, run_table

    table = Table("t", "tiny", (Cell("toy1d", "ref", "u_ref"), Cell("toy1d", "ref", "fast", env_overrides={"speed": 0.2})),
                  episodes=2)
    lines = []
    first = run_table(table, tmp_path, echo=lines.append)
    assert not any("(cached)" in ln for ln in lines)
    lines.clear()
    again = run_table(table, tmp_path, echo=lines.append)
    assert sum("(cached)" in ln for ln in lines) == 2 and again["rows"] == first["rows"]
    # the problem parameters enter the fingerprint; a stale key is recomputed
    a, b = (fingerprint(c) for c in table.cells)
    assert a["problem"] != b["problem"] and "model" not in a
    path = tmp_path / "t" / "cells" / "toy1d_u_ref__e2_s0.json"   # <slug>__e<episodes>_s<seed>
    data = json.loads(path.read_text())
    data["key"]["fingerprint"]["problem"] = "0" * 16
    path.write_text(json.dumps(data))
    lines.clear()
    run_table(table, tmp_path, echo=lines.append)
    assert [("(cached)" in ln) for ln in lines] == [False, True]
    # BCLF controllers also fingerprint their checkpoint
    assert fingerprint(Cell("lightdark", "ours", "Ours"))["model"]


def test_reach_first_diagnostic_is_consistent_with_the_end_of_episode_scores():
    res = bc.evaluate("lightdark", "ref", episodes=6, seed=3)
    for e in res.per_episode:
        if e.success:                      # inside at the end and never unsafe => entered first
            assert e.entered_goal and 0.0 <= e.t_goal <= e.duration
        if not e.entered_goal:
            assert e.t_goal is None or not e.avoided
    assert res.reach_first >= res.success and "reach_first" in res.to_json()
    p = bc.make("lightdark")
    tr = bc.simulate(p, "ref", seed=0, initial_state=np.array([0.0]))
    assert tr.metrics.entered_goal and tr.metrics.t_goal == 0.0
    tr = bc.simulate(p, "ref", seed=0, initial_state=np.array([10.5]))    # starts unsafe
    assert not tr.metrics.entered_goal
