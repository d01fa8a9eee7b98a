"""Synthetic operators: a fixed pool of 10 people who walk a maneuver route holding the handle.

Model (one operator, planar world frame, 500 Hz):

* Route. Each maneuver is a body-frame velocity profile v_ref(phase) of the robot's *reference*
  pose (`route_velocity`), with a smooth onset ramp and per-maneuver velocity limits. The
  operator advances the route phase at rate r in [0, 1]: r drops when the robot lags behind the
  reference grip point (the person waits for the robot) and is 0 while hesitating.
* Hand. The hand aims at the reference grip point plus a lead of `lead_s` seconds of route
  motion (a turn is led sideways by STEER_ARM_M x yaw rate) plus a habitual posture offset
  (drawn per episode, mostly sideways: people walk a little off to one side) that wanders
  slowly (a 1.2 s Ornstein-Uhlenbeck drift, the grip shifting while walking), then adds tremor (band 6-10 Hz), balance corrections (hand excursions that do *not*
  move the body) and, in conflict episodes, pulls against the route. The hand follows its aim
  through a first-order reaction lag `delay_s`.
* Coupling. The handle wrench is arm stiffness/damping between hand and handle grip, plus
  involuntary force disturbances, clipped at F_MAX. It depends on how the robot moves
  (closed loop) and is applied to the robot at the grip site.
* Body. The waist follows the reference path at arm's length behind the grip, so the waist IMU
  shows walking, stopping (hesitation) and turning, but not balance corrections, tremor or
  disturbances: those produce force patterns only motion or context cues disambiguate.

Labels per step (`Labels`): desired speed and yaw rate (the rate-scaled route command, smoothed by
a 0.1 s first-order filter, time-aligned with the person's phase), maneuver class, and an
`ambiguous` flag for transition samples (onset ramp, hesitation, conflict).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.config import MANEUVERS, N_OPERATORS
from uasc_jax.numerics import safe_norm

F_MAX_N = 80.0  # hand-force saturation of a person (N)
LABEL_TAU_S = 0.1  # smoothing of desired-speed/yaw-rate labels
WAIST_TAU_S = 0.3  # the body follows its walking target with this lag
ARM_REACH_M = 0.55  # waist stands this far behind the grip
K_ROT_NM = 3.0  # yaw coupling of the handle torque (N m / rad)
D_ROT_NMS = 0.3
DRIFT_TAU_S = 1.2  # time constant of the hand's slow sideways wandering
STEER_ARM_M = 0.4  # people steer a turn by leading the handle sideways: lateral lead = wz * this

# Velocity limits of the routes, |vx|, |vy|, |wz| (m/s, m/s, rad/s).
VELOCITY_LIMITS = np.array([0.8, 0.3, 0.8])

# Unit route directions per maneuver (body frame), scaled by (v_pref, v_lat, w_bend).
# Rows follow MANEUVERS: forward, backward, leftward, rightward, s_bend.
_ROUTE_DIR = np.array(
    [
        [1.0, 0.0],  # forward: +vx
        [-0.7, 0.0],  # backward: people back up slower
        [0.0, 1.0],  # leftward: +vy
        [0.0, -1.0],  # rightward: -vy
        [0.85, 0.0],  # s_bend: forward while the heading weaves
    ]
)
_ROUTE_BEND = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
assert len(_ROUTE_DIR) == len(MANEUVERS)


@struct.dataclass
class OperatorParams:
    """Parameters of one operator (scalars; a pool stacks them to [N_OPERATORS])."""

    v_pref: jax.Array  # preferred forward speed (m/s)
    v_lat: jax.Array  # preferred sideways speed (m/s)
    w_bend: jax.Array  # S-bend yaw-rate amplitude (rad/s)
    bend_period_s: jax.Array  # S-bend period (s)
    k_arm: jax.Array  # arm stiffness of the handle coupling (N/m)
    d_arm: jax.Array  # arm damping (N s/m)
    lead_s: jax.Array  # how far ahead the hand leads the route (s)
    delay_s: jax.Array  # reaction lag of the hand (s)
    tremor_m: jax.Array  # tremor amplitude (m)
    tremor_hz: jax.Array  # tremor frequency (Hz)
    hesit_rate: jax.Array  # hesitations per second
    hesit_s: jax.Array  # hesitation duration (s)
    balance_rate: jax.Array  # balance corrections per second
    balance_m: jax.Array  # balance-correction hand excursion (m)
    disturb_rate: jax.Array  # involuntary disturbances per second
    disturb_n: jax.Array  # disturbance force (N)
    conflict_rate: jax.Array  # conflicts with the robot's motion per second
    conflict_s: jax.Array  # conflict duration (s)
    wait_gain: jax.Array  # phase slow-down per metre of robot lag (1/m)
    step_hz: jax.Array  # walking cadence (gait bob in the waist IMU)
    posture_m: jax.Array  # habitual hand offset from the grip (walking off to one side, arm angle) (m)


# The pool. Columns as OperatorParams; operators 8 and 9 are the held-out test operators of the
# intent issue (the split is by operator id). Values span calm/tall (0, 3), brisk (1, 5),
# hesitant/elderly-like (2, 7), tremulous (4, 8), unsteady with frequent balance corrections
# (6, 9) and conflict-prone (5, 9) guides.
_POOL = [
    # v_pref v_lat w_bend T_bend k_arm d_arm lead delay tremor t_hz hes_r hes_s bal_r bal_m dis_r dis_n con_r con_s wait step posture
    [0.45, 0.22, 0.55, 5.0, 160, 20, 0.35, 0.12, 0.0015, 7.0, 0.03, 0.8, 0.10, 0.03, 0.05, 10, 0.02, 0.4, 8.0, 1.8, 0.035],
    [0.60, 0.28, 0.65, 4.5, 200, 26, 0.30, 0.08, 0.0010, 8.0, 0.02, 0.6, 0.08, 0.02, 0.08, 12, 0.03, 0.3, 7.0, 2.0, 0.03],
    [0.35, 0.18, 0.45, 6.0, 130, 18, 0.45, 0.22, 0.0020, 6.5, 0.10, 1.2, 0.15, 0.03, 0.05, 8, 0.02, 0.5, 10.0, 1.6, 0.045],
    [0.50, 0.25, 0.50, 5.5, 170, 22, 0.35, 0.10, 0.0012, 7.5, 0.03, 0.7, 0.12, 0.03, 0.10, 10, 0.03, 0.4, 8.0, 1.9, 0.035],
    [0.40, 0.20, 0.55, 5.0, 150, 20, 0.40, 0.15, 0.0040, 9.0, 0.05, 0.9, 0.12, 0.03, 0.06, 9, 0.02, 0.4, 9.0, 1.7, 0.04],
    [0.55, 0.26, 0.60, 4.8, 190, 24, 0.30, 0.10, 0.0015, 8.5, 0.04, 0.7, 0.10, 0.03, 0.12, 14, 0.08, 0.5, 7.5, 1.9, 0.035],
    [0.42, 0.21, 0.50, 5.2, 140, 18, 0.40, 0.18, 0.0020, 7.0, 0.05, 0.9, 0.30, 0.05, 0.15, 12, 0.03, 0.4, 9.0, 1.7, 0.045],
    [0.38, 0.19, 0.48, 5.8, 135, 17, 0.45, 0.20, 0.0018, 6.8, 0.09, 1.1, 0.14, 0.03, 0.06, 9, 0.02, 0.5, 9.5, 1.6, 0.04],
    [0.48, 0.24, 0.58, 5.0, 165, 21, 0.35, 0.14, 0.0035, 9.5, 0.04, 0.8, 0.12, 0.04, 0.08, 11, 0.03, 0.4, 8.5, 1.8, 0.04],
    [0.52, 0.25, 0.62, 4.7, 180, 23, 0.32, 0.12, 0.0020, 8.0, 0.05, 0.8, 0.25, 0.05, 0.12, 14, 0.07, 0.5, 8.0, 1.9, 0.045],
]
assert len(_POOL) == N_OPERATORS


def operator_pool() -> OperatorParams:
    """The 10 operators, each field stacked to [N_OPERATORS]."""
    arr = np.asarray(_POOL, dtype=np.float32).T
    names = [f.name for f in dataclasses.fields(OperatorParams)]
    return OperatorParams(**{n: jnp.asarray(a) for n, a in zip(names, arr)})


def select_operator(pool: OperatorParams, idx) -> OperatorParams:
    return jax.tree_util.tree_map(lambda a: a[idx], pool)


@struct.dataclass
class OperatorState:
    """State of one operator."""

    params: OperatorParams
    maneuver: jax.Array  # int class id
    phase: jax.Array  # route time (s)
    rate: jax.Array  # phase rate r in [0, 1]
    ref: jax.Array  # [3] reference pose x, y, psi of the robot on the route
    hand: jax.Array  # [3] hand position (world)
    hand_vel: jax.Array  # [3]
    waist: jax.Array  # [2] waist position
    waist_vel: jax.Array  # [2]
    heading: jax.Array  # waist heading psi_h
    heading_rate: jax.Array
    hesit_left: jax.Array  # s of hesitation remaining
    balance_left: jax.Array
    balance_offset: jax.Array  # [3]
    disturb_left: jax.Array
    disturb_force: jax.Array  # [3]
    conflict_left: jax.Array
    tremor_phase: jax.Array  # [2]
    posture: jax.Array  # [2] habitual hand offset in the route frame (drawn per episode)
    drift: jax.Array  # [2] slow wandering of the hand about the posture (route frame)
    v_label: jax.Array  # smoothed desired speed label
    w_label: jax.Array  # smoothed desired yaw-rate label


@struct.dataclass
class Labels:
    """Intent labels of one sample."""

    v_d: jax.Array  # desired speed (m/s)
    w_d: jax.Array  # desired yaw rate (rad/s)
    maneuver: jax.Array  # class id, MANEUVERS order
    ambiguous: jax.Array  # transition / hesitation / conflict sample


def ramp(phase, ramp_s: float):
    """Smooth onset 0 -> 1 over ramp_s (cubic smoothstep)."""
    if ramp_s <= 0:
        return jnp.ones_like(phase)
    x = jnp.clip(phase / ramp_s, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def route_velocity(p: OperatorParams, maneuver, phase, ramp_s: float) -> jax.Array:
    """Body-frame reference velocity [vx, vy, wz] of the route at `phase` (velocity-limited)."""
    d = jnp.asarray(_ROUTE_DIR, dtype=jnp.float32)[maneuver]
    bend = jnp.asarray(_ROUTE_BEND, dtype=jnp.float32)[maneuver]
    v = jnp.stack(
        [
            d[0] * p.v_pref,
            d[1] * p.v_lat,
            bend * p.w_bend * jnp.sin(2 * jnp.pi * phase / p.bend_period_s),
        ]
    )
    lim = jnp.asarray(VELOCITY_LIMITS, dtype=jnp.float32)
    return jnp.clip(v, -lim, lim) * ramp(phase, ramp_s)


def _rot2(psi):
    c, s = jnp.cos(psi), jnp.sin(psi)
    return jnp.array([[c, -s], [s, c]])


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def init_operator(
    params: OperatorParams, maneuver, base_pose: jax.Array, grip_world: jax.Array, rng
) -> OperatorState:
    """Operator standing at arm's length behind the handle of a robot at base_pose (x, y, psi)."""
    psi = base_pose[2]
    back = _rot2(psi) @ jnp.array([-ARM_REACH_M, 0.0])
    z = jnp.zeros(())
    k_tremor, k_dir, k_mag = jax.random.split(rng, 3)
    pdir = jax.random.normal(k_dir, (2,)) * jnp.array([0.4, 1.0])
    posture = params.posture_m * jax.random.uniform(k_mag, (), minval=0.5, maxval=1.0) * pdir / (
        jnp.linalg.norm(pdir) + 1e-6)
    return OperatorState(
        params=params,
        maneuver=jnp.asarray(maneuver, jnp.int32),
        phase=z,
        rate=jnp.ones(()),
        ref=base_pose,
        hand=grip_world,
        hand_vel=jnp.zeros(3),
        waist=grip_world[:2] + back,
        waist_vel=jnp.zeros(2),
        heading=psi,
        heading_rate=z,
        hesit_left=z,
        balance_left=z,
        balance_offset=jnp.zeros(3),
        disturb_left=z,
        disturb_force=jnp.zeros(3),
        conflict_left=z,
        tremor_phase=jax.random.uniform(k_tremor, (2,), maxval=2 * jnp.pi),
        posture=posture,
        drift=jnp.zeros(2),
        v_label=z,
        w_label=z,
    )


def _events(op: OperatorState, rng, dt: float):
    """Starts and counts down the stochastic events (hesitation, balance, disturbance, conflict)
    and lets the hand drift slowly (Ornstein-Uhlenbeck, std posture_m, mostly sideways)."""
    p = op.params
    k = jax.random.split(rng, 7)
    a = dt / DRIFT_TAU_S
    drift = (1 - a) * op.drift + jnp.sqrt(2 * a) * p.posture_m * jnp.array([0.4, 1.0]) * jax.random.normal(k[6], (2,))
    u = jax.random.uniform(k[0], (4,))
    start_h = (u[0] < p.hesit_rate * dt) & (op.hesit_left <= 0) & (op.phase > 1.0)
    start_b = (u[1] < p.balance_rate * dt) & (op.balance_left <= 0)
    start_d = (u[2] < p.disturb_rate * dt) & (op.disturb_left <= 0)
    start_c = (u[3] < p.conflict_rate * dt) & (op.conflict_left <= 0) & (op.phase > 1.0)
    # balance corrections: mostly sideways/backward hand excursions, 0.3-0.6 s
    bdir = jax.random.normal(k[1], (3,)) * jnp.array([0.6, 1.0, 0.3])
    boff = p.balance_m * bdir / (jnp.linalg.norm(bdir) + 1e-6)
    dforce = p.disturb_n * jax.random.normal(k[2], (3,)) * jnp.array([1.0, 1.0, 0.4])
    dur_b = jax.random.uniform(k[3], (), minval=0.3, maxval=0.6)
    dur_d = jax.random.uniform(k[4], (), minval=0.1, maxval=0.25)
    return op.replace(
        hesit_left=jnp.where(start_h, p.hesit_s, jnp.maximum(op.hesit_left - dt, 0.0)),
        balance_left=jnp.where(start_b, dur_b, jnp.maximum(op.balance_left - dt, 0.0)),
        balance_offset=jnp.where(start_b, boff, op.balance_offset),
        disturb_left=jnp.where(start_d, dur_d, jnp.maximum(op.disturb_left - dt, 0.0)),
        disturb_force=jnp.where(start_d, dforce, op.disturb_force),
        conflict_left=jnp.where(start_c, p.conflict_s, jnp.maximum(op.conflict_left - dt, 0.0)),
        drift=drift,
    )


def operator_step(
    op: OperatorState,
    grip_pos: jax.Array,
    grip_vel: jax.Array,
    grip_home_z: float,
    grip_body_xy: jax.Array,
    robot_yaw: jax.Array,
    robot_wz: jax.Array,
    rng,
    dt: float,
    ramp_s: float,
):
    """Advances the operator by dt and returns (state, wrench [6] world, at the grip).

    Args:
      grip_pos, grip_vel: [3] world position and velocity of the handle grip.
      grip_home_z: grip height when the robot stands on flat ground (the hand's height).
      grip_body_xy: [2] grip offset in the base frame (for the reference grip point).
      robot_yaw, robot_wz: heading and yaw rate of the robot base.
    """
    p = op.params
    op = _events(op, rng, dt)
    hes = op.hesit_left > 0
    conflict = op.conflict_left > 0
    balance = op.balance_left > 0
    disturb = op.disturb_left > 0

    # reference grip point on the route and the robot's lag behind it
    psi_ref = op.ref[2]
    ref_grip = op.ref[:2] + _rot2(psi_ref) @ grip_body_xy
    lag = safe_norm(ref_grip - grip_pos[:2])
    rate = jnp.clip(1.0 - p.wait_gain * jnp.maximum(lag - 0.05, 0.0), 0.0, 1.0)
    rate = jnp.where(hes, 0.0, rate)
    v_body = route_velocity(p, op.maneuver, op.phase, ramp_s) * rate
    v_world_xy = _rot2(psi_ref) @ v_body[:2]
    ref = op.ref + dt * jnp.array([v_world_xy[0], v_world_xy[1], v_body[2]])
    phase = op.phase + rate * dt

    # hand aim: reference grip + lead (reversed in conflict) + balance excursion + tremor
    steer = _rot2(psi_ref) @ jnp.array([0.0, STEER_ARM_M * v_body[2]])
    lead = p.lead_s * (v_world_xy + steer) * jnp.where(conflict, -1.5, 1.0) + _rot2(psi_ref) @ (op.posture + op.drift)
    tp = op.tremor_phase + 2 * jnp.pi * p.tremor_hz * dt
    tremor = p.tremor_m * jnp.array([jnp.sin(tp[0]), jnp.sin(tp[1]), 0.5 * jnp.sin(tp[0] + tp[1])])
    aim = jnp.concatenate([ref_grip + lead, jnp.array([grip_home_z])])
    aim = aim + jnp.where(balance, op.balance_offset, 0.0) + tremor
    hand_vel = (aim - op.hand) / p.delay_s
    hand = op.hand + dt * hand_vel

    # coupling wrench at the grip (world frame)
    f = p.k_arm * (hand - grip_pos) + p.d_arm * (hand_vel - grip_vel)
    f = f * jnp.array([1.0, 1.0, 0.3])  # the arm is soft vertically
    f = f + jnp.where(disturb, op.disturb_force, 0.0)
    fn = safe_norm(f)
    f = f * jnp.minimum(1.0, F_MAX_N / (fn + 1e-9))

    # waist: walks the reference path at arm's length behind the reference grip
    heading = op.heading + dt * (wrap_angle(psi_ref - op.heading) / WAIST_TAU_S)
    waist_aim = ref_grip + _rot2(psi_ref) @ jnp.array([-ARM_REACH_M, 0.0])
    waist_vel = (waist_aim - op.waist) / WAIST_TAU_S
    waist = op.waist + dt * waist_vel
    heading_rate = wrap_angle(psi_ref - op.heading) / WAIST_TAU_S
    tau_z = K_ROT_NM * wrap_angle(heading - robot_yaw) - D_ROT_NMS * robot_wz
    wrench = jnp.concatenate([f, jnp.array([0.0, 0.0, tau_z])])

    # labels: the person's current command, smoothed (time-aligned with the person's phase)
    a = dt / (LABEL_TAU_S + dt)
    v_label = op.v_label + a * (safe_norm(v_body[:2]) - op.v_label)
    w_label = op.w_label + a * (v_body[2] - op.w_label)
    op = op.replace(
        phase=phase,
        rate=rate,
        ref=ref,
        hand=hand,
        hand_vel=hand_vel,
        waist=waist,
        waist_vel=waist_vel,
        heading=heading,
        heading_rate=heading_rate,
        tremor_phase=tp,
        v_label=v_label,
        w_label=w_label,
    )
    return op, wrench


def labels(op: OperatorState, ramp_s: float) -> Labels:
    """Labels of the current sample."""
    transition = op.phase < ramp_s
    amb = transition | (op.hesit_left > 0) | (op.conflict_left > 0)
    return Labels(v_d=op.v_label, w_d=op.w_label, maneuver=op.maneuver, ambiguous=amb)
