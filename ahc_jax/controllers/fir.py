"""Crane-tip feedforward through a tunable FIR predictor (``type = "fir"``).

The :class:`~ahc_jax.controllers.basic.Feedforward` law u = −(ẇ + T_w ẅ + k_pos·top)/(r_w K_w)
cancels the crane tip through the winch lag, but under a delay τ it cancels the motion of τ
ago. Here ẇ and ẅ are replaced by the outputs of one linear filter of the measured (delayed)
crane-tip rate and acceleration histories::

    v̂(t) = Σ_j h_j ẇ_m(t − jΔ),     â(t) = Σ_j h_j ẅ_m(t − jΔ),     j = 0 … p−1

with the taps h (``taps``, a params leaf of ``n_taps`` entries, one every ``sample_s`` = Δ):
the same filter on both, so â is the derivative of v̂. The history is sampled every Δ; tap 0 is
the present reading and tap j ≥ 1 is interpolated linearly between the two samples around
t − jΔ, so v̂ is continuous in time and each tap is an exact delay of jΔ for signals linear
over Δ. h = (1, 0, …) is the plain feedforward; the predictor that cancels the delay is for a
tuner to find (h enters u linearly, so for the linear plant without actuator limits the
mean-square payload heave is quadratic in h: a smooth, many-parameter problem, where a
gradient pays off).

Start-up: the history starts empty (zeros), and until it holds p samples of readings
(t < pΔ, 8 s for the defaults) the filter weighs zeros as if they were motion. A tuned filter
has large taps of both signs, so those zeros kicked the winch. ``fir_start`` says what is
done meanwhile:

- ``"blend"`` (the default): v̂ and â blend from the plain feedforward's (ẇ_m, ẅ_m) to the
  filter's over that time, in proportion to the history filled, β = min(t/(pΔ), 1): a soft
  start. Measured on `ahc reproduce`'s Tp 9 s realisation, each tap set tuned for its own
  start: without the blend the rope stretched to 0.77 m and was slack in 20 % of the first
  10 s; with it 0.34 m and 12 %, and the rms Δl after 10 s is 13 % lower.
- ``"wiener"``: while the history fills, the design sea's optimal predictor from the k taps
  that hold readings (row k of :func:`ahc_jax.prediction.fir_start_taps`, as the model-based
  controllers' ``predict = "fir"`` does: :func:`filling_start`); nothing before the first
  reading arrives (t < τ: row 0, zeros), the rows blended one into the next over a sample,
  and the tuned taps taking over from the last row over the sample after the history is
  full. The whole is engaged over ``engage_s`` from τ by a smooth step: starting at once
  rings the rope–payload mode (ω ≈ 7 rad/s). On 64 Tp 9 s members (the Tp 9 s taps, tuned
  with the blend) the rope went slack in 95 % of them before 10 s with the blend, in 31 %
  with this start engaged at once and in none engaged over 1.5 s (max Δl before 10 s 1.76,
  0.29, 0.16 m), for 8 % more rms payload heave after 10 s: the payload's offset from the
  first, uncompensated second decays only at k_pos (thirty-fifth session, docs/tuning.md).

The delay the taps predict over (``crane_delay_steps``) is the crane channel's delay unless
[controller] ``taps_delay_s`` pins it: tuned taps predict over the delay they were tuned for,
so ``ahc tune`` writes it beside them, and a fresher reading is held to it
(:meth:`FIRFeedforward.compensated_delays`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from .base import (
    Controller,
    CraneReading,
    Design,
    Measurement,
    StaticTable,
    check_control_every,
    check_integer,
    check_positive,
    sample_phase,
    sample_steps,
    tap_line,
)
from .basic import cancel_crane_tip

TUNE_BASES = ("taps", "whitened")
#: what the feedforward predicts while its history fills: "blend" (the plain feedforward
#: blended into the filter) or "wiener" (the optimal predictor from the samples there are)
FIR_STARTS = ("blend", "wiener")
#: fir_start = "wiener" of the model-based laws' fir predictor: the fewest taps holding
#: readings that the start table is used from, the harmonic prediction before (one sample
#: leaves 0.85 of the rate's rms unpredicted over 1.25 s on Tp 9 s, two 0.24; from one, the
#: payload's largest heave in 3–6 s was 0.57 m against 0.32, thirty-fourth session). The
#: feedforward has nothing better to fall back on and uses every row from row 0.
START_MIN_TAPS = 2


def check_tune_basis(v) -> None:
    """ValueError naming ``controller.tune_basis`` unless ``v`` is one of :data:`TUNE_BASES`."""
    if v not in TUNE_BASES:
        raise ValueError(f"controller.tune_basis = {v!r}: use 'taps' or 'whitened'")


def plain_taps(n_taps: int, dtype):
    """Taps (1, 0, …): the filter that passes the present reading (no prediction); none
    when ``n_taps`` is 0."""
    return (jnp.arange(n_taps) == 0).astype(dtype)


def is_wiener(value) -> bool:
    """Whether a ``taps`` value given in a scenario asks for the designed predictor."""
    return isinstance(value, str) and value == "wiener"


def wiener_taps(design: Design, tau: float, n_taps: int, sample_s: float):
    """``taps = "wiener"``: the optimal linear predictor of the crane-tip rate over ``tau``
    for the design sea state (:func:`ahc_jax.prediction.fir_taps`)."""
    from .. import prediction

    sea = design.sea("taps = 'wiener'")
    return prediction.fir_taps(sea, tau, n_taps, sample_s, design.omega_max)


def start_taps(
    design: Design, tau: float, n_taps: int, sample_s: float, instead: str
) -> StaticTable:
    """The optimal predictors from the newest k of the n_taps samples, k = 0 … n_taps
    (:func:`ahc_jax.prediction.fir_start_taps`): what a filling history can predict.
    ``instead``: the controller's other ``fir_start``, named when there is no design sea."""
    from .. import prediction

    sea = design.sea("fir_start = 'wiener'", f", or fir_start = {instead!r}")
    return StaticTable(
        prediction.fir_start_taps(sea, tau, n_taps, sample_s, omega_max=design.omega_max)
    )


def filled_taps(t, dt: float, delay_steps: int, m: int, n_taps: int):
    """How many taps (newest first) of a history sampled every m steps from readings
    ``delay_steps`` late hold real readings at t: tap j reads between the samples j − 1 and
    j, the older taken j·m steps before the last sampling instant, real from step
    ``delay_steps`` on (before it the delay line repeats the first reading)."""
    last = jnp.round(t / dt).astype(jnp.int32) - sample_phase(t, dt, m)
    return jnp.clip((last - delay_steps) // m, 0, n_taps)


def mix(weight, a, b):
    """weight·a + (1 − weight)·b, leaf by leaf (the crane-tip predictions' take-overs)."""
    return jax.tree.map(lambda x, y: weight * x + (1.0 - weight) * y, a, b)


def filling_start(by_row, k, alpha, fallback=None):
    """``fir_start = "wiener"``: the prediction while a history fills, ``by_row(k)`` (row k of
    the start table: the optimal predictor from the k taps that hold readings; row 0 is
    zeros), or ``fallback`` (when given) while k < START_MIN_TAPS. A sample adds a tap, and
    the prediction moves from row k − 1's to row k's linearly over the sample that follows
    (``alpha`` of it gone): switching at once stepped the winch command by up to 4 rad/s
    in one step (measured, thirty-fourth session). Both rows read only taps that hold
    readings, and the taps move continuously, so the prediction does too."""

    def predicted(j):
        if fallback is None:
            return by_row(j)
        return jax.tree.map(lambda a, b: jnp.where(j >= START_MIN_TAPS, a, b), by_row(j), fallback)

    return mix(alpha, predicted(k), predicted(k - 1))


def start_table(start: StaticTable | None, dtype):
    """The start table as an array (``fir_start = "wiener"``), or a ValueError saying who
    builds it."""
    if start is None:
        raise ValueError(
            "controller.fir_start = 'wiener': needs its table (ahc_jax.prediction."
            "fir_start_taps of a design sea state; the scenario builds it from [wave])"
        )
    return jnp.asarray(start.a, dtype)


def check_fir_start(value, starts) -> None:
    """ValueError naming ``controller.fir_start`` unless ``value`` is one of ``starts``."""
    if value not in starts:
        raise ValueError(f"controller.fir_start = {value!r}: use one of {list(starts)}")


def designed_taps(ctrl, design: Design):
    """``designed`` of a controller with FIR taps (``n_taps``, ``sample_s``, ``tune_basis``,
    ``basis``, ``control_every``): its sampling checked against the control period, and with
    ``tune_basis = "whitened"`` the basis W of the design sea state's crane-tip rate
    (:func:`ahc_jax.prediction.fir_whitening`) set."""
    sample_steps(ctrl.sample_s, design.dt, ctrl.control_every)
    if ctrl.tune_basis != "whitened":
        return ctrl
    from .. import prediction

    sea = design.sea("tune_basis = 'whitened'")
    w = prediction.fir_whitening(sea, ctrl.n_taps, ctrl.sample_s, design.omega_max)
    return dataclasses.replace(ctrl, basis=StaticTable(w))


def taps_transform(tune_basis: str, basis: StaticTable | None):
    """How a tuner moves the taps: as they are, or in the whitened coordinates θ."""
    if tune_basis == "taps":
        return "identity"
    if basis is None:
        raise ValueError(
            "controller.tune_basis = 'whitened': needs its basis (ahc_jax.prediction."
            "fir_whitening of a design sea state; the scenario builds it from [wave])"
        )
    return ("linear", basis)


class FIRParams(NamedTuple):
    taps: jax.Array  # [n_taps] weights of the crane-tip history, newest first
    k_pos: jax.Array  # 1/s: slow pull-back of the rope top to its rest depth


class FIRState(NamedTuple):
    """The sampled histories of the measured ẇ and ẅ, newest first ([n_taps] each)."""

    wd: jax.Array
    wdd: jax.Array


#: why FIR taps hold a fresher crane-tip reading (``type = "fir"``, ``predict = "fir"``)
TAPS_HOLD = (
    "the delay its taps predict over ([controller] taps_delay_s, which `ahc tune` writes "
    "beside the taps it tuned; taps for a fresher reading are tuned with it, or designed: "
    "taps = 'wiener')"
)
#: why the FIR law holds a fresher winch reading (:meth:`FIRFeedforward.reading_delays`)
ROPE_TOP_HOLD = (
    "as late as the crane tip, so that the pull-back's rope top r_w ψ + w is of one instant "
    "and the taps alone predict"
)


@dataclass(frozen=True)
class FIRFeedforward(Controller):
    """u = −(v̂ + T_w â + k_pos (r_w ψ + w))/(r_w K_w), v̂ and â the FIR of the module doc."""

    n_taps: int = 32
    sample_s: float = 0.25
    tune_basis: str = "taps"  # what a tuner moves: the taps, or "whitened" coordinates
    basis: StaticTable | None = None  # [n_taps, n_taps] taps = W θ ("whitened"; designed
    # for the sea state, :func:`ahc_jax.prediction.fir_whitening`, see :meth:`designed`)
    control_every: int = 1  # steps per controller update: the sampling must fall on updates
    fir_start: str = "blend"  # the prediction while the history fills (module doc)
    engage_s: float = 1.5  # fir_start = "wiener": engaged over this long from the first
    # reading (a smooth step; 0: at once)
    crane_delay_steps: int = 0  # the delay the taps predict over (set by the scenario: from
    # [controller] taps_delay_s, else the crane-tip channel's delay)
    start: StaticTable | None = None  # [n_taps + 1, n_taps] fir_start = "wiener": row k
    # from the newest k samples (designed for the sea state, see :meth:`designed`)
    name: ClassVar[str] = "fir"
    Params: ClassVar = FIRParams
    design_fields: ClassVar = ("basis", "start")

    def __post_init__(self):
        check_integer("n_taps", self.n_taps, 1)
        check_positive("sample_s", self.sample_s)
        check_tune_basis(self.tune_basis)
        check_control_every(self.control_every)
        check_fir_start(self.fir_start, FIR_STARTS)
        check_positive("engage_s", self.engage_s, strict=False)
        check_integer("crane_delay_steps", self.crane_delay_steps, 0)

    @property
    def crane_steps(self) -> int:
        """Steps of delay on the crane-tip channel that the taps predict over."""
        return self.crane_delay_steps

    def compensated_delays(self, dt):
        """The crane tip: the delay the taps predict over. A fresher reading is held to it
        (:meth:`reading_delays`): taps tuned for 1 s ahead, fed a reading 0.5 s old, predict
        0.5 s past the present (the shipped taps, JONSWAP Hs 3 m / Tp 9 s, seed 0: rms
        payload heave 0.057 m read 1 s late, 0.51 m read 0.5 s late before the hold)."""
        return {"crane": self.crane_delay_steps * dt} if self.crane_delay_steps else {}

    def reading_delays(self, delays, dt):
        """As the base's, with the winch read no fresher than the crane tip: the pull-back's
        rope top r_w ψ + w is then of one instant, and the taps alone predict. A fresher winch
        angle adds k_pos times the crane tip's change over the gap to what they predict (the
        shipped taps, winch encoder undelayed and crane tip 1 s late, JONSWAP Hs 3 m / Tp 9 s,
        seed 0: rms payload heave 0.262 m, against 0.057 m held; the Wiener taps 0.172 against
        0.170 m). The plain feedforward (``type = "feedforward"``) is not held: there the
        fresher winch angle happens to offset some of the delay (0.93 m, against 1.11 m held)."""
        out = dict(super().reading_delays(delays, dt))
        out["winch"] = max(out["winch"], out["crane"])
        return out

    def hold_reason(self, group):
        return TAPS_HOLD if group == "crane" else ROPE_TOP_HOLD

    def designed(self, design: Design) -> FIRFeedforward:
        """Checks the sampling against the control period; ``tune_basis = "whitened"``: the
        whitening basis of the design sea state's crane-tip rate; ``fir_start = "wiener"``:
        the start table for the crane channel's delay."""
        out = designed_taps(self, design)
        if self.fir_start != "wiener":
            return out
        tau = self.crane_delay_steps * design.dt  # tap 0 is the present reading
        start = start_taps(design, tau, self.n_taps, self.sample_s, FIR_STARTS[0])
        return dataclasses.replace(out, start=start)

    def design_value(self, name, value, design: Design):
        """``taps = "wiener"``: the optimal linear predictor of the crane-tip rate over the
        delay the taps predict over (``crane_delay_steps``) for the design sea state
        (:func:`ahc_jax.prediction.fir_taps`)."""
        if name != "taps" or not is_wiener(value):
            return value
        tau = self.crane_delay_steps * design.dt  # as the start table's
        return wiener_taps(design, tau, self.n_taps, self.sample_s)

    def default_params(self, plant, dt):
        dtype = plant.equivalent_mass.dtype
        return FIRParams(plain_taps(self.n_taps, dtype), jnp.asarray(0.2, dtype))

    def transforms(self):
        return {"taps": taps_transform(self.tune_basis, self.basis)}

    def crane_init(self, params, plant, dt):
        z = jnp.zeros(self.n_taps, plant.equivalent_mass.dtype)
        return FIRState(z, z)

    def crane_filter(self, params, state: FIRState, meas: CraneReading, t, dt):
        """((v̂, â), the updated histories) from this step's crane-tip readings; while the
        history fills, the start the module doc describes."""
        m = sample_steps(self.sample_s, dt, self.control_every)
        i = sample_phase(t, dt, m)
        # tap 0 is the present reading, tap j ≥ 1 the signal jΔ ago
        wd_hist, wd_at = tap_line(state.wd, meas.wd, i, m)
        wdd_hist, wdd_at = tap_line(state.wdd, meas.wdd, i, m)
        wd_at = jnp.concatenate([meas.wd[None], wd_at])
        wdd_at = jnp.concatenate([meas.wdd[None], wdd_at])
        if self.fir_start == "wiener":
            v, a = self._filling_start(params, wd_at, wdd_at, t, dt, m, i)
        else:
            beta = jnp.minimum(t / (self.n_taps * self.sample_s), 1.0)  # the history filled
            v, a = mix(beta, (params.taps @ wd_at, params.taps @ wdd_at), (meas.wd, meas.wdd))
        return (v, a), FIRState(wd_hist, wdd_hist)

    def _filling_start(self, params, wd_at, wdd_at, t, dt, m, phase):
        """``fir_start = "wiener"``: row k of ``start`` on the k taps that hold readings
        (:func:`filling_start`), from row 0's zero before the first reading arrives, engaged
        over ``engage_s`` from then; the tuned taps take over from the last row over the
        sample after the history is full, as one more row would."""
        p = self.n_taps
        table = start_table(self.start, wd_at.dtype)
        n = self.crane_delay_steps
        since = jnp.round(t / dt).astype(jnp.int32) - n  # steps since the first reading
        # taps j >= 1 count as filled_taps counts them; p + 1 of those: the take-over done
        k = jnp.where(since >= 0, 1 + filled_taps(t, dt, n, m, p + 1), 0)
        # a tap j >= 1 arrives on a sample; tap 0 at τ, which need not be one
        alpha = phase.astype(wd_at.dtype) / m
        alpha = jnp.where(k == 1, jnp.clip(since.astype(wd_at.dtype) / m, 0.0, 1.0), alpha)

        def by_row(j):
            rows = jnp.where(j > p, params.taps, table[jnp.clip(j, 0, p)])
            return rows @ wd_at, rows @ wdd_at

        v, a = filling_start(by_row, k, alpha)
        if self.engage_s > 0:
            x = jnp.clip((t - n * dt) / self.engage_s, 0.0, 1.0)
            g = x * x * (3.0 - 2.0 * x)  # smooth: the winch's acceleration does not step
            v, a = g * v, g * a
        return v, a

    def step(self, params, state, meas: Measurement, plant, t, dt):
        v, a = meas.filtered
        return cancel_crane_tip(plant, meas, v, a, params.k_pos), state
