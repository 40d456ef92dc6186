"""Tests run in float64 (reference checks): x64 is on before any array is created."""

import importlib
import os
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

# The command line keeps compiled programs on disk (jaxsim._cache); the suite, and the
# processes it starts, do not (tests/test_reliability.py checks the cache in a folder of
# its own). A cache shared by the session was tried: on the sweep, study and scenario tests
# it ran 115.6 s and 153.2 s against 116.0 s and 137.0 s without, alternating: no gain.
os.environ["JAXSIM_CACHE_DIR"] = "off"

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
