"""The controller's fault monitor: plausibility checks on its own sensors' readings, named fault flags,
and the degraded mode they put the controller in.

It reads only what the controller reads (`SensorView`, `shared.PlanInputs`): the F/T at 100 Hz, o_k, the
tracker's x_r and the local map at 50 Hz. Each check is a property no healthy sensor can violate, with a
threshold (`MonitorParams`, in the parameter pytree) set from the fault-free data's extremes with a margin
(docs/faults.md gives the measured extremes):

flag          check                                                                          mode
nonfinite     a NaN or inf in o_k, the F/T or x_r (that tick commands the safe command of     (tick)
              eq. 28, `shared.safe_command`; the flag alone changes no mode)
ft_frozen     the F/T reading bit-identical for `frozen_ticks` 100 Hz samples (its noise    stop
              never repeats a value)
ft_rail       a force channel at the sensor's range (`faults.FT_RANGE_N`)                    stop
ft_jump       a second difference of the F/T force beyond `ft_jerk_n` at 100 Hz: the 8 Hz    stop
              low-pass bounds it (a 130 N step of the true force gives 14 N), an offset step
              after the filter does not obey it
xr_frozen     the tracker's x_r bit-identical for `frozen_ticks` 50 Hz ticks                 stop
xr_jump       |delta r| between 50 Hz ticks beyond `xr_jump_m` (a person cannot move so fast) stop
imu_frozen    o_k's waist-IMU part bit-identical for `frozen_ticks` ticks                    robot_only
imu_jump      |delta a_h| (planar) beyond `imu_jump_ms2` or |delta omega_h| beyond           robot_only
              `gyro_jump_rads` between ticks
obs_frozen    the whole o_k bit-identical for `frozen_ticks` ticks (a stalled intent queue)  robot_only
map_invalid   a non-finite cell in the local map (the cell is treated as unknown: occupied,   stop
              untraversable, slick)
map_stale     the map bit-identical for `map_stale_ticks` ticks (it updates every 5)         stop
hands_off     |f_xy| below `hands_off_n` for `hands_off_ticks` ticks once the handle was held  stop
              (|f_xy| above `grip_n` once): nobody holds it
ft_dynamics   the F/T's planar force against the handle force the robot's own dynamics imply  stop
              (`wbc.dynamics_base_force`, through the F/T's own low-pass): the residual,
              each 100 Hz sample clipped to `ft_dyn_clip_n` (a push or a bump is brief), in an
              EMA of `ft_dyn_tau_s`, beyond `ft_dyn_n` once `ft_dyn_warmup_s` have passed: an
              offset that grows too slowly for `ft_jump` (a drift). Not when the residual rose
              abruptly: if it crosses with the residual's short EMA (`ft_dyn_fast_s`) above
              `ft_dyn_low_n` for less than `ft_dyn_ramp_s`, the episode is an external contact (an
              obstacle against the trunk: a force the F/T rightly does not see) and the check holds
              until that short EMA is below `ft_dyn_low_n` again. The hold needs something to touch
              the body: it applies only while the obstacle detector's clearance (o_k) is below
              `ft_dyn_near_m`; away from obstacles an abrupt offset is flagged like a drift

Flags latch for the rest of the trial (a sensor that misbehaved once is not trusted again without a
reset). Modes: `robot_only`, the human authority 0 (u = u_r*, eq. 27 with alpha_eff = 0; the critical set
still applies); `stop`, a controlled stop: the command ramps to 0 at `stop_decel` (m/s^2, rad/s^2) and
stays there. The deployment runtime (`uasc_jax.deploy.runtime.Monitor`) runs the same checks in NumPy.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from uasc_jax.envs.sensors import OBS_LAYOUT
from uasc_jax.envs.terrain import OBS_CLEAR_MAX_M
from uasc_jax.numerics import real

FLAGS = ("nonfinite", "ft_frozen", "ft_rail", "ft_jump", "xr_frozen", "xr_jump", "imu_frozen", "imu_jump",
         "obs_frozen", "map_invalid", "map_stale", "hands_off", "ft_dynamics")
F = {k: i for i, k in enumerate(FLAGS)}
ROBOT_ONLY_FLAGS = ("imu_frozen", "imu_jump", "obs_frozen")
MODES = ("nominal", "robot_only", "stop")
_STOP_MASK = jnp.asarray([f not in ROBOT_ONLY_FLAGS + ("nonfinite",) for f in FLAGS])
_RO_MASK = jnp.asarray([f in ROBOT_ONLY_FLAGS for f in FLAGS])
IMU = slice(11, 17)
CLEARANCE = [name for name, *_ in OBS_LAYOUT].index("obstacle_clearance")  # o_k's obstacle clearance (/ OBS_CLEAR_MAX_M)


@struct.dataclass
class MonitorParams:
    frozen_ticks: jax.Array  # samples / ticks of a bit-identical reading that make it frozen
    ft_rail_n: jax.Array  # a force channel at or beyond this is at the sensor's rail (N)
    ft_jerk_n: jax.Array  # largest plausible second difference of the filtered force at 100 Hz (N)
    xr_jump_m: jax.Array  # largest plausible change of the tracked r between 50 Hz ticks (m)
    imu_jump_ms2: jax.Array  # ... of the planar waist acceleration a_h (m/s^2)
    gyro_jump_rads: jax.Array  # ... of the waist yaw rate (rad/s)
    map_stale_ticks: jax.Array  # 50 Hz ticks of a bit-identical map that make it stale
    hands_off_n: jax.Array  # |f_xy| below this (N) ...
    hands_off_ticks: jax.Array  # ... for this many 50 Hz ticks: nobody holds the handle
    grip_n: jax.Array  # |f_xy| above this once: the handle has been held (the hands-off check arms)
    stop_decel: jax.Array  # the controlled stop's ramp (m/s^2 and rad/s^2)
    ft_dyn_n: jax.Array  # |EMA of the F/T-minus-dynamics planar residual| beyond this (N): ft_dynamics
    ft_dyn_tau_s: jax.Array  # that EMA's time constant (s)
    ft_dyn_clip_n: jax.Array  # each sample's residual clipped to this norm first (N)
    ft_dyn_warmup_s: jax.Array  # the check arms after this long (s of F/T samples)
    ft_dyn_low_n: jax.Array  # |residual| in a ft_dyn_fast_s EMA below this (N): no external force
    ft_dyn_fast_s: jax.Array  # that short EMA's time constant (s; the sample's own noise would break a ramp)
    ft_dyn_ramp_s: jax.Array  # a crossing less than this long after the residual left ft_dyn_low_n: a contact
    ft_dyn_near_m: jax.Array  # ... if the obstacle detector's clearance is below this (m): something can touch
    enabled: jax.Array  # 1: the flags act on the command; 0: they are only recorded


def monitor_params(**kw) -> MonitorParams:
    d = dict(frozen_ticks=3.0, ft_rail_n=199.0, ft_jerk_n=12.0, xr_jump_m=0.15, imu_jump_ms2=2.0,
             gyro_jump_rads=0.4, map_stale_ticks=8.0, hands_off_n=1.0, hands_off_ticks=25.0, grip_n=3.0, stop_decel=1.0,
             ft_dyn_n=6.0, ft_dyn_tau_s=1.0, ft_dyn_clip_n=15.0, ft_dyn_warmup_s=1.0, ft_dyn_low_n=3.0,
             ft_dyn_fast_s=0.1, ft_dyn_ramp_s=1.0, ft_dyn_near_m=0.5, enabled=1.0)
    d.update(kw)
    return MonitorParams(**{k: jnp.asarray(v, real()) for k, v in d.items()})


@struct.dataclass
class MonitorState:
    ft1: jax.Array  # [6] the last F/T sample (100 Hz)
    ft2: jax.Array  # [6] the one before
    n_ft: jax.Array  # F/T samples seen (the second difference needs three)
    dyn_z: jax.Array  # [3, 2] the F/T low-pass's state on the dynamics' handle force (the controller's)
    dyn1: jax.Array  # [3] the last f_dyn sample (the replay's record)
    dyn2: jax.Array  # [3] the one before
    dyn_ema: jax.Array  # [2] EMA of the clipped planar residual F/T - dynamics (N)
    dyn_fast: jax.Array  # [2] its short EMA (ft_dyn_fast_s): what the contact test reads
    n_dyn: jax.Array  # residual samples seen (the ft_dynamics check's warm-up)
    dyn_high: jax.Array  # samples since the residual's short EMA was last below ft_dyn_low_n
    dyn_contact: jax.Array  # bool: the residual's present episode rose abruptly (an external contact)
    near: jax.Array  # bool: the last tick's obstacle clearance was below ft_dyn_near_m (a contact is possible)
    ft_same: jax.Array  # consecutive bit-identical F/T samples
    obs1: jax.Array  # [OBS_DIM] the last o_k
    xr1: jax.Array  # [5] the last x_r
    map1: jax.Array  # [C, C] the last map heights (NaN cells as 0)
    n_tick: jax.Array  # 50 Hz ticks seen
    xr_same: jax.Array
    imu_same: jax.Array
    obs_same: jax.Array
    map_same: jax.Array
    low_force: jax.Array
    gripped: jax.Array  # bool: the handle has been held
    flags: jax.Array  # [len(FLAGS)] bool, latched
    mode: jax.Array  # int32 index into MODES


def init_state(obs_dim: int, map_shape) -> MonitorState:
    z = jnp.zeros((), real())
    return MonitorState(ft1=jnp.zeros(6), ft2=jnp.zeros(6), n_ft=jnp.zeros((), jnp.int32), ft_same=z,
                        dyn_z=jnp.zeros((3, 2)), dyn1=jnp.zeros(3), dyn2=jnp.zeros(3), dyn_ema=jnp.zeros(2), dyn_fast=jnp.zeros(2), n_dyn=z, dyn_high=z,
                        dyn_contact=jnp.zeros((), bool), near=jnp.zeros((), bool),
                        obs1=jnp.zeros(obs_dim), xr1=jnp.zeros(5), map1=jnp.zeros(map_shape),
                        n_tick=jnp.zeros((), jnp.int32), xr_same=z, imu_same=z, obs_same=z, map_same=z,
                        low_force=z, gripped=jnp.zeros((), bool), flags=jnp.zeros(len(FLAGS), bool), mode=jnp.zeros((), jnp.int32))


def _count(same, c):
    return jnp.where(same, c + 1.0, 0.0)


def dynamics_residual(mp: MonitorParams, ms: MonitorState, f, f_dyn, ok, dt: float):
    """(EMA [2], samples seen, samples high, contact episode, ft_dynamics raised) after one sample: the planar
    residual of the F/T force f [>= 2] against the dynamics' handle force f_dyn [>= 2] (both sensor frame, N),
    clipped to ft_dyn_clip_n, into the EMA of time constant ft_dyn_tau_s (dt: the sample period, s); a
    non-finite F/T sample (ok False) leaves it as it was. An EMA beyond ft_dyn_n raises the flag unless the
    residual rose abruptly (its short EMA above ft_dyn_low_n for less than ft_dyn_ramp_s when it crossed) while
    an obstacle is near (ms.near, the last tick's): that episode is an external contact, and it lasts until
    the short EMA is below ft_dyn_low_n again or no obstacle is near."""
    e = f[:2] - f_dyn[:2]
    n = jnp.sqrt(jnp.sum(e * e))
    e = e * jnp.minimum(1.0, mp.ft_dyn_clip_n / jnp.maximum(n, 1e-9))
    a = jnp.minimum(dt / mp.ft_dyn_tau_s, 1.0)
    use = ok & jnp.all(jnp.isfinite(f_dyn[:2]))
    ema = jnp.where(use, ms.dyn_ema + a * (e - ms.dyn_ema), ms.dyn_ema)
    n_dyn = ms.n_dyn + 1.0
    fast = jnp.where(use, ms.dyn_fast + jnp.minimum(dt / mp.ft_dyn_fast_s, 1.0) * (e - ms.dyn_fast), ms.dyn_fast)
    low = use & (jnp.sqrt(jnp.sum(fast * fast)) < mp.ft_dyn_low_n)
    high = jnp.where(low, 0.0, ms.dyn_high + 1.0)
    over = (n_dyn * dt >= mp.ft_dyn_warmup_s) & (jnp.sqrt(jnp.sum(ema * ema)) > mp.ft_dyn_n)
    slow = high * dt >= mp.ft_dyn_ramp_s
    contact = ms.near & ~low & (ms.dyn_contact | (over & ~slow))
    # near an obstacle a flag needs the residual high for ft_dyn_ramp_s without a break (so not at a contact's
    # dip either); away from one nothing can press on the body, and the EMA alone decides
    return ema, fast, n_dyn, high, contact, over & ~contact & (slow | ~ms.near)


def ft_sample(mp: MonitorParams, ms: MonitorState, ft, f_dyn=None, dt: float = 0.01) -> MonitorState:
    """The 100 Hz checks on one F/T sample [6]: frozen, at the rail, a second difference no filtered
    force can have; with f_dyn [3] (the handle force the robot's dynamics imply, sensor frame, through the
    F/T's low-pass; dt its sample period, s) also the F/T against it (ft_dynamics)."""
    ok = jnp.all(jnp.isfinite(ft))
    f = jnp.where(jnp.isfinite(ft), ft, 0.0)
    same = jnp.all(f == ms.ft1) & (ms.n_ft >= 1)
    ft_same = _count(same, ms.ft_same)
    d2 = jnp.max(jnp.abs(f[:3] - 2 * ms.ft1[:3] + ms.ft2[:3]))
    jump = (ms.n_ft >= 2) & (d2 > mp.ft_jerk_n)
    rail = jnp.any(jnp.abs(f[:3]) >= mp.ft_rail_n)
    new = (jnp.zeros(len(FLAGS), bool).at[F["ft_frozen"]].set(ft_same >= mp.frozen_ticks)
           .at[F["ft_rail"]].set(rail).at[F["ft_jump"]].set(jump).at[F["nonfinite"]].set(~ok))
    ms = ms.replace(ft2=ms.ft1, ft1=f, n_ft=jnp.minimum(ms.n_ft + 1, 2), ft_same=ft_same, flags=ms.flags | new)
    if f_dyn is None:
        return ms
    ema, fast, n_dyn, high, contact, raised = dynamics_residual(mp, ms, f, f_dyn, ok, dt)
    return ms.replace(dyn2=ms.dyn1, dyn1=f_dyn, dyn_ema=ema, dyn_fast=fast, n_dyn=n_dyn, dyn_high=high, dyn_contact=contact, flags=ms.flags.at[F["ft_dynamics"]].set(ms.flags[F["ft_dynamics"]] | raised))


def tick(mp: MonitorParams, ms: MonitorState, obs, x_r, map_h, map_ok=None) -> MonitorState:
    """The 50 Hz checks on o_k [OBS_DIM], x_r [5] and the map heights [C, C] (map_ok: every layer of every
    cell finite; default: the heights' finiteness); then the mode."""
    map_ok = jnp.all(jnp.isfinite(map_h)) if map_ok is None else map_ok
    ok = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(x_r))
    o = jnp.where(jnp.isfinite(obs), obs, 0.0)
    xr = jnp.where(jnp.isfinite(x_r), x_r, 0.0)
    mh = jnp.where(jnp.isfinite(map_h), map_h, 0.0)
    seen = ms.n_tick >= 1
    xr_same = _count(jnp.all(xr == ms.xr1) & seen, ms.xr_same)
    imu_same = _count(jnp.all(o[IMU] == ms.obs1[IMU]) & seen, ms.imu_same)
    obs_same = _count(jnp.all(o == ms.obs1) & seen, ms.obs_same)
    map_same = _count(jnp.all(mh == ms.map1) & seen, ms.map_same)
    f_xy = jnp.linalg.norm(o[:2])
    gripped = ms.gripped | (f_xy > mp.grip_n)
    low = _count((f_xy < mp.hands_off_n) & gripped, ms.low_force)
    xr_jump = seen & (jnp.linalg.norm(xr[:2] - ms.xr1[:2]) > mp.xr_jump_m)
    near = o[CLEARANCE] * OBS_CLEAR_MAX_M < mp.ft_dyn_near_m
    imu_jump = seen & ((jnp.max(jnp.abs(o[14:16] - ms.obs1[14:16])) > mp.imu_jump_ms2)
                       | (jnp.abs(o[13] - ms.obs1[13]) > mp.gyro_jump_rads))
    new = (jnp.zeros(len(FLAGS), bool).at[F["nonfinite"]].set(~ok)
           .at[F["xr_frozen"]].set(xr_same >= mp.frozen_ticks).at[F["xr_jump"]].set(xr_jump)
           .at[F["imu_frozen"]].set(imu_same >= mp.frozen_ticks).at[F["imu_jump"]].set(imu_jump)
           .at[F["obs_frozen"]].set(obs_same >= mp.frozen_ticks)
           .at[F["map_invalid"]].set(~map_ok)
           .at[F["map_stale"]].set(map_same >= mp.map_stale_ticks)
           .at[F["hands_off"]].set(low >= mp.hands_off_ticks))
    flags = ms.flags | new
    mode = jnp.where(jnp.any(flags & _STOP_MASK), 2, jnp.where(jnp.any(flags & _RO_MASK), 1, 0)).astype(jnp.int32)
    return ms.replace(obs1=o, xr1=xr, map1=mh, n_tick=jnp.minimum(ms.n_tick + 1, 1), xr_same=xr_same,
                      imu_same=imu_same, obs_same=obs_same, map_same=map_same, low_force=low, gripped=gripped, flags=flags,
                      near=near,
                      mode=jnp.where(mp.enabled > 0.5, mode, 0))


def stop_command(mp: MonitorParams, u_prev, dt: float):
    """One tick of the controlled stop: u_prev [3] moved toward 0 by at most stop_decel * dt per axis."""
    step = mp.stop_decel * dt
    return u_prev - jnp.clip(u_prev, -step, step)


# an unknown map cell (no sensor return) as the worst ground the risk cues, u_r* and the foothold costs can see
UNKNOWN_CELL = {"h": 0.0, "s": 0.5, "rho": 0.0, "o": 1.0, "mu": 0.0}


def sanitize_map(tmap):
    """The local map with its non-finite cells (no sensor return) as unknown ground: height 0, slope
    0.5 rad, traversability 0, occupied, friction 0 (what the risk cues and foothold costs treat as worst);
    finite cells exactly as they were."""
    bad = ~(jnp.isfinite(tmap.h) & jnp.isfinite(tmap.s) & jnp.isfinite(tmap.rho) & jnp.isfinite(tmap.o)
            & jnp.isfinite(tmap.mu))
    return dataclasses.replace(tmap, **{k: jnp.where(bad, v, getattr(tmap, k)) for k, v in UNKNOWN_CELL.items()})


def flag_names(flags) -> list:
    """The raised flags' names of one [len(FLAGS)] boolean vector."""
    return [f for f, on in zip(FLAGS, list(flags)) if bool(on)]


