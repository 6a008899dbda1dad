"""A heading-aware lattice over (x, y, theta): the narrow-passage rescue of the grouped search.

The roadmap only knows where the robot's half-width fits; a doorway that the 2 m car can pass
only by turning at the right place looks open to it, and the tree may push at it for the
whole time limit. The car, though, turns almost on the spot (turning radius L / tan(1.5) =
0.11 m) and drives both ways, so reaching a place is very nearly a question of connectivity in
(x, y, theta). This lattice answers it in a window: the states are the reference point on an
`h` grid times `n_theta` headings, kept where the certified validity kernel accepts them; a
state connects to its neighbours one heading step away (a turn on the spot) and one cell
ahead or behind along its heading (a straight drive). Dijkstra from every lattice state in a
goal square gives each state its cost-to-go and its next state toward the goal.

The search asks it for targets: from a tree node, walk down the predecessor chain until the
position is `reach` metres away and steer toward it, forward or backward as the chain drives.

Robots with trailers are not covered (their trailer angles are not part of the lattice).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from mgmm_jax.errors import RobotError
from mgmm_jax.planning.extend import check_deadline
from mgmm_jax.robots.models import Robot
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid, certified_valid

TURN_COST = 0.1  # metres of path charged for one heading step (a turn on the spot)


@dataclasses.dataclass
class Lattice:
    """Attributes:
        origin: f64[2] position of cell (0, 0); h: cell size (m); n_theta: headings.
        valid: bool[nx, ny, n_theta].
        cost: f64[nx*ny*n_theta] cost-to-go to the goal (inf where no way, or invalid).
        nxt: i64[nx*ny*n_theta] the next state toward the goal (-1 at a goal or no way).
        goal: the goal index it was built for; goal_center, goal_half: f64[2] its square.
    """

    origin: np.ndarray
    h: float
    n_theta: int
    valid: np.ndarray
    cost: np.ndarray
    nxt: np.ndarray
    goal: int
    goal_center: np.ndarray
    goal_half: np.ndarray
    # (next state, signed drive) one and JUMP moves down every chain, derived from `nxt`.
    jumps: tuple = dataclasses.field(init=False, repr=False)

    JUMP = 8  # moves per long jump of a walk (see `targets`)

    def __post_init__(self):
        # Chain ends loop on themselves, so a walk needs ~reach / (JUMP h) numpy steps.
        nt, ny = self.n_theta, self.shape[1]
        j1 = np.arange(len(self.nxt), dtype=np.int32)
        d1 = np.zeros(len(self.nxt), dtype=np.float32)
        u = np.flatnonzero(self.nxt >= 0)
        v = self.nxt[u]
        j1[u] = v
        # A move that keeps the heading drives one cell ahead or behind: its progress along
        # the heading is +-h (di cos + dj sin) (cell arithmetic, over the moving states only).
        drive = u % nt == v % nt
        u, v = u[drive], v[drive]
        di, dj = _heading_steps(nt)
        k = u % nt
        th = k * (2.0 * np.pi / nt)
        ahead = v // nt - u // nt == di[k] * ny + dj[k]
        d1[u] = np.where(ahead, self.h, -self.h) * (di[k] * np.cos(th) + dj[k] * np.sin(th))
        j, dj = j1, d1
        for _ in range(int(np.log2(self.JUMP))):
            j, dj = j[j], dj + dj[j]
        self.jumps = (j1, d1, j, dj)

    @property
    def shape(self):
        return self.valid.shape

    def contains(self, xy) -> np.ndarray:
        """bool[M]: positions f[M,2] inside the window."""
        ij = (np.asarray(xy, dtype=np.float64) - self.origin) / self.h
        nx, ny, _ = self.shape
        return (ij[:, 0] >= 0) & (ij[:, 0] <= nx - 1) & (ij[:, 1] >= 0) & (ij[:, 1] <= ny - 1)

    def snap(self, states) -> np.ndarray:
        """i64[M] the best lattice state of each robot state f[M, >=3] (inside the window):
        of the nearest cell's headings within one step of the state's, the one with the
        least cost-to-go (-1 where none is valid and connected)."""
        nx, ny, nt = self.shape
        s = np.asarray(states, dtype=np.float64)
        i = np.clip(np.round((s[:, 0] - self.origin[0]) / self.h).astype(np.int64), 0, nx - 1)
        j = np.clip(np.round((s[:, 1] - self.origin[1]) / self.h).astype(np.int64), 0, ny - 1)
        k = np.round(s[:, 2] / (2.0 * np.pi / nt)).astype(np.int64) % nt
        cand = np.stack([(i * ny + j) * nt + (k + dk) % nt for dk in (-1, 0, 1)], axis=1)
        c = self.cost[cand]
        best = np.argmin(c, axis=1)
        out = cand[np.arange(len(s)), best]
        return np.where(np.isfinite(c[np.arange(len(s)), best]), out, -1)

    def targets(self, states, reach):
        """Targets for tree nodes: walk each node's lattice chain toward the goal until the
        position is `reach` (m; scalar or per node) from where it started, or the chain ends.

        Returns:
            (xy f64[M,2], sign f64[M]: +1 where the walk drives forward on balance, -1
            backward; ok bool[M]: the node had a lattice way to the goal).
        """
        j1, d1, jn, dn = self.jumps
        u = self.snap(states)
        ok = u >= 0
        cur = np.where(ok, u, 0)
        start = self._xy(cur)
        reach = np.broadcast_to(np.asarray(reach, dtype=np.float64), (len(cur),))
        reach2 = reach * reach
        drive = np.zeros(len(cur))

        def within(x):
            return np.sum((self._xy(x) - start) ** 2, axis=1) < reach2

        # Long jumps while a jump's end stays within reach ...
        going = ok.copy()
        for _ in range(64):
            nxt = jn[cur]
            going &= (nxt != cur) & within(nxt)
            if not going.any():
                break
            drive += np.where(going, dn[cur], 0.0)
            cur = np.where(going, nxt, cur)
        # ... then single moves until it is reached.
        going = ok.copy()
        for _ in range(self.JUMP):
            nxt = j1[cur]
            going &= nxt != cur
            if not going.any():
                break
            drive += np.where(going, d1[cur], 0.0)
            cur = np.where(going, nxt, cur)
            going &= within(cur)
        end = self._xy(cur)
        # A walk that ended at the goal heads for the nearest point 0.3 m inside the square
        # (a node just outside it snaps to a goal state, and would get a target on itself).
        at_goal = self.cost[cur] <= 1e-6
        lo_g = self.goal_center - self.goal_half + 0.3
        hi_g = self.goal_center + self.goal_half - 0.3
        end = np.where(at_goal[:, None], np.clip(start, lo_g, hi_g), end)
        # Stretched to `reach`: the steering stops within `arrive` of its target, and a
        # target nearer than that would not move the robot at all.
        d = end - start
        norm = np.linalg.norm(d, axis=1)
        stretch = np.where(norm > 1e-9, np.maximum(reach / np.maximum(norm, 1e-9), 1.0), 1.0)
        return start + d * stretch[:, None], np.where(drive < 0.0, -1.0, 1.0), ok

    def _xy(self, flat) -> np.ndarray:
        _, ny, nt = self.shape
        cell = np.asarray(flat) // nt
        return self.origin + self.h * np.stack([cell // ny, cell % ny], axis=-1)


def _heading_steps(n_theta: int):
    """Per heading index: the (di, dj) cell step one cell ahead along it (king moves)."""
    th = np.arange(n_theta) * (2.0 * np.pi / n_theta)
    c, s = np.cos(th), np.sin(th)
    m = np.maximum(np.abs(c), np.abs(s))
    return np.round(c / m).astype(np.int64), np.round(s / m).astype(np.int64)


def build_lattice(scene: Scene, sdf: SdfGrid, robot: Robot, goal: int, window,
                  exit_cost=None, h: float = 0.1, n_theta: int = 72,
                  batch: int = 1 << 16, deadline: float | None = None) -> Lattice:
    """The lattice of `window` = (xmin, ymin, xmax, ymax) with its cost-to-go to `goal`.

    The goal's states inside the window cost 0. With `exit_cost` (a function from positions
    f[M,2] to the guide's cost f64[M] from there to the goal), the states on the window's
    border are exits at that cost too, so a window that does not hold the goal still leads
    the robot out of a trap toward it (Dijkstra from one virtual source joined to them all).

    Cost: ~0.5 s for a 14 x 14 m window at the defaults (1.4M states), the validity kernel
    and Dijkstra ~0.15 s each. Raises DeadlinePassed (planning/extend.py) between validity
    batches and before Dijkstra once `deadline` (a `time.perf_counter()` time) has passed.
    """
    if robot.n_trailers:
        raise RobotError(f"the lattice covers robots without trailers only, not the {robot.name} "
                         f"({robot.n_trailers} trailers)")
    x0, y0, x1, y1 = (float(v) for v in window)
    xs = np.arange(x0, x1 + 1e-9, h)
    ys = np.arange(y0, y1 + 1e-9, h)
    nx, ny, nt = len(xs), len(ys), n_theta
    n = nx * ny * nt
    flat = np.arange(n)
    cell = flat // nt
    ci_all, cj_all = cell // ny, cell % ny
    states = np.zeros((n, robot.dx), dtype=np.float32)
    states[:, 0] = xs[ci_all]
    states[:, 1] = ys[cj_all]
    states[:, 2] = (flat % nt) * (2.0 * np.pi / nt)
    valid = np.zeros(n, dtype=bool)
    for a in range(0, n, batch):
        check_deadline(deadline)
        valid[a:a + batch] = certified_valid(sdf, robot, states[a:a + batch])
    del states
    ids = np.flatnonzero(valid)
    ci, cj, ck = ci_all[ids], cj_all[ids], ids % nt
    rows, cols, w = [], [], []
    # Turn on the spot: one heading step.
    turn = (ci * ny + cj) * nt + (ck + 1) % nt
    ok = valid[turn]
    rows.append(ids[ok]), cols.append(turn[ok]), w.append(np.full(int(ok.sum()), TURN_COST))
    # Drive one cell along the heading.
    di, dj = _heading_steps(nt)
    i2, j2 = ci + di[ck], cj + dj[ck]
    inside = (i2 >= 0) & (i2 < nx) & (j2 >= 0) & (j2 < ny)
    fwd = (np.clip(i2, 0, nx - 1) * ny + np.clip(j2, 0, ny - 1)) * nt + ck
    ok = inside & valid[fwd]
    rows.append(ids[ok]), cols.append(fwd[ok])
    w.append(h * np.hypot(di[ck[ok]], dj[ck[ok]]))
    # The virtual source (node n): the goal's states at cost 0, the border's at exit_cost.
    cx, cy, hx, hy = (float(v) for v in scene.goals[goal])
    in_goal = ((np.abs(xs[ci] - cx) < hx) & (np.abs(ys[cj] - cy) < hy))
    src, src_w = [ids[in_goal]], [np.zeros(int(in_goal.sum()))]
    if exit_cost is not None:
        border = ~in_goal & ((ci == 0) | (ci == nx - 1) | (cj == 0) | (cj == ny - 1))
        b_ids = ids[border]
        cells, of_cell = np.unique(b_ids // nt, return_inverse=True)
        c = np.asarray(exit_cost(np.stack([xs[cells // ny], ys[cells % ny]], axis=1)),
                       dtype=np.float64)
        b_w = c[of_cell]
        fin = np.isfinite(b_w)
        src.append(b_ids[fin]), src_w.append(np.maximum(b_w[fin], 1e-3))
    src, src_w = np.concatenate(src), np.concatenate(src_w)
    rows.append(np.full(len(src), n)), cols.append(src), w.append(np.maximum(src_w, 1e-9))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    graph = csr_matrix((w, (rows, cols)), shape=(n + 1, n + 1))
    check_deadline(deadline)
    if len(src) == 0:
        cost = np.full(n, np.inf)
        nxt = np.full(n, -1, dtype=np.int64)
    else:
        cost, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        cost, pred = cost[:n], pred[:n]
        # The states joined to the virtual source are where a walk ends.
        nxt = np.where((pred >= 0) & (pred < n), pred, -1).astype(np.int64)
    return Lattice(origin=np.array([x0, y0]), h=h, n_theta=nt, valid=valid.reshape(nx, ny, nt),
                   cost=cost, nxt=nxt, goal=goal, goal_center=np.array([cx, cy]),
                   goal_half=np.array([hx, hy]))
