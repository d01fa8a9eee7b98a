"""The locomotion realisation layer (paper Sec. V) as a rollout controller.

100 Hz `update`: gait parameters (eqs. 30-32) and footholds (eqs. 34-37) for every leg.
500 Hz `act`: phase and contact schedule (eq. 29), swing tracking, QP-free WBC (eqs. 38-39) with
admittance (eq. 40), slip and stability bookkeeping. The base command u (eq. 2) and the shared
control's gamma/eta come in through `command` / `set_authority_inputs` (or a wrapping
controller's `plan`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from uasc_jax.constants import Go2Ids
from uasc_jax.control import foothold as fh
from uasc_jax.control import gait, wbc
from uasc_jax.envs import robot, terrain
from uasc_jax.envs.go2_model import max_joint_speed
from uasc_jax.numerics import from_heading, real, safe_norm, to_heading

SLIP_SPEED_MS = 0.12  # a stance foot moving faster than this is slipping
SLIP_DIST_M = 0.02  # a support phase with more slip travel than this counts as slipped
FALLBACK_S = 1.0  # conservative-trot duration after an infeasible distribution
FALLBACK_SCALE = 0.5  # reduced velocity limits of the conservative trot
INFEASIBLE_FRACTION = 0.5  # residual above this fraction of m g = infeasible


def contact_point_velocity(v_centre, omega, radius):
    """Horizontal velocity [..., 2] of the ground-contact point of a sphere foot: the centre's
    velocity v_centre [..., 3] plus omega x (-radius z) for the foot's angular velocity omega [..., 3].
    A foot that rolls (the calf turning over a stationary contact) moves its centre at omega r but
    does not slide; slip is the contact point moving."""
    return v_centre[..., :2] - radius * jnp.stack([omega[..., 1], -omega[..., 0]], -1)


@struct.dataclass
class LocoParams:
    gait: gait.GaitParams
    foothold: fh.FootholdParams
    wbc: wbc.WbcParams
    k_a: jnp.ndarray  # eq. (40) admittance gain, m/s per N
    d_a: jnp.ndarray  # eq. (40) force-rate gain, m/s per N/s
    # 1: terrain-aware footholds (eqs. 35-37); 0: nominal tracking (eq. 34 only, UASC-w/o-TFA). A
    # value, not a flag, so the methods of one batch differ in parameters and share one compile
    terrain_aware: jnp.ndarray


def loco_params() -> LocoParams:
    # d_a 0: the F/T derivative of a handle pull's onset/release (a 25 N step is ~2500 N/s through
    # the 8 Hz filter) made 0.0002 m/s per N/s a 0.5 m/s velocity jump (25 N pull, 64 envs: 7 falls
    # with 0.0002, 4 with 0, before the bracing retune); eq. (40)'s D_a term stays, as a tunable gain
    return LocoParams(gait=gait.gait_params(), foothold=fh.foothold_params(), wbc=wbc.wbc_params(),
                      k_a=jnp.asarray(0.004), d_a=jnp.asarray(0.0), terrain_aware=jnp.asarray(1.0))


def override_loco_params(p: LocoParams, spec: str) -> LocoParams:
    """p with the comma-separated `group.field=value` overrides of spec (groups gait / foothold / wbc,
    or `loco` for LocoParams' own fields), each value a strong float32; an unknown name is a ValueError."""
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        group, _, name = key.partition(".")
        if not value or not name:
            raise ValueError(f"override {item!r}: expected group.field=value")
        sub = p if group == "loco" else getattr(p, group, None)
        if sub is None or not hasattr(sub, name):
            raise ValueError(f"override {key!r}: no such locomotion parameter")
        v = jnp.float32(float(value))
        p = p.replace(**{name: v}) if group == "loco" else p.replace(**{group: sub.replace(**{name: v})})
    return p


@struct.dataclass
class LocoState:
    command: jax.Array  # [3] u_k (eq. 2), heading frame
    gamma: jax.Array  # intent confidence in [0, 1]
    eta: jax.Array  # locomotion risk in [0, 1]
    phase: jax.Array
    f_g: jax.Array
    zeta: jax.Array
    swing_start: jax.Array  # [4, 3]
    target: jax.Array  # [4, 3] footholds
    apex: jax.Array
    chi_prev: jax.Array  # [4] bool
    fallback_left: jax.Array
    n_infeasible: jax.Array
    slip_acc: jax.Array  # [4]
    support_phases: jax.Array  # [4]
    slip_phases: jax.Array  # [4]
    slip_run: jax.Array  # [4] consecutive slipped support phases of each leg (now)
    max_slip_run: jax.Array  # the longest such run of any leg so far
    d_stab: jax.Array  # latest margin (m) on the planned polygon (stance feet + swing targets)
    d_stab_contact: jax.Array  # latest margin (m) on the polygon of the feet's actual contacts
    last_contact: jax.Array  # [4, 3] where each foot last touched the ground (foot-contact switch)
    max_tau: jax.Array  # largest |tau| / limit so far
    max_qdot: jax.Array  # largest |joint speed| / the motors' max_joint_speed so far
    wbc_residual: jax.Array  # force residual (N) of the last contact-force distribution
    v_int: jax.Array  # [3] integral of the (vx, vy, wz) tracking error, heading frame (PI tracking)
    brace: jax.Array  # bracing level in [0, 1] (wbc.brace_level)
    pull: jax.Array  # held pull level in [0, 1] (wbc.pull_hold)


class LocomotionController:
    """Gait + footholds + QP-free WBC + admittance. `terrain_aware=False` is nominal foothold
    tracking (eq. 34 only: the UASC-w/o-TFA baseline); `smooth=True` the soft-argmin selection."""

    def __init__(self, env, terrain_aware: bool = True, smooth: bool = False):
        self.env = env
        self.ids: Go2Ids = env.ids
        self.tg = env.tg
        self.tc = env.cfg.terrain
        self.dt = env.cfg.rates.dt
        self.terrain_aware = terrain_aware
        self.smooth = smooth
        ids = self.ids
        self.limits = jnp.asarray(ids.torque_limits, dtype=real())
        self.max_joint_speed = max_joint_speed()
        self.mass = float(ids.total_mass)
        hip = env.mj_model.body_pos[ids.hip_bodies]  # [4, 3] in the base frame
        thigh = env.mj_model.body_pos[ids.thigh_bodies]
        self.hip_body = jnp.asarray(hip[:, :2], dtype=real())
        self.r_ref = jnp.asarray(thigh[:, :2] * jnp.array([0.0, 1.0]), dtype=real())
        self.dofs = jnp.asarray(ids.qvel_joints.reshape(4, 3))
        self.grip_body = env.grip_body

    # ---- controller interface --------------------------------------------------------------

    def init(self, params: LocoParams, m, view, rng=None) -> LocoState:
        d = view.robot
        feet = robot.foot_pos(d, self.ids)
        z = jnp.zeros(())
        margin = wbc.polygon_margin(feet[wbc.CCW, :2], d.subtree_com[self.ids.base_body, :2])
        return LocoState(
            command=jnp.zeros(3), gamma=jnp.ones(()), eta=z, phase=z,
            f_g=params.gait.f0_hz, zeta=params.gait.zeta0, swing_start=feet, target=feet,
            apex=params.foothold.clearance_m, chi_prev=jnp.ones(4, bool), fallback_left=z,
            n_infeasible=jnp.zeros((), jnp.int32), slip_acc=jnp.zeros(4),
            support_phases=jnp.zeros(4, jnp.int32), slip_phases=jnp.zeros(4, jnp.int32),
            slip_run=jnp.zeros(4, jnp.int32), max_slip_run=jnp.zeros((), jnp.int32),
            d_stab=margin, d_stab_contact=margin, last_contact=feet, max_tau=z, max_qdot=z, wbc_residual=z, v_int=jnp.zeros(3), brace=z,
            pull=z,
        )

    def command(self, cs: LocoState, u) -> LocoState:
        return cs.replace(command=jnp.asarray(u, dtype=real()))

    def set_authority_inputs(self, cs: LocoState, gamma, eta) -> LocoState:
        return cs.replace(gamma=gamma, eta=eta)

    def plan(self, params, m, cs, view):
        return cs

    def effective_command(self, cs: LocoState):
        scale = jnp.where(cs.fallback_left > 0, FALLBACK_SCALE, 1.0)
        return cs.command * scale

    def update(self, params: LocoParams, m, cs: LocoState, view) -> LocoState:
        """100 Hz: gait parameters and footholds."""
        d = view.robot
        u = self.effective_command(cs)
        f_w = robot.base_rot(d) @ view.ft[:3]
        # push recovery: how far the capture point has left the feet's actual contacts
        com = d.subtree_com[self.ids.base_body]
        v = robot.lin_vel_world(d)
        base_xy = robot.base_pos(d)[:2]
        z0 = terrain.height(m, self.tg, base_xy)
        com_h = jnp.maximum(com[2] - z0, 0.05)
        icp = wbc.capture_point(com[:2], v[:2], com_h)
        # d_stab of eq. (20) and Sec. VI-D: the capture point's margin in the polygon of the ground
        # contacts the feet actually made (a stance foot where it stands, a swinging foot where it
        # last touched down, from the foot-contact switches); it also sets the push level
        d_contact = wbc.polygon_margin(cs.last_contact[wbc.CCW, :2], icp)
        push = fh.push_level(params.foothold, d_contact)
        fg = gait.push_frequency(params.gait, gait.gait_frequency(params.gait, safe_norm(u), cs.eta), push)
        zeta = gait.duty_factor(params.gait, cs.eta, safe_norm(f_w), view.ft[1]) + params.gait.k_zeta_push * push
        zeta = jnp.minimum(zeta, params.gait.zeta_max)
        t_stance = zeta / fg
        _, s_sw = gait.contact_schedule(cs.phase, zeta)
        t_step = (1.0 - s_sw) * gait.swing_duration(fg, zeta) + 0.5 * t_stance
        yaw = robot.yaw(d)
        hip_xy = d.xpos[self.ids.hip_bodies][:, :2]
        v_cmd_w = from_heading(u[:2], yaw)
        v_err = v[:2] - v_cmd_w
        side = jnp.sign(self.r_ref[:, 1])
        widen = fh.push_widening(params.foothold, push, side, view.ft[:2])
        r_ref = self.r_ref + jnp.stack([jnp.zeros(4), side * widen], -1)
        p_nom = fh.nominal_foothold(hip_xy, yaw, r_ref, u, t_step, params.foothold.k_fb, v_err, self.hip_body)
        lever_h = robot.point_world(d, self.grip_body)[2] - z0  # the handle's grip above the ground
        p_nom = p_nom + fh.capture_offset(params.foothold, push, v_err, com_h, params.foothold.k_fb, f_w[:2], self.mass,
                                          lever_h)
        mp = view.tmap
        samp = lambda field, xy: fh.map_sample(mp, field, xy, yaw, base_xy, self.tc.map_res_m,  # noqa: E731
                                               self.tc.map_ahead_m, self.tc.map_cells)
        unsafe_field = fh.unsafe_terrain(mp, terrain.ground_friction(m, self.tg), params.foothold.k_slick)
        # stance feet where they are, swing feet where they will land (support polygon, d_stab)
        chi, s_now = gait.contact_schedule(cs.phase, cs.zeta)
        feet = robot.foot_pos(d, self.ids)
        if self.terrain_aware:
            eps = 0.05
            ex, ey = jnp.array([eps, 0.0]), jnp.array([0.0, eps])
            grad = jnp.stack([samp(unsafe_field, p_nom + ex) - samp(unsafe_field, p_nom - ex),
                              samp(unsafe_field, p_nom + ey) - samp(unsafe_field, p_nom - ey)], -1) / (2 * eps)
            p_bias = fh.biased_foothold(p_nom, f_w[:2], grad, params.foothold.k_int, params.foothold.k_eta)
            cands = p_bias[:, None, :] + jnp.asarray(fh.CANDIDATE_OFFSETS)[None]  # [4, K, 2]
            others = jnp.where(chi[:, None], feet[:, :2], p_nom)

            def pick(c_i, pb_i, hip_i, leg):
                cost = fh.foothold_cost(c_i, pb_i, hip_i, icp, others, leg, samp(unsafe_field, c_i),
                                        params.foothold)
                return fh.select_foothold(cost, c_i, self.smooth, params.foothold.temperature)

            p_opt = jax.vmap(pick)(cands, p_bias, hip_xy, jnp.arange(4))
            p_xy = jnp.where(params.terrain_aware > 0.5, p_opt, p_nom)
        else:
            p_xy = p_nom
        p_xy = fh.no_crossing(p_xy, base_xy, yaw, side, params.foothold.cross_min_m)
        p_z = samp(mp.h, p_xy) + z0 + self.ids.foot_radius
        target = fh.hold_late_swing(jnp.concatenate([p_xy, p_z[:, None]], -1), cs.target, chi, s_now,
                                    fh.push_latch(params.foothold, push))
        rough = jnp.clip(mp.h.max() - mp.h.min(), 0.0, 0.08)
        apex = params.foothold.clearance_m + params.foothold.k_clear * rough * (1.0 - 0.5 * cs.eta)
        poly = jnp.where(chi[:, None], feet[:, :2], target[:, :2])
        d_stab = wbc.polygon_margin(poly[wbc.CCW], icp)  # = wbc.stability_margin at this COM state
        # The planned polygon (swing feet at their targets) is what the footholds optimise; it runs
        # ahead of the realised one (d_contact, above) by half a step, and at speed the capture point
        # sits nearer its front edge.
        return cs.replace(f_g=fg, zeta=zeta, target=target, apex=apex, d_stab=d_stab, d_stab_contact=d_contact,
                          fallback_left=jnp.maximum(cs.fallback_left - 0.01, 0.0))

    def act(self, params: LocoParams, m, cs: LocoState, view):
        """500 Hz: contact schedule, swing and stance torques."""
        d = view.robot
        p = params.wbc
        phase = gait.advance_phase(cs.phase, cs.f_g, self.dt)
        chi, s = gait.contact_schedule(phase, cs.zeta)
        feet = robot.foot_pos(d, self.ids)
        J = wbc.leg_jacobians(m, d, jnp.asarray(self.ids.foot_bodies), feet)  # [4, nv, 3]
        foot_vel = jnp.einsum("inj,n->ij", J, d.qvel)
        lift = (~chi) & cs.chi_prev
        swing_start = jnp.where(lift[:, None], feet, cs.swing_start)
        t_swing = gait.swing_duration(cs.f_g, cs.zeta)
        p_des = jax.vmap(fh.swing_point, in_axes=(0, 0, 0, None))(swing_start, cs.target, s, cs.apex)
        v_des = jax.vmap(fh.swing_velocity, in_axes=(0, 0, 0, None, None))(swing_start, cs.target, s, cs.apex, t_swing)
        F_swing = p.kp_swing * (p_des - feet) + p.kd_swing * (v_des - foot_vel)

        R = robot.base_rot(d)
        v_w = robot.lin_vel_world(d)
        omega = robot.ang_vel_world(d)
        u = self.effective_command(cs)
        yaw = robot.yaw(d)
        f_w = R @ view.ft[:3]
        fdot_w = R @ view.ft_dot[:3]
        brace = wbc.brace_level(p, view.ft[1], cs.brace, self.dt)
        p = wbc.brace(p, brace)
        pull = wbc.pull_hold(p, view.ft[:2], cs.pull, self.dt)
        p = wbc.pull_accel_bound(p, pull)
        dv = wbc.admittance(f_w[:2], fdot_w[:2], cs.gamma, cs.eta, params.k_a, params.d_a)  # eq. (40)
        v_des_xy = from_heading(u[:2], yaw) + dv
        # PI tracking: the integral of the heading-frame error removes the steady under-tracking that
        # a pure velocity PD leaves after the damping feed-forward (wbc.joint_torques): touchdown losses
        e_h = jnp.concatenate([to_heading(v_des_xy - v_w[:2], yaw), (u[2] - omega[2])[None]])
        # slip-aware anti-windup: while a stance foot slips the deficit is lost traction, and pushing
        # harder (a growing integral) only makes the feet slide further, so the integral holds
        spd = safe_norm(contact_point_velocity(foot_vel, d.cvel[self.ids.foot_bodies, :3], self.ids.foot_radius),
                        axis=-1)
        # in contact, not merely near the ground: a foot within a few mm of the surface that has
        # not landed yet moves at swing speed (rough, 16 envs x 7 s: 4.9 of 6.5 m of "slip" travel
        # under a 5 mm height band had no contact force)
        touching = robot.foot_contact(d, self.ids)
        slipping = chi & touching & (spd > SLIP_SPEED_MS)
        hold = jnp.where(jnp.any(slipping), 0.0, 1.0)
        v_int = jnp.clip(cs.v_int + hold * self.dt * e_h, -p.i_max, p.i_max)
        b = p.ki_v * v_int
        v_des_w = jnp.concatenate([v_des_xy + from_heading(b[:2], yaw), jnp.zeros(1)])
        wz_des = u[2] + p.ki_w * v_int[2]
        chi_f = chi.astype(real())
        n_st = jnp.maximum(jnp.sum(chi_f), 1.0)
        ground = jnp.sum(chi_f * (feet[:, 2] - self.ids.foot_radius)) / n_st
        z_err = ground + p.height_m - robot.base_pos(d)[2]
        W = wbc.desired_wrench(p, self.mass, R, omega, v_w, z_err, v_des_w, wz_des)
        com = d.subtree_com[self.ids.base_body]
        grip = robot.point_world(d, self.grip_body)
        W = wbc.interaction_feedforward(W, f_w, R @ view.ft[3:], grip - com, p.k_ff_int)
        mu = terrain.ground_friction(m, self.tg)
        f_c, resid = wbc.distribute_forces(W, feet - com, chi, mu * 0.9, p)
        infeasible = resid > INFEASIBLE_FRACTION * self.mass * wbc.GRAVITY
        F = jnp.where(chi[:, None], -f_c, F_swing)  # force each leg applies at its foot
        J_leg = jax.vmap(lambda Ji, di: Ji[di])(J, self.dofs)  # [4, 3 dofs, 3]
        j = self.ids.qvel_joints
        tau = wbc.joint_torques(J_leg, F, d.qfrc_bias[j], d.qfrc_passive[j], chi, p.k_passive)
        ratio = jnp.max(jnp.abs(tau) / self.limits)
        tau = wbc.clip_torque(tau, self.limits)

        # slip bookkeeping per support phase
        slip_acc = cs.slip_acc + jnp.where(slipping, spd * self.dt, 0.0)
        ended = cs.chi_prev & (~chi)
        slipped = ended & (slip_acc > SLIP_DIST_M)
        slip_run = jnp.where(ended, jnp.where(slipped, cs.slip_run + 1, 0), cs.slip_run)
        cs = cs.replace(
            phase=phase, swing_start=swing_start, chi_prev=chi,
            last_contact=jnp.where(touching[:, None], feet, cs.last_contact),
            fallback_left=jnp.where(infeasible, FALLBACK_S, cs.fallback_left),
            n_infeasible=cs.n_infeasible + infeasible.astype(jnp.int32),
            slip_acc=jnp.where(ended, 0.0, slip_acc),
            support_phases=cs.support_phases + ended.astype(jnp.int32),
            slip_phases=cs.slip_phases + slipped.astype(jnp.int32),
            slip_run=slip_run,
            max_slip_run=jnp.maximum(cs.max_slip_run, jnp.max(slip_run)),
            max_tau=jnp.maximum(cs.max_tau, ratio),
            max_qdot=jnp.maximum(cs.max_qdot, jnp.max(jnp.abs(d.qvel[j])) / self.max_joint_speed),
            wbc_residual=resid,
            v_int=v_int,
            brace=brace,
            pull=pull,
        )
        return tau, cs

    def record(self, cs: LocoState):
        return {"command": self.effective_command(cs), "d_stab": cs.d_stab, "d_stab_contact": cs.d_stab_contact,
                "zeta": cs.zeta,
                "f_g": cs.f_g, "wbc_residual": cs.wbc_residual,
                "slip_phases": cs.slip_phases.sum(), "support_phases": cs.support_phases.sum(),
                "max_slip_run": cs.max_slip_run, "max_tau": cs.max_tau,
                "max_qdot": cs.max_qdot}
