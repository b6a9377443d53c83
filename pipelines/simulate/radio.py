"""Simulated radio captures: narrowband emitters seen by the array, as four-channel SigMF.

Complex baseband at the centre frequency ``f_c`` (docs/conventions.md section 5): an
emitter of complex envelope ``m(t)`` (its offset ``f_o`` from the centre included)
arriving at sensor k ``tau_k`` after the array centroid gives

    b_k(t) = m(t - tau_k) exp(-j 2 pi f_c tau_k) exp(j phi_k) + noise,

the envelope delayed exactly (a phase factor per FFT bin of the generated envelope,
so ``m(t - tau)`` carries ``exp(-j 2 pi f_o tau)`` too), ``phi_k`` a per-channel phase
offset (cables, receivers), and circular Gaussian noise of the same variance on
every channel. Plane waves: ``tau_k = -(u . s_k) / c`` about the centroid (section 4.3).

Emitters (:data:`RADIO_SIGNALS`): ``cw`` (a carrier), ``am`` (a speech-like envelope
modulating the carrier to depth 0.8: noise shaped to 300-3000 Hz under a syllable-rate
envelope) and ``fm`` (that speech-like signal as the frequency deviation, peak
``deviation_hz``). An optional co-channel interferer is another emitter from
another direction, ``interferer_db`` relative to the wanted one.

For a phase calibration (docs/method.md section 14.8), ``reference=True`` feeds the
emitter to every channel alike (a common reference split to the receivers: no
propagation delays), and ``channel_delays_s`` gives each channel a group delay ``d_k``
after the mixer, so that channel k's response is ``exp(j (phi_k - 2 pi f d_k))`` at
baseband frequency f; the ``noise`` emitter (complex noise flat over ``bandwidth_hz``
about its offset, default 80 % of the rate) is a wideband reference.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from tetraloc import solver
from tetraloc.errors import InputError

from .._json import json_safe
from ..radio import DATATYPES, RADIO_SPEED_M_S
from .capture import truth_path

__all__ = ["RadioSignal", "RADIO_SIGNALS", "Emitter", "RadioCaptureSim", "simulate_radio", "write_sigmf",
           "speechlike"]

RadioSignal = Literal["cw", "am", "fm"]
RADIO_SIGNALS: tuple[str, ...] = ("cw", "am", "fm")
#: AM modulation depth of the speech-like envelope.
AM_DEPTH = 0.8


@dataclass(frozen=True)
class Emitter:
    """One emitter: its kind, offset from the centre (Hz), direction (radians), amplitude, deviation (FM, Hz).

    ``key_on_s``, ``key_off_s``, ``key_start_s``: a keyed (push-to-talk) emitter, on for
    ``key_on_s`` then off for ``key_off_s`` seconds, over and over, first keyed up at
    ``key_start_s`` (capture time, as it leaves the emitter); ``key_on_s`` None: always on.
    Keying switches the envelope (hard key); the SNR stays that of the keyed-up signal.
    """

    kind: str
    offset_hz: float = 0.0
    azimuth: float = 0.0
    elevation: float = 0.0
    amplitude: float = 1.0
    deviation_hz: float = 5000.0
    #: ``noise`` only: the width of the flat band, Hz (None: 80 % of the sampling rate)
    bandwidth_hz: float | None = None
    key_on_s: float | None = None
    key_off_s: float = 0.0
    key_start_s: float = 0.0


def _keying(e: Emitter, t: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The 0/1 key of a keyed emitter at times t (s), or None when it is always on."""
    if e.key_on_s is None:
        return None
    on, off = float(e.key_on_s), float(e.key_off_s)
    if not (math.isfinite(on) and on > 0 and math.isfinite(off) and off >= 0 and math.isfinite(e.key_start_s)):
        raise InputError(f"keying needs key_on_s > 0 and key_off_s >= 0 seconds; got {e.key_on_s!r}, "
                         f"{e.key_off_s!r}")
    rel = t - float(e.key_start_s)
    return ((rel >= 0) & (np.mod(rel, on + off) < on)).astype(np.float64)


@dataclass
class RadioCaptureSim:
    """A simulated radio capture: complex samples (n, M), rate, centre frequency and its truth."""

    samples: NDArray[np.complex128]
    fs_hz: float
    center_hz: float
    truth: dict = field(default_factory=dict)


def speechlike(n: int, fs_hz: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """A speech-like modulating signal: noise in 300-3000 Hz under a ~4 Hz syllable envelope, peak 1."""
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    spec = np.fft.rfft(rng.standard_normal(n))
    spec[(f < 300.0) | (f > 3000.0)] = 0.0
    spec *= 1.0 / np.maximum(f, 300.0) ** 0.5  # a falling long-term spectrum
    s = np.fft.irfft(spec, n)
    t = np.arange(n) / fs_hz
    syll = 0.25 + 0.75 * np.abs(np.sin(2 * np.pi * 2.0 * t + rng.uniform(0, np.pi)))  # 4 syllables per second
    s = s * syll
    peak = float(np.max(np.abs(s)))
    return s / peak if peak > 0 else s


def _envelope(e: Emitter, n: int, fs: float, rng: np.random.Generator) -> NDArray[np.complex128]:
    t = np.arange(n) / fs
    carrier = np.exp(2j * np.pi * e.offset_hz * t)
    if e.kind == "cw":
        m = carrier
    elif e.kind == "am":
        m = (1.0 + AM_DEPTH * speechlike(n, fs, rng)) * carrier
    elif e.kind == "fm":
        s = speechlike(n, fs, rng)
        m = np.exp(2j * np.pi * e.deviation_hz * np.cumsum(s) / fs) * carrier
    elif e.kind == "noise":  # a wideband reference: complex noise flat over the band, mean power 1
        w = 0.8 * fs if e.bandwidth_hz is None else float(e.bandwidth_hz)
        spec = np.fft.fft(rng.standard_normal(n) + 1j * rng.standard_normal(n))
        spec[np.abs(np.fft.fftfreq(n, 1.0 / fs)) > w / 2] = 0.0
        z = np.fft.ifft(spec)
        m = z / np.sqrt(np.mean(np.abs(z) ** 2)) * carrier
    else:
        raise InputError(f"unknown emitter {e.kind!r}; choose one of {', '.join(RADIO_SIGNALS)}")
    return e.amplitude * m


def _delayed(m: NDArray[np.complex128], fs: float, delays_s: NDArray, fc: float) -> NDArray[np.complex128]:
    """Each column: ``m(t - tau_k) exp(-j 2 pi fc tau_k)``, the envelope delayed by FFT phase factors."""
    n = m.shape[0]
    M = np.fft.fft(m)
    f = np.fft.fftfreq(n, 1.0 / fs)
    out = np.fft.ifft(M[:, None] * np.exp(-2j * np.pi * f[:, None] * delays_s[None, :]), axis=0)
    return out * np.exp(-2j * np.pi * fc * delays_s)[None, :]


def simulate_radio(
    array: str | solver.ArrayGeometry,
    emitter: Emitter,
    *,
    center_hz: float,
    fs_hz: float,
    duration_s: float,
    snr_db: float | None = None,
    phase_offsets_deg: tuple[float, ...] | None = None,
    channel_delays_s: tuple[float, ...] | None = None,
    reference: bool = False,
    interferer: Emitter | None = None,
    seed: int = 0,
    speed_m_s: float = RADIO_SPEED_M_S,
) -> RadioCaptureSim:
    """A complex-baseband capture of ``emitter`` (and an optional interferer) as a plane wave.

    Parameters
    ----------
    array : str or ArrayGeometry
        ``tetra:EDGE_M``, a JSON file or a geometry (channel k = sensor k).
    emitter : Emitter
    center_hz : float > 0
        Centre (tuning) frequency, Hz.
    fs_hz : float > 0
        Complex sampling rate, Hz.
    duration_s : float > 0
    snr_db : float, optional
        ``10 log10(P / sigma^2)`` per channel, P the wanted emitter's mean ``|m|^2`` and
        sigma^2 the complex noise variance over the whole baseband; default no noise.
    phase_offsets_deg : four numbers, optional
        Per-channel phase offsets, degrees.
    channel_delays_s : four numbers, optional
        Per-channel group delays after the mixer, seconds (the envelope only; with the phase
        offsets, channel k's response is ``exp(j (phi_k - 2 pi f d_k))``).
    reference : bool
        Feed the emitter to every channel alike (a common reference for a phase
        calibration): no propagation delays; the emitter's direction is ignored.
    interferer : Emitter, optional
        A co-channel interferer (its ``amplitude`` relative to the wanted one's).
    seed : int
    speed_m_s : float
        Propagation speed (the speed of light).
    """
    g = solver.load_array(array) if isinstance(array, str) else array
    fc = float(center_hz)
    fs = float(fs_hz)
    if not (math.isfinite(fc) and fc > 0):
        raise InputError(f"centre frequency must be a positive frequency in Hz; got {center_hz!r}")
    if not (math.isfinite(fs) and fs > 0):
        raise InputError(f"--samplerate-hz must be a positive sampling rate in Hz; got {fs_hz!r}")
    n = int(round(float(duration_s) * fs))
    if not n >= 16:
        raise InputError(f"--duration-s {duration_s!r} gives {n} samples; give at least 16 / fs")
    m_sens = g.n_sensors
    ph = np.zeros(m_sens) if phase_offsets_deg is None else np.asarray(phase_offsets_deg, dtype=np.float64)
    if ph.shape != (m_sens,) or not np.all(np.isfinite(ph)):
        raise InputError(f"--phase-offsets-deg needs {m_sens} finite numbers (degrees, one per channel); got "
                         f"{phase_offsets_deg!r}")
    for e in (emitter, interferer):
        if e is not None and abs(e.offset_hz) >= fs / 2:
            raise InputError(f"emitter offset {e.offset_hz:g} Hz lies outside the baseband -{fs / 2:g}..{fs / 2:g} Hz "
                             "of this rate; give a smaller --signal-hz or a higher --samplerate-hz")
    dk = np.zeros(m_sens) if channel_delays_s is None else np.asarray(channel_delays_s, dtype=np.float64)
    if dk.shape != (m_sens,) or not np.all(np.isfinite(dk)) or np.max(np.abs(dk)) * fs > 32:
        raise InputError(f"channel_delays_s needs {m_sens} finite delays in seconds (one per channel, at most 32 "
                         f"samples); got {channel_delays_s!r}")
    rng = np.random.default_rng(seed)
    pos = g.centred_m
    pad = 64
    total = np.zeros((n + 2 * pad, m_sens), dtype=np.complex128)
    truth: dict = {"kind": "radio", "center_hz": fc, "fs_hz": fs, "n_samples": n, "speed_m_s": speed_m_s,
                   "array": g.name if hasattr(g, "name") else str(array),
                   "positions_m": pos.tolist(), "phase_offsets_deg": ph.tolist(), "snr_db": snr_db, "seed": seed}
    for role, e in (("emitter", emitter), ("interferer", interferer)):
        if e is None:
            continue
        u = solver.direction_vector(e.azimuth, e.elevation)
        tau = np.zeros(m_sens) if reference else -(pos @ u) / speed_m_s
        m = _envelope(e, n + 2 * pad, fs, rng)
        if role == "emitter":
            p_wanted = float(np.mean(np.abs(m) ** 2))
        key = _keying(e, (np.arange(n + 2 * pad) - pad) / fs)
        if key is not None:
            m = m * key
        total += _delayed(m, fs, tau, fc)
        truth[role] = {"signal": e.kind, "offset_hz": e.offset_hz, "frequency_hz": fc + e.offset_hz,
                       "azimuth_deg": math.degrees(e.azimuth), "elevation_deg": math.degrees(e.elevation),
                       "amplitude": e.amplitude, "deviation_hz": e.deviation_hz if e.kind == "fm" else None,
                       "delays_s": tau.tolist()}
        if key is not None:
            truth[role].update(key_on_s=e.key_on_s, key_off_s=e.key_off_s, key_start_s=e.key_start_s)
    if channel_delays_s is not None:  # each channel's group delay after the mixer: the envelope only
        truth["channel_delays_s"] = dk.tolist()
        f = np.fft.fftfreq(total.shape[0], 1.0 / fs)
        total = np.fft.ifft(np.fft.fft(total, axis=0) * np.exp(-2j * np.pi * f[:, None] * dk[None, :]), axis=0)
    if reference:
        truth["reference"] = True
    x = total[pad:pad + n] * np.exp(1j * np.radians(ph))[None, :]
    if snr_db is not None:
        sigma2 = p_wanted / 10.0 ** (float(snr_db) / 10.0)
        x = x + np.sqrt(sigma2 / 2.0) * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape))
    truth["azimuth_deg"] = math.degrees(emitter.azimuth)
    truth["elevation_deg"] = math.degrees(emitter.elevation)
    return RadioCaptureSim(x, fs, fc, truth)


#: Peak level of integer SigMF formats, dB below full scale (as the audio synth's).
_PEAK_DBFS = -1.0


def write_sigmf(cap: RadioCaptureSim, path: str | os.PathLike, *, datatype: str = "cf32_le",
                command: str | None = None, description: str = "tetraloc synth") -> dict:
    """Write ``cap`` as a SigMF recording (NAME.sigmf-meta + NAME.sigmf-data) and its truth (NAME.json).

    Complex datatypes write the baseband; real ones (``rf32_le``, ``ri16_le``, ...) its
    in-phase part. The samples are peak-normalised (the largest real or imaginary part at
    -1 dBFS, full scale 1 for float formats); the factor is the truth's ``file.scale``
    (file sample = scale * simulated sample).
    """
    from sigmf import SigMFFile

    from ..radio import sigmf_paths

    if datatype not in DATATYPES:
        raise InputError(f"unknown SigMF datatype {datatype!r}; use cf32_le, ci16_le, ci8, rf32_le, ri16_le, ri8")
    meta_path, data_path = sigmf_paths(path)
    elem, cplx, unit = DATATYPES[datatype]
    dt = np.dtype(elem)
    x = cap.samples if cplx else cap.samples.real
    peak = float(max(np.max(np.abs(x.real)), np.max(np.abs(x.imag)) if cplx else 0.0))
    scale = 10.0 ** (_PEAK_DBFS / 20.0) / peak if peak > 0 else 1.0
    parts = np.stack([x.real, x.imag], axis=-1) if cplx else x
    if dt.kind == "f":
        out = (parts * scale).astype(dt)
    else:
        q = np.round(parts * scale / unit)
        if dt.kind == "u":
            q = q + 2 ** (8 * dt.itemsize - 1)
        out = q.astype(dt)
    out.tofile(data_path)
    m = cap.samples.shape[1]
    meta = SigMFFile(data_file=data_path, global_info={
        "core:datatype": datatype,
        "core:sample_rate": cap.fs_hz,
        "core:num_channels": m,
        "core:description": description,
        "core:recorder": "tetraloc",
    })
    meta.add_capture(0, metadata={"core:frequency": cap.center_hz})
    emitter = cap.truth.get("emitter", {})
    meta.add_annotation(0, cap.samples.shape[0], metadata={
        "core:label": str(emitter.get("signal", "emitter")),
        "core:comment": "simulated: the truth is in the .json beside this file",
    })
    meta.tofile(meta_path, overwrite=True)
    truth = dict(cap.truth)
    if command is not None:
        truth["command"] = command
    truth["file"] = {"path": os.path.basename(meta_path), "format": "SigMF", "datatype": datatype, "scale": scale,
                     "note": "file sample = scale * simulated sample"}
    with open(truth_path(meta_path), "w", encoding="utf-8") as fh:
        json.dump(json_safe(truth), fh, indent=1, allow_nan=False)
        fh.write("\n")
    return truth
