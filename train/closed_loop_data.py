"""Closed-loop intent data: episodes with the robot driven by the shared controller (Ours).

    python -m train.closed_loop_data --model OUT_A/model --data OUT_A/data.npz --out MERGED.npz

Runs `intent_data.generate_closed_loop` with the intent model of --model driving Ours, appends the
episodes to the walker data of --data (the earlier data; the retrained model sees both), and writes
MERGED.npz and, beside it, closed_loop.json: the --model's intent metrics on the closed-loop
held-out episodes (the "before" of retraining). After retraining on MERGED.npz,

    python -m train.closed_loop_data --after NEW_MODEL --out MERGED.npz

adds the new model's metrics on the same closed-loop episodes ("after"). A progress bar shows the batches.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from uasc_jax.cli import run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--model", help="intent model directory that drives Ours (train_intent OUT/model)")
    ap.add_argument("--data", help="walker intent data (train_intent OUT/data.npz)")
    ap.add_argument("--after", help="only evaluate this retrained model on the closed-loop episodes of --out")
    ap.add_argument("--out", required=True, help="merged data file to write (.npz)")
    ap.add_argument("--reps", type=int, help="closed-loop episodes per (pool operator, terrain) (default: the data's)")
    args = ap.parse_args(argv)

    from tqdm import tqdm

    from uasc_jax import cache
    from uasc_jax.intent_data import DataConfig, IntentData, generate_closed_loop, summary
    from uasc_jax.models.checkpoint import load_model
    from uasc_jax.models.training import heldout_report

    cache.enable_compilation_cache()
    from uasc_jax.cli import write_json

    keys = ("acc_mu", "e_v", "e_omega", "gamma_ambiguous_mean", "gamma_steady_mean", "n_samples")
    rep_path = os.path.join(os.path.dirname(os.path.abspath(args.out)), "closed_loop.json")
    if args.after:
        merged = IntentData.load(args.out)
        after = heldout_report(load_model(args.after), merged.subset(merged.driver == 1))
        with open(rep_path) as f:
            rep = json.load(f)
        rep["after"] = {k: after[k] for k in keys}
        rep["after_model"] = os.path.abspath(args.after)
        write_json(rep_path, rep)
        print(json.dumps({"before": rep["before"], "after": rep["after"]}))
        return 0
    if not (args.model and args.data):
        ap.error("--model and --data are required (or --after)")
    model = load_model(args.model)
    walker = IntentData.load(args.data)
    cfg = DataConfig()
    if args.reps is not None:
        cfg = dataclasses.replace(cfg, closed_loop_reps=args.reps)
    t0 = time.time()
    with tqdm(total=1, desc="closed-loop data (batches)", unit="batch", file=sys.stderr) as bar:
        def prog(i, n):
            bar.total = n
            bar.n = i
            bar.refresh()

        cl = generate_closed_loop(cfg, model, progress=prog)
    gen_s = time.time() - t0
    merged = IntentData.concat(walker, cl)
    merged.save(args.out)
    before = heldout_report(model, cl)
    rep = {"model": os.path.abspath(args.model), "closed_loop_episodes": summary(cl), "generate_s": round(gen_s, 1),
           "before": {k: before[k] for k in keys}}
    write_json(rep_path, rep)
    print(json.dumps(rep["before"]))
    print(f"{len(cl.split)} closed-loop episodes in {gen_s:.0f} s; merged data {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    run(main, (ValueError, FloatingPointError))
