"""The tuner (issue 4): gradients against finite differences, transforms, CMA-ES, resume,
a tune that must lower the held-out loss, bad [tune] input."""

import dataclasses
import json
import os
import shutil
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ahc_jax import cli
from ahc_jax import delay as dl
from ahc_jax import metrics as mt
from ahc_jax import rollout as ro
from ahc_jax import scenario as scn
from optimize import (
    LossSpec,
    bfgs,
    cmaes,
    export_defaults,
    make_objective,
    neldermead,
    value_and_grad,
)
from optimize import objective as obj_mod
from optimize import report as rp
from optimize import tune as tn
from optimize.transforms import make_param_map

JS = {"type": "jonswap", "hs": 3.0, "tp": 9.0, "rao": {"omega_n": 0.8, "zeta": 0.2}}
SMC = {"type": "smc", "output": "payload", "predict": "harmonic"}
SMC = {**SMC, "lam": 3.0, "k": 0.2, "phi": 0.05, "eta": 2.0}
# the engine's own mechanisms (checkpoint plans, cache-sized blocks, truncation, sharding) are
# tested on the FIR feed-forward: it has a crane filter (run per block under derivatives) and a
# tap register in its state, and compiles in about 0.4x the time of SMC with its Smith
# predictor (reverse mode, measured), which the controllers' own tests cover
FIR4 = {"type": "fir", "n_taps": 4, "sample_s": 0.1}


def _sc(controller=SMC, t_final=4.0, delay=0.3, tune=None, wave=JS):
    raw = {
        "plant": {"preset": "thesis"},
        "wave": dict(wave),
        "sensors": {"delay": delay},
        "controller": dict(controller),
        "sim": {"t_final": t_final},
    }
    if tune is not None:
        raw["tune"] = tune
    sc = scn.Scenario("test", raw)
    scn.validate(sc)
    return sc


def _gradients_three_ways(obj, key, h):
    """(forward-mode, reverse-mode, central-difference) gradients of ``obj`` at its start; the
    two modes' loss values agree."""
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    (v, _), g_fwd = jax.jit(value_and_grad(obj, "forward"))(theta, key, 10.0)
    (v2, _), g_rev = jax.jit(value_and_grad(obj, "reverse"))(theta, key, 10.0)
    assert float(v) == pytest.approx(float(v2), rel=1e-12)
    f = jax.jit(lambda th: obj(th, key, 10.0)[0])
    fd = np.array(
        [(f(theta.at[i].add(h)) - f(theta.at[i].add(-h))) / (2 * h) for i in range(theta.size)]
    )
    return np.asarray(g_fwd), np.asarray(g_rev), fd


def test_objective_gradient_matches_finite_differences():
    """Forward-mode and reverse-mode gradients of a weighted, smooth-max loss through the
    delayed closed loop (Smith predictor, harmonic predictor, tanh switching) agree with each
    other and with central differences."""
    loss = LossSpec.make("max_abs_payload_heave", {"rms_u": 0.01, "rms_slack_tension": 1e-6})
    obj = make_objective(_sc(), None, loss, n_members=2)
    g_fwd, g_rev, fd = _gradients_three_ways(obj, jax.random.key(3), 1e-4)
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-7, atol=1e-12)
    # tanh switching: gradients are not silently zero (φ's is ~1e-8 here: s stays well inside
    # the boundary layer); each component, however small, agrees with the differences
    assert np.all(np.abs(g_fwd) > 1e-12)
    np.testing.assert_allclose(g_fwd, fd, rtol=1e-4, atol=1e-13)


def test_fir_taps_gradient_matches_finite_differences():
    """The many-parameter controller: reverse- and forward-mode gradients w.r.t. the 8 FIR taps
    and k_pos agree with each other and with central differences of the loss (the gradients
    run the crane filter per block, the plain loss in the step)."""
    fir = {"type": "fir", "n_taps": 8, "sample_s": 0.1}
    obj = make_objective(_sc(fir, t_final=3.0), None, LossSpec.make("rms_payload_heave"), 2)
    assert obj.param_map.size == 9  # 8 taps and k_pos
    g_fwd, g_rev, fd = _gradients_three_ways(obj, jax.random.key(5), 1e-5)
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-9, atol=1e-14)
    assert np.all(np.abs(g_rev[:4]) > 1e-6)  # the newest taps matter over a 3 s run
    np.testing.assert_allclose(g_rev, fd, rtol=1e-5, atol=1e-10)


def test_smc_with_the_fir_crane_predictor_gradient_matches_finite_differences():
    """SMC with the tunable FIR crane-tip predictor: the gradients w.r.t. λ and the 4 taps
    (which act from t = τ + 5Δ on, blended in over the default 0.25 s) agree between the modes
    and with central differences."""
    fir = {**SMC, "predict": "fir", "history_s": 0.4, "sample_s": 0.1, "taps": "wiener"}
    loss = LossSpec.make("rms_payload_heave")
    obj = make_objective(_sc(fir, t_final=3.5), ["lam", "taps"], loss, n_members=2)
    assert obj.param_map.size == 5
    g_fwd, g_rev, fd = _gradients_three_ways(obj, jax.random.key(5), 1e-5)
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-9, atol=1e-14)
    assert np.all(np.abs(g_rev) > 1e-6)
    np.testing.assert_allclose(g_rev, fd, rtol=1e-5, atol=1e-10)


def test_smc_fir_crane_predictor_under_the_float32_adjoint():
    """The shipped SMC + FIR-predictor tune runs its gradients through the float32 adjoint: in
    the whitened basis (Wiener taps of alternating sign, Σ|h| in the hundreds for a long
    history, summed in float32) the gradient w.r.t. λ, η and the taps stays within 1e-3 of
    the float64 adjoint's, and the loss is the float64 rollout's."""
    fir = {**SMC, "predict": "fir", "history_s": 2.0, "sample_s": 0.25, "taps": "wiener"}
    fir["tune_basis"] = "whitened"
    loss = LossSpec.make("rms_payload_heave", {"rms_u": 0.001})
    grads = {}
    base = _sc(fir, t_final=6.0, delay=1.0)
    for adjoint in ("same", "float32"):
        sc = base.with_overrides(sim={"adjoint": adjoint})
        scn.validate(sc)
        obj = make_objective(sc, ["lam", "eta", "taps"], loss, n_members=2)
        theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
        grads[adjoint] = jax.jit(value_and_grad(obj, "reverse"))(theta, jax.random.key(2), 10.0)
    (v64, _), g64 = grads["same"]
    (v32, _), g32 = grads["float32"]
    assert float(v32) == pytest.approx(float(v64), rel=1e-12)  # up to the compiled sum's order
    assert g64.size == 10 and np.all(np.abs(np.asarray(g64)) > 1e-8)
    # each entry against the gradient's norm, as the entries differ by an order of magnitude;
    # measured 1.3e-4
    err = np.abs(np.asarray(g32) - np.asarray(g64)) / np.linalg.norm(np.asarray(g64))
    assert float(np.max(err)) < 1e-3


def test_startup_metrics_are_those_of_the_run_before_the_window():
    """``startup_*`` metrics (SimSpec.startup, a second set of accumulators) equal those of a
    run whose window is [0, t_eval_start), and leave the window's own unchanged; a loss that
    prices them has the gradient central differences give."""
    base = _sc(FIR4, t_final=3.0)
    sc = scn.Scenario("test", {**base.raw, "sim": {"t_final": 3.0, "t_eval_start": 1.0}})
    runs = {}
    for name, startup, window in (
        ("both", True, None),
        ("window", False, None),
        ("before", False, (0.0, 1.0 - 0.5 * sc.dt)),
    ):
        b = scn.build(sc, record=False, n_members=2, smooth_max=True, startup=startup)
        win = (
            b.window
            if window is None
            else b.window._replace(t_start=jnp.asarray(window[0]), t_end=jnp.asarray(window[1]))
        )
        runs[name] = ro._ensemble(
            b.controller, b.spec, b.plant, b.ctrl_params, b.wave, b.sensors, win, b.key
        ).metrics
    for k in mt.ALL_KEYS:
        np.testing.assert_allclose(runs["both"][k], runs["window"][k], rtol=1e-13)
        np.testing.assert_allclose(runs["both"][mt.STARTUP + k], runs["before"][k], rtol=1e-12)
    assert not np.allclose(
        runs["both"]["startup_max_abs_rope_extension"], runs["both"]["max_abs_rope_extension"]
    )
    loss = LossSpec.make(
        "rms_payload_heave", {"startup_max_abs_rope_extension": 0.5, "startup_rms_u": 0.1}
    )
    assert loss.needs_startup and loss.needs_smooth_max
    obj = make_objective(sc, None, loss, 2)
    g_fwd, g_rev, fd = _gradients_three_ways(obj, jax.random.key(5), 1e-5)
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(g_rev, fd, rtol=1e-5, atol=1e-10)
    plain = make_objective(sc, None, LossSpec.make("rms_payload_heave"), 2)  # the window alone
    theta = jnp.asarray(plain.param_map.to_theta(plain.built.ctrl_params))
    g_plain = jax.jit(value_and_grad(plain, "reverse"))(theta, jax.random.key(5), 10.0)[1]
    assert not np.allclose(g_rev, g_plain, rtol=1e-3)
    with pytest.raises(ValueError, match="t_eval_start = 0 leaves none"):
        make_objective(base, None, loss, 2)
    # a weight's error names the weight, not "= its own name" as it had
    with pytest.raises(ValueError, match=r"^\[tune\] weights.startup_slack_fraction: a count has"):
        LossSpec.make("rms_u", {"startup_slack_fraction": 1.0})
    with pytest.raises(ValueError, match=r"^\[tune\] weights.status: not a metric") as e:
        LossSpec.make("rms_u", {"status": 1.0})
    assert "slack_fraction" not in str(e.value)  # the list names what a loss may use


def test_objectives_of_different_scenarios_do_not_share_compiled_code():
    """Two objectives alike in parameters, loss and member count but not in their sea: each
    jitted (as the tuner jits its forward pass) gives its own loss, the eager one. Objectives
    used to compare equal on those fields alone, and jax.jit, which keys its cache on the
    function, ran the first one's rollout for the second."""
    a = make_objective(_sc(PD_POOR, t_final=1.0, delay=0.0), ["kp", "kd"], n_members=2)
    b = make_objective(
        _sc(PD_POOR, t_final=1.0, delay=0.0, wave={**JS, "hs": 6.0}), ["kp", "kd"], n_members=2
    )
    theta = jnp.asarray(a.param_map.to_theta(a.built.ctrl_params))
    key = jax.random.key(0)
    eager = [float(o(theta, key, 10.0)[0]) for o in (a, b)]
    jitted = [float(jax.jit(o)(theta, key, 10.0)[0]) for o in (a, b)]
    assert eager[1] > 1.2 * eager[0]  # twice the wave height: a larger payload heave
    np.testing.assert_allclose(jitted, eager, rtol=1e-12)
    assert a != b and a == a and len({a, b}) == 2


def test_a_run_of_the_same_problem_reuses_the_objective_and_its_jitted_functions():
    """The tuner keeps its recent runs' objectives (and their jitted functions) by the scenario
    apart from [tune] and what [tune] passes to make_objective: another number of steps or
    optimiser reuses them, another sea, member count or parameter list does not."""
    tune = {**TUNE, "steps": 3}
    c_of = lambda sc: tn.TuneConfig.from_scenario(sc)  # noqa: E731
    first = _sc(PD_POOR, t_final=1.0, delay=0.0, tune=tune)
    obj, jitted = tn._objective(first, c_of(first))
    jitted["probe"] = 1
    same = _sc(PD_POOR, t_final=1.0, delay=0.0, tune={**tune, "steps": 7, "optimizer": "bfgs"})
    assert tn._objective(same, c_of(same)) == (obj, {"probe": 1})
    others = [
        _sc(PD_POOR, t_final=1.0, delay=0.0, tune=tune, wave={**JS, "hs": 6.0}),
        _sc(PD_POOR, t_final=1.0, delay=0.0, tune={**tune, "n_members": 3}),
        _sc(PD_POOR, t_final=1.0, delay=0.0, tune={**tune, "params": ["kp"]}),
    ]
    for other in others:
        assert tn._objective(other, c_of(other))[0] is not obj
    assert len(tn._RECENT) <= tn.RECENT_KEPT


def test_a_mix_of_sea_states_draws_each_member_in_its_own_state():
    """Member m of a mixed ensemble is member m of the ensemble of sea state m mod S alone
    (the same phases), and a mix of one state is the scenario's own ensemble."""
    states = [{"tp": 6.0}, {"tp": 9.0, "hs": 2.0, "gamma": 1.0}]
    sc = _sc(FIR4, t_final=2.0)
    key = jax.random.key(3)
    mixed, _ = make_objective(sc, None, None, 4, sea_states=states).members(key, 4)
    for s, over in enumerate(states):
        alone = scn.make_wave(_sc(FIR4, t_final=2.0, wave={**JS, **over}), key, n_members=4)
        for m in range(s, 4, len(states)):
            for a, b in zip(jax.tree.leaves(mixed), jax.tree.leaves(alone), strict=True):
                np.testing.assert_allclose(a[m], b[m], rtol=1e-12, atol=1e-12)
    own, _ = make_objective(sc, None, None, 4, sea_states=[{}]).members(key, 4)
    for a, b in zip(
        jax.tree.leaves(own), jax.tree.leaves(scn.make_wave(sc, key, n_members=4)), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    for bad, needle in (
        ([{"tp": 6.0, "omega": 1.0}], r"\[tune\] sea_states\[0\]: unknown key 'omega'"),
        ([{"tp": -6.0}], r"\[tune\] sea_states\[0\]: \[wave\] tp = -6.0"),
        ([], r"\[tune\] sea_states = \[\]: must be a non-empty list"),
    ):
        with pytest.raises(scn.ScenarioError, match=needle):
            make_objective(sc, None, None, 4, sea_states=bad)
    # a state of the mix steeper than DNV-RP-C205's limit is a warning of the result
    c = dataclasses.replace(tn.TuneConfig(), sea_states=[{"tp": 9.0}, {"hs": 4.0, "tp": 6.0}])
    (warning,) = tn._breaking_seas(sc, c)
    assert warning.startswith("[tune] sea_states[1]: Hs 4 m at Tp 6 s is steeper")


def test_a_mix_of_plants_runs_each_member_on_its_own_plant_under_the_nominal_model():
    """Member m of an ensemble over sea states and plants runs on plant (m div S) mod P, in
    sea state m mod S, with the controller's model the scenario's plant: each member's loss
    is that of its own rollout run alone (not vmapped over the plants) so; a mix of one plant
    as the scenario's is the plain objective; bad plants are refused by name."""
    sc = _sc(SMC, t_final=2.0)
    seas = [{"tp": 6.0}, {"tp": 9.0}]
    plants = [{"winch_gain": 0.8}, {}, {"equivalent_mass": 4500.0, "winch_time_constant": 0.1}]
    obj = make_objective(sc, None, None, 6, sea_states=seas, plants=plants)
    assert obj.mix == 6
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    key = jax.random.key(5)
    mixed = np.asarray(jax.jit(lambda th: obj.per_member(th, key, 10.0)[0])(theta))
    b = obj.built
    waves, keys = obj.members(key, 6)
    _, on_plant = scn.mixture_index(6, len(seas), len(plants))
    np.testing.assert_array_equal(on_plant, [0, 0, 1, 1, 2, 2])

    @jax.jit
    def alone(plant, model, w, k):
        res = ro._ensemble(
            b.controller, b.spec, plant, b.ctrl_params, w, b.sensors, b.window, k, model
        )
        return obj.loss.member(res.metrics, res.status, 10.0)

    for p, over in enumerate(plants):
        true = scn.plant_mixture(sc, [over], "p")
        true = jax.tree.map(lambda a: a[0], true)
        mine = np.flatnonzero(on_plant == p)
        w = jax.tree.map(lambda a, i=mine: a[i], waves)
        np.testing.assert_allclose(mixed[mine], alone(true, b.plant, w, keys[mine]), rtol=1e-10)
        if over:  # the model is the nominal plant's, not the true plant's
            assert not np.allclose(mixed[mine], alone(true, true, w, keys[mine]), rtol=1e-3)
    plain = make_objective(sc, None, None, 2)
    one = make_objective(sc, None, None, 2, plants=[{}])
    # with a [model], the model both keep is that one, not the plant
    sc_m = sc.with_overrides(model={"winch_gain": 1.1})
    plain_m = make_objective(sc_m, None, None, 2)
    one_m = make_objective(sc_m, None, None, 2, plants=[{}])
    f = jax.jit(
        lambda th: [o(th, key, 10.0)[0] for o in (plain, one, plain_m, one_m)]  # noqa: B023
    )
    v_plain, v_one, v_plain_m, v_one_m = (float(v) for v in f(theta))
    assert v_one == pytest.approx(v_plain, rel=1e-12)
    assert v_one_m == pytest.approx(v_plain_m, rel=1e-12)
    assert v_plain_m != pytest.approx(v_plain, rel=1e-3)
    for bad, needle in (
        ([{"winch_gain": 0.8, "max_winch_speed": 3.0}], r"plants\[0\]: unknown key 'max_winch_"),
        ([{}, {"equivalent_mass": -1.0}], r"\[tune\] plants\[1\]: \[plant\] equivalent_mass"),
        ({"winch_gain": 0.8}, r"\[tune\] plants = \{.*must be a non-empty list of tables"),
        ([0.8], r"\[tune\] plants\[0\] = 0.8: must be a table"),
    ):
        with pytest.raises(scn.ScenarioError, match=needle):
            make_objective(sc, None, None, 2, plants=bad)


def test_a_plant_spread_draws_each_members_plant_from_its_key():
    """``[tune] plant_spread``: each member on a true plant drawn about its plant (of a mix of
    plants too) from its own noise key, the model the scenario's; each member's loss is that of
    its own rollout on that plant; another ensemble key draws other plants; a spread of 0 is
    the plain objective; bad spreads are refused by name."""
    sc = _sc(SMC, t_final=2.0)
    spread = scn.plant_spread({"winch_gain": 0.3, "winch_time_constant": 0.2}, "[tune] x")
    plants = [{}, {"equivalent_mass": 4500.0}]
    obj = make_objective(sc, None, None, 4, plants=plants, plant_spread=spread)
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    key = jax.random.key(5)
    losses = np.asarray(jax.jit(lambda th: obj.per_member(th, key, 10.0)[0])(theta))
    b = obj.built
    waves, keys = obj.members(key, 4)
    mine = obj.member_plants(keys)
    gains = np.asarray(mine.winch_gain)
    assert np.all(np.abs(gains - 1.0) <= 0.3) and len(set(gains.tolist())) == 4
    np.testing.assert_array_equal(np.asarray(mine.equivalent_mass)[[1, 3]], 4500.0)
    assert np.all(np.abs(np.asarray(mine.winch_time_constant) / 0.07 - 1) <= 0.2)
    other = obj.member_plants(obj.members(jax.random.key(6), 4)[1])
    assert not np.allclose(np.asarray(other.winch_gain), gains)

    @jax.jit
    def alone(plant, model, w, k):
        res = ro._ensemble(
            b.controller, b.spec, plant, b.ctrl_params, w, b.sensors, b.window, k, model
        )
        return obj.loss.member(res.metrics, res.status, 10.0)

    for m in range(4):
        true = jax.tree.map(lambda a, m=m: a[m : m + 1], mine)
        w = jax.tree.map(lambda a, m=m: a[m : m + 1], waves)
        got = alone(jax.tree.map(lambda a: a[0], true), b.plant, w, keys[m : m + 1])
        np.testing.assert_allclose(losses[m], got[0], rtol=1e-10)
    zero = make_objective(sc, None, None, 2, plant_spread=(("winch_gain", 0.0),))
    plain = make_objective(sc, None, None, 2)
    f = jax.jit(lambda th: [o(th, key, 10.0)[0] for o in (zero, plain)])  # noqa: B023
    v_zero, v_plain = (float(v) for v in f(theta))
    assert v_zero == pytest.approx(v_plain, rel=1e-12)
    for bad, needle in (
        ({"winch_speed": 0.1}, r"\[tune\] plant_spread: 'winch_speed' is not a plant parameter"),
        ({"winch_gain": 1.5}, r"\[tune\] plant_spread.winch_gain = 1.5: a relative half-width"),
        ({"winch_gain": -0.1}, r"\[tune\] plant_spread.winch_gain = -0.1: must be >= 0"),
    ):
        with pytest.raises(scn.ScenarioError, match=needle):
            tn.TuneConfig.from_scenario(_sc(SMC, t_final=2.0, tune={**TUNE, "plant_spread": bad}))


def test_an_empty_list_in_tune_is_none_so_a_variant_can_drop_its_parents():
    """[tune] plant_margins, sea_states, plants or delays = []: none, as if omitted (the way a
    config extending another drops the other's list; a value that is not a list is refused, in
    test_bad_tune_input_one_line)."""
    parent = {**TUNE, "plant_margins": ["winch_gain"], "plants": [{"winch_gain": 0.9}]}
    c = tn.TuneConfig.from_scenario(_sc(SMC, t_final=2.0, tune=parent))
    assert c.plant_margins == ["winch_gain"] and c.plants == [{"winch_gain": 0.9}]
    empty = {k: [] for k in ("plant_margins", "sea_states", "plants", "delays")}
    c = tn.TuneConfig.from_scenario(_sc(SMC, t_final=2.0, tune={**parent, **empty}))
    assert (c.plant_margins, c.sea_states, c.plants, c.delays) == (None, None, None, None)


def test_plant_margins_run_every_heldout_member_on_every_scaled_plant():
    """report.plant_margins: each row is the held-out figure of the same members on the plant
    with that parameter scaled, the model nominal, as an objective over that one plant gives
    it (members tiled over the plants and sea states correctly); the reference is the
    nominal plant's held-out figure."""
    sc = _sc(FIR4, t_final=2.0)
    seas = [{"tp": 6.0}, {"tp": 9.0}]
    obj = make_objective(sc, None, None, 2, sea_states=seas)
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    margins, warnings = rp.plant_margins(obj, ["winch_gain", "rope_damping"], 4, 4, 10.0)(theta)
    key = jax.random.key(4)

    def heldout(o):
        return float(jnp.mean(jax.jit(lambda th: o.per_member(th, key, 10.0, 4)[0])(theta)))

    assert margins["nominal_plant_heldout_loss"] == pytest.approx(heldout(obj), rel=1e-10)
    assert [r["factor"] for r in margins["winch_gain"]] == list(rp.PLANT_FACTORS)
    for name, k in (("winch_gain", 0), ("rope_damping", 3)):
        row = margins[name][k]
        assert row["value"] == pytest.approx(float(getattr(obj.built.plant, name)) * row["factor"])
        alone = make_objective(sc, None, None, 2, sea_states=seas, plants=[{name: row["value"]}])
        assert row["heldout_loss"] == pytest.approx(heldout(alone), rel=1e-10)
        assert row["ratio"] == pytest.approx(row["heldout_loss"] / heldout(obj), rel=1e-10)
    assert margins["winch_gain"][0]["ratio"] != pytest.approx(1.0)
    assert warnings == []  # (±10 % of the winch gain does not make this loss 10x worse)
    lines = rp.plant_margins_summary(margins)
    assert lines[0].startswith("plant margins: each plant parameter scaled alone, the model")
    assert lines[1].startswith("  winch_gain: x0.75 ") and len(lines) == 3


def test_array_leaf_of_the_wrong_shape_is_rejected():
    with pytest.raises(scn.ScenarioError, match=r"\[controller\] poles: must be an array of shape"):
        _sc({"type": "fl_pd", "output": "payload", "poles": [5.0, 6.0]})  # ρ = 3 poles


SHARD_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
import ahc_jax
sys.path.insert(0, sys.argv[1])
from test_optimize import _sc, FIR4
from optimize import LossSpec, make_objective
loss = LossSpec.make("rms_payload_heave", {"rms_u": 0.01})
out = {"devices": len(jax.devices())}
res = {}
for d in (1, 2):
    obj = make_objective(_sc(FIR4, t_final=2.0), None, loss, 4, devices=jax.devices()[:d])
    th = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    key = jax.random.key(5)
    (v, aux), g = jax.jit(obj.value_and_grad("forward"))(th, key, 10.0)
    (vr, _), gr = jax.jit(obj.value_and_grad("reverse"))(th, key, 10.0)
    per = jax.jit(lambda t: obj.per_member(t, key, 10.0, 6)[0])(th)  # 6: not split over 4
    res[d] = [float(v), float(vr), float(aux["rms_u"]), *map(float, g), *map(float, gr),
              *map(float, per)]
    # a mix of true delays: each device's share holds whole cycles of it
    late = make_objective(_sc(FIR4, t_final=2.0), None, loss, 4, devices=jax.devices()[:d],
                          delays=[{"delay": 0.3}, {"delay": 0.5}])
    (vl, _), gl = jax.jit(late.value_and_grad("reverse"))(th, key, 10.0)
    res[d] += [float(vl), *map(float, gl)]
out["one"], out["two"] = res[1], res[2]
print(json.dumps(out))
"""


def test_tuner_objective_sharded_over_two_devices_matches_one(tmp_path):
    """Members split over two host devices: the same loss, aux and gradients (both modes),
    also over a mix of true delays."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "shard.py"
    script.write_text(SHARD_SCRIPT)
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
        "JAX_PLATFORMS": "cpu",
    }
    here = str(Path(__file__).parent)
    r = subprocess.run([sys.executable, str(script), here], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    np.testing.assert_allclose(out["two"], out["one"], rtol=1e-10, atol=1e-14)
    assert all(np.isfinite(out["one"])) and all(abs(x) > 0 for x in out["one"][3:13])


def test_truncation_limits_the_gradient_horizon():
    loss = LossSpec.make("rms_rope_extension")
    key = jax.random.key(0)
    grads = {}
    notes = {}
    for trunc in (0.0, 100.0, 0.5):
        sc = _sc(FIR4, t_final=3.0, tune={"truncate_s": trunc})
        obj = make_objective(sc, None, loss, 2, truncate_s=trunc)
        theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
        grads[trunc] = np.asarray(jax.jit(value_and_grad(obj))(theta, key, 10.0)[1])
        c = tn.TuneConfig.from_scenario(sc)
        notes[trunc] = tn.truncation_note(sc, c, obj.truncate_every_s)
    np.testing.assert_allclose(grads[100.0], grads[0.0], rtol=1e-10)  # window longer than run
    # ahc tune says what truncate_s became: cut at whole 0.3 s blocks of the delay line (0.6 s
    # for 0.5), or not within the run (the whole loss's gradient, as just checked)
    assert notes[0.0] is None
    cut = "[tune] truncate_s = 0.5: the gradient is cut every 0.6 s"
    assert notes[0.5] == cut + " (rounded to whole steps and delay-line blocks)"
    assert (
        "cut every 99.9 s, not within the run (t_final = 3): it is the whole loss's" in notes[100.0]
    )
    assert np.all(np.isfinite(grads[0.5]))
    assert not np.allclose(grads[0.5], grads[0.0], rtol=1e-3)


def test_a_truncation_window_shorter_than_a_block_is_cut_where_asked():
    """A window shorter than the delay line's block (the shortest delay's steps, at most
    1000) shortens the block to it: cut every 0.25 s under the 0.3 s delay, every 0.5 s with
    no delay (it was rounded to 1 block: 0.3 s, and 1 s). The values do not move (the loss
    as the untruncated objective's), the gradient does."""
    loss = LossSpec.make("rms_rope_extension")
    key = jax.random.key(0)
    for delay, window, old in ((0.3, 0.25, 0.3), (0.0, 0.5, 1.0)):
        sc = _sc(FIR4, t_final=2.0, delay=delay)
        out = {}
        for trunc in (0.0, window, old):
            obj = make_objective(sc, None, loss, 2, truncate_s=trunc)
            theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
            (v, _), g = jax.jit(value_and_grad(obj, "reverse"))(theta, key, 10.0)
            out[trunc] = (float(v), np.asarray(g), obj.truncate_every_s)
        assert out[window][2] == pytest.approx(window) and out[old][2] == pytest.approx(old)
        assert out[window][0] == pytest.approx(out[0.0][0], rel=1e-12)
        assert np.all(np.isfinite(out[window][1]))
        for other in (0.0, old):  # cut more often than either
            assert not np.allclose(out[window][1], out[other][1], rtol=1e-3), (delay, other)


def test_cache_sized_blocks_change_nothing():
    """The engine splits the layout's blocks to keep [block, members] arrays in the cache
    (SimSpec.block_bytes, block_steps): losses, gradients and the truncation window must not
    move."""
    assert ro._cache_block(1000, 8 * 1024) == 125  # 1 MiB budget
    assert ro._cache_block(1000, 8 * 256) == 125  # 128-step cap
    assert ro._cache_block(1000, 8 * 32) == 125  # 128 rows of 32 members: 32 KiB
    assert ro._cache_block(1000, 8 * 16) == 1000  # 16 KiB: no cap
    assert ro._cache_block(997, 8 * 1024) == 997  # no divisor in [50, 128]: kept
    assert ro._cache_block(1000, 8 * 1024, 1 << 18) == 50  # none within 32: the smallest
    assert ro._cache_block(300, 16 * 64) == 100  # 2 members under a vmap of 64 (batch)
    # a 10-step control period: whole periods per block (100, not 125)
    assert ro._cache_block(1000, 8 * 1024, multiple=10) == 100
    assert ro._cache_block(1000, 8 * 16, multiple=10) == 1000
    # a split block keeps the fewest whole blocks that hold the delay (1 s at 1 ms: 1001 rows)
    lay = dl.DelayLayout((1000, 0, 1000, 1000), 1000, 2000, 400, 1000)
    assert dl.with_block(lay, 50) == dl.DelayLayout((1000, 0, 1000, 1000), 50, 1050, 400, 450)
    loss = LossSpec.make("rms_rope_extension")
    key = jax.random.key(0)
    out = []
    # 300-step blocks (0.3 s delay): whole, split into 60 by the budget, into 100 by the cap,
    # into 100 by the default cap once an outer vmap of 64 (SimSpec.batch) widens the arrays
    sizes = ({"block_bytes": 1 << 30}, {"block_bytes": 2 * 8 * 60})
    for size in sizes + ({"block_steps": 100, "block_min_bytes": 1}, {"batch": 64}):
        obj = make_objective(_sc(FIR4, t_final=3.0), None, loss, 2, truncate_s=0.6)
        obj.built.spec = dataclasses.replace(obj.built.spec, **size)
        theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
        (v, _), g = jax.jit(value_and_grad(obj, "reverse"))(theta, key, 10.0)
        out.append(np.asarray([float(v), *np.asarray(g)]))
    for other in out[1:]:
        np.testing.assert_allclose(other, out[0], rtol=1e-10)
    with pytest.raises(ValueError, match="batch = 0"):
        dataclasses.replace(obj.built.spec, batch=0)


def test_checkpointing_schemes_give_the_same_gradients(monkeypatch):
    """SimSpec.checkpoint: blocks alone, √-nested super-blocks, or super-blocks for the first
    blocks only, the same loss and reverse-mode gradient (the FIR feed-forward's crane filter
    per block and tap register, truncation windows), and the same recorded run; "auto" puts
    the fewest blocks into super-blocks that keep the stored rows within checkpoint_bytes."""
    spec = ro.SimSpec(dt=1e-3, n_steps=100_000)
    mib = 1 << 20
    assert ro._checkpoint_plan(spec, 50, 500, 2048, 2, 1500) == (1, 0)  # 103 MB: blocks alone
    # 200 blocks: 410 MB. 108 of them in 6 super-blocks of 18 (6 × 6.1 MB of rings), the
    # other 92 store their rows (2 MB each) beside those of the super-block being undone
    per, n_super = ro._checkpoint_plan(spec, 200, 500, 2048, 2, 1500)
    assert (per, n_super) == (18, 6)
    assert (200 - 18 * 6 + 18) * 501 * 4096 + 6 * 1500 * 4096 <= 256 * mib
    assert (200 - 18 * 5 + 18) * 501 * 4096 + 5 * 1500 * 4096 > 256 * mib  # one fewer: over
    per, n_super = ro._checkpoint_plan(
        dataclasses.replace(spec, checkpoint="nested"), 200, 500, 2048, 2, 1500
    )
    assert (per, n_super) == (24, 8)  # √(200 · 1500/501) ≈ 24 per super-block; 8 left over
    nothing_read = ro._checkpoint_plan(
        dataclasses.replace(spec, checkpoint="nested"), 8, 125, 16, 0, 0
    )
    assert nothing_read == (3, 2)  # no delayed rows stored: √8 per super-block
    assert ro._checkpoint_plan(
        dataclasses.replace(spec, checkpoint="blocks"), 10**6, 500, 8, 9, 1500
    ) == (1, 0)
    # the readings a block stores: those the controller reads (PD: payload heave and rate)
    assert ro._reads(lambda a, b, c: a * 2.0 + jnp.sin(c), (1.0, 2.0, 3.0)) == [True, False, True]
    with pytest.raises(ValueError, match="checkpoint = 'none'"):
        dataclasses.replace(spec, checkpoint="none")
    loss = LossSpec.make("rms_payload_heave")
    obj = make_objective(_sc(FIR4, t_final=4.0), None, loss, 2, truncate_s=1.5)
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    base = obj.built.spec
    plan = ro._checkpoint_plan
    out, traj = [], []
    for scheme in ("blocks", "nested", "head"):
        if scheme == "head":  # 2 blocks in one super-block, the rest plain
            monkeypatch.setattr(ro, "_checkpoint_plan", lambda s, nb, *a: (2, 1))
        obj.built.spec = dataclasses.replace(
            base, checkpoint="nested" if scheme == "head" else scheme
        )
        (v, _), g = jax.jit(value_and_grad(obj, "reverse"))(theta, jax.random.key(0), 10.0)
        out.append(np.asarray([float(v), *np.asarray(g)]))
        b = scn.build(_sc(FIR4, t_final=4.0))
        b.spec = dataclasses.replace(b.spec, checkpoint=obj.built.spec.checkpoint)
        traj.append(np.asarray(ro.simulate(*b.args()).traj.x))
    monkeypatch.setattr(ro, "_checkpoint_plan", plan)
    assert np.all(out[0][1:] != 0)
    for other in out[1:]:
        np.testing.assert_allclose(other, out[0], rtol=1e-10)
    assert traj[0].shape == (4000, 4)
    for other in traj[1:]:
        np.testing.assert_array_equal(other, traj[0])


@pytest.mark.parametrize(
    "controller,sensors,sim",
    [
        (SMC, {"noise_crane": 0.01}, {"control_period": 0.002}),
        ({**SMC, "predict": "wiener", "history_s": 0.5, "sample_s": 0.05}, {}, {}),
    ],
    ids=["harmonic-noise-period", "wiener"],
)
def test_crane_filter_per_block_changes_nothing(controller, sensors, sim):
    """The crane-tip predictor run per block in its own scan (SimSpec.prefilter, used under
    derivatives) and in the step give the same losses and forward-mode gradients (including
    the predictor's own setting forget_s): with noise on the crane channel, a control period
    of two steps, and the Wiener tap register."""
    sc = _sc(controller, t_final=2.0)
    sc.raw["sensors"].update(sensors)
    sc.raw["sim"].update(sim)
    scn.validate(sc)
    obj = make_objective(sc, ["lam", "k", "eta", "forget_s"], LossSpec.make("rms_payload_heave"), 2)
    waves, keys = obj.members(jax.random.key(3), 2)
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    out = []
    for prefilter in (False, True):
        obj.built.spec = dataclasses.replace(obj.built.spec, prefilter=prefilter)
        f = lambda th: obj._sums(th, 10.0, waves, keys)  # noqa: E731
        (v, _), g = jax.jit(value_and_grad(f, "forward"))(theta)
        out.append(np.asarray([float(v), *np.asarray(g)]))
    assert np.all(np.isfinite(out[0])) and np.all(out[0][1:] != 0)
    np.testing.assert_allclose(out[1], out[0], rtol=1e-12)


def test_transforms_roundtrip_and_bounds():
    sc = _sc({"type": "smc+ngpc", "output": "payload", "horizon": 0.4})
    b = scn.build(sc, record=False)
    pm = make_param_map(b.controller, b.ctrl_params, ["horizon", "k"], {"horizon": [0.1, 2.0]})
    th = pm.to_theta(b.ctrl_params)
    back = pm.to_params(jnp.asarray(th), b.ctrl_params)
    assert float(back.horizon) == pytest.approx(0.4) and float(back.k) == pytest.approx(0.5)
    far = pm.to_params(jnp.asarray(th) + jnp.asarray([50.0, 50.0]), b.ctrl_params)
    assert float(far.horizon) <= 2.0 and float(far.k) > 0
    with pytest.raises(ValueError, match=r"\[tune\] params: 'gain'"):
        make_param_map(b.controller, b.ctrl_params, ["gain"])
    # the taps of a law that predicts without them: empty, one line (before, "tuned" to no
    # effect, result.json holding taps = [])
    with pytest.raises(ValueError, match=r"params: 'taps' of controller 'smc\+ngpc' is empty"):
        make_param_map(b.controller, b.ctrl_params, ["k", "taps"])
    # smc+ngpc's blend: in [0, 1] by a logistic transform, so it is tuned when named and
    # started inside; its default 0 (the thesis's law) is refused by name
    assert "blend" not in make_param_map(b.controller, b.ctrl_params).names
    with pytest.raises(ValueError, match=r"\[controller\] blend = 0.0 must lie strictly inside"):
        make_param_map(b.controller, b.ctrl_params, ["blend"]).to_theta(b.ctrl_params)
    mid = b.ctrl_params._replace(blend=jnp.asarray(0.25))
    pm = make_param_map(b.controller, mid, ["blend", "eta"])
    back = pm.to_params(jnp.asarray(pm.to_theta(mid)), mid)
    assert float(back.blend) == pytest.approx(0.25) and float(back.eta) == pytest.approx(5.0)
    assert 0 < float(pm.to_params(jnp.asarray([-40.0, 0.0]), mid).blend) < 1e-12


def test_package_defaults_on_a_transform_bound_still_get_their_heldout_figure():
    """result.json's heldout_package_default_loss: smc+ngpc's shipped blend 0 lies on its
    transform's bound (no θ expresses it), so it is evaluated as parameters; on the same
    held-out members that gives what the θ path gives for a leaf it can express."""
    raw = {"type": "smc+ngpc", "output": "payload", "predict": "harmonic", "blend": 0.5, "k": 0.2}
    sc = _sc(raw, t_final=2.0, delay=0.0, tune={"heldout_members": 2, "heldout_seed": 3})
    c = tn.TuneConfig.from_scenario(sc)
    figures = {}
    for names in (["blend"], ["k"]):  # blend: the fallback; k: through θ (k shipped 0.5)
        obj = make_objective(sc, names, n_members=2)
        ho = tn._ensemble_losses(obj, c.heldout_seed, c.heldout_members)
        figures[names[0]] = tn.package_default_heldout(obj, ho, 10.0, c)
    # the tuned leaf at its default (blend 0 or k 0.5), the other as the scenario sets it
    obj_b = make_objective(sc, ["blend", "k"], n_members=2)
    shipped = obj_b.built.ctrl_params._replace(blend=jnp.asarray(0.0), k=jnp.asarray(0.5))
    waves, keys = obj_b.members(jax.random.key(3), 2)
    both = float(jnp.mean(obj_b.losses_of(shipped, 10.0, waves, keys)[0]))
    blend_only = obj_b.built.ctrl_params._replace(blend=jnp.asarray(0.0))
    only = float(jnp.mean(obj_b.losses_of(blend_only, 10.0, waves, keys)[0]))
    assert figures["blend"] == pytest.approx(only, rel=1e-12) and 0 < only < 10.0  # no fail
    k_only = obj_b.built.ctrl_params._replace(k=jnp.asarray(0.5))
    assert figures["k"] == pytest.approx(
        float(jnp.mean(obj_b.losses_of(k_only, 10.0, waves, keys)[0])), rel=1e-12
    )
    assert abs(both - only) > 1e-9  # k's default moves the loss: the leaves are told apart


def test_lambda_names_the_sliding_gain_as_spec_spells_it():
    """SPEC §9's own example tunes ``params = ["k", "lambda"]``; "lambda" is a Python keyword, so
    the leaf is ``lam``, and "lambda" is accepted for it in [controller], [tune] params and
    [tune] bounds (and overrides a shipped set's lam); both names at once are refused."""
    b = scn.build(_sc({"type": "smc", "output": "payload", "lambda": 3.0}), record=False)
    assert float(b.ctrl_params.lam) == 3.0
    pm = make_param_map(b.controller, b.ctrl_params, ["k", "lambda"], {"lambda": [0.5, 9.0]})
    assert pm.names == ("k", "lam") and pm.kinds[1] == ("bounded", 0.5, 9.0)
    # (the line names what was written, not the leaf twice: "['lam', 'lam'] names a parameter
    # twice" before)
    twice = (
        r"\[tune\] params = \['k', 'lam', 'lambda'\]: 'lam' is named twice, as 'lam' and 'lambda'"
    )
    with pytest.raises(ValueError, match=twice):
        make_param_map(b.controller, b.ctrl_params, ["k", "lam", "lambda"])
    with pytest.raises(scn.ScenarioError, match="'lam' is given twice, as 'lam' and 'lambda'"):
        scn.build(_sc({"type": "smc", "lam": 2.0, "lambda": 3.0}), record=False)
    with pytest.raises(scn.ScenarioError, match="unknown key 'lambda'"):  # PD has no λ
        _sc({"type": "pd", "lambda": 3.0})
    named = _sc({"tuned": "smc-payload-wiener-js9-delay", "lambda": 3.0})
    assert float(scn.build(named, record=False).ctrl_params.lam) == 3.0


def test_baseline_summary_says_why_a_ratio_is_missing():
    """The CMA-ES line of `ahc tune` states each comparison, or why there is none (it printed
    "ratio >= None" when the gradient ended no better than its start)."""
    bl = {
        "method": "cma-es", "heldout_final_loss": 0.3, "rollouts": 960, "wall_s": 2.0,
        "rollout_ratio_baseline_over_gradient": 0.5, "rollout_ratio_is": "=",
        "gradient_rollouts_to_reach_its_final": 640.0, "heldout_best_loss": 0.25,
        "rollouts_to_reach_best": 320.0, "gradient_rollouts_to_reach_baseline_best": 160.0,
        "rollout_ratio_at_baseline_best": 2.0,
    }  # fmt: skip
    assert "to the gradient's final = 0.5;" in rp.baseline_summary(bl)
    assert "the gradient after 160 (ratio 2)" in rp.baseline_summary(bl)
    never = bl | {"gradient_rollouts_to_reach_baseline_best": None}
    assert "the gradient never reached CMA-ES's best 0.25" in rp.baseline_summary(never)
    flat = bl | {"gradient_rollouts_to_reach_its_final": 0.0, "rollouts_to_reach_best": 0.0}
    text = rp.baseline_summary(flat)
    assert "the gradient ended no better than its start" in text and "None" not in text
    assert "CMA-ES found nothing better than the start" in text
    nm = rp.baseline_summary(never | {"method": "nelder-mead"})
    assert nm.startswith("Nelder-Mead: held-out 0.3") and "CMA" not in nm


def test_whitened_fir_basis_roundtrips_and_conditions_the_taps():
    """tune_basis = "whitened": θ ↔ taps round-trips through the ("linear", W) transform, and
    W conditions the taps: the normalised autocovariance T of the sampled crane-tip rate (the
    predictor error's Hessian) has eigenvalues λ spanning many decades for 32 taps of the
    JONSWAP sea; in θ they are λ/(λ + floor²), so every direction above the floor has one
    within a factor 2 of 1, and those below it stay small instead of being amplified."""
    from ahc_jax import prediction

    fir = {"type": "fir", "tune_basis": "whitened", "taps": "wiener"}
    b = scn.build(_sc(fir, delay=1.0), record=False)
    pm = make_param_map(b.controller, b.ctrl_params, ["taps"])
    th = pm.to_theta(b.ctrl_params)
    back = pm.to_params(jnp.asarray(th), b.ctrl_params)
    np.testing.assert_allclose(back.taps, b.ctrl_params.taps, rtol=1e-9, atol=1e-9)
    w = b.controller.basis.a
    sea = scn.sea_state(_sc(fir, delay=1.0))
    lags = np.arange(32) * 0.25
    r = prediction.autocovariance(sea, lags, order=1)
    t = r[np.abs(np.subtract.outer(np.arange(32), np.arange(32)))] / r[0]
    lam = np.linalg.eigvalsh(t)
    signal = lam > 1e-4  # floor² of fir_whitening's default floor 1e-2
    assert signal.sum() >= 4 and lam[signal].max() / lam[signal].min() > 100
    mu = np.sort(np.linalg.eigvalsh(w.T @ t @ w))
    np.testing.assert_allclose(mu, np.sort(lam / (lam + 1e-4)), atol=1e-9)
    assert np.all(mu[-signal.sum() :] >= 0.5) and np.all(mu <= 1.0 + 1e-12)
    # the whitened θ is what CMA-ES and Adam move; without the basis the taps themselves
    plain = scn.build(_sc({"type": "fir"}), record=False)
    assert plain.controller.basis is None
    assert make_param_map(plain.controller, plain.ctrl_params).kinds[0] == "identity"


def _cliff_run(explode=100.0, steps=60, lr=0.5):
    """Adam steps (tune._adam_step) on a toy loss (θ − 3)² whose minimum lies beyond a cliff
    at θ = 2.2: there the loop "fails" (loss about 50) and its gradient has blown up, pointing
    on, as beyond the delay's stability edge (tune's docstring: the gradient norm from 0.01
    to 1e5…1e14). Returns (θ after each step, the rows stepped back)."""

    def vg(theta, key, fail_loss):
        th = theta[0]
        over = th >= 2.2
        loss = jnp.where(over, 50.0 - th, (th - 3.0) ** 2)
        grad = jnp.where(over, -1e4, 2.0 * (th - 3.0))
        return (loss, {}), grad[None]

    c = tn.TuneConfig(learning_rate=lr, steps=steps, schedule="constant", explode=explode)
    opt, lr_fn = tn._optimizer(c)
    theta0 = jnp.asarray([-2.0])
    f = tn._Fixed(c, None, None, vg, None, None, theta0, opt, jax.random.key(0), 1e3, 1.0, lr_fn)
    loop = tn._Loop(theta0, opt.init(theta0), [], [], [], [], theta0, 1.0, 0.0, {}, 0.0, None)

    def update(theta, opt_state, g, scale):
        upd, opt_state = opt.update(g, opt_state, theta)
        return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, upd)), opt_state

    thetas = []
    for step in range(steps):
        tn._adam_step(f, loop, step, None, update)
        thetas.append(float(loop.theta[0]))
    return np.asarray(thetas), [r for r in loop.hist if r[5]]


def test_a_step_whose_gradient_blew_up_is_stepped_back():
    """``[tune] explode``: a step onto the cliff, where the gradient norm is far above the
    recent median, is stepped back halfway to the last sane θ with the step size halved, so
    θ keeps to the cliff's edge. With explode = 0 (off; the gradient is clipped all the same)
    Adam walks onto the cliff and on along the useless gradient."""
    thetas, back = _cliff_run()
    assert back and all(r[2] > 1e3 and r[1] > 40 for r in back)
    assert thetas.max() < 2.6 and abs(thetas[-1] - 2.2) < 0.05
    thetas, back = _cliff_run(explode=0.0)
    assert not back and thetas[-1] > 10.0
    # the rule's arithmetic: not finite, too few taken steps, the norm against their median
    hist = [[i, 1.0, 0.1, 0.1, i, 0.0] for i in range(5)]
    assert tn._exploded(np.inf, 1.0, hist, 100.0) and tn._exploded(0.1, np.nan, [], 0.0)
    assert not tn._exploded(1e6, 1.0, hist[:4], 100.0)  # fewer than 5 taken steps
    assert tn._exploded(10.1, 1.0, hist, 100.0) and not tn._exploded(9.9, 1.0, hist, 100.0)
    assert not tn._exploded(1e6, 1.0, hist, 0.0)  # explode = 0: only non-finite values
    # rows stepped back do not count in the median (with them it would be 1e3)
    assert tn._exploded(10.1, 1.0, hist + [[5, 1.0, 1e3, 0.1, 5, 1.0]] * 10, 100.0)


def test_cmaes_minimises_a_rotated_quadratic():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((4, 4)))
    a = q @ np.diag([1.0, 10.0, 100.0, 1000.0]) @ q.T
    es = cmaes.init(np.ones(4), 0.5)
    for _ in range(150):
        xs = cmaes.ask(es, 0)
        es = cmaes.tell(es, xs, np.einsum("ij,jk,ik->i", xs, a, xs))
    assert float(es["mean"] @ a @ es["mean"]) < 1e-8


def test_bfgs_minimises_rosenbrock_and_refuses_an_ascent():
    """The host BFGS (line search, inverse-Hessian update) on the 4-D Rosenbrock function,
    whose minimum (1, 1, 1, 1) lies at the end of a curved valley: far past gradient descent's
    reach in 200 iterations."""

    def f_g(x):
        f = np.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
        g = np.zeros_like(x)
        g[:-1] = -400 * x[:-1] * (x[1:] - x[:-1] ** 2) - 2 * (1 - x[:-1])
        g[1:] += 200 * (x[1:] - x[:-1] ** 2)
        return f, g

    x = np.array([-1.2, 1.0, -1.2, 1.0])
    f, g = f_g(x)
    st, evals = bfgs.init(4), 1
    for _ in range(200):
        x_new, f, g_new, _, n = bfgs.search(f_g, x, f, g, bfgs.direction(st, g, 1.0))
        evals += n
        if x_new is None:
            break
        st, x, g = bfgs.update(st, x_new - x, g_new - g), x_new, g_new
    np.testing.assert_allclose(x, 1.0, atol=1e-6)
    assert evals < 300
    h = st["H"]  # positive definite, symmetric
    assert np.allclose(h, h.T) and np.all(np.linalg.eigvalsh(h) > 0)
    # an ascent direction is not searched: nothing is evaluated
    x0 = np.array([-1.2, 1.0, -1.2, 1.0])
    f0, g0 = f_g(x0)
    x_new, _, _, a, n = bfgs.search(f_g, x0, f0, g0, g0)
    assert x_new is None and n == 0 and a == 0.0


TUNE = {
    "params": ["kp", "kd"],
    "loss": "rms_payload_heave",
    "n_members": 2,
    "steps": 6,
    "learning_rate": 0.5,
    "schedule": "constant",
    "heldout_members": 2,
    "eval_every": 2,
    "checkpoint_every": 1,
}
PD_POOR = {"type": "pd", "output": "payload", "kp": 0.05, "kd": 0.01}


def test_tune_lowers_heldout_loss_and_resumes_exactly(tmp_path):
    # reverse mode here: "auto" would take forward mode for two gains, tested below
    tune = {**TUNE, "gradient": "reverse", "weights": {"rms_u": 1e-3}}
    sc = _sc(PD_POOR, t_final=4.0, delay=0.0, tune=tune)
    full = tn.tune(sc, tmp_path / "full", progress=False)
    assert full["heldout_final_loss"] < 0.9 * full["heldout_initial_loss"]
    # a run killed after 3 steps, resumed, ends exactly where the uninterrupted run ended
    with pytest.raises(KeyboardInterrupt):
        tn.tune(sc, tmp_path / "killed", progress=False, _stop_after=3)
    with pytest.raises(scn.ScenarioError, match="checkpoint of an unfinished run; pass --resume"):
        tn.tune(sc, tmp_path / "killed", progress=False)  # would clobber the checkpoint
    with pytest.raises(scn.ScenarioError, match="holds a finished run .*--resume writes its"):
        tn.tune(sc, tmp_path / "full", progress=False)
    # a checkpoint whose θ is in other coordinates than CONFIG's now is refused, not resumed
    ck = tmp_path / "killed" / "checkpoint.npz"
    moved = tmp_path / "moved"
    moved.mkdir()
    state = dict(np.load(ck))
    np.savez(moved / "checkpoint.npz", **{**state, "thetas": state["thetas"] + 1.0})
    with pytest.raises(scn.ScenarioError, match="starts from another θ"):
        tn.tune(sc, moved, resume=True, progress=False)
    # ... and so is another scenario's (the same file run with another --set)
    raw = scn.with_settings(sc.raw, ["tune.seed=5"], tmp_path, tmp_path)
    with pytest.raises(scn.ScenarioError, match=r"different CONFIG \(or --set, or a file it names"):
        tn.tune(scn.Scenario(sc.name, raw, sc.base_dir), tmp_path / "killed", True, False)
    resumed = tn.tune(sc, tmp_path / "killed", resume=True, progress=False)
    assert resumed["params"] == full["params"]
    assert resumed["heldout_final_loss"] == full["heldout_final_loss"]
    for f in ("result.json", "tuned.toml", "history.csv", "loss.png", "before_after.png"):
        assert (tmp_path / "full" / f).exists()
    assert not (tmp_path / "full" / "baseline.toml").exists()  # no baseline in this run
    # the tuned parameters' run on held-out member 0, with `ahc simulate`'s notes
    tuned = full["tuned_heldout_member0"]
    assert tuned["metrics"]["status"] == "ok" and isinstance(tuned["notes"], list)
    # ... with what its trajectory adds, as `ahc simulate` has it (simc.trajectory_facts)
    assert 0 <= tuned["metrics"]["t_max_abs_u"] <= 4.0 and "late_max_abs_u" in tuned["metrics"]
    # ... compared with the uncontrolled plant on the same member (oscillation.py)
    assert tuned["metrics"]["uncontrolled_rms_rope_extension"] > 0
    assert tuned["metrics"]["rope_extension_amplification"] >= 0
    assert full["heldout_best"]["loss"] == min(r[2] for r in full["heldout_curve"])
    # the margins: each gain scaled alone from the tuned one, evaluated on the held-out set
    kp = full["margins"]["kp"]
    assert [r["factor"] for r in kp] == list(rp.MARGIN_FACTORS)
    assert list(full["margins"]) == ["kp", "kd"]
    for r in kp:
        assert r["value"] == pytest.approx(full["params"]["kp"] * r["factor"])
        assert r["ratio"] == pytest.approx(r["heldout_loss"] / full["heldout_final_loss"])
    r = json.loads((tmp_path / "full" / "result.json").read_text())
    for k in ("initial_loss", "final_loss", "heldout_initial_loss", "heldout_final_loss", "params"):
        assert k in r
    assert r["rollouts"] > 0 and r["wall_s"] > 0 and r["meta"]["config"]["tune"]["steps"] == 6
    # the tuned scenario runs and carries the tuned gains
    tuned = scn.load(tmp_path / "full" / "tuned.toml")
    assert tuned.section("controller")["kp"] == pytest.approx(r["params"]["kp"])
    assert r["gradient_mode_used"] == "reverse" and r["gradient_mode_costs"]["forward"] is None
    # the gain set as `python -m optimize.export_defaults` ships it, the loss's weights with it
    shipped = tmp_path / "tuned-sets.toml"
    export_defaults.write(shipped, {"pd-test": export_defaults.entry(tmp_path / "full")})
    entry = tomllib.loads(shipped.read_text())["pd-test"]
    assert entry["controller"]["kp"] == r["params"]["kp"] and entry["seed"] == r["seeds"]["train"]
    assert entry["weights"] == {"rms_u": 1e-3} and entry["loss"] == "rms_payload_heave"


def test_validation_selects_the_step_it_hands_over_and_resumes_exactly(tmp_path):
    """select = "validation": the parameters handed over are those of the evaluated step with
    the lowest validation loss (here a learning rate that overshoots, so not the last step's),
    the same as a run stopped at that step; the held-out figure is that step's, the
    validation evaluations are charged to the rollouts, and a killed run resumes exactly."""
    tune = {**TUNE, "gradient": "reverse", "select": "validation", "learning_rate": 2.0}
    tune["eval_every"] = 1
    sc = _sc(PD_POOR, t_final=4.0, delay=0.0, tune=tune)
    full = tn.tune(sc, tmp_path / "full", progress=False)
    val = np.asarray(full["validation_curve"])
    ho = np.asarray(full["heldout_curve"])
    assert val.shape == (7, 3) and np.array_equal(val[:, :2], ho[:, :2])  # same steps, rollouts
    sel = full["selected"]["step"]
    assert sel == int(val[np.argmin(val[:, 2]), 0]) and 0 < sel < 6
    assert not np.allclose(val[:, 2], ho[:, 2], rtol=1e-3)  # another ensemble than held-out
    assert full["heldout_final_loss"] == ho[sel, 2] and full["heldout_last_loss"] == ho[-1, 2]
    # 6 steps of 2 members at the gradient's cost, and 2 validation members at the start and
    # after each step
    ratio = full["gradient_cost_in_forward_passes"]
    assert full["rollouts"] == pytest.approx(6 * 2 * ratio + 2 * 7, rel=1e-12)
    # the path does not depend on the selection (constant schedule): a run of `sel` steps ends
    # at the selected parameters
    short = {**tune, "select": "last", "steps": sel}
    del short["eval_every"]
    stopped = tn.tune(_sc(PD_POOR, t_final=4.0, delay=0.0, tune=short), tmp_path / "short", False)
    assert full["params"] == pytest.approx(stopped["params"], rel=1e-12)
    assert "heldout_last_loss" in stopped and "selected" not in stopped
    tuned = scn.load(tmp_path / "full" / "tuned.toml")
    assert tuned.section("controller")["kp"] == pytest.approx(full["params"]["kp"])
    assert f"# parameters of step {sel}," in (tmp_path / "full" / "tuned.toml").read_text()
    with pytest.raises(KeyboardInterrupt):
        tn.tune(sc, tmp_path / "killed", progress=False, _stop_after=3)
    resumed = tn.tune(sc, tmp_path / "killed", resume=True, progress=False)
    assert resumed["selected"]["step"] == sel and resumed["params"] == full["params"]
    assert np.array_equal(np.asarray(resumed["validation_curve"])[:, 2], val[:, 2])
    ratio = resumed["gradient_cost_in_forward_passes"]  # timed by the killed run
    assert resumed["rollouts"] == pytest.approx(6 * 2 * ratio + 2 * 7, rel=1e-12)
    # patience = 1: the run stops at the first evaluation that does not lower the validation
    # loss; up to there it is the full run (curves, selection), and --resume on a stopped run
    # does not run on
    since = [i - int(np.argmin(val[: i + 1, 2])) for i in range(len(val))]
    stop = next(i for i, n in enumerate(since) if n >= 1)  # evaluation i is after step i here
    assert 1 < stop < 6
    patient = _sc(PD_POOR, t_final=4.0, delay=0.0, tune={**tune, "patience": 1})
    first = tn.tune(patient, tmp_path / "patient", progress=False)
    assert int(np.load(tmp_path / "patient" / "checkpoint.npz")["stopped"]) == stop
    pat = tn.tune(patient, tmp_path / "patient", resume=True, progress=False)
    assert pat["params"] == first["params"] and pat["validation_curve"] == first["validation_curve"]
    assert pat["stopped_early_at_step"] == stop == pat["steps_done"] and pat["patience"] == 1
    assert np.array_equal(np.asarray(pat["validation_curve"])[:, 2], val[: stop + 1, 2])
    assert pat["selected"]["step"] == int(np.argmin(val[: stop + 1, 2]))
    ratio = pat["gradient_cost_in_forward_passes"]
    assert pat["rollouts"] == pytest.approx(stop * 2 * ratio + 2 * (stop + 1), rel=1e-12)
    assert full["stopped_early_at_step"] is None and full["patience"] is None


def test_margins_scale_each_parameter_alone_and_warn_of_an_edge():
    """report.margins: each tuned leaf scaled alone by MARGIN_FACTORS (e^±0.25, e^±0.5), the
    held-out loss of each against the tuned one, diverged members counted at fail_loss; a
    warning names the leaf that a factor within e^±0.25 makes FRAGILE times worse, another the
    leaf that such a factor makes better than BETTER times (not at a minimum along it). A
    factor that leaves a leaf's bounds is left out, and a vector leaf (the FIR taps) is scaled
    whole."""
    obj = make_objective(_sc(PD_POOR, t_final=1.0, delay=0.0), ["kp", "kd"], None, 2)
    theta = jnp.log(jnp.asarray([2.0, 0.5]))  # kp 2, kd 0.5
    f1, f2 = rp.MARGIN_FACTORS[2], rp.MARGIN_FACTORS[3]  # e^0.25, e^0.5

    def heldout(th, fail):
        # two members: both ∝ 1 + (log kd − log 0.5)²; kp beyond 2·e^0.2 is a cliff where
        # member 1 diverges (NaN) and member 0 rings (×100)
        base = 1.0 + (th[1] - jnp.log(0.5)) ** 2
        over = th[0] > jnp.log(2.0) + 0.2
        return jnp.stack([jnp.where(over, 100.0 * base, base), jnp.where(over, jnp.nan, base)])

    m, warnings = rp.margins(obj, heldout, theta, 1.0, 50.0)
    assert list(m) == ["kp", "kd"]
    assert [r["factor"] for r in m["kp"]] == pytest.approx([np.exp(-0.5), 1 / f1, f1, f2])
    for name, own in (("kp", 2.0), ("kd", 0.5)):
        for r in m[name]:
            assert r["value"] == pytest.approx(own * r["factor"], rel=1e-12)
    kp, kd = m["kp"], m["kd"]
    assert kp[1]["ratio"] == pytest.approx(1.0) and kp[2]["failed_fraction"] == 0.5
    assert kp[2]["heldout_loss"] == pytest.approx((100.0 + 50.0) / 2)
    assert kd[3]["ratio"] == pytest.approx(1.25) and kd[1]["ratio"] == pytest.approx(1.0625)
    assert len(warnings) == 1 and warnings[0].startswith("the tuned kp = 2 has little margin")
    assert "(x1.28) alone raises the held-out loss 75x" in warnings[0]
    assert "50.0 % of the members diverge" in warnings[0]
    # a factor of e^±0.5 alone is not warned of, and FRAGILE is the threshold
    flat = lambda th, fail: jnp.stack([1.0 + (th[1] - jnp.log(0.5)) ** 2] * 2)  # noqa: E731
    assert rp.margins(obj, flat, theta, 1.0, 50.0)[1] == []
    assert rp.margins(obj, flat, theta, 1.0625 / (rp.FRAGILE - 1e-9), 50.0)[1] == []
    assert len(rp.margins(obj, flat, theta, 1.0625 / (rp.FRAGILE + 1e-9), 50.0)[1]) == 1
    lines = rp.margins_summary(m)
    assert lines[0].startswith("margins:") and lines[1].startswith("  kp: x0.607 1x, x0.779 1x")
    assert rp.margins_summary({}) == []
    assert rp.margins_summary(m, "CMA-ES")[0].startswith("CMA-ES's margins:")
    # a tuned loss of 0 (e.g. a loss that only prices slack rope): no division by zero
    zero = lambda th, fail: jnp.stack([(th[0] > jnp.log(2.0) + 0.2) * 1.0] * 2)  # noqa: E731
    m, warnings = rp.margins(obj, zero, theta, 0.0, 50.0)
    assert [r["ratio"] for r in m["kp"]] == [1.0, 1.0, np.inf, np.inf] and len(warnings) == 1
    # bounds: kd within [0.1, 0.6] takes ×1.28 (0.64) and ×1.65 out of them
    bounded = make_objective(
        _sc(PD_POOR, t_final=1.0, delay=0.0), ["kp", "kd"], None, 2, {"kd": [0.1, 0.6]}
    )
    th_b = jnp.asarray(
        bounded.param_map.to_theta(bounded.built.ctrl_params._replace(kp=2.0, kd=0.5))
    )
    m = rp.margins(bounded, lambda th, fail: jnp.ones(2), th_b, 1.0, 50.0)[0]
    assert [r["factor"] for r in m["kd"]] == pytest.approx([np.exp(-0.5), 1 / f1])
    # the FIR taps (whitened) scaled whole: the held-out function sees θ of taps × factor
    fir = make_objective(_sc({**FIR4, "tune_basis": "whitened"}, t_final=1.0), ["taps"], None, 2)
    taps = jnp.asarray([0.5, 0.3, -0.2, 0.1])
    th_f = jnp.asarray(fir.param_map.to_theta(fir.built.ctrl_params._replace(taps=taps)))
    norm = lambda th, fail: jnp.stack(  # noqa: E731
        [jnp.sum(fir.param_map.to_params(th, fir.built.ctrl_params).taps ** 2)] * 2
    )
    m, warnings = rp.margins(fir, norm, th_f, float(jnp.sum(taps**2)), 50.0)
    assert [r["ratio"] for r in m["taps"]] == pytest.approx(np.square(rp.MARGIN_FACTORS))
    assert "value" not in m["taps"][0]
    # ... whose loss |taps|² the taps x0.78 lower to 0.607x: not at a minimum, and said so
    assert warnings == [
        "the tuned taps are not at a minimum along taps: taps x0.779 alone lowers the held-out "
        "loss to 0.607x (0.39 -> 0.23655) (result.json: margins)"
    ]
    # a scalar leaf past a minimum (kd's loss e^(4 (log kd - log 0.5)): x0.78 gives e^-1) is
    # warned of, and BETTER is the threshold
    past = lambda th, fail: jnp.stack([jnp.exp(4 * (th[1] - jnp.log(0.5)))] * 2)  # noqa: E731
    assert rp.margins(obj, past, theta, 1.0, 50.0)[1] == [
        "the tuned kd = 0.5 is not at a minimum along kd: kd = 0.3894 (x0.779) alone lowers "
        "the held-out loss to 0.368x (1 -> 0.36788) (result.json: margins)"
    ]
    edge = float(np.exp(-1.0))
    assert rp.margins(obj, past, theta, edge / (rp.BETTER + 1e-9), 50.0)[1] == []
    assert len(rp.margins(obj, past, theta, edge / (rp.BETTER - 1e-9), 50.0)[1]) == 1


def test_heldout_report_warns_of_diverged_members_and_a_worse_end():
    """result.json's heldout_best (the curve's best evaluation and that step's parameters) and
    the two warnings: held-out members that diverge with the tuned parameters, and a held-out
    loss that ends more than 10 % above its best."""
    obj = make_objective(_sc(PD_POOR, tune=TUNE), ["kp", "kd"], n_members=2)
    thetas = [np.log([0.05, 0.01]) + 0.1 * i for i in range(5)]
    heldout = [[0, 0.0, 1.0], [2, 10.0, 0.5], [4, 20.0, 0.8]]
    report, warnings = rp.heldout_report(obj, heldout, thetas, np.array([0.1, np.nan, 0.2, 0.3]))
    best = report["heldout_best"]
    assert (best["loss"], best["step"], best["rollouts"]) == (0.5, 2, 10.0)
    assert best["params"]["kp"] == pytest.approx(0.05 * np.exp(0.2))
    assert report["heldout_final_failed_fraction"] == 0.25
    assert len(warnings) == 2
    assert warnings[0].startswith("1 of 4 held-out members diverge")
    assert "ended at 0.8, above its best 0.5 (step 2)" in warnings[1]
    heldout[-1][2] = 0.54  # within 10 % of the best, no member diverged: nothing to say
    assert rp.heldout_report(obj, heldout, thetas, np.array([0.1, 0.2]))[1] == []
    # selected on a validation curve: the warning names that step; a validation curve equal
    # to the held-out one (a regular wave) is reported, another one is not
    heldout[-1][2] = 0.8
    warned = rp.heldout_report(obj, heldout, thetas, np.array([0.1]), 0.7, 4, heldout)[1]
    assert len(warned) == 2 and "ended at 0.7" in warned[0] and "step 4's" in warned[0]
    assert "validation and held-out ensembles gave the same losses" in warned[1]
    other = [[0, 0.0, 0.9], [2, 10.0, 0.6], [4, 20.0, 0.7]]
    assert rp.heldout_report(obj, heldout, thetas, np.array([0.1]), 0.5, 2, other)[1] == []


def test_bfgs_tune_descends_on_its_fixed_ensemble_and_resumes_exactly(tmp_path):
    """optimizer = "bfgs": every step's training loss (one fixed ensemble, the line search's
    sufficient decrease) is below the one before, the held-out loss falls, and a run killed
    after 2 steps and resumed ends exactly where the uninterrupted run ended."""
    tune = {**TUNE, "gradient": "reverse", "optimizer": "bfgs", "max_step": 1.0}
    sc = _sc(PD_POOR, t_final=2.0, delay=0.0, tune=tune)
    full = tn.tune(sc, tmp_path / "full", progress=False)
    hist = np.loadtxt(tmp_path / "full" / "history.csv", delimiter=",", skiprows=1)
    assert hist.shape[0] == full["steps_done"] >= 2
    assert np.all(np.diff(hist[:, 1]) < 0)
    assert full["heldout_final_loss"] < 0.9 * full["heldout_initial_loss"]
    assert full["optimizer"] == "bfgs" and full["training_ensemble"] == "fixed"
    # the final training loss is the last accepted point's, on the same fixed ensemble
    assert full["final_loss"] < hist[-1, 1] or full["converged_at_step"]
    with pytest.raises(KeyboardInterrupt):
        tn.tune(sc, tmp_path / "killed", progress=False, _stop_after=2)
    resumed = tn.tune(sc, tmp_path / "killed", resume=True, progress=False)
    assert resumed["params"] == full["params"]
    # (the rollout counts differ: each run times the gradient's cost at its start)
    assert [r[2] for r in resumed["heldout_curve"]] == [r[2] for r in full["heldout_curve"]]


def test_a_tune_with_nothing_random_says_its_heldout_loss_is_the_training_loss(tmp_path):
    """On a regular wave with no sensor noise or plant spread every member is the same run:
    the held-out loss after each step is that step's training loss, and the tuner says so
    (before: a "held-out" figure with nothing held out). A sea, or sensor noise, draws."""
    wave = {"type": "regular", "amplitudes": [0.5], "omegas": [0.7], "phases": [0.0]}
    tune = {**TUNE, "steps": 3, "eval_every": 1}
    sc = _sc(PD_POOR, t_final=2.0, delay=0.0, tune=tune, wave=wave)
    res = tn.tune(sc, tmp_path, progress=False)
    hist = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose([r[2] for r in res["heldout_curve"][:3]], hist[:, 1], rtol=1e-12)
    (note,) = res["notes"]
    why = "[wave] type = 'regular' and no sensor noise or [tune] plant_spread: nothing is drawn"
    assert note.startswith(why + ", so every ensemble is the same run and the held-out loss is")
    assert "n_members = heldout_members = 1 give the same losses" in note
    c = tn.TuneConfig.from_scenario(sc)
    noisy = sc.with_overrides(sensors={"delay": 0.0, "noise_payload": 0.01})
    assert tn.deterministic_note(noisy, c) is None
    assert tn.deterministic_note(_sc(PD_POOR, tune=tune), c) is None  # JONSWAP
    assert "the same 2 runs (one per plant" in tn.deterministic_note(sc, c, mix=2)


def test_bfgs_run_ends_where_its_line_search_fails(tmp_path, monkeypatch):
    """A line search that finds no decrease ends a BFGS run: that step is recorded, the
    held-out loss is evaluated there and the result says where it stopped."""
    real, calls = bfgs.search, []

    def search(*args, **kw):
        calls.append(1)
        return (None, args[2], args[3], 0.0, 3) if len(calls) == 3 else real(*args, **kw)

    monkeypatch.setattr(bfgs, "search", search)
    tune = {**TUNE, "gradient": "reverse", "optimizer": "bfgs", "eval_every": 5}
    # the baseline's budget is the 3 steps' rollouts (a fixed cost, so the same every run)
    tune |= {"baseline": "nelder-mead", "gradient_cost": 3.0}
    res = tn.tune(_sc(PD_POOR, t_final=2.0, delay=0.0, tune=tune), tmp_path, progress=False)
    assert res["converged_at_step"] == 3 and res["steps_done"] == 3 and len(calls) == 3
    assert res["notes"] == []  # a JONSWAP sea: every member draws its own
    # Nelder-Mead on that short budget (the 3 steps' 36 rollouts) got below the gradient's
    # final, so the early stop is not reported as a short budget; its final parameters did
    # better than the gradient's by more than 10 %, which is (baseline.toml has them)
    bl = res["baseline"]
    assert bl["heldout_best_loss"] < res["heldout_final_loss"]
    assert res["heldout_final_loss"] > rp.WORSE_THAN_BEST * bl["heldout_final_loss"]
    assert res["warnings"] == rp.baseline_lower_warning(res) != []
    assert "# warning: Nelder-Mead's final parameters" in (tmp_path / "tuned.toml").read_text()
    assert [r[0] for r in res["heldout_curve"]] == [0, 3]
    hist = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1)
    assert hist.shape[0] == 3 and hist[-1, 5] == 3 and hist[-1, 3] == 0.0
    assert int(np.load(tmp_path / "checkpoint.npz")["step"]) == 3


def test_a_baseline_budget_cut_short_by_an_early_stop_is_reported():
    """When the gradient run stops early (BFGS converged, patience) the baseline's budget, the
    gradient run's rollouts, stops with it: a baseline whose best then stays above the
    gradient's final (by more than the curves' noise) is warned of, naming the knob."""
    c = tn.TuneConfig(params=["taps"], steps=200, baseline="cma", baseline_budget=1.0)
    bl = {"method": "cma-es", "heldout_best_loss": 0.1589}
    res = {
        "converged_at_step": 25,
        "rollouts": 2359.4,
        "heldout_final_loss": 0.0649,
        "baseline": bl,
    }
    (w,) = rp.short_budget_warning(c, res)
    assert w.startswith("the gradient run converged at step 25 of 200, and CMA-ES's budget (1 x")
    assert "its 2359 rollout-equivalents) ended with it" in w and "best 0.1589 is above" in w
    assert w.endswith("([tune] baseline_budget gives it more)")
    stopped = res | {"converged_at_step": None, "stopped_early_at_step": 100}
    assert "stopped (patience) at step 100 of 200" in rp.short_budget_warning(c, stopped)[0]
    # not warned: a run that used all its steps, a baseline within 10 % of the gradient's
    # final (the 4-tap run with four times the budget: 0.064906 against 0.064899), or below it
    assert rp.short_budget_warning(c, res | {"converged_at_step": None}) == []
    assert (
        rp.short_budget_warning(c, res | {"baseline": bl | {"heldout_best_loss": 0.064906}}) == []
    )
    assert rp.short_budget_warning(c, res | {"baseline": bl | {"heldout_best_loss": 0.05}}) == []


def test_auto_gradient_mode_is_a_rule_of_the_parameter_count(tmp_path):
    """gradient = "auto" is forward mode for up to AUTO_MAX_FORWARD parameters and reverse mode
    beyond (not a timing: runs of one config take the same path); only the mode used is timed.
    A checkpoint written with the other mode is refused on resume, naming the key."""
    assert [obj_mod.auto_mode(n) for n in (1, 2, 3, 4, 32)] == ["forward"] * 2 + ["reverse"] * 3
    sc = _sc(PD_POOR, t_final=2.0, delay=0.0, tune=TUNE)  # two PD gains
    with pytest.raises(KeyboardInterrupt):
        tn.tune(sc, tmp_path, progress=False, _stop_after=2)
    ck = dict(np.load(tmp_path / "checkpoint.npz"))
    assert str(ck["mode"]) == "forward" and float(ck["cost_ratio"]) > 0
    np.savez(tmp_path / "checkpoint.npz", **{**ck, "mode": np.asarray("reverse")})
    with pytest.raises(scn.ScenarioError, match="checkpoint used gradient = 'reverse'.*'auto'"):
        tn.tune(sc, tmp_path, resume=True, progress=False)
    np.savez(tmp_path / "checkpoint.npz", **ck)
    res = tn.tune(sc, tmp_path, resume=True, progress=False)
    assert res["gradient_mode_used"] == "forward"
    cost = pytest.approx(float(ck["cost_ratio"]))
    assert res["gradient_mode_costs"] == {"forward": cost, "reverse": None}


def _rough(x):
    """A bowl with a deterministic jitter: Nelder-Mead's contractions fail on it and it shrinks."""
    v = np.sin(x @ np.array([12.9898, 78.233, 37.719, 4.581])) * 43758.5453
    return float(np.sum(x**2) + 0.5 * (v % 1.0))


@pytest.mark.parametrize("name", ["rosen", "rough"])
def test_nelder_mead_follows_scipys_simplices_and_resumes_from_its_state(tmp_path, name):
    """optimize.neldermead against scipy.optimize.minimize(method="Nelder-Mead") from the same
    first simplex: the same simplex and evaluation count after each number of iterations, on
    the 4-D Rosenbrock function (reflections, expansions, contractions) and on a rough bowl
    (shrinks too); a state saved to .npz and loaded continues identically."""
    from scipy.optimize import minimize, rosen

    f = rosen if name == "rosen" else _rough
    x0 = np.array([-1.2, 1.0, 0.5, 2.0])
    st = neldermead.init(f, x0, 0.5)
    sim0 = st["sim"].copy()
    assert int(st["evals"]) == 5
    per_iter = []
    for k in (1, 7, 40, 150):
        while len(per_iter) < k:
            e = int(st["evals"])
            st = neldermead.iterate(f, st)
            per_iter.append(int(st["evals"]) - e)
        ref = minimize(
            f, x0, method="Nelder-Mead",
            # (SciPy counts the first simplex as iteration 1)
            options={"initial_simplex": sim0, "maxiter": k + 1, "maxfev": 10**6, "xatol": 0, "fatol": 0},
        )  # fmt: skip
        assert np.allclose(st["sim"], ref.final_simplex[0], rtol=1e-13, atol=1e-15)
        assert np.allclose(st["fsim"], ref.final_simplex[1], rtol=1e-13, atol=1e-300)
        assert int(st["evals"]) == ref.nfev
    assert st["fsim"][0] < 0.05 * f(x0)
    counts = set(per_iter)  # 1: reflected; 2: expanded or contracted; 6 = n + 2: shrunk
    assert counts == ({1, 2} if name == "rosen" else {1, 2, 6})
    np.savez(tmp_path / "nm.npz", **{k: st[k] for k in ("sim", "fsim", "evals")})
    loaded = dict(np.load(tmp_path / "nm.npz"))
    a, b = neldermead.iterate(f, st), neldermead.iterate(f, loaded)
    assert all(np.array_equal(a[k], b[k]) for k in ("sim", "fsim", "evals"))


def test_nelder_mead_ranks_a_diverged_evaluation_last():
    """A loss that is not finite (the closed loop diverged) is the worst vertex."""
    st = neldermead.init(lambda x: np.nan if x[0] > 5 else float(x @ x), np.array([4.8, 0.0]), 1.0)
    assert st["fsim"][-1] == np.inf and np.all(st["sim"][:-1, 0] <= 5)


def test_tune_with_the_nelder_mead_baseline(tmp_path, monkeypatch):
    """baseline = "nelder-mead": run on the training ensemble of the seed, within the gradient
    run's rollouts (plus at most one iteration), its held-out curve of the best vertex read
    consistently, named in the summary; killed during the baseline, the run resumes to the
    same baseline."""
    # gradient_cost fixes the budget (8 steps of 2 members at 4 passes: 32 evaluations, more
    # than the 5 iterations the kill below needs); with the timed cost (about 2 passes, less
    # on a fast moment) the baseline could end within 5 iterations and the kill not happen
    tune = {**TUNE, "baseline": "nelder-mead", "steps": 8, "gradient_cost": 4.0}
    sc = _sc(PD_POOR, t_final=2.0, delay=0.0, tune=tune)
    res = tn.tune(sc, tmp_path / "full", progress=False)
    bl = res["baseline"]
    assert bl["method"] == "nelder-mead" and bl["training_ensemble"] == "fixed"
    assert bl["rollouts"] == bl["evaluations"] * TUNE["n_members"]
    n = 2  # kp, kd: an iteration takes at most n + 2 evaluations
    budget = int(res["rollouts"] / TUNE["n_members"])  # evaluations, rounded down
    assert budget <= bl["evaluations"] < budget + n + 2
    curve = np.asarray(bl["curve"])
    assert curve[0, 2] == res["heldout_initial_loss"] and curve[-1, 0] == bl["evaluations"]
    assert bl["heldout_final_loss"] == curve[-1, 2] < curve[0, 2]
    assert bl["heldout_best_loss"] == curve[:, 2].min()
    assert rp.baseline_summary(bl).startswith("Nelder-Mead: held-out")
    path = tmp_path / "full" / "baseline.toml"
    found = scn.load(path)
    assert path.read_text().startswith("# Found by the Nelder-Mead")
    assert {k: found.section("controller")[k] for k in bl["params"]} == pytest.approx(bl["params"])
    calls = {"n": 0}
    iterate = neldermead.iterate

    def killed_after_5(evaluate, st):
        calls["n"] += 1
        if calls["n"] > 5:
            raise KeyboardInterrupt
        return iterate(evaluate, st)

    # the gradient part done (the full run's last checkpoint, so the same budget), the
    # baseline killed after 5 iterations
    killed = tmp_path / "killed"
    killed.mkdir()
    shutil.copy(tmp_path / "full" / "checkpoint.npz", killed)
    monkeypatch.setattr(neldermead, "iterate", killed_after_5)
    with pytest.raises(KeyboardInterrupt):
        tn.tune(sc, killed, resume=True, progress=False)
    assert (killed / "baseline_checkpoint.npz").exists() and calls["n"] == 6
    monkeypatch.setattr(neldermead, "iterate", iterate)
    again = tn.tune(sc, killed, resume=True, progress=False)["baseline"]
    assert again["curve"] == bl["curve"] and again["params"] == bl["params"]
    assert again["evaluations"] == bl["evaluations"]
    # gradient_cost: each gradient counted as that many forward passes, not as timed; the
    # baseline's budget follows (8 steps of 2 members at 4 passes: 64 rollouts)
    timed_tune = {k: v for k, v in tune.items() if k != "gradient_cost"}
    timed_sc = _sc(PD_POOR, t_final=2.0, delay=0.0, tune=timed_tune)
    timed = tn.tune(timed_sc, tmp_path / "timed", progress=False)
    fixed = res
    assert fixed["gradient_cost_from"] == "config" and timed["gradient_cost_from"] == "timed"
    assert fixed["gradient_cost_in_forward_passes"] == 4.0
    assert fixed["gradient_mode_costs"][fixed["gradient_mode_used"]] > 1  # timed, reported
    assert fixed["rollouts"] == pytest.approx(8 * TUNE["n_members"] * 4.0, rel=1e-12)
    budget = int(fixed["rollouts"] / TUNE["n_members"])
    assert budget <= fixed["baseline"]["evaluations"] < budget + n + 2
    assert fixed["params"] == timed["params"]  # the count does not touch the path


@pytest.mark.parametrize("wave", ["record", "regular-ramp"])
def test_table_waves_tune_and_their_tuned_toml_runs_from_the_output_folder(tmp_path, capsys, wave):
    """Waves whose table is built inside the jitted objective, where its arrays are traced: a
    measured crane-tip record (`[wave] type = "record"`, a relative path) and a regular wave
    grown over a ramp. Each tunes, and tuned.toml, written in another folder, runs there
    (the record's path made relative to it): `ahc simulate` gets the tuned run's held-out
    figure (these waves are the same for every member). The record's bytes belong to the
    run's digest: edited in place, --resume refuses it."""
    from ahc_jax.outputs import toml_dumps

    (tmp_path / "cfg").mkdir()
    t = np.arange(0.0, 6.0, 0.05)
    w = 0.6 * np.sin(0.9 * t) + 0.2 * np.sin(1.7 * t + 1.0)
    rows = "".join(f"{a:.3f},{b:.6f}\n" for a, b in zip(t, w, strict=True))
    (tmp_path / "cfg" / "rec.csv").write_text("t,w\n" + rows)
    tune = {**TUNE, "steps": 2, "n_members": 1, "heldout_members": 1, "eval_every": 1}
    raw = {
        "wave": {
            "record": {"type": "record", "path": "rec.csv"},
            "regular-ramp": {
                "type": "regular",
                "amplitudes": [0.5],
                "omegas": [0.9],
                "ramp_s": 2.0,
            },
        }[wave],
        "controller": PD_POOR,
        "sim": {"t_final": 5.0, "t_eval_start": 1.0},
        "tune": tune,
    }
    (tmp_path / "cfg" / "c.toml").write_text(toml_dumps(raw))
    out = tmp_path / "runs" / "o"
    assert cli.main(["tune", str(tmp_path / "cfg" / "c.toml"), "--out", str(out)]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["heldout_final_loss"] < res["heldout_initial_loss"]
    if wave == "record":
        path = scn.load(out / "tuned.toml").section("wave")["path"]
        assert path == os.path.join("..", "..", "cfg", "rec.csv")
    assert cli.main(["simulate", str(out / "tuned.toml"), "--out", str(tmp_path / "s")]) == 0
    m = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert m["rms_payload_heave"] == pytest.approx(res["heldout_final_loss"], rel=1e-9)
    if wave == "record":  # the record edited in place: another run, which --resume refuses
        (tmp_path / "cfg" / "rec.csv").write_text("t,w\n" + rows.replace(",0.", ",0.1"))
        argv = ["tune", str(tmp_path / "cfg" / "c.toml"), "--out", str(out), "--resume"]
        assert cli.main(argv) == 2
        assert "was written for a different CONFIG" in capsys.readouterr().err


def _split_by(res: dict, label: str) -> list:
    """result.json's held-out split by one mix (``heldout_by_<label>``), checked: with equal
    shares the held-out figures are the rows' means, and the first two rows differ."""
    rows = res[f"heldout_by_{label}"]
    for when in ("initial", "final"):
        mean = np.mean([r[f"heldout_{when}_loss"] for r in rows])
        assert mean == pytest.approx(res[f"heldout_{when}_loss"], rel=1e-12)
    assert rows[0]["heldout_final_loss"] != pytest.approx(rows[1]["heldout_final_loss"])
    return rows


def test_a_mix_of_true_delays_runs_each_member_on_its_delay_under_the_nominal_design():
    """[tune] delays: member m of an ensemble over sea states and true delays runs on delay
    (m div S) mod D, in sea state m mod S, through the delay line of that delay with the
    controller designed for the scenario's (its Smith predictor and crane-tip horizon at
    0.3 s): each member's loss is that of its own rollout run alone so, and not that of a
    controller designed for its delay; a fresher crane tip is held to the design's delay as
    [sensors] would hold it; bad tables are refused by name."""
    sc = _sc(SMC, t_final=2.0, delay=0.3)
    seas = [{"tp": 6.0}, {"tp": 9.0}]
    delays = [{"delay": 0.3}, {"delay": 0.5}, {"delay_crane": 0.1}]
    obj = make_objective(sc, None, None, 6, sea_states=seas, delays=delays)
    assert obj.mix == 6
    np.testing.assert_array_equal(obj.mix_index(6)[2], [0, 0, 1, 1, 2, 2])
    theta = jnp.asarray(obj.param_map.to_theta(obj.built.ctrl_params))
    key = jax.random.key(5)
    mixed = np.asarray(jax.jit(lambda th: obj.per_member(th, key, 10.0)[0])(theta))
    waves, keys = obj.members(key, 6)
    design = {"delay_steps": 300, "crane_delay_steps": 300}  # the scenario's, pinned
    for d, over in enumerate(delays):
        mine = np.flatnonzero(obj.mix_index(6)[2] == d)
        w = jax.tree.map(lambda a, i=mine: a[i], waves)
        for pinned in (True, False):
            true = sc.with_overrides(sensors=over, controller=design if pinned else {})
            b = scn.build(true, record=False)
            if pinned:
                assert b.controller == obj.built.controller
            res = jax.jit(ro._ensemble, static_argnums=(0, 1))(
                b.controller, b.spec, b.plant, b.ctrl_params, w, b.sensors, b.window, keys[mine]
            )
            alone = np.asarray(obj.loss.member(res.metrics, res.status, 10.0))
            if pinned:
                np.testing.assert_allclose(mixed[mine], alone, rtol=1e-10)
            elif over == {"delay": 0.5}:  # designed for 0.5 s, the law runs otherwise
                assert not np.allclose(mixed[mine], alone, rtol=1e-3)
    bad = [
        (
            [{"dealy": 1.0}],
            r"\[tune\] delays\[0\]: unknown key 'dealy' \(a true delay sets delay, ",
        ),
        ([{}, {"delay": -1.0}], r"\[tune\] delays\[1\]: \[sensors\] delay = -1"),
        ([1.0], r"\[tune\] delays\[0\] = 1.0: must be a table, e.g. \{delay = 1.2\}"),
        ({"delay": 1.0}, r"\[tune\] delays = .*: must be a non-empty list of tables"),
    ]
    for tables, message in bad:
        with pytest.raises(scn.ScenarioError, match=message):
            make_objective(sc, None, None, 2, delays=tables)


def test_a_tune_over_true_delays_reports_the_heldout_loss_on_each(tmp_path, capsys):
    """`ahc tune` with [tune] delays: result.json records them and splits the held-out figure
    by true delay (the rows' mean is that figure), the split is printed, and member counts
    that are not a multiple of the mix are refused. plant_margins = ["delay"]: the held-out
    members with every delay scaled, each row that of an objective on that delay alone."""
    tune = {**TUNE, "delays": [{}, {"delay": 0.6}], "steps": 2, "eval_every": 1}
    tune["plant_margins"] = ["delay"]
    raw = {"controller": PD_POOR, "sensors": {"delay": 0.3}, "sim": {"t_final": 2.0}}
    from ahc_jax.outputs import toml_dumps

    path = tmp_path / "c.toml"
    path.write_text(toml_dumps(raw | {"tune": tune}))
    assert cli.main(["tune", str(path), "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    rows = _split_by(res, "true_delay")
    assert res["delays"] == tune["delays"] and [r["true_delay"] for r in rows] == tune["delays"]
    out = capsys.readouterr().out
    assert "[tune] true delay as [sensors]: held-out loss " in out
    assert "[tune] true delay delay 0.6: held-out loss " in out
    assert "[tune]   delay: x0.75 " in out and "(and the delay) scaled alone" in out
    sc = scn.load(str(path))
    loss = LossSpec.make(tune["loss"])
    obj = make_objective(sc, None, loss, 2, delays=[{"delay": 0.3 * 1.1}])
    cp = obj.built.ctrl_params._replace(**{k: jnp.asarray(v) for k, v in res["params"].items()})
    theta = jnp.asarray(obj.param_map.to_theta(cp))
    key, n = jax.random.key(res["seeds"]["heldout"]), tune["heldout_members"]
    alone = float(jnp.mean(obj.per_member(theta, key, jnp.nan, n)[0]))
    row = res["plant_margins"]["delay"][2]
    assert row["factor"] == 1.1 and row["value"] == pytest.approx(0.33)
    assert row["heldout_loss"] == pytest.approx(alone, rel=1e-10)
    path.write_text(toml_dumps(raw | {"tune": tune | {"n_members": 3}}))
    assert cli.main(["tune", str(path), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "[tune] n_members = 3: must be a multiple of 2 (the 2 delays)" in err


def test_a_tune_over_plants_reports_the_heldout_loss_on_each(tmp_path, capsys):
    """`ahc tune` with [tune] plants (and a plant spread about them): result.json records the
    plants and the spread and splits the held-out figure by plant (the rows' mean is that
    figure), and the split is printed."""
    tune = {**TUNE, "plants": [{}, {"winch_gain": 0.7}], "steps": 2, "eval_every": 1}
    tune["plant_spread"] = {"winch_time_constant": 0.2}
    tune["plant_margins"] = ["winch_gain"]
    raw = {"controller": PD_POOR, "sim": {"t_final": 2.0}, "tune": tune}
    from ahc_jax.outputs import toml_dumps

    path = tmp_path / "c.toml"
    path.write_text(toml_dumps(raw))
    assert cli.main(["tune", str(path), "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    rows = _split_by(res, "plant")
    assert res["plants"] == tune["plants"] and "heldout_by_sea_state" not in res
    assert res["plant_spread"] == tune["plant_spread"]
    assert [r["plant"] for r in rows] == tune["plants"] and rows[1]["members"] == 1
    out = capsys.readouterr().out
    assert "[tune] plant as [plant]: held-out loss " in out
    assert "[tune] plant winch_gain 0.7: held-out loss " in out
    # the tuned gains' plant margins: on the scenario's plant, scaled
    pm = res["plant_margins"]
    assert [r["factor"] for r in pm["winch_gain"]] == list(rp.PLANT_FACTORS)
    assert "[tune] plant margins: each plant parameter scaled alone" in out
    assert "[tune]   winch_gain: x0.75 " in out


def test_fir_tune_with_the_cma_baseline_reports_both_ways(tmp_path):
    """A many-parameter tune (6 FIR taps) with the CMA-ES baseline: both held-out curves are
    written, the rollout ratios are read off them consistently, and tuned.toml carries the taps
    as an array that `ahc simulate` accepts."""
    fir = {"type": "fir", "n_taps": 6, "sample_s": 0.2}
    tune = {**TUNE, "params": ["taps"], "learning_rate": 0.05, "baseline": "cma"}
    # every ensemble (the baseline's too) drawn from a mix of two seas
    tune["sea_states"] = [{"tp": 6.0}, {"tp": 9.0}]
    res = tn.tune(_sc(fir, t_final=3.0, delay=0.3, tune=tune), tmp_path, progress=False)
    rows = res["heldout_by_sea_state"]
    assert [r["sea_state"] for r in rows] == tune["sea_states"] and rows[0]["members"] == 1
    for when in ("initial", "final"):  # equal shares: the held-out figure is the rows' mean
        mean = np.mean([r[f"heldout_{when}_loss"] for r in rows])
        assert mean == pytest.approx(res[f"heldout_{when}_loss"], rel=1e-12)
    assert rows[0]["heldout_final_loss"] != pytest.approx(rows[1]["heldout_final_loss"])
    bl = res["baseline"]
    bl_rows = bl["heldout_by_sea_state"]  # the baseline's final parameters, split the same way
    mean = np.mean([r["heldout_final_loss"] for r in bl_rows])
    assert mean == pytest.approx(bl["heldout_final_loss"], rel=1e-12)
    assert "CMA-ES, sea state tp 6.0: held-out loss " in rp.mix_summary(bl_rows[0], "CMA-ES")
    assert (tmp_path / "baseline_checkpoint.npz").exists() and bl["popsize"] == cmaes.popsize(6)
    curve = np.asarray(bl["curve"])
    assert bl["heldout_best_loss"] == pytest.approx(curve[:, 2].min())
    assert bl["rollouts_to_reach_best"] == curve[np.argmin(curve[:, 2]), 1]
    grad = np.asarray(res["heldout_curve"])
    if bl["gradient_rollouts_to_reach_baseline_best"] is not None:
        reached = grad[grad[:, 2] <= bl["heldout_best_loss"], 1]
        assert bl["gradient_rollouts_to_reach_baseline_best"] == reached[0]
    if bl["rollout_ratio_at_baseline_best"] is not None:
        assert bl["rollout_ratio_at_baseline_best"] == pytest.approx(
            bl["rollouts_to_reach_best"] / bl["gradient_rollouts_to_reach_baseline_best"]
        )
    tuned = scn.load(tmp_path / "tuned.toml")
    assert tuned.section("controller")["taps"] == pytest.approx(res["params"]["taps"])
    assert len(res["params"]["taps"]) == 6
    # the baseline's final parameters, as runnable as tuned.toml
    assert bl["toml"] == "baseline.toml"
    text = (tmp_path / "baseline.toml").read_text()
    assert text.startswith("# Found by the CMA-ES baseline")
    assert f"{bl['heldout_final_loss']:.6g} (the gradient's, tuned.toml: " in text
    found = scn.load(tmp_path / "baseline.toml")
    scn.validate(found)
    assert found.section("controller")["taps"] == pytest.approx(bl["params"]["taps"])
    assert found.section("controller")["taps"] != pytest.approx(res["params"]["taps"])
    # the baseline's margins: its taps scaled whole, evaluated again here on the held-out set
    rows = bl["margins"]["taps"]
    assert [r["factor"] for r in rows] == list(rp.MARGIN_FACTORS)
    sc = _sc(fir, t_final=3.0, delay=0.3, tune=tune)
    c = tn.TuneConfig.from_scenario(sc)
    obj = make_objective(
        sc, ["taps"], LossSpec.make(c.loss, c.weights), c.n_members, sea_states=c.sea_states
    )
    taps = jnp.asarray(bl["params"]["taps"]) * rows[2]["factor"]
    th = obj.param_map.to_theta(obj.built.ctrl_params._replace(taps=taps))
    again = tn._ensemble_losses(obj, c.heldout_seed, c.heldout_members)(th, res["fail_loss"])
    assert rows[2]["heldout_loss"] == pytest.approx(float(jnp.mean(again)), rel=1e-9)
    assert rows[2]["ratio"] == pytest.approx(rows[2]["heldout_loss"] / bl["heldout_final_loss"])


def test_a_baseline_ending_lower_is_warned_of():
    """result.json's warnings say so when the baseline's final parameters gave a held-out loss
    more than the curves' noise (10 %) below the gradient's, and name baseline.toml."""
    bl = {"method": "cma-es", "heldout_final_loss": 0.19}
    (w,) = rp.baseline_lower_warning({"heldout_final_loss": 0.25, "baseline": bl})
    assert "CMA-ES's final parameters" in w and "0.19 against 0.25" in w and "baseline.toml" in w
    for grad in (0.20, 0.19, 0.15):  # within 10 % above, equal, below
        assert rp.baseline_lower_warning({"heldout_final_loss": grad, "baseline": bl}) == []


@pytest.mark.parametrize(
    "tune, needle",
    [
        ({"stepz": 3}, "[tune] unknown key 'stepz' (did you mean 'steps'?)"),
        ({"loss": "max_abs_foo"}, "[tune] loss = 'max_abs_foo': not a metric"),
        ({"loss": "slack_fraction"}, "zero gradient"),
        ({"params": ["kq"]}, "[tune] params: 'kq' is not a parameter"),
        ({"steps": 0}, "[tune] steps = 0: must be >= 1"),
        ({"baseline": "bobyqa"}, "[tune] baseline = 'bobyqa'"),
        ({"weights": {"rms_u": -1.0}}, "[tune] weights.rms_u = -1.0: must be finite and >= 0"),
        ({"bounds": {"kp": [-1.0, 2.0]}}, "[tune] bounds.kp = [-1.0, 2.0]: 'kp' is >= 0"),
        ({"params": []}, "[tune] params = []: names nothing to tune"),
        ({"optimizer": "sgd"}, "[tune] optimizer = 'sgd': use one of ['adam', 'bfgs']"),
        ({"optimizer": "bfgs", "truncate_s": 5.0}, "[tune] optimizer = 'bfgs' needs the loss's"),
        ({"max_step": 0.0}, "[tune] max_step = 0.0"),
        ({"select": "best"}, "[tune] select = 'best': use one of ['last', 'validation']"),
        ({"select": "validation", "validation_seed": 1}, "[tune] validation_seed = 1: must differ"),
        ({"validation_members": 8}, "[tune] validation_members: read only with select"),
        ({"patience": 2}, "[tune] patience: read only with select"),
        ({"select": "validation", "patience": 0}, "[tune] patience = 0: must be >= 1"),
        ({"gradient_cost": 0.5}, "[tune] gradient_cost = 0.5: must be >= 1"),
        ({"gradient_cost": "fast"}, "[tune] gradient_cost = 'fast': must be a number"),
        ({"sea_states": [{"tp": 6.0}]}, "[tune] sea_states: needs an irregular [wave]"),
        ({"weights": {"startup_rms_u": 1.0}}, "[tune] 'startup_rms_u': prices the start-up"),
        (
            {"sea_states": [{"tp": 6.0}, {"tp": 9.0}], "n_members": 3},
            "[tune] n_members = 3: must be a multiple of 2 (the 2 sea_states)",
        ),
        (
            {
                "plants": [{}, {"winch_gain": 0.9}, {"winch_gain": 1.1}],
                "n_members": 3,
                "heldout_members": 4,
            },
            "[tune] heldout_members = 4: must be a multiple of 3 (the 3 plants)",
        ),
        ({"plants": [{"winch_gain": "fast"}]}, "[tune] plants[0]: [plant] winch_gain = 'fast'"),
        ({"plant_margins": ["winch_speed"]}, "[tune] plant_margins: 'winch_speed' is not a plant"),
        (
            {"plant_margins": "winch_gain"},
            "[tune] plant_margins = 'winch_gain': must be a list of plant parameter names",
        ),
    ],
)
def test_bad_tune_input_one_line(tmp_path, capsys, tune, needle):
    raw = {"controller": PD_POOR, "sim": {"t_final": 1.0}, "tune": tune}
    path = tmp_path / "c.toml"
    from ahc_jax.outputs import toml_dumps

    path.write_text(toml_dumps(raw))
    rc = cli.main(["tune", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and needle in err and "\n" not in err


def test_shipped_tuned_gains_are_valid_scenarios():
    """ahc reproduce's "-tuned-" cases use gain sets from ahc_jax/defaults/tuned.toml."""
    from ahc_jax import reproduce as rp

    names = {c[3] for c in rp.CASES if isinstance(c[3], str)}
    assert names
    for n in names:
        ctrl, plant, source = rp.tuned(n)
        if n in ("fir-mixed-delay", "smc-payload-fir-mixed-delay"):  # tuned over two seas,
            # and its provenance says which
            assert "over a mix of the sea states tp 6.0; tp 9.0;" in source
        if n == "smc-payload-harmonic-js9-delay-robust":  # tuned over four true plants
            assert (
                "over the true plants winch_gain 0.85; winch_gain 1.15; equivalent_mass" in source
            )
            assert "the model nominal;" in source
        if n == "smc-payload-harmonic-js9-delay-wide":  # the corners of a box of two
            corner = "winch_gain 1.25, winch_time_constant 0.0525; winch_gain 1.25, winch_time"
            assert corner in source
        sc = rp._scenario(rp.W1, 1.0, ctrl, plant)
        b = scn.build(sc, record=False)
        assert plant["max_winch_speed"] == 4.0 and "ahc tune" in source
        assert getattr(b.controller, "u_limit", 4.0) == 4.0  # the model-based laws know it
        # the fir predictor's own settings are printed for it alone
        fir = getattr(b.controller, "predict", None) == "fir"
        assert ("fir_blend_s=0.25" in rp._gains(b, source)) == fir
        tuned = [k for k in b.ctrl_params._fields if k in ctrl]
        assert tuned
        for k in tuned:
            np.testing.assert_allclose(getattr(b.ctrl_params, k), ctrl[k], rtol=1e-12)


def test_a_controller_table_names_a_shipped_gain_set(monkeypatch):
    """``tuned = NAME`` in [controller] (and in a sweep's controller tables) expands to that
    gain set's controller table from ahc_jax/defaults/tuned.toml; keys beside it override."""
    from ahc_jax.defaults import gain_sets
    from sweeps import sweep as sw

    entry = gain_sets()["smc-payload-wiener-js9-delay"]["controller"]
    raw = {
        "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0, "rao": {}},
        "sensors": {"delay": 1.0},
        "controller": {"tuned": "smc-payload-wiener-js9-delay", "eta": 2.0},
        "sim": {"t_final": 5.0},
    }
    sc = scn.Scenario("named", raw)
    scn.validate(sc)
    b = scn.build(sc, record=False)
    assert b.controller.name == "smc" and b.controller.predict == "wiener"
    for k in ("lam", "k", "phi"):
        np.testing.assert_allclose(getattr(b.ctrl_params, k), entry[k], rtol=1e-15)
    np.testing.assert_allclose(b.ctrl_params.eta, 2.0)
    sweep = {"controllers": [{"name": "w", "tuned": "smc-payload-wiener-js9-delay"}]}
    cfg = sw.parse(scn.Scenario("s", raw | {"sweep": sweep}))
    assert cfg["controllers"] == [("w", dict(entry))]
    # result files record the gain set as it was (tuned.toml may be regenerated later)
    from ahc_jax import outputs as io

    recorded = io.meta(raw | {"sweep": sweep})["gain_sets"]
    assert list(recorded) == ["smc-payload-wiener-js9-delay"]
    assert recorded["smc-payload-wiener-js9-delay"]["controller"] == entry
    assert "gain_sets" not in io.meta({"controller": {"type": "pd"}})
    # a resumed tune or sweep recognises its checkpoints by a digest that covers the named
    # sets (tuned.toml may be regenerated in between); without one it is the raw config's
    import copy
    import hashlib
    import json

    from ahc_jax import defaults

    plain = scn.Scenario("p", {"controller": {"type": "pd"}})
    text = json.dumps(plain.raw, sort_keys=True, default=str).encode()
    assert scn.digest(plain) == hashlib.sha256(text).hexdigest()[:16]
    named = scn.Scenario("n", raw)
    before = scn.digest(named)
    changed = copy.deepcopy(defaults.gain_sets())
    changed["smc-payload-wiener-js9-delay"]["controller"]["lam"] = 1.0
    monkeypatch.setattr(defaults, "gain_sets", lambda: changed)
    assert scn.digest(named) != before
