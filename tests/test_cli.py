"""`ahc simulate` contract (SPEC §9), the thesis's uncontrolled figure, bad input."""

import hashlib
import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from helpers import readme_python_block

from ahc_jax import cli
from ahc_jax import outputs as io
from ahc_jax import scenario as scn

METRIC_KEYS = [
    "max_abs_rope_extension",
    "rms_rope_extension",
    "max_abs_payload_heave",
    "rms_payload_heave",
    "compensation_efficiency",
    "min_tension",
    "slack_fraction",
    "max_abs_u",
    "rms_u",
    "chattering_index",
    "status",
]


def test_simulate_thesis_w1_uncontrolled(tmp_path):
    assert cli.main(["simulate", "thesis-w1", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    for k in METRIC_KEYS:
        assert k in m
    # thesis Fig. 4.4: 0.58 m; the assumed parameters give about 0.572 m
    assert m["max_abs_rope_extension"] == pytest.approx(0.58, rel=0.05)
    assert m["max_abs_rope_extension"] == pytest.approx(0.572, abs=0.002)
    # the linear rope pushes: it goes slack for a good part of every wave, and the tool says so
    assert m["slack_fraction"] > 0.2 and m["min_tension"] < 0 and m["slack_rope"] is True
    assert m["status"] == "ok"
    assert m["meta"]["config"]["wave"]["omegas"] == [5.0]
    assert "jax" in m["meta"]["versions"]
    tr = np.load(tmp_path / "trajectory.npz")
    n = 100_000
    assert tr["t"].shape == (n,) and tr["x"].shape == (n, 4) and tr["u"].shape == (n,)
    assert tr["w"].shape == (n, 3) and tr["z"].shape == (n,) and tr["tension"].shape == (n,)
    assert tr["t"][0] == 0 and np.all(tr["x"][0] == 0)
    np.testing.assert_allclose(tr["z"], tr["x"][:, 2] + tr["x"][:, 0] + tr["w"][:, 0], atol=1e-12)
    assert (tmp_path / "plot.png").stat().st_size > 1000


def _toml(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


BAD = [
    ("[plant]\nyoungs_modulos = 1.0\n", "youngs_modulos"),
    ("[plant]\nequivalent_mass = -3.0\n", "equivalent_mass"),
    ("[sim]\ndt = 0.05\n", "dt"),
    ("[sensors]\ndelay = 0.0105\ninterpolate = false\n", "delay_payload"),
    ("[sensors]\ndelay = -1.0\n", "delay"),
    ('[wave]\ntype = "record"\npath = "rec.csv"\n', "w at row 3 (line 4 of the file"),
    ('[wave]\ntype = "record"\npath = "empty.csv"\n', "path = 'empty.csv': cannot read"),
    ('[wave]\ntype = "record"\npath = "wide.csv"\n', "got 3 columns instead of 2"),
    ('[wave]\ntype = "record"\npath = "mm.csv"\n', "w = 1500 m at row 3"),
    (
        '[wave]\ntype = "record"\npath = "nohdr.csv"\n',
        "no column named t or w: the first line, '0,0', must be a header naming them",
    ),
    ('[wave]\ntype = "tsunami"\n', "type"),
    ('[wave]\ntype = "jonswap"\nrao = { omega_n = 0.8, zta = 0.2 }\n', "rao: unknown key 'zta'"),
    ("[wave]\nramp_s = -2.0\n", "[wave] ramp_s"),
    ("[wave]\nramp_s = 200.0\n", "[wave] ramp_s = 200: longer than sim.t_final = 100"),
    ('[controller]\ntype = "pd"\nkp = "fast"\n', "kp"),
    ('[controller]\ntype = "pid"\n', "type"),
    ('[controller]\ntype = "smc+ngpc"\nswitching = "sign"\n', "switching = 'sign'"),
    ('[controller]\ntype = "ngpc"\norder = -1\n', "order = -1: must be an integer >= 0"),
    (
        '[controller]\ntype = "smc"\npredict = "harmonic"\nforget_s = 0.0\n',
        "forget_s = 0.0: must be",
    ),
    ('[controller]\ntype = "smc+ngpc"\norder = 1.5\n', "order = 1.5: must be an integer >= 0"),
    ("[bogus]\nx = 1\n", "bogus"),
    (
        '[wave]\ntype = "record"\npath = "ok.csv"\n[sensors]\ndelay = 1.0\n'
        '[controller]\ntype = "smc"\npredict = "wiener"\n',
        "predict",
    ),
    ('[controller]\ntype = "smc"\npredict = "wiener"\nsample_s = 0.0\n', "sample_s"),
    (
        '[wave]\ntype = "record"\npath = "ok.csv"\n[controller]\ntype = "fir"\ntaps = "wiener"\n',
        "taps",
    ),
    ('[controller]\ntype = "fir"\nsample_s = 0.0105\n', "sample_s"),
    ('[wave]\ntype = "record"\npath = "ok.csv"\nnode_dt = 0.0\n', "[wave] node_dt = 0.0"),
    ('[wave]\ntype = "record"\npath = "ok.csv"\nnode_dt = 1e3\n', "node_dt = 1000 s covers 0 s"),
    ('[controller]\ntuned = "nope"\n', "tuned"),
    ('[controller]\ntype = "pd"\ntuned = "fir-js9-delay"\n', "type"),
    ("[sim]\nt_final = 1e9\n", "t_final"),  # a record that cannot fit in memory
    ("[sim]\nt_final = 20.0\nt_eval_start = 5.0\nt_eval_end = 5.0\n", "t_eval_end"),
    ("[sim]\nblock = 7.5\n", "block"),
    (
        '[sensors]\ndelay = 0.015\n[controller]\ntype = "smc"\npredict = "harmonic"\n'
        "[sim]\ncontrol_period = 0.01\n",
        "[sensors]: the rope and winch readings' delay, 0.015 s, is what predict = 'harmonic' "
        "compensates, and must be a whole number of [sim] control_period = 0.01 s",
    ),
    ("[model]\nwinch_speed = 1.0\n", "[model] winch_speed"),
    ("[model]\nequivalent_mass = -1.0\n", "[model] equivalent_mass"),
    ('extends = "base.toml"\n', "extends = 'base.toml' (in s.toml)"),
]


@pytest.mark.parametrize("text,key", BAD, ids=[k for _, k in BAD])
def test_bad_input_one_line_naming_the_key(tmp_path, text, key):
    (tmp_path / "rec.csv").write_text("t,w\n0,0\n0.1,0.1\n0.2,nan\n0.3,0.0\n0.4,0.1\n")
    (tmp_path / "ok.csv").write_text("t,w\n" + "".join(f"{i},{i % 2}\n" for i in range(200)))
    (tmp_path / "empty.csv").write_text("")  # numpy: a warning, then an IndexError
    (tmp_path / "wide.csv").write_text("t,w\n0,0\n1,1,5\n2,0\n3,1\n")  # numpy: two lines
    (tmp_path / "mm.csv").write_text("t,w\n0,0\n1,-800\n2,1500\n3,100\n")  # in mm
    (tmp_path / "nohdr.csv").write_text("0,0\n1,1\n2,0\n3,1\n4,0\n")  # no header line
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("precious")
    path = _toml(tmp_path, text)
    proc = subprocess.run(
        [sys.executable, "-m", "ahc_jax.cli", "simulate", path, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln]
    assert len(lines) == 1, proc.stderr
    assert key in lines[0] and "error" in lines[0]
    assert (out / "metrics.json").read_text() == "precious"  # nothing already written is lost


def test_scenario_overrides_and_builtins():
    for name in scn.BUILTIN:
        scn.load(name)
    with pytest.raises(scn.ScenarioError, match="no such file"):
        scn.load("nope.toml")


def test_extends_starts_a_scenario_from_another(tmp_path):
    """``extends``: the parent's sections key by key under the file's own, a chain followed,
    a [wave] or [controller] of another type replacing the parent's, a record's (and a sweep's
    scatter diagram's) path kept pointing at the parent's file; raw is the merged scenario,
    the same (to its digest) as the same scenario written out whole."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "rec.csv").write_text("t,w\n" + "".join(f"{i},{i % 2}\n" for i in range(200)))
    _toml(
        tmp_path,
        '[wave]\ntype = "record"\npath = "rec.csv"\n[controller]\ntype = "smc"\nlam = 2.0\n'
        "k = 0.1\n[sim]\nt_final = 20.0\n[tune]\nweights = { rms_u = 0.1, rms_saturation_excess = 1.0 }\n"
        '[sweep]\nscatter = "site.csv"\n',
        "base.toml",
    )
    _toml(tmp_path / "sub", 'extends = "../base.toml"\n[controller]\nlam = 3.0\n', "mid.toml")
    child = _toml(
        tmp_path,
        'extends = "sub/mid.toml"\n[sim]\ndt = 2e-3\n[tune]\nweights = { rms_u = 0.2 }\n',
        "child.toml",
    )
    sc = scn.load(child)
    assert "extends" not in sc.raw and sc.name == "child"
    assert sc.section("controller") == {"type": "smc", "lam": 3.0, "k": 0.1}
    assert sc.section("sim") == {"t_final": 20.0, "dt": 2e-3}
    assert sc.section("tune") == {"weights": {"rms_u": 0.2}}  # an inline table replaces whole
    assert sc.section("wave")["path"] == "rec.csv" and sc.base_dir == tmp_path.resolve()
    mid = scn.load(tmp_path / "sub" / "mid.toml")
    assert mid.section("wave")["path"] == os.path.join("..", "rec.csv")
    assert mid.section("sweep")["scatter"] == os.path.join("..", "site.csv")  # and a scatter's
    scn.make_wave(mid, check_only=True)  # the record is found from sub/ as well
    flat = _toml(tmp_path, io.toml_dumps(sc.raw), "flat.toml")
    assert scn.digest(scn.load(flat)) == scn.digest(sc)
    # another type starts the section afresh, the parent's keys belonging to the other type
    other = _toml(tmp_path, 'extends = "base.toml"\n[controller]\ntype = "pd"\n', "pd.toml")
    assert scn.load(other).section("controller") == {"type": "pd"}
    jw = _toml(tmp_path, 'extends = "thesis-w1"\n[wave]\ntype = "jonswap"\nhs = 2.0\n', "j.toml")
    assert scn.load(jw).section("wave") == {"type": "jonswap", "hs": 2.0}
    # ... and a gain set's type is its own: naming it keeps the set
    gs = _toml(tmp_path, '[controller]\ntuned = "smc-payload-wiener-js9-delay"\n', "gs.toml")
    child = _toml(tmp_path, f'extends = "{gs}"\n[controller]\ntype = "smc"\neta = 2.0\n', "c.toml")
    ctrl = scn.load(child).raw["controller"]
    assert ctrl == {"tuned": "smc-payload-wiener-js9-delay", "type": "smc", "eta": 2.0}
    # ... and another type than the set's starts afresh too, as does naming a gain set over a
    # table of gains (before, the parent's lam and k overrode the set's, silently)
    child = _toml(tmp_path, f'extends = "{gs}"\n[controller]\ntype = "pd"\n', "c2.toml")
    assert scn.load(child).section("controller") == {"type": "pd"}
    harmonic = "smc-payload-harmonic-js9-delay"
    sea = '[wave]\ntype = "jonswap"\n'
    child = _toml(
        tmp_path, f'extends = "base.toml"\n{sea}[controller]\ntuned = "{harmonic}"\n', "c3.toml"
    )
    assert scn.load(child).section("controller") == scn.expand_tuned({"tuned": harmonic}, "")
    sets = ["wave.type=jonswap", f"controller.tuned={harmonic}"]
    assert scn.load(tmp_path / "base.toml", sets).raw["controller"] == {"tuned": harmonic}


@pytest.mark.parametrize(
    "a,b,needle",
    [
        (
            'extends = "b.toml"\n',
            'extends = "a.toml"\n',
            "(in a.toml): a cycle (b.toml -> a.toml -> b.toml)",
        ),
        ("", 'extends = "b.toml"\n', "extends = 'b.toml' (in b.toml): a cycle (b.toml -> b.toml)"),
        ("", "extends = 3\n", "extends = 3 (in b.toml): must be a scenario file path"),
        ("", 'extends = ""\n', "extends = '' (in b.toml): must be"),
        ("", 'extends = "nope.toml"\n', "extends = 'nope.toml' (in b.toml): no such file"),
        ("[sim]\ndt = -1.0\n", 'extends = "a.toml"\n', "[sim] dt = -1.0: must be > 0"),
        ("[sim\n", 'extends = "a.toml"\n', "extends = 'a.toml' (in b.toml): invalid TOML"),
    ],
)
def test_bad_extends_one_line(tmp_path, a, b, needle):
    _toml(tmp_path, a, "a.toml")
    with pytest.raises(scn.ScenarioError) as e:
        scn.load(_toml(tmp_path, b, "b.toml"))
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_set_keys_on_the_command_line(tmp_path, monkeypatch):
    """``--set SECTION.KEY=VALUE``: TOML values (a bare word a string), later ones on top, a
    deeper key inside its table, another type starting the section afresh as ``extends``
    does, a relative path read from where the command runs; raw (and so every output's
    record) is the merged scenario, the same to its digest as the scenario written out whole;
    ahc simulate runs it and ahc tune reads its [tune] from it."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "rec.csv").write_text("t,w\n" + "".join(f"{i},{i % 2}\n" for i in range(200)))
    base = _toml(
        tmp_path / "sub",
        '[controller]\ntype = "smc"\nlam = 2.0\n[sim]\nt_final = 20.0\n'
        "[tune]\nweights = { rms_u = 0.1, rms_saturation_excess = 1.0 }\n",
        "base.toml",
    )
    monkeypatch.chdir(tmp_path)
    sets = [
        "controller.lam=3",
        "controller.switching=sat",
        "tune.weights.rms_u=0.5",
        "tune.params=['lam', 'k']",
        "sim.t_final = 1e1",
        "sim.t_final=12.5",
        "wave.type=record",
        "wave.path=rec.csv",
    ]
    sc = scn.load(base, sets)
    assert sc.section("controller") == {"type": "smc", "lam": 3, "switching": "sat"}
    assert sc.section("tune") == {
        "weights": {"rms_u": 0.5, "rms_saturation_excess": 1.0},
        "params": ["lam", "k"],
    }
    assert sc.section("sim") == {"t_final": 12.5}
    assert sc.section("wave")["path"] == os.path.join("..", "rec.csv")
    scn.make_wave(sc, check_only=True)  # found from the scenario's folder
    # a missing one is named as resolved, which is where the user typed it from
    with pytest.raises(scn.ScenarioError) as e:
        scn.load(base, ["wave.type=record", "wave.path=missing.csv"])
    assert str(e.value).endswith(f": no such file ({tmp_path.resolve() / 'missing.csv'})")
    flat = _toml(tmp_path / "sub", io.toml_dumps(sc.raw), "flat.toml")
    assert scn.digest(scn.load(flat)) == scn.digest(sc)
    assert scn.load(base, ["controller.type=pd"]).section("controller") == {"type": "pd"}
    from optimize.tune import TuneConfig

    tc = TuneConfig.from_scenario(scn.load(base, ["tune.seed=4", "tune.n_members=3"]))
    assert (tc.seed, tc.n_members) == (4, 3)
    argv = ["simulate", "thesis-w1", "--set", "sim.t_final=2", "--set", "controller.type=pd"]
    assert cli.main([*argv, "--out", str(tmp_path / "o")]) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["meta"]["config"]["sim"]["t_final"] == 2
    assert m["meta"]["config"]["controller"] == {"type": "pd"}
    assert np.load(tmp_path / "o" / "trajectory.npz")["t"].shape == (2000,)
    # --controller is recorded as what ran too (it had recorded the scenario's "none")
    argv = ["simulate", "thesis-w1", "--set", "sim.t_final=2", "--controller", "pd"]
    assert cli.main([*argv, "--out", str(tmp_path / "c")]) == 0
    m = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert m["meta"]["config"]["controller"] == {"type": "pd"} and m["max_abs_u"] > 0
    # and the --sets set that type's keys (before, they were checked against the scenario's
    # type = "none" and refused, or lost when --controller started the table afresh)
    argv = ["simulate", "thesis-w1", "--set", "sim.t_final=2", "--controller", "smc"]
    argv += ["--set", "controller.lam=3", "--set", "controller.predict=harmonic"]
    assert cli.main([*argv, "--out", str(tmp_path / "s")]) == 0
    m = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert m["meta"]["config"]["controller"] == {"type": "smc", "lam": 3, "predict": "harmonic"}


def test_unset_removes_a_key_the_file_sets(tmp_path, monkeypatch):
    """``--unset SECTION.KEY``: removes a key (a deeper one inside its table, or a section),
    in its turn among the ``--set``s as the command line gives them; a key that is not there
    is one line naming the table and what it has (before, a file's key could be replaced but
    not removed: no TOML value means "the default")."""
    base = _toml(
        tmp_path,
        '[controller]\ntype = "smc"\nlam = 2.0\nk = 0.3\n[sim]\nt_final = 20.0\n'
        '[tune]\nbaseline = "cma"\nweights = { rms_u = 0.1, rms_saturation_excess = 1.0 }\n',
    )
    U = scn.Unset
    sc = scn.load(base, [U("controller.lam"), U("tune.weights.rms_u"), U("tune.baseline")])
    assert sc.section("controller") == {"type": "smc", "k": 0.3}
    assert sc.section("tune") == {"weights": {"rms_saturation_excess": 1.0}}
    assert "sim" not in scn.load(base, [U("sim")]).raw
    # in turn: set after unset is set, unset after set is unset
    assert scn.load(base, [U("controller.k"), "controller.k=1"]).section("controller")["k"] == 1
    assert "k" not in scn.load(base, ["controller.k=1", U("controller.k")]).section("controller")
    for text, message in (
        ("controller.lamx", "[controller] has no key 'lamx' (it has k, lam, type)"),
        ("swep", "no section [swep] (it has controller, sim, tune)"),
        ("tune.weights.rms_x", "[tune] weights has no key 'rms_x' (it has rms_saturation_exc"),
        ("tune.baseline.x", "[tune] baseline = 'cma' is not a table"),
        ("tune.", "use SECTION.KEY"),
        ("tune.baseline=1", "use SECTION.KEY"),
    ):
        with pytest.raises(scn.ScenarioError) as e:
            scn.load(base, [U(text)])
        assert str(e.value).startswith(f"--unset '{text}': ") and message in str(e.value)
    # the command line: --set and --unset in the order given
    args = cli._parser().parse_args(
        ["simulate", base, "--set", "controller.k=1", "--unset", "controller.k", "--set", "a.b=2"]
    )
    assert args.set == ["controller.k=1", "controller.k", "a.b=2"]
    assert [type(a) is scn.Unset for a in args.set] == [False, True, False]


@pytest.mark.parametrize(
    "ctrl,other", [('type = "smc"\npredict = "fir"', "harmonic"), ('type = "fir"', "blend")]
)
def test_fir_start_wiener_needs_a_design_spectrum(tmp_path, ctrl, other):
    """fir_start = "wiener" on a recorded sea (no spectrum to design from): one line naming
    the setting and the way out, the controller's other start."""
    (tmp_path / "ok.csv").write_text("t,w\n" + "".join(f"{i},{i % 2}\n" for i in range(200)))
    text = (
        '[wave]\ntype = "record"\npath = "ok.csv"\n[sensors]\ndelay = 1.0\n'
        f'[controller]\n{ctrl}\nfir_start = "wiener"\n'
    )
    with pytest.raises(scn.ScenarioError) as e:
        scn.load(_toml(tmp_path, text))
    msg = str(e.value)
    assert msg.startswith("[controller] fir_start = 'wiener': needs a design spectrum"), msg
    assert msg.endswith(f"(use jonswap, pm or regular, or fir_start = '{other}')"), msg


def test_composite_mass_model():
    """M10: m_eq = m_p + m_a + ρ_r l0 / 3 under mass_model = "composite"; its keys are refused
    without it (they would be silently unused) and a payload needs a mass."""
    comp = {"payload_mass": 2000.0, "added_mass": 500.0, "rope_mass_per_length": 1.5}
    sc = scn.Scenario("s", {"plant": {"mass_model": "composite", **comp}})
    l0 = scn.plant_values(scn.Scenario("s", {}))["rope_length0"]
    assert scn.plant_values(sc)["equivalent_mass"] == pytest.approx(2500.0 + 1.5 * l0 / 3)
    with pytest.raises(scn.ScenarioError, match=r"\[plant\] payload_mass: only used with"):
        scn.plant_values(scn.Scenario("s", {"plant": {"payload_mass": 2000.0}}))
    bad = {"plant": {"mass_model": "composite", **comp, "payload_mass": 0.0}}
    with pytest.raises(scn.ScenarioError, match=r"payload_mass = 0.0: must be > 0"):
        scn.plant_values(scn.Scenario("s", bad))
    with pytest.raises(scn.ScenarioError, match="needs added_mass"):
        scn.plant_values(scn.Scenario("s", {"plant": {"mass_model": "composite"}}))


def test_delay_longer_than_the_run_is_reported(tmp_path, capsys):
    text = '[sensors]\ndelay = 0.5\ndelay_crane = 0.1\n[sim]\nt_final = 0.5\n[controller]\ntype = "pd"\n'
    assert cli.main(["simulate", _toml(tmp_path, text), "--out", str(tmp_path / "o")]) == 0
    note = [ln for ln in capsys.readouterr().out.splitlines() if "never arrive" in ln]
    assert len(note) == 1 and "payload 0.5 s" in note[0] and "crane" not in note[0]


def test_slack_rope_before_the_window_is_reported(tmp_path, capsys):
    """Physics first: a window from t_eval_start > 0 does not hide the start-up's slack rope.
    The FIR Tp 9 s taps with their blend start slacken it in the first seconds (in 95 % of
    prediction.toml's members); `ahc simulate` writes the fraction of the start-up with the
    rope slack, the same as the trajectory's, and says so. Grown over the start-up
    ([wave] ramp_s), the sea leaves the rope taut and nothing is said; grown too fast, the note
    says over how long."""
    base = (
        '[plant]\nmax_winch_speed = 4.0\n[wave]\ntype = "jonswap"\nseed = 1\n'
        "rao = { omega_n = 0.8, zeta = 0.2 }\n"
    )
    rest = (
        '[sensors]\ndelay = 1.0\n[controller]\ntuned = "fir-js9-delay"\n'
        "[sim]\nt_final = 10.0\nt_eval_start = 8.0\n"
    )
    got = {}
    for name, extra in (("plain", ""), ("ramped", "ramp_s = 8.0\n"), ("short", "ramp_s = 2.0\n")):
        path = _toml(tmp_path, base + extra + rest, f"{name}.toml")
        assert cli.main(["simulate", path, "--out", str(tmp_path / name)]) == 0
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        tr = np.load(tmp_path / name / "trajectory.npz")
        before = tr["t"] < 8.0
        assert m["startup_slack_fraction"] == pytest.approx(np.mean(tr["tension"][before] <= 0))
        got[name] = (m, capsys.readouterr().out)
    m, out = got["plain"]
    assert m["startup_slack_fraction"] > 0.1
    note = [ln for ln in out.splitlines() if "before [sim] t_eval_start = 8 s" in ln]
    assert len(note) == 1 and f"{100 * m['startup_slack_fraction']:.1f} %" in note[0]
    assert "ramp_s grows the sea from still water" in note[0]
    m, out = got["ramped"]
    assert m["startup_slack_fraction"] == 0.0 and "before [sim] t_eval_start" not in out
    # a ramp too short for this law: still slack, and the note says how long the ramp was
    m, out = got["short"]
    note = [ln for ln in out.splitlines() if "before [sim] t_eval_start = 8 s" in ln]
    assert m["startup_slack_fraction"] > 0 and "the sea grown over [wave] ramp_s = 2 s" in note[0]


def test_a_sea_steeper_than_dnvs_limit_is_reported(tmp_path, capsys):
    """Physics first: Hs 4 m at Tp 6 s is steeper than DNV-RP-C205 allows (it breaks); the run
    goes on (linear synthesis) but says so and records the steepness; Hs 3 m there is quiet."""
    for hs, breaks in ((4.0, True), (3.0, False)):
        text = f'[wave]\ntype = "jonswap"\nhs = {hs}\ntp = 6.0\n[sim]\nt_final = 1.0\n'
        out = tmp_path / f"hs{hs:g}"
        assert (
            cli.main(["simulate", _toml(tmp_path, text, f"hs{hs:g}.toml"), "--out", str(out)]) == 0
        )
        log = capsys.readouterr().out
        m = json.loads((out / "metrics.json").read_text())
        assert m["sea_steepness"] == pytest.approx(2 * np.pi * hs / (9.81 * 36.0))
        assert m["sea_steepness_limit"] == pytest.approx(1 / 15)
        note = [ln for ln in log.splitlines() if "DNV-RP-C205's limit" in ln]
        assert len(note) == int(breaks)
        if breaks:
            assert "Hs 4 m at Tp 6 s" in note[0] and "breaks" in note[0]
    # a regular wave has no sea state, so no steepness
    regular = _toml(tmp_path, "[sim]\nt_final = 1.0\n", "regular.toml")
    assert cli.main(["simulate", regular, "--out", str(tmp_path / "w1")]) == 0
    assert "sea_steepness" not in json.loads((tmp_path / "w1" / "metrics.json").read_text())


def test_a_law_that_amplifies_the_heave_is_reported(tmp_path, capsys):
    """Physics first: SMC+NGPC on its default output, the rope extension, holds Δl (constant
    tension) and lets the payload drift, so on a JONSWAP sea it heaves more than the crane tip
    (η < 0); `ahc simulate` says so and why. On output = "payload" it does not (η > 0.9)."""
    base = (
        '[wave]\ntype = "jonswap"\nhs = 3.0\ntp = 8.0\n[sensors]\ndelay = 0.0\n'
        '[sim]\nt_final = 20.0\n[controller]\ntype = "smc+ngpc"\n'
    )
    for output, negative in (("rope", True), ("payload", False)):
        out = tmp_path / output
        text = base + f'output = "{output}"\n'
        assert cli.main(["simulate", _toml(tmp_path, text), "--out", str(out)]) == 0
        eta = json.loads((out / "metrics.json").read_text())["compensation_efficiency"]
        note = [
            ln for ln in capsys.readouterr().out.splitlines() if "efficiency" in ln and "< 0" in ln
        ]
        assert (eta < 0) == negative and (eta > 0.9) != negative
        assert len(note) == int(negative)
        assert all("output = 'rope' holds the rope extension" in ln for ln in note)


@pytest.mark.parametrize(
    "table,needle",
    [
        ({"type": "smc", "k": -1.0}, r"\[controller\] k = -1.0: must be >= 0"),
        ({"type": "fl_pd", "poles": [1.0, -2.0]}, r"poles = \[1.0, -2.0\]: must be >= 0"),
        ({"type": "smc+ngpc", "horizon": 7.0}, r"horizon = 7.0: must be within \[0.01, 5\]"),
        ({"type": "smc+ngpc", "blend": 1.5}, r"blend = 1.5: must be within \[0, 1\]"),
        ({"type": "smc", "delay_steps": -5}, r"delay_steps = -5: must be an integer >= 0"),
        ({"type": "smc", "u_limit": -1.0}, r"u_limit = -1.0: must be > 0"),
        (
            {"type": "smc", "predict": "fir", "fir_blend_s": -0.5},
            r"^\[controller\] fir_blend_s = -0.5: must be >= 0$",
        ),
        ({"type": "smc", "fir_blend_s": "x"}, r"fir_blend_s = 'x': must be >= 0"),
        ({"type": "smc", "delay_steps": True}, r"delay_steps = true: must be an integer >= 0"),
        # a boolean gain ran as 1.0 (NumPy reads true as 1); shown as TOML writes it
        ({"type": "smc", "lam": True}, r"^\[controller\] lam = true: must be a number$"),
        ({"type": "fl_pd", "poles": [1.0, False]}, r"poles = \[1.0, false\]: must be a number"),
    ],
)
def test_gains_outside_their_domain_are_refused(table, needle):
    with pytest.raises(scn.ScenarioError, match=needle):
        scn.make_controller(scn.Scenario("s", {"controller": table}))
    # the domain's own edge and a sign-free leaf stay allowed
    scn.make_controller(scn.Scenario("s", {"controller": {"type": "feedforward", "k_pos": 0.0}}))
    ol = {"type": "open_loop", "amplitudes": [-0.1], "omegas": [1.0], "phases": [-1.0]}
    scn.make_controller(scn.Scenario("s", {"controller": ol}))


@pytest.mark.parametrize(
    "argv,needle",
    [
        (
            ["simulate", "thesis-w1", "--out", "{file}"],
            "--out '{file}': exists and is not a directory",
        ),
        (
            ["simulate", "thesis-w1", "--out", "{file}/sub/deeper"],
            "--out '{file}/sub/deeper': '{file}' exists and is not a directory",
        ),
        (["simulate", "{dir}", "--out", "{dir}/o"], "not a file"),
        (["bench", "--n-traj", "0"], "argument --n-traj: 0: must be finite and >= 1"),
        (["bench", "--t-final", "-1"], "argument --t-final: -1: must be finite and > 0"),
        (["bench", "--delay", "inf"], "argument --delay: inf: must be finite and >= 0"),
        (["bench", "--n-traj", "x"], "'x': not an integer"),
        (
            ["sensitivity", "thesis-w1", "--seed", "-1"],
            "argument --seed: -1: must be finite and >= 0",
        ),
        (["sensitivity", "thesis-w1", "--n-members", "0"], "--n-members: 0: must be finite"),
        (["sensitivity", "thesis-w1", "--params", "delay,delay"], "a name is empty or repeated"),
        (["sensitivity", "thesis-w1", "--params", ""], "--params '': a name is empty or repeated"),
        (["simulate", "thesis-w1", "--set", "sim.dt"], "--set 'sim.dt': use SECTION.KEY=VALUE"),
        (["tune", "thesis-w1", "--set", "=1"], "--set '=1': use SECTION.KEY=VALUE"),
        (["simulate", "thesis-w1", "--set", "sim.dtt=1"], "[sim] unknown key 'dtt'"),
        (
            ["simulate", "thesis-w1", "--set", "controller.lam=1"],
            "[controller] unknown key 'lam' for type = 'none' (its keys: none)",
        ),
        (
            [
                "simulate",
                "thesis-w1",
                "--controller",
                "pd",
                "--set",
                "controller.type=pd",
                "--set",
                "controller.kpp=1",
            ],
            "[controller] unknown key 'kpp' (did you mean 'kp'?) for type = 'pd'",
        ),
        (["sweep", "thesis-w1", "--set", "sim.dt=-1"], "[sim] dt = -1.0: must be > 0"),
        # it ran round(t_final / dt) steps: 1667 of 3 ms, 5.001 s
        (
            ["simulate", "thesis-w1", "--set", "sim.t_final=5", "--set", "sim.dt=0.003"],
            "[sim] t_final = 5: not a whole number of steps of dt = 0.003 (1666.67); use e.g. 5.001",
        ),
        (
            ["sensitivity", "thesis-w1", "--set", "sim.dt.x=1"],
            "--set 'sim.dt.x=1': [sim] dt = 0.001 is not a table",
        ),
    ],
)
def test_bad_command_lines_one_line(tmp_path, capsys, argv, needle):
    """Paths and options a user gets wrong: one error line, exit status 2, no traceback."""
    f = tmp_path / "afile"
    f.write_text("precious")
    fill = {"file": str(f), "dir": str(tmp_path)}
    try:
        rc = cli.main([a.format(**fill) for a in argv])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert needle.format(**fill) in err[0] and "error" in err[0]
    assert f.read_text() == "precious"


@pytest.mark.parametrize(
    "raw,needle",
    [
        ({"plant": 3}, r"plant = 3: must be a \[plant\] section"),
        ({"sim": [1]}, r"sim = \[1\]: must be a \[sim\] section"),
        ({"wave": {"type": "jonswap", "seed": 1.5}}, r"\[wave\] seed = 1.5: must be an integer"),
        ({"wave": {"type": "jonswap", "seed": -1}}, r"\[wave\] seed = -1: must be an integer"),
        ({"sensors": {"delay_rope": True}}, r"^\[sensors\] delay_rope = true: must be a number$"),
    ],
)
def test_malformed_sections_and_seeds(raw, needle):
    """These gave tracebacks (a section that is not a table) or ran silently (seed 1.5 ran as 1)."""
    with pytest.raises(scn.ScenarioError, match=needle):
        scn.validate(scn.Scenario("s", raw))


def test_toml_values_round_trip_and_quote_as_toml():
    """What tuned.toml and the error messages write is TOML: every value reads back as itself
    (a NaN was written as -inf), booleans as true/false, strings literal where they can be."""
    import math
    import tomllib

    body = {"a": "it's", "b": [1.0, False, "x"], "c": {"d": math.inf}, "e": -math.inf}
    back = tomllib.loads(io.toml_dumps({"s": {**body, "n": math.nan}}))["s"]
    assert math.isnan(back.pop("n")) and back == body
    assert tomllib.loads("v = " + io.toml_value(body["b"]))["v"] == body["b"]
    assert io.toml_value([True, "x", "it's"]) == "[true, 'x', \"it's\"]"


def test_interpolate_must_be_a_boolean():
    sc = scn.Scenario("s", {"sensors": {"delay": 0.5, "interpolate": "no"}})
    with pytest.raises(scn.ScenarioError, match=r"interpolate = 'no': must be true or false"):
        scn.delays(sc)


def test_record_memory_check():
    """A recorded run is refused by its memory need, before anything runs."""
    from ahc_jax import simulate_cmd

    sc = scn.Scenario("s", {"sim": {"t_final": 100.0}})  # 1e5 steps × 33 × 8 B = 26 MB
    simulate_cmd.check_record_fits(sc, memory=2**30)
    with pytest.raises(scn.ScenarioError, match=r"\[sim\] t_final = 100: recording"):
        simulate_cmd.check_record_fits(sc, memory=2**25)


def test_bench_json_contract_and_devices_agree():
    """`ahc bench --json`: stdout is one JSON document with the issue's keys (the stage lines
    go to stderr, so `ahc bench --json > b.json` or `| jq` reads it); with the members split
    over every host device (one per core, as the command line sets up) the results are those
    of one."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    proc = subprocess.run(
        [sys.executable, "-m", "ahc_jax.cli", "bench", "--json", "--n-traj", "8"]
        + ["--t-final", "0.3", "--no-gradient", "--devices", "1"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert "[bench] JAX forward" in proc.stderr
    keys = ["traj_steps_per_s", "compile_s", "run_s", "n_traj", "n_steps", "dtype", "device"]
    for k in keys + ["baseline_numpy_traj_steps_per_s", "traj_steps_per_s_all_devices", "versions"]:
        assert k in out, k
    assert out["n_traj"] == 8 and out["n_steps"] == 300 and out["dtype"] == "float64"
    assert "jax" in out["versions"] and out["seed"] == 0
    assert out["n_devices"] == 2 and out["all_devices_same_result"] is True
    assert out["recompiled_on_new_params"] is False and out["status_ok_fraction"] == 1.0


def test_bench_sweep_engine_on_two_devices_times_each_in_turn():
    """The bench's sweep-engine figure (bench.time_devices, a child process with two host
    devices): every member runs on one device and on two, each timed as the fastest of the
    rounds, and the speed-up is the ratio of those two timings."""
    from ahc_jax import bench

    out = bench.time_devices(2, n_traj=4, t_final=0.2, rounds=2)
    assert "error" not in out, out
    assert out["devices"] == 2 and out["rounds"] == 2
    assert out["ok_1"] == out["ok_2"] == 1.0
    assert out["run_s_1"] > 0 and out["run_s_2"] > 0
    assert out["speedup"] == pytest.approx(out["run_s_1"] / out["run_s_2"], rel=1e-12)


def test_command_line_keeps_compiled_rollouts_in_its_cache(tmp_path):
    """The command line's persistent compilation cache (host.use_compilation_cache): by default
    (with the user's own minimum compile time, 0 s, respected) the first `ahc simulate` writes
    its compiled rollout to $XDG_CACHE_HOME/ahc-jax/jax, a second identical command adds
    nothing (it loaded every entry) and writes the same metrics, and with AHC_JAX_CACHE=off
    (as the rest of the suite runs) nothing is written."""

    def simulate(out, xdg, setting=None):
        env = {
            k: v
            for k, v in os.environ.items()
            if k not in ("AHC_JAX_CACHE", "JAX_COMPILATION_CACHE_DIR")
        }
        env["XDG_CACHE_HOME"] = str(xdg)
        # every compilation cached: the shipped 0.5 s floor would make the check depend on the
        # machine's speed (W1's rollout compiles in about that; under it nothing is written)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        if setting is not None:
            env["AHC_JAX_CACHE"] = setting
        proc = subprocess.run(
            [sys.executable, "-m", "ahc_jax.cli", "simulate", "thesis-w1", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        return {
            k: v for k, v in json.loads((out / "metrics.json").read_text()).items() if k != "meta"
        }

    cache = tmp_path / "xdg" / "ahc-jax" / "jax"
    first = simulate(tmp_path / "a", tmp_path / "xdg")
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "nothing was cached"
    assert simulate(tmp_path / "b", tmp_path / "xdg") == first
    assert sorted(p.name for p in cache.iterdir()) == entries  # every entry was a hit
    assert simulate(tmp_path / "c", tmp_path / "xdg-off", "off") == first
    assert not (tmp_path / "xdg-off" / "ahc-jax").exists()  # (matplotlib keeps its own there)
    assert os.environ["AHC_JAX_CACHE"] == "off"  # conftest: the suite writes no cache


def test_oscillation_compare_on_sines():
    """oscillation.compare against sines whose answer is known: the crane tip and the
    uncontrolled reference a unit sine at 0.8 rad/s, the controlled run 0.1 of it plus 2 at
    7.5 rad/s (whole periods of both in the window): amplification √((0.01 + 4) / 1), the
    loop's own share 4 / 4.01 of the variance, at 7.5 rad/s, sustained; a decay time τ gives
    the persistence exp(-(3/4) T / τ) of a window T long; the window's bounds are honoured; a
    still reference gives nothing."""
    from ahc_jax import oscillation as osc

    t = np.arange(0.0, 200 * np.pi, 0.01)  # 80 periods at 0.8 rad/s, 750 at 7.5 rad/s
    ref = np.sin(0.8 * t)
    dl = 0.1 * ref + 2.0 * np.sin(7.5 * t)
    m = osc.compare(t, dl, ref, ref)
    assert m["rope_extension_amplification"] == pytest.approx(np.sqrt(4.01), rel=1e-3)
    assert m["uncontrolled_rms_rope_extension"] == pytest.approx(np.sqrt(0.5), rel=1e-3)
    assert m["loop_own_share"] == pytest.approx(4 / 4.01, rel=1e-3)
    assert m["loop_own_omega"] == pytest.approx(7.5, abs=0.01)
    assert m["loop_own_persistence"] == pytest.approx(1.0, abs=0.01)
    tau = 400.0
    decaying = osc.compare(t, 0.1 * ref + 2.0 * np.exp(-t / tau) * np.sin(7.5 * t), ref, ref)
    assert decaying["loop_own_persistence"] == pytest.approx(np.exp(-0.75 * t[-1] / tau), rel=0.05)
    # amplified at the wave's own frequency (a failing predictor): not the loop's own (but
    # for the window's leakage, amplified with it)
    at_wave = osc.compare(t, 20.0 * ref, ref, ref)
    assert at_wave["rope_extension_amplification"] == pytest.approx(20.0, rel=1e-6)
    assert 0 < at_wave["loop_own_share"] < 1e-6
    # a share that small is leakage or round-off: no frequency or persistence is named for it
    assert at_wave["loop_own_omega"] is None and at_wave["loop_own_persistence"] is None
    tiny = osc.compare(t, 1e-3 * ref + 1e-12 * np.sin(300 * t), ref, ref)
    assert 0 < tiny["loop_own_share"] < 1e-6 and tiny["loop_own_omega"] is None
    assert osc.compare(t, 0.5 * ref, ref, ref)["loop_own_share"] == 0
    # the window: the loop's part only after t = 300 s
    late = np.where(t > 300, dl, 0.1 * ref)
    assert osc.compare(t, late, ref, ref, t_end=290.0)["loop_own_share"] == 0
    assert osc.compare(t, late, ref, ref, t_start=310.0)["loop_own_share"] > 0.99
    assert osc.compare(t, dl, 0 * ref, ref) == {}


def test_oscillation_note_says_what_was_measured():
    """The note's branches: nothing at or under twice the uncontrolled rms; the share alone
    under one half; a loop through the rope or payload readings oscillating by itself, named
    with its delay; a law without such readings exciting the rope; sustained or decaying;
    the rope-payload mode named within 10 % of ω_n."""
    from ahc_jax import oscillation as osc

    m = {
        "uncontrolled_rms_rope_extension": 0.03,
        "rope_extension_amplification": 50.0,
        "loop_own_share": 0.99,
        "loop_own_omega": 7.7,
        "loop_own_persistence": 1.5,
        "rope_natural_frequency": 7.2,
        "feedback_groups": ["rope", "winch"],
    }
    delays = {"payload": 1.0, "rope": 0.5, "winch": 0.5, "crane": 1.0}
    text = osc.note(m, delays)
    assert text is not None and text.startswith("rms rope extension 50×")
    assert "1.5 m against 0.03 m" in text and "99 %" in text and "ω_n = 7.2" in text
    assert "sustained" in text and "the loop through the rope readings oscillates" in text
    assert "0.5 s delay" in text
    assert osc.note({**m, "rope_extension_amplification": 2.0}, delays) is None
    assert osc.note({k: v for k, v in m.items() if k != "rope_extension_amplification"}, {}) is None
    few = osc.note({**m, "loop_own_share": 0.3}, delays)
    assert few is not None and few.endswith("barely moves") and "oscillates" not in few
    ff = osc.note({**m, "feedback_groups": ["winch"], "loop_own_persistence": 0.1}, delays)
    assert ff is not None and "decaying" in ff and "the command excites the rope" in ff
    far = osc.note({**m, "loop_own_omega": 3.0, "feedback_groups": ["payload"]}, {})
    assert far is not None and "ω_n" not in far and "payload readings" in far
    assert "delay" not in far


def test_a_loop_unstable_with_its_delay_is_reported(tmp_path, capsys):
    """Physics first: SMC without prediction, 0.5 s delay, JONSWAP Hs 2 m / Tp 8 s, goes into a
    bounded limit cycle (the tanh switching saturates), so status stays "ok"; `ahc simulate`
    runs the uncontrolled plant on the same wave beside it and says the rope extension is many
    times the uncontrolled one and lies where the wave drives little. Without the delay the
    same controller holds Δl far below it, and nothing is said. The reference's rms is that of
    `ahc simulate --controller none` on the same scenario."""
    base = (
        '[wave]\ntype = "jonswap"\nhs = 2.0\ntp = 8.0\nseed = 3\n'
        '[sim]\nt_final = 20.0\n[controller]\ntype = "smc"\n'
    )
    runs = {}
    for delay in (0.5, 0.0, "none"):
        out = tmp_path / str(delay)
        text = base + f"[sensors]\ndelay = {0.0 if delay == 'none' else delay}\n"
        argv = ["simulate", _toml(tmp_path, text), "--out", str(out)]
        assert cli.main(argv + (["--controller", "none"] if delay == "none" else [])) == 0
        runs[delay] = json.loads((out / "metrics.json").read_text())
        runs[delay]["notes"] = [
            ln for ln in capsys.readouterr().out.splitlines() if "uncontrolled plant's" in ln
        ]
    unstable, held, none = runs[0.5], runs[0.0], runs["none"]
    assert unstable["status"] == "ok" and unstable["rope_extension_amplification"] > 10
    assert unstable["loop_own_share"] > 0.9 and 5 < unstable["loop_own_omega"] < 10
    assert len(unstable["notes"]) == 1
    note = unstable["notes"][0]
    assert "oscillates by itself" in note and "0.5 s delay" in note and "sustained" in note
    assert unstable["loop_own_persistence"] > 0.5 and unstable["feedback_groups"] == [
        "rope",
        "winch",
    ]
    assert held["rope_extension_amplification"] < 0.01 and held["notes"] == []
    for m in (unstable, held):
        assert m["uncontrolled_rms_rope_extension"] == pytest.approx(
            none["rms_rope_extension"], rel=1e-3
        )
    assert "rope_extension_amplification" not in none and none["notes"] == []


def test_a_model_section_sets_the_controllers_model_not_the_plant(tmp_path):
    """[model] gives the controller another plant than the simulated one: `ahc simulate`'s run
    equals the engine's with that model passed explicitly and [plant] simulated; a [model]
    equal to [plant] changes nothing; 10 % of winch gain wrong in the Smith predictor shows."""

    from ahc_jax import plant as pl
    from ahc_jax import rollout as ro
    from ahc_jax.outputs import toml_dumps

    raw = {
        "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
        "sensors": {"delay": 1.0},
        "controller": {"type": "smc", "output": "payload", "predict": "harmonic"},
        "sim": {"t_final": 8.0, "t_eval_start": 4.0},
    }
    runs = {}
    for name, model in (
        ("none", None),
        ("same", {"winch_gain": 1.0}),
        ("off", {"winch_gain": 1.1}),
    ):
        path = tmp_path / f"{name}.toml"
        path.write_text(toml_dumps({**raw, **({"model": model} if model else {})}))
        assert cli.main(["simulate", str(path), "--out", str(tmp_path / name)]) == 0
        runs[name] = json.loads((tmp_path / name / "metrics.json").read_text())
    key = "rms_rope_extension"
    assert runs["same"][key] == pytest.approx(runs["none"][key], rel=1e-12)
    assert runs["off"][key] > 1.05 * runs["none"][key]
    b = scn.build(scn.Scenario("x", raw))
    assert b.model is None
    model = pl.make_params("thesis", winch_gain=1.1)
    res = ro.simulate(*b.args()[:8], model)
    dl_ = np.asarray(res.traj.x[:, 0])
    t = np.asarray(res.traj.t)
    mine = np.sqrt(np.mean(dl_[(t >= 4.0)] ** 2))
    assert mine == pytest.approx(runs["off"][key], rel=1e-6)


def test_out_of_memory_is_one_line_naming_what_to_lower(monkeypatch, capsys):
    """XLA's failed allocation ends the command with one line naming the knobs, not a
    traceback; other errors still propagate."""
    import jax
    import jax.numpy as jnp

    from sweeps import sensitivity

    def too_big(args):  # 4 TiB: more than any machine the tests run on
        return jax.block_until_ready(jnp.zeros(2**42, jnp.uint8) + 1)

    monkeypatch.setattr(sensitivity, "main", too_big)
    assert cli.main(["sensitivity", "thesis-w1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ahc sensitivity: error: out of memory"), err
    assert "4.1e+03 GiB" in err[0] and "--n-members" in err[0], err
    assert cli.out_of_memory("tune", jax.errors.JaxRuntimeError("INTERNAL: other")) is None
    assert cli.out_of_memory("tune", ValueError("out of memory")) is None
    oom = jax.errors.JaxRuntimeError(
        "RESOURCE_EXHAUSTED: Out of memory allocating 38654690616 bytes."
    )
    assert "36 GiB" in cli.out_of_memory("tune", oom) and "n_members" in cli.out_of_memory(
        "tune", oom
    )
    assert set(cli.MEMORY_KNOBS) == set(cli.COMMANDS)


def test_progress_eta_is_the_rate_after_the_first_item(monkeypatch):
    """The first item carries the compilation: the bar shows no ETA until a second is done,
    then the rate since the first times what is left (a resumed run counts from its start)."""
    import io as _io

    from ahc_jax import progress

    clock = iter([0.0, 9.0, 10.0, 12.0])  # created; first item after 9 s; then 1 s, 2 s
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    out = _io.StringIO()
    bar = progress.Progress(200, "tune", start=30, stream=out)
    bar.update()  # 31: compiled and ran
    bar.update(35)  # 4 items in 1 s
    bar.update(40)  # 9 items in 3 s
    lines = out.getvalue().splitlines()
    assert lines[0].endswith("31/200  9s elapsed, ETA -")
    assert lines[-1].endswith("40/200  12s elapsed, ETA 53s")  # 160 left at 3 s per 9
    monkeypatch.setattr(progress.time, "perf_counter", lambda: 20.0)
    one = progress.Progress(8, "cell", stream=out)  # done in one update: nothing left
    one.update(8)
    assert out.getvalue().splitlines()[-1].endswith("8/8  0s elapsed, ETA 0s")


#: a law of the user's own in a file of its own: README's "Your own controller" block up to its
#: scenario (the classes and the REGISTRY line, as README says to put in a file)
LEAD_FF = readme_python_block("### Your own controller").split("sc = scn.Scenario(")[0]


def _ahc(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "ahc_jax.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def test_a_law_of_your_own_runs_from_its_module_in_a_fresh_command(tmp_path):
    """[controller] module = a .py file that registers a law: a fresh `ahc simulate` and
    `ahc tune` run it (their processes had registered nothing), the tuned.toml written in
    another folder keeps the module, rebased to it, and runs from a third folder (before, a
    user's law ran only in the process that registered it); every output's meta records the
    module's file and sha256."""
    assert "REGISTRY[LeadFeedforward.name] = LeadFeedforward" in LEAD_FF
    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "lead_ff.py").write_text(LEAD_FF)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "lead.toml").write_text(
        '[wave]\ntype = "jonswap"\nhs = 3.0\ntp = 9.0\nrao = {}\n[sensors]\ndelay = 0.2\n'
        '[controller]\nmodule = "../laws/lead_ff.py"\ntype = "lead_ff"\n'
        "[sim]\nt_final = 6.0\nt_eval_start = 2.0\n"
        '[tune]\nparams = ["lead"]\nloss = "rms_payload_heave"\nn_members = 2\nsteps = 2\n'
        "heldout_members = 2\n"
    )
    proc = _ahc("simulate", "sub/lead.toml", "--out", "run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "ok" and m["meta"]["config"]["controller"]["type"] == "lead_ff"
    # what ran: the law's file and its hash, in every output's meta
    sha = hashlib.sha256(LEAD_FF.encode()).hexdigest()
    ran = m["meta"]["controller_modules"]["../laws/lead_ff.py"]
    assert ran == {"file": str((tmp_path / "laws" / "lead_ff.py").resolve()), "sha256": sha}
    proc = _ahc("tune", "sub/lead.toml", "--out", "out/t", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    tuned = tomllib.loads((tmp_path / "out" / "t" / "tuned.toml").read_text())
    assert tuned["controller"]["module"] == os.path.join("..", "..", "laws", "lead_ff.py")
    (tmp_path / "elsewhere").mkdir()
    proc = _ahc("simulate", "../out/t/tuned.toml", "--out", "run2", cwd=tmp_path / "elsewhere")
    assert proc.returncode == 0, proc.stderr
    assert "with lead_ff: status ok" in proc.stdout


def test_a_controller_module_that_fails_is_one_line_naming_it(tmp_path):
    """A module that is missing, raises, or registers no law of the type named: one error
    naming [controller] module (a module's imports of its siblings are found); the module is kept when a type change starts the section
    afresh (it is where types come from), and its file is in the digest (an edited law is
    another run to a resume)."""
    (tmp_path / "boom.py").write_text("raise RuntimeError('boom')\n")
    (tmp_path / "empty.py").write_text("x = 1\n")
    (tmp_path / "sibling_of_a_law.py").write_text("X = 1\n")
    (tmp_path / "uses_sibling.py").write_text("from sibling_of_a_law import X\n")
    cases = [
        # imported from its own folder, as a script is: the sibling is found
        ({"module": "uses_sibling.py", "type": "mine"}, "module = 'uses_sibling.py' registers"),
        ({"module": "none.py", "type": "mine"}, r"module = 'none.py': no such file \("),
        ({"module": "boom.py", "type": "mine"}, r"importing it failed \(RuntimeError: boom\)"),
        ({"module": "empty.py", "type": "mine"}, "module = 'empty.py' registers none of that"),
        ({"module": "no_such_module_x", "type": "mine"}, "ModuleNotFoundError"),
        ({"module": 3, "type": "mine"}, "module = 3: must be a .py file or a module name"),
        ({"type": "mine"}, "a law of your own: module = 'its_file.py'"),
    ]
    for table, message in cases:
        sc = scn.Scenario("own", {"controller": table}, tmp_path)
        with pytest.raises(scn.ScenarioError, match=r"^\[controller\] .*" + message):
            scn.make_controller(sc)
    base = {"controller": {"module": "laws.py", "type": "a", "gain": 1.0}}
    merged = scn.merge(base, {"controller": {"type": "b"}})
    assert merged == {"controller": {"module": "laws.py", "type": "b"}}
    sc = scn.Scenario("own", {"controller": {"module": "empty.py", "type": "mine"}}, tmp_path)
    before = scn.digest(sc)
    (tmp_path / "empty.py").write_text("x = 2\n")
    assert scn.digest(sc) != before


def _feedforward_law(path, cls: str, name: str) -> None:
    """A module of the user's own at ``path`` registering the feedforward law as ``name``."""
    path.write_text(
        "from dataclasses import dataclass\nfrom typing import ClassVar\n"
        "from ahc_jax.controllers import REGISTRY\n"
        "from ahc_jax.controllers.basic import Feedforward\n\n\n"
        f"@dataclass(frozen=True)\nclass {cls}(Feedforward):\n"
        f'    name: ClassVar[str] = "{name}"\n\n\nREGISTRY[{cls}.name] = {cls}\n'
    )


def _sweep_parent(folder, t_final: float, law: str) -> None:
    """``folder``/parent.toml: a one-cell sweep of two members over the controller ``law``."""
    (folder / "parent.toml").write_text(
        '[wave]\ntype = "jonswap"\nhs = 3.0\ntp = 9.0\n[sensors]\ndelay = 0.5\n'
        f"[sim]\nt_final = {t_final}\nt_eval_start = 2.0\n"
        "[sweep]\nhs = [3.0]\ntp = [9.0]\ndelay = [0.5]\nn_members = 2\n"
        f"controllers = [{law}]\n"
    )


def test_a_sweep_controllers_table_imports_its_own_module_through_extends(tmp_path, capsys):
    """A [sweep] controllers table with a module of its own: `ahc sweep` imports it before
    naming the table's type (before, only [controller] module was imported, and the table's
    type was unknown), read from the folder of the file that names it, also through `extends`
    from another folder; the file is in meta and in the digest; a missing one is one line
    naming the table."""
    (tmp_path / "A").mkdir()
    (tmp_path / "B").mkdir()
    _feedforward_law(tmp_path / "A" / "law.py", "SweepFF", "sweep_ff")
    _sweep_parent(tmp_path / "A", 6.0, '{ name = "mine", type = "sweep_ff", module = "law.py" }')
    child = tmp_path / "B" / "child.toml"
    child.write_text('extends = "../A/parent.toml"\n')
    sc = scn.load(str(child))
    assert sc.raw["sweep"]["controllers"][0]["module"] == os.path.join("..", "A", "law.py")
    out = tmp_path / "out"
    assert cli.main(["sweep", str(child), "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    ran = meta["controller_modules"][os.path.join("..", "A", "law.py")]
    assert ran["file"] == str((tmp_path / "A" / "law.py").resolve())
    before = scn.digest(sc)
    (tmp_path / "A" / "law.py").write_text((tmp_path / "A" / "law.py").read_text() + "\n# x\n")
    assert scn.digest(sc) != before
    (tmp_path / "A" / "parent.toml").write_text(
        (tmp_path / "A" / "parent.toml").read_text().replace('"law.py"', '"gone.py"')
    )
    capsys.readouterr()
    assert cli.main(["sweep", str(child), "--out", str(tmp_path / "out2")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ahc sweep: error: [sweep] controllers[0] module = '../A/gone.py'")
    assert len(err.splitlines()) == 1


def test_tuned_names_a_gain_set_in_a_file(tmp_path, capsys):
    """[controller] ``tuned = FILE.toml``: the [controller] of a scenario file (the tuned.toml
    that ``ahc tune`` writes) as the gain set, the table's other keys on top, read from the
    folder of the file that names it (also a [sweep] controllers table's, through ``extends``
    from another folder); the file is in the digest and in meta (``gain_files``); a missing
    file, one without [controller], a cycle, another type: one line naming the key (before,
    only a shipped set's name was accepted)."""
    (tmp_path / "A" / "run").mkdir(parents=True)
    (tmp_path / "B").mkdir()
    tuned = tmp_path / "A" / "run" / "tuned.toml"
    tuned.write_text(
        '# written by ahc tune\n[wave]\ntype = "jonswap"\n'
        '[controller]\ntype = "smc"\noutput = "payload"\nlam = 2.5\nk = 0.2\n'
    )
    sc = scn.load(_toml(tmp_path / "A", '[controller]\ntuned = "run/tuned.toml"\nk = 0.7\n'))
    assert sc.section("controller") == {"type": "smc", "output": "payload", "lam": 2.5, "k": 0.7}
    from optimize.report import tuned_scenario

    # ahc tune's tuned.toml holds the set whole: it does not change with the file it came from
    written = tuned_scenario(sc, {"lam": 2.0}, tmp_path / "t")["controller"]
    assert written == {"type": "smc", "output": "payload", "lam": 2.0, "k": 0.7}
    # the file's own tuned (a shipped set) expanded under it
    (tmp_path / "A" / "run" / "over.toml").write_text(
        '[controller]\ntuned = "smc-payload-wiener-js9-delay"\nk = 0.4\n'
    )
    over = scn.load(_toml(tmp_path / "A", '[controller]\ntuned = "run/over.toml"\n', "o.toml"))
    shipped = scn.expand_tuned({"tuned": "smc-payload-wiener-js9-delay"}, "")
    assert over.section("controller") == shipped | {"k": 0.4}
    # a sweep table, through extends from another folder
    _sweep_parent(tmp_path / "A", 4.0, '{ name = "mine", tuned = "run/tuned.toml", lam = 3.0 }')
    child = tmp_path / "B" / "child.toml"
    child.write_text('extends = "../A/parent.toml"\n')
    csc = scn.load(str(child))
    where = os.path.join("..", "A", "run", "tuned.toml")
    assert csc.raw["sweep"]["controllers"][0]["tuned"] == where
    from sweeps import sweep as sw

    cfg = sw.parse(csc)
    assert cfg["controllers"] == [
        ("mine", {"type": "smc", "output": "payload", "k": 0.2, "lam": 3.0})
    ]
    out = tmp_path / "out"
    assert cli.main(["sweep", str(child), "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["gain_files"][str(tuned.resolve())]["controller"]["lam"] == 2.5
    before = scn.digest(csc)
    tuned.write_text(tuned.read_text().replace("2.5", "2.6"))
    assert scn.digest(csc) != before
    # a law of the user's own: the file's module, read from the file's folder, is imported
    _feedforward_law(tmp_path / "A" / "run" / "law.py", "FileFF", "file_ff")
    (tmp_path / "A" / "run" / "own.toml").write_text(
        '[controller]\ntype = "file_ff"\nmodule = "law.py"\n'
    )
    own = scn.load(_toml(tmp_path / "B", '[controller]\ntuned = "../A/run/own.toml"\n', "w.toml"))
    assert scn.make_controller(own)[0].name == "file_ff"
    # what the file names in turn is in the digest too: its law, or its own gain file, edited
    # since (before, the digest held only the named file's bytes: a resume took the old run)
    before = scn.digest(own)
    law = tmp_path / "A" / "run" / "law.py"
    law.write_text(law.read_text() + "\n# edited\n")
    assert scn.digest(own) != before
    before = scn.digest(over)
    inner = tmp_path / "A" / "run" / "inner.toml"
    inner.write_text('[controller]\ntype = "smc"\nk = 0.3\n')
    (tmp_path / "A" / "run" / "over.toml").write_text('[controller]\ntuned = "inner.toml"\n')
    assert scn.digest(over) != before
    before = scn.digest(over)
    inner.write_text('[controller]\ntype = "smc"\nk = 0.35\n')
    assert scn.digest(over) != before
    (tmp_path / "A" / "run" / "self.toml").write_text('[controller]\ntuned = "self.toml"\n')
    for text, needle in (
        ('tuned = "run/gone.toml"', "tuned = 'run/gone.toml': no such file"),
        ('tuned = "parent.toml"', "tuned = 'parent.toml': the file has no [controller] section"),
        ('tuned = "run/self.toml"', "a cycle (self.toml -> self.toml)"),
        ('tuned = "run/tuned.toml"\ntype = "pd"', "type = 'pd': the gain set tuned = "),
    ):
        bad = _toml(tmp_path / "A", f"[controller]\n{text}\n[sim]\nt_final = 1.0\n", "bad.toml")
        capsys.readouterr()
        assert cli.main(["simulate", bad, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("ahc simulate: error: [controller]") and needle in err, err
        assert len(err.splitlines()) == 1


def test_percent_in_notes_keeps_what_rounding_would_hide():
    """The notes' percentages (outputs.percent): a slack rope for a few samples of an hour's
    run reads 8.3e-05 %, not 0.0 % (seen on a 3600 s run), and 99.97 % not 100.0 %."""
    from ahc_jax import outputs as io

    assert io.percent(3 / 3.6e6) == "8.3e-05"
    assert io.percent(0.229) == "22.9" and io.percent(0.0) == "0.0" and io.percent(1.0) == "100.0"
    assert io.percent(0.9997) == "99.970" and io.percent(0.001) == "0.1"


def _simulated(tmp_path, *argv):
    """metrics.json of `ahc ARGV --out` a fresh folder of tmp_path."""
    out = tmp_path / str(len(list(tmp_path.iterdir())))
    assert cli.main([*argv, "--out", str(out)]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_a_start_up_command_peak_is_noted(tmp_path):
    """A command that peaks at the first reading many times over its later peak, with no winch
    limit, is noted with its time and cause (metrics.json: t_max_abs_u, late_max_abs_u; W1
    with the 1 s delay: about 419 rad/s at t = 1 s against 2.7 rad/s later, which the metrics
    showed without a word); the sea grown over a ramp, or a winch limit, has no such note."""
    base = ["simulate", "thesis-w1", "--controller", "smc", "--set", "sensors.delay=1.0"]
    base += ["--set", "controller.predict=harmonic", "--set", "controller.output=payload"]
    base += ["--set", "sim.t_final=40"]

    def run(*more):
        m = _simulated(tmp_path, *base, *more)
        return m, [n for n in m["notes"] if n.startswith("the command peaks")]

    m, (note,) = run()
    assert m["t_max_abs_u"] == pytest.approx(1.0, abs=2e-3)
    assert m["max_abs_u"] > 20 * m["late_max_abs_u"] > 0
    assert "at t = 1 s" in note and "[wave] ramp_s" in note
    assert run("--set", "wave.ramp_s=20")[1] == []
    assert run("--set", "plant.max_winch_speed=4.0")[1] == []


def test_a_rate_limited_winch_drives_the_smith_model_and_a_runaway_command_is_named(tmp_path):
    """[sensors] rate_limit reaches a model-based law (its internal model is driven by the
    command slewed as the winch is): SMC with the harmonic predictor, 1 s delay, JONSWAP, a
    5 /s rate limit runs, and the note says how often the limit held the command back. Told
    the winch slews freely ([controller] rate_limit = 1e9, how it was before), the model runs
    ahead of the winch and the command goes non-finite at 15.25 s with the plant's state
    finite: the note names that instant and says the law ran away, where t_fail is only the
    failed block's start (metrics.json: first_nonfinite, t_first_nonfinite)."""
    base = ["simulate", "jonswap-hs3-tp9", "--controller", "smc", "--set", "sim.t_final=20"]
    base += ["--set", "controller.predict=harmonic", "--set", "controller.output=payload"]
    base += ["--set", "sensors.rate_limit=5.0"]

    def run(*more):
        return _simulated(tmp_path, *base, *more)

    b = scn.build(scn.load("jonswap-hs3-tp9", ["controller.type=smc", *base[5::2]]))
    assert b.controller.compensating and b.controller.rate_limit == 5.0
    m = run()
    assert m["status"] == "ok" and 0.5 < m["rate_limited_fraction"] <= 1.0  # the limit binds
    pct = f"{100 * m['rate_limited_fraction']:.1f} % of the control updates"
    assert any(n.startswith("[sensors] rate_limit holds") and pct in n for n in m["notes"])
    m = run("--set", "controller.rate_limit=1e9")
    assert m["status"] == "nonfinite" and m["first_nonfinite"] == "u"
    assert m["t_fail"] < m["t_first_nonfinite"] < m["t_fail"] + 1.0
    (note,) = [n for n in m["notes"] if n.startswith("run failed")]
    assert f"the command went non-finite at {m['t_first_nonfinite']:.3f} s" in note
    assert "the control law ran away, not the plant" in note


def test_version_is_one_line_of_what_outputs_record(capsys):
    """``ahc --version``: the package's version and those it runs on, on one stdout line, exit
    0, the same versions every output's meta records."""
    from ahc_jax import outputs as io

    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    v = io.versions()
    assert out == (
        f"ahc-jax {v['ahc-jax']} (jax {v['jax']}, jaxlib {v['jaxlib']}, optax {v['optax']}, "
        f"numpy {v['numpy']}, python {v['python']})\n"
    )
