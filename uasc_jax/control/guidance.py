"""Guidance commands without an intent model: force following and the data-collection walker.

* `force_following` maps the filtered handle wrench straight to a base command (the mapping the
  Force-Only Guidance baseline uses).
* `GuidedWalker` drives the locomotion layer for intent-data collection from the sensors alone: the
  force-following command with a per-episode gain, a per-episode response lag and a slowly varying
  disagreement, so that the robot sometimes lags, leads and disagrees with the person, as a real
  guided robot does. It never sees the operator's route or labels (the observation's robot
  velocity therefore carries nothing the force did not cause).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.control.locomotion import LocomotionController, LocoState
from uasc_jax.envs import operator as opm
from uasc_jax.numerics import safe_norm

# |vx|, |vy|, |wz|; a NumPy constant, so that it takes the dtype of what it clips (float64 under x64)
COMMAND_LIMITS = np.asarray(opm.VELOCITY_LIMITS, dtype=np.float32)


@struct.dataclass
class ForceFollowParams:
    k_f: jax.Array  # [2] m/s per N along the sensor's x and y axes
    k_tau: jax.Array  # rad/s per N m of handle yaw torque
    k_fy_w: jax.Array  # rad/s per N of lateral force while walking forward (steering by the handle)
    deadband_n: jax.Array  # forces below this are ignored (N)


def force_follow_params() -> ForceFollowParams:
    return ForceFollowParams(k_f=jnp.array([0.025, 0.02]), k_tau=jnp.asarray(0.5),
                             k_fy_w=jnp.asarray(0.0), deadband_n=jnp.asarray(2.0))


def force_following(p: ForceFollowParams, ft: jax.Array) -> jax.Array:
    """Base command [vx, vy, wz] from the sensor-frame wrench ft [6] (force-only mapping)."""
    f = ft[:2]
    n = safe_norm(f)
    f = f * jnp.clip((n - p.deadband_n) / (n + 1e-6), 0.0, 1.0)
    u = jnp.array([p.k_f[0] * f[0], p.k_f[1] * f[1], p.k_tau * ft[5] + p.k_fy_w * f[1]])
    return jnp.clip(u, -COMMAND_LIMITS, COMMAND_LIMITS)


@struct.dataclass
class WalkerState:
    loco: LocoState
    scale: jax.Array  # force-following gain scale (< 1 lags, > 1 leads the person)
    tau: jax.Array  # response lag of the command (s)
    u: jax.Array  # [3] lagged command
    offset: jax.Array  # [3] slowly varying disagreement (Ornstein-Uhlenbeck)
    rng: jax.Array


class GuidedWalker:
    """Locomotion layer under a perturbed force-following command (intent-data collection)."""

    def __init__(self, env, scale_range=(0.7, 1.3), tau_range=(0.05, 0.5), offset_std=(0.05, 0.03, 0.06),
                 offset_tau_s: float = 1.5, terrain_aware: bool = True):
        self.env = env
        self.loco = LocomotionController(env, terrain_aware=terrain_aware)
        self.scale_range = scale_range
        self.tau_range = tau_range
        self.offset_std = jnp.asarray(offset_std, dtype=jnp.float32)
        self.offset_tau_s = offset_tau_s
        self.ff = force_follow_params()

    def init(self, params, m, view, rng) -> WalkerState:
        k1, k2, k3 = jax.random.split(rng, 3)
        return WalkerState(
            loco=self.loco.init(params, m, view),
            scale=jax.random.uniform(k1, (), minval=self.scale_range[0], maxval=self.scale_range[1]),
            tau=jax.random.uniform(k2, (), minval=self.tau_range[0], maxval=self.tau_range[1]),
            u=jnp.zeros(3),
            offset=jnp.zeros(3),
            rng=k3,
        )

    def plan(self, params, m, cs: WalkerState, view) -> WalkerState:
        dt = 1.0 / self.env.cfg.rates.control_hz
        rng, k = jax.random.split(cs.rng)
        a = dt / self.offset_tau_s
        offset = (1 - a) * cs.offset + jnp.sqrt(2 * a) * self.offset_std * jax.random.normal(k, (3,))
        u_ff = cs.scale * force_following(self.ff, view.ft) + offset
        u = cs.u + dt / (cs.tau + dt) * (u_ff - cs.u)
        u = jnp.clip(u, -COMMAND_LIMITS, COMMAND_LIMITS)
        return cs.replace(loco=self.loco.command(cs.loco, u), u=u, offset=offset, rng=rng)

    def update(self, params, m, cs: WalkerState, view) -> WalkerState:
        return cs.replace(loco=self.loco.update(params, m, cs.loco, view))

    def act(self, params, m, cs: WalkerState, view):
        tau, loco = self.loco.act(params, m, cs.loco, view)
        return tau, cs.replace(loco=loco)

    def record(self, cs: WalkerState):
        return self.loco.record(cs.loco)
