"""The guidance scene: the Go2 over a heightfield with route obstacles, compiled once.

One MJCF scene is shared by every environment of a batch; per-environment terrain heights,
ground friction and obstacle placement are fields of a batched `mjx.Model`
(`hfield_data`, `geom_friction`, `geom_solref`, `geom_pos`), see `uasc_jax.envs.terrain.batch_model`.
"""

from __future__ import annotations

import mujoco

from uasc_jax.config import TerrainConfig
from uasc_jax.constants import FOOT_GEOMS
from uasc_jax.envs.go2_model import CONTACT_BITS, GO2_XML_PATH

# Obstacle slots: (type, size). Boxes collide through box-box; the "cylinder" is a capsule
# whose rounded caps lie below the ground and above the robot (MJX has no box-cylinder test),
# so within the robot's height band it is a cylinder of radius OBSTACLE_CYL_RADIUS.
OBSTACLE_BOX_HALF = (0.15, 0.15, 0.25)
OBSTACLE_CYL_RADIUS = 0.12
OBSTACLE_CYL_HALF_LENGTH = 0.6
PARKED_Z = -3.0  # an unused obstacle sits here, under the terrain, touching nothing


def obstacle_slots(n: int) -> list[str]:
    """Kinds of the n obstacle slots: boxes first, every third slot a cylinder."""
    return ["cylinder" if (i % 3) == 2 else "box" for i in range(n)]


def check_contact_timeconst(name: str, value: float, dt: float) -> None:
    """A contact time constant (solref[0]) must span two physics steps, or MuJoCo's contact is unstable."""
    if value < 2 * dt:
        raise ValueError(f"{name}={value!r} is not allowed: MuJoCo needs at least two physics steps "
                         f"(>= {2 * dt} s at dt={dt})")


def scene_xml(tc: TerrainConfig, dt: float = 0.002) -> str:
    """The scene MJCF (robot included as go2.xml)."""
    check_contact_timeconst("terrain.contact_timeconst_s", tc.contact_timeconst_s, dt)
    L = tc.half_extent_m
    obst = []
    for i, kind in enumerate(obstacle_slots(tc.n_obstacles)):
        if kind == "box":
            s = " ".join(str(v) for v in OBSTACLE_BOX_HALF)
            obst.append(
                f'<geom name="obstacle{i}" type="box" size="{s}" pos="0 0 {PARKED_Z}" '
                f'contype="{CONTACT_BITS["obstacle"]}" conaffinity="0" rgba="0.6 0.3 0.2 1"/>'
            )
        else:
            obst.append(
                f'<geom name="obstacle{i}" type="capsule" size="{OBSTACLE_CYL_RADIUS} '
                f'{OBSTACLE_CYL_HALF_LENGTH}" pos="0 0 {PARKED_Z}" '
                f'contype="{CONTACT_BITS["obstacle"]}" conaffinity="0" rgba="0.3 0.5 0.2 1"/>'
            )
    obst_s = "\n    ".join(obst)
    custom = ""
    if tc.max_contact_points > 0:
        custom = f'<custom><numeric name="max_contact_points" data="{tc.max_contact_points}"/></custom>'
    return f"""<mujoco model="go2_guidance_scene">
  <include file="go2.xml"/>
  <option timestep="{dt}" iterations="{tc.solver_iterations}" ls_iterations="{tc.ls_iterations}" cone="{tc.cone}">
    <flag eulerdamp="{'enable' if tc.implicit_damping else 'disable'}"/>
  </option>
  {custom}
  <asset>
    <hfield name="terrain" nrow="{tc.n_grid}" ncol="{tc.n_grid}" size="{L} {L} {tc.z_scale_m} {tc.base_m}"/>
    <hfield name="friction" nrow="{tc.n_grid}" ncol="{tc.n_grid}" size="{L} {L} 1 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="terrain" type="hfield" hfield="terrain" pos="0 0 {-tc.base_m}" priority="1"
          solref="{tc.contact_timeconst_s} 1"
          friction="0.8 0.02 0.01" contype="{CONTACT_BITS["terrain"]}" conaffinity="0" margin="0" gap="0"
          condim="3" rgba="0.45 0.45 0.4 1"/>
    {obst_s}
  </worldbody>
</mujoco>
"""


FRICTION_SCALE = 2.0  # the friction heightfield stores mu / FRICTION_SCALE (MuJoCo hfield data is in [0, 1])
FOOT_PRIORITY = 2  # above the terrain's 1: the feet's friction (set per step from the friction map) applies


def compile_scene(tc: TerrainConfig, dt: float = 0.002) -> mujoco.MjModel:
    """Compiles the scene with flat terrain of the default friction; heights and friction maps are
    written per environment later (`terrain.batch_model`, `terrain.hfield_data`).

    The second heightfield, "friction", has no geom: it is the ground friction map
    (mu / FRICTION_SCALE) that `terrain.friction_at` reads. The feet get contact priority over the
    terrain and the terrain geom's contact parameters, so that a foot's friction is the ground's
    under it."""
    assets = {"go2.xml": GO2_XML_PATH.read_bytes()}
    m = mujoco.MjModel.from_xml_string(scene_xml(tc, dt), assets=assets)
    n2 = tc.n_grid * tc.n_grid
    terrain = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "terrain")
    # ground level z = 0 corresponds to data = base_m / z_scale (see terrain.heights_to_data)
    m.hfield_data[:n2] = tc.base_m / tc.z_scale_m
    m.hfield_data[n2:] = m.geom_friction[terrain, 0] / FRICTION_SCALE
    for name in FOOT_GEOMS:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        m.geom_priority[g] = FOOT_PRIORITY
        m.geom_friction[g] = m.geom_friction[terrain]
        m.geom_solref[g] = m.geom_solref[terrain]
        m.geom_solimp[g] = m.geom_solimp[terrain]
    return m
