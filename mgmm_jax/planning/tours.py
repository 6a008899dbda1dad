"""Open-tour solvers over the goals of a multi-goal problem (host-side numpy).

A multi-goal planner repeatedly asks: "from this tree node / roadmap region, with
start->goal costs ``c[G]``, what is the cheapest order to visit the goals still in
the unreached set ``U``?"  The tour is *open*: it ends at the last goal, with no
return to the start.  Two solvers answer it behind one interface
(``cost``, ``tour``, ``costs``, ``num_goals``):

* :class:`TourTable` -- exact.  A Held-Karp DP over all goal subsets is run once per
  problem, giving ``best[S, j]`` = cheapest path that starts at goal ``j`` and visits
  all of ``S``.  A query is then ``min_j c[j] + best[U, j]``: O(G), independent of
  the start point, so any number of nodes can share one table.
* :class:`HeuristicTourSolver` -- for many goals: multi-start nearest neighbour
  followed by 2-opt and or-opt local search, per query, with an optional cache.

:func:`make_tour_solver` picks one by ``EXACT_MAX_GOALS``.

Measured build time of :meth:`TourTable.build` (random Euclidean costs, median of
3-7 builds, numpy 2.4 on the 2-core CPU development host, which was shared)::

    G =  8:   0.5 ms      G = 15:  20-24 ms   G = 17: 115 ms
    G = 12:   2.8 ms      G = 16:  45-49 ms   G = 20: ~2.4 s (one run)

Memory is ``2**G * G`` float64 plus as many int8: 4.4 MB at G = 15, 9.4 MB at
G = 16, 189 MB at G = 20.  A scalar query costs ~6 us at any G (numpy call
overhead).  A heuristic query (3 starts) costs ~5 ms at n = 20, ~13 ms at n = 40,
~100 ms at n = 100.

Costs may be asymmetric and may be ``np.inf`` (unreachable pair); a tour through an
unreachable pair costs ``inf``.  NaN and ``-inf`` are refused.  The diagonal of
``goal_dist`` is never read.  Goals are numbered ``0..G-1`` and sets of goals are
int bitmasks (bit ``g`` set = goal ``g`` in the set).
"""

from __future__ import annotations

import functools
import itertools
from collections import OrderedDict
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from mgmm_jax.errors import TourError

# The exact table is chosen up to here.  Build time grows ~x2.3 per extra goal:
# ~45 ms at G = 16 is negligible once per problem, ~115 ms / 20 MB at G = 17, and each
# further goal doubles both.  Past the threshold every query pays a heuristic local
# search (~5 ms at 20 goals, vs ~6 us for a table lookup), and a planner makes many
# queries, so the table is kept for as long as its build stays well under 100 ms.
EXACT_MAX_GOALS = 16

# Hard cap on the exact table: 2**20 * 20 float64 is 168 MB and a ~2.4 s build;
# beyond it memory and time become unreasonable for a per-problem precomputation.
MAX_TABLE_GOALS = 20


def _dp_step_iter(g: int):
    """The Held-Karp steps of `TourTable.build` for g goals, in order: (j, sets, prev) with
    `sets` the subsets of one popcount layer that hold goal j and `prev` = sets - j.
    Layers go by size, so every `prev` is final before it is read."""
    n = 1 << g
    masks = np.arange(n, dtype=np.int64)
    # Summed bit by bit: a [2**G, G] bit matrix would be 168 MB at G = 20.
    popcount = np.zeros(n, dtype=np.int64)
    for j in range(g):
        popcount += (masks >> j) & 1
    order = np.argsort(popcount, kind="stable")
    layer_starts = np.searchsorted(popcount[order], np.arange(g + 2))
    for size in range(2, g + 1):
        layer = order[layer_starts[size] : layer_starts[size + 1]]
        for j in range(g):
            sets = layer[(layer >> j) & 1 == 1]
            yield j, sets, sets ^ (1 << j)


# The steps depend on G alone: kept for the goal counts of the published cells and below
# (16 goals: 2 x 16 x 2**15 indices, 8 MB), they take a 15-goal table from 36 to 26 ms.
_CACHED_STEPS_GOALS = 16


@functools.lru_cache(maxsize=4)
def _dp_steps(g: int) -> tuple:
    """`_dp_step_iter(g)` kept (read-only arrays: every table of g goals shares them)."""
    steps = tuple(_dp_step_iter(g))
    for _, sets, prev in steps:
        sets.flags.writeable = prev.flags.writeable = False
    return steps


def _check_goal_dist(goal_dist: np.ndarray) -> np.ndarray:
    d = np.asarray(goal_dist, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise TourError(f"goal_dist must be square [G, G], got shape {d.shape}")
    off = ~np.eye(d.shape[0], dtype=bool)
    if np.isnan(d[off]).any() or (d[off] == -np.inf).any():
        raise TourError("goal_dist must not contain NaN or -inf off the diagonal")
    return d


def _check_start_costs(start_costs: np.ndarray, num_goals: int) -> np.ndarray:
    c = np.asarray(start_costs, dtype=np.float64)
    if c.shape != (num_goals,):
        raise TourError(f"start_costs must have shape ({num_goals},), got {c.shape}")
    if np.isnan(c).any() or (c == -np.inf).any():
        raise TourError("start_costs must not contain NaN or -inf")
    return c


def _check_mask(mask: int, num_goals: int) -> int:
    mask = int(mask)
    if mask < 0 or mask >> num_goals:
        raise TourError(f"mask {mask} has bits outside the {num_goals} goals")
    return mask


def mask_to_goals(mask: int) -> list[int]:
    """Goal indices of a bitmask, ascending.

    Args:
        mask: Bitmask of goals.

    Returns:
        The indices ``g`` with bit ``g`` set.
    """
    mask = int(mask)
    return [g for g in range(mask.bit_length()) if (mask >> g) & 1]


def goals_to_mask(goals: Sequence[int]) -> int:
    """Bitmask of a collection of goal indices.

    Args:
        goals: Goal indices.

    Returns:
        The bitmask with bit ``g`` set for every ``g`` in ``goals``.
    """
    mask = 0
    for g in goals:
        mask |= 1 << int(g)
    return mask


def tour_cost(order: Sequence[int], start_costs: np.ndarray, goal_dist: np.ndarray) -> float:
    """Cost of visiting goals in a given order from a start point.

    Args:
        order: Goal indices in visiting order (length n).
        start_costs: float[G], start -> goal costs.
        goal_dist: float[G, G], goal -> goal costs.

    Returns:
        ``start_costs[order[0]] + sum goal_dist[order[i], order[i+1]]``; 0 when empty.
    """
    if len(order) == 0:
        return 0.0
    o = np.asarray(order, dtype=np.intp)
    d = np.asarray(goal_dist, dtype=np.float64)
    return float(np.asarray(start_costs, dtype=np.float64)[o[0]] + d[o[:-1], o[1:]].sum())


def brute_force_tour(
    start_costs: np.ndarray, goal_dist: np.ndarray, goals: Sequence[int]
) -> tuple[list[int], float]:
    """Optimal open tour by enumerating every permutation (reference for tests).

    Permutations are costed in one vectorized pass, so n <= 9 is practical.

    Args:
        start_costs: float[G], start -> goal costs.
        goal_dist: float[G, G], goal -> goal costs.
        goals: The n goals to visit.

    Returns:
        ``(order, cost)``: the first cheapest permutation of ``goals`` in
        lexicographic order of ``itertools.permutations`` and its cost; ``([], 0.0)``
        for no goals.
    """
    goals = [int(g) for g in goals]
    if not goals:
        return [], 0.0
    c = np.asarray(start_costs, dtype=np.float64)
    d = np.asarray(goal_dist, dtype=np.float64)
    perms = np.array(list(itertools.permutations(goals)), dtype=np.intp)  # [n!, n]
    costs = c[perms[:, 0]] + d[perms[:, :-1], perms[:, 1:]].sum(axis=1)
    i = int(np.argmin(costs))
    return perms[i].tolist(), float(costs[i])


@runtime_checkable
class TourSolver(Protocol):
    """Interface shared by :class:`TourTable` and :class:`HeuristicTourSolver`."""

    @property
    def num_goals(self) -> int: ...

    def cost(self, start_costs: np.ndarray, unreached_mask: int) -> float: ...

    def tour(self, start_costs: np.ndarray, unreached_mask: int) -> tuple[list[int], float]: ...

    def costs(self, start_costs: np.ndarray, masks: np.ndarray) -> np.ndarray: ...

    def first_goals(self, start_costs: np.ndarray, masks: np.ndarray): ...


class TourTable:
    """Exact open-tour table over all goal subsets (Held-Karp, suffix form).

    Attributes:
        goal_dist: float[G, G], the goal -> goal costs it was built from.
        best: float[2**G, G]; ``best[S, j]`` is the minimum cost of a path that starts
            at goal ``j``, visits every goal of ``S`` and ends anywhere; ``inf`` when
            ``j`` is not in ``S`` (and for ``S = 0``).
        succ: int8[2**G, G]; the goal visited right after ``j`` on that path, -1 when
            ``S = {j}`` or ``j`` not in ``S``.
    """

    def __init__(self, goal_dist: np.ndarray, best: np.ndarray, succ: np.ndarray):
        self.goal_dist = goal_dist
        self.best = best
        self.succ = succ

    @property
    def num_goals(self) -> int:
        return self.goal_dist.shape[0]

    @classmethod
    def build(cls, goal_dist: np.ndarray) -> TourTable:
        """Runs the subset DP.

        The recursion is ``best[S, j] = min_{k in S - j} d[j, k] + best[S - j, k]``.
        Subsets are processed by popcount layer so every ``S - j`` is final before it
        is read; within a layer, one array op per ``j`` covers all subsets holding
        ``j``.  Because ``best[T, k] = inf`` for ``k`` not in ``T``, the min over
        ``k`` needs no membership mask.

        Args:
            goal_dist: float[G, G], cost from goal i to goal j; asymmetric and
                ``np.inf`` allowed, diagonal ignored.

        Returns:
            The table.

        Raises:
            TourError: if G > ``MAX_TABLE_GOALS`` or ``goal_dist`` is malformed.
        """
        d = _check_goal_dist(goal_dist)
        g = d.shape[0]
        if g > MAX_TABLE_GOALS:
            raise TourError(
                f"TourTable supports at most {MAX_TABLE_GOALS} goals, got G={g}; "
                "use make_tour_solver() for a heuristic"
            )
        n = 1 << g
        best = np.full((n, g), np.inf)
        succ = np.full((n, g), -1, dtype=np.int8)
        if g == 0:
            return cls(d, best, succ)
        goal_ids = np.arange(g)
        best[1 << goal_ids, goal_ids] = 0.0
        rows = np.arange(n >> 1)
        for j, sets, prev in (_dp_steps(g) if g <= _CACHED_STEPS_GOALS else _dp_step_iter(g)):
            vals = np.take(best, prev, axis=0)  # [n_sets, G]; np.take: ~1.3x fancy indexing
            vals += d[j]
            k = np.argmin(vals, axis=1)
            best[sets, j] = vals[rows[: sets.size], k]
            succ[sets, j] = k
        return cls(d, best, succ)

    def cost(self, start_costs: np.ndarray, unreached_mask: int) -> float:
        """Optimal open-tour cost from a start point.

        Args:
            start_costs: float[G], start -> goal costs (entries outside the mask are
                ignored).
            unreached_mask: Bitmask of the goals still to visit.

        Returns:
            The optimal cost, 0 for an empty mask, ``inf`` if no tour is finite.
        """
        g = self.num_goals
        mask = _check_mask(unreached_mask, g)
        if mask == 0:
            return 0.0
        c = _check_start_costs(start_costs, g)
        return float(np.min(c + self.best[mask]))

    def tour(self, start_costs: np.ndarray, unreached_mask: int) -> tuple[list[int], float]:
        """Optimal open tour from a start point, read back from the successor table.

        Args:
            start_costs: float[G], start -> goal costs.
            unreached_mask: Bitmask of the goals still to visit.

        Returns:
            ``(order, cost)``.  ``order`` is a permutation of the mask's goals;
            ``([], 0.0)`` for an empty mask.  When every tour costs ``inf``, all
            orders tie, and the goals are returned ascending with cost ``inf``.
        """
        g = self.num_goals
        mask = _check_mask(unreached_mask, g)
        if mask == 0:
            return [], 0.0
        c = _check_start_costs(start_costs, g)
        vals = c + self.best[mask]
        j = int(np.argmin(vals))
        total = float(vals[j])
        if not np.isfinite(total):
            return mask_to_goals(mask), np.inf
        order = [j]
        remaining = mask
        while True:
            nxt = int(self.succ[remaining, j])
            remaining ^= 1 << j
            if remaining == 0:
                break
            order.append(nxt)
            j = nxt
        return order, total

    def first_goals(self, start_costs: np.ndarray, masks: np.ndarray):
        """The first goal and the cost of the optimal tour for many queries at once.

        Args:
            start_costs: float[M, G].
            masks: int[M] nonzero bitmasks of unreached goals.

        Returns:
            (first int64[M], cost float64[M]); first is -1 where no tour is finite.
        """
        c = np.asarray(start_costs, dtype=np.float64).reshape(len(masks), self.num_goals)
        vals = c + self.best[np.asarray(masks, dtype=np.int64)]
        j = np.argmin(vals, axis=1)
        cost = vals[np.arange(len(j)), j]
        return np.where(np.isfinite(cost), j, -1), cost

    def costs(self, start_costs: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`cost` for many queries.

        Args:
            start_costs: float[M, G] (or float[G], shared by all queries).
            masks: int[M], bitmasks of unreached goals.

        Returns:
            float[M], optimal costs (0 where the mask is 0).
        """
        g = self.num_goals
        m = np.asarray(masks, dtype=np.int64)
        if m.ndim != 1:
            raise TourError(f"masks must be 1-D [M], got shape {m.shape}")
        if (m < 0).any() or (m >> g).any():
            raise TourError(f"masks have bits outside the {g} goals")
        c = np.asarray(start_costs, dtype=np.float64)
        if c.shape not in ((g,), (m.size, g)):
            raise TourError(f"start_costs must be [{m.size}, {g}] or [{g}], got {c.shape}")
        if g == 0:
            return np.zeros(m.size)
        out = np.min(c + self.best[m], axis=1)
        out[m == 0] = 0.0
        return out


# --------------------------------------------------------------------------------------
# Heuristic
# --------------------------------------------------------------------------------------


def _split_costs(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Splits costs into (finite part, count of inf) so search compares them exactly.

    Working on ``inf`` directly makes move deltas ``inf - inf = nan``, and a big
    finite stand-in loses the small costs to round-off; the pair compared
    lexicographically (fewest unreachable edges first) has neither problem.
    """
    inf = np.isinf(e)
    return np.where(inf, 0.0, e), inf.astype(np.float64)


def _nearest_neighbour_paths(d: np.ndarray) -> np.ndarray:
    """Nearest-neighbour open paths, one per choice of first goal, built together.

    Args:
        d: float[n, n], goal -> goal, diagonal ignored.

    Returns:
        int[n, n]; row ``f`` is the nearest-neighbour path that starts at goal ``f``.
    """
    n = d.shape[0]
    rows = np.arange(n)
    paths = np.empty((n, n), dtype=np.intp)
    paths[:, 0] = rows
    visited = np.eye(n, dtype=bool)
    cur = rows
    for step in range(1, n):
        cand = np.where(visited, np.inf, d[cur])
        nxt = np.argmin(cand, axis=1)
        paths[:, step] = nxt
        visited[rows, nxt] = True
        cur = nxt
    return paths


def _path_keys(paths: np.ndarray, ef: np.ndarray, ei: np.ndarray, start: int):
    """(inf count, finite cost) of extended paths [k, n] (start node prepended)."""
    full = np.concatenate([np.full((paths.shape[0], 1), start), paths], axis=1)
    a, b = full[:, :-1], full[:, 1:]
    return ei[a, b].sum(axis=1), ef[a, b].sum(axis=1)


def _best_move(di: np.ndarray, df: np.ndarray, valid: np.ndarray, tol: float):
    """Index of the lexicographically best improving move, or None.

    Args:
        di: float[...], change in the number of unreachable edges per move.
        df: float[...], change in the finite cost per move.
        valid: bool[...], which entries are real moves.
        tol: Minimum finite-cost decrease counted as an improvement.

    Returns:
        ``(flat_index, (d_inf, d_fin))`` of the best move, or None if none improves.
    """
    di = np.where(valid, di, np.inf)
    lo = di.min() if di.size else np.inf
    if lo > 0 or not np.isfinite(lo):
        return None
    cand = np.where(di == lo, df, np.inf)
    idx = int(np.argmin(cand))
    if lo == 0 and not cand.flat[idx] < -tol:
        return None
    return idx, (float(lo), float(cand.flat[idx]))


def _two_opt_deltas(p: np.ndarray, e: np.ndarray):
    """Cost change of reversing ``p[a..b]`` for all 1 <= a < b <= n.

    ``p`` is the extended path ``[START, goals..., END]`` (length n + 2) and ``e`` the
    extended cost matrix.  Reversal on an asymmetric matrix changes the segment's
    internal cost too, taken from prefix sums of forward and backward edges.

    Returns:
        float[n+2, n+2] deltas indexed [a, b] (entries outside 1 <= a < b <= n junk).
    """
    fwd = np.concatenate([[0.0], np.cumsum(e[p[:-1], p[1:]])])  # fwd[m]: P0..Pm
    bwd = np.concatenate([[0.0], np.cumsum(e[p[1:], p[:-1]])])
    pa_prev = p[np.maximum(np.arange(p.size) - 1, 0)]
    pb_next = p[np.minimum(np.arange(p.size) + 1, p.size - 1)]
    a = np.arange(p.size)[:, None]
    b = np.arange(p.size)[None, :]
    return (
        e[pa_prev[:, None], p[None, :]]
        + e[p[:, None], pb_next[None, :]]
        - e[pa_prev, p][:, None]
        - e[p, pb_next][None, :]
        + (bwd[b] - bwd[a])
        - (fwd[b] - fwd[a])
    )


def _or_opt_deltas(p: np.ndarray, e: np.ndarray, seg_len: int, reverse: bool):
    """Cost change of moving segment ``p[i..i+L-1]`` into edge ``(p[j], p[j+1])``.

    ``p`` is the extended path (length n + 2), segment starts ``i`` in ``1..n-L+1``,
    edges ``j`` in ``0..n``.  Edges touching the segment (``i-1 <= j <= i+L-1``) are
    not moves.  The delta is removal (close the gap) plus insertion (split an edge
    that survives the removal), so no intermediate path is built.

    Returns:
        (float[n+2, n+1] deltas indexed [i, j], bool[n+2, n+1] validity).
    """
    size = p.size
    n = size - 2
    i = np.arange(size)
    last_i = np.minimum(i + seg_len - 1, size - 1)
    after_i = np.minimum(i + seg_len, size - 1)
    prev_i = np.maximum(i - 1, 0)
    first, last = p[i], p[last_i]
    internal_fwd = np.zeros(size)
    internal_bwd = np.zeros(size)
    for t in range(seg_len - 1):
        lo, hi = np.minimum(i + t, size - 1), np.minimum(i + t + 1, size - 1)
        internal_fwd += e[p[lo], p[hi]]
        internal_bwd += e[p[hi], p[lo]]
    removal = e[p[prev_i], p[after_i]] - e[p[prev_i], first] - e[last, p[after_i]]
    if reverse:
        first, last = last, first
        removal = removal + internal_bwd - internal_fwd
    j = np.arange(n + 1)
    ea, eb = p[j], p[j + 1]
    insertion = e[ea[None, :], first[:, None]] + e[last[:, None], eb[None, :]] - e[ea, eb]
    delta = removal[:, None] + insertion
    ii, jj = i[:, None], j[None, :]
    valid = (ii >= 1) & (ii + seg_len - 1 <= n) & ((jj < ii - 1) | (jj > ii + seg_len - 1))
    return delta, valid


def _apply_or_opt(p: np.ndarray, i: int, j: int, seg_len: int, reverse: bool) -> np.ndarray:
    seg = p[i : i + seg_len]
    if reverse:
        seg = seg[::-1]
    if j < i:
        return np.concatenate([p[: j + 1], seg, p[j + 1 : i], p[i + seg_len :]])
    return np.concatenate([p[:i], p[i + seg_len : j + 1], seg, p[j + 1 :]])


def _local_search(p: np.ndarray, ef: np.ndarray, ei: np.ndarray, max_rounds: int) -> np.ndarray:
    """Best-improvement 2-opt + or-opt (L = 1, 2, 3, both orientations) to a local optimum.

    Each round costs every move of every kind on the current path (O(n^2) numpy
    work) and applies the single best one, so it is deterministic and terminates:
    the (inf count, finite cost) key strictly decreases.
    """
    n = p.size - 2
    moves = [(L, rev) for L in (1, 2, 3) for rev in (False, True) if L <= n and (L > 1 or not rev)]
    idx = np.arange(n + 2)
    two_opt_valid = (idx[:, None] >= 1) & (idx[:, None] < idx[None, :]) & (idx[None, :] <= n)
    for _ in range(max_rounds):
        cur_fin = ef[p[:-1], p[1:]].sum()
        tol = 1e-9 * (1.0 + abs(cur_fin))
        best = None  # (key, kind, payload)
        found = _best_move(_two_opt_deltas(p, ei), _two_opt_deltas(p, ef), two_opt_valid, tol)
        if found is not None:
            best = (found[1], "2opt", found[0])
        for L, rev in moves:
            df, valid = _or_opt_deltas(p, ef, L, rev)
            di, _ = _or_opt_deltas(p, ei, L, rev)
            found = _best_move(di, df, valid, tol)
            if found is not None and (best is None or found[1] < best[0]):
                best = (found[1], (L, rev), found[0])
        if best is None:
            break
        _, kind, flat = best
        if kind == "2opt":
            a, b = np.unravel_index(flat, (n + 2, n + 2))
            p = np.concatenate([p[:a], p[a : b + 1][::-1], p[b + 1 :]])
        else:
            L, rev = kind
            i, j = np.unravel_index(flat, (n + 2, n + 1))
            p = _apply_or_opt(p, int(i), int(j), L, rev)
    return p


def heuristic_tour(
    start_costs: np.ndarray,
    goal_dist: np.ndarray,
    goals: Sequence[int],
    max_rounds: int | None = None,
    n_starts: int = 3,
) -> tuple[list[int], float]:
    """Good (not necessarily optimal) open tour: nearest neighbour + 2-opt + or-opt.

    Builds one nearest-neighbour path per possible first goal (scored with the real
    start costs), then runs best-improvement local search with 2-opt (segment
    reversal) and or-opt (moving a segment of 1-3 goals, optionally reversed) from
    the ``n_starts`` cheapest of them, keeping the best result.  Asymmetric and
    ``inf`` costs are handled exactly: tours are compared first by the number of
    unreachable edges, then by finite cost.  Roughly O(n^2) numpy work per
    improvement round and O(n) rounds per start.

    Args:
        start_costs: float[G], start -> goal costs.
        goal_dist: float[G, G], goal -> goal costs (diagonal ignored).
        goals: The n goals to visit (indices into G).
        max_rounds: Cap on improvement rounds per start; default ``10 * n + 10``;
            0 returns the best construction.
        n_starts: Local searches to run.  On Euclidean costs one is already within
            ~0.2 % of optimal on average; on random asymmetric costs a single
            search leaves ~2 % mean / 40 % worst-case gaps (G <= 8), and 3 starts cut
            that to ~0.5 % / 30 %, 5 to ~0.1 % / 9 %.

    Returns:
        ``(order, cost)``: a permutation of ``goals`` and its true cost (``inf`` if it
        uses an unreachable pair); ``([], 0.0)`` for no goals.
    """
    goals_arr = np.asarray([int(x) for x in goals], dtype=np.intp)
    n = goals_arr.size
    if n == 0:
        return [], 0.0
    if np.unique(goals_arr).size != n:
        raise TourError("goals must be distinct")
    c_all = np.asarray(start_costs, dtype=np.float64)
    d_all = np.asarray(goal_dist, dtype=np.float64)
    c = c_all[goals_arr]
    d = d_all[np.ix_(goals_arr, goals_arr)]
    if n == 1:
        return goals_arr.tolist(), float(c[0])

    # Extended node set: goals 0..n-1, START = n, END = n+1.  Edges into END are free
    # (open tour), START -> goal is the start cost, so every move is a plain edge swap.
    start, end = n, n + 1
    e = np.full((n + 2, n + 2), np.inf)
    e[:n, :n] = d
    np.fill_diagonal(e, np.inf)
    e[start, :n] = c
    e[:, end] = 0.0
    ef, ei = _split_costs(e)

    # The NN step compares by the lexicographic key folded into one number, which is
    # exact enough for a greedy choice (it only has to prefer reachable edges).
    big = 1.0 + 2.0 * np.abs(ef).max() * (n + 1)
    paths = _nearest_neighbour_paths(ef[:n, :n] + big * ei[:n, :n])
    inf_cnt, fin = _path_keys(paths, ef, ei, start)
    ranked = np.lexsort((fin, inf_cnt))

    rounds = 10 * n + 10 if max_rounds is None else max_rounds
    best_key, best_path = None, None
    for pick in ranked[: max(1, n_starts)]:
        p = np.concatenate([[start], paths[pick], [end]])
        p = _local_search(p, ef, ei, rounds)
        key = (ei[p[:-1], p[1:]].sum(), ef[p[:-1], p[1:]].sum())
        if best_key is None or key < best_key:
            best_key, best_path = key, p
    order = goals_arr[best_path[1:-1]].tolist()
    return order, tour_cost(order, c_all, d_all)


class HeuristicTourSolver:
    """Tour solver for many goals: :func:`heuristic_tour` per query, with a cache.

    The cache maps ``(mask, start costs rounded to cache_decimals)`` to a tour
    *order*; the returned cost is always recomputed with the exact start costs, so
    rounding only decides when an order is reused, never the reported cost.

    Args:
        goal_dist: float[G, G], goal -> goal costs.
        cache_size: Maximum cached orders (LRU); 0 disables the cache.
        cache_decimals: Decimals the start costs are rounded to in the cache key.
        n_starts: Local searches per query, see :func:`heuristic_tour`.
    """

    def __init__(
        self,
        goal_dist: np.ndarray,
        cache_size: int = 65536,
        cache_decimals: int = 6,
        n_starts: int = 3,
    ):
        self.goal_dist = _check_goal_dist(goal_dist)
        self.n_starts = int(n_starts)
        self.cache_size = int(cache_size)
        self.cache_decimals = int(cache_decimals)
        self._cache: OrderedDict[tuple, list[int]] = OrderedDict()

    @property
    def num_goals(self) -> int:
        return self.goal_dist.shape[0]

    def tour(self, start_costs: np.ndarray, unreached_mask: int) -> tuple[list[int], float]:
        """Heuristic open tour from a start point.

        Args:
            start_costs: float[G], start -> goal costs.
            unreached_mask: Bitmask of the goals still to visit.

        Returns:
            ``(order, cost)``: a permutation of the mask's goals and its true cost;
            ``([], 0.0)`` for an empty mask.
        """
        g = self.num_goals
        mask = _check_mask(unreached_mask, g)
        if mask == 0:
            return [], 0.0
        c = _check_start_costs(start_costs, g)
        if self.cache_size <= 0:
            return heuristic_tour(c, self.goal_dist, mask_to_goals(mask), n_starts=self.n_starts)
        key = (mask, np.round(c, self.cache_decimals).tobytes())
        order = self._cache.get(key)
        if order is None:
            order, _ = heuristic_tour(
                c, self.goal_dist, mask_to_goals(mask), n_starts=self.n_starts
            )
            self._cache[key] = order
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return list(order), tour_cost(order, c, self.goal_dist)

    def cost(self, start_costs: np.ndarray, unreached_mask: int) -> float:
        """Heuristic open-tour cost (an upper bound on the optimum)."""
        return self.tour(start_costs, unreached_mask)[1]

    def first_goals(self, start_costs: np.ndarray, masks: np.ndarray):
        """Per query, the first goal and cost of the heuristic tour (a loop of `tour`)."""
        first = np.full(len(masks), -1, dtype=np.int64)
        cost = np.full(len(masks), np.inf)
        for q, (c, m) in enumerate(zip(np.asarray(start_costs), np.asarray(masks).tolist())):
            order, cost[q] = self.tour(c, int(m))
            if order and np.isfinite(cost[q]):
                first[q] = order[0]
        return first, cost

    def costs(self, start_costs: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """:meth:`cost` for many queries (a loop; each query is a local search).

        Args:
            start_costs: float[M, G] (or float[G], shared by all queries).
            masks: int[M], bitmasks of unreached goals.

        Returns:
            float[M] costs.
        """
        m = np.asarray(masks, dtype=np.int64)
        if m.ndim != 1:
            raise TourError(f"masks must be 1-D [M], got shape {m.shape}")
        c = np.broadcast_to(np.asarray(start_costs, dtype=np.float64), (m.size, self.num_goals))
        return np.array([self.cost(c[k], int(m[k])) for k in range(m.size)], dtype=np.float64)


def make_tour_solver(
    goal_dist: np.ndarray, exact_max_goals: int = EXACT_MAX_GOALS
) -> TourTable | HeuristicTourSolver:
    """The tour solver for a problem: exact table for few goals, heuristic otherwise.

    Args:
        goal_dist: float[G, G], goal -> goal costs.
        exact_max_goals: Largest G given the exact table (capped at
            ``MAX_TABLE_GOALS``).

    Returns:
        A :class:`TourTable` if G <= ``exact_max_goals``, else a
        :class:`HeuristicTourSolver`; both provide ``cost``, ``tour``, ``costs``.
    """
    d = _check_goal_dist(goal_dist)
    if d.shape[0] <= min(exact_max_goals, MAX_TABLE_GOALS):
        return TourTable.build(d)
    return HeuristicTourSolver(d)
