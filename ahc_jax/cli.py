"""The `ahc` command line (SPEC §9)."""

from __future__ import annotations

import argparse
import importlib
import math
import re
import sys
from pathlib import Path

#: each subcommand's module (imported when run: `ahc simulate` does not import the tuner)
COMMANDS = {
    "simulate": "ahc_jax.simulate_cmd",
    "bench": "ahc_jax.bench",
    "tune": "optimize.tune",
    "sweep": "sweeps.sweep",
    "sensitivity": "sweeps.sensitivity",
    "reproduce": "ahc_jax.reproduce",
}


#: what each command's memory grows with, named when XLA cannot allocate what a run needs
MEMORY_KNOBS = {
    "simulate": "a shorter [sim] t_final or a larger dt",
    "bench": "a smaller --n-traj or a shorter --t-final",
    "tune": "fewer [tune] n_members (or heldout_members) or a shorter [sim] t_final",
    "sweep": "a smaller [sweep] chunk or a shorter [sim] t_final",
    "sensitivity": "a smaller --chunk (or fewer --n-members) or a shorter [sim] t_final",
    "reproduce": "a machine with more memory",
}


def out_of_memory(cmd: str, e: BaseException) -> str | None:
    """XLA's failed allocation as one line naming what to lower (None: another error)."""
    jax = sys.modules.get("jax")  # not imported yet: not one of its errors
    text = str(e)
    if jax is None or not isinstance(e, jax.errors.JaxRuntimeError):
        return None
    if not re.search("RESOURCE_EXHAUSTED|out of memory", text, re.IGNORECASE):
        return None
    from .host import physical_memory

    asked = re.search(r"allocating (\d+) bytes", text)
    size = f" for {int(asked.group(1)) / 2**30:.3g} GiB" if asked else ""
    memory = physical_memory()
    has = f" (this machine has {memory / 2**30:.3g} GiB)" if memory else ""
    return f"out of memory: the run asked{size}{has}; use {MEMORY_KNOBS[cmd]}"


def _version_line() -> str:
    """``ahc --version``: the versions :func:`ahc_jax.outputs.versions` records in outputs."""
    from .outputs import versions

    v = versions()
    rest = ", ".join(f"{k} {v[k]}" for k in ("jax", "jaxlib", "optax", "numpy", "python"))
    return f"ahc-jax {v['ahc-jax']} ({rest})"


class _Version(argparse.Action):
    """``--version``: :func:`_version_line` on one line (argparse's own action wraps it)."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(_version_line())  # on stdout, as argparse's own --version
        parser.exit(0)


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, like every other bad input (SPEC §9)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _at_least(lo, kind=float, strict=False):
    """An argparse type: a number of ``kind`` >= lo (> lo if ``strict``)."""

    def check(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r}: not a{'n integer' if kind is int else ' number'}"
            ) from None
        if not math.isfinite(v) or not (v > lo if strict else v >= lo):
            raise argparse.ArgumentTypeError(
                f"{text}: must be finite and {'>' if strict else '>='} {lo:g}"
            )
        return v

    return check


OUT = "output directory (default %(default)s)"


def _settable(p: argparse.ArgumentParser) -> None:
    """``--set SECTION.KEY=VALUE``, repeatable: a scenario key set on the command line, on top
    of the file (scenario.with_settings); every output records the merged scenario."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="set a scenario key on top of the file, e.g. --set tune.seed=1 --set wave.hs=2.5 "
        "(VALUE as in TOML; a bare word is a string); repeatable",
    )
    p.add_argument(
        "--unset",
        action="append",
        dest="set",  # one list: the --sets and --unsets apply in the order given
        type=_unset,
        metavar="SECTION.KEY",
        help="remove a key (or a section) the file sets, e.g. --unset tune.baseline "
        "--unset controller.lam (its default then); repeatable, in turn with the --sets",
    )


def _unset(text: str):
    from .scenario import Unset

    return Unset(text)


def _builtin() -> str:
    from .scenario import BUILTIN

    return f"({', '.join(BUILTIN)})"


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ahc", description="Active heave compensation simulator (JAX)")
    p.add_argument(
        "--version",
        action=_Version,
        nargs=0,
        help="the package's version and those it runs on, as every output records them",
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("simulate", help="simulate one scenario (TOML file or built-in name)")
    s.add_argument("scenario", help=f"a scenario TOML file or a built-in name {_builtin()}")
    s.add_argument(
        "--controller",
        default=None,
        help="override [controller] type (a fresh [controller] of that type; --set "
        "controller.KEY=VALUE then sets its keys)",
    )
    s.add_argument("--out", default="out/simulate", help=OUT)
    _settable(s)

    b = sub.add_parser("bench", help="throughput against a vectorised NumPy baseline")
    b.add_argument("--json", action="store_true", help="print the result as JSON on the last line")
    b.add_argument("--n-traj", type=_at_least(1, int), default=1024, help="members (default 1024)")
    b.add_argument(
        "--t-final", type=_at_least(0.0, strict=True), default=10.0, help="s (default 10)"
    )
    b.add_argument("--controller", default="pd", choices=["pd"], help="the workload's law")
    b.add_argument(
        "--delay", type=_at_least(0.0), default=1.0, help="s on the PD's channels (default 1)"
    )
    b.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    b.add_argument("--no-gradient", action="store_true", help="skip the gradient timing")
    b.add_argument(
        "--devices",
        type=_at_least(1, int),
        default=2,
        help="host devices for the sharding speed-up (1: skip)",
    )

    t = sub.add_parser("tune", help="tune controller parameters by gradient descent ([tune])")
    t.add_argument("config", help="scenario TOML with a [tune] section")
    t.add_argument("--out", default="out/tune", help=OUT)
    t.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    _settable(t)
    t.add_argument(
        "--one-device",
        action="store_true",
        help="do not split the CPU into one device per core (members are sharded over them)",
    )

    w = sub.add_parser("sweep", help="Monte Carlo sea-state sweep and operability charts ([sweep])")
    w.add_argument("config", help="scenario TOML with a [sweep] section")
    w.add_argument("--out", default="out/sweep", help=OUT + "; finished cells are kept")
    _settable(w)
    w.add_argument(
        "--one-device", action="store_true", help="do not split the CPU into one device per core"
    )
    w.add_argument(
        "--member",
        default=None,
        metavar="CELL,MEMBER",
        help="run only that member of that cell (cells.csv's row, from 0) with its trajectory "
        "recorded, beside the uncontrolled plant, into DIR/member_CELL_MEMBER/ (as ahc simulate)",
    )

    e = sub.add_parser("sensitivity", help="d metric / d plant parameter by autodiff")
    e.add_argument("scenario", help=f"a scenario TOML file or a built-in name {_builtin()}")
    e.add_argument(
        "--metric", default="rms_rope_extension", help="a SPEC §7 metric (default %(default)s)"
    )
    e.add_argument("--params", default=None, help="comma-separated (default: all, and 'delay')")
    e.add_argument(
        "--n-members", type=_at_least(1, int), default=8, help="sea realisations (default 8)"
    )
    e.add_argument("--seed", type=_at_least(0, int), default=0, help="of the ensemble (default 0)")
    e.add_argument(
        "--chunk",
        type=_at_least(1, int),
        default=1024,
        help="members per compiled call: memory is flat in --n-members (default 1024)",
    )
    e.add_argument(
        "--model",
        default="fixed",
        choices=["fixed", "follows"],
        help="the controller's model stays nominal (fixed) or moves with the plant",
    )
    e.add_argument("--out", default="out/sensitivity", help=OUT)
    _settable(e)

    r = sub.add_parser("reproduce", help="the thesis's cases, figures and table")
    r.add_argument("--out", default="out/reproduce", help=OUT)
    return p


def main(argv=None) -> int:
    parser = _parser()
    if not (sys.argv[1:] if argv is None else argv):
        parser.print_help(sys.stderr)  # a bare `ahc`: the commands, not just an error
        return 2
    args = parser.parse_args(argv)
    if args.cmd == "bench" or (args.cmd in ("sweep", "tune") and not args.one_device):
        from .host import use_all_cpu_cores

        use_all_cpu_cores()  # must precede JAX's backend start
    if args.cmd != "bench":  # the bench times compilation itself
        from .host import use_compilation_cache

        use_compilation_cache()
    from .scenario import ScenarioError

    out = getattr(args, "out", None)
    # the folder, or the nearest of its parents that exists, must be a directory
    folder = Path(out) if out is not None else None
    there = next((p for p in (folder, *folder.parents) if p.exists()), None) if folder else None
    if there is not None and not there.is_dir():
        why = "exists" if there == folder else f"{str(there)!r} exists"
        print(
            f"ahc {args.cmd}: error: --out {out!r}: {why} and is not a directory", file=sys.stderr
        )
        return 2
    try:
        return importlib.import_module(COMMANDS[args.cmd]).main(args)
    except ScenarioError as e:
        print(f"ahc {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an --out that is a file, a path that cannot be written, ...
        where = f" ({e.filename})" if e.filename else ""
        print(f"ahc {args.cmd}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ahc {args.cmd}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # XLA's allocation failure (its error type needs JAX imported)
        line = out_of_memory(args.cmd, e)
        if line is None:
            raise
        print(f"ahc {args.cmd}: error: {line}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
