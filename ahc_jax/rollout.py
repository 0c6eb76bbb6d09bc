"""Closed-loop rollouts: fixed-step RK4 in a nested ``lax.scan`` (SPEC §6).

Layout (see :mod:`ahc_jax.delay`): an outer scan over blocks of B steps carries the plant and
controller state, the sensor history and the metric accumulators; per block it evaluates the
crane tip on the block's RK4 grid (t_k, t_k + dt/2, t_k + dt) in one vectorised call, slices
the delayed readings out of the history, runs the inner scan over the B steps (which also
accumulates the block's metrics), appends the block's readings to the history and merges the
block's metrics into the run's. A controller with a crane-tip filter that updates every m > 1
steps (``[sim] control_period``) runs once per period: the inner scan is then over the block's
B/m periods, each the update and a scan of m plant steps under the held input (the other laws
run step by step with the update held: that was faster for them, measured). Each
block's steps are ``jax.checkpoint``-ed apart from the ring reads and writes (linear
slices), so under reverse mode a block stores only its small carry and the rows it reads,
not the rings; for long runs the blocks are also grouped √-wise into checkpointed
super-blocks, so that memory grows with √(number of blocks) (``SimSpec.checkpoint``).

Entry points (each jitted once; the controller and :class:`SimSpec` are static, everything
numeric is an argument, so new parameter values never recompile):

- :func:`simulate` — one trajectory, with the time history if ``spec.record``.
- :func:`simulate_ensemble` — ``vmap`` over members (wave, key) for a shared controller and
  plant, or a plant per member (its leaves [n], with the controller's model given).
- :func:`simulate_grid` — ``vmap`` over members and over a batch of parameter sets.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.extend.core import Literal

from . import adjoint as adj
from . import delay as dl
from . import metrics as mt
from . import plant as pl
from . import waves as wv
from .controllers.base import Controller, CraneReading, Measurement

STATUS = {0: "ok", 1: "nonfinite", 2: "diverged"}
#: SimSpec.adjoint's values
ADJOINTS = ("same", "float32")

#: scan a block period by period when the controller updates every m > 1 steps (False: step
#: by step, the update held by a select; the same results, tested)
_BY_PERIOD = True


class SensorParams(NamedTuple):
    """Numeric sensor/actuator settings (array leaves)."""

    frac: jax.Array  # [4] fractional delay per group, in steps
    noise_std: jax.Array  # [9] noise standard deviation per signal (units of the signal)
    u_max: jax.Array  # |u| limit [rad/s] (inf: none)
    rate_max: jax.Array  # |du/dt| limit [rad/s²] (inf: none)


def sensor_params(frac=None, noise_std=None, u_max=jnp.inf, rate_max=jnp.inf, dtype=jnp.float64):
    frac = jnp.zeros(4, dtype) if frac is None else jnp.asarray(frac, dtype)
    noise = jnp.zeros(dl.N_SIGNALS, dtype) if noise_std is None else jnp.asarray(noise_std, dtype)
    return SensorParams(frac, noise, jnp.asarray(u_max, dtype), jnp.asarray(rate_max, dtype))


@dataclass(frozen=True)
class SimSpec:
    """Static settings: shapes and structural choices only."""

    dt: float
    n_steps: int
    layout: dl.DelayLayout = field(default_factory=lambda: dl.DelayLayout((0, 0, 0, 0), 1000, 0))
    rope_model: str = "linear"
    noise: bool = False
    record: bool = True
    control_every: int = 1
    fail_bound: float = 1e3  # |Δl| [m] beyond which a run counts as diverged
    limits: bool = False  # actuator limits (|u| <= u_max, rate limit) applied
    rate_limited: bool = False  # the rate limit among them (a finite rate_max)
    needs_prev: bool = False  # a group has a fractional delay below one step
    smooth_max: bool = False  # accumulate the smooth maxima (two exp per step) for tuning
    # a second set of metric accumulators over the start-up, the steps before the window's
    # t_start: the "startup_*" metrics (a loss can price the start-up apart from the window)
    startup: bool = False
    # Truncated gradients: every `truncate_blocks` blocks the carried state is cut from the
    # derivative (stop_gradient), so d(metric)/d(params) only follows the state over a window
    # (bounded when the closed loop amplifies sensitivities over time); 0: exact gradients.
    truncate_blocks: int = 0
    # the engine splits the layout's blocks so that a [block, members] array stays within
    # `block_bytes`, and to at most `block_steps` steps while a [block, members] array of that
    # many steps holds at least `block_min_bytes` (see _cache_block); results do not depend
    # on them
    block_bytes: int = 1 << 20
    block_steps: int = 128
    block_min_bytes: int = 1 << 15
    # run the controller's crane-tip filter once per block in a scan of its own, before the
    # block's steps, when that channel is delayed (Controller.crane_filter). Results do not
    # depend on it. Under derivatives it is faster: inside the step XLA CPU fuses the filter's
    # sin/cos into every tangent consumer, and the tuner's forward-mode gradient ran 1.25–1.4×
    # faster without them there; a plain forward pass is 5–20 % slower (the extra loop)
    prefilter: bool = False
    # reverse-mode checkpointing: "blocks" stores each block's inputs (its small carry and the
    # delayed rows the controller reads: memory grows with the number of steps) and
    # recomputes the block; "nested" also groups the blocks into super-blocks that store only
    # their carry and rings (memory grows with √steps, one more forward pass); "auto": blocks
    # alone while their inputs fit in `checkpoint_bytes`, else the fewest blocks in
    # super-blocks that let the rest fit (see _checkpoint_plan; PD, 256 members × 100 s:
    # 237 MB and 4.9-5.1x the forward pass, against 427 MB and 4.5-4.8x for blocks alone).
    # Results do not depend on it
    checkpoint: str = "auto"
    checkpoint_bytes: int = 1 << 28
    # how many copies of every [block, members] array an outer vmap makes (simulate_grid's
    # parameter sets, the CMA-ES population): the block sizes and the checkpoint budget are
    # chosen for arrays that many times wider. Results do not depend on it
    batch: int = 1
    # an ensemble runs its members in chunks (a lax.map over them, each chunk vmapped inside
    # the scans as before) whose [members] row of one signal stays within `member_bytes`, so
    # that a step's working set stays in the core's cache; not below `member_min` members a
    # chunk; 0, or an outer vmap (batch > 1): the members in one piece. Results do not depend
    # on it (see _member_chunks)
    member_bytes: int = 1 << 11
    member_min: int = 32
    # how many lanes every array of the rollout carries: a forward-mode derivative with p
    # tangents (vmapped over them, the primal unbatched: optimize.objective.value_and_grad)
    # carries 1 + p, and the member chunks and blocks are sized for arrays that many times
    # wider (the forward-mode gradient w.r.t. PD's two gains, 256 members x 50 s, 12 % faster
    # in two processes; w.r.t. 14 parameters, x 20 s, 12 % and 16 %). Results do not depend
    # on it
    lanes: int = 1
    # the precision of reverse-mode derivatives: "same" (the plant's dtype) or "float32" (the
    # value still at the plant's dtype, the VJP that of the rollout run at float32:
    # adjoint.low_precision; the bench's PD gains, 256 members × 100 s: 2.8–2.9 forward
    # passes against 4.7–4.8, within 7e-7 relative); forward mode is not defined under it
    adjoint: str = "same"

    def __post_init__(self):
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"adjoint = {self.adjoint!r}: use one of {', '.join(ADJOINTS)}")
        if self.checkpoint not in ("auto", "blocks", "nested"):
            raise ValueError(f"checkpoint = {self.checkpoint!r}: use 'auto', 'blocks' or 'nested'")
        if self.batch < 1:
            raise ValueError(f"batch = {self.batch!r}: must be >= 1")
        if self.member_bytes < 0:
            raise ValueError(f"member_bytes = {self.member_bytes!r}: must be >= 0")
        if self.member_min < 1:
            raise ValueError(f"member_min = {self.member_min!r}: must be >= 1")
        if self.lanes < 1:
            raise ValueError(f"lanes = {self.lanes!r}: must be >= 1")


def make_spec(
    dt, t_final, delays_s=None, interpolate=True, max_block=1000, controller=None, **kw
) -> tuple[SimSpec, Any]:
    """SimSpec and the fractional delays [4] from per-group delays in seconds: the sensors',
    read as ``controller`` reads them when it is given (:meth:`Controller.reading_delays`: a
    Smith predictor holds a fresher rope or winch reading to the delay it compensates)."""
    n_steps = int(round(t_final / dt))
    max_block = min(max_block, n_steps)
    delays_s = dict(delays_s or {})
    if controller is not None:
        delays_s = controller.reading_delays(delays_s, dt)
    layout, frac = dl.plan(delays_s, dt, interpolate, max_block)
    kw.setdefault(
        "needs_prev", any(n == 0 and f > 0 for n, f in zip(layout.steps, frac, strict=True))
    )
    return SimSpec(dt=dt, n_steps=n_steps, layout=layout, **kw), frac


class Trajectory(NamedTuple):
    """Time history (SPEC §9): row k is the state at t[k] and the input held over [t_k, t_k+dt)."""

    t: jax.Array  # [n]
    x: jax.Array  # [n, 4]  Δl, Δl̇, ψ, ψ̇
    u: jax.Array  # [n]
    w: jax.Array  # [n, 3]  w, ẇ, ẅ
    z: jax.Array  # [n]
    tension: jax.Array  # [n]


class Result(NamedTuple):
    metrics: dict[str, jax.Array]
    status: jax.Array  # int32: 0 ok, 1 nonfinite, 2 diverged (see STATUS)
    t_fail: jax.Array  # s; inf when status == 0
    traj: Trajectory | None


def signals(p: pl.PlantParams, x, w, wd, wdd) -> tuple:
    """The measurable signals (9 scalars, order of delay.SIGNALS) at one instant."""
    z, zd = pl.payload_heave(p, x, w, wd)
    return (z, zd, x[0], x[1], x[2], x[3], w, wd, wdd)


def _per_member(mask, a):
    """A member mask [n] shaped to broadcast against a member-leading array [n, ...]."""
    return mask.reshape(mask.shape + (1,) * (jnp.ndim(a) - 1))


def _rollout(
    controller: Controller,
    spec: SimSpec,
    plant: pl.PlantParams,
    ctrl_params,
    wave: wv.Wave,
    sensors: SensorParams,
    win: mt.Window,
    key,
    model: pl.PlantParams | None = None,
) -> Result:
    """One rollout. ``model`` is the controller's model of the plant (default: the plant
    itself); pass it separately to study a plant that differs from what the controller knows."""
    return _run(controller, spec, plant, ctrl_params, wave, sensors, win, key, model, False)


def _ensemble(
    controller: Controller,
    spec: SimSpec,
    plant: pl.PlantParams,
    ctrl_params,
    waves: wv.Wave,
    sensors: SensorParams,
    win: mt.Window,
    keys,
    model: pl.PlantParams | None = None,
) -> Result:
    """n rollouts that share the controller and sensors; members on the leading axis of
    ``waves`` and ``keys``, and of ``plant``'s leaves where each member has its own plant
    (leaves [n]; ``model`` is then required: the controller's model, one for all).

    Layout: the step is written for one member and ``vmap``-ped inside the inner scan, while
    everything per block (history, delayed readings, crane tip on the block's grid) is kept
    as [time, member] arrays. A ``vmap`` of a per-member rollout would keep the
    scan carries member-leading ([n, H]) and the scan inputs/outputs time-leading ([B, n]), and
    transpose between them every block: at 1024 members those strided copies took about two
    thirds of the run (profiled). Large ensembles run in chunks of members, one after the
    other (:func:`_member_chunks`).
    """
    n = keys.shape[0]
    # a plant per member: every leaf [n] (the shared ones broadcast), cut into the chunks too
    per_member = any(jnp.ndim(a) > 0 for a in plant)
    if per_member:
        plant = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)), plant)
    itemsize = jnp.dtype(plant.equivalent_mass.dtype).itemsize
    # not under an outer vmap (spec.batch > 1): there chunks of 32 and 64 members ran 1.13x
    # faster at 8 sets x 512 members and 1.10x slower at 4 x 256 (PD, 10 s, wall time)
    budget = spec.member_bytes // spec.lanes if spec.batch == 1 else 0
    n_chunks, size = _member_chunks(n, itemsize, budget, spec.member_min)
    if n_chunks == 1:
        return _run(controller, spec, plant, ctrl_params, waves, sensors, win, keys, model, True)
    pad = n_chunks * size - n  # fewer than n_chunks: the last member repeated, then dropped

    def chunked(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((n_chunks, size) + a.shape[1:])

    def chunk(args):
        w, k, p = args
        p = p if per_member else plant
        # under reverse mode every chunk's stored rows are kept at once: the checkpoint plan
        # counts them all
        return _run(controller, spec, p, ctrl_params, w, sensors, win, k, model, True, n_chunks)

    res = jax.lax.map(chunk, jax.tree.map(chunked, (waves, keys, plant if per_member else ())))
    return jax.tree.map(lambda a: a.reshape((n_chunks * size,) + a.shape[2:])[:n], res)


def _member_chunks(n: int, itemsize: int, budget: int, floor: int) -> tuple[int, int]:
    """(chunks, members per chunk) of an ensemble of n members, ``itemsize`` bytes per member
    in a [members] row of one signal: the fewest chunks whose rows stay within ``budget``
    bytes, of nearly equal size (the last member repeated to fill them), not below
    ``floor`` members; (1, n) when the whole ensemble fits or ``budget`` is 0.

    Measured (PD, 1 s delay, 20 s, one device, wall time, min of 3-4 alternated calls), on
    the 2-core AMD EPYC VM with 512 KiB of L2 cache per core; the results bit-identical:

    - forward pass, 1024 members: float64 4.1e7 traj-steps/s in one piece, 6.2e7 in chunks
      of 256, 7.2e7 in chunks of 128 or 64; float32 8.3e7 in one piece, 1.3e8 in chunks of
      512, 1.5e8 in chunks of 256 to 64;
    - reverse-mode gradient w.r.t. the PD gains, 1024 members: chunks of 256 1.69x and
      chunks of 128 1.84x faster than one piece (the same memory); 512 members in chunks of
      256 1.20x; but 256 members in chunks of 128 1.08-1.17x *slower* (1.4x the memory), for
      a forward pass only 1.07-1.14x faster: hence the 2 KiB default (256 members at
      float64)."""
    size = max(budget // itemsize, floor, 1) if budget else n
    if n <= size:
        return 1, n
    n_chunks = -(-n // size)
    return n_chunks, -(-n // n_chunks)


def _warn_unheld(controller, spec: SimSpec) -> None:
    """A warning (at trace time) when the delay line delivers a group's readings whole steps
    fresher than the controller's design assumes (:meth:`Controller.compensated_delays`): a
    spec made without ``make_spec(..., controller=)``, so the reading is not held and the
    law takes it as older than it is (a Smith predictor then carries the mismatch forward)."""
    fresh = []
    for g, tau in controller.compensated_delays(spec.dt).items():
        n = spec.layout.steps[dl.GROUPS.index(g)]
        if n < int(round(tau / spec.dt)) - 1:
            fresh.append(f"{g} {n} steps late, designed for {tau:g} s")
    if fresh:
        warnings.warn(
            f"{controller.name}: readings fresher than its design ({'; '.join(fresh)}); make "
            "the spec with make_spec(..., controller=ctrl) to hold them to it",
            stacklevel=3,
        )


def _run(controller, spec, plant, ctrl_params, waves, sensors, win, keys, model, batched, copies=1):
    """The rollout engine; ``batched``: members on the leading axis of ``waves``/``keys``
    (block arrays [time, member]); otherwise one member with no member axis at all (a batch of
    one costs about 30 % more per step for the single runs of ``ahc reproduce``, measured).
    ``copies``: how many such runs keep their reverse-mode residuals at once (the chunks of an
    ensemble), for the checkpoint budget."""
    _warn_unheld(controller, spec)
    if spec.adjoint == "float32" and plant.equivalent_mass.dtype != jnp.float32:
        inner = dataclasses.replace(spec, adjoint="same")
        run = lambda *arrays: _run(controller, inner, *arrays, batched, copies)  # noqa: E731
        return adj.low_precision(run)(plant, ctrl_params, waves, sensors, win, keys, model)
    # a plant whose leaves have the member axis ([n], as _ensemble passes it): each member on
    # its own plant (the members' step constants carry it); the controller's model is then
    # given, one for all
    per_member = batched and any(jnp.ndim(a) > 0 for a in plant)
    if per_member and model is None:
        raise ValueError("a plant per member needs the controller's model (one for all members)")
    model = plant if model is None else model
    dtype = plant.equivalent_mass.dtype
    dt = spec.dt
    mshape: tuple = (jax.tree.leaves(waves)[0].shape[0],) if batched else ()  # member axis
    lay = dl.with_aux(spec.layout, controller.aux_delay())
    # blocks sized to the cache: a truncation window of k spec blocks is k·split engine blocks
    row_bytes = math.prod(mshape) * jnp.dtype(dtype).itemsize * spec.batch * spec.lanes
    zero = jnp.zeros((), dtype)
    cstate0 = controller.init(ctrl_params, model, dt)
    fstate0 = controller.crane_init(ctrl_params, model, dt)

    def sampled(k):
        """Whether the controller updates at step k (True: every step)."""
        return (k % spec.control_every) == 0 if spec.control_every > 1 else True

    def crane_filter(fs, reading, k):
        """The controller's crane-tip filter for one member at step k (held between updates)."""
        out, new = controller.crane_filter(ctrl_params, fs, CraneReading(*reading), k * dt, dt)
        return out, _held(sampled(k), new, fs)

    filtering = bool(jax.tree.leaves(jax.eval_shape(crane_filter, fstate0, (zero,) * 3, 0)))
    # a controller updating every m_ctrl > 1 steps is scanned period by period where that pays,
    # and the blocks are then chosen to hold whole periods: measured (CPU time, 128 members ×
    # 20 s, 10 ms period), the laws with a crane-tip filter ran 1.6–2.1× faster so (harmonic,
    # Wiener, FIR), those without 0.85–0.99× (PD, feedforward, FL-PD, SMC, SMC+NGPC): their
    # law costs less than the inner loop
    m_ctrl = spec.control_every
    periods = _BY_PERIOD and m_ctrl > 1 and filtering and lay.block % m_ctrl == 0
    split = lay.block // _cache_block(
        lay.block,
        row_bytes,
        spec.block_bytes,
        spec.block_steps,
        spec.block_min_bytes,
        m_ctrl if periods else 1,
    )
    lay = dl.with_block(lay, lay.block // split)
    B, H, Ha = lay.block, lay.history, lay.aux_history
    by_period = periods and B % m_ctrl == 0
    nb = math.ceil(spec.n_steps / B)
    never = jnp.asarray(jnp.iinfo(jnp.int32).max, jnp.int32)

    def members(a):
        return jnp.broadcast_to(a, mshape + jnp.shape(a))

    def each(f, *args, out_axes=0):
        """f over the members (vmap), or f itself for one member."""
        return jax.vmap(f, out_axes=out_axes)(*args) if batched else f(*args)

    def plant_in(consts):
        """The member's plant: from its step constants when each member has its own."""
        return consts[1] if per_member else plant

    rotating = isinstance(waves, wv.SineWave)
    if rotating:
        # per-member constants of the step: the wave and its half-step rotation
        rot = each(
            lambda w: wv.phasor_at(w._replace(phases=jnp.zeros_like(w.phases)), 0.5 * dt), waves
        )
        wave_consts: tuple = (waves, rot)
    else:
        wave_consts = ()
    consts = (wave_consts, plant if per_member else ())

    x0 = pl.rest_state(dtype)
    s0 = each(lambda w, c: signals(plant_in(c), x0, *wv.crane_tip(w, zero)), waves, consts)
    hist0 = tuple(jnp.broadcast_to(v, (H,) + mshape) for v in s0)
    crane_idx = tuple(range(*dl.GROUP_COLUMNS["crane"]))
    # the filter reads only the crane tip: delayed, its readings are known a block ahead
    prefilter = filtering and spec.prefilter and lay.delayed[dl.GROUPS.index("crane")]
    aux0 = tuple(jnp.full((Ha,) + mshape, v, dtype) for v in controller.aux(cstate0))
    keep_prev = not all(lay.delayed) and spec.needs_prev
    # With a control period the carry holds the held command beside the applied input: between
    # updates the saturation metrics see the command (not the input within the limits, which
    # counted a 10 ms period's saturation at one step in ten) and the input stays put
    holds_command = spec.control_every > 1

    def held_slot(u, u_cmd):
        """The carry's input slot: the applied input (and the held command)."""
        return (u, u_cmd) if holds_command else u

    def applied(slot):
        return slot[0] if holds_command else slot

    def command(slot):
        return slot[1] if holds_command else slot

    # inner carry (member-leading): plant state, controller state, held input (and command),
    # previous reading (and the crane filter's state when it runs in the step)
    inner0 = jax.tree.map(members, (x0, cstate0, held_slot(zero, zero)))
    inner0 = inner0 + (s0 if keep_prev else (),)
    inner0 = inner0 + (() if prefilter else jax.tree.map(members, fstate0),)
    # outer carry adds: the filter's state (per block), history, metric accumulators (a set
    # per window), failure code, first failed step
    n_windows = 2 if spec.startup else 1
    carry0 = (
        inner0,
        jax.tree.map(members, fstate0) if prefilter else (),
        (hist0, aux0),
        tuple(jax.tree.map(members, mt.init(dtype)) for _ in range(n_windows)),
        jnp.zeros(mshape, jnp.int32),
        members(never),
    )

    def counted(k):
        """Whether step k counts in each set of metrics: inside the run and the evaluation
        window (and, with ``spec.startup``, inside the run and before the window)."""
        t = k.astype(dtype) * dt
        run = k < spec.n_steps
        window = run & (t >= win.t_start) & (t <= win.t_end)
        return (window, run & (t < win.t_start)) if spec.startup else (window,)

    def rope_tension(p, x):
        tens = pl.tension(p, x)
        return jnp.maximum(tens, 0.0) if spec.rope_model == "slack" else tens

    def metric_row(p, x, s, w, u, u_prev, u_cmd):
        """The metrics' record of one step of one member on plant p."""
        return mt.StepRows(
            dl=x[0],
            z=s[0],
            w=w,
            winch_speed=p.winch_radius * jnp.abs(x[3]),
            tension=rope_tension(p, x),
            u=u,
            du=jnp.abs(u - u_prev),
            saturated=jnp.abs(u_cmd) > sensors.u_max,
            excess=jnp.maximum(jnp.abs(u_cmd) - sensors.u_max, 0.0),
        )

    def crane_in_step(ph, wave_xs, consts):
        """Crane tip at t, t+dt/2, t+dt for the step, and the phasor for the next step."""
        if not rotating:
            return ph, wave_xs
        wave, rot = consts[0]
        p1 = wv.phasor_rotate(ph, rot)
        p2 = wv.phasor_rotate(p1, rot)
        e0, e1, e2 = (wv.phasor_eval(wave, q) for q in (ph, p1, p2))
        return p2, (e0[0], ((e0[1], e0[2]), (e1[1], e1[2]), (e2[1], e2[2])))

    def control(c, xs, k, crane, p):
        """The control law at step k for one member on plant p, from the crane tip at the
        step's start (of :func:`crane_in_step`): (command, controller state, filter state),
        before holding and limits."""
        x, cs, _, s_prev, fs, _, _ = c
        _, delayed, aux_in, noise, filtered = xs
        _, (w0, wave3) = crane
        s_now = signals(p, x, w0, *wave3[0])
        reading = dl.fill_undelayed(
            delayed, s_now, s_prev if keep_prev else s_now, lay, sensors.frac
        )
        if spec.noise:
            reading = tuple(r + q for r, q in zip(reading, noise, strict=True))
        if filtering and not prefilter:
            filtered, fs = crane_filter(fs, tuple(reading[i] for i in crane_idx), k)
        meas = Measurement(*reading, aux=aux_in, filtered=filtered)
        u_cmd, cs_new = controller.step(ctrl_params, cs, meas, model, k * dt, dt)
        return u_cmd, cs_new, fs

    def limited(u_cmd, u_prev):
        """The applied input: the command within the actuator's limits. The rate limit acts
        on each update of the held input, |Δu| ≤ rate_max · control period (a slew limiter
        on the sampled command; every step without a control period). Per step instead, a
        10 ms period moved the input at a tenth of rate_max: between updates it is held."""
        u = u_cmd
        if spec.limits:
            u = jnp.clip(u, -sensors.u_max, sensors.u_max)
        if spec.limits and spec.rate_limited:
            u = pl.slewed(u, u_prev, sensors.rate_max * (dt * spec.control_every))
        return u

    def advance(p, k, crane, u, u_cmd, pp):
        """The plant's (pp) step k for one member under input u: its part of the carry
        (x, u_prev, s_prev, ph, acc) with the step's metrics, and its readings and input."""
        x, u_prev, _, _, acc = p
        ph, (w0, wave3) = crane
        s_now = signals(pp, x, w0, *wave3[0])
        x_new = pl.rk4_step(pp, x, u, wave3, dt, spec.rope_model)
        row = metric_row(pp, x, s_now, w0, u, u_prev, u_cmd)
        acc = tuple(mt.accumulate(a, row, c) for a, c in zip(acc, counted(k), strict=True))
        # the step's readings (9 signals at t_k) are its outputs for the history: only those
        # of delayed groups that something reads survive dead-code elimination (PD: 2 of 9)
        return (x_new, u, s_now if keep_prev else (), ph, acc), (s_now, u)

    def step(c, xs, consts, k):
        """One step of one member (the controller updates where k is a sample)."""
        x, cs, held_u, s_prev, fs, ph, acc = c
        u_prev, cmd_prev = applied(held_u), command(held_u)
        sample = sampled(k)
        crane = crane_in_step(ph, xs[0], consts)
        pp = plant_in(consts)
        u_cmd, cs_new, fs_new = control(c, xs, k, crane, pp)
        u_cmd = _held(sample, u_cmd, cmd_prev)
        cs_new = _held(sample, cs_new, cs)
        u_new = _held(sample, limited(u_cmd, u_prev), u_prev)
        p, (s_now, u) = advance((x, u_prev, s_prev, ph, acc), k, crane, u_new, u_cmd, pp)
        x, u, s_prev, ph, acc = p
        return (x, cs_new, held_slot(u, u_cmd), s_prev, fs_new, ph, acc), (
            s_now,
            u,
            controller.aux(cs),
        )

    def steps(c, xs):
        *per_member, k = xs
        return each(lambda c_, x_, m_: step(c_, x_, m_, k), c, tuple(per_member), consts)

    def sampled_step(c, xs, consts, k):
        """The controller's update at sample step k for one member: (input, command,
        controller state, filter state), held over the period."""
        # (the phasor's rotation to the step's end is dead code here, removed by XLA)
        crane = crane_in_step(c[5], xs[0], consts)
        u_cmd, cs_new, fs_new = control(c, xs, k, crane, plant_in(consts))
        return limited(u_cmd, applied(c[2])), u_cmd, cs_new, fs_new

    def held_step(p, xs, consts, u, u_cmd, k):
        """A step of the period under the held input and command (as in :func:`step`)."""
        crane = crane_in_step(p[3], xs[0], consts)
        return advance(p, k, crane, u, u_cmd, plant_in(consts))

    def period(c, xs):
        """One control period of m steps (leaves [m, ...]): the controller once, at its first
        step, then the plant's m steps under the held input; the controller's and the
        filter's states are not carried through them."""
        *per_member, k = xs
        x, cs, held_u, s_prev, _, ph, acc = c
        u_prev = applied(held_u)
        first = jax.tree.map(lambda a: a[0], tuple(per_member))
        u, u_cmd, cs_new, fs_new = each(
            lambda c_, x_, m_: sampled_step(c_, x_, m_, k[0]), c, first, consts
        )

        def held(p, xs_j):
            *pm, k_j = xs_j
            return each(
                lambda p_, x_, m_, u_, uc_: held_step(p_, x_, m_, u_, uc_, k_j),
                p,
                tuple(pm),
                consts,
                u,
                u_cmd,
            )

        (x, u, s_prev, ph, acc), (s, u_rows) = jax.lax.scan(
            held, (x, u_prev, s_prev, ph, acc), (*per_member, k)
        )
        # the controller's own delayed signals: the state before the update, then the held one
        aux_rows: tuple = ()
        if aux0:
            old, new = each(controller.aux, cs), each(controller.aux, cs_new)
            aux_rows = tuple(
                jnp.concatenate([a[None], jnp.broadcast_to(b, (m_ctrl - 1,) + b.shape)])
                for a, b in zip(old, new, strict=True)
            )
        return (x, cs_new, held_slot(u, u_cmd), s_prev, fs_new, ph, acc), (s, u_rows, aux_rows)

    def scan_steps(c, xs):
        """The block's steps: step by step, or period by period when the controller updates
        every m_ctrl > 1 steps and the block holds whole periods (the control law then runs
        once per period, not every step with its result discarded)."""
        if not by_period:
            return jax.lax.scan(steps, c, xs)
        xs = jax.tree.map(lambda a: a.reshape((B // m_ctrl, m_ctrl) + a.shape[1:]), xs)
        c, out = jax.lax.scan(period, c, xs)
        return c, jax.tree.map(lambda a: a.reshape((B,) + a.shape[2:]), out)

    def block(carry, b):
        """Block b: its delayed readings out of the rings, its steps (:func:`block_core`,
        checkpointed), its readings into the rings."""
        inner, fstate, (hist, aux_hist), acc, fail, k_fail = carry
        if spec.truncate_blocks:
            cut = (b % (spec.truncate_blocks * split)) == 0
            inner, fstate, hist, aux_hist = jax.tree.map(
                lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a),
                (inner, fstate, hist, aux_hist),
            )
        # None for the signals of undelayed groups (zeros, made in the core: an input of the
        # checkpointed core is stored per block under reverse mode)
        delayed = dl.read_block(hist, lay, sensors.frac, b, zeros=False) if H else None
        aux_in = dl.read_aux(aux_hist, lay, b) if Ha else ()
        (inner, fstate, acc, fail, k_fail), (s, aux_rows, out) = block_core(
            (inner, fstate, acc, fail, k_fail), delayed, aux_in, b
        )
        aux_hist = dl.push_block(aux_hist, aux_rows, b)
        hist = dl.push_block(hist, s, b)
        return (inner, fstate, (hist, aux_hist), acc, fail, k_fail), out

    @jax.checkpoint
    def block_core(carry, delayed, aux_in, b):
        """The steps of block b from its delayed readings. Checkpointed: under reverse mode a
        block stores its inputs (the small carry and the B + 1 rows it reads, not the rings:
        they are read and written outside, by linear slices) and recomputes the rest."""
        inner, fstate, acc, fail, k_fail = carry
        k = b * B + jnp.arange(B, dtype=jnp.int32)
        t_b = (b * B).astype(dtype) * dt
        if rotating:
            ph0 = each(lambda w: wv.phasor_at(w, t_b), waves)
            wave_xs = ()
        else:
            ph0 = ()
            # each [2B+1, n]: the block's RK4 grid, time leading
            w, wd, wdd = each(
                lambda wave: wv.crane_tip_grid(wave, t_b, 0.5 * dt, 2 * B + 1), waves, out_axes=1
            )
            wave_xs = (
                w[0:-1:2],
                tuple((wd[i : 2 * B + i : 2], wdd[i : 2 * B + i : 2]) for i in range(3)),
            )
        zeros = jnp.zeros((B,) + mshape, dtype)
        delayed = tuple(zeros if d is None else d for d in (delayed or (None,) * dl.N_SIGNALS))
        if spec.noise:
            z = each(
                # drawn in float64 (the same noise in float32 and float64 runs), then cast
                lambda q: jax.random.normal(
                    jax.random.fold_in(q, b), (dl.N_SIGNALS, B), jnp.float64
                ).astype(dtype),
                keys,
                out_axes=2,
            )
            noise = tuple(z[i] * sensors.noise_std[i] for i in range(dl.N_SIGNALS))
        else:
            noise = ()
        if prefilter:
            # the crane filter over the whole block first, from the block's delayed readings
            crane_r = tuple(delayed[i] + noise[i] if spec.noise else delayed[i] for i in crane_idx)

            def filter_step(fs, xs):
                *r, k_ = xs
                out, fs = each(lambda f, *r_: crane_filter(f, r_, k_), fs, *r)
                return fs, out

            fstate_new, filtered = jax.lax.scan(filter_step, fstate, (*crane_r, k))
        else:
            fstate_new, filtered = fstate, ()
        # the block's own metric accumulators (one set per window)
        acc0 = tuple(jax.tree.map(members, mt.init(dtype)) for _ in range(n_windows))
        inner_new, out = scan_steps(
            inner + (ph0, acc0), (wave_xs, delayed, aux_in, noise, filtered, k)
        )
        inner_new, acc_block = inner_new[:-2], inner_new[-1]
        s, u, aux_rows = out  # the block's readings (9 × [B, n]), inputs [B, n]
        # Failure is checked once per block: a block that ends non-finite or beyond the bound is
        # undone (the run stays frozen at its last good block) and its steps are not counted.
        x_end = inner_new[0]
        finite = jnp.isfinite(x_end[0] + x_end[1] + x_end[2] + x_end[3])
        bad = (~finite) | (jnp.abs(x_end[0]) >= spec.fail_bound)
        code = jnp.where(finite, 2, 1)
        newly = (fail == 0) & bad
        fail = jnp.where(newly, code, fail).astype(jnp.int32)
        k_fail = jnp.where(newly, b * B, k_fail).astype(jnp.int32)
        inner, fstate = jax.tree.map(
            lambda a, o: jnp.where(_per_member(fail > 0, a), o, a),
            (inner_new, fstate_new),
            (inner, fstate),
        )
        # the block's metrics count for the members whose block did not fail
        merged = []
        for a, a_block, in_block in zip(acc, acc_block, counted(k), strict=True):  # [B] each
            a_block = a_block._replace(n=a_block.n + jnp.sum(in_block.astype(dtype)))
            a = mt.merge(a, a_block, fail == 0)
            if spec.smooth_max:
                a = mt.update_smooth(a, s[2], s[0], in_block, fail == 0, win.softmax_temp)
            merged.append(a)
        acc = tuple(merged)
        out = (jnp.stack(s, -1), u, rope_tension(plant, s[2:6])) if spec.record else None
        return (inner, fstate, acc, fail, k_fail), (s, aux_rows, out)

    # the delayed rows a block stores under reverse mode: those of the signals the controller
    # reads (PD: 2 of 9), and its own delayed signals
    read = read_signals(controller, model, ctrl_params, dt)
    n_read = sum(lay.delayed[g] and r for g, r in zip(dl.SIGNAL_GROUP, read, strict=True))
    n_read += len(aux0)
    plan = _checkpoint_plan(spec, nb, B, row_bytes * copies, n_read, max(H, Ha))
    carry, out = _scan_checkpointed(block, carry0, nb, *plan)
    _, _, _, acc, status, k_fail = carry
    t_fail = jnp.where(status > 0, k_fail.astype(dtype) * dt, jnp.inf)
    m = mt.finalize_all(acc, dt, win.softmax_temp)
    traj = None
    if spec.record:
        # [blocks, B, (n,) ...] -> [(n,) steps, ...]
        s, u, tens = (a.reshape((-1,) + a.shape[2:])[: spec.n_steps] for a in out)
        if batched:
            s, u, tens = (jnp.moveaxis(a, 1, 0) for a in (s, u, tens))
        t = members(jnp.arange(spec.n_steps, dtype=dtype) * dt)
        traj = Trajectory(t=t, x=s[..., 2:6], u=u, w=s[..., 6:9], z=s[..., 0], tension=tens)
    return Result(m, status, t_fail, traj)


def _held(sample, new, old):
    """``new`` on a control sample, else ``old`` (a controller updates once per period)."""
    if sample is True:
        return new
    return jax.tree.map(lambda a, b: jnp.where(sample, a, b), new, old)


def _cache_block(
    block: int,
    row_bytes: int,
    budget: int = 1 << 20,
    steps: int = 128,
    min_bytes: int = 1 << 15,
    multiple: int = 1,
    floor: int = 50,
) -> int:
    """The engine's block: the largest divisor of the layout's ``block`` whose [block, members]
    arrays stay within ``budget`` bytes and, when ``steps`` rows of them hold at least
    ``min_bytes``, within ``steps`` steps; not below ``floor`` steps (per-block overhead)
    unless the block has no divisor in between (then its smallest divisor from ``floor``).
    Only multiples of ``multiple`` are taken (the controller's period, a divisor of ``block``:
    a block then holds whole periods).

    Measured, PD, 1 s delay (1000-step layout blocks), float64, CPU time in one process:

    - The byte budget: the per-block passes, the history writes and delayed reads then run in
      the 2 MiB L2 cache instead of memory. At 1024 members 125-step blocks ran 1.4× the
      1000-step ones; 0.5, 1 and 2 MiB within 10 % of each other, 0.25 MiB 1.2× slower.
    - The step cap: a block's reverse-mode pass stores its steps' residuals (about 26 [block,
      members] arrays). 125-step against 500- to 1000-step blocks: 256 members × 100 s, the
      forward pass 1.14× and the gradient 1.17× faster (nested checkpoints; blocks alone
      1.09×); 64 members × 60 s, 1.28× and 1.32×; 32 members 1.08× and 1.18×. With small
      rows the per-block overhead wins: at 8 members 125-step blocks ran the forward pass
      1.25× and the gradient 1.18× slower, hence ``min_bytes`` (32 KiB: 32 members at
      float64)."""
    target = budget // max(row_bytes, 1)
    if steps * row_bytes >= min_bytes:
        target = min(target, steps)
    if target >= block:
        return block
    divisors = [d for d in range(floor, block + 1) if block % d == 0 and d % multiple == 0]
    fits = [d for d in divisors if d <= target]
    return max(fits) if fits else min(divisors, default=block)


def read_signals(controller, plant: pl.PlantParams, ctrl_params, dt: float) -> list[bool]:
    """Which of the delayed signals (``delay.SIGNALS``) the controller's step reads, through
    its crane-tip filter too: an upper bound, from the jaxpr of its first step."""
    zero = jnp.zeros((), plant.equivalent_mass.dtype)

    def step(*r):  # the states built inside: traced, not run op by op
        cstate0 = controller.init(ctrl_params, plant, dt)
        fstate0 = controller.crane_init(ctrl_params, plant, dt)
        reading = CraneReading(*r[slice(*dl.GROUP_COLUMNS["crane"])])
        filtered = controller.crane_filter(ctrl_params, fstate0, reading, zero, dt)[0]
        meas = Measurement(*r, aux=controller.aux(cstate0), filtered=filtered)
        return controller.step(ctrl_params, cstate0, meas, plant, zero, dt)

    return _reads(step, (zero,) * dl.N_SIGNALS)


def feedback_groups(controller, plant: pl.PlantParams, ctrl_params, dt: float) -> list[str]:
    """The channel groups (``delay.GROUPS``) other than the crane tip whose readings the
    controller uses: empty for a pure feedforward (or open-loop) law, which has no loop."""
    read = read_signals(controller, plant, ctrl_params, dt)
    return [
        g
        for gi, g in enumerate(dl.GROUPS)
        if g != "crane" and any(r for r, sg in zip(read, dl.SIGNAL_GROUP, strict=True) if sg == gi)
    ]


def _reads(f, args) -> list[bool]:
    """Which of the arrays ``args`` f reads: an upper bound, from its jaxpr (an equation whose
    result is unused still counts)."""
    jaxpr = jax.make_jaxpr(f)(*args).jaxpr
    used = [v for e in jaxpr.eqns for v in e.invars] + list(jaxpr.outvars)
    used_ids = {id(v) for v in used if not isinstance(v, Literal)}
    return [id(v) in used_ids for v in jaxpr.invars]


def _checkpoint_plan(
    spec: SimSpec, nb: int, block: int, row_bytes: int, n_read: int, history: int
) -> tuple[int, int]:
    """(blocks per super-block, super-blocks): how reverse mode checkpoints the nb blocks
    (``spec.checkpoint``). The first per × n_super blocks are grouped into checkpointed
    super-blocks, which store their rings (``history`` rows of n_read signals, ``row_bytes``
    per row); the rest, the tail, store each block's inputs (its ``block + 1`` rows).

    "blocks": no super-blocks; "nested": all blocks in them (what does not fill the last one
    is the tail); "auto": no super-blocks while every block's inputs fit in
    ``spec.checkpoint_bytes``, else the fewest blocks in super-blocks that let the rest fit.
    Each super-block is run once more under reverse mode, so the extra forward pass costs the
    share of the blocks in super-blocks: PD, 256 members × 100 s in 256 MiB, 7 super-blocks
    of 62 of the 800 blocks, 237 MB (measured, see README)."""
    if spec.checkpoint == "blocks":
        return 1, 0
    per_block = (block + 1) * row_bytes * n_read
    ring = history * row_bytes * n_read
    ratio = ring / per_block if per_block else 1.0  # nothing read: nothing stored
    if spec.checkpoint == "nested":
        return _super_blocks(nb, ratio)
    if nb * per_block <= spec.checkpoint_bytes:
        return 1, 0
    for n_head in range(1, nb + 1):
        per, n_super = _super_blocks(n_head, ratio)
        tail = nb - per * n_super
        if (tail + per) * per_block + n_super * ring <= spec.checkpoint_bytes:
            return per, n_super
    return _super_blocks(nb, ratio)


def _super_blocks(n_head: int, ratio: float) -> tuple[int, int]:
    """(blocks per super-block, super-blocks) of a head of n_head blocks, the super-block's
    stored rings ``ratio`` times a block's stored rows: per ≈ √(n_head · ratio) minimises
    n_super · ratio + per (its memory, counted in blocks' rows) at n_super · per ≈ n_head."""
    per = min(n_head, max(1, round(math.sqrt(n_head * max(ratio, 1.0)))))
    return per, n_head // per


def _scan_checkpointed(block, carry, nb: int, per: int = 1, n_super: int = 0):
    """scan(block, carry, arange(nb)): the first per × n_super blocks in checkpointed
    super-blocks of ``per`` blocks (each block also checkpoints its own core), the rest in a
    plain scan (see :func:`_checkpoint_plan`)."""
    head = per * n_super
    assert head <= nb, (per, n_super, nb)
    if head == 0:
        return jax.lax.scan(block, carry, jnp.arange(nb))

    @jax.checkpoint
    def super_block(c, sb):
        return jax.lax.scan(block, c, sb * per + jnp.arange(per))

    carry, out = jax.lax.scan(super_block, carry, jnp.arange(n_super))
    if out is not None:
        out = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)
    if head < nb:
        carry, tail = jax.lax.scan(block, carry, head + jnp.arange(nb - head))
        if out is not None:
            out = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), out, tail)
    return carry, out


def _canonical(controller, spec, plant, *trees):
    """Cast every floating leaf to the plant's dtype (strongly typed), so a Python float or a
    weakly-typed array passed by a user does not trigger a recompilation."""
    dtype = jnp.asarray(plant.equivalent_mass).dtype

    def cast(x):
        a = jnp.asarray(x)
        return jnp.asarray(a, dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return (controller, spec, jax.tree.map(cast, plant)) + tuple(
        jax.tree.map(cast, t) if i < 4 else t for i, t in enumerate(trees)
    )


def _entry(fn, doc):
    jitted = jax.jit(fn, static_argnums=(0, 1))

    def entry(controller, spec, plant, ctrl_params, wave, sensors, win, key, model=None):
        args = _canonical(controller, spec, plant, ctrl_params, wave, sensors, win, key)
        if model is None:  # (the grid's entry takes none)
            return jitted(*args)
        dtype = args[2].equivalent_mass.dtype
        return jitted(*args, jax.tree.map(lambda x: jnp.asarray(x, dtype), model))

    entry.__doc__ = doc
    entry.jitted = jitted
    entry.lower = lambda *a: jitted.lower(*_canonical(*a))
    entry._cache_size = jitted._cache_size
    return entry


def _grid(controller, spec, plants, ctrl_params, waves, sensors, win, keys):
    # under the vmap over parameter sets every [block, members] array is one of n_sets
    n_sets = jax.tree.leaves(plants)[0].shape[0]
    spec = dataclasses.replace(spec, batch=spec.batch * n_sets)
    f = lambda p, c: _ensemble(controller, spec, p, c, waves, sensors, win, keys)  # noqa: E731
    return jax.vmap(f)(plants, ctrl_params)


simulate = _entry(
    _rollout,
    """simulate(controller, spec, plant, ctrl_params, wave, sensors, window, key, model=None)
-> Result

One closed-loop rollout (jitted once per controller/spec; numeric arguments never recompile);
``model``: the controller's model of the plant, where it is not ``plant`` ([model]).""",
)
simulate_ensemble = _entry(
    _ensemble, """Members stacked on the leading axis of ``waves`` and ``keys``."""
)
simulate_grid = _entry(
    _grid, """vmap over parameter sets (leading axis of plants and ctrl_params) × members."""
)


def status_names(status) -> list[str]:
    import numpy as np

    return [STATUS[int(s)] for s in np.ravel(np.asarray(status))]
