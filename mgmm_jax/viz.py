"""Pictures of scenes, search trees, roadmaps, trajectories and tours (PNG, matplotlib Agg).

Everything here builds its own `matplotlib.figure.Figure` on a `FigureCanvasAgg`; pyplot and
its global state are never touched, so rendering needs no display and may run in threads.

Typical use::

    from mgmm_jax import viz
    viz.render("out.png", scene, robot, tree=(states, parent), trajectory=solution)

The ``draw_*`` functions draw one layer onto a matplotlib ``Axes`` in scene coordinates
(metres); `render` composes them and writes one PNG atomically.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle as CirclePatch
from matplotlib.patches import Polygon as PolygonPatch
from matplotlib.patches import Rectangle

# Colours (one place, so every picture of the project looks alike).
OBSTACLE_FACE = "#4d4d4d"
OBSTACLE_EDGE = "#2b2b2b"
FRAME = "#000000"
GOAL_FACE = "#2ca02c"
GOAL_EDGE = "#145214"
START = "#1f5fd6"
TREE = "#9ecae1"
ROADMAP_LINE = "#fdd0a2"
ROADMAP_DOT = "#f59d4a"
TRAJECTORY = "#d62728"
TOUR = "#6a3d9a"

# Layer order: tree and roadmap under the obstacles (their straight parent->child segments
# stand in for curved motions and may clip corners), the solution on top.
Z_TREE, Z_ROADMAP, Z_OBSTACLE, Z_GOAL, Z_TOUR, Z_TRAJ, Z_START = 1, 1.5, 2, 3, 3.5, 4, 5

DEFAULT_SIZE_IN = 8.0
DEFAULT_DPI = 100
_N_FOOTPRINTS = 20  # footprints drawn along a trajectory when `every` is not given


# --------------------------------------------------------------------------- layers


def draw_scene(ax, scene, robot=None) -> None:
    """Bounds frame, obstacles, numbered goals and the start (with footprints if `robot`).

    Args:
        ax: a matplotlib Axes.
        scene: a `mgmm_jax.world.scene.Scene`.
        robot: optional `Robot`; its body rectangles are drawn at the start state.
    """
    xmin, ymin, xmax, ymax = np.asarray(scene.bounds, dtype=np.float64)
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False,
                           edgecolor=FRAME, linewidth=1.5, zorder=Z_OBSTACLE))

    patches = [PolygonPatch(np.asarray(p, dtype=np.float64), closed=True)
               for p in scene.polygons]
    patches += [CirclePatch((cx, cy), r) for cx, cy, r in scene.circles]
    if patches:
        ax.add_collection(PatchCollection(patches, facecolor=OBSTACLE_FACE,
                                          edgecolor=OBSTACLE_EDGE, linewidth=0.5,
                                          zorder=Z_OBSTACLE))

    goals = np.asarray(scene.goals, dtype=np.float64).reshape(-1, 4)
    if len(goals):
        squares = [Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy) for cx, cy, hx, hy in goals]
        ax.add_collection(PatchCollection(squares, facecolor=GOAL_FACE, edgecolor=GOAL_EDGE,
                                          linewidth=0.8, alpha=0.85, zorder=Z_GOAL))
        span = max(xmax - xmin, ymax - ymin)
        for k, (cx, cy, hx, hy) in enumerate(goals):
            # Font scaled to the square, so numbers stay inside whatever the scene size.
            size = float(np.clip(7.0 * 2 * max(hx, hy) / span * 25, 5, 10))
            ax.text(cx, cy, str(k), ha="center", va="center", fontsize=size,
                    color="white", fontweight="bold", zorder=Z_GOAL + 0.1)

    start = np.asarray(scene.start, dtype=np.float64).reshape(-1)
    if robot is not None:
        from mgmm_jax.robots.models import body_corners

        corners = body_corners(robot, robot.start_state(start))  # [NB, 4, 2]
        ax.add_collection(PolyCollection(list(corners), facecolor=START, edgecolor=START,
                                         alpha=0.35, linewidth=1.0, zorder=Z_START))
    x, y, theta = start[0], start[1], start[2]
    ax.plot([x], [y], marker="o", markersize=6, color=START, markeredgecolor="white",
            markeredgewidth=0.8, linestyle="none", zorder=Z_START + 0.1)
    head = 0.03 * max(xmax - xmin, ymax - ymin)
    ax.annotate("", xy=(x + head * np.cos(theta), y + head * np.sin(theta)), xytext=(x, y),
                arrowprops=dict(arrowstyle="-|>", color=START, linewidth=1.2,
                                shrinkA=0, shrinkB=0),
                zorder=Z_START + 0.1)


def draw_roadmap(ax, vertices, edges=None) -> None:
    """A roadmap: light thin lines along `edges` and small dots at `vertices`.

    Args:
        vertices: f[N,2] (extra columns are ignored).
        edges: i[M,2] vertex index pairs, or None for dots only.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.size == 0:
        return
    v = v.reshape(len(v), -1)[:, :2]
    if edges is not None:
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        e = e[np.all((e >= 0) & (e < len(v)), axis=1)]
        if len(e):
            ax.add_collection(LineCollection(v[e], colors=ROADMAP_LINE, linewidths=0.6,
                                             zorder=Z_ROADMAP))
    ax.plot(v[:, 0], v[:, 1], marker="o", markersize=1.5, color=ROADMAP_DOT,
            linestyle="none", zorder=Z_ROADMAP + 0.1)


def draw_tree(ax, states, parent) -> None:
    """A search tree as thin parent->child segments (one LineCollection; fine for 1e5 nodes).

    Args:
        states: f[N,dx] node states; only (x, y) are used.
        parent: i[N] parent index of each node; roots have a negative index or themselves.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.size == 0:
        return
    xy = s.reshape(len(s), -1)[:, :2]
    p = np.asarray(parent, dtype=np.int64).reshape(-1)
    if p.shape[0] != xy.shape[0]:
        raise ValueError(f"draw_tree: {xy.shape[0]} states but {p.shape[0]} parents")
    child = np.arange(len(p))
    keep = (p >= 0) & (p < len(p)) & (p != child)
    if keep.any():
        segs = np.stack([xy[p[keep]], xy[child[keep]]], axis=1)
        ax.add_collection(LineCollection(segs, colors=TREE, linewidths=0.4, zorder=Z_TREE))


def draw_trajectory(ax, states, robot=None, goal_reached_at=None, every=None) -> None:
    """A trajectory: a thick line, robot footprints every `every` states, goal-reach marks.

    Args:
        states: f[T,dx] (or f[T,2] for a bare path; footprints then need dx columns).
        robot: optional `Robot`; footprints are drawn when the states have its dx columns.
        goal_reached_at: optional i[K] state indices where goals are reached.
        every: footprint spacing in states; default about 20 footprints along the path.
            The last state always gets one.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.size == 0:
        return
    s = s.reshape(len(s), -1)
    ax.plot(s[:, 0], s[:, 1], color=TRAJECTORY, linewidth=2.2, solid_capstyle="round",
            solid_joinstyle="round", zorder=Z_TRAJ)
    if robot is not None and s.shape[1] == robot.dx:
        from mgmm_jax.robots.models import body_corners

        k = max(1, len(s) // _N_FOOTPRINTS) if every is None else max(1, int(every))
        idx = np.arange(0, len(s), k)
        if idx[-1] != len(s) - 1:
            idx = np.append(idx, len(s) - 1)
        corners = body_corners(robot, s[idx]).reshape(-1, 4, 2)  # [K*NB, 4, 2]
        ax.add_collection(PolyCollection(list(corners), facecolor="none",
                                         edgecolor=TRAJECTORY, linewidths=0.6, alpha=0.7,
                                         zorder=Z_TRAJ - 0.1))
    if goal_reached_at is not None:
        g = np.asarray(goal_reached_at, dtype=np.int64).reshape(-1)
        g = g[(g >= 0) & (g < len(s))]
        if len(g):
            ax.plot(s[g, 0], s[g, 1], marker="o", markersize=7, markerfacecolor="white",
                    markeredgecolor=TRAJECTORY, markeredgewidth=1.8, linestyle="none",
                    zorder=Z_TRAJ + 0.2)


def draw_tour(ax, points) -> None:
    """A tour: dashed arrows from each point to the next, in order.

    Args:
        points: f[K,2] (extra columns are ignored).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.size == 0:
        return
    p = p.reshape(len(p), -1)[:, :2]
    for a, b in zip(p[:-1], p[1:]):
        ax.annotate("", xy=tuple(b), xytext=tuple(a),
                    arrowprops=dict(arrowstyle="-|>", color=TOUR, linewidth=1.2,
                                    linestyle="--", shrinkA=3, shrinkB=3, mutation_scale=12),
                    zorder=Z_TOUR)


# --------------------------------------------------------------------------- figures


def make_figure(scene, title=None, size_in: float = DEFAULT_SIZE_IN, dpi: int = DEFAULT_DPI):
    """A square Agg figure with one axes fitted to the scene bounds (equal aspect).

    Returns:
        (fig, ax). The PNG of `fig` is round(size_in * dpi) pixels on each side.
    """
    fig = Figure(figsize=(size_in, size_in), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.07, 0.05, 0.9, 0.88))
    xmin, ymin, xmax, ymax = np.asarray(scene.bounds, dtype=np.float64)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal", adjustable="box")
    ax.set_facecolor("white")
    ax.tick_params(labelsize=7, length=2)
    for spine in ax.spines.values():
        spine.set_visible(False)
    ax.set_title(scene.name if title is None else title, fontsize=11)
    return fig, ax


def _trajectory_parts(trajectory):
    """(states, goal_reached_at) of an array, an object with `.states` or a solution dict."""
    if isinstance(trajectory, dict):
        return trajectory.get("states", []), trajectory.get("goal_reached_at")
    if hasattr(trajectory, "states"):
        return trajectory.states, getattr(trajectory, "goal_reached_at", None)
    return trajectory, None


def render(path, scene, robot=None, tree=None, roadmap=None, trajectory=None, tour=None,
           title=None, dpi: int = DEFAULT_DPI, size_in: float = DEFAULT_SIZE_IN,
           every=None) -> Path:
    """Draw the given layers over the scene and write one PNG, atomically.

    Args:
        path: output file; its folder is created if missing.
        scene: the Scene.
        robot: optional Robot (start footprint, trajectory footprints).
        tree: optional (states f[N,dx], parent i[N]).
        roadmap: optional (vertices f[N,2], edges i[M,2] or None).
        trajectory: optional states f[T,dx], an object with `.states` (and optionally
            `.goal_reached_at`), or an `mgmm-solution/1` dict.
        tour: optional f[K,2] points visited in order.
        title: figure title; the scene name by default.
        dpi, size_in: the PNG is round(size_in * dpi) pixels square.
        every: footprint spacing along the trajectory (see `draw_trajectory`).

    Returns:
        The path written, as a `Path`.
    """
    path = Path(path)
    fig, ax = make_figure(scene, title=title, size_in=size_in, dpi=dpi)
    if tree is not None:
        draw_tree(ax, *tree)
    if roadmap is not None:
        if isinstance(roadmap, tuple):
            draw_roadmap(ax, *roadmap)
        else:  # bare vertices
            draw_roadmap(ax, roadmap)
    draw_scene(ax, scene, robot)
    if tour is not None:
        draw_tour(ax, tour)
    if trajectory is not None:
        states, reached = _trajectory_parts(trajectory)
        draw_trajectory(ax, states, robot=robot, goal_reached_at=reached, every=every)

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; a picture is for everyone to read
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi, facecolor="white")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
