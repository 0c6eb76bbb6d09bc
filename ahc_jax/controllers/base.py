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

A controller may also filter the crane-tip channel on its own (a wave predictor)::

    fstate = ctrl.crane_init(params, plant, dt)
    out, fstate = ctrl.crane_filter(params, fstate, reading, t, dt)   # reading: CraneReading

and gets ``out`` back as ``Measurement.filtered`` in the same step. The filter sees only the
crane-tip readings, so when that channel is delayed the engine may run it for a whole block
before the block's steps, in a small scan of its own (``SimSpec.prefilter``, set under
derivatives: the filter's transcendentals then stay out of the closed loop's differentiated
step); otherwise it runs in the step.

Some settings are designed, not given: tables computed once from what the controller is
designed for (the step, the channel delays, the sea state). A scenario
describes that as a :class:`Design` and asks the controller for them::

    ctrl = ctrl.designed(design)                  # static tables set (design_fields)
    leaf = ctrl.design_value("taps", "wiener", design)   # a params leaf given by name
"""

from __future__ import annotations

import hashlib
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..outputs import toml_value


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
    filtered: tuple = ()  # this step's output of ``Controller.crane_filter``


class CraneReading(NamedTuple):
    """One step's crane-tip readings (MRU), delayed and noisy as the controller sees them."""

    w: jax.Array
    wd: jax.Array
    wdd: jax.Array


@dataclass(frozen=True)
class Design:
    """What a controller is designed for: the simulation step, the channel groups' delays, and
    the design sea state (built by the scenario from [wave]). The control period is the
    controller's own setting (``control_every``)."""

    dt: float
    delays: Mapping[str, float] = field(default_factory=dict)  # s per group (delay.GROUPS)
    omega_max: float = 6.0  # rad/s: the band of the synthesised spectrum
    # (what, instead) -> a SeaState, or a regular wave's (amplitudes, omegas); raises when
    # there is none, naming the setting that asked (what) and an alternative (instead)
    sea_state: Callable[[str, str], Any] | None = None

    def sea(self, what: str, instead: str = ""):
        """The design sea state, asked for by the setting ``what`` (named in the error)."""
        if self.sea_state is None:
            raise ValueError(f"controller.{what}: needs a design sea state")
        return self.sea_state(what, instead)

    def delay(self, group: str) -> float:
        return float(self.delays.get(group, 0.0))


@dataclass(frozen=True)
class Controller:
    """Base class; subclasses set ``name`` and ``Params`` and override the three methods."""

    name: ClassVar[str] = "base"
    Params: ClassVar[Any] = None
    #: static fields set by :meth:`designed`, not settings a user gives
    design_fields: ClassVar[tuple[str, ...]] = ()

    def default_params(self, plant, dt: float):
        raise NotImplementedError

    def init(self, params, plant, dt: float) -> Any:
        return ()

    def step(self, params, state, meas: Measurement, plant, t, dt: float):
        raise NotImplementedError

    def crane_init(self, params, plant, dt: float) -> Any:
        """State of the crane-tip filter (:meth:`crane_filter`); ``()``: no filter."""
        return ()

    def crane_filter(self, params, fstate, reading: CraneReading, t, dt: float):
        """(output for ``Measurement.filtered``, new filter state) from this step's crane-tip
        reading alone (no other channel, no controller state)."""
        return (), fstate

    def compensated_delays(self, dt: float) -> dict[str, float]:
        """group -> the delay [s] the law's design assumes its readings of that group have (a
        Smith predictor's, a crane-tip predictor's horizon); {} (the default): none assumed."""
        return {}

    def reading_delays(self, delays: Mapping[str, float], dt: float) -> dict[str, float]:
        """The age [s] at which the law reads each group's channels (delay.GROUPS), from the
        sensors' delays ``delays``: a reading fresher than :meth:`compensated_delays` is held
        until it is that old, and the engine's delay line then delivers it that late (the
        scenario builds the rollout from these; by hand ``make_spec(..., controller=)``)."""
        out = {g: float(d) for g, d in delays.items()}
        for g, tau in self.compensated_delays(dt).items():
            if out.get(g, 0.0) < tau - 1e-9 * dt:  # a tie keeps the sensor's own value
                out[g] = tau
        return out

    def hold_reason(self, group: str) -> str:
        """Why :meth:`reading_delays` holds a fresher reading of ``group`` (the held-readings
        note of ``ahc simulate``)."""
        return (
            "the delay its predictor compensates (a fresher reading taken as that old would be "
            "a mismatch the predictor carries forward)"
        )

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
        "identity", ("bounded", lo, hi), or ("linear", M): leaf = M θ (a vector leaf tuned in
        another basis)."""
        return {}

    def designed(self, design: Design) -> Controller:
        """This controller with its design-time tables (``design_fields``) set for ``design``;
        ValueError naming the setting when a setting does not fit it. Default: itself."""
        return self

    def design_value(self, name: str, value, design: Design):
        """The params leaf ``name`` given in a scenario as ``value``: a designed value asked
        for by name (``taps = "wiener"``) comes back as its array, anything else as given."""
        return value

    def tunable(self) -> tuple[str, ...]:
        """Names of the params leaves a tuner may change (default: all)."""
        return tuple(self.Params._fields)


#: What a law on ``output = "rope"`` regulates, for the notes of ``ahc simulate`` and
#: ``ahc sweep`` when the payload heaves more than the crane tip
ROPE_OUTPUT_DRIFT = (
    "output = 'rope' holds the rope extension (constant tension), not the payload's heave, "
    "which is then free to drift (output = 'payload' regulates z)"
)


#: Names a user may write for a params leaf, as SPEC §5/§9 spell them ("lambda" is a Python
#: keyword, so the SMC leaf is ``lam``): accepted in ``[controller]``, ``[tune] params`` and
#: ``[tune] bounds``; results and ``tuned.toml`` use the leaf's own name.
LEAF_ALIASES: Mapping[str, str] = {"lambda": "lam"}


def leaf_name(name: str, fields) -> str:
    """The params leaf among ``fields`` that ``name`` means (an alias of
    :data:`LEAF_ALIASES` or the leaf's own name); ``name`` unchanged if it means none."""
    leaf = LEAF_ALIASES.get(name, name)
    return leaf if leaf in fields else name


def leaf_names(given: Mapping[str, Any], fields, where: str) -> dict[str, Any]:
    """``given`` (name -> value) keyed by :func:`leaf_name`; ValueError naming ``where`` when
    one leaf is given twice (under its alias and its own name)."""
    out: dict[str, Any] = {}
    for n, v in given.items():
        leaf = leaf_name(n, fields)
        if leaf in out:
            both = " and ".join(f"'{k}'" for k in given if leaf_name(k, fields) == leaf)
            raise ValueError(f"{where}: '{leaf}' is given twice, as {both}")
        out[leaf] = v
    return out


def transform_domain(kind) -> tuple[float, float]:
    """[lo, hi]: the values a params leaf tuned under ``kind`` (:meth:`Controller.transforms`)
    may take, what a scenario accepts for it and what ``[tune] bounds`` may narrow: "log"
    leaves (gains, times, poles, frequencies) [0, ∞), zero allowed (e.g. no position feedback);
    ("bounded", lo, hi) its bounds; "identity" and "linear" leaves any value."""
    if kind == "log":
        return 0.0, math.inf
    if isinstance(kind, tuple) and kind[0] == "bounded":
        return float(kind[1]), float(kind[2])
    return -math.inf, math.inf


def domain_text(lo: float, hi: float) -> str:
    """How an error line states a domain of :func:`transform_domain`."""
    return f">= {lo:g}" if hi == math.inf else f"within [{lo:g}, {hi:g}]"


def check_positive(name: str, v, strict: bool = True) -> None:
    """ValueError naming ``controller.<name>`` unless ``v`` is a number > 0 (``strict``), or
    >= 0."""
    number = not isinstance(v, bool) and isinstance(v, (int, float))
    if not (number and (v > 0 if strict else v >= 0)):
        shown = toml_value(v)
        raise ValueError(f"controller.{name} = {shown}: must be {'>' if strict else '>='} 0")


def check_integer(name: str, v, lo: int) -> None:
    """ValueError naming ``controller.<name>`` unless ``v`` is an integer >= ``lo``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < lo:
        raise ValueError(f"controller.{name} = {toml_value(v)}: must be an integer >= {lo}")


def check_control_every(v) -> None:
    """ValueError unless ``v`` (simulation steps per controller update) is an integer >= 1."""
    if not isinstance(v, int) or v < 1:
        raise ValueError(f"controller.control_every = {v!r}: must be >= 1")


def sample_steps(sample_s: float, dt: float, control_every: int) -> int:
    """m: simulation steps per sample of a tap history taken every ``sample_s`` (ValueError
    unless that is a whole number of control periods: the history is shifted on an update)."""
    m = int(round(sample_s / dt))
    if m < 1 or abs(m * dt - sample_s) > 1e-9 * sample_s or m % control_every:
        raise ValueError(
            f"controller.sample_s = {sample_s}: must be a multiple of the control "
            f"period ({control_every * dt:g} s)"
        )
    return m


def sample_phase(t, dt: float, m: int):
    """Steps since the last sampling instant of a history sampled every m steps (0 on one)."""
    return jnp.round(t / dt).astype(jnp.int32) % m


def shift_in(register, now, phase):
    """A tap register (newest first) with ``now`` shifted in on a sampling instant."""
    return jnp.where(phase == 0, jnp.concatenate([now[None], register[:-1]]), register)


def tap_line(register, now, phase, m: int):
    """(the register [p] with ``now`` shifted in, the signal at t − jΔ for j = 1 … p−1): t − jΔ
    lies between the samples register[j] and register[j − 1], phase/m of the way to the newer,
    so a filter of them is continuous in time (the FIR predictors)."""
    register = shift_in(register, now, phase)
    alpha = phase.astype(now.dtype) / m  # fraction of Δ since the last sample
    return register, (1.0 - alpha) * register[1:] + alpha * register[:-1]


class StaticTable:
    """A constant array held as a static controller setting (hashed by its bytes, so the
    controller stays a valid static jit argument); it enters the graph as a constant."""

    def __init__(self, a):
        self.a = np.ascontiguousarray(a, float)
        self._h = hash((self.a.shape, hashlib.sha1(self.a.tobytes()).hexdigest()))

    def __hash__(self):
        return self._h

    def __eq__(self, other):
        return (
            isinstance(other, StaticTable)
            and self._h == other._h
            and self.a.shape == other.a.shape
            and bool(np.array_equal(self.a, other.a))
        )

    def __repr__(self):
        return f"StaticTable{self.a.shape}"
