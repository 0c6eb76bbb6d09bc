"""Irregular-sea ensembles with the member axis sharded over every JAX device.

A :class:`Runner` is jitted once per (controller, SimSpec) and takes the sea state, plant and
controller parameters as array arguments, so every Hs × Tp cell of a sweep reuses one
compilation. Members are given by PRNG keys; each device synthesises and simulates its share
(``jax.shard_map`` over a 1-D mesh "members"), and :func:`run_members` feeds fixed-size
chunks, so peak memory depends on the chunk, not on the number of members. The same code runs
on one CPU, several GPUs, or several hosts after ``jax.distributed.initialize()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax import metrics as mt
from ahc_jax import plant as pl
from ahc_jax import rollout as ro
from ahc_jax import scenario as scn
from ahc_jax import sharding as sh
from ahc_jax import waves as wv

#: per-member outputs kept by sweeps (metrics of SPEC §7 and the status code)
KEEP = mt.METRIC_KEYS + ("max_winch_speed", "saturation_fraction", "rms_crane_heave")
#: kept as well when the window starts after t = 0 (``make_runner(startup=True)``): the
#: start-up's slack rope, which the window's metrics do not see
STARTUP_KEEP = (mt.STARTUP_SLACK,)


def member_keys(seed: int, n: int) -> np.ndarray:
    """Raw key data [n, 2] (uint32) of members 0..n-1: member i is the same sea realisation
    (phases) in every cell, so cells and controllers are compared on common random numbers."""
    return np.asarray(jax.random.key_data(jax.random.split(jax.random.key(seed), n)))


def member_plant(key, plant, spread: tuple = ()):
    """The member's true plant under ``[sweep] plant_spread`` (:func:`ahc_jax.plant.drawn`
    from ``fold_in(key, 2)``: the same in every cell); ``plant`` itself without a spread."""
    return pl.drawn(plant, jax.random.fold_in(key, 2), spread)


def member_noise(key):
    """The sensor-noise key of the member with PRNG key ``key``."""
    return jax.random.fold_in(key, 1)


def member_inputs(key, sea, grid: wv.SynthesisGrid, amplitudes: str):
    """(crane-tip wave, noise key) of the member with PRNG key ``key``: how every sweep and
    sensitivity member is drawn (its sea phases from the key, its sensor noise from
    :func:`member_noise`)."""
    return wv.synthesize(key, sea, grid, amplitudes), member_noise(key)


def ensemble_inputs(keys, sea, grid: wv.SynthesisGrid, amplitudes: str):
    """:func:`member_inputs` of every key [n], the waves synthesised one member at a time
    (:func:`ahc_jax.waves.synthesize_members`)."""
    return wv.synthesize_members(keys, sea, grid, amplitudes), jax.vmap(member_noise)(keys)


@dataclass
class Runner:
    fn: Any  # jitted (plant, ctrl_params, sea, key_data [n, 2]) -> dict of [n] arrays
    n_devices: int
    built: scn.Built
    grid: wv.SynthesisGrid
    amplitudes: str


def make_runner(
    sc: scn.Scenario, devices=None, spread: tuple = (), startup: bool = False
) -> Runner:
    """A sharded ensemble function for the scenario's controller, spec and sensors; with a
    ``spread`` (:func:`member_plant`) each member runs on its own true plant, drawn about the
    plant argument, while the controller's model stays that plant ([model] where given), and
    the outputs add each member's drawn values as ``plant_<name>``; with ``startup`` (a
    window from t_eval_start > 0) the :data:`STARTUP_KEEP` metrics of the run before it."""
    b = scn.build(sc, record=False, startup=startup)
    typ = sc.section("wave").get("type", "regular")
    if typ not in ("jonswap", "pm"):
        raise scn.ScenarioError(
            f"[wave] type = {typ!r}: sweeps and sensitivity studies need an irregular sea "
            "('jonswap' or 'pm')"
        )
    _, grid, amp = scn.synthesis(sc)
    mesh = sh.member_mesh(devices)

    def local(plant, cp, sea, key_data):
        keys = jax.vmap(jax.random.wrap_key_data)(key_data)
        waves, noise = ensemble_inputs(keys, sea, grid, amp)
        model = b.model
        if spread:
            model = plant if model is None else model
            plant = jax.vmap(lambda k: member_plant(k, plant, spread))(keys)
        res = ro._ensemble(
            b.controller, b.spec, plant, cp, waves, b.sensors, b.window, noise, model
        )
        out = {k: res.metrics[k] for k in KEEP + (STARTUP_KEEP if startup else ())}
        out["status"] = res.status
        out.update({f"plant_{name}": getattr(plant, name) for name, _ in spread})
        return out

    sharded = sh.over_members(local, mesh, 3, 1)
    return Runner(jax.jit(sharded), mesh.size, b, grid, amp)


def run_members(
    runner: Runner, plant, cp, sea, key_data: np.ndarray, chunk: int = 256, progress=None
) -> dict[str, np.ndarray]:
    """All members in chunks of ``chunk`` (rounded up to a multiple of the device count; the
    last chunk is padded with copies and trimmed), concatenated on the host."""
    n = key_data.shape[0]
    d = runner.n_devices
    chunk = max(d, d * math.ceil(min(chunk, n) / d))
    parts: dict[str, list] = {}
    for i in range(0, n, chunk):
        kd = key_data[i : i + chunk]
        m = kd.shape[0]
        if m < chunk:
            kd = np.concatenate([kd, np.repeat(kd[:1], chunk - m, axis=0)])
        out = runner.fn(plant, cp, sea, jnp.asarray(kd))
        for k, v in out.items():
            parts.setdefault(k, []).append(np.asarray(v)[:m])
        if progress:
            progress(min(i + chunk, n))
    return {k: np.concatenate(v) for k, v in parts.items()}
