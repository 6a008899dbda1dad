"""Quality measures of a memory on environments it did not see.

* `spearman_median`: per environment, the Spearman correlation over its ordered pairs
  between predicted distances and planned lengths; the median over environments.
* `clear_share` (`clear_shares` for many at once): the share of a polyline's length whose
  points are at least `clear` metres from every obstacle (the car's half-width), on the
  scene's SDF grid.
* `tour_regret`: what a distance table costs the tour: the exact open tour chosen on it,
  costed on the planned lengths, against the best tour on the planned lengths (%).
* `planned_lengths`: the truth these are scored against, from experience shards.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import spearmanr

from mgmm_jax.world.polyline import resample
from mgmm_jax.world.scene import Scene

HALF_WIDTH = 0.45


def planned_lengths(exps) -> np.ndarray:
    """f64[E,K]: each environment's planned a -> b length per pair, NaN where the pair has
    no experience (the truth `spearman_median` and `tour_regret` are scored against)."""
    return np.stack([np.where(x.ok, x.length, np.nan) for x in exps]).astype(np.float64)


def spearman_median(pred: np.ndarray, true: np.ndarray) -> float:
    """Median over environments of Spearman(pred[e], true[e]) over the finite pairs.

    pred, true: f64[E,K].
    """
    out = []
    for p, t in zip(np.asarray(pred), np.asarray(true)):
        m = np.isfinite(p) & np.isfinite(t)
        if m.sum() >= 3 and np.ptp(t[m]) > 0 and np.ptp(p[m]) > 0:
            out.append(spearmanr(p[m], t[m]).statistic)
    return float(np.median(out)) if out else float("nan")


def clear_share(scene: Scene, xy: np.ndarray, clear: float = HALF_WIDTH,
                spacing: float = 0.1, sdf=None) -> float:
    """Share of the polyline's length whose points are >= clear m from every obstacle."""
    from mgmm_jax.world.sdf import scene_sdf, sdf_lookup

    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy) < 2:
        return float("nan")
    pts = resample(xy, spacing)
    sdf = sdf if sdf is not None else scene_sdf(scene)
    d = np.asarray(sdf_lookup(sdf, pts.astype(np.float32)))
    ok = d >= clear
    # Each point stands for the half segments on either side of it.
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    w = np.concatenate([[0.0], seg]) * 0.5 + np.concatenate([seg, [0.0]]) * 0.5
    return float(np.sum(w * ok) / max(np.sum(w), 1e-12))


def clear_shares(scene: Scene, polylines, clear: float = HALF_WIDTH, spacing: float = 0.1,
                 sdf=None) -> np.ndarray:
    """f64[n] `clear_share` of many polylines in one SDF lookup (NaN for fewer than 2 points)."""
    from mgmm_jax.world.sdf import scene_sdf, sdf_lookup

    sdf = sdf if sdf is not None else scene_sdf(scene)
    pts, owner, w = [], [], []
    out = np.full(len(polylines), np.nan)
    for i, xy in enumerate(polylines):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if len(xy) < 2:
            continue
        q = resample(xy, spacing)
        seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
        pts.append(q)
        owner.append(np.full(len(q), i))
        w.append(np.concatenate([[0.0], seg]) * 0.5 + np.concatenate([seg, [0.0]]) * 0.5)
    if not pts:
        return out
    pts, owner, w = np.concatenate(pts), np.concatenate(owner), np.concatenate(w)
    ok = np.asarray(sdf_lookup(sdf, pts.astype(np.float32))) >= clear
    num = np.bincount(owner, weights=w * ok, minlength=len(polylines))
    den = np.bincount(owner, weights=w, minlength=len(polylines))
    have = np.unique(owner)
    out[have] = num[have] / np.maximum(den[have], 1e-12)
    return out


def tour_regret(pred: np.ndarray, true: np.ndarray, start: int) -> float:
    """Regret (%) of the exact open tour from `start` over the other points chosen on `pred`
    f64[P,P] and costed on `true` f64[P,P], against the best tour on `true`."""
    from mgmm_jax.planning.tours import make_tour_solver, tour_cost

    goals = [i for i in range(len(true)) if i != start]
    sub = np.ix_(goals, goals)

    def best(d):
        solver = make_tour_solver(np.asarray(d, np.float64)[sub])
        return solver.tour(np.asarray(d, np.float64)[start, goals], (1 << len(goals)) - 1)[0]

    t_true = np.asarray(true, np.float64)
    opt = tour_cost(best(t_true), t_true[start, goals], t_true[sub])
    got = tour_cost(best(pred), t_true[start, goals], t_true[sub])
    return float(100.0 * (got / opt - 1.0))


def straight_distances(points: np.ndarray) -> np.ndarray:
    """f64[K] straight-line a -> b distance of every ordered pair."""
    from mgmm_jax.memory.dataset import cell_pairs

    pr = cell_pairs(len(points))
    return np.linalg.norm(points[pr[:, 0]] - points[pr[:, 1]], axis=1)
