"""``tetraloc batch``: an archive of captures on a Dask cluster, resumable (docs/batch.md)."""

from __future__ import annotations

import sys

from ._cli_locate import add_common, add_radio_tuning, options_from_args
from ._cli_medium import resolve_speed

__all__ = ["add_batch"]


def add_batch(sub) -> None:
    from .cli import positive_number

    p = sub.add_parser(
        "batch",
        help="locate every capture of an archive on a Dask cluster (local or existing), resumable",
        description="Locate many captures: each file (or, with --span-s, each span of a long file) is a unit of "
                    "work on a Dask cluster -- a local one of --workers processes, or an existing one at "
                    "--scheduler ADDRESS sharing this file system. Writes one results file per capture (the "
                    "fields of locate --json plus the capture's path), a combined table and a manifest into --out. "
                    "Run the same command again to resume: what is done is skipped. Needs tetraloc[batch].",
    )
    p.add_argument("captures", metavar="CAPTURES", nargs="+",
                   help="capture files, folders (searched recursively for sound files and SigMF recordings) and "
                        "glob patterns (quote them)")
    add_common(p, output_format=False)
    add_radio_tuning(p)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for the results files, combined.jsonl/.parquet and manifest.json (created)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_number("worker processes", int), metavar="N",
                       help="processes of the local Dask cluster, one thread each (default: the machine's cores)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786, whose workers see the same files")
    p.add_argument("--format", choices=("jsonl", "parquet"), default="jsonl",
                   help="results files: JSON lines (default) or Parquet (pyarrow)")
    p.add_argument("--span-s", type=positive_number("seconds"), metavar="S",
                   help="split captures longer than S seconds into spans run as their own units; the mode and a "
                        "pinger's period are decided on the first span (docs/batch.md: what stays equal to one pass)")
    p.add_argument("--force", action="store_true",
                   help="start over in --out even if its manifest was written with other options")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_cmd_batch)


def _cmd_batch(args) -> int:
    from .batch import batch, print_progress

    resolve_speed(args, "batch")
    opts = options_from_args(args)
    summary: dict = {}
    batch(args.captures, opts, args.out, workers=args.workers, scheduler=args.scheduler, fmt=args.format,
          span_s=args.span_s, force=args.force, progress=None if args.no_progress else print_progress,
          summary=summary)
    failed = summary["failed"]
    hours = summary["audio_s"] / 3600
    run = summary["elapsed_s"] - summary["startup_s"]
    print(f"tetraloc batch: {summary['done']} of {summary['files']} captures done"
          + (f" ({summary['skipped']} before this run)" if summary["skipped"] else "")
          + f", {len(failed)} failed; {summary['estimates']} estimates from {hours:.3f} h of audio; "
          f"{run:.1f} s (+{summary['startup_s']:.1f} s cluster start-up); table {summary['combined']}, "
          f"manifest {summary['manifest']}", file=sys.stderr)
    for path, reason in failed:
        print(f"tetraloc batch: failed: {path}: {reason}", file=sys.stderr)
    return 1 if failed else 0
