"""The tuning objective: a weighted sum of SPEC §7 metrics per member, averaged over an
ensemble of crane-tip histories drawn from a key, as a function of the unconstrained θ.

- Maxima are replaced by their smooth log-mean-exp forms (``smooth_max_abs_*``, temperature
  ``[sim] softmax_temp``): the hard max has the gradient of a single sample.
- Counts (slack fraction, saturation fraction) have zero gradient; use their differentiable
  stand-ins ``rms_slack_tension`` and ``rms_saturation_excess`` as penalties.
- ``startup_METRIC`` is METRIC over the start-up, the run before the evaluation window
  (t < ``[sim] t_eval_start``): a second set of accumulators in the rollout
  (``SimSpec.startup``), carried only when a term asks for it.
- A member whose run failed (diverged, non-finite) counts ``fail_loss``, a constant: its
  metrics are over the steps before failure and would otherwise reward instability.

Gradients (:func:`value_and_grad`): forward mode (one batched JVP with a tangent per θ entry,
the rollout's arrays sized for the 1 + p lanes: ``SimSpec.lanes``) needs no checkpointing; in
the bench it costs 3.2-3.5 forward passes for PD's two gains and 35-38 for 14 parameters, so
"auto" takes reverse mode (checkpointed blocks) beyond two (see :data:`AUTO_MAX_FORWARD`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.sharding import PartitionSpec as P

from ahc_jax import delay as dl
from ahc_jax import metrics as mt
from ahc_jax import plant as pl
from ahc_jax import rollout as ro
from ahc_jax import scenario as scn
from ahc_jax import sharding as sh
from ahc_jax import waves as wv
from ahc_jax.outputs import toml_value

from .transforms import ParamMap

SMOOTH = {
    "max_abs_rope_extension": "smooth_max_abs_rope_extension",
    "max_abs_payload_heave": "smooth_max_abs_payload_heave",
}
#: the metrics that count samples, with zero derivative almost everywhere, and their
#: differentiable stand-ins (refused as a loss and by ``ahc sensitivity``)
COUNTS = {"slack_fraction": "rms_slack_tension", "saturation_fraction": "rms_saturation_excess"}
NOT_A_LOSS = {
    "compensation_efficiency": "it is maximised; minimise rms_payload_heave (η = 1 − rms z/rms w)",
    "min_tension": "it is maximised; penalise rms_slack_tension instead",
    **{k: f"a count has zero gradient; use {v}" for k, v in COUNTS.items()},
}


@dataclass(frozen=True)
class LossSpec:
    """loss = Σ_i weight_i · metric_i per member; a failed member counts ``fail_loss`` (an
    argument of the objective, so choosing it does not recompile)."""

    terms: tuple[tuple[str, float], ...]

    @property
    def needs_smooth_max(self) -> bool:
        return any(k.removeprefix(mt.STARTUP).startswith("smooth_max") for k, _ in self.terms)

    @property
    def needs_startup(self) -> bool:
        """Whether a term prices the start-up (a ``startup_*`` metric, over the run before the
        evaluation window)."""
        return any(k.startswith(mt.STARTUP) for k, _ in self.terms)

    @staticmethod
    def make(loss: str, weights: dict | None = None) -> LossSpec:
        terms: dict[str, float] = {}
        for name, w in [(loss, 1.0), *(weights or {}).items()]:
            is_loss = name == loss and w == 1.0 and name not in terms
            where = f"loss = {name!r}" if is_loss else f"weights.{name}"
            # startup_METRIC: the metric over the run before the window (t < t_eval_start)
            base = name.removeprefix(mt.STARTUP)
            if base in NOT_A_LOSS:
                raise ValueError(f"[tune] {where}: {NOT_A_LOSS[base]}")
            metric = SMOOTH.get(base, base)
            if metric not in mt.ALL_KEYS:
                usable = [k for k in mt.METRIC_KEYS if k not in NOT_A_LOSS]
                raise ValueError(
                    f"[tune] {where}: not a metric (use one of {', '.join(usable)}, "
                    "rms_slack_tension, rms_saturation_excess, max_winch_speed; prefixed "
                    "startup_ for the run before [sim] t_eval_start)"
                )
            if isinstance(w, bool) or not isinstance(w, int | float):
                raise ValueError(f"[tune] weights.{name} = {toml_value(w)}: must be a number")
            if not (math.isfinite(w) and w >= 0):
                # every metric allowed here is lower-is-better: a negative weight would reward it
                # and leave the loss unbounded below
                raise ValueError(
                    f"[tune] weights.{name} = {toml_value(w)}: must be finite and >= 0"
                )
            key = (mt.STARTUP if name != base else "") + metric
            terms[key] = terms.get(key, 0.0) + float(w)
        return LossSpec(tuple(terms.items()))

    def member(self, metrics, status, fail_loss):
        total = sum(w * metrics[k] for k, w in self.terms)
        ok = (status == 0) & jnp.isfinite(total)
        return jnp.where(ok, jnp.where(ok, total, 0.0), fail_loss)


@dataclass(frozen=True, eq=False)
class Objective:
    """f(θ, key, fail_loss) -> (mean loss, aux) over ``n_members`` members drawn from ``key``.

    With a ``mesh`` of several devices (axis "members"; e.g. one host device per CPU core) the
    members are split over them (``shard_map``) whenever their number divides evenly; the
    values are the same up to the order of the final sums.

    Equal and hashed by identity: ``jax.jit`` keys its cache on the function, so an objective
    (or its bound methods) that compared equal to another of the same parameters, loss and
    member count would run the other's compiled rollout, whatever its scenario.
    """

    sc: scn.Scenario
    built: scn.Built
    param_map: ParamMap
    loss: LossSpec
    n_members: int
    mesh: jax.sharding.Mesh | None = None
    # a mix of sea states (scn.sea_mixture, stacked): member m is drawn in state m mod S;
    # None: the scenario's [wave]
    seas: wv.SeaState | None = None
    # a mix of true plants (scn.plant_mixture, stacked): member m runs on plant (m div S) mod P
    # (scn.mixture_index) under a controller whose model stays the scenario's ([model], else
    # [plant]); None: the scenario's plant
    plants: pl.PlantParams | None = None
    # a plant spread (scn.plant_spread): each member's true plant drawn about its plant (of the
    # mix, else [plant]) by pl.drawn from its noise key, under the same model
    spread: tuple = ()
    # a mix of true delays (scn.delay_mixture): the delay lines (SimSpec, SensorParams) the
    # controller, its design the scenario's, reads through; member m on line (m div S·P) mod D
    # (:meth:`mix_index`); (): the scenario's [sensors]
    delays: tuple = ()

    @property
    def n_seas(self) -> int:
        return 1 if self.seas is None else int(self.seas.hs.shape[0])

    @property
    def n_plants(self) -> int:
        return 1 if self.plants is None else int(self.plants.winch_gain.shape[0])

    @property
    def mix(self) -> int:
        """How many members hold each (sea state, plant, delay) of the mixes once: every
        ensemble's size (and each device's share of it) is a multiple of it."""
        return self.n_seas * self.n_plants * max(1, len(self.delays))

    @property
    def truncate_every_s(self) -> float:
        """The seconds between the gradient's cuts ([tune] truncate_s rounded to whole blocks
        of the delay line's layout; 0: not cut)."""
        spec = self.built.spec
        return spec.truncate_blocks * spec.layout.block * self.sc.dt

    def mix_index(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sea state, plant, true delay) of each of n members: m mod S, (m div S) mod P
        (:func:`scenario.mixture_index`) and (m div S·P) mod D."""
        seas, plants = scn.mixture_index(n, self.n_seas, self.n_plants)
        inner = self.n_seas * self.n_plants
        return seas, plants, (np.arange(n) // inner) % max(1, len(self.delays))

    def batched(self, k: int) -> Objective:
        """This objective for use under a vmap of ``k`` θ (SimSpec.batch): the same values,
        the rollout's blocks sized for arrays k times wider."""
        wider = lambda spec: dataclasses.replace(spec, batch=spec.batch * k)  # noqa: E731
        return dataclasses.replace(
            self,
            built=dataclasses.replace(self.built, spec=wider(self.built.spec)),
            delays=tuple((wider(spec), sens) for spec, sens in self.delays),
        )

    def members(self, key, n):
        """(waves, noise keys) for n members from one key (traceable)."""
        if self.seas is None:
            wave = scn.make_wave(self.sc, key, n_members=n)
        else:
            wave = scn.mixture_wave(self.sc, self.seas, key, n)
        return wave, jax.random.split(jax.random.fold_in(key, 1), n)

    def place(self, theta):
        """θ put where the tuner's updates leave it: replicated over the mesh (or committed to
        the one device). An uncommitted θ at the start and an updated one later are two input
        shardings, so every jitted function of θ compiled twice (the gradient: about 7 s)."""
        if self.mesh is None:
            return jax.device_put(theta, jax.devices()[0])
        return jax.device_put(theta, jax.sharding.NamedSharding(self.mesh, P()))

    def jit(self, fn):
        """fn(θ, ...) jitted, θ first :meth:`place`-d: one input sharding for every call, so
        one compilation (the tuner's forward pass, gradient, ensemble losses, baselines)."""
        jitted = jax.jit(fn)
        return lambda theta, *args: jitted(self.place(theta), *args)

    def _sharded(self, n: int) -> bool:
        """Whether n members are split over the mesh: with a mix of plants each device's share
        must hold whole cycles of the mixes (:attr:`mix`): a share's members get their plants
        by their index within it."""
        if not sh.splits(self.mesh, n):
            return False
        assert self.mesh is not None
        local = self.plants is None and not self.delays  # nothing indexed within a share
        return local or (n // self.mesh.size) % self.mix == 0

    def _shard(self, fn, out_specs):
        """fn(θ, fail_loss, waves, keys) run with the members split over the mesh."""
        assert self.mesh is not None
        return sh.over_members(fn, self.mesh, 2, 2, out_specs)

    def _losses(self, theta, fail_loss, waves, keys, differentiated=False, lanes=1):
        cp = self.param_map.to_params(theta, self.built.ctrl_params)
        return self.losses_of(cp, fail_loss, waves, keys, differentiated, lanes)

    def losses_of(self, cp, fail_loss, waves, keys, differentiated=False, lanes=1):
        """(per-member losses, rollout result) of the controller parameters ``cp`` themselves,
        not of a θ: also for values the transforms cannot express (a leaf on its bound).
        ``lanes``: 1 + the tangents of a forward-mode derivative taken of it (SimSpec)."""
        b = self.built

        def run(line, plant, model, waves, keys):
            spec, sensors = line
            if differentiated:  # the crane filter then runs per block (faster, see SimSpec)
                spec = dataclasses.replace(spec, prefilter=True, lanes=lanes)
            return ro._ensemble(
                b.controller, spec, plant, cp, waves, sensors, b.window, keys, model
            )

        if self.plants is None and not self.spread:
            plant, model = b.plant, b.model
        else:
            plant, model = self.member_plants(keys), b.controller_model
        if not self.delays:
            res = run((b.spec, b.sensors), plant, model, waves, keys)
        else:
            res = self._over_delays(run, plant, model, waves, keys)
        return self.loss.member(res.metrics, res.status, fail_loss), res

    def _over_delays(self, run, plant, model, waves, keys):
        """The rollout result of each member on its true delay (:meth:`mix_index`): the
        members of each delay line run together, and their results go back in member order."""
        n, d, inner = keys.shape[0], len(self.delays), self.n_seas * self.n_plants
        assert n % (d * inner) == 0, (n, d, inner)

        def part(a, j):  # members m with (m div inner) mod d == j, in order
            if jnp.ndim(a) == 0:  # a plant leaf shared by every member
                return a
            return a.reshape((n // (d * inner), d, inner) + a.shape[1:])[:, j].reshape(
                (n // d,) + a.shape[1:]
            )

        parts = [
            run(line, *jax.tree.map(lambda a, j=j: part(a, j), (plant, model, waves, keys)))
            for j, line in enumerate(self.delays)
        ]

        def merged(*a):  # [n / d] each, back to member order
            a = [x.reshape((n // (d * inner), 1, inner) + x.shape[1:]) for x in a]
            return jnp.concatenate(a, axis=1).reshape((n,) + a[0].shape[3:])

        return jax.tree.map(merged, *parts)

    def member_plants(self, keys) -> pl.PlantParams:
        """The true plant of each member (leaves [n]; ``keys``: the members' noise keys): member
        m on plant (m div S) mod P of :attr:`plants` (:func:`scenario.mixture_index`; a device's
        share holds whole cycles of the mixes, see :meth:`_sharded`), else on [plant]; drawn
        about it under :attr:`spread` (``pl.drawn`` from ``fold_in(key, 2)``). The controller's
        model stays the scenario's ([model], else [plant])."""
        b, n = self.built, keys.shape[0]
        if self.plants is None:
            mine = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)), b.plant)
        else:
            assert n % self.mix == 0, (n, self.mix)
            _, which, _ = self.mix_index(n)
            mine = jax.tree.map(lambda a: a[which], self.plants)
        if self.spread:
            draw = lambda p, k: pl.drawn(p, jax.random.fold_in(k, 2), self.spread)  # noqa: E731
            mine = jax.vmap(draw)(mine, keys)
        return mine

    def _sums(self, theta, fail_loss, waves, keys, differentiated=False, lanes=1):
        """(Σ loss, Σ aux) over the given members."""
        losses, res = self._losses(theta, fail_loss, waves, keys, differentiated, lanes)
        aux = {
            "failed": jnp.sum((res.status != 0).astype(losses.dtype)),
            **{k: jnp.sum(res.metrics[k]) for k, _ in self.loss.terms},
        }
        return jnp.sum(losses), aux

    def per_member(self, theta, key, fail_loss, n=None):
        n = n or self.n_members
        return self.losses_on(theta, fail_loss, *self.members(key, n))

    def losses_on(self, theta, fail_loss, waves, keys):
        """(per-member losses, rollout result) of θ on the members ``waves``, ``keys``, split
        over the mesh where they divide evenly."""
        if self._sharded(keys.shape[0]):
            return self._shard(self._losses, P(sh.AXIS))(theta, fail_loss, waves, keys)
        return self._losses(theta, fail_loss, waves, keys)

    def _mean(self, local, theta, key, fail_loss, n):
        """local(θ, fail_loss, waves, keys) -> sums over those members (a pytree), added
        across the mesh when sharded, divided by the number of members."""
        n = n or self.n_members
        waves, keys = self.members(key, n)
        if self._sharded(n):

            def summed(*args):
                return jax.lax.psum(local(*args), sh.AXIS)

            out = self._shard(summed, P())(theta, fail_loss, waves, keys)
        else:
            out = local(theta, fail_loss, waves, keys)
        return jax.tree.map(lambda a: a / n, out)

    def __call__(self, theta, key, fail_loss, n=None):
        return self._mean(self._sums, theta, key, fail_loss, n)

    def gradient_mode(self, mode: str = "auto") -> str:
        """The mode ``mode`` stands for: ``auto`` by :func:`auto_mode`, but reverse under
        ``[sim] adjoint = "float32"`` (a reverse-mode setting: JAX defines no forward mode
        through it), where an explicit ``forward`` is refused."""
        if self.built.spec.adjoint == "same":
            return mode if mode != "auto" else auto_mode(self.param_map.size)
        if mode == "forward":
            raise scn.ScenarioError(
                f"[sim] adjoint = {self.built.spec.adjoint!r}: a reverse-mode setting, and "
                "[tune] gradient = 'forward' asks for forward mode (use 'reverse' or 'auto')"
            )
        return "reverse"

    def value_and_grad(self, mode: str = "auto"):
        """(θ, key, fail_loss) -> ((mean loss, aux), ∂/∂θ).

        Each device differentiates the sum over its own members (forward or reverse, see the
        module-level :func:`value_and_grad`) and the sums are added across the mesh, so the
        derivative is never taken through the sharding itself."""

        use = self.gradient_mode(mode)
        # forward mode carries a tangent per θ entry beside the primal through the rollout
        lanes = 1 + self.param_map.size if use == "forward" else 1

        def local(theta, fail_loss, waves, keys):
            def f(th):
                return self._sums(th, fail_loss, waves, keys, True, lanes)

            return value_and_grad(f, use)(theta)

        return lambda theta, key, fail_loss, n=None: self._mean(local, theta, key, fail_loss, n)


def make_objective(
    sc: scn.Scenario,
    param_names=None,
    loss: LossSpec | None = None,
    n_members: int = 16,
    bounds=None,
    truncate_s: float = 0.0,
    devices=None,
    sea_states=None,
    plants=None,
    plant_spread: tuple = (),
    delays=None,
) -> Objective:
    """The objective of scenario ``sc``; ``sea_states``: a list of [wave] overrides (hs, tp,
    gamma, rao) whose mix the members are drawn from, in turn (``[tune] sea_states``);
    ``plants``: a list of [plant] overrides, the true plants the members run on, in turn
    (``[tune] plants``; the controller's model stays the scenario's: [model], else [plant]);
    ``plant_spread``: each member's true plant drawn about that (``[tune] plant_spread``,
    validated by scn.plant_spread); ``delays``: a list of [sensors] delay overrides, the true
    delays the members run on, in turn (``[tune] delays``; the controller's design, and so
    its predictor's horizon, stays the scenario's [sensors])."""
    from .transforms import make_param_map

    loss = loss or LossSpec.make("rms_rope_extension")
    b = scn.build(sc, record=False, smooth_max=loss.needs_smooth_max, startup=loss.needs_startup)
    if loss.needs_startup and not float(b.window.t_start) > 0:
        first = next(k for k, _ in loss.terms if k.startswith(mt.STARTUP))
        raise ValueError(
            f"[tune] '{first}': prices the start-up, the run before [sim] t_eval_start, and "
            f"t_eval_start = {float(b.window.t_start):g} leaves none"
        )
    b.spec = _truncated(b.spec, sc.dt, truncate_s)
    lines = () if delays is None else delay_lines(sc, b.controller, loss, delays, "[tune] delays")
    lines = tuple((_truncated(spec, sc.dt, truncate_s), sens) for spec, sens in lines)
    pm = make_param_map(b.controller, b.ctrl_params, param_names, bounds)
    mesh = sh.member_mesh(devices) if devices is not None and len(devices) > 1 else None
    seas = scn.sea_mixture(sc, sea_states, "[tune] sea_states") if sea_states is not None else None
    plant_mix = scn.plant_mixture(sc, plants, "[tune] plants") if plants is not None else None
    spread = tuple(plant_spread)
    return Objective(sc, b, pm, loss, int(n_members), mesh, seas, plant_mix, spread, lines)


def delay_lines(sc: scn.Scenario, ctrl, loss: LossSpec, variants, where: str) -> tuple:
    """The true delays ``variants`` (:func:`scenario.delay_mixture`) as the delay lines an
    objective of ``loss`` runs through (unrecorded, with the smooth max and the start-up its
    terms ask for), the controller ``ctrl``'s design kept."""
    options = dict(record=False, smooth_max=loss.needs_smooth_max, startup=loss.needs_startup)
    return tuple(scn.delay_mixture(sc, ctrl, variants, where, **options))


def _truncated(spec: ro.SimSpec, dt: float, truncate_s: float) -> ro.SimSpec:
    """``spec`` with its gradient cut every ``truncate_s`` (whole blocks; 0: not cut). A window
    shorter than the delay line's block shortens the block to it, so that it is cut where
    asked (the block is the shortest delay's steps, at most 1000: without a delay, or at a
    coarse dt, it was the whole run and nothing was cut); a longer one is rounded to whole
    blocks (:attr:`Objective.truncate_every_s` says to what)."""
    if truncate_s <= 0:
        return spec
    steps = max(1, int(round(truncate_s / dt)))
    if steps < spec.layout.block:  # the values do not depend on the block (tests)
        spec = dataclasses.replace(spec, layout=dl.with_block(spec.layout, steps))
    blocks = max(1, int(round(truncate_s / (dt * spec.layout.block))))
    return dataclasses.replace(spec, truncate_blocks=blocks)


#: ``gradient = "auto"``: forward mode for at most this many parameters, reverse beyond. A rule
#: of the parameter count, not a timing, so that a run is repeatable: the tuner used to time both
#: modes at its start and take the faster, and runs of one config then took different modes
#: (and, in flat valleys, different paths) from the machine's noise. Measured (in forward
#: passes): 2 gains, PD 256 members × 100 s, forward 3.3–4.9 against reverse 4.1–5.3, forward
#: the cheaper in each of seven bench runs; 4 SMC gains, forward / reverse 5.93 / 4.25 (JONSWAP,
#: harmonic prediction), 1.79 / 1.75 and 1.69 / 2.08 (Wiener), 3.08 / 3.05 and 2.91 / 3.15
#: (W1): close, and a JVP per parameter grows with their number. Measured again with forward
#: mode's arrays sized for its lanes (``SimSpec.lanes``; the shipped configs' objectives, one
#: process, fastest of 5 calls in turn): forward / reverse 4.34 / 3.38 (W1), 5.33 / 4.05
#: (harmonic), 2.56 / 2.08 (Wiener): reverse the cheaper for four gains on all three
AUTO_MAX_FORWARD = 2


def auto_mode(n: int, max_forward: int = AUTO_MAX_FORWARD) -> str:
    """The mode ``"auto"`` stands for with n parameters (see :data:`AUTO_MAX_FORWARD`)."""
    return "forward" if n <= max_forward else "reverse"


def value_and_grad(f, mode: str = "auto", max_forward: int = AUTO_MAX_FORWARD):
    """(value, aux), grad of f(θ, *args) -> (scalar, aux) with respect to the flat vector θ.

    ``forward``: a JVP per basis vector, vmapped (cost ≈ one forward pass of a wider state,
    no stored history); ``reverse``: ``jax.value_and_grad`` through the checkpointed rollout;
    ``auto``: forward when θ has at most ``max_forward`` entries (default
    :data:`AUTO_MAX_FORWARD`), else reverse.
    """

    def reverse(theta, *args):
        return jax.value_and_grad(f, has_aux=True)(theta, *args)

    def forward(theta, *args):
        flat, unravel = ravel_pytree(theta)

        def one(t):
            (v, aux), (dv, _) = jax.jvp(lambda q: f(unravel(q), *args), (flat,), (t,))
            return v, aux, dv

        basis = jnp.eye(flat.size, dtype=flat.dtype)
        v, aux, dv = jax.vmap(one, out_axes=(None, None, 0))(basis)
        return (v, aux), unravel(dv)

    def dispatch(theta, *args):
        n = ravel_pytree(theta)[0].size
        use = mode if mode != "auto" else auto_mode(n, max_forward)
        return (forward if use == "forward" else reverse)(theta, *args)

    return dispatch
