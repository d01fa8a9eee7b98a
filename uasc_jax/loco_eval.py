"""Batch evaluation of the locomotion layer alone: velocity tracking on every terrain type."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from uasc_jax.config import TERRAINS, TerrainConfig, check_names, env_config
from uasc_jax.control.locomotion import LocomotionController, loco_params
from uasc_jax.envs.guidance_env import GuidanceEnv
from uasc_jax.rollout import init_controller, rollout

# Command ranges of the issue: flat asphalt, and |v| <= 0.5 m/s on the rough types.
FLAT_RANGE = np.array([[-0.5, 0.8], [-0.3, 0.3], [-0.8, 0.8]])
ROUGH_SPEED = 0.5
SETTLE_S = 1.0
AVG_S = 0.5  # errors use the gait-cycle (0.5 s) moving average of the base velocity


def sample_commands(terrain: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] commands; on rough terrain the planar speed is limited to ROUGH_SPEED."""
    u = rng.uniform(FLAT_RANGE[:, 0], FLAT_RANGE[:, 1], (n, 3))
    if terrain != "asphalt":
        sp = np.linalg.norm(u[:, :2], axis=1, keepdims=True)
        u[:, :2] *= np.minimum(1.0, ROUGH_SPEED / np.maximum(sp, 1e-9))
    return u.astype(np.float32)


@dataclasses.dataclass
class LocoRun:
    """Compiled batched runner for one (terrain_aware, seconds, pull) setting."""

    env: GuidanceEnv
    fn: object
    axes: object
    n_ticks: int


def terrain_for(seconds: float) -> TerrainConfig:
    """A heightfield large enough that the fastest command of FLAT_RANGE stays on it for `seconds`
    (the default 9 m square is left after ~5 s at 0.8 m/s), at the default grid spacing."""
    tc = TerrainConfig()
    v_max = float(np.linalg.norm(np.abs(FLAT_RANGE[:2]).max(axis=1)))
    half = max(tc.half_extent_m, v_max * seconds + 1.0)
    n = int(np.ceil(2 * half / tc.spacing_m)) + 1
    return dataclasses.replace(tc, half_extent_m=(n - 1) * tc.spacing_m / 2, n_grid=n)


def pull_start(seconds: float) -> float:
    """When the scripted pull starts (s): 2 s in, or half way through a shorter run."""
    return min(2.0, seconds / 2)


def make_runner(seconds: float, terrain_aware: bool, pull_n: float = 0.0, pull_dir: str = "lateral",
                pull_s: float = 0.5, per_env_pull: bool = False, fall_time: bool = False) -> LocoRun:
    """per_env_pull: fn takes two more batched arguments, each env's pull magnitude (N) and base-frame
    direction (rad), so one compile covers a table of forces and directions. fall_time: the outputs also
    hold `t_fall`, the time (s) of the first control tick at which the env had fallen (inf if never)."""
    cfg = env_config(episode_s=seconds, with_operator=False, with_obstacles=False, pull_n=pull_n,
                     pull_start_s=pull_start(seconds), pull_s=pull_s, pull_dir=pull_dir, terrain=terrain_for(seconds))
    env = GuidanceEnv(cfg)
    ctrl = LocomotionController(env, terrain_aware=terrain_aware)
    _, axes, _ = env.batch_model(["asphalt"], seed=0)

    def one(m, rng, u, p, pull=None, angle=None):
        es = env.reset(m, rng, 0, 0)
        if pull is not None:
            es = es.replace(pull_n=pull, pull_angle=angle)
        cs = ctrl.command(init_controller(env, ctrl, p, m, es), u)
        es, cs, (rec, crec) = rollout(env, ctrl, p, m, es, cfg.n_map_ticks, cs)
        res = {"vel": rec.vel, "fallen": rec.fallen[-1] | rec.diverged[-1], "d_stab": crec["d_stab"],
               "slip": crec["slip_phases"], "support": crec["support_phases"], "max_tau": crec["max_tau"][-1],
               "max_qdot": crec["max_qdot"][-1], "sat": rec.sat}
        if fall_time:
            down = rec.fallen | rec.diverged
            ticks = jnp.arange(down.shape[0], dtype=jnp.float32)
            res["t_fall"] = (jnp.min(jnp.where(down, ticks, jnp.inf)) + 1.0) / cfg.rates.control_hz
        return res

    in_axes = (axes, 0, 0, None) + ((0, 0) if per_env_pull else ())
    fn = jax.jit(jax.vmap(one, in_axes=in_axes))
    return LocoRun(env=env, fn=fn, axes=axes, n_ticks=cfg.n_map_ticks)


def metrics(out: dict, cmds: np.ndarray, control_hz: int) -> dict:
    """The JSON metrics of one terrain/mode from the batched outputs."""
    vel = np.asarray(out["vel"])  # [B, T, 3]
    k = max(1, int(AVG_S * control_hz))
    kern = np.ones(k) / k
    avg = np.apply_along_axis(lambda x: np.convolve(x, kern, "valid"), 1, vel)
    s0 = max(0, int(SETTLE_S * control_hz) - k + 1)
    avg = avg[:, s0:]
    ok = ~np.asarray(out["fallen"])
    c = cmds[:, None, :]
    v_err = np.linalg.norm(avg[..., :2] - c[..., :2], axis=-1)
    w_err = np.abs(avg[..., 2] - c[..., 2])
    sel = ok if ok.any() else np.ones_like(ok)
    # support phases that ended after the settling time (the first ones start from the spawn pose)
    s_idx = int(SETTLE_S * control_hz) - 1
    slip = np.asarray(out["slip"]).astype(float)
    sup = np.asarray(out["support"]).astype(float)
    slip, sup = slip[:, -1] - slip[:, s_idx], sup[:, -1] - sup[:, s_idx]
    return {
        "envs": int(len(cmds)),
        "falls": int((~ok).sum()),
        "v_err": float(v_err[sel].mean()),
        "w_err": float(w_err[sel].mean()),
        "slip_rate": float(slip.sum() / max(sup.sum(), 1.0)),
        "m_stab_cm": float(100 * np.asarray(out["d_stab"])[sel][:, int(SETTLE_S * control_hz):].mean()),
        # the largest demanded |tau| / limit of any joint and env (the applied torque is clipped at 1)
        "max_tau_ratio": float(np.asarray(out["max_tau"]).max()),
        # the share of joint samples (50 Hz, after the settling time) whose command the motors cut: the
        # limits and the torque-speed curve (`robot.motor_torque`)
        "torque_cut_pct": float(100 * np.asarray(out["sat"])[sel][:, int(SETTLE_S * control_hz):].mean()),
        "max_joint_speed_ratio": float(np.asarray(out["max_qdot"]).max()),
    }


def evaluate(terrains, envs: int, seconds: float, seed: int = 0, pull_n: float = 0.0, progress=None,
             pull_dir: str = "lateral", pull_s: float = 0.5) -> dict:
    """{terrain: {"terrain_aware": metrics, "nominal": metrics}} on identical seeds/commands."""
    terrains = check_names("terrain", terrains, TERRAINS)
    if not (isinstance(envs, int) and envs > 0):
        raise ValueError(f"envs={envs!r} is not allowed: expected a positive integer")
    if not seconds > SETTLE_S + AVG_S:
        raise ValueError(f"seconds={seconds!r} is not allowed: expected > {SETTLE_S + AVG_S}")
    rng = np.random.default_rng(seed)
    names = [t for t in terrains for _ in range(envs)]
    cmds = np.concatenate([sample_commands(t, envs, rng) for t in terrains])
    keys = jax.random.split(jax.random.PRNGKey(seed), len(names))
    result = {t: {} for t in terrains}
    for mode, aware in (("terrain_aware", True), ("nominal", False)):
        run = make_runner(seconds, aware, pull_n, pull_dir, pull_s)
        m_b, _, _ = run.env.batch_model(names, seed=seed)
        out = run.fn(m_b, keys, jnp.asarray(cmds), loco_params())
        out = jax.tree_util.tree_map(np.asarray, out)
        for i, t in enumerate(terrains):
            sl = slice(i * envs, (i + 1) * envs)
            result[t][mode] = metrics(jax.tree_util.tree_map(lambda x: x[sl], out), cmds[sl],
                                      run.env.cfg.rates.control_hz)
        if progress is not None:
            progress(mode)
    return result
