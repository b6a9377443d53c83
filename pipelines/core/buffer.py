"""The block core's sample buffer, addressed by absolute sample index.

The estimators cut their analysis blocks and frames at absolute sample
indices, so the same samples give the same estimates however the input is
split into pieces; the buffer keeps only what they may still need.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tetraloc import dsp
from tetraloc.errors import InputError

__all__ = ["FileWindow", "SampleBuffer"]

#: The store's size on growth, times the samples kept plus those asked room for: the bound of
#: its memory (rows) is this times the largest kept + asked for.
_GROWTH = 4


class SampleBuffer:
    """The sensors' samples fed so far, from ``start`` to ``n_fed`` (absolute indices).

    Parameters
    ----------
    sensor_channel : list of int
        Capture channel of each sensor (-1: missing, its column stays 0).
    n_channels : int
        Channels of the capture blocks fed in.

    The store is float64 until a complex block arrives (complex baseband of a radio
    capture), then complex128 from there on.

    Attributes
    ----------
    data : ndarray, shape (n_fed - start, n_sensors)
        The samples kept (a view of a larger store: appending rarely reallocates).
    start : int
        Absolute sample index of ``data[0]``.
    n_fed : int
        Samples fed so far.
    """

    def __init__(self, sensor_channel: list[int], n_channels: int):
        self.sensor_channel = list(sensor_channel)
        m = len(self.sensor_channel)
        self._store = np.zeros((0, m))
        self._used = 0  # rows of _store in use
        self.data = self._store[:0]
        self.start = 0
        self.n_fed = 0
        self._identity = self.sensor_channel == list(range(n_channels))

    @property
    def is_identity(self) -> bool:
        """Whether the capture's channels are the sensors in order."""
        return self._identity

    def reserve(self, n: int) -> NDArray | None:
        """Room for ``n`` samples at the end, to be filled in place (then :meth:`feed_reserved`).

        For a reader that decodes straight into memory (``soundfile.read(out=...)``):
        fill the first rows of the array returned, shape (n, n_channels). None when
        the capture's channels are not the sensors in order (use :meth:`append`).
        """
        if not self._identity:
            return None
        self._make_room(int(n))
        return self._store[self._used:self._used + int(n)]

    def feed_reserved(self, n: int) -> None:
        """Take ``n`` samples written into the array from :meth:`reserve`."""
        n = int(n)
        first = self._used - self.data.shape[0]
        if not 0 <= n <= self._store.shape[0] - self._used:
            raise InputError(f"feed_reserved({n}): more samples than reserved")
        self._used += n
        self.data = self._store[first:self._used]
        self.n_fed += n

    def append(self, block: NDArray) -> None:
        """Copy a capture block's (n, n_channels) sensor channels to the end (one copy)."""
        n = block.shape[0]
        if np.iscomplexobj(block) and not np.iscomplexobj(self._store):
            self._to_complex()
        self._make_room(n)
        first = self._used - self.data.shape[0]
        dst = self._store[self._used:self._used + n]
        if self._identity:
            dst[...] = block
        else:
            for k, c in enumerate(self.sensor_channel):
                if c >= 0:
                    dst[:, k] = block[:, c]
                else:
                    dst[:, k] = 0.0
        self._used += n
        self.data = self._store[first:self._used]
        self.n_fed += n

    def take(self, start: int, stop: int) -> NDArray:
        """The samples of absolute indices [start, stop) still kept (a view; clipped to what is there)."""
        a = max(start, self.start) - self.start
        b = min(stop, self.n_fed) - self.start
        return self.data[a:b]

    def block_energy(self, start: int, stop: int, block_len: int) -> NDArray:
        """:func:`dsp.block_energy` of ``take(start, stop)``."""
        return dsp.block_energy(self.take(start, stop), block_len)

    def trim(self, keep_from: int) -> None:
        """Forget the samples before absolute index ``keep_from``."""
        cut = min(keep_from - self.start, self.data.shape[0])
        if cut > 0:
            self.data = self.data[cut:]
            self.start += cut

    def _to_complex(self) -> None:
        live = self.data.shape[0]
        first = self._used - live
        self._store = self._store.astype(np.complex128)
        self.data = self._store[first:self._used]

    def _make_room(self, n: int) -> None:
        m = self._store.shape[1]
        live = self.data.shape[0]
        first = self._used - live
        if self._used + n > self._store.shape[0]:
            # room for _GROWTH times what is kept plus asked for: the kept samples are moved
            # to the front once per (_GROWTH - 1) * (live + n) samples appended (at 2, a ping
            # capture read in 1 s blocks moved its ~0.5 s kept every other read)
            cap = max(_GROWTH * (live + n), 1024)
            new = np.zeros((cap, m), dtype=self._store.dtype) if cap > self._store.shape[0] else self._store
            new[:live] = self._store[first:self._used]  # overlapping move is safe (copy first)
            self._store = new
            self._used = live
            self.data = self._store[:live]


#: Rows converted at a time by :meth:`FileWindow.block_energy` (a scratch that stays in cache).
_SCAN_ROWS = 16384


class FileWindow:
    """A capture file's frames by absolute index, converted to float64 only where they are taken.

    The ping core's buffer for a memory-mapped WAV capture (:class:`..wavfile.WavReader`, whose
    channels are the sensors in order): the samples stay in the file's map; :meth:`take`
    converts the frames asked for (the reader's own conversion, so the values it would have
    read), and :meth:`block_energy` computes the envelope through a small scratch instead of
    a float64 copy of the whole stream. The same interface as :class:`SampleBuffer` for the
    ping estimator (``start``, ``n_fed``, ``take``, ``trim``, ``block_energy``).

    Parameters
    ----------
    reader : WavReader
        Open; ``raw(start, stop)`` gives the frames as stored, ``release(start, stop)``
        unmaps the pages of frames no longer needed.
    convert : callable(raw, out=None) -> ndarray
        The reader's conversion (:func:`..wavfile.convert`).
    """

    def __init__(self, reader, convert):
        self._reader = reader
        self._convert = convert
        self.start = 0
        self.n_fed = 0
        self._scratch: NDArray | None = None

    def feed_reserved(self, n: int) -> None:
        """Take the next ``n`` frames of the file (clipped to its end)."""
        self.n_fed = min(self.n_fed + int(n), self._reader.frames)

    def take(self, start: int, stop: int) -> NDArray:
        """The samples of absolute indices [start, stop) still kept, converted (a new (n, channels) array)."""
        a = max(start, self.start)
        b = max(a, min(stop, self.n_fed))
        return self._convert(self._reader.raw(a, b))

    def block_energy(self, start: int, stop: int, block_len: int) -> NDArray:
        """:func:`dsp.block_energy` of ``take(start, stop)`` (the same numbers: each block's
        energy depends on its own rows only), converted in cached pieces of whole blocks."""
        L = int(block_len)
        a = max(start, self.start)
        b = max(a, min(stop, self.n_fed))
        nb = (b - a) // L
        out = np.empty(nb)
        step = max(1, _SCAN_ROWS // L) * L
        if self._scratch is None or self._scratch.shape[0] < step:
            self._scratch = np.empty((step, self._reader.channels))
        i = 0
        while i < nb * L:
            n = min(step, nb * L - i)
            x = self._convert(self._reader.raw(a + i, a + i + n), self._scratch[:n])
            out[i // L:(i + n) // L] = dsp.block_energy(x, L)
            i += n
        return out

    def trim(self, keep_from: int) -> None:
        """Forget the frames before absolute index ``keep_from`` (their pages are unmapped)."""
        cut = min(keep_from, self.n_fed) - self.start
        if cut > 0:
            self._reader.release(self.start, self.start + cut)
            self.start += cut
