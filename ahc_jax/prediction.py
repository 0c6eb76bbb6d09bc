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


def autocovariance(sea: wv.SeaState, lags_s, omega_max: float = 6.0, n_omega: int = 8000):
    """R(s) [m²] of the crane-tip heave at lags s [s], integrating S_w on (0, ω_max]."""
    om = np.linspace(omega_max / n_omega, omega_max, n_omega)
    s = np.asarray(wv.crane_spectrum(om, sea), float)
    d_om = om[1] - om[0]
    return np.cos(np.outer(np.asarray(lags_s, float), om)) @ s * d_om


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
