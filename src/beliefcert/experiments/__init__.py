"""Named experiment configurations: one per table or figure of the paper's evaluation.

``beliefcert reproduce NAME`` runs one (see `runner`).  Each `Table` is a list of `Cell`s,
each cell one `evaluate` call; the result is written as JSON and as a Markdown table.  A
`Figure` is one episode (plot, animation, JSON); a `Composite` is a figure of several runs or
of cached results (`composite`: fig-conflict, fig-boxplot, fig-antenna-all, fig-envs).
``beliefcert reproduce all`` runs `ALL` in order and writes ``summary.md`` (`summary`).
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Cell:
    """One evaluated (environment, controller, options) combination."""

    env: str
    controller: str
    label: str                                  #: column label in the table
    options: dict = field(default_factory=dict)
    env_overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    cells: tuple
    episodes: int = 100
    paper: dict = field(default_factory=dict)   #: (env, label) -> (reach, avoid, success) of the paper
    #: what the three numbers of ``paper`` are (table-bumper: reach, avoid, path length)
    paper_fields: tuple = ("reach", "avoid", "success")


@dataclass(frozen=True)
class Figure:
    name: str
    title: str
    env: str
    controller: str
    seed: int = 0
    options: dict = field(default_factory=dict)
    env_overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Composite:
    """A figure made of several runs or of cached results (`composite`): ``kind`` is
    ``conflict``, ``boxplot``, ``panels``, ``envs`` or ``example`` (a script of examples/ run
    through its ``reproduce(out, episodes, progress)``); ``params`` are the kind's settings."""

    name: str
    title: str
    kind: str
    seed: int = 0
    params: dict = field(default_factory=dict)


_MCTS = [("cpomcpow", "CPOMCPOW"), ("cpft-dpw", "CPFT-DPW")]


def _comparison_cells(env: str) -> list[Cell]:
    cells = []
    dts = (1.0, 0.1) if env == "lightdark" else (0.1,)
    # the MCTS outer particle filter: 1e3 particles on Lightdark, 1e4 on Antenna (anchors note)
    mcts_env = {} if env == "lightdark" else {"n_particles": 10000}
    for ctrl, label in _MCTS:
        for dt in dts:
            cells.append(Cell(env, ctrl, f"{label} (dt={dt:g})", {"dt": dt}, mcts_env))
    for ctrl, label in (("ref", "u_ref"), ("ref+bcbf", "u_ref+BCBF"), ("ref+bclf", "u_ref+BCLF"),
                        ("ours", "Ours")):
        cells.append(Cell(env, ctrl, label))
    return cells


PAPER_COMPARISON = {
    ("lightdark", "CPOMCPOW (dt=1)"): (0.72, 0.69, 0.40), ("lightdark", "CPOMCPOW (dt=0.1)"): (0.52, 0.86, 0.47),
    ("lightdark", "CPFT-DPW (dt=1)"): (0.90, 0.35, 0.35), ("lightdark", "CPFT-DPW (dt=0.1)"): (0.66, 0.79, 0.56),
    ("lightdark", "u_ref"): (0.51, 1.0, 0.51), ("lightdark", "u_ref+BCBF"): (0.51, 1.0, 0.51),
    ("lightdark", "u_ref+BCLF"): (1.0, 0.03, 0.03), ("lightdark", "Ours"): (0.99, 1.0, 0.99),
    ("antenna", "CPOMCPOW (dt=0.1)"): (0.0, 1.0, 0.0), ("antenna", "CPFT-DPW (dt=0.1)"): (0.0, 0.99, 0.0),
    ("antenna", "u_ref"): (0.53, 0.37, 0.33), ("antenna", "u_ref+BCBF"): (0.05, 0.98, 0.05),
    ("antenna", "u_ref+BCLF"): (0.97, 0.41, 0.40), ("antenna", "Ours"): (0.95, 0.98, 0.95),
}

PAPER_BUMPER = {  # Table PLA_singlecol_PL: reach, avoid, path length mean
    ("bumper", "SC"): (0.95, 0.97, 7.54),
    ("bumper", "c=0.9"): (0.80, 0.97, 7.38), ("bumper", "c=0.95"): (0.77, 0.97, 7.32),
    ("bumper", "c=0.99"): (0.89, 0.87, 4.43), ("bumper", "c=0.9999"): (0.74, 0.91, 3.65),
    ("bumper", "eta=2"): (0.96, 0.97, 7.19), ("bumper", "eta=1"): (0.96, 0.97, 7.12),
    ("bumper", "eta=0.4"): (0.97, 0.88, 4.22), ("bumper", "eta=0.1"): (0.82, 0.89, 3.07),
}


def _bumper_cells() -> list[Cell]:
    cells = [Cell("bumper", "sc", "SC")]
    for c in (0.9, 0.95, 0.99, 0.9999):
        cells.append(Cell("bumper", "ours", f"c={c:g}", {"bclf": "asymptotic", "c": c}))
    for eta in (2.0, 1.0, 0.4, 0.1):
        cells.append(Cell("bumper", "ours", f"eta={eta:g}", {"bclf": "finite", "eta": eta}))
    return cells


TABLES: dict[str, Table] = {
    "table-comparison": Table(
        "table-comparison", "Table comparison_detailed: reach / avoid / success over 100 episodes",
        tuple(_comparison_cells("lightdark") + _comparison_cells("antenna")), paper=PAPER_COMPARISON),
    "table-comparison-ours": Table(
        "table-comparison-ours", "Table comparison_detailed, our four architecture variants only",
        tuple(c for c in _comparison_cells("lightdark") + _comparison_cells("antenna")
              if c.controller in ("ref", "ref+bcbf", "ref+bclf", "ours")), paper=PAPER_COMPARISON),
    "table-bumper": Table(
        "table-bumper", "Table PLA_singlecol_PL: Lyapunov coefficients and SC on Constrained Bumper",
        tuple(_bumper_cells()), paper=PAPER_BUMPER, paper_fields=("reach", "avoid", "path_length")),
}

FIGURES: dict[str, Figure] = {
    # seed 25: the first seed in 0..29 whose first detection happens at about 4 s, as in the
    # paper's single realisation (with sigma = 0.3 the first detection time varies widely)
    "fig-uq": Figure("fig-uq", "Fig. UQ: R_0.1 and empirical std on the toy example", "toy1d", "ref", seed=25),
    "fig-antenna": Figure("fig-antenna", "Fig. AntennaSim: one Antenna run of the full architecture",
                          "antenna", "ours", seed=1),
    "fig-bumper": Figure("fig-bumper", "Fig. ComparisonSC: full architecture on Bumper", "bumper", "ours", seed=1),
    "fig-bumper-sc": Figure("fig-bumper-sc", "Fig. ComparisonSC: switching controller on Bumper", "bumper", "sc", seed=1),
    "fig-space": Figure("fig-space", "Fig. SpaceExperiment: corridor scenario", "space", "ours", seed=0),
    "fig-space-goal": Figure("fig-space-goal", "Fig. FirstPage: goal/avoid scenario", "space-goal", "ours", seed=0),
}


COMPOSITES: dict[str, Composite] = {
    # Section "Using the BCLF to resolve conflict".  Start: `scenarios.BumperRightBump` (the
    # uniform belief after a bump on the right wall).  eta = 0.1: with the default eta = 1.5 no
    # input is admissible from this belief, the BCLF takes the steepest-descent input and never
    # follows u_ref, so the conflict the paper describes (u_ref admissible, blocked by the
    # filter) does not arise and the monitor changed no outcome (40 episodes at the exploration
    # seed 900: reach 0.50 off and on); with eta = 0.1 u_ref is admissible and the filter stops
    # it (reach 0.25 off, 0.375 on; same seed 900).  Figure seeds 0..49 (rule in
    # `composite.run_conflict`); count seed 7000 (used for nothing else).  What traps the
    # robot here is the IG law's own local minimum (the admissible input closest to u_ref
    # pushes into the notch face), not the safety filter: it never acts in a trapped episode.
    "fig-conflict": Composite("fig-conflict", "Fig. ConflictRes: conflict resolution on Bumper",
                              "conflict", params={"options": {"bclf": "finite", "eta": 0.1},
                                                  "figure_seeds": (0, 50), "count_seed": 7000,
                                                  "episodes": 100}),
    "fig-boxplot": Composite("fig-boxplot", "Fig. boxplots_merged: path length per Bumper cell",
                             "boxplot", params={"table": "table-bumper"}),
    # seed 1: the start of fig-antenna
    "fig-antenna-all": Composite("fig-antenna-all", "Fig. AntennaSim: every controller on Antenna",
                                 "panels", seed=1, params={"table": "table-comparison", "env": "antenna"}),
    "fig-envs": Composite("fig-envs", "Fig. envs: the three simulation environments", "envs", seed=0),
    # Section ablationReuse: examples/reuse_circle.py (public API only), run as it stands; its
    # own seeds (figure 0, table 100..119) are documented there
    "fig-reuse": Composite("fig-reuse", "Fig. NewTask: circle tracking reusing the Bumper BCLF",
                           "example", params={"script": "reuse_circle.py", "episodes": 20}),
}

#: what `beliefcert reproduce all` runs, in this order (table-comparison-ours is a subset of
#: table-comparison's cells and is left out; fig-boxplot reads table-bumper, so it follows it)
ALL: tuple = ("table-comparison", "table-bumper", "fig-uq", "fig-envs", "fig-antenna",
              "fig-antenna-all", "fig-bumper", "fig-bumper-sc", "fig-boxplot", "fig-conflict",
              "fig-space", "fig-space-goal", "fig-reuse")


def names() -> list[str]:
    return sorted(TABLES) + sorted(FIGURES) + sorted(COMPOSITES)
