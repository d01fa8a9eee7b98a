"""Closed-loop intent data: episodes with the robot driven by the shared controller.

    python -m train.closed_loop_data --model OUT_A/model --data OUT_A/data.npz --out MERGED.npz

Runs `intent_data.generate_closed_loop` (Ours on one terrain patch per episode) and
`intent_data.generate_course` (the evaluation's course, Ours and MSC-w/o-UA at constant authorities, on the
intent data seed) with the intent model of --model, appends both to the walker data of --data (the earlier
data; the retrained model sees all three), and writes MERGED.npz and, beside it, closed_loop.json: the
--model's intent metrics on the held-out episodes of each closed-loop kind ("before" on the terrain
patches, "course_before" on the course). After retraining on MERGED.npz,

    python -m train.closed_loop_data --after NEW_MODEL --out MERGED.npz

adds the new model's metrics on the same episodes ("after", "course_after"). Progress bars show the batches.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from uasc_jax.cli import run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--model", help="intent model directory that drives Ours (train_intent OUT/model)")
    ap.add_argument("--data", help="walker intent data (train_intent OUT/data.npz)")
    ap.add_argument("--after", help="only evaluate this retrained model on the closed-loop episodes of --out")
    ap.add_argument("--out", required=True, help="merged data file to write (.npz)")
    ap.add_argument("--reps", type=int, help="closed-loop episodes per (pool operator, terrain) (default: the data's)")
    ap.add_argument("--course-reps", type=int, help="course trials per (operator, scenario, driver) (default: the data's)")
    args = ap.parse_args(argv)

    from tqdm import tqdm

    from uasc_jax import cache
    from uasc_jax.intent_data import (
        DRIVERS,
        DataConfig,
        IntentData,
        generate_closed_loop,
        generate_course,
        summary,
    )
    from uasc_jax.models.checkpoint import load_model
    from uasc_jax.models.training import heldout_report

    cache.enable_compilation_cache()
    from uasc_jax.cli import recorded_path, write_json

    keys = ("acc_mu", "e_v", "e_omega", "gamma_ambiguous_mean", "gamma_steady_mean", "n_samples")
    rep_path = os.path.join(os.path.dirname(os.path.abspath(args.out)), "closed_loop.json")
    if args.after:
        merged = IntentData.load(args.out)
        new = load_model(args.after)
        with open(rep_path) as f:
            rep = json.load(f)
        after = heldout_report(new, merged.subset(merged.driver == DRIVERS.index("closed_loop")))
        rep["after"] = {k: after[k] for k in keys}
        if np.any(merged.driver == DRIVERS.index("course")):
            ca = heldout_report(new, merged.subset(merged.driver == DRIVERS.index("course")))
            rep["course_after"] = {k: ca[k] for k in keys}
        rep["after_model"] = recorded_path(args.after)
        write_json(rep_path, rep)
        print(json.dumps({k: rep[k] for k in ("before", "after", "course_before", "course_after") if k in rep}))
        return 0
    if not (args.model and args.data):
        ap.error("--model and --data are required (or --after)")
    model = load_model(args.model)
    walker = IntentData.load(args.data)
    cfg = DataConfig()
    if args.reps is not None:
        cfg = dataclasses.replace(cfg, closed_loop_reps=args.reps)
    if args.course_reps is not None:
        cfg = dataclasses.replace(cfg, course_reps=args.course_reps)
    def run_with_bar(desc, unit, fn):
        with tqdm(total=1, desc=desc, unit=unit, file=sys.stderr) as bar:
            def prog(i, n):
                bar.total = n
                bar.n = i
                bar.refresh()

            return fn(cfg, model, progress=prog)

    t0 = time.time()
    cl = run_with_bar("closed-loop data (batches)", "batch", generate_closed_loop)
    gen_s = time.time() - t0
    merged = IntentData.concat(walker, cl)
    before = heldout_report(model, cl)
    rep = {"model": recorded_path(args.model), "closed_loop_episodes": summary(cl), "generate_s": round(gen_s, 1),
           "before": {k: before[k] for k in keys}}
    if cfg.course_reps > 0:
        t1 = time.time()
        co = run_with_bar("course episodes (chunks)", "chunk", generate_course)
        merged = IntentData.concat(merged, co)
        cb = heldout_report(model, co)
        rep.update(course_episodes=summary(co), course_generate_s=round(time.time() - t1, 1),
                   course_before={k: cb[k] for k in keys})
    merged.save(args.out)
    write_json(rep_path, rep)
    print(json.dumps({k: rep[k] for k in ("before", "course_before") if k in rep}))
    print(f"{len(cl.split)} closed-loop and {len(merged.split) - len(walker.split) - len(cl.split)} course episodes "
          f"in {time.time() - t0:.0f} s; merged data {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    run(main, (ValueError, FloatingPointError))
