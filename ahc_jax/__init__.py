"""ahc-jax: a differentiable simulator for active heave compensation of offshore cranes."""

from . import host

host.add_xla_flags(*host.FAST_FLAGS)  # before JAX starts its backends

import jax  # noqa: E402

# Both float64 and float32 rollouts are supported; float64 must be enabled before any array
# is created. A rollout's dtype is the dtype of the parameters passed to it.
jax.config.update("jax_enable_x64", True)

from . import delay as delay  # noqa: E402
from . import metrics as metrics  # noqa: E402
from . import plant as plant  # noqa: E402
from . import waves as waves  # noqa: E402
from .rollout import Result as Result  # noqa: E402
from .rollout import SimSpec as SimSpec  # noqa: E402
from .rollout import make_spec as make_spec  # noqa: E402
from .rollout import sensor_params as sensor_params  # noqa: E402
from .rollout import simulate as simulate  # noqa: E402
from .rollout import simulate_ensemble as simulate_ensemble  # noqa: E402
from .rollout import simulate_grid as simulate_grid  # noqa: E402

__version__ = "0.1.0"
