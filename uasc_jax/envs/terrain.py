"""Procedural terrains, their batched model fields, and JAX terrain queries.

Generation (numpy, at construction) writes per-environment heights, ground friction and obstacle
placement; they become batched fields of one `mjx.Model` (`batch_model`). The JAX queries read
the *same* model fields, so what the controller perceives is what the physics collides with:

* `height` follows MuJoCo's own heightfield triangulation (each cell split along the diagonal
  from (c, r) to (c+1, r+1)), so it agrees with `mujoco.mj_ray` (tested);
* `slope`, `roughness`, `traversability` (rho), `obstacle_clearance` / `occupancy`;
* `friction_at`: the ground friction map (slick patches), stored as the scene's second heightfield
  ("friction", never collided with) and applied to the feet before each physics step
  (`with_foot_friction`), so the physics slides where the map says the ground is slick;
* `local_map` is M_k of eq. (33), sampled around the robot with sensor noise at 10 Hz.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from uasc_jax.config import TERRAINS, ConfigError, TerrainConfig, check_names
from uasc_jax.constants import Go2Ids
from uasc_jax.envs.scene import (
    FRICTION_SCALE,
    OBSTACLE_BOX_HALF,
    OBSTACLE_CYL_RADIUS,
    PARKED_Z,
    check_contact_timeconst,
    obstacle_slots,
)
from uasc_jax.numerics import from_heading, real


@dataclasses.dataclass(frozen=True)
class TerrainSpec:
    """Roughness statistics and ground friction of one terrain type."""

    sigma_m: float  # std of the smooth height noise
    corr_m: float  # correlation length of the noise
    friction: float  # ground sliding friction (unique per class: decodes the class, see terrain_class)
    rocks_per_m2: float = 0.0  # rocky bumps (Gaussian, 2-4 cm)
    block_m: float = 0.0  # block edge (0: no blocks)
    block_max_m: float = 0.0  # block heights uniform in [0, block_max_m]
    # foot-ground contact time constant (MuJoCo solref[0] of the terrain geom, s): firm ground 0.005;
    # the compliant floors (leaf litter, moss, grass) 0.01. At 0.005 everywhere, leaf soil (friction
    # 0.5) had 3/64 nominal-foothold falls in 20 s from harsh touchdowns; at 0.01, 0/64 (both modes)
    contact_timeconst_s: float = 0.005
    # Slick patches (wet leaves, mud, algae on rock): a fraction `slick_frac` of the ground outside the
    # spawn area, in blobs of scale `slick_corr_m`, has sliding friction `slick_friction` instead of
    # `friction`. The WBC's friction cone keeps the class value (it knows the class, not the patch);
    # the local map sees the patches (TerrainMap.mu), which the terrain-aware footholds avoid.
    slick_frac: float = 0.0
    slick_friction: float = 0.0
    slick_corr_m: float = 0.05


# Slick patches of the rough and block terrains (see TerrainSpec.slick_frac)
SLICK_FRAC = 0.2
SLICK_FRICTION = 0.2
# Terrain types of Table I. Heights in metres; friction from typical foot-ground values.
TERRAIN_SPECS = {
    "asphalt": TerrainSpec(sigma_m=0.001, corr_m=0.3, friction=0.90),
    "leaf_soil": TerrainSpec(sigma_m=0.008, corr_m=0.25, friction=0.50, contact_timeconst_s=0.01),
    "rocky_mossy": TerrainSpec(sigma_m=0.008, corr_m=0.3, friction=0.45, rocks_per_m2=1.5, contact_timeconst_s=0.01),
    "grass": TerrainSpec(sigma_m=0.006, corr_m=0.2, friction=0.60, contact_timeconst_s=0.01),
    "rough": TerrainSpec(sigma_m=0.015, corr_m=0.15, friction=0.75, slick_frac=SLICK_FRAC,
                         slick_friction=SLICK_FRICTION),
    "blocks": TerrainSpec(sigma_m=0.002, corr_m=0.3, friction=0.80, block_m=0.3, block_max_m=0.04,
                          slick_frac=SLICK_FRAC, slick_friction=SLICK_FRICTION),
}
assert tuple(TERRAIN_SPECS) == TERRAINS
TERRAIN_FRICTION = np.array([TERRAIN_SPECS[t].friction for t in TERRAINS])
TERRAIN_TIMECONST = np.array([TERRAIN_SPECS[t].contact_timeconst_s for t in TERRAINS])
SPAWN_FLAT_RADIUS_M = (0.45, 0.8)  # terrain is blended to flat inside the spawn area


def _smooth_noise(rng: np.random.Generator, n: int, spacing: float, sigma: float, corr: float):
    z = rng.standard_normal((n, n))
    z = ndimage.gaussian_filter(z, corr / spacing, mode="wrap")
    return z / (z.std() + 1e-12) * sigma


def grid_xy(tc: TerrainConfig):
    """World x, y [n_grid (rows, y), n_grid (cols, x)] of the heightfield vertices."""
    xs = np.linspace(-tc.half_extent_m, tc.half_extent_m, tc.n_grid)
    return np.meshgrid(xs, xs)  # X varies along columns, Y along rows


def generate_heights(name: str, tc: TerrainConfig, rng: np.random.Generator, spec: TerrainSpec | None = None) -> np.ndarray:
    """Heights [n_grid (rows, y), n_grid (cols, x)] in metres relative to ground level 0 (`spec`: another
    spec than the terrain's own, e.g. `CourseConfig.spec`)."""
    (name,) = check_names("terrain", name, TERRAINS)
    spec = TERRAIN_SPECS[name] if spec is None else spec
    h = _smooth_noise(rng, tc.n_grid, tc.spacing_m, spec.sigma_m, spec.corr_m)
    X, Y = grid_xy(tc)
    if spec.rocks_per_m2 > 0:
        k = rng.poisson(spec.rocks_per_m2 * (2 * tc.half_extent_m) ** 2)
        for cx, cy, amp, rad in zip(
            rng.uniform(-tc.half_extent_m, tc.half_extent_m, k),
            rng.uniform(-tc.half_extent_m, tc.half_extent_m, k),
            rng.uniform(0.02, 0.04, k),
            rng.uniform(0.06, 0.12, k),
        ):
            h += amp * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * rad**2))
    if spec.block_m > 0:
        nb = int(np.ceil(2 * tc.half_extent_m / spec.block_m)) + 1
        blocks = rng.uniform(0.0, spec.block_max_m, (nb, nb))
        bi = np.clip(((Y + tc.half_extent_m) / spec.block_m).astype(int), 0, nb - 1)
        bj = np.clip(((X + tc.half_extent_m) / spec.block_m).astype(int), 0, nb - 1)
        h += blocks[bi, bj]
    r = np.hypot(X, Y)
    r0, r1 = SPAWN_FLAT_RADIUS_M
    w = np.clip((r - r0) / (r1 - r0), 0.0, 1.0)
    w = w * w * (3 - 2 * w)
    return h * w


def generate_friction(name: str, tc: TerrainConfig, rng: np.random.Generator, spec: TerrainSpec | None = None) -> np.ndarray:
    """Ground friction map [n_grid (rows, y), n_grid (cols, x)]: the class friction, with slick
    patches (TerrainSpec.slick_*) outside the spawn area (`spec`: as in `generate_heights`)."""
    (name,) = check_names("terrain", name, TERRAINS)
    spec = TERRAIN_SPECS[name] if spec is None else spec
    n = tc.n_grid
    mu = np.full((n, n), spec.friction)
    if spec.slick_frac > 0:
        z = _smooth_noise(rng, n, tc.spacing_m, 1.0, spec.slick_corr_m)
        X, Y = grid_xy(tc)
        outside = np.hypot(X, Y) > SPAWN_FLAT_RADIUS_M[1]
        slick = outside & (z > np.quantile(z[outside], 1.0 - spec.slick_frac))
        mu[slick] = spec.slick_friction
    return mu


def hfield_data(h: np.ndarray, mu: np.ndarray, tc: TerrainConfig) -> np.ndarray:
    """The scene's whole `hfield_data`: terrain heights h, then the friction map mu (both [n, n])."""
    if mu.min() <= 0 or mu.max() > FRICTION_SCALE:
        raise ValueError(f"friction map [{mu.min():.3f}, {mu.max():.3f}] outside (0, {FRICTION_SCALE}]")
    return np.concatenate([heights_to_data(h, tc), (mu / FRICTION_SCALE).reshape(-1).astype(np.float32)])


def heights_to_data(h: np.ndarray, tc: TerrainConfig) -> np.ndarray:
    """MuJoCo hfield data (row-major, [0, 1]) for heights h; ground z=0 at data=base_m/z_scale."""
    data = (h + tc.base_m) / tc.z_scale_m
    if data.min() < 0 or data.max() > 1:
        raise ValueError(
            f"terrain heights [{h.min():.3f}, {h.max():.3f}] m exceed the hfield range "
            f"[{-tc.base_m}, {tc.z_scale_m - tc.base_m}] m (terrain.z_scale_m / terrain.base_m)"
        )
    return data.reshape(-1).astype(np.float32)


def place_obstacles(tc: TerrainConfig, rng: np.random.Generator, active: bool) -> np.ndarray:
    """World positions [n_obstacles, 3] of the obstacle geoms.

    Obstacles stand in a ring 1.0-3.5 m from the start, off the straight maneuver axes by at
    least 0.45 m (so a route passes beside, not through, them), or are parked below ground.
    """
    pos = np.zeros((tc.n_obstacles, 3))
    for i, kind in enumerate(obstacle_slots(tc.n_obstacles)):
        if not active:
            pos[i] = (0.0, 0.0, PARKED_Z)
            continue
        while True:
            x, y = rng.uniform(-3.5, 3.5, 2)
            if 1.0 < np.hypot(x, y) < 3.5 and min(abs(x), abs(y)) > 0.45:
                break
        z = OBSTACLE_BOX_HALF[2] if kind == "box" else 0.0
        pos[i] = (x, y, z)
    return pos


@dataclasses.dataclass(frozen=True)
class TerrainBatch:
    """Per-environment terrain of a batch (numpy)."""

    names: tuple  # [B] terrain type names
    class_ids: np.ndarray  # [B]
    heights: np.ndarray  # [B, n, n] metres
    friction: np.ndarray  # [B, n, n] ground friction map
    obstacle_pos: np.ndarray  # [B, n_obstacles, 3]


def make_terrain_batch(
    names, tc: TerrainConfig, seed: int, with_obstacles: bool = True
) -> TerrainBatch:
    """Generates the terrain of each environment; `names` has one terrain name per env. `seed` is
    one int for the batch, or one int per env (then an env's terrain does not depend on the batch
    it is generated in)."""
    names = check_names("terrain", names, TERRAINS)
    if not np.isscalar(seed):
        seeds = [int(x) for x in seed]
        if len(seeds) != len(names):
            raise ValueError(f"make_terrain_batch: {len(seeds)} seeds for {len(names)} terrains")
        parts = [make_terrain_batch([n], tc, s, with_obstacles) for n, s in zip(names, seeds)]
        return TerrainBatch(names=names, class_ids=np.concatenate([p.class_ids for p in parts]),
                            heights=np.concatenate([p.heights for p in parts]),
                            friction=np.concatenate([p.friction for p in parts]),
                            obstacle_pos=np.concatenate([p.obstacle_pos for p in parts]))
    rng = np.random.default_rng(seed)
    heights = np.stack([generate_heights(n, tc, rng) for n in names])
    obst = np.stack([place_obstacles(tc, rng, with_obstacles) for _ in names])
    # own stream: the heights and obstacles of a seed are the same with or without slick patches
    rng_mu = np.random.default_rng([seed, 1])
    friction = np.stack([generate_friction(n, tc, rng_mu) for n in names])
    ids = np.array([TERRAINS.index(n) for n in names])
    return TerrainBatch(names=names, class_ids=ids, heights=heights, friction=friction, obstacle_pos=obst)


def batch_model(mx, ids: Go2Ids, tb: TerrainBatch, tc: TerrainConfig):
    """Returns (batched mjx.Model, in_axes) carrying each env's terrain, friction map, contact time
    constant and obstacles.

    The feet have contact priority over the terrain (scene.compile_scene), so the feet's friction
    and solref are what the contacts use: both start as the terrain class's, and the sliding
    friction of each foot is set from the friction map before each step (`with_foot_friction`)."""
    B = len(tb.names)
    data = np.stack([hfield_data(h, mu, tc) for h, mu in zip(tb.heights, tb.friction)])
    friction = np.repeat(np.asarray(mx.geom_friction)[None], B, axis=0)
    ground = np.r_[ids.terrain_geom, ids.foot_geoms]  # the feet carry the ground's parameters
    friction[:, ground, 0] = TERRAIN_FRICTION[tb.class_ids][:, None]
    solref = np.repeat(np.asarray(mx.geom_solref)[None], B, axis=0)
    solref[:, ground, 0] = TERRAIN_TIMECONST[tb.class_ids][:, None]
    for name, spec in TERRAIN_SPECS.items():
        check_contact_timeconst(f"TERRAIN_SPECS[{name!r}].contact_timeconst_s", spec.contact_timeconst_s,
                                float(mx.opt.timestep))
    gpos = np.repeat(np.asarray(mx.geom_pos)[None], B, axis=0)
    if len(ids.obstacle_geoms):
        gpos[:, ids.obstacle_geoms] = tb.obstacle_pos
    fields = {
        "hfield_data": jnp.asarray(data),
        "geom_friction": jnp.asarray(friction, dtype=jnp.float32),
        "geom_solref": jnp.asarray(solref, dtype=jnp.float32),
        "geom_pos": jnp.asarray(gpos, dtype=jnp.float32),
    }
    m_b = mx.tree_replace(fields)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx)
    in_axes = in_axes.tree_replace({k: 0 for k in fields})
    return m_b, in_axes


# ----------------------------------------------------------------------------------------------
# The evaluation course (paper Sec. VI-C): every scenario the same length and layout along its
# route axis: a start on asphalt, a rough or block section with slick patches, an obstacle zone
# (asphalt, obstacles beside the route), and the end region.
# ----------------------------------------------------------------------------------------------

COURSE_SECTION_M = (0.8, 2.0)  # along-route extent of the rough/block section (m from the start)
COURSE_OBSTACLE_M = (2.2, 3.0)  # along-route extent of the obstacle zone
COURSE_END_M = 3.4  # the end region starts here
# where the person stops leading and stands (the robot's progress, m): 0.4 m into the end region, so that
# the course has 0.8 m of asphalt after the obstacle zone (fig. 5's "after") and the robot, which stops
# about (speed x 0.65 s) past the line, stands inside the terrain's edge (half_extent_m 4.5 m) for the
# rest of the trial (before, people walked on until the time limit and led the robot off the edge)
COURSE_FINISH_M = 3.8
COURSE_RAMP_M = 0.1  # height/friction transitions between sections
COURSE_CLEARANCE_M = (0.15, 0.3)  # lateral gap between the robot's side and an obstacle on a straight pass


@dataclasses.dataclass(frozen=True)
class CourseConfig:
    """The physical knobs of the evaluation course that the world calibration sweeps
    (`train/calibrate_world.py`); the defaults are the calibrated course. All are properties of an outdoor
    course, never of a method: every configuration of a batch meets the same ground.

    slick_frac, slick_friction   share of the rough/block section's ground in slick patches (wet leaves,
                                 mud, algae on rock) and their sliding friction (TerrainSpec.slick_*)
    asphalt_slick_frac           slick patches on the asphalt parts too (leaf litter, wet grass on the
                                 path), friction `asphalt_slick_friction`; 0: none (drawn from their own
                                 random stream, so the rest of a seed's course is the same either way)
    rough_sigma_m                height-noise std of the rough section (TerrainSpec.sigma_m)
    block_max_m                  block heights of the block section, uniform in [0, block_max_m]
    clearance_m                  lateral gap between the robot's side and an obstacle on a straight pass
    """

    # the defaults: the world calibrated on Table II's FOG row (`train.calibrate_world`, sweep 9 of
    # eval/results/calibrate_world_gpu/, docs/human_and_world.md); PRE_CALIBRATION_COURSE is the course before
    slick_frac: float = 0.4
    slick_friction: float = 0.1
    asphalt_slick_frac: float = 0.4
    asphalt_slick_friction: float = SLICK_FRICTION
    rough_sigma_m: float = 0.015
    block_max_m: float = 0.04
    clearance_m: tuple = (0.04, 0.15)

    def __post_init__(self):
        for f in ("slick_frac", "asphalt_slick_frac"):
            v = getattr(self, f)
            if not 0.0 <= v < 1.0:
                raise ConfigError(f"course.{f}={v!r} is not allowed: expected a share in [0, 1)")
        for f in ("slick_friction", "asphalt_slick_friction"):
            v = getattr(self, f)
            if not 0.0 < v <= FRICTION_SCALE:
                raise ConfigError(f"course.{f}={v!r} is not allowed: expected a friction in (0, {FRICTION_SCALE}]")
        if not 0.0 <= self.rough_sigma_m <= 0.05:
            raise ConfigError(f"course.rough_sigma_m={self.rough_sigma_m!r} is not allowed: expected [0, 0.05] m")
        if not 0.0 <= self.block_max_m <= 0.12:
            raise ConfigError(f"course.block_max_m={self.block_max_m!r} is not allowed: expected [0, 0.12] m "
                              "(the Go2 steps over about 0.1 m)")
        c = tuple(float(x) for x in self.clearance_m)
        if len(c) != 2 or not 0.0 <= c[0] <= c[1] <= 1.0:
            raise ConfigError(f"course.clearance_m={self.clearance_m!r} is not allowed: expected (low, high), "
                              "0 <= low <= high <= 1 m")
        object.__setattr__(self, "clearance_m", c)  # a tuple: the config is hashable (one course per entry)

    def spec(self, name: str) -> TerrainSpec:
        """The section terrain `name`'s spec with this course's knobs."""
        base = TERRAIN_SPECS[name]
        kw = {"slick_frac": self.slick_frac, "slick_friction": self.slick_friction} if base.slick_frac > 0 else {}
        if name == "rough":
            kw["sigma_m"] = self.rough_sigma_m
        if base.block_m > 0:
            kw["block_max_m"] = self.block_max_m
        return dataclasses.replace(base, **kw)


DEFAULT_COURSE = CourseConfig()
# the course before the world calibration (every result before 2026-12-23's calibration ran on it): the
# section's terrain specs (TERRAIN_SPECS), no slick path, the wider obstacle clearance
PRE_CALIBRATION_COURSE = CourseConfig(slick_frac=SLICK_FRAC, slick_friction=SLICK_FRICTION, asphalt_slick_frac=0.0,
                                      clearance_m=COURSE_CLEARANCE_M)


def _band(s: np.ndarray, lo: float, hi: float) -> np.ndarray:
    a = np.clip((s - lo) / COURSE_RAMP_M + 0.5, 0.0, 1.0)
    b = np.clip((hi - s) / COURSE_RAMP_M + 0.5, 0.0, 1.0)
    return a * a * (3 - 2 * a) * b * b * (3 - 2 * b)


def course_obstacles(tc: TerrainConfig, rng: np.random.Generator, direction, half_width_m: float,
                     active: bool = True, clearance_m=COURSE_CLEARANCE_M) -> np.ndarray:
    """Obstacle positions [n_obstacles, 3] in the obstacle zone, alternating sides of the route axis
    `direction` [2] (unit, world), each centred half_width_m + its own half size + a gap drawn from
    COURSE_CLEARANCE_M off the axis (the robot passes them on a straight line; a weave or a stray
    command does not)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    perp = np.array([-d[1], d[0]])
    kinds = obstacle_slots(tc.n_obstacles)
    pos = np.zeros((tc.n_obstacles, 3))
    along = np.linspace(*COURSE_OBSTACLE_M, max(tc.n_obstacles, 1) + 2)[1:-1]
    side = rng.choice([-1.0, 1.0])
    for i, kind in enumerate(kinds):
        if not active:
            pos[i] = (0.0, 0.0, PARKED_Z)
            continue
        half = OBSTACLE_BOX_HALF[0] if kind == "box" else OBSTACLE_CYL_RADIUS
        off = half_width_m + half + rng.uniform(*clearance_m)
        xy = along[i] * d + side * off * perp
        pos[i] = (xy[0], xy[1], OBSTACLE_BOX_HALF[2] if kind == "box" else 0.0)
        side = -side
    return pos


def make_course_batch(sections, directions, half_widths, tc: TerrainConfig, seeds, with_obstacles: bool = True,
                      courses=None):
    """The evaluation course of each env: `sections` [B] terrain names of the section (rough, blocks),
    `directions` [B, 2] route axes (world), `half_widths` [B] the robot's half extent across the
    route (m), one seed per env, `courses` one `CourseConfig` for all or one per env (default: the
    course as it is). The env's terrain class (WBC friction cone) is its section's."""
    sections = check_names("course section", sections, TERRAINS)
    dirs = np.asarray(directions, float)
    if dirs.shape != (len(sections), 2) or len(seeds) != len(sections) or len(half_widths) != len(sections):
        raise ValueError(f"make_course_batch: {len(sections)} sections need [B, 2] directions, B seeds and "
                         f"B half widths; got {dirs.shape}, {len(seeds)}, {len(half_widths)}")
    courses = course_list(courses, len(sections))
    X, Y = grid_xy(tc)
    hs, mus, obs = [], [], []
    asphalt = TERRAIN_SPECS["asphalt"]
    for name, d, hw, seed, cc in zip(sections, dirs, half_widths, seeds, courses):
        d = d / np.linalg.norm(d)
        s = X * d[0] + Y * d[1]
        band = _band(s, *COURSE_SECTION_M)
        rng = np.random.default_rng([int(seed), 7])
        base = generate_heights("asphalt", tc, rng)
        rough = generate_heights(name, tc, rng, cc.spec(name))
        hs.append(base * (1 - band) + rough * band)
        mu_sec = generate_friction(name, tc, np.random.default_rng([int(seed), 8]), cc.spec(name))
        mu_path = np.full_like(mu_sec, asphalt.friction)
        if cc.asphalt_slick_frac > 0:  # its own stream: the rest of the seed's course does not change
            wet = dataclasses.replace(asphalt, slick_frac=cc.asphalt_slick_frac, slick_friction=cc.asphalt_slick_friction)
            mu_path = generate_friction("asphalt", tc, np.random.default_rng([int(seed), 9]), wet)
        mus.append(np.where(band > 0.5, mu_sec, mu_path))
        obs.append(course_obstacles(tc, rng, d, float(hw), with_obstacles, cc.clearance_m))
    ids = np.array([TERRAINS.index(n) for n in sections])
    return TerrainBatch(names=sections, class_ids=ids, heights=np.stack(hs), friction=np.stack(mus),
                        obstacle_pos=np.stack(obs))



def parse_course_items(items) -> dict:
    """{knob: [values]} from ["KNOB=v1,v2", ...] (command-line flags); knobs are `CourseConfig` fields,
    clearance_m takes pairs written lo:hi. Errors name the item and the allowed knobs."""
    fields = [f.name for f in dataclasses.fields(CourseConfig)]
    out = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(f"course {item!r}: expected KNOB=v1,v2,... with KNOB one of {fields}")
        k, vals = item.split("=", 1)
        k = k.strip()
        if k not in fields:
            raise ConfigError(f"course {item!r}: unknown knob {k!r}, expected one of {fields}")
        try:
            out[k] = [tuple(float(x) for x in v.split(":")) if k == "clearance_m" else float(v)
                      for v in vals.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"course {item!r}: values must be numbers (clearance_m: lo:hi)") from None
        if not out[k]:
            raise ConfigError(f"course {item!r}: no values")
    return out


def course_list(courses, n: int) -> list:
    """n `CourseConfig`s from None (the default course), one CourseConfig, or a sequence of n."""
    if courses is None:
        return [DEFAULT_COURSE] * n
    if isinstance(courses, CourseConfig):
        return [courses] * n
    courses = list(courses)
    if len(courses) != n or not all(isinstance(c, CourseConfig) for c in courses):
        raise ConfigError(f"courses: expected one CourseConfig or {n} of them, got {len(courses)} "
                          f"({sorted({type(c).__name__ for c in courses})})")
    return courses


# ----------------------------------------------------------------------------------------------
# JAX queries over one (unbatched) mjx.Model. All take world xy [..., 2].
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TerrainGeometry:
    """Static geometry of the heightfield and obstacles (Python values)."""

    n: int
    half: float
    spacing: float
    z_scale: float
    terrain_geom: int
    obstacle_geoms: tuple
    obstacle_kinds: tuple

    @staticmethod
    def from_config(tc: TerrainConfig, ids: Go2Ids) -> "TerrainGeometry":
        return TerrainGeometry(
            n=tc.n_grid,
            half=tc.half_extent_m,
            spacing=tc.spacing_m,
            z_scale=tc.z_scale_m,
            terrain_geom=int(ids.terrain_geom),
            obstacle_geoms=tuple(int(g) for g in ids.obstacle_geoms),
            obstacle_kinds=tuple(obstacle_slots(len(ids.obstacle_geoms))),
        )


def _hfield_grid(m, tg: TerrainGeometry, k: int) -> jax.Array:
    """The k-th [n, n] grid of `hfield_data` (0: heights, 1: friction map; see `hfield_data`)."""
    n2 = tg.n * tg.n
    return m.hfield_data[k * n2: (k + 1) * n2].reshape(tg.n, tg.n)  # [row (y), col (x)]


def _grid_uv(m, tg: TerrainGeometry, xy: jax.Array):
    """Fractional vertex coordinates (u: column, along x; v: row, along y) of world xy [..., 2]."""
    gpos = m.geom_pos[tg.terrain_geom]
    return (xy[..., 0] - gpos[0] + tg.half) / tg.spacing, (xy[..., 1] - gpos[1] + tg.half) / tg.spacing


def height(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """Terrain surface height z at world xy [..., 2] (MuJoCo's hfield triangulation)."""
    data = _hfield_grid(m, tg, 0)
    gpos = m.geom_pos[tg.terrain_geom]
    u, v = _grid_uv(m, tg, xy)
    u = jnp.clip(u, 0.0, tg.n - 1 - 1e-6)
    v = jnp.clip(v, 0.0, tg.n - 1 - 1e-6)
    c = jnp.floor(u).astype(jnp.int32)
    r = jnp.floor(v).astype(jnp.int32)
    fu, fv = u - c, v - r
    z00 = data[r, c]
    z10 = data[r, c + 1]  # +x
    z01 = data[r + 1, c]  # +y
    z11 = data[r + 1, c + 1]
    lower = z00 + fu * (z10 - z00) + fv * (z11 - z10)  # triangle (00, 10, 11), fu >= fv
    upper = z00 + fv * (z01 - z00) + fu * (z11 - z01)  # triangle (00, 11, 01), fv > fu
    z = jnp.where(fu >= fv, lower, upper)
    return z * tg.z_scale + gpos[2]


def friction_at(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """Ground sliding friction at world xy [..., 2]: the friction map at the nearest grid vertex."""
    u, v = _grid_uv(m, tg, xy)
    c = jnp.clip(jnp.round(u), 0, tg.n - 1).astype(jnp.int32)
    r = jnp.clip(jnp.round(v), 0, tg.n - 1).astype(jnp.int32)
    return _hfield_grid(m, tg, 1)[r, c] * FRICTION_SCALE


def with_foot_friction(m, tg: TerrainGeometry, foot_geoms, foot_xy: jax.Array):
    """The model with each foot's sliding friction set from the friction map under it (foot_xy [4, 2])."""
    mu = friction_at(m, tg, foot_xy)
    return m.tree_replace({"geom_friction": m.geom_friction.at[jnp.asarray(foot_geoms), 0].set(mu)})


def height_gradient(m, tg: TerrainGeometry, xy: jax.Array, step: float | None = None) -> jax.Array:
    """Central-difference gradient dz/dxy [..., 2]."""
    h = tg.spacing if step is None else step
    ex = jnp.array([h, 0.0])
    ey = jnp.array([0.0, h])
    gx = (height(m, tg, xy + ex) - height(m, tg, xy - ex)) / (2 * h)
    gy = (height(m, tg, xy + ey) - height(m, tg, xy - ey)) / (2 * h)
    return jnp.stack([gx, gy], axis=-1)


def slope(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """Local slope as rise over run, ||grad z||, [...]."""
    g = height_gradient(m, tg, xy)
    return jnp.sqrt(jnp.sum(g * g, axis=-1) + 1e-12)


_RING = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])


def roughness(m, tg: TerrainGeometry, xy: jax.Array, radius: float = 0.1) -> jax.Array:
    """Height variation Delta h: max minus min of the surface over a ring of `radius`, [...]."""
    pts = xy[..., None, :] + radius * jnp.asarray(_RING)
    z = jnp.concatenate([height(m, tg, pts), height(m, tg, xy)[..., None]], axis=-1)
    return z.max(-1) - z.min(-1)


# Normalisers of the risk cues (eq. 20/21): the values that count as fully risky.
DH_MAX_M = 0.06
SLOPE_MAX = 0.5
OBS_CLEAR_MAX_M = 1.0


def unevenness(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """1 - (1 - bar slope)(1 - bar Delta h) in [0, 1]: 0 on flat smooth ground, 1 on steep or broken
    ground (the obstacles aside)."""
    s = jnp.clip(slope(m, tg, xy) / SLOPE_MAX, 0.0, 1.0)
    dh = jnp.clip(roughness(m, tg, xy) / DH_MAX_M, 0.0, 1.0)
    return 1.0 - (1.0 - s) * (1.0 - dh)


def traversability(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """rho in [0, 1] (eq. 20): 1 on flat smooth ground, 0 on steep, broken or occupied ground."""
    free = (obstacle_clearance(m, tg, xy) > 0.0).astype(xy.dtype)
    return (1.0 - unevenness(m, tg, xy)) * free


def obstacle_clearance(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """Signed planar distance (m) from xy to the nearest obstacle footprint; < 0 inside."""
    if not tg.obstacle_geoms:
        return jnp.full(xy.shape[:-1], 10.0)
    out = []
    for g, kind in zip(tg.obstacle_geoms, tg.obstacle_kinds):
        c = m.geom_pos[g, :2]
        parked = m.geom_pos[g, 2] < PARKED_Z / 2
        d = xy - c
        if kind == "box":
            half = jnp.asarray(OBSTACLE_BOX_HALF[:2])
            q = jnp.abs(d) - half
            sd = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, -1), 0.0)
        else:
            sd = jnp.linalg.norm(d, axis=-1) - OBSTACLE_CYL_RADIUS
        out.append(jnp.where(parked, 10.0, sd))
    return jnp.min(jnp.stack(out, -1), -1)


def occupancy(m, tg: TerrainGeometry, xy: jax.Array) -> jax.Array:
    """o(x, y) of eq. (33): 1 inside an obstacle footprint, else 0."""
    return (obstacle_clearance(m, tg, xy) < 0.0).astype(real())


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TerrainMap:
    """Local terrain map M_k = {h, s, rho, o} of eq. (33), each [C, C] in the robot yaw frame, and
    the ground friction `mu` the camera's terrain segmentation gives (slick patches).

    `h` is relative to the terrain height under the base; `xy` are the cell centres (world).
    """

    h: jax.Array
    s: jax.Array
    rho: jax.Array
    o: jax.Array
    xy: jax.Array  # [C, C, 2]
    mu: jax.Array


def map_grid(tc: TerrainConfig, base_xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """World xy [C, C, 2] of the map cells, centred map_ahead_m ahead of the base."""
    k = (tc.map_cells - 1) // 2
    offs = (jnp.arange(tc.map_cells) - k) * tc.map_res_m
    gx, gy = jnp.meshgrid(offs + tc.map_ahead_m, offs, indexing="ij")
    return base_xy + from_heading(jnp.stack([gx, gy], -1), yaw)


def segmented_friction(m, tg: TerrainGeometry, xy, rng, seg_error: float) -> jax.Array:
    """Ground friction [C, C] as the camera's terrain segmentation reports it: each cell's class
    (slick patch or the terrain's own) is misread with probability `seg_error` (a slick cell reads as
    the terrain's friction, a sound one as the slick value)."""
    mu = friction_at(m, tg, xy)
    if seg_error <= 0:
        return mu
    mu_class = ground_friction(m, tg)
    slick = mu < 0.5 * mu_class
    wrong = jax.random.uniform(rng, mu.shape) < seg_error
    return jnp.where(wrong, jnp.where(slick, mu_class, SLICK_FRICTION), mu)


def local_map(m, tg: TerrainGeometry, tc: TerrainConfig, base_xy, yaw, rng, seg_error: float = 0.0) -> TerrainMap:  # eq. (33)
    """Local terrain map M_k (eq. 33) with RGB-D-like height noise and segmentation errors of the
    friction (`segmented_friction`)."""
    k_h, k_mu = jax.random.split(rng)
    xy = map_grid(tc, base_xy, yaw)
    z0 = height(m, tg, base_xy)
    h = height(m, tg, xy) - z0 + tc.map_noise_m * jax.random.normal(k_h, xy.shape[:-1])
    return TerrainMap(
        h=h,
        s=slope(m, tg, xy),
        rho=traversability(m, tg, xy),
        o=occupancy(m, tg, xy),
        xy=xy,
        mu=segmented_friction(m, tg, xy, k_mu, seg_error),
    )


def terrain_class(m, tg: TerrainGeometry) -> jax.Array:
    """Terrain class id, decoded from the ground friction (each class has its own)."""
    mu = m.geom_friction[tg.terrain_geom, 0]
    return jnp.argmin(jnp.abs(jnp.asarray(TERRAIN_FRICTION) - mu))


def ground_friction(m, tg: TerrainGeometry) -> jax.Array:
    """Ground friction coefficient of the env's terrain class (used by the WBC friction cone)."""
    return m.geom_friction[tg.terrain_geom, 0]
