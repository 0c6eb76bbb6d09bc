"""CMA-ES (Hansen's (μ/μ_w, λ) rank-μ + rank-one update, as in his ``purecma``), in NumPy: the
black-box baseline the gradient tuner is measured against. Deterministic given its seed and
generation number (each generation draws from ``default_rng([seed, gen])``), and its state is
a dict of arrays, so a run can be checkpointed and resumed exactly.
"""

from __future__ import annotations

import math

import numpy as np


def init(x0, sigma0: float) -> dict:
    n = len(x0)
    return {
        "mean": np.asarray(x0, float).copy(),
        "sigma": np.asarray(float(sigma0)),
        "C": np.eye(n),
        "pc": np.zeros(n),
        "ps": np.zeros(n),
        "gen": np.asarray(0),
    }


def popsize(n: int) -> int:
    return 4 + int(3 * math.log(n))


def _weights(lam: int):
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    return w, 1.0 / np.sum(w**2)


def ask(state: dict, seed: int, lam: int | None = None) -> np.ndarray:
    """λ candidates [λ, n] for this generation."""
    n = state["mean"].size
    lam = lam or popsize(n)
    rng = np.random.default_rng([seed, int(state["gen"])])
    vals, vecs = np.linalg.eigh(state["C"])
    B_D = vecs * np.sqrt(np.maximum(vals, 1e-20))
    z = rng.standard_normal((lam, n))
    return state["mean"] + state["sigma"] * z @ B_D.T


def tell(state: dict, xs: np.ndarray, f: np.ndarray) -> dict:
    """Update from candidates ``xs`` [λ, n] and their losses ``f`` [λ] (non-finite: worst)."""
    lam, n = xs.shape
    f = np.where(np.isfinite(f), f, np.inf)
    w, mueff = _weights(lam)
    mu = w.size
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))

    order = np.argsort(f)[:mu]
    old, sigma, C = state["mean"], float(state["sigma"]), state["C"]
    y = (xs[order] - old) / sigma
    mean = old + sigma * (w @ y)
    vals, vecs = np.linalg.eigh(C)
    inv_sqrt = vecs @ np.diag(1 / np.sqrt(np.maximum(vals, 1e-20))) @ vecs.T
    yw = w @ y
    ps = (1 - cs) * state["ps"] + math.sqrt(cs * (2 - cs) * mueff) * inv_sqrt @ yw
    gen = int(state["gen"]) + 1
    hsig = np.linalg.norm(ps) / math.sqrt(1 - (1 - cs) ** (2 * gen)) < (1.4 + 2 / (n + 1)) * chi_n
    pc = (1 - cc) * state["pc"] + hsig * math.sqrt(cc * (2 - cc) * mueff) * yw
    C = (
        (1 - c1 - cmu) * C
        + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * C)
        + cmu * (y.T * w) @ y
    )
    C = (C + C.T) / 2
    sigma *= math.exp((cs / damps) * (np.linalg.norm(ps) / chi_n - 1))
    return {
        "mean": mean,
        "sigma": np.asarray(sigma),
        "C": C,
        "pc": pc,
        "ps": ps,
        "gen": np.asarray(gen),
    }
