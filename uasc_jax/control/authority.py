"""Locomotion risk and the authority law of the shared-control layer (paper Sec. IV, eqs. 20-28).

Pure, jit-able, vmap-able and differentiable functions of one `AuthorityParams` pytree (the
parameters the tuning issue optimises: risk weights, authority bounds, the filter and disagreement
gains, the critical thresholds). The 50 Hz `plan` of the shared controller (Algorithm 1) composes
them; here they are the equations, each named and tested by hand.

Units: forces in N, distances in m, commands [vx, vy, wz] in m/s, m/s, rad/s.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.envs.operator import VELOCITY_LIMITS
from uasc_jax.numerics import safe_norm

# eq. (21): [w_h, w_s, w_o, w_f, w_d], the paper's Go2 values (they sum to 1)
RISK_WEIGHTS = (0.18, 0.18, 0.20, 0.22, 0.22)
RISK_WEIGHT_NAMES = ("w_h", "w_s", "w_o", "w_f", "w_d")
RISK_CUES = ("height_variation", "slope", "obstacle_proximity", "interaction_load", "stability_loss")


@struct.dataclass
class AuthorityParams:
    """Parameters of eqs. (21)-(28). Defaults (`authority_params`) carry Table I's values; beta,
    lambda_delta and W_u are not given in the paper (their choice is documented there)."""

    risk_weights: jax.Array  # [5] eq. (21), on the simplex
    alpha_min: jax.Array  # eq. (23), Table I: 0.20
    alpha_max: jax.Array  # eq. (23), Table I: 0.90
    beta: jax.Array  # eq. (24) filter constant in (0, 1), per 50 Hz tick
    w_u: jax.Array  # [3] eq. (25) diagonal of W_u (s/m, s/m, s/rad): disagreement in command units
    lambda_delta: jax.Array  # eq. (26) authority decay per unit disagreement
    f_max: jax.Array  # eq. (21) normaliser of the interaction load (N)
    dh_max: jax.Array  # normaliser of the terrain-height variation (m)
    slope_max: jax.Array  # normaliser of the slope (rad)
    d_obs_max: jax.Array  # obstacle clearance at which proximity stops counting (m)
    d_stab_max: jax.Array  # support margin at which stability loss stops counting (m)
    eta_crit: jax.Array  # eq. (28), Table I: 0.82
    f_crit: jax.Array  # eq. (28), Table I: 38 N
    d_crit: jax.Array  # eq. (28), Table I: 2.5 cm


def authority_params(**overrides) -> AuthorityParams:
    """The paper's values (Table I, eq. 21). beta 0.9 per 50 Hz tick (a ~0.2 s time constant of
    eq. 24), W_u = diag(1, 1, 0.5) (a yaw-rate disagreement of 1 rad/s weighs like 0.5 m/s),
    lambda_delta 2 (a 0.35 m/s disagreement halves the authority). The normalisers: f_max = 2 f_crit
    (76 N: the critical force is half the load scale); dh_max 0.08 m (about the swing apex, 0.07 m) and
    slope_max 0.10 rad, so that the map's ground ahead reads ~0.3 / ~0.1 on asphalt (the relief of
    0.005 m map noise over the cells is ~0.024 m) and 0.5-1 in the rough and block sections
    (`map_risk_inputs`); d_obs_max 1.0 m (the map's reach: an obstacle anywhere in it counts),
    d_stab_max 0.12 m (the footholds' target margin)."""
    p = dict(
        risk_weights=jnp.asarray(RISK_WEIGHTS, jnp.float32), alpha_min=0.20, alpha_max=0.90, beta=0.9,
        w_u=jnp.asarray([1.0, 1.0, 0.5], jnp.float32), lambda_delta=2.0, f_max=76.0, dh_max=0.08,
        slope_max=0.10, d_obs_max=1.0, d_stab_max=0.12, eta_crit=0.82, f_crit=38.0, d_crit=0.025,
    )
    unknown = sorted(set(overrides) - set(p))
    if unknown:
        raise ValueError(f"authority_params: unknown fields {unknown}; allowed: {sorted(p)}")
    p.update(overrides)
    return AuthorityParams(**{k: jnp.asarray(v, jnp.float32) for k, v in p.items()})


# Planar unit direction of each maneuver class (MANEUVERS order; the S-bend goes forward while it weaves).
MANEUVER_DIRECTIONS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0), (1.0, 0.0))


@struct.dataclass
class HumanCommandParams:
    """Parameters of Phi (eq. 17)."""

    limits: jax.Array  # [3] |vx|, |vy|, |wz| of the feasible command box (m/s, m/s, rad/s)
    r_nom: jax.Array  # [2] nominal waist position relative to the base (robot yaw frame, m)
    k_r: jax.Array  # [2] relative-position correction (1/s): the robot keeps the person at r_nom
    shrink: jax.Array  # 1: an ambiguous posterior shortens the direction (the default); 0: unit direction


# The relative state both commands keep (Phi of eq. 17 and J_prog of eq. 19): the person's waist
# R_NOM_M behind the base (the mean tracked position in the shipped data), corrected at K_R 1/s along
# the walking axis and not sideways (the person steers sideways)
R_NOM_M = (-0.65, 0.0)
K_R = (0.5, 0.0)


# below this length of the posterior-weighted direction, Phi without the shrink (shrink = 0) scales the
# direction by |d| / DIRECTION_FLOOR instead of normalising it: a posterior split evenly between opposite
# classes has no direction to normalise
DIRECTION_FLOOR = 0.1


def human_command_params(shrink: float = 1.0) -> HumanCommandParams:
    """Table I's guidance limits (`operator.VELOCITY_LIMITS`), R_NOM_M and K_R; `shrink` 1 (the default
    reading of Phi, see `human_command`) or 0 (the direction normalised)."""
    return HumanCommandParams(limits=jnp.asarray(VELOCITY_LIMITS, jnp.float32),
                              r_nom=jnp.asarray(R_NOM_M, jnp.float32), k_r=jnp.asarray(K_R, jnp.float32),
                              shrink=jnp.asarray(shrink, jnp.float32))


def direction_scale(shrink, d_norm):
    """The factor on Phi's posterior-weighted direction d: 1 with the shrink (|d| itself scales v_d), and
    1 / max(|d|, DIRECTION_FLOOR) without it (unit length, v_d at full speed); linear in `shrink` between."""
    return shrink + (1.0 - shrink) / jnp.maximum(d_norm, DIRECTION_FLOOR)


def human_command(hp: HumanCommandParams, v_d, w_d, mu: jax.Array, x_r: jax.Array) -> jax.Array:  # eq. (17)
    """u_h* = Phi(v_d, w_d, mu, x_r) (eq. 17): a base command [vx, vy, wz] inside the feasible box.

    The planar direction is the posterior-weighted mean of the classes' directions
    (MANEUVER_DIRECTIONS); its length (1 when one class is certain, less when the posterior splits
    between opposite directions) scales the intended speed v_d, so an ambiguous intent moves the robot
    more slowly. The paper does not say whether Phi shrinks; the authority (eq. 23) counts the same
    uncertainty through gamma again, so `hp.shrink` = 0 normalises the direction instead
    (`direction_scale`; the authority sweep runs both). The yaw rate is the intended w_d. The relative
    state adds k_r (r - r_nom): a person who falls behind (r_x below r_nom) slows the robot, one who
    crowds it speeds it up."""
    d = mu @ jnp.asarray(MANEUVER_DIRECTIONS, jnp.float32)
    d = d * direction_scale(hp.shrink, safe_norm(d))
    v = jnp.maximum(v_d, 0.0) * d + hp.k_r * (x_r[:2] - hp.r_nom)
    u = jnp.concatenate([v, jnp.asarray(w_d)[None]])
    return jnp.clip(u, -hp.limits, hp.limits)


def risk_descriptor(dh, slope, rho, d_obs, d_stab) -> jax.Array:  # eq. (20)
    """m_k = [Delta h, s, rho, d_obs, d_stab] (eq. 20), [5] (m, rad, 1, m, m)."""
    return jnp.stack([jnp.asarray(dh), jnp.asarray(slope), jnp.asarray(rho), jnp.asarray(d_obs), jnp.asarray(d_stab)])


def risk_cues(p: AuthorityParams, m_k: jax.Array, f_int: jax.Array) -> jax.Array:
    """The five normalised cues of eq. (21), each in [0, 1] (order RISK_CUES): bar Delta h,
    bar s, 1 - bar d_obs, |f_int| / f_max, 1 - bar d_stab (bars: clip(x / x_max, 0, 1)).
    Traversability rho is part of m_k (eq. 20) but not of eq. (21)."""
    dh, s, _, d_obs, d_stab = m_k[0], m_k[1], m_k[2], m_k[3], m_k[4]
    fn = safe_norm(f_int)
    return jnp.stack([
        jnp.clip(dh / p.dh_max, 0.0, 1.0),
        jnp.clip(s / p.slope_max, 0.0, 1.0),
        1.0 - jnp.clip(d_obs / p.d_obs_max, 0.0, 1.0),
        jnp.clip(fn / p.f_max, 0.0, 1.0),
        1.0 - jnp.clip(d_stab / p.d_stab_max, 0.0, 1.0),
    ])


def unclipped_risk(weights: jax.Array, cues: jax.Array) -> jax.Array:
    """The weighted sum inside eq. (21) before clipping."""
    return jnp.dot(weights, cues)


def locomotion_risk(p: AuthorityParams, cues: jax.Array) -> jax.Array:  # eq. (21)
    """eta_k = clip(sum_i w_i cue_i, 0, 1) (eq. 21)."""
    return jnp.clip(unclipped_risk(p.risk_weights, cues), 0.0, 1.0)


def risk_change_bound(w: np.ndarray, w_prime: np.ndarray) -> float:  # eq. (22)
    """|eta' - eta| <= 0.5 ||w' - w||_1 for cues in [0, 1] and weights summing to 1 (eq. 22)."""
    return 0.5 * float(np.abs(np.asarray(w_prime) - np.asarray(w)).sum())


def perturbed_weight_corners(w=RISK_WEIGHTS, frac: float = 0.1) -> np.ndarray:
    """The 2^5 corners of eq. (22)'s analysis: each weight scaled by 1 -+ frac, renormalised. [32, 5]."""
    w = np.asarray(w, np.float64)
    out = []
    for signs in itertools.product((-1.0, 1.0), repeat=len(w)):
        v = w * (1 + frac * np.asarray(signs))
        out.append(v / v.sum())
    return np.asarray(out)


def authority(p: AuthorityParams, gamma, eta) -> jax.Array:  # eq. (23)
    """alpha_k = clip(alpha_min + (alpha_max - alpha_min) gamma (1 - eta), alpha_min, alpha_max)."""
    return jnp.clip(p.alpha_min + (p.alpha_max - p.alpha_min) * gamma * (1.0 - eta), p.alpha_min, p.alpha_max)


def filter_authority(p: AuthorityParams, alpha_bar_prev, alpha) -> jax.Array:  # eq. (24)
    """bar alpha_k = beta bar alpha_{k-1} + (1 - beta) alpha_k."""
    return p.beta * alpha_bar_prev + (1.0 - p.beta) * alpha


def disagreement(p: AuthorityParams, u_h: jax.Array, u_r: jax.Array) -> jax.Array:  # eq. (25)
    """delta_k = || W_u (u_h* - u_r*) ||_2 (eq. 25), W_u diagonal."""
    return safe_norm(p.w_u * (u_h - u_r))


def effective_authority(p: AuthorityParams, alpha_bar, delta) -> jax.Array:  # eq. (26)
    """tilde alpha_k = bar alpha_k exp(-lambda_delta delta_k)."""
    return alpha_bar * jnp.exp(-p.lambda_delta * delta)


def blend(alpha_eff, u_h: jax.Array, u_r: jax.Array) -> jax.Array:  # eq. (27)
    """u_k = tilde alpha u_h* + (1 - tilde alpha) u_r*."""
    return alpha_eff * u_h + (1.0 - alpha_eff) * u_r


def critical(p: AuthorityParams, f_int: jax.Array, eta, d_stab) -> jax.Array:  # eq. (28)
    """S_crit: |f_int| > f_crit or eta > eta_crit or d_stab < d_crit (eq. 28)."""
    return (safe_norm(f_int) > p.f_crit) | (eta > p.eta_crit) | (d_stab < p.d_crit)


def shared_command(p: AuthorityParams, u_h, u_r, u_safe, gamma, eta, alpha_bar_prev, f_int, d_stab,
                   adaptive=1.0, alpha_const=1.0, use_critical=True):
    """One tick of Algorithm 1's steps 6-11: (u_k, bar alpha_k, diagnostics dict).

    `adaptive` mixes the effective authority of eqs. (23)-(26) (1) with the constant `alpha_const`
    (0), `use_critical` switches the critical set (eq. 28) on: the switches of the baseline methods
    (`control.shared.MethodParams`). Non-finite inputs make the tick critical (the conservative safe
    command) whatever the switches, never a NaN command."""
    alpha = authority(p, gamma, eta)
    alpha_bar = filter_authority(p, alpha_bar_prev, alpha)
    delta = disagreement(p, u_h, u_r)
    alpha_eff = adaptive * effective_authority(p, alpha_bar, delta) + (1.0 - adaptive) * alpha_const
    u = blend(alpha_eff, u_h, u_r)
    finite = jnp.all(jnp.isfinite(u)) & jnp.isfinite(eta) & jnp.isfinite(d_stab) & jnp.all(jnp.isfinite(f_int))
    crit = (critical(p, jnp.where(jnp.isfinite(f_int), f_int, 0.0), eta, d_stab) & use_critical) | ~finite
    u = jnp.where(crit, u_safe, u)
    alpha_bar = jnp.where(jnp.isfinite(alpha_bar), alpha_bar, p.alpha_min)
    return u, alpha_bar, {"alpha": alpha, "alpha_bar": alpha_bar, "alpha_eff": alpha_eff, "delta": delta,
                          "critical": crit}
