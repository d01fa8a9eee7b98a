"""Simple intent baselines on the same windows as the model (what a rule or a constant reaches).

Each baseline sees the 16-sample window of raw o_k (eq. 5) the model sees and predicts
(v_hat, w_hat, class); free parameters are tuned on the training split (`fit_baselines`), never on
the evaluated data:

  rule_waist_velocity   class from the window mean of the waist-IMU velocity estimate v_h: S-bend
                        when |mean yaw rate| > th_w, else the dominant planar axis and its sign;
                        v_hat = |mean v_h,xy|, w_hat = mean yaw rate
  rule_force_direction  class from the window mean of the handle force: S-bend when the lateral
                        force exceeds th_ratio x the forward force while the forward force dominates
                        and exceeds th_f; else the dominant axis and its sign; v_hat = k_v |f_xy|,
                        w_hat = k_w f_y (least squares on the training split)
  waist_speed           v_hat = |mean v_h,xy| (the waist's speed as v_d), w_hat = mean yaw rate; no class
  constant              the training split's most frequent steady class, its mean v_d and w_d
"""

from __future__ import annotations

import numpy as np

from uasc_jax.envs.sensors import OBS_FIELDS
from uasc_jax.models.intent import WINDOW

_OFF = {}
_o = 0
for _name, _n in OBS_FIELDS:
    _OFF[_name] = _o
    _o += _n
F_X = _OFF["f_int"]
VH_X = _OFF["v_h"]

# class ids (MANEUVERS order)
FWD, BWD, LEFT, RIGHT, SBEND = range(5)
BASELINES = ("rule_waist_velocity", "rule_force_direction", "waist_speed", "constant")


def window_means(obs: np.ndarray, idx: np.ndarray, cols) -> np.ndarray:
    """Mean over each window (episode e, last step t) of the columns `cols`: [N, len(cols)]."""
    x = obs[:, :, cols].astype(np.float64)
    cs = np.concatenate([np.zeros_like(x[:, :1]), np.cumsum(x, axis=1)], axis=1)
    e, t = idx[:, 0], idx[:, 1]
    return (cs[e, t + 1] - cs[e, t + 1 - WINDOW]) / WINDOW


def axis_class(x, y, xp=np):
    """Dominant planar axis and sign -> forward / backward / leftward / rightward (`xp`: numpy, or
    jax.numpy inside jitted code)."""
    return xp.where(xp.abs(x) >= xp.abs(y), xp.where(x >= 0, FWD, BWD), xp.where(y >= 0, LEFT, RIGHT))


def waist_rule(vx, vy, wz, th_w):
    return np.where(np.abs(wz) > th_w, SBEND, axis_class(vx, vy))


def force_rule(fx, fy, th_ratio, th_f):
    base = axis_class(fx, fy)
    sb = (base == FWD) & (fx > th_f) & (np.abs(fy) > th_ratio * fx)
    return np.where(sb, SBEND, base)


def _features(obs, idx):
    f = window_means(obs, idx, [F_X, F_X + 1])
    v = window_means(obs, idx, [VH_X, VH_X + 1, VH_X + 2])
    return f[:, 0], f[:, 1], v[:, 0], v[:, 1], v[:, 2]


def _labels(data, idx):
    e, t = idx[:, 0], idx[:, 1]
    return data.maneuver[e, t], data.v_d[e, t], data.w_d[e, t], data.ambiguous[e, t].astype(bool)


def fit_baselines(data, stride: int = 2) -> dict:
    """Tunes every baseline's free parameters on the training split of `data` (grid search for the
    thresholds, maximising steady-sample accuracy; least squares for the force gains)."""
    idx = data.windows("train", stride)
    if len(idx) == 0:
        raise ValueError("fit_baselines: the data has no training windows")
    fx, fy, vx, vy, wz = _features(data.obs, idx)
    man, v_d, w_d, amb = _labels(data, idx)
    st = ~amb
    th_ws = np.linspace(0.02, 0.6, 59)
    acc_w = [np.mean(waist_rule(vx[st], vy[st], wz[st], th) == man[st]) for th in th_ws]
    best_w = float(th_ws[int(np.argmax(acc_w))])
    grid = [(r, f) for r in np.linspace(0.1, 1.0, 19) for f in (1.0, 3.0, 5.0, 8.0)]
    acc_f = [np.mean(force_rule(fx[st], fy[st], r, f) == man[st]) for r, f in grid]
    r_best, f_best = grid[int(np.argmax(acc_f))]
    fn = np.hypot(fx, fy)
    k_v = float(np.dot(fn, v_d) / max(np.dot(fn, fn), 1e-9))
    k_w = float(np.dot(fy, w_d) / max(np.dot(fy, fy), 1e-9))
    counts = np.bincount(man[st], minlength=5)
    return {
        "rule_waist_velocity": {"th_w": best_w},
        "rule_force_direction": {"th_ratio": float(r_best), "th_f": float(f_best), "k_v": k_v, "k_w": k_w},
        "constant": {"class": int(np.argmax(counts)), "v": float(v_d.mean()), "w": float(w_d.mean())},
    }


def evaluate_baselines(params: dict, data, split: str) -> dict:
    """{name: {acc_mu, e_v, e_omega}} of every baseline on every window (stride 1) of `split`.
    acc_mu counts steady samples (as the model's), e_v / e_omega all samples; waist_speed has no class
    (acc_mu None)."""
    missing = [k for k in BASELINES if k != "waist_speed" and k not in params]  # waist_speed has no parameters
    if missing:
        raise ValueError(f"evaluate_baselines: tuned parameters missing for {missing}")
    idx = data.windows(split, 1)
    if len(idx) == 0:
        raise ValueError(f"evaluate_baselines: no windows in split {split!r}")
    fx, fy, vx, vy, wz = _features(data.obs, idx)
    man, v_d, w_d, amb = _labels(data, idx)
    st = ~amb
    pw, pf, pc = params["rule_waist_velocity"], params["rule_force_direction"], params["constant"]
    v_waist = np.hypot(vx, vy)
    preds = {
        "rule_waist_velocity": (waist_rule(vx, vy, wz, pw["th_w"]), v_waist, wz),
        "rule_force_direction": (force_rule(fx, fy, pf["th_ratio"], pf["th_f"]), pf["k_v"] * np.hypot(fx, fy),
                                 pf["k_w"] * fy),
        "waist_speed": (None, v_waist, wz),
        "constant": (np.full(len(idx), pc["class"]), np.full(len(idx), pc["v"]), np.full(len(idx), pc["w"])),
    }
    out = {}
    for name, (cls, v, w) in preds.items():
        out[name] = {
            "acc_mu": None if cls is None else float(100 * np.mean(cls[st] == man[st])),
            "e_v": float(np.mean(np.abs(v - v_d))),
            "e_omega": float(np.mean(np.abs(w - w_d))),
        }
    return out
