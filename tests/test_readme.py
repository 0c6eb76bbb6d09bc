"""README's Python API block runs as written, and its gradient is the finite difference's."""

import jax.numpy as jnp
import pytest
from helpers import readme_python_block as _python_block


def _python_api_block() -> str:
    return _python_block("## Python API")


def test_readme_python_api_block_runs():
    ns: dict = {}
    exec(compile(_python_api_block(), "README.md", "exec"), ns)
    res = ns["res"]
    assert int(res.status) == 0 and res.traj.x.shape == (100_000, 4)
    # the delayed PD on W1: the rope extension stays below the uncontrolled 0.57 m
    assert 0 < float(res.metrics["max_abs_rope_extension"]) < 0.57
    cp = ns["ctrl"].default_params(ns["plant"], 1e-3)
    h = 1e-5
    up = ns["loss"](cp._replace(kd=cp.kd + h), ns["plant"])
    dn = ns["loss"](cp._replace(kd=cp.kd - h), ns["plant"])
    fd = (float(up) - float(dn)) / (2 * h)
    assert float(ns["d_gains"].kd) == pytest.approx(fd, rel=1e-4)
    assert jnp.isfinite(ns["d_plant"].equivalent_mass)


def test_readme_own_controller_block_runs_and_tunes(tmp_path, monkeypatch):
    """README's own-controller block as written, in a fresh folder: the registered law builds
    from a scenario, the tuner at least halves its held-out loss, and the lead it finds is near
    the 0.2 s delay the readings carry (for one sine, ẇ(t + τ) = ẇ cos ωτ + ẅ sin(ωτ)/ω, so the
    lead sin(ωτ)/ω ≈ τ at the sea's 0.7 rad/s); the files are written, and the tuned scenario
    runs through the command line's code while the law is registered."""
    from ahc_jax import cli
    from ahc_jax.controllers import REGISTRY

    monkeypatch.chdir(tmp_path)
    before = dict(REGISTRY)
    ns: dict = {}
    try:
        exec(compile(_python_block("### Your own controller"), "README.md", "exec"), ns)
        assert "lead_ff" in REGISTRY
        # the tuned scenario runs through the command line's code while the law is registered
        tuned = str(tmp_path / "out" / "lead" / "tuned.toml")
        assert cli.main(["simulate", tuned, "--out", str(tmp_path / "run")]) == 0
    finally:
        REGISTRY.clear()
        REGISTRY.update(before)
    r = ns["result"]
    assert r["heldout_final_loss"] < 0.5 * r["heldout_initial_loss"]
    assert 0.1 < r["params"]["lead"] < 0.3
    for f in ("result.json", "tuned.toml", "history.csv"):
        assert (tmp_path / "out" / "lead" / f).is_file()
