"""The authority dose-response: constant human authority alpha from 0 to 1 against Ours on the same paired trials.

    python -m eval.authority_sweep --out DIR [--alphas 0,0.1,...,1] [--trials-per-scenario N|auto]
                                   [--operators heldout|ood] [--seed S] [--readings all|none|NAME,...]
                                   [--groups K|auto] [--quick]

Every constant alpha runs MSC-w/o-UA (the intent ensemble's command u_h*, the robot-safe command u_r*, the blend
of eq. 27 at a fixed alpha: Algorithm 1 without the uncertainty adaptation) and Ours runs the adaptive law
(eqs. 23-26), all in one batch of the evaluation's protocol runner on the same evaluation trials (held-out
operators by default). For each alpha and for Ours: success (Wilson interval), f_peak, e_rel, t_complete,
r_slip (bootstrap over trials), and the paired difference to Ours with its interval. Then the same trials split
by what Ours itself read in them: each trial's mean confidence gamma (eqs. 14-16) and mean locomotion risk eta
(eqs. 20-21) over its walk, cut at the terciles of Ours' trials into 3 x 3 cells; in every cell the best
constant alpha (highest success, then lower f_peak) against Ours, paired, with the interval, and whether
adaptive authority wins, loses or is inside the noise there.

The readings (`READINGS`): where the paper is silent the controller keeps a documented default and makes the
alternative a parameter; each alternative runs on the same trials, against the configuration it changes (Ours,
or MSC-w/o-UA at its tuned constant alpha): J_prog aimed at u_h* instead of the tracked person, Phi without the
shrink, the admittance (eq. 40) without gamma for Ours and with it for MSC-w/o-UA, alpha_min 0 for Ours, and a
robot-safe command that optimises its yaw. `authority_trace` says what Ours' authority followed: the
correlation of its effective authority with gamma and with eta over the walk, eta's percentiles and how often
it passed eta_crit.

Writes DIR/authority_sweep.json (`alphas`, `curve` {alpha: {metric: summary}}, `ours`, `diff_vs_ours`
{alpha: {metric: {diff, ci, p}}}, `best_constant`, `cells`, `readings` {name: {configuration, reference,
summary, diff_vs_reference}}, `authority_trace` {configuration: ...}, `meta`), DIR/authority_sweep.png and
DIR/per_trial.npz (every configuration's per-trial results, `eval.evaluate.read_per_trial`; Ours' row also holds
each trial's walk_mean_gamma and walk_mean_eta).
`--trials-per-scenario auto` (the default): 1 per scenario on a CPU, 200 on a GPU (1000 paired trials a point).
`--groups auto`: the configurations in 1 batch on a CPU, 2 equal batches on a GPU (10 configurations x 1000
trials a batch, the size of the powered evaluation; equal batches share one compiled program).
`--quick`: the forward scenario, alphas 0, 0.5, 1, 6 s (a CPU smoke run). `--from-json FILE` redraws the figure
and reprints the summary of a written sweep.
"""

from __future__ import annotations

import os
import sys
import time

METRICS = ("r_succ", "f_peak", "e_rel", "t_complete", "r_slip", "f_avg")
CPU_TRIALS, GPU_TRIALS = 1, 200
ALPHAS = tuple(round(0.1 * i, 1) for i in range(11))
CELL_AXES = ("gamma", "eta")
MSC_TUNED = "MSC-w/o-UA (tuned alpha)"


def _set(group: str, **kw):
    """params_fn setting fields of one parameter group of `SharedParams` (float32 leaves: one compiled program)."""
    def fn(p):
        import jax.numpy as jnp

        g = getattr(p, group)
        return p.replace(**{group: g.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in kw.items()})})
    return fn


# name -> (configuration it changes: "Ours" or MSC_TUNED, parameter group, {field: value}, what it reads)
READINGS = {
    "Ours: J_prog toward u_h*": ("Ours", "safe", {"prog_to_uh": 1.0},
                                 "u_r*'s progress term aims at the human-oriented command, not the tracked person"),
    "Ours: Phi without the shrink": ("Ours", "human", {"shrink": 0.0},
                                     "u_h*'s direction normalised: uncertainty counted in alpha only"),
    "Ours: admittance without gamma": ("Ours", "method", {"admittance_gamma": 0.0}, "eq. (40) with gamma = 1"),
    "Ours: alpha_min 0": ("Ours", "auth", {"alpha_min": 0.0}, "eq. (23)'s floor at 0 (Table I: 0.2)"),
    "Ours: u_r* yaw": ("Ours", "safe", {"yaw_opt": 1.0}, "u_r* optimises its yaw (J_prog's heading term, the yaw arc)"),
    "MSC-w/o-UA: admittance with gamma": (MSC_TUNED, "method", {"admittance_gamma": 1.0},
                                          "eq. (40) with the live gamma, as Ours"),
    "MSC-w/o-UA: J_prog toward u_h*": (MSC_TUNED, "safe", {"prog_to_uh": 1.0}, "as for Ours"),
    "MSC-w/o-UA: u_r* yaw": (MSC_TUNED, "safe", {"yaw_opt": 1.0}, "as for Ours"),
}


def parse_readings(text: str) -> tuple:
    from uasc_jax.config import ConfigError

    if text == "all":
        return tuple(READINGS)
    if text == "none":
        return ()
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in READINGS]
    if bad or not names:
        raise ConfigError(f"--readings {text!r}: unknown {bad}; expected all, none or names from {list(READINGS)}")
    return names


def split_groups(entries: list, k: int) -> list:
    """`entries` in k batches of equal size (the last padded with copies of its last entry, under labels
    that are dropped): one compiled program for all of them."""
    size = -(-len(entries) // k)
    out = [list(entries[i * size:(i + 1) * size]) for i in range(k) if entries[i * size:(i + 1) * size]]
    last = out[-1]
    while len(last) < size:
        last.append((f"_pad{len(last)}",) + tuple(last[-1][1:]))
    return out


def authority_trace(rec, crec, per, alpha_min: float, eta_crit: float) -> dict:
    """What one configuration's authority followed over its trials' walks: Pearson correlations of the
    effective authority with gamma and with eta (samples pooled), eta's and gamma's 5/50/95th percentiles,
    the share of samples with eta above eta_crit and with the effective authority at alpha_min (Table I's 0.2,
    also for a reading that lowers it) or below."""
    import jax.numpy as jnp
    import numpy as np

    from uasc_jax.evaluation import metrics as mt

    a = np.asarray(crec["alpha_eff"], float)
    walk = np.asarray(mt.walk_mask(a.shape[1], jnp.asarray(per["t_complete"]), jnp.asarray(per["time_limit"])),
                      bool)
    a, g, e = a[walk], np.asarray(crec["gamma"], float)[walk], np.asarray(crec["eta"], float)[walk]

    def corr(x, y):
        return None if x.std() < 1e-9 or y.std() < 1e-9 else float(np.corrcoef(x, y)[0, 1])

    pct = lambda x: [round(float(v), 4) for v in np.percentile(x, [5, 50, 95])] if x.size else None  # noqa: E731
    return {"samples": int(a.size), "corr_alpha_gamma": corr(a, g), "corr_alpha_eta": corr(a, e),
            "eta_p5_p50_p95": pct(e), "gamma_p5_p50_p95": pct(g), "alpha_eff_p5_p50_p95": pct(a),
            "eta_above_crit_pct": float(100 * np.mean(e > eta_crit)) if e.size else None,
            "alpha_at_floor_pct": float(100 * np.mean(a <= alpha_min + 1e-3)) if a.size else None}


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
    summ, diffs = summaries, paired_diffs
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


def summaries(p: dict) -> dict:
    """{metric: `stats.summary`} of one configuration's per-trial results over METRICS."""
    from uasc_jax.evaluation import stats as st

    return {k: st.summary(p, k) for k in METRICS}


def paired_diffs(pa: dict, pb: dict) -> dict:
    """{metric: a - b with its paired interval and p} (`stats.paired_diff`; Wilcoxon's p for the means, McNemar's
    for success, none for the pooled slip rate)."""
    import numpy as np

    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import stats as st

    pv = {k: mt.wilcoxon_p(np.asarray(pa[k], float), np.asarray(pb[k], float)) for k in METRICS
          if k not in ("r_succ", "r_slip")}
    return {k: st.paired_diff(pa, pb, k, pv.get(k)) for k in METRICS}


def analyse_readings(per: dict, readings, a_msc: float, msc_key: str) -> dict:
    """Each reading's summary and its paired difference to the configuration it changes (`READINGS`; MSC_TUNED's
    per-trial results are per[msc_key], MSC-w/o-UA at its tuned alpha a_msc)."""
    out = {}
    for r in readings:
        ref, group, kw, what = READINGS[r]
        out[r] = {"configuration": ref if ref == "Ours" else f"MSC-w/o-UA at alpha {a_msc:g}",
                  "reference": ref, "change": {f"{group}.{k}": v for k, v in kw.items()}, "reads": what,
                  "summary": summaries(per[r]),
                  "diff_vs_reference": paired_diffs(per[r], per[msc_key if ref == MSC_TUNED else ref])}
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("eval.authority_sweep", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--from-json", default=None, metavar="FILE",
                    help="draw DIR/authority_sweep.png and print the summary from a written authority_sweep.json; runs nothing")
    ap.add_argument("--alphas", default=",".join(f"{a:g}" for a in ALPHAS), help="comma-separated constant authorities")
    ap.add_argument("--trials-per-scenario", default="auto",
                    help=f"evaluation trials per scenario, or 'auto': {CPU_TRIALS} on a CPU, {GPU_TRIALS} on a GPU")
    ap.add_argument("--operators", default="heldout", help="heldout (the evaluation's people) or ood")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (never the tuning or intent data seed)")
    ap.add_argument("--readings", default="all",
                    help="the paper-silent readings to run beside the curve: all, none or comma-separated names")
    ap.add_argument("--groups", default="auto", help="batches the configurations run in (auto: 1 on a CPU, 2 on a GPU)")
    ap.add_argument("--quick", action="store_true", help="forward scenario, alphas 0, 0.5, 1, 6 s (a CPU smoke run)")
    args = ap.parse_args(argv)
    if args.from_json:
        os.makedirs(args.out, exist_ok=True)
        print(replot(args.from_json, os.path.join(args.out, "authority_sweep.png")))
        return 0
    from uasc_jax.cli import trials_per_scenario
    from uasc_jax.evaluation.protocol import operator_set

    trials_per_scenario(args.trials_per_scenario, "cpu", CPU_TRIALS, GPU_TRIALS)  # bad values fail before JAX
    operator_set(args.operators)
    alphas = (0.0, 0.5, 1.0) if args.quick else parse_alphas(args.alphas)
    readings = parse_readings(args.readings)
    if args.groups != "auto" and not (args.groups.isdigit() and int(args.groups) >= 1):
        raise ValueError(f"--groups {args.groups!r}: expected a positive integer or auto")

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
    entries.append(("Ours", "Ours", None))
    a_msc = float(base["alpha_const"]["MSC-w/o-UA"])
    # the configuration MSC-w/o-UA's readings change: its curve point at the tuned alpha, or its own entry
    msc_key = label(a_msc) if a_msc in alphas else MSC_TUNED
    if msc_key == MSC_TUNED and any(READINGS[r][0] == MSC_TUNED for r in readings):
        entries.append((MSC_TUNED, "MSC-w/o-UA", None))
    for r in readings:
        ref, group, kw, _ = READINGS[r]
        entries.append((r, "Ours" if ref == "Ours" else "MSC-w/o-UA", None, _set(group, **kw)))
    k = (1 if backend == "cpu" else 2) if args.groups == "auto" else int(args.groups)
    batches = split_groups(entries, min(k, len(entries)))
    t0 = time.time()
    print(f"{len(alphas)} constant authorities, Ours and {len(readings)} readings x {len(scen) * tps} paired trials "
          f"({backend}, {len(batches)} batches) ...", file=sys.stderr)
    res, phases = {}, {}
    for i, batch in enumerate(batches):
        bar = Progress(1, f"authority sweep {i + 1}/{len(batches)}")
        r = protocol.run_configs(batch, scen, tps, operators=args.operators, seed=args.seed,
                                 horizon_s=6.0 if args.quick else None,
                                 progress=lambda d, total, lab: bar.update(d, "", total))
        bar.close()
        res.update({n: v for n, v in r.items() if not n.startswith("_pad")})
        phases[f"batch{i}"] = dict(next(iter(r.values())).phase_s)
    per = {}
    for name, r in res.items():
        p = mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)
        p["time_limit"] = np.asarray(r.time_limits, float)
        per[name] = p
    ours = res["Ours"]
    g = trial_means(ours.rec, ours.crec, per["Ours"], "gamma")
    e = trial_means(ours.rec, ours.crec, per["Ours"], "eta")
    ap0 = sh.au.authority_params()
    traced = ["Ours"] + [r for r in readings if READINGS[r][0] == "Ours"] + ([msc_key] if msc_key in res else [])
    traces = {n: authority_trace(res[n].rec, res[n].crec, per[n], float(ap0.alpha_min), float(ap0.eta_crit))
              for n in traced}
    out = {"alphas": list(alphas), "trials": len(ours.trials), "operators": args.operators, "scenarios": scen,
           "method": "MSC-w/o-UA at each constant alpha; Ours adaptive", **analyse(per, alphas, g, e),
           "readings": analyse_readings(per, readings, a_msc, msc_key), "authority_trace": traces,
           "meta": meta(["eval.authority_sweep"] + argv, seed=args.seed, wall_s=time.time() - t0,
                        phase_s=phases, msc_tuned_alpha=a_msc)}
    write_json(os.path.join(args.out, "authority_sweep.json"), out)
    from eval.evaluate import write_per_trial

    # every configuration's per-trial results, and Ours' per-trial mean gamma and eta (the cells' axes)
    per["Ours"] = dict(per["Ours"], walk_mean_gamma=g, walk_mean_eta=e)
    write_per_trial(os.path.join(args.out, "per_trial.npz"), per, ours.trials)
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

    def dtxt(d):
        lo, hi = d["ci"]
        if d["diff"] is None:
            return "-"
        return f"{d['diff']:+.2f}" + ("" if lo is None else f" [{lo:+.2f}, {hi:+.2f}]")

    if out.get("readings"):
        lines += ["", "Readings (minus the configuration each changes, paired):", "",
                  "| reading | success | f_peak | e_rel | t_complete |", "|---|---|---|---|---|"]
        for r, v in out["readings"].items():
            d = v["diff_vs_reference"]
            lines.append(f"| {r} | " + " | ".join(dtxt(d[k]) for k in ("r_succ", "f_peak", "e_rel", "t_complete"))
                         + " |")
    for n, t in out.get("authority_trace", {}).items():
        c = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
        lines.append(f"- {n}: corr(alpha_eff, gamma) {c(t['corr_alpha_gamma'])}, corr(alpha_eff, eta) "
                     f"{c(t['corr_alpha_eta'])}, eta p5/p50/p95 {t['eta_p5_p50_p95']}, eta > eta_crit "
                     f"{c(t['eta_above_crit_pct'])} %, alpha_eff at the floor {c(t['alpha_at_floor_pct'])} %")
    return "\n".join(lines)


def _plot(plt, out, path):
    """The curve (top row: each metric against alpha, Ours as a band) and, with readings, each reading's paired
    difference to the configuration it changes (bottom row: success and peak force, 95 % intervals)."""
    if plt is None:
        return
    import numpy as np

    from uasc_jax.cli import save_figure, summary_errorbars

    a = np.asarray(out["alphas"])
    readings = out.get("readings") or {}
    rows = 2 if readings else 1
    fig, axes = plt.subplots(rows, 5, figsize=(16, 3.2 * rows + (0.4 * len(readings) if readings else 0)),
                             squeeze=False)
    for ax, k in zip(axes[0], ("r_succ", "f_peak", "e_rel", "t_complete", "r_slip")):
        y, err = summary_errorbars([out["curve"][label(x)][k] for x in out["alphas"]])
        ax.errorbar(a, y, yerr=err, fmt="o-", capsize=2, label="constant alpha")
        o = out["ours"][k]
        if o["mean"] is not None:
            ax.axhline(o["mean"], color="tab:red", lw=1, label="Ours (adaptive)")
            if o["ci"][0] is not None:
                ax.axhspan(o["ci"][0], o["ci"][1], color="tab:red", alpha=0.15)
        ax.set_xlabel("alpha (human authority)")
        ax.set_title(k)
    axes[0][0].legend(fontsize=7)
    if readings:
        names = list(readings)
        ys = np.arange(len(names))
        for ax, k, unit in ((axes[1][0], "r_succ", "points"), (axes[1][1], "f_peak", "N")):
            d = [readings[n]["diff_vs_reference"][k] for n in names]
            x, err = summary_errorbars([{"mean": v["diff"], "ci": v["ci"]} for v in d])
            ax.errorbar(x, ys, xerr=err, fmt="o", capsize=2)
            ax.axvline(0.0, color="k", lw=0.8)
            ax.set_yticks(ys)
            ax.set_yticklabels(names if k == "r_succ" else [""] * len(names), fontsize=7)
            ax.invert_yaxis()
            ax.set_xlabel(f"{k}: reading - its reference ({unit})")
        for ax in axes[1][2:]:
            ax.axis("off")
    save_figure(plt, fig, path)


def replot(json_path: str, png_path: str) -> str:
    """The figure and the summary text again from a written authority_sweep.json (`--from-json`)."""
    import json

    from uasc_jax.cli import pyplot

    with open(json_path) as f:
        out = json.load(f)
    _plot(pyplot(png_path), out, png_path)
    return summary_text(out)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
