"""The paper's evaluation metrics (Sec. VI-D), per trial in JAX from the 50 Hz records, their
aggregation (mean +- std over trials, rates over trials) and the Wilcoxon signed-rank test.

Every metric is judged over the trial's *walk*: from the end of the standing start (STAND_S) to
completion (the first sample in the end region) or the time limit. Units in METRIC_UNITS.

  e_v      (m/s)   mean |v_hat - v_d| of the method's own desired-speed estimate against the label
                   (Ours, UASC-w/o-TFA, MSC-w/o-UA: the intent ensemble; FOG and FASC: the speed of
                   their force mapping), over unambiguous samples (labels: `operator.labels`)
  e_omega  (rad/s) mean |w_hat - w_d| likewise
  acc_mu   (%)     share of unambiguous samples whose estimated maneuver (argmax mu; FOG and FASC:
                   the force's dominant axis) is the label
  e_rel    (m)     mean distance between the base and where the person means it to be (`ref`)
  f_avg    (N)     mean magnitude of the handle force (F/T, 8 Hz low-pass)
  f_peak   (N)     its maximum
  j_cmd    (m/s^2) RMS rate of change of the planar velocity command at 50 Hz (the paper's "command
                   jerk" in m/s^2: the command's smoothness)
  m_stab   (cm)    mean support margin d_stab on the polygon of the feet in contact
  r_slip   (%)     slipped support phases / support phases, pooled over the method's trials
  r_succ   (%)     successful trials / trials (`outcome.outcomes`: the paper's failure rules)
  t_complete (s)   mean completion time over the successful trials (from the trial's start)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from uasc_jax.evaluation import outcome
from uasc_jax.evaluation.scenarios import STAND_S

METRICS = ("e_v", "e_omega", "acc_mu", "e_rel", "f_avg", "f_peak", "j_cmd", "m_stab", "r_slip", "r_succ", "t_complete")
METRIC_UNITS = {"e_v": "m/s", "e_omega": "rad/s", "acc_mu": "%", "e_rel": "m", "f_avg": "N", "f_peak": "N",
                "j_cmd": "m/s^2", "m_stab": "cm", "r_slip": "%", "r_succ": "%", "t_complete": "s"}
RATES = ("r_slip", "r_succ")  # reported as rates over trials (no std)
LOWER_IS_BETTER = {"e_v", "e_omega", "e_rel", "f_avg", "f_peak", "j_cmd", "r_slip", "t_complete"}

# Paper Table II (hardware, 150 trials per method): mean, std (rates: value, None)
PAPER_TABLE2 = {
    "FOG": dict(e_v=(0.184, 0.041), e_omega=(0.217, 0.052), acc_mu=(79.3, 4.7), e_rel=(0.198, 0.055),
                f_avg=(11.6, 2.5), f_peak=(34.8, 6.1), j_cmd=(0.312, 0.071), m_stab=(3.8, 1.0), r_slip=(12.6, None),
                r_succ=(76.7, None)),
    "FASC": dict(e_v=(0.143, 0.035), e_omega=(0.181, 0.046), acc_mu=(82.1, 4.1), e_rel=(0.163, 0.048),
                 f_avg=(10.1, 2.1), f_peak=(28.9, 5.4), j_cmd=(0.241, 0.060), m_stab=(4.6, 1.1), r_slip=(9.8, None),
                 r_succ=(83.3, None)),
    "MSC-w/o-UA": dict(e_v=(0.103, 0.028), e_omega=(0.124, 0.035), acc_mu=(90.8, 3.2), e_rel=(0.129, 0.037),
                       f_avg=(8.4, 1.8), f_peak=(24.1, 4.2), j_cmd=(0.186, 0.045), m_stab=(5.2, 1.0),
                       r_slip=(7.1, None), r_succ=(90.0, None)),
    "UASC-w/o-TFA": dict(e_v=(0.094, 0.023), e_omega=(0.115, 0.030), acc_mu=(91.5, 2.8), e_rel=(0.116, 0.034),
                         f_avg=(8.0, 1.6), f_peak=(22.7, 3.9), j_cmd=(0.179, 0.043), m_stab=(4.8, 0.9),
                         r_slip=(8.4, None), r_succ=(86.7, None)),
    "Ours": dict(e_v=(0.066, 0.018), e_omega=(0.081, 0.023), acc_mu=(95.6, 2.1), e_rel=(0.086, 0.025),
                 f_avg=(6.7, 1.4), f_peak=(17.9, 3.1), j_cmd=(0.121, 0.032), m_stab=(6.7, 1.2), r_slip=(4.3, None),
                 r_succ=(96.7, None)),
}
# Paper Table III: acc_mu, success, peak force, slip
TABLE3_METRICS = ("acc_mu", "r_succ", "f_peak", "r_slip")
PAPER_TABLE3 = {
    "force_only": dict(acc_mu=79.3, r_succ=76.7, f_peak=34.8, r_slip=12.6),
    "force_motion": dict(acc_mu=86.5, r_succ=84.4, f_peak=28.6, r_slip=9.7),
    "force_motion_context": dict(acc_mu=90.8, r_succ=90.0, f_peak=24.1, r_slip=7.1),
    "uncertainty_adaptation": dict(acc_mu=93.1, r_succ=93.3, f_peak=20.8, r_slip=6.0),
    "full": dict(acc_mu=95.6, r_succ=96.7, f_peak=17.9, r_slip=4.3),
}


def _mean(x, mask):
    m = mask.astype(x.dtype)
    return jnp.sum(x * m, -1) / jnp.maximum(jnp.sum(m, -1), 1.0)


def walk_mask(n_samples: int, t_complete, time_limits, control_hz: int = 50):
    """[B, T] samples of the walk: after the standing start, up to completion or the time limit."""
    t = (jnp.arange(n_samples) + 1.0) / control_hz
    end = jnp.where(jnp.isfinite(t_complete), t_complete, jnp.asarray(time_limits))
    return (t[None, :] > STAND_S) & (t[None, :] <= end[:, None])


def trial_metrics(rec, crec, walk, control_hz: int = 50) -> dict:
    """Per-trial metrics [B] (jnp) from records [B, T, ...] over the walk mask [B, T]: every entry of
    METRICS except the pooled rates, plus `slip_phases`, `support_phases` (counts over the walk)."""
    lab = rec.label
    clear = walk & ~lab.ambiguous
    mu_hat = jnp.argmax(crec["mu"], -1)
    f = jnp.linalg.norm(rec.ft[..., :3], axis=-1)
    u = crec["u"][..., :2]
    du = jnp.linalg.norm(jnp.diff(u, axis=1), axis=-1) * control_hz
    jerk_mask = walk[:, 1:] & walk[:, :-1]
    # phases counted over the walk: the cumulative counters at its last sample minus at its start
    last = jnp.maximum(jnp.sum(walk, -1) + jnp.argmax(walk, -1) - 1, 0)
    first = jnp.argmax(walk, -1)
    take = lambda x, i: jnp.take_along_axis(x, i[:, None], 1)[:, 0]  # noqa: E731
    slips = take(crec["slip_phases"], last) - take(crec["slip_phases"], first)
    supports = take(crec["support_phases"], last) - take(crec["support_phases"], first)
    return {
        "e_v": _mean(jnp.abs(crec["v_d"] - lab.v_d), clear),
        "e_omega": _mean(jnp.abs(crec["w_d"] - lab.w_d), clear),
        "acc_mu": 100.0 * _mean((mu_hat == lab.maneuver).astype(jnp.float32), clear),
        "e_rel": _mean(jnp.linalg.norm(rec.base_pos[..., :2] - rec.ref[..., :2], axis=-1), walk),
        "f_avg": _mean(f, walk),
        "f_peak": jnp.max(jnp.where(walk, f, 0.0), -1),
        "j_cmd": jnp.sqrt(_mean(du**2, jerk_mask)),
        "m_stab": 100.0 * _mean(crec["d_stab_contact"], walk),
        "slip_phases": slips.astype(jnp.float32),
        "support_phases": supports.astype(jnp.float32),
    }


def evaluate_trials(rec, crec, directions, time_limits, control_hz: int = 50) -> dict:
    """Per-trial results (numpy [B]): trial_metrics, the outcome flags, `success`, `t_complete`."""
    out = outcome.outcomes(rec, crec, directions, time_limits, control_hz)
    T = np.asarray(rec.fallen).shape[1]
    walk = walk_mask(T, jnp.asarray(out["t_complete"]), jnp.asarray(time_limits), control_hz)
    m = trial_metrics(rec, crec, walk, control_hz)
    res = {k: np.asarray(v, np.float64) for k, v in m.items()}
    res.update({k: np.asarray(v) for k, v in out.items()})
    res["r_succ"] = 100.0 * res["success"].astype(np.float64)  # per trial 0/100: its mean is the rate
    res["r_slip"] = 100.0 * res["slip_phases"] / np.maximum(res["support_phases"], 1.0)
    return res


def failure_counts(per_trial: dict, select=None) -> dict:
    """{rule: number of trials it failed} over `outcome.FAILURE_RULES` (a trial can break several), of
    all trials or of those where the boolean mask `select` [B] holds."""
    sel = slice(None) if select is None else np.asarray(select)
    return {k: int(np.sum(np.asarray(per_trial[k])[sel])) for k in outcome.FAILURE_RULES}


def aggregate(per_trial: dict, metrics=METRICS) -> dict:
    """Over a method's trials: {metric: {"mean", "std"}} (continuous), rates as a number (%): r_slip
    pooled over the trials' support phases, r_succ over trials; t_complete over successful trials."""
    out = {}
    for k in metrics:
        if k == "r_slip":
            out[k] = float(100.0 * per_trial["slip_phases"].sum() / max(per_trial["support_phases"].sum(), 1.0))
        elif k == "r_succ":
            out[k] = float(100.0 * np.mean(per_trial["success"]))
        else:
            v = per_trial[k]
            v = v[per_trial["success"]] if k == "t_complete" else v
            v = v[np.isfinite(v)]
            out[k] = {"mean": float(v.mean()) if len(v) else None, "std": float(v.std()) if len(v) else None}
    return out


def wilcoxon_p(a: np.ndarray, b: np.ndarray):
    """Two-sided Wilcoxon signed-rank p-value of paired samples (None when fewer than 2 usable pairs;
    1.0 when every difference is zero)."""
    from scipy.stats import wilcoxon

    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 2:
        return None
    d = a[ok] - b[ok]
    if np.all(d == 0):
        return 1.0
    return float(wilcoxon(a[ok], b[ok], alternative="two-sided").pvalue)


def p_values(per_method: dict, reference: str = "Ours", metrics=METRICS) -> dict:
    """{method: {metric: p}} of every method against `reference`, paired by trial (the trials of
    every method are the same seeds in the same order)."""
    ref = per_method[reference]
    out = {}
    for name, pt in per_method.items():
        if name == reference:
            continue
        out[name] = {k: wilcoxon_p(pt[k], ref[k]) for k in metrics}
    return out


COURSE_PARTS = ("asphalt", "section", "obstacle", "after")  # `scenarios.segment_masks`, the section pooled


def intent_by_course_part(rec, crec, directions, sections, control_hz: int = 50, split_s: float | None = None) -> dict:
    """What the intent estimate reads on each course part of one configuration's trials: {part: {"acc_mu":
    {mean, ci, n}, "gamma": {mean, ci, n}, "samples": n}} for COURSE_PARTS and "walk" (every part together).
    acc_mu (%): the share of unambiguous samples whose argmax mu is the person's maneuver, pooled over the
    trials' samples (the offline held-out accuracy's reading: a ratio of sums); gamma: the mean confidence
    (eqs. 14-16) over the part's samples. Intervals: a bootstrap over trials (`stats`), n the trials with
    samples in the part. The parts are `scenarios.segment_masks` (from 1 s after the walk starts, up to the
    finish line). With `split_s` also "walk_early" and "walk_late": the walk's samples at trial time t <= split_s
    and after it (the intent data's course episodes cover trials up to their `course_horizon_s`)."""
    from uasc_jax.evaluation import stats as st
    from uasc_jax.evaluation.scenarios import segment_masks

    prog = outcome.progress(rec, directions)
    top = np.asarray(crec["mu"]).argmax(-1)
    lab = np.asarray(rec.label.maneuver)
    clear = ~np.asarray(rec.label.ambiguous)
    gamma = np.asarray(crec["gamma"], float)
    B = len(prog)
    parts = COURSE_PARTS + ("walk",) + (() if split_s is None else ("walk_early", "walk_late"))
    early = None if split_s is None else (np.arange(prog.shape[1]) + 1.0) / control_hz <= split_s
    hit = np.zeros((len(parts), B))
    cnt = np.zeros((len(parts), B))
    gsum = np.zeros((len(parts), B))
    gcnt = np.zeros((len(parts), B))
    for b in range(B):
        masks = segment_masks(prog[b], sections[b], control_hz)
        masks["section"] = masks.pop(sections[b])
        masks["walk"] = np.any([masks[p] for p in COURSE_PARTS], axis=0)
        if early is not None:
            masks["walk_early"], masks["walk_late"] = masks["walk"] & early, masks["walk"] & ~early
        for j, p in enumerate(parts):
            m = masks[p]
            c = m & clear[b]
            hit[j, b], cnt[j, b] = np.sum(top[b][c] == lab[b][c]), np.sum(c)
            gsum[j, b], gcnt[j, b] = np.sum(gamma[b][m]), np.sum(m)
    out = {}
    for j, p in enumerate(parts):
        row = {}
        for k, (num, den, scale) in (("acc_mu", (hit[j], cnt[j], 100.0)), ("gamma", (gsum[j], gcnt[j], 1.0))):
            row[k] = st.ratio_summary(num, den, scale)
        row["samples"] = int(cnt[j].sum())
        out[p] = row
    return out
