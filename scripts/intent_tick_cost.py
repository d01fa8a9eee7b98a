"""The intent ensemble's cost per 50 Hz tick, jitted and vmapped over environments: the whole network over
the 16-sample window (`intent.ensemble_apply`, what the controller ran before it buffered the gate inputs)
against what `SharedController.tick` runs now (the new sample's encoders and GRU input transforms written
into the ring buffer's oldest slot, the recurrence and the heads over the buffered inputs read from the
next slot on).

    python scripts/intent_tick_cost.py [--envs 128] [--repeats 20]

No MJX; about half a minute on a 2-core CPU. Prints milliseconds per tick for the batch and microseconds
per environment and tick, and the largest output difference between the two on the same windows.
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
    ap.add_argument("--repeats", type=int, default=20, help="timed calls (default 20)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from uasc_jax.envs.sensors import OBS_DIM
    from uasc_jax.models import intent as it
    from uasc_jax.models.checkpoint import load_default

    B = args.envs
    model = load_default("full")
    net, p = model.net, model.params
    win = jnp.asarray(np.random.default_rng(0).normal(size=(B, it.WINDOW, OBS_DIM)), jnp.float32)

    def buffered(xb, head, x):
        xb = jax.lax.dynamic_update_index_in_dim(xb, it.ensemble_gate_inputs(p, x), head, 1)
        return it.ensemble_from_gate_inputs(p, xb, start=(head + 1) % it.WINDOW), xb

    whole = jax.jit(jax.vmap(lambda w: it.ensemble_apply(net, p, w)))
    tick = jax.jit(jax.vmap(buffered))
    # the ring buffer of each window's first 15 samples at slots 1-15 (slot 0, the oldest, is overwritten),
    # then the tick adds the 16th: the same windows
    enc = jax.jit(jax.vmap(jax.vmap(lambda x: it.ensemble_gate_inputs(p, x))))
    xb0 = jnp.moveaxis(enc(jnp.concatenate([win[:, :1], win[:, :-1]], 1)), 2, 1)  # [B, E, W, 3, H]
    head = jnp.zeros(B, jnp.int32)
    a, (b, _) = whole(win), tick(xb0, head, win[:, -1])
    diff = max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(a, b))

    def timed(fn, *a):
        jax.block_until_ready(fn(*a))
        t0 = time.perf_counter()
        for _ in range(args.repeats):
            jax.block_until_ready(fn(*a))
        return (time.perf_counter() - t0) / args.repeats

    t_whole, t_tick = timed(whole, win), timed(tick, xb0, head, win[:, -1])
    print(f"{B} envs, {jax.devices()[0].device_kind}; largest output difference {diff:.2e}")
    for name, t in (("whole window (ensemble_apply)", t_whole), ("buffered gate inputs (tick)", t_tick)):
        print(f"  {name:32s} {t * 1e3:7.3f} ms per tick  {t / B * 1e6:7.2f} us per env")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
