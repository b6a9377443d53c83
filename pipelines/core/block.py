"""The block core: samples in, estimates out, the same for files and live input."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .buffer import SampleBuffer
from .continuous import ContinuousEstimator
from .options import Estimate, LocateError, LocateOptions
from .ping import PingEstimator
from .shared import fill_height_range, make_setup

__all__ = ["BlockCore"]

_ESTIMATORS: dict[str, type[ContinuousEstimator] | type[PingEstimator]] = {
    "continuous": ContinuousEstimator,
    "ping": PingEstimator,
}


class BlockCore:
    """Samples in, estimates out: the one core behind files and live input.

    A :class:`~.buffer.SampleBuffer` holds the samples by absolute index; one
    estimator (continuous blocks, or pings) cuts its analysis blocks or frames
    from it, so the same samples give the same estimates however they arrive.

    Parameters
    ----------
    options : LocateOptions
    fs_hz : float
        Sampling rate of the samples fed in.
    n_channels : int
        Channels of the capture (the geometry's channel map selects sensors).
    mode : {"ping", "continuous"}
        The resolved mode (see :func:`~.auto.decide_mode` for ``auto``).

    Attributes
    ----------
    o : LocateOptions
    fs : float
    mode : str
    setup : CoreSetup
        The options and the capture's layout, as the estimators use them.
    buffer : SampleBuffer
    estimator : ContinuousEstimator or PingEstimator
    """

    def __init__(self, options: LocateOptions, fs_hz: float, n_channels: int, mode: str):
        if mode not in _ESTIMATORS:
            raise LocateError(f"mode must be ping or continuous (decide_mode() resolves auto); got {mode!r}")
        self.setup = make_setup(options, fs_hz, n_channels)
        self.o = options
        self.fs = self.setup.fs
        self.mode = mode
        self.buffer = SampleBuffer(self.setup.sensor_channel, n_channels)
        self.estimator: ContinuousEstimator | PingEstimator = _ESTIMATORS[mode](self.setup)
        # the estimator's drain, bound once: feed calls it for every piece of input
        self._drain = self.estimator.drain if options.height_m is None else self._drain_height

    def _drain_height(self, buf: SampleBuffer, final: bool) -> list[Estimate]:
        return fill_height_range(self.estimator.drain(buf, final), self.o.height_m)

    @property
    def block_n(self) -> int:
        """Continuous mode's analysis block length, samples."""
        return max(16, int(round(self.o.block_s * self.fs)))

    @property
    def n_fed(self) -> int:
        """Samples fed so far."""
        return self.buffer.n_fed

    @property
    def skipped_nonfinite(self) -> int:
        """Blocks or pings skipped for NaN or inf samples so far."""
        return self.estimator.skipped_nonfinite

    def reserve(self, n: int) -> NDArray | None:
        """Room for ``n`` samples at the end of the input buffer, to be filled in place.

        For a reader that can decode straight into memory (``soundfile.read(out=...)``)
        and saves the copy that :meth:`feed` makes: fill the first rows of the array
        returned, shape (n, n_channels), then call :meth:`feed_reserved` with how many.
        None when the capture's channels are not the sensors in order (use :meth:`feed`).
        """
        return self.buffer.reserve(n)

    def feed_reserved(self, n: int) -> list[Estimate]:
        """:meth:`feed` for ``n`` samples written into the array from :meth:`reserve`."""
        self.buffer.feed_reserved(n)
        return self._drain(self.buffer, False)

    def feed(self, block: NDArray) -> list[Estimate]:
        """Add samples (shape (n, n_channels), capture order); return the estimates now complete."""
        b = np.asarray(block)
        if self.mode == "ping" and np.iscomplexobj(b):
            raise LocateError("ping mode takes real captures; a radio capture (complex baseband) is located "
                              "block by block: use --mode continuous (or auto)")
        self.buffer.append(b.reshape(b.shape[0], -1))
        return self._drain(self.buffer, False)

    def flush(self) -> list[Estimate]:
        """Process what is left at the end of the input."""
        return self._drain(self.buffer, True)
