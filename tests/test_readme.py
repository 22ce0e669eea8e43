"""The README's Python examples run as written (and the BCBF example certifies its steps)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_readme_has_the_quick_start_and_the_bcbf_example():
    assert any("bc.simulate" in b for b in BLOCKS)
    assert any("BeliefCBF" in b for b in BLOCKS)


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_block_runs_as_written(i, monkeypatch, capsys):
    from beliefcert.control import barrier

    statuses = []
    certify = barrier.BeliefCBF.certify

    def recording(self, belief, u_nom, *a, **kw):
        act = certify(self, belief, u_nom, *a, **kw)
        statuses.append(act.status)
        return act

    monkeypatch.setattr(barrier.BeliefCBF, "certify", recording)
    namespace: dict = {"__name__": "__readme__"}
    exec(compile(BLOCKS[i], f"README.md block {i}", "exec"), namespace)
    printed = capsys.readouterr().out
    assert "nan" not in printed.lower()
    if "BeliefCBF" in BLOCKS[i]:
        # the safety filter of the example must certify (not fall back to 'infeasible')
        assert statuses, "the example never called certify"
        share = np.mean([s != "infeasible" for s in statuses])
        assert share >= 0.95, f"only {share:.0%} of the example's steps were certified: {set(statuses)}"
