"""Multimodal intent model (paper Sec. III, eqs. 7-13) and its ensemble.

Three modality encoders (two fully connected layers of 32 units each) feed a GRU with 64 hidden
units that runs over a window of 16 normalised observations at 50 Hz; linear heads give the
desired speed, yaw rate and the five-class maneuver posterior. The ablation variants of Table III
drop encoders: `force_only` (phi_f), `force_motion` (phi_f, phi_m), `full` (phi_f, phi_m, phi_c).

The ensemble (E members, parameters stacked on a leading axis) is evaluated in one vmapped call;
its spread is the prediction variance of eq. (15).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from uasc_jax.config import MANEUVERS, ConfigError
from uasc_jax.envs.sensors import BRANCHES, OBS_DIM

ENCODER_UNITS = 32  # Sec. III: two fully connected layers of 32 units per modality encoder
GRU_UNITS = 64  # Sec. III / Table I: 64 hidden units
WINDOW = 16  # Sec. III / Table I: 16-step observation window
N_CLASSES = len(MANEUVERS)
VARIANTS = {
    "full": ("force", "motion", "context"),
    "force_motion": ("force", "motion"),
    "force_only": ("force",),
}


def variant_modalities(name: str) -> tuple:
    if name not in VARIANTS:
        raise ConfigError(f"variant={name!r} is not allowed: expected one of {list(VARIANTS)}")
    return VARIANTS[name]


class Encoder(nn.Module):
    """phi_f / phi_m / phi_c (eqs. 7-9): two dense layers of ENCODER_UNITS with tanh."""

    @nn.compact
    def __call__(self, x):
        x = nn.tanh(nn.Dense(ENCODER_UNITS, name="fc1")(x))
        return nn.tanh(nn.Dense(ENCODER_UNITS, name="fc2")(x))


class IntentNet(nn.Module):
    """Window [..., W, OBS_DIM] of normalised o_k -> (v_d [...], w_d [...], logits [..., 5])."""

    modalities: tuple = VARIANTS["full"]

    @nn.compact
    def __call__(self, window):
        if window.shape[-1] != OBS_DIM:
            raise ValueError(f"IntentNet: window has {window.shape[-1]} features, expected {OBS_DIM}")
        feats = []
        for name in self.modalities:  # eqs. (7)-(9)
            lo, hi = BRANCHES[name]
            feats.append(Encoder(name=f"phi_{name[0]}")(window[..., lo:hi]))
        x = jnp.concatenate(feats, axis=-1)
        batch = x.shape[:-2]
        x = x.reshape((-1,) + x.shape[-2:])
        # the carry in the input's precision (float64 windows: train/tune.py --x64)
        h = nn.RNN(nn.GRUCell(features=GRU_UNITS, param_dtype=x.dtype), name="gru")(x)[:, -1]  # eq. (10)
        h = h.reshape(batch + (GRU_UNITS,))
        v = nn.Dense(1, name="head_v")(h)[..., 0]  # eq. (11)
        w = nn.Dense(1, name="head_w")(h)[..., 0]  # eq. (12)
        logits = nn.Dense(N_CLASSES, name="head_mu")(h)  # eq. (13), softmax applied by the caller
        return v, w, logits


def init_ensemble(net: IntentNet, rng, n_members: int):
    """Parameters of n_members independently initialised networks, stacked [E, ...]."""
    dummy = jnp.zeros((1, WINDOW, OBS_DIM))
    keys = jax.random.split(rng, n_members)
    return jax.vmap(lambda k: net.init(k, dummy)["params"])(keys)


def ensemble_apply(net: IntentNet, params, window):
    """All members in one vmapped call: (v [E, ...], w [E, ...], logits [E, ..., 5])."""
    return jax.vmap(lambda p: net.apply({"params": p}, window))(params)


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
