"""Counterfactual probe of the intent ensemble with the robot's body turned: run to check a fix of the
one-sided heading-offset misreading of forward walks (docs/human_and_world.md).

    python scripts/intent_heading_offset.py [--trials 12] [--seed 0] [--angles -10,-5,0,5,10] [--max-yaw 2] [--model default DIR ...]

Runs Ours on the evaluation's forward trials (`protocol.run_configs`, held-out operators), takes the
forward-labelled unambiguous ticks on the course where the robot was within --max-yaw deg of the course axis
(where the ensemble reads the walk best), and re-reads each tick's 16-step window of o_k as the sensors
would give it with the robot's body turned by theta (`sensors.turn_body`, what the training's heading
augmentation does) about the vertical and everything in the world the same:
every robot-yaw-frame vector of o_k rotated by -theta (handle force f_int and its derivative f_dot in x, y,
the tracker's r and r_dot, the obstacle bearing, the odometry velocity), the tracker's relative heading
Delta psi less theta; the waist IMU's own-frame v_h, a_h, the map scalars and the clearance unchanged. Prints,
per theta, the share of windows whose top class is not forward and the mean confidence gamma; theta = 0 is
checked against what the controller itself computed in the loop (top-class agreement). Then, for
comparison, the loop's own misreadings of all forward ticks on the course by the robot's signed yaw off
the axis (positive: turned to the left, counter-clockwise; theta the same convention).

A probe of the model alone: the person does not react to the turned robot, the legs do not walk it.
"""

from __future__ import annotations

import argparse
import sys

import jax.numpy as jnp
import numpy as np
from intent_by_course_part import (  # scripts/, beside this one
    course_masks,
    forward_on_course,
    yaw_off_axis_deg,
)

from uasc_jax.config import MANEUVERS
from uasc_jax.envs.sensors import turn_body
from uasc_jax.evaluation import protocol
from uasc_jax.models import checkpoint as ck
from uasc_jax.models.intent import WINDOW


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=12, help="forward trials")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--angles", default="-10,-5,0,5,10", help="body turns theta (deg), comma-separated")
    ap.add_argument("--max-yaw", type=float, default=2.0, help="ticks with the robot within this of the axis (deg)")
    ap.add_argument("--model", nargs="+", default=["default"],
                    help="re-read with these model directories ('default': the shipped full model)")
    args = ap.parse_args(argv)
    angles = [float(a) for a in args.angles.split(",") if a]
    r = protocol.run_configs(["Ours"], ["forward"], args.trials, seed=args.seed)["Ours"]
    obs = np.asarray(r.rec.obs)
    top_loop = np.asarray(r.crec["mu"]).argmax(-1)
    signed = yaw_off_axis_deg(r)
    fwd = MANEUVERS.index("forward")
    fwd_on = forward_on_course(r, course_masks(r))
    loop_yaw, loop_wrong = signed[fwd_on], top_loop[fwd_on] != fwd
    keep = fwd_on & (np.abs(signed) < args.max_yaw)
    keep[:, : WINDOW - 1] = False
    idx = list(zip(*np.nonzero(keep)))
    if not idx:
        print("no ticks selected", file=sys.stderr)
        return 1
    win = np.stack([obs[b, t - WINDOW + 1: t + 1] for b, t in idx])
    print(f"{len(idx)} forward ticks of {args.trials} trials with the robot within {args.max_yaw} deg of the axis")
    for name in args.model:
        model = ck.load_default("full") if name == "default" else ck.load_model(name)
        print(f"\nre-read by {name}")
        print(f"{'theta deg':>10s}{'wrong_top':>12s}{'gamma':>10s}  top classes")
        for a in angles:
            _, _, mu, gamma = model.predict(jnp.asarray(turn_body(jnp.asarray(win), np.radians(a))))
            top = np.asarray(mu).argmax(-1)
            counts = np.bincount(top, minlength=len(MANEUVERS))
            shares = " ".join(f"{m[:5]} {c / len(top):.2f}" for m, c in zip(MANEUVERS, counts) if c)
            print(f"{a:10.1f}{np.mean(top != fwd):12.3f}{float(np.mean(gamma)):10.3f}  {shares}")
            if a == 0.0 and name == "default":
                loop = np.array([top_loop[b, t] for b, t in idx])
                print(f"{'':10s}(theta 0 against the loop's own posterior: same top class in {np.mean(loop == top):.3f})")
    print(f"\nin the loop, all {len(loop_yaw)} forward ticks on the course, by the robot's signed yaw off the axis")
    print(f"{'yaw deg':>12s}{'ticks':>8s}{'wrong_top':>12s}")
    for lo, hi in ((-180, -5), (-5, -2), (-2, 2), (2, 5), (5, 180)):
        k = (loop_yaw >= lo) & (loop_yaw < hi)
        if k.any():
            print(f"{f'{lo}..{hi}':>12s}{int(k.sum()):8d}{np.mean(loop_wrong[k]):12.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
