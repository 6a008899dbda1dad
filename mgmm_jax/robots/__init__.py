"""Robot models: parameters, pure dynamics and footprints (no host code)."""

from mgmm_jax.robots.models import (
    ROBOT_NAMES,
    Robot,
    body_corners,
    body_frames,
    circle_centers,
    derivative,
    make_robot,
    rk4,
    simulate,
)

__all__ = [
    "ROBOT_NAMES",
    "Robot",
    "body_corners",
    "body_frames",
    "circle_centers",
    "derivative",
    "make_robot",
    "rk4",
    "simulate",
]
