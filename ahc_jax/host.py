"""XLA CPU settings the tool runs with. They are read from ``XLA_FLAGS`` when JAX starts its
backends (its first computation), so they are set before that: on ``import ahc_jax`` and by the
command line. Flags a user already put in ``XLA_FLAGS`` are respected. Also the machine's
memory, which the commands' memory checks and messages quote.
"""

from __future__ import annotations

import os

#: copy insertion with region analysis: the rollout's inner scan then copies its carry far less
#: (PD step at 1024 members: 3 copies instead of 7; PD bench 1.05–1.2×, the tuner's gradient
#: 1.1×, measured interleaved on the 2-core VM); results are unchanged (the test suite runs
#: with it, see tests/conftest.py)
#:
#: while loops compiled into one kernel each (XLA CPU's small-while-loop hoisting, with the byte
#: limit lifted): by default a loop whose body moves more than a few KiB runs as one thunk per
#: fusion per iteration, and at tens to hundreds of members the rollout's ~25 fusions per step
#: are dominated by the thunk dispatch. Measured interleaved on the 2-core VM, results
#: bit-identical: the PD forward 6.5x faster at 16 members, 1.6x at 256, 1.1x at 1024; the
#: tuner's 16-member gradient 2.4x faster, and it compiles faster too
FAST_FLAGS = (
    "--xla_cpu_copy_insertion_use_region_analysis=true",
    "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000",
)


def add_xla_flags(*flags: str) -> None:
    """Append ``--name=value`` flags to XLA_FLAGS unless the name is already there."""
    current = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in flags if f.split("=", 1)[0] not in current]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()


def use_all_cpu_cores() -> None:
    """Expose every CPU core as its own JAX host device (before JAX starts its backends).

    One XLA CPU device spreads a vmapped scan over the cores only partly (measured here: 1.4
    cores busy of 2); one device per core, with the members sharded over them, keeps every core
    busy. Only the CPU platform is affected (on a GPU machine the GPUs stay the devices), and a
    device count already set in XLA_FLAGS is respected.
    """
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    add_xla_flags(f"--xla_force_host_platform_device_count={n or 1}")


#: seconds a compilation must take before the command line keeps it in the persistent cache
CACHE_MIN_COMPILE_S = 0.5


def use_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for the command line; returns its folder.

    A repeated command (the same scenario, gains changed or not: parameters are arguments, not
    constants) then loads its compiled rollouts instead of compiling them again. Measured on the
    2-core VM: ``ahc reproduce`` 85–103 s the first time, 46–59 s the second (three pairs), the
    same table; the W1 ``ahc tune`` 77 s and 50 s, the same gains. (Caching every compilation
    instead of those over 0.5 s: 96–100 s and 46–52 s, no clear difference.)

    The folder is ``$AHC_JAX_CACHE``, else ``$XDG_CACHE_HOME/ahc-jax/jax``
    (``~/.cache/ahc-jax/jax``); ``AHC_JAX_CACHE=off`` turns it off, and a
    ``JAX_COMPILATION_CACHE_DIR`` (or a ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``) already
    set is left to JAX. JAX keys each entry on the program, the XLA flags, the versions and the
    device, so a cached executable is the one that compiling would give. Not for ``ahc bench``,
    which times compilation.
    """
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    setting = os.environ.get("AHC_JAX_CACHE", "").strip()
    if setting.lower() in ("off", "0", "no", "false"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = setting or os.path.join(base, "ahc-jax", "jax")
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:  # else the user's
        jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return path


def physical_memory() -> int | None:
    """This machine's memory in bytes (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None
