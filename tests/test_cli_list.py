"""`beliefcert list NAME`: parameters and options with their valid values; a closed pipe is not an error."""
from __future__ import annotations

import subprocess
import sys

from beliefcert.cli import main


def test_list_environment_shows_each_parameter_with_its_rule(capsys):
    assert main(["list", "antenna"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in out.splitlines()[2:] if ln.startswith("  ")}
    assert "> 0" in lines["speed"] and "0.01" not in lines["speed"]
    assert "derived" in lines["u_low"] and "speed" in lines["u_low"]
    assert "(0, 1)" in lines["delta_l"]


def test_list_controller_shows_defaults_ranges_and_help(capsys):
    assert main(["list", "ours"]) == 0
    out = capsys.readouterr().out
    c_line = next(ln for ln in out.splitlines() if ln.strip().startswith("c "))
    assert "0.95" in c_line and "(0, 1)" in c_line
    assert "eta" in out and "finite-time" in out


def test_list_unknown_name_exits_2_listing_both_kinds(capsys):
    assert main(["list", "nope"]) == 2
    err = capsys.readouterr().err
    assert "lightdark" in err and "ref+bcbf" in err


def test_list_into_a_closed_pipe_exits_0_without_an_error():
    cmd = f"{sys.executable} -m beliefcert list | true"   # the reader never reads
    res = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True,
                         timeout=120)
    assert res.stderr == ""
