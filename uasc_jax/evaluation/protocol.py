"""The evaluation protocol (paper Sec. VI-C) as batched closed-loop rollouts.

Every configuration (a Table II method or a Table III variant) runs the same trials: the five
scenarios x N trials, paired by seed (same operator, course, slick patches, obstacles and random
streams). All configurations run as *one* batch (configuration-major rows, each configuration's
parameters once: `make_chunk_fns(groups=...)` runs the rows of a configuration with its parameters
unbatched; the Table III variants' smaller intent networks are embedded exactly in the full network's
structure by `intent.embed_in_full`, so one compilation serves them all; the trial axis sharded over all
devices by `uasc_jax.sharding` where there are several); the batch runs in time chunks of
CHUNK_S (one compiled chunk function, called repeatedly: a progress bar over chunks, records moved
to the host per chunk). The horizon is the longest time limit of the chosen scenarios; each trial
is judged up to its own limit.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from uasc_jax import sharding as shd
from uasc_jax.config import TEST_OPERATORS, ConfigError
from uasc_jax.control import shared as sh
from uasc_jax.envs.population import OOD_OPERATORS
from uasc_jax.envs.terrain import DEFAULT_COURSE, CourseConfig
from uasc_jax.evaluation import scenarios as sc
from uasc_jax.models.intent import embed_in_full
from uasc_jax.rollout import init_controller, rollout

CHUNK_S = 2.0  # simulated seconds per compiled chunk
OPERATOR_SETS = {"heldout": TEST_OPERATORS, "ood": OOD_OPERATORS}
TUNING_SEEDS = (777,)  # train/tune_baselines.TUNE_SEED: never an evaluation seed
PERSONAL_SEEDS = tuple(range(900, 920))  # operator K's own tuning walk (`train.tune --operator K`): never evaluation
INTENT_DATA_SEEDS = (4242,)  # the intent models' course episodes (`intent_data.generate_course`): never evaluation


def operator_set(name: str) -> tuple:
    if name not in OPERATOR_SETS:
        raise ConfigError(f"operators={name!r} is not allowed: expected one of {list(OPERATOR_SETS)}")
    return tuple(OPERATOR_SETS[name])


def check_configs(names) -> tuple:
    names = tuple(names)
    allowed = sh.METHODS + sh.VARIANTS
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ConfigError(f"configuration {bad or names!r} is not allowed: expected names from {list(allowed)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"configurations {list(names)} repeat a name")
    return names


def check_entries(configs) -> list:
    """[(label, configuration name, baseline parameters or None, params_fn or None, course or None)] from
    names, or tuples of two to five of those (a sweep runs one configuration with several baseline parameter
    sets, with its `SharedParams` changed by params_fn(p) -> p, or on another `terrain.CourseConfig`
    (the world calibration), under distinct labels)."""
    entries = []
    for c in configs:
        e = (c, c, None, None, None) if isinstance(c, str) else tuple(c) + (None,) * (5 - len(tuple(c)))
        if (len(e) != 5 or not isinstance(e[0], str) or (e[3] is not None and not callable(e[3]))
                or (e[4] is not None and not isinstance(e[4], CourseConfig))):
            raise ConfigError(f"configuration entry {c!r} is not allowed: expected a name or (label, name, "
                              "baseline or None[, params_fn or None[, CourseConfig]])")
        entries.append(e)
    check_configs(sorted({e[1] for e in entries}))
    labels = [e[0] for e in entries]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"configurations {labels} repeat a label")
    return entries


@dataclasses.dataclass
class Result:
    """Records of every configuration's trials, in `trials` order: rec/crec [B, T, ...] numpy."""

    trials: sc.TrialSet
    rec: object
    crec: dict
    time_limits: np.ndarray
    wall_s: float  # compile and rollout (phase_s: where the call's time went)
    phase_s: dict = dataclasses.field(default_factory=dict)  # {setup, compile, rollout} seconds of the call


def make_chunk_fns(env, ctrl, m_axes, chunk_ticks: int, mesh=None, donate: bool = False, groups: int | None = None,
                   fault_spec=None):
    """Jitted (init, chunk): init(params_b, m_b, keys, man, ops, sch) -> (es, cs) and
    chunk(params_b, m_b, es, cs) -> (es, cs, (rec, crec)) over chunk_ticks map ticks. With a mesh of
    several devices every output is placed along the batch axis over it (`sharding.AXIS`), so the
    chunk can be compiled for the init's outputs before they exist (`compile_chunk_fns`). donate: the
    chunk takes over the buffers of the es and cs it is given (its new state is written into them: one
    copy of the batch's state on the device instead of two); the caller must not use them again.

    groups: None, params_b has one pytree per batch row. An int G: params_b holds G pytrees (leading axis
    G) and the B rows are G consecutive groups of B / G rows, group g run with pytree g: the rows are
    viewed as [G, B / G] inside and vmapped over the group's rows with its parameters unbatched, so each
    network layer is one matrix product per group rather than one small product per row (the Table II
    batch: 5 configurations x 150 trials). The same values as the per-row form up to float rounding.

    fault_spec: a `faults.FaultSpec`: init takes a fifth row, each trial's fault kind id (`faults.KINDS`), and
    draws the trial's fault from its key (`faults.draw`, the key folded with `faults.KEY_FOLD`)."""
    from uasc_jax.envs import faults as flt

    def init_one(params, m, key, man, op, sch, kind=None):
        fault = None if kind is None else flt.draw(jax.random.fold_in(key, flt.KEY_FOLD), kind, fault_spec)
        es = env.reset(m, key, man, op, schedule=sch, yaw0=0.0, fault=fault)
        state = (es, init_controller(env, ctrl, params, m, es))
        # strong-typed like the chunk's outputs (a weakly typed leaf would compile the chunk twice)
        return jax.tree_util.tree_map(lambda x: jax.lax.convert_element_type(x, x.dtype), state)

    def chunk_one(params, m, es, cs):
        return rollout(env, ctrl, params, m, es, chunk_ticks, cs=cs)

    init = batch_jit(_batched(init_one, m_axes, 4 if fault_spec is None else 5, groups), mesh)
    chunk = batch_jit(_batched(chunk_one, m_axes, 2, groups), mesh, donate_argnums=(2, 3) if donate else ())
    return init, chunk


def _batched(one, m_axes, n_rows: int, groups: int | None):
    """one(params, m, *rows) vmapped over the batch: per row (groups None) or per group of rows with the
    group's parameters (see `make_chunk_fns`); n_rows arguments after m, all batched along axis 0."""
    flat = jax.vmap(one, in_axes=(0, m_axes) + (0,) * n_rows)
    if groups is None:
        return flat
    per_group = jax.vmap(jax.vmap(one, in_axes=(None, m_axes) + (0,) * n_rows), in_axes=(0, m_axes) + (0,) * n_rows)

    def run(params, m, *rows):
        def split(x):
            if x.shape[0] % groups:
                raise ValueError(f"a batch of {x.shape[0]} rows does not split into {groups} groups")
            return x.reshape((groups, x.shape[0] // groups) + x.shape[1:])

        m_g = shd.map_batched(split, m, m_axes)
        out = per_group(params, m_g, *jax.tree_util.tree_map(split, rows))
        return jax.tree_util.tree_map(lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]), out)

    run.__name__ = run.__qualname__ = f"{one.__name__}_grouped"  # the traced function's name (profiles, logs)
    return run


def batch_jit(fn, mesh=None, donate_argnums=()):
    """jax.jit(fn), its outputs (all batched along axis 0) placed over the mesh's devices where it has several."""
    out = {} if mesh is None or mesh.size == 1 else {"out_shardings": NamedSharding(mesh, P(shd.AXIS))}
    return jax.jit(fn, donate_argnums=donate_argnums, **out)


def compile_chunk_fns(init, chunk, params, m_b, inputs):
    """(init, chunk) of `make_chunk_fns` compiled for these arguments, the two compilations at once:
    the init's in a thread while the chunk is traced and compiled for the init's output types (XLA
    compiles without Python's lock; on a 2-core CPU 54 s instead of 65 s for the pair)."""
    from concurrent.futures import ThreadPoolExecutor

    lowered = init.lower(params, m_b, *inputs)
    with ThreadPoolExecutor(1) as pool:
        init_c = pool.submit(lowered.compile)
        chunk_c = chunk.lower(params, m_b, *lowered.out_info).compile()
        return init_c.result(), chunk_c


_COMPILED: collections.OrderedDict = collections.OrderedDict()  # compiled_chunk_fns' memo, oldest first
MEMO_SIZE = 4  # compiled (init, chunk) pairs kept in this process


def compiled_chunk_fns(env, ctrl, m_axes, chunk_ticks: int, mesh, params, m_b, inputs, groups: int | None = None,
                       fault_spec=None):
    """`compile_chunk_fns(*make_chunk_fns(..., donate=True, groups=groups))` (the chunk takes over the state it
    is given),
    memoised in this process: a later call with the same
    environment configuration, controller, model axes, chunk length, mesh and argument types (tree
    structure, shapes, dtypes, weak types, shardings), under the same matmul precision and x64 setting,
    reuses the compiled pair instead of tracing both functions again and loading them from the persistent
    cache (a sweep of parameter values, `eval/benchmark.py`'s warm run). Everything the traced functions
    read besides their arguments is fixed by that key: the scene and operator pool by the configuration,
    the networks' structure by the controller's variant. `clear_compiled()` empties it (e.g. after changing
    how dots are lowered)."""
    key = _memo_key(env, ctrl, m_axes, chunk_ticks, mesh, (params, m_b, inputs)) + (groups, repr(fault_spec))
    if key in _COMPILED:
        _COMPILED.move_to_end(key)
        return _COMPILED[key]
    fns = compile_chunk_fns(*make_chunk_fns(env, ctrl, m_axes, chunk_ticks, mesh, donate=True, groups=groups,
                                            fault_spec=fault_spec), params, m_b, inputs)
    _COMPILED[key] = fns
    while len(_COMPILED) > MEMO_SIZE:
        _COMPILED.popitem(last=False)
    return fns


def clear_compiled() -> None:
    _COMPILED.clear()


def _memo_key(env, ctrl, m_axes, chunk_ticks, mesh, args) -> tuple:
    from jax.api_util import shaped_abstractify

    leaves, treedef = jax.tree_util.tree_flatten(args)
    sig = tuple((shaped_abstractify(x), getattr(x, "sharding", None)) for x in leaves)
    axes_leaves, axes_def = jax.tree_util.tree_flatten(m_axes)
    ctrl_key = (type(ctrl), ctrl.variant, ctrl.record_inputs, ctrl.loco.smooth, ctrl.loco.terrain_aware)
    return (env.cfg, ctrl_key, tuple(axes_leaves), axes_def, int(chunk_ticks), mesh, treedef, sig,
            jax.config.jax_default_matmul_precision, jax.config.jax_enable_x64)


def world_rows(entries, n: int, n_pad: int, rows):
    """(the entries' distinct courses in order, None the default; the generated-trial index of every batch
    row): courses are generated per (course, trial), course w's trial t at index w * n + t; `rows`
    [len(entries) * n_pad] is each batch row's trial (configuration-major, each padded to n_pad)."""
    worlds = list(dict.fromkeys(e[4] for e in entries))
    w_of = np.repeat([worlds.index(e[4]) for e in entries], n_pad)
    return worlds, w_of * n + np.asarray(rows)

def _entry_params(name, model, baseline, fn):
    """One entry's parameters, its intent network in the full structure (`intent.embed_in_full`)."""
    p = sh.shared_params(name, model, baseline=baseline)
    p = p.replace(intent=embed_in_full(p.intent, model.variant))
    return p if fn is None else fn(p)


def run_configs(configs, scenarios, trials_per_scenario: int, operators: str = "heldout", seed: int = 0,
                models=None, baseline=None, chunk_s: float = CHUNK_S, horizon_s: float | None = None,
                progress=None, env_overrides=None, record_inputs: bool = False, tuning: bool = False,
                grouped: bool = True, intent_data: bool = False, faults=None, fault_spec=None) -> dict:
    """Runs every configuration on the same trials. Returns {config: Result}.

    models: {intent variant: IntentModel} (default: the shipped defaults, `checkpoint.load_default`);
    progress(done_chunks, total_chunks, label) is called after every chunk; record_inputs adds every tick's
    Algorithm 1 inputs to crec (`in_*` keys, `shared.PlanInputs`: the deployment replay).
    configs: names, or (label, name, baseline parameters[, params_fn[, course]]) entries (results keyed by
    label; params_fn(SharedParams) -> SharedParams changes one entry's parameters, e.g. its risk weights;
    course, a `terrain.CourseConfig`, gives the entry's trials that course instead of the default: all
    entries still run as one batch, the same trial seeds on every course).
    tuning: the baselines' sweep (train/tune_baselines.py): `seed` must be a tuning seed and `operators`
    the training operators' indices; otherwise a tuning seed is refused.
    intent_data: the intent models' course episodes (`intent_data.generate_course`): `seed` must be an intent
    data seed and `operators` a tuple of operator ids (held-out and OOD ones included: the intent models'
    test and OOD splits, on seeds no evaluation uses).
    grouped: each configuration's parameters once (`make_chunk_fns(groups=...)`, the default); False, one
    copy per batch row (the form before 2026-12-22: a single vmap, cheaper to trace, the same values up to
    float rounding; `eval/benchmark.py`'s Table II child compares the two).
    faults: per generated trial (in `scenarios.trial_set` order) a fault kind name (`faults.KINDS`, "none" for
    a fault-free trial of the same batch): every configuration meets the same faults on the same trials, drawn
    from `fault_spec` (default `faults.FaultSpec()`); rec gains `fault_on`."""
    import time

    from uasc_jax.models import checkpoint as ck

    t_start = time.time()
    entries = check_entries(configs)
    scenarios = sc.check_scenarios(scenarios)
    if tuning:
        if seed not in TUNING_SEEDS:
            raise ConfigError(f"seed={seed} is not a tuning seed {TUNING_SEEDS}")
        ops = tuple(operators)
        if set(ops) & (set(OPERATOR_SETS["heldout"]) | set(OPERATOR_SETS["ood"])):
            raise ConfigError(f"tuning operators {ops} include evaluation operators")
    elif intent_data:
        if seed not in INTENT_DATA_SEEDS:
            raise ConfigError(f"seed={seed} is not an intent data seed {INTENT_DATA_SEEDS}")
        ops = tuple(int(o) for o in operators)
    else:
        if seed in TUNING_SEEDS:
            raise ConfigError(f"seed={seed} is the baselines' tuning seed: evaluation trials must not be tuning trials")
        if seed in INTENT_DATA_SEEDS:
            raise ConfigError(f"seed={seed} is the intent models' data seed: evaluation trials must not be training data")
        if seed in PERSONAL_SEEDS:
            raise ConfigError(f"seed={seed} is a person's tuning seed (train.tune --operator): evaluation trials must "
                              "not be tuning trials")
        ops = operator_set(operators)
    ts = sc.trial_set(scenarios, trials_per_scenario, ops, seed)
    limits = np.asarray([sc.SCENARIOS[s].time_limit_s for s in ts.scenarios])
    horizon = float(horizon_s) if horizon_s is not None else float(limits.max())
    limits = np.minimum(limits, horizon)
    env = sc.course_env(chunk_s, **(env_overrides or {}))
    chunk_ticks = int(round(chunk_s * env.cfg.rates.map_hz))
    n_chunks = int(math.ceil(horizon / chunk_s - 1e-9))
    models = dict(models or {})
    mesh = shd.env_mesh()
    # one batch: every configuration's trials (its network in the full structure), configuration-major,
    # each configuration's trials padded (last trial repeated) so that the batch splits over the devices
    # (the padding is dropped below); each configuration's parameters once (`make_chunk_fns` groups)
    n = len(ts)
    names = [e[0] for e in entries]
    trial_rows = shd.pad_index(n, mesh.size // math.gcd(len(names), mesh.size))
    n_pad = len(trial_rows)
    rows = np.tile(trial_rows, len(names))  # the trial of each batch row
    plist = []
    for _, name, bp, fn, _ in entries:
        variant = sh.configuration(name)[0]
        if variant not in models:
            models[variant] = ck.load_default(variant)
        plist.append(_entry_params(name, models[variant], bp or baseline, fn))
    # each entry's parameters and each trial's course built once, the courses gathered over the batch
    params = sh.stack_params(plist, rows=None if grouped else np.repeat(np.arange(len(names)), n_pad))
    worlds, gen_rows = world_rows(entries, n, n_pad, rows)
    if worlds == [None]:
        m_b, axes = sc.course_model(env, ts, rows=rows)
    else:  # each distinct course's trials generated once, each entry's rows gathered from its own
        m_b, axes = sc.course_model(env, ts.take(np.tile(np.arange(n), len(worlds))), rows=gen_rows,
                                    courses=[w if w is not None else DEFAULT_COURSE for w in worlds for _ in range(n)])
    inputs = sc.trial_inputs(ts.take(rows))
    if faults is not None:
        from uasc_jax.envs import faults as flt

        kinds = np.asarray(faults)
        if kinds.shape != (n,):
            raise ConfigError(f"faults: expected one fault kind per trial ({n}), got shape {kinds.shape}")
        inputs = inputs + (flt.kind_ids(list(kinds))[np.asarray(rows)],)
        fault_spec = flt.FaultSpec() if fault_spec is None else fault_spec
    if mesh.size > 1:  # the trial axis over the devices (uasc_jax.sharding), the parameters on every device
        params, m_b, inputs = (shd.shard_batch(params, mesh, None if grouped else 0), shd.shard_batch(m_b, mesh, axes),
                               shd.shard_batch(inputs, mesh))
    ctrl = sh.SharedController(env, "full", record_inputs=record_inputs)
    t0 = time.time()
    init, chunk = compiled_chunk_fns(env, ctrl, axes, chunk_ticks, mesh, params, m_b, inputs,
                                     groups=len(names) if grouped else None,
                                     fault_spec=fault_spec if faults is not None else None)
    t_run = time.time()
    es, cs = init(params, m_b, *inputs)
    recs = []
    for done in range(1, n_chunks + 1):
        es, cs, r = chunk(params, m_b, es, cs)
        recs.append(shd.to_host(r))
        if progress is not None:
            progress(done, n_chunks, f"{len(names)} configurations x {n} trials")
    rec, crec = jax.tree_util.tree_map(lambda *x: np.concatenate(x, axis=1), *recs)
    wall = time.time() - t0
    phases = {"setup": t0 - t_start, "compile": t_run - t0, "rollout": time.time() - t_run}
    out = {}
    for k, name in enumerate(names):
        sl = slice(k * n_pad, k * n_pad + n)
        out[name] = Result(trials=ts, rec=jax.tree_util.tree_map(lambda x: x[sl], rec),
                           crec={kk: v[sl] for kk, v in crec.items()}, time_limits=limits, wall_s=wall,
                           phase_s=phases)
    return out
