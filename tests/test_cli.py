"""Smoke tests of every CLI command (in-process, through `beliefcert.cli.main`)."""
import json

import pytest

from beliefcert.cli import main


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("lightdark", "antenna", "bumper", "space", "toy1d", "ref", "ours", "cpomcpow"):
        assert name in out


def test_help_explains_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("list", "simulate", "evaluate", "bench", "demo"):
        assert cmd in out


def test_simulate_writes_plot_animation_and_json(tmp_path):
    png, gif, js = tmp_path / "a.png", tmp_path / "a.gif", tmp_path / "a.json"
    assert main(["simulate", "--env", "toy1d", "--controller", "ref", "--seed", "1", "--plot", str(png),
                 "--animate", str(gif), "--json", str(js), "--set", "horizon=2"]) == 0
    assert png.stat().st_size > 10_000 and gif.stat().st_size > 10_000
    data = json.loads(js.read_text())
    for key in ("t", "true_state", "mean", "R_eps", "u", "metrics"):
        assert key in data
    assert len(data["t"]) == len(data["R_eps"]) == len(data["u"])


def test_simulate_2d_plot(tmp_path):
    png = tmp_path / "b.png"
    assert main(["simulate", "--env", "bumper", "--plot", str(png), "--set", "horizon=1"]) == 0
    assert png.stat().st_size > 10_000


def test_evaluate_json(tmp_path, capsys):
    js = tmp_path / "e.json"
    assert main(["evaluate", "--env", "lightdark", "--controller", "ref", "--episodes", "3",
                 "--set", "horizon=1", "--json", str(js), "--quiet"]) == 0
    data = json.loads(js.read_text())
    for key in ("env", "controller", "episodes", "seed", "reach", "avoid", "success",
                "path_length_mean", "path_length_std", "per_episode"):
        assert key in data
    assert data["episodes"] == 3 and len(data["per_episode"]) == 3
    for key in ("seed", "reached", "avoided", "success", "path_length", "duration"):
        assert key in data["per_episode"][0]


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--env", "nope"], "valid: antenna"),
    (["simulate", "--env", "lightdark", "--controller", "nope"], "valid:"),
    (["simulate", "--env", "lightdark", "--set", "delta_l=2"], "delta_l"),
    (["simulate", "--env", "lightdark", "--particles", "20"], "too few"),
    (["simulate", "--env", "lightdark", "--set", "bogus=1"], "unknown parameter"),
    (["evaluate", "--env", "lightdark", "--episodes", "0"], "episodes"),
    (["bench", "--only", "nope"], "unknown benchmark"),
])
def test_bad_input_exits_2_with_message(argv, needle, capsys):
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_bench_runs_one_benchmark(tmp_path):
    js = tmp_path / "b.json"
    assert main(["bench", "--only", "pf_step_space_N8000", "--json", str(js)]) == 0
    recs = json.loads(js.read_text())
    assert recs[0]["name"] == "pf_step_space_N8000" and recs[0]["median_s"] > 0


def test_analyze_two_particle(tmp_path, capsys):
    png = tmp_path / "bclf.png"
    assert main(["analyze", "two-particle", "--samples", "300", "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert "W_max" in capsys.readouterr().out


def test_train_smoke(tmp_path):
    out = tmp_path / "ld.pt"
    assert main(["train", "--env", "lightdark", "--steps", "300", "--out", str(out),
                 "--work-dir", str(tmp_path / "run"), "--quiet"]) == 0
    assert out.stat().st_size > 1000
    assert main(["train", "--env", "nope", "--steps", "10", "--quiet"]) == 2


def test_train_guided_smoke_and_guide_errors(tmp_path, capsys):
    out = tmp_path / "ant.pt"
    assert main(["train", "--env", "antenna", "--steps", "300", "--out", str(out), "--guide-prob", "1",
                 "--work-dir", str(tmp_path / "run"), "--quiet"]) == 0
    from beliefcert.learning.checkpoint import load_checkpoint
    cfg = load_checkpoint(out).training["config"]
    assert cfg["guide"] == "range-descent" and cfg["guide_prob"] == 1.0
    assert main(["train", "--env", "antenna", "--steps", "300", "--out", str(tmp_path / "plain.pt"),
                 "--guide", "none", "--work-dir", str(tmp_path / "run2"), "--quiet"]) == 0
    assert load_checkpoint(tmp_path / "plain.pt").training["config"]["guide"] is None
    capsys.readouterr()
    assert main(["train", "--env", "lightdark", "--steps", "10", "--guide", "range-descent",
                 "--out", str(tmp_path / "x.pt"), "--work-dir", str(tmp_path / "run3"), "--quiet"]) == 2
    assert "does not fit" in capsys.readouterr().err
    assert main(["train", "--env", "antenna", "--steps", "10", "--guide", "oracle",
                 "--out", str(tmp_path / "y.pt"), "--work-dir", str(tmp_path / "run4"), "--quiet"]) == 2
    assert "valid: range-descent" in capsys.readouterr().err


def test_bclf_controller_on_space_goal_shares_the_space_model():
    import beliefcert as bc

    tr = bc.simulate(bc.make("space-goal", horizon=0.5), "ref+bclf", seed=0, n_particles=500)
    assert tr.metrics.duration > 0


def test_train_envs_smoke_and_errors(tmp_path, capsys):
    out = tmp_path / "b.pt"
    assert main(["train", "--env", "antenna", "--steps", "300", "--envs", "4", "--out", str(out),
                 "--work-dir", str(tmp_path / "run"), "--quiet"]) == 0
    from beliefcert.learning.checkpoint import load_checkpoint
    assert load_checkpoint(out).training["config"]["n_envs"] == 4
    capsys.readouterr()
    assert main(["train", "--env", "lightdark", "--steps", "10", "--envs", "0",
                 "--out", str(tmp_path / "x.pt"), "--work-dir", str(tmp_path / "r2"), "--quiet"]) == 2
    assert "n_envs" in capsys.readouterr().err
    # a run is resumed with the number of environments it was trained with, or refused
    assert main(["train", "--env", "antenna", "--steps", "400", "--envs", "2", "--resume",
                 "--out", str(out), "--work-dir", str(tmp_path / "run"), "--quiet"]) == 2
    assert "n_envs (recorded 4, asked 2)" in capsys.readouterr().err
