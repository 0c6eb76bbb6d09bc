"""`ahc reproduce`: the thesis's cases (SPEC §8), figures like its Figs. 4.4–4.11, and a table
of the thesis's figure beside ours, plus rows the thesis lacks (irregular seas, bounds)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from . import oscillation as osc
from . import outputs as io
from . import scenario as scn
from . import simulate_cmd as simc

W1 = {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]}
W2 = {"type": "regular", "amplitudes": [0.8, -0.8], "omegas": [0.5, 0.5], "phases": [0.0, -0.9]}
#: W1 grown from still water over 20 s ([wave] ramp_s): a start-up without the jump from rest
#: into a crane tip already moving at 2.5 m/s
W1_RAMP = {**W1, "ramp_s": 20.0}


def _js(tp):
    return {
        "type": "jonswap",
        "hs": 3.0,
        "tp": tp,
        "gamma": "dnv",
        "seed": 0,
        "rao": {"omega_n": 0.8, "zeta": 0.2},
    }


# Gains: the package defaults (controllers/model_based.py), chosen by hand on W1 without delay,
# and (the "-tuned-" cases) gain sets found by `ahc tune` (ahc_jax/defaults/tuned.toml).
# "predict" compensates the delay (harmonic crane-tip predictor).
_SMC = {"type": "smc", "output": "payload", "switching": "tanh"}
_PRED = {"predict": "harmonic"}  # delay_steps follows [sensors] delay
_WIENER = {"predict": "wiener"}
_REALISTIC = {"delay": 0.01, "delay_payload": 1.3}
# name, wave, delay (s, or a [sensors] table), controller table or tuned gain-set name,
# thesis max|Δl|, thesis figure
CASES: list[tuple[str, dict, Any, Any, float | None, str]] = [
    # name, wave, delay, controller table, thesis max|Δl| [m] (None: not quoted), figure
    ("uncontrolled-w1", W1, 0.0, {"type": "none"}, 0.58, "4.4"),
    ("pd-w1", W1, 0.0, {"type": "fl_pd", "output": "payload"}, 0.082, "4.6"),
    ("smc-w1", W1, 0.0, _SMC, 0.0602, "4.7"),
    ("smc-w1-delay", W1, 1.0, _SMC, None, "4.10"),
    (
        "smc+ngpc-w1-delay",
        W1,
        1.0,
        {"type": "smc+ngpc", "output": "payload", **_PRED},
        0.0524,
        "4.11",
    ),
    ("smc-predict-w1-delay", W1, 1.0, {**_SMC, **_PRED}, None, "-"),
    # the textbook Smith predictor: plant–model mismatch added as it was τ ago (Φ = I)
    ("smc-predict-plain-smith-w1-delay", W1, 1.0, {**_SMC, **_PRED, "smith": "plain"}, None, "-"),
    ("smc-taylor-w1-delay", W1, 1.0, {**_SMC, "predict": "taylor"}, None, "-"),
    # the thesis's W1 cases with the wave grown over 20 s: their whole-run maxima without the
    # start-up from rest that sets those above
    ("pd-w1-ramp", W1_RAMP, 0.0, {"type": "fl_pd", "output": "payload"}, None, "-"),
    ("smc-w1-ramp", W1_RAMP, 0.0, _SMC, None, "-"),
    (
        "smc+ngpc-w1-delay-ramp",
        W1_RAMP,
        1.0,
        {"type": "smc+ngpc", "output": "payload", **_PRED},
        None,
        "-",
    ),
    ("uncontrolled-w2", W2, 0.0, {"type": "none"}, None, "4.5"),
    ("smc-w2", W2, 0.0, _SMC, None, "4.8"),
    ("feedforward-js9-delay", _js(9.0), 1.0, {"type": "feedforward"}, None, "-"),
    ("smc-predict-js9-delay", _js(9.0), 1.0, {**_SMC, **_PRED}, None, "-"),
    ("feedforward-js6-delay", _js(6.0), 1.0, {"type": "feedforward"}, None, "-"),
    ("smc-predict-js6-delay", _js(6.0), 1.0, {**_SMC, **_PRED}, None, "-"),
    # the crane tip predicted by the optimal linear (Wiener) predictor of the design spectrum
    ("smc-wiener-js9-delay", _js(9.0), 1.0, {**_SMC, **_WIENER}, None, "-"),
    ("smc-wiener-js6-delay", _js(6.0), 1.0, {**_SMC, **_WIENER}, None, "-"),
    ("smc-wiener-js9-delay-0.1s", _js(9.0), 0.1, {**_SMC, **_WIENER}, None, "-"),
    # realistic sensors: MRU 10 ms, load cell and encoder 10 ms, acoustic payload 1.3 s
    ("smc-wiener-js9-realistic", _js(9.0), _REALISTIC, {**_SMC, **_WIENER}, None, "-"),
    # gains found by `ahc tune` (optimize/configs/*.toml), with the 4 m/s winch limit they were
    # tuned under; Tp 6 s uses the Tp 9 s gains (how well they carry over to another sea)
    ("smc-tuned-w1-delay", W1, 1.0, "smc-payload-harmonic-w1-delay", None, "-"),
    ("smc-tuned-js9-delay", _js(9.0), 1.0, "smc-payload-harmonic-js9-delay", None, "-"),
    ("smc-tuned-js6-delay", _js(6.0), 1.0, "smc-payload-harmonic-js9-delay", None, "-"),
    # the same law tuned robustly, over four true plants (winch gain ±15 %, mass ±20 %) under
    # the nominal model (jonswap-tp9-delay-robust.toml), run on the nominal plant
    ("smc-robust-js9-delay", _js(9.0), 1.0, "smc-payload-harmonic-js9-delay-robust", None, "-"),
    # and over a wider spread (the four corners of winch gain ±25 % × winch time constant
    # ±25 %; jonswap-tp9-delay-wide.toml), off the delay's λ edge, run on the nominal plant
    ("smc-wide-js9-delay", _js(9.0), 1.0, "smc-payload-harmonic-js9-delay-wide", None, "-"),
    # SMC with the tunable FIR crane-tip predictor, its gains and 32 taps tuned together on
    # Tp 9 s (jonswap-tp9-delay-smc-fir.toml) and on a mix of Tp 6 s and 9 s
    # (jonswap-mixed-delay-smc-fir.toml)
    ("smc-fir-tuned-js9-delay", _js(9.0), 1.0, "smc-payload-fir-js9-delay", None, "-"),
    ("smc-fir-tuned-js6-delay", _js(6.0), 1.0, "smc-payload-fir-js9-delay", None, "-"),
    ("smc-fir-mixed-js9-delay", _js(9.0), 1.0, "smc-payload-fir-mixed-delay", None, "-"),
    ("smc-fir-mixed-js6-delay", _js(6.0), 1.0, "smc-payload-fir-mixed-delay", None, "-"),
    ("smc-tuned-wiener-js9-delay", _js(9.0), 1.0, "smc-payload-wiener-js9-delay", None, "-"),
    ("smc-tuned-wiener-js6-delay", _js(6.0), 1.0, "smc-payload-wiener-js9-delay", None, "-"),
    # crane-tip feedforward through a 32-tap FIR predictor: the spectrum's optimal predictor
    # (designed for each sea), the taps tuned on Tp 9 s (jonswap-tp9-delay-fir.toml), and
    # those tuned on a mix of Tp 6 s and 9 s (jonswap-mixed-delay-fir.toml)
    ("fir-wiener-js9-delay", _js(9.0), 1.0, {"type": "fir", "taps": "wiener"}, None, "-"),
    ("fir-tuned-js9-delay", _js(9.0), 1.0, "fir-js9-delay", None, "-"),
    ("fir-tuned-js6-delay", _js(6.0), 1.0, "fir-js9-delay", None, "-"),
    ("fir-mixed-js9-delay", _js(9.0), 1.0, "fir-mixed-delay", None, "-"),
    ("fir-mixed-js6-delay", _js(6.0), 1.0, "fir-mixed-delay", None, "-"),
]
EXTRA_ROWS = (
    "max_abs_payload_heave",
    "compensation_efficiency",
    "slack_fraction",
    "max_abs_u",
    "max_winch_speed",
    "chattering_index",
)
#: against the uncontrolled run on the same wave (oscillation.py)
LOOP_ROWS = ("rope_extension_amplification", "loop_own_share")


def tuned(name: str) -> tuple[dict, dict, str]:
    """(controller table, plant overrides, provenance) of a gain set found by ``ahc tune``
    and shipped in ``ahc_jax/defaults/tuned.toml``."""
    from .defaults import gain_sets

    d = gain_sets()[name]
    terms = [d["loss"]] + [f"{w:g}·{k}" for k, w in d.get("weights", {}).items()]
    spread = ", ".join(f"±{s:g} of {k}" for k, s in d.get("plant_spread", {}).items())
    seas, plants = (
        "; ".join(", ".join(f"{k} {v}" for k, v in s.items()) or "as [plant]" for s in d.get(m, []))
        for m in ("sea_states", "plants")
    )
    src = (
        f"tuned by `ahc tune {d['config']}` ({d['steps']} steps; loss {' + '.join(terms)}; "
        + (f"over a mix of the sea states {seas}; " if seas else "")
        + (f"over the true plants {plants}, the model nominal; " if plants else "")
        + (f"over true plants drawn within {spread}, the model nominal; " if spread else "")
        + "held-out loss "
        f"{d['heldout_initial_loss']:.4g} from poor gains, {d['heldout_package_default_loss']:.4g} "
        f"with the package defaults, {d['heldout_final_loss']:.4g} tuned)"
    )
    return dict(d["controller"]), dict(d.get("plant", {})), src


def _scenario(wave, delay, controller, plant=None) -> scn.Scenario:
    raw = {
        "plant": {"preset": "thesis", **(plant or {})},
        "wave": dict(wave),
        "sensors": dict(delay) if isinstance(delay, dict) else {"delay": delay},
        "controller": dict(controller),
        "sim": {"dt": 1e-3, "t_final": 100.0},
    }
    sc = scn.Scenario("reproduce", raw)
    scn.validate(sc)
    return sc


def _gains(b, source=None) -> str:
    p = b.ctrl_params
    parts = [
        f"{k}={float(v) if getattr(v, 'ndim', 0) == 0 else [round(float(x), 4) for x in v]}"
        for k, v in zip(p._fields, p, strict=True)
        if getattr(v, "size", 1)  # an empty leaf (the taps of a predictor without them)
    ]
    c = b.controller
    # the predictors' tables are not printed, nor the sampled history's settings of a
    # model-based controller without one, nor the fir predictor's of the other predictors
    pred = getattr(c, "predict", None)
    skip = {"wiener", "basis", "start"}
    if pred not in (None, "wiener", "fir"):
        skip |= {"history_s", "sample_s"}
    if pred not in (None, "fir"):
        skip |= {"tune_basis", "fir_blend_s", "fir_start"}
    if getattr(c, "fir_start", None) == "blend":  # type = "fir": settings of the other start
        skip |= {"engage_s", "crane_delay_steps"}
    static = {
        k: v
        for k, v in vars(c).items()
        if k not in skip and v not in (0, "none", 30.0, float("inf"))
    }
    note = f" ({source})" if source else " (package defaults, chosen by hand; not tuned)"
    return "; ".join(parts + [f"{k}={v}" for k, v in static.items()]) + note


def run(out: Path, progress=print) -> list[dict]:
    out = Path(out)
    rows = []
    refs = {}
    scenarios = {}  # each case's scenario as run (a tuned set's gains written out), for meta.json
    t0 = time.perf_counter()
    for i, (name, wave, delay, ctrl, thesis, fig) in enumerate(CASES):
        plant, source = None, None
        if isinstance(ctrl, str):  # a tuned gain set
            ctrl, plant, source = tuned(ctrl)
        sc = _scenario(wave, delay, ctrl, plant)
        scenarios[name] = sc.raw
        key = str(wave)
        if key not in refs:  # the uncontrolled run on the same wave, for the figures
            refs[key] = simc.trajectory_arrays(
                simc.run_scenario(_scenario(wave, 0.0, {"type": "none"}))[1]
            )
        b, res = simc.run_scenario(sc)
        extra = {}
        bound = simc.efficiency_bound_for(sc)
        if bound is not None:
            extra["efficiency_bound"] = bound
        title = f"{name}: {b.controller.name}, delay {delay} s" + (
            f" (cf. thesis Fig. {fig})" if fig != "-" else ""
        )
        m = simc.write_run(
            out / name,
            sc,
            b,
            res,
            reference=refs[key] if ctrl["type"] != "none" else None,
            extra_metrics=extra,
            title=title,
        )
        wave_name = {str(W1): "W1", str(W2): "W2", str(W1_RAMP): "W1, grown over 20 s"}.get(
            key, f"JONSWAP Hs3 Tp{wave.get('tp')} RAO"
        )
        common = {
            "case": name,
            "controller": b.controller.name,
            "wave": wave_name,
            "delay_s": delay
            if not isinstance(delay, dict)
            else "/".join(
                f"{k.removeprefix('delay').lstrip('_') or 'all'} {v}" for k, v in delay.items()
            ),
            "gains": (_gains(b, source) if ctrl["type"] != "none" else "-"),
        }
        rows.append(
            {
                **common,
                "metric": "max_abs_rope_extension",
                "thesis": thesis,
                "ours": m["max_abs_rope_extension"],
            }
        )
        tr = simc.trajectory_arrays(res)
        late = tr["t"] >= 10.0
        after = float(np.max(np.abs(tr["x"][late, 0]))) if int(res.status) == 0 else float("nan")
        rows.append(
            {**common, "metric": "max_abs_rope_extension_after_10s", "thesis": None, "ours": after}
        )
        rows.append(
            {
                **common,
                "metric": "max_abs_payload_heave_after_10s",
                "thesis": None,
                "ours": float(np.max(np.abs(tr["z"][late])))
                if int(res.status) == 0
                else float("nan"),
            }
        )
        if int(res.status) == 0:
            w_late = tr["w"][late, 0]  # η as SPEC §7 (metrics.finalize), over t ≥ 10 s
            eta_late = 1.0 - float(np.sqrt(np.mean(tr["z"][late] ** 2) / np.mean(w_late**2)))
        else:
            eta_late = float("nan")
        rows.append(
            {
                **common,
                "metric": "compensation_efficiency_after_10s",
                "thesis": None,
                "ours": eta_late,
            }
        )
        for k in EXTRA_ROWS + LOOP_ROWS:
            if k in m:  # LOOP_ROWS: controlled runs that did not fail
                rows.append({**common, "metric": k, "thesis": None, "ours": m[k]})
        if bound is not None:
            rows.append({**common, "metric": "efficiency_bound", "thesis": None, "ours": bound})
        rows.append({**common, "metric": "status", "thesis": None, "ours": m["status"]})
        progress(
            f"[reproduce] {i + 1}/{len(CASES)} {name}: max|Δl| = {m['max_abs_rope_extension']:.4g} m"
            + f" (after 10 s {after:.4g} m)"
            + (f" (thesis {thesis})" if thesis is not None else "")
            + f", η = {m['compensation_efficiency']:.3f}, status {m['status']}"
            + f"  [{time.perf_counter() - t0:.0f} s]"
        )
        loop = osc.note(m, scn.delays(sc))
        if loop is not None:
            progress(f"  note: {loop}")
    write_table(out, rows)
    io.write_json(
        out / "meta.json",
        io.meta(
            {"cases": [c[0] for c in CASES], "scenarios": scenarios},
            wall_s=time.perf_counter() - t0,
        ),
    )
    return rows


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_table(out: Path, rows: list[dict]) -> None:
    cols = ["case", "controller", "wave", "delay_s", "metric", "thesis", "ours", "gains"]
    io.write_csv(out / "table.csv", cols, [{k: _fmt(r[k]) for k in cols} for r in rows])
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(_fmt(r[k]) for k in cols) + " |" for r in rows]
    io.write_text(out / "table.md", "\n".join(md) + "\n")


def main(args) -> int:
    run(Path(args.out))
    print(f"[reproduce] wrote {args.out}/<case>/, table.csv, table.md")
    return 0
