"""Every script in examples/ runs at a tiny budget (as a user would run it)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_custom_problem_example_checks_and_evaluates_the_object_itself():
    """The script passes its (unregistered) problem object to `evaluate` with two workers."""
    res = subprocess.run([sys.executable, str(EXAMPLES / "custom_problem.py"), "--episodes", "4"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    line = next(ln for ln in res.stdout.splitlines()
                if ln.startswith("ref+bcbf over 4 episodes on beacon-world:"))
    avoid = float(line.split("avoid ")[1].split()[0])
    assert avoid == 1.0          # the BCBF keeps every episode out of the disc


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
