"""Solutions in the `mgmm-solution/1` form (docs/formats.md), and their verification.

`verify` is the referee every planner runs on its result before returning it. It checks,
as docs/formats.md says: the first state equals the scene's start; controls and durations are in
bounds; each state equals the RK4 integration of the previous one (within 1e-2 in every
coordinate); every state, and 20 integration sub-steps of every step, are valid; each goal
is reached at its `goal_reached_at` index; and the length is the sum of the position steps.

Validity of the ~20 T sub-states is decided exactly (pymunk polygons). To keep that fast,
states that the SDF grid *certifies* free (a proven lower bound on the obstacle distance,
see `world/sdf.py`) skip the pymunk query; `exact_only=True` sends every state to pymunk.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from mgmm_jax.atomic import write_text_atomic
from mgmm_jax.errors import SolutionError
from mgmm_jax.robots.models import Robot, make_robot, rk4
from mgmm_jax.world.exact import is_valid_exact
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import certify, scene_sdf

SOLUTION_FORMAT = "mgmm-solution/1"
MAX_DT = 0.2
SUBSTEPS = 20  # sub-steps per control step at which validity is checked
STATE_TOL = 1e-2  # per coordinate, integration vs recorded state
START_TOL = 1e-3
BOUND_TOL = 1e-6
VERIFY_CHUNK = 1024  # exact checks between two looks at verify's deadline


@dataclasses.dataclass
class Solution:
    """A planner's result.

    Attributes:
        scene: scene name.
        planner, robot: names.
        solved: whether a verified trajectory was found.
        states: f64[T+1, dx] (empty when unsolved).
        controls: f64[T, 2].
        dt: f64[T].
        goal_order: goal indices in visiting order.
        goal_reached_at: state index where each goal of goal_order is first reached.
        length: sum of the position steps (m).
        runtime_s: wall time from reading the scene to the verified solution.
        stats: free-form (stage times, iterations, tree size, reason when unsolved, ...).
    """

    scene: str
    planner: str
    robot: str
    solved: bool
    states: np.ndarray
    controls: np.ndarray
    dt: np.ndarray
    goal_order: list
    goal_reached_at: list
    length: float
    runtime_s: float
    stats: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def unsolved(cls, scene: str, planner: str, robot: str, reason: str, runtime_s: float,
                 dx: int = 5, **stats) -> Solution:
        return cls(scene, planner, robot, False, np.zeros((0, dx)), np.zeros((0, 2)),
                   np.zeros(0), [], [], 0.0, runtime_s, {"reason": reason, **stats})

    @property
    def reason(self) -> str | None:
        return self.stats.get("reason")

    def to_json(self) -> dict:
        return {
            "format": SOLUTION_FORMAT,
            "scene": self.scene,
            "planner": self.planner,
            "robot": self.robot,
            "solved": bool(self.solved),
            "states": np.asarray(self.states, dtype=np.float64).tolist(),
            "controls": np.asarray(self.controls, dtype=np.float64).tolist(),
            "dt": np.asarray(self.dt, dtype=np.float64).tolist(),
            "goal_order": [int(g) for g in self.goal_order],
            "goal_reached_at": [int(k) for k in self.goal_reached_at],
            "length": float(self.length),
            "runtime_s": float(self.runtime_s),
            "stats": _jsonable(self.stats),
        }

    def save(self, path) -> None:
        """Write `mgmm-solution/1` JSON atomically."""
        write_text_atomic(path, json.dumps(self.to_json(), separators=(",", ":")) + "\n")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def load_solution(path) -> Solution:
    """Read an `mgmm-solution/1` file. Raises SolutionError naming the file and field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise SolutionError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise SolutionError(f"{path}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
    if not isinstance(data, dict) or data.get("format") != SOLUTION_FORMAT:
        got = data.get("format") if isinstance(data, dict) else data
        raise SolutionError(f"{path}: format: expected {SOLUTION_FORMAT!r}, got {got!r}")
    fields = ("scene", "planner", "robot", "solved", "states", "controls", "dt", "goal_order",
              "goal_reached_at", "length", "runtime_s")
    for f in fields:
        if f not in data:
            raise SolutionError(f"{path}: {f}: missing field")
    try:
        states = np.asarray(data["states"], dtype=np.float64)
        controls = np.asarray(data["controls"], dtype=np.float64).reshape(-1, 2)
        dt = np.asarray(data["dt"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise SolutionError(f"{path}: states/controls/dt: not numeric arrays: {exc}") from None
    return Solution(
        scene=str(data["scene"]), planner=str(data["planner"]), robot=str(data["robot"]),
        solved=bool(data["solved"]), states=states, controls=controls, dt=dt,
        goal_order=list(data["goal_order"]), goal_reached_at=list(data["goal_reached_at"]),
        length=float(data["length"]), runtime_s=float(data["runtime_s"]),
        stats=dict(data.get("stats") or {}),
    )


def path_length(states) -> float:
    """Sum of |(x, y)_{k+1} - (x, y)_k| over the states."""
    xy = np.asarray(states, dtype=np.float64)[:, :2]
    return float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))) if len(xy) > 1 else 0.0


def goal_hits(scene: Scene, states) -> np.ndarray:
    """bool[T+1, G]: state k's reference point lies inside goal g."""
    xy = np.asarray(states, dtype=np.float64)[:, None, :2]
    g = scene.goals[None]
    return np.all(np.abs(xy - g[..., :2]) <= g[..., 2:], axis=-1)


def goal_mask(scene: Scene, state) -> int:
    """Bitmask of the goals whose square contains the state's reference point."""
    return int(goal_hits(scene, np.asarray(state, dtype=np.float64)[None])[0] @
               (1 << np.arange(scene.n_goals, dtype=np.int64)))


@dataclasses.dataclass
class VerifyResult:
    """Outcome of `verify`. `ok` is True when every check passed; `reason` says the first
    failure; `exact_checks` counts the sub-states sent to pymunk."""

    ok: bool
    reason: str = ""
    exact_checks: int = 0
    seconds: float = 0.0

    def __bool__(self) -> bool:
        return self.ok


def substates(robot: Robot, states, controls, dt, n: int = SUBSTEPS) -> np.ndarray:
    """f64[n, T, dx]: the state after j/n of every step, j = 1..n, integrated from each
    recorded state in float64 RK4."""
    rnp = robot.to_numpy()
    s = np.asarray(states[:-1], dtype=np.float64)
    h = np.asarray(dt, dtype=np.float64) / n
    out = np.empty((n, *s.shape))
    for j in range(n):
        s = rk4(rnp, s, controls, h, xp=np)
        out[j] = s
    return out


def verify(scene: Scene, solution: Solution, robot: Robot | None = None,
           exact_only: bool = False, deadline: float | None = None) -> VerifyResult:
    """Check a solved solution against `scene` as docs/formats.md says (see the module doc).

    With `deadline` (a `time.perf_counter()` time), a check that runs out of time returns a
    not-ok result with reason "time_limit" (it looks between stages and between chunks of
    VERIFY_CHUNK exact checks): the solution is then not known to be valid.
    """
    t0 = time.perf_counter()

    def fail(msg, n=0):
        return VerifyResult(False, msg, n, time.perf_counter() - t0)

    if not solution.solved:
        return fail("solution is not solved")
    robot = robot or make_robot(solution.robot)
    st = np.asarray(solution.states, dtype=np.float64)
    u = np.asarray(solution.controls, dtype=np.float64).reshape(-1, 2)
    dt = np.asarray(solution.dt, dtype=np.float64).reshape(-1)
    if st.ndim != 2 or st.shape[1] != robot.dx:
        return fail(f"states: shape {st.shape}, the {robot.name} needs [T+1, {robot.dx}]")
    if len(st) != len(u) + 1 or len(dt) != len(u):
        return fail(f"lengths: {len(st)} states, {len(u)} controls, {len(dt)} dt")
    if not (np.all(np.isfinite(st)) and np.all(np.isfinite(u)) and np.all(np.isfinite(dt))):
        return fail("non-finite number in states, controls or dt")
    start = robot.start_state(scene.start)
    if np.max(np.abs(st[0] - start)) > START_TOL:
        return fail(f"states[0] {st[0].round(4).tolist()} is not the start {start.tolist()}")
    bad = np.flatnonzero((dt <= 0) | (dt > MAX_DT + BOUND_TOL))
    if len(bad):
        return fail(f"dt[{bad[0]}] = {dt[bad[0]]} outside (0, {MAX_DT}]")
    lim = np.array([float(robot.a_max), float(robot.omega_max)]) + BOUND_TOL
    bad = np.flatnonzero(np.any(np.abs(u) > lim, axis=1))
    if len(bad):
        return fail(f"controls[{bad[0]}] = {u[bad[0]].tolist()} out of bounds")
    if len(u):
        sub = substates(robot, st, u, dt)
        err = np.abs(sub[-1] - st[1:])
        bad = np.flatnonzero(np.any(err > STATE_TOL, axis=1))
        if len(bad):
            k = bad[0]
            return fail(f"states[{k + 1}] differs from the RK4 integration of states[{k}] by "
                        f"{err[k].max():.3g} (> {STATE_TOL})")
        check = np.concatenate([st[:1], sub.transpose(1, 0, 2).reshape(-1, robot.dx)])
    else:
        check = st[:1]
    if deadline is not None and time.perf_counter() >= deadline:
        return fail("time_limit")
    # The grid certifies most states; pymunk decides the rest exactly.
    if exact_only:
        todo = np.arange(len(check))
        body_free = None
    else:
        certified, body_free = certify(scene_sdf(scene), robot, check)
        todo = np.flatnonzero(~certified)
        body_free = body_free[todo]
    if len(todo):
        # Bodies the grid proves clear skip pymunk; the rest is decided exactly.
        step = VERIFY_CHUNK if deadline is not None else len(todo)
        parts = []
        for a in range(0, len(todo), step):
            if deadline is not None and time.perf_counter() >= deadline:
                return fail("time_limit", len(todo))
            parts.append(is_valid_exact(scene, robot, check[todo[a:a + step]],
                                        known_free=None if body_free is None
                                        else body_free[a:a + step]))
        exact = np.concatenate(parts)
        if not exact.all():
            k = todo[np.flatnonzero(~exact)[0]]
            step, j = (0, 0) if k == 0 else divmod(k - 1, SUBSTEPS)
            where = "states[0]" if k == 0 else f"step {step}, sub-step {j + 1}/{SUBSTEPS}"
            return fail(f"invalid state at {where}", len(todo))
    g = scene.n_goals
    order = [int(x) for x in solution.goal_order]
    if sorted(order) != list(range(g)):
        return fail(f"goal_order {order} is not a permutation of the {g} goals", len(todo))
    at = [int(x) for x in solution.goal_reached_at]
    if len(at) != g:
        return fail(f"goal_reached_at has {len(at)} entries for {g} goals", len(todo))
    hits = goal_hits(scene, st)
    for goal, k in zip(order, at):
        if not (0 <= k < len(st)) or not hits[k, goal]:
            return fail(f"goal {goal} is not reached at state {k}", len(todo))
    length = path_length(st)
    if abs(length - solution.length) > 1e-6 * max(1.0, length) + 1e-3:
        return fail(f"length {solution.length} differs from the path's {length:.6f}", len(todo))
    return VerifyResult(True, "", len(todo), time.perf_counter() - t0)
