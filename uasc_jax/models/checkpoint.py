"""Saving and loading trained intent models: orbax parameters + config + normalisation statistics.

A model directory holds
  params/        orbax checkpoint of the ensemble parameters [E, ...]
  model.json     variant, members, training config, normalisation mean/std, recorded metrics
Shipped defaults live in `uasc_jax/models/defaults/<variant>/`.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from uasc_jax.envs.sensors import OBS_DIM, NormStats, normalize
from uasc_jax.models.confidence import ConfidenceParams, confidence_params, ensemble_intent
from uasc_jax.models.intent import WINDOW, IntentNet, ensemble_apply, init_ensemble, variant_modalities

DEFAULTS_DIR = os.path.join(os.path.dirname(__file__), "defaults")
MODEL_JSON = "model.json"


class CheckpointError(ValueError):
    """A model directory is missing, incomplete or corrupt. The message names the path."""


@dataclasses.dataclass
class IntentModel:
    """A trained ensemble with its normalisation, ready to evaluate windows of raw o_k."""

    variant: str
    params: dict  # stacked [E, ...]
    norm: NormStats
    info: dict  # model.json contents (config, metrics)

    @property
    def net(self) -> IntentNet:
        return IntentNet(modalities=variant_modalities(self.variant))

    @property
    def members(self) -> int:
        return int(jax.tree_util.tree_leaves(self.params)[0].shape[0])

    def raw_outputs(self, windows):
        """windows [..., W, OBS_DIM] raw -> (v, w, logits) per member [E, ...]."""
        return ensemble_apply(self.net, self.params, normalize(self.norm, windows))

    def predict(self, windows, conf: ConfidenceParams | None = None):
        """windows [..., W, OBS_DIM] raw o_k -> (v_d, w_d, mu [..., 5], gamma) (eqs. 11-16)."""
        windows = jnp.asarray(windows)
        if windows.shape[-2:] != (WINDOW, OBS_DIM):
            raise ValueError(f"predict: windows have shape {windows.shape}, expected [..., {WINDOW}, {OBS_DIM}]")
        if not bool(jnp.all(jnp.isfinite(windows))):
            raise ValueError("predict: windows contain NaN or inf (sensor dropout?)")
        conf = confidence_params() if conf is None else conf
        return ensemble_intent(conf, *self.raw_outputs(windows))


def _abs(path: str) -> str:
    return os.path.abspath(path)


def save_model(path: str, model: IntentModel) -> None:
    """Writes params (orbax) and model.json; model.json last, so a complete file means a complete
    directory."""
    os.makedirs(path, exist_ok=True)
    pdir = os.path.join(_abs(path), "params")
    ck = ocp.StandardCheckpointer()
    ck.save(pdir, jax.tree_util.tree_map(np.asarray, model.params), force=True)
    ck.wait_until_finished()
    info = dict(model.info)
    info.update(variant=model.variant, members=model.members,
                norm={"mean": np.asarray(model.norm.mean).tolist(), "std": np.asarray(model.norm.std).tolist()})
    tmp = os.path.join(path, MODEL_JSON + ".tmp")
    with open(tmp, "w") as f:
        json.dump(info, f, indent=1)
    os.replace(tmp, os.path.join(path, MODEL_JSON))


def load_model(path: str) -> IntentModel:
    """Loads a model directory; raises CheckpointError naming what is wrong."""
    jpath = os.path.join(path, MODEL_JSON)
    if not os.path.isfile(jpath):
        raise CheckpointError(f"checkpoint {path!r}: no {MODEL_JSON} (not a model directory, or incomplete)")
    try:
        with open(jpath) as f:
            info = json.load(f)
        variant = info["variant"]
        members = int(info["members"])
        norm = NormStats(mean=jnp.asarray(info["norm"]["mean"], jnp.float32),
                         std=jnp.asarray(info["norm"]["std"], jnp.float32))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path!r}: {MODEL_JSON} is malformed ({e})") from None
    if norm.mean.shape != (OBS_DIM,) or norm.std.shape != (OBS_DIM,) or not bool(jnp.all(norm.std > 0)):
        raise CheckpointError(f"checkpoint {path!r}: normalisation statistics must be [{OBS_DIM}] with std > 0")
    net = IntentNet(modalities=variant_modalities(variant))
    # the restore target's structure only (traced, not run: running flax's init costs seconds)
    shapes = jax.eval_shape(lambda: init_ensemble(net, jax.random.PRNGKey(0), members))
    target = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    try:
        params = ocp.StandardCheckpointer().restore(os.path.join(_abs(path), "params"), target)
    except Exception as e:  # orbax raises several types for missing/corrupt/mismatched files
        raise CheckpointError(f"checkpoint {path!r}: parameters cannot be restored ({type(e).__name__}: {e})") from None
    for leaf in jax.tree_util.tree_leaves(params):
        if not np.all(np.isfinite(np.asarray(leaf))):
            raise CheckpointError(f"checkpoint {path!r}: parameters contain NaN or inf")
    params = jax.tree_util.tree_map(jnp.asarray, params)
    return IntentModel(variant=variant, params=params, norm=norm, info=info)


def default_model_dir(variant: str) -> str:
    variant_modalities(variant)
    return os.path.join(DEFAULTS_DIR, variant)


def load_default(variant: str = "full") -> IntentModel:
    return load_model(default_model_dir(variant))
