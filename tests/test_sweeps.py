"""Sweeps and sensitivities (issue 5): cells.csv contract, resume, device sharding identical to
one device, per-cell statistics, sensitivities against central finite differences."""

import csv
import json
import os
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ahc_jax import cli
from ahc_jax import outputs as io
from ahc_jax import scenario as scn
from ahc_jax import waves as wv
from ahc_jax.outputs import toml_dumps
from sweeps import sensitivity as sn
from sweeps import sweep as sw

JS = {"type": "jonswap", "hs": 3.0, "tp": 9.0, "rao": {"omega_n": 0.8, "zeta": 0.2}}
SWEEP = {
    "hs": [2.0, 3.0],
    "tp": [8.0],
    "delay": [0.2],
    "controllers": ["feedforward", {"type": "pd", "output": "payload", "name": "pd-payload"}],
    "n_members": 5,
    "chunk": 2,
    "criterion": {"metric": "max_abs_payload_heave", "limit": 0.6, "probability": 0.8},
}


def _write(tmp_path, sweep=SWEEP, wave=JS, t_final=3.0):
    raw = {
        "plant": {"preset": "thesis"},
        "wave": wave,
        "sensors": {"delay": 0.2},
        "controller": {"type": "feedforward"},
        "sim": {"t_final": t_final},
        "sweep": sweep,
    }
    p = tmp_path / "sweep.toml"
    p.write_text(toml_dumps(raw))
    return p


def test_sweep_cells_csv_and_resume(tmp_path, capsys):
    cfg = _write(tmp_path)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "cells.csv").open()))
    assert len(rows) == 4
    cols = (
        "hs,tp,delay_s,controller,n_members,eff_mean,eff_p05,max_dl_p95,max_z_p95,slack_prob,pass"
    )
    assert list(rows[0])[:11] == cols.split(",")
    # the uncontrolled plant ran once per sea state, on the same members as the cells
    refs = sorted((out / "cells").glob("reference_*.npz"))
    assert len(refs) == 2
    for r in rows:
        ref = np.load(refs[[2.0, 3.0].index(float(r["hs"]))])
        cell = np.load(out / "cells" / f"cell_{rows.index(r):04d}.npz")
        amp = cell["rms_rope_extension"] / ref["rms_rope_extension"]
        assert float(r["dl_amp_p95"]) == pytest.approx(np.max(amp), rel=1e-5)
        assert float(r["amplified_frac"]) == pytest.approx(np.mean(amp > 2.0))
    assert {r["controller"] for r in rows} == {"feedforward", "pd-payload"}
    assert all(r["n_members"] == "5" for r in rows)
    for r in rows:  # the 5th percentile of η is at most its mean
        assert float(r["eff_p05"]) <= float(r["eff_mean"]) + 1e-12
    assert (out / "operability_feedforward.png").exists()
    meta = json.loads((out / "meta.json").read_text())
    assert (
        meta["seed"] == 0
        and "jax" in meta["versions"]
        and meta["config"]["sweep"]["n_members"] == 5
    )
    # a sweep killed after two cells: the finished ones are kept, the rest recomputed
    first = np.load(out / "cells" / "cell_0000.npz")["max_abs_payload_heave"]
    for f in ("cell_0002.npz", "cell_0003.npz"):
        (out / "cells" / f).unlink()
    capsys.readouterr()
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert log.count("kept from") == 4  # the two cells and the two sea states' references
    assert sum(ln.startswith("[sweep] cell ") and "kept from" in ln for ln in log.splitlines()) == 2
    again = list(csv.DictReader((out / "cells.csv").open()))
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert strip(again) == strip(rows)
    np.testing.assert_array_equal(
        np.load(out / "cells" / "cell_0000.npz")["max_abs_payload_heave"], first
    )
    # a controller whose mean η is below 0 in some cell is named in a note, the others not
    worse = sorted({r["controller"] for r in again if float(r["eff_mean"]) < 0})
    note = [ln for ln in log.splitlines() if "efficiency < 0" in ln]
    assert len(note) == int(bool(worse)) and all(c in note[0] for c in worse)
    # a cell and meta.json of an earlier version carry the whole config's digest: kept too
    whole = scn.digest(scn.load(cfg))
    assert whole != sw.cells_digest(scn.load(cfg))
    z = dict(np.load(out / "cells" / "cell_0000.npz"))
    np.savez(out / "cells" / "cell_0000.npz", **{**z, "digest": np.asarray(whole)})
    meta = json.loads((out / "meta.json").read_text())
    (out / "meta.json").write_text(json.dumps({**meta, "config_digest": whole}))
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("kept from") == 6
    np.savez(out / "cells" / "cell_0000.npz", **z)  # (kept, so not written again)
    # a scatter diagram added to the finished sweep, and another criterion: every cell kept
    # (neither is in the cells' digest), the verdicts those of the new criterion on the kept
    # members, and each controller's operability the diagram's weight on its passing cells;
    # Hs 5 m is off the grid and counts as not operable
    (tmp_path / "site.csv").write_text("hs,tp,probability\n2,8,30\n3,8,50\n5,8,20\n")
    crit = {"metric": "max_abs_payload_heave", "limit": 0.3, "probability": 0.6}
    sweep = {**SWEEP, "scatter": "site.csv", "criterion": crit}
    assert cli.main(["sweep", str(_write(tmp_path, sweep)), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert log.count("kept from") == 6
    again = list(csv.DictReader((out / "cells.csv").open()))
    for i, r in enumerate(again):
        z = np.load(out / "cells" / f"cell_{i:04d}.npz")
        p = np.mean((z["status"] == 0) & (z["max_abs_payload_heave"] <= 0.3))
        assert float(r["p_criterion"]) == pytest.approx(p) and r["pass"] == str(bool(p >= 0.6))
    assert any(a["p_criterion"] != b["p_criterion"] for a, b in zip(rows, again, strict=True))
    ops = {r["controller"]: r for r in csv.DictReader((out / "operability.csv").open())}
    for c, r in ops.items():
        passed = {float(x["hs"]) for x in again if x["controller"] == c and x["pass"] == "True"}
        want = 0.3 * (2.0 in passed) + 0.5 * (3.0 in passed)
        assert float(r["operability"]) == pytest.approx(want)
        assert float(r["on_grid"]) == pytest.approx(0.8) and float(r["breaking"]) == 0
        assert f"{c}, delay 0.2 s: {100 * want:.1f} % of the time" in log
    assert "20.0 % of the scatter diagram's probability lies off the grid" in log
    assert json.loads((out / "meta.json").read_text())["scatter"]["weight"] == [0.3, 0.5, 0.2]
    # a state between the grid's nodes (Hs 2.5 m) passes where both Hs 2 and 3 pass; the match
    # rule is no part of the cells' digest either, and needs a diagram
    (tmp_path / "site.csv").write_text("hs,tp,probability\n2,8,30\n2.5,8,50\n5,8,20\n")
    assert cli.main(["sweep", str(_write(tmp_path, sweep)), "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("kept from") == 6
    for r in csv.DictReader((out / "operability.csv").open()):
        c = r["controller"]
        passed = {float(x["hs"]) for x in again if x["controller"] == c and x["pass"] == "True"}
        want = 0.3 * (2.0 in passed) + 0.5 * (passed >= {2.0, 3.0})
        assert float(r["operability"]) == pytest.approx(want)
        assert float(r["between_nodes"]) == pytest.approx(0.5)
    bad = {k: v for k, v in sweep.items() if k != "scatter"} | {"scatter_match": "exact"}
    assert cli.main(["sweep", str(_write(tmp_path, bad)), "--out", str(tmp_path / "b")]) == 2
    assert "[sweep] scatter_match: only with [sweep] scatter" in capsys.readouterr().err


def test_a_controller_that_amplifies_the_heave_is_noted(tmp_path, capsys):
    """SMC+NGPC on its default rope output lets the payload drift (η < 0 here, as in
    `ahc simulate`); the sweep's closing lines name it."""
    sweep = {**SWEEP, "hs": [3.0], "delay": [0.0], "controllers": ["smc+ngpc"], "n_members": 2}
    sweep["reference"] = False  # and without the uncontrolled reference: no amplification
    assert (
        cli.main(["sweep", str(_write(tmp_path, sweep, t_final=5.0)), "--out", str(tmp_path / "o")])
        == 0
    )
    rows = list(csv.DictReader((tmp_path / "o" / "cells.csv").open()))
    assert float(rows[0]["eff_mean"]) < 0
    log = capsys.readouterr().out
    note = [ln for ln in log.splitlines() if "efficiency < 0" in ln]
    assert len(note) == 1 and "smc+ngpc" in note[0] and "output = 'rope'" in note[0]
    assert rows[0]["dl_amp_p95"] == rows[0]["amplified_frac"] == "nan"
    assert not list((tmp_path / "o" / "cells").glob("reference_*")) and "uncontrolled" not in log


def test_a_loop_unstable_with_its_delay_is_noted_in_a_sweep(tmp_path, capsys):
    """The case of test_cli's unstable loop (SMC without prediction, JONSWAP Hs 2 m / Tp 8 s,
    bounded by tanh switching, status ok) in a sweep over the delay: with 0.5 s every member's
    rms rope extension is many times the uncontrolled plant's, without delay far below it, and
    the closing note names the controller and the worst cell."""
    sweep = {**SWEEP, "hs": [2.0], "delay": [0.0, 0.5], "controllers": ["smc"], "n_members": 2}
    out = tmp_path / "o"
    assert cli.main(["sweep", str(_write(tmp_path, sweep, t_final=20.0)), "--out", str(out)]) == 0
    rows = {float(r["delay_s"]): r for r in csv.DictReader((out / "cells.csv").open())}
    assert rows[0.5]["failed_frac"] == "0" and float(rows[0.5]["amplified_frac"]) == 1.0
    assert float(rows[0.5]["dl_amp_p95"]) > 10
    assert float(rows[0.0]["amplified_frac"]) == 0.0 and float(rows[0.0]["dl_amp_p95"]) < 0.1
    note = [ln for ln in capsys.readouterr().out.splitlines() if "uncontrolled" in ln]
    assert len(note) == 1 and "smc: 100.0 % of the members at Hs 2 Tp 8 delay 0.5 s" in note[0]
    # the member it names, run again with its trajectory (as `ahc simulate` would): the same rms
    # Δl as in the sweep, and simulate's note on a loop oscillating by itself
    worst = int(rows[0.5]["dl_amp_worst_member"])
    assert f"--member 1,{worst}" in note[0]
    argv = ["sweep", str(tmp_path / "sweep.toml"), "--out", str(out)]
    assert cli.main([*argv, "--member", f"1,{worst}"]) == 0
    log = capsys.readouterr().out
    m = json.loads((out / f"member_0001_{worst:04d}" / "metrics.json").read_text())
    cell = np.load(out / "cells" / "cell_0001.npz")["rms_rope_extension"][worst]
    ref = np.load(out / "cells" / "reference_0000.npz")["rms_rope_extension"][worst]
    assert m["rms_rope_extension"] == pytest.approx(float(cell), rel=1e-9)
    assert m["rope_extension_amplification"] == pytest.approx(float(cell / ref), rel=1e-6)
    assert m["sweep_member"] == worst and "oscillates by itself" in log
    for bad, needle in (("1", "give CELL,MEMBER"), ("2,0", "cells 0-1 and members 0-1")):
        assert cli.main([*argv, "--member", bad]) == 2
        assert needle in capsys.readouterr().err


def test_a_plant_spread_gives_each_member_its_own_plant(tmp_path, capsys):
    """``[sweep] plant_spread``: each member on a true plant drawn about the plant set (the same
    one in the reference run), the controller's model the set itself; a member equals a single
    run on its drawn plant under the nominal model (and not one whose model is that plant), and
    ``--member`` runs it again."""
    from ahc_jax import rollout as ro
    from sweeps import engine

    spread = {"winch_gain": 0.3, "equivalent_mass": 0.2}
    # a law that uses its model (the equivalent control and the Smith predictor)
    smc = {"type": "smc", "output": "payload", "predict": "harmonic", "name": "smc"}
    sweep = {**SWEEP, "hs": [3.0], "controllers": [smc], "n_members": 3}
    out = tmp_path / "o"
    cfg = _write(tmp_path, {**sweep, "plant_spread": spread})
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    cell = np.load(out / "cells" / "cell_0000.npz")
    ref = np.load(out / "cells" / "reference_0000.npz")
    gains, masses = cell["plant_winch_gain"], cell["plant_equivalent_mass"]
    np.testing.assert_array_equal(ref["plant_winch_gain"], gains)
    assert np.all(np.abs(gains - 1.0) <= 0.3) and len(set(gains.tolist())) == 3
    assert np.all(np.abs(masses / 3.8e3 - 1.0) <= 0.2) and len(set(masses.tolist())) == 3
    sc = scn.load(cfg)
    csc = sw.cell_scenario(sc, sw.parse(sc), sw.cells(sw.parse(sc))[0])
    b = scn.build(csc, record=False)
    _, grid, amp = scn.synthesis(csc)
    for i, key in enumerate(jax.vmap(jax.random.wrap_key_data)(jnp.asarray(sw.member_keys(0, 3)))):
        wave, noise = engine.member_inputs(key, scn.sea_state(csc), grid, amp)
        drawn = b.plant._replace(
            winch_gain=jnp.asarray(gains[i]), equivalent_mass=jnp.asarray(masses[i])
        )
        args = (b.controller, b.spec, drawn, b.ctrl_params, wave, b.sensors, b.window, noise)
        nominal_model = ro.simulate(*args, b.plant).metrics["rms_rope_extension"]
        known = ro.simulate(*args, drawn).metrics["rms_rope_extension"]
        got = cell["rms_rope_extension"][i]
        assert float(nominal_model) == pytest.approx(float(got), rel=1e-9)
        assert abs(float(known) / float(got) - 1) > 1e-6
    assert cli.main(["sweep", str(cfg), "--out", str(out), "--member", "0,2"]) == 0
    m = json.loads((out / "member_0000_0002" / "metrics.json").read_text())
    assert m["plant_winch_gain"] == pytest.approx(float(gains[2]), rel=1e-12)
    assert m["rms_rope_extension"] == pytest.approx(float(cell["rms_rope_extension"][2]), rel=1e-9)
    capsys.readouterr()


def test_a_channel_with_its_own_delay_is_named_when_the_delay_is_swept():
    """[sweep] delay sets [sensors] delay; a delay_<group> key keeps its channel's delay in
    every cell (as in one run), and the sweep says so before it starts."""
    sens = {"delay": 1.0, "delay_winch": 0.0, "delay_crane": 0.5}
    sc = scn.Scenario("s", {"wave": JS, "sensors": sens, "sweep": {**SWEEP, "delay": [0.1, 1.0]}})
    line = sw.fixed_channels_note(sc)
    assert line is not None and "delay_winch = 0 s, delay_crane = 0.5 s" in line
    cell = {"hs": 2.0, "tp": 8.0, "gamma": "dnv", "delay_s": 0.1, "controller": 0, "plant_set": 0}
    d = scn.delays(sw.cell_scenario(sc, sw.parse(sc), cell))
    assert d == {"payload": 0.1, "rope": 0.1, "winch": 0.0, "crane": 0.5}
    unswept = {k: v for k, v in SWEEP.items() if k != "delay"}
    no_sweep = scn.Scenario("s", {"wave": JS, "sensors": sens, "sweep": unswept})
    uniform = scn.Scenario("s", {"wave": JS, "sensors": {"delay": 1.0}, "sweep": sc.raw["sweep"]})
    assert sw.fixed_channels_note(no_sweep) is None
    assert sw.fixed_channels_note(uniform) is None


def test_summarise_counts_failures_as_failing():
    m = {k: np.array([0.1, 0.3, 0.2, 0.0]) for k in sw.KEEP}
    m["compensation_efficiency"] = np.array([0.9, 0.8, 0.7, 0.0])
    m["slack_fraction"] = np.array([0.0, 0.1, 0.0, 0.0])
    m["status"] = np.array([0, 0, 0, 2])
    crit = {"metric": "max_abs_payload_heave", "limit": 0.25, "probability": 0.5, "op": "<="}
    s = sw.summarise(m, crit)
    assert s["p_criterion"] == pytest.approx(0.5)  # 0.1, 0.2 pass; 0.3 and the failed one do not
    assert s["pass"] and s["failed_frac"] == 0.25 and s["slack_prob"] == 0.5
    assert s["eff_mean"] == pytest.approx(0.8) and s["eff_p05"] == -np.inf
    assert s["max_z_p95"] == np.inf
    assert np.isnan(s["dl_amp_p95"]) and np.isnan(s["amplified_frac"])  # no reference run
    assert np.isnan(s["startup_slack_prob"])  # no start-up metrics: the window is the run
    s2 = sw.summarise({**m, sw.STARTUP_SLACK: np.array([0.0, 0.0, 0.2, 0.0])}, crit)
    assert s2["startup_slack_prob"] == 0.5  # one slack, and the failed one
    # against the uncontrolled plant's rms Δl: 0.5x, 3x, 1x; the failed member counts amplified
    m["rms_rope_extension"] = np.array([0.1, 0.3, 0.2, 0.0])
    s = sw.summarise(m, crit, reference=np.array([0.2, 0.1, 0.2, 0.1]))
    assert s["amplified_frac"] == 0.5 and s["dl_amp_p95"] == np.inf
    s = sw.summarise({**m, "status": np.zeros(4)}, crit, reference=np.array([0.2, 0.1, 0.2, 0.1]))
    assert s["amplified_frac"] == 0.25 and s["dl_amp_p95"] == pytest.approx(3.0)


def test_sweep_counts_the_start_ups_slack_rope(tmp_path, capsys):
    """With the window from t_eval_start > 0 a cell also gives startup_slack_prob, the share
    of members whose rope went slack before it, and the sweep's closing note names the
    controller: the same share as slack_prob of a window over that start-up alone
    (t_eval_end). The FIR Tp 9 s taps with their blend start slacken the rope at start-up; with
    the sea grown from still water over the start-up (``[wave] ramp_s``) none does."""
    sweep = {
        **SWEEP,
        "hs": [3.0],
        "tp": [9.0],
        "delay": [1.0],
        "controllers": [{"name": "fir-blend", "tuned": "fir-js9-delay"}],
        "n_members": 8,
        "chunk": 8,
    }
    got = {}
    runs = (
        ("after", {"t_eval_start": 3.0}, JS),
        ("before", {"t_eval_end": 3.0}, JS),
        ("ramped", {"t_eval_start": 3.0}, {**JS, "ramp_s": 3.0}),
    )
    for name, sim, wave in runs:
        cfg = tmp_path / f"{name}.toml"
        raw = {"wave": wave, "sensors": {"delay": 1.0}, "controller": {"type": "feedforward"}}
        cfg.write_text(toml_dumps({**raw, "sim": {"t_final": 5.0, **sim}, "sweep": sweep}))
        capsys.readouterr()
        assert cli.main(["sweep", str(cfg), "--out", str(tmp_path / name)]) == 0
        got[name] = next(csv.DictReader((tmp_path / name / "cells.csv").open()))
        got[name]["log"] = capsys.readouterr().out
    share = float(got["after"]["startup_slack_prob"])
    assert share > 0.5 and share == float(got["before"]["slack_prob"])
    assert np.isnan(float(got["before"]["startup_slack_prob"]))  # its window is the start-up
    note = [ln for ln in got["after"]["log"].splitlines() if "before [sim] t_eval_start" in ln]
    assert len(note) == 1 and f"fir-blend: {io.percent(share)} % of the members" in note[0]
    assert "before [sim] t_eval_start" not in got["before"]["log"]
    assert float(got["ramped"]["startup_slack_prob"]) == 0.0
    assert "before [sim] t_eval_start" not in got["ramped"]["log"]
    # one member run again (--member) reports its own start-up slack, as the sweep counted it
    per_member = np.load(tmp_path / "after" / "cells" / "cell_0000.npz")["startup_slack_fraction"]
    mi = int(np.argmax(per_member))
    argv = ["sweep", str(tmp_path / "after.toml"), "--out", str(tmp_path / "after")]
    assert cli.main([*argv, "--member", f"0,{mi}"]) == 0
    m = json.loads((tmp_path / "after" / f"member_0000_{mi:04d}" / "metrics.json").read_text())
    assert m["startup_slack_fraction"] == pytest.approx(float(per_member[mi]), rel=1e-9)
    assert "before [sim] t_eval_start = 3 s" in capsys.readouterr().out


@pytest.mark.parametrize(
    "sweep, wave, needle",
    [
        ({**SWEEP, "hz": [1.0]}, JS, "[sweep] unknown key 'hz'"),
        (
            SWEEP,
            {"type": "regular", "amplitudes": [0.5], "omegas": [5.0]},
            "[wave] type = 'regular'",
        ),
        (
            {**SWEEP, "criterion": {"metric": "foo", "limit": 1.0}},
            JS,
            "[sweep] criterion.metric = 'foo'",
        ),
        ({**SWEEP, "hs": [-1.0]}, JS, "[sweep] hs = -1.0: must be > 0"),
        ({**SWEEP, "reference": "yes"}, JS, "[sweep] reference = 'yes': must be true or false"),
        ({**SWEEP, "controllers": ["smx"]}, JS, "[sweep] controllers: 'smx'"),
        ({**SWEEP, "gamma": [0.5]}, JS, "[sweep] gamma = 0.5: must be >= 1"),
        (
            {**SWEEP, "plant_sets": [{"name": "a"}, {"name": "a", "equivalent_mass": 1e4}]},
            JS,
            "[sweep] plant_sets: names ['a', 'a'] repeat",
        ),
        (
            {**SWEEP, "plant_spread": {"winch_speed": 0.1}},
            JS,
            "[sweep] plant_spread: 'winch_speed' is not a plant parameter",
        ),
        (
            {**SWEEP, "plant_spread": {"winch_gain": 1.0}},
            JS,
            "[sweep] plant_spread.winch_gain = 1.0: a relative half-width must be below 1",
        ),
        ({**SWEEP, "plant_spread": 0.1}, JS, "[sweep] plant_spread = 0.1: a table"),
        # these swept no cells (and wrote an empty cells.csv) or read "smc" letter by letter
        ({**SWEEP, "controllers": []}, JS, "[sweep] controllers = []: must be a non-empty list"),
        ({**SWEEP, "controllers": "smc"}, JS, "[sweep] controllers = 'smc': must be a non-empty"),
        ({**SWEEP, "plant_sets": []}, JS, "[sweep] plant_sets = []: must be a non-empty list"),
        # a value given twice ran its cells twice (and drew them over each other)
        ({**SWEEP, "hs": [1.0, 2.0, 1.0]}, JS, "[sweep] hs = [1.0, 2.0, 1.0]: 1.0 repeats"),
        ({**SWEEP, "delay": [1, 1.0]}, JS, "[sweep] delay = [1, 1.0]: 1.0 repeats"),
        ({**SWEEP, "gamma": ["dnv", "dnv"]}, JS, "[sweep] gamma = ['dnv', 'dnv']: 'dnv' repeats"),
        (
            {**SWEEP, "controllers": ["pd", {"type": "pd"}]},
            JS,
            "[sweep] controllers: labels ['pd', 'pd'] repeat; give each table its own name",
        ),
    ],
)
def test_bad_sweep_input_one_line(tmp_path, capsys, sweep, wave, needle):
    cfg = _write(tmp_path, sweep, wave)
    rc = cli.main(["sweep", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and needle in err and "\n" not in err
    assert not (tmp_path / "o" / "cells.csv").exists()


def test_a_cell_that_cannot_run_is_named_by_its_grid_values(tmp_path, capsys):
    """A cell whose grid value makes its scenario invalid (here a swept delay that is not a
    whole number of control periods) is refused before anything runs, named by its cell."""
    cfg = _write(tmp_path, {**SWEEP, "delay": [1.0, 0.015], "controllers": [SMC_HARMONIC]})
    rc = cli.main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--set", PERIOD])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err, err
    assert err.startswith("ahc sweep: error: [sweep] the cell Hs 2 Tp 8 delay 0.015 s, smc: ")
    assert "must be a whole number of [sim] control_period = 0.01 s" in err
    assert not (tmp_path / "o" / "cells.csv").exists()


SMC_HARMONIC = {"name": "smc", "type": "smc", "output": "payload", "predict": "harmonic"}
PERIOD = "sim.control_period=0.01"


SHARD_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    import ahc_jax
    from ahc_jax import scenario as scn
    from sweeps.engine import make_runner, member_keys, run_members
    sc = scn.load(sys.argv[1])
    b = scn.build(sc, record=False)
    keys = member_keys(0, 6)
    sea = scn.sea_state(sc)
    one = run_members(make_runner(sc, jax.devices()[:1]), b.plant, b.ctrl_params, sea, keys, 4)
    two = run_members(make_runner(sc, jax.devices()), b.plant, b.ctrl_params, sea, keys, 4)
    same = all(np.array_equal(one[k], two[k]) for k in one)
    close = all(np.allclose(one[k], two[k], rtol=1e-12, atol=0) for k in one)
    print(json.dumps({"devices": len(jax.devices()), "same": same, "close": close,
                      "eta": one["compensation_efficiency"].tolist()}))
    """
)


def test_two_devices_give_the_same_results_as_one(tmp_path):
    cfg = _write(tmp_path)
    script = tmp_path / "shard.py"
    script.write_text(SHARD_SCRIPT)
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
        "JAX_PLATFORMS": "cpu",
    }
    r = subprocess.run(
        [sys.executable, str(script), str(cfg)], capture_output=True, text=True, env=env
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["close"], out
    assert len(out["eta"]) == 6 and all(np.isfinite(out["eta"]))


def test_sensitivities_match_finite_differences():
    raw = {
        "plant": {"preset": "thesis"},
        "wave": JS,
        "sensors": {"delay": 0.3005},  # half a step: the delay derivative is two-sided
        "controller": {"type": "feedforward"},
        "sim": {"t_final": 4.0},
    }
    sc = scn.Scenario("s", raw)
    scn.validate(sc)
    names = ["equivalent_mass", "rope_damping", "winch_time_constant", "drag_coefficient", "delay"]
    res = sn.sensitivity(sc, "rms_payload_heave", names, n_members=3)
    f, names2, nominal, _, members = sn.make_function(sc, "rms_payload_heave", names, 3)
    ensemble = members()
    g = jax.jit(lambda s, waves, keys: f(s, waves, keys)[0])
    h = 1e-4
    for i, n in enumerate(names2):
        e = jnp.zeros(len(names2)).at[i].set(h)
        fd = (float(g(1 + e, *ensemble)) - float(g(1 - e, *ensemble))) / (2 * h) / nominal[i]
        d = res["sensitivity"][n]["derivative"]
        assert d == pytest.approx(fd, rel=0.01, abs=1e-12), n
        assert res["sensitivity"][n]["elasticity"] == pytest.approx(
            d * nominal[i] / res["metric_value"]
        )
    assert all(abs(v["derivative"]) > 0 for v in res["sensitivity"].values())
    # in chunks of 2 (the second padded with a weightless copy): the same mean and derivatives
    chunked = sn.sensitivity(sc, "rms_payload_heave", names, n_members=3, chunk=2)
    assert chunked["metric_value"] == pytest.approx(res["metric_value"], rel=1e-13)
    for n in names:
        got, want = chunked["sensitivity"][n]["derivative"], res["sensitivity"][n]["derivative"]
        assert got == pytest.approx(want, rel=1e-12), n


def test_sensitivity_to_the_delay_keeps_a_held_reading_held():
    """A rope reading fresher than the delay the Smith predictor compensates is held to it
    (Controller.reading_delays): the sensitivity's run is the simulated one, and its delay
    derivative, the other channels' half a step off whole steps, matches finite differences."""
    from ahc_jax import simulate_cmd as simc

    raw = {
        "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
        "sensors": {"delay": 1.0005, "delay_rope": 0.5},
        "controller": {"type": "smc", "output": "payload", "predict": "harmonic"},
        "sim": {"t_final": 6.0, "t_eval_start": 3.0},
    }
    sc = scn.Scenario("held", raw)
    scn.validate(sc)
    key = "rms_rope_extension"
    b, sim = simc.run_scenario(sc)
    res = sn.sensitivity(sc, key, ["delay"], n_members=1)
    assert res["metric_value"] == pytest.approx(float(sim.metrics[key]), rel=1e-9)
    assert res["held_readings"] == {"rope": {"sensor_s": 0.5, "read_s": 1.0}}
    f, _, nominal, _, members = sn.make_function(sc, key, ["delay"], 1)
    g = jax.jit(lambda s, waves, keys: f(s, waves, keys)[0])
    h = 1e-5
    fd = (float(g(jnp.ones(1) + h, *members())) - float(g(jnp.ones(1) - h, *members()))) / 2 / h
    d = res["sensitivity"]["delay"]["derivative"]
    assert d == pytest.approx(fd / nominal[0], rel=0.01) and d != 0


def _captured_constants(lower, threshold: int) -> bool:
    """Whether lowering ``lower()`` warns of more than ``threshold`` bytes of captured
    constants (JAX's own check)."""
    old = jax.config.jax_captured_constants_warn_bytes
    jax.config.update("jax_captured_constants_warn_bytes", threshold)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            lower()
    finally:
        jax.config.update("jax_captured_constants_warn_bytes", old)
    return any("constants were captured" in str(w.message) for w in caught)


def test_sensitivity_passes_its_ensemble_not_constants():
    """The ensemble is an argument of the compiled derivative: closed over, it was baked into
    the program (1.97 TB of constants, and XLA aborted, at 10⁷ members of 100 s)."""
    from optimize.objective import value_and_grad

    raw = {"plant": {"preset": "thesis"}, "wave": JS, "sim": {"t_final": 20.0}}
    sc = scn.Scenario("s", {**raw, "controller": {"type": "feedforward"}})
    scn.validate(sc)
    f, names, _, _, members = sn.make_function(sc, "rms_payload_heave", ["winch_gain"], 16)
    ensemble = members()
    nbytes = sum(x.nbytes for x in jax.tree.leaves(ensemble[0]))
    assert nbytes > 1e5
    run = lambda: sn.sensitivity(sc, "rms_payload_heave", ["winch_gain"], n_members=16)  # noqa: E731
    assert not _captured_constants(run, nbytes // 4)
    # the check sees the ensemble when it is closed over
    closed = value_and_grad(lambda s: f(s, *ensemble), "forward")
    assert _captured_constants(lambda: jax.jit(closed).lower(jnp.ones(1)), nbytes // 4)


def test_sensitivity_cli_and_bad_param(tmp_path, capsys):
    out = tmp_path / "s"
    args = [
        "sensitivity",
        "thesis-w1",
        "--metric",
        "max_abs_rope_extension",
        "--params",
        "equivalent_mass,rope_damping",
        "--n-members",
        "1",
        "--out",
        str(out),
    ]
    assert cli.main(args) == 0
    d = json.loads((out / "sensitivity.json").read_text())
    assert set(d["sensitivity"]) == {"equivalent_mass", "rope_damping"}
    assert set(d["sensitivity"]["rope_damping"]) == {"value", "derivative", "elasticity"}
    # W1 uncontrolled: no run fails, the rope goes slack 38 % of the time (as `ahc simulate`
    # reports), and the linear rope pushes then
    assert d["failed_fraction"] == 0 and d["slack_fraction"] == pytest.approx(0.38, abs=0.01)
    assert len(d["warnings"]) == 1 and "the linear rope model lets it push" in d["warnings"][0]
    assert (out / "tornado.png").exists()
    assert "notes" not in d and "n_members_asked" not in d
    # W1 draws nothing: 4 members would be one run 4 times, so it runs once and says so
    # (before: 4 identical runs)
    capsys.readouterr()
    assert cli.main([*args[:-4], "--n-members", "4", "--out", str(tmp_path / "s4")]) == 0
    d4 = json.loads((tmp_path / "s4" / "sensitivity.json").read_text())
    assert (d4["n_members"], d4["n_members_asked"]) == (1, 4)
    assert d4["sensitivity"] == d["sensitivity"] and d4["metric_value"] == d["metric_value"]
    (note,) = d4["notes"]
    why = "[wave] type = 'regular' and no sensor noise: nothing is drawn"
    assert note == why + ", so the 4 members would be one run 4 times; run once"
    assert f"[sensitivity] note: {note}" in capsys.readouterr().out
    assert cli.main(["sensitivity", "thesis-w1", "--params", "mass", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--params: 'mass' is not a plant parameter" in err and "\n" not in err


def test_sensitivity_of_a_diverging_loop_is_warned_of(tmp_path, capsys):
    """SMC on the payload under the 1 s delay diverges (about t = 1 s, as `ahc simulate`
    reports): `ahc sensitivity` still writes its figures, of the runs before the failure, and
    warns in one line that every member failed; sensitivity.json holds the warning."""
    out = tmp_path / "s"
    argv = ["sensitivity", "jonswap-hs3-tp9", "--params", "winch_gain", "--n-members", "2"]
    argv += ["--set", "sim.t_final=3.0", "--set", "controller.type=smc"]
    assert cli.main([*argv, "--set", "controller.output=payload", "--out", str(out)]) == 0
    d = json.loads((out / "sensitivity.json").read_text())
    assert d["failed_fraction"] == 1.0 and "100 % of the 2 members failed" in d["warnings"][0]
    printed = [ln for ln in capsys.readouterr().out.splitlines() if "warning" in ln]
    assert printed == [f"[sensitivity] warning: {w}" for w in d["warnings"]]


def test_runner_is_shared_across_sea_states_unless_the_controller_is_designed_for_one():
    """Hs/Tp are data for a compiled runner — except for the Wiener predictor, whose table is
    built from the cell's spectrum (sharing it once ran the Tp 6 s predictor on Tp 9 s seas)."""
    keys = {}
    for pred in ("harmonic", "wiener"):
        raw = {
            "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0},
            "sensors": {"delay": 1.0},
            "controller": {"type": "smc", "output": "payload", "predict": pred},
            "sweep": {"hs": [3.0], "tp": [6.0, 9.0], "n_members": 2},
        }
        sc = scn.Scenario(pred, raw)
        cfg = sw.parse(sc)
        keys[pred] = {sw._runner_key(sw.cell_scenario(sc, cfg, c)) for c in sw.cells(cfg)}
    assert len(keys["harmonic"]) == 1 and len(keys["wiener"]) == 2


def test_shipped_configs_parse_and_build():
    """Every config shipped in sweeps/configs and optimize/configs is a valid scenario: each
    sweep cell builds (its controller, predictor tables and tap bases included), and each tune
    config's [tune] section and its parameter map are accepted."""
    from pathlib import Path

    from optimize import tune as tn
    from optimize.transforms import make_param_map

    root = Path(__file__).resolve().parents[1]
    sweeps = sorted((root / "sweeps" / "configs").glob("*.toml"))
    tunes = sorted((root / "optimize" / "configs").glob("*.toml"))
    assert len(sweeps) >= 3 and len(tunes) >= 4
    for path in sweeps:
        sc = scn.load(path)
        cfg = sw.parse(sc)
        seen = set()
        for cell in sw.cells(cfg):
            if cell["controller"] in seen:
                continue
            seen.add(cell["controller"])
            scn.build(sw.cell_scenario(sc, cfg, cell), record=False)
    for path in tunes:
        sc = scn.load(path)
        c = tn.TuneConfig.from_scenario(sc)
        b = scn.build(sc, record=False)
        assert make_param_map(b.controller, b.ctrl_params, c.params, c.bounds).size >= 4


def test_a_sea_that_breaks_is_marked_in_a_sweep(tmp_path, capsys):
    """Physics first: a grid cell steeper than DNV-RP-C205's limit (Hs 2 m at Tp 4 s) is run,
    but cells.csv marks it (steepness, breaking) and the closing note names it; Hs 1 m at
    Tp 4 s is within the limit."""
    sweep = {**SWEEP, "hs": [1.0, 2.0], "tp": [4.0], "controllers": ["none"], "n_members": 2}
    sweep["reference"] = False
    out = tmp_path / "o"
    assert cli.main(["sweep", str(_write(tmp_path, sweep, t_final=2.0)), "--out", str(out)]) == 0
    rows = {float(r["hs"]): r for r in csv.DictReader((out / "cells.csv").open())}
    assert rows[2.0]["breaking"] == "True" and rows[1.0]["breaking"] == "False"
    assert float(rows[2.0]["steepness"]) == pytest.approx(2 * np.pi * 2.0 / (9.81 * 16.0), 1e-5)
    note = [ln for ln in capsys.readouterr().out.splitlines() if "DNV-RP-C205" in ln]
    assert len(note) == 1 and "1 of the grid's 2 sea states is" in note[0]
    assert "Hs 2 Tp 4" in note[0] and "Hs 1 Tp 4" not in note[0]


def test_scatter_diagram_is_checked_and_weighs_the_cells(tmp_path):
    """`[sweep] scatter`: a bad diagram is refused with one line naming the row and value; the
    operability is the normalised weight on passing cells, per controller and delay, with the
    weight off the grid and on breaking seas reported."""
    from sweeps import scatter as sct

    def load(text):
        (tmp_path / "s.csv").write_text(text)
        return sct.load("s.csv", tmp_path)

    for text, needle in (
        ("hs,tp\n1,2\n", r"hs, tp, probability or hs, tz, probability \(got hs, tp\)"),
        ("", "got an empty file"),
        ("hs,tp,probability\n1,6\n", "row 2 has 2 values, not 3"),
        ("hs,tp,probability\n1,6,1\n2,6,-1\n", r"row 3: probability = '-1' is not a number >= 0"),
        ("hs,tp,probability\n0,6,1\n", r"row 2: hs = '0' is not a number > 0"),
        ("hs,tp,probability\n1,x,1\n", r"row 2: tp = 'x' is not a number > 0"),
        ("hs,tp,probability\n1,6,nan\n", "row 2: probability = 'nan'"),
        ("hs,tp,probability\n1,6,1\n1.0,6,2\n", "row 3: Hs 1 Tp 6 is listed twice"),
        ("hs,tz,probability\n1,6,1\n1.0,6,2\n", "row 3: Hs 1 Tz 6 is listed twice"),
        ("hs,tp,probability\n1,6,0\n", "its probabilities sum to 0"),
    ):
        with pytest.raises(scn.ScenarioError, match=needle):
            load(text)
    # the path as given, and as resolved (a relative one from the scenario file's folder)
    with pytest.raises(scn.ScenarioError) as e:
        sct.load("missing.csv", tmp_path)
    assert (
        str(e.value)
        == f"[sweep] scatter = 'missing.csv': no such file ({tmp_path.resolve()}/missing.csv)"
    )
    with pytest.raises(scn.ScenarioError, match="scatter_match = 'near'"):
        sct.load("s.csv", tmp_path, "near")
    # a spreadsheet's export: byte-order mark, CRLF, capitals and spaces in the header
    diagram = load("\ufeffHs, Tp ,probability\r\n2,6,1\r\n4,6,1\r\n2,8,2\r\n9,9,4\r\n")
    with pytest.raises(scn.ScenarioError, match="none of its sea states is within the grid"):
        sct.check_grid(diagram, [1.0], [6.0])
    sct.check_grid(diagram, [2.0], [6.0])
    rows = [
        {"controller": c, "plant_set": "nominal", "delay_s": d, "gamma": "dnv", "hs": h, "tp": t}
        | {"pass": ok, "breaking": h == 4.0}
        for c, d, h, t, ok in (
            ("a", 1.0, 2.0, 6.0, True),
            ("a", 1.0, 4.0, 6.0, True),
            ("a", 1.0, 2.0, 8.0, False),
            ("b", 0.1, 2.0, 6.0, False),
            ("b", 0.1, 4.0, 6.0, False),
            ("b", 0.1, 2.0, 8.0, True),
        )
    ]
    (a, b) = sct.operability(diagram, rows)
    assert (a["operability"], a["on_grid"], a["breaking"]) == pytest.approx((0.25, 0.5, 0.125))
    assert (b["operability"], b["on_grid"]) == pytest.approx((0.25, 0.5))
    lines = sct.summary(diagram, [a, b])
    assert "a, delay 1 s: 25.0 % of the time" in lines[0] and "b, delay 0.1 s: 25.0 %" in lines[1]
    assert "50.0 % of the scatter diagram's probability lies off the grid" in lines[2]
    assert "12.5 % of the scatter diagram's probability is on sea states steeper" in lines[3]
    assert not any("between the grid's nodes" in x for x in lines)
    # between the nodes ("corners", the default): a state passes only where every node around
    # it passes; "exact" counts it off the grid. Controller a: Hs 3 m at Tp 6 s lies between
    # Hs 2 and 4 (both pass), Hs 2 m at Tp 7 s between Tp 6 (pass) and 8 (fail)
    text = "hs,tp,probability\n3,6,1\n2,7,1\n2,6,2\n"
    for match, want in (("corners", (0.75, 1.0, 0.5)), ("exact", (0.5, 0.5, 0.0))):
        (tmp_path / "m.csv").write_text(text)
        mid = sct.load("m.csv", tmp_path, match)
        a = sct.operability(mid, rows)[0]
        assert (a["operability"], a["on_grid"], a["between_nodes"]) == pytest.approx(want)
    # drawn over the chart at the cells' index coordinates, between them by interpolation
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sweeps import sweep as sw

    fig, ax = plt.subplots()
    assert sw._draw_states(ax, mid, [2.0, 4.0], [6.0, 8.0], "dnv") == 3
    np.testing.assert_allclose(ax.collections[0].get_offsets(), [[0, 0.5], [0.5, 0], [0, 0]])
    assert sw._draw_states(ax, mid, [4.0, 5.0], [6.0, 8.0], "dnv") == 0
    plt.close(fig)
    assert (
        "50.0 % of the scatter diagram's probability lies between"
        in sct.summary(
            sct.load("m.csv", tmp_path), sct.operability(sct.load("m.csv", tmp_path), rows)
        )[-1]
    )
    # a diagram in Tz (DNV's form): each Tz becomes the Tp of the JONSWAP sea of the sweep's
    # γ, then judged the same way: Tz = 0.7104·6 s is Tp 6 s exactly for γ 1 (a node)
    tz6 = 6.0 * wv.tz_over_tp(1.0)
    (tmp_path / "z.csv").write_text(f"hs,tz,probability\n2,{tz6!r},1\n2,{tz6 * 7 / 6!r},1\n")
    zd = sct.load("z.csv", tmp_path)
    assert zd.tp(0, 1.0) == pytest.approx(6.0, rel=1e-12)
    assert zd.tp(1, 1.0) == pytest.approx(7.0, rel=1e-12)
    rows_g1 = [r | {"gamma": 1.0} for r in rows if r["controller"] == "a"]
    (z,) = sct.operability(zd, rows_g1)
    assert (z["operability"], z["on_grid"], z["between_nodes"]) == pytest.approx((0.5, 1, 0.5))
    assert any("the diagram gives Tz" in x for x in sct.summary(zd, [z]))
    # with DNV's γ, above 1 for this steep a sea, the peak is fuller and Tz nearer Tp
    g = float(wv.dnv_gamma(2.0, zd.tp(0, "dnv")))
    assert g > 1 and zd.tp(0, "dnv") < 6.0
    assert zd.tp(0, "dnv") == pytest.approx(tz6 / wv.tz_over_tp(g), rel=1e-9)


def test_a_bad_plant_set_is_named_as_its_sweep_key(tmp_path):
    """A plant set's unknown key or bad value is named as [sweep] plant_sets[i] with its name
    (it was named as [plant]'s, a section the file may not hold); and a cell keeps the
    scenario's [controller] module whatever controller it runs (the module is where a law of
    the user's own comes from)."""
    from sweeps import sweep as swp

    def parse(plant_sets, controller=None):
        sweep = {**SWEEP, "plant_sets": plant_sets}
        sc = scn.load(_write(tmp_path, sweep))
        if controller is not None:
            sc.raw["controller"] = controller
        return sc, swp.parse(sc)

    bad = [{"name": "nominal"}, {"name": "heavy", "equivalent_mas": 1.2e5}]
    with pytest.raises(scn.ScenarioError, match=r"^\[sweep\] plant_sets\[1\] \(name = 'heavy'\): "):
        parse(bad)
    bad = [{"name": "light", "equivalent_mass": -1.0}]
    with pytest.raises(
        scn.ScenarioError,
        match=r"^\[sweep\] plant_sets\[0\] \(name = 'light'\): equivalent_mass = -1.0: must be",
    ):
        parse(bad)
    (tmp_path / "laws.py").write_text("x = 1\n")
    sc, cfg = parse([{"name": "nominal"}], {"module": "laws.py", "type": "feedforward"})
    for cell in swp.cells(cfg):
        assert swp.cell_scenario(sc, cfg, cell).raw["controller"]["module"] == "laws.py"


def test_rope_output_note_names_only_the_laws_that_hold_the_rope(tmp_path):
    """The sweep's note on a negative compensation efficiency explains the rope output's drift
    only for the laws whose output is the rope extension (before, it was given for every law,
    the feedforward, which has no output, included)."""
    laws = ["feedforward", {"type": "smc", "name": "smc"}, {**SWEEP["controllers"][1]}]
    sc = scn.load(_write(tmp_path, {**SWEEP, "controllers": laws}))
    labels = ["feedforward", "smc", "pd-payload"]
    assert sw.rope_output_laws(sc, sw.parse(sc), labels) == ["smc"]
    assert sw.rope_output_laws(sc, sw.parse(sc), ["feedforward"]) == []


def test_sensitivity_refuses_a_count_metric():
    """--metric slack_fraction / saturation_fraction: counts of samples, whose derivative is
    zero almost everywhere, are one line naming their differentiable stand-in (before, every
    elasticity was reported as +0, as if the count did not depend on any parameter)."""
    sc = scn.load("thesis-w1", ["sim.t_final=1"])
    for metric, stand_in in (
        ("slack_fraction", "rms_slack_tension"),
        ("saturation_fraction", "rms_saturation_excess"),
    ):
        with pytest.raises(scn.ScenarioError, match=f"--metric {metric}: a count.*use {stand_in}"):
            sn.make_function(sc, metric)
    with pytest.raises(scn.ScenarioError) as e:
        sn.make_function(sc, "slack")
    assert "slack_fraction" not in str(e.value) and "min_tension" in str(e.value)
    # the list names every metric it takes, the extra ones too (before: SPEC §7's alone)
    assert "max_winch_speed" in str(e.value) and "rms_slack_tension" in str(e.value)


def test_sensitivity_of_a_zero_metric_says_its_elasticities_are_undefined(tmp_path, capsys):
    """A metric that is 0 at the nominal point (max_winch_speed with no law) has no
    elasticity d ln M / d ln p: the summary line says so (before: a TypeError traceback after
    sensitivity.json was written)."""
    out = tmp_path / "s"
    args = ["sensitivity", "thesis-w1", "--metric", "max_winch_speed", "--params"]
    args += ["winch_gain", "--n-members", "1", "--set", "sim.t_final=1", "--out", str(out)]
    assert cli.main(args) == 0
    assert "elasticities undefined (the metric is 0)" in capsys.readouterr().out
    d = json.loads((out / "sensitivity.json").read_text())
    assert d["sensitivity"]["winch_gain"]["elasticity"] is None and (out / "tornado.png").exists()
