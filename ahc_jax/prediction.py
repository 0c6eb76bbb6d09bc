"""The physical limit of compensation under a delay (SPEC §3, issue 3 item 6).

No causal controller knows the crane tip better than the optimal linear predictor of w(t)
from its history up to t − τ. For a stationary Gaussian sea that predictor's error follows from
the autocovariance R(s) = ∫ S_w(ω) cos(ωs) dω of the crane-tip spectrum S_w = |RAO|² S: with
the history sampled every Δ and p lags, the Wiener–Hopf (Yule–Walker) normal equations
R a = r_τ give the error variance σ² = R(0) − r_τᵀ a. The relative RMS error e = σ/√R(0) bounds
the efficiency: η ≤ 1 − e (a perfect plant model and winch would leave z = w − ŵ).
"""

from __future__ import annotations

import numpy as np

from . import waves as wv

N_OMEGA = 8000  # lines of the spectral integrals


def _lines(sea, omega_max: float, n_omega: int = N_OMEGA):
    """(ω, variance per line) of the crane-tip heave: a spectrum on (0, ω_max] in ``n_omega``
    lines, or a regular wave's own lines (``sea`` = (amplitudes, omegas): random-phase sines)."""
    if isinstance(sea, wv.SeaState):
        om = np.linspace(omega_max / n_omega, omega_max, n_omega)
        return om, np.asarray(wv.crane_spectrum(om, sea), float) * (om[1] - om[0])
    amps, oms = (np.atleast_1d(np.asarray(v, float)) for v in sea)
    return np.abs(oms), 0.5 * amps**2


def autocovariance(sea, lags_s, omega_max: float = 6.0, n_omega: int = N_OMEGA, order: int = 0):
    """R(s) of the crane-tip heave (``order`` 1: of its rate ẇ, spectrum ω² S_w) at lags s [s],
    integrating on (0, ω_max]."""
    om, var = _lines(sea, omega_max, n_omega)
    return np.cos(np.outer(np.asarray(lags_s, float), om)) @ (om ** (2 * order) * var)


def _history_matrix(sea, p: int, lag_dt: float, omega_max: float, noise_floor: float, order=0):
    """(lags [p], R(0), Toeplitz matrix [p, p] of p history samples lag_dt apart, with the
    measurement-noise floor on its diagonal): the left side of the normal equations."""
    lags = np.arange(p) * lag_dt
    r0 = autocovariance(sea, lags, omega_max, order=order)
    toe = r0[np.abs(np.subtract.outer(np.arange(p), np.arange(p)))]
    return lags, r0[0], toe + noise_floor**2 * r0[0] * np.eye(p)


def prediction_error(
    sea: wv.SeaState,
    delay_s: float,
    history_s: float = 30.0,
    sample_dt: float = 0.05,
    omega_max: float = 6.0,
    noise_floor: float = 1e-4,
) -> float:
    """Relative RMS error σ/σ_w of the optimal linear predictor over ``delay_s``.

    ``omega_max`` should be the cut-off of the simulated spectrum (a band-limited process is
    more predictable than the real one: the bound is for what is simulated; pass a high cut-off,
    e.g. 40 rad/s, for the sea with its full ω⁻⁵ tail). ``noise_floor``: relative RMS noise of
    the measured history (1e-4: an MRU's resolution); it keeps the problem well posed.
    """
    if delay_s <= 0:
        return 0.0
    p = int(round(history_s / sample_dt))
    lags, var, toe = _history_matrix(sea, p, sample_dt, omega_max, noise_floor)
    rt = autocovariance(sea, delay_s + lags, omega_max)
    err = max(var - rt @ np.linalg.solve(toe, rt), 0.0)
    return float(np.sqrt(err / var))


def efficiency_bound(sea: wv.SeaState, delay_s: float, **kw) -> float:
    """Best compensation efficiency any causal controller can reach: 1 − prediction error."""
    return 1.0 - prediction_error(sea, delay_s, **kw)


def _rate_equations(
    sea, delay_s: float, n_taps: int, sample_s: float, omega_max: float, noise_floor: float
):
    """(Toeplitz matrix, right-hand side) of the normal equations of :func:`fir_taps`."""
    _, _, toe = _history_matrix(sea, n_taps, sample_s, omega_max, noise_floor, order=1)
    rhs = autocovariance(sea, delay_s + np.arange(n_taps) * sample_s, omega_max, order=1)
    return toe, rhs


def fir_taps(
    sea,
    delay_s: float,
    n_taps: int,
    sample_s: float,
    omega_max: float = 6.0,
    noise_floor: float = 1e-4,
) -> np.ndarray:
    """Taps h [n_taps] of the optimal linear predictor of the crane-tip rate ẇ(t) from the
    measured rate τ = ``delay_s`` late, sampled every Δ = ``sample_s``: v̂(t) = Σ_j h_j
    ẇ(t − τ − jΔ) (the law of :class:`ahc_jax.controllers.FIRFeedforward`; the same h predicts
    ẅ). The normal equations of :func:`prediction_error` for the rate's autocovariance."""
    return np.linalg.solve(*_rate_equations(sea, delay_s, n_taps, sample_s, omega_max, noise_floor))


def fir_start_taps(sea, delay_s: float, n_taps: int, sample_s: float, **kw) -> np.ndarray:
    """Rows k = 0 … n_taps [n_taps + 1, n_taps]: row k the taps of :func:`fir_taps` (same
    keywords) from the newest k samples alone (zeros after them; row 0 all zeros), the optimal
    predictor while a history fills (the k leading normal equations of the same system)."""
    kw = {"omega_max": 6.0, "noise_floor": 1e-4} | kw
    toe, rhs = _rate_equations(sea, delay_s, n_taps, sample_s, **kw)
    rows = np.zeros((n_taps + 1, n_taps))
    for k in range(1, n_taps + 1):
        rows[k, :k] = np.linalg.solve(toe[:k, :k], rhs[:k])
    return rows


def fir_whitening(
    sea,
    n_taps: int,
    sample_s: float,
    omega_max: float = 6.0,
    floor: float = 1e-2,
) -> np.ndarray:
    """A basis W [n_taps, n_taps] for the FIR taps, h = W θ, in which the predictor's error
    variance has the identity Hessian: W = L⁻ᵀ, L Lᵀ = T/R(0) + floor²·I, T the Toeplitz
    autocovariance of the crane-tip rate sampled every Δ (:func:`fir_taps`). The taps of a
    narrow-band sea are strongly correlated (T's eigenvalues span many decades), so a
    gradient step in the taps themselves moves mostly along a few directions; ``floor`` (a
    relative noise level) keeps the weakest directions from being amplified without bound."""
    _, r0, toe = _history_matrix(sea, n_taps, sample_s, omega_max, floor, order=1)
    chol = np.linalg.cholesky(toe / r0)
    return np.linalg.inv(chol).T


def wiener_table(
    sea,
    horizon_s: float,
    dt: float,
    history_s: float = 8.0,
    sample_s: float = 0.2,
    omega_max: float = 6.0,
    noise_floor: float = 1e-4,
) -> np.ndarray:
    """Coefficients [m, 4, p] of the optimal linear predictor of (w, ẇ, ẅ, w⃛) at t from p taps
    of the measured (delayed) crane tip sampled every ``sample_s`` = m·dt.

    The taps hold w(t_s − τ − jΔ), j < p, where t_s is the last sampling instant, i = (t − t_s)/dt
    steps ago; row i predicts over τ + i·dt from them. The normal equations are those of
    :func:`prediction_error` (one Toeplitz matrix, right-hand sides R^(k)(τ + i·dt + jΔ)), so a
    controller with this predictor is the bound's predictor with a finite history.
    """
    m = max(1, int(round(sample_s / dt)))
    p = max(1, int(round(history_s / (m * dt))))
    lags, _, toe = _history_matrix(sea, p, m * dt, omega_max, noise_floor)
    h = horizon_s + np.arange(m) * dt  # [m]
    # R^(k)(h_i + lag_j) = Σ_ω ω^k v(ω) cos(ω h_i + kπ/2 + ω lag_j) (E[w^(k)(t) w(t − s)] =
    # R^(k)(s)), split by the angle-sum identity into two [m, n_ω] @ [n_ω, p] products
    om, var = _lines(sea, omega_max)
    cb, sb = np.cos(np.outer(om, lags)), np.sin(np.outer(om, lags))  # [n_ω, p]
    ca, sa = np.cos(np.outer(h, om)), np.sin(np.outer(h, om))  # [m, n_ω]
    rk = []
    for k in range(4):  # cos(x + kπ/2), sin(x + kπ/2) by quarter turns
        c, s = [(ca, sa), (-sa, ca), (-ca, -sa), (sa, -ca)][k]
        wk = om**k * var
        rk.append((c * wk) @ cb - (s * wk) @ sb)  # [m, p]
    rhs = np.stack(rk).transpose(2, 1, 0).reshape(p, m * 4)
    coef = np.linalg.solve(toe, rhs)  # [p, m·4]
    return np.ascontiguousarray(coef.reshape(p, m, 4).transpose(1, 2, 0))
