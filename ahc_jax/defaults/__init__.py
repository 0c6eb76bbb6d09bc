"""Gain sets found by ``ahc tune``, shipped in ``tuned.toml`` (written by
``python -m optimize.export_defaults``): each entry records the config, seeds and held-out
losses it came from, its ``controller`` table, the ``plant`` settings it was tuned under and
the ``weights`` of the loss's other terms (``loss`` is its main metric).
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


def named_in(config) -> list[str]:
    """The gain sets a configuration names (``tuned = NAME`` anywhere in it), in order, once."""

    def walk(x):
        if isinstance(x, dict):
            own = [x["tuned"]] if isinstance(x.get("tuned"), str) else []
            return own + [n for v in x.values() for n in walk(v)]
        if isinstance(x, list):
            return [n for v in x for n in walk(v)]
        return []

    return list(dict.fromkeys(walk(config)))


def used_by(config) -> dict[str, dict]:
    """The shipped gain sets a configuration names, by name (unknown names left out)."""
    sets = gain_sets()
    return {n: sets[n] for n in named_in(config) if n in sets}
