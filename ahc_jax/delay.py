"""Sensor delay line (SPEC §4) in a block layout.

The measured signals of step k are s_k = [z, ż, Δl, Δl̇, ψ, ψ̇, w, ẇ, ẅ] (payload, rope/load
cell, winch encoder, crane-tip MRU). Channel group g is read τ_g = (n_g + f_g)·dt late:
    y_k = (1 − f_g)·s[k − n_g] + f_g·s[k − n_g − 1]   (linear interpolation, differentiable in f_g)
with s[j] = s[0] for j < 0 (a sensor reports its first reading until samples arrive).

Why blocks: the rollout advances in blocks of B ≤ min_g n_g steps, so every delayed reading a
block needs was produced by earlier blocks. The history of each signal is a ring of H = K·B rows
(step j at row j mod H) carried in the outer scan; a block's delayed readings are B + 1 whole
rows (static slices of two aligned slots), computed once per block, vectorised, and fed to the
inner scan as inputs; the block's own readings come back as scan outputs and are written into
the oldest slot once per block, in place. No per-step scatter, no per-step copy of the buffer (a
per-step `.at[k].set` into a (delay_steps, n_traj) buffer was measured 6× slower than NumPy on
this CPU), and no per-block copy either (appending by concatenation rewrote all H rows of every
signal each block: at 1024 members that was the largest per-block cost). Groups whose delay is
below one step (n_g = 0) are read in the step itself from the current and previous readings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

GROUPS = ("payload", "rope", "winch", "crane")
SIGNALS = ("z", "zd", "dl", "dld", "psi", "psid", "w", "wd", "wdd")
GROUP_COLUMNS = {"payload": (0, 2), "rope": (2, 4), "winch": (4, 6), "crane": (6, 9)}
N_SIGNALS = len(SIGNALS)
SIGNAL_GROUP = (0, 0, 1, 1, 2, 2, 3, 3, 3)  # group index of each signal


@dataclass(frozen=True)
class DelayLayout:
    """Static part of the delay line: whole steps per group, block length B, history rows H.

    ``aux_steps`` (> 0) is the delay of the controller's own delayed signals (its internal
    model's state for a Smith predictor, :meth:`Controller.aux`), kept in the same block layout
    with ``aux_history`` rows.
    """

    steps: tuple[int, ...]  # one per group (dl.GROUPS)
    block: int
    history: int
    aux_steps: int = 0
    aux_history: int = 0

    @property
    def delayed(self) -> tuple[bool, ...]:
        return tuple(n >= 1 for n in self.steps)


def _rows(n: int, block: int) -> int:
    """History rows for a delay of n steps: a whole number of blocks holding n + 1 readings."""
    return block * math.ceil((n + 1) / block) if n >= 1 else 0


def with_aux(layout: DelayLayout, aux_steps: int) -> DelayLayout:
    """The layout with a controller delay line of ``aux_steps`` (block shortened to fit)."""
    if aux_steps < 1:
        return layout
    block = min(layout.block, aux_steps)
    return DelayLayout(
        layout.steps,
        block,
        _rows(max(layout.steps), block),
        aux_steps,
        _rows(aux_steps, block),
    )


def with_block(layout: DelayLayout, block: int) -> DelayLayout:
    """The layout advanced in blocks of ``block`` steps (at most its block: the engine's
    cache-sized split, a divisor of it, or a truncation window shorter than it), the rings
    resized to the fewest whole blocks that hold each delay (a shorter block, a shorter ring)."""
    history = _rows(max(layout.steps), block)
    return DelayLayout(
        layout.steps, block, history, layout.aux_steps, _rows(layout.aux_steps, block)
    )


def plan(
    delays_s: dict[str, float],
    dt: float,
    interpolate: bool = True,
    max_block: int = 1000,
) -> tuple[DelayLayout, np.ndarray]:
    """Split per-group delays [s] into a static layout and fractional parts f_g ∈ [0, 1).

    Raises ValueError naming ``sensors.delay_<group>`` for a negative delay, or for a delay that
    is not a whole number of steps when interpolation is off.
    """
    steps, frac = [], []
    for g in GROUPS:
        d = float(delays_s.get(g, 0.0))
        if not math.isfinite(d) or d < 0:
            raise ValueError(f"sensors.delay_{g} = {d}: a delay must be a finite number >= 0 s")
        r = d / dt
        n = int(math.floor(r + 1e-9))
        f = r - n
        if abs(f) < 1e-9:
            f = 0.0
        if f > 0 and not interpolate:
            raise ValueError(
                f"sensors.delay_{g} = {d}: not a whole number of steps of sim.dt = {dt} s "
                f"({r:.6g} steps); set sensors.interpolate = true or choose a multiple of dt"
            )
        steps.append(n)
        frac.append(max(f, 0.0))
    delayed = [n for n in steps if n >= 1]
    block = min(min(delayed), max_block) if delayed else max_block
    return DelayLayout(tuple(steps), block, _rows(max(steps), block)), np.asarray(frac)


def _ring_rows(h, b, block: int, lag: int, m: int):
    """Rows of steps b·B − lag … b·B − lag + m − 1 from a ring [H, ...] of slots of B rows
    (m ≤ B + 1). The offset inside a slot is static, so this is at most two aligned
    ``dynamic_slice``s of whole slots and static slices of them (no per-element gather)."""
    B, K = block, h.shape[0] // block
    r = (-lag) % B  # offset of the first row inside its slot
    q = (lag + r) // B  # that slot is block b − q's
    first = jax.lax.dynamic_slice_in_dim(h, jnp.remainder(b - q, K) * B, B)
    if m <= B - r:
        return first[r : r + m]
    second = jax.lax.dynamic_slice_in_dim(h, jnp.remainder(b - q + 1, K) * B, B)
    return jnp.concatenate([first[r:], second[: m - (B - r)]])


def read_block(hist, layout: DelayLayout, frac, b, zeros: bool = True) -> tuple:
    """Delayed readings for block b: history (9 rings [H] or [H, n]) -> 9 arrays [B] or
    [B, n] (time is axis 0; a trailing member axis is kept, so rows are contiguous).

    Step j's reading sits at row j mod H; rows of steps before 0 hold the first reading.
    Signals of undelayed groups are zero (``zeros=False``: None); the step fills them
    (:func:`fill_undelayed`).
    """
    B = layout.block
    out = []
    for i, h in enumerate(hist):
        g = SIGNAL_GROUP[i]
        n = layout.steps[g]
        if n < 1:
            out.append(jnp.zeros((B,) + h.shape[1:], h.dtype) if zeros else None)
            continue
        rows = _ring_rows(h, b, B, n + 1, B + 1)  # s[k − n − 1] … s[k − n], k in the block
        a, prev = rows[1:], rows[:-1]
        out.append(a + frac[g] * (prev - a))
    return tuple(out)


def read_aux(hist, layout: DelayLayout, b) -> tuple[jax.Array, ...]:
    """The controller's delayed signals for block b (whole steps, no interpolation)."""
    B, n = layout.block, layout.aux_steps
    return tuple(_ring_rows(h, b, B, n, B) for h in hist)


def push_block(hist, rows, b):
    """Write block b's readings (9 arrays [B, ...]) into its slot of the rings ([H, ...]) in
    place: the oldest block is overwritten, nothing is copied."""
    if not hist or hist[0].shape[0] == 0:
        return hist
    B = rows[0].shape[0]
    slot = (b % (hist[0].shape[0] // B)) * B
    return tuple(
        jax.lax.dynamic_update_slice_in_dim(h, r, slot, axis=0)
        for h, r in zip(hist, rows, strict=True)
    )


def fill_undelayed(delayed, s_now, s_prev, layout: DelayLayout, frac) -> tuple:
    """Complete one step's reading (9 scalars): groups with n_g = 0 interpolate now/previous."""
    out = []
    for i, d in enumerate(delayed):
        g = SIGNAL_GROUP[i]
        if layout.delayed[g]:
            out.append(d)
        else:
            out.append(s_now[i] + frac[g] * (s_prev[i] - s_now[i]))
    return tuple(out)


def delay_signal(signal, n: int, frac=0.0):
    """Reference delay of a whole series [n_steps, ...] (tests and NumPy baselines)."""
    signal = jnp.asarray(signal)
    pad = jnp.repeat(signal[:1], n + 1, axis=0)
    padded = jnp.concatenate([pad, signal], axis=0)
    a = padded[1 : 1 + signal.shape[0]]
    b = padded[: signal.shape[0]]
    return a + frac * (b - a)
