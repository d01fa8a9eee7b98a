"""Push-recovery parameter sweep of the locomotion layer (issue: push recovery under 35-50 N pulls).

    python scripts/push_sweep.py PULL_N TERRAIN ENVS MODES SPECS [PULL_DIR]
    e.g. python scripts/push_sweep.py 35 asphalt 64 nominal,aware ";foothold.k_cp=1;foothold.k_cp=1,wbc.a_max_xy=4"

One compile per foothold mode; every ';'-separated spec (comma-separated group.field=value overrides of
`loco_params()`, groups gait/foothold/wbc/loco; empty = the defaults) runs on the same envs, commands
and seeds as `eval.locomotion` (6 s, the pull from 2 s for 0.5 s) and prints falls, tracking, slip, margin.
"""
import sys, time, numpy as np, jax, jax.numpy as jnp
from uasc_jax import cache; cache.enable_compilation_cache()
from uasc_jax import loco_eval as le
from uasc_jax.control.locomotion import loco_params
pull = float(sys.argv[1]); terr = sys.argv[2]; envs = int(sys.argv[3]); modes = sys.argv[4].split(","); which = sys.argv[5].split(";")
pdir = sys.argv[6] if len(sys.argv) > 6 else "lateral"
f32 = jnp.float32
def setting(spec):
    p = jax.tree_util.tree_map(lambda x: jax.lax.convert_element_type(x, jnp.float32), loco_params())
    for item in filter(None, spec.split(",")):
        k, v = item.split("=")
        grp, name = k.split(".")
        sub = getattr(p, grp) if grp != "loco" else None
        if grp == "loco":
            p = p.replace(**{name: f32(float(v))})
        else:
            p = p.replace(**{grp: sub.replace(**{name: f32(float(v))})})
    return p
rng = np.random.default_rng(77)
cmds = le.sample_commands(terr, envs, rng)
keys = jax.random.split(jax.random.PRNGKey(77), envs)
for mode in modes:
    run = le.make_runner(6.0, mode == "aware", pull, pdir)
    m_b, _, _ = run.env.batch_model([terr] * envs, seed=77)
    for spec in which:
        t0 = time.time()
        out = jax.tree_util.tree_map(np.asarray, run.fn(m_b, keys, jnp.asarray(cmds), setting(spec)))
        met = le.metrics(out, cmds, 50)
        print(f"{mode:8s} {spec:60s} falls {met['falls']:2d}/{envs} v_err {met['v_err']:.3f} slip {met['slip_rate']:.3f} m_stab {met['m_stab_cm']:.1f} ({time.time()-t0:.0f} s)", flush=True)
