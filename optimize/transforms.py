"""Parameter transforms: the optimiser works on an unconstrained vector θ; the controller sees
valid values. "log": p = exp(θ) (positive gains); ("bounded", lo, hi): p = lo + (hi − lo)·σ(θ)
(horizons); "identity"; ("linear", M): p = M θ for a vector leaf, M a
:class:`~ahc_jax.controllers.base.StaticTable` (a basis in which the loss is better
conditioned, e.g. whitened FIR taps). Each controller declares its leaves' transforms
(:meth:`Controller.transforms`, default "log"); ``[tune] bounds`` overrides them.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax.controllers.base import domain_text, leaf_name, leaf_names, transform_domain
from ahc_jax.outputs import toml_value


def _forward(kind, theta):
    if kind == "log":
        return jnp.exp(theta)
    if kind == "identity":
        return theta
    if kind[0] == "linear":
        return jnp.asarray(kind[1].a, theta.dtype) @ theta
    _, lo, hi = kind
    return lo + (hi - lo) * jax.nn.sigmoid(theta)


def _inverse(kind, p):
    p = np.asarray(p, float)
    if kind == "log":
        if np.any(p <= 0):
            raise ValueError(f"must be > 0 to be tuned on a log scale (got {p.tolist()})")
        return np.log(p)
    if kind == "identity":
        return p
    if kind[0] == "linear":
        return np.linalg.solve(kind[1].a, np.ravel(p))
    _, lo, hi = kind
    if np.any(p <= lo) or np.any(p >= hi):
        raise ValueError(f"= {p.tolist()} must lie strictly inside its bounds ({lo}, {hi})")
    q = (p - lo) / (hi - lo)
    return np.log(q / (1 - q))


@dataclass(frozen=True)
class ParamMap:
    """Which params leaves are tuned, their transforms, and the fixed rest."""

    names: tuple[str, ...]
    kinds: tuple  # per name: "log" | "identity" | ("bounded", lo, hi) | ("linear", M)
    shapes: tuple[tuple[int, ...], ...]

    @property
    def size(self) -> int:
        return int(sum(int(np.prod(s)) for s in self.shapes))

    def to_theta(self, params) -> np.ndarray:
        """Valid params -> unconstrained flat vector θ (NumPy)."""
        parts = []
        for n, k in zip(self.names, self.kinds, strict=True):
            try:
                parts.append(np.ravel(_inverse(k, getattr(params, n))))
            except ValueError as e:
                raise ValueError(f"[controller] {n} {e}") from None
        return np.concatenate(parts) if parts else np.zeros(0)

    def to_params(self, theta, base):
        """θ -> params (a NamedTuple like ``base``, untuned leaves from ``base``)."""
        out, i = {}, 0
        for n, k, s in zip(self.names, self.kinds, self.shapes, strict=True):
            m = int(np.prod(s))
            ref = getattr(base, n)
            out[n] = _forward(k, theta[i : i + m]).reshape(s).astype(jnp.asarray(ref).dtype)
            i += m
        return base._replace(**out)

    def describe(self, params) -> dict:
        return {n: np.asarray(getattr(params, n)).tolist() for n in self.names}


def make_param_map(controller, params, names=None, bounds=None) -> ParamMap:
    """ParamMap for ``names`` (default: the controller's tunable leaves).

    Raises ValueError naming ``[tune] params`` / ``[tune] bounds`` for unknown leaves.
    """
    tunable = controller.tunable()
    given = list(names or ())
    names = tuple(leaf_name(n, params._fields) for n in names) if names else tunable
    if len(set(names)) != len(names):
        leaf = next(n for n in names if names.count(n) > 1)
        both = " and ".join(repr(g) for g, n in zip(given, names, strict=True) if n == leaf)
        raise ValueError(f"[tune] params = {given}: '{leaf}' is named twice, as {both}")
    bounds = leaf_names(bounds or {}, params._fields, "[tune] bounds")
    for n in names:
        if n not in params._fields:
            raise ValueError(
                f"[tune] params: '{n}' is not a parameter of controller '{controller.name}' "
                f"(its parameters: {', '.join(params._fields) or 'none'})"
            )
        if np.size(getattr(params, n)) == 0:
            # e.g. the taps of a model-based law whose predict is not "fir": nothing would move
            raise ValueError(
                f"[tune] params: '{n}' of controller '{controller.name}' is empty as it is "
                f"configured, nothing to tune (its tunable parameters: {', '.join(tunable)})"
            )
    if not names:
        raise ValueError(f"[tune] params: controller '{controller.name}' has nothing to tune")
    kinds = dict(controller.transforms())
    for n, b in bounds.items():
        if n not in names:
            raise ValueError(f"[tune] bounds: '{n}' is not among the tuned params {list(names)}")
        if not (
            isinstance(b, list | tuple)
            and len(b) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in b)
            and float(b[0]) < float(b[1])
        ):
            raise ValueError(f"[tune] bounds.{n} = {toml_value(b)}: must be [lo, hi] with lo < hi")
        lo, hi = float(b[0]), float(b[1])
        own_lo, own_hi = transform_domain(kinds.get(n, "log"))  # what a scenario accepts
        if lo < own_lo or hi > own_hi:
            raise ValueError(
                f"[tune] bounds.{n} = {b!r}: '{n}' is {domain_text(own_lo, own_hi)}, so the "
                "bounds must be too"
            )
        kinds[n] = ("bounded", lo, hi)
    return ParamMap(
        names,
        tuple(kinds.get(n, "log") for n in names),
        tuple(np.shape(getattr(params, n)) for n in names),
    )
