"""One closed-loop step (issue 9, item 5): `simulate` and `BeliefEnv` both advance the true state
and the belief through `beliefcert.closed_loop.ClosedLoop`, the same draws in the same order."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from beliefcert import make, simulate
from beliefcert.belief import ParticleBelief
from beliefcert.closed_loop import ClosedLoop, hold_state
from beliefcert.learning.belief_env import BeliefEnv
from beliefcert.problem import em_step
from beliefcert.sim import episode_streams


@pytest.mark.parametrize("env", ["lightdark", "bumper"])
def test_simulate_is_the_closed_loop_step_with_the_inputs_it_applied(env):
    """Replaying the inputs `simulate` recorded through `ClosedLoop` from the episode's streams
    gives its true states and beliefs exactly (the reference holds u over each sensor period:
    ig_period = meas_period on both)."""
    p = make(env, horizon=2.0)
    assert p.ig_period == p.meas_period
    traj = simulate(p, "ref", seed=7)
    r_true, r_meas, r_belief, _ = episode_streams(7)
    x0 = p.initial_state(r_true)
    belief = ParticleBelief.initial(p, r_belief, None, track_history=False)
    loop = ClosedLoop(p, x0, belief, r_true, r_meas)
    k = round(p.meas_period / p.dt)
    assert len(traj.t) > 3
    for j in range(1, len(traj.t)):
        assert loop.hold(traj.u[j], k) == 1                 # one measurement per period
        assert np.array_equal(loop.x, traj.true_state[j])
        assert np.array_equal(belief.mean, traj.mean[j])
    assert np.array_equal(loop.x, traj.x_fine[-1])


def test_belief_env_step_is_the_closed_loop_step():
    p = make("antenna")                    # 50 Hz sensor: 10 measurements per BCLF step
    env = BeliefEnv(p, n_particles=300, obs_particles=64)
    env.reset(seed=3)
    for action in (1, 4, 0):
        # the belief holds the environment's generator: copy both together (shared identity)
        belief, rng = copy.deepcopy((env.belief, env.np_random))
        x, fine = env.x.copy(), env.fine
        env.step(action)
        loop = ClosedLoop(p, x, belief, rng, rng, fine=fine)
        assert loop.hold(p.ig_actions[action], env.k_step) == env.k_step // env.k_meas
        assert np.array_equal(env.x, loop.x) and env.fine == loop.fine
        assert np.array_equal(env.belief.X, belief.X)


def test_closed_loop_measures_on_the_sensor_clock_across_holds():
    p = make("lightdark")                  # dt 0.02, measurements every 10 fine steps
    rng = np.random.default_rng(0)
    b = ParticleBelief.initial(p, np.random.default_rng(1), 200, track_history=False)
    loop = ClosedLoop(p, np.zeros(1), b, rng, rng)
    got = [loop.step(np.ones(1)) is not None for _ in range(7)]
    assert got == [False] * 7
    assert loop.hold(np.ones(1), 6) == 1                     # the 10th fine step measures
    assert loop.fine == 13 and b.n_updates == 1
    assert loop.hold(np.ones(1), 20) == 2 and b.n_updates == 3


def test_hold_state_is_repeated_em_steps():
    p = make("bumper")                     # walls: constrain after every fine step
    X = p.sample_initial(50, np.random.default_rng(0))
    u = p.u_high.copy()
    a = hold_state(p, X, u, 5, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    b = X
    for _ in range(5):
        b = em_step(p, b, u, p.dt, rng)
    assert np.array_equal(a, b) and not np.array_equal(a, X)
