"""Risk and authority law (eqs. 20-28): hand-derived values, the paper's eq. (22) numbers, and
properties over random inputs. Pure JAX, no MJX."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasc_jax.control import authority as au

P = au.authority_params()


def test_risk_by_hand():
    # eq. (20) -> cues: dh 0.04 of 0.08 -> 0.5; slope 0.05 of 0.10 -> 0.5; clearance 0.5 of 1.0 -> 1 - 0.5;
    # |f| = 5 * 7.6 = 38 N of 76 -> 0.5 (3-4-5 triangle); margin 0.06 of 0.12 -> 1 - 0.5
    m = au.risk_descriptor(0.04, 0.05, 0.9, 0.5, 0.06)
    f = jnp.array([3 * 7.6, 4 * 7.6, 0.0])
    cues = au.risk_cues(P, m, f)
    np.testing.assert_allclose(cues, [0.5] * 5, atol=1e-6)
    assert float(au.locomotion_risk(P, cues)) == pytest.approx(0.5, abs=1e-6)  # eq. (21), weights sum to 1
    # one cue at a time: the risk is that cue's weight
    for i, w in enumerate(au.RISK_WEIGHTS):
        assert float(au.locomotion_risk(P, jnp.eye(5)[i])) == pytest.approx(w, abs=1e-6)
    # clipped at 1 even with weights that sum to more
    heavy = au.authority_params(risk_weights=jnp.full(5, 0.4))
    assert float(au.locomotion_risk(heavy, jnp.ones(5))) == 1.0


def test_eq22_sensitivity_numbers_are_the_papers():
    corners = au.perturbed_weight_corners()
    assert corners.shape == (32, 5) and np.allclose(corners.sum(1), 1.0)
    l1 = np.abs(corners - np.asarray(au.RISK_WEIGHTS)).sum(1)
    assert round(float(l1.max()), 4) == 0.0998
    assert round(au.risk_change_bound(au.RISK_WEIGHTS, corners[np.argmax(l1)]), 4) == 0.0499
    # the bound holds for random cues in [0, 1]
    cues = np.random.default_rng(0).uniform(size=(2000, 5))
    w = np.asarray(au.RISK_WEIGHTS)
    for c in corners:
        assert np.abs(cues @ c - cues @ w).max() <= au.risk_change_bound(w, c) + 1e-12


def test_authority_filter_disagreement_blend_by_hand():
    # eq. (23): 0.2 + 0.7 * 0.8 * (1 - 0.25) = 0.62
    assert float(au.authority(P, 0.8, 0.25)) == pytest.approx(0.62, abs=1e-6)
    assert float(au.authority(P, 0.0, 0.0)) == pytest.approx(0.20, abs=1e-6)
    assert float(au.authority(P, 1.0, 0.0)) == pytest.approx(0.90, abs=1e-6)
    # eq. (24): 0.9 * 0.5 + 0.1 * 0.62 = 0.512
    assert float(au.filter_authority(P, 0.5, 0.62)) == pytest.approx(0.512, abs=1e-6)
    # eq. (25): W_u = diag(1, 1, 0.5): (0.3, 0.4, 0) -> 0.5; (0, 0, 1) -> 0.5
    assert float(au.disagreement(P, jnp.array([0.3, 0.4, 0.0]), jnp.zeros(3))) == pytest.approx(0.5, abs=1e-5)
    assert float(au.disagreement(P, jnp.array([0.0, 0.0, 1.0]), jnp.zeros(3))) == pytest.approx(0.5, abs=1e-5)
    # eq. (26): 0.6 exp(-2 * 0.5) = 0.6 / e
    assert float(au.effective_authority(P, 0.6, 0.5)) == pytest.approx(0.6 / math.e, rel=1e-5)
    # eq. (27)
    u = au.blend(0.25, jnp.array([0.8, 0.0, 0.4]), jnp.array([0.0, 0.2, 0.0]))
    np.testing.assert_allclose(u, [0.2, 0.15, 0.1], atol=1e-6)
    # eq. (28): each condition alone, and none
    ok = dict(f_int=jnp.array([10.0, 0, 0]), eta=0.5, d_stab=0.08)
    assert not bool(au.critical(P, **ok))
    assert bool(au.critical(P, **{**ok, "f_int": jnp.array([30.0, 25.0, 0.0])}))  # 39.05 N > 38
    assert bool(au.critical(P, **{**ok, "eta": 0.83}))
    assert bool(au.critical(P, **{**ok, "d_stab": 0.02}))


def _random_ticks(n=4000, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 8)
    return dict(
        u_h=jax.random.uniform(k[0], (n, 3), minval=-1, maxval=1),
        u_r=jax.random.uniform(k[1], (n, 3), minval=-1, maxval=1),
        gamma=jax.random.uniform(k[2], (n,), minval=-0.2, maxval=1.2),
        eta=jax.random.uniform(k[3], (n,), minval=-0.2, maxval=1.2),
        alpha_bar_prev=jax.random.uniform(k[4], (n,), minval=0.2, maxval=0.9),
        f_int=jax.random.normal(k[5], (n, 3)) * 25.0,
        d_stab=jax.random.uniform(k[6], (n,), minval=-0.02, maxval=0.15),
    )


_tick = jax.jit(jax.vmap(lambda u_h, u_r, g, e, a, f, d: au.shared_command(P, u_h, u_r, jnp.zeros(3), g, e, a, f, d)))


def test_properties_over_random_inputs():
    x = _random_ticks()
    u, alpha_bar, diag = _tick(x["u_h"], x["u_r"], x["gamma"], x["eta"], x["alpha_bar_prev"], x["f_int"], x["d_stab"])
    alpha, crit = np.asarray(diag["alpha"]), np.asarray(diag["critical"])
    assert (alpha >= 0.20 - 1e-6).all() and (alpha <= 0.90 + 1e-6).all()
    # the filtered authority stays inside the bounds when it starts inside them
    assert (np.asarray(alpha_bar) >= 0.20 - 1e-6).all() and (np.asarray(alpha_bar) <= 0.90 + 1e-6).all()
    # every critical state gets the safe command (zero here); the others the blend
    assert crit.any() and (~crit).any()
    np.testing.assert_array_equal(np.asarray(u)[crit], 0.0)
    blend = np.asarray(au.blend(diag["alpha_eff"][:, None], x["u_h"], x["u_r"]))
    np.testing.assert_allclose(np.asarray(u)[~crit], blend[~crit], atol=1e-6)
    # effective authority never exceeds the filtered one (disagreement only takes authority away)
    assert (np.asarray(diag["alpha_eff"]) <= np.asarray(alpha_bar) + 1e-6).all()


def test_blend_limits_and_non_finite_inputs_give_the_safe_command():
    u_h, u_r = jnp.array([0.5, -0.1, 0.3]), jnp.array([0.1, 0.2, -0.2])
    np.testing.assert_allclose(au.blend(1.0, u_h, u_r), u_h)
    np.testing.assert_allclose(au.blend(0.0, u_h, u_r), u_r)
    safe = jnp.array([0.0, 0.0, 0.0])
    for bad in (dict(eta=jnp.nan), dict(d_stab=jnp.inf), dict(f_int=jnp.array([jnp.nan, 0.0, 0.0])),
                dict(u_h=jnp.array([jnp.nan, 0.0, 0.0]))):
        args = dict(u_h=u_h, u_r=u_r, u_safe=safe, gamma=0.9, eta=0.1, alpha_bar_prev=0.5,
                    f_int=jnp.array([5.0, 0, 0]), d_stab=0.1)
        args.update(bad)
        u, alpha_bar, diag = au.shared_command(P, **args)
        assert bool(diag["critical"]) and np.all(np.asarray(u) == 0.0) and np.isfinite(float(alpha_bar))


def test_gradients_wrt_weights_and_gains_are_finite():
    x = _random_ticks(256, seed=1)

    def objective(p):
        def one(u_h, u_r, g, f, d):
            m = au.risk_descriptor(0.05, 0.1, 0.8, 0.4, d)
            eta = au.locomotion_risk(p, au.risk_cues(p, m, f))
            u, _, _ = au.shared_command(p, u_h, u_r, jnp.zeros(3), g, eta, 0.5, f, d)
            return jnp.sum(u**2)

        return jnp.mean(jax.vmap(one)(x["u_h"], x["u_r"], jnp.clip(x["gamma"], 0, 1), x["f_int"],
                                      jnp.abs(x["d_stab"]) + 0.03))

    g = jax.grad(objective)(P)
    for name in ("risk_weights", "beta", "lambda_delta", "alpha_min", "alpha_max"):
        leaf = np.asarray(getattr(g, name))
        assert np.all(np.isfinite(leaf)) and np.abs(leaf).sum() > 0, name
    with pytest.raises(ValueError, match="unknown fields"):
        au.authority_params(lambda_h=1.0)


def test_human_command_phi_by_hand():
    hp = au.human_command_params()
    at_nom = jnp.array([-0.65, 0.0, 0.0, 0.0, 0.0])
    onehot = jnp.eye(5)
    # a certain class moves at v_d along its direction, turning at w_d
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.1, onehot[0], at_nom), [0.5, 0.0, 0.1], atol=1e-6)
    np.testing.assert_allclose(au.human_command(hp, 0.2, 0.0, onehot[2], at_nom), [0.0, 0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(au.human_command(hp, 0.2, 0.0, onehot[3], at_nom), [0.0, -0.2, 0.0], atol=1e-6)
    # a posterior split between forward and backward cancels: no planar motion
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.0, jnp.array([0.5, 0.5, 0, 0, 0]), at_nom)[:2], 0.0,
                               atol=1e-6)
    # 60/40 forward/leftward: (0.6, 0.4) x 0.5
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.0, jnp.array([0.6, 0, 0.4, 0, 0]), at_nom),
                               [0.3, 0.2, 0.0], atol=1e-6)
    # a person 0.2 m further behind than nominal slows the robot by k_r * 0.2 = 0.1 m/s
    behind = at_nom.at[0].set(-0.85)
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.0, onehot[0], behind), [0.4, 0.0, 0.0], atol=1e-6)
    # the feasible box
    np.testing.assert_allclose(au.human_command(hp, 2.0, -3.0, onehot[2], at_nom), [0.0, 0.3, -0.8], atol=1e-6)


def test_human_command_without_the_shrink_by_hand():
    """Phi with shrink 0: the posterior-weighted direction normalised (v_d at full speed whatever the
    split), scaled by |d| / DIRECTION_FLOOR only below the floor; the NumPy runtime's Phi agrees."""
    from uasc_jax.deploy import runtime as rt

    hp = au.human_command_params(shrink=0.0)
    at_nom = jnp.array([-0.65, 0.0, 0.0, 0.0, 0.0])
    # 60/40 forward/leftward: the unit vector of (0.6, 0.4) x 0.5 m/s (with the shrink: (0.3, 0.2))
    want = 0.5 * np.array([0.6, 0.4]) / np.hypot(0.6, 0.4)
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.0, jnp.array([0.6, 0, 0.4, 0, 0]), at_nom)[:2], want,
                               atol=1e-6)
    # 95/5 forward/backward: |d| = 0.9 -> 0.5 m/s forward (with the shrink 0.45)
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.0, jnp.array([0.95, 0.05, 0, 0, 0]), at_nom)[:2],
                               [0.5, 0.0], atol=1e-6)
    # 52/48: |d| = 0.04 < the floor 0.1 -> 0.4 of the speed
    np.testing.assert_allclose(au.human_command(hp, 0.5, 0.0, jnp.array([0.52, 0.48, 0, 0, 0]), at_nom)[:2],
                               [0.2, 0.0], atol=1e-5)
    # the default keeps the shrink
    assert float(au.human_command_params().shrink) == 1.0
    man = {"limits": [float(x) for x in hp.limits], "r_nom": [-0.65, 0.0], "k_r": [0.5, 0.0], "shrink": 0.0,
           "directions": [list(d) for d in au.MANEUVER_DIRECTIONS], "direction_floor": au.DIRECTION_FLOOR}
    mu = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(0), (64, 5)) * 2.0)
    x_r = at_nom + 0.2 * jax.random.normal(jax.random.PRNGKey(1), (64, 5))
    for sh_ in (0.0, 1.0):
        hpp = au.human_command_params(shrink=sh_)
        for i in range(64):
            j = np.asarray(au.human_command(hpp, 0.4, 0.1, mu[i], x_r[i]))
            n = rt.human_command(dict(man, shrink=sh_), 0.4, 0.1, [float(x) for x in mu[i]], [float(x) for x in x_r[i]])
            np.testing.assert_allclose(n, j, atol=1e-5)


def _safe_inputs(n_cells=11, **kw):
    from uasc_jax.control.robot_safe import SafeInputs

    offs = (jnp.arange(n_cells) - n_cells // 2) * 0.1
    gx, gy = jnp.meshgrid(offs + 0.25, offs, indexing="ij")
    base = dict(x_r=jnp.array([-0.65, 0.0, 0.0, 0.0, 0.0]), f_int=jnp.zeros(2), v_robot=jnp.array([0.5, 0.0, 0.0]),
                cells=jnp.stack([gx, gy], -1), occupancy=jnp.zeros((n_cells, n_cells)),
                rho=jnp.ones((n_cells, n_cells)), slope=jnp.zeros((n_cells, n_cells)), d_stab=jnp.asarray(0.1),
                u_prev=jnp.zeros(3), u_h=jnp.zeros(3))
    base.update(kw)
    return SafeInputs(**base)


def test_robot_safe_alternative_readings_by_hand():
    """prog_to_uh 1: J_prog alone is minimised by u_h*; yaw_opt 1: the yaw rate moves to k_psi Delta psi
    (planar: it stays at the last command's), and an obstacle ahead-left turns u_r* right (the reached
    point follows the yaw arc), where the planar command cannot turn; the NumPy runtime agrees with
    prog_to_uh 1 on random inputs."""
    from uasc_jax.control import robot_safe as rs
    from uasc_jax.deploy import runtime as rt

    u_h = jnp.array([0.2, -0.1, 0.3])
    to_uh = rs.robot_safe_params(weights=jnp.array([1.0, 0, 0, 0, 0]), iterations=30, prog_to_uh=1.0, yaw_opt=1.0)
    u, _ = rs.robot_safe_command(to_uh, _safe_inputs(u_h=u_h))
    np.testing.assert_allclose(u, u_h, atol=1e-4)
    yaw = rs.robot_safe_params(weights=jnp.array([1.0, 0, 0, 0, 0]), iterations=30, yaw_opt=1.0, k_psi=1.5)
    inp = _safe_inputs(x_r=jnp.array([-0.65, 0.0, 0.0, 0.0, 0.2]))
    np.testing.assert_allclose(rs.robot_safe_command(yaw, inp)[0], [0.5, 0.0, 0.3], atol=1e-4)
    planar = rs.robot_safe_params(weights=jnp.array([1.0, 0, 0, 0, 0]), iterations=30)
    assert float(rs.robot_safe_command(planar, inp.replace(u_prev=jnp.array([0.0, 0.0, 0.25])))[0][2]) == 0.25
    # the obstacle ahead-left of where 0.5 m/s reaches in 0.5 s (0.25, 0): the yaw-aware command turns right
    occ = jnp.zeros((11, 11)).at[5, 6].set(1.0)  # the cell (0.25, 0.1)
    up = jnp.array([0.5, 0.0, 0.0])
    w = jnp.array([0.5, 2.0, 0.0, 0.0, 1.0])
    u_y, _ = rs.robot_safe_command(rs.robot_safe_params(weights=w, yaw_opt=1.0, k_psi=0.0),
                                   _safe_inputs(occupancy=occ, u_prev=up))
    u_p, _ = rs.robot_safe_command(rs.robot_safe_params(weights=w), _safe_inputs(occupancy=occ, u_prev=up))
    assert float(u_y[2]) < -0.02 and float(u_p[2]) == 0.0
    # rotating the reach by a zero yaw rate is the identity (the default reading's numbers)
    p0 = rs.robot_safe_params()
    np.testing.assert_array_equal(np.asarray(rs.reach_point(p0, up.at[2].set(0.7))), [0.25, 0.0])
    # the runtime's hand-derived solver with J_prog aimed at u_h*
    p = rs.robot_safe_params(prog_to_uh=1.0)
    c = rt.robot_safe_constants({f: np.asarray(getattr(p, f)) for f in
                                 ("weights", "limits", "r_nom", "k_r", "horizon_s", "kernel_m", "margin_target",
                                  "k_arm", "f_scale", "slope_max", "w_u", "step", "radius", "prog_to_uh")}
                                | {"iterations": p.iterations})
    k = jax.random.split(jax.random.PRNGKey(7), 4)
    for i in range(16):
        kk = jax.random.split(k[i % 4], 3)
        inp = _safe_inputs(occupancy=(jax.random.uniform(kk[0], (11, 11)) < 0.15).astype(jnp.float32),
                           u_h=jax.random.uniform(kk[1], (3,), minval=-0.5, maxval=0.5),
                           f_int=10.0 * jax.random.normal(kk[2], (2,)))
        j = np.asarray(rs.robot_safe_command(p, inp)[0])
        n = rt.robot_safe_command(c, {f: np.asarray(getattr(inp, f)) for f in
                                      ("x_r", "f_int", "v_robot", "cells", "occupancy", "rho", "slope", "d_stab",
                                       "u_prev", "u_h")})
        np.testing.assert_allclose(n, j, atol=2e-5)


def test_robot_safe_command_by_hand_and_its_terms():
    from uasc_jax.control import robot_safe as rs

    # J_prog alone: the minimiser is the person's velocity plus the distance correction, 0.5 + 0.5 * (-0.75 + 0.65)
    only_prog = rs.robot_safe_params(weights=jnp.array([1.0, 0, 0, 0, 0]), iterations=30)
    inp = _safe_inputs(x_r=jnp.array([-0.75, 0.0, 0.0, 0.0, 0.0]))
    u, _ = rs.robot_safe_command(only_prog, inp)
    np.testing.assert_allclose(u, [0.45, 0.0, 0.0], atol=1e-4)
    # J_force alone: follow a 17 N push until the predicted force vanishes, v_robot + f / (k_arm h)
    # = 0.5 + 17 / (170 * 0.5); the same pull sideways is yielded to
    only_force = rs.robot_safe_params(weights=jnp.array([0, 0, 1.0, 0, 0]), iterations=30)
    u, _ = rs.robot_safe_command(only_force, _safe_inputs(f_int=jnp.array([17.0, -8.5])))
    np.testing.assert_allclose(u[:2], [0.7, -0.1], atol=1e-3)
    # an obstacle where the command leads slows the robot; so does a small support margin
    p = rs.robot_safe_params(iterations=20)
    free, _ = rs.robot_safe_command(p, inp)
    occ = jnp.zeros((11, 11)).at[5, 5].set(1.0)  # cell at (0.25, 0): reached in 0.5 s at 0.5 m/s
    blocked, _ = rs.robot_safe_command(p, _safe_inputs(x_r=inp.x_r, occupancy=occ))
    assert float(blocked[0]) < float(free[0]) - 0.05
    thin, _ = rs.robot_safe_command(p, _safe_inputs(x_r=inp.x_r, d_stab=jnp.asarray(0.01)))
    assert float(thin[0]) < float(free[0]) - 0.05
    with pytest.raises(ValueError, match="unknown fields"):
        rs.robot_safe_params(w_q=1.0)


def test_robot_safe_solver_never_worse_than_its_start_and_inside_the_box():
    from uasc_jax.control import robot_safe as rs

    p = rs.robot_safe_params()
    k = jax.random.split(jax.random.PRNGKey(3), 6)
    n = 512
    x_r = jax.random.normal(k[0], (n, 5)) * jnp.array([0.3, 0.3, 0.5, 0.5, 0.3]) + jnp.array([-0.65, 0, 0, 0, 0])
    v_robot = jax.random.uniform(k[1], (n, 3), minval=-1.0, maxval=1.0)
    occ = (jax.random.uniform(k[2], (n, 11, 11)) < 0.1).astype(jnp.float32)
    rho = jax.random.uniform(k[3], (n, 11, 11))
    u_prev = jax.random.uniform(k[4], (n, 3), minval=-1.5, maxval=1.5)  # partly outside the box
    d_stab = jax.random.uniform(k[5], (n,), minval=0.0, maxval=0.12)
    f_int = 20.0 * jax.random.normal(jax.random.PRNGKey(4), (n, 2))
    base = _safe_inputs()

    def one(x, v, o, r, up, d, f):
        inp = base.replace(x_r=x, v_robot=v, occupancy=o, rho=r, u_prev=up, d_stab=d, f_int=f)
        u, j = rs.robot_safe_command(p, inp)
        j0 = rs.cost(p, inp, jnp.clip(up, -p.limits, p.limits))
        return u, j, j0

    u, j, j0 = jax.jit(jax.vmap(one))(x_r, v_robot, occ, rho, u_prev, d_stab, f_int)
    assert np.all(np.abs(np.asarray(u)) <= np.asarray(p.limits) + 1e-6)
    assert np.all(np.asarray(j) <= np.asarray(j0) + 1e-5)
    assert np.mean(np.asarray(j) < np.asarray(j0) - 1e-4) > 0.9  # and it does improve
    # differentiable in the weights of eq. (19) (the tuning issue builds on it)
    g = jax.grad(lambda w: jnp.sum(rs.robot_safe_command(p.replace(weights=w), base)[0]))(p.weights)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).sum() > 0
