"""Run by test_sharding (in the background, `conftest.background`): a stance rollout on two forced CPU
host devices, sharded (uasc_jax.sharding) and unsharded; prints one JSON line."""

import json
import os
import sys

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import conftest  # noqa: F401, E402  (the suite's compilation cache; keeps the forced device count)

from uasc_jax import sharding as shd
from uasc_jax.config import env_config
from uasc_jax.control.stance import StanceController, stance_params
from uasc_jax.envs.guidance_env import GuidanceEnv
from uasc_jax.rollout import make_batch_rollout

assert len(jax.devices()) == 2, jax.devices()
env = GuidanceEnv(env_config(episode_s=0.4, with_obstacles=False))
m_b, axes, _ = env.batch_model(["asphalt", "grass", "rough"], seed=0)  # 3 envs: padded to 4 over 2 devices
run = make_batch_rollout(env, StanceController(env.ids), axes, 2)
args = (stance_params(), m_b, jax.random.split(jax.random.PRNGKey(0), 3), jnp.arange(3), jnp.zeros(3, jnp.int32))
mesh = shd.env_mesh()
idx = shd.pad_index(3, 2)  # [0, 1, 2, 2]
out = shd.sharded(run, (None, axes, 0, 0, 0), mesh)(*args)  # padded to 4: two envs per device
# the reference: the same two-env program per device, unsharded: envs (0, 1) and (2, 2) on device 0
def take(tree, ax, i):
    return jax.tree_util.tree_map(lambda a, x: x if a is None else x[i], ax, tree, is_leaf=lambda a: a is None)


halves = [run(args[0], take(m_b, axes, np.asarray(i)), *[a[np.asarray(i)] for a in args[2:]]) for i in ([0, 1], [2, 2])]
ref = jax.tree_util.tree_map(lambda a, b: np.concatenate([np.asarray(a), np.asarray(b)])[:3], *halves)
def f64(x):
    return np.asarray(x, np.float64)


rel = max(float(np.max(np.abs(f64(a) - f64(b))) / (1.0 + np.max(np.abs(f64(a))))) if np.size(a) else 0.0
          for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out)))
dq = float(np.max(np.abs(f64(ref[0].data.qpos) - f64(out[0].data.qpos))))
same = sum(int(np.array_equal(f64(a), f64(b))) for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out)))
# the compiled call itself ran partitioned: its output's env axis lives on both devices
pad = [a[idx] for a in args[2:]]
placed = shd.shard_batch(pad[0], mesh)
raw = run(args[0], shd.shard_batch(take(m_b, axes, idx), mesh, axes), *[shd.shard_batch(a, mesh) for a in pad])
qpos = raw[0].data.qpos
print(json.dumps({"max_rel_diff": rel, "qpos_max_abs_diff": dq, "identical_leaves": same, "n_leaves": len(jax.tree_util.tree_leaves(out)),
                  "devices_of_output": len(qpos.sharding.device_set), "spec": str(qpos.sharding.spec),
                  "placed_devices": len(placed.sharding.device_set)}))
