"""Metrics of SPEC §7, accumulated block by block inside the rollout (memory independent of
the run length) and finalised into a dict of scalars.

Smooth maxima for tuning (accumulated only when ``SimSpec.smooth_max``, as they cost two exp
per step; otherwise NaN): ``smooth_max_abs_*`` is a streaming log-mean-exp with temperature τ
[m] (``Window.softmax_temp``): τ·log mean exp(|x|/τ), which approaches the max from below as τ→0
and has a gradient spread over the samples near the peak (the hard max has one sample's).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

#: keys written to metrics.json, in this order (SPEC §9), then the extra ones
METRIC_KEYS = (
    "max_abs_rope_extension",
    "rms_rope_extension",
    "max_abs_payload_heave",
    "rms_payload_heave",
    "compensation_efficiency",
    "min_tension",
    "slack_fraction",
    "max_abs_u",
    "rms_u",
    "chattering_index",
)
EXTRA_KEYS = (
    "rms_crane_heave",
    "max_tension",
    "max_winch_speed",
    "saturation_fraction",
    "smooth_max_abs_rope_extension",
    "smooth_max_abs_payload_heave",
    "rms_slack_tension",
    "rms_saturation_excess",
)
#: differentiable stand-ins for counts (slack_fraction, saturation_fraction), for penalties:
#: rms_slack_tension = √mean(max(−T, 0)²) [N], rms_saturation_excess = √mean(max(|u| − u_max, 0)²)
ALL_KEYS = METRIC_KEYS + EXTRA_KEYS


class Window(NamedTuple):
    """Evaluation window [t_start, t_end] in s, and the smooth-max temperature τ [m]."""

    t_start: jax.Array
    t_end: jax.Array
    softmax_temp: jax.Array


def window(t_start=0.0, t_end=jnp.inf, softmax_temp=1e-3, dtype=jnp.float64) -> Window:
    return Window(*(jnp.asarray(v, dtype) for v in (t_start, t_end, softmax_temp)))


class StepRows(NamedTuple):
    """One block of per-step records [B]: what the metrics need."""

    dl: jax.Array
    z: jax.Array
    w: jax.Array
    winch_speed: jax.Array  # r_w |ψ̇| [m/s]
    tension: jax.Array  # unclipped T (M9) [N]
    u: jax.Array
    du: jax.Array  # |u_k − u_{k−1}|
    saturated: jax.Array  # bool
    excess: jax.Array  # max(|u_cmd| − u_max, 0)


class Acc(NamedTuple):
    n: jax.Array
    sum_dl2: jax.Array
    max_dl: jax.Array
    sum_z2: jax.Array
    max_z: jax.Array
    sum_w2: jax.Array
    min_t: jax.Array
    max_t: jax.Array
    n_slack: jax.Array
    sum_u2: jax.Array
    max_u: jax.Array
    max_speed: jax.Array
    n_sat: jax.Array
    tv_u: jax.Array
    lse_dl: jax.Array  # streaming log Σ exp(|Δl|/τ)
    lse_z: jax.Array
    sum_slack2: jax.Array
    sum_excess2: jax.Array


def init(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    return Acc(z, z, z, z, z, z, big, -big, z, z, z, z, z, z, -big, -big, z, z)


def _lse_update(lse, v, mask):
    """log(e^lse + Σ_mask e^v), stable, with a gradient that ignores the shift."""
    neg = jnp.asarray(jnp.finfo(v.dtype).min, v.dtype)
    vm = jnp.where(mask, v, neg)
    m = jax.lax.stop_gradient(jnp.maximum(lse, jnp.max(vm, axis=0)))
    total = jnp.exp(lse - m) + jnp.sum(jnp.where(mask, jnp.exp(vm - m), 0.0), axis=0)
    return m + jnp.log(total)


def update(acc: Acc, r: StepRows, rows_in, ok, tau, smooth: bool = True) -> Acc:
    """Fold one block of rows into the accumulators.

    Rows are [B] for one member or [B, n] for n members (time leading, members trailing, as
    the ensemble engine keeps them): every reduction runs over axis 0, so no transpose is
    needed (stacking the rows into one [n, 10, B] reduction cost a strided copy per block).
    The mask of counted steps is a product: ``rows_in`` [B] (the steps inside the evaluation
    window and the run) times ``ok`` [(n)] (the members still running). The member factor is
    applied to the block's reductions, and a block wholly inside the window (most of them)
    reduces its rows unmasked: the mask is then no per-element work at all.
    """
    dtype = r.dl.dtype
    big = jnp.finfo(dtype).max
    adl, az = jnp.abs(r.dl), jnp.abs(r.z)
    terms = (
        r.dl**2,
        r.z**2,
        r.w**2,
        (r.tension <= 0).astype(dtype),
        r.u**2,
        r.saturated.astype(dtype),
        r.du,
        jnp.maximum(-r.tension, 0.0) ** 2,
        r.excess**2,
    )
    peaks = (adl, az, jnp.abs(r.u), r.winch_speed, r.tension, -r.tension)
    row = rows_in.reshape(rows_in.shape + (1,) * (r.dl.ndim - 1))

    def reduce(masked: bool):
        # where, not a product with the mask: a step left out may hold inf or NaN
        def keep(t, fill):
            return jnp.where(row, t, fill) if masked else t

        return (
            [jnp.sum(keep(t, 0.0), axis=0) for t in terms],
            [jnp.max(keep(t, -big), axis=0) for t in peaks],
        )

    sums, maxs = jax.lax.cond(jnp.all(rows_in), lambda: reduce(False), lambda: reduce(True))
    # a member that failed counts nothing from this block on (its rows may be inf or NaN)
    sums = [jnp.where(ok, v, 0.0) for v in sums]
    maxs = [jnp.where(ok, v, -big) for v in maxs]
    count = jnp.where(ok, jnp.sum(rows_in.astype(dtype)), 0.0)
    mask = row & ok if smooth else None
    return Acc(
        n=acc.n + count,
        sum_dl2=acc.sum_dl2 + sums[0],
        max_dl=jnp.maximum(acc.max_dl, maxs[0]),
        sum_z2=acc.sum_z2 + sums[1],
        max_z=jnp.maximum(acc.max_z, maxs[1]),
        sum_w2=acc.sum_w2 + sums[2],
        min_t=jnp.minimum(acc.min_t, -maxs[5]),
        max_t=jnp.maximum(acc.max_t, maxs[4]),
        n_slack=acc.n_slack + sums[3],
        sum_u2=acc.sum_u2 + sums[4],
        max_u=jnp.maximum(acc.max_u, maxs[2]),
        max_speed=jnp.maximum(acc.max_speed, maxs[3]),
        n_sat=acc.n_sat + sums[5],
        tv_u=acc.tv_u + sums[6],
        lse_dl=_lse_update(acc.lse_dl, adl / tau, mask) if smooth else acc.lse_dl,
        lse_z=_lse_update(acc.lse_z, az / tau, mask) if smooth else acc.lse_z,
        sum_slack2=acc.sum_slack2 + sums[7],
        sum_excess2=acc.sum_excess2 + sums[8],
    )


def _safe_sqrt(x):
    """√x with a finite gradient at 0 (double-where)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _smooth(lse, n, tau):
    unset = lse <= jnp.finfo(lse.dtype).min
    return jnp.where(unset, jnp.nan, tau * (jnp.where(unset, 0.0, lse) - jnp.log(n)))


def finalize(acc: Acc, dt: float, tau) -> dict[str, jax.Array]:
    """Accumulators -> the metrics of SPEC §7 (dict of scalars)."""
    n = jnp.maximum(acc.n, 1.0)
    rms_z = _safe_sqrt(acc.sum_z2 / n)
    rms_w = _safe_sqrt(acc.sum_w2 / n)
    return {
        "max_abs_rope_extension": acc.max_dl,
        "rms_rope_extension": _safe_sqrt(acc.sum_dl2 / n),
        "max_abs_payload_heave": acc.max_z,
        "rms_payload_heave": rms_z,
        "compensation_efficiency": 1.0 - rms_z / jnp.where(rms_w > 0, rms_w, 1.0),
        "min_tension": acc.min_t,
        "slack_fraction": acc.n_slack / n,
        "max_abs_u": acc.max_u,
        "rms_u": _safe_sqrt(acc.sum_u2 / n),
        "chattering_index": acc.tv_u / (n * dt),
        "rms_crane_heave": rms_w,
        "max_tension": acc.max_t,
        "max_winch_speed": acc.max_speed,
        "saturation_fraction": acc.n_sat / n,
        "smooth_max_abs_rope_extension": _smooth(acc.lse_dl, n, tau),
        "smooth_max_abs_payload_heave": _smooth(acc.lse_z, n, tau),
        "rms_slack_tension": _safe_sqrt(acc.sum_slack2 / n),
        "rms_saturation_excess": _safe_sqrt(acc.sum_excess2 / n),
    }
