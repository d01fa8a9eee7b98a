"""What the intent ensemble reads on each course part in the evaluation's closed loop: run after retraining the
intent models or changing the person model (docs/human_and_world.md).

    python scripts/intent_by_course_part.py [--method Ours] [--scenarios forward,s_bend] [--trials 6] [--seed 0]
                                            [--no-obstacles]

Runs the evaluation's own trials (`protocol.run_configs`, held-out operators) and prints, per trial and
averaged over trials, for each course part of fig. 5 (`scenarios.segment_masks`: the asphalt before the
section from 1 s after the walk starts, the section, the obstacle zone, after it up to the finish line):
the confidence gamma (eqs. 14-16), the entropy of the maneuver posterior mu (nats), its accuracy against
the person's labels (unambiguous samples), the share of samples whose top class is a maneuver the person is
not making, the robot's distance off the route axis and e_rel (cm), the speed along the route (m/s), the
handle force the sensor reads (filtered, base frame: fx and |fy|, N) and the robot's yaw off the course axis (deg);
then, per part, the confusion of the person's maneuver against the posterior's top class; and for the forward
walks the misreadings and gamma by the robot's yaw off the course axis.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from uasc_jax.config import MANEUVERS
from uasc_jax.evaluation import outcome, protocol
from uasc_jax.evaluation import scenarios as sc

PARTS = ("asphalt", "section", "obstacle", "after")  # `scenarios.segment_masks`' order
COLS = ("gamma", "entropy", "acc_mu", "wrong_top", "off_route_cm", "e_rel_cm", "speed", "fx_N", "fy_abs_N",
        "yaw_off_deg")


def course_masks(r) -> np.ndarray:
    """[B, parts, T] each trial's course parts (`scenarios.segment_masks`, in PARTS order)."""
    prog = outcome.progress(r.rec, r.trials.directions)
    return np.stack([np.stack(list(sc.segment_masks(prog[b], r.trials.sections[b]).values()))
                     for b in range(len(prog))])


def yaw_off_axis_deg(r) -> np.ndarray:
    """[B, T] the robot's yaw off its trial's course axis, wrapped to +-180 deg (positive: turned to the
    left, counter-clockwise)."""
    d = np.asarray(r.trials.directions)
    return np.degrees(np.angle(np.exp(1j * (np.asarray(r.rec.yaw) - np.arctan2(d[:, 1], d[:, 0])[:, None]))))


def part_stats(r, masks: np.ndarray) -> np.ndarray:
    """[B, parts, COLS] (nan where a trial has fewer than 5 samples in a part); masks: `course_masks(r)`."""
    prog = outcome.progress(r.rec, r.trials.directions)
    mu = np.asarray(r.crec["mu"])
    gamma = np.asarray(r.crec["gamma"])
    lab = np.asarray(r.rec.label.maneuver)
    amb = np.asarray(r.rec.label.ambiguous)
    pos = np.asarray(r.rec.base_pos)[..., :2]
    d = np.asarray(r.trials.directions)
    off = np.abs(-pos[..., 0] * d[:, None, 1] + pos[..., 1] * d[:, None, 0])
    erel = np.linalg.norm(pos - np.asarray(r.rec.ref)[..., :2], axis=-1)
    speed = np.concatenate([np.diff(prog, axis=1) * 50.0, np.zeros((len(prog), 1))], axis=1)
    ft = np.asarray(r.rec.ft)
    yaw_off = np.abs(yaw_off_axis_deg(r))
    out = np.full((len(prog), len(PARTS), len(COLS)), np.nan)
    for b in range(len(prog)):
        for j, m in enumerate(masks[b]):
            if m.sum() < 5:
                continue
            top = mu[b, m].argmax(-1)
            clear = ~amb[b, m]
            out[b, j] = (gamma[b, m].mean(), -(mu[b, m] * np.log(mu[b, m] + 1e-9)).sum(-1).mean(),
                         (top == lab[b, m])[clear].mean() if clear.any() else np.nan,
                         (top != lab[b, m])[clear].mean() if clear.any() else np.nan,
                         100 * off[b, m].mean(), 100 * erel[b, m].mean(), speed[b, m].mean(),
                         ft[b, m, 0].mean(), np.abs(ft[b, m, 1]).mean(), yaw_off[b, m].mean())
    return out


def part_confusion(r, masks: np.ndarray) -> np.ndarray:
    """[parts, label, top class] counts of the unambiguous samples of all trials (labels outside the
    maneuver classes, e.g. standing, left out); masks: `course_masks(r)`."""
    top = np.asarray(r.crec["mu"]).argmax(-1)
    lab = np.asarray(r.rec.label.maneuver)
    amb = np.asarray(r.rec.label.ambiguous)
    n = len(MANEUVERS)
    out = np.zeros((len(PARTS), n, n), dtype=int)
    for b in range(len(masks)):
        for j, m in enumerate(masks[b]):
            keep = m & ~amb[b] & (lab[b] >= 0) & (lab[b] < n)
            np.add.at(out[j], (lab[b, keep], top[b, keep]), 1)
    return out


YAW_BINS_DEG = (0, 2, 5, 10, 180)


def forward_on_course(r, masks: np.ndarray) -> np.ndarray:
    """[B, T] the forward-labelled unambiguous samples on any course part; masks: `course_masks(r)`."""
    lab = np.asarray(r.rec.label.maneuver)
    return masks.any(axis=1) & ~np.asarray(r.rec.label.ambiguous) & (lab == MANEUVERS.index("forward"))


def yaw_bins(r, masks: np.ndarray) -> list[tuple[int, int, int, float, float]]:
    """The forward-labelled unambiguous samples on the course parts, binned by the robot's yaw off the
    course axis: (lo, hi, samples, share whose top class is not forward, mean gamma) per bin."""
    top = np.asarray(r.crec["mu"]).argmax(-1)
    gamma = np.asarray(r.crec["gamma"])
    yaw = np.abs(yaw_off_axis_deg(r))
    fwd = MANEUVERS.index("forward")
    keep = forward_on_course(r, masks)
    rows = []
    for lo, hi in zip(YAW_BINS_DEG[:-1], YAW_BINS_DEG[1:]):
        k = keep & (yaw >= lo) & (yaw < hi)
        if k.any():
            rows.append((lo, hi, int(k.sum()), float(np.mean(top[k] != fwd)), float(gamma[k].mean())))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--method", default="Ours")
    ap.add_argument("--scenarios", default="forward,s_bend")
    ap.add_argument("--trials", type=int, default=6, help="trials per scenario")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-obstacles", action="store_true",
                    help="the same courses without the obstacle zone's obstacles (the zone still a course part)")
    args = ap.parse_args(argv)
    res = protocol.run_configs([args.method], args.scenarios.split(","), args.trials, seed=args.seed,
                               env_overrides={"with_obstacles": False} if args.no_obstacles else None)
    r = res[args.method]
    masks = course_masks(r)
    st = part_stats(r, masks)
    print(f"{args.method}, maneuvers {MANEUVERS}; columns per part: " + ", ".join(COLS))
    for b in range(len(st)):
        cells = " | ".join(f"{p}: " + " ".join(f"{v:.2f}" for v in st[b, j]) for j, p in enumerate(PARTS))
        print(f"{r.trials.scenarios[b]:9s} {r.trials.sections[b]:6s} op {r.trials.operators[b]}: {cells}")
    print(f"\nmean over {len(st)} trials")
    print(f"{'part':10s}" + "".join(f"{c:>14s}" for c in COLS))
    for j, p in enumerate(PARTS):
        print(f"{p:10s}" + "".join(f"{v:14.3f}" for v in np.nanmean(st[:, j], axis=0)))
    conf = part_confusion(r, masks)
    short = [m[:5] for m in MANEUVERS]
    for j, p in enumerate(PARTS):
        print(f"\n{p}: unambiguous samples, rows the person's maneuver, columns the posterior's top class")
        print(f"{'':10s}" + "".join(f"{c:>8s}" for c in short))
        for i, m in enumerate(short):
            if conf[j, i].sum():
                print(f"{m:10s}" + "".join(f"{v:8d}" for v in conf[j, i]))
    rows = yaw_bins(r, masks)
    if rows:
        print("\nforward walks, all course parts, by the robot's yaw off the course axis")
        print(f"{'yaw deg':10s}{'samples':>10s}{'wrong_top':>12s}{'gamma':>10s}")
        for lo, hi, n, wrong, g in rows:
            print(f"{f'{lo}-{hi}':10s}{n:10d}{wrong:12.3f}{g:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
