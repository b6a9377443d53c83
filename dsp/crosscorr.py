"""Generalised cross-correlation delays on all channel pairs.

Sign convention (used throughout ``dsp``)
-----------------------------------------
``tau_k`` is the arrival time at channel k minus a reference time, and the
pair delay of channels (i, j) is ``tau_ij = tau_i - tau_j``: positive when
channel i receives *later* than channel j. With ``x_i(t) = s(t - tau_i)`` the
cross-correlation ``R_ij(l) = sum_n x_i[n] x_j[n - l]`` peaks at
``l = tau_ij * fs``, and the cross-spectrum ``X_i conj(X_j)`` has phase
``-omega tau_ij``.

Pairs are ordered as ``numpy.triu_indices(M, 1)``: for four channels
(0,1), (0,2), (0,3), (1,2), (1,3), (2,3).

Sub-sample refinement
---------------------
Three-point parabolic interpolation of the correlation peak is biased towards
the nearest integer lag (by up to a tenth of a sample for a broadband PHAT
peak). The default ``refine="sinc"`` instead maximises the band-limited
interpolation of the GCC itself, ``f(tau) = sum_k c_k Re(Psi_k exp(j omega_k
tau))`` over the rfft bins, by safeguarded Newton steps from the integer peak:
for a delayed copy its maximum is the delay exactly, whatever the fraction.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sfft
from scipy import signal
from scipy.ndimage import uniform_filter1d

from ..errors import InputError
from . import _kernels as K
from .._validate import check_block, check_fs, check_positions, check_signal, check_speed

__all__ = [
    "Weighting",
    "WEIGHTINGS",
    "Refine",
    "channel_pairs",
    "pair_max_lags_s",
    "PairDelays",
    "pair_delays",
    "GccPlan",
    "gcc_plan",
    "gcc",
    "gcc_delay",
    "CrossSpectra",
    "cross_spectra",
]

Weighting = Literal["none", "phat", "scot", "roth", "ht"]
#: GCC weightings: none (plain cross-correlation, "cc" is an alias), PHAT (phase
#: transform), SCOT (smoothed coherence transform), Roth (1 / reference auto
#: spectrum), HT (Hannan-Thomson / maximum likelihood).
WEIGHTINGS: tuple[str, ...] = get_args(Weighting)
Refine = Literal["sinc", "parabolic", "none"]

#: Newton iterations of the sinc refinement (converges in 3-5).
_REFINE_ITERS = 20
#: Step (samples) below which the fast refinement stops: the lag is then within about
#: its square (1e-6 sample) of the maximum (quadratic convergence) -- far below the delay
#: noise at any SNR (0.003 sample at 20 dB) and the 2e-3 bias tolerance of the tests; the
#: estimates move by ~1e-11 deg against 1e-5, one Newton evaluation per pair less.
_REFINE_TOL = 1e-3
#: Whitening regulariser, relative to the mean spectral level (PHAT, SCOT, Roth, HT).
_WHITEN_REG = 1e-2
#: Largest squared coherence used by the HT weighting (avoids 1 / 0).
_HT_MAX_COH2 = 0.999


def channel_pairs(n_channels: int) -> NDArray[np.intp]:
    """The channel pairs (i, j), i < j, in ``numpy.triu_indices`` order, shape (P, 2).

    >>> channel_pairs(4).tolist()
    [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    """
    if int(n_channels) != n_channels or n_channels < 2:
        raise InputError(f"n_channels must be an integer >= 2; got {n_channels!r}")
    i, j = np.triu_indices(int(n_channels), 1)
    return np.stack([i, j], axis=1).astype(np.intp)


def pair_max_lags_s(
    positions_m: ArrayLike, speed_m_s: float, *, margin_s: float = 0.0
) -> NDArray[np.float64]:
    """Largest physical delay of each pair, ``|s_i - s_j| / c + margin_s``, in seconds.

    Parameters
    ----------
    positions_m : array_like, shape (M, 3)
        Sensor positions in metres, in channel order.
    speed_m_s : float > 0
        Propagation speed in m/s.
    margin_s : float >= 0
        Added to every bound (position and speed uncertainty, near field).

    Returns
    -------
    ndarray, shape (P,)
        One bound per pair, in :func:`channel_pairs` order.
    """
    p = check_positions(positions_m)
    c = check_speed(speed_m_s)
    m = float(margin_s)
    if not np.isfinite(m) or m < 0:
        raise InputError(f"margin_s must be a finite time >= 0 in seconds; got {margin_s!r}")
    pr = channel_pairs(p.shape[0])
    return np.linalg.norm(p[pr[:, 0]] - p[pr[:, 1]], axis=1) / c + m


@dataclass(frozen=True)
class PairDelays:
    """Delays of every channel pair of one block.

    Attributes
    ----------
    delays_s : ndarray, shape (P,)
        ``tau_i - tau_j`` in seconds for each pair (i, j) of ``pairs``.
    peak : ndarray, shape (P,)
        Normalised GCC value at the delay, <= 1 (1: the weighted spectra agree
        perfectly; for PHAT it is the mean phase coherence over the band).
    at_bound : ndarray of bool, shape (P,)
        The maximum lay on the geometric lag bound (the estimate is clipped
        there: suspect).
    pairs : ndarray of int, shape (P, 2)
        The (i, j) channel indices.
    weighting : str
        The GCC weighting used.
    """

    delays_s: NDArray[np.float64]
    peak: NDArray[np.float64]
    at_bound: NDArray[np.bool_]
    pairs: NDArray[np.intp]
    weighting: str


def _check_weighting(weighting: str) -> str:
    w = "none" if weighting == "cc" else weighting
    if w not in WEIGHTINGS:
        raise InputError(
            f"weighting must be one of {', '.join(WEIGHTINGS)} (or 'cc' for none); got {weighting!r}"
        )
    return w


def _band_mask(freqs_hz, band_hz, fs):
    if band_hz is None:
        return np.ones(freqs_hz.shape, dtype=bool)
    try:
        lo, hi = (float(v) for v in band_hz)
    except (TypeError, ValueError):
        raise InputError(f"band_hz must be (low_hz, high_hz); got {band_hz!r}") from None
    if not (0.0 <= lo < hi <= fs / 2.0):
        raise InputError(
            f"band_hz must satisfy 0 <= low < high <= fs/2 = {fs / 2:g} Hz; got {band_hz!r}"
        )
    return (freqs_hz >= lo) & (freqs_hz <= hi)


@functools.lru_cache(maxsize=64)
def _band_mask_cached(nk, nfft, fs, band_hz):
    """The read-only band mask of an rfft's nk bins and its :func:`_mask_run`."""
    m = _band_mask(np.arange(nk) * fs / nfft, band_hz, fs)
    m.flags.writeable = False
    return m, _mask_run(m)


def _weighted_cross_spectra(X, pairs, weighting, smooth_bins):
    """Psi_p = W_p X_i conj(X_j) for each pair p = (i, j); X has shape (K, M)."""
    i, j = pairs[:, 0], pairs[:, 1]
    G = X[:, i] * np.conj(X[:, j])  # (K, P)
    if weighting == "none":
        return G.T
    # Regularise the whitening relative to the mean level: bins far below it (the
    # empty bins of a band-limited block, filled only by the leakage of the
    # block's edges, which correlates at lag 0) must not get full weight.
    tiny = np.finfo(np.float64).tiny
    if weighting == "phat":
        mag = np.abs(G)
        eps = _WHITEN_REG * np.maximum(mag.mean(axis=0), tiny)
        return (G / (mag + eps)).T
    auto = np.abs(X) ** 2
    eps = _WHITEN_REG * np.maximum(auto.mean(axis=0), tiny)
    if smooth_bins > 1:
        auto = uniform_filter1d(auto, smooth_bins, axis=0, mode="nearest")
    if weighting == "scot":
        return (G / np.sqrt((auto[:, i] + eps[i]) * (auto[:, j] + eps[j]))).T
    if weighting == "roth":
        return (G / (auto[:, j] + eps[j])).T
    # ht: Hannan-Thomson / ML, W = gamma^2 / ((1 - gamma^2) |G|)
    Gs = G
    if smooth_bins > 1:
        Gs = uniform_filter1d(G.real, smooth_bins, axis=0, mode="nearest") + 1j * uniform_filter1d(
            G.imag, smooth_bins, axis=0, mode="nearest"
        )
    coh2 = np.abs(Gs) ** 2 / ((auto[:, i] + eps[i]) * (auto[:, j] + eps[j]))
    coh2 = np.clip(coh2, 0.0, _HT_MAX_COH2)
    # the weighting's |G| is the cross-spectrum's level (smoothed), not this block's
    # bin-to-bin magnitude: dividing by that would whiten like PHAT (1.5x the bound)
    mag = np.abs(Gs)
    return (G * coh2 / ((1.0 - coh2) * (mag + _WHITEN_REG * np.maximum(mag.mean(axis=0), tiny)))).T


def _lag_bounds(max_lag_s, n_pairs, fs, n):
    if max_lag_s is None:
        return np.full(n_pairs, float(n - 1))
    b = np.asarray(max_lag_s, dtype=np.float64)
    if b.ndim == 0:
        b = np.full(n_pairs, float(b))
    if b.shape != (n_pairs,):
        raise InputError(
            f"max_lag_s must be a scalar or one bound per pair ({n_pairs}); got shape {b.shape} "
            "(pair_max_lags_s() gives the geometric bounds)"
        )
    if not np.all(np.isfinite(b)) or np.any(b < 0):
        raise InputError(f"max_lag_s must be finite times >= 0 in seconds; got {b.tolist()}")
    return np.minimum(b * fs, float(n - 1))


def _delays_from_spectra(psi, nfft, lag_bounds, refine):
    """Integer peak search within the bounds, then sub-sample refinement (samples)."""
    n_pairs = psi.shape[0]
    r = sfft.irfft(psi, nfft, axis=1)
    coef = np.full(psi.shape[1], 2.0)
    coef[0] = 1.0
    if nfft % 2 == 0:
        coef[-1] = 0.0  # psi's Nyquist bin is zeroed by the caller
    norm = np.sum(coef * np.abs(psi), axis=1)
    norm = np.where(norm > 0, norm, 1.0)
    tau0 = np.empty(n_pairs)
    for p in range(n_pairs):
        L = int(np.floor(lag_bounds[p])) + 1
        L = min(L, nfft // 2 - 1)
        lags = np.arange(-L, L + 1)
        vals = r[p, lags % nfft]
        tau0[p] = lags[int(np.argmax(vals))]
    lo = -lag_bounds
    hi = lag_bounds.copy()
    if refine == "none":
        tau = np.clip(tau0, lo, hi)
        val = r[np.arange(n_pairs), np.round(tau).astype(np.int64) % nfft] * nfft
    elif refine == "parabolic":
        t0 = tau0.astype(np.int64)
        ym = r[np.arange(n_pairs), (t0 - 1) % nfft]
        y0 = r[np.arange(n_pairs), t0 % nfft]
        yp = r[np.arange(n_pairs), (t0 + 1) % nfft]
        den = ym - 2.0 * y0 + yp
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(den < 0, 0.5 * (ym - yp) / den, 0.0)
        tau = np.clip(tau0 + np.clip(d, -0.5, 0.5), lo, hi)
        val = (y0 - 0.25 * (ym - yp) * d) * nfft
    elif refine == "sinc":
        keep = np.flatnonzero(np.any(psi != 0, axis=0) & (coef > 0))
        omega = 2.0 * np.pi * keep / nfft
        ps = psi[:, keep]
        tau = np.empty(n_pairs)
        val = np.empty(n_pairs)
        K.gcc_refine(
            np.ascontiguousarray(ps.real), np.ascontiguousarray(ps.imag), omega, coef[keep],
            tau0, lo, hi, _REFINE_ITERS, tau, val,
        )
    else:
        raise InputError(f"refine must be 'sinc', 'parabolic' or 'none'; got {refine!r}")
    at_bound = np.abs(tau) >= lag_bounds - 1e-9
    return tau, val / norm, at_bound


@functools.lru_cache(maxsize=8)
def _pairs(m):
    p = channel_pairs(m)
    p.flags.writeable = False
    return p


@functools.lru_cache(maxsize=16)
def _taper_cached(taper, n):
    t = _taper(taper, n)
    t.flags.writeable = False
    return t


def _whitened_sinc(X, pairs, mask, nfft, bounds, half_search=False, weighting="phat", smooth=1, joint=False,
                   run=False):
    """PHAT or SCOT weighting and sinc refinement in two kernels: :func:`_weighted_cross_spectra`
    and :func:`_delays_from_spectra` for ``weighting="phat"`` or ``"scot"`` (``smooth``: the
    SCOT smoothing width in bins), ``refine="sinc"`` (same arithmetic up to round-off),
    without their temporaries over all bins and pairs.

    ``half_search`` (even nfft): the integer peak is searched on the inverse transform
    of every other bin (nfft / 2 points: r[l] + r[l + nfft / 2], the correlation plus
    its value half a transform away, at the far end of the lags: noise level for a
    whitened GCC), half the inverse transform's work. The sinc refinement still uses
    every bin, so the delay is the same maximum unless the integer peak changes.

    ``run``: :func:`_mask_run` of ``mask`` when the caller has it (False: found here)."""
    if run is False:
        run = _mask_run(mask)
    nk = X.shape[0]
    npair = pairs.shape[0]
    if run is None:  # not one run of bins: general path
        psi = _weighted_cross_spectra(X, pairs, weighting, smooth)
        psi = np.where(mask[None, :], psi, 0.0)
        if nfft % 2 == 0:
            psi[:, -1] = 0.0
        return _delays_from_spectra(psi, nfft, bounds, "sinc")
    k_lo, k_hi = run
    step = 2 if half_search and nfft % 2 == 0 else 1
    psi = np.empty((npair, (nk + step - 1) // step), dtype=np.complex128)
    ps_re = np.empty((npair, k_hi - k_lo + 1))
    ps_im = np.empty((npair, k_hi - k_lo + 1))
    norm = np.empty(npair)
    K.whitened_spectra(np.ascontiguousarray(X), pairs[:, 0], pairs[:, 1], k_lo, k_hi, nfft % 2 == 0,
                       _WHITEN_REG, psi, ps_re, ps_im, norm, step, smooth if weighting == "scot" else 0)
    r = sfft.irfft(psi, nfft // step, axis=1, overwrite_x=True)
    tau0 = np.empty(npair)
    start = np.empty(npair)
    K.lag_peaks(r, bounds, tau0, start)
    if joint and npair == 6:
        K.joint_peaks(r, bounds, tau0, start)
    omega, coef = _refine_bins(nfft, nk, k_lo, k_hi)
    tau = np.empty(npair)
    val = np.empty(npair)
    K.gcc_refine_fast(ps_re, ps_im, omega, coef, tau0, start, -bounds, bounds.copy(), _REFINE_ITERS,
                      _REFINE_TOL, tau, val)
    at_bound = np.abs(tau) >= bounds - 1e-9
    return tau, val / norm, at_bound


def _mask_run(mask):
    """(first, last) bin of a band mask that is one run of bins, else None."""
    idx = np.flatnonzero(mask)
    return None if idx.size == 0 or idx[-1] - idx[0] + 1 != idx.size else (int(idx[0]), int(idx[-1]))


@functools.lru_cache(maxsize=32)
def _refine_bins(nfft, nk, k_lo, k_hi):
    k = np.arange(k_lo, k_hi + 1)
    omega = 2.0 * np.pi * k / nfft
    coef = np.where(k == 0, 1.0, 2.0)
    if nfft % 2 == 0:
        coef[k == nk - 1] = 0.0
    omega.flags.writeable = False
    coef.flags.writeable = False
    return omega, coef


def _taper(taper, n):
    try:
        a = float(taper)
    except (TypeError, ValueError):
        raise InputError(f"taper must be a fraction in [0, 1]; got {taper!r}") from None
    if not 0.0 <= a <= 1.0:
        raise InputError(f"taper must be a fraction of the block in [0, 1]; got {taper!r}")
    return signal.windows.tukey(n, a) if a > 0 else np.ones(n)


def _smooth_bins(smooth_bins, nfft, n):
    if smooth_bins is None:
        return 2 * int(np.ceil(4.0 * nfft / n)) + 1  # about 8 independent cells of the block
    if int(smooth_bins) != smooth_bins or smooth_bins < 1:
        raise InputError(f"smooth_bins must be a positive integer; got {smooth_bins!r}")
    return int(smooth_bins)


def pair_delays(
    block: ArrayLike,
    fs_hz: float,
    *,
    max_lag_s: float | ArrayLike | None = None,
    weighting: Weighting = "scot",
    band_hz: tuple[float, float] | None = None,
    refine: Refine = "sinc",
    smooth_bins: int | None = None,
    taper: float = 0.1,
) -> PairDelays:
    """GCC delays ``tau_i - tau_j`` of every channel pair of a block.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real, finite samples (gated, filtered) with n_channels >= 2.
    fs_hz : float > 0
        Sampling rate in Hz.
    max_lag_s : float or array_like of shape (P,), optional
        Largest admissible ``|tau_ij|`` in seconds per pair, normally
        :func:`pair_max_lags_s` (geometry bound ``|s_i - s_j| / c`` plus a
        margin). Default: no bound beyond the block length.
    weighting : {"scot", "phat", "roth", "ht", "none"}
        GCC weighting of the cross-spectrum ("cc" is accepted for "none").
        SCOT (default) divides by the geometric mean of the two auto-spectra
        smoothed over ``smooth_bins``: it whitens the spectrum's envelope but
        keeps the block's own bin-to-bin power, so strong bins count more --
        within 2 % of the delay CRLB for a broadband source in white noise.
        PHAT divides every bin by its own magnitude (phase only); on a single
        block of a random source that gives weak bins as much weight as strong
        ones, a constant loss of efficiency (``python -m benchmarks`` measures
        both against the bound). HT weights by the smoothed coherence; Roth divides by
        the auto-spectrum of channel j.
    band_hz : (low_hz, high_hz), optional
        Use only the bins of this band (recommended with the whitening
        weightings: bins without signal otherwise count about as much as
        bins with it).
    refine : {"sinc", "parabolic", "none"}
        Sub-sample refinement: maximum of the band-limited interpolated GCC
        (unbiased, default), three-point parabola (biased, for comparison), or
        the integer lag.
    smooth_bins : int, optional
        Width in rfft bins of the spectral smoothing for SCOT, Roth and HT
        (default about 8 frequency cells of the block).
    taper : float in [0, 1]
        Fraction of the block in the cosine tapers of a Tukey window applied
        to every channel (0: rectangular). The taper keeps the leakage of the
        block's edges -- which correlates at lag 0 and biases towards it --
        out of the bins that whitening weightings would otherwise raise to
        full weight.

    Returns
    -------
    PairDelays
        ``delays_s`` in seconds, positive when channel i receives later.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> s = rng.standard_normal(1000)
    >>> block = np.stack([s[3:803], s[0:800]], axis=1)  # channel 1 is 3 samples late
    >>> round(float(pair_delays(block, 1000.0).delays_s[0]), 6)
    -0.003
    """
    x = check_block(block, min_channels=2, min_samples=4)
    fs = check_fs(fs_hz)
    w = _check_weighting(weighting)
    n, m = x.shape
    pairs = _pairs(m)
    bounds = _lag_bounds(max_lag_s, len(pairs), fs, n)
    nfft, X = _block_spectrum(x, taper)
    return _pair_delays_spectrum(X, nfft, n, fs, pairs, bounds, w, band_hz, refine, smooth_bins)


def _block_spectrum(x, taper=0.1, nfft=None):
    """(nfft, rfft of the tapered channels zero-padded to nfft): what :func:`pair_delays`
    transforms (nfft >= 2n - 1 by default); x (n, M) float64, checked by the caller.

    A shorter ``nfft >= n + L + 2`` keeps the lags ``|l| <= L`` wrap-free (the search
    reads the bounded lags and their neighbours) at about half the work, but its coarser
    frequency grid loses accuracy with a whitening weighting."""
    n = x.shape[0]
    if nfft is None:
        nfft = _gcc_nfft(n)
    return nfft, sfft.rfft(x * _taper_cached(taper, n)[:, None], nfft, axis=0)


@functools.lru_cache(maxsize=32)
def _gcc_nfft(n):
    return sfft.next_fast_len(2 * n - 1, real=True)


def _pair_delays_spectrum(X, nfft, n, fs, pairs, bounds, w, band_hz, refine="sinc", smooth_bins=None,
                          half_search=False, joint=False):
    """:func:`pair_delays` from the block's spectrum :func:`_block_spectrum` (arguments
    checked by the caller: ``pairs`` from :func:`_pairs`, ``bounds`` in samples, ``w``
    a checked weighting). One transform serves a caller that also needs the spectrum.
    ``half_search``: see :func:`_whitened_sinc` (PHAT or SCOT with sinc only)."""
    if w in ("phat", "scot") and refine == "sinc":
        mask, run = _band_mask_cached(X.shape[0], nfft, fs, None if band_hz is None else tuple(band_hz))
        tau, peak, at_bound = _whitened_sinc(X, pairs, mask, nfft, bounds, half_search, w,
                                             _smooth_bins(smooth_bins, nfft, n), joint, run)
        return PairDelays(tau / fs, peak, at_bound, pairs.copy(), w)
    freqs = np.arange(X.shape[0]) * fs / nfft
    mask = _band_mask(freqs, band_hz, fs)
    psi = _weighted_cross_spectra(X, pairs, w, _smooth_bins(smooth_bins, nfft, n))
    psi = np.where(mask[None, :], psi, 0.0)
    if nfft % 2 == 0:
        psi[:, -1] = 0.0
    tau, peak, at_bound = _delays_from_spectra(psi, nfft, bounds, refine)
    return PairDelays(tau / fs, peak, at_bound, pairs, w)


@dataclass(frozen=True, eq=False)
class GccPlan:
    """:func:`pair_delays` split in steps, for many blocks of one length and sensor set.

    Made by :func:`gcc_plan`, which checks every argument once; the methods then
    check only shapes, so that a caller that needs the block's spectrum for
    something else too (an automatic band) transforms once, and per-block
    overhead stays small. ``plan.pair_delays(plan.spectrum(x), band_hz)`` equals
    ``pair_delays(x, fs_hz, max_lag_s=..., weighting=..., band_hz=band_hz,
    taper=...)`` to round-off (with ``half_search`` the integer peak is searched
    on half the inverse transform: the same delay unless the peak is within
    noise of a lag half a transform away).

    Attributes
    ----------
    n_samples : int
        Block length, samples.
    n_channels : int
        Channels of the blocks given to :meth:`spectrum` (the sensors used).
    fs_hz : float
        Sampling rate, Hz.
    pairs : ndarray of int, shape (P, 2)
        :func:`channel_pairs` of ``n_channels``.
    lag_bounds : ndarray, shape (P,)
        Largest admissible ``|tau_ij|`` of each pair, samples.
    nfft : int
        Transform length (>= 2 n_samples - 1: the correlation does not wrap).
    weighting : str
        The checked GCC weighting.
    taper : ndarray, shape (n_samples,)
        The Tukey window applied before the transform.
    half_search : bool
        PHAT and SCOT: integer peak searched on nfft / 2 points.
    joint : bool
        Four channels, PHAT and SCOT on one run of bins: the six pairs' integer
        peaks are chosen jointly, at the whole-sample channel delays whose pair lags
        give the largest sum of the pairs' correlations; a pair whose own largest
        peak is more than a sample from its lag there (a reflection's peak, in a
        reverberant room) takes its largest value within a sample of it. Peaks
        that already agree are left as they are. No geometry or speed is assumed
        beyond the lag bounds. ``peak`` is then each pair's value at its chosen
        delay, at most its own largest one.
    """

    n_samples: int
    n_channels: int
    fs_hz: float
    pairs: NDArray[np.intp]
    lag_bounds: NDArray[np.float64]
    nfft: int
    weighting: str
    taper: NDArray[np.float64]
    half_search: bool
    joint: bool = False

    def demean_taper(self, block: NDArray[np.float64], columns: NDArray[np.intp]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The columns ``columns`` of ``block`` without their means, and the same times the taper.

        Parameters
        ----------
        block : ndarray, shape (n_samples, n_inputs)
            Real, finite samples (any number of input columns).
        columns : ndarray of int, shape (n_channels,)
            The input columns that are this plan's channels, in order.

        Returns
        -------
        mean_free, tapered : ndarray, shape (n_samples, n_channels)
            ``tapered`` is what :meth:`spectrum` transforms.
        """
        x = np.ascontiguousarray(block, dtype=np.float64)
        cols = np.ascontiguousarray(columns, dtype=np.intp)
        if x.ndim != 2 or x.shape[0] != self.n_samples:
            raise InputError(f"block has shape {x.shape}; this plan is for ({self.n_samples}, n_inputs) blocks "
                             "(make a plan per block length with gcc_plan())")
        cl = cols.tolist()  # a few indices: Python's min and max cost less than numpy's
        if cols.shape != (self.n_channels,) or (cl and not 0 <= min(cl) <= max(cl) < x.shape[1]):
            raise InputError(f"columns must be {self.n_channels} column indices of the block's {x.shape[1]} "
                             f"inputs; got {cols.tolist()}")
        y = np.empty((self.n_samples, self.n_channels))
        yt = np.empty((self.n_samples, self.n_channels))
        K.demean_taper(x, cols, self.taper, y, yt)
        return y, yt

    def spectrum(self, block: NDArray[np.float64]) -> NDArray[np.complex128]:
        """The rfft (nfft points, shape (nfft // 2 + 1, n_channels)) of the tapered block.

        ``block`` (n_samples, n_channels) real samples, not yet tapered.
        """
        x = np.asarray(block, dtype=np.float64)
        if x.shape != (self.n_samples, self.n_channels):
            raise InputError(f"block has shape {x.shape}; this plan is for ({self.n_samples}, "
                             f"{self.n_channels}) blocks")
        return sfft.rfft(x * self.taper[:, None], self.nfft, axis=0)

    def pair_delays(self, spectrum: NDArray[np.complex128], band_hz: tuple[float, float] | None = None
                    ) -> PairDelays:
        """GCC delays of every pair from the block's spectrum (:meth:`spectrum`).

        Parameters
        ----------
        spectrum : ndarray, complex, shape (nfft // 2 + 1, n_channels)
            rfft of the tapered block, zero-padded to ``nfft``.
        band_hz : (low_hz, high_hz), optional
            Only the bins of this band count (0 <= low < high <= fs / 2).

        Returns
        -------
        PairDelays
            As :func:`pair_delays` gives.
        """
        X = spectrum
        if not isinstance(X, np.ndarray) or X.shape != (self.nfft // 2 + 1, self.n_channels):
            raise InputError(f"spectrum has shape {getattr(X, 'shape', None)}; this plan needs "
                             f"({self.nfft // 2 + 1}, {self.n_channels}) (plan.spectrum() of a block)")
        return _pair_delays_spectrum(X, self.nfft, self.n_samples, self.fs_hz, self.pairs, self.lag_bounds,
                                     self.weighting, band_hz, half_search=self.half_search,
                                     joint=self.joint)

    def cross_spectra(self, tapered: NDArray[np.float64], band_hz: tuple[float, float] | None = None
                      ) -> CrossSpectra:
        """The band's per-bin spectra and cross-spectral matrices of a block already tapered.

        The transform has the block's own length (``n_samples`` points, not ``nfft``): its
        bins are the block's independent frequencies, what a model fit of the
        cross-spectra (``solver.refine_direction``) counts.

        Parameters
        ----------
        tapered : ndarray, shape (n_samples, n_channels)
            The block times this plan's taper (:meth:`demean_taper`'s second output).
        band_hz : (low_hz, high_hz), optional
            Only the bins of this band (default all but 0 Hz and Nyquist).

        Returns
        -------
        CrossSpectra
        """
        x = np.asarray(tapered, dtype=np.float64)
        if x.shape != (self.n_samples, self.n_channels):
            raise InputError(f"block has shape {x.shape}; this plan is for ({self.n_samples}, "
                             f"{self.n_channels}) blocks (demean_taper() gives the tapered block)")
        return _cross_spectra(x, self.fs_hz, band_hz, _independence(self.taper))


def _plan_arguments(n_samples, n_channels, fs_hz, max_lag_s, weighting):
    """A plan's checked arguments: (n, fs, weighting, pairs, read-only lag bounds in samples)."""
    if int(n_samples) != n_samples or n_samples < 4:
        raise InputError(f"n_samples must be an integer >= 4 (samples per block); got {n_samples!r}")
    if int(n_channels) != n_channels or n_channels < 2:
        raise InputError(f"n_channels must be an integer >= 2; got {n_channels!r}")
    n = int(n_samples)
    fs = check_fs(fs_hz)
    w = _check_weighting(weighting)
    pairs = _pairs(int(n_channels))
    bounds = _lag_bounds(max_lag_s, len(pairs), fs, n)
    bounds.flags.writeable = False
    return n, fs, w, pairs, bounds


def gcc_plan(
    n_samples: int,
    n_channels: int,
    fs_hz: float,
    *,
    max_lag_s: float | ArrayLike | None = None,
    weighting: Weighting = "scot",
    taper: float = 0.1,
    half_search: bool = True,
    joint: bool = False,
) -> GccPlan:
    """A checked :class:`GccPlan` for blocks of ``n_samples`` x ``n_channels`` at ``fs_hz``.

    Parameters
    ----------
    n_samples : int >= 4
        Block length, samples.
    n_channels : int >= 2
        Channels (sensors) whose pairs are correlated.
    fs_hz : float > 0
        Sampling rate, Hz.
    max_lag_s, weighting, taper
        As for :func:`pair_delays` (``max_lag_s`` normally :func:`pair_max_lags_s`).
    half_search : bool
        Search the integer peak of PHAT and SCOT on half the inverse transform
        (half its work; the sinc refinement still uses every bin).
    joint : bool
        Four channels: choose the pairs' peaks jointly (see :class:`GccPlan`).

    Returns
    -------
    GccPlan
    """
    n, fs, w, pairs, bounds = _plan_arguments(n_samples, n_channels, fs_hz, max_lag_s, weighting)
    return GccPlan(n, int(n_channels), fs, pairs, bounds, _gcc_nfft(n), w, _taper_cached(taper, n),
                   bool(half_search), bool(joint))


def gcc_delay(
    x: ArrayLike,
    y: ArrayLike,
    fs_hz: float,
    *,
    max_lag_s: float | None = None,
    weighting: Weighting = "scot",
    band_hz: tuple[float, float] | None = None,
    refine: Refine = "sinc",
    taper: float = 0.1,
) -> tuple[float, float]:
    """Delay of ``x`` relative to ``y`` (positive when x arrives later), seconds, and its peak.

    One-pair form of :func:`pair_delays` for two 1-D signals of equal length.
    """
    a = check_signal(x, "x", 4)
    b = check_signal(y, "y", 4)
    if a.shape != b.shape:
        raise InputError(f"x and y must have the same length; got {a.shape[0]} and {b.shape[0]}")
    r = pair_delays(
        np.stack([a, b], axis=1), fs_hz, max_lag_s=max_lag_s, weighting=weighting,
        band_hz=band_hz, refine=refine, taper=taper,
    )
    return float(r.delays_s[0]), float(r.peak[0])


def gcc(
    x: ArrayLike,
    y: ArrayLike,
    fs_hz: float,
    *,
    weighting: Weighting = "scot",
    band_hz: tuple[float, float] | None = None,
    max_lag_s: float | None = None,
    upsample: int = 1,
    taper: float = 0.1,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The weighted cross-correlation of ``x`` against ``y`` on a lag grid (for inspection).

    Parameters
    ----------
    x, y : array_like, shape (n,)
        Real signals of equal length.
    fs_hz : float > 0
        Sampling rate in Hz.
    weighting, band_hz, taper
        As for :func:`pair_delays`.
    max_lag_s : float, optional
        Half-width of the lag grid in seconds (default the whole block).
    upsample : int >= 1
        Grid points per sample (band-limited interpolation by zero padding).

    Returns
    -------
    lags_s : ndarray
        Lags in seconds; the peak is at ``tau_x - tau_y``.
    values : ndarray
        Normalised GCC (1 at a perfect match).
    """
    a = check_signal(x, "x", 4)
    b = check_signal(y, "y", 4)
    if a.shape != b.shape:
        raise InputError(f"x and y must have the same length; got {a.shape[0]} and {b.shape[0]}")
    fs = check_fs(fs_hz)
    if int(upsample) != upsample or upsample < 1:
        raise InputError(f"upsample must be a positive integer; got {upsample!r}")
    n = a.shape[0]
    nfft = sfft.next_fast_len(2 * n - 1, real=True)
    X = sfft.rfft(np.stack([a, b], axis=1) * _taper(taper, n)[:, None], nfft, axis=0)
    freqs = np.arange(X.shape[0]) * fs / nfft
    psi = _weighted_cross_spectra(
        X, channel_pairs(2), _check_weighting(weighting), _smooth_bins(None, nfft, n)
    )[0]
    psi = np.where(_band_mask(freqs, band_hz, fs), psi, 0.0)
    if nfft % 2 == 0:
        psi[-1] = 0.0
    coef = np.full(psi.shape, 2.0)
    coef[0] = 1.0
    norm = np.sum(coef * np.abs(psi)) or 1.0
    up = int(upsample)
    r = sfft.irfft(psi, nfft * up) * (nfft * up) / norm
    L = (n - 1) if max_lag_s is None else min(int(np.ceil(float(max_lag_s) * fs)), n - 1)
    lags = np.arange(-L * up, L * up + 1)
    return lags / (fs * up), r[lags % (nfft * up)]


@dataclass(frozen=True, eq=False)
class CrossSpectra:
    """A block's spectra and cross-spectral matrices over the bins of a band.

    Attributes
    ----------
    freqs_hz : ndarray, shape (F,)
        The bins' frequencies, Hz (spacing fs / n_samples).
    spectra : ndarray, complex, shape (F, M)
        Each channel's rfft of the tapered block, at those bins.
    matrices : ndarray, complex, shape (F, M, M)
        ``X_f X_f^H`` per bin: the auto-spectra on the diagonal, the cross-spectrum
        ``X_i conj(X_j)`` of pair (i, j) (phase ``-omega tau_ij``, module docstring) at
        [i, j].
    independence : float
        The fraction of the bins that are independent: ``(sum w^2)^2 / (n sum w^4)`` of
        the taper w (1 untapered).
    """

    freqs_hz: NDArray[np.float64]
    spectra: NDArray[np.complex128]
    matrices: NDArray[np.complex128]
    independence: float


def _independence(taper: NDArray[np.float64]) -> float:
    w2 = taper * taper
    return float(np.sum(w2) ** 2 / (taper.shape[0] * np.sum(w2 * w2)))


def _cross_spectra(x, fs, band_hz, independence):
    n = x.shape[0]
    X = sfft.rfft(x, n, axis=0)
    freqs = np.arange(X.shape[0]) * fs / n
    keep = _band_mask(freqs, band_hz, fs) & (freqs > 0) & (2 * np.arange(freqs.shape[0]) != n)
    Xb = X[keep]
    return CrossSpectra(freqs[keep], Xb, Xb[:, :, None] * np.conj(Xb[:, None, :]), independence)


def cross_spectra(
    block: ArrayLike,
    fs_hz: float,
    *,
    band_hz: tuple[float, float] | None = None,
    taper: float = 0.1,
) -> CrossSpectra:
    """The spectra and cross-spectral matrices of a block's channels over the bins of a band.

    What a fit of the array's transfer to the measured cross-spectra needs
    (``solver.refine_direction``, docs/method.md section 12.4): the transform of the
    tapered block at its own length, so that the bins are its independent
    frequencies, without 0 Hz and Nyquist.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real, finite samples (mean removed), n_channels >= 2.
    fs_hz : float > 0
        Sampling rate, Hz.
    band_hz : (low_hz, high_hz), optional
        Only the bins of this band (0 <= low < high <= fs / 2).
    taper : float in [0, 1]
        Fraction of the block in the Tukey window's cosine tapers (as :func:`pair_delays`).

    Returns
    -------
    CrossSpectra
    """
    x = check_block(block, min_channels=2, min_samples=4)
    fs = check_fs(fs_hz)
    w = _taper_cached(taper, x.shape[0])
    return _cross_spectra(x * w[:, None], fs, band_hz, _independence(w))
