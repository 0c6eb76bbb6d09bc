"""The simple controllers: none, open loop, PD on a measured output, crane-tip feedforward."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from .base import Controller, Measurement

#: Regulated outputs a PD law can act on, as (value, rate) of the measurement.
OUTPUTS = {
    "payload": lambda m, p: (m.z, m.zd),  # payload heave z (M4)
    "rope": lambda m, p: (m.dl, m.dld),  # rope extension Δl
    "rope_top": lambda m, p: (p.winch_radius * m.psi + m.w, p.winch_radius * m.psid + m.wd),
}


class NoParams(NamedTuple):
    pass


@dataclass(frozen=True)
class NoControl(Controller):
    """u = 0: the winch is held (the thesis's uncontrolled case)."""

    name: ClassVar[str] = "none"
    Params: ClassVar = NoParams

    def default_params(self, plant, dt):
        return NoParams()

    def step(self, params, state, meas, plant, t, dt):
        return jnp.zeros_like(meas.z), state


class OpenLoopParams(NamedTuple):
    amplitudes: jax.Array  # rad/s
    omegas: jax.Array  # rad/s
    phases: jax.Array  # rad


@dataclass(frozen=True)
class OpenLoop(Controller):
    """u(t) = Σ a_i sin(ω_i t + φ_i), commanded winch speed [rad/s]."""

    name: ClassVar[str] = "open_loop"
    Params: ClassVar = OpenLoopParams

    def default_params(self, plant, dt):
        dtype = plant.equivalent_mass.dtype
        return OpenLoopParams(*(jnp.zeros(1, dtype) for _ in range(3)))

    def transforms(self):
        return {"amplitudes": "identity", "phases": "identity"}

    def step(self, params, state, meas, plant, t, dt):
        u = jnp.sum(params.amplitudes * jnp.sin(params.omegas * t + params.phases))
        return u, state


class PDParams(NamedTuple):
    kp: jax.Array  # rad/s per m
    kd: jax.Array  # rad/s per m/s


@dataclass(frozen=True)
class PD(Controller):
    """u = −(k_p y_m + k_d ẏ_m) on a measured output (thesis 3.1 without linearisation)."""

    output: str = "payload"
    name: ClassVar[str] = "pd"
    Params: ClassVar = PDParams

    def __post_init__(self):
        if self.output not in OUTPUTS:
            raise ValueError(f"controller.output = {self.output!r}: use one of {sorted(OUTPUTS)}")

    def default_params(self, plant, dt):
        dtype = plant.equivalent_mass.dtype
        return PDParams(jnp.asarray(0.5, dtype), jnp.asarray(0.1, dtype))

    def step(self, params, state, meas, plant, t, dt):
        y, yd = OUTPUTS[self.output](meas, plant)
        return -(params.kp * y + params.kd * yd), state


class FeedforwardParams(NamedTuple):
    k_pos: jax.Array  # 1/s: slow pull-back of the rope top to its rest depth


@dataclass(frozen=True)
class Feedforward(Controller):
    """Industrial baseline: cancel the measured crane-tip motion through the winch lag.

    To keep the rope top still, r_w ψ̇ = −ẇ; with ψ̈ = (K_w u − ψ̇)/T_w (M5) that asks
    u = −(ẇ + T_w ẅ)/(r_w K_w); a weak position loop stops the winch angle drifting.
    """

    name: ClassVar[str] = "feedforward"
    Params: ClassVar = FeedforwardParams

    def default_params(self, plant, dt):
        return FeedforwardParams(jnp.asarray(0.2, plant.equivalent_mass.dtype))

    def step(self, params, state, meas: Measurement, plant, t, dt):
        return cancel_crane_tip(plant, meas, meas.wd, meas.wdd, params.k_pos), state


def cancel_crane_tip(plant, meas: Measurement, wd, wdd, k_pos):
    """The feedforward law u = −(ẇ + T_w ẅ + k_pos (r_w ψ + w))/(r_w K_w) for a crane-tip rate
    and acceleration (measured, or predicted), with the measured rope top r_w ψ + w."""
    top = plant.winch_radius * meas.psi + meas.w
    u = -(wd + plant.winch_time_constant * wdd + k_pos * top)
    return u / (plant.winch_radius * plant.winch_gain)
