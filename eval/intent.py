"""Evaluate an intent model on the held-out operators (8, 9) and the OOD set: writes DIR/intent.json.

    python -m eval.intent --out out/intent                       # shipped default (full)
    python -m eval.intent --variant force_only --out out/intent_fo
    python -m eval.intent --checkpoint out/intent_full/model --out out/intent_mine

Metrics (all on every 16-step window, stride 1, of the held-out operators' episodes):
  acc_mu                 maneuver accuracy (%) on steady samples (ambiguous samples have no single class)
  e_v, e_omega           mean |v_d - v_hat| (m/s), |w_d - w_hat| (rad/s) on all samples
  confusion              5x5 counts on steady samples, rows = true class, columns = predicted
                         (order forward, backward, leftward, rightward, S-bend)
  gamma_ambiguous_mean   mean confidence gamma (eq. 16) on ambiguous/transition samples
  gamma_steady_mean      ... on steady samples
  acc_confident_half     accuracy (%) on the most / least confident half of the steady samples
  acc_unconfident_half
  n_samples              windows evaluated (n_steady + n_ambiguous)
  baselines              {name: {acc_mu, e_v, e_omega}} of simple baselines on the same windows, tuned on
                         the model's training split (uasc_jax/models/baselines.py): rule_waist_velocity,
                         rule_force_direction, waist_speed (no class: acc_mu null), constant
  ood                    the same metrics (and baselines) on the out-of-distribution operators 10-19
The data default to the shipped held-out episodes (uasc_jax/models/defaults/heldout.npz);
--regenerate simulates fresh held-out episodes instead (closed loop, minutes on a CPU).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from uasc_jax.cli import run

VARIANT_CHOICES = ("full", "force_motion", "force_only")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.intent", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="model directory written by train.train_intent (OUT/model)")
    src.add_argument("--variant", choices=VARIANT_CHOICES, help="shipped default to evaluate (default: full)")
    ap.add_argument("--out", required=True, help="output directory for intent.json")
    ap.add_argument("--data", help="intent data file (.npz) whose test split is evaluated")
    ap.add_argument("--regenerate", action="store_true", help="simulate fresh held-out episodes")
    ap.add_argument("--seed", type=int, default=1, help="seed of --regenerate (default 1)")
    args = ap.parse_args(argv)
    from uasc_jax.cache import enable_compilation_cache

    enable_compilation_cache()
    from uasc_jax.cli import write_json
    from uasc_jax.intent_data import IntentData, data_config_from, data_fingerprint
    from uasc_jax.models.checkpoint import DEFAULTS_DIR, load_default, load_model
    from uasc_jax.models.training import heldout_report

    t0 = time.time()
    model = load_model(args.checkpoint) if args.checkpoint else load_default(args.variant or "full")
    if args.regenerate:
        data = regenerate_heldout(args.seed)
    else:
        path = args.data or os.path.join(DEFAULTS_DIR, "heldout.npz")
        data = IntentData.load(path)
    metrics = heldout_report(model, data)
    metrics["variant"] = model.variant
    dc = model.info.get("data_config")
    if dc is not None and model.info.get("data_fingerprint") != data_fingerprint(data_config_from(dc)):
        print("warning: the data-generating code changed since this model's data was made "
              "(model.json data_fingerprint); its numbers may be stale: scripts/train_intent_defaults.sh "
              "regenerates the defaults", file=sys.stderr)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "intent.json"), metrics)
    plot(metrics, os.path.join(args.out, "intent.png"))
    print(format_table(metrics, model.variant))
    print(f"wrote {os.path.join(args.out, 'intent.json')} in {time.time() - t0:.0f} s", file=sys.stderr)
    return 0


def format_table(metrics: dict, variant: str) -> str:
    """The printed summary: the model and each baseline on the held-out and OOD operators."""
    lines = [f"{'set':8s} {'predictor':22s} {'acc_mu':>7s} {'e_v':>6s} {'e_omega':>7s} {'g_amb':>6s} {'g_std':>6s}"]
    for set_name, m in (("heldout", metrics), ("ood", metrics.get("ood"))):
        if m is None:
            continue
        lines.append(f"{set_name:8s} {variant:22s} {m['acc_mu']:7.2f} {m['e_v']:6.3f} {m['e_omega']:7.3f} "
                     f"{m['gamma_ambiguous_mean']:6.3f} {m['gamma_steady_mean']:6.3f}")
        for name, b in m["baselines"].items():
            acc = "    n/a" if b["acc_mu"] is None else f"{b['acc_mu']:7.2f}"
            lines.append(f"{set_name:8s} {name:22s} {acc} {b['e_v']:6.3f} {b['e_omega']:7.3f}")
    return "\n".join(lines)


def regenerate_heldout(seed: int):
    """Simulates the held-out and OOD episodes afresh with today's code (data seed `seed`)."""
    import dataclasses

    from uasc_jax import intent_data as idm

    cfg = idm.DataConfig(seed=seed)
    rows = idm.heldout_rows(cfg)
    cfg = dataclasses.replace(cfg, batch_envs=min(cfg.batch_envs, len(rows)))
    return idm.generate(cfg, episodes=rows)


def plot(metrics: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from uasc_jax.config import MANEUVERS

    c = np.asarray(metrics["confusion"], dtype=float)
    c = c / np.maximum(c.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(4.6, 4))
    ax.imshow(c, vmin=0, vmax=1, cmap="Blues")
    for i in range(len(MANEUVERS)):
        for j in range(len(MANEUVERS)):
            ax.text(j, i, f"{100 * c[i, j]:.0f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(MANEUVERS)), MANEUVERS, rotation=45)
    ax.set_yticks(range(len(MANEUVERS)), MANEUVERS)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(f"{metrics['variant']}: acc {metrics['acc_mu']:.1f} %")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    run(main)
