"""``tetraloc calibrate``: captures of known sources in; channel order, offsets, scale and a corrected array out."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from tetraloc import solver

from ._cli_locate import parse_band
from ._cli_medium import add_speed_options, resolve_speed
from .calibrate import (
    DEFAULT_MAX_OFFSET_S,
    DEFAULT_PHASE_CAL_NPERSEG,
    FITS,
    KnownSource,
    calibrate_captures,
    known_direction,
    known_position,
    measure_phase_cal,
)

__all__ = ["add_calibrate", "parse_truth", "parse_truth_xyz", "parse_fit"]


def _numbers(text: str, n: int, what: str) -> list[float]:
    try:
        v = [float(t) for t in text.split(",")]
    except ValueError:
        v = []
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"{what}; got {text!r}")
    return v


def parse_truth(text: str) -> KnownSource:
    """``"AZ,EL"`` in degrees -> a known far direction."""
    az, el = _numbers(text, 2, "--truth must be AZ,EL in degrees, e.g. 30,10 (write --truth=-30,10 for a negative "
                               "azimuth)")
    if not -90.0 <= el <= 90.0:
        raise argparse.ArgumentTypeError(f"--truth {text}: the elevation must lie in -90..90 degrees; got {el:g}")
    return known_direction(math.radians(az), math.radians(el))


def parse_truth_xyz(text: str) -> KnownSource:
    """``"X,Y,Z"`` in metres -> a known source position (array frame)."""
    return known_position(_numbers(text, 3, "--truth-xyz must be X,Y,Z in metres in the array frame, e.g. 2,1,0.5 "
                                            "(write --truth-xyz=-2,1,0.5 for a negative x)"))


def parse_fit(text: str) -> tuple[str, ...]:
    """``"order,offsets,scale"`` (any of them) -> the tuple."""
    parts = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in parts if t not in FITS]
    if bad or not parts:
        raise argparse.ArgumentTypeError(f"--fit must name one or more of {','.join(FITS)}, comma-separated; got "
                                         f"{text!r}")
    return parts


def _speed(text: str) -> float:
    try:
        return solver.check_speed(float(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds >= 0; got {text}")
    return v


def add_calibrate(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="channel order, channel delay offsets and array scale from captures of known sources",
        description=(
            "Calibrate an array from captures of broadband sources in known directions (or at known positions), "
            "one source per capture: measures each capture's per-channel delays (GCC per block, median over the "
            "blocks), then fits the channel order, the channels' delay offsets and the array's scale, and writes "
            "the corrected array JSON that tetraloc locate --array then uses. One direction gives three "
            "independent delays: it identifies the order and the scale (offsets taken as zero), or the offsets "
            "alone; two or three well-separated directions identify order, offsets and scale jointly "
            "(docs/method.md section 13)."
        ),
        epilog="Example: tetraloc calibrate east.flac north.flac up.flac --array tetra:0.5 --speed-m-s 343 "
               "--truth 0,0 --truth 90,0 --truth 0,60 --out calibrated.json; coherent radio receivers: "
               "tetraloc calibrate --phase-cal ref.sigmf-meta --array tetra:1 --out phase.json",
    )
    p.add_argument("captures", metavar="CAPTURE", nargs="*", help="sound files, one known source each (none with "
                                                                   "--phase-cal alone)")
    p.add_argument("--phase-cal", metavar="REF.sigmf-meta",
                   help="coherent receivers: a complex-baseband capture of one reference fed to every channel; "
                        "measures each channel's phase and delay (docs/method.md section 14.8) and writes them into "
                        "the array JSON, applied by locate to radio captures; alone or with known-source captures")
    p.add_argument("--phase-cal-nperseg", type=int, default=DEFAULT_PHASE_CAL_NPERSEG, metavar="N",
                   help=f"--phase-cal: samples per segment of the averaged cross spectra (default "
                        f"{DEFAULT_PHASE_CAL_NPERSEG})")
    p.add_argument("--array", required=True,
                   help="the nominal array: preset 'tetra:EDGE_M', 'mic:em32', 'sphere-tetra:RADIUS_M' or a JSON file")
    add_speed_options(p, _speed, "speed of propagation in m/s (343 in air at 20 C, about 1482 in water)")
    p.add_argument("--truth", type=parse_truth, action="append", metavar="AZ,EL",
                   help="known direction of a capture's source, degrees (azimuth from +x towards +y, elevation); "
                        "once per capture, in order")
    p.add_argument("--truth-xyz", type=parse_truth_xyz, action="append", metavar="X,Y,Z",
                   help="known position of a capture's (near) source, metres in the array frame, instead of "
                        "--truth: the exact spherical model is fitted; once per capture, in order")
    p.add_argument("--fit", type=parse_fit, metavar="LIST",
                   help="what to fit, of order,offsets,scale (default: order,scale from one capture, all three "
                        "from two or more)")
    p.add_argument("--out", metavar="FILE.json", help="write the corrected array JSON here")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--max-offset-s", type=_seconds, default=DEFAULT_MAX_OFFSET_S,
                   help=f"largest difference of two channels' delay offsets searched for, seconds "
                        f"(default {DEFAULT_MAX_OFFSET_S:g}): widens every lag search by it")
    p.add_argument("--block-s", type=float, default=0.1, help="analysis block length in seconds (default 0.1)")
    p.add_argument("--band-hz", dest="band", type=parse_band, metavar="LO:HI",
                   help="analysis band in Hz (default: from each block's spectrum)")
    p.add_argument("--weighting", default="scot", choices=("scot", "phat", "roth", "ht", "none"),
                   help="GCC weighting (default scot)")
    p.add_argument("--format", choices=("table", "json"), default="table",
                   help="table (default) or one JSON object")
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args) -> int:
    from ._json import dump_json
    from .cli import CliError

    if not args.captures and not args.phase_cal:
        raise CliError("give captures of known sources (CAPTURE... with --truth), or --phase-cal REF.sigmf-meta, "
                       "or both")
    if args.phase_cal_nperseg < 16:
        raise CliError(f"--phase-cal-nperseg must be at least 16 samples; got {args.phase_cal_nperseg}")
    truth, xyz = args.truth or [], args.truth_xyz or []
    if truth and xyz:
        raise CliError("give --truth AZ,EL for every capture or --truth-xyz X,Y,Z for every capture, not a mix "
                       "(their order would be ambiguous)")
    sources = truth or xyz
    if len(sources) != len(args.captures):
        raise CliError(f"{len(args.captures)} capture(s) but {len(sources)} known source(s): give --truth AZ,EL "
                       "(or --truth-xyz X,Y,Z) once per capture, in the captures' order")
    if args.out:
        if os.path.isdir(args.out):
            raise CliError(f"--out {args.out!r} is a folder; give a file name such as "
                           f"{os.path.join(args.out, 'calibrated.json')!r}")
        parent = os.path.dirname(os.path.abspath(args.out))
        if not os.path.isdir(parent):
            raise CliError(f"--out {args.out!r}: folder {parent!r} does not exist")
        if os.path.exists(args.out) and not args.force:
            raise CliError(f"--out {args.out!r} exists; add --force to overwrite it")
    geometry = solver.load_array(args.array)
    cal = None
    if args.captures:
        resolve_speed(args, "calibrate")
        cal = calibrate_captures(args.captures, geometry, args.speed_m_s, sources, fit=args.fit,
                                 max_offset_s=args.max_offset_s, block_s=args.block_s, band_hz=args.band,
                                 weighting=args.weighting)
    elif sources or args.fit:
        raise CliError("--truth, --truth-xyz and --fit describe known-source captures; give the captures too, or "
                       "leave them out with --phase-cal alone")
    # the phase calibration is measured on the channel map the known sources found (when given)
    pc = None if not args.phase_cal else measure_phase_cal(args.phase_cal, geometry if cal is None else cal.corrected,
                                                             nperseg=args.phase_cal_nperseg)
    corrected = pc.corrected if pc is not None else cal.corrected  # type: ignore[union-attr]
    if args.format == "json":
        if cal is not None and pc is not None:
            d = cal.to_dict()
            d["phase_cal"] = pc.to_dict()
            d["corrected_array"] = corrected.to_dict()
            print(dump_json(d))
        else:
            print(dump_json((cal or pc).to_dict()))  # type: ignore[union-attr]
    else:
        if cal is not None:
            print(f"tetraloc calibrate: {len(args.captures)} capture(s), array {geometry.name or args.array}, "
                  f"{args.speed_m_s:g} m/s; fitted {','.join(cal.fit)}")
            print(cal.describe())
        if pc is not None:
            print(pc.describe())
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(corrected.to_dict(), fh, indent=2)
            fh.write("\n")
        print(f"wrote {args.out}: use it with tetraloc locate --array {args.out}", file=sys.stderr)
    return 0
