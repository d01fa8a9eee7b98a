"""The evaluation's figures (paper Figs. 2-7), drawn from the rollouts of `eval.evaluate`.

Each `fig*` function takes what `eval.evaluate` computed and writes one PNG; `draw_all` draws those
whose data the run has (fig2/fig4/fig5 need Ours or the methods, fig6 the variants)."""

from __future__ import annotations

import os

import numpy as np

from uasc_jax.envs.terrain import COURSE_FINISH_M
from uasc_jax.evaluation.metrics import METRIC_UNITS

CONTROL_HZ = 50
FR = 1  # right-front foot (go2_model.LEGS = FL, FR, RL, RR)


def _first(r, scenario):
    ts = r.trials
    return ts.scenarios.index(scenario) if scenario in ts.scenarios else None


def fig2(plt, path, r):
    """Per scenario (rows): handle force in the base frame, base velocity, right-front toe (base frame, x-z)."""
    scen = list(dict.fromkeys(r.trials.scenarios))
    fig, ax = plt.subplots(len(scen), 3, figsize=(12, 2.2 * len(scen)), squeeze=False)
    for row, s in enumerate(scen):
        i = _first(r, s)
        T = min(int(r.time_limits[i] * CONTROL_HZ), r.rec.ft.shape[1])
        t = np.arange(T) / CONTROL_HZ
        ax[row, 0].plot(t, r.rec.ft[i, :T, 0], label="f_x")
        ax[row, 0].plot(t, r.rec.ft[i, :T, 1], label="f_y")
        ax[row, 0].set_ylabel(f"{s}\nforce (N)")
        ax[row, 1].plot(t, r.rec.vel[i, :T, 0], label="v_x")
        ax[row, 1].plot(t, r.rec.vel[i, :T, 1], label="v_y")
        ax[row, 1].plot(t, r.rec.vel[i, :T, 2], label="w_z")
        ax[row, 1].set_ylabel("m/s, rad/s")
        yaw = r.rec.yaw[i, :T]
        rel = r.rec.feet[i, :T, FR] - r.rec.base_pos[i, :T]
        x = np.cos(yaw) * rel[:, 0] + np.sin(yaw) * rel[:, 1]
        sel = t > t[-1] - 4.0  # the last 4 s
        ax[row, 2].plot(x[sel], rel[sel, 2], lw=0.8)
        ax[row, 2].set_ylabel("toe z - base z (m)")
        if row == 0:
            ax[row, 0].set_title("interaction force (F/T)")
            ax[row, 1].set_title("base response (heading frame)")
            ax[row, 2].set_title("right-front toe, last 4 s (base frame)")
            ax[row, 0].legend(fontsize=7)
            ax[row, 1].legend(fontsize=7)
    ax[-1, 0].set_xlabel("t (s)")
    ax[-1, 1].set_xlabel("t (s)")
    ax[-1, 2].set_xlabel("toe x ahead of the base (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _mean(d, k):
    return d[k]["mean"] if isinstance(d[k], dict) else d[k]


def category_scores(methods: dict) -> dict:
    """Fig. 3's normalised categories per method in [0, 1] (larger is better): speed accuracy,
    interaction load as min-over-methods / value of e_v and f_peak, slip resistance as
    (min + 1) / (value + 1) of r_slip (%, so that a zero slip rate stays finite), task success r_succ / 100."""
    out = {}
    ev = {m: _mean(d, "e_v") for m, d in methods.items()}
    fp = {m: _mean(d, "f_peak") for m, d in methods.items()}
    sl = {m: _mean(d, "r_slip") for m, d in methods.items()}
    for m, d in methods.items():
        out[m] = {"speed accuracy": min(ev.values()) / max(ev[m], 1e-9),
                  "interaction load": min(fp.values()) / max(fp[m], 1e-9),
                  "slip resistance": (min(sl.values()) + 1.0) / (sl[m] + 1.0),
                  "task success": _mean(d, "r_succ") / 100.0}
    return out


def category_intervals(methods: dict) -> dict:
    """Each method's fig. 3 score interval [low, high] from its metric's 95 % interval (`ci`) through the
    same normalisation (the reference, the best method's mean, held fixed); None where a metric has none."""
    ev = min(_mean(d, "e_v") for d in methods.values())
    fp = min(_mean(d, "f_peak") for d in methods.values())
    sl = min(_mean(d, "r_slip") for d in methods.values())
    maps = {"speed accuracy": ("e_v", lambda x: ev / max(x, 1e-9)),
            "interaction load": ("f_peak", lambda x: fp / max(x, 1e-9)),
            "slip resistance": ("r_slip", lambda x: (sl + 1.0) / (x + 1.0)),
            "task success": ("r_succ", lambda x: x / 100.0)}
    out = {}
    for m, d in methods.items():
        out[m] = {}
        for c, (k, f) in maps.items():
            ci = d[k].get("ci") if isinstance(d[k], dict) else None
            out[m][c] = None if ci is None or ci[0] is None else sorted([f(ci[0]), f(ci[1])])
    return out


def fig3(plt, path, t2):
    sc = category_scores(t2["methods"])
    iv = category_intervals(t2["methods"])
    cats = list(next(iter(sc.values())))
    fig, ax = plt.subplots(figsize=(8, 3.4))
    w = 0.8 / len(sc)
    for k, (m, d) in enumerate(sc.items()):
        y = np.array([d[c] for c in cats])
        lo = np.array([y[i] - iv[m][c][0] if iv[m][c] else 0.0 for i, c in enumerate(cats)])
        hi = np.array([iv[m][c][1] - y[i] if iv[m][c] else 0.0 for i, c in enumerate(cats)])
        ax.bar(np.arange(len(cats)) + k * w, y, w, label=m, yerr=np.vstack([np.maximum(lo, 0), np.maximum(hi, 0)]),
               capsize=2, error_kw={"lw": 0.8})
    ax.set_xticks(np.arange(len(cats)) + 0.4 - w / 2)
    ax.set_xticklabels(cats)
    ax.set_ylabel("normalised score (1 best)")
    ax.set_ylim(0, 1.3)
    ax.set_title(f"{t2['trials_per_method']} paired trials per method; bars: 95 % intervals", fontsize=8)
    ax.legend(fontsize=7, ncol=5, loc="upper center")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig4(plt, path, res, methods):
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for m in methods:
        r = res[m]
        i = _first(r, "forward")
        if i is None:
            continue
        T = min(int(min(r.time_limits[i], 10.0) * CONTROL_HZ), r.rec.vel.shape[1])
        ax.plot(np.arange(T) / CONTROL_HZ, r.rec.vel[i, :T, 0], label=m, lw=1)
        if m == "Ours":
            ax.plot(np.arange(T) / CONTROL_HZ, r.rec.label.v_d[i, :T], "k--", lw=1, label="desired speed (label)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("forward base velocity (m/s)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig5(plt, path, tr):
    t = np.asarray(tr["t"])
    seg = np.asarray(tr["segment"])
    fig, ax = plt.subplots(figsize=(9, 3.4))
    for name, color in (("rough", "tab:orange"), ("blocks", "tab:orange"), ("obstacle", "tab:red")):
        inside = seg == name
        if inside.any():
            edges = np.flatnonzero(np.diff(np.r_[0, inside.astype(int), 0]))
            for a, b in zip(edges[::2], edges[1::2]):
                ax.axvspan(t[a], t[b - 1], color=color, alpha=0.15, lw=0)
    for k, st in (("gamma", "-"), ("eta", "-"), ("alpha", "-"), ("alpha_eff", "--")):
        ax.plot(t, tr[k], st, lw=1, label=k)
    crit = np.asarray(tr["critical"]) > 0
    if crit.any():
        ax.plot(t[crit], np.full(crit.sum(), 1.02), "k|", ms=4, label="critical")
    prog = np.asarray(tr.get("progress", []))
    over = np.flatnonzero(prog >= COURSE_FINISH_M)
    if len(over):  # "after" ends here: the person stops leading and stands
        ax.axvline(t[over[0]], color="k", ls=":", lw=1, label="finish line")
    ax.set_xlabel("t (s)")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Ours, {tr['scenario']} ({tr['section']} section: orange; obstacle zone: red; then asphalt to the "
                 "finish line, where the person stands)", fontsize=9)
    ax.legend(fontsize=7, ncol=5)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig6(plt, path, t3):
    vs = list(t3["variants"])
    ks = ("acc_mu", "r_succ", "f_peak", "r_slip")
    fig, ax = plt.subplots(1, 4, figsize=(13, 3))
    for a, k in zip(ax, ks):
        ours = np.array([_mean(t3["variants"][v], k) for v in vs], float)
        ci = [t3["variants"][v][k].get("ci") if isinstance(t3["variants"][v][k], dict) else None for v in vs]
        err = np.array([[y - c[0], c[1] - y] if c and c[0] is not None else [0.0, 0.0] for y, c in zip(ours, ci)]).T
        a.errorbar(range(len(vs)), ours, yerr=np.maximum(err, 0), fmt="o-", capsize=3, label="simulation (95 % interval)")
        a.plot(range(len(vs)), [t3["paper"][v][k] for v in vs], "s--", label="paper")
        a.set_xticks(range(len(vs)))
        a.set_xticklabels([v.replace("_", "\n") for v in vs], fontsize=6)
        a.set_title(f"{k} ({METRIC_UNITS[k]})")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig7(plt, path, per, methods, t2=None):
    """Box plots over trials (median, quartiles, whiskers) of four metrics per method, with each method's
    mean and its 95 % interval (`t2`'s `ci`) as a marker beside the box."""
    ks = ("e_v", "f_peak", "m_stab", "t_complete")
    fig, ax = plt.subplots(1, len(ks), figsize=(13, 3.2))
    for a, k in zip(ax, ks):
        data = [per[m][k][np.isfinite(per[m][k])] for m in methods]
        a.boxplot(data)
        if t2 is not None:
            for i, m in enumerate(methods):
                x = t2["methods"][m][k]
                if x["mean"] is not None and x["ci"][0] is not None:
                    a.errorbar(i + 1.3, x["mean"], yerr=[[max(x["mean"] - x["ci"][0], 0.0)],
                                                        [max(x["ci"][1] - x["mean"], 0.0)]],
                               fmt="D", color="tab:red", ms=3, capsize=2, lw=1)
        a.set_xticks(range(1, len(methods) + 1))
        a.set_xticklabels(methods, rotation=30, fontsize=7)
        a.set_title(f"{k} ({METRIC_UNITS[k]}) over trials", fontsize=9)
    ax[0].set_ylabel("boxes: trials; red: mean, 95 % interval", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def draw_all(out_dir, res, per, summary, tr) -> list:
    """Draws every figure the run has data for; returns the paths written."""
    from uasc_jax.cli import pyplot

    plt = pyplot(os.path.join(out_dir, "fig*.png"))
    if plt is None:
        return []
    written = []
    t2, t3 = summary.get("table2"), summary.get("table3")
    methods = list(t2["methods"]) if t2 else []

    def save(name, fn, *a):
        p = os.path.join(out_dir, name)
        fn(plt, p, *a)
        written.append(p)

    if "Ours" in res:
        save("fig2.png", fig2, res["Ours"])
    if t2:
        save("fig3.png", fig3, t2)
        save("fig4.png", fig4, res, methods)
        save("fig7.png", fig7, per, methods, t2)
    if tr is not None:
        save("fig5.png", fig5, tr)
    if t3 and len(t3["variants"]) > 1:
        save("fig6.png", fig6, t3)
    return written
