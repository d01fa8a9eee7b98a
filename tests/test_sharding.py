"""The environment axis sharded over devices (uasc_jax.sharding): padding, placement, and a batched
rollout on two forced CPU host devices giving the unsharded numbers."""

import os
import subprocess
import sys

import numpy as np
import pytest

from uasc_jax import sharding as shd


def test_pad_index_repeats_the_last_entry():
    np.testing.assert_array_equal(shd.pad_index(5, 2), [0, 1, 2, 3, 4, 4])
    np.testing.assert_array_equal(shd.pad_index(4, 2), [0, 1, 2, 3])
    np.testing.assert_array_equal(shd.pad_index(3, 1), [0, 1, 2])
    with pytest.raises(ValueError, match="n > 0"):
        shd.pad_index(0, 2)


_TWO_DEVICES = r'''
import os, sys, json
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "tests")
import conftest  # noqa: F401  (the suite's compilation cache; keeps the forced device count)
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
take = lambda tree, ax, i: jax.tree_util.tree_map(lambda a, x: x if a is None else x[i], ax, tree, is_leaf=lambda a: a is None)
halves = [run(args[0], take(m_b, axes, np.asarray(i)), *[a[np.asarray(i)] for a in args[2:]]) for i in ([0, 1], [2, 2])]
ref = jax.tree_util.tree_map(lambda a, b: np.concatenate([np.asarray(a), np.asarray(b)])[:3], *halves)
f64 = lambda x: np.asarray(x, np.float64)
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
'''


def test_two_host_devices_shard_a_rollout_and_agree_with_one():
    root = os.path.join(os.path.dirname(__file__), "..")
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run([sys.executable, "-c", _TWO_DEVICES], cwd=root, env=env, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    import json

    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["devices_of_output"] == 2 and r["placed_devices"] == 2 and "envs" in r["spec"]
    assert r["n_leaves"] > 20
    # the environments never talk to each other: the same numbers up to float32 rounding (not bitwise:
    # XLA compiles the partitioned program with other fusions; measured 2026-12-17: qpos within 1e-6 m,
    # the largest difference in the solver's accelerations, 4e-3 of their magnitude, over 0.2 s)
    assert r["qpos_max_abs_diff"] <= 1e-5 and r["max_rel_diff"] <= 1e-2, r
    assert r["identical_leaves"] >= r["n_leaves"] // 2, r


_PROCESS = r'''
import json, os, sys
from uasc_jax import sharding as shd
assert shd.init_distributed()  # UASC_DISTRIBUTED=1 with the coordinator in the environment
import jax, jax.numpy as jnp, numpy as np
x = np.arange(24, dtype=np.float32).reshape(6, 4)  # the same seeded batch in every process
mesh = shd.env_mesh()
xg = shd.shard_batch(x, mesh)
f = jax.jit(jax.vmap(lambda v: jnp.sin(v) * 2.0 + v.sum()))
y = shd.to_host(f(xg))
y2 = shd.to_host(shd.sharded(f, (0,), mesh)(jnp.asarray(x[:5])))  # a local jax array, 5 rows padded to 6
assert y2.shape == (5, 4) and np.allclose(y2, y[:5]), y2
print(json.dumps({"process": jax.process_index(), "count": jax.process_count(), "devices": len(jax.devices()),
                  "local": len(jax.local_devices()), "ok": bool(np.allclose(y, np.sin(x) * 2 + x.sum(1, keepdims=True))),
                  "writer": shd.is_writer()}))
'''


def test_two_processes_share_one_mesh_through_jax_distributed():
    """Two CPU processes on this machine (JAX's own runtime, gloo collectives): one global mesh, each
    process feeding its devices' rows of the same seeded batch, the result gathered in both."""
    import json
    import socket

    with socket.socket() as s_:
        s_.bind(("127.0.0.1", 0))
        port = s_.getsockname()[1]
    root = os.path.join(os.path.dirname(__file__), "..")
    procs = []
    for i in range(2):
        env = dict(os.environ, UASC_DISTRIBUTED="1", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                   JAX_PROCESS_ID=str(i), XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu")
        procs.append(subprocess.Popen([sys.executable, "-c", _PROCESS], cwd=root, env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    rs = sorted((json.loads(o.strip().splitlines()[-1]) for o, _ in outs), key=lambda r: r["process"])
    assert [r["process"] for r in rs] == [0, 1] and all(r["count"] == 2 and r["devices"] == 2 and r["local"] == 1
                                                        for r in rs), rs
    assert all(r["ok"] for r in rs) and [r["writer"] for r in rs] == [True, False], rs
