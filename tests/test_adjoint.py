"""The float32 adjoint (SimSpec.adjoint = "float32", ahc_jax/adjoint.py): the value is the
float64 rollout's, bit for bit; the reverse-mode derivative is the float32 rollout's, checked
against the float64 adjoint and against central finite differences of the float64 loss."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import w1_metric

from ahc_jax import delay as dl
from ahc_jax import plant as pl
from ahc_jax import rollout as ro
from ahc_jax import scenario as scn
from ahc_jax.controllers.basic import PD

#: float32 rounding carried through a few thousand steps: measured up to 1.8e-5 relative
#: (winch_time_constant, the PD case below), 4e-7 to 7e-7 on the bench's gains over 100 s
REL = 1e-4


def _pd_loss(spec, frac):
    ctrl = PD()
    # two metrics of one rollout: the output cotangents that are not zero are those carried back
    both = lambda m: m["rms_rope_extension"] + 0.1 * m["rms_payload_heave"]  # noqa: E731
    return ctrl, w1_metric(ctrl, spec, frac, both)


def test_float32_adjoint_value_exact_gradient_close():
    spec, frac = ro.make_spec(1e-3, 4.0, {g: 0.25 for g in dl.GROUPS}, record=False)
    low = dataclasses.replace(spec, adjoint="float32")
    ctrl, f = _pd_loss(spec, frac)
    plant = pl.make_params()
    cp = ctrl.default_params(plant, 1e-3)
    _, f_low = _pd_loss(low, frac)
    v64, g64 = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(cp, plant)
    v32, g32 = jax.jit(jax.value_and_grad(f_low, argnums=(0, 1)))(cp, plant)
    assert float(v32) == float(v64)  # the value: the float64 rollout's own
    names = [*cp._fields, *plant._fields]
    for name, a, b in zip(names, jax.tree.leaves(g32), jax.tree.leaves(g64), strict=True):
        assert a.dtype == jnp.float64, name
        assert float(a) == pytest.approx(float(b), rel=REL, abs=1e-30), name
    assert float(g64[1].static_tension) == 0.0  # a parameter the loss does not read
    # against central differences of the float64 loss, two gains and two plant parameters
    fj = jax.jit(f)
    for tree, name, g in (
        (cp, "kp", g32[0].kp),
        (cp, "kd", g32[0].kd),
        (plant, "equivalent_mass", g32[1].equivalent_mass),
        (plant, "rope_damping", g32[1].rope_damping),
    ):
        v = float(getattr(tree, name))
        h = 1e-5 * abs(v)
        up, dn = (tree._replace(**{name: jnp.asarray(v + d)}) for d in (h, -h))
        pair = ((up, plant), (dn, plant)) if tree is cp else ((cp, up), (cp, dn))
        fd = (float(fj(*pair[0])) - float(fj(*pair[1]))) / (2 * h)
        assert float(g) == pytest.approx(fd, rel=1e-3), name


def test_float32_adjoint_through_a_model_based_ensemble_and_parameter_sets():
    """SMC (its model-based observer) on JONSWAP, no delay, 4 members in
    chunks of 2 (each chunk its own low-precision VJP), and under a vmap over two gain sets:
    the gains' gradient within REL of the float64 adjoint's; the scenario key reaches
    SimSpec; a bad value is refused naming it."""
    raw = {
        "wave": {"type": "jonswap", "hs": 3.0, "tp": 9.0},
        "sensors": {"delay": 0.0},
        "controller": {"type": "smc", "output": "payload"},
        "sim": {"t_final": 2.0, "adjoint": "float32"},
    }
    sc = scn.Scenario("s", raw)
    scn.validate(sc)
    b = scn.build(sc, record=False, n_members=4)
    assert b.spec.adjoint == "float32"
    low = dataclasses.replace(b.spec, member_bytes=1, member_min=2)  # 2 chunks of 2
    same = dataclasses.replace(low, adjoint="same")

    def loss(cp, spec):
        r = ro._ensemble(b.controller, spec, b.plant, cp, b.wave, b.sensors, b.window, b.key)
        return jnp.mean(r.metrics["rms_payload_heave"])

    # two gain sets under a vmap: each set's gradient is that set's alone
    sets = jax.tree.map(lambda a: jnp.stack([a, 1.5 * a]), b.ctrl_params)
    g64, g32 = (jax.jit(jax.vmap(jax.grad(lambda c, s=s: loss(c, s))))(sets) for s in (same, low))
    for name in ("lam", "k"):
        a, r = np.asarray(getattr(g32, name)), np.asarray(getattr(g64, name))
        assert np.all(r != 0) and abs(r[1] - r[0]) > 1e-3 * abs(r[0]), name
        np.testing.assert_allclose(a, r, rtol=REL, err_msg=name)
    with pytest.raises(scn.ScenarioError, match=r"\[sim\] adjoint = 'float16'"):
        scn.validate(scn.Scenario("s", {**raw, "sim": {"adjoint": "float16"}}))
    with pytest.raises(ValueError, match="adjoint = 'half'"):
        dataclasses.replace(b.spec, adjoint="half")


def test_tuner_and_sensitivity_take_reverse_mode_under_the_float32_adjoint():
    """JAX defines no forward mode through the float32 adjoint: the tuner's "auto" then means
    reverse mode and an explicit "forward" is refused naming both keys; `ahc sensitivity`
    (forward mode otherwise) differentiates in reverse mode, to the same derivatives."""
    from optimize.objective import make_objective
    from sweeps import sensitivity as sn

    raw = {
        "wave": {"type": "regular", "amplitudes": [0.5], "omegas": [5.0], "phases": [0.0]},
        "sensors": {"delay": 0.2},
        "controller": {"type": "pd", "output": "payload"},
        "sim": {"t_final": 2.0},
    }
    sc64 = scn.Scenario("s", raw)
    sc32 = scn.Scenario("s", {**raw, "sim": {"t_final": 2.0, "adjoint": "float32"}})
    for sc in (sc64, sc32):
        scn.validate(sc)
    assert make_objective(sc64, ["kp", "kd"]).gradient_mode("auto") == "forward"
    obj = make_objective(sc32, ["kp", "kd"])
    assert obj.gradient_mode("auto") == obj.gradient_mode("reverse") == "reverse"
    with pytest.raises(scn.ScenarioError, match=r"\[sim\] adjoint = 'float32'.*'forward'"):
        obj.gradient_mode("forward")
    params = ["equivalent_mass", "rope_damping"]
    r64, r32 = (
        sn.sensitivity(sc, "rms_rope_extension", params, n_members=2) for sc in (sc64, sc32)
    )
    assert (r64["gradient_mode"], r32["gradient_mode"]) == ("forward", "reverse")
    assert r32["metric_value"] == pytest.approx(r64["metric_value"], rel=1e-12)
    for n in params:
        d64, d32 = r64["sensitivity"][n]["derivative"], r32["sensitivity"][n]["derivative"]
        assert d64 != 0 and d32 == pytest.approx(d64, rel=REL), n
