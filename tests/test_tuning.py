"""Risk-weight sensitivity (eq. 22, eval/sensitivity.py) and end-to-end tuning (uasc_jax.tuning,
train/tune.py): the weight vectors, the bound on closed-loop cues, weights as a batch axis of the
protocol runner, the parametrisation, the objective by hand, the ES and finite-difference estimators,
the tuned-values file."""

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PROBE_WEIGHTS

from uasc_jax import tuning as tn
from uasc_jax.config import ConfigError
from uasc_jax.control import authority as au
from uasc_jax.control import shared as sh
from uasc_jax.models import checkpoint as ck


def test_sensitivity_weight_vectors_are_the_nominal_the_32_corners_and_the_1d_sweep():
    from eval.sensitivity import weight_vectors

    v = weight_vectors((0.5, 2.0))
    labels = [lab for lab, _ in v]
    assert len(v) == 1 + 32 + 5 * 2 and len(set(labels)) == len(labels)
    w = np.stack([x for _, x in v])
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (w > 0).all()
    np.testing.assert_allclose(w[0], au.RISK_WEIGHTS)
    l1 = np.abs(w[1:33] - w[0]).sum(1)
    assert round(float(l1.max()), 4) == 0.0998
    # the 1-D sweep: w_f doubled -> 0.44 / 1.22 before renormalisation
    i = labels.index("w_f x2")
    assert w[i][3] == pytest.approx(0.44 / 1.22) and w[i][0] == pytest.approx(0.18 / 1.22)


def test_closed_loop_risk_changes_stay_within_the_eq22_bound(trace_results):
    """Every risk-cue sample the controller saw in the shared trace (8 configurations x 5 scenarios x
    14 s, and the probe): the largest change of the unclipped score over the 32 corners is within the
    bound 0.0499 of eq. (22), and the samples are not trivial (the bound is approached)."""
    from eval.sensitivity import delta_eta_samples

    cues = np.concatenate([np.asarray(r.crec["cues"]).reshape(-1, 5)
                           for r in list(trace_results["res"].values()) + [trace_results["probe"]]])
    assert cues.shape[0] > 25_000 and (cues >= 0).all() and (cues <= 1).all()
    w = np.asarray(au.RISK_WEIGHTS)
    corners = au.perturbed_weight_corners()
    d = delta_eta_samples(cues, corners, w)
    bound = au.risk_change_bound(w, corners[np.argmax(np.abs(corners - w).sum(1))])
    assert d.max() <= bound + 1e-12
    assert d.max() > 0.2 * bound
    # brute force on a subset
    sub = cues[::97]
    brute = np.max(np.abs(sub @ corners.T - (sub @ w)[:, None]), 1)
    np.testing.assert_allclose(delta_eta_samples(sub, corners, w), brute, atol=1e-12)


def test_risk_weights_are_a_batch_axis_of_the_protocol_runner(trace_results):
    """The probe (Ours with other risk weights, a params_fn entry in the same batch as the methods)
    computes eta with its own weights and Ours with the nominal ones (eq. 21 on the recorded cues)."""
    probe, ours = trace_results["probe"].crec, trace_results["res"]["Ours"].crec
    np.testing.assert_allclose(probe["eta"], np.clip(probe["cues"] @ np.asarray(PROBE_WEIGHTS), 0, 1), atol=1e-5)
    np.testing.assert_allclose(ours["eta"], np.clip(ours["cues"] @ np.asarray(au.RISK_WEIGHTS), 0, 1), atol=1e-5)
    nominal_on_probe = np.clip(probe["cues"] @ np.asarray(au.RISK_WEIGHTS), 0, 1)
    assert np.abs(probe["eta"] - nominal_on_probe).max() > 0.05


@pytest.fixture(scope="module")
def p0():
    return sh.shared_params("Ours", ck.load_default("full"))


def test_theta_parametrisation_round_trips_and_keeps_the_weights_on_the_simplex(p0):
    th = tn.nominal_theta(p0)
    assert th.shape == (len(tn.TUNED),)
    p = tn.to_params(th, p0)
    np.testing.assert_allclose(p.auth.risk_weights, p0.auth.risk_weights, rtol=1e-5)
    for a, b in ((p.conf.lambda_h, p0.conf.lambda_h), (p.conf.lambda_sigma, p0.conf.lambda_sigma),
                 (p.auth.lambda_delta, p0.auth.lambda_delta), (p.auth.beta, p0.auth.beta), (p.loco.k_a, p0.loco.k_a)):
        assert float(a) == pytest.approx(float(b), rel=1e-5)
    q = tn.to_params(th + jnp.asarray(np.random.default_rng(0).normal(0, 3, th.shape), jnp.float32), p0)
    w = np.asarray(q.auth.risk_weights)
    assert (w > 0).all() and w.sum() == pytest.approx(1.0, abs=1e-6)
    assert 0 < float(q.auth.beta) < 1 and float(q.loco.k_a) > 0
    tv = tn.tuned_values(th)
    assert set(tv) == set(tn.TUNABLE) and len(tv["risk_weights"]) == 5


def _records(T=50, f=(0.0, 0.0, 0.0), base=(0.0, 0.0), ref=(0.0, 0.0), feet_v=0.0, d_stab=0.1):
    from types import SimpleNamespace

    t = np.arange(T) / 50.0
    feet = np.zeros((T, 4, 3), np.float32)
    feet[:, :, 2] = [0.02, 0.02, 0.10, 0.10]  # two feet down, two 8 cm up
    feet[:, :2, 0] += feet_v * t[:, None]
    rec = SimpleNamespace(ft=jnp.tile(jnp.asarray(list(f) + [0, 0, 0], jnp.float32), (T, 1)),
                          base_pos=jnp.tile(jnp.asarray(list(base) + [0.3], jnp.float32), (T, 1)),
                          ref=jnp.tile(jnp.asarray(list(ref) + [0.0], jnp.float32), (T, 1)), feet=jnp.asarray(feet))
    return rec, {"d_stab_contact": jnp.full(T, d_stab)}


def test_objective_terms_by_hand():
    t = tn.objective_terms(*_records(f=(38.0, 0.0, 0.0), base=(0.3, 0.4), feet_v=0.05, d_stab=0.025))
    assert float(t["force"]) == pytest.approx(1.0, rel=1e-4)  # constant 38 N: its 8-norm / f_crit
    assert float(t["track"]) == pytest.approx(0.5 / 0.3, rel=1e-4)  # the 3-4-5 offset, 0.3 m scale
    assert float(t["slip"]) == pytest.approx(0.05 / 0.1, rel=1e-2)  # the stance feet slide at 5 cm/s
    assert float(t["fail"]) == pytest.approx(0.5 + 0.5, rel=1e-4)  # both at their thresholds: 2 x sigmoid(0)
    calm = tn.objective_terms(*_records(f=(10.0, 0.0, 0.0), d_stab=0.1))
    assert float(calm["slip"]) < 2e-4 and float(calm["track"]) < 1e-3 and float(calm["fail"]) < 1e-4
    j = tn.segment_objective(*_records(f=(38.0, 0.0, 0.0), base=(0.3, 0.4), feet_v=0.05, d_stab=0.025))
    w = tn.OBJECTIVE_WEIGHTS
    assert float(j) == pytest.approx(w["force"] + w["track"] * 0.5 / 0.3 + w["slip"] * 0.5 + w["fail"], rel=1e-2)
    # the batched (jitted) J is each environment's J
    from collections import namedtuple

    Rec = namedtuple("Rec", "ft base_pos ref feet")
    pair = [_records(f=(38.0, 0.0, 0.0), base=(0.3, 0.4), feet_v=0.05, d_stab=0.025), _records(f=(10.0, 0.0, 0.0))]
    recs = Rec(*[jnp.stack([getattr(r, k) for r, _ in pair]) for k in Rec._fields])
    crecs = {"d_stab_contact": jnp.stack([c["d_stab_contact"] for _, c in pair])}
    jb = np.asarray(tn.batch_objective(recs, crecs))
    np.testing.assert_allclose(jb, [float(tn.segment_objective(*p)) for p in pair], rtol=1e-5)


def test_es_and_central_differences_recover_a_known_gradient():
    a = jnp.asarray([1.0, -2.0, 0.5, 3.0])
    quad = lambda th: jnp.sum(a * th**2, -1) + th[..., 0] * th[..., 1]  # noqa: E731
    th = jnp.asarray([0.3, -0.2, 0.1, 0.4])
    g_true = 2 * a * th + jnp.asarray([th[1], th[0], 0.0, 0.0])
    pts, fd = tn.central_differences(quad, th, 1e-2)
    assert pts.shape == (9, 4)
    np.testing.assert_allclose(fd, g_true, rtol=1e-3, atol=1e-4)
    g, cand, j = tn.es_step(jax.random.PRNGKey(0), th, 1e-2, quad, pairs=4000)
    assert cand.shape == (8001, 4) and j.shape == (8001,)
    assert float(jnp.dot(g, g_true) / (jnp.linalg.norm(g) * jnp.linalg.norm(g_true))) > 0.95


def test_protocol_variants_steps_along_theta_change_only_what_they_name(p0):
    """scripts/protocol_variants.py's overrides, the whole-trial scan's configurations: `theta.k_a=2` is k_a
    times e^2 and leaves every other parameter bit for bit; `theta.w_f=1` moves w_f's logit (the five weights
    renormalised, still on the simplex, the others' ratios kept); `auth.`/`conf.` set a value; a locomotion
    item still works beside them; each bad item is named before anything runs."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scripts"))
    import protocol_variants as pv

    leaves = lambda p: jax.tree_util.tree_leaves(p)  # noqa: E731
    q = pv._override("theta.k_a=2")(p0)
    assert float(q.loco.k_a) == pytest.approx(float(p0.loco.k_a) * np.exp(2.0), rel=1e-5)
    changed = [i for i, (a, b) in enumerate(zip(leaves(p0), leaves(q))) if not np.array_equal(np.asarray(a), np.asarray(b))]
    assert len(changed) == 1
    w0 = np.asarray(p0.auth.risk_weights, np.float64)
    w = np.asarray(pv._override("theta.w_f=1")(p0).auth.risk_weights, np.float64)
    f = au.RISK_WEIGHT_NAMES.index("w_f")
    assert w.sum() == pytest.approx(1.0, abs=1e-6) and w[f] / w0[f] > 1.0
    expect = w0 * np.where(np.arange(5) == f, np.e, 1.0)
    np.testing.assert_allclose(w, expect / expect.sum(), rtol=1e-5)
    q = pv._override("auth.alpha_min=0,conf.lambda_h=3,foothold.supp_margin_m=0.06,theta.lambda_delta=-1")(p0)
    assert float(q.auth.alpha_min) == 0.0 and float(q.conf.lambda_h) == 3.0
    assert float(q.loco.foothold.supp_margin_m) == pytest.approx(0.06)
    assert float(q.auth.lambda_delta) == pytest.approx(float(p0.auth.lambda_delta) / np.e, rel=1e-5)
    for bad, msg in [("theta.gain=1", "theta has the coordinates"), ("auth.nope=1", "no such parameter"),
                     ("conf.lambda_h=x", "not a number"), ("gait.nope=1", "no such locomotion parameter"),
                     ("k_a", "expected group.field=value")]:
        with pytest.raises(ValueError, match=msg):
            pv._override(bad)
    with pytest.raises(ValueError, match="not a scalar"):
        pv._override("auth.w_u=1")(p0)


def test_nominal_values_written_exactly_apply_bit_for_bit(tmp_path, p0):
    """tn.params_values(p0) written as tune.json's `tuned` gives back p0 itself through apply_tuned (the
    theta mapping does not: softmax(log w) and exp(log k_a) are one float32 ulp off)."""
    d = tmp_path / "t"
    d.mkdir()
    (d / "tune.json").write_text(json.dumps({"tuned": tn.params_values(p0)}))
    p, _ = tn.apply_tuned(p0, str(d))
    for a, b in zip(jax.tree_util.tree_leaves(p0), jax.tree_util.tree_leaves(p)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    via_theta = tn.tuned_values(tn.nominal_theta(p0))
    assert np.allclose(via_theta["risk_weights"], tn.params_values(p0)["risk_weights"], rtol=1e-6)


def test_tuned_values_file_is_checked(tmp_path, p0):
    d = tmp_path / "t"
    d.mkdir()
    good = tn.tuned_values(tn.nominal_theta(p0))
    good["lambda_delta"] = 1.25
    (d / "tune.json").write_text(json.dumps({"tuned": good}))
    p, items = tn.apply_tuned(p0, str(d))
    assert float(p.auth.lambda_delta) == pytest.approx(1.25) and items["lambda_delta"] == 1.25
    for bad, msg in (({"risk_weights": [0.5, 0.5, 0.5, 0.0, 0.0]}, "summing to 1"), ({"beta": 1.5}, "beta"),
                     ({"k_a": -1.0}, "positive"), ({"lambda_x": 1.0}, "unknown"), ({"beta": float("nan")}, "finite")):
        (d / "tune.json").write_text(json.dumps({"tuned": bad}))
        with pytest.raises(ConfigError, match=msg):
            tn.load_tuned(str(d))
    with pytest.raises(ConfigError, match="no tune.json"):
        tn.load_tuned(str(tmp_path / "missing"))
    # another tuner's set, from its own key
    es = dict(good, beta=0.5)
    (d / "tune.json").write_text(json.dumps({"tuned": good, "es": {"tuned": es}}))
    assert tn.load_tuned(str(d), "es")["beta"] == 0.5 and tn.load_tuned(str(d))["beta"] == good["beta"]
    assert float(tn.apply_tuned(p0, str(d), "es")[0].auth.beta) == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="random_search.tuned"):
        tn.load_tuned(str(d), "random_search")
    with pytest.raises(ConfigError, match="expected one of gradient, es, random_search"):
        tn.load_tuned(str(d), "adam")


@pytest.mark.parametrize("args, msg", [(["--iters", "0"], "--iters 0 must be >= 1"),
                                       (["--val-states", "0"], "--val-states 0 must be >= 1"),
                                       (["--horizon-s", "0.25"], "multiple of the 0.1 s"),
                                       (["--rs-sigma", "0"], "--rs-sigma 0.0 must be a positive number"),
                                       (["--population", "x"], "--population DIR needs --operator K"),
                                       (["--states", "x.npz"], "--states is the child's check input"),
                                       (["--grad-path", "ticks", "--remat", "tick"], "recomputes each tick"),
                                       (["--operator", "20"], "--operator 20: expected an operator id in 0..19"),
                                       (["--es-iters", "0"], "--es-iters 0 must be >= 1"),
                                       (["--es-lr", "0"], "--es-lr 0.0 must be a positive number"),
                                       (["--rs-trials", "0"], "--rs-trials 0 must be >= 1"),
                                       (["--population-set", "es"], "--population-set needs --population DIR")])
def test_tune_cli_refuses_bad_settings(tmp_path, args, msg):
    from train import tune

    with pytest.raises(ValueError, match=msg):
        tune.main(["--out", str(tmp_path / "o")] + args)


def test_gradient_cosines_by_hand():
    """Per group: the cosine of the [S, group] blocks flattened; per parameter: of the [S] columns; a column
    that is 0 in float64 has no direction (None); the group pass mark is COSINE_MIN."""
    g64 = np.array([[1.0, 0, 0, 0, 0, 2.0, 0, 0, 1.0, 3.0], [0, 1.0, 0, 0, 0, 0, 2.0, 0, -1.0, 1.0]])
    g32 = g64.copy()
    g32[:, 9] = [1.0, 3.0]  # k_a: (3, 1) against (1, 3): cos = 6 / 10
    g32[0, 8] = -1.0  # beta: (-1, -1) against (1, -1): cos = 0
    c = tn.gradient_cosines(g32, g64)
    assert c["states"] == 2 and c["threshold"] == tn.COSINE_MIN
    assert c["groups"]["risk_weights"] == pytest.approx(1.0) and c["groups"]["lambda_gains"] == pytest.approx(1.0)
    assert c["groups"]["k_a"] == pytest.approx(0.6) and c["groups"]["beta"] == pytest.approx(0.0, abs=1e-12)
    assert c["per_parameter"]["k_a"] == pytest.approx(0.6) and c["per_parameter"]["w_o"] is None
    assert c["passed"] == {"risk_weights": True, "lambda_gains": True, "beta": False, "k_a": False}
    # the means over the two states: float64 (.5, .5, 0, 0, 0, 1, 1, 0, 0, 2), float32 the same but beta -1
    m = c["mean_gradient"]
    assert m["cosine"] == pytest.approx(6.5 / np.sqrt(7.5 * 6.5))
    assert set(m["groups"]) == {"risk_weights", "lambda_gains"} and m["groups"]["risk_weights"] == pytest.approx(1.0)
    beta = m["per_parameter"]["beta"]  # differences (-2, 0): mean -1, standard error 2 / sqrt(2) / sqrt(2) = 1
    assert (beta["float32"], beta["float64"]) == (-1.0, 0.0) and beta["se_of_difference"] == pytest.approx(1.0)
    assert beta["z"] == pytest.approx(-1.0) and m["per_parameter"]["w_o"]["z"] is None  # no difference at all
    with pytest.raises(ValueError, match=r"two \[S, 10\] arrays"):
        tn.gradient_cosines(g32[:, :9], g64[:, :9])


def test_x64_check_summary_by_hand():
    ga = np.ones(10)
    gf = np.ones(10)
    gf[3] = 1.01  # 0.0099 relative: fails 1e-3
    gf[7] = 1.0 + 5e-4  # passes
    s = tn.x64_check_summary(ga, gf, 1e-6)
    assert s["relative_error"]["w_f"] == pytest.approx(0.01 / 1.01) and not s["passed"]["w_f"]
    assert s["passed"]["lambda_delta"] and s["relative_error"]["lambda_delta"] == pytest.approx(5e-4 / (1 + 5e-4))
    assert sum(s["passed"].values()) == 9 and s["fd_step"] == 1e-6 and s["threshold"] == 1e-3


def test_random_search_candidates_are_reproducible_and_have_the_stated_scale():
    t0 = np.arange(10.0)
    a = tn.random_candidates(t0, 0.5, 4000, 777)
    np.testing.assert_array_equal(a, tn.random_candidates(t0, 0.5, 4000, 777))  # a resumed run draws the same
    assert not np.allclose(a, tn.random_candidates(t0, 0.5, 4000, 908))
    assert a.shape == (4000, 10)
    np.testing.assert_allclose((a - t0).std(0), 0.5, rtol=0.05)
    np.testing.assert_allclose((a - t0).mean(0), 0.0, atol=0.05)
    with pytest.raises(ValueError, match="sigma=0"):
        tn.random_candidates(t0, 0, 3, 1)


def test_a_stored_heldout_stage_is_reused_for_the_same_sets_up_to_an_ulp_and_not_for_others():
    """tuning.same_heldout_key: theta0 one float32 ulp off (another backend's) is the same set; a set moved by
    1e-4, another trial count or length, or a missing set is not."""
    t0 = np.asarray([0.3, -1.2, 2.5], np.float32)
    ulp = np.nextafter(t0, np.float32(10))
    key = {"trials": 128, "seconds": 8.0, "sets": {"nominal": t0.astype(float).tolist(), "es": t0.astype(float).tolist()}}
    same = {**key, "sets": {"nominal": ulp.astype(float).tolist(), "es": t0.astype(float).tolist()}}
    assert tn.same_heldout_key(key, same) and tn.same_heldout_key(key, key)
    assert not tn.same_heldout_key(key, {**key, "sets": {**key["sets"], "es": (t0 + 1e-4).astype(float).tolist()}})
    assert not tn.same_heldout_key(key, {**key, "trials": 64})
    assert not tn.same_heldout_key(key, {**key, "seconds": 4.0})
    assert not tn.same_heldout_key(key, {**key, "sets": {"nominal": key["sets"]["nominal"]}})
    assert not tn.same_heldout_key(None, key)


def test_whole_trial_es_plan_uses_fresh_tuning_trials_off_the_pool_and_pairs_share_a_trial():
    """tuning.es_trial_plan by hand: 5 scenarios, the pool's first 3 trials a scenario left out, 4 pairs x 3
    iterations and then 2 validation trials = 14 trials taken k by k (every scenario at each k): k_max = 3 +
    ceil(14 / 5) = 6; rows s * 6 + k. Every row is distinct, none is a pool trial, the trial set's seeds are the
    tuning seed's, and another validation count (a resumed run's late setting) moves no iteration's trial.
    es_pair_lanes: the + and - member of pair i on trial i, the centre on trial 0."""
    from uasc_jax.evaluation import scenarios as sc

    k_max, val, its = tn.es_trial_plan(5, 3, 4, 3, 2)
    assert k_max == 6
    order = [s * 6 + k for k in (3, 4, 5) for s in range(5)]  # k = 3: rows 3, 9, 15, 21, 27; then k = 4 ...
    assert its.shape == (3, 4) and its.tolist() == [order[0:4], order[4:8], order[8:12]]
    assert val.tolist() == order[12:14]
    k9, val9, its9 = tn.es_trial_plan(5, 3, 4, 3, 9)
    assert k9 == 8 and val9.size == 9
    assert [[(r // k9, r % k9) for r in row] for row in its9] == [[(r // 6, r % 6) for r in row] for row in its]
    rows = np.concatenate([val, its.ravel()])
    assert len(set(rows.tolist())) == 14 and all(r % 6 >= 3 for r in rows)
    ts = sc.trial_set(list(sc.SCENARIOS), k_max, (0, 1), 777)
    pool = sc.trial_set(list(sc.SCENARIOS), 3, (0, 1), 777)
    assert not set(ts.seeds[rows].tolist()) & set(pool.seeds.tolist())
    assert set(pool.seeds.tolist()) < set(ts.seeds.tolist())  # the same tuning seed's trials, the pool's first
    assert [ts.scenarios[r] for r in its[0]] == ["forward", "backward", "rightward", "leftward"]
    np.testing.assert_array_equal(tn.es_pair_lanes([7, 8, 9]), [7, 8, 9, 7, 8, 9, 7])
    with pytest.raises(ConfigError, match="more than the 1009 seeds a scenario has"):
        tn.es_trial_plan(5, 103, 256, 40, 128)
    with pytest.raises(ConfigError, match="pairs=0"):
        tn.es_trial_plan(5, 3, 0, 3, 2)


def test_a_persons_tuning_walk_is_never_an_evaluation_trial():
    """train.tune --operator K tunes on K alone at seed PERSONAL_SEEDS[K]; the evaluation refuses those seeds
    (and the population's 777), any id of the pool and the OOD people is accepted, others are refused."""
    from uasc_jax.evaluation import protocol
    from uasc_jax.intent_data import TRAIN_OPERATORS

    assert tn.operator_trials(None, 20) == (tuple(TRAIN_OPERATORS), 777)
    seeds = set()
    for k in range(20):
        ops, seed = tn.operator_trials(k, 20)
        assert ops == (k,) and seed not in protocol.TUNING_SEEDS + protocol.INTENT_DATA_SEEDS
        seeds.add(seed)
    assert len(seeds) == 20 and seeds == set(protocol.PERSONAL_SEEDS)
    for bad in (-1, 20):
        with pytest.raises(ConfigError, match="expected an operator id in 0..19"):
            tn.operator_trials(bad, 20)
    with pytest.raises(ConfigError, match="a person's tuning seed"):
        protocol.run_configs(["Ours"], ["forward"], 1, "heldout", seed=protocol.PERSONAL_SEEDS[9])


def test_tuning_run_store_resumes_and_refuses_other_settings(tmp_path):
    s = tn.RunStore(str(tmp_path), {"iters": 3, "lr": 0.05})
    assert not s.resumed and s.load("random_search") is None
    s.save("random_search", {"j": [1.5, 2.0]})
    s2 = tn.RunStore(str(tmp_path), {"iters": 3, "lr": 0.05})
    assert s2.resumed and s2.load("random_search") == {"j": [1.5, 2.0]}
    with pytest.raises(ConfigError, match=r"other settings \(lr\)"):
        tn.RunStore(str(tmp_path), {"iters": 3, "lr": 0.1})
    (tmp_path / "stages" / "heldout.json").write_text("{ half")
    with pytest.raises(ConfigError, match="heldout.json: corrupt"):
        s2.load("heldout")
    # late settings (read by the last stages alone) may change on a resume, at the top level and in "cfg",
    # also against a file written with them; the others may not
    d = tmp_path / "late"
    tn.RunStore(str(d), {"cfg": {"iters": 3, "val_states": 9}, "heldout_trials": 6, "lr": 0.05})
    s3 = tn.RunStore(str(d), {"cfg": {"iters": 3, "val_states": 128}, "heldout_trials": 128, "lr": 0.05},
                     late=("val_states", "heldout_trials"))
    assert s3.resumed
    with pytest.raises(ConfigError, match=r"other settings \(cfg\)"):
        tn.RunStore(str(d), {"cfg": {"iters": 4, "val_states": 128}, "heldout_trials": 128, "lr": 0.05},
                    late=("val_states", "heldout_trials"))


def test_a_run_begun_before_the_es_objective_flag_resumes_and_a_whole_trial_run_is_told_apart(tmp_path):
    """train.tune pins every flag but the output and the diagnostic ones; a settings file that predates
    --es-objective and --es-iters compares as holding their defaults (ADDED_DEFAULTS, `RunStore(defaults=)`): that
    run resumes under the defaults, and --es-objective trial on it is refused; a run begun with trial records it
    and is refused under the defaults."""
    from train import tune

    cfg = dict(tune.FULL)
    # flags added after --es-objective
    rs_defaults = {"es_lr": None, "rs_objective": "segment", "rs_trials": 128, "population_set": "gradient"}
    flags = {"out": "x", "lr": 0.05, "es_objective": "segment", "es_iters": None, "diagnose": False, **rs_defaults}
    seg = tune.stored_settings(cfg, flags)
    assert seg == {"cfg": cfg, "lr": 0.05, "es_objective": "segment", "es_iters": None, **rs_defaults}
    trial = tune.stored_settings(cfg, {**flags, "es_objective": "trial", "es_iters": 12})
    assert trial["es_objective"] == "trial" and trial["es_iters"] == 12
    old = tmp_path / "old"
    tn.RunStore(str(old), {"cfg": cfg, "lr": 0.05})  # the file an older run wrote
    assert tn.RunStore(str(old), seg, defaults=tune.ADDED_DEFAULTS).resumed
    with pytest.raises(ConfigError, match="es_iters, es_objective"):
        tn.RunStore(str(old), trial, defaults=tune.ADDED_DEFAULTS)
    new = tmp_path / "new"
    tn.RunStore(str(new), trial, defaults=tune.ADDED_DEFAULTS)
    with pytest.raises(ConfigError, match="es_iters, es_objective"):
        tn.RunStore(str(new), seg, defaults=tune.ADDED_DEFAULTS)
    assert tn.RunStore(str(new), trial, defaults=tune.ADDED_DEFAULTS).resumed
    # a whole-trial ES run stored before --es-lr, --rs-objective, --rs-trials resumes under their defaults only
    before = tmp_path / "before_rs"
    tn.RunStore(str(before), {k: v for k, v in trial.items() if k not in rs_defaults})
    assert tn.RunStore(str(before), trial, defaults=tune.ADDED_DEFAULTS).resumed
    with pytest.raises(ConfigError, match="rs_objective"):
        tn.RunStore(str(before), {**trial, "rs_objective": "trial"}, defaults=tune.ADDED_DEFAULTS)


def test_check_states_round_trip_onto_a_template_and_refuse_another_structure(tmp_path):
    tree = {"q": jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3), "n": jnp.asarray([1, 2], jnp.int32)}
    path = str(tmp_path / "s.npz")
    tn.save_states(path, tree)
    back = tn.load_states(path, tree)
    np.testing.assert_array_equal(np.asarray(back["q"]), np.asarray(tree["q"]))
    assert back["n"].dtype == jnp.int32
    with pytest.raises(ConfigError, match=r"array 1 has shape \(2, 3\), the states here \(3, 2\)"):
        tn.load_states(path, {"q": jnp.zeros((3, 2)), "n": jnp.zeros(2, jnp.int32)})
    with pytest.raises(ConfigError, match="2 arrays, the states here have 3"):
        tn.load_states(path, {"q": tree["q"], "n": tree["n"], "m": tree["n"]})


def test_sensitivity_cli_refuses_bad_factors(tmp_path):
    from eval import sensitivity

    with pytest.raises(ValueError, match="every factor must be > 0"):
        sensitivity.main(["--out", str(tmp_path / "o"), "--factors", "0,1.5"])


def test_evaluate_and_export_refuse_a_tuned_directory_without_tune_json(tmp_path):
    from eval import evaluate, export

    with pytest.raises(ConfigError, match="no tune.json"):
        evaluate.main(["--out", str(tmp_path / "o"), "--params", str(tmp_path / "none")])
    with pytest.raises(ConfigError, match="no tune.json"):
        export.main(["--out", str(tmp_path / "o"), "--tuned", str(tmp_path / "none")])
    assert not (tmp_path / "o").exists()


def test_baseline_sweep_keeps_the_best_success_then_the_lower_peak_force():
    """train.tune_baselines' rule by hand (highest success rate; ties: lower mean f_peak), and the
    shipped baseline_params.json is that rule's choice on the committed sweep it came from."""
    from train.tune_baselines import choose

    rows = [{"baseline": b, "value": v, "success_rate": s, "f_peak": f}
            for b, v, s, f in [("FOG", 0.5, 0.9, 30.0), ("FOG", 1.0, 0.95, 40.0), ("FOG", 2.0, 0.95, 35.0),
                               ("FASC", 0.2, 0.8, 20.0), ("FASC", 0.9, 0.8, 19.0),
                               ("MSC-w/o-UA", 0.4, 0.7, 25.0), ("MSC-w/o-UA", 0.9, 0.6, 10.0)]]
    assert choose(rows) == {"FOG": 2.0, "FASC": 0.9, "MSC-w/o-UA": 0.4}
    with pytest.raises(ValueError, match="FASC"):
        choose([r for r in rows if r["baseline"] != "FASC"])
    import glob

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(sh.BASELINE_PARAMS_JSON) as f:
        shipped = json.load(f)
    # the committed sweep the shipped values came from: the one whose candidates' success rates they record
    sweeps = []
    for path in sorted(glob.glob(os.path.join(root, "eval", "results", "tune_baselines_*", "sweep.json"))):
        with open(path) as f:
            sw = json.load(f)
        if {f"{r['baseline']}={r['value']}": r["success_rate"] for r in sw["candidates"]} == shipped["success_rates"]:
            sweeps.append(sw)
    assert len(sweeps) == 1, "baseline_params.json matches no committed sweep (eval/results/tune_baselines_*/)"
    sweep = sweeps[0]
    chosen = choose(sweep["candidates"])
    assert sweep["chosen"] == chosen
    assert shipped["fog_gain"] == chosen["FOG"]
    assert shipped["alpha_const"] == {"FASC": chosen["FASC"], "MSC-w/o-UA": chosen["MSC-w/o-UA"]}


def test_baseline_sweep_covers_the_whole_authority_range_and_refuses_a_bad_course(tmp_path):
    """The sweep's candidates: constant authority 0 (robot only) to 1 (human only) by 0.1 for FASC and
    MSC-w/o-UA (below the adaptive law's alpha_min too), FOG's gains up to the calibrated world's 2.5 and
    beyond; a bad --course knob is refused before anything runs."""
    from train import tune_baselines as tb
    from uasc_jax.config import ConfigError

    cands = tb.candidates()
    for name in ("FASC", "MSC-w/o-UA"):
        assert [v for b, v, _ in cands if b == name] == pytest.approx([0.1 * i for i in range(11)])
    assert {2.5, 3.0} <= {v for b, v, _ in cands if b == "FOG"}
    with pytest.raises(ConfigError, match="unknown knob 'mud'"):
        tb.main(["--out", str(tmp_path / "o"), "--course", "mud=1"])
    assert not (tmp_path / "o").exists()


def test_heldout_summary_judges_tuned_against_nominal_by_hand():
    """tuning.heldout_summary: means over trials with their bootstrap interval, and the paired difference of
    the tuned sets to nominal: a set 0.1 lower on every trial differs by exactly -0.1 ([-0.1, -0.1]); one that
    is lower on some trials and higher on others by the same amount straddles zero; unequal trials refused.
    The committed quick tuning's per-trial J gives the summary its `_summary` line prints."""
    from train import tune
    from uasc_jax import tuning as tn

    nom = np.array([1.2, 1.5, 1.4, 1.6, 1.3, 1.45])
    hs = tn.heldout_summary({"nominal": nom, "gradient": nom - 0.1, "es": nom + np.array([0.1, -0.1] * 3)})
    assert hs["nominal"]["mean"] == pytest.approx(nom.mean()) and hs["nominal"]["n"] == 6
    lo, hi = hs["nominal"]["ci"]
    assert lo < nom.mean() < hi
    d = hs["gradient_minus_nominal"]
    assert d["diff"] == pytest.approx(-0.1) and d["ci"] == [pytest.approx(-0.1), pytest.approx(-0.1)]
    e = hs["es_minus_nominal"]
    assert e["diff"] == pytest.approx(0.0, abs=1e-12) and e["ci"][0] < 0 < e["ci"][1]
    with pytest.raises(ValueError, match="same trials"):
        tn.heldout_summary({"nominal": nom, "gradient": nom[:3]})
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "eval", "results", "tune_cpu_quick", "tune.json")) as f:
        r = json.load(f)
    r["heldout_summary"] = tn.heldout_summary(r["heldout_per_trial"])
    n = len(r["heldout_per_trial"]["nominal"])
    assert r["heldout_summary"]["nominal"]["mean"] == pytest.approx(r["objective_nominal_heldout"])
    g = r["heldout_summary"]["gradient_minus_nominal"]
    assert (f"held-out J gradient minus nominal: {g['diff']:+.4f} [{g['ci'][0]:+.4f}, {g['ci'][1]:+.4f}] ({n} trials)"
            in tune._summary(r))


def test_gradient_with_state_tangents_is_the_plain_gradient():
    """`rollout.value_and_grad_with_state_tangents` on two nested scans whose carry starts without tangents
    (a dict state with an integer step counter; positions counted as JAX's argnums): the value and the
    parameter gradient equal `jax.value_and_grad`'s, the state's gradient is not returned, and position 0
    (the differentiated argument) is refused as a state. (What it saves, the scans' fixpoint
    passes in the trace, is measured in its docstring, not here.)"""
    from uasc_jax.rollout import value_and_grad_with_state_tangents

    def fun(theta, state):
        def inner(c, _):
            x, k = c
            return (jnp.tanh(x * theta[0] + theta[1]), k + 1), None

        def outer(c, _):
            c2, _ = jax.lax.scan(inner, c, None, 3)
            return c2, c2[0].sum()

        (x, k), ys = jax.lax.scan(outer, (state["x"], state["k"]), None, 4)
        return jnp.sum(ys) + jnp.sum(x ** 2) + 0.0 * k

    theta = jnp.asarray([0.7, -0.2])
    state = {"x": jnp.asarray([0.5, -1.0, 2.0]), "k": jnp.asarray(0)}
    v0, g0 = jax.value_and_grad(fun)(theta, state)
    v1, g1 = jax.jit(value_and_grad_with_state_tangents(fun, (1,)))(theta, state)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-6)
    assert np.asarray(g1).shape == theta.shape
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), rtol=1e-5, atol=1e-7)
    assert np.abs(np.asarray(g0)).sum() > 0
    with pytest.raises(ValueError, match="argument 0"):
        value_and_grad_with_state_tangents(fun, (0,))


def test_reverse_mode_function_compiled_beside_the_caller_is_the_batched_gradient():
    """`train.tune.reverse_mode_function`: its compile runs in a thread from an example batch while the caller
    goes on; warm() returns the seconds it took, the later call on those shapes uses it (no new compile:
    far under the compile's time), and its values and gradients are each environment's `jax.value_and_grad`
    with the model along its batch axis; an example the objective cannot take is re-raised by warm()."""
    from train.tune import reverse_mode_function

    def objective(theta, m, es, cs):
        def step(c, _):
            return jnp.tanh(c * theta[0] + m["w"] * theta[1]) + cs, c.sum()

        x, ys = jax.lax.scan(step, es, None, 5)
        return jnp.sum(ys) + jnp.sum(x ** 2) + m["shared"] * theta[0]

    n = 3
    theta = jnp.asarray([[0.7, -0.2], [0.1, 0.4], [-0.3, 0.9]])
    m = {"w": jnp.asarray([1.0, 2.0, -1.0]), "shared": jnp.asarray(0.5)}
    axes = {"w": 0, "shared": None}
    es = jnp.asarray([[0.5, -1.0], [2.0, 0.1], [0.0, 0.3]])
    cs = jnp.asarray([0.1, -0.2, 0.3])
    if len(jax.devices()) > 1:
        pytest.skip("on several devices vg compiles at its first call (nothing is started beside the caller)")
    t0 = time.perf_counter()
    vg, warm = reverse_mode_function(objective, axes, (theta, m, es, cs))
    returned_s = time.perf_counter() - t0
    lower_s, compile_s, lowered = warm()
    assert 0 < lower_s <= compile_s
    assert len(lowered.as_text()) > 1000  # the lowered program's StableHLO text: a scan and its transpose
    assert returned_s < 0.5 * compile_s  # the caller went on while the thread traced and compiled
    t = time.perf_counter()
    j, g = vg(theta, m, es, cs)
    np.asarray(g)
    assert time.perf_counter() - t < max(0.5 * compile_s, 0.05)
    for e in range(n):
        m_e = {"w": m["w"][e], "shared": m["shared"]}
        v0, g0 = jax.value_and_grad(objective)(theta[e], m_e, es[e], cs[e])
        np.testing.assert_allclose(float(j[e]), float(v0), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(g[e]), np.asarray(g0), rtol=1e-5, atol=1e-7)
    _, warm_bad = reverse_mode_function(objective, axes, (theta, {"w": m["w"][:2], "shared": m["shared"]}, es, cs))
    with pytest.raises(ValueError, match="inconsistent sizes"):
        warm_bad()


def test_compile_report_writes_the_trace_and_xla_seconds(tmp_path):
    """`train.tune --compile-only`'s report: XLA's seconds are the executable's minus the lowering's, the
    program size and the XLA flags of the process are recorded; on several devices (no compile started
    beside the caller) it refuses rather than report nothing."""
    from types import SimpleNamespace

    from train.tune import _compile_report

    lowered = SimpleNamespace(as_text=lambda: "x" * 12345)  # the size is the lowered program's text length
    rc = _compile_report(str(tmp_path), ["--out", str(tmp_path), "--compile-only"], lambda: (96.4, 530.0, lowered),
                         256, "tick", time.time())
    assert rc == 0
    r = json.loads((tmp_path / "compile.json").read_text())
    assert (r["lower_s"], r["xla_s"], r["total_s"]) == (96.4, 433.6, 530.0)
    assert r["stablehlo_chars"] == 12345 and r["envs"] == 256 and r["remat"] == "tick"
    assert r["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    assert r["meta"]["command"].endswith("--compile-only")
    with pytest.raises(ValueError, match="several devices"):
        _compile_report(str(tmp_path), [], lambda: None, 256, "none", time.time())


def test_take_envs_gathers_batched_leaves_along_their_axes_and_leaves_the_rest():
    tree = {"a": jnp.arange(12.0).reshape(4, 3), "b": jnp.arange(8).reshape(2, 4), "c": np.arange(4.0),
            "d": jnp.ones(5)}
    axes = {"a": 0, "b": 1, "c": 0, "d": None}
    got = tn.take_envs(tree, [3, 0, 3], axes)
    np.testing.assert_array_equal(np.asarray(got["a"]), np.arange(12.0).reshape(4, 3)[[3, 0, 3]])
    np.testing.assert_array_equal(np.asarray(got["b"]), np.arange(8).reshape(2, 4)[:, [3, 0, 3]])
    assert isinstance(got["c"], np.ndarray) and got["c"].tolist() == [3.0, 0.0, 3.0]
    assert got["d"] is tree["d"] and got["b"].dtype == tree["b"].dtype
    whole = tn.take_envs({"x": jnp.arange(4.0), "y": jnp.arange(8.0).reshape(4, 2)}, [1])  # every leaf on axis 0
    assert whole["x"].tolist() == [1.0] and whole["y"].tolist() == [[2.0, 3.0]]
