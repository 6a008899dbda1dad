"""The batched steering kernel: extend many tree nodes toward many targets at once.

One extension drives a PID controller (gains 10 / 0.1 / 0.1 on steering and on speed, as
in the seed's code, with a slow-down near the target) from a state toward a target point,
integrating the dynamics with RK4 one control step at a time. It stops before the first
step that is not certainly valid, or once the reference point is within `arrive` of the
target, so `states[b, :steps[b] + 1]` is always a valid prefix.

Validity holds along the whole motion, not only at the step ends: a footprint circle whose
centre moves by a chord `c` between two checks stays within `0.51 c + 0.005` m of one of the
two checked positions (the heading turns by at most ~0.35 rad per 0.1 s step, so the arc is
within 1 % of its chord), and that distance is added to the clearance required at the end of
the step. The outside checker's 20 exact sub-steps per step are covered by this bound.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mgmm_jax import aot
from mgmm_jax.errors import PlanningError
from mgmm_jax.robots.models import Robot, circle_centers, rk4
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid, circle_clearance, pair_sum, scene_sdf, self_clearance

SWEEP_FACTOR = 0.51  # of the chord between checks (see the module docstring)
SWEEP_SLACK = 0.005  # metres


@dataclasses.dataclass(frozen=True)
class SteerConfig:
    """Settings of the steering kernel (static: a change recompiles by design).

    Attributes:
        dt: duration of one control step (s), <= 0.2 per docs/formats.md.
        n_sub: RK4 sub-steps per control step.
        arrive: the extension stops once the reference point is this close to the target (m).
        slow_radius: the desired speed falls linearly within this distance of the target (m).
        slow_clearance: ... and within this certified clearance of an obstacle (m), down
            to `min_speed_frac` (0 turns it off; the grid saturates at BAND, so values
            above ~0.4 m slow the robot everywhere).
        kp, ki, kd: PID gains, used for both steering and speed (the seed's 10 / 0.1 / 0.1).
        jitter: per-extension random steering bias (rad) and speed cap spread, so repeated
            extensions of one node toward one target explore different motions.
        reverse: probability that an extension drives backward toward its target (the
            rear leads; a car facing a wall gets out this way).
    """

    dt: float = 0.1
    n_sub: int = 1
    arrive: float = 1.0
    slow_radius: float = 3.0
    slow_clearance: float = 0.0
    min_speed_frac: float = 0.3
    kp: float = 10.0
    ki: float = 0.1
    kd: float = 0.1
    jitter: float = 0.15
    reverse: float = 0.0


TURN_BEHIND = 2.0  # rad: a target this far off the heading is "behind" (see `_control`)


def _control(robot: Robot, cfg: SteerConfig, s, trig, target, integ, prev, jit, clear,
             slow_at=None, side=None, pursuit=False):
    """PID on steering angle and on speed. Returns (u f[2], integ f[2], err f[2], dist).

    `trig` is (cos, sin) of the heading, computed once per step by the caller; `clear` is
    the state's certified clearance from the last validity check (no extra lookup); `jit`
    is the extension's (bias, vcap, sign), sign -1 driving backward. The speed falls within
    `cfg.slow_radius` of the target, or of `slow_at` (f[2]) when given (a path tracker's
    next stop, its target being only a little ahead). `side` (f[]: +1 left, -1 right, 0
    either) fixes which way the robot turns toward a target more than `TURN_BEHIND` rad
    off its heading (a path tracker's rollouts try both ways round).

    The steering angle wanted is the heading error itself (psi = alpha), or with `pursuit`
    the pure-pursuit angle of the rear axle (the reference point) toward the target:
    psi = atan(2 L sin(alpha) / d), the arc through the target, tangent to the heading
    (this model's curvature is tan(psi) / L), and full lock for a target behind. An
    extension aims at a point metres away, where psi = alpha turns harder than that arc
    and gets round sooner; a path tracker aims ~1 m ahead, where psi = alpha steers about
    half the arc's angle and settles 0.2-0.3 m outside a curve (`tests/test_track.py`).
    """
    bias, vcap, sgn = jit
    d = target - s[:2]
    dist = jnp.sqrt(jnp.sum(d * d))
    c, sn = sgn * trig[0], sgn * trig[1]  # the leading direction: front, or rear in reverse
    # One atan2 for the heading error: cross and dot of heading and direction to target.
    dot = c * d[0] + sn * d[1]
    alpha = jnp.arctan2(c * d[1] - sn * d[0], dot)
    if side is not None:
        alpha = jnp.where((side != 0) & (jnp.abs(alpha) > TURN_BEHIND), side * jnp.abs(alpha),
                          alpha)
    psi = alpha + bias
    if pursuit:
        # At the end of a path its last point is the target and d -> 0: the arc's angle
        # is taken for d >= `arrive`, not full lock at the last moment.
        arc = jnp.arctan2(2.0 * robot.wheelbase * jnp.sin(psi), jnp.maximum(dist, cfg.arrive))
        psi = jnp.where(jnp.abs(psi) > 0.5 * jnp.pi, jnp.sign(psi) * robot.psi_max, arc)
    # In reverse a positive steering angle turns the rear the other way: flip the sign.
    psi_des = jnp.clip(sgn * psi, -robot.psi_max, robot.psi_max)
    turn = jnp.maximum(dot / jnp.maximum(dist, 1e-6), 0.15)  # cos(alpha), no trig
    near = jnp.clip(clear / cfg.slow_clearance, cfg.min_speed_frac, 1.0) if cfg.slow_clearance else 1.0
    stop = dist if slow_at is None else jnp.sqrt(jnp.sum((slow_at - s[:2]) ** 2))
    v_des = sgn * robot.v_max * vcap * turn * near * jnp.minimum(1.0, stop / cfg.slow_radius)
    err = jnp.stack([psi_des - s[3], v_des - s[4]])
    integ = integ + err * cfg.dt
    deriv = (err - prev) / cfg.dt
    raw = cfg.kp * err + cfg.ki * integ + cfg.kd * deriv
    # Clip to the control bounds and so that psi and v stay within theirs over the step
    # (a hair inside, so float32 rounding cannot step over a bound).
    psi_lim, v_lim = robot.psi_max - 1e-4, robot.v_max - 1e-4
    omega = jnp.clip(raw[0], -robot.omega_max, robot.omega_max)
    omega = jnp.clip(omega, (-psi_lim - s[3]) / cfg.dt, (psi_lim - s[3]) / cfg.dt)
    acc = jnp.clip(raw[1], -robot.a_max, robot.a_max)
    acc = jnp.clip(acc, (-v_lim - s[4]) / cfg.dt, (v_lim - s[4]) / cfg.dt)
    return jnp.stack([acc, omega]), integ, err, dist


def _step_clearance(sdf: SdfGrid, robot: Robot, centers, prev_centers):
    """Least certified clearance over the motion between two checks (scalar)."""
    chord = jnp.sqrt(jnp.sum((centers - prev_centers) ** 2, axis=-1))
    sweep = SWEEP_FACTOR * chord + SWEEP_SLACK
    clear = jnp.min(circle_clearance(sdf, robot, centers) - sweep)
    if robot.self_pairs.shape[0]:
        pair_sweep = pair_sum(robot, sweep)
        clear = jnp.minimum(clear, jnp.min(self_clearance(robot, centers) - pair_sweep))
    return clear


MAX_GOALS = 31  # goal bitmasks are int32
CHUNK = 128  # widest batch one scan runs (see steer_batch)


def pad_goals(goals) -> np.ndarray:
    """Goal squares f[G,4] padded to 16 (or 31) rows with squares that nothing can enter,
    so one compiled kernel serves every goal count of a bucket."""
    goals = np.asarray(goals, dtype=np.float32).reshape(-1, 4)
    if len(goals) > MAX_GOALS:
        raise PlanningError(f"goals: {len(goals)} goals; the steering kernel handles at most "
                            f"{MAX_GOALS}")
    n = 16 if len(goals) <= 16 else MAX_GOALS
    pad = np.tile(np.array([[-1e9, -1e9, 0.0, 0.0]], dtype=np.float32), (n - len(goals), 1))
    return np.concatenate([goals, pad])


def jitter(cfg: SteerConfig, key, sign=None):
    """The per-extension steering bias (rad), speed-cap factor and direction (+1 forward,
    -1 backward) drawn from `key`; a nonzero `sign` fixes the direction instead."""
    kb, kv, kr = jax.random.split(key, 3)
    bias = cfg.jitter * jax.random.uniform(kb, (), minval=-1.0, maxval=1.0)
    vcap = 1.0 - cfg.jitter * 2.0 * jax.random.uniform(kv, ())
    sgn = jnp.where(jax.random.uniform(kr, ()) < cfg.reverse, -1.0, 1.0)
    if sign is not None:
        sgn = jnp.where(sign != 0, jnp.sign(sign), sgn)
    return bias, vcap, sgn


def _goal_hits(state, goals, ok):
    """i32[]: the bitmask of the goal squares (f32[G,4]) that contain a step's position, 0
    where the step was not taken (`ok` false). The squares are shrunk by 1e-4 m, so a
    float32 hit here is a hit in the float64 referee."""
    inside = jnp.all(jnp.abs(state[:2] - goals[:, :2]) <= goals[:, 2:] - 1e-4, axis=-1)
    return jnp.where(ok, jnp.sum(inside.astype(jnp.int32) << jnp.arange(goals.shape[0])), 0)


def _steer_start(sdf: SdfGrid, robot: Robot, cfg: SteerConfig, state, target, key, sign=None):
    """An extension's first carry and its jitter (see `steer_one`)."""
    jit = jitter(cfg, key, sign)
    # The derivative term starts from the current error, so the first step has no kick.
    trig0 = (jnp.cos(state[2]), jnp.sin(state[2]))
    zero = jnp.zeros(2, state.dtype)
    c0 = circle_centers(robot, state, trig0=trig0)
    clear0 = _step_clearance(sdf, robot, c0, c0)
    _, _, err0, d0 = _control(robot, cfg, state, trig0, target, zero, zero, jit, clear0)
    at_target = d0 <= cfg.arrive
    init = (
        state,
        trig0,
        c0,
        clear0,
        jnp.zeros(2, state.dtype),
        err0,
        ~at_target,
        jnp.int32(0),
        at_target,
    )
    return init, jit


def _steer_step(sdf: SdfGrid, robot: Robot, cfg: SteerConfig, goals, target, jit, carry):
    """One control step of an extension (see `steer_one`): (carry, (state, u, dt, hit))."""
    dt = jnp.float32(cfg.dt)
    s, trig, centers, clear, integ, prev, alive, steps, reached = carry
    u, integ_n, err, _ = _control(robot, cfg, s, trig, target, integ, prev, jit, clear)
    s_new = rk4(robot, s, u, dt, cfg.n_sub, trig0=trig)
    trig_new = (jnp.cos(s_new[2]), jnp.sin(s_new[2]))
    c_new = circle_centers(robot, s_new, trig0=trig_new)
    clear_new = _step_clearance(sdf, robot, c_new, centers)
    ok = (clear_new > 0.0) & alive
    d_new = s_new[:2] - target
    arrived = ok & (jnp.sum(d_new * d_new) <= cfg.arrive * cfg.arrive)
    s = jnp.where(ok, s_new, s)
    centers = jnp.where(ok, c_new, centers)
    hit = jnp.int32(0) if goals is None else _goal_hits(s_new, goals, ok)
    out = (s, jnp.where(ok, u, 0.0), jnp.where(ok, dt, 0.0), hit)
    carry = (
        s,
        (jnp.where(ok, trig_new[0], trig[0]), jnp.where(ok, trig_new[1], trig[1])),
        centers,
        jnp.where(ok, clear_new, clear),
        jnp.where(ok, integ_n, integ),
        jnp.where(ok, err, prev),
        ok & ~arrived,
        steps + ok.astype(jnp.int32),
        reached | arrived,
    )
    return carry, out


def steer_one(sdf: SdfGrid, robot: Robot, cfg: SteerConfig, max_steps: int, state, target, key,
              sign=None, goals=None):
    """One extension (pure; `steer_batch` runs the same steps batched).

    Args:
        state: f32[dx] start state (assumed valid).
        target: f32[2] target point.
        key: PRNG key for this extension's jitter.
        sign: optional f32[]: +1 drive forward, -1 backward, 0 draw (`cfg.reverse`).
        goals: optional f32[G,4] goal squares (cx, cy, hx, hy), G <= 31.

    Returns:
        states f32[K+1,dx], controls f32[K,2], dt f32[K], steps i32[], reached bool[], and
        hits i32[K]: the bitmask of the goals containing each accepted step's position
        (computed here so the host loop need not; 0 without goals or after the stop).
    """
    init, jit = _steer_start(sdf, robot, cfg, state, target, key, sign)
    step = functools.partial(_steer_step, sdf, robot, cfg, goals, target, jit)
    carry, (states, controls, dts, hits) = jax.lax.scan(lambda c, _: step(c), init, None,
                                                        length=max_steps)
    states = jnp.concatenate([state[None], states], axis=0)
    return states, controls, dts, carry[7], carry[8], hits


def _steer_many(sdf: SdfGrid, robot: Robot, cfg: SteerConfig, max_steps: int, states, targets,
                keys, signs, goals=None):
    """`steer_one` over a batch, as one scan of batched steps (the same numbers): a vmapped
    scan has its body batched to a fixpoint over the carry, which made tracing
    `steer_iteration`, the first call's dearest part in a fresh process, 0.30 s instead
    of 0.25 s."""
    init, jit = jax.vmap(functools.partial(_steer_start, sdf, robot, cfg))(states, targets,
                                                                           keys, signs)
    step = jax.vmap(functools.partial(_steer_step, sdf, robot, cfg, goals))
    carry, (path, controls, dts, hits) = jax.lax.scan(lambda c, _: step(targets, jit, c), init,
                                                      None, length=max_steps)
    path = jnp.concatenate([states[None], path], axis=0)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # [K, B, ...] -> [B, K, ...]
    return swap(path), swap(controls), swap(dts), carry[7], carry[8], swap(hits)


@aot.jit(static_argnames=("cfg", "max_steps"))
def steer_batch(sdf: SdfGrid, robot: Robot, states, targets, keys, cfg: SteerConfig,
                max_steps: int, goals=None, signs=None):
    """`steer_one` over a batch: states f32[B,dx], targets f32[B,2], keys [B] and optional
    signs f32[B] (+1 / -1 fixes an extension's direction, 0 draws it) (jitted)."""
    if signs is None:
        signs = jnp.zeros(states.shape[0], jnp.float32)
    fn = functools.partial(_steer_many, sdf, robot, cfg, max_steps, goals=goals)
    b = states.shape[0]
    if b <= CHUNK or b % CHUNK:
        return fn(states, targets, keys, signs)
    # Larger batches run as a loop over 128-wide chunks: measured on the 2-core VM, one
    # 256-wide scan took 2.4x the time of a 128-wide one (its per-step working set falls
    # out of cache), while the loop costs 2x.
    def chunks(x):
        return x.reshape(b // CHUNK, CHUNK, *x.shape[1:])

    out = jax.lax.map(lambda a: fn(*a),
                      (chunks(states), chunks(targets), chunks(keys), chunks(signs)))
    return jax.tree_util.tree_map(lambda x: x.reshape(b, *x.shape[2:]), out)


@aot.jit(static_argnames=("cfg", "max_steps"))
def steer_iteration(sdf: SdfGrid, robot: Robot, states, targets, key, index, cfg: SteerConfig,
                    max_steps: int, goals=None, signs=None):
    """`steer_batch` with the per-extension keys split from `fold_in(key, index)` inside the
    kernel: a search iteration then costs one dispatch instead of three (the key handling
    alone took ~0.5 ms per iteration on the host)."""
    keys = jax.random.split(jax.random.fold_in(key, index), states.shape[0])
    return steer_batch(sdf, robot, states, targets, keys, cfg, max_steps, goals, signs)


TRACK_WINDOW = 8  # path points searched ahead per step for the robot's place on the path
# Steps per loop iteration of the rollouts' scan: its 4 rollouts make a step too small for
# the XLA:CPU loop's own cost. Measured (one core each, 40 curve-9 MGMM runs, a 256-step
# chunk): 1.19-1.26 ms at 1, 1.02-1.13 at 2, 1.02-1.03 at 4, 1.22-1.29 at 8; the same
# solutions on 72 published scenes. The extension kernel's 128-wide steps gain nothing.
TRACK_UNROLL = 4


def track_one(sdf: SdfGrid, robot: Robot, cfg: SteerConfig, max_steps: int, ahead: int, state,
              path, n_path, gates, gate_bits, idx0, gate0, reached0, full, key, goals,
              side=None, pursuit=True):
    """One path-tracking rollout (pure; vmapped by `track_batch`): the extension's PID
    (steering by pure pursuit unless `pursuit` is False, see `_control`) drives toward a
    target that moves along a polyline, `ahead` points beyond the robot's place on it (its
    nearest point among the next `TRACK_WINDOW`, never going back), and that stops at the
    next gate (a goal's place on the path) until that goal's square is entered; the robot
    slows down near the gate, not near its target. It stops before the first step that is
    not certainly valid, as `steer_one` does, or when every goal of `full` is reached.

    Args:
        path: f32[N,2] the polyline (its first n_path points; the rest padding).
        gates: i32[M] the path index of the m-th goal to visit; gate_bits i32[M] its bit
            (0 for padding: a gate without a bit is passed at once).
        idx0, gate0: i32[] where on the path and at which gate the rollout resumes;
            reached0 i32[] the goals its start state has reached; full i32[] every goal.
        goals: f32[G,4] goal squares (`pad_goals`).
        side: f32[] which way round the robot turns to a target behind it (`_control`).
        pursuit: steer by pure pursuit (`_control`; static), else by the heading error.

    Returns:
        states f32[K+1,dx], controls f32[K,2], dt f32[K], steps i32[], hits i32[K] (as
        `steer_one`), and the resume point: idx i32[], gate i32[], reached i32[].
    """
    jit = jitter(cfg, key, jnp.float32(1.0))
    dt = jnp.float32(cfg.dt)
    last = n_path - 1
    n_gates = gates.shape[0]

    def aim(idx, gate):
        """(the target, the next stop: the gate's point)."""
        g = jnp.minimum(gate, n_gates - 1)
        cap = jnp.minimum(jnp.where(gate < n_gates, gates[g], last), last)
        return path[jnp.minimum(idx + ahead, cap)], path[cap]

    def body(carry, _):
        s, trig, centers, clear, integ, prev, alive, steps, idx, gate, reached = carry
        target, stop = aim(idx, gate)
        u, integ_n, err, _ = _control(robot, cfg, s, trig, target, integ, prev, jit, clear,
                                      slow_at=stop, side=side, pursuit=pursuit)
        s_new = rk4(robot, s, u, dt, cfg.n_sub, trig0=trig)
        trig_new = (jnp.cos(s_new[2]), jnp.sin(s_new[2]))
        c_new = circle_centers(robot, s_new, trig0=trig_new)
        clear_new = _step_clearance(sdf, robot, c_new, centers)
        ok = (clear_new > 0.0) & alive
        hit = _goal_hits(s_new, goals, ok)
        reached_n = reached | hit
        win = jax.lax.dynamic_slice(path, (jnp.clip(idx, 0, path.shape[0] - TRACK_WINDOW), 0),
                                    (TRACK_WINDOW, 2))
        base = jnp.clip(idx, 0, path.shape[0] - TRACK_WINDOW)
        near = base + jnp.argmin(jnp.sum((win - s_new[:2]) ** 2, axis=-1))
        g = jnp.minimum(gate, n_gates - 1)
        cap = jnp.where(gate < n_gates, gates[g], last)
        idx_n = jnp.clip(jnp.maximum(idx, near), 0, jnp.minimum(cap, last))
        passed = (gate < n_gates) & ((gate_bits[g] == 0) | ((reached_n & gate_bits[g]) != 0))
        gate_n = gate + passed.astype(jnp.int32)
        out = (jnp.where(ok, s_new, s), jnp.where(ok, u, 0.0), jnp.where(ok, dt, 0.0), hit)
        carry = (
            jnp.where(ok, s_new, s),
            (jnp.where(ok, trig_new[0], trig[0]), jnp.where(ok, trig_new[1], trig[1])),
            jnp.where(ok, c_new, centers),
            jnp.where(ok, clear_new, clear),
            jnp.where(ok, integ_n, integ),
            jnp.where(ok, err, prev),
            ok & ((reached_n & full) != full),
            steps + ok.astype(jnp.int32),
            jnp.where(ok, idx_n, idx),
            jnp.where(ok, gate_n, gate),
            jnp.where(ok, reached_n, reached),
        )
        return carry, out

    trig0 = (jnp.cos(state[2]), jnp.sin(state[2]))
    zero = jnp.zeros(2, state.dtype)
    c0 = circle_centers(robot, state, trig0=trig0)
    clear0 = _step_clearance(sdf, robot, c0, c0)
    target0, stop0 = aim(idx0, gate0)
    _, _, err0, _ = _control(robot, cfg, state, trig0, target0, zero, zero, jit, clear0,
                             slow_at=stop0, side=side, pursuit=pursuit)
    init = (state, trig0, c0, clear0, zero, err0, (reached0 & full) != full, jnp.int32(0),
            idx0, gate0, reached0)
    carry, (states, controls, dts, hits) = jax.lax.scan(body, init, None, length=max_steps,
                                                        unroll=TRACK_UNROLL)
    states = jnp.concatenate([state[None], states], axis=0)
    return states, controls, dts, carry[7], hits, carry[8], carry[9], carry[10]


@aot.jit(static_argnames=("cfg", "max_steps", "ahead", "pursuit"))
def track_batch(sdf: SdfGrid, robot: Robot, states, path, n_path, gates, gate_bits, idx,
                gate, reached, full, key, index, goals, cfg: SteerConfig, max_steps: int,
                ahead: int, side=None, pursuit: bool = True):
    """`track_one` over B rollouts of one path: states f32[B,dx], idx / gate / reached
    i32[B] (each rollout's resume point), side f32[B] (each rollout's way round to a
    target behind it; 0 where None); the keys are split from `fold_in(key, index)`
    (jitted; `pursuit` static, see `track_one`)."""
    keys = jax.random.split(jax.random.fold_in(key, index), states.shape[0])
    if side is None:
        side = jnp.zeros(states.shape[0], jnp.float32)
    fn = functools.partial(track_one, sdf, robot, cfg, max_steps, ahead, pursuit=pursuit)
    return jax.vmap(fn, in_axes=(0, None, None, None, None, 0, 0, 0, None, 0, None, 0))(
        states, path, n_path, gates, gate_bits, idx, gate, reached, full, keys, goals, side)


def steer(scene: Scene, robot: Robot, states, targets, seed: int = 0, max_steps: int = 40,
          cfg: SteerConfig = SteerConfig()):
    """Extend a batch of states toward a batch of target points (numpy in, numpy out).

    Args:
        scene: the scene (its SDF grid is cached per scene).
        robot: from `make_robot`.
        states: f[B,dx] start states (valid).
        targets: f[B,2] target points.
        seed: integer seed of the per-extension jitter.
        max_steps: K, the most control steps per extension.
        cfg: kernel settings.

    Returns:
        dict with states f32[B,K+1,dx], controls f32[B,K,2], dt f32[B,K], steps i32[B] and
        reached bool[B]; `states[b, :steps[b] + 1]` is the valid prefix of extension b.
    """
    states = np.asarray(states, dtype=np.float32).reshape(-1, robot.dx)
    targets = np.asarray(targets, dtype=np.float32).reshape(-1, 2)
    if len(states) != len(targets):
        raise PlanningError(f"steer: {len(states)} states but {len(targets)} targets")
    keys = jax.random.split(jax.random.PRNGKey(seed), len(states))
    out = steer_batch(scene_sdf(scene), robot, states, targets, keys, cfg, int(max_steps))
    names = ("states", "controls", "dt", "steps", "reached", "hits")
    return {k: np.asarray(v) for k, v in zip(names, out)}
