"""A reverse-mode derivative taken at a lower precision than the value: ``low_precision(f)``
is ``f`` (same value, computed at its inputs' precision, float64), with its vector-Jacobian
product that of ``f`` run with every floating input cast to float32.

Why (the rollout engine's ``SimSpec.adjoint = "float32"``): on this CPU the checkpointed
reverse pass through a float64 rollout cost 4.1–5.7 forward passes over 27 bench runs, and
the same pass at float32 about 1.9 (fewer bytes per residual stored and read back, twice the
lanes per vector instruction). The value then stays float64; the derivative is the float32
rollout's own, which differs from the float64 one by float32 rounding carried through the
rollout (measured: 4e-7 and 7e-7 relative on the bench's two PD gains, 256 members × 100 s).
A loop that amplifies small differences (near or past a stability edge) amplifies that
rounding too, as it amplifies any perturbation, and its float64 derivative is no better
conditioned there. Measured: SMC without prediction, 50 ms delay, JONSWAP Hs 3 m, 2 s (the
payload heaving at 6.8 m rms, the loop unstable): d rms z / dλ per member 2.26 and 0.47 at
float64 against 2.52 and 3.81 through the float32 adjoint, while central differences of
the float64 loss gave −72 … 2.5 for steps of 10⁻² … 10⁻⁴ λ: no usable gradient exists there
at either precision. On the same sea without the delay (a stable loop) the two agree within
5e-5 member by member.

Only what is differentiated is: the inputs JAX marks as perturbed, and the outputs whose
cotangent is not a symbolic zero (a loss that reads one metric does not carry the others'
backward passes; measured 1.6× cheaper than carrying them all as zeros). Forward mode
(``jax.jvp``) is not defined through it: JAX refuses a JVP of a ``custom_vjp`` function.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero

#: the precision of the derivative
LOW = jnp.float32


def _floating(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)


def _cast(x, dtype):
    return x.astype(dtype) if _floating(x) else x


def low_precision(f: Callable, dtype=LOW) -> Callable:
    """``f(*args)`` with its VJP computed from ``f`` at ``dtype`` (see the module docstring);
    ``f`` must take floating inputs of any precision (the rollout engine follows its plant's
    dtype) and return a pytree of arrays."""

    @jax.custom_vjp
    def g(*args):
        return f(*args)

    def fwd(*primals):
        is_primal = lambda x: isinstance(x, CustomVJPPrimal)  # noqa: E731
        args = jax.tree.map(lambda p: p.value, primals, is_leaf=is_primal)
        perturbed = jax.tree.map(lambda p: p.perturbed, primals, is_leaf=is_primal)
        return f(*args), (args, perturbed)

    def bwd(res, cts):
        args, perturbed = res
        leaves, tree = jax.tree.flatten(args)
        lo = [_cast(a, dtype) for a in leaves]
        wrt = [i for i, p in enumerate(jax.tree.leaves(perturbed)) if p]
        ct_leaves, ct_tree = jax.tree.flatten(cts, is_leaf=lambda x: isinstance(x, SymbolicZero))
        live = [
            j
            for j, c in enumerate(ct_leaves)
            if not isinstance(c, SymbolicZero) and c.dtype != jax.dtypes.float0
        ]

        def live_outputs(*xs):
            a = list(lo)
            for i, x in zip(wrt, xs, strict=True):
                a[i] = x
            out = jax.tree.leaves(f(*jax.tree.unflatten(tree, a)))
            return [out[j] for j in live]

        _, vjp = jax.vjp(live_outputs, *[lo[i] for i in wrt])
        grads = vjp([_cast(ct_leaves[j], dtype) for j in live])
        out: list = [None] * len(leaves)
        for i, gi in zip(wrt, grads, strict=True):
            out[i] = gi.astype(leaves[i].dtype)
        return tuple(jax.tree.unflatten(tree, out))

    g.defvjp(fwd, bwd, symbolic_zeros=True)
    return g
