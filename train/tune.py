"""Gradient-based end-to-end tuning of the risk weights and lambda gains through the simulator, with an
evolution-strategies run at the same simulation budget as the gradient-free reference.

    python -m train.tune --out DIR [--quick] [--iters N] [--envs N] [--horizon-s H] [--lr LR]
                         [--es-pairs K] [--sigma S] [--heldout-trials N] [--heldout-s T] [--x64] [--diagnose]

Tuned (`uasc_jax.tuning`): the five risk weights of eq. (21) (a softmax keeps them on the simplex),
lambda_H and lambda_sigma (eq. 16), lambda_delta (eq. 26), the filter beta (eq. 24) and the
admittance compliance k_a (eq. 40), of Ours. The objective J (`tuning.segment_objective`): a smooth
peak force, foot slip speed, tracking error and a smooth surrogate of the margin and force failure
rules, over H-second closed-loop segments.

1. A pool of start states: a forward rollout of the nominal controller on the course, training
   operators (0-7) and the tuning seed (777, never an evaluation seed), cut every H seconds after the
   standing start.
2. Gradient tuning (optax Adam): each iteration differentiates J over H seconds from `--envs` pool
   states (MJX reverse mode with one solver iteration and the smooth foothold choice; per-environment
   gradients, the non-finite ones dropped and counted), an orbax checkpoint of theta and the
   optimiser state every iteration (DIR/checkpoints). `--grad-sigma S`: each environment's gradient at
   theta + S N(0, I), the first-order estimate of the gradient of the Gaussian-smoothed objective.
3. The gradient check (run first): on one pool state, the autodiff gradient of J against central
   finite differences of the same function (step `--fd-step` in theta), relative error per parameter
   (|g_auto - g_fd| / max(|g_fd|, 1e-3 max|g_fd|)). `--x64 --check-only` runs it alone in float64
   (DIR/grad_check.json); float32 differences of a 1 s contact-rich rollout are noise-limited.
4. ES (antithetic, `tuning.es_step`) with Adam on its estimate, on the evaluation's own physics and
   foothold settings, at the same number of simulated physics steps as the gradient run.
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
6. Held-out: nominal, gradient-tuned and ES-tuned parameters run `--heldout-s` seconds from the course
   start on held-out operators (8, 9) and seed 778 (not tuning trials), evaluation settings; J over the
   walk (after the standing start) for each.

Writes DIR/tune.json (`objective_trace`, `tuned`, `nominal`, `grad_check`, `finite_fraction`,
`objective_nominal_heldout`, `objective_tuned_heldout`, `heldout_summary` {set: J's mean with its interval over the
held-out trials; gradient_minus_nominal, es_minus_nominal: paired differences with interval and p}, `es` {the same
for the ES run}, `sim_steps`
{"gradient": n, "es": n}, `meta`), DIR/tune.png, and DIR/checkpoints/. `eval/evaluate.py --params DIR`
and `eval/export.py --tuned DIR` take the tuned values. `--quick`: a CPU run of about 10 minutes.
"""

from __future__ import annotations

import math
import os
import sys
import time

QUICK = dict(iters=10, envs=3, es_pairs=4, heldout_trials=3, heldout_s=4.0, pool_s=4.0)
FULL = dict(iters=30, envs=3, es_pairs=4, heldout_trials=6, heldout_s=8.0, pool_s=8.0)
TUNE_SEED = 777
HELDOUT_SEED = 778
VAL_STATES = 9  # pool states of the snapshot selection
SELECT_Z = 2.0  # a snapshot replaces the nominal start only if its paired gain exceeds SELECT_Z standard errors


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from uasc_jax.cli import parser

    ap = parser("train.tune", __doc__)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--quick", action="store_true", help="CPU-sized: 10 iterations, 3 envs, 4 s held-out rollouts")
    ap.add_argument("--iters", type=int, default=None, help="gradient iterations (default 30; quick 10)")
    ap.add_argument("--envs", type=int, default=None, help="environments per gradient iteration (default 3)")
    ap.add_argument("--horizon-s", type=float, default=1.0, help="truncated horizon of a segment (s, default 1)")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam step size in theta (default 0.05)")
    ap.add_argument("--es-pairs", type=int, default=None, help="ES antithetic pairs per iteration (default 4)")
    ap.add_argument("--sigma", type=float, default=0.1, help="ES perturbation scale in theta (default 0.1)")
    ap.add_argument("--fd-step", type=float, default=0.05, help="finite-difference step in theta (default 0.05)")
    ap.add_argument("--heldout-trials", type=int, default=None, help="held-out trials (default 6; quick 3)")
    ap.add_argument("--heldout-s", type=float, default=None, help="held-out rollout length (s, default 8; quick 4)")
    ap.add_argument("--x64", action="store_true", help="float64 throughout (the gradient check's precision)")
    ap.add_argument("--check-only", action="store_true",
                    help="only the gradient check (DIR/grad_check.json): with --x64, the float64 check")
    ap.add_argument("--grad-sigma", type=float, default=0.0,
                    help="gradient run: each environment's gradient at theta + grad_sigma x N(0, I) (the first-order "
                         "estimate of the Gaussian-smoothed objective's gradient; default 0: at theta)")
    ap.add_argument("--diagnose", action="store_true",
                    help="also: the snapshots' J on the reverse-mode settings, and J along the first step's "
                         "directions on every pool state against the gradient's prediction (`diagnostics`)")
    args = ap.parse_args(argv)
    base = QUICK if args.quick else FULL
    cfg = {k: (getattr(args, k) if getattr(args, k, None) is not None else v) for k, v in base.items()}
    for k in ("iters", "envs", "es_pairs", "heldout_trials"):
        if int(cfg[k]) < 1:
            raise ValueError(f"--{k.replace('_', '-')} {cfg[k]} must be >= 1")
    H = float(args.horizon_s)
    if H <= 0 or abs(H * 10 - round(H * 10)) > 1e-9:
        raise ValueError(f"--horizon-s {H}: expected a positive multiple of the 0.1 s map period")
    if not (args.grad_sigma >= 0 and math.isfinite(args.grad_sigma)):
        raise ValueError(f"--grad-sigma {args.grad_sigma} must be a finite number >= 0")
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
    from uasc_jax.cli import Progress, meta, write_json
    from uasc_jax.config import TerrainConfig
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol
    from uasc_jax.evaluation import scenarios as sc
    from uasc_jax.intent_data import TEST_OPERATORS, TRAIN_OPERATORS
    from uasc_jax.models import checkpoint as ck
    from uasc_jax.rollout import rollout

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
    P = theta0.shape[0]
    n_es = 2 * cfg["es_pairs"] + 1  # the forward batch: ES members, FD points, held-out configurations
    ticks = int(round(H * 10))
    env = sc.course_env(H)  # the evaluation's settings
    env_g = sc.course_env(H, terrain=TerrainConfig(solver_iterations=tn.GRAD_SOLVER_ITERATIONS))
    ctrl = sh.SharedController(env)
    ctrl_g = sh.SharedController(env_g, smooth=True)
    physics_per_segment = ticks * env.cfg.rates.physics_per_map

    # 1. pool of start states (forward, nominal, training operators, tuning seed): n_es trials
    scen = list(sc.SCENARIOS)
    k_per = int(np.ceil(n_es / len(scen)))
    ts = sc.trial_set(scen, k_per, TRAIN_OPERATORS, TUNE_SEED).take(np.arange(n_es) % (k_per * len(scen)))
    m_b, axes = sc.course_model(env, ts)
    m_g, axes_g = sc.course_model(env_g, ts)
    m_b, m_g = cast(m_b), cast(m_g)
    init, chunk = protocol.make_chunk_fns(env, ctrl, axes, ticks)
    # several devices: the env axis of every batched call over them (uasc_jax.sharding)
    init, chunk = shd.sharded(init, (0, axes, 0, 0, 0, 0)), shd.sharded(chunk, (0, axes, 0, 0))
    params_nom = sh.stack_params([p0] * n_es)
    n_pool_chunks = int(round(cfg["pool_s"] / H))
    print(f"tune: pool of start states ({n_es} trials x {cfg['pool_s']:g} s, forward; compiles first) ...",
          file=sys.stderr, flush=True)
    bar = Progress(n_pool_chunks, "pool", unit="segment")
    es_s, cs_s = cast(init(params_nom, m_b, *sc.trial_inputs(ts)))
    pool = []
    for k in range(n_pool_chunks):
        es_s, cs_s, _ = chunk(params_nom, m_b, es_s, cs_s)
        if (k + 1) * H >= sc.STAND_S and (k + 1) * H <= cfg["pool_s"] - H + 1e-9:
            pool.append((es_s, cs_s))
        bar.update(k + 1)
    bar.close()
    n_pool = len(pool) * n_es
    pool_idx = lambda i: (int(i) // n_es, int(i) % n_es)  # noqa: E731

    def gather(idx, m_src, ax):
        """States and models of the pool entries idx (a list of flat indices)."""
        es_l, cs_l = [], []
        for i in idx:
            c, e = pool_idx(i)
            es_l.append(tn.take_envs(pool[c][0], [e]))
            cs_l.append(tn.take_envs(pool[c][1], [e]))
        cat = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *xs)  # noqa: E731
        envs = [pool_idx(i)[1] for i in idx]
        return cat(es_l), cat(cs_l), tn.take_envs(m_src, envs, ax)

    # 2. gradient tuning
    def env_objective(theta, m, es, cs):
        p = tn.to_params(theta, p0)
        _, _, (rec, crec) = rollout(env_g, ctrl_g, p, m, es, ticks, cs=cs)
        return tn.segment_objective(rec, crec)

    vg = shd.sharded(jax.jit(jax.vmap(jax.value_and_grad(env_objective), in_axes=(0, axes_g, 0, 0))), (0, axes_g, 0, 0))
    nE = cfg["envs"]
    # 3. (first) the gradient check on the first pool state, the same function (reverse-mode settings)
    print("tune: gradient check (central differences of the same function) ...", file=sys.stderr, flush=True)
    es_c, cs_c, m_c = gather([0] * nE, m_g, axes_g)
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

    _, g_fd = tn.central_differences(fd_values, theta0, args.fd_step)
    g_fd = np.asarray(g_fd)
    scale = np.maximum(np.abs(g_fd), 1e-3 * np.max(np.abs(g_fd)) + 1e-12)
    rel = np.abs(g_auto - g_fd) / scale
    grad_check = {name: float(rel[i]) for i, name in enumerate(tn.TUNED)}

    if args.check_only:
        chk = {"grad_check": grad_check, "grad_check_detail": {"autodiff": g_auto.tolist(), "finite_difference": g_fd.tolist(),
               "fd_step": args.fd_step, "dtype": "float64" if args.x64 else "float32"},
               "meta": meta(["train.tune"] + argv, seed=TUNE_SEED, wall_s=time.time() - t0)}
        write_json(os.path.join(out_dir, "grad_check.json"), chk)
        print("\n".join(f"{k:>14} autodiff {a_: .4e}  fd {f_: .4e}  rel {grad_check[k]:.3g}"
                        for k, a_, f_ in zip(tn.TUNED, g_auto, g_fd)))
        return 0

    opt = optax.adam(args.lr)
    rng = np.random.default_rng(TUNE_SEED)
    theta = theta0
    st = opt.init(theta)
    ckptr = ocp.StandardCheckpointer()
    ck_dir = os.path.join(out_dir, "checkpoints")
    trace, finite, grad_steps = [], [], 0
    print(f"tune: gradient tuning ({cfg['iters']} iterations x {nE} envs x {H:g} s; the reverse-mode compile takes "
          "several minutes on a 2-core CPU) ...", file=sys.stderr, flush=True)
    bar = Progress(cfg["iters"], "gradient", unit="iter")
    snaps_g = {0: theta0}
    keep = {max(1, round(cfg["iters"] * q)) for q in (0.25, 0.5, 0.75, 1.0)}
    for it in range(cfg["iters"]):
        idx = rng.choice(n_pool, nE, replace=nE > n_pool)
        es_i, cs_i, m_i = gather(idx, m_g, axes_g)
        th_i = jnp.broadcast_to(theta, (nE, P))
        if args.grad_sigma > 0:
            th_i = th_i + jnp.asarray(args.grad_sigma * rng.standard_normal((nE, P)), fdt)
        j, g = vg(th_i, m_i, es_i, cs_i)
        ok = np.all(np.isfinite(np.asarray(g)), axis=1) & np.isfinite(np.asarray(j))
        finite.append(ok)
        grad_steps += nE * physics_per_segment
        gm = jnp.asarray(np.asarray(g)[ok].mean(0) if ok.any() else np.zeros(P), fdt)
        if it == 0:
            g_first = np.asarray(gm)
        upd, st = opt.update(gm, st, theta)
        theta = optax.apply_updates(theta, upd)
        trace.append(float(np.asarray(j)[ok].mean()) if ok.any() else None)
        ckptr.save(os.path.join(ck_dir, f"step_{it + 1:04d}"), {"theta": theta, "opt_state": st, "iteration": it + 1},
                   force=True)
        bar.update(it + 1, f"J {trace[-1]:.4f}" if trace[-1] is not None else "J nan")
        if it + 1 in keep:
            snaps_g[it + 1] = theta
    bar.close()
    ckptr.wait_until_finished()

    # 4. ES at the same number of simulated physics steps, evaluation settings
    es_iters = max(1, int(round(grad_steps / (n_es * physics_per_segment))))
    key = jax.random.PRNGKey(TUNE_SEED)
    theta = theta0
    st = opt.init(theta)
    es_trace, es_steps = [], 0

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

    def fitness(cands, i):  # the n_es ES members on pool state i
        return j_eval(list(cands), [i] * n_es)[0]

    bar = Progress(es_iters, "ES", unit="iter")
    snaps_es = {0: theta0}
    keep_es = {max(1, round(es_iters * q)) for q in (0.25, 0.5, 0.75, 1.0)}
    for it in range(es_iters):
        key, k1 = jax.random.split(key)
        i = int(rng.integers(n_pool))
        gest, _, jv = tn.es_step(k1, theta, args.sigma, lambda c: fitness(c, i), cfg["es_pairs"])
        es_steps += n_es * physics_per_segment
        upd, st = opt.update(gest.astype(fdt), st, theta)
        theta = optax.apply_updates(theta, upd)
        es_trace.append(float(np.asarray(jv)[-1]))
        bar.update(it + 1, f"J {es_trace[-1]:.4f}")
        if it + 1 in keep_es:
            snaps_es[it + 1] = theta
    bar.close()

    # model selection on tuning data: every snapshot (the nominal start among them) on VAL_STATES fixed
    # pool states with the evaluation settings; a snapshot must beat the nominal start by SELECT_Z paired
    # standard errors (so a run whose steps do not help returns the nominal values). Its simulation is
    # counted in both methods' budgets.
    val = [int(v) for v in np.linspace(0, n_pool - 1, VAL_STATES)]

    def select(snaps):
        keys = list(snaps)
        slots = [(k, v) for k in keys for v in val]
        js, steps = j_eval([snaps[k] for k, _ in slots], [v for _, v in slots])
        per_state = {k: js[i * len(val):(i + 1) * len(val)] for i, k in enumerate(keys)}
        per = {k: float(v.mean()) for k, v in per_state.items()}
        # paired against the nominal start on the same states: mean change of J and its standard error
        d = {k: per_state[k] - per_state[0] for k in per_state if k != 0}
        se = {k: float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("inf") for k, v in d.items()}
        cands = [k for k in d if per[k] - per[0] + SELECT_Z * se[k] < 0.0]
        best = min(cands, key=per.get) if cands else 0
        sel = {"validation_objective": {str(k): v for k, v in per.items()}, "chosen_iteration": best,
               "validation_se_vs_nominal": {str(k): v for k, v in se.items()},
               "rule": f"the lowest mean J among the snapshots whose mean paired change against the nominal start, "
                       f"plus {SELECT_Z:g} standard errors over the {len(val)} states, is below 0; else the nominal start",
               "snapshots": {str(k): tn.tuned_values(v) for k, v in snaps.items()}}
        if args.diagnose:  # if J fell here but not above, the steps would be right and not transfer
            jr = j_reverse([snaps[k] for k, _ in slots], [v for _, v in slots])
            sel["validation_objective_reverse_mode"] = {
                str(k): float(jr[i * len(val):(i + 1) * len(val)].mean()) for i, k in enumerate(keys)}
        return snaps[best], sel, steps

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
        print("tune: line scans along the first step's directions (--diagnose) ...", file=sys.stderr, flush=True)
        steps = np.asarray([0.0, 0.01, 0.03, 0.1, 0.3])
        gn = g_first / (np.linalg.norm(g_first) + 1e-30)
        diagnostics = {"gradient_first": g_first.tolist(),
                       "along_minus_gradient": line_scan(-jnp.asarray(gn, fdt), steps),  # unit length
                       "along_minus_sign": line_scan(-jnp.asarray(np.sign(g_first), fdt), steps)}  # Adam's first step

    print("tune: selecting among snapshots on tuning validation states ...", file=sys.stderr, flush=True)
    theta_g, sel_g, steps_sel_g = select(snaps_g)
    theta_es, sel_es, steps_sel_es = select(snaps_es)
    grad_steps += steps_sel_g
    es_steps += steps_sel_es

    # 5. held-out: nominal, gradient-tuned, ES-tuned from the course start, evaluation settings
    nh = cfg["heldout_trials"]
    print(f"tune: held-out rollouts ({nh} trials x 3 parameter sets x {cfg['heldout_s']:g} s) ...", file=sys.stderr,
          flush=True)
    hts = sc.trial_set(scen, int(np.ceil(nh / len(scen))), TEST_OPERATORS, HELDOUT_SEED)
    hts = hts.take(np.arange(nh) % len(hts))
    sets = {"nominal": theta0, "gradient": theta_g, "es": theta_es}
    obj_h = {k: [] for k in sets}
    per_batch = max(1, n_es // len(sets))
    n_h_chunks = int(round(cfg["heldout_s"] / H))
    bar = Progress(int(np.ceil(nh / per_batch)) * n_h_chunks, "held-out", unit="segment")
    done = 0
    for s in range(0, nh, per_batch):
        tr = list(range(s, min(nh, s + per_batch)))
        # n_es slots: each parameter set on each trial of this batch, the rest padding (repeats)
        slots = [(name, t) for name in sets for t in tr]
        slots += [slots[-1]] * (n_es - len(slots))
        tsb = hts.take([t for _, t in slots])
        mh = cast(sc.course_model(env, tsb)[0])
        pb = jax.vmap(tn.to_params, in_axes=(0, None))(jnp.stack([sets[n] for n, _ in slots]), p0)
        e_h, c_h = cast(init(pb, mh, *sc.trial_inputs(tsb)))
        recs = []
        for _ in range(n_h_chunks):
            e_h, c_h, r = chunk(pb, mh, e_h, c_h)
            recs.append(r)
            done += 1
            bar.update(done)
        rec, crec = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, axis=1), *recs)
        walk = int(round(sc.STAND_S * 50))
        rec = jax.tree_util.tree_map(lambda x: x[:, walk:], rec)
        crec = {k: v[:, walk:] for k, v in crec.items()}
        j = np.asarray(tn.batch_objective(rec, crec))
        seen = set()
        for q, (name, t) in enumerate(slots):
            if (name, t) not in seen:
                seen.add((name, t))
                obj_h[name].append(float(j[q]))
    bar.close()
    mean = lambda v: float(np.mean(v))  # noqa: E731
    p_nom = sh.shared_params("Ours", model)  # as stored (float32): the values written for the nominal start

    def nat(th):  # the nominal start exactly (tn.params_values), any other theta through its mapping
        return tn.params_values(p_nom) if th is theta0 else tn.tuned_values(th)
    finite_all = np.concatenate(finite)
    res = {
        "objective_trace": trace,
        "tuned": nat(theta_g), "nominal": nat(theta0),
        "grad_check": grad_check,
        "grad_check_detail": {"autodiff": g_auto.tolist(), "finite_difference": g_fd.tolist(), "fd_step": args.fd_step,
                              "dtype": "float64" if args.x64 else "float32"},
        "finite_fraction": float(finite_all.mean()),
        "selection": sel_g,
        "objective_nominal_heldout": mean(obj_h["nominal"]),
        "objective_tuned_heldout": mean(obj_h["gradient"]),
        "heldout_per_trial": obj_h,
        "heldout_summary": tn.heldout_summary(obj_h),
        "es": {"objective_trace": es_trace, "tuned": nat(theta_es), "iterations": es_iters, "pairs": cfg["es_pairs"],
               "sigma": args.sigma, "objective_tuned_heldout": mean(obj_h["es"]), "selection": sel_es,
               "objective_nominal_heldout": mean(obj_h["nominal"])},
        "sim_steps": {"gradient": int(grad_steps), "es": int(es_steps), "diagnostic": int(diag_steps[0])},
        **({"diagnostics": diagnostics} if diagnostics is not None else {}),
        "settings": {"horizon_s": H, "iters": cfg["iters"], "envs": nE, "lr": args.lr, "pool_states": n_pool,
                     "grad_sigma": args.grad_sigma,
                     "grad_solver_iterations": tn.GRAD_SOLVER_ITERATIONS, "eval_solver_iterations":
                     int(env.cfg.terrain.solver_iterations), "heldout_trials": nh, "heldout_s": cfg["heldout_s"],
                     "objective_weights": tn.OBJECTIVE_WEIGHTS, "tune_seed": TUNE_SEED, "heldout_seed": HELDOUT_SEED},
        "units": {"objective": "1 (J, uasc_jax.tuning)", "k_a": "m/s per N", "lambda_sigma": "s^2/m^2",
                  "beta": "1 per 50 Hz tick", "sim_steps": "physics steps (500 Hz) simulated forward"},
    }
    res["meta"] = meta(["train.tune"] + argv, seed=TUNE_SEED, wall_s=time.time() - t0, quick=bool(args.quick))
    write_json(os.path.join(out_dir, "tune.json"), res)
    _plot(os.path.join(out_dir, "tune.png"), res)
    print(_summary(res))
    print(f"wrote {os.path.join(out_dir, 'tune.json')} ({res['meta']['wall_s']:.0f} s)", file=sys.stderr)
    return 0


def _summary(r) -> str:
    lines = [f"{'parameter':>14} {'nominal':>10} {'gradient':>10} {'ES':>10} {'grad check rel err':>20}"]
    flat = lambda d: dict(zip(r["grad_check"], d["risk_weights"] + [d[k] for k in list(d)[1:]]))  # noqa: E731
    nom, gr, es = flat(r["nominal"]), flat(r["tuned"]), flat(r["es"]["tuned"])
    for k in r["grad_check"]:
        lines.append(f"{k:>14} {nom[k]:10.4g} {gr[k]:10.4g} {es[k]:10.4g} {r['grad_check'][k]:20.3g}")
    hs = r.get("heldout_summary", {})
    for k in ("gradient_minus_nominal", "es_minus_nominal"):
        if k in hs and hs[k]["ci"][0] is not None:
            lines.append(f"held-out J {k.replace('_', ' ')}: {hs[k]['diff']:+.4f} [{hs[k]['ci'][0]:+.4f}, "
                         f"{hs[k]['ci'][1]:+.4f}] ({hs['nominal']['n']} trials)")
    lines.append(f"held-out J: nominal {r['objective_nominal_heldout']:.4f}, gradient {r['objective_tuned_heldout']:.4f}, "
                 f"ES {r['es']['objective_tuned_heldout']:.4f}; finite gradients {100 * r['finite_fraction']:.1f} %; "
                 f"sim steps gradient {r['sim_steps']['gradient']:,} ES {r['sim_steps']['es']:,}")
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
        ax[0].plot([n * (i + 1) / len(es) for i in range(len(es))], es, "s-", label="ES centre J (same sim budget)")
    ax[0].set(xlabel="gradient iteration (ES scaled to equal simulation steps)", ylabel="J on the iteration's segments",
              title="tuning objective")
    ax[0].legend(fontsize=8)
    names = ["nominal", "gradient", "es"]
    vals = [r["objective_nominal_heldout"], r["objective_tuned_heldout"], r["es"]["objective_tuned_heldout"]]
    ax[1].bar(names, vals, color=["gray", "tab:blue", "tab:orange"])
    ax[1].set(ylabel="held-out J (walk, evaluation settings)", title="held-out operators and seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    from uasc_jax.cli import run

    run(main)
