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

Options (`beliefcert.control.options.PlannerOptions`) left at ``None`` (queries, depth,
budget, gamma; the leaf at ``auto``) resolve from the problem's `PlannerSettings` (`beliefcert.planners.settings.planner_settings`): the defaults for
any problem, or what the problem declares (Lightdark and Antenna declare the paper's
comparison settings, Jamgochian et al.'s hyperparameters).
"""
from __future__ import annotations

import numpy as np

from ..control.options import (DEFAULT_DT, MAX_DEPTH, MAX_QUERIES, PlannerOptions,  # noqa: F401
                               flag)
from ..control.types import ControlStack, Decision
from ..errors import InvalidParameterError
from .generative import GenerativeModel, generative_model
from .settings import planner_settings
from .tree import SearchConfig, update_budget

# The planners' options (dt, queries, depth, ucb_c, ...) are declared once, in
# `beliefcert.control.options.PlannerOptions` (and its CPOMCPOW / CPFT-DPW subclasses).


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


def search_config(name: str, model: GenerativeModel, problem, o: PlannerOptions) -> SearchConfig:
    """The `SearchConfig` of planner ``name``: the options where given, else the problem's
    `PlannerSettings` (queries, depth, leaf).  Every `SearchConfig` field the options
    dataclass has is handed over under its own name (``ucb_c``, ``k_obs``, ...)."""
    paper = planner_settings(problem)
    fields = {f: getattr(o, f) for f in SearchConfig.__dataclass_fields__ if hasattr(o, f)}
    leaf = o.leaf
    if leaf in (None, "auto"):
        leaf = (model.default_leaf or {}).get(name, "zero")
    fields.update(queries=int(o.queries if o.queries is not None else paper.queries),
                  depth=int(o.depth if o.depth is not None else paper.depth), leaf=leaf)
    return SearchConfig(**fields)


def make_stack(name: str, plan, problem, o: PlannerOptions) -> ControlStack:
    """The ControlStack of a planner with the given (validated) options."""
    dt = float(o.dt)

    def build(p):
        return generative_model(p, dt, **o.model_kwargs())

    model = build(problem)
    config = search_config(name, model, problem, o)
    planner = TreePlanner(name, plan, model, config, budget_eps=float(o.budget_eps), build=build)
    return ControlStack(name=name, ig=planner, filter=None, ig_period=dt, options=o.as_dict())
