"""solver.fixed_range_fits: the exact model with the range held, against a plain numpy Gauss-Newton."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tetraloc import solver
from tetraloc.errors import InputError


def _reference(meas, g, r, az, el, iterations=30):
    """Undamped Gauss-Newton in (az, el) with numeric derivatives: the direction of a source held at
    range ``r`` that best fits the range differences ``meas`` (common offset removed), and its RSS."""
    def resid(a, e):
        u = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
        res = meas - solver.range_differences(g.centroid_m + r * u, g)
        return res - res.mean(axis=1, keepdims=True)

    h = 1e-7
    a, e = az.copy(), el.copy()
    for _ in range(iterations):
        f = resid(a, e)
        ja, je = (resid(a + h, e) - f) / h, (resid(a, e + h) - f) / h
        s11, s12, s22 = np.sum(ja * ja, 1), np.sum(ja * je, 1), np.sum(je * je, 1)
        b1, b2 = -np.sum(ja * f, 1), -np.sum(je * f, 1)
        det = s11 * s22 - s12 * s12
        a, e = a + (s22 * b1 - s12 * b2) / det, e + (s11 * b2 - s12 * b1) / det
    f = resid(a, e)
    return a, e, np.sum(f * f, axis=1)


@pytest.mark.parametrize("edge_m, true_range_m", [(0.1, 2.0), (0.2, 1.0), (0.05, 30.0)])
def test_fixed_range_fits_equal_the_reference(edge_m, true_range_m):
    g = solver.regular_tetrahedron(edge_m)
    rng = np.random.default_rng(1)
    az = np.linspace(0.1, 6.0, 7)
    el = np.linspace(-0.6, 0.8, 7)
    u = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    meas = solver.range_differences(true_range_m * u, g) + 1e-5 * edge_m * rng.standard_normal((7, 4))
    far = solver.solve(meas, g, "farfield")
    k = edge_m / 0.1
    ranges = np.array([0.5 * k, 1.0 * k, true_range_m, 10.0 * k, np.inf])
    d, rss = solver.fixed_range_fits(meas, g, ranges, far.direction)
    assert d.shape == (7, 5, 3) and rss.shape == (7, 5)
    for j, r in enumerate(ranges):
        if not math.isfinite(r):  # the far field: the far-field solver's own answer
            np.testing.assert_allclose(d[:, j], far.direction, atol=1e-9)
            continue
        a, e, x2 = _reference(meas, g, r, far.azimuth, far.elevation)
        got_a = np.arctan2(d[:, j, 1], d[:, j, 0])
        got_e = np.arcsin(d[:, j, 2])
        assert np.max(np.abs((got_a - a + np.pi) % (2 * np.pi) - np.pi)) < 1e-7
        assert np.max(np.abs(got_e - e)) < 1e-7
        np.testing.assert_allclose(rss[:, j], x2, rtol=1e-5, atol=1e-18)
    # at the true range the fit is as good as the noise (one degree of freedom: other ranges may be too)
    assert np.all(rss[:, 2] < 10 * (1e-5 * edge_m) ** 2 * 3)


def test_fixed_range_fits_one_row_and_errors():
    g = solver.regular_tetrahedron(0.1)
    u = solver.direction_vector(0.3, 0.2)
    d, rss = solver.fixed_range_fits(solver.range_differences(2.0 * u, g), g, [2.0], u)
    assert d.shape == (1, 3) and rss.shape == (1,)
    np.testing.assert_allclose(d[0], u, atol=1e-9)
    assert rss[0] < 1e-20
    with pytest.raises(InputError, match="ranges_m must be one or more ranges > 0"):
        solver.fixed_range_fits(np.zeros(4), g, [0.0], u)
    with pytest.raises(InputError, match=r"start_directions must be one unit vector per row, shape \(2, 3\)"):
        solver.fixed_range_fits(np.zeros((2, 4)), g, [1.0], u)
    with pytest.raises(InputError, match="iterations must be an integer >= 1"):
        solver.fixed_range_fits(np.zeros(4), g, [1.0], u, iterations=0)
