"""Radio captures for the file pipeline: SigMF recordings and raw interleaved IQ, read in blocks.

A SigMF recording is a ``.sigmf-meta`` JSON file (parsed and checked against the SigMF
schema by the ``sigmf`` package) beside its ``.sigmf-data`` samples: channels
interleaved (``core:num_channels``), the sample format ``core:datatype``
(``cf32_le``, ``ci16_le``, ``ci8``, ... and the real ``rf32_le``, ``ri16_le``, ``ri8``,
...), the rate ``core:sample_rate`` and the centre frequency ``core:frequency`` of
the first capture segment. Raw IQ is the same samples without metadata: the format,
rate and centre frequency are given (``--iq cf32 --samplerate-hz FS --center-hz F``).

Both give a :class:`RadioCapture` that reads in bounded memory, like soundfile's
blocks: complex128 arrays (n, C) for complex data, float64 for real data; integer
formats are scaled to full scale 1 (``ci16`` by 1/32768, ``ci8`` by 1/128). What cannot
be read raises :class:`RadioError` with one line that says why and what to do.

Real samples of a radio (``rf32``, ``ri16``, ``ri8``: a real IF after one mixer) are
located as complex baseband: ``real_as_baseband=True`` reads them as their analytic
signal (a streaming FIR Hilbert transformer, :data:`HILBERT_HALF_TAPS`), which is the
complex baseband of docs/conventions.md section 5 about the frequency of the samples'
0 Hz (the LO; ``core:frequency`` / ``--center-hz``). Their phase differences are then
those of the radio frequency; taken as real samples, a component at IF f would read its
RF phase difference as a delay (f_c + f) / f times too long (docs/method.md section 14.1).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .core.options import LocateError

__all__ = ["RadioError", "RadioCapture", "open_sigmf", "open_iq", "is_sigmf_path", "sigmf_paths", "DATATYPES",
           "IQ_FORMATS", "IqFormat", "RADIO_SPEED_M_S", "HILBERT_HALF_TAPS", "hilbert_taps"]

#: Speed of light in vacuum, m/s: the default speed for radio captures.
RADIO_SPEED_M_S = 299_792_458.0

#: ``--iq`` formats: complex interleaved float32, int16, int8 (little-endian), and real IF
#: samples of the same types (read as their analytic signal, docs/method.md section 14.1).
IqFormat = Literal["cf32", "ci16", "ci8", "rf32", "ri16", "ri8"]
IQ_FORMATS: tuple[str, ...] = ("cf32", "ci16", "ci8", "rf32", "ri16", "ri8")

#: Half length D of the FIR Hilbert transformer (2 D + 1 taps, Kaiser window, beta 8) that turns
#: real IF samples into their analytic signal: within 0.01 dB of ideal from about 0.02 to 0.48 of
#: the sampling rate (the IF's band must lie there); the output is aligned with the input.
HILBERT_HALF_TAPS = 64


def hilbert_taps(half: int = HILBERT_HALF_TAPS) -> NDArray[np.float64]:
    """Taps of a (2 half + 1)-tap Kaiser-windowed (beta 8) Hilbert transformer, centre tap at index ``half``.

    ``x[n - half] + 1j * sum_k h[k] x[n - k]`` is the analytic signal of ``x`` (delayed by ``half``).
    """
    k = np.arange(-half, half + 1, dtype=np.float64)
    h = np.zeros_like(k)
    odd = (np.abs(k) % 2) == 1
    h[odd] = 2.0 / (np.pi * k[odd])
    return h * np.kaiser(2 * half + 1, 8.0)


class RadioError(LocateError):
    """A radio capture that cannot be read (metadata, format, size); the message says why."""


def _datatypes() -> dict[str, tuple[str, bool, float]]:
    out: dict[str, tuple[str, bool, float]] = {}
    for kind, scale in (("f32", 1.0), ("f64", 1.0), ("i32", 2.0 ** -31), ("i16", 2.0 ** -15), ("i8", 2.0 ** -7),
                        ("u32", 2.0 ** -31), ("u16", 2.0 ** -15), ("u8", 2.0 ** -7)):
        base = {"f": "f", "i": "i", "u": "u"}[kind[0]] + str(int(kind[1:]) // 8)
        for cr, cplx in (("c", True), ("r", False)):
            if kind.endswith("8"):
                out[f"{cr}{kind}"] = (base, cplx, scale)
            else:
                out[f"{cr}{kind}_le"] = ("<" + base, cplx, scale)
                out[f"{cr}{kind}_be"] = (">" + base, cplx, scale)
    return out


#: SigMF datatypes read: numpy element type, complex, scale to full scale 1.
DATATYPES: dict[str, tuple[str, bool, float]] = _datatypes()
_IQ_DATATYPE = {"cf32": "cf32_le", "ci16": "ci16_le", "ci8": "ci8", "rf32": "rf32_le", "ri16": "ri16_le",
                "ri8": "ri8"}


@dataclass(eq=False)
class RadioCapture:
    """An open radio capture, read in blocks from the start (:meth:`read`).

    Attributes
    ----------
    path : str
        The samples' file.
    fs_hz : float
        Sampling rate, Hz (complex samples per second for complex data).
    center_hz : float or None
        Centre (tuning) frequency, Hz; None when the metadata has none.
    n_channels : int
    frames : int
        Samples per channel in the file.
    datatype : str
        SigMF datatype (``cf32_le``, ``ci16_le``, ...).
    is_complex : bool
        :meth:`read` gives complex baseband (complex data, or real data read as baseband).
    format : str
        ``"SigMF"`` or ``"raw IQ"``.
    real_samples : bool
        The file holds real samples (``rf32_le``, ``ri16_le``, ...).
    """

    path: str
    fs_hz: float
    center_hz: float | None
    n_channels: int
    frames: int
    datatype: str
    is_complex: bool
    format: str
    offset_bytes: int = 0
    real_samples: bool = False

    def __post_init__(self) -> None:
        elem, cplx, self._scale = DATATYPES[self.datatype]
        self.real_samples = not cplx
        self._dtype = np.dtype(elem)
        self._per_frame = self.n_channels * (2 if cplx else 1)
        self._unsigned = self._dtype.kind == "u"
        self._done = 0
        # real data read as baseband: the raw samples not yet output, from D before the next output on
        self._hilbert = hilbert_taps() if self.is_complex and not cplx else None
        self._raw_done = 0
        self._hist = np.zeros((HILBERT_HALF_TAPS, self.n_channels))
        self._fh = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        self._fh.seek(self.offset_bytes)

    @property
    def duration_s(self) -> float:
        return self.frames / self.fs_hz

    @property
    def name(self) -> str:
        return self.path

    def read(self, n: int) -> NDArray:
        """The next ``n`` frames (fewer at the end, none after it): (n, C) complex128 or float64."""
        if self._hilbert is not None:
            return self._read_analytic(n)
        n = max(0, min(int(n), self.frames - self._done))
        x = self._read_raw(n)
        self._done += x.shape[0]
        return x

    def _read_raw(self, n: int) -> NDArray:
        raw = np.fromfile(self._fh, dtype=self._dtype, count=n * self._per_frame)
        got = raw.shape[0] // self._per_frame
        raw = raw[: got * self._per_frame]
        x = raw.astype(np.float64)
        if self._unsigned:  # offset binary: mid-scale is 0
            x -= float(2 ** (8 * self._dtype.itemsize - 1))
        if self._scale != 1.0:
            x *= self._scale
        if not self.real_samples:
            return x.view(np.complex128).reshape(got, self.n_channels)
        return x.reshape(got, self.n_channels)

    def _read_analytic(self, n: int) -> NDArray[np.complex128]:
        """Real samples as their analytic signal, aligned with them (zeros beyond both ends of the file)."""
        from scipy.signal import oaconvolve

        d = HILBERT_HALF_TAPS
        q = max(0, min(int(n), self.frames - self._done))
        need = q + 2 * d - self._hist.shape[0]  # raw frames beyond those held
        parts = [self._hist]
        if need > 0:
            take = min(need, self.frames - self._raw_done)
            raw = self._read_raw(take) if take > 0 else np.zeros((0, self.n_channels))
            self._raw_done += raw.shape[0]
            parts += [raw, np.zeros((need - raw.shape[0], self.n_channels))]
        buf = np.concatenate(parts)
        if q == 0:
            self._hist = buf
            return np.zeros((0, self.n_channels), dtype=np.complex128)
        assert self._hilbert is not None
        w = buf[: q + 2 * d]
        imag = oaconvolve(w, self._hilbert[:, None], mode="valid", axes=0)
        out = w[d: d + q] + 1j * imag
        self._hist = buf[q:]
        self._done += q
        return out

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> RadioCapture:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_SUFFIXES = (".sigmf-meta", ".sigmf-data", ".sigmf")


def is_sigmf_path(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a SigMF recording by its suffix (``.sigmf-meta``, ``.sigmf-data``, ``.sigmf``)."""
    return os.fspath(path).lower().endswith(_SUFFIXES)


def sigmf_paths(path: str | os.PathLike) -> tuple[str, str]:
    """``(meta, data)`` paths of a recording from its ``.sigmf-meta`` or ``.sigmf-data`` path or base name."""
    p = os.fspath(path)
    for suf in _SUFFIXES:
        if p.lower().endswith(suf):
            p = p[: -len(suf)]
            break
    return p + ".sigmf-meta", p + ".sigmf-data"


def _frames(path: str, offset: int, trailing: int, per_frame_bytes: int, what: str) -> int:
    if not os.path.exists(path):
        raise RadioError(f"{what} {path!r} does not exist")
    if os.path.isdir(path):
        raise RadioError(f"{what} {path!r} is a folder; give the samples' file")
    size = os.path.getsize(path) - offset - trailing
    if size <= 0:
        raise RadioError(f"{what} {path!r} has no samples ({os.path.getsize(path)} bytes)")
    return size // per_frame_bytes


def open_sigmf(path: str | os.PathLike, *, real_as_baseband: bool = False) -> RadioCapture:
    """Open a SigMF recording: its ``.sigmf-meta`` or ``.sigmf-data`` path, or the base name.

    ``real_as_baseband``: a recording of real samples is read as their analytic signal,
    complex baseband about ``core:frequency`` (module docstring); else as float64.

    Returns
    -------
    RadioCapture
        ``fs_hz`` from ``core:sample_rate``, ``center_hz`` from the first capture
        segment's ``core:frequency`` (None when absent).

    Raises
    ------
    RadioError
        Metadata missing, unreadable or not valid SigMF; no sample rate; fewer than
        three channels; an unknown datatype; a data file shorter than the metadata says.
    """
    meta_path, data_path = sigmf_paths(path)
    if not os.path.exists(meta_path):
        raise RadioError(f"SigMF metadata {meta_path!r} does not exist (a recording is NAME.sigmf-meta beside "
                         "NAME.sigmf-data)")
    try:
        with open(meta_path, encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RadioError(f"SigMF metadata {meta_path!r} is unreadable: {exc}") from None
    g = meta.get("global") if isinstance(meta, dict) else None
    dt = str(g.get("core:datatype", "")) if isinstance(g, dict) else ""
    if isinstance(g, dict) and dt not in DATATYPES:
        raise RadioError(f"SigMF metadata {meta_path!r}: datatype {dt!r} is not read; use one of cf32_le, "
                         "ci16_le, ci8, rf32_le, ri16_le, ri8 (or their _be, f64, i32, u8 relatives)")
    from sigmf import validate as sigmf_validate

    try:
        sigmf_validate.validate(meta)
    except Exception as exc:  # jsonschema's ValidationError, or a malformed document
        msg = getattr(exc, "message", None) or str(exc).splitlines()[0]
        raise RadioError(f"SigMF metadata {meta_path!r} is not valid SigMF: {msg}") from None
    g = meta["global"]
    rate = g.get("core:sample_rate")
    if rate is None:
        raise RadioError(f"SigMF metadata {meta_path!r} has no core:sample_rate; add the sampling rate in Hz to "
                         "its global object")
    m = int(g.get("core:num_channels", 1))
    if m < 3:
        raise RadioError(f"SigMF recording {meta_path!r} has core:num_channels = {m}; a tetrahedral array needs 4 "
                         "interleaved channels (or 3 for the degraded mode)")
    caps = meta.get("captures") or [{"core:sample_start": 0}]
    centre = caps[0].get("core:frequency")
    header = int(caps[0].get("core:header_bytes", 0))
    trailing = int(g.get("core:trailing_bytes", 0))
    if g.get("core:dataset"):
        data_path = os.path.join(os.path.dirname(meta_path), str(g["core:dataset"]))
    elem, cplx, _ = DATATYPES[dt]
    frame_bytes = np.dtype(elem).itemsize * m * (2 if cplx else 1)
    frames = _frames(data_path, header, trailing, frame_bytes, "SigMF data")
    want = max([int(c.get("core:sample_start", 0)) + 1 for c in caps[1:]] +
               [int(a.get("core:sample_start", 0)) + int(a.get("core:sample_count", 0))
                for a in meta.get("annotations") or []] + [0])
    size = os.path.getsize(data_path) - header - trailing
    if frames < want:
        raise RadioError(f"SigMF data {data_path!r} holds {frames} samples per channel ({size} bytes of {dt} x {m} "
                         f"channels) but the metadata describes {want}: the file is cut short")
    return RadioCapture(data_path, float(rate), None if centre is None else float(centre), m, frames, dt,
                        cplx or real_as_baseband, "SigMF", header)


def open_iq(path: str | os.PathLike, dtype: IqFormat | str, samplerate_hz: float, center_hz: float | None,
            channels: int = 4, *, real_as_baseband: bool = False) -> RadioCapture:
    """Open raw interleaved samples: ``channels`` channels of ``dtype``, little-endian.

    Parameters
    ----------
    path : str or path
        The samples, frame after frame (channel 0 I, Q, channel 1 I, Q, ...; real formats
        one value per channel).
    dtype : {"cf32", "ci16", "ci8", "rf32", "ri16", "ri8"}
        Sample format: complex IQ, or real IF samples (the SigMF names ``cf32_le``,
        ``rf32_le``, ... are accepted too).
    samplerate_hz : float > 0
        Sampling rate, Hz (complex samples per second for IQ).
    center_hz : float > 0, optional
        Centre (tuning) frequency, Hz: for real samples, the radio frequency of their 0 Hz
        (the LO).
    channels : int >= 3
        Interleaved channels.
    real_as_baseband : bool
        Real formats: read as their analytic signal (complex baseband, module docstring).
    """
    p = os.fspath(path)
    dt = _IQ_DATATYPE.get(str(dtype), str(dtype))
    if dt not in _IQ_DATATYPE.values():
        raise RadioError(f"--iq {dtype!r} is not a raw IQ format; use one of {', '.join(IQ_FORMATS)}")
    try:
        fs = float(samplerate_hz)
    except (TypeError, ValueError):
        fs = float("nan")
    if not (np.isfinite(fs) and fs > 0):
        raise RadioError(f"raw IQ needs its sampling rate: --samplerate-hz FS in Hz (got {samplerate_hz!r})")
    if center_hz is not None and not (np.isfinite(float(center_hz)) and float(center_hz) > 0):
        raise RadioError(f"--center-hz must be a positive frequency in Hz; got {center_hz!r}")
    if int(channels) != channels or channels < 3:
        raise RadioError(f"raw IQ with {channels!r} channels: a tetrahedral array needs 4 (or 3 for the degraded "
                         "mode)")
    elem, cplx, _ = DATATYPES[dt]
    per_frame = np.dtype(elem).itemsize * (2 if cplx else 1) * int(channels)
    frames = _frames(p, 0, 0, per_frame, "raw IQ file")
    if os.path.getsize(p) % per_frame:
        raise RadioError(f"raw IQ file {p!r} holds {os.path.getsize(p)} bytes, not a whole number of {per_frame}-byte "
                         f"frames ({channels} channels of {dtype}): check --iq and the channel count")
    return RadioCapture(p, fs, None if center_hz is None else float(center_hz), int(channels), frames, dt,
                        cplx or real_as_baseband, "raw IQ")
