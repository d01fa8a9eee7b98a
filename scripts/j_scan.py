"""J of train/tune.py's objective along one parameter on a fine float64 grid, or where two batch lanes diverge:
use when the float64 gradient check (`python -m train.tune --x64 --check-only`) fails (docs/tuning.md).

    python scripts/j_scan.py [--param lambda_delta] [--half 1e-4] [--points 21] [--start-s 0 1]

Shows whether the 1 s closed-loop objective is smooth at the scales a finite-difference check uses:
prints J(theta0 + t e_i) - J(theta0) for t on the grid, from each start time (s into the forward
course, nominal controller), with the repeated t = 0 evaluations (batch positions) as a determinism check.
"""
from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--param", default="lambda_delta")
    ap.add_argument("--half", type=float, default=1e-4)
    ap.add_argument("--points", type=int, default=21)
    ap.add_argument("--start-s", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--horizon-s", type=float, default=1.0)
    ap.add_argument("--diverge", action="store_true",
                    help="instead: where the records of two batch lanes with the same theta first differ")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from uasc_jax import cache
    from uasc_jax import tuning as tn
    from uasc_jax.config import TerrainConfig
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.intent_data import TRAIN_OPERATORS
    from uasc_jax.models import checkpoint as ck
    from uasc_jax.rollout import rollout

    cache.enable_compilation_cache()
    f64 = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda x: x.astype(jnp.float64) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) else x, tree)
    H = args.horizon_s
    ticks = int(round(H * 10))
    env_g = sc.course_env(max(args.start_s) + H, terrain=TerrainConfig(solver_iterations=tn.GRAD_SOLVER_ITERATIONS))
    ctrl_g = sh.SharedController(env_g, smooth=True)
    p0 = f64(sh.shared_params("Ours", ck.load_default("full")))
    theta0 = tn.nominal_theta(p0).astype(jnp.float64)
    i = tn.TUNED.index(args.param)
    ts = sc.trial_set(["forward"], 1, TRAIN_OPERATORS, 777)
    m_b, axes = sc.course_model(env_g, ts)
    m_b = f64(m_b)
    init, chunk = protocol.make_chunk_fns(env_g, ctrl_g, axes, 5)
    es, cs = f64(init(sh.stack_params([p0]), m_b, *sc.trial_inputs(ts)))
    m = jax.tree_util.tree_map(lambda x, a: x if a is None else jnp.take(x, 0, axis=a), m_b, axes,
                               is_leaf=lambda x: x is None)
    t = np.concatenate([np.linspace(-args.half, args.half, args.points), np.zeros(3)])

    @jax.jit
    def J(thetas, es, cs):
        def one(th):
            _, _, (rec, crec) = rollout(env_g, ctrl_g, tn.to_params(th, p0), m, es, ticks, cs=cs)
            return tn.segment_objective(rec, crec)
        return jax.vmap(one)(thetas)

    @jax.jit
    def recs(thetas, es, cs):
        return jax.vmap(lambda th: rollout(env_g, ctrl_g, tn.to_params(th, p0), m, es, ticks, cs=cs)[2])(thetas)

    done = 0.0
    for s in sorted(args.start_s):
        while done < s - 1e-9:
            es, cs, _ = chunk(sh.stack_params([p0]), m_b, es, cs)
            done += 0.5
        e1, c1 = jax.tree_util.tree_map(lambda x: x[0], (es, cs))
        thetas = jnp.asarray(np.tile(np.asarray(theta0), (len(t), 1)))
        thetas = thetas.at[:, i].add(jnp.asarray(t))
        if args.diverge:
            rec = recs(thetas, e1, c1)
            leaves = jax.tree_util.tree_flatten_with_path(rec)[0]
            rows = []
            for path, x in leaves:
                x = np.asarray(x, np.float64).reshape(len(t), x.shape[1], -1)
                d = np.max(np.abs(x[args.points // 2] - x[-1]), -1)  # [T]
                k = np.argmax(d > 1e-12) if np.any(d > 1e-12) else -1
                rows.append((k if k >= 0 else 10**9, jax.tree_util.keystr(path), d))
            # the records that jump first (above 1e-8) lead, then those that merely differ first
            rows.sort(key=lambda r: (np.argmax(r[2] > 1e-8) if np.any(r[2] > 1e-8) else 10**9, r[0]))
            print(f"start {s:g} s: the records of two lanes with the same theta, {rows[0][2].size} ticks; "
                  "max diff over ticks 0-11, then the largest over the horizon and the first tick above 1e-8 "
                  "(a jump: rounding differences alone stay near 1e-12)")

            def _tail(d):
                big = np.flatnonzero(d > 1e-8)
                return f" | max {d.max():.1e} at tick {int(d.argmax())}; > 1e-8 from tick {big[0] if big.size else '-'}"

            for k, name, d in rows[:25]:
                print(f"  first differs at tick {k if k < 10**9 else '-'}: {name}  max diff by tick "
                      + " ".join(f"{v:.1e}" for v in d[:min(len(d), 12)]) + _tail(d))
            cues = np.asarray(rec[1]["cues"], np.float64)  # [lanes, T, 5]: eq. (20)'s m_k
            for j, name in enumerate(("dh", "slope", "rho", "d_obs", "d_stab")):
                d = np.abs(cues[args.points // 2, :, j] - cues[-1, :, j])
                print(f"  cue {name:6s} lane difference by tick " + " ".join(f"{v:.1e}" for v in d[:12]) + _tail(d))
            sys.stdout.flush()
            continue
        j = np.asarray(J(thetas, e1, c1))
        j0 = j[-1]
        print(f"start {s:g} s, {args.param}, J(theta0) = {j0:.12f}; repeats at t=0 differ by "
              f"{np.ptp(j[-3:]):.3e} (and the grid's t=0 point by {j[args.points // 2] - j0:.3e})")
        for tt, jj in zip(t[:args.points], j[:args.points]):
            print(f"  t {tt: .3e}  J-J0 {jj - j0: .6e}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
