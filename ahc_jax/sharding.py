"""Ensemble members split over devices: a 1-D mesh with the axis ``"members"`` and
``shard_map`` of functions whose member-leading arguments are split and the rest replicated.

On the CPU every core is a JAX host device (:func:`ahc_jax.host.use_all_cpu_cores`, set by the
command line), so this is how a rollout uses more than one core; on a GPU machine the devices
are the GPUs, and after ``jax.distributed.initialize()`` the same code spans hosts. Members are
independent, so the only communication is the final sum or gather.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import PartitionSpec as P

AXIS = "members"
SPLIT = P(AXIS)  # per-member outputs


def member_mesh(devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh over ``devices`` (default: all of them), axis ``"members"``."""
    return jax.sharding.Mesh(np.asarray(list(devices or jax.devices())), (AXIS,))


def over_members(fn, mesh: jax.sharding.Mesh, n_shared: int, n_split: int, out_specs=SPLIT):
    """``fn(*shared, *split)`` with the ``n_split`` last arguments (pytrees of member-leading
    arrays) split over the mesh and the ``n_shared`` first ones replicated. ``out_specs``:
    ``P("members")`` for per-member outputs, ``P()`` for values already reduced over the
    mesh (e.g. with ``jax.lax.psum(..., "members")`` inside ``fn``)."""
    return jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=(P(),) * n_shared + (P(AXIS),) * n_split,
        out_specs=out_specs,
        check_vma=False,  # the rollout's scan carries start replicated (rest state)
    )


def splits(mesh: jax.sharding.Mesh | None, n: int) -> bool:
    """Whether ``n`` members are split over ``mesh``: it has several devices and n divides
    evenly (otherwise the members stay on one device)."""
    return mesh is not None and mesh.size > 1 and n % mesh.size == 0
