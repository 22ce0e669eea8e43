"""Every script in examples/ runs at a tiny budget (as a user would run it)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_custom_problem_example_checks_and_evaluates_the_object_itself(tmp_path):
    """The script passes its (unregistered) problem object to `evaluate` with two workers."""
    res = subprocess.run([sys.executable, str(EXAMPLES / "custom_problem.py"), "--episodes", "4",
                          "--train-steps", "300", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    line = next(ln for ln in res.stdout.splitlines()
                if ln.startswith("ref+bcbf over 4 episodes on beacon-world:"))
    avoid = float(line.split("avoid ")[1].split()[0])
    assert avoid == 1.0          # the BCBF keeps every episode out of the disc
    # the short BCLF training wrote a checkpoint for the object, and `ours` ran with it
    assert (tmp_path / "beacon-world.pt").stat().st_size > 10_000
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("ours (300-step BCLF"))
    assert float(line.split("avoid ")[1].split()[0]) == 1.0
    assert any(ln.startswith("cpomcpow (50 queries every 0.5 s) over 2 episodes: reach")
               for ln in res.stdout.splitlines())


def test_custom_problem_with_a_too_small_barrier_is_refused():
    sys.path.insert(0, str(EXAMPLES))
    try:
        import custom_problem
    finally:
        sys.path.remove(str(EXAMPLES))
    import pytest

    from beliefcert.errors import ProblemDefinitionError
    from beliefcert.problem import check_problem

    class Shrunk(custom_problem.BeaconWorld):
        def barrier(self, X):                     # 10 % too small: misses the disc's rim
            d = X - self.obstacle
            return (d * d).sum(axis=1) - (0.9 * self.obstacle_r) ** 2

        def barrier_grad(self, X):
            return 2.0 * (X - self.obstacle)

    with pytest.raises(ProblemDefinitionError, match="under-approximates"):
        check_problem(Shrunk())


def test_custom_problem_example_runs_from_the_cli_as_module_factory():
    """The docstring's claim: ``beliefcert simulate --env custom_problem:BeaconWorld`` from
    the examples folder (the class is the factory; its module is found from the cwd)."""
    import os

    src = str(EXAMPLES.parent / "src")
    env = dict(os.environ, PYTHONPATH=src, MPLBACKEND="Agg")
    res = subprocess.run([sys.executable, "-m", "beliefcert", "simulate", "--env",
                          "custom_problem:BeaconWorld", "--controller", "ref+bcbf",
                          "--set", "horizon=2"],
                         capture_output=True, text=True, timeout=300, cwd=EXAMPLES, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.startswith("beacon-world / ref+bcbf seed=0:")
    assert "duration=2.00s (timeout)" in res.stdout      # --set horizon=2 applied to the object


def _import_example(name):
    sys.path.insert(0, str(EXAMPLES))
    try:
        return __import__(name)
    finally:
        sys.path.remove(str(EXAMPLES))


def test_reuse_circle_example_runs_at_a_tiny_budget(tmp_path):
    """The script as a user runs it: figure, JSON and table for both initial beliefs."""
    res = subprocess.run([sys.executable, str(EXAMPLES / "reuse_circle.py"), "--episodes", "1",
                          "--horizon", "2", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "MPLBACKEND": "Agg"})
    assert res.returncode == 0, res.stderr[-2000:]
    assert [ln.split(":")[0] for ln in res.stdout.splitlines()] == ["IC1", "IC2"]
    import json

    data = json.loads((tmp_path / "fig-reuse.json").read_text())
    assert set(data["table"]) == {"IC1", "IC2"} and data["horizon"] == 2.0
    assert (tmp_path / "fig-reuse.png").stat().st_size > 10_000
    assert (tmp_path / "fig-reuse.md").read_text().count("| IC") == 2


def test_reuse_circle_problem_is_checked_and_reuses_the_bumper_bclf_unchanged():
    import numpy as np

    from beliefcert.problem import check_problem

    rc = _import_example("reuse_circle")
    p = rc.CircleBumper()
    check_problem(p)                                  # incl. the dense avoid-boundary probe
    stack = rc.controller(p)
    bumper = __import__("beliefcert").make("bumper")
    from beliefcert.control.lyapunov import LearnedBCLF

    X = bumper.sample_initial(200, np.random.default_rng(0))
    np.testing.assert_array_equal(stack.ig.bclf.q_values(X), LearnedBCLF.for_problem(bumper).q_values(X))
    # the new avoid set: both discs, and nothing of the Bumper's own obstacle
    assert p.in_unsafe(np.array([[1.5, 1.5], [3.2, 1.5], [2.9, 1.8]])).tolist() == [True, True, False]
    # the tracking law: on the target it is the feed-forward velocity (speed, tangent)
    pt, v = p.target(3.0)
    u = rc.track_circle(p, pt, 3.0)
    np.testing.assert_allclose(u, v)
    assert abs(np.linalg.norm(v) - p.circle_speed) < 1e-12 and abs(np.dot(v, pt - [1.5, 1.5])) < 1e-12


def test_reuse_circle_tracking_beats_the_goal_seeking_reference():
    """Swapping the reference is what makes the robot track: the same stack with the default
    (goal-seeking) law stays far from the circle."""
    rc = _import_example("reuse_circle")
    p = rc.CircleBumper(horizon=10.0)
    mean, std = rc.INITIAL_CONDITIONS["IC1"]
    x0, parts = rc.gaussian_start(p, mean, std, p.n_particles, 7)
    import beliefcert as bc

    own = bc.simulate(p, rc.controller(p), seed=7, initial_state=x0, initial_particles=parts)
    default = bc.simulate(p, "ours", seed=7, initial_state=x0, initial_particles=parts)
    e_own, e_def = rc.score(p, own)["track_error"], rc.score(p, default)["track_error"]
    assert e_own < 0.5 * e_def, (e_own, e_def)


def test_geometry_problem_example_checks_times_and_runs():
    """The geometry example: check_problem (compiled tree vs numpy tree), the same filtered
    input from the compiled and the numpy barrier (asserted in the script), one episode."""
    import os

    env = dict(os.environ, PYTHONPATH=str(EXAMPLES.parent / "src"), MPLBACKEND="Agg")
    res = subprocess.run([sys.executable, str(EXAMPLES / "geometry_problem.py"), "--particles", "1000"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "certify at N = 1000: compiled tree" in res.stdout
    assert "one episode: EpisodeMetrics(" in res.stdout


def test_departure_slack_example_sweeps_tuning_seeds_and_reports_on_another():
    res = subprocess.run([sys.executable, str(EXAMPLES / "departure_slack.py"), "--episodes", "2",
                          "--slacks", "inf,0.5", "--tuning-seeds", "6100", "--report-seed", "9600",
                          "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    assert [ln.split(":")[0] for ln in lines[:2]] == ["slack inf s", "slack 0.5 s"]
    assert lines[-1].startswith("chosen slack ") and "report seed 9600" in lines[-1]
    # a report seed among the tuning seeds is refused before any work
    bad = subprocess.run([sys.executable, str(EXAMPLES / "departure_slack.py"), "--tuning-seeds",
                          "6100", "--report-seed", "6100"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "report seed" in bad.stderr


def test_departure_slack_choice_prefers_the_best_then_the_largest_finite_tie():
    sys.path.insert(0, str(EXAMPLES))
    try:
        import departure_slack
    finally:
        sys.path.remove(str(EXAMPLES))
    inf = float("inf")
    assert departure_slack.choose({inf: 0.85, 0.25: 0.98, 0.5: 0.98, 1.0: 0.97}) == 0.5
    assert departure_slack.choose({inf: 0.90, 0.5: 0.80}) == inf
    assert departure_slack.choose({inf: 0.90, 0.5: 0.90}) == 0.5
