"""The batched belief environment (`learning.vec_env.BatchedBeliefEnv`): the same transitions,
bit for bit, as B single `BeliefEnv`s in SB3's DummyVecEnv with the same seeds."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.errors import InvalidParameterError
from beliefcert.learning.belief_env import BeliefEnv
from beliefcert.evaluate import episode_seeds
from beliefcert.learning.vec_env import BatchedBeliefEnv, sub_env_seeds


def _a(*v):
    return np.array(v, dtype=float)


@dataclass(frozen=True, eq=False)
class Skid:
    """A problem only this test knows: 3 states (x, y, heading) with 2 noise channels, a
    state-dependent input matrix (no constant G), a drift, walls (clipping), a 2-entry
    measurement (noisy range + a switch that the likelihood takes for perfect but that flips
    w.p. 0.05, so impossible measurements happen and the update is skipped), measurements every 2 fine steps and decisions every 3."""

    name: str = "skid-test"
    n: int = 3
    m: int = 2
    dt: float = 0.05
    meas_period: float = 0.1
    ig_period: float = 0.15
    horizon: float = 1.5
    n_particles: int = 120
    eps: float = 0.35
    delta_l: float = 0.05
    delta_a_bar: float = 0.05
    ref_gain: float = 1.0
    u_low: np.ndarray = field(default_factory=lambda: _a(-1.0, -1.0))
    u_high: np.ndarray = field(default_factory=lambda: _a(1.0, 1.0))
    sigma: np.ndarray = field(default_factory=lambda: np.array([[0.05, 0.0], [0.0, 0.05], [0.02, 0.02]]))
    G: None = None
    bounds: np.ndarray = field(default_factory=lambda: np.array([[-2.0, 2.0], [-2.0, 2.0], [-4.0, 4.0]]))
    loc_dims: tuple = (0, 1)
    goal_center: np.ndarray = field(default_factory=lambda: _a(1.0, 0.0, 0.0))
    ig_actions: np.ndarray = field(default_factory=lambda: np.array(
        [[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1]], dtype=float))

    def drift(self, X):
        return np.column_stack([-0.1 * X[:, 0], 0.2 * np.sin(X[:, 2]), -0.3 * X[:, 2]])

    def input_matrix(self, X):
        g = np.zeros((X.shape[0], 3, 2))
        g[:, 0, 0] = np.cos(0.3 * X[:, 2])
        g[:, 1, 0] = np.sin(0.3 * X[:, 2])
        g[:, 1, 1] = 1.0
        g[:, 2, 1] = 0.5 + 0.1 * X[:, 0] ** 2
        return g

    def _range(self, X):
        return np.hypot(X[:, 0] - 0.5, X[:, 1] + 0.5)

    def measure(self, X, rng):
        r = self._range(X)
        flip = rng.random(X.shape[0]) < 0.05      # the likelihood below ignores the flips
        return np.column_stack([r + (0.05 + 0.3 * r) * rng.standard_normal(X.shape[0]),
                                ((X[:, 0] > 0.0) ^ flip).astype(float)])

    def log_likelihood(self, z, X):
        r = self._range(X)
        s = 0.05 + 0.3 * r
        ok = (X[:, 0] > 0.0) == (z[1] > 0.5)
        return np.where(ok, -0.5 * ((z[0] - r) / s) ** 2 - np.log(s), -np.inf)

    def barrier(self, X):
        return 1.5 - np.abs(X[:, 1])

    def barrier_grad(self, X):
        g = np.zeros_like(X)
        g[:, 1] = -np.sign(X[:, 1])
        return g

    def barrier_hess(self, X):
        return np.zeros((X.shape[0], 3, 3))

    def in_unsafe(self, X):
        return np.abs(X[:, 1]) > 1.5

    def goal_margin(self, X):
        return 0.5 - np.linalg.norm(X[:, :2] - self.goal_center[:2], axis=1)

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def constrain(self, X):
        return np.clip(X, [-2.0, -2.0, -4.0], [2.0, 2.0, 4.0])

    def sample_initial(self, N, rng):
        return np.column_stack([rng.uniform(-1.0, 1.0, N), rng.uniform(-1.0, 1.0, N),
                                rng.normal(0.0, 0.5, N)])

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]


def _pair(problem, B, seed, **kw):
    """DummyVecEnv over B `BeliefEnv`s reset with `sub_env_seeds` and the batched env seeded
    ``seed`` (SB3's own ``DummyVecEnv.seed`` would give them ``seed + i``)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    ref = DummyVecEnv([lambda: BeliefEnv(problem, **kw) for _ in range(B)])
    vec = BatchedBeliefEnv(problem, B, **kw)
    ref._seeds = sub_env_seeds(seed, B)         # what DummyVecEnv.reset passes to env i
    assert vec.seed(seed) == ref._seeds
    return ref, vec


def _same_infos(a: list, b: list) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if set(x) != set(y):
            return False
        for k in x:
            if isinstance(x[k], np.ndarray):
                if not (x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k])):
                    return False
            elif not (x[k] == y[k] or (isinstance(x[k], float) and math.isnan(x[k]) and math.isnan(y[k]))):
                return False
    return True


def _compare(problem, B, seed, steps, **kw):
    """Step both with the same random actions; every output bit-identical. Returns counts of
    episode ends (terminations, truncations) and skipped (impossible) measurements."""
    ref, vec = _pair(problem, B, seed, **kw)
    o1, o2 = ref.reset(), vec.reset()
    assert o1.dtype == o2.dtype == np.float32 and np.array_equal(o1, o2)
    assert _same_infos(ref.reset_infos, vec.reset_infos)
    rng = np.random.default_rng(seed + 99)
    terms = truncs = recov = 0
    for t in range(steps):
        a = rng.integers(0, len(problem.ig_actions), B)
        o1, r1, d1, i1 = ref.step(a)
        o2, r2, d2, i2 = vec.step(a)
        assert np.array_equal(o1, o2), f"observations differ at step {t}"
        assert r1.dtype == r2.dtype and np.array_equal(r1, r2), f"rewards differ at step {t}"
        assert np.array_equal(d1, d2), f"dones differ at step {t}"
        assert _same_infos(i1, i2), f"infos differ at step {t}: {i1} vs {i2}"
        for j in range(B):       # the hidden state too: true state and particles
            e = ref.envs[j]
            assert np.array_equal(e.x, vec.x[j]) and np.array_equal(e.belief.X, vec.X[j])
            assert e.k == vec.k[j] and e.fine == vec.fine[j]
            assert e.belief.n_updates == vec.n_updates[j]
            assert e.belief.n_recoveries == vec.n_recoveries[j]
            recov += e.belief.n_recoveries > 0
        terms += sum(bool(d) and not i["TimeLimit.truncated"] for d, i in zip(d1, i1))
        truncs += sum(bool(i["TimeLimit.truncated"]) for i in i1)
    return terms, truncs, recov


def test_same_transitions_as_single_envs_on_a_problem_of_the_test():
    # state-dependent input matrix, drift, walls, dz = 2 with impossible measurements,
    # measurement instants that differ between the episodes (k_step = 3, k_meas = 2)
    terms, truncs, recov = _compare(Skid(), 5, 7, 300, obs_particles=40)
    assert terms > 0 and truncs > 0 and recov > 0     # resets of both kinds, skipped updates


@pytest.mark.parametrize("name,B,kw", [("bumper", 4, {}), ("antenna", 3, {"n_particles": 300}),
                                       ("lightdark", 3, {"n_particles": 300})])   # roughening
def test_same_transitions_as_single_envs_on_shipped_problems(name, B, kw):
    terms, truncs, _ = _compare(bc.make(name), B, 3, 120, **kw)
    assert terms + truncs > 0                           # auto-resets were compared


@dataclass(frozen=True, eq=False)
class SkidBatched(Skid):
    """Skid with the batched measurement fast paths (`problem.MeasureBatch`,
    `problem.LogLikelihoodBatch`) in stacked numpy.  Its episodes measure at different fine
    steps (k_meas = 2, per-episode counters), so the batched env hands it all its beliefs at
    some steps and a subset at others; impossible measurements give rows of -inf."""

    name: str = "skid-batched-test"

    def measure_batch(self, X, rngs):
        return np.stack([self.measure(X[b:b + 1], g)[0] for b, g in enumerate(rngs)])

    def log_likelihood_batch(self, Z, X):
        r = np.hypot(X[..., 0] - 0.5, X[..., 1] + 0.5)
        s = 0.05 + 0.3 * r
        ok = (X[..., 0] > 0.0) == (Z[:, 1:2] > 0.5)
        return np.where(ok, -0.5 * ((Z[:, :1] - r) / s) ** 2 - np.log(s), -np.inf)


def test_same_transitions_with_batched_measurement_fast_paths(monkeypatch):
    rows = []
    batch = SkidBatched.log_likelihood_batch

    def recording(self, Z, X):
        rows.append(X.shape[0])
        return batch(self, Z, X)

    monkeypatch.setattr(SkidBatched, "log_likelihood_batch", recording)
    B = 5
    terms, truncs, recov = _compare(SkidBatched(), B, 7, 200, obs_particles=40)
    assert terms > 0 and truncs > 0 and recov > 0
    assert B in rows and any(r < B for r in rows)       # all beliefs, and a subset of them


def test_a_batched_measurement_of_the_wrong_shape_is_refused():
    @dataclass(frozen=True, eq=False)
    class Short(SkidBatched):
        def measure_batch(self, X, rngs):
            return super().measure_batch(X, rngs)[:, :1]

    vec = BatchedBeliefEnv(Short(), 2, obs_particles=40)
    vec.seed(0)
    vec.reset()
    with pytest.raises(InvalidParameterError, match=r"measure_batch must return \(2, 2\)"):
        vec.step(np.zeros(2, dtype=int))


def test_same_transitions_with_a_fused_step():
    # the space platform declares a compiled fused_step (one input per call: grouped by input)
    p = bc.make("space", horizon=3.0)
    _compare(p, 3, 1, 40, n_particles=200)


def test_sub_environments_are_independent_streams():
    p = Skid()
    vec = BatchedBeliefEnv(p, 3, obs_particles=40)
    vec.seed(0)
    vec.reset()
    # sub-env i is reset with child i of SeedSequence(0): distinct beliefs
    assert not np.array_equal(vec.X[0], vec.X[1])
    single = BeliefEnv(p, obs_particles=40)
    single.reset(seed=episode_seeds(0, 3)[2])
    assert np.array_equal(single.belief.X, vec.X[2])


def test_neighbouring_training_seeds_share_no_episode_stream():
    """Training seeds 21 and 22 with 16 environments: no sub-environment of one starts from a
    seed, an initial belief or a true state of the other (SB3's ``seed + i`` shared 15 of 16:
    env i + 1 of seed 21 was env i of seed 22)."""
    p = Skid()
    runs = {}
    for s in (21, 22):
        vec = BatchedBeliefEnv(p, 16, obs_particles=40)
        seeds = vec.seed(s)
        vec.reset()
        runs[s] = (seeds, vec.x.copy(), vec.X.copy())
    (sa, xa, Xa), (sb, xb, Xb) = runs[21], runs[22]
    assert len(set(sa) | set(sb)) == 32
    assert len({tuple(r) for r in np.concatenate([xa, xb])}) == 32
    assert not any(np.array_equal(Xa[i], Xb[j]) for i in range(16) for j in range(16))
    # the streams are the children of SeedSequence(seed), as for evaluation episodes
    assert sa == episode_seeds(21, 16) and sub_env_seeds(21, 4) == sa[:4]


def test_bad_arguments():
    p = Skid()
    with pytest.raises(InvalidParameterError):
        BatchedBeliefEnv(p, 0, obs_particles=40)
    with pytest.raises(InvalidParameterError):
        BatchedBeliefEnv(p, 2, obs_particles=10_000)
    vec = BatchedBeliefEnv(p, 2, obs_particles=40)
    with pytest.raises(RuntimeError):
        vec.step(np.zeros(2, dtype=int))
    vec.reset()
    with pytest.raises(InvalidParameterError):
        vec.step(np.array([0, 99]))
    with pytest.raises(InvalidParameterError):
        vec.step(np.array([0, 0, 0]))


@pytest.mark.parametrize("train_freq,gradient_steps", [(4, 1), (1, 1), (4, 3), (6, 1), (3, 2)])
@pytest.mark.parametrize("B", [1, 2, 3, 4, 16, 7])
def test_vec_schedule_keeps_the_updates_per_transition(train_freq, gradient_steps, B):
    from fractions import Fraction

    from beliefcert.learning.train import vec_schedule

    tf, gs = vec_schedule(train_freq, gradient_steps, B)
    assert tf >= 1 and gs >= 1
    assert Fraction(gs, tf * B) == Fraction(gradient_steps, train_freq)
    # the shortest such rollout: one vector step fewer cannot hold a whole number of updates
    assert all((t * B * gradient_steps) % train_freq for t in range(1, tf))


def test_batched_training_does_the_single_env_number_of_updates(tmp_path):
    """antenna/bumper's 1 update per 4 transitions: 16 envs do 4 updates per vector step, so
    a batched run of T transitions does the updates of a single-env run of T transitions."""
    from beliefcert.learning import resume_state
    from beliefcert.learning.train import train

    kw = dict(steps=320, learning_starts=64, train_particles=100, obs_particles=8,
              head_hidden=(8,), enc_hidden=(4,), latent=2, buffer_size=400, batch_size=8,
              eval_every=0, log_every=0, progress=False, env_overrides={"dt": 0.1})
    n = {}
    for B in (1, 16):
        train("lightdark", out=tmp_path / f"b{B}.pt", work_dir=tmp_path / f"w{B}", n_envs=B, **kw)
        s = resume_state.read(tmp_path / f"w{B}").meta["sb3"]
        n[B] = (s["num_timesteps"], s["n_updates"])
    assert n[1] == n[16] == (320, (320 - 64) // 4)


def test_batched_training_refuses_the_two_particle_system(tmp_path):
    from beliefcert.learning.train import train

    with pytest.raises(InvalidParameterError, match="n_envs"):
        train("two-particle", steps=10, n_envs=2, out=tmp_path / "t.pt",
              work_dir=tmp_path / "w", progress=False)


def test_the_vec_guide_asks_about_each_sub_environment_in_turn():
    from beliefcert.learning.guides import VecGuidedDiscrete, range_descent

    p = bc.make("antenna")
    vec = BatchedBeliefEnv(p, 3, n_particles=200)
    vec.seed(4)
    vec.reset()
    seen = []

    def guide(view):
        seen.append(next(i for i in range(3) if view.belief.X is not None
                         and np.array_equal(view.belief.X, vec.X[i])))
        return range_descent(view)

    space = VecGuidedDiscrete(9, vec, guide, prob=1.0, seed=0)
    acts = [int(space.sample()) for _ in range(6)]
    assert seen == [0, 1, 2, 0, 1, 2]
    # what the guide answers for sub-env i is what it answers for a BeliefEnv in its state
    for i in range(3):
        single = BeliefEnv(p, n_particles=200)
        single.reset(seed=sub_env_seeds(4, 3)[i])
        assert acts[i] == acts[i + 3] == range_descent(single)
    state = space.state_dict()
    space.sample()
    space.load_state_dict(state)
    assert space._next == 0


@dataclass(frozen=True, eq=False)
class Skid32(Skid):
    """Skid whose log-likelihood is float32: ``ll - ll.max()`` is then float32 arithmetic,
    which the batched update must keep (it takes numpy's path for such a likelihood)."""

    name: str = "skid32-test"

    def log_likelihood(self, z, X):
        return super().log_likelihood(z, X).astype(np.float32)


def test_same_transitions_with_a_float32_likelihood():
    terms, truncs, recov = _compare(Skid32(), 3, 5, 120, obs_particles=40)
    assert terms + truncs > 0 and recov > 0


@dataclass(frozen=True, eq=False)
class NaNLik(Skid):
    name: str = "nanlik-test"

    def log_likelihood(self, z, X):
        ll = super().log_likelihood(z, X)
        ll[3] = np.nan
        return ll


def test_a_nan_likelihood_is_refused():
    from beliefcert.errors import NonFiniteError

    vec = BatchedBeliefEnv(NaNLik(), 2, obs_particles=40)
    vec.seed(0)
    vec.reset()
    with pytest.raises(NonFiniteError, match="log_likelihood returned NaN"):
        vec.step(np.zeros(2, dtype=int))


@pytest.mark.parametrize("N,n,dims", [(1000, 2, (0, 1)), (37, 3, (0, 2)), (257, 4, (1, 2, 3)),
                                      (9000, 3, (2, 0)), (20_000, 2, (-1, 0))])
def test_batched_radii_are_the_per_belief_radii_bit_for_bit(N, n, dims):
    """`_uncertainties` (one pass over all beliefs) against `conformal.localization_radius`
    belief by belief, on beliefs with spread, duplicated particles and offsets large enough
    that a different summation of the mean changes its last bits; above numpy's buffer size
    (8192) too.  With a non-finite particle it answers belief by belief (inf or the error)."""
    from beliefcert.conformal import localization_radius
    from beliefcert.errors import NonFiniteError
    from beliefcert.particle_stats import compiled_dims

    rng = np.random.default_rng(N + n)
    B = 5
    p = bc.make("antenna")
    vec = BatchedBeliefEnv(p, B, n_particles=1000)
    # a stand-in state of the asked size (the radius reads only X, loc_dims, delta_l, eps)
    vec.n_particles, vec.n = N, n
    vec._dims = compiled_dims(dims, n)
    vec.S = np.empty((B + B * N, n))
    vec.X[:] = 1e3 + rng.normal(size=(B, N, n)) * np.array([1e-3, 1.0, 5.0, 0.1])[:n]
    vec.X[2, : N // 2] = vec.X[2, 0]                  # many copies, as after resampling

    class _P:
        delta_l, eps, loc_dims = p.delta_l, p.eps, dims
    vec.problem = _P()
    want = np.array([localization_radius(vec.X[i], p.delta_l, dims, strict=False) - p.eps
                     for i in range(B)])
    got = vec._uncertainties()
    assert got.dtype == np.float64 and got.tobytes() == want.tobytes()
    vec.X[1, 7, 0] = np.nan
    with pytest.raises(NonFiniteError):
        vec._uncertainties()


def test_infos_share_no_memory_with_the_environment():
    """SB3 keeps infos (terminal observations) beyond the step: an info must not alias the
    environment's buffers or the returned observations."""
    vec = BatchedBeliefEnv(Skid(), 4, obs_particles=40)
    vec.seed(3)
    vec.reset()
    rng = np.random.default_rng(0)
    seen = 0
    for _ in range(40):
        obs, _, dones, infos = vec.step(rng.integers(0, 6, 4))
        for i in np.flatnonzero(dones):
            t = infos[i]["terminal_observation"]
            assert t.dtype == np.float32 and t.shape == obs.shape[1:]
            assert not np.shares_memory(t, obs) and not np.shares_memory(t, vec.buf_obs)
            assert not any(np.shares_memory(t, infos[j]["terminal_observation"])
                           for j in np.flatnonzero(dones) if j != i)
            seen += 1
    assert seen > 0


@pytest.mark.parametrize("problem", [Skid(), Skid32()], ids=["float64", "float32"])
def test_resampling_weights_are_the_belief_filters(problem, monkeypatch):
    """The weights handed to the resampling kernel are, row by row, ``exp(ll - ll.max())``
    for the likelihoods the problem returned in that step: the shift with a Python-float
    maximum (float32 arithmetic for a float32 likelihood, as `ParticleBelief.update`), the
    exponential in float64 (the batched weights are one float64 array; `ParticleBelief`
    exponentiates a float32 likelihood in float32, which no shipped problem returns)."""
    from beliefcert.learning import vec_env as V

    calls, seen = [], []
    lik = type(problem).log_likelihood

    def recording_lik(self, z, X):
        ll = lik(self, z, X)
        calls.append(ll.copy())
        return ll

    def recording_resample(X, W, u0, active, out):
        seen.append((W.copy(), active.copy()))
        return resample(X, W, u0, active, out)

    resample = V._resample_batch
    monkeypatch.setattr(type(problem), "log_likelihood", recording_lik)
    monkeypatch.setattr(V, "_resample_batch", recording_resample)
    vec = BatchedBeliefEnv(problem, 3, obs_particles=40)
    vec.seed(2)
    vec.reset()
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(30):
        calls.clear()
        seen.clear()
        vec.step(rng.integers(0, 6, 3))
        # per fine step: the measuring envs in order, then one resampling call
        k = 0
        for W, active in seen:
            for b in np.flatnonzero(active):
                while not np.isfinite(calls[k]).any():
                    k += 1                      # an impossible measurement: no weights
                ll = calls[k]
                want = np.exp((ll - float(ll.max())).astype(np.float64))
                assert W[b].tobytes() == want.tobytes()
                k += 1
                checked += 1
    assert checked > 50
