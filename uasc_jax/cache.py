"""Persistent XLA compilation cache (MJX compiles take tens of seconds on a 2-core CPU)."""

from __future__ import annotations

import os

import jax


def enable_compilation_cache(path: str | None = None) -> str:
    """Points JAX's persistent compilation cache at `path` ($UASC_JAX_CACHE or .jax_cache); every
    command-line entry point calls it first, so it also imports MJX quietly (`uasc_jax._mjx`)."""
    from uasc_jax import _mjx  # noqa: F401
    path = path or os.environ.get("UASC_JAX_CACHE", ".jax_cache")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    return path
