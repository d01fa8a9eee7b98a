"""Terrain queries against MuJoCo's ray casts; the F/T low-pass filter; config errors."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from uasc_jax.config import (
    TERRAINS,
    ConfigError,
    EnvConfig,
    RatesConfig,
    SensorConfig,
    TerrainConfig,
    env_config,
    override,
)
from uasc_jax.constants import ids_from_model
from uasc_jax.envs import sensors, terrain
from uasc_jax.envs.scene import compile_scene

TOL_RAY_M = 1e-5


@pytest.fixture(scope="module")
def scene():
    tc = TerrainConfig()
    m = compile_scene(tc)
    return tc, m, ids_from_model(m)


@pytest.mark.parametrize("name", TERRAINS)
def test_height_agrees_with_mj_ray(scene, name):
    tc, m, ids = scene
    tb = terrain.make_terrain_batch([name], tc, seed=3, with_obstacles=False)
    m.hfield_data[:] = terrain.hfield_data(tb.heights[0], tb.friction[0], tc)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    tg = terrain.TerrainGeometry.from_config(tc, ids)
    xy = np.random.default_rng(0).uniform(-4.4, 4.4, (300, 2))
    z = np.asarray(terrain.height(mjx.put_model(m), tg, jnp.asarray(xy)))
    geomid = np.zeros(1, np.int32)
    ray = np.array([2.0 - mujoco.mj_ray(m, d, np.array([x, y, 2.0]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
                    for x, y in xy])
    assert np.abs(z - ray).max() < TOL_RAY_M
    assert (geomid[0] == ids.terrain_geom)


def test_terrain_statistics_are_distinct_and_friction_per_env(scene):
    tc, m, ids = scene
    tb = terrain.make_terrain_batch(list(TERRAINS), tc, seed=1)
    stds = {n: float(h.std()) for n, h in zip(TERRAINS, tb.heights)}
    assert stds["asphalt"] < 0.002 < stds["grass"] and stds["rough"] > stds["grass"]
    assert tb.heights[TERRAINS.index("blocks")].max() <= 0.04 + 0.01
    mx = mjx.put_model(m)
    m_b, axes, = terrain.batch_model(mx, ids, tb, tc)[:2]
    mu = np.asarray(m_b.geom_friction[:, ids.terrain_geom, 0])
    np.testing.assert_allclose(mu, terrain.TERRAIN_FRICTION, rtol=1e-6)
    # the contact time constant per class: firm ground 0.005 s, the compliant floors 0.01 s
    tcs = dict(zip(TERRAINS, np.asarray(m_b.geom_solref[:, ids.terrain_geom, 0]).tolist()))
    assert tcs["asphalt"] == pytest.approx(0.005) and tcs["leaf_soil"] == pytest.approx(0.01)
    assert axes.hfield_data == 0 and axes.geom_friction == 0 and axes.geom_solref == 0 and axes.body_mass is None


def test_slick_patches_and_seed_stable_heights(scene):
    tc, m, ids = scene
    tb = terrain.make_terrain_batch(["rough", "blocks", "asphalt"], tc, seed=5, with_obstacles=False)
    xs = np.linspace(-tc.half_extent_m, tc.half_extent_m, tc.n_grid)
    X, Y = np.meshgrid(xs, xs)
    outside = np.hypot(X, Y) > terrain.SPAWN_FLAT_RADIUS_M[1]
    for i, name in enumerate(["rough", "blocks"]):
        spec = terrain.TERRAIN_SPECS[name]
        slick = tb.friction[i] == spec.slick_friction
        assert abs(slick[outside].mean() - spec.slick_frac) < 0.01 and not slick[~outside].any()
        assert np.all(tb.friction[i][~slick] == spec.friction)
    assert np.all(tb.friction[2] == terrain.TERRAIN_SPECS["asphalt"].friction)
    # the patches have their own random stream: heights are those of the generator alone
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(tb.heights[0], terrain.generate_heights("rough", tc, rng))


def test_friction_map_reaches_the_foot_contacts(scene):
    """A slick patch under the FL foot: the foot-terrain contacts of MJX (after with_foot_friction)
    and of MuJoCo C (same foot friction) have the patch's friction there and the ground's elsewhere."""
    tc, m, ids = scene
    tb = terrain.make_terrain_batch(["asphalt"], tc, seed=0, with_obstacles=False)
    d = mujoco.MjData(m)
    d.qpos[:] = ids.home_qpos
    d.qpos[2] -= 0.005  # feet 5 mm into the flat spawn area: every foot in contact
    m.hfield_data[:] = terrain.hfield_data(tb.heights[0], tb.friction[0], tc)
    mujoco.mj_forward(m, d)
    fl = d.geom_xpos[ids.foot_geoms[0], :2]
    mu = tb.friction[0].copy()
    c = int(round((fl[0] + tc.half_extent_m) / tc.spacing_m))
    r = int(round((fl[1] + tc.half_extent_m) / tc.spacing_m))
    mu[r - 1: r + 2, c - 1: c + 2] = 0.2
    m.hfield_data[:] = terrain.hfield_data(tb.heights[0], mu, tc)
    tg = terrain.TerrainGeometry.from_config(tc, ids)
    mx = terrain.with_foot_friction(mjx.put_model(m), tg, ids.foot_geoms,
                                    jnp.asarray(d.geom_xpos[ids.foot_geoms][:, :2]))
    expect = np.array([0.2, 0.9, 0.9, 0.9])
    np.testing.assert_allclose(np.asarray(mx.geom_friction[ids.foot_geoms, 0]), expect, rtol=1e-6)
    dx = jax.jit(mjx.forward)(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos, jnp.float32)))
    m.geom_friction[ids.foot_geoms, 0] = expect
    mujoco.mj_forward(m, d)
    for leg, g in enumerate(ids.foot_geoms):
        cj = np.asarray(dx._impl.contact.friction[:, 0])[(np.asarray(dx._impl.contact.geom) == g).any(1)
                                                        & (np.asarray(dx._impl.contact.dist) < 0)]
        cc = [d.contact[i].friction[0] for i in range(d.ncon) if g in d.contact[i].geom]
        assert len(cj) and len(cc)
        np.testing.assert_allclose(cj, expect[leg], rtol=1e-6)
        np.testing.assert_allclose(cc, expect[leg], rtol=1e-6)
    m.geom_friction[ids.foot_geoms, 0] = m.geom_friction[ids.terrain_geom, 0]


def test_slope_rho_obstacles_queries(scene):
    tc, m, ids = scene
    tg = terrain.TerrainGeometry.from_config(tc, ids)
    n = tc.n_grid
    xs = np.linspace(-tc.half_extent_m, tc.half_extent_m, n)
    X, _ = np.meshgrid(xs, xs)
    ramp = 0.1 * (X + tc.half_extent_m) / (2 * tc.half_extent_m) - 0.05  # slope 0.1/9 m
    m.hfield_data[: n * n] = terrain.heights_to_data(ramp, tc)
    mx = mjx.put_model(m)
    s = float(terrain.slope(mx, tg, jnp.array([1.0, 0.3])))
    assert abs(s - 0.1 / 9.0) < 1e-3
    pos = np.array(mx.geom_pos)
    pos[ids.obstacle_geoms[0]] = (2.0, 1.0, 0.25)
    mx = mx.replace(geom_pos=jnp.asarray(pos))
    clear = terrain.obstacle_clearance(mx, tg, jnp.array([[2.0, 1.0], [2.5, 1.0], [0.0, 0.0]]))
    np.testing.assert_allclose(np.asarray(clear)[:2], [-0.15, 0.35], atol=1e-6)
    assert float(terrain.occupancy(mx, tg, jnp.array([2.0, 1.0]))) == 1.0
    assert float(terrain.traversability(mx, tg, jnp.array([2.0, 1.0]))) == 0.0
    assert float(terrain.traversability(mx, tg, jnp.array([-2.0, -1.0]))) > 0.9


def test_lowpass_minus_3db_at_8hz_and_unit_dc():
    fs = 100.0
    t = np.arange(0, 20.0, 1 / fs)
    gains = {}
    for f in (0.0, 2.0, 8.0, 20.0):
        x = np.cos(2 * np.pi * f * t)[:, None]
        y = np.asarray(sensors.lowpass_signal(jnp.asarray(x, jnp.float32), 8.0, fs))[:, 0]
        tail = slice(len(t) // 2, None)
        gains[f] = np.sqrt(2 * np.mean(y[tail] ** 2)) if f > 0 else y[-1]
    assert abs(gains[0.0] - 1.0) < 1e-3
    assert abs(20 * np.log10(gains[8.0]) + 3.01) < 0.3
    assert gains[2.0] > 0.97 and gains[20.0] < 0.2


def test_config_errors_name_field_value_and_allowed():
    with pytest.raises(ConfigError, match=r"env.terrains='lava'.*one of"):
        env_config(terrains=("lava",))
    with pytest.raises(ConfigError, match=r"env.maneuvers='zigzag'"):
        env_config(maneuvers=("zigzag",))
    with pytest.raises(ConfigError, match=r"env.operators"):
        env_config(operators=(20,))  # 0-9 the pool, 10-19 the OOD set
    with pytest.raises(ConfigError, match=r"env.n_envs=0"):
        env_config(n_envs=0)
    with pytest.raises(ConfigError, match=r"rates.physics_hz=-5"):
        RatesConfig(physics_hz=-5)
    with pytest.raises(ConfigError, match=r"rates.sensor_hz=300"):
        RatesConfig(sensor_hz=300)
    with pytest.raises(ConfigError, match=r"env.population_scale"):
        EnvConfig(episode_s=1.0, population_scale=("posture_m*-2",))
    with pytest.raises(ValueError, match="unknown fields"):
        from uasc_jax.envs.population import scaled_population

        scaled_population({"telepathy": 2.0})
    with pytest.raises(ConfigError, match=r"sensors.map_seg_error"):
        SensorConfig(map_seg_error=1.5)
    with pytest.raises(ConfigError, match=r"unknown field"):
        override(env_config(), ["env.bogus=1"])
    with pytest.raises(ConfigError, match=r"malformed"):
        override(env_config(), ["n_envs"])
    cfg = override(env_config(), ["env.n_envs=64", "rates.map_hz=5", "terrains=rough,blocks"])
    assert cfg.n_envs == 64 and cfg.rates.map_hz == 5 and cfg.terrains == ("rough", "blocks")
    with pytest.raises(ValueError, match="exceed the hfield range"):
        terrain.heights_to_data(np.full((3, 3), 1.0), TerrainConfig())


def test_norm_stats_reject_nan():
    x = jnp.ones((4, sensors.OBS_DIM)).at[1, 3].set(jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        sensors.compute_norm_stats(x)
    st = sensors.compute_norm_stats(jnp.arange(8.0 * sensors.OBS_DIM).reshape(8, -1))
    z = sensors.normalize(st, jnp.arange(8.0 * sensors.OBS_DIM).reshape(8, -1))
    np.testing.assert_allclose(np.asarray(z.mean(0)), 0.0, atol=1e-5)


def test_turn_body_is_the_sensors_reading_of_a_turned_robot():
    """turn_body(o_k, theta) equals what relative_state gives with the robot's yaw larger by theta
    (r, r_dot, Delta psi), rotates every robot-frame pair by -theta by hand, and leaves the rest."""
    rng = np.random.default_rng(0)
    waist, wvel, base, bvel = (jnp.asarray(rng.normal(size=2)) for _ in range(4))
    heading, yaw, theta = jnp.asarray(2.9), jnp.asarray(-0.4), 0.6  # heading - yaw - theta crosses +-pi
    x_r = sensors.relative_state(waist, wvel, heading, base, bvel, yaw)
    x_r_turned = sensors.relative_state(waist, wvel, heading, base, bvel, yaw + theta)
    obs = jnp.asarray(rng.normal(size=sensors.OBS_DIM)).at[6:11].set(x_r)
    out = np.asarray(sensors.turn_body(obs, theta))
    obs = np.asarray(obs)
    np.testing.assert_allclose(out[6:11], x_r_turned, atol=1e-6)
    c, s = np.cos(theta), np.sin(theta)
    for i, j in sensors.TURN_PAIRS:
        np.testing.assert_allclose(out[[i, j]], [c * obs[i] + s * obs[j], -s * obs[i] + c * obs[j]], atol=1e-6)
    turned = {k for p in sensors.TURN_PAIRS for k in p} | {sensors.DELTA_PSI}
    rest = [k for k in range(sensors.OBS_DIM) if k not in turned]
    np.testing.assert_array_equal(out[rest], obs[rest])
    f = jnp.zeros(sensors.OBS_DIM).at[0].set(1.0)  # a pull straight ahead, robot turned 90 deg left
    np.testing.assert_allclose(sensors.turn_body(f, np.pi / 2)[:2], [0.0, -1.0], atol=1e-6)
