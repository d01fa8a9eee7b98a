"""Table II methods with parameter overrides on the evaluation's (or the tuning) paired trials: run before changing a default.

The evaluation protocol (eval.evaluate's trials and rules), all configurations in one batch on the same
paired trials: what a default would change before it is changed.

    python scripts/protocol_variants.py [--trials-per-scenario 30] [--scenarios forward,...] [--seed 0]
        [--out FILE.json] METHOD[:group.field=value,...] ...
    e.g. python scripts/protocol_variants.py Ours UASC-w/o-TFA Ours:foothold.supp_margin_m=0.08
         python scripts/protocol_variants.py --tuning Ours Ours:theta.lambda_delta=2 Ours:auth.alpha_min=0

Each argument is a Table II method, optionally with comma-separated overrides of its locomotion
parameters (`loco_params()` groups gait / foothold / wbc / loco, as scripts/push_sweep.py), of a scalar of
another SharedParams group (`auth.lambda_delta=5`, `conf.lambda_h=2`, ...) or a step along a coordinate of
train.tune's theta (`theta.lambda_delta=2`: lambda_delta times e^2; `tuning.TUNED` names them). Prints, per
configuration: success, slip rate, support margin, peak force, e_v, acc_mu, the failures by rule, success by
scenario, and the slipped support phases by course part (asphalt before the section, the rough/blocks
section, the obstacle zone, after); p-values are the two-sided Wilcoxon signed-rank test against the first
configuration, paired by trial. --out writes the same as JSON.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

DIFF_METRICS = ("r_succ", "f_peak", "r_slip", "e_rel", "t_complete", "acc_mu")  # the paper's six headline metrics
SHARED_GROUPS = ("auth", "conf", "human", "safe", "force", "method")  # SharedParams' groups of scalar parameters


def _override(spec: str):
    """'foothold.supp_margin_m=0.08,auth.lambda_delta=5,theta.lambda_h=+1' -> (SharedParams -> SharedParams).

    Three kinds of item: a locomotion parameter (`group.field=value`, groups gait / foothold / wbc / loco:
    `override_loco_params`); a scalar of another SharedParams group (`auth.`, `conf.`, `human.`, `safe.`,
    `force.`, `method.`); `theta.NAME=STEP`, a step along one coordinate of train.tune's unconstrained vector
    (`tuning.TUNED`: a step of 1 multiplies a gain by e, moves beta's logit or a risk weight's logit by 1), the
    same move scripts/theta_scan.py makes, here judged on whole trials by the protocol's own rules. Only the
    parameters an item names change (a theta step sets its own value, or the five risk weights for a w_ step;
    the others keep their exact values). A bad spec is named before anything is compiled."""
    import dataclasses
    import typing

    import jax.numpy as jnp

    from uasc_jax import tuning as tn
    from uasc_jax.control.locomotion import loco_params, override_loco_params
    from uasc_jax.control.shared import SharedParams

    loco, groups, steps = [], [], {}
    kinds = typing.get_type_hints(SharedParams)  # group -> its parameter class (only field names are read here)
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        group, _, name = key.partition(".")
        if not value or not name:
            raise ValueError(f"override {item!r}: expected group.field=value")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"override {item!r}: {value!r} is not a number") from None
        if group == "theta":
            if name not in tn.TUNED:
                raise ValueError(f"override {key!r}: theta has the coordinates {', '.join(tn.TUNED)}")
            steps[name] = steps.get(name, 0.0) + v
        elif group in SHARED_GROUPS:
            if name not in {f.name for f in dataclasses.fields(kinds[group])}:
                raise ValueError(f"override {key!r}: no such parameter in SharedParams.{group}")
            groups.append((group, name, v))
        else:
            loco.append(item)
    loco_spec = ",".join(loco)
    override_loco_params(loco_params(), loco_spec)  # names a bad locomotion item now

    def apply(p):
        if loco_spec:
            p = p.replace(loco=override_loco_params(p.loco, loco_spec))
        for group, name, v in groups:
            sub = getattr(p, group)
            old = jnp.asarray(getattr(sub, name))
            if old.ndim != 0:
                raise ValueError(f"override {group}.{name}: not a scalar (shape {old.shape})")
            p = p.replace(**{group: sub.replace(**{name: jnp.asarray(v, old.dtype)})})
        if steps:
            theta = tn.nominal_theta(p)
            for name, s in steps.items():
                theta = theta.at[tn.TUNED.index(name)].add(s)
            values = tn.tuned_values(theta)
            changed = {"risk_weights" if n.startswith("w_") else n for n in steps}
            for n in sorted(changed):
                p = tn.TUNABLE[n](p, values[n])
        return p

    return apply


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("configs", nargs="+", help="METHOD[:group.field=value,...]")
    ap.add_argument("--trials-per-scenario", type=int, default=30)
    ap.add_argument("--scenarios", default="forward,backward,rightward,leftward,s_bend")
    ap.add_argument("--seed", type=int, default=None, help="default 0, or the tuning seed with --tuning")
    ap.add_argument("--tuning", action="store_true",
                    help="the baselines' tuning trials instead (training operators 0-7, the tuning seed): choose a "
                         "value here, then see it on the evaluation trials")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--emulate-tf32", action="store_true",
                    help="round every float32 dot's operands to TF32 (scripts/tf32_emulation.py: what an H100 "
                         "computes at JAX's default matmul precision)")
    ap.add_argument("--tf32-only", default="",
                    help="with --emulate-tf32: comma-separated path substrings; only dots from those files are "
                         "rounded (e.g. mujoco/mjx, uasc_jax/)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if args.tf32_only and not args.emulate_tf32:
        ap.error("--tf32-only needs --emulate-tf32")
    if args.emulate_tf32:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import tf32_emulation

        tf32_emulation.install(tuple(x for x in args.tf32_only.split(",") if x))
    from uasc_jax import cache
    from uasc_jax.cli import meta
    from uasc_jax.control.shared import METHODS
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import outcome as oc
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.evaluation import stats as st

    entries = []
    for c in args.configs:
        name, _, spec = c.partition(":")
        if name not in METHODS:
            ap.error(f"{name!r} is not a Table II method {METHODS}")
        try:
            entries.append((c, name, None, _override(spec)) if spec else c)
        except ValueError as e:
            ap.error(str(e))
    scenarios = [s for s in args.scenarios.split(",") if s]
    cache.enable_compilation_cache()
    t0 = time.time()
    if args.seed is None:
        args.seed = protocol.TUNING_SEEDS[0] if args.tuning else 0
    res = protocol.run_configs(entries, scenarios, args.trials_per_scenario,
                               range(8) if args.tuning else "heldout", args.seed, tuning=args.tuning,
                               progress=lambda d, n, _: print(f"chunk {d}/{n}", file=sys.stderr, flush=True))
    wall = time.time() - t0
    per = {k: mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits) for k, r in res.items()}
    first = args.configs[0]
    p = mt.p_values(per, reference=first)
    trials = next(iter(res.values())).trials
    names = np.asarray(trials.scenarios)
    command = " ".join(["python scripts/protocol_variants.py"] + list(argv if argv is not None else sys.argv[1:]))
    out = {"meta": meta([], command=command, seed=args.seed, wall_s=wall, tuning=args.tuning, emulate_tf32=args.emulate_tf32,
                        tf32_only=args.tf32_only, tf32_dots=tf32_emulation.COUNTS if args.emulate_tf32 else None),
           "configs": {}}
    for k, r in res.items():
        agg = mt.aggregate(per[k])
        prog = oc.progress(r.rec, r.trials.directions)
        inc = np.diff(np.asarray(r.crec["slip_phases"]), axis=1, prepend=0)
        parts = {"asphalt": 0, "section": 0, "obstacle": 0, "after": 0}
        for b in range(len(prog)):
            for part, m in sc.segment_masks(prog[b], r.trials.sections[b]).items():
                parts["section" if part in ("rough", "blocks") else part] += int(inc[b][m].sum())
        succ = np.asarray(per[k]["success"], bool)
        out["configs"][k] = {
            "metrics": agg, "failures": mt.failure_counts(per[k]), "slip_phases_by_part": parts,
            "r_succ_by_scenario": {s: float(100 * succ[names == s].mean()) for s in scenarios},
            "p_vs_first": p.get(k),
            # paired on the same trials, with the evaluation's 95 % bootstrap interval (McNemar's p for success)
            "diff_vs_first": None if k == first else {
                x: st.paired_diff(per[k], per[first], x, (p.get(k) or {}).get(x)) for x in DIFF_METRICS}}

    def val(x):
        return x["mean"] if isinstance(x, dict) else x

    tf32 = ""
    if args.emulate_tf32:
        tf32 = f"; float32 dots rounded to TF32 {tf32_emulation.COUNTS}"
        if args.tf32_only:
            tf32 += f" (only from {args.tf32_only})"
    print(f"{len(trials)} paired trials per configuration ({'tuning' if args.tuning else 'evaluation'} trials), seed "
          f"{args.seed}, {wall:.0f} s; p against {first!r}{tf32}")
    for k, o in out["configs"].items():
        m, pk = o["metrics"], o["p_vs_first"] or {}
        cols = " ".join(f"{x} {val(m[x]):.3f}{'*' if pk.get(x) is not None and pk[x] < 0.05 else ''}"
                        for x in ("r_succ", "r_slip", "m_stab", "f_peak", "e_v", "acc_mu"))
        d = o["diff_vs_first"]
        if d:
            cols += "\n  minus first: " + " ".join(
                f"{x} {d[x]['diff']:+.3f} [{d[x]['ci'][0]:+.3f}, {d[x]['ci'][1]:+.3f}]" for x in DIFF_METRICS
                if d[x]["diff"] is not None)
        print(f"{k}\n  {cols}\n  failures {o['failures']}\n  success by scenario {o['r_succ_by_scenario']}\n"
              f"  slipped support phases by part {o['slip_phases_by_part']}")
    if args.out:
        from uasc_jax.cli import write_json

        write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
