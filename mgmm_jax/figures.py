"""The seed paper's figures from benchmark results CSVs, as PNG and SVG.

    python -m mgmm_jax.figures results.csv [more.csv ...] --out figures/
    python -m mgmm_jax.figures results.csv --out figures/ --figures runtime published
    python -m mgmm_jax.figures results.csv --out figures/ --memory maze-9.npz --scenes DIR

The CSVs are results files of `python -m mgmm_jax.bench` (docs/formats.md; several are read
as one, a run in a later file replacing the same (scene, robot, planner, seed) of an earlier
one). Four figures, each written as `<name>.png` and `<name>.svg` into `--out`, one line
printed per file:

* ``runtime``: runtime against the number of goals, one panel per (planner, robot), one line
  per family: the seed's statistic (the mean after removing the fastest and slowest 25 % of
  the runs, over warm runs, unsolved runs counted at their time) with first-to-third quartile
  bars, log scale (the seed's "Runtime Results" figure, a-f);
* ``distance``: solution length against the number of goals, one panel per family, MGMM
  against DROMOS (every planner of the CSV, said so in the title, when it has no MGMM runs):
  the median over solved runs with quartile bars (the seed's "Solution Distance" figure);
* ``published``: ours against the published C++ results of the same instances (car; each
  planner against its own published counterpart), per cell: time (the seed's statistic over
  the runs that have a published time, log scale) and length (medians over the runs both
  solved, with the median ratio ours / published above each pair);
* ``predictions``: the motion memory's best (k=1) path between every two points of one scene
  of each family, drawn over the obstacles (the seed's predictions figure). Needs a memory
  for the scene's cell: the shipped bundle (`mgmm_jax.load_memory(cell)`) or `--memory`
  bundles; without one the figure is skipped with a one-line message.

Every statistic comes from `mgmm_jax.bench.summary` (`trimmed_mean`, `median`, `quartiles`)
over the same rows its tables use, so a figure shows the numbers of `--summary-only`.
matplotlib is imported inside the functions (Agg canvas, no pyplot): importing this module
costs nothing until a figure is drawn. A cell is named `<family>-<points>` with points =
goals + 1 (the start is one of the cell's points).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

from mgmm_jax.atomic import atomic_open
from mgmm_jax.bench.summary import finite_float
from mgmm_jax.errors import MgmmError

FIGURES = ("runtime", "distance", "published", "predictions")
FORMATS = ("png", "svg")
EXAMPLES = Path(__file__).resolve().parent / "data" / "examples"
# The planners in the seed's order; planners the CSV names besides these follow, sorted.
PLANNER_ORDER = ("mgmm", "dromos", "sequential-rrt")
PLANNER_LABEL = {"mgmm": "MGMM", "dromos": "DROMOS", "sequential-rrt": "SequentialRRT"}
PLANNER_COLOR = {"mgmm": "#d62728", "dromos": "#1f77b4", "sequential-rrt": "#2ca02c"}
FAMILY_COLOR = {"random": "#1f77b4", "curve": "#ff7f0e", "maze": "#2ca02c",
                "storage": "#9467bd", "any": "#8c564b"}
ROBOT_STYLE = {"car": ("-", "o"), "snake": ("--", "s")}
PUBLISHED_COLOR = "#7f7f7f"
PREDICTED_PATH = "#d62728"
# Columns every figure reads; the published figure also reads published_solved,
# published_length and published_time where a file has them (and is skipped where not).
REQUIRED = ("scene", "family", "goals", "robot", "planner", "seed", "solved", "runtime_s",
            "length", "reason", "warm")
DEFAULT_DPI = 150
_CELL_NAME = re.compile(r"^(random|curve|maze|storage|any)-(\d+)")


class FigureError(MgmmError):
    """Bad input to the figures: a missing or malformed CSV, an empty selection."""


class NothingToDraw(FigureError):
    """A figure has no data in this input (no published results, no motion memory): the
    command skips it with a one-line message instead of failing."""


# --------------------------------------------------------------------------- input


def load_results(paths, log=print) -> list[dict]:
    """The rows of one or more bench results CSVs, read as one.

    A run (scene, robot, planner, seed) found more than once is kept from its last line
    (of the last file that has it).
    Repairs the bench reader makes (a truncated last line, lines of the wrong width) are
    logged, not fatal.

    Raises:
        FigureError: a missing file, a file without a header or without the REQUIRED
            columns (named), or no runs in any file.
    """
    from mgmm_jax.bench.results import KEY, read_csv

    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise FigureError("no results CSV given")
    by_key: dict[tuple, dict] = {}
    replaced = 0
    for path in paths:
        if not path.is_file():
            raise FigureError(f"{path}: no such results file")
        try:
            header, rows, problems = read_csv(path)
        except (OSError, UnicodeDecodeError) as exc:
            raise FigureError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None
        if header is None:
            raise FigureError(f"{path}: empty file (no header line)")
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise FigureError(f"{path}: not a bench results file: missing column"
                              f"{'s' * (len(missing) > 1)} {', '.join(missing)}")
        for p in problems:
            log(f"{path}: {p}")
        for r in rows:
            k = tuple(r[c] for c in KEY)
            replaced += k in by_key
            by_key[k] = r
    if replaced:
        log(f"{replaced} run{'s' * (replaced > 1)} found more than once: the last kept")
    if not by_key:
        raise FigureError(f"{', '.join(map(str, paths))}: no runs (only a header)")
    return list(by_key.values())


def _int(value) -> int | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return int(v) if math.isfinite(v) and v == int(v) else None


def _planner_key(p: str):
    return (PLANNER_ORDER.index(p), p) if p in PLANNER_ORDER else (len(PLANNER_ORDER), p)


def _family_key(f: str):
    from mgmm_jax.bench.tasks import FAMILY_ORDER

    return (FAMILY_ORDER.index(f), f) if f in FAMILY_ORDER else (len(FAMILY_ORDER), f)


def cell_label(family: str, goals: int) -> str:
    """`maze`, 8 -> `maze-9`: the cell of a scene with `goals` goals (start + goals points)."""
    return f"{family or '?'}-{goals + 1}"


# --------------------------------------------------------------------------- statistics


@dataclasses.dataclass(frozen=True)
class GroupStats:
    """The statistics of one (family, goals, robot, planner) group, as the summary's table.

    Times in seconds over the group's warm runs that planned (not errors): `trimmed` the
    seed's statistic, `median`, `q1`/`q3` the quartiles (None where no such run). Lengths
    in metres over the solved runs. `solved_pct` over all the group's runs.
    """

    family: str
    goals: int
    robot: str
    planner: str
    runs: int
    solved_pct: float
    errors: int
    warm_runs: int
    trimmed: float | None
    median: float | None
    q1: float | None
    q3: float | None
    length: float | None
    length_q1: float | None
    length_q3: float | None


def group_rows(rows) -> dict[tuple, list[dict]]:
    """Rows by (family, goals, robot, planner), goals as int; rows without a goal count are
    left out (they have no place on a goals axis)."""
    groups = defaultdict(list)
    for r in rows:
        g = _int(r.get("goals"))
        if g is not None:
            groups[(r.get("family", "") or "", g, r["robot"], r["planner"])].append(r)
    return dict(groups)


def group_stats(rows) -> dict[tuple, GroupStats]:
    """GroupStats per (family, goals, robot, planner), with the row selection of
    `mgmm_jax.bench.summary.group_cells` and its statistics functions."""
    from mgmm_jax.bench.results import is_error
    from mgmm_jax.bench.summary import median, quartiles, trimmed_mean

    out = {}
    for key, g in group_rows(rows).items():
        timed = [r for r in g if not is_error(r)]
        solved = [r for r in timed if r.get("solved") == "1"]
        warm_t = [r.get("runtime_s") for r in timed if r.get("warm") == "1"]
        lengths = [r.get("length") for r in solved]
        q1, q3 = quartiles(warm_t)
        l1, l3 = quartiles(lengths)
        out[key] = GroupStats(*key, runs=len(g), solved_pct=100.0 * len(solved) / len(g),
                              errors=len(g) - len(timed), warm_runs=len(warm_t),
                              trimmed=trimmed_mean(warm_t), median=median(warm_t), q1=q1, q3=q3,
                              length=median(lengths), length_q1=l1, length_q3=l3)
    return out


@dataclasses.dataclass(frozen=True)
class PublishedStats:
    """Ours against the published C++ result on the same instances, one (cell, planner), car.

    Times over our warm runs that planned and whose instance has a published time (`paired`
    of them): the seed's statistic and quartiles of ours and of the published times of the
    same instances. Lengths over the runs both solved (`both` of them): medians of ours and
    of the published, and the median of ours / published (the summary's `ratio`).
    """

    family: str
    goals: int
    planner: str
    paired: int
    time: float | None
    time_q1: float | None
    time_q3: float | None
    pub_time: float | None
    pub_time_q1: float | None
    pub_time_q3: float | None
    both: int
    length: float | None
    pub_length: float | None
    ratio: float | None


def published_stats(rows) -> dict[tuple, PublishedStats]:
    """PublishedStats per (family, goals, planner) of the car rows with published results
    (none where the CSV has no published columns)."""
    from mgmm_jax.bench.results import is_error
    from mgmm_jax.bench.summary import median, quartiles, trimmed_mean

    out = {}
    for (fam, goals, robot, planner), g in group_rows(rows).items():
        pub = [r for r in g if r.get("published_solved") in ("0", "1")]
        if robot != "car" or not pub:
            continue
        paired = [r for r in pub if not is_error(r) and r.get("warm") == "1"
                  and finite_float(r.get("runtime_s")) is not None
                  and finite_float(r.get("published_time")) is not None]
        both = [r for r in pub if not is_error(r) and r.get("solved") == "1"
                and r["published_solved"] == "1" and finite_float(r.get("length"))
                and finite_float(r.get("published_length"))]
        ours_t = [r["runtime_s"] for r in paired]
        pub_t = [r["published_time"] for r in paired]
        q1, q3 = quartiles(ours_t)
        p1, p3 = quartiles(pub_t)
        out[(fam, goals, planner)] = PublishedStats(
            fam, goals, planner, paired=len(paired), time=trimmed_mean(ours_t), time_q1=q1,
            time_q3=q3, pub_time=trimmed_mean(pub_t), pub_time_q1=p1, pub_time_q3=p3,
            both=len(both), length=median(r["length"] for r in both),
            pub_length=median(r["published_length"] for r in both),
            ratio=median(float(r["length"]) / float(r["published_length"]) for r in both))
    return out


# --------------------------------------------------------------------------- drawing


def _new_figure(width: float, height: float, dpi: int = DEFAULT_DPI):
    """An Agg figure (no pyplot, no display)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def _err(center, lo, hi) -> tuple[float, float]:
    """Error bar extents below and above `center` (>= 0: the seed's mean may lie outside
    the quartiles when a quarter of the runs are far out)."""
    return (max(center - lo, 0.0) if lo is not None else 0.0,
            max(hi - center, 0.0) if hi is not None else 0.0)


def _log_y(ax) -> None:
    """Log y axis with plain tick labels (0.2, 1, 10), not 2x10^-1."""
    from matplotlib.ticker import LogFormatter

    class Plain(LogFormatter):
        def __call__(self, x, pos=None):  # matplotlib's choice of labels, printed plainly
            return f"{x:g}" if super().__call__(x, pos) else ""

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(Plain())
    ax.yaxis.set_minor_formatter(Plain(labelOnlyBase=False))


def _shared_legend(fig, axes) -> None:
    """One legend under the figure with every label of `axes` once."""
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8,
               frameon=False)


def _goal_ticks(ax, goals) -> None:
    goals = sorted(set(goals))
    ax.set_xticks(goals)
    ax.set_xticklabels([str(g) for g in goals])
    if goals:
        pad = max(0.5, 0.08 * (goals[-1] - goals[0]))
        ax.set_xlim(goals[0] - pad, goals[-1] + pad)


def runtime_figure(stats: dict[tuple, GroupStats], dpi: int = DEFAULT_DPI):
    """Runtime against goals: a panel per (planner, robot), a line per family.

    Args:
        stats: `group_stats(rows)`.

    Returns:
        The matplotlib Figure (rows: robots; columns: planners; a pair without runs says so).

    Raises:
        NothingToDraw: no group has a warm run.
    """
    drawn = {k: s for k, s in stats.items() if s.trimmed is not None}
    if not drawn:
        raise NothingToDraw("runtime: no warm runs that planned (every run is an error or a "
                            "worker's first, compiling, run)")
    planners = sorted({k[3] for k in drawn}, key=_planner_key)
    robots = sorted({k[2] for k in drawn})
    families = sorted({k[0] for k in drawn}, key=_family_key)
    fig = _new_figure(3.6 * len(planners) + 0.4, 3.0 * len(robots) + 0.9, dpi)
    axes = fig.subplots(len(robots), len(planners), squeeze=False, sharex=True)
    letter = iter("abcdefghijklmnopqrstuvwxyz")
    for i, robot in enumerate(robots):
        for j, planner in enumerate(planners):
            ax = axes[i][j]
            ax.set_title(f"({next(letter)}) {PLANNER_LABEL.get(planner, planner)}, {robot}",
                         fontsize=10)
            cell = [s for k, s in drawn.items() if k[2] == robot and k[3] == planner]
            if not cell:
                ax.text(0.5, 0.5, "no runs in the CSV", ha="center", va="center",
                        transform=ax.transAxes, fontsize=9, color="0.4")
                ax.set_yticks([])
                continue
            for fam in families:
                pts = sorted((s for s in cell if s.family == fam), key=lambda s: s.goals)
                if not pts:
                    continue
                x = [s.goals for s in pts]
                y = [s.trimmed for s in pts]
                err = list(zip(*(_err(s.trimmed, s.q1, s.q3) for s in pts), strict=True))
                ax.errorbar(x, y, yerr=err, color=FAMILY_COLOR.get(fam, "0.3"), marker="o",
                            markersize=4, linewidth=1.4, capsize=3, label=fam or "?")
                for s in pts:  # the success rate where it is not all
                    if s.solved_pct < 100.0:
                        ax.annotate(f"{s.solved_pct:.0f}%", (s.goals, s.trimmed),
                                    textcoords="offset points", xytext=(4, -9), fontsize=6,
                                    color=FAMILY_COLOR.get(fam, "0.3"))
            _log_y(ax)
            ax.grid(True, which="both", axis="y", linewidth=0.3, alpha=0.6)
            _goal_ticks(ax, [s.goals for s in stats.values()])
            if j == 0:
                ax.set_ylabel("runtime (s)")
            if i == len(robots) - 1:
                ax.set_xlabel("goals")
    _shared_legend(fig, [ax for row in axes for ax in row])
    fig.suptitle("Runtime: mean of the warm runs without the fastest and slowest 25 %\n"
                 "(bars: quartiles; % = solved, where < 100 %)", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    return fig


def distance_figure(stats: dict[tuple, GroupStats], dpi: int = DEFAULT_DPI):
    """Solution length against goals, a panel per family: MGMM against DROMOS, or every
    planner of the CSV when it has no MGMM runs (the title says so).

    Returns:
        (figure, note): note is "" or the sentence the title carries about the planners.

    Raises:
        NothingToDraw: no solved run.
    """
    drawn = {k: s for k, s in stats.items() if s.length is not None}
    if not drawn:
        raise NothingToDraw("distance: no solved runs")
    present = sorted({k[3] for k in drawn}, key=_planner_key)
    if "mgmm" in present:
        planners = [p for p in ("mgmm", "dromos") if p in present]
        note = "" if "dromos" in present else "no DROMOS runs in the CSV"
    else:
        planners = present
        note = "no MGMM runs in the CSV: the planners it has"
    drawn = {k: s for k, s in drawn.items() if k[3] in planners}
    families = sorted({k[0] for k in drawn}, key=_family_key)
    robots = sorted({k[2] for k in drawn})
    fig = _new_figure(3.3 * len(families) + 0.4, 3.6, dpi)
    axes = fig.subplots(1, len(families), squeeze=False)[0]
    for ax, fam in zip(axes, families, strict=True):
        ax.set_title(fam or "?", fontsize=10)
        for planner in planners:
            for robot in robots:
                pts = sorted((s for k, s in drawn.items()
                              if k[0] == fam and k[2] == robot and k[3] == planner),
                             key=lambda s: s.goals)
                if not pts:
                    continue
                style, marker = ROBOT_STYLE.get(robot, (":", "^"))
                err = list(zip(*(_err(s.length, s.length_q1, s.length_q3) for s in pts),
                               strict=True))
                ax.errorbar([s.goals for s in pts], [s.length for s in pts], yerr=err,
                            color=PLANNER_COLOR.get(planner, "0.3"), linestyle=style,
                            marker=marker, markersize=4, linewidth=1.4, capsize=3,
                            label=f"{PLANNER_LABEL.get(planner, planner)}, {robot}")
        _goal_ticks(ax, [k[1] for k in drawn if k[0] == fam])
        ax.set_xlabel("goals")
        ax.grid(True, axis="y", linewidth=0.3, alpha=0.6)
    axes[0].set_ylabel("solution length (m)")
    _shared_legend(fig, axes)
    title = "Solution length: median over solved runs (bars: quartiles)"
    if note:
        title += f" ({note})"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.94))
    return fig, note


def published_figure(pstats: dict[tuple, PublishedStats], dpi: int = DEFAULT_DPI):
    """Ours against the published C++ results per cell: a row per planner, time and length.

    Args:
        pstats: `published_stats(rows)`.

    Raises:
        NothingToDraw: no car run with a published result.
    """
    import numpy as np

    if not pstats:
        raise NothingToDraw("published: no car runs with published results (published_* "
                            "columns empty)")
    planners = sorted({k[2] for k in pstats}, key=_planner_key)
    cells = sorted({k[:2] for k in pstats}, key=lambda c: (_family_key(c[0]), c[1]))
    labels = [cell_label(*c) for c in cells]
    x = np.arange(len(cells))
    w = 0.38
    fig = _new_figure(max(7.0, 0.75 * len(cells) * 2 + 1.0), 3.2 * len(planners) + 0.8, dpi)
    axes = fig.subplots(len(planners), 2, squeeze=False)
    for i, planner in enumerate(planners):
        name = PLANNER_LABEL.get(planner, planner)
        per_cell = [pstats.get((*c, planner)) for c in cells]
        ax_t, ax_l = axes[i]

        def bars(ax, attrs, per_cell=per_cell, name=name, planner=planner):
            """Paired bars (ours, published) of attrs = ((value, q1, q3) ours, ... C++)."""
            for shift, (v, lo, hi), color, label in (
                    (-w / 2, attrs[0], PLANNER_COLOR.get(planner, "0.3"), f"ours ({name})"),
                    (w / 2, attrs[1], PUBLISHED_COLOR, f"published C++ ({name})")):
                y = [np.nan if s is None or getattr(s, v) is None else getattr(s, v)
                     for s in per_cell]
                err = None
                if lo is not None:
                    err = np.array([(0.0, 0.0) if math.isnan(yy) else
                                    _err(yy, getattr(s, lo), getattr(s, hi))
                                    for s, yy in zip(per_cell, y, strict=True)]).T
                ax.bar(x + shift, y, w, color=color, label=label, yerr=err, capsize=2,
                       error_kw={"linewidth": 0.8})
            ax.set_xticks(x)
            ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
            ax.grid(True, which="both", axis="y", linewidth=0.3, alpha=0.6)
            ax.legend(fontsize=7, frameon=False, loc="upper left")

        bars(ax_t, (("time", "time_q1", "time_q3"), ("pub_time", "pub_time_q1", "pub_time_q3")))
        bars(ax_l, (("length", None, None), ("pub_length", None, None)))
        _log_y(ax_t)
        ax_t.set_ylabel("time (s)")
        ax_t.set_title(f"{name}, car: time (mean without fastest/slowest 25 %, "
                       "same instances; bars: quartiles)", fontsize=9)
        ax_l.set_ylabel("length (m)")
        ax_l.set_title(f"{name}, car: length (median, runs both solved; ours/C++ above)",
                       fontsize=9)
        for xi, s in zip(x, per_cell, strict=True):
            if s is not None and s.ratio is not None and s.length is not None:
                ax_l.annotate(f"{s.ratio:.2f}", (xi, max(s.length, s.pub_length or 0)),
                              textcoords="offset points", xytext=(0, 2), ha="center",
                              fontsize=6)
    fig.suptitle("Ours against the published C++ results (C++ on a Ryzen 9 5900X; ours on "
                 "the machine that ran the CSV)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return fig


def scene_cell(scene) -> str | None:
    """The cell of a scene (`maze-9`): its family (or its name's prefix) and goals + 1."""
    fam = scene.family
    if fam is None:
        m = _CELL_NAME.match(scene.name or "")
        fam = m.group(1) if m else None
    return None if fam is None else cell_label(fam, int(scene.n_goals))


def load_scenes(folder=None) -> list:
    """The `mgmm-scene/1` files of a folder (recursively, by name; default: the packaged
    examples).

    Raises:
        FigureError: a missing folder or one without scene files; SceneError of a bad file.
    """
    from mgmm_jax.world.scene import load_scene

    folder = Path(folder) if folder is not None else EXAMPLES
    if not folder.is_dir():
        raise FigureError(f"--scenes {folder}: no such folder")
    files = sorted(folder.rglob("*.json"))
    if not files:
        raise FigureError(f"--scenes {folder}: no scene files (*.json)")
    return [load_scene(f) for f in files]


def prediction_scenes(scenes, memories: dict, log=print) -> list[tuple]:
    """(scene, memory) per family that has a memory, in family order.

    The first scene (by name) of `scenes` whose cell has a memory; for a family with a
    memory but no such scene, a scene drawn by `make_family(family).sample(grid, 0)` of the
    memory's cell (the fewest points first), said so in `log`.
    """
    from mgmm_jax.memory.dataset import parse_cell
    from mgmm_jax.world.families import make_family

    picked = {}
    for scene in sorted(scenes, key=lambda s: s.name or ""):
        cell = scene_cell(scene)
        if cell is not None and memories.get(cell) is not None:
            picked.setdefault(cell.rsplit("-", 1)[0], (scene, memories[cell]))
    cells = sorted((c for c, m in memories.items() if m is not None),
                   key=lambda c: (parse_cell(c)[1], c))
    for cell in cells:
        family, grid = parse_cell(cell)
        if family not in picked:
            log(f"predictions: no {cell} scene among the scenes; drew "
                f"make_family({family!r}).sample({grid}, 0)")
            picked[family] = (make_family(family).sample(grid, 0), memories[cell])
    return [picked[f] for f in sorted(picked, key=_family_key)]


def memories_for(scenes, bundles=None) -> dict:
    """cell -> Memory (None where there is none): the bundle files given (MgmmError on a bad
    one), else the shipped bundle (`mgmm_jax.load_memory(cell)`) of every published cell and
    of every cell among `scenes`."""
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.world.families import FAMILY_NAMES

    out = {}
    if bundles:
        for b in bundles:
            mem = load_memory(Path(b))
            out[mem.cell] = mem
        return out
    cells = {f"{f}-{p}" for f in FAMILY_NAMES for p in (4, 9, 16)}
    cells |= {c for c in map(scene_cell, scenes) if c}
    for cell in sorted(cells):
        try:
            out[cell] = load_memory(cell)
        except MgmmError:  # no bundle ships for this cell (or an unknown cell name)
            out[cell] = None
    return out


def predictions_figure(pairs, dpi: int = DEFAULT_DPI):
    """The memory's best path between every two points of each scene, over the obstacles.

    Args:
        pairs: (scene, memory) per panel (`prediction_scenes`).

    Returns:
        The matplotlib Figure, a panel per scene.

    Raises:
        NothingToDraw: no pairs. MgmmError: a scene whose points are not its memory's.
    """
    import numpy as np
    from matplotlib.lines import Line2D

    from mgmm_jax import viz

    if not pairs:
        raise NothingToDraw("predictions: no scene with a motion memory for its cell")
    fig = _new_figure(4.2 * len(pairs), 4.9, dpi)
    axes = fig.subplots(1, len(pairs), squeeze=False)[0]
    for ax, (scene, memory) in zip(axes, pairs, strict=True):
        pred = memory.predict(scene, k=1)
        idx = memory.match(scene)  # the memory point of the start and of each goal
        lines = []
        for i in range(len(idx)):
            for j in range(i + 1, len(idx)):
                paths = pred.paths(int(idx[i]), int(idx[j]))
                if paths and len(paths[0]) > 1:
                    lines.append(np.asarray(paths[0], np.float64))
        xmin, ymin, xmax, ymax = np.asarray(scene.bounds, np.float64)
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal", adjustable="box")
        ax.tick_params(labelsize=6, length=2)
        viz.draw_scene(ax, scene)
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(lines, colors=PREDICTED_PATH, linewidths=1.0,
                                         alpha=0.7, zorder=viz.Z_TOUR))
        n = len(idx)
        ax.set_title(f"{scene.name} ({memory.cell})\n{len(lines)} of {n * (n - 1) // 2} "
                     "pairs predicted", fontsize=9)
    fig.legend(handles=[Line2D([], [], color=PREDICTED_PATH, label="predicted path (k=1)"),
                        Line2D([], [], color=viz.GOAL_FACE, marker="s", linestyle="none",
                               label="goal"),
                        Line2D([], [], color=viz.START, marker="o", linestyle="none",
                               label="start")],
               loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle("Motion memory: predicted goal-to-goal paths", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    return fig


# --------------------------------------------------------------------------- output


def save_figure(fig, out_dir, name: str, formats=FORMATS, dpi: int | None = None) -> list[Path]:
    """Write `fig` as out_dir/name.<format> for each format, atomically; returns the paths.

    SVGs carry no date and fixed element ids, so the same figure gives the same file.
    """
    import matplotlib

    out_dir = Path(out_dir)
    written = []
    for fmt in formats:
        path = out_dir / f"{name}.{fmt}"
        meta = {"Date": None} if fmt == "svg" else {}
        with matplotlib.rc_context({"svg.hashsalt": "mgmm_jax", "svg.fonttype": "none"}), \
                atomic_open(path, "wb") as fh:
            fig.savefig(fh, format=fmt, dpi=dpi or fig.dpi, facecolor="white", metadata=meta)
        written.append(path)
    return written


def make_figures(csvs, out_dir, figures=FIGURES, scenes_dir=None, bundles=None,
                 dpi: int = DEFAULT_DPI, formats=FORMATS, log=print) -> list[Path]:
    """Draw the chosen figures of the CSVs into out_dir; one line per file written (and
    per figure skipped) to `log`.

    Returns:
        The files written.

    Raises:
        FigureError: bad input (see `load_results`), an unknown figure name, or nothing at
            all to draw. MgmmError: a bad scene or memory bundle.
    """
    unknown = [f for f in figures if f not in FIGURES]
    if unknown:
        raise FigureError(f"unknown figure {unknown[0]!r}; known: {', '.join(FIGURES)}")
    rows = load_results(csvs, log=log)
    stats = group_stats(rows)
    if not stats:
        raise FigureError(f"{', '.join(map(str, csvs))}: no run has a goal count (goals "
                          "column empty)")
    written = []

    def draw(name):
        if name == "runtime":
            return runtime_figure(stats, dpi)
        if name == "distance":
            fig, note = distance_figure(stats, dpi)
            if note:
                log(f"distance: {note}")
            return fig
        if name == "published":
            return published_figure(published_stats(rows), dpi)
        scenes = load_scenes(scenes_dir)
        pairs = prediction_scenes(scenes, memories_for(scenes, bundles), log)
        if not pairs:
            raise NothingToDraw(
                "predictions: no motion memory ships for any cell; train one "
                "(python -m mgmm_jax.train --cell CELL) or give --memory BUNDLE")
        return predictions_figure(pairs, dpi)

    for name in figures:
        try:
            fig = draw(name)
        except NothingToDraw as exc:
            log(f"skipped {exc}")
            continue
        for path in save_figure(fig, out_dir, name, formats, dpi):
            log(f"wrote {path}")
            written.append(path)
    if not written:
        raise FigureError(f"{', '.join(map(str, csvs))}: nothing to draw for "
                          f"{', '.join(figures)}")
    return written


# --------------------------------------------------------------------------- CLI


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one `error:` line (exit 2)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def parser() -> argparse.ArgumentParser:
    ap = _OneLineParser(prog="python -m mgmm_jax.figures",
                        description="The seed paper's figures from bench results CSVs.")
    ap.add_argument("csv", nargs="+", help="results files of python -m mgmm_jax.bench")
    ap.add_argument("--out", required=True, help="folder for the PNG and SVG files")
    ap.add_argument("--figures", nargs="+", choices=FIGURES, default=list(FIGURES),
                    help="which figures (default: all)")
    ap.add_argument("--scenes", help="folder of scenes for the predictions figure (default: "
                    "the packaged examples)")
    ap.add_argument("--memory", nargs="+", metavar="BUNDLE",
                    help="memory bundles for the predictions figure (default: the shipped "
                    "bundle of each scene's cell)")
    ap.add_argument("--dpi", type=int, default=DEFAULT_DPI, help="PNG resolution")
    return ap


def main(argv=None) -> int:
    """`python -m mgmm_jax.figures`: 0 done, 2 bad input (one `error:` line)."""
    ap = parser()
    try:
        args = ap.parse_args(argv)
        if args.dpi <= 0:
            ap.error(f"--dpi {args.dpi}: must be positive")
    except SystemExit as exc:  # a usage error (one line, 2) or --help (0): a return code
        return exc.code if isinstance(exc.code, int) else 2
    try:
        make_figures(args.csv, args.out, args.figures, scenes_dir=args.scenes,
                     bundles=args.memory, dpi=args.dpi,
                     log=lambda m: print(m, flush=True))
    except MgmmError as exc:
        print(f"{ap.prog}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        with contextlib.suppress(OSError):
            sys.stdout.close()
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
