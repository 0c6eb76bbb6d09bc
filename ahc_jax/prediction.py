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


def _lines(sea, omega_max: float, n_omega: int):
    """(ω, variance per line) of the crane-tip heave: a spectrum on (0, ω_max] in ``n_omega``
    lines, or a regular wave's own lines (``sea`` = (amplitudes, omegas): random-phase sines)."""
    if isinstance(sea, wv.SeaState):
        om = np.linspace(omega_max / n_omega, omega_max, n_omega)
        return om, np.asarray(wv.crane_spectrum(om, sea), float) * (om[1] - om[0])
    amps, oms = (np.atleast_1d(np.asarray(v, float)) for v in sea)
    return np.abs(oms), 0.5 * amps**2


def autocovariance(sea, lags_s, omega_max: float = 6.0, n_omega: int = 8000, deriv: int = 0):
    """R^(k)(s) of the crane-tip heave at lags s [s] (k = ``deriv``), integrating S_w on
    (0, ω_max]: R(s) = ∫ S cos(ωs) dω, and E[w^(k)(t) w(t − s)] = R^(k)(s)."""
    om, var = _lines(sea, omega_max, n_omega)
    phase = np.outer(np.asarray(lags_s, float), om) + deriv * np.pi / 2
    return np.cos(phase) @ (om**deriv * var)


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
    lags = np.arange(p) * sample_dt
    r = autocovariance(sea, np.concatenate([lags, delay_s + lags]), omega_max)
    r0, rt = r[:p], r[p:]
    toe = r0[np.abs(np.subtract.outer(np.arange(p), np.arange(p)))]
    a = np.linalg.solve(toe + noise_floor**2 * r0[0] * np.eye(p), rt)
    err = max(r0[0] - rt @ a, 0.0)
    return float(np.sqrt(err / r0[0]))


def efficiency_bound(sea: wv.SeaState, delay_s: float, **kw) -> float:
    """Best compensation efficiency any causal controller can reach: 1 − prediction error."""
    return 1.0 - prediction_error(sea, delay_s, **kw)


def wiener_table(
    sea,
    horizon_s: float,
    dt: float,
    history_s: float = 10.0,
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
    lags = np.arange(p) * m * dt
    r0 = autocovariance(sea, lags, omega_max)
    toe = r0[np.abs(np.subtract.outer(np.arange(p), np.arange(p)))]
    toe = toe + noise_floor**2 * r0[0] * np.eye(p)
    h = horizon_s + np.arange(m) * dt  # [m]
    # R^(k)(h_i + lag_j) = Σ_ω ω^k v(ω) cos(ω h_i + kπ/2 + ω lag_j), split by the angle-sum
    # identity into two [m, n_ω] @ [n_ω, p] products (not m·p·n_ω cosines)
    om, var = _lines(sea, omega_max, 8000)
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
