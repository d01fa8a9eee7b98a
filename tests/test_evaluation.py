"""The evaluation: metrics by hand on synthetic records, the Wilcoxon test, the CLI's errors, and
the tables, figures and report written from the shared closed-loop trace (one compile, conftest)."""

import json
import os
import types

import numpy as np
import pytest

from uasc_jax.evaluation import metrics as mt
from uasc_jax.evaluation import outcome
from uasc_jax.evaluation.scenarios import STAND_S

HZ = 50


def _synthetic(T=200, B=2):
    """Two trials of T samples (4 s): the first reaches the end region at 3.0 s, the second never."""
    t = (np.arange(T) + 1) / HZ
    base = np.zeros((B, T, 3))
    base[0, :, 0] = np.where(t >= 3.0, 4.0, 1.0)
    label = types.SimpleNamespace(v_d=np.full((B, T), 0.5, np.float32), w_d=np.zeros((B, T), np.float32),
                                  maneuver=np.zeros((B, T), np.int32), ambiguous=np.zeros((B, T), bool))
    label.ambiguous[:, ::4] = True  # every 4th sample is ambiguous: left out of e_v, e_omega, acc_mu
    ft = np.zeros((B, T, 6), np.float32)
    ft[:, :, 0] = 10.0
    ft[0, 120, 0] = 30.0  # the peak of trial 0 (at 2.42 s, inside its walk)
    rec = types.SimpleNamespace(
        label=label, base_pos=base, ref=base + np.array([0.3, 0.4, 0.0]), ft=ft,
        fallen=np.zeros((B, T), bool), collided=np.zeros((B, T), bool), diverged=np.zeros((B, T), bool))
    mu = np.zeros((B, T, 5), np.float32)
    mu[..., 0] = 1.0
    mu[1, : T // 2, 0], mu[1, : T // 2, 2] = 0.0, 1.0  # trial 1 reads the first half as leftward
    u = np.zeros((B, T, 3), np.float32)
    u[:, :, 0] = 0.01 * np.arange(T)  # ramp: 0.01 m/s per 50 Hz tick = 0.5 m/s^2
    slips = np.cumsum(np.ones((B, T)), 1).astype(np.int32) // 10  # a slipped phase every 0.2 s
    supports = np.cumsum(np.ones((B, T)), 1).astype(np.int32) // 5
    crec = {"v_d": np.full((B, T), 0.6, np.float32), "w_d": np.full((B, T), 0.1, np.float32), "mu": mu, "u": u,
            "d_stab_contact": np.full((B, T), 0.05, np.float32), "max_slip_run": np.zeros((B, T), np.int32),
            "slip_phases": slips, "support_phases": supports}
    return rec, crec, np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([4.0, 4.0])


def test_metrics_by_hand():
    rec, crec, dirs, limits = _synthetic()
    res = mt.evaluate_trials(rec, crec, dirs, limits)
    assert res["t_complete"][0] == pytest.approx(3.0) and np.isnan(res["t_complete"][1])
    assert list(res["success"]) == [True, False] and res["timeout"][1]
    np.testing.assert_allclose(res["e_v"], 0.1, atol=1e-6)
    np.testing.assert_allclose(res["e_omega"], 0.1, atol=1e-6)
    assert res["acc_mu"][0] == pytest.approx(100.0)
    # trial 1: walk = (1 s, 4 s]; labelled leftward-read samples are those before 2 s (t <= 2.0)
    t = (np.arange(200) + 1) / HZ
    walk = (t > STAND_S) & (t <= 4.0)
    clear = walk & (np.arange(200) % 4 != 0)
    right = clear & (np.arange(200) >= 100)
    assert res["acc_mu"][1] == pytest.approx(100.0 * right.sum() / clear.sum())
    np.testing.assert_allclose(res["e_rel"], 0.5, atol=1e-6)  # the 3-4-5 offset of ref
    assert res["f_peak"][0] == pytest.approx(30.0) and res["f_peak"][1] == pytest.approx(10.0)
    np.testing.assert_allclose(res["j_cmd"], 0.5, rtol=1e-5)
    np.testing.assert_allclose(res["m_stab"], 5.0, rtol=1e-5)
    # slipped / support phases over trial 0's walk: samples 50..149 (t in (1, 3])
    assert res["slip_phases"][0] == (150 // 10 - 50 // 10) and res["support_phases"][0] == (150 // 5 - 50 // 5)
    agg = mt.aggregate(res)
    assert agg["r_succ"] == pytest.approx(50.0)
    assert agg["r_slip"] == pytest.approx(100 * res["slip_phases"].sum() / res["support_phases"].sum())
    assert agg["t_complete"]["mean"] == pytest.approx(3.0)  # successful trials only
    assert agg["e_rel"]["std"] == pytest.approx(0.0, abs=1e-6)


def test_results_record_the_commit_of_the_start_not_of_the_end(monkeypatch):
    """A run's meta names the HEAD its process first read: a commit made during an hour-long run does
    not relabel the result."""
    import subprocess

    from uasc_jax import cli

    asked, run = [], subprocess.run

    def fake_run(cmd, *a, **k):  # git's HEAD moves after every question
        if cmd[:2] != ["git", "rev-parse"]:
            return run(cmd, *a, **k)
        asked.append(cmd)
        return subprocess.CompletedProcess(cmd, 0, f"{len(asked):07d}\n", "")

    monkeypatch.setattr(cli, "_COMMIT", [])
    monkeypatch.setattr(subprocess, "run", fake_run)
    assert cli.commit() == "0000001"
    assert cli.commit() == "0000001" and cli.meta(["eval.evaluate"])["commit"] == "0000001"
    assert len(asked) == 1  # asked once, at the start


def test_child_json_returns_the_childs_last_line_and_names_a_failed_child():
    """`cli.child_json`: a fresh process's last stdout line as JSON (earlier lines ignored); a failing child is a
    SystemExit that names it and carries its stderr. `cli.positive_int` refuses 0 and text by name."""
    import argparse

    from uasc_jax import cli

    got = cli.child_json(["-c", "import json; print('progress'); print(json.dumps({'x': 2 + 3}))"], "the adder")
    assert got == {"x": 5}
    with pytest.raises(SystemExit, match=r"(?s)the failing child failed \(exit 3\).*no luck"):
        cli.child_json(["-c", "import sys; sys.stderr.write('no luck'); sys.exit(3)"], "the failing child")
    assert cli.positive_int("4") == 4
    for bad, msg in (("0", "must be >= 1, got 0"), ("two", "'two' is not an integer")):
        with pytest.raises(argparse.ArgumentTypeError, match=msg):
            cli.positive_int(bad)


def test_force_rule_judged_up_to_completion():
    rec, crec, dirs, limits = _synthetic()
    rec.ft[0, 160:180, 0] = 50.0  # 0.4 s over f_crit, but after trial 0 completed at 3.0 s
    rec.ft[1, 160:180, 0] = 50.0  # and inside trial 1's walk
    out = outcome.outcomes(rec, crec, dirs, limits)
    assert not out["force"][0] and out["force"][1]


def test_wilcoxon_against_scipy_and_edge_cases():
    from scipy.stats import wilcoxon

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=20), rng.normal(0.5, size=20)
    assert mt.wilcoxon_p(a, b) == pytest.approx(wilcoxon(a, b).pvalue)
    assert mt.wilcoxon_p(a, a) == 1.0
    assert mt.wilcoxon_p([1.0], [2.0]) is None
    assert mt.wilcoxon_p(np.r_[a, np.nan], np.r_[b, 1.0]) == pytest.approx(wilcoxon(a, b).pvalue)  # nan pairs dropped


def test_evaluate_rejects_bad_arguments(capsys):
    from eval import evaluate

    with pytest.raises(ValueError, match="methods \\['Theirs'\\] not allowed"):
        evaluate.main(["--out", "/tmp/x", "--methods", "Theirs,Ours"])
    with pytest.raises(ValueError, match="must include Ours"):
        evaluate.main(["--out", "/tmp/x", "--methods", "FOG"])
    with pytest.raises(ValueError, match="--params compares tuned Ours with nominal Ours"):
        evaluate.main(["--out", "/tmp/x", "--methods", "none", "--params", "/tmp/nowhere"])
    with pytest.raises(ValueError, match="scenarios \\['sideways'\\]"):
        evaluate.main(["--out", "/tmp/x", "--scenarios", "sideways"])
    with pytest.raises(ValueError, match="course 'mud=1': unknown knob 'mud'"):
        evaluate.main(["--out", "/tmp/x", "--course", "mud=1"])
    with pytest.raises(ValueError, match="one value per knob"):
        evaluate.main(["--out", "/tmp/x", "--course", "slick_frac=0.2,0.4"])
    with pytest.raises(ValueError, match="course.slick_frac=1.5 is not allowed"):
        evaluate.main(["--out", "/tmp/x", "--course", "slick_frac=1.5"])
    with pytest.raises(ValueError, match="--baseline-params '/tmp/nowhere.json': no such file"):
        evaluate.main(["--out", "/tmp/x", "--baseline-params", "/tmp/nowhere.json"])
    from uasc_jax.envs.terrain import DEFAULT_COURSE

    course, base = evaluate.course_and_baseline(["slick_frac=0.3", "clearance_m=0.05:0.2"], None)
    # the knobs given, the default course's values for the rest
    assert (course.slick_frac, course.clearance_m, course.slick_friction, base) == (
        0.3, (0.05, 0.2), DEFAULT_COURSE.slick_friction, None)
    with pytest.raises(ValueError, match="'many': expected a positive integer or 'auto'"):
        evaluate.main(["--out", "/tmp/x", "--trials-per-scenario", "many"])
    with pytest.raises(ValueError, match="-trials-per-scenario 0 must be >= 1"):
        evaluate.main(["--out", "/tmp/x", "--trials-per-scenario", "0"])
    # auto: the CPU-sized main job on a CPU, 1000 paired trials per method (5 scenarios x 200) on a GPU
    assert evaluate.trials_per_scenario("auto", "cpu") == evaluate.CPU_TRIALS == 2
    assert evaluate.trials_per_scenario("AUTO", "gpu") == evaluate.GPU_TRIALS == 200
    assert evaluate.trials_per_scenario("7", "gpu") == 7
    from uasc_jax.config import ConfigError
    from uasc_jax.evaluation import protocol

    with pytest.raises(ConfigError, match="tuning seed"):
        protocol.run_configs(["Ours"], ["forward"], 1, seed=777)
    with pytest.raises(ConfigError, match="operators='nobody'"):
        protocol.run_configs(["Ours"], ["forward"], 1, operators="nobody")
    # the baselines' sweep: tuning seeds and training operators only, candidates under distinct labels
    with pytest.raises(ConfigError, match="not a tuning seed"):
        protocol.run_configs(["FOG"], ["forward"], 1, operators=range(8), seed=3, tuning=True)
    with pytest.raises(ConfigError, match="include evaluation operators"):
        protocol.run_configs(["FOG"], ["forward"], 1, operators=range(10), seed=777, tuning=True)
    with pytest.raises(ConfigError, match="repeat a label"):
        protocol.run_configs([("a", "FOG", None), ("a", "FASC", None)], ["forward"], 1)
    with pytest.raises(ConfigError, match="'Theirs'"):
        protocol.run_configs([("a", "Theirs", None)], ["forward"], 1)


def test_writes_tables_figures_and_report_of_paired_trials(trace_results, tmp_path):
    """From the shared trace (every method on every scenario, paired seeds): table2/3 in the issue's
    layout with the paper's values, Wilcoxon p-values, meta; trace_fig5.json; the six figures."""
    from eval import evaluate

    res = trace_results["res"]
    seeds = {n: tuple(r.trials.seeds) for n, r in res.items()}
    assert len(set(seeds.values())) == 1  # every configuration ran the same trials
    info = {"command": "test", "commit": None, "date": "", "machine": {"jax_device": "cpu"}, "wall_s": 0.0}
    methods, variants = list(trace_results["methods"]), ["force_motion_context", "uncertainty_adaptation", "full"]
    # `--params`: a tuned row beside the five (here MSC-w/o-UA's trials stand in for a tuned Ours)
    res = dict(res, **{evaluate.TUNED: res["MSC-w/o-UA"]})
    evaluate.write_outputs(str(tmp_path), res, methods + [evaluate.TUNED], variants, dict(info, tuned_params={"k_a": 1}))
    t2 = json.load(open(tmp_path / "table2.json"))
    tvn = t2.pop("tuned_vs_nominal")
    assert tvn["f_peak"]["p"] == t2["p_values"]["MSC-w/o-UA"]["f_peak"]  # the same trials, the same test
    for k, d in tvn.items():
        a, b = (evaluate._value(t2["methods"][m][k]) for m in ("Ours", evaluate.TUNED))
        assert (d["nominal"], d["tuned"]) == (a, b)
        if d["verdict"] in ("better", "worse"):  # called only outside the noise
            assert d["ci"][0] > 0 or d["ci"][1] < 0, k
            assert d["verdict"] == ("better" if (b < a) == (k in mt.LOWER_IS_BETTER) else "worse"), k
    t2["methods"].pop(evaluate.TUNED)
    t2["p_values"].pop(evaluate.TUNED)
    assert set(t2["methods"]) == set(mt.PAPER_TABLE2)
    n = len(res["Ours"].trials)
    for m in t2["methods"].values():
        assert set(m) == set(mt.METRICS)
        for k in ("r_succ", "r_slip", "e_v", "f_peak"):  # every metric has its interval, rates in % like the rate
            assert m[k]["ci"][0] <= m[k]["mean"] <= m[k]["ci"][1] and 0 <= m[k]["ci"][0], k
        assert m["r_succ"]["n"] == n and m["r_succ"]["ci"][1] <= 100.0 and m["f_peak"]["mean"] > 0
    assert set(t2["p_values"]) == set(mt.PAPER_TABLE2) - {"Ours"}
    assert set(t2["diff_vs_ours"]) == set(mt.PAPER_TABLE2) - {"Ours"} | {evaluate.TUNED}
    assert set(t2["p_holm"]["FOG"]) == set(mt.METRICS) and set(t2["diff_vs_ours"]["FOG"]) >= set(mt.METRICS)
    assert t2["trials_per_method"] == len(res["Ours"].trials) and t2["meta"]["command"] == "test"
    assert t2["paper"]["Ours"]["r_succ"] == 96.7 and t2["units"]["m_stab"] == "cm"
    # per scenario and section: the trials of each group add up to the method's, its rate to r_succ
    bc = t2["by_course"]["Ours"]
    assert list(bc["scenario"]) == list(dict.fromkeys(res["Ours"].trials.scenarios))
    for key in ("scenario", "section"):
        assert sum(b["trials"] for b in bc[key].values()) == len(res["Ours"].trials)
        assert sum(b["r_succ"] * b["trials"] for b in bc[key].values()) / len(res["Ours"].trials) == pytest.approx(
            t2["methods"]["Ours"]["r_succ"]["mean"])
        assert {r: sum(b["failures"][r] for b in bc[key].values()) for r in t2["failures"]["Ours"]} == t2["failures"]["Ours"]
    # the intent estimate by course part: the parts partition the walk's samples, accuracies are rates, and the
    # offline accuracy is the shipped full model's
    ib = t2["intent_by_course_part"]["Ours"]
    assert sum(ib[p]["samples"] for p in mt.COURSE_PARTS) == ib["walk"]["samples"] > 0
    assert t2["intent_offline"]["course_horizon_s"] == 16.0  # the shipped models' course episodes' trial length
    assert ib["walk_early"]["samples"] + ib["walk_late"]["samples"] == ib["walk"]["samples"]
    for p in mt.COURSE_PARTS + ("walk",):
        if ib[p]["acc_mu"]["mean"] is not None:
            assert 0.0 <= ib[p]["acc_mu"]["mean"] <= 100.0 and 0.0 <= ib[p]["gamma"]["mean"] <= 1.0, p
    from uasc_jax.models import checkpoint as ck

    assert t2["intent_offline"]["acc_mu"] == ck.load_default("full").info["report"]["acc_mu"]
    assert "The intent estimate by course part" in open(tmp_path / "table2.md").read()
    t3 = json.load(open(tmp_path / "table3.json"))
    assert list(t3["variants"]) == variants and set(t3["variants"]["full"]) == set(mt.TABLE3_METRICS)
    # the table's numbers are its configurations' own trials
    assert t3["variants"]["full"]["r_succ"]["mean"] == pytest.approx(100.0 * np.mean(
        mt.evaluate_trials(res["full"].rec, res["full"].crec, res["full"].trials.directions,
                           res["full"].time_limits)["success"]))
    tr = json.load(open(tmp_path / "trace_fig5.json"))
    assert {"t", "gamma", "eta", "alpha", "alpha_eff", "critical", "segment"} <= set(tr)
    assert len(tr["t"]) == len(tr["alpha"]) == len(tr["segment"]) and set(tr["segment"]) <= {
        "asphalt", "rough", "blocks", "obstacle"}
    assert tr["over_trials"]["n_trials"] == len(res["Ours"].trials)
    # fig. 5's trial is the representative one of Ours' trials, and the JSON says how it was chosen
    assert "nearest the median" in tr["selection"] or "first forward" in tr["selection"]
    i = [k for k in range(len(res["Ours"].trials)) if int(res["Ours"].trials.seeds[k]) == tr["seed"]]
    assert len(i) == 1 and res["Ours"].trials.scenarios[i[0]] == tr["scenario"]
    for i in (2, 3, 4, 5, 6, 7):
        assert os.path.getsize(tmp_path / f"fig{i}.png") > 5000, i
    rep = open(tmp_path / "report.md").read()
    assert "Table II" in rep and "The paper's claims on this run" in rep
    assert "## Tuned parameters against nominal" in rep and '{"k_a": 1}' in rep
    # "better" / "worse" only outside the noise; every metric is in one of the three lines
    tuned_part = rep.split("## Tuned parameters against nominal")[1].split("##")[0]
    for verdict in ("better", "worse", "inside the noise"):
        ks = [k for k, d in tvn.items() if d["verdict"] == verdict]
        line = next(ln for ln in tuned_part.splitlines() if ln.startswith(f"- {verdict}: "))
        assert all(f"{k} " in line for k in ks) and (ks or line.endswith("none")), line
    claims = rep.split("## The paper's claims on this run")[1].split("##")[0]
    assert "MSC-w/o-UA" in claims and evaluate.TUNED not in claims  # the claims are about the paper's five
    for c, v, _ in evaluate.claims(t2, t3):  # each claim's line carries its verdict by the interval rule
        assert any(ln.startswith(f"- {evaluate._verdict_text(v, n)}: {c} (") for ln in claims.splitlines()), c
    # the per-trial file rebuilds the tables (configuration names with "/" included)
    per, trials = evaluate.read_per_trial(tmp_path / "per_trial.npz")
    assert set(per) == set(methods) | set(variants) | {evaluate.TUNED} and "MSC-w/o-UA" in per
    assert list(trials["scenario"]) == list(res["Ours"].trials.scenarios)
    assert np.array_equal(per["Ours"]["success"], mt.evaluate_trials(
        res["Ours"].rec, res["Ours"].crec, res["Ours"].trials.directions, res["Ours"].time_limits)["success"])
    again = evaluate.table2(per, methods, n, info)
    for m in methods:
        for k in ("r_succ", "f_peak", "e_v"):
            assert again["methods"][m][k]["mean"] == pytest.approx(t2["methods"][m][k]["mean"]), (m, k)
            assert again["methods"][m][k]["ci"] == pytest.approx(t2["methods"][m][k]["ci"]), (m, k)
    assert open(tmp_path / "table2.csv").readline().startswith("method,metric,unit,mean,std,paper_mean")


def test_tuned_vs_nominal_by_hand():
    """Per-trial results of 200 paired trials: tuned better on e_v (0.05 lower on each trial), worse on f_peak
    (2 N higher), the same on m_stab, 10 points more successes, no successful trial for t_complete."""
    from eval.evaluate import compare, summaries, tuned_vs_nominal
    from uasc_jax.evaluation import stats as st

    rng = np.random.default_rng(0)
    n = 200
    nom = {k: rng.normal(1.0, 0.1, n) for k in mt.METRICS if k not in mt.RATES}
    tun = {k: v.copy() for k, v in nom.items()}
    tun["e_v"] = nom["e_v"] - 0.05 + rng.normal(0, 0.01, n)
    tun["f_peak"] = nom["f_peak"] + 2.0 + rng.normal(0, 0.1, n)
    nom["success"] = np.arange(n) % 10 != 0  # 90 %
    tun["success"] = np.ones(n, bool)  # 100 %: 20 discordant pairs, all one way
    for d in (nom, tun):
        d["slip_phases"], d["support_phases"] = np.zeros(n), np.full(n, 10.0)
    nom["t_complete"] = tun["t_complete"] = np.full(n, np.nan)
    for d in (nom, tun):  # the failure rules' flags (the table's comparison covers them too)
        d.update({r: ~d["success"] if r == "timeout" else np.zeros(n, bool) for r in outcome.FAILURE_RULES})
    p = {k: 0.5 for k in mt.METRICS}
    out = tuned_vs_nominal(summaries(nom, mt.METRICS), summaries(tun, mt.METRICS), compare(tun, nom, p))
    assert out["r_succ"]["verdict"] == "better" and out["r_succ"]["diff"] == pytest.approx(10.0)
    assert out["r_succ"]["p"] == pytest.approx(2 * 0.5**20)  # McNemar's, not the given p
    assert out["f_peak"]["verdict"] == "worse" and out["f_peak"]["ci"][0] > 1.9 and out["f_peak"]["p"] == 0.5
    assert out["e_v"]["verdict"] == "better" and out["e_v"]["ci"][1] < -0.04
    assert out["m_stab"]["verdict"] == "inside the noise" and out["m_stab"]["ci"] == [0.0, 0.0]
    assert out["t_complete"]["verdict"] is None and out["t_complete"]["tuned"] is None
    assert out["e_v"]["nominal"] == pytest.approx(st.summary(nom, "e_v")["mean"])


def test_breakdown_by_course_by_hand():
    from eval.evaluate import breakdown

    per = {"success": np.array([True, False, True, True]), **{k: np.zeros(4, bool) for k in outcome.FAILURE_RULES}}
    per["slip"][1] = True
    out = breakdown(per, ["forward", "s_bend", "forward", "s_bend"])
    assert list(out) == ["forward", "s_bend"]
    assert out["forward"] == {"trials": 2, "r_succ": 100.0, "failures": dict.fromkeys(outcome.FAILURE_RULES, 0)}
    assert out["s_bend"]["r_succ"] == 50.0 and out["s_bend"]["failures"]["slip"] == 1
    with pytest.raises(ValueError, match="3 labels for 4 trials"):
        breakdown(per, ["forward"] * 3)


def test_authority_pattern_by_hand():
    from eval.evaluate import authority_pattern

    t = np.arange(1000) / HZ
    prog = np.clip(0.25 * (t - 1.0), 0.0, None)  # 0.25 m/s from 1 s: asphalt, section, obstacles, after
    alpha = np.where((prog >= 0.8) & (prog < 3.0), 0.3, 0.6)  # low through the section and the obstacle zone
    alpha[prog >= 3.8] = 0.2  # past the finish line (the person stands): not part of "after"
    flat = np.full(1000, 0.5)
    short = prog.copy()
    short[:] = np.minimum(prog, 1.0)  # never reaches the obstacle zone: not counted
    pat = authority_pattern(np.stack([alpha, flat, alpha]), np.stack([prog, prog, short]), ["rough", "blocks", "rough"])
    assert pat["n"] == 2 and pat["n_trials"] == 3
    assert pat["section_lower"] == 1 and pat["obstacle_lower"] == 1 and pat["recovers"] == 1
    assert pat["mean_section_minus_asphalt"] == pytest.approx(-0.15)
    assert pat["mean_after_minus_low"] == pytest.approx(0.15)


def test_representative_trial_is_the_one_nearest_the_median_pattern():
    from eval.evaluate import representative_trial

    rows = np.array([[-0.3, -0.3, 0.3], [-0.1, -0.12, 0.05], [0.1, 0.0, -0.2], [-0.12, -0.1, 0.04], [-0.11, -0.11, 0.06]])
    # medians -0.11, -0.11, 0.05: row 4 is 0 + 0 + 0.01 away, row 1 0.01 + 0.01 + 0, row 3 0.01 + 0.01 + 0.01
    assert representative_trial(rows) == 4
    assert representative_trial(rows[:1]) == 0
    assert representative_trial(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])) == 0  # ties: the lower index


def test_people_stand_at_the_finish_line_and_robots_stay_on_the_terrain(trace_results):
    """In the closed loop (the shared trace: every method, every scenario, 14 s): a robot that crosses
    the course's finish line (`terrain.COURSE_FINISH_M`) has a person who stands from then on (labels
    ambiguous 0.5 s later, zero desired speed 1 s later), and it neither falls nor comes within 0.3 m
    of the terrain's edge for the rest of the trial (before the finish line people walked on and led
    robots off the edge)."""
    from uasc_jax.envs import terrain

    edge = 4.5  # TerrainConfig.half_extent_m
    crossed = 0
    for name, r in trace_results["res"].items():
        prog = outcome.progress(r.rec, r.trials.directions)
        for b in range(prog.shape[0]):
            over = np.nonzero(prog[b] >= terrain.COURSE_FINISH_M)[0]
            # crossed standing, with at least 1.5 s of the trace left to watch
            if len(over) == 0 or r.rec.fallen[b, : over[0]].any() or over[0] + 75 > prog.shape[1]:
                continue
            crossed += 1
            k = over[0]
            assert r.rec.label.ambiguous[b, k + 25:].all(), (name, b)
            assert np.abs(r.rec.label.v_d[b, k + 50:]).max() < 0.02, (name, b)
            assert not r.rec.fallen[b, k:].any(), (name, b)
            xy = np.asarray(r.rec.base_pos)[b, k:, :2]
            assert np.abs(xy).max() < edge - 0.3, (name, b, np.abs(xy).max())
    assert crossed >= 3  # 7 here: forward, backward and S-bend trials of several methods get there within 14 s


def test_render_draws_a_trace_trial_with_its_force_and_authority(trace_results, tmp_path):
    """eval/render.py on Ours' forward trial of the shared trace (records carry qpos): the frames follow
    the robot, a force's arrow and the authority bar change the picture, and the MP4 reads back with
    every frame; bad arguments are refused before anything is simulated."""
    from eval import render
    from uasc_jax.envs.go2_model import HANDLE_GRIP
    from uasc_jax.evaluation import scenarios as sc

    with pytest.raises(SystemExit):
        render.main(["--out", str(tmp_path / "x.mp4"), "--scenario", "sideways"])
    with pytest.raises(SystemExit):
        render.main(["--out", str(tmp_path / "x.mp4"), "--fps", "7"])
    with pytest.raises(SystemExit):
        render.main(["--out", str(tmp_path / "x.gif")])
    # the GL backend is checked before anything is simulated; a failure names the package to install
    import mujoco

    def no_gl(*a, **k):
        raise RuntimeError("OSMesaCreateContextExt")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mujoco, "GLContext", no_gl)
        mp.setenv("MUJOCO_GL", "osmesa")
        with pytest.raises(RuntimeError, match="MUJOCO_GL=osmesa .*apt-get install libosmesa6.*MUJOCO_GL=egl"):
            render.check_gl()
        assert render.main(["--out", str(tmp_path / "x.mp4")]) == 2  # refused at once, nothing simulated
    r = trace_results["res"]["Ours"]
    i = list(r.trials.scenarios).index("forward")
    import jax

    rec = jax.tree_util.tree_map(lambda x: np.asarray(x)[i], r.rec)
    np.testing.assert_allclose(rec.qpos[:, :3], rec.base_pos, atol=1e-6)  # the recorded qpos is the robot's
    env = sc.course_env(1.0)
    m_b, axes = sc.course_model(env, r.trials.take([i]))
    m = render.course_mj_model(env, m_b, axes)
    assert not np.array_equal(m.hfield_data, env.mj_model.hfield_data)  # the trial's own course
    k = int(4.2 * HZ)  # inside the 45 N pull (TRACE_PULL: 4.0-4.4 s; the person may hold against it)
    sl = slice(k - 100, k + 1)
    alpha, crit = r.crec["alpha_eff"][i][sl], r.crec["critical"][i][sl]
    try:
        fr = list(render.frames(m, rec.qpos[sl], rec.wrench[sl], alpha, crit, rec.waist[sl], HANDLE_GRIP, 160, 120, 20))
    except Exception as e:  # noqa: BLE001 - a machine without any OpenGL platform
        if "OpenGL" in repr(e) or "EGL" in repr(e) or "gl" in type(e).__name__.lower():
            pytest.skip(f"no offscreen OpenGL context here: {e!r}")
        raise
    assert len(fr) == 6 and fr[0].shape == (120, 160, 3) and fr[0].dtype == np.uint8
    assert np.abs(fr[-1].astype(int) - fr[0]).mean() > 1.0  # 2 s of walking: the picture moves
    one = (rec.qpos[[k]], rec.waist[[k]])

    def single(wrench, a):
        return next(render.frames(m, one[0], wrench, np.asarray([a]), np.asarray([False]), one[1], HANDLE_GRIP, 160, 120))

    base = single(np.zeros((1, 6)), 0.5).astype(int)
    # lit for a still frame: not dark, the trunk's light grey stands out, the ground's checker shows
    assert base.mean() > 60, base.mean()
    light_grey = (base.min(-1) > 150) & (np.ptp(base, axis=-1) < 40)
    assert light_grey.mean() > 0.003, light_grey.mean()
    assert base[-30:].std() > 5
    pull = np.zeros((1, 6))
    pull[0, 1] = 40.0  # 40 N sideways: an 0.8 m arrow from the grip
    assert np.abs(single(pull, 0.5) - base).sum() > 200 * 3  # the force arrow is drawn
    assert np.abs(single(np.zeros((1, 6)), 1.0) - base).sum() > 100 * 3  # the bar shows alpha~
    with pytest.raises(ValueError, match="wrench has shape"):
        next(render.frames(m, one[0], np.zeros((2, 6)), np.zeros(1), np.zeros(1, bool), one[1], HANDLE_GRIP))
    path = str(tmp_path / "trial.mp4")
    assert render.write_mp4(path, iter(fr), 25) == 6
    import imageio_ffmpeg

    g = imageio_ffmpeg.read_frames(path)
    assert next(g)["size"] == (160, 120) and sum(1 for _ in g) == 6


def test_shared_courses_and_parameters_equal_the_per_row_ones():
    """The protocol builds each trial's course and each configuration's parameters once and gathers them over
    its batch rows (`course_model(rows=)`, `stack_params(rows=)`): the same arrays as building every row."""
    import jax

    from uasc_jax.config import ConfigError
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models import checkpoint as ck

    ts = sc.trial_set(["forward", "leftward"], 2, range(8), seed=0)  # 4 trials, 4 distinct courses
    env = sc.course_env(0.2)
    rows = np.array([0, 1, 2, 3, 0, 1, 2, 3, 3])  # two configurations' rows + one padding row
    m_rows, ax_rows = sc.course_model(env, ts, rows=rows)
    m_each, ax_each = sc.course_model(env, ts.take(rows))
    assert jax.tree_util.tree_structure(ax_rows) == jax.tree_util.tree_structure(ax_each)
    for a, b in zip(jax.tree_util.tree_leaves(m_rows), jax.tree_util.tree_leaves(m_each)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert m_rows.hfield_data.shape[0] == len(rows) and m_rows.geom_pos.shape[0] == len(rows)
    assert not np.array_equal(np.asarray(m_rows.hfield_data[0]), np.asarray(m_rows.hfield_data[1]))
    with pytest.raises(ConfigError, match="rows must index"):
        sc.course_model(env, ts, rows=[0, 4])
    with pytest.raises(ConfigError, match="rows must index"):
        sc.course_model(env, ts, rows=[])
    model = ck.load_default("full")
    plist = [protocol._entry_params(n, model, None, None) for n in ("FOG", "Ours")]
    which = np.array([0, 1, 1, 0])
    got, want = sh.stack_params(plist, rows=which), sh.stack_params([plist[i] for i in which])
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        assert a.shape == b.shape and a.dtype == b.dtype and a.weak_type == b.weak_type
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not all(np.array_equal(np.asarray(a[0]), np.asarray(a[1])) for a in jax.tree_util.tree_leaves(got))


def test_grouped_batch_runs_each_group_with_its_own_parameters():
    """`protocol._batched` with groups: rows as G consecutive groups, group g under parameter pytree g, with
    the model's unbatched leaves left whole; the per-row form's values with the pytrees repeated; a batch
    that does not split into the groups is named."""
    import jax
    import jax.numpy as jnp

    from uasc_jax.evaluation import protocol

    def one(p, m, x, y):
        return {"a": jnp.tanh(p["w"] @ x + m["bias"]) * m["scale"], "b": y * p["k"]}

    rng = np.random.default_rng(0)
    G, R = 3, 4
    ps = {"w": jnp.asarray(rng.normal(size=(G, 5, 6)), jnp.float32), "k": jnp.arange(G, dtype=jnp.float32) + 1.0}
    m = {"bias": jnp.asarray(rng.normal(size=(G * R, 5)), jnp.float32), "scale": jnp.float32(2.0)}
    m_axes = {"bias": 0, "scale": None}
    x = jnp.asarray(rng.normal(size=(G * R, 6)), jnp.float32)
    y = jnp.arange(G * R, dtype=jnp.float32)
    got = jax.jit(protocol._batched(one, m_axes, 2, G))(ps, m, x, y)
    per_row = jax.tree_util.tree_map(lambda v: jnp.repeat(v, R, axis=0), ps)
    want = jax.jit(protocol._batched(one, m_axes, 2, None))(per_row, m, x, y)
    assert got["a"].shape == (G * R, 5) and got["b"].shape == (G * R,)
    np.testing.assert_allclose(np.asarray(got["a"]), np.asarray(want["a"]), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(got["b"]), np.repeat(np.arange(G) + 1.0, R) * np.arange(G * R))
    with pytest.raises(ValueError, match="a batch of 11 rows does not split into 3 groups"):
        protocol._batched(one, m_axes, 2, G)(ps, {"bias": m["bias"][:11], "scale": m["scale"]}, x[:11], y[:11])


def test_ungrouped_protocol_gives_every_row_its_configurations_parameters(monkeypatch):
    """`run_configs(grouped=False)`: the parameters one copy per batch row, configuration-major as the rows,
    each the grouped call's pytree of its configuration, and the chunk built without groups (what is compiled
    is captured, nothing is run)."""
    import jax

    from uasc_jax.evaluation import protocol

    seen = {}

    class Captured(Exception):
        pass

    def capture(env, ctrl, m_axes, chunk_ticks, mesh, params, m_b, inputs, groups=None, fault_spec=None):
        seen[groups] = (params, len(inputs[0]))
        raise Captured

    monkeypatch.setattr(protocol, "compiled_chunk_fns", capture)
    for grouped in (True, False):
        with pytest.raises(Captured):
            protocol.run_configs(["FOG", "Ours"], ["forward", "leftward"], 1, grouped=grouped)
    (pg, rows_g), (pr, rows_r) = seen[2], seen[None]
    assert rows_g == rows_r == 4  # 2 configurations x (2 scenarios x 1 trial)
    for a, b in zip(jax.tree_util.tree_leaves(pg), jax.tree_util.tree_leaves(pr)):
        assert np.shape(a)[0] == 2 and np.shape(b)[0] == 4
        np.testing.assert_array_equal(np.repeat(np.asarray(a), 2, axis=0), np.asarray(b))
    ws = [np.asarray(x) for x in jax.tree_util.tree_leaves(pg)]
    assert any(not np.array_equal(w[0], w[1]) for w in ws)  # the two configurations' parameters differ


def test_a_second_protocol_call_reuses_the_compiled_chunk(trace_results):
    """`protocol.compiled_chunk_fns`: the trace's call again (one chunk of it) neither traces nor compiles
    (its compile phase under 2 % of the first's) and gives the first chunk's records bit for bit; the chunk
    reuses the buffers of the state it is given; a controller recording other inputs, another chunk
    length or another precision is another key."""
    import jax
    from conftest import TRACE_S, trace_arguments

    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    args, kwargs = trace_arguments()
    first = trace_results["res"]["Ours"]
    again = protocol.run_configs(*args, **{**kwargs, "horizon_s": protocol.CHUNK_S})
    assert again["Ours"].phase_s["compile"] < 0.02 * first.phase_s["compile"], (again["Ours"].phase_s, first.phase_s)
    for name in trace_results["methods"]:
        a, b = trace_results["res"][name], again[name]
        T = jax.tree_util.tree_leaves(b.rec)[0].shape[1]
        assert T * round(TRACE_S / protocol.CHUNK_S) == jax.tree_util.tree_leaves(a.rec)[0].shape[1]
        for x, y in zip(jax.tree_util.tree_leaves(a.rec), jax.tree_util.tree_leaves(b.rec)):
            np.testing.assert_array_equal(np.asarray(x)[:, :T], np.asarray(y), err_msg=name)
        for k in b.crec:
            np.testing.assert_array_equal(np.asarray(a.crec[k])[:, :T], np.asarray(b.crec[k]), err_msg=f"{name} {k}")
    # the chunk writes its new state into the buffers of the state it was given (donated): all of it aliased
    init_c, chunk_c = next(reversed(protocol._COMPILED.values()))
    state_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(init_c.out_info))
    assert chunk_c.memory_analysis().alias_size_in_bytes == state_bytes > 0
    env = sc.course_env(protocol.CHUNK_S, **kwargs["env_overrides"])
    ts = sc.trial_set(["forward"], 1, protocol.operator_set("heldout"), 3)
    m_b, axes = sc.course_model(env, ts)
    base = (env, sh.SharedController(env, "full"), axes, 100, None, (m_b,))
    key = protocol._memo_key(*base)
    assert key == protocol._memo_key(*base[:1], sh.SharedController(env, "full"), *base[2:])
    assert key != protocol._memo_key(base[0], sh.SharedController(env, "full", record_inputs=True), *base[2:])
    assert key != protocol._memo_key(*base[:3], 50, *base[4:])
    assert key != protocol._memo_key(sc.course_env(1.0, **kwargs["env_overrides"]), *base[1:])
    with jax.default_matmul_precision("default"):
        assert key != protocol._memo_key(*base)


def test_a_configuration_alone_and_in_a_mixed_batch_agree_within_the_interval(trace_results):
    """Outcomes of single trials may change with the batch they share (float rounding in batched kernels grows
    in the chaotic closed loop), rates do not beyond their noise: Ours alone (a batch of nothing but Ours, one
    copy in each of the trace's nine row groups: the same shape, so the trace's compiled chunk runs it) and
    `full` (the same configuration in another row group of the mixed trace batch) succeed and fall at rates
    inside the 95 % Wilson interval of Ours' rate in the mixed batch, on the same paired trials, at the
    trace's seed and at a second one."""
    from conftest import trace_arguments

    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import stats as st

    args, kwargs = trace_arguments()
    copies = [(f"ours{i}", "Ours") for i in range(len(args[0]))]

    def per(r):
        return mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)

    for seed in (kwargs["seed"], kwargs["seed"] + 1):
        kw = dict(kwargs, seed=seed)
        mixed = trace_results["res"] if seed == kwargs["seed"] else protocol.run_configs(*args, **kw)
        alone = protocol.run_configs(copies, *args[1:], **kw)
        assert alone["ours0"].phase_s["compile"] < 0.02 * trace_results["res"]["Ours"].phase_s["compile"]  # one program
        assert tuple(alone["ours0"].trials.seeds) == tuple(mixed["Ours"].trials.seeds)
        ref = per(mixed["Ours"])
        n = len(ref["success"])
        for name, other in [(c, per(alone[c])) for c, _ in copies] + [("full", per(mixed["full"]))]:
            for k in ("success", "fall"):
                lo, hi = st.wilson_ci(int(ref[k].sum()), n)
                assert lo <= 100.0 * other[k].mean() <= hi, (seed, name, k, other[k], ref[k])
            assert np.isfinite(other["f_peak"]).all() and len(other["f_peak"]) == n
