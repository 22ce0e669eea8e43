"""The fast DQN gradient step (`network.encode_max`, `sb3.BeliefDQN`, `sb3.fast_sample`, fused
Adam) computes what stable-baselines3's DQN with the plain set network computes."""
import copy

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gym = pytest.importorskip("gymnasium")

from beliefcert.learning.network import _Scratch, encode_max, mlp


def _particles(rng, lead, P, d=2, copies=True):
    """Particle sets with duplicated particles (as resampled beliefs have) when ``copies``."""
    x = rng.uniform(-1, 1, (*lead, P, d)).astype(np.float32)
    if copies and P > 3:
        pick = rng.integers(0, max(1, P // 3), P)
        x = np.take(x, pick, axis=-2)
    return torch.from_numpy(np.ascontiguousarray(x))


@pytest.mark.parametrize("lead,P", [((64,), 128), ((5,), 1), ((3,), 7), ((), 50), ((2, 3), 9)])
def test_encode_max_values_equal_the_plain_expression(lead, P):
    torch.manual_seed(0)
    enc = mlp(2, (32, 32), 8)
    x = _particles(np.random.default_rng(1), lead, P)
    with torch.no_grad():
        want = enc(x).amax(dim=-2)
        got = encode_max(enc, x, _Scratch())
    assert got.shape == want.shape == (*lead, 8)
    assert torch.allclose(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("lead,P,copies", [((64,), 128, True), ((64,), 128, False),
                                           ((3,), 7, True), ((2, 3), 9, True), ((4,), 1, False)])
def test_encode_max_gradient_equals_autograd_through_the_plain_expression(lead, P, copies):
    torch.manual_seed(0)
    enc = mlp(2, (32, 16, 24), 8)              # unequal widths: a transposed weight would fail
    ref = copy.deepcopy(enc)
    x = _particles(np.random.default_rng(2), lead, P, copies=copies)
    g = torch.randn(*lead, 8)
    scratch = _Scratch()
    out = encode_max(enc, x, scratch)
    (out * g).sum().backward()
    want = ref(x).amax(dim=-2)
    (want * g).sum().backward()
    assert torch.allclose(out, want, rtol=1e-6, atol=1e-6)
    for (name, p), q in zip(enc.named_parameters(), ref.parameters()):
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert torch.allclose(p.grad, q.grad, rtol=1e-4, atol=1e-5), name
    # the buffers are reused: a second call on other particles gives its own answer
    x2 = _particles(np.random.default_rng(3), lead, P, copies=copies)
    with torch.no_grad():
        assert torch.allclose(encode_max(enc, x2, scratch), enc(x2).amax(-2), atol=1e-6)
        assert torch.allclose(out, want, atol=1e-6)      # the first result was not overwritten


def test_encode_max_with_an_input_gradient_takes_autograd():
    enc = mlp(2, (8,), 3)
    x = torch.randn(4, 6, 2, requires_grad=True)
    encode_max(enc, x).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_encode_max_refuses_a_foreign_layout():
    with pytest.raises(ValueError):
        encode_max(torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.Tanh()), torch.zeros(3, 2))


def _fill(rb, rng, steps, scale=3.0):
    """``steps`` random transitions; rewards in [-1 - scale, -1] (``scale`` < 0: small
    rewards in [scale, 0], so TD errors stay in the Huber loss's quadratic part, where the
    gradient depends on the target's value and not only on its sign)."""
    shape = rb.observations.shape[2:]
    for _ in range(steps):
        o = rng.uniform(-1, 1, (rb.n_envs, *shape)).astype(np.float32)
        done = rng.uniform(size=rb.n_envs) < 0.2
        cut = done & (rng.uniform(size=rb.n_envs) < 0.4)
        rb.add(o, np.roll(o, 1, axis=-2), rng.integers(0, rb.action_space.n, (rb.n_envs,)),
               (scale * rng.uniform(size=rb.n_envs) if scale < 0
                else -1 - scale * rng.uniform(size=rb.n_envs)).astype(np.float32), done,
               [{"TimeLimit.truncated": bool(c)} for c in cut])


def test_fast_sample_draws_sb3s_samples_bit_for_bit():
    from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer

    from beliefcert.learning.sb3 import fast_sample

    rng = np.random.default_rng(0)
    space = gym.spaces.Box(-1, 1, (4, 2), np.float32)
    for trial in range(40):
        n_envs, size, n = int(rng.integers(1, 4)), int(rng.integers(5, 30)), int(rng.integers(1, 6))
        rb = NStepReplayBuffer(size * n_envs, space, gym.spaces.Discrete(5), device="cpu",
                               n_envs=n_envs, n_steps=n, gamma=float(rng.uniform(0.9, 0.999)))
        _fill(rb, rng, int(rng.integers(1, 3 * size)))     # partly filled or wrapped around
        for _ in range(3):
            state = np.random.get_state()
            want = rb.sample(16)
            after = np.random.get_state()
            np.random.set_state(state)
            got = fast_sample(rb, 16)
            assert np.array_equal(np.random.get_state()[1], after[1])  # the same draws
            for f in want._fields:
                a, b = getattr(want, f), getattr(got, f)
                assert a.dtype == b.dtype and a.shape == b.shape, (trial, f)
                assert torch.equal(a, b), (trial, f)
    plain = ReplayBuffer(20, space, gym.spaces.Discrete(5), device="cpu")
    _fill(plain, rng, 30)
    state = np.random.get_state()
    want = plain.sample(8)
    np.random.set_state(state)
    got = fast_sample(plain, 8)                        # another buffer: its own sample
    assert all(torch.equal(getattr(want, f), getattr(got, f)) for f in ("observations", "rewards"))


def _dqn(cls, n_steps, extractor=None, fused=True, seed=0):
    from stable_baselines3.common.logger import Logger

    from beliefcert.learning.train import TrainConfig, belief_task, sb3_policy_kwargs

    cfg = TrainConfig(obs_particles=16, train_particles=100, head_hidden=(32, 32, 32))
    task = belief_task("antenna", cfg)
    kw = sb3_policy_kwargs(task) if fused else dict(task.policy_kwargs)
    if extractor is not None:
        kw["features_extractor_class"] = extractor
    model = cls("MlpPolicy", task.make_env(), policy_kwargs=kw, buffer_size=400,
                learning_starts=10, n_steps=n_steps, gamma=0.99, max_grad_norm=0.5,
                device="cpu", seed=seed)
    model.set_logger(Logger(folder=None, output_formats=[]))
    _fill(model.replay_buffer, np.random.default_rng(5), 120, scale=-0.2)
    return model


@pytest.mark.parametrize("n_steps", [1, 3])
def test_belief_dqn_train_gives_sb3s_weights_bit_for_bit(n_steps):
    from stable_baselines3 import DQN

    from beliefcert.learning.sb3 import BeliefDQN

    ours, theirs = _dqn(BeliefDQN, n_steps), _dqn(DQN, n_steps)
    theirs.policy.load_state_dict(ours.policy.state_dict())
    for model in (ours, theirs):
        np.random.seed(7)
        model.train(gradient_steps=5, batch_size=16)    # clip norm 0.5: the clipping acts
    a, b = ours.policy.state_dict(), theirs.policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert ours._n_updates == theirs._n_updates == 5
    sa, sb = ours.policy.optimizer.state_dict(), theirs.policy.optimizer.state_dict()
    assert sa["param_groups"] == sb["param_groups"] and sa["state"].keys() == sb["state"].keys()
    for i in sa["state"]:                                 # Adam's moments and step counts too
        assert all(torch.equal(sa["state"][i][k], sb["state"][i][k]) for k in sa["state"][i])
    assert float(sa["state"][0]["step"]) == 5
    fresh = _dqn(DQN, n_steps).policy.state_dict()       # and the updates did change them
    assert not torch.equal(a["q_net.q_net.0.weight"], fresh["q_net.q_net.0.weight"])


def test_clipping_and_adam_run_as_their_kernels_after_the_first_step(monkeypatch):
    """`sb3.clip_and_adam_step` takes the library's calls only where it must (the first step
    initialises Adam's state; an optimizer with a hook); otherwise its own kernel calls."""
    from beliefcert.learning import sb3

    calls = {"clip": 0, "step": 0}
    clip, step = torch.nn.utils.clip_grad_norm_, torch.optim.Adam.step

    def counted_clip(*a, **k):
        calls["clip"] += 1
        return clip(*a, **k)

    def counted_step(self, *a, **k):
        calls["step"] += 1
        return step(self, *a, **k)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", counted_clip)
    monkeypatch.setattr(torch.optim.Adam, "step", counted_step)
    model = _dqn(sb3.BeliefDQN, 3)
    np.random.seed(1)
    model.train(gradient_steps=4, batch_size=8)
    assert calls == {"clip": 1, "step": 1}                # the first step only
    model.policy.optimizer.register_step_post_hook(lambda *a: None)
    model.train(gradient_steps=2, batch_size=8)
    assert calls == {"clip": 3, "step": 3}                # a hook: the library's step


def test_training_gradient_equals_the_plain_network_and_fused_adam_the_default():
    """One update of training's set-up (fast extractor, fused Adam) against SB3's defaults
    with the plain extractor, from the same weights and batch: the same gradient up to
    rounding, and the same Adam step up to rounding."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    from beliefcert.learning.sb3 import BeliefDQN

    class Plain(BaseFeaturesExtractor):
        def __init__(self, observation_space, enc_hidden=(32, 32), latent=8):
            super().__init__(observation_space, features_dim=int(latent))
            self.encoder = mlp(observation_space.shape[-1], enc_hidden, latent)

        def forward(self, obs):
            return self.encoder(obs).amax(dim=-2)

    ours, plain = _dqn(BeliefDQN, 3), _dqn(DQN, 3, extractor=Plain, fused=False)
    assert ours.policy.optimizer.param_groups[0]["fused"] is True
    assert not plain.policy.optimizer.param_groups[0]["fused"]
    plain.policy.load_state_dict(ours.policy.state_dict())
    grads = []
    for model in (ours, plain):
        np.random.seed(3)
        data = model.replay_buffer.sample(32)
        with torch.no_grad():
            y = data.rewards + (1 - data.dones) * data.discounts * \
                model.q_net_target(data.next_observations).max(1)[0].reshape(-1, 1)
        q = model.q_net(data.observations).gather(1, data.actions.long())
        loss = torch.nn.functional.smooth_l1_loss(q, y)
        model.policy.optimizer.zero_grad()
        loss.backward()
        grads.append([p.grad.clone() for p in model.policy.q_net.parameters()])
        model.policy.optimizer.step()
    for g1, g2 in zip(*grads):
        assert torch.allclose(g1, g2, rtol=1e-4, atol=1e-6)
    a, b = ours.policy.q_net.state_dict(), plain.policy.q_net.state_dict()
    lr = ours.policy.optimizer.param_groups[0]["lr"]
    for k in a:                                 # the steps agree to 1 % of a step (lr)
        assert torch.allclose(a[k], b[k], rtol=0, atol=0.01 * lr), k


def test_fused_adam_survives_loading_an_unfused_optimizer_state():
    from beliefcert.learning.sb3 import BeliefDQN
    from beliefcert.learning.train import fused_adam

    model = _dqn(BeliefDQN, 1)
    opt = model.policy.optimizer
    state = opt.state_dict()
    for group in state["param_groups"]:
        group["fused"] = None                   # as an earlier version saved it
    opt.load_state_dict(state)
    assert opt.param_groups[0]["fused"] is None
    fused_adam(model)
    assert all(g["fused"] is True for g in opt.param_groups)
    model.train(gradient_steps=1, batch_size=8)
