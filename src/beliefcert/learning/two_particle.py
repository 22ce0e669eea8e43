"""The two-particle analysis of a learned BCLF (Section "Analysis of Theoretical Properties").

A 1-D robot whose particle-filter belief has only two particles ``b = (x1, x2)``; the true state
is one of them (each with probability 1/2).  One step (dt = 0.1) moves the robot and both
particles by ``u dt``; then a perfect binary sensor reads ``z = 1`` iff the true state lies in
the sensing region ``|x| <= 1``.  If exactly one particle agrees with z, the belief collapses
onto it; otherwise nothing is learned.  The belief goal set is ``S_b = {|x1 - x2| <= 0.1}``,
the reward ``r = -1`` outside it and 0 inside (absorbing: a collapsed belief stays collapsed).

Choices the paper leaves open.  We keep the stated region |x| <= 1, dt = 0.1 and goal
tolerance 0.1, and choose the rest so that the paper's own numbers hold: inputs
{-1, 0, 1} (one step moves 0.1 = the goal tolerance, so the sensing boundary falls between two
particles more than 0.1 apart on a single pass and every belief outside S_b can be localised;
with larger steps nearly coincident particles become very hard to separate) and initial particles
uniform on [-2, 2]^2 (the region plus 1 on each side).  The worst belief then needs 10 steps,
W = (1 - 0.99^10)/0.01 = 9.56, close to the paper's W_max = 8.73, and beliefs with exactly one
particle in the region have W = 1 (the paper's "+-shaped" band).  The paper's "+-0.1 band
around the particle axes" suggests its region was really |x| <= 0.1 on [-1, 1]^2 with the same
step: ``TwoParticle(sensing=0.1, half_width=1.0)`` is that variant (worst case 9 steps,
W = 8.65).  Training episodes start from uniform samples, a fraction ``goal_start_fraction``
of them inside the thin band S_b: a step taken from a goal belief has reward 0 and ends the
episode (terminal target 0), so the network also learns W_b = 0 *on* S_b (the paper's TPR of "W_b <= 0 on S_b" is only meaningful if goal
beliefs are seen in training).  Bootstrapping inside the goal instead (continuing the episode
with zero rewards) let DQN's max-bias drift Q(goal) upwards to +13 and W_b below zero almost
everywhere.  Time limit 100 steps.

Because the true state is one of two particles, the expectation over the next belief is a
two-point average: `expected_next_exact` computes E{W_b(F(b, u))} exactly, which is what the
table and the tests compare with the Bellman shortcut (r - Q)/gamma.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class TwoParticle:
    """Constants of the two-particle system."""

    half_width: float = 2.0        #: initial particles uniform on [-half_width, half_width]^2
    sensing: float = 1.0           #: sensing region |x| <= sensing
    dt: float = 0.1
    speed: float = 1.0             #: inputs {-speed, 0, speed}
    goal_tol: float = 0.1          #: S_b = {|x1 - x2| <= goal_tol}
    gamma: float = 0.99
    max_steps: int = 100
    goal_start_fraction: float = 0.25  #: training episodes that start inside S_b (teach W_b = 0 there)

    @property
    def actions(self) -> np.ndarray:
        return np.array([[-self.speed], [0.0], [self.speed]])


SPEC = TwoParticle()


def in_goal(X: np.ndarray, spec: TwoParticle = SPEC) -> np.ndarray:
    X = np.asarray(X, float)
    return np.abs(X[..., 0] - X[..., 1]) <= spec.goal_tol


def transition(X: np.ndarray, true_idx: np.ndarray, a: np.ndarray,
               spec: TwoParticle = SPEC) -> np.ndarray:
    """F(b, u, w) for a batch: (B, 2) beliefs, (B,) true particle index, (B,) action index."""
    X = np.asarray(X, float)
    B = X.shape[0]
    u = spec.actions[np.asarray(a, int), 0]
    Xn = X + (u * spec.dt)[:, None]
    inside = np.abs(Xn) <= spec.sensing
    z = inside[np.arange(B), np.asarray(true_idx, int)]
    consistent = inside == z[:, None]
    collapse = consistent.sum(axis=1) == 1
    keep = np.argmax(consistent, axis=1)
    if collapse.any():
        rows = np.nonzero(collapse)[0]
        Xn[rows] = Xn[rows, keep[rows]][:, None]
    return Xn


#: valid ranges of the recorded `TwoParticle` constants: (lo, hi, lo open, hi open)
_SPEC_RANGES = {"half_width": (0.0, None, True, False), "sensing": (0.0, None, True, False),
                "dt": (0.0, None, True, False), "speed": (0.0, None, True, False),
                "goal_tol": (0.0, None, True, False), "gamma": (0.0, 1.0, True, True),
                "max_steps": (1, None, False, False), "goal_start_fraction": (0.0, 1.0, False, False)}


def _spec_from_meta(d, where: str) -> TwoParticle:
    """The `TwoParticle` constants recorded in a checkpoint, each checked (finite, in range)."""
    from ..errors import CheckpointError

    if not isinstance(d, dict) or set(d) - set(_SPEC_RANGES):
        extra = sorted(set(d) - set(_SPEC_RANGES)) if isinstance(d, dict) else d
        raise CheckpointError(f"{where} is damaged: 'two_particle' holds unknown constants {extra!r}")
    for k, v in d.items():
        lo, hi, lo_open, hi_open = _SPEC_RANGES[k]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (v > lo if lo_open else v >= lo) and (hi is None or (v < hi if hi_open else v <= hi))
        if k == "max_steps":
            ok = ok and type(v) is int
        if not ok:
            rng = f"{'(' if lo_open else '['}{lo:g}, {'inf' if hi is None else format(hi, 'g')}" \
                  f"{')' if hi_open or hi is None else ']'}"
            raise CheckpointError(f"{where} is damaged: two_particle.{k} must be a finite number "
                                  f"in {rng}, got {v!r}")
    return TwoParticle(**d)


def sample_beliefs(n: int, rng: np.random.Generator, spec: TwoParticle = SPEC) -> np.ndarray:
    return rng.uniform(-spec.half_width, spec.half_width, (int(n), 2))


class TwoParticleEnv(gym.Env):
    """The two-particle belief MDP (observation: (x1, x2) / half_width, float32)."""

    metadata = {"render_modes": []}

    def __init__(self, spec: TwoParticle = SPEC):
        self.spec = spec
        self.action_space = gym.spaces.Discrete(3)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
        self.X = np.zeros(2)
        self.true_idx = 0
        self.k = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng, spec = self.np_random, self.spec
        X = sample_beliefs(1, rng, spec)[0]
        if rng.random() < spec.goal_start_fraction:       # a belief in the thin band S_b
            X[1] = np.clip(X[0] + rng.uniform(-spec.goal_tol, spec.goal_tol), -spec.half_width,
                           spec.half_width)
        self.X = X
        self.true_idx = int(rng.integers(2))
        self.k = 0
        return self._obs(), {}

    def step(self, action):
        was_goal = bool(in_goal(self.X, self.spec))
        reward = 0.0 if was_goal else -1.0          # absorbing goal set: value 0, no bootstrap
        self.X = transition(self.X[None], np.array([self.true_idx]), np.array([int(action)]), self.spec)[0]
        self.k += 1
        goal = bool(in_goal(self.X, self.spec))
        terminated = was_goal or goal
        truncated = not terminated and self.k >= self.spec.max_steps
        return self._obs(), reward, terminated, truncated, {"localized": goal}

    def _obs(self) -> np.ndarray:
        return (self.X / self.spec.half_width).astype(np.float32)


def training_task(cfg):
    """The `train.TrainingTask` of the analysis: MLP 2x256, no encoder, gamma 0.99."""
    from .network import mlp_arch
    from .train import TrainingTask

    spec = TwoParticle(gamma=cfg.gamma)
    hidden = (256, 256)
    return TrainingTask(
        env="two-particle", make_env=lambda: TwoParticleEnv(spec),
        arch=mlp_arch(2, 3, hidden), policy_kwargs=dict(net_arch=list(hidden)),
        actions=spec.actions, bounds=np.array([[-spec.half_width, spec.half_width]] * 2),
        obs_particles=2, train_particles=2, extra={"two_particle": asdict(spec)})


# --------------------------------------------------------------------------- the learned W_b
class TwoParticleBCLF:
    """Q and W_b = -max Q of a trained two-particle checkpoint, batched."""

    def __init__(self, checkpoint):
        from ..errors import CheckpointError

        where = repr(checkpoint.path)
        if checkpoint.env != "two-particle":
            raise CheckpointError(f"{where} was trained on {checkpoint.env!r}, not 'two-particle'")
        arch = checkpoint.arch
        if arch.get("kind") != "mlp" or arch.get("in_dim") != 2 or arch.get("n_actions") != 3:
            raise CheckpointError(f"{where}: a two-particle BCLF is an MLP from (x1, x2) to 3 "
                                  f"inputs; the checkpoint holds {arch}")
        self.checkpoint = checkpoint
        self.spec = _spec_from_meta(checkpoint.meta.get("two_particle", {}), where)
        self.gamma = float(checkpoint.gamma)

    @classmethod
    def load(cls, path=None) -> "TwoParticleBCLF":
        """Load and validate a two-particle checkpoint (`checkpoint.load_checkpoint`, then the
        recorded `TwoParticle` constants); defects raise `CheckpointError` naming the file."""
        from .checkpoint import default_model_dir, load_checkpoint

        return cls(load_checkpoint(path or default_model_dir() / "two-particle.pt"))

    def q_values(self, X: np.ndarray) -> np.ndarray:
        import torch

        X = np.asarray(X, float).reshape(-1, 2)
        with torch.inference_mode():
            q = self.checkpoint.net(torch.from_numpy((X / self.spec.half_width).astype(np.float32)))
        return q.numpy().astype(float)

    def value(self, X: np.ndarray, goal_zero: bool = False) -> np.ndarray:
        """W_b = -max_u Q; with ``goal_zero`` the absorbing-goal convention W_b = 0 on S_b
        (the value the DQN targets assume: an episode ends in S_b with value 0)."""
        W = -self.q_values(X).max(axis=1)
        if goal_zero:
            W[in_goal(np.asarray(X, float).reshape(-1, 2), self.spec)] = 0.0
        return W

    def reward(self, X: np.ndarray) -> np.ndarray:
        return np.where(in_goal(X, self.spec), 0.0, -1.0)

    def expected_next_bellman(self, X: np.ndarray) -> np.ndarray:
        """(r(b, u) - Q(b, u)) / gamma for every input, (B, 3): the check without propagation."""
        return (self.reward(X)[:, None] - self.q_values(X)) / self.gamma

    def expected_next_exact(self, X: np.ndarray, a: np.ndarray, goal_zero: bool = True) -> np.ndarray:
        """E{W_b(F(b, u))} by enumerating the two equally likely true states, (B,)."""
        X = np.asarray(X, float).reshape(-1, 2)
        a = np.broadcast_to(np.asarray(a, int), (X.shape[0],))
        w = [self.value(transition(X, np.full(X.shape[0], i), a, self.spec), goal_zero) for i in (0, 1)]
        return 0.5 * (w[0] + w[1])

    def expected_next_mc(self, X: np.ndarray, a: np.ndarray, n: int, rng: np.random.Generator,
                         goal_zero: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Monte Carlo mean and standard error of W_b(F(b, u)) over n sampled true states."""
        X = np.asarray(X, float).reshape(-1, 2)
        B = X.shape[0]
        a = np.broadcast_to(np.asarray(a, int), (B,))
        idx = rng.integers(2, size=(int(n), B))
        Xr = np.repeat(X[None], n, axis=0).reshape(-1, 2)
        W = self.value(transition(Xr, idx.ravel(), np.tile(a, n), self.spec), goal_zero).reshape(n, B)
        return W.mean(axis=0), W.std(axis=0, ddof=1) / math.sqrt(n)


# --------------------------------------------------------------------------- Table BCLFConditions
@dataclass(frozen=True)
class BCLFConditions:
    """Table BCLFConditions for a trained two-particle BCLF (fractions over sampled beliefs)."""

    n_samples: int
    n_inside: int                  #: samples in S_b
    tpr_nonpositive_inside: float  #: W_b <= 0 for b in S_b (TPR)
    fpr_nonpositive_outside: float  #: W_b <= 0 for b not in S_b (FPR)
    tpr_positive_outside: float    #: W_b > 0 for b not in S_b (TPR)
    fpr_positive_inside: float     #: W_b > 0 for b in S_b (FPR)
    asymptotic_fraction: float     #: E W_b(b_{k+1}) <= c W_b(b_k), b_k not in S_b, greedy u
    finite_fraction: float         #: Delta W_b <= -min(W_b, eta), b_k not in S_b, greedy u
    asymptotic_fraction_raw: float  #: the same with the raw network also on next beliefs in S_b
    finite_fraction_raw: float
    reach_rate: float              #: greedy closed loop reaches S_b within max_steps
    reach_within_bound: float      #: ... within ceil(W_b(b0) / eta) steps (Thm. FSCLF)
    mean_steps: float              #: mean hitting time of the runs that reach S_b
    W_max: float                   #: max W_b over the samples
    R_max: float                   #: -1
    gamma: float
    c: float                       #: coefficient used for the asymptotic row
    c_min: float                   #: (1/gamma)(1 + R_max / W_max) (Thm. BCLF_value)
    asymptotic_valid: bool         #: W_max < |R_max| / (1 - gamma)
    eta: float
    finite_bound: float            #: (|R_max| - gamma eta) / (1 - gamma) (Thm. FBCLF_value)
    finite_valid: bool             #: W_max < finite_bound and eta <= |R_max|
    bellman_mae: float             #: mean |(r - Q(b,u*))/gamma - E W_b(F(b,u*))| outside S_b
    seed: int

    def rows(self) -> list[tuple[str, str, str]]:
        f = lambda v: f"{v:.3g}"
        return [
            ("W_b(b) <= 0 for b in S_b", f(self.tpr_nonpositive_inside), f(self.fpr_nonpositive_outside)),
            ("W_b(b) > 0 for b not in S_b", f(self.tpr_positive_outside), f(self.fpr_positive_inside)),
            (f"E W_b(b_k+1) <= c W_b(b_k), c = {self.c:.3f}",
             f"{f(self.asymptotic_fraction)} (raw: {f(self.asymptotic_fraction_raw)})", "--"),
            (f"Delta W_b <= -min(W_b, eta), eta = {self.eta:g}",
             f"{f(self.finite_fraction)} (raw: {f(self.finite_fraction_raw)})", "--"),
            ("Reach S_b", f(self.reach_rate), "--"),
            ("Reach S_b within ceil(W_b(b0)/eta)", f(self.reach_within_bound), "--"),
        ]

    def markdown(self) -> str:
        lines = ["| Condition | TPR | FPR |", "|---|---|---|"]
        lines += [f"| {a} | {b} | {c} |" for a, b, c in self.rows()]
        lines.append(f"\nW_max = {self.W_max:.3f}, c_min = {self.c_min:.3f} (valid asymptotic BCLF: "
                     f"{self.asymptotic_valid}); finite-time bound (|R_max| - gamma eta)/(1 - gamma) = "
                     f"{self.finite_bound:.1f} for eta = {self.eta:g} (valid: {self.finite_valid}); "
                     f"{self.n_samples} beliefs ({self.n_inside} in S_b); Bellman MAE {self.bellman_mae:.3f}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return asdict(self)


def bclf_conditions(model=None, *, n: int = 10_000, eta: float = 0.4, c: float | None = None,
                    seed: int = 0, max_steps: int | None = None) -> BCLFConditions:
    """Compute Table BCLFConditions over ``n`` beliefs uniform on [-half_width, half_width]^2.

    Conditions use the greedy ("optimal information-gathering") input and the exact two-point
    expectation of the learned W_b at the next belief, with W_b = 0 on next beliefs in S_b
    (the absorbing-goal convention of Theorem BCLF_value; ``*_raw`` use the network there
    too); ``c`` defaults to c_min of the trained network.  The closed loop runs every sample
    with a random true particle.
    """
    f = model if isinstance(model, TwoParticleBCLF) else TwoParticleBCLF.load(model)
    spec = f.spec
    rng = np.random.default_rng(seed)
    X = sample_beliefs(n, rng, spec)
    Q = f.q_values(X)
    W = -Q.max(axis=1)
    a_star = Q.argmax(axis=1)
    inside = in_goal(X, spec)
    out = ~inside
    R_max, gamma = -1.0, f.gamma
    W_max = float(W.max())
    c_min = (1.0 / gamma) * (1.0 + R_max / W_max) if W_max > 0 else -math.inf
    c_used = float(c_min if c is None else c)
    EW = f.expected_next_exact(X, a_star, goal_zero=True)
    EW_raw = f.expected_next_exact(X, a_star, goal_zero=False)
    bell = f.expected_next_bellman(X)[np.arange(X.shape[0]), a_star]
    asym, asym_raw = EW <= c_used * W, EW_raw <= c_used * W
    fin, fin_raw = EW - W <= -np.minimum(W, eta), EW_raw - W <= -np.minimum(W, eta)

    # closed loop under the greedy policy
    T = int(max_steps or spec.max_steps)
    true_idx = rng.integers(2, size=X.shape[0])
    Xk = X.copy()
    hit = np.where(inside, 0, -1)
    for k in range(1, T + 1):
        active = hit < 0
        if not active.any():
            break
        rows = np.nonzero(active)[0]
        a = f.q_values(Xk[rows]).argmax(axis=1)
        Xk[rows] = transition(Xk[rows], true_idx[rows], a, spec)
        done = in_goal(Xk[rows], spec)
        hit[rows[done]] = k
    reached = hit >= 0
    bound = np.ceil(np.maximum(W, 0.0) / eta)
    frac = lambda m, sel: float(m[sel].mean()) if sel.any() else math.nan
    return BCLFConditions(
        n_samples=int(X.shape[0]), n_inside=int(inside.sum()),
        tpr_nonpositive_inside=frac(W <= 0, inside), fpr_nonpositive_outside=frac(W <= 0, out),
        tpr_positive_outside=frac(W > 0, out), fpr_positive_inside=frac(W > 0, inside),
        asymptotic_fraction=frac(asym, out), finite_fraction=frac(fin, out),
        asymptotic_fraction_raw=frac(asym_raw, out), finite_fraction_raw=frac(fin_raw, out),
        reach_rate=float(reached.mean()), reach_within_bound=float((reached & (hit <= bound)).mean()),
        mean_steps=float(hit[reached].mean()) if reached.any() else math.nan,
        W_max=W_max, R_max=R_max, gamma=gamma, c=c_used, c_min=float(c_min),
        asymptotic_valid=bool(W_max < abs(R_max) / (1 - gamma)), eta=float(eta),
        finite_bound=float((abs(R_max) - gamma * eta) / (1 - gamma)),
        finite_valid=bool(eta <= abs(R_max) and W_max < (abs(R_max) - gamma * eta) / (1 - gamma)),
        bellman_mae=frac(np.abs(bell - EW), out), seed=int(seed))


def plot_bclf(path, model=None, *, resolution: int = 241) -> Path:
    """Fig. BCLF: W_b over the (x1, x2) plane, its sub-zero level set (orange) and S_b (red)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = model if isinstance(model, TwoParticleBCLF) else TwoParticleBCLF.load(model)
    L = f.spec.half_width
    g = np.linspace(-L, L, int(resolution))
    X1, X2 = np.meshgrid(g, g)
    W = f.value(np.column_stack([X1.ravel(), X2.ravel()])).reshape(X1.shape)
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    im = ax.imshow(W, origin="lower", extent=(-L, L, -L, L), cmap="viridis", aspect="equal")
    fig.colorbar(im, ax=ax, label=r"$W_b(b)$")
    tol = f.spec.goal_tol
    ax.fill_between(g, g - tol, g + tol, color="red", alpha=0.6, lw=0, label=r"$\mathcal{S}_b$")
    ax.contourf(X1, X2, W, levels=[-1e9, 0.0], colors=["orange"], alpha=0.9)
    ax.contour(X1, X2, W, levels=[0.0], colors=["orange"], linewidths=1.0)
    ax.plot([], [], color="orange", lw=4, label=r"$W_b \leq 0$")
    ax.set_xlabel(r"$x^{(1)}$")
    ax.set_ylabel(r"$x^{(2)}$")
    ax.set_title(f"learned BCLF, two particles (W_max = {W.max():.2f})")
    ax.legend(loc="upper left", fontsize=8)
    from ..io import atomic_path

    path = Path(path)
    fig.tight_layout()
    with atomic_path(path) as tmp:          # temp name keeps the suffix: same format
        fig.savefig(tmp, dpi=130)
    plt.close(fig)
    return path


def analyze(model=None, *, plot: str | None = None, json_path: str | None = None,
            n: int = 10_000, eta: float = 0.4, c: float | None = None, seed: int = 0) -> BCLFConditions:
    """What ``beliefcert analyze two-particle`` runs: the table, optionally the figure / JSON.

    Checked before the work (`InvalidParameterError`): ``n`` >= 1 sampled beliefs whose
    memory fits (`beliefcert.resources.TWO_PARTICLE_SAMPLE_BYTES` each); ``eta`` > 0 (Def.
    FTBCLF); ``c`` in (0, 1) or None (Def. BCLF); ``seed`` in [0, 2**63 - 1]; ``plot`` a
    writable file in a format matplotlib writes, ``json_path`` a writable file."""
    from .. import resources, validate
    from ..io import check_output_path, plot_formats

    n = validate.count("samples", n)
    eta = validate.real("eta", eta, lo=0.0, lo_open=True)
    if c is not None:
        c = validate.real("c", c, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    seed = validate.seed(seed)
    if plot:
        check_output_path(plot, what="plot", suffixes=plot_formats())
    if json_path:
        check_output_path(json_path, what="json_path")
    resources.require_memory(n * resources.TWO_PARTICLE_SAMPLE_BYTES,
                             f"the two-particle analysis of {n:,} samples", hint="use fewer samples")
    f = TwoParticleBCLF.load(model)
    res = bclf_conditions(f, n=n, eta=eta, c=c, seed=seed)
    if plot:
        plot_bclf(plot, f)
    if json_path:
        from ..io import atomic_write_text

        atomic_write_text(json_path, json.dumps(res.to_dict(), indent=2))
    return res
