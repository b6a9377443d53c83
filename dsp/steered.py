"""The plane-wave steered response of a block's pair correlations: a check on GCC's lobe.

On a small array with a band reaching far above the spatial-aliasing frequency
``c / (2 d)`` (a reverberant room's automatic band often starts above the diffuse
field's coherence zero and runs to Nyquist), each pair's correlation has several
peaks within its lag bound, and a reverberant block can make the pairs' chosen
peaks belong to different lobes: delays that fit some direction far from the
source's. The steered response (SRP-PHAT) over the whole sphere, computed from the
same spectrum in a band that keeps the low frequencies, has one main lobe; where it
is much larger than at the GCC answer and far from it, the pair peaks are chosen
again at its maximum (docs/method.md section 8.12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from tetraloc.errors import InputError

from .crosscorr import channel_pairs

__all__ = ["LobeCheck", "steered_lobe_check", "LOBE_RATIO", "LOBE_MIN_SEPARATION_DEG", "LOBE_LOW_HZ"]

#: The GCC answer stands when the steered response there is at least this fraction of
#: the sphere's maximum (measured on room captures: wrong lobes 0.74-0.90, right ones >= 0.95).
LOBE_RATIO = 0.93
#: ... or when the maximum is within this angle of it, degrees.
LOBE_MIN_SEPARATION_DEG = 20.0
#: Lowest frequency of the steered response's band, Hz (its top is the analysis band's).
LOBE_LOW_HZ = 200.0
#: Top of the steered response's band as a fraction of the sampling rate (at most the analysis
#: band's top): which lobe is the main one shows at low frequencies, and below 0.3 fs the
#: correlations, twice oversampled, interpolate to about 1 % by Keys' cubic.
LOBE_HIGH_FRACTION = 0.3
#: Oversampling of the pair correlations (lags on a grid of 1/OVERSAMPLE samples): the sphere's
#: search, and the pair peaks chosen again in the analysis band.
_OVERSAMPLE_SEARCH = 2
_OVERSAMPLE = 4
#: Directions of the sphere's grid (a Fibonacci lattice, ~4.5 degrees apart).
_GRID = 2000
#: The local search around the grid's maximum: steps, degrees.
_LOCAL_STEPS_DEG = (2.0, 0.5)


@dataclass(frozen=True)
class LobeCheck:
    """Pair delays chosen again at the steered response's maximum (:func:`steered_lobe_check`).

    Attributes
    ----------
    delays_s : ndarray, shape (6,)
        Pair delays ``tau_i - tau_j``, seconds, in :func:`channel_pairs` order: each pair's
        correlation peak (analysis band, PHAT) nearest the maximum's lag.
    peak : ndarray, shape (6,)
        The pairs' normalised PHAT correlations there (the mean over the band of the residual
        phase's cosine; 1 for a noise-free plane wave).
    direction : ndarray, shape (3,)
        Unit vector towards the steered response's maximum, the sensors' frame.
    ratio : float
        Steered response at the GCC answer over the maximum.
    separation_deg : float
        Angle between the GCC answer and the maximum, degrees.
    """

    delays_s: NDArray[np.float64]
    peak: NDArray[np.float64]
    direction: NDArray[np.float64]
    ratio: float
    separation_deg: float


@lru_cache(maxsize=4)
def _sphere(n: int) -> NDArray[np.float64]:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    ph = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.stack([r * np.cos(ph), r * np.sin(ph), z], axis=1)


def _correlations(W: NDArray, mask: NDArray, period: int, lag_n: int, oversample: int) -> NDArray[np.float64]:
    """Normalised correlations of the unit cross-spectra ``W`` (P, bins; bin k at k / period
    cycles per sample) on ``mask``'s bins, at lags ``-lag_n .. lag_n`` samples in steps of
    1 / oversample: shape (P, 2 lag_n oversample + 1)."""
    n_up = period * oversample
    Y = np.zeros((W.shape[0], n_up // 2 + 1), complex)
    k = min(W.shape[1], Y.shape[1])
    Y[:, :k] = np.where(mask[None, :k], W[:, :k], 0.0)
    r = sfft.irfft(Y, n_up, axis=1, workers=1) * (n_up / (2.0 * max(int(mask[:k].sum()), 1)))
    k = lag_n * oversample
    return np.concatenate([r[:, n_up - k:], r[:, :k + 1]], axis=1)


def _unit_cross(X: NDArray, pairs: NDArray) -> NDArray[np.complex128]:
    """The pairs' cross-spectra of ``X`` (bins, channels) at unit modulus, shape (P, bins)."""
    W = (X[:, pairs[:, 0]] * np.conj(X[:, pairs[:, 1]])).T
    return W / np.maximum(np.abs(W), 1e-300)


def _interp(r: NDArray, lags_n: NDArray, lag_n: int, oversample: int = _OVERSAMPLE) -> NDArray[np.float64]:
    """``r`` (P, L) at lags ``lags_n`` (..., P) in samples, Keys' cubic between grid points; summed over P."""
    pos = np.clip((lags_n + lag_n) * oversample, 1.0, r.shape[1] - 2.000001)
    i0 = np.floor(pos).astype(np.intp)
    t = pos - i0
    p = np.arange(r.shape[0])
    ym, y0, y1, y2 = r[p, i0 - 1], r[p, i0], r[p, i0 + 1], r[p, i0 + 2]
    v = y0 + 0.5 * t * (y1 - ym + t * (2.0 * ym - 5.0 * y0 + 4.0 * y1 - y2 + t * (3.0 * (y0 - y1) + y2 - ym)))
    return v.sum(axis=-1)


def _local(u: NDArray, step_deg: float) -> NDArray[np.float64]:
    """``u`` and its neighbours on a 5 x 5 patch of tangent steps ``step_deg`` apart."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ u) * u
    e1 /= math.sqrt(e1 @ e1)
    e2 = np.array([u[1] * e1[2] - u[2] * e1[1], u[2] * e1[0] - u[0] * e1[2], u[0] * e1[1] - u[1] * e1[0]])
    s = math.radians(step_deg) * np.arange(-2.0, 3.0)
    g = (u[None, None, :] + s[:, None, None] * e1 + s[None, :, None] * e2).reshape(-1, 3)
    return g / np.sqrt((g * g).sum(axis=1))[:, None]


def steered_lobe_check(
    spectrum: NDArray[np.complex128],
    nfft: int,
    fs_hz: float,
    band_hz: tuple[float, float],
    positions_m: NDArray[np.float64],
    speed_m_s: float,
    pair_delays_s: NDArray[np.float64],
    *,
    low_hz: float = LOBE_LOW_HZ,
    ratio: float = LOBE_RATIO,
    min_separation_deg: float = LOBE_MIN_SEPARATION_DEG,
) -> LobeCheck | None:
    """Whether a block's GCC pair delays sit on the steered response's main lobe.

    Parameters
    ----------
    spectrum : ndarray, complex, shape (nfft // 2 + 1, 4)
        rfft of the (tapered, zero-padded) block of four sensors, as
        :meth:`GccPlan.spectrum` gives.
    nfft : int
        Its transform length.
    fs_hz : float > 0
        Sampling rate, Hz.
    band_hz : (low_hz, high_hz)
        The analysis band the delays were found in, Hz.
    positions_m : ndarray, shape (4, 3)
        The sensors' positions, metres.
    speed_m_s : float > 0
        Propagation speed, m/s (only the steering uses it: a speed a few per cent off moves
        the steered maximum by a few per cent of its angle, far less than a wrong lobe).
    pair_delays_s : ndarray, shape (6,)
        The GCC pair delays ``tau_i - tau_j``, seconds, :func:`channel_pairs` order.
    low_hz : float
        Bottom of the steered response's band, Hz (its top is ``band_hz[1]``).
    ratio, min_separation_deg : float
        The GCC answer stands when the steered response there is at least ``ratio`` of the
        sphere's maximum, or the maximum is within ``min_separation_deg`` of it.

    Returns
    -------
    LobeCheck or None
        None when the GCC answer stands (or the delays have no direction); else the pair
        delays chosen again at the maximum.
    """
    pos = np.asarray(positions_m, float)
    if pos.shape != (4, 3):
        raise InputError(f"positions_m has shape {pos.shape}; the lobe check takes four sensors, (4, 3)")
    X = spectrum
    if not isinstance(X, np.ndarray) or X.shape != (nfft // 2 + 1, 4):
        raise InputError(f"spectrum has shape {getattr(X, 'shape', None)}; expected ({nfft // 2 + 1}, 4)")
    d = np.asarray(pair_delays_s, float)
    if d.shape != (6,) or not np.isfinite(d).all():
        return None
    if not (speed_m_s > 0 and fs_hz > 0 and band_hz[1] > band_hz[0]):
        raise InputError("speed_m_s and fs_hz must be > 0 and band_hz a (low, high) pair with high > low")
    pairs = channel_pairs(4)
    D = pos[pairs[:, 1]] - pos[pairs[:, 0]]  # tau_ij(u) = D_ij . u / c
    steer = D * (fs_hz / speed_m_s)  # samples per unit direction
    lag_n = int(math.ceil(np.linalg.norm(steer, axis=1).max())) + 2
    # the search: every other bin of the zero-padded spectrum (their correlation, of period
    # nfft / 2, differs from the block's own only where a lag reaches the tapered block's far
    # edge, not at the few lags a small array needs), up to the band's top, twice oversampled
    top = min(band_hz[1], LOBE_HIGH_FRACTION * fs_hz)
    n_top = int(top * nfft / fs_hz) // 2 + 1
    f2 = np.arange(n_top) * (2.0 * fs_hz / nfft)
    W2 = _unit_cross(X[:2 * n_top:2], pairs)
    os_s = _OVERSAMPLE_SEARCH
    r = _correlations(W2, (f2 >= min(low_hz, band_hz[0])) & (f2 <= top) & (f2 > 0), nfft // 2, lag_n, os_s)
    # the GCC answer as a direction: least squares of the pair delays
    u0, *_ = np.linalg.lstsq(steer, d * fs_hz, rcond=None)
    nu = float(np.linalg.norm(u0))
    if not nu > 0:
        return None
    u0 = u0 / nu
    grid = _sphere(_GRID)
    p_grid = _interp(r, grid @ steer.T, lag_n, os_s)
    k = int(np.argmax(p_grid))
    best = grid[k]
    p_max = float(p_grid[k])
    p0 = float(_interp(r, (steer @ u0)[None, :], lag_n, os_s)[0])
    for step in _LOCAL_STEPS_DEG:
        loc = _local(best, step)
        pl = _interp(r, loc @ steer.T, lag_n, os_s)
        j = int(np.argmax(pl))
        if pl[j] > p_max:
            best, p_max = loc[j], float(pl[j])
    sep = math.degrees(math.acos(float(np.clip(best @ u0, -1.0, 1.0))))
    rat = p0 / p_max if p_max > 0 else 1.0
    if rat >= ratio or sep < min_separation_deg:
        return None
    # the analysis band's correlations: each pair's peak nearest the maximum's lag
    n_hi = min(X.shape[0], int(band_hz[1] * nfft / fs_hz) + 2)
    f = np.arange(n_hi) * (fs_hz / nfft)
    rb = _correlations(_unit_cross(X[:n_hi], pairs), (f >= band_hz[0]) & (f <= band_hz[1]) & (f > 0)
                       & (f < fs_hz / 2), nfft, lag_n, _OVERSAMPLE)
    lags = steer @ best
    os_ = _OVERSAMPLE
    tau = np.empty(6)
    peak = np.empty(6)
    half = os_  # one sample either side
    for p in range(6):
        c = int(round((lags[p] + lag_n) * os_))
        lo, hi = max(1, c - half), min(rb.shape[1] - 2, c + half)
        i = lo + int(np.argmax(rb[p, lo:hi + 1]))
        y0, y1, y2 = rb[p, i - 1], rb[p, i], rb[p, i + 1]
        den = y0 - 2.0 * y1 + y2
        dx = 0.5 * (y0 - y2) / den if den < 0 else 0.0
        dx = float(np.clip(dx, -0.5, 0.5))
        tau[p] = (i + dx) / os_ - lag_n
        peak[p] = y1 - 0.25 * (y0 - y2) * dx
    return LobeCheck(tau / fs_hz, np.clip(peak, 0.0, 1.0), best, rat, sep)
