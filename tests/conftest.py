"""Shared fixtures. A persistent compilation cache keeps re-runs fast; each compiled function is
built once per session (module/session-scoped fixtures)."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import pytest  # noqa: E402

from uasc_jax import _mjx  # noqa: E402, F401  (MJX without its optional-backend notice)

jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


@pytest.fixture(scope="session")
def flat_env():
    from uasc_jax.config import env_config
    from uasc_jax.envs.guidance_env import GuidanceEnv

    return GuidanceEnv(env_config(episode_s=3.0))
