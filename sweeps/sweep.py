"""`ahc sweep CONFIG [--out DIR]`: Monte Carlo over Hs × Tp (× γ) × delay × controller ×
plant-parameter sets, with the operability criterion of ``[sweep] criterion``.

CONFIG is a scenario (SPEC §9) plus::

    [sweep]
    hs = [1.0, 2.0, 3.0]          # m
    tp = [6.0, 9.0, 12.0]         # s
    gamma = ["dnv"]               # optional; default: [wave] gamma
    delay = [0.1, 1.0]            # s, [sensors] delay: every channel no delay_<group> names
    controllers = ["feedforward", { type = "smc+ngpc", output = "payload", predict = "harmonic" }]
    plant_sets = [{ name = "nominal" }, { name = "heavy", equivalent_mass = 1.2e5 }]  # optional
    plant_spread = { winch_gain = 0.1 }  # optional: each member's true plant drawn about the set
    n_members = 64                # per cell (member i: the same sea phases in every cell)
    seed = 0
    chunk = 256                   # members per vmapped call (memory is flat in n_members)
    criterion = { metric = "max_abs_payload_heave", limit = 0.2, probability = 0.95 }
    reference = true              # the uncontrolled plant on each sea state (default true)
    scatter = "site.csv"          # optional: the site's scatter diagram (hs, tp or tz, probability)
    scatter_match = "corners"     # a state between the nodes: the nodes around it ("exact": off)

A controller given by name alone uses the [controller] table when the type matches, else that
controller's defaults. With ``plant_spread`` every member runs on its own true plant: each named
parameter of the cell's plant set times 1 + s·u, u uniform in [-1, 1] from the member's key
(the same member, the same plant in every cell and in the reference run), while the
controller's model stays the plant set ([model] where the scenario has one); the cells' files
hold each member's drawn values (``plant_<name>``), and ``--member`` runs that member's plant.
Writes ``DIR/cells.csv``, ``DIR/cells/cell_NNNN.npz`` (every member's
metrics; a finished cell is never recomputed, so a killed sweep resumes where it stopped),
``DIR/operability_<controller>.png`` and ``DIR/meta.json``. With ``scatter`` also
``DIR/operability.csv``: the share of the time each controller can operate at the site, its
cells' verdicts weighted by the diagram (:mod:`sweeps.scatter`). Neither the diagram nor the
criterion enters the cells' digest: a finished sweep judged by another criterion, or given a
diagram, reuses every cell.

With ``reference = true`` the uncontrolled plant (no control, no delay) also runs on each sea
state and plant set, on the same members (``DIR/cells/reference_NNNN.npz``, kept on resume as
the cells are), and each cell gets ``dl_amp_p95``, the 95th percentile over its members of the
rms rope extension against the uncontrolled plant's on the same member, and ``amplified_frac``,
the fraction of members above :data:`ahc_jax.oscillation.NOTE_AMPLIFICATION` (2) times it or
failed. A loop that is unstable with its delay but held bounded (tanh switching, the winch
limit), or a command that rings the rope mode, shows there while the payload's figures may
not; the closing lines name such controllers, as ``ahc simulate``'s note does for one run.

With the window from ``[sim] t_eval_start`` > 0 the rollouts also count the start-up's slack
rope (``startup_slack_fraction``), and each cell gets ``startup_slack_prob``, the share of
members (failed ones counted) whose rope went slack before the window: the start-up from rest,
which no other column sees. A closing line names the controllers where it is above 0.
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ahc_jax import delay as dl
from ahc_jax import oscillation as osc
from ahc_jax import outputs as io
from ahc_jax import rollout as ro
from ahc_jax import scenario as scn
from ahc_jax import simulate_cmd as sim
from ahc_jax import waves as wv
from ahc_jax.controllers import REGISTRY
from ahc_jax.controllers.base import ROPE_OUTPUT_DRIFT
from ahc_jax.metrics import STARTUP_SLACK
from ahc_jax.progress import Progress

from . import scatter
from .engine import (
    KEEP,
    STARTUP_KEEP,
    Runner,
    make_runner,
    member_inputs,
    member_keys,
    member_plant,
    run_members,
)

SWEEP_KEYS = {
    "hs",
    "tp",
    "gamma",
    "delay",
    "controllers",
    "plant_sets",
    "plant_spread",
    "n_members",
    "seed",
    "chunk",
    "criterion",
    "reference",
    "scatter",
    "scatter_match",
}
COLUMNS = [
    "hs",
    "tp",
    "delay_s",
    "controller",
    "n_members",
    "eff_mean",
    "eff_p05",
    "max_dl_p95",
    "max_z_p95",
    "slack_prob",
    "pass",
    "gamma",
    "plant_set",
    "p_criterion",
    "failed_frac",
    "dl_amp_p95",
    "amplified_frac",
    "dl_amp_worst_member",
    "wall_s",
    "startup_slack_prob",
    "steepness",
    "breaking",
]
HIGHER_IS_BETTER = {"compensation_efficiency", "min_tension"}


def _list(sw, key, default, positive=True):
    v = sw.get(key, default)
    if not isinstance(v, list) or not v:
        raise scn.ScenarioError(f"[sweep] {key} = {io.toml_value(v)}: must be a non-empty list")
    if key == "gamma":
        got = [scn._gamma("sweep", g) for g in v]
    else:
        got = [scn._num("sweep", key, x, positive=positive, nonneg=not positive) for x in v]
    # a value given twice would run its cells twice and draw them over each other
    twice = sorted({io.toml_value(x) for x in got if got.count(x) > 1})
    if twice:
        raise scn.ScenarioError(
            f"[sweep] {key} = {io.toml_value(v)}: {', '.join(twice)} repeats; give each value once"
        )
    return got


def parse(sc: scn.Scenario) -> dict:
    """The [sweep] section validated: grid lists, controllers, plant sets, criterion."""
    sw = sc.section("sweep")
    if not sw:
        raise scn.ScenarioError("[sweep]: missing (a sweep needs hs, tp, ... lists)")
    scn._check_keys("sweep", sw, SWEEP_KEYS)
    wave = sc.section("wave")
    if wave.get("type") not in ("jonswap", "pm"):
        raise scn.ScenarioError(
            f"[wave] type = {wave.get('type')!r}: a sweep needs an irregular sea ('jonswap' or 'pm')"
        )
    cfg = {
        "hs": _list(sw, "hs", [wave.get("hs", 3.0)]),
        "tp": _list(sw, "tp", [wave.get("tp", 9.0)]),
        "gamma": _list(sw, "gamma", [wave.get("gamma", "dnv")]),
        "delay": _list(sw, "delay", [sc.section("sensors").get("delay", 0.0)], positive=False),
    }
    ref = sw.get("reference", True)
    if not isinstance(ref, bool):
        raise scn.ScenarioError(f"[sweep] reference = {io.toml_value(ref)}: must be true or false")
    cfg["reference"] = ref
    for k in ("n_members", "seed", "chunk"):
        v = sw.get(k, {"n_members": 64, "seed": 0, "chunk": 256}[k])
        cfg[k] = scn._int("sweep", k, v, 0 if k == "seed" else 1)
    ctrl_section = sc.section("controller")
    ctrls = []
    for key in ("controllers", "plant_sets"):
        if key in sw and not (isinstance(sw[key], list) and sw[key]):
            # an empty list would sweep no cells, and a string would be read letter by letter
            raise scn.ScenarioError(
                f"[sweep] {key} = {io.toml_value(sw[key])}: must be a non-empty list (omit it for the "
                + ("scenario's [controller])" if key == "controllers" else "nominal plant)")
            )
    for i, c in enumerate(sw.get("controllers", [ctrl_section.get("type", "none")])):
        given = c
        if isinstance(c, str):
            c = dict(ctrl_section) if ctrl_section.get("type") == c else {"type": c}
        elif isinstance(c, dict):
            c = scn.expand_tuned(c, "[sweep] controllers:", sc.base_dir)
            # a table's own module (else the scenario's [controller] one) registers its type
            scn.import_module(sc, c, f"[sweep] controllers[{i}]")
        if not isinstance(c, dict) or c.get("type") not in REGISTRY:
            raise scn.ScenarioError(
                f"[sweep] controllers: {given!r}: use controller names ({', '.join(sorted(REGISTRY))}) "
                "or tables with a type"
            )
        c = dict(c)
        label = str(
            c.pop(
                "name",
                c["type"] + ("-" + c["predict"] if c.get("predict", "none") != "none" else ""),
            )
        )
        ctrls.append((label, c))
    labels = [lab for lab, _ in ctrls]
    if len(set(labels)) != len(labels):
        raise scn.ScenarioError(
            f"[sweep] controllers: labels {labels} repeat; give each table its own name"
        )
    cfg["controllers"] = ctrls
    sets = []
    for i, ps in enumerate(sw.get("plant_sets", [{"name": "nominal"}])):
        if not isinstance(ps, dict):
            raise scn.ScenarioError(
                f"[sweep] plant_sets[{i}] = {io.toml_value(ps)}: must be a table"
            )
        ps = dict(ps)
        name = str(ps.pop("name", f"set{i}"))
        try:  # its keys and values, named as the [sweep] entry they came from
            scn.plant_values(sc.with_overrides(plant=ps))
        except scn.ScenarioError as e:
            where = f"[sweep] plant_sets[{i}] (name = {name!r})"
            raise scn.ScenarioError(f"{where}: {str(e).removeprefix('[plant] ')}") from None
        sets.append((name, ps))
    names = [n for n, _ in sets]
    if len(set(names)) != len(names):
        raise scn.ScenarioError(f"[sweep] plant_sets: names {names} repeat; give each its own")
    cfg["plant_sets"] = sets
    cfg["plant_spread"] = scn.plant_spread(sw.get("plant_spread", {}), "[sweep] plant_spread")
    crit = sw.get(
        "criterion", {"metric": "max_abs_payload_heave", "limit": 0.2, "probability": 0.95}
    )
    if not isinstance(crit, dict) or set(crit) - {"metric", "limit", "probability", "op"}:
        raise scn.ScenarioError(
            f"[sweep] criterion = {crit!r}: a table {{metric, limit, probability[, op]}}"
        )
    if crit.get("metric") not in KEEP:
        raise scn.ScenarioError(
            f"[sweep] criterion.metric = {crit.get('metric')!r}: use one of {', '.join(KEEP)}"
        )
    op = crit.get("op", ">=" if crit["metric"] in HIGHER_IS_BETTER else "<=")
    if op not in ("<=", ">="):
        raise scn.ScenarioError(f"[sweep] criterion.op = {op!r}: use '<=' or '>='")
    prob = scn._num("sweep", "criterion.probability", crit.get("probability", 0.95))
    if not 0 < prob <= 1:
        raise scn.ScenarioError(f"[sweep] criterion.probability = {prob}: must be in (0, 1]")
    cfg["criterion"] = {
        "metric": crit["metric"],
        "limit": scn._num("sweep", "criterion.limit", crit.get("limit")),
        "probability": prob,
        "op": op,
    }
    cfg["scatter"] = None
    if "scatter_match" in sw and "scatter" not in sw:
        raise scn.ScenarioError("[sweep] scatter_match: only with [sweep] scatter")
    if "scatter" in sw:
        cfg["scatter"] = scatter.load(
            sw["scatter"], sc.base_dir, sw.get("scatter_match", "corners")
        )
        scatter.check_grid(cfg["scatter"], cfg["hs"], cfg["tp"], cfg["gamma"])
    # every cell must be a valid scenario: check them all before anything runs
    for cell in cells(cfg):
        try:
            cell_scenario(sc, cfg, cell)
        except scn.ScenarioError as e:  # named by its cell: a grid value may be the cause
            raise scn.ScenarioError(f"[sweep] the cell {_cell_name(cfg, cell)}: {e}") from None
    return cfg


def _cell_name(cfg, cell) -> str:
    """A cell as its grid values, e.g. ``Hs 2 Tp 8 delay 1 s, smc+ngpc``."""
    label = cfg["controllers"][cell["controller"]][0]
    plants = cfg["plant_sets"]
    on = f" on {plants[cell['plant_set']][0]}" if len(plants) > 1 else ""
    gamma = f" gamma {cell['gamma']}" if len(cfg["gamma"]) > 1 else ""
    sea = f"Hs {cell['hs']:g} Tp {cell['tp']:g}{gamma}"
    return f"{sea} delay {cell['delay_s']:g} s, {label}{on}"


def cells(cfg) -> list[dict]:
    out = []
    for ps, ctrl, d, g, hs, tp in itertools.product(
        range(len(cfg["plant_sets"])),
        range(len(cfg["controllers"])),
        cfg["delay"],
        cfg["gamma"],
        cfg["hs"],
        cfg["tp"],
    ):
        out.append(
            {"hs": hs, "tp": tp, "gamma": g, "delay_s": d, "controller": ctrl, "plant_set": ps}
        )
    return out


def cell_scenario(sc, cfg, cell, controller: dict | None = None) -> scn.Scenario:
    """The cell as a scenario, validated; ``controller``: that table instead of the cell's."""
    raw = {k: dict(v) for k, v in sc.raw.items() if isinstance(v, dict) and k != "sweep"}
    raw["wave"].update(hs=cell["hs"], tp=cell["tp"], gamma=cell["gamma"])
    raw.setdefault("sensors", {})["delay"] = cell["delay_s"]
    # the scenario's [controller] module stays: the laws of the user's own come from it
    table = controller or cfg["controllers"][cell["controller"]][1]
    raw["controller"] = scn.kept_module(sc.raw.get("controller", {})) | dict(table)
    raw.setdefault("plant", {}).update(cfg["plant_sets"][cell["plant_set"]][1])
    out = scn.Scenario(sc.name, raw, sc.base_dir)
    scn.validate(out)
    return out


def _runner_key(cell_sc: scn.Scenario, controller=None) -> tuple:
    """What a compiled runner depends on: the built controller (its static settings, e.g. a
    predictor table designed for the cell's sea state) and the scenario's static sections; the
    sea state and plant values are arguments."""
    r = cell_sc.raw
    p = r.get("plant", {})
    w = {k: v for k, v in r.get("wave", {}).items() if k not in ("hs", "tp", "gamma", "seed")}
    static = {k: p.get(k) for k in ("rope_model", "max_winch_speed")}
    if controller is None:
        controller = scn.make_controller(cell_sc)[0]
    sections = json.dumps([r.get("sensors"), r.get("sim"), static, w], sort_keys=True, default=str)
    return controller, sections


def summarise(m: dict[str, np.ndarray], crit: dict, reference=None) -> dict:
    """A cell's row from its members' metrics; ``reference``: the uncontrolled plant's rms
    rope extension on the same members (None: no reference run, the amplification is NaN)."""
    ok = m["status"] == 0
    n = ok.size
    eff = np.where(ok, m["compensation_efficiency"], -np.inf)
    mdl = np.where(ok, m["max_abs_rope_extension"], np.inf)
    mz = np.where(ok, m["max_abs_payload_heave"], np.inf)
    v = m[crit["metric"]]
    meets = ok & ((v <= crit["limit"]) if crit["op"] == "<=" else (v >= crit["limit"]))
    p = float(np.mean(meets))
    return {
        "n_members": int(n),
        "eff_mean": float(np.mean(m["compensation_efficiency"][ok])) if ok.any() else float("nan"),
        "eff_p05": float(np.percentile(eff, 5, method="lower")),
        "max_dl_p95": float(np.percentile(mdl, 95, method="higher")),
        "max_z_p95": float(np.percentile(mz, 95, method="higher")),
        "slack_prob": float(np.mean(~ok | (m["slack_fraction"] > 0))),
        "p_criterion": p,
        "pass": bool(p >= crit["probability"]),
        "failed_frac": float(np.mean(~ok)),
        **amplification(m, ok, reference),
        # before the window (NaN when it starts at t = 0: the window is the whole run)
        "startup_slack_prob": (
            float(np.mean(~ok | (m[STARTUP_SLACK] > 0))) if STARTUP_SLACK in m else float("nan")
        ),
    }


def amplification(m, ok, reference) -> dict:
    """``dl_amp_p95`` and ``amplified_frac`` (see the module's text): a failed member counts
    as amplified (its metrics are over the steps before the failure)."""
    if reference is None:
        return {
            "dl_amp_p95": float("nan"),
            "amplified_frac": float("nan"),
            "dl_amp_worst_member": -1,
        }
    ref = np.asarray(reference, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        amp = np.where(ok, m["rms_rope_extension"] / ref, np.inf)
    amp = np.where(np.isnan(amp), np.inf, amp)
    return {
        "dl_amp_p95": float(np.percentile(amp, 95, method="higher")),
        "amplified_frac": float(np.mean(amp > osc.NOTE_AMPLIFICATION)),
        # the member to look at (`ahc sweep CONFIG --member CELL,MEMBER`)
        "dl_amp_worst_member": int(np.argmax(amp)),
    }


def reference_scenario(sc, cfg, cell) -> scn.Scenario:
    """The cell's sea state and plant set with no control and no delay: the uncontrolled plant
    the cell's rope extension is compared with (one run per sea state and plant set)."""
    return cell_scenario(sc, cfg, dict(cell, delay_s=0.0), controller={"type": "none"})


#: [sweep] keys read only from the cells' kept metrics (every KEEP metric of every member):
#: the criterion judges them, the scatter diagram weighs the verdicts
VERDICT_KEYS = ("criterion", "scatter", "scatter_match")


def cells_digest(sc: scn.Scenario) -> str:
    """:func:`ahc_jax.scenario.digest` of the config less :data:`VERDICT_KEYS`, which change
    no cell's runs: a sweep judged by another criterion, or weighed by a scatter diagram added
    afterwards, keeps every finished cell and recomputes only the verdicts."""
    sweep = {k: v for k, v in sc.section("sweep").items() if k not in VERDICT_KEYS}
    return scn.digest(scn.Scenario(sc.name, {**sc.raw, "sweep": sweep}, sc.base_dir))


def run(sc: scn.Scenario, out: Path, progress=True, cfg: dict | None = None) -> list[dict]:
    """Every cell of the sweep (``cfg``: :func:`parse`'s, else parsed here), kept or run;
    returns cells.csv's rows."""
    out = Path(out)
    cfg = parse(sc) if cfg is None else cfg
    digest = cells_digest(sc)
    # the digest of the whole config, which the cells of earlier versions carry: theirs too
    # are this config's (with its criterion and diagram)
    ours = {digest, scn.digest(sc)}
    meta_path = out / "meta.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("config_digest") not in ours:
            raise scn.ScenarioError(
                f"--out {out}: holds cells of a different sweep config; choose another --out"
            )
    meta = io.meta(
        sc.raw,
        scenario=sc.name,
        config_digest=digest,
        seed=cfg["seed"],
        **({"scatter": cfg["scatter"]._asdict()} if cfg["scatter"] else {}),
        devices=[str(d) for d in jax.devices()],
    )
    io.write_json(meta_path, meta)
    keys = member_keys(cfg["seed"], cfg["n_members"])
    runners: dict[tuple, Runner] = {}
    all_cells = cells(cfg)
    rows = []
    say = print if progress else (lambda *a, **k: None)
    t0 = time.perf_counter()
    # the uncontrolled plant's rms Δl per member, by sea state and plant set (in the order
    # first met, which numbers their files)
    refs: dict[str, np.ndarray] = {}

    def members(csc, path, desc, name):
        """(every member's metrics, wall s, kept) of the scenario: from its file when that holds
        the same run of this config (kept), else run (the member axis over the devices) and
        written."""
        startup = scn.has_startup(csc)
        need = (*KEEP, "status", *(STARTUP_KEEP if startup else ()))
        if path.exists():
            z = np.load(path)
            # (a file of an older version without the start-up's metrics is run again)
            if str(z["cell"]) == desc and str(z["digest"]) in ours and set(need) <= set(z.files):
                say(f"[sweep] {name} kept from {path}")
                return {k: z[k] for k in need}, float(z["wall_s"]), True
        b = scn.build(csc, record=False)
        rk = _runner_key(csc, b.controller)  # the sim section (so startup) is part of it
        if rk not in runners:
            runners[rk] = make_runner(csc, spread=cfg["plant_spread"], startup=startup)
        sea = scn.sea_state(csc)
        tc = time.perf_counter()
        bar = Progress(cfg["n_members"], f"sweep {name}") if progress else None
        m = run_members(
            runners[rk],
            b.plant,
            b.ctrl_params,
            sea,
            keys,
            cfg["chunk"],
            bar.update if bar else None,
        )
        wall = time.perf_counter() - tc
        io.write_npz(
            path,
            **m,
            cell=np.asarray(desc),
            digest=np.asarray(digest),
            wall_s=np.asarray(wall),
            meta=np.asarray(json.dumps(io.to_jsonable(meta))),
        )
        return m, wall, False

    for i, cell in enumerate(all_cells):
        ref = None
        if cfg["reference"]:
            sea_desc = json.dumps(
                {k: cell[k] for k in ("hs", "tp", "gamma", "plant_set")}, sort_keys=True
            )
            if sea_desc not in refs:
                j = len(refs)
                r, _, _ = members(
                    reference_scenario(sc, cfg, cell),
                    out / "cells" / f"reference_{j:04d}.npz",
                    sea_desc,
                    f"reference {j + 1} (uncontrolled)",
                )
                refs[sea_desc] = r["rms_rope_extension"]
            ref = refs[sea_desc]
        label = cfg["controllers"][cell["controller"]][0]
        m, wall, kept = members(
            cell_scenario(sc, cfg, cell),
            out / "cells" / f"cell_{i:04d}.npz",
            json.dumps(cell, sort_keys=True),
            f"cell {i + 1}/{len(all_cells)}",
        )
        row = _row(cell, cfg, label, m, wall, ref)
        rows.append(row)
        if kept:
            continue
        say(
            f"[sweep] cell {i + 1}/{len(all_cells)} Hs {cell['hs']} Tp {cell['tp']} delay "
            f"{cell['delay_s']} {label}: eta mean {row['eff_mean']:.3f}, P(criterion) "
            f"{row['p_criterion']:.2f} -> {'pass' if row['pass'] else 'fail'}"
            f"  [{time.perf_counter() - t0:.0f} s]"
        )
        write_csv(out, rows)
    write_csv(out, rows)
    if cfg["scatter"]:
        scatter.write_csv(out, scatter.operability(cfg["scatter"], rows))
    plot_operability(out, cfg, rows)
    io.write_json(meta_path, {**meta, "wall_s": time.perf_counter() - t0, "n_cells": len(rows)})
    return rows


def _row(cell, cfg, label, m, wall, reference=None) -> dict:
    return {
        "hs": cell["hs"],
        "tp": cell["tp"],
        "delay_s": cell["delay_s"],
        "controller": label,
        "gamma": cell["gamma"],
        "plant_set": cfg["plant_sets"][cell["plant_set"]][0],
        **summarise(m, cfg["criterion"], reference),
        "wall_s": wall,
        "steepness": wv.steepness(cell["hs"], cell["tp"]),
        "breaking": wv.breaking(cell["hs"], cell["tp"]),
    }


def write_csv(out: Path, rows) -> None:
    io.write_csv(out / "cells.csv", COLUMNS, rows)


def plot_operability(out: Path, cfg, rows) -> None:
    """One chart per controller (and plant set): Hs down, Tp across, colour P(criterion),
    one panel per delay (and γ); the cells that pass are marked, and those whose sea is
    steeper than DNV-RP-C205's limit (a sea that breaks) hatched. With ``[sweep] scatter`` the
    site's sea states within the grid are drawn over it as rings of area ∝ probability (a Tz
    diagram at the Tp of the panel's γ), placed between the cells by linear interpolation of
    the grid's nodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    crit = cfg["criterion"]
    hs, tp = sorted(cfg["hs"]), sorted(cfg["tp"])
    panels = [(d, g) for d in cfg["delay"] for g in cfg["gamma"]]
    for label, _ in cfg["controllers"]:
        for ps, _ in cfg["plant_sets"]:
            fig, axs = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
            for ax, (d, g) in zip(axs[0], panels, strict=True):
                grid = np.full((len(hs), len(tp)), np.nan)
                for r in rows:
                    if (r["controller"], r["plant_set"], r["delay_s"], r["gamma"]) == (
                        label,
                        ps,
                        d,
                        g,
                    ):
                        grid[hs.index(r["hs"]), tp.index(r["tp"])] = r["p_criterion"]
                im = ax.imshow(grid, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
                for (a, c), v in np.ndenumerate(grid):
                    if np.isfinite(v):
                        ok = v >= crit["probability"]
                        breaks = wv.breaking(hs[a], tp[c])
                        ax.text(
                            c,
                            a,
                            f"{v:.2f}\n{'OK' if ok else 'no'}" + ("\nbreaks" if breaks else ""),
                            ha="center",
                            va="center",
                            fontsize=8,
                        )
                        if breaks:  # a sea steeper than DNV's limit: hatched
                            ax.add_patch(
                                Rectangle(
                                    (c - 0.5, a - 0.5), 1, 1, fill=False, hatch="//", color="0.35"
                                )
                            )
                if cfg["scatter"]:
                    _draw_states(ax, cfg["scatter"], hs, tp, g)
                ax.set_xticks(range(len(tp)), [f"{t:g}" for t in tp])
                ax.set_yticks(range(len(hs)), [f"{h:g}" for h in hs])
                ax.set(xlabel="Tp [s]", ylabel="Hs [m]", title=f"delay {d:g} s, gamma {g}")
            fig.colorbar(im, ax=axs[0].tolist(), label="P(criterion)")
            fig.suptitle(
                f"{label} ({ps}): P({crit['metric']} {crit['op']} {crit['limit']:g}) "
                f">= {crit['probability']:g} to operate"
            )
            name = f"operability_{label}" + ("" if len(cfg["plant_sets"]) == 1 else f"_{ps}")
            io.save_figure(fig, out / (name.replace("+", "plus") + ".png"))
            plt.close(fig)


def _draw_states(ax, diagram, hs, tp, gamma) -> int:
    """The diagram's sea states within the grid's span as rings on a chart whose cells sit at
    index coordinates; returns how many were drawn."""
    pts = [
        (np.interp(t, tp, range(len(tp))), np.interp(h, hs, range(len(hs))), w)
        for h, t, w in diagram.states(gamma)
        if hs[0] <= h <= hs[-1] and tp[0] <= t <= tp[-1]
    ]
    if pts:
        x, y, w = (np.asarray(v) for v in zip(*pts, strict=True))
        ax.scatter(x, y, s=600 * w / w.max(), facecolors="none", edgecolors="0.1", linewidths=1)
    return len(pts)


def show_member(sc: scn.Scenario, out: Path, which: str) -> dict:
    """One member of one cell (``which``: "CELL,MEMBER", cells.csv's row and the member, from
    0) run again with its trajectory recorded, beside the uncontrolled plant on the same
    member, written as ``ahc simulate`` writes a run (trajectory.npz, metrics.json with the
    loop metrics, plot.png) into ``out/member_CELL_MEMBER``; returns the metrics, with the
    notes ``ahc simulate`` would print under "notes" and the folder under "dir"."""
    cfg = parse(sc)
    all_cells = cells(cfg)
    try:
        ci, mi = (int(v) for v in which.split(","))
    except ValueError:
        raise scn.ScenarioError(f"--member {which!r}: give CELL,MEMBER (two integers)") from None
    if not (0 <= ci < len(all_cells) and 0 <= mi < cfg["n_members"]):
        raise scn.ScenarioError(
            f"--member {which!r}: this sweep has cells 0-{len(all_cells) - 1} and members "
            f"0-{cfg['n_members'] - 1}"
        )
    cell = all_cells[ci]
    key = jax.random.wrap_key_data(jnp.asarray(member_keys(cfg["seed"], cfg["n_members"])[mi]))

    spread = cfg["plant_spread"]

    def run_one(csc, held):
        # the member's sea, noise keys and plant, as the sweep's engine draws them
        sim.check_record_fits(csc, held=held)
        b = scn.build(csc, startup=scn.has_startup(csc))
        _, grid, amp = scn.synthesis(csc)
        wave, noise = member_inputs(key, scn.sea_state(csc), grid, amp)
        plant = member_plant(key, b.plant, spread)
        model = b.controller_model if spread else b.model  # (a plant per member needs one)
        res = ro.simulate(
            b.controller, b.spec, plant, b.ctrl_params, wave, b.sensors, b.window, noise, model
        )
        return b, res, {f"plant_{name}": float(getattr(plant, name)) for name, _ in spread}

    csc = cell_scenario(sc, cfg, cell)
    b, res, drawn = run_one(csc, 0)
    reference = sim.trajectory_arrays(run_one(reference_scenario(sc, cfg, cell), 1)[1])
    label = cfg["controllers"][cell["controller"]][0]
    where = out / f"member_{ci:04d}_{mi:04d}"
    m = sim.write_run(
        where,
        csc,
        b,
        res,
        reference=reference,
        extra_metrics={"sweep_cell": ci, "sweep_member": mi, "sweep_seed": cfg["seed"], **drawn},
        title=f"{label}, Hs {cell['hs']:g} Tp {cell['tp']:g} delay {cell['delay_s']:g} s, "
        f"member {mi}",
    )
    return {**m, "dir": str(where)}


def rope_output_laws(sc: scn.Scenario, cfg: dict, labels) -> list[str]:
    """Those of the laws ``labels`` whose built controller regulates the rope extension
    (``output = 'rope'``, the model-based laws' default), built on each law's first cell."""
    first: dict[str, dict] = {}
    for cell in cells(cfg):
        first.setdefault(cfg["controllers"][cell["controller"]][0], cell)
    return [
        label
        for label in labels
        if getattr(scn.make_controller(cell_scenario(sc, cfg, first[label]))[0], "output", None)
        == "rope"
    ]


def main(args) -> int:
    sc = scn.load(args.config, args.set)
    if args.member is not None:
        m = show_member(sc, Path(args.out), args.member)
        print(f"[sweep] member {args.member}: status {m['status']}")
        keys = ("rms_rope_extension", "rope_extension_amplification", "compensation_efficiency")
        sim.print_run(m, keys, m["dir"])
        return 0
    cfg = parse(sc)
    fixed = fixed_channels_note(sc)
    if fixed:
        print(fixed)
    rows = run(sc, Path(args.out), cfg=cfg)
    n_pass = sum(r["pass"] for r in rows)
    print(
        f"[sweep] {len(rows)} cells, {n_pass} pass; wrote {args.out}/cells.csv, operability_*.png"
    )
    worse = sorted(
        {r["controller"] for r in rows if r["controller"] != "none" and r["eff_mean"] < 0}
    )
    if worse:
        rope = rope_output_laws(sc, cfg, worse)
        print(
            f"  note: mean compensation efficiency < 0 (the payload heaves more than the crane "
            f"tip) in some cells of {', '.join(worse)}"
            + (f"; {', '.join(rope)}: {ROPE_OUTPUT_DRIFT}" if rope else "")
        )
    for note in (
        amplified_note(rows),
        startup_note(rows, sim.startup_cause(sc)),
        breaking_sea_note(rows),
    ):
        if note:
            print(note)
    if cfg["scatter"]:
        for line in scatter.summary(cfg["scatter"], scatter.operability(cfg["scatter"], rows)):
            print(line)
    return 0


def fixed_channels_note(sc) -> str | None:
    """The line ``ahc sweep`` prints when ``[sweep] delay`` is swept while [sensors] gives a
    channel its own delay (``delay_<group>``): that key overrides the swept ``delay`` in every
    cell, as it overrides [sensors] delay in one run. None otherwise."""
    sens = sc.section("sensors")
    own = {g: sens[f"delay_{g}"] for g in dl.GROUPS if f"delay_{g}" in sens}
    if "delay" not in sc.section("sweep") or not own:
        return None
    return (
        "  note: [sweep] delay sets [sensors] delay in each cell; "
        + ", ".join(f"delay_{g} = {v:g} s" for g, v in own.items())
        + " (in [sensors]) keeps that channel at its own delay in every cell"
    )


def _worst_cells(rows, column: str, more=lambda i, r: "") -> str | None:
    """For each controller (but "none") whose cells have ``column`` above 0 somewhere, its
    cell with the largest value, as "name: share of the members at Hs … Tp … delay … s" and
    ``more(index, row)``, joined by "; "; None when there is none (NaN counts as none)."""
    hit: dict[str, tuple[int, dict]] = {}
    for i, r in enumerate(rows):
        v, c = r[column], r["controller"]
        if c != "none" and np.isfinite(v) and v > 0:
            if c not in hit or v > hit[c][1][column]:
                hit[c] = (i, r)
    if not hit:
        return None
    return "; ".join(
        f"{c}: {io.percent(r[column])} % of the members at Hs {r['hs']:g} Tp {r['tp']:g} delay "
        f"{r['delay_s']:g} s{more(i, r)}"
        for c, (i, r) in sorted(hit.items())
    )


def startup_note(rows, cause: str) -> str | None:
    """The closing line naming the controllers under which the rope went slack before the
    window in some member (the cells' figures start at t_eval_start and do not see it), with
    the cell where most did, and its ``cause`` (:func:`ahc_jax.simulate_cmd.startup_cause`);
    None when none did (or the window is the whole run)."""
    most = _worst_cells(rows, "startup_slack_prob")
    if most is None:
        return None
    return (
        f"  note: the rope went slack before [sim] t_eval_start, which the figures above do "
        f"not count, in some members ({most}; cells.csv: startup_slack_prob): {cause}; "
        "t_eval_start = 0 takes it into every figure"
    )


def breaking_sea_note(rows) -> str | None:
    """The closing line naming the grid's sea states steeper than DNV-RP-C205's limit
    (:func:`ahc_jax.waves.breaking`); None when there are none."""
    seas = sorted({(r["hs"], r["tp"]) for r in rows if r["breaking"]})
    if not seas:
        return None
    n = len({(r["hs"], r["tp"]) for r in rows})
    return (
        f"  note: {len(seas)} of the grid's {n} sea states {'is' if len(seas) == 1 else 'are'} "
        "steeper than DNV-RP-C205's limit (S_p = 2π Hs / g Tp² over 1/15 at Tp <= 8 s, "
        f"1/25 at Tp >= 15 s, linear between): "
        f"{', '.join(f'Hs {h:g} Tp {t:g}' for h, t in seas)}; such seas break, and the linear "
        "synthesis does not describe them, so their cells are not of a sea that occurs "
        "(cells.csv: steepness, breaking; hatched on the charts)"
    )


def amplified_note(rows) -> str | None:
    """The closing line naming the controllers under which some member's rope extension was
    more than NOTE_AMPLIFICATION times the uncontrolled plant's (or failed), with the worst
    cell of each; None when there are none (or no reference was run)."""
    worst = _worst_cells(
        rows,
        "amplified_frac",
        lambda i, r: f", the worst `--member {i},{r['dl_amp_worst_member']}`",
    )
    if worst is None:
        return None
    return (
        f"  note: rms rope extension over {osc.NOTE_AMPLIFICATION:g}x the uncontrolled "
        f"plant's on the same sea (or the run failed) in some members ({worst}): a loop "
        "oscillating with its delay or a command ringing the rope mode (cells.csv: "
        "amplified_frac, dl_amp_p95); `ahc sweep CONFIG --out DIR --member CELL,MEMBER` runs "
        "that member again with its trajectory and says which"
    )


__all__ = ["cells", "main", "parse", "run", "summarise"]
