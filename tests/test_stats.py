"""The evaluation's statistics: intervals, paired differences, McNemar, Holm, power and verdicts, by hand
and on synthetic tables whose verdict is known (a clear win, a clear loss, a difference inside the noise)."""

import math

import numpy as np
import pytest

from uasc_jax.evaluation import metrics as mt
from uasc_jax.evaluation import outcome
from uasc_jax.evaluation import stats as st


def test_wilson_interval_by_hand():
    k, n, z = 8, 10, 1.959963984540054
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert st.wilson_ci(k, n) == pytest.approx([100 * (c - h), 100 * (c + h)], rel=1e-9)
    lo, hi = st.wilson_ci(0, 50)
    assert lo == pytest.approx(0.0, abs=1e-12) and 0 < hi < 10  # never a zero-width interval at a zero rate


def test_mcnemar_exact_by_hand():
    a = np.array([1, 1, 1, 0, 1, 0], bool)
    b = np.array([0, 0, 0, 0, 1, 0], bool)
    assert st.mcnemar_p(a, b) == pytest.approx(2 * 0.5**3)  # 3 discordant pairs, all one way
    assert st.mcnemar_p(a, a) == 1.0
    # 1 of 5 discordant pairs the other way: 2 * P(X <= 1 | 5, 1/2) = 2 * 6/32
    assert st.mcnemar_p([1, 1, 1, 1, 0], [0, 0, 0, 0, 1]) == pytest.approx(12 / 32)
    with pytest.raises(ValueError, match="shapes"):
        st.mcnemar_p([1, 0], [1])


def test_holm_by_hand():
    out = st.holm({"a": 0.01, "b": 0.04, "c": 0.03, "d": None})
    assert out == pytest.approx({"a": 0.03, "c": 0.06, "b": 0.06, "d": None})  # 3 * .01, 2 * .03, max(.06, .04)
    table = st.holm_table({"FOG": {"e_v": 0.2, "f_peak": 0.6}, "FASC": {"e_v": 0.001}})
    assert table["FASC"]["e_v"] == pytest.approx(0.003) and table["FOG"]["f_peak"] == pytest.approx(0.6)


def test_bootstrap_interval_of_a_mean_matches_the_normal_one():
    rng = np.random.default_rng(1)
    x = rng.normal(2.0, 1.0, 400)
    s = st.summary({"e_v": x}, "e_v")
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))
    assert s["mean"] == pytest.approx(x.mean()) and s["n"] == 400
    assert s["ci"][0] == pytest.approx(x.mean() - half, abs=0.15 * half)
    assert s["ci"][1] == pytest.approx(x.mean() + half, abs=0.15 * half)


def test_slip_rate_pools_phases_and_t_complete_counts_successful_trials_only():
    per = {"slip_phases": np.array([1.0, 0.0, 3.0, 0.0]), "support_phases": np.array([10.0, 10.0, 20.0, 0.0]),
           "success": np.array([True, False, True, True]), "t_complete": np.array([5.0, 9.0, 7.0, np.nan])}
    assert st.summary(per, "r_slip")["mean"] == pytest.approx(100 * 4 / 40)
    t = st.summary(per, "t_complete")
    assert t["mean"] == pytest.approx(6.0) and t["n"] == 2  # trial 1 failed, trial 3 has no time
    r = st.summary(per, "r_succ")
    assert r["mean"] == pytest.approx(75.0) and r["ci"] == pytest.approx(st.wilson_ci(3, 4))


def test_one_trial_carrying_a_metric_gives_no_interval_and_no_verdict():
    """t_complete of one successful trial of ten: resamples without it are undefined, the rest repeat it; that
    must not read as certainty (a zero-width interval would call every comparison)."""
    t = np.full(10, np.nan)
    t[3] = 9.0
    one = {"t_complete": t, "success": np.arange(10) == 3}
    s = st.summary(one, "t_complete")
    assert s["mean"] == pytest.approx(9.0) and s["ci"] == [None, None] and s["n"] == 1
    other = {"t_complete": np.full(10, 8.0), "success": np.ones(10, bool)}
    d = st.paired_diff(other, one, "t_complete")
    assert d["diff"] == pytest.approx(-1.0) and d["ci"] == [None, None]
    v = st.verdict({"FOG": d}, "lower", 10)
    assert v["verdict"] == "undecided" and v["no_interval"] == ["FOG"] and v["n_to_decide"] is None
    with pytest.raises(ValueError, match="at least one comparison"):
        st.verdict({}, "lower", 10)


def test_failure_rule_rates_by_hand():
    flags = np.array([True] * 3 + [False] * 17)
    s = st.summary({"force": flags}, "force")
    assert s["mean"] == pytest.approx(15.0) and s["ci"] == pytest.approx(st.wilson_ci(3, 20)) and s["std"] is None


def test_paired_interval_sees_a_shift_that_the_trials_spread_hides():
    """The same trials vary a lot (the course), a method adds 0.5 N to each: the two methods' own
    intervals overlap, the paired difference's excludes zero; a constant shift has a zero-width interval."""
    rng = np.random.default_rng(2)
    base = rng.normal(30.0, 6.0, 100)
    a, b = {"f_peak": base + 0.5 + rng.normal(0, 0.2, 100)}, {"f_peak": base}
    sa, sb = st.summary(a, "f_peak"), st.summary(b, "f_peak")
    assert sa["ci"][0] < sb["ci"][1]  # overlapping
    d = st.paired_diff(a, b, "f_peak", p=0.123)
    assert d["diff"] == pytest.approx(np.mean(a["f_peak"] - b["f_peak"])) and d["ci"][0] > 0.3 and d["p"] == 0.123
    c = st.paired_diff({"f_peak": base + 2.0}, b, "f_peak")
    assert c["ci"] == pytest.approx([2.0, 2.0])
    # success: the diff in points with McNemar's p, whatever p was given
    s1, s2 = np.r_[np.ones(20, bool), np.zeros(5, bool)], np.r_[np.ones(10, bool), np.zeros(15, bool)]
    ds = st.paired_diff({"success": s1}, {"success": s2}, "r_succ", p=0.9)
    assert ds["diff"] == pytest.approx(40.0) and ds["p"] == pytest.approx(st.mcnemar_p(s1, s2)) and ds["ci"][0] > 0
    with pytest.raises(ValueError, match="over 3 and 2 trials"):
        st.paired_diff({"e_v": np.ones(3)}, {"e_v": np.ones(2)}, "e_v")


def test_n_to_decide_by_hand():
    # half-width 0.5 at 100 trials, effect 0.25: se = 0.5 / 1.96; n = 100 * ((1.96 + 0.8416) * se / 0.25)^2
    za, zb = 1.959963984540054, 0.8416212335729143
    d = {"diff": 0.25, "ci": [-0.25, 0.75]}
    assert st.n_to_decide(100, d) == math.ceil(100 * ((za + zb) * (0.5 / za) / 0.25) ** 2)
    assert st.n_to_decide(100, {"diff": 0.0, "ci": [-1.0, 1.0]}) is None


def test_verdict_by_hand():
    win = {"A": {"diff": 2.0, "ci": [1.0, 3.0]}, "B": {"diff": 1.0, "ci": [0.2, 1.8]}}
    assert st.verdict(win, "lower", 150)["verdict"] == "holds"  # others higher on a lower-is-better metric
    assert st.verdict(win, "higher", 150) == {"verdict": "contradicted", "against": ["A", "B"], "undecided": [],
                                              "n_to_decide": None}
    mixed = dict(win, C={"diff": -0.1, "ci": [-0.5, 0.3]})
    v = st.verdict(mixed, "lower", 150)
    assert v["verdict"] == "undecided" and v["undecided"] == ["C"] and v["wrong_way"] == ["C"]
    assert v["n_to_decide"] == st.n_to_decide(150, mixed["C"]) > 150
    with pytest.raises(ValueError, match="better="):
        st.verdict(win, "up", 150)


def _per(rng, n, f_peak, success_p, e_v=0.1):
    """A configuration's per-trial results of n trials (every key `metrics.evaluate_trials` returns)."""
    per = {k: np.abs(rng.normal(1.0, 0.1, n)) for k in mt.METRICS if k not in mt.RATES}
    per["f_peak"], per["e_v"] = f_peak, e_v + rng.normal(0, 0.01, n)
    per["success"] = rng.random(n) < success_p
    per.update({k: np.zeros(n, bool) for k in outcome.FAILURE_RULES})
    per["timeout"] = ~per["success"]
    per["slip_phases"], per["support_phases"] = rng.integers(0, 3, n).astype(float), np.full(n, 20.0)
    per["r_succ"] = 100.0 * per["success"]
    per["r_slip"] = 100 * per["slip_phases"] / per["support_phases"]
    per["t_complete"] = np.where(per["success"], 8.0, np.nan)
    return per


def test_tables_call_a_clear_win_a_clear_loss_and_a_tie_as_they_are():
    """Synthetic Table II of 300 paired trials: Ours' peak force 10 N below every baseline's on each trial
    (holds), its e_v 0.05 m/s worse than each (contradicted), success from the same distribution (undecided,
    with a trial count to decide it); the JSON carries ci, diff_vs_ours and p_holm for every method and metric."""
    from eval import evaluate

    rng = np.random.default_rng(3)
    n = 300
    course = rng.normal(30.0, 5.0, n)
    methods = list(mt.PAPER_TABLE2)
    per = {m: _per(rng, n, course + (0.0 if m == "Ours" else 10.0) + rng.normal(0, 1.0, n), 0.9,
                   e_v=0.15 if m == "Ours" else 0.1) for m in methods}
    t2 = evaluate.table2(per, methods, n, {"command": "test"})
    for m in methods:
        for k in mt.METRICS:
            x = t2["methods"][m][k]
            assert x["ci"][0] <= x["mean"] <= x["ci"][1], (m, k)
            if m != "Ours":
                assert set(t2["diff_vs_ours"][m][k]) == {"diff", "ci", "p"} and k in t2["p_holm"][m]
                assert t2["p_holm"][m][k] >= t2["p_values"][m][k]
    assert t2["diff_vs_ours"]["FOG"]["f_peak"]["diff"] == pytest.approx(np.mean(per["FOG"]["f_peak"] - per["Ours"]["f_peak"]))
    assert t2["diff_vs_ours"]["FOG"]["timeout"]["p"] == pytest.approx(st.mcnemar_p(per["FOG"]["timeout"],
                                                                                  per["Ours"]["timeout"]))
    verdicts = {c: v for c, v, _ in evaluate.claims(t2, None)}
    assert verdicts["Ours is best on f_peak"]["verdict"] == "holds"
    assert verdicts["Ours is best on e_v"]["verdict"] == "contradicted"
    succ = verdicts["Ours is best on r_succ"]
    assert succ["verdict"] == "undecided" and succ["undecided"]
    assert "undecided at 300 trials" in evaluate._verdict_text(succ, 300)


def test_ablation_monotonicity_is_judged_on_adjacent_steps():
    from eval import evaluate

    rng = np.random.default_rng(4)
    n = 200
    course = rng.normal(30.0, 5.0, n)
    order = list(mt.PAPER_TABLE3)
    per = {v: _per(rng, n, course - 3.0 * i + rng.normal(0, 0.5, n), 0.9) for i, v in enumerate(order)}
    t3 = evaluate.table3(per, order, n, {"command": "test"})
    assert list(t3["adjacent"]) == [f"{a} -> {b}" for a, b in zip(order, order[1:])]
    step = t3["adjacent"]["force_only -> force_motion"]["f_peak"]
    assert step["diff"] == pytest.approx(np.mean(per["force_only"]["f_peak"] - per["force_motion"]["f_peak"]))
    assert set(t3["diff_vs_full"]) == set(order) - {"full"} and "force_only" in t3["p_holm"]
    verdicts = {c: v["verdict"] for c, v, _ in evaluate.claims(None, t3)}
    assert verdicts["the ablation is monotone in f_peak"] == "holds"  # 3 N lower at each step, 0.5 N noise
    assert verdicts["the ablation is monotone in r_succ"] == "undecided"


def test_intent_by_course_part_reads_each_part_by_hand():
    """metrics.intent_by_course_part on two synthetic forward walks at 0.5 m/s: the estimate is right
    everywhere but in the obstacle zone (2.2-3.0 m), where it names another maneuver at gamma 0.2; ambiguous
    samples do not count for acc_mu; the walk pools the parts by their samples."""
    import types

    from uasc_jax.evaluation import metrics as mt

    T, hz = 500, 50
    t = (np.arange(T) + 1.0) / hz
    x = np.maximum(0.0, t - 1.0) * 0.5
    pos = np.zeros((2, T, 3))
    pos[..., 0] = x
    obst = (x >= 2.2) & (x < 3.0)
    mu = np.zeros((2, T, 5))
    mu[:, :, 0] = np.where(obst, 0.1, 0.9)
    mu[:, :, 1] = np.where(obst, 0.9, 0.1)
    amb = np.zeros((2, T), bool)
    amb[:, (x >= 0.8) & (x < 1.0)] = True  # in the section: left out of acc_mu, kept for gamma
    rec = types.SimpleNamespace(base_pos=pos, label=types.SimpleNamespace(maneuver=np.zeros((2, T), int), ambiguous=amb))
    crec = {"mu": mu, "gamma": np.where(obst, 0.2, 0.8)[None].repeat(2, 0)}
    out = mt.intent_by_course_part(rec, crec, np.tile([[1.0, 0.0]], (2, 1)), ("rough", "blocks"))
    walking = np.arange(T) / hz > 2.0  # segment_masks: from 1 s after the 1 s standing start
    for part, lo, hi in (("asphalt", -1, 0.8), ("section", 0.8, 2.0), ("obstacle", 2.2, 3.0), ("after", 3.0, 3.8)):
        m = walking & (x >= lo) & (x < hi)
        assert out[part]["acc_mu"]["mean"] == pytest.approx(0.0 if part == "obstacle" else 100.0)
        assert out[part]["gamma"]["mean"] == pytest.approx(0.2 if part == "obstacle" else 0.8)
        assert out[part]["samples"] == 2 * int(np.sum(m & ~amb[0])) and out[part]["acc_mu"]["n"] == 2
    n_ob = np.sum(walking & obst)
    n_all = sum(out[p]["samples"] for p in mt.COURSE_PARTS) // 2
    assert out["walk"]["acc_mu"]["mean"] == pytest.approx(100.0 * (n_all - n_ob) / n_all)
    assert out["walk"]["acc_mu"]["ci"] == [pytest.approx(out["walk"]["acc_mu"]["mean"])] * 2  # identical trials
    # split at 6 s of trial time: the obstacle zone (x 2.2-3.0 m, t 5.4-7.0 s) straddles it; early + late = walk
    sp = mt.intent_by_course_part(rec, crec, np.tile([[1.0, 0.0]], (2, 1)), ("rough", "blocks"), split_s=6.0)
    in_parts = (x < 3.8) & ~((x >= 2.0) & (x < 2.2))  # the parts above (2.0-2.2 m lies in none)
    cnt = lambda m: int(np.sum(m & ~amb[0] & in_parts))  # noqa: E731
    n_early, n_late = cnt(walking & (t <= 6.0)), cnt(walking & (t > 6.0))
    assert sp["walk_early"]["samples"] == 2 * n_early and sp["walk_late"]["samples"] == 2 * n_late
    assert sp["walk_early"]["samples"] + sp["walk_late"]["samples"] == sp["walk"]["samples"]
    assert sp["walk_early"]["acc_mu"]["mean"] == pytest.approx(100.0 * (n_early - cnt(walking & obst & (t <= 6.0))) / n_early)
    assert sp["walk_late"]["acc_mu"]["mean"] == pytest.approx(100.0 * (n_late - cnt(walking & obst & (t > 6.0))) / n_late)
    assert "walk_early" not in out
