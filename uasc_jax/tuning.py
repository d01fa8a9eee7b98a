"""End-to-end tuning of the risk weights and the lambda gains through the simulator (train/tune.py).

The tuned parameters, in an unconstrained vector theta (`TUNED`, `to_params`):
  risk weights  w = softmax(z) (eq. 21; z [5], so w stays on the simplex; z0 = log w0)
  lambda_H      exp(.)  eq. (16)        lambda_sigma  exp(.)  eq. (16)
  lambda_delta  exp(.)  eq. (26)        beta          sigmoid(.)  eq. (24), in (0, 1)
  k_a           exp(.)  eq. (40) admittance compliance (m/s per N)

The closed-loop objective (`segment_objective`, per environment, over a rollout segment's 50 Hz
records; lower is better), built from the paper's metrics (Sec. VI-D) with smooth surrogates:
  J = 1.0 * f_soft / f_crit            peak force: the 8-norm of |f| over the segment (N / 38 N)
    + 0.5 * v_slip / 0.1               slip: the mean horizontal speed of the feet on the ground
                                       (weighted by sigmoid((0.02 - (z_i - min_j z_j)) / 0.005): a
                                       foot within ~2 cm of the lowest is a stance foot) over 0.1 m/s
    + 1.0 * e_rel / 0.3                tracking: mean |p_base - p_ref| in the plane over 0.3 m (e_rel)
    + 2.0 * fail_soft                  failure: the mean over ticks of sigmoid((d_crit - d_stab)/5 mm)
                                       + sigmoid((|f| - f_crit)/2 N) (the margin and force rules)
The person's reference pose enters the objective only (never the controller).

Truncated horizons: gradients flow through H-second segments (default 1 s) of the MJX closed loop,
started from states of a forward rollout of the nominal controller (`start_pool`): the segments
see the course where the nominal controller walks it. MJX reverse mode runs with one Newton
solver iteration (`GRAD_SOLVER_ITERATIONS`) and the smooth (soft-argmin) foothold choice; forward
evaluations (the pool, ES, finite differences, held-out objectives) use the evaluation's settings.
"""

from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from uasc_jax.config import ConfigError
from uasc_jax.control import authority as au

TUNED = ("w_h", "w_s", "w_o", "w_f", "w_d", "lambda_h", "lambda_sigma", "lambda_delta", "beta", "k_a")
GRAD_SOLVER_ITERATIONS = 1
F_CRIT_N = 38.0
D_CRIT_M = 0.025
OBJECTIVE_WEIGHTS = {"force": 1.0, "slip": 0.5, "track": 1.0, "fail": 2.0}


def nominal_theta(p) -> jax.Array:
    """theta [10] of the parameters in SharedParams p (the paper's / Table I's nominal values)."""
    w = p.auth.risk_weights
    return jnp.concatenate([jnp.log(w), jnp.stack([
        jnp.log(p.conf.lambda_h), jnp.log(p.conf.lambda_sigma), jnp.log(p.auth.lambda_delta),
        jnp.log(p.auth.beta / (1.0 - p.auth.beta)), jnp.log(p.loco.k_a)])]).astype(jnp.float32)


def params_values(p) -> dict:
    """tune.json's `tuned` mapping read from SharedParams p itself (the nominal values exactly: through
    theta, softmax(log w) and exp(log k_a) come back one float32 ulp off, and the closed loop is chaotic
    enough that a one-ulp change of a parameter changes a trial's peak force by tenths of a newton)."""
    f = lambda x: float(np.asarray(x))  # noqa: E731
    return {"risk_weights": [float(x) for x in np.asarray(p.auth.risk_weights)], "lambda_h": f(p.conf.lambda_h),
            "lambda_sigma": f(p.conf.lambda_sigma), "lambda_delta": f(p.auth.lambda_delta), "beta": f(p.auth.beta),
            "k_a": f(p.loco.k_a)}


def natural(theta) -> dict:
    """theta -> {name: value} in the parameters' own units (TUNED order; risk weights on the simplex)."""
    theta = jnp.asarray(theta)
    w = jax.nn.softmax(theta[:5])
    rest = [jnp.exp(theta[5]), jnp.exp(theta[6]), jnp.exp(theta[7]), jax.nn.sigmoid(theta[8]), jnp.exp(theta[9])]
    return dict(zip(TUNED, list(w) + rest))


def tuned_values(theta) -> dict:
    """theta -> tune.json's `tuned` mapping: {"risk_weights": [5], "lambda_h", "lambda_sigma",
    "lambda_delta", "beta", "k_a"} (the names `apply_tuned` and eval/export.py read)."""
    v = {k: float(x) for k, x in natural(theta).items()}
    return {"risk_weights": [v[k] for k in au.RISK_WEIGHT_NAMES],
            **{k: v[k] for k in ("lambda_h", "lambda_sigma", "lambda_delta", "beta", "k_a")}}


# names a tuning run (tune.json "tuned") may set, and where they live in SharedParams
TUNABLE = {
    "risk_weights": lambda p, v: p.replace(auth=p.auth.replace(risk_weights=np.asarray(v, np.float32))),
    "lambda_h": lambda p, v: p.replace(conf=p.conf.replace(lambda_h=np.float32(v))),
    "lambda_sigma": lambda p, v: p.replace(conf=p.conf.replace(lambda_sigma=np.float32(v))),
    "lambda_delta": lambda p, v: p.replace(auth=p.auth.replace(lambda_delta=np.float32(v))),
    "beta": lambda p, v: p.replace(auth=p.auth.replace(beta=np.float32(v))),
    "k_a": lambda p, v: p.replace(loco=p.loco.replace(k_a=np.float32(v))),
}


TUNERS = ("gradient", "es", "random_search")  # the sets a tune.json holds: "tuned", "es.tuned", "random_search.tuned"


def load_tuned(tuned_dir: str, tuner: str = "gradient") -> dict:
    """tuned_dir/tune.json's "tuned" mapping (the gradient run's selection; tuner "es" or "random_search": that
    tuner's, under its own key), checked: known names, finite values, risk weights [5] non-negative and summing
    to 1, beta in (0, 1), the gains positive."""
    if tuner not in TUNERS:
        raise ConfigError(f"tuned set {tuner!r}: expected one of {', '.join(TUNERS)}")
    path = os.path.join(tuned_dir, "tune.json")
    if not os.path.isfile(path):
        raise ConfigError(f"{tuned_dir!r}: no tune.json there (the output directory of train/tune.py)")
    try:
        with open(path) as f:
            r = json.load(f)
        items = dict(r["tuned"] if tuner == "gradient" else r[tuner]["tuned"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        key = "tuned" if tuner == "gradient" else f"{tuner}.tuned"
        raise ConfigError(f"{path}: malformed (expected a '{key}' mapping: {e})") from None
    unknown = sorted(set(items) - set(TUNABLE))
    if unknown:
        raise ConfigError(f"{path}: unknown tuned parameters {unknown}; known: {sorted(TUNABLE)}")
    for name, value in items.items():
        try:
            arr = np.asarray(value, np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: tuned {name} = {value!r} is not a number") from None
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"{path}: tuned {name} = {value!r} is not finite")
        if name == "risk_weights" and (arr.shape != (5,) or np.any(arr < 0) or abs(arr.sum() - 1.0) > 1e-4):
            raise ConfigError(f"{path}: tuned risk_weights {value!r}: expected 5 non-negative weights summing to 1")
        if name == "beta" and not 0.0 < float(arr) < 1.0:
            raise ConfigError(f"{path}: tuned beta {value!r}: expected a value in (0, 1)")
        if name in ("lambda_h", "lambda_sigma", "lambda_delta", "k_a") and not (arr.shape == () and float(arr) > 0):
            raise ConfigError(f"{path}: tuned {name} {value!r}: expected a positive number")
    return items


def apply_tuned(params, tuned_dir: str, tuner: str = "gradient"):
    """(SharedParams with tuned_dir/tune.json's "tuned" values (or tuner's), those values) (`load_tuned`)."""
    items = load_tuned(tuned_dir, tuner)
    for name, value in items.items():
        params = TUNABLE[name](params, value)
    return params, items


def to_params(theta, p):
    """SharedParams p with the tuned parameters of theta."""
    v = natural(theta)
    dt = p.auth.risk_weights.dtype
    w = jnp.stack([v[k] for k in au.RISK_WEIGHT_NAMES]).astype(dt)
    return p.replace(auth=p.auth.replace(risk_weights=w, lambda_delta=v["lambda_delta"].astype(dt),
                                         beta=v["beta"].astype(dt)),
                     conf=p.conf.replace(lambda_h=v["lambda_h"].astype(dt), lambda_sigma=v["lambda_sigma"].astype(dt)),
                     loco=p.loco.replace(k_a=v["k_a"].astype(dt)))


def objective_terms(rec, crec, control_hz: int = 50) -> dict:
    """The four terms of J (module docstring) of one environment's records [T, ...]."""
    f = jnp.sqrt(jnp.sum(rec.ft[:, :3] ** 2, -1) + 1e-6)
    f_soft = jnp.mean(f**8) ** (1.0 / 8.0)
    feet = rec.feet  # [T, 4, 3]
    low = jax.nn.sigmoid((0.02 - (feet[..., 2] - jnp.min(feet[..., 2], -1, keepdims=True))) / 0.005)
    v = jnp.sqrt(jnp.sum((jnp.diff(feet[..., :2], axis=0) * control_hz) ** 2, -1) + 1e-10)  # [T-1, 4]
    wl = low[1:] * low[:-1]
    v_slip = jnp.sum(wl * v) / (jnp.sum(wl) + 1e-6)
    e_rel = jnp.mean(jnp.sqrt(jnp.sum((rec.base_pos[:, :2] - rec.ref[:, :2]) ** 2, -1) + 1e-8))
    fail = jnp.mean(jax.nn.sigmoid((D_CRIT_M - crec["d_stab_contact"]) / 0.005) + jax.nn.sigmoid((f - F_CRIT_N) / 2.0))
    return {"force": f_soft / F_CRIT_N, "slip": v_slip / 0.1, "track": e_rel / 0.3, "fail": fail}


def segment_objective(rec, crec, control_hz: int = 50) -> jax.Array:
    """J of one environment's records (module docstring)."""
    t = objective_terms(rec, crec, control_hz)
    return sum(OBJECTIVE_WEIGHTS[k] * t[k] for k in OBJECTIVE_WEIGHTS)


@functools.partial(jax.jit, static_argnames=("control_hz",))
def batch_objective(rec, crec, control_hz: int = 50) -> jax.Array:
    """[B] J of batched records [B, T, ...] (jitted: an eager vmap compiles each batched operation again at
    every call)."""
    return jax.vmap(lambda r, c: segment_objective(r, c, control_hz))(rec, crec)


_TAKE = {}  # the jitted gathers of `take_envs`, one per tuple of batch axes


def take_envs(tree, idx, axes=None):
    """The environments idx of a batched pytree (axes: a pytree of in_axes, None leaves not batched). The
    batched JAX leaves are gathered by one jitted program (eager, each leaf's gather dispatched and compiled on
    its own: minutes on a 2-core CPU for a state and model of some hundred leaves); NumPy leaves by NumPy."""
    idx = np.asarray(idx, np.int32)
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    if axes is None:
        ax = [0] * len(leaves)
    else:
        ax = treedef.flatten_up_to(axes)
    pick = [i for i, (x, a) in enumerate(zip(leaves, ax)) if a is not None and isinstance(x, jax.Array)]
    out = list(leaves)
    for i, (x, a) in enumerate(zip(leaves, ax)):
        if a is not None and not isinstance(x, jax.Array):
            out[i] = np.take(np.asarray(x), idx, axis=a)
    if pick:
        key = tuple(ax[i] for i in pick)
        fn = _TAKE.get(key)
        if fn is None:
            fn = _TAKE[key] = jax.jit(lambda xs, i: [jnp.take(x, i, axis=a) for x, a in zip(xs, key)])
        for i, y in zip(pick, fn([leaves[i] for i in pick], jnp.asarray(idx))):
            out[i] = y
    return jax.tree_util.tree_unflatten(treedef, out)


def es_step(key, theta, sigma: float, fitness_fn, pairs: int):
    """One antithetic evolution-strategies estimate (Salimans et al. 2017): 2 * pairs perturbations
    theta +- sigma eps; returns (gradient estimate of the objective, the 2 * pairs + 1 parameter
    vectors evaluated, their objective values). fitness_fn([N, 10] thetas) -> [N] objectives (the
    centre last)."""
    eps = jax.random.normal(key, (pairs, theta.shape[0]), theta.dtype)
    cand = jnp.concatenate([theta[None] + sigma * eps, theta[None] - sigma * eps, theta[None]], 0)
    j = jnp.asarray(fitness_fn(cand))
    g = jnp.sum((j[:pairs] - j[pairs:2 * pairs])[:, None] * eps, 0) / (2.0 * sigma * pairs)
    return g, cand, j


def central_differences(fn, theta, h: float):
    """The central finite differences of fn at theta along each axis with step h: ([2P + 1, P] points
    (theta + h e_i, theta - h e_i, ..., theta), fd [P] from fn's values [2P + 1] at them)."""
    P = theta.shape[0]
    e = jnp.eye(P, dtype=theta.dtype) * h
    pts = jnp.concatenate([theta[None] + e, theta[None] - e, theta[None]], 0)
    j = jnp.asarray(fn(pts))
    return pts, (j[:P] - j[P:2 * P]) / (2.0 * h)


def heldout_summary(per_trial_j: dict) -> dict:
    """The held-out judgement of tuned parameter sets from each set's objective J per held-out trial
    ({"nominal": [N], "gradient": [N], ...}, the same trials in the same order): {set: {"mean", "std", "ci",
    "n"}} (a bootstrap interval over trials, `stats.summary`) and {set}_minus_nominal: the paired difference of
    J (negative: the tuned set is better) with its interval and Wilcoxon's p (`stats.paired_diff`)."""
    from uasc_jax.evaluation import stats as st

    per = {k: {"J": np.asarray(v, float)} for k, v in per_trial_j.items()}
    n = {len(v["J"]) for v in per.values()}
    if len(n) != 1 or "nominal" not in per:
        raise ValueError(f"heldout_summary: every set needs J on the same trials, with 'nominal' among them; got "
                         f"{ {k: len(v['J']) for k, v in per.items()} }")
    out = {k: st.summary(v, "J") for k, v in per.items()}
    for k in per:
        if k != "nominal":
            out[f"{k}_minus_nominal"] = paired_j_diff(per[k]["J"], per["nominal"]["J"])
    return out


# --- the gradient checks' summaries, random search, per-operator tuning, resumable runs (train/tune.py) ---

GROUPS = {"risk_weights": slice(0, 5), "lambda_gains": slice(5, 8), "beta": slice(8, 9), "k_a": slice(9, 10)}
X64_REL_TOL = 1e-3  # the float64 check's bound on |g_auto - g_fd| / |g_fd| per parameter
COSINE_MIN = 0.9  # the float32 gradient's cosine with the float64 one, per parameter group


def gradient_cosines(g32, g64) -> dict:
    """The cosine between float32 and float64 gradients of J on the same states ([S, P] each, TUNED order):
    per parameter group (`GROUPS`: the [S, group] blocks flattened) and per parameter (the [S] columns), with
    the groups' pass mark COSINE_MIN. A parameter whose float64 gradient is 0 on every state has no direction
    to agree with: its cosine is None.

    `mean_gradient` compares what a tuner descends, the gradients' mean over the states: the cosine of the two
    [P] means (all parameters, and per group of two or more), and per parameter both means with the paired
    difference's standard error over the states and its z (difference / standard error; None for one state)."""
    a, b = np.asarray(g32, np.float64), np.asarray(g64, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != len(TUNED):
        raise ValueError(f"gradient_cosines: expected two [S, {len(TUNED)}] arrays; got {a.shape} and {b.shape}")

    def cos(x, y):
        nx, ny = float(np.linalg.norm(x)), float(np.linalg.norm(y))
        return None if ny == 0.0 or nx == 0.0 else float(np.dot(x, y) / (nx * ny))

    groups = {g: cos(a[:, s].ravel(), b[:, s].ravel()) for g, s in GROUPS.items()}
    S = a.shape[0]
    ma, mb = a.mean(0), b.mean(0)
    se = (a - b).std(0, ddof=1) / np.sqrt(S) if S > 1 else np.full(a.shape[1], np.nan)
    mean_gradient = {
        "cosine": cos(ma, mb),
        "groups": {g: cos(ma[s], mb[s]) for g, s in GROUPS.items() if len(ma[s]) > 1},
        "per_parameter": {k: {"float32": float(ma[i]), "float64": float(mb[i]),
                              "se_of_difference": None if not np.isfinite(se[i]) else float(se[i]),
                              "z": None if not (np.isfinite(se[i]) and se[i] > 0) else float((ma[i] - mb[i]) / se[i])}
                          for i, k in enumerate(TUNED)}}
    return {"groups": groups, "per_parameter": {k: cos(a[:, i], b[:, i]) for i, k in enumerate(TUNED)},
            "states": int(S), "threshold": COSINE_MIN,
            "passed": {g: (c is not None and c >= COSINE_MIN) for g, c in groups.items()},
            "mean_gradient": mean_gradient}


def relative_errors(g_auto, g_fd) -> np.ndarray:
    """[P] |g_auto - g_fd| / max(|g_fd|, 1e-3 max|g_fd|): every gradient check's error per parameter."""
    ga, gf = np.asarray(g_auto, np.float64), np.asarray(g_fd, np.float64)
    return np.abs(ga - gf) / np.maximum(np.abs(gf), 1e-3 * np.max(np.abs(gf)) + 1e-12)


def x64_check_summary(g_auto, g_fd, fd_step: float) -> dict:
    """The float64 check: relative error |g_auto - g_fd| / max(|g_fd|, 1e-3 max|g_fd|) per parameter against
    X64_REL_TOL (the same scale as the float32 check's)."""
    ga, gf = np.asarray(g_auto, np.float64), np.asarray(g_fd, np.float64)
    rel = relative_errors(ga, gf)
    return {"relative_error": {k: float(rel[i]) for i, k in enumerate(TUNED)}, "threshold": X64_REL_TOL,
            "passed": {k: bool(rel[i] <= X64_REL_TOL) for i, k in enumerate(TUNED)}, "fd_step": float(fd_step),
            "autodiff": ga.tolist(), "finite_difference": gf.tolist()}


def random_candidates(theta0, sigma: float, n: int, seed: int) -> np.ndarray:
    """[n, P] random-search candidates theta0 + sigma N(0, I) (the floor a tuner must beat: no gradient, no
    adaptation), drawn from their own generator so a resumed run draws the same ones."""
    if not (n >= 1 and sigma > 0 and np.isfinite(sigma)):
        raise ValueError(f"random_candidates: n={n} must be >= 1 and sigma={sigma} a positive number")
    t0 = np.asarray(theta0, np.float64)
    return t0[None] + sigma * np.random.default_rng([seed, 2]).standard_normal((n, t0.shape[0]))


def same_heldout_key(a, b, tol: float = 1e-6) -> bool:
    """Whether a stored held-out stage's key ({"trials", "seconds", "sets": {name: theta list}}) is this run's:
    the same trials, length and set names, every theta within `tol` (absolute and relative). theta0 computed on
    another backend (a GPU run resumed on the CPU) comes out an ulp or two off; a tuned set that moved is a
    different set."""
    if not (isinstance(a, dict) and isinstance(b, dict)) or {k: v for k, v in a.items() if k != "sets"} != \
            {k: v for k, v in b.items() if k != "sets"}:
        return False
    sa, sb = a.get("sets"), b.get("sets")
    if not (isinstance(sa, dict) and isinstance(sb, dict) and set(sa) == set(sb)):
        return False
    return all(np.shape(sa[k]) == np.shape(sb[k]) and np.allclose(sa[k], sb[k], rtol=tol, atol=tol) for k in sa)


def es_trial_plan(n_scenarios: int, first_k: int, pairs: int, iters: int, n_val: int, max_k: int = 1009):
    """Which tuning trials the whole-trial ES (`train.tune --es-objective trial`) runs: trial k of scenario s is
    row s * k_max + k of `scenarios.trial_set(scenarios, k_max, ...)` (seed base + s * 1009 + k, so k < 1009);
    the pool's own trials (k < first_k) are left out. The trials are taken k by k, every scenario at each k, so
    each iteration's pairs cover the scenarios alike: `pairs` for each iteration first (pair i's two members and,
    for pair 0, the centre on trial i), then the n_val validation trials of the selection, so that another n_val
    (a late setting of a resumed run) leaves every iteration's trials as they were.
    Returns (k_max, validation rows [n_val], per-iteration rows [iters, pairs]); a plan that needs k >= max_k
    is refused (its seeds would run into the next scenario's)."""
    for name, v in (("n_scenarios", n_scenarios), ("pairs", pairs), ("iters", iters), ("n_val", n_val)):
        if not (isinstance(v, (int, np.integer)) and v >= 1):
            raise ConfigError(f"es_trial_plan: {name}={v!r} must be a positive integer")
    need = n_val + pairs * iters
    k_max = int(first_k) + int(np.ceil(need / n_scenarios))
    if k_max > max_k:
        raise ConfigError(f"the whole-trial ES needs {need} tuning trials ({pairs} pairs x {iters} iterations + {n_val} "
                          f"validation), {k_max} a scenario with the pool's {first_k}: more than the {max_k} seeds a "
                          "scenario has; use fewer --es-pairs, --es-iters or --val-states")
    rows = np.asarray([s * k_max + k for k in range(int(first_k), k_max) for s in range(n_scenarios)])[:need]
    return k_max, rows[pairs * iters:], rows[:pairs * iters].reshape(iters, pairs)


def es_pair_lanes(trials) -> np.ndarray:
    """The trial of each of `tuning.es_step`'s 2 * pairs + 1 candidates (theta + sigma eps_i, theta - sigma eps_i,
    then the centre): pair i's two members share trial i (the antithetic difference is then a paired one), the
    centre runs on trial 0."""
    t = np.asarray(trials)
    return np.concatenate([t, t, t[:1]])


def operator_trials(operator: int | None, n_operators: int):
    """(operators, seed) of the tuning pool: the population (TRAIN_OPERATORS, the tuning seed 777) or one
    person's calibration trials (operator K alone, seed `protocol.PERSONAL_SEEDS[K]`, which the evaluation
    refuses as it refuses 777: a person's calibration walk is never one of their evaluation trials)."""
    from uasc_jax.evaluation.protocol import PERSONAL_SEEDS, TUNING_SEEDS
    from uasc_jax.intent_data import TRAIN_OPERATORS

    if operator is None:
        return tuple(TRAIN_OPERATORS), TUNING_SEEDS[0]
    if not (isinstance(operator, int) and 0 <= operator < min(n_operators, len(PERSONAL_SEEDS))):
        raise ConfigError(f"--operator {operator!r}: expected an operator id in 0..{n_operators - 1} "
                          "(0-7 training, 8-9 held-out, 10-19 out-of-distribution)")
    return (operator,), PERSONAL_SEEDS[operator]


class RunStore:
    """A tuning run's resumable state in DIR/stages/: each finished stage (or a loop's latest iteration) as a
    JSON file written atomically, so a call cut off loses at most the iteration in flight. DIR/stages/settings.json
    pins the settings a run was started with: resuming under other settings is refused (a mixed run would be
    a silent wrong answer). `late` names settings that only the last stages read (the selection, the held-out
    rollouts): they are left out of the comparison, at the top level and in a nested "cfg" (also in a file
    written before they were left out), and those stages record and check their own. `defaults` {name: value}:
    top-level settings added after runs were stored; a stored file that lacks one compares as if it held that
    value (a run begun before the setting existed resumes at its default, not under another value)."""

    def __init__(self, out_dir: str, settings: dict, late: tuple = (), defaults: dict | None = None):
        self.dir = os.path.join(out_dir, "stages")
        os.makedirs(self.dir, exist_ok=True)
        path = os.path.join(self.dir, "settings.json")

        def strip(d):
            d = {k: v for k, v in d.items() if k not in late}
            if isinstance(d.get("cfg"), dict):
                d["cfg"] = {k: v for k, v in d["cfg"].items() if k not in late}
            return d
        settings = strip(json.loads(json.dumps(settings)))
        if os.path.isfile(path):
            try:
                with open(path) as f:
                    old = strip({**(defaults or {}), **json.load(f)})
            except json.JSONDecodeError as e:
                raise ConfigError(f"{path}: corrupt ({e}); remove {self.dir} to start the run again") from None
            if old != settings:
                diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
                raise ConfigError(f"{out_dir!r} holds a tuning run with other settings ({', '.join(diff)}): use "
                                  f"another --out, or remove {self.dir} to start again")
            self.resumed = True
        else:
            self._write(path, settings)
            self.resumed = False

    @staticmethod
    def _write(path, obj):
        from uasc_jax.cli import write_json

        write_json(path, obj)

    def load(self, name: str):
        path = os.path.join(self.dir, f"{name}.json")
        if not os.path.isfile(path):
            return None
        try:
            with open(path) as f:
                return json.load(f)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: corrupt ({e}); remove it to redo that stage") from None

    def save(self, name: str, obj) -> None:
        self._write(os.path.join(self.dir, f"{name}.json"), obj)


def save_states(path: str, tree) -> None:
    """The leaves of a pytree of states (the gradient checks' EnvState, ControllerState) as an npz, in
    tree_leaves order (`load_states` reads them back onto a template of the same structure)."""
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
    tmp = path + ".tmp.npz"
    np.savez(tmp, *leaves)
    os.replace(tmp, path)


def load_states(path: str, template):
    """The states `save_states` wrote, on `template`'s structure and dtypes (float leaves cast: the float64
    child reads the float32 run's states). A file of another structure is refused, naming the first mismatch."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    try:
        with np.load(path) as z:
            got = [z[f"arr_{i}"] for i in range(len(z.files))]
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"{path}: not a states file of train/tune.py ({type(e).__name__}: {e})") from None
    if len(got) != len(leaves):
        raise ConfigError(f"{path}: {len(got)} arrays, the states here have {len(leaves)} (another run's settings?)")
    for i, (a, b) in enumerate(zip(got, leaves)):
        if a.shape != tuple(b.shape):
            raise ConfigError(f"{path}: array {i} has shape {a.shape}, the states here {tuple(b.shape)}")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a).astype(b.dtype) for a, b in zip(got, leaves)])


def paired_j_diff(a, b) -> dict:
    """J of set a minus J of set b on the same held-out trials: {"diff", "ci", "p"} (paired bootstrap interval,
    Wilcoxon's p), as heldout_summary's {set}_minus_nominal."""
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.evaluation import stats as st

    pa, pb = {"J": np.asarray(a, float)}, {"J": np.asarray(b, float)}
    return st.paired_diff(pa, pb, "J", mt.wilcoxon_p(pa["J"], pb["J"]))
