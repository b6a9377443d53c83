"""Narrowband pinger: carrier-phase delays on the leading edge, whole-cycle
resolution, and the gate that keeps a surface echo out."""

from __future__ import annotations

import math

import numpy as np
import pytest
from dsp_signals import C_WATER, pinger_capture, random_directions, tetra_positions
from hypothesis import given
from hypothesis import strategies as st

from tetraloc import dsp

FS = 192_000.0
F0 = 37_500.0
EDGE_M = 0.05
POS = tetra_positions(EDGE_M)
PERIOD_S = 1.0 / F0
#: Direction budget of the water case (pipeline requirement), median over directions.
MEDIAN_DIR_TOL_DEG = 0.2
#: Without a gate the echo (0.8 of the direct amplitude) pulls the phase by
#: degrees; the test insists the gate matters by at least this much.
UNGATED_MEDIAN_MIN_DEG = 1.0
#: Surface echo: 0.5 ms excess delay (e.g. 2 m depth, 10 m range), reflection -0.8.
ECHO_DELAY_S = 5e-4
ECHO_AMP = -0.8
#: Leading-edge window: the echo's excess delay less the transit (34 us), the
#: baseband filter's half response (~0.06 ms at 15 kHz) and a margin.
WINDOW_S = 3.5e-4
N_DIRECTIONS = 80
#: Coarse (envelope) delay error, in periods, under which the cycles are always right.
COARSE_ERR = 0.15


def _angle_deg(delays_s, u):
    _, g = dsp.far_field_consistency(delays_s, POS, C_WATER)
    uh = -g / np.linalg.norm(g)
    return math.degrees(math.acos(min(1.0, float(uh @ u))))


def _echo_dir(u):
    return np.array([u[0], u[1], -u[2]])  # image in a horizontal surface


def test_spacing_exceeds_half_a_wavelength():
    """The premise of the cycle resolution: |tau_ij| can exceed half a period."""
    assert EDGE_M > 0.5 * C_WATER / F0
    assert EDGE_M / C_WATER > 0.5 * PERIOD_S


def test_pinger_with_surface_echo_gated_leading_edge():
    """37.5 kHz, 0.05 m tetrahedron, 192 kHz, 4 ms pulses, SNR 20 dB, echo while the pulse is on."""
    angs, ungated, wrong_cycles, margins = [], [], 0, []
    for n, u in enumerate(random_directions(N_DIRECTIONS, seed=5)):
        block, tau = pinger_capture(POS, u, C_WATER, FS, f_hz=F0, pulse_s=4e-3, snr_db=20.0,
                                    echo=(ECHO_DELAY_S, ECHO_AMP, _echo_dir(u)), seed=n)
        p = dsp.pinger_delays(block, FS, F0, POS, C_WATER, window_s=WINDOW_S)
        truth = tau - tau.mean()
        wrong_cycles += int(np.max(np.abs(p.delays_s - truth)) > 0.5 * PERIOD_S)
        angs.append(_angle_deg(p.delays_s, u))
        margins.append(p.resolution.margin)
        # the same estimator over the whole pulse (no gate): the echo is inside
        whole = (int(2e-3 * FS) - 20, int(6e-3 * FS) + 20)
        q = dsp.pinger_delays(block, FS, F0, POS, C_WATER, window=whole)
        ungated.append(_angle_deg(q.delays_s, u))
    med, p90 = np.median(angs), np.percentile(angs, 90)
    print(f"gated: median {med:.3f} deg, p90 {p90:.3f} deg, wrong cycles {wrong_cycles}/"
          f"{N_DIRECTIONS}, min margin {min(margins):.1f}; ungated median {np.median(ungated):.2f} deg")
    assert wrong_cycles == 0
    assert med < MEDIAN_DIR_TOL_DEG
    assert np.median(ungated) > UNGATED_MEDIAN_MIN_DEG


def test_pinger_delays_without_echo_and_with_a_long_window_are_near_the_bound():
    """No echo, 3 ms of pulse in the gate: the phase error shrinks as 1/sqrt(window)."""
    angs = []
    for n, u in enumerate(random_directions(30, seed=6)):
        block, tau = pinger_capture(POS, u, C_WATER, FS, f_hz=F0, snr_db=20.0, seed=100 + n)
        p = dsp.pinger_delays(block, FS, F0, POS, C_WATER, window_s=3e-3)
        angs.append(_angle_deg(p.delays_s, u))
        assert p.resolution.consistency == pytest.approx(1.0, abs=0.02)
        assert np.all(p.coherence > 0.95)
    print(f"3 ms window: median {np.median(angs):.3f} deg")
    assert np.median(angs) < MEDIAN_DIR_TOL_DEG / 2


def test_carrier_offset_scales_delays_but_not_direction():
    u = random_directions(1, seed=9)[0]
    block, tau = pinger_capture(POS, u, C_WATER, FS, f_hz=F0 * 1.01, snr_db=40.0, seed=3)
    p = dsp.pinger_delays(block, FS, F0, POS, C_WATER, refine_carrier=True)
    assert p.carrier_hz == pytest.approx(F0 * 1.01, rel=1e-3)
    assert _angle_deg(p.delays_s, u) < MEDIAN_DIR_TOL_DEG


@given(az=st.floats(0, 2 * math.pi), el=st.floats(-1.5, 1.5), seed=st.integers(0, 1000))
def test_resolve_cycles_recovers_exact_delays(az, el, seed):
    """Exact delays wrapped into one period, coarse delays off by up to COARSE_ERR periods.

    Moving channel k by one period changes the coarse misfit by
    T^2 (3/4 + 2 (d_k - mean d) / T) for coarse errors d: positive whenever
    |d_k - mean d| < 3T/8, which errors within +-0.15 T guarantee (7/4 * 0.15 T
    = 0.26 T), whatever the far-field consistency says. Larger coarse errors
    are left to the consistency, which cannot separate the directions where a
    one-cycle slip keeps |g| c = 1 (an ambiguity of four sensors more than half
    a wavelength apart).
    """
    u = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    tau = -(POS @ u) / C_WATER
    rng = np.random.default_rng(seed)
    wrapped = (tau + 0.5 * PERIOD_S) % PERIOD_S - 0.5 * PERIOD_S
    coarse = tau + rng.uniform(-COARSE_ERR, COARSE_ERR, 4) * PERIOD_S + 1e-3
    r = dsp.resolve_cycles(wrapped, coarse, F0, POS, C_WATER)
    np.testing.assert_allclose(r.delays_s, tau - tau.mean(), atol=1e-12)
    assert r.consistency == pytest.approx(1.0, abs=1e-9)


def test_phase_pair_delays_sign():
    """Channel 1 later than channel 0 by 0.2 period: tau_01 = -0.2 T."""
    t = np.arange(4000) / FS
    x = np.stack([np.cos(2 * np.pi * F0 * t), np.cos(2 * np.pi * F0 * (t - 0.2 * PERIOD_S))], axis=1)
    bb = dsp.baseband(x, FS, F0, 10_000.0)
    d, coh = dsp.phase_pair_delays(bb, F0, start=500, stop=3500)
    assert d[0] / PERIOD_S == pytest.approx(-0.2, abs=1e-6)
    assert coh[0] == pytest.approx(1.0, abs=1e-6)


def test_pinger_errors():
    u = random_directions(1, seed=1)[0]
    block, _ = pinger_capture(POS, u, C_WATER, FS, snr_db=20.0)
    with pytest.raises(ValueError, match="positions_m has 3 sensors but the block has 4"):
        dsp.pinger_delays(block, FS, F0, POS[:3], C_WATER)
    with pytest.raises(ValueError, match="below fs_hz / 2"):
        dsp.baseband(block, FS, 100_000.0, 10_000.0)
    with pytest.raises(ValueError, match="no channel rose"):
        dsp.pinger_delays(block, FS, F0, POS, C_WATER, start=0, stop=300)
    with pytest.raises(ValueError, match="speed of propagation must be a finite positive"):
        dsp.resolve_cycles(np.zeros(4), np.zeros(4), F0, POS, 0.0)


def test_pinger_gate_energy_and_channel_phases_match_numpy():
    """``PingerDelays.gate_energy`` is the gate's sum of |b|^2, and the fused channel phases are
    ``fuse_pair_delays`` of the unwrapped pairs (the kernels' results, to round-off)."""
    u = random_directions(1, 11)[0]
    x, _ = pinger_capture(POS, u, C_WATER, FS, snr_db=25.0, seed=11)
    pdl = dsp.pinger_delays(x, FS, F0, POS, C_WATER)
    bb = dsp.baseband(x, FS, F0, 0.4 * F0)
    seg = bb[pdl.start:pdl.stop]
    np.testing.assert_allclose(pdl.gate_energy, np.sum(np.abs(seg) ** 2, axis=0), rtol=1e-12)
    wrapped, _ = dsp.phase_pair_delays(bb, pdl.carrier_hz, start=pdl.start, stop=pdl.stop)
    period = 1.0 / pdl.carrier_hz
    got = dsp.channel_phase_delays(wrapped, 4, period)
    pr = dsp.channel_pairs(4)
    f = np.concatenate([[0.0], -wrapped[:3]])
    fd = f[pr[:, 0]] - f[pr[:, 1]]
    ref = dsp.fuse_pair_delays(fd + ((wrapped - fd + 0.5 * period) % period - 0.5 * period))
    np.testing.assert_allclose(got.delays_s, ref.delays_s, rtol=0, atol=1e-12 * period)
    assert float(got.residual_rms_s) == pytest.approx(float(ref.residual_rms_s), rel=1e-6, abs=1e-16)
    np.testing.assert_allclose(got.loop_closure_s, ref.loop_closure_s, rtol=0, atol=1e-15)
    assert int(got.n_pairs_used) == 6
