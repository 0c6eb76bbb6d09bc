"""Monte Carlo sea-state sweeps, operability tables and sensitivity studies (issue 5).

- :mod:`sweeps.engine` — an ensemble runner whose member axis is sharded over all JAX devices
  (``shard_map``) and chunked, so memory stays flat in the member count.
- :mod:`sweeps.sweep` — ``ahc sweep``: Hs × Tp (× γ) × delay × controller × plant-set grids,
  ``cells.csv``, operability charts, per-cell files that make a killed sweep resume.
- :mod:`sweeps.sensitivity` — ``ahc sensitivity``: d metric / d plant parameter (and delay)
  by forward-mode autodiff over an ensemble, elasticities, a tornado plot.
"""

from .engine import Runner, make_runner, member_keys, run_members

__all__ = ["Runner", "make_runner", "member_keys", "run_members"]
