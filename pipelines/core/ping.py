"""The ping estimator: pulses detected on an energy envelope, one estimate per pulse.

Pulses are detected (energy detector with hold-off, its state carried from
frame to frame), each is gated on its first arrival (paper Section 7.1: later
multipath falls outside the gate) and gives one estimate. Narrowband pulses (a
pinger's tone burst) use the carrier phase on the leading edge with the
whole-cycle ambiguity resolved (:mod:`.pinger`); broadband pulses use GCC on
the gate.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from tetraloc import dsp

from .buffer import SampleBuffer
from .options import Estimate
from .pinger import PingerPhase
from .shared import (
    CoreSetup,
    SphereRefiner,
    assess_channels,
    condition,
    consistency_factor,
    gcc_channel_sigma_s,
    gcc_lag_speed,
    hann,
    offset_spread_s,
    solve,
)

__all__ = ["PingEstimator", "PING_THRESHOLD_DB", "segment_band"]

#: Detection threshold of the energy detector, dB over the noise floor.
PING_THRESHOLD_DB = 12.0
#: Ping detector: envelope block length (s), longest trace-back from the detection to
#: the onset (blocks of the envelope), noise-floor time constant (s), and the percentile
#: of the first frame's envelope taken as the starting noise floor.
_ENV_BLOCK_S = 2.5e-4
_MAX_BACK_BLOCKS = 8
_DET_NOISE_TAU_S = 0.05
_DET_NOISE_PERCENTILE = 25.0


def segment_band(setup: CoreSetup, x: NDArray) -> tuple[float, float]:
    """The band of a segment x (n, M): ``dsp.spectrum_band`` of its Hann-windowed
    spectrum, the 30 dB rule only: a pulse's segment holds its reverberation, which is
    coherent mostly at low frequencies, so a coherence rule would narrow the band to
    them and lose the high frequencies that carry the delay. The option's band when
    given."""
    if setup.o.band_hz is not None:
        return setup.o.band_hz
    n = x.shape[0]
    nfft = sfft.next_fast_len(n, real=True)  # the raw length may have a large prime factor
    X = sfft.rfft(x * hann(n)[:, None], nfft, axis=0)
    return dsp.spectrum_band(X, setup.fs, nfft, max_delay_s=setup.transit_s, coherent=False)


class PingEstimator:
    """Frames of the input scanned for pulses; each pulse located on its own.

    Parameters
    ----------
    setup : CoreSetup

    Attributes
    ----------
    onsets : list of int
        Absolute sample indices of the pulses found.
    period_s : float or None
        The repetition period (the option's, or found from the first pulses).
    """

    kind = "ping"

    def __init__(self, setup: CoreSetup):
        self.setup = setup
        fs = setup.fs
        self.skipped_nonfinite = 0
        # a decimated energy envelope (blocks of env_n samples, cut at absolute multiples
        # of env_n) feeds a detector whose state carries over from frame to frame
        self.env_n = max(1, int(round(_ENV_BLOCK_S * fs)))
        frame_n = max(int(round(0.5 * fs)), 8 * int(math.ceil(setup.transit_s * fs)))
        self.frame_n = self.env_n * int(math.ceil(frame_n / self.env_n))
        self.head_n = int(round(0.06 * fs))  # detector warm-up before each frame
        self.tail_n = int(round(0.03 * fs)) + int(math.ceil(setup.transit_s * fs))
        self.next_frame = 0
        self.last_onset = -(10**18)
        # the envelope's blocks as the samples arrive, while they are still in cache (a frame
        # is 0.5 s; computed at the frame, its samples had left the cache): blocks
        # env_b0, env_b0 + 1, ... of env_n samples
        self._env = np.empty(0)
        self._env_b0 = 0
        self.period_s = setup.o.period_s
        self.onsets: list[int] = []
        self.noise_power: float | None = None  # detector's noise floor (block energy)
        self._rearm_block = 0  # absolute envelope block from which the detector is armed
        self._det_band: tuple[float, float] | None = setup.o.band_hz
        self.pinger = PingerPhase(setup, PING_THRESHOLD_DB)
        #: rigid-sphere arrays: broadband pulses are fitted to the sphere's transfer on the gate
        self.sphere = SphereRefiner(setup) if setup.o.geometry.is_rigid_sphere else None

    def drain(self, buf: SampleBuffer, final: bool) -> list[Estimate]:
        """Estimates of the pulses in every frame complete in ``buf`` (all of it when ``final``)."""
        out: list[Estimate] = []
        self._extend_envelope(buf)
        while self.next_frame + self.frame_n + self.tail_n <= buf.n_fed or (
            final and self.next_frame < buf.n_fed
        ):
            out.extend(self.frame(buf, self.next_frame))
            self.next_frame += self.frame_n
        buf.trim(max(0, self.next_frame - self.head_n))
        return out

    def _extend_envelope(self, buf: SampleBuffer) -> None:
        """The envelope of the blocks completed since the last call (and none the buffer no longer holds)."""
        L = self.env_n
        lo = -(-buf.start // L)  # the buffer's first whole block
        hi = buf.n_fed // L
        first = self._env_b0 + self._env.shape[0]
        if first < lo:
            self._env, self._env_b0, first = np.empty(0), lo, lo
        drop = max(0, lo - self._env_b0)
        self._env_b0 += drop
        self._env = self._env[drop:]
        if hi > first:
            self._env = np.concatenate((self._env, dsp.block_energy(buf.take(first * L, hi * L), L)))

    def frame(self, buf: SampleBuffer, frame_start: int) -> list[Estimate]:
        """Scan the envelope blocks of one frame with the detector; locate the pulses found.

        The detector runs on a decimated energy envelope (:func:`dsp.block_energy`,
        blocks of ``env_n`` samples at absolute multiples of ``env_n``); its noise
        floor and re-arm time carry over from frame to frame, so a frame's start is
        not a new start (the reverberation of the previous pulse does not fire it,
        and its hold-off is not forgotten). Full-rate processing runs only around
        the onsets found.
        """
        fs = self.setup.fs
        L = self.env_n
        fb0 = frame_start // L  # first block of the frame (frame_start is a multiple of L)
        n_blocks = self.frame_n // L
        back = _MAX_BACK_BLOCKS + 1
        e0 = max(fb0 - back, buf.start // L + (1 if buf.start % L else 0))
        e1 = min(fb0 + n_blocks + 1, buf.n_fed // L)  # one block of look-ahead for the median
        if e1 <= fb0:
            return []
        env = self._env[e0 - self._env_b0:e1 - self._env_b0]  # :meth:`_extend_envelope`'s
        period_b = int(round(self.period_s * fs / L)) if self.period_s else 0
        holdoff = 0.8 * self.period_s if self.period_s else 0.05
        det = dsp.detect_block_onsets(
            env, fs, L, start=fb0 - e0, stop=min(fb0 + n_blocks, e1) - e0, threshold_db=PING_THRESHOLD_DB,
            noise_tau_s=_DET_NOISE_TAU_S, hold_blocks=max(1, int(round(0.05 * fs / L))),
            period_blocks=period_b, guard_blocks=int(round(0.1 * period_b)), max_back_blocks=_MAX_BACK_BLOCKS,
            noise_power=self.noise_power, rearm_block=self._rearm_block - e0,
            noise_percentile=_DET_NOISE_PERCENTILE)
        self.noise_power = det.noise_power
        self._rearm_block = det.rearm_block + e0
        out = []
        for jb in det.onsets.tolist():
            o_abs = (jb + e0) * L
            if o_abs - self.last_onset < holdoff * fs:
                continue
            self.last_onset = o_abs
            self.onsets.append(o_abs)
            if self.period_s is None and len(self.onsets) >= 3:
                d = np.diff(self.onsets[-5:]) / fs
                if np.ptp(d) < 0.1 * np.median(d):
                    self.period_s = float(np.median(d))
            if self._det_band is None:  # once per capture, from the first frame with a pulse
                self._det_band = self.frame_band(buf, frame_start)
            out.append(self.ping(buf, o_abs, self._det_band))
        return out

    def frame_band(self, buf: SampleBuffer, frame_start: int) -> tuple[float, float]:
        """The band of the frame's samples (:func:`segment_band`, non-finite samples as 0)."""
        s = self.setup
        a = max(0, frame_start - self.head_n)
        x = buf.take(a, min(frame_start + self.frame_n + self.tail_n, buf.n_fed))[:, s.available]
        if not np.all(np.isfinite(x)):
            x = np.where(np.isfinite(x), x, 0.0)
        return segment_band(s, dsp.remove_dc(x)) if x.shape[0] > 64 else (0.0, s.fs / 2)

    def ping(self, buf: SampleBuffer, onset: int, band: tuple[float, float]) -> Estimate:
        """The estimate of the pulse whose onset is at absolute sample ``onset``."""
        s = self.setup
        fs = s.fs
        pre = int(round(2e-3 * fs))
        post = int(round(6e-3 * fs)) + int(math.ceil(s.transit_s * fs))
        a = max(buf.start, onset - pre)
        seg = buf.take(a, onset + post)
        est = Estimate(time_s=onset / fs, status="ok", kind="ping", method=s.o.method,
                       samples=(a, a + seg.shape[0]))
        est.channels, bad, _, use, why = assess_channels(s, seg)
        if bad:
            self.skipped_nonfinite += 1
            est.status, est.reason = "bad_block", "non-finite samples (NaN or inf) in the ping: skipped"
            return est
        if why:
            est.status, est.reason = "no_source", why
            return est
        # DC from the samples before the onset: the mean of the whole segment holds the
        # pulse's low-frequency content, and subtracting it would leave a step before the
        # onset that a short segment's high-pass cannot remove (it raises the noise level
        # the first-arrival gate is set from)
        n_pre = onset - a
        x = seg[:, use] - (seg[:n_pre, use].mean(axis=0) if n_pre >= 16 else seg[:, use].mean(axis=0))
        pos = s.pos[use]
        c = s.o.speed_m_s
        carrier = s.o.carrier_hz
        if carrier is None:
            carrier = narrowband_carrier(x[pre:], fs)
        if carrier:
            return self.pinger.locate(x, a, carrier, use, est)
        # broadband pulse: GCC on the gate opened by the first arrival
        c = gcc_lag_speed(s)  # (c sets only the lag bounds from here on)
        # a high-pass edge far below the segment's reciprocal length rings for longer than the
        # segment: the zero-phase filter would spread the pulse's edge back over the samples
        # before it, where the gate reads the noise level
        band = (max(band[0], _LOW_EDGE_CYCLES * fs / max(1, x.shape[0])), band[1])
        y = condition(s, x, band, dc=False)
        bb_window = s.o.edge_window_s if s.o.broadband_window_s is None else s.o.broadband_window_s
        # first-arrival level from the noise before the onset (the detector's pre-time), not
        # from a percentile of the whole segment: a long pulse (or its reverberation) fills
        # more than 75 % of the segment, and a percentile inside the pulse opens the gate late
        env = dsp.energy_envelope(y, fs, smooth_s=2e-4, combine=False)
        quiet = env[: max(8, onset - a - int(round(2e-4 * fs)))]
        level = np.maximum(np.median(quiet, axis=0), np.finfo(np.float64).tiny) * 10.0 ** (
            PING_THRESHOLD_DB / 10.0)
        spread = offset_spread_s(s, use)  # channel delay offsets widen the gate and the lag bounds
        gt = dsp.gate(y, fs, s.transit_s + float(np.max(spread)), margin_s=2.0 / fs, window_s=bb_window,
                      pre_s=5e-4, level=level)
        if gt is None:
            est.status, est.reason = "no_source", "no first arrival found in the ping"
            return est
        z = gt.apply(y)
        est.time_s = (a + gt.first_sample) / fs
        pd = dsp.pair_delays(z, fs, max_lag_s=dsp.pair_max_lags_s(pos, c, margin_s=2.0 / fs) + spread,
                             weighting=s.o.weighting, band_hz=band)
        fused = dsp.fuse_pair_delays(pd.delays_s)
        n_win = z.shape[0]
        if _ALIGN_BROADBAND:
            pd, fused, n_win = _aligned_pass(y, gt, fused.delays_s, fs, bb_window, pos, c,
                                             s.o.weighting, band, spread)
        sigma = gcc_channel_sigma_s(pd.peak, n_win, band, fs, float(fused.residual_rms_s), s.o.weighting)
        est = solve(s, fused.delays_s, use, sigma, est)
        if self.sphere is not None and int(use.sum()) >= 4:
            # the whole gate on every channel (the first arrival's window): the model holds on a
            # common time window; its own length, untapered (the gate starts and ends in noise)
            est = self.sphere.refine(est, dsp.cross_spectra(z, fs, band_hz=band, taper=0.0), use)
        if est.status == "ok":
            est.quality = min(1.0, float(np.mean(pd.peak))) * consistency_factor(est)
        return est


_ALIGN_BROADBAND = True
#: Broadband pulses: the high-pass edge is raised to this many cycles per segment (see PingEstimator.ping).
_LOW_EDGE_CYCLES = 2.0


def _aligned_pass(y, gt, coarse_s, fs, window_s, pos, c, weighting, band, spread_s=0.0):
    """Second GCC pass on per-channel windows that start at each channel's own arrival.

    The gate's common window holds a different part of the pulse on each channel
    (they receive it up to the transit time apart): the parts that are not shared
    act as noise on the correlation, and the earliest channel's window stays open
    for the whole transit after its arrival, letting in reflections that the
    others exclude. Shifting each channel's window by its (whole-sample) coarse
    delay makes the windows hold the same part of the pulse, each from just before
    its own direct arrival to ``window_s`` after it; GCC of the aligned windows
    gives the remaining sub-sample delays.
    """
    d = np.round((coarse_s - np.min(coarse_s)) * fs).astype(np.int64)
    pre = gt.first_sample - gt.start
    n_win = int(math.ceil(pre + window_s * fs + 2.0)) + 1
    s0 = gt.start
    m = y.shape[1]
    stop = min(y.shape[0], s0 + int(d.max()) + n_win)
    n_win = stop - s0 - int(d.max())
    if n_win < 16:
        pd = dsp.pair_delays(gt.apply(y), fs,
                             max_lag_s=dsp.pair_max_lags_s(pos, c, margin_s=2.0 / fs) + spread_s,
                             weighting=weighting, band_hz=band)
        return pd, dsp.fuse_pair_delays(pd.delays_s), gt.stop - gt.start
    w = np.empty((n_win, m))
    for k in range(m):
        w[:, k] = y[s0 + d[k]: s0 + d[k] + n_win, k]
    pd = dsp.pair_delays(w, fs, max_lag_s=3.0 / fs, weighting=weighting, band_hz=band)
    pr = dsp.channel_pairs(m)
    total = pd.delays_s + (d[pr[:, 0]] - d[pr[:, 1]]) / fs
    pd = dsp.PairDelays(total, pd.peak, pd.at_bound, pd.pairs, pd.weighting)
    return pd, dsp.fuse_pair_delays(total), n_win


def narrowband_carrier(x: NDArray, fs: float) -> float:
    """The carrier of a tone burst, or 0.0 when the pulse is broadband.

    Narrowband: at least 80 % of the pulse's energy within +-10 % of the
    frequency of the spectral peak.
    """
    n = min(x.shape[0], int(round(5e-3 * fs)))
    if n < 32:
        return 0.0
    seg = (x[:n] * hann(n)[:, None]).T  # the channels as rows: each transform and its power contiguous
    nf = 1 << int(math.ceil(math.log2(4 * n)))
    # the power summed over the channels as re^2 + im^2 of the rows (numpy's |X|**2 summed along
    # the short axis took 60 us a ping, this 13; the same to round-off)
    q = sfft.rfft(seg, nf, axis=1).view(np.float64)
    q = q * q
    q = q.sum(axis=0)
    p = q[0::2] + q[1::2]
    f, low = _rfft_grid(nf, float(fs))
    p[low] = 0
    k = int(np.argmax(p))
    f0 = float(f[k])
    if f0 <= 0:
        return 0.0
    near = np.abs(f - f0) <= 0.1 * f0
    return f0 if p[near].sum() >= 0.8 * p.sum() else 0.0


@functools.lru_cache(maxsize=8)
def _rfft_grid(nf: int, fs: float) -> tuple[NDArray, NDArray]:
    """The bin frequencies of an nf-point rfft at fs (Hz) and the mask of those below 20 Hz (read-only)."""
    f = np.fft.rfftfreq(nf, 1 / fs)
    low = f < 20
    f.flags.writeable = False
    low.flags.writeable = False
    return f, low
