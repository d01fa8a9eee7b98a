"""Pieces of the locomotion layer (hand-derived properties) and a short closed-loop run."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasc_jax.control import foothold as fh
from uasc_jax.control import gait, wbc
from uasc_jax.control.geometry import CCW, polygon_margin
from uasc_jax.envs.terrain import TerrainMap


def test_duty_factor_rises_with_risk_and_load_and_swing_shortens():
    p = gait.gait_params()
    etas = jnp.linspace(0, 1, 11)
    z = np.asarray(jax.vmap(lambda e: gait.duty_factor(p, e, 0.0))(etas))
    assert np.all(np.diff(z) >= 0) and z[-1] > z[0]
    assert float(gait.duty_factor(p, 0.0, 30.0)) > float(gait.duty_factor(p, 0.0, 0.0))
    f_lo = float(gait.gait_frequency(p, 0.5, 1.0))
    f_hi = float(gait.gait_frequency(p, 0.5, 0.0))
    assert f_lo < f_hi  # risk slows the gait
    # swing duration (eq. 32) by hand: (1 - 0.6) / 2.0 = 0.2 s
    assert abs(float(gait.swing_duration(2.0, 0.6)) - 0.2) < 1e-7


def test_phase_is_continuous_when_frequency_changes_and_trot_pairs():
    ph = 0.3
    for f in (2.0, 2.8, 1.6):
        nxt = float(gait.advance_phase(ph, f, 0.002))
        assert abs(nxt - ph - f * 0.002) < 1e-6
        ph = nxt
    chi, _ = gait.contact_schedule(jnp.asarray(0.2), 0.55)
    chi = np.asarray(chi)
    assert chi[0] == chi[3] and chi[1] == chi[2] and chi[0] != chi[1]


def _map_with_unsafe_cell(cell, kind):
    """An 11 x 11 map (class friction 0.8) with one cell steep (rho 0) or slick (mu 0.2)."""
    n = 11
    one, z = jnp.ones((n, n)), jnp.zeros((n, n))
    rho = one.at[cell].set(0.0) if kind == "steep" else one
    mu = 0.8 * one if kind == "steep" else (0.8 * one).at[cell].set(0.2)
    return TerrainMap(h=z, s=z, rho=rho, o=z, xy=jnp.zeros((n, n, 2)), mu=mu)


def test_unsafe_terrain_by_hand():
    """J_terr of eq. (37): (1 - rho) + o + k_slick max(1 - mu / mu_class, 0)."""
    n = 3
    tmap = TerrainMap(h=jnp.zeros((n, n)), s=jnp.zeros((n, n)), rho=jnp.full((n, n), 0.75),
                      o=jnp.zeros((n, n)).at[0, 0].set(1.0), xy=jnp.zeros((n, n, 2)),
                      mu=jnp.full((n, n), 0.8).at[1, 1].set(0.2).at[2, 2].set(1.0))
    u = np.asarray(fh.unsafe_terrain(tmap, 0.8, 3.0))
    np.testing.assert_allclose(u[0, 0], 0.25 + 1.0, rtol=1e-6)  # occupied
    np.testing.assert_allclose(u[1, 1], 0.25 + 3.0 * 0.75, rtol=1e-6)  # slick: mu 0.2 of 0.8
    np.testing.assert_allclose(u[2, 2], 0.25, rtol=1e-6)  # grippier than the class: no bonus
    np.testing.assert_allclose(u[0, 1], 0.25, rtol=1e-6)


@pytest.mark.parametrize("smooth", [False, True])
@pytest.mark.parametrize("kind", ["steep", "slick"])
def test_footholds_avoid_a_marked_unsafe_cell(smooth, kind):
    fp = fh.foothold_params()
    # base at the origin, yaw 0; the map centre is 0.25 m ahead; cell (7, 5) is at x=0.45, y=0
    tmap = _map_with_unsafe_cell((7, 5), kind)
    field = fh.unsafe_terrain(tmap, 0.8, fp.k_slick)
    p_bias = jnp.array([0.43, 0.01])  # near, not exactly at, the unsafe cell centre
    cands = p_bias + jnp.asarray(fh.CANDIDATE_OFFSETS)
    unsafe = fh.map_sample(tmap, field, cands, 0.0, jnp.zeros(2), 0.1, 0.25, 11)
    # a wide polygon around the origin: the support term is satisfied for every candidate
    others = jnp.array([[0.45, 0.3], [0.45, -0.3], [-0.45, 0.3], [-0.45, -0.3]])
    cost = fh.foothold_cost(cands, p_bias, jnp.array([0.45, 0.0]), jnp.zeros(2), others, 0, unsafe, fp)
    p = fh.select_foothold(cost, cands, smooth, fp.temperature)
    dist = float(jnp.linalg.norm(p - p_bias))
    assert dist > 0.03  # moved off the unsafe cell ...
    assert float(fh.map_sample(tmap, field, p, 0.0, jnp.zeros(2), 0.1, 0.25, 11)) < 0.5
    safe = fh.select_foothold(cost * 0 + fp.lam_n * jnp.sum((cands - p_bias) ** 2, -1), cands, smooth, fp.temperature)
    assert float(jnp.linalg.norm(safe - p_bias)) < 0.02  # ... and stays on the nominal spot when safe


def test_support_term_widens_a_narrow_polygon():
    """J_supp of eq. (37): with the capture point near the left edge, the FL foothold moves out."""
    fp = fh.foothold_params()
    others = jnp.array([[0.19, 0.12], [0.19, -0.12], [-0.19, 0.12], [-0.19, -0.12]])
    icp = jnp.array([0.0, 0.08])  # 4 cm inside the left edge
    cands = others[0] + jnp.asarray(fh.CANDIDATE_OFFSETS)
    cost = fh.foothold_cost(cands, others[0], jnp.array([0.19, 0.05]), icp, others, 0, jnp.zeros(len(cands)), fp)
    p = fh.select_foothold(cost, cands, False, fp.temperature)
    margin = lambda q: float(polygon_margin(others.at[0].set(q)[CCW], icp))  # noqa: E731
    assert float(p[1]) > 0.12 + 0.015  # stepped out to the left
    assert margin(p) > margin(others[0]) + 0.005
    far = fh.foothold_cost(cands, others[0], jnp.array([0.19, 0.05]), jnp.zeros(2), others, 0,
                           jnp.zeros(len(cands)), fp)
    np.testing.assert_allclose(np.asarray(fh.select_foothold(far, cands, False, fp.temperature)),
                               np.asarray(others[0]), atol=1e-6)  # centred capture point: no shift


def test_late_swing_holds_its_foothold():
    new = jnp.arange(12.0).reshape(4, 3)
    prev = -jnp.ones((4, 3))
    stance = jnp.array([True, False, False, False])
    s = jnp.array([0.9, 0.2, 0.5, 0.8])  # leg 0 is in stance: its s does not matter
    out = np.asarray(fh.hold_late_swing(new, prev, stance, s, 0.5))
    np.testing.assert_array_equal(out[:3], np.asarray(new[:3]))  # stance, early swing, at the latch
    np.testing.assert_array_equal(out[3], -np.ones(3))  # past the latch: held


def test_push_holds_footholds_later_and_steps_faster_by_hand():
    """Under a push the latch moves from latch_s towards latch_push_s and the gait frequency rises by
    k_f_push, bounded by f_max_hz unpushed and by f_push_max_hz at push level 1."""
    fp, gp = fh.foothold_params(), gait.gait_params()
    assert float(fh.push_latch(fp, 0.0)) == pytest.approx(float(fp.latch_s))
    assert float(fh.push_latch(fp, 1.0)) == pytest.approx(float(fp.latch_push_s))
    assert float(fh.push_latch(fp, 0.5)) == pytest.approx(0.5 * float(fp.latch_s + fp.latch_push_s))
    # a foot at 80 % of its swing: held unpushed (latch 0.5), still following its target when pushed
    new, prev = jnp.ones((4, 3)), jnp.zeros((4, 3))
    swing, s = jnp.zeros(4, bool), jnp.full(4, 0.8)
    assert np.allclose(fh.hold_late_swing(new, prev, swing, s, fh.push_latch(fp, 0.0)), 0.0)
    assert np.allclose(fh.hold_late_swing(new, prev, swing, s, fh.push_latch(fp, 1.0)), 1.0)
    f_max, f_push = float(gp.f_max_hz), float(gp.f_push_max_hz)
    assert float(gait.push_frequency(gp, 2.4, 0.0)) == pytest.approx(2.4)
    assert float(gait.push_frequency(gp, 2.4, 1.0)) == pytest.approx(min(2.4 + float(gp.k_f_push), f_push))
    assert float(gait.push_frequency(gp, f_max, 0.0)) == pytest.approx(f_max)  # unpushed bound kept
    assert float(gait.push_frequency(gp, f_max, 1.0)) == pytest.approx(min(f_max + float(gp.k_f_push), f_push))
    assert f_push > f_max


def test_pull_level_holds_and_lowers_the_acceleration_bound_by_hand():
    """The handle force's pull level is 0 up to f_pull_n, 1 from f_pull_n + f_pull_span_n along the
    base's x axis, scaled by the force's fore-aft share (0 for a sideways pull), decays linearly over
    pull_release_s after the pull, and moves the WBC's planar acceleration bound from a_max_xy to
    a_max_pull_xy."""
    p = wbc.wbc_params()
    f0, span, dt = float(p.f_pull_n), float(p.f_pull_span_n), 0.002
    assert float(wbc.pull_hold(p, jnp.array([f0 - 1.0, 0.0]), 0.0, dt)) == 0.0
    assert float(wbc.pull_hold(p, jnp.array([-(f0 + span), 0.0]), 0.0, dt)) == pytest.approx(1.0)
    assert float(wbc.pull_hold(p, jnp.array([0.0, -(f0 + span)]), 0.0, dt)) == pytest.approx(0.0, abs=1e-6)
    diag = (f0 + span) * jnp.array([np.sqrt(0.5), np.sqrt(0.5)])  # 45 deg: half the force's square fore-aft
    assert float(wbc.pull_hold(p, diag, 0.0, dt)) == pytest.approx(0.5, abs=1e-5)
    back = jnp.array([-(f0 + 0.5 * span), 0.0])  # a backward pull halfway up the span
    assert float(wbc.pull_hold(p, back, 0.0, dt)) == pytest.approx(0.5, abs=1e-5)
    lvl = 1.0
    for _ in range(int(0.5 * float(p.pull_release_s) / dt)):
        lvl = float(wbc.pull_hold(p, jnp.zeros(2), lvl, dt))
    assert lvl == pytest.approx(0.5, abs=1e-3)
    assert float(wbc.pull_accel_bound(p, 0.0).a_max_xy) == pytest.approx(float(p.a_max_xy))
    assert float(wbc.pull_accel_bound(p, 1.0).a_max_xy) == pytest.approx(float(p.a_max_pull_xy))
    assert float(p.a_max_pull_xy) < float(p.a_max_xy)
    # the bound acts on the velocity loop's planar force: a 1 m/s error asks kv_xy m/s^2, gets a_max
    q = wbc.pull_accel_bound(p, 1.0)
    W = wbc.desired_wrench(q, 15.0, jnp.eye(3), jnp.zeros(3), jnp.zeros(3), 0.0, jnp.array([1.0, 0.0, 0.0]), 0.0)
    assert float(W[0]) == pytest.approx(15.0 * float(p.a_max_pull_xy), rel=1e-4)


def test_push_widening_is_wider_on_the_side_of_a_sideways_pull_by_hand():
    """Pushed feet step out by widen_push_m on both sides and by widen_pull_m more on the side that a
    sideways handle pull goes to; nothing unpushed, no extra for a fore-aft pull."""
    fp = fh.foothold_params()
    side = jnp.array([1.0, -1.0, 1.0, -1.0])  # FL, FR, RL, RR
    w0, wp = float(fp.widen_push_m), float(fp.widen_pull_m)
    left = np.asarray(fh.push_widening(fp, 1.0, side, jnp.array([0.0, 50.0])))  # pulled to the left (+y)
    np.testing.assert_allclose(left, [w0 + wp, w0, w0 + wp, w0], atol=1e-6)
    np.testing.assert_allclose(fh.push_widening(fp, 1.0, side, jnp.array([-50.0, 0.0])), w0, atol=1e-6)
    np.testing.assert_allclose(fh.push_widening(fp, 0.0, side, jnp.array([0.0, 50.0])), 0.0, atol=1e-9)
    half = np.asarray(fh.push_widening(fp, 0.5, side, jnp.array([0.0, -30.0])))  # to the right, half pushed
    np.testing.assert_allclose(half, 0.5 * np.array([w0, w0 + wp, w0, w0 + wp]), atol=1e-6)


def test_no_crossing_keeps_each_foothold_on_its_own_side_by_hand():
    """A foothold planned across the base's sagittal plane (or nearer it than min_m) moves sideways in
    the heading frame to min_m on its own side; the others and every fore-aft coordinate stay."""
    side = jnp.array([1.0, -1.0, 1.0, -1.0])  # FL, FR, RL, RR
    base, yaw = jnp.array([1.0, 2.0]), jnp.pi / 2  # heading along world +y: heading-frame left is world -x
    rel_h = np.array([[0.2, 0.15], [0.2, -0.15], [-0.2, 0.02], [-0.2, 0.10]])  # RL too near, RR across
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    to_w = lambda r: np.asarray(base) + r @ np.array([[c, s], [-s, c]])  # noqa: E731
    out = np.asarray(fh.no_crossing(jnp.asarray(to_w(rel_h)), base, yaw, side, 0.06))
    want = rel_h.copy()
    want[2, 1], want[3, 1] = 0.06, -0.06
    np.testing.assert_allclose(out, to_w(want), atol=1e-6)
    np.testing.assert_allclose(fh.no_crossing(jnp.asarray(to_w(rel_h)), base, yaw, side, -1.0), to_w(rel_h), atol=1e-6)


def test_nominal_foothold_eq34_by_hand():
    hip = jnp.array([[0.2, 0.1]] * 4)
    r_ref = jnp.array([[0.0, 0.05]] * 4)
    u = jnp.array([0.4, 0.0, 0.0])
    p = fh.nominal_foothold(hip, 0.0, r_ref, u, 0.125, 0.0, jnp.zeros(2), jnp.zeros((4, 2)))
    np.testing.assert_allclose(np.asarray(p[0]), [0.2 + 0.4 * 0.125, 0.15], atol=1e-7)


def test_force_distribution_reproduces_feasible_wrench_and_respects_cone():
    p = wbc.wbc_params()
    feet = jnp.array([[0.19, 0.14, -0.27], [0.19, -0.14, -0.27], [-0.19, 0.14, -0.27], [-0.19, -0.14, -0.27]])
    W = jnp.array([5.0, -3.0, 150.0, 0.5, -1.0, 0.3])
    f, resid = wbc.distribute_forces(W, feet, jnp.ones(4, bool), 0.8, p)
    G = jnp.concatenate([jnp.concatenate([jnp.eye(3), wbc.skew(r)], 0) for r in feet], 1)
    np.testing.assert_allclose(np.asarray(G @ f.reshape(-1)), np.asarray(W), atol=0.05)
    rng = np.random.default_rng(0)
    for _ in range(50):
        Wr = jnp.asarray(rng.normal(0, [80, 80, 150, 20, 20, 20]))
        stance = jnp.asarray(rng.random(4) < 0.6)
        mu = float(rng.uniform(0.3, 1.0))
        f, _ = wbc.distribute_forces(Wr, feet, stance, mu, p)
        f = np.asarray(f)
        ft = np.linalg.norm(f[:, :2], axis=1)
        on = np.asarray(stance)
        assert np.all(ft[on] <= mu * f[on, 2] + 1e-4) and np.all(f[on, 2] >= p.fz_min - 1e-4)
        assert np.all(f[~on] == 0.0)


def test_admittance_eq40_scales_with_confidence_and_risk():
    f = jnp.array([10.0, -5.0])
    dv = wbc.admittance(f, jnp.zeros(2), 1.0, 0.0, 0.004, 0.0)
    np.testing.assert_allclose(np.asarray(dv), [0.04, -0.02], atol=1e-7)
    assert float(jnp.abs(wbc.admittance(f, jnp.zeros(2), 0.5, 0.5, 0.004, 0.0)).max()) == pytest.approx(0.01)
    assert float(jnp.abs(wbc.admittance(f, jnp.zeros(2), 1.0, 1.0, 0.004, 0.0)).max()) == 0.0


def test_bracing_rises_with_sideways_load_holds_then_releases():
    p = wbc.wbc_params()
    assert float(wbc.brace_level(p, 0.0, 0.0, 0.002)) == 0.0
    full = float(wbc.brace_level(p, -2 * float(p.f_brace_n), 0.0, 0.002))
    assert full == 1.0 and float(wbc.brace_level(p, 0.5 * float(p.f_brace_n), 0.0, 0.002)) == pytest.approx(0.5)
    # after the load is gone the level decays linearly over brace_release_s
    lvl, dt = 1.0, 0.002
    for _ in range(int(0.5 * float(p.brace_release_s) / dt)):
        lvl = float(wbc.brace_level(p, 0.0, lvl, dt))
    assert lvl == pytest.approx(0.5, abs=0.01)
    q = wbc.brace(p, 1.0)
    assert float(q.w_moment) == pytest.approx(float(p.w_moment_load))
    assert float(q.kp_rot) == pytest.approx(float(p.kp_rot_load))
    assert float(wbc.brace(p, 0.0).kp_rot) == pytest.approx(float(p.kp_rot))


def test_joint_torques_eq38_by_hand():
    """tau = J^T F + bias - k_passive * passive on stance legs only."""
    rng = np.random.default_rng(3)
    J = jnp.asarray(rng.normal(size=(4, 3, 3)), jnp.float32)
    F = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
    bias = jnp.asarray(rng.normal(size=12), jnp.float32)
    passive = jnp.asarray(rng.normal(size=12), jnp.float32)
    stance = jnp.array([True, False, False, True])
    tau = np.asarray(wbc.joint_torques(J, F, bias, passive, stance, 0.5))
    for i in range(4):
        want = np.asarray(J[i]) @ np.asarray(F[i]) + np.asarray(bias[3 * i:3 * i + 3])
        if stance[i]:
            want = want - 0.5 * np.asarray(passive[3 * i:3 * i + 3])
        np.testing.assert_allclose(tau[3 * i:3 * i + 3], want, rtol=1e-5, atol=1e-5)


def test_slip_is_contact_point_sliding_not_rolling():
    """A sphere foot rolling without sliding (MuJoCo C's cvel of a rolling ball) has a stationary
    contact point; one spinning in place slides at omega r; a pure translation slides at its speed."""
    import mujoco

    from uasc_jax.control.locomotion import contact_point_velocity

    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body pos="0 0 .1"><freejoint/><geom type="sphere" size=".1"/></body>'
        "</worldbody></mujoco>")
    d = mujoco.MjData(m)
    d.qvel[:] = [0.3, -0.2, 0.0, 2.0, 3.0, 0.5]  # rolls: v = omega x (r z), any spin about z
    mujoco.mj_forward(m, d)
    v = np.asarray(contact_point_velocity(jnp.asarray(d.cvel[1, 3:]), jnp.asarray(d.cvel[1, :3]), 0.1))
    assert np.allclose(v, 0.0, atol=1e-6)
    spin = contact_point_velocity(jnp.zeros(3), jnp.array([0.0, 4.0, 0.0]), 0.02)
    assert np.allclose(np.asarray(spin), [-0.08, 0.0], atol=1e-7)
    slide = contact_point_velocity(jnp.array([0.1, -0.05, 0.3]), jnp.zeros(3), 0.02)
    assert np.allclose(np.asarray(slide), [0.1, -0.05])


def test_push_level_and_capture_offset_by_hand():
    """Capture-point stepping: the push level rises from 0 (capture point 5 cm inside the feet's contacts)
    to 1 (2 cm inside); the offset adds the capture point's velocity feedback beyond Raibert's and the
    support shift f h_grip / (m g) that balances a sustained pull at the grip."""
    from uasc_jax.control import foothold as fh

    fp = fh.foothold_params()
    lv = [float(fh.push_level(fp, jnp.asarray(m))) for m in (0.10, 0.05, 0.035, 0.02, -0.2)]
    assert lv == pytest.approx([0.0, 0.0, 0.5, 1.0, 1.0], abs=1e-6)
    v_err, f_ext, h, mass, lever = jnp.array([0.0, 0.4]), jnp.array([0.0, 38.0]), 0.3, 15.0, 0.6
    off = np.asarray(fh.capture_offset(fp, 1.0, v_err, h, fp.k_fb, f_ext, mass, lever))
    t_cp = np.sqrt(h / 9.81)
    expect_y = float(fp.k_cp) * ((t_cp - float(fp.k_fb)) * 0.4 + 38.0 * lever / (mass * 9.81))
    np.testing.assert_allclose(off, [0.0, expect_y], rtol=1e-5)
    assert expect_y > 0.15  # a 38 N pull at the grip moves the support some 15 cm towards it
    assert np.allclose(fh.capture_offset(fp, 0.0, v_err, h, fp.k_fb, f_ext, mass, lever), 0.0)


def test_push_recovery_names_a_bad_direction_or_size():
    from eval import push_recovery

    with pytest.raises(ValueError, match="sideways"):
        push_recovery.main(["--directions", "lateral,sideways"])
    with pytest.raises(ValueError, match="sustained-envs 0"):
        push_recovery.main(["--sustained-envs", "0"])


def test_heading_frame_rotation_by_hand():
    from uasc_jax.numerics import from_heading, to_heading

    # a robot facing +y (yaw 90 deg): world +y is its forward, world +x its right
    yaw = jnp.float32(np.pi / 2)
    np.testing.assert_allclose(to_heading(jnp.array([0.0, 2.0]), yaw), [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(to_heading(jnp.array([1.0, 0.0]), yaw), [0.0, -1.0], atol=1e-6)
    v = jnp.array([[0.3, -0.4], [1.0, 2.0]])
    for a in (-2.5, 0.0, 0.7):
        np.testing.assert_allclose(from_heading(to_heading(v, a), a), v, atol=1e-6)
        np.testing.assert_allclose(jnp.linalg.norm(to_heading(v, a), axis=-1), jnp.linalg.norm(v, axis=-1), rtol=1e-6)


def test_stability_margin_by_hand():
    feet = jnp.array([[0.2, 0.1], [0.2, -0.1], [-0.2, 0.1], [-0.2, -0.1]])
    assert float(wbc.stability_margin(feet, jnp.zeros(2), jnp.zeros(2), 0.27)) == pytest.approx(0.1)
    assert float(wbc.stability_margin(feet, jnp.array([0.0, 0.15]), jnp.zeros(2), 0.27)) == pytest.approx(-0.05)


def test_override_loco_params_sets_strong_float32_and_names_bad_specs():
    from uasc_jax.control.locomotion import loco_params, override_loco_params

    p = override_loco_params(loco_params(), "foothold.supp_margin_m=0.12,loco.k_a=0.001")
    assert float(p.foothold.supp_margin_m) == pytest.approx(0.12) and float(p.k_a) == pytest.approx(0.001)
    assert p.foothold.supp_margin_m.dtype == jnp.float32 and not p.foothold.supp_margin_m.weak_type
    assert float(p.foothold.lam_s) == float(loco_params().foothold.lam_s)  # the rest untouched
    for bad, msg in (("foothold.bogus=1", "no such locomotion parameter"), ("nogroup.x=1", "no such"),
                     ("foothold.supp_margin_m", "expected group.field=value")):
        with pytest.raises(ValueError, match=msg):
            override_loco_params(loco_params(), bad)


def test_benchmark_quick_runs_and_writes_json(tmp_path, capsys, monkeypatch):
    import copy
    import json

    from eval import benchmark
    from uasc_jax import cli
    from uasc_jax.config import TerrainConfig
    from uasc_jax.models.checkpoint import load_default

    written, write_json = [], cli.write_json
    monkeypatch.setattr(cli, "write_json", lambda path, obj: (written.append(copy.deepcopy(obj)), write_json(path, obj)))
    assert benchmark.main(["--quick", "--profile", "--out", str(tmp_path)]) == 0
    assert "bare steps/s" in capsys.readouterr().out
    res = json.loads((tmp_path / "benchmark.json").read_text())
    # written after the batch size, before the part ends (a run cut off keeps it), marked unfinished
    assert len(written) == 2 and written[0]["unfinished_parts"] == ["physics"] and "8" in written[0]["ratio"]["Ours"]
    assert "unfinished_parts" not in res and "cpu_mujoco_steps_per_s" not in written[0]
    assert res["meta"]["command"] == "python -m eval.benchmark --quick --profile --out " + str(tmp_path)
    assert res["meta"]["commit"] == cli.commit() and res["meta"]["date"] and res["meta"]["device"].startswith("cpu")
    for k in ("device", "bare", "closed_loop", "ratio", "mem_per_env_bytes", "cpu_mujoco_steps_per_s", "cpu_threads"):
        assert k in res
    assert set(res["bare"]) == {"8"} and set(res["closed_loop"]) == {"Locomotion", "Ours", "FOG"}
    for k, v in res["closed_loop"].items():
        assert set(v) == {"8"} and v["8"] > 0, k
        assert res["ratio"][k]["8"] == pytest.approx(v["8"] / res["bare"]["8"], rel=1e-6)  # closed loop / bare
    # the profile summary of the traced calls (host thread-pool events on the CPU)
    pr = res["profile"]
    assert pr["envs"] == 8 and set(pr) == {"envs", "bare", "Locomotion", "Ours", "FOG"}
    for part in ("bare", "Locomotion", "Ours", "FOG"):
        assert pr[part]["device_us_per_step"] > 0 and pr[part]["kernels_per_step"] > 0
        shares = [t["share"] for t in pr[part]["top"]]
        assert shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 1.0 + 1e-9
    assert res["ls_iterations"] == TerrainConfig().ls_iterations and res["terrain_set"] == []
    # what the memory per env is made of, against sizes derived by hand
    mb, tc = res["mem_breakdown_per_env_bytes"], TerrainConfig()
    assert mb["envs"] == 8 and mb["model_heightfield"] == 2 * tc.n_grid ** 2 * 4  # heights + friction map, float32
    n_members = load_default("full").members
    assert mb["controller_intent_window"] == n_members * 16 * 3 * 64 * 4  # [E, 16, 3 gates, 64] float32
    assert mb["mjx_data_contacts_constraints"] > 0 and mb["mjx_data_other"] > 0 and mb["env_state_other"] > 0
    assert all(mb[f"xla_temp_{k}"] > 0 for k in ("bare", "Locomotion", "Ours"))
    assert set(res["compile_s"]["8"]) == {"bare", "Locomotion", "Ours"} and min(res["compile_s"]["8"].values()) > 0
    assert res["fast_compile"] is True  # --quick: unoptimised code, a check that it runs
    assert res["commands"] == {"physics": res["command"]} and "table2_wall_s" not in res  # --quick: physics only
    # a bad part, a bad scene override are named before anything is compiled
    with pytest.raises(SystemExit):
        benchmark.main(["--quick", "--parts", "physics,speed", "--out", str(tmp_path / "bad")])
    assert "--parts ['speed'] not allowed" in capsys.readouterr().err
    for bad, msg in ((["--set", "cone=round"], "terrain.cone='round'"), (["--set", "bogus=1"], "unknown field"),
                     (["--parts", "scaling", "--scaling-envs", "0"], "--scaling-envs must be positive"),
                     (["--parts", "scaling", "--scaling-loops", "bare,FOG"], "expected bare and/or Ours"),
                     (["--profile", "--profile-envs", "16"], "--profile-envs 16 is not one of --sizes [8]")):
        with pytest.raises(SystemExit):
            benchmark.main(["--quick", *bad, "--out", str(tmp_path / "bad")])
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_chunk_timer_times_chunks_and_traces_only_the_second(tmp_path):
    """The Table II child's progress callback: chunk walls from successive callbacks, and a profiler trace
    that covers the second chunk's work and nothing after it."""
    import time

    from eval import benchmark

    f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T)
    x = jnp.ones((64, 64))
    timer = benchmark.ChunkTimer(str(tmp_path / "trace"))
    for done in (1, 2, 3):
        jax.block_until_ready(f(x))
        if done == 2:
            time.sleep(0.2)
        timer(done, 3, "chunks")
        assert timer.tracing == (done == 1)  # started after the first chunk, stopped at the second
    walls = timer.chunk_walls_s
    # the third chunk's wall starts after the callback that stopped (and wrote) the trace: 1 s under load
    # when the callback's own time was counted
    assert len(walls) == 2 and walls[0] >= 0.2 and walls[1] < walls[0]
    prof = benchmark.profile_summary(str(tmp_path / "trace"), n_steps=1)
    assert "error" not in prof and prof["kernels_per_step"] > 0
    plain = benchmark.ChunkTimer()  # no profile: timing only, and a one-chunk call never starts a trace
    plain(1, 1, "one")
    assert plain.chunk_walls_s == [] and not plain.tracing


def test_locomotion_eval_short_run_forward_walks(tmp_path):
    """End-to-end: on asphalt the trot walks forward without falling and torques stay in limits."""
    import json

    from eval import locomotion

    assert locomotion.main(["--envs", "3", "--seconds", "3", "--terrain", "asphalt", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "locomotion.json").read_text())["asphalt"]
    for mode in ("terrain_aware", "nominal"):
        r = res[mode]
        assert set(r) == {"envs", "falls", "v_err", "w_err", "slip_rate", "m_stab_cm", "max_tau_ratio",
                          "max_joint_speed_ratio", "torque_cut_pct"}
        assert r["envs"] == 3 and r["falls"] == 0
        assert r["v_err"] < 0.15 and r["w_err"] < 0.2  # tracks the commanded velocity (m/s, rad/s)
        assert r["max_tau_ratio"] < 1.0  # no joint asked for more than its torque limit
        assert r["max_joint_speed_ratio"] < 1.0  # nor moved faster than the motors' 30.1 rad/s
        assert r["torque_cut_pct"] < 2.0  # and the motors' torque-speed curve cut few joint samples
        assert r["slip_rate"] <= 0.05 and r["m_stab_cm"] > 5.0


def test_stays_up_under_50n_lateral_handle_pulls_and_steps_with_them():
    """End-to-end push recovery: 8 envs on asphalt (nominal footholds, the locomotion benchmark's random
    commands), a 50 N lateral pull at the grip for 0.5 s from 2 s; none falls, each is carried towards the
    pull (it steps with it rather than standing against it), and 1.0-1.5 s after the pull its lateral velocity
    is back near the command (the forward one lags by up to 0.26 m/s then: the bracing releases over 2 s). With
    the previous push defaults (latch 0.5, 0.4 Hz, no widening, a_max_xy 4, push level from 2 / 5 cm) 3 of
    these 8 envs fall."""
    from uasc_jax import loco_eval as le
    from uasc_jax.control.locomotion import loco_params

    envs, seconds, force = 8, 4.0, 50.0
    run = le.make_runner(seconds, False, pull_n=force, pull_dir="lateral")
    cmds = le.sample_commands("asphalt", envs, np.random.default_rng(77))
    m_b, _, _ = run.env.batch_model(["asphalt"] * envs, seed=77)
    out = run.fn(m_b, jax.random.split(jax.random.PRNGKey(77), envs), jnp.asarray(cmds), loco_params())
    assert not np.asarray(out["fallen"]).any()  # no env fell (or diverged)
    vel = np.asarray(out["vel"])  # [B, T, 3] heading frame, 50 Hz
    t0 = int(le.pull_start(seconds) * 50)
    drift = (vel[:, t0:t0 + 35, 1] - cmds[:, None, 1]).sum(1) / 50.0  # lateral travel beyond the command, 0.7 s
    assert (drift > 0.05).all(), drift  # every robot went some way with the pull (+y: the pull's side)
    peak = np.abs(vel[:, t0:t0 + 50, 1] - cmds[:, None, 1]).max(1)  # the pull's sideways velocity, 1 s
    late = np.abs(vel[:, -25:, 1].mean(1) - cmds[:, 1])  # 1.0-1.5 s after the pull
    # the sideways drift has stopped: each env back within a third of its pull velocity of its lateral command,
    # 0.12 m/s on average (these 8 at 8b5b03e: peak 0.63-1.32, late 0.02-0.18, mean 0.08 m/s; all 64 envs of
    # the cell: late mean 0.103, 17 of 63 above 0.15, the largest 0.29 m/s)
    assert (late < peak / 3).all() and late.mean() < 0.12, (late, peak)


# The reverse-mode test of the locomotion layer (its gains, smooth footholds, WBC, MJX) is part of
# tests/test_shared.py::test_closed_loop_gradient_wrt_risk_weights_lambda_gains_and_locomotion_gains_is_finite.


def test_locomotion_cli_rejects_unknown_terrain(capsys):
    from eval import locomotion

    with pytest.raises(SystemExit):
        locomotion.main(["--terrain", "asphalt,moon", "--out", "/nonexistent/never_written"])
    assert "'moon' is not allowed" in capsys.readouterr().err


def test_eval_terrain_holds_the_fastest_command():
    from uasc_jax.config import TerrainConfig
    from uasc_jax.loco_eval import FLAT_RANGE, terrain_for

    base = TerrainConfig()
    assert terrain_for(3.0) == base  # short runs keep the default 9 m square
    tc = terrain_for(20.0)
    v_max = float(np.hypot(FLAT_RANGE[0, 1], FLAT_RANGE[1, 1]))
    assert tc.half_extent_m >= v_max * 20.0 + 0.9
    assert tc.spacing_m == pytest.approx(base.spacing_m)


def test_compile_log_splits_a_cold_compile_into_trace_lower_and_xla_and_sees_no_recompile():
    """The Table II child's compile breakdown: JAX's monitoring events of a fresh function's first call land in
    the active log under its name (trace, lower, XLA all > 0), a second call of it compiles nothing, and no
    event lands outside a `with` block."""
    from eval import benchmark

    def breakdown_probe(x):
        return jnp.tanh(x @ x.T).sum(0)

    f = jax.jit(breakdown_probe)
    x = jnp.ones((16, 16))
    with benchmark.CompileLog() as log:
        jax.block_until_ready(f(x))
    s = log.summary()
    probe = [r for r in s["functions"] if "breakdown_probe" in r["fun"]]
    assert len(probe) == 1 and all(probe[0].get(k, 0.0) > 0.0 for k in ("trace", "lower", "xla"))
    assert s["stage_s"]["xla"] >= probe[0]["xla"] > 0.0
    with benchmark.CompileLog() as again:
        jax.block_until_ready(f(x))
    assert again.summary()["functions"] == [] and again.summary()["stage_s"]["trace"] == 0.0
    n = len(log.events)
    jax.block_until_ready(jax.jit(lambda y: y * 3.0)(x))  # outside any log
    assert len(log.events) == n and not benchmark.CompileLog._active
