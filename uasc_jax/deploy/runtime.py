"""Algorithm 1 of "Uncertainty Adaptive Shared Control with Multimodal Intent Fusion for Human-Guided
Quadruped Locomotion on Uneven Terrain" for one 50 Hz tick, in NumPy: what
`uasc_jax.control.shared.SharedController.tick` computes in JAX, read from an exported artifact
(`eval/export.py`). Nothing here imports jax, flax or mujoco.

Each function names the equation it reproduces; the JAX originals are the reference (tests compare the
two on recorded closed-loop trials).
"""

from __future__ import annotations

import hashlib
import json
import math
import os

import numpy as np

SCHEMA_VERSION = 6  # 2: the terrain cues weigh the map by risk_window (parameters.risk_ramp_m); 3: Phi's shrink,
# J_prog's prog_to_uh and yaw_opt (refused unless 0), the method's admittance_gamma; 4: the fault monitor
# (parameters.monitor, monitor_flags, robot_only_flags); 5: the F/T against the robot's dynamics
# (parameters.monitor's ft_dyn_* and sensor_dt, the optional input dyn_samples, the flag ft_dynamics); 6: its
# contact hold only near an obstacle (parameters.monitor's ft_dyn_near_m, clearance_index, clearance_scale_m)
F = np.float32


class ArtifactError(ValueError):
    """The artifact directory is missing, incomplete, corrupt or of another schema. Names the path."""


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---- the intent ensemble (eqs. 7-13) -----------------------------------------------------------

def dense(p, x):
    return x @ p["kernel"] + p["bias"]


class Ensemble:
    """The intent ensemble (eqs. 7-13) over a sliding window, members batched. The encoders (eqs. 7-9)
    and the GRU's input projections act on each sample alone, so they are computed once per sample and
    kept in a ring buffer beside the window; each tick runs the GRU (flax.linen.GRUCell: r, z gates, the
    reset applied to the recurrent term with its bias; eq. 10) over the window from a zero carry, and
    the heads (eqs. 11-13).

    Arranged for few NumPy calls (the tick budget is 1 ms): the first encoder layers of all branches and
    members are one matrix on the shared sample, the second layers one block-diagonal matrix per member;
    the gates use
    sigmoid(a) = (1 + tanh(a / 2)) / 2 with the halves folded into the weights; the first step starts from
    the zero carry without a product; the three heads are one
    matrix."""

    def __init__(self, members: list, branches, mean, std, window: int):
        st = lambda f: np.stack([f(p) for p in members])  # noqa: E731
        n_e = len(members)
        self.mean, self.std = mean, std
        d_in = len(mean)
        enc = [(lo, hi, {k: st(lambda p, n=n, k=k: p[f"phi_{n[0]}"][k[0]][k[1]])
                         for k in (("fc1", "kernel"), ("fc1", "bias"), ("fc2", "kernel"), ("fc2", "bias"))})
               for n, (lo, hi) in branches]
        u = enc[0][2][("fc1", "kernel")].shape[-1]
        nb = len(enc)
        w1 = np.zeros((d_in, n_e, nb * u), F)
        b1 = np.zeros((n_e, nb * u), F)
        w2 = np.zeros((n_e, nb * u, nb * u), F)
        b2 = np.zeros((n_e, nb * u), F)
        for j, (lo, hi, e) in enumerate(enc):
            sl = slice(j * u, (j + 1) * u)
            w1[lo:hi, :, sl] = e[("fc1", "kernel")].transpose(1, 0, 2)
            b1[:, sl] = e[("fc1", "bias")]
            w2[:, sl, sl] = e[("fc2", "kernel")]
            b2[:, sl] = e[("fc2", "bias")]
        self.w1, self.b1 = w1.reshape(d_in, n_e * nb * u), b1.reshape(-1)
        self.w2, self.b2 = w2, b2[:, None]
        self.n_e, self.feat = n_e, nb * u
        g = lambda name, part: st(lambda p: p["gru"][name][part])  # noqa: E731
        H = self.hdim = g("hn", "kernel").shape[1]
        half = np.concatenate([np.full(2 * H, 0.5, F), np.ones(H, F)])  # r, z pre-activations halved
        self.w_in = np.concatenate([g("ir", "kernel"), g("iz", "kernel"), g("in", "kernel")], -1) * half
        self.b_in = (np.concatenate([g("ir", "bias"), g("iz", "bias"), g("in", "bias")], -1) * half)[:, None]
        b_hn = g("hn", "bias")
        w_h = np.concatenate([g("hr", "kernel"), g("hz", "kernel"), g("hn", "kernel")], -1)  # [E, H, 3H]
        b_h = np.concatenate([np.zeros_like(b_hn), np.zeros_like(b_hn), b_hn], -1)
        self.w_h = np.ascontiguousarray(w_h * np.concatenate([np.full(2 * H, 0.5, F), np.ones(H, F)]))
        self.b_h = b_h[:, None]
        self.w_head = np.concatenate([st(lambda p, h=h: p[h]["kernel"]) for h in ("head_v", "head_w", "head_mu")], -1)
        self.b_head = np.concatenate([st(lambda p, h=h: p[h]["bias"]) for h in ("head_v", "head_w", "head_mu")], -1)[:, None]
        self.window = window
        self.reset()

    def project(self, obs):
        """Encoders and GRU input projections of raw samples obs [N, OBS_DIM] -> [E, N, 3H]."""
        x = ((obs - self.mean) / self.std).astype(F)
        h1 = np.tanh(x @ self.w1 + self.b1).reshape(len(x), self.n_e, self.feat).transpose(1, 0, 2)
        return np.tanh(h1 @ self.w2 + self.b2) @ self.w_in + self.b_in

    def reset(self):
        self.proj = np.repeat(self.project(np.zeros((1, len(self.mean)), F)), self.window, 1)  # [E, W, 3H]

    def push(self, obs):
        self.proj = np.concatenate([self.proj[:, 1:], self.project(obs[None])], 1)

    def outputs(self, proj=None):
        """(v [E, N], w [E, N], logits [E, N, 5]) over windows of projections [E, N, W, 3H]."""
        proj = self.proj[:, None] if proj is None else proj
        H = self.hdim
        # step 0 from the zero carry: the recurrent term is its bias alone
        hp = self.b_h
        xp = proj[:, :, 0]
        rz = np.tanh(xp[..., :2 * H] + hp[..., :2 * H]) * 0.5 + 0.5  # sigmoid of r and z
        n = np.tanh(xp[..., 2 * H:] + rz[..., :H] * hp[..., 2 * H:])
        h = n - rz[..., H:] * n
        w_h, b_h = self.w_h, self.b_h
        for t in range(1, proj.shape[2]):  # in place: eight array operations per step
            xp = proj[:, :, t]
            hp = np.matmul(h, w_h)
            hp += b_h
            a = xp[..., :2 * H] + hp[..., :2 * H]
            np.tanh(a, out=a)
            a *= 0.5
            a += 0.5  # sigmoid of r and z
            n = a[..., :H] * hp[..., 2 * H:]
            n += xp[..., 2 * H:]
            np.tanh(n, out=n)
            h -= n
            h *= a[..., H:]
            h += n  # (1 - z) n + z h
        out = h @ self.w_head + self.b_head
        return out[..., 0], out[..., 1], out[..., 2:]

    def windows(self, windows):
        """Outputs over raw windows [N, W, OBS_DIM] (the replay's batch check)."""
        n, w, d = windows.shape
        return self.outputs(self.project(windows.reshape(-1, d)).reshape(-1, n, w, 3 * self.hdim))


def confidence(lambda_h, lambda_sigma, mu, v, w):  # eqs. (14)-(16)
    """gamma = clip(1 - lambda_H H(mu) / log M - lambda_sigma sigma^2, 0, 1): H of eq. (14) over the
    mean posterior mu (a list), sigma^2 of eq. (15) the members' variance of v and w (lists), averaged."""
    e = len(v)
    vm, wm = sum(v) / e, sum(w) / e
    sigma2 = 0.5 * (sum((x - vm) ** 2 for x in v) / e + sum((x - wm) ** 2 for x in w) / e)
    ent = -sum(m * math.log(m) for m in mu if m > 0)
    return min(max(1.0 - lambda_h * ent / math.log(len(mu)) - lambda_sigma * sigma2, 0.0), 1.0)


def _clip(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


def _finite(x) -> float:
    return x if math.isfinite(x) else 0.0


# ---- commands (3-vectors as lists of Python floats) ------------------------------------------------

def human_command(hp, v_d, w_d, mu, x_r):  # eq. (17)
    """u_h* = Phi(v_d, w_d, mu, x_r): posterior-weighted direction (normalised when hp["shrink"] is 0, as
    authority.direction_scale) x v_d, plus k_r (r - r_nom), boxed."""
    dx = sum(m * d[0] for m, d in zip(mu, hp["directions"]))
    dy = sum(m * d[1] for m, d in zip(mu, hp["directions"]))
    sh = hp["shrink"]
    scale = sh + (1.0 - sh) / max(math.sqrt(dx * dx + dy * dy + 1e-12), hp["direction_floor"])
    dx, dy = dx * scale, dy * scale
    v = max(v_d, 0.0)
    (kx, ky), (rx, ry), lim = hp["k_r"], hp["r_nom"], hp["limits"]
    return [_clip(v * dx + kx * (x_r[0] - rx), -lim[0], lim[0]), _clip(v * dy + ky * (x_r[1] - ry), -lim[1], lim[1]),
            _clip(w_d, -lim[2], lim[2])]


def force_following(fp, ft, limits):
    """The force mapping of FOG / FASC (uasc_jax.control.guidance.force_following)."""
    n = math.sqrt(ft[0] ** 2 + ft[1] ** 2 + 1e-12)
    sc = _clip((n - fp["deadband_n"]) / (n + 1e-6), 0.0, 1.0)
    fx, fy = ft[0] * sc, ft[1] * sc
    u = (fp["k_f"][0] * fx, fp["k_f"][1] * fy, fp["k_tau"] * ft[5] + fp["k_fy_w"] * fy)
    return [_clip(x, -lv, lv) for x, lv in zip(u, limits)]


def force_intent(ft, u_f, n_classes):
    """FOG's / FASC's force-derived intent: (|u_f,xy|, u_f,z, one-hot of the force's dominant axis)."""
    fx, fy = ft[0], ft[1]
    cls = (0 if fx >= 0 else 1) if abs(fx) >= abs(fy) else (2 if fy >= 0 else 3)
    return math.sqrt(u_f[0] ** 2 + u_f[1] ** 2 + 1e-12), u_f[2], [1.0 if i == cls else 0.0 for i in range(n_classes)]


def safe_command(sp, ft):  # eq. (28)'s conservative command
    """No yaw; a planar yield k_yield f (sensor frame), at most safe_speed; non-finite components 0."""
    vx, vy = sp["k_yield"] * _finite(ft[0]), sp["k_yield"] * _finite(ft[1])
    sc = min(1.0, sp["safe_speed"] / (math.sqrt(vx * vx + vy * vy + 1e-12) + 1e-9))
    return [vx * sc, vy * sc, 0.0]


# ---- the robot-safe command (eqs. 18-19) --------------------------------------------------------

def safe_grad_hvp(c, inp, u):  # eq. (19)
    """The gradient g of J_r at u = (vx, vy, wz) and the Hessian-vector product H g, the terms of
    uasc_jax.control.robot_safe.cost_terms differentiated by hand (`c`: the parameters as Python
    floats, `robot_safe_constants`; the 2-vector algebra in Python floats, the map sums in NumPy,
    float64).

    With the kernel k_c = exp(-|e_c|^2 / kappa^2), e_c = c - H u over the cells c, every map term is a
    weighted kernel sum S_a = sum_c a_c k_c (a: occupancy, the cell risk, 1) with
    grad S_a = b sum_c a_c k_c e_c and D_d grad S_a = b (b sum_c a_c k_c (e_c . d) e_c - H S_a d),
    b = 2 H / kappa^2; the terrain term's risk is S_risk / S_1 (quotient rule). The kernel factors as
    exp(-|c|^2 / kappa^2) (per tick) x exp(b c . u) x exp(-H^2 |u|^2 / kappa^2) (a scalar), and the sums
    over e_c expand into sums over c, so an iteration takes eight array operations."""
    H, b = c["H"], c["b"]
    ux, uy, uz = u
    cells = inp["cells"]
    cu = math.exp(-(H * H) * (ux * ux + uy * uy) / c["kap2"])
    ka = inp["w3a"] * np.exp(cells @ np.array([b * ux, b * uy]))  # [3, C*C] / cu
    # sum_c a_c k_c [c, 1] of the three weightings in one product (cells1 = [c, 1])
    (m0x, m0y, S0), (m1x, m1y, S1), (m2x, m2y, S2) = ((x * cu, y * cu, z * cu) for x, y, z in
                                                      (ka @ inp["cells1"]).tolist())
    g0x, g0y = b * (m0x - H * ux * S0), b * (m0y - H * uy * S0)
    g1x, g1y = b * (m1x - H * ux * S1), b * (m1y - H * uy * S1)
    g2x, g2y = b * (m2x - H * ux * S2), b * (m2y - H * uy * S2)
    s1 = S2 + 1e-6
    risk = S1 / s1
    grx, gry = (g1x * s1 - S1 * g2x) / s1**2, (g1y * s1 - S1 * g2y) / s1**2
    u2 = ux * ux + uy * uy
    w0, w1, w2, w3, w4 = c["w"]
    sh2 = c["short2"]
    efx = inp["fx"] - c["kH"] * (ux - inp["vx"])
    efy = inp["fy"] - c["kH"] * (uy - inp["vy"])
    cf, kH = c["c_f"], c["kH"]
    (qx, qy, qz), (px_, py_, pz_) = c["wu2"], inp["u_prev"]
    gx = (2 * w4 * qx * (ux - px_) + 2 * w0 * (ux - inp["tx"]) + w1 * (g0x + 2 * sh2 * ux) - cf / kH * efx
          + w3 * (grx * u2 + 2 * risk * ux))
    gy = (2 * w4 * qy * (uy - py_) + 2 * w0 * (uy - inp["ty"]) + w1 * (g0y + 2 * sh2 * uy) - cf / kH * efy
          + w3 * (gry * u2 + 2 * risk * uy))
    gz = 2 * w4 * qz * (uz - pz_)
    # sum_c a_c k_c (e_c . d) e_c with d = g: e_c . d = c . d - H u . d
    kcd = ka * (cells @ np.array([gx, gy]))
    # sum a k (c . d) [c, 1]
    (n0x, n0y, T0), (n1x, n1y, T1), (n2x, n2y, T2) = ((x * cu, y * cu, z * cu) for x, y, z in
                                                      (kcd @ inp["cells1"]).tolist())
    hud = H * (ux * gx + uy * gy)

    def d_grad(nx, ny, T, mx, my, S):  # D_d grad S_a
        px = nx - H * ux * T - hud * mx + H * hud * ux * S
        py = ny - H * uy * T - hud * my + H * hud * uy * S
        return b * (b * px - H * S * gx), b * (b * py - H * S * gy)

    D0x, D0y = d_grad(n0x, n0y, T0, m0x, m0y, S0)
    D1x, D1y = d_grad(n1x, n1y, T1, m1x, m1y, S1)
    D2x, D2y = d_grad(n2x, n2y, T2, m2x, m2y, S2)
    dS1, dS2 = g1x * gx + g1y * gy, g2x * gx + g2y * gy
    s1_2, s1_3 = s1**2, s1**3
    drx = D1x / s1 - g1x * dS2 / s1_2 - dS1 * g2x / s1_2 - S1 * D2x / s1_2 + 2 * S1 * g2x * dS2 / s1_3
    dry = D1y / s1 - g1y * dS2 / s1_2 - dS1 * g2y / s1_2 - S1 * D2y / s1_2 + 2 * S1 * g2y * dS2 / s1_3
    ud, grd = 2 * (ux * gx + uy * gy), grx * gx + gry * gy
    hx = (2 * w4 * qx * gx + 2 * w0 * gx + w1 * (D0x + 2 * sh2 * gx) + cf * gx
          + w3 * (drx * u2 + grx * ud + 2 * grd * ux + 2 * risk * gx))
    hy = (2 * w4 * qy * gy + 2 * w0 * gy + w1 * (D0y + 2 * sh2 * gy) + cf * gy
          + w3 * (dry * u2 + gry * ud + 2 * grd * uy + 2 * risk * gy))
    hz = 2 * w4 * qz * gz
    return (gx, gy, gz), (hx, hy, hz)


def curvature_step(g, hg, step, radius):
    """robot_safe.curvature_step: |g|^2 / max(g^T H g, |g|^2 / step, |g|^3 / radius)."""
    g2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
    ghg = g[0] * hg[0] + g[1] * hg[1] + g[2] * hg[2]
    return g2 / max(ghg, g2 / step, g2 * math.sqrt(g2 + 1e-12) / radius + 1e-12)


def robot_safe_constants(rp) -> dict:
    """The robot-safe parameters as Python floats (the solver's scalar algebra is faster in them)."""
    H, kap = float(rp["horizon_s"]), float(rp["kernel_m"])
    return {"H": H, "kap2": kap * kap, "b": 2.0 * H / (kap * kap), "w": [float(x) for x in rp["weights"]],
            "kH": float(rp["k_arm"]) * H, "c_f": 2.0 * float(rp["weights"][2]) * (float(rp["k_arm"]) * H / float(rp["f_scale"])) ** 2,
            "wu2": [float(x) ** 2 for x in rp["w_u"]], "lim": [float(x) for x in rp["limits"]],
            "step": float(rp["step"]), "radius": float(rp["radius"]), "iterations": int(rp["iterations"]),
            "margin": float(rp["margin_target"]), "slope_max": float(rp["slope_max"]),
            "k_r": [float(x) for x in rp["k_r"]], "r_nom": [float(x) for x in rp["r_nom"]],
            "prog_to_uh": float(rp["prog_to_uh"])}


CONVERGED = 1e-9  # a step that moved u by less than this (m/s, rad/s) ends the iterations early


def robot_safe_command(c, inp):  # eq. (18)
    """u_r* = argmin J_r over the box: `iterations` projected-gradient steps u <- clip(u - s g) from the
    last command, s from the curvature along g (robot_safe.robot_safe_command); `c` is
    `robot_safe_constants` of the manifest's robot_safe group. A step that moves u by less than
    CONVERGED ends the loop: the fixed-count JAX solver's later steps are smaller still (the step
    length follows the curvature), far below the 1e-5 parity the replay checks."""
    cell_risk = ((1.0 - inp["rho"]) + inp["slope"] * (1.0 / c["slope_max"])).reshape(-1)
    x_r = [float(x) for x in inp["x_r"]]
    m = c["prog_to_uh"]  # J_prog's target: the tracked person (0) or u_h* (1)
    vx, vy = float(inp["v_robot"][0]), float(inp["v_robot"][1])
    cells = inp["cells"].reshape(-1, 2).astype(np.float64)
    w3 = np.stack([inp["occupancy"].reshape(-1), cell_risk, np.ones_like(cell_risk)]).astype(np.float64)
    q = {"cells": cells, "cells1": np.concatenate([cells, np.ones((len(cells), 1))], 1), "w3a": w3 * np.exp((cells * cells).sum(-1) * (-1.0 / c["kap2"])),
         "tx": (1.0 - m) * (vx + x_r[2] + c["k_r"][0] * (x_r[0] - c["r_nom"][0])) + m * float(inp["u_h"][0]),
         "ty": (1.0 - m) * (vy + x_r[3] + c["k_r"][1] * (x_r[1] - c["r_nom"][1])) + m * float(inp["u_h"][1]),
         "fx": float(inp["f_int"][0]), "fy": float(inp["f_int"][1]), "vx": vx, "vy": vy,
         "u_prev": [float(x) for x in inp["u_prev"]]}
    c = dict(c, short2=(max(c["margin"] - float(inp["d_stab"]), 0.0) / c["margin"]) ** 2)
    lim = c["lim"]
    u = [_clip(x, -lv, lv) for x, lv in zip(q["u_prev"], lim)]
    for _ in range(c["iterations"]):
        g, hg = safe_grad_hvp(c, q, u)
        s = curvature_step(g, hg, c["step"], c["radius"])
        u_new = [_clip(x - s * gi, -lv, lv) for x, gi, lv in zip(u, g, lim)]
        moved = max(abs(a - b) for a, b in zip(u_new, u))
        u = u_new
        if moved < CONVERGED:  # the remaining iterations would move u by less than float32 resolves
            break
    return np.asarray(u, F)


# ---- risk and authority (eqs. 20-28) ------------------------------------------------------------

def risk_window(x, ahead, ramp):
    """A map cell's share in the terrain cues (shared.risk_window): 1 up to ahead - ramp / 2, 0 from
    ahead + ramp / 2, linear between; 0 for a non-finite x."""
    with np.errstate(invalid="ignore"):
        w = np.clip((F(ahead) + F(0.5) * F(ramp) - x) / F(ramp), F(0.0), F(1.0))
    return np.where(np.isfinite(x), w, F(0.0)).astype(F)


def risk_descriptor(inp, w, dist, d_stab):  # eq. (20)
    """m_k = [relief max(w h) - min(w h), w-weighted mean slope and traversability] of the cells up to
    about RISK_AHEAD_M ahead of the base (`w` their risk_window weights), [clearance to the nearest
    occupied cell (1 m when none; `dist` the cells' distances), d_stab] (shared.map_risk_inputs)."""
    n = max(float(w.sum()), 1.0)
    with np.errstate(invalid="ignore"):
        wh = np.where(w > 0, w * inp["map_h"], F(0.0))
        ws = np.where(w > 0, w * inp["map_slope"], F(0.0))
        wr = np.where(w > 0, w * inp["map_rho"], F(0.0))
    d_obs = float(np.where(inp["map_occupancy"] > 0.5, dist, 1.0).min())
    return [float(wh.max() - wh.min()), float(ws.sum()) / n, float(wr.sum()) / n, d_obs, d_stab]


def risk_cues(ap, m_k, f_norm):  # eq. (21)'s normalised cues
    return [_clip(m_k[0] / ap["dh_max"], 0.0, 1.0), _clip(m_k[1] / ap["slope_max"], 0.0, 1.0),
            1.0 - _clip(m_k[3] / ap["d_obs_max"], 0.0, 1.0), _clip(f_norm / ap["f_max"], 0.0, 1.0),
            1.0 - _clip(m_k[4] / ap["d_stab_max"], 0.0, 1.0)]


def shared_command(ap, mp, u_h, u_r, u_safe, gamma, eta, alpha_bar_prev, f_norm, d_stab):  # eqs. (23)-(28)
    """(u_k, bar alpha_k, alpha_k, tilde alpha_k, critical) of authority.shared_command."""
    alpha = _clip(ap["alpha_min"] + (ap["alpha_max"] - ap["alpha_min"]) * gamma * (1.0 - eta),
                  ap["alpha_min"], ap["alpha_max"])  # eq. (23)
    alpha_bar = ap["beta"] * alpha_bar_prev + (1.0 - ap["beta"]) * alpha  # eq. (24)
    delta = math.sqrt(sum((w * (a - b)) ** 2 for w, a, b in zip(ap["w_u"], u_h, u_r)) + 1e-12)  # eq. (25)
    a_ad = alpha_bar * math.exp(-ap["lambda_delta"] * delta)  # eq. (26)
    alpha_eff = mp["adaptive"] * a_ad + (1.0 - mp["adaptive"]) * mp["alpha_const"]
    u = [alpha_eff * a + (1.0 - alpha_eff) * b for a, b in zip(u_h, u_r)]  # eq. (27)
    finite = all(math.isfinite(x) for x in u) and math.isfinite(eta) and math.isfinite(d_stab) and math.isfinite(f_norm)
    crit = (f_norm > ap["f_crit"]) or (eta > ap["eta_crit"]) or (d_stab < ap["d_crit"])  # eq. (28)
    crit = (crit and mp["critical_set"] > 0.5) or not finite
    if crit:
        u = u_safe
    if not math.isfinite(alpha_bar):
        alpha_bar = ap["alpha_min"]
    return u, alpha_bar, alpha, alpha_eff, bool(crit)


# ---- the runtime -------------------------------------------------------------------------------

def _tree(npz, prefix):
    out = {}
    for key in npz.files:
        if not key.startswith(prefix):
            continue
        node = out
        parts = key[len(prefix):].split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = npz[key].astype(F)
    return out


# inputs whose value outside the manifest's range is a sensor fault (the F/T sensor cannot read it), not
# only a diagnostic (`out_of_range`)
FAULT_ON_RANGE = ("ft",)


class Monitor:
    """The fault monitor of `uasc_jax.control.monitor` in NumPy (the same checks, counters and latched flags;
    docs/faults.md): `ft_sample` for each 100 Hz F/T sample, `tick` once per 50 Hz tick; `mode` 0 nominal,
    1 robot-only authority, 2 the controlled stop. `ft_sample(ft, f_dyn)` with the dynamics' handle force
    f_dyn [3] (sensor frame, through the F/T's low-pass) also runs the ft_dynamics check; without it that
    check does not run (a robot without a momentum observer)."""

    def __init__(self, params: dict, flags, robot_only):
        self.p = {k: F(v) for k, v in params.items()}
        self.names = list(flags)
        self.idx = {k: i for i, k in enumerate(self.names)}
        self.ro = np.asarray([f in robot_only for f in self.names])
        self.stop = ~self.ro & (np.asarray(self.names) != "nonfinite")
        self.reset(None)

    def reset(self, map_shape):
        self.ft1 = np.zeros(6, F)
        self.ft2 = np.zeros(6, F)
        self.n_ft = 0
        self.ft_same = 0.0
        self.dyn_ema = np.zeros(2, F)
        self.dyn_fast = np.zeros(2, F)
        self.n_dyn = 0.0
        self.dyn_high = 0.0
        self.dyn_contact = False
        self.near = False
        self.obs1 = None
        self.xr1 = np.zeros(5, F)
        self.map1 = None if map_shape is None else np.zeros(map_shape, F)
        self.n_tick = 0
        self.xr_same = self.imu_same = self.obs_same = self.map_same = self.low_force = 0.0
        self.gripped = False
        self.flags = np.zeros(len(self.names), bool)
        self.mode = 0

    def _raise(self, name, on):
        if on:
            self.flags[self.idx[name]] = True

    def ft_sample(self, ft, f_dyn=None):
        ft = np.asarray(ft, F)
        ok = bool(np.isfinite(ft).all())
        f = np.where(np.isfinite(ft), ft, F(0.0)).astype(F)
        same = bool((f == self.ft1).all()) and self.n_ft >= 1
        self.ft_same = self.ft_same + 1.0 if same else 0.0
        d2 = float(np.abs(f[:3] - F(2) * self.ft1[:3] + self.ft2[:3]).max())
        self._raise("ft_frozen", self.ft_same >= self.p["frozen_ticks"])
        self._raise("ft_rail", bool((np.abs(f[:3]) >= self.p["ft_rail_n"]).any()))
        self._raise("ft_jump", self.n_ft >= 2 and d2 > self.p["ft_jerk_n"])
        self._raise("nonfinite", not ok)
        self.ft2, self.ft1, self.n_ft = self.ft1, f, min(self.n_ft + 1, 2)
        if f_dyn is not None:
            self._dynamics(f, np.asarray(f_dyn, F), ok)

    def _dynamics(self, f, f_dyn, ok: bool):
        """ft_dynamics: the clipped planar residual F/T - dynamics into its EMA (control.monitor.dynamics_residual)."""
        p, dt = self.p, F(self.p["sensor_dt"])
        e = (f[:2] - f_dyn[:2]).astype(F)
        n = F(np.sqrt(np.sum(e * e)))
        e = (e * min(F(1.0), F(p["ft_dyn_clip_n"] / max(n, F(1e-9))))).astype(F)
        a = min(F(dt / p["ft_dyn_tau_s"]), F(1.0))
        use = ok and bool(np.isfinite(f_dyn[:2]).all())
        if use:
            self.dyn_ema = (self.dyn_ema + a * (e - self.dyn_ema)).astype(F)
            a_f = min(F(dt / p["ft_dyn_fast_s"]), F(1.0))
            self.dyn_fast = (self.dyn_fast + a_f * (e - self.dyn_fast)).astype(F)
        self.n_dyn += 1.0
        low = use and float(np.sqrt(np.sum(self.dyn_fast * self.dyn_fast))) < p["ft_dyn_low_n"]
        self.dyn_high = 0.0 if low else self.dyn_high + 1.0
        over = (self.n_dyn * dt >= p["ft_dyn_warmup_s"]
                and float(np.sqrt(np.sum(self.dyn_ema * self.dyn_ema))) > p["ft_dyn_n"])
        # an abrupt rise is an external contact, not a drifting sensor: held until the residual is low again
        slow = F(self.dyn_high) * dt >= p["ft_dyn_ramp_s"]
        # ... only while an obstacle is near (the last tick's clearance): away from one an abrupt offset is a fault
        self.dyn_contact = self.near and not low and (self.dyn_contact or (over and not slow))
        self._raise("ft_dynamics", over and not self.dyn_contact and (slow or not self.near))

    def tick(self, obs, x_r, map_h, map_ok: bool):
        p = self.p
        ok = bool(np.isfinite(obs).all() and np.isfinite(x_r).all())
        o = np.where(np.isfinite(obs), obs, F(0.0)).astype(F)
        xr = np.where(np.isfinite(x_r), x_r, F(0.0)).astype(F)
        mh = np.where(np.isfinite(map_h), map_h, F(0.0)).astype(F)
        if self.obs1 is None:
            self.obs1 = np.zeros_like(o)
        if self.map1 is None or self.map1.shape != mh.shape:
            self.map1 = np.zeros_like(mh)
        seen = self.n_tick >= 1

        def count(same, c):
            return c + 1.0 if same else 0.0

        self.xr_same = count(seen and bool((xr == self.xr1).all()), self.xr_same)
        self.imu_same = count(seen and bool((o[11:17] == self.obs1[11:17]).all()), self.imu_same)
        self.obs_same = count(seen and bool((o == self.obs1).all()), self.obs_same)
        self.map_same = count(seen and bool((mh == self.map1).all()), self.map_same)
        f_xy = float(np.sqrt(np.sum(o[:2].astype(F) ** 2)))
        self.gripped = self.gripped or f_xy > p["grip_n"]
        self.low_force = count(f_xy < p["hands_off_n"] and self.gripped, self.low_force)
        d_r = float(np.sqrt(np.sum((xr[:2] - self.xr1[:2]) ** 2)))
        imu_jump = seen and (float(np.abs(o[14:16] - self.obs1[14:16]).max()) > p["imu_jump_ms2"]
                             or abs(float(o[13] - self.obs1[13])) > p["gyro_jump_rads"])
        self._raise("nonfinite", not ok)
        self._raise("xr_frozen", self.xr_same >= p["frozen_ticks"])
        self._raise("xr_jump", seen and d_r > p["xr_jump_m"])
        self._raise("imu_frozen", self.imu_same >= p["frozen_ticks"])
        self._raise("imu_jump", imu_jump)
        self._raise("obs_frozen", self.obs_same >= p["frozen_ticks"])
        self._raise("map_invalid", not map_ok)
        self._raise("map_stale", self.map_same >= p["map_stale_ticks"])
        self._raise("hands_off", self.low_force >= p["hands_off_ticks"])
        self.near = float(o[int(p["clearance_index"])]) * p["clearance_scale_m"] < p["ft_dyn_near_m"]
        self.obs1, self.xr1, self.map1, self.n_tick = o, xr, mh, 1
        mode = 2 if (self.flags & self.stop).any() else 1 if (self.flags & self.ro).any() else 0
        self.mode = mode if p["enabled"] > 0.5 else 0
        return self.mode

    def stop_command(self, u_prev, dt: float):
        step = F(self.p["stop_decel"] * F(dt))
        return (u_prev - np.clip(u_prev, -step, step)).astype(F)

    def raised(self) -> list:
        return [n for n, on in zip(self.names, self.flags) if on]


def member_shapes(intent: dict, n_classes: int) -> dict:
    """{key: shape} every member's parameters must have, from the manifest's intent description."""
    u, h = int(intent["encoder_units"]), int(intent["gru_units"])
    nb = len(intent["modalities"])
    out = {}
    for name in intent["modalities"]:
        lo, hi = intent["branches"][name]
        out.update({f"phi_{name[0]}/fc1/kernel": (hi - lo, u), f"phi_{name[0]}/fc1/bias": (u,),
                    f"phi_{name[0]}/fc2/kernel": (u, u), f"phi_{name[0]}/fc2/bias": (u,)})
    for g in ("ir", "iz", "in"):
        out.update({f"gru/{g}/kernel": (nb * u, h), f"gru/{g}/bias": (h,)})
    out.update({"gru/hr/kernel": (h, h), "gru/hz/kernel": (h, h), "gru/hn/kernel": (h, h), "gru/hn/bias": (h,),
                "head_v/kernel": (h, 1), "head_v/bias": (1,), "head_w/kernel": (h, 1), "head_w/bias": (1,),
                "head_mu/kernel": (h, n_classes), "head_mu/bias": (n_classes,)})
    return out


def check_params_file(path: str, npz, intent: dict, n_classes: int) -> None:
    """Every member's parameters present with the manifest's shapes, else an ArtifactError naming the
    file and the array."""
    want = member_shapes(intent, n_classes)
    for i in range(int(intent["members"])):
        for key, shape in want.items():
            k = f"member{i}/{key}"
            if k not in npz.files:
                raise ArtifactError(f"{path}: array {k!r} is missing")
            if tuple(npz[k].shape) != shape:
                raise ArtifactError(f"{path}: array {k!r} has shape {list(npz[k].shape)}, the manifest's "
                                    f"intent description needs {list(shape)}")


def _samples(inputs: dict, name: str, width: int, what: str):
    """(the optional input `name` as an [n, width] float32 array or None, None) or (None, why it is unusable)."""
    x = inputs.get(name)
    if x is None:
        return None, None
    try:
        return np.asarray(x, F).reshape(-1, width), None
    except (TypeError, ValueError):
        return None, f"input {name!r} is not an [n, {width}] array of {what}"


class SharedControlRuntime:
    """The exported shared controller. `step(inputs)` runs Algorithm 1 for one 50 Hz tick and keeps
    the controller's state (the 16-sample window, the authority filter, the last command).

    Inputs (names, shapes, units and ranges in the manifest's `inputs`): `obs` [26] o_k, `ft` [6] the
    filtered handle wrench, `x_r` [5] the tracker's relative state, `map_h`, `map_slope`, `map_rho`,
    `map_occupancy` [C, C] and `map_xy` [C, C, 2] the local map and its cell centres in the robot yaw
    frame, `d_stab` the support margin (m); optionally `ft_samples` [n, 6], the 100 Hz F/T samples since the
    last tick, oldest first (the fault monitor's F/T checks run on each; default: `ft` alone), and
    `dyn_samples` [n, 3], the handle force the robot's dynamics imply at the same samples (sensor frame,
    through the F/T's low-pass; `wbc.dynamics_base_force`), without which ft_dynamics does not run. Returns
    `command` [vx, vy, wz] (m/s, m/s, rad/s, robot yaw frame) and the diagnostics `gamma`, `eta`, `alpha`,
    `alpha_eff`, `critical`, `fault` (a non-finite reading: the conservative safe command), `u_h`, `u_r`,
    `v_d`, `w_d`, `mu`, `mode` (the monitor's: 0 nominal, 1 robot-only, 2 stop) and `monitor_flags` (the
    raised flags' names, `uasc_jax.control.monitor`)."""

    def __init__(self, artifact_dir: str, verify: bool = True):
        path = os.path.join(artifact_dir, "manifest.json")
        if not os.path.isfile(path):
            raise ArtifactError(f"{artifact_dir}: no manifest.json (not an exported artifact; run eval/export.py)")
        try:
            with open(path) as f:
                man = json.load(f)
        except json.JSONDecodeError as e:
            raise ArtifactError(f"{path}: not valid JSON ({e})") from None
        if man.get("schema_version") != SCHEMA_VERSION:
            raise ArtifactError(f"{path}: schema_version {man.get('schema_version')!r}, this runtime reads "
                                f"{SCHEMA_VERSION}")
        for name, digest in man.get("files", {}).items():
            fp = os.path.join(artifact_dir, name)
            if not os.path.isfile(fp):
                raise ArtifactError(f"{fp}: listed in the manifest but missing")
            if verify and sha256(fp) != digest:
                raise ArtifactError(f"{fp}: SHA-256 does not match the manifest (corrupt or edited)")
        try:
            npz_path = os.path.join(artifact_dir, man["intent"]["params_file"])
            npz = np.load(npz_path)
            check_params_file(npz_path, npz, man["intent"], len(man["maneuvers"]))
            e = man["intent"]["members"]
            members = [_tree(npz, f"member{i}/") for i in range(e)]
            if any(not m for m in members):
                raise KeyError("member parameters")
            self.mean = np.asarray(man["normalization"]["mean"], F)
            self.std = np.asarray(man["normalization"]["std"], F)
            self.branches = [(n, tuple(man["intent"]["branches"][n])) for n in man["intent"]["modalities"]]
            p = man["parameters"]
            self.window = int(man["window"])
            self.n_classes = len(man["maneuvers"])
            self.safe_c = robot_safe_constants(p["robot_safe"])
            if float(p["robot_safe"]["yaw_opt"]) != 0.0:
                raise ArtifactError(f"{path}: parameters.robot_safe.yaw_opt = {p['robot_safe']['yaw_opt']}: this "
                                    "runtime implements the planar robot-safe command (yaw_opt 0) only")
            self.pc = p  # JSON numbers: Python floats and lists of them
            self.monitor = Monitor(p["monitor"], man["monitor_flags"], man["robot_only_flags"])
            for group in ("confidence", "authority", "human_command", "force_follow", "method", "safe_command"):
                if not isinstance(p[group], dict):
                    raise TypeError(f"parameters.{group} is not a mapping")
            self.risk_ahead_m = F(p["risk_ahead_m"])
            self.risk_ramp_m = F(p["risk_ramp_m"])
            self.inputs = man["inputs"]
            self._specs = {n: (tuple(sp["shape"]), *(np.asarray(b, F) for b in sp["range"])) for n, sp in self.inputs.items()}
            self._lo = np.concatenate([np.broadcast_to(lo, sh).reshape(-1) for sh, lo, _ in self._specs.values()])
            self._hi = np.concatenate([np.broadcast_to(hi, sh).reshape(-1) for sh, _, hi in self._specs.values()])
            self.ensemble = Ensemble(members, self.branches, self.mean, self.std, self.window)
        except ArtifactError:
            raise
        except (KeyError, TypeError, ValueError, OSError) as err:
            raise ArtifactError(f"{artifact_dir}: incomplete or corrupt artifact ({err!r})") from None
        self.manifest = man
        self.reset()

    def reset(self):
        """The state at power-up: empty window (confidence 0 until 16 samples), alpha_bar = alpha_min."""
        self.n_valid = 0
        self.alpha_bar = float(self.pc["authority"]["alpha_min"])
        self.u_prev = np.zeros(3, F)
        if hasattr(self, "ensemble"):
            self.ensemble.reset()
        if hasattr(self, "monitor"):
            self.monitor.reset(None)

    def _check(self, inputs):
        """(the inputs as float32 arrays of the manifest's shapes, the names of those with a finite value
        outside the manifest's range, the malformed ones: missing, not numeric, or of another shape,
        each with why). One comparison over all inputs; names only when one is out of range."""
        out, bad = {}, []
        if not isinstance(inputs, dict):
            return {}, [], [f"inputs is a {type(inputs).__name__}, not a dict"]
        for name, (shape, _, _) in self._specs.items():
            if name not in inputs:
                spec = self.inputs[name]
                bad.append(f"input {name!r} is missing (expected shape {spec['shape']}, {spec['unit']})")
                continue
            try:
                a = np.asarray(inputs[name], F)
            except (TypeError, ValueError):
                bad.append(f"input {name!r} is not numeric")
                continue
            if a.shape != shape:
                bad.append(f"input {name!r} has shape {list(a.shape)}, expected {list(shape)}")
                continue
            out[name] = a
        if bad:
            return out, [], bad
        flat = np.concatenate([a.reshape(-1) for a in out.values()])
        # NaN compares false: only finite values outside the range count
        if not ((flat < self._lo).any() or (flat > self._hi).any()):
            return out, [], []
        return out, [n for n, (_, lo, hi) in self._specs.items() if (out[n] < lo).any() or (out[n] > hi).any()], []

    def _fault_tick(self, reasons, outside):
        """The tick of an unusable reading: the stop, the window restarted, the authority filter kept."""
        self.n_valid = 0
        u = np.zeros(3, F)
        self.u_prev = u
        nan3 = np.full(3, np.nan, F)
        return {"command": u.copy(), "gamma": F(0.0), "eta": F(np.nan), "alpha": F(np.nan), "alpha_eff": F(np.nan),
                "critical": True, "fault": True, "fault_reason": list(reasons), "out_of_range": outside,
                "u_h": nan3, "u_r": nan3.copy(), "v_d": F(np.nan), "w_d": F(np.nan),
                "mu": np.full(self.n_classes, np.nan, F), "mode": int(self.monitor.mode),
                "monitor_flags": self.monitor.raised()}

    def intent(self):
        """(v_d, w_d, mu [5] list, gamma) of the ensemble over the window (eqs. 7-16)."""
        v, w, logits = self.ensemble.outputs()
        lg = logits[:, 0]
        ex = np.exp(lg - lg.max(-1, keepdims=True))
        mu = (ex / ex.sum(-1, keepdims=True)).mean(0).tolist()
        v, w = v[:, 0].tolist(), w[:, 0].tolist()
        gamma = confidence(self.pc["confidence"]["lambda_h"], self.pc["confidence"]["lambda_sigma"], mu, v, w)
        return sum(v) / len(v), sum(w) / len(w), mu, gamma

    def step(self, inputs: dict) -> dict:
        """One 50 Hz tick. Never raises on bad readings: a missing, non-numeric or misshapen input, a
        non-finite reading, or a handle wrench outside the F/T sensor's range sets `fault` (the reasons
        in `fault_reason`) and commands the conservative safe command (eq. 28's; the stop [0, 0, 0]
        when the wrench itself is unusable), and the 16-sample window restarts."""
        with np.errstate(all="ignore"):  # a corrupt reading's NaN/inf is handled, not warned about each tick
            return self._step(inputs)

    def _step(self, inputs):
        inp, outside, malformed = self._check(inputs)
        if malformed:
            return self._fault_tick(malformed, outside)
        if any(n in FAULT_ON_RANGE for n in outside):
            return self._fault_tick([f"input {n!r} outside the sensor's range {self.inputs[n]['range']}"
                                     for n in outside if n in FAULT_ON_RANGE], outside)
        pc = self.pc
        mp, ap = pc["method"], pc["authority"]
        obs = inp["obs"]
        # the fault monitor on the raw readings: the 100 Hz F/T samples since the last tick (default: this
        # tick's reading), then the tick's checks; unknown map cells become the worst ground
        samples, why = _samples(inputs, "ft_samples", 6, "F/T samples")
        dyn, why_d = _samples(inputs, "dyn_samples", 3, "forces")
        n_ft = 1 if samples is None else len(samples)
        if why or why_d:
            return self._fault_tick([why or why_d], outside)
        if dyn is not None and len(dyn) != n_ft:
            return self._fault_tick([f"input 'dyn_samples' has {len(dyn)} samples, the F/T {n_ft}"], outside)
        for i, x in enumerate([inp["ft"]] if samples is None else samples):
            self.monitor.ft_sample(x, None if dyn is None else dyn[i])
        cell_ok = (np.isfinite(inp["map_h"]) & np.isfinite(inp["map_slope"]) & np.isfinite(inp["map_rho"])
                   & np.isfinite(inp["map_occupancy"]))
        mode = self.monitor.tick(obs, inp["x_r"], inp["map_h"], bool(cell_ok.all()))
        if not cell_ok.all():
            bad = ~cell_ok
            inp = dict(inp, map_h=np.where(bad, F(0.0), inp["map_h"]).astype(F),
                       map_slope=np.where(bad, F(0.5), inp["map_slope"]).astype(F),
                       map_rho=np.where(bad, F(0.0), inp["map_rho"]).astype(F),
                       map_occupancy=np.where(bad, F(1.0), inp["map_occupancy"]).astype(F))
        ft_l, x_r_l = inp["ft"].tolist(), inp["x_r"].tolist()
        fault = not (np.isfinite(obs).all() and all(math.isfinite(x) for x in ft_l + x_r_l))
        if fault:
            self.n_valid = 0
        else:
            self.ensemble.push(obs)
            self.n_valid = min(self.n_valid + 1, self.window)
        ft = [_finite(x) for x in ft_l]
        x_r = [_finite(x) for x in x_r_l]
        v_d, w_d, mu_m, gamma = self.intent()
        if self.n_valid < self.window:
            gamma = 0.0
        u_f = force_following(pc["force_follow"], ft, pc["command_limits"])
        u_phi = human_command(pc["human_command"], v_d, w_d, mu_m, x_r)
        ic = mp["intent_command"]
        u_h = [ic * a + (1.0 - ic) * b for a, b in zip(u_phi, u_f)]
        fv, fw, fmu = force_intent(ft, u_f, self.n_classes)
        d_stab = float(inp["d_stab"])
        xy = inp["map_xy"]
        w = risk_window(xy[..., 0], self.risk_ahead_m, self.risk_ramp_m)
        dist = np.sqrt((xy * xy).sum(-1) + F(1e-12))
        m_k = risk_descriptor(inp, w, dist, d_stab)
        f_norm = math.sqrt(ft[0] ** 2 + ft[1] ** 2 + ft[2] ** 2 + 1e-12)
        cues = risk_cues(ap, m_k, f_norm)
        eta = _clip(sum(wi * c for wi, c in zip(ap["risk_weights"], cues)), 0.0, 1.0)  # eq. (21)
        v_robot = np.where(np.isfinite(obs[-3:]), obs[-3:], 0.0)
        safe_in = dict(x_r=x_r, f_int=ft[:2], v_robot=v_robot, cells=xy, occupancy=inp["map_occupancy"],
                       rho=inp["map_rho"], slope=inp["map_slope"], d_stab=d_stab, u_prev=self.u_prev, u_h=u_h)
        u_r = robot_safe_command(self.safe_c, safe_in).tolist()
        u_safe = safe_command(pc["safe_command"], ft_l)
        u, self.alpha_bar, alpha, alpha_eff, crit = shared_command(
            ap, mp, u_h, u_r, u_safe, gamma, eta, self.alpha_bar, f_norm, d_stab)
        u = u_safe if fault else u
        if mode == 2:  # the controlled stop from the last command
            u = self.monitor.stop_command(self.u_prev, float(pc["monitor"]["control_dt"])).tolist()
        elif mode == 1:  # robot-only authority: u_r*, or u_safe in the critical set
            u = u_safe if crit else u_r
        if mode > 0:
            alpha_eff = 0.0
        crit = crit or fault
        lim = pc["command_limits"]
        u = np.asarray([_clip(x, -lv, lv) for x, lv in zip(u, lim)], F)
        self.u_prev = u
        reason = ["a non-finite reading (obs, ft or x_r)"] if fault else []
        return {"command": u.copy(), "gamma": F(gamma), "eta": F(eta), "alpha": F(alpha), "alpha_eff": F(alpha_eff),
                "critical": bool(crit), "fault": bool(fault), "fault_reason": reason, "out_of_range": outside,
                "u_h": np.asarray(u_h, F),
                "u_r": np.asarray(u_r, F), "v_d": F(ic * v_d + (1.0 - ic) * fv), "w_d": F(ic * w_d + (1.0 - ic) * fw),
                "mu": np.asarray([ic * a + (1.0 - ic) * b for a, b in zip(mu_m, fmu)], F),
                "mode": int(mode), "monitor_flags": self.monitor.raised()}
