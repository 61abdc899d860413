"""``--plot DIR``: PNG figures of an optimization (matplotlib, Agg backend, no display needed).

- ``convergence.png``: the best objective after each SPI-DP iteration (``result.history``) and
  the weighted objective terms before and after (they sum to the objective), as bars;
- ``tcp_path.png``: the TCP path of one program cycle before and after optimization, projected
  on the x-y and x-z planes of the robot base frame, one colour per skill; planned motions are
  highlighted; the scene's obstacles (if any) are drawn as their bounding rectangles.

The files are returned as bytes; ``spidp.app.outputs.commit`` writes them with the job's other outputs. See docs/report.md.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from spidp.optimize.optimizer import OptimizationResult
from spidp.app.job import Job
from spidp.app.viz import obstacle_mesh
from spidp.app.world import World

DPI = 110
BEFORE_STYLE = {"linestyle": "--", "alpha": 0.55, "linewidth": 1.2}
AFTER_STYLE = {"linestyle": "-", "alpha": 1.0, "linewidth": 1.8}
PLANNED_HIGHLIGHT = {"color": "#ffd21f", "alpha": 0.45, "linewidth": 7.0, "solid_capstyle": "round"}


@dataclass
class PathSegment:
    """The TCP path of one executed statement."""

    name: str            # skill (statement) name
    line: int            # source line of the statement
    index: int           # index in program.calls()
    planned: bool        # planned by DGPMP2-ND
    xyz: np.ndarray      # (N, 3) TCP positions in the base frame, metres
    q: np.ndarray        # (N, dof) joint configurations


def program_trajectory(world: World, values: dict[str, list[float]]):
    """One forward pass of the shadow program (no gradient) for the given free-parameter values."""
    dev = world.start_q.device
    vals = {name: torch.as_tensor(v, dtype=torch.float64, device=dev).reshape(1, -1) for name, v in values.items()}
    with torch.no_grad():
        return world.shadow.forward(vals, world.start_q[None])


def tcp_segments(world: World, values: dict[str, list[float]]) -> tuple[list[PathSegment], object]:
    """Per executed statement its TCP path, plus the trajectory itself (for end states)."""
    traj = program_trajectory(world, values)
    out = []
    for b, seg in zip(traj.statements, traj.segments):
        out.append(PathSegment(b.stmt.name, b.stmt.line, b.stmt.index, seg.plan is not None,
                               seg.tcp[0, :, :3, 3].detach().cpu().numpy().astype(np.float64),
                               seg.q[0].detach().cpu().numpy().astype(np.float64)))
    return out, traj


def before_after(world: World, result: OptimizationResult):
    """TCP segments and trajectories with the initial and the optimized values."""
    before = tcp_segments(world, result.initial)
    after = tcp_segments(world, result.values)
    return before, after


def skill_colours(names) -> dict[str, str]:
    """A stable colour per skill name (order of first appearance, tab10 then tab20)."""
    from matplotlib import colormaps   # matplotlib: only --plot loads it (half a second)
    palette = [colormaps["tab10"](i) for i in range(10)] + [colormaps["tab20"](i) for i in range(1, 20, 2)]
    out: dict[str, str] = {}
    for n in names:
        if n not in out:
            r, g, b, _ = palette[len(out) % len(palette)]
            out[n] = "#%02x%02x%02x" % (int(r * 255), int(g * 255), int(b * 255))
    return out


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg   # matplotlib: only --plot loads it
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _figure(width: float, height: float):
    # A bare Figure with an Agg canvas: no pyplot, no global backend switch, no display needed.
    from matplotlib.figure import Figure   # matplotlib: only --plot loads it
    return Figure(figsize=(width, height), layout="constrained")


def convergence_figure(job: Job, result: OptimizationResult):
    fig = _figure(11.0, 4.2)
    ax_h, ax_t = fig.subplots(1, 2, width_ratios=[1.3, 1.0])
    hist = [h for h in result.history]
    its = np.arange(len(hist))
    finite = [h for h in hist if math.isfinite(h)]
    if hist:
        ax_h.step(its, hist, where="post", color="#2a7f2a", linewidth=1.8, label="best objective")
        ax_h.plot(its, hist, "o", color="#2a7f2a", markersize=3)
    if finite and min(finite) > 0 and max(finite) / min(finite) > 20:
        ax_h.set_yscale("log")
    ax_h.axhline(result.objective_before, color="grey", linestyle="--", linewidth=1,
                 label=f"before: {result.objective_before:.4g}")
    ax_h.axhline(result.objective_after, color="#2a7f2a", linestyle=":", linewidth=1,
                 label=f"after: {result.objective_after:.4g}")
    ax_h.set_xlabel("iteration")
    ax_h.set_ylabel("objective (weighted sum)")
    ax_h.set_title(f"SPI-DP convergence ({result.iterations} iterations, stop: {result.stop_reason})")
    ax_h.grid(True, alpha=0.3)
    ax_h.legend(loc="upper right", fontsize=8)

    names = list(result.terms_before) or list(result.terms_after)
    w = job.weights
    # The terms of the result are already weighted: they sum to the objective.
    before = [result.terms_before.get(n, 0.0) for n in names]
    after = [result.terms_after.get(n, 0.0) for n in names]
    x = np.arange(len(names))
    bars_b = ax_t.bar(x - 0.2, before, 0.4, color="#9a9a9a", label="before")
    bars_a = ax_t.bar(x + 0.2, after, 0.4, color="#2a9d2a", label="after")
    for bars in (bars_b, bars_a):
        ax_t.bar_label(bars, fmt="%.3g", fontsize=7, padding=1)
    ax_t.set_xticks(x, [f"{n}\n(w={w.get(n, 1.0):g})" for n in names], fontsize=8)
    ax_t.set_ylabel("weighted term (weight x objective)")
    ax_t.set_title("objective terms")
    ax_t.grid(True, axis="y", alpha=0.3)
    ax_t.legend(fontsize=8)
    return fig


def _obstacle_rects(world: World):
    """(name, lo (3,), hi (3,)) axis-aligned bounds of every bounded obstacle of the scene."""
    if world.scene is None:
        return []
    out = []
    for o in world.scene.obstacles:
        if o.kind == "plane":
            continue
        lo, hi = obstacle_mesh(o).bounds
        out.append((o.name, lo, hi))
    return out


def tcp_path_figure(job: Job, world: World, result: OptimizationResult, before=None, after=None):
    from matplotlib.lines import Line2D   # matplotlib: only --plot loads it
    from matplotlib.patches import Rectangle

    (seg_b, _), (seg_a, _) = (before, after) if before is not None else before_after(world, result)
    colours = skill_colours([s.name for s in seg_a + seg_b])
    fig = _figure(12.0, 5.6)
    axes = fig.subplots(1, 2)
    rects = _obstacle_rects(world)
    for ax, (i, j), label in zip(axes, ((0, 1), (0, 2)), ("x-y (top view)", "x-z (side view)")):
        for name, lo, hi in rects:
            ax.add_patch(Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], facecolor="#d8d2c4",
                                   edgecolor="#a09880", alpha=0.35, linewidth=0.8, zorder=0))
        for segs, style in ((seg_b, BEFORE_STYLE), (seg_a, AFTER_STYLE)):
            for s in segs:
                if s.planned and style is AFTER_STYLE:
                    ax.plot(s.xyz[:, i], s.xyz[:, j], zorder=1, **PLANNED_HIGHLIGHT)
                ax.plot(s.xyz[:, i], s.xyz[:, j], color=colours[s.name], zorder=2, **style)
        for segs, marker in ((seg_b, "x"), (seg_a, "o")):
            ends = np.array([s.xyz[-1] for s in segs]) if segs else np.zeros((0, 3))
            ax.plot(ends[:, i], ends[:, j], marker, color="black", markersize=3, linestyle="none", zorder=3)
        if seg_a:
            p0 = seg_a[0].xyz[0]
            ax.plot([p0[i]], [p0[j]], "*", color="black", markersize=10, zorder=4)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_title(f"TCP path, {label}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    handles = [Line2D([], [], color=c, linewidth=2, label=n) for n, c in colours.items()]
    handles += [Line2D([], [], color="black", label="before", **{k: v for k, v in BEFORE_STYLE.items()}),
                Line2D([], [], color="black", label="after", **{k: v for k, v in AFTER_STYLE.items()}),
                Line2D([], [], label="planned motion", **PLANNED_HIGHLIGHT),
                Line2D([], [], marker="*", color="black", linestyle="none", markersize=9, label="start")]
    if rects:
        handles.append(Rectangle((0, 0), 1, 1, facecolor="#d8d2c4", edgecolor="#a09880", alpha=0.5,
                                 label="obstacle bounds"))
    fig.legend(handles=handles, loc="outside right center", fontsize=8)
    fig.suptitle(f"{Path(job.program.source.name).name}: TCP path before (dashed) and after (solid)")
    return fig


def plot_files(job: Job, world: World, result: OptimizationResult) -> dict[str, bytes]:
    """``convergence.png`` and ``tcp_path.png`` as PNG bytes by file name (written by the job's
    result together with its other outputs)."""
    return {"convergence.png": _png(convergence_figure(job, result)),
            "tcp_path.png": _png(tcp_path_figure(job, world, result))}
