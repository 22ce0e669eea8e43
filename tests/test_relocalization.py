"""The relocalisation margin on Lightdark (issue 10 item 7).

Without a margin, a localised Lightdark belief whose 99 % radius wanders a few centimetres
above eps in the dark (on the way to the goal, or while the mean settles) restarts
information gathering: the robot drives back to the light and the episode times out.  The
problem's ``ig_hysteresis`` keeps the reference in charge until the radius exceeds the goal
radius.  The starts below are two such formerly failing episodes of the tuning seed 6000
(`beliefcert.evaluate.episode_seeds(6000, 100)`; no reported seed), replayed with the filter
they were found with (the plain bootstrap filter, ``roughening = 0``: roughening, added later,
changes the belief's random stream, so the same seeds are other episodes under it).
"""
import numpy as np
import pytest

import beliefcert as bc
from beliefcert.control import lyapunov as ly
from beliefcert.control import registry


def test_lightdark_reference_keeps_control_while_the_ball_can_fit_the_goal():
    """After localisation the constraint stays off for every R_eps at which an eps_hat-ball
    could still lie in the goal (eps_hat < goal radius), and returns beyond the margin."""
    p = bc.make("lightdark")
    gate = registry.make("ours", p).ig.gate
    assert gate.margin == p.ig_hysteresis
    fits = p.goal_radius - p.eps                      # eps_hat = eps + R_eps < goal radius
    gate.reset()
    assert gate.constrained(0.05)                     # not yet localised: gather
    assert not gate.constrained(-0.01)                # localised
    for R in np.linspace(0.0, fits, 12)[1:-1]:
        assert not gate.constrained(float(R)), R      # still the reference
    assert gate.constrained(p.ig_hysteresis + 0.01)   # lost: gather again
    # ref+bclf and sc share the problem's margin
    assert registry.make("ref+bclf", p).ig.gate.margin == p.ig_hysteresis
    assert registry.make("sc", p).ig.gate.margin == p.ig_hysteresis


def _after_first_localisation(tr):
    R = np.asarray(tr.R_eps)
    k = int(np.argmax(R <= 0))
    assert R[k] <= 0, "the episode never localised"
    return tr.mode[k + 1:]


@pytest.mark.parametrize("seed", [1482802389, 2415803082])
def test_formerly_failing_lightdark_start_stays_with_the_reference(seed):
    p = bc.make("lightdark", roughening=0.0)
    tr = bc.simulate(p, "ours", seed=seed)
    after = _after_first_localisation(tr)
    # localised once, the robot follows the reference to the goal and never turns back
    assert after and set(after) == {"ref"}
    assert tr.metrics.success and tr.metrics.reached and tr.metrics.avoided
    # the same start under the per-step rule (margin 0) is the failure this guards against:
    # information gathering restarts after the localisation and the goal is not reached
    tr0 = bc.simulate(p, "ours", seed=seed, controller_options={"relocalize": 0.0})
    assert set(_after_first_localisation(tr0)) - {"ref"}
    assert not tr0.metrics.success
