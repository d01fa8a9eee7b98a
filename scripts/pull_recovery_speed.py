"""How fast the robot comes back to its command after a handle pull (push recovery's trade-off).

    python scripts/pull_recovery_speed.py [FORCE [ENVS [SEED]]]       (defaults 50 N, 64 envs, seed 77)

The cell of `tests/test_locomotion.py::test_stays_up_under_50n_lateral_handle_pulls_and_steps_with_them`
(asphalt, a lateral pull of FORCE at the grip for 0.5 s from 2 s, 4 s runs, the locomotion benchmark's
commands) with the previous push steps (1 Hz faster up to 3.5 Hz) and the defaults, both foothold modes,
in one build: falls, and over the envs that stay up the lateral velocity's distance from the command
1.0-1.5 s after the pull (m/s; mean, 90th percentile, largest, how many above 0.15) and the largest of
the first 8 envs (the test's).
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
from push_sweep import setting  # the same directory

from uasc_jax import cache
from uasc_jax import loco_eval as le

PREVIOUS = "gait.k_f_push=1,gait.f_push_max_hz=3.5"


def main(argv):
    if argv[:1] and argv[0] in ("-h", "--help"):
        print(__doc__)
        return
    force = float(argv[0]) if argv else 50.0
    envs = int(argv[1]) if len(argv) > 1 else 64
    seed = int(argv[2]) if len(argv) > 2 else 77
    cache.enable_compilation_cache()
    cmds = le.sample_commands("asphalt", envs, np.random.default_rng(seed))
    keys = jax.random.split(jax.random.PRNGKey(seed), envs)
    for aware in (False, True):
        run = le.make_runner(4.0, aware, pull_n=force, pull_dir="lateral")
        m_b, _, _ = run.env.batch_model(["asphalt"] * envs, seed=seed)
        for name, spec in (("previous", PREVIOUS), ("defaults", "")):
            out = run.fn(m_b, keys, jnp.asarray(cmds), setting(spec))
            vel, fell = np.asarray(out["vel"]), np.asarray(out["fallen"])
            late = np.abs(vel[:, -25:, 1].mean(1) - cmds[:, 1])
            up = late[~fell]
            print(f"{'terrain-aware' if aware else 'nominal':13s} {name:9s} falls {int(fell.sum())}/{envs} late error "
                  f"mean {up.mean():.3f} p90 {np.percentile(up, 90):.3f} max {up.max():.3f} "
                  f"above 0.15: {int((up > 0.15).sum())}/{up.size}; first 8 max {late[:8].max():.3f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
