"""The controller interface shared by every control law (SPEC §5).

A controller is a frozen dataclass whose fields are *static* settings only (output choice,
switching function, buffer lengths): hashable, so it is a static argument of the jitted rollout.
Everything numeric lives in its params pytree (array leaves: differentiable, vmappable) and its
state pytree (carried in the scan). Three pure methods::

    params = ctrl.default_params(plant, dt)             # NamedTuple of arrays
    state  = ctrl.init(params, plant, dt)               # pytree carried in the scan
    u, state = ctrl.step(params, state, meas, plant, t, dt)

``meas`` is a :class:`Measurement` of delayed (and possibly noisy) readings; ``plant`` is the
controller's model of the plant (the true plant unless a study says otherwise); u is the
commanded winch speed before actuator limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import jax


class Measurement(NamedTuple):
    """One step's readings, each as the controller sees it (delayed, noisy)."""

    z: jax.Array  # payload heave [m]
    zd: jax.Array  # payload heave rate [m/s]
    dl: jax.Array  # rope extension [m] (load cell)
    dld: jax.Array  # its rate [m/s]
    psi: jax.Array  # winch angle [rad] (encoder)
    psid: jax.Array  # winch rate [rad/s]
    w: jax.Array  # crane-tip heave [m] (MRU)
    wd: jax.Array  # [m/s]
    wdd: jax.Array  # [m/s²]
    aux: tuple = ()  # the controller's own signals (``Controller.aux``), ``aux_delay`` steps late


@dataclass(frozen=True)
class Controller:
    """Base class; subclasses set ``name`` and ``Params`` and override the three methods."""

    name: ClassVar[str] = "base"
    Params: ClassVar[Any] = None

    def default_params(self, plant, dt: float):
        raise NotImplementedError

    def init(self, params, plant, dt: float) -> Any:
        return ()

    def step(self, params, state, meas: Measurement, plant, t, dt: float):
        raise NotImplementedError

    def aux_delay(self) -> int:
        """Steps by which the engine delays :meth:`aux` into ``Measurement.aux`` (0: unused)."""
        return 0

    def aux(self, state) -> tuple:
        """Scalars of the state at step k that come back, ``aux_delay()`` steps later, as
        ``Measurement.aux``: a delay line kept by the engine in its block layout (a per-step
        ring-buffer update in the controller's state was the slowest part of the step)."""
        return ()

    def transforms(self) -> dict:
        """How a tuner keeps each params leaf valid: "log" (positive, the default),
        "identity", or ("bounded", lo, hi)."""
        return {}

    def tunable(self) -> tuple[str, ...]:
        """Names of the params leaves a tuner may change (default: all)."""
        return tuple(self.Params._fields)
