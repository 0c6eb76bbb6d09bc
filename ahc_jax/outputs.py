"""Writing results: self-describing (config, seeds, package versions) and atomic (a file is
written to a temporary name and renamed, so a failed run never leaves a half-written file or
clobbers a good one)."""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import shlex
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("ahc-jax", "jax", "jaxlib", "optax", "numpy", "matplotlib"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


#: the control-law modules of the user's own this process imported ([controller] module,
#: :func:`ahc_jax.scenario.import_module`): the name as given -> the file and its sha256 (a
#: dotted module: its file, where it has one)
USER_MODULES: dict[str, dict[str, str]] = {}
#: the gain sets read from files this process expanded ([controller] ``tuned = FILE.toml``,
#: :func:`ahc_jax.scenario.expand_tuned`): the resolved file -> its sha256 and the table read
GAIN_FILES: dict[str, dict[str, Any]] = {}


def meta(config: dict[str, Any] | None = None, **extra) -> dict[str, Any]:
    """What every result file records: when, the command, the configuration, package
    versions, the device, the shipped gain sets the configuration names (their gains and
    provenance as they were when it ran: ``tuned.toml`` can be regenerated later), the gain
    sets read from files (``gain_files``: each file's sha256 and [controller] table), and the
    user's control-law modules imported (``controller_modules``: each file's sha256)."""
    import jax

    from .defaults import used_by

    sets = used_by(config or {})
    return {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": shlex.join(sys.argv),  # quoted: it can be pasted back into a shell
        "config": config or {},
        "versions": versions(),
        "device": str(jax.devices()[0]),
        **({"gain_sets": sets} if sets else {}),
        **({"gain_files": dict(GAIN_FILES)} if GAIN_FILES else {}),
        **({"controller_modules": dict(USER_MODULES)} if USER_MODULES else {}),
        **extra,
    }


def _atomic_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def to_jsonable(x):
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") or isinstance(x, np.generic):
        a = np.asarray(x)
        if a.ndim == 0:
            v = a.item()
            return None if isinstance(v, float) and not np.isfinite(v) else v
        return to_jsonable(a.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: Path, obj) -> None:
    _atomic_bytes(Path(path), (json.dumps(to_jsonable(obj), indent=2) + "\n").encode())


def write_text(path: Path, text: str) -> None:
    _atomic_bytes(Path(path), text.encode())


def write_csv(path: Path, columns, rows) -> None:
    """``rows`` (dicts keyed by ``columns``) as a CSV with a header, floats to 6 digits,
    written atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns))
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    write_text(path, buf.getvalue())


def write_npz(path: Path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    _atomic_bytes(Path(path), buf.getvalue())


def save_figure(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=110, bbox_inches="tight")
    _atomic_bytes(Path(path), buf.getvalue())


def percent(fraction: float) -> str:
    """A fraction as a percentage for a note, without the rounding that would hide what it
    says: one decimal, but two significant digits below 0.1 % (a rope slack for 3 samples of
    3.6e6 is "8.3e-05", not "0.0") and three decimals just under 100 %."""
    v = 100 * float(fraction)
    if 0 < v < 0.1:
        return f"{v:.2g}"
    if 99.9 < v < 100:
        return f"{v:.3f}"
    return f"{v:.1f}"


def toml_value(v, literal: bool = True) -> str:
    """``v`` as TOML writes it (``true``, ``'text'``, ``[1.0, false]``, ``{ a = 1 }``): the
    values error messages quote back to a user. ``literal``: a string as a literal string
    ('text') where it holds no quote or newline, else (and for scenario files) a basic one."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        plain = literal and not any(c in v for c in "'\n\r")
        return f"'{v}'" if plain else json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(x, literal)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x, literal) for x in v) + "]"
    if isinstance(v, float):
        return repr(v) if np.isfinite(v) else ("nan" if np.isnan(v) else "inf" if v > 0 else "-inf")
    return str(v)


def toml_dumps(d: dict) -> str:
    """Minimal TOML writer for scenario dicts (tables of scalars, lists and inline tables)."""
    lines = []
    for sec, body in d.items():
        if not isinstance(body, dict):
            continue
        lines.append(f"[{sec}]")
        lines += [f"{k} = {toml_value(v, literal=False)}" for k, v in body.items()]
        lines.append("")
    return "\n".join(lines)
