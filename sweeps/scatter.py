"""A site's wave scatter diagram (``[sweep] scatter``) and the share of the time a controller
can operate there: the cells' pass/fail weighted by how often each sea state occurs.

The diagram is a CSV with the columns ``hs`` [m], ``tp`` [s] and ``probability`` (any
non-negative weights: counts, percentages or fractions; they are normalised), or ``hs``,
``tz``, ``probability`` with the mean zero-crossing period, as DNV's diagrams are given: each
Tz is converted to the peak period of the JONSWAP sea with the sweep's γ
(:func:`ahc_jax.waves.tp_from_tz`; with γ = "dnv", DNV's rule for that Hs and Tp).

``[sweep] scatter_match`` says how a sea state takes a verdict from the grid:

- ``"corners"`` (the default): a state on a node of the Hs × Tp grid takes that cell's
  verdict; one between nodes passes only if every node around it passes (the corners of the
  grid rectangle it lies in: the next Hs up and down, the next Tp either side). That is the
  conservative reading where the verdict changes monotonically in Hs and the Tp spacing
  resolves the response; ``between_nodes`` says how much of the diagram was judged so;
- ``"exact"``: only states on a node count; the rest count as not operable, so the figure is
  a strict lower bound (a Tz diagram hardly ever falls on the nodes).

A state outside the grid's span is not known to be operable and counts as not operable
either way, so ``on_grid`` says how much of the diagram the grid covers. ``breaking`` is the
share of the diagram on sea states steeper than DNV-RP-C205's limit
(:func:`ahc_jax.waves.breaking`), which a measured diagram should hardly hold.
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
from ahc_jax import waves as wv

#: the period column: Tp (peak) or Tz (mean zero-crossing)
PERIODS = ("tp", "tz")
#: how a sea state takes a verdict from the grid (module docstring)
MATCHES = ("corners", "exact")
#: operability.csv's columns: one row per controller, plant set, delay and γ
OUT_COLUMNS = [
    "controller",
    "plant_set",
    "delay_s",
    "gamma",
    "operability",
    "on_grid",
    "between_nodes",
    "breaking",
]
WHERE = "[sweep] scatter"


class Scatter(NamedTuple):
    path: str  # as given in the config
    hs: tuple[float, ...]
    period: str  # "tp" or "tz": which period the file gives (PERIODS)
    periods: tuple[float, ...]  # as given
    weight: tuple[float, ...]  # normalised: sums to 1
    sha256: str  # of the file's bytes, recorded in meta.json
    match: str = "corners"  # MATCHES

    def states(self, gamma) -> list[tuple[float, float, float]]:
        """Every sea state as (Hs, Tp, weight) for the sweep's ``gamma`` ("dnv" or a number)."""
        pairs = zip(self.hs, self.weight, strict=True)
        return [(h, self.tp(i, gamma), w) for i, (h, w) in enumerate(pairs)]

    def tp(self, i: int, gamma) -> float:
        """State i's peak period for the sweep's ``gamma`` ("dnv" or a number)."""
        if self.period == "tp":
            return self.periods[i]
        g = None if gamma == "dnv" else float(gamma)
        try:
            return wv.tp_from_tz(self.hs[i], self.periods[i], g)
        except ValueError as e:
            raise scn.ScenarioError(f"{WHERE} = '{self.path}': {e}") from None


def load(path: str, base_dir: Path, match: str = "corners") -> Scatter:
    """The diagram at ``path`` (relative to the config's folder), checked: one line naming the
    file, the row and the value for anything wrong."""
    if match not in MATCHES:
        raise scn.ScenarioError(
            f"[sweep] scatter_match = {match!r}: use one of {', '.join(map(repr, MATCHES))}"
        )
    if not isinstance(path, str):
        raise scn.ScenarioError(
            f"{WHERE} = {path!r}: a CSV path (columns hs, tp, probability or hs, tz, probability)"
        )
    p = Path(path) if Path(path).is_absolute() else base_dir / path
    if not p.is_file():
        # the path as resolved: a relative one is read from the scenario file's folder
        raise scn.ScenarioError(f"{WHERE} = '{path}': no such file ({p.resolve()})")
    raw = p.read_bytes()
    # utf-8-sig: a spreadsheet's byte-order mark is not part of the first column's name
    rows = list(csv.reader(_io.StringIO(raw.decode("utf-8-sig", errors="replace"))))
    rows = [r for r in rows if any(c.strip() for c in r)]
    header = [c.strip().lower() for c in rows[0]] if rows else []
    period = next((t for t in PERIODS if header == ["hs", t, "probability"]), None)
    if period is None:
        got = ", ".join(c.strip() for c in rows[0]) if rows else "an empty file"
        raise scn.ScenarioError(
            f"{WHERE} = '{path}': the header must be hs, tp, probability or hs, tz, "
            f"probability (got {got})"
        )
    columns = ("hs", period, "probability")
    out: dict[tuple[float, float], float] = {}
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(columns):
            raise scn.ScenarioError(
                f"{WHERE} = '{path}': row {n} has {len(r)} values, not {len(columns)}"
            )
        vals = []
        for name, c in zip(columns, r, strict=True):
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
        hs, t, prob = vals
        if (hs, t) in out:
            raise scn.ScenarioError(
                f"{WHERE} = '{path}': row {n}: Hs {hs:g} {period.capitalize()} {t:g} is listed "
                "twice"
            )
        out[(hs, t)] = prob
    total = sum(out.values())
    if total <= 0:
        raise scn.ScenarioError(f"{WHERE} = '{path}': its probabilities sum to 0")
    keys = list(out)
    return Scatter(
        path,
        tuple(k[0] for k in keys),
        period,
        tuple(k[1] for k in keys),
        tuple(out[k] / total for k in keys),
        hashlib.sha256(raw).hexdigest(),
        match,
    )


def _around(v: float, grid, match: str) -> tuple[float, ...]:
    """The nodes of the sorted ``grid`` whose verdicts judge the value ``v``: the node equal to
    it (to 1e-9 relative); with ``match = "corners"`` else the two nodes either side; none
    outside the grid."""
    on = next((g for g in grid if math.isclose(v, g, rel_tol=1e-9)), None)
    if on is not None:
        return (on,)
    if match == "exact" or not grid[0] < v < grid[-1]:
        return ()
    i = next(i for i, g in enumerate(grid) if g > v)
    return (grid[i - 1], grid[i])


def _corners(hs: float, tp: float, hs_grid, tp_grid, match: str) -> list[tuple[float, float]]:
    """The grid cells (Hs, Tp) that judge the sea state (hs, tp) (none: off the grid)."""
    return [(h, t) for h in _around(hs, hs_grid, match) for t in _around(tp, tp_grid, match)]


def check_grid(sc: Scatter, hs_grid, tp_grid, gammas=("dnv",)) -> None:
    """Refuse a diagram none of whose sea states the grid judges (for any of its γ)."""
    hs_grid, tp_grid = sorted(hs_grid), sorted(tp_grid)
    if not any(
        _corners(h, t, hs_grid, tp_grid, sc.match) for g in gammas for h, t, _ in sc.states(g)
    ):
        where = "a cell of" if sc.match == "exact" else "within"
        raise scn.ScenarioError(
            f"{WHERE} = '{sc.path}': none of its sea states is {where} the grid (hs "
            f"{list(hs_grid)}, tp {list(tp_grid)})"
        )


def operability(sc: Scatter, rows: list[dict]) -> list[dict]:
    """For each controller, plant set, delay and γ of the sweep's ``rows`` (cells.csv's), the
    share of the diagram's probability judged to pass (``operability``), judged at all
    (``on_grid``), judged from the nodes around it (``between_nodes``) and on sea states that
    break (``breaking``)."""
    groups: dict[tuple, dict[tuple[float, float], dict]] = {}
    for r in rows:
        g = (r["controller"], r["plant_set"], r["delay_s"], r["gamma"])
        groups.setdefault(g, {})[(r["hs"], r["tp"])] = r
    out = []
    for (ctrl, ps, d, gamma), cells in groups.items():
        hs_grid = sorted({h for h, _ in cells})
        tp_grid = sorted({t for _, t in cells})
        ok = on = between = breaks = 0.0
        for h, t, w in sc.states(gamma):
            corners = _corners(h, t, hs_grid, tp_grid, sc.match)
            if not corners:
                continue
            on += w
            between += w * (len(corners) > 1)
            ok += w * all(bool(cells[c]["pass"]) for c in corners)
            breaks += w * wv.breaking(h, t)
        out.append(
            {
                "controller": ctrl,
                "plant_set": ps,
                "delay_s": d,
                "gamma": gamma,
                "operability": ok,
                "on_grid": on,
                "between_nodes": between,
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
            f"{r['delay_s']:g} s: {io.percent(r['operability'])} % of the time"
        )
    off = 1 - max(r["on_grid"] for r in rows)
    if off > 1e-12:
        lines.append(
            f"  note: {io.percent(off)} % of the scatter diagram's probability lies off the grid "
            "and counts as not operable, so these figures are lower bounds (operability.csv: "
            "on_grid)"
        )
    between = max(r["between_nodes"] for r in rows)
    if between > 1e-12:
        lines.append(
            f"  note: {io.percent(between)} % of the scatter diagram's probability lies between "
            "the grid's nodes and passes only where every node around it passes "
            "(operability.csv: between_nodes; [sweep] scatter_match = 'exact' counts it as not "
            "operable instead)"
        )
    if sc.period == "tz":
        lines.append(
            "  note: the diagram gives Tz; each state's Tp is that of the JONSWAP sea with the "
            "sweep's gamma and that Tz (ahc_jax.waves.tp_from_tz)"
        )
    steep = max(r["breaking"] for r in rows)
    if steep > 0:
        lines.append(
            f"  note: {io.percent(steep)} % of the scatter diagram's probability is on sea states "
            "steeper than DNV-RP-C205's limit (operability.csv: breaking)"
        )
    return lines


__all__ = ["Scatter", "check_grid", "load", "operability", "summary", "write_csv"]
