"""Plant against SciPy solve_ivp, analytic linear limits, relative degrees from Lie derivatives."""

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run
from scipy.integrate import solve_ivp

import ahc_jax as A
from ahc_jax import lie
from ahc_jax import plant as pl
from ahc_jax import waves as wv
from ahc_jax.controllers import Controller, NoControl


def _rhs(p, u_of_t, wave, rope_model="linear", ramp_s=0.0):
    """SPEC M1-M9 written out again in NumPy: an independent reference for the JAX plant
    (``ramp_s``: the sines grown by r = 10x³ − 15x⁴ + 6x⁵, x = t / ramp_s, differentiated here
    by hand)."""
    v = {k: float(getattr(p, k)) for k in pl.PARAM_NAMES}
    a, om, ph = (np.asarray(q, float) for q in wave)

    def f(t, x):
        wd = np.sum(a * om * np.cos(om * t + ph))
        wdd = -np.sum(a * om**2 * np.sin(om * t + ph))
        if ramp_s > 0 and t < ramp_s:
            w = np.sum(a * np.sin(om * t + ph))
            q = t / ramp_s
            r = q**3 * (10 - 15 * q + 6 * q * q)
            rd = 30 * q**2 * (1 - q) ** 2 / ramp_s
            rdd = 60 * q * (1 - q) * (1 - 2 * q) / ramp_s**2
            wd, wdd = rd * w + r * wd, rdd * w + 2 * rd * wd + r * wdd
        c = v["youngs_modulus"] * v["rope_area"] / (v["rope_length0"] + v["winch_radius"] * x[2])
        zd = v["winch_radius"] * x[3] + x[1] + wd
        fd = 0.5 * v["water_density"] * v["drag_coefficient"] * v["payload_area"] * zd * abs(zd)
        rope = c * x[0] + v["rope_damping"] * x[1]
        if rope_model == "slack":
            rope = max(v["static_tension"] + rope, 0.0) - v["static_tension"]
        psidd = (v["winch_gain"] * u_of_t(t) - x[3]) / v["winch_time_constant"]
        dldd = -(rope + fd) / v["equivalent_mass"] - v["winch_radius"] * psidd - wdd
        return [x[1], dldd, x[3], psidd]

    return f


def _uncontrolled_w1_reference(p, res, rope_model, ramp_s=0.0):
    """Δl of the uncontrolled plant on W1 by solve_ivp (DOP853, rtol 1e-10) at the rows of the
    rollout ``res`` but its last."""
    t = np.asarray(res.traj.t[:-1], float)
    sol = solve_ivp(
        _rhs(p, lambda t: 0.0, wv.thesis_w1(), rope_model, ramp_s=ramp_s),
        (0, t[-1]),
        np.zeros(4),
        rtol=1e-10,
        atol=1e-12,
        t_eval=t,
        method="DOP853",
    )
    return sol.y[0]


def test_uncontrolled_w1_grown_over_a_ramp_matches_solve_ivp():
    """``[wave] ramp_s`` through the whole scenario path (the sines become a ramped Hermite
    table, then the rollout) against solve_ivp on the ramp's derivatives taken by hand."""
    from ahc_jax import rollout as ro
    from ahc_jax import scenario as scn

    T, ramp = 8.0, 5.0
    wave = {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "ramp_s": ramp}
    raw = {"wave": wave, "plant": {"rope_model": "linear"}, "sim": {"t_final": T}}
    sc = scn.Scenario("s", {**raw, "controller": {"type": "none"}})
    scn.validate(sc)
    b = scn.build(sc)
    res = ro.simulate(*b.args())
    ref = _uncontrolled_w1_reference(b.plant, res, "linear", ramp_s=ramp)
    x = np.asarray(res.traj.x[:-1, 0], float)
    assert np.max(np.abs(x - ref)) < 1e-6 * np.max(np.abs(ref))


class SquareParams(NamedTuple):
    level: jax.Array


@dataclass(frozen=True)
class SquareInput(Controller):
    """Open loop: u = ±level, switching every 0.5 s (piecewise constant, exactly ZOH)."""

    name: ClassVar[str] = "square"
    Params: ClassVar = SquareParams

    def default_params(self, plant, dt):
        return SquareParams(jnp.asarray(0.3, plant.equivalent_mass.dtype))

    def step(self, params, state, meas, plant, t, dt):
        sign = jnp.where(jnp.floor(t / 0.5 + 1e-9) % 2 == 0, 1.0, -1.0)
        return params.level * sign, state


def _square(t):
    return 0.3 if int(np.floor(t / 0.5 + 1e-9)) % 2 == 0 else -0.3


@pytest.mark.parametrize("rope_model", ["linear", "slack"])
def test_uncontrolled_w1_matches_solve_ivp(dtype, rope_model):
    T = 8.0
    res = run(NoControl(), T, dtype=dtype, rope_model=rope_model)
    ref = _uncontrolled_w1_reference(pl.make_params(), res, rope_model)
    err = np.max(np.abs(np.asarray(res.traj.x[:-1, 0], float) - ref))
    tol = 1e-6 if dtype == jnp.float64 else 5e-4  # float32: rounding (~1e-3 of the amplitude)
    if rope_model == "slack":
        # the rope force has a kink where the rope goes slack: fixed-step RK4 is only first-order
        # accurate across it, so the agreement is 1e-4 m rather than 1e-6 m
        tol = max(tol, 1e-4)
    assert err < tol, err


def test_open_loop_input_matches_solve_ivp(dtype):
    T = 4.0
    res = run(SquareInput(), T, dtype=dtype)
    p = pl.make_params()
    x = np.zeros(4)
    ys, ts = [], []
    for k in range(int(T / 0.5)):  # integrate each constant-input piece exactly
        t0 = 0.5 * k
        te = np.arange(500) * 1e-3 + t0
        sol = solve_ivp(
            _rhs(p, lambda t, k=k: 0.3 if k % 2 == 0 else -0.3, wv.thesis_w1()),
            (t0, t0 + 0.5),
            x,
            rtol=1e-10,
            atol=1e-12,
            t_eval=te,
            method="DOP853",
        )
        ys.append(sol.y)
        ts.append(te)
        x = solve_ivp(
            _rhs(p, lambda t, k=k: 0.3 if k % 2 == 0 else -0.3, wv.thesis_w1()),
            (t0, t0 + 0.5),
            x,
            rtol=1e-10,
            atol=1e-12,
            method="DOP853",
        ).y[:, -1]
    y = np.concatenate(ys, axis=1)
    err = np.max(np.abs(np.asarray(res.traj.x[:, 0], float) - y[0]))
    tol = 1e-6 if dtype == jnp.float64 else 2e-4
    assert err < tol, err
    assert np.max(np.abs(np.asarray(res.traj.x[:, 2], float) - y[2])) < 10 * tol


def test_natural_frequency_and_preset():
    p = pl.make_params()
    c = 200e9 * np.pi * 0.025**2 / 2000
    assert float(pl.stiffness(p)) == pytest.approx(c)
    assert float(pl.natural_frequency(p)) == pytest.approx(np.sqrt(c / 3.8e3))
    assert float(pl.natural_frequency(p)) == pytest.approx(7.19, abs=0.01)
    assert float(p.rope_damping) == pytest.approx(1093, abs=1)
    assert float(pl.damping_ratio(p)) == pytest.approx(0.02)
    # ω_n from the eigenvalues of the linearised plant with the winch fixed
    jac = jax.jacfwd(lambda x: pl.dynamics_vec(p, x, 0.0))(jnp.zeros(4))
    ev = np.linalg.eigvals(np.asarray(jac)[:2, :2])
    assert np.abs(ev[0]) == pytest.approx(float(pl.natural_frequency(p)), rel=1e-9)


def test_linear_limit_transfer_function():
    """Small crane-tip sines: Δl amplitude and phase against H(ω) = mω²/(c − mω² + i d_r ω)."""
    p = pl.make_params()
    m, c, d = (float(v) for v in (p.equivalent_mass, pl.stiffness(p), p.rope_damping))
    omegas = np.array([1.0, 3.0, 5.0, 7.0, 9.0, 15.0])
    a = 1e-7  # m: quadratic drag (equivalent damping ∝ amplitude) negligible against d_r
    T = 100.0  # the ζ = 2 % transient decays as e^(−0.14 t): gone by t = 80 s
    spec, frac = A.make_spec(1e-3, T, record=True)
    waves = wv.SineWave(jnp.full((6, 1), a), jnp.asarray(omegas)[:, None], jnp.zeros((6, 1)))
    ens = A.simulate_ensemble(
        NoControl(),
        spec,
        p,
        (),
        waves,
        A.sensor_params(frac),
        A.metrics.window(),
        jax.random.split(jax.random.key(0), 6),
    )
    t = np.asarray(ens.traj.t[0])
    sel = t > 80.0
    for i, om in enumerate(omegas):
        y = np.asarray(ens.traj.x[i, sel, 0])
        basis = np.stack([np.sin(om * t[sel]), np.cos(om * t[sel])], 1)
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        measured = complex(coef[0], coef[1])  # y = Re(H) sin + Im(H) cos for input a sin
        h = m * om**2 / (c - m * om**2 + 1j * d * om)
        assert measured / a == pytest.approx(h, rel=2e-3), om


def _output_fns(p):
    rw = p.winch_radius
    return {
        "rope_extension": lambda x: x[0],
        "rope_top": lambda x: rw * x[2],
        "payload": lambda x: rw * x[2] + x[0],
    }


@pytest.mark.parametrize(
    "damping,expected",
    [
        (None, {"rope_extension": 2, "rope_top": 2, "payload": 3}),
        (0.0, {"rope_extension": 2, "rope_top": 2, "payload": 4}),
    ],
)
def test_relative_degrees(damping, expected):
    p = pl.make_params() if damping is None else pl.make_params(rope_damping=damping)
    x = jnp.asarray([0.05, 0.3, 0.2, -0.4])  # a generic point (velocities non-zero)
    g = pl.input_vector(p)
    for name, h in _output_fns(p).items():
        assert lie.relative_degree(h, lambda x: pl.drift(p, x), g, x) == expected[name], name


def test_lie_derivatives_by_hand():
    p = pl.make_params()
    x = jnp.asarray([0.05, 0.3, 0.2, -0.4])
    vals, lg = lie.derivatives(lambda x: x[0], lambda x: pl.drift(p, x), pl.input_vector(p), x, 2)
    f = pl.drift(p, x)
    assert float(vals[1]) == pytest.approx(float(x[1]))
    assert float(vals[2]) == pytest.approx(float(f[1]))
    assert float(lg) == pytest.approx(float(-p.winch_radius * p.winch_gain / p.winch_time_constant))


def test_square_input_helper():
    assert _square(0.2) == 0.3 and _square(0.7) == -0.3
