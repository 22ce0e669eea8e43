"""Command line: ``beliefcert list | simulate | evaluate | bench | demo`` (and more).

Thin over the library: every command builds typed objects and calls one library function.
Unknown names and invalid values exit with status 2 and a message listing what is valid.

Nothing is lost and nothing runs in vain:

* every output (``--json``, ``--plot``, ``--animate``, ``--out``, ``--work-dir``) is checked
  *before* the work (writable place, supported format: `beliefcert.io.plot_formats`, `ANIMATION_FORMATS`),
  and written atomically (temporary file + rename) afterwards; no two outputs name one file
  and no output names a file the command reads (``--model``, ``--stream``; `_check_files`);
* numeric flags are parsed strictly (integers as integers, floats finite) and range-checked
  (seeds in [0, 2**63 - 1], counts >= 1) before the command starts; a ``--set``/``--opt``
  key given twice with two values is refused (`_kv`), an array value is a JSON list
  (``--set bounds=[[-3,3]]``, `beliefcert.validate.finite_array`);
* a ``--env MODULE:FACTORY`` problem is checked when loaded and again with its ``--set``
  overrides (`load_factory`, `_check_overridden`); an exception (or ``sys.exit``) raised
  in its own code during the run is one line naming the member and its file:line
  (`_raised_in_user_problem`), one raised in ours stays a traceback (a bug);
* `beliefcert.BeliefCertError` -> exit 2 with one line; Ctrl-C -> ``interrupted``, exit 130;
  an operating-system error (reading an input, or writing after the preflight: a full
  disk) or a `MemoryError` (an allocation no guard of `beliefcert.resources` foresaw)
  -> one line, exit 2;
* warnings (e.g. a capped worker count) are printed as one ``beliefcert: warning:`` line.
"""
from __future__ import annotations

import argparse
import os
import json
import math
import sys
import warnings

import numpy as np

from . import validate
from .errors import BeliefCertError, InvalidParameterError
from .io import (ANIMATION_FORMATS, atomic_write_text, check_distinct_files, check_output_dir,
                 check_output_path, plot_formats)

EPILOG = """examples:
  beliefcert list
  beliefcert simulate --env toy1d --controller ref --plot toy.png
  beliefcert simulate --env bumper --controller ours --plot run.png --animate run.gif
  beliefcert evaluate --env lightdark --controller ours --episodes 100 --workers 2 --json out.json
  beliefcert evaluate --env antenna --controller ours --stream ant.jsonl   (rerun to resume)
  beliefcert reproduce table-comparison --workers 2
  beliefcert reproduce table-comparison --executor ray --address HEAD:6379
  beliefcert train --env lightdark --steps 120000
  beliefcert train --env antenna --seeds 0-3 --select-seeds 1000,2000 --select-episodes 20
  beliefcert simulate --env mypkg.world:make_world --controller ref+bcbf   (your own problem)
  beliefcert analyze two-particle --plot bclf.png
  beliefcert analyze decrease-test --env lightdark --json dec.json
  beliefcert analyze admissibility --env bumper --bclf asymptotic --c 0.9999 --episodes 20
  beliefcert bench --only pf_step
"""


# ------------------------------------------------------------------------ helpers
def _kv(items: list[str] | None, what: str) -> dict:
    """``KEY=VALUE`` items as a dict (keys with ``-`` read as ``_``).  A key given twice
    with two values is refused: which one was meant is a guess (the last silently won:
    ``--set dt=0.01 ... --set dt=0.02``); the same value twice is fine."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise BeliefCertError(f"{what} must look like KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        k, v = k.strip().replace("-", "_"), v.strip()
        if k in out and out[k] != v:
            raise InvalidParameterError(f"{what} {k} is given twice, as {validate.shown(out[k])} "
                                        f"and {validate.shown(v)}; give it once")
        out[k] = v
    return out


def _finite_float(text: str) -> float:
    """argparse type: a finite float ('nan' and 'inf' are refused at parse time)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def _check_plot(path: str | None, flag: str) -> None:
    if path is not None:
        check_output_path(path, what=flag, suffixes=plot_formats())


def _check_args(args) -> None:
    """Range checks of the numeric flags every command shares, before any work."""
    if getattr(args, "seed", None) is not None:
        validate.seed(args.seed, "--seed")
    for flag in ("episodes", "workers", "particles", "samples", "steps", "select_episodes"):
        value = getattr(args, flag, None)
        if value is not None:
            validate.count(f"--{flag.replace('_', '-')}", value)
    if getattr(args, "record_particles", None) is not None:
        validate.count("--record-particles", args.record_particles, lo=0)


#: the flags that name a file or folder (``dest`` names)
PATH_FLAGS = ("json", "plot", "animate", "stream", "readme", "model", "out", "work_dir", "results")


def _check_files(args) -> None:
    """The file flags of one command, before any work: none is empty (``--model ""``, e.g.
    from an unset shell variable, silently meant the shipped model), and the files are
    distinct (`beliefcert.io.check_distinct_files`): no two outputs (``--json``, ``--plot``,
    ``--animate``, ``--stream``, ``--readme``) name one file, and none names the checkpoint
    the command reads (``--model`` or ``--opt model``) or its ``--stream``."""
    given = {f"--{flag.replace('_', '-')}": getattr(args, flag, None) for flag in PATH_FLAGS}
    if getattr(args, "opt", None) and "model" in _kv(args.opt, "--opt"):
        given["--opt model"] = _kv(args.opt, "--opt")["model"]
    for flag, value in given.items():
        if isinstance(value, str) and not value.strip():
            raise InvalidParameterError(f"{flag}: empty path; name a file, or leave the flag "
                                        f"out for its default")
    outputs = {flag: given[flag] for flag in ("--json", "--plot", "--animate", "--stream", "--readme")}
    model = given.get("--opt model", given["--model"])
    check_distinct_files(outputs, {"--model": model, "--stream": given["--stream"]})


def _controller_flags() -> dict:
    """``{option: (Option, [controllers])}``: the controller options that have their own flag
    (declared with ``cli=True`` in `beliefcert.control.options`; one declaration per flag)."""
    from .control import registry
    from .control.options import cli_flags

    classes = {}
    for name in registry.names():
        try:
            classes[name] = registry.spec(name).options_class
        except ImportError:        # a controller whose optional dependency is missing
            continue
    return cli_flags(classes)


def _controller_options(args) -> dict:
    """``--opt KEY=VALUE`` and the option flags; an option given both ways with two values
    is refused (the flag silently won over ``--opt``)."""
    opts = _kv(args.opt, "--opt")
    for key in _controller_flags():
        value = getattr(args, key, None)
        if value is not None:
            if key in opts and not _same_option_value(opts[key], value):
                flag = "--" + key.replace("_", "-")
                raise InvalidParameterError(f"{flag} {value!r} and --opt {key}="
                                            f"{opts[key]} name two values; give it once")
            opts[key] = value
    return opts


def _same_option_value(text: str, value) -> bool:
    """Whether ``--opt key=TEXT`` says what a flag's parsed ``value`` says (1.0 and '1')."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            return float(text) == float(value)
        except ValueError:
            return False
    return str(value) == text


def _add_env_ctrl(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", required=True, metavar="NAME|MODULE:FACTORY", help=ENV_HELP)
    p.add_argument("--controller", default="ref", help="controller name (default: ref; see `beliefcert list`)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--particles", type=int, default=None, metavar="N",
                   help="number of particles (default: the environment's)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override an environment parameter, e.g. --set horizon=5 (repeatable)")
    g = p.add_argument_group("controller options (each flag names the controllers that accept "
                             "it; `beliefcert list NAME` shows all of a controller's options)")
    for key, (opt, controllers) in _controller_flags().items():
        kw: dict = {"dest": key, "default": None,
                    "help": f"{opt.help} [{', '.join(controllers)}]".replace("%", "%%")}
        if opt.choices is not None:
            kw["choices"] = opt.choices
        elif opt.type is float:
            kw["type"] = _finite_float
        elif opt.type is int:
            kw["type"] = int
        g.add_argument("--" + key.replace("_", "-"), **kw)
    g.add_argument("--opt", action="append", metavar="KEY=VALUE", help="any controller option")


def _add_executor(p: argparse.ArgumentParser, what: str = "episodes") -> None:
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help=f"where the {what} run: local (this machine: a process pool) or ray "
                        f"(Ray tasks; needs pip install 'beliefcert[ray]'); default local")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster address (e.g. HEAD:6379 or auto; with --executor ray; "
                        "default: start a local Ray instance)")


def _executor_args(args) -> dict:
    from .executors import check_executor

    name, address = check_executor(args.executor, args.address)
    return {"executor": name, "address": address}


ENV_HELP = ("environment: a registered name (see `beliefcert list`) or MODULE:FACTORY, a "
            "function or class of your own module called with no arguments that returns a "
            "problem (e.g. mypkg.world:make_world; a module path importable from the current "
            "directory or PYTHONPATH, not a file path). Importing MODULE runs its code: only "
            "name modules you trust. --set overrides apply to dataclass problems")


def load_factory(text: str):
    """The problem of ``--env MODULE:FACTORY``: import MODULE (`importlib`; the current
    directory is put on `sys.path` as ``python -m`` does, also for the console script), call
    FACTORY with no arguments and check the result (`check_problem`: the contract, the
    avoid-set over-approximation, the declared fast paths).  Every failure is an
    `InvalidParameterError` naming the module or attribute (the CLI exits 2).  Importing the
    module runs its code: that is what ``--env MODULE:FACTORY`` asks for."""
    import importlib

    from .errors import ProblemDefinitionError
    from .problem import ReachAvoidProblem, check_problem

    module, _, attr = text.partition(":")
    module, attr = module.strip(), attr.strip()
    if not module or not attr or ":" in attr or "/" in module or "\\" in module \
            or module.endswith(".py") or not all(p.isidentifier() for p in module.split(".")) \
            or not all(p.isidentifier() for p in attr.split(".")):
        raise InvalidParameterError(
            f"--env {text!r}: expected a registered name or MODULE:FACTORY with a dotted module "
            f"path (e.g. mypkg.world:make_world), not a file path")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise InvalidParameterError(
            f"--env {text!r}: cannot import module {module!r} ({exc}); it must be importable "
            f"from the current directory or PYTHONPATH") from None
    except SystemExit as exc:
        raise InvalidParameterError(f"--env {text!r}: importing module {module!r} called "
                                    f"{_exit_text(exc)} (a script, not a module of problems?)"
                                    ) from None
    except Exception as exc:
        raise InvalidParameterError(
            f"--env {text!r}: importing module {module!r} failed: {type(exc).__name__}: {exc}"
        ) from None
    obj = mod
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise InvalidParameterError(
                f"--env {text!r}: module {module!r} has no attribute {attr!r}") from None
        except Exception as exc:            # a module __getattr__ or a property that raises
            raise InvalidParameterError(f"--env {text!r}: reading {module}:{attr} failed: "
                                        f"{type(exc).__name__}: {exc}") from None
    if not callable(obj):
        raise InvalidParameterError(f"--env {text!r}: {module}:{attr} is not callable (a "
                                    f"factory or class returning a problem)")
    try:
        problem = obj()
    except BeliefCertError:
        raise
    except SystemExit as exc:
        raise InvalidParameterError(f"--env {text!r}: calling {module}:{attr}() called "
                                    f"{_exit_text(exc)}; a factory returns a problem") from None
    except Exception as exc:
        raise InvalidParameterError(
            f"--env {text!r}: calling {module}:{attr}() failed: {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(problem, ReachAvoidProblem):
        raise InvalidParameterError(
            f"--env {text!r}: {module}:{attr}() returned {type(problem).__name__}, not a "
            f"problem (beliefcert.problem.ReachAvoidProblem)")
    try:
        check_problem(problem)
    except ProblemDefinitionError as exc:
        raise InvalidParameterError(f"--env {text!r}: {module}:{attr}() is not a valid "
                                    f"problem: {exc}") from None
    except SystemExit as exc:
        raise InvalidParameterError(f"--env {text!r}: a member of {module}:{attr}() called "
                                    f"{_exit_text(exc)} during the problem's check") from None
    return problem


def _exit_text(exc: SystemExit) -> str:
    """``sys.exit(CODE)`` as the user's code called it: a SystemExit that left the CLI ended
    the command silently with the code it named (``sys.exit(0)``: success, no work done)."""
    return f"sys.exit({exc.code!r})"


def _env(args):
    """``--env``: a registered name, or (when it contains ':') a user's ``MODULE:FACTORY``
    problem (`load_factory`), loaded once per command."""
    if not isinstance(args.env, str) or ":" not in args.env:
        return args.env
    cached = getattr(args, "_env_object", None)
    if cached is None:
        cached = load_factory(args.env)
        overrides = _kv(getattr(args, "set", None), "--set")
        if overrides:
            _check_overridden(args.env, cached, overrides)
        args._env_object = cached
    return cached


def _check_overridden(text: str, problem, overrides: dict) -> None:
    """``--set`` on a ``MODULE:FACTORY`` problem: the problem with the overrides passes
    `check_problem` as the factory's problem did.  A user's field has no declared range (only
    its type and finiteness are checked), so an override can break the contract: a barrier
    margin set below zero made the barrier under-approximate the avoid set, and the run went
    on without a word (the safety filter then certifies states that are unsafe)."""
    from .errors import ProblemDefinitionError
    from .evaluate import make_problem
    from .problem import check_problem

    shown_set = " ".join(f"--set {k}={v}" for k, v in overrides.items())
    shown_set = shown_set if len(shown_set) <= 120 else shown_set[:117] + "..."
    try:
        check_problem(make_problem(problem, overrides))
    except ProblemDefinitionError as exc:
        raise InvalidParameterError(f"--env {text!r} with {shown_set} is not a valid "
                                    f"problem: {exc}") from None


def _problem(args):
    from .evaluate import make_problem

    return make_problem(_env(args), _kv(args.set, "--set"))


# ------------------------------------------------------------------------ commands
def cmd_list(args) -> int:
    from . import problems
    from .control import registry

    if args.name is not None:        # `list ""` (an unset variable) is no name, not "all"
        return _list_one(args.name)
    print("environments:")
    for name, summary in problems.summaries().items():
        print(f"  {name:<12} {summary}")
    print("\ncontrollers:")
    for name in registry.names():
        s = registry.spec(name)
        try:
            opts = ", ".join(sorted(s.options)) or "-"
        except ImportError as exc:  # a controller whose optional dependency is missing
            opts = f"(unavailable: {exc})"
        print(f"  {name:<10} {s.summary}\n  {'':<10} options: {opts}")
    print("\n`beliefcert list NAME` shows one environment's parameters or one controller's "
          "options with their valid values")
    return 0


def _list_one(name: str) -> int:
    """The parameters of one environment or the options of one controller, with valid values."""
    from . import problems
    from .control import registry
    from .errors import UnknownNameError
    from .problem import describe_parameters
    from .spec import describe_declarations

    if name in problems.names():
        print(f"{name}: {problems.summaries()[name]}\nparameters (--set KEY=VALUE):")
        for key, value, rule in describe_parameters(problems.make(name)):
            shown = np.array2string(np.asarray(value), threshold=8, precision=4) \
                if isinstance(value, np.ndarray) else repr(value)
            print(f"  {key:<16} = {shown:<24} {rule}")
        print("declares (beliefcert.spec):")
        for key, text in describe_declarations(problems.make(name)):
            print(f"  {key:<16} {text}")
        return 0
    if name in registry.names():
        s = registry.spec(name)
        cls = s.options_class
        print(f"{name}: {s.summary}\noptions ({cls.__name__}; --opt KEY=VALUE, or the flag shown):")
        for key, opt in sorted(s.options.items()):
            flag = f"  [--{key.replace('_', '-')}]" if opt.cli else ""
            print(f"  {key:<18} default {opt.default!r:<10} {opt.describe()}{flag}\n"
                  f"  {'':<18} {opt.help}")
        for old, new in sorted(cls.renamed.items()):
            print(f"  {old:<18} renamed: now {new}")
        if not s.options:
            print("  (none)")
        return 0
    raise UnknownNameError("environment or controller", name, problems.names() + registry.names())


def cmd_simulate(args) -> int:
    from .sim import simulate

    if args.json is not None:
        check_output_path(args.json, what="--json")
    _check_plot(args.plot, "--plot")
    if args.animate is not None:
        check_output_path(args.animate, what="--animate", suffixes=ANIMATION_FORMATS)
        if args.record_particles == 0:
            raise InvalidParameterError("--animate needs particle snapshots; --record-particles "
                                        "must be >= 1, got 0")
    problem = _problem(args)
    record = args.record_particles if (args.plot or args.animate) else 0
    traj = simulate(problem, args.controller, seed=args.seed, n_particles=args.particles,
                    controller_options=_controller_options(args), record_particles=record)
    m = traj.metrics
    print(f"{problem.name} / {traj.controller} seed={args.seed}: reached={m.reached} avoided={m.avoided} "
          f"success={m.success} path={m.path_length:.2f} duration={m.duration:.2f}s ({m.terminated}) "
          f"recoveries={m.n_recoveries} infeasible={m.n_infeasible} wall={m.wall_time:.2f}s")
    if args.json:
        _write(args.json, json.dumps(traj.to_json(), indent=1))
    if args.plot:
        from .plots import plot_episode

        plot_episode(traj, args.plot)            # written atomically by plots.py
        print(f"wrote {args.plot}")
    if args.animate:
        from .plots import animate_episode

        animate_episode(traj, args.animate)
        print(f"wrote {args.animate}")
    return 0


def cmd_evaluate(args) -> int:
    from .evaluate import evaluate

    if args.json is not None:
        check_output_path(args.json, what="--json")
    if args.restart_stream and args.stream is None:
        raise InvalidParameterError("--restart-stream needs --stream FILE")
    res = evaluate(_env(args), args.controller, episodes=args.episodes, seed=args.seed,
                   workers=args.workers, n_particles=args.particles,
                   options=_controller_options(args), env_overrides=_kv(args.set, "--set"),
                   progress=not args.quiet, stream=args.stream,
                   restart_stream=args.restart_stream, **_executor_args(args))
    out = res.to_json()
    pl, sd = out["path_length_mean"], out["path_length_std"]
    pl_text = "n/a" if pl is None else f"{pl:.2f} +- {sd:.2f}"
    print(f"{res.env} / {args.controller}: episodes={res.episodes} reach={res.reach:.3f} "
          f"avoid={res.avoid:.3f} success={res.success:.3f} path_length(successful)={pl_text} "
          f"[reach_first={res.reach_first:.3f}: entered the goal before any unsafe state, at any time]")
    if args.json:
        _write(args.json, json.dumps(out, indent=1))
    return 0


def cmd_bench(args) -> int:
    from . import bench

    if args.json is not None:
        check_output_path(args.json, what="--json")
    if args.only is not None and any(not name.strip() for name in args.only):
        raise InvalidParameterError("--only: empty benchmark name (it would select every "
                                    "benchmark); give names or prefixes")
    records = bench.run(args.only, None)
    if args.json:
        _write(args.json, json.dumps(records, indent=2, default=str))
    return 0


def cmd_reproduce(args) -> int:
    from .experiments import COMPOSITES, FIGURES, TABLES, names
    from .experiments.runner import markdown, reproduce

    if args.name == "list":
        print("\n".join(["all"] + names()))
        return 0
    if args.readme is not None and args.name != "all":
        raise InvalidParameterError("--readme applies to `reproduce all` only")
    if args.results is not None and args.name != "fig-boxplot":
        raise InvalidParameterError("--results applies to fig-boxplot only")
    kw = {"episodes": args.episodes, "only": args.only}       # a figure refuses both
    ex = _executor_args(args)
    if args.name in TABLES or args.name == "all":
        kw.update(workers=args.workers, seed=args.seed, **ex)
    elif ex["executor"] != "local":
        raise InvalidParameterError(f"{args.name} is a figure (run here); --executor applies to tables")
    elif args.name in COMPOSITES:
        kw.update(workers=args.workers, results=args.results)
    if args.readme is not None:
        from .experiments.summary import read_readme

        check_output_path(args.readme, what="--readme")
        read_readme(args.readme)              # exists, UTF-8, has blocks: before the run
    res = reproduce(args.name, args.out, **kw)
    if "rows" in res and args.name in TABLES:
        print(markdown(res, TABLES.get(args.name)))
    if args.readme is not None:
        from .experiments.summary import update_readme
        changed = update_readme(args.readme, args.out)
        print(f"{args.readme}: generated blocks {'updated' if changed else 'already current'}")
    print(f"results in {args.out}/")
    return 0


def cmd_train(args) -> int:
    from .learning.train import train

    ex = _executor_args(args)
    if args.seeds is None:
        for flag in ("select_seeds", "select_episodes", "select_controller"):
            if getattr(args, flag) is not None:
                raise InvalidParameterError(f"--{flag.replace('_', '-')} applies to a seed sweep "
                                            f"(--seeds)")
        if ex["executor"] != "local":
            raise InvalidParameterError("--executor ray trains a seed sweep (--seeds); one "
                                        "training run uses this machine")
    else:
        return _cmd_train_sweep(args, ex)
    if args.out is not None:
        check_output_path(args.out, what="--out")
    if args.work_dir is not None:
        check_output_dir(args.work_dir, what="--work-dir")
    extra = {}
    if args.guide is not None:
        extra["guide"] = None if args.guide.lower() == "none" else args.guide
    if args.guide_prob is not None:
        extra["guide_prob"] = args.guide_prob
    if args.envs is not None:
        extra["n_envs"] = args.envs
    r = train(_env(args), steps=args.steps, seed=args.seed, out=args.out, resume=args.resume,
              work_dir=args.work_dir, progress=not args.quiet, **extra)
    print(f"wrote {r.path}: {r.env}, {r.steps} steps, seed {r.seed}, {r.wall_time_s:.0f} s")
    return 0


def _cmd_train_sweep(args, ex: dict) -> int:
    from .learning.sweep import parse_seeds, train_sweep

    if ":" in args.env:
        raise InvalidParameterError(f"--seeds sweeps a registered environment (a name); --env "
                                    f"{args.env!r} is a MODULE:FACTORY problem: train it without "
                                    f"--seeds, or register it (beliefcert.problems.register)")
    seeds = parse_seeds(args.seeds, "--seeds")
    select = parse_seeds(args.select_seeds if args.select_seeds is not None else "1000",
                         "--select-seeds")
    extra = {}
    if args.guide is not None:
        extra["guide"] = None if args.guide.lower() == "none" else args.guide
    if args.guide_prob is not None:
        extra["guide_prob"] = args.guide_prob
    if args.envs is not None:
        extra["n_envs"] = args.envs
    r = train_sweep(args.env, seeds, steps=args.steps, out=args.out, select_seeds=select,
                    select_episodes=20 if args.select_episodes is None else args.select_episodes,
                    controller=args.select_controller or "ours", resume=args.resume,
                    work_root=args.work_dir, progress=not args.quiet, **ex, **extra)
    print(f"wrote {r.path}: {args.env} seed {r.chosen_seed} chosen (success "
          f"{r.report['success']:.3f} on selection seeds {r.report['select_seeds']}); report "
          f"{r.report_path}")
    return 0


def cmd_analyze(args) -> int:
    if args.json is not None:
        check_output_path(args.json, what="--json")
    if args.what == "admissibility":
        return _analyze_admissibility(args)
    if args.episodes is not None or args.controller is not None:
        raise InvalidParameterError("--episodes and --controller are for 'analyze admissibility'")
    if args.what == "decrease-test":
        return _analyze_decrease(args)
    for flag in ("env", "beliefs", "mc", "subsets", "z", "bclf", "terminal"):
        if getattr(args, flag) is not None:
            raise InvalidParameterError(f"--{flag} is for 'analyze decrease-test' (the "
                                        "two-particle analysis has its own system)")
    from .learning.two_particle import analyze

    _check_plot(args.plot, "--plot")
    res = analyze(args.model, plot=args.plot, json_path=args.json,
                  n=10_000 if args.samples is None else args.samples,
                  eta=0.4 if args.eta is None else args.eta, c=args.c, seed=args.seed)
    print(res.markdown())
    for f in (args.plot, args.json):
        if f:
            print(f"wrote {f}")
    return 0


def _analyze_decrease(args) -> int:
    """``analyze decrease-test``: the BCLF decrease test against Monte Carlo."""
    from .control.lyapunov import SUBSETS
    from .learning.decrease_test import DEFAULT_BELIEFS, DEFAULT_MC, DEFAULT_Z, decrease_test

    if args.env is None:
        raise InvalidParameterError("analyze decrease-test needs --env NAME (lightdark, "
                                    "antenna, bumper, space, ...)")
    for flag in ("plot", "samples"):
        if getattr(args, flag) is not None:
            raise InvalidParameterError(f"--{flag} is for 'analyze two-particle'")
    if args.subsets is None:
        views = [SUBSETS] + [k for k in (0, 16) if k != SUBSETS]
    else:
        views = [_subset(v, args.subsets) for v in args.subsets.split(",")]
    for flag in ("beliefs", "mc"):
        if getattr(args, flag) is not None:
            validate.count(f"--{flag}", getattr(args, flag), lo=2 if flag == "mc" else 1)
    res = decrease_test(_env(args), beliefs=args.beliefs or DEFAULT_BELIEFS, mc=args.mc or DEFAULT_MC,
                        seed=args.seed, subsets=views, condition=args.bclf or "finite",
                        eta=1.5 if args.eta is None else args.eta,
                        c=0.95 if args.c is None else args.c, model=args.model,
                        z=DEFAULT_Z if args.z is None else args.z, progress=not args.quiet,
                        terminal_zero=args.terminal != "network",
                        json_path=args.json)
    print(res.markdown())
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _analyze_admissibility(args) -> int:
    """``analyze admissibility``: the Q gap of u_ref against the decrease condition's slack."""
    from .learning.admissibility import admissibility_trace

    if args.env is None:
        raise InvalidParameterError("analyze admissibility needs --env NAME (e.g. bumper)")
    for flag in ("plot", "samples", "beliefs", "mc", "subsets", "z", "terminal"):
        if getattr(args, flag) is not None:
            raise InvalidParameterError(f"--{flag} is not an option of 'analyze admissibility'")
    controller = args.controller or "ours"
    opts = {}
    if controller != "sc":
        opts["bclf"] = args.bclf or "finite"
        if args.c is not None:
            opts["c"] = args.c
        if args.eta is not None:
            opts["eta"] = args.eta
    elif args.bclf or args.c is not None or args.eta is not None:
        raise InvalidParameterError("sc has no decrease condition: --bclf, --c and --eta do not apply")
    if args.model is not None:
        opts["model"] = args.model
    res = admissibility_trace(_env(args), controller, episodes=20 if args.episodes is None else args.episodes,
                              seed=args.seed, options=opts, progress=not args.quiet,
                              json_path=args.json)
    print(res.markdown())
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _subset(part: str, text: str) -> int:
    """One view of ``--subsets`` (`validate.integer`: '²' or a 5000-digit number is refused
    with the rule, not a ValueError)."""
    try:
        return validate.integer("--subsets", part, lo=0)
    except InvalidParameterError:
        raise InvalidParameterError(f"--subsets must be integers >= 0 separated by commas "
                                    f"(0 = all particles), got {validate.shown(text)}") from None


def cmd_demo(args) -> int:
    """The main job on its defaults: Fig. UQ and a small evaluation of each controller."""
    out = check_output_dir(args.out, what="--out")
    from .control import registry
    from .evaluate import evaluate
    from .plots import plot_episode
    from .sim import simulate
    from . import problems

    from .experiments import FIGURES

    controllers = [c.strip() for c in args.controllers.split(",")]
    for ctrl in controllers:
        registry.spec(ctrl)                      # unknown names fail now, not after Fig. UQ
    from . import resources
    for env in ("lightdark", "antenna"):         # so does an evaluation too large for memory
        resources.check_evaluation(problems.make(env), args.episodes,
                                   resources.worker_count(args.workers, args.episodes),
                                   in_process=args.workers == 1)
    out.mkdir(parents=True, exist_ok=True)

    uq = FIGURES["fig-uq"]
    traj = simulate(problems.make(uq.env), uq.controller, seed=uq.seed, record_particles=200)
    plot_episode(traj, str(out / "toy1d_uq.png"))
    print(f"wrote {out / 'toy1d_uq.png'} (Fig. UQ: R_0.1 and the empirical std over time)")
    rows = []
    for env in ("lightdark", "antenna"):
        for ctrl in controllers:
            res = evaluate(env, ctrl, episodes=args.episodes, seed=0, workers=args.workers, progress=True)
            rows.append((env, ctrl, res.reach, res.avoid, res.success))
            traj = simulate(problems.make(env), ctrl, seed=1, record_particles=300)
            plot_episode(traj, str(out / f"{env}_{ctrl.replace('+', '_')}.png"))
    print(f"\n{'env':<10} {'controller':<10} {'reach':>6} {'avoid':>6} {'success':>8}   ({args.episodes} episodes)")
    for env, ctrl, r, a, s in rows:
        print(f"{env:<10} {ctrl:<10} {r:6.2f} {a:6.2f} {s:8.2f}")
    print(f"plots in {out}/")
    return 0


def _write(path: str, text: str) -> None:
    atomic_write_text(path, text)
    print(f"wrote {path}")


# ------------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="beliefcert",
        description="Certificate-based belief-space control for reach-avoid POMDPs "
                    "(particle-filter belief, conformal R_eps, BCLF information gathering, "
                    "BCBF safety filter, constrained-MCTS baselines).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("list", help="list environments and controllers (with their options)",
                       description="List the environments and controllers; with NAME, one "
                                   "environment's parameters or one controller's options, each "
                                   "with its default and valid values.")
    p.add_argument("name", nargs="?", default=None, metavar="NAME",
                   help="an environment or controller name (optional)")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("simulate", help="run one episode; optional plot, animation and JSON",
                       description="Run one closed-loop episode. The JSON holds the episode metrics "
                                   "and the time series t, true_state, mean, R_eps, u.")
    _add_env_ctrl(p)
    p.add_argument("--plot", metavar="FILE.png", help="figure: true path, particles, sets, R_eps over time")
    p.add_argument("--animate", metavar="FILE.gif", help="animation of the belief")
    p.add_argument("--json", metavar="FILE", help="write metrics and time series as JSON")
    p.add_argument("--record-particles", type=int, default=300, metavar="K",
                   help="particles kept per record for plots/animations (default 300)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("evaluate", help="Monte Carlo evaluation over many episodes",
                       description="Run K episodes with seeds from SeedSequence(seed).spawn(K); "
                                   "identical results for any --workers.")
    _add_env_ctrl(p)
    p.add_argument("--episodes", type=int, default=100, metavar="K", help="number of episodes (default 100)")
    p.add_argument("--workers", type=int, default=1, metavar="W", help="worker processes (default 1)")
    p.add_argument("--json", metavar="FILE", help="write the summary and per-episode results")
    p.add_argument("--stream", metavar="FILE.jsonl", default=None,
                   help="append one JSON line per finished episode (with a header recording the "
                        "configuration); rerunning the same command resumes from it")
    p.add_argument("--restart-stream", action="store_true",
                   help="if --stream holds another configuration's (or damaged) results, move it "
                        "aside to FILE.old-N and start over (default: refuse, exit 2)")
    _add_executor(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("bench", help="run the benchmarks (benchmarks/bench_*.py)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="only these benchmarks (name or prefix)")
    p.add_argument("--json", metavar="FILE", help="write the records as a JSON list")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("reproduce", help="regenerate a table or figure of the paper",
                       description="Run a named experiment (`beliefcert reproduce list` lists them) "
                                   "and write JSON, a Markdown table and plots to --out; `all` runs "
                                   "every table and figure into --out (figures in --out/figures) "
                                   "and writes --out/summary.md.")
    p.add_argument("name", help="experiment name, 'all', or 'list'")
    p.add_argument("--episodes", type=int, default=None, help="episodes per cell (default: the paper's 100)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default 0)")
    p.add_argument("--out", default="out/reproduce", help="output folder (default out/reproduce)")
    p.add_argument("--only", nargs="+", metavar="TEXT",
                   help="only the cells whose env/controller/label contains one of these strings")
    p.add_argument("--results", metavar="DIR", default=None,
                   help="fig-boxplot: the folder holding the cached table-bumper cells "
                        "(default: the parent of --out)")
    p.add_argument("--readme", metavar="FILE", default=None,
                   help="all: rewrite the generated results blocks of this README from --out")
    _add_executor(p, "episodes of a table")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("train", help="learn a BCLF by DQN (resumable, periodic evaluation)",
                       description="Train the belief CLF of an environment (Section 'Learning a "
                                   "Belief CLF'); ENV is an environment name or 'two-particle'.")
    p.add_argument("--env", required=True, metavar="NAME|MODULE:FACTORY",
                   help="environment name, two-particle, or MODULE:FACTORY (a problem of your "
                        "own, as for simulate: importing MODULE runs its code; trains with the "
                        "config its train_config() declares, else the default TrainConfig); "
                        "not with --seeds")
    p.add_argument("--steps", type=int, default=None, help="environment steps (default: the shipped model's)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default=None, help="checkpoint path (default models/<env>.pt)")
    p.add_argument("--resume", action="store_true", help="continue the run kept in --work-dir")
    p.add_argument("--work-dir", default=None, help="run folder (default runs/train-<env>-s<seed>)")
    p.add_argument("--guide", default=None,
                   help="heuristic that takes a share of the exploratory actions (guided "
                        "exploration: 'range-descent'; 'none' = plain epsilon-greedy; default: "
                        "the environment's config, range-descent on antenna)")
    p.add_argument("--guide-prob", type=_finite_float, default=None,
                   help="share of exploratory actions the guide takes, in [0, 1] (default 0.5)")
    p.add_argument("--envs", type=int, default=None, metavar="B",
                   help="episodes stepped together in one batched belief environment (default "
                        "1: one BeliefEnv); the gradient updates per collected transition stay "
                        "those of the config, so B mainly speeds up the environment side")
    p.add_argument("--seeds", default=None, metavar="SEEDS",
                   help="train these seeds in parallel (0-3 or 0,2,5) into <out stem>-s<seed>.pt "
                        "and copy the best (closed-loop success on --select-seeds) to --out")
    p.add_argument("--select-seeds", default=None, metavar="SEEDS",
                   help="evaluation seeds of the selection (default 1000; keep them apart from "
                        "the seeds you report on)")
    p.add_argument("--select-episodes", type=int, default=None, metavar="K",
                   help="episodes per selection seed (default 20)")
    p.add_argument("--select-controller", default=None, metavar="NAME",
                   help="controller scored in the selection (default ours)")
    _add_executor(p, "seeds of a sweep (and its selection episodes)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("analyze", help="BCLF analyses: two-particle (Fig. BCLF, Table "
                       "BCLFConditions), decrease-test (prediction vs Monte Carlo) or "
                       "admissibility (room the decrease condition leaves u_ref)",
                       description="two-particle: the two-particle BCLF analysis (Section "
                                   "'Analysis of Theoretical Properties'). decrease-test: the "
                                   "BCLF's admissibility verdicts E W_b(F(b,u)) = (r - Q)/gamma "
                                   "against a Monte Carlo estimate over closed-loop beliefs. "
                                   "admissibility: at every IG decision of closed-loop episodes, "
                                   "the Q gap of u_ref's nearest input against the largest gap "
                                   "the decrease condition admits (docs/bclf.md).")
    p.add_argument("what", choices=("two-particle", "decrease-test", "admissibility"),
                   help="the analysis to run")
    p.add_argument("--controller", default=None, choices=("ours", "ref+bclf", "sc"),
                   help="admissibility: the BCLF controller (default ours)")
    p.add_argument("--episodes", type=int, default=None,
                   help="admissibility: closed-loop episodes (default 20)")
    p.add_argument("--env", default=None, metavar="NAME|MODULE:FACTORY",
                   help="decrease-test: the environment (its shipped BCLF unless --model)")
    p.add_argument("--model", default=None, help="checkpoint (default models/two-particle.pt, "
                   "or the environment's shipped model)")
    p.add_argument("--plot", metavar="FILE.png", help="two-particle: plot of W_b over (x1, x2) with its sub-zero set")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--samples", type=int, default=None, help="two-particle: sampled beliefs (default 10000)")
    p.add_argument("--beliefs", type=int, default=None,
                   help="decrease-test: closed-loop beliefs (default 40)")
    p.add_argument("--mc", type=int, default=None,
                   help="decrease-test: Monte Carlo next beliefs per belief and input (default 32)")
    p.add_argument("--subsets", default=None, metavar="K[,K...]",
                   help="decrease-test: views of the network to compare, 0 = all particles, K = "
                        "mean over K training-size subsets; the first is the JSON's headline "
                        "(default: the controller's default view, then the other of 0 and 16)")
    p.add_argument("--z", type=_finite_float, default=None,
                   help="decrease-test: a pair is clear-cut when |MC - threshold| > z SE (default 3)")
    p.add_argument("--bclf", choices=("finite", "asymptotic"), default=None,
                   help="decrease-test, admissibility: the decrease condition (default finite)")
    p.add_argument("--terminal", choices=("zero", "network"), default=None,
                   help="decrease-test: W_b of a next belief with R_eps <= 0 - zero (the "
                        "terminal target of training, default) or the network's value")
    p.add_argument("--eta", type=_finite_float, default=None,
                   help="finite-time coefficient (default 0.4 two-particle, 1.5 decrease-test)")
    p.add_argument("--c", type=_finite_float, default=None,
                   help="asymptotic coefficient (default c_min two-particle, 0.95 decrease-test)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="decrease-test: no progress bars")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("demo", help="the main job on its defaults (what `make demo` runs)")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per evaluation (default 20)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--controllers", default="ref,ref+bcbf,ref+bclf,ours",
                   help="comma-separated controllers (default ref,ref+bcbf,ref+bclf,ours)")
    p.set_defaults(func=cmd_demo)
    return ap


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"beliefcert: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (0 ok, 2 bad input or an operating-system
    error, 130 interrupted).  argparse itself exits 2 on a malformed flag."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    for tok in argv:      # argparse turns "--flag=--" into [] and skips the flag's type check
        if isinstance(tok, str) and tok.startswith("-") and tok.partition("=")[2] == "--":
            parser.error(f"argument {tok.partition('=')[0]}: '--' is not a value")
        if isinstance(tok, str) and "\0" in tok:   # (a shell cannot pass one; a caller can)
            parser.error(f"argument {tok!r} contains a NUL character")
    args = parser.parse_args(argv)
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        try:
            _check_args(args)
            _check_files(args)
            status = int(_run(args) or 0)
            sys.stdout.flush()      # a closed pipe shows here, inside the handlers below
            return status
        except BeliefCertError as exc:
            print(f"beliefcert: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            # silence before the traceback goes (its half-built objects die with it)
            hook, sys.unraisablehook = sys.unraisablehook, _ignore_unraisable
        except BrokenPipeError:     # `beliefcert list | head`: the reader left, not an error
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        except OSError as exc:      # e.g. an input file name too long, a full disk
            print(f"beliefcert: error: {exc}", file=sys.stderr)
            return 2
        except MemoryError as exc:  # a size no guard foresaw (beliefcert.resources)
            print(f"beliefcert: error: out of memory ({validate.shown(str(exc), 160)}); use "
                  f"fewer particles, episodes, workers or views (--opt subsets)", file=sys.stderr)
            return 2
        except (Exception, SystemExit) as exc:   # raised by a --env MODULE:FACTORY problem?
            where = _raised_in_user_problem(args, exc)
            if where is None:
                raise               # ours: a bug, with its traceback
            if isinstance(exc, SystemExit):   # it would end the command silently, status CODE
                text = f"{_exit_text(exc)} was called"
            else:
                text = " ".join(str(exc).split()) or "no details"
                text = text if len(text) <= 160 else text[:157] + "..."
            print(f"beliefcert: error: --env {args.env!r}: the problem's own code raised "
                  f"{type(exc).__name__}: {text} ({where}) on a state of the run (the check "
                  f"at load time, beliefcert.problem.check_problem, samples states)",
                  file=sys.stderr)
            return 2
    # only a Ctrl-C gets here: every other path of the try returns
    _drop_interrupted_objects(hook)
    print("interrupted", file=sys.stderr)
    return 130


def _run(args):
    """``args.func(args)``, with an exception raised while a Ctrl-C was being handled turned
    back into the Ctrl-C: matplotlib's PillowWriter, stopped in its first frame, raises
    IndexError from its cleanup (``self._frames[0]``), which replaced the KeyboardInterrupt
    and printed a traceback instead of ``interrupted``."""
    try:
        return args.func(args)
    except Exception as exc:
        if _during_interrupt(exc):
            raise KeyboardInterrupt from exc
        raise


def _user_problem_files(problem) -> set[str]:
    """The source files of a user's problem: the modules of its class and of the classes it
    derives from, beliefcert's own and the standard library's left out."""
    import inspect

    own = os.path.dirname(os.path.abspath(__file__))
    stdlib = os.path.dirname(os.path.abspath(os.__file__))
    files = set()
    for cls in type(problem).__mro__:
        try:
            f = inspect.getsourcefile(cls) or inspect.getfile(cls)
        except (TypeError, OSError):
            continue
        f = os.path.abspath(f)
        if not f.startswith((own + os.sep, stdlib + os.sep)):
            files.add(f)
    return files


def _raised_in_user_problem(args, exc: BaseException) -> str | None:
    """Where ``exc`` was raised when it was raised in the code of the ``--env MODULE:FACTORY``
    problem of this command (a member that fails on a state the load-time check did not
    sample), as ``"raised in NAME, FILE:LINE"``; else None (our code: a bug, shown with its
    traceback).  A worker process's exception carries its traceback as text (the
    ``__cause__`` that `concurrent.futures` attaches), which is searched the same way."""
    import re
    import traceback

    problem = getattr(args, "_env_object", None)
    if problem is None:
        return None
    files = _user_problem_files(problem)
    if not files:
        return None
    found = None
    for f in traceback.extract_tb(exc.__traceback__):
        if os.path.abspath(f.filename) in files:
            found = (f.name, f.filename, f.lineno)
    remote = exc.__cause__
    if found is None and remote is not None and type(remote).__name__ == "_RemoteTraceback":
        for m in re.finditer(r'File "([^"]+)", line (\d+), in (\S+)', str(remote)):
            if os.path.abspath(m.group(1)) in files:
                found = (m.group(3), m.group(1), int(m.group(2)))
    if found is None:
        return None
    name, filename, lineno = found
    return f"raised in {name}, {os.path.basename(filename)}:{lineno}"


def _during_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in ``exc``'s chain of causes and contexts."""
    seen = set()
    e = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _ignore_unraisable(_unraisable) -> None:
    pass


def _drop_interrupted_objects(hook) -> None:
    """Free what a Ctrl-C left half-built, without its ``__del__`` noise.

    A Ctrl-C can land inside a constructor (seen: inside ``tqdm.__init__``, before it set
    ``pos``); the half-built object lives on in the traceback and its ``__del__`` later prints
    "Exception ignored in ... Traceback" to stderr.  The traceback is gone once the ``except``
    block has ended, so the unraisable hook is silenced inside that block and, after a
    collection here has ended objects caught in cycles, restored to ``hook`` so an in-process
    caller keeps its own."""
    import gc

    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook


if __name__ == "__main__":
    sys.exit(main())
