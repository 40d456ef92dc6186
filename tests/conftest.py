"""Tests run in float64 (reference checks): x64 is on before any array is created."""

import importlib
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parents[1]


def load_study(name: str):
    """Import ``studies/<name>.py`` as a module (pytest puts ``studies/`` on the path)."""
    return importlib.import_module(name)
