"""Intent-training data: batched closed-loop rollouts of the synthetic operators (paper Sec. III).

Every episode is one operator walking a random schedule of segments (standing start, maneuvers,
stops and restarts: `operator.random_schedule`) on one terrain, holding the handle; the robot
walks under the locomotion layer driven by `GuidedWalker` (perturbed force following: it lags,
leads and disagrees, and never sees the route). The 50 Hz records give o_k (eq. 5) and per-sample
labels; training windows of W = 16 steps are cut on the fly.

The split is by operator: `TRAIN_OPERATORS` (0-7) for training and validation (validation takes
whole episodes), `TEST_OPERATORS` (8, 9) are never seen in training, `OOD_OPERATORS` (10-19) are
drawn from widened distributions (`population`) and reported separately. Each episode's terrain
and random stream come from its own seed, so an episode is the same whichever batch runs it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from uasc_jax.config import (  # noqa: F401  (SPLITS and the operator sets: also imported from here)
    MANEUVERS,
    N_OPERATORS,
    N_POOL,
    SPLITS,
    TERRAINS,
    TEST_OPERATORS,
    TRAIN_OPERATORS,
    ConfigError,
    check_names,
    env_config,
    override,
)
from uasc_jax.control.guidance import GuidedWalker
from uasc_jax.control.locomotion import loco_params
from uasc_jax.envs.guidance_env import GuidanceEnv
from uasc_jax.rollout import rollout

WINDOW = 16  # GRU observation window (paper Sec. III: 16 steps at 50 Hz)
# who drove the robot in an episode: the data walker (`generate`), Ours on one terrain (`generate_closed_loop`),
# Ours or MSC-w/o-UA on the evaluation's course (`generate_course`)
DRIVERS = ("walker", "closed_loop", "course")
OOD_OPERATORS = tuple(range(N_OPERATORS, N_POOL))


@dataclasses.dataclass(frozen=True)
class DataConfig:
    episode_s: float = 8.0
    reps: int = 4  # episodes per (pool operator, terrain); the first maneuver cycles through the five
    ood_reps: int = 1  # episodes per (OOD operator, terrain)
    batch_envs: int = 60  # environments per compiled batch
    stride: int = 2  # window stride (50 Hz steps) for training samples
    val_every: int = 6  # every val_every-th training-operator episode goes to validation
    terrains: tuple = TERRAINS
    seed: int = 0
    env_overrides: tuple = ()  # "field=value" overrides of the environment config (calibration)
    # per-episode scale of the data walker's force-following gain (GuidedWalker): FOG's mean handle
    # force on the real robot was 11.6 N (Table II), so a guided Go2 follows light pushes
    follow_gain: tuple = (2.0, 3.5)  # calibrated with the population (train.calibrate_intent)
    # episodes per (pool operator, terrain) driven by the shared controller (Ours) instead of the walker
    # (`generate_closed_loop`); their OOD episodes per (operator, terrain): closed_loop_ood_reps
    closed_loop_reps: int = 2
    closed_loop_ood_reps: int = 1
    # course episodes (`generate_course`): the evaluation's course (sections, slick patches, obstacles) under
    # shared control at varied authority: course_reps trials per (training operator, scenario, driver), the
    # drivers Ours and MSC-w/o-UA at each constant authority of course_alphas; course_reps per (held-out
    # operator, scenario) and one per (OOD operator, scenario) under Ours; each trial cut into episode_s
    # episodes up to course_horizon_s (the loop's distribution: obstacle detours, yaw off the course axis,
    # stops at the finish)
    course_reps: int = 2
    course_alphas: tuple = (0.3, 0.7)
    course_horizon_s: float = 16.0

    def __post_init__(self):
        object.__setattr__(self, "terrains", check_names("data.terrains", self.terrains, TERRAINS))
        for f, lo in (("reps", 1), ("ood_reps", 0), ("batch_envs", 1), ("stride", 1), ("val_every", 2),
                      ("closed_loop_reps", 0), ("closed_loop_ood_reps", 0), ("course_reps", 0)):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= lo):
                raise ConfigError(f"data.{f}={v!r} is not allowed: expected an integer >= {lo}")
        object.__setattr__(self, "course_alphas", tuple(float(a) for a in self.course_alphas))
        if not all(0.0 <= a <= 1.0 for a in self.course_alphas):
            raise ConfigError(f"data.course_alphas={self.course_alphas!r} is not allowed: expected authorities in [0, 1]")
        if not self.course_horizon_s >= self.episode_s:
            raise ConfigError(f"data.course_horizon_s={self.course_horizon_s!r} is not allowed: expected >= "
                              f"episode_s ({self.episode_s})")
        if not self.episode_s * 50 > WINDOW + 10:
            raise ConfigError(f"data.episode_s={self.episode_s!r} is not allowed: expected > 0.52 s")


@dataclasses.dataclass
class IntentData:
    """Episodes of 50 Hz samples. obs [E, T, OBS_DIM]; per-step labels [E, T] (maneuver: class id per
    sample); per-episode ids [E] (operator, terrain index, split)."""

    obs: np.ndarray
    v_d: np.ndarray
    w_d: np.ndarray
    ambiguous: np.ndarray
    valid: np.ndarray  # robot up, no divergence
    maneuver: np.ndarray
    operator: np.ndarray
    terrain: np.ndarray
    split: np.ndarray  # 0 train, 1 val, 2 test, 3 ood
    driver: np.ndarray | None = None  # [E] DRIVERS: 0 the data walker, 1 Ours on a terrain patch, 2 the course
    fingerprint: str = ""  # data_fingerprint() of the code and config that generated it

    def save(self, path: str) -> None:
        from uasc_jax.cli import write_npz

        d = dataclasses.asdict(self)
        d["fingerprint"] = np.asarray(self.fingerprint)
        write_npz(path, d)

    @staticmethod
    def load(path: str) -> IntentData:
        try:
            with np.load(path) as z:
                kw = {f.name: z[f.name] if f.name in z.files else None for f in dataclasses.fields(IntentData)
                      if f.name != "fingerprint"}
                fp = str(z["fingerprint"]) if "fingerprint" in z.files else ""
        except (OSError, KeyError, ValueError, EOFError) as e:
            raise ValueError(f"intent data file {path!r} is missing or corrupt: {e}") from None
        if kw["maneuver"].shape != kw["v_d"].shape:
            raise ValueError(f"intent data file {path!r}: maneuver {kw['maneuver'].shape} is not per sample like "
                             f"v_d {kw['v_d'].shape} (data of an older version: regenerate it)")
        if kw["driver"] is None:
            kw["driver"] = np.zeros(len(kw["split"]), np.int32)
        return IntentData(**kw, fingerprint=fp)

    def __post_init__(self):
        if self.driver is None:
            self.driver = np.zeros(len(self.split), np.int32)

    def subset(self, episodes: np.ndarray) -> IntentData:
        """The episodes selected by a boolean mask or index array [E]."""
        return IntentData(**{f.name: getattr(self, f.name)[episodes] for f in dataclasses.fields(IntentData)
                             if f.name != "fingerprint"}, fingerprint=self.fingerprint)

    @staticmethod
    def concat(a: IntentData, b: IntentData) -> IntentData:
        """The episodes of a, then those of b (same episode length); the fingerprint is a's + b's."""
        if a.obs.shape[1:] != b.obs.shape[1:]:
            raise ValueError(f"IntentData.concat: episodes of {a.obs.shape[1:]} and {b.obs.shape[1:]} samples")
        return IntentData(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)])
                             for f in dataclasses.fields(IntentData) if f.name != "fingerprint"},
                          fingerprint=f"{a.fingerprint}+{b.fingerprint}" if b.fingerprint != a.fingerprint else a.fingerprint)

    def heldout(self) -> IntentData:
        """The test-split (held-out operators) and OOD episodes."""
        return self.subset(self.split >= SPLITS.index("test"))

    def windows(self, split: str, stride: int = 1) -> np.ndarray:
        """[N, 2] (episode, last step) index pairs of the valid windows of a split."""
        (split,) = check_names("split", split, SPLITS)
        eps = np.nonzero(self.split == SPLITS.index(split))[0]
        T = self.obs.shape[1]
        ts = np.arange(WINDOW - 1, T, stride)
        e, t = np.meshgrid(eps, ts, indexing="ij")
        e, t = e.ravel(), t.ravel()
        # the whole window must come from a standing robot
        ok = self.valid[e, t] & self.valid[e, t - WINDOW + 1]
        return np.stack([e[ok], t[ok]], -1).astype(np.int32)


# the code that generates intent data: a change to any of these makes shipped data and models stale
_FINGERPRINT_FILES = ("config.py", "intent_data.py", "rollout.py", "envs/operator.py", "envs/population.py",
                      "envs/sensors.py", "envs/guidance_env.py", "envs/terrain.py", "envs/robot.py", "envs/scene.py",
                      "envs/go2_model.py", "control/guidance.py", "control/locomotion.py", "control/gait.py",
                      "control/foothold.py", "control/wbc.py", "control/stance.py", "control/base.py",
                      "control/shared.py", "control/authority.py", "control/robot_safe.py", "models/confidence.py",
                      "models/intent.py", "evaluation/scenarios.py", "evaluation/protocol.py")


def data_fingerprint(cfg: DataConfig) -> str:
    """SHA-256 (first 16 hex digits) of the data-generating source files and the data config."""
    import hashlib

    root = os.path.dirname(os.path.abspath(__file__))
    d = dataclasses.asdict(cfg)
    d.pop("batch_envs")  # episodes do not depend on how they are batched
    d = {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
    h = hashlib.sha256(json.dumps(d, sort_keys=True).encode())
    for rel in _FINGERPRINT_FILES:
        path = os.path.join(root, rel)
        if os.path.isfile(path):
            with open(path, "rb") as f:
                h.update(rel.encode() + b"\0" + f.read())
    return h.hexdigest()[:16]


def episode_table(cfg: DataConfig) -> np.ndarray:
    """[E, 4] (operator, first maneuver, terrain index, split) of every episode."""
    rows = []
    n_ter = len(cfg.terrains)
    for op in range(N_POOL):
        reps = cfg.reps if op < N_OPERATORS else cfg.ood_reps
        for rep, ter in itertools.product(range(reps), range(n_ter)):
            man = (op + ter + rep * n_ter) % len(MANEUVERS)
            if op in OOD_OPERATORS:
                split = 3
            elif op in TEST_OPERATORS:
                split = 2
            else:
                split = 1 if (op + ter + rep) % cfg.val_every == 0 else 0
            rows.append((op, man, ter, split))
    return np.asarray(rows, dtype=np.int32)


def episode_seeds(cfg: DataConfig, n: int) -> np.ndarray:
    """Per-episode terrain seeds (the episode's row index under the data seed)."""
    return cfg.seed * 100_000 + np.arange(n)


def data_config_from(info: dict) -> DataConfig:
    """The DataConfig recorded in a model's info (model.json 'data_config')."""
    d = dict(info)
    for k in ("terrains", "env_overrides", "follow_gain"):
        if k in d:
            d[k] = tuple(d[k])
    return DataConfig(**d)


def heldout_rows(cfg: DataConfig) -> np.ndarray:
    """Rows of `episode_table(cfg)` of the held-out (test) and OOD episodes, in the order of
    `IntentData.heldout()` (the shipped heldout.npz)."""
    return np.nonzero(episode_table(cfg)[:, 3] >= SPLITS.index("test"))[0]


def generate(cfg: DataConfig, progress=None, episodes=None) -> IntentData:
    """Runs every episode of `episode_table(cfg)` (or the rows `episodes` of it) in batches of
    cfg.batch_envs (one compilation), the robot driven by the data walker."""
    table = episode_table(cfg)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), len(table))
    tseeds = episode_seeds(cfg, len(table))
    if episodes is not None:
        sel = np.asarray(episodes)
        table, keys, tseeds = table[sel], keys[sel], tseeds[sel]
    ecfg = override(env_config(episode_s=cfg.episode_s), list(cfg.env_overrides))
    env = GuidanceEnv(ecfg)
    ctrl = GuidedWalker(env, scale_range=tuple(cfg.follow_gain))
    return _run_table(cfg, env, ctrl, loco_params(), table, keys, tseeds, 0, progress)


def closed_loop_table(cfg: DataConfig) -> np.ndarray:
    """[E, 4] episode table of the closed-loop episodes (closed_loop_reps per pool operator and terrain)."""
    return episode_table(dataclasses.replace(cfg, reps=cfg.closed_loop_reps, ood_reps=cfg.closed_loop_ood_reps))


def generate_closed_loop(cfg: DataConfig, model, progress=None) -> IntentData:
    """Episodes of `closed_loop_table(cfg)` with the robot driven by the shared controller of Ours
    (`control.shared`, intent model `model`): the observations a deployed model meets, where the
    robot's motion follows the shared command rather than the walker's force following. Their keys
    and terrain seeds are disjoint from the walker episodes'."""
    from uasc_jax.control.shared import SharedController, shared_params

    table = closed_loop_table(cfg)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 7919), len(table))
    tseeds = episode_seeds(cfg, len(table)) + 50_000
    ecfg = override(env_config(episode_s=cfg.episode_s), list(cfg.env_overrides))
    env = GuidanceEnv(ecfg)
    ctrl = SharedController(env, model.variant)
    return _run_table(cfg, env, ctrl, shared_params("Ours", model), table, keys, tseeds, 1, progress)


def course_episodes(rec, trial_ops, trial_scen, sections, cfg: DataConfig) -> dict:
    """Cuts each course trial's 50 Hz records (`protocol.Result.rec` [B, T]) into episode_s episodes from its
    start: {obs, v_d, w_d, maneuver, ambiguous, valid [E, T_ep], operator, terrain, split, trial [E]}.
    valid: the robot up and the physics sound (a fall ends a trial's data); an episode without one valid
    window is dropped. split by operator: training operators to train, every val_every-th (operator,
    scenario, trial) to validation; TEST_OPERATORS test; OOD_OPERATORS ood. terrain: the course section."""
    t_ep = int(round(cfg.episode_s * 50))
    obs = np.asarray(rec.obs)
    n_ep = obs.shape[1] // t_ep
    valid = ~(np.asarray(rec.fallen) | np.asarray(rec.diverged))
    lab = rec.label
    out = {k: [] for k in ("obs", "v_d", "w_d", "maneuver", "ambiguous", "valid", "operator", "terrain", "split", "trial")}
    for b in range(obs.shape[0]):
        op = int(trial_ops[b])
        if op in OOD_OPERATORS:
            split = SPLITS.index("ood")
        elif op in TEST_OPERATORS:
            split = SPLITS.index("test")
        else:
            split = SPLITS.index("val") if (op + int(trial_scen[b]) + b) % cfg.val_every == 0 else SPLITS.index("train")
        for e in range(n_ep):
            sl = slice(e * t_ep, (e + 1) * t_ep)
            v = valid[b, sl]
            if not (v[WINDOW - 1:] & v[:len(v) - WINDOW + 1]).any():
                continue
            for k, x in (("obs", obs), ("v_d", lab.v_d), ("w_d", lab.w_d), ("maneuver", lab.maneuver),
                         ("ambiguous", lab.ambiguous), ("valid", valid)):
                out[k].append(np.asarray(x[b, sl]))
            out["operator"].append(op)
            out["terrain"].append(TERRAINS.index(sections[b]))
            out["split"].append(split)
            out["trial"].append(b)
    return {k: np.asarray(v) for k, v in out.items()}


def course_entries(cfg: DataConfig) -> list:
    """The protocol entries that drive the course episodes: Ours, then MSC-w/o-UA at each course alpha."""
    return [("Ours", "Ours")] + [(f"MSC-w/o-UA alpha={a:g}", "MSC-w/o-UA", {"fog_gain": 1.0, "alpha_const": {
        "FASC": a, "MSC-w/o-UA": a}}) for a in cfg.course_alphas]


def course_operator_cycles(cfg: DataConfig) -> tuple:
    """(training operators' cycle, held-out and OOD operators' cycle) of the course trials: the trial runner
    cycles its operators and alternates sections, so every second pass of an operator set swaps neighbouring
    operators (each meets both sections): course_reps passes of the training and held-out operators, one of
    the OOD operators."""
    def passes(ops, n):
        return tuple(o if r % 2 == 0 else ops[i ^ 1] for r in range(n) for i, o in enumerate(ops))

    return passes(TRAIN_OPERATORS, cfg.course_reps), passes(TEST_OPERATORS, cfg.course_reps) + OOD_OPERATORS


def generate_course(cfg: DataConfig, model, progress=None) -> IntentData:
    """Course episodes (driver 2) on the evaluation's course and scenarios (`evaluation.scenarios`), on the
    intent data seed (`protocol.INTENT_DATA_SEEDS`: never an evaluation or tuning seed), each trial cut into
    episodes up to cfg.course_horizon_s by `course_episodes`. The training operators walk every scenario
    course_reps times under Ours (intent model `model`) and under MSC-w/o-UA at each constant authority of
    cfg.course_alphas (the robot under shared control at varied authority); the held-out operators
    course_reps times and the OOD operators once, under Ours (what the evaluation meets). Two batches of the
    evaluation's protocol runner."""
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    if cfg.course_reps < 1:
        raise ConfigError("generate_course: data.course_reps is 0 (no course episodes)")
    train_ops, eval_ops = course_operator_cycles(cfg)
    parts = []
    for k, (ops, entries) in enumerate(((train_ops, course_entries(cfg)), (eval_ops, [("Ours", "Ours")]))):
        res = protocol.run_configs(entries, list(sc.SCENARIOS), len(ops), operators=ops,
                                   seed=protocol.INTENT_DATA_SEEDS[0], models={model.variant: model},
                                   horizon_s=cfg.course_horizon_s, intent_data=True,
                                   progress=None if progress is None else (lambda i, n, _, k=k: progress(k * n + i, 2 * n)))
        for _, r in res.items():
            scen = np.asarray([list(sc.SCENARIOS).index(s) for s in r.trials.scenarios])
            parts.append(course_episodes(r.rec, r.trials.operators, scen, r.trials.sections, cfg))
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    if not np.all(np.isfinite(cat["obs"][cat["valid"]])):
        raise FloatingPointError("intent data: non-finite observations on valid course samples")
    return IntentData(obs=cat["obs"].astype(np.float32), v_d=cat["v_d"].astype(np.float32),
                      w_d=cat["w_d"].astype(np.float32), ambiguous=cat["ambiguous"].astype(bool),
                      valid=cat["valid"].astype(bool), maneuver=cat["maneuver"].astype(np.int32),
                      operator=cat["operator"].astype(np.int32), terrain=cat["terrain"].astype(np.int32),
                      split=cat["split"].astype(np.int32), driver=np.full(len(cat["split"]), 2, np.int32),
                      fingerprint=data_fingerprint(cfg))


def _run_table(cfg, env, ctrl, params, table, keys, tseeds, driver: int, progress) -> IntentData:
    ecfg = env.cfg
    _, axes, _ = env.batch_model(["asphalt"], seed=0)

    def one(m, rng, man, op, pool):
        es = env.reset(m, rng, man, op, pool=pool)
        _, _, (rec, _) = rollout(env, ctrl, params, m, es, ecfg.n_map_ticks)
        return {"obs": rec.obs, "v_d": rec.label.v_d, "w_d": rec.label.w_d, "maneuver": rec.label.maneuver,
                "ambiguous": rec.label.ambiguous, "valid": ~(rec.fallen | rec.diverged)}

    fn = jax.jit(jax.vmap(one, in_axes=(axes, 0, 0, 0, None)))
    B = cfg.batch_envs
    outs = []
    n_batches = -(-len(table) // B)
    for b in range(n_batches):
        idx = np.arange(b * B, (b + 1) * B) % len(table)  # the last batch wraps (same compile)
        rows = table[idx]
        names = [cfg.terrains[t] for t in rows[:, 2]]
        m_b, _, _ = env.batch_model(names, seed=tseeds[idx])
        out = fn(m_b, keys[idx], jnp.asarray(rows[:, 1]), jnp.asarray(rows[:, 0]), env.pool)
        out = jax.tree_util.tree_map(np.asarray, out)
        n_real = min(B, len(table) - b * B)
        outs.append({k: v[:n_real] for k, v in out.items()})
        if progress is not None:
            progress(b + 1, n_batches)
    cat = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    if not np.all(np.isfinite(cat["obs"][cat["valid"]])):
        raise FloatingPointError("intent data: non-finite observations on valid samples")
    return IntentData(obs=cat["obs"].astype(np.float32), v_d=cat["v_d"].astype(np.float32),
                      w_d=cat["w_d"].astype(np.float32), ambiguous=cat["ambiguous"],
                      valid=cat["valid"], maneuver=cat["maneuver"].astype(np.int32), operator=table[:, 0],
                      terrain=table[:, 2], split=table[:, 3], driver=np.full(len(table), driver, np.int32),
                      fingerprint=data_fingerprint(cfg))


def summary(data: IntentData) -> dict:
    out = {}
    for i, s in enumerate(SPLITS):
        sel = data.split == i
        out[s] = {"episodes": int(sel.sum()), "fallen_episodes": int((~data.valid[sel, -1]).sum()),
                  "operators": sorted({int(o) for o in data.operator[sel]})}
    return out


def describe(data: IntentData) -> str:
    return json.dumps(summary(data))
