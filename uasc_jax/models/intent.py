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


def embed_in_full(params, variant: str):
    """Ensemble parameters of `variant` -> the same networks in the `full` structure, exactly: the
    absent encoders get zero weights (their features are tanh(0) = 0) and the GRU's input kernels
    (eq. 10) get zero rows for those features, so every gate sees the variant's own pre-activations.
    One compiled rollout then runs every Table III variant beside the full model (one batch, one
    compilation; `evaluation.protocol.run_configs`)."""
    mods = variant_modalities(variant)
    full = VARIANTS["full"]
    if mods == full:
        return params
    out = {k: v for k, v in params.items() if k != "GRUCell_0"}
    some = params[f"phi_{mods[0][0]}"]
    lead = some["fc1"]["kernel"].shape[:-2]  # the ensemble axis [E]
    for name in full:
        if name not in mods:
            lo, hi = BRANCHES[name]
            out[f"phi_{name[0]}"] = {
                "fc1": {"kernel": jnp.zeros(lead + (hi - lo, ENCODER_UNITS), some["fc1"]["kernel"].dtype),
                        "bias": jnp.zeros(lead + (ENCODER_UNITS,), some["fc1"]["bias"].dtype)},
                "fc2": jax.tree_util.tree_map(jnp.zeros_like, some["fc2"])}
    gru = dict(params["GRUCell_0"])
    for gate in ("ir", "iz", "in"):
        k = gru[gate]["kernel"]  # [E, 32 * len(mods), GRU_UNITS], rows in `mods` order
        rows = []
        for name in full:
            if name in mods:
                i = mods.index(name)
                rows.append(k[..., i * ENCODER_UNITS:(i + 1) * ENCODER_UNITS, :])
            else:
                rows.append(jnp.zeros(k.shape[:-2] + (ENCODER_UNITS, k.shape[-1]), k.dtype))
        gru[gate] = dict(gru[gate], kernel=jnp.concatenate(rows, axis=-2))
    out["GRUCell_0"] = gru
    return out
