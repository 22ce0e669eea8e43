"""Mutation-killing tests for control/reference.py (docs/mutation.md): both reference laws on
states where every term matters, the saturation on both sides, and the refusal of a problem
with neither structure."""
import numpy as np
import pytest

import beliefcert as bc
from beliefcert.control.reference import reference_input
from beliefcert.errors import InvalidParameterError


def test_pd_law_of_a_double_integrator():
    p = bc.make("space")                                   # n = 4 = 2m: position, velocity
    g = np.asarray(p.goal_center, float)
    mean = np.array([g[0] - 1.0, g[1] + 0.5, 0.02, -0.03])
    u = reference_input(p, mean)
    want = p.kp * (g - mean[:2]) - p.kd * mean[2:]
    assert np.all(np.abs(want) < p.u_high)                 # inside the box: no saturation
    assert u == pytest.approx(want)


def test_proportional_law_and_saturation_on_both_sides():
    p = bc.make("lightdark")                               # u = -gain * mean, |u| <= 10
    assert reference_input(p, [3.0]) == pytest.approx([-3.0])
    assert reference_input(p, [30.0]) == pytest.approx([-10.0])
    assert reference_input(p, [-30.0]) == pytest.approx([10.0])
    s = bc.make("space")
    far = reference_input(s, [100.0, -100.0, 0.0, 0.0])
    assert far == pytest.approx([s.u_low[0], s.u_high[1]])


def test_no_law_for_other_structures():
    class Odd:
        name, n, m, goal_center, u_low, u_high, loc_dims = "odd", 3, 2, np.zeros(2), -np.ones(2), np.ones(2), (0, 1)

    with pytest.raises(InvalidParameterError, match=r"^odd: no reference law for n=3, m=2 \(needs n == m or n == 2m\)$"):
        reference_input(Odd(), np.zeros(3))
