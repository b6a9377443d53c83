"""``solve(..., out=)``: a batch solved into an earlier solution's arrays gives, to the bit, what a
new solve gives, for every method, on both sides of the SIMD and parallel thresholds; and an out
that cannot take the batch is refused before anything is written."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tetraloc.errors import InputError
from tetraloc.solver import METHODS, far_field_range_differences, regular_tetrahedron, solve
from tetraloc.solver._solve import SIMD_MIN_ROWS

G = regular_tetrahedron(0.5)
FIELDS = ("direction", "azimuth", "elevation", "range_m", "consistency", "flags", "up_vertex",
          "face_elevation", "alt_direction", "alt_range_m", "azimuth_std", "elevation_std", "range_std_m")


def _rows(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = far_field_range_differences(u, G) + rng.normal(0, 1e-3, (n, 4))
    r[0] = np.nan  # INVALID rows, written with NaN, also into a used out
    r[1] = 0.25  # DEGENERATE
    r[2] = rng.normal(size=4)  # inconsistent (simplex: clipped)
    return r


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("n, parallel", [(50, False), (SIMD_MIN_ROWS + 17, False), (SIMD_MIN_ROWS + 17, True)])
def test_out_gives_the_new_solve_bit_for_bit(method, n, parallel):
    r = _rows(n, 1)
    if method == "exact":
        r = r[:300] if n > 50 else r  # the exact solver is slow; its path has no SIMD variant
    kw = dict(parallel=parallel, sigma_m=1e-3) if method != "exact" else dict(parallel=parallel)
    fresh = solve(r, G, method, **kw)
    # an out filled with other rows' values (and NaN rows where this batch has good ones)
    used = solve(_rows(len(r), 2)[::-1].copy(), G, method, **kw)
    got = solve(r, G, method, out=used, **kw)
    assert got.direction is used.direction and got.flags is used.flags
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(got, f), getattr(fresh, f), err_msg=f)


def test_out_is_refused_when_it_cannot_take_the_batch():
    r = _rows(40, 3)
    far = solve(r, G, "farfield")
    before = far.direction.copy()
    with pytest.raises(InputError, match="out holds a 'farfield' solution.*method='simplex'"):
        solve(r, G, "simplex", out=far)
    with pytest.raises(InputError, match=r"out.direction cannot take 39 rows.*shape \(39, 3\)"):
        solve(r[1:], G, "farfield", out=far)
    with pytest.raises(InputError, match="works with batches"):
        solve(r[5], G, "farfield", out=far)
    with pytest.raises(InputError, match="out must be a Solution"):
        solve(r, G, "farfield", out={"direction": far.direction})
    # an out from a single-row solve holds 0-d values, not arrays for rows
    with pytest.raises(InputError, match="works with batches"):
        solve(r[:1], G, "farfield", out=solve(r[5], G, "farfield"))
    ro = far.azimuth.copy()
    ro.flags.writeable = False
    with pytest.raises(InputError, match="out.azimuth cannot take 40 rows: it must be a writeable"):
        solve(r, G, "farfield", out=dataclasses.replace(far, azimuth=ro))
    # an out whose arrays overlap the input would overwrite it while it is read
    buf = np.empty(40 * 5)
    rr = buf[: 40 * 4].reshape(40, 4)
    rr[:] = r
    overlap = dataclasses.replace(far, azimuth=buf[40 * 4 - 20: 40 * 5 - 20])
    with pytest.raises(InputError, match="out.azimuth overlaps range_diffs_m"):
        solve(rr, G, "farfield", out=overlap)
    with pytest.raises(InputError, match="out.elevation and out.azimuth share memory"):
        solve(r, G, "farfield", out=dataclasses.replace(far, elevation=far.azimuth))
    np.testing.assert_array_equal(far.direction, before)  # nothing was written on the way
    np.testing.assert_array_equal(rr, r)
