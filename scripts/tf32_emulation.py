"""TF32 matmuls emulated on the CPU (an H100's float32 dots at JAX's default precision): the library behind
`scripts/protocol_variants.py --emulate-tf32` and tests/test_precision.py (docs/gpu.md).

On an Ampere/Hopper GPU, JAX's DEFAULT matmul precision for float32 runs dots (`lax.dot_general`: jnp.dot,
matmul, einsum, flax Dense, MJX's linear algebra) on TF32 tensor cores: both operands rounded to a 10-bit
mantissa, products accumulated in float32. The CPU computes them in float32. `install()` replaces the CPU
lowering of `dot_general` by one that rounds float32 operands to TF32 (round to nearest even) before the
dot. It acts after every transformation, so the dots of derivatives (the robot-safe solver's gradient and
Hessian-vector products run in the forward pass) are rounded too, each dot as the GPU would execute it.
It overstates the GPU: XLA:GPU lowers small dots (matrix-vector, 3 x 3) to plain fused loops in float32,
and only the dots that go to cuBLAS or Triton GEMMs use TF32. Cholesky and triangular solves are not
touched (no dot_general).

    python scripts/protocol_variants.py --emulate-tf32 Ours FOG
    python scripts/protocol_variants.py --emulate-tf32 --tf32-only uasc_jax/ Ours   # the controller's dots only

`install(only=...)` rounds only the dots whose innermost frame outside JAX (the line that called jnp.dot,
`@`, einsum, or the line of the primal op a derivative's dot came from) is in a file whose path contains
one of the given substrings: `mujoco/mjx` is the physics, `uasc_jax/` the operator, sensors and controller; `control/wbc.py:165`
one line of a file. A dot whose own precision is HIGHEST (`precision=jax.lax.Precision.HIGHEST`) is never
rounded: the GPU computes it in float32 at any default.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
from jax._src import source_info_util
from jax._src.interpreters import mlir
from jax._src.lax import lax as _lax

_ORIG_LOWER = _lax._dot_general_lower


def round_tf32(x):
    """float32 x rounded to TF32's 10-bit mantissa (round to nearest, ties to even)."""
    b = jax.lax.bitcast_convert_type(x, jnp.uint32)
    b = (b + jnp.uint32(0xFFF) + ((b >> 13) & jnp.uint32(1))) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(b, jnp.float32)


def _origin(ctx) -> str:
    """'file:line' of the innermost frame outside JAX of the op being lowered ('' if unknown)."""
    frame = source_info_util.user_frame(ctx.traceback) if ctx.traceback is not None else None
    return "" if frame is None else f"{frame.file_name}:{frame.start_line}"


def _selected(origin: str) -> bool:
    """Whether `only` selects a dot from `origin`: an entry with ':LINE' names that line of a file (its path's
    tail), one without a part of the file's path."""
    file = origin.rpartition(":")[0]
    return any(origin.endswith(s) if ":" in s else s in file for s in _ONLY)


_ONLY: tuple[str, ...] = ()
COUNTS = {"rounded": 0, "kept": 0, "highest": 0}  # dot_general lowerings seen since install()


def _explicit_highest(precision) -> bool:
    """Whether a dot_general's own `precision` is HIGHEST for both operands (jnp.dot(..., precision=HIGHEST)):
    the GPU computes such a dot in float32 whatever the global default, so it is never rounded here."""
    ps = precision if isinstance(precision, tuple) else (precision, precision)
    return all(q == jax.lax.Precision.HIGHEST for q in ps)


def _lower_tf32(ctx, lhs, rhs, **params):
    if _explicit_highest(params.get("precision")):
        COUNTS["highest"] += 1
        return _ORIG_LOWER(ctx, lhs, rhs, platform="cpu", **params)
    if _ONLY and not _selected(_origin(ctx)):
        COUNTS["kept"] += 1
        return _ORIG_LOWER(ctx, lhs, rhs, platform="cpu", **params)
    COUNTS["rounded"] += 1

    def rnd(x, aval):
        if aval.dtype != jnp.float32:
            return x
        sub = ctx.replace(avals_in=[aval], avals_out=[aval])
        return mlir.lower_fun(round_tf32, multiple_results=False)(sub, x)[0]

    a_l, a_r = ctx.avals_in
    return _ORIG_LOWER(ctx, rnd(lhs, a_l), rnd(rhs, a_r), platform="cpu", **params)


_ENV = "JAX_DEFAULT_MATMUL_PRECISION"
_SAVED: list = []  # the precision settings install() replaced, for uninstall()


def install(only: tuple[str, ...] = ()) -> None:
    """Every dot_general lowered for the CPU after this call (new compilations) rounds float32 operands to TF32
    (only those from files whose path contains one of `only`, if given). The global default matmul precision
    becomes JAX's `default` (what is emulated: `import uasc_jax` would set float32, and a dot traced then
    carries HIGHEST like one that asks for it), also for a later `import uasc_jax`."""
    global _ONLY
    _ONLY = tuple(only)
    if not _SAVED:
        _SAVED.append((os.environ.get(_ENV), jax.config.jax_default_matmul_precision))
    os.environ[_ENV] = "default"
    jax.config.update("jax_default_matmul_precision", "default")
    # not cacheable: a cached lowering is shared by equal dots of any origin and sees no traceback
    mlir.register_lowering(_lax.dot_general_p, _lower_tf32, platform="cpu", cacheable=False)
    _forget_compiled()


def uninstall() -> None:
    if _SAVED:
        env, conf = _SAVED.pop()
        if env is None:
            os.environ.pop(_ENV, None)
        else:
            os.environ[_ENV] = env
        jax.config.update("jax_default_matmul_precision", conf)
    mlir.register_lowering(_lax.dot_general_p, lambda ctx, *a, **p: _ORIG_LOWER(ctx, *a, platform="cpu", **p),
                           platform="cpu")
    _forget_compiled()


def _forget_compiled() -> None:
    """The protocol's in-process memo of compiled chunks (`protocol.compiled_chunk_fns`) does not see the lowering."""
    from uasc_jax.evaluation import protocol

    protocol.clear_compiled()
