"""Shared fixtures. A persistent compilation cache keeps re-runs fast; each compiled function is
built once per session (module/session-scoped fixtures)."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering (test_evaluation's video), before mujoco is imported

import jax  # noqa: E402
import pytest  # noqa: E402

from uasc_jax import _mjx  # noqa: E402, F401  (MJX without its optional-backend notice)

jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


from uasc_jax.cache import FAST_COMPILE, compile_fast  # noqa: E402, F401  (the tests' fast-compile helper)


@pytest.fixture(scope="session")
def flat_env():
    from uasc_jax.config import env_config
    from uasc_jax.envs.guidance_env import GuidanceEnv

    return GuidanceEnv(env_config(episode_s=3.0))


TRACE_S = 14.0  # the shared closed-loop trace: every method and the full-network variants, 14 s
TRACE_PULL = {"pull_n": 45.0, "pull_start_s": 4.0, "pull_s": 0.4}  # a lateral pull on top of the person
TRACE_VARIANTS = ("force_motion_context", "uncertainty_adaptation", "full")
PROBE_WEIGHTS = (0.05, 0.05, 0.10, 0.40, 0.40)  # Ours with other risk weights (a params_fn entry of the trace)


def trace_arguments():
    """(args, kwargs) of the trace's `protocol.run_configs` call (also the memo test's, test_evaluation)."""
    import jax.numpy as jnp

    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import scenarios as sc

    probe = ("probe", "Ours", None,
             lambda p: p.replace(auth=p.auth.replace(risk_weights=jnp.asarray(PROBE_WEIGHTS, jnp.float32))))
    return ((list(sh.METHODS) + list(TRACE_VARIANTS) + [probe], list(sc.SCENARIOS), 1, "heldout"),
            dict(seed=3, horizon_s=TRACE_S, env_overrides=dict(TRACE_PULL, record_qpos=True), record_inputs=True))


@pytest.fixture(scope="session")
def trace_results():
    """One compile for test_shared and test_evaluation: every Table II method and the Table III
    variants of the full network on every scenario (one held-out trial each, paired seeds), 14 s,
    with a 45 N lateral pull at 4 s, through the evaluation's own protocol runner; every tick's
    Algorithm 1 inputs are recorded too (the deployment runtime's replay, test_deploy). In the same
    batch, "probe": Ours with PROBE_WEIGHTS as its risk weights (a params_fn entry: weight vectors as a
    batch axis, as eval/sensitivity.py runs them). Records carry qpos (the video test, eval/render.py)."""
    from uasc_jax.control import shared as sh
    from uasc_jax.evaluation import protocol

    args, kwargs = trace_arguments()
    res = protocol.run_configs(*args, **kwargs)
    probe_res = res.pop("probe")
    return {"res": res, "probe": probe_res, "methods": sh.METHODS, "variants": TRACE_VARIANTS}


# Approximate seconds of each test group in a fresh clone under two workers (the SOLO_S tests' own
# durations from the fresh-clone suite at e2e4eca, 2026-12-24; GROUP_S the groups' sums of their slowest
# tests, 2026-12-17 at e6964f8, trace, test_faults, test_sharding and test_shared from the e2e4eca suite's
# 30 slowest; rounded):
# groups are handed out longest first (longest-processing-time scheduling keeps the two workers' ends
# close). Tests here by name compile alone (no compiled fixture shared with another test) and form their
# own group.
SOLO_S = {
    "test_closed_loop_gradient_wrt_risk_weights_lambda_gains_and_locomotion_gains_is_finite": 470,
    "test_benchmark_quick_runs_and_writes_json": 290,
    "test_rollout_gradient_wrt_controller_params_is_finite": 135,
    "test_locomotion_eval_short_run_forward_walks": 150,
    "test_stays_up_under_50n_lateral_handle_pulls_and_steps_with_them": 95,
}
GROUP_S = {"trace": 600, "test_intent": 420, "test_faults": 250, "test_sharding": 160, "test_env": 250,
           "test_model": 100, "test_shared": 100, "test_terrain_sensors": 60, "test_operator": 45, "test_authority": 40}


def _group(item) -> str:
    if "trace_results" in getattr(item, "fixturenames", ()):
        return "trace"
    name = getattr(item, "originalname", item.name)
    return name if name in SOLO_S else item.module.__name__.rsplit(".", 1)[-1]


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the marks
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (scripts/test.sh runs `-n 2 --dist loadgroup --no-loadscope-reorder`), each
    worker compiles its own functions, so tests that share a compiled fixture must share a worker: every
    test that uses the session's closed-loop trace (trace_results) is one group, the SOLO_S tests are
    groups of one, every other test is grouped by its module (its module-scoped fixtures are built once).
    Groups run longest first (stable: a group's tests keep their order)."""
    cost = {**GROUP_S, **SOLO_S}
    group = {id(it): _group(it) for it in items}
    items.sort(key=lambda it: -cost.get(group[id(it)], 0))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(group[id(item)]))
