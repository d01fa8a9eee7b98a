"""Synthetic operators and their sensors against a kinematic force-following robot (no physics: a
cheap, exact check): force directions, the person's own walking and gait, schedules and labels,
the waist-IMU estimator, the population and its OOD set."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasc_jax.config import MANEUVERS, N_OPERATORS, N_POOL, SensorConfig
from uasc_jax.envs import operator as opm
from uasc_jax.envs import population as popm
from uasc_jax.envs import sensors as sn

DT = 0.002
GRIP_BODY = jnp.array([-0.15, 0.0, 0.30])
GRIP_Z = 0.57
SC = SensorConfig()
POOL = opm.operator_pool()


FOLLOW_GAIN = 2.75  # mid-range of the data walker's force-following gain (DataConfig.follow_gain)


def _run(operator: int, schedule, seconds: float, seed=0, gain=FOLLOW_GAIN, tilt=None, perfect=False):
    """The robot follows the handle force (admittance x `gain`, 0.2 s lag; `gain` 0 = the robot stays
    put) or, with `perfect`, the person's walking velocity itself (a perfect follower: the robot
    stops when the person stands); the waist IMU and the person tracker sample at 100 Hz."""
    p = opm.select_operator(POOL, operator)
    if tilt is not None:
        p = p.replace(imu_tilt_rad=jnp.asarray(tilt, jnp.float32))
    op = opm.init_operator(p, schedule, jnp.zeros(3), jnp.array([GRIP_BODY[0], 0.0, GRIP_Z]), jax.random.PRNGKey(seed))

    def step(carry, inp):
        op, pose, vel, ss = carry
        k, i = inp
        R = jnp.array([[jnp.cos(pose[2]), -jnp.sin(pose[2])], [jnp.sin(pose[2]), jnp.cos(pose[2])]])
        grip = jnp.concatenate([pose[:2] + R @ GRIP_BODY[:2], jnp.array([GRIP_Z])])
        op, w = opm.operator_step(op, grip, jnp.concatenate([vel[:2], jnp.zeros(1)]), GRIP_Z, GRIP_BODY[:2],
                                  pose[2], vel[2], k, DT)
        fb = R.T @ w[:2]
        cmd = gain * jnp.array([0.025 * fb[0], 0.02 * fb[1], 0.5 * w[5]])
        target = jnp.concatenate([R @ cmd[:2], cmd[2:]])
        vel = vel + DT / 0.2 * (target - vel)
        if perfect:
            vel = jnp.concatenate([op.body_vel, op.heading_rate[None]])
        person = sn.PersonSignals(op.waist, jnp.concatenate([op.waist_vel, op.waist_vz[None]]), op.pelvis_yaw,
                                  op.pelvis_yaw_rate, p.cadence_hz, op.step_len, p.imu_tilt_rad, p.pdr_scale)
        x_r = sn.relative_state(op.waist, op.waist_vel, op.pelvis_yaw, pose[:2], vel[:2], pose[2])
        ss_new = sn.sense(ss, SC, 100.0, w, jnp.eye(3), person, x_r, jax.random.fold_in(k, 1))
        ss = jax.tree_util.tree_map(lambda a, b: jnp.where(i % 5 == 0, a, b), ss_new, ss)
        out = {"w": w, "pose": pose, "lab": opm.labels(op), "body_vel": op.body_vel, "waist_vel": op.waist_vel,
               "waist_vz": op.waist_vz, "v_h": ss.v_h, "rate": op.rate, "x_r": ss.x_r, "x_r_true": x_r}
        return (op, pose + DT * vel, vel, ss), out

    n = int(round(seconds / DT))
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), n)
    _, out = jax.lax.scan(step, (op, jnp.zeros(3), jnp.zeros(3), sn.init_sensors()), (keys, jnp.arange(n)))
    return out


_run_jit = jax.jit(_run, static_argnums=(2,), static_argnames=("perfect",))
_seeds_jit = jax.jit(jax.vmap(_run, in_axes=(None, None, None, 0)), static_argnums=(2,))


def _jit(*args, **kw):
    return jax.tree_util.tree_map(np.asarray, _run_jit(*args, **kw))


def _sched(*segs):
    return opm.make_schedule(segs)


def _body_force(out):
    w, pose = out["w"], out["pose"]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1]


@pytest.mark.parametrize(
    "name,axis,sign", [("forward", 0, 1), ("backward", 0, -1), ("leftward", 1, 1), ("rightward", 1, -1)]
)
def test_mean_force_points_the_way_the_maneuver_goes(name, axis, sign):
    """Averaged over 8 trials (the habitual hand offset and its wandering are per-trial confusers of
    several newtons, on purpose: Table III's force-only accuracy), the handle force points the way."""
    for operator in (0, 8, 14):
        out = jax.tree_util.tree_map(np.asarray, _seeds_jit(operator, _sched(("stand", 1.0), (name, 5.0)), 6.0,
                                                             jnp.arange(8)))
        w, pose = out["w"], out["pose"]
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        f = np.stack([c * w[..., 0] + s * w[..., 1], -s * w[..., 0] + c * w[..., 1]], -1)[:, 1500:]
        mean = f.mean((0, 1))
        assert sign * mean[axis] > 1.0, (name, operator, mean)
        assert abs(mean[axis]) > 2 * abs(mean[1 - axis]), (name, operator, mean)


def test_s_bend_turns_the_robot_both_ways_while_pulling_forward():
    out = _jit(0, _sched(("stand", 0.5), ("s_bend", 9.5)), 10.0)
    fx, _ = _body_force(out)
    yaw_rate = np.gradient(out["pose"][:, 2], DT)
    assert yaw_rate[1000:].max() > 0.15 and yaw_rate[1000:].min() < -0.15
    assert np.mean(fx[1000:]) > 2.0


def test_the_person_waits_for_a_robot_that_does_not_move():
    """Gain 0: the robot never moves. The person starts, finds the handle not coming, and stops
    within a step or two; with a following robot the person walks on at about v_pref."""
    stuck = _jit(3, _sched(("stand", 0.5), ("forward", 5.5)), 6.0, gain=0.0)
    moving = _jit(3, _sched(("stand", 0.5), ("forward", 5.5)), 6.0, perfect=True)
    v_pref = float(POOL.v_pref[3])
    speed_stuck = np.hypot(*stuck["body_vel"][2000:].T)
    speed_moving = np.hypot(*moving["body_vel"][2000:].T)
    assert speed_stuck.mean() < 0.1 * v_pref
    walked = np.hypot(*(stuck["body_vel"][2000:].sum(0) * DT))
    assert walked < 0.1  # in the last 2 s the person stays where the stuck robot holds them
    assert 0.8 * v_pref < speed_moving.mean() < 1.3 * v_pref
    # the stuck person keeps pulling forward (the hand leads the intended motion)
    assert _body_force(stuck)[0][2000:].mean() > 5.0


def test_gait_oscillates_at_the_cadence_sways_at_half_and_stops_when_standing():
    out = _jit(1, _sched(("stand", 1.0), ("forward", 4.0), ("stand", 2.0)), 7.0, perfect=True)
    f_step = float(POOL.cadence_hz[1])
    heading_vel = (out["waist_vel"] - out["body_vel"])[1000:2500]  # the gait's part, walking forward
    n_fft = 1 << 14  # zero-padded: a fine grid for the peak
    freqs = np.fft.rfftfreq(n_fft, DT)

    def peak(x):
        spec = np.abs(np.fft.rfft((x - x.mean()) * np.hanning(len(x)), n_fft))
        return freqs[np.argmax(spec[5:]) + 5]

    assert peak(heading_vel[:, 0]) == pytest.approx(f_step, abs=0.25)  # fore-aft at the step frequency
    assert peak(heading_vel[:, 1]) == pytest.approx(f_step / 2, abs=0.25)  # sway once per stride
    assert peak(out["waist_vz"][1000:2500]) == pytest.approx(f_step, abs=0.25)  # vertical bob
    # 1.5 s into the final stand the trunk is (nearly) still: no stepping, little bob
    assert np.abs(out["waist_vz"][3250:]).max() < 0.1 * np.abs(out["waist_vz"][1000:2500]).max()
    assert np.abs(out["waist_vel"][3250:]).max() < 0.05  # (vs ~0.5 m/s walking)


def test_schedule_labels_per_sample():
    sch = _sched(("stand", 1.0), ("leftward", 3.0), ("stand", 1.0), ("backward", 3.0))
    out = _jit(2, sch, 8.0, perfect=True)
    lab = out["lab"]
    t = (np.arange(len(lab.maneuver)) + 1) * DT
    man, amb = lab.maneuver, lab.ambiguous
    left, back = MANEUVERS.index("leftward"), MANEUVERS.index("backward")
    assert (man[t < 1.0] == left).all() and amb[t < 1.0].all()  # standing start: next maneuver, ambiguous
    assert (man[(t > 1.0) & (t < 4.0)] == left).all()
    assert amb[(t > 1.0) & (t < 1.0 + opm.TRANSITION_S - 0.01)].all()  # transition
    assert (man[(t > 4.0) & (t < 5.0)] == back).all() and amb[(t > 4.0) & (t < 5.0)].all()  # the stop
    assert (man[t > 5.0] == back).all()
    steady = ~amb & (t > 5.0 + opm.TRANSITION_S)
    assert steady.sum() > 0.7 * (t > 5.0 + opm.TRANSITION_S).sum()
    v_d = lab.v_d
    assert np.median(v_d[steady]) == pytest.approx(0.7 * float(POOL.v_pref[2]), rel=0.05)
    assert np.abs(v_d[(t > 4.3) & (t < 5.0)]).max() < 0.02  # the stop asks for zero speed


def test_the_person_stands_once_the_robot_crosses_the_finish_line():
    """A course's schedule (`make_schedule(..., finish=)`): the person walks rightward until the robot
    is 0.3 m along -y from its start, then stands for the rest of the trial: the intent and the
    labels go to standing (the class stays the walked one) and the robot, which follows the person,
    stops just past the line; without a finish the same person walks on."""
    right = MANEUVERS.index("rightward")
    segs = (("stand", 1.0), ("rightward", 1e3))
    fin = _jit(0, opm.make_schedule(segs, finish=((0.0, -1.0), 0.3)), 7.0, tilt=0.0, perfect=True)
    free = _jit(0, opm.make_schedule(segs), 7.0, tilt=0.0, perfect=True)
    t = np.arange(len(fin["pose"])) * DT
    y = -fin["pose"][:, 1]
    t_x = t[np.argmax(y >= 0.3)]
    assert 1.5 < t_x < 5.0 and -free["pose"][-1, 1] > 0.3 + 0.15  # crossed in time; the free walker goes on
    lab = jax.tree_util.tree_map(np.asarray, fin["lab"])
    after = t > t_x + DT
    assert lab.ambiguous[after].all() and (lab.maneuver[after] == right).all()
    assert not lab.ambiguous[(t > 2.5) & (t < t_x - 0.5)].all()  # walking before it
    assert np.abs(lab.v_d[t > t_x + 1.0]).max() < 0.02
    assert np.hypot(*fin["body_vel"][t > t_x + 1.5].T).max() < 0.02  # the person stands ...
    assert 0.3 <= y[-1] < 0.5  # ... and so does the robot, past the line by its own and the person's lag
    with pytest.raises(ValueError, match="finish"):
        opm.make_schedule(segs, finish=((1.0, 1.0), 0.8))


def test_random_schedule_starts_standing_and_never_repeats_a_maneuver():
    for seed in range(20):
        sch = opm.random_schedule(jax.random.PRNGKey(seed), 3)
        man = np.asarray(sch.man)
        end = np.asarray(sch.end)
        assert man[0] == opm.STAND and man[1] == 3 and np.isinf(end[-1])
        moves = [m for m in man if m >= 0]
        assert all(a != b for a, b in zip(moves, moves[1:]))
        assert not any(a == b == opm.STAND for a, b in zip(man, man[1:]))
        assert (np.diff(end[:-1]) >= 0.6 - 1e-6).all()
    with pytest.raises(ValueError, match="jogging"):
        opm.make_schedule([("jogging", 1.0)])


def test_force_alone_is_ambiguous_under_balance_corrections():
    """Balance corrections move the hand (force) but not the body: the waist, which the IMU sees,
    does not follow them."""
    p = opm.select_operator(POOL, 6)
    op = opm.init_operator(p, _sched(("stand", 10.0)), jnp.zeros(3), jnp.array([-0.15, 0.0, GRIP_Z]),
                           jax.random.PRNGKey(0))
    op = op.replace(balance_left=jnp.asarray(0.5), balance_offset=jnp.array([0.0, 0.05, 0.0]),
                    posture=jnp.zeros(2))
    grip = jnp.array([-0.15, 0.0, GRIP_Z])

    def step(op, k):
        op, w = opm.operator_step(op, grip, jnp.zeros(3), GRIP_Z, GRIP_BODY[:2], 0.0, 0.0, k, DT)
        return op, (w, op.waist_vel)

    _, (w, wv) = jax.lax.scan(step, op, jax.random.split(jax.random.PRNGKey(1), 100))
    assert float(jnp.abs(w[-1, 1])) > 3.0  # a clear lateral force ...
    assert float(jnp.abs(wv[-1, 1])) < 0.02  # ... with no lateral body motion


def test_waist_imu_estimate_tracks_walking_zeroes_standing_and_drifts_with_tilt():
    sch = _sched(("stand", 1.0), ("forward", 4.0), ("stand", 2.0))
    clean = _jit(0, sch, 7.0, tilt=0.0, perfect=True)
    tilted = _jit(0, sch, 7.0, tilt=0.03, perfect=True)
    walk = slice(1250, 2250)  # 2.5 s .. 4.5 s: 1.5 s into forward walking
    true = clean["body_vel"][walk].mean(0)
    est = clean["v_h"][walk, :2].mean(0)
    assert est[0] == pytest.approx(true[0] * float(POOL.pdr_scale[0]), rel=0.2)
    err_clean = np.hypot(*(clean["v_h"][walk, :2] - clean["body_vel"][walk]).T).mean()
    err_tilt = np.hypot(*(tilted["v_h"][walk, :2] - tilted["body_vel"][walk]).T).mean()
    assert err_tilt > 1.5 * err_clean  # gravity leaking through the attitude error makes the direction drift
    assert np.abs(clean["v_h"][-150:, :2]).max() < 0.05  # zero-velocity update when standing
    # not the true velocity plus white noise: the estimate is not centred on the truth sample by sample
    assert np.abs(clean["v_h"][walk, :2] - clean["waist_vel"][walk]).mean() > 0.02


def test_person_tracker_follows_the_relative_state_with_noise_and_lag():
    out = _jit(4, _sched(("stand", 1.0), ("rightward", 4.0)), 5.0, perfect=True)
    err = out["x_r"][500:] - out["x_r_true"][500:]
    assert np.abs(err[:, :2]).mean() < 0.05  # position within a few cm
    assert np.abs(err[:, :2]).mean() > 0.002  # but not the truth
    assert np.abs(err[:, 4]).mean() < 0.15


def test_population_is_a_fixed_draw_and_the_ood_set_is_wider():
    again = opm.operator_pool()
    for a, b in zip(jax.tree_util.tree_leaves(POOL), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    arr = np.stack([np.asarray(v) for v in jax.tree_util.tree_leaves(POOL)], -1)
    assert arr.shape[0] == N_POOL and len({tuple(r) for r in arr}) == N_POOL
    v = np.asarray(POOL.v_pref)
    groups = [popm.ood_group_of(i) for i in range(N_POOL)]
    slow = [i for i, g in enumerate(groups) if g == "slow_elderly"]
    brisk = [i for i, g in enumerate(groups) if g == "brisk"]
    left = [i for i, g in enumerate(groups) if g == "left_hand"]
    novice = [i for i, g in enumerate(groups) if g == "novice_overpush"]
    assert v[slow].max() < v[:N_OPERATORS].min() and v[brisk].min() > v[:N_OPERATORS].max()
    assert (np.asarray(POOL.grip_side_m)[left] > 0).all()  # left hand
    assert np.asarray(POOL.lead_s)[novice].mean() > np.asarray(POOL.lead_s)[:N_OPERATORS].mean() + 0.05
    # in-distribution parameters lie inside their documented ranges
    for name, dist in popm.POPULATION.items():
        vals = np.abs(np.asarray(getattr(POOL, name))[:N_OPERATORS]) if name == "grip_side_m" else \
            np.asarray(getattr(POOL, name))[:N_OPERATORS]
        assert (vals >= dist.lo - 1e-6).all() and (vals <= dist.hi + 1e-6).all(), name
    with pytest.raises(ValueError, match="not in"):
        popm.ood_group_of(N_POOL)


def test_guide_error_corrects_drift_and_overshoot_but_waits_for_a_small_lag():
    d = jnp.array([1.0, 0.0])  # walking along +x; err = ref - robot
    np.testing.assert_allclose(opm.guide_error(jnp.array([0.1, 0.3]), d, True), [0.0, 0.3], atol=1e-7)  # lag 0.1: waited for
    np.testing.assert_allclose(opm.guide_error(jnp.array([-0.2, 0.0]), d, True), [-0.2, 0.0], atol=1e-7)  # ahead: pulled back
    lag = 0.4  # beyond GUIDE_LAG_M: tugged by the excess
    np.testing.assert_allclose(opm.guide_error(jnp.array([lag, 0.0]), d, True), [lag - opm.GUIDE_LAG_M, 0.0], atol=1e-6)
    np.testing.assert_allclose(opm.guide_error(jnp.array([0.1, -0.2]), d, False), [0.1, -0.2], atol=1e-7)  # standing


def test_uneven_ground_slows_the_person_and_makes_more_balance_corrections():
    assert float(opm.ground_irregularity(0.05)) == 0.0 and float(opm.ground_irregularity(0.9)) == 1.0
    p = opm.select_operator(POOL, 4)
    sch = _sched(("stand", 0.5), ("forward", 20.0))
    op0 = opm.init_operator(p, sch, jnp.zeros(3), jnp.array([GRIP_BODY[0], 0.0, GRIP_Z]), jax.random.PRNGKey(0))

    @jax.jit
    def run(unevenness):
        def step(op, k):  # a robot that follows the body exactly (no arm force to slow the person)
            grip = jnp.concatenate([op.ref[:2] + GRIP_BODY[:2], jnp.array([GRIP_Z])])
            op, _ = opm.operator_step(op, grip, jnp.zeros(3), GRIP_Z, GRIP_BODY[:2], 0.0, 0.0, k, DT, unevenness)
            return op, (op.u_int[0], op.balance_left > 0)
        return jax.lax.scan(step, op0, jax.random.split(jax.random.PRNGKey(1), int(20.5 / DT)))[1]

    (u_flat, b_flat), (u_rough, b_rough) = run(0.0), run(1.0)
    steady = slice(int(3.0 / DT), None)
    assert float(jnp.median(u_rough[steady])) == pytest.approx((1 - opm.ROUGH_SLOW) * float(jnp.median(u_flat[steady])), rel=0.02)
    onsets = lambda b: int(jnp.sum(b[1:] & ~b[:-1]))  # noqa: E731
    # x(1 + ROUGH_EVENTS[0]) = x2 the rate, but a correction (0.3-0.6 s) must end before the next starts:
    # onsets per second lambda / (1 + lambda D), ~1.7x more at the pool's 0.45/s
    assert onsets(b_rough) > 1.3 * onsets(b_flat) > 0


def test_stumbles_reach_35_50_n_at_the_rate_the_population_implies():
    """The operator's own disturbances meet the push-recovery forces: each stumble adds a jerk of the
    operator's stumble_n (33-50 N in the population) to the handle force at once, and stumbles start at
    the operator's stumble_rate (Poisson; 16 operators x 90 s, a robot that keeps to the person's path)."""
    ops = jnp.arange(16) % N_POOL
    sch = _sched(("stand", 0.5), ("forward", 95.0))
    seconds = 90.0

    @jax.jit
    @jax.vmap
    def run(i):
        p = opm.select_operator(POOL, i)
        op0 = opm.init_operator(p, sch, jnp.zeros(3), jnp.array([GRIP_BODY[0], 0.0, GRIP_Z]), jax.random.PRNGKey(i))

        def step(op, k):
            grip = jnp.concatenate([op.ref[:2] + GRIP_BODY[:2], jnp.array([GRIP_Z])])
            op, w = opm.operator_step(op, grip, jnp.zeros(3), GRIP_Z, GRIP_BODY[:2], 0.0, 0.0, k, DT)
            return op, (op.stumble_left > 0, w[:2])
        keys = jax.random.split(jax.random.PRNGKey(100 + i), int(seconds / DT))
        return jax.lax.scan(step, op0, keys)[1], p.stumble_rate, p.stumble_n

    (on, f), rate, f_n = jax.tree_util.tree_map(np.asarray, run(ops))
    assert (f_n >= 33.0).all() and (f_n <= 50.0).all()
    onsets = on[:, 1:] & ~on[:, :-1]
    n = int(onsets.sum())
    expect = float(np.sum(rate * (seconds - 1.0)))  # none in the first second ("moving")
    assert expect > 10 and abs(n - expect) < 3.5 * np.sqrt(expect), (n, expect)
    # the handle force jumps by the stumble's force at its onset (unless the person's 80 N clips it)
    e, t = np.nonzero(onsets)
    jump = np.linalg.norm(f[e, t + 1] - f[e, t], axis=-1)
    clipped = np.linalg.norm(f[e, t + 1], axis=-1) > opm.F_MAX_N - 0.5
    assert (~clipped).sum() >= 8
    np.testing.assert_allclose(jump[~clipped], f_n[e][~clipped], rtol=0.1)
