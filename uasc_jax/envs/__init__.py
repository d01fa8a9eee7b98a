"""The world: robot model, terrain, operators, sensors, the batched environment."""

from uasc_jax import _mjx  # noqa: F401  (imports MJX with its optional-backend notice silenced)
