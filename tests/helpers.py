"""Small builders shared by the tests."""

from pathlib import Path

import jax
import jax.numpy as jnp

import ahc_jax as A
from ahc_jax import metrics as mt
from ahc_jax import waves as wv


def run(
    controller,
    t_final,
    wave=None,
    delays=None,
    dtype=jnp.float64,
    params=None,
    plant=None,
    record=True,
    **spec_kw,
):
    plant = A.plant.make_params(dtype=dtype) if plant is None else plant
    spec, frac = A.make_spec(1e-3, t_final, delays or {}, record=record, **spec_kw)
    cp = controller.default_params(plant, 1e-3) if params is None else params
    wave = wv.thesis_w1(dtype) if wave is None else wave
    res = A.simulate(
        controller,
        spec,
        plant,
        cp,
        wave,
        A.sensor_params(frac, dtype=dtype),
        mt.window(dtype=dtype),
        jax.random.key(0),
    )
    return res


def w1_metric(ctrl, spec, frac, key="rms_rope_extension"):
    """f(ctrl_params, plant): one W1 rollout's metric ``key``, or ``key(metrics)`` where ``key``
    is a function of the metrics dict (several metrics of the same rollout)."""

    def f(cp, plant):
        r = A.rollout._rollout(
            ctrl,
            spec,
            plant,
            cp,
            wv.thesis_w1(),
            A.sensor_params(frac),
            mt.window(),
            jax.random.key(0),
        )
        return key(r.metrics) if callable(key) else r.metrics[key]

    return f


README = Path(__file__).resolve().parents[1] / "README.md"


def readme_python_block(heading: str) -> str:
    """The first ```python block after ``heading`` in README."""
    text = README.read_text().split(heading + "\n", 1)[1]
    return text.split("```python\n", 1)[1].split("```", 1)[0]
