"""`ahc reproduce` (SPEC §8, §9): its case loop, table.csv/table.md and meta.json, on three of
its cases shortened to 12 s (the full command takes about 90 s here; README's first command runs
it, and tests/test_cli.py checks the thesis's uncontrolled W1 figure over the full 100 s)."""

import csv
import json
import math

import pytest

from ahc_jax import cli
from ahc_jax import reproduce as rp
from ahc_jax import scenario as scn


@pytest.fixture
def short_cases(monkeypatch):
    """Three cases (uncontrolled, a hand-gained law, a shipped tuned set under the delay) over
    12 s: the "after 10 s" rows keep 2 s."""
    keep = {"uncontrolled-w1", "pd-w1", "smc-tuned-w1-delay"}
    cases = [c for c in rp.CASES if c[0] in keep]
    assert len(cases) == 3
    monkeypatch.setattr(rp, "CASES", cases)
    full = rp._scenario

    def short(*args, **kw):
        sc = full(*args, **kw)
        raw = {**sc.raw, "sim": {**sc.raw["sim"], "t_final": 12.0}}
        short = scn.Scenario(sc.name, raw, sc.base_dir)
        scn.validate(short)
        return short

    monkeypatch.setattr(rp, "_scenario", short)
    return cases


def test_reproduce_writes_each_case_and_the_table(tmp_path, short_cases, capsys):
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "[reproduce] 3/3 smc-tuned-w1-delay" in said
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert list(rows[0]) == [
        "case",
        "controller",
        "wave",
        "delay_s",
        "metric",
        "thesis",
        "ours",
    ] + ["gains"]
    by = {(r["case"], r["metric"]): r for r in rows}
    for name, _, delay, _, thesis, _ in short_cases:
        m = json.loads((out / name / "metrics.json").read_text())
        assert m["meta"]["config"]["sim"]["t_final"] == 12.0
        assert (out / name / "plot.png").stat().st_size > 1000
        r = by[(name, "max_abs_rope_extension")]
        # the table's figure is the case's own metrics.json, to the 4 digits it prints
        assert float(r["ours"]) == pytest.approx(m["max_abs_rope_extension"], rel=1e-3)
        assert r["thesis"] == ("" if thesis is None else f"{thesis:.4g}")
        assert r["delay_s"] == f"{delay:g}"  # (0 and 1 s)
        assert by[(name, "status")]["ours"] == "ok"
        # the window after the start-up from rest lies inside the whole run
        after = float(by[(name, "max_abs_rope_extension_after_10s")]["ours"])
        assert 0 < after <= float(r["ours"]) * (1 + 1e-3)
        assert math.isfinite(float(by[(name, "compensation_efficiency_after_10s")]["ours"]))
    # PD on W1 settles within 10 s: its whole-run maximum is the start-up's from rest (README)
    pd = {
        k: float(by[("pd-w1", k)]["ours"])
        for k in ("max_abs_rope_extension", "max_abs_rope_extension_after_10s")
    }
    assert pd["max_abs_rope_extension_after_10s"] < 0.01 * pd["max_abs_rope_extension"]
    # the uncontrolled run has no law, so no gains, loop rows or reference
    assert by[("uncontrolled-w1", "max_abs_rope_extension")]["gains"] == "-"
    assert ("uncontrolled-w1", "rope_extension_amplification") not in by
    assert "rope_extension_amplification" in json.loads(
        (out / "pd-w1" / "metrics.json").read_text()
    )
    # each gain note says where the gains came from
    assert "package defaults, chosen by hand; not tuned" in by[("pd-w1", "status")]["gains"]
    tuned = by[("smc-tuned-w1-delay", "status")]["gains"]
    assert "tuned by `ahc tune" in tuned and "held-out loss" in tuned
    # table.md holds the same rows; meta.json the cases and the versions they ran on
    md = (out / "table.md").read_text().splitlines()
    assert len(md) == 2 + len(rows)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["cases"] == [c[0] for c in short_cases]
    # and each case's scenario as run: a shipped set's gains written out, as its metrics.json
    for name in meta["config"]["cases"]:
        m = json.loads((out / name / "metrics.json").read_text())
        assert meta["config"]["scenarios"][name] == m["meta"]["config"]
    assert "lam" in meta["config"]["scenarios"]["smc-tuned-w1-delay"]["controller"]
    assert "jax" in meta["versions"] and meta["wall_s"] > 0
