"""Lists the float32 arithmetic left in the differentiated closed loop under jax_enable_x64: run when the float64
gradient check (`python -m train.tune --x64 --check-only`) fails; exits 1 if it finds any (docs/tuning.md).

    python scripts/x64_leaks.py [--ticks 1]

Traces (no compile) the gradient objective of train/tune.py for one environment with float64
parameters, state and model, and prints every jaxpr equation that yields a float32 value, grouped
by the source line that made it (most frequent first). A float64 check of the gradient needs none.
"""
from __future__ import annotations

import argparse
import collections
import sys


def leaks(ticks: int = 1):
    import jax
    import jax.extend

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax._src import source_info_util as siu

    from uasc_jax import tuning as tn
    from uasc_jax.config import TerrainConfig
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.intent_data import TRAIN_OPERATORS
    from uasc_jax.models import checkpoint as ck
    from uasc_jax.rollout import rollout

    def cast(tree):
        return jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if hasattr(x, "dtype") and
                                      jnp.issubdtype(x.dtype, jnp.floating) else x, tree)

    H = ticks / 10.0
    env = sc.course_env(H, terrain=TerrainConfig(solver_iterations=tn.GRAD_SOLVER_ITERATIONS))
    ctrl = sh.SharedController(env, smooth=True)
    p0 = cast(sh.shared_params("Ours", ck.load_default("full")))
    ts = sc.trial_set(["forward"], 1, TRAIN_OPERATORS, 777)
    m_b, axes = sc.course_model(env, ts)
    m_b = cast(m_b)
    init, _ = protocol.make_chunk_fns(env, ctrl, axes, ticks)
    es, cs = cast(init(sh.stack_params([p0]), m_b, *sc.trial_inputs(ts)))
    es, cs = jax.tree_util.tree_map(lambda x: x[0], (es, cs))
    m = jax.tree_util.tree_map(lambda x, a: x if a is None else jnp.take(x, 0, axis=a), m_b, axes,
                               is_leaf=lambda x: x is None)
    theta0 = tn.nominal_theta(p0).astype(jnp.float64)

    def objective(theta):
        _, _, (rec, crec) = rollout(env, ctrl, tn.to_params(theta, p0), m, es, ticks, cs=cs)
        return tn.segment_objective(rec, crec)

    jaxpr = jax.make_jaxpr(jax.value_and_grad(objective))(theta0)
    found = collections.Counter()

    def walk(jp):
        for eqn in jp.eqns:
            for v in eqn.outvars:
                if getattr(v.aval, "dtype", None) == jnp.float32:
                    found[(eqn.primitive.name, siu.summarize(eqn.source_info))] += 1
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=1, help="map ticks (0.1 s) of the traced segment (default 1)")
    args = ap.parse_args(argv)
    found = leaks(args.ticks)
    by_line = collections.Counter()
    for (_prim, where), n in found.items():
        by_line[where] += n
    for where, n in by_line.most_common():
        prims = sorted({p for (p, w) in found if w == where})
        print(f"{n:6d}  {where}  {','.join(prims)}")
    print(f"{sum(found.values())} float32 values", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
