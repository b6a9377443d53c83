"""Continuous mode in batches: a block's estimate does not depend on how the samples arrive.

BlockCore processes every analysis block that is complete at once (the file path
feeds 1 s = 10 blocks at a time; live input feeds a few milliseconds). The batch
shares only the solver call, whose rows are independent: the estimates of a block
fed alone and within a batch agree to round-off. The fast GCC kernels (PHAT
cross-spectra, four-chain sinc refinement) agree with the general path.
"""

import math

import numpy as np
import pytest

from tetraloc import dsp
from tetraloc import solver
from tetraloc.dsp import _kernels as K
from tetraloc.dsp import crosscorr as gcc_mod
from tetraloc.pipelines.core.ping import segment_band
from tetraloc.pipelines.locate import BlockCore, LocateOptions
from tetraloc.pipelines.simulate import BandNoise, simulate_capture

FIELDS = ("azimuth_deg", "elevation_deg", "range_m", "azimuth_std_deg", "elevation_std_deg",
          "quality", "consistency")


def _capture(seed=3, duration_s=1.2, dead=None):
    g = solver.load_array("tetra:0.1")
    cap = simulate_capture(g, 343.0, BandNoise(100.0, 20_000.0), azimuth=math.radians(40),
                           elevation=math.radians(15), fs_hz=48_000.0, duration_s=duration_s,
                           snr_db=20.0, seed=seed)
    x = np.array(cap.samples, dtype=np.float64)
    if dead is not None:
        x[:, dead] = 0.0
    return g, x


def _run(g, x, chunk, method="farfield"):
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous", method=method), 48_000.0, x.shape[1],
                     "continuous")
    out = []
    for a in range(0, x.shape[0], chunk):
        out.extend(core.feed(x[a:a + chunk]))
    out.extend(core.flush())
    return out


def _same(a, b):
    assert len(a) == len(b)
    for ea, eb in zip(a, b, strict=True):
        assert (ea.status, ea.mode, ea.method, ea.flags, ea.reason, ea.samples, ea.channels) == (
            eb.status, eb.mode, eb.method, eb.flags, eb.reason, eb.samples, eb.channels)
        for f in FIELDS:
            va, vb = getattr(ea, f), getattr(eb, f)
            if va is None or vb is None:
                assert va is vb, f
            elif not (math.isfinite(va) and math.isfinite(vb)):
                assert va == vb or (math.isnan(va) and math.isnan(vb)), f
            else:
                assert vb == pytest.approx(va, rel=1e-12, abs=1e-12), f


@pytest.mark.parametrize("method", ["farfield", "exact"])
def test_batch_size_does_not_change_estimates(method):
    g, x = _capture()
    one = _run(g, x, 480, method)  # live-like: 10 ms chunks, one block per batch
    many = _run(g, x, x.shape[0], method)  # all blocks in one batch
    mid = _run(g, x, 48_000, method)  # the file path's 1 s reads
    assert sum(e.status == "ok" for e in one) >= 10
    _same(one, many)
    _same(one, mid)


def test_batch_with_degraded_blocks():
    g, x = _capture(dead=2)
    one = _run(g, x, 480)
    many = _run(g, x, x.shape[0])
    assert all(e.mode == "degraded" for e in one if e.status == "ok")
    _same(one, many)


def test_single_block_api_matches_batch():
    g, x = _capture(duration_s=0.5)
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous"), 48_000.0, 4, "continuous")
    n = core.block_n
    alone = [core.estimator.estimate(x[a:a + n], a) for a in range(0, 4 * n, n)]
    batch = core.estimator.batch([(x[a:a + n], a) for a in range(0, 4 * n, n)])
    _same(alone, batch)


def _block(n=4800, delays=(0.0, 3.3, 7.1, 11.7), seed=0):
    rng = np.random.default_rng(seed)
    s = rng.standard_normal(n + 64)
    f = np.fft.rfftfreq(n + 64)
    S = np.fft.rfft(s)
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * d), n + 64)[20:20 + n] for d in delays], 1)
    return x + 0.05 * rng.standard_normal(x.shape)


@pytest.mark.parametrize("weighting,smooth", [("phat", 1), ("scot", 17), ("scot", 1), ("scot", 4)])
@pytest.mark.parametrize("band", [None, (100.0, 20_000.0), (0.0, 24_000.0)])
def test_whitened_fast_path_matches_general_path(band, weighting, smooth):
    x = _block()
    fs = 48_000.0
    n = x.shape[0]
    pairs = dsp.channel_pairs(4)
    bounds = gcc_mod._lag_bounds(np.full(6, 16 / fs), 6, fs, n)
    nfft = gcc_mod.sfft.next_fast_len(2 * n - 1, real=True)
    X = gcc_mod.sfft.rfft(x * gcc_mod._taper(0.1, n)[:, None], nfft, axis=0)
    mask = gcc_mod._band_mask(np.arange(X.shape[0]) * fs / nfft, band, fs)
    fast = gcc_mod._whitened_sinc(X, pairs, mask, nfft, bounds, weighting=weighting, smooth=smooth)
    psi = np.where(mask[None, :], gcc_mod._weighted_cross_spectra(X, pairs, weighting, smooth), 0.0)
    psi[:, -1] = 0.0
    ref = gcc_mod._delays_from_spectra(psi, nfft, bounds, "sinc")
    np.testing.assert_allclose(fast[0], ref[0], rtol=0, atol=1e-8)  # samples
    np.testing.assert_allclose(fast[1], ref[1], rtol=1e-10)
    np.testing.assert_array_equal(fast[2], ref[2])


def test_fast_refine_matches_reference_kernel():
    rng = np.random.default_rng(5)
    nk = 1000
    k = np.arange(3, 3 + nk)
    omega = 2 * np.pi * k / 4096
    coef = np.full(nk, 2.0)
    for frac in rng.uniform(-0.5, 0.5, 8):
        d = 4.0 + frac
        psi = np.exp(-1j * omega * d) * (1 + 0.1 * rng.standard_normal(nk))
        psi = psi[None, :]
        tau0 = np.array([4.0])
        lo, hi = np.array([-20.0]), np.array([20.0])
        t_ref, v_ref, t, v = (np.empty(1) for _ in range(4))
        K.gcc_refine(psi.real.copy(), psi.imag.copy(), omega, coef, tau0, lo, hi, 30, t_ref, v_ref)
        K.gcc_refine_fast(psi.real.copy(), psi.imag.copy(), omega, coef, tau0, tau0 + 0.3 * frac, lo, hi,
                          30, 1e-5, t, v)
        assert t[0] == pytest.approx(t_ref[0], abs=1e-9)
        assert v[0] == pytest.approx(v_ref[0], rel=1e-12)


def test_fuse_complete_matches_lstsq():
    rng = np.random.default_rng(1)
    d = rng.standard_normal((5, 6)) * 1e-4
    fast = dsp.fuse_pair_delays(d)
    slow = dsp.fuse_pair_delays(d, weights=np.ones(6))  # weights given: the general lstsq path
    np.testing.assert_allclose(fast.delays_s, slow.delays_s, rtol=0, atol=1e-18)
    np.testing.assert_allclose(fast.residual_rms_s, slow.residual_rms_s, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(fast.loop_closure_s, slow.loop_closure_s, rtol=0, atol=0)
    np.testing.assert_array_equal(fast.n_pairs_used, slow.n_pairs_used)


def test_continuous_gcc_matches_pair_delays():
    """BlockCore's continuous GCC (one transform for band and GCC, integer peak searched on
    half the inverse transform) gives dsp.pair_delays's delays and peaks (round-off), and
    its band (Tukey spectrum) is the Hann spectrum's to a smoothing width."""
    g, x = _capture(duration_s=0.3)
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous"), 48_000.0, 4, "continuous")
    use = np.ones(4, dtype=bool)
    for a in range(0, x.shape[0] - 4800 + 1, 4800):
        y = x[a:a + 4800] - x[a:a + 4800].mean(axis=0)
        plan = core.estimator.plan(y.shape[0], use)[0]
        nfft, X = plan.nfft, plan.spectrum(y)
        band = core.estimator.band(X, nfft)
        pd = plan.pair_delays(X, band)
        ref = dsp.pair_delays(y, 48_000.0, max_lag_s=core.estimator.max_lags_s(use), band_hz=band,
                              weighting=core.o.weighting)
        np.testing.assert_allclose(pd.delays_s, ref.delays_s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pd.peak, ref.peak, rtol=1e-12)
        assert np.array_equal(pd.at_bound, ref.at_bound)
        nh = gcc_mod.sfft.next_fast_len(y.shape[0], real=True)
        hann = core.estimator.band(gcc_mod.sfft.rfft(y * np.hanning(y.shape[0])[:, None], nh, axis=0), nh)
        width = 48_000.0 / 256
        assert abs(band[0] - hann[0]) <= width and abs(band[1] - hann[1]) <= width
        # the source is 100 Hz - 20 kHz, white noise 20 dB below it fills the rest up to 24 kHz:
        # the coherence rule finds the source's band (the 30 dB rule alone reaches 23.5 kHz)
        assert abs(band[0] - 100.0) <= width and abs(band[1] - 20_000.0) <= width, band
        assert segment_band(core.setup, y)[1] > 23_000.0  # ping mode's segment band: the 30 dB rule only
