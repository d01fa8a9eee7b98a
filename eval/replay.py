"""Deployment parity: records closed-loop trials of a method in the JAX simulator (Algorithm 1's inputs
and commands at 50 Hz, several scenarios), replays the inputs through the exported NumPy runtime and
the intent windows through `intent.onnx` with onnxruntime, and reports the largest differences and the
runtime's step time.

    python -m eval.replay --artifact ARTIFACT [--out DIR] [--scenarios forward,rough,...]
                          [--trials-per-scenario 1] [--seconds 12] [--seed 5]

ARTIFACT comes from eval/export.py (`--artifact` missing: exported first into DIR/artifact from the
shipped defaults). Writes DIR/replay.json with `steps`, `max_abs_diff` {command, gamma, eta, alpha,
alpha_eff, v_d, w_d, mu, onnx_v, onnx_w, onnx_logits}, `critical_mismatches`, `step_ms_median`,
`step_ms_p99` (the replay's own steps), `timing` (the median and p99 step time over --timing-steps
ticks of the recorded inputs, 10 000 by default), the tolerance and whether every difference is within it (`pass`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from uasc_jax.cli import Progress, meta, recorded_path, run, write_json

TOLERANCE = 1e-5  # float32 parity of the issue: runtime and ONNX vs JAX
INPUT_KEYS = ("obs", "ft", "x_r", "map_h", "map_slope", "map_rho", "map_occupancy", "map_xy", "d_stab")
COMPARED = ("gamma", "eta", "alpha", "alpha_eff", "v_d", "w_d", "mu", "mode")
_JAX_KEY = {"command": "u", "mode": "mon_mode"}


def record(method: str, scenarios, trials: int, seconds: float, seed: int, progress=None) -> dict:
    """Closed-loop records of `method` with every tick's Algorithm 1 inputs (`in_*`) [B, T, ...]."""
    from uasc_jax.evaluation.protocol import run_configs

    res = run_configs([method], scenarios, trials, seed=seed, horizon_s=seconds, record_inputs=True,
                      progress=progress)[method]
    return res.crec


def replay_runtime(rt, crec: dict, progress=None) -> dict:
    """Runs every recorded trial through the runtime from its power-up state. Returns the largest
    |runtime - JAX| per output, the critical-flag mismatches, the step times (ms) and the step count."""
    n_trials, n_ticks = crec["u"].shape[:2]
    worst = {k: 0.0 for k in ("command",) + COMPARED}
    crit_mismatch, times = 0, []
    for b in range(n_trials):
        rt.reset()
        for t in range(n_ticks):
            inputs = {k: crec[f"in_{k}"][b, t] for k in INPUT_KEYS}
            # the F/T samples the monitor took since the last tick (recorded at its end; none before the first)
            inputs["ft_samples"] = crec["mon_ft_samples"][b, t - 1] if t else np.zeros((0, 6), np.float32)
            inputs["dyn_samples"] = crec["mon_dyn_samples"][b, t - 1] if t else np.zeros((0, 3), np.float32)
            t0 = time.perf_counter()
            out = rt.step(inputs)
            times.append(time.perf_counter() - t0)
            for k in worst:
                ref = crec[_JAX_KEY.get(k, k)][b, t]
                worst[k] = max(worst[k], float(np.max(np.abs(np.asarray(out[k], np.float64) - ref))))
            crit_mismatch += int(bool(out["critical"]) != bool(crec["critical"][b, t]))
        if progress is not None:
            progress(b + 1)
    ms = 1e3 * np.asarray(times)
    return {"max_abs_diff": worst, "critical_mismatches": crit_mismatch, "steps": int(n_trials * n_ticks),
            "step_ms_median": float(np.median(ms)), "step_ms_p99": float(np.percentile(ms, 99))}


def step_timing(rt, crec: dict, n_steps: int = 10_000) -> dict:
    """The runtime's step time over n_steps ticks of the recorded inputs, taken trial-interleaved
    (tick t of every trial, then t + 1): {"steps", "median_ms", "p99_ms"}. The issue's measure:
    the median over 10 000 steps."""
    n_tr, n_t = crec["u"].shape[:2]
    ticks = [{k: crec[f"in_{k}"][i % n_tr, (i // n_tr) % n_t] for k in INPUT_KEYS} for i in range(n_steps)]
    rt.reset()
    times = []
    for inp in ticks:
        t0 = time.perf_counter()
        rt.step(inp)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"steps": int(n_steps), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}


def windows_of(crec: dict, max_windows: int = 2048) -> np.ndarray:
    """Full 16-sample windows of recorded o_k [N, 16, OBS_DIM], spread over the trials."""
    from uasc_jax.models.intent import WINDOW

    obs = crec["in_obs"]
    idx = [(b, t) for b in range(obs.shape[0]) for t in range(WINDOW - 1, obs.shape[1])]
    pick = np.linspace(0, len(idx) - 1, min(max_windows, len(idx))).astype(int)
    return np.stack([obs[idx[i][0], idx[i][1] - WINDOW + 1: idx[i][1] + 1] for i in pick]).astype(np.float32)


def onnx_parity(artifact: str, windows: np.ndarray, model) -> dict:
    """Largest |onnxruntime - JAX| of v, w, logits over the windows."""
    import onnxruntime as ort

    sess = ort.InferenceSession(os.path.join(artifact, "intent.onnx"), providers=["CPUExecutionProvider"])
    v, w, lg = sess.run(["v", "w", "logits"], {"window": windows})
    jv, jw, jl = (np.asarray(x) for x in model.raw_outputs(windows))
    return {"onnx_v": float(np.abs(v - jv).max()), "onnx_w": float(np.abs(w - jw).max()),
            "onnx_logits": float(np.abs(lg - jl).max())}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m eval.replay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--artifact", default=None, help="exported artifact (default: export the shipped defaults)")
    ap.add_argument("--out", default="out/replay", help="output directory (default: %(default)s)")
    ap.add_argument("--scenarios", default="forward,leftward,s_bend",
                    help="comma-separated scenarios (default: %(default)s)")
    ap.add_argument("--trials-per-scenario", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=12.0, help="simulated seconds per trial (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--timing-steps", type=int, default=10_000,
                    help="steps of the step-time measurement over the recorded inputs (default %(default)s)")
    args = ap.parse_args(argv)
    if args.trials_per_scenario < 1 or not args.seconds > 0:
        raise ValueError("--trials-per-scenario must be >= 1 and --seconds > 0")
    from eval.export import export
    from uasc_jax.deploy import SharedControlRuntime
    from uasc_jax.models import checkpoint as ck

    os.makedirs(args.out, exist_ok=True)
    artifact = args.artifact or os.path.join(args.out, "artifact")
    if args.artifact is None:
        export(artifact)
    rt = SharedControlRuntime(artifact)
    method = rt.manifest["method"]
    t0 = time.time()
    scen = [s for s in args.scenarios.split(",") if s]
    bar = Progress(0, f"simulate {method}")
    crec = record(method, scen, args.trials_per_scenario, args.seconds, args.seed,
                  progress=lambda d, n, label: bar.update(d, label, n))
    bar.close()
    bar = Progress(len(crec["u"]), "replay", unit="trial")
    rep = replay_runtime(rt, crec, progress=bar.update)
    bar.close()
    model = ck.load_default(rt.manifest["intent"]["variant"])
    if not rt.manifest["intent"]["checkpoint"].startswith("shipped"):
        model = ck.load_model(rt.manifest["intent"]["checkpoint"])
    rep["max_abs_diff"].update(onnx_parity(artifact, windows_of(crec), model))
    rep["timing"] = step_timing(rt, crec, args.timing_steps)
    rep.update(tolerance=TOLERANCE, scenarios=scen, method=method, artifact=recorded_path(artifact),
               **{"pass": bool(max(rep["max_abs_diff"].values()) <= TOLERANCE and rep["critical_mismatches"] == 0)})
    rep["meta"] = meta(["eval.replay"] + list(sys.argv[1:] if argv is None else argv), seed=args.seed,
                       wall_s=time.time() - t0)
    write_json(os.path.join(args.out, "replay.json"), rep)
    print(f"{rep['steps']} steps of {method} on {', '.join(scen)}: largest differences")
    for k, v in rep["max_abs_diff"].items():
        print(f"  {k:12s} {v:.2e}")
    print(f"  critical flag mismatches {rep['critical_mismatches']}; runtime step median {rep['step_ms_median']:.3f} ms "
          f"(p99 {rep['step_ms_p99']:.3f}); {'PASS' if rep['pass'] else 'FAIL'} at {TOLERANCE:g}")
    tm = rep["timing"]
    print(f"  step time over {tm['steps']:,} recorded ticks: median {tm['median_ms']:.3f} ms, p99 {tm['p99_ms']:.3f} ms")
    return 0 if rep["pass"] else 1


if __name__ == "__main__":
    run(main, errors=(ValueError, OSError))
