"""The authority dose-response: constant human authority alpha from 0 to 1 against Ours on the same paired trials.

    python -m eval.authority_sweep --out DIR [--alphas 0,0.1,...,1] [--trials-per-scenario N|auto]
                                   [--operators heldout|ood] [--seed S] [--quick]

Every constant alpha runs MSC-w/o-UA (the intent ensemble's command u_h*, the robot-safe command u_r*, the blend
of eq. 27 at a fixed alpha: Algorithm 1 without the uncertainty adaptation) and Ours runs the adaptive law
(eqs. 23-26), all in one batch of the evaluation's protocol runner on the same evaluation trials (held-out
operators by default). For each alpha and for Ours: success (Wilson interval), f_peak, e_rel, t_complete,
r_slip (bootstrap over trials), and the paired difference to Ours with its interval. Then the same trials split
by what Ours itself read in them: each trial's mean confidence gamma (eqs. 14-16) and mean locomotion risk eta
(eqs. 20-21) over its walk, cut at the terciles of Ours' trials into 3 x 3 cells; in every cell the best
constant alpha (highest success, then lower f_peak) against Ours, paired, with the interval, and whether
adaptive authority wins, loses or is inside the noise there.

Writes DIR/authority_sweep.json (`alphas`, `curve` {alpha: {metric: summary}}, `ours`, `diff_vs_ours`
{alpha: {metric: {diff, ci, p}}}, `best_constant`, `cells`, `meta`) and DIR/authority_sweep.png.
`--trials-per-scenario auto` (the default): 1 per scenario on a CPU, 200 on a GPU (1000 paired trials a point).
`--quick`: the forward scenario, alphas 0, 0.5, 1, 6 s (a CPU smoke run).
"""

from __future__ import annotations

import os
import sys
import time

METRICS = ("r_succ", "f_peak", "e_rel", "t_complete", "r_slip", "f_avg")
CPU_TRIALS, GPU_TRIALS = 1, 200
ALPHAS = tuple(round(0.1 * i, 1) for i in range(11))
CELL_AXES = ("gamma", "eta")


def parse_alphas(text: str) -> tuple:
    from uasc_jax.config import ConfigError

    try:
        vals = tuple(float(a) for a in text.split(",") if a.strip())
    except ValueError:
        raise ConfigError(f"--alphas {text!r}: expected comma-separated numbers") from None
    if not vals or not all(0.0 <= a <= 1.0 for a in vals) or len(set(vals)) != len(vals):
        raise ConfigError(f"--alphas {text!r}: expected distinct authorities in [0, 1]")
    return vals


def label(a: float) -> str:
    return f"alpha={a:g}"


def trial_means(rec, crec, per, key: str):
    """[B] each trial's mean of crec[key] over its walk (`metrics.walk_mask`)."""
    import jax.numpy as jnp
    import numpy as np

    from uasc_jax.evaluation import metrics as mt

    x = np.asarray(crec[key], float)
    walk = np.asarray(mt.walk_mask(x.shape[1], jnp.asarray(per["t_complete"]), jnp.asarray(per["time_limit"])))
    return np.sum(x * walk, 1) / np.maximum(walk.sum(1), 1)


def tercile_cells(g, e) -> list:
    """[(name, mask [B])] of the 3 x 3 cells of two per-trial values cut at their terciles (low, mid, high)."""
    import numpy as np

    names = ("low", "mid", "high")

    def cut(x):
        q = np.quantile(x, [1 / 3, 2 / 3])
        return np.digitize(x, q)

    cg, ce = cut(g), cut(e)
    return [(f"gamma {names[i]} x eta {names[j]}", (cg == i) & (ce == j)) for i in range(3) for j in range(3)]


def best_constant(summaries: dict, alphas) -> float:
    """The alpha of the highest success, ties broken by the lower f_peak (then the lower alpha)."""
    def key(a):
        s = summaries[label(a)]
        fp = s["f_peak"]["mean"]
        return (s["r_succ"]["mean"], -(fp if fp is not None else float("inf")), -a)

    return max(alphas, key=key)


def sub(per: dict, mask) -> dict:
    return {k: v[mask] for k, v in per.items()}


def analyse(per: dict, alphas, g, e) -> dict:
    """Curve, Ours, paired differences, the best constant and the gamma x eta cells from the per-trial results
    {configuration label: `metrics.evaluate_trials`} (constants under `label(a)`, and "Ours") and Ours' per-trial
    mean gamma g and eta e [B]."""
    import numpy as np

    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import stats as st

    def summ(p):
        return {k: st.summary(p, k) for k in METRICS}

    def diffs(pa, pb):
        pv = {k: mt.wilcoxon_p(np.asarray(pa[k], float), np.asarray(pb[k], float)) for k in METRICS
              if k not in ("r_succ", "r_slip")}
        return {k: st.paired_diff(pa, pb, k, pv.get(k)) for k in METRICS}

    curve = {label(a): summ(per[label(a)]) for a in alphas}
    out = {"curve": curve, "ours": summ(per["Ours"]),
           "diff_vs_ours": {label(a): diffs(per[label(a)], per["Ours"]) for a in alphas}}
    best = best_constant(curve, alphas)
    out["best_constant"] = {"alpha": best, "diff_vs_ours": out["diff_vs_ours"][label(best)]}
    cells = {}
    for name, m in tercile_cells(g, e):
        n = int(m.sum())
        if n < 2:
            cells[name] = {"trials": n}
            continue
        cs = {label(a): summ(sub(per[label(a)], m)) for a in alphas}
        b = best_constant(cs, alphas)
        d = diffs(sub(per[label(b)], m), sub(per["Ours"], m))
        lo, hi = d["r_succ"]["ci"]
        verdict = ("inside the noise" if lo is None or (lo <= 0 <= hi)
                   else "adaptive loses" if lo > 0 else "adaptive wins")
        cells[name] = {"trials": n, "gamma_range": [float(g[m].min()), float(g[m].max())],
                       "eta_range": [float(e[m].min()), float(e[m].max())], "best_alpha": b,
                       "best": cs[label(b)], "ours": summ(sub(per["Ours"], m)), "best_minus_ours": d,
                       "verdict_success": verdict}
    out["cells"] = cells
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("eval.authority_sweep", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--alphas", default=",".join(f"{a:g}" for a in ALPHAS), help="comma-separated constant authorities")
    ap.add_argument("--trials-per-scenario", default="auto",
                    help=f"evaluation trials per scenario, or 'auto': {CPU_TRIALS} on a CPU, {GPU_TRIALS} on a GPU")
    ap.add_argument("--operators", default="heldout", help="heldout (the evaluation's people) or ood")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (never the tuning or intent data seed)")
    ap.add_argument("--quick", action="store_true", help="forward scenario, alphas 0, 0.5, 1, 6 s (a CPU smoke run)")
    args = ap.parse_args(argv)
    from uasc_jax.cli import trials_per_scenario
    from uasc_jax.evaluation.protocol import operator_set

    trials_per_scenario(args.trials_per_scenario, "cpu", CPU_TRIALS, GPU_TRIALS)  # bad values fail before JAX
    operator_set(args.operators)
    alphas = (0.0, 0.5, 1.0) if args.quick else parse_alphas(args.alphas)

    import jax
    import numpy as np

    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta, pyplot, write_json
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    backend = jax.default_backend()
    tps = trials_per_scenario(args.trials_per_scenario, backend, CPU_TRIALS, GPU_TRIALS)
    cache.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    base = sh.load_baseline_params()
    scen = ["forward"] if args.quick else list(sc.SCENARIOS)
    entries = [(label(a), "MSC-w/o-UA", {"fog_gain": float(base["fog_gain"]),
                                         "alpha_const": {"FASC": a, "MSC-w/o-UA": a}}) for a in alphas]
    entries.append(("Ours", "Ours"))
    t0 = time.time()
    print(f"{len(alphas)} constant authorities and Ours x {len(scen) * tps} paired trials ({backend}) ...", file=sys.stderr)
    bar = Progress(1, "authority sweep")
    res = protocol.run_configs(entries, scen, tps, operators=args.operators, seed=args.seed,
                               horizon_s=6.0 if args.quick else None,
                               progress=lambda d, total, lab: bar.update(d, "", total))
    bar.close()
    per = {}
    for name, r in res.items():
        p = mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)
        p["time_limit"] = np.asarray(r.time_limits, float)
        per[name] = p
    ours = res["Ours"]
    g = trial_means(ours.rec, ours.crec, per["Ours"], "gamma")
    e = trial_means(ours.rec, ours.crec, per["Ours"], "eta")
    out = {"alphas": list(alphas), "trials": len(ours.trials), "operators": args.operators, "scenarios": scen,
           "method": "MSC-w/o-UA at each constant alpha; Ours adaptive", **analyse(per, alphas, g, e),
           "meta": meta(["eval.authority_sweep"] + argv, seed=args.seed, wall_s=time.time() - t0,
                        phase_s=dict(ours.phase_s))}
    write_json(os.path.join(args.out, "authority_sweep.json"), out)
    _plot(pyplot(os.path.join(args.out, "authority_sweep.png")), out, os.path.join(args.out, "authority_sweep.png"))
    print(summary_text(out))
    return 0


def summary_text(out) -> str:
    lines = [f"Authority sweep: {out['trials']} paired trials a point ({out['operators']} operators)", "",
             "| alpha | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]

    def cell(s):
        if s["mean"] is None:
            return "-"
        lo, hi = s["ci"]
        return f"{s['mean']:.2f}" + ("" if lo is None else f" [{lo:.2f}, {hi:.2f}]")

    for a in out["alphas"]:
        lines.append(f"| {a:g} | " + " | ".join(cell(out["curve"][label(a)][k]) for k in METRICS) + " |")
    lines.append("| Ours | " + " | ".join(cell(out["ours"][k]) for k in METRICS) + " |")
    b = out["best_constant"]
    d = b["diff_vs_ours"]["r_succ"]
    lines += ["", f"Best constant: alpha = {b['alpha']:g}; success minus Ours {d['diff']:+.1f} "
              f"[{d['ci'][0] if d['ci'][0] is None else round(d['ci'][0], 1)}, "
              f"{d['ci'][1] if d['ci'][1] is None else round(d['ci'][1], 1)}] points", ""]
    for name, c in out["cells"].items():
        if "verdict_success" in c:
            dd = c["best_minus_ours"]["r_succ"]
            lines.append(f"- {name}: {c['trials']} trials, best alpha {c['best_alpha']:g}, best - Ours success "
                         f"{dd['diff']:+.1f}: {c['verdict_success']}")
        else:
            lines.append(f"- {name}: {c['trials']} trials")
    return "\n".join(lines)


def _plot(plt, out, path):
    if plt is None:
        return
    import numpy as np

    from uasc_jax.cli import save_figure, summary_errorbars

    a = np.asarray(out["alphas"])
    fig, axes = plt.subplots(1, 5, figsize=(16, 3.2))
    for ax, k in zip(axes, ("r_succ", "f_peak", "e_rel", "t_complete", "r_slip")):
        y, err = summary_errorbars([out["curve"][label(x)][k] for x in out["alphas"]])
        ax.errorbar(a, y, yerr=err, fmt="o-", capsize=2, label="constant alpha")
        o = out["ours"][k]
        if o["mean"] is not None:
            ax.axhline(o["mean"], color="tab:red", lw=1, label="Ours (adaptive)")
            if o["ci"][0] is not None:
                ax.axhspan(o["ci"][0], o["ci"][1], color="tab:red", alpha=0.15)
        ax.set_xlabel("alpha (human authority)")
        ax.set_title(k)
    axes[0].legend(fontsize=7)
    save_figure(plt, fig, path)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
