"""Dynamics against an independent float64 reference, footprint cover, registry."""

import math

import numpy as np
import pytest

import mgmm_jax as mg
from mgmm_jax.robots import body_corners, circle_centers, models, rk4


def ref_derivative(name, s, u):
    """Straight from docs/formats.md, scalar math, float64."""
    L = 1.6 if name == "car" else 0.66
    x, y, th, psi, v = s[:5]
    out = [v * math.cos(th) * math.cos(psi), v * math.sin(th) * math.cos(psi),
           v * math.sin(psi) / L, u[1], u[0]]
    thetas = [th] + list(s[5:])
    for i in range(1, len(thetas)):
        prod = 1.0
        for j in range(1, i):
            prod *= math.cos(thetas[j - 1] - thetas[j])
        out.append(v / (0.66 + 0.01) * math.sin(thetas[i - 1] - thetas[i]) * prod)
    return np.array(out)


def ref_rk4(name, s, u, dt):
    k1 = ref_derivative(name, s, u)
    k2 = ref_derivative(name, s + dt / 2 * k1, u)
    k3 = ref_derivative(name, s + dt / 2 * k2, u)
    k4 = ref_derivative(name, s + dt * k3, u)
    return s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def random_states(robot, n, rng):
    return models.random_states(robot, [0, 0, 50, 50], n, rng)


@pytest.mark.parametrize("name", mg.ROBOT_NAMES)
def test_dynamics_match_float64_reference(name):
    rng = np.random.default_rng(1)
    robot = mg.make_robot(name)
    s = random_states(robot, 64, rng)
    u = np.stack([rng.uniform(-1, 1, 64), rng.uniform(-2.7, 2.7, 64)], axis=1)
    dt = rng.uniform(0.01, 0.2, 64)
    want = np.array([ref_rk4(name, s[i], u[i], dt[i]) for i in range(64)])
    # float64 numpy path: identical equations to machine precision
    got64 = rk4(robot.to_numpy(), s, u, dt, xp=np)
    np.testing.assert_allclose(got64, want, rtol=0, atol=1e-12)
    # float32 jitted kernel: within float32 rounding
    got32 = mg.simulate(robot, s, u, dt)
    np.testing.assert_allclose(got32, want, rtol=0, atol=2e-4 * 50)
    np.testing.assert_allclose(got32[:, 2:], want[:, 2:], atol=1e-5)


def test_substeps_converge():
    robot = mg.make_robot("snake")
    s = random_states(robot, 8, np.random.default_rng(2))
    u = np.tile([0.5, 1.0], (8, 1))
    one = rk4(robot.to_numpy(), s, u, np.full(8, 0.2), n_sub=1, xp=np)
    many = rk4(robot.to_numpy(), s, u, np.full(8, 0.2), n_sub=20, xp=np)
    assert np.max(np.abs(one - many)) < 1e-3  # RK4 at 0.2 s is far inside formats' 1e-2


@pytest.mark.parametrize("name", mg.ROBOT_NAMES)
def test_circles_cover_body(name):
    """Every point of every body rectangle lies in some footprint circle."""
    robot = mg.make_robot(name)
    rng = np.random.default_rng(3)
    s = random_states(robot, 20, rng)
    centers = np.asarray(circle_centers(robot, s.astype(np.float32)), dtype=np.float64)
    corners = body_corners(robot, s)  # [B, NB, 4, 2]
    r = float(robot.circle_radius)
    for b in range(len(s)):
        for k in range(robot.n_bodies):
            c = corners[b, k]
            a, e1, e2 = c[0], c[1] - c[0], c[3] - c[0]
            uv = rng.uniform(0, 1, (500, 2))
            uv = np.concatenate([uv, [[0, 0], [1, 0], [0, 1], [1, 1]]])
            pts = a + uv[:, :1] * e1 + uv[:, 1:] * e2
            d = np.linalg.norm(pts[:, None] - centers[b][None], axis=-1).min(axis=1)
            assert d.max() <= r + 1e-4


def test_body_geometry_matches_formats():
    car = mg.make_robot("car")
    c = body_corners(car, np.array([10.0, 20.0, 0.0, 0.0, 0.0]))[0]
    np.testing.assert_allclose(c, [[9.6, 19.55], [11.6, 19.55], [11.6, 20.45], [9.6, 20.45]])
    snake = mg.make_robot("snake")
    c = body_corners(snake, np.array([10.0, 20.0, 0, 0, 0, 0, 0, 0]))
    # body 1's frame is 0.67 m behind body 0's, its rectangle [0, 0.66] ahead of it
    np.testing.assert_allclose(c[1, 0], [10.0 - 0.67, 19.75])
    np.testing.assert_allclose(c[3, 1], [10.0 - 3 * 0.67 + 0.66, 19.75])


def test_registry_and_start_state():
    with pytest.raises(mg.MgmmError, match="known robots: car, snake"):
        mg.make_robot("truck")
    snake = mg.make_robot("snake")
    np.testing.assert_allclose(snake.start_state([1, 2, 0.5, 0, 0]), [1, 2, 0.5, 0, 0, .5, .5, .5])
    with pytest.raises(mg.RobotError, match="needs 5 or 8"):
        snake.start_state([1, 2, 3, 4, 5, 6])
    with pytest.raises(mg.RobotError):
        mg.simulate(snake, np.zeros((2, 5)), np.zeros((2, 2)), 0.1)


@pytest.mark.parametrize("name", ["car", "snake"])
def test_rk4_columns_is_rk4_bit_for_bit(name):
    """The verifier's column-wise RK4 gives `rk4`'s float64 numbers exactly, and both
    agree with the scalar reference of docs/formats.md."""
    robot = mg.make_robot(name)
    rng = np.random.default_rng(3)
    s = rng.normal(size=(50, robot.dx))
    u = rng.normal(size=(50, 2))
    h = rng.uniform(0.001, 0.2, size=50)
    rows = rk4(robot.to_numpy(), s, u, h, xp=np)
    cols = models.rk4_columns(robot, np.array(s.T), np.ascontiguousarray(u.T), h)
    assert np.array_equal(cols.T, rows)
    ref = np.stack([ref_rk4(name, s[i], u[i], h[i]) for i in range(3)])
    np.testing.assert_allclose(cols.T[:3], ref, rtol=1e-12, atol=1e-12)
