"""What each stage of the closed loop costs on this machine: bare MJX, the locomotion layer under a
fixed command, the shared controller of Ours, and Ours with parts of Algorithm 1 switched off, on the
benchmark's scene and batch (eval/benchmark.py), compiled once each and timed interleaved.

    python scripts/closed_loop_stages.py [--envs 128] [--seconds 0.5] [--repeats 5]

Prints the median (min, max) over the repeats of microseconds per environment and physics step.
Variants: `Ours, no u_r*` runs zero projected-gradient iterations of eqs. (18)-(19); `Ours, constant
intent` replaces the intent ensemble (eqs. 7-16) by a constant estimate. The interleaving matters on a
shared machine: one timing after another drifts by 10-20 % between minutes. To compare two commits, run it
in a worktree of each (`git worktree add /tmp/old REV`) one after the other.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=128, help="batch (default 128)")
    ap.add_argument("--seconds", type=float, default=0.5, help="simulated seconds per call (default 0.5)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls of each (default 5)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from eval import benchmark as bm
    from uasc_jax.control import shared as sh
    from uasc_jax.control.locomotion import LocomotionController, loco_params
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models.checkpoint import load_default

    B = args.envs
    env = sc.course_env(args.seconds)
    m_b, axes, es0 = bm._scene(env, B)
    n_phys = env.cfg.n_map_ticks * env.cfg.rates.physics_per_map
    p = sh.shared_params("Ours", load_default("full"))
    const = sh.SharedController(env)
    const.intent = lambda params, xbuf, head: (jnp.float32(0.3), jnp.float32(0.0), jnp.full(5, 0.2), jnp.float32(0.5))
    fns = {
        "bare MJX": (bm._bare_fn(axes, n_phys), (m_b, es0.data)),
        "Locomotion": (bm._loco_fn(env, LocomotionController(env), loco_params(), axes), (m_b, es0)),
        "Ours": (bm._shared_fn(env, sh.SharedController(env), axes), (p, m_b, es0)),
        "Ours, no u_r*": (bm._shared_fn(env, sh.SharedController(env), axes),
                          (p.replace(safe=p.safe.replace(iterations=0)), m_b, es0)),
        "Ours, constant intent": (bm._shared_fn(env, const, axes), (p, m_b, es0)),
    }
    for name, (f, a) in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        print(f"compiled {name} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    ts = {k: [] for k in fns}
    for _ in range(args.repeats):
        for name, (f, a) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            ts[name].append((time.perf_counter() - t0) / (B * n_phys) * 1e6)
    print(f"{B} envs x {n_phys} physics steps, {jax.devices()[0].device_kind}; us per env and physics step:")
    bare = np.median(ts["bare MJX"])
    for name, v in ts.items():
        v = np.asarray(v)
        print(f"  {name:24s} {np.median(v):7.1f}  ({v.min():.1f}-{v.max():.1f})  bare / this {bare / np.median(v):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
