"""Gait scheduler, eqs. (29)-(32): trot with risk- and load-adaptive frequency and duty factor."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from uasc_jax.constants import TROT_OFFSETS
from uasc_jax.numerics import blend


@struct.dataclass
class GaitParams:
    f0_hz: jnp.ndarray  # nominal gait frequency
    k_fu: jnp.ndarray  # frequency gain per m/s of command
    k_feta: jnp.ndarray  # frequency reduction per unit risk
    f_min_hz: jnp.ndarray
    f_max_hz: jnp.ndarray
    zeta0: jnp.ndarray  # nominal duty factor
    k_zeta_eta: jnp.ndarray  # duty-factor gain on risk
    k_zeta_f: jnp.ndarray  # duty-factor gain on normalised interaction load
    k_zeta_lat: jnp.ndarray  # extra duty-factor gain on the normalised sideways load (bracing)
    zeta_min: jnp.ndarray
    zeta_max: jnp.ndarray
    f_max_n: jnp.ndarray  # interaction-force normaliser (N)
    # push recovery (`locomotion`, capture-point stepping): at push level 1 the steps come
    # k_f_push Hz faster (an early, shortened catching step), up to f_push_max_hz instead of
    # f_max_hz, and the stance is k_zeta_push longer. 1 Hz / 3.5 Hz -> 2 Hz / 4.5 Hz (seed 5, falls
    # terrain-aware / nominal): 50 N lateral pulls, rough, 192 envs, 7 / 7 -> 0 / 1; 50 N backward,
    # rough, 2 / 5 -> 2 / 5; the sustained 38 N / 2 s lateral pull, 256 envs, 0 / 0 (4 / 0 at 1 / 3.5 Hz
    # before the geometry refactor; on seed 77 1 -> 0 of 256 terrain-aware): the runaway envs, carried
    # sideways at 1.5-2 m/s with every foot under the body, are caught by the faster steps. A longer
    # stance under a sideways load does the opposite (`k_zeta_lat` 0.1: 138 of 256 falls, 0.25: 147;
    # -0.1: 2, -0.2: 16, with K_int 0.006)
    k_f_push: jnp.ndarray
    k_zeta_push: jnp.ndarray
    f_push_max_hz: jnp.ndarray


def gait_params() -> GaitParams:
    a = jnp.asarray
    return GaitParams(
        f0_hz=a(2.4), k_fu=a(0.5), k_feta=a(0.6), f_min_hz=a(1.6), f_max_hz=a(3.0),
        zeta0=a(0.62), k_zeta_eta=a(0.2), k_zeta_f=a(0.1), k_zeta_lat=a(0.0), zeta_min=a(0.5),
        zeta_max=a(0.75),
        f_max_n=a(38.0), k_f_push=a(2.0), k_zeta_push=a(0.0), f_push_max_hz=a(4.5),
    )


def gait_frequency(p: GaitParams, u_norm, eta):  # eq. (30)
    """f_g = Gamma_f(||u||, eta): faster steps for faster commands, slower under risk."""
    return jnp.clip(p.f0_hz + p.k_fu * u_norm - p.k_feta * eta, p.f_min_hz, p.f_max_hz)


def duty_factor(p: GaitParams, eta, f_int_norm, f_lat=0.0):  # eq. (31)
    """zeta = Gamma_zeta(eta, ||f_int||): longer stance under risk or interaction load; a sideways
    load |f_lat| (base frame) adds k_zeta_lat: a diagonal trot pair cannot resist the roll moment
    of a sideways pull on the handle, four feet can."""
    load = p.k_zeta_f * f_int_norm / p.f_max_n + p.k_zeta_lat * jnp.abs(f_lat) / p.f_max_n
    return jnp.clip(p.zeta0 + p.k_zeta_eta * eta + load, p.zeta_min, p.zeta_max)


def push_frequency(p: GaitParams, f_g, push):
    """The gait frequency at push level `push` in [0, 1]: k_f_push Hz more, at most f_max_hz
    blended towards f_push_max_hz (the unpushed gait keeps its own bound)."""
    return jnp.minimum(f_g + p.k_f_push * push, blend(p.f_max_hz, p.f_push_max_hz, push))


def swing_duration(f_g, zeta):  # eq. (32)
    """T_s = Gamma_T(f_g, zeta) = (1 - zeta) / f_g."""
    return (1.0 - zeta) / f_g


def advance_phase(phase, f_g, dt):
    """Global gait phase in [0, 1); continuous when f_g changes (only the rate changes)."""
    return (phase + f_g * dt) % 1.0


def leg_phases(phase):
    """[4] per-leg phases of the trot (diagonal pairs in phase)."""
    return (phase + jnp.asarray(TROT_OFFSETS)) % 1.0


def contact_schedule(phase, zeta):  # eq. (29)
    """chi [4] (1 = stance) and swing progress s in [0, 1] per leg: stance first, then swing."""
    lp = leg_phases(phase)
    chi = lp < zeta
    s = jnp.clip((lp - zeta) / (1.0 - zeta), 0.0, 1.0)
    return chi, s
