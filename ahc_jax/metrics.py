"""Metrics of SPEC §7, accumulated inside the rollout (memory independent of the run length)
and finalised into a dict of scalars. Each step folds its values into the block's own
accumulators (:func:`accumulate`, scalars per member carried by the inner scan), and each block
is merged into the run's once it is known not to have failed (:func:`merge`). Carried in the
step this costs a few operations per member; reducing [block, member] rows once per block, as
before, had cost about 30 % of a PD rollout at 1024 members (XLA CPU reduces over the leading
axis element by element): the PD forward pass became 1.3-1.4x faster.

With ``SimSpec.startup`` a second set of accumulators takes the steps before the window (the
start-up): :func:`finalize_all` returns their metrics too, prefixed ``startup_``.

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
    """One step's record (a scalar per member): what the metrics need."""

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


#: how a block's accumulators combine with the run's (the smooth maxima aside)
SUM_FIELDS: tuple[str, ...] = ("n", "sum_dl2", "sum_z2", "sum_w2", "n_slack", "sum_u2", "n_sat")
SUM_FIELDS += ("tv_u", "sum_slack2", "sum_excess2")
MAX_FIELDS = ("max_dl", "max_z", "max_t", "max_u", "max_speed")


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


def accumulate(acc: Acc, r: StepRows, counted) -> Acc:
    """Fold one step (scalars per member) into a block's accumulators; ``counted``: whether
    the step is inside the evaluation window and the run. Left alone: the count ``n`` (the
    same for every member, so the caller counts a block's steps once, not per member and
    step) and the smooth maxima (they need a shift per block, see :func:`update_smooth`)."""
    big = jnp.finfo(r.dl.dtype).max

    def add(total, v):
        return total + jnp.where(counted, v, 0.0)

    def peak(current, v):
        return jnp.maximum(current, jnp.where(counted, v, -big))

    return acc._replace(
        sum_dl2=add(acc.sum_dl2, r.dl**2),
        max_dl=peak(acc.max_dl, jnp.abs(r.dl)),
        sum_z2=add(acc.sum_z2, r.z**2),
        max_z=peak(acc.max_z, jnp.abs(r.z)),
        sum_w2=add(acc.sum_w2, r.w**2),
        min_t=-peak(-acc.min_t, -r.tension),
        max_t=peak(acc.max_t, r.tension),
        n_slack=add(acc.n_slack, (r.tension <= 0).astype(r.dl.dtype)),
        sum_u2=add(acc.sum_u2, r.u**2),
        max_u=peak(acc.max_u, jnp.abs(r.u)),
        max_speed=peak(acc.max_speed, r.winch_speed),
        n_sat=add(acc.n_sat, r.saturated.astype(r.dl.dtype)),
        tv_u=add(acc.tv_u, r.du),
        sum_slack2=add(acc.sum_slack2, jnp.maximum(-r.tension, 0.0) ** 2),
        sum_excess2=add(acc.sum_excess2, r.excess**2),
    )


def merge(total: Acc, block: Acc, ok) -> Acc:
    """``total`` with a block's accumulators folded in, for the members ``ok`` (a member whose
    block failed counts nothing from it: its steps may hold inf or NaN)."""
    combine = {k: jnp.add for k in SUM_FIELDS} | {k: jnp.maximum for k in MAX_FIELDS}
    combine["min_t"] = jnp.minimum
    out = {
        k: jnp.where(ok, op(getattr(total, k), getattr(block, k)), getattr(total, k))
        for k, op in combine.items()
    }
    return total._replace(**out)


def update_smooth(acc: Acc, dl, z, rows_in, ok, tau) -> Acc:
    """The smooth maxima of Δl and z folded over one block of rows [B, (n)]."""
    row = rows_in.reshape(rows_in.shape + (1,) * (dl.ndim - 1))
    mask = row & ok
    return acc._replace(
        lse_dl=_lse_update(acc.lse_dl, jnp.abs(dl) / tau, mask),
        lse_z=_lse_update(acc.lse_z, jnp.abs(z) / tau, mask),
    )


def _safe_sqrt(x):
    """√x with a finite gradient at 0 (double-where)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _smooth(lse, n, tau):
    unset = lse <= jnp.finfo(lse.dtype).min
    return jnp.where(unset, jnp.nan, tau * (jnp.where(unset, 0.0, lse) - jnp.log(n)))


#: the metrics over the start-up, the run before the evaluation window (``SimSpec.startup``),
#: carry this prefix: ``startup_max_abs_rope_extension`` etc.
STARTUP = "startup_"
#: the fraction of the start-up with the rope slack: what every command reports of the start-up
#: when the window leaves it out (simulate's metrics.json, the sweep's startup_slack_prob)
STARTUP_SLACK = STARTUP + "slack_fraction"


def finalize_all(accs: tuple[Acc, ...], dt: float, tau) -> dict[str, jax.Array]:
    """The window's metrics, and with a second set of accumulators (the start-up's) those
    too, each key prefixed :data:`STARTUP`."""
    m = finalize(accs[0], dt, tau)
    for acc in accs[1:]:
        m |= {STARTUP + k: v for k, v in finalize(acc, dt, tau).items()}
    return m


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
