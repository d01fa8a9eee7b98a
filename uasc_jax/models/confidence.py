"""Intent confidence (paper eqs. 14-16).

The prediction variance of eq. (15) is taken over a deep ensemble (`uasc_jax.models.intent`)
rather than a temporal-dropout set: members trained from different initialisations and
minibatch orders disagree where the data do not determine the answer (the epistemic part),
they need no dropout at inference (deterministic, one vmapped call), and the spread does not
depend on a dropout rate that would have to be tuned on top of lambda_sigma.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ConfidenceParams:
    lambda_h: jax.Array  # eq. (16) weight of the normalised entropy
    lambda_sigma: jax.Array  # eq. (16) weight of the ensemble variance (s^2/m^2)


def confidence_params(lambda_h: float = 1.0, lambda_sigma: float = 20.0) -> ConfidenceParams:
    return ConfidenceParams(lambda_h=jnp.asarray(lambda_h), lambda_sigma=jnp.asarray(lambda_sigma))


def maneuver_entropy(mu: jax.Array) -> jax.Array:  # eq. (14)
    """H = -sum_j mu_j log mu_j over the last axis (0 log 0 = 0)."""
    return -jnp.sum(jnp.where(mu > 0, mu * jnp.log(jnp.where(mu > 0, mu, 1.0)), 0.0), axis=-1)


def ensemble_variance(v: jax.Array, w: jax.Array) -> jax.Array:  # eq. (15)
    """sigma^2 = var over members (axis 0) of [v_d, w_d], averaged over the two components."""
    return 0.5 * (jnp.var(v, axis=0) + jnp.var(w, axis=0))


def confidence(p: ConfidenceParams, mu: jax.Array, sigma2: jax.Array) -> jax.Array:  # eq. (16)
    """gamma = clip(1 - lambda_H H / log M - lambda_sigma sigma^2, 0, 1)."""
    m = mu.shape[-1]
    return jnp.clip(1.0 - p.lambda_h * maneuver_entropy(mu) / math.log(m) - p.lambda_sigma * sigma2, 0.0, 1.0)


def ensemble_intent(p: ConfidenceParams, v, w, logits):
    """Ensemble outputs (v, w [E, ...], logits [E, ..., M]) -> (v_d, w_d, mu, gamma) [...]: the
    member mean of speed, yaw rate and posterior, and the confidence of eqs. (14)-(16)."""
    mu = jnp.mean(jax.nn.softmax(logits, axis=-1), axis=0)
    gamma = confidence(p, mu, ensemble_variance(v, w))
    return jnp.mean(v, 0), jnp.mean(w, 0), mu, gamma
