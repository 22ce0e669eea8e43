"""`beliefcert.normals.standard_normal`: numpy's numbers and numpy's state afterwards.

Each check compares against ``Generator.standard_normal`` itself, so a wrong PCG64 step (the
128-bit carry, the rotation), a wrong ziggurat branch (sign, tail, wedge) or a state that is
not written back fails here, and every seeded episode would have moved with it."""
import numpy as np
import pytest

from beliefcert import normals
from beliefcert.normals import standard_normal

R_TAIL = 3.6541528853610088          # the ziggurat's base-strip edge: beyond it is the tail path


def test_the_compiled_path_is_the_one_under_test():
    # on this numpy the state is stepped in place (the layout check passed)
    assert normals.compiled_available()
    assert normals._compiled_fill is normals._fill_direct


@pytest.mark.parametrize("fill", ["_fill_direct", "_fill_via_state"])
def test_both_state_paths_give_numpys_numbers_and_state(fill):
    # catches: a state word written back swapped (low/high), the dict path not written back
    a, b = np.random.default_rng(77), np.random.default_rng(77)
    got = np.empty(5000)
    getattr(normals, fill)(b, got)
    np.testing.assert_array_equal(got, a.standard_normal(5000))
    assert b.bit_generator.state == a.bit_generator.state


def test_a_buffered_32_bit_half_survives_the_draws():
    # numpy keeps half of a 64-bit output for the next 32-bit draw (has_uint32): the normals
    # must leave that buffer as numpy's standard_normal does
    a, b = np.random.default_rng(4), np.random.default_rng(4)
    for g in (a, b):
        g.integers(0, 2**31, dtype=np.int32)
    assert b.bit_generator.state["has_uint32"] == 1
    np.testing.assert_array_equal(standard_normal(b, 3000), a.standard_normal(3000))
    assert b.integers(0, 2**31, dtype=np.int32) == a.integers(0, 2**31, dtype=np.int32)
    assert b.bit_generator.state == a.bit_generator.state


def test_the_layout_check_reads_the_state_numpy_reports():
    bg = np.random.PCG64(123456789)
    st = bg.state["state"]
    assert normals._state_words(bg) == (st["state"], st["inc"])
    np.random.Generator(bg).standard_normal(10)
    assert normals._state_words(bg)[0] == bg.state["state"]["state"]


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**63 + 7])
@pytest.mark.parametrize("size", [(8000, 2), 1000, (17, 31, 3)])
def test_same_numbers_and_same_state_as_numpy(seed, size):
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    want = a.standard_normal(size)
    got = standard_normal(b, size)
    assert got.shape == want.shape and got.dtype == np.float64
    np.testing.assert_array_equal(got, want)
    # the generator continues where numpy's would: both kinds of next draw agree
    assert b.random() == a.random()
    np.testing.assert_array_equal(b.integers(0, 2**62, 5), a.integers(0, 2**62, 5))


def test_two_million_draws_through_tail_and_wedge_paths():
    a, b = np.random.default_rng(99), np.random.default_rng(99)
    want = a.standard_normal(2_000_000)
    got = standard_normal(b, 2_000_000)
    # the sample holds tail draws (beyond the base strip, Marsaglia's loop) on both sides
    assert (got > R_TAIL).any() and (got < -R_TAIL).any()
    np.testing.assert_array_equal(got, want)
    assert b.standard_normal() == a.standard_normal()


def test_consecutive_calls_continue_one_stream():
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    want = a.standard_normal(3 * 4000)
    got = np.concatenate([standard_normal(b, 4000) for _ in range(3)])
    np.testing.assert_array_equal(got, want)


def test_out_argument_and_fallbacks():
    a, b = np.random.default_rng(8), np.random.default_rng(8)
    out = np.empty((4000, 2))
    assert standard_normal(b, out=out) is out
    np.testing.assert_array_equal(out, a.standard_normal((4000, 2)))
    # a non-contiguous out, a small request and another bit generator: numpy itself (which
    # refuses the strided out as it always did)
    with pytest.raises(ValueError, match="contiguous"):
        standard_normal(b, out=np.empty((4000, 4))[:, ::2])
    assert standard_normal(b, 3).tolist() == a.standard_normal(3).tolist()
    assert standard_normal(b) == a.standard_normal()
    p, q = np.random.Generator(np.random.Philox(3)), np.random.Generator(np.random.Philox(3))
    np.testing.assert_array_equal(standard_normal(p, 5000), q.standard_normal(5000))


def test_distribution_is_standard_normal():
    z = standard_normal(np.random.default_rng(1), 400_000)
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert abs((z > 1.0).mean() - 0.158655) < 0.003
