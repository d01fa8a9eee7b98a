"""Throughput: bare MJX physics vs the closed loops on the evaluation's own scene (the forward course:
asphalt, a rough/block section with slick patches, obstacles; foot contacts) and batch, in one run:
`Locomotion` (operator + sensing + gait + footholds + WBC under a fixed command) and the shared
controller of `Ours` and of `FOG` (+ the intent ensemble, u_r*, the authority law). Plus MuJoCo C
(`mujoco.rollout`, all CPU threads). Writes DIR/benchmark.json (`closed_loop` and `ratio` as
{method: {"<envs>": value}}) and prints a table."""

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


_TC = TerrainConfig()


def bench(sizes, seconds: float, cpu_steps: int, tc: TerrainConfig = _TC, bare_only: bool = False,
          profile_dir: str | None = None, terrain_set: tuple[str, ...] = ()) -> dict:
    """Times bare MJX and the closed loop on the scene of `tc`; `terrain_set` is recorded as given."""
    from mujoco import mjx

    from uasc_jax.control import shared as sh
    from uasc_jax.control.locomotion import LocomotionController, loco_params
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.models.checkpoint import load_default
    from uasc_jax.rollout import init_controller, rollout

    env = sc.course_env(seconds, terrain=tc)
    cfg = env.cfg
    ctrl = LocomotionController(env)
    shared = sh.SharedController(env)
    model = load_default("full")
    loops = ("Locomotion", "Ours", "FOG")
    n_phys = cfg.n_map_ticks * cfg.rates.control_per_map * cfg.rates.sensor_per_control * cfg.rates.physics_per_sensor
    res = {"device": str(jax.devices()[0].device_kind), "bare": {}, "closed_loop": {k: {} for k in loops},
           "ratio": {k: {} for k in loops}, "scene": "forward course (asphalt, rough/blocks + slick patches, obstacles)",
           "physics_steps_per_env": n_phys, "solver_iterations": tc.solver_iterations,
           "ls_iterations": tc.ls_iterations, "max_contact_points": tc.max_contact_points,
           "cone": tc.cone, "implicit_damping": tc.implicit_damping, "terrain_set": list(terrain_set),
           "contacts": int(mjx.make_data(env.mx)._impl.ncon)}
    params = loco_params()
    for B in sizes:
        ts = sc.trial_set(["forward"], B, range(8), seed=0)
        m_b, axes = sc.course_model(env, ts, distinct=64)
        keys, man, ops, sch = sc.trial_inputs(ts)
        es0 = jax.jit(jax.vmap(lambda m, k, a, o, s: env.reset(m, k, a, o, schedule=s, yaw0=0.0),
                               in_axes=(axes, 0, 0, 0, 0)))(m_b, keys, man, ops, sch)
        d0 = es0.data
        tau = jnp.zeros((B, 12))

        def bare_one(m, d, u):
            def f(d, _):
                return mjx.step(m, d.replace(ctrl=u)), None

            return jax.lax.scan(f, d, None, n_phys)[0]

        bare = jax.jit(jax.vmap(bare_one, in_axes=(axes, 0, 0)), donate_argnums=())

        def loop_one(m, es):
            cs = ctrl.command(init_controller(env, ctrl, params, m, es), jnp.array([0.4, 0.0, 0.0]))
            es, cs, _ = rollout(env, ctrl, params, m, es, cfg.n_map_ticks, cs)
            return es.data.qpos, cs.phase

        def shared_one(p, m, es):  # the parameters are an argument: Ours and FOG share one compile
            es, cs, _ = rollout(env, shared, p, m, es, cfg.n_map_ticks)
            return es.data.qpos, cs.u_prev

        loop = jax.jit(jax.vmap(loop_one, in_axes=(axes, 0)))
        shared_loop = jax.jit(jax.vmap(shared_one, in_axes=(None, axes, 0)))
        runs = {"Locomotion": (loop, (m_b, es0)),
                "Ours": (shared_loop, (sh.shared_params("Ours", model), m_b, es0)),
                "FOG": (shared_loop, (sh.shared_params("FOG", model), m_b, es0))}
        tb = _time(bare, m_b, d0, tau)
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
        Bmax = B
        if profile_dir is not None and B == max(sizes):  # one traced call of each at the largest batch
            res["profile"] = {"envs": B, "bare": _traced(bare, (m_b, d0, tau), f"{profile_dir}/bare", n_phys)}
            if not bare_only:
                for k in loops:
                    res["profile"][k] = _traced(runs[k][0], runs[k][1], f"{profile_dir}/{k}", n_phys)
        state_bytes = _tree_bytes(es0) + sum(_tree_bytes(getattr(m_b, f)) for f in ("hfield_data", "geom_friction", "geom_pos"))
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="out/benchmark", help="output directory (default: %(default)s)")
    ap.add_argument("--quick", action="store_true", help="small sizes on the CPU (for tests)")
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
    args = ap.parse_args(argv)
    enable_compilation_cache()
    sizes = [8] if args.quick else [int(s) for s in args.sizes.split(",")]
    seconds = 0.1 if args.quick else args.seconds
    if any(s <= 0 for s in sizes):
        ap.error(f"--sizes must be positive integers, got {args.sizes!r}")
    if args.solver_iterations < 1:
        ap.error(f"--solver-iterations must be >= 1, got {args.solver_iterations}")
    if args.ls_iterations < 1 or args.max_contacts == 0 or args.max_contacts < -1:
        ap.error("--ls-iterations must be >= 1 and --max-contacts -1 or >= 1")
    try:
        tc = override(TerrainConfig(solver_iterations=args.solver_iterations, ls_iterations=args.ls_iterations,
                                    max_contact_points=args.max_contacts), args.set)
    except ConfigError as e:
        ap.error(f"--set: {e}")
    res = bench(sizes, seconds, cpu_steps=100 if args.quick else 2000, tc=tc, bare_only=args.bare_only,
                profile_dir=str(Path(args.out) / "trace") if args.profile else None, terrain_set=tuple(args.set))
    res["date"] = datetime.date.today().isoformat()
    res["command"] = "python -m eval.benchmark " + " ".join(argv if argv is not None else sys.argv[1:])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "benchmark.json").write_text(json.dumps(res, indent=2))
    print(f"device: {res['device']}; scene contacts {res['contacts']}, solver iterations "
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
    for part, pr in res.get("profile", {}).items():
        if isinstance(pr, dict) and "top" in pr:
            print(f"profile {part} ({res['profile']['envs']} envs, {pr['plane']}): {pr['device_us_per_step']:.1f} us "
                  f"device time and {pr['kernels_per_step']:.0f} kernels per physics step "
                  f"(mean {pr['mean_kernel_us']:.1f} us); top: "
                  + ", ".join(f"{t['op']} {100 * t['share']:.0f}%" for t in pr["top"][:5]))
        elif isinstance(pr, dict):
            print(f"profile {part}: {pr.get('error')}")
    print(f"wrote {out / 'benchmark.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
