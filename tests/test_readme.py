"""README's Python API block runs as written, and its gradient is the finite difference's."""

from pathlib import Path

import jax.numpy as jnp
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_api_block() -> str:
    text = README.read_text().split("## Python API", 1)[1]
    return text.split("```python\n", 1)[1].split("```", 1)[0]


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
