"""Figures and belief animations (matplotlib, imported lazily, Agg backend).

Both writers check the file name before drawing (an unsupported extension, a folder or an
unwritable place raises `InvalidParameterError`) and save through `beliefcert.io.atomic_path`,
so an interrupted save never leaves a truncated image.  The format is the file's extension,
passed to matplotlib / Pillow explicitly.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InvalidParameterError
from .io import ANIMATION_FORMATS, atomic_path, check_output_path, plot_formats
from .spec import Block, Curve1D, Marker, map_decorations


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _grid(problem, res: int = 220):
    (x0, x1), (y0, y1) = problem.bounds[0], problem.bounds[1]
    xs, ys = np.linspace(x0, x1, res), np.linspace(y0, y1, res)
    XX, YY = np.meshgrid(xs, ys)
    P = np.column_stack([XX.ravel(), YY.ravel()])
    if problem.n > 2:  # positions only: zero velocity for the other coordinates
        P = np.hstack([P, np.zeros((P.shape[0], problem.n - 2))])
    return XX, YY, P


def draw_map(ax, problem) -> None:
    """Goal set (green), avoid set (red), barrier zero level (dashed) of a 2-D problem."""
    XX, YY, P = _grid(problem)
    ax.contourf(XX, YY, problem.in_unsafe(P).reshape(XX.shape).astype(float), levels=[0.5, 1.5],
                colors=["#dc214d"], alpha=0.45)
    ax.contourf(XX, YY, problem.in_goal(P).reshape(XX.shape).astype(float), levels=[0.5, 1.5],
                colors=["#2ca02c"], alpha=0.45)
    ax.contour(XX, YY, problem.barrier(P).reshape(XX.shape), levels=[0.0], colors="#dc214d",
               linestyles="--", linewidths=0.8)
    for d in map_decorations(problem):
        if isinstance(d, Block):
            ax.add_patch(_rect(d.x, d.y, d.w, d.h))
        elif isinstance(d, Marker):
            ax.plot(d.x, d.y, "x", color=d.color, ms=10, mew=2)
    ax.set_xlim(*problem.bounds[0])
    ax.set_ylim(*problem.bounds[1])
    ax.set_aspect("equal")


def _decoration_handles(problem) -> list:
    """Legend entries of the problem's 2-D map decorations (`beliefcert.spec`)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    out = []
    for d in map_decorations(problem):
        if isinstance(d, Block):
            out.append(Patch(color="0.3", label=d.label))
        elif isinstance(d, Marker):
            out.append(Line2D([], [], color=d.color, marker="x", ls="", mew=2, label=d.label))
    return out


def _rect(x, y, w, h):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, color="0.3")


def _shade_hold(ax, t, modes) -> None:
    """Shade the decisions of the departure rule's hold (mode ``hold``) on a time axis, so the
    departure reads off the plot (`beliefcert.control.lyapunov.DepartureRule`)."""
    t = np.asarray(t, dtype=float)
    hold = np.array([m == "hold" for m in modes], dtype=bool)
    if len(t) < 2 or not hold.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, hold.astype(int), 0]))
    for k, (i, j) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[i], t[min(j, len(t) - 1)], color="#f2c14e", alpha=0.25, lw=0,
                   label="hold (departure rule)" if k == 0 else None)


def plot_episode(traj, path: str) -> None:
    """Static figure of one episode: state/belief and R_eps over time (Fig. UQ style in 1-D).

    ``path`` must end in one of `beliefcert.io.plot_formats()` (what this matplotlib can
    write); it is written atomically."""
    path = check_output_path(path, what="plot", suffixes=plot_formats())
    plt = _plt()
    p = traj.problem
    if p.n == 1 or len(p.loc_dims) == 1:
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        d = p.loc_dims[0]
        a1.plot(traj.t_fine, traj.x_fine[:, d], color="k", lw=1, label="true state")
        a1.plot(traj.t, traj.mean[:, d], color="#0064de", lw=1.5, label="belief mean")
        a1.fill_between(traj.t, traj.mean[:, d] - 2 * traj.std[:, d], traj.mean[:, d] + 2 * traj.std[:, d],
                        color="#96c8ff", alpha=0.5, label="mean +- 2 std")
        if traj.particles:
            for t, snap in zip(traj.t, traj.particles):
                a1.scatter(np.full(len(snap), t), snap[:, d], s=1, color="#0064de", alpha=0.05)
        a1.set_ylabel("x")
        a1.legend(loc="best", fontsize=8)
        a2.plot(traj.t, traj.R_eps, color="#dc214d", label=f"R_{p.eps:g}(b)")
        a2.plot(traj.t, traj.std[:, d], color="0.4", ls="--", label="empirical std")
        a2.axhline(0, color="k", lw=0.5)
        a2.set_xlabel("t [s]")
        a2.legend(loc="best", fontsize=8)
    else:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.4, 1]})
        draw_map(a1, p)
        if traj.particles:
            a1.scatter(traj.particles[0][:, 0], traj.particles[0][:, 1], s=2, color="#96c8ff",
                       alpha=0.5, label="initial particles")
            a1.scatter(traj.particles[-1][:, 0], traj.particles[-1][:, 1], s=2, color="#0064de",
                       alpha=0.6, label="final particles")
        a1.plot(traj.x_fine[:, 0], traj.x_fine[:, 1], color="k", lw=1.2, label="true path")
        a1.plot(traj.mean[:, 0], traj.mean[:, 1], color="#0064de", lw=1, ls="--", label="belief mean")
        a1.plot(*traj.x_fine[0, :2], "ko", ms=4)
        a1.legend(loc="best", fontsize=7)
        a1.set_title(f"{p.name} / {traj.controller}: " + ("success" if traj.metrics.success else
                     f"reached={traj.metrics.reached} avoided={traj.metrics.avoided}"))
        a2.plot(traj.t, traj.R_eps, color="#dc214d", label=f"R_eps(b), eps={p.eps:g}")
        if np.isfinite(traj.W).any():
            a2.plot(traj.t, traj.W, color="#0064de", label="W_b(b)")
        _shade_hold(a2, traj.t, traj.mode)
        a2.axhline(0, color="k", lw=0.5)
        a2.set_xlabel("t [s]")
        a2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, format=_format(path))
    finally:
        plt.close(fig)


def _format(path: Path) -> str:
    ext = path.suffix.lower().lstrip(".")
    return {"jpg": "jpeg", "tif": "tiff"}.get(ext, ext)


def animate_episode(traj, path: str, fps: int = 10) -> None:
    """GIF of the belief moving (needs ``record_particles`` > 0 in `simulate`).

    ``path`` must end in ``.gif``; it is written atomically."""
    path = check_output_path(path, what="animation", suffixes=ANIMATION_FORMATS)
    if not traj.particles:
        raise InvalidParameterError("the trajectory has no particle snapshots; simulate with "
                                    "record_particles > 0")
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    p = traj.problem
    fig, ax = plt.subplots(figsize=(6, 5) if p.n > 1 else (7, 3))
    if p.n > 1 and len(p.loc_dims) > 1:
        draw_map(ax, p)
        sc = ax.scatter([], [], s=3, color="#0064de", alpha=0.5)
        (true_pt,) = ax.plot([], [], "ko", ms=5)

        def frame(i):
            sc.set_offsets(traj.particles[i][:, :2])
            true_pt.set_data([traj.true_state[i, 0]], [traj.true_state[i, 1]])
            ax.set_title(f"t = {traj.t[i]:.1f} s   R_eps = {traj.R_eps[i]:.2f}")
            return sc, true_pt
    else:
        lo, hi = p.bounds[0]
        ax.set_xlim(lo, hi)
        ax.set_ylim(0, 1)
        bins = np.linspace(lo, hi, 120)

        def frame(i):
            ax.cla()
            ax.hist(traj.particles[i][:, 0], bins=bins, color="#96c8ff", density=True)
            ax.axvline(traj.true_state[i, 0], color="k")
            ax.set_xlim(lo, hi)
            ax.set_title(f"t = {traj.t[i]:.1f} s   R_eps = {traj.R_eps[i]:.2f}")
            return ()
    anim = FuncAnimation(fig, frame, frames=len(traj.particles), blit=False)
    try:
        with atomic_path(path) as tmp:    # same suffix: Pillow picks the format from it
            anim.save(str(tmp), writer=PillowWriter(fps=fps))
    finally:
        plt.close(fig)


# ------------------------------------------------------------------ paper figures (issue 10)
# These draw from *run records* (`beliefcert.experiments.composite.run_record`: plain lists,
# so a figure can be redrawn from cached runs without simulating again).
_OUTCOME_COLOURS = {"success": "#2ca02c", "unsafe": "#dc214d", "timeout": "0.35"}


def outcome_text(metrics: dict) -> str:
    """One line: success / reached but unsafe / not reached (+ safe or unsafe), time, path."""
    if metrics["success"]:
        what = "success"
    elif metrics["reached"]:
        what = "reached, entered S_a"
    else:
        what = "not reached, " + ("safe" if metrics["avoided"] else "entered S_a")
    return f"{what} ({metrics['duration']:.1f} s, path {metrics['path_length']:.1f} m)"


def _save(fig, path, plt) -> None:
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, format=_format(path))
    finally:
        plt.close(fig)


def _particles(ax, P, colour, label, alpha=0.5, s=3):
    P = np.asarray(P, float)
    if P.size:
        ax.scatter(P[:, 0], P[:, 1], s=s, color=colour, alpha=alpha, label=label, lw=0, zorder=3,
                   clip_on=False)


def _map_legend_handles():
    from matplotlib.patches import Patch

    return [Patch(color="#2ca02c", alpha=0.45, label="goal set S_g"),
            Patch(color="#dc214d", alpha=0.45, label="avoid set S_a")]


def plot_conflict(problem, off: dict, on: dict, path: str, *, counts: list | None = None) -> None:
    """Fig. ConflictRes: the same start with the conflict monitor off and on.

    Left: the map, the initial (post-bump) particles, the particles at the end of the run
    without the monitor (trapped), both true paths.  Right: W_b(b) over time for both runs,
    with the instants the monitor acted marked.  ``counts``: optional rows of the 100-episode
    table, printed under the plot."""
    path = check_output_path(path, what="plot", suffixes=plot_formats())
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5.4), gridspec_kw={"width_ratios": [1.25, 1]})
    draw_map(a1, problem)
    _particles(a1, off["particles_first"], "#96c8ff", "initial belief (after the right-wall bump)",
               alpha=0.8, s=10)
    _particles(a1, off["particles_last"], "#0064de", "belief at timeout, monitor off", alpha=0.6, s=6)
    xo, xn = np.asarray(off["x_fine"]), np.asarray(on["x_fine"])
    a1.plot(xo[:, 0], xo[:, 1], color="0.2", lw=4, alpha=0.6, label="true path, monitor off", zorder=4)
    a1.plot(xn[:, 0], xn[:, 1], color="#ff7f0e", lw=1.5, label="true path, monitor on", zorder=5)
    a1.plot(*xo[0, :2], "ko", ms=6, label="true start")
    a1.plot(*xo[-1, :2], "s", color="0.2", ms=6)
    a1.plot(*xn[-1, :2], "s", color="#ff7f0e", ms=6)
    handles, _ = a1.get_legend_handles_labels()
    a1.legend(handles=handles + _map_legend_handles(), loc="upper left", fontsize=7, framealpha=0.9)
    a1.set_xlabel("x [m]")
    a1.set_ylabel("y [m]")
    a1.set_title(f"seed {off['seed']}: off: {outcome_text(off['metrics'])}\n"
                 f"on: {outcome_text(on['metrics'])}", fontsize=9)
    for rec, colour, name in ((off, "0.2", "monitor off"), (on, "#ff7f0e", "monitor on")):
        t, W = np.asarray(rec["t"], float), np.array([np.nan if w is None else w for w in rec["W"]], float)
        a2.plot(t, W, color=colour, lw=1.6, label=f"W_b(b), {name}")
        hit = [i for i, m in enumerate(rec["mode"]) if m == "conflict"]
        if hit:
            a2.plot(t[hit], W[hit], "v", color=colour, ms=7, label=f"conflict monitor acting ({name})")
        free = [i for i, m in enumerate(rec["mode"]) if m == "ref" and i > 0]
        if free:
            a2.axvspan(t[free[0]] - 0.1, t[free[-1]] + 0.1, color=colour, alpha=0.08,
                       label=f"localised, following u_ref ({name})")
    a2.set_xlabel("t [s]")
    a2.set_ylabel("W_b(b) = -max_u Q(b, u)")
    a2.set_xlim(0, problem.horizon)
    a2.axhline(0, color="k", lw=0.5)
    a2.legend(loc="best", fontsize=8)
    a2.set_title("BCLF value: stagnates while trapped", fontsize=9)
    if counts:
        text = "   ".join(f"{r['label']}: trapped {r['trapped']}, reached {r['reached']}, "
                          f"avoided {r['avoided']} of {r['episodes']}" for r in counts)
        fig.text(0.5, 0.01, text, ha="center", fontsize=8)
        fig.tight_layout(rect=(0, 0.04, 1, 1))
    else:
        fig.tight_layout()
    _save(fig, path, plt)


def plot_boxplot(rows: list, path: str, *, title: str = "") -> None:
    """Fig. boxplots_merged: path lengths of the successful episodes per cell (box: median
    and IQR, whiskers: min/max as in the paper), the paper's mean path length as a diamond;
    ``rows``: dicts with ``label``, ``paths`` (list of m), ``success`` and ``paper_pl``."""
    path = check_output_path(path, what="plot", suffixes=plot_formats())
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.8))
    data = [np.asarray(r["paths"], float) for r in rows]
    pos = np.arange(1, len(rows) + 1)
    keep = [i for i, d in enumerate(data) if d.size]
    if keep:
        ax.boxplot([data[i] for i in keep], positions=pos[keep], whis=(0, 100), widths=0.55,
                   patch_artist=True, boxprops={"facecolor": "#96c8ff"},
                   medianprops={"color": "#0064de", "lw": 2})
    for i, r in enumerate(rows):
        if r.get("paper_pl") is not None:
            ax.plot(pos[i], r["paper_pl"], "D", color="#dc214d", ms=6,
                    label="paper: mean path length" if i == 0 else None)
    ax.set_xticks(pos)
    ax.set_xticklabels([f"{r['label']}\nSR {r['success']:.2f}, n={len(r['paths'])}" for r in rows],
                       fontsize=8)
    ax.set_ylabel("path length of successful episodes [m]")
    from matplotlib.patches import Patch
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=[Patch(facecolor="#96c8ff", edgecolor="k", label="ours: median, IQR, min/max")]
              + handles, loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path, plt)


def plot_panels(problem, records: list, path: str, *, title: str = "", ncols: int = 3) -> None:
    """One panel per run on the same map (Fig. AntennaSim): initial and final particles, the
    belief mean and the true path; the outcome in each panel's title."""
    path = check_output_path(path, what="plot", suffixes=plot_formats())
    plt = _plt()
    nrows = -(-len(records) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 4.3 * nrows + 0.8), squeeze=False)
    for ax, rec in zip(axes.ravel(), records):
        draw_map(ax, problem)
        _particles(ax, rec["particles_first"], "#96c8ff", "initial belief", s=2)
        _particles(ax, rec["particles_last"], "#0064de", "final belief", s=2, alpha=0.6)
        x, mean = np.asarray(rec["x_fine"]), np.asarray(rec["mean"])
        ax.plot(mean[:, 0], mean[:, 1], color="#0064de", lw=1, ls="--", label="belief mean")
        m = rec["metrics"]
        colour = _OUTCOME_COLOURS["success" if m["success"] else "unsafe" if not m["avoided"] else "timeout"]
        ax.plot(x[:, 0], x[:, 1], color=colour, lw=1.6)
        ax.plot(*x[0, :2], "ko", ms=4)
        ax.set_title(f"{rec['label']}\n{outcome_text(m)}", fontsize=9, color=colour)
        ax.set_xlabel("x [m]", fontsize=8)
        ax.set_ylabel("y [m]", fontsize=8)
    for ax in axes.ravel()[len(records):]:
        ax.axis("off")
    handles, _ = axes.ravel()[0].get_legend_handles_labels()
    from matplotlib.lines import Line2D
    handles += _map_legend_handles() + _decoration_handles(problem) + [
        Line2D([], [], color=_OUTCOME_COLOURS["success"], label="true path: success"),
        Line2D([], [], color=_OUTCOME_COLOURS["unsafe"], label="true path: entered S_a"),
        Line2D([], [], color=_OUTCOME_COLOURS["timeout"], label="true path: safe, not reached")]
    handles = [h for h in handles if h.get_label()]
    fig.legend(handles=handles, loc="lower center", ncol=min(5, len(handles)), fontsize=8)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97), h_pad=2.0)
    _save(fig, path, plt)


def plot_envs(items: list, path: str, *, title: str = "") -> None:
    """Fig. envs: each environment with its goal and avoid sets and the initial belief.
    ``items``: dicts with ``problem``, ``particles`` (N, n) and ``state`` (n,)."""
    path = check_output_path(path, what="plot", suffixes=plot_formats())
    plt = _plt()
    fig, axes = plt.subplots(1, len(items), figsize=(5.2 * len(items), 5.6),
                             gridspec_kw={"width_ratios": [1.2 if it["problem"].n == 1 else 1 for it in items]})
    for ax, it in zip(np.atleast_1d(axes), items):
        p, P, x = it["problem"], np.asarray(it["particles"], float), np.asarray(it["state"], float)
        if p.n == 1:
            lo, hi = p.bounds[0]
            xs = np.linspace(lo - 1, hi + 3, 800)[:, None]
            ax.fill_between(xs[:, 0], 0, 1, where=p.in_goal(xs), color="#2ca02c", alpha=0.45,
                            transform=ax.get_xaxis_transform(), label="goal set S_g")
            ax.fill_between(xs[:, 0], 0, 1, where=p.in_unsafe(xs), color="#dc214d", alpha=0.45,
                            transform=ax.get_xaxis_transform(), label="avoid set S_a")
            ax.hist(P[:, 0], bins=40, density=True, color="#0064de", alpha=0.45, label="initial belief (particles)")
            ax.axvline(x[0], color="k", lw=1.5, label="true initial state")
            ax.set_xlim(xs[0, 0], xs[-1, 0])
            ax.set_xlabel("x [m]")
            ax.set_ylabel("particle density [1/m]")
            handles, _ = ax.get_legend_handles_labels()
            for d in map_decorations(p):        # e.g. Lightdark: where the light is
                if isinstance(d, Curve1D):
                    a2 = ax.twinx()
                    (line,) = a2.plot(xs[:, 0], d.fn(xs), color=d.color, lw=1.2, label=d.label)
                    a2.set_ylabel(d.ylabel, color=d.color)
                    handles.append(line)
            ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.17), ncol=2, fontsize=7)
        else:
            draw_map(ax, p)
            _particles(ax, P, "#0064de", "initial belief (particles)", s=2)
            ax.plot(*x[:2], "ko", ms=5, label="true initial state")
            handles, _ = ax.get_legend_handles_labels()
            extra = _map_legend_handles() + _decoration_handles(p)
            ax.legend(handles=handles + extra, loc="upper center", bbox_to_anchor=(0.5, -0.17), ncol=2,
                      fontsize=7)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
        ax.set_title(it.get("title", p.name), fontsize=10)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    _save(fig, path, plt)
