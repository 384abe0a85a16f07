"""Third-party import noise, sent to the debug log instead of the terminal.

`mujoco.mjx` prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." on
stdout when it is imported without NVIDIA Warp, which EgoPHI does not use. `import_mjx` imports
it once with stdout captured and logs those lines at DEBUG (`-v` shows them).
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

log = logging.getLogger(__name__)


def import_mjx():
    """`mujoco.mjx`, imported with its import-time prints moved to the debug log."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    for line in buf.getvalue().splitlines():
        log.debug("mujoco.mjx import: %s", line)
    return mjx
