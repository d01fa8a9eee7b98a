"""A/B of the protocol's two batch forms on the main job's batch: use before changing how configurations are batched.

Each configuration's parameters once (`run_configs(grouped=True)`, the default) against one copy per batch
row (`grouped=False`): each form in its own fresh process, one after
the other, no persistent compilation cache, on the main job's configurations (the five methods and the
five Table III variants, `--trials-per-scenario` trials per scenario). Prints and writes the phase times
(setup, compile, rollout), JAX's compile stages (`eval.benchmark.CompileLog`: trace, lower, XLA) and each
configuration's r_succ (the forms differ by float rounding, which the closed loop grows into other trials).

    python scripts/grouping_ab.py [--trials-per-scenario 2] [--out eval/results/cpu_grouping_ab/main_job_configs.json]

Measured 2026-12-22 on the 2-core CPU: eval/results/cpu_grouping_ab/main_job_configs.json (docs/gpu.md,
"Grouping the configurations"). On a GPU, `bash scripts/gpu_suite.sh grouping OUT` times the Table II batch both ways.
"""

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from uasc_jax.cli import child_json, commit, positive_int, write_json  # noqa: E402


def one(form: str, trials: int) -> dict:
    """In this process: the main job's configurations as one batch in the given form."""
    import numpy as np

    from eval.benchmark import CompileLog
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    t0 = time.time()
    configs = list(sh.METHODS) + [v for v in sh.VARIANTS if v not in sh.METHODS]
    with CompileLog() as log:
        res = protocol.run_configs(configs, list(sc.SCENARIOS), trials, "heldout", 0, grouped=form == "grouped")
    succ = {k: float(np.mean(mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)["r_succ"]))
            for k, r in res.items()}
    ph = next(iter(res.values())).phase_s
    return {"form": form, "configs": len(configs), "trials_per_config": len(next(iter(res.values())).trials),
            "phase_s": {k: round(v, 2) for k, v in ph.items()}, "total_s": round(time.time() - t0, 2),
            "compile_stages": log.summary(top=3), "r_succ": succ}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials-per-scenario", type=positive_int, default=2,
                    help="trials per scenario (default 2: the main job)")
    ap.add_argument("--out", default=os.path.join(ROOT, "eval/results/cpu_grouping_ab/main_job_configs.json"),
                    help="the JSON written (default: eval/results/cpu_grouping_ab/main_job_configs.json)")
    ap.add_argument("--child", choices=("grouped", "per_row"), default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(one(args.child, args.trials_per_scenario)))
        return 0
    head = commit()  # the code that runs, asked at the start
    runs = []
    for form in ("grouped", "per_row"):
        r = child_json([os.path.abspath(__file__), "--child", form, "--trials-per-scenario",
                        str(args.trials_per_scenario)], f"the {form} child", cwd=ROOT)
        runs.append(r)
        print(f"{form:8s} setup {r['phase_s']['setup']:6.1f}  compile {r['phase_s']['compile']:6.1f}  rollout "
              f"{r['phase_s']['rollout']:6.1f}  total {r['total_s']:6.1f} s  trace {r['compile_stages']['stage_s']['trace']:5.1f} s",
              flush=True)
    command = "python scripts/grouping_ab.py " + " ".join(argv or sys.argv[1:])
    date = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    write_json(args.out, {"command": command, "commit": head, "date": date, "runs": runs,
                          "meta": {"command": command, "commit": head, "date": date}})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
