"""The SIMD four-sensor kernels (batches of SIMD_MIN_ROWS rows or more) against the row-by-row
kernels (smaller batches): the same outputs to round-off, the same flags, NaN rows and up
vertices exactly, including rows with NaN, inf, equal readings and clipped readings."""

from __future__ import annotations

import numpy as np
import pytest

from tetraloc.solver import ArrayGeometry, far_field_range_differences, regular_tetrahedron, solve
from tetraloc.solver._solve import SIMD_MIN_ROWS

G = regular_tetrahedron(0.5)
N = SIMD_MIN_ROWS + 1000
#: directions are unit vectors: a few ulps of 1
DIR_ABS = 1e-14
#: the face angle is sqrt(1 - hn^2) near hn = 1, which turns an ulp of hn into sqrt(ulp)
FACE_ABS = 1e-7


def _rows(geometry: ArrayGeometry, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(N, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = far_field_range_differences(u, geometry) + rng.normal(0, 1e-3, (N, 4)) * rng.uniform(0, 1, (N, 1)) ** 4
    r += rng.normal(0, 5.0, (N, 1))  # any common offset
    r[:200] = rng.normal(size=(200, 4)) * 0.5  # inconsistent, often clipped
    r[200] = np.nan
    r[201, 2] = np.inf
    r[202, 0] = -np.inf
    r[203] = 1.0  # equal readings: no direction
    r[204] = 0.0
    poles = np.array([[0, 0, 1.0], [0, 0, -1.0], [1, 0, 0], [-1, 0, 0], [0, -1, 0]])
    r[205:210] = far_field_range_differences(poles, geometry)
    return r


def _in_blocks(r, geometry, method, **kw):
    parts = [solve(r[i:i + SIMD_MIN_ROWS // 4], geometry, method, **kw) for i in range(0, N, SIMD_MIN_ROWS // 4)]
    return {f: np.concatenate([getattr(p, f) for p in parts]) for f in
            ("direction", "azimuth", "elevation", "consistency", "flags", "up_vertex", "face_elevation")}


def _same_nan(a, b):
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))


@pytest.mark.parametrize("method, up", [("farfield", "best"), ("simplex", "best"), ("simplex", 2)])
@pytest.mark.parametrize("parallel", [False, True])
def test_simd_kernels_match_row_kernels(method, up, parallel):
    rng = np.random.default_rng(3)
    geometries = [G, ArrayGeometry(G.positions_m + rng.normal(0, 0.0005, (4, 3)))]
    for seed, g in enumerate(geometries):
        r = _rows(g, seed)
        kw = {"up_vertex": up} if method == "simplex" else {}
        big = solve(r, g, method, parallel=parallel, **kw)
        ref = _in_blocks(r, g, method, **kw)
        np.testing.assert_array_equal(big.flags, ref["flags"])
        np.testing.assert_array_equal(big.up_vertex, ref["up_vertex"])
        for f in ("direction", "azimuth", "elevation", "consistency", "face_elevation"):
            _same_nan(getattr(big, f), ref[f])
        ok = ~np.isnan(ref["azimuth"])
        assert ok.sum() > N - 20
        np.testing.assert_allclose(big.direction[ok], ref["direction"][ok], rtol=0, atol=DIR_ABS)
        np.testing.assert_allclose(big.elevation[ok], ref["elevation"][ok], rtol=0, atol=DIR_ABS)
        np.testing.assert_allclose(big.consistency[ok], ref["consistency"][ok], rtol=1e-13, atol=0)
        # azimuth: where the horizontal part is not itself round-off (the poles), to round-off
        # of the angle, modulo 2 pi
        horiz = np.hypot(ref["direction"][:, 0], ref["direction"][:, 1]) > 1e-6
        d_az = (big.azimuth - ref["azimuth"] + np.pi) % (2 * np.pi) - np.pi
        assert np.max(np.abs(d_az[ok & horiz])) <= 1e-13
        assert np.all((big.azimuth[ok] >= 0) & (big.azimuth[ok] < 2 * np.pi))
        if method == "simplex":
            fe = ~np.isnan(ref["face_elevation"])
            np.testing.assert_allclose(big.face_elevation[fe], ref["face_elevation"][fe], rtol=0, atol=FACE_ABS)


def test_exact_build_for_four_sensors_matches_the_general_build():
    """``exact4`` (the sensor count compiled in, its loops unrolled) against the build that reads
    the count from the rows, on near and far sources with and without a given noise: the same
    flags, NaN rows and choices of solution; values to round-off of the Gauss-Newton's stopping
    point (its steps stop at a few ulps, which the order of the sums moves). Serial builds only:
    the parallel ones run the same source on chunks of rows, and the general one's parallel build
    takes one to two minutes to compile for this test alone."""
    parallel = 0
    from tetraloc.solver import _kernels as K
    from tetraloc.solver._solve import _prepared, _prepared_exact

    g = regular_tetrahedron(0.1)
    rng = np.random.default_rng(11)
    n = 3000
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    src = u * np.exp(rng.uniform(np.log(0.15), np.log(100), n))[:, None]
    d = np.linalg.norm(src[:, None, :] - g.centred_m[None], axis=2)
    r = np.ascontiguousarray(d - d[:, :1] + rng.normal(0, 1e-5, (n, 4)))
    r[0] = np.nan
    r[1] = 0.0
    prep = _prepared(g)
    ainv, sq = _prepared_exact(g)
    for sig in (np.zeros(n), np.full(n, 1e-5)):
        outs = []
        for kernels in (K.exact, K.exact4):
            o = [np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n), np.zeros(n, np.uint16), np.empty(n),
                 np.empty((n, 3)), np.empty(n)]
            kernels[parallel](r, prep.centred, ainv, sq, prep.pinv, prep.gram, sig, np.inf, 0.0, 0.25, *o)
            outs.append(o)
        (d0, az0, el0, q0, f0, rg0, alt0, altr0), (d1, az1, el1, q1, f1, rg1, alt1, altr1) = outs
        np.testing.assert_array_equal(f0, f1)
        for a, b in ((d0, d1), (rg0, rg1), (alt0, alt1), (altr0, altr1)):
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        ok = ~np.isnan(d0[:, 0])
        assert ok.sum() >= n - 2
        np.testing.assert_allclose(d1[ok], d0[ok], rtol=0, atol=1e-10)
        fin = np.isfinite(rg0)
        assert fin.sum() > n // 4  # near sources with a reported range are in the test
        np.testing.assert_allclose(rg1[fin], rg0[fin], rtol=1e-7)
