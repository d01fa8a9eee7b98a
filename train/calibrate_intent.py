"""Calibrate the operator/sensor realism against the paper's Table III single-modality accuracies.

    python -m train.calibrate_intent --out out/calib \\
        --setting base= \\
        --setting wider_posture=population_scale=posture_m*1.5 \\
        --setting noisy_imu="population_scale=imu_tilt_rad*1.5;sensors.imu_acc_noise=0.2"

Each `--setting NAME=OVERRIDES` (overrides of the environment config separated by ';', e.g.
`population_scale=field*factor,...` for the population of `uasc_jax/envs/population.py`,
`sensors.FIELD=VALUE`, or `data.follow_gain=LO,HI` for the data walker's force-following gain) generates the intent data with those physical realism parameters, trains
the force-only and force + motion variants (and, with --full, the full model) and evaluates them
on the held-out operators, beside the rule baselines. The paper measured force only 79.3 % and
force + motion 86.5 % on real people (Table III); a setting is calibrated when both land within
+-4 points. The metric is never the knob: only physical parameters of the person and the sensors
are. Writes OUT/calibration.json and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from uasc_jax.cli import run
from uasc_jax.config import ConfigError

TARGETS = {"force_only": 79.3, "force_motion": 86.5}  # Table III, real people
TOLERANCE = 4.0


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m train.calibrate_intent", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--setting", action="append", required=True, metavar="NAME=OVERRIDES",
                    help="a named realism setting; repeatable")
    ap.add_argument("--epochs", type=int, default=10, help="training epochs per variant (default 10)")
    ap.add_argument("--members", type=int, default=3, help="ensemble members (default 3)")
    ap.add_argument("--batch-envs", type=int, default=60, help="environments per compiled data batch (default 60)")
    ap.add_argument("--full", action="store_true", help="also train and report the full model")
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args(argv)


def parse_setting(text: str) -> tuple[str, tuple]:
    if "=" not in text:
        raise ConfigError(f"--setting {text!r} is malformed: expected NAME=OVERRIDES")
    name, rest = text.split("=", 1)
    overrides = tuple(o.strip() for o in rest.split(";") if o.strip())
    return name, overrides


def main(argv=None) -> int:
    args = parse_args(argv)
    settings = [parse_setting(s) for s in args.setting]
    from uasc_jax.cache import enable_compilation_cache

    enable_compilation_cache()
    from uasc_jax.cli import meta, write_json
    from uasc_jax.intent_data import DataConfig, generate
    from uasc_jax.models.baselines import evaluate_baselines, fit_baselines
    from uasc_jax.models.checkpoint import IntentModel
    from uasc_jax.models.training import TrainConfig, evaluate_model, fit

    variants = ["force_only", "force_motion"] + (["full"] if args.full else [])
    os.makedirs(args.out, exist_ok=True)
    results = {}
    t_start = time.time()
    argv_l = ["train.calibrate_intent"] + (sys.argv[1:] if argv is None else list(argv))
    for name, overrides in settings:
        t0 = time.time()
        env_ov = tuple(o for o in overrides if not o.startswith("data."))
        dcfg = DataConfig(seed=args.seed, env_overrides=env_ov, batch_envs=args.batch_envs)
        for o in overrides:
            if o.startswith("data."):
                k, v = o[len("data."):].split("=", 1)
                if k != "follow_gain":
                    raise ConfigError(f"--setting override {o!r}: only data.follow_gain=LO,HI is a data override")
                dcfg = dataclasses.replace(dcfg, follow_gain=tuple(float(x) for x in v.split(",")))
        data = generate(dcfg)
        t_data = time.time() - t0
        bp = fit_baselines(data)
        row = {"overrides": list(overrides), "data_s": round(t_data, 1),
               "baselines": {s: evaluate_baselines(bp, data, s) for s in ("test", "ood")}}
        for v in variants:
            t1 = time.time()
            res = fit(data, TrainConfig(variant=v, epochs=args.epochs, members=args.members, seed=args.seed))
            model = IntentModel(variant=v, params=res.params, norm=res.norm, info={})
            row[v] = {}
            for s in ("test", "ood"):
                m = evaluate_model(model, data, s)
                row[v][s] = {k: m[k] for k in ("acc_mu", "e_v", "e_omega")}
            row[v]["train_s"] = round(time.time() - t1, 1)
        row["calibrated"] = all(abs(row[v]["test"]["acc_mu"] - TARGETS[v]) <= TOLERANCE for v in TARGETS)
        results[name] = row
        write_json(os.path.join(args.out, "calibration.json"), {"targets": TARGETS, "tolerance": TOLERANCE,
                                                             "epochs": args.epochs, "members": args.members,
                                                             "settings": results,
                                                             "meta": meta(argv_l, seed=args.seed,
                                                                          wall_s=time.time() - t_start)})
        print(_line(name, row, variants), flush=True)
    print(f"wrote {os.path.join(args.out, 'calibration.json')}", file=sys.stderr)
    return 0


def _line(name, row, variants):
    parts = [f"{name:24s}"]
    for v in variants:
        parts.append(f"{v}={row[v]['test']['acc_mu']:.1f}/{row[v]['ood']['acc_mu']:.1f}")
    b = row["baselines"]["test"]
    parts.append(f"rule_f={b['rule_force_direction']['acc_mu']:.1f} rule_w={b['rule_waist_velocity']['acc_mu']:.1f}")
    parts.append("CALIBRATED" if row["calibrated"] else "")
    return " ".join(parts)


if __name__ == "__main__":
    run(main)
