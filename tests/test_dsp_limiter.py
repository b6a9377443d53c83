"""Limiter / FM capture: properties, and its benefit under impulsive noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from dsp_signals import (
    C_AIR,
    broadband_capture,
    impulsive_noise,
    random_directions,
    tetra_positions,
)
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tetraloc import dsp

FS = 48_000.0
BAND = (300.0, 12_000.0)
POS = tetra_positions(0.1)
#: Impulses: 0.2 % of samples, 50x the source RMS (impulse-to-signal ratio about
#: +7 dB), independent on each channel.
IMPULSE_RATE = 0.002
IMPULSE_AMP = 50.0
#: Required improvement of the pair-delay RMS with the limiter on, well below what
#: either mode gives (the test prints it) -- fails if the limiter stops removing
#: impulses.
MIN_IMPROVEMENT = {"hard": 3.0, "soft": 8.0}
#: ... and the limited result must still meet the 0.1-degree air budget in samples.
DELAY_BUDGET_SAMPLES = 0.0123


@given(arrays(np.float64, (50, 3), elements=st.floats(-1e6, 1e6)))
def test_real_limiter_keeps_the_sign_and_bounds_the_amplitude(x):
    for mode in ("hard", "soft"):
        y = dsp.limit(x, mode)
        assert np.all(np.abs(y) <= 1.0)
        nz = y != 0
        assert np.all(np.sign(y[nz]) == np.sign(x[nz]))
        assert np.all(y[x == 0] == 0)
    assert np.array_equal(dsp.limit(x, "hard"), np.sign(x))


def test_soft_limiter_is_linear_for_small_samples():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2000, 2))
    s = dsp.robust_scale(x)
    y = dsp.limit(1e-3 * x, "soft", knee=1.0, scale=s)
    v = 1e-3 * x / s
    # tanh(v) = v (1 - v^2 / 3 + ...): relative departure below max(v)^2 / 3
    np.testing.assert_allclose(y, v, rtol=float(np.max(np.abs(v))) ** 2 / 3 * 1.01)


def test_complex_baseband_limits_to_unit_modulus_keeping_phase():
    rng = np.random.default_rng(1)
    z = (rng.standard_normal((300, 4)) + 1j * rng.standard_normal((300, 4))) * 1e3
    z[0, 0] = 0.0
    y = dsp.limit(z, "hard")
    np.testing.assert_allclose(np.abs(y[1:]), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.angle(y[1:]), np.angle(z[1:]), atol=1e-12)
    assert y[0, 0] == 0
    ys = dsp.limit(z, "soft")
    assert np.all(np.abs(ys) <= 1.0)
    np.testing.assert_allclose(np.angle(ys[1:]), np.angle(z[1:]), atol=1e-12)


def test_capture_effect_suppresses_the_weaker_tone():
    """Hard limiting a tone plus a 10 dB weaker one: the weaker loses about 6 dB more."""
    n = 48_000
    t = np.arange(n) / FS
    x = (np.cos(2 * np.pi * 5000 * t) + 0.316 * np.cos(2 * np.pi * 5300 * t))[:, None]
    spec = np.abs(np.fft.rfft(dsp.limit(x, "hard")[:, 0]))
    ratio_db = 20 * math.log10(spec[5000] / spec[5300])
    print(f"strong/weak after hard limiting: {ratio_db:.1f} dB (10.0 dB before)")
    assert ratio_db > 14.0


@pytest.mark.parametrize("weighting", ["phat", "scot"])
def test_limiter_improves_delays_under_impulsive_noise(weighting):
    lags = dsp.pair_max_lags_s(POS, C_AIR, margin_s=2 / FS)
    pr = dsp.channel_pairs(4)
    errs = {None: [], "hard": [], "soft": []}
    for n, u in enumerate(random_directions(16, seed=7)):
        block, tau = broadband_capture(POS, u, C_AIR, FS, 4800, snr_db=20.0, seed=n)
        block = block + impulsive_noise(block.shape, IMPULSE_RATE, IMPULSE_AMP, seed=500 + n)
        truth = tau[pr[:, 0]] - tau[pr[:, 1]]
        for mode in errs:
            x = dsp.remove_dc(block, method="median")
            if mode is not None:
                x = dsp.limit(x, mode)
            x = dsp.bandpass(x, FS, *BAND)
            d = dsp.pair_delays(x, FS, max_lag_s=lags, weighting=weighting, band_hz=BAND)
            errs[mode].append((d.delays_s - truth) * FS)
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errs.items()}
    print(f"{weighting}: pair delay RMS off {rms[None]:.4f}, hard {rms['hard']:.4f}, soft "
          f"{rms['soft']:.4f} samples; improvement hard {rms[None] / rms['hard']:.1f}x, soft "
          f"{rms[None] / rms['soft']:.1f}x")
    for mode, need in MIN_IMPROVEMENT.items():
        assert rms[None] / rms[mode] > need, mode
    assert rms["soft"] < DELAY_BUDGET_SAMPLES


def test_limiter_errors():
    with pytest.raises(ValueError, match="mode must be 'hard' or 'soft'"):
        dsp.limit(np.zeros((10, 2)), "clip")
    with pytest.raises(ValueError, match="knee must be a finite number > 0"):
        dsp.limit(np.zeros((10, 2)), "soft", knee=0.0)
