"""The steered-response lobe check (dsp.steered_lobe_check, docs/method.md section 8.12).

A GCC answer on the wrong lobe of a small array's aliased correlations is found and
chosen again at the steered response's maximum; a right answer is left alone; and on
the reverberant room scene where the far-field GCC answered ~100 degrees off in 11 of
28 blocks, no block does.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

from tetraloc import dsp, solver
from tetraloc.errors import InputError
from tetraloc.pipelines.locate import BlockCore, LocateOptions

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import rooms  # noqa: E402

FS = 48000.0
C = 343.0


def _plane_wave(g, u, n=4800, seed=0, snr_db=20.0):
    """A broadband plane wave from direction u (delays by FFT phase shift) plus sensor noise."""
    rng = np.random.default_rng(seed)
    s = rng.standard_normal(2 * n)
    S = np.fft.rfft(s)
    f = np.fft.rfftfreq(2 * n, 1 / FS)
    tau = -(g.centred_m @ u) / C  # arrival time at each sensor, s
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * t), 2 * n)[:n] for t in tau], axis=1)
    x += 10 ** (-snr_db / 20) * rng.standard_normal(x.shape)
    true = np.array([tau[i] - tau[j] for i, j in dsp.channel_pairs(4)])
    return x, true


def _spectrum(x):
    nfft = 2 * x.shape[0]
    return np.fft.rfft(x * np.hanning(x.shape[0])[:, None], nfft, axis=0), nfft


def _angle_deg(u, v):
    return math.degrees(math.acos(float(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def test_right_lobe_is_left_alone():
    g = solver.regular_tetrahedron(0.05)
    u = solver.direction_vector(math.radians(40.0), math.radians(10.0))
    x, true = _plane_wave(g, u)
    X, nfft = _spectrum(x)
    assert dsp.steered_lobe_check(X, nfft, FS, (3500.0, 20000.0), g.centred_m, C, true) is None


def test_wrong_lobe_is_chosen_again_at_the_maximum():
    g = solver.regular_tetrahedron(0.05)
    u = solver.direction_vector(math.radians(40.0), math.radians(10.0))
    x, true = _plane_wave(g, u)
    X, nfft = _spectrum(x)
    wrong_u = solver.direction_vector(math.radians(150.0), math.radians(-40.0))
    wrong = np.array([(g.centred_m[j] - g.centred_m[i]) @ wrong_u / C for i, j in dsp.channel_pairs(4)])
    lc = dsp.steered_lobe_check(X, nfft, FS, (3500.0, 20000.0), g.centred_m, C, wrong)
    assert lc is not None
    assert lc.ratio < dsp.LOBE_RATIO and lc.separation_deg > 60
    assert _angle_deg(lc.direction, u) < 1.5
    # each pair's peak nearest the maximum: the true delays to a small fraction of a sample
    np.testing.assert_allclose(lc.delays_s * FS, true * FS, atol=0.05)
    assert np.all(lc.peak > 0.8)


def test_bad_input_says_what_was_wrong():
    g = solver.regular_tetrahedron(0.05)
    X = np.zeros((4801, 4), complex)
    with pytest.raises(InputError, match="four sensors"):
        dsp.steered_lobe_check(X, 9600, FS, (200.0, 8000.0), g.centred_m[:3], C, np.zeros(6))
    with pytest.raises(InputError, match="spectrum has shape"):
        dsp.steered_lobe_check(X[:10], 9600, FS, (200.0, 8000.0), g.centred_m, C, np.zeros(6))
    assert dsp.steered_lobe_check(X, 9600, FS, (200.0, 8000.0), g.centred_m, C, np.full(6, np.nan)) is None


def test_reverberant_small_array_answers_on_the_main_lobe():
    # RT60 0.8 s, 0.05 m array, source 4 m away, DRR -12.4 dB: before the check the far-field GCC
    # answered ~104 deg off in 11 of 28 blocks (the pairs' peaks on different lobes of an
    # automatic band of ~4-23.5 kHz); SRP-PHAT on the same blocks had a p95 of 11 deg
    sc = rooms.scene(20000, 0.8, 0.05, 4.0, "white", duration_s=3.0)
    core = BlockCore(LocateOptions(sc.geometry, C, mode="continuous"), sc.fs, 4, "continuous")
    est = [e for e in core.feed(sc.x) + core.flush() if e.status == "ok"]
    u0 = solver.direction_vector(math.radians(sc.azimuth_deg), math.radians(sc.elevation_deg))
    err = [_angle_deg(u0, solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg)))
           for e in est]
    assert len(est) >= 25
    assert sum("lobe_resolved" in e.flags for e in est) >= 5
    assert max(err) < 20.0, sorted(err)[-5:]
    assert np.median(err) < 4.0
