"""Configuration: frozen dataclasses built by factories, validated at construction.

Defaults carry the paper's values (Table I, eq. 21 risk weights) with the equation number.
Override from the command line with `override(cfg, ["env.n_envs=64", ...])`; configs are never
mutated in place (`dataclasses.replace` returns a new one).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

TERRAINS = ("asphalt", "leaf_soil", "rocky_mossy", "grass", "rough", "blocks")
MANEUVERS = ("forward", "backward", "leftward", "rightward", "s_bend")  # class order of Table II
N_OPERATORS = 10  # the fixed pool (0-9); ids 10-19 are the out-of-distribution set
N_POOL = 20
TRAIN_OPERATORS = tuple(range(8))  # training and validation operators (intent data, the baselines' tuning)
TEST_OPERATORS = (8, 9)  # held-out operators: the evaluation's people
SPLITS = ("train", "val", "test", "ood")  # intent-data splits by operator (OOD: ids N_OPERATORS..N_POOL-1)
PULL_DIRS = ("lateral", "forward", "backward", "random")  # EnvConfig.pull_dir; base-frame angles below
PULL_ANGLES = {"lateral": 1.5707963, "forward": 0.0, "backward": 3.1415927}


class ConfigError(ValueError):
    """A configuration value is not allowed. The message names field, value and what is allowed."""


def _require(cond: bool, field: str, value: Any, allowed: str) -> None:
    if not cond:
        raise ConfigError(f"{field}={value!r} is not allowed: expected {allowed}")


def check_names(field: str, names, allowed) -> tuple:
    """Checks that every name is in `allowed`; returns them as a tuple."""
    names = (names,) if isinstance(names, str) else tuple(names)
    _require(len(names) > 0, field, names, f"a non-empty selection of {list(allowed)}")
    for n in names:
        _require(n in allowed, field, n, f"one of {list(allowed)}")
    return names


@dataclasses.dataclass(frozen=True)
class RatesConfig:
    """Multi-rate schedule of Table I (Hz)."""

    physics_hz: int = 500  # joint loop / WBC, Table I
    sensor_hz: int = 100  # F/T, waist IMU, foothold/gait update, Table I
    control_hz: int = 50  # shared control, Table I
    map_hz: int = 10  # RGB-D local height map, Table I

    def __post_init__(self):
        for f in ("physics_hz", "sensor_hz", "control_hz", "map_hz"):
            v = getattr(self, f)
            _require(isinstance(v, int) and v > 0, f"rates.{f}", v, "a positive integer")
        _require(self.physics_hz % self.sensor_hz == 0, "rates.sensor_hz", self.sensor_hz,
                 f"a divisor of physics_hz={self.physics_hz}")
        _require(self.sensor_hz % self.control_hz == 0, "rates.control_hz", self.control_hz,
                 f"a divisor of sensor_hz={self.sensor_hz}")
        _require(self.control_hz % self.map_hz == 0, "rates.map_hz", self.map_hz,
                 f"a divisor of control_hz={self.control_hz}")

    @property
    def dt(self) -> float:
        return 1.0 / self.physics_hz

    @property
    def physics_per_sensor(self) -> int:
        return self.physics_hz // self.sensor_hz

    @property
    def sensor_per_control(self) -> int:
        return self.sensor_hz // self.control_hz

    @property
    def control_per_map(self) -> int:
        return self.control_hz // self.map_hz

    @property
    def physics_per_map(self) -> int:
        return self.physics_hz // self.map_hz


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """Heightfield grid shared by all environments (per-env heights/friction are model fields)."""

    half_extent_m: float = 4.5  # square terrain of 9 m side centred on the start
    n_grid: int = 121  # vertices per side -> 0.075 m spacing
    z_scale_m: float = 0.4  # hfield elevation scale (size[2])
    base_m: float = 0.1  # depth below the lowest point (size[3]); ground level z=0 sits base_m up
    n_obstacles: int = 3  # 2 boxes + 1 cylinder per env, parked out of the way when unused
    map_cells: int = 11  # local map M_k (eq. 33) is map_cells x map_cells
    map_res_m: float = 0.1
    map_ahead_m: float = 0.25  # map centre ahead of the base (forward-facing RGB-D camera)
    map_noise_m: float = 0.005  # height-map noise std
    # Newton solver iterations (MJX runs the most any env needs under vmap; reverse-mode gradients
    # need exactly 1, MJX runs more in a while_loop). Rough, nominal footholds, 64 envs x 20 s at
    # ls_iterations 2 and explicit damping (before the slick patches): 1: 3/64 falls, 2: 1/64,
    # 3: 0/64; blocks, leaf soil, rocky/mossy and the 25 N pull: 0/64 at 2. H100 bare MJX at 16384
    # envs: 1 iteration 3.92M against 4 at 2.11M steps/s (ls 8, 16 contacts; 5a7d087).
    solver_iterations: int = 2
    # Line-search iterations of the solver; MJX runs all of them under vmap. H100 bare MJX at 16384
    # envs, implicit damping: 1: 2.70M, 2: 2.52M, 4: 2.36M steps/s. Rough 64 envs x 20 s, nominal
    # footholds, explicit damping: 1 iteration fell 1/64 (2/64 with implicit damping), 2 and 4: 0/64.
    ls_iterations: int = 2
    # MJX `max_contact_points`: keep only the N deepest of the scene's (condim-3: feet-terrain and
    # body-obstacle) contacts (-1: all). The hfield-sphere test emits up to 4 contacts per foot,
    # mostly duplicates. 8 with ls_iterations 4 against all 16 with 8: bare MJX 2.37M vs 1.76M
    # steps/s at 16384 envs on an H100 (eval/results/benchmark_h100_variants.json); on the CPU, rough
    # and blocks 32 envs x 20 s, no fall, no slip, mean margin within 0.003 cm in both settings.
    max_contact_points: int = 8
    # Time constant (s) of the foot-ground contact in the compiled scene (MuJoCo solref[0] of the
    # terrain geom, copied to the feet, which have contact priority); `terrain.batch_model` writes each env's from
    # its terrain class (TerrainSpec.contact_timeconst_s). MuJoCo's default 0.02 let a loaded foot
    # sink ~10 mm and creep sideways inside the friction cone: on asphalt 15 % of stance samples moved
    # > 0.12 m/s at a median |f_t|/f_n of 0.11 (friction 0.9) (rough, 16 envs x 8 s: slip rate 0.081 at 0.02, 0.022
    # at 0.005). MuJoCo needs >= 2 physics steps.
    contact_timeconst_s: float = 0.005
    cone: str = "pyramidal"  # MuJoCo friction cone of the solver: pyramidal (4 rows/contact) or elliptic (3)
    # Euler integrator with the joint damping integrated implicitly (MuJoCo's default; one more
    # factorisation of M per step) or explicitly (False: MuJoCo flag eulerdamp="disable"). The Go2's
    # 2 Nms/rad with >= 0.01 kg m^2 armature is far inside explicit stability (dt b / I <= 0.4 < 2);
    # H100 bare MJX at 16384 envs 2.48M vs 2.36M steps/s. The elliptic cone (3 rows a contact, not 4)
    # was slower there: 2.23M with explicit damping and 1 line-search iteration.
    implicit_damping: bool = False

    def __post_init__(self):
        _require(self.half_extent_m > 1.0, "terrain.half_extent_m", self.half_extent_m, "> 1.0 m")
        _require(isinstance(self.n_grid, int) and self.n_grid >= 8, "terrain.n_grid", self.n_grid,
                 "an integer >= 8")
        _require(self.z_scale_m > 0, "terrain.z_scale_m", self.z_scale_m, "> 0")
        _require(self.base_m > 0, "terrain.base_m", self.base_m, "> 0")
        _require(0 < self.base_m < self.z_scale_m, "terrain.base_m", self.base_m,
                 f"in (0, z_scale_m={self.z_scale_m})")
        _require(isinstance(self.n_obstacles, int) and self.n_obstacles >= 0,
                 "terrain.n_obstacles", self.n_obstacles, "a non-negative integer")
        _require(isinstance(self.map_cells, int) and self.map_cells >= 3 and self.map_cells % 2 == 1,
                 "terrain.map_cells", self.map_cells, "an odd integer >= 3")
        _require(self.map_res_m > 0, "terrain.map_res_m", self.map_res_m, "> 0")
        _require(self.map_noise_m >= 0, "terrain.map_noise_m", self.map_noise_m, ">= 0")
        _require(isinstance(self.solver_iterations, int) and self.solver_iterations >= 1,
                 "terrain.solver_iterations", self.solver_iterations, "an integer >= 1")
        _require(isinstance(self.ls_iterations, int) and self.ls_iterations >= 1,
                 "terrain.ls_iterations", self.ls_iterations, "an integer >= 1")
        _require(isinstance(self.max_contact_points, int) and (self.max_contact_points == -1
                 or self.max_contact_points >= 1), "terrain.max_contact_points",
                 self.max_contact_points, "-1 (all) or a positive integer")
        _require(self.contact_timeconst_s > 0, "terrain.contact_timeconst_s", self.contact_timeconst_s, "> 0 s")
        _require(self.cone in ("pyramidal", "elliptic"), "terrain.cone", self.cone, "'pyramidal' or 'elliptic'")
        _require(isinstance(self.implicit_damping, bool), "terrain.implicit_damping", self.implicit_damping,
                 "a boolean")

    @property
    def spacing_m(self) -> float:
        return 2 * self.half_extent_m / (self.n_grid - 1)


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """Sensing of Table I and the sensor models of `uasc_jax.envs.sensors` (units in comments)."""

    ft_cutoff_hz: float = 8.0  # Table I: 8 Hz low-pass on the F/T signal
    ft_force_noise_n: float = 0.3  # F/T force noise std (N)
    ft_torque_noise_nm: float = 0.02  # F/T torque noise std (N m)
    # waist IMU (MEMS accelerometer + gyro worn at the operator's waist; body vibration included)
    imu_acc_noise: float = 0.15  # accelerometer white noise std per 100 Hz sample (m/s^2)
    imu_acc_bias_walk: float = 0.005  # accelerometer bias random walk (m/s^2 per sqrt(s))
    imu_gyro_noise: float = 0.02  # gyro white noise std (rad/s)
    imu_gyro_bias_walk: float = 0.002  # gyro bias random walk (rad/s per sqrt(s))
    imu_tilt_tau_s: float = 5.0  # correlation time of the attitude error (std: per-person imu_tilt_rad)
    # waist velocity estimator: strapdown integration with step-length speed aiding (Zijlstra & Hof 2003)
    vel_aid_tau_s: float = 1.5  # time constant of the speed aiding (s)
    zupt_tau_s: float = 0.3  # decay of the velocity estimate when no steps are detected (s)
    step_amp_ms2: float = 0.12  # vertical-acceleration amplitude above which steps are detected (m/s^2)
    # robot-side tracking of the person (rear depth camera): x_r of eq. (4)
    track_pos_noise_m: float = 0.03  # position noise std (m)
    track_psi_noise_rad: float = 0.12  # relative heading noise std (rad)
    track_alpha: float = 0.3  # alpha-beta filter gains of the tracker (100 Hz)
    track_beta: float = 0.05
    track_psi_tau_s: float = 0.15  # relative heading smoothing (s)
    robot_vel_noise: float = 0.03  # the robot's own velocity estimate (legged odometry) noise std (m/s, rad/s)
    map_seg_error: float = 0.05  # probability that a map cell's terrain segmentation (friction) is wrong

    def __post_init__(self):
        _require(self.ft_cutoff_hz > 0, "sensors.ft_cutoff_hz", self.ft_cutoff_hz, "> 0")
        for f in ("ft_force_noise_n", "ft_torque_noise_nm", "imu_acc_noise", "imu_acc_bias_walk", "imu_gyro_noise",
                  "imu_gyro_bias_walk", "step_amp_ms2", "track_pos_noise_m", "track_psi_noise_rad",
                  "robot_vel_noise"):
            v = getattr(self, f)
            _require(v >= 0, f"sensors.{f}", v, ">= 0")
        for f in ("imu_tilt_tau_s", "vel_aid_tau_s", "zupt_tau_s", "track_psi_tau_s"):
            v = getattr(self, f)
            _require(v > 0, f"sensors.{f}", v, "> 0 s")
        for f in ("track_alpha", "track_beta", "map_seg_error"):
            v = getattr(self, f)
            _require(0 <= v <= 1, f"sensors.{f}", v, "in [0, 1]")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The batched guidance environment."""

    terrains: tuple = TERRAINS
    maneuvers: tuple = MANEUVERS
    operators: tuple = tuple(range(N_OPERATORS))
    n_envs: int = 16
    episode_s: float = 10.0
    with_obstacles: bool = True
    with_operator: bool = True  # False: nobody holds the handle (zero wrench)
    # calibration knobs: ("field*factor", ...) scales the centre and spread of population fields
    # (uasc_jax.envs.population.POPULATION) before the fixed draw; () is the documented population
    population_scale: tuple = ()
    # scripted handle pull: pull_n newtons from pull_start_s for pull_s seconds along pull_dir in the
    # base frame (PULL_DIRS: lateral = +y, forward = +x, backward = -x, random = a direction drawn per
    # episode); the only handle force when with_operator=False, added to the operator's otherwise
    pull_n: float = 0.0
    pull_start_s: float = 2.0
    pull_s: float = 0.5
    pull_dir: str = "lateral"
    # the motors' torque-speed curve (`robot.motor_torque`): the peak torque flat up to this share of the
    # no-load joint speed (30.1 rad/s), then falling linearly to zero at it; 1.0: a flat limit
    motor_knee_frac: float = 0.5
    record_qpos: bool = False  # StepRecord.qpos: every 50 Hz record carries the full qpos (eval/render.py)
    rates: RatesConfig = dataclasses.field(default_factory=RatesConfig)
    terrain: TerrainConfig = dataclasses.field(default_factory=TerrainConfig)
    sensors: SensorConfig = dataclasses.field(default_factory=SensorConfig)

    def __post_init__(self):
        object.__setattr__(self, "terrains", check_names("env.terrains", self.terrains, TERRAINS))
        object.__setattr__(self, "maneuvers", check_names("env.maneuvers", self.maneuvers, MANEUVERS))
        ops = tuple(self.operators)
        _require(len(ops) > 0 and all(isinstance(o, int) and 0 <= o < N_POOL for o in ops),
                 "env.operators", self.operators, f"a non-empty list of ids in [0, {N_POOL})")
        object.__setattr__(self, "operators", ops)
        object.__setattr__(self, "population_scale", tuple(self.population_scale))
        for item in self.population_scale:
            ok = isinstance(item, str) and item.count("*") == 1
            if ok:
                name, fac = item.split("*")
                try:
                    ok = float(fac) > 0
                except ValueError:
                    ok = False
            _require(ok, "env.population_scale", item, "entries 'field*factor' with a positive factor")
        _require(isinstance(self.n_envs, int) and self.n_envs > 0, "env.n_envs", self.n_envs,
                 "a positive integer")
        _require(self.pull_dir in PULL_DIRS, "env.pull_dir", self.pull_dir, f"one of {list(PULL_DIRS)}")
        _require(isinstance(self.motor_knee_frac, (int, float)) and 0.0 <= self.motor_knee_frac <= 1.0,
                 "env.motor_knee_frac", self.motor_knee_frac, "a share of the no-load speed in [0, 1]")
        _require(self.pull_n >= 0 and self.pull_s >= 0, "env.pull_n/pull_s", (self.pull_n, self.pull_s), ">= 0")
        _require(self.episode_s > 0, "env.episode_s", self.episode_s, "> 0 s")
        if not self.with_obstacles and self.terrain.n_obstacles:
            # no obstacle geoms in the scene at all: parked ones never touch anything, but MJX
            # still runs their box-box / capsule-box tests and carries their contact rows
            object.__setattr__(self, "terrain", dataclasses.replace(self.terrain, n_obstacles=0))

    @property
    def n_map_ticks(self) -> int:
        """Number of 10 Hz blocks in one episode."""
        return max(1, int(round(self.episode_s * self.rates.map_hz)))


def env_config(**overrides) -> EnvConfig:
    """Factory for the default environment configuration."""
    return EnvConfig(**overrides)


def _coerce(old: Any, text: str) -> Any:
    if isinstance(old, bool):
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ConfigError(f"expected a boolean, got {text!r}")
    if isinstance(old, int):
        return int(text)
    if isinstance(old, float):
        return float(text)
    if isinstance(old, tuple):
        vals = json.loads(text) if text.startswith("[") else text.split(",")
        return tuple(vals)
    return text


def override(cfg, assignments: list[str]):
    """Returns a copy of a (nested) frozen config with `a.b=value` assignments applied."""
    for a in assignments:
        if "=" not in a:
            raise ConfigError(f"override {a!r} is malformed: expected field=value")
        path, text = a.split("=", 1)
        keys = path.split(".")
        if keys and keys[0] in ("env", "cfg"):
            keys = keys[1:]
        cfg = _replace_path(cfg, keys, text, path)
    return cfg


def _replace_path(cfg, keys, text, full):
    names = {f.name for f in dataclasses.fields(cfg)}
    if not keys or keys[0] not in names:
        raise ConfigError(f"override {full!r}: unknown field; allowed: {sorted(names)}")
    old = getattr(cfg, keys[0])
    if len(keys) == 1:
        try:
            new = _coerce(old, text)
        except (ValueError, json.JSONDecodeError) as e:
            raise ConfigError(f"override {full}={text!r}: {e}") from None
    else:
        new = _replace_path(old, keys[1:], text, full)
    return dataclasses.replace(cfg, **{keys[0]: new})
