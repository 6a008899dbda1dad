"""Pictures of scenes, search trees, roadmaps, tours and trajectories (PNG, matplotlib Agg).

Everything here builds its own `matplotlib.figure.Figure` on a `FigureCanvasAgg`; pyplot and
its global state are never touched, so rendering needs no display and may run in threads.
matplotlib is imported inside the functions: `import mgmm_jax.viz` costs nothing until a
picture is drawn.

Typical use, with the debug objects of a plan::

    sol, debug = mg.plan(scene, "car", "dromos", return_debug=True)
    viz.render("out.png", scene, robot, tree=debug.get("tree"), roadmap=debug.get("roadmap"),
               trajectory=sol, tour=viz.tour_paths(debug.get("roadmap"), sol.goal_order, scene))

`plan(..., return_debug=True)` returns `(solution, debug)` where `debug` is a dict (empty
when `plan` stopped before searching, e.g. at its time limit; an unreachable goal or an
invalid start is refused with `PlanningError` before any search):

* ``debug["tree"]``: the motion tree, a `mgmm_jax.planning.tree.MotionTree` (for
  SequentialRRT the tree of its last leg). Its first ``tree.size`` rows are live:
  ``states`` f32[N, dx], ``parent`` i32[N] (-1 at the root), ``control`` f32[N, 2] and
  ``dt`` f32[N] of the step into each node, ``reached`` i64[N] the bitmask of goals reached
  on the way from the root (bit g = goal g).
* ``debug["roadmap"]``: the `mgmm_jax.planning.roadmap.Roadmap` both planners build:
  ``xy`` f64[V, 2] vertices, ``edges`` i64[E, 2], ``goal_vertex`` i64[G],
  ``start_vertex``, ``dist`` f64[G, V] roadmap cost to each goal and
  ``path(vertex, goal)``, the vertices of the shortest roadmap path from a vertex to a goal.

`render` accepts those objects directly (or plain arrays). Big trees and roadmaps are drawn
as one `LineCollection` thinned to what the picture can show (`thin_segments`): endpoints
snapped to the pixel grid, segments within one pixel dropped, repeats removed, and at most
`max_segments` kept, consecutive ones joined into polylines. A 600k-node tree draws in
about 0.5 s at 1000 pixels on the 2-core development machine (7 s as 600k separate segments,
measured in the same run).

Layers (the `layers` argument, a comma string or a list): ``tree``, ``roadmap``, ``tour``,
``trajectory``; the scene itself (bounds, obstacles, goals, start) is always drawn. A legend
names the colour of every layer drawn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgmm_jax.atomic import atomic_open
from mgmm_jax.errors import MgmmError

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
Z_ROADMAP, Z_TREE, Z_OBSTACLE, Z_GOAL, Z_TOUR, Z_TRAJ, Z_START = 1, 1.5, 2, 3, 3.5, 4, 5

DEFAULT_SIZE_IN = 8.0
DEFAULT_DPI = 100
# Agg draws ~10-25 µs per antialiased segment on the development machine: 40k segments is
# about 0.5 s; 30k sampled runs of a dense tree already shade the picture evenly.
DEFAULT_MAX_SEGMENTS = 30_000
LAYERS = ("tree", "roadmap", "tour", "trajectory")
_THIN_BLOCK = 32  # segments kept together when a picture is thinned by sampling
_PRESAMPLE = 4  # beyond this many times max_segments, sample before deduplicating
_N_FOOTPRINTS = 20  # footprints drawn along a trajectory when `every` is not given
_AXES_RECT = (0.07, 0.1, 0.9, 0.83)  # room below for the legend, above for the title


def parse_layers(layers) -> tuple[str, ...]:
    """The layer names of a comma string or an iterable (None = every layer).

    Raises:
        MgmmError: an unknown layer name (the message lists the known ones).
    """
    if layers is None:
        return LAYERS
    names = [s.strip() for s in layers.split(",")] if isinstance(layers, str) else list(layers)
    names = [n for n in names if n]
    bad = [n for n in names if n not in LAYERS]
    if bad:
        raise MgmmError(f"layers: unknown layer {bad[0]!r}; known: {', '.join(LAYERS)}")
    return tuple(n for n in LAYERS if n in names)


# --------------------------------------------------------------------------- thinning


def thin_segments(segs, pixel: float, max_segments: int = DEFAULT_MAX_SEGMENTS,
                  seed: int = 0) -> np.ndarray:
    """Segments reduced to what a picture with `pixel`-metre pixels can show.

    Endpoints are snapped to the centres of the pixel grid, which merges a chain of sub-pixel
    steps into pixel-to-pixel segments (nothing visible is lost: the chain still crosses the
    same pixels); segments that then start and end in one pixel are dropped, and so are
    repeats (either direction). If more than `max_segments` remain, an evenly spread subset
    of that size is kept (deterministic for a given `seed`).

    Args:
        segs: f[M, 2, 2] segments ((x0, y0), (x1, y1)) in metres.
        pixel: pixel size in metres (> 0).
        max_segments: upper bound on the returned count.
        seed: seed of the subset draw.

    Returns:
        f64[K, 2, 2], K <= min(M, max_segments).
    """
    s = np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)
    if len(s) == 0 or not pixel > 0:
        return s[:max_segments]
    if len(s) > _PRESAMPLE * max_segments:
        # Far more than will be kept: sample runs first, so the snapping and the
        # deduplication below work on a few times the kept count, not on all of it.
        s = s[_sample_runs(len(s), _PRESAMPLE * max_segments, seed + 1)]
    q = np.floor(s / pixel).astype(np.int64)  # [M, 2, 2] pixel indices
    moved = np.any(q[:, 0] != q[:, 1], axis=1)
    q = q[moved]
    if len(q) == 0:
        return np.zeros((0, 2, 2))
    # One integer per pixel, then one per unordered pixel pair (a->b and b->a are one
    # segment): a 1-D np.unique is ~20x faster than np.unique(axis=0) on 600k rows.
    lo = q.reshape(-1, 2).min(axis=0)
    q = q - lo
    width, height = int(q[..., 0].max()) + 1, int(q[..., 1].max()) + 1
    cell = q[..., 1] * width + q[..., 0]  # [K, 2]
    a, b = np.minimum(cell[:, 0], cell[:, 1]), np.maximum(cell[:, 0], cell[:, 1])
    n_cells = width * height
    if n_cells < 2**31:
        _, first = np.unique(a * n_cells + b, return_index=True)
    else:  # a grid too fine for one int64 pair key (not a picture anyone draws)
        _, first = np.unique(np.stack([a, b], axis=1), axis=0, return_index=True)
    q = q[np.sort(first)]
    if len(q) > max_segments:
        q = q[_sample_runs(len(q), max_segments, seed)]
    return (q + lo + 0.5) * pixel


def _sample_runs(n: int, k: int, seed: int) -> np.ndarray:
    """Sorted indices of at most k of n items, in whole runs of `_THIN_BLOCK` consecutive ones.

    A tree's chains are stored contiguously, so a picture thinned this way shows fewer but
    unbroken motions instead of scattered dashes.
    """
    n_blocks = -(-n // _THIN_BLOCK)
    take = min(max(1, k // _THIN_BLOCK), n_blocks)
    mask = np.zeros(n_blocks, dtype=bool)
    mask[np.random.default_rng(seed).choice(n_blocks, size=take, replace=False)] = True
    return np.flatnonzero(mask[np.arange(n) // _THIN_BLOCK])[:k]


def join_segments(segs) -> list[np.ndarray]:
    """Consecutive segments that touch (one's end is the next one's start) as polylines.

    Agg's cost is mostly per path, so a chain of 32 segments drawn as one polyline is about
    as cheap as one segment; `thin_segments` keeps a tree's chains in order for this.

    Args:
        segs: f[K, 2, 2].

    Returns:
        Polylines f[n_i + 1, 2] whose segment counts n_i sum to K.
    """
    s = np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)
    if len(s) == 0:
        return []
    breaks = np.flatnonzero(np.any(s[1:, 0] != s[:-1, 1], axis=1)) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(s)]])
    return [np.concatenate([s[a:a + 1, 0], s[a:b, 1]]) for a, b in zip(starts, ends)]


def _pixel_size(ax) -> float:
    """Metres per pixel of `ax` (the larger of the two axes, before any drawing)."""
    fig = ax.figure
    w_in, h_in = fig.get_size_inches()
    pos = ax.get_position()
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    px_w = max(pos.width * w_in * fig.dpi, 1.0)
    px_h = max(pos.height * h_in * fig.dpi, 1.0)
    # Equal aspect: the data fits the smaller side, so the pixel is the larger quotient.
    return max(abs(x1 - x0) / px_w, abs(y1 - y0) / px_h)


# --------------------------------------------------------------------------- layers


def draw_scene(ax, scene, robot=None) -> None:
    """Bounds frame, obstacles, numbered goals and the start (with footprints if `robot`).

    Args:
        ax: a matplotlib Axes.
        scene: a `mgmm_jax.world.scene.Scene`.
        robot: optional `Robot`; its body rectangles are drawn at the start state.
    """
    from matplotlib.collections import PatchCollection, PolyCollection
    from matplotlib.patches import Circle as CirclePatch
    from matplotlib.patches import Polygon as PolygonPatch
    from matplotlib.patches import Rectangle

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
                arrowprops={"arrowstyle": "-|>", "color": START, "linewidth": 1.2,
                                "shrinkA": 0, "shrinkB": 0},
                zorder=Z_START + 0.1)


def draw_roadmap(ax, vertices, edges=None, max_segments: int = DEFAULT_MAX_SEGMENTS) -> int:
    """A roadmap: light thin lines along `edges` (thinned) and small dots at `vertices`.

    Args:
        vertices: f[N,2] (extra columns are ignored).
        edges: i[M,2] vertex index pairs, or None for dots only.
        max_segments: at most this many edge segments are drawn (`thin_segments`).

    Returns:
        The number of edge segments drawn.
    """
    from matplotlib.collections import LineCollection

    v = np.asarray(vertices, dtype=np.float64)
    if v.size == 0:
        return 0
    v = v.reshape(len(v), -1)[:, :2]
    drawn = 0
    if edges is not None:
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        e = e[np.all((e >= 0) & (e < len(v)), axis=1)]
        if len(e):
            segs = thin_segments(v[e], _pixel_size(ax), max_segments)
            drawn = len(segs)
            ax.add_collection(LineCollection(join_segments(segs), colors=ROADMAP_LINE,
                                             linewidths=0.6,
                                             zorder=Z_ROADMAP))
    ax.plot(v[:, 0], v[:, 1], marker="o", markersize=1.5, color=ROADMAP_DOT,
            linestyle="none", zorder=Z_ROADMAP + 0.1)
    return drawn


def draw_tree(ax, states, parent, max_segments: int = DEFAULT_MAX_SEGMENTS) -> int:
    """A search tree as thin parent->child segments: one LineCollection, thinned.

    Args:
        states: f[N,dx] node states; only (x, y) are used.
        parent: i[N] parent index of each node; roots have a negative index or themselves.
        max_segments: at most this many segments are drawn (`thin_segments`).

    Returns:
        The number of segments drawn.

    Raises:
        ValueError: `states` and `parent` differ in length.
    """
    from matplotlib.collections import LineCollection

    s = np.asarray(states)
    if s.size == 0:
        return 0
    xy = s.reshape(len(s), -1)[:, :2].astype(np.float64)
    p = np.asarray(parent, dtype=np.int64).reshape(-1)
    if p.shape[0] != xy.shape[0]:
        raise ValueError(f"draw_tree: {xy.shape[0]} states but {p.shape[0]} parents")
    child = np.arange(len(p))
    keep = (p >= 0) & (p < len(p)) & (p != child)
    if not keep.any():
        return 0
    segs = np.stack([xy[p[keep]], xy[child[keep]]], axis=1)
    segs = thin_segments(segs, _pixel_size(ax), max_segments)
    ax.add_collection(LineCollection(join_segments(segs), colors=TREE, linewidths=0.4,
                                     zorder=Z_TREE))
    return len(segs)


def draw_trajectory(ax, states, robot=None, goal_reached_at=None, every=None) -> None:
    """A trajectory: a thick line, robot footprints every `every` states, goal-reach marks.

    Args:
        states: f[T,dx] (or f[T,2] for a bare path; footprints then need dx columns).
        robot: optional `Robot`; footprints are drawn when the states have its dx columns.
        goal_reached_at: optional i[K] state indices where goals are reached.
        every: footprint spacing in states; default about 20 footprints along the path.
            The last state always gets one.
    """
    from matplotlib.collections import PolyCollection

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


def tour_paths(roadmap, goal_order, scene) -> list[np.ndarray]:
    """The guide's tour as polylines: the roadmap's shortest path between consecutive stops.

    The first leg runs from the start vertex to goal ``goal_order[0]``, each next one from
    the previous goal's vertex. Without a roadmap (None) the legs are straight lines.

    Args:
        roadmap: a `Roadmap` (`debug["roadmap"]`) or None.
        goal_order: goal indices in visiting order (`Solution.goal_order`).
        scene: the Scene (start and goal centres).

    Returns:
        One f64[n, 2] polyline per leg (empty list for an empty order).
    """
    order = [int(g) for g in goal_order]
    if not order:
        return []
    if roadmap is None:
        pts = np.concatenate([np.asarray(scene.start, dtype=np.float64)[None, :2],
                              np.asarray(scene.goals, dtype=np.float64)[order, :2]])
        return [pts[k:k + 2] for k in range(len(order))]
    legs, vertex = [], int(roadmap.start_vertex)
    for g in order:
        legs.append(np.asarray(roadmap.xy, dtype=np.float64)[roadmap.path(vertex, g)])
        vertex = int(roadmap.goal_vertex[g])
    return legs


def draw_tour(ax, tour) -> None:
    """A tour: dashed lines along each leg, with an arrow head where the leg arrives.

    Args:
        tour: a list of polylines f[n,2] (one per leg, as `tour_paths` gives), or an
            array f[K,2] of points visited in order (drawn as straight legs).
    """
    if tour is None:
        return
    if isinstance(tour, np.ndarray) or (len(tour) and np.ndim(tour[0]) == 1):
        p = np.asarray(tour, dtype=np.float64)
        if p.size == 0:
            return
        p = p.reshape(len(p), -1)[:, :2]
        legs = [p[k:k + 2] for k in range(len(p) - 1)]
    else:
        legs = [np.asarray(leg, dtype=np.float64).reshape(-1, 2) for leg in tour]
    for leg in legs:
        if len(leg) < 2:
            continue
        ax.plot(leg[:, 0], leg[:, 1], color=TOUR, linewidth=1.2, linestyle="--",
                zorder=Z_TOUR)
        ax.annotate("", xy=tuple(leg[-1]), xytext=tuple(leg[-2]),
                    arrowprops={"arrowstyle": "-|>", "color": TOUR, "linewidth": 1.2,
                                    "shrinkA": 0, "shrinkB": 3, "mutation_scale": 12},
                    zorder=Z_TOUR)


def draw_legend(ax, layers) -> None:
    """A legend naming the colour of the scene parts and of every layer in `layers`."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=OBSTACLE_FACE, edgecolor=OBSTACLE_EDGE, label="obstacle"),
               Patch(facecolor=GOAL_FACE, edgecolor=GOAL_EDGE, label="goal (number = index)"),
               Line2D([], [], color=START, marker="o", linestyle="none", label="start")]
    labels = {
        "tree": Line2D([], [], color=TREE, linewidth=1.5, label="search tree"),
        "roadmap": Line2D([], [], color=ROADMAP_LINE, linewidth=1.5, marker="o",
                          markersize=3, markerfacecolor=ROADMAP_DOT,
                          markeredgecolor=ROADMAP_DOT, label="roadmap"),
        "tour": Line2D([], [], color=TOUR, linewidth=1.2, linestyle="--",
                       label="tour (guide's roadmap paths)"),
        "trajectory": Line2D([], [], color=TRAJECTORY, linewidth=2.2, marker="o",
                             markerfacecolor="white", label="trajectory (o = goal reached)"),
    }
    handles += [labels[name] for name in layers]
    # Below the axes: inside, it would hide goals or obstacles in some corner.
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.035), ncol=4,
              fontsize=7, frameon=False, handlelength=2.2, columnspacing=1.2)


# --------------------------------------------------------------------------- figures


def make_figure(scene, title=None, size_in: float = DEFAULT_SIZE_IN, dpi: int = DEFAULT_DPI):
    """A square Agg figure with one axes fitted to the scene bounds (equal aspect).

    Returns:
        (fig, ax). The PNG of `fig` is round(size_in * dpi) pixels on each side.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_in, size_in), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes(_AXES_RECT)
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


def _tree_parts(tree):
    """(states, parent) of a MotionTree (its live rows) or a (states, parent) pair."""
    if hasattr(tree, "states") and hasattr(tree, "parent"):
        n = int(getattr(tree, "size", len(tree.parent)))
        return tree.states[:n], tree.parent[:n]
    return tree


def _roadmap_parts(roadmap):
    """(vertices, edges or None) of a Roadmap, a (vertices, edges) pair or bare vertices."""
    if hasattr(roadmap, "xy") and hasattr(roadmap, "edges"):
        return roadmap.xy, roadmap.edges
    if isinstance(roadmap, tuple):
        return roadmap
    return roadmap, None


def figure(scene, robot=None, tree=None, roadmap=None, trajectory=None, tour=None,
           title=None, dpi: int = DEFAULT_DPI, size_in: float = DEFAULT_SIZE_IN, every=None,
           layers=None, legend: bool = True, max_segments: int = DEFAULT_MAX_SEGMENTS):
    """Draw the given layers over the scene; returns the matplotlib Figure (not saved).

    Arguments as `render`. In a notebook, ``display(fig)`` (IPython) shows it inline.

    Returns:
        (fig, counts): counts maps "tree" and "roadmap" to the number of segments drawn.
    """
    use = parse_layers(layers)
    fig, ax = make_figure(scene, title=title, size_in=size_in, dpi=dpi)
    counts = {"tree": 0, "roadmap": 0}
    drawn = []
    if tree is not None and "tree" in use:
        counts["tree"] = draw_tree(ax, *_tree_parts(tree), max_segments=max_segments)
        drawn.append("tree")
    if roadmap is not None and "roadmap" in use:
        counts["roadmap"] = draw_roadmap(ax, *_roadmap_parts(roadmap), max_segments=max_segments)
        drawn.append("roadmap")
    draw_scene(ax, scene, robot)
    if tour is not None and "tour" in use and len(tour):
        draw_tour(ax, tour)
        drawn.append("tour")
    if trajectory is not None and "trajectory" in use:
        states, reached = _trajectory_parts(trajectory)
        if len(states):
            draw_trajectory(ax, states, robot=robot, goal_reached_at=reached, every=every)
            drawn.append("trajectory")
    if legend:
        draw_legend(ax, drawn)
    return fig, counts


def render(path, scene, robot=None, tree=None, roadmap=None, trajectory=None, tour=None,
           title=None, dpi: int = DEFAULT_DPI, size_in: float = DEFAULT_SIZE_IN,
           every=None, layers=None, legend: bool = True,
           max_segments: int = DEFAULT_MAX_SEGMENTS) -> Path:
    """Draw the given layers over the scene and write one PNG, atomically.

    Args:
        path: output file; its folder is created if missing.
        scene: the Scene.
        robot: optional Robot (start footprint, trajectory footprints).
        tree: optional `MotionTree` (``debug["tree"]``) or (states f[N,dx], parent i[N]).
        roadmap: optional `Roadmap` (``debug["roadmap"]``), (vertices f[N,2], edges i[M,2]
            or None) or bare vertices f[N,2].
        trajectory: optional states f[T,dx], an object with `.states` (and optionally
            `.goal_reached_at`, e.g. a `Solution`), or an `mgmm-solution/1` dict.
        tour: optional list of polylines f[n,2] (`tour_paths`), or f[K,2] points visited in
            order (straight legs).
        title: figure title; the scene name by default.
        dpi, size_in: the PNG is round(size_in * dpi) pixels square.
        every: footprint spacing along the trajectory (see `draw_trajectory`).
        layers: which of "tree", "roadmap", "tour", "trajectory" to draw (a comma string or
            a list; None = all that are given).
        legend: draw the colour legend.
        max_segments: the most tree (and roadmap) segments drawn (`thin_segments`).

    Returns:
        The path written, as a `Path`.

    Raises:
        MgmmError: an unknown layer name. ValueError: a tree whose arrays differ in length.
    """
    path = Path(path)
    fig, _ = figure(scene, robot=robot, tree=tree, roadmap=roadmap, trajectory=trajectory,
                    tour=tour, title=title, dpi=dpi, size_in=size_in, every=every,
                    layers=layers, legend=legend, max_segments=max_segments)
    with atomic_open(path, "wb") as fh:
        # zlib level 1: a dense tree picture saves in about half the time of the default 6,
        # and the files come out about as small (measured on 1000 px tree pictures).
        fig.savefig(fh, format="png", dpi=dpi, facecolor="white",
                    pil_kwargs={"compress_level": 1})
    return path
