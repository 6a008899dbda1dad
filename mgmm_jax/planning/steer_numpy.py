"""A plain NumPy implementation of the steering kernel, vectorized over the batch.

It is the reference the JAX kernel is tested against and the baseline of the steering
benchmark (`experiments/bench_steer.py`). Same controller, same RK4, same sweep margin, same
SDF lookup; only the array library differs (float64 here).
"""

from __future__ import annotations

import numpy as np

from mgmm_jax.planning.steer import SWEEP_FACTOR, SWEEP_SLACK, SteerConfig
from mgmm_jax.robots.models import Robot, circle_centers, rk4
from mgmm_jax.world.sdf import SdfGrid


def _lookup(values, origin, cell, pts):
    h, w = values.shape
    g = (pts - origin) / cell
    gx = np.clip(g[..., 0], 0.0, w - 1.001)
    gy = np.clip(g[..., 1], 0.0, h - 1.001)
    x0, y0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - x0, gy - y0
    i = y0.astype(np.int64) * w + x0.astype(np.int64)
    f = values.reshape(-1)
    top = f[i] + fx * (f[i + 1] - f[i])
    bot = f[i + w] + fx * (f[i + w + 1] - f[i + w])
    return top + fy * (bot - top)


def steer_numpy(sdf: SdfGrid, robot: Robot, cfg: SteerConfig, max_steps: int, states,
                targets, bias, vcap, sgn=None):
    """Batched steering in NumPy.

    Args:
        states: f[B,dx]; targets: f[B,2]; bias, vcap, sgn: f[B] the per-extension jitter
            (drawn by the caller, so both implementations can be fed the same values; sgn
            -1 drives backward, default all forward).

    Returns:
        states f64[B,K+1,dx], controls f64[B,K,2], dt f64[B,K], steps i64[B], reached bool[B].
    """
    rn = robot.to_numpy()
    values = np.asarray(sdf.values, dtype=np.float64)
    origin = np.asarray(sdf.origin, dtype=np.float64)
    cell, err = float(sdf.cell), float(sdf.error)
    b = np.asarray(sdf.bounds, dtype=np.float64)
    r = float(rn.circle_radius)
    s = np.asarray(states, dtype=np.float64).copy()
    tg = np.asarray(targets, dtype=np.float64)
    n = len(s)
    psi_lim, v_lim = float(rn.psi_max) - 1e-4, float(rn.v_max) - 1e-4
    sgn = np.ones(n) if sgn is None else np.asarray(sgn, dtype=np.float64)

    def clearance(c_new, centers):
        sweep = SWEEP_FACTOR * np.linalg.norm(c_new - centers, axis=-1) + SWEEP_SLACK
        walls = np.minimum(np.minimum(c_new[..., 0] - b[0], b[2] - c_new[..., 0]),
                           np.minimum(c_new[..., 1] - b[1], b[3] - c_new[..., 1])) - r
        clear = (np.minimum(_lookup(values, origin, cell, c_new) - r - err, walls) - sweep).min(1)
        if len(rn.self_pairs):
            p, q = rn.self_pairs[:, 0], rn.self_pairs[:, 1]
            gap = np.linalg.norm(c_new[:, p] - c_new[:, q], axis=-1) - 2 * r
            clear = np.minimum(clear, (gap - sweep[:, p] - sweep[:, q]).min(axis=1))
        return clear

    def control(s, integ, prev, clear):
        d = tg - s[:, :2]
        dist = np.hypot(d[:, 0], d[:, 1])
        c, sn = sgn * np.cos(s[:, 2]), sgn * np.sin(s[:, 2])
        dot = c * d[:, 0] + sn * d[:, 1]
        alpha = np.arctan2(c * d[:, 1] - sn * d[:, 0], dot)
        psi_des = np.clip(sgn * (alpha + bias), -float(rn.psi_max), float(rn.psi_max))
        turn = np.maximum(dot / np.maximum(dist, 1e-6), 0.15)
        near = np.clip(clear / cfg.slow_clearance, cfg.min_speed_frac, 1.0) if cfg.slow_clearance else 1.0
        v_des = sgn * float(rn.v_max) * vcap * turn * near * np.minimum(1.0, dist / cfg.slow_radius)
        e = np.stack([psi_des - s[:, 3], v_des - s[:, 4]], axis=1)
        integ = integ + e * cfg.dt
        raw = cfg.kp * e + cfg.ki * integ + cfg.kd * (e - prev) / cfg.dt
        om = np.clip(raw[:, 0], -float(rn.omega_max), float(rn.omega_max))
        om = np.clip(om, (-psi_lim - s[:, 3]) / cfg.dt, (psi_lim - s[:, 3]) / cfg.dt)
        ac = np.clip(raw[:, 1], -float(rn.a_max), float(rn.a_max))
        ac = np.clip(ac, (-v_lim - s[:, 4]) / cfg.dt, (v_lim - s[:, 4]) / cfg.dt)
        return np.stack([ac, om], axis=1), integ, e, dist

    zero = np.zeros((n, 2))
    centers = circle_centers(rn, s, np)
    clear = clearance(centers, centers)
    _, _, prev, d0 = control(s, zero, zero, clear)
    integ = zero.copy()
    alive = d0 > cfg.arrive
    reached = ~alive
    steps = np.zeros(n, dtype=np.int64)
    out_s = np.empty((n, max_steps + 1, robot.dx))
    out_u = np.zeros((n, max_steps, 2))
    out_dt = np.zeros((n, max_steps))
    out_s[:, 0] = s
    dtv = np.full(n, cfg.dt)
    for k in range(max_steps):
        u, integ_n, e, _ = control(s, integ, prev, clear)
        s_new = rk4(rn, s, u, dtv, cfg.n_sub, xp=np)
        c_new = circle_centers(rn, s_new, np)
        clear_new = clearance(c_new, centers)
        ok = alive & (clear_new > 0)
        clear = np.where(ok, clear_new, clear)
        arrived = ok & (np.sum((s_new[:, :2] - tg) ** 2, axis=1) <= cfg.arrive ** 2)
        s = np.where(ok[:, None], s_new, s)
        centers = np.where(ok[:, None, None], c_new, centers)
        integ = np.where(ok[:, None], integ_n, integ)
        prev = np.where(ok[:, None], e, prev)
        out_s[:, k + 1] = s
        out_u[:, k] = np.where(ok[:, None], u, 0.0)
        out_dt[:, k] = np.where(ok, cfg.dt, 0.0)
        steps += ok
        reached |= arrived
        alive = ok & ~arrived
    return out_s, out_u, out_dt, steps, reached
