"""Robot-state readouts from MJX data (pure functions of d and static ids)."""

from __future__ import annotations

import jax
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


FRICTION_VEL_RADS = 0.05  # the joint speed over which the friction loss is taken to reach its full value


def dynamics_base_force(m, d, ids: Go2Ids) -> jnp.ndarray:
    """The external force on the trunk [3] (world, N) that the robot's own dynamics imply: what a
    momentum observer reads from the joint torques and the measured motion, independently of the F/T.

    Not in the paper. With r = M(q) qdd + h(q, qd) - tau - tau_passive (the joints' and base's equation
    of motion with the known forces moved to one side), r is the generalised force of the unknown
    external forces: the feet's contact forces and whatever pushes the trunk (the handle). A leg's three
    joint rows see only its own foot's force, r_leg = J_leg^T f_foot, so each f_foot follows from its 3x3
    foot Jacobian (a swing foot gives f ~ 0); the base's translational rows see every force, so the
    trunk's external force is r[0:3] - sum f_foot. The joints' friction loss (0.2 N m, a constraint force
    in MuJoCo, opposing the joint's motion) is moved to the known side as -frictionloss tanh(qd / 0.05
    rad/s): exact for a sliding joint, unknown within +-0.2 N m for a resting one. Contacts off the foot
    points (a knee or the body on an obstacle) and that resting friction are the residual's errors. The fields used (qM,
    qacc, the bias and actuator forces, the kinematics) all come from the same forward pass of the last
    physics step, so they are mutually consistent; qacc is the encoders' and IMU's velocity difference
    over that step (the SensorView's perfect proprioceptive estimator)."""
    from mujoco import mjx  # local: robot.py's other readouts need no MJX

    friction = -m.dof_frictionloss * jnp.tanh(d.qvel / FRICTION_VEL_RADS)
    r = mjx.mul_m(m, d, d.qacc) + d.qfrc_bias - d.qfrc_actuator - d.qfrc_passive - friction
    feet = d.site_xpos[ids.foot_sites] - jnp.array([0.0, 0.0, ids.foot_radius])  # the contact points
    bodies = jnp.asarray(ids.foot_bodies)
    jacp = jax.vmap(lambda p, b: mjx.jac(m, d, p, b)[0])(feet, bodies)  # [4, nv, 3]
    dofs = jnp.asarray(ids.qvel_joints.reshape(4, 3))
    A = jax.vmap(lambda J, di: J[di])(jacp, dofs)  # [4, 3 dofs, 3]: r_leg = A f
    rl = r[dofs]  # [4, 3]
    AtA = jnp.einsum("kdi,kdj->kij", A, A) + 1e-6 * jnp.eye(3)
    f = jnp.linalg.solve(AtA, jnp.einsum("kdi,kd->ki", A, rl)[..., None])[..., 0]
    return r[0:3] - jnp.sum(f, axis=0)
