"""Paired line scans of train/tune.py's objective J along each tuned parameter at large steps: use to see whether
J has structure before a (GPU-sized) tuning run (docs/tuning.md).

The scans run along each coordinate of theta (`uasc_jax.tuning`), with the evaluation's settings.

    python scripts/theta_scan.py [--trials-per-scenario 6] [--starts 3,7,11] [--horizon-s 2]
                                 [--steps -1,-0.5,0.5,1] [--out FILE.json]

A pool of start states: `--trials-per-scenario` trials of each scenario (training operators, the tuning
seed 777, as train/tune.py's pool), run with the nominal controller and cut at each `--starts` time (s).
From every start state, J over `--horizon-s` seconds for the nominal theta and for theta0 + s e_i for each
step s and coordinate i (theta is the unconstrained vector: a step of 1 multiplies a gain by e, or moves a
risk weight's logit by 1). Printed per coordinate and step: the mean paired change of J against the
nominal on the same start states, its standard error and the count of states where J fell. train/tune.py's
steps (lr 0.05, ES sigma 0.1) move theta by about a tenth of the smallest step here; this asks whether J has
structure at larger scales than those steps see (docs/tuning.md, "What was found").
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials-per-scenario", type=int, default=6, help="pool trials per scenario (default 6)")
    ap.add_argument("--starts", default="3,7,11", help="start times of the segments (s, default 3,7,11)")
    ap.add_argument("--horizon-s", type=float, default=2.0, help="segment length (s, default 2)")
    ap.add_argument("--steps", default="-1,-0.5,0.5,1", help="steps along each coordinate of theta")
    ap.add_argument("--out", default=None, help="also write the table as JSON here")
    args = ap.parse_args(argv)
    starts = sorted(float(s) for s in args.starts.split(","))
    steps = [float(s) for s in args.steps.split(",")]
    H = args.horizon_s
    if H <= 0 or abs(H * 10 - round(H * 10)) > 1e-9:
        raise SystemExit(f"--horizon-s {H}: expected a positive multiple of 0.1 s")
    if any(abs(s * 10 - round(s * 10)) > 1e-9 or s < 1.0 for s in starts):
        raise SystemExit(f"--starts {args.starts}: expected multiples of 0.1 s, each >= 1 (the standing start)")

    sys.path.insert(0, ".")
    from train.tune import TUNE_SEED
    from uasc_jax import cache
    from uasc_jax import tuning as tn
    from uasc_jax.cli import Progress
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.intent_data import TRAIN_OPERATORS
    from uasc_jax.models import checkpoint as ck

    cache.enable_compilation_cache()
    t0 = time.time()
    p0 = sh.shared_params("Ours", ck.load_default("full"))
    theta0 = tn.nominal_theta(p0)
    ts = sc.trial_set(list(sc.SCENARIOS), args.trials_per_scenario, TRAIN_OPERATORS, TUNE_SEED)
    B = len(ts)
    ticks = int(round(H * 10))
    # one env of H-second chunks; the pool advances in 0.1 s map ticks to each start time
    env = sc.course_env(H)
    ctrl = sh.SharedController(env)
    m_b, axes = sc.course_model(env, ts)
    init, chunk = protocol.make_chunk_fns(env, ctrl, axes, ticks)
    _, tick = protocol.make_chunk_fns(env, ctrl, axes, 1)
    pb = lambda th: jax.vmap(tn.to_params, in_axes=(0, None))(jnp.broadcast_to(th, (B, th.shape[0])), p0)  # noqa: E731
    nominal = pb(theta0)
    state = init(nominal, m_b, *sc.trial_inputs(ts))
    pool, t = [], 0.0
    bar = Progress(int(round(starts[-1] * 10)), "pool", unit="tick")
    for k in range(int(round(starts[-1] * 10))):
        es, cs, _ = tick(nominal, m_b, *state)
        state, t = (es, cs), (k + 1) / 10
        if any(abs(t - s) < 1e-9 for s in starts):
            pool.append(state)
        bar.update(k + 1)
    bar.close()

    def j_of(theta):
        p = pb(theta)
        return np.concatenate([np.asarray(tn.batch_objective(*chunk(p, m_b, *st)[2])) for st in pool])

    cands = [(None, 0.0)] + [(i, s) for i in range(len(tn.TUNED)) for s in steps]
    bar = Progress(len(cands), "scan", unit="theta")
    js = {}
    for n, (i, s) in enumerate(cands):
        th = theta0 if i is None else theta0.at[i].add(s)
        js[(i, s)] = j_of(th)
        bar.update(n + 1)
    bar.close()
    j0 = js[(None, 0.0)]
    rows = []
    print(f"{len(j0)} start states ({B} trials x {len(starts)} starts {starts}), {H:g} s each; nominal J "
          f"{j0.mean():.4f} (sd {j0.std(ddof=1):.4f}); {time.time() - t0:.0f} s", file=sys.stderr)
    print(f"{'parameter':>14} {'step':>6} {'mean dJ':>9} {'s.e.':>7} {'z':>6} {'fell':>6}")
    for i, name in enumerate(tn.TUNED):
        for s in steps:
            d = js[(i, s)] - j0
            se = d.std(ddof=1) / np.sqrt(len(d))
            rows.append({"parameter": name, "step": s, "mean_dJ": float(d.mean()), "se": float(se),
                         "fell": int((d < 0).sum()), "states": len(d)})
            print(f"{name:>14} {s:>6g} {d.mean():>9.4f} {se:>7.4f} {d.mean() / se:>6.2f} {int((d < 0).sum()):>3}/{len(d)}")
    if args.out:
        from uasc_jax.cli import meta

        command = "python scripts/theta_scan.py " + " ".join(argv or sys.argv[1:])
        with open(args.out, "w") as f:
            json.dump({"command": command,
                       "nominal_J_mean": float(j0.mean()), "nominal_J": j0.tolist(), "rows": rows,
                       "starts": starts, "horizon_s": H, "trials": B, "wall_s": time.time() - t0,
                       "meta": meta([], wall_s=time.time() - t0, command=command)},
                      f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
