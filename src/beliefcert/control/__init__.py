"""Controllers: reference law, safety filter (BCBF), QP solver, and the controller registry."""
from .reference import reference_input
from .registry import make, names, register
from .types import ControlStack, Decision, InfoPolicy, SafeAction, SafetyFilter

__all__ = ["reference_input", "make", "names", "register", "ControlStack", "Decision",
           "InfoPolicy", "SafeAction", "SafetyFilter"]
