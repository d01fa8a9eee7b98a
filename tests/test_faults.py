"""Faults (`uasc_jax.envs.faults`): each kind injected as documented (size, onset, duration) and seen by
the controller's monitor (`uasc_jax.control.monitor`); the fault analysis of `eval/faults.py` by hand;
and (one compiled closed loop) faults in the rollout with a controller that stays safe through them."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasc_jax.config import ConfigError
from uasc_jax.control import monitor as mo
from uasc_jax.envs import faults as ft
from uasc_jax.envs.sensors import OBS_DIM
from uasc_jax.envs.terrain import TerrainMap

ONSET, DUR = 2.0, 1.0


def _fault(kind, size=0.0, angle=0.0, channel=0, joint=3, center=(0.4, 0.0)):
    fs = ft.draw(jax.random.PRNGKey(1), ft.K[kind])
    return fs.replace(onset=jnp.asarray(ONSET), duration=jnp.asarray(DUR), size=jnp.asarray(size),
                      angle=jnp.asarray(angle), channel=jnp.asarray(channel, jnp.int32),
                      joint=jnp.asarray(joint, jnp.int32), center=jnp.asarray(center))


def _times():
    return (ONSET - 0.01, ONSET, ONSET + DUR - 0.01, ONSET + DUR)  # before, onset, last instant on, ended


def test_draw_respects_the_spec_and_is_per_key():
    spec = ft.FaultSpec()
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    fs = jax.vmap(lambda k: ft.draw(k, ft.K["stumble"], spec))(keys)
    assert np.all((fs.onset >= 3.0) & (fs.onset <= 9.0))
    assert np.all((fs.duration >= 0.2) & (fs.duration <= 0.5)) and np.all((fs.size >= 60) & (fs.size <= 100))
    assert np.all((fs.joint >= 0) & (fs.joint < 12)) and np.all((fs.channel >= 0) & (fs.channel < 3))
    assert len(np.unique(np.asarray(fs.onset))) == 64
    let_go = ft.draw(keys[0], ft.K["let_go"], spec)
    assert float(let_go.duration) >= ft.FOREVER_S  # letting go lasts to the trial's end
    with pytest.raises(ConfigError, match="unknown kinds"):
        ft.FaultSpec(size={"ft_wobble": (1.0, 2.0)})
    with pytest.raises(ConfigError, match="fault kind"):
        ft.kind_ids(["none", "ft_wobble"])


def test_ft_faults_injected_as_documented():
    ft_true, fd_true = jnp.arange(6.0) + 1.0, jnp.full(6, 0.5)
    for t in _times():
        on = ONSET <= t < ONSET + DUR
        fs = _fault("ft_hold").replace(held_ft=jnp.full(6, 7.0))
        f, fd = ft.ft_reading(fs, t, ft_true, fd_true)
        np.testing.assert_array_equal(f, 7.0 if on else ft_true)
        f, _ = ft.ft_reading(_fault("ft_zero"), t, ft_true, fd_true)
        np.testing.assert_array_equal(f, 0.0 if on else ft_true)
        f, _ = ft.ft_reading(_fault("ft_saturate", angle=1.0, channel=1), t, ft_true, fd_true)
        assert float(f[1]) == (ft.FT_RANGE_N if on else 2.0) and float(f[0]) == 1.0
        f, _ = ft.ft_reading(_fault("ft_bias", size=20.0, angle=np.pi / 2), t, ft_true, fd_true)
        np.testing.assert_allclose(f[:2], [1.0, 2.0 + (20.0 if on else 0.0)], atol=1e-5)
        f, fd = ft.ft_reading(_fault("ft_drift", size=4.0), t, ft_true, fd_true)
        np.testing.assert_allclose(f[0], 1.0 + (4.0 * (t - ONSET) if on else 0.0), atol=1e-5)
        np.testing.assert_allclose(fd[0], 0.5 + (4.0 if on else 0.0), atol=1e-6)


def test_person_tracker_imu_and_intent_faults_injected_as_documented():
    x_r = jnp.asarray([0.5, 0.1, 0.0, 0.0, 0.2])
    obs = jnp.arange(float(OBS_DIM))
    for t in _times():
        on = ONSET <= t < ONSET + DUR
        fs = _fault("tracker_stale").replace(held_xr=jnp.full(5, 9.0))
        np.testing.assert_array_equal(ft.xr_reading(fs, t, x_r), 9.0 if on else x_r)
        j = ft.xr_reading(_fault("tracker_jump", size=0.5, angle=np.pi / 2), t, x_r)
        np.testing.assert_allclose(j[:2], [0.5, 0.1 + (0.5 if on else 0.0)], atol=1e-6)
        fs = _fault("imu_freeze").replace(held_obs=jnp.full(OBS_DIM, -1.0))
        o = ft.obs_reading(fs, t, obs, obs[0:6], obs[3:9], obs[6:11])
        np.testing.assert_array_equal(o[11:17], -1.0 if on else obs[11:17])
        np.testing.assert_array_equal(o[17:], obs[17:])
        o = ft.obs_reading(_fault("imu_bias", size=3.0), t, obs, obs[0:6], obs[3:9], obs[6:11])
        np.testing.assert_allclose(o[14:16] - obs[14:16], [3.0, 0.0] if on else [0.0, 0.0], atol=1e-5)
        np.testing.assert_allclose(o[13] - obs[13], 0.6 if on else 0.0, atol=1e-5)
        fs = _fault("intent_stale").replace(held_obs=jnp.full(OBS_DIM, 4.0))
        np.testing.assert_array_equal(ft.obs_reading(fs, t, obs, obs[0:6], obs[3:9], obs[6:11]), 4.0 if on else obs)
    # the hold captures the last reading before the onset and keeps it
    fs = _fault("ft_hold")
    fs = ft.hold(fs, ONSET - 0.01, jnp.full(6, 3.0), x_r)
    fs = ft.hold(fs, ONSET, jnp.full(6, 5.0), x_r)
    np.testing.assert_array_equal(fs.held_ft, 3.0)


def _map(c=4):
    xy = jnp.stack(jnp.meshgrid(jnp.linspace(0, 0.75, c), jnp.linspace(-0.3, 0.3, c), indexing="ij"), -1)
    z = jnp.zeros((c, c))
    return TerrainMap(h=z + 0.01, s=z, rho=z + 1.0, o=z, xy=xy, mu=z + 0.8)


def test_map_actuator_and_person_faults_injected_as_documented():
    new, old = _map(), dataclasses.replace(_map(), h=jnp.full((4, 4), 0.05))
    for t in _times():
        on = ONSET <= t < ONSET + DUR
        m = ft.map_reading(_fault("map_stale"), t, new, old, jnp.zeros(2), 0.0)
        np.testing.assert_array_equal(m.h, old.h if on else new.h)
        m = ft.map_reading(_fault("map_holes", size=0.2, center=(0.5, 0.0)), t, new, old, jnp.zeros(2), 0.0)
        inside = np.linalg.norm(np.asarray(new.xy) - [0.5, 0.0], axis=-1) < 0.2
        assert inside.any() and np.array_equal(np.isnan(np.asarray(m.rho)), inside & on)
        sc = ft.torque_scale(_fault("motor_weak", size=0.3, joint=5), t)
        np.testing.assert_allclose(sc, np.where(np.arange(12) == 5, 0.3 if on else 1.0, 1.0), atol=1e-6)
        sc = ft.torque_scale(_fault("motor_dead", joint=2), t)
        np.testing.assert_array_equal(sc, np.where(np.arange(12) == 2, 0.0 if on else 1.0, 1.0))
        w = jnp.asarray([10.0, 0, 0, 0, 0, 1.0])
        np.testing.assert_array_equal(ft.handle_wrench(_fault("let_go").replace(duration=jnp.asarray(1e6)), t, w,
                                                       jnp.ones(2)), 0.0 if t >= ONSET else w)
        st = ft.handle_wrench(_fault("stumble", size=80.0), t, w, jnp.asarray([3.0, 4.0]))
        np.testing.assert_allclose(st[:2], [10.0 + (48.0 if on else 0.0), 64.0 if on else 0.0], atol=1e-4)
        np.testing.assert_allclose(ft.push_force(_fault("push", size=50.0, angle=np.pi), t)[:2],
                                   [-50.0 if on else 0.0, 0.0], atol=1e-4)


def _noisy_ft(rng, n):
    """A filtered-looking F/T stream: a slow pull with noise (never bit-identical)."""
    t = np.arange(n) / 100.0
    return np.stack([10 + 5 * np.sin(t), 2 * np.cos(t), 0.5 * np.sin(3 * t)] + [0.01 * np.ones(n)] * 3, -1) \
        + 0.05 * rng.normal(size=(n, 6))


def test_monitor_sees_each_sensor_fault_and_not_healthy_readings():
    rng = np.random.default_rng(0)
    mp = mo.monitor_params()
    ft_sample, tick = jax.jit(mo.ft_sample), jax.jit(mo.tick)

    def ft_flags(stream):
        ms = mo.init_state(OBS_DIM, (4, 4))
        for x in stream:
            ms = ft_sample(mp, ms, jnp.asarray(x, jnp.float32))
        return set(mo.flag_names(ms.flags))

    healthy = _noisy_ft(rng, 300)
    assert ft_flags(healthy) == set()
    held = healthy.copy()
    held[150:] = held[149]
    assert ft_flags(held) == {"ft_frozen"}
    rail = healthy.copy()
    rail[150:, 1] = ft.FT_RANGE_N
    assert "ft_rail" in ft_flags(rail)
    bias = healthy.copy()
    bias[150:, 0] += 15.0  # the smallest drawn bias step
    assert "ft_jump" in ft_flags(bias)
    # a 100 N step of the true force through the sensor's 8 Hz filter is no jump
    from uasc_jax.envs.sensors import lowpass_signal

    step = np.asarray(lowpass_signal(jnp.asarray(np.r_[np.zeros(100), np.full(200, 100.0)])[:, None], 8.0, 100.0))
    assert ft_flags(np.concatenate([step, np.zeros((300, 5))], 1) + 0.05 * rng.normal(size=(300, 6))) == set()

    def tick_flags(obs_seq, xr_seq, maps):
        ms = mo.init_state(OBS_DIM, (4, 4))
        for o, x, m in zip(obs_seq, xr_seq, maps):
            ms = tick(mp, ms, jnp.asarray(o, jnp.float32), jnp.asarray(x, jnp.float32), jnp.asarray(m, jnp.float32))
        return set(mo.flag_names(ms.flags)), int(ms.mode)

    n = 60
    obs = rng.normal(size=(n, OBS_DIM)) * 0.1
    obs[:, 0] += 8.0  # someone holds the handle
    xr = rng.normal(size=(n, 5)) * 0.01
    maps = rng.normal(size=(n, 4, 4)) * 0.01
    assert tick_flags(obs, xr, maps) == (set(), 0)
    o2 = obs.copy()
    o2[30:, 11:17] = o2[29, 11:17]
    assert tick_flags(o2, xr, maps) == ({"imu_frozen"}, 1)  # robot-only authority
    o2 = obs.copy()
    o2[30:, 14] += 2.5
    assert tick_flags(o2, xr, maps)[0] == {"imu_jump"}
    o2 = obs.copy()
    o2[30:] = o2[29]
    assert tick_flags(o2, xr, maps)[0] >= {"obs_frozen", "imu_frozen"}
    x2 = xr.copy()
    x2[30:] = x2[29]
    assert tick_flags(obs, x2, maps) == ({"xr_frozen"}, 2)  # stop
    x2 = xr.copy()
    x2[30:, 1] += 0.3
    assert tick_flags(obs, x2, maps)[0] == {"xr_jump"}
    m2 = maps.copy()
    m2[30:] = m2[29]
    assert tick_flags(obs, xr, m2)[0] == {"map_stale"}
    m2 = maps.copy()
    m2[40, 1, 1] = np.nan
    assert tick_flags(obs, xr, m2)[0] == {"map_invalid"}
    o2 = obs.copy()
    o2[30:, 0:2] = 0.2 * rng.normal(size=(n - 30, 2)) * 0.1  # let go: the F/T reads noise only
    assert tick_flags(o2, xr, maps)[0] == {"hands_off"}
    o2 = obs.copy()
    o2[40, 3] = np.nan
    assert tick_flags(o2, xr, maps)[0] == {"nonfinite"}


def test_stop_ramp_and_map_sanitizing_by_hand():
    mp = mo.monitor_params(stop_decel=1.0)
    u = jnp.asarray([0.5, -0.03, 0.2])
    np.testing.assert_allclose(mo.stop_command(mp, u, 0.02), [0.48, -0.01, 0.18], atol=1e-6)
    for _ in range(40):
        u = mo.stop_command(mp, u, 0.02)
    np.testing.assert_array_equal(u, 0.0)
    m = _map()
    hole = dataclasses.replace(m, rho=m.rho.at[1, 2].set(jnp.nan), h=m.h.at[0, 0].set(jnp.inf))
    s = mo.sanitize_map(hole)
    assert float(s.rho[1, 2]) == 0.0 and float(s.o[1, 2]) == 1.0 and float(s.mu[1, 2]) == 0.0
    assert float(s.h[0, 0]) == 0.0 and float(s.s[0, 0]) == 0.5
    np.testing.assert_array_equal(mo.sanitize_map(m).rho, m.rho)


def test_fault_analysis_by_hand():
    from eval.faults import kind_plan, summarise, trial_fault_metrics

    assert list(kind_plan(5, ["a", "b"], 1)) == ["a", "b", "none", "a", "b"]
    T, hz = 100, 50  # 2 s
    t = (np.arange(T) + 1) / hz
    u = np.full((3, T, 3), 0.3)
    flags = np.zeros((3, T, len(mo.FLAGS)), bool)
    mode = np.zeros((3, T), int)
    # trial 0: fault at 0.5 s, flagged at 0.6 s, stop mode, u reaches 0 at 1.0 s
    flags[0, t >= 0.6, 1] = True
    mode[0, t >= 0.6] = 2
    u[0, t >= 1.0] = 0.0
    # trial 1: fault-free with a false alarm at 1.5 s; trial 2: faulted, never flagged, a NaN command
    flags[1, t >= 1.5, 3] = True
    u[2, 10, 0] = np.nan
    u[2, 11, 2] = 9.0
    per = trial_fault_metrics(u, flags, mode, np.array([0.5, 0.0, 0.5]), np.array([1.0, 0.0, 1.0]),
                              ["ft_hold", "none", "ft_bias"], [False, False, True], [False] * 3, np.full(3, 2.0))
    np.testing.assert_allclose(per["detect_s"][0], 0.1, atol=1e-9)
    np.testing.assert_allclose(per["safe_s"][0], 0.5, atol=1e-9)
    assert list(per["detected"]) == [True, False, False] and list(per["false_alarm"]) == [False, True, False]
    assert list(per["nonfinite"]) == [0, 0, 1] and list(per["out_of_limit"]) == [0, 0, 1]
    per["kind"] = np.array(["ft_hold", "none", "ft_bias"])
    s = summarise(per, ["ft_hold", "ft_bias", "none"])
    assert s["trials_faulted"] == 2 and s["trials_fault_free"] == 1 and s["false_alarm_pct"] == 100.0
    assert list(per["started"]) == [True, False, True]
    assert s["falls_faulted_pct"] == 50.0 and s["by_kind"]["ft_hold"]["detected_pct"] == 100.0
    assert s["by_kind"]["ft_bias"]["detected_pct"] == 0.0 and s["by_kind"]["ft_bias"]["detect_s_median"] is None
    # which flag fired first, and whether while the fault acted: trial 0's ft_frozen at 0.6 s (inside 0.5-1.0 s),
    # trial 1's false alarm ft_jump; a flag only after a fault's end (inside the 1 s grace) is detected, not during
    assert list(per["detect_flag"]) == [1, -1, -1] and list(per["false_alarm_flag"]) == [-1, 3, -1]
    assert list(per["detected_during"]) == [True, False, False]
    assert s["false_alarm_flags"] == {"ft_jump": 1} and s["by_kind"]["ft_hold"]["detected_by"] == {"ft_frozen": 1}
    assert s["by_kind"]["ft_hold"]["detected_during_pct"] == 100.0 and s["by_kind"]["ft_bias"]["detected_by"] == {}
    late = flags[:1].copy()
    late[0] = False
    late[0, t >= 1.3, 3] = True
    p2 = trial_fault_metrics(u[:1], late, mode[:1], np.array([0.5]), np.array([1.0]), ["ft_drift"], [False], [False],
                             np.full(1, 2.0))
    assert bool(p2["detected"][0]) and not bool(p2["detected_during"][0]) and int(p2["detect_flag"][0]) == 3
    np.testing.assert_allclose(p2["detect_s"][0], 0.8, atol=1e-9)


SENSOR_RUN = ("ft_hold", "ft_zero", "ft_saturate", "ft_bias", "imu_freeze", "imu_bias", "tracker_stale",
              "tracker_jump", "map_holes", "map_stale", "intent_stale", "let_go", "ft_drift", "motor_dead", "stumble")


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    """`python -m eval.faults --quick` for Ours on every detectable kind, a dead motor and a stumble (one
    compiled closed loop with fault state: 15 faulted and 2 fault-free trials of 8 s)."""
    from eval import faults as ev

    out = tmp_path_factory.mktemp("faults")
    assert ev.main(["--out", str(out), "--quick", "--methods", "Ours", "--kinds", ",".join(SENSOR_RUN)]) == 0
    import json

    return out, json.loads((out / "faults.json").read_text())


def test_faults_in_the_loop_are_seen_and_the_commands_stay_safe(fault_run):
    """In the closed loop every injected sensor fault (and letting go) raises a monitor flag within 0.6 s of
    its onset (the drift within 3 s, while it acts), the fault-free trials raise none, and no command is non-finite or outside the limits, a
    map with NaN holes and a dead motor included."""
    out, res = fault_run
    ours = res["methods"]["Ours"]
    assert ours["nonfinite_commands"] == 0 and ours["out_of_limit_commands"] == 0
    assert ours["trials_fault_free"] == 2 and ours["false_alarm_pct"] == 0.0
    assert ours["false_alarm_before_onset_pct"] == 0.0
    for k in SENSOR_RUN[:12]:
        b = ours["by_kind"][k]
        assert b["trials"] == 1 and b["detected_pct"] == 100.0, (k, b)
        assert b["detect_s_median"] <= 0.6, (k, b)  # hands off: 25 ticks; the others a few
        assert b["safe_s_median"] is not None and b["safe_s_median"] <= 1.5, (k, b)  # stop ramp from <= 0.8 m/s
    # the drift (3-8 N/s) has no jump: the F/T against the robot's dynamics sees it while it acts, within 3 s
    b = ours["by_kind"]["ft_drift"]
    assert b["detected_pct"] == 100.0 and b["detected_during_pct"] == 100.0, b
    assert b["detected_by"] == {"ft_dynamics": 1} and b["detect_s_median"] <= 3.0, b
    # a channel railed at the range: the locomotion layer gets no phantom 200 N (shared.loco_view), no fall
    assert ours["by_kind"]["ft_saturate"]["falls_pct"] == 0.0
    assert (out / "faults.md").read_text().startswith("# Faults in the loop")
    # per_trial.npz holds the trials faults.json summarises: the drift trial's detection time and first flag
    pt = np.load(out / "per_trial.npz")
    kind = pt["Ours/kind"]
    assert len(kind) == ours["trials_faulted"] + ours["trials_fault_free"] and (kind == "none").sum() == 2
    i = int(np.flatnonzero(kind == "ft_drift")[0])
    assert pt["Ours/detect_s"][i] == pytest.approx(b["detect_s_median"])
    assert mo.FLAGS[int(pt["Ours/detect_flag"][i])] == "ft_dynamics"
    assert pt["onset_s"][i] < pt["end_s"][i] and set(pt["scenario"]) == {"forward"}
    with pytest.raises(ConfigError, match="fault kind"):
        from eval import faults as ev

        ev.main(["--out", str(out), "--kinds", "ft_wobble"])


def test_numpy_runtime_monitor_matches_jax_step_by_step():
    """The deployment runtime's Monitor (NumPy) raises the same flags and mode as control.monitor at every
    F/T sample and tick of streams that hold each fault signature (frozen, rail, jump, stale, NaN map cell,
    hands off) and of healthy ones."""
    from uasc_jax.deploy.runtime import Monitor

    mp = mo.monitor_params()
    params = dict({k: float(getattr(mp, k)) for k in mp.__dataclass_fields__}, sensor_dt=0.01,
                  clearance_index=mo.CLEARANCE, clearance_scale_m=1.0)
    ft_sample, tick = jax.jit(lambda mp, ms, f, fd: mo.ft_sample(mp, ms, f, fd, 0.01)), jax.jit(mo.tick)
    rng = np.random.default_rng(1)
    n = 80
    ft_stream = _noisy_ft(rng, 2 * n)
    # the dynamics' handle force: the F/T's less its noise (and with the F/T's step at sample 100 below); the
    # F/T drifts by 2 N + 7 N/s, so its 1 s EMA crosses 6 N about 1 s after the short EMA passed 3 N: a drift
    dyn_stream = ft_stream[:, :3] + rng.normal(size=(2 * n, 3)).astype(np.float32) * 0.3
    dyn_stream[100:, 0] += 20.0
    ft_stream[:, 1] += 2.0 + 7.0 * np.arange(2 * n, dtype=np.float32) / 100.0
    ft_stream[80:90] = ft_stream[79]
    ft_stream[100:, 0] += 20.0
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32) * 0.1
    obs[:, 0] += 8.0
    obs[25:, 0:2] *= 0.01  # hands off from tick 25
    obs[40:, 11:17] = obs[39, 11:17]
    obs[:, mo.CLEARANCE] = np.where(np.arange(n) < 60, 1.0, 0.2)  # no obstacle near, then one 0.2 m away
    xr = (rng.normal(size=(n, 5)) * 0.01).astype(np.float32)
    xr[50:, 1] += 0.3
    maps = (rng.normal(size=(n, 4, 4)) * 0.01).astype(np.float32)
    maps[30:45] = maps[29]
    maps[55, 2, 2] = np.nan
    ms = mo.init_state(OBS_DIM, (4, 4))
    nm = Monitor(params, mo.FLAGS, mo.ROBOT_ONLY_FLAGS)
    modes = []
    for k in range(n):
        for x, fd in zip(ft_stream[2 * k: 2 * k + 2], dyn_stream[2 * k: 2 * k + 2]):
            ms = ft_sample(mp, ms, jnp.asarray(x, jnp.float32), jnp.asarray(fd, jnp.float32))
            nm.ft_sample(x, fd)
            np.testing.assert_allclose(nm.dyn_ema, np.asarray(ms.dyn_ema), atol=1e-4)
            assert nm.dyn_contact == bool(ms.dyn_contact)
            assert list(np.asarray(ms.flags)) == list(nm.flags), (k, mo.flag_names(ms.flags), nm.raised())
        ok = bool(np.isfinite(maps[k]).all())
        ms = tick(mp, ms, jnp.asarray(obs[k]), jnp.asarray(xr[k]), jnp.asarray(maps[k]), jnp.asarray(ok))
        nm.tick(obs[k], xr[k], maps[k], ok)
        assert nm.near == bool(ms.near) == (k >= 60)
        assert list(np.asarray(ms.flags)) == list(nm.flags), (k, mo.flag_names(ms.flags), nm.raised())
        assert int(ms.mode) == nm.mode
        modes.append(nm.mode)
    assert set(nm.raised()) == {"ft_frozen", "ft_jump", "hands_off", "imu_frozen", "map_stale", "xr_jump",
                                "map_invalid", "ft_dynamics"} and modes[-1] == 2
    u = np.asarray([0.5, -0.2, 0.1], np.float32)
    np.testing.assert_allclose(nm.stop_command(u, 0.02), mo.stop_command(mp, jnp.asarray(u), 0.02), atol=1e-7)


def test_locomotion_gets_no_handle_wrench_once_the_ft_is_distrusted():
    from uasc_jax.control import shared as sh
    from uasc_jax.envs.guidance_env import SensorView

    v = SensorView(robot=None, ft=jnp.arange(6.0) + 1, ft_dot=jnp.ones(6), x_r=jnp.zeros(5), obs=jnp.zeros(OBS_DIM),
                   tmap=None)
    ms = mo.init_state(OBS_DIM, (4, 4))
    same = sh.loco_view(ms, v)
    np.testing.assert_array_equal(same.ft, v.ft)
    np.testing.assert_array_equal(same.ft_dot, v.ft_dot)
    for flag, zeroed in (("ft_rail", True), ("ft_frozen", True), ("ft_jump", True), ("imu_jump", False),
                         ("xr_frozen", False)):
        out = sh.loco_view(ms.replace(flags=ms.flags.at[mo.FLAGS.index(flag)].set(True)), v)
        np.testing.assert_array_equal(out.ft, 0.0 if zeroed else v.ft)


def test_dynamics_base_force_agrees_with_mujoco_c_and_recovers_the_applied_force():
    """`wbc.dynamics_base_force` (MJX) equals the same equation evaluated with MuJoCo C (mj_mulM, mj_jac)
    on a stepped standing Go2 under a known trunk force, and with the joints' friction loss zeroed the
    equation recovers that force exactly (the only unknowns then are the feet's contacts and the trunk's
    force, which the leg rows and base rows separate)."""
    import mujoco
    from mujoco import mjx

    from uasc_jax.config import EnvConfig
    from uasc_jax.constants import ids_from_model
    from uasc_jax.control import wbc
    from uasc_jax.envs.scene import compile_scene

    mm = compile_scene(EnvConfig().terrain, 0.002)
    ids = ids_from_model(mm)
    est = jax.jit(lambda m, d: wbc.dynamics_base_force(m, d, ids))

    def run(model, steps=400):
        d = mujoco.MjData(model)
        d.qpos[:] = ids.home_qpos
        mujoco.mj_forward(model, d)
        q0 = d.qpos[ids.qpos_joints].copy()
        force = np.array([20.0, -10.0, 0.0])
        for k in range(steps):
            d.ctrl[:] = 60.0 * (q0 - d.qpos[ids.qpos_joints]) - 2.0 * d.qvel[ids.qvel_joints]
            d.xfrc_applied[:] = 0.0
            d.xfrc_applied[ids.base_body, :3] = force * (1.0 + 0.5 * np.sin(0.03 * k))
            mujoco.mj_step(model, d)  # qacc, qM, the bias forces and the kinematics: of the pre-step state
        return d

    def c_estimate(model, d):
        Mq = np.zeros(model.nv)
        mujoco.mj_mulM(model, d, Mq, d.qacc)
        fric = -model.dof_frictionloss * np.tanh(d.qvel / wbc.FRICTION_VEL_RADS)
        r = Mq + d.qfrc_bias - d.qfrc_actuator - d.qfrc_passive - fric
        f = np.zeros(3)
        for i in range(4):
            p = d.site_xpos[ids.foot_sites[i]] - np.array([0.0, 0.0, ids.foot_radius])
            jp = np.zeros((3, model.nv))
            mujoco.mj_jac(model, d, jp, None, p, ids.foot_bodies[i])
            dofs = ids.qvel_joints.reshape(4, 3)[i]
            f += np.linalg.solve(jp[:, dofs] @ jp[:, dofs].T, jp[:, dofs] @ r[dofs])
        return r[:3] - f

    d = run(mm)
    mx = mjx.put_model(mm)
    got = np.asarray(est(mx, mjx.put_data(mm, d)))
    np.testing.assert_allclose(got, c_estimate(mm, d), atol=0.05)
    assert abs(got[0] - d.xfrc_applied[ids.base_body, 0]) < 5.0  # resting joints' friction: a few N at most
    mm.dof_frictionloss[:] = 0.0
    d0 = run(mm)
    np.testing.assert_allclose(c_estimate(mm, d0), d0.xfrc_applied[ids.base_body, :3], atol=0.2)
    np.testing.assert_allclose(np.asarray(est(mjx.put_model(mm), mjx.put_data(mm, d0))),
                               d0.xfrc_applied[ids.base_body, :3], atol=0.2)


def test_ft_dynamics_check_by_hand():
    """The F/T-against-dynamics check (monitor.dynamics_residual): a constant 10 N residual fills the 1 s EMA
    to 6 N after ceil(ln 0.4 / ln 0.99) = 92 samples at 100 Hz; with ft_dyn_ramp_s 0.5 and a 0.5 s warm-up the
    flag rises there, but with the default 1 s ramp that rise was abrupt (92 samples high < 100): with an
    obstacle near, an external contact, held while the residual stays high, no flag, until no obstacle is near
    (the next sample flags); with none near the same rise is flagged once the 1 s warm-up has passed (sample
    100: 10 (1 - 0.99^100) = 6.34 N). A 100 N push of 0.3 s (the dynamics see it, the F/T
    not) is clipped to 15 N a sample and peaks the EMA at 15 (1 - 0.99^30) = 3.89 N: no flag; a drift of 3 N/s
    (the slowest drawn) is flagged within 3 s; a non-finite F/T sample leaves the EMA as it was."""
    step = jax.jit(lambda mp, ms, f, fd: mo.ft_sample(mp, ms, f, fd, 0.01))

    def first_flag(mp, res, n, near=False, ms=None):
        ms = mo.init_state(OBS_DIM, (4, 4)).replace(near=jnp.asarray(near)) if ms is None else ms
        for k in range(n):
            ms = step(mp, ms, jnp.zeros(6).at[0].set(res(k)), jnp.zeros(3))
            if bool(ms.flags[mo.F["ft_dynamics"]]):
                return k + 1, ms
        return None, ms

    assert first_flag(mo.monitor_params(ft_dyn_warmup_s=0.5, ft_dyn_ramp_s=0.5), lambda k: 10.0, 200)[0] == 92
    held, ms = first_flag(mo.monitor_params(ft_dyn_warmup_s=0.5), lambda k: 10.0, 300, near=True)
    assert held is None and bool(ms.dyn_contact) and float(jnp.linalg.norm(ms.dyn_ema)) > 9.0
    gone, ms = first_flag(mo.monitor_params(ft_dyn_warmup_s=0.5), lambda k: 10.0, 5, ms=ms.replace(near=jnp.asarray(False)))
    assert gone == 1 and not bool(ms.dyn_contact)
    assert first_flag(mo.monitor_params(), lambda k: 10.0, 300)[0] in (100, 101)  # float32 n dt against 1 s
    none, ms = first_flag(mo.monitor_params(), lambda k: -100.0 if 150 <= k < 180 else 0.0, 180)
    assert none is None
    np.testing.assert_allclose(float(jnp.linalg.norm(ms.dyn_ema)), 15.0 * (1 - 0.99**30), rtol=1e-4)
    k_drift, _ = first_flag(mo.monitor_params(), lambda k: 3.0 * max(k - 100, 0) / 100.0, 500)
    assert k_drift is not None and (k_drift - 100) / 100.0 <= 3.0
    ms = mo.init_state(OBS_DIM, (4, 4))
    ms = step(mo.monitor_params(), ms, jnp.zeros(6).at[0].set(10.0), jnp.zeros(3))
    ms2 = step(mo.monitor_params(), ms, jnp.full(6, jnp.nan), jnp.zeros(3))
    np.testing.assert_array_equal(ms2.dyn_ema, ms.dyn_ema)


def test_dyn_residual_max_by_hand():
    """faults.json's dyn_residual_max_n: each trial's largest |EMA| after the warm-up and within its time
    limit (a 3-4-5 triangle's 5 N counts, the 9 N before the warm-up and the 7 N after the limit do not)."""
    from eval.faults import dyn_residual_max

    ema = np.zeros((2, 100, 2))
    ema[0, 10] = (9.0, 0.0)  # t = 0.22 s: inside the 1 s warm-up
    ema[0, 60] = (3.0, 4.0)  # t = 1.22 s
    ema[1, 90] = (7.0, 0.0)  # t = 1.82 s: after trial 1's 1.5 s limit
    ema[1, 70] = (0.0, -2.0)
    np.testing.assert_allclose(dyn_residual_max(ema, [2.0, 1.5], 1.0), [5.0, 2.0])


def test_false_alarm_after_contact_by_hand():
    """false_alarm_after_contact: a fault-free trial's first flag 0.6 s after its trunk met an obstacle counts,
    one 1.4 s after it (beyond CONTACT_WINDOW_S) and one before any contact do not."""
    from eval.faults import trial_fault_metrics

    T = 200
    t = (np.arange(T) + 1) / 50.0
    flags = np.zeros((3, T, len(mo.FLAGS)), bool)
    contact = np.zeros((3, T), bool)
    for b, (tc, tf) in enumerate([(2.0, 2.6), (2.0, 3.4), (3.0, 2.0)]):
        contact[b, t >= tc] = True
        flags[b, t >= tf, mo.F["ft_dynamics"]] = True
    per = trial_fault_metrics(np.zeros((3, T, 3)), flags, np.zeros((3, T), int), np.zeros(3), np.zeros(3),
                              ["none"] * 3, [False] * 3, [True] * 3, np.full(3, 4.0), contact=contact)
    assert list(per["false_alarm"]) == [True, True, True]
    assert list(per["false_alarm_after_contact"]) == [True, False, False]


def test_false_alarm_after_fall_by_hand():
    """false_alarm_after_fall: a fault-free trial's first flag at or after the robot fell counts, one before
    the fall does not, nor one in a trial that never fell; the summary counts them, and the falls after the
    trial reached the end region (which no failure rule judges)."""
    from eval.faults import summarise, trial_fault_metrics

    T = 200
    t = (np.arange(T) + 1) / 50.0
    flags = np.zeros((3, T, len(mo.FLAGS)), bool)
    fallen = np.zeros((3, T), bool)
    for b, (tfall, tf) in enumerate([(2.0, 2.0), (3.0, 2.5), (None, 1.0)]):
        if tfall is not None:
            fallen[b, t >= tfall] = True
        flags[b, t >= tf, mo.F["xr_jump"]] = True
    per = trial_fault_metrics(np.zeros((3, T, 3)), flags, np.zeros((3, T), int), np.zeros(3), np.zeros(3),
                              ["none"] * 3, fallen.any(1), [False] * 3, np.full(3, 4.0), fallen=fallen)
    assert list(per["false_alarm"]) == [True, True, True]
    assert list(per["false_alarm_after_fall"]) == [True, False, False]
    np.testing.assert_allclose(per["t_fall"], [2.0, 3.0, np.nan])
    per["kind"] = np.array(["none"] * 3)
    per["t_complete"] = np.array([1.5, np.nan, 3.5])  # trial 0 fell after it reached the end, trial 1 never did
    d = summarise(per, ["none"])
    assert d["false_alarm_after_fall"] == 1 and d["false_alarm_flags"] == {"xr_jump": 3}
    assert d["falls_after_completion"] == {"faulted": 0, "fault_free": 1}
