"""Planar support-polygon geometry shared by the foothold cost (eq. 37) and the stability margin."""

from __future__ import annotations

import jax.numpy as jnp

# feet order FL, FR, RL, RR -> CCW polygon FL, RL, RR, FR
CCW = jnp.array([0, 2, 3, 1])


def polygon_margin(poly_xy, point_xy):
    """Signed distance (m) of a point to the boundary of a convex CCW polygon [N, 2] (> 0 inside)."""
    a = poly_xy
    b = jnp.roll(poly_xy, -1, axis=0)
    e = b - a
    n = jnp.stack([-e[:, 1], e[:, 0]], -1) / (jnp.linalg.norm(e, axis=-1, keepdims=True) + 1e-9)
    return jnp.min(jnp.sum((point_xy - a) * n, -1))
