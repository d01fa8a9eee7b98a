"""Numerics shared by the differentiable pieces."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def real():
    """The floating dtype that new values take: float32, or float64 under jax_enable_x64 (the
    tuning's float64 gradient check). Traced code casts to this, never to a literal float32, so that a
    float64 rollout has no float32 rounding inside (scripts/x64_leaks.py lists what is left)."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def safe_norm(x, axis=-1, keepdims: bool = False, eps: float = 1e-12):
    """Euclidean norm with a finite gradient at 0 (jnp.linalg.norm's is NaN there, and a NaN
    cotangent poisons a whole reverse-mode rollout even where it is multiplied by zero)."""
    return jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=keepdims) + eps)


def to_heading(xy, yaw):
    """World-frame planar vectors [..., 2] in the heading frame of yaw (x forward, y left)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


def from_heading(xy, yaw):
    """Heading-frame planar vectors [..., 2] in the world frame (the inverse of `to_heading`)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def blend(a, b, level):
    """a at level 0, b at level 1, linear between (the load- and push-dependent gains)."""
    return a + level * (b - a)
