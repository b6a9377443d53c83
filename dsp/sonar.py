"""Pulse compression and echo detection: matched filter, compressed width, CFAR, sub-sample peak times.

Generic building blocks for an active sonar (paper Section 3.6; docs/method.md section 9.2); the
sonar pipeline (:mod:`pipelines.sonar`) strings them together.

Matched filter
    :class:`MatchedFilter` correlates every channel of a block with a pulse
    template by FFT and returns the *analytic* correlation ``z[n]``: its real
    part is the ordinary cross-correlation at lag n, its magnitude the
    envelope. It is normalised by the template's energy, so an echo
    ``a * pulse(t - n / fs)`` gives ``|z[n]| = a``. Lag n means "the pulse's
    sample 0 arrived at sample n".
Pulse figures
    :func:`autocorrelation_envelope`, :func:`compressed_width_s` (the -3 dB
    width of the compressed pulse, about 0.89 / bandwidth for a flat-spectrum
    chirp, about the pulse length for a CW burst), :func:`center_frequency_hz`.
CFAR
    :func:`cfar_threshold`: cell-averaging (``ca``), greatest-of (``go``) and
    smallest-of (``so``) CFAR on a power envelope, training and guard cells on
    both sides, cells marked invalid (blanked) left out of the averages.
Peak times
    :func:`refine_peaks`: sub-sample position and height of envelope maxima,
    from the band-limited (windowed-sinc) interpolant of the complex
    correlation shifted to baseband, searched on a fine grid; no parabolic
    bias on the sample grid.
"""

from __future__ import annotations

import functools
import math
from typing import Literal, get_args

import numpy as np
import scipy.fft as sfft
from scipy.ndimage import maximum_filter1d
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from .._validate import check_block, check_fs, check_positive, check_signal

__all__ = [
    "MatchedFilter",
    "matched_filter",
    "autocorrelation_envelope",
    "compressed_width_s",
    "center_frequency_hz",
    "CfarMode",
    "CFAR_MODES",
    "cfar_alpha",
    "cfar_threshold",
    "refine_peaks",
]

CfarMode = Literal["ca", "go", "so"]
#: CFAR noise estimators: cell averaging, greatest-of and smallest-of the two sides.
CFAR_MODES: tuple[str, ...] = get_args(CfarMode)


def _check_pulse(pulse: ArrayLike) -> NDArray[np.float64]:
    p = check_signal(pulse, "pulse", min_samples=2)
    if not np.any(p):
        raise InputError("pulse is all zeros; a matched filter needs a non-silent template")
    return p


class MatchedFilter:
    """FFT matched filter of blocks of ``n_samples`` against one pulse template.

    Parameters
    ----------
    pulse : array_like, shape (L,)
        The transmitted waveform as sampled (real, finite, not all zero).
    n_samples : int > 0
        Length of the blocks this filter will take; the FFT length is chosen
        once for it (at least ``n_samples + L - 1``, so lags 0..n_samples-1 do
        not wrap).

    Calling ``mf(block)`` with ``block`` of shape (n_samples, C) returns the
    analytic correlation, complex128 of shape (n_samples, C); see the module
    docstring for its normalisation.

    Examples
    --------
    >>> import numpy as np
    >>> p = np.sin(2 * np.pi * 0.1 * np.arange(64)) * np.hanning(64)
    >>> x = np.zeros((300, 1)); x[100:164, 0] = 0.5 * p
    >>> z = MatchedFilter(p, 300)(x)
    >>> int(np.argmax(np.abs(z[:, 0]))), round(float(np.abs(z[100, 0])), 6)
    (100, 0.5)
    """

    def __init__(self, pulse: ArrayLike, n_samples: int) -> None:
        p = _check_pulse(pulse)
        n = int(n_samples)
        if n < 1:
            raise InputError(f"n_samples must be a positive number of samples; got {n_samples!r}")
        self.pulse = p
        self.n_samples = n
        self.nfft = int(sfft.next_fast_len(n + p.size - 1, real=True))
        self.energy = float(np.dot(p, p))
        h = np.conj(sfft.rfft(p, self.nfft)) / self.energy
        # analytic signal: positive frequencies doubled, DC (and Nyquist for even lengths) once
        last = h.size - 1 if self.nfft % 2 == 0 else h.size
        h[1:last] *= 2.0
        self._h = h

    def __call__(self, block: ArrayLike) -> NDArray[np.complex128]:
        x = check_block(block, name="block", min_samples=1)
        if x.shape[0] != self.n_samples:
            raise InputError(
                f"block has {x.shape[0]} samples; this matched filter was made for {self.n_samples} "
                "(make a MatchedFilter for that length)"
            )
        X = sfft.rfft(x, self.nfft, axis=0)
        full = np.zeros((self.nfft, x.shape[1]), dtype=np.complex128)
        full[: X.shape[0]] = X * self._h[:, None]
        return sfft.ifft(full, axis=0, overwrite_x=True)[: self.n_samples]


def matched_filter(block: ArrayLike, pulse: ArrayLike) -> NDArray[np.complex128]:
    """Analytic matched-filter output of ``block`` (n, C) against ``pulse``; see :class:`MatchedFilter`."""
    x = check_block(block, name="block", min_samples=1)
    return MatchedFilter(pulse, x.shape[0])(x)


def autocorrelation_envelope(pulse: ArrayLike) -> NDArray[np.float64]:
    """Envelope of the pulse's autocorrelation at lags 0..L-1 samples, 1 at lag 0 (it is symmetric).

    What a matched filter makes of one isolated echo: the main lobe and the
    range sidelobes around it, relative to the peak.
    """
    p = _check_pulse(pulse)
    z = MatchedFilter(p, p.size)(p[:, None])[:, 0]
    env = np.abs(z)
    return env / env[0]


def compressed_width_s(pulse: ArrayLike, fs_hz: float, level_db: float = -3.0) -> float:
    """Full width of the compressed pulse's main lobe at ``level_db`` below its peak, seconds.

    For a linear chirp with a flat spectrum of bandwidth B this is about
    0.89 / B; for a CW burst of length T about 0.59 T (-3 dB of the triangle).
    The half-width is found by linear interpolation of
    :func:`autocorrelation_envelope` between samples.
    """
    fs = check_fs(fs_hz)
    lv = float(level_db)
    if not (math.isfinite(lv) and lv < 0):
        raise InputError(f"level_db must be a negative number of dB; got {level_db!r}")
    env = autocorrelation_envelope(pulse)
    target = 10.0 ** (lv / 20.0)
    below = np.flatnonzero(env < target)
    if below.size == 0:
        return env.size / fs * 2.0
    i = int(below[0])
    a, b = env[i - 1], env[i]
    half = (i - 1) + (a - target) / (a - b)
    return 2.0 * half / fs


def center_frequency_hz(pulse: ArrayLike, fs_hz: float) -> float:
    """Power-weighted mean frequency of the pulse's spectrum, Hz."""
    fs = check_fs(fs_hz)
    p = _check_pulse(pulse)
    n = int(sfft.next_fast_len(4 * p.size, real=True))
    P = np.abs(sfft.rfft(p, n)) ** 2
    f = np.arange(P.size) * fs / n
    return float(np.sum(f * P) / np.sum(P))


def cfar_alpha(n_cells: ArrayLike, pfa: float) -> NDArray[np.float64]:
    """Cell-averaging CFAR factor for ``n_cells`` independent exponential (square-law) noise cells.

    ``alpha = N (pfa**(-1/N) - 1)``, so that noise alone crosses
    ``alpha * mean(training cells)`` with probability ``pfa`` (Finn & Johnson).
    """
    p = float(pfa)
    if not (0.0 < p < 1.0):
        raise InputError(f"pfa must be a probability in (0, 1); got {pfa!r}")
    n = np.maximum(np.asarray(n_cells, dtype=np.float64), 1.0)
    return n * np.expm1(-math.log(p) / n)


def _cfar_pass(pw2, w, nt, ng, mode, cpi, pfa):
    """One CFAR pass over (n, C) power with training weights w (0 or 1)."""
    n, nc = pw2.shape
    off = nt + ng + 1
    # cumulative sums with their end values repeated ``off`` times either side, so that every
    # window sum below is a difference of two contiguous slices (no clipping, no fancy indexing)
    both = np.zeros((n + 1 + 2 * off, 2 * nc))  # power sums and cell counts in one cumsum
    np.cumsum(np.hstack([pw2 * w, w]), axis=0, out=both[off + 1:off + n + 1])
    both[off + n + 1:] = both[off + n]
    S, Cn = both[:, :nc], both[:, nc:]

    def span(lo, hi):  # sums and counts over [i + lo, i + hi) for i = 0..n-1, clipped to [0, n)
        a, b = off + lo, off + hi
        return S[b:b + n] - S[a:a + n], Cn[b:b + n] - Cn[a:a + n]

    s_lag, c_lag = span(-ng - nt, -ng)
    s_lead, c_lead = span(ng + 1, ng + 1 + nt)
    with np.errstate(divide="ignore", invalid="ignore"):
        if mode == "ca":
            cnt = c_lag + c_lead
            noise = (s_lag + s_lead) / cnt
        else:
            # a side with fewer than half its cells (an edge, a blanked stretch) does not take part
            m_lag = np.where(c_lag >= 0.5 * nt, s_lag / c_lag, np.nan)
            m_lead = np.where(c_lead >= 0.5 * nt, s_lead / c_lead, np.nan)
            pick = np.fmax if mode == "go" else np.fmin
            noise = pick(m_lag, m_lead)
            # one side's worth of cells (the other side is only compared with it)
            cnt = np.where(np.isnan(m_lag), c_lead, np.where(np.isnan(m_lead), c_lag, np.minimum(c_lag, c_lead)))
        thr = cfar_alpha(cnt / cpi, pfa) * noise
    return np.where((cnt > 0) & np.isfinite(thr), thr, np.inf)


def cfar_threshold(
    power: ArrayLike,
    n_train: int,
    n_guard: int,
    *,
    pfa: float = 1e-6,
    mode: CfarMode = "ca",
    valid: ArrayLike | None = None,
    cells_per_independent: float = 1.0,
    censor_passes: int = 0,
) -> NDArray[np.float64]:
    """Adaptive (CFAR) detection threshold for a power envelope, per sample and channel.

    Parameters
    ----------
    power : array_like, shape (n,) or (n, C)
        Square-law envelope, e.g. ``abs(matched_filter(...))**2``.
    n_train, n_guard : int
        Training cells on each side of the cell under test, and guard cells
        between them and the cell (the guard keeps an echo's own main lobe out
        of its noise estimate).
    pfa : float in (0, 1)
        False-alarm probability per independent cell in exponential noise.
    mode : {"ca", "go", "so"}
        Noise estimate: the mean of both sides (``ca``), the larger (``go``,
        robust at clutter edges) or the smaller (``so``, resolves close
        targets) of the two side means; for ``go`` and ``so`` a side with
        fewer than half its training cells (an edge, a blanked stretch) is
        left out.
    valid : array_like of bool, same shape as ``power``, optional
        Cells that may serve as training cells (False: blanked, e.g. the
        direct blast).
    censor_passes : int >= 0
        Censored (excision) CFAR: after each pass, the cells above its
        threshold, and ``n_guard`` cells either side of them, leave the
        training cells, and the threshold is computed again. Echoes in the
        training window (a multi-target scene, a room's walls) then do not
        mask a weaker echo between them. 0 is plain CFAR.
    cells_per_independent : float >= 1
        Samples per independent cell (the envelope's correlation length, about
        the compressed pulse width in samples); sets the N of :func:`cfar_alpha`.

    Returns
    -------
    ndarray of float64, the shape of ``power``
        ``alpha * noise``; ``inf`` where no training cell is available.

    Examples
    --------
    >>> import numpy as np
    >>> pw = np.random.default_rng(0).exponential(1.0, 2000)
    >>> pw[1000] = 200.0
    >>> thr = cfar_threshold(pw, 64, 4, pfa=1e-4)
    >>> np.flatnonzero(pw > thr).tolist()
    [1000]
    """
    pw = np.asarray(power, dtype=np.float64)
    one = pw.ndim == 1
    pw2 = pw[:, None] if one else pw
    if pw2.ndim != 2 or not np.all(np.isfinite(pw2)) or np.any(pw2 < 0):
        raise InputError("power must be a finite non-negative (n,) or (n, C) envelope")
    if mode not in CFAR_MODES:
        raise InputError(f"unknown CFAR mode {mode!r}; choose one of {', '.join(CFAR_MODES)}")
    nt, ng = int(n_train), int(n_guard)
    if nt < 1 or ng < 0:
        raise InputError(f"need n_train >= 1 and n_guard >= 0 cells; got {n_train!r}, {n_guard!r}")
    cpi = check_positive(cells_per_independent, "cells_per_independent", "samples")
    cpi = max(cpi, 1.0)
    if valid is None:
        w = np.ones_like(pw2)
    else:
        w = np.asarray(valid, dtype=bool).reshape(pw2.shape).astype(np.float64)
    passes = int(censor_passes)
    if passes < 0:
        raise InputError(f"censor_passes must be >= 0; got {censor_passes!r}")
    thr = _cfar_pass(pw2, w, nt, ng, mode, cpi, pfa)
    for _ in range(passes):
        hot = (pw2 > thr).astype(np.uint8)
        if ng:
            hot = maximum_filter1d(hot, 2 * ng + 1, axis=0, mode="constant")
        thr = _cfar_pass(pw2, w * (hot == 0), nt, ng, mode, cpi, pfa)
    return thr[:, 0] if one else thr


def _kaiser_sinc(x: NDArray[np.float64], half: int, beta: float = 8.0) -> NDArray[np.float64]:
    r = np.clip(x / (half + 1.0), -1.0, 1.0)
    return np.sinc(x) * np.i0(beta * np.sqrt(1.0 - r * r)) / np.i0(beta)


@functools.lru_cache(maxsize=8)
def _interp_kernel(half: int, oversample: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """The fine grid, the transposed interpolation kernel (T, G) and the taps of :func:`refine_peaks`."""
    taps = np.arange(-half, half + 1)
    grid = np.arange(-oversample, oversample + 1) / oversample
    kt = np.ascontiguousarray(_kaiser_sinc(grid[:, None] - taps[None, :], half).T)
    kt.flags.writeable = False
    grid.flags.writeable = False
    return grid, kt, taps


def refine_peaks(
    z: ArrayLike,
    index: ArrayLike,
    channel: ArrayLike,
    *,
    center_cycles_per_sample: float = 0.0,
    half_taps: int = 16,
    oversample: int = 32,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sub-sample positions and heights of maxima of ``abs(z)`` near given samples.

    ``z`` is complex and band-limited (an analytic matched-filter output). It
    is shifted to baseband by ``center_cycles_per_sample`` (the pulse's centre
    frequency over fs), interpolated with a Kaiser-windowed sinc of
    ``half_taps`` taps a side on a grid of ``1 / oversample`` sample over
    +-1 sample around each index, and the maximum of ``abs`` is polished by a
    parabola through the three best grid points. The grid is fine enough that
    the parabola's bias is below 1e-3 sample for any envelope wider than a few
    samples; the sinc is accurate while the baseband half-bandwidth stays
    below about 0.4 of the sampling rate's Nyquist frequency.

    Parameters
    ----------
    z : array_like, shape (n, C), complex
    index, channel : array_like of int, shape (P,)
        Sample and channel of each peak (local maxima of ``abs(z)``).

    Returns
    -------
    position : ndarray (P,), fractional sample index of each maximum
    height : ndarray (P,), ``abs(z)`` there
    """
    zz = np.asarray(z)
    if zz.ndim == 1:
        zz = zz[:, None]
    idx = np.asarray(index, dtype=np.int64).reshape(-1)
    ch = np.asarray(channel, dtype=np.int64).reshape(-1)
    if idx.shape != ch.shape:
        raise InputError(f"index and channel must have the same length; got {idx.shape} and {ch.shape}")
    if idx.size == 0:
        return np.zeros(0), np.zeros(0)
    n = zz.shape[0]
    if np.any((idx < 0) | (idx >= n)) or np.any((ch < 0) | (ch >= zz.shape[1])):
        raise InputError("peak index or channel outside the block")
    H, os_ = int(half_taps), int(oversample)
    grid, kt, taps = _interp_kernel(H, os_)
    pos = idx[:, None] + taps[None, :]
    inside = (pos >= 0) & (pos < n)
    seg = np.where(inside, zz[np.clip(pos, 0, n - 1), ch[:, None]], 0.0)
    seg = seg * np.exp(-2j * np.pi * float(center_cycles_per_sample) * taps)[None, :]
    mag = np.abs((seg.real @ kt) + 1j * (seg.imag @ kt))  # (P, G); numpy's complex @ real skips BLAS
    j = np.clip(np.argmax(mag, axis=1), 1, grid.size - 2)
    r = np.arange(idx.size)
    a, b, c = mag[r, j - 1], mag[r, j], mag[r, j + 1]
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(den < 0, 0.5 * (a - c) / den, 0.0)
    d = np.clip(d, -1.0, 1.0)
    position = idx + grid[j] + d / os_
    height = b - 0.25 * (a - c) * d
    return position, height
