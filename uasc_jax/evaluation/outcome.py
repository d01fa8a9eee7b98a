"""Trial outcome by the paper's failure rules (Sec. VI-C), from the 50 Hz records of a trial batch.

A trial fails if the robot
  * kept its support margin (d_stab on the polygon of the feet in contact) below d_crit for more
    than MARGIN_S = 0.5 s,
  * kept the handle force (F/T, filtered) above f_crit for more than FORCE_S = 0.3 s,
  * slipped in more than SLIP_RUN = 3 consecutive support phases of one leg,
  * touched an obstacle (trunk or head),
  * fell or diverged,
  * or did not reach the end region (`terrain.COURSE_END_M` along the route) within the time limit.
The thresholds are Table I's (f_crit 38 N, d_crit 2.5 cm).
"""

from __future__ import annotations

import numpy as np

from uasc_jax.envs import terrain

MARGIN_S = 0.5
FORCE_S = 0.3
SLIP_RUN = 3
F_CRIT_N = 38.0
D_CRIT_M = 0.025
FAILURE_RULES = ("margin", "force", "slip", "obstacle", "fall", "timeout")


def longest_run(mask: np.ndarray) -> np.ndarray:
    """Longest run of True along the last axis: [..., T] bool -> [...] int."""
    m = np.asarray(mask, bool)
    run = np.zeros(m.shape[:-1], int)
    best = np.zeros(m.shape[:-1], int)
    for t in range(m.shape[-1]):
        run = np.where(m[..., t], run + 1, 0)
        best = np.maximum(best, run)
    return best


def progress(rec, directions) -> np.ndarray:
    """[B, T] distance along each trial's route axis (m)."""
    return np.einsum("btk,bk->bt", np.asarray(rec.base_pos)[..., :2], np.asarray(directions))


def outcomes(rec, crec, directions, time_limits, control_hz: int = 50) -> dict:
    """Per trial [B]: `success`, each failure rule's flag (FAILURE_RULES), `t_complete` (s, the first
    time the base is in the end region; nan if never), over the first time_limits[b] seconds."""
    T = np.asarray(rec.fallen).shape[1]
    t = (np.arange(T) + 1) / control_hz
    inside = t[None, :] <= np.asarray(time_limits)[:, None]
    prog = progress(rec, directions)
    at_end = (prog >= terrain.COURSE_END_M) & inside
    reached = at_end.any(1)
    t_complete = np.where(reached, t[np.argmax(at_end, axis=1)], np.nan)
    # rules are judged up to completion (or the time limit)
    until = inside & (t[None, :] <= np.where(reached, t_complete, np.inf)[:, None])
    f = np.linalg.norm(np.asarray(rec.ft)[..., :3], axis=-1)
    flags = {
        "margin": longest_run((np.asarray(crec["d_stab_contact"]) < D_CRIT_M) & until) > MARGIN_S * control_hz,
        "force": longest_run((f > F_CRIT_N) & until) > FORCE_S * control_hz,
        "slip": np.max(np.where(until, np.asarray(crec["max_slip_run"]), 0), axis=1) > SLIP_RUN,
        "obstacle": np.any(np.asarray(rec.collided) & until, axis=1),
        "fall": np.any((np.asarray(rec.fallen) | np.asarray(rec.diverged)) & until, axis=1),
        "timeout": ~reached,
    }
    fail = np.zeros(len(reached), bool)
    for k in FAILURE_RULES:
        fail |= flags[k]
    return {"success": ~fail, "t_complete": t_complete, **flags}
