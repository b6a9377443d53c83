"""Limiter / FM capture (paper Section 7.1).

Hard limiting keeps the sign (the zero crossings, hence the phase) of an
IF-band signal and discards its amplitude: the stronger of two signals
captures the output, and impulsive noise can add no more than full scale to a
sample. Complex baseband is limited to unit modulus, which keeps the phase
exactly.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from .._validate import check_block, check_positive

__all__ = ["LimiterMode", "limit", "robust_scale"]

LimiterMode = Literal["hard", "soft"]

#: MAD of a zero-mean Gaussian times this is its standard deviation.
_MAD_TO_STD = 1.482602218505602


def robust_scale(block: ArrayLike) -> NDArray[np.float64]:
    """Per-channel robust amplitude scale: 1.4826 * median(|x - median(x)|).

    Equals the standard deviation for Gaussian samples, and is hardly moved by
    impulses on a few percent of the samples. For complex input, the median
    modulus divided by sqrt(ln 4) (the RMS of circular Gaussian samples).

    Returns
    -------
    ndarray, shape (n_channels,)
        Same unit as the samples; 0 for a constant channel.
    """
    x = check_block(block, allow_complex=True)
    if np.iscomplexobj(x):
        return np.median(np.abs(x), axis=0) / np.sqrt(np.log(4.0))
    med = np.median(x, axis=0)
    return _MAD_TO_STD * np.median(np.abs(x - med), axis=0)


def limit(
    block: ArrayLike,
    mode: LimiterMode = "hard",
    *,
    knee: float = 1.0,
    scale: ArrayLike | None = None,
) -> NDArray:
    """Hard or soft limiter for real IF-band blocks; unit modulus for complex baseband.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples with no DC (call :func:`dsp.remove_dc` or band-pass
        first), or complex baseband.
    mode : {"hard", "soft"}
        ``"hard"``: ``sign(x)`` (complex: ``z / |z|``). ``"soft"``:
        ``tanh(x / (knee * scale))`` (complex: ``z / |z| * tanh(|z| / (knee *
        scale))``): linear for small samples, full scale 1 for large ones.
    knee : float > 0
        Soft mode: where the limiter starts to bend, in units of ``scale``.
    scale : array_like, shape (n_channels,) or scalar, optional
        Soft mode: amplitude scale per channel, same unit as the samples.
        Default :func:`robust_scale` of the block (so impulses do not set it).

    Returns
    -------
    ndarray, same shape and kind as ``block``
        Values in [-1, 1] (real) or modulus <= 1 (complex); exact zeros stay 0.
    """
    x = check_block(block, allow_complex=True)
    if mode not in ("hard", "soft"):
        raise InputError(f"mode must be 'hard' or 'soft'; got {mode!r}")
    cplx = np.iscomplexobj(x)
    mag = np.abs(x)
    if mode == "hard":
        if cplx:
            out = np.zeros_like(x)
            nz = mag > 0.0
            out[nz] = x[nz] / mag[nz]
            return out
        return np.sign(x)
    k = check_positive(knee, "knee", "units of the amplitude scale")
    if scale is None:
        s = robust_scale(x)
    else:
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (x.shape[1],)).copy()
        if not np.all(np.isfinite(s)) or np.any(s < 0):
            raise InputError(f"scale must be finite amplitudes >= 0 per channel; got {s.tolist()}")
    s = np.where(s > 0.0, s, 1.0)  # constant channel: any scale gives 0 out
    if cplx:
        out = np.zeros_like(x)
        nz = mag > 0.0
        g = np.tanh(mag / (k * s)) / np.where(nz, mag, 1.0)
        out[nz] = (x * g)[nz]
        return out
    return np.tanh(x / (k * s))
