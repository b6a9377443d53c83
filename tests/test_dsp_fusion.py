"""Pair delays -> channel delays: exact recovery, offset invariance, quality figures."""

from __future__ import annotations

import numpy as np
import pytest
from dsp_signals import C_AIR, tetra_positions
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tetraloc import dsp

#: float64 round-off on delays of order 1e-3 s
ATOL_S = 1e-15

taus = arrays(np.float64, 4, elements=st.floats(-1e-3, 1e-3))


def _pairs(tau):
    pr = dsp.channel_pairs(len(tau))
    return tau[pr[:, 0]] - tau[pr[:, 1]]


def _ref_fuse(d, m):
    """Reference: normal equations of the complete graph, A^T A = m I - 1 1^T, sum-zero."""
    pr = dsp.channel_pairs(m)
    A = np.zeros((len(pr), m))
    A[np.arange(len(pr)), pr[:, 0]] = 1.0
    A[np.arange(len(pr)), pr[:, 1]] = -1.0
    return A.T @ d / m


@given(tau=taus, offset=st.floats(-1.0, 1.0))
def test_consistent_pairs_give_the_channel_delays_and_zero_residual(tau, offset):
    f = dsp.fuse_pair_delays(_pairs(tau + offset))
    np.testing.assert_allclose(f.delays_s, tau - tau.mean(), atol=1e-12)
    assert abs(f.delays_s.sum()) < 1e-12
    assert f.residual_rms_s < 1e-12
    assert f.max_loop_closure_s < 1e-12


@given(d=arrays(np.float64, 6, elements=st.floats(-1e-3, 1e-3)))
def test_fusion_matches_the_normal_equations(d):
    f = dsp.fuse_pair_delays(d)
    np.testing.assert_allclose(f.delays_s, _ref_fuse(d, 4), atol=1e-12)
    res = d - _pairs(f.delays_s)
    assert f.residual_rms_s == pytest.approx(np.sqrt(np.mean(res**2)), abs=1e-15)


def test_one_bad_pair_shows_in_residual_and_loop_closure():
    tau = np.array([1e-4, -2e-4, 0.5e-4, 0.5e-4])
    d = _pairs(tau)
    d[2] += 3e-5  # pair (0, 3) off (a wrong peak, multipath)
    f = dsp.fuse_pair_delays(d)
    clos = dict(zip(map(tuple, f.triangles.tolist()), f.loop_closure_s, strict=True))
    # the triangles containing pair (0, 3) close by -3e-5, the other by 0
    assert clos[(0, 1, 3)] == pytest.approx(-3e-5) and clos[(0, 2, 3)] == pytest.approx(-3e-5)
    assert clos[(0, 1, 2)] == pytest.approx(0.0, abs=ATOL_S)
    assert clos[(1, 2, 3)] == pytest.approx(0.0, abs=ATOL_S)
    assert f.max_loop_closure_s == pytest.approx(3e-5)
    # hat matrix A A^+ = A A^T / 4 has diagonal 1/2, so one error e leaves a residual
    # of squared norm e^2 (1 - 1/2): RMS over the six pairs e / sqrt(12)
    assert f.residual_rms_s == pytest.approx(3e-5 / np.sqrt(12.0))


def test_missing_pairs_of_a_dead_channel_leave_three_channels():
    tau = np.array([1e-4, -2e-4, 0.5e-4, 0.5e-4])
    d = _pairs(tau)
    d[[2, 4, 5]] = np.nan  # every pair with channel 3
    f = dsp.fuse_pair_delays(d)
    assert np.isnan(f.delays_s[3])
    np.testing.assert_allclose(f.delays_s[:3], tau[:3] - tau[:3].mean(), atol=1e-15)
    assert f.n_pairs_used == 3
    assert np.isfinite(f.loop_closure_s[0]) and np.all(np.isnan(f.loop_closure_s[1:]))


def test_batch_rows_match_single_rows():
    rng = np.random.default_rng(0)
    d = rng.normal(0, 1e-4, (5, 6))
    fb = dsp.fuse_pair_delays(d)
    for n in range(5):
        np.testing.assert_allclose(fb.delays_s[n], dsp.fuse_pair_delays(d[n]).delays_s)


def test_far_field_consistency_is_one_for_a_plane_wave():
    pos = tetra_positions(0.1)
    u = np.array([0.3, -0.5, 0.81])
    u /= np.linalg.norm(u)
    tau = -(pos @ u) / C_AIR + 0.123
    q, g = dsp.far_field_consistency(tau, pos, C_AIR)
    assert q == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(-g / np.linalg.norm(g), u, atol=1e-12)
    q2, _ = dsp.far_field_consistency(tau, pos, 1.1 * C_AIR)  # wrong speed shows
    assert q2 == pytest.approx(1.1)


def test_fusion_errors():
    with pytest.raises(ValueError, match="got 5 pair delays"):
        dsp.fuse_pair_delays(np.zeros(5))
    with pytest.raises(ValueError, match="use NaN to mark a missing pair"):
        dsp.fuse_pair_delays([0, 0, 0, 0, 0, np.inf])
