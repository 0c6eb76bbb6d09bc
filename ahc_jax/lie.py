"""Lie derivatives by automatic differentiation (nested ``jvp``), for any output and order.

For ẋ = f(x) + g(x) u and output h(x): L_f h = ∇h·f, L_f^k h = L_f(L_f^{k−1} h), and
L_g L_f^{k} h = ∇(L_f^k h)·g. The relative degree ρ is the least k with L_g L_f^{k−1} h ≠ 0.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def lie(h: Callable, f: Callable) -> Callable:
    """x -> L_f h(x) = ∇h(x)·f(x) (one jvp)."""

    def lfh(x):
        return jax.jvp(h, (x,), (f(x),))[1]

    return lfh


def lie_series(h: Callable, f: Callable, order: int) -> list[Callable]:
    """[h, L_f h, …, L_f^order h]."""
    out = [h]
    for _ in range(order):
        out.append(lie(out[-1], f))
    return out


def derivatives(h, f, g, x, rho: int):
    """(L_f^0 h … L_f^ρ h at x (a tuple of ρ+1), L_g L_f^{ρ−1} h at x) for a constant or
    state-dependent g. A tuple, not a stacked array: under ``vmap`` a stack and the reductions
    over it are separate operations per step."""
    series = lie_series(h, f, rho)
    values = tuple(s(x) for s in series)
    gv = g(x) if callable(g) else g
    lg = jax.jvp(series[rho - 1], (x,), (gv,))[1]
    return values, lg


def relative_degree(h, f, g, x, max_order: int = 6, tol: float = 1e-9) -> int:
    """Least k with |L_g L_f^{k−1} h(x)| > tol·scale (numerically, at the point x)."""
    series = lie_series(h, f, max_order)
    gv = g(x) if callable(g) else g
    for k in range(1, max_order + 1):
        lg = jax.jvp(series[k - 1], (x,), (gv,))[1]
        scale = 1.0 + jnp.abs(series[k - 1](x))
        if jnp.abs(lg) > tol * scale:
            return k
    return max_order + 1
