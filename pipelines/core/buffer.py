"""The block core's sample buffer, addressed by absolute sample index.

The estimators cut their analysis blocks and frames at absolute sample
indices, so the same samples give the same estimates however the input is
split into pieces; the buffer keeps only what they may still need.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tetraloc.errors import InputError

__all__ = ["SampleBuffer"]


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
            cap = max(2 * (live + n), 1024)
            new = np.zeros((cap, m), dtype=self._store.dtype) if cap > self._store.shape[0] else self._store
            new[:live] = self._store[first:self._used]  # overlapping move is safe (copy first)
            self._store = new
            self._used = live
            self.data = self._store[:live]
