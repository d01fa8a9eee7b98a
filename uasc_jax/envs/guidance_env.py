"""The human-guided Go2 environment: single-instance pure functions over one typed state.

Rates (Table I) are realised by *which function is called how often*, never by conditionals at
the fast rate:  `physics_step` 500 Hz (operator coupling + MJX step), `sense` 100 Hz (F/T, waist
IMU), `observe` 50 Hz (o_k of eq. 5 and labels), `perceive` 10 Hz (local map M_k of eq. 33).
`uasc_jax.rollout` nests `lax.scan`s in that order. Every function takes the (possibly batched)
`mjx.Model` explicitly; batching is `jax.vmap` outside.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from uasc_jax.config import MANEUVERS, PULL_ANGLES, EnvConfig, check_names
from uasc_jax.constants import Go2Ids, ids_from_model
from uasc_jax.envs import faults as flt
from uasc_jax.envs import operator as opm
from uasc_jax.envs import robot, sensors, terrain
from uasc_jax.envs.go2_model import HANDLE_GRIP, max_joint_speed
from uasc_jax.envs.scene import compile_scene
from uasc_jax.numerics import real

FALL_HEIGHT_M = 0.14  # base below this height above the terrain = fall
FALL_UP_Z = 0.5  # base tilted more than 60 deg = fall
DIVERGED_QVEL = 200.0  # |qvel| beyond this = numerical divergence


@struct.dataclass
class EnvState:
    """State of one environment."""

    data: mjx.Data
    op: opm.OperatorState
    sens: sensors.SensorState
    tmap: terrain.TerrainMap
    obs: jax.Array  # [OBS_DIM] latest o_k (50 Hz)
    label: opm.Labels
    wrench: jax.Array  # [6] true handle wrench (world, at the grip) of the last physics step
    t: jax.Array  # time (s)
    fallen: jax.Array  # bool, latched
    collided: jax.Array  # bool, latched: trunk/head touched an obstacle
    diverged: jax.Array  # bool, latched: NaN or blow-up detected; physics frozen since
    rng: jax.Array
    pull_angle: jax.Array  # base-frame direction of the scripted pull (rad; EnvConfig.pull_dir)
    pull_n: jax.Array  # its magnitude (N; EnvConfig.pull_n at reset, a state so one batch can mix forces)
    sat: jax.Array  # share of the 12 joints whose torque command the motors cut at the last physics step
    fault: flt.FaultState | None = None  # this trial's fault (`uasc_jax.envs.faults`); None: no fault machinery


@struct.dataclass
class StepRecord:
    """What a rollout records at 50 Hz for metrics and training."""

    obs: jax.Array
    label: opm.Labels
    base_pos: jax.Array  # [3]
    yaw: jax.Array
    vel: jax.Array  # [3] vx, vy, wz in the heading frame
    wrench: jax.Array  # [6]
    ft: jax.Array  # [6] filtered sensor wrench
    ref: jax.Array  # [3] operator's reference pose
    waist: jax.Array  # [2]
    feet: jax.Array  # [4, 3] world positions of the feet (go2_model.LEGS order)
    fallen: jax.Array
    collided: jax.Array
    diverged: jax.Array
    sat: jax.Array  # share of joints torque-saturated at the last physics step (`robot.motor_torque`)
    qpos: jax.Array | None = None  # [nq] with EnvConfig.record_qpos (rendering), else None
    fault_on: jax.Array | None = None  # the trial's fault active (envs with fault state only)


@struct.dataclass
class SensorView:
    """What a controller may read (the paper's sensors, Table I), and nothing else.

    `robot` is the robot's own state estimate: the physics data of the Go2 as its joint encoders,
    base IMU and foot-contact switches give it (a perfect proprioceptive estimator), with the applied
    handle wrench erased (the robot knows that wrench only through the F/T sensor). `ft`/`ft_dot`
    are the filtered F/T readings, `x_r` the person tracker's relative state (eq. 4), `obs` the
    latest o_k (eq. 5) and `tmap` the local map M_k (eq. 33). No route, no operator state, no label.
    """

    robot: mjx.Data
    ft: jax.Array  # [6] filtered F/T wrench, sensor (base) frame (N, N m)
    ft_dot: jax.Array  # [6] its derivative (N/s, N m/s)
    x_r: jax.Array  # [5] tracker's x_r (eq. 4)
    obs: jax.Array  # [OBS_DIM] o_k (eq. 5)
    tmap: terrain.TerrainMap


class GuidanceEnv:
    """Builds the scene once; its methods are pure in (m, state)."""

    def __init__(self, cfg: EnvConfig):
        if not isinstance(cfg, EnvConfig):
            raise TypeError(f"GuidanceEnv needs an EnvConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.mj_model: mujoco.MjModel = compile_scene(cfg.terrain, cfg.rates.dt)
        self.ids: Go2Ids = ids_from_model(self.mj_model)
        self.mx: mjx.Model = mjx.put_model(self.mj_model)
        self.tg = terrain.TerrainGeometry.from_config(cfg.terrain, self.ids)
        self.pool = opm.operator_pool(cfg.population_scale)
        self.grip_body = jnp.asarray(HANDLE_GRIP, dtype=real())
        self.max_joint_speed = max_joint_speed()
        self.grip_home_z = float(self.ids.home_qpos[2] + HANDLE_GRIP[2])
        self._maneuver_ids = jnp.asarray([MANEUVERS.index(n) for n in cfg.maneuvers])
        self._operator_ids = jnp.asarray(cfg.operators)
        # reset compiled once per env (an eager reset dispatches each small op on its own: 65 s
        # against a 14 s compile on a 2-core CPU); inside a traced caller it inlines as usual
        self._reset_jit = jax.jit(self._reset)

    # ---- batching helpers ------------------------------------------------------------------

    def batch_model(self, terrains, seed: int = 0):
        """(batched model, in_axes, TerrainBatch) with one env per entry of `terrains`."""
        tb = terrain.make_terrain_batch(terrains, self.cfg.terrain, seed, self.cfg.with_obstacles)
        m_b, axes = terrain.batch_model(self.mx, self.ids, tb, self.cfg.terrain)
        return m_b, axes, tb

    # ---- reset -------------------------------------------------------------------------------

    def reset(self, m: mjx.Model, rng: jax.Array, maneuver=None, operator=None, schedule=None,
              pool=None, yaw0=None, fault=None) -> EnvState:
        """The jit-compiled `_reset` (same arguments)."""
        return self._reset_jit(m, rng, maneuver, operator, schedule, pool, yaw0, fault)

    def _reset(self, m: mjx.Model, rng: jax.Array, maneuver=None, operator=None, schedule=None,
               pool=None, yaw0=None, fault=None) -> EnvState:
        """Robot in the home pose at the origin. The operator's trial is `schedule` (an
        `operator.Schedule`) or, when None, a random schedule (`operator.random_schedule`) whose
        first maneuver is `maneuver`; maneuver/operator are sampled from the config's allowed sets
        unless given (class id / operator id, traced ints are fine). `pool` replaces the env's
        operator pool (an argument rather than a constant: calibration sweeps share one compile).
        `yaw0` fixes the start heading (default: uniform in +-0.2 rad); the evaluation's courses
        start at 0, along the route frame their terrain was laid out in. `fault`: a `faults.FaultState`
        (its held readings are overwritten here), or None for no fault machinery."""
        k_man, k_op, k_yaw, k_op0, k_map, k_next, k_sch = jax.random.split(rng, 7)
        if maneuver is None:
            maneuver = jax.random.choice(k_man, self._maneuver_ids)
        if operator is None:
            operator = jax.random.choice(k_op, self._operator_ids)
        rand_yaw = jax.random.uniform(k_yaw, (), minval=-0.2, maxval=0.2)
        yaw0 = rand_yaw if yaw0 is None else jnp.asarray(yaw0, real())
        qpos = jnp.asarray(self.ids.home_qpos, dtype=real())
        z0 = terrain.height(m, self.tg, jnp.zeros(2))
        qpos = qpos.at[2].add(z0)
        qpos = qpos.at[3:7].set(jnp.array([jnp.cos(yaw0 / 2), 0.0, 0.0, jnp.sin(yaw0 / 2)]))
        d = mjx.make_data(m)
        d = d.replace(qpos=qpos, ctrl=jnp.zeros(m.nu))
        d = mjx.forward(m, d)
        grip = robot.point_world(d, self.grip_body)
        params = opm.select_operator(self.pool if pool is None else pool, operator)
        if schedule is None:
            schedule = opm.random_schedule(k_sch, maneuver)
        op = opm.init_operator(params, schedule, jnp.array([0.0, 0.0, yaw0]), grip, k_op0)
        x_r0 = sensors.relative_state(op.waist, jnp.zeros(2), op.heading, qpos[:2], jnp.zeros(2), yaw0)
        s = EnvState(
            data=d,
            op=op,
            sens=sensors.init_sensors(x_r0),
            tmap=terrain.local_map(m, self.tg, self.cfg.terrain, qpos[:2], yaw0, k_map, self.cfg.sensors.map_seg_error),
            obs=jnp.zeros(sensors.OBS_DIM),
            label=opm.labels(op),
            wrench=jnp.zeros(6),
            t=jnp.zeros(()),
            fallen=jnp.zeros((), bool),
            collided=jnp.zeros((), bool),
            diverged=jnp.zeros((), bool),
            rng=k_next,
            pull_angle=self._pull_angle(rng),
            pull_n=jnp.asarray(self.cfg.pull_n, real()),
            sat=jnp.zeros((), real()),
            fault=None if fault is None else fault.replace(
                held_ft=jnp.zeros(6, real()), held_xr=x_r0.astype(real()), held_obs=jnp.zeros(sensors.OBS_DIM, real())),
        )
        return self.observe(m, s)

    def _pull_angle(self, rng):
        if self.cfg.pull_dir == "random":  # its own stream: the episode's other keys stay as they were
            return jax.random.uniform(jax.random.fold_in(rng, 99), (), minval=-jnp.pi, maxval=jnp.pi)
        return jnp.asarray(PULL_ANGLES[self.cfg.pull_dir], real())

    def sensor_view(self, s: EnvState) -> SensorView:
        """The controller's view of `s` (see SensorView): sensor readings only."""
        d = s.data.replace(xfrc_applied=jnp.zeros_like(s.data.xfrc_applied))
        ft, ft_dot, x_r = s.sens.ft, s.sens.ft_dot, s.sens.x_r
        if s.fault is not None:  # the readings as the faulty sensors give them
            ft, ft_dot = flt.ft_reading(s.fault, s.t, ft, ft_dot)
            x_r = flt.xr_reading(s.fault, s.t, x_r)
        return SensorView(robot=d, ft=ft, ft_dot=ft_dot, x_r=x_r, obs=s.obs, tmap=s.tmap)

    # ---- 500 Hz --------------------------------------------------------------------------------

    def physics_step(self, m: mjx.Model, s: EnvState, tau: jax.Array) -> EnvState:
        """Operator coupling and one MJX step under joint torques tau [12], cut to what the motors deliver
        at the joints' speeds (`robot.motor_torque`: the torque limits and the torque-speed curve)."""
        rng, k_op = jax.random.split(s.rng)
        d = s.data
        grip = robot.point_world(d, self.grip_body)
        grip_vel = robot.point_velocity(d, self.grip_body)
        op, wrench = opm.operator_step(
            s.op, grip, grip_vel, self.grip_home_z, self.grip_body[:2], robot.yaw(d),
            robot.ang_vel_world(d)[2], k_op, self.cfg.rates.dt, terrain.unevenness(m, self.tg, s.op.waist),
        )
        if self.cfg.pull_n or not self.cfg.with_operator:
            # the scripted pull: alone when nobody holds the handle, on top of the operator's otherwise
            t_in = (s.t >= self.cfg.pull_start_s) & (s.t < self.cfg.pull_start_s + self.cfg.pull_s)
            R = robot.base_rot(d)
            along = (jnp.cos(s.pull_angle) * R[:, 0] + jnp.sin(s.pull_angle) * R[:, 1]) * jnp.array([1.0, 1.0, 0.0])
            pull = jnp.concatenate([along * s.pull_n * t_in, jnp.zeros(3)])
            wrench = wrench + pull if self.cfg.with_operator else pull
        lim = jnp.asarray(self.ids.torque_limits, dtype=real())
        if s.fault is not None:  # the person letting go or stumbling; a bystander's push; a weak or dead motor
            wrench = flt.handle_wrench(s.fault, s.t, wrench, grip[:2] - s.op.waist)
            lim = lim * flt.torque_scale(s.fault, s.t)
        # wrench at the grip -> force/torque at the base COM (xfrc_applied convention)
        com = d.xipos[self.ids.base_body]
        torque = wrench[3:] + jnp.cross(grip - com, wrench[:3])
        f_base = wrench[:3] if s.fault is None else wrench[:3] + flt.push_force(s.fault, s.t)
        xfrc = jnp.zeros((m.nbody, 6)).at[self.ids.base_body].set(jnp.concatenate([f_base, torque]))
        tau_out, sat = robot.motor_torque(tau, robot.joint_vel(d, self.ids), lim, self.max_joint_speed,
                                          self.cfg.motor_knee_frac)
        d_in = d.replace(ctrl=tau_out, xfrc_applied=xfrc)
        # the ground friction under each foot (slick patches), from the foot positions of the last step
        m_f = terrain.with_foot_friction(m, self.tg, self.ids.foot_geoms, d.geom_xpos[self.ids.foot_geoms][:, :2])
        d_new = mjx.step(m_f, d_in)
        bad = ~(jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel)))
        bad = bad | (jnp.max(jnp.abs(d_new.qvel)) > DIVERGED_QVEL) | s.diverged
        d_new = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b), d, d_new)
        base = robot.base_pos(d_new)
        h = base[2] - terrain.height(m, self.tg, base[:2])
        fallen = s.fallen | (h < FALL_HEIGHT_M) | (robot.up_z(d_new) < FALL_UP_Z)
        return s.replace(
            data=d_new,
            op=op,
            wrench=wrench,
            t=s.t + self.cfg.rates.dt,
            fallen=fallen,
            collided=s.collided | self.obstacle_contact(d_new),
            diverged=bad,
            rng=rng,
            sat=sat,
        )

    def obstacle_contact(self, d) -> jax.Array:
        """True if the trunk or head penetrates an obstacle."""
        if len(self.ids.obstacle_geoms) == 0:
            return jnp.zeros((), bool)
        # obstacle and body geoms are disjoint, so a row with one of each is an obstacle-body pair
        obst = jnp.any(robot.penetrating_contacts(d, self.ids.obstacle_geoms), axis=1)
        body = jnp.any(robot.penetrating_contacts(d, [self.ids.trunk_geom, self.ids.head_geom]), axis=1)
        return jnp.any(obst & body)

    # ---- 100 Hz --------------------------------------------------------------------------------

    def sense(self, m: mjx.Model, s: EnvState) -> EnvState:
        """F/T, waist-IMU and person-tracker sample (`sensors.sense`)."""
        rng, k = jax.random.split(s.rng)
        d = s.data
        op = s.op
        person = sensors.PersonSignals(
            waist_xy=op.waist, waist_vel=jnp.concatenate([op.waist_vel, op.waist_vz[None]]), heading=op.pelvis_yaw,
            heading_rate=op.pelvis_yaw_rate, cadence_hz=op.params.cadence_hz, step_len_m=op.step_len,
            tilt_std=op.params.imu_tilt_rad,
            pdr_scale=op.params.pdr_scale)
        x_r_true = sensors.relative_state(op.waist, op.waist_vel, op.pelvis_yaw, robot.base_pos(d)[:2],
                                          robot.lin_vel_world(d)[:2], robot.yaw(d))
        ss = sensors.sense(s.sens, self.cfg.sensors, float(self.cfg.rates.sensor_hz), s.wrench, robot.base_rot(d),
                           person, x_r_true, k)
        fault = None if s.fault is None else flt.hold(s.fault, s.t, ss.ft, ss.x_r)
        return s.replace(sens=ss, rng=rng, fault=fault)

    # ---- 50 Hz ---------------------------------------------------------------------------------

    def context(self, m: mjx.Model, s: EnvState, rng) -> jax.Array:
        """Task-context and terrain features xi [9] (eq. 5): from the local map (relief, slope,
        traversability), the obstacle detector (clearance, bearing) and the robot's own velocity
        estimate (legged odometry, with noise)."""
        d = s.data
        mp = s.tmap
        base_xy = robot.base_pos(d)[:2]
        dh = jnp.clip((mp.h.max() - mp.h.min()) / terrain.DH_MAX_M, 0.0, 2.0)
        s_bar = jnp.clip(jnp.mean(mp.s) / terrain.SLOPE_MAX, 0.0, 2.0)
        rho_bar = jnp.mean(mp.rho)
        clear = terrain.obstacle_clearance(m, self.tg, base_xy)
        d_obs = jnp.clip(clear / terrain.OBS_CLEAR_MAX_M, 0.0, 1.0)
        # bearing of the nearest obstacle in the robot frame (zero when none is near)
        bearing = self._nearest_obstacle_bearing(m, base_xy, robot.yaw(d))
        vel = robot.yaw_frame_velocity(d) + self.cfg.sensors.robot_vel_noise * jax.random.normal(rng, (3,))
        return jnp.concatenate([jnp.array([dh, s_bar, rho_bar, d_obs]), bearing * (1 - d_obs), vel])

    def _nearest_obstacle_bearing(self, m, base_xy, yaw):
        if not self.tg.obstacle_geoms:
            return jnp.zeros(2)
        c = m.geom_pos[jnp.asarray(self.tg.obstacle_geoms), :2]
        parked = m.geom_pos[jnp.asarray(self.tg.obstacle_geoms), 2] < -1.0
        dist = jnp.where(parked, 1e3, jnp.linalg.norm(c - base_xy, axis=-1))
        v = c[jnp.argmin(dist)] - base_xy
        ang = jnp.arctan2(v[1], v[0]) - yaw
        return jnp.array([jnp.cos(ang), jnp.sin(ang)])

    def observe(self, m: mjx.Model, s: EnvState) -> EnvState:
        """Assembles o_k (eq. 5) from the sensors' readings, and the (ground-truth) labels."""
        rng, k = jax.random.split(s.rng)
        obs = sensors.observation(s.sens, self.context(m, s, k))
        if s.fault is None:
            return s.replace(obs=obs, label=opm.labels(s.op), rng=rng)
        fault = flt.hold_obs(s.fault, s.t, obs)
        obs = flt.obs_reading(s.fault, s.t, obs, s.sens.ft, s.sens.ft_dot, s.sens.x_r)
        return s.replace(obs=obs, label=opm.labels(s.op), rng=rng, fault=fault)

    # ---- 10 Hz ---------------------------------------------------------------------------------

    def perceive(self, m: mjx.Model, s: EnvState) -> EnvState:
        """Local terrain map M_k (eq. 33) from the (noisy) height-map sensor."""
        rng, k = jax.random.split(s.rng)
        d = s.data
        tmap = terrain.local_map(m, self.tg, self.cfg.terrain, robot.base_pos(d)[:2], robot.yaw(d), k,
                                 self.cfg.sensors.map_seg_error)
        if s.fault is not None:  # a stale map or holes in it
            tmap = flt.map_reading(s.fault, s.t, tmap, s.tmap, robot.base_pos(d)[:2], robot.yaw(d))
        return s.replace(tmap=tmap, rng=rng)

    # ---- records -------------------------------------------------------------------------------

    def record(self, s: EnvState) -> StepRecord:
        d = s.data
        return StepRecord(
            obs=s.obs,
            label=s.label,
            base_pos=robot.base_pos(d),
            yaw=robot.yaw(d),
            vel=robot.yaw_frame_velocity(d),
            wrench=s.wrench,
            ft=s.sens.ft,
            ref=s.op.ref,
            waist=s.op.waist,
            feet=d.geom_xpos[self.ids.foot_geoms],
            fallen=s.fallen,
            collided=s.collided,
            diverged=s.diverged,
            sat=s.sat,
            qpos=d.qpos if self.cfg.record_qpos else None,
            fault_on=None if s.fault is None else flt.any_active(s.fault, s.t),
        )


def make_env(cfg: EnvConfig) -> GuidanceEnv:
    return GuidanceEnv(cfg)


def maneuver_id(name: str) -> int:
    (name,) = check_names("maneuver", name, MANEUVERS)
    return MANEUVERS.index(name)


def operator_id(i) -> int:
    if not (isinstance(i, (int, np.integer)) and 0 <= int(i) < opm.N_POOL):
        raise ValueError(f"operator={i!r} is not allowed: expected an id in [0, {opm.N_POOL})")
    return int(i)
