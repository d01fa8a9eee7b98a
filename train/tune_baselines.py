"""Sweep of the baselines' free parameters on tuning trials (never evaluation trials).

    python -m train.tune_baselines --out DIR [--trials-per-scenario N] [--export]

FOG's force-to-velocity gain (a factor on the force mapping's gains), FASC's and MSC-w/o-UA's
constant authority: every candidate of each runs the five scenarios on the training operators
(0-7) with the tuning seed TUNE_SEED through the evaluation's own protocol runner
(`evaluation.protocol.run_configs`: paired trials, 2 s chunks of one compiled function, a progress
bar; the candidates are a batch axis of the controller's parameters), judged by the evaluation's
failure rules. Each baseline keeps the value with
its own highest success rate (ties: the lower mean peak force, Table II's f_peak: over each trial's
walk, `evaluation.metrics`). Writes DIR/sweep.json (every
candidate's success rate, peak force, slip and completion) and DIR/sweep.png; --export also writes
the chosen values to uasc_jax/control/baseline_params.json, which `control.shared` loads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

TUNE_SEED = 777  # the evaluation refuses this seed: tuning trials are never evaluation trials
FOG_GAINS = (0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0)  # the world calibration put FOG at 2.5 on the hard course
ALPHAS = tuple(round(0.1 * i, 1) for i in range(11))  # 0 (robot only) to 1 (human only), below alpha_min too


def candidates():
    """[(baseline, value, method name, shared_params overrides)]"""
    out = [("FOG", g, "FOG") for g in FOG_GAINS]
    out += [("FASC", a, "FASC") for a in ALPHAS]
    out += [("MSC-w/o-UA", a, "MSC-w/o-UA") for a in ALPHAS]
    return out


def choose(rows) -> dict:
    """{baseline: value} of the candidate rows: each baseline's highest success rate, ties broken by the
    lower mean peak force (then the first candidate listed)."""
    chosen = {}
    for name in ("FOG", "FASC", "MSC-w/o-UA"):
        r = [x for x in rows if x["baseline"] == name]
        if not r:
            raise ValueError(f"no candidate rows for {name}")
        chosen[name] = max(r, key=lambda x: (x["success_rate"], -x["f_peak"]))["value"]
    return chosen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--out", required=True, help="output directory (sweep.json, sweep.png)")
    ap.add_argument("--trials-per-scenario", type=int, default=2, help="tuning trials per scenario and candidate")
    ap.add_argument("--export", action="store_true", help="write the chosen values to uasc_jax/control/baseline_params.json")
    ap.add_argument("--quick", action="store_true", help="forward scenario only, 6 s (a CPU smoke run)")
    ap.add_argument("--course", action="append", default=[], metavar="KNOB=VALUE",
                    help="sweep on another course: a terrain.CourseConfig knob and one value (repeatable)")
    args = ap.parse_args(argv)
    from eval.evaluate import course_and_baseline

    course, _ = course_and_baseline(args.course, None)  # a bad knob fails before JAX starts

    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta, write_json
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import metrics, protocol
    from uasc_jax.evaluation import scenarios as sc

    if args.trials_per_scenario < 1:
        raise SystemExit("error: --trials-per-scenario must be >= 1")
    cache.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    scen = ["forward"] if args.quick else list(sc.SCENARIOS)
    cands = candidates()
    horizon = 6.0 if args.quick else max(sc.SCENARIOS[s].time_limit_s for s in scen)
    entries = [(f"{name}={val}", method, {"fog_gain": val if name == "FOG" else 1.0,
                                          "alpha_const": {"FASC": val, "MSC-w/o-UA": val}}, None, course)
               for name, val, method in cands]
    t0 = time.time()
    print(f"{len(cands)} candidates x {len(scen) * args.trials_per_scenario} tuning trials of {horizon:.1f} s ...",
          file=sys.stderr)
    bar = Progress(1, "sweep")
    res = protocol.run_configs(entries, scen, args.trials_per_scenario, operators=range(8), seed=TUNE_SEED,
                               horizon_s=horizon, tuning=True,
                               progress=lambda d, total, label: bar.update(d, "", total))
    bar.close()
    wall = time.time() - t0
    n = len(res[entries[0][0]].trials)
    rows = []
    for (label, *_), (name, val, _) in zip(entries, cands):
        r = res[label]
        # the evaluation's own per-trial metrics: peak force and slip over each trial's walk (standing
        # start and the time after completion excluded), as in Table II
        per = metrics.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)
        agg = metrics.aggregate(per, ("f_peak", "r_slip"))
        rows.append({"baseline": name, "value": val, "success_rate": float(per["success"].mean()),
                     "f_peak": agg["f_peak"]["mean"], "r_slip": agg["r_slip"] / 100.0,
                     "failures": metrics.failure_counts(per)})
    chosen = choose(rows)
    result = {"tune_seed": TUNE_SEED, "operators": list(range(8)), "scenarios": scen,
              "trials_per_candidate": n, "horizon_s": horizon, "wall_s": round(wall, 1), "candidates": rows,
              "chosen": chosen, "quick": bool(args.quick),
              "units": {"success_rate": "fraction of trials", "f_peak": "N (mean over trials of the peak over the walk)",
                        "r_slip": "slipped / support phases over the walks"},
              "course": None if course is None else dataclasses.asdict(course),
              "meta": meta(["train.tune_baselines"] + list(sys.argv[1:] if argv is None else argv), seed=TUNE_SEED,
                           wall_s=wall)}
    write_json(os.path.join(args.out, "sweep.json"), result)
    _plot(rows, os.path.join(args.out, "sweep.png"))
    if args.export:
        write_json(sh.BASELINE_PARAMS_JSON, {"fog_gain": chosen["FOG"],
                                             "alpha_const": {"FASC": chosen["FASC"], "MSC-w/o-UA": chosen["MSC-w/o-UA"]},
                                             "tuned": True, "source": "python -m train.tune_baselines --export "
                                             f"--trials-per-scenario {args.trials_per_scenario}",
                                             "success_rates": {r["baseline"] + "=" + str(r["value"]): r["success_rate"]
                                                               for r in rows}})
    print(json.dumps({"chosen": chosen, "wall_s": round(wall, 1)}))
    return 0


def _plot(rows, path):
    from uasc_jax.cli import pyplot

    plt = pyplot(path)
    if plt is None:
        return

    fig, ax = plt.subplots(1, 3, figsize=(11, 3.2))
    for a, name, xl in zip(ax, ("FOG", "FASC", "MSC-w/o-UA"), ("force gain factor", "alpha_const", "alpha_const")):
        r = [x for x in rows if x["baseline"] == name]
        a.plot([x["value"] for x in r], [100 * x["success_rate"] for x in r], "o-", label="success %")
        a.plot([x["value"] for x in r], [x["f_peak"] for x in r], "s--", label="peak force N")
        a.set_title(name)
        a.set_xlabel(xl)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
