import jax.numpy as jnp
import pytest

import ahc_jax  # noqa: F401  (enables float64, sets host.FAST_FLAGS before JAX starts)

#: tolerance table per dtype for comparisons against float64/SciPy references
TOL = {jnp.float64: {"rtol": 1e-7, "atol": 1e-9}, jnp.float32: {"rtol": 2e-3, "atol": 2e-4}}


@pytest.fixture(params=[jnp.float64, jnp.float32], ids=["f64", "f32"])
def dtype(request):
    return request.param
