"""`ControlStack.reference`: a user's own reference law replaces the goal-seeking one."""
import numpy as np
import pytest

import beliefcert as bc
from beliefcert.control.types import ControlStack
from beliefcert.errors import InvalidParameterError


def _start(problem):
    return np.array([1.0, 1.5])          # Bumper: clear of walls, notch and obstacle


def test_the_stack_reference_drives_the_robot_not_the_goal_law():
    p = bc.make("bumper", horizon=1.0)
    east = ControlStack(name="east", reference=lambda problem, mean, t: np.array([0.5, 0.0]))
    tr = bc.simulate(p, east, seed=3, initial_state=_start(p))
    dx, dy = tr.x_fine[-1] - tr.x_fine[0]
    assert abs(dx - 0.5) < 0.15 and abs(dy) < 0.15
    # the default law heads for the goal centre (3.5, 2.55): north-east, faster
    tr0 = bc.simulate(p, "ref", seed=3, initial_state=_start(p))
    assert tr0.x_fine[-1, 1] - tr0.x_fine[0, 1] > 0.5


def test_the_reference_gets_the_time_of_each_ig_update():
    p = bc.make("bumper", horizon=1.0)
    seen = []

    def law(problem, mean, t):
        seen.append(t)
        return np.zeros(2)

    bc.simulate(p, ControlStack(name="still", reference=law), seed=0, initial_state=_start(p))
    np.testing.assert_allclose(seen, np.arange(5) * p.ig_period, atol=1e-12)


def test_a_reference_output_beyond_the_input_box_is_saturated():
    p = bc.make("bumper", horizon=0.4)
    fast = ControlStack(name="fast", reference=lambda problem, mean, t: np.array([5.0, -5.0]))
    tr = bc.simulate(p, fast, seed=0, initial_state=_start(p))
    np.testing.assert_allclose(tr.u[1:], np.tile([1.0, -1.0], (len(tr.u) - 1, 1)))


@pytest.mark.parametrize("bad", [np.zeros(3), np.array([np.nan, 0.0]), "east"])
def test_a_reference_returning_a_wrong_input_is_named(bad):
    p = bc.make("bumper", horizon=0.4)
    stack = ControlStack(name="broken", reference=lambda problem, mean, t: bad)
    with pytest.raises(InvalidParameterError, match="reference law of 'broken'"):
        bc.simulate(p, stack, seed=0, initial_state=_start(p))
