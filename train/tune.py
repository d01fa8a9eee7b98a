"""Gradient-based end-to-end tuning of the risk weights and lambda gains through the simulator, with an
evolution-strategies run at the same simulation budget as the gradient-free reference.

    python -m train.tune --out DIR [--quick] [--iters N] [--envs N] [--horizon-s H] [--lr LR]
                         [--es-pairs K] [--sigma S] [--es-objective segment|trial] [--es-iters N] [--es-lr LR]
                         [--rs-sigma S] [--rs-objective segment|trial] [--rs-trials N] [--heldout-trials N] [--heldout-s T]
                         [--val-states N] [--operator K [--population DIR [--population-set gradient|es|random_search]]]
                         [--x64-check on|off] [--x64] [--diagnose]
                         [--remat none|tick] [--grad-path scan|ticks] [--compile-only]

Tuned (`uasc_jax.tuning`): the five risk weights of eq. (21) (a softmax keeps them on the simplex),
lambda_H and lambda_sigma (eq. 16), lambda_delta (eq. 26), the filter beta (eq. 24) and the
admittance compliance k_a (eq. 40), of Ours. The objective J (`tuning.segment_objective`): a smooth
peak force, foot slip speed, tracking error and a smooth surrogate of the margin and force failure
rules, over H-second closed-loop segments.

1. A pool of start states: a forward rollout of the nominal controller on the course, training
   operators (0-7) and the tuning seed (777, never an evaluation seed), cut every H seconds after the
   standing start. `--operator K`: operator K alone on seed `protocol.PERSONAL_SEEDS[K]` (a few minutes of
   that person's own walking, which the evaluation refuses as a seed), judged in step 6 on K's held-out
   trials; `--population DIR` adds that population run's tuned set to the judgement (`--population-set`: that
   run's tuner whose selection it is; default the gradient run's).
2. Gradient tuning (optax Adam): each iteration differentiates J over H seconds from `--envs` pool
   states (its function compiled first, in a thread beside the pool: `reverse_mode_function`;
   MJX reverse mode with one solver iteration and the smooth foothold choice; per-environment
   gradients, the non-finite ones dropped and counted), an orbax checkpoint of theta and the
   optimiser state every iteration (DIR/checkpoints). `--grad-sigma S`: each environment's gradient at
   theta + S N(0, I), the first-order estimate of the gradient of the Gaussian-smoothed objective.
3. The gradient checks (run first), on `--envs` check states (distinct pool entries): `grad_check`, the
   float32 autodiff gradient of J against central finite differences of the same function on the first of
   them (step `--fd-step` in theta), relative error per parameter (|g_auto - g_fd| / max(|g_fd|, 1e-3
   max|g_fd|)); float32 differences of a 1 s contact-rich rollout are noise-limited. So a child process
   (`--x64 --check-only --states DIR/grad_states.npz`, started before the float32 check and running beside it
   and the loops; DIR/x64_check/) differentiates the same function in float64 on the same states:
   `grad_check_x64`, the same check at `--x64-fd-step` (1e-6, where J is smooth) against 1e-3, and
   `grad_cosine_f32_f64`, the cosine between the float32 and float64 gradients over the check states per
   parameter group (risk weights, lambda gains, beta, k_a; >= 0.9 passes)
   and per parameter, and under `mean_gradient` the same for the gradients' mean over the states, which is
   what the tuner descends.
4. ES (antithetic, `tuning.es_step`) with Adam on its estimate, on the evaluation's own physics and
   foothold settings, at the same number of simulated physics steps as the gradient run (`--es-iters N`: N
   iterations, whatever they cost). `--es-objective segment` (the default): an iteration's 2K + 1 candidates
   on one pool state, H seconds. `--es-objective trial`: on whole tuning trials from the course start (pool_s
   seconds, 8; quick 4), pair i of an iteration on a trial of its own (its two members on the same trial), fresh
   trials every iteration (`tuning.es_trial_plan`: the pool's operators and seed, trials the pool does not
   use), J over the walk as step 6 computes it, so the objective is the held-out judgement's own on tuning
   trials; its snapshots are selected on --val-states further such trials.
   `--es-lr`: ES's Adam step (default `--lr`).
   Random search, the floor any tuner must beat: `--rs-sigma` Gaussian candidates around theta0, each on
   `--envs` pool states of its own (`--rs-objective segment`, the default) or on the same `--rs-trials` whole
   tuning trials (`--rs-objective trial`: the whole-trial ES's iteration trials, J as step 6 computes it, its
   four selected on the ES's validation trials), as many as the gradient loop's simulated steps allow; its best
   four (by their own J) go to the selection.
5. Selection on tuning data: the snapshots of each run (nominal start, 1/4, 1/2, 3/4, end) on nine fixed
   pool states with the evaluation's settings; a snapshot can replace the nominal start only if its mean
   paired change of J is below zero by more than SELECT_Z = 2 standard errors (the closed loop is chaotic:
   a small change of theta moves one state's J by ~0.02 either way), and the lowest mean J among those is
   that run's result, else the nominal start (`selection`).
   `--diagnose` adds what the selection does not use: the same snapshots and states with the reverse-mode
   settings (`selection.validation_objective_reverse_mode`), and line scans from theta0 along the first
   iteration's -gradient (unit length) and -sign(gradient) (Adam's first step) at s = 0.01-0.3: the paired
   change of J on every pool state (evaluation settings) and on the validation states (reverse-mode
   settings) beside the first-order prediction s g.d (`diagnostics`; their simulation in `sim_steps.diagnostic`).
6. Held-out: nominal, gradient-tuned, ES-tuned and random-search parameters (and `population`) run
   `--heldout-s` seconds from the course start on held-out operators (8, 9; or operator K) and seed 778 (not
   tuning trials), evaluation settings; J over the walk (after the standing start) for each.

`--remat tick`: the gradient path's rollout with each 50 Hz tick under `jax.checkpoint` (the same gradient; the
reverse pass recomputes a tick from its start state). `--grad-path ticks`: reverse mode one 50 Hz tick at a time
with the time loop in Python (`rollout.TickwiseGrad`: the same gradient from five small programs, which XLA:GPU
compiled in 258 s against 452 s for the scan path's one at 256 envs; XLA:CPU the other way round; docs/tuning.md).
`--compile-only`: only step 2's function traced, lowered and compiled on the course's start states at `--envs`,
DIR/compile.json (seconds, StableHLO size, XLA_FLAGS), then stop: the measurement a GPU call's compile budget needs
(`bash scripts/gpu_suite.sh tune_compile OUT` runs variants at once).

Resumable: DIR/stages/ keeps each finished stage and the settings the run began with (another setting is
refused); the gradient and ES loops checkpoint every iteration with orbax (DIR/checkpoints/gradient, /es:
theta, Adam's state, every iterate, J), so the same command after a cut-off call continues where it stopped
with the same draws (the pool is re-simulated from the same trials).

Writes DIR/tune.json (`objective_trace`, `tuned`, `nominal`, `checks` (which check is which), `grad_check`,
`grad_check_x64`, `grad_cosine_f32_f64`, `random_search`, `finite_fraction`,
`objective_nominal_heldout`, `objective_tuned_heldout`, `heldout_summary` {set: J's mean with its interval over the
held-out trials; gradient_minus_nominal, es_minus_nominal: paired differences with interval and p}, `es` {the same
for the ES run}, `sim_steps`
{"gradient": n, "es": n, "random_search": n}, `meta`), DIR/tune.png, and DIR/checkpoints/. `eval/evaluate.py --params DIR`
and `eval/export.py --tuned DIR` take the tuned values. `--quick`: a CPU run of about 10 minutes.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import signal
import subprocess
import sys
import time

QUICK = dict(iters=10, envs=3, es_pairs=4, heldout_trials=3, heldout_s=4.0, pool_s=4.0, val_states=9)
FULL = dict(iters=30, envs=3, es_pairs=4, heldout_trials=6, heldout_s=8.0, pool_s=8.0, val_states=9)
TUNE_SEED = 777
HELDOUT_SEED = 778
RS_KEEP = 4  # random search: its best candidates (by their own J) that go to the selection
_T0 = time.time()  # the process's start, near enough: every progress line says how far into the run it is


def stored_settings(cfg: dict, flags: dict) -> dict:
    """The settings a run pins (DIR/stages/settings.json): the size and every flag but the output, the child's
    and the diagnostic ones."""
    return {"cfg": cfg, **{k: v for k, v in flags.items()
                           if k not in ("out", "states", "check_only", "diagnose", "compile_only")}}


def _clock() -> str:
    return f"tune [{time.time() - _T0:.0f} s]"


# settings a resumed run may change: only the last stages read them (the selection, the held-out rollouts, the
# float64 child, which is independent of the loops: off, tune.json has no grad_check_x64 or cosine)
LATE_SETTINGS = ("val_states", "heldout_trials", "heldout_s", "x64_check")
# settings added after runs were stored, at their defaults: a stored file without them compares as if it held these
# (`RunStore(defaults=)`), so a run begun before them resumes under the defaults and under nothing else
ADDED_DEFAULTS = {"es_objective": "segment", "es_iters": None, "es_lr": None, "rs_objective": "segment",
                  "rs_trials": 128, "population_set": "gradient"}
SELECT_Z = 2.0  # a snapshot replaces the nominal start only if its paired gain exceeds SELECT_Z standard errors


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("train.tune", __doc__)
    ap.add_argument("--out", required=True, help="output directory (an existing run there is resumed)")
    ap.add_argument("--quick", action="store_true", help="CPU-sized: 10 iterations, 3 envs, 4 s held-out rollouts")
    ap.add_argument("--iters", type=int, default=None, help="gradient iterations (default 30; quick 10)")
    ap.add_argument("--envs", type=int, default=None, help="environments per gradient iteration (default 3)")
    ap.add_argument("--horizon-s", type=float, default=1.0, help="truncated horizon of a segment (s, default 1)")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam step size in theta (default 0.05)")
    ap.add_argument("--es-pairs", type=int, default=None, help="ES antithetic pairs per iteration (default 4)")
    ap.add_argument("--sigma", type=float, default=0.1, help="ES perturbation scale in theta (default 0.1)")
    ap.add_argument("--es-objective", choices=("segment", "trial"), default="segment",
                    help="ES on H-second pool segments, all of an iteration's pairs on one pool state (segment, the "
                         "default), or on whole tuning trials from the course start, each pair on a trial of its "
                         "own, as long as the pool's (8 s; quick 4), J over the walk as the held-out stage computes "
                         "it, its snapshots selected on --val-states such trials (trial)")
    ap.add_argument("--es-iters", type=int, default=None,
                    help="ES iterations (default: as many as the gradient loop's simulated physics steps allow)")
    ap.add_argument("--es-lr", type=float, default=None, help="ES's Adam step size in theta (default: --lr)")
    ap.add_argument("--rs-objective", choices=("segment", "trial"), default="segment",
                    help="random search's candidates each on --envs pool segments of their own (segment, the default) "
                         "or all on the same --rs-trials whole tuning trials (trial: the whole-trial ES's iteration "
                         "trials, J as the held-out stage computes it; its best four selected on --val-states "
                         "whole tuning trials)")
    ap.add_argument("--rs-trials", type=int, default=128,
                    help="with --rs-objective trial: the whole tuning trials each candidate runs (default 128; at most "
                         "the whole-trial ES's iteration trials)")
    ap.add_argument("--rs-sigma", type=float, default=0.5,
                    help="random search: candidates theta0 + rs_sigma N(0, I) (default 0.5: the scale at which the "
                         "objective's scan shows a slope)")
    ap.add_argument("--fd-step", type=float, default=0.05, help="finite-difference step in theta (default 0.05)")
    ap.add_argument("--x64-fd-step", type=float, default=1e-6,
                    help="the float64 check's finite-difference step (default 1e-6: where J is smooth)")
    ap.add_argument("--x64-check", choices=("on", "off"), default="on",
                    help="the float64 gradient check and the float32/float64 cosine, in a child process on the float32 "
                         "run's own check states (default on)")
    ap.add_argument("--heldout-trials", type=int, default=None, help="held-out trials (default 6; quick 3)")
    ap.add_argument("--val-states", type=int, default=None,
                    help="pool states every snapshot is judged on in the selection (default 9)")
    ap.add_argument("--heldout-s", type=float, default=None, help="held-out rollout length (s, default 8; quick 4)")
    ap.add_argument("--operator", type=int, default=None,
                    help="tune on operator K's own walk only (seed protocol.PERSONAL_SEEDS[K], never an evaluation "
                         "seed) and judge on K's held-out trials; any id 0-19")
    ap.add_argument("--population", default=None,
                    help="with --operator: a population run's DIR, whose tuned set joins the held-out judgement as "
                         "`population` (gradient_minus_population, es_minus_population, random_search_minus_population "
                         "in heldout_summary)")
    ap.add_argument("--population-set", default="gradient", choices=("gradient", "es", "random_search"),
                    help="with --population: which tuner's selection of that run joins (default: the gradient's)")
    ap.add_argument("--x64", action="store_true", help="float64 throughout (the gradient check's precision)")
    ap.add_argument("--check-only", action="store_true",
                    help="only the gradient check (DIR/grad_check.json): with --x64, the float64 check")
    ap.add_argument("--states", default=None,
                    help="with --check-only: check on these states (an npz the float32 run writes for its child; "
                         "autodiff per state added to grad_check.json)")
    ap.add_argument("--grad-sigma", type=float, default=0.0,
                    help="gradient run: each environment's gradient at theta + grad_sigma x N(0, I) (the first-order "
                         "estimate of the Gaussian-smoothed objective's gradient; default 0: at theta)")
    ap.add_argument("--remat", choices=("none", "tick"), default="none",
                    help="the gradient path's rollout: 'tick' puts each 50 Hz tick under jax.checkpoint (the same "
                         "gradient; a differentiated program whose outer scans carry only the ticks' states)")
    ap.add_argument("--grad-path", choices=("scan", "ticks"), default="scan",
                    help="how reverse mode runs the segment: 'scan' (default) one program through the nested scans; "
                         "'ticks' a 50 Hz tick at a time, the time loop in Python (rollout.TickwiseGrad: the same "
                         "gradient from five small programs; one device)")
    ap.add_argument("--compile-only", action="store_true",
                    help="trace, lower and compile the reverse-mode function at --envs on the course's start states, "
                         "write DIR/compile.json (seconds, the program's size) and stop: what a GPU call's compile "
                         "budget needs to know")
    ap.add_argument("--diagnose", action="store_true",
                    help="also: the snapshots' J on the reverse-mode settings, and J along the first step's "
                         "directions on every pool state against the gradient's prediction (`diagnostics`)")
    args = ap.parse_args(argv)
    base = QUICK if args.quick else FULL
    cfg = {k: (getattr(args, k) if getattr(args, k, None) is not None else v) for k, v in base.items()}
    for k in ("iters", "envs", "es_pairs", "heldout_trials", "val_states"):
        if int(cfg[k]) < 1:
            raise ValueError(f"--{k.replace('_', '-')} {cfg[k]} must be >= 1")
    H = float(args.horizon_s)
    if H <= 0 or abs(H * 10 - round(H * 10)) > 1e-9:
        raise ValueError(f"--horizon-s {H}: expected a positive multiple of the 0.1 s map period")
    if not (args.grad_sigma >= 0 and math.isfinite(args.grad_sigma)):
        raise ValueError(f"--grad-sigma {args.grad_sigma} must be a finite number >= 0")
    for k in ("rs_sigma", "x64_fd_step", "fd_step", "sigma"):
        v = getattr(args, k)
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"--{k.replace('_', '-')} {v} must be a positive number")
    if args.es_iters is not None and args.es_iters < 1:
        raise ValueError(f"--es-iters {args.es_iters} must be >= 1")
    if args.es_lr is not None and not (args.es_lr > 0 and math.isfinite(args.es_lr)):
        raise ValueError(f"--es-lr {args.es_lr} must be a positive number")
    if args.rs_trials < 1:
        raise ValueError(f"--rs-trials {args.rs_trials} must be >= 1")
    if args.population_set != "gradient" and args.population is None:
        raise ValueError("--population-set needs --population DIR")
    if args.population is not None and args.operator is None:
        raise ValueError("--population DIR needs --operator K (it is the population set a person's tuning is judged "
                         "against)")
    if args.compile_only and (args.check_only or args.x64):
        raise ValueError("--compile-only compiles the float32 tuning's reverse-mode function: not with --check-only "
                         "or --x64")
    if args.grad_path == "ticks" and args.remat != "none":
        raise ValueError("--grad-path ticks recomputes each tick in its backward pass already: not with --remat")
    if args.states is not None and not args.check_only:
        raise ValueError("--states is the child's check input: it needs --check-only")
    if cfg["pool_s"] < 1.0 + 2 * H:
        cfg["pool_s"] = 1.0 + 2 * H

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    import orbax.checkpoint as ocp

    from uasc_jax import cache
    from uasc_jax import sharding as shd
    from uasc_jax import tuning as tn
    from uasc_jax.cli import Progress, meta, recorded_path, write_json
    from uasc_jax.config import TerrainConfig
    from uasc_jax.control import shared as sh
    from uasc_jax.envs import operator as opm
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.intent_data import TEST_OPERATORS
    from uasc_jax.models import checkpoint as ck
    from uasc_jax.rollout import TickwiseGrad, rollout

    pool_ops, pool_seed = tn.operator_trials(args.operator, opm.N_POOL)
    held_ops = TEST_OPERATORS if args.operator is None else (args.operator,)
    cache.enable_compilation_cache()
    t0 = time.time()
    out_dir = os.path.abspath(args.out)
    os.makedirs(out_dir, exist_ok=True)
    fdt = jnp.float64 if args.x64 else jnp.float32

    def cast(tree):
        return jax.tree_util.tree_map(lambda x: x.astype(fdt) if hasattr(x, "dtype") and
                                      jnp.issubdtype(x.dtype, jnp.floating) else x, tree)

    model = ck.load_default("full")  # float32 as stored; cast below
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    p0 = cast(sh.shared_params("Ours", model))
    theta0 = tn.nominal_theta(p0).astype(fdt)
    theta_pop = None
    if args.population is not None:
        theta_pop = tn.nominal_theta(tn.apply_tuned(sh.shared_params("Ours", model), args.population,
                                                    args.population_set)[0]).astype(fdt)
    P = theta0.shape[0]
    n_es = 2 * cfg["es_pairs"] + 1  # the forward batch: ES members, FD points, held-out configurations
    ticks = int(round(H * 10))
    env = sc.course_env(H)  # the evaluation's settings
    env_g = sc.course_env(H, terrain=TerrainConfig(solver_iterations=tn.GRAD_SOLVER_ITERATIONS))
    ctrl = sh.SharedController(env)
    ctrl_g = sh.SharedController(env_g, smooth=True)
    physics_per_segment = ticks * env.cfg.rates.physics_per_map
    store = None
    # the settings a resumed run must share (a check or a compile alone keeps no stages)
    if not (args.check_only or args.compile_only):
        store = tn.RunStore(out_dir, stored_settings(cfg, vars(args)), late=LATE_SETTINGS, defaults=ADDED_DEFAULTS)
        if store.resumed:
            print(f"{_clock()}: resuming the run in {out_dir} (stages done are read back, loops continue from their "
                  "checkpoints)", file=sys.stderr, flush=True)

    # 2. (the gradient tuning's objective) J of one environment over H seconds, reverse-mode settings
    def env_objective(theta, m, es, cs):
        p = tn.to_params(theta, p0)
        _, _, (rec, crec) = rollout(env_g, ctrl_g, p, m, es, ticks, cs=cs, remat=args.remat == "tick")
        return tn.segment_objective(rec, crec)

    # 1. pool of start states (forward, nominal, the pool's operators and seed): n_es trials
    scen = list(sc.SCENARIOS)
    k_per = int(np.ceil(n_es / len(scen)))
    ts = sc.trial_set(scen, k_per, pool_ops, pool_seed).take(np.arange(n_es) % (k_per * len(scen)))
    m_b, axes = sc.course_model(env, ts)
    m_g, axes_g = sc.course_model(env_g, ts)
    m_b, m_g = cast(m_b), cast(m_g)
    init, chunk = protocol.make_chunk_fns(env, ctrl, axes, ticks)
    # several devices: the env axis of every batched call over them (uasc_jax.sharding)
    init, chunk = shd.sharded(init, (0, axes, 0, 0, 0, 0)), shd.sharded(chunk, (0, axes, 0, 0))
    params_nom = sh.stack_params([p0], rows=np.zeros(n_es, np.int32))  # one pytree taken n_es times: a small program
    n_pool_chunks = int(round(cfg["pool_s"] / H))
    if args.compile_only:
        print(f"{_clock()}: compile only: the reverse-mode function at {cfg['envs']} envs on the course's start states ...",
              file=sys.stderr, flush=True)
    else:
        print(f"{_clock()}: pool of start states ({n_es} trials x {cfg['pool_s']:g} s, forward; compiles first) ...",
              file=sys.stderr, flush=True)
        bar = Progress(n_pool_chunks, "pool", unit="segment")
    es_s, cs_s = cast(init(params_nom, m_b, *sc.trial_inputs(ts)))
    nE = cfg["envs"]
    # the reverse-mode function (step 2) is compiled beside the pool from its first states: on a GPU its compile
    # is the longest single step of the run, and a call cut off before it finishes caches nothing. Not in the
    # float64 child: there the check's first call compiled the function a second time (its check states, read
    # from the parent's file, differ from the start states in some abstract value; which one is not identified),
    # and the two compiles exhausted the 2-core machine's memory maps
    first = [i % n_es for i in range(nE)]
    # a resumed run whose check and gradient loop are done (a new selection or held-out stage, say) does not
    # differentiate again: nothing is compiled for it (vg would compile at a first call, which --diagnose makes)
    grad_done = (store is not None and not args.diagnose and store.load("grad_check") is not None and
                 (ocp.CheckpointManager(os.path.join(out_dir, "checkpoints", "gradient")).latest_step() or 0)
                 >= cfg["iters"])
    example = None if args.states is not None or grad_done else (
        jnp.broadcast_to(theta0, (nE, P)), tn.take_envs(m_g, first, axes_g), tn.take_envs(es_s, first),
        tn.take_envs(cs_s, first))
    if args.grad_path == "ticks":
        vg, warm = tickwise_function(TickwiseGrad(env_g, ctrl_g, lambda th: tn.to_params(th, p0),
                                                  tn.segment_objective, ticks, axes_g), example)
    else:
        vg, warm = reverse_mode_function(env_objective, axes_g, example)
    if args.compile_only:
        return _compile_report(out_dir, argv, warm, nE, args.remat, t0, args.grad_path,
                               getattr(vg, "compile_s", None))
    pool = []
    for k in range(n_pool_chunks):
        es_s, cs_s, _ = chunk(params_nom, m_b, es_s, cs_s)
        if (k + 1) * H >= sc.STAND_S and (k + 1) * H <= cfg["pool_s"] - H + 1e-9:
            pool.append((es_s, cs_s))
        bar.update(k + 1)
    bar.close()
    n_pool = len(pool) * n_es
    # the pool as one batch (flat index i = segment i // n_es, trial i % n_es): a gather is then one indexing
    # program over the state's leaves, not an eager take a leaf and state followed by a concatenate a leaf
    pool_es, pool_cs = jax.jit(lambda p: jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *p))(pool)
    del pool
    take = jax.jit(lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree))

    def gather(idx, m_src, ax):
        """States and models of the pool entries idx (a list of flat indices)."""
        idx = np.asarray(idx, np.int32)
        return take(pool_es, idx), take(pool_cs, idx), tn.take_envs(m_src, idx % n_es, ax)

    # 3. (first) the gradient checks. The check states: nE distinct pool entries (the float32/float64 cosine),
    # the first of them repeated (the central differences, on one state). The float64 child gets these very
    # states (DIR/grad_states.npz), so both precisions differentiate the same function at the same points.
    cos_idx = [i % n_pool for i in range(nE)]
    es_q, cs_q, m_q = gather(cos_idx, m_g, axes_g)
    if args.states is not None:
        es_q, cs_q = tn.load_states(args.states, (es_q, cs_q))
    es_c, cs_c = tn.take_envs(es_q, [0] * nE), tn.take_envs(cs_q, [0] * nE)
    m_c = tn.take_envs(m_q, [0] * nE, axes_g)
    print(f"{_clock()}: {nE} check states gathered from the pool of {n_pool}", file=sys.stderr, flush=True)
    child = None
    # the float64 check's child starts before the float32 check: its own compile is as long
    x64_dir = os.path.join(out_dir, "x64_check")
    done64 = os.path.isfile(os.path.join(x64_dir, "grad_check.json"))  # a cut-off call's child may have finished
    if not args.check_only and args.x64_check == "on" and store.load("grad_check_x64") is None and not done64:
        states_path = os.path.join(out_dir, "grad_states.npz")
        tn.save_states(states_path, (es_q, cs_q))
        cmd = [sys.executable, "-m", "train.tune", "--out", x64_dir, "--x64", "--check-only", "--states", states_path,
               "--x64-fd-step", repr(args.x64_fd_step), "--horizon-s", repr(H), "--envs", str(nE),
               "--es-pairs", str(cfg["es_pairs"]), "--grad-path", args.grad_path] + \
              (["--quick"] if args.quick else []) + \
              (["--operator", str(args.operator)] if args.operator is not None else [])
        print(f"{_clock()}: the float64 check runs beside the tuning: " + " ".join(cmd[1:]), file=sys.stderr, flush=True)
        log = open(os.path.join(out_dir, "x64_check.log"), "w")
        # on a GPU this process holds JAX's default 75 % of the memory: the child takes a fifth, allocated as needed
        env_child = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", XLA_PYTHON_CLIENT_MEM_FRACTION="0.2")
        child = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env_child,
                                 cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        # a call cut off (timeout's SIGTERM, an error) takes its child along: the resumed run starts its own
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
        atexit.register(lambda: child.poll() is None and child.terminate())
    warm_s = warm()
    if warm_s is not None:  # (lower s, executable s, the lowered program)
        print(f"{_clock()}: the reverse-mode function compiled beside the pool: traced and lowered in {warm_s[0]:.0f} s, "
              f"executable (or the compilation cache's) at {warm_s[1]:.0f} s", file=sys.stderr, flush=True)
    chk = store.load("grad_check") if store is not None else None
    if chk is None:
        print(f"{_clock()}: gradient check (central differences of the same function) ...", file=sys.stderr, flush=True)
        _, g_q = vg(jnp.broadcast_to(theta0, (nE, P)), m_q, es_q, cs_q)
        g_q = np.asarray(g_q)
        _, g_auto = vg(jnp.broadcast_to(theta0, (nE, P)), m_c, es_c, cs_c)
        g_auto = np.asarray(g_auto)[0]

        def fd_values(points):
            vals = []
            for s in range(0, len(points), nE):
                chunk_pts = points[s:s + nE]
                pad = nE - len(chunk_pts)
                th = jnp.concatenate([chunk_pts, jnp.broadcast_to(chunk_pts[-1:], (pad, P))]) if pad else chunk_pts
                j, _ = vg(th, m_c, es_c, cs_c)
                vals.extend(np.asarray(j)[:len(chunk_pts)].tolist())
            return np.asarray(vals)

        fd_step = args.x64_fd_step if (args.x64 and args.states is not None) else args.fd_step
        _, g_fd = tn.central_differences(fd_values, theta0, fd_step)
        chk = {"autodiff": np.asarray(g_auto).tolist(), "finite_difference": np.asarray(g_fd).tolist(),
               "fd_step": fd_step, "autodiff_per_state": g_q.tolist()}
        if store is not None:
            store.save("grad_check", chk)
    elif child is not None:
        # a resumed run starts the float64 child on its own pool's check states (re-simulated: on a GPU not bit for
        # bit the earlier call's): the float32 per-state gradients of the cosine are taken again on those states
        print(f"{_clock()}: the float32 gradients on the float64 child's check states (the stored check's states "
              "were another call's) ...", file=sys.stderr, flush=True)
        _, g_q = vg(jnp.broadcast_to(theta0, (nE, P)), m_q, es_q, cs_q)
        chk = {**chk, "autodiff_per_state": np.asarray(g_q).tolist()}
        store.save("grad_check", chk)
    g_auto, g_fd = np.asarray(chk["autodiff"]), np.asarray(chk["finite_difference"])
    rel = tn.relative_errors(g_auto, g_fd)
    grad_check = {name: float(rel[i]) for i, name in enumerate(tn.TUNED)}

    if args.check_only:
        out = {"grad_check": grad_check, "grad_check_detail": {"autodiff": chk["autodiff"],
               "finite_difference": chk["finite_difference"], "fd_step": chk["fd_step"],
               "dtype": "float64" if args.x64 else "float32"},
               "meta": meta(["train.tune"] + argv, seed=pool_seed, wall_s=time.time() - t0)}
        if args.states is not None:
            out["autodiff_per_state"] = chk["autodiff_per_state"]
        write_json(os.path.join(out_dir, "grad_check.json"), out)
        print("\n".join(f"{k:>14} autodiff {a_: .4e}  fd {f_: .4e}  rel {grad_check[k]:.3g}"
                        for k, a_, f_ in zip(tn.TUNED, g_auto, g_fd)))
        return 0

    opt = optax.adam(args.lr)
    # the gradient loop's checkpoint (orbax, every iteration): theta, Adam's state, every iterate, J, the finite
    # flags, the simulated steps; a cut-off call resumes at the next iteration with the same draws (each
    # iteration's pool states come from a generator of its own: default_rng([seed, 1, it]))
    iters = cfg["iters"]

    def loop_state(theta, st, n_iter):
        return {"theta": theta, "opt": jax.tree_util.tree_leaves(st), "iteration": np.asarray(0, np.int64),
                "thetas": np.zeros((n_iter + 1, P)), "trace": np.full(n_iter, np.nan),
                "finite": np.zeros((n_iter, nE)), "steps": np.asarray(0, np.int64), "first": np.zeros(P)}

    st0 = opt.init(theta0)

    def resume_loop(name, n_iter):
        """(checkpoint manager, theta, Adam state, the loop's records) of loop `name`: the latest checkpoint's, or
        a fresh start at theta0."""
        tmpl = loop_state(theta0, st0, n_iter)
        mngr = ocp.CheckpointManager(os.path.join(out_dir, "checkpoints", name),
                                     options=ocp.CheckpointManagerOptions(max_to_keep=2))
        theta, st, got = theta0, st0, tmpl
        if mngr.latest_step() is not None:
            try:
                got = mngr.restore(mngr.latest_step(), args=ocp.args.StandardRestore(tmpl))
            except Exception as e:
                raise tn.ConfigError(f"{out_dir}/checkpoints/{name} cannot be resumed ({type(e).__name__}: {e}); "
                                     "remove it to redo that loop") from None
            theta = jnp.asarray(got["theta"], fdt)
            st = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(st0), [jnp.asarray(x) for x in got["opt"]])
        ls = {k: np.array(v) for k, v in got.items() if k not in ("theta", "opt")}
        ls["thetas"][0] = np.asarray(theta0)
        return mngr, theta, st, ls

    def save_loop(mngr, it, theta, st, ls):
        ls["thetas"][it + 1] = np.asarray(theta)
        ls["iteration"] = np.asarray(it + 1, np.int64)
        mngr.save(it + 1, args=ocp.args.StandardSave({"theta": theta, "opt": jax.tree_util.tree_leaves(st), **ls}))
        mngr.wait_until_finished()

    mngr, theta, st, ls = resume_loop("gradient", iters)
    start = int(ls["iteration"])
    print(f"{_clock()}: gradient tuning ({iters} iterations x {nE} envs x {H:g} s; the reverse-mode compile takes "
          "several minutes on a 2-core CPU)" + (f", from iteration {start}" if start else "") + " ...",
          file=sys.stderr, flush=True)
    bar = Progress(iters, "gradient", unit="iter")
    bar.update(start)
    for it in range(start, iters):
        rng_i = np.random.default_rng([pool_seed, 1, it])
        idx = rng_i.choice(n_pool, nE, replace=nE > n_pool)
        es_i, cs_i, m_i = gather(idx, m_g, axes_g)
        th_i = jnp.broadcast_to(theta, (nE, P))
        if args.grad_sigma > 0:
            th_i = th_i + jnp.asarray(args.grad_sigma * rng_i.standard_normal((nE, P)), fdt)
        j, g = vg(th_i, m_i, es_i, cs_i)
        ok = np.all(np.isfinite(np.asarray(g)), axis=1) & np.isfinite(np.asarray(j))
        ls["finite"][it] = ok
        ls["steps"] += nE * physics_per_segment
        gm = jnp.asarray(np.asarray(g)[ok].mean(0) if ok.any() else np.zeros(P), fdt)
        if it == 0:
            ls["first"] = np.asarray(gm)
        upd, st = opt.update(gm, st, theta)
        theta = optax.apply_updates(theta, upd)
        ls["trace"][it] = float(np.asarray(j)[ok].mean()) if ok.any() else np.nan
        save_loop(mngr, it, theta, st, ls)
        bar.update(it + 1, f"J {ls['trace'][it]:.4f}")
    bar.close()
    trace = [None if not np.isfinite(x) else float(x) for x in ls["trace"]]
    finite = ls["finite"].astype(bool)
    grad_steps, g_first = int(ls["steps"]), ls["first"]
    keep = {max(1, round(iters * q)) for q in (0.25, 0.5, 0.75, 1.0)}
    snaps_g = {0: theta0, **{k: jnp.asarray(ls["thetas"][k], fdt) for k in sorted(keep)}}

    diag_steps = [0]

    def batches(thetas, idx, lanes):
        """(n real, thetas, pool indices) per call of `lanes` lanes, the last padded with repeats."""
        for s0 in range(0, len(idx), lanes):
            th, ix = list(thetas[s0:s0 + lanes]), list(idx[s0:s0 + lanes])
            n = len(ix)
            yield n, th + [th[-1]] * (lanes - n), ix + [ix[-1]] * (lanes - n)

    def j_eval(thetas, idx):
        """J of each (theta, pool state) pair, evaluation settings (forward), n_es lanes a call."""
        js = []
        for n, th, ix in batches(thetas, idx, n_es):
            es_r, cs_r, m_r = gather(ix, m_b, axes)
            pb = jax.vmap(tn.to_params, in_axes=(0, None))(jnp.stack(th).astype(fdt), p0)
            _, _, (rec, crec) = chunk(pb, m_r, es_r, cs_r)
            js.extend(np.asarray(tn.batch_objective(rec, crec))[:n].tolist())
        return np.asarray(js), int(np.ceil(len(idx) / n_es)) * n_es * physics_per_segment

    def j_reverse(thetas, idx):
        """The same with the reverse-mode settings (the function the gradient run descends), nE lanes a call;
        a diagnostic (its simulation counted in sim_steps.diagnostic)."""
        js = []
        for n, th, ix in batches(thetas, idx, nE):
            es_r, cs_r, m_r = gather(ix, m_g, axes_g)
            j, _ = vg(jnp.stack(th).astype(fdt), m_r, es_r, cs_r)
            js.extend(np.asarray(j)[:n].tolist())
            diag_steps[0] += nE * physics_per_segment
        return np.asarray(js)

    walk = int(round(sc.STAND_S * 50))  # the standing start's 50 Hz ticks: J is over the walk after it

    def trial_js(thetas, tset, seconds):
        """J over the walk of each (theta, trial) lane (tset: a TrialSet as long as thetas) run from the course
        start for `seconds` with the evaluation's settings, n_es lanes a call (the last padded with repeats): the
        held-out stage's rollouts and the whole-trial ES's."""
        js = []
        for s0 in range(0, len(thetas), n_es):
            rows = list(range(s0, min(len(thetas), s0 + n_es)))
            n = len(rows)
            rows += [rows[-1]] * (n_es - n)
            tsb = tset.take(rows)
            mh = cast(sc.course_model(env, tsb)[0])
            pb = jax.vmap(tn.to_params, in_axes=(0, None))(jnp.stack([thetas[r] for r in rows]).astype(fdt), p0)
            e_h, c_h = cast(init(pb, mh, *sc.trial_inputs(tsb)))
            recs = []
            for _ in range(int(round(seconds / H))):
                e_h, c_h, r = chunk(pb, mh, e_h, c_h)
                recs.append(r)
            rec, crec = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, axis=1), *recs)
            rec = jax.tree_util.tree_map(lambda x: x[:, walk:], rec)
            crec = {k: v[:, walk:] for k, v in crec.items()}
            js.extend(np.asarray(tn.batch_objective(rec, crec))[:n].tolist())
        return np.asarray(js)

    # 4. ES, evaluation settings (checkpointed like the gradient loop), at the gradient loop's simulated physics
    # steps unless --es-iters says otherwise. segment: every iteration's 2K + 1 candidates on one pool state;
    # trial: pair i on tuning trial i of the iteration (tuning.es_trial_plan), whole trials of pool_s seconds
    trial_es = args.es_objective == "trial"
    trial_s = float(cfg["pool_s"])
    es_chunks_trial = int(round(trial_s / H))  # a whole tuning trial's segments
    es_chunks = es_chunks_trial if trial_es else 1
    es_iters = args.es_iters or max(1, int(round(grad_steps / (n_es * es_chunks * physics_per_segment))))
    es_val = None
    trial_rs = args.rs_objective == "trial"
    if trial_es or trial_rs:  # the whole-trial plan: the ES's iteration trials (random search's too), validation
        k_es, val_rows, it_rows = tn.es_trial_plan(len(scen), k_per, cfg["es_pairs"], es_iters, cfg["val_states"])
        ets = sc.trial_set(scen, k_es, pool_ops, pool_seed)
        es_val = (ets, val_rows)
    es_opt = opt if args.es_lr is None else optax.adam(args.es_lr)
    mngr, theta, st, ls = resume_loop("es", es_iters)
    bar = Progress(es_iters, "ES" + (" (whole trials)" if trial_es else ""), unit="iter")
    bar.update(int(ls["iteration"]))
    for it in range(int(ls["iteration"]), es_iters):
        if trial_es:
            lanes = tn.es_pair_lanes(it_rows[it])
            fit = lambda c: trial_js(list(c), ets.take(lanes), trial_s)  # noqa: E731
        else:
            i = int(np.random.default_rng([pool_seed, 3, it]).integers(n_pool))
            fit = lambda c: j_eval(list(c), [i] * n_es)[0]  # noqa: E731
        gest, _, jv = tn.es_step(jax.random.fold_in(jax.random.PRNGKey(pool_seed), it), theta, args.sigma, fit,
                                 cfg["es_pairs"])
        ls["steps"] += n_es * es_chunks * physics_per_segment
        upd, st = es_opt.update(gest.astype(fdt), st, theta)
        theta = optax.apply_updates(theta, upd)
        # segment: the centre's J on the iteration's state; trial: the mean J of the 2K + 1 lanes over K trials
        ls["trace"][it] = float(np.mean(np.asarray(jv)) if trial_es else np.asarray(jv)[-1])
        save_loop(mngr, it, theta, st, ls)
        bar.update(it + 1, f"J {ls['trace'][it]:.4f}")
    bar.close()
    es_trace, es_steps = [float(x) for x in ls["trace"]], int(ls["steps"])
    keep_es = {max(1, round(es_iters * q)) for q in (0.25, 0.5, 0.75, 1.0)}
    snaps_es = {0: theta0, **{k: jnp.asarray(ls["thetas"][k], fdt) for k in sorted(keep_es)}}

    # 5. random search at the gradient loop's budget: candidates theta0 + rs_sigma N(0, I), each on nE pool states
    # drawn for it (the gradient iteration's share); its best RS_KEEP by their own J go to the same selection
    # (--rs-objective trial: all candidates on the same rs_trials whole tuning trials, the ES's iteration trials)
    rs_rows = np.asarray(it_rows).reshape(-1)[:args.rs_trials] if trial_rs else None
    rs_lanes = len(rs_rows) if trial_rs else nE
    rs_cost = es_chunks_trial * physics_per_segment if trial_rs else physics_per_segment  # one lane's steps
    n_rs = max(1, int(round(grad_steps / (rs_lanes * rs_cost))))
    cands = tn.random_candidates(np.asarray(theta0), args.rs_sigma, n_rs, pool_seed)
    rs_idx = None if trial_rs else np.random.default_rng([pool_seed, 4]).choice(n_pool, (n_rs, nE))  # their states
    rs = store.load("random_search") or {"j": []}
    per_call = max(1, n_es // rs_lanes)
    bar = Progress(n_rs, "random search" + (" (whole trials)" if trial_rs else ""), unit="candidate")
    bar.update(len(rs["j"]))
    for c0 in range(len(rs["j"]), n_rs, per_call):
        cs_ = list(range(c0, min(n_rs, c0 + per_call)))
        if trial_rs:
            js = trial_js([jnp.asarray(cands[c], fdt) for c in cs_ for _ in rs_rows],
                          ets.take(np.tile(rs_rows, len(cs_))), trial_s)
        else:
            js, _ = j_eval([jnp.asarray(cands[c], fdt) for c in cs_ for _ in range(nE)],
                           [int(v) for c in cs_ for v in rs_idx[c]])
        rs["j"] += np.asarray(js).reshape(len(cs_), rs_lanes).mean(1).tolist()
        store.save("random_search", rs)
        bar.update(len(rs["j"]))
    bar.close()
    # the lanes simulated (trial_js runs n_es lanes a call, the last padded)
    rs_steps = (int(np.ceil(n_rs * rs_lanes / n_es)) * n_es if trial_rs else n_rs * nE) * rs_cost
    order = np.argsort(np.asarray(rs["j"]))[:RS_KEEP]
    snaps_rs = {0: theta0, **{r + 1: jnp.asarray(cands[c], fdt) for r, c in enumerate(order)}}

    # model selection on tuning data: every snapshot (the nominal start among them) on --val-states fixed
    # pool states with the evaluation settings; a snapshot must beat the nominal start by SELECT_Z paired
    # standard errors (so a run whose steps do not help returns the nominal values). Its simulation is
    # counted in each method's budget.
    val = sorted({int(v) for v in np.linspace(0, n_pool - 1, cfg["val_states"])})

    def select(snaps, trials=None):
        """The selection on the validation pool states, or (trials: (TrialSet, rows), the whole-trial ES's) on
        those tuning trials from the course start."""
        keys = list(snaps)
        if trials is None:
            nv, what = len(val), "states"
            slots = [(k, v) for k in keys for v in val]
            js, steps = j_eval([snaps[k] for k, _ in slots], [v for _, v in slots])
        else:
            (tset, rows), what = trials, "whole tuning trials"
            nv = len(rows)
            js = trial_js([snaps[k] for k in keys for _ in rows], tset.take([r for _ in keys for r in rows]), trial_s)
            steps = int(np.ceil(len(keys) * nv / n_es)) * n_es * es_chunks_trial * physics_per_segment
        per_state = {k: js[i * nv:(i + 1) * nv] for i, k in enumerate(keys)}
        per = {k: float(v.mean()) for k, v in per_state.items()}
        # paired against the nominal start on the same states: mean change of J and its standard error
        d = {k: per_state[k] - per_state[0] for k in per_state if k != 0}
        se = {k: float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("inf") for k, v in d.items()}
        cands_ = [k for k in d if per[k] - per[0] + SELECT_Z * se[k] < 0.0]
        best = min(cands_, key=per.get) if cands_ else 0
        sel = {"validation_objective": {str(k): v for k, v in per.items()}, "chosen_iteration": best,
               "validation_se_vs_nominal": {str(k): v for k, v in se.items()},
               "rule": f"the lowest mean J among the snapshots whose mean paired change against the nominal start, "
                       f"plus {SELECT_Z:g} standard errors over the {nv} {what}, is below 0; else the nominal start",
               "snapshots": {str(k): tn.tuned_values(v) for k, v in snaps.items()}}
        if args.diagnose and trials is None:  # if J fell here but not above, the steps would be right and not transfer
            jr = j_reverse([snaps[k] for k, _ in slots], [v for _, v in slots])
            sel["validation_objective_reverse_mode"] = {
                str(k): float(jr[i * len(val):(i + 1) * len(val)].mean()) for i, k in enumerate(keys)}
        return sel, steps

    def line_scan(direction, steps):
        """Paired changes of J along theta0 + s d on every pool state, evaluation settings (forward) and on
        the validation states with the reverse-mode settings, beside the first-order prediction s g.d."""
        pts = [(s_, i) for s_ in steps for i in range(n_pool)]
        js, n_steps = j_eval([theta0 + s_ * direction for s_, _ in pts], [i for _, i in pts])
        diag_steps[0] += n_steps
        pts_g = [(s_, v) for s_ in steps for v in val]
        jg = j_reverse([theta0 + s_ * direction for s_, _ in pts_g], [v for _, v in pts_g])
        J = js.reshape(len(steps), n_pool)
        d_eval = J - J[0]
        Jg = jg.reshape(len(steps), len(val))
        slope = float(np.dot(g_first, np.asarray(direction)))
        return {"steps": list(map(float, steps)), "predicted_delta": [s_ * slope for s_ in steps],
                "delta_eval_mean": d_eval.mean(1).tolist(),
                "delta_eval_sem": (d_eval.std(1, ddof=1) / np.sqrt(n_pool)).tolist(),
                "delta_eval_fraction_up": (d_eval > 0).mean(1).tolist(),
                "delta_reverse_mode_mean": (Jg - Jg[0]).mean(1).tolist(), "pool_states": n_pool,
                "reverse_mode_states": len(val)}

    diagnostics = None
    if args.diagnose:
        print(f"{_clock()}: line scans along the first step's directions (--diagnose) ...", file=sys.stderr, flush=True)
        steps = np.asarray([0.0, 0.01, 0.03, 0.1, 0.3])
        gn = g_first / (np.linalg.norm(g_first) + 1e-30)
        diagnostics = {"gradient_first": np.asarray(g_first).tolist(),
                       "along_minus_gradient": line_scan(-jnp.asarray(gn, fdt), steps),  # unit length
                       "along_minus_sign": line_scan(-jnp.asarray(np.sign(g_first), fdt), steps)}  # Adam's first step

    print(f"{_clock()}: selecting among snapshots on tuning validation states ...", file=sys.stderr, flush=True)
    sels = store.load("selection") or {}
    if sels.get("val_states") != len(val):  # (a resumed run selecting on other states selects again)
        sels = {"val_states": len(val)}
    for name, snaps in (("gradient", snaps_g), ("es", snaps_es), ("random_search", snaps_rs)):
        if name not in sels:
            whole = (name == "es" and trial_es) or (name == "random_search" and trial_rs)
            sels[name], sels[name + "_steps"] = select(snaps, es_val if whole else None)
            store.save("selection", sels)
    theta_g = snaps_g[sels["gradient"]["chosen_iteration"]]
    theta_es = snaps_es[sels["es"]["chosen_iteration"]]
    theta_rs = snaps_rs[sels["random_search"]["chosen_iteration"]]
    grad_steps += sels["gradient_steps"]
    es_steps += sels["es_steps"]
    rs_steps += sels["random_search_steps"]

    # 6. held-out: every set from the course start, evaluation settings, on the held-out operators (or operator K)
    nh = cfg["heldout_trials"]
    sets = {"nominal": theta0, "gradient": theta_g, "es": theta_es, "random_search": theta_rs}
    if theta_pop is not None:
        sets["population"] = theta_pop
    print(f"{_clock()}: held-out rollouts ({nh} trials x {len(sets)} parameter sets x {cfg['heldout_s']:g} s) ...",
          file=sys.stderr, flush=True)
    hts = sc.trial_set(scen, int(np.ceil(nh / len(scen))), held_ops, HELDOUT_SEED)
    hts = hts.take(np.arange(nh) % len(hts))
    # what the held-out stage was run with: a resumed run under other trials, length or chosen sets runs it again
    held_key = json.loads(json.dumps({"trials": nh, "seconds": cfg["heldout_s"],
                                      "sets": {k: np.asarray(v, np.float64).tolist() for k, v in sets.items()}}))
    held = store.load("heldout")
    if held is None or not tn.same_heldout_key(held.get("key"), held_key):
        held = {"trials_done": 0, "J": {k: [] for k in sets}, "key": held_key}
    per_batch = max(1, n_es // len(sets))
    bar = Progress(int(np.ceil(nh / per_batch)), "held-out", unit="batch")
    bar.update(int(np.ceil(held["trials_done"] / per_batch)))
    for s in range(held["trials_done"], nh, per_batch):
        tr = list(range(s, min(nh, s + per_batch)))
        slots = [(name, t) for name in sets for t in tr]  # each parameter set on each trial of this batch
        j = trial_js([sets[n] for n, _ in slots], hts.take([t for _, t in slots]), cfg["heldout_s"])
        seen = set()
        for q, (name, t) in enumerate(slots):
            if (name, t) not in seen:
                seen.add((name, t))
                held["J"][name].append(float(j[q]))
        held["trials_done"] = tr[-1] + 1
        store.save("heldout", held)
        bar.update(int(np.ceil(held["trials_done"] / per_batch)))
    bar.close()
    obj_h = held["J"]

    # 7. the float64 check's answer (the child ran beside the loops)
    x64, cosine = None, None
    if args.x64_check == "on":
        x64 = store.load("grad_check_x64")
        if x64 is None:
            rc = child.wait() if child is not None else None
            path = os.path.join(x64_dir, "grad_check.json")
            if rc == 0 and os.path.isfile(path):
                with open(path) as f:
                    c64 = json.load(f)
                d = c64["grad_check_detail"]
                x64 = {**tn.x64_check_summary(d["autodiff"], d["finite_difference"], d["fd_step"]),
                       "autodiff_per_state": c64["autodiff_per_state"]}
                store.save("grad_check_x64", x64)
            else:
                x64 = {"error": f"the float64 check's child process ended with {rc}; its log: "
                                f"{os.path.join(out_dir, 'x64_check.log')}"}
        if "error" not in x64:
            cosine = tn.gradient_cosines(chk["autodiff_per_state"], x64["autodiff_per_state"])

    mean = lambda v: float(np.mean(v))  # noqa: E731
    p_nom = sh.shared_params("Ours", model)  # as stored (float32): the values written for the nominal start

    def nat(th):  # the nominal start exactly (tn.params_values), any other theta through its mapping
        return tn.params_values(p_nom) if th is theta0 else tn.tuned_values(th)
    summ = tn.heldout_summary(obj_h)
    if theta_pop is not None:
        for k in ("gradient", "es", "random_search"):  # each personal set against the population's, paired
            summ[f"{k}_minus_population"] = tn.paired_j_diff(obj_h[k], obj_h["population"])
    res = {
        "objective_trace": trace,
        "tuned": nat(theta_g), "nominal": nat(theta0),
        "checks": {"grad_check": "float32: autodiff against central differences (step --fd-step) of the same "
                                 "float32 function on one check state; noise-limited, a smoke check",
                   "grad_check_x64": "float64 (a child process on the same check state): autodiff against central "
                                     "differences at --x64-fd-step, relative error per parameter against "
                                     f"{tn.X64_REL_TOL:g}",
                   "grad_cosine_f32_f64": f"the cosine between this run's float32 gradients and the float64 ones on the "
                                          f"same {nE} check states, per parameter group (pass: >= {tn.COSINE_MIN:g}) "
                                          "and per parameter; mean_gradient: the cosine of the two means over the "
                                          "states (the direction a tuner descends) and each parameter's two means "
                                          "with the paired difference's standard error"},
        "grad_check": grad_check,
        "grad_check_detail": {"autodiff": g_auto.tolist(), "finite_difference": g_fd.tolist(), "fd_step": args.fd_step,
                              "dtype": "float64" if args.x64 else "float32",
                              "autodiff_per_state": chk["autodiff_per_state"]},
        **({"grad_check_x64": x64} if x64 is not None else {}),
        **({"grad_cosine_f32_f64": cosine} if cosine is not None else {}),
        "finite_fraction": float(finite.mean()),
        "selection": sels["gradient"],
        "objective_nominal_heldout": mean(obj_h["nominal"]),
        "objective_tuned_heldout": mean(obj_h["gradient"]),
        "heldout_per_trial": obj_h,
        "heldout_summary": summ,
        "es": {"objective_trace": es_trace, "tuned": nat(theta_es), "iterations": es_iters, "pairs": cfg["es_pairs"],
               "sigma": args.sigma, "objective": args.es_objective, "lr": args.es_lr or args.lr,
               "objective_trace_is": ("the mean J of each iteration's 2K + 1 candidates, pair i on tuning trial i "
                                      f"(whole trials of {trial_s:g} s from the course start)" if trial_es else
                                      "the centre's J on the iteration's pool state (H-second segments)"),
               "objective_tuned_heldout": mean(obj_h["es"]), "selection": sels["es"],
               "objective_nominal_heldout": mean(obj_h["nominal"])},
        "random_search": {"tuned": nat(theta_rs), "candidates": n_rs, "objective": args.rs_objective,
                          **({"trials_per_candidate": rs_lanes} if trial_rs else {"states_per_candidate": nE}),
                          "sigma": args.rs_sigma, "candidate_objective": rs["j"],
                          "objective_tuned_heldout": mean(obj_h["random_search"]), "selection": sels["random_search"]},
        **({"population": {"from": recorded_path(args.population), "set": args.population_set, "tuned": nat(theta_pop),
                           "objective_heldout": mean(obj_h["population"])}} if theta_pop is not None else {}),
        "sim_steps": {"gradient": int(grad_steps), "es": int(es_steps), "random_search": int(rs_steps),
                      "diagnostic": int(diag_steps[0])},
        **({"diagnostics": diagnostics} if diagnostics is not None else {}),
        "settings": {"horizon_s": H, "iters": iters, "envs": nE, "lr": args.lr, "pool_states": n_pool,
                     "grad_sigma": args.grad_sigma, "operator": args.operator, "pool_operators": list(pool_ops),
                     "heldout_operators": list(held_ops),
                     "grad_solver_iterations": tn.GRAD_SOLVER_ITERATIONS, "eval_solver_iterations":
                     int(env.cfg.terrain.solver_iterations), "heldout_trials": nh, "heldout_s": cfg["heldout_s"], "val_states": len(val),
                     "objective_weights": tn.OBJECTIVE_WEIGHTS, "tune_seed": pool_seed, "heldout_seed": HELDOUT_SEED},
        "units": {"objective": "1 (J, uasc_jax.tuning)", "k_a": "m/s per N", "lambda_sigma": "s^2/m^2",
                  "beta": "1 per 50 Hz tick", "sim_steps": "physics steps (500 Hz) simulated forward"},
    }
    res["meta"] = meta(["train.tune"] + argv, seed=pool_seed, wall_s=time.time() - t0, quick=bool(args.quick),
                       resumed=bool(store.resumed))
    write_json(os.path.join(out_dir, "tune.json"), res)
    _plot(os.path.join(out_dir, "tune.png"), res)
    print(_summary(res))
    print(f"wrote {os.path.join(out_dir, 'tune.json')} ({res['meta']['wall_s']:.0f} s)", file=sys.stderr)
    if x64 is not None and "error" in x64:
        print(f"{_clock()}: {x64['error']}", file=sys.stderr)
        return 1
    return 0


def _compile_report(out_dir, argv, warm, n_envs, remat, t0, grad_path="scan", pieces=None) -> int:
    """--compile-only: waits for the reverse-mode compile started by `reverse_mode_function` (or
    `tickwise_function`) and writes DIR/compile.json (its trace-and-lower and XLA seconds, the lowered programs'
    size, the XLA flags; `pieces` {piece: XLA s} for --grad-path ticks)."""
    from uasc_jax.cli import meta, write_json

    w = warm()
    if w is None:
        raise ValueError("--compile-only: on several devices the function compiles at its first call; run it on one")
    lower_s, total_s, lowered = w
    progs = lowered if isinstance(lowered, dict) else {"reverse_mode": lowered}
    chars = {k: len(v.as_text()) for k, v in progs.items()}  # only here: a tuning run never prints its programs
    n_chars = sum(chars.values())
    rep = {"lower_s": round(lower_s, 1), "xla_s": round(total_s - lower_s, 1), "total_s": round(total_s, 1),
           "stablehlo_chars": n_chars, "envs": n_envs, "remat": remat, "grad_path": grad_path,
           "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "meta": meta(["train.tune"] + list(argv), wall_s=round(time.time() - t0, 1))}
    if pieces is not None:
        rep["pieces"] = {k: {"xla_s": v, "stablehlo_chars": chars.get(k)} for k, v in pieces.items()}
    write_json(os.path.join(out_dir, "compile.json"), rep)
    print(f"{_clock()}: compile only: traced and lowered in {lower_s:.0f} s ({n_chars} characters of StableHLO), XLA "
          f"{total_s - lower_s:.0f} s; wrote {os.path.join(out_dir, 'compile.json')}", file=sys.stderr, flush=True)
    return 0


def reverse_mode_function(objective, axes_m, example):
    """(vg, warm): vg(theta [n, P], m, es, cs) -> (J [n], dJ/dtheta [n, P]), the per-environment value and
    gradient of objective(theta, m, es, cs) (its start states given tangents,
    `rollout.value_and_grad_with_state_tangents`), jitted and vmapped over the environments (m along `axes_m`),
    sharded over several devices; and warm(), which waits for vg's trace and compile on `example` (arguments of
    the shapes and dtypes it will be called with), started in a thread now, and returns (seconds to the lowered
    program, seconds to the executable, the `jax.stages.Lowered` program), or None where nothing was
    started (example None, or several devices: vg then compiles at its first call). The same process's later
    calls of vg on those shapes reuse that executable, and the persistent compilation cache keeps it for the next
    process."""
    import jax

    from uasc_jax import sharding as shd
    from uasc_jax.rollout import value_and_grad_with_state_tangents

    f = jax.jit(jax.vmap(value_and_grad_with_state_tangents(objective, (2, 3)), in_axes=(0, axes_m, 0, 0)))
    vg = shd.sharded(f, (0, axes_m, 0, 0))
    if vg is not f or example is None:
        return vg, lambda: None
    warm_all = _compile_in_thread(lambda: {"reverse_mode": f.lower(*example)})

    def warm():
        lower_s, s, lowered = warm_all()
        return lower_s, s, lowered["reverse_mode"]

    return vg, warm


def tickwise_function(tw, example):
    """(vg, warm) as `reverse_mode_function`'s, for `--grad-path ticks`: vg is `rollout.TickwiseGrad` `tw` (reverse
    mode a 50 Hz tick at a time) and warm() waits for its five programs, lowered and compiled in a thread on
    `example`'s shapes, and returns (seconds to the last lowered program, seconds to the last executable,
    {piece: Lowered}) with each piece's XLA seconds in `tw.compile_s` ({piece: s}). One device only."""
    import jax

    if len(jax.devices()) > 1:
        raise ValueError("--grad-path ticks runs on one device (its pieces are not sharded)")
    if example is None:
        return tw, lambda: None
    tw.compile_s = {}
    return tw, _compile_in_thread(lambda: tw.lower(*example), tw.compile_s)


def _compile_in_thread(lower_all, piece_s=None):
    """Starts a thread that lowers the programs `lower_all()` returns ({name: Lowered}) and compiles each; returns
    warm(), which waits for it and gives (seconds to the lowered programs, seconds to the executables, {name:
    Lowered}) or re-raises the thread's error. piece_s, a dict, gets {name: XLA s}."""
    import threading

    box = {}

    def work():
        t = time.time()
        try:
            lowered = lower_all()
            box["lower_s"] = time.time() - t
            # told now: a call cut off in the XLA compile that follows still says how long the trace took
            print(f"{_clock()}: the reverse-mode function traced and lowered in {box['lower_s']:.0f} s; XLA compiles it "
                  "...", file=sys.stderr, flush=True)
            for name, low in lowered.items():
                t1 = time.time()
                low.compile()
                if piece_s is not None:
                    piece_s[name] = round(time.time() - t1, 1)
                if len(lowered) > 1:  # a call cut off in the compile still says which pieces are done
                    print(f"{_clock()}: {name} compiled in {time.time() - t1:.0f} s", file=sys.stderr, flush=True)
            box["s"], box["lowered"] = time.time() - t, lowered
        except BaseException as e:  # re-raised by warm() in the caller's thread
            box["error"] = e

    th = threading.Thread(target=work, name="reverse-mode compile", daemon=True)
    th.start()

    def warm():
        th.join()
        if "error" in box:
            raise box["error"]
        return box["lower_s"], box["s"], box["lowered"]

    return warm


def _summary(r) -> str:
    rs = r.get("random_search")
    lines = [f"{'parameter':>14} {'nominal':>10} {'gradient':>10} {'ES':>10} {'random':>10} {'f32 check':>10} "
             f"{'f64 check':>10} {'cos f32/64':>10}"]
    flat = lambda d: dict(zip(r["grad_check"], d["risk_weights"] + [d[k] for k in list(d)[1:]]))  # noqa: E731
    nom, gr, es = flat(r["nominal"]), flat(r["tuned"]), flat(r["es"]["tuned"])
    rnd = flat(rs["tuned"]) if rs else {}
    x64 = (r.get("grad_check_x64") or {}).get("relative_error", {})
    cos = (r.get("grad_cosine_f32_f64") or {}).get("per_parameter", {})
    fmt = lambda v, f: f"{v:{f}}" if v is not None else "-"  # noqa: E731
    for k in r["grad_check"]:
        lines.append(f"{k:>14} {nom[k]:10.4g} {gr[k]:10.4g} {es[k]:10.4g} {fmt(rnd.get(k), '10.4g'):>10} "
                     f"{r['grad_check'][k]:10.3g} {fmt(x64.get(k), '10.3g'):>10} {fmt(cos.get(k), '10.3f'):>10}")
    groups = (r.get("grad_cosine_f32_f64") or {}).get("groups")
    if groups:
        lines.append("f32/f64 gradient cosine by group: " + ", ".join(f"{g} {fmt(c, '.3f')}" for g, c in groups.items()))
    mg = (r.get("grad_cosine_f32_f64") or {}).get("mean_gradient")
    if mg:
        lines.append(f"f32/f64 cosine of the mean gradients: {fmt(mg['cosine'], '.4f')} ("
                     + ", ".join(f"{g} {fmt(c, '.4f')}" for g, c in mg["groups"].items()) + ")")
    hs = r.get("heldout_summary", {})
    for k in ("gradient_minus_nominal", "es_minus_nominal", "random_search_minus_nominal", "gradient_minus_population",
              "es_minus_population", "random_search_minus_population"):
        if k in hs and hs[k]["ci"][0] is not None:
            lines.append(f"held-out J {k.replace('_', ' ')}: {hs[k]['diff']:+.4f} [{hs[k]['ci'][0]:+.4f}, "
                         f"{hs[k]['ci'][1]:+.4f}] ({hs['nominal']['n']} trials)")
    lines.append(f"held-out J: nominal {r['objective_nominal_heldout']:.4f}, gradient {r['objective_tuned_heldout']:.4f}, "
                 f"ES {r['es']['objective_tuned_heldout']:.4f}"
                 + (f", random search {rs['objective_tuned_heldout']:.4f}" if rs else "")
                 + f"; finite gradients {100 * r['finite_fraction']:.1f} %; sim steps gradient "
                 f"{r['sim_steps']['gradient']:,} ES {r['sim_steps']['es']:,}"
                 + (f" random search {r['sim_steps']['random_search']:,}" if rs else ""))
    return "\n".join(lines)


def _plot(path, r):
    from uasc_jax.cli import pyplot

    plt = pyplot(path)
    if plt is None:
        return
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(range(1, len(r["objective_trace"]) + 1), r["objective_trace"], "o-", label="gradient (per-iteration J)")
    n = len(r["objective_trace"])
    es = r["es"]["objective_trace"]
    if es:
        whole = r["es"].get("objective") == "trial"
        ax[0].plot([n * (i + 1) / len(es) for i in range(len(es))], es, "s-",
                   label="ES mean J, whole tuning trials" if whole else "ES centre J (same sim budget)")
    ax[0].set(xlabel="gradient iteration (ES: its iterations over the same range)", ylabel="J on the iteration's segments",
              title="tuning objective")
    ax[0].legend(fontsize=8)
    names = ["nominal", "gradient", "es"]
    vals = [r["objective_nominal_heldout"], r["objective_tuned_heldout"], r["es"]["objective_tuned_heldout"]]
    if "random_search" in r:
        names.append("random search")
        vals.append(r["random_search"]["objective_tuned_heldout"])
    hs = r.get("heldout_summary", {})
    keys = ["nominal", "gradient", "es", "random_search"][:len(names)]
    ci = [hs.get(k, {}).get("ci") or [None, None] for k in keys]
    yerr = None
    if all(c[0] is not None for c in ci):  # the bootstrap interval of each set's mean over the held-out trials
        yerr = [[v - c[0] for v, c in zip(vals, ci)], [c[1] - v for v, c in zip(vals, ci)]]
    ax[1].bar(names, vals, yerr=yerr, capsize=4, color=["gray", "tab:blue", "tab:orange", "tab:green"][:len(names)])
    nh = hs.get("nominal", {}).get("n")
    ax[1].set(ylabel="held-out J (walk, evaluation settings)",
              title="held-out operators and seeds" + (f" ({nh} trials, 95 % interval)" if nh else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
