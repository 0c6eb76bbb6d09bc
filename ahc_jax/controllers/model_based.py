"""Model-based controllers on a regulated output of relative degree ρ (SPEC §5, thesis ch. 3).

All four share one mechanism: from the measured state x̂ and crane-tip motion, Lie derivatives
of the output h along the model's drift f (nested ``jvp``, :mod:`ahc_jax.lie`) give
e, ė, …, e^(ρ−1), L_f^ρ h and L_g L_f^(ρ−1) h; each law then picks the ρ-th derivative v it wants
and inverts u = (v − L_f^ρ h + r^(ρ)) / (L_g L_f^(ρ−1) h):

- ``fl_pd`` (thesis A.1): v = −Σ k_i e^(i), poles placed on the integrator chain.
- ``smc`` (thesis 3.2): s = (d/dt + λ)^(ρ−1) e, equivalent control making ṡ = 0, plus the
  switching term −k·sw(s/φ) with sw = sgn (fidelity), sat or tanh (smooth: gradients pass).
- ``ngpc`` (thesis 3.3, Chen, Ballance & Gawthrop 2003): v = −K M_ρ with K from the T-matrix
  of the Taylor-series prediction over the horizon T (a differentiable leaf).
- ``smc+ngpc`` (thesis 4.3): the NGPC law plus SMC's switching term on s; its ``blend`` β
  moves the linear part from NGPC's (β = 0, the thesis's combined law) to SMC's (β = 1: the
  ``smc`` law with the same λ, k, φ, η).

Outputs: ``rope`` e = Δl (ρ = 2 — the thesis's "relative motion"), ``payload``
e = z = r_w ψ + Δl + w (payload heave; ρ = 3 when d_r > 0, 4 when d_r = 0). The derivatives
are taken along the plant *and* the crane tip (state (x, w, ẇ, ẅ, w⃛), see :meth:`errors`), so
e^(i) carries the crane tip's own time derivatives. Crane-tip jerk comes from the predictor
(harmonic, Taylor, Wiener) or, without one, from a finite difference of the measured ẅ.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from .. import lie
from .. import plant as pl
from .base import (
    Controller,
    CraneReading,
    Design,
    StaticTable,
    check_control_every,
    check_integer,
    check_positive,
    sample_phase,
    sample_steps,
    shift_in,
    tap_line,
)
from .fir import (
    TAPS_HOLD,
    check_fir_start,
    check_tune_basis,
    designed_taps,
    filled_taps,
    filling_start,
    is_wiener,
    mix,
    plain_taps,
    start_table,
    start_taps,
    taps_transform,
    wiener_taps,
)

SWITCHING = ("sgn", "sat", "tanh")


def ngpc_gain(T, rho: int, order: int = 0):
    """K (length ρ) of the NGPC law from the T-matrix, for any ρ and control order.

    Minimising ∫_0^T e(t+τ)² dτ over the Taylor prediction e(t+τ) = Σ_i τ^i/i! e^(i) with
    e^(ρ) … e^(ρ+order) free gives the normal equations Γ_uu û = −Γ_uk M_ρ, where
    Γ_ab = T^(a+b+1)/((a+b+1) a! b!); K is the first row of Γ_uu⁻¹ Γ_uk.
    ρ = 1: K = 3/(2T); ρ = 2: K = [10/(3T²), 5/(2T)].
    """
    n = rho + order + 1
    a = jnp.arange(n)
    fact = jnp.asarray([math.factorial(i) for i in range(n)], jnp.asarray(T).dtype)
    s = a[:, None] + a[None, :]
    gam = T ** (s + 1) / ((s + 1) * fact[:, None] * fact[None, :])
    guu, guk = gam[rho:, rho:], gam[rho:, :rho]
    return jnp.linalg.solve(guu, guk)[0]


def _dot(c, e):
    """Σ c_i e_i over the ρ entries, written out (no stack and reduction per step)."""
    return sum(c[i] * e[i] for i in range(len(e)))


def sliding_coefficients(lam, rho: int):
    """Coefficients c_i of s = Σ_{i<ρ} c_i e^(i) = (d/dt + λ)^(ρ−1) e (c_{ρ−1} = 1)."""
    return jnp.stack([math.comb(rho - 1, i) * lam ** (rho - 1 - i) for i in range(rho)])


def reaching(c, e, s, eta):
    """SMC's linear part, the e^(ρ) that makes ṡ = −η s: ṡ = Σ_{i<ρ−1} c_i e^(i+1) + e^(ρ), so
    e^(ρ) = −Σ_{i<ρ−1} c_i e^(i+1) − η s (``smc``, and ``smc+ngpc``'s blend)."""
    return -_dot(c[:-1], e[1:]) - eta * s


def switch(s, phi, kind: str):
    """sw(s/φ): sgn, sat or tanh; φ = 0 (a boundary layer of none) is their limit, sgn (before,
    s/0 made the run non-finite at s = 0, where it starts at rest)."""
    check_switching(kind)
    if kind == "sgn":
        return jnp.sign(s)
    layer = phi > 0
    ratio = s / jnp.where(layer, phi, 1.0)  # (the double where: no 0/0 in the gradient)
    smooth = jnp.clip(ratio, -1.0, 1.0) if kind == "sat" else jnp.tanh(ratio)
    return jnp.where(layer, smooth, jnp.sign(s))


def check_switching(kind) -> None:
    """ValueError naming ``controller.switching`` unless it is one of :data:`SWITCHING`
    (checked where the law is built, not when it is first traced)."""
    if kind not in SWITCHING:
        raise ValueError(f"controller.switching = {kind!r}: use one of {list(SWITCHING)}")


PREDICTORS = ("none", "taylor", "harmonic", "wiener", "fir")
#: predict = "fir": what predicts while the filter's history fills ("wiener": the optimal
#: predictor from the samples there are, once there are START_MIN_TAPS of them)
FIR_STARTS = ("harmonic", "wiener")


class ModelState(NamedTuple):
    x_model: pl.State  # internal model's state now (delay compensation; four scalars, so
    # that under vmap no [n, 4] array is stacked, transposed and sliced per step)
    transition: jax.Array  # [4, 4] how a plant–model mismatch evolves over the delay (Φ(τ))
    u_applied: jax.Array  # the input the model was last driven by (what the winch delivers:
    # the command within u_limit and, update to update, within rate_limit)


class CraneFilterState(NamedTuple):
    """The crane-tip predictor's state (:meth:`ModelBased.crane_filter`)."""

    wdd_prev: jax.Array  # previous measured ẅ (crane-tip jerk by finite difference)
    s_ww: jax.Array  # running Σ w² (harmonic predictor's frequency estimate)
    s_wa: jax.Array  # running Σ w ẅ
    taps: jax.Array  # [p] measured crane tip every sample_s, newest first (wiener; else [0])
    fir: tuple = ()  # ([p] registers of the measured w, ẇ, ẅ, newest first: predict = "fir")


@dataclass(frozen=True)
class ModelBased(Controller):
    """Shared machinery; subclasses implement :meth:`law` (the wanted e^(ρ) given e-derivatives).

    Delay compensation (``predict`` ≠ "none", ``delay_steps`` = n > 0): the controller runs its
    own copy of the plant driven by the inputs it applied and by its prediction of the crane
    tip, has the engine delay the copy's state by n steps (:meth:`aux`, returned in
    ``Measurement.aux``), and estimates the present state as
    x̂(t) = x_model(t) + Φ(τ) (x_meas(t−τ) − x_model(t−τ)): a Smith predictor on the nonlinear
    model whose plant–model mismatch is carried over the delay by the transition matrix of the
    model linearised at rest (``smith = "plain"``: Φ = I, the textbook form, which leaves the
    lightly damped rope mode of the mismatch ringing). Before the first measurement arrives
    (t < τ) the controller holds u = 0.
    The crane tip over the delay is extrapolated either by the thesis's Taylor series
    (``taylor``: w + ẇτ + ẅτ²/2), or (``harmonic``) by a rotation at the dominant frequency
    ω̂² = −Σ w ẅ / Σ w², estimated on line with a forgetting time ``forget_s`` (a params leaf of
    every model-based controller: a predictor setting a tuner can change; ω̂² is also the
    exosystem's w⁗ = −ω̂² ẅ in the Lie derivatives), or
    (``wiener``) by the optimal linear predictor of the design sea state's spectrum
    (:func:`ahc_jax.prediction.wiener_table`: ``history_s`` of measured crane tip sampled every
    ``sample_s``; the table is set from the scenario's [wave], the sea state the controller is
    designed for — in practice estimated from the last half hour of MRU data), or (``fir``) by
    a tunable FIR filter: ``taps`` h (a params leaf of p = history_s / sample_s entries, newest
    first) weigh the measured w, ẇ and ẅ alike, ŵ = Σ_j h_j w_m(t − jΔ), j = 1 … p, Δ =
    sample_s, so that the predicted ẇ and ẅ are the derivatives of the predicted w; w⃛ =
    −ω̂² ẇ̂ as in the harmonic predictor. Every tap is interpolated between two samples: with
    the present reading as an exact tap 0 (as ``type = "fir"`` has it) the other taps'
    interpolation error is left uncancelled, in proportion to h_0, and with the large taps of
    a narrow-band sea that ripple at the sampling rate made a high-gain loop ring (measured:
    docs/tuning.md, thirty-first session). ``taps = "wiener"`` starts them at the optimal
    predictor of the design sea's crane-tip rate over τ + Δ, and ``tune_basis = "whitened"``
    lets a tuner move them in that sea's whitened coordinates. Until the history holds
    readings (t < τ + (p + 1)Δ) the prediction is the harmonic one's, and the filter takes
    over from it linearly over ``fir_blend_s`` (0: at once). Its default, 0.25 s, is one
    sample of the shipped configs' filter: with the 2 s of the first version the thirty-second
    session's tuned set left the payload heaving up to 0.50 m in 10–12 s on Tp 9 s, while the
    harmonic prediction still weighed in, against 0.22 m with 0.25 s and 0.21 m from 12 s on
    (docs/tuning.md, thirty-third session). With ``fir_start = "wiener"`` the prediction
    while the history fills is instead the optimal one from the k taps that hold readings
    (:func:`ahc_jax.prediction.fir_start_taps` for the design sea, once k >= START_MIN_TAPS,
    from τ + 2Δ): on that set it cut the payload's largest heave over 16 members in 3–9.25 s
    from 0.95 to 0.33 m and in 10–12 s from 0.43 to 0.14 m on Tp 9 s (thirty-fourth
    session). The crane tip is predicted over its own channel's delay (``crane_delay_steps``;
    −1: ``delay_steps``).
    """

    output: str = "rope"
    rho: int = 0  # relative degree; 0: 2 for "rope", 3 for "payload" (set 4 when d_r = 0)
    predict: str = "none"
    delay_steps: int = 0
    crane_delay_steps: int = -1
    history_s: float = 8.0
    sample_s: float = 0.2
    fir_blend_s: float = 0.25  # predict = "fir": the filter takes over over this time [s]
    fir_start: str = "harmonic"  # predict = "fir": the prediction while its history fills
    start: StaticTable | None = None  # [p + 1, p] fir_start = "wiener": row k from k samples
    smith: str = "transition"  # "plain": x̂ = x_model + δ(t − τ); "transition": + Φ(τ) δ(t − τ)
    wiener: StaticTable | None = None  # [m, 4, p] (predict = "wiener": see :meth:`designed`)
    tune_basis: str = "taps"  # predict = "fir": what a tuner moves, the taps or "whitened" θ
    basis: StaticTable | None = None  # [p, p] taps = W θ (predict = "fir", "whitened")
    u_limit: float = math.inf  # |u| the winch can deliver (set from [plant] max_winch_speed): the
    # internal model is driven by the command clipped to it, what the plant really gets (the
    # engine applies the plant's limit; the command itself is returned unclipped, so that the
    # saturation metrics see it)
    rate_limit: float = math.inf  # |du/dt| the winch follows (set from [sensors] rate_limit):
    # the internal model is driven by the command slewed to it as the engine slews the plant's
    # (unslewed, the model ran ahead of a rate-limited winch and the command ran away)
    control_every: int = 1  # simulation steps per controller update ([sim] control_period / dt):
    # the internal model, the jerk difference and the forgetting advance by that period
    design_fields: ClassVar = ("wiener", "basis", "start")

    def __post_init__(self):
        if self.output not in ("rope", "payload"):
            raise ValueError(f"controller.output = {self.output!r}: use 'rope' or 'payload'")
        if self.rho not in (0, 1, 2, 3, 4, 5, 6):
            raise ValueError(f"controller.rho = {self.rho!r}: use 0 (automatic) or 1..6")
        if self.predict not in PREDICTORS:
            raise ValueError(
                f"controller.predict = {self.predict!r}: use one of {list(PREDICTORS)}"
            )
        if self.smith not in ("plain", "transition"):
            raise ValueError(f"controller.smith = {self.smith!r}: use 'plain' or 'transition'")
        check_control_every(self.control_every)
        check_integer("delay_steps", self.delay_steps, 0)
        check_integer("crane_delay_steps", self.crane_delay_steps, -1)
        check_positive("u_limit", self.u_limit)
        check_positive("rate_limit", self.rate_limit)
        if self.compensating and self.delay_steps % self.control_every:
            raise ValueError(
                f"controller.delay_steps = {self.delay_steps}: the compensated delay must be a "
                f"whole number of control periods ({self.control_every} steps)"
            )
        check_positive("history_s", self.history_s)
        check_positive("sample_s", self.sample_s)
        check_positive("fir_blend_s", self.fir_blend_s, strict=False)
        check_fir_start(self.fir_start, FIR_STARTS)
        check_tune_basis(self.tune_basis)

    @property
    def n_taps(self) -> int:
        """Taps of the ``fir`` predictor (history_s / sample_s, at least 1); 0 for the others."""
        return max(1, int(round(self.history_s / self.sample_s))) if self.predict == "fir" else 0

    def taps_default(self, dtype):
        """The ``taps`` leaf's default: (1, 0, …), no prediction (``fir``); else empty."""
        return plain_taps(self.n_taps, dtype)

    def relative_degree(self, plant=None) -> int:
        """Static (shapes depend on it): the output's relative degree (tested in test_plant)."""
        if self.rho:
            return self.rho
        return 2 if self.output == "rope" else 3

    @property
    def compensating(self) -> bool:
        return self.predict != "none" and self.delay_steps > 0

    @property
    def crane_steps(self) -> int:
        """Steps of delay on the crane-tip channel that its predictor spans."""
        if self.predict == "none":
            return 0
        return self.delay_steps if self.crane_delay_steps < 0 else self.crane_delay_steps

    def compensated_delays(self, dt):
        """Rope and winch: τ = delay_steps·dt, which the Smith predictor spans (it compares the
        measured state with its model's of τ ago); the crane tip: crane_steps·dt, its
        predictor's horizon. A fresher reading is held to these (:meth:`reading_delays`):
        used as if it were that old, it is a mismatch the transition matrix carries forward.
        Before the hold, SMC on payload heave (harmonic prediction, 1 s delay, JONSWAP Hs 3 m /
        Tp 9 s, seed 0, 15 s) gave rms Δl 0.34 m with the winch encoder undelayed and 0.30 m
        with the load cell undelayed, against 0.027 m with both 1 s late; held, a faster
        sensor is never worse than the design's delay (tested)."""
        out = {"crane": self.crane_steps * dt} if self.crane_steps else {}
        if self.compensating:
            out |= {"rope": self.delay_steps * dt, "winch": self.delay_steps * dt}
        return out

    def hold_reason(self, group):
        if group == "crane" and self.predict == "fir":
            return TAPS_HOLD
        return super().hold_reason(group)

    def init(self, params, plant, dt):
        dtype = plant.equivalent_mass.dtype
        return ModelState(pl.rest_state(dtype), self._transition(plant, dt), jnp.zeros((), dtype))

    def crane_init(self, params, plant, dt):
        z = jnp.zeros_like(plant.equivalent_mass)
        table = self._wiener_table()
        p = 0 if table is None else table.shape[2]
        # the fir registers hold p + 1 samples: the taps read between them (crane_filter)
        fir = tuple(jnp.zeros(self.n_taps + 1, z.dtype) for _ in range(3)) if self.n_taps else ()
        return CraneFilterState(z, z + 1e-12, z, jnp.zeros(p, z.dtype), fir)

    def _transition(self, plant, dt):
        """Φ(τ) = exp(A τ), A = ∂f/∂x of the model at rest (``smith = "transition"``), else I.

        The mismatch δ = x − x_model between plant and model is not driven by u (both get it);
        it evolves by the plant's free dynamics, chiefly the lightly damped rope–payload mode
        (ω_n ≈ 7 rad/s: ω_n τ ≈ 7 rad over a 1 s delay). The plain Smith predictor adds
        δ(t − τ) as it was τ ago; the transition form propagates it to now, Φ(τ) δ(t − τ).
        """
        eye = jnp.eye(4, dtype=plant.equivalent_mass.dtype)
        if not self.compensating or self.smith == "plain":
            return eye
        a = jax.jacfwd(lambda x: pl.drift(plant, x))(jnp.zeros(4, eye.dtype))
        return jax.scipy.linalg.expm(a * (self.delay_steps * dt))

    def designed(self, design: Design) -> ModelBased:
        """``predict = "wiener"``: the predictor's table for its horizon, history and sampling,
        designed for the design sea state; ``fir``: the sampling checked, and the whitened
        basis (``tune_basis = "whitened"``) of that sea."""
        if self.predict == "fir":
            out = designed_taps(self, design)
            if self.fir_start != "wiener" or self.crane_steps == 0:
                return out
            tau = self.crane_steps * design.dt + self.sample_s  # as design_value's taps
            return dataclasses.replace(
                out, start=start_taps(design, tau, self.n_taps, self.sample_s, FIR_STARTS[0])
            )
        if self.predict != "wiener" or self.crane_steps == 0:
            return self
        from .. import prediction

        sea = design.sea("predict = 'wiener'", ", or predict = 'harmonic'")
        sample_steps(self.sample_s, design.dt, self.control_every)
        table = prediction.wiener_table(
            sea,
            self.crane_steps * design.dt,
            design.dt,
            self.history_s,
            self.sample_s,
            design.omega_max,
        )
        return dataclasses.replace(self, wiener=StaticTable(table))

    def design_value(self, name, value, design: Design):
        """``taps = "wiener"`` (predict = "fir"): the optimal linear predictor of the crane-tip
        rate over the crane channel's delay for the design sea state. ``forget_s`` must be
        > 0: with no memory the seed of Σ w² is forgotten and ω̂² = −Σ wẅ / Σ w² is 0/0 at the
        first reading (before, the run went non-finite)."""
        if name == "taps" and self.predict != "fir":
            raise ValueError("controller.taps: a setting of predict = 'fir' only")
        if name == "forget_s":
            check_positive("forget_s", value)
        if name != "taps" or not is_wiener(value):
            return value
        tau = self.crane_steps * design.dt + self.sample_s  # the newest tap is Δ older
        return wiener_taps(design, tau, self.n_taps, self.sample_s)

    def _wiener_table(self):
        """The Wiener predictor's [m, 4, p] coefficients when it is in use, else None."""
        if self.predict != "wiener" or self.crane_steps == 0:
            return None
        if self.wiener is None:
            raise ValueError(
                "controller.predict = 'wiener': needs its table (ahc_jax.prediction.wiener_table "
                "of a design sea state; the scenario builds it from [wave])"
            )
        return self.wiener.a

    def aux_delay(self) -> int:
        return self.delay_steps if self.compensating else 0

    def aux(self, state: ModelState) -> tuple:
        return tuple(state.x_model) if self.compensating else ()

    def errors(self, x, crane, plant, rho, om2=None):
        """(E = (e, …, e^(ρ−1)) a tuple, L_F^ρ e, L_G L_F^(ρ−1) e) at state x, crane (w … w⃛).

        The crane tip is part of the state the derivatives are taken along (an exosystem):
        X = (x, w, ẇ, ẅ, w⃛) with Ẋ = F(X) + G u, F = (f(x; ẇ, ẅ), ẇ, ẅ, w⃛, w⁗) and
        w⁗ = −ω̂² ẅ (the dominant-frequency model; 0 without an estimate). Then
        e = h(X) exactly (Δl, or z = r_w ψ + Δl + w), and every e^(i) includes the crane tip's
        own time derivatives — through the drag's ż and the −ẅ of M8 — that a drift with ẇ, ẅ
        held fixed would miss (for the payload output that omission is a w⃛-sized disturbance
        on e⃛: 62 m/s³ on W1).
        """
        w, wd, wdd, jerk = crane
        snap_gain = -om2 if om2 is not None else jnp.zeros_like(w)
        # a tuple of scalars, not an [8] array: no slicing and concatenation in the nested jvps
        # (3.5× cheaper per step under vmap)
        X = (x[0], x[1], x[2], x[3], w, wd, wdd, jerk)

        def F(X):
            xdot = pl.dynamics(plant, X[:4], 0.0, X[5], X[6])
            return (*xdot, X[5], X[6], X[7], snap_gain * X[6])

        if self.output == "rope":
            h = lambda X: X[0]  # noqa: E731
        else:
            h = lambda X: plant.winch_radius * X[2] + X[0] + X[4]  # noqa: E731
        zero = jnp.zeros_like(w)
        G = (*pl.input_vector(plant), zero, zero, zero, zero)
        vals, lg = lie.derivatives(h, F, G, X, rho)
        return vals[:rho], vals[rho], lg

    def period(self, dt):
        """Time between two calls [s]: one control period."""
        return dt * self.control_every

    def crane_filter(self, params, state: CraneFilterState, meas: CraneReading, t, dt):
        """((crane tip (w, ẇ, ẅ, w⃛) now, predicted over the delay, the dominant-frequency
        estimate ω̂²), the updated statistics): from the crane-tip readings alone."""
        period = self.period(dt)
        decay = jnp.exp(-period / params.forget_s)
        tau = self.crane_steps * dt
        live = t >= tau  # before that no crane-tip reading has arrived: nothing to estimate from
        s_ww = decay * state.s_ww + jnp.where(live, meas.w**2, 0.0)
        s_wa = decay * state.s_wa + jnp.where(live, meas.w * meas.wdd, 0.0)
        jerk = (meas.wdd - state.wdd_prev) / period
        taps = state.taps
        om2 = jnp.maximum(-s_wa / s_ww, 1e-4)
        if self.predict in ("harmonic", "wiener", "fir") and tau > 0:
            # (wiener, fir: until their history holds real measurements, from t = τ + history_s)
            om = jnp.sqrt(om2)
            c, s = jnp.cos(om * tau), jnp.sin(om * tau)
            w = meas.w * c + meas.wd / om * s
            wd = -meas.w * om * s + meas.wd * c
            crane = (w, wd, -om2 * w, -om2 * wd)
        elif self.predict == "taylor" and tau > 0:
            crane = (
                meas.w + meas.wd * tau + 0.5 * meas.wdd * tau**2 + jerk * tau**3 / 6,
                meas.wd + meas.wdd * tau + 0.5 * jerk * tau**2,
                meas.wdd + jerk * tau,
                jerk,
            )
        else:
            crane = (meas.w, meas.wd, meas.wdd, jerk)
        fir = state.fir
        if fir and tau > 0:
            m = sample_steps(self.sample_s, dt, self.control_every)
            i = sample_phase(t, dt, m)
            lines = [tap_line(r, now, i, m) for r, now in zip(fir, meas, strict=True)]
            fir = tuple(r for r, _ in lines)
            # the taps weigh t − jΔ, j = 1 … p, all interpolated alike (see the class doc)
            w, wd, wdd = (params.taps @ at for _, at in lines)
            full = tau + (self.n_taps + 1) * self.sample_s  # real readings from then on
            if self.fir_start == "wiener":
                crane = self._filling_start(lines, crane, om2, t, dt, m, i)
            if self.fir_blend_s > 0:
                beta = jnp.clip((t - full) / self.fir_blend_s, 0.0, 1.0)
            else:
                beta = jnp.where(t >= full, 1.0, 0.0)
            crane = mix(beta, (w, wd, wdd, -om2 * wd), crane)
        table = self._wiener_table()
        if table is not None:
            m, _, p = table.shape
            i = sample_phase(t, dt, m)
            taps = shift_in(taps, meas.w, i)
            c = jnp.asarray(table, meas.w.dtype)[i] @ taps  # (w, ẇ, ẅ, w⃛)
            ready = t >= tau + p * m * dt
            crane = jax.tree.map(
                lambda a, b: jnp.where(ready, a, b), (c[0], c[1], c[2], c[3]), crane
            )
        return (crane, om2), CraneFilterState(meas.wdd, s_ww, s_wa, taps, fir)

    def _filling_start(self, lines, crane, om2, t, dt, m, phase):
        """``fir_start = "wiener"``: while the history fills, row k of ``start`` on the k taps
        that hold readings (:func:`~ahc_jax.controllers.fir.filling_start`); ``crane``, the
        harmonic prediction, while k < START_MIN_TAPS."""
        p = self.n_taps
        k = filled_taps(t, dt, self.crane_steps, m, p + 1)  # p + 1: the last row's blend done
        table = start_table(self.start, lines[0][1].dtype)

        def by_row(j):
            rows = table[jnp.clip(j, 0, p)]
            w, wd, wdd = (rows @ at for _, at in lines)
            return (w, wd, wdd, -om2 * wd)

        return filling_start(by_row, k, phase.astype(table.dtype) / m, crane)

    def step(self, params, state: ModelState, meas, plant, t, dt):
        rho = self.relative_degree(plant)
        x_meas = (meas.dl, meas.dld, meas.psi, meas.psid)
        crane, om2 = meas.filtered
        if self.compensating:
            # x̂ = x_model + Φ δ, written out over the scalars: a [4, 4] @ [4] product is a
            # separate dot per step under vmap (about a fifth of the step under a JVP, profiled)
            d = [a - b for a, b in zip(x_meas, meas.aux, strict=True)]
            phi = state.transition
            x = tuple(state.x_model[i] + sum(phi[i, j] * d[j] for j in range(4)) for i in range(4))
        else:
            x = x_meas
        e, lfr, lg = self.errors(x, crane, plant, rho, om2)
        u_cmd = (self.law(params, e, rho) - lfr) / lg
        if self.compensating:
            # until the first measurements arrive (t < τ) there is nothing to act on: hold
            u_cmd = jnp.where(t >= max(self.delay_steps, self.crane_steps) * dt, u_cmd, 0.0)
            # the model is driven by what the winch delivers; the plant's own limit is applied by
            # the engine, so the command itself goes out unclipped and the saturation metrics (and
            # their penalties) see it
            lim = self.u_limit
            u = jnp.clip(u_cmd, -lim, lim) if math.isfinite(lim) else u_cmd
            h = self.period(dt)
            if math.isfinite(self.rate_limit):  # as the engine slews the plant's input
                u = pl.slewed(u, state.u_applied, self.rate_limit * h)
            # advance the internal model to the next call (one control period) with the
            # predicted crane tip (its rate and acceleration carried over by the predicted jerk)
            _, wd, wdd, jerk = crane
            wave3 = tuple(
                (wd + wdd * s + 0.5 * jerk * s * s, wdd + jerk * s) for s in (0, h / 2, h)
            )
            x_next = pl.rk4_step(plant, state.x_model, u, wave3, h)
        else:
            x_next, u = state.x_model, state.u_applied
        return u_cmd, state._replace(x_model=x_next, u_applied=u)

    @staticmethod
    def forget_default(dtype):
        """The ``forget_s`` leaf's default: 30 s (a few periods of a swell)."""
        return jnp.asarray(30.0, dtype)

    def transforms(self):
        # NGPC's horizon: the Taylor prediction is only meaningful over a few seconds
        out: dict = {"horizon": ("bounded", 0.01, 5.0)}
        if self.predict == "fir":
            out["taps"] = taps_transform(self.tune_basis, self.basis)
        return out

    def tunable(self):
        # the taps are a leaf of the fir predictor only (empty for the others)
        return tuple(n for n in self.Params._fields if n != "taps" or self.predict == "fir")

    def law(self, params, e, rho):
        raise NotImplementedError


class FLPDParams(NamedTuple):
    poles: jax.Array  # [ρ] real closed-loop poles [1/s] (negated: positive values)
    forget_s: jax.Array  # forgetting time of the crane-tip frequency estimate [s] (ModelBased)
    taps: jax.Array  # [history_s / sample_s] the fir predictor's taps ([0] for the others)


@dataclass(frozen=True)
class FeedbackLinearisingPD(ModelBased):
    """Input–output linearisation with a linear law on the integrator chain (thesis A.1)."""

    name: ClassVar[str] = "fl_pd"
    Params: ClassVar = FLPDParams

    def default_params(self, plant, dt):
        rho = self.relative_degree(plant)
        d = plant.equivalent_mass.dtype
        return FLPDParams(jnp.full((rho,), 8.0, d), self.forget_default(d), self.taps_default(d))

    def law(self, params, e, rho):
        # Π (s + p_i) = s^ρ + Σ k_i s^i ; v = −Σ k_i e^(i)
        coeffs = jnp.ones((1,), params.poles.dtype)
        for i in range(rho):
            coeffs = jnp.convolve(
                coeffs, jnp.stack([jnp.ones_like(params.poles[i]), params.poles[i]])
            )
        k = coeffs[1:][::-1]  # k_0 … k_{ρ−1}
        return -_dot(k, e)


class SMCParams(NamedTuple):
    lam: jax.Array  # λ [1/s]
    k: jax.Array  # switching gain [units of e^(ρ)]
    phi: jax.Array  # boundary layer [units of s]
    eta: jax.Array  # linear reaching gain [1/s]
    forget_s: jax.Array  # forgetting time of the crane-tip frequency estimate [s] (ModelBased)
    taps: jax.Array  # [history_s / sample_s] the fir predictor's taps ([0] for the others)


@dataclass(frozen=True)
class SMC(ModelBased):
    """Sliding mode: s = (d/dt + λ)^(ρ−1) e; ṡ = −η s − k·sw(s/φ)."""

    switching: str = "tanh"
    name: ClassVar[str] = "smc"
    Params: ClassVar = SMCParams

    def __post_init__(self):
        super().__post_init__()
        check_switching(self.switching)

    def default_params(self, plant, dt):
        d = plant.equivalent_mass.dtype
        gains = (jnp.asarray(v, d) for v in (10.0, 0.5, 0.05, 5.0))
        return SMCParams(*gains, self.forget_default(d), self.taps_default(d))

    def sliding(self, params, e, rho):
        c = sliding_coefficients(params.lam, rho)
        return _dot(c, e), c

    def law(self, params, e, rho):
        s, c = self.sliding(params, e, rho)
        return reaching(c, e, s, params.eta) - params.k * switch(s, params.phi, self.switching)


class NGPCParams(NamedTuple):
    horizon: jax.Array  # T [s]
    forget_s: jax.Array  # forgetting time of the crane-tip frequency estimate [s] (ModelBased)
    taps: jax.Array  # [history_s / sample_s] the fir predictor's taps ([0] for the others)


@dataclass(frozen=True)
class NGPC(ModelBased):
    """Nonlinear generalised predictive control, control order 0 or more (Chen et al. 2003)."""

    order: int = 0
    name: ClassVar[str] = "ngpc"
    Params: ClassVar = NGPCParams

    def __post_init__(self):
        super().__post_init__()
        check_integer("order", self.order, 0)  # (else an IndexError when first traced)

    def default_params(self, plant, dt):
        d = plant.equivalent_mass.dtype
        return NGPCParams(jnp.asarray(0.3, d), self.forget_default(d), self.taps_default(d))

    def law(self, params, e, rho):
        return -_dot(ngpc_gain(params.horizon, rho, self.order), e)


class SMCNGPCParams(NamedTuple):
    horizon: jax.Array
    lam: jax.Array
    k: jax.Array
    phi: jax.Array
    eta: jax.Array  # SMC's linear reaching gain [1/s]: acts only through blend > 0
    blend: jax.Array  # β in [0, 1]: the linear part's share that is SMC's (0: all NGPC's)
    forget_s: jax.Array  # forgetting time of the crane-tip frequency estimate [s] (ModelBased)
    taps: jax.Array  # [history_s / sample_s] the fir predictor's taps ([0] for the others)


@dataclass(frozen=True)
class SMCNGPC(ModelBased):
    """NGPC plus the sliding-mode switching term for robustness (thesis 4.3), with a blend of
    the two laws' linear parts: e^(ρ) = (1 − β)·(−K M_ρ) + β·(eq − η s) − k·sw(s/φ), eq − η s
    being the ``smc`` law's (the equivalent control making ṡ = −η s). β = 0, the default, is
    the thesis's combined law; β = 1 is the ``smc`` law with the same λ, k, φ, η."""

    switching: str = "tanh"
    order: int = 0
    name: ClassVar[str] = "smc+ngpc"
    Params: ClassVar = SMCNGPCParams

    def __post_init__(self):
        super().__post_init__()
        check_switching(self.switching)
        check_integer("order", self.order, 0)

    def default_params(self, plant, dt):
        d = plant.equivalent_mass.dtype
        gains = (jnp.asarray(v, d) for v in (0.3, 10.0, 0.5, 0.05, 5.0, 0.0))
        return SMCNGPCParams(*gains, self.forget_default(d), self.taps_default(d))

    def transforms(self):
        return {**super().transforms(), "blend": ("bounded", 0.0, 1.0)}

    def tunable(self):
        # blend's default 0 is its bound, where the tuner's logistic transform cannot start,
        # and eta acts only through it: both are tuned when [tune] params names them (with
        # blend started inside (0, 1))
        return tuple(n for n in super().tunable() if n not in ("blend", "eta"))

    def law(self, params, e, rho):
        c = sliding_coefficients(params.lam, rho)
        s = _dot(c, e)
        v = -_dot(ngpc_gain(params.horizon, rho, self.order), e)
        smc = reaching(c, e, s, params.eta)  # SMC.law without its switching term
        b = params.blend
        return ((1 - b) * v + b * smc) - params.k * switch(s, params.phi, self.switching)
