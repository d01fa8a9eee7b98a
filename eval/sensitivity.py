"""Risk-weight sensitivity (paper Sec. IV-A, eq. 22): the analysis and a closed-loop sweep.

    python -m eval.sensitivity --out DIR [--quick] [--scenarios ...] [--trials-per-scenario N]
                               [--factors F,F,...] [--seed S]

1. The paper's analysis. Each nominal risk weight of eq. (21) ([0.18, 0.18, 0.20, 0.22, 0.22]) is
   scaled by 0.9 or 1.1 and the vector renormalised: 2^5 = 32 corners. `max_l1` is the largest l1
   distance of a corner to the nominal vector, `bound` = max_l1 / 2 the bound of eq. (22) on the
   change of the unclipped risk score sum_i w_i cue_i for cues in [0, 1]. `empirical_max_delta_eta`
   is the largest |eta' - eta| of the unclipped score over the risk-cue samples the controller saw
   in the sweep's own closed-loop rollouts (every 50 Hz tick of every trial up to its completion or
   time limit, over all corners), `n_samples` how many; it can never exceed `bound`.
2. A closed-loop sweep: Ours with the nominal weights, the 32 corners, and a 1-D sweep (each weight
   scaled by each of `--factors`, the vector renormalised) on the same paired trials (held-out
   operators), all as ONE batched evaluation: the weight vector is a batch axis of the controller's
   parameters (`protocol.run_configs` entries with a params_fn), not a Python loop. Per weight vector:
   success rate (%), mean peak force (N), slip rate (% of support phases), the mean effective
   authority alpha~ (eq. 26, over each trial's walk) and how many paired trials change outcome
   (success <-> failure) against the nominal weights.

Writes DIR/sensitivity.json (keys `max_l1`, `bound`, `empirical_max_delta_eta`, `n_samples`,
`corners` [{weights, success_rate, f_peak, r_slip, mean_alpha, changed_outcomes}], `sweep_1d`,
`nominal`, `units`, `meta`) and DIR/sensitivity.png. `--quick` (a CPU run within about 5 minutes):
the forward scenario, one trial, factors 0.5 and 1.5; its samples fall short of the full run's
>= 100 000 (the full run: every scenario, 2 trials, five factors).
"""

from __future__ import annotations

import os
import sys
import time

QUICK = dict(scenarios=("forward",), trials=1, factors=(0.5, 1.5))
FULL = dict(trials=2, factors=(0.5, 0.75, 1.25, 1.5, 2.0))


def weight_vectors(factors):
    """[(label, weights)]: nominal, the 32 corners of eq. (22) (`corner00`..), the 1-D sweep
    (`w_h x0.5`, ...: one weight scaled, renormalised)."""
    import numpy as np

    from uasc_jax.control import authority as au

    w = np.asarray(au.RISK_WEIGHTS, np.float64)
    out = [("nominal", w)]
    out += [(f"corner{i:02d}", c) for i, c in enumerate(au.perturbed_weight_corners(w, 0.1))]
    for i, name in enumerate(au.RISK_WEIGHT_NAMES):
        for f in factors:
            v = w.copy()
            v[i] *= f
            out.append((f"{name} x{f:g}", v / v.sum()))
    return out


def delta_eta_samples(cues, corners, w):
    """|eta' - eta| of the unclipped eq. (21) score, the largest over `corners` [K, 5], per cue sample
    [N, 5] (float64): max_k |cues (c_k - w)|."""
    import numpy as np

    d = np.asarray(corners, np.float64) - np.asarray(w, np.float64)[None]
    return np.max(np.abs(np.asarray(cues, np.float64) @ d.T), axis=1)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("eval.sensitivity", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--quick", action="store_true", help="CPU-sized: forward scenario, 1 trial, factors 0.5,1.5")
    ap.add_argument("--scenarios", default=None, help="comma-separated scenarios (default: all five; quick: forward)")
    ap.add_argument("--trials-per-scenario", type=int, default=None, help="paired trials per scenario (default 2; quick 1)")
    ap.add_argument("--factors", default=None,
                    help="1-D sweep: comma-separated scale factors of each weight (default 0.5,0.75,1.25,1.5,2; quick 0.5,1.5)")
    ap.add_argument("--seed", type=int, default=0, help="trial seed (default 0; the tuning seed 777 is refused)")
    ap.add_argument("--horizon-s", type=float, default=None,
                    help="simulate at most this long (default: the longest time limit; shorter: a smoke run in "
                         "which trials still walking at the horizon count as not completed)")
    args = ap.parse_args(argv)

    from uasc_jax.evaluation import scenarios as sc

    base = QUICK if args.quick else FULL
    if args.scenarios is not None:
        scenarios = tuple(x.strip() for x in args.scenarios.split(",") if x.strip())
    else:
        scenarios = base.get("scenarios", tuple(sc.SCENARIOS))
    scenarios = sc.check_scenarios(scenarios)
    trials = args.trials_per_scenario if args.trials_per_scenario is not None else base["trials"]
    if trials < 1:
        raise ValueError(f"--trials-per-scenario {trials} must be >= 1")
    try:
        factors = (tuple(float(x) for x in args.factors.split(",") if x.strip()) if args.factors is not None
                   else base["factors"])
    except ValueError:
        raise ValueError(f"--factors {args.factors!r}: expected comma-separated numbers") from None
    if any(not f > 0 for f in factors):
        raise ValueError(f"--factors {factors}: every factor must be > 0")

    import jax.numpy as jnp
    import numpy as np

    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta, write_json
    from uasc_jax.control import authority as au
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import protocol

    cache.enable_compilation_cache()
    t0 = time.time()
    vecs = weight_vectors(factors)

    def with_weights(w):
        return lambda p: p.replace(auth=p.auth.replace(risk_weights=jnp.asarray(w, jnp.float32)))

    entries = [(label, "Ours", None, with_weights(w)) for label, w in vecs]
    n_trials = trials * len(scenarios)
    print(f"sensitivity: {len(vecs)} weight vectors x {n_trials} paired trials as one batch of {len(vecs) * n_trials} "
          "closed-loop envs (compiles once: about 2 minutes on a 2-core CPU) ...", file=sys.stderr, flush=True)
    bar = Progress(1, "rollout", unit="chunk")
    res = protocol.run_configs(entries, scenarios, trials, "heldout", args.seed, horizon_s=args.horizon_s,
                               progress=lambda done, total, label: bar.update(done, f"{len(vecs)} weight vectors", total))
    bar.close()

    w0 = np.asarray(au.RISK_WEIGHTS, np.float64)
    corners = au.perturbed_weight_corners(w0, 0.1)
    max_l1 = float(np.max(np.abs(corners - w0[None]).sum(1)))
    bound = au.risk_change_bound(w0, corners[int(np.argmax(np.abs(corners - w0[None]).sum(1)))])

    rows, samples = {}, []
    nominal_success = None
    for label, w in vecs:
        r = res[label]
        per = mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)
        T = np.asarray(r.crec["alpha_eff"]).shape[1]
        t = (np.arange(T) + 1) / 50.0
        end = np.where(np.isfinite(per["t_complete"]), per["t_complete"], r.time_limits)
        upto = t[None, :] <= end[:, None]
        walk = np.asarray(mt.walk_mask(T, jnp.asarray(per["t_complete"]), jnp.asarray(r.time_limits)))
        samples.append(np.asarray(r.crec["cues"], np.float64)[upto])
        agg = mt.aggregate(per, ("f_peak", "r_slip", "r_succ"))
        alpha = np.asarray(r.crec["alpha_eff"], np.float64)
        if nominal_success is None:
            nominal_success = per["success"]
        rows[label] = {"weights": [round(float(x), 6) for x in w], "success_rate": agg["r_succ"],
                       "f_peak": agg["f_peak"]["mean"], "r_slip": agg["r_slip"],
                       "mean_alpha": float(alpha[walk].mean()) if walk.any() else None,
                       "changed_outcomes": int(np.sum(per["success"] != nominal_success)),
                       "failures": {k: int(per[k].sum()) for k in ("margin", "force", "slip", "obstacle", "fall",
                                                                     "timeout")}}
    cues = np.concatenate(samples, 0)
    d_eta = delta_eta_samples(cues, corners, w0)
    emp = float(d_eta.max()) if len(d_eta) else None
    sweep = []
    for label, _ in vecs:
        if " x" in label:
            name, f = label.split(" x")
            sweep.append({"weight": name, "factor": float(f), **rows[label]})
    out = {
        "max_l1": round(max_l1, 6), "bound": round(bound, 6), "empirical_max_delta_eta": emp,
        "n_samples": int(len(d_eta)), "bound_holds": bool(emp is None or emp <= bound + 1e-9),
        "nominal": rows["nominal"],
        "corners": [rows[f"corner{i:02d}"] for i in range(len(corners))],
        "sweep_1d": sweep,
        "trials_per_vector": n_trials,
        "units": {"max_l1": "1", "bound": "1 (risk score)", "empirical_max_delta_eta": "1 (risk score)",
                  "success_rate": "%", "f_peak": "N", "r_slip": "% of support phases",
                  "mean_alpha": "1 (eq. 26, mean over the walk)", "changed_outcomes": "paired trials"},
        "meta": meta(["eval.sensitivity"] + argv, seed=args.seed, wall_s=time.time() - t0, scenarios=list(scenarios),
                     trials_per_scenario=trials, factors=list(factors), quick=bool(args.quick),
                     horizon_s=args.horizon_s),
    }
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "sensitivity.json"), out)
    _plot(os.path.join(args.out, "sensitivity.png"), out, d_eta)
    print(_summary(out))
    print(f"wrote {os.path.join(args.out, 'sensitivity.json')} ({out['meta']['wall_s']:.0f} s)", file=sys.stderr)
    return 0


def _summary(out) -> str:
    c = out["corners"]
    sr = [x["success_rate"] for x in c]
    fp = [x["f_peak"] for x in c if x["f_peak"] is not None]
    lines = [f"eq. (22): max_l1 {out['max_l1']:.4f}, bound {out['bound']:.4f}; empirical max |eta'-eta| "
             f"{out['empirical_max_delta_eta']:.4f} over {out['n_samples']:,} closed-loop cue samples",
             f"nominal: success {out['nominal']['success_rate']:.1f} %, f_peak {out['nominal']['f_peak']:.1f} N, "
             f"mean alpha~ {out['nominal']['mean_alpha']:.3f} ({out['trials_per_vector']} paired trials)",
             f"32 corners: success {min(sr):.1f}-{max(sr):.1f} %, f_peak {min(fp):.1f}-{max(fp):.1f} N, "
             f"trials changing outcome: at most {max(x['changed_outcomes'] for x in c)}"]
    for s in out["sweep_1d"]:
        lines.append(f"  {s['weight']:>18} x{s['factor']:<4g} success {s['success_rate']:5.1f} %  f_peak "
                     f"{s['f_peak']:5.1f} N  mean alpha~ {s['mean_alpha']:.3f}  changed {s['changed_outcomes']}")
    return "\n".join(lines)


def _plot(path, out, d_eta):
    from uasc_jax.cli import pyplot

    plt = pyplot(path)
    if plt is None:
        return
    import numpy as np

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    c = out["corners"]
    k = np.arange(len(c))
    ax[0].bar(k, [x["success_rate"] for x in c], color="tab:blue", alpha=0.7, label="corner success (%)")
    ax[0].axhline(out["nominal"]["success_rate"], color="k", ls="--", label="nominal success")
    ax2 = ax[0].twinx()
    ax2.plot(k, [x["f_peak"] for x in c], "o-", color="tab:red", ms=3, label="f_peak (N)")
    ax2.axhline(out["nominal"]["f_peak"], color="tab:red", ls=":")
    ax2.set_ylabel("mean peak force (N)")
    ax[0].set(xlabel="corner (+-10 % per weight, renormalised)", ylabel="success (%)",
              title="eq. (22) corners in the closed loop")
    ax[0].legend(loc="lower left", fontsize=7)
    for name in dict.fromkeys(s["weight"] for s in out["sweep_1d"]):
        pts = sorted([(1.0, out["nominal"]["mean_alpha"])] +
                     [(s["factor"], s["mean_alpha"]) for s in out["sweep_1d"] if s["weight"] == name])
        ax[1].plot(*zip(*pts), "o-", label=name)
    ax[1].set(xlabel="weight scale factor (renormalised)", ylabel="mean effective authority alpha~",
              title="1-D sweep of each risk weight")
    ax[1].legend(fontsize=7)
    ax[2].hist(d_eta, bins=60, color="tab:gray")
    ax[2].axvline(out["bound"], color="r", label=f"eq. (22) bound {out['bound']:.4f}")
    ax[2].set(xlabel="max over corners |eta' - eta| (unclipped)", ylabel="samples",
              title=f"{out['n_samples']:,} closed-loop risk-cue samples")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
