"""The black-box baselines of ``ahc tune`` (``[tune] baseline``): CMA-ES on per-generation
training ensembles (the gradient run's fresh keys) and Nelder-Mead on one fixed ensemble, both
on the gradient run's objective, held-out set and budget of rollouts, checkpointed as they go
(a killed run resumes), and the comparison of their held-out curves with the gradient's, both
ways (:func:`compare`, result.json's ``baseline``)."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax import outputs as io
from ahc_jax.progress import Progress

from . import cmaes, neldermead

#: result.json's baseline "method" in words
METHOD_LABELS = {"cma-es": "CMA-ES", "nelder-mead": "Nelder-Mead"}


def run(
    c,
    obj,
    theta0,
    fail_loss,
    grad_rollouts,
    grad_heldout,
    grad_final,
    heldout_losses,
    out,
    say,
    progress,
    about_final=None,
):
    """The black-box baseline (``c.baseline``) on the same objective, held-out set and budget
    of rollouts, and the comparison both ways; ``grad_final`` is the held-out loss of the
    parameters the gradient run hands over. ``about_final``: (θ, its held-out loss) -> more
    entries for the baseline's final θ (its held-out figures by sea state, its margins)."""
    method = run_cma if c.baseline == "cma" else run_nelder_mead
    path = out / "baseline_checkpoint.npz"
    budget = c.baseline_budget * grad_rollouts
    h0 = grad_heldout[0][2]  # the start's held-out loss (the gradient run's first evaluation)
    curve, wall, theta, info = method(
        c, obj, theta0, fail_loss, budget, h0, heldout_losses, path, say, progress
    )
    res = compare(obj, theta0.dtype, curve, wall, theta, info, grad_heldout, grad_final)
    if about_final is not None:
        res.update(about_final(jnp.asarray(theta, theta0.dtype), res["heldout_final_loss"]))
    return res


def _load(path: Path, keys) -> tuple[dict, list, float] | None:
    """(method state, held-out curve, wall s so far) from a baseline's checkpoint, or None
    when there is none; the checkpoint is written once per generation / iteration (the
    state's ``keys`` with ``curve`` and ``wall``)."""
    if not path.exists():
        return None
    ck = dict(np.load(path, allow_pickle=False))
    return {k: ck[k] for k in keys}, [list(r) for r in ck["curve"]], float(ck["wall"])


def run_cma(c, obj, theta0, fail_loss, budget, h0, heldout_losses, path, say, progress):
    """CMA-ES with per-generation training ensembles (the gradient's fresh keys): (held-out
    curve [generation, rollouts, loss], wall s, final mean, result.json's method keys)."""
    n = int(theta0.size)
    lam = cmaes.popsize(n)
    gens = max(1, int(budget / (lam * c.n_members)))
    eval_every = max(1, gens // 40)  # a fine curve: the rollouts to reach a loss are read off it
    pobj = obj.batched(lam)  # the engine sizes its blocks for the population's vmap
    pop = jax.jit(jax.vmap(lambda th, k, fl: pobj(th, k, fl)[0], in_axes=(0, None, None)))
    train_key = jax.random.key(c.seed)
    resumed = _load(path, ("mean", "sigma", "C", "pc", "ps", "gen"))
    if resumed:
        es, curve, wall0 = resumed
        say(f"[tune] baseline: resuming CMA-ES at generation {int(es['gen'])}")
    else:
        es = cmaes.init(np.asarray(theta0), c.baseline_sigma)
        curve, wall0 = [[0, 0.0, h0]], 0.0
    say(f"[tune] baseline CMA-ES: {gens} generations x {lam} candidates x {c.n_members} members")
    bar = Progress(gens, "cma", int(es["gen"])) if progress else None
    t0 = time.perf_counter()
    dtype = theta0.dtype
    while int(es["gen"]) < gens:
        g = int(es["gen"])
        xs = cmaes.ask(es, c.seed, lam)
        f = np.asarray(pop(jnp.asarray(xs, dtype), jax.random.fold_in(train_key, g), fail_loss))
        es = cmaes.tell(es, xs, f)
        g += 1
        if g % eval_every == 0 or g == gens:
            h = float(jnp.mean(heldout_losses(jnp.asarray(es["mean"], dtype), fail_loss)))
            curve.append([g, g * lam * c.n_members, h])
        if bar:
            bar.update(g, f"best {np.min(f):.5g} held-out {curve[-1][2]:.5g}")
        io.write_npz(
            path, **es, curve=np.asarray(curve), wall=np.asarray(wall0 + time.perf_counter() - t0)
        )
    info = {
        "method": "cma-es",
        "popsize": lam,
        "generations": gens,
        "rollouts": gens * lam * c.n_members,
        "training_ensemble": "fresh each generation",
    }
    return curve, wall0 + time.perf_counter() - t0, es["mean"], info


def run_nelder_mead(c, obj, theta0, fail_loss, budget, h0, heldout_losses, path, say, progress):
    """Nelder-Mead (:mod:`optimize.neldermead`) on one fixed training ensemble (the seed's
    first, as BFGS's), its first simplex θ0 + baseline_sigma·e_i, until its evaluations reach
    the budget: (held-out curve [evaluations, rollouts, loss] of the best vertex, wall s, best
    vertex, result.json's method keys)."""
    n = int(theta0.size)
    max_evals = max(n + 2, int(budget / c.n_members))
    eval_every = max(1, max_evals // 40)
    dtype = theta0.dtype
    key = jax.random.fold_in(jax.random.key(c.seed), 0)
    f = obj.jit(obj)  # the tuner's forward pass, (loss, aux)

    def evaluate(x):
        return float(f(jnp.asarray(x, dtype), key, fail_loss)[0])

    t0 = time.perf_counter()
    resumed = _load(path, ("sim", "fsim", "evals"))
    if resumed:
        st, curve, wall0 = resumed
        say(f"[tune] baseline: resuming Nelder-Mead at evaluation {int(st['evals'])}")
    else:
        st = neldermead.init(evaluate, np.asarray(theta0), c.baseline_sigma)
        curve, wall0 = [[0, 0.0, h0]], 0.0
    say(f"[tune] baseline Nelder-Mead: {max_evals} evaluations x {c.n_members} members")
    bar = Progress(max_evals, "nelder-mead", int(st["evals"])) if progress else None
    last_eval = int(curve[-1][0])
    while int(st["evals"]) < max_evals:
        st = neldermead.iterate(evaluate, st)
        e = int(st["evals"])
        if e // eval_every > last_eval // eval_every or e >= max_evals:
            h = float(jnp.mean(heldout_losses(jnp.asarray(st["sim"][0], dtype), fail_loss)))
            curve.append([e, e * c.n_members, h])
            last_eval = e
        if bar:
            bar.update(min(e, max_evals), f"best {st['fsim'][0]:.5g} held-out {curve[-1][2]:.5g}")
        io.write_npz(
            path, **st, curve=np.asarray(curve), wall=np.asarray(wall0 + time.perf_counter() - t0)
        )
    evals = int(st["evals"])
    info = {
        "method": "nelder-mead",
        "evaluations": evals,
        "rollouts": evals * c.n_members,
        "training_ensemble": "fixed",
    }
    return curve, wall0 + time.perf_counter() - t0, st["sim"][0], info


def compare(obj, dtype, curve, wall, theta, info, grad_heldout, grad_final) -> dict:
    """result.json's ``baseline``: its held-out curve against the gradient's, both ways."""
    bl_final = curve[-1][2]

    def first(curve_rows, target, col=1):
        for r in curve_rows:
            if r[2] <= target:
                return r[col]
        return None

    bl_to_grad = first(curve, grad_final)
    grad_to_bl = first(grad_heldout, bl_final)
    grad_to_grad = first(grad_heldout, grad_final)
    if bl_to_grad is not None and grad_to_grad:
        speedup, bound = bl_to_grad / grad_to_grad, "="
    else:
        speedup, bound = info["rollouts"] / grad_to_grad if grad_to_grad else None, ">="
    # the other way round (issue 4's target): the rollouts the gradient needs to reach the best
    # held-out loss the baseline found (CMA-ES's mean's held-out loss is not monotone), against
    # the rollouts the baseline took to find it; both read off the held-out curves, so each is
    # an upper bound by up to one evaluation interval
    bl_best = min(r[2] for r in curve)
    bl_to_best = first(curve, bl_best)
    grad_to_best = first(grad_heldout, bl_best)
    # (None when the gradient never got there, or when the start was already as good)
    at_best = bl_to_best / grad_to_best if grad_to_best else None
    return {
        **info,
        "wall_s": wall,
        "heldout_final_loss": bl_final,
        "params": obj.param_map.describe(
            obj.param_map.to_params(jnp.asarray(theta, dtype), obj.built.ctrl_params)
        ),
        "rollouts_to_reach_gradient_final": bl_to_grad,
        "gradient_rollouts_to_reach_its_final": grad_to_grad,
        "gradient_rollouts_to_reach_baseline_final": grad_to_bl,
        "rollout_ratio_baseline_over_gradient": speedup,
        "rollout_ratio_is": bound,
        "heldout_best_loss": bl_best,
        "rollouts_to_reach_best": bl_to_best,
        "gradient_rollouts_to_reach_baseline_best": grad_to_best,
        "rollout_ratio_at_baseline_best": at_best,
        "curve": curve,
    }
