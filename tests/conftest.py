"""Tests run in float64 (reference checks): x64 is on before any array is created."""

import importlib
import os
import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

# Compiled programs are cached on disk for this session only (jaxsim._cache): a folder made
# afresh for each run of the suite and removed after it, shared by this process and the
# command-line, study and benchmark processes it starts, so that a program compiled once
# (the same HLO from another test, or in another process) is loaded, not compiled again.
# Nothing is read from an earlier run, and the user's own cache is never touched.
_SESSION_CACHE = tempfile.TemporaryDirectory(prefix="jaxsim-test-xla-")
os.environ["JAXSIM_CACHE_DIR"] = _SESSION_CACHE.name
from jaxsim._cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

ROOT = Path(__file__).resolve().parents[1]


def load_study(name: str):
    """Import ``studies/<name>.py`` as a module (pytest puts ``studies/`` on the path)."""
    return importlib.import_module(name)


# The CLI as `python -m jaxsim.cli ...`, with Python's KeyboardInterrupt handler for SIGINT
# installed even when the suite runs from a background job: a shell starts those with
# SIGINT ignored, and Python keeps an inherited "ignore" (the Ctrl-C tests send a SIGINT).
CLI_WITH_SIGINT = [sys.executable, "-c", "import runpy, signal, sys; "
                   "signal.signal(signal.SIGINT, signal.default_int_handler); "
                   "sys.argv[0] = 'jaxsim.cli'; runpy.run_module('jaxsim.cli', run_name='__main__')"]
