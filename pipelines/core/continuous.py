"""The continuous estimator: one estimate per analysis block of a continuous source.

Each block: the channels' health, the band where the signal is (from the GCC's
own spectrum), GCC on all pairs of the sensors used, a detection test (the mean
GCC peak against what noise alone reaches), least-squares fusion and the
solver -- once for every block that is complete, their rows stacked.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from tetraloc import dsp

from .buffer import SampleBuffer
from .options import Estimate
from .shared import (
    CoreSetup,
    assess_channels,
    condition,
    consistency_factor,
    fill_full,
    gcc_channel_sigma_s,
    solve,
    solve_full,
)

__all__ = ["ContinuousEstimator", "PEAK_OVER_NOISE"]

#: Least mean GCC peak (about the channels' coherence) for a located source, as a
#: multiple of the peak that noise alone reaches over the band's bins
#: (:func:`_noise_peak_scale`).
PEAK_OVER_NOISE = 4.0


def _noise_peak_scale(weighting: str) -> float:
    """Noise-only GCC peak of a weighting relative to PHAT's.

    The normalised peak is a weighted mean of the bins' cosines. PHAT weights
    every bin alike; the others weight by |X_i| |X_j| over a smooth level, which
    for noise (|X|^2 exponential) has E[w^2] / E[w]^2 = 16 / pi^2: the mean's
    standard deviation is 4 / pi times PHAT's.
    """
    return 1.0 if weighting == "phat" else 4.0 / math.pi


class ContinuousEstimator:
    """Analysis blocks of ``block_s`` (absolute multiples of ``block_n`` samples) to estimates.

    Parameters
    ----------
    setup : CoreSetup
    """

    kind = "continuous"

    def __init__(self, setup: CoreSetup):
        self.setup = setup
        self.block_n = max(16, int(round(setup.o.block_s * setup.fs)))
        self.next_block = 0
        self.skipped_nonfinite = 0
        self._plans: dict = {}
        self._lags: dict = {}
        self._noise_scale = _noise_peak_scale(setup.o.weighting)

    def drain(self, buf: SampleBuffer, final: bool) -> list[Estimate]:
        """Estimates of every block complete in ``buf`` (and of the last partial one when ``final``)."""
        blocks = []  # every block complete now: processed as one batch
        n_fed = buf.n_fed
        bn = self.block_n
        while self.next_block + bn <= n_fed or (final and self.next_block < n_fed):
            a = self.next_block
            b = min(a + bn, n_fed)
            if b - a >= max(16, bn // 4):
                blocks.append((buf.take(a, b), a))
            self.next_block = a + bn
        out = self.batch(blocks) if blocks else []
        buf.trim(self.next_block)
        return out

    def estimate(self, x: NDArray, start: int) -> Estimate:
        """One analysis block (a batch of one: :meth:`batch`)."""
        return self.batch([(x, start)])[0]

    def batch(self, blocks: list[tuple[NDArray, int]]) -> list[Estimate]:
        """Estimates of analysis blocks ``(samples, start)``, each on its own.

        Every block goes through the same arithmetic as alone (health, band, GCC,
        fusion); only the solver runs once on the stacked delays of the blocks that
        reach it with the same sensors (its rows are independent), which saves the
        per-call overhead when a reader delivers many blocks at once.
        """
        setup = self.setup
        out: list[Estimate] = []
        pending: dict[bytes, list] = {}
        for x, start in blocks:
            r = self.delays(x, start)
            out.append(r[0])
            if r[1] is not None:
                est, use, delays, sigma, peak, at_bound = r
                if int(use.sum()) >= 4:
                    pending.setdefault(use.tobytes(), []).append(r)
                else:
                    _finish(solve(setup, delays, use, sigma, est), peak, at_bound)
        for group in pending.values():
            use = group[0][1]
            d = np.stack([g[2] for g in group])
            sig = np.array([g[3] for g in group])
            method, sol = solve_full(setup, d, use, sig)
            for i, (est, _, _, _, peak, at_bound) in enumerate(group):
                _finish(fill_full(est, method, sol, i), peak, at_bound)
        return out

    def max_lags_s(self, use: NDArray) -> NDArray:
        """Geometric GCC lag bounds of the sensors ``use`` (cached per sensor set)."""
        key = use.tobytes()
        b = self._lags.get(key)
        if b is None:
            s = self.setup
            b = dsp.pair_max_lags_s(s.pos[use], s.o.speed_m_s, margin_s=2.0 / s.fs)
            b.flags.writeable = False
            self._lags[key] = b
        return b

    def plan(self, n: int, use: NDArray) -> tuple[dsp.GccPlan, NDArray]:
        """The GCC plan of an n-sample block on the sensors ``use``, and their columns (cached).

        The transform has the default 2n - 1 points: one only as long as the bounded lags
        need (n + L + 2, wrap-free there) would halve the work, but its coarser frequency
        grid samples a whitened cross-spectrum too sparsely and loses accuracy.
        """
        key = (n, use.tobytes())
        p = self._plans.get(key)
        if p is None:
            cols = np.flatnonzero(use)
            plan = dsp.gcc_plan(n, cols.shape[0], self.setup.fs, max_lag_s=self.max_lags_s(use),
                                weighting=self.setup.o.weighting, half_search=True)
            p = self._plans[key] = (plan, cols)
        return p

    def band(self, X: NDArray, nfft: int) -> tuple[float, float]:
        """The analysis band of a block from its GCC spectrum X (the option's band when given)."""
        s = self.setup
        if s.o.band_hz is not None:
            return s.o.band_hz
        return dsp.spectrum_band(X, s.fs, nfft, max_delay_s=s.transit_s)

    def delays(self, x: NDArray, start: int):
        """A block's estimate shell and, when it has a source, what the solver needs:
        ``(est, use, delays_s, sigma_s, mean peak, at_bound)`` (``use`` None: est is final)."""
        s = self.setup
        fs = s.fs
        n = x.shape[0]
        est = Estimate(time_s=(start + n / 2) / fs, status="ok", kind="continuous",
                       method=s.o.method, samples=(start, start + n))
        none = (est, None, None, None, None, None)
        est.channels, bad, silent, use, why = assess_channels(s, x)
        if bad:
            self.skipped_nonfinite += 1
            est.status, est.reason = "bad_block", "non-finite samples (NaN or inf): block skipped"
            return none
        if silent:
            est.status, est.reason = "no_source", "silence: no signal on any channel"
            return none
        if why:
            est.status, est.reason = "no_source", why
            return none
        # the sensors' samples without their means and times the GCC's taper, in one pass;
        # one transform: the GCC's spectrum (Tukey taper, zero-padded) also gives the band
        plan, cols = self.plan(n, use)
        y, yt = plan.demean_taper(x, cols)
        X = sfft.rfft(yt, plan.nfft, axis=0)
        band = self.band(X, plan.nfft)
        if s.o.limiter:
            y = condition(s, y, band, dc=False)
            X = plan.spectrum(y)
        # else no time-domain band-pass: GCC uses only the band's bins, and a filter that is
        # the same on every channel cancels in the whitened cross-spectrum
        pd = plan.pair_delays(X, band)
        bins = max(1.0, n * (band[1] - band[0]) / fs)
        lags = max(2.0, 2 * (s.transit_s + 2.0 / fs) * fs)
        noise_peak = math.sqrt(2.0 * math.log(lags) / bins) * self._noise_scale
        peak = float(np.mean(pd.peak))
        if not peak > PEAK_OVER_NOISE * noise_peak:
            est.status = "no_source"
            est.reason = f"no coherent source (mean GCC peak {peak:.3f}, noise level {noise_peak:.3f})"
            return none
        d = pd.delays_s
        if np.isfinite(d).all():
            delays, residual = dsp.fuse_complete_pairs(d)
        else:
            fused = dsp.fuse_pair_delays(d)
            delays, residual = fused.delays_s, float(fused.residual_rms_s)
        sigma = gcc_channel_sigma_s(pd.peak, n, band, fs, residual, s.o.weighting)
        return est, use, delays, sigma, peak, pd.at_bound


def _finish(est: Estimate, peak: float, at_bound: NDArray) -> None:
    if est.status == "ok":
        est.quality = min(1.0, peak) * consistency_factor(est)
        if np.any(at_bound):
            est.flags = [*est.flags, "delay_at_bound"]
