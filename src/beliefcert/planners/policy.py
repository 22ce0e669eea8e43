"""The planners as information-gathering layers of a `ControlStack` (registry entries).

`TreePlanner` adapts a planning function ``plan(model, particles, rng, config, tau) ->
PlanInfo`` to the `InfoPolicy` protocol: every ``dt`` seconds the simulator calls ``act``
with the outer particle filter; the planner searches from its particles, returns the chosen
action as the held input, and spends the cost budget
``tau <- max(0, (tau - C(a)) / gamma) + eps``.  Choosing *stop* ends an MCTS episode; since
the simulator owns the episode, the planner then holds u = 0 until the simulator ends it
(timeout, or the belief entering S_b).  Randomness comes only from the generator passed to
`reset` (the episode's controller stream), so a seed fixes every action; a wall-clock
``time_limit`` trades that reproducibility for a bounded planning time.

Options left at ``None`` (queries, depth, budget, gamma; the leaf at ``auto``) resolve from the
problem's `PlannerSettings` (`beliefcert.planners.settings.planner_settings`): the defaults for
any problem, or what the problem declares (Lightdark and Antenna declare the paper's
comparison settings, Jamgochian et al.'s hyperparameters).
"""
from __future__ import annotations

import numpy as np

from ..control.registry import Option
from ..control.types import ControlStack, Decision
from ..errors import InvalidParameterError
from .generative import KERNELS, GenerativeModel, generative_model
from .settings import planner_settings
from .tree import SearchConfig, update_budget

DEFAULT_DT = 0.1   #: the planning step of the authors' scripts (the paper also runs dt = 1)
#: largest accepted queries per planning call and tree depth (the planners preallocate
#: queries x depth particle slots)
MAX_QUERIES = 1_000_000
MAX_DEPTH = 100


def flag(value) -> bool:
    """A boolean option: True/False, 1/0, or the strings 1/true/yes/on and 0/false/no/off."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("1", "true", "yes", "on"):
            return True
        if v in ("0", "false", "no", "off"):
            return False
        raise ValueError(value)
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    raise ValueError(value)


COMMON_OPTIONS = {
    "dt": Option(float, DEFAULT_DT, "planning time step [s] > 0, a whole multiple of the "
                 "problem's dt (the paper compares 1 and 0.1); the planner re-plans every dt, the "
                 "outer filter still updates at the sensor rate", lo=0.0, hi=1e6, lo_open=True),
    "queries": Option(int, None, "simulations per planning call, in [1, 1e6] (default: the "
                      "problem's planner settings; paper 1e4 Lightdark / 1e3 Antenna, else 1e3)",
                      lo=1, hi=MAX_QUERIES),
    "depth": Option(int, None, "max tree depth in [1, 100] (default: the problem's planner "
                    "settings; paper 10 Lightdark / 20 Antenna, else 10)", lo=1, hi=MAX_DEPTH),
    "c": Option(float, 90.0, "UCB exploration constant >= 0", lo=0.0),
    "k_obs": Option(float, 5.0, "progressive widening k > 0: a new child while #children <= k n^alpha",
                    lo=0.0, lo_open=True),
    "alpha_obs": Option(float, 1.0 / 15, "progressive widening alpha in [0, 1)", lo=0.0, hi=1.0,
                        hi_open=True),
    "dual_step": Option(float, 0.5, "constant dual-ascent step size on lambda, >= 0", lo=0.0),
    "budget": Option(float, None, "expected discounted cost budget tau_0 >= 0 (default: the "
                     "problem's planner settings; 0.5 Lightdark, else 0)", lo=0.0),
    "budget_eps": Option(float, 1e-3, "eps >= 0 added to the budget after every real step", lo=0.0),
    "gamma": Option(float, None, "discount per planning step in (0, 1) (default: the problem's "
                    "planner settings; 0.99 Antenna, else 0.95)", lo=0.0, hi=1.0, lo_open=True,
                    hi_open=True),
    "cost": Option(str, "indicator", "cost per step: indicator of S_a, or depth inside S_a",
                   choices=("indicator", "depth")),
    "leaf": Option(str, "auto", "leaf estimator (auto: the problem's planner settings; the "
                   "anchors' choice on Lightdark / Antenna, else zero)",
                   choices=("auto", "zero", "true-cost", "heuristic", "random")),
    "stop": Option(flag, True, "offer the terminal stop action where the problem's planner "
                 "settings have one (Lightdark, Antenna)"),
    "time_limit": Option(float, 0.0, "wall-clock budget per planning call [s], >= 0; 0 = none", lo=0.0),
    "kernel": Option(str, "auto", "generative model: auto (the problem's compiled kernel where it "
                     "declares one, else the generic model from its contract), generic, or "
                     "compiled", choices=KERNELS),
}


class TreePlanner:
    """`InfoPolicy` wrapper of a constrained tree-search planning function."""

    def __init__(self, name: str, plan, model: GenerativeModel, config: SearchConfig, *,
                 budget_eps: float = 1e-3, build=None):
        self.name = name
        self.plan = plan
        self.model = model
        self.config = config
        self.budget_eps = float(budget_eps)
        self._build = build            #: problem -> GenerativeModel (for reset on another problem)
        self._problem = None
        self.rng: np.random.Generator | None = None
        self.tau = model.budget
        self.stopped = False
        self.last: object = None       #: PlanInfo of the latest call
        self.trace: list = []          #: (t, action, lam, tau, queries, elapsed) per call

    def reset(self, problem, rng: np.random.Generator) -> None:
        if self._build is not None and self._problem is not None and problem is not self._problem:
            self.model = self._build(problem)
        self._problem = problem
        self.rng = rng
        self.tau = self.model.budget
        self.stopped = False
        self.last = None
        self.trace = []

    def act(self, belief, u_ref: np.ndarray, t: float) -> Decision:
        m = self.model
        if self.stopped:
            return Decision(np.zeros(m.actions.shape[1]), mode="stopped")
        if self.rng is None:
            raise InvalidParameterError(f"{self.name}: call reset(problem, rng) before act")
        info = self.plan(m, belief.X, self.rng, self.config, self.tau)
        a = info.action
        self.trace.append((float(t), a, info.lam, self.tau, info.queries, info.elapsed))
        self.tau = update_budget(self.tau, float(info.C[a]), m.gamma, self.budget_eps)
        self.last = info
        if a == m.stop:
            self.stopped = True
            return Decision(np.zeros(m.actions.shape[1]), mode="stop")
        return Decision(m.actions[a].astype(float).copy(), mode="plan")


def search_config(name: str, model: GenerativeModel, problem, opts: dict) -> SearchConfig:
    """The `SearchConfig` of planner ``name``: ``opts`` where given, else the problem's
    `PlannerSettings` (queries, depth, leaf)."""
    paper = planner_settings(problem)
    leaf = opts.get("leaf", "auto")
    if leaf in (None, "auto"):
        leaf = (model.default_leaf or {}).get(name, "zero")
    fields = dict(
        queries=int(opts["queries"] if opts.get("queries") is not None else paper.queries),
        depth=int(opts["depth"] if opts.get("depth") is not None else paper.depth),
        c=float(opts.get("c", 90.0)), k_obs=float(opts.get("k_obs", 5.0)),
        alpha_obs=float(opts.get("alpha_obs", 1.0 / 15)),
        dual_step=float(opts.get("dual_step", 0.5)), leaf=leaf,
        time_limit=float(opts.get("time_limit", 0.0)))
    if "final_tol" in opts:
        fields["final_tol"] = float(opts["final_tol"])
    if "n_belief" in opts:
        fields["n_belief"] = int(opts["n_belief"])
    return SearchConfig(**fields)


def make_stack(name: str, plan, problem, options: dict, table: dict) -> ControlStack:
    """The ControlStack of a planner with the given (possibly partial) options."""
    unknown = set(options) - set(table)
    if unknown:
        raise InvalidParameterError(
            f"controller {name!r} has no option {sorted(unknown)[0]!r}; valid: {', '.join(sorted(table))}")
    from ..control.registry import check_options

    options = check_options(table, name, **options)   # also when called directly from Python
    opts = {k: o.default for k, o in table.items()}
    opts.update({k: v for k, v in options.items() if v is not None})
    opts["stop"] = flag(opts["stop"])
    dt = float(opts["dt"])

    def build(p):
        return generative_model(p, dt, cost=opts["cost"], stop=opts["stop"],
                                gamma=opts.get("gamma"), budget=opts.get("budget"),
                                kernel=opts.get("kernel", "auto"))

    model = build(problem)
    config = search_config(name, model, problem, opts)
    planner = TreePlanner(name, plan, model, config, budget_eps=float(opts["budget_eps"]),
                          build=build)
    return ControlStack(name=name, ig=planner, filter=None, ig_period=dt, options=opts)
