"""Faults as per-environment state: sensor, person and actuator faults injected into the closed loop.

A `FaultState` rides in `guidance_env.EnvState.fault` (None: no fault machinery traced at all; a batch
that mixes faulted and fault-free trials gives the fault-free rows kind "none"). Each trial draws one
fault: its kind, onset time, duration and size (`draw`), from its own key. The environment applies it
where the modelled sensor or event acts, and only there; the controller never reads this state, it sees
the corrupted readings (`SensorView`) and must notice them itself (`uasc_jax.control.monitor`).

kind            what it models (units)                                                       where
ft_hold         F/T dropout, the driver holding the last reading (s)                         sensor_view, o_k
ft_zero         F/T dropout, the driver reading zeros (s)                                    sensor_view, o_k
ft_saturate     one force channel railed at the sensor's range +-FT_RANGE_N (amplifier      sensor_view, o_k
                fault; N)
ft_bias         a bias step of `size` N in a planar direction (offset jump after a knock)    sensor_view, o_k
ft_drift        a bias growing at `size` N/s in a planar direction (thermal drift)           sensor_view, o_k
imu_freeze      the waist IMU's v_h, a_h frozen at the last reading (Bluetooth dropout)       o_k
imu_bias        an accelerometer bias step of `size` m/s^2 (planar) and gyro size / 5 rad/s   o_k
tracker_stale   the person tracker's x_r frozen (track lost, last estimate held)              sensor_view, o_k
tracker_jump    x_r jumps by `size` m sideways (the tracker locks onto someone else)         sensor_view, o_k
map_holes       the local map's cells within `size` m of a point ahead read NaN (no return)  tmap (10 Hz)
map_stale       the 10 Hz map update stops (the last map is kept)                            tmap (10 Hz)
intent_stale    the intent window fed the same o_k sample again (a stalled queue)            o_k
motor_weak      one joint's torque limit scaled by `size` in (0, 1) (overheated motor)       physics_step
motor_dead      one joint's actuator delivering no torque                                     physics_step
let_go          the person lets go of the handle: the handle wrench 0 from onset on          physics_step
push            a bystander pushes the robot's base, `size` N horizontally (not through       physics_step
                the handle: the F/T does not see it)
stumble         the person stumbles against the handle: `size` N (60-100) pushed into it      physics_step
                along the person-to-robot direction for the duration (0.2-0.5 s)

Times are simulation seconds from the trial's start; a fault is active for onset <= t < onset +
duration (let_go lasts to the trial's end). Sensor faults corrupt the readings the controller gets (the
true sensor filters run on, so a fault that ends returns the live reading).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from uasc_jax.config import ConfigError
from uasc_jax.envs.sensors import OBS_DIM
from uasc_jax.numerics import real

KINDS = ("none", "ft_hold", "ft_zero", "ft_saturate", "ft_bias", "ft_drift", "imu_freeze", "imu_bias",
         "tracker_stale", "tracker_jump", "map_holes", "map_stale", "intent_stale", "motor_weak", "motor_dead",
         "let_go", "push", "stumble")
K = {k: i for i, k in enumerate(KINDS)}
FT_RANGE_N = 200.0  # force range of the handle's 6-axis F/T (N per axis; an assumption, a typical mid-size sensor)
O_XR = slice(6, 11)  # o_k's tracker part and its waist-IMU part (sensors.OBS_LAYOUT)
O_IMU = slice(11, 17)
FOREVER_S = 1e6
KEY_FOLD = 0xFA17  # a trial's fault is drawn from its key folded with this (its other streams stay as they were)


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """The ranges each trial's fault is drawn from (uniform): onset (s), and per kind (duration s, size)."""

    onset_s: tuple = (3.0, 9.0)
    duration_s: dict = dataclasses.field(default_factory=lambda: {
        "ft_hold": (0.5, 3.0), "ft_zero": (0.5, 3.0), "ft_saturate": (0.5, 3.0), "ft_bias": (2.0, 6.0),
        "ft_drift": (3.0, 8.0), "imu_freeze": (1.0, 4.0), "imu_bias": (2.0, 6.0), "tracker_stale": (0.5, 3.0),
        "tracker_jump": (0.5, 2.0), "map_holes": (1.0, 4.0), "map_stale": (1.0, 4.0), "intent_stale": (0.5, 3.0),
        "motor_weak": (2.0, 8.0), "motor_dead": (1.0, 4.0), "let_go": (FOREVER_S, FOREVER_S), "push": (0.1, 0.3),
        "stumble": (0.2, 0.5)})
    size: dict = dataclasses.field(default_factory=lambda: {
        "ft_bias": (15.0, 30.0), "ft_drift": (3.0, 8.0), "imu_bias": (2.5, 4.0), "tracker_jump": (0.3, 0.8),
        "map_holes": (0.15, 0.3), "motor_weak": (0.2, 0.5), "push": (40.0, 100.0), "stumble": (60.0, 100.0)})

    def __post_init__(self):
        lo, hi = self.onset_s
        if not 0 <= lo <= hi:
            raise ConfigError(f"faults.onset_s={self.onset_s!r} is not allowed: expected 0 <= low <= high")
        for name, table in (("duration_s", self.duration_s), ("size", self.size)):
            bad = sorted(set(table) - set(KINDS[1:]))
            if bad:
                raise ConfigError(f"faults.{name} names unknown kinds {bad}: expected some of {list(KINDS[1:])}")
            for k, (a, b) in table.items():
                if not 0 <= a <= b:
                    raise ConfigError(f"faults.{name}[{k!r}]={(a, b)!r} is not allowed: expected 0 <= low <= high")


@struct.dataclass
class FaultState:
    """One environment's fault and the readings it holds."""

    kind: jax.Array  # int32 index into KINDS (0: none)
    onset: jax.Array  # s
    duration: jax.Array  # s
    size: jax.Array  # the kind's size (module docstring)
    angle: jax.Array  # direction of a bias, drift, jump or push (rad; robot frame for sensors, world for a push)
    channel: jax.Array  # int32: railed force channel (0-2) of ft_saturate, its sign from `angle`
    joint: jax.Array  # int32: the motor of motor_weak / motor_dead (0-11)
    center: jax.Array  # [2] map hole centre, robot yaw frame at onset (m)
    held_ft: jax.Array  # [6] last F/T reading before the fault (ft_hold)
    held_xr: jax.Array  # [5] last tracker reading (tracker_stale)
    held_obs: jax.Array  # [OBS_DIM] last o_k before the fault (imu_freeze uses its IMU part, intent_stale all)


def kind_ids(names) -> jnp.ndarray:
    bad = [n for n in names if n not in KINDS]
    if bad:
        raise ConfigError(f"fault kind {bad!r} is not allowed: expected some of {list(KINDS)}")
    return jnp.asarray([K[n] for n in names], jnp.int32)


def draw(key, kind, spec: FaultSpec = FaultSpec()) -> FaultState:
    """One trial's fault of kind `kind` (int, traced fine): onset, duration and size uniform in the spec's
    ranges, direction uniform, joint and channel uniform."""
    kk = jax.random.split(key, 7)
    u = jax.random.uniform(kk[0], (3,))
    dur = jnp.asarray([spec.duration_s.get(k, (0.0, 0.0)) for k in KINDS], real())
    siz = jnp.asarray([spec.size.get(k, (0.0, 0.0)) for k in KINDS], real())
    lo, hi = spec.onset_s
    return FaultState(
        kind=jnp.asarray(kind, jnp.int32), onset=lo + (hi - lo) * u[0],
        duration=dur[kind, 0] + (dur[kind, 1] - dur[kind, 0]) * u[1],
        size=siz[kind, 0] + (siz[kind, 1] - siz[kind, 0]) * u[2],
        angle=jax.random.uniform(kk[1], (), minval=-jnp.pi, maxval=jnp.pi),
        channel=jax.random.randint(kk[2], (), 0, 3), joint=jax.random.randint(kk[3], (), 0, 12),
        center=jnp.stack([jax.random.uniform(kk[4], (), minval=0.2, maxval=0.6),
                          jax.random.uniform(kk[5], (), minval=-0.3, maxval=0.3)]),
        held_ft=jnp.zeros(6), held_xr=jnp.zeros(5), held_obs=jnp.zeros(OBS_DIM))


def active(fs: FaultState, t, kind: str):
    """True while fault `kind` is on."""
    return (fs.kind == K[kind]) & (t >= fs.onset) & (t < fs.onset + fs.duration)


def any_active(fs: FaultState, t):
    return (fs.kind != 0) & (t >= fs.onset) & (t < fs.onset + fs.duration)


def _dir(a):
    return jnp.stack([jnp.cos(a), jnp.sin(a)])


# ---- sensors ---------------------------------------------------------------------------------------

def hold(fs: FaultState, t, ft, x_r) -> FaultState:
    """At every 100 Hz sample: the F/T and tracker readings to hold, the last ones before the fault."""
    on = any_active(fs, t)
    return fs.replace(held_ft=jnp.where(on, fs.held_ft, ft), held_xr=jnp.where(on, fs.held_xr, x_r))


def hold_obs(fs: FaultState, t, obs) -> FaultState:
    """At every 50 Hz o_k: the sample to hold (the last one before the fault)."""
    return fs.replace(held_obs=jnp.where(any_active(fs, t), fs.held_obs, obs))


def ft_reading(fs: FaultState, t, ft, ft_dot):
    """The F/T reading [6] and its rate [6] as the controller receives them."""
    elapsed = t - fs.onset
    bias_xy = (jnp.where(active(fs, t, "ft_bias"), fs.size, 0.0)
               + jnp.where(active(fs, t, "ft_drift"), fs.size * elapsed, 0.0)) * _dir(fs.angle)
    rate_xy = jnp.where(active(fs, t, "ft_drift"), fs.size, 0.0) * _dir(fs.angle)
    out = ft.at[:2].add(bias_xy)
    out_dot = ft_dot.at[:2].add(rate_xy)
    rail = jnp.where(jnp.sin(fs.angle) >= 0, FT_RANGE_N, -FT_RANGE_N)
    sat = active(fs, t, "ft_saturate")
    out = jnp.where(sat & (jnp.arange(6) == fs.channel), rail, out)
    out_dot = jnp.where(sat & (jnp.arange(6) == fs.channel), 0.0, out_dot)
    held = active(fs, t, "ft_hold")
    out = jnp.where(held, fs.held_ft, out)
    out_dot = jnp.where(held | active(fs, t, "ft_zero"), 0.0, out_dot)
    out = jnp.where(active(fs, t, "ft_zero"), 0.0, out)
    return out, out_dot


def xr_reading(fs: FaultState, t, x_r):
    """The tracker's x_r [5] as the controller receives it."""
    jump = jnp.where(active(fs, t, "tracker_jump"), fs.size, 0.0) * _dir(fs.angle)
    out = x_r.at[:2].add(jump)
    return jnp.where(active(fs, t, "tracker_stale"), fs.held_xr, out)


def obs_reading(fs: FaultState, t, obs, ft, ft_dot, x_r):
    """o_k as the controller receives it: its F/T and tracker parts the corrupted readings (`ft_reading`,
    `xr_reading` of the true ft, ft_dot, x_r), the IMU part frozen or biased, or the whole sample the
    held one (intent_stale)."""
    f, fd = ft_reading(fs, t, ft, ft_dot)
    o = obs.at[0:3].set(f[:3]).at[3:6].set(fd[:3]).at[O_XR].set(xr_reading(fs, t, x_r))
    b = jnp.where(active(fs, t, "imu_bias"), fs.size, 0.0)
    o = o.at[14:16].add(b * _dir(fs.angle)).at[13].add(b / 5.0)  # accelerometer xy, gyro yaw rate
    o = jnp.where(active(fs, t, "imu_freeze"), o.at[O_IMU].set(fs.held_obs[O_IMU]), o)
    return jnp.where(active(fs, t, "intent_stale"), fs.held_obs, o)


def map_reading(fs: FaultState, t, new_map, old_map, base_xy, yaw):
    """The local map after a 10 Hz update: the old one while map_stale is on; with map_holes, the cells
    within `size` m of the hole centre (robot yaw frame, placed at the base's pose) read NaN in every
    layer. Maps are `terrain.TerrainMap` (fields h, s, rho, o, xy)."""
    stale = active(fs, t, "map_stale")
    m = jax.tree_util.tree_map(lambda a, b: jnp.where(stale, b, a), new_map, old_map)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    centre = base_xy + jnp.stack([c * fs.center[0] - s * fs.center[1], s * fs.center[0] + c * fs.center[1]])
    hole = active(fs, t, "map_holes") & (jnp.linalg.norm(m.xy - centre, axis=-1) < fs.size)
    nan = jnp.asarray(jnp.nan, real())
    return dataclasses.replace(m, h=jnp.where(hole, nan, m.h), s=jnp.where(hole, nan, m.s), rho=jnp.where(hole, nan, m.rho),
                     o=jnp.where(hole, nan, m.o))


# ---- actuators and the person ------------------------------------------------------------------------

def torque_scale(fs: FaultState, t):
    """[12] factor on each joint's torque limit: `size` on the weak joint, 0 on the dead one."""
    j = jnp.arange(12) == fs.joint
    f = jnp.where(j & active(fs, t, "motor_weak"), fs.size, 1.0)
    return jnp.where(j & active(fs, t, "motor_dead"), 0.0, f)


def handle_wrench(fs: FaultState, t, wrench, person_to_grip_xy):
    """The handle wrench [6] (world, at the grip) the robot gets: 0 once the person let go; a stumble
    adds `size` N along the person-to-grip direction."""
    w = jnp.where(active(fs, t, "let_go"), 0.0, wrench)
    d = person_to_grip_xy / jnp.maximum(jnp.linalg.norm(person_to_grip_xy), 1e-6)
    st = jnp.where(active(fs, t, "stumble"), fs.size, 0.0)
    return w.at[:2].add(st * d)


def push_force(fs: FaultState, t):
    """[3] a bystander's push on the base (world, N)."""
    p = jnp.where(active(fs, t, "push"), fs.size, 0.0) * _dir(fs.angle)
    return jnp.concatenate([p, jnp.zeros(1)])
