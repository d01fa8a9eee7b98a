"""`rollout`: environment and controller composed by nested `lax.scan`s at the rates of Table I.

    10 Hz  perceive (local map M_k)
     50 Hz  observe (o_k) -> controller.plan
      100 Hz  sense (F/T, IMU) -> controller.update
       500 Hz  controller.act -> physics_step

A controller sees `env.sensor_view(es)` (sensor readings only), never the environment state.
No rate is realised by a conditional, so no work is wasted at the slow rates and the whole
rollout is one differentiable function of the controller's parameter pytree. It is written for one
environment; `batch_rollout` vmaps it over environments (model fields with in_axes).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax

if TYPE_CHECKING:  # annotations only: the root module takes any env with GuidanceEnv's methods
    from uasc_jax.envs.guidance_env import GuidanceEnv


def _like(new, old):
    """new with old's dtypes (a no-op where they agree, i.e. always in float32). Under jax_enable_x64
    (train/tune.py --x64) a state cast to float64 stays float64 through the scans although some
    functions build float32 values: their float32 rounding enters, the state does not drift to it.
    Applied where a scan's carry enters it and in the innermost body: a scan returns its input types."""
    return jax.tree_util.tree_map(lambda a, b: a.astype(b.dtype) if a.dtype != b.dtype else a, new, old)


def init_controller(env: GuidanceEnv, ctrl, params, m, es):
    """The controller's initial state from the first sensor view and its own key (folded from the
    env's, so a seed fixes both)."""
    return ctrl.init(params, m, env.sensor_view(es), jax.random.fold_in(es.rng, 17))


def control_tick(env: GuidanceEnv, ctrl, params, m, es, cs, plan: bool = True):
    """One 50 Hz tick: observe -> plan (optional) -> sensor_per_control x (sense -> update ->
    physics_per_sensor x (act -> physics_step))."""
    r = env.cfg.rates

    def t500(carry, _):
        es, cs = carry
        tau, cs2 = ctrl.act(params, m, cs, env.sensor_view(es))
        return _like((env.physics_step(m, es, tau), cs2), (es, cs)), None

    def t100(carry, _):
        es, cs = carry
        es = env.sense(m, es)
        cs = ctrl.update(params, m, cs, env.sensor_view(es))
        carry, _ = jax.lax.scan(t500, _like((es, cs), carry), None, r.physics_per_sensor)
        return carry, None

    es0, cs0 = es, cs
    es = env.observe(m, es)
    if plan:
        cs = ctrl.plan(params, m, cs, env.sensor_view(es))
    (es, cs), _ = jax.lax.scan(t100, _like((es, cs), (es0, cs0)), None, r.sensor_per_control)
    return es, cs


def rollout(env: GuidanceEnv, ctrl, params, m, es, n_map_ticks: int, cs=None, remat: bool = False):
    """Runs n_map_ticks x (1 / map_hz) seconds for one environment.

    Returns (final env state, final controller state, records) where records stacks, at 50 Hz,
    `(env.record(es), ctrl.record(cs))` with leading axis [n_map_ticks * control_per_map].
    `remat`: each 50 Hz tick under `jax.checkpoint`, so reverse mode keeps only the ticks' start states and
    recomputes a tick's inside in the backward pass (the same values and gradients; a differentiated program
    whose outer scans carry two states a tick instead of every intermediate of it). On the 2-core CPU it
    shortened train.tune's trace 107 -> 85 s and lengthened XLA's compile 40 -> 377 s (docs/tuning.md).
    """
    r = env.cfg.rates
    if cs is None:
        cs = init_controller(env, ctrl, params, m, es)

    def tick(params, carry):
        return control_tick(env, ctrl, params, m, *carry)

    if remat:
        tick = jax.checkpoint(tick)

    def t50(carry, _):
        es, cs = tick(params, carry)
        return (es, cs), (env.record(es), ctrl.record(cs))

    def t10(carry, _):
        es, cs = carry
        es = env.perceive(m, es)
        return jax.lax.scan(t50, _like((es, cs), carry), None, r.control_per_map)

    (es, cs), recs = jax.lax.scan(t10, (es, cs), None, n_map_ticks)
    recs = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), recs)
    return es, cs, recs


def _float_split(tree):
    """(floating leaves, other leaves, spec) of a pytree: reverse mode's cotangents live on the floating leaves."""
    import jax.numpy as jnp

    leaves, tdef = jax.tree_util.tree_flatten(tree)
    isf = tuple(bool(jnp.issubdtype(jnp.result_type(x), jnp.floating)) for x in leaves)
    return [x for x, f in zip(leaves, isf) if f], [x for x, f in zip(leaves, isf) if not f], (tdef, isf)


def _float_merge(floats, others, spec):
    tdef, isf = spec
    fi, oi = iter(floats), iter(others)
    return jax.tree_util.tree_unflatten(tdef, [next(fi) if f else next(oi) for f in isf])


def value_and_grad_with_state_tangents(fun, state_argnums: tuple[int, ...]):
    """`jax.value_and_grad(fun)` in its first argument, traced with tangents on every floating leaf of the
    arguments at positions `state_argnums` too (as JAX's argnums count them: the initial env / controller
    states, never 0); their gradients are computed and dropped.

    Reverse mode finds which scan carries have tangents by a fixpoint at every `lax.scan`: a carry that starts
    without tangents (a reset or pool state) and gains them in the body takes another pass over the body, at
    each of `rollout`'s four nested levels. With tangents on the start state every level's first guess is
    already its fixpoint. The same gradient, a shorter trace: tests/test_shared.py's closed-loop gradient
    traced in 63 s instead of 121 s on the 2-core CPU (2026-12-24), its compile 280 s against 299 s."""
    if 0 in state_argnums:
        raise ValueError("value_and_grad_with_state_tangents: argument 0 is the differentiated one, not a state")

    def wrapped(*args):
        floats, others, spec = _float_split([args[i] for i in state_argnums])

        def inner(x, state_floats):
            full = [x, *args[1:]]
            for i, st in zip(state_argnums, _float_merge(state_floats, others, spec)):
                full[i] = st
            return fun(*full)

        value, (grad, _) = jax.value_and_grad(inner, argnums=(0, 1))(args[0], floats)
        return value, grad

    return wrapped


def _strong(tree):
    """tree with every leaf a strongly typed array: a weakly typed leaf (a Python scalar's) in one call and a
    strong one in the next would give a jitted function two signatures, and a second compile."""
    import jax.numpy as jnp

    def strong(x):
        x = jnp.asarray(x)
        return jax.lax.convert_element_type(x, x.dtype)

    return jax.tree_util.tree_map(strong, tree)


def _device():
    return jax.sharding.SingleDeviceSharding(jax.devices()[0])


def _placed(tree):
    """tree's arrays committed to the (one) device, so every piece's arguments and outputs carry the same sharding
    annotation whether they come from the caller or from another piece."""
    return jax.device_put(tree, _device())


class TickwiseGrad:
    """`vg(theta [n, P], m, es, cs) -> (J [n], dJ/dtheta [n, P])`: the value and gradient of
    `objective(*records)` over `rollout(env, ctrl, params_of(theta), m, es, n_map_ticks, cs=cs)` for each of n
    environments (m along `m_axes`), by reverse mode one 50 Hz tick at a time: a forward pass in Python over
    the ticks (each `control_tick` and `env.perceive` a jitted function of its own, keeping every tick's
    start state), then the backward pass over them in reverse order, each tick's vector-Jacobian product
    recomputing that tick from its start state (`jax.vjp`, jitted). The same gradient as reverse mode through
    the nested scans (up to the order of float sums; tests/test_env.py); five small programs are compiled
    instead of one that holds the whole segment's reverse pass: the forward tick, its vector-Jacobian
    product, perceive and its product, and the objective's gradient in the records (`lower` gives them).
    The start states carry no gradient (the pool's states do not depend on theta), as in train.tune."""

    def __init__(self, env: GuidanceEnv, ctrl, params_of, objective, n_map_ticks: int, m_axes=None):
        import jax.numpy as jnp

        self.n_map_ticks, self.per_map = int(n_map_ticks), int(env.cfg.rates.control_per_map)

        # every input and output of the five programs strongly typed: one signature each, one compile each
        def tick(theta, m, es, cs):
            es2, cs2 = control_tick(env, ctrl, params_of(theta), m, es, cs)
            es2, cs2 = _like((es2, cs2), (es, cs))
            return _strong((es2, cs2, (env.record(es2), ctrl.record(cs2))))

        def perceive(m, es, cs):
            return _strong((_like(env.perceive(m, es), es), cs))

        def tick_vjp(theta, m, es, cs, g_state, g_rec):
            fl, others, spec = _float_split((es, cs))

            def f(theta, fl):
                es2, cs2, rec = tick(theta, m, *_float_merge(fl, others, spec))
                return _float_split((es2, cs2))[0], _float_split(rec)[0]

            _, pull = jax.vjp(f, theta, fl)
            return _strong(pull((g_state, g_rec)))

        def perceive_vjp(m, es, cs, g_state):
            fl, others, spec = _float_split((es, cs))
            _, pull = jax.vjp(lambda fl: _float_split(perceive(m, *_float_merge(fl, others, spec)))[0], fl)
            return _strong(pull(g_state)[0])

        def objective_grad(recs):  # recs: one (env record, controller record) a tick
            fl, others, spec = _float_split(recs)
            stack = lambda ticks: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ticks)  # noqa: E731
            return _strong(jax.value_and_grad(lambda fl: objective(*stack(_float_merge(fl, others, spec))))(fl))

        v = functools.partial(jax.vmap, in_axes=(0, m_axes, 0, 0))
        self.tick = jax.jit(v(tick))
        self.perceive = jax.jit(jax.vmap(perceive, in_axes=(m_axes, 0, 0)))
        self.tick_vjp = jax.jit(jax.vmap(tick_vjp, in_axes=(0, m_axes, 0, 0, 0, 0)))
        self.perceive_vjp = jax.jit(jax.vmap(perceive_vjp, in_axes=(m_axes, 0, 0, 0)))
        self.objective_grad = jax.jit(jax.vmap(objective_grad))

    def _forward(self, theta, m, es, cs):
        starts, recs = [], []
        for _ in range(self.n_map_ticks):
            starts.append(("perceive", es, cs))
            es, cs = self.perceive(m, es, cs)
            for _ in range(self.per_map):
                starts.append(("tick", es, cs))
                es, cs, rec = self.tick(theta, m, es, cs)
                recs.append(rec)
        return es, cs, starts, recs

    def __call__(self, theta, m, es, cs):
        import jax.numpy as jnp

        theta, es, cs = _placed(_strong((theta, es, cs)))
        es_T, cs_T, starts, recs = self._forward(theta, m, es, cs)
        j, g_recs = self.objective_grad(recs)
        k = len(_float_split(recs[0])[0])  # the records' floating leaves come tick after tick
        per_tick = [g_recs[t * k:(t + 1) * k] for t in range(len(recs))]
        # the first cotangent placed like the later ones (outputs of tick_vjp): one lowering of tick_vjp (`lower`)
        g_state = _placed([jnp.zeros(x.shape, x.dtype) for x in _float_split((es_T, cs_T))[0]])
        g_theta, t = jnp.zeros_like(theta), len(recs)
        for kind, es_k, cs_k in reversed(starts):
            if kind == "tick":
                t -= 1
                g_th, g_state = self.tick_vjp(theta, m, es_k, cs_k, g_state, per_tick[t])
                g_theta = g_theta + g_th
            else:
                g_state = self.perceive_vjp(m, es_k, cs_k, g_state)
        return j, g_theta

    def lower(self, theta, m, es, cs) -> dict:
        """{piece: jax.stages.Lowered} at these arguments' shapes (the five programs `__call__` runs)."""
        theta, es, cs = _placed(_strong((theta, es, cs)))  # as `__call__` passes them on
        # the shapes of the arrays the pieces are called with, placed as those are: a program lowered from an
        # unplaced shape carries no sharding annotation on that argument, unlike the call's placed array, so the
        # call would not find it (nor the persistent cache its executable) and would compile it again
        shapes = lambda tree: jax.tree_util.tree_map(  # noqa: E731
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=_device()), tree)
        es1, cs1 = shapes(jax.eval_shape(self.perceive, m, es, cs))
        es2, cs2, rec = shapes(jax.eval_shape(self.tick, theta, m, es1, cs1))
        g_state = _float_split((es2, cs2))[0]
        recs = [rec] * (self.n_map_ticks * self.per_map)
        return {"tick": self.tick.lower(theta, m, es1, cs1), "perceive": self.perceive.lower(m, es, cs),
                "tick_vjp": self.tick_vjp.lower(theta, m, es1, cs1, g_state, _float_split(rec)[0]),
                "perceive_vjp": self.perceive_vjp.lower(m, es, cs, g_state),
                "objective_grad": self.objective_grad.lower(recs)}


def make_batch_rollout(env: GuidanceEnv, ctrl, m_axes, n_map_ticks: int):
    """A jitted `(params, m_batched, rngs [B, 2]) -> (es, cs, records [B, T, ...])`.

    Each env is reset from its own key (maneuver/operator sampled from the config's sets); pass
    `maneuvers`/`operators` [B] int arrays to fix them.
    """

    def one(params, m, rng, maneuver, operator):
        es = env.reset(m, rng, maneuver, operator)
        return rollout(env, ctrl, params, m, es, n_map_ticks)

    @functools.partial(jax.jit)
    def run(params, m_b, rngs, maneuvers, operators):
        return jax.vmap(one, in_axes=(None, m_axes, 0, 0, 0))(params, m_b, rngs, maneuvers, operators)

    return run
