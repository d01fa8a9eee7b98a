"""Exports the shared controller to a versioned deployment artifact.

    python -m eval.export --out ARTIFACT [--checkpoint DIR] [--tuned DIR [--tuned-set gradient|es|random_search]]
                          [--method Ours]

ARTIFACT/ holds
  manifest.json  schema version, creation time, git commit, every controller parameter, the
                 normalisation statistics, the observation layout (every element of o_k: name, unit,
                 sensor, rate), the maneuver class order, the control rate, the runtime's `inputs`
                 (shape, unit, valid range) and `outputs`, and a SHA-256 of every other file
  params.npz     the intent ensemble's parameters, member{i}/<module>/<kernel|bias>
  intent.onnx    the ensemble as an ONNX graph (ONNX's GRU operator), the metadata embedded
Read it with `uasc_jax.deploy.SharedControlRuntime(ARTIFACT)` (NumPy only). The directory is written
next to ARTIFACT and renamed into place when complete.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import shutil
import sys

import numpy as np

from uasc_jax.cli import meta, run
from uasc_jax.config import MANEUVERS
from uasc_jax.control import authority as au
from uasc_jax.control import monitor as mon
from uasc_jax.control import shared as sh
from uasc_jax.control.guidance import COMMAND_LIMITS
from uasc_jax.deploy.runtime import SCHEMA_VERSION, sha256
from uasc_jax.envs.sensors import BRANCHES, OBS_DIM, OBS_LAYOUT
from uasc_jax.envs.terrain import OBS_CLEAR_MAX_M
from uasc_jax.models import checkpoint as ck
from uasc_jax.models.intent import ENCODER_UNITS, GRU_UNITS, WINDOW, variant_modalities
from uasc_jax.models.onnx_export import flat_member_params, intent_onnx
from uasc_jax.tuning import TUNERS, apply_tuned

CONTROL_HZ = 50
SENSOR_HZ = 100  # the F/T's sample rate (EnvConfig.rates.sensor_hz): the ft_dynamics EMA's sample period
def _f(x):
    a = np.asarray(x, np.float64)
    return float(a) if a.ndim == 0 else a.tolist()


def _group(struct_obj) -> dict:
    import dataclasses

    return {f.name: _f(getattr(struct_obj, f.name)) if f.name != "iterations" else int(getattr(struct_obj, f.name))
            for f in dataclasses.fields(struct_obj)}


def controller_parameters(p: sh.SharedParams) -> dict:
    """Every parameter the runtime uses, by the equations' groups."""
    human = _group(p.human)
    human["directions"] = [list(d) for d in au.MANEUVER_DIRECTIONS]
    human["direction_floor"] = au.DIRECTION_FLOOR
    return {
        "confidence": _group(p.conf),  # eq. (16): lambda_H, lambda_sigma
        "authority": _group(p.auth),  # eqs. (21)-(28): risk weights, bounds, beta, W_u, lambda_delta, thresholds
        "human_command": human,  # eq. (17)
        "robot_safe": _group(p.safe),  # eqs. (18)-(19): weights, iterations, horizon, kernel, ...
        "force_follow": _group(p.force),  # FOG / FASC's force mapping
        "method": _group(p.method),
        "safe_command": {"k_yield": sh.K_YIELD, "safe_speed": sh.SAFE_SPEED_MS},  # eq. (28)'s command
        "command_limits": _f(COMMAND_LIMITS),
        "risk_ahead_m": sh.RISK_AHEAD_M,  # the terrain cues' window (shared.risk_window)
        "risk_ramp_m": sh.RISK_RAMP_M,
        # the locomotion layer's gains of the same law (eq. 40 K_a = k_a gamma (1 - eta)); the Go2's
        # sport-mode velocity interface takes the command only, its own controller realises it
        "locomotion": {"k_a": _f(p.loco.k_a), "d_a": _f(p.loco.d_a)},
        # the fault monitor's thresholds (control.monitor), the controlled stop's tick, the F/T's sample period
        # and where o_k holds the obstacle detector's clearance (index, scale: the ft_dynamics contact hold)
        "monitor": dict(_group(p.monitor), control_dt=1.0 / CONTROL_HZ, sensor_dt=1.0 / SENSOR_HZ,
                        clearance_index=mon.CLEARANCE, clearance_scale_m=OBS_CLEAR_MAX_M),
    }


def input_spec(norm_mean, norm_std, tc) -> dict:
    """The runtime's inputs: shape, unit and valid range (outside it, `step` reports out_of_range)."""
    c = tc.map_cells
    half = (c - 1) / 2 * tc.map_res_m
    lo = (np.asarray(norm_mean) - 10 * np.asarray(norm_std)).tolist()
    hi = (np.asarray(norm_mean) + 10 * np.asarray(norm_std)).tolist()
    return {
        "obs": {"shape": [OBS_DIM], "unit": "per element, see observation", "range": [lo, hi],
                "range_note": "training mean +- 10 std per element"},
        "ft": {"shape": [6], "unit": "N, N, N, N m, N m, N m (sensor frame, 8 Hz low-pass)",
               "range": [[-200.0] * 3 + [-30.0] * 3, [200.0] * 3 + [30.0] * 3]},
        "x_r": {"shape": [5], "unit": "m, m, m/s, m/s, rad (robot yaw frame)",
                "range": [[-3.0, -3.0, -3.0, -3.0, -math.pi], [3.0, 3.0, 3.0, 3.0, math.pi]]},
        "map_h": {"shape": [c, c], "unit": "m (relative to the ground under the base)", "range": [-0.5, 0.5]},
        "map_slope": {"shape": [c, c], "unit": "rad", "range": [0.0, math.pi / 2]},
        "map_rho": {"shape": [c, c], "unit": "1 (traversability)", "range": [0.0, 1.0]},
        "map_occupancy": {"shape": [c, c], "unit": "1 (occupancy)", "range": [0.0, 1.0]},
        "map_xy": {"shape": [c, c, 2], "unit": "m (cell centres relative to the base, robot yaw frame)",
                   "range": [-half - 0.5, tc.map_ahead_m + half + 0.5]},
        "d_stab": {"shape": [], "unit": "m (capture-point margin in the feet's contact polygon)", "range": [-1.0, 1.0]},
    }


OUTPUTS = {
    "command": "[vx, vy, wz] in m/s, m/s, rad/s, robot yaw frame (the Go2 sport-mode Move(vx, vy, vyaw))",
    "gamma": "intent confidence in [0, 1] (eqs. 14-16)", "eta": "locomotion risk in [0, 1] (eq. 21)",
    "alpha": "authority (eq. 23)", "alpha_eff": "effective authority (eq. 26)",
    "critical": "the critical set (eq. 28): command replaced by the conservative safe command",
    "fault": "an unusable reading this tick: non-finite, missing, misshapen, or a wrench beyond the F/T range "
             "(safe command; the stop when the wrench is unusable; NaN diagnostics where not computed)",
    "fault_reason": "list of why the tick faulted", "out_of_range": "inputs outside their range",
    "u_h": "human-oriented command (eq. 17)", "u_r": "robot-safe command (eqs. 18-19)",
    "v_d": "intended speed (m/s)", "w_d": "intended yaw rate (rad/s)", "mu": "maneuver posterior [5]",
    "mode": "the fault monitor's degraded mode: 0 nominal, 1 robot-only authority, 2 controlled stop",
    "monitor_flags": "the fault monitor's raised (latched) flags by name (docs/faults.md)",
}


def export(out: str, checkpoint: str | None = None, tuned: str | None = None, method: str = "Ours",
           argv=None, tuned_set: str = "gradient") -> dict:
    """Writes the artifact directory `out`; returns its manifest. `tuned`: a train.tune directory whose
    selection of `tuned_set` (the gradient run's, "es" or "random_search": `tuning.load_tuned`) applies."""
    from uasc_jax.config import TerrainConfig

    variant = sh.configuration(method)[0]
    model = ck.load_model(checkpoint) if checkpoint else ck.load_default(variant)
    params = sh.shared_params(method, model)
    tuned_values = {}
    if tuned:
        params, tuned_values = apply_tuned(params, tuned, tuned_set)
    modalities = variant_modalities(model.variant)
    branches = [(n, BRANCHES[n]) for n in modalities]
    tmp = out.rstrip("/") + ".partial"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    flat = {}
    for i in range(model.members):
        flat.update({f"member{i}/{k}": v for k, v in flat_member_params(model.params, i).items()})
    np.savez(os.path.join(tmp, "params.npz"), **flat)
    mean, std = np.asarray(model.norm.mean, np.float32), np.asarray(model.norm.std, np.float32)
    info = meta(argv or ["eval.export"])
    observation = [{"index": i, "name": n, "unit": u, "sensor": s, "rate_hz": r,
                    "branch": next(b for b, (lo, hi) in BRANCHES.items() if lo <= i < hi)}
                   for i, (n, u, s, r) in enumerate(OBS_LAYOUT)]
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": info["commit"],
        "paper": "Uncertainty Adaptive Shared Control with Multimodal Intent Fusion for Human-Guided Quadruped "
                 "Locomotion on Uneven Terrain (Algorithm 1)",
        "method": method,
        "control_hz": CONTROL_HZ,
        "window": WINDOW,
        "maneuvers": list(MANEUVERS),
        "intent": {"variant": model.variant, "members": model.members, "modalities": list(modalities),
                   "branches": {n: list(BRANCHES[n]) for n in modalities}, "encoder_units": ENCODER_UNITS,
                   "gru_units": GRU_UNITS, "params_file": "params.npz", "onnx_file": "intent.onnx",
                   "checkpoint": os.path.abspath(checkpoint) if checkpoint else f"shipped default ({variant})",
                   "test_metrics": model.info.get("test_metrics")},
        "normalization": {"mean": mean.tolist(), "std": std.tolist()},
        "observation": observation,
        "parameters": controller_parameters(params),
        "monitor_flags": list(mon.FLAGS),
        "robot_only_flags": list(mon.ROBOT_ONLY_FLAGS),
        "tuned": tuned_values,
        "tuned_set": tuned_set if tuned else None,
        "map": {"cells": TerrainConfig().map_cells, "res_m": TerrainConfig().map_res_m,
                "ahead_m": TerrainConfig().map_ahead_m},
        "inputs": input_spec(mean, std, TerrainConfig()),
        "outputs": OUTPUTS,
    }
    meta_props = {"uasc_schema_version": SCHEMA_VERSION, "git_commit": info["commit"], "method": method,
                  "variant": model.variant, "window": WINDOW, "maneuvers": json.dumps(list(MANEUVERS)),
                  "observation": json.dumps([o["name"] for o in observation]),
                  "outputs": "v [E, N] m/s, w [E, N] rad/s, logits [E, N, 5] (softmax -> maneuver posterior)"}
    model_onnx = intent_onnx(model.params, mean, std, branches, WINDOW, meta_props)
    with open(os.path.join(tmp, "intent.onnx"), "wb") as f:
        f.write(model_onnx.SerializeToString())
    manifest["files"] = {n: sha256(os.path.join(tmp, n)) for n in ("params.npz", "intent.onnx")}
    with open(os.path.join(tmp, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.replace(tmp, out)
    return manifest


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m eval.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="artifact directory to write (replaced if it exists)")
    ap.add_argument("--checkpoint", default=None,
                    help="intent model directory (train/train_intent.py output; default: the shipped model)")
    ap.add_argument("--tuned", default=None, help="train/tune.py output directory whose tune.json 'tuned' values apply")
    ap.add_argument("--tuned-set", default="gradient", choices=TUNERS,
                    help="with --tuned: which tuner's selection (default: the gradient run's, tune.json 'tuned')")
    ap.add_argument("--method", default="Ours", help="method or Table III variant to export (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.tuned_set != "gradient" and not args.tuned:
        ap.error("--tuned-set needs --tuned DIR")
    man = export(args.out, args.checkpoint, args.tuned, args.method,
                 ["eval.export"] + list(sys.argv[1:] if argv is None else argv), args.tuned_set)
    print(f"wrote {args.out}: {man['method']} ({man['intent']['variant']} intent, {man['intent']['members']} members), "
          f"files {', '.join(man['files'])}")
    return 0


if __name__ == "__main__":
    run(main, errors=(ValueError, OSError))
