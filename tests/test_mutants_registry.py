"""Mutation-killing tests for control/registry.py (docs/mutation.md): every refusal of
`resolve_options` is checked as a whole message, and the merge of defaults and user options."""
import pytest

from beliefcert.control import registry
from beliefcert.errors import InvalidParameterError, UnknownNameError


def test_unknown_option_lists_the_valid_ones_or_none():
    with pytest.raises(InvalidParameterError, match=r"^controller 'ref' has no option 'eta'; valid: \(none\)$"):
        registry.resolve_options("ref", eta=1.0)
    with pytest.raises(InvalidParameterError,
                       match=r"^controller 'ref\+bclf' has no option 'zz'; valid: act_particles, bclf, c, "
                             r"conflict_time, conflict_tol, depart, eta, model, relocalize, subsets$"):
        registry.resolve_options("ref+bclf", zz=1)


def test_ill_typed_and_out_of_choice_values():
    with pytest.raises(InvalidParameterError, match=r"^option 'eta' of 'ref\+bclf' must be a finite number > 0, got 'abc'$"):
        registry.resolve_options("ref+bclf", eta="abc")
    with pytest.raises(InvalidParameterError,
                       match=r"^option 'bclf' of 'ref\+bclf' must be one of finite, asymptotic, got 'fast'$"):
        registry.resolve_options("ref+bclf", bclf="fast")


def test_defaults_merge_and_none_means_default():
    opts = registry.resolve_options("ref+bclf", eta="2.5", c=None, bclf="asymptotic")
    assert opts["eta"] == 2.5 and type(opts["eta"]) is float
    assert opts["c"] == 0.95 and opts["bclf"] == "asymptotic" and opts["act_particles"] == 0
    assert registry.resolve_options("ref") == {}
    with pytest.raises(UnknownNameError, match=r"^unknown controller 'nope'; valid: cpft-dpw, cpomcpow, ours"):
        registry.spec("nope")
    assert {"ref", "ref+bcbf", "ours", "sc", "cpomcpow", "cpft-dpw"} <= set(registry.names())
