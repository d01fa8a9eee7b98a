"""Robot-state readouts from MJX data (pure functions of d and static ids)."""

from __future__ import annotations

import jax.numpy as jnp

from uasc_jax.constants import Go2Ids
from uasc_jax.numerics import to_heading


def base_pos(d) -> jnp.ndarray:
    return d.qpos[0:3]


def base_quat(d) -> jnp.ndarray:
    return d.qpos[3:7]


def quat_to_mat(q) -> jnp.ndarray:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def base_rot(d) -> jnp.ndarray:
    """Rotation matrix of the base from qpos (current, not lagged by one step)."""
    q = base_quat(d)
    return quat_to_mat(q / (jnp.linalg.norm(q) + 1e-9))


def yaw(d) -> jnp.ndarray:
    R = base_rot(d)
    return jnp.arctan2(R[1, 0], R[0, 0])


def lin_vel_world(d) -> jnp.ndarray:
    """Base linear velocity (free joint: world frame)."""
    return d.qvel[0:3]


def ang_vel_world(d) -> jnp.ndarray:
    """Base angular velocity in the world frame (free joint stores it in the body frame)."""
    return base_rot(d) @ d.qvel[3:6]


def yaw_frame_velocity(d) -> jnp.ndarray:
    """[vx, vy, wz] of the base in its heading frame."""
    v = lin_vel_world(d)
    return jnp.concatenate([to_heading(v[:2], yaw(d)), ang_vel_world(d)[2:3]])


def point_world(d, body_offset) -> jnp.ndarray:
    """World position of a point fixed in the base frame."""
    return base_pos(d) + base_rot(d) @ body_offset


def point_velocity(d, body_offset) -> jnp.ndarray:
    """World velocity of a point fixed in the base frame."""
    return lin_vel_world(d) + jnp.cross(ang_vel_world(d), base_rot(d) @ body_offset)


def up_z(d) -> jnp.ndarray:
    """z component of the base's up axis (1 upright, < 0 upside down)."""
    return base_rot(d)[2, 2]


def foot_pos(d, ids: Go2Ids) -> jnp.ndarray:
    """[4, 3] foot centres (from the last kinematics pass)."""
    return d.site_xpos[ids.foot_sites]


def penetrating_contacts(d, geoms) -> jnp.ndarray:
    """[ncon, k] bool: contact row i of the last collision pass penetrates (dist < 0) and has
    geom geoms[k] as one of its two geoms."""
    c = d._impl.contact
    g = jnp.asarray(geoms)
    on = (c.geom[:, 0:1] == g[None]) | (c.geom[:, 1:2] == g[None])
    return on & (c.dist < 0.0)[:, None]


def foot_contact(d, ids: Go2Ids) -> jnp.ndarray:
    """[4] bool: the foot geom has a penetrating contact in the last collision pass, the
    simulator's counterpart of a foot-contact sensor."""
    return jnp.any(penetrating_contacts(d, ids.foot_geoms), axis=0)


def joint_pos(d, ids: Go2Ids) -> jnp.ndarray:
    return d.qpos[ids.qpos_joints]


def joint_vel(d, ids: Go2Ids) -> jnp.ndarray:
    return d.qvel[ids.qvel_joints]


def motor_torque(tau, qdot, tau_max, w_max: float, knee_frac: float):
    """The torque the joint motors deliver for a command tau [12] at joint speeds qdot [12] (N m).

    Not in the paper, which runs joint torque control at 500 Hz: the Go2's motors, like any motor on a
    fixed bus voltage, give their peak torque tau_max only at low speed. While motoring (tau * qdot > 0)
    the available torque is flat up to the knee speed knee_frac * w_max and falls linearly to zero at the
    no-load speed w_max (30.1 rad/s, the parameter sheet); braking (tau * qdot <= 0) keeps tau_max.
    knee_frac = 1 is a flat limit (MuJoCo's forcerange alone). Returns (delivered torque [12], share of
    the 12 joints whose command was cut)."""
    speed = jnp.abs(qdot)
    span = jnp.maximum(w_max * (1.0 - knee_frac), 1e-6)
    derate = jnp.clip((w_max - speed) / span, 0.0, 1.0)
    lim = jnp.where(tau * qdot > 0.0, tau_max * derate, tau_max)
    out = jnp.clip(tau, -lim, lim)
    return out, jnp.mean((jnp.abs(tau) > lim).astype(out.dtype))

