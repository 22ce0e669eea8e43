"""Q-networks of the learned BCLF (Fig. CLFArch, Section "Learning a Belief CLF").

`SetQNet` is the permutation-invariant architecture of the paper: a shared per-particle
encoder ``e_psi`` (MLP, hidden 32-32, latent 8), the element-wise maximum over particles
``o_bar = max_i e_psi(x^(i))`` and a Q head ``g_theta`` (MLP, three hidden layers of 256;
128 for Lightdark) with one output per discrete input.  Because the only operation across
particles is a maximum, the output does not depend on the order (or the number of copies) of
the particles, so a network trained on subsets of 128 particles can act on all 8000.

`MLPQNet` is the plain MLP of the two-particle analysis (Section "Analysis of Theoretical
Properties": two hidden layers of 256, no encoder).

`encode_max` is ``encoder(x).amax(-2)`` computed for training's DQN step (reused buffers,
feature-major products, a backward pass through the maximising particles only; the
stable-baselines3 extractor of `learning.sb3` uses it, `SetQNet` keeps the plain form).

Both are described by a plain ``arch`` dict (stored in checkpoints) and rebuilt with
`build_qnet`.  The layer layout of every MLP is exactly stable-baselines3's ``create_mlp``
(Linear, ReLU, ..., Linear), so the weights of a trained SB3 policy map one to one.
"""
from __future__ import annotations

from typing import Sequence

import numba
import numpy as np
import torch
from torch import nn


@numba.njit(cache=True, nogil=True)
def _max_over_particles(x, out):
    """out[b, l] = max_i x[b, i, l] for a float32 (B, N, L) array, NaN where a NaN occurs (as
    torch's ``amax``).  The maximum of a set of floats is exact, so the scan may run in any
    order: four running maxima per column hide the latency of the compare-select chain."""
    B, N, L = x.shape
    for b in range(B):
        for l in range(L):
            m0 = m1 = m2 = m3 = x[b, 0, l]
            nan = False
            i = 1
            while i + 3 < N:
                a0 = x[b, i, l]
                a1 = x[b, i + 1, l]
                a2 = x[b, i + 2, l]
                a3 = x[b, i + 3, l]
                m0 = a0 if a0 > m0 else m0
                m1 = a1 if a1 > m1 else m1
                m2 = a2 if a2 > m2 else m2
                m3 = a3 if a3 > m3 else m3
                nan |= (a0 != a0) | (a1 != a1) | (a2 != a2) | (a3 != a3)
                i += 4
            while i < N:
                a0 = x[b, i, l]
                m0 = a0 if a0 > m0 else m0
                nan |= a0 != a0
                i += 1
            m0 = m1 if m1 > m0 else m0
            m2 = m3 if m3 > m2 else m2
            m0 = m2 if m2 > m0 else m0
            out[b, l] = np.float32(np.nan) if (nan or m0 != m0) else m0


@numba.njit(cache=True, nogil=True)
def _affine_f32(X, scale, shift, out):
    """out = float32(X) * scale + shift, each operation in float32 (as `Normaliser`)."""
    N, n = X.shape
    for i in range(N):
        for j in range(n):
            out[i, j] = np.float32(X[i, j]) * scale[j] + shift[j]


def _particle_max(x: torch.Tensor) -> torch.Tensor:
    """``x.amax(dim=-2)``: compiled for a contiguous float32 CPU tensor outside autograd
    (the torch reduction over the particle axis took 0.2 ms of a 0.76 ms forward pass at 8000
    particles); the same values (a maximum is exact; NaN propagates).  Signed zeros: torch
    may return either zero where +0 and -0 tie for the maximum; an encoder output is -0.0 only
    where its bias is -0.0 (a sum is -0 only if both addends are), which the shipped models'
    biases are not (`tests/test_network.py` checks the Q-values bit for bit)."""
    if (x.requires_grad or x.dtype != torch.float32 or x.device.type != "cpu"
            or x.dim() < 2 or x.shape[-2] < 1 or not x.is_contiguous()):
        return x.amax(dim=-2)
    a = x.detach().numpy()
    lead = a.shape[:-2]
    a3 = a.reshape((-1,) + a.shape[-2:])
    out = np.empty((a3.shape[0], a3.shape[2]), dtype=np.float32)
    _max_over_particles(a3, out)
    return torch.from_numpy(out.reshape(lead + (a3.shape[2],)))


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear-ReLU-...-Linear, the layout of SB3 ``create_mlp`` (no output activation)."""
    layers: list[nn.Module] = []
    d = int(in_dim)
    for h in hidden:
        layers += [nn.Linear(d, int(h)), nn.ReLU()]
        d = int(h)
    layers.append(nn.Linear(d, int(out_dim)))
    return nn.Sequential(*layers)


class SetQNet(nn.Module):
    """Q(b, .) for a particle set b of shape (..., N, d): encoder, max over N, head."""

    def __init__(self, in_dim: int, n_actions: int, enc_hidden: Sequence[int] = (32, 32),
                 latent: int = 8, head_hidden: Sequence[int] = (256, 256, 256)):
        super().__init__()
        self.encoder = mlp(in_dim, enc_hidden, latent)
        self.head = mlp(latent, head_hidden, n_actions)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """The belief embedding o_bar = max_i e_psi(x^(i)), shape (..., latent).

        The ReLUs run in place on the fresh outputs of the linear layers (never on ``x``):
        with 8000 particles, allocating a new (N, 32) tensor per activation costs more than
        the matrix products (measured 1.1 ms vs 2-5 ms per encoder pass, one thread).  This is
        autograd-safe: a linear layer's backward does not need its output.  Outside autograd
        the maximum over the particles is compiled (`_particle_max`, the same values).
        """
        for layer in self.encoder:
            x = x.relu_() if isinstance(layer, nn.ReLU) else layer(x)
        return _particle_max(x) if not torch.is_grad_enabled() else x.amax(dim=-2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(x))


class _Scratch:
    """Reused output buffers of `encode_max`, keyed by (shape, dtype, slot).

    A fresh (32, B*P) float32 tensor of a training batch (64 x 128 particles: 1 MB) is above
    glibc's mmap threshold, so each one is new pages from the kernel; faulting them in cost
    more than the matrix products here (encoder forward 1.8 ms with fresh outputs, 1.0 ms with
    reused ones, one thread).  A few shapes are kept (the training batch, acting on one belief,
    acting on B beliefs); more are dropped oldest first."""

    __slots__ = ("bufs",)
    KEEP = 12

    def __init__(self):
        self.bufs: dict = {}

    def get(self, shape: tuple, dtype, slot: int) -> torch.Tensor:
        key = (shape, dtype, slot)
        t = self.bufs.get(key)
        if t is None:
            if len(self.bufs) >= self.KEEP:
                self.bufs.pop(next(iter(self.bufs)))
            t = self.bufs[key] = torch.empty(shape, dtype=dtype)
        return t

    def __deepcopy__(self, memo):          # buffers are per module, never shared or copied
        return _Scratch()

    def __getstate__(self):
        return None

    def __setstate__(self, state):
        self.bufs = {}


def _linears(encoder: nn.Sequential) -> list[tuple[nn.Linear, bool]]:
    """(Linear, followed by ReLU) for an encoder of `mlp`'s layout (else ValueError)."""
    layers = list(encoder)
    out = []
    i = 0
    while i < len(layers):
        lin = layers[i]
        if not isinstance(lin, nn.Linear) or lin.bias is None:
            raise ValueError(f"encode_max needs mlp()'s Linear(bias)/ReLU layout, found {lin!r}")
        relu = i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU)
        out.append((lin, relu))
        i += 2 if relu else 1
    return out


def _encode_t(lins, x2: torch.Tensor, scratch: _Scratch) -> torch.Tensor:
    """The encoder on the (M, d) particle rows ``x2``, computed feature-major: (latent, M).

    ``W @ H^T + b`` on (features, particles) buffers keeps the long particle axis as the
    matrix products' wide dimension (the latent layer 32 -> 8 takes a third of the time of the
    particle-major ``H @ W^T + b``) and makes the maximum a reduction over contiguous memory."""
    h = x2.t()
    M = x2.shape[0]
    for i, (lin, relu) in enumerate(lins):
        out = scratch.get((lin.out_features, M), x2.dtype, i)
        torch.addmm(lin.bias.unsqueeze(1), lin.weight, h, out=out)
        if relu:
            out.relu_()
        h = out
    return h


def _flat(x: torch.Tensor) -> tuple[tuple, int, int, torch.Tensor]:
    lead, (P, d) = tuple(x.shape[:-2]), x.shape[-2:]
    B = 1
    for s in lead:
        B *= int(s)
    return lead, B, int(P), x.reshape(B * int(P), int(d))


class _EncodeMax(torch.autograd.Function):
    """o = max_i e_psi(x_i) with the encoder's weights as the differentiable inputs.

    Forward: the encoder on every particle (`_encode_t`, reused buffers) and the exact maximum
    with its arg-max.  Backward: the gradient of a maximum reaches only the particle that
    attains it, per latent coordinate, so B x latent of the B x P rows (64 x 8 of 64 x 128 in
    training) carry a gradient: only those rows' inputs are saved, their activations recomputed
    and back-propagated, each with the one-hot gradient of its coordinate.  This is the
    gradient of autograd through ``encoder(x).amax(-2)`` up to floating-point rounding:
    ``amax`` shares a tied maximum equally among the tied particles where the arg-max gives it
    to one, which is the same weight gradient when the tied particles are copies (resampled
    beliefs hold many) or carry no gradient through the tied coordinate (a dead ReLU layer);
    only an exact tie between different activations would differ."""

    @staticmethod
    def forward(ctx, x, lins, scratch, *params):
        lead, B, P, x2 = _flat(x)
        zt = _encode_t(lins, x2, scratch)                 # (k, B*P)
        k = zt.shape[0]
        ot, arg = zt.view(k, B, P).max(-1)                # (k, B): the maxima, their particles
        arg += torch.arange(0, B * P, P)                  # rows of x2, coordinate-major
        ctx.lins = lins
        ctx.save_for_backward(x2.index_select(0, arg.view(-1)))
        return ot.t().reshape(*lead, k)

    @staticmethod
    def backward(ctx, grad_o):
        (xr,) = ctx.saved_tensors                         # (k*B, d): row j*B + b
        k = ctx.lins[-1][0].out_features
        g_o = grad_o.reshape(-1, k)
        g = (g_o.t().unsqueeze(-1) * torch.eye(k, dtype=g_o.dtype).unsqueeze(1)).reshape(-1, k)
        acts = [xr]                                       # recompute the rows' activations
        h = xr
        for lin, relu in ctx.lins:
            h = torch.addmm(lin.bias, h, lin.weight.t())
            if relu:
                h = h.relu_()
            acts.append(h)
        grads = []
        for j in range(len(ctx.lins) - 1, -1, -1):
            lin, _ = ctx.lins[j]
            a_in = acts[j]
            grads.append((g.t().mm(a_in), g.sum(0)))
            if j > 0:
                g = g.mm(lin.weight)
                if ctx.lins[j - 1][1]:
                    g = g.masked_fill_(a_in <= 0, 0.0)   # ReLU's backward
        flat = []
        for gw, gb in reversed(grads):
            flat += [gw, gb]
        return (None, None, None, *flat)


def encode_max(encoder: nn.Sequential, x: torch.Tensor, scratch: _Scratch | None = None
               ) -> torch.Tensor:
    """``encoder(x).amax(dim=-2)`` for particle sets x (..., P, d), fast on one CPU thread.

    ``encoder`` has `mlp`'s layout.  Without gradients (the target network, acting) the
    values are those of the plain expression up to rounding (the same products, feature-major;
    equal bit for bit in our checks); with gradients for the encoder's weights (`_EncodeMax`)
    the gradient is the same up to summation order.  A gradient with respect to ``x`` itself
    takes the plain autograd path.  ``scratch`` holds reused buffers (one per caller, e.g. per
    module; the result never aliases them)."""
    if x.requires_grad or x.dim() < 2:
        return encoder(x).amax(dim=-2)
    lins = _linears(encoder)
    scratch = scratch if scratch is not None else _Scratch()
    params = [p for lin, _ in lins for p in (lin.weight, lin.bias)]
    if torch.is_grad_enabled() and any(p.requires_grad for p in params):
        return _EncodeMax.apply(x, lins, scratch, *params)
    with torch.no_grad():
        lead, B, P, x2 = _flat(x)
        zt = _encode_t(lins, x2, scratch)
        return zt.view(zt.shape[0], B, P).amax(-1).t().reshape(*lead, zt.shape[0])


class MLPQNet(nn.Module):
    """Q(b, .) for a flat belief vector (the two-particle analysis)."""

    def __init__(self, in_dim: int, n_actions: int, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        self.head = mlp(in_dim, hidden, n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(x)


def set_arch(in_dim: int, n_actions: int, head_hidden: Sequence[int] = (256, 256, 256),
             enc_hidden: Sequence[int] = (32, 32), latent: int = 8) -> dict:
    """The plain-type description of a `SetQNet` (what a checkpoint stores)."""
    return {"kind": "set", "in_dim": int(in_dim), "n_actions": int(n_actions),
            "enc_hidden": [int(h) for h in enc_hidden], "latent": int(latent),
            "head_hidden": [int(h) for h in head_hidden]}


def mlp_arch(in_dim: int, n_actions: int, hidden: Sequence[int] = (256, 256)) -> dict:
    return {"kind": "mlp", "in_dim": int(in_dim), "n_actions": int(n_actions),
            "hidden": [int(h) for h in hidden]}


def build_qnet(arch: dict) -> nn.Module:
    """Rebuild a Q-network from its ``arch`` dict (raises KeyError/ValueError if malformed)."""
    kind = arch["kind"]
    if kind == "set":
        return SetQNet(arch["in_dim"], arch["n_actions"], arch["enc_hidden"], arch["latent"],
                       arch["head_hidden"])
    if kind == "mlp":
        return MLPQNet(arch["in_dim"], arch["n_actions"], arch["hidden"])
    raise ValueError(f"unknown network kind {kind!r}")


def sb3_state_to_qnet(sb3_state: dict, arch: dict) -> dict:
    """Map the state_dict of an SB3 ``QNetwork`` (``policy.q_net``) onto our module's keys.

    SB3 keys: ``features_extractor.encoder.*`` (our set encoder inside the custom features
    extractor) and ``q_net.*`` (the head built by ``create_mlp`` from ``net_arch``).
    """
    out = {}
    for k, v in sb3_state.items():
        if k.startswith("features_extractor.encoder."):
            out["encoder." + k[len("features_extractor.encoder."):]] = v
        elif k.startswith("q_net."):
            out["head." + k[len("q_net."):]] = v
    if arch["kind"] == "mlp":
        out = {k: v for k, v in out.items() if k.startswith("head.")}
    return out


class Normaliser:
    """Affine map of the workspace box ``bounds`` (n, 2) onto [-1, 1]^n (per coordinate)."""

    def __init__(self, bounds):
        b = np.asarray(bounds, dtype=float).reshape(-1, 2)
        self.lo = b[:, 0].copy()
        self.half = 0.5 * (b[:, 1] - b[:, 0])
        if np.any(self.half <= 0):
            raise ValueError("normalisation bounds need hi > lo in every coordinate")
        self.center = self.lo + self.half
        self.scale = (1.0 / self.half).astype(np.float32)
        self.shift = (-self.center / self.half).astype(np.float32)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """float32 (N, n) normalised particles: ``float32(X) * scale + shift`` in float32
        (compiled for a float64 (N, n) array, the same numbers; 0.1 ms in numpy at 8000 x 4)."""
        if (type(X) is np.ndarray and X.dtype == np.float64 and X.ndim == 2
                and X.shape[1] == self.scale.shape[0]):
            out = np.empty(X.shape, dtype=np.float32)
            _affine_f32(X, self.scale, self.shift, out)
            return out
        out = np.asarray(X, dtype=np.float32) * self.scale
        out += self.shift
        return out
