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


# --- The network split at the GRU's input transforms, for the 50 Hz controller ---------------------
# Over a sliding window, every part of IntentNet that reads one sample alone -- the modality encoders
# (eqs. 7-9) and the GRU's input transforms W_i x + b_i of its three gates (eq. 10) -- gives each sample
# the same values at every tick it spends in the window. `SharedController` computes them once, when
# the sample arrives (`member_gate_inputs`), and keeps them in a ring buffer; each tick reruns only the
# recurrence over the 16 buffered inputs and the heads (`member_from_gate_inputs`). The same function as
# IntentNet's (`test_gate_input_split_equals_the_network`), a third of its multiply-adds per tick.

GATES = ("r", "z", "n")  # flax GRUCell: reset, update, candidate (kernels ir / iz / in, hr / hz / hn)


def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def member_gate_inputs(params, x, modalities=VARIANTS["full"]):
    """One member's per-sample part: normalised o_k [..., OBS_DIM] -> the GRU's input pre-activations
    [..., 3, GRU_UNITS] (gates r, z, n; eqs. 7-10), biases included."""
    feats = []
    for name in modalities:  # eqs. (7)-(9)
        lo, hi = BRANCHES[name]
        enc = params[f"phi_{name[0]}"]
        feats.append(jnp.tanh(_dense(enc["fc2"], jnp.tanh(_dense(enc["fc1"], x[..., lo:hi])))))
    f = jnp.concatenate(feats, axis=-1)
    gru = params["GRUCell_0"]
    return jnp.stack([_dense(gru[f"i{g}"], f) for g in GATES], axis=-2)


def member_from_gate_inputs(params, xi, start=0):
    """One member's recurrence and heads: gate inputs [W, 3, GRU_UNITS] (a ring buffer whose oldest
    sample is at slot `start`; 0: oldest first) -> (v_d, w_d, logits [5]); the GRU of eq. (10) from a zero
    state, flax GRUCell's arithmetic (the three recurrent kernels as one matmul, the 16 steps unrolled),
    then eqs. (11)-(13)."""
    gru = params["GRUCell_0"]
    k_h = jnp.concatenate([gru[f"h{g}"]["kernel"] for g in GATES], axis=-1)
    b_n = gru["hn"]["bias"]
    units = xi.shape[-1]

    def step(h, x):
        g = h @ k_h
        r = jax.nn.sigmoid(x[0] + g[:units])
        z = jax.nn.sigmoid(x[1] + g[units:2 * units])
        n = jnp.tanh(x[2] + r * (g[2 * units:] + b_n))
        return (1.0 - z) * n + z * h

    h, window = jnp.zeros(units, xi.dtype), xi.shape[0]
    for t in range(window):  # a ring buffer is read in place, slot by slot (no reordered copy of the window)
        h = step(h, jax.lax.dynamic_index_in_dim(xi, (start + t) % window, 0, keepdims=False))
    return _dense(params["head_v"], h)[0], _dense(params["head_w"], h)[0], _dense(params["head_mu"], h)


def ensemble_gate_inputs(params, x, modalities=VARIANTS["full"]):
    """All members: normalised o_k [OBS_DIM] -> [E, 3, GRU_UNITS]."""
    return jax.vmap(lambda p: member_gate_inputs(p, x, modalities))(params)


def ensemble_from_gate_inputs(params, xi, start=0):
    """All members: buffered gate inputs [E, W, 3, GRU_UNITS] (from slot `start` of a ring buffer
    on; 0: oldest first) -> (v [E], w [E], logits [E, 5]), the values `ensemble_apply` gives on the window
    those inputs came from."""
    return jax.vmap(lambda p, x: member_from_gate_inputs(p, x, start))(params, xi)
