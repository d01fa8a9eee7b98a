"""Sensing at the paper's rates (Table I): F/T 100 Hz with 8 Hz low-pass, waist IMU 100 Hz,
relative state x_r (eq. 4), context xi, observation o_k (eq. 5), normalisation statistics."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.config import SensorConfig
from uasc_jax.numerics import safe_norm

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


@struct.dataclass
class SensorState:
    """Filter memories and latest readings (100 Hz)."""

    ft_z: jax.Array  # [6, 2] biquad state per wrench channel
    ft: jax.Array  # [6] filtered wrench, sensor (base) frame
    ft_dot: jax.Array  # [6]
    imu_bias: jax.Array  # [3] slowly drifting velocity-estimate bias
    v_h: jax.Array  # [3] waist velocity estimate (vx, vy in robot yaw frame, yaw rate)
    a_h: jax.Array  # [3] waist acceleration estimate (ax, ay, az)
    v_true_prev: jax.Array  # [3] previous true waist velocity (for the acceleration)


def init_sensors() -> SensorState:
    z3 = jnp.zeros(3)
    return SensorState(
        ft_z=jnp.zeros((6, 2)), ft=jnp.zeros(6), ft_dot=jnp.zeros(6), imu_bias=z3, v_h=z3,
        a_h=z3, v_true_prev=z3,
    )


def _yaw_rot_t(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, s], [-s, c]])  # world -> yaw frame


def sense(
    ss: SensorState,
    sc: SensorConfig,
    fs_hz: float,
    wrench_world: jax.Array,
    base_rot: jax.Array,
    waist_vel: jax.Array,
    heading_rate: jax.Array,
    robot_yaw: jax.Array,
    t: jax.Array,
    step_hz: jax.Array,
    rng,
) -> SensorState:
    """One 100 Hz sensor update: F/T (noise, 8 Hz low-pass, derivative) and waist IMU."""
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    dt = 1.0 / fs_hz
    # F/T sensor: the wrench the handle transmits, in the sensor (base) frame, with noise
    f_s = base_rot.T @ wrench_world[:3]
    t_s = base_rot.T @ wrench_world[3:]
    noise = jax.random.normal(k1, (6,)) * jnp.array([sc.ft_force_noise_n] * 3 + [sc.ft_torque_noise_nm] * 3)
    raw = jnp.concatenate([f_s, t_s]) + noise
    b, a = butterworth2(sc.ft_cutoff_hz, fs_hz)
    ft, ft_z = biquad_step(b, a, ss.ft_z, raw)
    ft_dot = (ft - ss.ft) / dt
    # waist IMU: velocity estimate with drifting bias; acceleration by differencing + gait bob
    speed = safe_norm(waist_vel)
    walking = jnp.minimum(speed / 0.3, 1.0)
    # walking sways the waist sideways once per stride (half the cadence)
    sway_dir = jnp.array([-waist_vel[1], waist_vel[0]]) / (speed + 1e-6)
    sway = sc.imu_sway_ms * walking * jnp.sin(jnp.pi * step_hz * t) * sway_dir
    v_xy = _yaw_rot_t(robot_yaw) @ (waist_vel + sway)
    v_true = jnp.array([v_xy[0], v_xy[1], heading_rate])
    bias = ss.imu_bias + sc.imu_bias_walk * jnp.sqrt(dt) * jax.random.normal(k2, (3,))
    v_h = v_true + bias + sc.imu_vel_noise * jax.random.normal(k3, (3,))
    bob = walking * 1.5 * jnp.sin(2 * jnp.pi * step_hz * t)
    acc = (v_true - ss.v_true_prev) / dt
    a_h = jnp.array([acc[0], acc[1], bob]) + sc.imu_acc_noise * jax.random.normal(k4, (3,))
    return SensorState(ft_z=ft_z, ft=ft, ft_dot=ft_dot, imu_bias=bias, v_h=v_h, a_h=a_h, v_true_prev=v_true)


def relative_state(
    waist_xy, waist_vel, heading, base_xy, base_vel_xy, robot_yaw
) -> jax.Array:  # eq. (4)
    """x_r = [r, r_dot, Delta psi] (eq. 4): waist relative to the base, in the robot yaw frame."""
    R = _yaw_rot_t(robot_yaw)
    r = R @ (waist_xy - base_xy)
    r_dot = R @ (waist_vel - base_vel_xy)
    dpsi = (heading - robot_yaw + jnp.pi) % (2 * jnp.pi) - jnp.pi
    return jnp.concatenate([r, r_dot, dpsi[None]])


def observation(ss: SensorState, x_r: jax.Array, xi: jax.Array) -> jax.Array:  # eq. (5)
    """o_k = [f_int, f_dot_int, x_r, v_h, a_h, xi] (eq. 5), [OBS_DIM]."""
    return jnp.concatenate([ss.ft[:3], ss.ft_dot[:3], x_r, ss.v_h, ss.a_h, xi])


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
