"""Synthetic operators against a kinematic follower robot (no physics: a cheap, exact check)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasc_jax.config import MANEUVERS, N_OPERATORS
from uasc_jax.envs import operator as opm

DT = 0.002
GRIP_BODY = jnp.array([-0.15, 0.0, 0.30])
GRIP_Z = 0.57


def _follow(maneuver: int, operator: int, seconds: float, lag_s: float = 0.3, seed: int = 0):
    """The robot tracks the operator's reference pose with a first-order lag."""
    pool = opm.operator_pool()
    p = opm.select_operator(pool, operator)
    grip0 = jnp.array([GRIP_BODY[0], 0.0, GRIP_Z])
    op = opm.init_operator(p, maneuver, jnp.zeros(3), grip0, jax.random.PRNGKey(seed))

    def step(carry, k):
        op, pose, vel = carry
        R = jnp.array([[jnp.cos(pose[2]), -jnp.sin(pose[2])], [jnp.sin(pose[2]), jnp.cos(pose[2])]])
        grip = jnp.concatenate([pose[:2] + R @ GRIP_BODY[:2], jnp.array([GRIP_Z])])
        gvel = jnp.concatenate([vel[:2], jnp.zeros(1)])
        op, w = opm.operator_step(op, grip, gvel, GRIP_Z, GRIP_BODY[:2], pose[2], vel[2], k, DT, 1.0)
        new_vel = (op.ref - pose) / lag_s
        return (op, pose + DT * new_vel, new_vel), (w, pose, opm.labels(op, 1.0))

    keys = jax.random.split(jax.random.PRNGKey(seed + 1), int(seconds / DT))
    _, (w, pose, lab) = jax.lax.scan(step, (op, jnp.zeros(3), jnp.zeros(3)), keys)
    return w, pose, lab


_jit = jax.jit(_follow, static_argnums=(2,))


def _follow_jit(maneuver, operator, seconds):
    w, pose, lab = _jit(maneuver, operator, seconds)
    return np.asarray(w), np.asarray(pose), lab


def _body_force(w, pose):
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    fx = c * w[:, 0] + s * w[:, 1]
    fy = -s * w[:, 0] + c * w[:, 1]
    return fx, fy


@pytest.mark.parametrize(
    "name,axis,sign", [("forward", 0, 1), ("backward", 0, -1), ("leftward", 1, 1), ("rightward", 1, -1)]
)
def test_mean_force_points_the_way_the_maneuver_goes(name, axis, sign):
    for operator in (0, 6, 9):
        w, pose, _ = _follow_jit(MANEUVERS.index(name), operator, 6.0)
        f = np.stack(_body_force(w, pose), -1)[1000:]  # after the 2 s onset
        mean = f.mean(0)
        assert sign * mean[axis] > 2.0, (name, operator, mean)
        assert abs(mean[axis]) > 2 * abs(mean[1 - axis]), (name, operator, mean)


def test_s_bend_force_direction_rotates_through_the_route():
    w, pose, _ = _follow_jit(MANEUVERS.index("s_bend"), 0, 10.0)
    fx, fy = _body_force(w, pose)
    # direction of the (smoothed) planar force in the robot frame
    k = np.ones(100) / 100
    ang = np.arctan2(np.convolve(fy, k, "same"), np.convolve(fx, k, "same"))[1000:-100]
    ang = ang - np.median(ang)  # about the operator's habitual (posture) direction
    assert ang.max() > 0.15 and ang.min() < -0.15  # turns left and right of straight ahead
    assert np.mean(fx[1000:]) > 2.0  # while pulling forward
    ws = np.asarray(w)[:, 2]
    yaw = pose[:, 2]
    assert yaw.max() - yaw.min() > 0.5 and np.ptp(ws) > 0


def test_pool_is_fixed_and_distinct():
    pool = opm.operator_pool()
    arr = np.stack([np.asarray(v) for v in jax.tree_util.tree_leaves(pool)], -1)
    assert arr.shape[0] == N_OPERATORS
    assert len({tuple(r) for r in arr}) == N_OPERATORS


def test_labels_ambiguous_during_onset_and_speed_labels_settle():
    _, _, lab = _follow_jit(MANEUVERS.index("forward"), 1, 6.0)
    amb = np.asarray(lab.ambiguous)
    assert amb[:400].all()  # the first 0.8 s of the 1 s ramp are transition samples
    assert not amb[2000:].all()
    v = np.asarray(lab.v_d)
    assert 0.3 < np.median(v[2000:]) <= 0.61
    assert (np.asarray(lab.maneuver) == MANEUVERS.index("forward")).all()


def test_force_alone_is_ambiguous_under_balance_corrections():
    """Balance corrections move the hand (force) but not the body: the waist velocity, which the
    IMU sees, does not follow them."""
    p = opm.select_operator(opm.operator_pool(), 6)
    op = opm.init_operator(p, 0, jnp.zeros(3), jnp.array([-0.15, 0.0, GRIP_Z]), jax.random.PRNGKey(0))
    op = op.replace(balance_left=jnp.asarray(0.5), balance_offset=jnp.array([0.0, 0.05, 0.0]),
                    phase=jnp.asarray(3.0), hesit_left=jnp.asarray(1.0), posture=jnp.zeros(2))
    grip = jnp.array([-0.15, 0.0, GRIP_Z])

    def step(op, k):
        op, w = opm.operator_step(op, grip, jnp.zeros(3), GRIP_Z, GRIP_BODY[:2], 0.0, 0.0, k, DT, 1.0)
        return op, (w, op.waist_vel)

    _, (w, wv) = jax.lax.scan(step, op, jax.random.split(jax.random.PRNGKey(1), 100))
    assert float(jnp.abs(w[-1, 1])) > 3.0  # a clear lateral force ...
    assert float(jnp.abs(wv[-1, 1])) < 0.02  # ... with no lateral body motion
