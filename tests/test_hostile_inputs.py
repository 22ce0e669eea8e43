"""Hostile user inputs are refused with one line, before any work and without touching files.

Found by an adversarial pass over the CLI (flags, files, MODULE:FACTORY problems): each test
names the defect it catches.  See also test_cli_hardening.py, test_untrusted_files.py and
test_validation.py for the earlier rounds.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from beliefcert import problems
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError
from beliefcert.problem import check_name, check_problem


class _Wrap:
    """A user's problem that forwards everything to a shipped one."""

    def __init__(self, inner, **replace):
        self._inner, self._replace = inner, replace

    def __getattr__(self, item):
        if item in self._replace:
            return self._replace[item]
        return getattr(self._inner, item)


class _SamplerRaises(_Wrap):
    def sample_initial(self, N, rng):
        raise ValueError("sampler broke")


# ------------------------------------------------------------------ problem names
@pytest.mark.parametrize("name", ["../../etc/x", "a/b", ".hidden", "", "x" * 65, 7, None])
def test_a_problem_name_that_is_no_plain_name_is_refused(name):
    """The name becomes part of paths (models/<name>.pt, runs/train-<name>-s<seed>): before
    the fix `beliefcert train --env mod:factory` with name '../../etc/x' wrote
    <repo>/models/../../etc/x.pt, outside the repository."""
    p = _Wrap(problems.make("toy1d"), name=name)
    with pytest.raises(InvalidParameterError, match="name must be a name of letters"):
        check_name(name)
    with pytest.raises(ProblemDefinitionError, match="name must be a name"):
        check_problem(p, n_samples=16)
    from beliefcert.evaluate import make_problem
    with pytest.raises(InvalidParameterError, match="name must be a name"):
        make_problem(p)


def test_train_refuses_a_path_like_name_before_writing_anything(tmp_path):
    from beliefcert.learning.train import train

    with pytest.raises(InvalidParameterError, match="name must be a name"):
        train(_Wrap(problems.make("toy1d"), name="../x"), steps=10, out=tmp_path / "m.pt",
              work_dir=tmp_path / "w", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_plain_names_pass():
    for name in problems.names() + ["my_world-2", "a.b+c"]:
        assert check_name(name) == name


# ------------------------------------------------------------------ check_problem
@pytest.mark.parametrize("problem, needle", [
    (lambda: _SamplerRaises(problems.make("toy1d")), r"ValueError: sampler broke \(raised in sample_initial"),
    (lambda: _Wrap(problems.make("toy1d"), sigma=[[0.3]]), "AttributeError"),
    (lambda: _Wrap(problems.make("toy1d"), drift=lambda X: 1 / 0), "ZeroDivisionError"),
], ids=["sampler-raises", "sigma-a-list", "drift-raises"])
def test_a_member_that_raises_fails_the_check_not_the_caller(problem, needle):
    """Before the fix the exception escaped `check_problem` (only ProblemDefinitionError was
    turned into a one-line error by ``--env MODULE:FACTORY``), so the CLI printed a
    traceback."""
    with pytest.raises(ProblemDefinitionError, match=needle):
        check_problem(problem(), n_samples=16)


def test_a_raising_factory_problem_is_one_line_on_the_cli(tmp_path, monkeypatch, capsys):
    (tmp_path / "hostile_world.py").write_text(
        "from beliefcert.problems.toy1d import Toy1D\n"
        "class Broken(Toy1D):\n"
        "    def sample_initial(self, N, rng):\n"
        "        raise ValueError('sampler broke')\n"
        "def make():\n"
        "    return Broken()\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    from beliefcert.cli import main

    assert main(["simulate", "--env", "hostile_world:make"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sampler broke" in err[0] and "sample_initial" in err[0]


# ------------------------------------------------------------------ one file, two roles
@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--env", "toy1d", "--plot", "{d}/x.png", "--json", "{d}/x.png"],
     "--json and --plot name the same file"),
    (["simulate", "--env", "toy1d", "--plot", "{d}/x.gif", "--animate", "{d}/../{n}/x.gif"],
     "--plot and --animate name the same file"),
    (["simulate", "--env", "lightdark", "--controller", "ours", "--model", "{d}/m.pt",
      "--json", "{d}/m.pt"], "--json '.*m.pt' is the file --model reads"),
    (["evaluate", "--env", "lightdark", "--controller", "ours", "--opt", "model={d}/m.pt",
      "--json", "{d}/link.pt"], "--json '.*link.pt' is the file --model reads"),
    (["evaluate", "--env", "toy1d", "--stream", "{d}/s.jsonl", "--json", "{d}/s.jsonl"],
     "--json and --stream name the same file"),
    (["evaluate", "--env", "lightdark", "--controller", "ours", "--model", "{d}/m.pt",
      "--stream", "{d}/m.pt"], "--stream '.*m.pt' is the file --model reads"),
    (["analyze", "two-particle", "--model", "{d}/m.pt", "--json", "{d}/m.pt"],
     "--json '.*m.pt' is the file --model reads"),
], ids=["plot-json", "plot-animate", "json-model", "json-model-symlink", "json-stream",
        "stream-model", "analyze-json-model"])
def test_one_file_in_two_roles_is_refused_before_the_work(tmp_path, argv, needle, capsys):
    """Before the fix each pair ran: the JSON was written and then replaced by the plot,
    `--json s.jsonl --stream s.jsonl` replaced the resumable stream with the summary, and
    `--json m.pt --model m.pt` replaced the checkpoint it had just read."""
    from beliefcert.cli import main

    model = tmp_path / "m.pt"
    model.write_bytes(b"checkpoint bytes")
    (tmp_path / "link.pt").symlink_to(model)
    argv = [a.format(d=tmp_path, n=tmp_path.name) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    import re
    assert re.search(needle, err), err
    assert model.read_bytes() == b"checkpoint bytes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.pt", "m.pt"]


# ------------------------------------------------------------------ numbers as text
BIG = "1" * 5000        # more digits than int() converts (sys.get_int_max_str_digits: 4300)


@pytest.mark.parametrize("text", [BIG, f"0-{BIG}", f"{BIG}-{BIG}"])
def test_seed_lists_with_a_5000_digit_number_are_refused(text):
    """Before the fix parse_seeds called int() on the digits: ValueError 'Exceeds the limit
    (4300 digits) for integer string conversion', a traceback from `train --seeds`."""
    from beliefcert.learning.sweep import parse_seeds

    with pytest.raises(InvalidParameterError, match=r"--seeds must be an integer in \[0, "
                                                    r".*\(5002 characters\)"):
        parse_seeds(text, "--seeds")


def test_integer_text_is_read_exactly():
    """Before the fix a text went through float(): '9007199254740993' (2**53 + 1) became
    9007199254740992."""
    from beliefcert import validate

    assert validate.integer("k", str(2**53 + 1)) == 2**53 + 1
    assert validate.seed(str(2**63 - 1)) == 2**63 - 1
    assert validate.integer("k", " 12 ") == 12 and validate.integer("k", "3.0") == 3
    with pytest.raises(InvalidParameterError, match=r"\(5002 characters\)"):
        validate.integer("k", BIG)
    with pytest.raises(InvalidParameterError):
        validate.integer("k", "2.5")


@pytest.mark.parametrize("subsets", ["²", BIG, "1,,2", "-1", "2.5"])
def test_bad_subsets_are_one_line(subsets, capsys):
    """Before the fix '²' passed str.isdigit() and int('²') raised ValueError (a traceback);
    so did a 5000-digit view count."""
    from beliefcert.cli import main

    assert main(["analyze", "decrease-test", "--env", "lightdark", "--subsets", subsets]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--subsets must be integers >= 0" in err
    assert len(err) < 300


def test_out_of_memory_is_one_line(monkeypatch, capsys):
    """An allocation no guard foresaw (e.g. --opt subsets=99999999 of ours) raised a
    MemoryError traceback; now one line and exit 2."""
    from beliefcert import cli

    def oom(args):
        raise MemoryError("Unable to allocate 7.45 TiB for an array")

    monkeypatch.setattr(cli, "cmd_list", oom)
    assert cli.main(["list"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("beliefcert: error: out of memory")


# ------------------------------------------------------------------ checkpoints
def _deflated_checkpoint(path, n_weights: int) -> None:
    """A checkpoint whose entries are deflated: small on disk, n_weights * 4 bytes unpacked."""
    import io
    import zipfile

    import torch

    buf = io.BytesIO()
    torch.save({"format": "beliefcert-bclf", "format_version": 1,
                "state_dict": {"w": torch.zeros(n_weights)}, "meta": {}}, buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as out:
        for info in src.infolist():
            out.writestr(info.filename, src.read(info.filename))


def test_a_zip_bomb_checkpoint_is_refused_before_torch_unpacks_it(tmp_path, monkeypatch):
    """torch.load(weights_only=True) reads deflated entries: a 1 MB file may unpack to 1 GB
    and was allocated whole before MAX_PARAMETERS was looked at.  (The limit is lowered here
    so that the test file stays small.)"""
    import torch

    from beliefcert.errors import CheckpointError
    from beliefcert.learning import checkpoint

    bomb = tmp_path / "bomb.pt"
    _deflated_checkpoint(bomb, 1_000_000)            # 4 MB of zeros in a few kB
    assert bomb.stat().st_size < 100_000
    monkeypatch.setattr(checkpoint, "MAX_UNPACKED_BYTES", 2_000_000)

    def never(*a, **k):
        raise AssertionError("torch.load was called on the bomb")

    monkeypatch.setattr(torch, "load", never)
    with pytest.raises(CheckpointError, match="unpacks to 4,00.* bytes, more than a checkpoint"):
        checkpoint.load_checkpoint(bomb)


def test_shipped_models_are_far_below_the_unpacked_limit():
    import zipfile

    from beliefcert.learning.checkpoint import MAX_UNPACKED_BYTES, default_model_dir

    for p in default_model_dir().glob("*.pt"):
        with zipfile.ZipFile(p) as z:
            assert sum(i.file_size for i in z.infolist()) < MAX_UNPACKED_BYTES / 100


def test_a_device_as_model_is_not_called_missing(tmp_path):
    """`--model /dev/null` said 'does not exist'."""
    from beliefcert.errors import CheckpointError
    from beliefcert.learning.checkpoint import load_checkpoint

    fifo = tmp_path / "pipe.pt"
    os.mkfifo(fifo)
    for p in ("/dev/null", fifo):
        with pytest.raises(CheckpointError, match="is not a regular file"):
            load_checkpoint(p)


@pytest.mark.parametrize("argv", [
    ["simulate", "--env", "lightdark", "--controller", "ours", "--model", ""],
    ["simulate", "--env", "lightdark", "--controller", "ours", "--opt", "model= "],
    ["evaluate", "--env", "lightdark", "--controller", "ours", "--model", "", "--episodes", "1"],
    ["analyze", "two-particle", "--model", "", "--samples", "10"],
    ["analyze", "decrease-test", "--env", "lightdark", "--model", ""],
], ids=["simulate", "opt", "evaluate", "two-particle", "decrease-test"])
def test_an_empty_model_path_is_refused_not_read_as_the_default(argv, capsys):
    """Before the fix `--model ""` (e.g. `--model "$MODEL"` with MODEL unset) ran with the
    shipped checkpoint and said nothing."""
    from beliefcert.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "model: empty path" in err


# ------------------------------------------------------------------ interrupts
def test_an_error_raised_while_a_ctrl_c_unwinds_is_the_ctrl_c(monkeypatch, capsys):
    """matplotlib's PillowWriter, interrupted in its first frame, raises IndexError from its
    cleanup (seen with `simulate --animate` and Ctrl-C about 2 s in): before the fix that
    IndexError left main() as a traceback, exit 1, instead of 'interrupted', exit 130."""
    from beliefcert import cli

    def interrupted_writer(args):
        frames = []
        try:
            raise KeyboardInterrupt
        finally:
            frames[0]                      # the writer's cleanup

    monkeypatch.setattr(cli, "cmd_list", interrupted_writer)
    assert cli.main(["list"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


def test_an_ordinary_error_is_not_taken_for_a_ctrl_c(monkeypatch):
    from beliefcert import cli

    def broken(args):
        raise IndexError("a bug")

    monkeypatch.setattr(cli, "cmd_list", broken)
    with pytest.raises(IndexError, match="a bug"):
        cli.main(["list"])


# ------------------------------------------------------------------ reproduce all --readme
@pytest.mark.parametrize("content, needle", [
    (None, "does not exist"),
    (b"\xff\xfe not text", "is not UTF-8 text"),
    (b"# a README without generated blocks\n", "has no generated block to rewrite"),
    (b"<!-- generated:nope -->\nx\n<!-- /generated -->\n", "'nope' have no renderer"),
], ids=["missing", "not-utf8", "no-blocks", "unknown-block"])
def test_a_readme_that_cannot_be_rewritten_is_refused_before_the_run(tmp_path, monkeypatch,
                                                                     capsys, content, needle):
    """`reproduce all --readme FILE` read FILE only after the whole run (hours): a missing
    README was an error after the work, a non-UTF-8 one a UnicodeDecodeError traceback."""
    from beliefcert import cli
    from beliefcert.experiments import runner

    ran = []
    monkeypatch.setattr(runner, "reproduce", lambda *a, **k: ran.append(a) or {})
    readme = tmp_path / "README.md"
    if content is not None:
        readme.write_bytes(content)
    assert cli.main(["reproduce", "all", "--out", str(tmp_path / "o"), "--readme", str(readme)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and not ran
    assert (readme.read_bytes() == content) if content is not None else not readme.exists()


def test_the_shipped_readme_passes_the_readme_check():
    from pathlib import Path

    from beliefcert.experiments import summary

    text = summary.read_readme(Path(__file__).resolve().parents[1] / "README.md")
    assert set(summary.README_BLOCKS) == set(summary.readme_blocks(
        Path(__file__).resolve().parents[1] / "results"))
    assert "<!-- generated:" in text


# ------------------------------------------------------------------ files in the wrong role
@pytest.mark.parametrize("content, needle", [
    (b'{"env": "lightdark", "episodes": 2}', "it is JSON text (a --json result or a --stream file?)"),
    (b'{"header": 1}\n{"episode": 0}\n', "it is JSON text"),
    (b"# models\n\nThe shipped checkpoints.\n", "it is a text file"),
    (b"", "it is an empty file"),
    (b"\xff\xfe\x00\x01", "it is binary data starting with"),
], ids=["result-json", "stream", "text", "empty", "binary"])
def test_a_file_that_is_no_torch_file_is_named_not_sent_to_torch(tmp_path, content, needle):
    """A result JSON, a stream or a README given as --model reached torch.load, whose error
    (quoted as the reason) advised re-running it with weights_only=False, 'likely to
    succeed, but it can result in arbitrary code execution': advice for a pickle, about a
    file that is none, and never to be followed for a file one did not write."""
    from beliefcert.errors import CheckpointError
    from beliefcert.learning.checkpoint import load_checkpoint

    p = tmp_path / "model.pt"
    p.write_bytes(content)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(p)
    text = str(err.value)
    assert needle in text and "weights_only" not in text and "\n" not in text


def test_a_foreign_pickle_is_refused_without_the_weights_only_advice(tmp_path):
    import torch

    from beliefcert.errors import CheckpointError
    from beliefcert.learning.checkpoint import load_checkpoint

    torch.save({"format": "beliefcert-bclf", "rng": np.random.default_rng(0)}, tmp_path / "obj.pt")
    with pytest.raises(CheckpointError, match="not made of tensors and plain data only") as err:
        load_checkpoint(tmp_path / "obj.pt")
    assert "weights_only" not in str(err.value)


# ------------------------------------------------------------------ a user's problem at run time
_LATE = (
    "from beliefcert.problems.toy1d import Toy1D\n"
    "class Late(Toy1D):\n"
    "    def drift(self, X):\n"
    "        if X.shape[0] == 40:            # the run's particles, not the check's states\n"
    "            raise RuntimeError('drift broke on a state of the run')\n"
    "        return super().drift(X)\n"
    "def make():\n"
    "    return Late()\n")


def _late_world(tmp_path, monkeypatch) -> None:
    """``late_world`` importable from ``tmp_path`` (and only from there: a module cached by an
    earlier test would be another file than the one the workers import)."""
    import sys

    (tmp_path / "late_world.py").write_text(_LATE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "late_world", raising=False)


@pytest.mark.parametrize("argv", [
    ["simulate", "--env", "late_world:make", "--particles", "40", "--set", "horizon=0.2"],
    ["evaluate", "--env", "late_world:make", "--particles", "40", "--set", "horizon=0.2",
     "--episodes", "2", "--workers", "2", "--quiet"],
], ids=["simulate", "evaluate-2-workers"])
def test_a_user_problem_that_raises_during_the_run_is_one_line(tmp_path, monkeypatch, capsys, argv):
    """check_problem turns a member's exception at load time into one line; a member that
    failed later, on a state of the run (here: on the run's 40 particles), printed its
    traceback (in a worker: the pool's re-raise of it), exit 1."""
    _late_world(tmp_path, monkeypatch)
    from beliefcert.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "drift broke on a state of the run" in err[0] and "raised in drift, late_world.py:5" in err[0]


def test_our_own_error_with_a_user_problem_keeps_its_traceback(tmp_path, monkeypatch):
    """Only an exception raised in the problem's own files is turned into one line: a bug
    of beliefcert's (here planted in simulate) stays a traceback, also with MODULE:FACTORY."""
    _late_world(tmp_path, monkeypatch)
    import beliefcert.sim as sim
    from beliefcert.cli import main

    def broken(*a, **k):
        raise IndexError("a bug of ours")

    monkeypatch.setattr(sim, "simulate", broken)
    with pytest.raises(IndexError, match="a bug of ours"):
        main(["simulate", "--env", "late_world:make", "--particles", "40"])


# ------------------------------------------------------------------ small ones
def test_list_of_an_empty_name_is_refused_not_the_full_list(capsys):
    """`beliefcert list "$NAME"` with NAME unset printed every environment and controller,
    as `list` alone does (the empty name was read as no name)."""
    from beliefcert.cli import main

    assert main(["list", ""]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "unknown environment or controller ''; valid: antenna" in out.err


def test_a_parameter_rule_names_the_problem_once():
    """check_problem prefixed validate_parameters' message, which names the problem already:
    'beacon-world: beacon-world: dt must be ...' on the CLI."""
    with pytest.raises(ProblemDefinitionError) as err:
        check_problem(_Wrap(problems.make("toy1d"), dt=0.0), n_samples=16)
    assert str(err.value) == "toy1d: dt must be a finite number > 0, got 0.0"
    with pytest.raises(ProblemDefinitionError, match=r"^\.\./x: a problem's name must be"):
        check_problem(_Wrap(problems.make("toy1d"), name="../x"), n_samples=16)


# ------------------------------------------------------------------ array parameters as text
def test_an_array_parameter_can_be_set_from_the_command_line():
    """`--set bounds=[[-3,3]]` (what `beliefcert list toy1d` offers: 'finite array of shape
    (n, 2)') was refused as 'bounds must be an array of numbers, got '[[-3,3]]'': no text
    was read as an array, so no array parameter could be set from the command line."""
    from beliefcert.evaluate import make_problem

    p = make_problem("toy1d", {"bounds": "[[-3, 3]]"})
    assert p.bounds.tolist() == [[-3.0, 3.0]]
    with pytest.raises(InvalidParameterError, match=r"lower < upper|containing the initial belief"):
        make_problem("toy1d", {"bounds": "[[3, -3]]"})


@pytest.mark.parametrize("text", ["[[-3, NaN]]", "[[-3, true]]", '[["-3", 3]]', "{}", "abc",
                                  "[" * 5000, "[[-3, 1e400]]"])
def test_array_text_that_is_no_list_of_finite_numbers_is_refused(text):
    from beliefcert.evaluate import make_problem

    with pytest.raises(InvalidParameterError, match=r"^toy1d: bounds must (be an array of numbers "
                                                    r"\(as text: a JSON list|hold only finite)"):
        make_problem("toy1d", {"bounds": text})


# ------------------------------------------------------------------ --set on a user's problem
_MARGIN = (
    "from dataclasses import dataclass, field\n"
    "import numpy as np\n"
    "def a(*rows): return field(default_factory=lambda: np.array(rows, dtype=float))\n"
    "@dataclass(frozen=True, eq=False)\n"
    "class Margin:\n"
    "    name: str = 'margin-world'\n"
    "    n: int = 1\n"
    "    m: int = 1\n"
    "    dt: float = 0.01\n"
    "    meas_period: float = 0.1\n"
    "    ig_period: float = 0.1\n"
    "    horizon: float = 0.2\n"
    "    n_particles: int = 100\n"
    "    eps: float = 0.1\n"
    "    delta_l: float = 0.05\n"
    "    delta_a_bar: float = 0.05\n"
    "    ref_gain: float = 1.0\n"
    "    margin: float = 0.1            # the barrier keeps this much room before x = 2\n"
    "    u_low: np.ndarray = a(-0.1)\n"
    "    u_high: np.ndarray = a(0.1)\n"
    "    sigma: np.ndarray = a([0.1])\n"
    "    G: np.ndarray = a([1.0])\n"
    "    bounds: np.ndarray = a([-2.5, 2.5])\n"
    "    loc_dims: tuple = (0,)\n"
    "    goal_center: np.ndarray = a(0.8)\n"
    "    ig_actions: np.ndarray = a([-0.1], [0.0], [0.1])\n"
    "    def drift(self, X): return np.zeros_like(X)\n"
    "    def input_matrix(self, X): return np.ones((X.shape[0], 1, 1))\n"
    "    def measure(self, X, rng): return X + 0.1 * rng.standard_normal(X.shape)\n"
    "    def log_likelihood(self, z, X): return -0.5 * ((z[0] - X[:, 0]) / 0.1) ** 2\n"
    "    def barrier(self, X): return 2.0 - self.margin - X[:, 0]\n"
    "    def barrier_grad(self, X): return -np.ones_like(X)\n"
    "    def barrier_hess(self, X): return np.zeros((X.shape[0], 1, 1))\n"
    "    def in_unsafe(self, X): return X[:, 0] >= 2.0\n"
    "    def goal_margin(self, X): return 0.3 - np.abs(X[:, 0] - 0.8)\n"
    "    def in_goal(self, X): return self.goal_margin(X) > 0\n"
    "    def constrain(self, X): return X\n"
    "    def sample_initial(self, N, rng): return rng.uniform(-1, 1, (N, 1))\n"
    "    def initial_state(self, rng): return np.array([-0.5])\n")


def _margin_world(tmp_path, monkeypatch) -> None:
    import sys

    (tmp_path / "margin_world.py").write_text(_MARGIN)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "margin_world", raising=False)


def test_set_on_a_user_problem_is_checked_like_the_problem(tmp_path, monkeypatch, capsys):
    """A user's field has no declared range: `--set margin=-0.4` made the barrier
    under-approximate the avoid set (h >= 0 at unsafe states, so the safety filter certifies
    them) and the run went on without a word; the factory's problem had passed check_problem."""
    _margin_world(tmp_path, monkeypatch)
    from beliefcert.cli import main

    argv = ["simulate", "--env", "margin_world:Margin", "--controller", "ref+bcbf"]
    assert main(argv + ["--set", "margin=0.2"]) == 0
    capsys.readouterr()
    assert main(argv + ["--set", "margin=-0.4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--set margin=-0.4 is not a valid problem" in err \
        and "under-approximates the avoid set" in err


def test_set_name_on_a_user_problem_is_refused(tmp_path, monkeypatch, capsys):
    """with_overrides says the name is refused unless unchanged, but a user's dataclass
    declares no identity field, so `--set name=x` renamed the problem (its default model
    models/x.pt, its run folder and its results' env)."""
    _margin_world(tmp_path, monkeypatch)
    from beliefcert.cli import main

    argv = ["simulate", "--env", "margin_world:Margin"]
    assert main(argv + ["--set", "name=other"]) == 2
    assert "the name is the environment's identity" in capsys.readouterr().err
    assert main(argv + ["--set", "name=margin-world"]) == 0          # unchanged: fine


# ------------------------------------------------------------------ cached runs of composite figures
def _damage_duration_nan(d):
    d["record"]["metrics"]["duration"] = float("nan")


def _damage_path_text(d):
    d["record"]["metrics"]["path_length"] = "12.5"


def _damage_short_w(d):
    d["record"]["W"] = d["record"]["W"][:-1]


def _damage_mean_list(d):
    d["record"]["mean"] = [[1.0], "x"]


@pytest.mark.parametrize("damage", [_damage_duration_nan, _damage_path_text, _damage_short_w,
                                    _damage_mean_list, "truncated"],
                         ids=["nan-duration", "text-path", "short-W", "bad-mean", "truncated"])
def test_a_damaged_cached_run_is_reported_and_recomputed(tmp_path, damage):
    """A composite figure's cached run (fig-antenna-all, fig-conflict) with a matching key
    was used whatever its record held: a NaN duration or a text path length reached the
    plot (a TypeError traceback from outcome_text's format) or the figure; a truncated file
    was recomputed without a word."""
    import json

    from beliefcert.experiments import Cell
    from beliefcert.experiments.composite import cached_run, check_run_record

    cell = Cell("toy1d", "ref", "ref", {}, {"horizon": 0.3})
    path = tmp_path / "run.json"
    rec, cached = cached_run(path, cell, 3, echo=lambda *_: None)
    assert not cached
    check_run_record(rec)
    good = json.loads(path.read_text())
    if damage == "truncated":
        path.write_text(path.read_text()[:100])
    else:
        bad = json.loads(path.read_text())
        damage(bad)
        path.write_text(json.dumps(bad))
    said = []
    rec2, cached2 = cached_run(path, cell, 3, echo=said.append)
    assert not cached2 and len(said) == 2 and "is unusable" in said[0] and "recomputing" in said[0]

    def timeless(r):                 # the same episode again, but not in the same wall time
        return {**r, "metrics": {k: v for k, v in r["metrics"].items() if k != "wall_time"}}

    assert timeless(rec2) == timeless(good["record"])
    assert timeless(json.loads(path.read_text())["record"]) == timeless(good["record"])
    said.clear()
    assert cached_run(path, cell, 3, echo=said.append) == (rec2, True) and not said


@pytest.mark.parametrize("metrics", [None, 5, {"success": "yes"}, "drop-duration"])
def test_a_figure_json_with_damaged_metrics_is_not_current(tmp_path, metrics):
    """`reproduce all` keeps a single-episode figure whose JSON has the current key, and the
    summary then formats its metrics (outcome_text): a damaged 'metrics' with the right key
    was kept and failed there with a TypeError/KeyError traceback after the run."""
    import json
    import shutil
    from pathlib import Path

    from beliefcert.experiments import FIGURES
    from beliefcert.experiments.runner import figure_is_current

    shipped = Path(__file__).resolve().parents[1] / "results" / "figures"
    for ext in (".png", ".gif", ".json"):
        shutil.copy(shipped / f"fig-uq{ext}", tmp_path / f"fig-uq{ext}")
    assert figure_is_current(FIGURES["fig-uq"], tmp_path)
    js = json.loads((tmp_path / "fig-uq.json").read_text())
    if metrics == "drop-duration":
        js["metrics"].pop("duration")
    else:
        js["metrics"] = metrics
    (tmp_path / "fig-uq.json").write_text(json.dumps(js))
    assert not figure_is_current(FIGURES["fig-uq"], tmp_path)


def test_demo_refuses_an_evaluation_too_large_before_fig_uq(tmp_path, monkeypatch, capsys):
    """`demo --episodes 10000000000000` drew and wrote Fig. UQ first, then the evaluation's
    memory guard refused: an error after part of the work, with a file written."""
    import beliefcert.sim
    from beliefcert.cli import main

    def boom(*a, **k):
        raise AssertionError("simulated although the evaluation cannot run")

    monkeypatch.setattr(beliefcert.sim, "simulate", boom)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--episodes", str(10**13)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs about" in err and not out.exists()


# ------------------------------------------------------------------ sys.exit in a user's module
@pytest.mark.parametrize("source, argv, needle", [
    ("import sys\nsys.exit(0)\n", [], "importing module 'exit_world' called sys.exit(0)"),
    ("import sys\ndef make():\n    sys.exit(0)\n", [], "calling exit_world:make() called sys.exit(0)"),
    (_LATE.replace("raise RuntimeError('drift broke on a state of the run')", "import sys; sys.exit(0)"),
     ["--particles", "40", "--set", "horizon=0.2"], "SystemExit: sys.exit(0) was called (raised in drift"),
], ids=["at-import", "in-the-factory", "during-the-run"])
def test_a_user_module_that_calls_sys_exit_does_not_end_the_command_as_a_success(
        tmp_path, monkeypatch, capsys, source, argv, needle):
    """SystemExit is no Exception: a MODULE:FACTORY module (or its factory, or a member during
    the run) calling sys.exit(0) ended `beliefcert simulate` with status 0 and no output, a
    success with nothing done."""
    import sys

    (tmp_path / "exit_world.py").write_text(source)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "exit_world", raising=False)
    from beliefcert.cli import main

    assert main(["simulate", "--env", "exit_world:make", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err


# ------------------------------------------------------------------ a key given twice
@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--env", "toy1d", "--set", "dt=0.01", "--set", "dt=0.02"],
     "--set dt is given twice, as '0.01' and '0.02'; give it once"),
    (["simulate", "--env", "toy1d", "--set", "horizon=1", "--set", "horizon = 2"], "--set horizon is given twice"),
    (["simulate", "--env", "lightdark", "--controller", "ours", "--opt", "eta=1", "--opt", "eta=2"],
     "--opt eta is given twice"),
    (["simulate", "--env", "lightdark", "--controller", "ours", "--opt", "eta=1", "--eta", "2"],
     "--eta 2.0 and --opt eta=1 name two values"),
    (["simulate", "--env", "lightdark", "--controller", "ours", "--opt", "model=a.pt", "--model", "b.pt"],
     "--model 'b.pt' and --opt model=a.pt name two values"),
], ids=["set", "set-spaced", "opt", "opt-and-flag", "model"])
def test_a_key_given_twice_with_two_values_is_refused(argv, needle, capsys, monkeypatch):
    """The last value silently won (`--set dt=0.01 ... --set dt=0.02` ran with 0.02; a flag
    won over `--opt`), so a command line holding two values ran with one of them unsaid."""
    import beliefcert.sim
    from beliefcert.cli import main

    monkeypatch.setattr(beliefcert.sim, "simulate", lambda *a, **k: pytest.fail("ran"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err


def test_the_same_value_twice_is_not_a_conflict():
    from beliefcert.cli import _kv, _same_option_value

    assert _kv(["dt=0.01", " dt = 0.01"], "--set") == {"dt": "0.01"}
    assert _same_option_value("1", 1.0) and not _same_option_value("2", 1.0)


def test_a_missing_model_of_a_user_problem_gives_advice_that_works(tmp_path):
    """The hint said `beliefcert train --env beacon-world` for a MODULE:FACTORY problem named
    beacon-world: no registered name, so the advised command fails as an unknown
    environment."""
    from beliefcert.errors import CheckpointError
    from beliefcert.learning.checkpoint import load_checkpoint

    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path / "none.pt", _Wrap(problems.make("toy1d"), name="my-world"))
    assert "--env my-world" not in str(err.value)
    assert "is your own problem: train one with `beliefcert train --env MODULE:FACTORY`" in str(err.value)
    with pytest.raises(CheckpointError, match=r"\(train one with `beliefcert train --env toy1d`\)$"):
        load_checkpoint(tmp_path / "none.pt", problems.make("toy1d"))


@pytest.mark.parametrize("kw", [{"beliefs": 10**8}, {"mc": 10**9}], ids=["beliefs", "mc"])
def test_a_decrease_test_too_large_for_memory_is_refused_before_any_episode(kw, monkeypatch):
    """`analyze decrease-test --beliefs 100000000` started ten million episodes while the
    belief pool grew (a copy of the particles at every constrained decision) towards
    terabytes: an out-of-memory kill much later, the run lost; --mc 10**9 allocated its
    (mc, N, n) block only after the episodes."""
    import beliefcert.sim
    from beliefcert.learning.decrease_test import decrease_test

    monkeypatch.setattr(beliefcert.sim, "simulate", lambda *a, **k: pytest.fail("an episode ran"))
    with pytest.raises(InvalidParameterError, match=r"^a decrease test of .* needs about .* of memory"):
        decrease_test("lightdark", **kw)


def test_an_admissibility_trace_too_large_for_memory_is_refused_before_any_episode(monkeypatch):
    """`analyze admissibility --episodes 10000000000000` ran episode after episode, keeping
    every decision's row, towards an out-of-memory kill."""
    import beliefcert.sim
    from beliefcert.learning.admissibility import admissibility_trace

    monkeypatch.setattr(beliefcert.sim, "simulate", lambda *a, **k: pytest.fail("an episode ran"))
    with pytest.raises(InvalidParameterError, match=r"^an admissibility trace of 10,000,000,000,000 "
                                                    r"episodes .* needs about"):
        admissibility_trace("bumper", episodes=10**13, progress=False)


# ------------------------------------------------------------------ a run's member outputs
# A user's problem can pass check_problem on its sample states and misbehave on the run's:
# each member output the library reads per particle is checked where it is read
# (`problem.per_particle`), so the run stops with one line instead of going on wrong.
def _bumper_with(**replace):
    return _Wrap(problems.bumper.Bumper(), **replace)


def test_a_plus_inf_log_likelihood_is_refused_not_turned_into_nan_weights():
    # before: the weights became NaN (a numpy RuntimeWarning) and the belief went on as garbage
    from beliefcert import ParticleBelief
    from beliefcert.errors import NonFiniteError

    inner = problems.bumper.Bumper()

    def ll(z, X):
        out = inner.log_likelihood(z, X)
        out[3] = np.inf
        return out
    p = _bumper_with(log_likelihood=ll)
    rng = np.random.default_rng(0)
    b = ParticleBelief(p, inner.sample_initial(100, rng), rng)
    z = inner.measure(inner.initial_state(rng)[None], rng)[0]
    X0 = b.X.copy()
    with pytest.raises(NonFiniteError, match=r"log_likelihood returned \+inf"):
        b.update(z)
    assert np.array_equal(b.X, X0) and b.n_updates == 0        # nothing half-applied


@pytest.mark.parametrize("member, bad", [
    ("log_likelihood", lambda inner: lambda z, X: inner.log_likelihood(z, X)[:-1]),   # N - 1
    ("log_likelihood", lambda inner: lambda z, X: inner.log_likelihood(z, X)[:, None]),
    ("barrier", lambda inner: lambda X: inner.barrier(X)[:, None]),                   # (N, 1)
    ("constrain", lambda inner: lambda X: inner.constrain(X)[:, :1]),                 # (N, 1)
], ids=["ll-short", "ll-column", "barrier-column", "constrain-column"])
def test_a_member_output_of_the_wrong_shape_is_one_error_naming_it(member, bad):
    # before: N - 1 likelihoods silently dropped a particle at each update; an (N, 1)
    # barrier failed in the BCBF's threshold with a ValueError traceback; an (N, 1)
    # constrain failed in propagate with a broadcasting traceback
    from beliefcert import simulate

    inner = problems.bumper.Bumper(horizon=0.5)
    p = _Wrap(inner, **{member: bad(inner)})
    with pytest.raises(ProblemDefinitionError, match=rf"bumper\.{member} must return an array of shape"):
        simulate(p, "ref+bcbf", seed=0, n_particles=100)


def test_the_batched_training_env_refuses_the_same_outputs():
    from beliefcert.errors import NonFiniteError
    from beliefcert.learning.vec_env import BatchedBeliefEnv

    inner = problems.bumper.Bumper()
    for ll, err in ((lambda z, X: inner.log_likelihood(z, X)[:-1], ProblemDefinitionError),
                    (lambda z, X: np.full(X.shape[0], np.inf), NonFiniteError)):
        env = BatchedBeliefEnv(_bumper_with(log_likelihood=ll), 2, n_particles=200)
        env.seed(0)
        env.reset()
        with pytest.raises(err, match="log_likelihood"):
            for _ in range(50):
                env.step(np.zeros(2, dtype=np.int64))
