"""Polylines (f64[n,2] points, metres): arc length and points along them, numpy on the host.

Each way of placing points serves its callers as they are:

- `resample(xy, spacing)`: evenly spaced, at most `spacing` m apart, both ends kept (the
  memory's check points, the experiences' reference paths, the clearance metrics).
- `at_fractions(xy, n)`: n points at even fractions of the length (a path's shape, to
  compare paths of any length).
- `resample_with_heading(xy, spacing)`: points at whole multiples of `spacing` m from the
  start (the end only where the length is one), each with the heading of its segment.
- `resample_many(paths, step)`: the same for many polylines at once, with each point's
  polyline (the motion map's samples and path checks).
- `resample_legs(legs, spacing)`: polylines joined end to start, points every `spacing` m
  per leg, each leg's last point kept exactly (the search's tour rollouts).

`resample_with_heading` and `resample_many` skip segments shorter than `MIN_SEGMENT`; they
agree to about 1e-9 m, not to the bit (see `resample_many`), and each keeps its callers'
results as they were.
"""

from __future__ import annotations

import numpy as np

from mgmm_jax.errors import MgmmError

MIN_SEGMENT = 1e-9  # m: shorter segments carry no heading and are skipped by the heading walks


def _points(xy, what: str = "polyline") -> np.ndarray:
    """f64[n,2] xy as an array; an MgmmError unless it is n points of 2 coordinates."""
    a = np.asarray(xy, np.float64)
    if a.size == 0:
        return a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise MgmmError(f"{what}: expected f64[n,2] points, got shape {a.shape}")
    return a


def _positive(value: float, what: str) -> None:
    if not np.isfinite(value) or value <= 0:
        raise MgmmError(f"{what} must be a finite number of metres > 0, got {value!r}")


def _interp(xy: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """f64[m,2] the polyline xy (f64[n,2], arc lengths s f64[n]) at arc lengths t f64[m]."""
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


def _locate(base, seg, ln, s, t, lo, hi, clip: bool):
    """(f64[m,2] points, f64[m] headings) at arc lengths t f64[m] on segments seg f64[S,2]
    (lengths ln f64[S], each starting at base[i] and at arc length s[i]), each point on the
    last segment that starts at or before it, within segments lo..hi (ints or i64[m]);
    `clip` keeps each point within its segment."""
    idx = np.clip(np.searchsorted(s, t, side="right") - 1, lo, hi)
    frac = (t - s[idx]) / ln[idx]
    if clip:
        frac = np.clip(frac, 0.0, 1.0)
    return base[idx] + frac[:, None] * seg[idx], np.arctan2(seg[idx, 1], seg[idx, 0])


def arc_lengths(xy) -> np.ndarray:
    """f64[n] the arc length of the polyline xy (f64[n,2]) at each of its points, from 0."""
    xy = _points(xy)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def resample(xy, spacing: float) -> np.ndarray:
    """f64[m,2] points evenly spaced along the polyline xy (f64[n,2]), at most `spacing` m
    apart, both ends kept: m = max(ceil(length / spacing) + 1, 2). Fewer than 2 points come
    back as they are (a copy), a polyline of no length as its first point."""
    xy = _points(xy)
    _positive(spacing, "spacing")
    if len(xy) < 2:
        return xy.copy()
    s = arc_lengths(xy)
    if s[-1] <= 0:
        return xy[:1].copy()
    t = np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / spacing)) + 1, 2))
    return _interp(xy, s, t)


def at_fractions(xy, n: int) -> np.ndarray:
    """f64[n,2] the polyline xy (f64[k,2], k >= 1) at n evenly spaced fractions of its
    length, 0 and 1 included (every point its first where it has no length)."""
    xy = _points(xy)
    if len(xy) == 0:
        raise MgmmError("at_fractions: the polyline has no points")
    if int(n) != n or n < 1:
        raise MgmmError(f"at_fractions: n must be a whole number >= 1, got {n!r}")
    s = arc_lengths(xy)
    return _interp(xy, s, np.linspace(0.0, max(s[-1], 1e-9), int(n)))


def resample_with_heading(xy, spacing: float):
    """(f64[m,2] points at 0, spacing, 2 spacing, ... m along the polyline xy (f64[n,2],
    n >= 1), up to its length + MIN_SEGMENT; f64[m] the heading of the segment each lies on).
    Segments shorter than MIN_SEGMENT are skipped (the next one taken from the end of the
    last kept one); with none left, the first point with heading 0."""
    xy = _points(xy)
    _positive(spacing, "spacing")
    if len(xy) == 0:
        raise MgmmError("resample_with_heading: the polyline has no points")
    seg = np.diff(xy, axis=0)
    ln = np.linalg.norm(seg, axis=1)
    keep = ln > MIN_SEGMENT
    if not keep.any():
        return xy[:1].copy(), np.zeros(1)
    seg, ln = seg[keep], ln[keep]
    base = np.concatenate([xy[:1], xy[1:][keep]])
    s = np.concatenate([[0.0], np.cumsum(ln)])
    t = np.arange(0.0, s[-1] + MIN_SEGMENT, spacing)
    return _locate(base, seg, ln, s, t, 0, len(seg) - 1, clip=False)


def resample_many(paths, step: float):
    """(f64[m,2] points at 0, step, 2 step, ... m along each polyline of `paths` (a list of
    f64[n,2]), in order; f64[m] the heading of the segment each lies on; i64[m] the index in
    `paths` of its polyline), all at once. Polylines of < 2 points or of no length give none.

    Not `resample_with_heading` of each polyline to the bit: arc lengths run over all the
    polylines at once, the last point allows 1e-9 steps (not metres) past the end and is
    kept on its segment, a segment after a skipped one keeps its own start (not the end of
    the last kept one), and a polyline of no length gives no point."""
    _positive(step, "step")
    index = np.array([k for k, p in enumerate(paths) if len(p) >= 2], np.int64)
    paths = [_points(paths[k], f"paths[{k}]") for k in index]
    none = np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
    if not paths:
        return none
    xy = np.concatenate(paths)
    pid = np.repeat(np.arange(len(paths)), [len(p) for p in paths])
    a, seg = xy[:-1], xy[1:] - xy[:-1]
    ln = np.linalg.norm(seg, axis=1)
    keep = (pid[:-1] == pid[1:]) & (ln > MIN_SEGMENT)
    a, seg, ln, spid = a[keep], seg[keep], ln[keep], pid[:-1][keep]
    if len(ln) == 0:
        return none
    cum = np.concatenate([[0.0], np.cumsum(ln)])  # arc length over all at each segment start
    n_paths = len(paths)
    first = np.searchsorted(spid, np.arange(n_paths), side="left")
    last = np.searchsorted(spid, np.arange(n_paths), side="right") - 1
    has = last >= first
    total = np.zeros(n_paths)
    total[has] = cum[last[has] + 1] - cum[first[has]]
    counts = np.where(has, np.floor(total / step + 1e-9).astype(np.int64) + 1, 0)
    owner = np.repeat(np.arange(n_paths), counts)
    local = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) * step
    g = cum[first[owner]] + local
    pts, heading = _locate(a, seg, ln, cum, g, first[owner], last[owner], clip=True)
    return pts, heading, index[owner]


def resample_legs(legs, spacing: float):
    """Polylines `legs` (f64[n_i,2] each, each starting where the one before ends) joined,
    with points every `spacing` m from each leg's start and each leg's last point exactly
    (a point within spacing / 2 of it dropped; a leg of no length adds none): (f64[m,2],
    i64[len(legs)] the index of each leg's last point)."""
    if len(legs) == 0:
        raise MgmmError("resample_legs: no legs")
    _positive(spacing, "spacing")
    start = _points(legs[0], "legs[0]")
    if len(start) == 0:
        raise MgmmError("resample_legs: legs[0] has no points")
    out, ends = [start[:1]], []
    n = 1
    for k, leg in enumerate(legs):
        leg = _points(leg, f"legs[{k}]")
        s = arc_lengths(leg)
        if s[-1] > MIN_SEGMENT:
            t = np.append(np.arange(spacing, s[-1] - 0.5 * spacing, spacing), s[-1])
            pts = _interp(leg, s, t)
            out.append(pts)
            n += len(pts)
        ends.append(n - 1)
    return np.concatenate(out), np.asarray(ends, np.int64)
