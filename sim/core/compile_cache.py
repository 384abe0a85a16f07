"""JAX's persistent compilation cache for the labelling commands.

The labeller's XLA compile is most of a short job's start-up (BENCHMARKS.md: ~45 s on an H200,
minutes on a 2-core CPU). With the cache, a later process that labels the same object with the
same batch shape loads the compiled program instead. The cache lives in `$EGOPHI_CACHE/jax`
(default `~/.cache/egophi/jax`), beside the CoACD cache; `EGOPHI_JAX_CACHE=0` turns it off, and
a `JAX_COMPILATION_CACHE_DIR` the user set wins. Cached programs are keyed by JAX on the
program, the JAX/XLA versions and the device, so a stale entry is never used.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

MIN_COMPILE_SECONDS = 1.0  # programs that compile faster than this are not worth a file


def default_dir() -> Path:
    """`$EGOPHI_CACHE/jax`, default `~/.cache/egophi/jax`."""
    root = os.environ.get("EGOPHI_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "egophi") / "jax"


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the cache on (in this process and, through the environment, in its children).

    Returns the cache directory, or None when `EGOPHI_JAX_CACHE=0` turned it off or the
    directory cannot be made (then one warning says so and the job runs without the cache).
    """
    if path is None and os.environ.get("EGOPHI_JAX_CACHE", "1") == "0":
        return None
    import jax

    where = Path(path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir())
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        log.warning("JAX compilation cache off: cannot create %s (%s)", where, e.strerror or e)
        return None
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(where)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(MIN_COMPILE_SECONDS))
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    return where
