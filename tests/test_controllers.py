"""NGPC gains, stability by relative degree, Lie-derivative laws, SMC gradients, prediction."""

import dataclasses
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run

from ahc_jax import delay as dl
from ahc_jax import plant as pl
from ahc_jax import rollout as ro
from ahc_jax import waves as wv
from ahc_jax.controllers import NGPC, SMC, SMCNGPC, FeedbackLinearisingPD
from ahc_jax.controllers.model_based import ngpc_gain, sliding_coefficients


@pytest.mark.parametrize("T", [0.1, 0.5, 2.0])
def test_ngpc_gain_closed_forms(T):
    np.testing.assert_allclose(np.asarray(ngpc_gain(jnp.asarray(T), 1)), [3 / (2 * T)], rtol=1e-10)
    np.testing.assert_allclose(
        np.asarray(ngpc_gain(jnp.asarray(T), 2)), [10 / (3 * T**2), 5 / (2 * T)], rtol=1e-10
    )
    # general ρ, order 0: K_i = ρ!(2ρ+1) / (i!(i+ρ+1)) T^(i−ρ)
    from math import factorial

    for rho in (3, 4):
        ref = [
            factorial(rho) * (2 * rho + 1) / (factorial(i) * (i + rho + 1)) * T ** (i - rho)
            for i in range(rho)
        ]
        np.testing.assert_allclose(np.asarray(ngpc_gain(jnp.asarray(T), rho)), ref, rtol=1e-8)


def test_ngpc_stable_up_to_rho_4_only():
    """Control order 0: s^ρ + K_{ρ−1} s^{ρ−1} + … + K_0 is Hurwitz for ρ ≤ 4, not for ρ = 5."""
    for rho in range(1, 6):
        k = np.asarray(ngpc_gain(jnp.asarray(1.0), rho))
        roots = np.roots(np.concatenate([[1.0], k[::-1]]))
        assert (np.max(roots.real) < 0) == (rho <= 4), (rho, roots)


def test_ngpc_gain_is_differentiable_in_the_horizon():
    g = jax.grad(lambda T: ngpc_gain(T, 2)[1])(jnp.asarray(0.5))
    assert float(g) == pytest.approx(-5 / (2 * 0.25), rel=1e-8)


def test_sliding_coefficients_binomial():
    np.testing.assert_allclose(
        np.asarray(sliding_coefficients(jnp.asarray(2.0), 3)), [4.0, 4.0, 1.0]
    )


_LAWS = [NGPC(), SMC(switching="sgn"), FeedbackLinearisingPD(output="payload"), SMCNGPC()]
_PAYLOAD_LAWS = [dataclasses.replace(c, output="payload") for c in _LAWS]


@pytest.mark.parametrize(
    "ctrl, wave",
    [(c, "W2") for c in _LAWS] + [(c, "W1") for c in _PAYLOAD_LAWS],
    ids=lambda c: c if isinstance(c, str) else f"{c.name}-{c.output}",
)
def test_no_delay_model_based_laws_track(ctrl, wave):
    """Without delay the model is exact: the regulated output decays exponentially, on the slow
    wave W2 and, for payload heave, on W1 (0.5 sin 5t, w⃛ = 62 m/s³: what the Lie derivatives
    of z must carry)."""
    res = run(ctrl, 20.0, wave=wv.thesis_w2() if wave == "W2" else wv.thesis_w1())
    x = np.asarray(res.traj.x)
    t = np.asarray(res.traj.t)
    y = x[:, 0] if ctrl.output == "rope" else np.asarray(res.traj.z)
    early = np.max(np.abs(y[(t > 0.5) & (t < 1.5)]))
    late = np.max(np.abs(y[t > 15.0]))
    # to zero, or to a residual below 0.1 mm: u is held over each 1 ms step while the winch
    # and the crane tip move (on W1 that leaves 2 mm of Δl under NGPC's gentle gains on Δl)
    assert late < max(0.2 * early, 1e-4), (early, late)
    assert int(res.status) == 0


@pytest.mark.parametrize(
    "ctrl", [SMC(output="rope"), SMC(output="payload")], ids=["rope", "payload"]
)
def test_output_derivatives_match_the_plant_trajectory(ctrl):
    """e, ė, …, e^(ρ−1) and e^(ρ) = L_F^ρ e + L_G L_F^(ρ−1) e · u from the controller's Lie
    derivatives against finite differences of the output along the plant's own trajectory
    (RK4 at 10 µs, W1 crane tip, u held): the crane tip's time derivatives must be in them."""
    plant = pl.make_params()
    wave = wv.thesis_w1()
    a, om = 0.5, 5.0
    rho = ctrl.relative_degree(plant)
    x = pl.State(*(jnp.asarray(v) for v in (0.03, -0.2, 0.4, 1.1)))
    u, t0, dt, h = 0.7, 1.3, 1e-5, 2e-3
    n = int(round(h / dt))

    def out(x, t):
        w = wv.crane_tip(wave, jnp.asarray(t))[0]
        return float(x[0]) if ctrl.output == "rope" else float(plant.winch_radius * x[2] + x[0] + w)

    ys, t = [out(x, t0)], t0
    x0 = x
    for _ in range(4 * n):  # from t0 over 4h; the derivatives are taken at t0 + 2h
        w3 = [wv.crane_tip(wave, jnp.asarray(t + c * dt))[1:] for c in (0.0, 0.5, 1.0)]
        x = pl.rk4_step(plant, x, u, tuple((q[0], q[1]) for q in w3), dt)
        t += dt
        if round((t - t0) / dt) % n == 0:
            ys.append(out(x, t))
            if len(ys) == 3:
                x0 = x
    y = np.asarray(ys)  # t0 + 0..4 h
    fd = [
        y[2],
        (y[3] - y[1]) / (2 * h),
        (y[3] - 2 * y[2] + y[1]) / h**2,
        (y[4] - 2 * y[3] + 2 * y[1] - y[0]) / (2 * h**3),
    ]
    tc = t0 + 2 * h
    ph = om * tc
    crane = tuple(
        jnp.asarray(v)
        for v in (
            a * np.sin(ph),
            a * om * np.cos(ph),
            -a * om**2 * np.sin(ph),
            -a * om**3 * np.cos(ph),
        )
    )
    e, lfr, lg = ctrl.errors(jnp.stack(x0), crane, plant, rho, jnp.asarray(om**2))
    got = np.concatenate([np.asarray(e), [float(lfr + lg * u)]])
    np.testing.assert_allclose(got, fd[: rho + 1], rtol=1e-4, atol=1e-6)


def test_switching_with_no_boundary_layer_is_sgn():
    """φ = 0 with sat or tanh switching is their limit, sgn, with a finite gradient (before,
    s/0 made the run non-finite where s = 0, as it is at rest: ``status = nonfinite``)."""
    from ahc_jax.controllers.model_based import switch

    s = jnp.asarray([-2.0, 0.0, 3e-9])
    for kind in ("sat", "tanh"):
        np.testing.assert_array_equal(switch(s, jnp.asarray(0.0), kind), jnp.sign(s))
        g = jax.grad(lambda p, k=kind: jnp.sum(switch(s, p, k)))(jnp.asarray(0.0))
        assert np.isfinite(float(g))
        np.testing.assert_allclose(
            switch(s, jnp.asarray(0.5), kind)[0], -1.0 if kind == "sat" else np.tanh(-4.0)
        )
    from ahc_jax import scenario as scn

    sc = scn.load("thesis-w2", ["controller.type=smc+ngpc", "controller.phi=0", "sim.t_final=2"])
    res = ro.simulate(*scn.build(sc, record=False).args())
    assert int(res.status) == 0 and np.isfinite(float(res.metrics["rms_rope_extension"]))


def test_smc_gradients_nonzero_and_right():
    ctrl = SMC(switching="tanh")
    plant = pl.make_params()
    spec, frac = ro.make_spec(1e-3, 3.0, record=False)

    def f(cp):
        r = ro._rollout(
            ctrl, spec, plant, cp, wv.thesis_w1(), ro.sensor_params(frac), ro.mt.window(), None
        )
        return r.metrics["rms_rope_extension"]

    cp = ctrl.default_params(plant, 1e-3)
    g = jax.jit(jax.grad(f))(cp)
    fj = jax.jit(f)
    for name in ("lam", "k", "phi", "eta"):
        v = float(getattr(cp, name))
        h = 1e-5 * v
        fd = (
            float(fj(cp._replace(**{name: jnp.asarray(v + h)})))
            - float(fj(cp._replace(**{name: jnp.asarray(v - h)})))
        ) / (2 * h)
        assert float(getattr(g, name)) != 0.0, name
        assert float(getattr(g, name)) == pytest.approx(fd, rel=1e-3, abs=1e-10), name


def test_smc_ngpc_blend_spans_the_two_laws():
    """smc+ngpc's blend β: at 0 (the default) with k = 0 it is the ngpc law of the same
    horizon, at 1 the smc law of the same λ, k, φ, η (1 s delay, harmonic prediction, payload
    output); between them the closed loop moves with β, and d/dβ of a metric matches central
    differences."""
    plant = pl.make_params()
    delays = {g: 1.0 for g in dl.GROUPS}
    kw = {"output": "payload", "predict": "harmonic", "delay_steps": 1000}
    both, ngpc, smc = SMCNGPC(**kw), NGPC(**kw), SMC(**kw)
    cp = both.default_params(plant, 1e-3)
    assert float(cp.blend) == 0.0 and both.tunable() == ("horizon", "lam", "k", "phi", "forget_s")

    def x(ctrl, params):
        return np.asarray(run(ctrl, 12.0, delays=delays, params=params).traj.x)

    ng = ngpc.default_params(plant, 1e-3)._replace(horizon=cp.horizon)
    np.testing.assert_allclose(x(both, cp._replace(k=cp.k * 0)), x(ngpc, ng), rtol=0, atol=1e-12)
    sp = smc.default_params(plant, 1e-3)
    as_smc = cp._replace(blend=cp.blend + 1, lam=sp.lam, k=sp.k, phi=sp.phi, eta=sp.eta)
    np.testing.assert_allclose(x(both, as_smc), x(smc, sp), rtol=0, atol=1e-12)

    spec, frac = ro.make_spec(1e-3, 12.0, delays, record=False)

    def f(beta):
        r = ro._rollout(
            both,
            spec,
            plant,
            cp._replace(blend=beta),
            wv.thesis_w1(),
            ro.sensor_params(frac),
            ro.mt.window(),
            None,
        )
        return r.metrics["rms_payload_heave"]

    fj, b, h = jax.jit(f), jnp.asarray(0.5), 1e-5
    fd = (float(fj(b + h)) - float(fj(b - h))) / (2 * h)
    g = float(jax.jit(jax.grad(f))(b))
    assert abs(float(fj(b)) - float(fj(b * 0))) > 1e-6  # β moves the closed loop
    assert g != 0.0 and g == pytest.approx(fd, rel=1e-4)


def test_delay_compensation_by_prediction_beats_no_prediction():
    delays = {g: 1.0 for g in dl.GROUPS}
    plain = run(SMC(output="payload"), 40.0, delays=delays, record=False)
    pred = run(SMC(output="payload", predict="harmonic", delay_steps=1000), 40.0, delays=delays)
    assert ro.STATUS[int(plain.status)] != "ok" or float(plain.metrics["rms_payload_heave"]) > 0.5
    t = np.asarray(pred.traj.t)
    assert int(pred.status) == 0
    assert np.max(np.abs(np.asarray(pred.traj.z)[t > 20])) < 0.15


def _w1_delayed(ctrl, plant_scale=1.0):
    """W1, 1 s on every channel, 40 s; max |Δl| after 10 s and the run. ``plant_scale``
    multiplies the plant's equivalent mass; the controller keeps the nominal model."""
    model = pl.make_params()
    plant = model._replace(equivalent_mass=model.equivalent_mass * plant_scale)
    spec, frac = ro.make_spec(1e-3, 40.0, {g: 1.0 for g in dl.GROUPS})
    cp = ctrl.default_params(model, 1e-3)
    args = (plant, cp, wv.thesis_w1(), ro.sensor_params(frac), ro.mt.window(), None, model)
    res = jax.jit(ro._rollout, static_argnums=(0, 1))(ctrl, spec, *args)
    t = np.asarray(res.traj.t)
    assert int(res.status) == 0
    return float(np.max(np.abs(np.asarray(res.traj.x)[t >= 10.0, 0]))), res


def test_smith_transition_predictor_on_w1_with_delay():
    """Issue 3's target: ≤ 5 mm max |Δl| after 10 s on W1 with a 1 s delay, by prediction —
    with the plant–model mismatch carried over the delay by Φ(τ) (the plain Smith form, which
    adds the mismatch as it was τ ago, leaves the rope mode ringing), also with a plant 10 %
    heavier than the controller's model; no action before the first measurement arrives."""
    smc = SMC(output="payload", predict="harmonic", delay_steps=1000)
    best, res = _w1_delayed(smc)
    plain, _ = _w1_delayed(dataclasses.replace(smc, smith="plain"))
    off_model, _ = _w1_delayed(smc, plant_scale=1.1)
    assert best < 5e-3 < plain, (best, plain)
    t = np.asarray(res.traj.t)
    assert np.all(np.asarray(res.traj.u)[t < 1.0] == 0.0)
    assert off_model < 5e-3, off_model


def test_a_sensor_fresher_than_the_compensated_delay_is_held_not_worse(tmp_path):
    """The Smith predictor compares readings with its model of τ ago: a rope or winch reading
    fresher than τ is held until it is τ old, so a faster sensor gives the run of the design's
    delay (before the hold, the undelayed winch encoder made W1's rms Δl 14.5x worse here), and
    the hold is noted; laws that do not compensate read every channel as delivered."""
    from ahc_jax import scenario as scn
    from ahc_jax import simulate_cmd as simc

    raw = {
        "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
        "sensors": {"delay": 1.0},
        "controller": {"type": "smc", "output": "payload", "predict": "harmonic"},
        "sim": {"t_final": 8.0, "t_eval_start": 4.0},
    }
    key = "rms_rope_extension"
    runs = {}
    for name, fresh in (("design", {}), ("encoder", {"delay_winch": 0.0})):
        sc = scn.Scenario(name, {**raw, "sensors": {"delay": 1.0, **fresh}})
        b, res = simc.run_scenario(sc)
        assert int(res.status) == 0
        runs[name] = (float(res.metrics[key]), simc.notes(sc, b.controller, simc.metrics_dict(res)))
    assert runs["encoder"][0] == pytest.approx(runs["design"][0], rel=1e-12), runs
    assert any("holds the winch readings (0 s late) to 1 s" in n for n in runs["encoder"][1])
    assert not any("holds" in n for n in runs["design"][1])
    # metrics.json records the hold and the notes ahc simulate prints
    simc.write_run(tmp_path, sc, b, res)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["held_readings"] == {"winch": {"sensor_s": 0.0, "read_s": 1.0}}
    assert m["notes"] == runs["encoder"][1]
    smc = SMC(output="payload", predict="harmonic", delay_steps=1000, crane_delay_steps=500)
    sensed = {"payload": 0.2, "rope": 0.0, "winch": 1.0, "crane": 0.25}
    held = smc.reading_delays(sensed, 1e-3)
    assert held == {"payload": 0.2, "rope": 1.0, "winch": 1.0, "crane": 0.5}
    for plain in (SMC(output="payload", delay_steps=1000), SMC(predict="harmonic")):
        assert plain.reading_delays(sensed, 1e-3) == sensed  # predict "none"; no delay steps
    # the other way round, a predictor set to span less than the delay, is noted
    short = {**raw, "controller": {**raw["controller"], "delay_steps": 500}}
    ctrl, _ = scn.make_controller(scn.Scenario("short", short))
    m = {"slack_fraction": 0.0, "compensation_efficiency": 0.5, "status": "ok"}
    said = simc.notes(scn.Scenario("short", short), ctrl, m)
    assert any("rope 1 s late, compensated 0.5 s, winch 1 s late" in n for n in said), said
    assert not any("predictor spans less" in n for n in runs["encoder"][1] + runs["design"][1])
    # by hand: make_spec reads the delays as the controller does
    spec, frac = ro.make_spec(1e-3, 2.0, sensed, controller=smc)
    assert spec.layout.steps == (200, 1000, 1000, 500) and not np.any(frac)
    assert ro.make_spec(1e-3, 2.0, sensed)[0].layout.steps == (200, 0, 1000, 250)
    # a hand-made spec that leaves the fresher readings unheld is warned of when traced
    plant = pl.make_params()
    cp = smc.default_params(plant, 1e-3)

    def trace(spec_frac):
        spec_, frac_ = spec_frac
        args = (plant, cp, wv.thesis_w1(), ro.sensor_params(frac_), ro.mt.window(), None)
        jax.eval_shape(lambda: ro.simulate(smc, spec_, *args))

    fresh = r"smc: readings fresher .*crane 250 steps late, designed for 0.5 s; rope 0 steps"
    with pytest.warns(UserWarning, match=fresh):
        trace(ro.make_spec(1e-3, 2.0, sensed, record=False))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trace(ro.make_spec(1e-3, 2.0, sensed, record=False, controller=smc))


def test_wiener_crane_prediction_beats_harmonic_on_an_irregular_sea():
    """JONSWAP Hs 3 / Tp 9 through the RAO, 1 s delay on every channel: predicting the crane tip
    with the spectrum's optimal linear predictor leaves less payload heave than the rotation at
    the estimated dominant frequency, and stays under the prediction bound."""
    from ahc_jax import scenario as scn
    from ahc_jax import simulate_cmd as simc

    eta = {}
    for pred in ("harmonic", "wiener"):
        raw = {
            "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "seed": 2, "rao": {}},
            "sensors": {"delay": 1.0},
            "controller": {"type": "smc", "output": "payload", "predict": pred},
            "sim": {"t_final": 60.0, "t_eval_start": 15.0},
        }
        _, res = simc.run_scenario(scn.Scenario(pred, raw))
        assert int(res.status) == 0
        eta[pred] = float(res.metrics["compensation_efficiency"])
    bound = simc.efficiency_bound_for(scn.Scenario("b", raw))
    assert eta["harmonic"] + 0.03 < eta["wiener"] < bound


def test_slower_control_period_keeps_delay_compensation():
    """[sim] control_period = 10 ms: the Smith predictor's internal model, jerk difference and
    forgetting advance by the period between calls (advancing them by dt made the loop diverge),
    so W1 with the 1 s delay is still held within 5 mm after 10 s; a delay that is not a whole
    number of periods is refused."""
    from ahc_jax import scenario as scn

    def built(period):
        raw = {
            "plant": {"preset": "thesis"},
            "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
            "sensors": {"delay": 1.0},
            "controller": {"type": "smc", "output": "payload", "predict": "harmonic"},
            "sim": {"t_final": 20.0, "control_period": period},
        }
        sc = scn.Scenario("cp", raw)
        scn.validate(sc)
        return scn.build(sc, record=True)

    b = built(0.01)
    assert b.controller.control_every == 10 and b.spec.control_every == 10
    r = ro.simulate(b.controller, b.spec, b.plant, b.ctrl_params, b.wave, b.sensors, b.window, None)
    t, dl = np.asarray(r.traj.t), np.asarray(r.traj.x[:, 0])
    assert int(r.status) == 0
    assert np.max(np.abs(dl[t >= 10.0])) < 5e-3
    # the 1 s delay is not a whole number of 3 ms periods: named as the [sensors] delay
    with pytest.raises(
        scn.ScenarioError, match=r"readings' delay, 1 s, .* control_period = 0\.003 s"
    ):
        built(0.003)


def test_a_control_period_scans_period_by_period(monkeypatch):
    """With [sim] control_period = 10 ms the engine runs the control law once per period (a
    scan of periods, each the update then 10 plant steps under the held input) instead of every
    step with the result discarded: the same metrics, time history and reverse-mode gradient
    as step by step, with noise, a winch limit, a rate limit, a fractional delay below one
    step on the crane-tip MRU (read as delivered: its predictor spans round(0.4) = 0 steps;
    on the winch encoder the law would hold it to the 0.5 s it compensates) and the Smith
    predictor's own delay line (SMC+NGPC)."""
    from ahc_jax import scenario as scn

    raw = {
        "plant": {"preset": "thesis", "max_winch_speed": 4.0},
        "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "rao": {}},
        "sensors": {
            "delay": 0.5,
            "delay_crane": 0.0004,
            "rate_limit": 200.0,
            "noise_payload": 1e-3,
            "noise_crane": 1e-3,
        },
        "controller": {"type": "smc+ngpc", "output": "payload", "predict": "harmonic"},
        "sim": {"t_final": 4.0, "control_period": 0.01},
    }
    sc = scn.Scenario("period", raw)
    scn.validate(sc)
    runs = {}
    for by_period in (True, False):
        monkeypatch.setattr(ro, "_BY_PERIOD", by_period)
        b = scn.build(sc, record=True, n_members=3)
        assert b.spec.control_every == 10 and b.spec.noise and b.spec.rate_limited
        crane = dl.GROUPS.index("crane")
        assert b.spec.layout.steps[crane] == 0 and float(b.sensors.frac[crane]) > 0.39

        def run(cp, b=b):
            args = (b.plant, cp, b.wave, b.sensors, b.window, b.key)
            return ro._ensemble(b.controller, b.spec, *args)

        def loss(cp, run=run):
            res = run(cp)
            return jnp.mean(res.metrics["rms_payload_heave"]), res

        # fresh functions per variant: the engine reads _BY_PERIOD when it traces; the run
        # and its gradient in one compilation (the run is the gradient's primal)
        (_, res), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(b.ctrl_params)
        runs[by_period] = (res, grad)
    (a, ga), (c, gc) = runs[True], runs[False]
    assert np.array_equal(np.asarray(a.status), np.asarray(c.status))
    assert np.all(np.asarray(a.status) == 0)
    for k in a.metrics:
        np.testing.assert_allclose(a.metrics[k], c.metrics[k], rtol=1e-10, atol=1e-14, err_msg=k)
    for name in ("x", "u", "z", "tension"):
        np.testing.assert_allclose(
            getattr(a.traj, name), getattr(c.traj, name), rtol=1e-10, atol=1e-12, err_msg=name
        )
    # the input is held over each period: 10 equal values per update
    u = np.asarray(a.traj.u)[0]
    assert np.array_equal(u.reshape(-1, 10), np.repeat(u[::10, None], 10, axis=1))
    for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gc), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-14)
    assert any(float(np.max(np.abs(g))) > 0 for g in jax.tree.leaves(ga))


def test_a_rate_limit_under_a_control_period_moves_the_input_at_its_rate(monkeypatch):
    """[sensors] rate_limit with [sim] control_period = 10 ms: each update moves the held input
    by at most rate_limit × 10 ms, so over 1 s it can move by rate_limit (the crane-tip
    feedforward asks for more on this sea, so the limit binds). Before, the limit was applied
    per step to a held input, which moved it at a tenth of the rate (0.05 in 1 s for 0.5 /s).
    The same step by step and period by period (FIR: a law with a crane-tip filter)."""
    from ahc_jax import scenario as scn

    rate, period = 0.5, 0.01
    for law, modes in (("feedforward", (False,)), ("fir", (True, False))):
        raw = {
            "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "rao": {}},
            "sensors": {"delay": 0.2, "rate_limit": rate},
            "controller": {"type": law},
            "sim": {"t_final": 20.0, "control_period": period},
        }
        sc = scn.Scenario("rate", raw)
        scn.validate(sc)
        us = []
        for by_period in modes:
            monkeypatch.setattr(ro, "_BY_PERIOD", by_period)
            b = scn.build(sc, record=True)
            args = (b.plant, b.ctrl_params, b.wave, b.sensors, b.window, b.key)
            res = ro.simulate(b.controller, b.spec, *args)
            assert int(res.status) == 0
            us.append(np.asarray(res.traj.u))
        u = us[0]
        for other in us[1:]:
            np.testing.assert_allclose(other, u, rtol=1e-12, atol=1e-15)
        steps = int(round(period / 1e-3))
        held = u.reshape(-1, steps)
        assert np.array_equal(held, np.repeat(held[:, :1], steps, axis=1)), law  # held
        jumps = np.abs(np.diff(held[:, 0]))
        assert jumps.max() <= rate * period * (1 + 1e-9), law
        moved = np.abs(u[1000:] - u[:-1000]).max()  # over 1 s
        assert 0.99 * rate <= moved <= rate * (1 + 1e-9), (law, moved)


def _fir_scenario(controller, t_final=20.0, period=None):
    from ahc_jax import scenario as scn

    raw = {
        "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "rao": {}},
        "sensors": {"delay": 0.5},
        "controller": controller,
        "sim": {"t_final": t_final} | ({"control_period": period} if period else {}),
    }
    sc = scn.Scenario("fir", raw)
    scn.validate(sc)
    return sc


def test_fir_with_a_unit_newest_tap_is_the_plain_feedforward():
    """taps = (1, 0, …): the FIR law is the feedforward law on the delayed readings, on an
    ensemble of irregular seas (the same metrics to round-off); with a control period of 5 ms
    too."""
    from ahc_jax import scenario as scn

    for period in (None, 0.005):
        out = []
        for ctrl in ({"type": "feedforward"}, {"type": "fir", "n_taps": 8, "sample_s": 0.1}):
            b = scn.build(_fir_scenario(ctrl, 20.0, period), record=False, n_members=3)
            args = (b.plant, b.ctrl_params, b.wave, b.sensors, b.window, b.key)
            r = ro.simulate_ensemble(b.controller, b.spec, *args)
            assert np.all(np.asarray(r.status) == 0)
            out.append({k: np.asarray(r.metrics[k]) for k in ("rms_payload_heave", "rms_u")})
        for k in out[0]:
            np.testing.assert_allclose(out[1][k], out[0][k], rtol=1e-12, err_msg=k)
        assert np.all(out[0]["rms_u"] > 0.1)


def _fir_filtered(ctrl, cp, plant, t, wd, wdd, dt):
    """The FIR's (v̂, â) at times ``t`` from the crane-tip readings ``wd``, ``wdd``."""

    def body(fs, x):
        ti, a, b = x
        out, fs = ctrl.crane_filter(cp, fs, ro.CraneReading(a * 0.0, a, b), ti, dt)
        return fs, out

    fs = ctrl.crane_init(None, plant, dt)
    xs = (jnp.asarray(t), jnp.asarray(wd), jnp.asarray(wdd))
    return [np.asarray(o) for o in jax.lax.scan(body, fs, xs)[1]]


def test_fir_taps_are_exact_delays_of_linear_signals():
    """Tap j of the FIR history reads the crane-tip rate jΔ ago exactly for a signal linear in
    time (interpolated between samples), once the history has filled; â reads ẅ the same way."""
    from ahc_jax.controllers import FIRFeedforward

    ctrl = FIRFeedforward(n_taps=5, sample_s=0.02)
    plant = pl.make_params()
    dt = 1e-3
    k = np.arange(400)
    t = k * dt
    wd, wdd = 0.3 + 0.7 * t, -1.0 + 2.0 * t
    for j in range(5):
        cp = ctrl.default_params(plant, dt)._replace(taps=jnp.zeros(5).at[j].set(1.0))
        v, a = _fir_filtered(ctrl, cp, plant, t, wd, wdd, dt)
        full = t >= 5 * 0.02
        np.testing.assert_allclose(v[full], (0.3 + 0.7 * (t - 0.02 * j))[full], atol=1e-12)
        np.testing.assert_allclose(a[full], (-1.0 + 2.0 * (t - 0.02 * j))[full], atol=1e-12)


def test_fir_starts_from_the_plain_feedforward_while_its_history_fills():
    """Start-up (controllers/fir.py): whatever the taps, v̂ and â are the plain feedforward's
    readings at t = 0 and the filter's once the history is full (t ≥ pΔ); in between the blend
    β·(filter of the history, zeros before t = 0) + (1 − β)·reading, β = t/(pΔ)."""
    from ahc_jax.controllers import FIRFeedforward

    d, p = 0.02, 5
    ctrl = FIRFeedforward(n_taps=p, sample_s=d)
    plant = pl.make_params()
    dt = 1e-3
    taps = np.asarray([2.0, -3.0, 0.5, 1.5, -0.7])  # far from the plain feedforward (1, 0, …)
    cp = ctrl.default_params(plant, dt)._replace(taps=jnp.asarray(taps))
    t = np.arange(300) * dt

    def expected(c0, c1):
        """The blend for the reading c0 + c1·t, sampled every Δ from t = 0 (zeros before,
        linear between samples)."""

        def hist(s):
            return np.where(s >= 0, c0 + c1 * s, np.where(s >= -d, (1 + s / d) * c0, 0.0))

        fir = sum(h * (c0 + c1 * t if j == 0 else hist(t - j * d)) for j, h in enumerate(taps))
        beta = np.minimum(t / (p * d), 1.0)
        return beta * fir + (1 - beta) * (c0 + c1 * t)

    v, a = _fir_filtered(ctrl, cp, plant, t, 0.3 + 0.7 * t, -1.0 + 2.0 * t, dt)
    assert v[0] == 0.3 and a[0] == -1.0  # the plain feedforward's readings
    np.testing.assert_allclose(v, expected(0.3, 0.7), atol=1e-12)
    np.testing.assert_allclose(a, expected(-1.0, 2.0), atol=1e-12)


def test_fir_feedforward_while_its_history_fills_uses_the_taps_it_has():
    """type = "fir", fir_start = "wiener": row k of the start table weighs the k taps that
    hold readings (tap 0 from the delay τ on; row 0, zeros, before), moving from row k − 1's
    to row k's over the sample after the k-th arrives; the tuned taps take over from the last
    row over the sample after the history is full; all of it engaged by the smooth step
    g = 3x² − 2x³, x = (t − τ)/engage_s. Readings linear in time from τ, the first one
    repeated before it (as the delay line gives them): with row k the unit on tap k − 1, the
    oldest it may read, each row's part is the reading line (k − 1)Δ back exactly; counting
    one tap too many reads the repeated first reading, and the test sees it."""
    from ahc_jax.controllers import FIRFeedforward
    from ahc_jax.controllers.base import StaticTable

    plant = pl.make_params()
    dt, d, p, n = 1e-3, 0.02, 6, 30
    rows = np.vstack([np.zeros(p), np.eye(p)])  # row k: the unit on tap k − 1
    kw = dict(n_taps=p, sample_s=d, fir_start="wiener", crane_delay_steps=n, engage_s=0.0)
    ctrl = FIRFeedforward(start=StaticTable(rows), **kw)
    taps = np.asarray([2.0, -3.0, 0.5, 1.5, -0.7, 0.4])  # the tuned filter, far from row p
    cp = ctrl.default_params(plant, dt)._replace(taps=jnp.asarray(taps))
    t = np.arange(300) * dt
    tau = n * dt
    steps = np.round(t / dt).astype(int)
    c = np.clip((steps // 20 * 20 - n) // 20, 0, p + 1)  # taps j >= 1 reading from τ on
    k = np.where(steps >= n, 1 + c, 0)
    # a tap j >= 1 comes on a sample; tap 0 at τ, mid-sample here (30 steps, 20 a sample)
    alpha = np.where(k == 1, np.clip((steps - n) / 20, 0, 1), (steps % 20) / 20)
    assert k.max() == p + 2 and (k == p + 1).sum() == 20  # the take-over sample is run
    for c0, c1 in ((0.3, 0.7), (-1.0, 2.0)):
        read = c0 + c1 * np.maximum(t, tau)
        filt = sum(h * (c0 + c1 * np.maximum(t - j * d, tau)) for j, h in enumerate(taps))

        def part(j, filt=filt, c0=c0, c1=c1):
            own = np.where(j > p, filt, c0 + c1 * (t - (np.minimum(j, p) - 1) * d))
            return np.where(j > 0, own, 0.0)

        expected = alpha * part(k) + (1 - alpha) * part(k - 1)
        v = _fir_filtered(ctrl, cp, plant, t, read, read, dt)
        for got in v:  # v̂ and â: the same filter on both
            np.testing.assert_allclose(got, expected, atol=1e-12)
            # continuous from zero, at each sample and where the taps take over
            assert np.abs(np.diff(got)).max() < 60 * abs(c1) * dt
        np.testing.assert_allclose(v[0][k == p + 2], filt[k == p + 2], atol=1e-12)
        # engaged over 0.05 s from τ
        x = np.clip((t - tau) / 0.05, 0.0, 1.0)
        eng = dataclasses.replace(ctrl, engage_s=0.05)
        got = _fir_filtered(eng, cp, plant, t, read, read, dt)[0]
        np.testing.assert_allclose(got, x * x * (3 - 2 * x) * expected, atol=1e-12)
    # one tap further back than the count allows reads the repeated first reading
    early = np.vstack([np.zeros((1, p)), np.eye(p)[1:], np.eye(p)[-1:]])  # row k: tap k
    got = _fir_filtered(
        dataclasses.replace(ctrl, start=StaticTable(early)), cp, plant, t, read, read, dt
    )[0]
    assert np.abs(got - expected)[(k >= 2) & (k <= p)].max() > 0.5 * 2.0 * d


@pytest.mark.parametrize(
    "bad,needle",
    [
        ({"sample_s": 0.2505}, r"\[controller\] sample_s = 0.2505: must be a multiple of the"),
        # the Wiener crane-tip predictor's history goes through the same check
        (
            {"type": "smc", "predict": "wiener", "sample_s": 0.2005},
            r"\[controller\] sample_s = 0.2005: must be a multiple of the control period",
        ),
        ({"n_taps": 0}, r"\[controller\] n_taps = 0: must be an integer >= 1"),
        ({"taps": [1.0, 0.0]}, r"\[controller\] taps: must be an array of shape \[32\]"),
        (
            {"type": "smc", "predict": "harmonic", "taps": "wiener"},
            r"\[controller\] taps: a setting of predict = 'fir' only",
        ),
        ({"tune_basis": "white"}, r"\[controller\] tune_basis = 'white': use 'taps' or"),
        (
            {"type": "smc", "predict": "fir", "fir_start": "taylor"},
            r"\[controller\] fir_start = 'taylor': use one of \['harmonic', 'wiener'\]",
        ),
        ({"fir_start": "harmonic"}, r"\[controller\] fir_start = 'harmonic': use one of \['blend'"),
        ({"crane_delay_steps": -2}, r"\[controller\] crane_delay_steps = -2: must be an integer"),
        ({"engage_s": -1.0}, r"\[controller\] engage_s = -1.0: must be >= 0"),
        (
            {"type": "smc", "predict": "fir", "sample_s": 0.2505},
            r"\[controller\] sample_s = 0.2505: must be a multiple of the control period",
        ),
    ],
)
def test_fir_and_sampled_history_bad_settings_are_refused_by_name(bad, needle):
    from ahc_jax import scenario as scn

    with pytest.raises(scn.ScenarioError, match=needle):
        _fir_scenario({"type": "fir", **bad})


def test_fir_wiener_taps_predict_a_regular_wave_and_beat_the_plain_feedforward():
    """prediction.fir_taps: on one sine the optimal FIR predicts the crane-tip rate over the
    delay exactly (to the noise floor); on a JONSWAP sea its taps (``taps = "wiener"``) leave
    less payload heave than the plain feedforward (taps = (1, 0, …)), in the closed loop."""
    from ahc_jax import prediction
    from ahc_jax import scenario as scn
    from ahc_jax import simulate_cmd as simc

    tau, d = 1.0, 0.25
    h = prediction.fir_taps((np.asarray([0.5]), np.asarray([0.7])), tau, 4, d)
    t = np.linspace(20.0, 40.0, 501)
    rate = lambda s: 0.35 * np.cos(0.7 * s + 0.3)  # noqa: E731
    pred = sum(h[j] * rate(t - tau - j * d) for j in range(4))
    np.testing.assert_allclose(pred, rate(t), atol=1e-3 * 0.35)
    eff = {}
    for taps in ("plain", "wiener"):
        ctrl = {"type": "fir"} | ({"taps": "wiener"} if taps == "wiener" else {})
        raw = {
            "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "seed": 2, "rao": {}},
            "sensors": {"delay": 1.0},
            "controller": ctrl,
            "sim": {"t_final": 60.0, "t_eval_start": 15.0},
        }
        _, res = simc.run_scenario(scn.Scenario(taps, raw))
        assert int(res.status) == 0
        eff[taps] = float(res.metrics["compensation_efficiency"])
    assert eff["plain"] + 0.3 < eff["wiener"] < simc.efficiency_bound_for(scn.Scenario("b", raw))


def test_a_design_for_the_longest_delay_serves_every_shorter_one():
    """[controller] design_delay_s: the law designed for that delay on every channel, not
    [sensors]' (the Smith predictor's and the crane-tip predictor's horizons); a fresher
    reading is held to it, so readings 1 s late run exactly as readings 1.2 s late do, and as
    the steps pinned by hand; a law that compensates nothing, or a bad value, is one line."""
    from ahc_jax import scenario as scn
    from ahc_jax import simulate_cmd as simc

    raw = {
        "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
        "controller": {"type": "smc", "output": "payload", "predict": "harmonic"},
        "sim": {"t_final": 6.0, "t_eval_start": 3.0},
    }
    design = {"design_delay_s": 1.2}
    by_hand = {"delay_steps": 1200, "crane_delay_steps": 1200}
    runs = {}
    for name, delay, extra in (("1.0", 1.0, design), ("1.2", 1.2, design), ("hand", 1.2, by_hand)):
        ctrl = {**raw["controller"], **extra}
        sc = scn.Scenario(name, {**raw, "sensors": {"delay": delay}, "controller": ctrl})
        b, res = simc.run_scenario(sc)
        runs[name] = (simc.metrics_dict(res), simc.notes(sc, b.controller, simc.metrics_dict(res)))
        assert b.controller.delay_steps == 1200 and b.controller.crane_steps == 1200
    for k in ("rms_rope_extension", "rms_payload_heave", "rms_u"):
        assert runs["1.0"][0][k] == pytest.approx(runs["1.2"][0][k], rel=1e-12)
        assert runs["hand"][0][k] == pytest.approx(runs["1.2"][0][k], rel=1e-12)
    assert any("holds the rope readings (1 s late) to 1.2 s" in n for n in runs["1.0"][1])
    for table, message in (
        ({"type": "pd"}, "design_delay_s = 1.2: type = 'pd' compensates no delay"),
        ({"type": "smc"}, "design_delay_s = 1.2: predict = 'none' compensates no delay"),
        ({"type": "smc", "predict": "harmonic"}, None),
        ({"type": "fir"}, None),
    ):
        sc = scn.Scenario("t", {"controller": {**table, **design}})
        if message is None:
            scn.make_controller(sc)
        else:
            with pytest.raises(scn.ScenarioError, match=r"^\[controller\] " + message):
                scn.make_controller(sc)
    for bad, why in ((-1.0, "must be >= 0"), ("1.2", "must be a number")):
        table = {"type": "smc", "predict": "harmonic", "design_delay_s": bad}
        sc = scn.Scenario("t", {"controller": table})
        with pytest.raises(scn.ScenarioError, match=r"^\[controller\] design_delay_s = .*" + why):
            scn.make_controller(sc)


def _js9_run(sensors, controller, t_final=30.0):
    """(metrics dict, notes) of one JONSWAP Tp 9 s member (seed 0) under ``controller``."""
    from ahc_jax import scenario as scn
    from ahc_jax import simulate_cmd as simc

    raw = {
        "plant": {"max_winch_speed": 4.0},
        "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "seed": 0, "rao": {}},
        "sensors": sensors,
        "controller": controller,
        "sim": {"t_final": t_final, "t_eval_start": 10.0},
    }
    sc = scn.Scenario("js9", raw)
    b, res = simc.run_scenario(sc)
    m = simc.metrics_dict(res)
    return m, simc.notes(sc, b.controller, m)


def test_tuned_fir_taps_predict_over_the_delay_they_were_tuned_for():
    """[controller] taps_delay_s pins the delay FIR taps predict over (the shipped gain sets,
    and tuned.toml, have it beside their tuned taps): a fresher crane-tip reading is held to
    it, and the winch reading as late as the crane tip, so the shipped 1 s taps read 0.5 s
    late (or the winch undelayed) give the 1 s run. Unpinned, they predict 0.5 s past the
    present (over 100 s: rms payload heave 0.51 m against 0.057 m)."""
    key = "rms_payload_heave"
    shipped = {"tuned": "fir-js9-delay"}
    design, said = _js9_run({"delay": 1.0}, shipped)
    assert not any("holds" in n for n in said), said
    fresher, said = _js9_run({"delay": 0.5}, shipped)
    assert fresher[key] == pytest.approx(design[key], rel=1e-12)
    assert any(
        "holds the winch readings (0.5 s late) to 1 s: as late as the crane tip" in n
        and "the crane readings (0.5 s late) to 1 s: the delay its taps predict over" in n
        for n in said
    ), said
    encoder, said = _js9_run({"delay": 1.0, "delay_winch": 0.0}, shipped)
    assert encoder[key] == pytest.approx(design[key], rel=1e-12)
    # the same taps predicting over the sensor's 0.5 s (the table's key overrides the set's)
    unpinned, said = _js9_run({"delay": 0.5}, shipped | {"crane_delay_steps": 500})
    assert not any("holds" in n for n in said), said
    assert unpinned[key] > 3 * design[key], (unpinned[key], design[key])
    # the model-based laws' fir predictor gives the taps' reason for its crane-tip hold
    taps_reason = SMC(predict="fir", delay_steps=500).hold_reason("crane")
    assert taps_reason.startswith("the delay its taps predict over ([controller] taps_delay_s")
    assert SMC(predict="harmonic").hold_reason("crane").startswith("the delay its predictor")
    assert SMC(predict="fir").hold_reason("rope") == SMC().hold_reason("rope")
    # a staler sensor than the taps' delay is noted, naming the key that pins it
    _, said = _js9_run({"delay": 1.0}, shipped | {"taps_delay_s": 0.5}, t_final=12.0)
    assert any("crane 1 s late, compensated 0.5 s" in n and "taps_delay_s" in n for n in said)


def test_tuned_scenario_writes_the_delay_of_tuned_taps(tmp_path):
    """optimize.report.tuned_scenario: tuned FIR taps (type = "fir", or predict = "fir") get
    taps_delay_s, the delay they predict over; gains alone, or a table that pins the delay
    already, get none."""
    from ahc_jax import scenario as scn
    from optimize.report import tuned_scenario

    def written(controller, params):
        sc = scn.Scenario("t", {"sensors": {"delay": 0.75}, "controller": controller})
        return tuned_scenario(sc, params, tmp_path)["controller"]

    fir = {"type": "fir", "n_taps": 4, "sample_s": 0.25}
    assert written(fir, {"taps": [1.0, 0.0, 0.0, 0.0]})["taps_delay_s"] == 0.75
    assert "taps_delay_s" not in written(fir, {"k_pos": 0.3})
    pinned = written(fir | {"taps_delay_s": 1.0}, {"taps": [1.0, 0.0, 0.0, 0.0]})
    assert pinned["taps_delay_s"] == 1.0
    steps = written(fir | {"crane_delay_steps": 400}, {"taps": [1.0, 0.0, 0.0, 0.0]})
    assert "taps_delay_s" not in steps
    smc = {"type": "smc", "output": "payload", "predict": "fir", "history_s": 1.0}
    assert written(smc, {"lam": 2.0, "taps": [1.0] + [0.0] * 4})["taps_delay_s"] == 0.75
    assert "taps_delay_s" not in written(smc | {"predict": "harmonic"}, {"lam": 2.0})


@pytest.mark.parametrize(
    "controller, message",
    [
        ({"type": "pd", "taps_delay_s": 1.0}, r"taps_delay_s = 1.0: type = 'pd' has no FIR taps"),
        (
            {"type": "smc", "predict": "harmonic", "taps_delay_s": 1.0},
            r"taps_delay_s = 1.0: this law has no FIR taps \(type = 'fir', or predict = 'fir'\)",
        ),
        (
            {"type": "fir", "taps_delay_s": 1.0, "crane_delay_steps": 10},
            r"taps_delay_s = 1.0: crane_delay_steps sets the same delay \(give one\)",
        ),
        ({"type": "fir", "taps_delay_s": -1.0}, r"taps_delay_s = -1.0: must be >= 0 \(s\)"),
        ({"type": "fir", "taps_delay_s": "1"}, r"taps_delay_s = '1': must be a number \(s\)"),
        ({"type": "fir", "taps_delay_s": True}, r"taps_delay_s = true: must be a number \(s\)"),
    ],
)
def test_taps_delay_errors_name_the_key(controller, message):
    from ahc_jax import scenario as scn

    sc = scn.Scenario("t", {"sensors": {"delay": 1.0}, "controller": controller})
    with pytest.raises(scn.ScenarioError, match=r"^\[controller\] " + message):
        scn.make_controller(sc)


def test_designed_by_hand_equals_the_scenario_and_names_what_is_missing():
    """Controller.designed / design_value: the design-time tables (Wiener predictor, FIR taps
    and whitening basis) built from a hand-made Design equal those a scenario builds, and a
    Design without a sea state is refused naming the setting that asked for one."""
    from ahc_jax import prediction
    from ahc_jax import scenario as scn
    from ahc_jax.controllers import FIRFeedforward
    from ahc_jax.controllers.base import Design

    sea = wv.sea_state(3.0, 9.0, None, (0.8, 0.2))  # the scenario's [wave]: DNV γ, RAO
    design = Design(0.001, {"crane": 0.5}, 6.0, lambda what, instead: sea)
    sc = _fir_scenario({"type": "fir", "taps": "wiener", "tune_basis": "whitened"})
    ctrl, params = scn.make_controller(sc)
    by_hand = FIRFeedforward(tune_basis="whitened", crane_delay_steps=500).designed(design)
    assert by_hand == ctrl and by_hand.basis is not None
    # fir_start = "wiener": the start table for the crane channel's delay (tap 0: the reading)
    sc = _fir_scenario({"type": "fir", "fir_start": "wiener"})
    start = FIRFeedforward(fir_start="wiener", crane_delay_steps=500).designed(design)
    assert start == scn.make_controller(sc)[0] and start.start is not None
    rows = prediction.fir_start_taps(sea, 0.5, start.n_taps, start.sample_s, omega_max=6.0)
    np.testing.assert_array_equal(start.start.a, rows)
    taps = by_hand.design_value("taps", "wiener", design)
    np.testing.assert_allclose(np.asarray(params.taps), taps, rtol=1e-12)
    np.testing.assert_array_equal(
        taps, prediction.fir_taps(sea, 0.5, by_hand.n_taps, by_hand.sample_s, 6.0)
    )
    assert by_hand.design_value("taps", [1.0, 2.0], design) == [1.0, 2.0]  # given: kept
    smc = SMC(output="payload", predict="wiener", delay_steps=500, crane_delay_steps=500)
    sc = _fir_scenario({"type": "smc", "output": "payload", "predict": "wiener"})
    assert smc.designed(design) == scn.make_controller(sc)[0]
    with pytest.raises(ValueError, match=r"controller.predict = 'wiener': needs a design sea"):
        smc.designed(Design(0.001))
    with pytest.raises(ValueError, match=r"controller.taps = 'wiener': needs a design sea"):
        by_hand.design_value("taps", "wiener", Design(0.001))
    assert FIRFeedforward().designed(Design(0.001)) == FIRFeedforward()  # nothing to design


def _crane_predicted(ctrl, cp, plant, t, w, wd, wdd, dt):
    """A model-based controller's predicted crane tip (w, ẇ, ẅ, w⃛) and ω̂² at times ``t``
    from the readings ``w``, ``wd``, ``wdd``."""

    def body(fs, x):
        ti, a, b, c = x
        (crane, om2), fs = ctrl.crane_filter(cp, fs, ro.CraneReading(a, b, c), ti, dt)
        return fs, (*crane, om2)

    fs = ctrl.crane_init(cp, plant, dt)
    xs = tuple(jnp.asarray(v) for v in (t, w, wd, wdd))
    return [np.asarray(o) for o in jax.lax.scan(body, fs, xs)[1]]


@pytest.mark.parametrize("blend", [0.0, 0.25, 2.0])
def test_fir_crane_predictor_taps_are_exact_delays_and_start_from_the_harmonic(blend):
    """predict = "fir" (model_based.py): tap j reads w, ẇ and ẅ of t − (j + 1)Δ, exactly for
    readings linear in time, once the history holds readings and the blend (``fir_blend_s``,
    0: at once) is over; w⃛ is −ω̂² ẇ̂; before the history holds readings (t < τ + (p + 1)Δ)
    the prediction is the harmonic predictor's, whatever the taps; in between the two mix
    linearly."""
    plant = pl.make_params()
    dt, d, p, n = 1e-3, 0.02, 4, 20
    ctrl = SMC(
        output="payload",
        predict="fir",
        history_s=p * d,
        sample_s=d,
        delay_steps=n,
        fir_blend_s=blend,
    )
    cp = ctrl.default_params(plant, dt)
    assert cp.taps.shape == (p,) and ctrl.tunable()[-1] == "taps"
    t = np.arange(2600) * dt
    reads = (0.2 + 0.5 * t, 0.3 + 0.7 * t, -1.0 + 2.0 * t)
    harm = SMC(output="payload", predict="harmonic", delay_steps=n)
    ref = _crane_predicted(harm, harm.default_params(plant, dt), plant, t, *reads, dt)
    full = n * dt + (p + 1) * d
    for j in range(p):
        taps = jnp.zeros(p).at[j].set(1.0)
        out = _crane_predicted(ctrl, cp._replace(taps=taps), plant, t, *reads, dt)
        for got, want in zip(out, ref, strict=True):
            np.testing.assert_array_equal(got[t < full], want[t < full])
        on = t >= full + blend
        lines = ((0.2, 0.5), (0.3, 0.7), (-1.0, 2.0))
        for got, want, (c0, c1) in zip(out[:3], ref[:3], lines, strict=True):
            fir = c0 + c1 * (t - (j + 1) * d)
            np.testing.assert_allclose(got[on], fir[on], atol=1e-12)
            mid = (t >= full) & ~on
            beta = (t[mid] - full) / blend if blend else 1.0
            np.testing.assert_allclose(
                got[mid], beta * fir[mid] + (1 - beta) * want[mid], rtol=1e-9, atol=1e-9
            )
        np.testing.assert_allclose(out[3][on], -out[4][on] * out[1][on], rtol=1e-12)


def test_fir_crane_predictor_while_its_history_fills_uses_the_taps_it_has():
    """fir_start = "wiener": while the history fills, row k of the start table weighs the k
    taps that hold readings (before START_MIN_TAPS of them, the harmonic prediction), moving
    from row k − 1's prediction to row k's over the sample after the k-th arrives, so that
    the prediction is continuous; then the filter takes over as before. The readings are
    linear in time from the delay τ on, and before it the first one repeated, as the delay
    line gives them: with row k the unit on tap k (the oldest it may read) each row's part
    is exactly the reading line at t − kΔ, which it is not when a tap is counted that still
    reads the repeated one."""
    from ahc_jax.controllers import fir
    from ahc_jax.controllers.base import StaticTable

    plant = pl.make_params()
    dt, d, p, n = 1e-3, 0.02, 8, 20
    rows = np.vstack([np.zeros(p), np.eye(p)])  # row k: the unit on tap k (1-based)
    kw = dict(output="payload", history_s=p * d, sample_s=d, delay_steps=n, fir_blend_s=0.0)
    ctrl = SMC(predict="fir", fir_start="wiener", start=StaticTable(rows), **kw)
    cp = ctrl.default_params(plant, dt)
    cp = cp._replace(taps=jnp.zeros(p).at[0].set(1.0))
    t = np.arange(400) * dt
    tau = n * dt
    lines = ((0.2, 0.5), (0.3, 0.7), (-1.0, 2.0))
    reads = tuple(c0 + c1 * np.maximum(t, tau) for c0, c1 in lines)
    out = _crane_predicted(ctrl, cp, plant, t, *reads, dt)
    harm = SMC(predict="fir", fir_start="harmonic", **kw)
    ref = _crane_predicted(harm, cp, plant, t, *reads, dt)
    steps = np.round(t / dt).astype(int)
    alpha = (steps % 20) / 20
    k = (steps // 20 * 20 - n) // 20  # taps j whose older sample, j·Δ back, is from τ on
    full = t >= tau + (p + 1) * d
    start = (k >= fir.START_MIN_TAPS) & ~full
    assert start.sum() == 140 and (~start & ~full).sum() == 60
    for got, want, (c0, c1) in zip(out[:3], ref[:3], lines, strict=True):
        np.testing.assert_allclose(got[~start], want[~start], rtol=1e-12, atol=1e-15)

        # row j's part, or the harmonic prediction below START_MIN_TAPS
        part = [
            np.where(j >= fir.START_MIN_TAPS, c0 + c1 * (t - np.minimum(j, p) * d), want)
            for j in (k, k - 1)
        ]
        expected = alpha * part[0] + (1 - alpha) * part[1]
        np.testing.assert_allclose(got[start], expected[start], atol=1e-12)
        # no step where the harmonic gives way, nor at a sample (fir_blend_s = 0 here steps
        # at the end, from row p to the filter)
        on = np.flatnonzero(start)
        assert np.abs(np.diff(got[on[0] - 1 : on[-1] + 1])).max() < 5 * c1 * dt
    np.testing.assert_allclose(out[3][start], -out[4][start] * out[1][start], rtol=1e-12)
    # one tap further back reads the repeated first reading: the count is the largest exact
    early = np.vstack([np.zeros((1, p)), np.eye(p)[1:], np.eye(p)[-1:]])  # row k: tap k + 1
    ctrl = dataclasses.replace(ctrl, start=StaticTable(early))
    got = _crane_predicted(ctrl, cp, plant, t, *reads, dt)[0]
    ok = alpha * (0.2 + 0.5 * (t - (k + 1) * d)) + (1 - alpha) * (0.2 + 0.5 * (t - k * d))
    late = start & (k - 1 >= fir.START_MIN_TAPS)
    assert np.abs(got[late] - ok[late]).max() > 0.2 * 0.5 * d


def test_fir_start_table_rows_are_the_predictors_from_fewer_samples():
    """prediction.fir_start_taps: row k is fir_taps from the newest k samples (the leading
    normal equations), row 0 zeros, the last row the full predictor; its error variance
    σ_k² = R(0) − 2 r·h + hᵀ T h (from the autocovariance) does not grow with k (but by
    the noise floor's regularisation), and
    falls from 0.85 σ (one sample) to under 0.1 σ (32) on the shipped Tp 9 s sea."""
    from ahc_jax import prediction as pr

    sea = wv.sea_state(3.0, 9.0, rao=(0.8, 0.2))
    tau, d, p = 1.25, 0.25, 32
    rows = pr.fir_start_taps(sea, tau, p, d)
    assert rows.shape == (p + 1, p) and not rows[0].any()
    for k in (1, 2, 5, p):
        np.testing.assert_allclose(rows[k, :k], pr.fir_taps(sea, tau, k, d), rtol=1e-9)
        assert not rows[k, k:].any()
    lags = np.arange(p) * d
    r0 = pr.autocovariance(sea, [0.0], order=1)[0]
    toe = pr.autocovariance(sea, lags, order=1)[np.abs(np.subtract.outer(range(p), range(p)))]
    rhs = pr.autocovariance(sea, tau + lags, order=1)
    err = np.sqrt([(r0 - 2 * rhs @ h + h @ toe @ h) / r0 for h in rows])
    assert np.all(np.diff(err) <= 1e-3), err  # to the noise floor on the diagonal
    assert err[0] == pytest.approx(1.0) and 0.8 < err[1] < 0.9 and err[p] < 0.1, err


def test_fir_crane_predictor_with_wiener_taps_beats_the_harmonic_one():
    """SMC on payload heave, JONSWAP Hs 3 / Tp 9 through the RAO, 1 s delay on every channel:
    the fir predictor started at the design sea's Wiener taps (8 s of history every 0.25 s)
    leaves less payload heave than the harmonic predictor, under the prediction bound, and
    with the plain taps (1, 0, …: the crane tip 1.25 s late, no prediction) far more."""
    from ahc_jax import scenario as scn
    from ahc_jax import simulate_cmd as simc

    fir = {"predict": "fir", "history_s": 8.0, "sample_s": 0.25}
    eta = {}
    for name, pred in (
        ("harmonic", {"predict": "harmonic"}),
        ("wiener taps", {**fir, "taps": "wiener"}),
        ("plain taps", fir),
    ):
        raw = {
            "plant": {"max_winch_speed": 4.0},
            "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "seed": 2, "rao": {}},
            "sensors": {"delay": 1.0},
            "controller": {"type": "smc", "output": "payload", **pred},
            "sim": {"t_final": 60.0, "t_eval_start": 15.0},
        }
        _, res = simc.run_scenario(scn.Scenario(name, raw))
        assert int(res.status) == 0
        eta[name] = float(res.metrics["compensation_efficiency"])
    bound = simc.efficiency_bound_for(scn.Scenario("b", raw))
    assert eta["plain taps"] + 0.3 < eta["harmonic"] + 0.03 < eta["wiener taps"] < bound, eta


def test_saturation_metrics_see_a_model_based_command_beyond_the_winch_limit():
    """SMC under a 1 rad/s winch limit: the controller's internal model takes the clipped input,
    but the command it returns is the unclipped one (the engine applies the limit), so the
    saturation fraction is the share of steps at the limit (it read 0 while the controller
    clipped its own output), and the excess penalty has a gradient w.r.t. the gains (central
    difference)."""
    from ahc_jax import scenario as scn

    raw = {
        "plant": {"preset": "thesis", "max_winch_speed": 1.0},
        "controller": {"type": "smc", "output": "payload"},
        "sim": {"t_final": 5.0},
    }
    sc = scn.Scenario("sat", raw)
    scn.validate(sc)
    b = scn.build(sc, record=True)
    assert b.controller.u_limit == 1.0
    r = ro.simulate(*b.args())
    u = np.asarray(r.traj.u)
    at_limit = np.mean(np.abs(u) >= 1.0 - 1e-12)
    assert np.max(np.abs(u)) <= 1.0 and at_limit > 0.3
    assert float(r.metrics["saturation_fraction"]) == pytest.approx(at_limit, abs=1e-9)
    assert float(r.metrics["rms_saturation_excess"]) > 0

    b = scn.build(sc)

    def excess(k):
        cp = b.ctrl_params._replace(k=k)
        res = ro._rollout(b.controller, b.spec, b.plant, cp, b.wave, b.sensors, b.window, None)
        return res.metrics["rms_saturation_excess"]

    k0, h = jnp.asarray(0.5), 1e-4
    g = float(jax.jit(jax.grad(excess))(k0))
    fd = (float(jax.jit(excess)(k0 + h)) - float(jax.jit(excess)(k0 - h))) / (2 * h)
    assert g != 0 and g == pytest.approx(fd, rel=1e-3)
