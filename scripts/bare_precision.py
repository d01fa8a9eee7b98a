"""Bare MJX on the benchmark's scene at float32 (`highest`) and at JAX's default (TF32 on an H100), one
process, the same scene and batch: `python scripts/bare_precision.py [--envs 16384]`. Prints steps/s of each."""
import argparse
import time

import jax

from eval import benchmark as bm
from uasc_jax.evaluation import scenarios as sc

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("--envs", type=int, default=16384)
args = ap.parse_args()
env = sc.course_env(1.0, terrain=bm._TC)
n_phys = env.cfg.n_map_ticks * env.cfg.rates.physics_per_map
m_b, axes, es0 = bm._scene(env, args.envs)
for prec in ("default", "highest"):
    with jax.default_matmul_precision(prec):
        t0 = time.perf_counter()
        fn = bm._bare_fn(axes, n_phys).lower(m_b, es0.data).compile()
        c = time.perf_counter() - t0
        s = bm._time(fn, m_b, es0.data)
    print(f"{prec}: {args.envs * n_phys / s:,.0f} steps/s (compile {c:.1f} s)", flush=True)
