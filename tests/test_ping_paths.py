"""The ping pipeline's faster paths give what the plain ones give: the gate and baseband of
``dsp.pinger_gate`` are ``pinger_delays``'s, a baseband handed in changes nothing, the
partition-based percentile and median are numpy's to the bit, the median of three of the
block detector is ``np.median``'s, and the solver's one-call finite differences are the
per-sensor calls' (reference implementations below)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from dsp_signals import C_WATER, pinger_capture, random_directions, tetra_positions

from tetraloc import dsp, solver
from tetraloc.dsp import phase as dsp_phase
from tetraloc.pipelines.core import pinger as core_pinger

FS = 192_000.0
F0 = 37_500.0
POS = tetra_positions(0.05)


def _captures(n=6):
    us = random_directions(n, seed=7)
    return [pinger_capture(POS, u, C_WATER, FS, snr_db=snr, seed=k)[0]
            for k, (u, snr) in enumerate(zip(us, [40.0, 20.0, 10.0, 5.0, 20.0, 30.0], strict=False))]


def _same(a, b):
    """Equal to the bit, NaN where the other is NaN."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def test_pinger_gate_is_pinger_delays_gate_and_baseband():
    for x in _captures():
        p = dsp.pinger_delays(x, FS, F0, POS, C_WATER)
        start, stop, bb = dsp.pinger_gate(x, FS, F0, POS, C_WATER)
        assert (start, stop) == (p.start, p.stop)
        assert _same(bb, dsp.baseband(x, FS, F0, 0.4 * F0))


def test_baseband_handed_in_changes_nothing():
    for x in _captures():
        bb = dsp.baseband(x, FS, F0, 0.4 * F0)
        for kw in ({}, {"window": (300, 700)}):
            p = dsp.pinger_delays(x, FS, F0, POS, C_WATER, **kw)
            q = dsp.pinger_delays(x, FS, F0, POS, C_WATER, baseband=bb, **kw)
            assert _same(p.delays_s, q.delays_s) and _same(p.coherence, q.coherence)
            assert (p.start, p.stop, p.carrier_hz, p.residual_rms_s) == (q.start, q.stop, q.carrier_hz,
                                                                          q.residual_rms_s)


def test_baseband_of_another_shape_is_refused():
    x = _captures(1)[0]
    bb = dsp.baseband(x[:-5], FS, F0, 0.4 * F0)
    with pytest.raises(ValueError, match="baseband has shape"):
        dsp.pinger_delays(x, FS, F0, POS, C_WATER, baseband=bb)


def test_pinger_gate_raises_what_pinger_delays_raises():
    x = _captures(1)[0]
    for kw in ({"start": 0, "stop": 300}, {"threshold_db": -1.0}):
        with pytest.raises(ValueError) as a:
            dsp.pinger_delays(x, FS, F0, POS, C_WATER, **kw)
        with pytest.raises(ValueError) as b:
            dsp.pinger_gate(x, FS, F0, POS, C_WATER, **kw)
        assert str(a.value) == str(b.value)
    with pytest.raises(ValueError, match="below fs_hz / 2"):
        dsp.pinger_gate(x, FS, 100_000.0, POS, C_WATER)


def test_pinger_gate_refuses_a_gate_without_leading_edges():
    """A channel already above half its plateau at the gate's start has no leading edge:
    ``pinger_delays`` cannot resolve the cycles there, and ``pinger_gate`` says the same."""
    x = _captures(1)[0].copy()
    t = np.arange(x.shape[0]) / FS
    x[:, 3] += 3.0 * np.cos(2 * np.pi * F0 * t)  # a steady tone at the carrier on channel d
    try:
        dsp.pinger_delays(x, FS, F0, POS, C_WATER)
    except ValueError as exc:
        with pytest.raises(ValueError) as b:
            dsp.pinger_gate(x, FS, F0, POS, C_WATER)
        assert str(b.value) == str(exc)
    else:  # pragma: no cover - the capture above must make it fail
        pytest.fail("pinger_delays found leading edges on a steady tone")


@pytest.mark.parametrize("n", [2, 3, 4, 5, 31, 32, 33, 100, 1543])
@pytest.mark.parametrize("q", [25.0, 90.0, 50.0, 0.0, 99.9])
def test_percentile_is_numpys(n, q):
    rng = np.random.default_rng(n)
    a = rng.exponential(size=(n, 4)) ** 2
    a[: n // 3, 1] = a[0, 1]  # ties
    assert _same(dsp_phase._percentile0(a, q), np.percentile(a, q, axis=0))
    a[n // 2, 2] = np.nan
    assert _same(dsp_phase._percentile0(a, q), np.percentile(a, q, axis=0))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 31, 32, 33, 240])
def test_median_is_numpys(n):
    rng = np.random.default_rng(n)
    a = rng.exponential(size=(n, 4))
    a[: n // 2, 0] = a[0, 0]
    assert _same(core_pinger._median0(a), np.median(a, axis=0))
    a[n // 2, 3] = np.nan
    assert _same(core_pinger._median0(a), np.median(a, axis=0))


def test_block_detector_median_of_three_is_numpys():
    """The detector fired on the running median: the same onsets and state as with np.median's."""
    rng = np.random.default_rng(3)
    env = rng.exponential(size=400)
    env[100:104] *= 1e3
    env[250:253] *= 1e3
    env[180] = np.nan
    ref = env.copy()
    ref[1:-1] = np.median(np.stack([env[:-2], env[1:-1], env[2:]]), axis=0)
    lo, hi = np.minimum(env[:-2], env[1:-1]), np.maximum(env[:-2], env[1:-1])
    assert _same(np.maximum(lo, np.minimum(hi, env[2:])), ref[1:-1])
    env[180] = 1.0
    d = dsp.detect_block_onsets(env, FS, 48, threshold_db=12.0, noise_power=1.0, hold_blocks=50)
    assert d.onsets.tolist() == [100, 249]  # block 249 is 3 dB over the floor: traced back to it


def _propagate_per_sensor(r, g, sig):
    """Reference: the exact solver's direction Jacobian by one pair of kernel calls per sensor."""
    h = 1e-6 * g.aperture_m
    jac = np.empty((r.shape[0], 3, r.shape[1]))
    for k in range(r.shape[1]):
        rp, rm = r.copy(), r.copy()
        rp[:, k] += h
        rm[:, k] -= h
        sp = solver.solve(rp, g, "exact", sigma_m=sig, consistency_tol=math.inf)
        sm = solver.solve(rm, g, "exact", sigma_m=sig, consistency_tol=math.inf)
        jac[:, :, k] = (sp.direction - sm.direction) / (2 * h)
    return jac


def test_exact_covariance_from_one_call_matches_per_sensor_calls():
    g = solver.regular_tetrahedron(0.05)
    u = random_directions(5, seed=2)
    rng = np.random.default_rng(4)
    r = np.stack([solver.far_field_range_differences(v, g) for v in u]) + rng.normal(0, 1e-5, (5, 4))
    sig = np.full(5, 1e-5)
    s = solver.solve(r, g, "exact", sigma_m=sig)
    jac = _propagate_per_sensor(r, g, sig)
    az, el = s.azimuth, s.elevation
    e_az = np.stack([-np.sin(az), np.cos(az), np.zeros_like(az)], axis=1)
    e_el = np.stack([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], axis=1)
    az_std = sig * np.linalg.norm(np.einsum("ni,nik->nk", e_az, jac), axis=1) / np.cos(el)
    el_std = sig * np.linalg.norm(np.einsum("ni,nik->nk", e_el, jac), axis=1)
    assert _same(s.azimuth_std, az_std) and _same(s.elevation_std, el_std)


def _echo_free_stop_reference(bb, start, open_end, s0, chunk, chi2=30.0, backoff=2):
    """End of the part of a ping where every channel's carrier phase stays constant.

    The gate [start, open_end) holds the direct arrival on every channel. After
    it, the baseband is cut into chunks; the window is extended over every chunk
    before the first change of the channels' relative phases (an echo, or the
    end of the direct pulse with an echo still on). Changes are found by binary
    segmentation: for each split of the chunks, the phase of the sum after it
    against the sum before it, each channel weighted by the inverse variance of
    that difference, common phase removed, gives a chi-square statistic; the
    best split above :data:`chi2` cuts the window, and the part before it
    is searched again.
    """
    n = bb.shape[0]
    n_chunks = (n - open_end) // chunk
    if n_chunks <= 0:
        return open_end
    u0 = bb[start:open_end].sum(axis=0)
    m = bb[open_end:open_end + n_chunks * chunk].reshape(n_chunks, chunk, -1).sum(axis=1)
    n0 = open_end - start
    end = n_chunks
    while end > 0:
        cum = np.cumsum(m[:end], axis=0)
        u = u0 + np.vstack([np.zeros((1, m.shape[1])), cum[:-1]])  # before split t = 0..end-1
        v = cum[-1] - (u - u0)  # chunks t..end-1
        nu = (n0 + chunk * np.arange(end))[:, None]
        nv = (chunk * (end - np.arange(end)))[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            var = s0 * nv / (2.0 * np.abs(v) ** 2) + s0 * nu / (2.0 * np.abs(u) ** 2)
            w = np.where(np.isfinite(var) & (var > 0), 1.0 / var, 0.0)
        z = v * np.conj(u)
        d = np.angle(z)
        common = np.angle(np.sum(w * np.exp(1j * d), axis=1))
        r = np.angle(np.exp(1j * (d - common[:, None])))
        stat = np.sum(w * r * r, axis=1)
        t = int(np.argmax(stat))
        if not stat[t] > chi2:
            break
        end = max(0, t - backoff)
    return open_end + end * chunk


def test_echo_free_stop_is_the_numpy_loops():
    """The kernel's window end is the numpy binary segmentation's, on pings with and without a
    surface echo, at several SNRs (some windows are cut by the echo, some run to the end)."""
    us = random_directions(12, seed=11)
    cut = full = 0
    for k, u in enumerate(us):
        echo = None if k % 3 == 0 else (2e-4 + 1e-4 * k, -0.8, us[(k + 1) % 12])
        x, _ = pinger_capture(POS, u, C_WATER, FS, snr_db=[10.0, 20.0, 40.0][k % 3], echo=echo, seed=k)
        start, _, bb = dsp.pinger_gate(x, FS, F0, POS, C_WATER)
        p_noise, s0 = core_pinger._baseband_noise(bb, start, FS, 0.4 * F0)
        for open_end in (start + 40, start + 80):
            chunk = 13
            ref = _echo_free_stop_reference(bb, start, open_end, s0, chunk)
            assert dsp.echo_free_stop(bb, start, open_end, s0, chunk) == ref
            n_chunks = (bb.shape[0] - open_end) // chunk
            cut += ref < open_end + n_chunks * chunk
            full += ref == open_end + n_chunks * chunk
    assert cut >= 4 and full >= 4, (cut, full)


def test_echo_free_stop_errors():
    x = _captures(1)[0]
    bb = dsp.baseband(x, FS, F0, 0.4 * F0)
    with pytest.raises(ValueError, match="must satisfy 0 <= start <= open_end"):
        dsp.echo_free_stop(bb, 50, 10, np.ones(4), 13)
    with pytest.raises(ValueError, match="noise_level must be 4 finite levels"):
        dsp.echo_free_stop(bb, 10, 50, np.ones(3), 13)
    with pytest.raises(ValueError, match="baseband must be complex"):
        dsp.echo_free_stop(x, 10, 50, np.ones(4), 13)


def _narrowband_carrier_plain(x, fs):
    """The carrier test as first written: numpy's |X|**2 summed over the channels."""
    from scipy import fft as sfft

    n = min(x.shape[0], int(round(5e-3 * fs)))
    if n < 32:
        return 0.0
    nf = 1 << int(math.ceil(math.log2(4 * n)))
    p = np.sum(np.abs(sfft.rfft(x[:n] * np.hanning(n)[:, None], nf, axis=0)) ** 2, axis=1)
    f = np.fft.rfftfreq(nf, 1 / fs)
    p[f < 20] = 0
    f0 = float(f[int(np.argmax(p))])
    if f0 <= 0:
        return 0.0
    return f0 if p[np.abs(f - f0) <= 0.1 * f0].sum() >= 0.8 * p.sum() else 0.0


@pytest.mark.parametrize("m", [2, 3, 4, 6])
def test_narrowband_carrier_is_the_plain_test(m):
    from tetraloc.pipelines.core.ping import narrowband_carrier

    rng = np.random.default_rng(m)
    t = np.arange(2400) / FS
    burst = np.sin(2 * np.pi * F0 * t)[:, None] * np.ones(m)
    chirp = np.sin(2 * np.pi * (5e3 * t + 0.5 * 6e6 * t ** 2))[:, None] * np.ones(m)
    for x, want in ((burst + 0.05 * rng.standard_normal((2400, m)), "tone"),
                    (chirp + 0.05 * rng.standard_normal((2400, m)), "broadband"),
                    (rng.standard_normal((2400, m)), "broadband"),
                    (burst[:20], "short")):
        got, ref = narrowband_carrier(x, FS), _narrowband_carrier_plain(x, FS)
        assert got == ref, (want, got, ref)
        assert (got > 0) == (want == "tone"), (want, got)
