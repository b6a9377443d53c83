"""Is there a source? The false-alarm rate of the GCC peak statistic, derived.

A block's detection statistic is the mean, over the P channel pairs, of each
pair's normalised GCC peak (the largest value of its weighted cross-correlation
within the pair's geometric lag bound; :class:`~tetraloc.dsp.PairDelays` ``peak``).
Without a source -- independent noise on the channels -- its distribution follows
from the band, the block length and the lag bounds, so a threshold can be set for
a stated false-alarm probability at any band width (docs/method.md section 8.8):

- At one lag, a pair's normalised correlation is a weighted mean of the cosines of
  ``K`` independent random phases (the block's independent frequencies in the band,
  ``K = n_eff * B / fs``): Gaussian, mean 0, variance ``sigma^2 = 1 / (2 K_w)``,
  ``K_w = K (sum w)^2 / (K sum w^2)``. PHAT weights every bin alike (``K_w = K``);
  SCOT, Roth, HT and no weighting weight a bin by ``|X_i| |X_j|`` over a smooth
  level, Rayleigh magnitudes for noise, so ``K_w = (pi / 4)^2 K``.
- As a function of the lag it is a band-limited Gaussian process whose upcrossings
  of a level ``u`` over an interval of ``T`` samples number on average
  ``N(u) = T f_rms / fs * exp(-u^2 / (2 sigma^2))`` (Rice's formula; ``f_rms`` the
  band's RMS frequency). The largest value over the interval is below ``u`` when the
  first lag is and no upcrossing follows: ``P(max <= u) = Phi(u / sigma) exp(-N(u))``
  (upcrossings taken as Poisson). For a narrow band at a high centre frequency the
  upcrossings come in runs along the envelope, so the Poisson count overstates them
  and the threshold errs on the safe side (fewer false alarms than stated); with few
  upcrossings over the lags (a low band on a small array) the stated rate holds to
  within about 1.4x (``tests/test_dsp_detection.py`` measures both).
- The pairs' maxima are close to independent (the differences of independent
  uniform phases are pairwise independent), so the mean of P of them has the P-fold
  convolution of that density, computed numerically on a grid.

The threshold for ``pfa`` is where the statistic's tail falls to ``pfa``. A real
field is not always independent noise: a diffuse noise field is coherent at low
frequencies (``sin(kd) / (kd)``): :func:`diffuse_peak` is what such a field adds to
the statistic, and the continuous estimator adds it to the threshold.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from .._validate import check_fs, check_positive
from ..errors import InputError
from .crosscorr import WEIGHTINGS

__all__ = ["peak_threshold", "peak_false_alarm", "effective_frequencies", "diffuse_peak"]

#: Grid of the standardised pair maximum (units of sigma) for the numerical convolution.
_GRID_STEP = 0.02
_GRID_LO, _GRID_HI = -4.0, 16.0
#: Crossing numbers are cached on a logarithmic grid of this relative step.
_N_QUANTUM = 0.01


def effective_frequencies(n_samples: int, fs_hz: float, band_hz: tuple[float, float], *,
                          weighting: str = "scot", taper: float = 0.1) -> float:
    """Independent, weighted frequencies of a block's band: ``K_w`` of the module notes.

    Parameters
    ----------
    n_samples : int > 0
        Block length, samples.
    fs_hz : float > 0
        Sampling rate, Hz.
    band_hz : (low_hz, high_hz)
        The band the GCC uses, Hz, ``0 <= low < high <= fs / 2``.
    weighting : {"scot", "phat", "roth", "ht", "none"}
    taper : float in [0, 1]
        Tukey taper fraction of the block (the GCC's; 0.1 by default).

    Returns
    -------
    float
        ``K_w`` (at least 1).
    """
    n, fs, lo, hi = _check_block_band(n_samples, fs_hz, band_hz)
    w = _check_weighting(weighting)
    n_eff = n * _taper_efficiency(float(taper), n)
    k = n_eff * (hi - lo) / fs
    return max(1.0, k * (1.0 if w == "phat" else (math.pi / 4.0) ** 2))


def peak_threshold(n_samples: int, fs_hz: float, band_hz: tuple[float, float],
                   max_lag_samples: ArrayLike, *, weighting: str = "scot", pfa: float = 1e-3,
                   taper: float = 0.1, envelope: bool = False) -> float:
    """The mean GCC peak over the pairs that independent noise exceeds with probability ``pfa``.

    Parameters
    ----------
    n_samples : int > 0
        Block length, samples.
    fs_hz : float > 0
        Sampling rate, Hz.
    band_hz : (low_hz, high_hz)
        The band the GCC uses, Hz.
    max_lag_samples : array_like, shape (P,)
        Each pair's lag bound, samples: the peak is searched over ``[-L_p, L_p]``.
    weighting : {"scot", "phat", "roth", "ht", "none"}
    pfa : float in (0, 0.5)
        False-alarm probability per block.
    taper : float in [0, 1]
        Tukey taper fraction of the block.
    envelope : bool
        The peak is the maximum of ``|r|`` of a complex-baseband correlation (a Rayleigh
        envelope per lag, whose level crossings follow Rice's envelope formula), not of a
        real one; give the complex block as a real one of twice the samples at twice the
        rate with the band ``(0, width)`` (the same degrees of freedom and spread).

    Returns
    -------
    float
        The threshold on ``mean(PairDelays.peak)``; may exceed 1 (no detection is
        possible at that ``pfa``: the band or block is too short).

    Examples
    --------
    A 0.1 s block at 48 kHz, six pairs searched over +-16 samples: a broad band and a
    narrow one.

    >>> round(peak_threshold(4800, 48_000.0, (100.0, 20_000.0), [16.0] * 6), 3)
    0.062
    >>> round(peak_threshold(4800, 48_000.0, (300.0, 800.0), [16.0] * 6), 3)
    0.234
    """
    sigma, crossings = _standard(n_samples, fs_hz, band_hz, max_lag_samples, weighting, taper, bool(envelope))
    p = _check_pfa(pfa)
    return sigma * _mean_max_quantile(crossings, p, bool(envelope))


def peak_false_alarm(statistic: float, n_samples: int, fs_hz: float, band_hz: tuple[float, float],
                     max_lag_samples: ArrayLike, *, weighting: str = "scot", taper: float = 0.1) -> float:
    """Probability that independent noise gives a mean GCC peak of at least ``statistic``.

    The parameters are those of :func:`peak_threshold`; ``statistic`` is
    ``mean(PairDelays.peak)`` of a block. Small values (``< 1e-12`` are reported as
    ``1e-12``) mean a source.
    """
    sigma, crossings = _standard(n_samples, fs_hz, band_hz, max_lag_samples, weighting, taper)
    v, tail = _mean_max_tail(crossings)
    x = float(statistic) / sigma
    return float(max(1e-12, np.interp(x, v, tail, left=1.0, right=1e-12)))


def diffuse_peak(band_hz: tuple[float, float], distances_m: ArrayLike, speed_m_s: float,
                 max_lag_s: ArrayLike | None = None) -> float:
    """The largest GCC value that a spherically diffuse field alone gives, mean over the pairs.

    A diffuse field's coherence between two sensors ``d`` apart is ``sin(kd) / (kd)``,
    real; over a band (bins weighted alike) its cross-correlation is
    ``r(t) = (1 / B) int_band sin(2 pi f d / c) / (2 pi f d / c) cos(2 pi f t) df``, a
    box on ``|t| < d / c`` smoothed by the band: it peaks at lag 0 for a low band and
    at the box's edges, ``t = +-d / c``, for a high one -- where a source at endfire
    would put its delay. Added to :func:`peak_threshold`, the test holds its
    false-alarm rate in a field of reverberation or of many distant sources too (a
    field fully diffuse, the worst case).

    Parameters
    ----------
    band_hz : (low_hz, high_hz)
        The band the GCC uses, Hz.
    distances_m : array_like, shape (P,)
        Each pair's sensor spacing, metres.
    speed_m_s : float > 0
        Propagation speed, m/s.
    max_lag_s : array_like, shape (P,), optional
        Each pair's lag bound, seconds (default ``d / c`` plus 5 %).

    Returns
    -------
    float
        ``mean_p max_{|t| <= max_lag_p} r_p(t)``, at least 0.

    Examples
    --------
    >>> round(diffuse_peak((100.0, 20_000.0), [0.1] * 6, 343.0), 3)
    0.042
    >>> round(diffuse_peak((100.0, 1_000.0), [0.1] * 6, 343.0), 3)
    0.813
    """
    from .._validate import check_speed

    try:
        lo, hi = (float(b) for b in band_hz)
    except (TypeError, ValueError):
        raise InputError(f"band_hz must be (low_hz, high_hz); got {band_hz!r}") from None
    if not (0.0 <= lo < hi and math.isfinite(hi)):
        raise InputError(f"band_hz must satisfy 0 <= low < high; got {band_hz!r}")
    d = np.asarray(distances_m, dtype=np.float64).reshape(-1)
    if d.size == 0 or not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise InputError(f"distances_m must be one positive spacing per pair, in metres; got {d!r}")
    c = check_speed(speed_m_s)
    bound = 1.05 * d / c if max_lag_s is None else np.asarray(max_lag_s, dtype=np.float64).reshape(-1)
    if bound.shape != d.shape or not np.all(np.isfinite(bound)) or np.any(bound < 0):
        raise InputError(f"max_lag_s must be one lag bound >= 0 per pair, in seconds; got {max_lag_s!r}")
    # sin(a f) / (a f) cos(b f) = (sin((a + b) f) + sin((a - b) f)) / (2 a f), a = 2 pi d / c,
    # b = 2 pi t: its integral is (Si((a + b) f) + Si((a - b) f)) / (2 a)
    t = np.linspace(0.0, 1.0, 65)[None, :] * bound[:, None]
    a = (2.0 * math.pi * d / c)[:, None]
    b = 2.0 * math.pi * t

    def antiderivative(f: float) -> NDArray[np.float64]:
        return (special.sici((a + b) * f)[0] + special.sici((a - b) * f)[0]) / (2.0 * a)

    r = (antiderivative(hi) - antiderivative(lo)) / (hi - lo)
    return float(max(0.0, np.mean(np.max(r, axis=1))))


# -- the derivation ------------------------------------------------------------------------------
def _check_block_band(n_samples, fs_hz, band_hz) -> tuple[int, float, float, float]:
    try:
        n = int(n_samples)
    except (TypeError, ValueError):
        raise InputError(f"n_samples must be a whole number of samples; got {n_samples!r}") from None
    if n < 2:
        raise InputError(f"n_samples must be at least 2; got {n_samples!r}")
    fs = check_fs(fs_hz)
    try:
        lo, hi = (float(b) for b in band_hz)
    except (TypeError, ValueError):
        raise InputError(f"band_hz must be (low_hz, high_hz); got {band_hz!r}") from None
    if not (0.0 <= lo < hi <= fs / 2.0 + 1e-9):
        raise InputError(f"band_hz must satisfy 0 <= low < high <= fs / 2 = {fs / 2:g} Hz; got {band_hz!r}")
    return n, fs, lo, hi


def _check_weighting(weighting: str) -> str:
    w = str(weighting).lower()
    if w not in WEIGHTINGS:
        raise InputError(f"weighting must be one of {', '.join(WEIGHTINGS)}; got {weighting!r}")
    return w


def _check_pfa(pfa: float) -> float:
    p = check_positive(pfa, "pfa", "probability")
    if not p < 0.5:
        raise InputError(f"pfa must be a false-alarm probability in (0, 0.5); got {pfa!r}")
    return p


@functools.lru_cache(maxsize=64)
def _taper_efficiency(taper: float, n: int) -> float:
    """(sum w^2)^2 / (n sum w^4) of a Tukey window: the share of the block's independent samples."""
    from scipy.signal.windows import tukey

    w = tukey(n, taper) if taper > 0 else np.ones(n)
    w2 = w * w
    return float(np.sum(w2) ** 2 / (n * np.sum(w2 * w2)))


def _standard(n_samples, fs_hz, band_hz, max_lag_samples, weighting, taper,
              envelope: bool = False) -> tuple[float, tuple[float, ...]]:
    """(sigma of one lag's correlation, each pair's mean upcrossings of level 0 over its lags);
    ``envelope``: sigma per quadrature, and the crossing factor ``T sqrt(2 pi) sd_f`` of Rice's
    envelope formula ``N(u) = T sqrt(2 pi) sd_f (u / sigma) exp(-u^2 / (2 sigma^2))``, sd_f the
    spread of the band's frequencies about their mean."""
    n, fs, lo, hi = _check_block_band(n_samples, fs_hz, band_hz)
    k = effective_frequencies(n, fs, (lo, hi), weighting=weighting, taper=taper)
    lags = np.asarray(max_lag_samples, dtype=np.float64).reshape(-1)
    if lags.size == 0 or not np.all(np.isfinite(lags)) or np.any(lags < 0):
        raise InputError(f"max_lag_samples must be one finite lag bound >= 0 per pair, in samples; got {lags!r}")
    f_rms = math.sqrt((hi**3 - lo**3) / (3.0 * (hi - lo)))
    if envelope:  # a complex band of this width about its centre: the spread, times sqrt(2 pi)
        f_rms = math.sqrt(2.0 * math.pi) * (hi - lo) / math.sqrt(12.0)
    crossings = 2.0 * lags * f_rms / fs  # T f_rms / fs with T = 2 L
    q = np.exp(np.round(np.log(np.maximum(crossings, 1e-6)) / _N_QUANTUM) * _N_QUANTUM)
    return math.sqrt(1.0 / (2.0 * k)), tuple(sorted(float(c) for c in q))


def _pair_max_density(crossings: float, envelope: bool = False) -> NDArray[np.float64]:
    """Density of one pair's standardised maximum on the grid (normalised to sum 1); ``envelope``:
    of ``|r|`` (Rayleigh per lag, Rice's envelope upcrossings)."""
    v = _grid()
    if envelope:
        w = np.maximum(v, 0.0)
        cdf = -np.expm1(-0.5 * w * w) * np.exp(-crossings * w * np.exp(-0.5 * w * w))
    else:
        phi = 0.5 * special.erfc(-v / math.sqrt(2.0))  # the first lag below the level
        cdf = phi * np.exp(-crossings * np.exp(-0.5 * v * v))  # and no upcrossing after it
    pmf = np.diff(np.concatenate([[0.0], cdf]))
    pmf[-1] += 1.0 - cdf[-1]
    return np.maximum(pmf, 0.0)


@functools.lru_cache(maxsize=1)
def _grid() -> NDArray[np.float64]:
    return np.arange(_GRID_LO, _GRID_HI + _GRID_STEP / 2, _GRID_STEP)


@functools.lru_cache(maxsize=256)
def _mean_max_tail(crossings: Sequence[float],
                   envelope: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(grid of the mean of the pairs' standardised maxima, P(mean >= value)) for these pairs."""
    pmf = np.ones(1)
    for c in crossings:
        pmf = np.convolve(pmf, _pair_max_density(c, envelope))
    p = len(crossings)
    v = (p * _GRID_LO + _GRID_STEP * np.arange(pmf.size)) / p
    tail = np.cumsum(pmf[::-1])[::-1]
    tail = np.clip(tail / tail[0], 1e-300, 1.0)
    v.flags.writeable = False
    tail.flags.writeable = False
    return v, tail


@functools.lru_cache(maxsize=1024)
def _mean_max_quantile(crossings: tuple[float, ...], pfa: float, envelope: bool = False) -> float:
    v, tail = _mean_max_tail(crossings, envelope)
    # tail decreases with v: interpolate log(tail) for where it crosses pfa
    i = int(np.searchsorted(-tail, -pfa))
    if i <= 0:
        return float(v[0])
    if i >= v.size:
        return float(v[-1])
    lt0, lt1 = math.log(tail[i - 1]), math.log(tail[i])
    f = (math.log(pfa) - lt0) / (lt1 - lt0) if lt1 != lt0 else 0.0
    return float(v[i - 1] + f * (v[i] - v[i - 1]))
