"""`ahc simulate`: one scenario, one trajectory, its metrics and a plot (SPEC §9)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from . import oscillation as osc
from . import outputs as io
from . import plant as pl
from . import rollout as ro
from . import scenario as scn
from . import waves as wv
from .controllers.base import ROPE_OUTPUT_DRIFT
from .host import physical_memory
from .metrics import STARTUP_SLACK  # metrics.json's one start-up figure

#: bytes a recorded step holds at its peak, per float: the 11 floats of trajectory.npz (t, x[4],
#: u, w[3], z, tension) about 3 times over (the engine's block record, its reordered copy and
#: the host's); measured: peak RSS 351 MB at 100 s and 811 MB at 2000 s of W1, 242 B per step
RECORD_FLOATS_PER_STEP = 3 * 11
#: floats per step a finished run's trajectory holds while the next one runs (the uncontrolled
#: reference of `ahc simulate`)
HELD_FLOATS_PER_STEP = 11


def check_record_fits(sc: scn.Scenario, memory: int | None = None, held: int = 0) -> None:
    """Refuse, naming ``[sim] t_final``, a recorded run whose trajectory cannot fit in memory
    (half of it, leaving room for the rest), instead of running until the allocation fails;
    ``held``: finished runs' trajectories kept meanwhile."""
    memory = physical_memory() if memory is None else memory
    if memory is None:
        return
    n_steps = int(round(sc.t_final / sc.dt))
    floats = RECORD_FLOATS_PER_STEP + held * HELD_FLOATS_PER_STEP
    need = n_steps * floats * np.dtype(sc.dtype).itemsize
    if need > memory // 2:
        raise scn.ScenarioError(
            f"[sim] t_final = {sc.t_final:g}: recording its {n_steps:.3g} steps needs about "
            f"{need / 2**30:.3g} GiB, more than half this machine's {memory / 2**30:.3g} GiB "
            "(shorten t_final or raise dt)"
        )


def run_scenario(sc: scn.Scenario, controller: str | None = None, held: int = 0):
    """Simulate a scenario: (Built, Result) with the trajectory recorded (``held``: as for
    :func:`check_record_fits`)."""
    check_record_fits(sc, held=held)
    b = scn.build(sc, controller, startup=scn.has_startup(sc))
    return b, ro.simulate(*b.args())


def metrics_dict(res, extra=None) -> dict:
    m = {k: float(np.asarray(v)) for k, v in res.metrics.items()}
    out: dict = {k: m[k] for k in ro.mt.METRIC_KEYS}
    out["status"] = ro.STATUS[int(res.status)]
    out.update({k: m[k] for k in ro.mt.EXTRA_KEYS if np.isfinite(m[k])})
    out["t_fail"] = float(res.t_fail) if int(res.status) else None
    out["slack_rope"] = bool(m["slack_fraction"] > 0)
    if STARTUP_SLACK in m:  # a window from t_eval_start > 0: the start-up's slack rope as well
        out[STARTUP_SLACK] = m[STARTUP_SLACK]
    out.update(extra or {})
    return out


def trajectory_arrays(res) -> dict[str, np.ndarray]:
    tr = res.traj
    return {
        "t": np.asarray(tr.t),
        "x": np.asarray(tr.x),
        "u": np.asarray(tr.u),
        "w": np.asarray(tr.w),
        "z": np.asarray(tr.z),
        "tension": np.asarray(tr.tension),
    }


def write_run(
    out: Path,
    sc: scn.Scenario,
    b,
    res,
    reference=None,
    extra_metrics=None,
    title: str | None = None,
) -> dict:
    """trajectory.npz, metrics.json and plot.png for one run; returns the metrics dict, with
    the run's :func:`notes` under "notes" (and ``held_readings`` where the law held one). With
    ``reference`` (the uncontrolled run's :func:`trajectory_arrays` on the same wave) the plot
    shows it too, and a controlled run that did not fail gets :func:`oscillation.compare`'s
    metrics over the evaluation window."""
    out = Path(out)
    meta = io.meta(
        sc.raw,
        scenario=sc.name,
        controller=b.controller.name,
        seed=int(sc.section("wave").get("seed", 0)),
    )
    arrays = trajectory_arrays(res)
    m = metrics_dict(res, extra_metrics)
    if reference is not None and b.controller.name != "none" and m["status"] == "ok":
        m.update(loop_metrics(b, arrays, reference))
    held = scn.held_readings(sc, b.controller)
    if held:  # the delays the law read at, where they are not the sensors'
        m["held_readings"] = held
    m.update(trajectory_facts(sc, arrays, m["status"]))
    m["notes"] = notes(sc, b.controller, m)
    io.write_npz(
        out / "trajectory.npz", **arrays, meta=np.asarray(json.dumps(io.to_jsonable(meta)))
    )
    io.write_json(out / "metrics.json", {**m, "meta": meta})
    plot_run(out / "plot.png", arrays, reference, title or f"{sc.name}: {b.controller.name}")
    return m


#: a command peak over this many times the second half's peak is called a start-up peak
STARTUP_PEAK = 5.0


def command_peak(arrays: dict) -> dict:
    """When the command's peak |u| comes (``t_max_abs_u``) and its peak over the run's second
    half (``late_max_abs_u``), from a run's :func:`trajectory_arrays`: a peak many times the
    late one is the start-up's, which :func:`notes` says."""
    t, u = arrays["t"], np.abs(arrays["u"])
    if not (t.size and np.all(np.isfinite(u))):
        return {}
    late = t >= 0.5 * (t[0] + t[-1])
    return {"t_max_abs_u": float(t[np.argmax(u)]), "late_max_abs_u": float(u[late].max())}


def trajectory_facts(sc: scn.Scenario, arrays: dict, status: str) -> dict:
    """What a run's recorded trajectory (:func:`trajectory_arrays`) adds to its metrics for
    :func:`notes`: :func:`command_peak`, :func:`rate_limit_use`, and for a run that went
    non-finite :func:`first_nonfinite` (`ahc simulate`, and the tuned run of `ahc tune`)."""
    out = {**command_peak(arrays), **rate_limit_use(sc, arrays)}
    if status == "nonfinite":
        out.update(first_nonfinite(arrays))
    return out


def rate_limit_use(sc: scn.Scenario, arrays: dict) -> dict:
    """``rate_limited_fraction``: the share of the control updates at which [sensors]
    rate_limit held the input back (|Δu| at rate_limit × control_period), from a run's
    :func:`trajectory_arrays`; {} without a rate limit."""
    rate = float(sc.section("sensors").get("rate_limit", math.inf))
    u = arrays["u"]
    if not (math.isfinite(rate) and u.size > 1 and np.all(np.isfinite(u))):
        return {}
    every = scn.control_every(sc)
    du = np.abs(np.diff(u[::every]))
    return {"rate_limited_fraction": float(np.mean(du >= rate * every * sc.dt * (1 - 1e-9)))}


def first_nonfinite(arrays: dict) -> dict:
    """Where a run that went non-finite first did, from its :func:`trajectory_arrays` (the
    engine checks the state once per block, so ``t_fail`` is the failed block's start):
    ``t_first_nonfinite`` and ``first_nonfinite`` ("u": the command, with the plant's state
    still finite, i.e. the control law ran away; "x": the plant's state). {} if none is."""
    t, u, x = arrays["t"], arrays["u"], arrays["x"]
    bad_u, bad_x = ~np.isfinite(u), ~np.all(np.isfinite(x), axis=-1)
    if not (bad_u.any() or bad_x.any()):
        return {}
    k_u = int(np.argmax(bad_u)) if bad_u.any() else len(t)
    k_x = int(np.argmax(bad_x)) if bad_x.any() else len(t)
    k, what = (k_u, "u") if k_u < k_x else (k_x, "x")
    return {"t_first_nonfinite": float(t[k]), "first_nonfinite": what}


def loop_metrics(b, arrays: dict, reference: dict, ctrl_params=None) -> dict:
    """:func:`oscillation.compare`'s metrics of a controlled run (its :func:`trajectory_arrays`)
    against the uncontrolled ``reference`` on the same wave, over ``b``'s evaluation window,
    with what :func:`oscillation.note` needs besides: the rope-payload mode's ω_n and the
    channels the law feeds back (``ctrl_params``: its parameters where not ``b``'s)."""
    win = (float(b.window.t_start), float(b.window.t_end))
    x, w = arrays["x"][:, 0], arrays["w"][:, 0]
    out = osc.compare(arrays["t"], x, reference["x"][:, 0], w, *win)
    if out:
        params = b.ctrl_params if ctrl_params is None else ctrl_params
        out["rope_natural_frequency"] = float(pl.natural_frequency(b.plant))
        model = b.controller_model
        out["feedback_groups"] = ro.feedback_groups(b.controller, model, params, b.spec.dt)
    return out


def plot_run(path, arrays, reference=None, title=""):
    """Δl and payload heave against time, controlled against uncontrolled (thesis Figs 4.4-4.11)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    t = arrays["t"]
    if reference is not None:
        axs[0].plot(reference["t"], reference["x"][:, 0], color="0.7", lw=0.7, label="uncontrolled")
        axs[1].plot(reference["t"], reference["z"], color="0.7", lw=0.7, label="uncontrolled")
    axs[0].plot(t, arrays["x"][:, 0], lw=0.8, label="controlled" if reference is not None else "Δl")
    axs[0].set_ylabel("Δl [m]")
    axs[1].plot(t, arrays["z"], lw=0.8, label="payload z")
    axs[1].plot(t, arrays["w"][:, 0], lw=0.6, alpha=0.6, label="crane tip w")
    axs[1].set_ylabel("heave [m]")
    axs[2].plot(t, arrays["u"], lw=0.7)
    axs[2].set_ylabel("u [rad/s]")
    axs[2].set_xlabel("t [s]")
    for a in axs[:2]:
        a.legend(loc="upper right", fontsize=7)
    axs[0].set_title(title)
    io.save_figure(fig, path)
    plt.close(fig)


def main(args) -> int:
    # --controller as the recorded [controller] too: metrics.json's meta says what ran; it
    # starts [controller] afresh before the --set options, which then set that type's keys
    sc = scn.load(args.scenario, args.set, controller=args.controller)
    b, res = run_scenario(sc)
    # the uncontrolled plant on the same wave: the plot's reference, and what tells a loop's
    # own oscillation from the wave's (oscillation.py)
    reference = None
    if b.controller.name != "none":
        reference = trajectory_arrays(run_scenario(sc, "none", held=1)[1])
    extra = sea_steepness(sc)
    bound = efficiency_bound_for(sc)
    if bound is not None:
        extra["efficiency_bound"] = bound
    out = Path(args.out)
    m = write_run(out, sc, b, res, reference=reference, extra_metrics=extra)
    print(f"[simulate] {sc.name} with {b.controller.name}: status {m['status']}")
    print_run(m, RUN_KEYS, out)
    return 0


#: the metrics ``ahc simulate`` prints (metrics.json holds them all)
RUN_KEYS = (
    "max_abs_rope_extension",
    "rms_rope_extension",
    "max_abs_payload_heave",
    "compensation_efficiency",
    "min_tension",
    "slack_fraction",
    "max_abs_u",
    "efficiency_bound",
    "rope_extension_amplification",
)


def print_run(m: dict, keys, out) -> None:
    """The metrics ``keys`` of a written run that it has, its notes, and the files written in
    ``out`` (:func:`write_run`): what ``ahc simulate`` and ``ahc sweep --member`` print."""
    for k in keys:
        if k in m:
            print(f"  {k:>28}: {m[k]:.6g}")
    for note in m["notes"]:
        print(f"  note: {note}")
    print(f"  wrote {out}/trajectory.npz, metrics.json, plot.png")


def notes(sc: scn.Scenario, controller, m: dict) -> list[str]:
    """What a run's metrics ``m`` (:func:`metrics_dict`) show that a user must be told: slack
    rope, saturation, a payload that heaves more than the crane tip, a rope extension larger
    than the uncontrolled plant's (and whether the loop oscillates by itself), readings that
    never arrive, a failed run. `ahc simulate` prints them; `ahc tune` for its tuned
    parameters."""
    out = []
    if m["slack_fraction"] > 0:
        out.append(
            f"the rope goes slack (tension <= 0) {io.percent(m['slack_fraction'])} % of the time"
            + (" — the linear rope model lets it push" if scn.rope_model(sc) == "linear" else "")
        )
    if m.get("saturation_fraction", 0) > 0:
        out.append(
            f"the command exceeds the winch limit {io.percent(m['saturation_fraction'])} % "
            "of the time (the winch runs at its limit then)"
        )
    if m.get("rate_limited_fraction", 0) > 0:
        out.append(
            f"[sensors] rate_limit holds the command back at {io.percent(m['rate_limited_fraction'])} "
            "% of the control updates (the winch slews at its limit then)"
        )
    if m.get(STARTUP_SLACK, 0) > 0:
        out.append(
            f"the rope goes slack {io.percent(m[STARTUP_SLACK])} % of the time before [sim] "
            f"t_eval_start = {scn.eval_start(sc):g} s, which the window's metrics do not "
            f"count ({STARTUP_SLACK}): {startup_cause(sc)}"
        )
    peak, late = m.get("max_abs_u", 0.0), m.get("late_max_abs_u", math.inf)
    limited = math.isfinite(sc.section("plant").get("max_winch_speed", math.inf))
    if m["status"] == "ok" and not limited and peak > STARTUP_PEAK * late:
        out.append(
            f"the command peaks at {peak:.3g} rad/s at t = {m['t_max_abs_u']:.3g} s, "
            + (
                f"{peak / late:.3g}x its peak over the second half of the run ({late:.3g} rad/s)"
                if late > 0
                else "while it is 0 over the second half of the run"
            )
            + ": "
            f"{startup_cause(sc)} ([plant] max_winch_speed would limit the winch; none is set)"
        )
    sea = sea_note(sc)
    if sea is not None:
        out.append(sea)
    eta = m["compensation_efficiency"]
    if m["status"] == "ok" and controller.name != "none" and eta < 0:
        out.append(
            f"compensation efficiency {eta:.3g} < 0: the payload heaves more than the "
            f"crane tip (rms z {m['rms_payload_heave']:.3g} m against rms w "
            f"{m['rms_crane_heave']:.3g} m)"
            + (f"; {ROPE_OUTPUT_DRIFT}" if getattr(controller, "output", None) == "rope" else "")
        )
    loop = osc.note(m, scn.reading_delays(sc, controller))
    if loop is not None:
        out.append(loop)
    held = scn.held_readings(sc, controller)
    if held:  # metrics.json: held_readings
        why: dict[str, list[str]] = {}  # the groups held for each reason
        for g, h in held.items():
            why.setdefault(controller.hold_reason(g), []).append(
                f"the {g} readings ({h['sensor_s']:g} s late) to {h['read_s']:g} s"
            )
        out.append(
            "the controller holds " + "; ".join(f"{', '.join(v)}: {r}" for r, v in why.items())
        )
    short = scn.undercompensated(sc, controller)
    if short:
        out.append(
            "the controller's predictor spans less than the readings' delay: "
            + ", ".join(
                f"{g} {h['sensor_s']:g} s late, compensated {h['compensated_s']:g} s"
                for g, h in short.items()
            )
            + " ([controller] sets design_delay_s, delay_steps, crane_delay_steps or "
            "taps_delay_s; left out, each follows [sensors])"
        )
    late = {g: d for g, d in scn.delays(sc).items() if d >= sc.t_final}
    if late and controller.name != "none":
        out.append(
            f"delay {', '.join(f'{g} {d:g} s' for g, d in late.items())} not shorter than "
            f"the run ({sc.t_final:g} s): those readings never arrive (the sensors hold their "
            "first reading)"
        )
    if m["status"] != "ok":
        line = (
            f"run failed ({m['status']}) at t = {m['t_fail']:.3f} s; metrics cover the part before"
        )
        if m.get("first_nonfinite") == "u":
            line += (
                f" (the block from there is checked as a whole: the command went non-finite at "
                f"{m['t_first_nonfinite']:.3f} s with the plant's state finite, so the control "
                "law ran away, not the plant)"
            )
        elif m.get("first_nonfinite") == "x":
            line += f" (the plant's state went non-finite at {m['t_first_nonfinite']:.3f} s)"
        out.append(line)
    return out


def _hs_tp(sc: scn.Scenario) -> tuple[float, float] | None:
    if sc.section("wave").get("type") not in ("jonswap", "pm"):
        return None
    sea = scn.sea_state(sc)
    return float(sea.hs), float(sea.tp)


def sea_steepness(sc: scn.Scenario) -> dict[str, float]:
    """metrics.json's ``sea_steepness`` (S_p = 2π Hs / g Tp²) and ``sea_steepness_limit``
    (DNV-RP-C205's, :func:`ahc_jax.waves.steepness_limit`) of an irregular sea; {} otherwise."""
    sea = _hs_tp(sc)
    if sea is None:
        return {}
    return {"sea_steepness": wv.steepness(*sea), "sea_steepness_limit": wv.steepness_limit(sea[1])}


def sea_note(sc: scn.Scenario) -> str | None:
    """:func:`ahc_jax.waves.breaking_note` for the scenario's irregular sea; None for other
    waves, or a sea within DNV-RP-C205's steepness limit."""
    sea = _hs_tp(sc)
    return None if sea is None else wv.breaking_note(*sea)


def startup_cause(sc: scn.Scenario) -> str:
    """What the notes on the start-up's slack rope give as its cause: the run starting at rest,
    into a sea at full height unless ``[wave] ramp_s`` grows it (and then, how long it took)."""
    ramp = scn.wave_ramp(sc)
    if ramp > 0:
        return (
            f"the start-up from rest, the sea grown over [wave] ramp_s = {ramp:g} s (a longer "
            "ramp starts it more gently)"
        )
    return "the start-up from rest; [wave] ramp_s grows the sea from still water over it"


def efficiency_bound_for(sc: scn.Scenario):
    """The prediction bound of an irregular-sea scenario (None for other waves)."""
    if sc.section("wave").get("type") not in ("jonswap", "pm"):
        return None
    from . import prediction

    d = scn.delays(sc)
    om = float(sc.section("wave").get("omega_max", 6.0))
    return float(prediction.efficiency_bound(scn.sea_state(sc), d["crane"], omega_max=om))
