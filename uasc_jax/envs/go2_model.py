"""Go2 MJCF authored from the physical-parameter file, and the guidance scene around it.

The robot file `assets/go2/go2.xml` is *generated* by `go2_mjcf(params)` from
`assets/go2/go2_parameters.json` (a copy of the project's parameter sheet); a test checks that
the committed file equals the generated one. Regenerate with::

    python -m uasc_jax.envs.go2_model --write

Geometry is primitive only. Contact filtering (bit masks, see `CONTACT_BITS`):
  * feet (spheres) collide with the terrain heightfield only;
  * trunk box and head sphere collide with obstacles only (an obstacle contact is a trial failure);
  * everything else is visual.
This keeps MJX's contact set at 4 foot/terrain pairs plus trunk/head/obstacle pairs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from uasc_jax.constants import LEGS  # the leg order, defined once at the package root

ASSET_DIR = Path(__file__).resolve().parents[2] / "assets" / "go2"
PARAMS_PATH = ASSET_DIR / "go2_parameters.json"
GO2_XML_PATH = ASSET_DIR / "go2.xml"

# contype/conaffinity bits: terrain -> feet, obstacles -> trunk/head.
CONTACT_BITS = {"terrain": 1, "obstacle": 2}


def load_params(path: Path | str = PARAMS_PATH) -> dict:
    """Reads the Go2 physical-parameter JSON file."""
    with open(path) as f:
        return json.load(f)


def max_joint_speed(path: Path | str = PARAMS_PATH) -> float:
    """The motors' no-load joint speed (rad/s) of the parameter sheet. MuJoCo's motors do not model it
    (their torque is flat up to any speed), so the controllers report the largest |qdot| / this seen."""
    return float(load_params(path)["motors"]["max_joint_speed_rad_s"])


def _v(x) -> str:
    return " ".join(f"{float(a):.9g}" for a in x)


def _inertial(inert: dict, com=None, quat=None) -> str:
    com = inert["com"] if com is None else com
    quat = inert["quat"] if quat is None else quat
    return (
        f'<inertial pos="{_v(com)}" quat="{_v(quat)}" mass="{inert["mass"]:.9g}" '
        f'diaginertia="{_v(inert["principal_inertia"])}"/>'
    )


def _leg(p: dict, leg: str) -> str:
    legs = p["legs"]
    right = leg[1] == "R"
    rear = leg[0] == "R"
    sy = -1.0 if right else 1.0
    hip_q = {
        "FL": legs["hip_inertial"]["quat"],
        "FR": [0.498237, 0.505462, 0.499245, 0.497014],
        "RL": [0.505462, 0.498237, 0.497014, 0.499245],
        "RR": [0.499245, 0.497014, 0.498237, 0.505462],
    }[leg]
    thigh_q = [0.551623, -0.0200632, 0.0847635, 0.829533] if right else legs["thigh_inertial"]["quat"]
    calf_q = [0.703508, -0.00450087, 0.00154099, 0.710672] if right else legs["calf_inertial"]["quat"]
    hip_com = np.array(legs["hip_inertial"]["com"]) * [(-1 if rear else 1), sy, 1]
    thigh_com = np.array(legs["thigh_inertial"]["com"]) * [1, sy, 1]
    calf_com = np.array(legs["calf_inertial"]["com"]) * [1, sy, 1]
    cp = legs["collision_primitives"]
    hipc = cp["hip"]
    th = cp["thigh"]
    cu = cp["calf_upper"]
    cl = cp["calf_lower"]
    cu_x, cu_r = (0.01, 0.013) if right else (cu["pos"][0], cu["radius"])
    foot = legs["foot"]
    j = p["joints"]
    thigh_range = j["thigh_rear"]["range"] if rear else j["thigh_front"]["range"]
    hip_pos = legs["hip_body_pos"][leg]
    thigh_pos = np.array(legs["thigh_body_pos_in_hip"]) * [1, sy, 1]
    return f"""
      <body name="{leg}_hip" pos="{_v(hip_pos)}">
        {_inertial(legs["hip_inertial"], hip_com, hip_q)}
        <joint name="{leg}_hip_joint" class="hip" range="{_v(j["hip_abduction"]["range"])}"/>
        <geom class="visual" type="cylinder" size="{hipc["radius"]} {hipc["half_length"]}" pos="{_v(np.array(hipc["pos"]) * [1, sy, 1])}" zaxis="0 1 0"/>
        <body name="{leg}_thigh" pos="{_v(thigh_pos)}">
          {_inertial(legs["thigh_inertial"], thigh_com, thigh_q)}
          <joint name="{leg}_thigh_joint" class="thigh" range="{_v(thigh_range)}"/>
          <geom class="visual" type="box" size="{_v(th["half_sizes"])}" pos="{_v(th["pos"])}" quat="0.707107 0 0.707107 0"/>
          <body name="{leg}_calf" pos="{_v(legs["calf_body_pos_in_thigh"])}">
            {_inertial(legs["calf_inertial"], calf_com, calf_q)}
            <joint name="{leg}_calf_joint" class="calf" range="{_v(j["calf"]["range"])}"/>
            <geom class="visual" type="cylinder" size="{cu_r} {cu["half_length"]}" pos="{cu_x} 0 {cu["pos"][2]}"/>
            <geom class="visual" type="cylinder" size="{cl["radius"]} {cl["half_length"]}" pos="{_v(cl["pos"])}"/>
            <geom name="{leg}_foot" class="foot" size="{foot["radius"]}" pos="{_v(foot["pos_in_calf"])}" friction="{_v(foot["friction"])}"/>
            <site name="{leg}_foot_site" pos="{_v(foot["pos_in_calf"])}" size="0.005"/>
          </body>
        </body>
      </body>"""


# Handle-type guidance module (paper Sec. VI-A): a post on the rear of the trunk with the
# 6-axis F/T sensor at its mount and a grip on top. Massless (visual only) so the robot keeps
# the parameter sheet's total mass; the operator's wrench is applied at the grip site.
HANDLE_MOUNT = (-0.15, 0.0, 0.057)
HANDLE_GRIP = (-0.15, 0.0, 0.30)


def go2_mjcf(p: dict) -> str:
    """Returns the Go2 MJCF (robot only, no floor) written from the parameter dict."""
    b = p["base"]
    j = p["joints"]
    mot = p["motors"]
    prims = b["collision_primitives"]
    trunk, front_cyl, head = prims
    home = p["home_pose"]
    ja = home["joint_angles_per_leg"]
    home_q = " ".join(f"{ja['hip']} {ja['thigh']} {ja['calf']}" for _ in LEGS)
    legs = "".join(_leg(p, leg) for leg in LEGS)
    lim_ht, lim_c = mot["hip_and_thigh_torque_limit_Nm"], mot["calf_torque_limit_Nm"]
    acts = []
    for leg in LEGS:
        for part, lim in (("hip", lim_ht), ("thigh", lim_ht), ("calf", lim_c)):
            acts.append(
                f'<motor name="{leg}_{part}" joint="{leg}_{part}_joint" ctrlrange="{-lim} {lim}" '
                f'forcerange="{-lim} {lim}"/>'
            )
    acts_s = "\n    ".join(acts)
    obst = CONTACT_BITS["obstacle"]
    terr = CONTACT_BITS["terrain"]
    return f"""<!-- Generated by uasc_jax.envs.go2_model from go2_parameters.json. Do not edit by hand. -->
<mujoco model="go2">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <default>
    <default class="go2">
      <joint damping="{j["damping_Nms_per_rad"]}" armature="{j["armature_kgm2"]}" frictionloss="{j["frictionloss_Nm"]}"/>
      <default class="hip"><joint axis="{_v(j["hip_abduction"]["axis"])}"/></default>
      <default class="thigh"><joint axis="{_v(j["thigh_front"]["axis"])}"/></default>
      <default class="calf"><joint axis="{_v(j["calf"]["axis"])}"/></default>
      <default class="visual"><geom contype="0" conaffinity="0" group="2" rgba="0.2 0.2 0.2 1"/></default>
      <default class="foot"><geom type="sphere" contype="0" conaffinity="{terr}" condim="3" margin="0" gap="0" priority="0" rgba="0.1 0.1 0.1 1"/></default>
      <default class="body_collision"><geom contype="0" conaffinity="{obst}" condim="3" margin="0" gap="0" rgba="0.8 0.8 0.8 1"/></default>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 {b["initial_height_m"]}" childclass="go2">
      <freejoint name="root"/>
      {_inertial(b["inertial"])}
      <geom name="trunk" class="body_collision" type="box" size="{_v(trunk["half_sizes"])}" pos="{_v(trunk["pos"])}"/>
      <geom name="front" class="visual" type="cylinder" size="{front_cyl["radius"]} {front_cyl["half_length"]}" pos="{_v(front_cyl["pos"])}"/>
      <geom name="head" class="body_collision" type="sphere" size="{head["radius"]}" pos="{_v(head["pos"])}"/>
      <site name="imu" pos="{_v(b["imu_site_pos"])}" size="0.01"/>
      <body name="handle" pos="{_v(HANDLE_MOUNT)}">
        <site name="ft_sensor" pos="0 0 0" size="0.012"/>
        <geom class="visual" type="cylinder" size="0.012 {(HANDLE_GRIP[2] - HANDLE_MOUNT[2]) / 2:.6g}" pos="0 0 {(HANDLE_GRIP[2] - HANDLE_MOUNT[2]) / 2:.6g}" rgba="0.9 0.5 0.1 1"/>
        <geom class="visual" type="capsule" size="0.015 0.06" pos="0 0 {HANDLE_GRIP[2] - HANDLE_MOUNT[2]:.6g}" zaxis="0 1 0" rgba="0.9 0.5 0.1 1"/>
        <site name="handle_grip" pos="0 0 {HANDLE_GRIP[2] - HANDLE_MOUNT[2]:.6g}" size="0.015"/>
      </body>{legs}
    </body>
  </worldbody>
  <actuator>
    {acts_s}
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0 {home["base_height_m"]} 1 0 0 0 {home_q}" ctrl="{" ".join(["0"] * 12)}"/>
  </keyframe>
</mujoco>
"""


def main() -> None:
    ap = argparse.ArgumentParser(description="Generate assets/go2/go2.xml from go2_parameters.json.")
    ap.add_argument("--write", action="store_true", help="write the file (default: print it)")
    ap.add_argument("--params", default=str(PARAMS_PATH), help="parameter JSON file")
    args = ap.parse_args()
    xml = go2_mjcf(load_params(args.params))
    if args.write:
        GO2_XML_PATH.write_text(xml)
        print(f"wrote {GO2_XML_PATH}")
    else:
        print(xml)


if __name__ == "__main__":
    main()
