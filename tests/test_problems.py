"""Every registered environment passes the conformance check; the check itself can fail."""
from dataclasses import replace

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import problems
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError, UnknownNameError
from beliefcert.problem import check_problem


@pytest.mark.parametrize("name", problems.names())
def test_registered_problem_conforms(name):
    check_problem(problems.make(name))


class _BrokenGrad:
    """Wraps a problem and corrupts its barrier gradient."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, item):
        return getattr(self._inner, item)

    def barrier_grad(self, X):
        return 2.0 * self._inner.barrier_grad(X) + 0.3


class _UnderApprox(_BrokenGrad):
    def barrier_grad(self, X):
        return self._inner.barrier_grad(X)

    def in_unsafe(self, X):  # claims unsafe states where h >= 0
        return np.ones(X.shape[0], dtype=bool)


def test_check_detects_wrong_gradient():
    with pytest.raises(ProblemDefinitionError, match="barrier_grad"):
        check_problem(_BrokenGrad(problems.make("antenna")))


def test_check_detects_barrier_not_covering_unsafe_set():
    with pytest.raises(ProblemDefinitionError, match="under-approximates"):
        check_problem(_UnderApprox(problems.make("bumper")))


def test_make_validates_overrides():
    p = problems.make("lightdark", horizon=5, n_particles=200)
    assert p.horizon == 5.0 and p.n_particles == 200
    with pytest.raises(InvalidParameterError, match="unknown parameter"):
        problems.make("lightdark", not_a_field=1)
    with pytest.raises(InvalidParameterError, match="delta_l"):
        problems.make("lightdark", delta_l=1.5)
    with pytest.raises(InvalidParameterError, match=r"antenna: dt must be a finite number > 0, got -0.1"):
        problems.make("antenna", dt=-0.1)
    with pytest.raises(UnknownNameError, match="valid: antenna"):
        problems.make("nope")


def test_antenna_barrier_over_approximates_avoid_set():
    p = problems.make("antenna")
    g = np.stack(np.meshgrid(np.linspace(-1.5, 2.5, 200), np.linspace(-1.5, 1.5, 200)), -1).reshape(-1, 2)
    h = p.barrier(g)
    assert np.all(h[p.in_unsafe(g)] < 0)
    # and it is tight: deep in the safe region h is close to the exact margin
    assert abs(p.barrier(np.array([[0.0, 0.0]]))[0] - 1.0) < 0.05


def test_bumper_walls_stop_the_robot_and_notch_is_solid():
    p = problems.make("bumper")
    X = np.array([[-1.0, 1.0], [5.0, 2.0], [3.5, 0.5], [3.3, 1.1]])
    Y = p.constrain(X)
    assert np.allclose(Y[0], [0.0, 1.0]) and np.allclose(Y[1], [4.0, 2.0])
    assert not np.any((Y[:, 0] > p.notch_x) & (Y[:, 1] < p.notch_y))
    assert p.contact(Y).all()


def test_space_walls_are_inelastic_and_bumps_only_on_three_walls():
    p = problems.make("space")
    X = np.array([[-0.1, 1.0, -0.2, 0.1], [1.0, -0.1, 0.0, -0.3], [1.0, 3.0, 0.1, 0.2]])
    Y = p.constrain(X)
    assert Y[0, 0] == 0 and Y[0, 2] == 0 and Y[0, 3] == 0.1
    assert Y[1, 1] == 0 and Y[1, 3] == 0
    assert p.bump(Y).tolist() == [True, False, True]  # bottom wall gives no reading


def test_space_barrier_depends_on_velocity():
    p = problems.make("space")
    # left of the wall, at corridor height minus a bit: moving towards the wall lowers h
    x_still = np.array([[1.6, 1.0, 0.0, 0.0]])
    x_fast = np.array([[1.6, 1.0, 0.3, 0.0]])
    assert p.barrier(x_fast)[0] < p.barrier(x_still)[0]
    assert abs(p.barrier_grad(x_fast)[0, 2]) > 0.1


def test_space_fused_step_matches_generic_euler_maruyama():
    p = problems.make("space")
    rng = np.random.default_rng(0)
    X = p.sample_initial(500, rng)
    X[:5, 0] = 0.001
    X[:5, 2] = -0.3          # some particles hit the left wall this step
    u = np.array([0.1, -0.2])
    Z = rng.standard_normal((500, 2))
    generic = p.constrain(X + (p.drift(X) + X @ np.zeros((4, 4)) + p.G @ u) * 0.02
                          + Z @ (p.sigma.T * np.sqrt(0.02)))
    assert np.allclose(p.fused_step(X, u, 0.02, Z), generic, atol=1e-14)


def test_space_compiled_likelihood_and_barrier_match_reference():
    p = problems.make("space")
    rng = np.random.default_rng(1)
    X = p.sample_initial(400, rng)
    X[:50, 1] = p.height      # touching the top wall
    z = np.array([1.0, 0.01, -0.02])
    from beliefcert.problems._common import binary_loglik, gaussian_loglik
    ref = (binary_loglik(1.0, p.bump(X), p.p_false) + gaussian_loglik(0.01, X[:, 2], p.mocap_noise)
           + gaussian_loglik(-0.02, X[:, 3], p.mocap_noise))
    assert np.allclose(p.log_likelihood(z, X), ref)
    assert np.allclose(p.barrier(X), p.barrier_all(X).h)


@pytest.mark.parametrize("N", [3000, 40000])      # 40000 >= PARALLEL_MIN: the multi-core kernel
def test_space_barrier_with_trace_matches_full_hessian(N):
    from beliefcert.problems.space import PARALLEL_MIN
    assert (N >= PARALLEL_MIN) == (N == 40000)
    p = problems.make("space")
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(0, 3.5, N), rng.uniform(0, 2.5, N),
                         rng.normal(0, 0.2, (N, 2))])
    h, g, T = p.barrier_with_trace(X)
    f = p.barrier_all(X)
    S = p.sigma @ p.sigma.T
    assert np.allclose(h, f.h) and np.allclose(g, f.grad)
    assert np.allclose(T, np.einsum("ab,nab->n", S, f.hess), atol=1e-12)
