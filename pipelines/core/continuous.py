"""The continuous estimator: one estimate per analysis block of a continuous source.

Each block: the channels' health, the band where the signal is (from the GCC's
own spectrum), GCC on all pairs of the sensors used with the four channels' pair
peaks chosen jointly (docs/method.md section 8.9: in a reverberant room a pair's
largest peak is often a reflection's), a detection test (the mean
GCC peak against the level independent noise exceeds with probability ``pfa``,
:func:`tetraloc.dsp.peak_threshold`), least-squares fusion and the solver -- once
for every block that is complete, their rows stacked -- and a test that the delays
fit one direction (a diffuse field's do not).
"""

from __future__ import annotations


import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from tetraloc import dsp

from .buffer import SampleBuffer
from .options import Estimate
from .squelch import BlockSquelch
from .shared import (
    CoreSetup,
    SphereRefiner,
    assess_channels,
    condition,
    consistency_factor,
    fill_full,
    gcc_channel_sigma_s,
    gcc_lag_speed,
    near_field,
    offset_spread_s,
    solve,
    solve_full,
)

__all__ = ["ContinuousEstimator", "MIN_CONSISTENCY", "FALLBACK_PFA"]

#: Least far-field consistency (docs/method.md section 7.1) of a located block's delays.
#: A source gives about 1 (a near one within its curvature, ~R / r); a diffuse field,
#: coherent at low frequencies, peaks every pair near lag 0, which fits no direction
#: (consistency near 0), and so do several sources of similar strength.
MIN_CONSISTENCY = 0.5

#: How the reason of a block that failed the detection test begins (the blocks the fallback
#: window is tried on; the other "no source" reasons -- silence, dead channels -- are not retried).
NO_COHERENT_SOURCE = "no coherent source"

#: The fallback window's test (``fallback_s``) runs at this fraction of ``pfa``, so that a
#: block's two chances together pass noise alone in at most 1.1 ``pfa`` of blocks.
FALLBACK_PFA = 0.1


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
        #: samples of the analysis window that ends each block (``integrate_s``)
        self.window_n = self.block_n if setup.o.integrate_s is None else max(
            self.block_n, int(round(setup.o.integrate_s * setup.fs)))
        #: samples of the longer window a block without a detected source is tried on (``fallback_s``)
        fb = setup.o.fallback_s
        self.fallback_n = 0 if fb is None else int(round(fb * setup.fs))
        if self.fallback_n <= self.window_n:
            self.fallback_n = 0
        self.next_block = 0
        self.skipped_nonfinite = 0
        self._plans: dict = {}
        self._lags: dict = {}
        self._thresholds: dict = {}
        #: rigid-sphere arrays: the model fit that replaces the free-field answer
        self.sphere = SphereRefiner(setup) if setup.o.geometry.is_rigid_sphere else None
        #: ``squelch_db``: a closed block is "no source" before its GCC (docs/method.md section 14.9)
        self.squelch = None if setup.o.squelch_db is None else BlockSquelch(setup, self.block_n)

    def drain(self, buf: SampleBuffer, final: bool) -> list[Estimate]:
        """Estimates of every block complete in ``buf`` (and of the last partial one when ``final``)."""
        blocks = []  # every block complete now: processed as one batch
        n_fed = buf.n_fed
        bn = self.block_n
        extra = self.window_n - bn  # integration: the window reaches back before the block
        keep = max(extra, self.fallback_n - bn)
        while self.next_block + bn <= n_fed or (final and self.next_block < n_fed):
            a = self.next_block
            b = min(a + bn, n_fed)
            if b - a >= max(16, bn // 4):
                w = max(0, a - extra)
                fw = max(0, b - self.fallback_n)
                longer = (buf.take(fw, b), fw) if self.fallback_n and fw < w else None
                blocks.append((buf.take(w, b), w, longer))
            self.next_block = a + bn
        out = self.batch(blocks) if blocks else []
        buf.trim(max(0, self.next_block - keep))
        return out

    def estimate(self, x: NDArray, start: int) -> Estimate:
        """One analysis block (a batch of one: :meth:`batch`; no fallback window)."""
        return self.batch([(x, start)])[0]

    def batch(self, blocks: list[tuple]) -> list[Estimate]:
        """Estimates of analysis blocks ``(samples, start)`` or ``(samples, start, longer)``, each on its own.

        ``longer``: None, or ``(samples, start)`` of the longer window a block in which
        the detection test finds no source is tried on (``fallback_s``).

        Every block goes through the same arithmetic as alone (health, band, GCC,
        fusion); only the solver runs once on the stacked delays of the blocks that
        reach it with the same sensors (its rows are independent), which saves the
        per-call overhead when a reader delivers many blocks at once.
        """
        setup = self.setup
        out: list[Estimate] = []
        pending: dict[bytes, list] = {}
        integrated: list[Estimate] = []
        for blk in blocks:
            r = self.delays(blk[0], blk[1])
            longer = blk[2] if len(blk) > 2 else None
            if longer is not None and r[1] is None and r[0].reason is not None \
                    and r[0].reason.startswith(NO_COHERENT_SOURCE):
                r2 = self.delays(longer[0], longer[1], pfa=self.setup.o.pfa * FALLBACK_PFA)
                if r2[1] is not None:
                    r = r2
                    integrated.append(r2[0])
            out.append(r[0])
            if r[1] is not None:
                est, use, delays, sigma, peak, at_bound, spec = r
                if int(use.sum()) >= 4:
                    pending.setdefault(use.tobytes(), []).append(r)
                else:
                    _finish(solve(setup, delays, use, sigma, est), peak, at_bound)
        for group in pending.values():
            use = group[0][1]
            d = np.stack([g[2] for g in group])
            sig = np.array([g[3] for g in group])
            method, sol = solve_full(setup, d, use, sig)
            near = near_field(setup, d, use, sig, method)
            for i, (est, _, _, _, peak, at_bound, spec) in enumerate(group):
                est = fill_full(est, method, sol, i, near)
                if self.sphere is not None:
                    est = self.sphere.refine(est, spec, use)
                _finish(est, peak, at_bound)
        for est in integrated:
            if est.status == "ok":
                est.flags = [*est.flags, "integrated"]
        return out

    def max_lags_s(self, use: NDArray) -> NDArray:
        """Geometric GCC lag bounds of the sensors ``use``, widened by their channel delay offsets
        (cached per sensor set)."""
        key = use.tobytes()
        b = self._lags.get(key)
        if b is None:
            s = self.setup
            b = dsp.pair_max_lags_s(s.pos[use], gcc_lag_speed(s), margin_s=2.0 / s.fs) + offset_spread_s(s, use)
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
            s = self.setup
            plan = dsp.gcc_plan(n, cols.shape[0], s.fs, max_lag_s=self.max_lags_s(use),
                                weighting=s.o.weighting, half_search=True, joint=True)
            p = self._plans[key] = (plan, cols)
        return p

    def threshold(self, n: int, use: NDArray, band: tuple[float, float], pfa: float | None = None) -> float:
        """The detection threshold of an n-sample block's mean GCC peak in ``band`` at false-alarm
        rate ``pfa`` (default the options'; cached)."""
        pfa = self.setup.o.pfa if pfa is None else pfa
        key = (n, use.tobytes(), round(band[0]), round(band[1]), pfa)
        t = self._thresholds.get(key)
        if t is None:
            s = self.setup
            if len(self._thresholds) > 4096:
                self._thresholds.clear()
            band = (max(0.0, key[2]), min(s.fs / 2, max(key[3], key[2] + 1)))
            # independent noise, plus what a diffuse field (reverberation) adds at lag 0
            pos = s.pos[use]
            pairs = dsp.channel_pairs(pos.shape[0])
            spacing = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
            t = self._thresholds[key] = dsp.peak_threshold(
                n, s.fs, band, self.max_lags_s(use) * s.fs, weighting=s.o.weighting, pfa=pfa,
            ) + dsp.diffuse_peak(band, spacing, s.o.speed_m_s, self.max_lags_s(use))
        return t

    def band(self, X: NDArray, nfft: int) -> tuple[float, float]:
        """The analysis band of a block from its GCC spectrum X (the option's band when given)."""
        s = self.setup
        if s.o.band_hz is not None:
            return s.o.band_hz
        return dsp.spectrum_band(X, s.fs, nfft, max_delay_s=s.transit_s)

    def delays(self, x: NDArray, start: int, pfa: float | None = None):
        """A block's estimate shell and, when it has a source, what the solver needs:
        ``(est, use, delays_s, sigma_s, mean peak, at_bound, spectra)`` (``use`` None: est is final;
        ``spectra``: the band's cross-spectra for a rigid-sphere array's fit, else None)."""
        s = self.setup
        fs = s.fs
        n = x.shape[0]
        est = Estimate(time_s=(start + n / 2) / fs, status="ok", kind="continuous",
                       method=s.o.method, samples=(start, start + n))
        none = (est, None, None, None, None, None, None)
        est.channels, bad, silent, use, why = assess_channels(s, x)
        if bad:
            self.skipped_nonfinite += 1
            est.status, est.reason = "bad_block", "non-finite samples (NaN or inf): block skipped"
            return none
        if silent:
            est.status, est.reason = "no_source", "silence: no signal on any channel"
            return none
        if why or (self.squelch is not None and (why := self.squelch.closed(x[:, use], start))):
            est.status, est.reason = "no_source", why
            return none
        if np.iscomplexobj(x):  # a radio capture: GCC on complex baseband, carrier phase (method.md section 14)
            return self._baseband_delays(est, x, use, s.o.pfa if pfa is None else pfa)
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
        # the detection test, on the pairs' values at the delays chosen jointly: at most their
        # own largest ones, for which the threshold holds (a diffuse field's peaks, scattered
        # over the lags, rarely line up into one set of channel delays)
        peak = float(np.mean(pd.peak))
        threshold = self.threshold(n, use, band, pfa)
        if not peak > threshold:
            est.status = "no_source"
            est.reason = (f"{NO_COHERENT_SOURCE} (mean GCC peak {peak:.3f}; noise or a diffuse field alone exceeds "
                          f"{threshold:.3f} in {s.o.pfa:g} of blocks)")
            return none
        d = pd.delays_s
        if np.isfinite(d).all():
            delays, residual = dsp.fuse_complete_pairs(d)
        else:
            fused = dsp.fuse_pair_delays(d)
            delays, residual = fused.delays_s, float(fused.residual_rms_s)
        sigma = gcc_channel_sigma_s(pd.peak, n, band, fs, residual, s.o.weighting)
        spec = None
        if self.sphere is not None:
            spec = plan.cross_spectra(y * plan.taper[:, None] if s.o.limiter else yt, band)
        return est, use, delays, sigma, peak, pd.at_bound, spec

    def baseband_plan(self, n: int, use: NDArray) -> tuple[dsp.BasebandGccPlan, NDArray]:
        """The complex-baseband GCC plan of an n-sample block on the sensors ``use`` (cached)."""
        key = ("baseband", n, use.tobytes())
        p = self._plans.get(key)
        if p is None:
            cols = np.flatnonzero(use)
            s = self.setup
            plan = dsp.baseband_gcc_plan(n, cols.shape[0], s.fs, max_lag_s=self.max_lags_s(use),
                                         weighting=s.o.weighting)
            p = self._plans[key] = (plan, cols)
        return p

    def _baseband_delays(self, est: Estimate, x: NDArray, use: NDArray, pfa: float):
        """:meth:`delays` for a complex-baseband block (docs/method.md section 14).

        Limiter (unit modulus for ``hard``: FM capture), the emitter's band from the
        two-sided spectrum, GCC on complex baseband (envelope delays) and its detection
        test; then, with the centre frequency known and every pair closer than half a
        wavelength, the carrier phase differences replace the envelope delays.
        """
        s = self.setup
        fs = s.fs
        n = x.shape[0]
        none = (est, None, None, None, None, None, None)
        plan, cols = self.baseband_plan(n, use)
        y = x[:, cols]
        if s.o.limiter:
            y = dsp.limit(y, s.o.limiter)
        X = plan.spectrum(y)
        band = s.o.band_hz if s.o.band_hz is not None else plan.band(X, s.o.signal_hz)
        pd = plan.pair_delays(X, band)
        peak = float(np.mean(pd.peak))
        # a complex block of n samples at fs has the degrees of freedom of a real one of 2n at 2 fs
        width = min(band[1] - band[0], fs)
        key = ("baseband", n, use.tobytes(), round(width), pfa)
        threshold = self._thresholds.get(key)
        if threshold is None:
            threshold = self._thresholds[key] = dsp.peak_threshold(
                2 * n, 2 * fs, (0.0, max(float(key[3]), 1.0)), self.max_lags_s(use) * 2 * fs,
                weighting=s.o.weighting, pfa=pfa)
        if not peak > threshold:
            est.status = "no_source"
            est.reason = (f"{NO_COHERENT_SOURCE} (mean GCC peak {peak:.3f}; noise alone exceeds {threshold:.3f} "
                          f"in {s.o.pfa:g} of blocks)")
            return none
        centre = s.o.center_hz
        phase_ok = False
        if centre is not None:
            cp = plan.carrier_phase(X, band, centre, s.o.signal_hz)
            spans = dsp.pair_max_lags_s(s.pos[use], s.o.speed_m_s) + offset_spread_s(s, use)
            half = 0.5 / cp.frequency_hz
            if float(np.max(spans)) < half:
                phase_ok = True
            else:
                wl = s.o.speed_m_s / cp.frequency_hz
                est.reason = (f"envelope (GCC) delays: the array spans {float(np.max(spans)) * s.o.speed_m_s:.3g} m, "
                              f"more than half a wavelength ({wl / 2:.3g} m at {cp.frequency_hz / 1e6:.6g} MHz), so "
                              "the carrier phase is ambiguous by whole cycles and their resolution is not done yet")
        if phase_ok:
            d = cp.delays_s
            delays, residual = _fuse(d)
            g = float(np.clip(np.mean(cp.coherence), 1e-3, 1.0 - 1e-9))
            var_phase = (1.0 - g * g) / (2.0 * cp.n_independent * g * g)  # per pair, rad^2
            sigma = max(float(np.sqrt(var_phase / 2.0)) / (2.0 * np.pi * cp.frequency_hz), residual, 1e-15)
            est.flags = [*est.flags, "carrier_phase"]
            return est, use, delays, sigma, peak, np.zeros(d.shape[0], dtype=bool), None
        d = pd.delays_s
        delays, residual = _fuse(d)
        w = band[1] - band[0]
        sigma = gcc_channel_sigma_s(pd.peak, n, (-w / 2, w / 2), fs, residual, s.o.weighting)
        return est, use, delays, sigma, peak, pd.at_bound, None


def _fuse(pair_delays_s: NDArray) -> tuple[NDArray, float]:
    """Per-channel delays and the fusion residual (s) of one block's pair delays."""
    if np.isfinite(pair_delays_s).all():
        return dsp.fuse_complete_pairs(pair_delays_s)
    fused = dsp.fuse_pair_delays(pair_delays_s)
    return fused.delays_s, float(fused.residual_rms_s)


def _finish(est: Estimate, peak: float, at_bound: NDArray) -> None:
    if est.status == "ok" and est.mode == "full" and est.consistency is not None \
            and est.consistency < MIN_CONSISTENCY:
        est.status = "no_source"
        est.reason = (f"the delays fit no single direction (far-field consistency {est.consistency:.2f}, "
                      "1 for one source): a diffuse field, or several sources")
        est.azimuth_deg = est.elevation_deg = est.range_m = None
        est.azimuth_std_deg = est.elevation_std_deg = None
        return
    if est.status == "ok":
        est.quality = min(1.0, peak) * consistency_factor(est)
        if np.any(at_bound):
            est.flags = [*est.flags, "delay_at_bound"]
