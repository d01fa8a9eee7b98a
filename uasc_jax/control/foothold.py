"""Terrain-aware foothold selection, eqs. (34)-(37), and swing trajectories."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from uasc_jax.control.geometry import CCW, polygon_margin
from uasc_jax.envs.terrain import TerrainMap
from uasc_jax.numerics import blend, from_heading, safe_norm, to_heading


@struct.dataclass
class FootholdParams:
    k_fb: jnp.ndarray  # Raibert velocity feedback (s), part of K_v in eq. (34)
    k_int: jnp.ndarray  # K_int of eq. (35), m/N
    k_eta: jnp.ndarray  # K_eta of eq. (35), m per unit risk gradient (1/m)
    lam_n: jnp.ndarray  # eq. (37) weights
    lam_t: jnp.ndarray
    lam_s: jnp.ndarray
    lam_k: jnp.ndarray
    reach_m: jnp.ndarray  # horizontal reach from the hip for J_kin
    supp_margin_m: jnp.ndarray  # desired capture-point margin in the support polygon (J_supp)
    temperature: jnp.ndarray  # soft-argmin temperature (smooth mode)
    clearance_m: jnp.ndarray  # nominal swing apex
    k_clear: jnp.ndarray  # extra apex per metre of local height variation
    latch_s: jnp.ndarray  # swing progress after which a swing foot's foothold is held (hold_late_swing)
    k_slick: jnp.ndarray  # J_terr per unit friction deficit of the map (unsafe_terrain)
    # push recovery (capture-point stepping, `push_level`): the Raibert gain k_fb rises towards the
    # capture-point time constant sqrt(h / g) at push level 1, and the stance widens by widen_push_m
    # push level 0 while the capture point is cp_margin_m inside the contacts, 1 once cp_span_m further
    # out: at 5 / 3 cm the push is met while the capture point is still 2 cm inside (50 N lateral
    # pulls, rough, 64 envs, falls terrain-aware / nominal: 17 / 15 at 2 / 5 cm, 4 / 4 at 5 / 3 cm;
    # without pulls, asphalt and rough: 0 / 64 falls in both, slip and tracking within 0.002)
    cp_margin_m: jnp.ndarray
    cp_span_m: jnp.ndarray
    k_cp: jnp.ndarray  # fraction of the capture-point gain reached at push level 1
    # widen_push_m: each foot this much further out sideways at push level 1, widen_pull_m more on the
    # side a sideways handle pull goes to (`push_widening`). 50 N lateral pulls, rough, 192 envs, seed 5,
    # falls terrain-aware / nominal (both sides alike): 19 / 14 at 0.08, 15 / 10 at 0.12, 9 / 8 at 0.16,
    # 5 / 7 at 0.20, 8 / 4 at 0.28; 0.12 + 0.08: 10 / 8. Both sides at 0.2 tips the robot under the
    # sustained 38 N, 2 s pull (terrain-aware, 64 envs: 2 falls on seed 77, 5 on seed 5 with 0.16 +
    # 0.06; 0.12 + 0.08: 0 and 0, as the previous 0.08 + 0)
    widen_push_m: jnp.ndarray
    widen_pull_m: jnp.ndarray  # more, on the side of a sideways handle pull (`push_widening`)
    latch_push_s: jnp.ndarray  # latch_s at push level 1 (1: a pushed swing foot follows its target to touchdown)
    # cross_min_m: a foothold stays this far on its own side of the base's sagittal plane (`no_crossing`).
    # Seed 5, falls terrain-aware / nominal, unguarded -> 6 cm: sustained 38 N / 2 s lateral pull, 256 envs,
    # 6 / 1 -> 4 / 0; 50 N lateral pulls, rough, 192 envs, 10 / 10 -> 6 / 7; 50 N backward, rough, 3 / 3 -> 3 / 4.
    # With it, the swing PD at kp_swing 600 (fewer torque-limit hits) gave 2 / 0, 3 / 4 but 12 aware backward
    cross_min_m: jnp.ndarray


def foothold_params() -> FootholdParams:
    # lam_s, supp_margin_m: at 3000 / 0.10 the support term never outweighed lam_n's cost of the 4 cm
    # candidate step, so terrain-aware footholds were the nominal ones plus noise (rough, 32 envs x 20 s,
    # mean margin 9.64 cm vs nominal 9.65); 1e5 / 0.12: 10.78 cm, no slip, v/w error 0.008 / 0.014
    # (0.15: 11.66 cm but 0.011 / 0.015). Those runs walked forward, before the slick patches. The nominal
    # stance is 14.2 cm wide on each side of the base (hip 4.65 + thigh 9.55 cm), so 12 cm of margin left
    # 2.2 cm to a capture point that leads a sideways walk by v sqrt(h / g) (0.13 m/s uses it up); past
    # that lam_s 1e5 outweighs every other term and the guided sideways walks slipped three support phases
    # in a row on the slick patches (the full protocol at 5692ee0: 14 slip failures of 150 against 3 with
    # nominal footholds, all sideways). Chosen on the tuning trials (`python scripts/protocol_variants.py
    # --tuning Ours Ours:foothold.supp_margin_m=0.10 Ours:foothold.supp_margin_m=0.08`, 150 trials, seed
    # 777, training operators): success 85.3 / 89.3 / 92.7 % at 0.12 / 0.10 / 0.08, slip rate 2.41 / 1.91
    # / 1.63 %, margin 8.80 / 8.40 / 8.07 cm.
    a = jnp.asarray
    return FootholdParams(
        k_fb=a(0.08), k_int=a(0.003), k_eta=a(0.002), lam_n=a(1500.0), lam_t=a(10.0), lam_s=a(1.0e5),
        lam_k=a(2000.0), reach_m=a(0.2), supp_margin_m=a(0.08), temperature=a(0.05),
        clearance_m=a(0.07), k_clear=a(0.8), latch_s=a(0.5), k_slick=a(3.0),
        cp_margin_m=a(0.05), cp_span_m=a(0.03), k_cp=a(1.0), widen_push_m=a(0.12), widen_pull_m=a(0.08),
        latch_push_s=a(1.0), cross_min_m=a(0.06),
    )


_G = 0.08 * np.linspace(-1, 1, 5)
CANDIDATE_OFFSETS = np.stack(np.meshgrid(_G, _G, indexing="ij"), -1).reshape(-1, 2)  # [25, 2]


def nominal_foothold(hip_xy, yaw, r_ref, u, t_step, k_fb, v_err_xy, hip_body):  # eq. (34)
    """p_nom = p_hip + R(psi) r_ref + K_v u T_step (per leg; [4, 2]).

    K_v maps the base command to each hip's planar velocity (including the yaw-rate term);
    T_step [4] (or scalar) is how far ahead in time the foot should land relative to the hip's
    current position: the remaining swing time plus half the stance (the hip then passes over the
    foot at mid-stance). A Raibert velocity feedback k_fb (v - v_cmd) is added.
    """
    v_hip_body = jnp.stack([u[0] - u[2] * hip_body[:, 1], u[1] + u[2] * hip_body[:, 0]], -1)  # [4, 2]
    v_hip = from_heading(v_hip_body, yaw)
    t_step = jnp.broadcast_to(jnp.asarray(t_step), (hip_xy.shape[0],))
    return hip_xy + from_heading(r_ref, yaw) + v_hip * t_step[:, None] + k_fb * v_err_xy


def push_level(fp: FootholdParams, margin_contact):
    """Push level in [0, 1] from the capture point's margin in the polygon of the feet's actual
    contacts (capture-point stepping, Pratt et al. 2006, "Capture Point: A Step toward Humanoid Push
    Recovery"): 0 while it is at least cp_margin_m inside, 1 once it is cp_span_m further out."""
    return jnp.clip((fp.cp_margin_m - margin_contact) / fp.cp_span_m, 0.0, 1.0)


def capture_offset(fp: FootholdParams, push, v_err_xy, com_height, k_fb, f_ext_xy, mass, lever_h):
    """Extra foothold offset [2] of a pushed robot, in proportion to push x k_cp: the Raibert
    feedback k_fb (v - v_cmd) raised to the capture point's sqrt(h / g) (v - v_cmd), plus the shift
    of the centre of pressure that balances a sustained external force f_ext applied lever_h above
    the ground (the handle's grip): with the feet holding the force, the moment about the COM is
    f_ext (lever_h - h) from the handle plus f_ext h from the feet, so the support must move
    f_ext lever_h / (m g) towards the pull (the linear inverted pendulum with an external force),
    and the swing feet land where the pushed body can be caught."""
    t_cp = jnp.sqrt(com_height / 9.81)
    return push * fp.k_cp * (jnp.maximum(t_cp - k_fb, 0.0) * v_err_xy + f_ext_xy * lever_h / (mass * 9.81))


def biased_foothold(p_nom, f_int_xy, grad_eta, k_int, k_eta):  # eq. (35)
    """p_bias = p_nom + K_int f_int + K_eta grad(eta): step with the pull, away from risk."""
    return p_nom + k_int * f_int_xy - k_eta * grad_eta


def map_sample(tmap: TerrainMap, field: jax.Array, xy: jax.Array, yaw, base_xy, res, ahead, n):
    """Bilinear sample of a map field [C, C] at world xy [..., 2] (clamped to the map)."""
    local = to_heading(xy - base_xy, yaw)
    lx, ly = local[..., 0] - ahead, local[..., 1]
    k = (n - 1) / 2
    i = jnp.clip(lx / res + k, 0.0, n - 1.000001)
    j = jnp.clip(ly / res + k, 0.0, n - 1.000001)
    i0, j0 = jnp.floor(i).astype(jnp.int32), jnp.floor(j).astype(jnp.int32)
    fi, fj = i - i0, j - j0
    v00, v10 = field[i0, j0], field[i0 + 1, j0]
    v01, v11 = field[i0, j0 + 1], field[i0 + 1, j0 + 1]
    return (1 - fi) * (1 - fj) * v00 + fi * (1 - fj) * v10 + (1 - fi) * fj * v01 + fi * fj * v11


def unsafe_terrain(tmap: TerrainMap, mu_class, k_slick):  # J_terr of eq. (37), per map cell
    """1 - rho + o (steep, broken or occupied ground) + k_slick * the friction deficit of the cell,
    max(1 - mu / mu_class, 0), relative to the class friction that the WBC's cone assumes."""
    slick = jnp.clip(1.0 - tmap.mu / mu_class, 0.0, 1.0)
    return (1.0 - tmap.rho) + tmap.o + k_slick * slick


def foothold_cost(p, p_bias, hip_xy, icp_xy, others_xy, leg, unsafe, fp: FootholdParams):  # eq. (37)
    """J_f = lam_n ||p - p_bias||^2 + lam_t J_terr + lam_s J_supp + lam_k J_kin for candidates
    p [K, 2] of leg `leg`; `unsafe` [K] is J_terr (`unsafe_terrain`, from M_k).

    J_supp = max(supp_margin_m - d, 0)^2 where d is the margin of the instantaneous capture point
    icp_xy inside the support polygon that the candidate forms with the other legs' footholds
    others_xy [4, 2] (row `leg` is replaced by the candidate)."""
    j_n = jnp.sum((p - p_bias) ** 2, -1)
    margin = jax.vmap(lambda c: polygon_margin(others_xy.at[leg].set(c)[CCW], icp_xy))(p)
    j_s = jnp.maximum(fp.supp_margin_m - margin, 0.0) ** 2
    j_k = jnp.maximum(safe_norm(p - hip_xy, axis=-1) - fp.reach_m, 0.0) ** 2
    return fp.lam_n * j_n + fp.lam_t * unsafe + fp.lam_s * j_s + fp.lam_k * j_k


def select_foothold(costs, candidates, smooth: bool, temperature):  # eq. (36)
    """argmin over candidates [K, 2]; `smooth` gives the differentiable soft-argmin."""
    if smooth:
        w = jax.nn.softmax(-costs / temperature)
        return w @ candidates
    return candidates[jnp.argmin(costs)]


def push_widening(fp: FootholdParams, push, side, f_xy):
    """Outward lateral offset [4] of each foot's reference at push level `push`: widen_push_m on both
    sides, plus widen_pull_m times the sideways share of the handle force f_xy (base frame) on the
    side it pulls towards. `side` [4] is +1 for the left feet, -1 for the right."""
    share = jnp.maximum(side * f_xy[1], 0.0) / jnp.maximum(safe_norm(f_xy), 1e-3)
    return push * (fp.widen_push_m + fp.widen_pull_m * share)


def no_crossing(p_xy, base_xy, yaw, side, min_m):
    """Footholds [4, 2] moved sideways (heading frame) so that each lies at least min_m on its own
    side of the base's sagittal plane (`side` [4]: +1 left feet, -1 right): a right foot never lands
    left of a left one. The capture-point offset and the Raibert feedback shift every foot towards a
    sideways push, and under a sustained pull the far-side rear foot was planned across the midline."""
    y = to_heading(p_xy - base_xy, yaw)[:, 1]
    dy = side * jnp.maximum(side * y, min_m) - y
    return p_xy + from_heading(jnp.stack([jnp.zeros_like(dy), dy], -1), yaw)


def push_latch(fp: FootholdParams, push):
    """The swing progress after which a foothold is held, at push level `push`: latch_s unpushed,
    latch_push_s at push level 1. A pushed robot's capture point keeps moving during the swing, and
    a foot that lands where the capture point was at mid-swing lands behind it (50 N lateral pulls,
    asphalt, nominal footholds, 64 envs: 13 falls with latch_s 0.5, 6 with 0.9, 5 with 1.0)."""
    return blend(fp.latch_s, fp.latch_push_s, push)


def hold_late_swing(target, prev, stance, s, latch_s):
    """Footholds [4, 3]: a swing leg past swing progress `latch_s` keeps its previous target.

    Re-planning at 100 Hz moves the target with the velocity feedback and the map noise; a target
    that still moves in the last part of the swing drags the foot in sideways at touchdown, where it
    slides (rough ground, 32 envs x 20 s: slip rate 0.097 -> 0.076 with latch_s 0.5)."""
    held = (~stance) & (s > latch_s)
    return jnp.where(held[:, None], prev, target)


def swing_point(p0, p1, s, apex):
    """Swing foot position [3] at progress s in [0, 1] from p0 to p1 with a sine apex."""
    b = s * s * (3 - 2 * s)
    xy = p0[:2] + b * (p1[:2] - p0[:2])
    z = p0[2] + b * (p1[2] - p0[2]) + apex * jnp.sin(jnp.pi * s)
    return jnp.concatenate([xy, z[None]])


def swing_velocity(p0, p1, s, apex, t_swing):
    db = 6 * s * (1 - s) / t_swing
    vxy = db * (p1[:2] - p0[:2])
    vz = db * (p1[2] - p0[2]) + apex * jnp.pi * jnp.cos(jnp.pi * s) / t_swing
    return jnp.concatenate([vxy, vz[None]])
