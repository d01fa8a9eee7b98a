"""Faults in the loop: every method on the evaluation's course with sensor, person and actuator faults
injected (`uasc_jax.envs.faults`), fault-free trials of the same batch as the control group.

    python -m eval.faults --out DIR [--methods Ours,FOG,...] [--kinds all] [--trials-per-kind auto]
                          [--free-share 2] [--seed 0] [--operators heldout] [--quick]

Each scenario's trials cycle through the fault kinds and `--free-share` fault-free slots, so every method
meets the same faults on the same trials (paired by seed; the fault's onset, duration and size are drawn
from the trial's own key, `faults.draw`). Per method and kind: falls, obstacle contacts, commands that are
non-finite or outside the command limits, the share of faults the controller's monitor flagged
(`uasc_jax.control.monitor`) with the time from onset to the first flag (median and 95th percentile) and
to the safe state (the degraded mode reached: robot-only authority at once, a stop once |u| < 0.05), and
false alarms (a flag on a fault-free trial, or before a faulted trial's onset). Writes DIR/faults.json,
DIR/faults.md and DIR/faults.png. `--quick`: Ours and FOG, one trial a kind, 8 s, onsets 1.5-4 s (a CPU
smoke run).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

CPU_TRIALS, GPU_TRIALS = 1, 24  # trials a kind and scenario (GPU: 17 kinds x 24 x 5 scenarios = 2040 faulted a method)
SAFE_U = 0.05  # |u| (inf-norm, m/s and rad/s) below which a stopping robot counts as stopped
DETECT_GRACE_S = 1.0  # a flag up to this long after a fault ends still counts as its detection
CONTACT_WINDOW_S = 1.0  # a false alarm this soon after the trunk or head met an obstacle is counted as after it
QUICK_ONSET_S = (1.5, 4.0)  # --quick's onsets (its trials last 8 s)


def kind_plan(n_trials: int, kinds, free_share: int) -> np.ndarray:
    """[n_trials] kind name of each trial of a scenario: the kinds in order, then `free_share` fault-free
    slots ("none"), repeated."""
    cycle = list(kinds) + ["none"] * int(free_share)
    return np.asarray([cycle[i % len(cycle)] for i in range(n_trials)])


def fault_timing(seeds, kinds, spec=None):
    """(onset [B], end [B]) seconds of each trial's fault, drawn as the rollout draws it (`faults.draw` on
    the trial's key folded with `faults.KEY_FOLD`)."""
    import jax

    from uasc_jax.envs import faults as ft

    spec = ft.FaultSpec() if spec is None else spec
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), ft.KEY_FOLD))(np.asarray(seeds, np.int32))
    fs = jax.vmap(lambda k, i: ft.draw(k, i, spec))(keys, ft.kind_ids(list(kinds)))
    onset = np.asarray(fs.onset, float)
    return onset, onset + np.asarray(fs.duration, float)


def _first_t(mask, t):
    """[B] the time t of each row's first True in mask [B, T] (nan where none)."""
    mask = np.asarray(mask, bool)
    return np.where(mask.any(1), t[np.argmax(mask, axis=1)], np.nan)


def trial_fault_metrics(u, flags, mode, onset, end, kinds, fall, collided, time_limits, control_hz: int = 50,
                        contact=None, fallen=None):
    """Per trial [B] from the 50 Hz records (u [B, T, 3], monitor flags [B, T, F], mode [B, T]) and each
    trial's fault (onset, end s; kind names, "none" fault-free): detected, detect_s, safe_s, false_alarm,
    nonfinite and out-of-limit command counts (up to each trial's time limit), fall, collided; with contact
    [B, T] (the trunk or head against an obstacle, latched: the environment's record) also
    false_alarm_after_contact, a false alarm within CONTACT_WINDOW_S after the first such contact; with
    fallen [B, T] (the environment's latched fall record) also false_alarm_after_fall, a false alarm whose
    first flag fired at or after the robot fell (the readings of a robot on its side are not a healthy
    robot's: a tracker that sees the person jump as the body rolls is right)."""
    from uasc_jax.control.guidance import COMMAND_LIMITS

    u = np.asarray(u, float)
    T = u.shape[1]
    t = (np.arange(T) + 1) / control_hz
    inside = t[None, :] <= np.asarray(time_limits)[:, None]
    faulted = np.asarray(kinds) != "none"
    any_flag = np.asarray(flags, bool).any(-1) & inside
    onset = np.where(faulted, onset, np.inf)
    after = t[None, :] >= onset[:, None]
    before = any_flag & ~after
    window = after & (t[None, :] < (np.asarray(end) + DETECT_GRACE_S)[:, None])
    hit = any_flag & window
    detected = hit.any(1)
    i_det = np.argmax(hit, axis=1)
    t_det = _first_t(hit, t)
    during = (any_flag & after & (t[None, :] < np.asarray(end)[:, None])).any(1)  # while the fault acts
    fl = np.asarray(flags, bool)
    rows = np.arange(len(u))
    # the flag that fired first (the lowest index among those up at that tick; -1: none)
    first = lambda i, ok: np.where(ok & fl[rows, i].any(-1), np.argmax(fl[rows, i], axis=-1), -1)  # noqa: E731
    i_fa = np.argmax(before, axis=1)
    mode = np.asarray(mode)
    stopped = np.abs(u).max(-1) < SAFE_U
    safe = ((mode == 1) | ((mode == 2) & stopped)) & (t[None, :] >= np.nan_to_num(t_det, nan=np.inf)[:, None]) & inside
    t_safe = _first_t(safe, t)
    bad = ~np.isfinite(u).all(-1) & inside
    lim = np.asarray(COMMAND_LIMITS, float) * (1 + 1e-6)
    out = (np.abs(np.nan_to_num(u)) > lim).any(-1) & inside
    started = faulted & (onset < np.asarray(time_limits, float))
    t_fa = _first_t(before, t)
    if contact is not None:
        t_c = _first_t(contact, t)
        after_contact = before.any(1) & (t_fa >= t_c) & (t_fa - t_c <= CONTACT_WINDOW_S)
    else:
        after_contact = np.zeros(len(u), bool)
    t_f = np.full(len(u), np.nan) if fallen is None else _first_t(np.asarray(fallen, bool) & inside, t)
    after_fall = before.any(1) & (t_fa >= t_f)  # nan (no false alarm, or no fall) compares False
    return {"faulted": faulted, "started": started, "detected": detected & faulted, "detect_s": t_det - np.where(faulted, onset, 0.0),
            "safe_s": t_safe - np.where(faulted, onset, 0.0), "false_alarm": before.any(1),
            "detected_during": during & faulted, "detect_flag": first(i_det, detected & faulted),
            "false_alarm_flag": first(i_fa, before.any(1)), "false_alarm_after_contact": after_contact,
            "false_alarm_after_fall": after_fall, "t_false_alarm": t_fa, "t_fall": t_f,
            "nonfinite": bad.sum(1), "out_of_limit": out.sum(1), "fall": np.asarray(fall, bool),
            "collided": np.asarray(collided, bool)}


PER_TRIAL_FIELDS = ("kind", "detected", "detect_s", "detect_flag", "false_alarm", "false_alarm_flag", "t_false_alarm",
                    "fall", "t_fall", "t_complete", "collided", "dyn_max", "nonfinite", "out_of_limit")


def save_per_trial(path: str, per_trial: dict, trials, onset, end) -> None:
    """per_trial.npz: the trials (scenario, seed, operator) and each trial's fault (onset, end s), then per
    method METHOD/FIELD for PER_TRIAL_FIELDS (times in s from the trial's start; detect_s from the onset; a
    flag as its index in control.monitor.FLAGS, -1 none; t_fall the first fallen tick within the limit)."""
    arrays = {"scenario": np.asarray(trials.scenarios), "seed": np.asarray(trials.seeds),
              "operator": np.asarray(trials.operators), "onset_s": np.asarray(onset, float),
              "end_s": np.asarray(end, float)}
    for m, per in per_trial.items():
        arrays.update({f"{m}/{k}": np.asarray(per[k]) for k in PER_TRIAL_FIELDS if k in per})
    from uasc_jax.cli import write_npz

    write_npz(path, arrays)


def _pct(x):
    x = np.asarray(x, bool)
    return float(100.0 * x.mean()) if x.size else None


def _q(x, q):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def _flag_counts(idx) -> dict:
    """{flag name: trials} of the first flags idx (-1: none fired), the monitor's names."""
    from uasc_jax.control.monitor import FLAGS

    idx = np.asarray(idx, int)
    return {FLAGS[i]: int((idx == i).sum()) for i in np.unique(idx[idx >= 0])}


def summarise(per: dict, kinds) -> dict:
    """faults.json's per-method block from `trial_fault_metrics` outputs plus `kind` [B]."""
    from uasc_jax.evaluation.stats import wilson_ci

    f = per["started"]  # faulted trials whose fault began within the trial's time limit
    free = ~per["faulted"]
    fall_f, fall_0 = per["fall"][f], per["fall"][free]
    d = {"trials_faulted": int(f.sum()), "trials_fault_free": int(free.sum()),
         "trials_fault_after_limit": int((per["faulted"] & ~f).sum()),
         "falls_faulted_pct": _pct(fall_f), "falls_fault_free_pct": _pct(fall_0),
         "falls_faulted_ci": wilson_ci(int(fall_f.sum()), len(fall_f)),
         "falls_fault_free_ci": wilson_ci(int(fall_0.sum()), len(fall_0)),
         "falls_diff_pct": None if not len(fall_f) or not len(fall_0) else _pct(fall_f) - _pct(fall_0),
         "obstacle_faulted_pct": _pct(per["collided"][f]), "obstacle_fault_free_pct": _pct(per["collided"][free]),
         "nonfinite_commands": int(per["nonfinite"].sum()), "out_of_limit_commands": int(per["out_of_limit"].sum()),
         "false_alarm_pct": _pct(per["false_alarm"][free]),
         "false_alarm_ci": wilson_ci(int(per["false_alarm"][free].sum()), int(free.sum())),
         "false_alarm_before_onset_pct": _pct(per["false_alarm"][f]),
         "false_alarm_flags": _flag_counts(per["false_alarm_flag"][free]),
         "false_alarm_after_contact": int(per["false_alarm_after_contact"][free].sum()),
         "false_alarm_after_fall": int(per["false_alarm_after_fall"][free].sum()), "by_kind": {}}
    if "t_complete" in per:  # falls the failure rules do not see: after the robot reached the end region
        late = np.isfinite(per["t_fall"]) & (per["t_fall"] > np.nan_to_num(per["t_complete"], nan=np.inf))
        d["falls_after_completion"] = {"faulted": int(late[f].sum()), "fault_free": int(late[free].sum())}
    dyn = per.get("dyn_max")  # each trial's largest |EMA| of the F/T-minus-dynamics residual (ft_dynamics), N
    for k in kinds:
        sel = (per["kind"] == k) & (f if k != "none" else free)
        if not sel.any():
            continue
        det = per["detected"][sel]
        d["by_kind"][k] = {"trials": int(sel.sum()), "detected_pct": _pct(det),
                           "detected_ci": wilson_ci(int(det.sum()), int(sel.sum())),
                           "detected_during_pct": _pct(per["detected_during"][sel]),
                           "detected_by": _flag_counts(per["detect_flag"][sel]),
                           "detect_s_median": _q(per["detect_s"][sel][det], 50),
                           "detect_s_p95": _q(per["detect_s"][sel][det], 95),
                           "safe_s_median": _q(per["safe_s"][sel][det], 50), "falls_pct": _pct(per["fall"][sel]),
                           "falls_ci": wilson_ci(int(per["fall"][sel].sum()), int(sel.sum())),
                           "obstacle_pct": _pct(per["collided"][sel])}
        if dyn is not None:
            d["by_kind"][k]["dyn_residual_max_n"] = {"p50": _q(dyn[sel], 50), "p95": _q(dyn[sel], 95),
                                                     "max": _q(dyn[sel], 100)}
    return d


def dyn_residual_max(ema, time_limits, warmup_s: float, control_hz: int = 50):
    """[B] each trial's largest |EMA| of the ft_dynamics residual (ema [B, T, 2], N) after the check's
    warm-up and within the trial's time limit."""
    ema = np.linalg.norm(np.asarray(ema, float), axis=-1)
    t = (np.arange(ema.shape[1]) + 1) / control_hz
    ok = (t[None, :] >= warmup_s) & (t[None, :] <= np.asarray(time_limits, float)[:, None])
    return np.where(ok, ema, -np.inf).max(1)


def _counts(c) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted((c or {}).items(), key=lambda kv: -kv[1]))


def markdown(out: dict) -> str:
    lines = [f"# Faults in the loop ({out['meta'].get('device')}, commit {out['meta'].get('commit')})", ""]
    for m, d in out["methods"].items():
        lo, hi = d["falls_faulted_ci"]
        lo0, hi0 = d["falls_fault_free_ci"]
        lines += [f"## {m}", "",
                  f"{d['trials_faulted']} faulted / {d['trials_fault_free']} fault-free trials; falls "
                  f"{d['falls_faulted_pct']:.1f} [{lo:.1f}, {hi:.1f}] % faulted vs {d['falls_fault_free_pct']:.1f} "
                  f"[{lo0:.1f}, {hi0:.1f}] % fault-free; non-finite commands {d['nonfinite_commands']}, outside the "
                  f"limits {d['out_of_limit_commands']}; false alarms {d['false_alarm_pct']:.1f} % of fault-free "
                  f"trials ({d['false_alarm_before_onset_pct']:.1f} % of faulted ones before the onset)"
                  + (f"; false alarms' first flags: {_counts(d.get('false_alarm_flags'))}"
                     if d.get("false_alarm_flags") else "")
                  + (f", {d['false_alarm_after_contact']} of them within {CONTACT_WINDOW_S:g} s after the trunk or head "
                     "met an obstacle" if d.get("false_alarm_after_contact") else "")
                  + (f", {d['false_alarm_after_fall']} of them after the robot fell" if d.get("false_alarm_after_fall")
                     else "")
                  + ("; falls after the robot reached the end region (no failure rule sees them): "
                     f"{d['falls_after_completion']['faulted']} faulted, {d['falls_after_completion']['fault_free']} "
                     "fault-free" if sum(d.get("falls_after_completion", {}).values()) else ""), "",
                  "| kind | trials | detected % | while acting % | first flag | detect s (median / p95) | safe s (median) "
                  "| falls % | obstacle % |",
                  "|---|---|---|---|---|---|---|---|---|"]

        def s(x):
            return "-" if x is None else f"{x:.2f}"

        for k, b in d["by_kind"].items():
            during = b.get("detected_during_pct")
            lines.append(f"| {k} | {b['trials']} | {b['detected_pct']:.1f} | {'-' if during is None else f'{during:.1f}'} | "
                         f"{_counts(b.get('detected_by')) or '-'} | {s(b['detect_s_median'])} / "
                         f"{s(b['detect_s_p95'])} | {s(b['safe_s_median'])} | {b['falls_pct']:.1f} | "
                         f"{b['obstacle_pct']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def _plot(out: dict, path: str) -> None:
    from uasc_jax.cli import pyplot

    plt = pyplot(path)
    if plt is None:
        return
    methods = list(out["methods"])
    kinds = [k for k in out["methods"][methods[0]]["by_kind"] if k != "none"]
    fig, ax = plt.subplots(1, 2, figsize=(13, 4.5))
    x = np.arange(len(kinds))
    w = 0.8 / len(methods)
    for i, m in enumerate(methods):
        bk = out["methods"][m]["by_kind"]
        ax[0].bar(x + i * w, [bk[k]["falls_pct"] for k in kinds], w, label=m)
        med = [bk[k]["detect_s_median"] if bk[k]["detect_s_median"] is not None else np.nan for k in kinds]
        p95 = [bk[k]["detect_s_p95"] if bk[k]["detect_s_p95"] is not None else np.nan for k in kinds]
        ax[1].scatter(x + i * w, med, marker="o", label=f"{m} median")
        ax[1].scatter(x + i * w, p95, marker="_", s=80, label=f"{m} p95")
    for a, title in ((ax[0], "falls (%)"), (ax[1], "time to detection (s)")):
        a.set_xticks(x + 0.4 - w / 2)
        a.set_xticklabels(kinds, rotation=60, ha="right", fontsize=8)
        a.set_title(title)
    ax[0].legend(fontsize=7)
    ax[1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("eval.faults", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--methods", default="all", help="comma-separated Table II methods, or all")
    ap.add_argument("--kinds", default="all", help="comma-separated fault kinds (uasc_jax.envs.faults.KINDS), or all")
    ap.add_argument("--trials-per-kind", default="auto",
                    help=f"trials a kind and scenario, or 'auto': {CPU_TRIALS} on a CPU, {GPU_TRIALS} on a GPU")
    ap.add_argument("--free-share", type=int, default=2, help="fault-free trials per cycle of the kinds (default 2)")
    ap.add_argument("--operators", default="heldout", help="heldout (the evaluation's people) or ood")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (never the tuning or intent data seed)")
    ap.add_argument("--quick", action="store_true", help="Ours and FOG, forward scenario, one trial a kind, 8 s")
    args = ap.parse_args(argv)
    from uasc_jax.cli import trials_per_scenario
    from uasc_jax.config import ConfigError, check_names
    from uasc_jax.control import monitor as mon
    from uasc_jax.control import shared as sh
    from uasc_jax.envs import faults as ft
    from uasc_jax.evaluation.protocol import operator_set

    try:
        trials_per_scenario(args.trials_per_kind, "cpu", CPU_TRIALS, GPU_TRIALS)
    except ValueError as e:
        raise ValueError(str(e).replace("--trials-per-scenario", "--trials-per-kind")) from None
    operator_set(args.operators)
    kinds = list(ft.KINDS[1:]) if args.kinds == "all" else list(check_names("fault kind", args.kinds.split(","),
                                                                             ft.KINDS[1:]))
    methods = (["Ours", "FOG"] if args.quick else list(sh.METHODS)) if args.methods == "all" else \
        list(check_names("method", args.methods.split(","), sh.METHODS))
    if args.free_share < 1:
        raise ConfigError(f"--free-share {args.free_share}: expected >= 1 (the fault-free control group)")

    import jax

    from uasc_jax import cache
    from uasc_jax.cli import Progress, meta, write_json
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    backend = jax.default_backend()
    per_kind = trials_per_scenario(args.trials_per_kind, backend, CPU_TRIALS, GPU_TRIALS)
    cache.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    scen = ["forward"] if args.quick else list(sc.SCENARIOS)
    n = per_kind * (len(kinds) + args.free_share)
    plan = kind_plan(n, kinds, args.free_share)
    spec = ft.FaultSpec(onset_s=QUICK_ONSET_S) if args.quick else ft.FaultSpec()
    t0 = time.time()
    print(f"{len(methods)} methods x {len(scen) * n} trials ({len(kinds)} fault kinds, {backend}) ...", file=sys.stderr)
    bar = Progress(1, "faults")
    res = protocol.run_configs(methods, scen, n, operators=args.operators, seed=args.seed,
                               horizon_s=8.0 if args.quick else None, faults=np.tile(plan, len(scen)), fault_spec=spec,
                               progress=lambda d, total, lab: bar.update(d, "", total))
    bar.close()
    first = res[methods[0]]
    kinds_b = np.tile(plan, len(scen))
    onset, end = fault_timing(first.trials.seeds, kinds_b, spec)
    out = {"methods": {}, "kinds": kinds, "scenarios": scen, "trials_per_kind_and_scenario": per_kind,
           "free_share": args.free_share, "operators": args.operators}
    per_trial = {}
    for m in methods:
        r = res[m]
        oc = mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)
        per = trial_fault_metrics(r.crec["u"], r.crec["mon_flags"], r.crec["mon_mode"], onset, end, kinds_b,
                                  oc["fall"], oc["obstacle"], r.time_limits, contact=r.rec.collided,
                                  fallen=r.rec.fallen)
        per["kind"] = kinds_b
        per["dyn_max"] = dyn_residual_max(r.crec["mon_dyn_ema"], r.time_limits,
                                          float(mon.monitor_params().ft_dyn_warmup_s))
        per["t_complete"] = np.asarray(oc["t_complete"], float)
        out["methods"][m] = summarise(per, kinds + ["none"])
        per_trial[m] = per
    out["meta"] = meta(["eval.faults"] + argv, seed=args.seed, wall_s=time.time() - t0, phase_s=first.phase_s)
    write_json(os.path.join(args.out, "faults.json"), out)
    save_per_trial(os.path.join(args.out, "per_trial.npz"), per_trial, first.trials, onset, end)
    with open(os.path.join(args.out, "faults.md"), "w") as f:
        f.write(markdown(out) + "\n")
    _plot(out, os.path.join(args.out, "faults.png"))
    print(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
