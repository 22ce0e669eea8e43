"""The evaluation's guards: lazily spawned seeds (bit-identical to SeedSequence.spawn),
streamed chunks in episode order, resource estimates and the worker cap."""
import importlib
import tracemalloc
import warnings

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import resources

EV = importlib.import_module("beliefcert.evaluate")     # (bc.evaluate is the function)

#: `beliefcert evaluate --env lightdark --controller ref --episodes 5` (seed 0) as computed
#: by the code before issue 12 (commit d85cffe): the guards must not change valid results
BEFORE = [
    (3757552657, False, True, 5.174378974198509, 3.38),
    (673228719, True, True, 6.603864420788895, 0.0),
    (3241444873, True, True, 5.80733158154648, 2.44),
    (3685993406, False, True, 7.887554508849513, 2.12),
    (1216546553, True, True, 5.6187837982414095, 0.6),
]


def _spawned(seed: int, k: int) -> list[int]:
    """The definition the README documents: children of SeedSequence(seed).spawn(K)."""
    return [int(c.generate_state(1, dtype=np.uint32)[0])
            for c in np.random.SeedSequence(seed).spawn(k)]


@pytest.mark.parametrize("seed, k", [(0, 1), (0, 37), (11, 6), (2**32 + 5, 20), (2**63 - 1, 9)])
def test_lazy_episode_seeds_equal_spawned_children(seed, k):
    ref = _spawned(seed, k)
    assert bc.episode_seeds(seed, k) == ref
    assert list(EV.iter_episode_seeds(seed, k)) == ref
    assert [EV.episode_seed(seed, i) for i in range(k)] == ref
    assert list(EV.iter_episode_seeds(seed, k, start=k // 2)) == ref[k // 2:]
    assert len(set(ref)) == k                      # distinct streams


def test_seed_iterator_is_lazy_for_any_count():
    tracemalloc.start()
    it = EV.iter_episode_seeds(3, 10**15)
    first = [next(it) for _ in range(3)]
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert first == _spawned(3, 3) and peak < 1e6


def test_valid_results_are_unchanged_by_the_guards():
    # (roughening off: the numbers predate it; Lightdark declares it since issue 10 item 7)
    res = bc.evaluate("lightdark", "ref", episodes=5, seed=0, env_overrides={"roughening": 0.0})
    got = [(e.seed, e.reached, e.avoided, e.path_length, e.t_goal) for e in res.per_episode]
    assert [g[:3] for g in got] == [b[:3] for b in BEFORE]
    assert [g[3] for g in got] == pytest.approx([b[3] for b in BEFORE], rel=1e-12)
    assert [g[4] for g in got] == pytest.approx([b[4] for b in BEFORE], abs=1e-12)


def test_streamed_chunks_come_back_in_episode_order():
    """40 episodes in 2 workers: chunks of 2, at most 4 queued; the result must be the
    in-process evaluation, episode by episode."""
    kw = dict(episodes=40, seed=5, env_overrides={"horizon": 0.3})
    one = bc.evaluate("lightdark", "ref", workers=1, **kw)
    two = bc.evaluate("lightdark", "ref", workers=2, **kw)
    assert [e.seed for e in two.per_episode] == _spawned(5, 40)
    assert two.to_json()["per_episode"] == one.to_json()["per_episode"]


@pytest.mark.parametrize("kw, field", [
    ({"episodes": 0}, "episodes"), ({"episodes": 2.5}, "episodes"), ({"episodes": "many"}, "episodes"),
    ({"workers": 0}, "workers"), ({"workers": -2}, "workers"), ({"n_particles": 0}, "n_particles"),
    ({"options": ["eta"]}, "options"), ({"env_overrides": "horizon=1"}, "env_overrides"),
    ({"env_overrides": {"name": "x"}}, "cannot be overridden"),
])
def test_evaluate_refuses_bad_arguments(kw, field):
    with pytest.raises(bc.InvalidParameterError, match=field):
        bc.evaluate("lightdark", "ref", **{"episodes": 2, **kw})


def test_evaluate_refuses_what_is_neither_a_name_nor_a_problem():
    # a problem object is accepted since issue 9 (tests/test_entry_points.py)
    with pytest.raises(bc.InvalidParameterError, match="env must be"):
        bc.evaluate(object(), "ref", episodes=1)
    with pytest.raises(bc.InvalidParameterError, match="controller must be"):
        bc.evaluate("lightdark", None, episodes=1)


# ------------------------------------------------------------ worker cap
def test_worker_count_caps_at_episodes_silently_and_at_cores_with_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resources.worker_count(5, 2, cores=4) == 2          # more than episodes: silent
        assert resources.worker_count(16, 100, cores=4) == 16      # exactly 4 per core: fine
    with pytest.warns(resources.WorkerCountWarning, match="workers=17 capped at 16"):
        assert resources.worker_count(17, 100, cores=4) == 16
    with pytest.warns(resources.WorkerCountWarning, match="capped at 2"):
        assert resources.worker_count(1000, 2, cores=1) == 2
    assert resources.worker_count(1, 10**9, cores=1) == 1


# ------------------------------------------------------------ memory estimates
def test_particle_estimate_grows_with_particles_dimension_and_filter():
    a = resources.particle_bytes(1000, 1, filtered=False)
    assert a == 1000 * 8 * resources.STATE_ARRAYS
    assert resources.particle_bytes(2000, 1, filtered=False) == 2 * a
    assert resources.particle_bytes(1000, 4, filtered=False) == 4 * a
    assert resources.particle_bytes(1000, 2, filtered=True) == (
        1000 * (8 * 2 * resources.STATE_ARRAYS + 8 * 4 * resources.FILTER_ARRAYS))


def test_episode_estimate_counts_the_path_and_the_snapshots():
    p = bc.make("lightdark")                                     # horizon 10, dt, meas 0.2
    base = resources.episode_bytes(p, 1000, filtered=False)
    longer = resources.episode_bytes(bc.make("lightdark", horizon=20.0), 1000, filtered=False)
    assert longer > base
    snaps = resources.episode_bytes(p, 1000, filtered=False, record_particles=300)
    records = round(p.horizon / p.meas_period) + 1
    assert snaps - base == records * 300 * p.n * 8
    # at most N particles are recorded, however many are asked for
    assert resources.episode_bytes(p, 1000, filtered=False, record_particles=10**9) == \
        resources.episode_bytes(p, 1000, filtered=False, record_particles=1000)


@pytest.mark.parametrize("env, controller, filtered", [
    ("lightdark", "ref", False), ("antenna", "ref+bcbf", True), ("bumper", "ref", False)])
def test_particle_estimate_bounds_the_measured_peak(env, controller, filtered):
    """The documented factors are upper bounds of tracemalloc's peak on a real episode."""
    p = bc.make(env, horizon=0.3)
    bc.simulate(p, controller, n_particles=1000)                  # warm-up: imports, numba
    peaks = {}
    for n in (2000, 12000):
        tracemalloc.start()
        bc.simulate(p, controller, n_particles=n)
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    per_particle = (peaks[12000] - peaks[2000]) / 10000
    bound = resources.particle_bytes(1, p.n, filtered=filtered)
    assert 0 < per_particle <= bound
    assert per_particle > bound / 16              # and not a uselessly loose bound


def test_evaluation_guard_counts_results_and_running_episodes():
    p = bc.make("lightdark")
    one = resources.check_evaluation(p, 10, 1, available=10**12)
    assert resources.check_evaluation(p, 20, 1, available=10**12) - one == 10 * resources.RESULT_BYTES
    two = resources.check_evaluation(p, 10, 2, available=10**12)
    assert two - one == resources.episode_bytes(p, filtered=False) + 2 * resources.WORKER_BYTES
    with pytest.raises(bc.InvalidParameterError, match=r"10,000,000 episodes .* needs about"):
        resources.check_evaluation(p, 10**7, 1, available=10**9)


def test_evaluate_refuses_before_any_episode_when_memory_is_short(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 10**6)

    def boom(*a, **k):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(EV, "_run_episode", boom)
    with pytest.raises(bc.InvalidParameterError, match="available"):
        bc.evaluate("lightdark", "ref", episodes=1000)


def test_require_memory_message_and_unknown_memory():
    with pytest.raises(bc.InvalidParameterError,
                       match=r"x needs about 2\.00 GB of memory, but only 1\.00 GB is available; try less"):
        resources.require_memory(2 * 10**9, "x", hint="try less", available=10**9)
    resources.require_memory(10**9, "x", available=10**9)           # exactly enough: fine


def test_available_memory_reads_the_machine():
    avail = resources.available_memory()
    if avail is None:
        pytest.skip("no memory information on this platform")
    total = None
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal:"):
                total = int(line.split()[1]) * 1024
    except OSError:
        pass
    assert 0 < avail and (total is None or avail <= total)
