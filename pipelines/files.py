"""Reading captures for the file pipeline: soundfile in blocks, bounded memory, clear errors."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from tetraloc.errors import InputError

from .locate import CoreStarter, Estimate, LocateError, LocateOptions
from .radio import RadioCapture, is_sigmf_path, open_sigmf
from .wavfile import open_wav

__all__ = ["CaptureInfo", "open_capture", "open_sound_file", "locate_file", "locate_blocks", "PHASE_CAL_OFF_CENTRE",
           "READ_BLOCK_BYTES", "read_block_frames"]

#: Flag of the estimates of a complex capture tuned elsewhere than the array's phase calibration.
PHASE_CAL_OFF_CENTRE = "phase_cal_off_centre"

#: The most a sound file's default read decodes at a time in ping mode, bytes of float64 samples
#: (1.5 MiB: the block is still in a core's cache when the pulse detector's envelope reads it again;
#: 0.256 s at 192 kHz for four channels). Continuous mode reads 1 s: it solves a read's blocks
#: together, and smaller reads cost more than they save (docs/speed.md section 10).
READ_BLOCK_BYTES = 3 << 19


def read_block_frames(fs_hz: float, n_channels: int, mode: str | None, read_block_s: float | None = None) -> int:
    """Frames :func:`locate_file` reads at a time from a sound file whose core runs ``mode``.

    Parameters
    ----------
    fs_hz : float
        Sampling rate, Hz.
    n_channels : int
        Channels of the capture.
    mode : str or None
        The core's mode (None: auto mode, not decided yet).
    read_block_s : float, optional
        Seconds per read; default 1 s, and in ping mode at most :data:`READ_BLOCK_BYTES` of
        float64 samples.

    Returns
    -------
    int >= 1
    """
    n = max(1, int(round((1.0 if read_block_s is None else read_block_s) * fs_hz)))
    if read_block_s is None and mode == "ping":  # reads that stay in cache for the envelope
        n = max(1, min(n, READ_BLOCK_BYTES // (8 * n_channels)))
    return n


@dataclass(frozen=True)
class CaptureInfo:
    path: str
    fs_hz: float
    n_channels: int
    frames: int
    format: str
    subtype: str

    @property
    def duration_s(self) -> float:
        return self.frames / self.fs_hz


def open_sound_file(path: str | os.PathLike, what: str, give: str,
                    error: type[InputError] = InputError):
    """``soundfile.SoundFile`` of ``path``; ``error`` for a missing, folder, empty or unreadable file.

    ``what`` names the file in the messages ("capture", "pulse"), ``give`` says what to
    give instead of a folder ("a sound file (WAV, FLAC, ...)").
    """
    import soundfile as sf

    p = os.fspath(path)
    if not os.path.exists(p):
        raise error(f"{what} {p!r} does not exist")
    if os.path.isdir(p):
        raise error(f"{what} {p!r} is a folder; give {give}")
    if os.path.getsize(p) == 0:
        raise error(f"{what} {p!r} is empty (0 bytes)")
    try:
        return sf.SoundFile(p)
    except (sf.LibsndfileError, RuntimeError, TypeError) as exc:
        raise error(f"{what} {p!r} is not a sound file soundfile can read: {exc}") from None


#: Read plain WAV (PCM_16/24/32, FLOAT, DOUBLE) with :mod:`.wavfile`; False: soundfile for every file
#: (for the benchmark's and the tests' comparisons).
_FAST_WAV = True


def open_capture(path: str | os.PathLike):
    """Open a capture for reading; clear errors for missing, empty or unreadable files.

    A WAV file of :data:`.wavfile.FAST_SUBTYPES` gives a :class:`.wavfile.WavReader` (the data chunk
    memory-mapped, converted as it is read; the same values as soundfile's), any other file a
    ``soundfile.SoundFile``. Both have ``samplerate``, ``channels``, ``frames``, ``format``,
    ``subtype``, ``name``, ``read(frames, dtype, always_2d, fill_value, out)``, ``seek``, ``tell``,
    ``close`` and the context manager.
    """
    p = os.fspath(path)
    f = open_wav(p) if _FAST_WAV else None
    if f is None:
        f = open_sound_file(p, "capture", "a sound file (WAV, FLAC, ...)", LocateError)
    if f.frames <= 0:
        f.close()
        raise LocateError(f"capture {p!r} has a header but no samples")
    return f


class _Tally:
    """What the feeding loop counted: frames fed and estimates made."""

    def __init__(self) -> None:
        self.frames = 0
        self.estimates = 0


def _feed(core: CoreStarter, pieces: Iterable[np.ndarray | int], tally: _Tally,
          flags: tuple[str, ...] = ()) -> Iterator[Estimate]:
    """The one feeding loop of files and iterators: each piece into the core, then its flush.

    A piece is a block (n, channels), or an int: that many samples already decoded into the
    room :meth:`CoreStarter.reserve` gave. ``flags`` are added to every estimate.
    """
    def out(ests):
        for e in ests:
            tally.estimates += 1
            if flags:
                e.flags = [*e.flags, *flags]
            yield e

    for piece in pieces:
        if isinstance(piece, int):
            tally.frames += piece
            yield from out(core.feed_reserved(piece))
        else:
            tally.frames += piece.shape[0]
            yield from out(core.feed(piece))
    yield from out(core.flush())


def _phase_cal_check(options: LocateOptions, is_complex: bool) -> tuple[tuple[str, ...], str | None]:
    """The flags and the warning of an array's phase calibration for this input (docs/method.md section 14.8)."""
    g = options.geometry
    if g.phase_offsets_rad is None:
        return (), None
    if not is_complex:
        return (), ("the array's phase calibration applies to complex baseband only; this capture is real, so "
                    "its channels are not equalised")
    cal, fc = g.phase_cal_center_hz, options.center_hz
    if cal is not None and fc is not None and not math.isclose(cal, fc, rel_tol=1e-12, abs_tol=0.5):
        return (PHASE_CAL_OFF_CENTRE,), (
            f"the capture is tuned to {fc / 1e6:.9g} MHz but the array's phase calibration was measured at "
            f"{cal / 1e6:.9g} MHz: a retune may change the receivers' phases; calibrate at this frequency")
    return (), None


def _checked_blocks(blocks: Iterable, n_channels: int | None, info: dict) -> Iterator[np.ndarray]:
    """Each block checked: a 2-D numeric array (n, channels), the same channels and kind (real or complex) as
    the first; ``info`` gets ``n_channels`` and ``is_complex`` from the first non-empty block."""
    for i, blk in enumerate(blocks):
        x = np.asarray(blk)
        if x.dtype.kind not in "iufc" or x.ndim != 2:
            raise LocateError(f"block {i} has shape {x.shape} and dtype {x.dtype}; each block must be a 2-D numeric "
                              f"array (n_samples, {n_channels or 'n_channels'}), real or complex")
        want = info.get("n_channels", n_channels)
        if want is not None and x.shape[1] != want:
            raise LocateError(f"block {i} has {x.shape[1]} channel(s) (shape {x.shape}); expected {want} like "
                              + ("the first block" if n_channels is None else "n_channels"))
        if x.shape[0] == 0:
            continue
        cplx = x.dtype.kind == "c"
        if "is_complex" not in info:
            info["n_channels"], info["is_complex"] = x.shape[1], cplx
        elif cplx != info["is_complex"]:
            raise LocateError(f"block {i} is {'complex' if cplx else 'real'} ({x.dtype}) but the first block was "
                              f"{'complex' if info['is_complex'] else 'real'}; feed one kind of samples")
        yield x if cplx else x.astype(np.float64, copy=False)


def locate_blocks(
    blocks: Iterable,
    options: LocateOptions,
    fs_hz: float,
    *,
    n_channels: int | None = None,
    center_hz: float | None = None,
    summary: dict | None = None,
) -> Iterator[Estimate]:
    """Estimates from any iterable of sample blocks: an SDR library's reader, a generator, a list.

    The blocks go through the same block core as :func:`locate_file` (which uses this loop
    too), cut by absolute sample index, so the same samples give the same estimates however
    they are split into blocks.

    Parameters
    ----------
    blocks : iterable of array_like, shape (n, n_channels)
        Real (sound) or complex (baseband IQ) samples, capture channel order; any and varying
        n (0 is skipped). Every block has the same channels and kind as the first.
    options : LocateOptions
    fs_hz : float > 0
        Sampling rate, Hz (complex samples per second for IQ).
    n_channels : int, optional
        Channels of every block; default the first block's.
    center_hz : float > 0, optional
        Centre (tuning) frequency of complex blocks, Hz; fills ``options.center_hz`` when that is
        None (the carrier phase needs it).
    summary : dict, optional
        Filled with ``mode``, ``fs_hz``, ``n_channels``, ``duration_s``, ``frames_read``,
        ``skipped_nonfinite``, ``estimates``, ``center_hz`` and ``warnings`` (list of str).

    Yields
    ------
    Estimate
        As each becomes complete (a block's estimates may wait for later blocks).

    Raises
    ------
    LocateError
        A block of the wrong shape, dtype, channel count or kind (which block, what was expected);
        too few channels for the array; ping mode with complex samples.
    """
    try:
        fs = float(fs_hz)
    except (TypeError, ValueError):
        fs = math.nan
    if not (math.isfinite(fs) and fs > 0):
        raise LocateError(f"fs_hz must be a positive sampling rate in Hz; got {fs_hz!r}")
    if n_channels is not None and (int(n_channels) != n_channels or n_channels < 1):
        raise LocateError(f"n_channels must be a positive number of channels; got {n_channels!r}")
    if center_hz is not None and not (math.isfinite(float(center_hz)) and float(center_hz) > 0):
        raise LocateError(f"center_hz must be a positive frequency in Hz; got {center_hz!r}")
    if options.center_hz is None and center_hz is not None:
        options = dataclasses.replace(options, center_hz=float(center_hz))
    info: dict = {}
    it = _checked_blocks(blocks, n_channels, info)
    first = next(it, None)  # the core needs the channel count and the kind before it starts
    tally = _Tally()
    core = None
    warnings: list[str] = []
    try:
        if first is None:
            return
        if options.mode == "ping" and info["is_complex"]:
            raise LocateError("ping mode takes real samples; complex baseband is located block by block: use "
                              "mode continuous (or auto)")
        flags, warn = _phase_cal_check(options, info["is_complex"])
        warnings += [warn] if warn else []
        core = CoreStarter(options, fs, info["n_channels"])

        def pieces():
            yield first
            yield from it

        yield from _feed(core, pieces(), tally, flags)
    finally:
        if summary is not None:
            summary.update(mode=(core.mode if core is not None else None) or options.mode, fs_hz=fs,
                           n_channels=info.get("n_channels", n_channels), duration_s=tally.frames / fs,
                           frames_read=tally.frames, skipped_nonfinite=0 if core is None else core.skipped_nonfinite,
                           estimates=tally.estimates, center_hz=options.center_hz, warnings=warnings)


def locate_file(
    path: str | os.PathLike | RadioCapture,
    options: LocateOptions,
    *,
    read_block_s: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    summary: dict | None = None,
) -> Iterator[Estimate]:
    """Estimates from a capture file, read in blocks (bounded memory).

    Parameters
    ----------
    path : str or path, or RadioCapture
        WAV, FLAC or anything soundfile reads; any rate; int or float samples. A SigMF
        recording (``.sigmf-meta``, ``.sigmf-data`` or ``.sigmf`` base name) or an open
        :class:`~.radio.RadioCapture` (:func:`~.radio.open_iq` for raw IQ) is read as
        complex baseband; its centre frequency fills ``options.center_hz`` when that is None.
    options : LocateOptions
    read_block_s : float, optional
        Seconds read at a time. Default: 1 s, and in ping mode less where 1 s of the
        samples as float64 would exceed :data:`READ_BLOCK_BYTES` (0.256 s of four channels
        at 192 kHz). The estimates do not depend on it.
    progress : callable(frames_done, frames_total), optional
    summary : dict, optional
        Filled with ``mode``, ``fs_hz``, ``n_channels``, ``duration_s``,
        ``skipped_nonfinite`` (blocks or pings skipped), ``estimates``, ``warnings``
        (list of str: an array's phase calibration that does not apply or was measured at
        another centre frequency).
    """
    if isinstance(path, RadioCapture) or is_sigmf_path(path):
        f = path if isinstance(path, RadioCapture) else open_sigmf(path, real_as_baseband=True)
        yield from _locate_radio(f, options, read_block_s=1.0 if read_block_s is None else read_block_s,
                                 progress=progress, summary=summary)
        return
    f = open_capture(path)
    with f:
        fs = float(f.samplerate)
        if options.band_hz is not None and options.band_hz[1] > fs / 2:
            raise LocateError(
                f"band {options.band_hz[0]:g}:{options.band_hz[1]:g} Hz reaches above the Nyquist "
                f"frequency {fs / 2:g} Hz of this {fs:g} Hz capture; choose HI below {fs / 2:g}"
            )
        if f.channels < 3:
            raise LocateError(
                f"capture has {f.channels} channel(s); a tetrahedral array needs 4 (or 3 for the "
                "degraded mode)"
            )
        core = CoreStarter(options, fs, f.channels)  # auto: decides from the first seconds
        total = f.frames
        tally = _Tally()
        flags, warn = _phase_cal_check(options, False)

        def pieces() -> Iterator[np.ndarray | int]:
            while True:
                n = read_block_frames(fs, f.channels, core.mode, read_block_s)  # auto mode may have chosen ping
                room = core.reserve(n)  # decode straight into the core's buffer
                try:
                    if room is None:
                        blk = f.read(n, dtype="float64", always_2d=True)
                    else:
                        blk = f.read(n, dtype="float64", always_2d=True, out=room)
                except RuntimeError as exc:  # truncated or corrupt data
                    raise LocateError(f"capture {f.name!r}: reading stopped at frame {tally.frames}: {exc}") from None
                if blk.shape[0] == 0:
                    return
                yield blk if room is None else blk.shape[0]
                if progress:
                    progress(tally.frames, total)

        try:
            yield from _feed(core, pieces(), tally, flags)
        finally:
            if summary is not None:
                summary.update(mode=core.mode or options.mode, fs_hz=fs, n_channels=f.channels,
                               duration_s=tally.frames / fs, frames_read=tally.frames, frames_expected=total,
                               skipped_nonfinite=core.skipped_nonfinite, estimates=tally.estimates,
                               warnings=[warn] if warn else [])


def _locate_radio(f: RadioCapture, options: LocateOptions, *, read_block_s: float,
                  progress: Callable[[int, int], None] | None, summary: dict | None) -> Iterator[Estimate]:
    """:func:`locate_file` for a radio capture (complex baseband, or real samples of a radio format)."""
    with f:
        fs = f.fs_hz
        if options.mode == "ping" and f.is_complex:
            raise LocateError("ping mode takes real captures; a radio capture (complex baseband) is located "
                              "block by block: use --mode continuous (or auto)")
        n_read = max(1, int(round(read_block_s * fs)))

        def reads() -> Iterator[np.ndarray]:
            done = 0
            while True:
                blk = f.read(n_read)
                if blk.shape[0] == 0:
                    return
                yield blk
                done += blk.shape[0]
                if progress:
                    progress(done, f.frames)

        inner: dict = {}
        try:
            yield from locate_blocks(reads(), options, fs, n_channels=f.n_channels, center_hz=f.center_hz,
                                     summary=inner)
        finally:
            if summary is not None:
                summary.update(inner, n_channels=f.n_channels, frames_expected=f.frames, format=f.format)
