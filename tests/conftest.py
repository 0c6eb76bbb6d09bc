import os

import jax.numpy as jnp
import pytest

# the command line's persistent compilation cache stays off in tests (nothing is written to the
# user's cache folder); tests/test_cli.py turns it on for its own check, in a folder of its own
os.environ["AHC_JAX_CACHE"] = "off"

import ahc_jax  # noqa: F401  (enables float64, sets host.FAST_FLAGS before JAX starts)

#: tolerance table per dtype for comparisons against float64/SciPy references
TOL = {jnp.float64: {"rtol": 1e-7, "atol": 1e-9}, jnp.float32: {"rtol": 2e-3, "atol": 2e-4}}


@pytest.fixture(params=[jnp.float64, jnp.float32], ids=["f64", "f32"])
def dtype(request):
    return request.param
