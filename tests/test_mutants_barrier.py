"""Mutation-killing tests for control/barrier.py (docs/mutation.md, "Sampled score")."""
import numpy as np

from beliefcert import problems
from beliefcert.control.barrier import linear_alpha, rcbf_rows


def test_linear_alpha_called_is_the_function_its_fast_path_assumes():
    """The rows kernel never calls a `linear_alpha` (it uses ``gamma`` directly); as a plain
    callable it must give the same rows, i.e. ``alpha(h) = gamma h`` (`__call__` 1: gamma / h)."""
    P = problems.make("antenna")
    X = P.sample_initial(200, np.random.default_rng(4))
    a = linear_alpha(4.0)
    A1, b1, _ = rcbf_rows(P, X, alpha=a)
    A2, b2, _ = rcbf_rows(P, X, alpha=lambda h: a(h))     # the generic path, calling it
    np.testing.assert_allclose(A2, A1, rtol=1e-12)
    np.testing.assert_allclose(b2, b1, rtol=1e-12, atol=1e-14)
