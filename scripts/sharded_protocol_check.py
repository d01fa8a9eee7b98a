"""Checks the evaluation protocol sharded over several devices against one device: run after changing
uasc_jax/evaluation/protocol.py or uasc_jax/sharding.py.

`protocol.run_configs` (its init and chunk compiled together for the init's sharded outputs,
`protocol.compile_chunk_fns`) on every device of the machine, then with the mesh cut to one device:
FOG and Ours on one forward trial (2 batch rows), 0.2 s in chunks of 0.1 s. On a machine without
several devices (this CPU) two host devices are forced. Prints one JSON line; exits 1 if the two runs
differ beyond float32 rounding grown by the closed loop (a leaf's largest difference > 1e-3 of its
magnitude). Measured 2026-12-22 on the 2-core CPU: 1.6e-4, 33 of 84 leaves bitwise equal (145 s).

    python scripts/sharded_protocol_check.py
"""

import json
import os
import sys

if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import jax  # noqa: E402
import numpy as np  # noqa: E402

from uasc_jax import sharding as shd  # noqa: E402
from uasc_jax.cache import enable_compilation_cache  # noqa: E402
from uasc_jax.evaluation import protocol  # noqa: E402


def run():
    res = protocol.run_configs(["FOG", "Ours"], ["forward"], 1, horizon_s=0.2, chunk_s=0.1)
    return {k: (r.rec, r.crec) for k, r in res.items()}


def main() -> int:
    enable_compilation_cache()
    n_dev = len(jax.devices())
    if n_dev < 2:
        print(f"needs several devices, found {n_dev}", file=sys.stderr)
        return 2
    both = run()
    whole = shd.env_mesh
    shd.env_mesh = lambda devices=None: whole(jax.devices()[:1])  # the same protocol on one device
    try:
        one = run()
    finally:
        shd.env_mesh = whole
    leaves = [(np.asarray(a, np.float64), np.asarray(b, np.float64))
              for k in both for a, b in zip(jax.tree_util.tree_leaves(both[k]), jax.tree_util.tree_leaves(one[k]))]
    rel = max(float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(a)))) for a, b in leaves if a.size)
    out = {"devices": n_dev, "configs": sorted(both), "n_leaves": len(leaves),
           "identical_leaves": int(sum(np.array_equal(a, b) for a, b in leaves)), "max_rel_diff": rel,
           "finite": bool(all(np.isfinite(a).all() for a, _ in leaves))}
    print(json.dumps(out))
    return 0 if rel <= 1e-3 and out["finite"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
