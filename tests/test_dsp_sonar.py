"""dsp.sonar: matched filter against a numpy reference, compressed widths against closed forms,
CFAR false-alarm rate and censoring, sub-sample peak times on exact fractional delays."""

import math

import numpy as np
import pytest
from scipy.signal import chirp

from tetraloc import dsp
from tetraloc.pipelines.simulate import fractional_delay

FS = 192_000.0


def lfm(T=0.002, f0=20_000.0, f1=60_000.0, window=None):
    t = np.arange(int(round(T * FS))) / FS
    x = chirp(t, f0, T, f1, phi=-90.0)
    return x * (np.hanning(t.size) if window == "hann" else 1.0)


def test_matched_filter_matches_numpy_correlation():
    # real part = plain cross-correlation / pulse energy; 1e-12: FFT round-off on unit-scale data
    rng = np.random.default_rng(0)
    p = lfm(window="hann")
    x = rng.standard_normal((3000, 2))
    z = dsp.matched_filter(x, p)
    for c in range(2):
        ref = np.correlate(np.concatenate([x[:, c], np.zeros(p.size)]), p, "valid")[:3000] / np.dot(p, p)
        err = np.max(np.abs(z[:, c].real - ref))
        assert err < 1e-12, err


def test_matched_filter_peak_is_echo_amplitude_at_echo_time():
    # an echo 0.3 * pulse starting at sample 1000.37: |z| peaks at 0.3 there (after refinement)
    p = lfm(window="hann")
    n = 4000
    x = np.zeros(n)
    x[: p.size] = p
    d = 1000.37
    y = 0.3 * fractional_delay(x, d)
    z = dsp.matched_filter(y[:, None], p)
    i = int(np.argmax(np.abs(z[:, 0])))
    pos, h = dsp.refine_peaks(z, [i], [0], center_cycles_per_sample=dsp.center_frequency_hz(p, FS) / FS)
    assert abs(pos[0] - d) < 1e-3, pos[0] - d
    assert abs(h[0] - 0.3) < 1e-4, h[0]


@pytest.mark.parametrize("frac", [0.0, 0.13, 0.25, 0.5, 0.77])
def test_refine_peaks_unbiased(frac):
    # TOL 2e-4 sample: the fine grid (1/32 sample) leaves the parabola a bias ~(1/32)^2 of the
    # raw-grid bias; the raw three-point parabola is off by ~1e-2 sample on this envelope
    p = lfm(0.001, 30_000.0, 70_000.0)
    x = np.zeros(3000)
    x[: p.size] = p
    d = 700.0 + frac
    z = dsp.matched_filter(fractional_delay(x, d)[:, None], p)
    i = int(np.argmax(np.abs(z[:, 0])))
    pos, _ = dsp.refine_peaks(z, [i], [0], center_cycles_per_sample=dsp.center_frequency_hz(p, FS) / FS)
    err = pos[0] - d
    e = np.abs(z[i - 1:i + 2, 0])
    para = i + 0.5 * (e[0] - e[2]) / (e[0] - 2 * e[1] + e[2]) - d
    assert abs(err) < 2e-4, f"refined error {err:.2e} sample (raw parabola {para:.2e})"


def test_compressed_width_closed_forms():
    # flat-spectrum LFM (rect window, time-bandwidth 80): 0.886 / B; TOL 5 % (Fresnel ripple)
    B = 40_000.0
    w = dsp.compressed_width_s(lfm(), FS)
    assert abs(w * B / 0.886 - 1) < 0.05, w * B
    # CW rectangle of length T: triangle autocorrelation envelope, -3 dB full width 2 (1 - 1/sqrt 2) T
    T = 0.001
    cw = np.sin(2 * np.pi * 30_000.0 * np.arange(int(T * FS)) / FS)
    w = dsp.compressed_width_s(cw, FS)
    want = 2 * (1 - 1 / math.sqrt(2)) * T
    assert abs(w / want - 1) < 0.02, (w, want)


def test_autocorrelation_envelope_is_one_at_zero_and_below_elsewhere():
    a = dsp.autocorrelation_envelope(lfm(window="hann"))
    assert a[0] == 1.0 and np.all(a[1:] < 1.0)


def test_cfar_false_alarm_rate_on_exponential_noise():
    # independent exponential cells: the measured rate is within 30 % of pfa (binomial sd ~4 %)
    rng = np.random.default_rng(1)
    pw = rng.exponential(1.0, (200_000, 2))
    pfa = 1e-2
    thr = dsp.cfar_threshold(pw, 16, 2, pfa=pfa)
    rate = float(np.mean(pw[20:-20] > thr[20:-20]))
    assert abs(rate / pfa - 1) < 0.3, rate


def test_cfar_censoring_finds_a_weak_echo_between_strong_ones():
    # two strong echoes in the training window raise plain CA's noise estimate above a weak echo
    rng = np.random.default_rng(2)
    pw = rng.exponential(1.0, 4000)
    pw[1950:1953] = 1e4
    pw[2050:2053] = 1e4
    pw[2000] = 300.0
    plain = dsp.cfar_threshold(pw, 64, 4, pfa=1e-5)
    cens = dsp.cfar_threshold(pw, 64, 4, pfa=1e-5, censor_passes=1)
    assert pw[2000] < plain[2000], plain[2000]
    assert pw[2000] > cens[2000], cens[2000]
    assert np.sum(pw > cens) == 7  # the six strong cells and the weak echo, no false alarm


def test_cfar_modes_and_blanked_training_cells():
    rng = np.random.default_rng(3)
    pw = rng.exponential(1.0, 1000)
    pw[:100] = 1e6  # a blast, blanked
    valid = np.arange(1000) >= 100
    for mode in dsp.CFAR_MODES:
        thr = dsp.cfar_threshold(pw, 32, 2, pfa=1e-4, mode=mode, valid=valid)
        assert np.all(np.isfinite(thr[100:])) and np.max(thr[100:140]) < 100.0, mode
        assert np.all(np.isinf(thr[:60]))  # no training cell within reach: never a detection


@pytest.mark.parametrize(
    "kwargs, msg",
    [({"mode": "xx"}, "unknown CFAR mode"), ({"pfa": 0.0}, "pfa must be"), ({"n_train": 0}, "n_train")],
)
def test_cfar_bad_arguments(kwargs, msg):
    args = {"n_train": 8, "n_guard": 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=msg):
        dsp.cfar_threshold(np.ones(100), **args)


def test_matched_filter_bad_input():
    with pytest.raises(ValueError, match="all zeros"):
        dsp.MatchedFilter(np.zeros(10), 100)
    mf = dsp.MatchedFilter(np.ones(10), 100)
    with pytest.raises(ValueError, match="made for 100"):
        mf(np.zeros((99, 1)))
