"""The BCLF decrease test against Monte Carlo (beliefcert.learning.decrease_test) and the
particle-subset view of the learned BCLF (LearnedBCLF ``subsets``)."""
import json
import math

import numpy as np
import pytest

pytest.importorskip("torch")

import beliefcert as bc
from beliefcert.cli import main
from beliefcert.control import lyapunov as ly
from beliefcert.control import registry
from beliefcert.errors import InvalidParameterError
from beliefcert.learning import decrease_test as dt


# ------------------------------------------------------------------ the subset view
def _belief(env="lightdark", seed=0, N=1000):
    p = bc.make(env)
    return p, bc.ParticleBelief.initial(p, np.random.default_rng(seed), N, track_history=False)


def test_default_view_is_one_pass_on_all_particles():
    p, b = _belief()
    f = ly.LearnedBCLF.for_problem(p)
    import torch
    with torch.inference_mode():
        q = f.net(torch.from_numpy(f.normalise(b.X))).numpy().astype(float)
    assert f.view == "all"
    assert np.array_equal(f.q_values(b.X), q)
    assert f.value(b.X) == -q.max()


def test_subset_view_averages_the_network_over_disjoint_training_size_subsets():
    import torch

    p, b = _belief()
    f = ly.LearnedBCLF.for_problem(p, subsets=16)
    assert f.subset_size == f.checkpoint.obs_particles == 128 and f.view == "16 subsets of 128"
    f.rng = np.random.default_rng(5)
    idx = f._index(b.N)
    assert idx.shape == (16, 128)
    assert all(len(set(row)) == 128 for row in idx)            # no particle twice in a subset
    assert len(set(idx[:7].ravel())) == 7 * 128                 # one permutation: disjoint
    f.rng = np.random.default_rng(5)
    ev = f.evaluate(b)
    with torch.inference_mode():
        qs = np.stack([f.net(torch.from_numpy(f.normalise(b.X[row]))).numpy() for row in idx]).astype(float)
    assert np.allclose(ev.Q, qs.mean(axis=0), atol=1e-6)
    # W_b is the mean over the views of -max_u Q (the value the DQN target bootstraps from)
    # (float32 network: sums of 128 x 16 terms differ by a few ulp between code paths)
    assert ev.W == pytest.approx(float((-qs.max(axis=1)).mean()), rel=1e-6, abs=1e-6)
    assert ev.W <= -ev.Q.max() + 1e-9                           # Jensen: mean of max >= max of mean
    assert np.allclose(ev.expected_next, (ev.r - ev.Q) / f.gamma)


def test_batched_views_equal_one_belief_at_a_time():
    p, b = _belief()
    Xs = np.stack([b.X, b.X[::-1] + 0.3, b.X * 0.5])
    for k in (0, 4):
        f = ly.LearnedBCLF.for_problem(p, subsets=k)
        f.rng = np.random.default_rng(9)
        many = f.view_q_many(Xs)
        f.rng = np.random.default_rng(9)
        one = np.stack([f.view_q(X) for X in Xs])
        assert many.shape == one.shape == (3, max(k, 1), 7)
        assert np.allclose(many, one, atol=1e-5)


def test_subset_view_of_a_small_belief_is_one_pass():
    p, b = _belief(N=100)
    f = ly.LearnedBCLF.for_problem(p, subsets=8)
    assert f._index(100) is None
    assert np.allclose(f.q_values(b.X), ly.LearnedBCLF.for_problem(p).q_values(b.X))


def test_subsets_option_is_documented_checked_and_wired():
    for name in ("ours", "ref+bclf", "sc"):
        opt = registry.spec(name).options["subsets"]
        assert opt.default == ly.SUBSETS and "integer >= 0" in opt.describe()
    with pytest.raises(InvalidParameterError, match="subsets"):
        registry.resolve_options("ours", subsets=-1)
    with pytest.raises(InvalidParameterError, match="subsets"):
        ly.LearnedBCLF.for_problem(bc.make("lightdark"), subsets=1.5)
    p = bc.make("lightdark")
    assert registry.make("ours", p, subsets=4).ig.bclf.subsets == 4
    assert registry.make("sc", p, subsets=4).ig.bclf.subsets == 4


def test_list_ours_shows_the_subsets_option(capsys):
    assert main(["list", "ours"]) == 0
    assert "subsets" in capsys.readouterr().out


# ------------------------------------------------------------------ the classification
def test_classify_counts_false_admissions_and_rejections_on_clear_cut_pairs_only():
    thr = np.array([10.0, 10.0])
    mc = np.array([[9.0, 11.0, 10.01], [12.0, 8.0, 9.0]])
    se = np.full_like(mc, 0.1)
    pred = np.array([[11.0, 9.0, 9.0], [9.0, 8.5, 9.5]])
    s = dt.classify(pred, mc, se, thr, z=3.0)
    # (0,2) is not clear-cut (|10.01 - 10| < 0.3); of the 5 clear pairs:
    # (0,0) true ok, predicted not -> false reject; (0,1) true not, predicted ok -> false admit
    # (1,0) true not, predicted ok -> false admit; (1,1), (1,2) both ok
    assert s["clear_pairs"] == 5 and s["false_admits"] == 2 and s["false_rejects"] == 1
    assert s["false_admit_rate"] == pytest.approx(2 / 5) and s["false_reject_rate"] == pytest.approx(1 / 5)
    assert s["false_admit_given_inadmissible"] == pytest.approx(1.0)
    assert s["false_reject_given_admissible"] == pytest.approx(1 / 3)
    assert s["admitted_true"] == 3 and s["admitted_predicted"] == 4


def test_decision_clear_cut_looks_at_the_inputs_the_law_consults():
    A = np.array([[0.0], [1.0], [2.0]])
    se = np.full(3, 0.1)
    # u_ref = 0: input 0 is consulted first; it is clearly admissible -> clear
    assert dt.decision_clear_cut(A, np.array([0.0]), np.array([5.0, 10.0, 10.001]), se, 8.0)
    # input 0 on the threshold -> not clear
    assert not dt.decision_clear_cut(A, np.array([0.0]), np.array([8.01, 5.0, 5.0]), se, 8.0)
    # none admissible: steepest descent needs a clear minimum
    assert dt.decision_clear_cut(A, np.array([0.0]), np.array([9.0, 12.0, 13.0]), se, 8.0)
    assert not dt.decision_clear_cut(A, np.array([0.0]), np.array([9.0, 9.05, 13.0]), se, 8.0)


def test_next_beliefs_step_as_the_belief_env_does():
    from beliefcert.learning.belief_env import BeliefEnv

    p = bc.make("lightdark")
    X = 2.0 + 0.05 * np.random.default_rng(1).standard_normal((1000, 1))   # concentrated at 2
    env = BeliefEnv(p, n_particles=1000, obs_particles=1000)
    moves = {}
    for a in (0, 3, 6):                                           # u = -10, 0, +10 for 0.2 s
        Xn, R = dt.next_beliefs(env, X, a, 4, np.random.default_rng(0))
        assert Xn.shape == (4, 1000, 1) and R.shape == (4,)
        moves[a] = Xn.mean(axis=(1, 2)) - X.mean()
        assert np.allclose(R, [bc.ParticleBelief(p, x, np.random.default_rng(0),
                                                 track_history=False).uncertainty() for x in Xn])
    # the input is held for one IG period (0.2 s) from the belief itself, every sample
    assert np.allclose(moves[6], 2.0, atol=0.2) and np.allclose(moves[0], -2.0, atol=0.2)
    assert np.allclose(moves[3], 0.0, atol=0.2)
    assert not np.allclose(Xn[0], Xn[1])                         # independent samples


def test_next_beliefs_draw_the_true_state_from_the_belief(monkeypatch):
    from beliefcert.learning.belief_env import BeliefEnv

    p = bc.make("lightdark")
    X = np.r_[np.full((500, 1), -5.0), np.full((500, 1), 5.0)] + \
        0.01 * np.random.default_rng(2).standard_normal((1000, 1))
    env = BeliefEnv(p, n_particles=1000, obs_particles=1000)
    drawn, step = [], env.step

    def spy(action):
        drawn.append(env.x.copy())
        assert env.k == 0 and env.fine == 0 and np.array_equal(env.belief.X, X)
        return step(action)

    monkeypatch.setattr(env, "step", spy)
    dt.next_beliefs(env, X, 3, 200, np.random.default_rng(0))
    drawn = np.array(drawn)
    assert all((np.abs(X - x).sum(axis=1) == 0).any() for x in drawn)   # particles of b
    assert 0.38 < (drawn[:, 0] > 0).mean() < 0.62                      # equally weighted


# ------------------------------------------------------------------ against Monte Carlo
def test_decrease_test_agrees_with_monte_carlo_on_clear_cut_pairs():
    """A fixed set of closed-loop Lightdark beliefs (one `ours` episode, seed 7): over the
    clear-cut pairs (|MC - threshold| > 3 SE) the subset view's verdict is wrong on at most
    10 % as false admissions and at most 10 % as false rejections (measured at 40 beliefs x
    32 samples on tuning seed 1000: 1.7 % / 0.8 %, docs/bclf.md).  Catches a wrong sign in
    the Bellman shortcut and a next-belief sampler that does not apply the input (measured:
    23 % false admissions)."""
    res = dt.decrease_test("lightdark", beliefs=8, mc=12, seed=7, episodes=1, subsets=(16,))
    s = res.views[0].summary
    assert s["clear_pairs"] >= 25
    assert s["false_admit_rate"] <= 0.10
    assert s["false_reject_rate"] <= 0.10
    assert s["mean_abs_error"] < 0.25 * s["W_mean"]


@pytest.mark.slow
@pytest.mark.parametrize("env", ["lightdark", "bumper"])
def test_decrease_test_agrees_with_monte_carlo_slow(env):
    res = dt.decrease_test(env, beliefs=30, mc=24, seed=11, subsets=(16, 0))
    sub, full = (v.summary for v in res.views)
    assert sub["false_admit_rate"] <= 0.05 and sub["false_reject_rate"] <= 0.08
    assert sub["false_admit_rate"] <= full["false_admit_rate"] + 0.02


# ------------------------------------------------------------------ the command
def test_cli_decrease_test_smoke(tmp_path, capsys):
    out = tmp_path / "dec.json"
    assert main(["analyze", "decrease-test", "--env", "lightdark", "--beliefs", "2", "--mc", "3",
                 "--subsets", "4,0", "--seed", "3", "--json", str(out), "--quiet",
                 "--terminal", "network"]) == 0
    text = capsys.readouterr().out
    assert "false admit" in text and f"wrote {out}" in text
    js = json.loads(out.read_text())
    assert js["env"] == "lightdark" and js["view"] == "4 subsets of 128"
    assert js["terminal_zero"] is False
    assert [v["name"] for v in js["views"]] == ["4 subsets of 128", "all"]
    for key in ("false_admit_rate", "false_reject_rate", "input_change_rate"):
        assert key in js and (js[key] is None or 0.0 <= js[key] <= 1.0)
    assert len(js["views"][0]["per_pair"]["pred"]) == js["n_beliefs"] <= 2


@pytest.mark.parametrize("argv, msg", [
    (["analyze", "decrease-test"], "needs --env"),
    (["analyze", "decrease-test", "--env", "lightdark", "--subsets", "a,1"], "--subsets"),
    (["analyze", "decrease-test", "--env", "lightdark", "--mc", "1"], "--mc"),
    (["analyze", "decrease-test", "--env", "nowhere"], "nowhere"),
    (["analyze", "two-particle", "--env", "lightdark"], "--env"),
    (["analyze", "two-particle", "--mc", "4"], "--mc is for 'analyze decrease-test'"),
    (["analyze", "decrease-test", "--env", "lightdark", "--samples", "5"], "--samples is for"),
])
def test_cli_decrease_test_bad_input_exits_2(argv, msg, capsys):
    assert main(argv) == 2
    assert msg in capsys.readouterr().err
