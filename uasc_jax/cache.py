"""Persistent XLA compilation cache (MJX compiles take tens of seconds on a 2-core CPU)."""

from __future__ import annotations

import os

import jax


def enable_compilation_cache(path: str | None = None) -> str:
    """Points JAX's persistent compilation cache at `path` ($UASC_JAX_CACHE or .jax_cache); every
    command-line entry point calls it first, so it also imports MJX quietly (`uasc_jax._mjx`)."""
    from uasc_jax import _mjx  # noqa: F401
    from uasc_jax.cli import commit

    commit()  # the commit results record: HEAD at the start of the run (cli.commit)
    path = path or os.environ.get("UASC_JAX_CACHE", ".jax_cache")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    return path


# XLA options for programs that run for a fraction of a second after a compile of a minute or more
# (the tests, `eval.benchmark --quick`): no backend optimisation, no expensive LLVM passes (20 % less
# compile time, measured on the stance-controller gradient: 86 s -> 63 s). Never for timings or results.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compile_fast(fn, *args):
    """fn (jitted here unless it is already) compiled for `args` with FAST_COMPILE."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    return jitted.lower(*args).compile(compiler_options=FAST_COMPILE)
