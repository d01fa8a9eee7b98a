"""The batched closed-loop environment: rates, determinism, batching, NaN flags, gradients, brax."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compile_fast

from uasc_jax.config import MANEUVERS, env_config
from uasc_jax.control.stance import StanceController, stance_params
from uasc_jax.envs import robot
from uasc_jax.envs.guidance_env import GuidanceEnv
from uasc_jax.envs.sensors import OBS_DIM
from uasc_jax.rollout import make_batch_rollout, rollout

B = len(MANEUVERS)


@pytest.fixture(scope="module")
def setup():
    env = GuidanceEnv(env_config(episode_s=2.0, with_obstacles=False))
    m_b, axes, _ = env.batch_model(["asphalt"] * B, seed=0)
    ctrl = StanceController(env.ids)
    run = make_batch_rollout(env, ctrl, axes, env.cfg.n_map_ticks)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    run = compile_fast(run, stance_params(), m_b, keys, jnp.arange(B), jnp.zeros(B, jnp.int32))
    return env, m_b, axes, ctrl, run


def _run(setup, seed):
    env, m_b, axes, ctrl, run = setup
    keys = jax.random.split(jax.random.PRNGKey(seed), B)
    return run(stance_params(), m_b, keys, jnp.arange(B), jnp.zeros(B, jnp.int32))


def test_rollout_shapes_rates_and_finite(setup):
    es, _, (rec, _) = _run(setup, 0)
    T = 2.0 * 50
    assert rec.obs.shape == (B, T, OBS_DIM)
    assert np.all(np.isfinite(np.asarray(rec.obs)))
    np.testing.assert_allclose(np.asarray(es.t), 2.0, atol=1e-3)  # 1000 physics steps of 2 ms
    assert not np.any(np.asarray(rec.fallen)) and not np.any(np.asarray(rec.diverged))
    assert (np.asarray(rec.label.maneuver)[:, 0] == np.arange(B)).all()


def test_ft_sensor_reads_the_handle_wrench_in_the_base_frame(setup):
    """The F/T reading is the operator's wrench on the handle, rotated into the base frame and
    low-passed (the per-trial force direction itself is deliberately ambiguous: see test_operator)."""
    _, _, (rec, _) = _run(setup, 0)
    ft = np.asarray(rec.ft)[:, 50:, :2].mean(1)
    w = np.asarray(rec.wrench)[:, 50:, :2]
    yaw = np.asarray(rec.yaw)[:, 50:]
    c, s = np.cos(yaw), np.sin(yaw)
    body = np.stack([c * w[..., 0] + s * w[..., 1], -s * w[..., 0] + c * w[..., 1]], -1).mean(1)
    assert np.abs(body).max() > 3.0  # the operators do push and pull
    np.testing.assert_allclose(ft, body, atol=1.5)


def test_same_seed_same_rollout_different_seed_differs(setup):
    a = _run(setup, 7)[2][0].obs
    b = _run(setup, 7)[2][0].obs
    c = _run(setup, 8)[2][0].obs
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 1e-3


@pytest.fixture(scope="module")
def step2(setup):
    """Two environments' batched physics step, compiled once for the tests below."""
    env, m_b, axes, ctrl, _ = setup
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    m2 = jax.tree_util.tree_map(lambda x, a: x[:2] if a == 0 else x, m_b, axes)
    es = compile_fast(jax.vmap(env.reset, in_axes=(axes, 0)), m2, keys)(m2, keys)
    tau = jnp.stack([jnp.full(12, 1.0), jnp.full(12, -1.0)])
    step_b = compile_fast(jax.vmap(env.physics_step, in_axes=(axes, 0, 0)), m2, es, tau)
    return m2, es, tau, step_b


def test_batched_and_unbatched_steps_agree_and_nan_is_flagged_per_env(setup, step2):
    env, m_b, axes, ctrl, _ = setup
    m2, es, tau, step_b = step2
    out_b = step_b(m2, es, tau)
    one = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree)  # noqa: E731
    m_of = lambda i: jax.tree_util.tree_map(lambda x, a: x[i] if a == 0 else x, m2, axes)  # noqa: E731
    step_1 = compile_fast(env.physics_step, m_of(0), one(es, 0), tau[0])
    for i in range(2):
        mi, esi = m_of(i), one(es, i)
        out_1 = step_1(mi, esi, tau[i])
        np.testing.assert_allclose(np.asarray(out_b.data.qpos[i]), np.asarray(out_1.data.qpos), atol=1e-6)
        np.testing.assert_allclose(np.asarray(out_b.wrench[i]), np.asarray(out_1.wrench), atol=1e-5)
    bad = tau.at[1, 3].set(jnp.nan)
    out = step_b(m2, es, bad)
    assert np.asarray(out.diverged).tolist() == [False, True]
    assert np.all(np.isfinite(np.asarray(out.data.qpos)))  # the bad env is frozen, not propagated
    np.testing.assert_array_equal(np.asarray(out.data.qpos[1]), np.asarray(es.data.qpos[1]))


def test_motor_torque_speed_curve_by_hand():
    """robot.motor_torque: flat to the knee (0.5 x 30.1 rad/s), linear to zero at 30.1 rad/s while motoring,
    the full limit while braking; the share of joints cut."""
    lim = jnp.asarray([23.7, 23.7, 45.43, 23.7, 23.7, 45.43])
    qd = jnp.asarray([10.0, 22.575, 22.575, -22.575, 31.0, 15.05])
    tau = jnp.asarray([23.7, 23.7, 45.43, 23.7, 23.7, 40.0])
    out, sat = robot.motor_torque(tau, qd, lim, 30.1, 0.5)
    # 10 rad/s: below the knee; 22.575: half-way down the line (motoring), braking at -22.575: full; past the
    # no-load speed: nothing; at the knee: full
    np.testing.assert_allclose(np.asarray(out), [23.7, 11.85, 22.715, 23.7, 0.0, 40.0], rtol=1e-5)
    assert float(sat) == pytest.approx(3 / 6)
    flat, sat1 = robot.motor_torque(tau * 2, qd, lim, 30.1, 1.0)  # knee at the no-load speed: the flat limit
    np.testing.assert_allclose(np.asarray(flat), [23.7, 23.7, 45.43, 23.7, 0.0, 45.43], rtol=1e-5)
    assert float(sat1) == 1.0


def test_the_physics_step_applies_the_motor_curve_and_records_saturation(setup, step2):
    """At 25 rad/s on every joint a full-limit command in the direction of motion is cut to (30.1 - 25) /
    15.05 of the limit (the default knee 0.5), and `sat` says all 12 joints were cut; against the motion the
    full command passes and nothing is cut."""
    env = setup[0]
    m2, es, _, step_b = step2
    lim = jnp.asarray(env.ids.torque_limits)
    qv = es.data.qvel.at[:, env.ids.qvel_joints].set(25.0)
    es = es.replace(data=es.data.replace(qvel=qv))
    tau = jnp.stack([lim, -lim])
    out = step_b(m2, es, tau)
    ctrl = np.asarray(out.data.ctrl)
    np.testing.assert_allclose(ctrl[0], np.asarray(lim) * (30.1 - 25.0) / 15.05, rtol=1e-4)
    np.testing.assert_allclose(ctrl[1], -np.asarray(lim), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.sat), [1.0, 0.0])


def test_rollout_gradient_wrt_controller_params_is_finite():
    """d loss / d (kp, kd) through a rollout of MJX physics, in forward mode (two tangents: half the
    compile of reverse mode; reverse mode through the whole closed loop is test_shared's)."""
    from uasc_jax.config import TerrainConfig

    # reverse mode through MJX needs a single solver iteration (see TerrainConfig)
    env = GuidanceEnv(env_config(episode_s=2.0, with_obstacles=False,
                                 terrain=TerrainConfig(solver_iterations=1)))
    ctrl = StanceController(env.ids)
    m0 = env.mx
    es = env.reset(m0, jax.random.PRNGKey(0), 0, 0)

    def loss(p):
        es2, _, (rec, _) = rollout(env, ctrl, p, m0, es, 1)
        return jnp.mean((rec.base_pos[:, 2] - 0.27) ** 2) + jnp.mean(rec.vel ** 2)

    g = compile_fast(jax.jacfwd(loss), stance_params())(stance_params())
    assert np.isfinite(float(g.kp)) and np.isfinite(float(g.kd))
    assert abs(float(g.kp)) + abs(float(g.kd)) > 0


def test_brax_wrappers_apply(setup):
    from brax.envs.wrappers import training

    from uasc_jax.envs.brax_env import BraxGuidanceEnv, terrain_randomization
    from uasc_jax.envs.terrain import make_terrain_batch

    env, _, _, ctrl, _ = setup
    benv = BraxGuidanceEnv(env, ctrl, stance_params())
    tb = make_terrain_batch(["asphalt", "grass"], env.cfg.terrain, seed=1, with_obstacles=False)
    wrapped = training.wrap(benv, episode_length=10, randomization_fn=terrain_randomization(env, tb))
    rng = jax.random.split(jax.random.PRNGKey(0), 2)
    st = compile_fast(wrapped.reset, rng)(rng)
    st = compile_fast(wrapped.step, st, jnp.zeros((2, 3)))(st, jnp.zeros((2, 3)))
    assert st.obs.shape == (2, OBS_DIM) and st.reward.shape == (2,)
    assert np.all(np.isfinite(np.asarray(st.obs)))
    mu = np.asarray(wrapped._sys_v.geom_friction[:, env.ids.terrain_geom, 0])
    assert mu[0] != mu[1]
    assert benv.observation_size == OBS_DIM and benv.action_size == 3


def _toy_env_and_ctrl():
    """A toy environment and controller with rollout's interface (no MJX: only the composition of the
    scans is under test)."""
    from types import SimpleNamespace

    rates = SimpleNamespace(physics_per_sensor=2, sensor_per_control=2, control_per_map=5)

    class ToyEnv:
        cfg = SimpleNamespace(rates=rates)

        def sensor_view(self, es):
            return es

        def physics_step(self, m, es, tau):
            return {**es, "x": es["x"] + 0.01 * jnp.sin(es["x"] * m + tau)}

        def sense(self, m, es):
            return {**es, "y": 0.9 * es["y"] + 0.1 * es["x"]}

        def observe(self, m, es):
            return es

        def perceive(self, m, es):
            return {**es, "y": es["y"] * 0.99 + 0.05 * jnp.cos(es["x"] * m)}

        def record(self, es):
            return es["x"]

    class ToyCtrl:
        def act(self, params, m, cs, view):
            return jnp.tanh(params["k"] * (view["y"] - view["x"]) + cs), cs

        def update(self, params, m, cs, view):
            return cs + params["b"] * view["y"] ** 2

        def plan(self, params, m, cs, view):
            return 0.5 * cs

        def record(self, cs):
            return cs

    return ToyEnv(), ToyCtrl()


def test_rollout_remat_ticks_give_the_same_value_and_gradient():
    """`rollout(..., remat=True)` puts each 50 Hz tick under `jax.checkpoint` (the jaxpr holds a checkpoint
    primitive, the plain rollout none) and changes nothing else: the same records, value and gradient in the
    controller's parameters. A toy environment and controller with rollout's interface (no MJX: only the
    composition of the scans is under test)."""
    env, ctrl = _toy_env_and_ctrl()
    es = {"x": jnp.asarray([0.3, -0.7, 1.1]), "y": jnp.asarray([0.0, 0.2, -0.1]), "rng": jax.random.PRNGKey(0)}
    cs = jnp.zeros(3)
    params = {"k": jnp.asarray(0.8), "b": jnp.asarray(-0.3)}

    def loss(p, remat):
        _, _, (rx, rc) = rollout(env, ctrl, p, jnp.asarray(1.3), es, 3, cs=cs, remat=remat)
        return jnp.sum(rx ** 2) + jnp.sum(jnp.cos(rc)), (rx, rc)

    prims = lambda remat: str(jax.make_jaxpr(lambda p: loss(p, remat))(params))  # noqa: E731
    assert "checkpoint" in prims(True) or "remat" in prims(True)
    assert "checkpoint" not in prims(False) and "remat" not in prims(False)
    (v0, rec0), g0 = jax.value_and_grad(lambda p: loss(p, False), has_aux=True)(params)
    (v1, rec1), g1 = jax.value_and_grad(lambda p: loss(p, True), has_aux=True)(params)
    assert rec0[0].shape == (15, 3)
    np.testing.assert_allclose(np.asarray(rec1[0]), np.asarray(rec0[0]), rtol=1e-6)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-6)
    for k in params:
        assert abs(float(g0[k])) > 1e-6
        np.testing.assert_allclose(float(g1[k]), float(g0[k]), rtol=1e-5)


def test_tickwise_reverse_mode_is_the_gradient_through_the_nested_scans():
    """`rollout.TickwiseGrad` (reverse mode a 50 Hz tick at a time, the time loop in Python; train.tune
    --grad-path ticks) gives each environment's value and gradient of the objective over `rollout`'s records
    as `jax.value_and_grad` through the nested scans does, with the model along a batch axis, an integer leaf
    (a PRNG key) in the state, and perceive's state dependence on the way back; it lowers five programs."""
    from uasc_jax.rollout import TickwiseGrad

    env, ctrl = _toy_env_and_ctrl()
    es = {"x": jnp.asarray([[0.3, -0.7, 1.1], [0.5, 0.1, -0.2]]), "y": jnp.asarray([[0.0, 0.2, -0.1], [0.1, 0.1, 0.3]]),
          "rng": jax.random.split(jax.random.PRNGKey(0), 2)}
    cs, m = jnp.zeros((2, 3)), jnp.asarray([1.3, 0.7])
    theta = jnp.asarray([[0.8, -0.3], [0.6, 0.2]])
    params_of = lambda th: {"k": th[0], "b": th[1]}  # noqa: E731
    objective = lambda rx, rc: jnp.sum(rx ** 2) + jnp.sum(jnp.cos(rc))  # noqa: E731

    def one(th, m, es, cs):
        _, _, recs = rollout(env, ctrl, params_of(th), m, es, 3, cs=cs)
        return objective(*recs)

    j0, g0 = jax.vmap(jax.value_and_grad(one))(theta, m, es, cs)
    tw = TickwiseGrad(env, ctrl, params_of, objective, 3, m_axes=0)
    j1, g1 = tw(theta, m, es, cs)
    np.testing.assert_allclose(np.asarray(j1), np.asarray(j0), rtol=1e-6)
    assert np.abs(np.asarray(g0)).min() > 1e-3
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-5, atol=1e-6)
    assert set(tw.lower(theta, m, es, cs)) == {"tick", "tick_vjp", "perceive", "perceive_vjp", "objective_grad"}


def test_tickwise_pieces_are_lowered_as_the_call_runs_them():
    """`TickwiseGrad.lower` (train.tune's compile beside the pool) lowers each piece to the very program the
    call runs, for states that come committed to the device as train.tune's do (outputs of jitted functions): a
    piece lowered from unplaced shapes lacked the call's sharding annotations, and the call compiled it again
    (tick_vjp a second time at the gradient check, 2026-12-25). Every call of a piece in one gradient also has
    one signature (a weakly typed record leaf, a Python float, included)."""
    from uasc_jax.rollout import TickwiseGrad

    env, ctrl = _toy_env_and_ctrl()

    class WeakRecordCtrl(type(ctrl)):
        def record(self, cs):
            return cs, 0.5

    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    es = jax.device_put({"x": jnp.asarray([[0.3, -0.7, 1.1], [0.5, 0.1, -0.2]]),
                         "y": jnp.asarray([[0.0, 0.2, -0.1], [0.1, 0.1, 0.3]]),
                         "rng": jax.random.split(jax.random.PRNGKey(0), 2)}, dev)
    cs, m, theta = jax.device_put((jnp.zeros((2, 3)), jnp.asarray([1.3, 0.7]), jnp.asarray([[0.8, -0.3], [0.6, 0.2]])),
                                  dev)
    tw = TickwiseGrad(env, WeakRecordCtrl(), lambda th: {"k": th[0], "b": th[1]},
                      lambda rx, rc: jnp.sum(rx ** 2) + jnp.sum(jnp.cos(rc[0])) + jnp.sum(rc[1]), 3, m_axes=0)
    warm = {k: low.as_text() for k, low in tw.lower(theta, m, es, cs).items()}
    pieces = {k: getattr(tw, k) for k in warm}
    calls = {k: [] for k in warm}

    def spy(k):
        def f(*a):
            calls[k].append(a)
            return pieces[k](*a)
        return f

    for k in warm:
        setattr(tw, k, spy(k))
    tw(theta, m, es, cs)
    assert {k: len(v) for k, v in calls.items()} == {"perceive": 3, "tick": 15, "objective_grad": 1, "tick_vjp": 15,
                                                      "perceive_vjp": 3}
    for k, args in calls.items():
        texts = {pieces[k].lower(*a).as_text() for a in args}
        assert texts == {warm[k]}, k
