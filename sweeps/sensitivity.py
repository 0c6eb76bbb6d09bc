"""`ahc sensitivity SCENARIO --metric M [--params a,b,...] [--out DIR]`: the derivative of an
ensemble-mean metric with respect to every plant parameter and the sensor delay, by
forward-mode autodiff through the whole closed loop, and the elasticity d ln M / d ln p.

Each parameter is written p = p₀·s and the derivatives are taken in s at s = 1 (one JVP per
parameter, batched): dM/dp = (dM/ds)/p₀ and the elasticity is (dM/ds)/M. ``delay`` scales
every delayed channel's delay τ_g; the fractional part of τ_g/dt carries the derivative
(linear interpolation in the delay line), so at a whole number of steps it is the derivative
from above; a reading the controller holds back until it is as old as the delay it
compensates (a sensor fresher than that, :meth:`Controller.reading_delays`) stays at that age.
By default (``--model fixed``) the controller keeps its nominal model of the plant and its
assumed delay: the derivative is that of a real plant deviating from the design (robustness);
``--model follows`` lets the controller's model move with the plant.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax import delay as dl
from ahc_jax import metrics as mt
from ahc_jax import outputs as io
from ahc_jax import plant as pl
from ahc_jax import rollout as ro
from ahc_jax import scenario as scn
from ahc_jax.progress import Progress
from optimize.objective import COUNTS, SMOOTH, value_and_grad

from .engine import ensemble_inputs, member_keys, member_noise

DELAY = scn.DELAY


def _member_source(sc, n: int, seed: int):
    """members(idx=None) -> (waves, noise keys) of the members ``idx`` (an index array; None:
    all n) of the n-member ensemble of ``seed``, each the same member whatever else is drawn
    with it: on an irregular sea the sweep's members of ``seed``."""
    if sc.section("wave").get("type") in ("jonswap", "pm"):
        sea, grid, amp = scn.synthesis(sc)
        key_data = member_keys(seed, n)

        def members(idx=None):
            kd = key_data if idx is None else key_data[np.asarray(idx)]
            return ensemble_inputs(
                jax.vmap(jax.random.wrap_key_data)(jnp.asarray(kd)), sea, grid, amp
            )

        return members
    keys = jax.random.split(jax.random.key(seed), n)

    def same_wave(idx=None):
        ks = keys if idx is None else keys[np.asarray(idx)]
        return scn.make_wave(sc, n_members=ks.shape[0]), jax.vmap(member_noise)(ks)

    return same_wave


def make_function(sc: scn.Scenario, metric: str, params=None, n_members=8, seed=0, model="fixed"):
    """(f(s, waves, keys[, weight]) -> (mean metric, aux), names, nominal values, the build,
    members(idx=None) -> (waves, keys) of those members, all by default) with s the [n] scale
    factors; with
    ``weight`` [m] f gives Σ weight·metric instead of the mean (a chunk's share of the
    ensemble's mean; a padding member weighs 0). The ensemble is f's argument, not closed
    over: a jitted f would bake it into the program as constants, n_members·t_final of them
    (1.97 TB captured, and XLA aborted, at 10⁷ members of 100 s)."""
    key = SMOOTH.get(metric, metric)
    if key not in mt.ALL_KEYS:
        raise scn.ScenarioError(
            f"--metric {metric}: not a metric (use one of "
            f"{', '.join(k for k in mt.ALL_KEYS if k not in COUNTS)})"
        )
    if key in COUNTS:
        raise scn.ScenarioError(
            f"--metric {metric}: a count of samples, whose derivative is zero almost "
            f"everywhere; use {COUNTS[key]}, its differentiable stand-in"
        )
    if model not in ("fixed", "follows"):
        raise scn.ScenarioError(f"--model {model}: use 'fixed' or 'follows'")
    b = scn.build(sc, record=False, smooth_max=key.startswith("smooth"))
    dly = scn.delays(sc)
    delayed = [i for i, g in enumerate(dl.GROUPS) if dly[g] > 0]
    available = list(pl.PARAM_NAMES) + ([DELAY] if delayed else [])
    names = list(params) if params else available
    for n in names:
        if n not in available:
            why = " (no channel is delayed)" if n == DELAY else ""
            raise scn.ScenarioError(
                f"--params: '{n}' is not a plant parameter{why} (use {', '.join(available)})"
            )
    tau0 = np.asarray([dly[g] for g in dl.GROUPS])
    # a reading the controller holds to the age its design assumes (a fresher sensor) stays at
    # that age as the sensor's delay moves: it carries no derivative
    hold = scn.held_readings(sc, b.controller)
    held = np.asarray([g in hold for g in dl.GROUPS])
    tau_read = np.asarray([hold[g]["read_s"] if g in hold else dly[g] for g in dl.GROUPS])
    steps = np.asarray(b.spec.layout.steps)
    nominal = [float(getattr(b.plant, n)) if n != DELAY else float(max(tau0)) for n in names]
    dtype = b.plant.equivalent_mass.dtype
    mask = np.zeros(4)
    mask[delayed] = 1.0
    # f is only differentiated: in forward mode with a tangent per parameter (SimSpec.lanes),
    # or in reverse mode under [sim] adjoint = "float32" (JAX has no forward mode through it)
    lanes = 1 + len(names) if gradient_mode(b) == "forward" else 1
    spec = dataclasses.replace(b.spec, prefilter=True, lanes=lanes)

    def f(s, waves, keys, weight=None):
        def scaled(p):
            return p._replace(
                **{n: getattr(p, n) * s[i] for i, n in enumerate(names) if n != DELAY}
            )

        plant = scaled(b.plant)
        sens = b.sensors
        if DELAY in names:
            sd = s[names.index(DELAY)]
            tau = jnp.where(held, jnp.asarray(tau_read, dtype), jnp.asarray(tau0, dtype) * sd)
            frac = jnp.where(mask > 0, tau / sc.dt - steps, sens.frac)
            sens = sens._replace(frac=frac)
        # "fixed": the controller's model as the scenario sets it ([model], else [plant]);
        # "follows": that model scaled as the plant is
        ctrl_model = b.controller_model if model == "fixed" else scaled(b.controller_model)
        res = ro._ensemble(
            b.controller, spec, plant, b.ctrl_params, waves, sens, b.window, keys, ctrl_model
        )
        v, failed = res.metrics[key], (res.status != 0).astype(dtype)
        slack = res.metrics["slack_fraction"]
        if weight is None:
            share = jnp.mean
        else:
            # where, not a product: a padding member's NaN (a failed copy) must not reach the sum
            share = lambda x: jnp.sum(jnp.where(weight > 0, weight * x, 0.0))  # noqa: E731
        return share(v), {"failed": share(failed), "slack": share(slack), "per_member": v}

    return f, names, nominal, b, _member_source(sc, n_members, seed)


def gradient_mode(b) -> str:
    """Forward mode, but reverse under ``[sim] adjoint = "float32"`` (SimSpec.adjoint)."""
    return "forward" if b.spec.adjoint == "same" else "reverse"


def sensitivity(
    sc, metric, params=None, n_members=8, seed=0, model="fixed", chunk=1024, progress=False
) -> dict:
    """The derivatives over ``n_members`` members, run ``chunk`` at a time (one compilation:
    the last chunk is padded with weightless copies of the last member), so memory does not
    grow with the ensemble; each chunk's weighted sum adds to the mean and its derivative.
    Measured on 4096 members of 100 s (``--params winch_gain``): in one call 45.6 s and
    824 MB peak resident memory, in chunks of 1024 44.2 s and 575 MB, of 256 53.7 s and
    558 MB; the figures equal to 15 digits."""
    notes, asked = [], n_members
    why = scn.nothing_drawn(sc)
    if why is not None and n_members > 1:  # the mean of n copies of one run is that run's
        n_members = 1
        notes.append(
            f"{why}: nothing is drawn, so the {asked} members would be one run {asked} times; "
            "run once"
        )
    f, names, nominal, b, members = make_function(sc, metric, params, n_members, seed, model)
    dtype = b.plant.equivalent_mass.dtype
    s0 = jnp.ones(len(names), dtype)
    mode = gradient_mode(b)
    vg = jax.jit(value_and_grad(f, mode, max_forward=len(names)))
    chunk = min(chunk, n_members)
    bar = Progress(n_members, "sensitivity") if progress and chunk < n_members else None
    val, failed, slack, ds = 0.0, 0.0, 0.0, np.zeros(len(names))
    for lo in range(0, n_members, chunk):
        idx = np.arange(lo, lo + chunk)
        weight = jnp.asarray(np.where(idx < n_members, 1.0 / n_members, 0.0), dtype)
        waves, keys = members(np.minimum(idx, n_members - 1))  # the last chunk padded
        (v, aux), d = vg(s0, waves, keys, weight)
        val, failed, ds = val + float(v), failed + float(aux["failed"]), ds + np.asarray(d)
        slack += float(aux["slack"])
        if bar:
            bar.update(min(lo + chunk, n_members))
    out = {}
    for i, n in enumerate(names):
        out[n] = {
            "value": nominal[i],
            "derivative": float(ds[i] / nominal[i]) if nominal[i] != 0 else None,
            "elasticity": float(ds[i] / val) if val != 0 else None,
        }
    held = scn.held_readings(sc, b.controller)  # as in ahc simulate's metrics.json
    return {
        "metric": metric,
        "metric_value": val,
        "failed_fraction": failed,
        "slack_fraction": slack,
        "warnings": failure_warnings(failed, n_members) + slack_warnings(sc, slack),
        "n_members": n_members,
        **({"n_members_asked": asked, "notes": notes} if notes else {}),
        "chunk": chunk,
        "seed": seed,
        "controller_model": model,
        "gradient_mode": mode,
        "adjoint": b.spec.adjoint,
        "sensitivity": out,
    } | ({"held_readings": held} if held else {})


def failure_warnings(failed: float, n_members: int) -> list[str]:
    """The warning for an ensemble whose runs failed (diverged, non-finite) in the fraction
    ``failed`` of its members: their metric is of the run before it failed, so the figure and
    its derivatives describe no working loop. [] when none failed."""
    if not failed > 0:
        return []
    return [
        f"{100 * failed:.3g} % of the {n_members} members failed (diverged or non-finite: the "
        "closed loop is unstable with these settings, e.g. its gains under the delay); the "
        "metric and its derivatives are of their runs before the failure, not of a working "
        "loop (sensitivity.json: failed_fraction)"
    ]


def slack_warnings(sc, slack: float) -> list[str]:
    """The warning for an ensemble whose rope goes slack (tension <= 0) the fraction ``slack``
    of the time on average: the derivatives are then partly the rope model's, whose linear
    form pushes where a rope would go slack. [] when it never does."""
    if not slack > 0:
        return []
    linear = scn.rope_model(sc) == "linear"
    return [
        f"the rope goes slack (tension <= 0) {100 * slack:.3g} % of the time, members "
        "averaged (sensitivity.json: slack_fraction)"
        + (": the linear rope model lets it push, and the derivatives follow it" if linear else "")
    ]


def tornado(path, res) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = [
        (k, v["elasticity"]) for k, v in res["sensitivity"].items() if v["elasticity"] is not None
    ]
    items.sort(key=lambda kv: abs(kv[1]))
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(items) + 1.5))
    ax.barh(
        [k for k, _ in items],
        [v for _, v in items],
        color=["C3" if v > 0 else "C0" for _, v in items],
    )
    ax.axvline(0, color="k", lw=0.8)
    ax.set(
        xlabel=f"elasticity d ln({res['metric']}) / d ln(p)",
        title=f"{res['metric']} = {res['metric_value']:.4g} ({res['n_members']} members"
        + (f", {100 * res['failed_fraction']:.3g} % failed)" if res["failed_fraction"] else ")"),
    )
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def main(args) -> int:
    sc = scn.load(args.scenario, args.set)
    # an empty --params names no parameter (it is not the default, all of them)
    params = None if args.params is None else [p.strip() for p in args.params.split(",")]
    if params and (len(set(params)) != len(params) or "" in params):
        raise scn.ScenarioError(f"--params {args.params!r}: a name is empty or repeated")
    res = sensitivity(
        sc, args.metric, params, args.n_members, args.seed, args.model, args.chunk, progress=True
    )
    out = Path(args.out)
    io.write_json(out / "sensitivity.json", {**res, "meta": io.meta(sc.raw, scenario=sc.name)})
    tornado(out / "tornado.png", res)
    # an elasticity d ln M / d ln p is undefined where M = 0 (e.g. max_winch_speed with no law)
    top = [kv for kv in res["sensitivity"].items() if kv[1]["elasticity"] is not None]
    top = sorted(top, key=lambda kv: -abs(kv[1]["elasticity"]))[:5]
    print(
        f"[sensitivity] {args.metric} = {res['metric_value']:.5g}; "
        + (
            "largest elasticities: " + ", ".join(f"{k} {v['elasticity']:+.3g}" for k, v in top)
            if top
            else "elasticities undefined (the metric is 0), derivatives in sensitivity.json"
        )
    )
    for note in res.get("notes", ()):
        print(f"[sensitivity] note: {note}")
    for w in res["warnings"]:
        print(f"[sensitivity] warning: {w}")
    print(f"[sensitivity] wrote {out}/sensitivity.json, tornado.png")
    return 0


__all__ = ["failure_warnings", "main", "make_function", "sensitivity", "slack_warnings", "tornado"]
