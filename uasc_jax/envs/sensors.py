"""Sensing at the paper's rates (Table I): F/T 100 Hz with 8 Hz low-pass, waist IMU 100 Hz,
relative state x_r (eq. 4), context xi, observation o_k (eq. 5), normalisation statistics."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.config import SensorConfig
from uasc_jax.numerics import safe_norm, to_heading

# Layout of o_k (eq. 5): force branch (eq. 7), motion branch (eq. 8), context branch (eq. 9).
OBS_FIELDS = (
    ("f_int", 3),
    ("f_dot", 3),
    ("x_r", 5),
    ("v_h", 3),
    ("a_h", 3),
    ("xi", 9),
)
OBS_DIM = sum(n for _, n in OBS_FIELDS)
# Every element of o_k: (name, unit, sensor, rate of the sensor in Hz). o_k itself is assembled at the
# 50 Hz control rate from the latest readings (the deployment manifest's observation layout).
_FT, _TRK, _IMU, _MAP, _ODO = "handle F/T (8 Hz low-pass)", "rear depth camera person tracker", "waist IMU", \
    "RGB-D local map", "legged odometry"
OBS_LAYOUT = (
    ("f_int_x", "N", _FT, 100), ("f_int_y", "N", _FT, 100), ("f_int_z", "N", _FT, 100),
    ("f_dot_x", "N/s", _FT, 100), ("f_dot_y", "N/s", _FT, 100), ("f_dot_z", "N/s", _FT, 100),
    ("r_x", "m", _TRK, 100), ("r_y", "m", _TRK, 100), ("r_dot_x", "m/s", _TRK, 100), ("r_dot_y", "m/s", _TRK, 100),
    ("delta_psi", "rad", _TRK, 100),
    ("v_h_x", "m/s", _IMU, 100), ("v_h_y", "m/s", _IMU, 100), ("omega_h_z", "rad/s", _IMU, 100),
    ("a_h_x", "m/s^2", _IMU, 100), ("a_h_y", "m/s^2", _IMU, 100), ("a_h_z", "m/s^2", _IMU, 100),
    ("relief", "1 (/ 0.06 m)", _MAP, 10), ("slope", "1 (/ 0.5 rad)", _MAP, 10), ("traversability", "1", _MAP, 10),
    ("obstacle_clearance", "1 (/ 1 m)", "obstacle detector", 10),
    ("obstacle_bearing_cos", "1", "obstacle detector", 10), ("obstacle_bearing_sin", "1", "obstacle detector", 10),
    ("v_robot_x", "m/s", _ODO, 50), ("v_robot_y", "m/s", _ODO, 50), ("omega_robot_z", "rad/s", _ODO, 50),
)
assert len(OBS_LAYOUT) == OBS_DIM
BRANCHES = {"force": (0, 6), "motion": (6, 17), "context": (17, 26)}
assert BRANCHES["context"][1] == OBS_DIM


def butterworth2(cutoff_hz: float, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Second-order Butterworth low-pass, bilinear transform with pre-warping (-3 dB at cutoff).

    Returns (b [3], a [3]) with a[0] = 1.
    """
    if not 0 < cutoff_hz < fs_hz / 2:
        raise ValueError(f"cutoff_hz={cutoff_hz} must lie in (0, fs/2={fs_hz / 2})")
    k = math.tan(math.pi * cutoff_hz / fs_hz)
    q = math.sqrt(2.0)
    norm = 1.0 / (1.0 + q * k + k * k)
    b0 = k * k * norm
    b = np.array([b0, 2 * b0, b0])
    a = np.array([1.0, 2 * (k * k - 1) * norm, (1 - q * k + k * k) * norm])
    return b, a


def biquad_step(b, a, z: jax.Array, x: jax.Array):
    """One sample of a transposed direct-form-II biquad over channels. z: [..., 2]."""
    y = b[0] * x + z[..., 0]
    z0 = b[1] * x - a[1] * y + z[..., 1]
    z1 = b[2] * x - a[2] * y
    return y, jnp.stack([z0, z1], axis=-1)


def lowpass_signal(x: jax.Array, cutoff_hz: float, fs_hz: float) -> jax.Array:
    """Filters a signal x [T, ...] with the F/T low-pass (used for tests and offline data)."""
    b, a = butterworth2(cutoff_hz, fs_hz)
    z0 = jnp.zeros(x.shape[1:] + (2,))

    def f(z, xi):
        y, z = biquad_step(b, a, z, xi)
        return z, y

    _, y = jax.lax.scan(f, z0, x)
    return y


G = 9.81  # gravity (m/s^2)
AID_MIN_MS = 0.15  # speed aiding acts on the direction of estimates faster than this (m/s)
STEP_EMA_S = 0.2  # averaging time of the step detector's vertical-acceleration energy (s)


@struct.dataclass
class PersonSignals:
    """What the person's body does at a sensor sample (ground truth fed to the sensor models)."""

    waist_xy: jax.Array  # [2] world (m)
    waist_vel: jax.Array  # [3] world velocity incl. the vertical bob (m/s)
    heading: jax.Array  # waist heading (rad)
    heading_rate: jax.Array  # (rad/s)
    cadence_hz: jax.Array  # steps/s (step detection counts them)
    step_len_m: jax.Array  # current step length (m): walking speed / cadence
    tilt_std: jax.Array  # std of the IMU's attitude error for this person (rad)
    pdr_scale: jax.Array  # this person's error of the population step-length model


@struct.dataclass
class SensorState:
    """Filter memories and latest readings (100 Hz)."""

    ft_z: jax.Array  # [6, 2] biquad state per wrench channel
    ft: jax.Array  # [6] filtered wrench, sensor (base) frame
    ft_dot: jax.Array  # [6]
    v_true_prev: jax.Array  # [3] true waist velocity at the last sample (for the accelerometer)
    tilt: jax.Array  # [2] attitude error of the waist IMU (rad)
    acc_bias: jax.Array  # [3] accelerometer bias (m/s^2)
    gyro_bias: jax.Array  # gyro bias (rad/s)
    az_energy: jax.Array  # EMA of the vertical acceleration's square (step detector)
    v_est: jax.Array  # [2] waist velocity estimate in the IMU's frame (m/s)
    v_h: jax.Array  # [3] reading: v_est and the gyro yaw rate
    a_h: jax.Array  # [3] reading: accelerometer (IMU frame, gravity removed)
    r_est: jax.Array  # [2] tracked waist position relative to the base (robot yaw frame)
    rdot_est: jax.Array  # [2]
    dpsi_est: jax.Array  # relative heading estimate
    x_r: jax.Array  # [5] the tracker's x_r (eq. 4)


def init_sensors(x_r0: jax.Array | None = None) -> SensorState:
    z3, z2, z = jnp.zeros(3), jnp.zeros(2), jnp.zeros(())
    x_r0 = jnp.zeros(5) if x_r0 is None else x_r0
    return SensorState(
        ft_z=jnp.zeros((6, 2)), ft=jnp.zeros(6), ft_dot=jnp.zeros(6), v_true_prev=z3, tilt=z2, acc_bias=z3,
        gyro_bias=z, az_energy=z, v_est=z2, v_h=z3, a_h=z3, r_est=x_r0[:2], rdot_est=x_r0[2:4],
        dpsi_est=x_r0[4], x_r=x_r0,
    )


def ft_sensor(ss: SensorState, sc: SensorConfig, fs_hz: float, wrench_world, base_rot, rng):
    """F/T at the handle: the transmitted wrench in the sensor (base) frame + noise, 8 Hz 2nd-order
    Butterworth low-pass (Table I), and its finite-difference rate. Returns (ft_z, ft, ft_dot)."""
    f_s = base_rot.T @ wrench_world[:3]
    t_s = base_rot.T @ wrench_world[3:]
    noise = jax.random.normal(rng, (6,)) * jnp.array([sc.ft_force_noise_n] * 3 + [sc.ft_torque_noise_nm] * 3)
    b, a = butterworth2(sc.ft_cutoff_hz, fs_hz)
    ft, ft_z = biquad_step(b, a, ss.ft_z, jnp.concatenate([f_s, t_s]) + noise)
    return ft_z, ft, (ft - ss.ft) * fs_hz


def step_speed(az_energy, cadence_hz, step_len_m, pdr_scale, sc: SensorConfig):
    """Pedestrian-dead-reckoning speed: steps are detected when the amplitude of the vertical trunk
    acceleration (its EMA energy less the noise variance) exceeds `step_amp_ms2`; the speed is the
    cadence times the step length of a population step-length model (inverted pendulum, Zijlstra &
    Hof 2003; Weinberg 2002), which misjudges each person's steps by the factor pdr_scale (the
    model's per-person calibration error, 5-10 % in those papers). Returns (speed, stepping)."""
    var = jnp.maximum(az_energy - sc.imu_acc_noise**2, 0.0)
    stepping = jnp.sqrt(2.0 * var) > sc.step_amp_ms2
    return jnp.where(stepping, pdr_scale * step_len_m * cadence_hz, 0.0), stepping


def waist_imu(ss: SensorState, sc: SensorConfig, fs_hz: float, person: PersonSignals, rng):
    """Waist IMU and its velocity estimator, one 100 Hz sample.

    Accelerometer: the trunk's mean acceleration over the sample in the IMU's (waist heading) frame,
    plus gravity leaking through the attitude error (g x tilt, an Ornstein-Uhlenbeck error of
    per-person std), a random-walk bias and white noise. Gyro: heading rate + bias + noise.
    Velocity: strapdown integration in the rotating waist frame, aided toward the step-length speed
    along the current estimate's direction (`step_speed`), decaying to zero when no steps are detected
    (zero-velocity update). The direction comes only from the integrated accelerations, so it drifts
    with the attitude error, as a real waist-worn estimator's does.

    Returns the new (tilt, acc_bias, gyro_bias, az_energy, v_est, v_h [3], a_h [3], v_true)."""
    k = jax.random.split(rng, 5)
    dt = 1.0 / fs_hz
    v_true = person.waist_vel
    a_w = (v_true - ss.v_true_prev) * fs_hz
    a_xy = to_heading(a_w[:2], person.heading)
    c = dt / sc.imu_tilt_tau_s
    tilt = (1 - c) * ss.tilt + jnp.sqrt(2 * c) * person.tilt_std * jax.random.normal(k[0], (2,))
    acc_bias = ss.acc_bias + sc.imu_acc_bias_walk * jnp.sqrt(dt) * jax.random.normal(k[1], (3,))
    gyro_bias = ss.gyro_bias + sc.imu_gyro_bias_walk * jnp.sqrt(dt) * jax.random.normal(k[2])
    a_meas = jnp.concatenate([a_xy + G * tilt, a_w[2:]]) + acc_bias + sc.imu_acc_noise * jax.random.normal(k[3], (3,))
    gyro = person.heading_rate + gyro_bias + sc.imu_gyro_noise * jax.random.normal(k[4])
    # strapdown velocity in the rotating frame: dv/dt = a - omega x v
    v = ss.v_est + dt * (a_meas[:2] + gyro * jnp.stack([ss.v_est[1], -ss.v_est[0]]))
    az_energy = ss.az_energy + (dt / STEP_EMA_S) * (a_meas[2] ** 2 - ss.az_energy)
    s_step, stepping = step_speed(az_energy, person.cadence_hz, person.step_len_m, person.pdr_scale, sc)
    n = safe_norm(v)
    # along the estimate's own direction; below AID_MIN_MS the direction is still noise, so the
    # aiding only scales (the integrated accelerations of the first steps set the direction)
    aided = v + (dt / sc.vel_aid_tau_s) * (s_step * v / jnp.maximum(n, AID_MIN_MS) - v)
    zupt = v * (1 - dt / sc.zupt_tau_s)
    v = jnp.where(stepping, aided, zupt)
    return tilt, acc_bias, gyro_bias, az_energy, v, jnp.concatenate([v, gyro[None]]), a_meas, v_true


def relative_state(waist_xy, waist_vel, heading, base_xy, base_vel_xy, robot_yaw) -> jax.Array:  # eq. (4)
    """x_r = [r, r_dot, Delta psi] (eq. 4): waist relative to the base, in the robot yaw frame (true)."""
    r = to_heading(waist_xy - base_xy, robot_yaw)
    r_dot = to_heading(waist_vel - base_vel_xy, robot_yaw)
    dpsi = (heading - robot_yaw + jnp.pi) % (2 * jnp.pi) - jnp.pi
    return jnp.concatenate([r, r_dot, dpsi[None]])


def track_person(ss: SensorState, sc: SensorConfig, fs_hz: float, x_r_true: jax.Array, rng):
    """The robot's estimate of x_r (eq. 4) from a rear depth camera: noisy relative position through
    an alpha-beta filter (its velocity estimate is the r_dot of x_r), noisy relative heading
    smoothed. Returns (r_est, rdot_est, dpsi_est, x_r)."""
    k1, k2 = jax.random.split(rng)
    dt = 1.0 / fs_hz
    meas = x_r_true[:2] + sc.track_pos_noise_m * jax.random.normal(k1, (2,))
    pred = ss.r_est + dt * ss.rdot_est
    resid = meas - pred
    r_est = pred + sc.track_alpha * resid
    rdot_est = ss.rdot_est + (sc.track_beta / dt) * resid
    psi_meas = x_r_true[4] + sc.track_psi_noise_rad * jax.random.normal(k2)
    dpsi_est = ss.dpsi_est + (dt / sc.track_psi_tau_s) * (psi_meas - ss.dpsi_est)
    return r_est, rdot_est, dpsi_est, jnp.concatenate([r_est, rdot_est, dpsi_est[None]])


def sense(ss: SensorState, sc: SensorConfig, fs_hz: float, wrench_world: jax.Array, base_rot: jax.Array,
          person: PersonSignals, x_r_true: jax.Array, rng) -> SensorState:
    """One 100 Hz sensor update: F/T (`ft_sensor`), waist IMU (`waist_imu`), person tracker."""
    k1, k2, k3 = jax.random.split(rng, 3)
    ft_z, ft, ft_dot = ft_sensor(ss, sc, fs_hz, wrench_world, base_rot, k1)
    tilt, acc_bias, gyro_bias, az_e, v_est, v_h, a_h, v_true = waist_imu(ss, sc, fs_hz, person, k2)
    r_est, rdot_est, dpsi_est, x_r = track_person(ss, sc, fs_hz, x_r_true, k3)
    return SensorState(ft_z=ft_z, ft=ft, ft_dot=ft_dot, v_true_prev=v_true, tilt=tilt, acc_bias=acc_bias,
                       gyro_bias=gyro_bias, az_energy=az_e, v_est=v_est, v_h=v_h, a_h=a_h, r_est=r_est,
                       rdot_est=rdot_est, dpsi_est=dpsi_est, x_r=x_r)


# o_k's robot-yaw-frame xy pairs (f_int, f_dot_int, r, r_dot, obstacle bearing, odometry velocity) and
# the tracker's relative heading: what changes when the robot's body turns under an unchanged world
TURN_PAIRS = ((0, 1), (3, 4), (6, 7), (8, 9), (21, 22), (23, 24))
DELTA_PSI = 10


def turn_body(obs, theta):
    """o_k [..., OBS_DIM] as the sensors would read it with the robot's body turned by theta (rad,
    counter-clockwise, broadcast over the leading axes) about the vertical, everything else the same:
    every robot-yaw-frame xy pair rotated by -theta, Delta psi less theta (wrapped to [-pi, pi)); the
    waist IMU's own-frame readings, the map scalars, the clearance and the yaw rates unchanged."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    out = obs
    for i, j in TURN_PAIRS:
        x, y = obs[..., i], obs[..., j]
        out = out.at[..., i].set(c * x + s * y).at[..., j].set(-s * x + c * y)
    dpsi = (obs[..., DELTA_PSI] - theta + jnp.pi) % (2 * jnp.pi) - jnp.pi
    return out.at[..., DELTA_PSI].set(dpsi)


def observation(ss: SensorState, xi: jax.Array) -> jax.Array:  # eq. (5)
    """o_k = [f_int, f_dot_int, x_r, v_h, a_h, xi] (eq. 5), [OBS_DIM]: every element a sensor reading
    (F/T, the person tracker's x_r, the waist IMU's v_h and a_h, the context xi)."""
    return jnp.concatenate([ss.ft[:3], ss.ft_dot[:3], ss.x_r, ss.v_h, ss.a_h, xi])


@struct.dataclass
class NormStats:
    """Per-feature normalisation of o_k, from training data only."""

    mean: jax.Array  # [OBS_DIM]
    std: jax.Array  # [OBS_DIM]


def compute_norm_stats(obs: jax.Array, eps: float = 1e-3) -> NormStats:
    """Mean/std over all leading axes of obs [..., OBS_DIM]."""
    x = obs.reshape(-1, obs.shape[-1])
    if not bool(jnp.all(jnp.isfinite(x))):
        raise ValueError("compute_norm_stats: observations contain NaN or inf")
    return NormStats(mean=x.mean(0), std=jnp.maximum(x.std(0), eps))


def normalize(stats: NormStats, obs: jax.Array) -> jax.Array:
    return (obs - stats.mean) / stats.std
