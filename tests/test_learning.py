"""Learning the BCLF: the belief MDP, the set network, DQN training, checkpoints, two particles."""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import beliefcert as bc
from beliefcert.errors import CheckpointError
from beliefcert.learning import two_particle as tp
from beliefcert.learning.belief_env import BeliefEnv
from beliefcert.learning.checkpoint import (default_model_path, load_checkpoint,
                                            save_checkpoint)
from beliefcert.learning.network import SetQNet, build_qnet, set_arch

SHIPPED = ("lightdark", "antenna", "bumper", "space")


# ------------------------------------------------------------------ network
def test_set_network_is_invariant_to_particle_order_and_copies():
    torch.manual_seed(0)
    net = SetQNet(2, 9).eval()
    X = torch.randn(300, 2)
    perm = torch.randperm(300)
    q = net(X)
    assert q.shape == (9,)
    assert torch.allclose(q, net(X[perm]), atol=1e-6)
    assert torch.allclose(q, net(torch.cat([X, X[:50]])), atol=1e-6)   # max-pool ignores copies
    # batched input gives the same answer per belief
    qb = net(torch.stack([X, X[perm]]))
    assert torch.allclose(qb[0], qb[1], atol=1e-6)
    # and it is not a constant function: a different belief gives a different Q
    assert not torch.allclose(q, net(X * 3.0))


def test_sb3_weights_map_exactly_onto_our_module():
    from stable_baselines3 import DQN

    from beliefcert.learning.train import belief_task, extract_qnet, TrainConfig

    cfg = TrainConfig(obs_particles=16, train_particles=100, head_hidden=(32, 32, 32))
    task = belief_task("antenna", cfg)
    model = DQN("MlpPolicy", task.make_env(), policy_kwargs=task.policy_kwargs, buffer_size=100,
                learning_starts=10, device="cpu", seed=0)
    net = extract_qnet(model, task.arch)
    obs = torch.randn(5, 16, 2)
    with torch.no_grad():
        assert torch.allclose(net(obs), model.policy.q_net(obs), atol=1e-6)


# ------------------------------------------------------------------ belief MDP
@pytest.mark.filterwarnings("ignore:.*Box observation space")
def test_belief_env_reward_termination_and_observation():
    from gymnasium.utils.env_checker import check_env

    p = bc.make("antenna")
    env = BeliefEnv(p, n_particles=300, obs_particles=64)
    check_env(BeliefEnv(p, n_particles=300, obs_particles=64), skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (64, 2) and obs.dtype == np.float32
    lo, hi = p.bounds[:, 0], p.bounds[:, 1]
    X = env.belief.X
    assert np.all(np.abs(obs) <= 1.0 + 1e-6)                 # initial belief inside the box
    assert np.allclose(env.normalise(X), 2 * (X - lo) / (hi - lo) - 1, atol=1e-5)
    for _ in range(env.max_steps):
        R_before = env.belief.uncertainty()
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert r == pytest.approx(-1.0 - R_before)          # Eq. reward, on b_k
        assert r <= -1.0                                    # R_max = -1 outside the goal set
        assert term == (env.belief.uncertainty() <= 0) == info["localized"]
        if term or trunc:
            break
    assert env.k <= env.max_steps == math.ceil(p.horizon / p.ig_period)


def test_belief_env_rejects_too_few_particles():
    with pytest.raises(bc.InvalidParameterError):
        BeliefEnv(bc.make("lightdark"), n_particles=50)      # delta_l = 0.01 needs 99


# ------------------------------------------------------------------ training + checkpoints
def test_tiny_training_run_saves_a_loadable_resumable_checkpoint(tmp_path):
    from beliefcert.learning.train import train

    common = dict(seed=1, out=tmp_path / "ld.pt", work_dir=tmp_path / "work", progress=False,
                  learning_starts=100, train_particles=150, obs_particles=32, eval_every=200,
                  eval_episodes=1, checkpoint_every=0, log_every=0, buffer_size=2000)
    res = train("lightdark", steps=200, **common)
    p = bc.make("lightdark")
    ck = load_checkpoint(res.path, p)
    assert ck.env == "lightdark" and ck.training["steps"] == 200 and ck.training["seed"] == 1
    assert ck.arch["head_hidden"] == [128, 128, 128]          # the Lightdark head of the paper
    assert ck.obs_particles == 32 and ck.training["wall_time_s"] > 0
    assert len(ck.training["evaluations"]) == 1
    res2 = train("lightdark", steps=300, resume=True, **common)
    ck2 = load_checkpoint(res2.path, p)
    assert ck2.training["steps"] == 300 and res2.wall_time_s >= res.wall_time_s
    Q = ck2.net(torch.from_numpy(np.zeros((10, 1), np.float32)))
    assert Q.shape == (7,) and torch.isfinite(Q).all()


@pytest.fixture
def small_checkpoint(tmp_path):
    p = bc.make("lightdark")
    arch = set_arch(1, 7, (16, 16, 16))
    path = save_checkpoint(tmp_path / "small.pt", build_qnet(arch), env="lightdark", arch=arch,
                           actions=p.ig_actions, bounds=p.bounds, gamma=0.99, obs_particles=32,
                           training={"steps": 0, "seed": 0, "wall_time_s": 0.0},
                           extra={"eps": p.eps, "delta_l": p.delta_l,
                                  "meas_period": p.meas_period, "ig_period": p.ig_period})
    return path


def test_corrupt_or_foreign_checkpoints_raise_checkpoint_error(tmp_path, small_checkpoint):
    data = small_checkpoint.read_bytes()
    cases = {
        "random.pt": (np.random.default_rng(0).bytes(4096), "it is binary data starting with"),
        "truncated.pt": (data[: len(data) // 2], "not a readable"),
        "empty.pt": (b"", "it is an empty file"),
    }
    for name, (blob, why) in cases.items():
        (tmp_path / name).write_bytes(blob)
        with pytest.raises(CheckpointError, match=why):
            load_checkpoint(tmp_path / name)
    # a pickle that would run code / build arbitrary objects is refused (weights_only=True)
    torch.save({"format": "beliefcert-bclf", "evil": np.random.default_rng(0)}, tmp_path / "obj.pt")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "obj.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="format tag"):
        load_checkpoint(tmp_path / "foreign.pt")
    obj = torch.load(small_checkpoint, weights_only=True)
    obj["format_version"] = 99
    torch.save(obj, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="version"):
        load_checkpoint(tmp_path / "future.pt")
    obj["format_version"] = 1
    obj["state_dict"] = {k: v[..., :1] for k, v in obj["state_dict"].items()}
    torch.save(obj, tmp_path / "shapes.pt")
    with pytest.raises(CheckpointError, match="damaged"):
        load_checkpoint(tmp_path / "shapes.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_mismatched_checkpoint_raises_checkpoint_error(small_checkpoint):
    load_checkpoint(small_checkpoint, bc.make("lightdark"))            # fits
    with pytest.raises(CheckpointError, match="trained on 'lightdark', not 'antenna'"):
        load_checkpoint(small_checkpoint, bc.make("antenna"))
    with pytest.raises(CheckpointError, match="action set"):
        load_checkpoint(small_checkpoint, bc.make("lightdark", u_max=5.0))
    # the belief dynamics the Q-values were learnt on: measurement and decision periods
    with pytest.raises(CheckpointError, match="meas_period = 0.2 .*different belief dynamics"):
        load_checkpoint(small_checkpoint, bc.make("lightdark", meas_period=0.1))
    with pytest.raises(CheckpointError, match="eps = .*localisation set"):
        load_checkpoint(small_checkpoint, bc.make("lightdark", eps=0.7))


@pytest.mark.parametrize("env", SHIPPED)
def test_shipped_checkpoint_loads_and_fits(env):
    p = bc.make(env)
    path = default_model_path(p)
    assert path.is_file(), f"shipped model {path} missing"
    assert path.stat().st_size < 3_000_000
    ck = load_checkpoint(path, p)
    assert ck.training["steps"] > 0 and ck.training["wall_time_s"] > 0
    X = p.sample_initial(500, np.random.default_rng(0))
    from beliefcert.control.lyapunov import LearnedBCLF
    f = LearnedBCLF(ck)
    W = f.value(X)
    assert math.isfinite(W) and W > 0                          # the initial belief is not localised


# ------------------------------------------------------------------ two particles
def test_two_particle_transition_collapses_only_on_information():
    spec = tp.TwoParticle(speed=10.0)                          # one step moves 1.0
    X = np.array([[0.5, 5.0], [5.0, 6.0], [-3.0, 3.0], [0.2, -0.5]])
    # move right by 1: (1.5, 6) neither inside; (6, 7) neither; (-2, 4) neither; (1.2, 0.5): 2nd inside
    Xn = tp.transition(X, np.array([0, 0, 0, 1]), np.full(4, 2), spec)
    assert np.allclose(Xn[:3], X[:3] + 1.0)
    assert np.allclose(Xn[3], [0.5, 0.5])                      # z = 1 -> collapse onto particle 2
    Xn = tp.transition(X[3:], np.array([0]), np.array([2]), spec)  # true = particle 1 (outside): z = 0
    assert np.allclose(Xn[0], [1.2, 1.2])
    Xs = tp.transition(np.array([[0.0, 0.5]]), np.array([0]), np.array([1]), spec)  # both inside: no info
    assert np.allclose(Xs, [[0.0, 0.5]])
    # the default geometry: steps of 0.1 = the goal tolerance
    assert tp.SPEC.speed * tp.SPEC.dt == pytest.approx(tp.SPEC.goal_tol)
    env = tp.TwoParticleEnv()
    env.reset(seed=0)
    env.X, env.true_idx = np.array([0.95, 1.1]), 0
    _, r, term, trunc, info = env.step(1)                      # stay: z = 1 -> collapse
    assert r == -1.0 and info["localized"] and term
    env.X = np.array([0.5, 0.55])                              # a step from S_b: value 0
    _, r, term, trunc, info = env.step(2)
    assert r == 0.0 and term


def test_decrease_condition_matches_monte_carlo_for_the_trained_two_particle_bclf():
    """(r - Q(b,u))/gamma (no propagation) vs a Monte Carlo estimate of E{W_b(F(b,u))}.

    The identity is exact for the optimal value with W_b = 0 on the absorbing goal set (the
    DQN's terminal target); for the trained network it holds up to its Bellman residual
    (mean 0.11 for the greedy input, W_b ranges up to ~10), so the tolerance is the Monte Carlo
    error (3 standard errors) plus an approximation allowance stated below.
    """
    f = tp.TwoParticleBCLF.load()
    rng = np.random.default_rng(0)
    X = tp.sample_beliefs(400, rng)
    X = X[~tp.in_goal(X)][:200]
    W = f.value(X)
    pred_all = f.expected_next_bellman(X)
    greedy = f.q_values(X).argmax(axis=1)
    # the Monte Carlo estimator itself is unbiased (raw W_b on both outcomes: nonzero variance)
    mc_raw, se_raw = f.expected_next_mc(X, greedy, 400, rng, goal_zero=False)
    assert (se_raw > 0).any()
    assert np.all(np.abs(mc_raw - f.expected_next_exact(X, greedy, goal_zero=False)) <= 5 * se_raw + 1e-9)
    # greedy input: within 3 SE + 0.25 + 0.05 W_b for 90 % of the beliefs, mean error <= 0.2
    mc, se = f.expected_next_mc(X, greedy, 400, rng)
    err = np.abs(pred_all[np.arange(len(X)), greedy] - mc)
    assert np.mean(err) <= 0.2
    assert np.mean(err <= 3 * se + 0.25 + 0.05 * W) >= 0.9
    # every input: relative error <= 20 %, 85 % within 3 SE + 0.5 + 0.1 W_b
    for j in range(3):
        mc, se = f.expected_next_mc(X, np.full(len(X), j), 200, rng)
        err = np.abs(pred_all[:, j] - mc)
        assert np.mean(err) <= 0.2 * np.mean(np.abs(mc))
        assert np.mean(err <= 3 * se + 0.5 + 0.1 * W) >= 0.85


def test_two_particle_table_and_figure(tmp_path):
    res = tp.analyze(plot=str(tmp_path / "bclf.png"), json_path=str(tmp_path / "t.json"), n=2000)
    assert (tmp_path / "bclf.png").stat().st_size > 10_000
    assert res.n_samples == 2000 and res.reach_rate > 0.99
    assert res.tpr_positive_outside > 0.99 and res.fpr_nonpositive_outside < 0.01
    assert res.finite_fraction > 0.9 and res.asymptotic_fraction > 0.9
    assert 5 < res.W_max < 15 and 0 < res.c_min < 1 and res.asymptotic_valid
    assert abs(res.finite_bound - (1 - 0.99 * 0.4) / 0.01) < 1e-9


# ------------------------------------------------------------------ guided exploration
def test_range_descent_guide_moves_a_belief_towards_the_antenna():
    from beliefcert.learning.belief_env import BeliefEnv
    from beliefcert.learning.guides import range_descent
    env = BeliefEnv(bc.make("antenna"))
    env.reset(seed=0)
    p = env.problem
    for centre, expect in (((0.0, -0.5), (0.0, 1.0)), ((0.8, 0.8), (-1.0, 0.0)), ((0.0, 0.8), (0.0, 0.0))):
        env.belief.X[:] = np.asarray(centre) + 0.01 * np.random.default_rng(0).standard_normal((env.belief.N, 2))
        assert np.allclose(env.actions[range_descent(env)], expect), centre


def test_guided_action_space_samples_the_guide_and_pickles_plain():
    import pickle
    import gymnasium as gym
    from beliefcert.learning.guides import GuidedDiscrete, get_guide
    class Env:
        belief = object()
    sp = GuidedDiscrete(9, Env(), lambda env: 4, prob=1.0)
    assert {int(sp.sample()) for _ in range(20)} == {4}
    sp = GuidedDiscrete(9, Env(), lambda env: 4, prob=0.0, seed=0)
    assert len({int(sp.sample()) for _ in range(200)}) == 9
    back = pickle.loads(pickle.dumps(sp))
    assert type(back) is gym.spaces.Discrete and back.n == 9
    with pytest.raises(bc.UnknownNameError):
        get_guide("oracle")
    with pytest.raises(bc.InvalidParameterError, match="guide_prob"):
        from beliefcert.learning.train import train
        train("lightdark", steps=10, guide_prob=1.5)
