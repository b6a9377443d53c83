"""Phase calibration of coherent receivers: each channel's response to a common reference, and its inverse.

One reference signal split to every channel of a coherent receiver sees, on channel k,
the channel's response relative to the reference channel (docs/method.md section 14.8)

    H_k(f) = exp(j (phi_k - 2 pi f d_k)),    f the baseband frequency,

a phase ``phi_k`` (local oscillator, cables: the phase at the centre frequency) and a
group delay ``d_k`` (cables, filters, converters). The cross spectrum of channel k
with the reference channel, averaged over segments of the capture (Welch, Hann
windows), is ``|S(f)|^2 H_k(f)``: its phase is a line in f whose intercept is
``phi_k`` and whose slope is ``-2 pi d_k``. :class:`ResponseMeter` accumulates the
cross spectra and fits the line by weighted least squares over the band where the
reference has power, each bin weighted by the inverse of its phase variance
``(1 - g^2) / (2 K g^2)`` (coherence g over K segments). A CW reference fills too
few bins for a slope: its phase is measured at its own frequency, its delay is not.

:func:`equalise_spectrum` divides a block's spectrum by ``H_k``, which undoes both the
envelope delay and the carrier phase of every channel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sfft

from ..errors import InputError

__all__ = ["ChannelResponse", "ResponseMeter", "equalise_spectrum", "PHASE_CAL_MIN_BINS", "PHASE_CAL_MIN_COHERENCE",
           "PHASE_CAL_BAND_DB"]

#: Fewest bins of the segment transform in the reference's band for the delay to be fitted
#: (a slope needs a spread of frequencies); a narrower reference (a CW) gives the phase only.
PHASE_CAL_MIN_BINS = 16
#: The reference must be coherent across the channels: the mean coherence of every channel with
#: the reference channel over the band at least this (noise alone gives about 1 / sqrt(segments)).
PHASE_CAL_MIN_COHERENCE = 0.5
#: The reference's band: the bins of the summed power within this many dB of its peak, in one run.
PHASE_CAL_BAND_DB = 30.0
#: Bins per independent frequency of a Hann-windowed transform (its equivalent noise bandwidth).
_HANN_ENBW_BINS = 1.5
#: Fewest segments averaged (a coherence from fewer is meaningless).
_MIN_SEGMENTS = 4


@dataclass(frozen=True)
class ChannelResponse:
    """Each channel's response to a common reference, relative to the reference channel.

    Attributes
    ----------
    phase_rad : ndarray, shape (M,)
        ``phi_k``, radians in (-pi, pi]: the phase at baseband 0 Hz (the centre frequency),
        or, without a delay (``delay_s`` None), the phase at ``at_hz``. 0 for the reference.
    phase_std_rad : ndarray, shape (M,)
        Standard deviation of each phase, radians.
    delay_s : ndarray, shape (M,), or None
        ``d_k``, the group delay, seconds; None when the reference was too narrow (CW).
    delay_std_s : ndarray, shape (M,), or None
    band_hz : (float, float)
        The baseband band fitted, Hz.
    at_hz : float
        The power-weighted mean baseband frequency of the band, Hz.
    coherence : ndarray, shape (M,)
        Mean coherence of each channel with the reference over the band (1 for the reference).
    residual_rad : ndarray, shape (M,)
        RMS of each channel's phase misfit over the band, radians.
    n_segments : int
        Segments averaged.
    n_bins : int
        Bins in the band.
    """

    phase_rad: NDArray[np.float64]
    phase_std_rad: NDArray[np.float64]
    delay_s: NDArray[np.float64] | None
    delay_std_s: NDArray[np.float64] | None
    band_hz: tuple[float, float]
    at_hz: float
    coherence: NDArray[np.float64]
    residual_rad: NDArray[np.float64]
    n_segments: int
    n_bins: int


class ResponseMeter:
    """Cross spectra of a reference capture, segment by segment, and the fit of each channel's response.

    Parameters
    ----------
    n_channels : int >= 2
    fs_hz : float > 0
        Complex sampling rate, Hz.
    nperseg : int >= 16
        Samples per segment (Hann window, no overlap): the frequency resolution is ``fs / nperseg``.
    reference : int
        The column the others are measured against (its phase and delay are 0).

    Feed complex blocks (n, n_channels) of any length with :meth:`add`, then :meth:`result`.
    """

    def __init__(self, n_channels: int, fs_hz: float, *, nperseg: int = 1024, reference: int = 0):
        if int(n_channels) != n_channels or n_channels < 2:
            raise InputError(f"a phase calibration needs at least 2 channels; got {n_channels!r}")
        if not (math.isfinite(float(fs_hz)) and float(fs_hz) > 0):
            raise InputError(f"fs_hz must be a positive sampling rate in Hz; got {fs_hz!r}")
        if int(nperseg) != nperseg or nperseg < 16:
            raise InputError(f"nperseg must be an integer >= 16 samples; got {nperseg!r}")
        if not 0 <= int(reference) < n_channels:
            raise InputError(f"reference must be a column 0..{n_channels - 1}; got {reference!r}")
        self.m = int(n_channels)
        self.fs = float(fs_hz)
        self.n = int(nperseg)
        self.ref = int(reference)
        self.window = np.hanning(self.n + 2)[1:-1]  # no zero end points: every sample counts
        self.freqs_hz = sfft.fftshift(sfft.fftfreq(self.n, 1.0 / self.fs))
        self.cross = np.zeros((self.n, self.m), dtype=np.complex128)
        self.power = np.zeros((self.n, self.m))
        self.n_segments = 0
        self._held = np.zeros((0, self.m), dtype=np.complex128)

    def add(self, block: ArrayLike) -> None:
        """Add complex samples (n, n_channels); whole segments are transformed, the rest is held."""
        x = np.asarray(block)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise InputError(f"block has shape {x.shape}; this meter takes (n, {self.m}) blocks")
        if not np.iscomplexobj(x):
            raise InputError("a phase calibration needs complex-baseband samples (a coherent receiver's IQ); "
                             f"got {x.dtype} samples")
        if not np.all(np.isfinite(x)):
            raise InputError("the reference capture has non-finite samples (NaN or inf)")
        x = np.concatenate([self._held, x]) if self._held.shape[0] else x
        k = x.shape[0] // self.n
        if k:
            seg = x[: k * self.n].reshape(k, self.n, self.m) * self.window[None, :, None]
            X = sfft.fftshift(sfft.fft(seg, axis=1), axes=1)  # (k, n, m), ascending frequency
            self.cross += np.sum(X * np.conj(X[:, :, self.ref:self.ref + 1]), axis=0)
            self.power += np.sum(X.real ** 2 + X.imag ** 2, axis=0)
            self.n_segments += k
        self._held = np.array(x[k * self.n:], dtype=np.complex128)

    def band(self) -> tuple[int, int]:
        """First and last bin (inclusive, ascending frequency) of the reference's band."""
        p = np.sum(self.power, axis=1)
        k = int(np.argmax(p))
        floor = float(np.percentile(p, 10.0))
        above = p >= max(p[k] * 10.0 ** (-PHASE_CAL_BAND_DB / 10.0), min(2.0 * floor, 0.5 * p[k]))
        below = np.flatnonzero(~above[:k])
        a = int(below[-1]) + 1 if below.size else 0
        after = np.flatnonzero(~above[k:])
        b = k + int(after[0]) - 1 if after.size else self.n - 1
        return a, b

    def result(self, band_hz: tuple[float, float] | None = None) -> ChannelResponse:
        """Fit each channel's phase and delay (docs/method.md section 14.8).

        Parameters
        ----------
        band_hz : (low_hz, high_hz), optional
            The baseband bins fitted, Hz; default the reference's band (:meth:`band`).

        Raises
        ------
        InputError
            Fewer than 4 segments; no power; the channels not coherent with the reference
            (no common reference in the capture).
        """
        if self.n_segments < _MIN_SEGMENTS:
            need_s = _MIN_SEGMENTS * self.n / self.fs
            raise InputError(f"the reference capture holds {self.n_segments} segment(s) of {self.n} samples; at "
                             f"least {_MIN_SEGMENTS} are needed: record at least {need_s:.3g} s")
        f = self.freqs_hz
        if band_hz is None:
            a, b = self.band()
        else:
            lo, hi = (float(v) for v in band_hz)
            idx = np.flatnonzero((f >= lo) & (f <= hi))
            if not (-self.fs / 2 <= lo < hi <= self.fs / 2) or idx.size == 0:
                h = self.fs / 2
                raise InputError(f"band {lo:g}:{hi:g} Hz must lie within the baseband -{h:g}..{h:g} Hz and hold at "
                                 "least one bin")
            a, b = int(idx[0]), int(idx[-1])
        sl = slice(a, b + 1)
        nb = b - a + 1
        C, P = self.cross[sl], self.power[sl]
        if not np.sum(P) > 0:
            raise InputError("the reference capture has no power (all samples zero): feed the reference to every "
                             "channel")
        K = self.n_segments
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.nan_to_num(np.abs(C) / np.sqrt(P * P[:, self.ref:self.ref + 1]))
        g = np.clip(g, 0.0, 1.0)
        coh = np.mean(g, axis=0)
        worst = int(np.argmin(coh))
        if coh[worst] < PHASE_CAL_MIN_COHERENCE:
            raise InputError(f"no common reference in the capture: channel column {worst} has mean coherence "
                             f"{coh[worst]:.2f} with the reference channel over {f[a]:g}..{f[b]:g} Hz (a common "
                             f"signal gives near 1, noise alone about {1 / math.sqrt(K):.2f}); feed one reference "
                             "to every channel, strong enough to stand above the noise")
        pw = np.sum(P, axis=1)
        at = float(np.sum(pw * f[sl]) / np.sum(pw))
        m = self.m
        phase = np.zeros(m)
        phase_std = np.zeros(m)
        resid = np.zeros(m)
        fit_delay = nb >= PHASE_CAL_MIN_BINS
        delay = np.zeros(m) if fit_delay else None
        delay_std = np.zeros(m) if fit_delay else None
        for k in range(m):
            if k == self.ref:
                continue
            z = C[:, k]
            if not fit_delay:  # a CW: the phase at its frequency, from the summed cross spectrum
                s = np.sum(z)
                gg = min(abs(s) / math.sqrt(float(np.sum(P[:, k]) * np.sum(P[:, self.ref]))), 1.0 - 1e-12)
                phase[k] = float(np.angle(s))
                phase_std[k] = math.sqrt((1.0 - gg * gg) / (2.0 * K * gg * gg))
                resid[k] = float(np.sqrt(np.mean(np.angle(z * np.conj(s)) ** 2)))
                continue
            # coarse delay: the peak of the band's correlation, 8 times finer than a sample
            L = 8 * self.n
            r = np.fft.ifft(z, L)
            lag = int(np.argmax(np.abs(r)))
            lag = lag - L if lag >= L // 2 else lag
            d0 = lag * self.n / (L * self.fs)
            zr = z * np.exp(2j * np.pi * f[sl] * d0)  # what is left: phi - 2 pi f (d - d0), nearly flat
            p0 = float(np.angle(np.sum(zr)))
            psi = np.unwrap(np.angle(zr * np.exp(-1j * p0)))
            gk = np.clip(g[:, k], 1e-3, 1.0 - 1e-9)
            var = np.maximum((1.0 - gk * gk) / (2.0 * K * gk * gk), 1e-12)
            w = 1.0 / var
            fc = float(np.sum(w * f[sl]) / np.sum(w))  # centred: intercept and slope uncorrelated
            A = np.column_stack([np.ones(nb), f[sl] - fc])
            AtW = A.T * w
            cov = np.linalg.inv(AtW @ A)
            coef = cov @ (AtW @ psi)
            res = psi - A @ coef
            dof = max(nb - 2, 1)
            chi2 = float(np.sum(w * res ** 2))
            cov = cov * _HANN_ENBW_BINS * max(1.0, chi2 / dof)
            slope = float(coef[1])
            d = d0 - slope / (2.0 * np.pi)
            ph0 = p0 + float(coef[0]) - slope * fc  # the line at f = 0
            var_ph0 = float(cov[0, 0] + fc * fc * cov[1, 1])
            phase[k] = float(np.angle(np.exp(1j * ph0)))
            phase_std[k] = math.sqrt(var_ph0)
            delay[k] = d  # type: ignore[index]
            delay_std[k] = math.sqrt(float(cov[1, 1])) / (2.0 * np.pi)  # type: ignore[index]
            resid[k] = float(np.sqrt(np.mean(res ** 2)))
        coh[self.ref] = 1.0
        return ChannelResponse(phase, phase_std, delay, delay_std, (float(f[a]), float(f[b])), at, coh, resid, K, nb)


def equalise_spectrum(spectrum: NDArray[np.complex128], freqs_hz: ArrayLike, phase_rad: ArrayLike,
                      delay_s: ArrayLike | None = None) -> NDArray[np.complex128]:
    """A block's spectrum divided by each channel's response ``exp(j (phi_k - 2 pi f d_k))``.

    Parameters
    ----------
    spectrum : ndarray, complex, shape (nfft, M)
        One column per channel, bins at ``freqs_hz`` (e.g. ``BasebandGccPlan.spectrum``).
    freqs_hz : array_like, shape (nfft,)
        Baseband frequency of each bin, Hz.
    phase_rad : array_like, shape (M,)
        ``phi_k``, radians.
    delay_s : array_like, shape (M,), optional
        ``d_k``, seconds; default 0 (a phase-only calibration).

    Returns
    -------
    ndarray, complex, shape (nfft, M)
        ``spectrum * exp(-j (phi_k - 2 pi f d_k))``: the channel's envelope advanced by
        ``d_k`` and its carrier phase turned back by ``phi_k - 2 pi f d_k``.
    """
    X = np.asarray(spectrum)
    f = np.asarray(freqs_hz, dtype=np.float64)
    ph = np.asarray(phase_rad, dtype=np.float64)
    if X.ndim != 2 or f.shape != (X.shape[0],):
        raise InputError(f"spectrum must be (nfft, M) with one frequency per bin; got spectrum {X.shape} and "
                         f"freqs_hz {f.shape}")
    if ph.shape != (X.shape[1],) or not np.all(np.isfinite(ph)):
        raise InputError(f"phase_rad must hold one finite phase per channel ({X.shape[1]}); got shape {ph.shape}")
    turn = ph[None, :] * np.ones((f.shape[0], 1))
    if delay_s is not None:
        d = np.asarray(delay_s, dtype=np.float64)
        if d.shape != ph.shape or not np.all(np.isfinite(d)):
            raise InputError(f"delay_s must hold one finite delay per channel ({X.shape[1]}); got shape {d.shape}")
        turn = turn - 2.0 * np.pi * f[:, None] * d[None, :]
    return X * np.exp(-1j * turn)
