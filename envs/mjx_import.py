"""`mujoco.mjx`, imported without NVIDIA Warp.

MJX's package imports `warp` and its bundled `mujoco_warp` at import time, for its Warp backend
(`impl="warp"`), whether or not a task uses it. Every task here runs MJX's JAX implementation
(`impl="jax"`: Warp's kernels are not differentiable, and `jax.jacfwd` goes through the step), so
that import is 4-5 s of a start with nothing to show for it on a 2-core CPU. Unless `warp` is
already imported, or `DDPG_JAX_IMPORT_WARP=1`, `mujoco.mjx` is imported here with `warp` hidden:
MJX then records its Warp backend as not installed (the two lines it prints about it are
swallowed), and `warp` is importable again afterwards.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys

_HIDE_WARP = "mujoco.mjx" not in sys.modules and "warp" not in sys.modules
if _HIDE_WARP and os.environ.get("DDPG_JAX_IMPORT_WARP") != "1":
    sys.modules["warp"] = None  # type: ignore[assignment]  # `import warp` raises ImportError
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco import mjx
    finally:
        if sys.modules.get("warp", 0) is None:
            del sys.modules["warp"]
else:
    from mujoco import mjx

__all__ = ["mjx"]
