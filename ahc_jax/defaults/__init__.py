"""Gain sets found by ``ahc tune``, shipped in ``tuned.toml`` (written by
``python -m optimize.export_defaults``): each entry records the config, seeds and held-out
losses it came from, its ``controller`` table and the ``plant`` settings it was tuned under.
A scenario's controller table takes one by name (``tuned = NAME``, see
:func:`ahc_jax.scenario.expand_tuned`); ``ahc reproduce`` runs them.
"""

from __future__ import annotations

import functools
import tomllib
from importlib import resources


@functools.cache
def gain_sets() -> dict[str, dict]:
    """Every shipped gain set by name (read once; callers copy what they change)."""
    return tomllib.loads(resources.files(__name__).joinpath("tuned.toml").read_text())
