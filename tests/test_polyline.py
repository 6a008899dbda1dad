"""Polyline arc length and resampling (`mgmm_jax.world.polyline`): spacing bounds, ends,
headings and the edge cases (one point, repeated points, no length, tiny segments)."""

from __future__ import annotations

import numpy as np
import pytest

from mgmm_jax.errors import MgmmError
from mgmm_jax.world.polyline import (
    MIN_SEGMENT,
    arc_lengths,
    at_fractions,
    resample,
    resample_legs,
    resample_many,
    resample_with_heading,
)

RNG = np.random.default_rng(0)
RANDOM = [RNG.normal(size=(n, 2)) * scale + RNG.uniform(-50, 50, 2)
          for n in (2, 3, 7, 40) for scale in (0.05, 1.0, 12.0)]
ONE = np.array([[1.5, -2.0]])
SAME = np.array([[3.0, 4.0], [3.0, 4.0], [3.0, 4.0]])
L_SHAPE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])


def _length(xy):
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def _on_polyline(pts, xy, tol=1e-9):
    """Each point of pts within tol of some segment of xy."""
    a, b = xy[:-1], xy[1:]
    ab = b - a
    u = np.clip(np.einsum("psk,sk->ps", pts[:, None] - a[None], ab)
                / np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-300), 0.0, 1.0)
    d = np.linalg.norm(pts[:, None] - (a[None] + u[..., None] * ab[None]), axis=-1)
    return bool(np.all(d.min(axis=1) <= tol))


def test_arc_lengths():
    np.testing.assert_array_equal(arc_lengths(L_SHAPE), [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(arc_lengths(ONE), [0.0])
    np.testing.assert_array_equal(arc_lengths(SAME), [0.0, 0.0, 0.0])
    for xy in RANDOM:
        s = arc_lengths(xy)
        assert s.shape == (len(xy),) and s.dtype == np.float64
        assert s[0] == 0.0 and np.all(np.diff(s) >= 0)
        assert s[-1] == pytest.approx(_length(xy))


@pytest.mark.parametrize("spacing", [0.05, 0.3, 1.0, 3.7])
def test_resample_spacing_bound_and_ends(spacing):
    for xy in RANDOM + [L_SHAPE]:
        pts = resample(xy, spacing)
        assert pts.dtype == np.float64
        np.testing.assert_array_equal(pts[[0, -1]], xy[[0, -1]])
        # evenly spaced along the polyline, at most `spacing` apart, as few as allow that
        s = _length(xy)
        assert len(pts) == max(int(np.ceil(s / spacing)) + 1, 2)
        assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= spacing + 1e-9)
        assert _on_polyline(pts, xy)


def test_resample_edge_cases():
    np.testing.assert_array_equal(resample(ONE, 0.5), ONE)
    np.testing.assert_array_equal(resample(SAME, 0.5), SAME[:1])
    np.testing.assert_array_equal(resample(SAME[:2], 0.5), SAME[:1])
    assert resample(np.zeros((0, 2)), 0.5).shape == (0, 2)
    # shorter than the spacing: its two ends
    np.testing.assert_array_equal(resample([[0, 0], [0.1, 0]], 0.5), [[0, 0], [0.1, 0]])
    out = resample(ONE, 0.5)
    out[0] = 9.0
    assert ONE[0, 0] == 1.5  # a copy, never the caller's array
    # a long polyline: 1 km in 5000 vertices
    line = np.stack([np.linspace(0.0, 1000.0, 5001), np.zeros(5001)], axis=1)
    pts = resample(line, 0.3)
    assert len(pts) == 3335 and pts[-1, 0] == 1000.0


def test_at_fractions():
    pts = at_fractions(L_SHAPE, 5)
    np.testing.assert_allclose(pts, [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]])
    for xy in RANDOM:
        pts = at_fractions(xy, 16)
        assert pts.shape == (16, 2)
        np.testing.assert_array_equal(pts[[0, -1]], xy[[0, -1]])
        assert _on_polyline(pts, xy)
        if len(xy) == 2:  # one segment: evenly spaced in the plane too
            np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1),
                                       _length(xy) / 15, atol=1e-9)
    np.testing.assert_array_equal(at_fractions(ONE, 4), np.repeat(ONE, 4, axis=0))
    np.testing.assert_array_equal(at_fractions(SAME, 3), SAME)
    np.testing.assert_array_equal(at_fractions(L_SHAPE, 1), L_SHAPE[:1])


def test_resample_with_heading():
    pts, hd = resample_with_heading(L_SHAPE, 0.5)
    np.testing.assert_allclose(pts, [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]], atol=1e-15)
    # the corner lies on the second segment: the last one starting at or before it
    np.testing.assert_allclose(hd, [0, 0, np.pi / 2, np.pi / 2, np.pi / 2])
    for xy in RANDOM:
        for spacing in (0.1, 0.7):
            pts, hd = resample_with_heading(xy, spacing)
            s = _length(xy)
            # points at whole multiples of the spacing from the start, the end only on one
            assert len(pts) == len(hd) == len(np.arange(0.0, s + MIN_SEGMENT, spacing))
            np.testing.assert_array_equal(pts[0], xy[0])
            np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1)[
                np.isclose(np.diff(hd), 0)], spacing, atol=1e-9)
            assert _on_polyline(pts, xy, 1e-8)
            assert np.all(np.abs(hd) <= np.pi)


def test_resample_with_heading_edge_cases():
    for xy in (ONE, SAME, SAME[:2], np.array([[0.0, 0.0], [1e-10, 0.0]])):
        pts, hd = resample_with_heading(xy, 0.5)
        np.testing.assert_array_equal(pts, xy[:1])
        np.testing.assert_array_equal(hd, [0.0])
    # repeated and tiny segments are skipped: their heading is never taken
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [2.0, 0.0], [2.0, 1e-10], [2.0, 2.0]])
    pts, hd = resample_with_heading(xy, 0.5)
    assert len(pts) == 9
    np.testing.assert_allclose(hd, [0.0] * 4 + [np.pi / 2] * 5)


def test_resample_many():
    paths = [L_SHAPE, ONE, SAME, RANDOM[4], np.zeros((0, 2)), RANDOM[9]]
    pts, hd, owner = resample_many(paths, 0.25)
    assert pts.shape == (len(hd), 2) and owner.dtype == np.int64
    # polylines of one point or no length give none; the others in order
    assert list(np.unique(owner)) == [0, 3, 5] and np.all(np.diff(owner) >= 0)
    for k in (0, 3, 5):
        one, one_hd = resample_with_heading(paths[k], 0.25)
        np.testing.assert_allclose(pts[owner == k], one, atol=1e-9)
        np.testing.assert_allclose(hd[owner == k], one_hd, atol=1e-12)
    for got in (resample_many([], 0.5), resample_many([ONE, SAME], 0.5)):
        assert [a.shape for a in got] == [(0, 2), (0,), (0,)]


def test_resample_legs():
    legs = [np.array([[0.0, 0.0], [1.2, 0.0]]), np.array([[1.2, 0.0], [1.2, 0.0]]),
            np.array([[1.2, 0.0], [1.2, 1.0], [2.0, 1.0]])]
    pts, ends = resample_legs(legs, 0.5)
    # each leg's last point exactly, a point within half the spacing of it dropped,
    # a leg of no length adding none
    np.testing.assert_allclose(pts, [[0, 0], [0.5, 0], [1.2, 0], [1.2, 0.5], [1.2, 1.0],
                                     [1.7, 1.0], [2.0, 1.0]], atol=1e-12)
    np.testing.assert_array_equal(ends, [2, 2, 6])
    for k, e in enumerate(ends):
        np.testing.assert_array_equal(pts[e], legs[k][-1])
    pts, ends = resample_legs([ONE], 0.5)
    np.testing.assert_array_equal(pts, ONE)
    np.testing.assert_array_equal(ends, [0])
    for xy in RANDOM:
        pts, ends = resample_legs([xy], 0.3)
        assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 1.5 * 0.3 + 1e-9)
        np.testing.assert_array_equal(pts[[0, -1]], xy[[0, -1]])


def test_bad_input_is_refused():
    with pytest.raises(MgmmError, match="spacing"):
        resample(L_SHAPE, 0.0)
    with pytest.raises(MgmmError, match="spacing"):
        resample_with_heading(L_SHAPE, float("nan"))
    with pytest.raises(MgmmError, match="step"):
        resample_many([L_SHAPE], -1.0)
    with pytest.raises(MgmmError, match=r"f64\[n,2\].*\(4, 3\)"):
        resample(np.zeros((4, 3)), 0.5)
    with pytest.raises(MgmmError, match=r"paths\[1\]"):
        resample_many([L_SHAPE, np.zeros((3, 3))], 0.5)
    with pytest.raises(MgmmError, match="no points"):
        at_fractions(np.zeros((0, 2)), 4)
    with pytest.raises(MgmmError, match="n must be"):
        at_fractions(L_SHAPE, 0)
    with pytest.raises(MgmmError, match="no points"):
        resample_with_heading(np.zeros((0, 2)), 0.5)
    with pytest.raises(MgmmError, match="no legs"):
        resample_legs([], 0.5)
