"""Scenario files (SPEC §9): TOML with [plant], [wave], [sensors], [controller], [sim] (and
[tune], [sweep] read by their tools), validated into the pytrees a rollout takes.

Every bad input raises :class:`ScenarioError` whose message names the section and key.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import math
import os
import tomllib
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import delay as dl
from . import metrics as mt
from . import plant as pl
from . import rollout as ro
from . import waves as wv
from .controllers import REGISTRY
from .controllers.base import (
    LEAF_ALIASES,
    Design,
    domain_text,
    leaf_names,
    transform_domain,
)
from .outputs import GAIN_FILES, USER_MODULES, toml_value


class ScenarioError(ValueError):
    """Bad scenario input; the message is one line naming the key."""


#: the wave of a scenario without [wave]: the thesis's W1
W1: dict[str, Any] = {"type": "regular", "amplitudes": [0.5], "omegas": [5.0]}
SECTIONS = ("plant", "model", "wave", "sensors", "controller", "sim", "tune", "sweep", "meta")
PLANT_KEYS = set(pl.PARAM_NAMES) | {
    "preset",
    "rope_model",
    "max_winch_speed",
    "mass_model",
    "payload_mass",
    "added_mass",
    "rope_mass_per_length",
}
#: keys of every [wave] type: its type and the build-up ramp (:func:`wave_ramp`)
_EVERY_WAVE = {"type", "ramp_s"}
WAVE_KEYS = {
    "regular": _EVERY_WAVE | {"amplitudes", "omegas", "phases"},
    "jonswap": _EVERY_WAVE
    | {"hs", "tp", "gamma", "seed", "amplitudes", "rao", "omega_max", "node_dt"},
    "pm": _EVERY_WAVE | {"hs", "tp", "seed", "amplitudes", "rao", "omega_max", "node_dt"},
    "record": _EVERY_WAVE | {"path", "node_dt"},
}
#: node spacing [s] of the table a regular wave becomes when it is grown over a ramp, at most
#: (and at most 0.25 / ω of its fastest line: on W1, ω h = 0.25, the table's ẅ is within
#: 1.6e-6 of its peak of the sine's, w within 5e-9)
REGULAR_RAMP_NODE_DT = 0.05
SENSOR_KEYS = (
    {"delay", "interpolate", "rate_limit"}
    | {f"delay_{g}" for g in dl.GROUPS}
    | {f"noise_{g}" for g in dl.GROUPS}
)
SIM_KEYS = {
    "dt",
    "t_final",
    "dtype",
    "t_eval_start",
    "t_eval_end",
    "control_period",
    "softmax_temp",
    "block",
    "adjoint",
}
#: the largest fraction of the crane tip's variance an irregular sea's synthesis may cut off
#: above ``[wave] omega_max`` (2 %: Hs then 1 % low); the default 6 rad/s cuts 0.02 % at Tp 9 s,
#: 0.06 % at Tp 6 s, 1 % at Tp 3 s (Hs 1 m) and refuses Tp 2 s (4.8 %), without a heave RAO
MAX_VARIANCE_CUT = 0.02
BUILTIN = ("thesis-w1", "thesis-w2", "jonswap-hs3-tp9")


def _check_keys(section: str, given: dict, allowed: set) -> None:
    for k in given:
        if k not in allowed:
            hint = difflib.get_close_matches(k, sorted(allowed), n=1)
            tip = f" (did you mean '{hint[0]}'?)" if hint else ""
            raise ScenarioError(f"[{section}] unknown key '{k}'{tip}")


def _num(section: str, key: str, v, positive=False, nonneg=False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ScenarioError(f"[{section}] {key} = {toml_value(v)}: must be a number")
    v = float(v)
    if not math.isfinite(v):
        raise ScenarioError(f"[{section}] {key} = {v}: must be finite")
    if positive and v <= 0:
        raise ScenarioError(f"[{section}] {key} = {v}: must be > 0")
    if nonneg and v < 0:
        raise ScenarioError(f"[{section}] {key} = {v}: must be >= 0")
    return v


def _holds_bool(v) -> bool:
    """Whether ``v`` is a boolean or a list holding one (at any depth)."""
    if isinstance(v, list | tuple):
        return any(_holds_bool(x) for x in v)
    return isinstance(v, bool)


def _int(section: str, key: str, v, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ScenarioError(f"[{section}] {key} = {toml_value(v)}: must be an integer >= {lo}")
    return v


def _gamma(section: str, v):
    """The JONSWAP peak enhancement: "dnv" (DNV-RP-C205's rule) or a number >= 1."""
    if v == "dnv":
        return v
    g = _num(section, "gamma", v)
    if g < 1:
        raise ScenarioError(f"[{section}] gamma = {g}: must be >= 1 (or 'dnv')")
    return g


#: [controller] ``tuned``: a shipped gain set's name, or a scenario file (``.toml``, e.g. the
#: ``tuned.toml`` that ``ahc tune`` writes) whose [controller] is the set
TUNED = "tuned"


def expand_tuned(table: dict, where: str, base_dir: Path | None = None, chain=()) -> dict:
    """A controller table whose ``tuned = NAME`` names a gain set shipped in
    ``ahc_jax/defaults/tuned.toml``, or ``tuned = FILE.toml`` a scenario file (relative to
    ``base_dir``, the naming scenario's folder; its ``extends`` followed, its own ``tuned`` and
    ``module`` read from its folder): that set's controller table, with the table's other keys
    on top (so a gain can still be overridden). The set's plant settings (e.g. the winch limit
    it was tuned under) are not applied: the scenario's [plant] stays the scenario's."""
    if TUNED not in table:
        return dict(table)
    name = table[TUNED]
    if names_gain_file(table):
        base = _tuned_file(name, where, Path.cwd() if base_dir is None else base_dir, chain)
    else:
        from .defaults import gain_sets

        sets = gain_sets()
        if not isinstance(name, str) or name not in sets:
            raise ScenarioError(
                f"{where} tuned = {name!r}: not a shipped gain set (use one of "
                f"{', '.join(sets)}, or a scenario file FILE.toml, e.g. a tuned.toml of ahc tune)"
            )
        base = copy.deepcopy(sets[name]["controller"])  # the cached set stays as shipped
    rest = {k: v for k, v in table.items() if k != TUNED}
    if rest.get("type", base.get("type", "none")) != base.get("type", "none"):
        raise ScenarioError(
            f"{where} type = {rest['type']!r}: the gain set tuned = {name!r} is for "
            f"type {base.get('type', 'none')!r} (set that type, or leave type out: the set gives it)"
        )
    overridden = {LEAF_ALIASES.get(k, k) for k in rest}  # `lambda = 2` overrides the set's lam
    overridden |= {SAME_SETTING[k] for k in rest if k in SAME_SETTING}
    return {k: v for k, v in base.items() if k not in overridden} | rest


def _tuned_file(name: str, where: str, base_dir: Path, chain: tuple) -> dict:
    """The [controller] of the scenario file ``name`` (``tuned = FILE.toml``), expanded (its
    own ``tuned``) and with its relative paths read from ``base_dir``."""
    outer, where = where, f"{where} tuned = {name!r}"
    ident = str((base_dir / name).resolve())
    if ident in chain:
        loop = " -> ".join(Path(c).name for c in (*chain, ident))
        raise ScenarioError(f"{where}: a cycle ({loop})")
    if not Path(ident).is_file():
        raise ScenarioError(f"{where}: no such file ({ident})")
    try:
        raw, here, _ = _load_raw(name, base_dir, ())
    except ScenarioError as e:  # its TOML or its extends: named as the key that led there
        raise ScenarioError(f"{where}: {e}") from None
    table = raw.get("controller")
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: the file has no [controller] section")
    table = rebase({"controller": table}, here, base_dir)["controller"]
    sha = hashlib.sha256(Path(ident).read_bytes()).hexdigest()
    GAIN_FILES[ident] = {"sha256": sha, "controller": raw["controller"]}
    return expand_tuned(table, outer, base_dir, (*chain, ident))


def digest(sc: Scenario) -> str:
    """A short hash of the configuration (and of the shipped gain sets it names, which
    ``tuned.toml`` may change, and of the files it names, :func:`named_files`: a wave record
    edited in place is another run), by which a resumed run recognises its own checkpoints."""
    import hashlib
    import json

    from .defaults import used_by

    sets = used_by(sc.raw)
    # a gain file's own gain file or law, edited since, is another run too
    behind = _behind_gain_files(sc)
    named = named_files(sc.raw)
    for at, table in behind.items():
        named += [
            (f"{at}.{TUNED}:{w.partition('.')[2]}", p)
            for w, p in named_files({"controller": table})
        ]
    files = {}
    for where, path in named:
        if sc.file(path).is_file():
            files[where] = hashlib.sha256(sc.file(path).read_bytes()).hexdigest()
    what = [sc.raw, sets, files] if files else [sc.raw, sets] if sets else sc.raw
    if behind:  # (the digests of scenarios without a gain file stay as they were)
        what = [sc.raw, sets, files, behind]
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _behind_gain_files(sc: Scenario) -> dict[str, dict]:
    """The controller tables of ``sc`` that name a gain file (``tuned = FILE.toml``), each as
    it expands (with what the file's own gain file and ``module`` give, paths from ``sc``'s
    folder), by where they stand."""
    tables = [("controller", sc.raw.get("controller"))]
    tables += [(f"sweep.controllers[{i}]", t) for i, t in enumerate(_sweep_laws(sc.raw))]
    return {
        where: expand_tuned(table, f"[{where}]", sc.base_dir)
        for where, table in tables
        if isinstance(table, dict) and names_gain_file(table)
    }


@dataclass
class Scenario:
    """A validated scenario; ``raw`` is the TOML as a dict (recorded in every output)."""

    name: str
    raw: dict[str, Any]
    base_dir: Path = field(default_factory=Path.cwd)

    def file(self, path: str) -> Path:
        """A file the scenario names: a relative path read from its folder, an absolute one
        as it is."""
        return self.base_dir / path

    def section(self, s: str) -> dict:
        """A copy of section s; [controller] with a ``tuned`` gain set expanded."""
        d = dict(self.raw.get(s, {}))
        return expand_tuned(d, "[controller]", self.base_dir) if s == "controller" else d

    @property
    def dtype(self):
        return (
            jnp.float32 if self.section("sim").get("dtype", "float64") == "float32" else jnp.float64
        )

    @property
    def dt(self) -> float:
        return float(self.section("sim").get("dt", 1e-3))

    @property
    def t_final(self) -> float:
        return float(self.section("sim").get("t_final", 100.0))

    def with_overrides(self, **sections) -> Scenario:
        raw = {k: dict(v) if isinstance(v, dict) else v for k, v in self.raw.items()}
        for s, kv in sections.items():
            raw.setdefault(s, {}).update(kv)
        return Scenario(self.name, raw, self.base_dir)


#: the top-level key by which a scenario file starts from another (a path relative to the
#: file, or a built-in name): its sections are the other's, key by key, with this file's on top
EXTENDS = "extends"


def _read(src: str, where: str) -> tuple[str, Path, str]:
    """The TOML text of a built-in scenario or a file, its directory and its name."""
    if src in BUILTIN:
        text = resources.files("ahc_jax.scenarios").joinpath(f"{src}.toml").read_text()
        return text, Path.cwd(), src
    path = Path(src)
    if not path.exists():
        raise ScenarioError(
            f"{where}: no such file or built-in scenario (built-ins: {', '.join(BUILTIN)})"
        )
    if not path.is_file():
        raise ScenarioError(f"{where}: not a file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{where}: cannot be read ({e})") from None
    return text, path.resolve().parent, path.stem


def _section_type(section: str, table: dict) -> str | None:
    """The type a [wave] or [controller] table stands for (its default where it names none; a
    shipped ``tuned`` gain set's own type; None for a gain set read from a file, which is
    known only where its folder is, or another section)."""
    if section == "wave":
        return table.get("type", "regular")
    if section == "controller":
        if "type" in table or TUNED not in table:
            return table.get("type", "none")
        from .defaults import gain_sets

        return gain_sets().get(str(table[TUNED]), {}).get("controller", {}).get("type")
    return None


def merge(base: dict, over: dict) -> dict:
    """``over``'s sections on top of ``base``'s, key by key (a key's value, an inline table
    too, replaces the base's whole). A [wave] or [controller] that names a ``type`` other than
    the base's replaces that section whole: the base's keys belong to the other type (a
    [controller] ``module``, where types come from, is kept). So does a [controller] that
    names another ``tuned`` gain set: the base's gains would override the set's."""
    out = {s: dict(v) if isinstance(v, dict) else v for s, v in base.items()}
    for s, v in over.items():
        b = out.get(s)
        if not (isinstance(v, dict) and isinstance(b, dict)):
            out[s] = v
        elif ("type" in v and _section_type(s, b) not in (None, v["type"])) or (
            s == "controller" and TUNED in v and v[TUNED] != b.get(TUNED)
        ):
            out[s] = kept_module(b) | v
        else:
            out[s] = b | v
    return out


#: [controller] ``module``: a Python file (relative to the scenario's folder) or an importable
#: module that registers control laws of the user's own (:func:`import_module`)
MODULE = "module"
#: the (section, key)s that name a file, relative to the scenario's folder (a [controller]
#: ``module`` only when it is a ``.py`` file, not a dotted module name; ``tuned`` only when it
#: is a ``.toml`` file, not a shipped gain set's name)
PATH_KEYS = (
    ("wave", "path"),
    ("sweep", "scatter"),
    ("controller", MODULE),
    ("controller", TUNED),
)


#: [controller] ``taps_delay_s``: the crane-tip delay [s] a law's FIR taps predict over (its
#: ``crane_delay_steps``; left out: the crane channel's delay), written beside tuned taps
TAPS_DELAY = "taps_delay_s"
#: [controller] ``design_delay_s``: the delay [s] a law is designed for, on every channel (its
#: Smith predictor's and crane-tip predictor's horizons; left out: [sensors]'). A fresher
#: reading is held to it, so a design for the longest of a range of delays serves them all
DESIGN_DELAY = "design_delay_s"
#: keys that set one setting two ways: a table's key overrides a gain set's other one
SAME_SETTING = {TAPS_DELAY: "crane_delay_steps", "crane_delay_steps": TAPS_DELAY}


def pinned_taps_delay(sc: Scenario, ctrl, tuned) -> dict:
    """{``taps_delay_s``: τ} where the FIR taps of ``ctrl`` (built from ``sc``) are among the
    ``tuned`` leaves and ``sc``'s [controller] does not pin their delay already: written beside
    the tuned taps (tuned.toml, a shipped gain set), so that a scenario with another [sensors]
    delay keeps them predicting over the delay they were tuned for."""
    c = sc.section("controller")
    if "taps" not in tuned or not getattr(ctrl, "n_taps", 0) or set(SAME_SETTING) & set(c):
        return {}
    return {TAPS_DELAY: round(ctrl.crane_steps * sc.dt, 12)}


def _names_file(section: str, key: str, value) -> bool:
    """Whether ``value`` at ``[section] key`` names a file (:data:`PATH_KEYS`)."""
    if (section, key) not in PATH_KEYS or not isinstance(value, str):
        return False
    return {MODULE: value.endswith(".py"), TUNED: value.endswith(".toml")}.get(key, True)


def names_gain_file(table: dict) -> bool:
    """Whether the controller ``table`` takes its gain set from a file (``tuned = FILE.toml``)."""
    return _names_file("controller", TUNED, table.get(TUNED))


def kept_module(table: dict) -> dict:
    """The [controller] ``module`` of ``table`` (as a table of it alone), kept when the type
    changes: the module is where types come from, not a setting of one."""
    return {MODULE: table[MODULE]} if MODULE in table else {}


def _sweep_laws(raw: dict) -> list:
    """[sweep] ``controllers`` of ``raw`` as a list ([] when it is not one)."""
    sweep = raw.get("sweep")
    laws = sweep.get("controllers") if isinstance(sweep, dict) else None
    return laws if isinstance(laws, list) else []


def named_files(raw: dict) -> list[tuple[str, str]]:
    """(where, path) of each file ``raw`` names (:data:`PATH_KEYS`, and a [sweep] controllers
    table's own ``module`` and ``tuned`` file), ``where`` e.g. "wave.path" or
    "sweep.controllers[1].module"."""
    out = []
    for section, key in PATH_KEYS:
        table = raw.get(section)
        if isinstance(table, dict) and _names_file(section, key, table.get(key)):
            out.append((f"{section}.{key}", table[key]))
    for i, law in enumerate(_sweep_laws(raw)):  # each table as a [controller] of its own
        if isinstance(law, dict):
            out += [
                (f"sweep.controllers[{i}].{w.partition('.')[2]}", p)
                for w, p in named_files({"controller": law})
            ]
    return out


def rebase(raw: dict, src_dir: Path, dst_dir: Path) -> dict:
    """``raw`` with its relative file paths (:func:`named_files`), read from src_dir, made
    relative to dst_dir."""
    if src_dir == dst_dir:
        return raw
    for section, key in PATH_KEYS:
        table = raw.get(section)
        if not (isinstance(table, dict) and _names_file(section, key, table.get(key))):
            continue
        if not Path(table[key]).is_absolute():
            raw = raw | {section: table | {key: os.path.relpath(src_dir / table[key], dst_dir)}}
    laws = _sweep_laws(raw)  # each table as a [controller] of its own
    moved_laws = [
        rebase({"controller": c}, src_dir, dst_dir)["controller"] if isinstance(c, dict) else c
        for c in laws
    ]
    if moved_laws != laws:
        raw = raw | {"sweep": raw["sweep"] | {"controllers": moved_laws}}
    return raw


def _load_raw(src: str, base_dir: Path, chain: tuple[str, ...]) -> tuple[dict, Path, str]:
    """The scenario at ``src`` (relative to base_dir) as a dict, its ``extends`` chain merged."""
    builtin = src in BUILTIN
    path = src if builtin or Path(src).is_absolute() else str(base_dir / src)
    where = f"{EXTENDS} = {src!r} (in {Path(chain[-1]).name})" if chain else f"scenario '{src}'"
    text, here, name = _read(path, where)
    ident = src if builtin else str(Path(path).resolve())
    if ident in chain:
        loop = " -> ".join(Path(c).name for c in (*chain, ident))
        raise ScenarioError(f"{where}: a cycle ({loop})")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{where}: invalid TOML: {e}") from None
    parent = raw.pop(EXTENDS, None)
    if parent is None:
        return raw, here, name
    if not isinstance(parent, str) or not parent:
        raise ScenarioError(
            f"{EXTENDS} = {parent!r} (in {Path(path).name}): must be a scenario file path "
            "(relative to that file) or a built-in name"
        )
    base, base_here, _ = _load_raw(parent, here, (*chain, ident))
    return merge(rebase(base, base_here, here), raw), here, name


#: the command line's ``--set``, as its help and its errors name it
SET_FORM = "SECTION.KEY=VALUE"


def _key_path(key: str) -> tuple[str, ...]:
    """``SECTION.KEY[.SUBKEY…]`` of a ``--set`` or ``--unset`` as its parts ("" where empty)."""
    return tuple(k.strip() for k in key.split("."))


def setting(text: str) -> tuple[tuple[str, ...], Any]:
    """``--set SECTION.KEY[.SUBKEY…]=VALUE`` as (the key's path, the value). VALUE is read as a
    TOML value (``3``, ``0.5``, ``true``, ``[1, 2]``, ``{ rms_u = 0.01 }``, ``"dnv"``); what
    TOML does not read is taken as a string, so ``controller.type=smc`` needs no quotes."""
    key, eq, value = text.partition("=")
    path = _key_path(key)
    if not eq or len(path) < 2 or "" in path or not value.strip():
        raise ScenarioError(f"--set {text!r}: use {SET_FORM}, e.g. tune.seed=1")
    try:
        return path, tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return path, value.strip()


class Unset(str):
    """``--unset SECTION[.KEY…]``: that key (or a whole section) removed from the scenario, in
    its turn among the ``--set`` options (:func:`with_settings`)."""


def _without(raw: dict, path: tuple[str, ...], where: str) -> dict:
    """``raw`` without the key path ``path`` (a section, a key, a key inside its table); a key
    that is not there is one line naming the table it was looked for in (``where``: the
    --unset)."""

    def named(i: int) -> str:  # the table that holds path[i]: [section], [section] key.sub
        return f"[{path[0]}]" + (f" {'.'.join(path[1:i])}" if i > 1 else "")

    def drop(table, i: int) -> dict:
        head = path[i]
        if not isinstance(table, dict):
            raise ScenarioError(f"{where}: {named(i)} = {toml_value(table)} is not a table")
        if head not in table:
            missing = f"{named(i)} has no key {head!r}" if i else f"no section [{head}]"
            have = ", ".join(sorted(table)) or "none"
            raise ScenarioError(f"{where}: {missing} (it has {have})")
        if i == len(path) - 1:
            return {k: v for k, v in table.items() if k != head}
        return table | {head: drop(table[head], i + 1)}

    return drop(raw, 0)


def with_settings(raw: dict, settings, cwd: Path, base_dir: Path) -> dict:
    """``raw`` with each ``--set`` (:func:`setting`) on top, in order. A section's key is set
    as a file's ``extends`` would set it (:func:`merge`: a [wave] or [controller] ``type``
    other than the section's starts that section afresh); a deeper key, such as
    ``tune.weights.rms_u``, inside that table, the others kept. A relative file path
    (:data:`PATH_KEYS`) is read from ``cwd``, where the command was typed. An :class:`Unset`
    removes its key instead (what a file or its ``extends`` set, and no TOML value can undo)."""
    for text in settings:
        if isinstance(text, Unset):
            path = _key_path(text)
            if "" in path or "=" in text:
                raise ScenarioError(f"--unset {str(text)!r}: use SECTION.KEY, e.g. tune.baseline")
            raw = _without(raw, path, f"--unset {str(text)!r}")
            continue
        (section, key, *deeper), value = setting(text)
        if _names_file(section, key, value) and not deeper:
            value = rebase({section: {key: value}}, cwd, base_dir)[section][key]
        if deeper:
            table = raw.get(section, {})
            table = table.get(key, {}) if isinstance(table, dict) else {}
            value = _put(table, deeper, value, f"--set {text!r}: [{section}] {key}")
        raw = merge(raw, {section: {key: value}})
    return raw


def _put(table, path, value, where: str) -> dict:
    """``table`` with ``value`` at the key path ``path`` inside it, its other keys kept;
    ``where`` names ``table`` in the error for one that is not a table."""
    if not isinstance(table, dict):
        raise ScenarioError(f"{where} = {table!r} is not a table")
    head, *rest = path
    inner = _put(table.get(head, {}), rest, value, f"{where}.{head}") if rest else value
    return table | {head: inner}


def load(source: str | Path, settings=(), controller: str | None = None) -> Scenario:
    """A built-in scenario by name, or a TOML file path; a file's top-level ``extends = PATH``
    starts it from another scenario (:func:`merge`), whose own ``extends`` is followed too.
    ``controller``: ``ahc simulate --controller``'s type, which starts [controller] afresh
    (:func:`with_controller_type`) before the settings apply, so that ``--set controller.KEY``
    sets a key of that type. ``settings``: the command line's ``--set`` strings, on top
    (:func:`with_settings`). ``raw`` is the merged scenario, so every output records what
    ran, not the chain."""
    raw, base, name = _load_raw(str(source), Path.cwd(), ())
    raw = with_controller_type(Scenario(name, raw, base), controller).raw
    sc = Scenario(name, with_settings(raw, settings, Path.cwd(), base), base)
    validate(sc)
    return sc


def validate(sc: Scenario) -> None:
    for s in sc.raw:
        if s not in SECTIONS:
            hint = difflib.get_close_matches(s, SECTIONS, n=1)
            raise ScenarioError(
                f"unknown section [{s}]" + (f" (did you mean [{hint[0]}]?)" if hint else "")
            )
        if not isinstance(sc.raw[s], dict):
            raise ScenarioError(f"{s} = {toml_value(sc.raw[s])}: must be a [{s}] section (a table)")
    _int("wave", "seed", sc.raw.get("wave", {}).get("seed", 0), 0)
    sim = sc.section("sim")
    _check_keys("sim", sim, SIM_KEYS)
    dt = _num("sim", "dt", sim.get("dt", 1e-3), positive=True)
    t_final = _num("sim", "t_final", sim.get("t_final", 100.0), positive=True)
    if t_final < dt:
        raise ScenarioError(f"[sim] t_final = {t_final}: shorter than one step dt = {dt}")
    n_steps = round(t_final / dt)
    if abs(n_steps * dt - t_final) > 1e-9 * t_final:
        # it ran round(t_final / dt) steps, so a run of another length than the one asked for
        raise ScenarioError(
            f"[sim] t_final = {t_final:g}: not a whole number of steps of dt = {dt:g} "
            f"({t_final / dt:.6g}); use e.g. {n_steps * dt:.6g}"
        )
    t0 = eval_start(sc)
    if t0 >= t_final:
        raise ScenarioError(
            f"[sim] t_eval_start = {t0:g}: not before t_final = {t_final:g} (empty window)"
        )
    if "t_eval_end" in sim:
        t1 = _num("sim", "t_eval_end", sim["t_eval_end"], positive=True)
        if t1 <= t0:
            raise ScenarioError(
                f"[sim] t_eval_end = {t1:g}: not after t_eval_start = {t0:g} (empty window)"
            )
    _num("sim", "softmax_temp", sim.get("softmax_temp", 1e-3), positive=True)
    _int("sim", "block", sim.get("block", 1000), 1)
    if sim.get("dtype", "float64") not in ("float64", "float32"):
        raise ScenarioError(f"[sim] dtype = {sim['dtype']!r}: use 'float64' or 'float32'")
    if sim.get("adjoint", "same") not in ro.ADJOINTS:
        raise ScenarioError(f"[sim] adjoint = {sim['adjoint']!r}: use one of {list(ro.ADJOINTS)}")
    plant_values(sc)  # validates [plant], including dt against T_w
    model_values(sc)
    _check_keys("sensors", sc.section("sensors"), SENSOR_KEYS)
    delays(sc)
    sens = sc.section("sensors")
    for g in dl.GROUPS:
        if f"noise_{g}" in sens:
            _num("sensors", f"noise_{g}", sens[f"noise_{g}"], nonneg=True)
    if "rate_limit" in sens:
        _num("sensors", "rate_limit", sens["rate_limit"], positive=True)
    make_wave(sc, check_only=True)
    make_controller(sc)


def plant_values(sc: Scenario) -> dict[str, float]:
    p = sc.section("plant")
    _check_keys("plant", p, PLANT_KEYS)
    preset = p.pop("preset", "thesis")
    if preset not in pl.PRESETS:
        raise ScenarioError(
            f"[plant] preset = {preset!r}: unknown (use one of {sorted(pl.PRESETS)})"
        )
    p.pop("rope_model", None)
    if "max_winch_speed" in p:
        _num("plant", "max_winch_speed", p.pop("max_winch_speed"), positive=True)
    values = pl.PRESETS[preset]()
    mass_model = p.pop("mass_model", "given")
    composite = {
        k: p.pop(k) for k in ("payload_mass", "added_mass", "rope_mass_per_length") if k in p
    }
    for k, v in p.items():
        values[k] = _num("plant", k, v)
    if mass_model == "composite":  # M10
        missing = {"payload_mass", "added_mass", "rope_mass_per_length"} - set(composite)
        if missing:
            raise ScenarioError(f"[plant] mass_model = 'composite' needs {sorted(missing)[0]}")
        vals = {k: _num("plant", k, v, nonneg=True) for k, v in composite.items()}
        if vals["payload_mass"] <= 0:
            raise ScenarioError(f"[plant] payload_mass = {vals['payload_mass']}: must be > 0")
        values["equivalent_mass"] = pl.composite_mass(
            vals["payload_mass"],
            vals["added_mass"],
            vals["rope_mass_per_length"],
            values["rope_length0"],
        )
    elif mass_model != "given":
        raise ScenarioError(f"[plant] mass_model = {mass_model!r}: use 'given' or 'composite'")
    elif composite:
        # without the composite model these keys would be silently unused
        raise ScenarioError(
            f"[plant] {sorted(composite)[0]}: only used with mass_model = 'composite' "
            "(else set equivalent_mass)"
        )
    try:
        pl.validate(values, sc.dt)
    except ValueError as e:
        msg = str(e)
        raise ScenarioError(
            msg if msg.startswith("sim.") else f"[plant] {msg.removeprefix('plant.')}"
        ) from None
    return values


def model_values(sc: Scenario) -> dict[str, float] | None:
    """The controller's model of the plant, where ``[model]`` sets one: [plant]'s values with
    the section's overrides (SPEC §2 names), e.g. ``winch_gain = 1.1`` for a controller that
    believes the winch 10 % faster than [plant]'s; None without a [model] (the model is the
    plant itself). The controller's defaults, equivalent control and predictor use it; the
    simulated plant stays [plant]."""
    if "model" not in sc.raw:
        return None
    m = sc.section("model")
    bad = sorted(set(m) - set(pl.PARAM_NAMES))
    if bad:
        hint = difflib.get_close_matches(bad[0], pl.PARAM_NAMES, n=1)
        raise ScenarioError(
            f"[model] {bad[0]}: not a plant parameter"
            + (f" (did you mean {hint[0]}?)" if hint else f" (use {', '.join(pl.PARAM_NAMES)})")
        )
    try:
        return plant_values(sc.with_overrides(plant=m))
    except ScenarioError as e:
        raise ScenarioError(f"[model] {str(e).removeprefix('[plant] ')}") from None


def model_params(sc: Scenario) -> pl.PlantParams | None:
    """:func:`model_values` as plant parameters (None without a [model])."""
    values = model_values(sc)
    return None if values is None else pl.make_params("thesis", sc.dtype, **values)


def rope_model(sc: Scenario) -> str:
    m = sc.section("plant").get("rope_model", "linear")
    if m not in pl.ROPE_MODELS:
        raise ScenarioError(f"[plant] rope_model = {m!r}: use one of {list(pl.ROPE_MODELS)}")
    return m


def delays(sc: Scenario) -> dict[str, float]:
    s = sc.section("sensors")
    base = _num("sensors", "delay", s.get("delay", 0.0), nonneg=True)
    out = {}
    for g in dl.GROUPS:
        out[g] = _num("sensors", f"delay_{g}", s.get(f"delay_{g}", base), nonneg=True)
    interpolate = s.get("interpolate", True)
    if not isinstance(interpolate, bool):
        raise ScenarioError(
            f"[sensors] interpolate = {toml_value(interpolate)}: must be true or false"
        )
    try:
        dl.plan(out, sc.dt, interpolate)
    except ValueError as e:
        raise ScenarioError("[sensors] " + str(e).removeprefix("sensors.")) from None
    return out


def reading_delays(sc: Scenario, ctrl) -> dict[str, float]:
    """The delays [s] at which the controller ``ctrl`` reads each group: the sensors'
    (:func:`delays`), with a fresher reading held to the age its design assumes
    (:meth:`Controller.reading_delays`). The rollout's delay line is built from these."""
    return ctrl.reading_delays(delays(sc), sc.dt)


def held_readings(sc: Scenario, ctrl) -> dict[str, dict[str, float]]:
    """group -> {"sensor_s": the sensor's delay, "read_s": the age the controller reads it at},
    for the groups :func:`reading_delays` holds back (metrics.json's and sensitivity.json's
    ``held_readings``)."""
    sensed, read = delays(sc), reading_delays(sc, ctrl)
    return {
        g: {"sensor_s": sensed[g], "read_s": read[g]} for g in dl.GROUPS if read[g] != sensed[g]
    }


def undercompensated(sc: Scenario, ctrl) -> dict[str, dict[str, float]]:
    """group -> {"sensor_s", "compensated_s"} where the sensor's delay exceeds what the
    controller's design spans (:meth:`Controller.compensated_delays`) by over half a step:
    possible only where [controller] sets ``design_delay_s``, ``delay_steps``,
    ``crane_delay_steps`` or ``taps_delay_s`` itself."""
    sensed = delays(sc)
    return {
        g: {"sensor_s": sensed[g], "compensated_s": tau}
        for g, tau in ctrl.compensated_delays(sc.dt).items()
        if sensed[g] > tau + 0.5 * sc.dt * (1 + 1e-9)
    }


def make_wave(sc: Scenario, key=None, check_only: bool = False, n_members: int | None = None):
    """The crane-tip wave for one member (or ``n_members`` stacked, from one key)."""
    w = sc.section("wave") or W1
    typ = w.get("type", "regular")
    if typ not in WAVE_KEYS:
        raise ScenarioError(f"[wave] type = {typ!r}: use one of {sorted(WAVE_KEYS)}")
    _check_keys("wave", w, WAVE_KEYS[typ])
    dtype = sc.dtype
    ramp_s = wave_ramp(sc)
    if typ == "regular":
        sine = _sine_wave(w, dtype)
        wave: wv.Wave = sine
        if ramp_s > 0:
            # from the section's numbers (checked by _sine_wave), not the wave's arrays, which
            # are traced where make_wave runs inside the tuner's jitted objective
            fastest = max(abs(float(om)) for om in w["omegas"])
            h = min(REGULAR_RAMP_NODE_DT, 0.25 / fastest) if fastest > 0 else REGULAR_RAMP_NODE_DT
            table = wv.sine_table(sine, sc.t_final, h, ramp_s)
            wave = jax.tree.map(lambda a: a.astype(dtype), table)
        if n_members:
            wave = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_members,) + a.shape), wave)
        return wave
    if typ == "record":
        path = w.get("path")
        if not isinstance(path, str):
            given = ": required" if path is None else f" = {toml_value(path)}: must be a file name"
            raise ScenarioError(f"[wave] path{given} for type = 'record' (a CSV with columns t, w)")
        p = sc.file(path)
        if not p.exists():
            # the path as resolved: a relative one is read from the scenario file's folder
            raise ScenarioError(f"[wave] path = '{path}': no such file ({p.resolve()})")
        try:
            with warnings.catch_warnings():  # an empty file: its warning, then an IndexError
                warnings.simplefilter("ignore", UserWarning)
                data = np.genfromtxt(p, delimiter=",", names=True)
            missing = [c for c in ("t", "w") if c not in (data.dtype.names or ())]
            if missing:
                with open(p, errors="replace") as fh:
                    first = fh.readline().strip()
                first = first if len(first) <= 60 else first[:57] + "..."
                raise ValueError(
                    f"no column named {' or '.join(missing)}: the first line, {first!r}, "
                    "must be a header naming them, such as t,w"
                )
            t, x = np.asarray(data["t"], float), np.asarray(data["w"], float)
        except (ValueError, KeyError, IndexError, OSError) as e:
            why = " ".join(str(e).split()) if not isinstance(e, IndexError) else "empty file"
            raise ScenarioError(
                f"[wave] path = '{path}': cannot read columns t, w ({why})"
            ) from None
        node_dt = w.get("node_dt")  # None: the record's shortest sample interval
        if node_dt is not None:
            node_dt = _num("wave", "node_dt", node_dt, positive=True)
        try:
            table = wv.record_table(t, x, node_dt, ramp_s)
        except ValueError as e:
            raise ScenarioError(f"[wave] {str(e).removeprefix('wave.')}") from None
        # the table's span from the record's times, not the table: make_wave also runs inside
        # a trace (the tuner's objective), where the table's spacing is not a number yet
        h, n_intervals = wv.record_span(t, node_dt)
        span = n_intervals * h  # wv.table_duration(table), known outside a trace too
        if span < sc.t_final + sc.dt:
            nodes = f" (its table at node_dt = {h:g} s covers {span:.4g} s)" if node_dt else ""
            raise ScenarioError(
                f"[wave] path = '{path}': record lasts {t[-1] - t[0]:.4g} s{nodes}, "
                f"shorter than the run reads: sim.t_final + sim.dt = {sc.t_final + sc.dt:.6g} s"
            )
        table = jax.tree.map(lambda a: a.astype(dtype), table)
        if n_members:
            table = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_members,) + a.shape), table)
        return table
    sea, grid, amp = synthesis(sc)
    if check_only:
        _check_cutoff(sc)
        return None
    if key is None:
        key = jax.random.key(int(w.get("seed", 0)))
    if n_members:
        return wv.synthesize_members(jax.random.split(key, n_members), sea, grid, amp)
    return wv.synthesize(key, sea, grid, amp)


def _sine_wave(w: dict, dtype=jnp.float64) -> wv.SineWave:
    """The sum of sines of a regular [wave] table (without its ramp)."""
    arrs = []
    for k in ("amplitudes", "omegas", "phases"):
        v = w.get(k, [0.0] if k == "phases" else None)
        if v is None:
            raise ScenarioError(f"[wave] {k}: required for type = 'regular'")
        if not isinstance(v, list) or not v:
            raise ScenarioError(
                f"[wave] {k} = {toml_value(v)}: must be a non-empty list of numbers"
            )
        arrs.append([_num("wave", k, x) for x in v])
    if len({len(a) for a in arrs}) != 1:
        raise ScenarioError("[wave] amplitudes, omegas, phases: must have the same length")
    return wv.sine_wave(arrs[0], arrs[1], arrs[2], dtype=dtype)


def eval_start(sc: Scenario) -> float:
    """``[sim] t_eval_start`` [s]: where the evaluation window starts (0, the default: the
    whole run). Runs that start later count the start-up's metrics too (``build(startup=)``)."""
    return _num("sim", "t_eval_start", sc.section("sim").get("t_eval_start", 0.0), nonneg=True)


def nothing_drawn(sc: Scenario) -> str | None:
    """Why every member of an ensemble of ``sc`` is the same run (a regular wave or a record,
    with no sensor noise), as a note's opening; None when each member draws its own (an
    irregular sea's phases, sensor noise)."""
    typ = sc.section("wave").get("type", "regular")
    sens = sc.section("sensors")
    if typ not in ("regular", "record") or any(
        float(sens.get(f"noise_{g}", 0.0)) > 0 for g in dl.GROUPS
    ):
        return None
    return f"[wave] type = {typ!r} and no sensor noise"


def has_startup(sc: Scenario) -> bool:
    """Whether the window starts after t = 0, leaving a start-up whose metrics are counted
    apart (``build(startup=has_startup(sc))``, ``metrics.STARTUP_SLACK``)."""
    return eval_start(sc) > 0


def wave_ramp(sc: Scenario) -> float:
    """``[wave] ramp_s``: the build-up over which the crane tip's motion grows from rest
    (:func:`ahc_jax.waves.build_up`; 0, the default, starts it at full height)."""
    ramp = _num("wave", "ramp_s", sc.section("wave").get("ramp_s", 0.0), nonneg=True)
    if ramp > sc.t_final:
        raise ScenarioError(
            f"[wave] ramp_s = {ramp:g}: longer than sim.t_final = {sc.t_final:g} (the sea "
            "would never reach its height)"
        )
    return ramp


#: the [wave] keys a sea state of a mixture may set (the synthesis grid stays the scenario's)
SEA_STATE_KEYS = {"hs", "tp", "gamma", "rao"}


def sea_mixture(sc: Scenario, states, where: str) -> wv.SeaState:
    """The sea states ``states`` (a list of tables, each overriding [wave]'s hs, tp, gamma or
    rao) stacked on a leading axis: an ensemble drawn from a mix of seas (:func:`mixture_wave`).
    ``where`` names the setting in the errors (e.g. "[tune] sea_states")."""
    typ = sc.section("wave").get("type", "regular")
    if typ not in ("jonswap", "pm"):
        raise ScenarioError(f"{where}: needs an irregular [wave] (jonswap or pm), not {typ!r}")

    def one(st):
        scn1 = sc.with_overrides(wave=st)
        _check_cutoff(scn1)
        return sea_state(scn1)

    return _mixture(where, states, sorted(SEA_STATE_KEYS), "{tp = 6.0}", "sea state", one)


def _mixture(where: str, tables, allowed, example: str, what: str, make):
    """``make(table)`` for each table of a mix (``[tune] sea_states``, ``plants``), stacked on a
    leading axis (:func:`_mixture_list`)."""
    made = _mixture_list(where, tables, allowed, example, what, make)
    return jax.tree.map(lambda *a: jnp.stack(a), *made)


def _mixture_list(where: str, tables, allowed, example: str, what: str, make) -> list:
    """``make(table)`` for each table of a mix; a table that is not one, has a key outside
    ``allowed``, or that ``make`` refuses is named in one line (``where[i]``)."""
    if not isinstance(tables, list) or not tables:
        raise ScenarioError(f"{where} = {toml_value(tables)}: must be a non-empty list of tables")
    made = []
    for i, table in enumerate(tables):
        if not isinstance(table, dict):
            raise ScenarioError(
                f"{where}[{i}] = {toml_value(table)}: must be a table, e.g. {example}"
            )
        bad = sorted(set(table) - set(allowed))
        if bad:
            raise ScenarioError(
                f"{where}[{i}]: unknown key {bad[0]!r} (a {what} sets {', '.join(allowed)})"
            )
        try:
            made.append(make(table))
        except ScenarioError as e:
            raise ScenarioError(f"{where}[{i}]: {e}") from None
    return made


#: the [sensors] keys a true delay of ``[tune] delays`` sets
DELAY_KEYS = ("delay",) + tuple(f"delay_{g}" for g in dl.GROUPS)
#: the name under which ``ahc sensitivity --params`` and ``[tune] plant_margins`` take the
#: readings' delay beside the plant parameters
DELAY = "delay"


def delay_mixture(sc: Scenario, ctrl, variants, where: str, **spec_options) -> list:
    """The true delays ``variants`` (a list of tables, each overriding [sensors]'
    :data:`DELAY_KEYS`) as the delay lines the controller ``ctrl`` (built from ``sc``, its
    design kept: a delay it does not know) reads them through: [(SimSpec, SensorParams)], one
    per table, ``spec_options`` as :func:`build` takes them (record, smooth_max, startup)."""

    def one(v):
        true = sc.with_overrides(sensors=v)
        return delay_line(true, ctrl, reading_delays(true, ctrl), **spec_options)

    return _mixture_list(where, variants, DELAY_KEYS, "{delay = 1.2}", "true delay", one)


def mixture_wave(sc: Scenario, seas: wv.SeaState, key, n_members: int):
    """``n_members`` crane-tip waves from one key, member m in sea state m mod S of ``seas``
    (:func:`sea_mixture`) with the phases member m has in an ensemble of one sea state: with
    S = 1 the ensemble :func:`make_wave` draws (traceable)."""
    _, grid, amp = synthesis(sc)
    which, _ = mixture_index(n_members, int(seas.hs.shape[0]), 1)
    per_member = jax.tree.map(lambda a: a[which], seas)
    return wv.synthesize_members(jax.random.split(key, n_members), per_member, grid, amp)


def plant_mixture(sc: Scenario, variants, where: str) -> pl.PlantParams:
    """The true plants ``variants`` (a list of tables, each overriding parameters of [plant],
    SPEC §2 names) stacked on a leading axis: an ensemble over the plant's uncertainty, whose
    controller keeps the scenario's model ([model], else [plant]). ``where`` names the setting
    in the errors (e.g. "[tune] plants")."""

    def one(v):
        return pl.make_params("thesis", sc.dtype, **plant_values(sc.with_overrides(plant=v)))

    return _mixture(where, variants, pl.PARAM_NAMES, "{winch_gain = 0.9}", "plant", one)


def check_plant_name(where: str, name) -> None:
    """Refuses, in one line naming ``where``, a name that is not a plant parameter."""
    if name not in pl.PARAM_NAMES:
        raise ScenarioError(
            f"{where}: {name!r} is not a plant parameter (use {', '.join(pl.PARAM_NAMES)})"
        )


def plant_spread(spread, where: str) -> tuple:
    """A plant spread (``[sweep] plant_spread``, ``[tune] plant_spread``) validated: a table of
    plant parameters and relative half-widths in [0, 1), as ((name, s), ...) for
    :func:`ahc_jax.plant.drawn`; ``where`` names the setting in the errors."""
    if not isinstance(spread, dict):
        raise ScenarioError(
            f"{where} = {spread!r}: a table of plant parameters and relative half-widths, "
            "e.g. { winch_gain = 0.1 }"
        )
    section, _, setting = where.strip("[").partition("] ")  # "[tune] plant_spread"
    out = []
    for name, v in spread.items():
        check_plant_name(where, name)
        v = _num(section, f"{setting}.{name}", v, nonneg=True)
        if not v < 1:
            raise ScenarioError(f"{where}.{name} = {v}: a relative half-width must be below 1")
        out.append((name, v))
    return tuple(out)


def mixture_index(n_members: int, n_seas: int, n_plants: int):
    """(sea state, plant) of each of ``n_members`` members of a mixed ensemble: member m is in
    sea state m mod S and plant (m div S) mod P, so that every S·P members hold each pair once."""
    m = np.arange(n_members)
    return m % n_seas, (m // n_seas) % n_plants


def synthesis(sc: Scenario) -> tuple[wv.SeaState, wv.SynthesisGrid, str]:
    """(sea state, synthesis grid, amplitude model) of an irregular [wave]."""
    w = sc.section("wave")
    sea = sea_state(sc)
    amp = w.get("amplitudes", "random_phase")
    if amp not in ("random_phase", "rayleigh"):
        raise ScenarioError(f"[wave] amplitudes = {amp!r}: use 'random_phase' or 'rayleigh'")
    omega_max = _num("wave", "omega_max", w.get("omega_max", 6.0), positive=True)
    node_dt = _num("wave", "node_dt", w.get("node_dt", 0.05), positive=True)
    if omega_max >= math.pi / node_dt:
        raise ScenarioError(
            f"[wave] omega_max = {omega_max:g}: at or above the node grid's Nyquist frequency "
            f"π / node_dt = {math.pi / node_dt:.4g} rad/s (lower it or node_dt)"
        )
    return sea, wv.synthesis_grid(sc.t_final, omega_max, node_dt, wave_ramp(sc)), amp


def _check_cutoff(sc: Scenario) -> None:
    """Refuse an irregular sea whose synthesis would cut off more than ``MAX_VARIANCE_CUT`` of
    the crane tip's variance above ``omega_max`` (run once, when the scenario is validated)."""
    w = sc.section("wave")
    omega_max = float(w.get("omega_max", 6.0))
    lost = wv.variance_above(sea_state(sc), omega_max)
    if lost > MAX_VARIANCE_CUT:
        tp = float(w.get("tp", 9.0))
        raise ScenarioError(
            f"[wave] omega_max = {omega_max:g}: the synthesis would leave out "
            f"{100 * lost:.3g} % of the crane tip's variance (Tp = {tp:g} s peaks at "
            f"{2 * math.pi / tp:.3g} rad/s); raise omega_max"
        )


def sea_state(sc: Scenario) -> wv.SeaState:
    w = sc.section("wave")
    typ = w.get("type")
    hs = _num("wave", "hs", w.get("hs", 3.0), positive=True)
    tp = _num("wave", "tp", w.get("tp", 9.0), positive=True)
    gamma = _gamma("wave", w.get("gamma", "dnv")) if typ == "jonswap" else 1.0
    if gamma == "dnv":
        gamma = None
    rao = w.get("rao")
    if rao is not None:
        if not isinstance(rao, dict):
            raise ScenarioError("[wave] rao: must be a table {omega_n = ..., zeta = ...}")
        extra = sorted(set(rao) - {"omega_n", "zeta"})
        if extra:
            raise ScenarioError(
                f"[wave] rao: unknown key {extra[0]!r} (a heave RAO has omega_n, zeta)"
            )
        rao = (
            _num("wave", "rao.omega_n", rao.get("omega_n", 0.8), positive=True),
            _num("wave", "rao.zeta", rao.get("zeta", 0.2), positive=True),
        )
    return wv.sea_state(hs, tp, gamma, rao, dtype=sc.dtype)


def control_every(sc: Scenario) -> int:
    """Simulation steps per controller update: ``[sim] control_period`` / dt (validated)."""
    period = _num(
        "sim", "control_period", sc.section("sim").get("control_period", sc.dt), positive=True
    )
    every = int(round(period / sc.dt))
    if abs(every * sc.dt - period) > 1e-9 or every < 1:
        raise ScenarioError(f"[sim] control_period = {period}: must be a multiple of dt = {sc.dt}")
    return every


def _design_sea(sc: Scenario, what: str, instead: str = ""):
    """The sea state a predictor is designed for: the spectrum of [wave], or a regular wave's
    lines (``what`` names the setting that asks, ``instead`` an alternative, for the error)."""
    typ = sc.section("wave").get("type", "regular")
    sea: wv.SeaState | tuple
    if typ in ("jonswap", "pm"):
        sea = sea_state(sc)
    elif typ == "regular":
        wave = _sine_wave(sc.section("wave") or W1)
        sea = (np.asarray(wave.amplitudes), np.asarray(wave.omegas))
    else:
        raise ScenarioError(
            f"[controller] {what}: needs a design spectrum, and [wave] type = {typ!r} has none "
            f"(use jonswap, pm or regular{instead})"
        )
    return sea


def design(sc: Scenario) -> Design:
    """What the scenario's controller is designed for (:meth:`Controller.designed`)."""
    return Design(
        dt=sc.dt,
        delays=delays(sc),
        omega_max=float(sc.section("wave").get("omega_max", 6.0)),
        sea_state=lambda what, instead: _design_sea(sc, what, instead),
    )


def _controller_call(fn, *args):
    """``fn(*args)``, a controller's own ValueError or TypeError as one [controller] line."""
    try:
        return fn(*args)
    except ScenarioError:
        raise
    except (ValueError, TypeError) as e:
        raise ScenarioError(f"[controller] {str(e).removeprefix('controller.')}") from None


def with_controller_type(sc: Scenario, typ: str | None) -> Scenario:
    """``sc`` with the [controller] that :func:`make_controller` builds under the override
    ``typ`` (``ahc simulate --controller``): another type than the section's starts it afresh,
    so that what a run records is what it ran; None or the section's own type: ``sc``."""
    if typ is None or typ == sc.section("controller").get("type", "none"):
        return sc
    table = kept_module(sc.raw.get("controller", {})) | {"type": typ}
    return Scenario(sc.name, {**sc.raw, "controller": table}, sc.base_dir)


#: the modules :func:`import_module` imported, by resolved file or module name
_IMPORTED: set[str] = set()


def import_module(sc: Scenario, table: dict | None = None, where: str = "[controller]") -> None:
    """Import the [controller] ``module`` (once per process), which registers control laws of
    the user's own (``REGISTRY[cls.name] = cls``): a ``.py`` file (a relative path read from
    the scenario's folder; the file's own folder is on the import path while it runs, as a
    script's is), or a dotted module name on the Python path. Then ``type`` may name those
    laws in a fresh ``ahc`` command, and a ``tuned.toml`` keeps the module (rebased to its
    folder). ``table``: another controller table's module instead (a [sweep] controllers
    entry's, named by ``where`` in errors). A module that cannot be imported is one line
    naming it."""
    import hashlib
    import importlib
    import importlib.util
    import sys

    # the expanded table: a gain set read from a file (tuned = FILE.toml) brings its module
    name = (sc.section("controller") if table is None else table).get(MODULE)
    if name is None:
        return
    where = f"{where} {MODULE} = {toml_value(name)}"
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{where}: must be a .py file or a module name")
    path = sc.file(name).resolve() if name.endswith(".py") else None
    ident = str(path) if path else name
    if ident in _IMPORTED:
        return
    try:
        if path is None:
            module = importlib.import_module(name)
        elif not path.is_file():
            raise ScenarioError(f"{where}: no such file ({path})")
        else:
            # its own name (two files of one name in two folders are two modules), in
            # sys.modules before it runs: dataclasses look their module up there
            tag = hashlib.sha256(ident.encode()).hexdigest()[:8]
            spec = importlib.util.spec_from_file_location(f"ahc_user_{path.stem}_{tag}", path)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = module
            folder = str(path.parent)
            sys.path.insert(0, folder)  # its own folder, as for a script's: its siblings
            try:
                spec.loader.exec_module(module)
            except BaseException:
                del sys.modules[spec.name]
                raise
            finally:
                if folder in sys.path:
                    sys.path.remove(folder)
    except ScenarioError:
        raise
    except Exception as e:  # the user's code: whatever it raises, one line naming the module
        why = " ".join(f"{type(e).__name__}: {e}".split())
        raise ScenarioError(f"{where}: importing it failed ({why})") from None
    _IMPORTED.add(ident)
    source = getattr(module, "__file__", None)  # what ran, for every output's meta
    if source and Path(source).is_file():
        sha = hashlib.sha256(Path(source).read_bytes()).hexdigest()
        USER_MODULES[name] = {"file": str(Path(source).resolve()), "sha256": sha}


def _check_taps_delay(value, typ: str, static_names: set, c: dict) -> None:
    where = f"[controller] {TAPS_DELAY} = {toml_value(value)}"
    if "crane_delay_steps" not in static_names:
        raise ScenarioError(f"{where}: type = {typ!r} has no FIR taps")
    if "crane_delay_steps" in c:
        raise ScenarioError(f"{where}: crane_delay_steps sets the same delay (give one)")
    _check_seconds(where, value)


def _check_seconds(where: str, value) -> None:
    """Refuses, in one line naming ``where`` (e.g. "[controller] taps_delay_s = 1.0"), a value
    that is not a finite number of seconds >= 0."""
    if _holds_bool(value) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{where}: must be a number (s)")
    if not (math.isfinite(value) and value >= 0):
        raise ScenarioError(f"{where}: must be >= 0 (s)")


def make_controller(sc: Scenario, override: str | None = None):
    """(controller, params) from [controller]: ``type``, static options, and params leaves."""
    import_module(sc)  # a law of the user's own registers itself
    # another type than the section's starts it afresh: the section's gains would not fit
    c = with_controller_type(sc, override).section("controller")
    typ = c.pop("type", "none")
    module = c.pop(MODULE, None)
    taps_delay = c.pop(TAPS_DELAY, None)
    design_delay = c.pop(DESIGN_DELAY, None)
    if typ not in REGISTRY:
        own = (
            f"; {MODULE} = {toml_value(module)} registers none of that name"
            if module
            else f"; a law of your own: {MODULE} = 'its_file.py'"
        )
        raise ScenarioError(
            f"[controller] type = {typ!r}: unknown (use one of {sorted(REGISTRY)}{own})"
        )
    cls = REGISTRY[typ]
    static_names = {f.name for f in dataclasses.fields(cls)}
    param_names = set(cls.Params._fields)
    try:
        c = leaf_names(c, param_names, "[controller]")
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    allowed = (static_names - set(cls.design_fields) - {"control_every"}) | param_names
    try:
        _check_keys("controller", c, allowed | {"type"})
    except ScenarioError as e:
        # a key of another type's (lam on type = "none") is named with the type's own keys,
        # a near miss with its hint alone
        keys = f" (its keys: {', '.join(sorted(allowed)) or 'none'})"
        keys = "" if "did you mean" in str(e) else keys
        raise ScenarioError(f"{e} for type = {typ!r}{keys}") from None
    static = {k: v for k, v in c.items() if k in static_names}
    dsg = design(sc)
    if design_delay is not None:  # the design's delay on every channel, not [sensors]'
        _check_seconds(f"[controller] {DESIGN_DELAY} = {toml_value(design_delay)}", design_delay)
        dsg = dataclasses.replace(dsg, delays={g: float(design_delay) for g in dl.GROUPS})
    d = dsg.delays
    if (
        "delay_steps" in static_names
        and static.get("predict", "none") != "none"
        and "delay_steps" not in c
    ):
        # the predictor spans the delay of the state channels (rope / winch)
        static["delay_steps"] = int(round(max(d["rope"], d["winch"]) / sc.dt))
    if taps_delay is not None:
        _check_taps_delay(taps_delay, typ, static_names, c)
    if "crane_delay_steps" in static_names and "crane_delay_steps" not in c:
        tau = d["crane"] if taps_delay is None else float(taps_delay)
        static["crane_delay_steps"] = int(round(tau / sc.dt))
    if "control_every" in static_names:
        static["control_every"] = control_every(sc)
        every, steps = static["control_every"], static.get("delay_steps", 0)
        if "delay_steps" not in c and steps % every:  # derived above: name where it came from
            src = (
                f"[controller] {DESIGN_DELAY} = {toml_value(design_delay)}"
                if design_delay is not None
                else f"[sensors]: the rope and winch readings' delay, {steps * sc.dt:g} s,"
            )
            raise ScenarioError(
                f"{src} is what predict = {static['predict']!r} compensates, and must be a "
                f"whole number of [sim] control_period = {every * sc.dt:g} s ({every} steps)"
            )
    u_max = sc.section("plant").get("max_winch_speed")
    if "u_limit" in static_names and "u_limit" not in c and u_max is not None:
        static["u_limit"] = float(u_max)  # the controller knows its actuator's limit
    rate = sc.section("sensors").get("rate_limit")
    if "rate_limit" in static_names and "rate_limit" not in c and rate is not None:
        static["rate_limit"] = float(rate)  # ... and its slew limit
    ctrl = _controller_call(lambda: cls(**static).designed(dsg))
    if design_delay is not None and design_delay > 0 and not ctrl.compensated_delays(sc.dt):
        what = f"predict = {ctrl.predict!r}" if hasattr(ctrl, "predict") else f"type = {typ!r}"
        raise ScenarioError(
            f"[controller] {DESIGN_DELAY} = {toml_value(design_delay)}: {what} compensates no delay"
        )
    if taps_delay is not None and not getattr(ctrl, "n_taps", 0):
        raise ScenarioError(
            f"[controller] {TAPS_DELAY} = {toml_value(taps_delay)}: this law has no FIR taps "
            "(type = 'fir', or predict = 'fir')"
        )
    # the defaults are designed on what the controller knows: its model of the plant
    plant = model_params(sc) or pl.make_params("thesis", sc.dtype, **plant_values(sc))
    params = ctrl.default_params(plant, sc.dt)
    updates = {}
    for k in param_names & set(c):
        v = _controller_call(ctrl.design_value, k, c[k], dsg)
        ref = np.asarray(getattr(params, k))
        shown = toml_value(v.tolist() if isinstance(v, np.ndarray) else v)
        try:
            if _holds_bool(v):  # NumPy would read true as 1.0
                raise ValueError
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError(f"[controller] {k} = {shown}: must be a number") from None
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(f"[controller] {k} = {shown}: must be finite")
        if ref.ndim == 0 and arr.ndim != 0:
            raise ScenarioError(f"[controller] {k} = {shown}: must be a number")
        if ref.ndim > 0 and arr.shape != ref.shape:
            raise ScenarioError(
                f"[controller] {k}: must be an array of shape {list(ref.shape)} for this "
                f"controller (got {list(arr.shape)})"
            )
        lo, hi = transform_domain(ctrl.transforms().get(k, "log"))
        if np.any((arr < lo) | (arr > hi)):
            raise ScenarioError(
                f"[controller] {k} = {arr.tolist()!r}: must be {domain_text(lo, hi)}"
            )
        updates[k] = jnp.asarray(arr, sc.dtype)
    return ctrl, params._replace(**updates)


@dataclass
class Built:
    """Everything a rollout takes, built from a scenario."""

    controller: Any
    spec: ro.SimSpec
    plant: pl.PlantParams
    ctrl_params: Any
    wave: Any
    sensors: ro.SensorParams
    window: mt.Window
    key: Any
    # the controller's model of the plant ([model]); None: the plant itself
    model: pl.PlantParams | None = None

    @property
    def controller_model(self) -> pl.PlantParams:
        """The plant as the controller knows it: [model], else [plant]."""
        return self.plant if self.model is None else self.model

    def args(self):
        """The arguments of ``ro.simulate`` (and of an ensemble's), in its order."""
        return (
            self.controller,
            self.spec,
            self.plant,
            self.ctrl_params,
            self.wave,
            self.sensors,
            self.window,
            self.key,
            self.model,
        )


def delay_line(
    sc: Scenario,
    ctrl,
    read: dict[str, float],
    record: bool = True,
    smooth_max: bool = False,
    startup: bool = False,
) -> tuple[ro.SimSpec, ro.SensorParams]:
    """(SimSpec, SensorParams) of the scenario's run with the controller ``ctrl`` reading each
    group at the delay ``read`` gives (:func:`reading_delays`)."""
    sim = sc.section("sim")
    sens = sc.section("sensors")
    u_max = sc.section("plant").get("max_winch_speed", math.inf)
    rate = sens.get("rate_limit", math.inf)
    noise_std = np.zeros(dl.N_SIGNALS)
    for gi, g in enumerate(dl.GROUPS):
        for i in range(dl.N_SIGNALS):
            if dl.SIGNAL_GROUP[i] == gi:
                noise_std[i] = float(sens.get(f"noise_{g}", 0.0))
    spec, frac = ro.make_spec(
        sc.dt,
        sc.t_final,
        read,
        bool(sens.get("interpolate", True)),
        max_block=int(sim.get("block", 1000)),
        adjoint=str(sim.get("adjoint", "same")),
        rope_model=rope_model(sc),
        noise=bool(np.any(noise_std > 0)),
        record=record,
        control_every=control_every(sc),
        limits=bool(math.isfinite(u_max) or math.isfinite(rate)),
        rate_limited=bool(math.isfinite(rate)),
        smooth_max=smooth_max,
        startup=startup,
    )
    return spec, ro.sensor_params(frac, noise_std, u_max, rate, sc.dtype)


def build(
    sc: Scenario,
    controller: str | None = None,
    record: bool = True,
    n_members=None,
    key=None,
    smooth_max: bool = False,
    startup: bool = False,
) -> Built:
    dtype = sc.dtype
    sim = sc.section("sim")
    plant = pl.make_params("thesis", dtype, **plant_values(sc))
    ctrl, cp = make_controller(sc, controller)
    spec, sensors = delay_line(sc, ctrl, reading_delays(sc, ctrl), record, smooth_max, startup)
    win = mt.window(
        sim.get("t_eval_start", 0.0),
        sim.get("t_eval_end", math.inf),
        sim.get("softmax_temp", 1e-3),
        dtype,
    )
    seed = int(sc.section("wave").get("seed", 0))
    base_key = jax.random.key(seed) if key is None else key
    wave = make_wave(sc, base_key, n_members=n_members)
    noise_key = jax.random.fold_in(base_key, 1)
    if n_members:
        noise_key = jax.random.split(noise_key, n_members)
    return Built(ctrl, spec, plant, cp, wave, sensors, win, noise_key, model_params(sc))
