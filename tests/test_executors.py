"""Executors (`beliefcert.executors`): Ray gives the process pool's per-episode results, Ray
is imported only on demand and its absence is a clear error, Ctrl-C leaves nothing behind."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from beliefcert.errors import InvalidParameterError
from beliefcert.evaluate import evaluate
from beliefcert import executors as X

SRC = str(Path(__file__).resolve().parents[1] / "src")
ENV = dict(os.environ, PYTHONPATH=SRC, MPLBACKEND="Agg")

try:
    import ray  # noqa: F401
    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install "
                               "'beliefcert[ray]'); CI installs it with `make test`")


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray instance of 2 CPUs for this module, shut down at the end."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": dict(X.SINGLE_THREAD_ENV, PYTHONPATH=SRC)})
    try:
        yield ray
    finally:
        ray.shutdown()


def _per(res):
    return res.to_json()["per_episode"]


@pytest.fixture(scope="module")
def pool_result():
    return evaluate("lightdark", "ref", episodes=6, seed=11, workers=2)


@needs_ray
def test_ray_gives_the_process_pool_results(ray_local, pool_result):
    res = evaluate("lightdark", "ref", episodes=6, seed=11, workers=2, executor="ray")
    assert _per(res) == _per(pool_result)
    assert res.to_json() == pool_result.to_json()
    assert ray_local.is_initialized()            # an instance it did not start is left running


@needs_ray
def test_ray_results_do_not_depend_on_workers_or_order(ray_local, pool_result):
    inproc = evaluate("lightdark", "ref", episodes=6, seed=11, workers=1)
    assert _per(inproc) == _per(pool_result)
    with X.make_executor("ray") as ex:            # one executor serves several evaluations
        a = evaluate("lightdark", "ref", episodes=6, seed=11, executor=ex)
        b = evaluate("lightdark", "ref", episodes=4, seed=11, executor=ex)
    assert _per(a) == _per(pool_result)
    assert _per(b) == _per(pool_result)[:4]       # episode i's seed does not depend on K
    other = evaluate("lightdark", "ref", episodes=6, seed=12, workers=2, executor="ray")
    assert _per(other) != _per(pool_result)


@needs_ray
def test_a_ray_stream_resumes_on_the_local_executor(ray_local, pool_result, tmp_path):
    f = tmp_path / "r.jsonl"
    evaluate("lightdark", "ref", episodes=3, seed=11, executor="ray", stream=tmp_path / "x.jsonl")
    full = evaluate("lightdark", "ref", episodes=6, seed=11, executor="ray", stream=f)
    lines = f.read_text().splitlines()
    f.write_text("\n".join(lines[:4]) + "\n")       # header + 3 of the 6 episodes
    res = evaluate("lightdark", "ref", episodes=6, seed=11, stream=f)
    assert _per(res) == _per(full) == _per(pool_result)


def test_the_worker_stack_is_built_once_per_process():
    spec = X.EvalSpec(env="lightdark", env_overrides={}, controller="ref", options={},
                      n_particles=None, seed=0)
    first = X._ray_worker_state(spec)
    assert X._ray_worker_state(spec) is first
    other = X.EvalSpec(env="lightdark", env_overrides={}, controller="ref", options={},
                       n_particles=None, seed=0)
    assert X._ray_worker_state(other) is not first     # a new evaluation builds its own
    i, m = X._ray_episode(spec, 2)
    from beliefcert.evaluate import episode_seed
    assert i == 2 and m.seed == episode_seed(0, 2)


def test_missing_ray_is_a_clear_error(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)        # `import ray` raises ImportError
    with pytest.raises(InvalidParameterError, match=r"needs Ray.*beliefcert\[ray\]"):
        evaluate("lightdark", "ref", episodes=2, seed=0, executor="ray")
    from beliefcert.cli import main
    assert main(["evaluate", "--env", "lightdark", "--episodes", "2", "--executor", "ray",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "beliefcert[ray]" in err and "Traceback" not in err


def test_bad_executor_arguments_fail_before_the_work():
    with pytest.raises(InvalidParameterError, match="executor must be one of"):
        evaluate("lightdark", "ref", episodes=2, executor="dask")
    with pytest.raises(InvalidParameterError, match="needs the ray executor"):
        evaluate("lightdark", "ref", episodes=2, address="head:6379")
    from beliefcert.cli import main
    assert main(["reproduce", "table-comparison-ours", "--address", "head:6379"]) == 2


def test_ray_is_imported_only_when_asked_for():
    code = ("import sys, beliefcert, beliefcert.cli, beliefcert.executors\n"
            "from beliefcert.evaluate import evaluate\n"
            "evaluate('lightdark', 'ref', episodes=2, seed=0, workers=2)\n"
            "assert 'ray' not in sys.modules, 'ray imported'\n")
    r = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr


def _session_processes(sid: int) -> list[str]:
    left = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                fields = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid:
                left.append(d)
    return left


@needs_ray
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_with_ray_is_one_line_and_leaves_nothing(tmp_path):
    f = tmp_path / "c.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "beliefcert", "evaluate", "--env", "lightdark",
                          "--episodes", "200", "--seed", "3", "--executor", "ray", "--workers",
                          "2", "--stream", str(f), "--quiet"], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.time()
    while time.time() - t0 < 120:
        if p.poll() is not None:
            pytest.fail(f"ended early: {p.communicate()}")
        if f.exists() and len(f.read_text().splitlines()) >= 3:
            break
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert err.strip() == "interrupted", err
    lines = f.read_text().splitlines()
    assert 3 <= len(lines) < 201 and all(json.loads(x) for x in lines)
    deadline = time.time() + 60                    # Ray's own processes take a while to go
                                                   # when the cores are busy
    while _session_processes(p.pid) and time.time() < deadline:
        time.sleep(0.2)
    assert _session_processes(p.pid) == []         # no raylet, no worker left


@needs_ray
def test_address_joins_a_running_cluster(ray_local, pool_result, tmp_path):
    """`--address` connects to a running Ray (here the fixture's instance, as a cluster head)
    instead of starting one, and leaves that cluster running."""
    address = ray_local.get_runtime_context().gcs_address
    js = tmp_path / "a.json"
    r = subprocess.run([sys.executable, "-m", "beliefcert", "evaluate", "--env", "lightdark",
                        "--episodes", "6", "--seed", "11", "--executor", "ray", "--address",
                        address, "--quiet", "--json", str(js)], env=ENV, capture_output=True,
                       text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert json.loads(js.read_text())["per_episode"] == _per(pool_result)
    assert ray_local.is_initialized() and ray_local.cluster_resources().get("CPU") == 2


def test_an_unreachable_address_fails_at_once(capsys):
    pytest.importorskip("ray", reason="ray is not installed")
    from beliefcert.cli import main
    t0 = time.time()
    assert main(["evaluate", "--env", "lightdark", "--episodes", "2", "--executor", "ray",
                 "--address", "127.0.0.1:1", "--quiet"]) == 2
    assert time.time() - t0 < 30
    assert "cannot reach a Ray cluster at '127.0.0.1:1'" in capsys.readouterr().err


@needs_ray
def test_a_seed_sweep_on_ray_trains_what_a_local_run_trains(ray_local, tmp_path):
    import torch

    from beliefcert.learning.sweep import train_sweep
    from beliefcert.learning.train import train

    r = train_sweep("lightdark", "0,1", steps=200, out=tmp_path / "m" / "ld.pt",
                    select_seeds=[1000], select_episodes=1, work_root=tmp_path / "runs",
                    executor="ray", progress=False, eval_every=0)
    assert r.report["executor"] == "ray" and [c["seed"] for c in r.report["candidates"]] == [0, 1]
    here = train("lightdark", steps=200, seed=1, out=tmp_path / "here.pt",
                 work_dir=tmp_path / "here", progress=False, eval_every=0)
    a = torch.load(here.path, weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "m" / "ld-s1.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
