"""Crane-tip heave disturbances (SPEC §3): sums of sines, JONSWAP / Pierson–Moskowitz seas,
a 1-DOF vessel heave RAO, and measured records.

Two representations reach the simulator, both pytrees of arrays:

- :class:`SineWave` — w(t) = Σ a_i sin(ω_i t + φ_i) (few components). Inside the scan it is
  advanced by phasor rotation (:func:`phasor_rotate`), re-anchored exactly at every block start:
  f64 ``sin`` is a scalar libm call here and XLA fuses sine tables into their consumers, so
  block-level sine grids cost ~100 ns per point; a rotation costs six flops.
- :class:`TableWave` — a quintic Hermite spline through (w, ẇ, ẅ) at nodes spaced ``h`` apart.
  Irregular seas are synthesised onto the nodes by one inverse FFT per member; inside the scan a
  step then costs one polynomial evaluation instead of hundreds of sines per RK4 stage (with the
  spectrum cut at ω_max = 6 rad/s and h = 0.05 s the interpolation error is ~1e-8 of w).

``crane_tip(wave, t)`` gives (w, ẇ, ẅ) [m, m/s, m/s²], positive down, at any array of times.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax.plant import GRAVITY


class SineWave(NamedTuple):
    """w(t) = Σ a_i sin(ω_i t + φ_i). Arrays [n_components]: m, rad/s, rad."""

    amplitudes: jax.Array
    omegas: jax.Array
    phases: jax.Array


class TableWave(NamedTuple):
    """Quintic Hermite spline: ``coeffs`` [n_intervals, 6] in local s ∈ [0, 1), spacing ``h`` [s]."""

    coeffs: jax.Array
    h: jax.Array


Wave = SineWave | TableWave


def thesis_w1(dtype=jnp.float64) -> SineWave:
    """W1 = 0.5 sin 5t (thesis)."""
    return sine_wave([0.5], [5.0], [0.0], dtype)


def thesis_w2(dtype=jnp.float64) -> SineWave:
    """W2 = 0.8 sin 0.5t − 0.8 sin(0.5t − 0.9) (thesis)."""
    return sine_wave([0.8, -0.8], [0.5, 0.5], [0.0, -0.9], dtype)


def sine_wave(amplitudes, omegas, phases, dtype=jnp.float64) -> SineWave:
    return SineWave(*(jnp.asarray(v, dtype) for v in (amplitudes, omegas, phases)))


def crane_tip(wave: Wave, t) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(w, ẇ, ẅ) [m, m/s, m/s²] at times t (any shape), each of t's shape."""
    if isinstance(wave, SineWave):
        t = jnp.asarray(t)[..., None]
        ph = wave.omegas * t + wave.phases
        s, c = jnp.sin(ph), jnp.cos(ph)
        a, om = wave.amplitudes, wave.omegas
        w = jnp.sum(a * s, -1)
        wd = jnp.sum(a * om * c, -1)
        wdd = -jnp.sum(a * om * om * s, -1)
        return w, wd, wdd
    if isinstance(wave, TableWave):
        n = wave.coeffs.shape[0]
        u = jnp.asarray(t) / wave.h
        j = jnp.clip(jnp.floor(u), 0, n - 1).astype(jnp.int32)
        s = u - j
        c = wave.coeffs[j]  # [..., 6]
        w = c[..., 0] + s * (
            c[..., 1] + s * (c[..., 2] + s * (c[..., 3] + s * (c[..., 4] + s * c[..., 5])))
        )
        d1 = c[..., 1] + s * (
            2 * c[..., 2] + s * (3 * c[..., 3] + s * (4 * c[..., 4] + s * 5 * c[..., 5]))
        )
        d2 = 2 * c[..., 2] + s * (6 * c[..., 3] + s * (12 * c[..., 4] + s * 20 * c[..., 5]))
        return w, d1 / wave.h, d2 / wave.h**2
    raise TypeError(f"unknown wave type {type(wave).__name__}")


class Phasor(NamedTuple):
    """State of a sum of sines advanced by rotation: sin/cos(ω_i t + φ_i), each [n_components]."""

    s: jax.Array
    c: jax.Array


def phasor_at(wave: SineWave, t) -> Phasor:
    """The exact phasor at time t (one sincos per component)."""
    ph = wave.omegas * t + wave.phases
    return Phasor(jnp.sin(ph), jnp.cos(ph))


def phasor_rotate(p: Phasor, rot: Phasor) -> Phasor:
    """Advance by the angle whose (sin, cos) is ``rot``: 4 multiplies and 2 adds per component."""
    return Phasor(p.s * rot.c + p.c * rot.s, p.c * rot.c - p.s * rot.s)


def phasor_eval(wave: SineWave, p: Phasor):
    """(w, ẇ, ẅ) from a phasor."""
    a, om = wave.amplitudes, wave.omegas
    return jnp.sum(a * p.s), jnp.sum(a * om * p.c), -jnp.sum(a * om * om * p.s)


def crane_tip_grid(wave: Wave, t0, dt, n: int):
    """(w, ẇ, ẅ) on the uniform grid t0 + j·dt, j < n, each [n] (block-level evaluation)."""
    return crane_tip(wave, t0 + dt * jnp.arange(n, dtype=jnp.asarray(t0).dtype))


def hermite_table(values, h) -> TableWave:
    """Quintic Hermite coefficients from nodal (w, ẇ, ẅ) values [n_nodes, 3] spaced h [s]."""
    values = jnp.asarray(values)
    y0, y1 = values[:-1], values[1:]
    c0 = y0[:, 0]
    c1 = h * y0[:, 1]
    c2 = 0.5 * h * h * y0[:, 2]
    delta = y1[:, 0] - (c0 + c1 + c2)
    d = h * y1[:, 1] - (c1 + 2 * c2)
    s2 = h * h * y1[:, 2] - 2 * c2
    c3 = 10 * delta - 4 * d + 0.5 * s2
    c4 = -15 * delta + 7 * d - s2
    c5 = 6 * delta - 3 * d + 0.5 * s2
    return TableWave(jnp.stack([c0, c1, c2, c3, c4, c5], -1), jnp.asarray(h, values.dtype))


# ----- spectra ----------------------------------------------------------------------------


def dnv_gamma(hs, tp):
    """DNV-RP-C205 peak-enhancement rule: γ = 5 for Tp/√Hs ≤ 3.6, 1 for ≥ 5, else exp(5.75 − 1.15 Tp/√Hs)."""
    r = tp / jnp.sqrt(hs)
    return jnp.where(r <= 3.6, 5.0, jnp.where(r >= 5.0, 1.0, jnp.exp(5.75 - 1.15 * r)))


#: DNV-RP-C205's limiting sea-state steepness S_p = 2π Hs / (g Tp²) (its sea-state steepness
#: criteria, for want of site data): 1/15 for Tp <= 8 s, 1/25 for Tp >= 15 s, linear between.
#: A steeper sea breaks; linear (Airy) synthesis, which the tool uses, does not describe it.
STEEPNESS_LIMIT = ((8.0, 1 / 15), (15.0, 1 / 25))


def steepness(hs: float, tp: float) -> float:
    """A sea state's steepness S_p = Hs / λ_p, λ_p = g Tp² / 2π its peak's deep-water wavelength."""
    return 2 * math.pi * hs / (GRAVITY * tp**2)


def steepness_limit(tp: float) -> float:
    """The steepest sea that does not break at peak period ``tp`` (:data:`STEEPNESS_LIMIT`)."""
    (t0, s0), (t1, s1) = STEEPNESS_LIMIT
    return float(np.interp(tp, [t0, t1], [s0, s1]))


def breaking(hs: float, tp: float) -> bool:
    """Whether (Hs, Tp) is steeper than DNV-RP-C205's limit: a sea that breaks."""
    return steepness(hs, tp) > steepness_limit(tp)


def breaking_note(hs: float, tp: float) -> str | None:
    """The line telling a user that the sea (Hs, Tp) is beyond the steepness limit, with the
    highest Hs that Tp allows; None when it is not."""
    if not breaking(hs, tp):
        return None
    s, lim = steepness(hs, tp), steepness_limit(tp)
    return (
        f"Hs {hs:g} m at Tp {tp:g} s is steeper (S_p = 2π Hs / g Tp² = 1/{1 / s:.3g}) than "
        f"DNV-RP-C205's limit for that Tp (1/{1 / lim:.3g}, Hs <= {hs * lim / s:.3g} m): such a "
        "sea breaks, and the linear wave synthesis used here does not describe it"
    )


def jonswap(omega, hs, tp, gamma=None):
    """JONSWAP spectrum S(ω) [m²·s/rad], ω in rad/s (DNV-RP-C205 eq. 3.5.5.1).

    γ = None applies the DNV rule; γ = 1 is Pierson–Moskowitz. ∫ S dω = Hs²/16 (4√m0 = Hs)
    up to the normalisation's small error (1 − 0.287 ln γ, DNV's approximation).
    """
    omega = jnp.asarray(omega)
    if gamma is None:
        gamma = dnv_gamma(hs, tp)
    wp = 2 * jnp.pi / tp
    safe = jnp.where(omega > 0, omega, 1.0)  # double-where: no NaN gradient at ω = 0
    sigma = jnp.where(safe <= wp, 0.07, 0.09)
    pm = (5.0 / 16.0) * hs**2 * wp**4 * safe**-5 * jnp.exp(-1.25 * (safe / wp) ** -4)
    peak = gamma ** jnp.exp(-0.5 * ((safe - wp) / (sigma * wp)) ** 2)
    return jnp.where(omega > 0, (1 - 0.287 * jnp.log(gamma)) * pm * peak, 0.0)


def pierson_moskowitz(omega, hs, tp):
    return jonswap(omega, hs, tp, gamma=1.0)


#: ω/ωp nodes for the spectral moments of :func:`tz_over_tp` (below 0.2 the spectrum is
#: exp(-1.25·0.2⁻⁴) ≈ 1e-339 of its scale; above 400 its ω⁻⁵ tail is added in closed form)
_MOMENT_NODES = np.geomspace(0.2, 400.0, 5001)


@jax.jit
def _tz_over_tp(gamma):
    u = jnp.asarray(_MOMENT_NODES)
    s = jonswap(u, 1.0, 2 * jnp.pi, gamma)  # ωp = 1: the moments in units of ωp
    tail = (5.0 / 16.0) * (1 - 0.287 * jnp.log(gamma))  # S → tail·u⁻⁵
    w = _MOMENT_NODES[-1]
    m0 = jnp.trapezoid(s, u) + tail / (4 * w**4)
    m2 = jnp.trapezoid(u**2 * s, u) + tail / (2 * w**2)
    return jnp.sqrt(m0 / m2)


def tz_over_tp(gamma: float) -> float:
    """Tz / Tp of a JONSWAP sea with peak enhancement ``gamma`` (1: Pierson–Moskowitz), Tz =
    2π √(m0 / m2) its mean zero-crossing period: the spectral moments of :func:`jonswap`,
    integrated numerically (the spectrum's shape alone sets the ratio). Pierson–Moskowitz:
    (1.25 π)^(-1/4) = 0.7104 in closed form; γ 3.3: 0.7774; DNV-RP-C205's fit
    0.6673 + 0.05037 γ − 0.006230 γ² + 0.0003341 γ³ agrees within 0.2 % for 1 <= γ <= 7
    (tests/test_waves.py)."""
    return float(_tz_over_tp(float(gamma)))


@functools.lru_cache(maxsize=4096)
def tp_from_tz(hs: float, tz: float, gamma: float | None = None) -> float:
    """The peak period of the JONSWAP sea of significant height ``hs`` whose mean zero-crossing
    period is ``tz`` (a scatter diagram in Hs–Tz, as DNV's are). ``gamma`` None: DNV's rule
    (:func:`dnv_gamma`), which depends on Tp itself, so Tp = Tz / (Tz/Tp)(γ(Hs, Tp)) is
    iterated to a fixed point (γ changes little with Tp there: the map contracts)."""
    if gamma is not None:
        return tz / tz_over_tp(gamma)
    tp = tz / tz_over_tp(1.0)
    for _ in range(100):
        new = tz / tz_over_tp(float(dnv_gamma(hs, tp)))
        if abs(new - tp) <= 1e-12 * tp:
            return new
        tp = new
    raise ValueError(f"Hs {hs:g} m, Tz {tz:g} s: no peak period found for DNV's gamma")


def heave_rao(omega, omega_n, zeta):
    """1-DOF vessel heave RAO H(ω) = ω_n² / (ω_n² − ω² + 2iζω_nω) (complex)."""
    return omega_n**2 / (omega_n**2 - omega**2 + 2j * zeta * omega_n * omega)


class SeaState(NamedTuple):
    """Irregular sea: spectrum settings and an optional heave RAO (omega_n <= 0: RAO = 1)."""

    hs: jax.Array  # m
    tp: jax.Array  # s
    gamma: jax.Array  # peak enhancement; use dnv_gamma(hs, tp) for the DNV rule
    rao_omega_n: jax.Array  # rad/s
    rao_zeta: jax.Array


def sea_state(hs, tp, gamma=None, rao=None, dtype=jnp.float64) -> SeaState:
    g = dnv_gamma(hs, tp) if gamma is None else gamma
    wn, zeta = (0.0, 0.0) if rao is None else rao
    return SeaState(*(jnp.asarray(v, dtype) for v in (hs, tp, g, wn, zeta)))


def crane_spectrum(omega, sea: SeaState):
    """Crane-tip heave spectrum |H(ω)|² S(ω) [m²·s/rad]."""
    s = jonswap(omega, sea.hs, sea.tp, sea.gamma)
    h = heave_rao(omega, sea.rao_omega_n, sea.rao_zeta)
    gain = jnp.where(sea.rao_omega_n > 0, jnp.abs(h) ** 2, 1.0)
    return s * gain


def variance_above(sea: SeaState, omega_max: float) -> float:
    """The fraction of the crane tip's variance (∫ |H|² S dω) at ω > ``omega_max``: what a
    synthesis truncated there leaves out. Integrated on a fine log grid (float64), to 40 ω_p."""
    wp = 2 * np.pi / float(sea.tp)
    omega = np.geomspace(wp / 20, 40 * wp, 20_001)
    f = np.asarray(crane_spectrum(jnp.asarray(omega, jnp.float64), sea), np.float64) * omega
    # ∫ S dω = ∫ S ω d(ln ω), by the trapezoid rule in ln ω
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(np.log(omega)))])
    total = cum[-1]
    if not total > 0:
        return 0.0
    return float(1.0 - np.interp(omega_max, omega, cum, left=0.0, right=total) / total)


class SynthesisGrid(NamedTuple):
    """Static layout of an FFT synthesis: node spacing h [s], FFT length, components kept, the
    build-up ramp's duration [s] (:func:`build_up`; 0: the sea at full height from t = 0), and
    the nodes the table keeps (the run's, from t = 0; 0: the whole FFT period)."""

    h: float
    n_fft: int
    n_components: int
    ramp_s: float = 0.0
    n_nodes: int = 0

    @property
    def d_omega(self) -> float:
        return 2 * math.pi / (self.n_fft * self.h)


def synthesis_grid(
    t_final: float, omega_max: float = 6.0, h: float = 0.05, ramp_s: float = 0.0
) -> SynthesisGrid:
    """Frequencies k·Δω, k = 1..K ≤ ω_max, with a repeat period ≥ 2 t_final (no visible
    periodicity); the table keeps the nodes up to t_final + 1 s (as :func:`sine_table`), 1/4
    to 1/2 of the period: the rest was never read, and at DNV's 3-hour sea state the tables
    of a chunk of members are what fills the memory."""
    n_fft = 1 << max(4, math.ceil(math.log2(2 * (t_final + 1.0) / h)))
    d_omega = 2 * math.pi / (n_fft * h)
    n_nodes = min(n_fft, int(math.ceil((t_final + 1.0) / h)) + 1)
    return SynthesisGrid(h, n_fft, max(1, int(omega_max / d_omega)), float(ramp_s), n_nodes)


@functools.partial(jax.jit, static_argnames=("grid", "amplitudes"))
def synthesize(
    key, sea: SeaState, grid: SynthesisGrid, amplitudes: str = "random_phase"
) -> TableWave:
    """One member's crane-tip heave on the node grid by inverse FFT.

    ``random_phase``: a_k = √(2 S Δω), φ_k ~ U(0, 2π). ``rayleigh``: complex Gaussian
    coefficients (Rayleigh amplitudes with the same mean square). Var w ≈ m0 of the crane spectrum.
    """
    k = jnp.arange(1, grid.n_components + 1)
    dtype = sea.hs.dtype
    omega = (k * grid.d_omega).astype(dtype)
    s = jonswap(omega, sea.hs, sea.tp, sea.gamma)
    if amplitudes == "random_phase":
        # drawn in float64 whatever the run's dtype, so that a seed gives the same sea in
        # float32 and float64 (a float32 draw takes other bits: a different realisation)
        phase = jax.random.uniform(key, omega.shape, jnp.float64, 0.0, 2 * jnp.pi).astype(dtype)
        coef = jnp.sqrt(2 * s * grid.d_omega) * jnp.exp(1j * phase)
    elif amplitudes == "rayleigh":
        re, im = jax.random.normal(key, (2, grid.n_components), jnp.float64).astype(dtype)
        coef = jnp.sqrt(s * grid.d_omega) * (re + 1j * im)
    else:
        raise ValueError(f"wave.amplitudes: unknown value {amplitudes!r}")
    h_rao = heave_rao(omega, sea.rao_omega_n, sea.rao_zeta)
    coef = coef * jnp.where(sea.rao_omega_n > 0, h_rao, 1.0)
    return _table_from_coefficients(coef, omega, grid)


def synthesize_members(
    keys, sea: SeaState, grid: SynthesisGrid, amplitudes: str = "random_phase"
) -> TableWave:
    """Member i's :func:`synthesize` from ``keys[i]`` (tables [n, ...]) in sea state ``sea``,
    or in ``sea``'s member i where its leaves are [n]. One member at a time (``lax.map``):
    under ``vmap`` every member's complex FFTs and Hermite intermediates were live at once
    (a sweep's chunk of 256 members of a 3-hour sea state peaked at 13.2 GB, its tables, then
    over the whole FFT period, 3.2 GB of it)."""
    n = keys.shape[0]
    seas = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)) if jnp.ndim(a) == 0 else a, sea)
    return jax.lax.map(lambda ks: synthesize(ks[0], ks[1], grid, amplitudes), (keys, seas))


def _table_from_coefficients(coef, omega, grid: SynthesisGrid) -> TableWave:
    """w(t) = Re Σ_k c_k e^{iω_k t} on t_j = j h, with ẇ, ẅ from the same sum, by iFFT."""
    n = grid.n_fft
    pad = n - grid.n_components - 1

    def series(c):
        full = jnp.concatenate([jnp.zeros(1, c.dtype), c, jnp.zeros(pad, c.dtype)])
        return jnp.real(jnp.fft.ifft(full)) * n

    values = jnp.stack([series(coef), series(1j * omega * coef), series(-(omega**2) * coef)], -1)
    values = values[: grid.n_nodes or None]
    return hermite_table(ramped(values, grid.h, grid.ramp_s), grid.h)


def build_up(t, ramp_s: float):
    """(r, ṙ, r̈) of the build-up ramp at times t: r = 10x³ − 15x⁴ + 6x⁵ with x = t / ramp_s
    clipped to [0, 1], which rises from 0 to 1 with ṙ and r̈ zero at both ends (so the ramped
    crane tip keeps a continuous acceleration)."""
    x = jnp.clip(jnp.asarray(t) / ramp_s, 0.0, 1.0)
    r = x**3 * (10 + x * (-15 + 6 * x))
    rd = 30 * x**2 * (1 - x) ** 2 / ramp_s
    rdd = 60 * x * (1 - x) * (1 - 2 * x) / ramp_s**2
    return r, rd, rdd


def ramped(values, h: float, ramp_s: float):
    """Nodal (w, ẇ, ẅ) [n, 3] at t_j = j h multiplied by the build-up ramp (:func:`build_up`),
    by the product rule; ``values`` itself when ``ramp_s`` is 0.

    Simulations start at rest, and a sea at full height from t = 0 meets a payload that has
    not yet followed it (the start-up transient of every controlled run). A ramp of a few wave
    periods grows the sea from still water instead, as hydrodynamic simulators do.
    """
    if not ramp_s > 0:
        return values
    r, rd, rdd = build_up(h * jnp.arange(values.shape[0], dtype=values.dtype), ramp_s)
    w, wd, wdd = values[:, 0], values[:, 1], values[:, 2]
    return jnp.stack([r * w, rd * w + r * wd, rdd * w + 2 * rd * wd + r * wdd], -1)


def sine_table(wave: SineWave, t_final: float, h: float, ramp_s: float = 0.0) -> TableWave:
    """A sum of sines as a Hermite table (for mixing with irregular members in one ensemble,
    or grown over a build-up ramp of ``ramp_s`` seconds)."""
    t = jnp.arange(int(math.ceil((t_final + 1.0) / h)) + 1) * h
    return hermite_table(ramped(jnp.stack(crane_tip(wave, t), -1), h, ramp_s), h)


#: the largest crane-tip heave [m] a record may hold: twice the highest wave measured at sea
#: (about 30 m crest to trough); beyond it the record is in other units or corrupt
MAX_RECORD_HEAVE = 60.0


def record_table(t, w, h: float | None = None, ramp_s: float = 0.0) -> TableWave:
    """A measured record (t [s], w [m]) as a Hermite table (grown over a build-up ramp of
    ``ramp_s`` seconds from the record's start).

    A natural cubic spline through the samples gives ẇ, ẅ consistent with w (continuous ẅ);
    its node values feed the quintic Hermite table, which reproduces the cubic exactly.
    """
    t = np.asarray(t, np.float64)
    w = np.asarray(w, np.float64)
    if t.ndim != 1 or t.shape != w.shape or t.size < 4:
        rows = f" (it has {t.size})" if t.ndim <= 1 and t.shape == w.shape else ""
        raise ValueError(f"wave.path: a record needs columns t, w with at least 4 rows{rows}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(w))):
        bad = int(np.flatnonzero(~(np.isfinite(t) & np.isfinite(w)))[0])
        col = "t" if not np.isfinite(t[bad]) else "w"
        raise ValueError(
            f"wave.path: {col} at row {bad + 1} (line {bad + 2} of the file, after its header) "
            "is non-finite or not a number (text, an empty field, nan, inf)"
        )
    if np.max(np.abs(w)) > MAX_RECORD_HEAVE:
        bad = int(np.argmax(np.abs(w)))
        raise ValueError(
            f"wave.path: w = {w[bad]:g} m at row {bad + 1}: beyond ±{MAX_RECORD_HEAVE:g} m, not "
            "a crane-tip heave (w in metres, positive down; a record in mm?)"
        )
    if np.any(np.diff(t) <= 0):
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise ValueError(
            f"wave.path: record times t must be strictly increasing: t = {t[bad]:g} at row "
            f"{bad + 1} (line {bad + 2} of the file, after its header) follows t = "
            f"{t[bad - 1]:g}"
        )
    t = t - t[0]
    m2 = _natural_spline_second_derivatives(t, w)
    h, n_intervals = record_span(t, h)
    nodes = np.arange(n_intervals + 1) * h
    vals = _spline_eval(t, w, m2, nodes)
    return hermite_table(ramped(jnp.asarray(vals), h, ramp_s), h)


def record_span(t, h: float | None = None) -> tuple[float, int]:
    """(node spacing, number of intervals) of the table of a record sampled at times ``t``
    (increasing): their product is its :func:`table_duration`, here in NumPy, known before
    any JAX array is made, so also where the table is built inside a trace (a tuner's jitted
    objective). ``h``: the spacing, else the record's shortest sample interval."""
    t = np.asarray(t, np.float64)
    h = float(np.min(np.diff(t))) if h is None else float(h)
    return h, int(np.floor((t[-1] - t[0]) / h))


def _natural_spline_second_derivatives(t, y):
    n = t.size
    hk = np.diff(t)
    a = np.zeros(n)
    b = np.ones(n)
    c = np.zeros(n)
    r = np.zeros(n)
    a[1:-1] = hk[:-1]
    b[1:-1] = 2 * (hk[:-1] + hk[1:])
    c[1:-1] = hk[1:]
    r[1:-1] = 6 * ((y[2:] - y[1:-1]) / hk[1:] - (y[1:-1] - y[:-2]) / hk[:-1])
    for i in range(1, n):  # Thomas algorithm
        m = a[i] / b[i - 1]
        b[i] -= m * c[i - 1]
        r[i] -= m * r[i - 1]
    x = np.zeros(n)
    x[-1] = r[-1] / b[-1]
    for i in range(n - 2, -1, -1):
        x[i] = (r[i] - c[i] * x[i + 1]) / b[i]
    return x


def _spline_eval(t, y, m2, tq):
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
    h = t[i + 1] - t[i]
    a = (t[i + 1] - tq) / h
    b = (tq - t[i]) / h
    w = a * y[i] + b * y[i + 1] + ((a**3 - a) * m2[i] + (b**3 - b) * m2[i + 1]) * h * h / 6
    wd = (y[i + 1] - y[i]) / h + ((1 - 3 * a**2) * m2[i] + (3 * b**2 - 1) * m2[i + 1]) * h / 6
    wdd = a * m2[i] + b * m2[i + 1]
    return np.stack([w, wd, wdd], -1)


def table_duration(wave: TableWave) -> float:
    return float(wave.coeffs.shape[-2] * wave.h)
