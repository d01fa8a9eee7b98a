"""Push recovery of the locomotion layer: falls under scripted handle pulls, by force x direction x
terrain x foothold mode, and a sustained pull at the critical force.

    python -m eval.push_recovery --out DIR [--envs 64] [--forces 25,35,50,70]
                                 [--directions lateral,forward,backward] [--terrains asphalt,rough]
                                 [--sustained-envs 256]

Every cell runs `--envs` environments for 6 s under the commands of `eval.locomotion` (random
velocities on asphalt, |v| <= 0.5 m/s on rough ground) with a 0.5 s pull at the handle's grip from 2 s;
one compile per terrain set and foothold mode covers all forces and directions (the pull is a state of
each environment). Then the sustained test: a 2 s lateral pull of 38 N (f_crit of Table I) from 2 s,
8 s in all, on asphalt, over `--sustained-envs` environments (256 by default: its falls are rare, about
one in a hundred, and 64 envs do not tell 0 from 1 %). Writes DIR/push_recovery.json
(`falls`[force][direction][terrain][mode] as counts of `envs`, `fall_rate`, `torque_saturated` (envs whose demanded torque reached a limit, which is
then clipped), `joint_speed_exceeded` (envs whose joint speed passed the motors' no-load speed of
30.1 rad/s, which MuJoCo's motors do not limit), `max_joint_speed_ratio` (the largest |qdot| / that
speed per cell), `sustained`) and prints the table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from uasc_jax.cli import meta, run, write_json

PULL_ANGLES = {"lateral": np.pi / 2, "forward": 0.0, "backward": np.pi}
SECONDS = 6.0
SUSTAINED = {"force_n": 38.0, "pull_s": 2.0, "seconds": 8.0, "terrain": "asphalt", "direction": "lateral"}
MODES = (("terrain_aware", True), ("nominal", False))


def pull_table(forces, directions, terrains, envs: int, seed: int = 77, progress=None) -> dict:
    """{"falls": {force: {dir: {terrain: {mode: n}}}}, "torque_saturated", "joint_speed_exceeded": counts
    alike, "max_joint_speed_ratio": same layout} over `envs` each."""
    from uasc_jax import loco_eval as le
    from uasc_jax.control.locomotion import loco_params

    combos = [(f, d) for f in forces for d in directions]

    def cell():  # {force: {direction: {terrain: {}}}}, filled per mode below
        return {str(f): {d: {t: {} for t in terrains} for d in directions} for f in forces}

    falls, sat, fast, qdot_max = cell(), cell(), cell(), cell()
    for mode, aware in MODES:
        runner = le.make_runner(SECONDS, aware, pull_n=1.0, per_env_pull=True)
        for terrain in terrains:
            cmds = le.sample_commands(terrain, envs, np.random.default_rng(seed))
            cmds_b = np.tile(cmds, (len(combos), 1))
            keys = jnp.tile(jax.random.split(jax.random.PRNGKey(seed), envs), (len(combos), 1))
            pull = np.repeat([f for f, _ in combos], envs).astype(np.float32)
            angle = np.repeat([PULL_ANGLES[d] for _, d in combos], envs).astype(np.float32)
            m_b, _, _ = runner.env.batch_model([terrain] * len(cmds_b), seed=seed)
            out = runner.fn(m_b, keys, jnp.asarray(cmds_b), loco_params(), jnp.asarray(pull), jnp.asarray(angle))
            fallen = np.asarray(out["fallen"]).reshape(len(combos), envs)
            tau = np.asarray(out["max_tau"]).reshape(len(combos), envs)
            qdot = np.asarray(out["max_qdot"]).reshape(len(combos), envs)
            for i, (f, d) in enumerate(combos):
                falls[str(f)][d][terrain][mode] = int(fallen[i].sum())
                sat[str(f)][d][terrain][mode] = int((tau[i] >= 1.0).sum())
                fast[str(f)][d][terrain][mode] = int((qdot[i] > 1.0).sum())
                qdot_max[str(f)][d][terrain][mode] = float(qdot[i].max())
            if progress is not None:
                progress(f"{mode} {terrain}")
    return {"falls": falls, "torque_saturated": sat, "joint_speed_exceeded": fast, "max_joint_speed_ratio": qdot_max}


def sustained_pull(envs: int, seed: int = 77) -> dict:
    """The 2 s, 38 N lateral pull on asphalt: falls and how far the robot side-stepped with it (m)."""
    from uasc_jax import loco_eval as le
    from uasc_jax.control.locomotion import loco_params

    out = {}
    cmds = np.zeros((envs, 3), np.float32)  # standing: the side-step is the pull's alone
    keys = jax.random.split(jax.random.PRNGKey(seed), envs)
    for mode, aware in MODES:
        runner = le.make_runner(SUSTAINED["seconds"], aware, pull_n=SUSTAINED["force_n"], pull_s=SUSTAINED["pull_s"])
        m_b, _, _ = runner.env.batch_model([SUSTAINED["terrain"]] * envs, seed=seed)
        res = runner.fn(m_b, keys, jnp.asarray(cmds), loco_params())
        vel = np.asarray(res["vel"])  # [B, T, 3] heading frame, 50 Hz
        side = vel[:, :, 1].sum(1) / 50.0  # lateral travel (m)
        qdot = np.asarray(res["max_qdot"])
        out[mode] = {"falls": int(np.asarray(res["fallen"]).sum()), "envs": envs,
                     "lateral_travel_m_mean": float(side.mean()), "lateral_travel_m_min": float(side.min()),
                     "joint_speed_exceeded": int((qdot > 1.0).sum()), "max_joint_speed_ratio": float(qdot.max())}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m eval.push_recovery", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/push_recovery", help="output directory (default: %(default)s)")
    ap.add_argument("--envs", type=int, default=64, help="environments per cell (default: %(default)s)")
    ap.add_argument("--forces", default="25,35,50,70", help="pull forces in N (default: %(default)s)")
    ap.add_argument("--directions", default="lateral,forward,backward")
    ap.add_argument("--terrains", default="asphalt,rough")
    ap.add_argument("--seed", type=int, default=77)
    ap.add_argument("--no-sustained", action="store_true", help="skip the 2 s / 38 N sustained pull")
    ap.add_argument("--sustained-envs", type=int, default=256,
                    help="environments of the sustained pull (default: %(default)s)")
    args = ap.parse_args(argv)
    from uasc_jax.config import TERRAINS, check_names

    forces = [float(x) for x in args.forces.split(",") if x]
    dirs = [d for d in args.directions.split(",") if d]
    bad = [d for d in dirs if d not in PULL_ANGLES]
    if bad:
        raise ValueError(f"direction {bad} is not allowed: expected names from {list(PULL_ANGLES)}")
    if not forces or min(forces) <= 0:
        raise ValueError(f"--forces {args.forces!r}: expected positive newtons")
    if args.envs < 1 or args.sustained_envs < 1:
        raise ValueError(f"--envs {args.envs} / --sustained-envs {args.sustained_envs}: expected >= 1")
    terrains = check_names("terrain", [t for t in args.terrains.split(",") if t], TERRAINS)
    from uasc_jax import cache

    cache.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    tab = pull_table(forces, dirs, terrains, args.envs, args.seed,
                     progress=lambda s: print(f"  done {s} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True))
    tab["fall_rate"] = {f: {d: {t: {m: n / args.envs for m, n in v3.items()} for t, v3 in v2.items()}
                            for d, v2 in v1.items()} for f, v1 in tab["falls"].items()}
    if not args.no_sustained:
        tab["sustained"] = dict(SUSTAINED, **sustained_pull(args.sustained_envs, args.seed))
    tab.update(envs=args.envs, seconds=SECONDS, pull_s=0.5, pull_start_s=2.0,
               meta=meta(["eval.push_recovery"] + list(sys.argv[1:] if argv is None else argv), seed=args.seed,
                         wall_s=time.time() - t0))
    write_json(os.path.join(args.out, "push_recovery.json"), tab)
    print(f"falls of {args.envs} envs (0.5 s pull from 2 s, 6 s): terrain-aware / nominal footholds")
    print("force  " + "  ".join(f"{d + ' ' + t:>20s}" for d in dirs for t in terrains))
    for f in forces:
        row = [f"{tab['falls'][str(f)][d][t]['terrain_aware']:3d} / {tab['falls'][str(f)][d][t]['nominal']:3d}"
               for d in dirs for t in terrains]
        print(f"{f:5.0f}  " + "  ".join(f"{r:>20s}" for r in row))
    if "sustained" in tab:
        s = tab["sustained"]
        n = s["terrain_aware"]["envs"]
        print(f"sustained {s['force_n']:.0f} N lateral for {s['pull_s']:.0f} s: falls "
              f"{s['terrain_aware']['falls']}/{n} aware, {s['nominal']['falls']}/{n} nominal; "
              f"side-step {s['terrain_aware']['lateral_travel_m_mean']:.2f} / {s['nominal']['lateral_travel_m_mean']:.2f} m")
    return 0


if __name__ == "__main__":
    run(main, errors=(ValueError,))
