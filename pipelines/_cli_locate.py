"""``tetraloc locate``: a capture file in, directions out (JSON lines or a table)."""

from __future__ import annotations

import argparse
import math
import sys

from tetraloc import solver

from .files import locate_file
from .locate import Estimate, LocateError, LocateOptions

__all__ = ["add_locate", "parse_band", "print_table_header", "format_row", "plot_estimates"]


def parse_band(text: str) -> tuple[float, float]:
    """``"LO:HI"`` in Hz -> (lo, hi)."""
    try:
        lo_s, hi_s = text.split(":")
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"band must be LO:HI in Hz, e.g. 300:12000; got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
        raise argparse.ArgumentTypeError(f"band must have 0 <= LO < HI (Hz); got {text!r}")
    return lo, hi


def _speed(text: str) -> float:
    try:
        return solver.check_speed(float(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_common(p: argparse.ArgumentParser) -> None:
    """Options shared by ``locate`` and ``listen``."""
    p.add_argument("--array", required=True,
                   help="array: preset 'tetra:EDGE_M' (regular tetrahedron, edge in metres, "
                        "channels 0-3 = vertices a-d) or a JSON file {\"positions_m\": [[x, y, z], ...], "
                        "\"channels\": [...]}")
    p.add_argument("--speed-m-s", type=_speed, required=True, metavar="C",
                   help="speed of propagation in m/s (343 in air at 20 C, about 1482 in water)")
    p.add_argument("--mode", choices=("auto", "ping", "continuous"), default="auto",
                   help="ping: one estimate per detected pulse; continuous: one per analysis block; "
                        "auto (default): decide from the first 2 s")
    p.add_argument("--band", type=parse_band, metavar="LO:HI",
                   help="analysis band in Hz (default: from the signal's spectrum)")
    p.add_argument("--method", choices=solver.METHODS, default="farfield",
                   help="solver: farfield least squares (default), the paper's simplex method, or "
                        "exact (near field, gives range where observable)")
    p.add_argument("--block-s", type=float, default=0.1,
                   help="continuous mode: analysis block length in seconds (default 0.1)")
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
    p.add_argument("--height-sign", type=int, choices=(-1, 1),
                   help="degraded (3-channel) mode: +1 if the source is above the array, -1 below; "
                        "picks one of the two mirror solutions")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object per line per estimate instead of a table")


def options_from_args(args) -> LocateOptions:
    return LocateOptions(
        geometry=solver.load_array(args.array),
        speed_m_s=args.speed_m_s,
        mode=args.mode,
        band_hz=args.band,
        method=args.method,
        block_s=args.block_s,
        weighting=args.weighting,
        limiter=args.limiter,
        period_s=args.period_s,
        carrier_hz=args.carrier_hz,
        edge_window_s=args.edge_window_s,
        min_range_m=args.min_range_m,
        max_range_m=args.max_range_m,
        height_sign=args.height_sign,
    )


def add_locate(sub) -> None:
    p = sub.add_parser(
        "locate",
        help="directions from a capture file (WAV, FLAC, ...)",
        description="Locate the source in a multichannel capture: limiter (optional), band-pass, "
                    "gating on first arrivals (ping mode), GCC delays on all pairs or carrier phase "
                    "for pingers, least-squares fusion, then the solver. One estimate per pulse or "
                    "per analysis block; where none can be made the line says why.",
    )
    p.add_argument("capture", metavar="CAPTURE", help="sound file: WAV, FLAC or anything soundfile reads")
    add_common(p)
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


def format_row(e: Estimate, extra: str = "") -> str:
    notes = e.reason or ", ".join(e.flags)
    if e.mode == "degraded" and e.mirror_azimuth_deg is not None:
        notes = (notes + "; " if notes else "") + (
            f"mirror az {e.mirror_azimuth_deg:.2f} el {e.mirror_elevation_deg:.2f}")
    return (f"{e.time_s:10.4f} {_f(e.azimuth_deg, '.2f', 8)} {_f(e.elevation_deg, '.2f', 7)} "
            f"{_f(e.range_m, '.3f', 9)} {_f(e.azimuth_std_deg, '.3f', 7)} {_f(e.elevation_std_deg, '.3f', 7)} "
            f"{_f(e.quality, '.2f', 7)} {(e.mode or e.status):>8}{extra}  {notes}")


def _progress_bar(total: int, fs: float | None):
    """A tqdm bar on a terminal for long files; None otherwise."""
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, unit="frame", unit_scale=True, desc="locating", file=sys.stderr, leave=False)


def _cmd_locate(args) -> int:
    from .cli import dump_json

    opts = options_from_args(args)
    summary: dict = {}
    bar = None
    state = {"last": 0}

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if args.no_progress:
            return
        if bar is None:
            bar = _progress_bar(total, None)
            if bar is None:
                args.no_progress = True
                return
        bar.update(done - state["last"])
        state["last"] = done

    estimates = []
    try:
        for e in locate_file(args.capture, opts, progress=progress, summary=summary):
            if not args.json and not estimates:
                print_table_header()
            estimates.append(e)
            if args.json:
                print(dump_json(e.to_dict()), flush=True)
            else:
                print(format_row(e), flush=True)
    except LocateError:
        raise
    finally:
        if bar is not None:
            bar.close()
    ok = sum(e.status == "ok" for e in estimates)
    msg = (f"{summary.get('mode', '?')} mode, {summary.get('duration_s', 0):.2f} s at "
           f"{summary.get('fs_hz', 0):g} Hz: {ok} of {len(estimates)} estimates located")
    if summary.get("skipped_nonfinite"):
        msg += f"; {summary['skipped_nonfinite']} skipped for NaN/inf samples"
    if summary.get("frames_read", 0) < summary.get("frames_expected", 0):
        msg += f"; the file ended after {summary['frames_read']} of {summary['frames_expected']} frames"
    print(msg, file=sys.stderr)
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
    a3 = fig.add_subplot(gs[:, 1], projection="polar")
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
