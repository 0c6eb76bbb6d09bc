"""Gradient-based autotuning of controller parameters over wave ensembles (issue 4).

- :mod:`optimize.transforms` — unconstrained ↔ valid parameters (log, bounded, identity).
- :mod:`optimize.objective` — a differentiable ensemble loss from the SPEC §7 metrics, and
  its gradient by forward or reverse mode.
- :mod:`optimize.cmaes` — a black-box CMA-ES baseline on the same objective.
- :mod:`optimize.neldermead` — Nelder–Mead as SciPy's, the other baseline (a hand-rolled
  SciPy loop's method).
- :mod:`optimize.bfgs` — quasi-Newton steps for a deterministic objective (``optimizer``).
- :mod:`optimize.tune` — the optax loop with checkpoints and resume, ``ahc tune``.
- :mod:`optimize.baselines` — a tune's black-box baseline runs, and their comparison with it.
- :mod:`optimize.report` — what a tune reports (held-out findings, warnings) and writes.
"""

from .objective import LossSpec, Objective, make_objective, value_and_grad
from .transforms import ParamMap, make_param_map

__all__ = [
    "LossSpec",
    "Objective",
    "ParamMap",
    "make_objective",
    "make_param_map",
    "value_and_grad",
]
