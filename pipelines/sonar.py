"""Spherical sonar (paper Section 3.6, SPEC 5): pulse echoes of a centroid transmitter into a 3D point map.

A transmitter at the array centroid sends a pulse; sample 0 of a capture is the
transmit instant (or ``t0_s``), and with a repetition ``period_s`` every period
holds one ping. For each ping the four receive buffers go through

1. **matched filter** against the pulse (FFT, analytic output, normalised so
   that an echo ``a * pulse`` peaks at ``a``; :class:`dsp.MatchedFilter`);
2. **blanking** of the direct blast: lags before ``blank_s`` (default: the
   pulse length plus the transit from the transmitter to the farthest
   receiver plus two compressed widths, when the blast's correlation has
   died away) and after the ``max_range_m`` round trip are not searched and
   do not train the CFAR;
3. **detection**: local maxima of the envelope above a cell-averaging CFAR
   threshold (``pfa`` per independent cell, training and guard cells sized in
   compressed-pulse widths), never below ``-ln(pfa)`` times the channel's
   median noise power nor ``dynamic_range_db`` below its strongest echo;
   peaks that the pulse's own range sidelobes explain (the autocorrelation
   envelope around a stronger peak, plus ``sidelobe_margin_db``) are dropped;
   each peak's time is refined on the band-limited interpolant
   (:func:`dsp.refine_peaks`);
4. **association**: strongest detection first, one arrival per receiver such
   that every pair obeys the geometric bound ``|t_i - t_j| <= |s_i - s_j| / c``
   (plus a margin of two samples and a quarter compressed width); among
   several admissible sets the one whose arrival differences best fit a
   plane wave (``|pinv(S) r'|`` closest to 1) wins;
5. **solve**: the direction from :func:`solver.solve_delays` on the arrival
   differences, the range ``c * mean(t) / 2``, then the exact round-trip
   geometry ``c t_k = |p - q| + |p - s_k|`` (transmitter q, receiver k at s_k;
   4 equations, 3 unknowns) by Gauss-Newton from that start. Sets whose
   residual exceeds ``residual_tol_m`` are dropped as mis-associated.

Pulse-length check (:func:`check_pulse`)
----------------------------------------
The paper asks for a receiver spacing greater than the pulse width. What
matters after pulse compression is the *compressed* pulse: its -3 dB main-lobe
width ``tau_c`` (about 0.89 / bandwidth for a chirp, about 0.6 x the length of
a CW burst), in space ``c * tau_c``. Arrivals of one echo differ across the
array by at most ``spacing / c``; if ``c * tau_c`` is not below the smallest
receiver spacing, the differences that carry the direction are smaller than
the peak they are read from, and two reflectors whose echoes fall within one
transit time merge into one peak, so association is no longer clean. The
check warns then (a long CW burst typically breaks it; a long chirp of wide
band does not, although its uncompressed length in space exceeds the spacing),
and processing goes on the same way -- the peak times are still the best
estimates the data give.

Outputs
-------
A :class:`PointMap` per ping and one for all pings: ``x_m, y_m, z_m`` (array
frame, metres), ``range_m`` (from the transmitter), ``azimuth_deg``,
``elevation_deg`` (seen from the transmitter), ``strength_db`` (echo amplitude
as received, mean over the receivers, dB re the pulse template's amplitude:
0 dB is an echo as strong as the pulse file), ``time_s`` (capture time of the
echo: the transmit instant plus the mean round-trip time). Written as CSV or
PLY (:func:`write_points`), plotted by :func:`plot_points`.

Measured (tests/test_sonar.py): eight simulated point reflectors 2.6-30 m away
in water (0.5 m tetrahedron, 192 kHz, 2 ms 20-60 kHz chirp, noise 1e-3 of the
pulse) come back within 0.002 % of range and 0.32 degree; the six first-order
wall echoes of a pyroomacoustics room (48 kHz, 2-12 kHz chirp, walls 1.2-3.6 m
from the centroid) within 0.06-0.55 % of range and 1.8 degrees -- a wall is an
image source, not a point, and the point model absorbs the difference (about
|s_perp|^2 / 4d in the range differences) as a small tilt. Reflectors whose
echoes arrive within one transit time of each other at different directions
(ranges closer than about half the aperture) are not separated.

Speed (benchmarks/sonar_speed.py, one shared core): about 100-130 pings per
second for 4 channels at 192 kHz with 50 ms listening windows and 8 echoes per
ping (5-6 x real time), from memory or from a WAV file.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import find_peaks

from tetraloc import dsp
from tetraloc._validate import check_positive
from tetraloc.errors import InputError
from tetraloc import solver
from tetraloc.solver import ArrayGeometry

from .simulate import simulate_echoes

__all__ = [
    "PULSE_KINDS",
    "POINT_COLUMNS",
    "SonarError",
    "make_pulse",
    "write_pulse",
    "load_pulse",
    "PulseCheck",
    "check_pulse",
    "SonarOptions",
    "PointMap",
    "PingMap",
    "SonarResult",
    "SonarProcessor",
    "sonar_capture",
    "sonar_file",
    "round_trip_times",
    "solve_round_trip",
    "simulate_echoes",
    "write_points",
    "read_points",
    "plot_points",
]

PulseKind = Literal["chirp", "hyperbolic", "cw"]
#: Pulses :func:`make_pulse` makes: linear chirp, hyperbolic chirp, CW burst.
PULSE_KINDS: tuple[str, ...] = ("chirp", "hyperbolic", "cw")
#: Columns of a point map, in file order (CSV header, PLY vertex properties).
POINT_COLUMNS: tuple[str, ...] = (
    "x_m", "y_m", "z_m", "range_m", "azimuth_deg", "elevation_deg", "strength_db", "time_s",
)


class SonarError(InputError):
    """A capture, pulse or option the sonar cannot use; the message says why and how to fix it."""


# -- pulses --------------------------------------------------------------------------------
def make_pulse(
    kind: PulseKind,
    fs_hz: float,
    duration_s: float,
    f0_hz: float,
    f1_hz: float | None = None,
    *,
    window: str = "tukey",
    taper: float = 0.2,
) -> NDArray[np.float64]:
    """A sonar pulse sampled at ``fs_hz``: samples at t = i / fs, i = 0 .. round(duration * fs) - 1.

    Parameters
    ----------
    kind : {"chirp", "hyperbolic", "cw"}
        ``chirp``: linear frequency sweep f0 -> f1; ``hyperbolic``: hyperbolic
        sweep (instantaneous period linear in time; Doppler tolerant);
        ``cw``: tone burst at f0.
    fs_hz : float > 0
        Sampling rate, Hz.
    duration_s : float > 0
        Pulse length (the window's full length), seconds.
    f0_hz, f1_hz : float
        Start and end frequency in Hz (``f1_hz`` not used for ``cw``). Both
        below the Nyquist frequency; a hyperbolic sweep needs both > 0.
    window : {"tukey", "hann", "rect"}, taper : float in [0, 1]
        Envelope (:func:`pipelines.simulate.pulse_window`); a taper lowers the
        range sidelobes of the compressed pulse.

    Returns
    -------
    ndarray of float64, unit peak amplitude
    """
    from scipy.signal import chirp

    from ._signals import WINDOWS, pulse_window

    fs = check_positive(fs_hz, "sampling rate fs_hz", "Hz")
    T = check_positive(duration_s, "pulse duration duration_s", "s")
    if kind not in PULSE_KINDS:
        raise SonarError(f"unknown pulse kind {kind!r}; choose one of {', '.join(PULSE_KINDS)}")
    if window not in WINDOWS:
        raise SonarError(f"unknown pulse window {window!r}; choose one of {', '.join(WINDOWS)}")
    if not (0.0 <= float(taper) <= 1.0):
        raise SonarError(f"taper must be a fraction in [0, 1]; got {taper!r}")
    n = int(round(T * fs))
    if n < 2:
        raise SonarError(f"a {T:g} s pulse at {fs:g} Hz has {n} sample(s); make it longer or sample faster")
    f0 = check_positive(f0_hz, "f0_hz", "Hz")
    nyq = 0.5 * fs
    freqs = [f0]
    if kind != "cw":
        if f1_hz is None:
            raise SonarError(f"a {kind} pulse needs an end frequency f1_hz (--f1-hz)")
        freqs.append(check_positive(f1_hz, "f1_hz", "Hz"))
        if freqs[1] == f0:
            raise SonarError(f"a {kind} needs f1_hz != f0_hz; for a single frequency use kind 'cw'")
    if max(freqs) >= nyq:
        raise SonarError(
            f"pulse frequency {max(freqs):g} Hz is at or above the Nyquist frequency {nyq:g} Hz of "
            f"--fs {fs:g}; sample above {2 * max(freqs):g} Hz or lower the frequency"
        )
    t = np.arange(n) / fs
    if kind == "cw":
        x = np.sin(2.0 * np.pi * f0 * t)
    else:
        x = chirp(t, f0, T, freqs[1], method="linear" if kind == "chirp" else "hyperbolic", phi=-90.0)
    w = pulse_window((np.arange(n) + 0.5) / n, window, float(taper))
    x = x * w
    return x / np.max(np.abs(x))


def write_pulse(path: str | os.PathLike, pulse: ArrayLike, fs_hz: float, *, subtype: str = "FLOAT") -> None:
    """Write a pulse as a mono sound file (WAV/FLAC by extension; FLOAT WAV keeps it exact)."""
    import soundfile as sf

    from .simulate import check_output

    p = os.fspath(path)
    _, st = check_output(p, subtype)
    fs = check_positive(fs_hz, "fs_hz", "Hz")
    if abs(fs - round(fs)) > 1e-9 * fs:
        raise SonarError(f"sound files need an integer sampling rate; got {fs!r} Hz")
    x = np.asarray(pulse, dtype=np.float64)
    if st != "FLOAT":
        x = x * (10 ** (-1 / 20) / np.max(np.abs(x)))
    try:
        sf.write(p, x, int(round(fs)), subtype=st)
    except (sf.LibsndfileError, RuntimeError) as exc:
        raise OSError(f"cannot write {p!r}: {exc}") from None


def load_pulse(path: str | os.PathLike) -> tuple[NDArray[np.float64], float]:
    """A pulse from a mono sound file: (samples, fs_hz). Clear errors for unusable files."""
    import soundfile as sf

    p = os.fspath(path)
    if not os.path.exists(p):
        raise SonarError(f"pulse {p!r} does not exist")
    if os.path.isdir(p):
        raise SonarError(f"pulse {p!r} is a folder; give a mono sound file")
    if os.path.getsize(p) == 0:
        raise SonarError(f"pulse {p!r} is empty (0 bytes)")
    try:
        x, rate = sf.read(p, dtype="float64", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, TypeError) as exc:
        raise SonarError(f"pulse {p!r} is not a sound file soundfile can read: {exc}") from None
    if x.shape[1] != 1:
        raise SonarError(f"pulse {p!r} has {x.shape[1]} channels; give the transmitted waveform as a mono file")
    x = x[:, 0]
    if x.size < 2:
        raise SonarError(f"pulse {p!r} holds {x.size} sample(s); a pulse needs at least 2")
    if not np.all(np.isfinite(x)):
        raise SonarError(f"pulse {p!r} holds NaN or infinite samples")
    if not np.any(x):
        raise SonarError(f"pulse {p!r} is silent (all zeros)")
    return x, float(rate)


# -- the pulse-length check ---------------------------------------------------------------------
@dataclass(frozen=True)
class PulseCheck:
    """How a pulse suits an array (see the module docstring, "Pulse-length check").

    Attributes
    ----------
    duration_s, length_m : the pulse as transmitted, in time and in space (c T)
    compressed_s, compressed_m : -3 dB width of the matched-filter main lobe, and c times it
    center_hz : power-weighted centre frequency
    min_spacing_m : smallest distance between two receivers
    ok : ``compressed_m < min_spacing_m``
    message : one sentence saying what was checked and the verdict
    """

    duration_s: float
    length_m: float
    compressed_s: float
    compressed_m: float
    center_hz: float
    min_spacing_m: float
    ok: bool
    message: str

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def check_pulse(pulse: ArrayLike, fs_hz: float, geometry: ArrayGeometry, speed_m_s: float) -> PulseCheck:
    """Compare the compressed pulse's length in space with the receiver spacing (paper Section 3.6)."""
    c = solver.check_speed(speed_m_s)
    p = np.asarray(pulse, dtype=np.float64)
    fs = check_positive(fs_hz, "fs_hz", "Hz")
    pos = geometry.positions_m
    d = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
    spacing = float(np.min(d[np.triu_indices(len(pos), 1)]))
    T = p.size / fs
    tc = dsp.compressed_width_s(p, fs)
    fc = dsp.center_frequency_hz(p, fs)
    ok = c * tc < spacing
    if ok:
        msg = (f"compressed pulse {c * tc * 100:.3g} cm (-3 dB width {tc * 1e6:.3g} us x {c:g} m/s) is shorter "
               f"than the smallest receiver spacing {spacing:.3g} m: echoes associate cleanly")
        if c * T >= spacing:
            msg += (f" (the {T * 1e3:.3g} ms pulse itself is {c * T:.3g} m long in space, but it compresses "
                    "to the figure that counts)")
    else:
        msg = (f"compressed pulse {c * tc:.3g} m (-3 dB width {tc * 1e6:.3g} us x {c:g} m/s) is not shorter than "
               f"the smallest receiver spacing {spacing:.3g} m: arrival differences across the array are "
               "smaller than the echo peaks, close reflectors merge and directions are noisy; use a wider "
               "band (a chirp) or a shorter pulse")
    return PulseCheck(T, c * T, tc, c * tc, fc, spacing, bool(ok), msg)


# -- options and results ----------------------------------------------------------------------
@dataclass(frozen=True)
class SonarOptions:
    """What the sonar needs besides the capture and the pulse.

    Parameters
    ----------
    geometry : ArrayGeometry
        Receiver positions (four, not in one plane) and their capture channels.
    speed_m_s : float
        Speed of sound, m/s.
    blank_s : float, optional
        Round-trip times shorter than this are not searched (the direct blast).
        Default: pulse length + transit from the transmitter to the farthest
        receiver + two compressed widths.
    max_range_m : float, optional
        Largest range searched; sets the listening window (default: up to the
        next ping or the end of the capture).
    t0_s : float
        Capture time of the (first) transmit instant, seconds (default 0).
    period_s : float, optional
        Ping repetition period: pings at ``t0_s + m * period_s`` while they fit.
    pfa : float
        CFAR false-alarm probability per independent cell.
    cfar : {"ca", "go", "so"}
        CFAR noise estimator (:func:`dsp.cfar_threshold`).
    train_widths, guard_widths : float
        CFAR training and guard cells on each side, in compressed widths.
    dynamic_range_db : float
        Detections no weaker than this below the strongest echo of the channel.
    censor_passes : int
        Excision passes of the CFAR (:func:`dsp.cfar_threshold`): detected
        echoes leave the training cells, so walls and close targets do not
        mask each other.
    sidelobe_margin_db : float
        A peak is kept only if it exceeds the range sidelobe of every stronger
        peak at its lag by more than this.
    method : {"farfield", "exact", "simplex"}
        Solver for the starting direction (the final point is the exact
        round-trip solve in every case).
    transmitter_m : 3 floats, optional
        Transmitter position in the array frame (default: the array centroid).
    residual_tol_m : float, optional
        Largest RMS round-trip residual of an accepted point, metres (default:
        ``max(4 c / fs, c * compressed width / 2)``).
    """

    geometry: ArrayGeometry
    speed_m_s: float
    blank_s: float | None = None
    max_range_m: float | None = None
    t0_s: float = 0.0
    period_s: float | None = None
    pfa: float = 1e-6
    cfar: str = "ca"
    train_widths: float = 16.0
    guard_widths: float = 2.0
    dynamic_range_db: float = 60.0
    sidelobe_margin_db: float = 6.0
    censor_passes: int = 1
    method: str = "farfield"
    transmitter_m: tuple[float, float, float] | None = None
    residual_tol_m: float | None = None


@dataclass(frozen=True, eq=False)
class PointMap:
    """Echo points; every attribute an array with one entry (row) per point.

    ``x_m, y_m, z_m, range_m, azimuth_deg, elevation_deg, strength_db, time_s``
    are the :data:`POINT_COLUMNS`; ``ping`` is the ping index,
    ``arrivals_s`` (N, M) the per-receiver round-trip times and
    ``residual_m`` the RMS misfit of the round-trip solve.
    """

    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    z_m: NDArray[np.float64]
    range_m: NDArray[np.float64]
    azimuth_deg: NDArray[np.float64]
    elevation_deg: NDArray[np.float64]
    strength_db: NDArray[np.float64]
    time_s: NDArray[np.float64]
    ping: NDArray[np.int64]
    arrivals_s: NDArray[np.float64]
    residual_m: NDArray[np.float64]

    @classmethod
    def empty(cls, n_sensors: int = 4) -> PointMap:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z, z, np.zeros(0, dtype=np.int64), np.zeros((0, n_sensors)), z)

    @classmethod
    def concatenate(cls, maps: Sequence[PointMap], n_sensors: int = 4) -> PointMap:
        if not maps:
            return cls.empty(n_sensors)
        return cls(**{f: np.concatenate([getattr(m, f) for m in maps]) for f in cls.__dataclass_fields__})

    def __len__(self) -> int:
        return int(self.range_m.size)

    @property
    def xyz_m(self) -> NDArray[np.float64]:
        """(N, 3) positions in the array frame, metres."""
        return np.stack([self.x_m, self.y_m, self.z_m], axis=1)

    def columns(self) -> dict[str, NDArray[np.float64]]:
        """The :data:`POINT_COLUMNS` as a dict of arrays."""
        return {k: getattr(self, k) for k in POINT_COLUMNS}

    def records(self) -> list[dict]:
        """One dict per point: the columns, ``ping``, ``arrivals_s`` and ``residual_m``."""
        out = []
        for i in range(len(self)):
            r = {k: float(getattr(self, k)[i]) for k in POINT_COLUMNS}
            r["ping"] = int(self.ping[i])
            r["arrivals_s"] = [float(v) for v in self.arrivals_s[i]]
            r["residual_m"] = float(self.residual_m[i])
            out.append(r)
        return out


@dataclass(frozen=True, eq=False)
class PingMap:
    """One ping: its index, transmit instant (capture seconds), detections per receiver, and its points."""

    index: int
    transmit_s: float
    detections: tuple[int, ...]
    points: PointMap
    note: str = ""


@dataclass(frozen=True, eq=False)
class SonarResult:
    """Per-ping maps, the combined map (all pings' points), the pulse check and warnings."""

    pings: list[PingMap]
    points: PointMap
    check: PulseCheck
    warnings: list[str]
    fs_hz: float
    blank_s: float
    listen_s: float
    min_range_m: float
    max_range_m: float

    def to_dict(self) -> dict:
        return {
            "fs_hz": self.fs_hz,
            "blank_s": self.blank_s,
            "listen_s": self.listen_s,
            "min_range_m": self.min_range_m,
            "max_range_m": self.max_range_m,
            "pulse_check": self.check.to_dict(),
            "warnings": list(self.warnings),
            "pings": [
                {"index": p.index, "transmit_s": p.transmit_s, "detections": list(p.detections),
                 "n_points": len(p.points), "note": p.note}
                for p in self.pings
            ],
            "points": self.points.records(),
        }


# -- the round-trip geometry -----------------------------------------------------------------
def _tx(geometry: ArrayGeometry, transmitter_m) -> NDArray[np.float64]:
    """The transmitter position (:func:`solver.transmitter_position`), a bad one as a :class:`SonarError`."""
    try:
        return solver.transmitter_position(geometry, transmitter_m)
    except InputError as exc:
        raise SonarError(str(exc)) from None


round_trip_times = solver.round_trip_times
solve_round_trip = solver.solve_round_trip


# -- the processor ------------------------------------------------------------------------------
class SonarProcessor:
    """Pulse echoes of one ping -> points. Made once per (pulse, rate, options, window length).

    Parameters
    ----------
    pulse : array_like (L,)
        The transmitted pulse, sampled at ``fs_hz``.
    fs_hz : float
    options : SonarOptions
    listen_s : float
        Length of the listening window after each transmit instant, seconds.

    :meth:`process` takes one window of receiver samples, sensor order
    (column k feeds sensor k), starting at the sample at or just before the
    transmit instant.
    """

    def __init__(self, pulse: ArrayLike, fs_hz: float, options: SonarOptions, listen_s: float) -> None:
        o = options
        g = o.geometry
        if not isinstance(g, ArrayGeometry):
            raise SonarError(f"geometry must be an ArrayGeometry (solver.load_array('tetra:0.5')); got {g!r}")
        if g.n_sensors < 4:
            raise SonarError(f"the sonar needs four receivers (a 3-D array); this array has {g.n_sensors}")
        g.require_3d()
        self.c = c = solver.check_speed(o.speed_m_s)
        self.fs = fs = check_positive(fs_hz, "fs_hz", "Hz")
        self.pulse = p = np.ascontiguousarray(pulse, dtype=np.float64)
        if p.ndim != 1 or p.size < 2 or not np.all(np.isfinite(p)) or not np.any(p):
            raise SonarError("the pulse must be one channel of at least 2 finite, not all zero, samples")
        if o.cfar not in dsp.CFAR_MODES:
            raise SonarError(f"unknown CFAR mode {o.cfar!r}; choose one of {', '.join(dsp.CFAR_MODES)}")
        if not (0.0 < float(o.pfa) < 1.0):
            raise SonarError(f"pfa must be a probability in (0, 1); got {o.pfa!r}")
        self.options = o
        self.geometry = g
        self.check = check_pulse(p, fs, g, c)
        self.q = _tx(g, o.transmitter_m)
        self.width_s = self.check.compressed_s
        self.width_n = max(1.0, self.width_s * fs)
        reach = float(np.max(np.linalg.norm(g.positions_m - self.q, axis=1)))
        self.reach_m = reach
        if o.blank_s is None:
            self.blank_s = p.size / fs + reach / c + 2.0 * self.width_s
        else:
            b = float(o.blank_s)
            if not (math.isfinite(b) and b >= 0):
                raise SonarError(f"--blank-s must be a finite non-negative number of seconds; got {o.blank_s!r}")
            self.blank_s = b
        if o.max_range_m is not None:
            self.max_delay_s = (2.0 * check_positive(o.max_range_m, "--max-range-m", "metres") + reach) / c
        else:
            self.max_delay_s = math.inf
        self.listen_s = check_positive(listen_s, "listening window", "s")
        self.n = int(math.ceil(self.listen_s * fs)) + 1
        if p.size > self.n:
            raise SonarError(
                f"the pulse ({p.size} samples, {p.size / fs:g} s) is longer than the listening window "
                f"({self.n} samples, {self.listen_s:g} s); shorten the pulse or listen longer"
            )
        self.mf = dsp.MatchedFilter(p, self.n)
        self.acf = dsp.autocorrelation_envelope(p)
        self.fc_norm = dsp.center_frequency_hz(p, fs) / fs
        self.n_train = max(4, int(math.ceil(o.train_widths * self.width_n)))
        self.n_guard = max(1, int(math.ceil(o.guard_widths * self.width_n)))
        self.margin_s = 2.0 / fs + 0.25 * self.width_s
        pos = g.positions_m
        self.bound_s = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1) / c + self.margin_s
        self.pinv = np.linalg.pinv(g.centred_m)  # (3, M)
        self.residual_tol_m = (float(o.residual_tol_m) if o.residual_tol_m is not None
                               else max(4.0 * c / fs, 0.5 * c * self.width_s))
        self.sidelobe_factor = 10.0 ** (float(o.sidelobe_margin_db) / 20.0)
        self.floor_factor = 10.0 ** (-float(o.dynamic_range_db) / 10.0)
        self._lags = np.arange(self.n)

    # -- steps ----------------------------------------------------------------------------------
    def _valid(self, frac: float, n_data: int) -> NDArray[np.bool_]:
        tau = (self._lags - frac) / self.fs
        return (tau >= self.blank_s) & (tau <= self.max_delay_s) & (self._lags < n_data)

    def detect(self, window: ArrayLike, frac: float = 0.0, n_data: int | None = None):
        """Per receiver: sorted arrival times (s after the transmit instant) and amplitudes of the echoes."""
        x = np.asarray(window, dtype=np.float64)
        m = self.geometry.n_sensors
        if x.ndim != 2 or x.shape[1] != m:
            raise SonarError(f"a ping window must have shape (n, {m}); got {x.shape}")
        nd = x.shape[0] if n_data is None else int(n_data)
        if x.shape[0] < self.n:
            x = np.vstack([x, np.zeros((self.n - x.shape[0], m))])
        elif x.shape[0] > self.n:
            x = x[: self.n]
        z = self.mf(dsp.remove_dc(x))
        env = np.abs(z)
        pw = env * env
        valid = self._valid(frac, nd)
        if not np.any(valid):
            return [np.zeros(0)] * m, [np.zeros(0)] * m
        pv = pw[valid]
        noise = np.median(pv, axis=0) / math.log(2.0)  # mean of exponential noise from its median
        floor = np.maximum(-math.log(self.options.pfa) * noise, self.floor_factor * pv.max(axis=0))
        thr = dsp.cfar_threshold(pw, self.n_train, self.n_guard, pfa=self.options.pfa, mode=self.options.cfar,
                                 valid=np.broadcast_to(valid[:, None], pw.shape),
                                 cells_per_independent=self.width_n, censor_passes=self.options.censor_passes)
        thr = np.maximum(thr, floor[None, :])
        dist = max(1, int(round(self.width_n)))
        idx_all, ch_all = [], []
        for k in range(m):
            e = np.where(valid, env[:, k], 0.0)
            pk, _ = find_peaks(e, height=np.sqrt(thr[:, k]), distance=dist)
            idx_all.append(pk)
            ch_all.append(np.full(pk.size, k))
        idx = np.concatenate(idx_all)
        ch = np.concatenate(ch_all)
        pos, height = dsp.refine_peaks(z, idx, ch, center_cycles_per_sample=self.fc_norm)
        times, amps = [], []
        for k in range(m):
            sel = ch == k
            t_k, a_k = self._drop_sidelobes(pos[sel], height[sel])
            order = np.argsort(t_k)
            times.append((t_k[order] - frac) / self.fs)
            amps.append(a_k[order])
        return times, amps

    def _drop_sidelobes(self, pos, h):
        """Drop peaks that a stronger kept peak's range sidelobes explain (greedy, strongest first)."""
        if pos.size < 2:
            return pos, h
        order = np.argsort(-h)
        pos, h = pos[order], h[order]
        L = self.acf.size
        dl = np.abs(pos[:, None] - pos[None, :])
        level = h[None, :] * np.interp(np.minimum(dl, L - 1), np.arange(L), self.acf)
        # explained[j, i]: peak j is within the sidelobes of the stronger peak i
        explained = (h[:, None] <= self.sidelobe_factor * level) & (dl < L - 1)
        explained &= np.tri(pos.size, k=-1, dtype=bool)
        if not explained.any():
            return pos, h
        keep = np.ones(pos.size, dtype=bool)
        for j in np.flatnonzero(explained.any(axis=1)):
            if explained[j, :j][keep[:j]].any():
                keep[j] = False
        return pos[keep], h[keep]

    def associate(self, times, amps) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One arrival per receiver for each echo: (G, M) times and amplitudes."""
        m = len(times)
        used = [np.zeros(t.size, dtype=bool) for t in times]
        seeds = sorted(((float(a), k, i) for k in range(m) for i, a in enumerate(amps[k])), reverse=True)
        groups_t, groups_a = [], []
        B = self.bound_s
        for _, k0, i0 in seeds:
            if used[k0][i0]:
                continue
            t0 = times[k0][i0]
            cands = []
            for k in range(m):
                if k == k0:
                    cands.append([i0])
                    continue
                lo = int(np.searchsorted(times[k], t0 - B[k0, k], "left"))
                hi = int(np.searchsorted(times[k], t0 + B[k0, k], "right"))
                idx = [j for j in range(lo, hi) if not used[k][j]]
                if not idx:
                    break
                if len(idx) > 4:  # keep the strongest few; the product stays small
                    idx = sorted(idx, key=lambda j, k=k: -amps[k][j])[:4]
                cands.append(idx)
            else:
                best, best_score = None, math.inf
                for combo in itertools.product(*cands):
                    t = np.array([times[k][j] for k, j in enumerate(combo)])
                    if np.any(np.abs(t[:, None] - t[None, :]) > B):
                        continue
                    r = self.c * (t - t.mean())
                    score = abs(float(np.linalg.norm(self.pinv @ r)) - 1.0)
                    if score < best_score:
                        best, best_score = combo, score
                if best is None:
                    continue
                for k, j in enumerate(best):
                    used[k][j] = True
                groups_t.append([times[k][j] for k, j in enumerate(best)])
                groups_a.append([amps[k][j] for k, j in enumerate(best)])
        if not groups_t:
            return np.zeros((0, m)), np.zeros((0, m))
        return np.array(groups_t), np.array(groups_a)

    def process(self, window: ArrayLike, transmit_s: float = 0.0, *, frac: float = 0.0,
                n_data: int | None = None, ping: int = 0) -> tuple[PointMap, tuple[int, ...]]:
        """Points of one ping, and the number of detections per receiver.

        Parameters
        ----------
        window : array_like (n, M)
            Receiver samples in sensor order; sample 0 is ``frac`` samples
            before the transmit instant (0 <= frac < 1).
        transmit_s : float
            Capture time of the transmit instant (for ``time_s``).
        n_data : int, optional
            How many rows of ``window`` are real samples (the rest padding).
        """
        times, amps = self.detect(window, frac, n_data)
        det = tuple(int(t.size) for t in times)
        T, A = self.associate(times, amps)
        m = self.geometry.n_sensors
        if T.shape[0] == 0:
            return PointMap.empty(m), det
        pts, res = solve_round_trip(T, self.geometry, self.c, transmitter_m=self.q, method=self.options.method)
        ok = np.all(np.isfinite(pts), axis=1) & (res <= self.residual_tol_m)
        pts, res, T, A = pts[ok], res[ok], T[ok], A[ok]
        v = pts - self.q
        rng = np.linalg.norm(v, axis=1)
        az = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
        el = np.degrees(np.arcsin(np.clip(v[:, 2] / np.maximum(rng, 1e-300), -1.0, 1.0)))
        strength = 20.0 * np.log10(np.maximum(A.mean(axis=1), 1e-300))
        pm = PointMap(pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), rng, az, el, strength,
                      transmit_s + T.mean(axis=1), np.full(rng.size, int(ping), dtype=np.int64), T, res)
        return pm, det


# -- captures ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Plan:
    listen_s: float
    pings: list[tuple[int, float, int, float]] = field(default_factory=list)  # index, t_tx, start, frac
    warnings: list[str] = field(default_factory=list)


def _plan(n_frames: int, fs: float, pulse: NDArray, options: SonarOptions) -> _Plan:
    o = options
    c = solver.check_speed(o.speed_m_s)
    if n_frames <= 0:
        raise SonarError("the capture holds no samples")
    dur = n_frames / fs
    t0 = float(o.t0_s)
    if not (math.isfinite(t0) and 0 <= t0 < dur):
        raise SonarError(f"--t0-s {o.t0_s!r} is outside the capture (0 .. {dur:g} s)")
    L = pulse.size / fs
    if pulse.size > n_frames - int(math.floor(t0 * fs)):
        raise SonarError(
            f"the pulse ({pulse.size} samples, {L:g} s) is longer than the capture after the transmit instant "
            f"({n_frames - int(math.floor(t0 * fs))} samples, {dur - t0:g} s); give the right pulse or a longer "
            "capture"
        )
    warnings: list[str] = []
    g = o.geometry
    q = _tx(g, o.transmitter_m)
    reach = float(np.max(np.linalg.norm(g.positions_m - q, axis=1)))
    width = dsp.compressed_width_s(pulse, fs)
    if o.max_range_m is not None:
        need = (2.0 * check_positive(o.max_range_m, "--max-range-m", "metres") + reach) / c + L + 4.0 * width
    else:
        need = math.inf
    if o.period_s is not None:
        T = check_positive(o.period_s, "--period-s", "s")
        if T <= L:
            raise SonarError(f"--period-s {T:g} s is not longer than the pulse ({L:g} s)")
        if need > T:
            if o.max_range_m is not None:
                warnings.append(
                    f"--max-range-m {o.max_range_m:g} needs {need:g} s of listening but pings come every {T:g} s; "
                    f"echoes beyond about {c * (T - L) / 2:g} m are lost (range ambiguity)")
        listen = min(need, T)
        pings = []
        m = 0
        while True:
            t_tx = t0 + m * T
            start = int(math.floor(t_tx * fs))
            if start + pulse.size > n_frames:
                break
            pings.append((m, t_tx, start, t_tx * fs - start))
            m += 1
    else:
        listen = min(need, dur - t0)
        start = int(math.floor(t0 * fs))
        pings = [(0, t0, start, t0 * fs - start)]
    return _Plan(listen, pings, warnings)


def _select(block: NDArray, geometry: ArrayGeometry, n_channels: int) -> NDArray:
    ch = list(geometry.channels)
    if max(ch) >= n_channels:
        raise SonarError(
            f"capture has {n_channels} channel(s); the array's receivers are on channels {ch} "
            "(a sonar map needs all four receivers)"
        )
    return block[:, ch]


def _result(proc: SonarProcessor, pings: list[PingMap], warnings: list[str], max_range: float) -> SonarResult:
    w = list(warnings)
    if not proc.check.ok:
        w.insert(0, "pulse check: " + proc.check.message)
    min_pulse_blank = proc.pulse.size / proc.fs + proc.reach_m / proc.c
    if proc.blank_s < min_pulse_blank:
        w.append(f"--blank-s {proc.blank_s:g} s is shorter than the direct blast ({min_pulse_blank:g} s: pulse "
                 "plus transit to the receivers); its correlation may show up as echoes")
    pts = PointMap.concatenate([p.points for p in pings], proc.geometry.n_sensors)
    return SonarResult(
        pings=pings, points=pts, check=proc.check, warnings=w, fs_hz=proc.fs, blank_s=proc.blank_s,
        listen_s=proc.listen_s, min_range_m=0.5 * proc.c * proc.blank_s, max_range_m=max_range,
    )


def _check_rate(pulse_fs: float | None, fs: float, label: str) -> None:
    if pulse_fs is not None and abs(float(pulse_fs) - fs) > 1e-9 * fs:
        raise SonarError(
            f"the pulse{label} is sampled at {float(pulse_fs):g} Hz but the capture at {fs:g} Hz; make the pulse "
            f"at the capture's rate (tetraloc pulse ... --fs {fs:g})"
        )


def _max_range(proc: SonarProcessor, listen_s: float) -> float:
    reach_time = min(proc.max_delay_s, listen_s - proc.pulse.size / proc.fs)
    return max(0.0, 0.5 * (proc.c * reach_time - proc.reach_m))


def sonar_capture(
    samples: ArrayLike,
    fs_hz: float,
    pulse: ArrayLike,
    options: SonarOptions,
    *,
    pulse_fs_hz: float | None = None,
) -> SonarResult:
    """Point maps from a capture held in memory (shape (n, C), C >= the array's channels).

    ``pulse_fs_hz``, when given, must equal ``fs_hz`` (the pulse is not resampled).
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2:
        raise SonarError(f"samples must have shape (n_samples, n_channels); got {x.shape}")
    fs = check_positive(fs_hz, "fs_hz", "Hz")
    _check_rate(pulse_fs_hz, fs, "")
    p = np.ascontiguousarray(pulse, dtype=np.float64)
    plan = _plan(x.shape[0], fs, p, options)
    x = _select(x, options.geometry, x.shape[1])
    proc = SonarProcessor(p, fs, options, plan.listen_s)
    pings = []
    for m, t_tx, start, frac in plan.pings:
        win = x[start:start + proc.n]
        pings.append(_one_ping(proc, win, m, t_tx, frac))
    return _result(proc, pings, plan.warnings, _max_range(proc, plan.listen_s))


def _one_ping(proc: SonarProcessor, win: NDArray, m: int, t_tx: float, frac: float) -> PingMap:
    if not np.all(np.isfinite(win)):
        return PingMap(m, t_tx, (0,) * proc.geometry.n_sensors, PointMap.empty(proc.geometry.n_sensors),
                       "skipped: NaN or infinite samples in the listening window")
    pts, det = proc.process(win, t_tx, frac=frac, n_data=win.shape[0], ping=m)
    return PingMap(m, t_tx, det, pts)


def sonar_file(
    path: str | os.PathLike,
    pulse: ArrayLike | str | os.PathLike,
    options: SonarOptions,
    *,
    pulse_fs_hz: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SonarResult:
    """Point maps from a capture file, read one listening window at a time (bounded memory).

    Parameters
    ----------
    path : capture (WAV, FLAC, anything soundfile reads); sample 0 is the transmit instant unless ``t0_s``.
    pulse : array (sampled at the capture's rate; say so with ``pulse_fs_hz``) or a mono sound file.
    options : SonarOptions
    progress : callable(pings_done, pings_total), optional
    """
    from .files import open_capture

    label = ""
    if isinstance(pulse, (str, os.PathLike)):
        label = f" {os.fspath(pulse)!r}"
        p, pulse_fs_hz = load_pulse(pulse)
    else:
        p = np.ascontiguousarray(pulse, dtype=np.float64)
    f = open_capture(path)
    with f:
        fs = float(f.samplerate)
        _check_rate(pulse_fs_hz, fs, label)
        plan = _plan(f.frames, fs, p, options)
        ch = list(options.geometry.channels)
        if max(ch) >= f.channels:
            raise SonarError(
                f"capture has {f.channels} channel(s); the array's receivers are on channels {ch} "
                "(a sonar map needs all four receivers)"
            )
        proc = SonarProcessor(p, fs, options, plan.listen_s)
        pings = []
        for done, (m, t_tx, start, frac) in enumerate(plan.pings):
            try:
                f.seek(start)
                blk = f.read(min(proc.n, f.frames - start), dtype="float64", always_2d=True)
            except RuntimeError as exc:
                raise SonarError(f"capture {f.name!r}: reading stopped at frame {start}: {exc}") from None
            if blk.shape[0] == 0:
                break
            pings.append(_one_ping(proc, blk[:, ch], m, t_tx, frac))
            if progress:
                progress(done + 1, len(plan.pings))
    return _result(proc, pings, plan.warnings, _max_range(proc, plan.listen_s))


# -- files and plots ------------------------------------------------------------------------------
def write_points(path: str | os.PathLike, points: PointMap, *, comment: str = "") -> str:
    """Write a point map as CSV (header :data:`POINT_COLUMNS`) or ASCII PLY, by extension; returns the format.

    The PLY has one vertex per point with ``x, y, z`` (the names point-cloud
    viewers take as the position; equal to ``x_m, y_m, z_m``) followed by the
    eight :data:`POINT_COLUMNS` as double properties.
    """
    p = os.fspath(path)
    ext = os.path.splitext(p)[1].lower()
    if ext not in (".csv", ".ply"):
        raise SonarError(f"points file {p!r}: unknown extension {ext or '(none)'!r}; use .csv or .ply")
    parent = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(parent):
        raise OSError(f"cannot write {p!r}: directory {parent!r} does not exist")
    cols = points.columns()
    data = np.stack([cols[k] for k in POINT_COLUMNS], axis=1) if len(points) else np.zeros((0, 8))
    fmt = ["%.6f"] * 7 + ["%.9f"]
    with open(p, "w", encoding="utf-8", newline="\n") as fh:
        if ext == ".csv":
            fh.write(",".join(POINT_COLUMNS) + "\n")
            for row in data:
                fh.write(",".join(f % v for f, v in zip(fmt, row, strict=True)) + "\n")
            return "csv"
        fh.write("ply\nformat ascii 1.0\n")
        fh.write("comment tetraloc sonar point map: array frame, metres; x y z = x_m y_m z_m\n")
        for line in comment.splitlines():
            fh.write(f"comment {line}\n")
        fh.write(f"element vertex {len(points)}\n")
        for name in ("x", "y", "z", *POINT_COLUMNS):
            fh.write(f"property double {name}\n")
        fh.write("end_header\n")
        for row in data:
            vals = [row[0], row[1], row[2], *row]
            fh.write(" ".join(f % v for f, v in zip(["%.6f"] * 3 + fmt, vals, strict=True)) + "\n")
    return "ply"


def read_points(path: str | os.PathLike) -> dict[str, NDArray[np.float64]]:
    """Read back a CSV or ASCII PLY point map written by :func:`write_points`: column name -> array."""
    p = os.fspath(path)
    with open(p, encoding="utf-8") as fh:
        text = fh.read().splitlines()
    if p.lower().endswith(".csv"):
        names = text[0].split(",")
        rows = [list(map(float, ln.split(","))) for ln in text[1:] if ln.strip()]
    else:
        if not text or text[0] != "ply" or "format ascii 1.0" not in text[1]:
            raise SonarError(f"{p!r} is not an ASCII PLY file")
        names = [ln.split()[2] for ln in text if ln.startswith("property ")]
        end = text.index("end_header")
        rows = [list(map(float, ln.split())) for ln in text[end + 1:] if ln.strip()]
    arr = np.array(rows, dtype=np.float64).reshape(-1, len(names))
    return {nm: arr[:, i] for i, nm in enumerate(names)}


def plot_points(points: PointMap, path: str, geometry: ArrayGeometry | None = None, title: str = "") -> None:
    """The points in 3D and as a top view (x-y), coloured by strength; the receivers as black triangles."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        raise SonarError("plots need matplotlib: pip install 'tetraloc[plot]'") from None
    xyz = points.xyz_m
    s = points.strength_db
    fig = plt.figure(figsize=(12, 5.5), constrained_layout=True)
    a3 = fig.add_subplot(1, 2, 1, projection="3d")
    a2 = fig.add_subplot(1, 2, 2)
    kw = dict(c=s, cmap="viridis", s=14)
    if len(points):
        sc = a3.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], **kw)
        a2.scatter(xyz[:, 0], xyz[:, 1], **kw)
        fig.colorbar(sc, ax=[a3, a2], label="strength (dB re pulse)", shrink=0.8)
    if geometry is not None:
        g = geometry.positions_m
        a3.scatter(g[:, 0], g[:, 1], g[:, 2], c="k", marker="^", s=20)
        a2.scatter(g[:, 0], g[:, 1], c="k", marker="^", s=20, label="receivers")
        a2.legend(loc="upper right")
    allp = np.vstack([xyz, geometry.positions_m]) if geometry is not None else xyz
    if allp.shape[0]:
        a3.set_box_aspect(tuple(np.maximum(np.ptp(allp, axis=0), 0.05 * max(float(np.ptp(allp)), 1e-3))))
    a3.set_xlabel("x (m)")
    a3.set_ylabel("y (m)")
    a3.set_zlabel("z (m)")
    a3.set_title("3D")
    a2.set_xlabel("x (m)")
    a2.set_ylabel("y (m)")
    a2.set_aspect("equal", adjustable="datalim")
    a2.grid(alpha=0.3)
    a2.set_title("top view")
    fig.suptitle(f"{title}: {len(points)} points" if title else f"{len(points)} points")
    fig.savefig(path, dpi=110)
    plt.close(fig)
