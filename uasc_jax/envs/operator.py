"""Synthetic operators: a person who walks with the robot, holding its handle (paper Sec. III).

One operator, planar world frame, advanced at 500 Hz by `operator_step`:

* Intent. A trial is a *schedule* of segments (`Schedule`): standing, one of the five maneuvers
  (forward, backward, leftward, rightward, S-bend), stops and restarts. The person's intended
  velocity u_int (route frame: vx, vy, wz) moves toward the segment's velocity with the person's
  own transition time constant; the intended heading integrates its yaw rate. Hesitations stop
  the intent briefly.
* Body. The waist walks by itself: it moves at the intended velocity scaled by a rate r that drops
  when the robot lags (the handle is closer than the person's comfortable reach along the walking
  direction: the person waits), and it follows the handle when it is displaced (a person steps
  after, or around, a robot that moves off). Human gait rides on top: the stepping phase advances
  at the person's cadence while walking; the trunk's fore-aft velocity oscillates at the step
  frequency, it sways sideways at half the cadence and it bobs vertically by the inverted-pendulum
  excursion of the step (COM rise L^2 / (8 l_leg), Zijlstra & Hof 2003) plus the heel-strike
  impact (HEEL_STRIKE_MS2 at the step frequency).
* Hand. The hand aims at the person's comfortable grip place (reach ahead of the waist, a lateral
  grip offset by handedness) plus a lead along the intended motion, a steering lead in turns, a
  habitual posture offset that wanders slowly, balance corrections (the hand moves, the body does
  not), tremor and, in conflict episodes, a pull against the intent; it follows its aim through
  the person's reaction lag.
* Coupling. The handle wrench is the arm's stiffness/damping between hand and grip, plus
  involuntary disturbances (small jerks, and rarer stumbles of 33-50 N), clipped at F_MAX_N.

Labels (`Labels`) per sample: the segment's class (a standing segment carries the class of the
maneuver that follows it), desired speed and yaw rate (the segment's, zero while hesitating,
smoothed 0.1 s), and `ambiguous` for standing, the first TRANSITION_S of every segment,
hesitation, conflict and stumbles. Labels and the operator's state are ground truth for metrics:
no controller sees them (see `uasc_jax.envs.sensors` for what the robot reads).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.config import MANEUVERS
from uasc_jax.envs import population as popm
from uasc_jax.numerics import from_heading, real, safe_norm

N_OPERATORS = popm.N_OPERATORS
N_POOL = popm.N_POOL
F_MAX_N = 80.0  # hand-force saturation of a person (N)
LABEL_TAU_S = 0.1  # smoothing of desired-speed/yaw-rate labels
WAIST_TAU_S = 0.3  # the waist heading follows the intended heading with this lag
BODY_TAU_S = 0.25  # walking-velocity response of the body (s)
K_KEEP = 1.5  # the body follows a displaced handle (1/s per m of reach error)
# A robot that strays off the person's path is led back: the hand moves toward the path by this
# fraction of its distance from where the person means it to be (`guide_error`), at most
# GUIDE_MAX_M (0.2 m x 170 N/m: 34 N along the arm)
K_GUIDE = 1.0
GUIDE_MAX_M = 0.2
GUIDE_LAG_M = 0.1  # a robot lagging along the walk is tugged only beyond this (`guide_error`)
# People do not keep pushing or pulling hard to walk: above F_COMFORT_N of handle force the person
# slows, and stands at F_COMFORT_N + F_SPAN_N (above the leading force of steady walking; FOG's mean
# force on the real robot: 11.6 N, Table II)
F_COMFORT_N = 20.0
F_SPAN_N = 15.0
# Uneven ground under the person's own feet (`terrain.unevenness` at the waist, mapped to g in [0, 1]
# between ROUGH_G0 (asphalt reads ~0.1) and ROUGH_G1): people walking on irregular surfaces walk
# slower, with more variable steps and more trunk and balance corrections (Menz, Lord & Fitzpatrick
# 2003, Gait & Posture 18:35-46; Marigold & Patla 2008). Here: the walking speed x (1 - ROUGH_SLOW g),
# the rates of balance corrections, hesitations and stumbles x (1 + ROUGH_EVENTS g). Table III's force-only
# accuracy (79.3 +- 4 on held-out people) bounds them: the force-only model's held-out accuracy was 68 % at
# x(3, 2, 2) with ROUGH_SLOW 0.25, 73.7 % at x(2, 1, 1) and 73.9 % at x(1, 0.5, 0.5) (rough 71.6, blocks 65.6,
# the other terrains 75-78 %).
ROUGH_G0, ROUGH_G1 = 0.15, 0.5
ROUGH_SLOW = 0.1
ROUGH_EVENTS = (1.0, 0.25, 0.25)  # balance corrections, hesitations, stumbles
K_ROT_NM = 3.0  # yaw coupling of the handle torque (N m / rad)
D_ROT_NMS = 0.3
DRIFT_TAU_S = 1.2  # time constant of the hand's slow wandering about the posture
STEER_ARM_M = 0.4  # people steer a turn by leading the handle sideways: lateral lead = wz * this
ARM_MASS_KG = 2.0  # effective hand/forearm mass for the arm damping (d = 2 zeta sqrt(k m))
SHOULDER_PER_HEIGHT = 0.13  # half the biacromial width / stature (Drillis & Contini 1966)
THORAX_COUNTER = 0.7  # thorax counter-rotation / pelvic rotation
REACH_PER_HEIGHT = 0.30  # waist-to-grip horizontal reach of a relaxed guiding arm / stature
LEG_PER_HEIGHT = 0.53  # leg (hip) length / stature (Drillis & Contini 1966)
WALKING_SPEED_MS = 0.12  # below this the person is standing (no stepping)
HEEL_STRIKE_MS2 = 1.0  # vertical trunk acceleration of the heel strikes at the step frequency (m/s^2)
TRANSITION_S = 0.8  # the first 0.8 s of a segment are transition (ambiguous) samples
N_SEGMENTS = 6  # segments per schedule
STAND = -1  # segment class id of standing

# Velocity limits of the routes, |vx|, |vy|, |wz| (m/s, m/s, rad/s).
VELOCITY_LIMITS = np.array([0.8, 0.3, 0.8])

# Unit route directions per maneuver (route frame), scaled by (v_pref, v_lat, w_bend).
# Rows follow MANEUVERS: forward, backward, leftward, rightward, s_bend.
_ROUTE_DIR = np.array([[1.0, 0.0], [-0.7, 0.0], [0.0, 1.0], [0.0, -1.0], [0.85, 0.0]])
_ROUTE_BEND = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
assert len(_ROUTE_DIR) == len(MANEUVERS)

_FIELDS = tuple(popm.POPULATION)


@struct.dataclass
class OperatorParams:
    """One operator (scalars; a pool stacks them to [N_POOL]). Units: m, s, Hz, N, N/m, rad."""

    height_m: jax.Array  # stature (m)
    v_pref: jax.Array  # preferred guided walking speed (m/s)
    lat_ratio: jax.Array  # side-stepping speed / v_pref
    w_bend: jax.Array  # S-bend yaw-rate amplitude (rad/s)
    bend_period_s: jax.Array  # S-bend period (s)
    cadence_hz: jax.Array  # steps per second at v_pref
    sway_m: jax.Array  # medio-lateral half-excursion of the trunk (m)
    ap_frac: jax.Array  # fore-aft trunk-velocity fluctuation / walking speed
    pelvis_rot_rad: jax.Array  # transverse pelvic rotation half-amplitude (rad)
    k_arm: jax.Array  # arm endpoint stiffness, geometric mean of the ellipse's axes (N/m)
    arm_aniso: jax.Array  # along-arm / across-arm stiffness ratio
    zeta_arm: jax.Array  # arm damping ratio
    lead_s: jax.Array  # how far ahead along the intended motion the hand leads (s)
    delay_s: jax.Array  # reaction lag of the hand (s)
    tremor_m: jax.Array  # tremor amplitude (m)
    tremor_hz: jax.Array  # tremor frequency (Hz)
    hesit_rate: jax.Array  # hesitations per second
    hesit_s: jax.Array  # hesitation duration (s)
    balance_rate: jax.Array  # balance corrections per second
    balance_m: jax.Array  # balance-correction hand excursion (m)
    disturb_rate: jax.Array  # small involuntary jerks per second
    disturb_n: jax.Array  # their force (N)
    stumble_rate: jax.Array  # stumbles per second
    stumble_n: jax.Array  # stumble force (N)
    conflict_rate: jax.Array  # conflicts (pulling against the intent) per second
    conflict_s: jax.Array  # conflict duration (s)
    wait_gain: jax.Array  # walking-rate drop per metre of robot lag (1/m)
    posture_m: jax.Array  # habitual hand offset (m)
    grip_side_m: jax.Array  # lateral offset of the gripping hand from the body axis (m, +y left: < 0 right hand)
    trans_tau_s: jax.Array  # time constant of a change of gait between segments (s)
    imu_tilt_rad: jax.Array  # std of the waist IMU's attitude error (rad)
    pdr_scale: jax.Array  # the person's error of the population step-length model (ratio)
    experience: jax.Array  # 1 practised, 0 first time

    @property
    def v_lat(self):
        return self.lat_ratio * self.v_pref

    @property
    def reach_m(self):
        return REACH_PER_HEIGHT * self.height_m

    @property
    def leg_m(self):
        return LEG_PER_HEIGHT * self.height_m

    @property
    def d_arm(self):
        return 2.0 * self.zeta_arm * jnp.sqrt(self.k_arm * ARM_MASS_KG)


def operator_pool(scale=()) -> OperatorParams:
    """The N_POOL operators (0-9 the pool, 10-19 out-of-distribution), fields stacked to [N_POOL];
    `scale` as EnvConfig.population_scale (calibration)."""
    people = popm.draw_population(scale=scale)
    names = [f.name for f in dataclasses.fields(OperatorParams)]
    assert tuple(names) == _FIELDS, "OperatorParams fields must follow population.POPULATION"
    return OperatorParams(**{n: jnp.asarray([p[n] for p in people], dtype=jnp.float32) for n in names})


def select_operator(pool: OperatorParams, idx) -> OperatorParams:
    return jax.tree_util.tree_map(lambda a: a[idx], pool)


@struct.dataclass
class Schedule:
    """A trial's segments: class id per segment (STAND = -1) and each segment's end time (s)."""

    man: jax.Array  # [N_SEGMENTS] int32
    end: jax.Array  # [N_SEGMENTS] float, cumulative; the last is +inf
    # [3] the finish line of a course: route axis (unit, world) and the distance (m) along it from the
    # robot's start at which the person, who knows the course, stops leading and stands for the rest
    # of the trial; inf: never (free walking)
    finish: jax.Array

    @property
    def label(self) -> jax.Array:
        """[N_SEGMENTS] class label per segment: a standing segment takes the next maneuver's class
        (the last standing one, the previous maneuver's)."""
        lab = self.man
        nxt = jnp.roll(lab, -1)
        lab = jnp.where(lab < 0, nxt, lab)
        lab = jnp.where(lab < 0, jnp.roll(lab, -1), lab)  # two stands in a row
        prev = jnp.roll(self.man, 1)
        return jnp.where(lab < 0, jnp.maximum(prev, 0), lab).astype(jnp.int32)


NO_FINISH = (1.0, 0.0, np.inf)


def make_schedule(segments, finish=None) -> Schedule:
    """A schedule from a list of (name or 'stand', duration s); padded to N_SEGMENTS. `finish`
    ((axis x, axis y), distance m): the person stands once the robot is that far along the axis from
    its start (`Schedule.finish`); None: never."""
    segs = list(segments)
    if finish is None:
        fin = NO_FINISH
    else:
        axis, dist = np.asarray(finish[0], float), float(finish[1])
        if axis.shape != (2,) or not np.isclose(np.linalg.norm(axis), 1.0) or not dist > 0:
            raise ValueError(f"schedule: finish {finish!r}; expected ((x, y) unit route axis, distance > 0 m)")
        fin = (axis[0], axis[1], dist)
    if not 1 <= len(segs) <= N_SEGMENTS:
        raise ValueError(f"schedule: {len(segs)} segments; expected 1..{N_SEGMENTS}")
    man, end, t = [], [], 0.0
    for name, dur in segs:
        if name != "stand" and name not in MANEUVERS:
            raise ValueError(f"schedule: segment {name!r} is not 'stand' or one of {list(MANEUVERS)}")
        if not dur > 0:
            raise ValueError(f"schedule: segment {name!r} has duration {dur!r}; expected > 0 s")
        t += float(dur)
        man.append(STAND if name == "stand" else MANEUVERS.index(name))
        end.append(t)
    while len(man) < N_SEGMENTS:
        man.append(man[-1])
        end.append(end[-1] + 1e3)
    end[-1] = np.inf
    return Schedule(man=jnp.asarray(man, jnp.int32), end=jnp.asarray(end, jnp.float32),
                    finish=jnp.asarray(fin, jnp.float32))


def random_schedule(rng, first) -> Schedule:
    """Standing start (0.4-1.2 s), `first` maneuver (2-3.5 s), then segments that are a stop
    (0.6-1.2 s standing, p = 0.3 after a maneuver) or another maneuver (2-3.5 s, a different one)."""
    k = jax.random.split(rng, 3 * N_SEGMENTS)
    man = [jnp.asarray(STAND, jnp.int32), jnp.asarray(first, jnp.int32)]
    dur = [jax.random.uniform(k[0], (), minval=0.4, maxval=1.2), jax.random.uniform(k[1], (), minval=2.0, maxval=3.5)]
    last_man = man[1]
    for i in range(2, N_SEGMENTS):
        stop = (jax.random.uniform(k[3 * i]) < 0.3) & (man[-1] >= 0)
        other = (last_man + jax.random.randint(k[3 * i + 1], (), 1, len(MANEUVERS))) % len(MANEUVERS)
        m_i = jnp.where(stop, STAND, other).astype(jnp.int32)
        d_i = jnp.where(stop, jax.random.uniform(k[3 * i + 2], (), minval=0.6, maxval=1.2),
                        jax.random.uniform(k[3 * i + 2], (), minval=2.0, maxval=3.5))
        last_man = jnp.where(stop, last_man, m_i)
        man.append(m_i)
        dur.append(d_i)
    end = jnp.cumsum(jnp.stack(dur)).at[-1].set(jnp.inf)
    return Schedule(man=jnp.stack(man), end=end, finish=jnp.asarray(NO_FINISH, jnp.float32))


@struct.dataclass
class OperatorState:
    """State of one operator."""

    params: OperatorParams
    schedule: Schedule
    t: jax.Array  # trial time (s)
    u_int: jax.Array  # [3] intended velocity (route frame: vx, vy, wz)
    psi_int: jax.Array  # intended heading
    rate: jax.Array  # walking rate r in [0, 1] (waits for a lagging robot)
    ref: jax.Array  # [3] where the person means the robot to be: x, y, psi (metrics only)
    hand: jax.Array  # [3] hand position (world)
    hand_vel: jax.Array  # [3]
    waist: jax.Array  # [2] waist position
    body_vel: jax.Array  # [2] walking velocity of the body (no gait oscillation)
    waist_vel: jax.Array  # [2] true waist velocity (walking + gait oscillation)
    waist_vz: jax.Array  # vertical waist velocity (gait bob)
    gait_phase: jax.Array  # stepping phase (rad, 2 pi per step)
    heading: jax.Array  # waist heading psi_h
    heading_rate: jax.Array
    hesit_left: jax.Array  # s of hesitation remaining
    balance_left: jax.Array
    balance_offset: jax.Array  # [3]
    disturb_left: jax.Array
    disturb_force: jax.Array  # [3]
    stumble_left: jax.Array
    stumble_force: jax.Array  # [3]
    conflict_left: jax.Array
    tremor_phase: jax.Array  # [2]
    posture: jax.Array  # [2] habitual hand offset (person frame), drawn per trial
    drift: jax.Array  # [2] slow wandering of the hand about the posture (person frame)
    v_label: jax.Array  # smoothed desired speed label
    w_label: jax.Array  # smoothed desired yaw-rate label
    start_xy: jax.Array  # [2] the robot's start position (world): the origin of Schedule.finish
    finish_t: jax.Array  # time the robot crossed the schedule's finish line (s; inf before)

    @property
    def pelvis_yaw(self):
        """Heading of the pelvis (where the waist IMU sits and what the robot's tracker sees): the
        walking heading plus the transverse pelvic rotation, once per stride."""
        return self.heading + self.walking * self.params.pelvis_rot_rad * jnp.sin(0.5 * self.gait_phase)

    @property
    def pelvis_yaw_rate(self):
        return self.heading_rate + self.walking * self.params.pelvis_rot_rad * jnp.pi * self.params.cadence_hz * \
            jnp.cos(0.5 * self.gait_phase)

    @property
    def step_len(self):
        """Current step length (m): walking speed / cadence (0 standing)."""
        return safe_norm(self.body_vel) / self.params.cadence_hz * self.walking

    @property
    def walking(self):
        """Stepping intensity in [0, 1] (0 standing)."""
        return _smoothstep(safe_norm(self.body_vel) / WALKING_SPEED_MS)


@struct.dataclass
class Labels:
    """Intent labels of one sample (ground truth: metrics and training only)."""

    v_d: jax.Array  # desired speed (m/s)
    w_d: jax.Array  # desired yaw rate (rad/s)
    maneuver: jax.Array  # class id, MANEUVERS order
    ambiguous: jax.Array  # standing / transition / hesitation / conflict / stumble sample


def _smoothstep(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def segment_index(sch: Schedule, t) -> jax.Array:
    return jnp.minimum(jnp.sum(t >= sch.end), N_SEGMENTS - 1).astype(jnp.int32)


def segment_start(sch: Schedule, i) -> jax.Array:
    return jnp.where(i > 0, sch.end[jnp.maximum(i - 1, 0)], 0.0)


def maneuver_velocity(p: OperatorParams, man, tau) -> jax.Array:
    """Route-frame velocity [vx, vy, wz] of maneuver `man` (STAND: zero) `tau` s into its segment,
    inside VELOCITY_LIMITS."""
    mi = jnp.maximum(man, 0)
    d = jnp.asarray(_ROUTE_DIR, dtype=real())[mi]
    bend = jnp.asarray(_ROUTE_BEND, dtype=real())[mi]
    # the S-bend's yaw rate is a cosine: the heading weaves about the segment's start heading (zero
    # mean), so an S-bend course runs along its start axis
    v = jnp.stack([d[0] * p.v_pref, d[1] * p.v_lat, bend * p.w_bend * jnp.cos(2 * jnp.pi * tau / p.bend_period_s)])
    lim = jnp.asarray(VELOCITY_LIMITS, dtype=real())
    return jnp.where(man >= 0, jnp.clip(v, -lim, lim), 0.0)


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def grip_home(p: OperatorParams, waist, heading) -> jax.Array:
    """[2] the person's comfortable grip place: reach ahead of the waist, grip side offset."""
    return waist + from_heading(jnp.stack([p.reach_m, p.grip_side_m]), heading)


def arm_stiffness(p: OperatorParams, heading) -> jax.Array:
    """[2, 2] planar endpoint stiffness (N/m) of the gripping arm: an ellipse arm_aniso times stiffer
    along the shoulder-hand line than across it (Mussa-Ivaldi et al. 1985), geometric mean k_arm. The
    gripping shoulder is SHOULDER_PER_HEIGHT x stature to the hand's side of the body axis, so a push
    or pull along the intended motion comes out turned toward the arm's line (a lateral component
    that depends on the person's handedness and build, not on the maneuver)."""
    side = jnp.where(p.grip_side_m >= 0, 1.0, -1.0)
    arm = jnp.stack([p.reach_m, p.grip_side_m - side * SHOULDER_PER_HEIGHT * p.height_m])
    a = from_heading(arm / safe_norm(arm), heading)
    r = jnp.sqrt(p.arm_aniso)
    aa = jnp.outer(a, a)
    return p.k_arm * (r * aa + (jnp.eye(2) - aa) / r)


def init_operator(params: OperatorParams, schedule: Schedule, base_pose: jax.Array, grip_world: jax.Array,
                  rng) -> OperatorState:
    """Operator standing at its comfortable reach behind the handle of a robot at base_pose."""
    psi = base_pose[2]
    waist = grip_world[:2] - from_heading(jnp.stack([params.reach_m, params.grip_side_m]), psi)
    z = jnp.zeros(())
    k_tremor, k_dir, k_mag = jax.random.split(rng, 3)
    pdir = jax.random.normal(k_dir, (2,)) * jnp.array([0.4, 1.0])
    posture = params.posture_m * jax.random.uniform(k_mag, (), minval=0.5, maxval=1.0) * pdir / (
        jnp.linalg.norm(pdir) + 1e-6)
    return OperatorState(
        params=params, schedule=schedule, t=z, u_int=jnp.zeros(3), psi_int=psi, rate=jnp.ones(()),
        ref=base_pose, hand=grip_world, hand_vel=jnp.zeros(3), waist=waist, body_vel=jnp.zeros(2),
        waist_vel=jnp.zeros(2), waist_vz=z, gait_phase=z, heading=psi, heading_rate=z, hesit_left=z,
        balance_left=z, balance_offset=jnp.zeros(3), disturb_left=z, disturb_force=jnp.zeros(3),
        stumble_left=z, stumble_force=jnp.zeros(3), conflict_left=z,
        tremor_phase=jax.random.uniform(k_tremor, (2,), maxval=2 * jnp.pi), posture=posture,
        drift=jnp.zeros(2), v_label=z, w_label=z, start_xy=base_pose[:2], finish_t=jnp.asarray(jnp.inf, z.dtype),
    )


def ground_irregularity(unevenness) -> jax.Array:
    """g in [0, 1] of the ground under the person (see ROUGH_G0)."""
    return jnp.clip((unevenness - ROUGH_G0) / (ROUGH_G1 - ROUGH_G0), 0.0, 1.0)


def _events(op: OperatorState, rng, dt: float, g=0.0) -> OperatorState:
    """Starts and counts down the stochastic events (hesitation, balance correction, jerk, stumble,
    conflict; more of them on uneven ground g) and lets the hand's posture drift (Ornstein-Uhlenbeck,
    std posture_m)."""
    p = op.params
    k_b, k_h, k_s = (1.0 + jnp.asarray(ROUGH_EVENTS) * g)
    k = jax.random.split(rng, 9)
    a = dt / DRIFT_TAU_S
    drift = (1 - a) * op.drift + jnp.sqrt(2 * a) * p.posture_m * jnp.array([0.4, 1.0]) * jax.random.normal(k[6], (2,))
    u = jax.random.uniform(k[0], (5,))
    moving = op.t > 1.0
    start_h = (u[0] < k_h * p.hesit_rate * dt) & (op.hesit_left <= 0) & moving
    start_b = (u[1] < k_b * p.balance_rate * dt) & (op.balance_left <= 0)
    start_d = (u[2] < p.disturb_rate * dt) & (op.disturb_left <= 0)
    start_c = (u[3] < p.conflict_rate * dt) & (op.conflict_left <= 0) & moving
    start_s = (u[4] < k_s * p.stumble_rate * dt) & (op.stumble_left <= 0) & moving
    bdir = jax.random.normal(k[1], (3,)) * jnp.array([0.6, 1.0, 0.3])
    boff = p.balance_m * bdir / (jnp.linalg.norm(bdir) + 1e-6)
    dforce = p.disturb_n * jax.random.normal(k[2], (3,)) * jnp.array([1.0, 1.0, 0.4])
    # a stumble jerks the handle in a random horizontal direction (mostly back and sideways)
    sdir = jax.random.normal(k[7], (2,)) * jnp.array([1.0, 1.0]) - jnp.array([0.5, 0.0])
    sforce = jnp.concatenate([p.stumble_n * sdir / (jnp.linalg.norm(sdir) + 1e-6), jnp.zeros(1)])
    dur_b = jax.random.uniform(k[3], (), minval=0.3, maxval=0.6)
    dur_d = jax.random.uniform(k[4], (), minval=0.1, maxval=0.25)
    dur_s = jax.random.uniform(k[8], (), minval=0.15, maxval=0.35)
    return op.replace(
        hesit_left=jnp.where(start_h, p.hesit_s, jnp.maximum(op.hesit_left - dt, 0.0)),
        balance_left=jnp.where(start_b, dur_b, jnp.maximum(op.balance_left - dt, 0.0)),
        balance_offset=jnp.where(start_b, boff, op.balance_offset),
        disturb_left=jnp.where(start_d, dur_d, jnp.maximum(op.disturb_left - dt, 0.0)),
        disturb_force=jnp.where(start_d, dforce, op.disturb_force),
        stumble_left=jnp.where(start_s, dur_s, jnp.maximum(op.stumble_left - dt, 0.0)),
        stumble_force=jnp.where(start_s, sforce, op.stumble_force),
        conflict_left=jnp.where(start_c, p.conflict_s, jnp.maximum(op.conflict_left - dt, 0.0)),
        drift=drift,
    )


def guide_error(err: jax.Array, dir_w: jax.Array, moving) -> jax.Array:
    """The part of the robot's offset from where the person means it to be (`err` = ref - robot, [2])
    that the hand corrects while walking along `dir_w`: all of it across the walking direction and
    when the robot is ahead or runs the wrong way, but a lag only beyond GUIDE_LAG_M (a robot that
    follows the person's own body trails `ref` by about speed x BODY_TAU_S, which nobody tugs at).
    Standing (`moving` False): the whole offset."""
    along = jnp.dot(err, dir_w)
    cross = err - along * dir_w
    along_c = jnp.minimum(along, 0.0) + jnp.maximum(along - GUIDE_LAG_M, 0.0)
    return jnp.where(moving, cross + along_c * dir_w, err)


def gait_oscillation(p: OperatorParams, body_vel, heading, phase, walking):
    """Trunk velocity of human gait on top of the walking velocity: (d v_xy [2], v_z).

    In the trunk's axes (heading): fore-aft ap_frac x speed at the step frequency; medio-lateral
    sway of half-excursion sway_m at half the cadence (once per stride); vertical: the inverted-pendulum excursion of a step of length
    L = speed / cadence, Delta h = L^2 / (8 l_leg) peak to peak (Zijlstra & Hof 2003), plus the heel
    strikes' vertical acceleration (amplitude HEEL_STRIKE_MS2 at the step frequency)."""
    speed = safe_norm(body_vel)
    d = jnp.stack([jnp.cos(heading), jnp.sin(heading)])  # the trunk's own axes
    perp = jnp.stack([-d[1], d[0]])
    ap = p.ap_frac * speed * jnp.sin(phase)
    ml = p.sway_m * jnp.pi * p.cadence_hz * jnp.cos(0.5 * phase)
    step_len = speed / p.cadence_hz
    dh = step_len**2 / (8.0 * p.leg_m)
    w = 2 * jnp.pi * p.cadence_hz
    vz = (0.5 * dh * w + HEEL_STRIKE_MS2 / w) * jnp.cos(phase)
    return walking * (ap * d + ml * perp), walking * vz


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
    unevenness=0.0,
):
    """Advances the operator by dt and returns (state, wrench [6] world, at the grip).

    Args:
      grip_pos, grip_vel: [3] world position and velocity of the handle grip.
      grip_home_z: grip height when the robot stands on flat ground (the hand's height).
      grip_body_xy: [2] grip offset in the base frame (for the intended robot pose `ref`).
      robot_yaw, robot_wz: heading and yaw rate of the robot base.
      unevenness: `terrain.unevenness` of the ground under the person (0 flat).
    """
    p = op.params
    g = ground_irregularity(unevenness)
    op = _events(op, rng, dt, g)
    hes = op.hesit_left > 0
    conflict = op.conflict_left > 0
    t = op.t + dt

    # intent: the segment's velocity, reached with the person's transition time constant; past the
    # course's finish line the person stands (`Schedule.finish`)
    sch = op.schedule
    i = segment_index(sch, t)
    base_xy = grip_pos[:2] - from_heading(grip_body_xy, robot_yaw)
    crossed = jnp.dot(base_xy - op.start_xy, sch.finish[:2]) >= sch.finish[2]
    finish_t = jnp.where(crossed & jnp.isinf(op.finish_t), t, op.finish_t)
    finished = t >= finish_t
    man = jnp.where(finished, STAND, sch.man[i])
    tau = t - jnp.where(finished, finish_t, segment_start(sch, i))
    u_seg = maneuver_velocity(p, man, tau) * jnp.where(hes, 0.0, 1.0 - ROUGH_SLOW * g)
    u_int = op.u_int + dt / p.trans_tau_s * (u_seg - op.u_int)
    psi_int = op.psi_int + dt * u_int[2]
    v_int_w = from_heading(u_int[:2], psi_int)

    # body: walk at the intended velocity, wait for a lagging robot, follow a displaced handle
    e = grip_pos[:2] - grip_home(p, op.waist, op.heading)  # grip ahead (+) of the comfortable place
    sp = safe_norm(v_int_w)
    dir_w = v_int_w / (sp + 1e-6)
    lag = jnp.maximum(-jnp.dot(e, dir_w), 0.0) * (sp > 0.02)
    rate = jnp.clip(1.0 - p.wait_gain * jnp.maximum(lag - 0.05, 0.0), 0.0, 1.0)
    f_arm = safe_norm(arm_stiffness(p, op.heading) @ (op.hand[:2] - grip_pos[:2]))
    rate = rate * jnp.clip(1.0 - (f_arm - F_COMFORT_N) / F_SPAN_N, 0.0, 1.0)
    # past the finish the person stands firm: following a displaced handle there would let a creeping
    # robot (and the habitual hand offset, which displaces the grip) walk the pair off together
    v_walk = rate * v_int_w + K_KEEP * e * jnp.where(finished, 0.0, 1.0)
    v_walk = v_walk * jnp.minimum(1.0, 1.0 / (safe_norm(v_walk) + 1e-9))
    body_vel = op.body_vel + dt / BODY_TAU_S * (v_walk - op.body_vel)
    walking = _smoothstep(safe_norm(body_vel) / WALKING_SPEED_MS)
    gait_phase = op.gait_phase + 2 * jnp.pi * p.cadence_hz * dt * walking
    dv, vz = gait_oscillation(p, body_vel, op.heading, gait_phase, walking)
    waist_vel = body_vel + dv
    waist = op.waist + dt * waist_vel
    heading_rate = wrap_angle(psi_int - op.heading) / WAIST_TAU_S
    heading = op.heading + dt * heading_rate

    # hand: comfortable grip place + lead (reversed in conflict) + steering + posture + balance + tremor
    # + leading a stray robot back toward where the person means it to be (`ref`, which itself waits
    # for a lagging robot through `rate`): a robot that drifts, overshoots or runs the wrong way is
    # pulled back, so the handle force measures the cooperation
    guide = K_GUIDE * guide_error(op.ref[:2] - base_xy, dir_w, sp > 0.02)
    guide = guide * jnp.minimum(1.0, GUIDE_MAX_M / (safe_norm(guide) + 1e-9))
    steer = from_heading(jnp.array([0.0, STEER_ARM_M * u_int[2]]), op.heading)
    lead = p.lead_s * (v_int_w + steer) * jnp.where(conflict, -1.5, 1.0)
    # the shoulders ride on the thorax, which counter-rotates against the pelvis while walking
    thorax = heading - THORAX_COUNTER * walking * p.pelvis_rot_rad * jnp.sin(0.5 * gait_phase)
    aim_xy = grip_home(p, waist, thorax) + lead + guide + from_heading(op.posture + op.drift, op.heading)
    tp = op.tremor_phase + 2 * jnp.pi * p.tremor_hz * dt
    tremor = p.tremor_m * jnp.array([jnp.sin(tp[0]), jnp.sin(tp[1]), 0.5 * jnp.sin(tp[0] + tp[1])])
    aim = jnp.concatenate([aim_xy, jnp.array([grip_home_z])])
    aim = aim + jnp.where(op.balance_left > 0, op.balance_offset, 0.0) + tremor
    hand_vel = (aim - op.hand) / p.delay_s
    hand = op.hand + dt * hand_vel

    # coupling wrench at the grip (world frame)
    dx = hand - grip_pos
    f_xy = arm_stiffness(p, heading) @ dx[:2]
    f = jnp.concatenate([f_xy, 0.3 * p.k_arm * dx[2:]]) + p.d_arm * (hand_vel - grip_vel) * jnp.array([1.0, 1.0, 0.3])
    # (the arm is soft vertically)
    f = f + jnp.where(op.disturb_left > 0, op.disturb_force, 0.0)
    f = f + jnp.where(op.stumble_left > 0, op.stumble_force, 0.0)
    f = f * jnp.minimum(1.0, F_MAX_N / (safe_norm(f) + 1e-9))
    tau_z = K_ROT_NM * wrap_angle(heading - robot_yaw) - D_ROT_NMS * robot_wz
    wrench = jnp.concatenate([f, jnp.array([0.0, 0.0, tau_z])])

    # where the person means the robot to be (metrics), and the smoothed labels
    v_ref = rate * v_int_w
    ref = op.ref + dt * jnp.array([v_ref[0], v_ref[1], rate * u_int[2]])
    a = dt / (LABEL_TAU_S + dt)
    v_label = op.v_label + a * (safe_norm(u_seg[:2]) - op.v_label)
    w_label = op.w_label + a * (u_seg[2] - op.w_label)
    op = op.replace(
        t=t, u_int=u_int, psi_int=psi_int, rate=rate, ref=ref, hand=hand, hand_vel=hand_vel, waist=waist,
        body_vel=body_vel, waist_vel=waist_vel, waist_vz=vz, gait_phase=gait_phase, heading=heading,
        heading_rate=heading_rate, tremor_phase=tp, v_label=v_label, w_label=w_label, finish_t=finish_t,
    )
    return op, wrench


def labels(op: OperatorState) -> Labels:
    """Labels of the current sample."""
    sch = op.schedule
    i = segment_index(sch, op.t)
    finished = op.t >= op.finish_t  # stands past the finish line (the class stays the walked one)
    standing = (sch.man[i] < 0) | finished
    transition = (op.t - jnp.where(finished, op.finish_t, segment_start(sch, i))) < TRANSITION_S
    amb = standing | transition | (op.hesit_left > 0) | (op.conflict_left > 0) | (op.stumble_left > 0)
    return Labels(v_d=op.v_label, w_d=op.w_label, maneuver=sch.label[i], ambiguous=amb)
