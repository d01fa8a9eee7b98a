"""Intent model, confidence (eqs. 7-16), training, checkpoints and the shipped defaults.

Everything here except the regenerated episodes (one compile) runs without MJX: the training tests
reuse the shipped held-out episodes (operator 8 as training data, the others as validation).
"""

import dataclasses
import json
import math
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasc_jax.config import ConfigError
from uasc_jax.envs.sensors import BRANCHES, OBS_DIM
from uasc_jax.intent_data import DataConfig, IntentData
from uasc_jax.models import checkpoint as ck
from uasc_jax.models import confidence as cf
from uasc_jax.models.intent import (
    WINDOW,
    IntentNet,
    count_params,
    embed_in_full,
    ensemble_apply,
    ensemble_from_gate_inputs,
    ensemble_gate_inputs,
    init_ensemble,
)
from uasc_jax.models.training import StaleCheckpointError, TrainConfig, evaluate_model, fit

HELDOUT = os.path.join(ck.DEFAULTS_DIR, "heldout.npz")


@pytest.fixture(scope="module")
def heldout():
    return IntentData.load(HELDOUT)


def test_parameter_shapes_are_the_papers():
    """Three encoders of two 32-unit layers, a 64-unit GRU over the 96 fused features, heads 1/1/5."""
    p = init_ensemble(IntentNet(), jax.random.PRNGKey(0), 1)
    shp = jax.tree_util.tree_map(lambda x: x.shape[1:], p)
    for enc, branch in (("phi_f", "force"), ("phi_m", "motion"), ("phi_c", "context")):
        lo, hi = BRANCHES[branch]
        assert shp[enc]["fc1"]["kernel"] == (hi - lo, 32)
        assert shp[enc]["fc2"]["kernel"] == (32, 32)
    gru = shp["GRUCell_0"]
    for g in ("ir", "iz", "in"):
        assert gru[g]["kernel"] == (96, 64)
    for g in ("hr", "hz", "hn"):
        assert gru[g]["kernel"] == (64, 64)
    assert shp["head_v"]["kernel"] == (64, 1) and shp["head_w"]["kernel"] == (64, 1)
    assert shp["head_mu"]["kernel"] == (64, 5)
    # the ablations drop encoders and shrink only the GRU input
    pf = init_ensemble(IntentNet(modalities=("force",)), jax.random.PRNGKey(0), 1)
    assert set(pf) == {"phi_f", "GRUCell_0", "head_v", "head_w", "head_mu"}
    assert pf["GRUCell_0"]["ir"]["kernel"].shape[1:] == (32, 64)
    assert count_params(p) == 35_527


def test_ensemble_is_one_vmapped_call_equal_to_members():
    net = IntentNet()
    p = init_ensemble(net, jax.random.PRNGKey(1), 3)
    x = jax.random.normal(jax.random.PRNGKey(2), (4, WINDOW, OBS_DIM))
    v, w, logits = ensemble_apply(net, p, x)
    assert v.shape == (3, 4) and logits.shape == (3, 4, 5)
    for i in range(3):
        vi, wi, li = net.apply({"params": jax.tree_util.tree_map(lambda a: a[i], p)}, x)
        np.testing.assert_allclose(v[i], vi, atol=1e-5)
        np.testing.assert_allclose(w[i], wi, atol=1e-5)
        np.testing.assert_allclose(logits[i], li, atol=1e-5)
    assert not np.allclose(v[0], v[1])  # members differ (independent initialisation)
    with pytest.raises(ValueError, match="features"):
        net.apply({"params": jax.tree_util.tree_map(lambda a: a[0], p)}, jnp.zeros((1, WINDOW, 5)))


def test_ablation_networks_embed_exactly_in_the_full_structure():
    """The Table III variants' ensembles, embedded in the full network's parameter structure (one
    compiled rollout for every configuration), give the variants' own outputs; the inputs an
    ablation drops have no effect on the embedded network either."""
    full = IntentNet()
    ref = jax.tree_util.tree_structure(init_ensemble(full, jax.random.PRNGKey(0), 5))
    x = jax.random.normal(jax.random.PRNGKey(3), (6, WINDOW, OBS_DIM))
    for variant, mods in (("force_only", ("force",)), ("force_motion", ("force", "motion"))):
        own = init_ensemble(IntentNet(modalities=mods), jax.random.PRNGKey(4), 5)
        emb = embed_in_full(own, variant)
        assert jax.tree_util.tree_structure(emb) == ref
        want = ensemble_apply(IntentNet(modalities=mods), own, x)
        got = ensemble_apply(full, emb, x)
        for a, b in zip(want, got):
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)
        # the dropped branches' inputs changed: the embedded outputs are unchanged
        lo = BRANCHES[mods[-1]][1]
        x2 = x.at[..., lo:].set(jax.random.normal(jax.random.PRNGKey(5), x[..., lo:].shape) * 10)
        for a, b in zip(got, ensemble_apply(full, emb, x2)):
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)
    p = init_ensemble(full, jax.random.PRNGKey(6), 2)
    assert embed_in_full(p, "full") is p
    with pytest.raises(ConfigError, match="variant"):
        embed_in_full(p, "force_and_magic")


def test_gate_input_split_equals_the_network():
    """The controller's split of the network (per-sample encoders and GRU input transforms, buffered;
    the recurrence and heads per tick) computes IntentNet's function, for the shipped full ensemble
    and for a variant with its own modalities, jitted as in the closed loop."""
    x = 2.0 * jax.random.normal(jax.random.PRNGKey(7), (4, WINDOW, OBS_DIM))
    for variant in ("full", "force_only"):
        model = ck.load_default(variant)
        net = model.net

        @jax.jit
        def split(win, start):
            gi = jax.vmap(lambda o: ensemble_gate_inputs(model.params, o, net.modalities))(win)  # [W, E, 3, H]
            xb = jnp.moveaxis(gi, 0, 1)  # [E, W, 3, H], oldest first
            ring = jnp.roll(xb, start, axis=1)  # the controller's ring buffer: the oldest sample at slot `start`
            return ensemble_from_gate_inputs(model.params, xb), ensemble_from_gate_inputs(model.params, ring, start)

        want = jax.jit(lambda w: ensemble_apply(net, model.params, w))(x)
        got, got_ring = jax.vmap(split)(x, jnp.asarray([0, 5, 11, WINDOW - 1]))  # [B, E] -> compare as [E, B]
        for a, b, c in zip(want, got, got_ring):
            np.testing.assert_allclose(np.moveaxis(np.asarray(b), 0, 1), a, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(np.moveaxis(np.asarray(c), 0, 1), a, rtol=1e-5, atol=1e-5)
        assert float(jnp.max(jnp.abs(want[0]))) > 0.05  # not a trivially zero network


def test_confidence_by_hand():
    p = cf.confidence_params(lambda_h=0.8, lambda_sigma=10.0)
    uniform = jnp.full(5, 0.2)
    onehot = jnp.array([1.0, 0, 0, 0, 0])
    assert float(cf.maneuver_entropy(uniform)) == pytest.approx(math.log(5), rel=1e-6)  # eq. (14)
    assert float(cf.maneuver_entropy(onehot)) == 0.0
    # eq. (15): members predict v = 0.1, 0.3 and w = 0, 0 -> var(v) = 0.01, var(w) = 0 -> 0.005
    s2 = cf.ensemble_variance(jnp.array([0.1, 0.3]), jnp.array([0.0, 0.0]))
    assert float(s2) == pytest.approx(0.005, rel=1e-5)
    # eq. (16)
    assert float(cf.confidence(p, uniform, jnp.asarray(0.0))) == pytest.approx(0.2, rel=1e-5)
    assert float(cf.confidence(p, onehot, s2)) == pytest.approx(1 - 10 * 0.005, rel=1e-5)
    assert float(cf.confidence(p, uniform, jnp.asarray(1.0))) == 0.0  # clipped
    mu2 = jnp.array([0.5, 0.5, 0, 0, 0])
    assert float(cf.confidence(p, mu2, jnp.asarray(0.0))) == pytest.approx(1 - 0.8 * math.log(2) / math.log(5), rel=1e-5)


def test_shipped_defaults_reproduce_their_recorded_heldout_metrics(heldout):
    for variant in ("full", "force_motion", "force_only"):
        model = ck.load_default(variant)
        m = evaluate_model(model, heldout, "test")
        rec = model.info["test_metrics"]
        assert m["n_samples"] == rec["n_samples"]
        for k in ("acc_mu", "e_v", "e_omega", "gamma_ambiguous_mean", "gamma_steady_mean"):
            assert m[k] == pytest.approx(rec[k], abs=1e-3), (variant, k)


def test_shipped_force_only_model_meets_table3():
    """Table III calibration: force only 79.3 +- 4 on the held-out operators."""
    fo = ck.load_default("force_only").info["test_metrics"]
    assert abs(fo["acc_mu"] - 79.3) <= 4.0, fo["acc_mu"]


def test_shipped_defaults_meet_the_targets(heldout):
    """Table III calibration (force + motion 86.5 +- 4 on the held-out operators; force only: the test
    above), the full model above force + motion and clear of the simple baselines, informative
    confidence, and the time the shipped data and training took."""
    full = ck.load_default("full").info["report"]
    fm = ck.load_default("force_motion").info["test_metrics"]
    assert abs(fm["acc_mu"] - 86.5) <= 4.0
    assert full["acc_mu"] > fm["acc_mu"]
    rules = [b["acc_mu"] for b in full["baselines"].values() if b["acc_mu"] is not None]
    assert full["acc_mu"] >= max(rules) + 8.0
    assert full["baselines"]["waist_speed"]["e_v"] >= 1.3 * full["e_v"]
    assert full["gamma_ambiguous_mean"] <= 0.8 * full["gamma_steady_mean"]
    assert full["acc_confident_half"] > full["acc_unconfident_half"]
    assert set(full["ood"]["baselines"]) == set(full["baselines"]) and full["ood"]["n_samples"] > 0
    infos = [ck.load_default(v).info for v in ("full", "force_motion", "force_only")]
    assert sum(i["timing_s"]["data"] + i["timing_s"]["train"] for i in infos) <= 20 * 60
    assert len({i["data_fingerprint"] for i in infos}) == 1
    assert set(np.unique(heldout.operator)) == {8, 9} | set(range(10, 20))


def test_heldout_report_has_baselines_and_every_ood_group(heldout):
    from uasc_jax.envs.population import OOD_GROUPS
    from uasc_jax.models.training import heldout_report

    rep = heldout_report(ck.load_default("full"), heldout)
    assert set(rep["baselines"]) == {"rule_waist_velocity", "rule_force_direction", "waist_speed", "constant"}
    groups = rep["ood"]["groups"]
    assert set(groups) == {g for g, _ in OOD_GROUPS}
    assert sorted(o for g in groups.values() for o in g["operators"]) == list(range(10, 20))
    # the groups partition the OOD windows: their steady accuracies average to the whole set's
    assert min(g["acc_mu"] for g in groups.values()) <= rep["ood"]["acc_mu"] <= max(g["acc_mu"] for g in groups.values())


@pytest.fixture(scope="module")
def regenerated():
    """A few held-out and OOD episodes simulated afresh with today's code (one compile)."""
    from uasc_jax.intent_data import data_config_from, generate, heldout_rows

    info = ck.load_default("full").info
    cfg = dataclasses.replace(data_config_from(info["data_config"]), batch_envs=N_FRESH)
    rows = heldout_rows(cfg)
    pick = np.linspace(0, len(rows) - 1, N_FRESH).round().astype(int)
    return pick, generate(cfg, episodes=rows[pick])


N_FRESH = 8


def test_generate_closed_loop_episodes(regenerated):
    """Closed-loop data generation: shapes, per-sample labels, the splits, the operator pushing."""
    from uasc_jax.intent_data import SPLITS

    _, data = regenerated
    assert data.obs.shape == (N_FRESH, 400, OBS_DIM) and data.maneuver.shape == (N_FRESH, 400)
    assert np.isfinite(data.obs[data.valid]).all() and data.valid.mean() > 0.95
    assert set(data.split) <= {SPLITS.index("test"), SPLITS.index("ood")}
    assert data.ambiguous[:, :20].all()  # every trial starts standing
    # trials change maneuver within the episode
    assert np.mean([len(np.unique(m)) > 1 for m in data.maneuver]) > 0.5
    assert (np.abs(data.obs[:, 100:, :3]).max(axis=(1, 2)) > 5.0).all()  # the operator pushes/pulls


def test_shipped_models_are_not_stale(heldout, regenerated):
    """Today's code regenerates some shipped held-out episodes: the full model must score within
    3 points of its accuracy on the shipped copies, so a change to the operator, sensors or
    locomotion that makes the shipped models stale fails here (the data fingerprint in model.json
    says whether the generating code changed at all; eval.intent warns about that)."""
    from uasc_jax.intent_data import data_config_from, data_fingerprint

    pick, fresh = regenerated
    model = ck.load_default("full")
    stored = heldout.subset(pick)
    m_fresh, m_stored = _steady_acc(model, fresh), _steady_acc(model, stored)
    same_code = model.info["data_fingerprint"] == data_fingerprint(data_config_from(model.info["data_config"]))
    assert abs(m_fresh - m_stored) <= 3.0, (
        f"full model: {m_fresh:.1f} % on regenerated vs {m_stored:.1f} % on shipped episodes "
        f"(data code {'unchanged' if same_code else 'changed'} since training): regenerate the defaults "
        "with scripts/train_intent_defaults.sh")
    # the same episodes: schedules and labels come from each episode's own key and seed
    np.testing.assert_array_equal(fresh.operator, stored.operator)
    if same_code:
        np.testing.assert_array_equal(fresh.maneuver, stored.maneuver)
        np.testing.assert_array_equal(fresh.ambiguous, stored.ambiguous)


def _steady_acc(model, data):
    """acc_mu over every window of `data`, whatever its split."""
    d = data.subset(np.arange(len(data.split)))
    d.split = np.zeros_like(d.split)
    return evaluate_model(model, d, "train")["acc_mu"]


def test_predict_rejects_bad_windows():
    model = ck.load_default("full")
    with pytest.raises(ValueError, match="shape"):
        model.predict(jnp.zeros((2, 8, OBS_DIM)))
    x = jnp.zeros((2, WINDOW, OBS_DIM)).at[0, 3, 1].set(jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        model.predict(x)
    v, w, mu, g = model.predict(jnp.zeros((2, WINDOW, OBS_DIM)))
    assert mu.shape == (2, 5) and np.allclose(mu.sum(-1), 1, atol=1e-5) and ((g >= 0) & (g <= 1)).all()


def test_checkpoint_errors_name_the_problem(tmp_path):
    with pytest.raises(ck.CheckpointError, match="model.json"):
        ck.load_model(str(tmp_path / "nope"))
    d = tmp_path / "m"
    shutil.copytree(ck.default_model_dir("force_only"), d)
    (d / "model.json").write_text("{not json")
    with pytest.raises(ck.CheckpointError, match="malformed"):
        ck.load_model(str(d))
    shutil.rmtree(d)
    shutil.copytree(ck.default_model_dir("force_only"), d)
    shutil.rmtree(d / "params")
    with pytest.raises(ck.CheckpointError, match="parameters"):
        ck.load_model(str(d))
    with pytest.raises(ConfigError, match="variant"):
        ck.default_model_dir("telepathy")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        IntentData.load(str(bad))
    with pytest.raises(ConfigError, match="reps"):
        DataConfig(reps=0)
    with pytest.raises(ConfigError, match="variant"):
        TrainConfig(variant="telepathy")


def _as_train_val(heldout: IntentData) -> IntentData:
    d = heldout.subset(heldout.driver == 0)  # the walker episodes: a small training set
    d.split = np.where(d.operator == 8, 0, 1).astype(d.split.dtype)
    return d


class _Stop(Exception):
    pass


def test_training_learns_is_deterministic_and_resumes(heldout, tmp_path):
    data = _as_train_val(heldout)
    cfg = TrainConfig(members=2, epochs=3, batch=128, seed=3)
    ref = fit(data, cfg, stride=4)
    assert ref.history[-1]["train_ce"] < ref.history[0]["train_ce"]
    assert ref.history[-1]["val_acc_mu"] > 60.0  # five classes: chance is 20 %

    def stop_after_two(ep, n, rec):
        if ep == 2:
            raise _Stop

    with pytest.raises(_Stop):
        fit(data, cfg, stride=4, ckpt_dir=str(tmp_path / "ckpt"), progress=stop_after_two)
    resumed = fit(data, cfg, stride=4, ckpt_dir=str(tmp_path / "ckpt"))
    assert [r["epoch"] for r in resumed.history] == [0, 1, 2]
    # a finished checkpoint of other settings or other data is refused, not returned as this run's model
    with pytest.raises(StaleCheckpointError, match="other data or training settings"):
        fit(data, dataclasses.replace(cfg, seed=4), stride=4, ckpt_dir=str(tmp_path / "ckpt"))
    other = dataclasses.replace(data, v_d=data.v_d + 0.01)
    with pytest.raises(StaleCheckpointError, match="other data or training settings"):
        fit(other, cfg, stride=4, ckpt_dir=str(tmp_path / "ckpt"))
    for a, b in zip(jax.tree_util.tree_leaves(ref.params), jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    # save / load round trip gives the same predictions
    model = ck.IntentModel(variant="full", params=ref.params, norm=ref.norm, info={"note": "test"})
    ck.save_model(str(tmp_path / "model"), model)
    back = ck.load_model(str(tmp_path / "model"))
    x = jnp.asarray(heldout.obs[0, 100:116])[None]
    for a, b in zip(model.predict(x), back.predict(x)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert json.loads((tmp_path / "model" / "model.json").read_text())["note"] == "test"


def test_heading_augmentation_turns_windows_in_raw_units(heldout):
    """training.turn_windows: p = 0 is the identity; p = 1 turns each window by one angle within
    +-max_deg (recovered from the raw force pair), the padded samples stay as they are."""
    from uasc_jax.envs.sensors import normalize, turn_body
    from uasc_jax.models.training import train_norm_stats, turn_windows

    data = _as_train_val(heldout)
    norm = train_norm_stats(data)
    raw = jnp.asarray(heldout.obs[:8, 100:100 + WINDOW]).at[0, :3].set(0.0)  # three padded samples
    x = normalize(norm, raw)  # as to_device: invalid samples zero in raw units
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(turn_windows(norm, x, key, 10.0, 0.0), x)
    y = turn_windows(norm, x, key, 10.0, 1.0)
    np.testing.assert_array_equal(y[0, :3], x[0, :3])
    back = y * norm.std + norm.mean
    ang = jnp.arctan2(raw[..., 1], raw[..., 0]) - jnp.arctan2(back[..., 1], back[..., 0])  # = theta per window
    ang = (ang[:, 3:] + jnp.pi) % (2 * jnp.pi) - jnp.pi
    assert float(jnp.abs(ang - ang[:, :1]).max()) < 1e-3  # one angle over the window
    assert 0 < float(jnp.abs(ang).max()) <= np.radians(10.0) + 1e-4
    theta = ang[:, 0]
    np.testing.assert_allclose(back[:, 3:], turn_body(raw, theta[:, None])[:, 3:], atol=2e-3)
    with pytest.raises(ConfigError, match="heading_aug_deg"):
        TrainConfig(heading_aug_deg=120.0)


def test_train_and_eval_commands(heldout, tmp_path):
    """train.train_intent on a small data file (no simulation), then eval.intent on its model."""
    from eval import intent as eval_intent
    from train import train_intent

    d = heldout.subset(heldout.driver == 0)  # the walker episodes: a small data file
    op9 = np.nonzero(d.operator == 9)[0]
    d.split = np.zeros_like(d.split)
    d.split[op9[::2]] = 1
    d.split[op9[1::2]] = 2
    d.save(str(tmp_path / "small.npz"))
    out = tmp_path / "run"
    argv = ["--out", str(out), "--data", str(tmp_path / "small.npz"), "--epochs", "1", "--members", "2",
            "--modalities", "force_motion"]
    assert train_intent.main(argv) == 0
    assert (out / "model" / "model.json").is_file() and (out / "curves.png").is_file()
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(out / "tb"))
    rec = json.loads((out / "intent.json").read_text())
    assert set(rec) >= {"acc_mu", "e_v", "e_omega", "confusion", "gamma_ambiguous_mean", "gamma_steady_mean",
                        "acc_confident_half", "acc_unconfident_half", "n_samples"}
    assert np.asarray(rec["confusion"]).shape == (5, 5)
    assert eval_intent.main(["--checkpoint", str(out / "model"), "--out", str(tmp_path / "ev"),
                             "--data", str(tmp_path / "small.npz")]) == 0
    back = json.loads((tmp_path / "ev" / "intent.json").read_text())
    assert back["acc_mu"] == pytest.approx(rec["acc_mu"], abs=1e-6)
    # rerunning the finished command resumes from its checkpoint and trains nothing more
    assert train_intent.main(argv) == 0
    assert len(open(out / "history.jsonl").read().splitlines()) == 1
    # the same directory on other data: the old checkpoint is set aside and the model trained afresh on it
    d.v_d = d.v_d + 0.01
    d.save(str(tmp_path / "small.npz"))
    assert train_intent.main(argv) == 0
    assert (out / "ckpt.stale").is_dir() and len(open(out / "history.jsonl").read().splitlines()) == 1
    assert json.loads((out / "intent.json").read_text())["e_v"] != rec["e_v"]


def test_course_episodes_cut_trials_and_split_by_operator():
    """intent_data.course_episodes: a 24 s trial is three 8 s episodes; an episode without a valid window
    (the robot down from the start of it) is dropped; test and OOD operators get their splits, training
    operators train or every val_every-th validation; the section is the episode's terrain."""
    import types

    from uasc_jax.config import SPLITS, TERRAINS
    from uasc_jax.intent_data import course_episodes

    B, T = 3, 1200
    rng = np.random.default_rng(0)
    fallen = np.zeros((B, T), bool)
    fallen[2, 500:] = True  # trial 2 falls at 10 s: its third episode (16-24 s) has no valid window
    lab = types.SimpleNamespace(v_d=rng.normal(size=(B, T)), w_d=rng.normal(size=(B, T)),
                                maneuver=rng.integers(0, 5, (B, T)), ambiguous=np.zeros((B, T), bool))
    rec = types.SimpleNamespace(obs=rng.normal(size=(B, T, OBS_DIM)), fallen=fallen, diverged=np.zeros((B, T), bool),
                                label=lab)
    cfg = DataConfig()
    out = course_episodes(rec, np.asarray([8, 12, 3]), np.asarray([0, 1, 4]), ("rough", "blocks", "rough"), cfg)
    assert out["obs"].shape == (8, 400, OBS_DIM) and out["trial"].tolist() == [0, 0, 0, 1, 1, 1, 2, 2]
    np.testing.assert_array_equal(out["obs"][4], rec.obs[1, 400:800])
    np.testing.assert_array_equal(out["maneuver"][7], lab.maneuver[2, 400:800])
    assert out["split"].tolist()[:6] == [SPLITS.index("test")] * 3 + [SPLITS.index("ood")] * 3
    # operator 3, scenario 4, trial 2: (3 + 4 + 2) % val_every (6) != 0 -> train
    assert out["split"].tolist()[6:] == [SPLITS.index("train")] * 2
    assert out["valid"][7, :100].all() and not out["valid"][7, 100:].any()
    assert out["terrain"].tolist() == [TERRAINS.index("rough")] * 3 + [TERRAINS.index("blocks")] * 3 + \
        [TERRAINS.index("rough")] * 2


def test_intent_data_seeds_are_neither_evaluation_nor_tuning_trials():
    from uasc_jax.config import ConfigError
    from uasc_jax.evaluation import protocol

    assert not set(protocol.INTENT_DATA_SEEDS) & set(protocol.TUNING_SEEDS)
    with pytest.raises(ConfigError, match="intent models' data seed"):
        protocol.run_configs(["Ours"], ["forward"], 1, seed=protocol.INTENT_DATA_SEEDS[0])
    with pytest.raises(ConfigError, match="not an intent data seed"):
        protocol.run_configs(["Ours"], ["forward"], 1, operators=(0,), seed=0, intent_data=True)
