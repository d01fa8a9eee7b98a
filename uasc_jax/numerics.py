"""Numerics shared by the differentiable pieces."""

from __future__ import annotations

import jax.numpy as jnp


def safe_norm(x, axis=-1, keepdims: bool = False, eps: float = 1e-12):
    """Euclidean norm with a finite gradient at 0 (jnp.linalg.norm's is NaN there, and a NaN
    cotangent poisons a whole reverse-mode rollout even where it is multiplied by zero)."""
    return jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=keepdims) + eps)
