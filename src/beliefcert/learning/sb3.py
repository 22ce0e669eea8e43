"""The stable-baselines3 side of the Q-network: the set encoder as a features extractor.

SB3's DQN builds ``QNetwork = q_net(features_extractor(obs))``; with this extractor the
features are the max-pooled belief embedding ``o_bar`` of Fig. CLFArch and ``net_arch`` is the
Q head.  `network.sb3_state_to_qnet` maps the trained weights onto `network.SetQNet`.

The extractor computes ``encoder(obs).amax(-2)`` with `network.encode_max`: the same values
without gradients (the target network, acting; bitwise equal in our checks) and the same
gradient up to summation order, in a fraction of the CPU time of a DQN update (reused output
buffers, a backward pass through the maximising particles only; docs/bclf.md, "Speed of one
DQN update").  `BeliefDQN` is SB3's DQN with the same gradient step and less per-step overhead.
"""
from __future__ import annotations

import numba
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3 import DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from .network import _Scratch, encode_max, mlp


class SetFeaturesExtractor(BaseFeaturesExtractor):
    """(B, N, d) particle subsets -> (B, latent): shared per-particle MLP, max over N."""

    def __init__(self, observation_space, enc_hidden=(32, 32), latent: int = 8):
        super().__init__(observation_space, features_dim=int(latent))
        self.encoder = mlp(observation_space.shape[-1], enc_hidden, latent)
        self._scratch = _Scratch()

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return encode_max(self.encoder, observations, self._scratch)


#: Adam as `train` builds it: the fused CPU kernel (one pass over all parameters instead of a
#: dozen tensor operations per parameter; the same update up to rounding, 1.7 -> 0.3 ms per
#: step for the Antenna network here)
FUSED_ADAM = {"fused": True}


@numba.njit(cache=True, nogil=True)
def _nstep_returns(rewards, dones, timeouts, batch_inds, env_idx, last_valid, disc,
                   ret, length, last, final_done):
    """SB3 ``NStepReplayBuffer._get_samples``'s arithmetic for each sampled transition, in
    its float32 operations and order (so the results are identical; `fast_sample`)."""
    buf = rewards.shape[0]
    n = disc.shape[0]
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for b in range(batch_inds.shape[0]):
        i0 = batch_inds[b]
        e = env_idx[b]
        stop = n - 1                  # first step that is done or truncated (else the last)
        for s in range(n):
            row = (i0 + s) % buf
            cut = timeouts[row, e] != 0 or (row == last_valid and dones[row, e] == 0)
            if dones[row, e] != 0 or cut:
                stop = s
                break
        acc = zero
        for s in range(n):            # rewards * discounts * mask, summed from 0
            row = (i0 + s) % buf
            acc += (rewards[row, e] * disc[s]) * (one if s <= stop else zero)
        ret[b] = acc
        length[b] = stop + 1
        j = (i0 + stop) % buf
        last[b] = j
        cut = timeouts[j, e] != 0 or (j == last_valid and dones[j, e] == 0)
        final_done[b] = dones[j, e] * (one - (one if cut else zero))


def fast_sample(buffer, batch_size: int, env=None):
    """``buffer.sample(batch_size, env)``, the same samples from the same random draws.

    For SB3's `NStepReplayBuffer` (n-step returns, no ``VecNormalize``, n < 8) the n-step
    sums run in one compiled loop (`_nstep_returns`) instead of some thirty small numpy
    operations, and the arrays become tensors without a second copy: about 0.3 -> 0.1 ms per
    batch here.  The numpy global generator is drawn exactly as SB3 draws it (the batch
    indices, then the environment indices), and ``tests/test_learning.py`` checks the samples
    bit for bit against SB3's.  Any other buffer: its own ``sample``."""
    try:
        from stable_baselines3.common.buffers import NStepReplayBuffer
    except ImportError:                                   # SB3 without n-step returns
        return buffer.sample(batch_size, env=env)
    if type(buffer) is not NStepReplayBuffer or env is not None or not 1 <= buffer.n_steps < 8 \
            or buffer.device.type != "cpu":
        return buffer.sample(batch_size, env=env)
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    upper_bound = buffer.buffer_size if buffer.full else buffer.pos
    batch_inds = np.random.randint(0, upper_bound, size=batch_size)
    env_indices = np.random.randint(0, buffer.n_envs, size=batch_inds.shape)
    n = int(buffer.n_steps)
    disc = (buffer.gamma ** np.arange(n, dtype=np.float32).reshape(1, -1))[0]
    if disc.dtype != np.float32 or buffer.rewards.dtype != np.float32 \
            or buffer.dones.dtype != np.float32 or buffer.timeouts.dtype != np.float32:
        return buffer._get_samples(batch_inds, env=env)   # not the layout the loop is for
    ret = np.empty(batch_size, np.float32)
    length = np.empty(batch_size, np.int64)
    last = np.empty(batch_size, np.int64)
    final_done = np.empty(batch_size, np.float32)
    _nstep_returns(buffer.rewards, buffer.dones, buffer.timeouts, batch_inds, env_indices,
                   (buffer.pos - 1) % buffer.buffer_size, np.ascontiguousarray(disc),
                   ret, length, last, final_done)
    discounts = buffer.gamma ** length.reshape(-1, 1).astype(np.float32)
    t = torch.from_numpy
    return ReplayBufferSamples(
        observations=t(buffer.observations[batch_inds, env_indices]),
        actions=t(buffer.actions[batch_inds, env_indices]),
        next_observations=t(buffer.next_observations[last, env_indices]),
        dones=t(final_done.reshape(-1, 1)),
        rewards=t(ret.reshape(-1, 1)),
        discounts=t(np.ascontiguousarray(discounts)))


def _fused_adam_lists(optimizer, params):
    """The tensors `torch.optim.Adam.step` hands its fused CPU kernel for ``params`` (one
    param group, every parameter with a float32 CPU gradient and an initialised state), or
    None where that step would do anything else (another configuration, hooks, AMP's
    scaler, a first step that still initialises the state)."""
    from torch.optim.optimizer import (_global_optimizer_post_hooks,
                                       _global_optimizer_pre_hooks)

    if (type(optimizer) is not torch.optim.Adam or len(optimizer.param_groups) != 1
            or optimizer._optimizer_step_pre_hooks or optimizer._optimizer_step_post_hooks
            or _global_optimizer_pre_hooks or _global_optimizer_post_hooks
            or getattr(optimizer, "grad_scale", None) is not None
            or getattr(optimizer, "found_inf", None) is not None):
        return None
    group = optimizer.param_groups[0]
    if (group.get("fused") is not True or group["amsgrad"] or group["maximize"]
            or group["capturable"] or group["differentiable"]
            or group.get("decoupled_weight_decay", False) or len(group["params"]) != len(params)
            or isinstance(group["lr"], torch.Tensor)):
        return None
    grads, avgs, sqs, steps = [], [], [], []
    for p, q in zip(group["params"], params):
        g = p.grad
        st = optimizer.state.get(p)
        if (p is not q or g is None or g.dtype != torch.float32 or g.device.type != "cpu"
                or p.dtype != torch.float32 or g.is_sparse or not st or "step" not in st):
            return None
        grads.append(g)
        avgs.append(st["exp_avg"])
        sqs.append(st["exp_avg_sq"])
        steps.append(st["step"])
    return group, grads, avgs, sqs, steps


def clip_and_adam_step(optimizer, params, max_norm: float) -> None:
    """``clip_grad_norm_(params, max_norm)`` then ``optimizer.step()``, the same kernels on the
    same tensors in the same order: `torch.nn.utils.clip_grad_norm_`'s foreach path (the
    per-tensor norms, the norm of their stack, ``max_norm / (norm + 1e-6)`` clamped at 1,
    the in-place scaling) and fused Adam's two calls (``_foreach_add_`` of the steps,
    ``_fused_adam_``), without the Python around them (grouping by device and dtype, the
    hooks' wrapper, ``_init_group``): 0.42 -> 0.28 ms of CPU per Antenna gradient step here
    (of about 5 ms; ``tests/test_dqn_update.py`` checks weights and Adam's state bit for bit).  Anything `_fused_adam_lists` does not recognise takes the two library calls."""
    lists = _fused_adam_lists(optimizer, params)
    if lists is None:
        torch.nn.utils.clip_grad_norm_(params, max_norm)
        optimizer.step()
        return
    group, grads, avgs, sqs, steps = lists
    with torch.no_grad():
        norms = torch._foreach_norm(grads, 2.0)
        total_norm = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        clip_coef = float(max_norm) / (total_norm + 1e-6)
        torch._foreach_mul_(grads, torch.clamp(clip_coef, max=1.0))
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(group["params"], grads, avgs, sqs, [], steps, amsgrad=False,
                           lr=group["lr"], beta1=float(beta1), beta2=float(beta2),
                           weight_decay=group["weight_decay"], eps=group["eps"],
                           maximize=False, grad_scale=None, found_inf=None)


class BeliefDQN(DQN):
    """stable-baselines3's DQN with its gradient step (``DQN.train``) unchanged in what it
    computes, minus per-step Python overhead: the clipped parameters are the optimizer's, listed
    once per call (SB3 walks ``policy.parameters()``, target network included, every step; the
    target's parameters never have a gradient, so the clipped set and the norm are the same),
    clipping and the fused Adam step run as their kernels (`clip_and_adam_step`), and n-step
    batches are drawn by `fast_sample` (the same samples).
    ``tests/test_learning.py`` checks that it gives bit for bit the weights of ``DQN.train``."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        params = [p for g in self.policy.optimizer.param_groups for p in g["params"]]
        losses = []
        for _ in range(gradient_steps):
            replay_data = fast_sample(self.replay_buffer, batch_size, self._vec_normalize_env)
            # n-step returns: the buffer gives gamma ** (steps until the bootstrap)
            discounts = getattr(replay_data, "discounts", None)
            if discounts is None:
                discounts = self.gamma
            with torch.no_grad():
                next_q_values = self.q_net_target(replay_data.next_observations)
                next_q_values, _ = next_q_values.max(dim=1)
                next_q_values = next_q_values.reshape(-1, 1)
                target_q_values = (replay_data.rewards
                                   + (1 - replay_data.dones) * discounts * next_q_values)
            current_q_values = self.q_net(replay_data.observations)
            current_q_values = torch.gather(current_q_values, dim=1,
                                            index=replay_data.actions.long())
            loss = F.smooth_l1_loss(current_q_values, target_q_values)
            losses.append(loss.item())
            self.policy.optimizer.zero_grad()
            loss.backward()
            clip_and_adam_step(self.policy.optimizer, params, self.max_grad_norm)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
