"""uasc_jax: uncertainty-adaptive shared control of a human-guided Go2, in JAX/MJX."""

import os

# XLA:CPU's multi-threaded Eigen pool can wedge (every thread parked on a futex, 0 % CPU) while a
# large vmapped MJX program executes; single-threaded Eigen avoids it and measured no slower here
# (bare mjx.step, 128 envs, 2-core CPU: 8.0k vs 7.5k steps/s). Must be set before JAX's backend
# starts, so it lives here; it does nothing on GPU.
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _EIGEN_FLAG).strip()
