"""Tone bursts (pingers): carrier phase on the echo-free part of each pulse.

The pair delays come from the carrier phase (``dsp.pinger_delays``), the
whole-cycle ambiguity resolved with the leading-edge timing and a prior on
the far-field consistency learnt from earlier unambiguous pings
(:meth:`PingerPhase.cycle_prior`); with ``edge_adaptive`` the window runs from
the first arrival until the channels' carrier phases change (an echo arrives,
or the pulse ends), found by a chi-square test (:data:`ECHO_CHI2`).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from tetraloc import dsp

from .options import Estimate
from .shared import CoreSetup, SphereRefiner, solve

__all__ = ["PingerPhase", "ECHO_CHI2"]

#: Pinger whole-cycle prior (:meth:`PingerPhase.cycle_prior`): unambiguous pings needed, pings
#: kept, and the tolerance on the far-field consistency (loosest: dsp's default).
_CYCLE_PRIOR_MIN = 5
_CYCLE_PRIOR_PINGS = 32
_CYCLE_PRIOR_SIGMA_MIN = 0.01
_CYCLE_PRIOR_SIGMA_MAX = 0.05
#: Pinger baseband bandwidth (two-sided) as a fraction of the carrier.
_PINGER_BW_FRACTION = 0.4
#: Pinger gate: time before the first arrival and extra open time after the transit, seconds.
_PINGER_PRE_S = 1e-4
_PINGER_MARGIN_S = 5e-5
#: Echo test: a change of the channels' carrier phases is declared when the chi-square
#: statistic (M - 1 = 3 degrees of freedom) of the best split exceeds this. Under no
#: echo the statistic's maximum over the ~100 splits of a ping stays below it in about
#: 99 % of pulses; an echo that shifts the phases by a few noise standard deviations
#: (the size at which it starts to bias the direction) exceeds it.
ECHO_CHI2 = 30.0
#: Chunks dropped before a detected echo (its leading edge rises gradually).
_ECHO_BACKOFF_CHUNKS = 2


class PingerPhase:
    """Estimates of tone-burst pings, and the whole-cycle prior they build up.

    Parameters
    ----------
    setup : CoreSetup
    threshold_db : float
        The ping detector's threshold, dB over the noise (the pulse's edge in
        ``dsp.pinger_delays``).
    """

    def __init__(self, setup: CoreSetup, threshold_db: float):
        self.setup = setup
        self.threshold_db = threshold_db
        # the far-field consistency of unambiguous pings, per sensor set (cycle_prior)
        self._q_hist: dict[bytes, list[float]] = {}
        #: rigid-sphere arrays: the direction fitted to the sphere's transfer on the echo-free window
        self.sphere = SphereRefiner(setup) if setup.o.geometry.is_rigid_sphere else None

    def locate(self, x: NDArray, a: int, carrier: float, use: NDArray, est: Estimate) -> Estimate:
        """A tone burst: carrier phase on the echo-free part of the pulse, with whole cycles resolved."""
        setup = self.setup
        fs = setup.fs
        pos = setup.pos[use]
        c = setup.o.speed_m_s
        bw = _PINGER_BW_FRACTION * carrier
        q_ref, q_sigma = self.cycle_prior(use)
        try:
            # the gate on the first arrival and the baseband, once: the echo-free window is
            # chosen on the same baseband and the delays measured on it
            win_s, thr_db = setup.o.edge_window_s, self.threshold_db
            if setup.o.edge_adaptive:
                start, stop, bb = dsp.pinger_gate(x, fs, carrier, pos, c, bandwidth_hz=bw, window_s=win_s,
                                                  margin_s=_PINGER_MARGIN_S, pre_s=_PINGER_PRE_S,
                                                  threshold_db=thr_db, consistency_ref=q_ref,
                                                  consistency_sigma=q_sigma)
                p_noise, s0 = _baseband_noise(bb, start, fs, bw)
                first = start + _PINGER_PRE_S * fs
                open_end = int(math.ceil(first + (setup.transit_s + _PINGER_MARGIN_S) * fs)) + 1
                stop = _echo_free_stop(bb, start, min(open_end, bb.shape[0]), s0,
                                       max(4, int(round(fs / bw))))
                pdl = dsp.pinger_delays(x, fs, carrier, pos, c, bandwidth_hz=bw, window=(start, stop),
                                        consistency_ref=q_ref, consistency_sigma=q_sigma, baseband=bb)
            else:  # the fixed leading-edge window pinger_delays finds (its checks and errors first)
                pdl = dsp.pinger_delays(x, fs, carrier, pos, c, bandwidth_hz=bw, window_s=win_s,
                                        margin_s=_PINGER_MARGIN_S, pre_s=_PINGER_PRE_S, threshold_db=thr_db,
                                        consistency_ref=q_ref, consistency_sigma=q_sigma)
                bb = dsp.baseband(x, fs, carrier, bw)
                start, stop = pdl.start, pdl.stop
                p_noise, s0 = _baseband_noise(bb, start, fs, bw)
        except ValueError as exc:
            est.status, est.reason = "no_source", f"ping not usable: {exc}"
            return est
        # first-order carrier-phase noise of each channel over the window (module notes)
        n_w = pdl.stop - pdl.start
        energy = np.maximum(pdl.gate_energy - n_w * p_noise, 1e-300)
        var_phase = s0 / (2.0 * energy) * (1.0 + n_w * p_noise / energy)
        sigma_model = math.sqrt(float(np.mean(var_phase))) / (2.0 * math.pi * pdl.carrier_hz)
        sigma = max(sigma_model, float(pdl.residual_rms_s), 1e-6 / fs)
        est.time_s = (a + pdl.start) / fs
        est = solve(setup, pdl.delays_s, use, sigma, est)
        if self.sphere is not None and int(use.sum()) >= 4 and est.status == "ok":
            # the carrier's band on the echo-free window, every channel on the same window (the
            # sphere's phases and levels at the carrier are the model; the free-field carrier-phase
            # solve, biased by the sphere's longer delays, is the start)
            z = x[start:stop]
            lo, hi = max(0.0, pdl.carrier_hz - bw), min(fs / 2, pdl.carrier_hz + bw)
            if z.shape[0] >= 8:
                est = self.sphere.refine(est, dsp.cross_spectra(z, fs, band_hz=(lo, hi), taper=0.0), use)
        if est.status == "ok":
            r = pdl.resolution
            margin = r.runner_up_cost - r.cost
            q = float(np.mean(pdl.coherence))
            if math.isfinite(margin) and margin < 4.0:
                est.flags = [*est.flags, "cycle_ambiguous"]
                q *= max(0.0, margin / 4.0)
            elif math.isfinite(r.consistency):
                hist = self._q_hist.setdefault(use.tobytes(), [])
                hist.append(r.consistency)
                del hist[:-_CYCLE_PRIOR_PINGS]
            est.quality = max(0.0, min(1.0, q))
        return est

    def cycle_prior(self, use: NDArray) -> tuple[float, float]:
        """(expected consistency, its tolerance) for the whole-cycle choice of the next ping.

        Until :data:`_CYCLE_PRIOR_MIN` unambiguous pings have been seen with these
        sensors: 1 and dsp's loose default (0.05: speed, array-scale and position
        errors unknown). Then the median consistency of the last
        :data:`_CYCLE_PRIOR_PINGS` of them -- a speed of sound 2 % off moves every
        ping's consistency by 2 % -- and 4 robust standard deviations of their spread,
        at least :data:`_CYCLE_PRIOR_SIGMA_MIN`: wrong cycles that the envelope timing
        favours at low SNR are then held to what this array and water really give.
        """
        hist = self._q_hist.get(use.tobytes())
        if hist is None or len(hist) < _CYCLE_PRIOR_MIN:
            return 1.0, _CYCLE_PRIOR_SIGMA_MAX
        ref = _median(hist)
        spread = 1.4826 * _median([abs(v - ref) for v in hist])
        return ref, min(_CYCLE_PRIOR_SIGMA_MAX, max(_CYCLE_PRIOR_SIGMA_MIN, 4.0 * spread))


def _median(values: list[float]) -> float:
    """``float(numpy.median(values))`` of a few finite floats, by sorting (the same value: the middle one,
    or the two middle ones' sum halved; numpy's call costs ~15 us, on every ping)."""
    v = sorted(values)
    h = len(v) // 2
    return v[h] if len(v) % 2 else (v[h - 1] + v[h]) / 2.0


@functools.lru_cache(maxsize=32)
def _lowpass_power_gain(fs: float, bw: float, order: int = 4) -> float:
    """Sum of the squared impulse response of ``dsp.baseband``'s zero-phase low-pass.

    The baseband noise power is ``S0`` times this, ``S0`` the noise level at the
    carrier (what a sum over many samples sees), for white noise near the carrier.
    """
    from scipy import signal as ss

    sos = ss.butter(order, bw / 2, btype="lowpass", fs=fs, output="sos")
    f, h = ss.sosfreqz(sos, worN=1 << 15, fs=fs)
    return float(2.0 / fs * np.trapezoid(np.abs(h) ** 4, f))


def _baseband_noise(bb: NDArray, start: int, fs: float, bw: float) -> tuple[NDArray, NDArray]:
    """Per-channel baseband noise power and its level ``S0`` near the carrier.

    From the samples before the gate (the detector gives 2 ms of them), else the
    quietest quarter of the segment. ``|b|^2`` of complex Gaussian noise is
    exponential: mean = median / ln 2.
    """
    guard = int(round(2.0 * fs / bw))  # the low-pass's response to the pulse's edge
    pre = bb[: max(0, start - guard)]
    pw = np.abs(pre if pre.shape[0] >= 32 else bb) ** 2
    if pre.shape[0] >= 32:
        p = _median0(pw) / math.log(2.0)
    else:
        p = np.percentile(pw, 25.0, axis=0) / math.log(4.0 / 3.0)
    p = np.maximum(p, 1e-300)
    return p, p / _lowpass_power_gain(float(fs), float(bw))


def _median0(a: NDArray) -> NDArray:
    """``numpy.median(a, axis=0)`` of a 2-D float array, the same values from one partition
    (the middle order statistic, or the mean of the two middle ones); NaN: numpy's."""
    n = a.shape[0]
    h = n // 2
    if n < 2:
        return np.median(a, axis=0)
    part = np.partition(a, (h - 1, h) if n % 2 == 0 else h, axis=0)
    if np.isnan(part[h:]).any():  # NaN sorts last: numpy gives NaN there
        return np.median(a, axis=0)
    return (part[h - 1] + part[h]) / 2.0 if n % 2 == 0 else part[h]


def _echo_free_stop(bb: NDArray, start: int, open_end: int, s0: NDArray, chunk: int) -> int:
    """End of the part of a ping where every channel's carrier phase stays constant
    (:func:`tetraloc.dsp.echo_free_stop` with :data:`ECHO_CHI2` and :data:`_ECHO_BACKOFF_CHUNKS`)."""
    return dsp.echo_free_stop(bb, start, open_end, s0, chunk, chi2=ECHO_CHI2, backoff_chunks=_ECHO_BACKOFF_CHUNKS)
