"""The small exception hierarchy of beliefcert.

Expected failures (an infeasible QP, an impossible measurement) are *statuses* counted in the
episode records; the exceptions below are for programming or input errors that should stop
the caller with a clear message.
"""
from __future__ import annotations


class BeliefCertError(Exception):
    """Base class of every error raised on purpose by beliefcert."""


class InvalidParameterError(BeliefCertError, ValueError):
    """A parameter is out of its valid range or of the wrong shape/type."""


class UnknownNameError(BeliefCertError, KeyError):
    """An environment, controller or benchmark name is not registered."""

    def __init__(self, kind: str, name: str, valid: list[str]):
        self.kind, self.name, self.valid = kind, name, sorted(valid)
        super().__init__(f"unknown {kind} {name!r}; valid: {', '.join(self.valid)}")

    def __str__(self) -> str:  # KeyError would quote the whole message otherwise
        return self.args[0]


class NonFiniteError(BeliefCertError, ValueError):
    """NaN or inf where finite numbers are required (particles, inputs, measurements)."""


class CheckpointError(BeliefCertError):
    """A model checkpoint is missing, corrupt or does not match the environment."""


class ProblemDefinitionError(BeliefCertError):
    """A problem fails the conformance check (`beliefcert.problem.check_problem`)."""


def require_finite(name: str, value) -> None:
    """Raise `NonFiniteError` if `value` (array-like) holds NaN or inf."""
    import numpy as np

    arr = np.asarray(value)
    if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise NonFiniteError(f"{name} holds {bad} non-finite value(s) (NaN or inf)")
