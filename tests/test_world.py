"""The course's physical knobs (`terrain.CourseConfig`), their routing to each protocol entry's rows, and the
world calibration's judgement (`train/calibrate_world.py`), by hand and on generated courses (no compile)."""

import dataclasses

import numpy as np
import pytest

from uasc_jax.config import ConfigError, TerrainConfig
from uasc_jax.envs import terrain


def _course(courses=None, sections=("rough",), seeds=(5,)):
    tc = TerrainConfig()
    n = len(sections)
    return tc, terrain.make_course_batch(list(sections), np.tile([[1.0, 0.0]], (n, 1)), [0.16] * n, tc, list(seeds),
                                         True, courses)


def _parts(tc):
    """Masks [n, n] of the section band and of the asphalt path outside the spawn area (route along +x)."""
    X, Y = terrain.grid_xy(tc)
    outside = np.hypot(X, Y) > terrain.SPAWN_FLAT_RADIUS_M[1]
    band = terrain._band(X, *terrain.COURSE_SECTION_M)
    return outside & (band > 0.99), outside & (band < 0.01)


# sha256 (16 hex digits) of make_course_batch(["rough", "blocks"], ...) below, computed with the generator
# of e4bdc41 (before CourseConfig): PRE_CALIBRATION_COURSE must reproduce every course of the results before
# the world calibration
COURSE_DIGEST_E4BDC41 = "b9922ac00649c22e"


def test_the_pre_calibration_course_is_the_course_before_the_knobs():
    import hashlib

    tc = TerrainConfig()
    tb = terrain.make_course_batch(["rough", "blocks"], [[1.0, 0.0], [0.0, -1.0]], [0.16, 0.38], tc, [5, 1012], True,
                                   terrain.PRE_CALIBRATION_COURSE)
    h = hashlib.sha256()
    for a in (tb.heights, tb.friction, tb.obstacle_pos):
        h.update(np.ascontiguousarray(a, np.float64).tobytes())
    assert h.hexdigest()[:16] == COURSE_DIGEST_E4BDC41


def test_the_pre_calibration_course_is_the_terrain_specs_course_and_the_default_is_calibrated():
    pre = terrain.PRE_CALIBRATION_COURSE
    for name in ("rough", "blocks"):
        assert pre.spec(name) == terrain.TERRAIN_SPECS[name]
    assert pre.clearance_m == terrain.COURSE_CLEARANCE_M and pre.asphalt_slick_frac == 0.0
    d = terrain.DEFAULT_COURSE  # sweep 9's candidate in all three FOG bands (docs/human_and_world.md)
    assert (d.slick_frac, d.slick_friction, d.asphalt_slick_frac, d.clearance_m) == (0.4, 0.1, 0.4, (0.04, 0.15))
    _, a = _course()
    _, b = _course(terrain.CourseConfig())
    for f in ("heights", "friction", "obstacle_pos"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_course_knobs_act_as_documented():
    tc, base = _course(sections=("rough",))
    sec, path = _parts(tc)
    slick = terrain.CourseConfig(slick_frac=0.5, slick_friction=0.1)
    _, s = _course(slick)
    assert np.mean(s.friction[0][sec] == 0.1) == pytest.approx(0.5, abs=0.06)  # half the section
    assert np.mean(base.friction[0][sec] == terrain.DEFAULT_COURSE.slick_friction) == pytest.approx(
        terrain.DEFAULT_COURSE.slick_frac, abs=0.05)
    np.testing.assert_array_equal(s.heights, base.heights)  # friction only
    wet = terrain.CourseConfig(asphalt_slick_frac=0.3, asphalt_slick_friction=0.15)
    _, w = _course(wet)
    assert np.mean(w.friction[0][path] == 0.15) == pytest.approx(0.3, abs=0.05)
    _, pre = _course(terrain.PRE_CALIBRATION_COURSE)
    assert not np.any(pre.friction[0][path] != terrain.TERRAIN_SPECS["asphalt"].friction)  # before: a dry path
    assert np.mean(base.friction[0][path] == terrain.DEFAULT_COURSE.asphalt_slick_friction) == pytest.approx(
        terrain.DEFAULT_COURSE.asphalt_slick_frac, abs=0.05)  # calibrated: wet patches on the path
    np.testing.assert_array_equal(w.friction[0][sec], base.friction[0][sec])  # its own stream
    np.testing.assert_array_equal(w.heights, base.heights)
    np.testing.assert_array_equal(w.obstacle_pos, base.obstacle_pos)
    _, r = _course(terrain.CourseConfig(rough_sigma_m=0.03))
    assert np.std(r.heights[0][sec]) == pytest.approx(2.0 * np.std(base.heights[0][sec]), rel=0.1)
    tcb, b0 = _course(sections=("blocks",))
    _, b1 = _course(terrain.CourseConfig(block_max_m=0.08), sections=("blocks",))
    hb = b1.heights[0][sec]
    assert 0.06 < hb.max() <= 0.08 + 0.01 and hb.max() > 1.5 * b0.heights[0][sec].max()
    _, c = _course(terrain.CourseConfig(clearance_m=(0.05, 0.06)))
    active = c.obstacle_pos[0][:, 2] > -1.0
    half = np.array([terrain.OBSTACLE_BOX_HALF[0] if k == "box" else terrain.OBSTACLE_CYL_RADIUS
                     for k in terrain.obstacle_slots(tc.n_obstacles)])
    gap = np.abs(c.obstacle_pos[0][active, 1]) - 0.16 - half[active]  # route along +x: the offset is |y|
    assert np.all((gap >= 0.05 - 1e-9) & (gap <= 0.06 + 1e-9)), gap


def test_course_config_errors_name_the_field():
    for kw, field in ((dict(slick_frac=1.0), "slick_frac"), (dict(slick_friction=0.0), "slick_friction"),
                      (dict(asphalt_slick_frac=-0.1), "asphalt_slick_frac"), (dict(block_max_m=0.3), "block_max_m"),
                      (dict(rough_sigma_m=-1.0), "rough_sigma_m"), (dict(clearance_m=(0.3, 0.1)), "clearance_m")):
        with pytest.raises(ConfigError, match=f"course.{field}="):
            terrain.CourseConfig(**kw)
    with pytest.raises(ConfigError, match="expected one CourseConfig or 2"):
        terrain.course_list([terrain.DEFAULT_COURSE], 2)
    with pytest.raises(ConfigError, match="course.clearance_m="):
        terrain.CourseConfig(clearance_m=(0.1, float("inf")))
    c = terrain.CourseConfig(clearance_m=[0.1, 0.2])  # a list from a config file: stored as a tuple, hashable
    assert c.clearance_m == (0.1, 0.2) and hash(c) == hash(terrain.CourseConfig(clearance_m=(0.1, 0.2)))


def test_each_protocol_entry_gets_its_own_course_rows():
    from uasc_jax.evaluation import protocol

    wet = terrain.CourseConfig(slick_frac=0.5)
    entries = protocol.check_entries(["FOG", ("wet", "FOG", None, None, wet), ("wet2", "FASC", None, None, wet)])
    assert [e[4] for e in entries] == [None, wet, wet]
    worlds, gen = protocol.world_rows(entries, n=3, n_pad=4, rows=np.tile([0, 1, 2, 2], 3))
    assert worlds == [None, wet]
    # entry 0 reads the default course's trials 0-2 (padding repeats trial 2), entries 1 and 2 the wet ones
    np.testing.assert_array_equal(gen, [0, 1, 2, 2, 3, 4, 5, 5, 3, 4, 5, 5])
    with pytest.raises(ConfigError, match="not allowed"):
        protocol.check_entries([("x", "FOG", None, None, {"slick_frac": 0.5})])


def test_world_calibration_judges_bands_and_spread_by_hand():
    from train import calibrate_world as cw

    grid = cw.parse_grid(["slick_frac=0.2,0.4", "clearance_m=0.1:0.2"])
    assert grid == {"slick_frac": [0.2, 0.4], "clearance_m": [(0.1, 0.2)]}
    ws = cw.worlds(grid)
    assert len(ws) == 2 and ws[1].slick_frac == 0.4 and ws[1].clearance_m == (0.1, 0.2)
    assert cw.worlds({}) == [terrain.DEFAULT_COURSE]
    with pytest.raises(ConfigError, match="course 'mud=1': unknown knob 'mud'"):
        cw.parse_grid(["mud=1"])
    with pytest.raises(ConfigError, match="values must be numbers"):
        cw.parse_grid(["slick_frac=wet"])
    sp = cw.failure_spread({"margin": 0, "force": 6, "slip": 3, "obstacle": 1, "timeout": 0, "fall": 9})
    assert sp["rules"] == 3 and sp["max_share"] == pytest.approx(0.6) and sp["ok"]  # fall is not a paper rule
    assert not cw.failure_spread({"force": 7, "slip": 2, "obstacle": 1})["ok"]  # 70 % one rule
    assert not cw.failure_spread({"force": 5, "slip": 5})["ok"]  # two rules
    ok = {"r_succ": {"mean": 80.0}, "r_slip": {"mean": 10.0}, "f_peak": {"mean": 36.0}}
    j = cw.judge(ok, {"force": 4, "slip": 3, "obstacle": 3})
    assert j["calibrated"] and j["distance"] == pytest.approx(max(3.3 / 5, 2.6 / 4, 1.2 / 5))
    far = cw.judge(dict(ok, r_succ={"mean": 95.0}), {"force": 4, "slip": 3, "obstacle": 3})
    assert not far["calibrated"] and far["in_band"] == {"r_succ": False, "r_slip": True, "f_peak": True}
    assert far["distance"] == pytest.approx(18.3 / 5)
    assert dataclasses.asdict(ws[0])["slick_frac"] == 0.2
    none = dict(ok, r_slip={"mean": None, "ci": [None, None]})  # no trial carries the metric
    j = cw.judge(none, {"force": 4, "slip": 3, "obstacle": 3})
    assert not j["calibrated"] and not j["in_band"]["r_slip"] and j["distance"] == float("inf")


def test_world_calibration_writes_its_table_for_a_candidate_without_intervals(tmp_path):
    """A CPU-sized run has one trial a candidate: intervals and even values may be missing; the table says "-"."""
    from train import calibrate_world as cw

    m = {"r_succ": {"mean": 0.0, "ci": [0.0, 79.3]}, "r_slip": {"mean": None, "ci": [None, None]},
         "f_peak": {"mean": 31.0, "ci": [None, None]}}
    row = {"label": "world0", "course": dataclasses.asdict(terrain.DEFAULT_COURSE), "fog_gain": 0.75, "metrics": m,
           "failures": {"timeout": 1}, "torque_cut_pct": 0.25}
    row.update(cw.judge(m, row["failures"]))
    out = {"candidates": [row], "best": "world0", "trials_per_candidate": 1,
           "targets": {k: {"value": t, "band": b} for k, (t, b) in cw.TARGETS.items()}, "meta": {"grid": {}}}
    cw._write_md(out, str(tmp_path / "t.md"))
    line = (tmp_path / "t.md").read_text().splitlines()[4]
    assert "| default course | 0.75 | 0.0 [0.0, 79.3] | - | 31.0 |" in line and line.endswith("| inf | 0.25 |")
