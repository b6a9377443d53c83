"""DC removal and band-pass filtering of (n_samples, n_channels) blocks.

Identical linear filters on every channel leave the delays between channels
unchanged, so a causal filter is as good as a zero-phase one for delay
estimation; zero phase (forward-backward) matters only where absolute timing
is used (onsets, gates) and is the default where the block is long enough.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from ..errors import InputError
from . import _kernels as K
from .._validate import check_block, check_fs, check_positive

__all__ = ["remove_dc", "design_bandpass", "bandpass", "StreamingBandpass"]


def remove_dc(block: ArrayLike, *, method: Literal["mean", "median"] = "mean") -> NDArray[np.float64]:
    """Subtract each channel's mean (or median) from a block.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples (any scale).
    method : {"mean", "median"}
        ``"median"`` is robust to impulsive noise and to a pulse filling part of
        the block.

    Returns
    -------
    ndarray, shape (n_samples, n_channels), float64
        A new array; the input is not modified.
    """
    x = check_block(block)
    if method == "mean":
        return x - x.mean(axis=0, keepdims=True)
    if method == "median":
        return x - np.median(x, axis=0, keepdims=True)
    raise InputError(f"method must be 'mean' or 'median'; got {method!r}")


def design_bandpass(
    fs_hz: float, low_hz: float | None, high_hz: float | None, *, order: int = 4
) -> NDArray[np.float64]:
    """Butterworth band-pass (or high-/low-pass) as second-order sections.

    Parameters
    ----------
    fs_hz : float > 0
        Sampling rate in Hz.
    low_hz, high_hz : float or None
        Band edges in Hz, ``0 < low_hz < high_hz < fs_hz / 2``. ``low_hz=None``
        gives a low-pass at ``high_hz``; ``high_hz=None`` a high-pass at
        ``low_hz`` (DC removal with a transition band).
    order : int >= 1
        Butterworth order of each edge.

    Returns
    -------
    ndarray, shape (n_sections, 6)
        ``sos`` for :func:`scipy.signal.sosfilt` / ``sosfiltfilt``.
    """
    return _checked_design(fs_hz, low_hz, high_hz, order)[0].copy()


def _checked_design(fs_hz, low_hz, high_hz, order):
    fs = check_fs(fs_hz)
    nyq = fs / 2.0
    if int(order) != order or order < 1:
        raise InputError(f"order must be a positive integer; got {order!r}")
    lo = None if low_hz is None else check_positive(low_hz, "low_hz", "Hz")
    hi = None if high_hz is None else check_positive(high_hz, "high_hz", "Hz")
    for name, v in (("low_hz", lo), ("high_hz", hi)):
        if v is not None and v >= nyq:
            raise InputError(
                f"{name} = {v:g} Hz is not below the Nyquist frequency {nyq:g} Hz of fs_hz = {fs:g}"
            )
    if lo is None and hi is None:
        raise InputError("give low_hz, high_hz or both (in Hz); both are None")
    if lo is not None and hi is not None and not lo < hi:
        raise InputError(f"low_hz must be below high_hz; got low_hz={lo:g}, high_hz={hi:g}")
    return _design(fs, lo, hi, int(order))


@lru_cache(maxsize=64)
def _design(fs: float, lo: float | None, hi: float | None, order: int):
    """(sos, sosfilt_zi, default odd-pad length) of a checked design, computed once per design.

    A pipeline filters every block with the same few designs; the Butterworth
    design and its steady-state states cost more than filtering a short block.
    The arrays are read-only (shared between calls).
    """
    if lo is not None and hi is not None:
        sos = signal.butter(order, [lo, hi], btype="bandpass", fs=fs, output="sos")
    elif lo is None:
        sos = signal.butter(order, hi, btype="lowpass", fs=fs, output="sos")
    else:
        sos = signal.butter(order, lo, btype="highpass", fs=fs, output="sos")
    zi = signal.sosfilt_zi(sos)
    # scipy.signal.sosfiltfilt's default padlen
    pad = 3 * (2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum())))
    sos = np.ascontiguousarray(sos, dtype=np.float64)
    zi = np.ascontiguousarray(zi, dtype=np.float64)
    sos.flags.writeable = False
    zi.flags.writeable = False
    return sos, zi, pad


def _filter_columns(design, x, zero_phase: bool):
    sos, zi, default_pad = design
    if not zero_phase:
        return signal.sosfilt(sos.copy(), x, axis=0)  # scipy wants a writeable sos
    # forward-backward (scipy.signal.sosfiltfilt, odd padding); shorter padding for short blocks
    x = np.ascontiguousarray(x, dtype=np.float64)
    n, m = x.shape
    padlen = min(default_pad, n - 1)
    ext = np.empty((n + 2 * padlen, m))
    out = np.empty((n, m))
    K.sosfiltfilt(sos, zi, x, padlen, ext, out)
    return out


def bandpass(
    block: ArrayLike,
    fs_hz: float,
    low_hz: float | None,
    high_hz: float | None,
    *,
    order: int = 4,
    zero_phase: bool = True,
) -> NDArray:
    """Band-pass every channel of a block with the same Butterworth filter.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples, or complex baseband (filtered as real and imaginary parts).
    fs_hz : float > 0
        Sampling rate in Hz.
    low_hz, high_hz : float or None
        Band edges in Hz (see :func:`design_bandpass`).
    order : int
        Butterworth order per edge (the zero-phase filter has twice the
        attenuation and a squared magnitude response).
    zero_phase : bool
        ``True``: forward-backward filtering (no delay, for onsets and gates);
        ``False``: causal, as a live stream would run it (use
        :class:`StreamingBandpass` to carry the state across blocks).

    Returns
    -------
    ndarray, same shape and kind as ``block``
    """
    x = check_block(block, allow_complex=True, min_samples=2)
    d = _checked_design(fs_hz, low_hz, high_hz, order)
    if np.iscomplexobj(x):
        return _filter_columns(d, x.real, zero_phase) + 1j * _filter_columns(d, x.imag, zero_phase)
    return _filter_columns(d, x, zero_phase)


class StreamingBandpass:
    """Causal band-pass whose state carries over from one block to the next.

    Feeding a long signal block by block gives exactly ``bandpass(...,
    zero_phase=False)`` of the whole signal.

    Parameters
    ----------
    fs_hz, low_hz, high_hz, order
        As for :func:`design_bandpass`.
    n_channels : int >= 1
        Channels per block.
    """

    def __init__(
        self,
        fs_hz: float,
        low_hz: float | None,
        high_hz: float | None,
        n_channels: int,
        *,
        order: int = 4,
    ) -> None:
        self.sos = design_bandpass(fs_hz, low_hz, high_hz, order=order)
        if int(n_channels) != n_channels or n_channels < 1:
            raise InputError(f"n_channels must be a positive integer; got {n_channels!r}")
        self.n_channels = int(n_channels)
        self.reset()

    def reset(self) -> None:
        """Forget the filter state (start from rest)."""
        self._zi = np.zeros((len(self.sos), 2, self.n_channels))

    def process(self, block: ArrayLike) -> NDArray[np.float64]:
        """Filter the next block, shape (n_samples, n_channels); returns the same shape."""
        x = check_block(block)
        if x.shape[1] != self.n_channels:
            raise InputError(
                f"block has {x.shape[1]} channels; this filter was made for {self.n_channels}"
            )
        y, self._zi = signal.sosfilt(self.sos, x, axis=0, zi=self._zi)
        return y
