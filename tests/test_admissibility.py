"""`beliefcert analyze admissibility` (issue 10 item 6): the Q-gap bound of the decrease test.

What each test catches: a sign or factor error in the slack formula (it must reproduce the
controller's own verdict on random Q values, both conditions); a slack that could exceed the
one-period cap 1 + R_eps (the structural claim of docs/bclf.md); a tap that perturbs the
episode (the traced episode must equal a plain `simulate`); a CLI that accepts options of the
other analyses.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.control.lyapunov import decrease_satisfied, expected_next_value
from beliefcert.errors import InvalidParameterError
from beliefcert.learning.admissibility import admissibility_trace, slack


@pytest.mark.parametrize("condition", ["asymptotic", "finite"])
def test_slack_reproduces_the_decrease_verdict_on_random_q(condition):
    rng = np.random.default_rng(1)
    gamma = 0.99
    agree = flips = 0
    for _ in range(2000):
        Q = -rng.uniform(0.5, 40.0) + rng.uniform(-6.0, 0.0, 9)
        W = -Q.max()
        R = rng.uniform(0.0, 2.0)
        c, eta = rng.uniform(0.5, 0.99999), rng.uniform(0.01, 3.0)
        E = expected_next_value(Q, -1.0 - R, gamma)
        verdict = decrease_satisfied(E, W, condition=condition, c=c, eta=eta)
        s = slack(R, W, condition=condition, gamma=gamma, c=c, eta=eta)
        by_gap = (Q.max() - Q) <= s + 1e-9
        agree += int(np.array_equal(verdict, by_gap))
        flips += int(verdict.any() != verdict.all())
    assert agree == 2000
    assert flips > 200          # the random cases do split admissible / inadmissible inputs


@pytest.mark.parametrize("condition", ["asymptotic", "finite"])
def test_no_coefficient_admits_more_than_one_period_behind_greedy(condition):
    """slack < 1 + R_eps for every c < 1 and eta > 0 (W > 0): the cap of docs/bclf.md."""
    rng = np.random.default_rng(2)
    for _ in range(2000):
        R, W = rng.uniform(-0.5, 3.0), rng.uniform(1e-3, 100.0)
        c, eta = 1.0 - 10.0 ** rng.uniform(-8, -0.1), 10.0 ** rng.uniform(-8, 1)
        assert slack(R, W, condition=condition, gamma=0.99, c=c, eta=eta) < 1.0 + R
    with pytest.raises(InvalidParameterError, match="condition"):
        slack(0.5, 3.0, condition="fast", gamma=0.99)


def test_a_traced_episode_is_the_plain_episode(tmp_path):
    opts = {"bclf": "asymptotic", "c": 0.9999}
    out = tmp_path / "a.json"
    res = admissibility_trace("bumper", "ours", episodes=1, seed=3000, options=dict(opts),
                              progress=False, json_path=out)
    ep = res.per_episode[0]
    plain = bc.simulate(bc.make("bumper"), "ours", seed=ep["seed"], controller_options=opts)
    assert ep["path_length"] == plain.metrics.path_length
    assert [d["mode"] for d in ep["decisions"]] == plain.mode[1:len(ep["decisions"]) + 1]
    data = json.loads(out.read_text())
    s = data["summary"]
    assert s["constrained_decisions"] > 0 and 0.0 <= s["ref_admissible_rate"] <= 1.0
    assert s["slack_max"] < s["one_period_cap_max"]
    con = [d for d in ep["decisions"] if d["mode"] != "ref"]
    assert all(d["ref_admissible"] == (d["gap"] <= d["slack"] + 1e-6) for d in con)


def test_cli_admissibility_smoke_and_refusals(tmp_path, capsys):
    from beliefcert.cli import main

    out = tmp_path / "sc.json"
    assert main(["analyze", "admissibility", "--env", "bumper", "--controller", "sc",
                 "--episodes", "1", "--seed", "3001", "--quiet", "--json", str(out)]) == 0
    assert "Admissibility of u_ref" in capsys.readouterr().out
    assert "slack_median" not in json.loads(out.read_text())["summary"]      # SC: no condition
    assert main(["analyze", "admissibility", "--env", "bumper", "--mc", "4"]) == 2
    assert main(["analyze", "admissibility", "--env", "bumper", "--controller", "sc",
                 "--c", "0.9"]) == 2
    assert main(["analyze", "admissibility"]) == 2
    assert main(["analyze", "decrease-test", "--env", "bumper", "--episodes", "3"]) == 2
