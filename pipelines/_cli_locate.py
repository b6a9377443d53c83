"""``tetraloc locate``: a capture file in, directions out (JSON lines or a table)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import statistics
import sys
from typing import TYPE_CHECKING, cast

from tetraloc import solver

from ._cli_medium import SPEED_OF_LIGHT_M_S, add_speed_options, resolve_speed
from .core import shared
from .files import locate_file
from .radio import IQ_FORMATS, RadioCapture, is_sigmf_path, open_iq, open_sigmf
from .locate import Estimate, LocateError, LocateOptions
from .scale import capture_scale

if TYPE_CHECKING:
    from matplotlib.projections.polar import PolarAxes

__all__ = ["add_locate", "add_common", "add_radio_tuning", "options_from_args", "parse_band", "parse_channels",
           "check_plot_path", "print_table_header", "format_row", "clip_note", "plot_estimates", "CSV_FIELDS",
           "csv_row",
           "run_warnings", "check_band_kind"]

#: ``--format`` choices of locate and listen: a table for people, JSON lines or CSV for programs
FORMATS = ("table", "jsonl", "csv")
#: the columns of ``--format csv`` (the scalar fields of an estimate's JSON line; flags joined by ';')
CSV_FIELDS = ("time_s", "status", "mode", "kind", "method", "azimuth_deg", "elevation_deg", "range_m",
              "azimuth_std_deg", "elevation_std_deg", "quality", "consistency", "flags", "reason",
              "mirror_azimuth_deg", "mirror_elevation_deg", "clipped_channels")


def parse_band(text: str) -> tuple[float, float]:
    """``"LO:HI"`` in Hz -> (lo, hi); LO may be below 0 Hz (complex baseband: :func:`check_band_kind`)."""
    try:
        lo_s, hi_s = text.split(":")
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"band must be LO:HI in Hz, e.g. 300:12000 (or -20000:20000 about a "
                                         f"radio capture's centre); got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"band must have LO < HI (Hz); got {text!r}")
    return lo, hi


def check_band_kind(band: tuple[float, float] | None, complex_input: bool, fs_hz: float | None = None) -> None:
    """Refuse a ``--band-hz`` below 0 Hz for real samples, which have no negative frequencies, and (``fs_hz``
    given) one beyond the capture's (base)band."""
    from .cli import CliError

    if band is not None and band[0] < 0 and not complex_input:
        raise CliError(f"--band-hz {band[0]:g}:{band[1]:g} reaches below 0 Hz: only complex baseband (a SigMF or "
                       "raw IQ radio capture) has negative frequencies; for real samples give 0 <= LO < HI")
    if band is not None and fs_hz is not None and (band[1] > fs_hz / 2 or band[0] < -fs_hz / 2):
        edge = f"-{fs_hz / 2:g}..{fs_hz / 2:g}" if complex_input else f"0..{fs_hz / 2:g}"
        raise CliError(f"--band-hz {band[0]:g}:{band[1]:g} leaves the {edge} Hz of this {fs_hz:g} Hz capture (the "
                       f"Nyquist frequency is {fs_hz / 2:g} Hz); give a band within it")


def _speed(text: str) -> float:
    try:
        return solver.check_speed(float(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_channels(text: str) -> tuple[int, ...]:
    """``"4,5,6,7"`` or ``"4-7"`` -> capture channels (0-based) of sensors a, b, c, d in order."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            out += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"channels must be 0-based channel numbers, e.g. 0,1,2,3 or 4-7; got {text!r}") from None
    if not out or min(out) < 0 or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(
            f"channels must be distinct channel numbers >= 0, e.g. 0,1,2,3 or 4-7; got {text!r}")
    return tuple(out)


def check_plot_path(path: str | None) -> None:
    """Fail before the analysis when ``--plot PATH`` cannot be written (no folder, no matplotlib)."""
    import os

    from .cli import CliError

    if not path:
        return
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CliError(f"--plot {path!r}: folder {parent!r} does not exist; create it or plot elsewhere")
    if os.path.isdir(path):
        raise CliError(f"--plot {path!r} is a folder; give a file name such as {os.path.join(path, 'plot.png')!r}")
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise CliError(f"--plot {path!r} needs matplotlib: pip install 'tetraloc[plot]' (or leave out --plot)")


def _hidden(p: argparse.ArgumentParser, *flags: str, **kw) -> None:
    """An old spelling that still works but is not shown in --help."""
    p.add_argument(*flags, help=argparse.SUPPRESS, default=argparse.SUPPRESS, **kw)


#: What argparse takes for a value, not an option, although it begins with "-": a negative number, and a
#: band that begins below 0 Hz (``--band-hz -20000:20000``, complex baseband), which argparse alone refuses.
_NEGATIVE_VALUE = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.]+(?:e[-+]?\d+)?:[-+]?[\d.]+(?:e[-+]?\d+)?$", re.IGNORECASE)


def add_common(p: argparse.ArgumentParser, output_format: bool = True) -> None:
    """Options shared by ``locate``, ``listen`` and ``batch``; ``output_format``: with locate's ``--format``
    (table, jsonl, csv), which ``batch`` replaces with its own."""
    p._negative_number_matcher = _NEGATIVE_VALUE  # argparse's hook (no option of ours looks like a number)
    p.add_argument("--array", required=True,
                   help="array: preset 'tetra:EDGE_M' (regular tetrahedron, edge in metres, "
                        "channels 0-3 = vertices a-d) or a JSON file {\"positions_m\": [[x, y, z], ...], "
                        "\"channels\": [...]}")
    add_speed_options(p, _speed, "speed of propagation in m/s (343 in air at 20 C, about 1482 in water)")
    p.add_argument("--mode", choices=("auto", "ping", "continuous"), default="auto",
                   help="ping: one estimate per detected pulse; continuous: one per analysis block; "
                        "auto (default): decide from the first 2 s")
    p.add_argument("--band-hz", dest="band", type=parse_band, metavar="LO:HI",
                   help="analysis band in Hz, e.g. 300:12000, or about a radio capture's centre frequency, e.g. "
                        "-20000:20000 (default: from the signal's spectrum)")
    _hidden(p, "--band", dest="band", type=parse_band)
    p.add_argument("--channels", type=parse_channels, metavar="LIST",
                   help="capture channels (0-based) of sensors a, b, c, d, e.g. 4,5,6,7 or 4-7 (default: the "
                        "array's channel map; a preset uses 0-3)")
    p.add_argument("--method", choices=solver.METHODS, default="farfield",
                   help="solver: farfield least squares (default), the paper's simplex method, or "
                        "exact (near field, gives range where observable)")
    p.add_argument("--block-s", type=float, default=0.1,
                   help="continuous mode: analysis block length in seconds (default 0.1)")
    p.add_argument("--integrate-s", type=float, default=None, metavar="SECONDS",
                   help="continuous mode: each block's estimate integrates the last SECONDS up to its end "
                        "(a stationary source: less noise, slower to follow; default: the block alone)")
    p.add_argument("--fallback-s", type=float, default=0.4, metavar="SECONDS",
                   help="continuous mode: a block that shows no source, or whose delays fit no direction, is tried "
                        "again on the last SECONDS up to its end, then (if a sound started within it) on twice "
                        "that, each at a tenth of --pfa (weak or reverberant sources answer every block; flagged "
                        "'integrated'); 0 turns it off (default 0.4)")
    p.add_argument("--fuse-s", type=float, default=0.5, metavar="SECONDS",
                   help="continuous mode: average a block's delays with those of the last SECONDS' blocks that "
                        "agree with them (a still source; flagged 'fused'); 0 turns it off (default 0.5)")
    p.add_argument("--tail-s", type=float, default=0.3, metavar="SECONDS",
                   help="continuous mode: a block 5 dB or more below one located within the last SECONDS, from "
                        "another direction, is that louder sound's reverberant tail and answers 'no source'; "
                        "0 turns it off (default 0.3)")
    p.add_argument("--weighting", default="scot", choices=("scot", "phat", "roth", "ht", "none"),
                   help="GCC weighting (default scot: near the delay bound in free field; phat whitens "
                        "every bin alike)")
    p.add_argument("--limiter", choices=("hard", "soft"),
                   help="limit each channel first (impulsive noise, a strong AM interferer)")
    p.add_argument("--period-s", type=float,
                   help="ping mode: pulse repetition period in seconds (default: measured)")
    p.add_argument("--carrier-hz", type=float,
                   help="ping mode: pinger frequency in Hz (default: measured per pulse; 0 = treat "
                        "pulses as broadband)")
    p.add_argument("--edge-window-s", type=float, default=3e-4,
                   help="ping mode: seconds of leading edge used after the transit time across the "
                        "array; keep it below the earliest echo's extra delay (default 0.0003)")
    p.add_argument("--min-range-m", type=float, default=0.0,
                   help="exact method: ignore solutions nearer than this many metres (removes the "
                        "second solution four sensors often allow near the array)")
    p.add_argument("--max-range-m", type=float, default=math.inf,
                   help="exact method: the source is within this many metres (a room, a tank): the far "
                        "field is ruled out, so a near source is never taken for a plane wave (default: no limit)")
    p.add_argument("--pfa", type=float, default=1e-3,
                   help="continuous mode: the fraction of blocks of noise alone that may pass the detection "
                        "test (default 0.001); lower answers less often in noise, higher finds weaker sources")
    p.add_argument("--height-sign", type=int, choices=(-1, 1),
                   help="degraded (3-channel) mode: +1 if the source is above the array, -1 below; "
                        "picks one of the two mirror solutions")
    p.add_argument("--height-m", type=float, metavar="H",
                   help="the source's height above the array in metres (negative below; e.g. from an altimeter): "
                        "range = H / sin(elevation) where the method gives none (not within 1 degree of the "
                        "horizon)")
    if output_format:
        p.add_argument("--format", choices=FORMATS, default="table",
                       help="table (default), jsonl (one JSON object per estimate per line; --json is short for "
                            "it) or csv (one header line, one row per estimate, for spreadsheets)")
        p.add_argument("--json", dest="format", action="store_const", const="jsonl", help=argparse.SUPPRESS)
        p.add_argument("--csv", dest="format", action="store_const", const="csv", help=argparse.SUPPRESS)


def geometry_from_args(args, n_channels: int | None = None) -> solver.ArrayGeometry:
    """The array of ``--array``, its channel map replaced by ``--channels`` if given.

    ``n_channels`` (the capture's channel count, when known) is checked against the map.
    """
    from .cli import CliError

    g = solver.load_array(args.array)
    chans = getattr(args, "channels", None)
    if chans is not None:
        if len(chans) != g.n_sensors:
            raise CliError(f"--channels {','.join(map(str, chans))} names {len(chans)} channel(s) but the array "
                           f"has {g.n_sensors} sensors; give one channel per sensor, in sensor order")
        g = dataclasses.replace(g, channels=tuple(chans))
    if n_channels is not None and chans is not None and max(chans) >= n_channels:
        raise CliError(f"--channels {','.join(map(str, chans))}: the capture has only {n_channels} channel(s), "
                       f"numbered 0-{n_channels - 1}")
    return g


def options_from_args(args, geometry: solver.ArrayGeometry | None = None, *,
                      complex_input: bool = False) -> LocateOptions:
    """The :class:`LocateOptions` of the parsed arguments; ``complex_input``: the samples are complex baseband
    (a radio capture), whose band may reach below 0 Hz."""
    check_band_kind(args.band, complex_input)
    return LocateOptions(
        geometry=geometry_from_args(args) if geometry is None else geometry,
        speed_m_s=args.speed_m_s,
        mode=args.mode,
        band_hz=args.band,
        method=args.method,
        block_s=args.block_s,
        integrate_s=args.integrate_s,
        fallback_s=args.fallback_s if args.fallback_s else None,
        fuse_s=args.fuse_s if args.fuse_s else None,
        tail_s=args.tail_s if args.tail_s else None,
        weighting=args.weighting,
        limiter=args.limiter,
        period_s=args.period_s,
        carrier_hz=args.carrier_hz,
        edge_window_s=args.edge_window_s,
        min_range_m=args.min_range_m,
        max_range_m=args.max_range_m,
        height_sign=args.height_sign,
        pfa=args.pfa,
        center_hz=getattr(args, "center_hz", None),
        signal_hz=getattr(args, "signal_hz", None),
        height_m=args.height_m,
        squelch_db=getattr(args, "squelch_db", None),
        gate_s=getattr(args, "gate_s", None),
    )


def add_radio_tuning(p: argparse.ArgumentParser) -> None:
    """The radio options of ``locate`` and ``batch``: centre frequency, emitter offset, squelch and key-up gate."""
    p.add_argument("--center-hz", type=float, metavar="F",
                   help="radio: centre (tuning) frequency in Hz (a SigMF recording gives it; this overrides)")
    p.add_argument("--signal-hz", type=float, metavar="OFFSET",
                   help="radio: the emitter's offset from the centre frequency in Hz (default: the strongest "
                        "emitter in each block's spectrum)")
    p.add_argument("--squelch-db", type=float, metavar="DB",
                   help="continuous mode: a squelch for a keyed (push-to-talk) channel: blocks whose power is less "
                        "than DB over the noise floor (the quietest block of the last 30 s) give no_source without "
                        "a delay estimate; open, it closes 3 dB lower (default: off)")
    p.add_argument("--gate-s", type=float, metavar="S",
                   help="radio, with --squelch-db: on the block where the squelch opens (a key-up), take the delays "
                        "from the S seconds after the first arrival on the complex envelope, before later multipath "
                        "(default: the whole block)")


def add_locate(sub) -> None:
    p = sub.add_parser(
        "locate",
        help="directions from a capture file (WAV, FLAC, ...)",
        description="Locate the source in a multichannel capture: limiter (optional), band-pass, "
                    "gating on first arrivals (ping mode), GCC delays on all pairs or carrier phase "
                    "for pingers, least-squares fusion, then the solver. One estimate per pulse or "
                    "per analysis block; where none can be made the line says why.",
    )
    p.add_argument("capture", metavar="CAPTURE",
                   help="sound file (WAV, FLAC or anything soundfile reads), a SigMF recording (.sigmf-meta, "
                        ".sigmf-data or the base name), or raw interleaved IQ with --iq")
    add_common(p)
    p.add_argument("--iq", choices=IQ_FORMATS,
                   help="CAPTURE is raw interleaved IQ of this format (complex float32, int16 or int8, "
                        "little-endian, 4 channels; rf32, ri16, ri8: real IF samples, located as their analytic "
                        "signal about --center-hz); needs --samplerate-hz")
    p.add_argument("--samplerate-hz", type=float, metavar="FS",
                   help="raw IQ: sampling rate in Hz (complex samples per second for IQ)")
    add_radio_tuning(p)
    p.add_argument("--plot", metavar="FILE.png",
                   help="write bearing and elevation against time and a sky plot to FILE.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on the terminal")
    p.set_defaults(func=_cmd_locate)


def print_table_header(out=None, extra: str = "") -> None:
    out = sys.stdout if out is None else out
    print(f"{'time_s':>10} {'az_deg':>8} {'el_deg':>7} {'range_m':>9} {'az_std':>7} {'el_std':>7} "
          f"{'quality':>7} {'mode':>8}{extra}  notes", file=out)


def _f(v, fmt: str, width: int) -> str:
    return f"{v:{width}{fmt}}" if v is not None and math.isfinite(v) else f"{'-':>{width}}"


def clip_note(e: Estimate) -> str:
    """``"clipped: a 76%, b 75%"`` for the sensors whose channel clipped in this estimate, or ``""``."""
    parts = [f"{ch.get('sensor', '?')} {100 * (ch.get('clip_fraction') or 0):.0f}%"
             for ch in e.channels if ch.get("state") == "clipped"]
    return "clipped: " + ", ".join(parts) if parts else ""


def format_row(e: Estimate, extra: str = "") -> str:
    notes = e.reason or ", ".join(e.flags)
    if e.mode == "degraded" and e.mirror_azimuth_deg is not None:
        notes = (notes + "; " if notes else "") + (
            f"mirror az {e.mirror_azimuth_deg:.2f} el {e.mirror_elevation_deg:.2f}")
    clip = clip_note(e)
    if clip:
        notes = (notes + "; " if notes else "") + clip
    return (f"{e.time_s:10.4f} {_f(e.azimuth_deg, '.2f', 8)} {_f(e.elevation_deg, '.2f', 7)} "
            f"{_f(e.range_m, '.3f', 9)} {_f(e.azimuth_std_deg, '.3f', 7)} {_f(e.elevation_std_deg, '.3f', 7)} "
            f"{_f(e.quality, '.2f', 7)} {(e.mode or e.status):>8}{extra}  {notes}").rstrip()


def csv_row(e: Estimate) -> dict:
    """The :data:`CSV_FIELDS` of one estimate (numbers as in its JSON line, empty where none)."""
    from ._json import json_safe

    d = json_safe(e.to_dict())
    d["flags"] = ";".join(d.get("flags") or ())
    d["clipped_channels"] = ";".join(str(ch.get("channel")) for ch in e.channels if ch.get("state") == "clipped")
    return {k: ("" if d.get(k) is None else d[k]) for k in CSV_FIELDS}


def _progress_bar(total_s: float):
    """A tqdm bar (seconds of audio) on stderr when it is a terminal; None otherwise."""
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total_s, unit="s", desc="locating", file=sys.stderr, leave=False,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s of audio "
                           "[{elapsed}<{remaining}]")


def _sensor_names(n: int) -> str:
    return "abcdefghijklmnopqrstuvwxyz"[:n]


#: The share of located estimates flagged ``near_twin`` from which the run warns.
NEAR_TWIN_WARN_SHARE = 0.25
#: The share of located estimates flagged ``near_field`` from which the run warns (as the summary's
#: capture scale names a near source from half of them).
NEAR_FIELD_WARN_SHARE = 0.5


def run_warnings(estimates: list[Estimate], speed_m_s: float, aperture_m: float | None = None) -> list[str]:
    """What the rows say together that no single row says: clipping, a misfit of speed or array, a
    near source that fits as well as the far answer (``aperture_m``: the array's, for the ranges)."""
    out = []
    clipped: dict[int, float] = {}
    n_clip_rows = 0
    for e in estimates:
        hit = False
        for ch in e.channels:
            if ch.get("state") == "clipped" and ch.get("channel") is not None:
                clipped[ch["channel"]] = max(clipped.get(ch["channel"], 0.0), ch.get("clip_fraction") or 0.0)
                hit = True
        n_clip_rows += hit
    if clipped:
        chans = ", ".join(str(c) for c in sorted(clipped))
        out.append(f"channel(s) {chans} clipped in {n_clip_rows} of {len(estimates)} estimates (up to "
                   f"{100 * max(clipped.values()):.0f} % of samples at full scale): delays and quality are "
                   "unreliable there; lower the input gain and record again")
    ok = [e for e in estimates if e.status == "ok"]
    bad = [e for e in ok if "inconsistent" in e.flags]
    if ok and 2 * len(bad) > len(ok):
        msg = (f"{len(bad)} of {len(ok)} located estimates are flagged inconsistent: the delays do not fit one "
               f"direction for this array at --speed-m-s {speed_m_s:g}")
        cons = sorted(e.consistency for e in bad if e.consistency is not None and "delay_at_bound" not in e.flags)
        if cons:
            med = cons[len(cons) // 2]
            if med > 0:
                msg += (f" (median consistency {med:.2f}, 1 when they fit; the delays suggest a speed near "
                        f"{speed_m_s / math.sqrt(med):.0f} m/s)")
        msg += "; check --speed-m-s, the array's size (--array) and its channel order (--channels)"
        out.append(msg)
    # (the exact check's departure and range) of the rows flagged near_field
    near = [(e.near_check_shift_deg, e.near_check_range_m) for e in ok
            if "near_field" in e.flags and e.near_check_shift_deg is not None]
    # delays that fit no direction (the warning above) are a wrong speed or array, not a near source
    if ok and len(near) >= NEAR_FIELD_WARN_SHARE * len(ok) and not 2 * len(bad) > len(ok):
        shift = statistics.median(s for s, _ in near)
        ranges = [r for _, r in near if r is not None]
        where = (f" about {statistics.median(ranges):.2g} m away (the exact check's median)" if ranges
                 else " near the array")
        out.append(f"{len(near)} of {len(ok)} located estimates are flagged near_field: their delays curve as a source"
                   f"{where} makes them. Either the source is that near, and the far-field directions reported carry "
                   f"its wavefront's curvature, a median {shift:.2g} deg (their std includes it): with the speed of "
                   "sound known, --method exact gives the near answer and its range; or --speed-m-s is off, which "
                   "makes a far source look near (the capture scale in the summary; docs/method.md section 4.5)")
    twins = [e for e in ok if "near_twin" in e.flags]
    if ok and len(twins) >= NEAR_TWIN_WARN_SHARE * len(ok):
        where = ""
        if aperture_m:
            where = (f" ({shared.NEAR_TWIN_MIN_APERTURES * aperture_m:.2g}-"
                     f"{shared.NEAR_CHECK_MIN_APERTURES * aperture_m:.2g} m away for this array)")
        out.append(f"{len(twins)} of {len(ok)} located estimates are flagged near_twin: a source near the array"
                   f"{where} fits their delays as well as the far one reported, and four sensors cannot tell the "
                   "two apart; their std covers only the far answer. If the source may be that near (a room), give "
                   "--max-range-m (the room's size), and the std covers the near answer too; with the speed of sound "
                   "known, --method exact gives the near answer. If it is far, --min-range-m 50 (docs/method.md "
                   "section 4.5)")
    return out


def _why_none(summary: dict, opts: LocateOptions) -> str:
    """Why a run made no estimate at all, for the summary line."""
    fs = summary.get("fs_hz") or 0.0
    frames = summary.get("frames_read", 0)
    dur = f"{frames} frames, {1e3 * frames / fs:.3g} ms" if fs else f"{frames} frames"
    if summary.get("mode") == "continuous":
        need = int(round(opts.block_s * fs))
        if frames < need:
            return (f"the capture ({dur}) is shorter than one analysis block of {opts.block_s:g} s "
                    f"({need} frames); give a longer capture or a smaller --block-s")
        return f"no analysis block of the capture ({dur}) could be used"
    return (f"no pulse was detected in the capture ({dur}); for a continuous source use --mode continuous, "
            "for a pinger check --band-hz and --period-s")


def _cmd_locate(args) -> int:
    from .files import open_capture

    check_plot_path(args.plot)
    radio = args.iq is not None or is_sigmf_path(args.capture)
    if not radio and (args.samplerate_hz is not None or args.center_hz is not None or args.signal_hz is not None):
        from .cli import CliError

        given = [f for f, v in (("--samplerate-hz", args.samplerate_hz), ("--center-hz", args.center_hz),
                                ("--signal-hz", args.signal_hz)) if v is not None]
        raise CliError(f"{', '.join(given)} are for radio captures: a SigMF recording (.sigmf-meta) or raw IQ "
                       f"with --iq {'|'.join(IQ_FORMATS)}")
    if not radio:
        check_band_kind(args.band, False)  # before the capture is opened
        resolve_speed(args, "locate")
        with open_capture(args.capture) as f:  # fails early and clearly for a missing or unreadable file
            fs, n_channels = float(f.samplerate), f.channels
        return _run_locate(args, args.capture, fs, n_channels, radio)
    # opened first: bad metadata is the one line said; real IF samples are read as their analytic signal
    rc = (open_iq(args.capture, args.iq, args.samplerate_hz, args.center_hz, real_as_baseband=True)
          if args.iq is not None else open_sigmf(args.capture, real_as_baseband=True))
    with rc:  # closed whatever fails below (the options' checks, the run)
        if args.center_hz is None and rc.center_hz is not None:
            args.center_hz = rc.center_hz
        notice = args.speed_m_s is None and getattr(args, "temperature_c", None) is None
        resolve_speed(args, "locate", notice=False, radio=True)
        return _run_locate(args, rc, rc.fs_hz, rc.n_channels, radio, speed_notice=notice)


def _run_locate(args, source: str | RadioCapture, fs: float, n_channels: int, radio: bool, *,
                speed_notice: bool = False) -> int:
    import csv
    import os

    from .cli import dump_json

    geometry = geometry_from_args(args, n_channels)
    opts = options_from_args(args, geometry, complex_input=radio)
    check_band_kind(args.band, radio, fs if radio else None)  # a sound file's is the reader's check
    if speed_notice:  # the speed-of-light notice, once the options hold (a bad one is then the only line)
        resolve_speed(argparse.Namespace(**{**vars(args), "speed_m_s": None}), "locate", radio=True)
    chans = list(geometry.channels)
    if n_channels > len(chans) or args.channels is not None:
        names = ", ".join(f"{s}={c}" for s, c in zip(_sensor_names(len(chans)), chans, strict=True))
        print(f"tetraloc: using channels {names} of the capture's {n_channels}"
              + ("" if args.channels is not None else " (--channels picks others)"), file=sys.stderr)
    summary: dict = {}
    bar = None
    state = {"last": 0}
    show_bar = not args.no_progress

    def progress(done: int, total: int) -> None:
        nonlocal bar, show_bar
        if not show_bar:
            return
        if bar is None:
            bar = _progress_bar(round(total / fs, 2))
            if bar is None:
                show_bar = False
                return
        bar.update((done - state["last"]) / fs)
        state["last"] = done

    def emit(line: str) -> None:
        if bar is not None:
            bar.write(line, file=sys.stdout)  # clears the bar, prints the row, redraws the bar below
            sys.stdout.flush()
        else:
            print(line, flush=True)

    writer = None
    if args.format == "csv":
        writer = csv.DictWriter(sys.stdout, fieldnames=CSV_FIELDS, lineterminator=os.linesep)
    estimates: list[Estimate] = []
    try:
        for e in locate_file(source, opts, progress=progress, summary=summary):
            if args.format == "table" and not estimates:
                print_table_header()
            if writer is not None and not estimates:
                writer.writeheader()
            estimates.append(e)
            if args.format == "jsonl":
                emit(dump_json(e.to_dict()))
            elif writer is not None:
                if bar is not None:
                    bar.clear()
                writer.writerow(csv_row(e))
                sys.stdout.flush()
                if bar is not None:
                    bar.refresh()
            else:
                emit(format_row(e))
    finally:
        if bar is not None:
            bar.close()
        sys.stdout.flush()  # every row is out before the summary starts its own line
    ok = sum(e.status == "ok" for e in estimates)
    msg = (f"{summary.get('mode', '?')} mode, {summary.get('duration_s', 0):.2f} s at "
           f"{summary.get('fs_hz', 0):g} Hz: {ok} of {len(estimates)} estimates located")
    if radio:
        centre = summary.get("center_hz")
        msg = (f"{summary.get('format', 'radio')} capture"
               + (f" at {centre / 1e6:.6g} MHz" if centre else " (no centre frequency: envelope delays only)")
               + f", speed {args.speed_m_s:.0f} m/s"
               + (" (the speed of light)" if args.speed_m_s == SPEED_OF_LIGHT_M_S else "") + "; " + msg)
    if not estimates:
        msg += ": " + _why_none(summary, opts)
    lone = sum(e.status == "ok" and "unconfirmed" in e.flags for e in estimates)
    if lone:
        msg += (f" ({lone} flagged unconfirmed: far from the direction the blocks before gave, their std "
                "covers both; docs/method.md section 8.15)")
    if summary.get("skipped_nonfinite"):
        msg += f"; {summary['skipped_nonfinite']} skipped for NaN/inf samples"
    if summary.get("frames_read", 0) < summary.get("frames_expected", 0):
        msg += f"; the file ended after {summary['frames_read']} of {summary['frames_expected']} frames"
    if ok:
        msg += "; " + capture_scale(estimates, args.speed_m_s, args.method, geometry.aperture_m).describe()
    print(msg, file=sys.stderr)
    for w in [*summary.get("warnings", []), *run_warnings(estimates, args.speed_m_s, geometry.aperture_m)]:
        print(f"tetraloc: warning: {w}", file=sys.stderr)
    if args.plot:
        plot_estimates(estimates, args.plot, title=f"{args.capture}")
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def plot_estimates(estimates: list[Estimate], path: str, title: str = "") -> None:
    """Bearing and elevation against time, and a sky plot (azimuth around, elevation inwards)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        raise LocateError("plots need matplotlib: pip install 'tetraloc[plot]'") from None
    import numpy as np

    ok = [e for e in estimates if e.status == "ok"]
    t = np.array([e.time_s for e in ok])
    az = np.array([e.azimuth_deg for e in ok])
    el = np.array([e.elevation_deg for e in ok])
    q = np.array([e.quality if e.quality is not None else 0.5 for e in ok])
    fig = plt.figure(figsize=(11, 5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.6, 1])
    a1 = fig.add_subplot(gs[0, 0])
    a2 = fig.add_subplot(gs[1, 0], sharex=a1)
    a3 = cast("PolarAxes", fig.add_subplot(gs[:, 1], projection="polar"))
    sc = a1.scatter(t, az, c=q, cmap="viridis", vmin=0, vmax=1, s=12)
    a1.set_ylabel("bearing (deg)")
    a1.set_ylim(0, 360)
    a1.grid(alpha=0.3)
    a2.scatter(t, el, c=q, cmap="viridis", vmin=0, vmax=1, s=12)
    a2.set_ylabel("elevation (deg)")
    a2.set_xlabel("time (s)")
    a2.set_ylim(-90, 90)
    a2.grid(alpha=0.3)
    bad = [e.time_s for e in estimates if e.status != "ok"]
    for b in bad:
        a1.axvline(b, color="red", alpha=0.15, lw=1)
        a2.axvline(b, color="red", alpha=0.15, lw=1)
    # sky plot: radius 90 - elevation (zenith at the centre), upper hemisphere filled markers
    a3.scatter(np.radians(az), 90 - el, c=q, cmap="viridis", vmin=0, vmax=1, s=14,
               marker="o")
    a3.set_rlim(0, 180)
    a3.set_rticks([0, 45, 90, 135, 180])
    a3.set_yticklabels(["+90", "+45", "0", "-45", "-90"])
    a3.set_title("sky plot (radius: elevation)")
    fig.colorbar(sc, ax=[a1, a2], label="quality", shrink=0.8)
    fig.suptitle(f"{title}: {len(ok)} of {len(estimates)} estimates located")
    fig.savefig(path, dpi=110)
    plt.close(fig)
