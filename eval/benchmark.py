"""Throughput: bare MJX physics vs the closed loops on the evaluation's own scene (the forward course:
asphalt, a rough/block section with slick patches, obstacles; foot contacts) and batch, in one run:
`Locomotion` (operator + sensing + gait + footholds + WBC under a fixed command) and the shared
controller of `Ours` and of `FOG` (+ the intent ensemble, u_r*, the authority law). Plus MuJoCo C
(`mujoco.rollout`, all CPU threads). Writes DIR/benchmark.json (`closed_loop` and `ratio` as
{method: {"<envs>": value}}) and prints a table.

Two more parts (`--parts`, default all three on a GPU; `--quick` runs `physics` only):
`table2`: the wall time of the Table II protocol (the five methods x `--table2-trials` trials per
scenario, metrics included) in a child process with an empty compilation cache (`cold`: compile
included), its second run in that process (`warm`: compile excluded) and a new process on the cache the
first one filled (`cached`), with `compile_stages` of the cold and cached runs (JAX's own compile events:
trace, lower, XLA compile or cache load, per function; `CompileLog`); `intent`: `python -m train.train_intent` (data generation + the default
recipe) in a child process, `intent_train_s`. A fourth, `scaling` (never by default; the multi-GPU run):
bare MJX and the closed loop of Ours at `--scaling-envs` environments per device on one device and
sharded over every device (`uasc_jax.sharding`, the evaluation's own path) at N x that batch, in one run;
`scaling.efficiency` (and the top-level `efficiency`) = throughput on N devices / (N x throughput on one).
The `table2` part runs the protocol over every device of the machine (the protocol shards its batch).
An existing DIR/benchmark.json is updated part by part (a
GPU call of 10 minutes can make one part), each part's command under `commands`."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from uasc_jax.cache import enable_compilation_cache
from uasc_jax.cli import run_child
from uasc_jax.config import ConfigError, TerrainConfig, override


def _time(fn, *args, repeats: int = 2):
    out = fn(*args)
    jax.block_until_ready(out)  # compile + warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def profile_summary(trace_dir: str, n_steps: int, top: int = 12) -> dict:
    """Device-time breakdown of one traced call from the jax.profiler XPlane files in trace_dir.

    Uses the device planes (`/device:GPU:*`): their stream lines (kernels as executed), else the "XLA Ops"
    line.
    Returns the device time and kernel count per physics step (mean kernel duration tells launch-bound
    from throughput-bound work) and the `top` ops by share of device time. No device plane (a CPU run):
    the host thread-pool events instead, marked by "plane"."""
    import glob
    from collections import defaultdict

    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
    if not files:
        return {"error": f"no .xplane.pb under {trace_dir}"}
    pd = jax.profiler.ProfileData.from_file(files[-1])
    planes = [pl for pl in pd.planes if pl.name.startswith("/device:")]
    if not planes:
        planes = [pl for pl in pd.planes if pl.name.startswith("/host:CPU")]
    tot, cnt = defaultdict(float), defaultdict(int)
    for pl in planes:
        lines = list(pl.lines)
        streams = [ln for ln in lines if ln.name.startswith("Stream") or ln.name.startswith("tf_")]
        use = streams or [ln for ln in lines if ln.name == "XLA Ops"]
        for ln in use:
            for ev in ln.events:
                name = re.sub(r"[.:]\d+$", "", ev.name)  # fusion.123 -> fusion (group instances)
                tot[name] += ev.duration_ns
                cnt[name] += 1
    t_all, n_all = sum(tot.values()), sum(cnt.values())
    if n_all == 0:
        return {"error": "no device events in the trace", "planes": [pl.name for pl in pd.planes]}
    ranked = sorted(tot, key=tot.get, reverse=True)[:top]
    return {
        "plane": planes[0].name,
        "device_us_per_step": t_all / 1e3 / n_steps,
        "kernels_per_step": n_all / n_steps,
        "mean_kernel_us": t_all / 1e3 / n_all,
        "top": [{"op": k, "share": tot[k] / t_all, "count_per_step": cnt[k] / n_steps} for k in ranked],
    }


def _traced(fn, args, trace_dir: str, n_steps: int) -> dict:
    """One traced call; a profiler failure is recorded in the result instead of losing the timings."""
    try:
        with jax.profiler.trace(trace_dir):
            jax.block_until_ready(fn(*args))
        return profile_summary(trace_dir, n_steps)
    except Exception as e:  # noqa: BLE001 - the profile is diagnostics, the timings are the result
        return {"error": f"profiling failed: {e!r}"}


def _tree_bytes(tree) -> int:
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "dtype")))


def _compile(fn, args, fast: bool):
    """fn compiled ahead of time for args (`cache.compile_fast` when fast) -> (the executable, seconds)."""
    from uasc_jax.cache import compile_fast

    t0 = time.perf_counter()
    exe = compile_fast(fn, *args) if fast else fn.lower(*args).compile()
    return exe, time.perf_counter() - t0


def memory_breakdown(m_b, axes, es0, cs0, executables: dict, B: int) -> dict:
    """Bytes per environment of what the closed loop holds: the batched model fields (the heightfield:
    heights + the friction map, repeated per env), MJX's data (its contact and constraint arrays apart),
    the rest of the environment state (operator, sensors, local map, ...), the shared controller's state
    (the intent window of gate inputs `xbuf` apart) and each compiled loop's XLA temporaries
    (`memory_analysis`, the scan buffers and intermediates)."""
    import dataclasses

    per = {}
    batched = [f.name for f in dataclasses.fields(axes) if type(getattr(axes, f.name)) is int]  # in_axes 0
    per["model_heightfield"] = _tree_bytes(m_b.hfield_data) / B
    per["model_other_batched"] = sum(_tree_bytes(getattr(m_b, n)) for n in batched if n != "hfield_data") / B
    d = es0.data
    impl = getattr(d, "_impl", None)
    cons = [f.name for f in dataclasses.fields(impl) if f.name.startswith("efc_") or f.name == "contact"] if impl else []
    per["mjx_data_contacts_constraints"] = sum(_tree_bytes(getattr(impl, n)) for n in cons) / B
    per["mjx_data_other"] = _tree_bytes(d) / B - per["mjx_data_contacts_constraints"]
    per["env_state_other"] = (_tree_bytes(es0) - _tree_bytes(d)) / B
    per["controller_intent_window"] = _tree_bytes(getattr(cs0, "xbuf", ())) / B
    per["controller_other"] = _tree_bytes(cs0) / B - per["controller_intent_window"]
    for name, exe in executables.items():
        try:
            per[f"xla_temp_{name}"] = exe.memory_analysis().temp_size_in_bytes / B
        except Exception as e:  # noqa: BLE001 - not every backend reports it
            per[f"xla_temp_{name}"] = None
            per.setdefault("errors", []).append(f"{name}: {e!r}")
    return {k: (round(v) if isinstance(v, float) else v) for k, v in per.items()}


_TC = TerrainConfig()


def _scene(env, B: int, mesh=None):
    """The benchmark's scene at B envs: forward-course trials (8 operators, 64 distinct courses) and
    their jitted reset; batch arrays sharded over `mesh` when one is given. -> (model, its vmap axes,
    the reset state)."""
    from uasc_jax import sharding as shd
    from uasc_jax.evaluation import scenarios as sc

    ts = sc.trial_set(["forward"], B, range(8), seed=0)
    m_b, axes = sc.course_model(env, ts, distinct=64)
    inputs = sc.trial_inputs(ts)
    if mesh is not None:
        m_b, inputs = shd.shard_batch(m_b, mesh, axes), shd.shard_batch(inputs, mesh, 0)
    reset = jax.jit(jax.vmap(lambda m, k, a, o, s_: env.reset(m, k, a, o, schedule=s_, yaw0=0.0),
                             in_axes=(axes, 0, 0, 0, 0)))
    return m_b, axes, reset(m_b, *inputs)


def _bare_fn(axes, n_phys: int):
    """Bare MJX: n_phys physics steps at zero actuation from each env's reset data -> qpos."""
    from mujoco import mjx

    def bare_one(m, d):
        def f(d, _):
            return mjx.step(m, d), None

        return jax.lax.scan(f, d.replace(ctrl=jnp.zeros_like(d.ctrl)), None, n_phys)[0].qpos

    return jax.jit(jax.vmap(bare_one, in_axes=(axes, 0)))


def _loco_fn(env, ctrl, params, axes):
    """The locomotion layer alone under a fixed 0.4 m/s forward command over the horizon -> (qpos, the
    gait phase)."""
    from uasc_jax.rollout import init_controller, rollout

    def loco_one(m, es):
        cs = ctrl.command(init_controller(env, ctrl, params, m, es), jnp.array([0.4, 0.0, 0.0]))
        es, cs, _ = rollout(env, ctrl, params, m, es, env.cfg.n_map_ticks, cs)
        return es.data.qpos, cs.phase

    return jax.jit(jax.vmap(loco_one, in_axes=(axes, 0)))


def _shared_fn(env, shared, axes):
    """The shared controller's closed loop over the horizon; the parameters are an argument (Ours and
    FOG share one compile) -> (qpos, the last command)."""
    from uasc_jax.rollout import rollout

    def shared_one(p, m, es):
        es, cs, _ = rollout(env, shared, p, m, es, env.cfg.n_map_ticks)
        return es.data.qpos, cs.u_prev

    return jax.jit(jax.vmap(shared_one, in_axes=(None, axes, 0)))


def bench(sizes, seconds: float, cpu_steps: int, tc: TerrainConfig = _TC, bare_only: bool = False,
          profile_dir: str | None = None, terrain_set: tuple[str, ...] = (), fast_compile: bool = False,
          on_size=None, profile_envs: int | None = None) -> dict:
    """Times bare MJX and the closed loop on the scene of `tc`; `terrain_set` is recorded as given.
    fast_compile (`--quick`, the tests): compiled with `cache.FAST_COMPILE` (the numbers then time
    unoptimised code: a check that everything runs, not a throughput). profile_dir: one traced call of
    each loop at profile_envs (default the largest size). on_size(res): called with the
    results so far after each batch size (main writes them, so a run cut off keeps its finished sizes)."""
    from mujoco import mjx

    from uasc_jax.control import shared as sh
    from uasc_jax.control.locomotion import LocomotionController, loco_params
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models.checkpoint import load_default

    env = sc.course_env(seconds, terrain=tc)
    cfg = env.cfg
    ctrl = LocomotionController(env)
    shared = sh.SharedController(env)
    model = load_default("full")
    loops = ("Locomotion", "Ours", "FOG")
    n_phys = cfg.n_map_ticks * cfg.rates.physics_per_map
    res = {"device": str(jax.devices()[0].device_kind), "bare": {}, "closed_loop": {k: {} for k in loops},
           "ratio": {k: {} for k in loops}, "scene": "forward course (asphalt, rough/blocks + slick patches, obstacles)",
           "physics_steps_per_env": n_phys, "solver_iterations": tc.solver_iterations,
           "ls_iterations": tc.ls_iterations, "max_contact_points": tc.max_contact_points,
           "cone": tc.cone, "implicit_damping": tc.implicit_damping, "terrain_set": list(terrain_set),
           "contacts": int(mjx.make_data(env.mx)._impl.ncon), "fast_compile": fast_compile}
    params = loco_params()
    p_ours, p_fog = sh.shared_params("Ours", model), sh.shared_params("FOG", model)
    for B in sizes:
        m_b, axes, es0 = _scene(env, B)
        bare = _bare_fn(axes, n_phys)
        loop = _loco_fn(env, ctrl, params, axes)
        shared_loop = _shared_fn(env, shared, axes)
        comp = {}  # ahead of time: the executables' compile seconds and memory analysis
        bare, comp["bare"] = _compile(bare, (m_b, es0.data), fast_compile)
        loop, comp["Locomotion"] = _compile(loop, (m_b, es0), fast_compile)
        shared_loop, comp["Ours"] = _compile(shared_loop, (p_ours, m_b, es0), fast_compile)  # FOG's too (an argument)
        res.setdefault("compile_s", {})[str(B)] = {k: round(v, 2) for k, v in comp.items()}
        runs = {"Locomotion": (loop, (m_b, es0)),
                "Ours": (shared_loop, (p_ours, m_b, es0)),
                "FOG": (shared_loop, (p_fog, m_b, es0))}
        tb = _time(bare, m_b, es0.data)
        res["bare"][str(B)] = B * n_phys / tb
        line = f"  B={B}: bare {B * n_phys / tb:,.0f} steps/s"
        if not bare_only:
            for k in loops:
                fn, fn_args = runs[k]
                tl = _time(fn, *fn_args)
                res["closed_loop"][k][str(B)] = B * n_phys / tl
                res["ratio"][k][str(B)] = tb / tl
                line += f", {k} {B * n_phys / tl:,.0f} ({tb / tl:.2f})"
        print(line, file=sys.stderr)
        if on_size is not None:
            on_size(res)
        Bmax = B
        if profile_dir is not None and B == (profile_envs or max(sizes)):  # one traced call of each
            res["profile"] = {"envs": B, "bare": _traced(bare, (m_b, es0.data), f"{profile_dir}/bare", n_phys)}
            if not bare_only:
                for k in loops:
                    res["profile"][k] = _traced(runs[k][0], runs[k][1], f"{profile_dir}/{k}", n_phys)
        state_bytes = _tree_bytes(es0) + sum(_tree_bytes(getattr(m_b, f)) for f in ("hfield_data", "geom_friction", "geom_pos"))
        if B == max(sizes):
            from uasc_jax.rollout import init_controller

            cs0 = jax.jit(jax.vmap(lambda m, e: init_controller(env, shared, p_ours, m, e), in_axes=(axes, 0)))(m_b, es0)
            res["mem_breakdown_per_env_bytes"] = {"envs": B, **memory_breakdown(
                m_b, axes, es0, cs0, {"bare": bare, "Locomotion": loop, "Ours": shared_loop}, B)}
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    res["mem_per_env_bytes"] = int(peak / Bmax) if peak else int(state_bytes / Bmax)
    res["mem_per_env_source"] = "device peak_bytes_in_use / envs" if peak else "state + batched model bytes / envs"
    # MuJoCo C on all CPU threads
    import mujoco
    from mujoco import rollout as mj_rollout

    m = env.mj_model
    from uasc_jax.envs import terrain as terr

    tb_ = terr.make_course_batch(["rough"], [(1.0, 0.0)], [sc.ROBOT_HALF_WIDTH_M], cfg.terrain, [0])
    m.hfield_data[:] = terr.hfield_data(tb_.heights[0], tb_.friction[0], cfg.terrain)
    if len(env.ids.obstacle_geoms):
        m.geom_pos[env.ids.obstacle_geoms] = tb_.obstacle_pos[0]
    threads = os.cpu_count() or 1
    nb = max(threads, 8)
    d = mujoco.MjData(m)
    d.qpos[:] = env.ids.home_qpos
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    st = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, st, spec)
    init = np.tile(st, (nb, 1))
    ctrl_c = np.zeros((nb, cpu_steps, m.nu))
    datas = [mujoco.MjData(m) for _ in range(threads)]
    mj_rollout.rollout(m, datas, init, ctrl_c[:, :10], nstep=10)
    t0 = time.perf_counter()
    mj_rollout.rollout(m, datas, init, ctrl_c, nstep=cpu_steps)
    dt = time.perf_counter() - t0
    res["cpu_mujoco_steps_per_s"] = nb * cpu_steps / dt
    res["cpu_threads"] = threads
    return res


def time_scaling(build, loops, per_device: int, steps_per_env: int, devices=None) -> dict:
    """Scaling over devices, in one run: for the first device alone and then all of `devices` (default:
    every device), `build(n_envs, mesh)` -> {loop: (jitted fn, args placed on the mesh)} at per_device
    envs per device; each loop's steps/s = n_envs x steps_per_env / its best time, and its efficiency =
    steps/s on N devices / (N x steps/s on one). On a single device the two runs are the same run: it is
    built and timed once (`all_devices` is `one_device`, efficiency 1), not compiled twice."""
    from uasc_jax import sharding as shd

    devs = list(jax.devices() if devices is None else devices)
    n_dev = len(devs)
    out = {"n_devices": n_dev, "devices": [str(d) for d in devs], "per_device_envs": per_device,
           "physics_steps_per_env": steps_per_env, "one_device": {}, "all_devices": {}, "efficiency": {}}
    runs = (("one_device", devs[:1]),) if n_dev == 1 else (("one_device", devs[:1]), ("all_devices", devs))
    for label, mesh_devs in runs:
        B = per_device * len(mesh_devs)
        fns = build(B, shd.env_mesh(mesh_devs))
        for k in loops:
            fn, fn_args = fns[k]
            out[label][k] = B * steps_per_env / _time(fn, *fn_args)
        print(f"  scaling {label} ({len(mesh_devs)} device(s), {B} envs): "
              + ", ".join(f"{k} {out[label][k]:,.0f} steps/s" for k in loops), file=sys.stderr)
    if n_dev == 1:
        out["all_devices"] = dict(out["one_device"])
    for k in loops:
        out["efficiency"][k] = out["all_devices"][k] / (n_dev * out["one_device"][k])
    return out


def scaling(per_device: int, seconds: float, tc: TerrainConfig = _TC, loops=("bare", "Ours"), devices=None) -> dict:
    """`time_scaling` of bare MJX and the closed loop of Ours on the evaluation's scene (the physics
    part's): per_device environments on one device, len(devices) x per_device sharded over `devices`
    (`uasc_jax.sharding`: the evaluation's own path)."""
    from uasc_jax import sharding as shd
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models.checkpoint import load_default

    bad = sorted(set(loops) - {"bare", "Ours"})
    if bad:
        raise ValueError(f"scaling loops {bad} not allowed: expected 'bare' and/or 'Ours'")
    env = sc.course_env(seconds, terrain=tc)
    shared = sh.SharedController(env)
    p_ours = sh.shared_params("Ours", load_default("full"))
    n_phys = env.cfg.n_map_ticks * env.cfg.rates.physics_per_map

    def build(B, mesh):
        m_s, axes, es0 = _scene(env, B, mesh)
        return {"bare": (_bare_fn(axes, n_phys), (m_s, es0.data)),
                "Ours": (_shared_fn(env, shared, axes), (shd.shard_batch(p_ours, mesh, None), m_s, es0))}

    return time_scaling(build, loops, per_device, n_phys, devices)


COMPILE_STAGES = {  # JAX's own compile-time events (jax.monitoring) -> CompileLog's stage names
    "/jax/core/compile/jaxpr_trace_duration": "trace",  # Python tracing to a jaxpr
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",  # jaxpr to StableHLO
    "/jax/core/compile/backend_compile_duration": "xla",  # XLA's compile, or the persistent cache's load
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load",  # the load alone (within "xla")
}


class CompileLog:
    """While active (a `with` block), the seconds of every compile stage of every function JAX compiles, from
    JAX's own monitoring events (COMPILE_STAGES): where a cold start's compile phase goes. Stages of different
    functions may overlap in time (`protocol.compile_chunk_fns` compiles the init in a thread while the
    chunk is traced), so the sums can exceed the phase's wall."""

    _active: list = []
    _registered = False  # JAX's listeners cannot be removed: one, registered at the first use

    @staticmethod
    def _listen(event: str, duration: float, **kw) -> None:
        if event in COMPILE_STAGES and CompileLog._active:
            fun = re.sub(r"^jit\((.*)\)$", r"\1", str(kw.get("fun_name", "?")))  # the trace's name
            for log in CompileLog._active:
                log.events.append((COMPILE_STAGES[event], fun, float(duration)))

    def __enter__(self):
        if not CompileLog._registered:
            jax.monitoring.register_event_duration_secs_listener(CompileLog._listen)
            CompileLog._registered = True
        self.events = []
        CompileLog._active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        CompileLog._active.remove(self)

    def summary(self, top: int = 8) -> dict:
        """{"stage_s": {stage: seconds summed over functions}, "functions": the top functions by trace + lower
        + xla, each {"fun": name, stage: seconds}}."""
        stages = dict.fromkeys(COMPILE_STAGES.values(), 0.0)
        funs: dict = {}
        for stage, fun, d in self.events:
            stages[stage] += d
            funs.setdefault(fun, {}).setdefault(stage, 0.0)
            funs[fun][stage] += d
        tot = {f: sum(v for k, v in st.items() if k != "cache_load") for f, st in funs.items()}
        best = sorted(funs, key=lambda f: -tot[f])[:top]
        return {"stage_s": {k: round(v, 3) for k, v in stages.items()},
                "functions": [{"fun": f, **{k: round(v, 3) for k, v in funs[f].items()}} for f in best]}


class ChunkTimer:
    """A `run_configs` progress callback: the wall time of every chunk after the first (from the end of one
    callback to the start of the next: the chunk's dispatch, its run and its records' copy to the host; the
    callback's own profiler start and stop are not in it), and with profile_dir a jax.profiler trace of
    exactly one of them (the second chunk: started after the first one's callback, stopped at the second's)."""

    def __init__(self, profile_dir: str | None = None):
        self.profile_dir, self.arrived, self.left, self.tracing = profile_dir, [], [], False

    def __call__(self, done: int, total: int, label: str) -> None:
        self.arrived.append(time.perf_counter())
        if self.profile_dir is not None:
            if done == 1 and total >= 2:
                jax.profiler.start_trace(self.profile_dir)
                self.tracing = True
            elif self.tracing:
                jax.profiler.stop_trace()
                self.tracing = False
        self.left.append(time.perf_counter())

    @property
    def chunk_walls_s(self) -> list[float]:
        return [round(b - a, 4) for a, b in zip(self.left, self.arrived[1:])]


def _table2_child(trials: int, cache_dir: str, runs: int, profile_dir: str | None = None,
                  grouped: bool = True) -> dict:
    """In this (fresh) process: the Table II protocol `runs` times on the compilation cache cache_dir.
    profile_dir: one more call after them (not in walls_s), its second chunk traced (`ChunkTimer`):
    `chunk_profile` (device time and kernels per physics step of the protocol's own chunk, against its wall
    time per physics step)."""
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    enable_compilation_cache(cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    walls, phases, chunk_walls, compile_stages = [], [], [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        timer = ChunkTimer()
        with CompileLog() as clog:
            res = protocol.run_configs(list(sh.METHODS), list(sc.SCENARIOS), trials, "heldout", seed=0,
                                       progress=timer, grouped=grouped)
        compile_stages.append(clog.summary())
        t_m = time.perf_counter()
        succ = {k: float(np.mean(mt.evaluate_trials(r.rec, r.crec, r.trials.directions, r.time_limits)["r_succ"]))
                for k, r in res.items()}
        walls.append(time.perf_counter() - t0)
        ph = next(iter(res.values())).phase_s
        phases.append({**{k: round(v, 2) for k, v in ph.items()}, "metrics": round(time.perf_counter() - t_m, 2)})
        chunk_walls.append(timer.chunk_walls_s)
    from uasc_jax.cli import commit, matmul_precision

    out = {"walls_s": walls, "r_succ": succ, "trials_per_method": len(next(iter(res.values())).trials),
           "phase_s": phases, "chunk_walls_s": chunk_walls, "compile_stages": compile_stages, "grouped": grouped,
           "device": str(jax.devices()[0].device_kind), "matmul_precision": matmul_precision(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "commit": commit()}
    if profile_dir is not None:
        out["chunk_profile"] = _profile_protocol_chunk(trials, profile_dir, chunk_walls[-1], grouped)
    return out


def _profile_protocol_chunk(trials: int, profile_dir: str, unprofiled_walls: list[float], grouped: bool = True) -> dict:
    """`_table2_child`'s profiled call: the protocol over two chunks (the compiled chunk of the timed runs,
    from `protocol.compiled_chunk_fns`' memo), its second chunk traced. `wall_us_per_step` is the median of
    the last timed run's chunks (the profiler slows the traced one: `profiled_chunk_wall_s`);
    `device_busy_share` = device time / that wall, where the trace has a device plane (a GPU: kernels on
    streams do not overlap; the CPU's host events nest, so it is left out there)."""
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc

    timer = ChunkTimer(profile_dir)
    try:
        res = protocol.run_configs(list(sh.METHODS), list(sc.SCENARIOS), trials, "heldout", seed=0,
                                   horizon_s=2 * protocol.CHUNK_S, progress=timer, grouped=grouped)
    finally:
        if timer.tracing:
            jax.profiler.stop_trace()
    env = sc.course_env(protocol.CHUNK_S)
    steps = int(round(protocol.CHUNK_S / env.cfg.rates.dt))  # physics steps per chunk
    prof = profile_summary(profile_dir, steps)
    wall = float(np.median(unprofiled_walls)) if unprofiled_walls else float("nan")
    prof.update({"physics_steps_per_chunk": steps, "chunk_wall_s": wall, "wall_us_per_step": wall / steps * 1e6,
                 "profiled_chunk_wall_s": timer.chunk_walls_s[0],
                 "compile_s": round(next(iter(res.values())).phase_s["compile"], 2)})
    if str(prof.get("plane", "")).startswith("/device:"):
        prof["device_busy_share"] = prof["device_us_per_step"] / prof["wall_us_per_step"]
    return prof


def table2_wall(trials: int, timeout_s: float = 3000.0) -> dict:
    """`table2_wall_s` {cold, warm, cached} of the Table II protocol (see the module docstring)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="uasc_cache_") as cache_dir:
        child = ["-m", "eval.benchmark", "--table2-child", str(trials), "--cache-dir", cache_dir, "--runs"]
        a, wall_a, err = run_child(child + ["2"], timeout_s)
        if a is None:
            return {"error": f"cold/warm child failed: {err}"}
        b, wall_b, err = run_child(child + ["1"], timeout_s)
    out = {"cold": a["walls_s"][0], "warm": a["walls_s"][1], "cached": None if b is None else b["walls_s"][0],
           "process_wall_s": {"cold_and_warm": wall_a, "cached": wall_b}, "trials_per_method": a["trials_per_method"],
           "r_succ": a["r_succ"], "phase_s": {"cold": a["phase_s"][0], "warm": a["phase_s"][1],
                                               "cached": None if b is None else b["phase_s"][0]},
           "compile_stages": {"cold": a["compile_stages"][0], "cached": None if b is None else b["compile_stages"][0]}}
    if b is None:
        out["error"] = f"cached child failed: {err}"
    return out


def intent_train_wall(timeout_s: float = 3000.0) -> dict:
    """Wall time of `python -m train.train_intent --out TMP` (the walker data + the default training recipe)."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="uasc_intent_") as d:
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "train.train_intent", "--out", d], capture_output=True, text=True,
                           timeout=timeout_s)
        wall = time.perf_counter() - t0
    if p.returncode != 0:
        return {"intent_train_s": None, "intent_train_error": p.stderr[-2000:]}
    return {"intent_train_s": wall, "intent_train_command": "python -m train.train_intent --out TMP"}


PARTS = ("physics", "table2", "intent", "scaling")
DEFAULT_PARTS = ("physics", "table2", "intent")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.benchmark", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--out", default="out/benchmark", help="output directory (default: %(default)s)")
    ap.add_argument("--quick", action="store_true",
                    help="8 envs x 0.1 s on the CPU, compiled without XLA's backend optimisation (for tests: "
                         "a check that everything runs, not a throughput)")
    ap.add_argument("--sizes", default="1024,4096,16384", help="comma-separated batch sizes")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per timing")
    ap.add_argument("--solver-iterations", type=int, default=_TC.solver_iterations,
                    help=f"Newton iterations of the scene (default {_TC.solver_iterations}; 1 is what gradients need)")
    ap.add_argument("--ls-iterations", type=int, default=_TC.ls_iterations,
                    help=f"line-search iterations (default {_TC.ls_iterations})")
    ap.add_argument("--max-contacts", type=int, default=_TC.max_contact_points,
                    help=f"MJX max_contact_points of the scene (default {_TC.max_contact_points}; -1: every "
                         "contact the colliders emit)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TerrainConfig field of the scene, e.g. --set cone=elliptic or "
                         "--set implicit_damping=false (repeatable)")
    ap.add_argument("--bare-only", action="store_true", help="time bare physics only (attribution runs)")
    ap.add_argument("--profile", action="store_true",
                    help="trace one call of each at the largest size (jax.profiler, DIR/trace) and summarise "
                         "device time per physics step and the top ops into benchmark.json")
    ap.add_argument("--profile-envs", type=int, default=None,
                    help="the batch size of --profile's traced calls (one of --sizes; default the largest)")
    ap.add_argument("--parts", default=None,
                    help=f"comma-separated parts of {list(PARTS)} (default: {','.join(DEFAULT_PARTS)}; --quick: physics)")
    ap.add_argument("--scaling-envs", type=int, default=16384,
                    help="environments per device of the scaling part (default 16384; --quick 8)")
    ap.add_argument("--scaling-loops", default="bare,Ours",
                    help="what the scaling part times: bare and/or Ours (default: both)")
    ap.add_argument("--table2-trials", type=int, default=30,
                    help="trials per scenario of the timed Table II protocol (default 30: 150 per method)")
    ap.add_argument("--table2-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--runs", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--profile-chunk", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--table2-ungrouped", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.table2_child is not None:  # the timed child process of the table2 part
        print(json.dumps(_table2_child(args.table2_child, args.cache_dir, args.runs, args.profile_chunk,
                                       grouped=not args.table2_ungrouped)))
        return 0
    parts = ["physics"] if args.quick and args.parts is None else (args.parts or ",".join(DEFAULT_PARTS)).split(",")
    bad = [x for x in parts if x not in PARTS]
    if bad or not parts:
        ap.error(f"--parts {bad or parts} not allowed: expected names from {list(PARTS)}")
    if args.scaling_envs <= 0:
        ap.error(f"--scaling-envs must be positive, got {args.scaling_envs}")
    scaling_loops = tuple(x for x in args.scaling_loops.split(",") if x)
    if not scaling_loops or set(scaling_loops) - {"bare", "Ours"}:
        ap.error(f"--scaling-loops {args.scaling_loops!r}: expected bare and/or Ours")
    if args.table2_trials <= 0:
        ap.error(f"--table2-trials must be positive, got {args.table2_trials}")
    enable_compilation_cache()
    sizes = [8] if args.quick else [int(s) for s in args.sizes.split(",")]
    seconds = 0.1 if args.quick else args.seconds
    if any(s <= 0 for s in sizes):
        ap.error(f"--sizes must be positive integers, got {args.sizes!r}")
    if args.profile_envs is not None and args.profile_envs not in sizes:
        ap.error(f"--profile-envs {args.profile_envs} is not one of --sizes {sizes}")
    if args.solver_iterations < 1:
        ap.error(f"--solver-iterations must be >= 1, got {args.solver_iterations}")
    if args.ls_iterations < 1 or args.max_contacts == 0 or args.max_contacts < -1:
        ap.error("--ls-iterations must be >= 1 and --max-contacts -1 or >= 1")
    try:
        tc = override(TerrainConfig(solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
                                    max_contact_points=args.max_contacts), args.set)
    except ConfigError as e:
        ap.error(f"--set: {e}")
    out = Path(args.out)
    prev = out / "benchmark.json"
    res = json.loads(prev.read_text()) if prev.exists() and set(parts) != set(DEFAULT_PARTS) else {}
    command = "python -m eval.benchmark " + " ".join(argv if argv is not None else sys.argv[1:])
    commands = res.get("commands", {})
    from uasc_jax.cli import commit, matmul_precision, meta, write_json

    finished: set[str] = set()

    def save(partial: dict | None = None, done: tuple[str, ...] = ()) -> None:
        """Writes benchmark.json: the finished parts, and while a part runs what it has measured so far
        (`partial` lists the parts not finished), so a run cut off by a time limit loses only its last step."""
        if partial is not None:
            res.update(partial)
        for part in done:
            commands[part] = command
        finished.update(done)
        res["device"] = str(jax.devices()[0].device_kind)
        res["matmul_precision"] = matmul_precision()
        res["commands"] = commands
        res["date"] = datetime.date.today().isoformat()
        res["command"] = command
        res["commit"] = commit()
        res["meta"] = meta(["eval.benchmark"] + list(argv if argv is not None else sys.argv[1:]))
        res["unfinished_parts"] = [p_ for p_ in parts if p_ not in finished]
        if not res["unfinished_parts"]:
            del res["unfinished_parts"]
        out.mkdir(parents=True, exist_ok=True)
        write_json(str(out / "benchmark.json"), res)

    if "physics" in parts:
        save(bench(sizes, seconds, cpu_steps=100 if args.quick else 2000, tc=tc, bare_only=args.bare_only,
                   profile_dir=str(Path(args.out) / "trace") if args.profile else None,
                   terrain_set=tuple(args.set), fast_compile=args.quick, on_size=save,
                   profile_envs=args.profile_envs), done=("physics",))
    if "scaling" in parts:
        n_dev = len(jax.devices())
        per = 8 if args.quick else args.scaling_envs
        print(f"scaling: {', '.join(scaling_loops)} at {per} envs per device, 1 and {n_dev} devices ...",
              file=sys.stderr, flush=True)
        sc_res = scaling(per, seconds, tc=tc, loops=scaling_loops)
        save({"scaling": sc_res, "efficiency": sc_res["efficiency"]}, done=("scaling",))
    if "table2" in parts:
        print(f"table2: the Table II protocol ({args.table2_trials} trials per scenario x 5 methods) cold, warm and "
              "cached, in child processes ...", file=sys.stderr, flush=True)
        save({"table2_wall_s": table2_wall(args.table2_trials)}, done=("table2",))
    if "intent" in parts:
        print("intent: python -m train.train_intent (data + default training) in a child process ...", file=sys.stderr,
              flush=True)
        save(intent_train_wall(), done=("intent",))
    if "bare" in res:
        print(f"device: {res['device']}, matmul precision {res['matmul_precision']}; scene contacts {res['contacts']}, solver iterations "
              f"{res['solver_iterations']}, line search {res['ls_iterations']}")
        loops = list(res["closed_loop"])
        print(f"{'envs':>7s} {'bare steps/s':>14s}" + "".join(f" {k + ' steps/s':>20s} {'ratio':>6s}" for k in loops))
        for n in res["bare"]:
            row = f"{n:>7s} {res['bare'][n]:14,.0f}"
            for k in loops:
                row += f" {res['closed_loop'][k].get(n, float('nan')):20,.0f} {res['ratio'][k].get(n, float('nan')):6.2f}"
            print(row)
        print(f"MuJoCo C ({res['cpu_threads']} threads): {res['cpu_mujoco_steps_per_s']:,.0f} steps/s; "
              f"memory/env {res['mem_per_env_bytes']:,} bytes ({res['mem_per_env_source']})")
        mb = res.get("mem_breakdown_per_env_bytes", {})
        print("  of which (bytes/env): " + ", ".join(f"{k} {v:,}" for k, v in mb.items()
                                                    if k != "envs" and isinstance(v, int)))
        for n, c in res.get("compile_s", {}).items():
            print(f"  compile at {n} envs: " + ", ".join(f"{k} {v:.1f} s" for k, v in c.items()))
        for part, pr in res.get("profile", {}).items():
            if isinstance(pr, dict) and "top" in pr:
                print(f"profile {part} ({res['profile']['envs']} envs, {pr['plane']}): {pr['device_us_per_step']:.1f} us "
                      f"device time and {pr['kernels_per_step']:.0f} kernels per physics step "
                      f"(mean {pr['mean_kernel_us']:.1f} us); top: "
                      + ", ".join(f"{t['op']} {100 * t['share']:.0f}%" for t in pr["top"][:5]))
            elif isinstance(pr, dict):
                print(f"profile {part}: {pr.get('error')}")
    sc_ = res.get("scaling")
    if isinstance(sc_, dict) and "efficiency" in sc_:
        print(f"scaling over {sc_['n_devices']} devices at {sc_['per_device_envs']} envs each: "
              + ", ".join(f"{k} {sc_['one_device'][k]:,.0f} -> {sc_['all_devices'][k]:,.0f} steps/s, efficiency "
                          f"{100 * e:.1f} %" for k, e in sc_["efficiency"].items()))
    t2 = res.get("table2_wall_s")
    if isinstance(t2, dict) and "cold" in t2:
        print(f"Table II protocol ({t2['trials_per_method']} trials per method, 5 methods): cold {t2['cold']:.1f} s, "
              f"warm {t2['warm']:.1f} s, cached {t2['cached'] if t2['cached'] is None else round(t2['cached'], 1)} s")
    elif t2 is not None:
        print(f"Table II protocol: {t2.get('error')}")
    if "intent_train_s" in res:
        print(f"intent data + default training: {res['intent_train_s']} s")
    print(f"wrote {out / 'benchmark.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
