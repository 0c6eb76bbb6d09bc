"""BFGS with a backtracking (Armijo) line search, in NumPy on the host: the tuner's
quasi-Newton alternative to Adam for a deterministic objective (``[tune] optimizer = "bfgs"``:
one fixed training ensemble, the loss's own gradient). Its state is a dict of arrays, so a
run is checkpointed and resumed exactly, as CMA-ES's (:mod:`optimize.cmaes`).

Each trial point of the line search is evaluated with its gradient (``evaluate(θ) -> (f, g)``):
the accepted trial's gradient is the next iteration's, and on the tuner's objectives the
first trial is accepted most of the time, so an iteration costs about one gradient. A trial
whose loss is not finite (the closed loop diverged) is rejected like any other.
"""

from __future__ import annotations

import numpy as np


def init(n: int) -> dict:
    """No curvature yet: the first direction is steepest descent (see :func:`direction`)."""
    return {"H": np.zeros((n, n)), "ready": np.asarray(0)}


def direction(state: dict, g: np.ndarray, max_step: float) -> np.ndarray:
    """−H g, at most ``max_step`` long; before the first update, −g scaled to max_step / 2."""
    g = np.asarray(g, float)
    if not int(state["ready"]):
        return -g * (0.5 * max_step / max(float(np.linalg.norm(g)), 1e-300))
    d = -state["H"] @ g
    norm = float(np.linalg.norm(d))
    return d * (max_step / norm) if norm > max_step else d


def search(evaluate, theta, f, g, d, shrink=0.3, tries=12, c1=1e-4):
    """Backtracking along d from θ: the first step a = shrink^i (i < tries) with a finite
    f(θ + a d) <= f + c1 a gᵀd. Returns (θ_new, f_new, g_new, a, evaluations), θ_new None
    when no trial is accepted (d is not a descent direction for the evaluated loss, or the
    loss is flat to rounding: the run has converged)."""
    slope = float(np.dot(g, d))
    if not slope < 0:  # g = 0 (or not finite): nothing to search
        return None, f, g, 0.0, 0
    a = 1.0
    for i in range(tries):
        t = theta + a * d
        fn, gn = evaluate(t)
        if np.isfinite(fn) and np.all(np.isfinite(gn)) and fn <= f + c1 * a * slope:
            return t, fn, gn, a, i + 1
        a *= shrink
    return None, f, g, 0.0, tries


def update(state: dict, s: np.ndarray, y: np.ndarray) -> dict:
    """The BFGS update of the inverse Hessian H from the step s and the gradient change y;
    skipped when the curvature sᵀy is not positive (H stays positive definite). The first
    update starts from H = (sᵀy / yᵀy) I."""
    sy = float(s @ y)
    if not sy > 1e-12 * float(np.linalg.norm(s) * np.linalg.norm(y)):
        return state
    n = s.size
    H = state["H"] if int(state["ready"]) else np.eye(n) * sy / float(y @ y)
    rho = 1.0 / sy
    v = np.eye(n) - rho * np.outer(s, y)
    return {"H": v @ H @ v.T + rho * np.outer(s, s), "ready": np.asarray(1)}


def step(evaluate, state: dict, theta, f, g, max_step: float):
    """One iteration from θ (f, g its loss and gradient): the direction, the line search and
    the update. Returns (θ, state, f, g, a, evaluations, moved), the inputs unchanged (and
    moved False) when no trial was accepted."""
    d = direction(state, g, max_step)
    th_new, f_new, g_new, a, evals = search(evaluate, theta, f, g, d)
    if th_new is None:
        return theta, state, f, g, a, evals, False
    return th_new, update(state, th_new - theta, g_new - g), f_new, g_new, a, evals, True
