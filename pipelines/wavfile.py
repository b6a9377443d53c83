"""WAV captures read from the file's memory map: samples converted only when read.

The file pipeline spends much of its time decoding: libsndfile turns a 192 kHz four-channel
PCM_24 WAV into float64 at only a few hundred times real time on one core. For the plain WAV
layouts -- RIFF/WAVE, ``fmt `` tag PCM (1), IEEE float (3) or EXTENSIBLE (0xFFFE) with the PCM
or float sub-format, 16, 24 or 32-bit PCM, 32 or 64-bit float -- :func:`open_wav` maps the data
chunk and :class:`WavReader` converts it with a numba kernel straight into the caller's array
(PCM_24 unpacked in the kernel). Every other file (RF64, W64, RIFX, 8-bit, A-law, ADPCM, FLAC,
a header this module does not take at face value, a file libsndfile refuses or reads
otherwise) gets None, and the caller uses soundfile as before
(:func:`tetraloc.pipelines.open_capture` does). libsndfile opens each file once to confirm
the header figures and the first and last frames (it judges chunks this module skips).

The values are libsndfile's to the bit: PCM is scaled by powers of two (2**-15, 2**-23,
2**-31), float is copied. A data chunk that claims more bytes than the file holds (a capture
cut short) gives the whole frames that are there, as libsndfile does. Only the frames read are
converted, and their pages are unmapped once read, so the resident size stays bounded. How
fast: docs/speed.md section 1.

:meth:`WavReader.raw` and :func:`convert` are for a later step of a pipeline that works on raw
samples first -- e.g. pulse energy on the integers to find the pings -- and converts only the
windows it processes.
"""

from __future__ import annotations

import mmap
import os
import stat
import struct
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _wavkernels as _k

__all__ = ["FAST_SUBTYPES", "WavReader", "open_wav", "convert"]

#: Subtypes :func:`open_wav` reads itself (others go to soundfile).
FAST_SUBTYPES = ("PCM_16", "PCM_24", "PCM_32", "FLOAT", "DOUBLE")

#: (format tag, bits per sample) -> subtype.
_SUBTYPES = {(1, 16): "PCM_16", (1, 24): "PCM_24", (1, 32): "PCM_32", (3, 32): "FLOAT", (3, 64): "DOUBLE"}
#: The raw sample of each subtype (PCM_24: bytes, three per sample).
_RAW_DTYPES: dict[str, np.dtype] = {"PCM_16": np.dtype("<i2"), "PCM_24": np.dtype("u1"),
                                    "PCM_32": np.dtype("<i4"), "FLOAT": np.dtype("<f4"), "DOUBLE": np.dtype("<f8")}
_KERNELS = {"PCM_16": _k.pcm16, "PCM_24": _k.pcm24, "PCM_32": _k.pcm32, "FLOAT": _k.copy, "DOUBLE": _k.copy}
#: The last 14 bytes of KSDATAFORMAT_SUBTYPE_PCM / _IEEE_FLOAT (the first two are the format tag).
_GUID_TAIL = bytes.fromhex("000000001000800000aa00389b71")
_EXTENSIBLE = 0xFFFE
#: libsndfile's SF_MAX_CHANNELS.
_MAX_CHANNELS = 1024
_OUT_DTYPES = ("float64", "float32")
#: madvise advice that unmaps pages read (Unix; None where mmap has no madvise).
_DONTNEED = getattr(mmap, "MADV_DONTNEED", None) if hasattr(mmap.mmap, "madvise") else None


@dataclass(frozen=True)
class _Layout:
    """Where a WAV file's samples are: what :func:`_parse` found."""

    samplerate: int
    channels: int
    subtype: str
    offset: int  # bytes from the start of the file to the first sample
    frames: int  # whole frames in the data chunk and in the file
    format: str  # "WAV", or "WAVEX" for the EXTENSIBLE header (soundfile's names)


def _frame_bytes(subtype: str, channels: int) -> int:
    return channels * _RAW_DTYPES[subtype].itemsize * (3 if subtype == "PCM_24" else 1)


def _printable(tag: bytes) -> bool:
    return all(32 <= c < 127 for c in tag)


def _parse_fmt(body: bytes) -> tuple[int, int, str, str] | None:
    """(channels, samplerate, subtype, format) of a ``fmt `` chunk this reader takes, else None."""
    if len(body) < 16:
        return None
    tag, channels, rate, _, align, bits = struct.unpack_from("<HHIIHH", body)
    if tag == _EXTENSIBLE:
        if len(body) < 40:
            return None
        cb, valid, _, guid = struct.unpack_from("<HHI16s", body, 16)
        if cb < 22 or valid != bits or guid[2:] != _GUID_TAIL:
            return None
        tag = struct.unpack_from("<H", guid)[0]
    subtype = _SUBTYPES.get((tag, bits))
    if subtype is None or not 0 < channels <= _MAX_CHANNELS or rate <= 0 or align != channels * bits // 8:
        return None
    return channels, rate, subtype, "WAVEX" if struct.unpack_from("<H", body)[0] == _EXTENSIBLE else "WAV"


def _parse(fh: Any, size: int) -> _Layout | None:
    """The layout of an open WAV file of ``size`` bytes, or None for anything soundfile should read.

    Chunks before ``data`` are skipped (an odd size with its pad byte), those after it are not
    looked at. None for a second ``fmt ``, ``data`` before ``fmt ``, a chunk id that is not text,
    a chunk other than ``data`` that runs past the end of the file, a data size of 0 (libsndfile
    reads a capture that was never closed as the rest of the file), and any ``fmt `` but the
    layouts of :data:`FAST_SUBTYPES` with a consistent block size.
    """
    head = fh.read(12)
    if len(head) < 12 or head[:4] != b"RIFF" or head[8:] != b"WAVE":
        return None
    pos, fmt = 12, None
    while pos + 8 <= size:
        fh.seek(pos)
        tag, n = struct.unpack("<4sI", fh.read(8))
        if not _printable(tag):
            return None
        body = pos + 8
        if tag == b"data":
            if fmt is None or n == 0:
                return None
            channels, rate, subtype, form = fmt
            return _Layout(rate, channels, subtype, body, min(n, size - body) // _frame_bytes(subtype, channels), form)
        if body + n > size:
            return None
        if tag == b"fmt ":
            if fmt is not None:
                return None
            fmt = _parse_fmt(fh.read(n))
            if fmt is None:
                return None
        pos = body + n + (n & 1)
    return None


class WavReader:
    """A WAV capture read from its memory map, in the part of ``soundfile.SoundFile`` the pipelines use.

    Made by :func:`open_wav`. ``samplerate`` (Hz, int), ``channels``, ``frames``, ``format``
    ("WAV" or "WAVEX"), ``subtype`` (one of :data:`FAST_SUBTYPES`), ``name`` (the path given), ``read``,
    ``seek``, ``tell``, ``close`` and the context manager behave like soundfile's (``format`` is
    "WAVEX" for the EXTENSIBLE header, as soundfile says), and ``read``
    gives the very same values. :meth:`raw` and :func:`convert` give the samples unconverted
    (see the module notes).

    The file must not shrink while it is open: the pages of a memory map that the file no longer
    holds cannot be read (the process gets SIGBUS). :meth:`read` checks the file's size first and
    raises ``OSError`` when it has shrunk below the frames asked for; a view from :meth:`raw` is
    not checked, nor a file cut while a read runs.
    """

    endian = "FILE"
    mode = "r"
    sections = 1

    def __init__(self, path: str, layout: _Layout) -> None:
        self.name = path
        self.samplerate = layout.samplerate
        self.channels = layout.channels
        self.frames = layout.frames
        self.subtype = layout.subtype
        self.format = layout.format
        self._pos = 0
        self._sf: Any = None
        self._mm: mmap.mmap | None = None
        self._offset = layout.offset
        self._block = _frame_bytes(layout.subtype, layout.channels)
        self.closed = False
        dt = _RAW_DTYPES[layout.subtype]
        shape: tuple[int, ...] = (layout.frames, layout.channels) + ((3,) if layout.subtype == "PCM_24" else ())
        count = int(np.prod(shape))
        if count == 0:
            self._data = np.zeros(shape, dtype=dt)
            return
        with open(path, "rb") as fh:
            self._mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            if hasattr(self._mm, "madvise") and hasattr(mmap, "MADV_SEQUENTIAL"):
                self._mm.madvise(mmap.MADV_SEQUENTIAL)
            self._data = np.frombuffer(self._mm, dtype=dt, count=count, offset=layout.offset).reshape(shape)
        except BaseException:
            self._mm.close()
            raise

    # -- soundfile's interface ----------------------------------------------------------------------
    def __repr__(self) -> str:
        return (f"WavReader({self.name!r}, samplerate={self.samplerate}, channels={self.channels}, "
                f"format={self.format!r}, subtype={self.subtype!r}, frames={self.frames})")

    def __len__(self) -> int:
        return self.frames

    def __enter__(self) -> WavReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        """The read position, frames from the start."""
        self._check_open()
        return self._pos

    def seek(self, frames: int, whence: int = os.SEEK_SET) -> int:
        """Move the read position to ``frames`` from the start (``whence`` 0), the position (1) or the end (2).

        Returns the new position. RuntimeError (as soundfile's) for a position outside 0..frames.
        """
        self._check_open()
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self._pos, os.SEEK_END: self.frames}.get(whence)
        if base is None:
            raise ValueError(f"whence must be 0 (SEEK_SET), 1 (SEEK_CUR) or 2 (SEEK_END); got {whence!r}")
        target = base + int(frames)
        if not 0 <= target <= self.frames:
            raise RuntimeError(f"cannot seek to frame {target} of {self.name!r}: it has {self.frames} frames")
        self._pos = target
        return target

    def read(self, frames: int = -1, dtype: str = "float64", always_2d: bool = False,
             fill_value: float | None = None, out: NDArray | None = None) -> NDArray:
        """Read ``frames`` frames (all that are left when negative) from the position, as ``soundfile.read``.

        Parameters
        ----------
        frames : int
            Frames to read; fewer come back at the end of the file (unless ``fill_value``).
        dtype : {"float64", "float32", "int16", "int32"}
            Of the array returned; float samples are normalised to [-1, 1) (integers are read
            by soundfile, as libsndfile converts them).
        always_2d : bool
            Shape (frames, channels) also for one channel.
        fill_value : float, optional
            Fills the frames asked for past the end of the file (the array keeps its length).
        out : ndarray, optional
            C-contiguous (n, channels) (or (n,) for one channel) float64 or float32 array to
            fill; ``dtype`` and ``always_2d`` are then ignored and at most ``len(out)`` frames
            are read.

        Returns
        -------
        ndarray
            The frames read: ``out[:n]`` when ``out`` is given.
        """
        self._check_open()
        if np.dtype(dtype if out is None else out.dtype).name not in _OUT_DTYPES:
            return self._read_soundfile(frames, dtype, always_2d, fill_value, out)
        left = self.frames - self._pos
        if out is None:
            n = left if frames < 0 or (frames > left and fill_value is None) else int(frames)
            out = np.empty((n, self.channels) if always_2d or self.channels > 1 else (n,), dtype=dtype)
        else:
            if out.ndim not in (1, 2) or (1 if out.ndim == 1 else out.shape[1]) != self.channels:
                raise ValueError(f"Invalid shape: {out.shape!r} (expected (n, {self.channels}): "
                                 f"{self.channels} channel(s))")
            if not out.flags.c_contiguous:
                raise ValueError("Data must be C-contiguous")
            n = len(out) if frames < 0 or frames > len(out) else int(frames)
        got = min(n, left)
        if got and self._mm is not None:
            self._check_size(self._pos + got)
        convert(self._data[self._pos:self._pos + got], out[:got])
        self._release(self._pos, self._pos + got)
        self._pos += got
        if len(out) > got:
            if fill_value is None:
                out = out[:got]
            else:
                out[got:] = fill_value
        return out

    def close(self) -> None:
        """Release the file (a view from :meth:`raw` still held keeps its memory map until it goes)."""
        if self.closed:
            return
        self.closed = True
        self._data = np.zeros((0, self.channels), dtype=self._data.dtype)
        if self._sf is not None:
            self._sf.close()
            self._sf = None
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # views of it are still held: the map goes with the last of them
                pass
            self._mm = None

    # -- raw samples --------------------------------------------------------------------------------
    def raw(self, start: int = 0, stop: int | None = None) -> NDArray:
        """Frames ``start:stop`` as stored, unconverted: a read-only view of the memory map.

        For a step that works on the integers (or floats) as stored and converts only what it
        keeps, with :func:`convert`. The read position does not move. The view reads the file
        itself: if another program cuts the file short while the view is held, touching the
        lost part kills the process (SIGBUS, which Python cannot catch; :meth:`read` checks the
        size first and raises ``OSError`` instead). Copy what must outlive such a change.

        Returns
        -------
        ndarray, read-only
            Shape (stop - start, channels) of little-endian int16 (PCM_16), int32 (PCM_32),
            float32 (FLOAT) or float64 (DOUBLE) samples at full scale 2**15, 2**31 or 1;
            PCM_24: uint8 of shape (stop - start, channels, 3), the three bytes of each sample
            least significant first.
        """
        self._check_open()
        stop = self.frames if stop is None else stop
        if not (0 <= start <= stop <= self.frames):
            raise ValueError(f"raw({start}, {stop}): frames must satisfy 0 <= start <= stop <= {self.frames}")
        return self._data[start:stop]

    # -- private ------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("I/O operation on closed file")

    def _check_size(self, stop: int) -> None:
        """Refuse to touch frames that the file no longer holds: a mapped page past the end of a file
        that has shrunk since it was opened kills the process (SIGBUS) instead of raising. One
        ``fstat`` of the map's own descriptor per read; a file cut while a read runs is not covered."""
        assert self._mm is not None
        need = self._offset + stop * self._block
        size = self._mm.size()
        if size < need:
            raise OSError(f"{self.name}: the file shrank while it was being read (it held "
                          f"{self._offset + self.frames * self._block} bytes when opened, {size} now; frame "
                          f"{stop} needs {need}); is another program rewriting it? Copy the capture and read "
                          "the copy")

    def _release(self, start: int, stop: int) -> None:
        """Unmap the whole pages of frames start:stop, which have been read (the file's pages stay in the page cache).

        Without it the process's resident size grows by the file's size as it is read (clean
        pages the kernel may take back, but counted as the process's). A view from :meth:`raw`
        of those frames stays valid: its pages come back from the file when it is touched.
        """
        if self._mm is None or _DONTNEED is None:
            return
        a = (self._offset + start * self._block) // mmap.PAGESIZE * mmap.PAGESIZE
        b = (self._offset + stop * self._block) // mmap.PAGESIZE * mmap.PAGESIZE
        if b > a:
            self._mm.madvise(_DONTNEED, a, b - a)

    def _read_soundfile(self, frames, dtype, always_2d, fill_value, out) -> NDArray:
        """soundfile's read at this position (integer dtypes, or a dtype soundfile rejects in its words)."""
        if self._sf is None:
            import soundfile as sf

            self._sf = sf.SoundFile(self.name)
        self._sf.seek(self._pos)
        x = self._sf.read(frames, dtype=dtype, always_2d=always_2d, fill_value=fill_value, out=out)
        self._pos = self._sf.tell()
        return x


def convert(raw: NDArray, out: NDArray | None = None) -> NDArray:
    """Samples as stored (from :meth:`WavReader.raw`) -> float64 (or float32), as ``soundfile.read`` gives them.

    Parameters
    ----------
    raw : ndarray
        (n, channels) int16, int32, float32 or float64, or (n, channels, 3) uint8 (PCM_24);
        C-contiguous rows (any slice of frames of :meth:`WavReader.raw`).
    out : ndarray, optional
        C-contiguous float64 or float32 array of n * channels elements ((n, channels) or, for one
        channel, (n,)); default a new (n, channels) float64 array.

    Returns
    -------
    ndarray
        ``out``: PCM scaled to [-1, 1) by 2**-15, 2**-23 or 2**-31, float as stored.
    """
    pcm24 = raw.dtype == np.uint8
    if raw.ndim != (3 if pcm24 else 2) or (pcm24 and raw.shape[2] != 3):
        raise ValueError(f"raw has shape {raw.shape} and dtype {raw.dtype}; expected (n, channels) samples or "
                         "(n, channels, 3) bytes of PCM_24, as WavReader.raw gives them")
    if pcm24:
        subtype = "PCM_24"
    else:
        subtype = {"i2": "PCM_16", "i4": "PCM_32", "f4": "FLOAT", "f8": "DOUBLE"}.get(raw.dtype.str[1:], "")
        if not subtype or raw.dtype.byteorder == (">" if sys.byteorder == "little" else "<"):
            raise ValueError(f"raw has dtype {raw.dtype}; expected native int16, int32, float32, float64 or "
                             "uint8 (PCM_24), as WavReader.raw gives them")
    if out is None:
        out = np.empty(raw.shape[:2], dtype=np.float64)
    elif out.dtype.name not in _OUT_DTYPES or not out.flags.c_contiguous or out.size != raw.shape[0] * raw.shape[1]:
        raise ValueError(f"out has shape {out.shape}, dtype {out.dtype}; expected a C-contiguous float64 or "
                         f"float32 array of {raw.shape[0]} x {raw.shape[1]} samples")
    if out.size:
        src = raw.reshape(-1) if raw.flags.c_contiguous else np.ascontiguousarray(raw).reshape(-1)
        _KERNELS[subtype](src, out.reshape(-1))
    return out


def open_wav(path: str | os.PathLike) -> WavReader | None:
    """A :class:`WavReader` of a WAV file of :data:`FAST_SUBTYPES`, else None (read it with soundfile).

    None also for a file that cannot be opened, whose header this module does not take at face
    value, or that libsndfile refuses or reads otherwise (it opens the file once to check the
    header figures and the first and last frames): soundfile then reads it, or says what is wrong
    in its words, as before. Little-endian machines only (None elsewhere).
    """
    p = os.fspath(path)
    if sys.byteorder != "little":
        return None
    try:
        if not stat.S_ISREG(os.stat(p).st_mode):  # a pipe or a device: not mapped, and not opened here
            return None
        with open(p, "rb") as fh:
            layout = _parse(fh, os.fstat(fh.fileno()).st_size)
        if layout is None:
            return None
        r = WavReader(p, layout)
    except (OSError, ValueError, struct.error):
        return None
    if not _soundfile_agrees(r):
        r.close()
        return None
    return r


def _soundfile_agrees(r: WavReader, n: int = 16) -> bool:
    """libsndfile opens the file and finds the same rate, channels, frames, format and subtype, and the
    same first and last ``n`` frames (so the same data offset).

    libsndfile also judges chunks this module skips (a bad ``PEAK`` chunk after the data makes
    it refuse the file); what it refuses or reads otherwise stays with it. One header parse and
    two short reads.
    """
    import soundfile as sf

    try:
        with sf.SoundFile(r.name) as g:
            if (g.samplerate, g.channels, g.frames, g.format, g.subtype) != (
                    r.samplerate, r.channels, r.frames, r.format, r.subtype):
                return False
            for start in sorted({0, max(0, r.frames - n)}):
                g.seek(start)
                want = g.read(n, dtype="float64", always_2d=True)
                if not np.array_equal(convert(r.raw(start, start + want.shape[0])), want, equal_nan=True):
                    return False
    except (RuntimeError, ValueError, TypeError, OSError):
        return False
    return True
