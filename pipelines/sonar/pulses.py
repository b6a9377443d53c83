"""Sonar pulses: make, write and load them, and check one against the array's receiver spacing.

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
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tetraloc import dsp, solver
from tetraloc._validate import check_positive
from tetraloc.solver import ArrayGeometry

from .errors import SonarError

__all__ = [
    "PULSE_KINDS",
    "PulseKind",
    "make_pulse",
    "write_pulse",
    "load_pulse",
    "PulseCheck",
    "check_pulse",
]

PulseKind = Literal["chirp", "hyperbolic", "cw"]
#: Pulses :func:`make_pulse` makes: linear chirp, hyperbolic chirp, CW burst.
PULSE_KINDS: tuple[str, ...] = get_args(PulseKind)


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

    from .._signals import WINDOWS, pulse_window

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

    from ..simulate import check_output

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
    from ..files import open_sound_file

    p = os.fspath(path)
    with open_sound_file(p, "pulse", "a mono sound file", SonarError) as f:
        rate = f.samplerate
        try:
            x = f.read(dtype="float64", always_2d=True)
        except RuntimeError as exc:  # truncated or corrupt data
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
    """How a pulse suits an array (see :mod:`pipelines.sonar.pulses`, "Pulse-length check").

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
