"""eval/authority_sweep.py: the analysis by hand on synthetic per-trial results, and its argument errors
(no compile: the CPU smoke run of the CLI is left to `--quick`)."""

import numpy as np
import pytest

from eval import authority_sweep as aw
from uasc_jax.config import ConfigError


def _per(success, f_peak, rng):
    B = len(success)
    return {"success": np.asarray(success, bool), "t_complete": np.where(success, 10.0 + rng.random(B), np.nan),
            "f_peak": np.asarray(f_peak, float), "e_rel": 0.1 + 0.01 * rng.random(B), "f_avg": 10.0 + rng.random(B),
            "slip_phases": np.ones(B), "support_phases": np.full(B, 20.0)}


def test_dose_response_cells_and_best_constant_by_hand(tmp_path, capsys):
    """90 trials on a 3 x 3 grid of (gamma, eta), 10 a cell. alpha = 0 succeeds everywhere at 30 N; alpha = 1
    fails every high-eta trial; Ours fails the 10 trials of the (low gamma, high eta) cell and succeeds
    elsewhere at 32 N. The best constant is alpha 0; in that cell adaptive authority loses by 100 points with an
    interval off zero, in the other cells the two tie on success (inside the noise)."""
    rng = np.random.default_rng(0)
    g = np.repeat([0.1, 0.5, 0.9], 30) + 0.01 * rng.random(90)
    e = np.tile(np.repeat([0.2, 0.5, 0.8], 10), 3) + 0.01 * rng.random(90)
    high_eta = e > 0.7
    bad = (g < 0.3) & high_eta
    per = {aw.label(0.0): _per(np.ones(90), np.full(90, 30.0), rng),
           aw.label(1.0): _per(~high_eta, np.full(90, 40.0), rng),
           "Ours": _per(~bad, np.full(90, 32.0), rng)}
    out = aw.analyse(per, (0.0, 1.0), g, e)
    assert out["curve"][aw.label(1.0)]["r_succ"]["mean"] == pytest.approx(100 * 60 / 90)
    assert out["ours"]["r_succ"]["mean"] == pytest.approx(100 * 80 / 90)
    assert out["best_constant"]["alpha"] == 0.0
    d = out["diff_vs_ours"][aw.label(0.0)]
    assert d["r_succ"]["diff"] == pytest.approx(100 * 10 / 90) and d["f_peak"]["diff"] == pytest.approx(-2.0)
    cells = out["cells"]
    assert len(cells) == 9 and all(c["trials"] == 10 for c in cells.values())
    loses = cells["gamma low x eta high"]
    assert loses["best_alpha"] == 0.0 and loses["best_minus_ours"]["r_succ"]["diff"] == pytest.approx(100.0)
    assert loses["verdict_success"] == "adaptive loses"
    assert all(c["verdict_success"] == "inside the noise" for n, c in cells.items() if n != "gamma low x eta high")
    assert "Best constant: alpha = 0" in aw.summary_text(dict(out, alphas=[0.0, 1.0], trials=90, operators="heldout"))
    # the figure and the summary again from the written JSON (--from-json), with a reading beside the curve
    import json

    full = dict(out, alphas=[0.0, 1.0], trials=90, operators="heldout",
                readings={"Ours: u_r* yaw": {"diff_vs_reference": aw.paired_diffs(per[aw.label(0.0)], per["Ours"])}})
    path = tmp_path / "authority_sweep.json"
    path.write_text(json.dumps(full))
    assert aw.main(["--out", str(tmp_path / "fig"), "--from-json", str(path)]) == 0
    assert (tmp_path / "fig" / "authority_sweep.png").stat().st_size > 10_000
    assert "| Ours: u_r* yaw | +11.11" in capsys.readouterr().out


def test_best_constant_breaks_ties_by_peak_force_then_the_lower_alpha():
    s = lambda r, f: {"r_succ": {"mean": r}, "f_peak": {"mean": f}}  # noqa: E731
    assert aw.best_constant({aw.label(0.2): s(90, 35), aw.label(0.4): s(90, 33), aw.label(0.6): s(80, 30)},
                            (0.2, 0.4, 0.6)) == 0.4
    assert aw.best_constant({aw.label(0.2): s(90, 33), aw.label(0.4): s(90, 33)}, (0.2, 0.4)) == 0.2


def test_bad_arguments_name_what_is_wrong():
    for bad in ("0,1.5", "a,b", "0.2,0.2", ""):
        with pytest.raises(ConfigError, match="--alphas"):
            aw.parse_alphas(bad)
    with pytest.raises(ValueError, match="--trials-per-scenario 'zero'"):
        aw.main(["--out", "/tmp/x", "--trials-per-scenario", "zero"])
    with pytest.raises(ConfigError, match="operators"):
        aw.main(["--out", "/tmp/x", "--operators", "everyone"])


def test_readings_batches_and_trace_by_hand():
    """The readings parse and each changes one field of its group; `split_groups` cuts 13 entries into
    2 equal batches padded with a copy; `authority_trace` on a hand-made record: alpha = gamma exactly
    (correlation 1), eta constant (no correlation), eta above 0.82 in a known share."""
    import jax.numpy as jnp

    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import metrics as mt
    from uasc_jax.models import checkpoint as ck

    assert aw.parse_readings("none") == () and len(aw.parse_readings("all")) == len(aw.READINGS)
    with pytest.raises(ConfigError, match="--readings"):
        aw.parse_readings("Ours: nonsense")
    model = ck.load_default("full")
    ps = {"Ours": sh.shared_params("Ours", model), aw.MSC_TUNED: sh.shared_params("MSC-w/o-UA", model)}
    p = ps["Ours"]
    for name, (ref, group, kw, _) in aw.READINGS.items():
        p = ps[ref]
        q = aw._set(group, **kw)(p)
        for f, v in kw.items():
            assert float(getattr(getattr(q, group), f)) == v, name
            assert float(getattr(getattr(p, group), f)) != v, f"{name}: the default already reads so"
    b = aw.split_groups([(f"c{i}", "Ours", None) for i in range(13)], 2)
    assert [len(x) for x in b] == [7, 7] and b[1][-1][0].startswith("_pad") and b[1][-1][1:] == ("Ours", None)
    T = 150  # the walk: the samples after the standing start (metrics.STAND_S)
    n_walk = int(np.asarray(mt.walk_mask(T, jnp.full(2, jnp.nan), jnp.full(2, T / 50))).sum() // 2)
    gam = np.zeros((2, T))
    gam[:, T - n_walk:] = np.linspace(0, 1, n_walk)  # a ramp over the walk: a fifth of it at alpha_min or below
    eta = np.full((2, T), 0.5)
    eta[:, T - n_walk::10] = 0.9  # every tenth walk sample above eta_crit (uncorrelated with the ramp in gamma)
    crec = {"alpha_eff": gam.copy(), "gamma": gam, "eta": eta}
    per = {"t_complete": np.array([np.nan, np.nan]), "time_limit": np.array([T / 50, T / 50])}
    t = aw.authority_trace(None, crec, per, alpha_min=0.2, eta_crit=0.82)
    assert t["samples"] == 2 * n_walk and n_walk >= 50 and t["corr_alpha_gamma"] == pytest.approx(1.0)
    assert t["eta_above_crit_pct"] == pytest.approx(100 * len(range(0, n_walk, 10)) / n_walk)
    assert t["corr_alpha_eta"] is not None and abs(t["corr_alpha_eta"]) < 0.3
    assert t["alpha_at_floor_pct"] == pytest.approx(100 * np.mean(np.linspace(0, 1, n_walk) <= 0.2 + 1e-3))
    assert float(jnp.asarray(ps["Ours"].method.admittance_gamma)) == 1.0
    assert float(jnp.asarray(ps[aw.MSC_TUNED].method.admittance_gamma)) == 0.0
