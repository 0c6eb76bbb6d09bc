"""Delay line, vmap == loop, dtypes, gradients against finite differences, recompilation,
failure status, and the JAX rollout against the independent NumPy baseline of `ahc bench`."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run, w1_metric

import ahc_jax as A
from ahc_jax import bench
from ahc_jax import delay as dl
from ahc_jax import plant as pl
from ahc_jax import rollout as ro
from ahc_jax import waves as wv
from ahc_jax.controllers import PD, NoControl


def _run_line(series, n, frac, block):
    """Drive the block delay line with a signal and collect what it outputs."""
    lay = dl.DelayLayout((n, n, n, n), block, block * -(-(n + 1) // block))
    hist = tuple(jnp.full((lay.history,), series[0, i]) for i in range(dl.N_SIGNALS))
    out = []
    for b in range(series.shape[0] // block):
        out.append(jnp.stack(dl.read_block(hist, lay, jnp.full(4, frac), b), -1))
        rows = tuple(series[b * block : (b + 1) * block, i] for i in range(dl.N_SIGNALS))
        hist = dl.push_block(hist, rows, b)
    return jnp.concatenate(out)


@pytest.mark.parametrize("n,block", [(7, 7), (12, 5), (1000, 1000)])
def test_delay_shifts_by_exactly_n_steps(n, block):
    rng = np.random.default_rng(0)
    s = jnp.asarray(rng.normal(size=(block * 40, dl.N_SIGNALS)))
    got = _run_line(s, n, 0.0, block)
    k = np.arange(s.shape[0])
    ref = np.asarray(s)[np.maximum(k - n, 0)]
    np.testing.assert_array_equal(np.asarray(got), ref)


def test_fractional_delay_exact_for_linear_signals():
    t = jnp.arange(400.0)[:, None] * jnp.ones(dl.N_SIGNALS)
    s = 0.3 + 0.01 * t
    got = _run_line(s, 10, 0.25, 10)
    k = np.arange(400.0)
    ref = 0.3 + 0.01 * np.maximum(k - 10.25, 0.0)  # clipped at the first reading
    np.testing.assert_allclose(np.asarray(got[12:, 0]), ref[12:], rtol=0, atol=1e-12)


def test_delay_refused_when_not_whole_steps():
    with pytest.raises(ValueError, match="delay_payload"):
        dl.plan({"payload": 0.0105}, 1e-3, interpolate=False)
    lay, frac = dl.plan({"payload": 0.0105}, 1e-3, interpolate=True)
    assert lay.steps[0] == 10 and frac[0] == pytest.approx(0.5)


def _bench_pd(a, om, ph, record):
    """The bench's workload in the engine: PD on payload heave, 0.3 s delay, 3 s, the members'
    regular waves (a, ω, φ)."""
    plant = pl.make_params()
    spec, frac = A.make_spec(1e-3, 3.0, {g: 0.3 for g in dl.GROUPS}, record=record)
    waves = wv.SineWave(*(jnp.asarray(v)[:, None] for v in (a, om, ph)))
    ctrl = PD(output="payload")
    cp = ctrl.default_params(plant, 1e-3)
    sens, win, keys = (
        A.sensor_params(frac),
        A.metrics.window(),
        jax.random.split(jax.random.key(0), len(a)),
    )
    return A.simulate_ensemble(ctrl, spec, plant, cp, waves, sens, win, keys)


def test_rollout_matches_numpy_baseline():
    """Same PD + 0.3 s delay workload: JAX rollout against the bench's NumPy RK4."""
    a, om, ph = bench.workload(8, np.float64, seed=3)
    x_np = bench.numpy_baseline(a, om, ph, 3000, 1e-3, 300)
    res = _bench_pd(a, om, ph, record=True)
    # the trajectory's last row is the state at t = 2.999; step it once more with the NumPy
    # state instead: compare the state one step earlier in both
    x_jax_last = np.asarray(res.traj.x[:, -1, :])
    x_np_prev = bench.numpy_baseline(a, om, ph, 2999, 1e-3, 300)
    np.testing.assert_allclose(x_jax_last, x_np_prev.T, rtol=1e-9, atol=1e-12)
    assert x_np.shape == (4, 8)


def test_metrics_match_the_numpy_baseline_accumulating_the_same_terms():
    """The bench's equal-work NumPy baseline accumulates the same 15 per-step terms as the
    engine's in-step metrics (metrics.accumulate / merge over blocks, a 0.3 s delay): an
    independent check of the accumulation, and of the bench's claim that the work is equal."""
    a, om, ph = bench.workload(8, np.float64, seed=5)
    x_np, m_np = bench.numpy_baseline(a, om, ph, 3000, 1e-3, 300, metrics=True)
    np.testing.assert_array_equal(x_np, bench.numpy_baseline(a, om, ph, 3000, 1e-3, 300))
    res = _bench_pd(a, om, ph, record=False)
    assert set(m_np) <= set(res.metrics) and len(m_np) == 15
    assert np.all(m_np["slack_fraction"] > 0) or np.all(m_np["min_tension"] > 0)
    for k, v in m_np.items():
        np.testing.assert_allclose(np.asarray(res.metrics[k]), v, rtol=1e-9, atol=1e-12, err_msg=k)


def test_vmap_equals_loop():
    plant = pl.make_params()
    spec, frac = A.make_spec(1e-3, 2.0, {g: 0.2 for g in dl.GROUPS}, record=True)
    ctrl = PD()
    cp = ctrl.default_params(plant, 1e-3)
    amps = jnp.asarray([[0.4], [0.5], [0.6]])
    waves = wv.SineWave(
        amps, jnp.asarray([[4.6], [5.0], [5.4]]), jnp.asarray([[0.0], [1.0], [2.0]])
    )
    keys = jax.random.split(jax.random.key(0), 3)
    sens, win = A.sensor_params(frac), A.metrics.window()
    ens = A.simulate_ensemble(ctrl, spec, plant, cp, waves, sens, win, keys)
    for i in range(3):
        one = A.simulate(
            ctrl, spec, plant, cp, jax.tree.map(lambda x, i=i: x[i], waves), sens, win, keys[i]
        )
        np.testing.assert_allclose(
            np.asarray(ens.traj.x[i]), np.asarray(one.traj.x), rtol=1e-12, atol=1e-14
        )
        for k in one.metrics:
            np.testing.assert_allclose(
                float(ens.metrics[k][i]), float(one.metrics[k]), rtol=1e-12, equal_nan=True
            )


def test_member_chunks_change_nothing(monkeypatch):
    """SimSpec.member_bytes: an ensemble run in chunks of members (the last one filled by
    repeating the last member) gives the same results, time history and reverse- and
    forward-mode gradients as in one piece, also with the chunks and blocks sized for
    forward mode's tangent lanes (SimSpec.lanes); the checkpoint budget counts every chunk's
    rows, lanes included."""
    assert ro._member_chunks(1024, 8, 1 << 11, 32) == (4, 256)
    assert ro._member_chunks(256, 8, 1 << 11, 32) == (1, 256)  # fits: one piece
    assert ro._member_chunks(1021, 8, 1 << 10, 32) == (8, 128)  # 3 members repeated
    assert ro._member_chunks(1024, 8, 0, 32) == (1, 1024)  # 0: off
    assert ro._member_chunks(1024, 8, 1 << 7, 32) == (32, 32)  # not below 32 members
    with pytest.raises(ValueError, match="member_bytes = -1"):
        A.SimSpec(dt=1e-3, n_steps=10, member_bytes=-1)
    with pytest.raises(ValueError, match="member_min = 0"):
        A.SimSpec(dt=1e-3, n_steps=10, member_min=0)
    with pytest.raises(ValueError, match="lanes = 0"):
        A.SimSpec(dt=1e-3, n_steps=10, lanes=0)
    plant = pl.make_params()
    spec, frac = A.make_spec(1e-3, 1.5, {g: 0.2 for g in dl.GROUPS}, record=True, noise=True)
    ctrl = PD(output="payload")
    cp = ctrl.default_params(plant, 1e-3)
    n = 10
    waves = wv.SineWave(
        jnp.linspace(0.4, 0.6, n)[:, None],
        jnp.linspace(4.5, 5.5, n)[:, None],
        jnp.linspace(0.0, 6.0, n)[:, None],
    )
    keys = jax.random.split(jax.random.key(1), n)
    sens = A.sensor_params(frac, noise_std=jnp.full(dl.N_SIGNALS, 1e-3))
    win = A.metrics.window()
    one = dataclasses.replace(spec, member_bytes=0)
    chunks = dataclasses.replace(spec, member_bytes=4 * 8, member_min=1)  # 3 chunks of 4
    assert ro._member_chunks(n, 8, chunks.member_bytes, 1) == (3, 4)
    res = [A.simulate_ensemble(ctrl, s, plant, cp, waves, sens, win, keys) for s in (one, chunks)]
    assert res[1].traj.x.shape == (n, 1500, 4)
    for a, b in zip(jax.tree.leaves(res[0]), jax.tree.leaves(res[1]), strict=True):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-14, equal_nan=True
        )
    rows = []
    plan = ro._checkpoint_plan
    monkeypatch.setattr(
        ro, "_checkpoint_plan", lambda s, nb, b, r, *a: rows.append(r) or plan(s, nb, b, r, *a)
    )
    grads = []
    for s in (one, chunks):
        s = dataclasses.replace(s, record=False)

        def loss(c, s=s):
            r = ro._ensemble(ctrl, s, plant, c, waves, sens, win, keys)
            return jnp.mean(r.metrics["rms_payload_heave"])

        grads.append(jax.jit(jax.grad(loss))(cp))
    grads.append(jax.jit(jax.jacfwd(loss))(cp))  # forward mode, in chunks
    # the same with the rows counted 3 lanes wide (2 tangents): chunks of one member
    lanes = dataclasses.replace(chunks, record=False, lanes=3)
    assert ro._member_chunks(n, 8, lanes.member_bytes // 3, 1) == (10, 1)
    grads.append(jax.jit(jax.jacfwd(lambda c: loss(c, lanes)))(cp))
    # every chunk's rows, the repeated too
    assert rows == [n * 8, 3 * 4 * 8, 3 * 4 * 8, 10 * 1 * 8 * 3]
    for g in grads[1:]:
        for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(g), strict=True):
            np.testing.assert_allclose(float(b), float(a), rtol=1e-12)
    assert all(float(a) != 0 for a in jax.tree.leaves(grads[0]))


def test_grid_over_parameter_sets():
    plant = pl.make_params()
    plants = jax.tree.map(lambda v: jnp.stack([v, v]), plant)
    plants = plants._replace(equivalent_mass=jnp.asarray([3.8e3, 5.0e3]))
    spec, frac = A.make_spec(1e-3, 1.0, record=False)
    waves = jax.tree.map(lambda v: v[None], wv.thesis_w1())
    out = A.simulate_grid(
        NoControl(),
        spec,
        plants,
        (),
        waves,
        A.sensor_params(frac),
        A.metrics.window(),
        jax.random.split(jax.random.key(0), 1),
    )
    single = run(NoControl(), 1.0, plant=plant._replace(equivalent_mass=jnp.asarray(5.0e3)))
    assert float(out.metrics["rms_rope_extension"][1, 0]) == pytest.approx(
        float(single.metrics["rms_rope_extension"]), rel=1e-12
    )


def test_a_plant_per_member():
    """Plant leaves with the member axis: each member runs on its own plant (in one piece and
    in chunks), the controller's model one for all; the same as each member run alone."""
    plant = pl.make_params()
    n = 5
    masses = jnp.linspace(3.0e3, 5.0e3, n)
    gains = jnp.linspace(0.8, 1.2, n)
    mine = plant._replace(equivalent_mass=masses, winch_gain=gains)
    spec, frac = A.make_spec(1e-3, 1.5, {g: 0.2 for g in dl.GROUPS}, record=True)
    ctrl = PD(output="payload")
    cp = ctrl.default_params(plant, 1e-3)
    waves = wv.SineWave(
        jnp.linspace(0.4, 0.6, n)[:, None],
        jnp.linspace(4.5, 5.5, n)[:, None],
        jnp.linspace(0.0, 6.0, n)[:, None],
    )
    keys = jax.random.split(jax.random.key(1), n)
    sens, win = A.sensor_params(frac), A.metrics.window()
    chunks = dataclasses.replace(spec, member_bytes=2 * 8, member_min=1)  # 3 chunks of 2
    assert ro._member_chunks(n, 8, chunks.member_bytes, 1) == (3, 2)
    got = [
        A.simulate_ensemble(ctrl, s, mine, cp, waves, sens, win, keys, plant)
        for s in (spec, chunks)
    ]
    for i in range(n):
        alone = A.simulate(
            ctrl,
            spec,
            plant._replace(equivalent_mass=masses[i], winch_gain=gains[i]),
            cp,
            jax.tree.map(lambda a, i=i: a[i], waves),
            sens,
            win,
            keys[i],
            plant,
        )
        for res in got:
            for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(res), strict=True):
                np.testing.assert_allclose(np.asarray(b)[i], np.asarray(a), rtol=1e-10, atol=1e-14)
    # the members differ by their plants: the heavier, faster ones move otherwise
    rms = np.asarray(got[0].metrics["rms_rope_extension"])
    assert np.all(np.abs(np.diff(rms)) > 1e-6 * rms[0])
    with pytest.raises(ValueError, match="a plant per member needs the controller's model"):
        A.simulate_ensemble(ctrl, spec, mine, cp, waves, sens, win, keys)


def test_float32_close_to_float64():
    """Tolerance table: float32 metrics within 1e-3 relative (state rounding over 5000 steps)."""
    r64 = run(PD(), 5.0, delays={g: 0.5 for g in dl.GROUPS}, dtype=jnp.float64)
    r32 = run(PD(), 5.0, delays={g: 0.5 for g in dl.GROUPS}, dtype=jnp.float32)
    assert r32.traj.x.dtype == jnp.float32
    for k in ("max_abs_rope_extension", "rms_rope_extension", "rms_payload_heave", "rms_u"):
        assert float(r32.metrics[k]) == pytest.approx(float(r64.metrics[k]), rel=1e-3), k


@pytest.mark.parametrize("key", ["rms_rope_extension", "rms_payload_heave"])
def test_gradient_against_finite_differences(key):
    ctrl = PD()
    spec, frac = A.make_spec(1e-3, 4.0, {g: 0.25 for g in dl.GROUPS}, record=False)
    plant = pl.make_params()
    cp = ctrl.default_params(plant, 1e-3)
    f = w1_metric(ctrl, spec, frac, key)
    g_cp, g_pl = jax.jit(jax.grad(f, argnums=(0, 1)))(cp, plant)
    fj = jax.jit(f)
    checks = [("kp", cp, g_cp.kp), ("kd", cp, g_cp.kd)]
    for name in ("equivalent_mass", "rope_damping", "winch_time_constant", "youngs_modulus"):
        checks.append((name, plant, getattr(g_pl, name)))
    for name, tree, g in checks:
        v = float(getattr(tree, name))
        h = 1e-5 * abs(v)
        up = fj(
            *(
                (tree._replace(**{name: jnp.asarray(v + h)}), plant)
                if tree is cp
                else (cp, tree._replace(**{name: jnp.asarray(v + h)}))
            )
        )
        dn = fj(
            *(
                (tree._replace(**{name: jnp.asarray(v - h)}), plant)
                if tree is cp
                else (cp, tree._replace(**{name: jnp.asarray(v - h)}))
            )
        )
        fd = (float(up) - float(dn)) / (2 * h)
        assert float(g) == pytest.approx(fd, rel=1e-4, abs=1e-12 * abs(v) ** -1), name


def test_new_parameter_values_do_not_recompile():
    ctrl = PD()
    spec, frac = A.make_spec(1e-3, 0.5, {g: 0.1 for g in dl.GROUPS}, record=False)
    plant = pl.make_params()
    cp = ctrl.default_params(plant, 1e-3)
    args = (
        spec,
        plant,
        cp,
        wv.thesis_w1(),
        A.sensor_params(frac),
        A.metrics.window(),
        jax.random.key(0),
    )
    jax.block_until_ready(A.simulate(ctrl, *args))
    n = A.simulate._cache_size()
    args2 = (
        spec,
        plant._replace(equivalent_mass=jnp.asarray(4e3)),
        cp._replace(kp=jnp.asarray(0.9)),
        wv.sine_wave([0.3], [4.0], [0.1]),
        A.sensor_params(frac * 0 + 0.5),
        A.metrics.window(),
        jax.random.key(1),
    )
    jax.block_until_ready(A.simulate(ctrl, *args2))
    assert A.simulate._cache_size() == n


def test_blow_up_is_a_status_not_a_nan():
    ctrl = PD()
    plant = pl.make_params()
    cp = ctrl.default_params(plant, 1e-3)._replace(kp=jnp.asarray(-500.0), kd=jnp.asarray(-50.0))
    res = run(ctrl, 10.0, params=cp, delays={g: 0.1 for g in dl.GROUPS}, record=True)
    assert ro.STATUS[int(res.status)] in ("diverged", "nonfinite")
    assert np.isfinite(float(res.t_fail)) and float(res.t_fail) < 10.0
    assert all(np.isfinite(float(v)) for k, v in res.metrics.items() if not k.startswith("smooth"))
    ok = run(ctrl, 2.0, delays={g: 0.1 for g in dl.GROUPS})
    assert int(ok.status) == 0 and float(ok.t_fail) == np.inf


def test_actuator_limit_is_honoured():
    plant = pl.make_params()
    spec, frac = A.make_spec(1e-3, 3.0, {g: 0.2 for g in dl.GROUPS}, limits=True)
    ctrl = PD()
    cp = ctrl.default_params(plant, 1e-3)._replace(kp=jnp.asarray(5.0))
    res = A.simulate(
        ctrl,
        spec,
        plant,
        cp,
        wv.thesis_w1(),
        A.sensor_params(frac, u_max=0.2),
        A.metrics.window(),
        jax.random.key(0),
    )
    assert float(jnp.max(jnp.abs(res.traj.u))) <= 0.2 + 1e-12
    assert float(res.metrics["saturation_fraction"]) > 0


def test_saturation_under_a_control_period_counts_the_held_command():
    """With [sim] control_period = 10 ms the command is held for the period, and the saturation
    metrics count it at every step it is held (they counted it at one step in ten: 4.4 % for
    44 % on a run of SMC under a 1 rad/s winch limit). Open loop u = 2 sin t, limit 1 rad/s:
    against NumPy on the sampled command, and the applied input is the clipped, held one."""
    from ahc_jax import scenario as scn

    raw = {
        "plant": {"preset": "thesis", "max_winch_speed": 1.0},
        "controller": {"type": "open_loop", "amplitudes": [2.0], "omegas": [1.0], "phases": [0.0]},
        "sim": {"t_final": 20.0, "control_period": 0.01},
    }
    b = scn.build(scn.Scenario("held", raw), record=True)
    r = ro.simulate(b.controller, b.spec, b.plant, b.ctrl_params, b.wave, b.sensors, b.window, None)
    n = b.spec.n_steps
    t_held = (np.arange(n) // 10) * 10 * 1e-3  # each step's last update
    cmd = 2.0 * np.sin(t_held)
    np.testing.assert_allclose(np.asarray(r.traj.u), np.clip(cmd, -1.0, 1.0), atol=1e-12)
    excess = np.maximum(np.abs(cmd) - 1.0, 0.0)
    assert float(r.metrics["saturation_fraction"]) == pytest.approx(np.mean(excess > 0), abs=1e-12)
    rms = np.sqrt(np.mean(excess**2))
    assert float(r.metrics["rms_saturation_excess"]) == pytest.approx(rms, rel=1e-9)
    assert 0.3 < np.mean(excess > 0) < 0.8


def test_metrics_of_a_failed_run_cover_the_steps_before_it():
    """SMC on W1 with the 1 s delay and no prediction blows up in its second block, and the
    frozen tail holds inf/NaN: the metrics are those of the steps before the failed block
    (against NumPy on the recorded trajectory), with nothing leaking in from after it (the
    vmapped-rollout engine reported RMS 0 and a NaN chattering index here)."""
    from ahc_jax import scenario as scn

    raw = {
        "plant": {"preset": "thesis"},
        "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
        "sensors": {"delay": 1.0},
        "controller": {"type": "smc", "output": "payload"},
        "sim": {"t_final": 4.0},
    }
    sc = scn.Scenario("fail", raw)
    scn.validate(sc)
    b = scn.build(sc, record=True)
    res = ro.simulate(
        b.controller, b.spec, b.plant, b.ctrl_params, b.wave, b.sensors, b.window, None
    )
    assert ro.STATUS[int(res.status)] in ("diverged", "nonfinite")
    t, x, u = (np.asarray(a) for a in (res.traj.t, res.traj.x, res.traj.u))
    before = t < float(res.t_fail)
    assert before.any() and not np.all(np.isfinite(x[~before]))
    m = {k: float(v) for k, v in res.metrics.items()}
    assert m["rms_rope_extension"] == pytest.approx(np.sqrt(np.mean(x[before, 0] ** 2)), rel=1e-9)
    assert m["max_abs_rope_extension"] == pytest.approx(np.max(np.abs(x[before, 0])), rel=1e-12)
    assert m["rms_u"] == pytest.approx(np.sqrt(np.mean(u[before] ** 2)), rel=1e-9)
    du = np.abs(np.diff(np.concatenate([[0.0], u[before]])))
    assert m["chattering_index"] == pytest.approx(du.sum() / (before.sum() * 1e-3), rel=1e-9)
