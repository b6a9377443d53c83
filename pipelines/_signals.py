"""Source waveforms for the capture simulator.

Each waveform is a description (a frozen dataclass) that renders its samples at
the *source-time* instants ``t0_s + i / fs_hz``. Source time is the time at
which the waveform reaches the array centroid along the direct path, so a ping
with ``first_s=0.1`` is heard at the centroid 0.1 s into the capture.

The simulator treats the rendered samples as the band-limited interpolant of
the waveform (no energy at or above fs/2) and delays that interpolant exactly;
see :func:`pipelines.simulate.fractional_delay`.

Waveforms
---------
Ping
    Tone burst at ``f0_hz``: a windowed sine, ``pulse_s`` long, repeated every
    ``period_s`` (an underwater locator beacon: 37.5 kHz, 4 ms... 10 ms, once
    per second; competition pingers 25-40 kHz).
Chirp
    Linear frequency sweep ``f0_hz`` -> ``f1_hz`` over each pulse, same gating.
BandNoise
    Stationary Gaussian noise, flat between ``lo_hz`` and ``hi_hz``, unit
    variance; continuous.
Waveform
    A user-supplied mono waveform (e.g. a WAV file), placed once at ``start_s``.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from typing import ClassVar, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tetraloc._validate import check_number
from tetraloc.errors import InputError

__all__ = [
    "Ping",
    "Chirp",
    "BandNoise",
    "Waveform",
    "SourceSignal",
    "WindowName",
    "WINDOWS",
    "SIGNAL_KINDS",
    "pulse_window",
    "load_waveform",
]

WindowName = Literal["tukey", "hann", "rect"]
#: Pulse envelopes: Tukey (flat top, raised-cosine edges), Hann, rectangular.
WINDOWS: tuple[str, ...] = get_args(WindowName)
#: Names accepted by ``tetraloc synth --signal``.
SIGNAL_KINDS: tuple[str, ...] = ("ping", "chirp", "noise", "wav")


def pulse_window(x: ArrayLike, window: str = "tukey", taper: float = 0.1) -> NDArray[np.float64]:
    """Pulse envelope at normalised times ``x`` in [0, 1) (zero outside).

    Parameters
    ----------
    x : array_like
        Time since the pulse start divided by the pulse length.
    window : {"tukey", "hann", "rect"}
        ``tukey``: flat top with raised-cosine edges, each ``taper / 2`` of the
        pulse long (``taper`` = 1 is the Hann window, 0 the rectangle).
    taper : float in [0, 1]
        Tukey taper fraction (scipy's ``alpha``).
    """
    x = np.asarray(x, dtype=np.float64)
    inside = (x >= 0.0) & (x < 1.0)
    if window == "rect":
        return inside.astype(np.float64)
    if window == "hann":
        return np.where(inside, np.sin(np.pi * x) ** 2, 0.0)
    if window == "tukey":
        if taper <= 0.0:
            return inside.astype(np.float64)
        h = 0.5 * taper
        edge = np.minimum(x, 1.0 - x)
        w = np.where(edge < h, 0.5 * (1.0 - np.cos(np.pi * np.clip(edge, 0.0, h) / h)), 1.0)
        return np.where(inside, w, 0.0)
    raise InputError(f"unknown pulse window {window!r}; choose one of {', '.join(WINDOWS)}")


@dataclass(frozen=True)
class _PulseTrain:
    """Pulses ``pulse_s`` long starting at ``first_s + m * period_s`` for every integer m.

    Pulses before ``first_s`` are not emitted (m >= 0).
    """

    kind: ClassVar[str]  # each waveform's name (SIGNAL_KINDS)
    pulse_s: float = 0.004
    period_s: float = 1.0
    first_s: float | None = None
    window: WindowName = "tukey"
    taper: float = 0.1
    amplitude: float = 1.0

    continuous = False

    def __post_init__(self) -> None:
        L = check_number(self.pulse_s, "pulse length pulse_s (s)", positive=True)
        T = check_number(self.period_s, "repetition period period_s (s)", positive=True)
        if L > T:
            raise InputError(
                f"pulse length {L:g} s is longer than the repetition period {T:g} s; "
                "shorten --pulse-s or lengthen --period-s"
            )
        if self.first_s is None:
            object.__setattr__(self, "first_s", 0.1 * T)
        check_number(self.first_s, "first pulse time first_s (s)")  # type: ignore[arg-type]
        if self.window not in WINDOWS:
            raise InputError(f"unknown pulse window {self.window!r}; choose one of {', '.join(WINDOWS)}")
        tp = check_number(self.taper, "Tukey taper fraction", nonneg=True)
        if tp > 1.0:
            raise InputError(f"Tukey taper fraction must be in [0, 1]; got {tp!r}")
        check_number(self.amplitude, "amplitude", positive=True)

    # -- gating -----------------------------------------------------------------
    def pulse_starts(self, t_lo: float, t_hi: float) -> NDArray[np.float64]:
        """Start times (s) of the pulses that are on somewhere in [t_lo, t_hi)."""
        t1, T, L = float(self.first_s), self.period_s, self.pulse_s  # type: ignore[arg-type]
        m_lo = max(0, math.floor((t_lo - L - t1) / T))
        m_hi = math.ceil((t_hi - t1) / T)
        starts = t1 + T * np.arange(m_lo, max(m_lo, m_hi + 1), dtype=np.float64)
        return starts[(starts < t_hi) & (starts + L > t_lo)]

    def support(self, t_lo: float, t_hi: float) -> tuple[float, float]:
        """The interval that holds every pulse overlapping [t_lo, t_hi) whole."""
        s = self.pulse_starts(t_lo, t_hi)
        if s.size == 0:
            return t_lo, t_hi
        return min(t_lo, float(s[0])), max(t_hi, float(s[-1]) + self.pulse_s)

    def on_mask(self, t: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True where a pulse is on at source times ``t`` (s)."""
        t = np.asarray(t, dtype=np.float64)
        m = np.floor((t - float(self.first_s)) / self.period_s)  # type: ignore[arg-type]
        phase = t - float(self.first_s) - m * self.period_s  # type: ignore[arg-type]
        return (m >= 0) & (phase < self.pulse_s)

    # -- rendering --------------------------------------------------------------
    def _carrier(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover
        raise NotImplementedError

    def max_frequency_hz(self) -> float:  # pragma: no cover
        raise NotImplementedError

    def check(self, fs_hz: float) -> None:
        """Raise ValueError unless the pulse fits below the Nyquist frequency of ``fs_hz``."""
        nyq = 0.5 * fs_hz
        lobe = 2.0 / self.pulse_s
        top = self.max_frequency_hz()
        if top + lobe >= nyq:
            raise InputError(
                f"{self.kind} reaches {top:g} Hz (+{lobe:g} Hz main lobe of a {self.pulse_s:g} s pulse), "
                f"at or above the Nyquist frequency {nyq:g} Hz of --fs {fs_hz:g}; "
                f"use --fs above {2.0 * (top + lobe):g} Hz or a lower frequency"
            )

    def render(self, t0_s: float, n: int, fs_hz: float, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        """Samples at source times ``t0_s + i / fs_hz``, i = 0..n-1."""
        out = np.zeros(n, dtype=np.float64)
        t_hi = t0_s + n / fs_hz
        for start in self.pulse_starts(t0_s, t_hi):
            i0 = max(0, math.ceil((start - t0_s) * fs_hz - 1e-9))
            i1 = min(n, math.ceil((start + self.pulse_s - t0_s) * fs_hz) + 1)
            if i1 <= i0:
                continue
            tau = (t0_s + np.arange(i0, i1) / fs_hz) - start
            w = pulse_window(tau / self.pulse_s, self.window, self.taper)
            out[i0:i1] += self.amplitude * w * self._carrier(tau)
        return out

    def describe(self) -> dict:
        d = asdict(self)
        d["kind"] = self.kind
        return d


@dataclass(frozen=True)
class Ping(_PulseTrain):
    """Tone burst ``amplitude * w(tau / pulse_s) * sin(2 pi f0_hz tau)``, tau the time since the pulse start.

    Parameters
    ----------
    f0_hz : float > 0
        Carrier frequency in Hz.
    pulse_s : float > 0
        Pulse length in seconds (the window's full length), default 4 ms.
    period_s : float >= pulse_s
        Repetition period in seconds, default 1 s.
    first_s : float, optional
        Start of the first pulse at the array centroid, seconds of capture time
        (default ``0.1 * period_s``).
    window : {"tukey", "hann", "rect"}, taper : float in [0, 1]
        Envelope; see :func:`pulse_window`.
    amplitude : float > 0
        Peak amplitude of the carrier (before the window).
    """

    f0_hz: float = field(default=37_500.0, kw_only=True)
    kind = "ping"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self.f0_hz, "ping carrier f0_hz (Hz)", positive=True)

    def max_frequency_hz(self) -> float:
        return float(self.f0_hz)

    def _carrier(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.sin(2.0 * np.pi * self.f0_hz * tau)


@dataclass(frozen=True)
class Chirp(_PulseTrain):
    """Linear chirp pulses ``sin(2 pi (f0 tau + (f1 - f0) tau^2 / (2 pulse_s)))``, f0 -> f1 over each pulse.

    Parameters as :class:`Ping`, plus ``f1_hz`` (end frequency, Hz); the
    default pulse is 10 ms.
    """

    pulse_s: float = 0.01
    f0_hz: float = field(default=1_000.0, kw_only=True)
    f1_hz: float = field(default=10_000.0, kw_only=True)
    kind = "chirp"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self.f0_hz, "chirp start frequency f0_hz (Hz)", nonneg=True)
        check_number(self.f1_hz, "chirp end frequency f1_hz (Hz)", nonneg=True)

    def max_frequency_hz(self) -> float:
        return float(max(self.f0_hz, self.f1_hz))

    def _carrier(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        k = (self.f1_hz - self.f0_hz) / self.pulse_s
        return np.sin(2.0 * np.pi * (self.f0_hz * tau + 0.5 * k * tau * tau))


@dataclass(frozen=True)
class BandNoise:
    """Continuous Gaussian noise with a flat spectrum between ``lo_hz`` and ``hi_hz``, variance ``amplitude**2``.

    Rendered on an n-sample grid as the inverse FFT of independent complex
    Gaussian coefficients in the band (zero elsewhere), so it is exactly
    band-limited and periodic with period n samples; the simulator renders it
    on a grid longer than the capture plus every delay, so no repetition and no
    edge is ever heard.
    """

    lo_hz: float = 100.0
    hi_hz: float = 20_000.0
    amplitude: float = 1.0
    kind = "noise"
    continuous = True

    def __post_init__(self) -> None:
        lo = check_number(self.lo_hz, "noise band lower edge (Hz)", nonneg=True)
        hi = check_number(self.hi_hz, "noise band upper edge (Hz)", positive=True)
        if hi <= lo:
            raise InputError(f"noise band must have lo < hi; got {lo:g}..{hi:g} Hz")
        check_number(self.amplitude, "amplitude", positive=True)

    def check(self, fs_hz: float) -> None:
        if self.hi_hz >= 0.5 * fs_hz:
            raise InputError(
                f"noise band upper edge {self.hi_hz:g} Hz is at or above the Nyquist frequency "
                f"{0.5 * fs_hz:g} Hz of --fs {fs_hz:g}; use --fs above {2 * self.hi_hz:g} Hz or a lower band"
            )

    def support(self, t_lo: float, t_hi: float) -> tuple[float, float]:
        return t_lo, t_hi

    def on_mask(self, t: NDArray[np.float64]) -> NDArray[np.bool_]:
        return np.ones(np.shape(t), dtype=bool)

    def render(self, t0_s: float, n: int, fs_hz: float, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        if rng is None:
            raise InputError("band-limited noise needs a random generator (rng)")
        f = np.fft.rfftfreq(n, 1.0 / fs_hz)
        band = (f >= self.lo_hz) & (f <= self.hi_hz) & (f > 0) & (2 * np.arange(f.size) != n)
        nb = int(band.sum())
        if nb == 0:
            raise InputError(
                f"noise band {self.lo_hz:g}..{self.hi_hz:g} Hz holds no frequency of a {n}-sample grid; "
                "widen the band or lengthen the capture"
            )
        # E|X_k|^2 = n^2 / (2 nb) gives unit time-domain variance (Parseval, one-sided spectrum).
        sd = n / math.sqrt(4.0 * nb)
        spec = np.zeros(f.size, dtype=np.complex128)
        spec[band] = sd * (rng.standard_normal(nb) + 1j * rng.standard_normal(nb))
        return self.amplitude * np.fft.irfft(spec, n=n)

    def describe(self) -> dict:
        d = asdict(self)
        d["kind"] = self.kind
        return d


@dataclass(frozen=True, eq=False)
class Waveform:
    """A user-supplied mono waveform sampled at ``fs_hz``, heard once starting at ``start_s`` (rounded to a sample).

    The simulator resamples nothing: build it with :func:`load_waveform`,
    which resamples a file to the capture rate.
    """

    samples: NDArray[np.float64]
    fs_hz: float
    start_s: float = 0.0
    label: str = ""
    kind = "wav"
    continuous = False

    def __post_init__(self) -> None:
        x = np.ascontiguousarray(self.samples, dtype=np.float64)
        if x.ndim != 1 or x.size == 0:
            raise InputError(f"a source waveform must be one non-empty channel; got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InputError("the source waveform holds NaN or infinite samples")
        if not np.any(x):
            raise InputError("the source waveform is all zeros")
        check_number(self.fs_hz, "waveform sampling rate (Hz)", positive=True)
        check_number(self.start_s, "waveform start time start_s (s)")
        x.setflags(write=False)
        object.__setattr__(self, "samples", x)

    def _span(self, fs_hz: float) -> tuple[int, int]:
        i0 = round(self.start_s * fs_hz)
        return i0, i0 + self.samples.size

    def check(self, fs_hz: float) -> None:
        if abs(fs_hz - self.fs_hz) > 1e-9 * fs_hz:
            raise InputError(
                f"the source waveform is sampled at {self.fs_hz:g} Hz but the capture at {fs_hz:g} Hz; "
                "load it with load_waveform(path, fs_hz) to resample"
            )

    def support(self, t_lo: float, t_hi: float) -> tuple[float, float]:
        i0, i1 = self._span(self.fs_hz)
        return min(t_lo, i0 / self.fs_hz), max(t_hi, i1 / self.fs_hz)

    def on_mask(self, t: NDArray[np.float64]) -> NDArray[np.bool_]:
        i0, i1 = self._span(self.fs_hz)
        i = np.round(np.asarray(t, dtype=np.float64) * self.fs_hz)
        return (i >= i0) & (i < i1)

    def render(self, t0_s: float, n: int, fs_hz: float, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        out = np.zeros(n, dtype=np.float64)
        a = round(t0_s * fs_hz)
        i0, i1 = self._span(fs_hz)
        lo, hi = max(i0, a), min(i1, a + n)
        if hi > lo:
            out[lo - a:hi - a] = self.samples[lo - i0:hi - i0]
        return out

    def describe(self) -> dict:
        return {"kind": self.kind, "fs_hz": self.fs_hz, "start_s": self.start_s, "n_samples": int(self.samples.size),
                "source": self.label}


SourceSignal = Ping | Chirp | BandNoise | Waveform


def load_waveform(path: str | os.PathLike, fs_hz: float, *, start_s: float = 0.0) -> Waveform:
    """A mono sound file as a :class:`Waveform` at ``fs_hz`` (polyphase resampling when the rates differ).

    Multichannel files are refused (say which channel you want by extracting it).
    The waveform is scaled to unit peak.
    """
    import soundfile as sf
    from scipy.signal import resample_poly

    path = os.fspath(path)
    try:
        x, rate = sf.read(path, dtype="float64", always_2d=True)
    except (sf.LibsndfileError, RuntimeError) as exc:
        raise OSError(f"source waveform {path!r} could not be read: {exc}") from None
    if x.shape[1] != 1:
        raise InputError(f"source waveform {path!r} has {x.shape[1]} channels; give a mono file")
    x = x[:, 0]
    if rate != fs_hz:
        g = math.gcd(int(round(fs_hz)), int(rate))
        if abs(fs_hz - round(fs_hz)) > 1e-9:
            raise InputError(f"resampling {path!r} needs an integer --fs; got {fs_hz!r}")
        x = resample_poly(x, int(round(fs_hz)) // g, int(rate) // g)
    peak = float(np.max(np.abs(x))) if x.size else 0.0
    if peak == 0.0:
        raise InputError(f"source waveform {path!r} is silent (all zeros)")
    return Waveform(x / peak, float(fs_hz), start_s, label=path)
