"""XLA's persistent compilation cache: compiled programs kept on disk between processes.

A sweep, a tuning run or a study spends seconds compiling its programs before the first
step (the streamed metrics alone compile in 2-3 s on a 2-core CPU), and a process that
runs the same programs again (the same options and shapes: a rerun, the next chunk size
of a resumed sweep, the next seed) compiles them again. JAX can keep the compiled
programs on disk instead (``jax_compilation_cache_dir``); the next process then loads
them. The key is the program itself with the compiler, its flags and the machine, so a
program that changes is compiled afresh and never read stale.

``jaxsim`` on the command line keeps them in ``$JAXSIM_CACHE_DIR``, by default
``$XDG_CACHE_HOME/jaxsim/xla`` (``~/.cache/jaxsim/xla``); ``JAXSIM_CACHE_DIR=off`` (or
empty) turns it off. In scripts and notebooks, call ``jaxsim.enable_compilation_cache()``
before the first simulation. Measured in benchmarks/bench_evaluate.py (the sweep and bare
processes, run cold and then warm).
"""

from __future__ import annotations

import os
from typing import Optional

ENV = "JAXSIM_CACHE_DIR"
_OFF = ("", "0", "off", "none", "false", "no")
# Programs that compile faster than this are not written (JAX's own threshold is 1 s; the
# metrics programs compile in 0.5-3 s, the small helpers in milliseconds).
MIN_COMPILE_TIME_S = 0.3


def default_cache_dir() -> Optional[str]:
    """The cache folder: ``$JAXSIM_CACHE_DIR`` (None where it says off), else ``$XDG_CACHE_HOME/jaxsim/xla``."""
    if ENV in os.environ:
        value = os.environ[ENV].strip()
        return None if value.lower() in _OFF else os.path.expanduser(value)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxsim", "xla")


def enable_compilation_cache(path: Optional[str] = None) -> Optional[str]:
    """Keep XLA's compiled programs in ``path`` so that later processes load instead of compiling.

    Args:
        path: the folder (created if missing); default ``default_cache_dir()``: the
            environment's ``JAXSIM_CACHE_DIR`` or ``~/.cache/jaxsim/xla``.

    Returns:
        The folder in use, or None when ``JAXSIM_CACHE_DIR`` turns the cache off (and no
        ``path`` is given) or the folder cannot be created (the run then compiles as usual).

    Call it before the first compilation: JAX reads the setting when it first compiles.
    Only programs that took at least ``MIN_COMPILE_TIME_S`` to compile are written.
    """
    import jax

    path = default_cache_dir() if path is None else os.path.expanduser(path)
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return path


__all__ = ["ENV", "default_cache_dir", "enable_compilation_cache"]
