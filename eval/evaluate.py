"""Batch evaluation of the five methods (Table II) and the ablation variants (Table III), with intervals.

    python -m eval.evaluate --out DIR [--trials-per-scenario N|auto] [--methods ...] [--variants ...]
                            [--scenarios ...] [--seed S] [--operators heldout|ood] [--params DIR]
                            [--params-set gradient|es|random_search] [--course KNOB=VALUE ...]
                            [--baseline-params FILE]

The paper's protocol (Sec. VI-C): every method and variant runs the same trials (the chosen
scenarios x N, paired by seed: the same operator, course, slick patches, obstacles and random
streams), held-out operators by default (`--operators ood`: the out-of-distribution people), as
batched closed-loop rollouts. Metrics (Sec. VI-D, `uasc_jax.evaluation.metrics`) and the failure rules
with 95 % intervals, every method's paired difference to Ours (McNemar for success and the failure
rules), the paper's Wilcoxon test with Holm's correction, and the paper's claims judged by the intervals
(`uasc_jax.evaluation.stats`, docs/evaluation.md). `--trials-per-scenario auto` (the default): 2 per
scenario on a CPU (the main job, about 5 minutes on 2 cores after the install), 200 on a GPU (1000 paired trials a method).

Writes into DIR: table2.{json,csv,md}, table3.{json,csv,md} (ours beside the paper's), report.md,
per_trial.npz (every configuration's per-trial results), fig2.png (per scenario: handle force, base
velocity, right-front toe), fig3.png (normalised categories with intervals), fig4.png (forward base
velocity per method), fig5.png + trace_fig5.json (confidence, risk and authority over Ours' representative
trial), fig6.png (ablation trend with intervals), fig7.png (box plots over trials, each mean's interval).
table2.json's `by_course` has each Table II method's success and failures per scenario and course section.

`--params DIR` (a train/tune.py output): Ours with DIR/tune.json's tuned values (risk weights, lambda
gains, beta, k_a; the gradient run's, or `--params-set`'s tuner's) runs as one more Table II row,
"Ours (tuned)", on the same paired trials beside the nominal methods; table2.json's `tuned_vs_nominal`
and the report say on which metrics it is better or worse than nominal Ours, by the paired interval. `--course` runs every configuration on another course
(`terrain.CourseConfig`), `--baseline-params` takes the baselines' gains from a file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

CPU_TRIALS = 2  # per scenario on a CPU (`--trials-per-scenario auto`): the CPU-sized main job
GPU_TRIALS = 200  # per scenario on a GPU or TPU: 1000 paired trials per method
TUNED = "Ours (tuned)"  # the Table II row of `--params DIR`


def _names(s, allowed, what):
    if s is None:
        return list(allowed)
    if s.strip().lower() == "none":
        return []
    out = [x.strip() for x in s.split(",") if x.strip()]
    bad = [x for x in out if x not in allowed]
    if bad:
        raise ValueError(f"{what} {bad} not allowed: expected names from {list(allowed)} (comma-separated) or 'none'")
    return out


def trials_per_scenario(value: str, backend: str) -> int:
    """`--trials-per-scenario`: a positive integer, or "auto": CPU_TRIALS on a CPU, GPU_TRIALS on an
    accelerator (backend: `jax.default_backend()`)."""
    from uasc_jax.cli import trials_per_scenario as parse

    return parse(value, backend, CPU_TRIALS, GPU_TRIALS)


def course_and_baseline(course_items, baseline_path):
    """(`terrain.CourseConfig` or None, baseline parameters dict or None) of `--course` and
    `--baseline-params`; errors name the flag and what is wrong."""
    from uasc_jax.config import ConfigError
    from uasc_jax.control import shared as sh
    from uasc_jax.envs import terrain

    course = None
    if course_items:
        grid = terrain.parse_course_items(course_items)
        many = [k for k, v in grid.items() if len(v) != 1]
        if many:
            raise ConfigError(f"--course {many}: one value per knob (train/calibrate_world.py sweeps several)")
        course = terrain.CourseConfig(**{k: v[0] for k, v in grid.items()})
    baseline = None
    if baseline_path is not None:
        if not os.path.isfile(baseline_path):
            raise ConfigError(f"--baseline-params {baseline_path!r}: no such file")
        baseline = sh.load_baseline_params(baseline_path)
    return course, baseline


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("eval.evaluate", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--trials-per-scenario", default="auto",
                    help=f"trials per scenario and method, or 'auto' (the default): {CPU_TRIALS} on a CPU, "
                         f"{GPU_TRIALS} on a GPU (the paper's: 30)")
    ap.add_argument("--methods", default=None, help="comma-separated Table II methods (default: all five)")
    ap.add_argument("--variants", default=None, help="comma-separated Table III variants (default: all five; 'none')")
    ap.add_argument("--scenarios", default=None, help="comma-separated scenarios (default: all five)")
    ap.add_argument("--seed", type=int, default=0, help="trial seed (default 0; the tuning seed 777 is refused)")
    ap.add_argument("--operators", default="heldout", choices=("heldout", "ood"),
                    help="held-out pool operators (8, 9) or the out-of-distribution set (10-19)")
    ap.add_argument("--chunk-s", type=float, default=2.0, help="simulated seconds per compiled chunk (default 2)")
    ap.add_argument("--params", default=None, metavar="DIR",
                    help="train/tune.py output directory: Ours with its tune.json 'tuned' values (risk weights, "
                         "lambda gains, beta, k_a) runs as one more Table II row, 'Ours (tuned)', against nominal Ours")
    ap.add_argument("--params-set", default="gradient", choices=("gradient", "es", "random_search"),
                    help="which of --params DIR's tuned sets runs as 'Ours (tuned)': the gradient run's ('tuned', "
                         "default), ES's or random search's")
    ap.add_argument("--course", action="append", default=[], metavar="KNOB=VALUE",
                    help="run every configuration on another course: a terrain.CourseConfig knob and one value "
                         "(repeatable; e.g. slick_frac=0.45, clearance_m=0.1:0.25; the world calibration's "
                         "train/calibrate_world.py sweeps them)")
    ap.add_argument("--baseline-params", default=None, metavar="FILE",
                    help="the baselines' parameters (FOG gain, FASC / MSC-w/o-UA alpha) from FILE, a JSON like "
                         "uasc_jax/control/baseline_params.json (default: that file)")
    ap.add_argument("--horizon-s", type=float, default=None,
                    help="simulate at most this long (default: the longest time limit; shorter: a smoke run)")
    args = ap.parse_args(argv)
    from uasc_jax import sharding

    sharding.init_distributed()  # UASC_DISTRIBUTED=1: one of several processes (before any JAX array exists)

    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import scenarios as sc

    methods = _names(args.methods, sh.METHODS, "methods")
    variants = _names(args.variants, sh.VARIANTS, "variants")
    scenarios = _names(args.scenarios, tuple(sc.SCENARIOS), "scenarios")
    if methods and "Ours" not in methods:
        raise ValueError("--methods must include Ours (every method is tested against it)")
    if not methods and not variants:
        raise ValueError("nothing to evaluate: --methods and --variants are both empty")
    trials_per_scenario(args.trials_per_scenario, "cpu")  # a malformed value fails before JAX starts
    course, baseline = course_and_baseline(args.course, args.baseline_params)
    if not scenarios:
        raise ValueError("--scenarios is empty")

    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta
    from uasc_jax.evaluation import protocol

    configs = methods + [v for v in variants if v not in methods]
    tuned = None
    if args.params is not None:
        from uasc_jax import tuning

        if "Ours" not in methods:
            raise ValueError("--params compares tuned Ours with nominal Ours: --methods must include Ours")
        tuned = tuning.load_tuned(args.params, args.params_set)
        configs = configs + [(TUNED, "Ours", None, lambda p: tuning.apply_tuned(p, args.params, args.params_set)[0])]
        methods = methods + [TUNED]
    import jax

    cache.enable_compilation_cache()
    t0 = time.time()
    backend = jax.default_backend()
    tps = trials_per_scenario(args.trials_per_scenario, backend)
    n_trials = tps * len(scenarios)
    print(f"evaluating {len(configs)} configurations x {n_trials} paired trials ({len(scenarios)} scenarios x "
          f"{tps}{' (auto on ' + backend + ')' if str(args.trials_per_scenario).lower() == 'auto' else ''}, "
          f"{args.operators} operators) as one batch on {jax.device_count()} {backend} device(s); "
          "its rollout chunk compiles once (about 2 minutes on a 2-core CPU) ...", file=sys.stderr, flush=True)
    bar = Progress(1, "rollout", unit="chunk")

    if course is not None:  # every configuration on that course (an entry's fifth element)
        configs = [(c, c, None, None, course) if isinstance(c, str) else tuple(c) + (course,) for c in configs]
    res = protocol.run_configs(configs, scenarios, tps, args.operators, args.seed, baseline=baseline,
                               chunk_s=args.chunk_s, horizon_s=args.horizon_s,
                               progress=lambda done, total, label: bar.update(done, label, total))
    bar.close()
    phases = dict(next(iter(res.values())).phase_s)
    info = meta(["eval.evaluate"] + argv, seed=args.seed, wall_s=time.time() - t0, operators=args.operators,
                scenarios=scenarios, trials_per_scenario=tps, tuned_params=tuned, phase_s=phases,
                course=None if course is None else dataclasses.asdict(course), baseline_params=baseline)
    if not sharding.is_writer():  # a multi-process run: process 0 writes the results
        return 0
    t_out = time.time()
    summary = write_outputs(args.out, res, methods, variants, info)
    phases["tables_figures"] = time.time() - t_out
    print(_console_table(summary), file=sys.stdout)
    print(f"report: {os.path.join(args.out, 'report.md')} ({time.time() - t0:.0f} s: "
          + ", ".join(f"{k} {v:.0f} s" for k, v in phases.items()) + ")", file=sys.stderr)
    return 0


def write_outputs(out_dir, res, methods, variants, info) -> dict:
    """Tables, trace_fig5.json, figures and report.md of the results `res` ({config: Result},
    `protocol.run_configs`) into out_dir. Returns {"table2": .., "table3": ..} (those written)."""
    from uasc_jax.cli import write_json
    from uasc_jax.evaluation import metrics as mt

    os.makedirs(out_dir, exist_ok=True)
    per = {name: mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits) for name, r in res.items()}
    trials = next(iter(res.values())).trials  # the same paired trials for every configuration
    n_trials = len(trials)
    write_per_trial(os.path.join(out_dir, "per_trial.npz"), per, trials)
    summary = {}
    if methods:
        t2 = table2(per, methods, n_trials, info)
        t2["by_course"] = {m: {"scenario": breakdown(per[m], trials.scenarios),
                               "section": breakdown(per[m], trials.sections)} for m in methods}
        t2["intent_offline"] = intent_offline()
        t2["intent_by_course_part"] = {m: mt.intent_by_course_part(res[m].rec, res[m].crec, trials.directions,
                                                                   trials.sections,
                                                                   split_s=t2["intent_offline"]["course_horizon_s"])
                                       for m in methods}
        write_json(os.path.join(out_dir, "table2.json"), t2)
        _write_table2_text(t2, out_dir)
        summary["table2"] = t2
    if variants:
        t3 = table3(per, variants, n_trials, info)
        write_json(os.path.join(out_dir, "table3.json"), t3)
        _write_table3_text(t3, out_dir)
        summary["table3"] = t3
    fig5 = None
    if "Ours" in res:
        fig5 = trace_fig5(res["Ours"], info)
        write_json(os.path.join(out_dir, "trace_fig5.json"), fig5)
    from eval import figures

    figures.draw_all(out_dir, res, per, summary, fig5)
    _write_report(out_dir, summary, per, fig5, info)
    return summary


def intent_offline() -> dict:
    """The shipped full intent model's offline accuracy, beside which the closed loop's acc_mu is read:
    {"acc_mu", "n_samples"} on all its held-out episodes (`model.json` report: held-out operators 8, 9 on the
    intent data's own seeds: walker, terrain-patch and course episodes), "course_acc_mu" on the held-out
    course episodes alone (`closed_loop.json` course_after; None without them), "data_fingerprint"."""
    import json

    from uasc_jax.models import checkpoint as ck

    info = ck.load_default("full").info
    course = None
    path = os.path.join(ck.DEFAULTS_DIR, "closed_loop.json")
    if os.path.isfile(path):
        with open(path) as f:
            course = json.load(f).get("course_after", {}).get("acc_mu")
    h = info.get("data_config", {}).get("course_horizon_s") if course is not None else None
    return {"acc_mu": float(info["report"]["acc_mu"]), "n_samples": int(info["report"]["n_samples"]),
            "course_acc_mu": None if course is None else float(course),
            "course_horizon_s": None if h is None else float(h), "data_fingerprint": info.get("data_fingerprint")}


def write_per_trial(path, per, trials) -> None:
    """Every configuration's per-trial results (`metrics.evaluate_trials`) as `CONFIG/KEY` arrays [B],
    with the trials' scenario, section, operator and seed: the tables can be recomputed from it."""
    import numpy as np

    from uasc_jax.cli import write_npz

    arrays = {f"{c}/{k}": np.asarray(v) for c, d in per.items() for k, v in d.items()}
    arrays.update({"trials/scenario": np.asarray(trials.scenarios), "trials/section": np.asarray(trials.sections),
                   "trials/operator": np.asarray(trials.operators), "trials/seed": np.asarray(trials.seeds)})
    write_npz(path, arrays)


def read_per_trial(path) -> tuple:
    """({configuration: {key: array [B]}}, {"scenario", "section", "operator", "seed": array [B]}) from a
    `per_trial.npz` (`write_per_trial`). Keys are split at their last "/" (configuration names such as
    MSC-w/o-UA hold one; result keys never do)."""
    import numpy as np

    per, trials = {}, {}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            config, k = key.rsplit("/", 1)
            (trials if config == "trials" else per.setdefault(config, {}))[k] = z[key]
    return per, trials


# ------------------------------------------------------------------------------------------------
# tables


def compare(per_a: dict, per_ref: dict, p: dict) -> dict:
    """{metric or failure rule: `stats.paired_diff`} of configuration a against the reference on the same
    trials: diff a - ref with its paired 95 % interval and p (McNemar's for r_succ and the failure rules,
    the given Wilcoxon p otherwise)."""
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import outcome
    from uasc_jax.evaluation import stats as st

    return {k: st.paired_diff(per_a, per_ref, k, p.get(k)) for k in mt.METRICS + outcome.FAILURE_RULES}


def summaries(per_trial: dict, metrics) -> dict:
    """{metric: `stats.summary`} (mean, std, 95 % interval, n) of one configuration's trials."""
    from uasc_jax.evaluation import stats as st

    return {k: st.summary(per_trial, k) for k in metrics}


def table2(per, methods, n_trials, info) -> dict:
    """Table II of the methods' per-trial results `per` (`metrics.evaluate_trials`): every metric with its
    95 % interval, every method's paired difference to Ours (`diff_vs_ours`), the Wilcoxon p of the
    paper (`p_values`) and Holm's correction of them over the table (`p_holm`), failure counts and rates."""
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import outcome
    from uasc_jax.evaluation import stats as st

    pv = mt.p_values({m: per[m] for m in methods}) if len(methods) > 1 else {}
    out = {"methods": {m: summaries(per[m], mt.METRICS) for m in methods},
           "p_values": pv, "p_holm": st.holm_table(pv),
           "diff_vs_ours": {m: compare(per[m], per["Ours"], pv[m]) for m in methods if m != "Ours"},
           "trials_per_method": n_trials, "units": mt.METRIC_UNITS, "confidence": st.CONFIDENCE,
           "failures": {m: mt.failure_counts(per[m]) for m in methods},
           "failure_rates": {m: summaries(per[m], outcome.FAILURE_RULES) for m in methods},
           "paper": {m: {k: ({"mean": v[0], "std": v[1]} if v[1] is not None else v[0]) for k, v in d.items()}
                     for m, d in mt.PAPER_TABLE2.items()},
           "meta": info}
    if TUNED in methods and "Ours" in methods:
        out["tuned_vs_nominal"] = tuned_vs_nominal(out["methods"]["Ours"], out["methods"][TUNED],
                                                   out["diff_vs_ours"][TUNED])
    return out


def breakdown(per_trial: dict, labels) -> dict:
    """Success and failures of one configuration's trials grouped by a per-trial label (the scenario,
    or the course's section rough / blocks): {label: {"trials", "r_succ" (%), "failures" {rule: n}}},
    labels in first-seen order."""
    import numpy as np

    from uasc_jax.evaluation import metrics as mt

    labels = np.asarray(labels)
    if len(labels) != len(per_trial["success"]):
        raise ValueError(f"{len(labels)} labels for {len(per_trial['success'])} trials")
    out = {}
    for lab in dict.fromkeys(labels.tolist()):
        sel = labels == lab
        out[str(lab)] = {"trials": int(sel.sum()), "r_succ": float(100.0 * np.mean(per_trial["success"][sel])),
                         "failures": mt.failure_counts(per_trial, sel)}
    return out


def tuned_vs_nominal(nominal: dict, tuned: dict, diffs: dict) -> dict:
    """Per Table II metric, tuned against nominal Ours on the same trials, from the table's own numbers:
    `nominal`, `tuned` ({metric: `stats.summary`}) and `diffs` ({metric: `stats.paired_diff`} of tuned -
    nominal, i.e. `diff_vs_ours[TUNED]`): {nominal, tuned (means), diff, ci (its paired 95 % interval), p
    (McNemar for r_succ, Wilcoxon otherwise), verdict}: "better" or "worse" by the metric's direction
    (`metrics.LOWER_IS_BETTER`) only when the interval excludes zero, "inside the noise" when it does not;
    None without a value on either side."""
    from uasc_jax.evaluation import metrics as mt

    out = {}
    for k in mt.METRICS:
        d = diffs[k]
        lo, hi = d["ci"]
        if d["diff"] is None or lo is None:
            verdict = None
        elif lo > 0 or hi < 0:
            verdict = "better" if (lo > 0) != (k in mt.LOWER_IS_BETTER) else "worse"
        else:
            verdict = "inside the noise"
        out[k] = {"nominal": nominal[k]["mean"], "tuned": tuned[k]["mean"], **d, "verdict": verdict}
    return out


def table3(per, variants, n_trials, info) -> dict:
    """Table III of the variants: the four metrics with their intervals, every variant's paired difference
    to `full` (`diff_vs_full`, its Wilcoxon p and Holm's correction), and the paired difference of each
    adjacent pair in the paper's order (`adjacent["a -> b"]`: a - b, earlier minus later)."""
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import outcome
    from uasc_jax.evaluation import stats as st

    ks = mt.TABLE3_METRICS
    ref = "full" if "full" in variants else None
    pv = mt.p_values({v: per[v] for v in variants}, reference=ref, metrics=ks) if ref and len(variants) > 1 else {}
    order = [v for v in mt.PAPER_TABLE3 if v in variants]
    adjacent = {}
    for a, b in zip(order, order[1:]):
        pab = mt.p_values({a: per[a], b: per[b]}, reference=b, metrics=ks)[a]
        adjacent[f"{a} -> {b}"] = {k: st.paired_diff(per[a], per[b], k, pab[k]) for k in ks}
    return {"variants": {v: summaries(per[v], ks) for v in variants},
            "p_values": pv, "p_holm": st.holm_table(pv),
            "diff_vs_full": {v: {k: st.paired_diff(per[v], per[ref], k, pv[v].get(k)) for k in ks}
                             for v in variants if ref and v != ref},
            "adjacent": adjacent, "confidence": st.CONFIDENCE,
            "trials_per_variant": n_trials, "units": {k: mt.METRIC_UNITS[k] for k in ks},
            "failures": {v: mt.failure_counts(per[v]) for v in variants},
            "failure_rates": {v: summaries(per[v], outcome.FAILURE_RULES) for v in variants},
            "paper": mt.PAPER_TABLE3, "meta": info}


def _f3(x):
    return "-" if x is None else f"{x:+.3f}"


def _value(x):
    return x["mean"] if isinstance(x, dict) else x


def _digits(k):
    from uasc_jax.evaluation import metrics as mt

    if k == "gamma":  # a confidence in [0, 1]
        return 2
    return 3 if mt.METRIC_UNITS.get(k) in ("m/s", "rad/s", "m", "m/s^2") else 1


def _fmt(x, k):
    if x is None or (isinstance(x, dict) and x["mean"] is None):
        return "-"
    digits = _digits(k)
    if isinstance(x, dict):
        return f"{x['mean']:.{digits}f} ± {x['std']:.{digits}f}" if x.get("std") is not None else f"{x['mean']:.{digits}f}"
    return f"{x:.{digits}f}"


def _fmt_ci(x, k, signed=False):
    """"mean [low, high]" of a summary or a paired difference ({"diff", "ci"})."""
    v = x.get("mean", x.get("diff"))
    lo, hi = x["ci"]
    if v is None:
        return "-"
    d = _digits(k)
    f = f"{{:+.{d}f}}" if signed else f"{{:.{d}f}}"
    return f.format(v) + ("" if lo is None else f" [{f.format(lo)}, {f.format(hi)}]")


def _write_table2_text(t2, out_dir):
    from uasc_jax.evaluation import metrics as mt

    ms = list(t2["methods"])
    pct = round(100 * t2["confidence"])
    head = "| Method | " + " | ".join(f"{k} ({mt.METRIC_UNITS[k]})" for k in mt.METRICS) + " |"
    lines = [f"Table II, simulated: mean [{pct} % interval] over {t2['trials_per_method']} paired trials per method "
             "(rates: Wilson; means: bootstrap over trials); the paper's hardware values (mean ± std) in the row "
             "below each method; * the Wilcoxon test against Ours at p < 0.05 after Holm's correction over the table",
             "", head, "|" + "---|" * (len(mt.METRICS) + 1)]
    for m in ms:
        cells = []
        for k in mt.METRICS:
            p = t2["p_holm"].get(m, {}).get(k)
            cells.append(_fmt_ci(t2["methods"][m][k], k) + ("*" if p is not None and p < 0.05 else ""))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
        if m in t2["paper"]:
            lines.append(f"| {m} (paper) | " + " | ".join(_fmt(t2["paper"][m].get(k), k) for k in mt.METRICS) + " |")
    if t2["diff_vs_ours"]:
        lines += ["", f"Paired difference to Ours (method - Ours) [{pct} % interval], p (McNemar for r_succ, Wilcoxon "
                  "otherwise, raw):", "", head, "|" + "---|" * (len(mt.METRICS) + 1)]
        for m, dd in t2["diff_vs_ours"].items():
            lines.append(f"| {m} | " + " | ".join(
                _fmt_ci(dd[k], k, signed=True) + ("" if dd[k]["p"] is None else f" p={dd[k]['p']:.2g}")
                for k in mt.METRICS) + " |")
    if t2.get("intent_by_course_part"):
        off = t2["intent_offline"]
        parts = mt.COURSE_PARTS + ("walk",) + (() if off.get("course_horizon_s") is None else ("walk_early", "walk_late"))
        lines += ["", f"The intent estimate by course part: acc_mu (%, pooled over unambiguous samples) and gamma "
                  f"[{pct} % interval over trials]; the full model's offline held-out acc_mu is {off['acc_mu']:.1f} % "
                  f"({off['n_samples']} samples)" + ("" if off["course_acc_mu"] is None else
                                                     f", {off['course_acc_mu']:.1f} % on its held-out course episodes")
                  + ("" if off.get("course_horizon_s") is None else
                     f"; walk_early / walk_late: the walk's samples up to {off['course_horizon_s']:g} s of trial time "
                     "(the length of the trials its course episodes were cut from) and after")
                  + ":", "",
                  "| Method | " + " | ".join(f"{p} acc_mu | {p} gamma" for p in parts) + " |",
                  "|" + "---|" * (2 * len(parts) + 1)]
        for m, d in t2["intent_by_course_part"].items():
            lines.append(f"| {m} | " + " | ".join(f"{_fmt_ci(d[p]['acc_mu'], 'acc_mu')} | {_fmt_ci(d[p]['gamma'], 'gamma')}"
                                                    for p in parts) + " |")
    with open(os.path.join(out_dir, "table2.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    rows = ["method,metric,unit,mean,std,paper_mean,paper_std,p_vs_ours,ci_low,ci_high,n,diff_vs_ours,"
            "diff_ci_low,diff_ci_high,diff_p,p_holm"]
    for m in ms:
        for k in mt.METRICS:
            x = t2["methods"][m][k]
            pp = t2["paper"].get(m, {}).get(k)
            p = t2["p_values"].get(m, {}).get(k)
            d = t2["diff_vs_ours"].get(m, {}).get(k, {"diff": None, "ci": [None, None], "p": None})
            rows.append(",".join(str(v) if v is not None else "" for v in (
                m, k, mt.METRIC_UNITS[k], x["mean"], x["std"],
                _value(pp) if pp is not None else None, pp.get("std") if isinstance(pp, dict) else None, p,
                x["ci"][0], x["ci"][1], x["n"], d["diff"], d["ci"][0], d["ci"][1], d["p"],
                t2["p_holm"].get(m, {}).get(k))))
    with open(os.path.join(out_dir, "table2.csv"), "w") as f:
        f.write("\n".join(rows) + "\n")


def _write_table3_text(t3, out_dir):
    from uasc_jax.evaluation import metrics as mt

    ks = mt.TABLE3_METRICS
    pct = round(100 * t3["confidence"])
    lines = [f"Table III, simulated: mean [{pct} % interval] over {t3['trials_per_variant']} paired trials per variant "
             "(paper's in brackets)", "",
             "| Variant | " + " | ".join(f"{k} ({mt.METRIC_UNITS[k]})" for k in ks) + " |", "|" + "---|" * (len(ks) + 1)]
    rows = ["variant,metric,unit,value,std,paper,ci_low,ci_high,n,diff_vs_full,diff_ci_low,diff_ci_high,diff_p"]
    for v, d in t3["variants"].items():
        lines.append(f"| {v} | " + " | ".join(f"{_fmt_ci(d[k], k)} [{_fmt(t3['paper'][v][k], k)}]" for k in ks) + " |")
        for k in ks:
            dd = t3["diff_vs_full"].get(v, {}).get(k, {"diff": None, "ci": [None, None], "p": None})
            rows.append(",".join(str(x) if x is not None else "" for x in (
                v, k, mt.METRIC_UNITS[k], d[k]["mean"], d[k]["std"], t3["paper"][v][k], d[k]["ci"][0], d[k]["ci"][1],
                d[k]["n"], dd["diff"], dd["ci"][0], dd["ci"][1], dd["p"])))
    if t3["adjacent"]:
        lines += ["", f"Adjacent steps of the ablation (earlier - later) [{pct} % interval]:", "",
                  "| Step | " + " | ".join(ks) + " |", "|" + "---|" * (len(ks) + 1)]
        for step, dd in t3["adjacent"].items():
            lines.append(f"| {step} | " + " | ".join(_fmt_ci(dd[k], k, signed=True) for k in ks) + " |")
    with open(os.path.join(out_dir, "table3.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(out_dir, "table3.csv"), "w") as f:
        f.write("\n".join(rows) + "\n")


def _console_table(summary) -> str:
    from uasc_jax.evaluation import metrics as mt

    lines = []
    if "table2" in summary:
        ks = ("e_v", "acc_mu", "f_peak", "m_stab", "r_slip", "r_succ", "t_complete")
        lines.append(f"{'method':14s}" + "".join(f"{k:>22s}" for k in ks))
        for m, d in summary["table2"]["methods"].items():
            lines.append(f"{m:14s}" + "".join(f"{_fmt_ci(d[k], k):>22s}" for k in ks))
    if "table3" in summary:
        ks = mt.TABLE3_METRICS
        lines.append(f"{'variant':24s}" + "".join(f"{k:>22s}" for k in ks))
        for v, d in summary["table3"]["variants"].items():
            lines.append(f"{v:24s}" + "".join(f"{_fmt_ci(d[k], k):>22s}" for k in ks))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# fig5 series


def trace_fig5(r, info) -> dict:
    """The series of fig5: one trial of Ours, the representative one (`representative_trial`: the
    trial whose authority pattern is nearest the median over all trials; the first forward trial, else
    the first, when none has samples in every course part), 50 Hz, up to the time limit: t, gamma, eta,
    alpha (eq. 23), alpha_eff (eq. 26), critical, segment, the segment means and `over_trials`."""
    import numpy as np

    from uasc_jax.evaluation import outcome
    from uasc_jax.evaluation import scenarios as sc

    ts = r.trials
    allp = outcome.progress(r.rec, ts.directions)
    idx, rows = pattern_rows(r.crec["alpha"], allp, ts.sections)
    if len(idx):
        i, how = int(idx[representative_trial(rows)]), ("the trial of Ours whose alpha pattern (section - asphalt, "
                                                         "obstacle - asphalt, after - lower of the two) is nearest "
                                                         "the median over the trials")
    else:
        i = ts.scenarios.index("forward") if "forward" in ts.scenarios else 0
        how = "no trial has samples in every course part: the first forward trial of Ours"
    T = min(int(round(r.time_limits[i] * 50)), r.crec["alpha"].shape[1])
    prog = allp[i, :T]
    seg = sc.segment_names(prog, ts.sections[i])
    out = {"method": "Ours", "scenario": ts.scenarios[i], "section": ts.sections[i], "operator": int(ts.operators[i]),
           "seed": int(ts.seeds[i]), "selection": how,
           "units": {"t": "s", "gamma": "1", "eta": "1", "alpha": "1", "alpha_eff": "1", "progress": "m"},
           "t": (np.arange(T) / 50.0).round(3).tolist()}
    for k in ("gamma", "eta", "alpha", "alpha_eff"):
        out[k] = np.round(r.crec[k][i, :T], 4).tolist()
        out[k + "_segment_means"] = sc.segment_means(r.crec[k][i, :T], prog, ts.sections[i])
    out["over_trials"] = authority_pattern(r.crec["alpha"], allp, ts.sections)
    out["critical"] = r.crec["critical"][i, :T].astype(int).tolist()
    out["segment"] = seg.tolist()
    out["progress"] = np.round(prog, 3).tolist()
    out["meta"] = info
    return out


def pattern_rows(alpha, progress, sections, min_samples: int = 11):
    """(trial indices [n], rows [n, 3]) of the trials [N, T] with samples in every course part: per trial
    mean alpha in the section - on the asphalt before it, in the obstacle zone - on the asphalt, and after
    - the lower of section and obstacle zone (`scenarios.segment_means`' parts: `after` is the asphalt from
    the obstacle zone to the finish line, 3.0-3.8 m, where the person stops leading)."""
    import numpy as np

    from uasc_jax.evaluation import scenarios as sc

    idx, rows = [], []
    for b, (a, p, sec) in enumerate(zip(alpha, progress, sections)):
        mm = sc.segment_means(a, p, sec, min_samples=min_samples)
        if any(v is None for v in mm.values()):
            continue
        idx.append(b)
        rows.append((mm[sec] - mm["asphalt"], mm["obstacle"] - mm["asphalt"], mm["after"] - min(mm[sec], mm["obstacle"])))
    return np.asarray(idx, int), np.asarray(rows, float).reshape(-1, 3)


def representative_trial(rows) -> int:
    """The row [n, 3] nearest the column-wise median (l1): fig. 5's "representative" trial, neither the
    best nor the worst. The lowest index among ties."""
    import numpy as np

    rows = np.asarray(rows, float)
    return int(np.argmin(np.abs(rows - np.median(rows, axis=0)).sum(1)))


def authority_pattern(alpha, progress, sections, min_samples: int = 11) -> dict:
    """Fig. 5's claim over trials [N, T]: among the trials with samples in every course part
    (`pattern_rows`), how many have a lower mean alpha in the section and in the obstacle zone than on
    the asphalt before them, and a higher one after than the lower of the two; and the mean
    differences over those trials."""

    _, r = pattern_rows(alpha, progress, sections, min_samples)
    mean = r.mean(0) if len(r) else [None] * 3
    return {"n": int(len(r)), "n_trials": int(len(alpha)), "section_lower": int((r[:, 0] < 0).sum()),
            "obstacle_lower": int((r[:, 1] < 0).sum()), "recovers": int((r[:, 2] > 0).sum()),
            "mean_section_minus_asphalt": None if mean[0] is None else float(mean[0]),
            "mean_obstacle_minus_asphalt": None if mean[1] is None else float(mean[1]),
            "mean_after_minus_low": None if mean[2] is None else float(mean[2])}


# ------------------------------------------------------------------------------------------------
# report


CLAIM_METRICS = ("e_v", "e_omega", "acc_mu", "f_peak", "m_stab", "r_succ")  # "Ours is best on k" (Sec. VII-A)


def claims(t2, t3) -> list:
    """The paper's claims, judged on this run: [(claim, `stats.verdict`, detail)]. "Ours is best on k"
    holds only when every baseline's paired interval (baseline - Ours) excludes zero in the paper's
    direction; "the ablation is monotone in k" only when every adjacent step's does."""
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import stats as st

    out = []
    if t2 is not None and "Ours" in t2["methods"]:
        others = [m for m in t2["diff_vs_ours"] if m != TUNED]  # the paper's baselines
        for k in CLAIM_METRICS if others else ():
            diffs = {m: t2["diff_vs_ours"][m][k] for m in others}
            v = st.verdict(diffs, "lower" if k in mt.LOWER_IS_BETTER else "higher", t2["trials_per_method"])
            out.append((f"Ours is best on {k}", v,
                        ", ".join(f"{m} - Ours {_fmt_ci(d, k, signed=True)}" for m, d in diffs.items())))
    if t3 is not None and t3["adjacent"]:
        for k in mt.TABLE3_METRICS:
            diffs = {s: d[k] for s, d in t3["adjacent"].items()}
            v = st.verdict(diffs, "lower" if k in mt.LOWER_IS_BETTER else "higher", t3["trials_per_variant"])
            out.append((f"the ablation is monotone in {k}", v,
                        "; ".join(f"{s}: {_fmt_ci(d, k, signed=True)}" for s, d in diffs.items())))
    return out


def _verdict_text(v, n) -> str:
    if v["verdict"] == "holds":
        return "holds"
    if v["verdict"] == "contradicted":
        return f"contradicted (by {', '.join(v['against'])})"
    need = v["n_to_decide"]
    way = f"; observed the other way: {', '.join(v['wrong_way'])}" if v.get("wrong_way") else ""
    if need:
        size = f"about {need} trials a method would decide it at the observed effect"
    elif v.get("no_interval"):
        size = f"no interval for {', '.join(v['no_interval'])} (too few trials carry the metric)"
    else:
        size = "an observed effect of zero"
    return f"undecided at {n} trials (open: {', '.join(v['undecided'])}; {size}{way})"


def _write_report(out_dir, summary, per, fig5, info):
    t2, t3 = summary.get("table2"), summary.get("table3")
    lines = ["# uasc_jax evaluation report", "",
             "Simulated repeated-trial evaluation of the shared controller of \"Uncertainty Adaptive Shared Control "
             "with Multimodal Intent Fusion for Human-Guided Quadruped Locomotion on Uneven Terrain\" "
             "(Tables II and III, Figs. 2-7) on the MJX Go2 with synthetic operators.", "",
             f"- command: `{info['command']}`", f"- commit {info['commit']}, {info['date']}, "
             f"{info['machine']['jax_device']}, {info['wall_s']} s wall", "",
             "The paper's values were measured on the real robot with people; ours are a simulation with a "
             "calibrated human-partner model (see README). Metric definitions: `uasc_jax/evaluation/metrics.py`.", ""]
    for fn in ("table2.md", "table3.md"):
        if os.path.isfile(os.path.join(out_dir, fn)):
            lines += [open(os.path.join(out_dir, fn)).read(), ""]
    for t, what in ((t2, "Table II methods"), (t3, "Table III variants")):
        if t is not None:
            lines += [f"Failed trials by rule, {what} (a trial can break several):", "",
                      "| | " + " | ".join(next(iter(t["failures"].values()))) + " |",
                      "|---|" + "---|" * len(next(iter(t["failures"].values())))]
            lines += [f"| {m} | " + " | ".join(str(v) for v in f.values()) + " |" for m, f in t["failures"].items()]
            lines.append("")
    if t2 is not None and "by_course" in t2:
        bc = t2["by_course"]
        for key, what in (("scenario", "scenario"), ("section", "course section")):
            first = next(iter(bc.values()))[key]  # every method has the same trials
            cols = list(first)
            lines += [f"Success rate (%) by {what}, Table II methods (trials per column: "
                      + ", ".join(f"{c} {first[c]['trials']}" for c in cols) + "):", "",
                      "| | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
            lines += [f"| {m} | " + " | ".join(f"{b[key][c]['r_succ']:.1f}" for c in cols) + " |" for m, b in bc.items()]
            lines.append("")
    tvn = (t2 or {}).get("tuned_vs_nominal")
    if tvn is not None:
        lines += [f"## Tuned parameters against nominal ({TUNED} vs Ours, paired trials)", "",
                  f"tuned values: `{json.dumps(info.get('tuned_params'))}`", "",
                  "A metric is better or worse only where the paired 95 % interval of tuned - nominal excludes zero.", ""]
        for verdict in ("better", "worse", "inside the noise"):
            ks = [k for k, d in tvn.items() if d["verdict"] == verdict]
            items = ", ".join(f"{k} {_fmt(tvn[k]['nominal'], k)} -> {_fmt(tvn[k]['tuned'], k)} "
                              f"(diff {_fmt_ci(tvn[k], k, signed=True)})" for k in ks)
            lines.append(f"- {verdict}: {items or 'none'}")
        lines.append("")
    cl = claims(t2, t3)
    if cl:
        lines += ["## The paper's claims on this run", "",
                  "A claim holds only when every comparison's paired 95 % interval excludes zero in the paper's "
                  "direction, is contradicted when one excludes it the other way, and is otherwise undecided.", ""]
        for c, v, d in cl:
            n = t2["trials_per_method"] if c.startswith("Ours") else t3["trials_per_variant"]
            lines.append(f"- {_verdict_text(v, n)}: {c} ({d})")
        lines.append("")
    if fig5 is not None:
        lines += ["## Authority over one trial (fig5.png, trace_fig5.json)", "",
                  f"Ours, {fig5['scenario']} course with a {fig5['section']} section, operator {fig5['operator']} "
                  f"({fig5['selection']}). Segment means (asphalt before the section, the section, the obstacle zone, after):", ""]
        for k in ("gamma", "eta", "alpha", "alpha_eff"):
            mm = fig5[k + "_segment_means"]
            lines.append(f"- {k}: " + ", ".join(f"{s} {v:.3f}" if v is not None else f"{s} -" for s, v in mm.items()))
        ot = fig5["over_trials"]
        lines += ["", f"Over all {ot['n_trials']} trials of Ours ({ot['n']} reach past the obstacle zone within the "
                  f"horizon): alpha lower in the section than on the asphalt before it in {ot['section_lower']}, lower in "
                  f"the obstacle zone in {ot['obstacle_lower']}, higher after than the lower of the two in "
                  f"{ot['recovers']}; mean differences {_f3(ot['mean_section_minus_asphalt'])}, "
                  f"{_f3(ot['mean_obstacle_minus_asphalt'])}, {_f3(ot['mean_after_minus_low'])}."]
        lines.append("")
    lines += ["Figures: " + ", ".join(f"[fig{i}](fig{i}.png)" for i in range(2, 8)), ""]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(lines))


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
