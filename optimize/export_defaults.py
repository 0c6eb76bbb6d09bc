"""Write tuned gain sets into the package defaults (``ahc_jax/defaults/tuned.toml``), which
``ahc reproduce`` uses for its "-tuned-" cases::

    python -m optimize.export_defaults NAME=DIR [NAME=DIR ...]

DIR is an ``ahc tune`` output directory; its ``result.json`` gives the gains and the figures
recorded beside them (config, steps, seeds, held-out losses from the poor start, with the
package defaults and tuned).
"""

from __future__ import annotations

import json
import sys
from importlib import resources
from pathlib import Path

from ahc_jax import outputs as io
from ahc_jax import scenario as scn


def entry(result_dir: Path) -> dict:
    r = json.loads((Path(result_dir) / "result.json").read_text())
    cfg = r["meta"]["config"]
    sc = scn.Scenario("x", cfg)
    ctrl = {k: v for k, v in sc.section("controller").items()}
    ctrl.update(r["params"])
    if "taps" in r["params"]:  # the delay the tuned taps predict over
        ctrl.update(scn.pinned_taps_delay(sc, scn.make_controller(sc)[0], r["params"]))
    plant = {k: v for k, v in sc.section("plant").items() if k != "preset"}
    mix = {k: r[k] for k in ("sea_states", "plants", "plant_spread", "delays") if r.get(k)}
    return {
        "config": r["meta"]["command"].split("tune", 1)[-1].split("--out")[0].strip(),
        # the seas and true plants its ensembles were drawn from (else the config's [wave]
        # and [plant])
        **mix,
        "steps": r["steps"],
        "seed": r["seeds"]["train"],
        "heldout_seed": r["seeds"]["heldout"],
        "loss": r["loss"],
        "weights": dict(r.get("weights") or {}),
        "heldout_initial_loss": r["heldout_initial_loss"],
        "heldout_package_default_loss": r["heldout_package_default_loss"],
        "heldout_final_loss": r["heldout_final_loss"],
        "created": r["meta"]["created"],
        "controller": ctrl,
        "plant": plant,
    }


def main(argv=None) -> int:
    pairs = [a.split("=", 1) for a in (argv if argv is not None else sys.argv[1:])]
    path = Path(str(resources.files("ahc_jax.defaults").joinpath("tuned.toml")))
    import tomllib

    current = tomllib.loads(path.read_text()) if path.exists() else {}
    for name, d in pairs:
        current[name] = entry(Path(d))
    write(path, current)
    return 0


def write(path: Path, current: dict) -> None:
    """Writes the gain sets ``current`` (by name, as :func:`entry` gives them) to ``path``."""
    text = "# Gain sets found by `ahc tune` (see optimize/export_defaults.py); used by ahc reproduce.\n"
    for name, e in current.items():
        flat = {k: v for k, v in e.items() if not isinstance(v, dict)}
        text += io.toml_dumps({name: flat})
        for sub in ("controller", "plant", "weights"):
            if sub in e:  # (weights: recorded since 2026-12-23)
                text += io.toml_dumps({f"{name}.{sub}": e[sub]})
    io.write_text(path, text)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
