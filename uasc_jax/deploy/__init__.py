"""Deployment runtime: the exported shared controller in NumPy only (no jax, flax or mujoco), for the
50 Hz shared-control computer beside the Go2. See `runtime.SharedControlRuntime` and eval/export.py."""

from uasc_jax.deploy.runtime import ArtifactError, SharedControlRuntime

__all__ = ["SharedControlRuntime", "ArtifactError"]
