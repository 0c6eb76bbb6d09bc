"""A site's wave scatter diagram (``[sweep] scatter``) and the share of the time a controller
can operate there: the cells' pass/fail weighted by how often each sea state occurs.

The diagram is a CSV with the columns ``hs`` [m], ``tp`` [s] and ``probability`` (any
non-negative weights: counts, percentages or fractions; they are normalised). A row whose
(Hs, Tp) is a node of the sweep's grid takes that cell's verdict; a row off the grid is not
known to be operable and counts as not operable, so the figure is a lower bound, and
``on_grid`` says how much of the diagram the grid covers. ``breaking`` is the share of the
diagram on cells steeper than DNV-RP-C205's limit (:func:`ahc_jax.waves.breaking`), which a
measured diagram should hardly hold.
"""

from __future__ import annotations

import csv
import hashlib
import io as _io
import math
from pathlib import Path
from typing import NamedTuple

from ahc_jax import outputs as io
from ahc_jax import scenario as scn

COLUMNS = ("hs", "tp", "probability")
#: operability.csv's columns: one row per controller, plant set, delay and γ
OUT_COLUMNS = [
    "controller",
    "plant_set",
    "delay_s",
    "gamma",
    "operability",
    "on_grid",
    "breaking",
]
WHERE = "[sweep] scatter"


class Scatter(NamedTuple):
    path: str  # as given in the config
    hs: tuple[float, ...]
    tp: tuple[float, ...]
    weight: tuple[float, ...]  # normalised: sums to 1
    sha256: str  # of the file's bytes, recorded in meta.json


def load(path: str, base_dir: Path) -> Scatter:
    """The diagram at ``path`` (relative to the config's folder), checked: one line naming the
    file, the row and the value for anything wrong."""
    if not isinstance(path, str):
        raise scn.ScenarioError(f"{WHERE} = {path!r}: a CSV path (columns hs, tp, probability)")
    p = Path(path) if Path(path).is_absolute() else base_dir / path
    if not p.is_file():
        raise scn.ScenarioError(f"{WHERE} = '{path}': no such file")
    raw = p.read_bytes()
    # utf-8-sig: a spreadsheet's byte-order mark is not part of the first column's name
    rows = list(csv.reader(_io.StringIO(raw.decode("utf-8-sig", errors="replace"))))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows or [c.strip().lower() for c in rows[0]] != list(COLUMNS):
        got = ", ".join(c.strip() for c in rows[0]) if rows else "an empty file"
        raise scn.ScenarioError(
            f"{WHERE} = '{path}': the header must be {', '.join(COLUMNS)} (got {got})"
        )
    out: dict[tuple[float, float], float] = {}
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(COLUMNS):
            raise scn.ScenarioError(
                f"{WHERE} = '{path}': row {n} has {len(r)} values, not {len(COLUMNS)}"
            )
        vals = []
        for name, c in zip(COLUMNS, r, strict=True):
            try:
                v = float(c)
            except ValueError:
                v = math.nan
            if not math.isfinite(v) or v < 0 or (v == 0 and name != "probability"):
                need = "a number >= 0" if name == "probability" else "a number > 0"
                raise scn.ScenarioError(
                    f"{WHERE} = '{path}': row {n}: {name} = {c.strip()!r} is not {need}"
                )
            vals.append(v)
        hs, tp, prob = vals
        if (hs, tp) in out:
            raise scn.ScenarioError(
                f"{WHERE} = '{path}': row {n}: Hs {hs:g} Tp {tp:g} is listed twice"
            )
        out[(hs, tp)] = prob
    total = sum(out.values())
    if total <= 0:
        raise scn.ScenarioError(f"{WHERE} = '{path}': its probabilities sum to 0")
    keys = list(out)
    return Scatter(
        path,
        tuple(k[0] for k in keys),
        tuple(k[1] for k in keys),
        tuple(out[k] / total for k in keys),
        hashlib.sha256(raw).hexdigest(),
    )


def _on(v: float, grid) -> float | None:
    """The grid node equal to ``v`` (to 1e-9 relative), or None."""
    return next((g for g in grid if math.isclose(v, g, rel_tol=1e-9)), None)


def check_grid(sc: Scatter, hs_grid, tp_grid) -> None:
    """Refuse a diagram none of whose sea states is a cell of the grid."""
    if not any(
        _on(h, hs_grid) is not None and _on(t, tp_grid) is not None
        for h, t in zip(sc.hs, sc.tp, strict=True)
    ):
        raise scn.ScenarioError(
            f"{WHERE} = '{sc.path}': none of its sea states is a cell of the grid (hs "
            f"{list(hs_grid)}, tp {list(tp_grid)})"
        )


def operability(sc: Scatter, rows: list[dict]) -> list[dict]:
    """For each controller, plant set, delay and γ of the sweep's ``rows`` (cells.csv's), the
    share of the diagram's probability on cells that pass (``operability``), on the grid at
    all (``on_grid``) and on cells whose sea breaks (``breaking``)."""
    groups: dict[tuple, dict[tuple[float, float], dict]] = {}
    for r in rows:
        g = (r["controller"], r["plant_set"], r["delay_s"], r["gamma"])
        groups.setdefault(g, {})[(r["hs"], r["tp"])] = r
    out = []
    for (ctrl, ps, d, gamma), cells in groups.items():
        hs_grid = sorted({h for h, _ in cells})
        tp_grid = sorted({t for _, t in cells})
        ok = on = breaks = 0.0
        for h, t, w in zip(sc.hs, sc.tp, sc.weight, strict=True):
            hg, tg = _on(h, hs_grid), _on(t, tp_grid)
            cell = cells.get((hg, tg)) if hg is not None and tg is not None else None
            if cell is None:
                continue
            on += w
            ok += w * bool(cell["pass"])
            breaks += w * bool(cell["breaking"])
        out.append(
            {
                "controller": ctrl,
                "plant_set": ps,
                "delay_s": d,
                "gamma": gamma,
                "operability": ok,
                "on_grid": on,
                "breaking": breaks,
            }
        )
    return out


def write_csv(out: Path, rows: list[dict]) -> None:
    io.write_csv(out / "operability.csv", OUT_COLUMNS, rows)


def summary(sc: Scatter, rows: list[dict]) -> list[str]:
    """The closing lines: each controller's operability at each delay (and plant set, γ)."""
    lines = []
    for r in rows:
        extra = "" if r["plant_set"] == "nominal" else f", {r['plant_set']}"
        extra += "" if r["gamma"] == "dnv" else f", gamma {r['gamma']}"
        lines.append(
            f"[sweep] operability over '{sc.path}': {r['controller']}{extra}, delay "
            f"{r['delay_s']:g} s: {100 * r['operability']:.1f} % of the time"
        )
    off = 1 - max(r["on_grid"] for r in rows)
    if off > 1e-12:
        lines.append(
            f"  note: {100 * off:.1f} % of the scatter diagram's probability lies off the grid "
            "and counts as not operable, so these figures are lower bounds (operability.csv: "
            "on_grid)"
        )
    steep = max(r["breaking"] for r in rows)
    if steep > 0:
        lines.append(
            f"  note: {100 * steep:.1f} % of the scatter diagram's probability is on sea states "
            "steeper than DNV-RP-C205's limit (operability.csv: breaking)"
        )
    return lines


__all__ = ["Scatter", "check_grid", "load", "operability", "summary", "write_csv"]
