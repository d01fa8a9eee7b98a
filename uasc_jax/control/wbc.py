"""QP-free whole-body control approximation (eqs. 38-39), admittance (eq. 40), stability margin.

Desired base wrench from a PD on the base motion; contact forces by weighted least squares over
the stance feet, projected onto the friction cone (coefficient from the terrain class);
joint torques tau = -J_c^T lambda + h_legs (eq. 38: the model's bias forces, and on stance legs
k_passive of its joint damping, `joint_torques`), swing legs by
Cartesian PD through the foot Jacobian; all clipped to the torque limits.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from uasc_jax.control.geometry import CCW, polygon_margin
from uasc_jax.numerics import blend, safe_norm

GRAVITY = 9.81


@struct.dataclass
class WbcParams:
    kp_z: jnp.ndarray  # 1/s^2
    kd_z: jnp.ndarray  # 1/s
    kv_xy: jnp.ndarray  # 1/s (planar velocity tracking)
    kp_rot: jnp.ndarray  # 1/s^2
    kd_rot: jnp.ndarray  # 1/s
    kv_yaw: jnp.ndarray  # 1/s
    inertia: jnp.ndarray  # [3] approximate whole-body inertia about the COM (base frame)
    reg: jnp.ndarray  # least-squares regularisation
    fz_min: jnp.ndarray  # N, minimum normal force of a stance foot
    fz_max: jnp.ndarray  # N
    kp_swing: jnp.ndarray  # N/m
    kd_swing: jnp.ndarray  # N s/m
    height_m: jnp.ndarray  # base height above the terrain
    k_ff_int: jnp.ndarray  # feed-forward of the measured interaction force into the wrench
    ki_v: jnp.ndarray  # 1/s, integral gain of planar velocity tracking
    ki_w: jnp.ndarray  # 1/s, integral gain of yaw-rate tracking
    i_max: jnp.ndarray  # [3] anti-windup bound of the error integral (m, m, rad)
    w_moment: jnp.ndarray  # weight of the moment rows against the force rows in the distribution
    # under a sideways handle load the trunk attitude takes priority: kp_rot, kd_rot, w_moment blend
    # towards these values as the lateral force rises to f_brace_n (see `brace_level`, `brace`)
    kp_rot_load: jnp.ndarray
    kd_rot_load: jnp.ndarray
    w_moment_load: jnp.ndarray
    f_brace_n: jnp.ndarray
    brace_release_s: jnp.ndarray
    k_passive: jnp.ndarray  # fraction of the model's passive joint forces (damping) fed forward on stance legs
    # bound of the planar velocity feedback's acceleration demand (m/s^2): during and after a push
    # the base is brought back to the command no harder than this (a trot on its diagonal tips over
    # at about g x half-width / COM height ~ 3 m/s^2 sideways, and the braking ground force adds
    # to the handle pull's roll moment; 50 N lateral pulls, asphalt, 64 envs, falls terrain-aware /
    # nominal: 12 / 9 at 4, 8 / 5 at 3, 3 / 3 at 2)
    a_max_xy: jnp.ndarray
    a_max_pull_xy: jnp.ndarray  # a_max_xy at pull level 1 (`pull_accel_bound`)
    f_pull_n: jnp.ndarray  # handle force where the pull level starts to rise (`pull_hold`)
    f_pull_span_n: jnp.ndarray
    pull_release_s: jnp.ndarray  # time over which the held pull level decays


def wbc_params() -> WbcParams:
    a = jnp.asarray
    return WbcParams(
        kp_z=a(60.0), kd_z=a(12.0), kv_xy=a(15.0), kp_rot=a(250.0), kd_rot=a(15.0), kv_yaw=a(80.0),
        inertia=a([0.07, 0.16, 0.18]), reg=a(1e-3), fz_min=a(5.0), fz_max=a(180.0),
        kp_swing=a(800.0), kd_swing=a(12.0), height_m=a(0.30), k_ff_int=a(1.0),
        ki_v=a(0.8), ki_w=a(1.5), i_max=a([0.15, 0.15, 0.2]), w_moment=a(2.0),
        kp_rot_load=a(800.0), kd_rot_load=a(25.0), w_moment_load=a(40.0), f_brace_n=a(20.0),
        brace_release_s=a(2.0), k_passive=a(0.5), a_max_xy=a(2.0),
        a_max_pull_xy=a(1.0), f_pull_n=a(30.0), f_pull_span_n=a(10.0), pull_release_s=a(2.0),
    )


def held_level(level, prev, dt, release_s):
    """A level in [0, 1] that follows a rise at once and decays linearly over release_s after it."""
    return jnp.maximum(level, prev - dt / release_s)


def brace_level(p: WbcParams, f_lat, prev, dt):
    """Bracing level in [0, 1]: rises at once with the sideways handle load |f_lat| (base frame;
    full at f_brace_n) and decays over brace_release_s after it, so the robot does not brake hard
    out of the drift that a pull left it with. Fore-aft guiding forces do not brace."""
    return held_level(jnp.clip(jnp.abs(f_lat) / p.f_brace_n, 0.0, 1.0), prev, dt, p.brace_release_s)


def pull_hold(p: WbcParams, f_xy, prev, dt):
    """Held fore-aft pull level in [0, 1] from the handle's planar force f_xy (N, base frame, the F/T
    sensor): 0 up to f_pull_n, 1 at f_pull_n + f_pull_span_n, times the force's fore-aft share
    f_x^2 / |f|^2; it rises at once with the force and decays over pull_release_s after it, so the
    base is not braked hard while it still moves with a pull's momentum. Sideways pulls are met by
    wider steps instead (`foothold.FootholdParams.widen_push_m`): under a sustained 38 N lateral pull
    a gentler velocity loop lets the robot drift faster than its steps catch it (2 s, asphalt,
    standing, 64 envs, terrain-aware, pushed steps 20 cm wider on both sides: 12 falls and a 1.87 m
    side-step with the bound lowered for sideways pulls too, against 2 and 1.21 m)."""
    f = safe_norm(f_xy)
    share = f_xy[0] ** 2 / jnp.maximum(f**2, 1e-6)
    return held_level(jnp.clip((f - p.f_pull_n) / p.f_pull_span_n, 0.0, 1.0) * share, prev, dt, p.pull_release_s)


def pull_accel_bound(p: WbcParams, level) -> WbcParams:
    """p with the planar acceleration bound a_max_xy moved towards a_max_pull_xy at pull level `level`
    (`pull_hold`): a robot pulled hard lets the pull carry it and is brought back to the command more
    gently than it tracks the command, so the ground's braking force does not add to the pull's
    tipping moment (50 N backward pulls, rough, 192 envs, seed 5, pushed steps 20 cm wider on both
    sides, falls terrain-aware / nominal: 8 / 6 at 2 m/s^2; 1 m/s^2 held 2 s after a pull: 1 / 1 from
    any planar force, 2 / 2 from its fore-aft share as here, 1 / 2 from the capture point). Triggered by the
    measured force rather than the capture point, which also nears the contacts' edge when the robot
    accelerates to its command (asphalt without pulls: velocity error 0.010 -> 0.048 m/s)."""
    return p.replace(a_max_xy=blend(p.a_max_xy, p.a_max_pull_xy, level))


def brace(p: WbcParams, level) -> WbcParams:
    """Attitude-first gains under a handle load: a sideways pull at the handle height rolls the
    trunk about the diagonal support line of the trot, which only the moment rows (and stiffer
    attitude feedback) resist. Blends linearly to the *_load values as `level` goes to 1."""
    return p.replace(kp_rot=blend(p.kp_rot, p.kp_rot_load, level), kd_rot=blend(p.kd_rot, p.kd_rot_load, level),
                     w_moment=blend(p.w_moment, p.w_moment_load, level))


def skew(v):
    return jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def desired_wrench(p: WbcParams, mass, R, omega_w, v_w, z_err, v_des_w, wz_des):
    """Base wrench [6] (world, about the COM) from the desired base motion (eq. 39, J_b)."""
    a_xy = p.kv_xy * (v_des_w[:2] - v_w[:2])
    a_xy = a_xy * jnp.minimum(1.0, p.a_max_xy / (jnp.sqrt(jnp.sum(a_xy**2) + 1e-12)))
    a_z = p.kp_z * z_err - p.kd_z * v_w[2]
    f = mass * jnp.array([a_xy[0], a_xy[1], a_z + GRAVITY])
    # keep the trunk level: rotation error from R's z axis to world z, plus yaw-rate tracking
    z_b = R[:, 2]
    rot_err = jnp.cross(z_b, jnp.array([0.0, 0.0, 1.0]))
    w_des = jnp.array([0.0, 0.0, wz_des])
    alpha = p.kp_rot * rot_err - p.kd_rot * (omega_w - w_des) * jnp.array([1.0, 1.0, 0.0])
    alpha = alpha + jnp.array([0.0, 0.0, p.kv_yaw * (wz_des - omega_w[2])])
    I_w = R @ jnp.diag(p.inertia) @ R.T
    return jnp.concatenate([f, I_w @ alpha])


def interaction_feedforward(W, f_int_w, tau_int_w, r_grip, k_ff):
    """Removes the measured handle wrench from the wrench the feet must supply: the force and its
    moment about the COM (r_grip: grip relative to the COM), so a pull on the handle neither
    pushes nor yaws/rolls the trunk before the feedback notices."""
    return W - k_ff * jnp.concatenate([f_int_w, jnp.cross(r_grip, f_int_w) + tau_int_w])


def distribute_forces(W, r_feet, stance, mu, p: WbcParams):  # eqs. (38)-(39), QP-free
    """Contact forces [4, 3] reproducing wrench W [6] over stance feet, friction-cone projected.

    Weighted least squares lambda = G^T (G G^T + reg I)^-1 W over the stance columns of the grasp
    map G = [I ...; [r_i]x ...]; then each stance force is projected onto its cone
    (fz in [fz_min, fz_max], |f_t| <= mu fz). Returns (forces, residual norm of the wrench).
    """
    stance_f = stance.astype(W.dtype)
    cols = []
    for i in range(4):
        Gi = jnp.concatenate([jnp.eye(3), skew(r_feet[i])], 0) * stance_f[i]
        cols.append(Gi)
    G = jnp.concatenate(cols, 1)  # [6, 12]
    scale = jnp.concatenate([jnp.ones(3), jnp.full(3, p.w_moment)])  # moment rows vs force rows
    Gs = G * scale[:, None]
    Ws = W * scale
    # float32 dots whatever JAX's default matmul precision: with two feet in stance A is singular but for
    # reg (no moment about the line through them), A^-1 Ws carries a component of order |Ws| / reg that
    # Gs^T cancels only in float32. With TF32 operands (JAX's default on an H100) the forces of 200
    # random trot stances erred by 0.98 N (median; up to 7.5 N, |A^-1 Ws| up to 2.6e4) against 0.02 N
    # (up to 0.06) with four feet, and the Table II protocol fell from 96 % to 73 % success with these two
    # dots alone rounded (docs/gpu.md, "TF32 and the whole-body control")
    hi = jax.lax.Precision.HIGHEST
    A = jnp.matmul(Gs, Gs.T, precision=hi) + p.reg * jnp.eye(6)
    lam = jnp.matmul(Gs.T, jnp.linalg.solve(A, Ws), precision=hi)
    f = lam.reshape(4, 3)
    f = project_friction_cone(f, mu, p.fz_min, p.fz_max) * stance_f[:, None]
    resid = safe_norm((G @ f.reshape(-1) - W)[:3])
    return f, resid


def project_friction_cone(f, mu, fz_min, fz_max):
    """Projects forces [..., 3] onto {fz in [fz_min, fz_max], ||f_t|| <= mu fz}."""
    fz = jnp.clip(f[..., 2], fz_min, fz_max)
    ft = f[..., :2]
    n = safe_norm(ft, axis=-1, keepdims=True)
    ft = ft * jnp.minimum(1.0, (mu * fz)[..., None] / (n + 1e-9))
    return jnp.concatenate([ft, fz[..., None]], -1)


def admittance(f_int_xy, f_dot_xy, gamma, eta, k_a, d_a):  # eq. (40)
    """Delta x_dot_b = K_a f_int + D_a f_dot_int with K_a = k_a gamma (1 - eta) I."""
    K_a = k_a * gamma * (1.0 - eta)
    return K_a * f_int_xy + d_a * f_dot_xy


def capture_point(com_xy, com_vel_xy, com_height):
    """Instantaneous capture point of the linear inverted pendulum."""
    return com_xy + com_vel_xy * jnp.sqrt(com_height / GRAVITY)


def stability_margin(feet_xy, com_xy, com_vel_xy, com_height):
    """d_stab (m): margin of the instantaneous capture point inside the support polygon."""
    return polygon_margin(feet_xy[CCW], capture_point(com_xy, com_vel_xy, com_height))


def joint_torques(J_leg, F, bias, passive, stance, k_passive):  # eq. (38)
    """tau [12] = J_leg^T F + h: each leg's foot force F [4, 3] (stance: minus its contact force;
    swing: the Cartesian PD) through its foot Jacobian rows J_leg [4, 3 dofs, 3], plus the bias
    forces and, on stance legs, minus k_passive times the passive joint forces (the model's joint
    damping). Uncompensated, that damping was a drag the velocity loop under-tracked: with no
    integral the robot made 0.63 m/s of a 0.78 m/s command on asphalt (m kv_xy 0.15 m/s ~ 34 N).
    Swing legs keep their damping (their PD relies on it); k_passive 1 made stance feet slip
    (slip rate 0.19 against 0.01 at 0.5 in that sweep)."""
    tau = jnp.einsum("idj,ij->id", J_leg, F).reshape(-1)
    return tau + bias - jnp.repeat(stance.astype(tau.dtype), 3) * k_passive * passive


def clip_torque(tau, limits):
    return jnp.clip(tau, -limits, limits)


def leg_jacobians(m, d, foot_bodies, foot_pos):
    """Translational Jacobians [4, nv, 3] of the foot points (mjx.jac over the 4 feet)."""
    return jax.vmap(lambda p, b: mjx.jac(m, d, p, b)[0])(foot_pos, foot_bodies)


FRICTION_VEL_RADS = 0.05  # the joint speed over which the friction loss is taken to reach its full value


def dynamics_base_force(m, d, ids) -> jnp.ndarray:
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
    friction = -m.dof_frictionloss * jnp.tanh(d.qvel / FRICTION_VEL_RADS)
    r = mjx.mul_m(m, d, d.qacc) + d.qfrc_bias - d.qfrc_actuator - d.qfrc_passive - friction
    feet = d.site_xpos[ids.foot_sites] - jnp.array([0.0, 0.0, ids.foot_radius])  # the contact points
    jacp = leg_jacobians(m, d, jnp.asarray(ids.foot_bodies), feet)  # [4, nv, 3]
    dofs = jnp.asarray(ids.qvel_joints.reshape(4, 3))
    A = jax.vmap(lambda J, di: J[di])(jacp, dofs)  # [4, 3 dofs, 3]: r_leg = A f
    rl = r[dofs]  # [4, 3]
    AtA = jnp.einsum("kdi,kdj->kij", A, A) + 1e-6 * jnp.eye(3)
    f = jnp.linalg.solve(AtA, jnp.einsum("kdi,kd->ki", A, rl)[..., None])[..., 0]
    return r[0:3] - jnp.sum(f, axis=0)
