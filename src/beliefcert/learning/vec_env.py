"""B belief MDPs stepped together: the batched BCLF training environment (a SB3 `VecEnv`).

`BatchedBeliefEnv(problem, B)` holds B independent episodes of the belief MDP of `BeliefEnv`
(Eq. discretebeliefdyn, reward ``-1 - R_eps(b)``, Eq. reward) and steps them together:

* the B true states and the B x N particles are stacked into one array, so the problem's
  vectorised motion (``drift`` / ``input_matrix`` / ``constrain``, or its compiled
  ``fused_step``) is called **once per fine step for all beliefs** (``fused_step`` takes one
  input: once per distinct input among the B beliefs);
* at a measurement instant every measuring episode draws its own measurement of its own true
  state and its likelihood over its own particles (``measure`` and ``log_likelihood`` take one
  measurement each, so these are B calls of O(N) numpy; a problem that declares the batched
  fast paths ``measure_batch`` / ``log_likelihood_batch``, `problem.MeasureBatch` and
  `problem.LogLikelihoodBatch`, as Antenna does, is called once for all of them), then one compiled pass
  checks and shifts all log-likelihoods by their maxima, the weights of all
  beliefs are exponentiated together and **resampled in one compiled kernel** (systematic,
  per belief, one uniform offset each) that also gathers the particles (then, where the
  problem declares ``roughening``, each resampled belief is roughened with its own generator,
  as `ParticleBelief.update` does);
* ``R_eps(b)`` (the conformal localisation radius minus eps, Lemma 1) is evaluated once per
  IG decision for all beliefs in one pass, with the numbers of the library's own
  `conformal.localization_radius` (`BatchedBeliefEnv._uncertainties`), and the observations
  (each belief's subset drawn from its own generator) are gathered and normalised in one
  compiled pass.

It works for any problem of the contract (`beliefcert.problem.ReachAvoidProblem`): nothing
here reads a problem's name or a shipped class.

**Independent streams per training seed.**  After ``seed(seed)`` sub-environment ``i`` is
reset with ``sub_env_seeds(seed, B)[i]``, the ``i``-th child of
``np.random.SeedSequence(seed)`` (the rule of `beliefcert.evaluate.episode_seeds`), not with
SB3's ``seed + i``: under ``seed + i`` the training seeds s and s + 1 share B - 1 of their B
episode streams (s + 1 .. s + B - 1), so two "independent" training runs see mostly the same
episodes; children of different SeedSequences share none.

**Same transitions as B single environments.**  Each sub-environment ``i`` keeps its own
numpy Generator (seeded from its reset seed as gymnasium seeds ``BeliefEnv``) and draws, in
the order a single `BeliefEnv` does, its true state's and its particles' normals, its
measurement noise, its resampling offset and its observation subset.  The stacked
computation is row-wise, so the batched environment gives exactly (bit for bit) the
observations, rewards, dones and infos of ``DummyVecEnv`` over B `BeliefEnv` reset with the
same seeds (``sub_env_seeds``), auto-resets included (``tests/test_vec_env.py`` checks this
on shipped problems and on problems defined in the test, with and without the batched
measurement fast paths; where a problem declares those, bit for bit holds as far as they give
the per-row numbers exactly, which `check_problem` checks to `problem.FAST_TOL` and Antenna's
do exactly: elementwise numpy on the stacked arrays).

VecEnv semantics (as SB3's ``DummyVecEnv``): ``step`` returns ``(obs, rewards, dones,
infos)`` with float32 rewards; a finished episode (terminated in ``{R_eps <= 0}`` or truncated
at the horizon) is reset at once, its last observation is in ``infos[i]["terminal_observation"]``
and ``infos[i]["TimeLimit.truncated"]`` says whether it was cut by the time limit.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from ..belief import PLUS_INF, measurement_dim, wrong_dz
from ..conformal import conformal_rank, localization_radius
from ..errors import InvalidParameterError, NonFiniteError, require_finite
from ..normals import standard_normal
from ..particle_stats import _scores, compiled_dims
from ..problem import fast_path, per_particle
from ..resampling import _systematic_kernel, roughen
from ..spec import roughening
from .. import validate
from .belief_env import DEFAULT_OBS_PARTICLES, BeliefEnv, bclf_reward


@numba.njit(cache=True, nogil=True)
def _resample_batch(X, W, u0, active, out):
    """Systematic resampling of every active belief ``b`` (rows of W (B, N), offset u0[b])
    and the gather of its particles X[b] (N, n) into out[b].  The indices come from
    `beliefcert.resampling`'s own kernel, per row, so they are those of
    `beliefcert.resampling.systematic`; indices first, then the copy, is about 2x faster
    here than copying inside the scan (B = 16, N = 1000, n = 2: 68 vs 137 us)."""
    B, N = W.shape
    n = X.shape[2]
    idx = np.empty(N, dtype=np.int64)
    for b in range(B):
        if not active[b]:
            continue
        _systematic_kernel(W[b], u0[b], idx)
        for i in range(N):
            j = idx[i]
            for d in range(n):
                out[b, i, d] = X[b, j, d]


@numba.njit(cache=True, nogil=True)
def _shift_by_max(LL, rows, nan_row, lmax):
    """For each belief ``b`` in ``rows``: ``lmax[b] = max(LL[b])`` and ``LL[b] -= lmax[b]``
    (as ``ll - ll.max()``: a maximum and one subtraction per entry, so the same numbers), unless
    the row holds a NaN (then ``nan_row[b]`` and the row is left); a row whose maximum is -inf
    is left as it is (the update is skipped).  One pass instead of ``isnan(ll).any()``,
    ``ll.max()`` and ``ll - lmax`` per belief (three numpy calls of a few us each)."""
    N = LL.shape[1]
    for k in range(rows.shape[0]):
        b = rows[k]
        m = -np.inf
        bad = False
        for i in range(N):
            v = LL[b, i]
            if v != v:
                bad = True
                break
            if v > m:
                m = v
        nan_row[b] = bad
        lmax[b] = m
        if bad or m == -np.inf:
            continue
        for i in range(N):
            LL[b, i] = LL[b, i] - m


@numba.njit(cache=True, nogil=True)
def _batch_scores(X, dims, mean, out):
    """`particle_stats._scores` (the localisation scores of Lemma 1's radius) of every belief
    ``b`` of X (B, N, n) about its mean ``mean[b]``, into out[b]: the same arithmetic."""
    for b in range(X.shape[0]):
        _scores(X[b], dims, mean[b], out[b])


@numba.njit(cache=True, nogil=True)
def _gather_normalise(X, idx, scale, shift, out):
    """out[b, j] = float32(X[b, idx[b, j]]) * scale + shift in float32: `Normaliser` applied
    to each belief's observation subset (`network._affine_f32`'s arithmetic)."""
    B, k = idx.shape
    n = X.shape[2]
    for b in range(B):
        for j in range(k):
            i = idx[b, j]
            for d in range(n):
                out[b, j, d] = np.float32(X[b, i, d]) * scale[d] + shift[d]


def sub_env_seeds(seed: int, n_envs: int) -> list[int]:
    """The reset seeds of the ``n_envs`` sub-environments of a batched run seeded ``seed``:
    the first ``n_envs`` children of ``np.random.SeedSequence(seed)`` as integers
    (`beliefcert.evaluate.episode_seeds`), so different training seeds give unrelated
    episode streams (SB3's ``seed + i`` makes seeds s and s + 1 share all but one)."""
    from ..evaluate import episode_seeds
    return episode_seeds(seed, n_envs)


class _ParticleView:
    __slots__ = ("X",)

    def __init__(self, X):
        self.X = X


class SubEnvView:
    """What a guide (`learning.guides`) sees of sub-environment ``i``: the problem, the
    belief's particles (``belief.X``), the action set and the decision period (never the true
    state), as on a `BeliefEnv`."""

    def __init__(self, venv: "BatchedBeliefEnv", i: int):
        self.problem = venv.problem
        self.actions = venv.actions
        self.k_step = venv.k_step
        self.n_particles = venv.n_particles
        self.belief = _ParticleView(venv.X[i]) if venv.started else None


class BatchedBeliefEnv(VecEnv):
    """B episodes of the belief MDP of ``problem`` stepped together (see the module doc).

    The arguments are those of `BeliefEnv` plus ``n_envs`` (B >= 1)."""

    metadata = {"render_modes": []}

    def __init__(self, problem, n_envs: int, *, n_particles: int | None = None,
                 obs_particles: int = DEFAULT_OBS_PARTICLES, max_steps: int | None = None):
        B = validate.count("n_envs", n_envs, hi=4096)
        probe = BeliefEnv(problem, n_particles=n_particles, obs_particles=obs_particles,
                          max_steps=max_steps)          # checks the sizes, derives the rates
        self.problem = problem
        self.n_particles = N = probe.n_particles
        self.obs_particles = probe.obs_particles
        self.actions = probe.actions
        self.k_step, self.k_meas, self.max_steps = probe.k_step, probe.k_meas, probe.max_steps
        self.normalise = probe.normalise
        self.render_mode = None
        n = int(problem.n)
        self.n, self.q = n, int(np.asarray(problem.sigma).shape[1])
        self.dt = float(problem.dt)
        super().__init__(B, probe.observation_space, probe.action_space)
        self.rngs: list[np.random.Generator | None] = [None] * B
        # the stacked state: rows [0, B) are the true states, rows B + i N ... the particles of i
        self.S = np.zeros((B + B * N, n))
        # the standard normals of one fine step, episode by episode: row 0 of Z[i] for its true
        # state, rows 1.. for its particles (one generator call each, `_fine_step`)
        self.Z = np.empty((B, N + 1, self.q))
        self.k = np.zeros(B, dtype=np.int64)
        self.fine = np.zeros(B, dtype=np.int64)
        self.R = np.full(B, math.inf)
        self.n_updates = np.zeros(B, dtype=np.int64)
        self.n_recoveries = np.zeros(B, dtype=np.int64)
        self.started = False
        self._actions = np.zeros(B, dtype=np.int64)
        self._fused = fast_path(problem, "fused_step")
        self._measure_batch = fast_path(problem, "measure_batch")
        self._ll_batch = fast_path(problem, "log_likelihood_batch")
        self.dz = measurement_dim(problem)
        self.roughening = roughening(problem)        # the belief filter's (`ParticleBelief`)
        G = problem.G
        self._effects = None if G is None else np.stack(
            [np.asarray(G @ u, dtype=float) for u in self.actions])     # g u per action
        self.buf_obs = np.zeros((B, *self.observation_space.shape), dtype=np.float32)
        self.reset_infos = [{} for _ in range(B)]
        self._dims = compiled_dims(problem.loc_dims, n) if n >= 2 else None   # None: belief by belief

    # ------------------------------------------------------------------ views
    @property
    def x(self) -> np.ndarray:
        """The B true states, (B, n) (a view)."""
        return self.S[:self.num_envs]

    @property
    def X(self) -> np.ndarray:
        """The B beliefs' particles, (B, N, n) (a view)."""
        B, N = self.num_envs, self.n_particles
        return self.S[B:].reshape(B, N, self.n)

    def view(self, i: int) -> SubEnvView:
        return SubEnvView(self, int(i))

    # ------------------------------------------------------------------ VecEnv API
    def seed(self, seed: int | None = None) -> list[int]:
        """Set the seeds of the next `reset`: sub-environment ``i`` gets
        ``sub_env_seeds(seed, B)[i]`` (a child of ``SeedSequence(seed)``) instead of SB3's
        ``seed + i``, with which training seeds s and s + 1 would share B - 1 of their B
        episode streams.  ``seed`` None: a random one, as SB3 does.  Returns the seeds."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._seeds = sub_env_seeds(seed, self.num_envs)
        return list(self._seeds)

    def reset(self):
        for i in range(self.num_envs):
            seed = self._seeds[i]
            if seed is not None or self.rngs[i] is None:
                self.rngs[i], _ = seeding.np_random(seed)
            self._reset_one(i)
        self.started = True
        self._reset_seeds()
        self._reset_options()
        return self.buf_obs.copy()

    def step_async(self, actions) -> None:
        a = np.asarray(actions).reshape(-1)
        if a.shape[0] != self.num_envs:
            raise InvalidParameterError(f"expected {self.num_envs} actions, got {a.shape[0]}")
        self._actions = a.astype(np.int64)

    def step_wait(self):
        if not self.started:
            raise RuntimeError("call reset() before step()")
        B = self.num_envs
        acts = self._actions
        if acts.min() < 0 or acts.max() >= len(self.actions):
            raise InvalidParameterError(f"actions must lie in [0, {len(self.actions)}), got {acts}")
        # bclf_reward of every belief: -1 - R_eps in float64, then float32 (as DummyVecEnv)
        rewards = (-1.0 - self.R).astype(np.float32)
        N = self.n_particles
        effect = None
        if self._effects is not None:     # g u of every row: the episode's vector G u
            e = self._effects[acts]
            effect = np.concatenate([e, np.repeat(e, N, axis=0)])
        for _ in range(self.k_step):
            self._fine_step(acts, effect)
        self.k += 1
        self.R[:] = self._uncertainties()
        terminated = self.R <= 0.0
        truncated = ~terminated & (self.k >= self.max_steps)
        dones = terminated | truncated
        obs = self._observe_all()
        infos = []
        for i in range(B):
            # plain floats and bools, and a terminal observation of its own: nothing in an
            # info is shared with the environment (the copy SB3's DummyVecEnv makes)
            info = {"R_eps": float(self.R[i]), "localized": bool(self.R[i] <= 0.0),
                    "TimeLimit.truncated": bool(truncated[i])}
            if dones[i]:
                info["terminal_observation"] = obs[i].copy()
            infos.append(info)
        live = ~dones
        self.buf_obs[live] = obs[live]
        for i in np.flatnonzero(dones):
            self._reset_one(int(i))
        return self.buf_obs.copy(), rewards, dones.copy(), infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name, value, indices=None):
        raise AttributeError(f"{type(self).__name__} shares its attributes between its "
                             f"sub-environments; set {attr_name!r} on the object itself")

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise AttributeError(f"{type(self).__name__} has no per-environment methods "
                             f"({method_name!r})")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._indices(indices)]

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    # ------------------------------------------------------------------ the dynamics
    def _reset_one(self, i: int) -> None:
        """A new episode in sub-environment i, drawn from its generator as `BeliefEnv.reset`."""
        p, N, n = self.problem, self.n_particles, self.n
        rng = self.rngs[i]
        x = np.asarray(p.initial_state(rng), dtype=float)
        X = np.array(p.sample_initial(N, rng), dtype=float, order="C")
        if x.shape != (n,) or X.shape != (N, n):
            raise InvalidParameterError(
                f"{p.name}: initial_state / sample_initial gave shapes {x.shape} / {X.shape}, "
                f"expected ({n},) / ({N}, {n})")
        require_finite("particles", X)
        self.S[i] = x
        self.X[i] = X
        self.k[i] = 0
        self.fine[i] = 0
        self.n_updates[i] = 0
        self.n_recoveries[i] = 0
        self.R[i] = self._uncertainty(i)
        self.buf_obs[i] = self._observe(i)
        self.reset_infos[i] = {"R_eps": float(self.R[i]), "localized": bool(self.R[i] <= 0.0)}

    def _uncertainty(self, i: int) -> float:
        p = self.problem
        return localization_radius(self.X[i], p.delta_l, p.loc_dims, strict=False) - p.eps

    def _uncertainties(self) -> np.ndarray:
        """R_eps of every belief, (B,): ``_uncertainty(i)`` for each i, in one pass where
        `conformal.localization_radius` takes its compiled path for every belief (a float64
        belief, 2 or 3 integer ``loc_dims``, all particles finite; else belief by belief).

        The same numbers: each belief's mean is numpy's own pairwise sum of each strided
        column (a reduction along the particle axis of the stacked (B, N) column view runs
        the same inner loop over the same N entries as the one-belief column), its scores
        are `particle_stats._scores`, and the conformal quantile is an order statistic, which
        any selection returns exactly (``np.partition`` along the particle axis)."""
        p, B, N = self.problem, self.num_envs, self.n_particles
        X = self.X
        dims = self._dims
        if dims is None or not np.isfinite(X).all():
            return np.array([self._uncertainty(i) for i in range(B)])
        r = conformal_rank(N, p.delta_l)
        if r > N:
            return np.full(B, math.inf - p.eps)
        mean = np.empty((B, dims.shape[0]))
        for j, c in enumerate(dims.tolist()):
            np.add.reduce(X[:, :, c], axis=1, out=mean[:, j])
        mean /= N
        scores = np.empty((B, N))
        _batch_scores(X, dims, mean, scores)
        return np.partition(scores, r - 1, axis=1)[:, r - 1] - p.eps

    def _observe(self, i: int) -> np.ndarray:
        X = self.X[i]
        if self.obs_particles < X.shape[0]:
            X = X[self.rngs[i].choice(X.shape[0], self.obs_particles, replace=False)]
        return self.normalise(X)

    def _observe_all(self) -> np.ndarray:
        """The observations of all B beliefs, (B, obs_particles, n) float32: ``_observe(i)``
        for each i (each subset drawn from its own generator), gathered and normalised in one
        compiled pass (`_gather_normalise`: `Normaliser`'s float32 arithmetic)."""
        B, N, k = self.num_envs, self.n_particles, self.obs_particles
        nm = self.normalise
        if k >= N:
            idx = np.broadcast_to(np.arange(N), (B, N))
        else:
            idx = np.empty((B, k), dtype=np.int64)
            for i, rng in enumerate(self.rngs):
                idx[i] = rng.choice(N, k, replace=False)
        out = np.empty((B, k, self.n), dtype=np.float32)
        _gather_normalise(self.X, np.ascontiguousarray(idx), nm.scale, nm.shift, out)
        return out

    def _fine_step(self, acts: np.ndarray, effect) -> None:
        """One fine step of every episode: the noise of each from its own generator (true
        state first, then its particles, as `ClosedLoop.step`), one stacked Euler-Maruyama
        step, then the measurement updates that fall due."""
        p, B, N = self.problem, self.num_envs, self.n_particles
        Z = self.Z
        for i, rng in enumerate(self.rngs):
            # one call for the true state's q normals and then its particles' N x q: the same
            # numbers as the two calls of `ClosedLoop.step` (a Generator fills in order and
            # keeps nothing between calls); 16 instead of 32 calls per fine step, each drawn
            # by `beliefcert.normals` (numpy's numbers, about 2.5x faster)
            standard_normal(rng, out=Z[i])
        dt = self.dt
        if self._fused is not None:
            self.S = self._fused_groups(acts, dt)
        else:
            S = self.S
            if effect is None:                   # g(x) u, state-dependent: per input group
                row_act = np.concatenate([acts, np.repeat(acts, N)])
                Gm = p.input_matrix(S)
                effect = np.empty_like(S)
                for a in np.unique(acts):
                    rows = np.flatnonzero(row_act == a)
                    effect[rows] = np.einsum("nij,j->ni", Gm[rows], self.actions[a])
            noise = self._noise(Z, dt)
            # X + (f + g u) dt + noise, then the walls: `problem.generic_step`'s arithmetic in
            # its order (in place: the same roundings), on all rows at once
            step = p.drift(S) + effect
            step *= dt
            same = step.shape == S.shape and step.dtype == S.dtype
            Xn = np.add(S, step, out=step) if same else S + step
            Xn += noise
            self.S = np.ascontiguousarray(p.constrain(Xn), dtype=float)
        self.fine += 1
        due = (self.fine % self.k_meas) == 0
        if due.any():
            self._measure(due)

    def _noise(self, Z: np.ndarray, dt: float) -> np.ndarray:
        """``Z (sqrt(dt) sigma)^T`` in the stacked row order as `problem.generic_step` computes
        it: the true state's row alone (a (1, q) product, as for ``x[None]``), each belief's N
        rows as one product.  Two stacked matmuls over the views ``Z[:, :1]`` and ``Z[:, 1:]``
        (B (1, q) and B (N, q) matrices, each with rows of q contiguous numbers as on its own):
        numpy's matmul loops over the stack and multiplies each matrix as the 2-D product of
        that matrix alone (the same BLAS call on the same operands), so these are the
        per-episode products."""
        B, N, n = self.num_envs, self.n_particles, self.n
        M = self.problem.sigma.T * math.sqrt(dt)
        out = np.empty((B + B * N, n))
        np.matmul(Z[:, :1], M, out=out[:B].reshape(B, 1, n))
        np.matmul(Z[:, 1:], M, out=out[B:].reshape(B, N, n))
        return out

    def _fused_groups(self, acts: np.ndarray, dt: float) -> np.ndarray:
        """The problem's ``fused_step`` (one input per call) on the stacked rows of all the
        episodes that hold the same input: one call per distinct input."""
        B, N = self.num_envs, self.n_particles
        S = self.S
        Z = np.concatenate([self.Z[:, 0], self.Z[:, 1:].reshape(B * N, -1)])   # S's row order
        out = np.empty_like(S)
        for a in np.unique(acts):
            envs = np.flatnonzero(acts == a)
            rows = np.concatenate([envs, (B + envs[:, None] * N + np.arange(N)).ravel()])
            res = self._fused(np.ascontiguousarray(S[rows]), self.actions[a].copy(), dt,
                              np.ascontiguousarray(Z[rows]))
            out[rows] = res
        return out

    def _measurements(self, rows: np.ndarray) -> np.ndarray:
        """One measurement of the true state of each episode in ``rows``, (len(rows), dz),
        each from its own generator: the problem's ``measure_batch`` where it declares one
        (`problem.MeasureBatch`, the numbers of the one-row calls), else one ``measure`` call
        per episode, as `ParticleBelief.update`'s caller draws it."""
        p, x, dz = self.problem, self.x, self.dz
        if self._measure_batch is not None:
            Zm = np.asarray(self._measure_batch(x[rows], [self.rngs[i] for i in rows]),
                            dtype=float)
            if Zm.shape != (rows.shape[0], dz):
                raise InvalidParameterError(
                    f"{p.name}.measure_batch must return ({rows.shape[0]}, {dz}) measurements "
                    f"for {rows.shape[0]} state(s) ({p.name} measures dz = {dz}), got {Zm.shape}")
        else:
            Zm = np.empty((rows.shape[0], dz))
            for k, i in enumerate(rows.tolist()):
                z = np.asarray(p.measure(x[i][None], self.rngs[i])[0], dtype=float).ravel()
                if z.shape[0] != dz:
                    raise wrong_dz(p, dz, z.shape[0])
                Zm[k] = z
        if not np.isfinite(Zm).all():
            require_finite("measurement z", Zm[~np.isfinite(Zm).all(axis=1)][0])
        return Zm

    def _measure(self, due: np.ndarray) -> None:
        """Measurement updates of the episodes in ``due``: each measures its true state and
        weighs its particles (its own generator, as `ParticleBelief.update`), then one
        compiled pass takes each log-likelihood's maximum and subtracts it (`_shift_by_max`),
        the resampling offsets are drawn, and one compiled systematic resampling of all of
        them follows.  Each generator is drawn in `ParticleBelief.update`'s order (the
        measurement, then the offset, then the roughening); the generators are independent,
        so drawing all measurements before the offsets changes no number.  A problem's
        ``measure_batch`` / ``log_likelihood_batch`` (`problem.MeasureBatch`,
        `problem.LogLikelihoodBatch`) replace the per-episode calls: on Antenna (B = 16,
        N = 1000) 0.45 instead of 0.68 ms of CPU per measurement instant (December 2026)."""
        p, B, N = self.problem, self.num_envs, self.n_particles
        X = self.X
        rows = np.flatnonzero(due)
        Zm = self._measurements(rows)
        slow = []                            # log-likelihoods not float64 (N,): numpy's path
        LL = None
        if self._ll_batch is not None:
            every = rows.shape[0] == B
            L = self._ll_batch(Zm, X if every else X[rows])
            if type(L) is np.ndarray and L.dtype == np.float64 and L.shape == (rows.shape[0], N):
                if every:                    # all beliefs measured: the problem's fresh array
                    LL = L if L.flags.owndata and L.flags.writeable else L.copy()
                else:
                    LL = np.full((B, N), -math.inf)
                    LL[rows] = L
        if LL is None:
            LL = np.full((B, N), -math.inf)
            for k, i in enumerate(rows.tolist()):
                ll = p.log_likelihood(Zm[k], X[i])
                if type(ll) is np.ndarray and ll.dtype == np.float64 and ll.shape == (N,):
                    LL[i] = ll
                else:
                    slow.append((i, per_particle(p, "log_likelihood", ll, (N,))))
        nan_row = np.zeros(B, dtype=np.bool_)
        lmax = np.full(B, -math.inf)
        fast = rows if not slow else np.setdiff1d(rows, [i for i, _ in slow])
        _shift_by_max(LL, fast.astype(np.int64), nan_row, lmax)
        for i, ll in slow:                   # `ParticleBelief.update`'s numpy expressions
            if np.isnan(ll).any():
                nan_row[i] = True
                continue
            m = float(ll.max())              # a Python float, as there (NEP 50: a float32
            lmax[i] = m                      # likelihood minus m stays float32 arithmetic)
            if m != -math.inf:
                LL[i] = ll - m
        if nan_row.any():
            raise NonFiniteError(f"{p.name}.log_likelihood returned NaN")
        if (lmax == math.inf).any():
            raise NonFiniteError(PLUS_INF.format(p.name))
        active = np.zeros(B, dtype=np.bool_)
        u0 = np.zeros(B)
        for i in rows:
            self.n_updates[i] += 1
            if lmax[i] == -math.inf:         # an impossible measurement: skipped (belief.py)
                self.n_recoveries[i] += 1
                continue
            active[i] = True
            u0[i] = self.rngs[i].random()
        if active.any():
            W = np.exp(LL, out=LL)
            out = self.S.copy()              # the new state (inactive beliefs: unchanged)
            _resample_batch(X, W, u0, active, out[B:].reshape(B, N, self.n))
            self.S = out
            if self.roughening > 0.0:            # as `ParticleBelief.update`: jitter, then walls
                Xo = self.X
                for i in np.flatnonzero(active):
                    Xo[i] = p.constrain(roughen(Xo[i], self.roughening, self.rngs[i]))
