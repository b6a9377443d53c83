"""The ``tetraloc`` command line.

Every subcommand prints what went wrong as one line, ``tetraloc: error: ...``,
and exits non-zero; it never shows a traceback for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence

from tetraloc import solver
from tetraloc.errors import InputError, TetralocError

from ._json import dump_json  # noqa: F401  (re-exported: the subcommands print with it)

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2


class CliError(InputError):
    """An error the user can fix; printed as one line."""


# -- subcommands ------------------------------------------------------------------
def positive_number(unit: str, kind: Callable[[str], float] = float) -> Callable[[str], float]:
    """An argparse type: a finite number > 0 (``kind`` float or int), with ``unit`` in the error."""

    def conv(text: str) -> float:
        try:
            v = kind(text)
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
    p.add_argument("--edge-m", type=positive_number("metres"), default=0.5,
                   help="edge length of the tetrahedron in metres (default 0.5)")
    p.add_argument("--best-vertex", action="store_true",
                   help="simplex: read each direction from the best-range vertex (paper "
                        "Section 6) instead of keeping d up")
    p.add_argument("--distances-m", type=positive_number("metres"), nargs="+", metavar="D",
                   help="source distances in metres (default: 1 10 100 ... 1000000)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="DIR",
                   help="write bearing- and elevation-error grids (PNG) into DIR")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    from .sweep import PAPER_DISTANCES_M, format_table, plot_sweep, run_sweep

    if args.plot:  # before the sweep, not after it
        if os.path.exists(args.plot) and not os.path.isdir(args.plot):
            raise CliError(f"--plot {args.plot!r} is a file; give a folder for the figures")
        import importlib.util

        if importlib.util.find_spec("matplotlib") is None:
            raise CliError("--plot needs matplotlib: pip install 'tetraloc[plot]' (or leave out --plot)")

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
        help="locate the bundled sample captures and show the paper's sweep in brief",
        description="Locates the sample captures shipped with tetraloc (a broadband source in air, "
                    "a 37.5 kHz pinger in water with a surface echo, a near source with range) "
                    "against their simulated truth, then prints the paper's simulation sweep for "
                    "the simplex and the exact solver.",
    )
    p.add_argument("--no-sweep", action="store_true", help="only the captures")
    p.set_defaults(func=_cmd_demo)


#: bundled capture -> (array, speed m/s, method) it is located with
_DEMO_CAPTURES: dict[str, tuple[str, float, solver.Method]] = {
    "noise_air": ("tetra:0.1", 343.0, "farfield"),
    "pinger_water": ("tetra:0.05", 1482.0, "farfield"),
    "near_source": ("tetra:0.5", 343.0, "exact"),
}


def _cmd_demo(args) -> int:
    import numpy as np

    from .files import locate_file
    from .locate import LocateOptions
    from .simulate import bundled_captures, truth_path
    from .sweep import format_table, run_sweep

    caps = bundled_captures()
    print("tetraloc demo: locating the bundled captures (data/README.md says how each was made)\n")
    for name, (array, c, method) in _DEMO_CAPTURES.items():
        path = caps.get(name)
        if path is None:
            print(f"{name}: not installed, skipped")
            continue
        with open(truth_path(path), encoding="utf-8") as fh:
            truth = json.load(fh)
        u = solver.direction_vector(math.radians(truth["azimuth_deg"]), math.radians(truth["elevation_deg"]))
        opts = LocateOptions(geometry=solver.load_array(array), speed_m_s=c, method=method)
        summary: dict = {}
        ests = list(locate_file(path, opts, summary=summary))
        ok = [e for e in ests if e.status == "ok"]
        errs = []
        for e in ok:
            if e.azimuth_deg is None or e.elevation_deg is None:  # an ok estimate has both
                continue
            v = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
            errs.append(math.degrees(math.acos(min(1.0, float(np.dot(u, v))))))
        rng = truth.get("range_m")
        print(f"{name}: {os.path.basename(path)}, {summary['duration_s']:.2f} s at {summary['fs_hz']:g} Hz, "
              f"--array {array} --speed-m-s {c:g} --method {method}")
        print(f"  truth   azimuth {truth['azimuth_deg']:.2f} deg, elevation {truth['elevation_deg']:.2f} deg"
              + (f", range {rng:g} m" if rng is not None and math.isfinite(rng) else ""))
        if ok:
            az = np.array([e.azimuth_deg for e in ok])
            el = np.array([e.elevation_deg for e in ok])
            line = (f"  located azimuth {np.median(az):.2f} deg, elevation {np.median(el):.2f} deg (median of "
                    f"{len(ok)} {summary['mode']} estimates); error median {np.median(errs):.3f} deg, "
                    f"worst {max(errs):.3f} deg")
            ranges = [e.range_m for e in ok if e.range_m is not None and math.isfinite(e.range_m)]
            if ranges:
                line += f"; range {np.median(ranges):.3f} m"
            print(line)
        else:
            print("  nothing located")
        print()
    if not args.no_sweep:
        print("The paper's simulation protocol (Section 8): positional error (Eq. 16) in cm per distance.\n")
        sweeps: tuple[solver.Method, ...] = ("simplex", "exact")
        for method in sweeps:
            print(format_table(run_sweep(method)))
            print()
    return 0


def _add_synth(sub) -> None:
    from ._cli_locate import parse_band
    from ._cli_medium import add_speed_options
    from .simulate import SIGNAL_KINDS, SUBTYPES, WINDOWS

    def number(unit: str) -> Callable[[str], float]:
        # only "is it a number" here; the ranges are checked by the simulator, whose errors are one line
        def conv(text: str) -> float:
            try:
                v = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{text!r} is not a number ({unit})") from None
            if math.isnan(v):
                raise argparse.ArgumentTypeError(f"{text!r} is not a number ({unit})")
            return v

        return conv

    p = sub.add_parser(
        "synth",
        help="simulate a capture of a source seen by the array and write it as WAV/FLAC (+ truth JSON)",
        description=(
            "Simulate a multichannel capture: exact spherical wavefronts (or a plane wave), exact "
            "fractional delays (frequency-domain phase shift; no rounding to samples), 1/r spreading "
            "(gain 1 at the array centroid), optional reflecting planes (image sources), sensor position "
            "errors, channel gain and delay errors, and white Gaussian noise at a stated SNR. Writes OUT "
            "(.wav or .flac) and OUT.json with the truth and the full command line that re-makes it. "
            "Time 0 of the capture is when the source's time 0 reaches the array centroid."
        ),
        epilog=(
            "SNR: 10 log10(P_s / sigma^2), sigma^2 the per-channel noise variance (full band 0..fs/2), P_s the "
            "source's mean square at the centroid (direct path, gain 1) over its on-time in the capture "
            "(pulses for ping/chirp, whole capture for noise). Example: tetraloc synth ping.flac --array "
            "tetra:0.05 --speed-m-s 1482 --azimuth-deg 60 --elevation-deg -5 --range-m 30 --signal ping "
            "--f0-hz 37500 --samplerate-hz 192000 --period-s 0.25 --snr-db 20 --surface-m 2"
        ),
    )
    acts = [
        p.add_argument("out", metavar="OUT", help="output sound file, .wav or .flac; the truth goes to OUT.json"),
        p.add_argument("--array", required=True,
                       help="array: preset 'tetra:EDGE_M' (regular tetrahedron, edge in metres), 'mic:em32' (the "
                            "DCASE MIC format: four em32 capsules on a rigid 4.2 cm sphere), 'sphere-tetra:RADIUS_M' "
                            "(the tetrahedron on a rigid sphere of that radius) or a JSON file; on a rigid sphere "
                            "every path is filtered by the sphere's exact scattering"),
        add_speed_options(p, number("m/s"), "speed of propagation in m/s (343 air, about 1482 water)", metavar=None),
        p.add_argument("--azimuth-deg", type=number("degrees"), required=True,
                       help="source azimuth (bearing) in degrees, from +x towards +y"),
        p.add_argument("--elevation-deg", type=number("degrees"), required=True,
                       help="source elevation in degrees above the xy-plane, -90..90"),
        p.add_argument("--range-m", type=number("metres"), default=math.inf,
                       help="source distance from the array centroid in metres (default inf: a plane wave)"),
        p.add_argument("--signal", required=True, metavar="{" + ",".join(SIGNAL_KINDS) + "}",
                       help="source waveform: ping (tone burst), chirp (linear sweep pulses), noise "
                            "(band-limited Gaussian, continuous), wav (a mono file given by --source-wav); "
                            "radio (OUT.sigmf-meta): cw, am (speech-like voice), fm, or noise (a wideband "
                            "reference, with --reference)"),
        p.add_argument("--f0-hz", type=number("Hz"),
                       help="ping: carrier frequency in Hz (required); chirp: start frequency in Hz (required)"),
        p.add_argument("--f1-hz", type=number("Hz"),
                       help="chirp: end frequency in Hz (required for chirp)"),
        p.add_argument("--band-hz", type=parse_band, metavar="LO:HI",
                       help="noise: band edges in Hz, e.g. 100:20000 (default 100 Hz to 0.45 x the rate)"),
        p.add_argument("--pulse-s", type=number("seconds"),
                       help="ping/chirp: pulse length in seconds, window included (default 0.004 ping, 0.01 chirp)"),
        p.add_argument("--period-s", type=number("seconds"), default=1.0,
                       help="ping/chirp: pulse repetition period in seconds (default 1)"),
        p.add_argument("--first-s", type=number("seconds"),
                       help="ping/chirp: start of the first pulse at the centroid, seconds into the capture "
                            "(default 0.1 x period); wav: start of the waveform (default 0)"),
        p.add_argument("--window", metavar="{" + ",".join(WINDOWS) + "}", default="tukey",
                       help="ping/chirp: pulse envelope (default tukey: flat top, raised-cosine edges)"),
        p.add_argument("--taper", type=number("fraction"), default=0.1,
                       help="tukey window: fraction of the pulse in the two tapers, 0..1 (default 0.1)"),
        p.add_argument("--source-wav", metavar="PATH",
                       help="wav: mono sound file used as the source waveform (resampled to --fs, peak 1)"),
        p.add_argument("--snr-db", type=number("dB"),
                       help="signal-to-noise ratio in dB (definition below; default: no noise)"),
        p.add_argument("--samplerate-hz", dest="fs", type=number("Hz"), default=48000.0,
                       help="sampling rate in Hz (default 48000)"),
        p.add_argument("--duration-s", type=number("seconds"), default=1.0,
                       help="capture length in seconds (default 1)"),
        p.add_argument("--seed", type=int, default=0,
                       help="seed of the source noise, the additive noise and (unless --error-seed) the errors "
                            "(default 0)"),
        p.add_argument("--surface-m", type=number("metres"),
                       help="reflecting surface (plane z = H) H metres above the array centroid, e.g. a water "
                            "surface"),
        p.add_argument("--surface-coef", type=number("ratio"), default=-1.0,
                       help="reflection coefficient of --surface-m (default -1, pressure release)"),
        p.add_argument("--floor-m", type=number("metres"),
                       help="reflecting floor (plane z = -D) D metres below the array centroid"),
        p.add_argument("--floor-coef", type=number("ratio"), default=1.0,
                       help="reflection coefficient of --floor-m (default +1, rigid)"),
        p.add_argument("--plane", action="append", metavar="NX,NY,NZ,OFFSET_M,COEF",
                       help="extra reflecting plane {x: n.x = OFFSET_M} (normal n, offset in metres, "
                            "reflection coefficient); repeatable"),
        p.add_argument("--position-error-m", type=number("metres"), default=0.0,
                       help="sensor position error: standard deviation in metres per coordinate (default 0)"),
        p.add_argument("--gain-error-db", default="0",
                       help="channel gain error in dB: one number = standard deviation of a seeded draw, or "
                            "comma-separated per-sensor values (default 0)"),
        p.add_argument("--delay-error-s", default="0",
                       help="channel delay error in seconds: one number = standard deviation, or "
                            "comma-separated per-sensor values (default 0)"),
        p.add_argument("--error-seed", type=int,
                       help="seed of the position, gain and delay errors (default: derived from --seed)"),
        p.add_argument("--subtype", metavar="{" + ",".join(SUBTYPES) + "}", default="PCM_24",
                       help="sample format (default PCM_24; FLAC: PCM_16 or PCM_24). Integer formats are "
                            "peak-normalised to -1 dBFS; the scale is in OUT.json"),
        # radio: OUT.sigmf-meta, a four-channel SigMF capture of a narrowband emitter (complex baseband)
        p.add_argument("--center-hz", type=number("Hz"),
                       help="radio (OUT.sigmf-meta): centre (tuning) frequency in Hz (required for radio)"),
        p.add_argument("--signal-hz", type=number("Hz"),
                       help="radio: the emitter's offset from --center-hz in Hz (default 0)"),
        p.add_argument("--deviation-hz", type=number("Hz"),
                       help="radio, fm: peak frequency deviation in Hz (default 5000)"),
        p.add_argument("--phase-offsets-deg", metavar="A,B,C,D",
                       help="radio: per-channel phase offsets in degrees (cables, receivers; default 0)"),
        p.add_argument("--interferer", metavar="{cw,am,fm}",
                       help="radio: a co-channel interferer of this kind from another direction"),
        p.add_argument("--interferer-db", type=number("dB"),
                       help="radio: the interferer's level relative to the emitter in dB (default -6)"),
        p.add_argument("--interferer-azimuth-deg", type=number("degrees"),
                       help="radio: the interferer's azimuth in degrees (default the emitter's + 180)"),
        p.add_argument("--interferer-elevation-deg", type=number("degrees"),
                       help="radio: the interferer's elevation in degrees (default 0)"),
        p.add_argument("--interferer-hz", type=number("Hz"),
                       help="radio: the interferer's offset from --center-hz in Hz (default the emitter's + 1000: "
                            "two carriers exactly on one frequency beat coherently over a whole block)"),
        p.add_argument("--reference", action="store_const", const=True, default=None,
                       help="radio: a common reference split to every channel (the same samples, no direction), "
                            "for `tetraloc calibrate --phase-cal`; --phase-offsets-deg and --channel-delays-s "
                            "are what it measures"),
        p.add_argument("--channel-delays-s", metavar="A,B,C,D",
                       help="radio: per-channel group delays after the mixer in seconds (receivers; default 0)"),
        p.add_argument("--key-s", metavar="ON,OFF",
                       help="radio: key the emitter on for ON seconds and off for OFF, repeatedly (push-to-talk; "
                            "default: always on)"),
        p.add_argument("--datatype", metavar="{cf32_le,ci16_le,ci8,rf32_le,...}",
                       help="radio: SigMF sample format (default cf32_le; real ones write the in-phase part)"),
    ]
    p.add_argument("--force", action="store_true", help="overwrite OUT (and its truth JSON) if it exists")
    p.add_argument("--fs", dest="fs", type=number("Hz"), help=argparse.SUPPRESS, default=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_synth, synth_actions=acts)


def _cmd_synth(args) -> int:
    import shlex

    from . import simulate as S
    from ._cli_medium import resolve_speed

    def canonical() -> list[str]:
        # the canonical command: every option spelled out, so that the file can be re-made exactly
        words = ["tetraloc", "synth", args.out]
        for act in args.synth_actions:
            if not act.option_strings:
                continue
            v = getattr(args, act.dest)
            if v is None:
                continue
            if v is True:  # a flag
                words.append(act.option_strings[0])
                continue
            if act.dest == "band_hz":  # LO:HI, as --band-hz is spelled everywhere
                v = f"{v[0]!r}:{v[1]!r}"
            fmt = [repr(x) if isinstance(x, float) else str(x) for x in (v if isinstance(v, list) else [v])]
            if isinstance(v, list) and act.nargs is None:  # a repeatable option (--plane)
                for item in fmt:
                    words += [act.option_strings[0], item]
            else:
                words += [act.option_strings[0], *fmt]
        return words

    from .radio import is_sigmf_path

    if is_sigmf_path(args.out):
        return _synth_radio(args, canonical)
    resolve_speed(args, "synth")  # the canonical command below spells the speed out as --speed-m-s
    fs = args.fs
    first = args.first_s
    if not (math.isfinite(fs) and fs > 0):
        raise CliError(f"--samplerate-hz must be a positive sampling rate in Hz; got {fs:g}")
    S.check_output(args.out, args.subtype)
    if not args.force and os.path.exists(args.out):
        raise CliError(f"{args.out!r} exists; add --force to overwrite it and {S.truth_path(args.out)!r}")
    if args.signal not in S.SIGNAL_KINDS:
        raise CliError(f"unknown --signal {args.signal!r}; choose one of {', '.join(S.SIGNAL_KINDS)}")
    for opt, v in (("--surface-m", args.surface_m), ("--floor-m", args.floor_m)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise CliError(f"{opt} must be a positive distance in metres from the array centroid; got {v:g}")
    pulse = {} if args.pulse_s is None else {"pulse_s": args.pulse_s}
    gate = dict(period_s=args.period_s, first_s=first, window=args.window, taper=args.taper, **pulse)
    if args.signal in ("ping", "chirp") and args.f0_hz is None:
        raise CliError(f"--signal {args.signal} needs --f0-hz (the {'carrier' if args.signal == 'ping' else 'start'} "
                       "frequency in Hz)")
    sig: S.SourceSignal
    if args.signal == "ping":
        sig = S.Ping(f0_hz=args.f0_hz, **gate)
    elif args.signal == "chirp":
        if args.f1_hz is None:
            raise CliError("--signal chirp needs --f1-hz (the end frequency in Hz)")
        sig = S.Chirp(f0_hz=args.f0_hz, f1_hz=args.f1_hz, **gate)
    elif args.signal == "noise":
        lo, hi = args.band_hz if args.band_hz else (100.0, 0.45 * fs)
        sig = S.BandNoise(lo, hi)
    else:
        if not args.source_wav:
            raise CliError("--signal wav needs --source-wav PATH (a mono sound file)")
        sig = S.load_waveform(args.source_wav, fs, start_s=first or 0.0)
    planes = []
    if args.surface_m is not None:
        planes.append(S.Plane.surface(args.surface_m, args.surface_coef))
    if args.floor_m is not None:
        planes.append(S.Plane.floor(args.floor_m, args.floor_coef))
    for text in args.plane or ():
        try:
            nx, ny, nz, off, coef = (float(v) for v in text.split(","))
        except ValueError:
            raise CliError(f"--plane {text!r}: give five comma-separated numbers NX,NY,NZ,OFFSET_M,COEF") from None
        planes.append(S.Plane((nx, ny, nz), off, coef, f"plane {text}"))
    cap = S.simulate_capture(
        args.array, args.speed_m_s, sig,
        azimuth=math.radians(args.azimuth_deg), elevation=math.radians(args.elevation_deg), range_m=args.range_m,
        fs_hz=fs, duration_s=args.duration_s, snr_db=args.snr_db, seed=args.seed, reflectors=planes,
        position_error_m=args.position_error_m,
        gain_error_db=S.parse_channel_values(args.gain_error_db, "--gain-error-db", "dB"),
        delay_error_s=S.parse_channel_values(args.delay_error_s, "--delay-error-s", "s"),
        error_seed=args.error_seed,
    )
    truth = S.write_capture(cap, args.out, subtype=args.subtype, command=shlex.join(canonical()))
    print(f"wrote {args.out} ({cap.samples.shape[1]} channels, {cap.n_samples} samples at {fs:g} Hz, "
          f"{truth['file']['subtype']}) and {S.truth_path(args.out)}", file=sys.stderr)
    return 0


def _four_numbers(text: str | None, option: str, unit: str, count: int = 4) -> tuple[float, ...] | None:
    """``A,B,C,D`` (``count`` comma-separated finite numbers) of a radio synth option, or None."""
    if text is None:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != count or not all(math.isfinite(x) for x in v):
        raise CliError(f"{option} {text!r}: give {count} comma-separated numbers ({unit})")
    return v


def _synth_radio(args, canonical: Callable[[], list[str]]) -> int:
    """``tetraloc synth OUT.sigmf-meta``: a four-channel SigMF capture of a narrowband emitter."""
    import shlex

    from ._cli_medium import resolve_speed
    from .radio import sigmf_paths
    from .simulate import radio as R

    resolve_speed(args, "synth", notice=False, radio=True)
    if args.center_hz is None:
        raise CliError("a radio capture (OUT.sigmf-meta) needs --center-hz F, the centre (tuning) frequency in Hz")
    if args.signal not in R.RADIO_SIGNALS and not (args.reference and args.signal == "noise"):
        raise CliError(f"--signal {args.signal!r} is not a radio emitter; for OUT.sigmf-meta choose one of "
                       f"{', '.join(R.RADIO_SIGNALS)} (or noise, a wideband reference, with --reference)")
    if not math.isinf(args.range_m):
        raise CliError("radio captures are plane waves for now: leave out --range-m")
    meta, data = sigmf_paths(args.out)
    if not args.force and (os.path.exists(meta) or os.path.exists(data)):
        raise CliError(f"{meta!r} exists; add --force to overwrite it, {data!r} and the truth JSON")
    parent = os.path.dirname(os.path.abspath(meta))
    if not os.path.isdir(parent):
        raise CliError(f"cannot write {meta!r}: directory {parent!r} does not exist")
    offsets = _four_numbers(args.phase_offsets_deg, "--phase-offsets-deg", "degrees")
    delays = _four_numbers(args.channel_delays_s, "--channel-delays-s", "seconds")
    key = _four_numbers(args.key_s, "--key-s", "seconds", count=2)
    if key is not None and not (key[0] > 0 and key[1] >= 0):
        raise CliError(f"--key-s {args.key_s!r}: give ON > 0 and OFF >= 0 seconds, e.g. --key-s 0.5,0.5")
    dev = 5000.0 if args.deviation_hz is None else args.deviation_hz
    off = 0.0 if args.signal_hz is None else args.signal_hz
    emitter = R.Emitter(args.signal, off, math.radians(args.azimuth_deg), math.radians(args.elevation_deg), 1.0, dev,
                        **({} if key is None else {"key_on_s": key[0], "key_off_s": key[1]}))
    intf = None
    if args.interferer is not None:
        if args.interferer not in R.RADIO_SIGNALS:
            raise CliError(f"--interferer {args.interferer!r}: choose one of {', '.join(R.RADIO_SIGNALS)}")
        db = -6.0 if args.interferer_db is None else args.interferer_db
        az = args.azimuth_deg + 180.0 if args.interferer_azimuth_deg is None else args.interferer_azimuth_deg
        el = 0.0 if args.interferer_elevation_deg is None else args.interferer_elevation_deg
        ioff = off + 1000.0 if args.interferer_hz is None else args.interferer_hz
        intf = R.Emitter(args.interferer, ioff, math.radians(az), math.radians(el), 10.0 ** (db / 20.0), dev)
    cap = R.simulate_radio(args.array, emitter, center_hz=args.center_hz, fs_hz=args.fs, duration_s=args.duration_s,
                           snr_db=args.snr_db, phase_offsets_deg=offsets, interferer=intf, seed=args.seed,
                           speed_m_s=args.speed_m_s, channel_delays_s=delays, reference=bool(args.reference))
    R.write_sigmf(cap, meta, datatype=args.datatype or "cf32_le", command=shlex.join(canonical()))
    from .simulate import truth_path

    print(f"wrote {meta} + {os.path.basename(data)} ({cap.samples.shape[1]} channels, {cap.samples.shape[0]} "
          f"samples at {args.fs:g} Hz, {args.datatype or 'cf32_le'}, centre {args.center_hz / 1e6:.6g} MHz) and "
          f"{truth_path(meta)}", file=sys.stderr)
    return 0


def _add_locate(sub) -> None:
    from ._cli_locate import add_locate

    add_locate(sub)


def _add_listen(sub) -> None:
    from ._cli_listen import add_listen

    add_listen(sub)


def _add_batch(sub) -> None:
    from ._cli_batch import add_batch

    add_batch(sub)


def _add_calibrate(sub) -> None:
    from ._cli_calibrate import add_calibrate

    add_calibrate(sub)


def _add_devices(sub) -> None:
    from ._cli_listen import add_devices

    add_devices(sub)


def _add_pulse(sub) -> None:
    from ._cli_sonar import add_pulse

    add_pulse(sub)


def _add_sonar(sub) -> None:
    from ._cli_sonar import add_sonar

    add_sonar(sub)


_COMMANDS: list[Callable] = [_add_batch, _add_calibrate, _add_demo, _add_devices, _add_listen, _add_locate,
                             _add_pulse, _add_sonar, _add_sweep, _add_synth]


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
    parser.set_defaults(_subparsers=sub.choices)
    return parser


def _legacy_band(argv: list[str]) -> list[str]:
    """``synth --band-hz LO HI`` (the old two-number form) -> ``--band-hz LO:HI``."""

    def num(t: str) -> bool:
        try:
            float(t)
        except ValueError:
            return False
        return True

    if argv[:1] != ["synth"]:
        return argv
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] == "--band-hz" and i + 2 < len(argv) and num(argv[i + 1]) and num(argv[i + 2]):
            out += ["--band-hz", f"{argv[i + 1]}:{argv[i + 2]}"]
            i += 3
            continue
        out.append(argv[i])
        i += 1
    return out


#: subcommands that run numba kernels (the first run compiles them)
_COMPILING = {"calibrate", "demo", "listen", "locate", "sonar", "sweep", "synth"}


class _CompileNotice:
    """Says once per process, on stderr, that numba is compiling (the first run's silence explained).

    A listener of numba's ``numba:compile`` event, which fires only when a kernel is not
    in the on-disk cache and really compiles; printed through tqdm so that a progress bar
    on the terminal is cleared first and redrawn after.
    """

    registered = False
    said = False

    @classmethod
    def register(cls) -> None:
        if cls.registered:
            return
        from numba.core import event

        class Listener(event.Listener):
            def on_start(self, ev: event.Event) -> None:
                cls.say()

            def on_end(self, ev: event.Event) -> None:
                pass

        event.register("numba:compile", Listener())
        cls.registered = True

    @classmethod
    def say(cls) -> None:
        if cls.said:
            return
        cls.said = True
        from tqdm import tqdm

        from tetraloc import _numba

        how = ("once; later runs load them from the cache" if _numba.CACHE else
               "on every run, as TETRALOC_NUMBA_CACHE=0 turns the cache off")
        tqdm.write(f"tetraloc: compiling kernels, {how} (about a minute)", file=sys.stderr)
        sys.stderr.flush()


def _unknown_flags(p: argparse.ArgumentParser, words: list[str], always: bool = False) -> None:
    """Exit with ``p``'s usage if any of ``words`` is no flag of ``p`` (a prefix of one is fine)."""
    import difflib

    known = [o for a in p._actions for o in a.option_strings]
    shown = [o for a in p._actions for o in a.option_strings if a.help != argparse.SUPPRESS]
    bad = [w for w in words if always or not any(k.startswith(w.split("=")[0]) for k in known)]
    if not bad:
        return
    hints = []
    for w in bad:
        close = difflib.get_close_matches(w.split("=")[0], shown, n=1) if w.startswith("-") else []
        hints.append(f"{w} (did you mean {close[0]}?)" if close else w)
    p.error(f"unrecognized arguments: {' '.join(hints)}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = _legacy_band(list(sys.argv[1:] if argv is None else argv))
    subs = parser.parse_args([])._subparsers
    sub = subs.get(argv[0]) if argv else None
    if sub is not None:  # unknown flags first, before "required" complaints, with the subcommand's usage
        _unknown_flags(sub, [w for w in argv[1:argv.index("--") if "--" in argv else len(argv)]
                             if w.startswith("--")])
    args, extra = parser.parse_known_args(argv)
    if extra:
        _unknown_flags(subs.get(args.command) or parser, extra, always=True)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        if args.command in _COMPILING:
            _CompileNotice.register()
        return int(args.func(args) or 0)
    except BrokenPipeError:  # e.g. `tetraloc locate ... | head`: the reader left, not an error
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keeps the interpreter's flush quiet
        except OSError:  # pragma: no cover
            pass
        return 0
    except KeyboardInterrupt:
        print("tetraloc: interrupted", file=sys.stderr)
        return 130
    except (TetralocError, OSError) as exc:  # bad input, a device, a file system: one line, exit 2
        print(f"tetraloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
