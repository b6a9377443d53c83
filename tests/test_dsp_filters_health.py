"""Conditioning (DC, band-pass) and channel health figures."""

from __future__ import annotations

import numpy as np
import pytest
from dsp_signals import bandlimited_noise, fractional_delay_copies

from tetraloc import dsp

FS = 48_000.0


def test_remove_dc():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1000, 3)) + np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(dsp.remove_dc(x).mean(axis=0), 0.0, atol=1e-12)
    x[::50] += 100.0  # impulses: the median is hardly moved
    assert np.all(np.abs(np.median(dsp.remove_dc(x, method="median"), axis=0)) < 1e-12)


def test_zero_phase_bandpass_passes_the_band_without_delay():
    t = np.arange(9600) / FS
    x = np.stack([np.sin(2 * np.pi * 3000 * t), np.sin(2 * np.pi * 50 * t)], axis=1)
    y = dsp.bandpass(x, FS, 1000.0, 8000.0)
    mid = slice(2000, 7600)
    # in band: unchanged in amplitude and phase (zero-phase Butterworth squared: |H| ~ 1)
    np.testing.assert_allclose(y[mid, 0], x[mid, 0], atol=2e-3)
    assert np.max(np.abs(y[mid, 1])) < 1e-3  # 50 Hz removed


def test_identical_filtering_keeps_the_delay_between_channels():
    s = bandlimited_noise(8192, FS, 200.0, 15_000.0, seed=1)
    x = fractional_delay_copies(s, np.array([0.0, 2.35]), 4096, 1024)
    for zp in (True, False):
        y = dsp.bandpass(x, FS, 500.0, 10_000.0, zero_phase=zp)
        d = dsp.pair_delays(y, FS, max_lag_s=5 / FS, band_hz=(500.0, 10_000.0)).delays_s[0]
        assert d * FS == pytest.approx(-2.35, abs=2e-3)


def test_streaming_bandpass_equals_causal_filter_of_the_whole():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((5000, 4))
    whole = dsp.bandpass(x, FS, 300.0, 5000.0, zero_phase=False)
    sb = dsp.StreamingBandpass(FS, 300.0, 5000.0, 4)
    parts = [sb.process(x[a : a + 777]) for a in range(0, 5000, 777)]
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-12)


def test_filter_errors_name_the_value():
    with pytest.raises(ValueError, match="high_hz = 30000 Hz is not below the Nyquist"):
        dsp.design_bandpass(FS, 100.0, 30_000.0)
    with pytest.raises(ValueError, match="low_hz must be below high_hz"):
        dsp.design_bandpass(FS, 5000.0, 1000.0)
    with pytest.raises(ValueError, match="expected \\(n_samples, n_channels\\)"):
        dsp.bandpass(np.zeros(100), FS, 100.0, 1000.0)


def test_channel_health_figures():
    rng = np.random.default_rng(3)
    x = 0.1 * rng.standard_normal((10_000, 4))
    x[:, 1] = np.clip(10 * x[:, 1], -1.0, 1.0)  # clipped channel (~ 32 % at full scale)
    x[:, 2] = 1e-5 * x[:, 2]  # dead (100 dB down)
    x[[5, 9], 3] = [np.nan, np.inf]
    h = dsp.channel_health(x)
    ref_clip = np.mean(np.abs(x[:, 1]) >= 0.999)
    assert h.clip_fraction[1] == pytest.approx(ref_clip)
    assert h.clipped.tolist() == [False, True, False, False]
    assert h.dead.tolist() == [False, False, True, False]
    assert h.n_nonfinite.tolist() == [0, 0, 0, 2]
    fin = x[np.isfinite(x[:, 3]), 3]
    assert h.rms[3] == pytest.approx(np.sqrt(np.mean(fin**2)), rel=1e-12)
    assert h.ok.tolist() == [True, False, False, False]
    assert h.working.tolist() == [0]


def test_channel_health_all_zero_channel_is_dead():
    x = np.zeros((100, 4))
    x[:, :3] = np.random.default_rng(4).standard_normal((100, 3))
    h = dsp.channel_health(x)
    assert h.dead.tolist() == [False, False, False, True]
