"""uasc_jax: uncertainty-adaptive shared control of a human-guided Go2, in JAX/MJX."""

import os

# XLA:CPU's multi-threaded Eigen pool can wedge (every thread parked on a futex, 0 % CPU) while a
# large vmapped MJX program executes; single-threaded Eigen avoids it and measured no slower here
# (bare mjx.step, 128 envs, 2-core CPU: 8.0k vs 7.5k steps/s). Must be set before JAX's backend
# starts, so it lives here; it does nothing on GPU.
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _EIGEN_FLAG).strip()

# Float32 dots at float32 precision on every backend. JAX's default lets an Ampere/Hopper GPU compute
# them on TF32 tensor cores (10-bit mantissa), and the closed loop is not robust to that: the Table II
# protocol on an H100 at the default gave Ours 82.7 % success where the CPU gives 96.0 %, and the CPU with
# every dot's operands rounded to TF32 (scripts/tf32_emulation.py) 74.7 % (docs/gpu.md, "TF32 and the
# whole-body control"). The CPU computes float32 dots in float32 either way. JAX_DEFAULT_MATMUL_PRECISION in the
# environment (e.g. `default`, for a speed comparison) is left to JAX. JAX is not imported here: the
# deployment runtime (uasc_jax.deploy) runs on NumPy alone; before JAX's import the environment variable
# is set for it (and for child processes), after it the config.
import sys  # noqa: E402

if "JAX_DEFAULT_MATMUL_PRECISION" not in os.environ:
    if sys.modules.get("jax") is not None:
        sys.modules["jax"].config.update("jax_default_matmul_precision", "highest")
    else:
        os.environ["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"
