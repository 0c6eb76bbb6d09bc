"""The plant: hydraulic winch + elastic rope + submerged payload, 1-DOF heave (SPEC §2).

State x = [Δl, Δl̇, ψ, ψ̇] (M3): dynamic rope extension [m] and its rate [m/s], winch angle
[rad] (positive pays out) and its rate [rad/s]. z points down. Parameters are a pytree of
scalar arrays (:class:`PlantParams`) so ``grad`` and ``vmap`` reach every one of them; the
rope model ("linear" / "slack") is a static string argument, not a leaf (see :func:`rope_force`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

GRAVITY = 9.81  # m/s²
STEEL_DENSITY = 7850.0  # kg/m³

ROPE_MODELS = ("linear", "slack")


class PlantParams(NamedTuple):
    """Physical constants of the plant; names are the TOML/API names of SPEC §2 (SI units)."""

    youngs_modulus: jax.Array  # E [Pa]
    rope_area: jax.Array  # A [m²]
    rope_length0: jax.Array  # l0 [m]
    equivalent_mass: jax.Array  # m_eq [kg]
    winch_time_constant: jax.Array  # T_w [s]
    winch_radius: jax.Array  # r_w [m]
    winch_gain: jax.Array  # K_w [rad/s per unit u]
    rope_damping: jax.Array  # d_r [N s/m]
    water_density: jax.Array  # ρ_w [kg/m³]
    drag_coefficient: jax.Array  # C_ds [-]
    payload_area: jax.Array  # A_p [m²]
    static_tension: jax.Array  # T_0 [N]


PARAM_NAMES: tuple[str, ...] = PlantParams._fields

#: Provenance of every preset value; "assumed" ones are not in the thesis (SPEC §2).
THESIS_PROVENANCE = {
    "youngs_modulus": "thesis Table 4.1",
    "rope_area": "thesis Table 4.1 (rope diameter 50 mm)",
    "rope_length0": "thesis Table 4.1",
    "equivalent_mass": "thesis Table 4.1",
    "winch_time_constant": "thesis Table 4.1",
    "winch_radius": "thesis Table 4.1",
    "winch_gain": "assumed: u is the commanded winch speed [rad/s]",
    "rope_damping": "assumed: 2 % damping ratio of the rope-payload mode",
    "water_density": "sea water",
    "drag_coefficient": "assumed: blunt subsea body",
    "payload_area": "assumed",
    "static_tension": "assumed: submerged steel payload, m_eq g (1 - rho_w / rho_steel)",
}


def thesis_values() -> dict[str, float]:
    """The `thesis` preset as plain floats (SPEC §2 table)."""
    E, A, l0, m = 200e9, math.pi * 0.025**2, 2000.0, 3.8e3
    c = E * A / l0
    return {
        "youngs_modulus": E,
        "rope_area": A,
        "rope_length0": l0,
        "equivalent_mass": m,
        "winch_time_constant": 0.07,
        "winch_radius": 1.0,
        "winch_gain": 1.0,
        "rope_damping": 2 * 0.02 * math.sqrt(c * m),
        "water_density": 1025.0,
        "drag_coefficient": 1.2,
        "payload_area": 1.5,
        "static_tension": m * GRAVITY * (1 - 1025.0 / STEEL_DENSITY),
    }


PRESETS = {"thesis": thesis_values}


def make_params(preset: str = "thesis", dtype=jnp.float64, **overrides: float) -> PlantParams:
    """Plant parameters from a preset with keyword overrides (SPEC §2 names)."""
    values = PRESETS[preset]()
    unknown = set(overrides) - set(values)
    if unknown:
        raise KeyError(f"unknown plant parameter(s): {sorted(unknown)}")
    values.update(overrides)
    return PlantParams(**{k: jnp.asarray(values[k], dtype) for k in PARAM_NAMES})


def drawn(p: PlantParams, key, spread: tuple = ()) -> PlantParams:
    """A true plant drawn about ``p``: each parameter named in ``spread`` (pairs (name, s), s in
    [0, 1)) times 1 + s·u, u uniform in [-1, 1] from ``key`` (in float64, so float32 and
    float64 runs draw the same plants); ``p`` itself without a spread."""
    if not spread:
        return p
    u = jax.random.uniform(key, (len(spread),), jnp.float64, -1.0, 1.0)
    u = u.astype(p.equivalent_mass.dtype)
    return p._replace(
        **{name: getattr(p, name) * (1 + s * u[i]) for i, (name, s) in enumerate(spread)}
    )


def composite_mass(payload_mass, added_mass, rope_mass_per_length, rope_length):
    """M10: m_eq = m_p + A33 + m_lr l / 3 [kg] (a third of the rope mass moves with the payload)."""
    return payload_mass + added_mass + rope_mass_per_length * rope_length / 3.0


# ----- derived quantities -----------------------------------------------------------------


def rope_length(p: PlantParams, psi):
    """M1: unstretched rope length l = l0 + r_w ψ [m]."""
    return p.rope_length0 + p.winch_radius * psi


def stiffness(p: PlantParams, psi=0.0):
    """M2: rope stiffness c(l) = E A / l [N/m]."""
    return p.youngs_modulus * p.rope_area / rope_length(p, psi)


def natural_frequency(p: PlantParams):
    """ω_n = √(c(l0)/m_eq) [rad/s] of the rope-payload mode with the winch fixed."""
    return jnp.sqrt(stiffness(p) / p.equivalent_mass)


def damping_ratio(p: PlantParams):
    """ζ = d_r / (2 √(c m_eq)) of the rope-payload mode."""
    return p.rope_damping / (2.0 * jnp.sqrt(stiffness(p) * p.equivalent_mass))


def payload_heave(p: PlantParams, x, w, wd):
    """M4: payload heave z and rate ż (earth frame, from its rest depth) [m, m/s]."""
    z = p.winch_radius * x[2] + x[0] + w
    zd = p.winch_radius * x[3] + x[1] + wd
    return z, zd


@jax.custom_jvp
def signed_square(v):
    """v|v|, with its derivative 2|v| written out (see :func:`drag`)."""
    return v * jnp.abs(v)


@signed_square.defjvp
def _signed_square_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    a = jnp.abs(v)
    return v * a, 2.0 * a * dv


def drag(p: PlantParams, zd):
    """M6: quadratic drag F_d = ½ ρ_w C_ds A_p ż|ż| [N].

    ż|ż| has the derivative 2|ż|. Differentiated as a product, it would be |ż| + ż·sign(ż),
    and reverse mode would then store three arrays per RK4 stage (ż, |ż| and the sign mask)
    where one will do. XLA recomputes the stage state inside each of them, so the written-out
    derivative made the PD gradient 1.1× faster (see README, Performance)."""
    return 0.5 * p.water_density * p.drag_coefficient * p.payload_area * signed_square(zd)


@jax.custom_jvp
def _elastic(ea, length, dl):
    return (ea / length) * dl


@_elastic.defjvp
def _elastic_jvp(primals, tangents):
    (ea, length, dl), (d_ea, d_length, d_dl) = primals, tangents
    f = (ea / length) * dl
    return f, (d_ea * dl + ea * d_dl - f * d_length) / length


def elastic_force(p: PlantParams, x):
    """c(l) Δl = E A Δl / l [N] (M2, M7), with its derivative written out: a tangent with one
    division by l and nothing stored but l and the force, where the quotient rule also stores
    1/l² (the PD gradient w.r.t. every plant parameter 1.1× faster, measured)."""
    return _elastic(p.youngs_modulus * p.rope_area, rope_length(p, x[2]), x[0])


def tension(p: PlantParams, x):
    """M9: rope tension at the top T = T_0 + c Δl + d_r Δl̇ [N] (the unclipped value)."""
    return p.static_tension + elastic_force(p, x) + p.rope_damping * x[1]


def rope_force(p: PlantParams, x, rope_model: str):
    """Dynamic rope force on the payload, c Δl + d_r Δl̇ [N] (M7).

    ``"slack"``: the rope cannot push, so the total force T is clipped at 0 and the dynamic part
    is max(T, 0) − T_0 (differentiable wherever T ≠ 0).
    """
    if rope_model == "linear":
        return elastic_force(p, x) + p.rope_damping * x[1]
    if rope_model == "slack":
        return jnp.maximum(tension(p, x), 0.0) - p.static_tension
    raise ValueError(f"rope_model: unknown value {rope_model!r} (use 'linear' or 'slack')")


class State(NamedTuple):
    """Plant state (M3); a tuple of scalars so that under ``vmap`` each is a contiguous array."""

    dl: jax.Array  # Δl [m]
    dld: jax.Array  # Δl̇ [m/s]
    psi: jax.Array  # ψ [rad]
    psid: jax.Array  # ψ̇ [rad/s]


def slewed(u, u_prev, du_max):
    """The winch input moved from ``u_prev`` towards ``u`` by at most ``du_max`` (a rate limit
    over one update). The engine applies it to the plant (``rollout.limited``), and a
    model-based law to its internal model, so that the two get the same input."""
    return u_prev + jnp.clip(u - u_prev, -du_max, du_max)


def rest_state(dtype=jnp.float64) -> State:
    z = jnp.zeros((), dtype)
    return State(z, z, z, z)


def dynamics(p: PlantParams, x, u, wd, wdd, rope_model: str = "linear") -> State:
    """ẋ = f(x) + g u + d(t): M5–M8. x: State (or [4]), u scalar, wd = ẇ, wdd = ẅ of the crane tip."""
    _, zd = payload_heave(p, x, 0.0, wd)
    psidd = (p.winch_gain * u - x[3]) / p.winch_time_constant  # M5
    force = rope_force(p, x, rope_model) + drag(p, zd)  # M6, M7
    dldd = -force / p.equivalent_mass - p.winch_radius * psidd - wdd  # M8
    return State(x[1], dldd, x[3], psidd)


def dynamics_vec(p: PlantParams, x, u, wd=0.0, wdd=0.0, rope_model: str = "linear"):
    """:func:`dynamics` on and to [4] arrays (for Lie derivatives and SciPy references)."""
    return jnp.stack(dynamics(p, x, u, wd, wdd, rope_model))


def drift(p: PlantParams, x, wd=0.0, wdd=0.0, rope_model: str = "linear"):
    """f(x) + d(t) of the control-affine form (the dynamics with u = 0), [4]."""
    return dynamics_vec(p, x, 0.0, wd, wdd, rope_model)


def input_vector(p: PlantParams):
    """g = [0, −r_w K_w/T_w, 0, K_w/T_w]ᵀ of the control-affine form."""
    k = p.winch_gain / p.winch_time_constant
    zero = jnp.zeros_like(k)
    return jnp.stack([zero, -p.winch_radius * k, zero, k])


def _axpy(a, x, y):
    return State(*(xi + a * yi for xi, yi in zip(x, y, strict=True)))


def rk4_step(p: PlantParams, x: State, u, wave3, dt, rope_model: str = "linear") -> State:
    """One classical RK4 step over [t, t+dt] with u held (zero-order hold).

    wave3: ((ẇ, ẅ) at t, at t+dt/2, at t+dt) — crane-tip rate and acceleration.
    """
    (wd0, wdd0), (wd1, wdd1), (wd2, wdd2) = wave3
    k1 = dynamics(p, x, u, wd0, wdd0, rope_model)
    k2 = dynamics(p, _axpy(0.5 * dt, x, k1), u, wd1, wdd1, rope_model)
    k3 = dynamics(p, _axpy(0.5 * dt, x, k2), u, wd1, wdd1, rope_model)
    k4 = dynamics(p, _axpy(dt, x, k3), u, wd2, wdd2, rope_model)
    return State(
        *(
            xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
            for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
        )
    )


def validate(values: dict[str, float], dt: float | None = None) -> None:
    """Raise ValueError naming the key for physically impossible parameter values."""
    positive = (
        "youngs_modulus",
        "rope_area",
        "rope_length0",
        "equivalent_mass",
        "winch_time_constant",
        "winch_radius",
    )
    nonneg = ("rope_damping", "water_density", "drag_coefficient", "payload_area")
    for k, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"plant.{k} = {v}: must be a finite number")
    for k in positive:
        if values[k] <= 0:
            raise ValueError(f"plant.{k} = {values[k]}: must be > 0")
    for k in nonneg:
        if values[k] < 0:
            raise ValueError(f"plant.{k} = {values[k]}: must be >= 0")
    if values["winch_gain"] == 0:
        raise ValueError("plant.winch_gain = 0: the winch would not respond to u")
    if dt is not None:
        tw = values["winch_time_constant"]
        if dt > tw / 5:
            raise ValueError(
                f"sim.dt = {dt}: too large for plant.winch_time_constant = {tw} s "
                f"(RK4 needs dt <= T_w/5 = {tw / 5:.4g} s)"
            )
        c = values["youngs_modulus"] * values["rope_area"] / values["rope_length0"]
        wn = math.sqrt(c / values["equivalent_mass"])
        if dt * wn > 0.5:
            raise ValueError(
                f"sim.dt = {dt}: too large for the rope-payload mode (omega_n = {wn:.3g} rad/s; "
                f"need dt <= {0.5 / wn:.3g} s)"
            )
