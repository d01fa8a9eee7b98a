"""Train the multimodal intent ensemble on synthetic operators (paper Sec. III, eqs. 7-16).

    python -m train.train_intent --out out/intent_full                    # default (all modalities)
    python -m train.train_intent --modalities force_only --out out/fo --data out/intent_full/data.npz
    python -m train.train_intent --quick --out out/intent_quick            # small CPU smoke run

Generates closed-loop data (operators 0-7 train/val, 8-9 held out) unless --data is given, trains
the ensemble with validation-based model selection, checkpoints every epoch with orbax (rerunning
the same command resumes), logs TensorBoard scalars to OUT/tb, and writes
  OUT/data.npz     all episodes; OUT/heldout.npz only the held-out operators' episodes
  OUT/model/       the selected model (orbax params + model.json with config and normalisation)
  OUT/intent.json  its metrics on the held-out operators, the rule/constant baselines (tuned on the
                   training split) and the out-of-distribution set (same keys as eval/intent.py)
  OUT/curves.png   training curves
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time

from uasc_jax.cli import run


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m train.train_intent", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output directory (resumed if it holds a checkpoint)")
    ap.add_argument("--seed", type=int, default=0, help="seed of data generation and training (default 0)")
    ap.add_argument("--modalities", default="full", choices=["full", "force_motion", "force_only"],
                    help="encoders used: full = force+motion+context (default), force_motion, force_only")
    ap.add_argument("--quick", action="store_true", help="small data and few epochs (CPU smoke run)")
    ap.add_argument("--data", help="reuse an intent data file (OUT/data.npz of an earlier run)")
    ap.add_argument("--epochs", type=int, help="override the number of epochs")
    ap.add_argument("--members", type=int, help="override the ensemble size")
    ap.add_argument("--export", help="also copy the selected model directory here (e.g. the shipped defaults)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from uasc_jax.cache import enable_compilation_cache

    enable_compilation_cache()
    from tqdm import tqdm

    from uasc_jax.intent_data import DataConfig, IntentData, generate, summary
    from uasc_jax.models.baselines import fit_baselines
    from uasc_jax.models.checkpoint import IntentModel, save_model
    from uasc_jax.models.training import TrainConfig, fit, heldout_report

    tcfg = TrainConfig(variant=args.modalities, seed=args.seed)
    dcfg = DataConfig(seed=args.seed)
    if args.quick:
        tcfg = dataclasses.replace(tcfg, epochs=4, members=3)
        dcfg = dataclasses.replace(dcfg, episode_s=3.0, terrains=("asphalt", "rough"), batch_envs=50)
    if args.epochs is not None:
        tcfg = dataclasses.replace(tcfg, epochs=args.epochs)
    if args.members is not None:
        tcfg = dataclasses.replace(tcfg, members=args.members)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()

    # ---- data ----------------------------------------------------------------------------------
    data_path = os.path.join(args.out, "data.npz")
    if args.data:
        data = IntentData.load(args.data)
        data_s = 0.0
        source = os.path.abspath(args.data)
    elif os.path.isfile(data_path):
        data = IntentData.load(data_path)
        data_s = 0.0
        source = os.path.abspath(data_path)
        print(f"reusing {data_path}", file=sys.stderr)
    else:
        with tqdm(total=1, desc="data (batches)", unit="batch", file=sys.stderr) as bar:
            def prog(i, n):
                bar.total = n
                bar.n = i
                bar.refresh()

            data = generate(dcfg, progress=prog)
        data.save(data_path)
        data.heldout().save(os.path.join(args.out, "heldout.npz"))
        data_s = time.time() - t0
        source = "generated"
    print("data:", json.dumps(summary(data)), file=sys.stderr)

    # ---- training ------------------------------------------------------------------------------
    from tensorboardX import SummaryWriter

    writer = SummaryWriter(os.path.join(args.out, "tb"))
    hist_path = os.path.join(args.out, "history.jsonl")

    def log(ep, rec):
        for k, v in rec.items():
            if k != "epoch":
                writer.add_scalar(k, v, ep)
        writer.flush()
        with open(hist_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    t1 = time.time()
    bar = tqdm(total=tcfg.epochs, desc=f"train {tcfg.variant}", unit="epoch", file=sys.stderr)

    def progress(ep, n, rec):
        bar.n = ep
        bar.set_postfix(val_acc=f"{rec['val_acc_mu']:.1f}", e_v=f"{rec['val_e_v']:.3f}")
        bar.refresh()

    res = fit(data, tcfg, ckpt_dir=os.path.join(args.out, "ckpt"), log=log, progress=progress)
    bar.close()
    writer.close()
    train_s = time.time() - t1

    # ---- selected model, held-out evaluation -----------------------------------------------------
    info = {"train_config": dataclasses.asdict(tcfg), "data_config": dataclasses.asdict(dcfg),
            "data_source": source, "data_fingerprint": data.fingerprint, "best_epoch": res.best_epoch,
            "history": res.history, "timing_s": {"data": round(data_s, 1), "train": round(train_s, 1)},
            "baselines_params": fit_baselines(data)}
    model = IntentModel(variant=tcfg.variant, params=res.params, norm=res.norm, info=info)
    metrics = heldout_report(model, data)
    info["test_metrics"] = {k: v for k, v in metrics.items() if k not in ("baselines", "ood")}
    info["report"] = metrics
    info["timing_s"]["total"] = round(time.time() - t0, 1)
    model_dir = os.path.join(args.out, "model")
    save_model(model_dir, model)
    write_json(os.path.join(args.out, "intent.json"), metrics)
    _plot(res.history, os.path.join(args.out, "curves.png"))
    if args.export:
        if os.path.exists(args.export):
            shutil.rmtree(args.export)
        shutil.copytree(model_dir, args.export)
    print(json.dumps({k: metrics[k] for k in ("acc_mu", "e_v", "e_omega", "gamma_ambiguous_mean",
                                              "gamma_steady_mean", "n_samples")}))
    print(f"best epoch {res.best_epoch}; data {data_s:.0f} s, training {train_s:.0f} s, "
          f"total {time.time() - t0:.0f} s; model in {model_dir}", file=sys.stderr)
    return 0


def write_json(path, obj):
    """Writes obj as JSON atomically (a temporary file, then a rename: never a half-written result)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _plot(history, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(ep, [r["train_l_v"] for r in history], label="train L1 v")
    ax[0].plot(ep, [r["train_l_w"] for r in history], label="train L1 w")
    ax[0].plot(ep, [r["train_ce"] for r in history], label="train CE")
    ax[0].plot(ep, [r["val_score"] for r in history], label="val score")
    ax[0].set_xlabel("epoch")
    ax[0].legend()
    ax[1].plot(ep, [r["val_acc_mu"] for r in history])
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("val acc_mu (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    run(main, (ValueError, FloatingPointError))
