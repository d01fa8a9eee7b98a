"""Intervals, paired differences, multiple-comparison correction and verdicts of the evaluation.

The closed loop is chaotic: one trial is a sample, and only rates and means over trials are
reproducible, each with its uncertainty. Every statistic of a table (Sec. VI-D) is a ratio of sums
over a configuration's trials (`ratio_parts`), so one bootstrap serves all of them:

  mean metric   sum(x_i over trials with a value) / count      (t_complete: over successful trials)
  r_succ  (%)   100 * sum(success_i) / n                       (95 % interval: Wilson)
  r_slip  (%)   100 * sum(slipped phases_i) / sum(support phases_i)
                (phases of one trial are not independent: its interval is a bootstrap over trials)

A difference to the reference method is paired: the same resampled trial indices for both, so the
course, person and random streams a trial shares cancel (scipy.stats.bootstrap, paired=True, BCa).
Binary outcomes (success, each failure rule) are also tested with the exact McNemar test on the
discordant pairs (scipy.stats.binomtest); the paper's Wilcoxon signed-rank test stays beside them with
Holm's step-down correction over the table. A claim is a verdict only outside the noise (`verdict`).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

CONFIDENCE = 0.95
N_RESAMPLES = 4999
BOOTSTRAP_SEED = 0  # the bootstrap's own stream: the same tables give the same intervals
POWER = 0.8  # the power of the trial count that `n_to_decide` estimates
MIN_DEFINED = 0.99  # share of resamples on which a statistic must be defined for its interval


def ratio_parts(per_trial: dict, k: str):
    """(numerator [B], denominator [B], scale) of metric k over one configuration's trials
    (`metrics.evaluate_trials`): the statistic is scale * sum(num) / sum(den)."""
    if k == "r_succ":
        s = np.asarray(per_trial["success"], float)
        return s, np.ones_like(s), 100.0
    if k == "r_slip":
        return (np.asarray(per_trial["slip_phases"], float), np.asarray(per_trial["support_phases"], float), 100.0)
    if k in per_trial and np.asarray(per_trial[k]).dtype == bool:  # a failure rule's flag: % of trials
        f = np.asarray(per_trial[k], float)
        return f, np.ones_like(f), 100.0
    x = np.asarray(per_trial[k], float)
    ok = np.isfinite(x)
    if k == "t_complete":
        ok &= np.asarray(per_trial["success"], bool)
    return np.where(ok, x, 0.0), ok.astype(float), 1.0


def _ratio(num, den, scale, axis=-1):
    d = np.sum(den, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(d > 0, scale * np.sum(num, axis=axis) / np.where(d > 0, d, 1.0), np.nan)


def _rng():
    return np.random.default_rng(BOOTSTRAP_SEED)


def _bootstrap(data, statistic, point):
    """95 % BCa interval of statistic over data (a tuple of [B] arrays resampled by the same indices:
    (num, den) pairs of ratios). None bounds where a ratio has fewer than two trials that carry it, or the
    statistic is undefined on more than 1 % of the resamples. A degenerate resampling distribution (every
    resample the same, e.g. all-zero differences) gives [point, point]; BCa's failure on a distribution it
    cannot correct falls back to the percentile interval of the same resamples."""
    from scipy.stats import bootstrap

    # every ratio needs two trials that carry it (den > 0): with one, resamples without it are undefined
    # and the rest repeat it, which would read as certainty
    if min(int(np.sum(np.asarray(d) > 0)) for d in data[1::2]) < 2 or not np.isfinite(point):
        return [None, None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = bootstrap(data, statistic, n_resamples=N_RESAMPLES, paired=True, vectorized=True,
                        confidence_level=CONFIDENCE, method="BCa", rng=_rng(), batch=500)
        dist = res.bootstrap_distribution
        finite = np.isfinite(dist)
        if finite.mean() < MIN_DEFINED:  # too many resamples without the statistic: no interval
            return [None, None]
        dist = dist[finite]
        if np.ptp(dist) == 0:
            return [float(point), float(point)]
        lo, hi = res.confidence_interval
        if not (np.isfinite(lo) and np.isfinite(hi)):
            a = (1.0 - CONFIDENCE) / 2.0
            lo, hi = np.quantile(dist, [a, 1.0 - a])
    return [float(lo), float(hi)]


def wilson_ci(k: int, n: int, scale: float = 100.0):
    """95 % Wilson score interval of a rate k / n, times scale (%, like the rate)."""
    from scipy.stats import binomtest

    if n < 1:
        return [None, None]
    ci = binomtest(int(k), int(n)).proportion_ci(CONFIDENCE, method="wilson")
    return [float(scale * ci.low), float(scale * ci.high)]


def mcnemar_p(a, b):
    """Exact two-sided McNemar p of paired binary outcomes a, b [B]: a binomial test of the discordant
    pairs (a and not b against b and not a) at 1/2; 1.0 when no pair is discordant."""
    from scipy.stats import binomtest

    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes of shapes {a.shape} and {b.shape}")
    n01, n10 = int(np.sum(a & ~b)), int(np.sum(~a & b))
    if n01 + n10 == 0:
        return 1.0
    return float(binomtest(n01, n01 + n10, 0.5).pvalue)


def holm(p: dict) -> dict:
    """Holm's step-down adjusted p of every {key: p} (None stays None): the i-th smallest of m times
    (m - i), made monotone and capped at 1."""
    keys = [k for k, v in p.items() if v is not None]
    order = sorted(keys, key=lambda k: p[k])
    m, out, run = len(order), {k: None for k in p}, 0.0
    for i, k in enumerate(order):
        run = max(run, min(1.0, (m - i) * p[k]))
        out[k] = run
    return out


def holm_table(p_values: dict) -> dict:
    """Holm over every (method, metric) p of a table {method: {metric: p}}, same shape."""
    flat = holm({(m, k): v for m, d in p_values.items() for k, v in d.items()})
    return {m: {k: flat[(m, k)] for k in d} for m, d in p_values.items()}


def summary(per_trial: dict, k: str) -> dict:
    """{"mean", "std", "ci", "n"} of metric k over one configuration's trials: mean (or rate, %), the
    trial-level std (None for rates), the 95 % interval (Wilson for r_succ, a bootstrap over trials
    otherwise) and the number of trials it is over."""
    num, den, scale = ratio_parts(per_trial, k)
    if k == "r_succ" or (k in per_trial and np.asarray(per_trial[k]).dtype == bool):
        return {"mean": float(_ratio(num, den, scale)), "std": None, "ci": wilson_ci(int(num.sum()), len(num)),
                "n": len(num)}
    r = ratio_summary(num, den, scale)
    std = None if k == "r_slip" or r["mean"] is None else float(np.std(num[den > 0]))
    return {"mean": r["mean"], "std": std, "ci": r["ci"], "n": r["n"]}


def ratio_summary(num, den, scale: float) -> dict:
    """{"mean", "ci", "n"} of scale * sum(num) / sum(den) over trials (num, den [B]: a statistic pooled over
    the trials' samples), the interval a bootstrap over the trials that carry it (`summary`'s rules: None
    with fewer than two)."""
    num, den = np.asarray(num, float), np.asarray(den, float)
    point = float(_ratio(num, den, scale))
    n = int(np.sum(den > 0))
    if not np.isfinite(point):
        return {"mean": None, "ci": [None, None], "n": n}
    return {"mean": point, "ci": _bootstrap((num, den), lambda a, b, axis=-1: _ratio(a, b, scale, axis), point), "n": n}


def paired_diff(per_a: dict, per_b: dict, k: str, p=None) -> dict:
    """{"diff": a - b, "ci": 95 % paired bootstrap interval, "p"} of metric (or failure rule) k of two
    configurations on the same trials; p is McNemar's for r_succ and the failure rules, else the
    given one (the Wilcoxon p of the table)."""
    na, da, scale = ratio_parts(per_a, k)
    nb, db, _ = ratio_parts(per_b, k)
    if len(na) != len(nb):
        raise ValueError(f"paired difference of {k} over {len(na)} and {len(nb)} trials")
    diff = float(_ratio(na, da, scale) - _ratio(nb, db, scale))
    if k == "r_succ":
        p = mcnemar_p(per_a["success"], per_b["success"])
    elif np.asarray(per_a.get(k, 0.0)).dtype == bool:
        p = mcnemar_p(per_a[k], per_b[k])
    if not np.isfinite(diff):
        return {"diff": None, "ci": [None, None], "p": p}

    def stat(a1, a2, b1, b2, axis=-1):
        return _ratio(a1, a2, scale, axis) - _ratio(b1, b2, scale, axis)

    return {"diff": diff, "ci": _bootstrap((na, da, nb, db), stat, diff), "p": p}


def _z(q):
    from scipy.stats import norm

    return float(norm.ppf(q))


def n_to_decide(n: int, d: dict):
    """Trials a configuration that an interval {"diff", "ci"} at n trials would need to exclude zero
    with probability POWER at the observed effect: n * ((z_{1-a/2} + z_POWER) * se / |diff|)^2, se the
    interval's half-width / z_{1-a/2} (intervals shrink as 1/sqrt(n)). None if the effect is zero."""
    lo, hi = d["ci"]
    if d["diff"] is None or lo is None or d["diff"] == 0:
        return None
    za = _z(1.0 - (1.0 - CONFIDENCE) / 2.0)
    se = (hi - lo) / (2.0 * za)
    return int(math.ceil(n * ((za + _z(POWER)) * se / abs(d["diff"])) ** 2))


def verdict(diffs: dict, better: str, n: int) -> dict:
    """The verdict of a claim "the reference is better than every other" from {other: {"diff": other -
    reference, "ci"}}; better "lower" or "higher" (the metric's good direction). holds: every interval
    excludes zero in the claim's direction; contradicted: one excludes it the other way; otherwise
    undecided at n trials, with `n_to_decide` (the most any undecided comparison needs at its observed
    effect; None when an undecided effect is zero or has no interval) and the undecided names. Each
    comparison is judged at 95 % on its own (no multiplicity correction: with four tied baselines one
    interval excludes zero by chance in about 10 % of claims; Holm's correction is on the p-values).
    `no_interval` names the comparisons without one."""
    if better not in ("lower", "higher"):
        raise ValueError(f"better={better!r}: expected 'lower' or 'higher'")
    if not diffs:
        raise ValueError("a verdict needs at least one comparison")
    sign = 1.0 if better == "lower" else -1.0  # other - reference > 0 is the claim's direction for 'lower'
    supports, against, open_ = [], [], []
    for name, d in diffs.items():
        lo, hi = d["ci"]
        if lo is None:
            open_.append(name)
        elif sign * lo > 0 and sign * hi > 0:
            supports.append(name)
        elif sign * lo < 0 and sign * hi < 0:
            against.append(name)
        else:
            open_.append(name)
    if against:
        return {"verdict": "contradicted", "against": against, "undecided": open_, "n_to_decide": None}
    if not open_:
        return {"verdict": "holds", "against": [], "undecided": [], "n_to_decide": None}
    need = [n_to_decide(n, diffs[m]) for m in open_]
    wrong_way = [m for m in open_ if diffs[m]["diff"] is not None and sign * diffs[m]["diff"] < 0]
    return {"verdict": "undecided", "against": [], "undecided": open_, "wrong_way": wrong_way,
            "no_interval": [m for m in open_ if diffs[m]["ci"][0] is None],
            "n_to_decide": None if any(x is None for x in need) else max(need)}
