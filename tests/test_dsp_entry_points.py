"""The checked public entry points the block core uses: gcc_plan, spectrum_band,
HealthLimits.figures, fuse_complete_pairs, block_energy and detect_block_onsets.

Each equals the general function it stands for (to round-off) and rejects bad
input with a message that repeats the value.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tetraloc import dsp, solver
from tetraloc.errors import InputError

FS = 48_000.0


def _block(n=4800, delays=(0.0, 3.3, 7.1, 11.7), seed=0, noise=0.05):
    rng = np.random.default_rng(seed)
    s = rng.standard_normal(n + 64)
    f = np.fft.rfftfreq(n + 64)
    S = np.fft.rfft(s)
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * d), n + 64)[20:20 + n] for d in delays], 1)
    return x + noise * rng.standard_normal(x.shape)


# -- gcc_plan --------------------------------------------------------------------------------
@pytest.mark.parametrize("weighting", ["scot", "phat", "roth", "ht", "none"])
@pytest.mark.parametrize("band", [None, (200.0, 15_000.0)])
def test_plan_pair_delays_equal_pair_delays(weighting, band):
    x = _block()
    bounds = np.full(6, 16 / FS)
    ref = dsp.pair_delays(x, FS, max_lag_s=bounds, weighting=weighting, band_hz=band)
    for half in (False, True):
        plan = dsp.gcc_plan(x.shape[0], 4, FS, max_lag_s=bounds, weighting=weighting, half_search=half)
        pd = plan.pair_delays(plan.spectrum(x), band)
        np.testing.assert_allclose(pd.delays_s, ref.delays_s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pd.peak, ref.peak, rtol=1e-10)
        np.testing.assert_array_equal(pd.at_bound, ref.at_bound)
        np.testing.assert_array_equal(pd.pairs, ref.pairs)
        assert pd.weighting == ref.weighting


def test_plan_demean_taper_selects_columns():
    x = _block(n=1000) + 0.3
    plan = dsp.gcc_plan(1000, 3, FS)
    cols = np.array([0, 2, 3])
    y, yt = plan.demean_taper(x, cols)
    want = x[:, cols] - x[:, cols].mean(axis=0)
    np.testing.assert_allclose(y, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(yt, want * plan.taper[:, None], rtol=0, atol=1e-12)
    assert plan.nfft >= 2 * 1000 - 1
    assert plan.lag_bounds.tolist() == [999.0] * 3 and not plan.lag_bounds.flags.writeable


@pytest.mark.parametrize("kwargs,match", [
    (dict(n_samples=2), "n_samples must be an integer >= 4.*got 2"),
    (dict(n_channels=1), "n_channels must be an integer >= 2; got 1"),
    (dict(fs_hz=-1.0), "fs_hz.*got -1.0"),
    (dict(weighting="gauss"), "weighting must be one of.*got 'gauss'"),
    (dict(max_lag_s=np.ones(3)), r"max_lag_s must be a scalar or one bound per pair \(6\); got shape \(3,\)"),
    (dict(max_lag_s=-1.0), "max_lag_s must be finite times >= 0"),
    (dict(taper=2.0), "taper must be a fraction.*got 2.0"),
])
def test_plan_errors(kwargs, match):
    args = dict(n_samples=100, n_channels=4, fs_hz=FS) | kwargs
    with pytest.raises(InputError, match=match):
        dsp.gcc_plan(args.pop("n_samples"), args.pop("n_channels"), args.pop("fs_hz"), **args)


def test_plan_checks_shapes():
    plan = dsp.gcc_plan(100, 4, FS)
    with pytest.raises(InputError, match=r"block has shape \(99, 4\); this plan is for \(100, 4\)"):
        plan.spectrum(np.zeros((99, 4)))
    with pytest.raises(InputError, match=r"spectrum has shape \(10, 4\)"):
        plan.pair_delays(np.zeros((10, 4), dtype=complex))
    with pytest.raises(InputError, match=r"columns must be 4 column indices of the block's 4 inputs; got \[0, 1, 2, 4"):
        plan.demean_taper(np.zeros((100, 4)), np.array([0, 1, 2, 4]))
    with pytest.raises(InputError, match=r"block has shape \(50, 4\)"):
        plan.demean_taper(np.zeros((50, 4)), np.arange(4))
    with pytest.raises(InputError, match="band_hz must satisfy.*got"):
        plan.pair_delays(plan.spectrum(np.ones((100, 4))), (0.0, FS))


def test_crosscorr_module_is_not_hidden():
    from tetraloc.dsp import crosscorr

    assert callable(dsp.gcc) and crosscorr.gcc is dsp.gcc and crosscorr.pair_delays is dsp.pair_delays


# -- spectrum_band ---------------------------------------------------------------------------
def test_spectrum_band_finds_a_band_limited_source():
    from scipy import signal

    rng = np.random.default_rng(2)
    n = 9600
    sos = signal.butter(8, (2000.0, 8000.0), btype="bandpass", fs=FS, output="sos")
    s = signal.sosfilt(sos, rng.standard_normal(n + 100))[100:]
    x = np.stack([s] * 4, axis=1) + 1e-4 * rng.standard_normal((n, 4))
    plan = dsp.gcc_plan(n, 4, FS)
    X = plan.spectrum(x)
    lo, hi = dsp.spectrum_band(X, FS, plan.nfft, max_delay_s=3e-4)
    assert 1000.0 < lo < 2500.0 and 7500.0 < hi < 11_000.0, (lo, hi)  # the filter's skirts to 30 dB
    lo30, hi30 = dsp.spectrum_band(X, FS, plan.nfft, max_delay_s=3e-4, coherent=False)
    assert lo30 <= lo and hi30 >= hi
    assert dsp.spectrum_band(np.zeros_like(X), FS, plan.nfft, max_delay_s=3e-4) == (0.0, FS / 2)


def test_spectrum_band_errors():
    X = np.zeros((101, 4), dtype=np.complex128)
    with pytest.raises(InputError, match="spectrum must be a complex128 array.*float64"):
        dsp.spectrum_band(X.real, FS, 200, max_delay_s=0.0)
    with pytest.raises(InputError, match="nfft = 300 does not match the spectrum's 101 bins"):
        dsp.spectrum_band(X, FS, 300, max_delay_s=0.0)
    with pytest.raises(InputError, match="max_delay_s must be a finite number >= 0 in s; got -1"):
        dsp.spectrum_band(X, FS, 200, max_delay_s=-1)


# -- health ----------------------------------------------------------------------------------
def test_health_figures_equal_channel_health():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((2000, 5)) * [0.1, 0.2, 1e-9, 0.3, 2.0]
    x[5, 3] = np.nan
    x[:, 4] = np.clip(x[:, 4], -1, 1)
    for kw in ({}, dict(dead_rel_db=60.0, max_clip_fraction=0.5)):
        h = dsp.channel_health(x, **kw)
        f = dsp.HealthLimits(**kw).figures(x)
        np.testing.assert_array_equal(h.rms, f.rms)
        np.testing.assert_array_equal(h.peak, f.peak)
        np.testing.assert_array_equal(h.clip_fraction, f.clip_fraction)
        assert h.n_nonfinite.tolist() == f.n_nonfinite == [0, 0, 0, 1, 0]
        assert h.dead.tolist() == f.dead and h.clipped.tolist() == f.clipped and h.ok.tolist() == f.ok
    f = dsp.HealthLimits().figures(x)
    assert f.dead == [False, False, True, False, False] and f.clipped[4] and f.ok == [True, True, False, False, False]
    assert all(isinstance(v, float) for v in f.rms) and all(isinstance(v, bool) for v in f.ok)


def test_health_defaults_live_in_health_limits():
    import inspect

    sig = inspect.signature(dsp.channel_health)
    lim = dsp.HealthLimits()
    for name in ("full_scale", "clip_tol", "max_clip_fraction", "dead_rms", "dead_rel_db"):
        assert sig.parameters[name].default == getattr(lim, name)


@pytest.mark.parametrize("kwargs,match", [
    (dict(full_scale=0.0), "full_scale must be a finite number > 0 in sample units; got 0.0"),
    (dict(clip_tol=1.0), r"clip_tol must be in \[0, 1\); got 1.0"),
    (dict(max_clip_fraction=2), r"max_clip_fraction must be in \[0, 1\]; got 2"),
    (dict(dead_rms=-1.0), "dead_rms must be a finite number >= 0 in sample units; got -1.0"),
    (dict(dead_rel_db=math.inf), "dead_rel_db must be a finite number > 0 in dB; got inf"),
])
def test_health_limits_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        dsp.HealthLimits(**kwargs)


def test_health_figures_check_the_block():
    with pytest.raises(InputError, match=r"block has shape \(10,\)"):
        dsp.HealthLimits().figures(np.zeros(10))


# -- fusion ----------------------------------------------------------------------------------
@pytest.mark.parametrize("m", [3, 4, 5])
def test_fuse_complete_pairs_equals_fuse_pair_delays(m):
    rng = np.random.default_rng(m)
    d = rng.standard_normal(m * (m - 1) // 2) * 1e-4
    delays, res = dsp.fuse_complete_pairs(d)
    ref = dsp.fuse_pair_delays(d)
    np.testing.assert_array_equal(delays, ref.delays_s)
    assert res == float(ref.residual_rms_s)


def test_fuse_complete_pairs_errors():
    with pytest.raises(InputError, match=r"pair_delays_s must all be finite seconds; got \[nan"):
        dsp.fuse_complete_pairs(np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(InputError, match="got 5 pair delays; expected M"):
        dsp.fuse_complete_pairs(np.zeros(5))
    with pytest.raises(InputError, match=r"pair_delays_s has shape \(2, 6\); expected \(P,\)"):
        dsp.fuse_complete_pairs(np.zeros((2, 6)))


# -- block energy and the block detector -----------------------------------------------------
def _pulses(fs=8000.0, n=16000, onsets=(3000, 9000), seed=5):
    rng = np.random.default_rng(seed)
    x = 0.01 * rng.standard_normal((n, 4))
    for o in onsets:
        x[o:o + 200] += np.sin(2 * np.pi * 1000.0 * np.arange(200) / fs)[:, None]
    return x, fs


@pytest.mark.parametrize("m", [1, 3, 4, 5])
def test_block_energy_equals_numpy_for_any_channel_count_and_leaves_non_finite_out(m):
    """Four channels take a path of their own (the sums side by side): the same values as numpy's,
    within round-off, and the same treatment of NaN and inf as the other channel counts."""
    rng = np.random.default_rng(m)
    L = 48
    x = 0.05 * rng.standard_normal((L * 40 + 7, m)) + 0.3  # an offset: the energy is about the mean
    x[5, 0] = np.nan
    x[3 * L + 1, m - 1] = np.inf
    x[7 * L: 8 * L, 0] = np.nan  # a block whose first channel has no finite sample
    got = dsp.block_energy(x, L)
    xb = x[: 40 * L].reshape(40, L, m)
    fin = np.isfinite(xb)
    v = np.where(fin, xb, 0.0)
    cnt = fin.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = (v ** 2).sum(axis=1) - v.sum(axis=1) ** 2 / cnt
    want = np.where((cnt > 0) & (e > 0), e, 0.0).sum(axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)


def test_block_detector_finds_pulses_and_carries_its_state():
    x, fs = _pulses()
    L = 20
    env = dsp.block_energy(x, L)
    assert env.shape == (x.shape[0] // L,)
    kw = dict(threshold_db=12.0, hold_blocks=int(0.05 * fs / L))
    whole = dsp.detect_block_onsets(env, fs, L, **kw)
    assert all(abs(int(o) * L - t) <= 2 * L for o, t in zip(whole.onsets, (3000, 9000), strict=True))
    # in two pieces, the state carried over: the same onsets
    cut = 300
    first = dsp.detect_block_onsets(env, fs, L, stop=cut, **kw)
    second = dsp.detect_block_onsets(env, fs, L, start=cut, noise_power=first.noise_power,
                                     rearm_block=first.rearm_block, **kw)
    assert np.concatenate([first.onsets, second.onsets]).tolist() == whole.onsets.tolist()
    assert second.noise_power == whole.noise_power


@pytest.mark.parametrize("kwargs,match", [
    (dict(block_len=0), "block_len must be an integer >= 1.*got 0"),
    (dict(start=5, stop=2), "start = 5 and stop = 2 must satisfy"),
    (dict(stop=1000), "stop = 1000 must satisfy.*<= 10"),
    (dict(period_blocks=4, guard_blocks=4), "guard_blocks = 4 must be shorter than period_blocks = 4"),
    (dict(threshold_db=0.0), "threshold_db must be a finite number > 0 in dB; got 0.0"),
    (dict(noise_power=-1.0), "noise_power must be a finite number > 0 in squared sample units; got -1.0"),
])
def test_block_detector_errors(kwargs, match):
    args = dict(block_len=4) | kwargs
    with pytest.raises(InputError, match=match):
        dsp.detect_block_onsets(np.ones(10), 1000.0, args.pop("block_len"), **args)
    with pytest.raises(InputError, match=r"energy has shape \(2, 5\)"):
        dsp.detect_block_onsets(np.ones((2, 5)), 1000.0, 4)


# -- auto mode in one place ------------------------------------------------------------------
def test_core_starter_decides_on_the_first_seconds_however_the_input_arrives():
    from tetraloc.pipelines.core import AUTO_DECIDE_S, CoreStarter
    from tetraloc.pipelines.locate import LocateOptions
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.load_array("tetra:0.1")
    cap = simulate_capture(g, 343.0, BandNoise(100.0, 20_000.0), azimuth=0.5, elevation=0.2, fs_hz=FS,
                           duration_s=2.5, snr_db=20.0, seed=1)
    x = np.asarray(cap.samples, dtype=np.float64)
    runs = []
    for chunk in (480, 48_000, 100_000, x.shape[0]):
        st = CoreStarter(LocateOptions(g, 343.0), FS, 4)
        assert st.core is None and st.mode is None and st.reserve(10) is None
        out = []
        for a in range(0, x.shape[0], chunk):
            out += st.feed(x[a:a + chunk])
            assert (st.core is None) == (min(a + chunk, x.shape[0]) < AUTO_DECIDE_S * FS)
        out += st.flush()
        assert st.mode == "continuous"
        runs.append([(e.samples, e.status, e.azimuth_deg) for e in out])
    assert all(r == runs[0] for r in runs) and len(runs[0]) == 25
    given = CoreStarter(LocateOptions(g, 343.0, mode="ping"), FS, 4)
    assert given.mode == "ping" and given.core is not None and given.core.mode == "ping"
