"""A closed-loop trace of one method on every scenario: confidence, risk, authority, critical set.

    python -m eval.trace --out DIR [--method Ours] [--pull-n 45] [--pull-start 4] [--seed 0]

One trial per scenario (held-out operator 8, the full course and time limit), all in one batched
rollout, with a lateral handle pull of --pull-n newtons for 0.4 s from --pull-start s on top of the
operator's own force (0: none). Writes DIR/trace.json (per scenario the 50 Hz series `t`, `gamma`,
`eta`, `alpha` (eq. 23), `alpha_eff` (eq. 26), `critical`, `f_norm`, `progress` and `segment`, the
course part under the robot) with the mean authority per segment, and DIR/trace.png.
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--method", default="Ours", help="method (default Ours)")
    ap.add_argument("--pull-n", type=float, default=45.0, help="lateral pull on top of the operator (N, default 45)")
    ap.add_argument("--pull-start", type=float, default=4.0, help="pull start (s, default 4)")
    ap.add_argument("--seed", type=int, default=0, help="trial seed (default 0)")
    args = ap.parse_args(argv)

    import jax
    import numpy as np

    from uasc_jax import cache
    from uasc_jax.cli import write_json
    from uasc_jax.config import ConfigError
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import outcome
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models.checkpoint import load_default

    try:
        variant, _, _ = sh.configuration(args.method)
    except ConfigError as e:
        ap.error(str(e))
    cache.enable_compilation_cache()
    names = list(sc.SCENARIOS)
    horizon = max(s.time_limit_s for s in sc.SCENARIOS.values())
    env = sc.course_env(horizon, pull_n=args.pull_n, pull_start_s=args.pull_start, pull_s=0.4)
    ts = sc.trial_set(names, 1, [8], seed=args.seed)
    m_b, axes = sc.course_model(env, ts)
    run = sc.make_trial_rollout(env, sh.SharedController(env, variant), axes, env.cfg.n_map_ticks)
    _, _, (rec, crec) = run(sh.shared_params(args.method, load_default(variant)), m_b, *sc.trial_inputs(ts))
    rec, crec = jax.tree_util.tree_map(np.asarray, (rec, crec))
    out = {"method": args.method, "pull_n": args.pull_n, "pull_start_s": args.pull_start, "scenarios": {}}
    progress = outcome.progress(rec, ts.directions)
    for i, name in enumerate(names):
        T = int(sc.SCENARIOS[name].time_limit_s * env.cfg.rates.control_hz)
        prog = progress[i, :T]
        seg = sc.segment_names(prog, ts.sections[i])
        t = np.arange(T) / env.cfg.rates.control_hz
        means = sc.segment_means(crec["alpha"][i, :T], prog, ts.sections[i], env.cfg.rates.control_hz)
        out["scenarios"][name] = {
            "section": ts.sections[i], "alpha_mean": means,
            "critical_during_pull": bool(crec["critical"][i, (t > args.pull_start) & (t < args.pull_start + 0.5)].any()),
            "f_peak": float(crec["f_norm"][i, :T].max()), "fallen": bool(rec.fallen[i, T - 1]),
            "t": t.round(3).tolist(), **{k: np.round(crec[k][i, :T], 4).tolist() for k in ("gamma", "eta", "alpha", "alpha_eff")},
            "critical": crec["critical"][i, :T].astype(int).tolist(), "f_norm": np.round(crec["f_norm"][i, :T], 2).tolist(),
            "progress": np.round(prog, 3).tolist(), "segment": seg.tolist()}
        print(f"{name:10s} {ts.sections[i]:7s} alpha: " + ", ".join(
            f"{k} {v:.2f}" if v is not None else f"{k} -" for k, v in means.items())
            + f"; critical during the pull: {out['scenarios'][name]['critical_during_pull']}")
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "trace.json"), out)
    _plot(out, os.path.join(args.out, "trace.png"))
    return 0


def _plot(out, path):
    from uasc_jax.cli import pyplot

    plt = pyplot(path)
    if plt is None:
        return
    import numpy as np

    names = list(out["scenarios"])
    fig, axs = plt.subplots(len(names), 1, figsize=(9, 2.0 * len(names)), sharex=True)
    colours = {"rough": "#f4d6a0", "blocks": "#f4d6a0", "obstacle": "#f0a0a0"}
    for ax, name in zip(axs, names):
        r = out["scenarios"][name]
        t = np.asarray(r["t"])
        seg = np.asarray(r["segment"])
        for s, c in colours.items():
            ax.fill_between(t, 0, 1, where=seg == s, color=c, alpha=0.6, step="mid", lw=0)
        for k in ("gamma", "eta", "alpha", "alpha_eff"):
            ax.plot(t, r[k], label=k, lw=1)
        ax.plot(t, np.asarray(r["critical"]) * 0.98, "k:", lw=0.8, label="critical")
        ax.set_ylim(0, 1)
        ax.set_ylabel(name)
    axs[0].legend(ncol=5, fontsize=7, loc="upper right")
    axs[-1].set_xlabel("t (s); shaded: rough/blocks section (tan), obstacle zone (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
