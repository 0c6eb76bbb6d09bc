"""`ahc sensitivity SCENARIO --metric M [--params a,b,...] [--out DIR]`: the derivative of an
ensemble-mean metric with respect to every plant parameter and the sensor delay, by
forward-mode autodiff through the whole closed loop, and the elasticity d ln M / d ln p.

Each parameter is written p = p₀·s and the derivatives are taken in s at s = 1 (one JVP per
parameter, batched): dM/dp = (dM/ds)/p₀ and the elasticity is (dM/ds)/M. ``delay`` scales
every delayed channel's delay τ_g; the fractional part of τ_g/dt carries the derivative
(linear interpolation in the delay line), so at a whole number of steps it is the derivative
from above. By default (``--model fixed``) the controller keeps its nominal model of the plant
and its assumed delay: the derivative is that of a real plant deviating from the design
(robustness); ``--model follows`` lets the controller's model move with the plant.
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
from optimize.objective import SMOOTH, value_and_grad

from .engine import ensemble_inputs, member_keys, member_noise

DELAY = "delay"


def _members(sc, b, n, seed):
    """(waves, noise keys) of n members: on an irregular sea the sweep's members of ``seed``."""
    if sc.section("wave").get("type") in ("jonswap", "pm"):
        sea, grid, amp = scn.synthesis(sc)
        keys = jax.vmap(jax.random.wrap_key_data)(jnp.asarray(member_keys(seed, n)))
        return ensemble_inputs(keys, sea, grid, amp)
    keys = jax.random.split(jax.random.key(seed), n)
    return scn.make_wave(sc, n_members=n), jax.vmap(member_noise)(keys)


def make_function(sc: scn.Scenario, metric: str, params=None, n_members=8, seed=0, model="fixed"):
    """(f(s, waves, keys) -> (mean metric, aux), names, nominal values, the build, the
    ensemble's (waves, keys)) with s the [n] scale factors. The ensemble is f's argument, not
    closed over: a jitted f would bake it into the program as constants, n_members·t_final of
    them (1.97 TB captured, and XLA aborted, at 10⁷ members of 100 s)."""
    key = SMOOTH.get(metric, metric)
    if key not in mt.ALL_KEYS:
        raise scn.ScenarioError(
            f"--metric {metric}: not a metric (use one of {', '.join(mt.METRIC_KEYS)})"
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
    steps = np.asarray(b.spec.layout.steps)
    nominal = [float(getattr(b.plant, n)) if n != DELAY else float(max(tau0)) for n in names]
    waves, keys = _members(sc, b, n_members, seed)
    dtype = b.plant.equivalent_mass.dtype
    mask = np.zeros(4)
    mask[delayed] = 1.0
    # f is only differentiated: in forward mode with a tangent per parameter (SimSpec.lanes),
    # or in reverse mode under [sim] adjoint = "float32" (JAX has no forward mode through it)
    lanes = 1 + len(names) if gradient_mode(b) == "forward" else 1
    spec = dataclasses.replace(b.spec, prefilter=True, lanes=lanes)

    def f(s, waves, keys):
        def scaled(p):
            return p._replace(
                **{n: getattr(p, n) * s[i] for i, n in enumerate(names) if n != DELAY}
            )

        plant = scaled(b.plant)
        sens = b.sensors
        if DELAY in names:
            sd = s[names.index(DELAY)]
            frac = jnp.where(mask > 0, jnp.asarray(tau0 / sc.dt, dtype) * sd - steps, sens.frac)
            sens = sens._replace(frac=frac)
        # "fixed": the controller's model as the scenario sets it ([model], else [plant]);
        # "follows": that model scaled as the plant is
        ctrl_model = b.controller_model if model == "fixed" else scaled(b.controller_model)
        res = ro._ensemble(
            b.controller, spec, plant, b.ctrl_params, waves, sens, b.window, keys, ctrl_model
        )
        v = res.metrics[key]
        return jnp.mean(v), {"failed": jnp.mean((res.status != 0).astype(dtype)), "per_member": v}

    return f, names, nominal, b, (waves, keys)


def gradient_mode(b) -> str:
    """Forward mode, but reverse under ``[sim] adjoint = "float32"`` (SimSpec.adjoint)."""
    return "forward" if b.spec.adjoint == "same" else "reverse"


def sensitivity(sc, metric, params=None, n_members=8, seed=0, model="fixed") -> dict:
    f, names, nominal, b, ensemble = make_function(sc, metric, params, n_members, seed, model)
    s0 = jnp.ones(len(names), b.plant.equivalent_mass.dtype)
    mode = gradient_mode(b)
    vg = jax.jit(value_and_grad(f, mode, max_forward=len(names)))
    (val, aux), ds = vg(s0, *ensemble)
    val, ds = float(val), np.asarray(ds)
    out = {}
    for i, n in enumerate(names):
        out[n] = {
            "value": nominal[i],
            "derivative": float(ds[i] / nominal[i]) if nominal[i] != 0 else None,
            "elasticity": float(ds[i] / val) if val != 0 else None,
        }
    return {
        "metric": metric,
        "metric_value": val,
        "failed_fraction": float(aux["failed"]),
        "n_members": n_members,
        "seed": seed,
        "controller_model": model,
        "gradient_mode": mode,
        "adjoint": b.spec.adjoint,
        "sensitivity": out,
    }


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
        title=f"{res['metric']} = {res['metric_value']:.4g} ({res['n_members']} members)",
    )
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def main(args) -> int:
    sc = scn.load(args.scenario)
    params = [p.strip() for p in args.params.split(",")] if args.params else None
    if params and (len(set(params)) != len(params) or "" in params):
        raise scn.ScenarioError(f"--params {args.params!r}: a name is empty or repeated")
    res = sensitivity(sc, args.metric, params, args.n_members, args.seed, args.model)
    out = Path(args.out)
    io.write_json(out / "sensitivity.json", {**res, "meta": io.meta(sc.raw, scenario=sc.name)})
    tornado(out / "tornado.png", res)
    top = sorted(res["sensitivity"].items(), key=lambda kv: -abs(kv[1]["elasticity"] or 0))[:5]
    print(
        f"[sensitivity] {args.metric} = {res['metric_value']:.5g}; largest elasticities: "
        + ", ".join(f"{k} {v['elasticity']:+.3g}" for k, v in top)
    )
    print(f"[sensitivity] wrote {out}/sensitivity.json, tornado.png")
    return 0


__all__ = ["main", "make_function", "sensitivity", "tornado"]
