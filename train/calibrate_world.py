"""World calibration on FOG: a sweep of the course's physical knobs, judged against Table II's FOG row.

    python -m train.calibrate_world --out DIR [--grid KNOB=v1,v2,...]... [--fog-gains g1,g2,...]
                                    [--trials-per-scenario N|auto] [--quick]

FOG (force-only guidance: the handle force mapped to the velocity command, no intent model, no adaptive
authority) is the instrument, as the person model was calibrated on Table III's single-modality rows: the
world's knobs are physical properties of an outdoor course (`terrain.CourseConfig`: slick patches on the
section and on the path, their friction, the rough section's relief, block heights, the obstacles' clearance),
never of a method, so every method meets the same ground. Every candidate world (the product of the --grid
values, with each FOG gain of --fog-gains) runs FOG on the same tuning trials (the tuning seed, training
operators 0-7: never evaluation trials) through the evaluation's protocol runner, all candidates in one batch
(the courses are per-row data of the batched model: one compiled chunk for the sweep).

Targets (Table II, FOG on the real robot): success 76.7 +- 5 %, slip 12.6 +- 4 %, peak force 34.8 +- 5 N; its
failures spread over at least three of the paper's five rules (margin, force, slip, obstacle, timeout), none
more than 60 % of them. Every candidate is reported with its intervals, whether each band holds, its failure
spread and its distance to the targets (the largest |value - target| / half-band over the three metrics).

Writes DIR/calibrate_world.json (`candidates`, `targets`, `best`, `meta`), DIR/calibrate_world.md and
DIR/calibrate_world.png. `--trials-per-scenario auto` (the default): 1 per scenario on a CPU, 100 on a GPU
(500 tuning trials a candidate). `--quick`: the forward scenario, 4 s, a CPU smoke run.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import sys
import time

TARGETS = {"r_succ": (76.7, 5.0), "r_slip": (12.6, 4.0), "f_peak": (34.8, 5.0)}  # Table II, FOG: (value, band)
PAPER_RULES = ("margin", "force", "slip", "obstacle", "timeout")  # the five failure rules of Sec. VI-C
MIN_RULES, MAX_RULE_SHARE = 3, 0.6
CPU_TRIALS, GPU_TRIALS = 1, 100


def parse_grid(items) -> dict:
    """{knob: [values]} from ["KNOB=v1,v2", ...] (`terrain.parse_course_items`)."""
    from uasc_jax.envs.terrain import parse_course_items

    return parse_course_items(items)


def worlds(grid: dict) -> list:
    """Every `CourseConfig` of the grid's product (the default course when the grid is empty), validated."""
    from uasc_jax.envs.terrain import CourseConfig

    keys = list(grid)
    return [CourseConfig(**dict(zip(keys, vals))) for vals in itertools.product(*(grid[k] for k in keys))]


def failure_spread(failures: dict) -> dict:
    """How a candidate's failures spread over the paper's five rules: {"shares" {rule: share of the rule
    counts}, "rules" (rules with any failure), "max_share", "ok"} (ok: >= MIN_RULES rules, none above
    MAX_RULE_SHARE). A trial can break several rules; shares are of the sum of the five counts."""
    counts = {r: int(failures.get(r, 0)) for r in PAPER_RULES}
    total = sum(counts.values())
    shares = {r: (c / total if total else 0.0) for r, c in counts.items()}
    rules = sum(c > 0 for c in counts.values())
    mx = max(shares.values()) if total else 0.0
    return {"shares": shares, "rules": rules, "max_share": mx, "ok": bool(rules >= MIN_RULES and mx <= MAX_RULE_SHARE)}


def judge(summary: dict, failures: dict) -> dict:
    """Bands, spread and distance of one candidate: summary {metric: {"mean", "ci"}} of r_succ, r_slip, f_peak.
    A metric without a value (no trial carries it) is out of its band, its distance infinite."""
    bands = {k: summary[k]["mean"] is not None and bool(abs(summary[k]["mean"] - t) <= b) for k, (t, b) in TARGETS.items()}
    dist = max(abs(summary[k]["mean"] - t) / b if summary[k]["mean"] is not None else float("inf")
               for k, (t, b) in TARGETS.items())
    spread = failure_spread(failures)
    return {"in_band": bands, "spread": spread, "distance": float(dist),
            "calibrated": bool(all(bands.values()) and spread["ok"])}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("train.calibrate_world", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--grid", action="append", default=[], metavar="KNOB=v1,v2",
                    help="a terrain.CourseConfig knob and its values (repeatable: the product is swept)")
    ap.add_argument("--fog-gains", default=None,
                    help="comma-separated FOG force-gain factors (default: the swept one of baseline_params.json)")
    ap.add_argument("--trials-per-scenario", default="auto",
                    help=f"tuning trials per scenario and candidate, or 'auto': {CPU_TRIALS} on a CPU, {GPU_TRIALS} on a GPU")
    ap.add_argument("--quick", action="store_true", help="forward scenario, 4 s (a CPU smoke run)")
    args = ap.parse_args(argv)
    from uasc_jax.cli import trials_per_scenario
    from uasc_jax.config import ConfigError

    trials_per_scenario(args.trials_per_scenario, "cpu", CPU_TRIALS, GPU_TRIALS)  # a bad value fails before JAX
    grid = parse_grid(args.grid)
    cands = worlds(grid)
    try:
        gains = None if args.fog_gains is None else [float(g) for g in args.fog_gains.split(",") if g.strip()]
    except ValueError:
        raise ConfigError(f"--fog-gains {args.fog_gains!r}: expected comma-separated numbers") from None
    if gains is not None and (not gains or not all(0 < g < float("inf") for g in gains)):
        raise ConfigError(f"--fog-gains {args.fog_gains!r}: expected positive gain factors")

    import jax
    import numpy as np

    from train.tune_baselines import TUNE_SEED
    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta, pyplot, write_json
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import metrics, protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.evaluation import stats as st

    backend = jax.default_backend()
    tps = trials_per_scenario(args.trials_per_scenario, backend, CPU_TRIALS, GPU_TRIALS)
    base = sh.load_baseline_params()
    gains = gains or [float(base["fog_gain"])]
    cache.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    scen = ["forward"] if args.quick else list(sc.SCENARIOS)
    horizon = 4.0 if args.quick else None
    entries, rows = [], []
    for i, (w, g) in enumerate(itertools.product(cands, gains)):
        label = f"world{i}"
        entries.append((label, "FOG", {"fog_gain": g, "alpha_const": base["alpha_const"]}, None, w))
        rows.append({"label": label, "course": dataclasses.asdict(w), "fog_gain": g})
    t0 = time.time()
    print(f"FOG on {len(entries)} candidate worlds x {len(scen) * tps} tuning trials ({backend}) ...", file=sys.stderr)
    bar = Progress(1, "calibrate")
    res = protocol.run_configs(entries, scen, tps, operators=range(8), seed=TUNE_SEED, horizon_s=horizon,
                               tuning=True, progress=lambda d, total, label: bar.update(d, "", total))
    bar.close()
    for row in rows:
        r = res[row["label"]]
        per = metrics.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)
        row["metrics"] = {k: st.summary(per, k) for k in ("r_succ", "r_slip", "f_peak", "acc_mu", "m_stab")}
        row["failures"] = metrics.failure_counts(per)
        # the motors' torque-speed curve at work: the share of joint samples (50 Hz, every trial's whole
        # record) whose torque command the motors cut (`robot.motor_torque`)
        row["torque_cut_pct"] = float(100 * np.mean(np.asarray(r.rec.sat)))
        row.update(judge(row["metrics"], row["failures"]))
    best = min(rows, key=lambda x: (not x["calibrated"], x["distance"]))
    phases = dict(next(iter(res.values())).phase_s)
    out = {"candidates": rows, "best": best["label"], "targets": {k: {"value": t, "band": b} for k, (t, b) in TARGETS.items()},
           "spread_rule": {"min_rules": MIN_RULES, "max_share": MAX_RULE_SHARE, "rules": list(PAPER_RULES)},
           "trials_per_candidate": len(next(iter(res.values())).trials), "scenarios": scen, "quick": bool(args.quick),
           "r_slip_reading": "slipped support phases / support phases of all four legs over the walk, pooled over trials",
           "meta": meta(["train.calibrate_world"] + argv, seed=TUNE_SEED, wall_s=time.time() - t0, phase_s=phases,
                        grid=grid, fog_gains=gains)}
    write_json(os.path.join(args.out, "calibrate_world.json"), out)
    _write_md(out, os.path.join(args.out, "calibrate_world.md"))
    _plot(pyplot(os.path.join(args.out, "calibrate_world.png")), out, os.path.join(args.out, "calibrate_world.png"))
    print(open(os.path.join(args.out, "calibrate_world.md")).read())
    return 0


def _knobs(row, grid_keys) -> str:
    return ", ".join(f"{k}={row['course'][k]}" for k in grid_keys) or "default course"


def _cell(x) -> str:
    """"mean [low, high]" of a summary, "-" for what it lacks."""
    if x["mean"] is None:
        return "-"
    lo, hi = x["ci"]
    return f"{x['mean']:.1f}" + ("" if lo is None else f" [{lo:.1f}, {hi:.1f}]")


def _write_md(out, path):
    keys = list(out["meta"]["grid"])
    lines = [f"World calibration on FOG: {out['trials_per_candidate']} tuning trials per candidate; targets (Table II "
             "FOG): " + ", ".join(f"{k} {v['value']} +- {v['band']}" for k, v in out["targets"].items()), "",
             "| candidate | FOG gain | success (%) | slip (%) | f_peak (N) | failure rules (share) | in bands | distance "
             "| motor cut (%) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in out["candidates"]:
        m = r["metrics"]
        cell = {k: _cell(m[k]) for k in ("r_succ", "r_slip", "f_peak")}
        sp = ", ".join(f"{k} {v:.2f}" for k, v in r["spread"]["shares"].items() if v > 0) or "none"
        ok = "".join("y" if r["in_band"][k] else "n" for k in ("r_succ", "r_slip", "f_peak")) + (
            " spread" if r["spread"]["ok"] else "")
        lines.append(f"| {_knobs(r, keys)} | {r['fog_gain']} | {cell['r_succ']} | {cell['r_slip']} | {cell['f_peak']} | "
                     f"{sp} | {ok} | {r['distance']:.2f} | {r['torque_cut_pct']:.2f} |")
    lines += ["", f"Nearest: {out['best']} ({'calibrated' if next(r for r in out['candidates'] if r['label'] == out['best'])['calibrated'] else 'not in every band'})."]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _plot(plt, out, path):
    if plt is None:
        return
    import numpy as np

    from uasc_jax.cli import save_figure, summary_errorbars

    rows = out["candidates"]
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.2))
    x = np.arange(len(rows))
    for a, k in zip(ax, ("r_succ", "r_slip", "f_peak")):
        t, b = out["targets"][k]["value"], out["targets"][k]["band"]
        a.axhspan(t - b, t + b, color="tab:green", alpha=0.15, label="Table II FOG band")
        y, err = summary_errorbars([r["metrics"][k] for r in rows])
        a.errorbar(x, y, yerr=err, fmt="o", capsize=2)
        a.set_xticks(x)
        a.set_xticklabels([r["label"] for r in rows], rotation=60, fontsize=6)
        a.set_title(k)
    ax[0].legend(fontsize=7)
    save_figure(plt, fig, path)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
