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
