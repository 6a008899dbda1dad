"""Generators of new scenes in the style of the four published families.

`make_family(name).sample(grid, seed)` draws a fresh `mgmm-scene/1` scene for the seed's
random / curve / maze / storage families and a 2 x 2, 3 x 3 or 4 x 4 grid of goal points.
What stays fixed and what changes follows the published instances
(`../shared/data/paper-instances`, MIT licence, copy in `mgmm_jax/data/LICENSE-paper-instances`):

* goal points: the family's fixed `goalPosition/<Scene>Points_<g>.txt` grid; the start is one
  of them, drawn at random (state ``(x, y, 0, 0, 0)``), the other ``g*g - 1`` are the goals
  (2 x 2 m squares), in the published order;
* walls: maze and storage keep the polygons that all 200 published variants share
  (10 and 8 polygons); random and curve have none;
* rings: curve has four rings (radius 5, 10, 15, 20 m) and maze one (8 m) around (25, 25),
  0.4 m thick, made of 64 chord slots of pi/32; each ring takes the gap pattern of a random
  published ring of the same radius, rotated (and mirrored) at random; slots that come within
  the clearance of a goal square are dropped, as in the published files;
* clutter: the published vocabulary (triangles, squares, regular polygons, and 0.4 m thick
  round-capped polylines: straight capsules, right-angle V, zigzag Z, T and cross), with the
  per-cell class frequencies, shape templates, size distributions (41 quantiles) and
  orientation rule (axis-aligned polylines in storage, free elsewhere) measured on the
  published files, placed at random without overlap and at least `CLEARANCE` (1.0 m random,
  0.7 m others: the smallest gap in the published files) from every obstacle and goal square.

A draw is kept only when the car at heading 0 is valid at the start (`is_valid_exact`) and,
on a 0.1 m occupancy grid whose obstacles are dilated by the car's half-width (plus half a
pixel diagonal), every goal square holds free pixels of the component under the start car;
otherwise the draw is repeated with the next attempt number, deterministically, at most
`MAX_ATTEMPTS` times. Everything random comes from
``np.random.default_rng([family_id, grid, seed, attempt])``.

Generation reads only the package data `mgmm_jax/data/families/<family>.json`, which is made
once from the published folder (a few seconds) with

    python -m mgmm_jax.world.families --extract ../shared/data/paper-instances

That file also records the published per-cell statistics (mean obstacle count and occupied
area) so that tests can compare against them on a clone without the published data.
Other commands: ``--stats`` (published vs generated table), ``--sample FAMILY GRID SEED [-o F]``.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from mgmm_jax.atomic import write_bytes_atomic, write_text_atomic
from mgmm_jax.errors import MgmmError
from mgmm_jax.world.published import (
    GRIDS,
    PUBLISHED_NAMES,
    goal_points,
    published_paths,
    read_published_obstacles,
)
from mgmm_jax.world.scene import (
    Polygon,
    Scene,
    dedupe_vertices,
    polygon_self_intersects,
    save_scene,
    validate_placement,
)

FAMILY_NAMES = ("random", "curve", "maze", "storage")
FAMILY_IDS = {"random": 1, "curve": 2, "maze": 3, "storage": 4}
DATA_FORMAT = "mgmm-family/1"
DATA_DIR = Path(__file__).resolve().parent.parent / "data" / "families"
LICENSE_COPY = Path(__file__).resolve().parent.parent / "data" / "LICENSE-paper-instances"

WORLD = 50.0
BOUNDS = np.array([0.0, 0.0, WORLD, WORLD])
GOAL_HALF = 1.0
CELL = 0.1  # occupancy grid pixel (m)
NPIX = round(WORLD / CELL)
BUFFER_R = 0.2  # half thickness of the published polylines and rings
ARC_STEP = math.pi / 32  # angular step of the published round caps, joins and ring slots
RING_SLOTS = 64
RING_CENTER = np.array([25.0, 25.0])
# Smallest gap between a clutter polygon and any other obstacle or goal square in the
# published files (0.1 m raster): ~1.0 m for random, ~0.7 m for the others.
CLEARANCE = {"random": 1.0, "curve": 0.7, "maze": 0.7, "storage": 0.7}
MAX_ATTEMPTS = 25
PLACE_TRIES = 30  # positions per size
PLACE_SHRINKS = 8  # each failure of PLACE_TRIES shrinks the object by 2 %, as published
QUANTILE_LEVELS = np.linspace(0.0, 1.0, 41)
DIGITS = 5  # vertices are rounded like the published files


# --------------------------------------------------------------------------- shapes


def _arc_points(c, r, a0, sweep, step=ARC_STEP) -> np.ndarray:
    """Points on the circle (c, r) from angle a0 over `sweep` (signed), both ends included."""
    n = max(round(abs(sweep) / step), 1)
    t = a0 + sweep * np.arange(n + 1) / n
    return np.asarray(c) + r * np.stack([np.cos(t), np.sin(t)], axis=1)


def _side(q: np.ndarray, r: float) -> list:
    """Left offset of the polyline q: round joins on the outer side, mitres on the inner."""
    u = np.diff(q, axis=0)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)
    pts = [q[0] + r * n[0]]
    for k in range(1, len(q) - 1):
        cr = u[k - 1, 0] * u[k, 1] - u[k - 1, 1] * u[k, 0]
        if cr > 1e-9:  # left turn: the left side is inside the turn
            pts.append(q[k] + r * (n[k - 1] + n[k]) / (1.0 + float(n[k - 1] @ n[k])))
        elif cr < -1e-9:  # right turn: round join
            a0 = math.atan2(n[k - 1, 1], n[k - 1, 0])
            sweep = (math.atan2(n[k, 1], n[k, 0]) - a0 + math.pi) % (2 * math.pi) - math.pi
            pts.extend(_arc_points(q[k], r, a0, sweep))
        else:
            pts.append(q[k] + r * n[k])
    pts.append(q[-1] + r * n[-1])
    return pts


def buffer_path(q, r: float = BUFFER_R) -> np.ndarray:
    """The open polyline q (f[m+1, 2]) thickened by r with round caps (clockwise polygon)."""
    q = np.asarray(q, dtype=np.float64)
    u_end = q[-1] - q[-2]
    u0 = q[1] - q[0]
    a_end = math.atan2(u_end[0], -u_end[1])  # angle of the left normal at the end
    a_start = math.atan2(-u0[0], u0[1])  # angle of the right normal at the start
    cap_end = _arc_points(q[-1], r, a_end, -math.pi)[1:-1]
    cap_start = _arc_points(q[0], r, a_start, -math.pi)[1:-1]
    return np.concatenate(
        [np.asarray(_side(q, r)), cap_end, np.asarray(_side(q[::-1], r)), cap_start]
    )


def buffer_star(center, angles, length: float, r: float = BUFFER_R) -> np.ndarray:
    """Arms of `length` from `center` at `angles` (rad), thickened by r, round tips (CCW)."""
    c = np.asarray(center, dtype=np.float64)
    a = np.sort(np.mod(np.asarray(angles, dtype=np.float64), 2 * math.pi))
    u = np.stack([np.cos(a), np.sin(a)], axis=1)
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)
    k = len(a)

    def corner(i, j):  # between arm i (its left side) and arm j (its right side)
        m = np.stack([u[i], -u[j]], axis=1)
        if abs(np.linalg.det(m)) < 1e-9:
            return c + r * n[i]
        t = np.linalg.solve(m, -r * (n[i] + n[j]))
        return c + r * n[i] + t[0] * u[i]

    pts = []
    for i in range(k):
        pts.append(corner((i - 1) % k, i))
        tip = c + length * u[i]
        pts.extend(_arc_points(tip, r, a[i] - math.pi / 2, math.pi))
    return np.asarray(pts)


def arc_polygon(radius: float, k0: int, m: int, r: float = BUFFER_R,
                center=RING_CENTER) -> np.ndarray:
    """Ring slots k0 .. k0+m-1 of a ring (skeleton points every pi/32), as published:
    round joins outside, mitres inside, flat ends."""
    ks = k0 + np.arange(m + 1)
    p = np.asarray(center) + radius * np.stack(
        [np.cos(ks * ARC_STEP), np.sin(ks * ARC_STEP)], axis=1
    )
    phi = (k0 + np.arange(m) + 0.5) * ARC_STEP
    nrm = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    outer = np.stack([p[:-1] + r * nrm, p[1:] + r * nrm], axis=1).reshape(-1, 2)
    rad = np.stack([np.cos(ks * ARC_STEP), np.sin(ks * ARC_STEP)], axis=1)
    inner_mid = p[1:-1] - (r / math.cos(ARC_STEP / 2)) * rad[1:-1]
    inner = np.concatenate([[p[-1] - r * nrm[-1]], inner_mid[::-1], [p[0] - r * nrm[0]]])
    return np.concatenate([outer, inner])


def regular_polygon(n: int, radius: float, angle: float = 0.0) -> np.ndarray:
    t = angle + 2 * math.pi * np.arange(n) / n
    return radius * np.stack([np.cos(t), np.sin(t)], axis=1)


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _rotate(pts: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return pts @ np.array([[c, s], [-s, c]])


# --------------------------------------------------------------------------- raster


def raster_window(poly: np.ndarray, cell: float = CELL, npix: int = NPIX):
    """Pixels (centres) inside poly (even-odd) in the window of its bounding box.

    Returns (i0, j0, mask bool[h, w]); row i is y = (i + 0.5) * cell, column j is x.
    """
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    i0 = max(math.ceil(lo[1] / cell - 0.5), 0)
    i1 = min(math.floor(hi[1] / cell - 0.5), npix - 1)
    j0 = max(math.ceil(lo[0] / cell - 0.5), 0)
    j1 = min(math.floor(hi[0] / cell - 0.5), npix - 1)
    if i1 < i0 or j1 < j0:
        return i0, j0, np.zeros((0, 0), dtype=bool)
    yc = ((np.arange(i0, i1 + 1) + 0.5) * cell)[:, None]
    xc = (np.arange(j0, j1 + 1) + 0.5) * cell
    a, b = poly, np.roll(poly, -1, axis=0)
    crosses = (a[:, 1] > yc) != (b[:, 1] > yc)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[:, 0] + (yc - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    x = np.sort(np.where(crosses, x, np.inf), axis=1)
    k = int(crosses.sum(axis=1).max())
    k -= k % 2
    if k == 0:
        return i0, j0, np.zeros((i1 - i0 + 1, j1 - j0 + 1), dtype=bool)
    xs, xe = x[:, 0:k:2], x[:, 1:k:2]  # inf pairs never contain a pixel
    mask = ((xc[None, None, :] >= xs[:, :, None]) & (xc[None, None, :] < xe[:, :, None])).any(1)
    return i0, j0, mask


def raster(polys, cell: float = CELL, npix: int = NPIX) -> np.ndarray:
    """bool[npix, npix] occupancy of the union of polygons."""
    grid = np.zeros((npix, npix), dtype=bool)
    for p in polys:
        i0, j0, m = raster_window(np.asarray(p, dtype=np.float64), cell, npix)
        grid[i0 : i0 + m.shape[0], j0 : j0 + m.shape[1]] |= m
    return grid


def _square(center, half) -> np.ndarray:
    cx, cy = center
    return np.array([[cx - half, cy - half], [cx + half, cy - half],
                     [cx + half, cy + half], [cx - half, cy + half]])


def _dist_to_squares(pts: np.ndarray, centers: np.ndarray, half: float) -> np.ndarray:
    """Distance of each point f[M,2] to the nearest axis-aligned square: f[M]."""
    d = np.abs(pts[:, None, :] - centers[None, :, :]) - half
    return np.hypot(np.maximum(d[..., 0], 0), np.maximum(d[..., 1], 0)).min(axis=1)


# --------------------------------------------------------------------------- package data


@functools.cache
def _family_data(name: str) -> dict:
    path = DATA_DIR / f"{name}.json"
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise MgmmError(
            f"{path}: cannot read the family data ({exc.strerror or exc}); make it with "
            "`python -m mgmm_jax.world.families --extract ../shared/data/paper-instances`"
        ) from None
    if data.get("format") != DATA_FORMAT or data.get("family") != name:
        raise MgmmError(f"{path}: not {DATA_FORMAT} data of family {name!r}")
    return data


def published_stats(name: str, grid: int) -> dict:
    """The published per-cell statistics recorded in the package data (see `--extract`):
    instances, mean_count, mean_area, std_count, std_area, and the method."""
    return dict(_family_data(name)["grids"][str(grid)]["published"])


def scene_stats(scene: Scene) -> tuple[int, float]:
    """(obstacle count, occupied area m^2 = sum of the polygon areas).

    Obstacles of the published and of the generated scenes never overlap, so the sum is the
    area of their union.
    """
    return len(scene.obstacles), float(sum(polygon_area(p) for p in scene.polygons))


# --------------------------------------------------------------------------- the families


@dataclasses.dataclass(frozen=True)
class Family:
    """A scene family. `sample(grid, seed)` draws a new scene; everything else is its data."""

    name: str

    @property
    def family_id(self) -> int:
        return FAMILY_IDS[self.name]

    @property
    def clearance(self) -> float:
        return CLEARANCE[self.name]

    def _cell(self, grid) -> dict:
        if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid not in GRIDS:
            raise MgmmError(f"family {self.name}: grid must be one of {GRIDS}, got {grid!r}")
        return _family_data(self.name)["grids"][str(int(grid))]

    def goal_points(self, grid: int) -> np.ndarray:
        """The fixed grid points f64[g*g, 2] (published order)."""
        return np.asarray(self._cell(grid)["goal_points"], dtype=np.float64)

    def walls(self, grid: int) -> list[np.ndarray]:
        """The fixed wall polygons (empty for random and curve)."""
        return [np.asarray(w, dtype=np.float64) for w in self._cell(grid)["walls"]]

    def published_stats(self, grid: int) -> dict:
        self._cell(grid)
        return published_stats(self.name, int(grid))

    def sample(self, grid: int, seed: int) -> Scene:
        """A new scene of this family for a g x g goal grid, a pure function of (grid, seed).

        Raises:
            MgmmError: a bad grid or seed, or no valid scene within MAX_ATTEMPTS draws.
        """
        cell = self._cell(grid)
        grid = int(grid)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise MgmmError(f"family {self.name}: seed must be an integer >= 0, got {seed!r}")
        seed = int(seed)
        reasons = collections.Counter()
        for attempt in range(MAX_ATTEMPTS):
            rng = np.random.default_rng([self.family_id, grid, seed, attempt])
            scene, reason = self._draw(cell, grid, seed, rng)
            if scene is not None:
                return scene
            reasons[reason] += 1
        raise MgmmError(
            f"family {self.name}, grid {grid}, seed {seed}: no valid scene in {MAX_ATTEMPTS} "
            f"draws ({', '.join(f'{k}: {v}' for k, v in reasons.items())})"
        )

    # ---------------------------------------------------------------- one draw

    def _draw(self, cell: dict, grid: int, seed: int, rng: np.random.Generator):
        pts = self.goal_points(grid)
        si = int(rng.integers(len(pts)))
        start = pts[si]
        goals = np.delete(pts, si, axis=0)
        c_pix = self.clearance / CELL
        static = _static_layers(self.name, grid)
        blocked = static["blocked"].copy()
        near = static["near"].copy()
        polys = list(static["walls"])

        rings = cell.get("rings")
        if rings:
            arcs = _draw_rings(rings, pts, self.clearance, rng)
            if arcs:
                ring_occ = raster(arcs)
                d = ndimage.distance_transform_edt(~ring_occ)
                blocked |= d <= c_pix
                near |= d <= _car_footprint().reach_pix
                polys.extend(arcs)

        clutter = cell["clutter"]
        names = list(clutter["classes"])
        probs = np.array([clutter["classes"][k]["p"] for k in names])
        n_obj = int(rng.choice(clutter["counts"]))
        pad = math.ceil(max(c_pix, _car_footprint().reach_pix)) + 1
        for _ in range(n_obj):
            kind = names[int(rng.choice(len(names), p=probs / probs.sum()))]
            spec = clutter["classes"][kind]
            size = float(np.interp(rng.random(), QUANTILE_LEVELS, spec["size_q"]))
            if spec["axis_aligned"]:
                angle = 0.5 * math.pi * int(rng.integers(4))
            else:
                angle = float(rng.uniform(0, 2 * math.pi))
            extra = _shape_extra(kind, spec, rng)
            for _shrink in range(PLACE_SHRINKS):
                local, anchor = _clutter_shape(kind, spec, size, angle, extra)
                placed = _place(local, anchor, blocked, rng)
                if placed is not None:
                    break
                size *= 0.98
            if placed is None:
                continue
            poly, (i0, j0, m) = placed
            polys.append(poly)
            h, w = m.shape
            a0, b0 = max(i0 - pad, 0), max(j0 - pad, 0)
            a1, b1 = min(i0 + h + pad, NPIX), min(j0 + w + pad, NPIX)
            win = np.zeros((a1 - a0, b1 - b0), dtype=bool)
            win[i0 - a0 : i0 - a0 + h, j0 - b0 : j0 - b0 + w] = m
            d = ndimage.distance_transform_edt(~win)
            blocked[a0:a1, b0:b1] |= d <= c_pix
            near[a0:a1, b0:b1] |= d <= _car_footprint().reach_pix

        scene = Scene(
            name=f"{self.name}-{grid * grid}-gen-{seed:05d}",
            bounds=BOUNDS.copy(),
            obstacles=tuple(Polygon(np.round(p, DIGITS)) for p in polys),
            goals=np.concatenate([goals, np.full((len(goals), 2), GOAL_HALF)], axis=1),
            start=np.array([start[0], start[1], 0.0, 0.0, 0.0]),
            family=self.name,
        )
        if not _start_valid(scene):
            return None, "start car invalid"
        if not _reachable(near, start, goals):
            return None, "goal unreachable"
        try:
            validate_placement(scene, scene.name)
        except MgmmError:
            return None, "placement"
        return scene, ""


def _shape_extra(kind: str, spec: dict, rng: np.random.Generator):
    if kind == "ngon":
        ns, w = zip(*spec["n"].items())
        w = np.asarray(w, dtype=np.float64)
        return int(ns[int(rng.choice(len(ns), p=w / w.sum()))])
    return None


def _clutter_shape(kind: str, spec: dict, size: float, angle: float, extra):
    """(polygon centred on its bounding box, a point inside it), rotated by angle."""
    if kind == "tri":
        poly = np.asarray(spec["template"]) * size
        anchor = poly.mean(axis=0)
    elif kind == "square":
        poly = regular_polygon(4, size / math.sqrt(2), math.pi / 4)
        anchor = np.zeros(2)
    elif kind == "ngon":
        poly = regular_polygon(extra, size)
        anchor = np.zeros(2)
    elif kind in ("capsule", "V", "Z"):
        path = np.asarray(spec["template"]) * size
        poly = buffer_path(path)
        anchor = path[0]
    elif kind in ("T", "cross"):
        poly = buffer_star((0.0, 0.0), np.radians(spec["template"]), size)
        anchor = np.zeros(2)
    else:
        raise MgmmError(f"unknown clutter class {kind!r} in the family data")
    poly = _rotate(poly, angle)
    anchor = _rotate(anchor[None], angle)[0]
    mid = 0.5 * (poly.min(axis=0) + poly.max(axis=0))
    return poly - mid, anchor - mid


def _place(local: np.ndarray, anchor: np.ndarray, blocked: np.ndarray, rng):
    half = 0.5 * (local.max(axis=0) - local.min(axis=0))
    if np.any(2 * half >= WORLD):
        return None
    for _ in range(PLACE_TRIES):
        c = rng.uniform(half, WORLD - half)
        ai = int((c[1] + anchor[1]) / CELL)
        aj = int((c[0] + anchor[0]) / CELL)
        if blocked[min(max(ai, 0), NPIX - 1), min(max(aj, 0), NPIX - 1)]:
            continue
        poly = local + c
        i0, j0, m = raster_window(poly)
        if m.size == 0 or (m & blocked[i0 : i0 + m.shape[0], j0 : j0 + m.shape[1]]).any():
            continue
        return poly, (i0, j0, m)
    return None


def _draw_rings(rings: dict, grid_points: np.ndarray, clearance: float, rng) -> list:
    """Arc polygons of the rings: a random published gap pattern per ring, rotated and
    mirrored at random, minus the slots within `clearance` of a goal square."""
    arcs = []
    r = rings["half_width"]
    for radius in rings["radii"]:
        masks = rings["masks"][f"{radius:g}"]
        bits = int(masks[int(rng.integers(len(masks)))], 16)
        occ = np.array([(bits >> k) & 1 for k in range(RING_SLOTS)], dtype=bool)
        if rng.random() < 0.5:
            occ = occ[::-1]
        occ = np.roll(occ, int(rng.integers(RING_SLOTS)))
        occ &= ~_slots_near_goals(radius, r, grid_points, clearance)
        if occ.all():
            occ[int(rng.integers(RING_SLOTS))] = False
        for k0, m in _runs(occ):
            arcs.append(arc_polygon(radius, k0, m, r))
    return arcs


@functools.cache
def _slot_samples(radius: float, r: float) -> np.ndarray:
    """f[64, S, 2] points covering each slot's band (two radii, five angles)."""
    t = (np.arange(RING_SLOTS)[:, None] + np.linspace(0, 1, 5)[None]) * ARC_STEP
    out = []
    for rr in (radius - r, radius + r):
        out.append(RING_CENTER + rr * np.stack([np.cos(t), np.sin(t)], axis=-1))
    return np.concatenate(out, axis=1)


def _slots_near_goals(radius, r, grid_points, clearance) -> np.ndarray:
    s = _slot_samples(float(radius), float(r))
    d = _dist_to_squares(s.reshape(-1, 2), grid_points, GOAL_HALF).reshape(RING_SLOTS, -1)
    return d.min(axis=1) < clearance


def _runs(occ: np.ndarray) -> list[tuple[int, int]]:
    """Maximal circular runs (start slot, length) of True slots."""
    n = len(occ)
    if not occ.any():
        return []
    first_gap = int(np.flatnonzero(~occ)[0])
    out, k = [], first_gap
    for step in range(1, n + 1):
        i = (first_gap + step) % n
        if occ[i] and not occ[(i - 1) % n]:
            k = i
        if occ[i] and not occ[(i + 1) % n]:
            out.append((k, (i - k) % n + 1))
    return out


@functools.cache
def _static_layers(name: str, grid: int) -> dict:
    """Rasters of the fixed walls (and goal squares) of a cell, computed once."""
    fam = Family(name)
    walls = fam.walls(grid)
    occ = raster(walls)
    squares = raster([_square(p, GOAL_HALF) for p in fam.goal_points(grid)])
    d_walls = ndimage.distance_transform_edt(~occ)
    d_keep = ndimage.distance_transform_edt(~(occ | squares))
    out = {
        "walls": tuple(walls),
        "occ": occ,
        "blocked": d_keep <= fam.clearance / CELL,
        "near": d_walls <= _car_footprint().reach_pix,
    }
    for v in out.values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return out


def _start_valid(scene: Scene) -> bool:
    """The car at heading 0 at the start, by `is_valid_exact` on the obstacles near it."""
    from mgmm_jax.world.exact import is_valid_exact

    x, y = scene.start[:2]
    xmin, xmax, ymin, ymax = _car_footprint().rect
    lo = np.array([x + xmin, y + ymin]) - 0.1
    hi = np.array([x + xmax, y + ymax]) + 0.1
    near = tuple(
        o for o in scene.obstacles
        if np.all(o.vertices.max(axis=0) >= lo) and np.all(o.vertices.min(axis=0) <= hi)
    )
    sub = dataclasses.replace(scene, obstacles=near)
    return bool(is_valid_exact(sub, _car(), scene.start))


@functools.lru_cache(maxsize=1)
def _car():
    from mgmm_jax.robots.models import make_robot

    return make_robot("car")


@dataclasses.dataclass(frozen=True)
class _Footprint:
    rect: tuple  # (xmin, xmax, ymin, ymax) of the car body in its own frame
    half_width: float
    reach_pix: float  # obstacle dilation (pixels) of the reachability test


@functools.lru_cache(maxsize=1)
def _car_footprint() -> _Footprint:
    """The car's body rectangle from the robot model (loaded on first use: it imports jax)."""
    rect = tuple(float(v) for v in np.asarray(_car().rect, dtype=np.float64))
    half_width = max(-rect[2], rect[3])
    # + half a pixel diagonal: the raster marks pixel centres, the body may reach a corner
    return _Footprint(rect, half_width, (half_width + CELL * math.sqrt(0.5)) / CELL)


def _reachable(near: np.ndarray, start, goals) -> bool:
    """Every goal square holds free pixels (obstacles dilated by the car's half-width) of
    a component under the start car (heading 0)."""
    free = ~near
    foot = _car_footprint()
    m = math.ceil(foot.half_width / CELL)
    free[:m], free[-m:], free[:, :m], free[:, -m:] = False, False, False, False
    labels, _ = ndimage.label(free)

    def window(x0, x1, y0, y1):
        j0, j1 = max(math.ceil(x0 / CELL - 0.5), 0), min(int(x1 / CELL - 0.5), NPIX - 1)
        i0, i1 = max(math.ceil(y0 / CELL - 0.5), 0), min(int(y1 / CELL - 0.5), NPIX - 1)
        return labels[i0 : i1 + 1, j0 : j1 + 1]

    x, y = start
    xmin, xmax, ymin, ymax = foot.rect
    seeds = set(np.unique(window(x + xmin, x + xmax, y + ymin, y + ymax))) - {0}
    if not seeds:
        return False
    for gx, gy in goals:
        w = window(gx - GOAL_HALF, gx + GOAL_HALF, gy - GOAL_HALF, gy + GOAL_HALF)
        if not seeds & set(np.unique(w)):
            return False
    return True


def make_family(name: str) -> Family:
    """The generator of a published family: "random", "curve", "maze" or "storage".

    Raises:
        MgmmError: an unknown name (the message lists the known ones).
    """
    if name not in FAMILY_NAMES:
        raise MgmmError(f"unknown scene family {name!r}; known: {', '.join(FAMILY_NAMES)}")
    return Family(name)


# --------------------------------------------------------------------------- extraction


def _indices(folder: Path) -> list[int]:
    return sorted(int(p.stem) for p in folder.glob("*.txt") if p.stem.isdigit())


def _published_variants(root, name: str, grid: int) -> list[list[np.ndarray]]:
    """The polygons of every published variant of a cell (validated by published.py)."""
    folder = Path(root) / "Obstacles" / f"{PUBLISHED_NAMES[name]}_{grid}"
    variants = [read_published_obstacles(published_paths(root, name, grid, i)[0])
                for i in _indices(folder)]
    if not variants:
        raise MgmmError(f"{folder}: no published obstacle files")
    return variants


def published_cell_stats(root, name: str, grid: int, variants=None) -> dict:
    """Mean and standard deviation of the obstacle count and occupied area (sum of polygon
    areas) over all published variants of a cell, read from the published folder `root`
    (or given as `variants`, the polygon lists of `_published_variants`)."""
    if variants is None:
        variants = _published_variants(root, name, grid)
    counts = [len(polys) for polys in variants]
    areas = [sum(polygon_area(p) for p in polys) for polys in variants]
    return {
        "instances": len(counts),
        "mean_count": round(float(np.mean(counts)), 3),
        "std_count": round(float(np.std(counts)), 3),
        "mean_area": round(float(np.mean(areas)), 3),
        "std_area": round(float(np.std(areas)), 3),
        "method": "over Obstacles/<Scene>_<g>/*.txt: count = number of polygons, "
                  "area = sum of their shoelace areas (they never overlap)",
    }


def _circumcenter(a, b, c) -> np.ndarray:
    d = 2 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
    sa, sb, sc = a @ a, b @ b, c @ c
    return np.array([
        (sa * (b[1] - c[1]) + sb * (c[1] - a[1]) + sc * (a[1] - b[1])) / d,
        (sa * (c[0] - b[0]) + sb * (a[0] - c[0]) + sc * (b[0] - a[0])) / d,
    ])


def _skeleton(p: np.ndarray):
    """Caps [(centre, outward direction)] and join centres of a round-capped polyline."""
    e = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    short = e < 0.1
    if short.all() or not short.any():
        return None
    s = int(np.flatnonzero(~short)[0])
    p, short = np.roll(p, -s, axis=0), np.roll(short, -s)
    caps, joins, i, n = [], [], 0, len(p)
    while i < n:
        if not short[i]:
            i += 1
            continue
        j = i
        while j < n and short[j]:
            j += 1
        pts = p[i : j + 1]
        c = _circumcenter(pts[0], pts[len(pts) // 2], pts[-1])
        if j - i >= 24:
            u = pts[len(pts) // 2] - c
            caps.append((c, u / np.linalg.norm(u)))
        else:
            joins.append(c)
        i = j
    return caps, joins


def _classify(p: np.ndarray, radii: set) -> tuple[str, dict]:
    """(class, parameters) of a published non-wall polygon."""
    n = len(p)
    e = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    c = p.mean(axis=0)
    rr = np.linalg.norm(p - c, axis=1)
    regular = n >= 4 and np.ptp(e) < 1e-3 * e.mean() and np.ptp(rr) < 2e-3 * rr.mean()
    rc = np.linalg.norm(p - RING_CENTER, axis=1)
    mid = round(float(rc.max() + rc.min()) / 2, 1)
    if not regular and n != 3 and n % 3 == 1 and np.ptp(rc) < 0.45 and mid in radii:
        return "arc", {"radius": mid}
    if n == 3:
        return "tri", {"poly": p}
    if regular:
        edge = math.atan2(*(p[1] - p[0])[::-1])
        if n == 4:
            return "square", {"size": float(e.mean()), "angle": edge}
        return "ngon", {"size": float(rr.mean()), "n": n, "angle": edge}
    sk = _skeleton(p)
    if sk is None:
        return "other", {}
    caps, joins = sk
    if len(caps) == 2 and len(joins) <= 2:
        path = [caps[0][0]]
        rest = list(joins)
        while rest:
            k = int(np.argmin([np.linalg.norm(q - path[-1]) for q in rest]))
            path.append(rest.pop(k))
        path.append(caps[1][0])
        path = np.asarray(path)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        kind = {0: "capsule", 1: "V", 2: "Z"}[len(joins)]
        d = path[1] - path[0]
        return kind, {"path": path, "size": float(seg.max()), "angle": math.atan2(d[1], d[0])}
    if len(caps) in (3, 4) and not joins:
        # junction: least-squares intersection of the arm lines
        a = np.zeros((2, 2))
        b = np.zeros(2)
        for cc, u in caps:
            proj = np.eye(2) - np.outer(u, u)
            a += proj
            b += proj @ cc
        j = np.linalg.solve(a, b)
        angles = sorted(math.atan2(*(cc - j)[::-1]) % (2 * math.pi) for cc, _ in caps)
        length = float(np.mean([np.linalg.norm(cc - j) for cc, _ in caps]))
        kind = "T" if len(caps) == 3 else "cross"
        return kind, {"angles": angles, "size": length, "angle": angles[0]}
    return "other", {}


def _normalized_triangle(p: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(template with the longest side from (0,0) to (1,0) and the third vertex above,
    longest side, angle of that side)."""
    u, v = p[1] - p[0], p[2] - p[0]
    if u[0] * v[1] - u[1] * v[0] < 0:
        p = p[::-1]
    e = np.roll(p, -1, axis=0) - p
    k = int(np.argmax(np.linalg.norm(e, axis=1)))
    a, b, c = p[k], p[(k + 1) % 3], p[(k + 2) % 3]
    size = float(np.linalg.norm(b - a))
    ang = math.atan2(b[1] - a[1], b[0] - a[0])
    t = _rotate(np.array([a, b, c]) - a, -ang) / size
    return t, size, ang


def _template_path(path: np.ndarray, size: float) -> np.ndarray:
    d = path[1] - path[0]
    q = _rotate(path - path[0], -math.atan2(d[1], d[0])) / size
    return q


def _most_common(items: list[np.ndarray], digits: int = 2) -> np.ndarray:
    keys = collections.Counter(np.round(t, digits).tobytes() for t in items)
    best = keys.most_common(1)[0][0]
    members = [t for t in items if np.round(t, digits).tobytes() == best]
    return np.mean(members, axis=0)


def _axis_aligned(angles: list[float]) -> bool:
    m = np.degrees(np.asarray(angles)) % 90.0
    return float(np.mean(np.minimum(m, 90.0 - m) < 0.5)) > 0.9


def _ring_mask(p: np.ndarray, radius: float) -> int:
    """Bit mask of the ring slots an arc polygon covers (checked against `arc_polygon`)."""
    rc = np.linalg.norm(p - RING_CENTER, axis=1)
    inner = p[rc < radius]
    k = np.round(np.arctan2(inner[:, 1] - 25, inner[:, 0] - 25) / ARC_STEP).astype(int) % 64
    ks = set(k.tolist())
    m = (len(p) - 1) // 3
    starts = [x for x in ks if (x - 1) % RING_SLOTS not in ks]
    if len(ks) != m + 1 or len(starts) != 1:
        raise MgmmError(f"arc of radius {radius}: unexpected slot layout {sorted(ks)}")
    k0 = starts[0]
    ref = arc_polygon(radius, k0, m, BUFFER_R)
    d = np.linalg.norm(p[:, None] - ref[None], axis=2).min(axis=1)
    if d.max() > 2e-3:
        raise MgmmError(f"arc of radius {radius}: not reproduced by arc_polygon ({d.max():.4f})")
    return sum(1 << ((k0 + t) % RING_SLOTS) for t in range(m))


def extract_cell(root: Path, name: str, grid: int) -> dict:
    """The package data of one family and grid, from the published folder."""
    folder = root / "Obstacles" / f"{PUBLISHED_NAMES[name]}_{grid}"
    variants = _published_variants(root, name, grid)
    key = lambda p: np.round(p, 6).tobytes()
    seen = collections.Counter(k for ps in variants for k in {key(p) for p in ps})
    walls = [p for p in variants[0] if seen[key(p)] == len(variants)]
    wall_keys = {key(p) for p in walls}
    walls = [dedupe_vertices(w) for w in walls]  # some published walls repeat a vertex
    if any(len(w) < 3 or polygon_self_intersects(w) for w in walls):
        raise MgmmError(f"{folder}: a shared wall polygon is degenerate or self-intersecting")
    # ring radii: arc-like polygons around (25, 25) found in most variants
    mids = collections.Counter()
    for ps in variants:
        found = set()
        for p in ps:
            rc = np.linalg.norm(p - RING_CENTER, axis=1)
            if len(p) % 3 == 1 and len(p) > 3 and np.ptp(rc) < 0.45:
                found.add(round(float(rc.max() + rc.min()) / 2, 1))
        mids.update(found)
    radii = sorted(r for r, v in mids.items() if v >= 0.9 * len(variants))
    masks = {r: [] for r in radii}
    counts, by_class, other = [], collections.defaultdict(list), 0
    for ps in variants:
        ring_bits = {r: 0 for r in radii}
        n_clutter = 0
        for p in ps:
            if key(p) in wall_keys:
                continue
            kind, par = _classify(p, set(radii))
            if kind == "arc":
                ring_bits[par["radius"]] |= _ring_mask(p, par["radius"])
                continue
            if kind == "other":
                other += 1
                continue
            n_clutter += 1
            by_class[kind].append(par)
        for r in radii:
            masks[r].append(f"{ring_bits[r]:016x}")
        counts.append(n_clutter)
    total = sum(len(v) for v in by_class.values())
    classes = {}
    for kind in ("tri", "square", "ngon", "capsule", "V", "Z", "T", "cross"):
        pars = by_class.get(kind)
        if not pars:
            continue
        spec = {"p": round(len(pars) / total, 5)}
        if kind == "tri":
            norm = [_normalized_triangle(q["poly"]) for q in pars]
            sizes = [s for _, s, _ in norm]
            angles = [a for _, _, a in norm]
            t = _most_common([t for t, _, _ in norm])
            spec["template"] = np.round(t - 0.5 * (t.min(axis=0) + t.max(axis=0)), 4).tolist()
        else:
            sizes = [q["size"] for q in pars]
            angles = [q["angle"] for q in pars]
        if kind == "ngon":
            nc = collections.Counter(q["n"] for q in pars)
            spec["n"] = {str(k): v for k, v in sorted(nc.items())}
        if kind in ("capsule", "V", "Z"):
            t = _most_common([_template_path(q["path"], q["size"]) for q in pars])
            spec["template"] = np.round(t, 4).tolist()
        if kind in ("T", "cross"):
            t = _most_common([np.degrees(np.asarray(q["angles"]) - q["angles"][0])
                              for q in pars], digits=0)
            spec["template"] = np.round(t, 2).tolist()
        spec["axis_aligned"] = _axis_aligned(angles)
        spec["size_q"] = np.round(np.quantile(sizes, QUANTILE_LEVELS), 4).tolist()
        spec["observed"] = len(pars)
        classes[kind] = spec
    cell = {
        "goal_points": goal_points(root, name, grid).tolist(),
        "walls": [w.tolist() for w in walls],
        "clutter": {"counts": counts, "classes": classes, "unclassified": other},
        "published": published_cell_stats(root, name, grid, variants),
    }
    if radii:
        cell["rings"] = {
            "center": RING_CENTER.tolist(),
            "half_width": BUFFER_R,
            "slots": RING_SLOTS,
            "radii": radii,
            "masks": {f"{r:g}": masks[r] for r in radii},
        }
    return cell


def extract(root, out_dir=DATA_DIR, families=FAMILY_NAMES, progress=None) -> list[Path]:
    """Write `<out_dir>/<family>.json` from the published folder and copy its licence."""
    root, out_dir = Path(root), Path(out_dir)
    if not (root / "Obstacles").is_dir():
        raise MgmmError(f"{root}: no Obstacles/ folder; not the published instance folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in families:
        data = {
            "format": DATA_FORMAT,
            "family": name,
            "source": "paper-instances (the seed paper's published DROMOS/SequentialRRT "
                      "instances, MIT licence: see mgmm_jax/data/LICENSE-paper-instances)",
            "made_by": "python -m mgmm_jax.world.families --extract <paper-instances>",
            "grids": {},
        }
        for grid in GRIDS:
            if progress:
                progress(f"{name} {grid}")
            data["grids"][str(grid)] = extract_cell(root, name, grid)
        path = out_dir / f"{name}.json"
        write_text_atomic(path, json.dumps(data, separators=(",", ":")) + "\n")
        written.append(path)
    lic = root / "LICENSE"
    if lic.is_file():
        write_bytes_atomic(LICENSE_COPY if out_dir == DATA_DIR else out_dir / lic.name,
                           lic.read_bytes())
    _family_data.cache_clear()
    _static_layers.cache_clear()
    return written


# --------------------------------------------------------------------------- command line


def stats_table(n_samples: int = 20, families=FAMILY_NAMES) -> list[dict]:
    """Published vs generated mean count and area per cell, and the mean sample() time."""
    rows = []
    for name in families:
        fam = make_family(name)
        for grid in GRIDS:
            pub = fam.published_stats(grid)
            fam.sample(grid, 10_000)  # warm the caches
            t0 = time.perf_counter()
            st = [scene_stats(fam.sample(grid, s)) for s in range(n_samples)]
            dt = (time.perf_counter() - t0) / n_samples
            rows.append({
                "family": name, "grid": grid,
                "pub_count": pub["mean_count"], "gen_count": float(np.mean([s[0] for s in st])),
                "pub_area": pub["mean_area"], "gen_area": float(np.mean([s[1] for s in st])),
                "sample_ms": 1000 * dt,
            })
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mgmm_jax.world.families",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--extract", metavar="ROOT",
                    help="make the package data from the published paper-instances folder")
    ap.add_argument("--out", default=str(DATA_DIR), help="output folder of --extract")
    ap.add_argument("--stats", action="store_true",
                    help="print published vs generated statistics per cell")
    ap.add_argument("--samples", type=int, default=20, help="samples per cell for --stats")
    ap.add_argument("--sample", nargs=3, metavar=("FAMILY", "GRID", "SEED"),
                    help="write one generated scene (to -o, default stdout)")
    ap.add_argument("-o", "--output", help="output file of --sample")
    args = ap.parse_args(argv)
    try:
        if args.extract:
            for p in extract(args.extract, args.out,
                             progress=lambda m: print(f"extracting {m}", file=sys.stderr)):
                print(f"wrote {p} ({p.stat().st_size // 1024} KiB)")
        if args.stats:
            print(f"{'cell':<12}{'count pub':>10}{'gen':>8}{'area pub':>10}{'gen':>8}"
                  f"{'ms':>7}")
            for r in stats_table(args.samples):
                print(f"{r['family'] + '-' + str(r['grid']):<12}{r['pub_count']:>10.1f}"
                      f"{r['gen_count']:>8.1f}{r['pub_area']:>10.1f}{r['gen_area']:>8.1f}"
                      f"{r['sample_ms']:>7.1f}")
        if args.sample:
            name, grid, seed = args.sample
            scene = make_family(name).sample(int(grid), int(seed))
            if args.output:
                save_scene(scene, args.output)
            else:
                print(json.dumps(scene.to_json()))
        if not (args.extract or args.stats or args.sample):
            ap.print_help()
    except MgmmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
