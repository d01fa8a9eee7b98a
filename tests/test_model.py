"""Go2 model: authored from the parameter file, stands under joint PD in MuJoCo C and MJX."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from uasc_jax.config import ConfigError, TerrainConfig
from uasc_jax.constants import ids_from_model
from uasc_jax.control.stance import pd_torque
from uasc_jax.envs import go2_model, robot
from uasc_jax.envs.scene import compile_scene

SHARED = Path(__file__).resolve().parents[2] / "shared" / "go2_parameters.json"
# MJX (float32, prism-based heightfield contacts) vs MuJoCo C (float64) over 3 s of standing:
# the landing transient of the first 0.2 s differs most; the settled stance agrees closely.
TOL_BASE_Z_M = 0.02
TOL_JOINT_RAD = 0.08
TOL_FINAL_Z_M = 0.003
TOL_FINAL_JOINT_RAD = 0.02
KP, KD = 60.0, 3.0


@pytest.fixture(scope="module")
def params():
    return go2_model.load_params()


@pytest.fixture(scope="module")
def robot_model():
    return mujoco.MjModel.from_xml_path(str(go2_model.GO2_XML_PATH))


def test_committed_mjcf_is_generated_from_parameters(params):
    assert go2_model.GO2_XML_PATH.read_text() == go2_model.go2_mjcf(params)
    if SHARED.exists():  # the repo copy of the parameter sheet equals the project's
        assert json.loads(SHARED.read_text()) == params


def test_total_mass_joint_ranges_and_torque_limits(params, robot_model):
    m = robot_model
    assert abs(m.body_mass.sum() - 15.206) / 15.206 < 1e-3
    assert abs(m.body_mass.sum() - params["total_mass_kg"]) < 1e-6
    ids = ids_from_model(compile_scene(TerrainConfig()))
    j = params["joints"]
    for leg_i, leg in enumerate(go2_model.LEGS):
        thigh = j["thigh_rear"] if leg[0] == "R" else j["thigh_front"]
        np.testing.assert_allclose(ids.joint_range[3 * leg_i + 0], j["hip_abduction"]["range"])
        np.testing.assert_allclose(ids.joint_range[3 * leg_i + 1], thigh["range"])
        np.testing.assert_allclose(ids.joint_range[3 * leg_i + 2], j["calf"]["range"])
    lim = params["motors"]
    np.testing.assert_allclose(ids.torque_limits.reshape(4, 3)[:, :2], lim["hip_and_thigh_torque_limit_Nm"])
    np.testing.assert_allclose(ids.torque_limits.reshape(4, 3)[:, 2], lim["calf_torque_limit_Nm"])
    assert np.allclose(m.dof_damping[6:], j["damping_Nms_per_rad"])
    assert np.allclose(m.dof_armature[6:], j["armature_kgm2"])
    assert np.allclose(m.dof_frictionloss[6:], j["frictionloss_Nm"])
    assert m.nu == 12 and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home") >= 0
    for site in ("imu", "ft_sensor", "handle_grip"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site) >= 0


def test_contact_filter_feet_terrain_body_obstacles():
    m = compile_scene(TerrainConfig())
    ids = ids_from_model(m)
    can = lambda a, b: bool((m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a]))  # noqa: E731
    for f in ids.foot_geoms:
        assert can(f, ids.terrain_geom)
        assert m.geom_margin[f] == 0 and m.geom_gap[f] == 0
    assert m.geom_margin[ids.terrain_geom] == 0
    for g in (ids.trunk_geom, ids.head_geom):
        assert not can(g, ids.terrain_geom)
        assert all(can(g, o) for o in ids.obstacle_geoms)
    # the feet's contact parameters win (priority): they start as the terrain's, and the friction of
    # each foot is then set per step from the friction map under it (terrain.with_foot_friction)
    assert m.geom_priority[ids.foot_geoms].min() > m.geom_priority[ids.terrain_geom]
    assert m.geom_solref[ids.terrain_geom, 0] == TerrainConfig().contact_timeconst_s
    for f in ids.foot_geoms:
        for field in (m.geom_solref, m.geom_solimp, m.geom_friction):
            np.testing.assert_array_equal(field[f], field[ids.terrain_geom])
    with pytest.raises(ValueError, match="contact_timeconst_s"):
        compile_scene(TerrainConfig(contact_timeconst_s=0.003))


def test_solver_options_reach_the_compiled_scene():
    tc = TerrainConfig()
    m = compile_scene(tc)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP) == (not tc.implicit_damping)
    assert (m.opt.iterations, m.opt.ls_iterations) == (tc.solver_iterations, tc.ls_iterations)
    m = compile_scene(TerrainConfig(cone="elliptic", implicit_damping=not tc.implicit_damping, ls_iterations=3))
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP) == tc.implicit_damping
    assert m.opt.ls_iterations == 3
    with pytest.raises(ConfigError, match=r"terrain.cone='round'.*pyramidal"):
        TerrainConfig(cone="round")
    with pytest.raises(ConfigError, match=r"terrain.implicit_damping"):
        TerrainConfig(implicit_damping="no")


def test_stands_3s_in_mujoco_c_and_mjx_and_trajectories_agree():
    m = compile_scene(TerrainConfig())
    ids = ids_from_model(m)
    q_home = ids.home_qpos[ids.qpos_joints]
    n = 1500  # 3 s at 500 Hz
    d = mujoco.MjData(m)
    d.qpos[:] = ids.home_qpos
    mujoco.mj_forward(m, d)
    c_z, c_q = [], []
    for _ in range(n):
        q, qd = d.qpos[ids.qpos_joints], d.qvel[ids.qvel_joints]
        d.ctrl[:] = np.clip(KP * (q_home - q) - KD * qd, -ids.torque_limits, ids.torque_limits)
        mujoco.mj_step(m, d)
        c_z.append(d.qpos[2])
        c_q.append(d.qpos[ids.qpos_joints].copy())
    c_z, c_q = np.array(c_z), np.array(c_q)
    # a firm foot contact (terrain.contact_timeconst_s 0.005): the standing feet sink < 0.3 mm
    # (MuJoCo's default time constant 0.02 lets them sink 0.8 mm here, and ~10 mm under walking loads)
    assert d.ncon >= 4 and min(d.contact[i].dist for i in range(d.ncon)) > -3e-4

    mx = mjx.put_model(m)
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(ids.home_qpos, dtype=jnp.float32))
    fwd = jax.jit(mjx.forward)  # compiled once for both calls (eager: each small op dispatched alone)
    dx = fwd(mx, dx)
    lim = jnp.asarray(ids.torque_limits, dtype=jnp.float32)
    qa, va = jnp.asarray(ids.qpos_joints), jnp.asarray(ids.qvel_joints)

    @jax.jit
    def run(dx):
        def f(dx, _):
            tau = pd_torque(dx.qpos[qa], dx.qvel[va], jnp.asarray(q_home, dtype=jnp.float32), KP, KD, lim)
            dx = mjx.step(mx, dx.replace(ctrl=tau))
            return dx, (dx.qpos[2], dx.qpos[qa])

        return jax.lax.scan(f, dx, None, n)

    dx_end, (x_z, x_q) = run(dx)
    x_z, x_q = np.asarray(x_z), np.asarray(x_q)
    # robot.foot_contact: all four standing feet touch; lifted 5 cm, none does
    contact = jax.jit(lambda d_: robot.foot_contact(d_, ids))
    assert np.asarray(contact(dx_end)).all()
    lifted = fwd(mx, dx_end.replace(qpos=dx_end.qpos.at[2].add(0.05)))
    assert not np.asarray(contact(lifted)).any()
    # both stand: final height close to the home height, pose close to home
    for z, q in ((c_z, c_q), (x_z, x_q)):
        assert 0.22 < z[-1] < 0.30
        assert np.abs(q[-1] - q_home).max() < 0.15
    assert np.abs(c_z - x_z).max() < TOL_BASE_Z_M
    assert np.abs(c_q - x_q).max() < TOL_JOINT_RAD
    assert abs(c_z[-1] - x_z[-1]) < TOL_FINAL_Z_M
    assert np.abs(c_q[-1] - x_q[-1]).max() < TOL_FINAL_JOINT_RAD
