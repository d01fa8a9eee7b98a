"""`mjx`, imported once with MJX's optional-backend notice silenced.

mujoco-mjx prints "Failed to import warp: ..." on stdout when the optional MuJoCo Warp backend is
not installed (it is not used here); every module that needs MJX imports it from here instead.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401, E402

__all__ = ["mjx"]
