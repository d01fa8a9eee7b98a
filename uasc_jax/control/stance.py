"""Joint-PD stance controller: holds the home pose (the foundation's stand-in controller)."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from uasc_jax.constants import Go2Ids
from uasc_jax.envs import robot
from uasc_jax.numerics import real


@struct.dataclass
class StanceParams:
    kp: jnp.ndarray  # N m / rad
    kd: jnp.ndarray  # N m s / rad


def stance_params(kp: float = 60.0, kd: float = 3.0) -> StanceParams:
    return StanceParams(kp=jnp.asarray(kp), kd=jnp.asarray(kd))


def pd_torque(q, qd, q_ref, kp, kd, limits):
    """Joint PD torque, clipped to the motor limits."""
    return jnp.clip(kp * (q_ref - q) + kd * (0.0 - qd), -limits, limits)


class StanceController:
    """Implements `uasc_jax.control.base.Controller` with a constant home-pose target."""

    def __init__(self, ids: Go2Ids):
        self.ids = ids
        self.q_home = jnp.asarray(ids.home_qpos[ids.qpos_joints], dtype=real())
        self.limits = jnp.asarray(ids.torque_limits, dtype=real())

    def init(self, params, m, view, rng=None):
        return jnp.zeros(())

    def plan(self, params, m, cs, view):
        return cs

    def update(self, params, m, cs, view):
        return cs

    def act(self, params, m, cs, view):
        d = view.robot
        tau = pd_torque(robot.joint_pos(d, self.ids), robot.joint_vel(d, self.ids), self.q_home,
                        params.kp, params.kd, self.limits)
        return tau, cs

    def record(self, cs):
        return {}

    def command(self, cs, u):
        """The stance controller holds its pose whatever the base command."""
        return cs
