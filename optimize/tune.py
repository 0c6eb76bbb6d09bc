"""`ahc tune CONFIG [--out DIR] [--resume]`: gradient descent (optax) on controller parameters
through the whole closed loop, over fresh ensembles each step, judged on a held-out ensemble;
optionally a black-box baseline on the same objective and budget: CMA-ES on the same
per-generation ensembles, or Nelder-Mead (a hand-rolled SciPy loop's method) on one fixed one.

Outputs in DIR: ``result.json``, ``tuned.toml`` (runnable by ``ahc simulate``), with a
baseline ``baseline.toml`` (the baseline's final parameters, as runnable), ``history.csv``,
``loss.png`` (loss curves, and held-out loss against rollouts for both methods),
``before_after.png`` (a held-out member's Δl and payload heave before and after).
``checkpoint.npz`` (and ``baseline_checkpoint.npz``) are written as it goes; a killed run
continues with ``--resume`` and ends where an uninterrupted run would (the per-step ensembles
come from ``fold_in(seed, step)``, the optimiser state is saved exactly).

Exploding gradients: a stable closed loop forgets its past, so d(metric)/dθ is bounded; gains
near the stability edge (or beyond it with the delay) make sensitivities grow like e^{σt} over
a long rollout. Measured on W1 with the 1 s delay: raising λ from 29 to 44 tipped the loop into
a saturated limit cycle, the loss jumped from 0.008 to 0.97 and the gradient norm from 0.01 to
1e5…1e14, and Adam (even clipped) kept walking along the useless direction. Four guards:
gradient clipping by global norm (``clip``); a step-back rule (``explode``: a gradient norm
that many times the recent median means θ crossed an edge: θ goes halfway back to the last
point with a sane gradient and the step size halves, recovering by 10 % per good step);
failed runs counted as a constant ``fail_loss``; and optional truncation (``truncate_s``: the
state is cut from the derivative every so many seconds, bounding the growth horizon).

On JONSWAP Hs 3 m / Tp 9 s with the 1 s delay the edge is reached by a few members of an
ensemble at a time: untruncated, the gradient norm went from a median 0.05 to 9e5 at step 126
(λ ≈ 12) and stayed there; a variant of the step-back rule that also asked for a loss rise let
Adam walk on (λ 12 → 14) and the held-out loss went from 0.200 (step 120) to 0.531 (step 200).
With ``truncate_s = 10`` the same gradient at step 126 has norm 1.2 instead of 7.4e3, and the
configuration ships with it.

``optimizer = "bfgs"`` replaces Adam by quasi-Newton steps (:mod:`optimize.bfgs`) on one
fixed training ensemble (that of step 0), for objectives without randomness such as a regular
wave: the line search compares loss values, so they must come from the same function, and
the gradient must be that function's own (no ``truncate_s``). Each step costs its trials'
gradients; a line search that finds no decrease ends the run (``converged_at_step``).

``select = "validation"`` hands over (tuned.toml, ``params``, ``heldout_final_loss``) the
evaluated step whose θ is best on a validation ensemble of its own seed, not the last step's:
early stopping for a run that walks over a stability edge late. The held-out set stays out of
the choice, so its figure is not an optimistic one; the validation evaluations are charged to
the rollouts.

Rollouts are counted in forward passes of one member: a gradient counts as its cost timed at
the start (the fastest of a few interleaved calls against the forward pass), and a baseline's
budget is the gradient run's count. The timing moves with the shared machine's speed, and the
baseline's budget and final value with it (the smc+ngpc JONSWAP run: 9.70 and 11.99 passes in
two runs, the same gradient path); ``gradient_cost = C`` counts each gradient as C passes
instead, so that a rerun gives the baseline the same budget.
"""

from __future__ import annotations

import math
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from ahc_jax import outputs as io
from ahc_jax import scenario as scn
from ahc_jax import simulate_cmd as simc
from ahc_jax.bench import fastest_in_turn
from ahc_jax.progress import Progress

from . import baselines, bfgs, report
from .objective import LossSpec, Objective, make_objective
from .report import tuned_scenario

COST_REPEATS = 3  # timed calls of the forward pass and of the gradient at the start

TUNE_KEYS = {
    "params",
    "loss",
    "weights",
    "n_members",
    "steps",
    "learning_rate",
    "seed",
    "heldout_members",
    "heldout_seed",
    "baseline",
    "baseline_budget",
    "baseline_sigma",
    "bounds",
    "truncate_s",
    "clip",
    "schedule",
    "gradient",
    "eval_every",
    "checkpoint_every",
    "fail_loss",
    "explode",
    "optimizer",
    "max_step",
    "select",
    "validation_members",
    "validation_seed",
    "patience",
    "gradient_cost",
    "sea_states",
    "plants",
    "plant_spread",
    "plant_margins",
    "delays",
}


@dataclass
class TuneConfig:
    params: list | None = None
    loss: str = "rms_rope_extension"
    weights: dict = field(default_factory=dict)
    n_members: int = 16
    steps: int = 200
    learning_rate: float = 0.05
    seed: int = 0
    heldout_members: int = 64
    heldout_seed: int = 1
    baseline: str | None = None
    baseline_budget: float = 1.0  # × the gradient run's rollout-equivalents
    baseline_sigma: float = 0.5  # initial step in θ (log-gains: a factor e^0.5)
    bounds: dict = field(default_factory=dict)
    truncate_s: float = 0.0
    clip: float = 1.0
    schedule: str = "cosine"
    gradient: str = "auto"
    eval_every: int = 0  # 0: steps // 10
    checkpoint_every: int = 10
    fail_loss: float | None = None  # None: 10 × the worst held-out member at the start
    explode: float = 100.0  # a gradient norm this many times the recent median: step back
    optimizer: str = "adam"  # "bfgs": quasi-Newton on one fixed training ensemble
    max_step: float = 1.0  # bfgs: the longest step in θ (a log gain: a factor e)
    # "validation": tuned.toml gets the evaluated step best on a validation ensemble of its own
    # seed (charged to the rollouts), judged on the held-out set; "last": the last step's θ
    select: str = "last"
    validation_members: int = 0  # 0: heldout_members
    validation_seed: int | None = None  # None: heldout_seed + 1
    # select = "validation": stop once this many evaluations in a row have not lowered the
    # validation loss (0: run every step)
    patience: int = 0
    # forward passes a gradient counts as in the rollouts (and so in a baseline's budget);
    # None: the cost timed at the start, which moves with the machine's speed from run to run
    gradient_cost: float | None = None
    # a mix of sea states, each a table of [wave] overrides (hs, tp, gamma, rao): every
    # ensemble (training, held-out, validation, the baseline's) draws member m in state m mod S
    sea_states: list | None = None
    # a mix of true plants, each a table of [plant] overrides (a robust tune over the plant's
    # uncertainty): every ensemble draws member m on plant (m div S) mod P, S the sea states
    # (1 without), under a controller whose model stays the scenario's ([model], else [plant])
    plants: list | None = None
    # a plant spread ({name: s}, scn.plant_spread): each member of every ensemble on a true plant
    # drawn about its plant, each named parameter times 1 + s·u, u uniform in [-1, 1] (fresh
    # draws with the training members each step, the held-out's from their seed)
    plant_spread: tuple = ()
    # plant parameters (SPEC §2 names) whose margins result.json reports: the held-out
    # members on the plant with each scaled alone (report.PLANT_FACTORS), the model nominal
    plant_margins: list | None = None
    # a mix of true delays, each a table of [sensors] delay overrides (delay, delay_<group>): a
    # robust tune over the delay's uncertainty, member m on delay (m div S·P) mod D, under a
    # controller whose design (its predictor's horizon) stays the scenario's [sensors]
    delays: list | None = None

    @staticmethod
    def from_scenario(sc: scn.Scenario) -> TuneConfig:
        t = sc.section("tune")
        scn._check_keys("tune", t, TUNE_KEYS)
        c = TuneConfig()
        ints = ("n_members", "steps", "seed", "heldout_members", "heldout_seed", "eval_every")
        for k in ints + ("checkpoint_every", "validation_members", "validation_seed", "patience"):
            if k in t:
                v = t[k]
                if isinstance(v, bool) or not isinstance(v, int):
                    raise scn.ScenarioError(f"[tune] {k} = {io.toml_value(v)}: must be an integer")
                lo = 0 if k in ("seed", "heldout_seed", "validation_seed", "eval_every") else 1
                if v < lo:
                    raise scn.ScenarioError(f"[tune] {k} = {v}: must be >= {lo}")
                setattr(c, k, v)
        if "explode" in t:
            c.explode = scn._num("tune", "explode", t["explode"], nonneg=True)
        for k in ("learning_rate", "baseline_budget", "baseline_sigma", "clip", "max_step"):
            if k in t:
                setattr(c, k, scn._num("tune", k, t[k], positive=True))
        if "truncate_s" in t:
            c.truncate_s = scn._num("tune", "truncate_s", t["truncate_s"], nonneg=True)
        if "fail_loss" in t:
            c.fail_loss = scn._num("tune", "fail_loss", t["fail_loss"], positive=True)
        if "gradient_cost" in t:
            c.gradient_cost = scn._num("tune", "gradient_cost", t["gradient_cost"])
            if c.gradient_cost < 1:
                raise scn.ScenarioError(
                    f"[tune] gradient_cost = {c.gradient_cost:g}: must be >= 1 (forward passes: "
                    "a gradient includes its loss's forward pass)"
                )
        if "params" in t:
            if not isinstance(t["params"], list) or not all(
                isinstance(p, str) for p in t["params"]
            ):
                raise scn.ScenarioError(
                    f"[tune] params = {io.toml_value(t['params'])}: must be a list of names"
                )
            if not t["params"]:
                raise scn.ScenarioError(
                    "[tune] params = []: names nothing to tune (omit it to tune every tunable leaf)"
                )
            c.params = list(t["params"])
        if "loss" in t:
            if not isinstance(t["loss"], str):
                raise scn.ScenarioError(
                    f"[tune] loss = {io.toml_value(t['loss'])}: must be a metric name"
                )
            c.loss = t["loss"]
        for k in ("weights", "bounds"):
            if k in t:
                if not isinstance(t[k], dict):
                    raise scn.ScenarioError(f"[tune] {k} = {io.toml_value(t[k])}: must be a table")
                setattr(c, k, dict(t[k]))
        if "baseline" in t:
            if t["baseline"] not in ("cma", "nelder-mead", "none"):
                raise scn.ScenarioError(
                    f"[tune] baseline = {t['baseline']!r}: use 'cma', 'nelder-mead' or 'none'"
                )
            c.baseline = None if t["baseline"] == "none" else t["baseline"]
        for k, allowed in (
            ("schedule", ("cosine", "constant")),
            ("gradient", ("auto", "forward", "reverse")),
            ("optimizer", ("adam", "bfgs")),
            ("select", ("last", "validation")),
        ):
            if k in t:
                if t[k] not in allowed:
                    raise scn.ScenarioError(f"[tune] {k} = {t[k]!r}: use one of {list(allowed)}")
                setattr(c, k, t[k])
        if c.optimizer == "bfgs" and c.truncate_s > 0:
            # the line search compares losses: it needs their own gradient, not a truncated one
            raise scn.ScenarioError(
                f"[tune] optimizer = 'bfgs' needs the loss's own gradient, and truncate_s = "
                f"{c.truncate_s:g} cuts it: set truncate_s = 0 or use optimizer = 'adam'"
            )
        # an empty list is none, as if the key were omitted: how a config that extends another
        # drops the other's list (as baseline = "none" drops its baseline)
        for k in ("plant_margins", "sea_states", "plants", "delays"):
            if t.get(k) == []:
                t = {key: v for key, v in t.items() if key != k}
        if "plant_margins" in t:
            names = t["plant_margins"]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise scn.ScenarioError(
                    f"[tune] plant_margins = {io.toml_value(names)}: must be a list of plant "
                    "parameter names, e.g. ['winch_gain', 'equivalent_mass']"
                )
            for n in names:
                if n == scn.DELAY:  # every reading's delay scaled, the design kept
                    if not any(scn.delays(sc).values()):
                        raise scn.ScenarioError(
                            f"[tune] plant_margins: '{scn.DELAY}': no channel is delayed"
                        )
                    continue
                scn.check_plant_name("[tune] plant_margins", n)
            c.plant_margins = list(dict.fromkeys(names))
        # their tables are checked by scn.sea_mixture and scn.plant_mixture
        c.sea_states = t.get("sea_states")
        c.plants = t.get("plants")
        c.delays = t.get("delays")  # checked by scn.delay_mixture
        c.plant_spread = scn.plant_spread(t.get("plant_spread", {}), "[tune] plant_spread")
        mixes = [
            (len(v), k)
            for k in ("sea_states", "plants", "delays")
            if isinstance(v := t.get(k), list) and v
        ]
        cycle = math.prod(n for n, _ in mixes)
        for k in ("n_members", "heldout_members", "validation_members"):
            v = getattr(c, k)
            if mixes and v % cycle:
                # every state and plant gets the same share of each ensemble, or the mix tilts
                what = " × ".join(f"{n} {name}" for n, name in mixes)
                raise scn.ScenarioError(
                    f"[tune] {k} = {v}: must be a multiple of {cycle} (the {what})"
                )
        if not c.eval_every:
            c.eval_every = max(1, c.steps // 10)
        if c.select == "validation":
            c.validation_members = c.validation_members or c.heldout_members
            if c.validation_seed is None:
                c.validation_seed = c.heldout_seed + 1
            if c.validation_seed == c.heldout_seed:
                # selecting on the held-out set would make its figure an optimistic one
                raise scn.ScenarioError(
                    f"[tune] validation_seed = {c.validation_seed}: must differ from "
                    "heldout_seed (the held-out set judges the selected parameters)"
                )
        else:
            for k in ("validation_members", "validation_seed", "patience"):
                if k in t:
                    raise scn.ScenarioError(
                        f"[tune] {k}: read only with select = 'validation' (select = 'last')"
                    )
        return c


def _optimizer(c: TuneConfig):
    if c.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            0.1 * c.learning_rate,
            c.learning_rate,
            max(1, c.steps // 20),
            c.steps,
            c.learning_rate * 0.05,
        )
    else:
        lr = optax.constant_schedule(c.learning_rate)
    return optax.chain(optax.zero_nans(), optax.clip_by_global_norm(c.clip), optax.adam(lr)), lr


def _exploded(gnorm: float, loss: float, hist, explode: float) -> bool:
    """Whether an Adam step's gradient is not to be taken: not finite, or (``explode`` > 0)
    over ``explode`` times the median norm of the last 20 steps' taken gradients, at least 5
    of them (the history's rows: step, loss, grad_norm, lr, rollouts, stepped_back)."""
    if not (np.isfinite(gnorm) and np.isfinite(loss)):
        return True
    recent = [r[2] for r in hist[-20:] if not r[5]]
    return explode > 0 and len(recent) >= 5 and gnorm > explode * float(np.median(recent))


def _best_row(curve) -> int:
    """Index of the first row with the lowest loss of a [step, rollouts, loss] curve."""
    return int(np.argmin([r[2] for r in curve]))


def _start_state(
    c: TuneConfig, fwd, vg, theta0, heldout_losses, validation_losses, opt, mode, digest, k0
):
    """(a fresh run's checkpoint state, step 0's gradient): the held-out (and validation)
    losses at θ0, fail_loss, and the gradient's cost timed against the forward pass on the
    first training ensemble ``k0``."""
    m0 = np.asarray(heldout_losses(theta0, jnp.nan))
    fail_loss = c.fail_loss or (10 * float(np.nanmax(m0)) if np.any(np.isfinite(m0)) else 1.0)
    heldout0 = report.heldout_mean(m0, fail_loss)
    # measured cost of a gradient in forward passes (same ensemble, compiled, warm): the
    # fastest of COST_REPEATS interleaved calls of each, as one call carries the shared
    # machine's noise (single calls gave 4.0-5.7 forward passes for the same gradient)
    jax.block_until_ready(fwd(theta0, k0, fail_loss))
    first = jax.block_until_ready(vg(theta0, k0, fail_loss))  # also step 0's gradient
    best = fastest_in_turn(
        {
            "forward": lambda: jax.block_until_ready(fwd(theta0, k0, fail_loss)),
            "gradient": lambda: jax.block_until_ready(vg(theta0, k0, fail_loss)),
        },
        COST_REPEATS,
    )
    t_f, t_g = best["forward"], best["gradient"]
    opt_state = opt.init(theta0)
    state = {
        "step": np.asarray(0),
        "theta": np.asarray(theta0),
        "opt": np.asarray(jax.flatten_util.ravel_pytree(opt_state)[0]),
        "hist": np.zeros((0, 6)),  # step, loss, grad_norm, lr, rollouts, stepped_back
        "heldout": np.asarray([[0, 0.0, heldout0]]),  # step, rollouts, loss
        # the same rows on the validation ensemble (select = "validation"), the start's
        # evaluation charged to the first step
        "validation": np.asarray(
            [[0, 0.0, float(jnp.mean(validation_losses(theta0, fail_loss)))]]
            if validation_losses is not None
            else np.zeros((0, 3))
        ),
        "thetas": np.asarray(theta0)[None],
        "wall": np.asarray(0.0),
        "fail_loss": np.asarray(fail_loss),
        "cost_ratio": np.asarray(t_g / t_f),  # timed; the count may be gradient_cost
        "mode": np.asarray(mode),
        "forward_s": np.asarray(t_f),
        "initial_failed": np.asarray(np.mean(~np.isfinite(m0))),
        "heldout0_members": m0,  # per member (NaN: failed), for the figures by sea state
        "digest": np.asarray(digest),
        "anchor": np.asarray(theta0),
        "scale": np.asarray(1.0),
        "stopped": np.asarray(0),  # the step after which patience stopped the run
    }
    if c.optimizer == "bfgs":
        (loss0, _), g0 = first
        state.update(
            {f"bfgs_{k}": v for k, v in bfgs.init(int(theta0.size)).items()},
            bfgs_f=np.asarray(float(loss0)),
            bfgs_g=np.asarray(g0),
            converged=np.asarray(0),
        )
    return state, first


class _Fixed(NamedTuple):
    """What a run's steps share and do not change: the config, the objective and its jitted
    functions, the start, the optimiser and the gradient's count."""

    c: TuneConfig
    obj: Objective
    fwd: Any
    vg: Any
    heldout_losses: Any
    validation_losses: Any  # None unless select = "validation"
    theta0: jax.Array
    opt: Any
    train_key: jax.Array
    fail_loss: float
    ratio: float  # what each gradient counts as, in forward passes
    lr_fn: Any  # Adam's schedule
    plant_margins: Any = None  # θ -> (plant margins, warnings) (report.plant_margins)


@dataclass
class _Loop:
    """What a run's steps change, as a checkpoint saves it (:meth:`saved`)."""

    theta: jax.Array
    opt_state: Any
    hist: list  # step, loss, grad_norm, lr, rollouts, stepped_back
    heldout: list  # step, rollouts, loss
    validation: list  # the same rows on the validation ensemble
    thetas: list
    anchor: jax.Array  # Adam: the last θ whose gradient was sane, and the step scale
    scale: float
    rollouts: float
    bf: dict  # BFGS: its state, and the loss and gradient at θ ({} and unused for Adam)
    bf_f: float
    bf_g: np.ndarray

    @classmethod
    def from_state(cls, state: dict, f: _Fixed) -> _Loop:
        dtype = f.theta0.dtype
        _, unravel_opt = jax.flatten_util.ravel_pytree(f.opt.init(f.theta0))
        hist = [list(r) for r in state["hist"]]
        bfgs_run = f.c.optimizer == "bfgs"
        return cls(
            theta=jnp.asarray(state["theta"], dtype),
            opt_state=unravel_opt(jnp.asarray(state["opt"])),
            hist=hist,
            heldout=[list(r) for r in state["heldout"]],
            validation=[list(r) for r in state.get("validation", np.zeros((0, 3)))],
            thetas=list(state["thetas"]),
            anchor=jnp.asarray(state["anchor"], dtype),
            scale=float(state["scale"]),
            rollouts=hist[-1][4] if hist else 0.0,
            bf={k: state[f"bfgs_{k}"] for k in bfgs.init(0)} if bfgs_run else {},
            bf_f=float(state["bfgs_f"]) if bfgs_run else float("nan"),
            bf_g=np.asarray(state["bfgs_g"]) if bfgs_run else np.zeros(0),
        )

    def saved(self, step: int, wall: float) -> dict:
        """The checkpoint's entries after ``step`` steps and ``wall`` seconds of tuning."""
        out = {
            "step": np.asarray(step),
            "theta": np.asarray(self.theta),
            "opt": np.asarray(jax.flatten_util.ravel_pytree(self.opt_state)[0]),
            "hist": np.asarray(self.hist),
            "heldout": np.asarray(self.heldout),
            "validation": np.asarray(self.validation).reshape(-1, 3),
            "thetas": np.asarray(self.thetas),
            "wall": np.asarray(wall),
            "anchor": np.asarray(self.anchor),
            "scale": np.asarray(self.scale),
        }
        if self.bf:
            out.update({f"bfgs_{k}": v for k, v in self.bf.items()})
            out.update(bfgs_f=np.asarray(self.bf_f), bfgs_g=self.bf_g)
        return out


def _checkpoint(ck_path: Path, resume: bool, digest: str, theta0, say) -> dict | None:
    """A resumed run's checkpoint state (None: a fresh run); refuses to clobber or to mix
    configurations, or tuning coordinates (the start ``theta0`` in θ)."""
    out = ck_path.parent
    if not ck_path.exists():
        if resume:
            say(f"[tune] --resume: no checkpoint in {out}; starting from step 0")
        return None
    if not resume:
        if (out / "result.json").exists():  # written once the run has ended
            raise scn.ScenarioError(
                f"--out {out}: holds a finished run (result.json and its checkpoint); --resume "
                "writes its outputs again from the checkpoint, or choose another --out"
            )
        raise scn.ScenarioError(
            f"--out {out}: holds the checkpoint of an unfinished run; pass --resume to continue "
            "it or choose another --out"
        )
    ck = dict(np.load(ck_path, allow_pickle=False))
    if str(ck["digest"]) != digest:
        raise scn.ScenarioError(
            f"--resume: {ck_path} was written for a different CONFIG (or --set, or a file it "
            "names: a wave record, a gain set's file, a law's module); use another --out"
        )
    if not np.array_equal(ck["thetas"][0], np.asarray(theta0)):
        # the same CONFIG, another start in θ: the tuner's coordinates (e.g. the FIR taps'
        # whitened basis) are not those the checkpoint's θ and optimiser state are in
        raise scn.ScenarioError(
            f"--resume: {ck_path} starts from another θ than CONFIG does now (the tuning "
            "coordinates changed, e.g. the FIR taps' whitened basis); use another --out"
        )
    say(f"[tune] resuming from step {int(ck['step'])} ({ck_path})")
    return ck


def _adam_step(f: _Fixed, loop: _Loop, step: int, first, update) -> float:
    """One Adam step on step ``step``'s fresh training ensemble (step 0: the gradient timed at
    the start, ``first``), or a step back where the gradient exploded; returns its loss."""
    c = f.c
    key = jax.random.fold_in(f.train_key, step)
    (loss, _), g = first if step == 0 and first is not None else f.vg(loop.theta, key, f.fail_loss)
    gnorm = float(optax.tree.norm(g))
    bad = _exploded(gnorm, float(loss), loop.hist, c.explode)
    if bad:
        # The sensitivities blew up: θ crossed a stability edge of the closed loop (the
        # gradient there is dominated by e^{σt} growth and says little). Step back halfway
        # to the last θ whose gradient was sane, and shrink the steps.
        loop.theta = loop.anchor + 0.5 * (loop.theta - loop.anchor)
        loop.scale *= 0.5
    else:
        loop.anchor = loop.theta
        loop.theta, loop.opt_state = update(loop.theta, loop.opt_state, g, loop.scale)
        loop.scale = min(1.0, loop.scale * 1.1)
    loop.rollouts += c.n_members * f.ratio
    loop.hist.append([step, float(loss), gnorm, float(f.lr_fn(step)), loop.rollouts, float(bad)])
    return float(loss)


def _bfgs_step(f: _Fixed, loop: _Loop, step: int, state: dict) -> float:
    """One BFGS step on the fixed training ensemble, step 0's (whose first evaluation is the
    start's); marks ``state["converged"]`` when the line search finds no decrease; returns the
    loss at the step's start."""
    c = f.c
    k_fixed = jax.random.fold_in(f.train_key, 0)

    def evaluate(th):
        (v, _), gr = f.vg(jnp.asarray(th, f.theta0.dtype), k_fixed, f.fail_loss)
        return float(v), np.asarray(gr)

    loss, gnorm = loop.bf_f, float(np.linalg.norm(loop.bf_g))
    th, loop.bf, loop.bf_f, loop.bf_g, a, evals, moved = bfgs.step(
        evaluate, loop.bf, np.asarray(loop.theta), loop.bf_f, loop.bf_g, c.max_step
    )
    if moved:
        loop.theta = jnp.asarray(th, f.theta0.dtype)
    else:  # no decrease along the direction: converged to rounding (or a kink)
        state["converged"] = np.asarray(step + 1)
    loop.rollouts += c.n_members * f.ratio * (evals + (step == 0))
    loop.hist.append([step, loss, gnorm, a, loop.rollouts, float(evals - moved)])
    return loss


def _evaluate(f: _Fixed, loop: _Loop, step: int, last: bool, state: dict, say) -> bool:
    """The held-out (and validation) evaluation after step ``step`` where one is due, and the
    early stop of ``patience``; returns whether this step is the run's last."""
    c = f.c
    validating = f.validation_losses is not None
    evaluated = (step + 1) % c.eval_every == 0 or last
    if validating and (evaluated or step == 0):
        # the selection's evaluations are part of the method: charged (a forward pass per
        # member; the start's with the first step), in the step's own row too, so that a
        # resumed run counts from there
        loop.rollouts += c.validation_members * (int(evaluated) + int(step == 0))
        loop.hist[-1][4] = loop.rollouts
    if not evaluated:
        return last
    h = float(jnp.mean(f.heldout_losses(loop.theta, f.fail_loss)))
    loop.heldout.append([step + 1, loop.rollouts, h])
    if validating:
        v = float(jnp.mean(f.validation_losses(loop.theta, f.fail_loss)))
        loop.validation.append([step + 1, loop.rollouts, v])
        since = len(loop.validation) - 1 - _best_row(loop.validation)
        if c.patience and since >= c.patience and not last:
            # early stopping: this step is the run's last, evaluated and checkpointed
            state["stopped"] = np.asarray(step + 1)
            say(
                f"[tune] stopped after step {step + 1}: {since} evaluations without a "
                f"lower validation loss (patience = {c.patience})"
            )
            return True
    return last


def tune(
    sc: scn.Scenario, out: Path, resume: bool = False, progress=True, _stop_after=None
) -> dict:
    """Run the tuner (and the baseline) and write DIR's files; returns result.json's dict.

    ``_stop_after`` (tests): raise KeyboardInterrupt after that many steps of this call, as a
    kill would, after the step's checkpoint.
    """
    out = Path(out)
    c = TuneConfig.from_scenario(sc)
    try:
        obj, jitted = _objective(sc, c)
        theta0 = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params), sc.dtype)
    except ValueError as e:
        raise scn.ScenarioError(str(e)) from None
    ck_path = out / "checkpoint.npz"
    digest = scn.digest(sc)
    say = print if progress else (lambda *a, **k: None)
    resumed = _checkpoint(ck_path, resume, digest, theta0, say)

    fwd = obj.jit(obj)  # jax.jit caches on the function: the same objective, no retrace
    # "auto": a rule of the parameter count (Objective.gradient_mode), so that a run is
    # repeatable; the mode used is timed at the start for the rollout count
    mode = obj.gradient_mode(c.gradient)
    vg = _memo(jitted, ("gradient", mode), lambda: obj.jit(obj.value_and_grad(mode)))
    heldout_losses = _ensemble_losses(obj, c.heldout_seed, c.heldout_members, jitted)
    validation_losses = None
    if c.select == "validation":
        assert c.validation_seed is not None
        validation_losses = _ensemble_losses(obj, c.validation_seed, c.validation_members, jitted)
    train_key = jax.random.key(c.seed)
    opt, lr_fn = _optimizer(c)

    state, first = resumed, None
    if state is None:
        state, first = _start_state(
            c,
            fwd,
            vg,
            theta0,
            heldout_losses,
            validation_losses,
            opt,
            mode,
            digest,
            jax.random.fold_in(train_key, 0),
        )
    if str(state["mode"]) != mode:
        raise scn.ScenarioError(
            f"--resume: the checkpoint used gradient = {str(state['mode'])!r}, [tune] gradient = "
            f"{c.gradient!r} means {mode!r} here"
        )
    timed = float(state["cost_ratio"])
    f = _Fixed(
        c,
        obj,
        fwd,
        vg,
        heldout_losses,
        validation_losses,
        theta0,
        opt,
        train_key,
        float(state["fail_loss"]),
        c.gradient_cost or timed,
        lr_fn,
        _plant_probe(obj, jitted, c, float(state["fail_loss"])),
    )
    loop = _Loop.from_state(state, f)
    wall0 = float(state["wall"])
    start = int(state["step"])
    say(
        f"[tune] {obj.built.controller.name}: tuning {', '.join(obj.param_map.names)} "
        f"on '{c.loss}'; gradient ({mode} mode) = {f.ratio:.2f} forward passes"
        f"{f' ([tune] gradient_cost; timed {timed:.2f})' if c.gradient_cost else ''}; "
        f"held-out loss at start {loop.heldout[0][2]:.5g}"
    )
    for note in run_notes(sc, c, obj):
        say(f"[tune] note: {note}")

    @jax.jit
    def update(theta, opt_state, g, scale):
        upd, opt_state = opt.update(g, opt_state, theta)
        return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, upd)), opt_state

    t_run = time.perf_counter()
    bar = Progress(c.steps, "tune", start) if progress else None
    done_here = 0
    for step in range(start, c.steps):
        if int(state.get("stopped", 0)):  # stopped early (patience), in the checkpoint resumed
            break
        if c.optimizer == "bfgs":
            if int(state["converged"]):
                break
            loss = _bfgs_step(f, loop, step, state)
        else:
            loss = _adam_step(f, loop, step, first, update)
        loop.thetas.append(np.asarray(loop.theta))
        # a converged BFGS run ends here: its last step is evaluated and checkpointed
        last = step + 1 == c.steps or bool(c.optimizer == "bfgs" and int(state["converged"]))
        last = _evaluate(f, loop, step, last, state, say)
        if bar:
            val = f" validation {loop.validation[-1][2]:.5g}" if loop.validation else ""
            bar.update(step + 1, f"loss {loss:.5g} held-out {loop.heldout[-1][2]:.5g}{val}")
        done_here += 1
        stop_here = bool(_stop_after and done_here >= _stop_after)
        if (step + 1) % c.checkpoint_every == 0 or last or stop_here:
            state.update(loop.saved(step + 1, wall0 + time.perf_counter() - t_run))
            io.write_npz(ck_path, **state)
        if stop_here and not last:
            raise KeyboardInterrupt
    wall_grad = wall0 + time.perf_counter() - t_run
    result, params_init, params_final = _result(sc, f, loop, state, mode, timed, wall_grad)
    if c.baseline:
        baseline_warnings: list[str] = []

        def about_baseline(th, final: float) -> dict:
            """The baseline's final θ: its held-out figures by sea state and by plant, its
            margins and its plant margins."""
            extra: dict = {}
            if c.sea_states or c.plants or c.delays:
                extra.update(_by_mixes(f, final=f.heldout_losses(th, jnp.nan)))
            extra["margins"], warned = report.margins(obj, f.heldout_losses, th, final, f.fail_loss)
            if f.plant_margins:
                extra["plant_margins"], more = f.plant_margins(th)
                warned = warned + more
            baseline_warnings.extend(f"{report.BASELINE_TOML}: {w}" for w in warned)
            return extra

        result["baseline"] = baselines.run(
            c,
            obj,
            theta0,
            f.fail_loss,
            loop.rollouts,
            loop.heldout,
            result["heldout_final_loss"],
            heldout_losses,
            out,
            say,
            progress,
            about_baseline,
        )
        result["baseline"]["toml"] = report.BASELINE_TOML
        result["warnings"] += (
            report.short_budget_warning(c, result)
            + report.baseline_lower_warning(result)
            + baseline_warnings
        )
    result["meta"] = io.meta(sc.raw, scenario=sc.name, config_digest=digest)
    report.write_outputs(
        out, sc, c, obj, result, loop.hist, loop.heldout, params_init, params_final
    )
    return result


def run_notes(sc: scn.Scenario, c: TuneConfig, obj: Objective) -> list[str]:
    """result.json's ``notes``, printed at the start: :func:`deterministic_note` and
    :func:`truncation_note` where they apply."""
    notes = (deterministic_note(sc, c, obj.mix), truncation_note(sc, c, obj.truncate_every_s))
    return [n for n in notes if n is not None]


def deterministic_note(sc: scn.Scenario, c: TuneConfig, mix: int = 1) -> str | None:
    """What the ensembles are when nothing in the objective is random
    (:func:`ahc_jax.scenario.nothing_drawn`, and no ``[tune] plant_spread``): every member of a
    (plant, delay) of the mixes is the same run, so the training members repeat it and the
    held-out set is it again. None when a member draws anything (``mix``: the mixes' cycle,
    :attr:`Objective.mix`)."""
    why = scn.nothing_drawn(sc)
    if why is None or c.plant_spread:
        return None
    which = "run" if mix == 1 else f"{mix} runs (one per plant and delay of the mixes)"
    n = max(c.n_members, c.heldout_members)
    cheaper = (
        f"; n_members = heldout_members = {mix} give the same losses for less" if n > mix else ""
    )
    return (
        f"{why} or [tune] plant_spread: nothing is drawn, so every ensemble is the same {which} "
        f"and the held-out loss is the training loss, not a figure on unseen seas{cheaper}"
    )


def truncation_note(sc: scn.Scenario, c: TuneConfig, every_s: float) -> str | None:
    """What ``[tune] truncate_s`` became where whole blocks make it another length (``every_s``,
    :attr:`Objective.truncate_every_s`), or where it cuts nothing within the run; None else."""
    if c.truncate_s <= 0:
        return None
    if every_s >= sc.t_final:
        return (
            f"[tune] truncate_s = {c.truncate_s:g}: the gradient is cut every {every_s:g} s, "
            f"not within the run (t_final = {sc.t_final:g}): it is the whole loss's"
        )
    if abs(every_s - c.truncate_s) > 1e-9 * c.truncate_s:
        return (
            f"[tune] truncate_s = {c.truncate_s:g}: the gradient is cut every {every_s:g} s "
            "(rounded to whole steps and delay-line blocks)"
        )
    return None


def _breaking_seas(sc, c: TuneConfig) -> list[str]:
    """A warning for each sea state of ``[tune] sea_states`` steeper than DNV-RP-C205's limit
    (the scenario's own sea gets its note with the tuned run's, from simulate_cmd.notes)."""
    out = []
    for i, st in enumerate(c.sea_states or ()):
        note = simc.sea_note(sc.with_overrides(wave=st))
        if note is not None:
            out.append(f"[tune] sea_states[{i}]: {note}")
    return out


def _result(sc, f: _Fixed, loop: _Loop, state: dict, mode: str, timed: float, wall: float):
    """result.json's dict (less the baseline and meta) for the parameters handed over: the last
    step's, or those of the evaluated step with the lowest validation loss (the first such; the
    held-out curve has a row at the same step); with the start's and those parameters."""
    c, obj = f.c, f.obj
    validating = f.validation_losses is not None
    hist, heldout, validation = loop.hist, loop.heldout, loop.validation
    # the last step's training ensemble (BFGS: its one fixed ensemble)
    final_key = jax.random.fold_in(
        f.train_key, 0 if c.optimizer == "bfgs" else max(len(hist) - 1, 0)
    )
    theta = loop.theta
    selected = {}
    if validating:
        iv = _best_row(validation)
        sel = int(validation[iv][0])
        theta = jnp.asarray(loop.thetas[sel], sc.dtype)
        selected = {
            "step": sel,
            "validation_loss": validation[iv][2],
            "rollouts": validation[iv][1],
        }
    heldout_out = (
        next(r[2] for r in heldout if r[0] == selected["step"]) if selected else heldout[-1][2]
    )
    final_loss = float(f.fwd(theta, final_key, f.fail_loss)[0])
    params_final = obj.param_map.to_params(theta, obj.built.ctrl_params)
    params_init = obj.param_map.to_params(f.theta0, obj.built.ctrl_params)
    package = package_default_heldout(obj, f.heldout_losses, f.fail_loss, c)
    final_members = f.heldout_losses(theta, jnp.nan)
    best, warnings = report.heldout_report(
        obj,
        heldout,
        loop.thetas,
        final_members,
        heldout_out,
        selected.get("step"),
        validation if validating else None,
    )
    margins, margin_warnings = report.margins(
        obj, f.heldout_losses, theta, heldout_out, f.fail_loss
    )
    if f.plant_margins:
        plant_margins, more = f.plant_margins(theta)
        margin_warnings += more
    result = {
        "initial_loss": hist[0][1] if hist else float("nan"),
        "final_loss": final_loss,
        "heldout_initial_loss": heldout[0][2],
        # the held-out loss of the parameters handed over (tuned.toml's), and of the last step's
        "heldout_final_loss": heldout_out,
        "heldout_last_loss": heldout[-1][2],
        "params": obj.param_map.describe(params_final),
        "initial_params": obj.param_map.describe(params_init),
        "steps": c.steps,
        "steps_done": len(hist),
        "rollouts": loop.rollouts,
        "wall_s": wall,
        "controller": obj.built.controller.name,
        "loss": c.loss,
        "weights": c.weights,
        "loss_terms": dict(obj.loss.terms),
        "gradient_mode": c.gradient,
        "gradient_mode_used": mode,
        # the mode used, timed at the start, in forward passes (the other: None, not timed)
        "gradient_mode_costs": {m: (timed if m == mode else None) for m in ("forward", "reverse")},
        # what the rollouts count: [tune] gradient_cost ("config") or the timed cost ("timed")
        "gradient_cost_in_forward_passes": f.ratio,
        "gradient_cost_from": "config" if c.gradient_cost else "timed",
        "forward_s": float(state["forward_s"]),
        "fail_loss": f.fail_loss,
        "initial_heldout_failed_fraction": float(state["initial_failed"]),
        "heldout_package_default_loss": package,
        "optimizer": c.optimizer,
        "training_ensemble": "fixed" if c.optimizer == "bfgs" else "fresh each step",
        # adam: steps stepped back (exploding gradients); bfgs: rejected line-search trials
        "stepped_back": int(sum(r[5] for r in hist)),
        "converged_at_step": (int(state["converged"]) or None if c.optimizer == "bfgs" else None),
        "heldout_curve": heldout,
        "select": c.select,
        "seeds": {"train": c.seed, "heldout": c.heldout_seed},
        **best,
        "margins": margins,
        **({"plant_margins": plant_margins} if f.plant_margins else {}),
        "warnings": warnings + margin_warnings + _breaking_seas(sc, c),
        "truncate_every_s": obj.truncate_every_s,
        "notes": run_notes(sc, c, obj),
    }
    for mix in report.MIXES:
        if getattr(c, mix):
            result[mix] = getattr(c, mix)
    if c.plant_spread:
        result["plant_spread"] = dict(c.plant_spread)
    result.update(_by_mixes(f, initial=state["heldout0_members"], final=final_members))
    if validating:
        result["selected"] = selected
        result["validation_members"] = c.validation_members
        result["validation_curve"] = validation
        result["patience"] = c.patience or None
        result["stopped_early_at_step"] = int(state.get("stopped", 0)) or None
        result["seeds"]["validation"] = c.validation_seed
    return result, params_init, params_final


#: the objectives of this process's recent runs and their jitted functions, by what builds
#: them (:func:`_objective`): a run of the same problem again in one process (from Python: a
#: resume, more steps, another optimiser, selection or baseline) reuses the traced and
#: compiled functions. Measured, PD, 2 members × 4 s: a second run 8.2 s, 4.3 s of it
#: compiling five functions again
_RECENT: OrderedDict[str, tuple[Objective, dict]] = OrderedDict()
RECENT_KEPT = 4


def _by_mixes(f: _Fixed, **member_losses) -> dict:
    """result.json's ``heldout_by_sea_state``, ``heldout_by_plant`` and
    ``heldout_by_true_delay`` (those of the mixes set): the held-out losses per member (by
    name, e.g. initial=, final=) averaged over each table of ``[tune] sea_states``,
    ``plants`` and ``delays``."""
    c = f.c
    tables_of = (c.sea_states or [], c.plants or [], c.delays or [])
    which = f.obj.mix_index(c.heldout_members)
    out = {}
    for (mix, label), tables, w in zip(report.MIXES.items(), tables_of, which, strict=True):
        if tables:
            out[f"heldout_by_{label}"] = report.by_mix(mix, tables, w, member_losses, f.fail_loss)
    return out


def _objective(sc: scn.Scenario, c: TuneConfig) -> tuple[Objective, dict]:
    """(the run's objective, a memo of its jitted functions): a recent run's when the
    scenario apart from its [tune] section, and what [tune] passes to make_objective, are the
    same (the devices too)."""
    rest = scn.Scenario(sc.name, {k: v for k, v in sc.raw.items() if k != "tune"}, sc.base_dir)
    key = repr(
        (scn.digest(rest), str(sc.base_dir), c.params, c.loss, c.weights, c.n_members)
        + (c.bounds, c.truncate_s, jax.devices(), c.sea_states, c.plants, c.plant_spread)
        + (c.delays,)
    )
    if key not in _RECENT:
        loss = LossSpec.make(c.loss, c.weights)
        obj = make_objective(
            sc,
            c.params,
            loss,
            c.n_members,
            c.bounds,
            c.truncate_s,
            jax.devices(),
            c.sea_states,
            c.plants,
            c.plant_spread,
            c.delays,
        )
        _RECENT[key] = (obj, {})
        while len(_RECENT) > RECENT_KEPT:
            _RECENT.popitem(last=False)
    _RECENT.move_to_end(key)
    return _RECENT[key]


def _plant_probe(obj, jitted: dict, c: TuneConfig, fail_loss: float):
    """θ -> (plant margins, warnings) of ``[tune] plant_margins`` on the held-out members
    (report.plant_margins, compiled once per objective and setting), or None when unset."""
    if not c.plant_margins:
        return None
    names = tuple(c.plant_margins)
    key = ("plant_margins", names, c.heldout_seed, c.heldout_members, fail_loss)
    make = lambda: report.plant_margins(obj, names, c.heldout_seed, c.heldout_members, fail_loss)  # noqa: E731
    return _memo(jitted, key, make)


def _memo(jitted: dict, key, make):
    """jitted[key], made by make() the first time."""
    if key not in jitted:
        jitted[key] = make()
    return jitted[key]


def _ensemble_losses(obj, seed: int, n: int, jitted: dict | None = None):
    """(θ, fail_loss) -> per-member losses on the n-member ensemble of ``seed``: one jitted
    function per ensemble (the held-out one serves the tuner's curve, the package defaults'
    figure and the baseline's; the validation one the selection), kept in ``jitted``."""
    key = jax.random.key(seed)
    make = lambda: obj.jit(lambda th, fl: obj.per_member(th, key, fl, n)[0])  # noqa: E731
    return make() if jitted is None else _memo(jitted, ("ensemble", seed, n), make)


def package_default_heldout(obj, heldout_losses, fail_loss: float, c: TuneConfig) -> float:
    """Held-out loss of the controller's shipped defaults for the tuned leaves, the others as
    the scenario sets them (for "how much did tuning move the defaults"): through θ when the
    tuned transforms express them, else (a default on a transform's bound, as smc+ngpc's
    blend 0 or a zero gain) by a rollout of the parameters themselves on the same members."""
    b = obj.built
    shipped = b.controller.default_params(b.controller_model, obj.sc.dt)
    cp = b.ctrl_params._replace(**{n: getattr(shipped, n) for n in obj.param_map.names})
    try:
        th = obj.param_map.to_theta(cp)
    except ValueError:
        waves, keys = obj.members(jax.random.key(c.heldout_seed), c.heldout_members)
        losses = jax.jit(lambda p: obj.losses_of(p, fail_loss, waves, keys)[0])(cp)
        return float(jnp.mean(losses))
    return float(jnp.mean(heldout_losses(jnp.asarray(th, obj.sc.dtype), fail_loss)))


def main(args) -> int:
    sc = scn.load(args.config, args.set)
    res = tune(sc, Path(args.out), resume=args.resume)
    chosen = f" (step {res['selected']['step']}, best on validation)" if "selected" in res else ""
    msg = (
        f"[tune] held-out loss {res['heldout_initial_loss']:.5g} -> {res['heldout_final_loss']:.5g}"
        f"{chosen} in {res['steps_done']} steps ({res['wall_s']:.0f} s); params {res['params']}"
    )
    print(msg)
    bl = res.get("baseline", {})
    who = report.METHOD_LABELS[bl["method"]] if bl else ""
    if bl:
        print(f"[tune] {report.baseline_summary(bl)}")
    for label in report.MIXES.values():
        for row in res.get(f"heldout_by_{label}", ()):
            print(f"[tune] {report.mix_summary(row)}")
        for row in bl.get(f"heldout_by_{label}", ()):
            print(f"[tune] {report.mix_summary(row, who)}")
    for summary, key in (
        (report.margins_summary, "margins"),
        (report.plant_margins_summary, "plant_margins"),
    ):
        for line in summary(res.get(key, {})):
            print(f"[tune] {line}")
        for line in summary(bl.get(key, {}), who):
            print(f"[tune] {line}")
    for w in res["warnings"]:
        print(f"[tune] warning: {w}", file=sys.stderr)
    for note in res["tuned_heldout_member0"]["notes"]:
        print(f"[tune] note (tuned parameters, held-out member 0): {note}")
    also = f", {report.BASELINE_TOML}" if "baseline" in res else ""
    print(
        f"[tune] wrote {args.out}/result.json, tuned.toml{also}, history.csv, loss.png, "
        "before_after.png"
    )
    return 0


__all__ = ["TuneConfig", "main", "tune", "tuned_scenario"]
