"""Seed sweeps (`beliefcert.learning.sweep`): seeds trained in parallel into separate run
folders and checkpoints, the model selected on the named evaluation seeds, and recorded."""
import json
import shutil
from types import SimpleNamespace

import pytest
import torch

from beliefcert.errors import InvalidParameterError
from beliefcert.learning import sweep
from beliefcert.learning.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    r = sweep.train_sweep("lightdark", "0-1", steps=300, out=root / "m" / "ld.pt",
                          select_seeds="1000,2000", select_episodes=2, work_root=root / "runs",
                          progress=False, eval_every=0)
    return root, r


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def test_each_seed_trains_into_its_own_folder_and_checkpoint(swept):
    root, r = swept
    c0, c1 = root / "m" / "ld-s0.pt", root / "m" / "ld-s1.pt"
    assert load_checkpoint(c0).meta["training"]["seed"] == 0
    assert load_checkpoint(c1).meta["training"]["seed"] == 1
    w0, w1 = _weights(c0), _weights(c1)
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)       # really two runs
    for s in (0, 1):
        assert (root / "runs" / f"s{s}" / "state.json").is_file()
        assert load_checkpoint(root / "m" / f"ld-s{s}.pt").meta["training"]["steps"] == 300


def test_the_selection_is_recorded_and_honest(swept):
    root, r = swept
    rep = json.loads((root / "m" / "ld-selection.json").read_text())
    assert rep == r.report
    assert rep["select_seeds"] == [1000, 2000] and rep["select_episodes"] == 2
    assert rep["controller"] == "ours" and [c["seed"] for c in rep["candidates"]] == [0, 1]
    chosen = root / "m" / "ld.pt"
    meta = load_checkpoint(chosen).meta
    assert meta["selection"]["select_seeds"] == [1000, 2000]
    assert meta["selection"]["chosen_seed"] == r.chosen_seed == rep["chosen_seed"]
    w, wc = _weights(chosen), _weights(root / "m" / f"ld-s{r.chosen_seed}.pt")
    assert all(torch.equal(w[k], wc[k]) for k in w)
    # the reported scores are what an evaluation of the candidate on those seeds gives
    from beliefcert.evaluate import evaluate
    cand = rep["candidates"][1]
    res = evaluate("lightdark", "ours", episodes=2, seed=2000, options={"model": cand["path"]})
    assert cand["evaluations"][1] == {"seed": 2000, "reach": res.reach, "avoid": res.avoid,
                                      "success": res.success}


def test_the_best_candidate_on_the_named_seeds_wins(swept, tmp_path, monkeypatch):
    root, _ = swept
    paths = {}
    for s in (3, 4, 5):
        paths[s] = tmp_path / f"c{s}.pt"
        shutil.copy(root / "m" / f"ld-s{s % 2}.pt", paths[s])
    monkeypatch.setattr(sweep, "_train_local", lambda jobs, say: [
        {"seed": j["seed"], "path": str(paths[j["seed"]]), "steps": 1, "wall_time_s": 0.0}
        for j in jobs])
    # success (by candidate, selection seed): 4 is best on average though worst on seed 7;
    # 3 and 5 tie on success, 5 has the higher reach
    table = {(3, 7): (0.5, 0.5), (3, 8): (0.0, 0.5), (4, 7): (0.0, 1.0), (4, 8): (1.0, 1.0),
             (5, 7): (0.25, 0.9), (5, 8): (0.25, 0.9)}
    seen = []

    def fake_evaluate(env, controller, *, episodes, seed, options, **kw):
        cand = next(s for s, p in paths.items() if str(p) == options["model"])
        seen.append((cand, seed, episodes, controller))
        success, reach = table[(cand, seed)]
        return SimpleNamespace(success=success, reach=reach, avoid=1.0)

    import sys
    monkeypatch.setattr(sys.modules["beliefcert.evaluate"], "evaluate", fake_evaluate)
    out = tmp_path / "best.pt"
    r = sweep.train_sweep("lightdark", [3, 4, 5], out=out, select_seeds=[7, 8], select_episodes=3,
                          controller="ref+bclf", progress=False)
    assert r.chosen_seed == 4
    assert sorted(seen) == sorted((c, s, 3, "ref+bclf") for c in (3, 4, 5) for s in (7, 8))
    assert load_checkpoint(out).meta["selection"]["chosen_seed"] == 4
    del table[(4, 7)], table[(4, 8)]
    r = sweep.train_sweep("lightdark", [3, 5], out=out, select_seeds=[7, 8], select_episodes=3,
                          progress=False)
    assert r.chosen_seed == 5                                   # success tie: higher reach


@pytest.mark.parametrize("text, seeds", [("0-3", [0, 1, 2, 3]), ("0,2,5", [0, 2, 5]),
                                         ("0-2, 7", [0, 1, 2, 7]), ("12", [12])])
def test_parse_seeds(text, seeds):
    assert sweep.parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["3-1", "a", "1,1", "", "-1", "0-2,1", "1.5", "0-100000"])
def test_parse_seeds_refuses(text):
    with pytest.raises(InvalidParameterError, match="--seeds"):
        sweep.parse_seeds(text)


@pytest.mark.parametrize("argv", [
    ["--seeds", "0-1", "--select-episodes", "0"],
    ["--select-seeds", "5"],                          # a selection without a sweep
    ["--executor", "ray"],                            # one run is trained here
    ["--seeds", "0-1", "--select-controller", "ref"],  # ref takes no checkpoint
    ["--seeds", "0-1", "--select-seeds", "x"],
])
def test_cli_sweep_arguments_fail_before_training(argv, tmp_path, capsys):
    from beliefcert.cli import main
    assert main(["train", "--env", "lightdark", "--steps", "10", "--out",
                 str(tmp_path / "x.pt"), *argv]) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
