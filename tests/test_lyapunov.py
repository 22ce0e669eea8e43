"""BCLF controllers: decrease conditions, minimum deviation (Eq. LyapControl), SC, conflict monitor."""
import math

import numpy as np
import pytest

pytest.importorskip("torch")

import beliefcert as bc
from beliefcert.control import lyapunov as ly
from beliefcert.control import registry
from beliefcert.errors import InvalidParameterError


# ------------------------------------------------------------------ pure pieces
def test_expected_next_value_is_the_bellman_identity():
    Q = np.array([-10.0, -12.0, -20.0])
    E = ly.expected_next_value(Q, r=-2.0, gamma=0.99)
    assert np.allclose(E, (-2.0 - Q) / 0.99)
    # for the greedy input: E = (r + W) / gamma with W = -max Q
    assert E[0] == pytest.approx((-2.0 + 10.0) / 0.99)


def test_decrease_conditions_follow_the_definitions():
    E = np.array([4.0, 9.0, 9.6, 11.0])
    W = 10.0
    assert ly.decrease_satisfied(E, W, condition="asymptotic", c=0.95).tolist() == [True, True, False, False]
    # finite time: E - W <= -min(W, eta)
    assert ly.decrease_satisfied(E, W, condition="finite", eta=0.5).tolist() == [True, True, False, False]
    assert ly.decrease_satisfied(E, W, condition="finite", eta=2.0).tolist() == [True, False, False, False]
    # small W: the bound is -W itself
    assert ly.decrease_satisfied(np.array([0.0, 0.1]), 0.3, condition="finite", eta=1.0).tolist() == [True, False]
    with pytest.raises(InvalidParameterError):
        ly.decrease_satisfied(E, W, condition="sometimes")


ACTIONS = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def test_min_deviation_returns_u_ref_when_it_satisfies_the_condition():
    E = np.zeros(5)
    u_ref = np.array([0.8, 0.1])                      # nearest input: east
    ok = np.array([False, True, False, False, False])
    u, mode = ly.min_deviation(ACTIONS, ok, u_ref, E)
    assert mode == "ig-ref" and np.array_equal(u, u_ref)


def test_min_deviation_picks_the_closest_admissible_input_then_descent():
    E = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    u_ref = np.array([0.8, 0.1])
    ok = np.array([False, False, True, True, False])   # north or west
    u, mode = ly.min_deviation(ACTIONS, ok, u_ref, E)
    assert mode == "ig" and np.array_equal(u, [0.0, 1.0])
    u, mode = ly.min_deviation(ACTIONS, np.zeros(5, bool), u_ref, E)
    assert mode == "descent" and np.array_equal(u, [0.0, -1.0])   # argmin E{W(F(b,u))}


# ------------------------------------------------------------------ controllers on a fake BCLF
class FakeBCLF:
    """Q values scripted per call; R_eps read from the fake belief."""

    def __init__(self, Qs, gamma=0.99):
        self.Qs, self.actions, self.gamma, self.i = list(Qs), ACTIONS, gamma, 0
        self.rng = None

    def evaluate(self, belief):
        Q = np.asarray(self.Qs[min(self.i, len(self.Qs) - 1)], float)
        self.i += 1
        R = belief.R
        r = -1.0 - R
        return ly.BCLFEval(Q=Q, W=-Q.max(), R_eps=R, r=r,
                           expected_next=ly.expected_next_value(Q, r, self.gamma))


class FakeBelief:
    def __init__(self, R):
        self.R = R


def test_controller_uses_u_ref_when_localised_and_min_deviation_otherwise():
    Q = [-5.0, -9.0, -5.5, -30.0, -30.0]          # greedy: stay; north nearly as good
    ctrl = ly.BCLFController(FakeBCLF([Q]), condition="finite", eta=0.4, conflict_time=0)
    u_ref = np.array([0.9, 0.0])
    d = ctrl.act(FakeBelief(-0.01), u_ref, 0.0)
    assert d.mode == "ref" and np.array_equal(d.u, u_ref) and d.value == 5.0
    d = ctrl.act(FakeBelief(0.2), u_ref, 0.0)      # r = -1.2; east: E = (-1.2 + 9)/0.99 = 7.9 > 5 - 0.4
    assert d.mode == "ig" and np.array_equal(d.u, [0.0, 0.0])   # stay and north admissible; stay closer
    d = ctrl.act(FakeBelief(0.2), np.array([0.1, 0.9]), 0.0)
    assert d.mode == "ig-ref" and np.array_equal(d.u, [0.1, 0.9])


def test_conflict_monitor_switches_to_max_decrease_after_stagnation():
    Q = [-5.0, -5.1, -8.0, -8.0, -8.0]
    f = FakeBCLF([Q] * 8 + [[-4.0, -4.1, -8.0, -8.0, -8.0]])
    ctrl = ly.BCLFController(f, condition="finite", eta=0.4, conflict_time=1.0)
    ctrl.reset(None, np.random.default_rng(0))
    u_ref = np.array([1.0, 0.0])                    # east is admissible -> "ig-ref"
    modes = [ctrl.act(FakeBelief(0.5), u_ref, 0.2 * k).mode for k in range(9)]
    # W = 5 does not decrease: after 1 s (t = 1.0) the monitor takes over with the greedy input
    assert modes[:5] == ["ig-ref"] * 5 and modes[5:8] == ["conflict"] * 3
    assert modes[8] == "ig-ref"                     # W dropped to 4: progress, monitor released
    ctrl.reset(None, np.random.default_rng(0))
    assert ctrl._t_ref is None


def test_conflict_resolution_previews_the_safety_filter():
    Q = [-5.0, -5.1, -6.0, -9.0, -8.0]              # greedy: stay, then east, north, west, south
    class Filter:                                   # east is cut to 30 %, west turned north-ish
        calls = 0
        def __init__(self, block_all=False):
            self.block_all = block_all
        def preview(self, belief, U):
            self.calls += 1
            U = np.array(U, float)
            if self.block_all:
                return 0.1 * U
            U[1] *= 0.3
            U[3] = [-0.2, 0.9]
            return U
    ctrl = ly.BCLFController(FakeBCLF([Q]), eta=0.4, conflict_time=0.0)
    ev = FakeBCLF([Q]).evaluate(FakeBelief(0.5))
    assert np.array_equal(ctrl.resolve_conflict(FakeBelief(0.5), ev), [0.0, 0.0])  # no filter: greedy
    ctrl.safety = Filter()
    # standing still is no candidate; east is blocked (30 % speed), west deflected (> 45 deg):
    # north and south pass, north has the lower expected value
    assert np.array_equal(ctrl.resolve_conflict(FakeBelief(0.5), ev), [0.0, 1.0])
    ctrl.safety = Filter(block_all=True)            # nothing passes: best filtered outcome (stay)
    assert np.array_equal(ctrl.resolve_conflict(FakeBelief(0.5), ev), [0.0, 0.0])
    assert ctrl.safety.calls == 1


def test_ours_previews_its_own_filter():
    p = bc.make("lightdark")
    stack = registry.make("ours", p)
    assert stack.ig.safety is stack.filter
    b = bc.ParticleBelief.initial(p, np.random.default_rng(0))
    applied = stack.filter.preview(b, stack.ig.bclf.actions)
    assert applied.shape == stack.ig.bclf.actions.shape
    for u, a in zip(stack.ig.bclf.actions, applied):
        assert np.allclose(stack.filter.certify(b, u).u, a)


def test_switching_controller_is_greedy_until_localised():
    Q = [-5.0, -9.0, -4.0, -30.0, -30.0]
    sc = ly.SwitchingController(FakeBCLF([Q]))
    d = sc.act(FakeBelief(1.0), np.array([1.0, 0.0]), 0.0)
    assert d.mode == "ig" and np.array_equal(d.u, [0.0, 1.0]) and d.value == 4.0
    d = sc.act(FakeBelief(-1.0), np.array([1.0, 0.0]), 0.0)
    assert d.mode == "ref" and np.array_equal(d.u, [1.0, 0.0])


def test_relocalization_gate_hysteresis():
    g = ly.RelocalizationGate(0.0)                  # the per-step rule of Eq. LyapControl
    assert [g.constrained(R) for R in (0.5, -0.1, 0.01, -0.1)] == [True, False, True, False]
    g = ly.RelocalizationGate(0.2)
    # constrained until localised; then free while R_eps <= 0.2; constrained again above it,
    # and (the latch released) until R_eps <= 0 again
    seq = [0.5, 0.1, -0.01, 0.1, 0.2, 0.25, 0.1, -0.2, 0.15]
    assert [g.constrained(R) for R in seq] == [True, True, False, False, False, True, True, False, False]
    g.reset()
    assert g.constrained(0.1)                       # a new episode starts unlocalised
    g = ly.RelocalizationGate(math.inf)             # one-way switch
    assert [g.constrained(R) for R in (1.0, -0.1, 50.0)] == [True, False, False]
    for bad in (-0.1, math.nan):
        with pytest.raises(InvalidParameterError):
            ly.RelocalizationGate(bad)


def test_controllers_keep_the_reference_inside_the_hysteresis_band():
    Q = [-5.0, -9.0, -5.5, -30.0, -30.0]           # east (u_ref) is not admissible
    u_ref = np.array([0.9, 0.0])
    for make in (lambda f: ly.BCLFController(f, eta=0.4, conflict_time=0, relocalize=0.3),
                 lambda f: ly.SwitchingController(f, relocalize=0.3)):
        ctrl = make(FakeBCLF([Q]))
        ctrl.reset(None, np.random.default_rng(0))
        modes = [ctrl.act(FakeBelief(R), u_ref, 0.0).mode for R in (0.2, -0.01, 0.2, 0.35)]
        assert modes[1:3] == ["ref", "ref"] and modes[0] != "ref" and modes[3] != "ref"
        ctrl.reset(None, np.random.default_rng(0))
        assert ctrl.act(FakeBelief(0.2), u_ref, 0.0).mode != "ref"   # reset clears the latch


def test_problem_hysteresis_is_the_default_and_the_option_overrides_it():
    p = bc.make("antenna")
    assert registry.make("ours", p).ig.gate.margin == p.ig_hysteresis > 0
    assert registry.make("sc", p, relocalize=0.0).ig.gate.margin == 0.0
    assert registry.make("ref+bclf", bc.make("space")).ig.gate.margin == 0.0   # no ig_hysteresis: 0
    with pytest.raises(InvalidParameterError):
        registry.make("ours", p, relocalize=-1.0)


def test_controller_rejects_bad_coefficients():
    f = FakeBCLF([[0.0] * 5])
    for kw in ({"eta": 0.0}, {"eta": -1.0}, {"c": 1.0}, {"c": 0.0}, {"condition": "x"}):
        with pytest.raises(InvalidParameterError):
            ly.BCLFController(f, **kw)


# ------------------------------------------------------------------ with the shipped networks
def test_learned_bclf_acts_on_all_particles_order_invariantly():
    p = bc.make("antenna")
    f = ly.LearnedBCLF.for_problem(p)
    rng = np.random.default_rng(0)
    b = bc.ParticleBelief.initial(p, rng, 1000, track_history=False)
    ev = f.evaluate(b)
    assert ev.Q.shape == (9,) and ev.W == pytest.approx(-ev.Q.max())
    assert ev.r == pytest.approx(-1.0 - b.uncertainty())
    perm = rng.permutation(1000)
    assert f.value(b.X[perm]) == pytest.approx(ev.W, abs=1e-5)
    # every particle counts: an outlier changes the max-pooled embedding
    X = b.X.copy()
    X[0] = [2.4, 1.4]
    assert f.value(X) != pytest.approx(ev.W, abs=1e-6)


def test_real_controller_returns_u_ref_when_it_is_admissible():
    p = bc.make("lightdark")
    f = ly.LearnedBCLF.for_problem(p)
    ctrl = ly.BCLFController(f, condition="finite", eta=1.0, conflict_time=0)
    b = bc.ParticleBelief.initial(p, np.random.default_rng(1), 1000, track_history=False)
    ev = f.evaluate(b)
    ok = ctrl.admissible(ev)
    assert ok.any()
    for j in np.nonzero(ok)[0]:
        u_ref = f.actions[j]
        d = ctrl.act(b, u_ref, 0.0)
        assert d.mode == "ig-ref" and np.array_equal(d.u, u_ref)


def test_registry_options_and_validation():
    for name in ("ref+bclf", "ours"):
        opts = registry.spec(name).options
        assert {"bclf", "eta", "c", "model", "conflict_time"} <= set(opts)
        assert opts["bclf"].choices == ("finite", "asymptotic")
    assert "model" in registry.spec("sc").options
    p = bc.make("lightdark")
    with pytest.raises(InvalidParameterError):
        registry.make("ref+bclf", p, eta=-1.0)
    with pytest.raises(InvalidParameterError):
        registry.make("ref+bclf", p, bclf="fast")
    with pytest.raises(bc.CheckpointError):
        registry.make("ref+bclf", p, model="/nonexistent/model.pt")


@pytest.mark.parametrize("controller", ["ref+bclf", "ours", "sc"])
def test_smoke_evaluate(controller):
    if controller != "ref+bclf":
        pytest.importorskip("beliefcert.control.barrier")
    res = bc.evaluate("lightdark", controller, episodes=2, workers=1)
    assert len(res.per_episode) == 2
    assert all(math.isfinite(e.path_length) for e in res.per_episode)
    tr = bc.simulate(bc.make("lightdark"), controller, seed=3)
    assert np.isfinite(tr.W[1:]).all() and set(tr.mode[1:]) <= {"ref", "ig", "ig-ref", "descent", "conflict"}
