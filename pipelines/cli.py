"""The ``tetraloc`` command line.

Every subcommand prints what went wrong as one line, ``tetraloc: error: ...``,
and exits non-zero; it never shows a traceback for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence

import solver

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2


class CliError(Exception):
    """An error the user can fix; printed as one line."""


def _json_safe(obj):
    """Replace NaN and inf by None so that the JSON is valid everywhere."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def dump_json(obj) -> str:
    """One line of strict JSON (no NaN)."""
    return json.dumps(_json_safe(obj), allow_nan=False)


# -- subcommands ------------------------------------------------------------------
def _positive_float(unit: str) -> Callable[[str], float]:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number ({unit})") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"must be a positive number of {unit}; got {text}")
        return v

    return conv


def _add_sweep(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run the paper's simulation protocol (Section 8) and print the error table",
        description=(
            "The paper's Section 8 protocol: a regular tetrahedron, sources at 1 m to 1,000,000 m, "
            "bearings 0-355 deg and elevations -35..+35 deg in 5 deg steps, exact range "
            "differences into the solver. Prints, per distance, the minimum, average and maximum "
            "positional error in cm (Eq. 15-16)."
        ),
    )
    p.add_argument("--method", choices=solver.METHODS, default="simplex",
                   help="solver: the paper's simplex method (default), far-field least squares, "
                        "or the exact near-field solver")
    p.add_argument("--edge-m", type=_positive_float("metres"), default=0.5,
                   help="edge length of the tetrahedron in metres (default 0.5)")
    p.add_argument("--best-vertex", action="store_true",
                   help="simplex: read each direction from the best-range vertex (paper "
                        "Section 6) instead of keeping d up")
    p.add_argument("--distances-m", type=_positive_float("metres"), nargs="+", metavar="D",
                   help="source distances in metres (default: 1 10 100 ... 1000000)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="DIR",
                   help="write bearing- and elevation-error grids (PNG) into DIR")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    from .sweep import PAPER_DISTANCES_M, format_table, plot_sweep, run_sweep

    res = run_sweep(
        args.method,
        args.edge_m,
        tuple(args.distances_m) if args.distances_m else PAPER_DISTANCES_M,
        up_vertex="best" if args.best_vertex else 3,
    )
    if args.json:
        print(dump_json(res.to_dict()))
    else:
        print(format_table(res))
    if args.plot:
        paths = plot_sweep(res, args.plot)
        print(f"wrote {len(paths)} figures to {args.plot}", file=sys.stderr)
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="show what tetraloc does, on bundled or simulated data",
        description="Runs the paper's simulation sweep with the simplex and the exact solver "
                    "and prints both tables (a bundled capture is located once the file "
                    "pipeline exists).",
    )
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    from .sweep import format_table, run_sweep

    print("tetraloc demo: the paper's simulation protocol (Section 8), exact range differences,")
    print("positional error (Eq. 16) in cm per source distance.\n")
    for method in ("simplex", "exact"):
        print(format_table(run_sweep(method)))
        print()
    return 0


_COMMANDS: list[Callable] = [_add_demo, _add_sweep]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tetraloc",
        description="Direction (and range where observable) of a signal source from a "
                    "regular-tetrahedron array of four receivers.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"tetraloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except (CliError, solver.GeometryError, ValueError, OSError, RuntimeError) as exc:
        print(f"tetraloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("tetraloc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `tetraloc sweep | head`
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
