"""Channel health: the figures the pipeline uses to drop a channel and choose
the three-sensor (degraded) mode."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from . import _kernels as K
from .._validate import check_block, check_positive

__all__ = ["ChannelHealth", "channel_health"]


@dataclass(frozen=True)
class ChannelHealth:
    """Health of each channel of one block; arrays of shape (n_channels,).

    Attributes
    ----------
    rms : ndarray
        RMS of the finite samples (sample units; NaN if none is finite).
    peak : ndarray
        Largest ``|x|`` of the finite samples.
    clip_fraction : ndarray
        Fraction of all samples at full scale (``|x| >= clip_level``), 0..1.
    n_nonfinite : ndarray of int
        Number of NaN or inf samples.
    dead : ndarray of bool
        RMS below ``dead_rms`` absolute, or more than ``dead_rel_db`` below the
        median RMS of the channels.
    clipped : ndarray of bool
        ``clip_fraction > max_clip_fraction``.
    ok : ndarray of bool
        Not dead, not clipped, every sample finite.
    """

    rms: NDArray[np.float64]
    peak: NDArray[np.float64]
    clip_fraction: NDArray[np.float64]
    n_nonfinite: NDArray[np.int64]
    dead: NDArray[np.bool_]
    clipped: NDArray[np.bool_]
    ok: NDArray[np.bool_]

    @property
    def working(self) -> NDArray[np.intp]:
        """Indices of the channels that are ``ok``."""
        return np.flatnonzero(self.ok)


def channel_health(
    block: ArrayLike,
    *,
    full_scale: float = 1.0,
    clip_tol: float = 1e-3,
    max_clip_fraction: float = 1e-3,
    dead_rms: float = 1e-6,
    dead_rel_db: float = 30.0,
) -> ChannelHealth:
    """RMS, clipping, dead-channel and non-finite figures per channel.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples; NaN and inf are counted, not rejected.
    full_scale : float > 0
        Full-scale amplitude (1.0 for soundfile's float reads).
    clip_tol : float in [0, 1)
        A sample is at full scale when ``|x| >= full_scale * (1 - clip_tol)``
        (the default counts 16-bit +32767/32768 as full scale).
    max_clip_fraction : float in [0, 1]
        Channels with more clipped samples than this are flagged ``clipped``.
    dead_rms : float >= 0
        Absolute RMS below which a channel is dead (sample units).
    dead_rel_db : float > 0
        A channel more than this many dB below the median channel RMS is dead.

    Returns
    -------
    ChannelHealth
    """
    x = check_block(block, require_finite=False)
    fs = check_positive(full_scale, "full_scale", "sample units")
    if not 0.0 <= float(clip_tol) < 1.0:
        raise InputError(f"clip_tol must be in [0, 1); got {clip_tol!r}")
    if not 0.0 <= float(max_clip_fraction) <= 1.0:
        raise InputError(f"max_clip_fraction must be in [0, 1]; got {max_clip_fraction!r}")
    dead_abs = check_positive(dead_rms, "dead_rms", "sample units", allow_zero=True)
    rel = check_positive(dead_rel_db, "dead_rel_db", "dB")
    stats = np.empty((x.shape[1], 5))
    K.health_stats(x, fs * (1.0 - float(clip_tol)), stats)
    n = x.shape[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(stats[:, 0] / stats[:, 1])
    clip = stats[:, 2] / n
    bad = stats[:, 3].astype(np.int64)
    fin = np.isfinite(rms)
    # np.median when every RMS is finite: the same value, without nanmedian's overhead
    med = np.median(rms) if fin.all() else np.nanmedian(rms) if fin.any() else np.nan
    with np.errstate(invalid="ignore"):
        dead = ~(rms > dead_abs) | (rms < med * 10.0 ** (-rel / 20.0))
    clipped = clip > float(max_clip_fraction)
    ok = ~dead & ~clipped & (bad == 0)
    return ChannelHealth(rms, stats[:, 4].copy(), clip, bad, dead, clipped, ok)
