"""Push-recovery sweep of locomotion parameters under handle pulls: use before changing a gait / foothold / WBC
default (docs/locomotion.md; `python -m eval.push_recovery` makes the full table).

    python scripts/push_sweep.py PULL_N TERRAIN ENVS MODES SPECS [PULL_DIR [SEED]]
    e.g. python scripts/push_sweep.py 35 asphalt 64 nominal,aware ";foothold.k_cp=1;foothold.k_cp=1,wbc.a_max_xy=4"
    python scripts/push_sweep.py sustained asphalt 256 aware ";foothold.k_int=0.006" lateral 5

PULL_N `sustained` runs `eval.push_recovery`'s sustained test instead (38 N lateral for 2 s from 2 s, 8 s,
standing) and also prints which envs fell and when.

One compile per foothold mode; every ';'-separated spec (comma-separated group.field=value overrides of
`loco_params()`, groups gait/foothold/wbc/loco; empty = the defaults) runs on the same envs, commands
and seeds as `eval.locomotion` (6 s, the pull from 2 s for 0.5 s; SEED default 77, the tables' own: choose
values on another one) and prints falls, tracking, slip, margin.
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval.push_recovery import SUSTAINED
from uasc_jax import cache
from uasc_jax import loco_eval as le
from uasc_jax.control.locomotion import loco_params, override_loco_params


def setting(spec: str):
    """loco_params() with the spec's overrides; every leaf strong float32 (one compile for all specs)."""
    p = jax.tree_util.tree_map(lambda x: jax.lax.convert_element_type(x, jnp.float32), loco_params())
    return override_loco_params(p, spec)


def main(argv):
    if not argv[:1] or argv[0] in ("-h", "--help"):
        print(__doc__)
        return
    sustained = argv[0] == "sustained"
    pull = SUSTAINED["force_n"] if sustained else float(argv[0])
    terrain, envs, modes, specs = argv[1], int(argv[2]), argv[3].split(","), argv[4].split(";")
    pull_dir = argv[5] if len(argv) > 5 else "lateral"
    seed = int(argv[6]) if len(argv) > 6 else 77
    cache.enable_compilation_cache()
    keys = jax.random.split(jax.random.PRNGKey(seed), envs)
    if sustained:
        cmds = np.zeros((envs, 3), np.float32)
        seconds, pull_s = SUSTAINED["seconds"], SUSTAINED["pull_s"]
    else:
        cmds = le.sample_commands(terrain, envs, np.random.default_rng(seed))
        seconds, pull_s = 6.0, 0.5
    for mode in modes:
        run = le.make_runner(seconds, mode == "aware", pull, pull_dir, pull_s=pull_s, fall_time=sustained)
        m_b, _, _ = run.env.batch_model([terrain] * envs, seed=seed)
        for spec in specs:
            t0 = time.time()
            out = jax.tree_util.tree_map(np.asarray, run.fn(m_b, keys, jnp.asarray(cmds), setting(spec)))
            met = le.metrics(out, cmds, 50)
            print(f"{mode:8s} {spec or 'defaults':60s} falls {met['falls']:2d}/{envs} v_err {met['v_err']:.3f} "
                  f"slip {met['slip_rate']:.3f} m_stab {met['m_stab_cm']:.1f} qdot/max {met['max_joint_speed_ratio']:.2f} "
                  f"({time.time() - t0:.0f} s)", flush=True)
            if sustained:
                fell = np.flatnonzero(out["fallen"])
                print("   fell (env @ s):", " ".join(f"{i}@{out['t_fall'][i]:.2f}" for i in fell), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
