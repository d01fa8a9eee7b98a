"""Names, ids, joint order and rates, looked up once from the compiled scene."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

LEGS = ("FL", "FR", "RL", "RR")  # leg order of every per-leg array (the MJCF's, envs/go2_model.py)
JOINT_PARTS = ("hip", "thigh", "calf")
JOINT_NAMES = tuple(f"{leg}_{p}_joint" for leg in LEGS for p in JOINT_PARTS)
ACTUATOR_NAMES = tuple(f"{leg}_{p}" for leg in LEGS for p in JOINT_PARTS)
FOOT_GEOMS = tuple(f"{leg}_foot" for leg in LEGS)
FOOT_SITES = tuple(f"{leg}_foot_site" for leg in LEGS)
HIP_BODIES = tuple(f"{leg}_hip" for leg in LEGS)
THIGH_BODIES = tuple(f"{leg}_thigh" for leg in LEGS)
# Trot: diagonal pairs (FL, RR) and (FR, RL) share a phase offset.
TROT_OFFSETS = (0.0, 0.5, 0.5, 0.0)


@dataclasses.dataclass(frozen=True)
class Go2Ids:
    """Static ids and addresses of the compiled scene (Python ints / numpy arrays)."""

    base_body: int
    handle_body: int
    imu_site: int
    ft_site: int
    grip_site: int
    foot_geoms: np.ndarray  # [4]
    foot_sites: np.ndarray  # [4]
    foot_bodies: np.ndarray  # [4] calf bodies carrying the feet
    thigh_bodies: np.ndarray  # [4]
    hip_bodies: np.ndarray  # [4]
    trunk_geom: int
    head_geom: int
    terrain_geom: int
    hfield: int
    obstacle_geoms: np.ndarray  # [n_obstacles]
    qpos_joints: np.ndarray  # [12] qpos addresses of the leg joints
    qvel_joints: np.ndarray  # [12] dof addresses
    torque_limits: np.ndarray  # [12]
    joint_range: np.ndarray  # [12, 2]
    home_qpos: np.ndarray  # [nq]
    total_mass: float
    foot_radius: float


def ids_from_model(m: mujoco.MjModel) -> Go2Ids:
    """Looks every id up once from the compiled model."""

    def nid(kind, name):
        i = mujoco.mj_name2id(m, kind, name)
        if i < 0:
            raise KeyError(f"model has no {kind.name} named {name!r}")
        return i

    G, B, S, J = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_JOINT
    joints = [nid(J, n) for n in JOINT_NAMES]
    obst = []
    i = 0
    while (g := mujoco.mj_name2id(m, G, f"obstacle{i}")) >= 0:
        obst.append(g)
        i += 1
    act = [nid(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ACTUATOR_NAMES]
    foot_geoms = np.array([nid(G, n) for n in FOOT_GEOMS])
    key = nid(mujoco.mjtObj.mjOBJ_KEY, "home")
    return Go2Ids(
        base_body=nid(B, "base"),
        handle_body=nid(B, "handle"),
        imu_site=nid(S, "imu"),
        ft_site=nid(S, "ft_sensor"),
        grip_site=nid(S, "handle_grip"),
        foot_geoms=foot_geoms,
        foot_sites=np.array([nid(S, n) for n in FOOT_SITES]),
        foot_bodies=np.array([m.geom_bodyid[g] for g in foot_geoms]),
        thigh_bodies=np.array([nid(B, n) for n in THIGH_BODIES]),
        hip_bodies=np.array([nid(B, n) for n in HIP_BODIES]),
        trunk_geom=nid(G, "trunk"),
        head_geom=nid(G, "head"),
        terrain_geom=mujoco.mj_name2id(m, G, "terrain"),
        hfield=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_HFIELD, "terrain"),
        obstacle_geoms=np.array(obst, dtype=int),
        qpos_joints=np.array([m.jnt_qposadr[j] for j in joints]),
        qvel_joints=np.array([m.jnt_dofadr[j] for j in joints]),
        torque_limits=np.array([m.actuator_forcerange[a, 1] for a in act]),
        joint_range=np.array([m.jnt_range[j] for j in joints]),
        home_qpos=np.array(m.key_qpos[key]),
        total_mass=float(np.sum(m.body_mass)),
        foot_radius=float(m.geom_size[foot_geoms[0], 0]),
    )
