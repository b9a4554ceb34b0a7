"""A persistent compilation cache, so that the second run of a preset starts in seconds.

XLA compiles every new program shape anew in every process: the step loop of a solid impact takes
10-40 s on two cores, and a run, a resume or a calibration pays it again each time.  JAX can keep
compiled executables on disk (``jax_compilation_cache_dir``); the cache key covers the program, the
shapes, the backend and the XLA flags, so a cached executable is the one that would be compiled
again (results do not change).  The ``jaxsph`` command turns it on; from Python call
:func:`enable`.

Where: ``$JAXSPH_CACHE_DIR`` if set (``off`` turns the cache off), else
``$XDG_CACHE_HOME/jaxsph/xla`` (default ``~/.cache/jaxsph/xla``).  Delete the folder to clear it.
"""

from __future__ import annotations

import os

import jax

from jaxsph.logs import logger

MIN_COMPILE_S = 0.5  # programs that compile faster than this are not worth a disk entry


def default_dir() -> str | None:
    """The cache folder (None: turned off by ``JAXSPH_CACHE_DIR=off``)."""
    env = os.environ.get("JAXSPH_CACHE_DIR")
    if env:
        return None if env.lower() == "off" else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxsph", "xla")


def enable(path: str | None = None) -> str | None:
    """Keep compiled programs in ``path`` (default :func:`default_dir`); returns the folder used, or
    None when the cache is off or the folder cannot be created (the run then compiles as usual)."""
    path = path or default_dir()
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        logger.warning(f"compilation cache {path!r} unavailable ({e}); compiling without it")
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path


__all__ = ["enable", "default_dir"]
