"""Nelder–Mead, in NumPy: the other black-box baseline (``[tune] baseline = "nelder-mead"``),
the method of a hand-rolled ``scipy.optimize.minimize(f, x0, method="Nelder-Mead")`` loop.

The iteration is SciPy's with its default coefficients (reflection 1, expansion 2,
contraction 0.5, shrink 0.5). The tuner runs it on one fixed training ensemble (a
deterministic loss, as such a loop would), starting from the simplex x0, x0 + step·e_i. Its
state is a dict of arrays, replaced once per iteration, so a run is checkpointed and resumed
exactly: an iteration interrupted half way is redone from its start, with the same
evaluations. A loss that is not finite counts as +inf (the worst).
"""

from __future__ import annotations

import numpy as np

RHO, CHI, PSI, SIGMA = 1.0, 2.0, 0.5, 0.5  # SciPy's defaults (adaptive=False)


def _f(evaluate, x) -> float:
    v = float(evaluate(x))
    return v if np.isfinite(v) else np.inf


def init(evaluate, x0, step: float) -> dict:
    """The first simplex, x0 and x0 + step·e_i, evaluated (n + 1 evaluations), sorted."""
    x0 = np.asarray(x0, float)
    n = x0.size
    sim = np.vstack([x0, x0 + step * np.eye(n)])
    fsim = np.asarray([_f(evaluate, x) for x in sim])
    return _sorted({"sim": sim, "fsim": fsim, "evals": np.asarray(n + 1)})


def _sorted(state: dict) -> dict:
    order = np.argsort(state["fsim"], kind="stable")
    return {**state, "sim": state["sim"][order], "fsim": state["fsim"][order]}


def iterate(evaluate, state: dict) -> dict:
    """One Nelder–Mead iteration (1 or 2 evaluations, n + 2 when the simplex shrinks); the
    new state, sorted best first."""
    sim, fsim = state["sim"].copy(), state["fsim"].copy()
    evals = int(state["evals"])
    xbar = sim[:-1].mean(axis=0)
    xr = (1 + RHO) * xbar - RHO * sim[-1]
    fr = _f(evaluate, xr)
    evals += 1
    shrink = False
    if fr < fsim[0]:
        xe = (1 + RHO * CHI) * xbar - RHO * CHI * sim[-1]
        fe = _f(evaluate, xe)
        evals += 1
        sim[-1], fsim[-1] = (xe, fe) if fe < fr else (xr, fr)
    elif fr < fsim[-2]:
        sim[-1], fsim[-1] = xr, fr
    elif fr < fsim[-1]:  # outside contraction
        xc = (1 + PSI * RHO) * xbar - PSI * RHO * sim[-1]
        fc = _f(evaluate, xc)
        evals += 1
        if fc <= fr:
            sim[-1], fsim[-1] = xc, fc
        else:
            shrink = True
    else:  # inside contraction
        xcc = (1 - PSI) * xbar + PSI * sim[-1]
        fcc = _f(evaluate, xcc)
        evals += 1
        if fcc < fsim[-1]:
            sim[-1], fsim[-1] = xcc, fcc
        else:
            shrink = True
    if shrink:
        for j in range(1, sim.shape[0]):
            sim[j] = sim[0] + SIGMA * (sim[j] - sim[0])
            fsim[j] = _f(evaluate, sim[j])
            evals += 1
    return _sorted({"sim": sim, "fsim": fsim, "evals": np.asarray(evals)})
