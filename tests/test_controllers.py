"""NGPC gains, stability by relative degree, Lie-derivative laws, SMC gradients, prediction."""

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


@pytest.mark.parametrize(
    "ctrl",
    [NGPC(), SMC(switching="sgn"), FeedbackLinearisingPD(output="payload"), SMCNGPC()],
    ids=lambda c: f"{c.name}-{c.output}",
)
def test_no_delay_model_based_laws_track(ctrl):
    """Without delay the model is exact: the regulated output decays exponentially (on the slow
    wave W2; on W1 a residual of the zero-order hold remains: the disturbance changes within a
    1 ms step by w⃛·dt)."""
    res = run(ctrl, 20.0, wave=wv.thesis_w2())
    x = np.asarray(res.traj.x)
    t = np.asarray(res.traj.t)
    y = x[:, 0] if ctrl.output == "rope" else np.asarray(res.traj.z)
    early = np.max(np.abs(y[(t > 0.5) & (t < 1.5)]))
    late = np.max(np.abs(y[t > 15.0]))
    # to zero, or to a residual below 0.1 mm (zero-order hold of u against a moving disturbance)
    assert late < max(0.2 * early, 1e-4), (early, late)
    assert int(res.status) == 0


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


def test_delay_compensation_by_prediction_beats_no_prediction():
    delays = {g: 1.0 for g in dl.GROUPS}
    plain = run(SMC(output="payload"), 40.0, delays=delays, record=False)
    pred = run(SMC(output="payload", predict="harmonic", delay_steps=1000), 40.0, delays=delays)
    assert ro.STATUS[int(plain.status)] != "ok" or float(plain.metrics["rms_payload_heave"]) > 0.5
    t = np.asarray(pred.traj.t)
    assert int(pred.status) == 0
    assert np.max(np.abs(np.asarray(pred.traj.z)[t > 20])) < 0.15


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
