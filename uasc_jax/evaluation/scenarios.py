"""The five guidance scenarios of the paper (Sec. VI-C) and batched closed-loop trials on them.

Every scenario is the same course (`terrain.make_course_batch`) laid along its route axis: a start
on asphalt, a rough or block section with slick patches (0.8-2.0 m), an obstacle zone with
obstacles beside the route (2.2-3.0 m), and the end region (from 3.4 m). The operator stands for
1 s, then walks the scenario's maneuver along that axis, waits for a lagging robot and leads a stray
one back (`operator.operator_step`), and stands once the robot is at the finish line 0.4 m into the
end region (`terrain.COURSE_FINISH_M`) until the time limit; the controller is never told the route.
Trials are paired across methods by seed: the same operator, course, slick patches, obstacles and
disturbances for every method.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from uasc_jax import sharding as shd
from uasc_jax.config import ConfigError, env_config
from uasc_jax.envs import operator as opm
from uasc_jax.envs import terrain
from uasc_jax.envs.guidance_env import GuidanceEnv, maneuver_id
from uasc_jax.rollout import rollout

STAND_S = 1.0  # standing start of every trial
ROBOT_HALF_WIDTH_M = 0.16  # half the Go2's width (m)
ROBOT_HALF_LENGTH_M = 0.38  # base to head tip (m): the half extent across a sideways route
SECTIONS = ("rough", "blocks")  # the course's rough section alternates between these by trial


@dataclasses.dataclass(frozen=True)
class Scenario:
    maneuver: str
    direction: tuple  # route axis (world, the robot starts facing +x)
    half_width_m: float  # the robot's half extent across the route (obstacle placement)
    time_limit_s: float


# Time limits: the standing start plus twice the course length at the population's median speed of
# the maneuver (forward 0.5, backward 0.35, sideways 0.25, S-bend 0.45 m/s).
SCENARIOS = {
    "forward": Scenario("forward", (1.0, 0.0), ROBOT_HALF_WIDTH_M, STAND_S + 2 * terrain.COURSE_END_M / 0.5),
    "backward": Scenario("backward", (-1.0, 0.0), ROBOT_HALF_WIDTH_M, STAND_S + 2 * terrain.COURSE_END_M / 0.35),
    "rightward": Scenario("rightward", (0.0, -1.0), ROBOT_HALF_LENGTH_M, STAND_S + 2 * terrain.COURSE_END_M / 0.25),
    "leftward": Scenario("leftward", (0.0, 1.0), ROBOT_HALF_LENGTH_M, STAND_S + 2 * terrain.COURSE_END_M / 0.25),
    # the S-bend weaves ~0.2 m about its axis: its obstacles stand that much further out
    "s_bend": Scenario("s_bend", (1.0, 0.0), ROBOT_HALF_WIDTH_M + 0.2, STAND_S + 2 * terrain.COURSE_END_M / 0.45),
}


def check_scenarios(names) -> tuple:
    names = tuple([names] if isinstance(names, str) else names)
    bad = [n for n in names if n not in SCENARIOS]
    if bad or not names:
        raise ConfigError(f"scenario {bad or names!r} is not allowed: expected names from {list(SCENARIOS)}")
    return names


def scenario_schedule(name: str) -> opm.Schedule:
    sc = SCENARIOS[check_scenarios(name)[0]]
    return opm.make_schedule([("stand", STAND_S), (sc.maneuver, 1e3)], finish=(sc.direction, terrain.COURSE_FINISH_M))


@dataclasses.dataclass(frozen=True)
class TrialSet:
    """B paired trials (numpy metadata + what the batched rollout needs)."""

    scenarios: tuple  # [B] scenario names
    sections: tuple  # [B] rough / blocks
    operators: np.ndarray  # [B]
    seeds: np.ndarray  # [B] terrain and random-stream seed of each trial
    directions: np.ndarray  # [B, 2]

    def __len__(self):
        return len(self.scenarios)

    def take(self, idx) -> "TrialSet":
        """The trials at indices idx (repeats allowed: the same trial for several methods)."""
        idx = np.asarray(idx)
        return TrialSet(tuple(self.scenarios[i] for i in idx), tuple(self.sections[i] for i in idx),
                        self.operators[idx], self.seeds[idx], self.directions[idx])


def trial_set(scenarios, trials_per_scenario: int, operators, seed: int = 0) -> TrialSet:
    """`trials_per_scenario` trials of each scenario: operators cycle through `operators`, sections
    alternate, seeds are seed * 100003 + scenario index * 1009 + trial (never shared between scenarios)."""
    scenarios = check_scenarios(scenarios)
    if not (isinstance(trials_per_scenario, int) and trials_per_scenario > 0):
        raise ConfigError(f"trials_per_scenario={trials_per_scenario!r} is not allowed: expected a positive integer")
    ops = list(operators)
    names, secs, opr, seeds, dirs = [], [], [], [], []
    for sc in scenarios:
        for k in range(trials_per_scenario):
            names.append(sc)
            secs.append(SECTIONS[k % len(SECTIONS)])
            opr.append(ops[k % len(ops)])
            seeds.append(seed * 100003 + list(SCENARIOS).index(sc) * 1009 + k)
            dirs.append(SCENARIOS[sc].direction)
    if max(seeds) >= 2**31 or seed < 0:
        raise ConfigError(f"seed={seed!r} is not allowed: expected 0 <= seed <= {(2**31 - 1 - 5 * 1009) // 100003} "
                          "(trial seeds must fit an int32)")
    return TrialSet(tuple(names), tuple(secs), np.asarray(opr), np.asarray(seeds), np.asarray(dirs, np.float32))


def course_env(seconds: float, **overrides) -> GuidanceEnv:
    """The environment of the course (every operator id allowed, obstacles on)."""
    return GuidanceEnv(env_config(episode_s=seconds, operators=tuple(range(opm.N_POOL)), **overrides))


def course_model(env: GuidanceEnv, ts: TrialSet, distinct: int | None = None, rows=None, courses=None):
    """(batched model, in_axes) of the trials' courses. `distinct` N: only the first N trials'
    courses are generated and repeated over the batch (benchmarks of large batches). `rows` (int [B']):
    the model of the batch ts.take(rows), each distinct trial's course generated once (the protocol's
    configurations share their trials). `courses`: one `terrain.CourseConfig` for all, or one per
    generated trial (default: the course as it is)."""
    n = len(ts) if distinct is None else min(distinct, len(ts))
    hw = [SCENARIOS[s].half_width_m for s in ts.scenarios[:n]]
    cl = terrain.course_list(courses, len(ts))[:n] if courses is not None and not isinstance(
        courses, terrain.CourseConfig) else courses
    tb = terrain.make_course_batch(ts.sections[:n], ts.directions[:n], hw, env.cfg.terrain, ts.seeds[:n],
                                   env.cfg.with_obstacles, cl)
    idx = np.arange(len(ts)) % n if rows is None else np.asarray(rows)
    if rows is not None and (idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= n):
        raise ConfigError(f"rows must index the {n} generated courses, got {idx.tolist()!r}")
    m_b, axes = terrain.batch_model(env.mx, env.ids, tb, env.cfg.terrain)
    if len(idx) != n or (idx != np.arange(n)).any():  # each course's arrays built once, gathered on the device
        take = jnp.asarray(idx, jnp.int32)
        m_b = shd.map_batched(lambda x: x[take], m_b, axes)
    return m_b, axes


def trial_inputs(ts: TrialSet):
    """(keys [B, 2], maneuvers [B], operators [B], schedules [B]) for `make_trial_rollout`."""
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(ts.seeds, jnp.int32))  # = PRNGKey(seed) of each trial
    man = jnp.asarray([maneuver_id(SCENARIOS[s].maneuver) for s in ts.scenarios], jnp.int32)
    names = sorted(set(ts.scenarios))  # one schedule per scenario, gathered per trial
    per = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[scenario_schedule(s) for s in names])
    idx = jnp.asarray([names.index(s) for s in ts.scenarios])
    sch = jax.tree_util.tree_map(lambda x: x[idx], per)
    return keys, man, jnp.asarray(ts.operators, jnp.int32), sch


def make_trial_rollout(env: GuidanceEnv, ctrl, m_axes, n_map_ticks: int, params_axis=None):
    """Jitted `(params, m_b, keys, maneuvers, operators, schedules) -> (es, cs, records)` over B
    trials from the course start (yaw 0). `params_axis` 0 gives every trial its own parameters
    (a stacked pytree: methods or swept weights as a batch axis), None shares them."""

    def one(params, m, key, man, op, sch):
        es = env.reset(m, key, man, op, schedule=sch, yaw0=0.0)
        return rollout(env, ctrl, params, m, es, n_map_ticks)

    return jax.jit(jax.vmap(one, in_axes=(params_axis, m_axes, 0, 0, 0, 0)))


def segment_masks(progress, section: str, control_hz: int = 50) -> dict:
    """Boolean masks [T] of one trial's 50 Hz samples over the course parts, from 1 s after the walk
    starts: `asphalt` before the section, the section (keyed by its name, `rough`/`blocks`), `obstacle`
    (the zone) and `after` (past the obstacle zone, up to the finish line, where the person stops leading
    and stands)."""
    p = np.asarray(progress)
    walking = np.arange(len(p)) / control_hz > STAND_S + 1.0
    parts = {"asphalt": p < terrain.COURSE_SECTION_M[0],
             section: (p >= terrain.COURSE_SECTION_M[0]) & (p < terrain.COURSE_SECTION_M[1]),
             "obstacle": (p >= terrain.COURSE_OBSTACLE_M[0]) & (p < terrain.COURSE_OBSTACLE_M[1]),
             "after": (p >= terrain.COURSE_OBSTACLE_M[1]) & (p < terrain.COURSE_FINISH_M)}
    return {k: walking & m for k, m in parts.items()}


def segment_means(values, progress, section: str, control_hz: int = 50, min_samples: int = 1) -> dict:
    """Means of a 50 Hz series of one trial over the course parts (`segment_masks`); None where the
    trial has fewer than min_samples such samples."""
    v = np.asarray(values)
    return {k: float(v[m].mean()) if m.sum() >= min_samples else None
            for k, m in segment_masks(progress, section, control_hz).items()}


def segment_names(progress: np.ndarray, section: str) -> np.ndarray:
    """Per sample the course part under the robot: 'asphalt', the section's name ('rough'/'blocks')
    or 'obstacle' (inside the obstacle zone), from the along-route progress (m)."""
    p = np.asarray(progress)
    out = np.full(p.shape, "asphalt", dtype=object)
    out[(p >= terrain.COURSE_SECTION_M[0]) & (p < terrain.COURSE_SECTION_M[1])] = section
    out[(p >= terrain.COURSE_OBSTACLE_M[0]) & (p < terrain.COURSE_OBSTACLE_M[1])] = "obstacle"
    return out
