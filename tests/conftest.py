import os

import jax.numpy as jnp
import pytest

# the command line's persistent compilation cache stays off in tests (nothing is written to the
# user's cache folder); tests/test_cli.py turns it on for its own check, in a folder of its own
os.environ["AHC_JAX_CACHE"] = "off"

import ahc_jax  # noqa: E402  (enables float64, sets host.FAST_FLAGS before JAX starts)

# The suite is compile-bound, and LLVM's optimisation of the code XLA emits is a large part of
# a compilation: the tests have it at -O0 (the command line keeps XLA's default). On the 2-core
# VM the suite took 460 s instead of 601 s, run one after the other, the same 308 tests passing
# (forty-third session). The programs are the same; only their machine code is less optimised,
# which may move results by round-off, within every test's tolerance. A level already set in
# XLA_FLAGS is respected: `XLA_FLAGS=--xla_backend_optimization_level=2 python -m pytest` runs
# the suite as the command line compiles. The tests' `ahc` subprocesses inherit the setting.
ahc_jax.host.add_xla_flags("--xla_backend_optimization_level=0")  # before JAX starts

#: tolerance table per dtype for comparisons against float64/SciPy references
TOL = {jnp.float64: {"rtol": 1e-7, "atol": 1e-9}, jnp.float32: {"rtol": 2e-3, "atol": 2e-4}}


@pytest.fixture(params=[jnp.float64, jnp.float32], ids=["f64", "f32"])
def dtype(request):
    return request.param
