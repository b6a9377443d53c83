"""Ping detection and the Section 7.1 first-arrival gate."""

from __future__ import annotations

import numpy as np
import pytest
from dsp_signals import C_WATER, pinger_capture, pulse_train, random_directions, tetra_positions

from tetraloc import dsp

FS = 96_000.0
F_HZ = 25_000.0
PERIOD_S = 0.05
ONSETS_S = 0.01 + PERIOD_S * np.arange(8)
#: Onset accuracy: the detector traces the edge back to 3 dB above the noise,
#: which for the strongest pings (16 dB over the weakest) lies in the zero-phase
#: band-pass's pre-response (~0.2 ms) and the 0.1 ms ramp: allow 0.3 ms, well
#: inside a gate's pre-time. The gate itself is refined by first_arrivals().
ONSET_TOL_S = 3e-4


def _train(amplitudes, echo=True, snr_db=10.0, skip=(), extra=None):
    on = [t for k, t in enumerate(ONSETS_S) if k not in skip]
    amps = [a for k, a in enumerate(amplitudes) if k not in skip]
    n = int(0.42 * FS)
    x = pulse_train(FS, n, on, f_hz=F_HZ, amplitudes=amps, snr_db=snr_db,
                    echo_delay_s=3e-3 if echo else None, echo_amp=0.6, seed=4)
    if extra is not None:
        x = x + extra
    return dsp.bandpass(x, FS, 20_000.0, 30_000.0), np.array(on)


#: Ping amplitudes over 16 dB (the weakest 0.6: about 12 dB over the band-passed
#: noise, above the 10 dB threshold); the noise floor tracker must follow.
AMPS = [1.0, 0.6, 4.0, 1.0, 0.6, 2.5, 1.0, 1.0]


@pytest.mark.parametrize("use_period", [True, False])
def test_detect_pings_finds_every_ping_and_no_echo(use_period):
    x, truth = _train(AMPS)
    kw = {"period_s": PERIOD_S} if use_period else {"holdoff_s": 0.01}
    on = dsp.detect_pings(x, FS, **kw) / FS
    print(f"onset errors (ms): {np.round((on - truth) * 1e3, 3) if on.size == truth.size else on}")
    assert on.size == truth.size, f"found {on.size} onsets, expected {truth.size}"
    assert np.max(np.abs(on - truth)) < ONSET_TOL_S


def test_detect_pings_with_a_missing_ping_and_noise_only():
    x, truth = _train(AMPS, skip=(3,))
    on = dsp.detect_pings(x, FS, period_s=PERIOD_S) / FS
    assert on.size == truth.size and np.max(np.abs(on - truth)) < ONSET_TOL_S
    noise = dsp.bandpass(np.random.default_rng(2).standard_normal((int(0.4 * FS), 4)), FS,
                         20_000.0, 30_000.0)
    assert dsp.detect_pings(noise, FS, period_s=PERIOD_S).size == 0


def test_detect_pings_rejects_impulses_shorter_than_the_smoothing():
    """Clicks 10x the ping amplitude between pings: the moving median ignores them."""
    n = int(0.42 * FS)
    spikes = np.zeros((n, 4))
    for t in (0.035, 0.135, 0.285, 0.3):
        spikes[int(t * FS), :] = 10.0
    x, truth = _train(AMPS, echo=False, extra=spikes)
    on = dsp.detect_pings(x, FS, holdoff_s=0.01) / FS
    assert on.size == truth.size, f"onsets {np.round(on, 4)}"
    assert np.max(np.abs(on - truth)) < ONSET_TOL_S
    # a mean envelope would have fired on them
    env = dsp.energy_envelope(x, FS, smooth_s=5e-4, method="mean")
    assert env[int(0.035 * FS)] > 10 * np.median(env)


def test_gate_holds_the_direct_arrival_and_excludes_the_echo():
    fs = 192_000.0
    pos = tetra_positions(0.05)
    u = random_directions(1, seed=3)[0]
    echo_s = 5e-4
    x, tau = pinger_capture(pos, u, C_WATER, fs, f_hz=37_500.0, snr_db=20.0,
                            echo=(echo_s, -0.8, -u), seed=2)
    x = dsp.bandpass(x, fs, 30_000.0, 45_000.0)
    transit = 0.05 / C_WATER
    g = dsp.gate(x, fs, transit, margin_s=5e-5, window_s=2e-4, pre_s=5e-5)
    arrivals = (2e-3 + tau) * fs  # true onsets of the direct path
    echo_first = (2e-3 + echo_s + (-(pos @ -u) / C_WATER).min()) * fs
    print(f"gate [{g.start}, {g.stop}), direct {arrivals.round(1)}, echo from {echo_first:.1f}")
    assert g.start <= arrivals.min() and g.stop >= arrivals.max() + transit * fs
    assert g.stop < echo_first
    assert g.first_channel == int(np.argmin(g.arrivals))
    assert g.apply(x).shape == (g.stop - g.start, 4)


def test_first_arrivals_zero_crossing_follows_the_edge():
    fs = 192_000.0
    pos = tetra_positions(0.05)
    x, _ = pinger_capture(pos, random_directions(1, seed=4)[0], C_WATER, fs, snr_db=30.0, seed=1)
    x = dsp.bandpass(x, fs, 30_000.0, 45_000.0)
    edge = dsp.first_arrivals(x, fs, mode="edge", peak_db=20.0)
    zc = dsp.first_arrivals(x, fs, mode="zero_crossing", peak_db=20.0)
    assert np.all(zc >= edge) and np.all(zc - edge < fs / 37_500.0)  # within one period
    for k in range(4):
        i = int(np.floor(zc[k]))
        frac = zc[k] - i
        assert (1 - frac) * x[i, k] + frac * x[i + 1, k] == pytest.approx(0.0, abs=1e-12)


def test_gate_window_arithmetic_and_errors():
    assert dsp.gate_window(1000.0, 1000.0, 0.01, margin_s=0.002, pre_s=0.005) == (995, 1013)
    assert dsp.gate_window(2.0, 1000.0, 0.01, pre_s=0.005, n_samples=10) == (0, 10)
    with pytest.raises(ValueError, match="max_transit_s must be a finite number >= 0"):
        dsp.gate_window(0.0, 1000.0, -1.0)
    with pytest.raises(ValueError, match="rearm_guard_s = 0.1 s must be shorter than period_s"):
        dsp.detect_pings(np.zeros((100, 4)), 1000.0, period_s=0.1, rearm_guard_s=0.1)
    assert dsp.gate(np.zeros((100, 2)) + 1e-9, 1000.0, 0.01) is None
