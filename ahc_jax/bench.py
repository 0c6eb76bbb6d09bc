"""`ahc bench`: throughput of the PD workload against a vectorised NumPy RK4 of the same work.

Workload (issue 2): N members, each a regular wave a·sin(ωt + φ), a ~ U(0.4, 0.6) m,
ω ~ U(4.5, 5.5) rad/s, φ ~ U(0, 2π); thesis plant, linear rope; PD u = −(0.5 z_m + 0.1 ż_m) on
payload heave and rate measured with the delay; RK4, dt = 1 ms. Timings are after a warm-up
call, with ``block_until_ready``; ratios are against the baseline run in the same call, the
two timed in turn, each the fastest of a few rounds (:func:`fastest_in_turn`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics as mt
from . import outputs as io
from . import plant as pl
from . import rollout as ro
from . import sharding as sh
from . import waves as wv
from .controllers import PD


def workload(n_traj: int, dtype, seed: int = 0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.4, 0.6, n_traj)
    om = rng.uniform(4.5, 5.5, n_traj)
    ph = rng.uniform(0, 2 * np.pi, n_traj)
    return a, om, ph


def numpy_baseline(
    a, om, ph, n_steps: int, dt: float, delay_steps: int, dtype=np.float64, metrics=False
):
    """Vectorised NumPy RK4 of the same closed loop (ring buffer of payload heave and rate).

    Returns the final state [4, n]. ``metrics=False`` accumulates Σ Δl² alone, less than the
    JAX run does (the headline ratio is conservative); ``metrics=True`` accumulates the same
    15 per-step terms as :func:`ahc_jax.metrics.accumulate` (the JAX run's work) and returns
    ``(x, metrics)``, the metrics as :func:`ahc_jax.metrics.finalize` names them."""
    v = pl.thesis_values()
    c = v["youngs_modulus"] * v["rope_area"]
    l0, m, tw, rw, kw, dr, t_static = (
        v[k]
        for k in (
            "rope_length0",
            "equivalent_mass",
            "winch_time_constant",
            "winch_radius",
            "winch_gain",
            "rope_damping",
            "static_tension",
        )
    )
    cd = 0.5 * v["water_density"] * v["drag_coefficient"] * v["payload_area"]
    a, om, ph = (np.asarray(q, dtype) for q in (a, om, ph))
    n = a.size
    x = np.zeros((4, n), dtype)
    ring = np.zeros((max(delay_steps, 1), 2, n), dtype)
    ring[:] = np.stack([a * np.sin(ph), a * om * np.cos(ph)])  # the reading at t = 0
    sum_dl2 = np.zeros(n, dtype)
    if metrics:
        big = np.finfo(dtype).max
        zeros: tuple[str, ...] = ("sum_z2", "sum_w2", "n_slack", "sum_u2", "n_sat", "tv_u")
        zeros += ("sum_slack2", "sum_excess2", "max_dl", "max_z", "max_u", "max_speed")
        acc = {k: np.zeros(n, dtype) for k in zeros}
        acc |= {"min_t": np.full(n, big, dtype), "max_t": np.full(n, -big, dtype)}
        u_prev, u_max = np.zeros(n, dtype), np.inf  # the bench's PD has no actuator limit

    def f(x, u, wd, wdd):
        zd = rw * x[3] + x[1] + wd
        psidd = (kw * u - x[3]) / tw
        k = c / (l0 + rw * x[2])
        fd = cd * zd * np.abs(zd)
        dldd = -(k * x[0] + dr * x[1] + fd) / m - rw * psidd - wdd
        return np.stack([x[1], dldd, x[3], psidd])

    def wave(t):
        s, co = np.sin(om * t + ph), np.cos(om * t + ph)
        return a * s, a * om * co, -a * om * om * s

    for k in range(n_steps):
        t = k * dt
        w0, wd0, _ = wave(t)
        z = rw * x[2] + x[0] + w0
        zd = rw * x[3] + x[1] + wd0
        i = k % max(delay_steps, 1)
        zm, zdm = (ring[i, 0].copy(), ring[i, 1].copy()) if delay_steps else (z, zd)
        ring[i, 0], ring[i, 1] = z, zd
        u = -(0.5 * zm + 0.1 * zdm)
        # the step's record at t_k (the state before the step), as in the JAX run
        sum_dl2 += x[0] ** 2
        if metrics:
            tension = t_static + c / (l0 + rw * x[2]) * x[0] + dr * x[1]
            au = np.abs(u)
            acc["sum_z2"] += z * z
            np.maximum(acc["max_z"], np.abs(z), out=acc["max_z"])
            acc["sum_w2"] += w0 * w0
            np.minimum(acc["min_t"], tension, out=acc["min_t"])
            np.maximum(acc["max_t"], tension, out=acc["max_t"])
            acc["n_slack"] += tension <= 0
            acc["sum_slack2"] += np.maximum(-tension, 0.0) ** 2
            acc["sum_u2"] += u * u
            np.maximum(acc["max_u"], au, out=acc["max_u"])
            np.maximum(acc["max_speed"], rw * np.abs(x[3]), out=acc["max_speed"])
            acc["n_sat"] += au > u_max
            acc["tv_u"] += np.abs(u - u_prev)
            acc["sum_excess2"] += np.maximum(au - u_max, 0.0) ** 2
            np.maximum(acc["max_dl"], np.abs(x[0]), out=acc["max_dl"])
            u_prev = u
        _, wd1, wdd1 = wave(t)
        _, wd2, wdd2 = wave(t + 0.5 * dt)
        _, wd3, wdd3 = wave(t + dt)
        k1 = f(x, u, wd1, wdd1)
        k2 = f(x + 0.5 * dt * k1, u, wd2, wdd2)
        k3 = f(x + 0.5 * dt * k2, u, wd2, wdd2)
        k4 = f(x + dt * k3, u, wd3, wdd3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if not metrics:
        return x
    rms = lambda s: np.sqrt(s / n_steps)  # noqa: E731
    return x, {
        "rms_rope_extension": rms(sum_dl2),
        "max_abs_rope_extension": acc["max_dl"],
        "rms_payload_heave": rms(acc["sum_z2"]),
        "max_abs_payload_heave": acc["max_z"],
        "rms_crane_heave": rms(acc["sum_w2"]),
        "min_tension": acc["min_t"],
        "max_tension": acc["max_t"],
        "slack_fraction": acc["n_slack"] / n_steps,
        "rms_slack_tension": rms(acc["sum_slack2"]),
        "rms_u": rms(acc["sum_u2"]),
        "max_abs_u": acc["max_u"],
        "max_winch_speed": acc["max_speed"],
        "saturation_fraction": acc["n_sat"] / n_steps,
        "chattering_index": acc["tv_u"] / (n_steps * dt),
        "rms_saturation_excess": rms(acc["sum_excess2"]),
    }


def _jax_setup(n_traj, t_final, delay, dtype, controller_name="pd"):
    dt = 1e-3
    a, om, ph = workload(n_traj, dtype)
    spec, frac = ro.make_spec(
        dt, t_final, {g: delay for g in ("payload", "rope", "winch", "crane")}, record=False
    )
    plant = pl.make_params(dtype=dtype)
    ctrl = PD(output="payload")
    cp = ctrl.default_params(plant, dt)
    waves = wv.SineWave(
        jnp.asarray(a, dtype)[:, None],
        jnp.asarray(om, dtype)[:, None],
        jnp.asarray(ph, dtype)[:, None],
    )
    sens = ro.sensor_params(frac, dtype=dtype)
    win = mt.window(dtype=dtype)
    keys = jax.random.split(jax.random.key(0), n_traj)
    return ctrl, spec, plant, cp, waves, sens, win, keys


def ensemble_on(ctrl, spec, devices):
    """jit of (plant, ctrl_params, sensors, window, waves, keys) -> Result on ``devices``, the
    members (the 2 last arguments) split over them when there are several."""

    def run(plant, cp, sens, win, waves, keys):
        return ro._ensemble(ctrl, spec, plant, cp, waves, sens, win, keys)

    if len(devices) == 1:
        return jax.jit(run)
    return jax.jit(sh.over_members(run, sh.member_mesh(devices), 4, 2))


def compile_forward(n_traj, t_final, delay, dtype, n_devices=1):
    """(n_steps, compile_s, call, result) of the forward pass on ``n_devices`` devices, the
    members split over them: ``call()`` runs the compiled pass once more (the result is
    that of the warm-up call)."""
    ctrl, spec, plant, cp, waves, sens, win, keys = ro._canonical(
        *_jax_setup(n_traj, t_final, delay, dtype)
    )
    fn = ensemble_on(ctrl, spec, jax.devices()[:n_devices])
    args = (plant, cp, sens, win, waves, keys)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    res = jax.block_until_ready(compiled(*args))  # warm-up
    return spec.n_steps, compile_s, lambda: jax.block_until_ready(compiled(*args)), res


def fastest_in_turn(calls: dict, rounds: int) -> dict[str, float]:
    """The fastest of ``rounds`` calls of each function, called in turn (one of each per
    round): the shared VM's speed drifts within seconds, and a ratio of two timings then
    compares calls made under the same conditions."""
    best = dict.fromkeys(calls, np.inf)
    for _ in range(rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def time_gradient(n_traj=256, t_final=100.0, delay=1.0, dtype=jnp.float64, rounds=4):
    """Reverse-mode gradient of mean RMS Δl against the forward pass: w.r.t. the two PD gains
    (``gradient_gains``: what tuning asks for) and w.r.t. the gains and all 12 plant
    parameters (``gradient``: each parameter used inside the step adds its own cotangent
    accumulation to every backward step). The default checkpointing (SimSpec.checkpoint
    "auto": at this size the first blocks in super-blocks, the rest alone, within 256 MiB)
    and, for the gains, blocks alone (``gradient_gains_blocks``: memory growing with the
    steps). Both again with the float32 adjoint (``*_float32_adjoint``, SimSpec.adjoint: the
    value at float64, the VJP of the rollout run at float32; timed with the value, which the
    float64 adjoint's gradient computes anyway), with their largest relative difference from
    the float64 adjoint's, parameter by parameter. Each time is the fastest of
    ``rounds`` calls, the forward pass and the gains' gradients interleaved (the 14-parameter
    ones once)."""
    ctrl, spec, plant, cp, waves, sens, win, keys = _jax_setup(n_traj, t_final, delay, dtype)

    def loss(cp, plant, spec=spec):
        r = ro._ensemble(ctrl, spec, plant, cp, waves, sens, win, keys)
        return jnp.mean(r.metrics["rms_rope_extension"])

    blocks = dataclasses.replace(spec, checkpoint="blocks")
    low = dataclasses.replace(spec, adjoint="float32")  # the float32 adjoint (adjoint.py)

    from optimize.objective import value_and_grad

    fwd = jax.jit(loss)
    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    grad_gains = jax.jit(jax.grad(loss))
    grad_gains_blocks = jax.jit(jax.grad(lambda cp, p: loss(cp, p, blocks)))
    # with the value: under jax.grad alone XLA drops the float64 forward pass (its output
    # unused) and what is left is the float32 rollout's gradient; measured 1.86x and 1.93x
    grad_gains_low = jax.jit(jax.value_and_grad(lambda cp, p: loss(cp, p, low)))
    grad_low = jax.jit(jax.value_and_grad(lambda cp, p: loss(cp, p, low), argnums=(0, 1)))
    # forward mode: one batched JVP per parameter (2 gains + 12 plant parameters), the
    # rollout's arrays sized for the tangent lanes (SimSpec.lanes), as the tuner and the
    # sensitivities run it
    n_gains, n_all = len(jax.tree.leaves(cp)), len(jax.tree.leaves((cp, plant)))
    lanes_all = dataclasses.replace(spec, lanes=1 + n_all)
    grad_fwd = jax.jit(
        lambda cp, p: value_and_grad(lambda a: (loss(*a, lanes_all), ()), "forward", 64)((cp, p))
    )
    # what the tuner uses for a handful of gains ("auto"): one JVP with a tangent per gain
    lanes_gains = dataclasses.replace(spec, lanes=1 + n_gains)
    grad_gains_fwd = jax.jit(
        lambda cp, p: value_and_grad(lambda c: (loss(c, p, lanes_gains), ()), "forward", 64)(cp)
    )
    out: dict = {"gradient_rounds": rounds}
    runs = (
        ("forward", fwd),
        ("gradient_gains", grad_gains),
        ("gradient_gains_blocks", grad_gains_blocks),
        ("gradient_gains_float32_adjoint", grad_gains_low),
        ("gradient", grad),
        ("gradient_float32_adjoint", grad_low),
        ("gradient_forward_mode", grad_fwd),
        ("gradient_gains_forward_mode", grad_gains_fwd),
    )
    compiled, first = {}, {}
    for name, fn in runs:
        t0 = time.perf_counter()
        compiled[name] = fn.lower(cp, plant).compile()
        out[f"{name}_compile_s"] = time.perf_counter() - t0
        first[name] = jax.block_until_ready(compiled[name](cp, plant))  # warm-up
        mem = compiled[name].memory_analysis()
        if mem is not None:
            out[f"{name}_temp_bytes"] = int(getattr(mem, "temp_size_in_bytes", 0))

    # The ratios are what counts, and the shared VM's speed drifts within seconds (the same
    # forward pass took 0.08-0.14 s in consecutive calls): the forward pass and the gains'
    # gradients are called in turn, ``rounds`` times, and each keeps its fastest call, so
    # that a ratio compares calls made under the same conditions. The 14-parameter
    # gradients (5-20 s each) are called once.
    def caller(name):
        return lambda: jax.block_until_ready(compiled[name](cp, plant))

    in_turn = [n for n, _ in runs if n == "forward" or n.startswith("gradient_gains")]
    once = [n for n, _ in runs if n not in in_turn]
    for names, r in ((in_turn, rounds), (once, 1)):
        out |= {f"{k}_s": v for k, v in fastest_in_turn({n: caller(n) for n in names}, r).items()}
    out["gradient_gains_over_forward"] = out["gradient_gains_s"] / out["forward_s"]
    out["gradient_gains_blocks_over_forward"] = out["gradient_gains_blocks_s"] / out["forward_s"]
    out["gradient_over_forward"] = out["gradient_s"] / out["forward_s"]
    out["gradient_forward_mode_over_forward"] = out["gradient_forward_mode_s"] / out["forward_s"]
    out["gradient_gains_forward_mode_over_forward"] = (
        out["gradient_gains_forward_mode_s"] / out["forward_s"]
    )
    for name in ("gradient_gains_float32_adjoint", "gradient_float32_adjoint"):
        out[f"{name}_over_forward"] = out[f"{name}_s"] / out["forward_s"]
        # against the float64 adjoint, per parameter: |g32 - g64| / |g64| (largest)
        ref = jax.tree.leaves(first[name.replace("_float32_adjoint", "")])
        low_g = jax.tree.leaves(first[name][1])  # (value, gradient)
        out[f"{name}_max_rel_diff"] = max(
            float(abs(a - b) / abs(b)) for a, b in zip(low_g, ref, strict=True) if float(b) != 0
        )
    out["n_gradient_params"] = len(jax.tree.leaves((cp, plant)))
    n_steps = spec.n_steps
    out["naive_storage_bytes"] = int(n_traj * n_steps * (4 * 4 + 9) * np.dtype(dtype).itemsize)
    return out


def run(
    n_traj=1024,
    t_final=10.0,
    delay=1.0,
    dtype="float64",
    baseline_steps=2000,
    gradient=True,
    grad_members=256,
    grad_t_final=100.0,
    devices=2,
    progress=None,
    rounds=3,
):
    """The bench's figures (see the module docstring). The forward passes (one device, all
    devices) and the two NumPy baselines are called in turn, ``rounds`` times, each keeping
    its fastest call (:func:`fastest_in_turn`). ``progress`` takes each stage's line (default:
    printed to stderr, so that stdout holds the figures alone, ``--json``'s one document)."""
    if progress is None:
        progress = functools.partial(print, file=sys.stderr)
    dt_np = np.float64 if dtype == "float64" else np.float32
    jdtype = jnp.float64 if dtype == "float64" else jnp.float32
    n_dev = len(jax.devices())
    progress(f"[bench] JAX forward: {n_traj} members x {t_final} s, delay {delay} s, {dtype}")
    n_steps, compile_s, call, res = compile_forward(n_traj, t_final, delay, jdtype)
    calls = {"jax": call}
    if n_dev > 1 and n_traj % n_dev == 0:
        progress(f"[bench] JAX forward, the members split over {n_dev} devices")
        _, compile_all_s, calls["jax_all"], res_all = compile_forward(
            n_traj, t_final, delay, jdtype, n_dev
        )
        same = bool(
            np.array_equal(np.asarray(res.status), np.asarray(res_all.status))
            and np.allclose(
                np.asarray(res.metrics["rms_rope_extension"]),
                np.asarray(res_all.metrics["rms_rope_extension"]),
                rtol=1e-12,
                atol=0.0,
            )
        )
    else:
        n_dev, compile_all_s, same = 1, compile_s, True
    # A second call of the public entry point with new parameter values must not recompile:
    # measured, not assumed.
    ctrl, spec, plant, cp, waves, sens, win, keys = _jax_setup(n_traj, t_final, delay, jdtype)
    jax.block_until_ready(ro.simulate_ensemble(ctrl, spec, plant, cp, waves, sens, win, keys))
    before = ro.simulate_ensemble._cache_size()
    cp2 = cp._replace(kp=cp.kp * 1.1)
    jax.block_until_ready(ro.simulate_ensemble(ctrl, spec, plant, cp2, waves, sens, win, keys))
    recompiled = ro.simulate_ensemble._cache_size() != before

    progress(
        f"[bench] NumPy baseline: {n_traj} members x {baseline_steps} steps, timed in turn "
        f"with the JAX runs ({rounds} rounds)"
    )
    a, om, ph = workload(n_traj, dt_np)
    for every in (False, True):  # Σ Δl² alone, then the JAX run's 15 metric terms
        args = (a, om, ph, baseline_steps, 1e-3, int(round(delay / 1e-3)), dt_np, every)
        numpy_baseline(*args[:3], 50, *args[4:])  # warm-up
        calls["numpy_all_metrics" if every else "numpy"] = functools.partial(numpy_baseline, *args)
    best = fastest_in_turn(calls, rounds)
    run_s = best["jax"]
    run_all_s = best.get("jax_all", run_s)
    rate = n_traj * n_steps / run_s
    rate_all = n_traj * n_steps / run_all_s
    np_rate = n_traj * baseline_steps / best["numpy"]
    np_rate_same = n_traj * baseline_steps / best["numpy_all_metrics"]
    # RK4 step cost: ≈ 4 stages × ~40 flops of plant + ~30 for the wave/PD/metrics per step.
    flops_per_step = 190
    peak = peak_flops(dtype)
    out = {
        "traj_steps_per_s": rate,
        "compile_s": compile_s,
        "run_s": run_s,
        "n_traj": n_traj,
        "n_steps": n_steps,
        "dtype": dtype,
        "device": str(jax.devices()[0].device_kind),
        "baseline_numpy_traj_steps_per_s": np_rate,
        "speedup_vs_numpy": rate / np_rate,
        # NumPy accumulating the same 15 metric terms per step as the JAX run (equal work;
        # the baseline above accumulates Σ Δl² alone)
        "baseline_numpy_all_metrics_traj_steps_per_s": np_rate_same,
        "speedup_vs_numpy_all_metrics": rate / np_rate_same,
        # the same workload with the members split over every host device (one per CPU core:
        # how `ahc sweep` and `ahc tune` run); NumPy's ufuncs use one core
        "n_devices": n_dev,
        "traj_steps_per_s_all_devices": rate_all,
        "compile_s_all_devices": compile_all_s,
        "speedup_vs_numpy_all_devices": rate_all / np_rate,
        "all_devices_same_result": same,
        "recompiled_on_new_params": recompiled,
        "status_ok_fraction": float(np.mean(np.asarray(res.status) == 0)),
        "est_flops_per_traj_step": flops_per_step,
        "est_peak_flops": peak,
        "est_fraction_of_peak": rate * flops_per_step / peak,
        "est_fraction_of_peak_all_devices": rate_all * flops_per_step / peak,
        "platform": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": io.versions(),  # like every result file's meta
        "seed": 0,  # the workload's members (bench.workload)
        "rounds": rounds,  # the forward passes and NumPy's, timed in turn (fastest_in_turn)
    }
    if gradient:
        progress(f"[bench] gradient: {grad_members} members x {grad_t_final} s")
        out["gradient"] = time_gradient(grad_members, grad_t_final, delay, jdtype)
    if devices > 1:
        progress(f"[bench] sweep engine on 1 and {devices} host devices")
        out["multi_device"] = time_devices(devices)
    return out


DEVICE_SCRIPT = """
import json, sys
import jax, numpy as np
import ahc_jax
from ahc_jax import scenario as scn
from ahc_jax.bench import fastest_in_turn
from sweeps.engine import make_runner, member_keys, run_members
n, t_final, rounds = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
sc = scn.load("jonswap-hs3-tp9").with_overrides(
    controller={"type": "smc+ngpc", "output": "payload", "predict": "harmonic"},
    sim={"t_final": t_final})
b = scn.build(sc, record=False)
keys = member_keys(0, n)
sea = scn.sea_state(sc)
out = {"devices": len(jax.devices()), "rounds": rounds}
calls = {}
for d in (1, len(jax.devices())):
    r = make_runner(sc, jax.devices()[:d])
    m = run_members(r, b.plant, b.ctrl_params, sea, keys, n)  # compile + warm-up
    out[f"ok_{d}"] = float(np.mean(m["status"] == 0))
    calls[d] = lambda r=r: run_members(r, b.plant, b.ctrl_params, sea, keys, n)
# the fastest of `rounds` calls of each, in turn, as for the forward passes (one call of each
# gave 1.01-3.06x over the runs recorded in docs/performance.md)
for d, t in fastest_in_turn(calls, rounds).items():
    out[f"run_s_{d}"] = t
out["speedup"] = out["run_s_1"] / out[f"run_s_{len(jax.devices())}"]
out["traj_steps_per_s_1"] = n * round(t_final / 1e-3) / out["run_s_1"]
print(json.dumps(out))
"""


def time_devices(n_devices=2, n_traj=64, t_final=10.0, rounds=3) -> dict:
    """The sweep engine (SMC+NGPC, harmonic prediction, JONSWAP, 1 s delay) on 1 device and on
    ``n_devices`` host devices (XLA_FLAGS=--xla_force_host_platform_device_count), in a child
    process: the device count is fixed when JAX starts. Each the fastest of ``rounds`` calls,
    in turn (:func:`fastest_in_turn`)."""
    import subprocess
    import sys

    env = {
        **os.environ,
        # the child's `import ahc_jax` adds host.FAST_FLAGS
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={n_devices}",
        "JAX_PLATFORMS": "cpu",
    }
    r = subprocess.run(
        [sys.executable, "-c", DEVICE_SCRIPT, str(n_traj), str(t_final), str(rounds)],
        capture_output=True,
        text=True,
        env=env,
    )
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def peak_flops(dtype: str) -> float:
    """Rough FP peak of this CPU: cores × 3 GHz × FMA-SIMD lanes × 2 (AVX2: 4 f64 / 8 f32 lanes)."""
    lanes = 4 if dtype == "float64" else 8
    flags = ""
    try:
        with open("/proc/cpuinfo") as fh:
            flags = fh.read()
    except OSError:
        pass
    if "avx512f" in flags:
        lanes *= 2
    return float((os.cpu_count() or 1) * 3.0e9 * lanes * 2 * 2)  # 2 FMA units


def main(args) -> int:
    out = run(
        args.n_traj,
        args.t_final,
        args.delay,
        args.dtype,
        gradient=not args.no_gradient,
        devices=args.devices,
    )
    if args.json:
        print(json.dumps(io.to_jsonable(out)))  # strict JSON: a NaN figure is null
    else:
        for k, v in out.items():
            print(f"{k:>34}: {v}")
    return 0
