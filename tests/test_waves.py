"""Spectra, the DNV γ rule, synthesis statistics, Hermite tables and records."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ahc_jax import prediction
from ahc_jax import waves as wv


@pytest.mark.parametrize(
    "hs,tp,gamma", [(3.0, 9.0, None), (2.0, 6.0, None), (3.0, 9.0, 1.0), (4.0, 7.0, 3.3)]
)
def test_jonswap_zeroth_moment(hs, tp, gamma):
    om = np.linspace(1e-3, 40.0, 400_000)
    m0 = np.trapezoid(np.asarray(wv.jonswap(om, hs, tp, gamma)), om)
    # DNV's normalisation 1 − 0.287 ln γ is an approximation good to about 1 %
    assert 4 * np.sqrt(m0) == pytest.approx(hs, rel=0.01)


def test_pierson_moskowitz_is_exact():
    om = np.linspace(1e-3, 60.0, 600_000)
    m0 = np.trapezoid(np.asarray(wv.pierson_moskowitz(om, 3.0, 9.0)), om)
    assert 4 * np.sqrt(m0) == pytest.approx(3.0, rel=1e-4)


def test_variance_above_cutoff_against_pm_closed_form():
    """PM: ∫_ωc^∞ S dω / m0 = 1 − exp(−1.25 (ωp/ωc)⁴) (substituting x = 1.25 (ωp/ω)⁴); the RAO
    only lowers it; the scenario refuses a cut-off that leaves out more than 2 %."""
    from ahc_jax import scenario as scn

    for tp, wc in ((2.0, 6.0), (9.0, 6.0), (3.0, 4.0), (1.0, 10.0)):
        sea = wv.sea_state(3.0, tp, 1.0)
        exact = 1 - np.exp(-1.25 * (2 * np.pi / tp / wc) ** 4)
        assert wv.variance_above(sea, wc) == pytest.approx(exact, rel=1e-4, abs=1e-6)
    rao = wv.sea_state(3.0, 2.0, 1.0, (0.8, 0.2))
    assert wv.variance_above(rao, 6.0) < 0.1 * wv.variance_above(wv.sea_state(3.0, 2.0, 1.0), 6.0)
    pm = {"type": "pm", "hs": 3.0, "tp": 2.0}
    with pytest.raises(scn.ScenarioError, match=r"\[wave\] omega_max = 6: .* 8.97 %"):
        scn.validate(scn.Scenario("s", {"wave": pm}))
    scn.validate(scn.Scenario("s", {"wave": {**pm, "omega_max": 12.0}}))  # 0.6 %: accepted
    with pytest.raises(scn.ScenarioError, match=r"omega_max = 70: at or above .* Nyquist"):
        scn.validate(scn.Scenario("s", {"wave": {**pm, "omega_max": 70.0}}))


def test_dnv_gamma_rule_breakpoints():
    hs = 4.0  # √Hs = 2: Tp/√Hs = Tp/2
    assert float(wv.dnv_gamma(hs, 7.0)) == 5.0  # 3.5 ≤ 3.6
    assert float(wv.dnv_gamma(hs, 7.2)) == pytest.approx(5.0)  # exactly 3.6
    assert float(wv.dnv_gamma(hs, 10.0)) == 1.0  # exactly 5
    assert float(wv.dnv_gamma(hs, 12.0)) == 1.0
    assert float(wv.dnv_gamma(hs, 8.6)) == pytest.approx(np.exp(5.75 - 1.15 * 4.3))
    # continuity at both breakpoints (up to the rule's own rounding of its constants)
    assert np.exp(5.75 - 1.15 * 3.6) == pytest.approx(5.0, rel=0.01)
    assert np.exp(5.75 - 1.15 * 5.0) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("amplitudes", ["random_phase", "rayleigh"])
def test_a_seed_gives_the_same_sea_in_float32_and_float64(amplitudes):
    """The random phases/amplitudes are drawn in float64 and cast: a float32 draw takes other
    bits of the key, and the two dtypes then simulated different seas (w apart by metres)."""
    grid = wv.synthesis_grid(100.0)
    key = jax.random.key(0)
    tabs = [
        wv.synthesize(key, wv.sea_state(3.0, 9.0, dtype=d), grid, amplitudes)
        for d in (jnp.float64, jnp.float32)
    ]
    w64, w32 = (np.asarray(t.coeffs[:, 0], np.float64) for t in tabs)
    assert tabs[1].coeffs.dtype == jnp.float32
    np.testing.assert_allclose(w32, w64, atol=1e-5 * np.max(np.abs(w64)))


@pytest.mark.parametrize("amplitudes", ["random_phase", "rayleigh"])
def test_synthesis_variance_matches_m0(amplitudes):
    sea = wv.sea_state(3.0, 9.0)
    grid = wv.synthesis_grid(200.0)
    keys = jax.random.split(jax.random.key(3), 64)
    tabs = jax.vmap(lambda k: wv.synthesize(k, sea, grid, amplitudes))(keys)
    w = np.asarray(tabs.coeffs[:, :, 0])  # node values w(t_j)
    var = np.mean(w**2)
    om = np.arange(1, grid.n_components + 1) * grid.d_omega
    m0_grid = np.sum(np.asarray(wv.jonswap(om, 3.0, 9.0))) * grid.d_omega
    # 64 members × ~400 s / ~9 s periods: the variance estimate's relative error is a few %
    assert var == pytest.approx(m0_grid, rel=0.08)
    assert 4 * np.sqrt(m0_grid) == pytest.approx(3.0, rel=0.02)


@pytest.mark.parametrize("t_final", [30.0, 100.0, 250.0])
def test_the_table_keeps_the_runs_nodes_of_the_period(t_final):
    """The synthesised table ends 1 s after t_final (as a sine table does), and its rows are
    those of the whole FFT period's table: the period's other half or more was never read."""
    sea = wv.sea_state(3.0, 9.0, rao=(0.8, 0.2))
    grid = wv.synthesis_grid(t_final, ramp_s=5.0)
    kept = wv.synthesize(jax.random.key(2), sea, grid)
    whole = wv.synthesize(jax.random.key(2), sea, grid._replace(n_nodes=0))
    n = kept.coeffs.shape[0]
    assert t_final + 1.0 <= wv.table_duration(kept) < t_final + 1.0 + 2 * grid.h
    assert whole.coeffs.shape[0] == grid.n_fft - 1 and 4 * n > grid.n_fft - 4
    np.testing.assert_array_equal(np.asarray(kept.coeffs), np.asarray(whole.coeffs[:n]))
    t = jnp.linspace(0.0, t_final + 0.5, 1001)
    for a, b in zip(wv.crane_tip(kept, t), wv.crane_tip(whole, t), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_same_key_same_series_and_keys_differ():
    sea = wv.sea_state(3.0, 9.0)
    grid = wv.synthesis_grid(50.0)
    a = wv.synthesize(jax.random.key(7), sea, grid)
    b = wv.synthesize(jax.random.key(7), sea, grid)
    c = wv.synthesize(jax.random.key(8), sea, grid)
    np.testing.assert_array_equal(np.asarray(a.coeffs), np.asarray(b.coeffs))
    assert np.max(np.abs(np.asarray(a.coeffs - c.coeffs))) > 0.1


def test_table_derivatives_consistent_with_direct_sum():
    """iFFT synthesis + quintic Hermite reproduce the sine sum and its derivatives."""
    sea = wv.sea_state(3.0, 9.0, rao=(0.8, 0.2))
    grid = wv.synthesis_grid(30.0)
    key = jax.random.key(1)
    tab = wv.synthesize(key, sea, grid)
    om = np.arange(1, grid.n_components + 1) * grid.d_omega
    ph = np.asarray(jax.random.uniform(key, om.shape, jnp.float64, 0.0, 2 * np.pi))
    s = np.asarray(wv.jonswap(om, 3.0, 9.0))
    coef = np.sqrt(2 * s * grid.d_omega) * np.exp(1j * ph) * np.asarray(wv.heave_rao(om, 0.8, 0.2))
    t = np.linspace(0.0, 30.0, 777)
    e = np.exp(1j * np.outer(t, om))
    ref = [np.real(e @ coef), np.real(e @ (1j * om * coef)), np.real(e @ (-(om**2) * coef))]
    got = wv.crane_tip(tab, jnp.asarray(t))
    for r, g in zip(ref, got, strict=True):
        assert np.max(np.abs(np.asarray(g) - r)) < 1e-6 * np.max(np.abs(r)) + 1e-9


def test_heave_rao_limits():
    assert abs(complex(wv.heave_rao(0.0, 0.8, 0.2))) == pytest.approx(1.0)
    assert abs(complex(wv.heave_rao(0.8, 0.8, 0.2))) == pytest.approx(1 / (2 * 0.2))
    assert abs(complex(wv.heave_rao(8.0, 0.8, 0.2))) < 0.011


def test_record_spline_is_consistent(tmp_path):
    t = np.linspace(0, 20, 2001)
    w = 0.3 * np.sin(1.3 * t)
    tab = wv.record_table(t, w, h=0.05)
    tq = jnp.linspace(1.0, 19.0, 300)
    g = wv.crane_tip(tab, tq)
    assert np.max(np.abs(np.asarray(g[0]) - 0.3 * np.sin(1.3 * tq))) < 1e-6
    assert np.max(np.abs(np.asarray(g[1]) - 0.39 * np.cos(1.3 * tq))) < 1e-4
    assert np.max(np.abs(np.asarray(g[2]) + 0.507 * np.sin(1.3 * tq))) < 1e-3
    with pytest.raises(ValueError, match="non-finite"):
        wv.record_table(t, np.where(t > 5, np.nan, w))


def test_a_bad_record_is_refused_naming_its_row(tmp_path):
    """Times out of order name the first row (and file line) out of order and the time it
    follows; too short a record says how many rows it has; a path that is not a string is
    quoted (it had read "path: required")."""
    from ahc_jax import scenario as scn

    t = np.arange(10) * 0.1
    repeated = np.r_[t[:4], t[3], t[5:]]  # row 5 repeats row 4's time
    swapped = np.r_[t[:4], t[5], t[4], t[6:]]  # rows 5 and 6 swapped
    for bad, row, now, before in ((repeated, 5, 0.3, 0.3), (swapped, 6, 0.4, 0.5)):
        where = rf"t = {now:g} at row {row} \(line {row + 1} of the file, after its header\)"
        with pytest.raises(ValueError, match=where + rf" follows t = {before:g}$"):
            wv.record_table(bad, np.sin(bad))
    with pytest.raises(ValueError, match=r"at least 4 rows \(it has 3\)"):
        wv.record_table(t[:3], t[:3])
    sc = scn.Scenario("rec", {"wave": {"type": "record", "path": 1}})
    with pytest.raises(scn.ScenarioError, match=r"^\[wave\] path = 1: must be a file name"):
        scn.make_wave(sc, check_only=True)
    sc = scn.Scenario("rec", {"wave": {"type": "record"}}, base_dir=tmp_path)
    with pytest.raises(scn.ScenarioError, match=r"^\[wave\] path: required for type"):
        scn.make_wave(sc, check_only=True)
    # a record as long as t_final: the line states what the run reads (it read "lasts 1 s,
    # shorter than sim.t_final = 1.0")
    np.savetxt(
        tmp_path / "h.csv", np.c_[t * 10, np.sin(t)], delimiter=",", header="t,w", comments=""
    )
    raw = {"wave": {"type": "record", "path": "h.csv"}, "sim": {"t_final": 0.9, "dt": 0.01}}
    sc = scn.Scenario("rec", raw, base_dir=tmp_path)
    need = r"lasts 9 s, shorter than the run reads: sim.t_final \+ sim.dt = 9.01 s$"
    with pytest.raises(scn.ScenarioError, match=need):
        scn.make_wave(scn.Scenario("rec", {**raw, "sim": {"t_final": 9.0, "dt": 0.01}}, tmp_path))
    assert scn.make_wave(sc) is not None


def test_prediction_bound_behaviour():
    raw = wv.sea_state(3.0, 9.0)
    rao = wv.sea_state(3.0, 9.0, rao=(0.8, 0.2))
    e_raw = prediction.prediction_error(raw, 1.0, omega_max=40.0)
    e_rao = prediction.prediction_error(rao, 1.0, omega_max=40.0)
    assert 0.15 < e_raw < 0.35  # the ω⁻⁵ tail is unpredictable over a second
    assert e_rao < e_raw / 5  # the RAO filters the tail away
    assert prediction.prediction_error(raw, 0.1) < prediction.prediction_error(raw, 1.0)
    assert prediction.prediction_error(raw, 0.0) == 0.0


def test_wiener_table_is_exact_on_a_sine():
    """A regular wave is a line spectrum: the predictor rotates it exactly, derivatives too."""
    a, om, tau, dt = 0.5, 5.0, 1.0, 1e-3
    tab = prediction.wiener_table(([a], [om]), tau, dt, history_s=2.0, sample_s=0.2)
    m, _, p = tab.shape
    assert (m, p) == (200, 10)
    for i, t in ((0, 3.0), (37, 7.3), (199, 11.1)):
        taps = a * np.sin(om * (t - i * dt - tau - 0.2 * np.arange(p)))
        want = [a * np.sin(om * t), a * om * np.cos(om * t), -a * om**2 * np.sin(om * t)]
        want.append(-a * om**3 * np.cos(om * t))
        np.testing.assert_allclose(tab[i] @ taps, want, rtol=1e-6, atol=1e-6 * a * om**3)


def test_wiener_predictor_error_on_synthesized_sea_matches_theory():
    """Applied to synthesized JONSWAP + RAO series, the predictor's RMS error over the 1 s delay
    is what the normal equations say (prediction_error with the same history)."""
    sea = wv.sea_state(3.0, 9.0, None, (0.8, 0.2))
    grid = wv.synthesis_grid(400.0)  # node spacing 0.05 s
    tab = prediction.wiener_table(sea, 1.0, 0.05, history_s=8.0, sample_s=0.2)
    coef = tab[0, 0]  # horizon τ, taps every 0.2 s = 4 nodes
    keys = jax.random.split(jax.random.key(11), 32)
    w = np.asarray(jax.vmap(lambda k: wv.synthesize(k, sea, grid))(keys).coeffs[:, :800, 0])
    p, lag, stride = coef.size, 20, 4  # τ = 20 nodes
    t_idx = np.arange(lag + stride * (p - 1), w.shape[1])
    taps = np.stack([w[:, t_idx - lag - stride * j] for j in range(p)], -1)
    err = w[:, t_idx] - taps @ coef
    rel = np.sqrt(np.mean(err**2) / np.mean(w[:, t_idx] ** 2))
    theory = prediction.prediction_error(sea, 1.0, history_s=8.0, sample_dt=0.2)
    assert 0.005 < theory < 0.05
    assert rel == pytest.approx(theory, rel=0.25)


def test_build_up_ramp_endpoints_and_derivatives():
    """r rises 0 → 1 over ramp_s with ṙ, r̈ zero at both ends; ṙ, r̈ are r's derivatives
    (central differences)."""
    T = 8.0
    r, rd, rdd = (np.asarray(v) for v in wv.build_up(jnp.asarray([0.0, T, 2 * T, -1.0]), T))
    np.testing.assert_allclose(r, [0.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(rd, 0.0, atol=1e-15)
    np.testing.assert_allclose(rdd, 0.0, atol=1e-15)
    t, h = np.linspace(0.3, 7.7, 50), 1e-4
    f = [np.asarray(wv.build_up(jnp.asarray(t + d), T)[0]) for d in (-h, 0.0, h)]
    got = wv.build_up(jnp.asarray(t), T)
    np.testing.assert_allclose(np.asarray(got[1]), (f[2] - f[0]) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(got[2]), (f[2] - 2 * f[1] + f[0]) / h**2, rtol=1e-4)


def test_ramped_sea_is_the_sea_times_the_ramp():
    """A synthesised sea grown over a ramp: (w, ẇ, ẅ) are r·w and its product-rule derivatives
    at any time (not only the nodes), the same table after the ramp, and ẇ is w's derivative."""
    sea = wv.sea_state(3.0, 9.0, rao=(0.8, 0.2))
    T = 12.0
    full = wv.synthesize(jax.random.key(3), sea, wv.synthesis_grid(40.0))
    grown = wv.synthesize(jax.random.key(3), sea, wv.synthesis_grid(40.0, ramp_s=T))
    t = jnp.linspace(0.0, 20.0, 1601)
    w, wd, wdd = (np.asarray(v) for v in wv.crane_tip(full, t))
    r, rd, rdd = (np.asarray(v) for v in wv.build_up(t, T))
    ref = [r * w, rd * w + r * wd, rdd * w + 2 * rd * wd + r * wdd]
    got = [np.asarray(v) for v in wv.crane_tip(grown, t)]
    for a, b in zip(got, ref, strict=True):
        assert np.max(np.abs(a - b)) < 1e-6 * np.max(np.abs(b))
    assert got[0][0] == 0.0 and got[1][0] == 0.0 and got[2][0] == 0.0
    after = int(np.ceil(T / 0.05))
    np.testing.assert_array_equal(np.asarray(grown.coeffs[after:]), np.asarray(full.coeffs[after:]))
    dt = float(t[1] - t[0])
    np.testing.assert_allclose(
        np.gradient(got[0], dt)[1:-1], got[1][1:-1], atol=1e-4 * np.max(np.abs(got[1]))
    )


def test_ramp_on_a_sine_and_a_record():
    """The ramp applies to a sum of sines and to a measured record in the same way; ramp 0
    leaves them as they are."""
    sine = wv.sine_wave([0.5], [5.0], [0.0])
    tq = jnp.linspace(0.0, 15.0, 601)
    r, rd, _ = (np.asarray(v) for v in wv.build_up(tq, 10.0))
    s = 0.5 * np.sin(5.0 * np.asarray(tq))
    g = wv.crane_tip(wv.sine_table(sine, 20.0, 0.05, 10.0), tq)
    assert np.max(np.abs(np.asarray(g[0]) - r * s)) < 1e-6
    ds = 2.5 * np.cos(5.0 * np.asarray(tq))
    assert np.max(np.abs(np.asarray(g[1]) - (rd * s + r * ds))) < 1e-5
    t = np.linspace(0, 20, 2001)
    plain = wv.record_table(t, 0.3 * np.sin(1.3 * t), h=0.05)
    grown = wv.record_table(t, 0.3 * np.sin(1.3 * t), h=0.05, ramp_s=10.0)
    tq = jnp.linspace(0.0, 19.0, 300)
    base = np.asarray(wv.crane_tip(plain, tq)[0])
    np.testing.assert_allclose(
        np.asarray(wv.crane_tip(grown, tq)[0]),
        np.asarray(wv.build_up(tq, 10.0)[0]) * base,
        atol=1e-6,
    )
    np.testing.assert_array_equal(
        np.asarray(wv.sine_table(sine, 20.0, 0.05, 0.0).coeffs),
        np.asarray(wv.sine_table(sine, 20.0, 0.05).coeffs),
    )


@pytest.mark.parametrize("typ", ["regular", "regular-fast", "jonswap", "record"])
def test_every_wave_type_grows_over_its_ramp(tmp_path, typ):
    """``[wave] ramp_s`` reaches every wave a scenario makes (one member or an ensemble): the
    crane tip starts at rest and is the unramped wave's once the ramp is over (a faster sine
    on finer nodes, as accurately)."""
    from ahc_jax import scenario as scn

    (tmp_path / "rec.csv").write_text(
        "t,w\n" + "".join(f"{t:.2f},{0.4 * np.sin(0.9 * t):.6f}\n" for t in np.arange(0, 40, 0.1))
    )
    wave = {
        "regular": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0]},
        "regular-fast": {
            "type": "regular",
            "amplitudes": [0.1, 0.5],
            "omegas": [25.0, 5.0],
            "phases": [0.0, 0.0],
        },
        "jonswap": {"type": "jonswap", "hs": 3.0, "tp": 9.0},
        "record": {"type": "record", "path": str(tmp_path / "rec.csv")},
    }[typ]
    sims = {"sim": {"t_final": 30.0}}
    plain = scn.Scenario("s", {"wave": wave, **sims})
    grown = scn.Scenario("s", {"wave": {**wave, "ramp_s": 8.0}, **sims})
    scn.validate(grown)
    t = jnp.linspace(0.0, 29.0, 2901)
    a = np.asarray(wv.crane_tip(scn.make_wave(plain), t))
    b = np.asarray(wv.crane_tip(scn.make_wave(grown), t))
    assert np.all(b[:, 0] == 0.0)
    late = np.asarray(t) >= 8.0
    # a regular wave becomes a table when grown: its ẅ is then 1.6e-6 of its peak off the sine
    for x, y in zip(b[:, late], a[:, late], strict=True):
        np.testing.assert_allclose(x, y, atol=1e-5 * np.max(np.abs(y)))
    assert np.max(np.abs(b[0, ~late])) < np.max(np.abs(a[0, ~late]))
    both = scn.make_wave(grown, jax.random.key(4), n_members=2)
    first = jax.tree.map(lambda x: x[0], both)
    assert float(wv.crane_tip(first, 0.0)[1]) == 0.0


def test_steepness_against_the_dispersion_relation():
    """S_p = Hs / λ_p with λ_p from deep-water dispersion ω² = g k at ω_p = 2π / Tp; DNV-RP-C205's
    limit is 1/15 up to Tp 8 s, 1/25 from 15 s, linear between; the Hs the note gives as the
    highest for the Tp is where the steepness meets the limit."""
    from ahc_jax.plant import GRAVITY

    for hs, tp in ((3.0, 9.0), (4.0, 6.0), (1.0, 12.0)):
        k = (2 * np.pi / tp) ** 2 / GRAVITY
        assert wv.steepness(hs, tp) == pytest.approx(hs / (2 * np.pi / k), rel=1e-14)
    assert wv.steepness_limit(4.0) == wv.steepness_limit(8.0) == pytest.approx(1 / 15)
    assert wv.steepness_limit(15.0) == wv.steepness_limit(20.0) == pytest.approx(1 / 25)
    assert wv.steepness_limit(11.5) == pytest.approx((1 / 15 + 1 / 25) / 2)
    # the operability sweep's grid: Hs 4 m at Tp 6 s breaks (1/14.1), Hs 3 m there does not
    assert wv.breaking(4.0, 6.0) and not wv.breaking(3.0, 6.0) and not wv.breaking(4.0, 8.0)
    assert wv.breaking_note(3.0, 9.0) is None
    note = wv.breaking_note(4.0, 6.0)
    assert note is not None and "1/14.1" in note and "Hs <= 3.75 m" in note
    for tp in (6.0, 10.0, 16.0):
        hs_max = wv.steepness_limit(tp) * GRAVITY * tp**2 / (2 * np.pi)
        assert not wv.breaking(hs_max * (1 - 1e-9), tp) and wv.breaking(hs_max * (1 + 1e-9), tp)


def test_tz_over_tp_against_closed_form_and_dnvs_fit():
    """Tz / Tp = √(m0 / m2) of the JONSWAP shape: Pierson–Moskowitz (γ 1) in closed form,
    (1.25 π)^(-1/4) (m_n ∝ Γ(1 − n/4)); DNV-RP-C205's polynomial fit within 0.2 % over
    1 <= γ <= 7; against the moments of a synthesised-spectrum grid of its own (a plain
    trapezoid on a linear ω grid, no tail). tp_from_tz inverts it, with DNV's γ rule solved
    at the peak period it returns."""
    assert wv.tz_over_tp(1.0) == pytest.approx((1.25 * np.pi) ** -0.25, rel=1e-9)
    for g in (1.0, 2.0, 3.3, 5.0, 7.0):
        fit = 0.6673 + 0.05037 * g - 0.006230 * g**2 + 0.0003341 * g**3
        assert wv.tz_over_tp(g) == pytest.approx(fit, rel=2e-3)
    om = np.linspace(0.01, 60.0, 600_001)
    s = np.asarray(wv.jonswap(om, 3.0, 9.0, 3.3))
    tz = 2 * np.pi * np.sqrt(np.trapezoid(s, om) / np.trapezoid(om**2 * s, om))
    assert tz / 9.0 == pytest.approx(wv.tz_over_tp(3.3), rel=2e-3)  # the tail above 60 rad/s
    assert wv.tp_from_tz(3.0, 6.0, 3.3) == pytest.approx(6.0 / wv.tz_over_tp(3.3), rel=1e-12)
    gammas = []
    for hs, tz in ((1.0, 4.0), (6.0, 7.0), (1.0, 3.0), (14.0, 13.0)):
        tp = wv.tp_from_tz(hs, tz)
        gammas.append(float(wv.dnv_gamma(hs, tp)))
        assert tp * wv.tz_over_tp(gammas[-1]) == pytest.approx(tz, rel=1e-9)
    # DNV's γ 1, 5 and between (3.98, 1.22): each branch of its rule
    assert gammas[0] == 1.0 and gammas[1] == 5.0 and 1 < gammas[3] < gammas[2] < 5
