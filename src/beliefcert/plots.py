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
    if hasattr(problem, "notch_x"):
        ax.add_patch(_rect(problem.notch_x, 0.0, problem.width - problem.notch_x, problem.notch_y))
    if hasattr(problem, "antenna_x"):
        ax.plot(problem.antenna_x, problem.antenna_y, "x", color="#dc214d", ms=10, mew=2)
    ax.set_xlim(*problem.bounds[0])
    ax.set_ylim(*problem.bounds[1])
    ax.set_aspect("equal")


def _rect(x, y, w, h):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, color="0.3")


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
