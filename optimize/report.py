"""What ``ahc tune`` reports and writes: result.json's held-out findings and warnings, the
baseline comparison in words, and DIR's files (result.json, tuned.toml, baseline.toml,
history.csv, loss.png, before_after.png)."""

from __future__ import annotations

import csv
import dataclasses
import io as _io
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax import oscillation as osc
from ahc_jax import outputs as io
from ahc_jax import scenario as scn
from ahc_jax import simulate_cmd as simc
from ahc_jax.metrics import STARTUP_SLACK

from .baselines import METHOD_LABELS
from .objective import delay_lines

#: result.json's metrics of the tuned parameters on the first held-out member
TUNED_RUN_KEYS = (
    "status",
    "rms_rope_extension",
    "max_abs_rope_extension",
    "rms_payload_heave",
    "compensation_efficiency",
    "slack_fraction",
    STARTUP_SLACK,
    "saturation_fraction",
    "max_abs_u",
    "t_max_abs_u",
    "late_max_abs_u",
    "rate_limited_fraction",
    "first_nonfinite",
    "t_first_nonfinite",
) + osc.KEYS

#: the held-out loss ending this much above its best evaluation is reported (between
#: evaluations on a plateau it moves by about ±2 %)
WORSE_THAN_BEST = 1.1


def heldout_report(
    obj, heldout, thetas, final_members, final=None, selected=None, validation=None
) -> tuple[dict, list]:
    """What result.json says of the held-out ensemble beyond its curve: the fraction of its
    members that diverge with the tuned parameters (``final_members``: per-member losses, NaN
    for a diverged one), the curve's best evaluation and its parameters, and a warning for each
    of: held-out members that diverge, and a held-out loss of the tuned parameters (``final``,
    default the curve's last) above the curve's best. The tuner never selects on the held-out
    set: tuned.toml has the last parameters, or those of step ``selected`` (chosen on the
    ``validation`` curve, whose losses must then differ from the held-out ones for the held-out
    figure to be independent of the choice: warned of when they do not)."""
    ho = np.asarray(heldout)
    i = int(np.argmin(ho[:, 2]))
    step = int(ho[i, 0])
    th = jnp.asarray(thetas[step], obj.sc.dtype)
    best = {
        "loss": float(ho[i, 2]),
        "step": step,
        "rollouts": float(ho[i, 1]),
        "params": obj.param_map.describe(obj.param_map.to_params(th, obj.built.ctrl_params)),
    }
    failed = int(np.sum(~np.isfinite(np.asarray(final_members))))
    n = int(np.size(final_members))
    warnings = []
    if failed:
        warnings.append(
            f"{failed} of {n} held-out members diverge with the tuned parameters (each counted "
            "at fail_loss): the closed loop is unstable on part of the sea"
        )
    final = ho[-1, 2] if final is None else final
    if final > WORSE_THAN_BEST * best["loss"]:
        which = "the last" if selected is None else f"step {selected}'s (best on validation)"
        warnings.append(
            f"the held-out loss ended at {final:.5g}, above its best {best['loss']:.5g} "
            f"(step {step}); tuned.toml has {which} parameters, result.json's heldout_best "
            "those of that step"
        )
    if validation is not None and np.allclose(
        np.asarray(validation)[:, 2], ho[:, 2], rtol=1e-12, atol=0
    ):
        warnings.append(
            "the validation and held-out ensembles gave the same losses (a regular wave without "
            "sensor noise: every member is the same run), so the held-out figure of the selected "
            "step is not independent of the selection"
        )
    report = {"heldout_final_failed_fraction": failed / n, "heldout_best": best}
    return report, warnings


def heldout_mean(member_losses, fail_loss: float) -> float:
    """The held-out figure of per-member losses (NaN for a failed member): their mean, each
    failed member counted at ``fail_loss``."""
    m = np.asarray(member_losses)
    return float(np.mean(np.where(np.isfinite(m), m, fail_loss)))


#: result.json's ``margins``: each tuned leaf scaled alone by these factors (e^±0.25, e^±0.5),
#: the others kept, on the held-out ensemble: a gain margin per parameter; for the FIR taps,
#: of the whole feedforward
MARGIN_FACTORS = tuple(float(np.exp(d)) for d in (-0.5, -0.25, 0.25, 0.5))
#: a factor within e^±0.25 (×0.78 … ×1.28) that raises the held-out loss this many times is
#: warned of: an order of magnitude from a quarter's change is what a loop near its stability
#: edge does (the harmonic JONSWAP gains: λ ×1.28 gives 37×). A feedforward's gain error costs
#: a few times (×0.78 leaves 22 % of the motion uncompensated: the FIR taps 5.5×, 2.9×)
FRAGILE = 10.0
#: a factor within e^±0.25 that lowers the held-out loss below this fraction of the tuned
#: one's is warned of too: the set handed over is not at a minimum along that leaf, as after a
#: run stopped short of one, or one whose last steps crossed a stability edge (the harmonic
#: JONSWAP gains on training seed 2: λ ×0.78 gave 0.38×), or CMA-ES's mean wandered off it
BETTER = 0.8


def margins(obj, heldout_losses, theta, loss: float, fail_loss: float) -> tuple[dict, list]:
    """How the held-out loss ``loss`` of the tuned θ changes when one tuned leaf is scaled
    alone (:data:`MARGIN_FACTORS`): {name: [{factor, value (a scalar leaf's), heldout_loss,
    ratio, failed_fraction}]}, leaving out a factor that takes the leaf out of its bounds,
    with a warning for each leaf that a factor within e^±0.25 makes :data:`FRAGILE` times
    worse. A tuned optimum can sit at the edge of the closed loop's stability with the delay,
    where a modest change of one gain makes the loop ring or diverge; the tuner says so. A
    leaf that such a factor makes better than :data:`BETTER` times the loss is warned of too:
    the set is not at a minimum along it."""
    pm, base = obj.param_map, obj.built.ctrl_params
    dtype = obj.sc.dtype
    tuned = pm.to_params(jnp.asarray(theta, dtype), base)
    out: dict = {}
    warnings = []
    for name in pm.names:
        own = np.asarray(getattr(tuned, name))
        rows = []
        for f in MARGIN_FACTORS:
            try:
                th = pm.to_theta(tuned._replace(**{name: jnp.asarray(own * f, dtype)}))
            except ValueError:  # out of the leaf's bounds
                continue
            members = np.asarray(heldout_losses(jnp.asarray(th, dtype), jnp.nan))
            value = float(own) * f if own.ndim == 0 else None
            rows.append(_margin_row(f, value, members, loss, fail_loss))
        out[name] = rows
        near = [r for r in rows if r["factor"] in MARGIN_FACTORS[1:3]]

        scalar = own.ndim == 0
        tuned_is = f"the tuned {name}" + (f" = {float(own):.4g}" if scalar else "")
        worst = max(near, key=lambda r: r["ratio"], default=None)
        if worst is not None and worst["ratio"] > FRAGILE:
            failed = worst["failed_fraction"]
            warnings.append(
                f"{tuned_is} {'has' if scalar else 'have'} little margin: "
                f"{_moved(name, own, worst)} alone raises the held-out loss "
                f"{worst['ratio']:.3g}x ({loss:.5g} -> {worst['heldout_loss']:.5g}"
                + (f"; {io.percent(failed)} % of the members diverge" if failed else "")
                + ") (result.json: margins)"
            )
        best = min(near, key=lambda r: r["ratio"], default=None)
        if best is not None and best["ratio"] < BETTER:
            warnings.append(
                f"{tuned_is} {'is' if scalar else 'are'} not at a minimum along {name}: "
                f"{_moved(name, own, best)} alone lowers the held-out loss to "
                f"{best['ratio']:.3g}x ({loss:.5g} -> {best['heldout_loss']:.5g}) (result.json: "
                "margins)"
            )
    return out, warnings


def _moved(name: str, own, row: dict) -> str:
    """A margins row's move of leaf ``name`` (tuned value ``own``), as a warning names it."""
    if np.ndim(own) == 0:
        return f"{name} = {row['value']:.4g} (x{row['factor']:.3g})"
    return f"{name} x{row['factor']:.3g}"


def _margin_row(factor: float, value, members, loss: float, fail_loss: float) -> dict:
    """A row of :func:`margins` and :func:`plant_margins`: the moved value's held-out figure
    from its per-member losses (NaN: failed, counted at ``fail_loss``) against ``loss``
    (``value``: None for an array leaf, left out)."""
    moved = heldout_mean(members, fail_loss)
    return (
        {"factor": factor}
        | ({} if value is None else {"value": value})
        | {
            "heldout_loss": moved,
            "ratio": _ratio(moved, loss),
            "failed_fraction": float(np.mean(~np.isfinite(members))),
        }
    )


def _ratio(moved: float, loss: float) -> float:
    """moved / loss, for a tuned loss of 0 too (inf when the move made it positive)."""
    if loss > 0:
        return moved / loss
    return float("inf") if moved > loss else 1.0


def margins_summary(margins: dict, who: str = "") -> list[str]:
    """Lines for :func:`margins`: a heading, then one per tuned leaf with its factors and their
    loss ratios (none for an empty dict); ``who``: whose parameters, e.g. CMA-ES."""
    if not margins:
        return []
    head = (f"{who}'s " if who else "") + "margins: each parameter scaled alone, and the "
    head += "held-out loss / the unscaled one's"
    return [head] + [
        f"  {name}: " + ", ".join(f"x{r['factor']:.3g} {r['ratio']:.3g}x" for r in rows)
        for name, rows in margins.items()
    ]


#: ``[tune] plant_margins``: each named plant parameter scaled alone by these factors
PLANT_FACTORS = (0.75, 0.9, 1.1, 1.25)


def plant_margins(obj, names, seed: int, n: int, fail_loss: float):
    """θ -> (plant margins, warnings) for ``[tune] plant_margins``: the held-out members (the
    ``n`` of ``seed``; a failed one counts ``fail_loss``) run on the scenario's [plant] with
    each parameter of ``names`` scaled alone by :data:`PLANT_FACTORS`, the controller's model
    kept as the scenario's ([model], else [plant]: a real plant is not what the model says),
    and for ``"delay"`` (:data:`scenario.DELAY`) with every channel's delay so scaled, the
    controller's design (its predictor's horizon) kept as [sensors]' (a fresher reading held
    to it): {"nominal_plant_heldout_loss": the same members on the nominal plant, name:
    [{factor, value, heldout_loss, ratio, failed_fraction}]}, with a warning for each that
    ±10 % makes :data:`FRAGILE` times worse. Every member runs on every plant in one jitted
    call (:attr:`Objective.plants`, the members tiled), and on each delay line beside it."""
    b = obj.built
    params = [name for name in names if name != scn.DELAY]
    variants = [b.plant] + [
        b.plant._replace(**{name: getattr(b.plant, name) * f})
        for name in params
        for f in PLANT_FACTORS
    ]
    v = len(variants)
    # (exactly these plants: a [tune] plant_spread does not apply)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *variants)
    # (on the scenario's delay line: a [tune] delays mix does not apply either)
    probe = dataclasses.replace(obj, plants=stacked, spread=(), delays=())
    sensed = scn.delays(obj.sc)
    scaled = [{f"delay_{g}": d * f for g, d in sensed.items()} for f in PLANT_FACTORS]
    lines = (
        delay_lines(obj.sc, b.controller, obj.loss, scaled, "delay margins")
        if scn.DELAY in names
        else ()
    )
    late = [dataclasses.replace(obj, plants=None, spread=(), delays=(line,)) for line in lines]
    seas = obj.n_seas
    members = obj.members(jax.random.key(seed), n)

    def tiled(a):  # member i·S + s -> member (i·V + p)·S + s on plant p, for every p
        a = a.reshape((n // seas, 1, seas) + a.shape[1:])
        a = jnp.broadcast_to(a, (n // seas, v, seas) + a.shape[3:])
        return a.reshape((n * v,) + a.shape[3:])

    waves, keys = jax.tree.map(tiled, members)
    # the members are arguments: closed over, they would be constants compiled into the
    # program (measured: 20 s to compile 5 plants × 64 members so, against 7 s for the 64)
    run = obj.jit(
        lambda th, w, k, members: (
            [probe.losses_on(th, jnp.nan, w, k)[0]]
            + [p.losses_on(th, jnp.nan, *members)[0] for p in late]
        )
    )

    def of(theta) -> tuple[dict, list]:
        on_plants, *on_lines = run(jnp.asarray(theta, obj.sc.dtype), waves, keys, members)
        losses = np.asarray(on_plants).reshape(n // seas, v, seas)
        per_plant = [losses[:, i].ravel() for i in range(v)]
        ref = heldout_mean(per_plant[0], fail_loss)
        out: dict = {"nominal_plant_heldout_loss": ref}
        warnings = []
        for name in names:
            if name == scn.DELAY:
                value, moved = max(sensed.values()), [np.asarray(x) for x in on_lines]
                what = "every reading's delay"
            else:
                j = params.index(name)
                value = float(getattr(b.plant, name))
                moved = per_plant[1 + j * len(PLANT_FACTORS) : 1 + (j + 1) * len(PLANT_FACTORS)]
                what = f"the plant's {name}"
            rows = [
                _margin_row(f, value * f, moved[k], ref, fail_loss)
                for k, f in enumerate(PLANT_FACTORS)
            ]
            out[name] = rows
            near = [r for r in rows if r["factor"] in (0.9, 1.1)]
            worst = max(near, key=lambda r: r["ratio"])
            if worst["ratio"] > FRAGILE:
                warnings.append(
                    f"{what} x{worst['factor']:g} (the model and design unchanged) raises the "
                    f"held-out loss {worst['ratio']:.3g}x ({ref:.5g} -> {worst['heldout_loss']:.5g})"
                    " (result.json: plant_margins)"
                )
        return out, warnings

    return of


def plant_margins_summary(margins: dict, who: str = "") -> list[str]:
    """Lines for :func:`plant_margins` (none for an empty dict)."""
    if not margins:
        return []
    head = (f"{who}'s " if who else "") + "plant margins: each plant parameter scaled alone, "
    if scn.DELAY in margins:  # the readings' delay too, the controller's design kept
        head = head.replace("parameter scaled", "parameter (and the delay) scaled")
    head += "the model nominal, and the held-out loss / the nominal plant's "
    head += f"({margins['nominal_plant_heldout_loss']:.5g})"
    return [head] + [
        f"  {name}: " + ", ".join(f"x{r['factor']:g} {r['ratio']:.3g}x" for r in rows)
        for name, rows in margins.items()
        if name != "nominal_plant_heldout_loss"
    ]


#: the mixes an ensemble can be drawn from: [tune] key -> result.json's key of a row's table
MIXES = {"sea_states": "sea_state", "plants": "plant", "delays": "true_delay"}
#: the section a row's table overrides (an empty table: that section as it is)
MIX_SECTIONS = {"sea_state": "wave", "plant": "plant", "true_delay": "sensors"}


def by_mix(mix: str, tables: list, which, losses: dict, fail_loss: float) -> list[dict]:
    """Each table of a mix (``mix``: a key of :data:`MIXES`, e.g. ``[tune] sea_states``) with
    the mean held-out loss of its members for each entry of ``losses`` (name -> per-member
    losses, NaN for a failed member, which counts ``fail_loss`` as in the held-out figure);
    ``which``: each member's table (scn.mixture_index)."""
    rows = []
    which = np.asarray(which)
    for i, table in enumerate(tables):
        row: dict = {MIXES[mix]: dict(table)}
        for name, member_losses in losses.items():
            mine = np.asarray(member_losses)[which == i]
            row[f"heldout_{name}_loss"] = heldout_mean(mine, fail_loss)
        row["members"] = int(np.sum(which == i))
        rows.append(row)
    return rows


def mix_summary(row: dict, who: str = "") -> str:
    """One line for a row of :func:`by_mix` (``who``: whose parameters, e.g. CMA-ES)."""
    label = next(k for k in MIXES.values() if k in row)
    table = ", ".join(f"{k} {v}" for k, v in row[label].items()) or f"as [{MIX_SECTIONS[label]}]"
    start = f"{row['heldout_initial_loss']:.5g} -> " if "heldout_initial_loss" in row else ""
    return (
        f"{who + ', ' if who else ''}{label.replace('_', ' ')} {table}: held-out loss {start}"
        f"{row['heldout_final_loss']:.5g} ({row['members']} members)"
    )


def short_budget_warning(c, result: dict) -> list[str]:
    """A warning when the gradient run stopped before its ``steps`` (BFGS converged, or
    patience stopped it) and the baseline, whose budget is that run's rollouts, ended above
    the gradient's held-out final: the baseline's figures are then those of a budget the
    gradient's early stop cut short (on 4 FIR taps CMA-ES ended at 0.19 on such a budget and
    at 0.065, where BFGS ended, with four times as much), so the comparison at the baseline's
    best reads differently with more (5.5x against 9.6x there)."""
    bl = result["baseline"]
    stopped = result["converged_at_step"] or result.get("stopped_early_at_step")
    # (within WORSE_THAN_BEST of the gradient's final is the curves' noise, not a shortfall)
    if not stopped or bl["heldout_best_loss"] <= WORSE_THAN_BEST * result["heldout_final_loss"]:
        return []
    why = "converged" if result["converged_at_step"] else "stopped (patience)"
    name = METHOD_LABELS[bl["method"]]
    return [
        f"the gradient run {why} at step {stopped} of {c.steps}, and {name}'s budget "
        f"({c.baseline_budget:g} x its {result['rollouts']:.0f} rollout-equivalents) ended "
        f"with it: {name}'s best {bl['heldout_best_loss']:.5g} is above the gradient's final "
        f"{result['heldout_final_loss']:.5g}, a figure of that budget, which more rollouts "
        "could move ([tune] baseline_budget gives it more)"
    ]


#: the baseline's final parameters as a scenario, beside tuned.toml (the gradient's)
BASELINE_TOML = "baseline.toml"


def baseline_lower_warning(result: dict) -> list[str]:
    """A warning when the baseline's final parameters gave a held-out loss clearly below those
    tuned.toml hands over (by more than the curves' noise, :data:`WORSE_THAN_BEST`): on a few
    gains CMA-ES often ends lower, and a user should then know that baseline.toml has them."""
    bl = result["baseline"]
    if result["heldout_final_loss"] <= WORSE_THAN_BEST * bl["heldout_final_loss"]:
        return []
    name = METHOD_LABELS[bl["method"]]
    return [
        f"{name}'s final parameters gave a lower held-out loss than the gradient's "
        f"({bl['heldout_final_loss']:.5g} against {result['heldout_final_loss']:.5g}): they "
        f"are in {BASELINE_TOML}, tuned.toml has the gradient's"
    ]


def tuned_scenario(sc: scn.Scenario, params: dict, out: Path, controller=None) -> dict:
    """``sc`` with ``params`` in its [controller], less [tune], as a file in the folder
    ``out``: a relative file path (a wave record, a scatter diagram) made relative to ``out``,
    so that ``ahc simulate out/tuned.toml`` finds it from there; a gain set read from a file
    (``tuned = FILE.toml``) written out whole, so tuned.toml does not change with that file.
    Tuned FIR taps get the delay they predict over beside them (``taps_delay_s``,
    :func:`scenario.pinned_taps_delay`; of ``controller``, the law built from ``sc``, built
    here when None)."""
    raw = {k: dict(v) for k, v in sc.raw.items() if isinstance(v, dict) and k != "tune"}
    if scn.names_gain_file(raw.get("controller", {})):
        raw["controller"] = sc.section("controller")
    table = raw.setdefault("controller", {})
    table.update({k: (v if isinstance(v, list) else float(v)) for k, v in params.items()})
    if "taps" in params:
        ctrl = scn.make_controller(sc)[0] if controller is None else controller
        table.update(scn.pinned_taps_delay(sc, ctrl, params))
    return scn.rebase(raw, sc.base_dir, Path(out).resolve())


def write_outputs(out, sc, c, obj, result, hist, heldout, params_init, params_final):
    # before/after on the first held-out member, recorded; the tuned run's notes (slack rope,
    # saturation, amplified heave, a loop oscillating by itself, as `ahc simulate` prints
    # them) go into result.json. Its wave runs on the scenario's [plant], as tuned.toml runs
    # it, also under [tune] plants (where held-out member 0 ran on the first plant) and
    # plant_spread (where it ran on a drawn one)
    startup = scn.has_startup(sc)  # the start-up's slack rope, which the window leaves out
    b = scn.build(sc, record=True, key=jax.random.key(c.heldout_seed), startup=startup)
    wave, keys = obj.members(jax.random.key(c.heldout_seed), 1)
    wave = jax.tree.map(lambda a: a[0], wave)
    runs = {
        label: simc.ro.simulate(
            b.controller, b.spec, b.plant, p, wave, b.sensors, b.window, keys[0], b.model
        )
        for label, p in (("before", params_init), ("after", params_final))
    }
    m = simc.metrics_dict(runs["after"])
    arrays = simc.trajectory_arrays(runs["after"])
    m.update(simc.trajectory_facts(sc, arrays, m["status"]))
    if m["status"] == "ok":  # against the uncontrolled plant on the same member (oscillation.py)
        b0 = scn.build(sc, "none", record=True, n_members=None, key=jax.random.key(c.heldout_seed))
        ref = simc.ro.simulate(*b0.args()[:4], wave, b0.sensors, b0.window, keys[0])
        m.update(simc.loop_metrics(b, arrays, simc.trajectory_arrays(ref), params_final))
    result["tuned_heldout_member0"] = {
        "metrics": {k: m[k] for k in TUNED_RUN_KEYS if k in m},
        "notes": simc.notes(sc, b.controller, m),
    }
    io.write_json(out / "result.json", result)
    header = (
        f"# Tuned by `ahc tune` ({result['steps']} steps, loss '{c.loss}'):\n"
        f"# held-out loss {result['heldout_initial_loss']:.6g} -> {result['heldout_final_loss']:.6g}\n"
    )
    if "selected" in result:
        header += (
            f"# parameters of step {result['selected']['step']}, the evaluated step best on the "
            f"validation ensemble (seed {c.validation_seed}, {c.validation_members} members)\n"
        )
    header += "".join(f"# warning: {w}\n" for w in result["warnings"])
    io.write_text(
        out / "tuned.toml",
        header + io.toml_dumps(tuned_scenario(sc, result["params"], out, b.controller)),
    )
    if "baseline" in result:
        bl = result["baseline"]
        io.write_text(
            out / BASELINE_TOML,
            f"# Found by the {METHOD_LABELS[bl['method']]} baseline of `ahc tune` "
            f"({bl['rollouts']} rollouts, loss '{c.loss}'), its final parameters:\n"
            f"# held-out loss {result['heldout_initial_loss']:.6g} -> "
            f"{bl['heldout_final_loss']:.6g} (the gradient's, tuned.toml: "
            f"{result['heldout_final_loss']:.6g})\n"
            + io.toml_dumps(tuned_scenario(sc, bl["params"], out, b.controller)),
        )
    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(["step", "loss", "grad_norm", "learning_rate", "rollouts", "stepped_back"])
    w.writerows(hist)
    io.write_text(out / "history.csv", buf.getvalue())

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.asarray(hist) if hist else np.zeros((0, 6))
    ho = np.asarray(heldout)
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    # history row k holds the loss at step k's start, θ_k: where the held-out curve's step k
    # is (it was drawn one step later; on a wave with nothing drawn the two are the same values)
    axs[0].plot(h[:, 0], h[:, 1], lw=0.8, label=f"training ({result['training_ensemble']})")
    axs[0].plot(ho[:, 0], ho[:, 2], "o-", label="held-out")
    if "selected" in result:
        va = np.asarray(result["validation_curve"])
        axs[0].plot(va[:, 0], va[:, 2], "^-", ms=4, label="validation")
        axs[0].axvline(result["selected"]["step"], color="k", lw=0.6, ls=":", label="selected")
    axs[0].set(xlabel="step", ylabel=f"loss ({c.loss})", yscale="log", title="gradient tuner")
    axs[0].legend()
    axs[1].plot(ho[:, 1], ho[:, 2], "o-", label="gradient (optax)")
    if "baseline" in result:
        bc = np.asarray(result["baseline"]["curve"])
        axs[1].plot(bc[:, 1], bc[:, 2], "s-", label=METHOD_LABELS[result["baseline"]["method"]])
    axs[1].set(xlabel="rollout-equivalents", ylabel="held-out loss", yscale="log", xscale="symlog")
    axs[1].legend()
    fig.tight_layout()
    io.save_figure(fig, out / "loss.png")
    plt.close(fig)

    fig, axs = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for label, res in runs.items():
        tr = simc.trajectory_arrays(res)
        axs[0].plot(tr["t"], tr["x"][:, 0], lw=0.7, label=label)
        axs[1].plot(tr["t"], tr["z"], lw=0.7, label=label)
    axs[0].set(ylabel="Δl [m]", title=f"{sc.name}: {obj.built.controller.name}, held-out member 0")
    axs[1].set(ylabel="payload heave z [m]", xlabel="t [s]")
    axs[0].legend()
    fig.tight_layout()
    io.save_figure(fig, out / "before_after.png")
    plt.close(fig)


def baseline_summary(bl: dict) -> str:
    """The baseline comparison of ``result.json``'s ``baseline`` in words, both ways."""
    name = METHOD_LABELS[bl["method"]]
    ratio = bl["rollout_ratio_baseline_over_gradient"]
    if bl["gradient_rollouts_to_reach_its_final"] == 0:
        first = "no ratio: the gradient ended no better than its start"
    else:
        first = f"{name} / gradient rollouts to the gradient's final {bl['rollout_ratio_is']} {ratio:.3g}"
        if bl["rollout_ratio_is"] == ">=":
            first += f" ({name} never reached it)"
    if bl["rollouts_to_reach_best"] == 0:
        second = f"{name} found nothing better than the start"
    elif bl["gradient_rollouts_to_reach_baseline_best"] is None:
        second = (
            f"the gradient never reached {name}'s best {bl['heldout_best_loss']:.5g} (found "
            f"after {bl['rollouts_to_reach_best']:.0f} rollouts)"
        )
    else:
        second = (
            f"{name}'s best {bl['heldout_best_loss']:.5g} after {bl['rollouts_to_reach_best']:.0f}"
            f" rollouts, the gradient after {bl['gradient_rollouts_to_reach_baseline_best']:.0f}"
            f" (ratio {bl['rollout_ratio_at_baseline_best']:.3g})"
        )
    return (
        f"{name}: held-out {bl['heldout_final_loss']:.5g} after {bl['rollouts']} rollouts "
        f"({bl['wall_s']:.0f} s); {first}; {second}"
    )
