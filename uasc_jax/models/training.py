"""Training and evaluation of the intent ensemble (L1 on v_d, w_d + cross-entropy on mu).

All ensemble members train at once: one jitted epoch is a `lax.scan` over minibatches of a
`vmap` over members, each member with its own initialisation and minibatch order. Windows are
cut from the episode tensor inside the jitted step (no materialised [N, 16, 26] copy).
Ambiguous (transition / hesitation / conflict) samples are kept: their maneuver target is the
labelled class mixed with the uniform distribution (`TrainConfig.ambiguous_smoothing`), so the
model learns to be uncertain there instead of being forced into one class (paper Sec. III).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct

from uasc_jax.config import ConfigError
from uasc_jax.envs.sensors import NormStats, compute_norm_stats, normalize, turn_body
from uasc_jax.models.confidence import ConfidenceParams, confidence_params, ensemble_intent
from uasc_jax.models.intent import (
    N_CLASSES,
    WINDOW,
    IntentNet,
    ensemble_apply,
    init_ensemble,
    variant_modalities,
)

if TYPE_CHECKING:  # annotations only: the data container lives with its generator, an application module
    from uasc_jax.intent_data import IntentData

EVAL_CHUNK = 4096


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    variant: str = "full"
    members: int = 5  # ensemble size for eq. (15)
    epochs: int = 20
    batch: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-4
    ambiguous_smoothing: float = 0.5
    w_ce: float = 1.0  # weight of the cross-entropy term
    # heading-offset augmentation: with probability heading_aug_p a training window is re-read with the
    # robot's body turned by a uniform angle in +-heading_aug_deg (`sensors.turn_body`, one angle per
    # window), labels unchanged: a forward-walking person is still walking forward when the robot's
    # yaw is off their heading, as it is in the closed loop's obstacle detours (docs/human_and_world.md)
    heading_aug_deg: float = 0.0
    heading_aug_p: float = 0.5
    seed: int = 0

    def __post_init__(self):
        variant_modalities(self.variant)
        for f in ("members", "epochs", "batch"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"train.{f}={v!r} is not allowed: expected a positive integer")
        if not 0 <= self.ambiguous_smoothing <= 1:
            raise ConfigError(f"train.ambiguous_smoothing={self.ambiguous_smoothing!r} is not allowed: expected [0, 1]")
        if not self.lr > 0:
            raise ConfigError(f"train.lr={self.lr!r} is not allowed: expected > 0")
        if not 0 <= self.heading_aug_deg <= 90:
            raise ConfigError(f"train.heading_aug_deg={self.heading_aug_deg!r} is not allowed: expected [0, 90]")
        if not 0 <= self.heading_aug_p <= 1:
            raise ConfigError(f"train.heading_aug_p={self.heading_aug_p!r} is not allowed: expected [0, 1]")


@struct.dataclass
class DeviceData:
    """Normalised episodes on the device plus the per-step labels."""

    obs: jax.Array  # [E, T, OBS_DIM] normalised
    v_d: jax.Array
    w_d: jax.Array
    ambiguous: jax.Array
    maneuver: jax.Array  # [E, T] class id per sample


def to_device(data: IntentData, norm: NormStats) -> DeviceData:
    obs = np.where(data.valid[..., None], data.obs, 0.0)
    return DeviceData(obs=normalize(norm, jnp.asarray(obs)), v_d=jnp.asarray(data.v_d),
                      w_d=jnp.asarray(data.w_d), ambiguous=jnp.asarray(data.ambiguous),
                      maneuver=jnp.asarray(data.maneuver))


def train_norm_stats(data: IntentData) -> NormStats:
    """Normalisation from the training split's valid samples only."""
    sel = (data.split == 0)[:, None] & data.valid
    return compute_norm_stats(jnp.asarray(data.obs[sel]))


def gather(dd: DeviceData, idx: jax.Array):
    """idx [N, 2] (episode, last step) -> windows [N, W, D], labels."""

    def one(e, t):
        return jax.lax.dynamic_slice(dd.obs[e], (t - WINDOW + 1, 0), (WINDOW, dd.obs.shape[-1]))

    e, t = idx[:, 0], idx[:, 1]
    return (jax.vmap(one)(e, t), dd.v_d[e, t], dd.w_d[e, t], dd.maneuver[e, t], dd.ambiguous[e, t])


def turn_windows(norm: NormStats, x: jax.Array, key, max_deg: float, p: float) -> jax.Array:
    """Heading-offset augmentation of normalised windows x [N, W, OBS_DIM]: each window, with
    probability p, re-read with the robot's body turned by one uniform angle in +-max_deg
    (`sensors.turn_body` on the raw readings, then normalised again). Zero-padded (invalid) samples
    stay zero in raw units."""
    k1, k2 = jax.random.split(key)
    n = x.shape[0]
    theta = jnp.radians(max_deg) * jax.random.uniform(k1, (n,), minval=-1.0, maxval=1.0)
    theta = jnp.where(jax.random.uniform(k2, (n,)) < p, theta, 0.0)
    raw = x * norm.std + norm.mean
    keep = jnp.all(jnp.abs(raw) < 1e-4, axis=-1, keepdims=True)  # to_device zeroes invalid samples
    keep = keep | (theta == 0)[:, None, None]  # unturned windows exactly as they were
    return jnp.where(keep, x, normalize(norm, turn_body(raw, theta[:, None])))


def soft_targets(maneuver, ambiguous, smoothing: float):
    onehot = jax.nn.one_hot(maneuver, N_CLASSES)
    s = jnp.where(ambiguous, smoothing, 0.0)[:, None]
    return (1 - s) * onehot + s / N_CLASSES


def loss_terms(net: IntentNet, params, x, v_d, w_d, target):
    """Per-member loss terms: L1 on v_d and w_d, cross-entropy on mu."""
    v, w, logits = net.apply({"params": params}, x)
    l_v = jnp.mean(jnp.abs(v - v_d))
    l_w = jnp.mean(jnp.abs(w - w_d))
    ce = jnp.mean(optax.softmax_cross_entropy(logits, target))
    return l_v, l_w, ce


class Trainer:
    """Compiled epoch and evaluation functions for one (config, data) pair."""

    def __init__(self, cfg: TrainConfig, dd: DeviceData, n_train: int, norm: NormStats | None = None):
        if cfg.heading_aug_deg > 0 and norm is None:
            raise ValueError("Trainer: heading augmentation needs the normalisation statistics (norm)")
        self.cfg = cfg
        self.norm = norm
        self.net = IntentNet(modalities=variant_modalities(cfg.variant))
        self.dd = dd
        self.steps = max(1, n_train // cfg.batch)
        sched = optax.cosine_decay_schedule(cfg.lr, cfg.epochs * self.steps, alpha=0.05)
        self.opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=cfg.weight_decay))
        self._epoch = jax.jit(self._epoch_fn, donate_argnums=(0, 1))

    def init(self):
        params = init_ensemble(self.net, jax.random.PRNGKey(self.cfg.seed), self.cfg.members)
        return params, jax.vmap(self.opt.init)(params)

    def _member_loss(self, params, dd, idx, key):
        x, v_d, w_d, man, amb = gather(dd, idx)
        if self.cfg.heading_aug_deg > 0:
            x = turn_windows(self.norm, x, key, self.cfg.heading_aug_deg, self.cfg.heading_aug_p)
        tgt = soft_targets(man, amb, self.cfg.ambiguous_smoothing)
        l_v, l_w, ce = loss_terms(self.net, params, x, v_d, w_d, tgt)
        return l_v + l_w + self.cfg.w_ce * ce, jnp.stack([l_v, l_w, ce])

    def _epoch_fn(self, params, opt_state, dd, train_idx, key):
        E, B, S = self.cfg.members, self.cfg.batch, self.steps
        keys = jax.random.split(key, E)
        perms = jax.vmap(lambda k: jax.random.permutation(k, train_idx.shape[0])[: S * B])(keys)
        batches = train_idx[perms].reshape(E, S, B, 2).transpose(1, 0, 2, 3)  # [S, E, B, 2]
        aug_keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1), S))(keys).transpose(1, 0, 2)

        def member_step(p, o, idx, k):
            (_, terms), g = jax.value_and_grad(self._member_loss, has_aux=True)(p, dd, idx, k)
            upd, o = self.opt.update(g, o, p)
            return optax.apply_updates(p, upd), o, terms

        def step(carry, xs):
            p, o = carry
            idx, k = xs
            p, o, terms = jax.vmap(member_step)(p, o, idx, k)
            return (p, o), terms

        (params, opt_state), terms = jax.lax.scan(step, (params, opt_state), (batches, aug_keys))
        return params, opt_state, terms.mean(axis=(0, 1))  # [3] mean l_v, l_w, ce

    def epoch(self, params, opt_state, train_idx, key):
        return self._epoch(params, opt_state, self.dd, jnp.asarray(train_idx), key)

    def predict(self, params, idx: np.ndarray, conf: ConfidenceParams | None = None) -> dict:
        return predict_windows(self.net, params, self.dd, idx, conf)


@functools.partial(jax.jit, static_argnums=0)
def _eval_chunk(modalities: tuple, params, dd: DeviceData, idx, conf: ConfidenceParams):
    x, v_d, w_d, man, amb = gather(dd, idx)
    v, w, logits = ensemble_apply(IntentNet(modalities=modalities), params, x)
    v_m, w_m, mu, gamma = ensemble_intent(conf, v, w, logits)
    return {"v": v_m, "w": w_m, "mu": mu, "gamma": gamma, "v_d": v_d, "w_d": w_d, "maneuver": man,
            "ambiguous": amb}


def predict_windows(net: IntentNet, params, dd: DeviceData, idx: np.ndarray, conf: ConfidenceParams | None = None):
    """Ensemble predictions and labels for windows idx [N, 2] (fixed-size chunks: one compile)."""
    conf = confidence_params() if conf is None else conf
    if len(idx) == 0:
        raise ValueError("predict_windows: no windows to evaluate")
    outs = []
    for s in range(0, len(idx), EVAL_CHUNK):
        chunk = idx[s:s + EVAL_CHUNK]
        pad = EVAL_CHUNK - len(chunk)
        chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, 0)]) if pad else chunk
        out = jax.tree_util.tree_map(np.asarray, _eval_chunk(tuple(net.modalities), params, dd, jnp.asarray(chunk), conf))
        outs.append({k: v[: EVAL_CHUNK - pad] for k, v in out.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def evaluate_model(model, data: IntentData, split: str = "test", conf: ConfidenceParams | None = None) -> dict:
    """intent.json metrics of an IntentModel on every window (stride 1) of a split of `data`."""
    idx = data.windows(split, stride=1)
    dd = to_device(data, model.norm)
    return intent_metrics(predict_windows(model.net, model.params, dd, idx, conf))


def heldout_report(model, data: IntentData, conf: ConfidenceParams | None = None) -> dict:
    """intent.json: the model's metrics on the held-out operators (split "test"), `baselines` (the
    rules and the constant of `models.baselines`, tuned on the training split: their parameters come
    from the model's info), and `ood` (the same on the out-of-distribution operators, when present)."""
    from uasc_jax.config import SPLITS
    from uasc_jax.models.baselines import evaluate_baselines

    bp = model.info.get("baselines_params")
    if bp is None:
        raise ValueError("heldout_report: the model's info has no baselines_params (tuned on its training split)")
    out = evaluate_model(model, data, "test", conf)
    out["baselines"] = evaluate_baselines(bp, data, "test")
    if np.any(data.split == SPLITS.index("ood")):
        ood = evaluate_model(model, data, "ood", conf)
        ood["baselines"] = evaluate_baselines(bp, data, "ood")
        ood["groups"] = ood_group_metrics(model, data, conf)
        out["ood"] = ood
    return out


def ood_group_metrics(model, data: IntentData, conf: ConfidenceParams | None = None) -> dict:
    """{group: {acc_mu, e_v, e_omega, operators}} of the model on each OOD group (population.OOD_GROUPS)."""
    from uasc_jax.config import SPLITS
    from uasc_jax.envs.population import ood_group_of

    groups = {}
    ood = data.split == SPLITS.index("ood")
    for op in np.unique(data.operator[ood]):
        groups.setdefault(ood_group_of(int(op)), []).append(int(op))
    out = {}
    for g, ops in groups.items():
        sub = data.subset(ood & np.isin(data.operator, ops))
        m = evaluate_model(model, sub, "ood", conf)
        out[g] = {"acc_mu": m["acc_mu"], "e_v": m["e_v"], "e_omega": m["e_omega"], "operators": ops}
    return out


def intent_metrics(pred: dict) -> dict:
    """The intent.json metrics from ensemble predictions (see eval/intent.py for definitions)."""
    amb = pred["ambiguous"].astype(bool)
    steady = ~amb
    cls = pred["mu"].argmax(-1)
    correct = cls == pred["maneuver"]
    conf = np.zeros((N_CLASSES, N_CLASSES), dtype=int)
    np.add.at(conf, (pred["maneuver"][steady], cls[steady]), 1)
    g = pred["gamma"][steady]
    order = np.argsort(-g, kind="stable")
    half = len(order) // 2
    c_s = correct[steady]
    return {
        "acc_mu": float(100 * c_s.mean()),
        "e_v": float(np.abs(pred["v"] - pred["v_d"]).mean()),
        "e_omega": float(np.abs(pred["w"] - pred["w_d"]).mean()),
        "confusion": conf.tolist(),
        "gamma_ambiguous_mean": float(pred["gamma"][amb].mean()) if amb.any() else float("nan"),
        "gamma_steady_mean": float(g.mean()),
        "acc_confident_half": float(100 * c_s[order[:half]].mean()),
        "acc_unconfident_half": float(100 * c_s[order[half:]].mean()),
        "n_samples": int(len(cls)),
        "n_steady": int(steady.sum()),
        "n_ambiguous": int(amb.sum()),
    }


def selection_score(pred: dict) -> float:
    """Validation score for model selection (lower is better): L1 errors + steady-sample error rate."""
    steady = ~pred["ambiguous"].astype(bool)
    err = (pred["mu"].argmax(-1) != pred["maneuver"])[steady].mean()
    return float(np.abs(pred["v"] - pred["v_d"]).mean() + np.abs(pred["w"] - pred["w_d"]).mean() + err)


# ---- the training run ------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    params: dict  # best (validation-selected) ensemble parameters
    norm: NormStats
    best_epoch: int
    history: list  # per-epoch dicts
    trainer: Trainer


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


class StaleCheckpointError(ValueError):
    """A checkpoint directory holds a run on other data or other training settings: resuming it would
    return that run's model as this one's."""


RESUME_KEY_FILE = "resume_key.json"


def resume_key(data: IntentData, cfg: TrainConfig, stride: int) -> str:
    """What a resumed run must share with the run that wrote its checkpoint: the training settings, the
    window stride and the episodes themselves (every array of `data`, hashed)."""
    h = hashlib.sha256(json.dumps({"cfg": dataclasses.asdict(cfg), "stride": int(stride)}, sort_keys=True).encode())
    for f in dataclasses.fields(data):
        v = getattr(data, f.name)
        if isinstance(v, np.ndarray):
            h.update(f.name.encode())
            h.update(str((v.shape, v.dtype.str)).encode())
            h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()[:16]


def fit(data: IntentData, cfg: TrainConfig, stride: int = 2, ckpt_dir: str | None = None, log=None,
        progress=None) -> FitResult:
    """Trains the ensemble with validation-based model selection.

    Args:
      data: episodes with a train/val split (test episodes are ignored here).
      stride: window stride of the training samples (validation uses the same).
      ckpt_dir: if given, an orbax CheckpointManager directory; an existing one is resumed when it was
        written on the same data and settings (`resume_key`), else StaleCheckpointError.
      log: optional callable(epoch, {name: scalar}) for TensorBoard-style logging.
      progress: optional callable(epoch, n_epochs, record) after every epoch.
    """
    norm = train_norm_stats(data)
    dd = to_device(data, norm)
    train_idx = data.windows("train", stride)
    val_idx = data.windows("val", stride)
    if len(train_idx) < cfg.batch or len(val_idx) == 0:
        raise ValueError(f"fit: {len(train_idx)} training / {len(val_idx)} validation windows; need at least "
                         f"batch={cfg.batch} training windows and some validation windows")
    tr = Trainer(cfg, dd, len(train_idx), norm)
    params, opt_state = tr.init()
    best = _leaves(params)
    best_score, best_epoch, start, history = np.inf, -1, 0, []
    treedef_p = jax.tree_util.tree_structure(params)
    mngr = None
    if ckpt_dir is not None:
        rkey = resume_key(data, cfg, stride)
        key_path = os.path.join(os.path.abspath(ckpt_dir), RESUME_KEY_FILE)
        mngr = ocp.CheckpointManager(os.path.abspath(ckpt_dir), options=ocp.CheckpointManagerOptions(max_to_keep=2))
        if mngr.latest_step() is not None:
            try:
                with open(key_path) as f:
                    old_key = json.load(f)["resume_key"]
            except (OSError, ValueError, KeyError, TypeError):
                old_key = None
            if old_key != rkey:
                raise StaleCheckpointError(
                    f"checkpoint directory {ckpt_dir!r} holds a run on other data or training settings "
                    f"(its resume key {old_key!r}, this run's {rkey!r}): remove it or train into another directory")
            target = _ckpt_state(params, opt_state, best, 0.0, 0, [], cfg.epochs)
            try:
                st = mngr.restore(mngr.latest_step(), args=ocp.args.StandardRestore(target))
            except Exception as e:
                raise ValueError(f"checkpoint directory {ckpt_dir!r} cannot be resumed ({type(e).__name__}: {e})") from None
            params = jax.tree_util.tree_unflatten(treedef_p, [jnp.asarray(x) for x in st["params"]])
            opt_state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(opt_state),
                                                     [jnp.asarray(x) for x in st["opt"]])
            best = [np.asarray(x) for x in st["best"]]
            best_score, start = float(st["best_score"]), int(st["epoch"])
            best_epoch = int(st["best_epoch"])
            rows = np.asarray(st["history"])[:start].tolist()
            history = [dict(zip(_HIST_KEYS, row), epoch=int(row[0])) for row in rows]
        else:
            os.makedirs(os.path.dirname(key_path), exist_ok=True)
            with open(key_path, "w") as f:
                json.dump({"resume_key": rkey}, f)
    for ep in range(start, cfg.epochs):
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), ep)
        params, opt_state, terms = tr.epoch(params, opt_state, train_idx, key)
        terms = np.asarray(terms)
        pred = tr.predict(params, val_idx)
        score = selection_score(pred)
        m = intent_metrics(pred)
        if score < best_score:
            best_score, best_epoch, best = score, ep, _leaves(params)
        rec = {"epoch": ep, "train_l_v": float(terms[0]), "train_l_w": float(terms[1]), "train_ce": float(terms[2]),
               "val_score": score, "val_acc_mu": m["acc_mu"], "val_e_v": m["e_v"], "val_e_omega": m["e_omega"]}
        history.append(rec)
        if not np.isfinite(terms).all():
            raise FloatingPointError(f"fit: training loss became non-finite at epoch {ep}: {terms}")
        if log is not None:
            log(ep, rec)
        if mngr is not None:
            mngr.save(ep + 1, args=ocp.args.StandardSave(
                _ckpt_state(params, opt_state, best, best_score, ep + 1, history, cfg.epochs, best_epoch)))
        if progress is not None:
            progress(ep + 1, cfg.epochs, rec)
    if mngr is not None:
        mngr.wait_until_finished()
    best_params = jax.tree_util.tree_unflatten(treedef_p, [jnp.asarray(x) for x in best])
    return FitResult(params=best_params, norm=norm, best_epoch=best_epoch, history=history, trainer=tr)


_HIST_KEYS = ("epoch", "train_l_v", "train_l_w", "train_ce", "val_score", "val_acc_mu", "val_e_v", "val_e_omega")


def _ckpt_state(params, opt_state, best, best_score, epoch, history, n_epochs, best_epoch=-1):
    hist = np.full((n_epochs, len(_HIST_KEYS)), np.nan)
    for i, r in enumerate(history):
        hist[i] = [r[k] for k in _HIST_KEYS]
    return {"params": _leaves(params), "opt": _leaves(opt_state), "best": list(best),
            "best_score": np.asarray(best_score, np.float64), "epoch": np.asarray(epoch, np.int64),
            "best_epoch": np.asarray(best_epoch, np.int64), "history": hist}

