"""The BCLF forward pass runs on one torch thread and leaves the caller's setting as it was."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from beliefcert import ParticleBelief, make  # noqa: E402
from beliefcert.control.lyapunov import LearnedBCLF  # noqa: E402
from beliefcert.learning.checkpoint import default_model_path, load_checkpoint  # noqa: E402


def test_forward_runs_single_threaded_and_restores_the_callers_threads():
    p = make("antenna")
    bclf = LearnedBCLF(load_checkpoint(default_model_path(p), p))
    seen = []
    net = bclf.net

    def spy(x):
        seen.append(torch.get_num_threads())
        return net(x)

    X = ParticleBelief.initial(p, np.random.default_rng(0)).X
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        q2 = bclf.q_values(X)
        bclf.net = spy
        bclf.q_values(X)
        assert seen == [1]
        assert torch.get_num_threads() == 2
        torch.set_num_threads(1)
        bclf.net = net
        assert np.array_equal(bclf.q_values(X), q2)     # same numbers on any thread count
    finally:
        torch.set_num_threads(before)
