"""The detection test's false-alarm rate, derived (dsp.peak_threshold), against noise-only blocks.

Independent white noise on four channels, 0.1 s blocks at 48 kHz, GCC through the
same plan the continuous estimator uses, for bands from 200 Hz to 20 kHz wide at
low and high centre frequencies and both whitening weightings. The stated rate must
hold: the measured fraction of blocks over the threshold stays within
:data:`RATE_FACTOR` of the nominal one or below it (the derivation errs on the safe
side where upcrossings come in runs, see the module notes).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import fft as sfft

from tetraloc import dsp, solver
from tetraloc.errors import InputError

FS = 48_000.0
N = 4800
PFA = 0.02
BLOCKS = 600
#: The measured rate may exceed the nominal by this factor (the derivation's few-crossings
#: approximation; 600 blocks at 2 % also give a binomial spread of about +-25 %).
RATE_FACTOR = 1.8


def _noise_peaks(band, weighting, seed):
    g = solver.regular_tetrahedron(0.1)
    lags = dsp.pair_max_lags_s(g.centred_m, 343.0, margin_s=2.0 / FS)
    plan = dsp.gcc_plan(N, 4, FS, max_lag_s=lags, weighting=weighting, half_search=True)
    rng = np.random.default_rng(seed)
    cols = np.arange(4)
    stats = np.empty(BLOCKS)
    for i in range(BLOCKS):
        _, yt = plan.demean_taper(rng.standard_normal((N, 4)), cols)
        stats[i] = np.mean(plan.pair_delays(sfft.rfft(yt, plan.nfft, axis=0), band).peak)
    return stats, lags * FS


@pytest.mark.parametrize("weighting", ["scot", "phat"])
@pytest.mark.parametrize("band", [(300.0, 800.0), (1000.0, 1200.0), (300.0, 3000.0), (5000.0, 6000.0),
                                  (100.0, 20_000.0)])
def test_false_alarm_rate_holds_for_every_band_width(band, weighting):
    stats, lags = _noise_peaks(band, weighting, seed=int(band[0] + band[1]))
    thr = dsp.peak_threshold(N, FS, band, lags, weighting=weighting, pfa=PFA)
    rate = float(np.mean(stats > thr))
    assert rate <= RATE_FACTOR * PFA, f"{weighting} {band}: measured {rate:.4f} over {thr:.3f}, nominal {PFA}"
    # and the tail function agrees with the threshold it inverts
    assert dsp.peak_false_alarm(thr, N, FS, band, lags, weighting=weighting) == pytest.approx(PFA, rel=0.05)


def test_a_weak_source_passes_where_noise_does_not():
    # a source whose channels are coherent at ~0.3 over a narrow band: 4x the old rule's
    # noise level would have needed a peak above 1 (impossible); the derived threshold is ~0.3
    band = (300.0, 800.0)
    lags = np.full(6, 16.0)
    thr = dsp.peak_threshold(N, FS, band, lags, weighting="scot", pfa=1e-3)
    assert 0.15 < thr < 0.35, thr


def test_bad_arguments_say_what_is_wrong():
    with pytest.raises(InputError, match="pfa must be a false-alarm probability"):
        dsp.peak_threshold(N, FS, (100.0, 1000.0), [16.0] * 6, pfa=0.7)
    with pytest.raises(InputError, match="band_hz must satisfy"):
        dsp.peak_threshold(N, FS, (1000.0, 100.0), [16.0] * 6)
    with pytest.raises(InputError, match="weighting must be one of"):
        dsp.peak_threshold(N, FS, (100.0, 1000.0), [16.0] * 6, weighting="fancy")
    with pytest.raises(InputError, match="max_lag_samples"):
        dsp.peak_threshold(N, FS, (100.0, 1000.0), [np.nan] * 6)


def test_diffuse_peak_is_the_band_average_of_the_diffuse_coherence():
    # reference: the cross-correlation of the coherence sin(kd) / (kd) integrated numerically
    d, c = 0.1, 343.0
    for band in [(100.0, 1000.0), (100.0, 20_000.0), (3000.0, 12_000.0)]:
        f = np.linspace(*band, 200_001)
        coh = np.sinc(2.0 * f * d / c)  # numpy's sinc(x) = sin(pi x) / (pi x)
        lags = np.linspace(0.0, 1.05 * d / c, 65)
        r = [np.trapezoid(coh * np.cos(2.0 * np.pi * f * t), f) / (band[1] - band[0]) for t in lags]
        assert dsp.diffuse_peak(band, [d] * 6, c) == pytest.approx(max(0.0, max(r)), abs=1e-6)
    with pytest.raises(InputError, match="distances_m"):
        dsp.diffuse_peak((100.0, 1000.0), [0.0] * 6, c)
