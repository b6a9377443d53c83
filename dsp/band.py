"""The analysis band of a block, found from its spectrum.

A whitening GCC weighting gives every bin of its band about equal weight, so
bins with noise only must be left out: the band is where the signal's power
is, and (for a continuous source) where neighbouring channels are coherent.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from . import _kernels as K
from .._validate import check_fs, check_positive

__all__ = ["spectrum_band"]

#: A window of bins is coherent when the squared coherence of neighbouring channels
#: (mean over the pairs) is at least this fraction of the block's largest -- for a strong
#: source, a per-bin SNR of about 0 dB -- and at least a multiple of the ~1 / window that
#: noise alone reaches (its largest over a block's windows stays below ~4.5 / window for
#: the window sums used); the window has at least _COH_MIN_BINS bins.
_COH_RELATIVE = 0.5
_COH_NOISE_MULTIPLE = 4.5
_COH_MIN_BINS = 8


def spectrum_band(
    spectrum: NDArray[np.complex128],
    fs_hz: float,
    nfft: int,
    *,
    max_delay_s: float,
    coherent: bool = True,
    min_hz: float = 20.0,
) -> tuple[float, float]:
    """The band (low_hz, high_hz) where a block's signal is, from its spectrum.

    The bins where the channels' summed power, smoothed over nfft / 256 bins,
    is within 30 dB of its peak (at or above ``min_hz``); within those, up to
    the last bin where neighbouring channels are coherent (and from the first,
    when that lies well above the bins examined), so that noise-only bins
    within 30 dB of the peak do not get a whitening weighting's full weight.
    Coherence is examined only above ``1 / (2 max_delay_s)``, the first zero of
    a diffuse field's coherence: below it a reverberant room's diffuse sound is
    coherent as well and would draw the band to it. The coherence window keeps
    a pair delay's phase turn across it below ~1 rad; when that leaves fewer
    than 8 bins, or no bin is coherent, or ``coherent`` is False, the 30 dB
    rule alone decides.

    Parameters
    ----------
    spectrum : ndarray, complex, shape (nfft // 2 + 1, n_channels)
        rfft of the (tapered or windowed) block, zero-padded to ``nfft``.
    fs_hz : float > 0
        Sampling rate, Hz.
    nfft : int
        The transform length.
    max_delay_s : float >= 0
        Largest delay between two channels (the array's transit time), seconds:
        sets the coherence window.
    coherent : bool
        Also apply the coherence rule (continuous sources; a pulse segment's
        reverberation is coherent mostly at low frequencies, so pings use the
        30 dB rule only).
    min_hz : float >= 0
        Bins below this frequency are not considered, Hz.

    Returns
    -------
    (low_hz, high_hz)
        The band; (0, fs / 2) when the block has no power. ``high_hz`` is at
        most 0.98 fs / 2.
    """
    X = spectrum
    if not isinstance(X, np.ndarray) or X.ndim != 2 or X.dtype != np.complex128:
        raise InputError(f"spectrum must be a complex128 array (n_bins, n_channels); got "
                         f"{getattr(X, 'dtype', type(X).__name__)} of shape {getattr(X, 'shape', None)}")
    fs = check_fs(fs_hz)
    if int(nfft) != nfft or X.shape[0] != int(nfft) // 2 + 1:
        raise InputError(f"nfft = {nfft!r} does not match the spectrum's {X.shape[0]} bins "
                         "(an rfft of nfft points has nfft // 2 + 1)")
    nfft = int(nfft)
    transit = check_positive(max_delay_s, "max_delay_s", "s", allow_zero=True)
    df = fs / nfft
    out = np.empty(3)
    cut = int(math.ceil(check_positive(min_hz, "min_hz", "Hz", allow_zero=True) / df))
    K.band_edges(X, max(1, nfft // 256), cut, out)
    if out[1] < 0:
        return (0.0, fs / 2)
    k_lo, k_hi = out[1], out[2]
    wc = min(nfft // 256, int(nfft / (2.0 * math.pi * max(1.0, transit * fs))))
    k_dc = 0
    if coherent and wc >= _COH_MIN_BINS and X.shape[1] >= 2 and transit > 0:
        k_dc = int(math.ceil(1.0 / (2.0 * transit) / df))
    # the coherence rule looks above the diffuse field's first zero (k_dc): a band that lies
    # wholly below it (a low thump on a small array) is the power rule's alone
    if coherent and wc >= _COH_MIN_BINS and X.shape[1] >= 2 and k_hi > k_dc + wc:
        # below the first zero of a diffuse field's coherence for the widest pair,
        # sin(kd) / (kd) at kd = pi (f = 1 / (2 max_delay)), a reverberant room's diffuse
        # sound is coherent too: coherence there tells nothing about where the source is,
        # so the rule looks above it only, and the power rule keeps the bins below
        coh = np.empty(3)
        K.coherent_band(X, wc, max(cut, k_dc), _COH_RELATIVE, _COH_NOISE_MULTIPLE / wc, coh)
        if coh[0] >= 0 and coh[1] > coh[0]:
            k_hi = min(k_hi, coh[1])
            if coh[0] > max(cut, k_dc) + wc:  # the coherent part starts well above: nothing below
                k_lo = max(k_lo, coh[0])
        if k_hi <= k_lo:  # the coherent run lies outside the power band: the power rule decides
            k_lo, k_hi = out[1], out[2]
    lo = float(k_lo * df)
    hi = float(min(k_hi * df, 0.98 * fs / 2))
    return (lo, hi) if hi > lo else (0.0, fs / 2)
