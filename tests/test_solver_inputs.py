"""Bad rows and bad shapes: flagged or refused clearly, never a crash (docs/method.md section 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import solver_reference as ref

from tetraloc.errors import InputError

from tetraloc.solver import (
    METHODS,
    flags,
    range_differences,
    regular_tetrahedron,
    solve,
    solve_degraded,
    solve_delays,
)

G = regular_tetrahedron(0.5)
P = G.positions_m

PER_ROW = ["azimuth", "elevation", "consistency"]
VECTOR = ["direction"]


def batch_with_bad_rows():
    rng = np.random.default_rng(40)
    p = ref.unit(rng.normal(size=(6, 3))) * 3.0
    r = range_differences(p, G)
    bad = {1: np.nan, 3: np.inf, 4: -np.inf}
    for i, v in bad.items():
        r[i, i % 4] = v
    return r, sorted(bad)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("with_sigma", [False, True])
def test_nan_and_inf_rows_are_flagged_and_others_untouched(method, with_sigma):
    r, bad = batch_with_bad_rows()
    kw = {"sigma_m": 1e-4} if with_sigma else {}
    sol = solve(r, G, method, **kw)
    good = [i for i in range(len(r)) if i not in bad]
    for i in bad:
        assert sol.flags[i] & flags.INVALID, (i, flags.flag_names(sol.flags[i]))
        assert not sol.ok[i]
        assert np.all(np.isnan(sol.direction[i])), sol.direction[i]
        for name in PER_ROW + ["range_m"]:
            assert np.isnan(getattr(sol, name)[i]), (name, getattr(sol, name)[i])
        if with_sigma:
            assert np.isnan(sol.azimuth_std[i]) and np.isnan(sol.elevation_std[i])
    for i in good:
        alone = solve(r[i], G, method, **kw)
        assert not sol.flags[i] & flags.INVALID
        assert sol.flags[i] == alone.flags, (i, sol.flags[i], alone.flags)
        assert np.array_equal(sol.direction[i], alone.direction), (i, sol.direction[i])
        assert np.array_equal(sol.range_m[i], alone.range_m, equal_nan=True)
        if with_sigma:
            assert np.isfinite(sol.azimuth_std[i]) and np.isfinite(sol.elevation_std[i])


def test_nan_rows_in_degraded_mode():
    r, bad = batch_with_bad_rows()
    sol = solve_degraded(r[:, :3], G.subset([0, 1, 2]))
    for i in range(len(r)):
        if np.all(np.isfinite(r[i, :3])):
            assert np.all(np.isfinite(sol.direction[i])), i
            assert not sol.flags[i] & flags.INVALID
        else:
            assert sol.flags[i] & flags.INVALID, flags.flag_names(sol.flags[i])
            assert np.all(np.isnan(sol.direction[i])) and np.all(np.isnan(sol.mirror[i]))


@pytest.mark.parametrize("method", METHODS)
def test_all_equal_row_is_degenerate_not_a_crash(method):
    sol = solve(np.full((2, 4), 0.25), G, method)
    assert np.all(sol.flags & flags.DEGENERATE), [flags.flag_names(f) for f in sol.flags]
    assert np.all(np.isnan(sol.direction))


SHAPES = [
    (np.zeros((5, 3)), "got shape (5, 3)"),
    (np.zeros(3), "got shape (3,)"),
    (np.zeros((2, 4, 1)), "got shape (2, 4, 1)"),
    (np.float64(0.1), "got shape ()"),
]


@pytest.mark.parametrize("x,needle", SHAPES, ids=[s[1] for s in SHAPES])
@pytest.mark.parametrize("method", METHODS)
def test_shape_errors_are_clear(x, needle, method):
    with pytest.raises(ValueError) as exc:
        solve(x, G, method)
    msg = str(exc.value)
    assert needle in msg and "(N, 4) or (4,)" in msg and "range_diffs_m" in msg, msg


def test_other_input_errors_are_clear():
    r = np.zeros(4)
    r[0] = 0.1
    with pytest.raises(InputError, match="real numbers"):
        solve(r.astype(complex), G)
    with pytest.raises(InputError, match="numbers"):
        solve(np.array(["a", "b", "c", "d"]), G)
    with pytest.raises(ValueError, match="method must be one of simplex, farfield, exact"):
        solve(r, G, "fast")
    with pytest.raises(ValueError, match="up_vertex must be 'best' or a vertex 0..3"):
        solve(r, G, "simplex", up_vertex=4)
    with pytest.raises(ValueError, match="sigma_m must be finite and >= 0"):
        solve(r, G, sigma_m=-1.0)
    with pytest.raises(ValueError, match="speed of propagation must be a finite positive"):
        solve_delays(r, G, 0.0)
    with pytest.raises(InputError, match="geometry must be an ArrayGeometry"):
        solve(r, P)
    with pytest.raises(ValueError) as exc:
        solve_delays(np.zeros((2, 5)), G, 343.0)
    assert "delays_s" in str(exc.value) and "(N, 4)" in str(exc.value), str(exc.value)
    with pytest.raises(ValueError, match="name the three working ones"):
        solve_degraded(np.zeros(4), G)


@pytest.mark.parametrize("method", METHODS)
def test_single_row_gives_scalar_shaped_outputs(method):
    u = ref.direction(0.7, 0.2)
    r = ref.plane_wave(u, P)
    one = solve(r, G, method, sigma_m=1e-5)
    many = solve(r[None, :], G, method, sigma_m=1e-5)
    assert one.direction.shape == (3,), one.direction.shape
    assert one.alt_direction.shape == (3,)
    for name in ["azimuth", "elevation", "range_m", "consistency", "flags", "up_vertex",
                 "face_elevation", "azimuth_std", "elevation_std", "range_std_m", "alt_range_m"]:
        v = getattr(one, name)
        assert np.shape(v) == (), (name, np.shape(v))
        assert np.shape(getattr(many, name)) == (1,), name
        assert np.array_equal(v, getattr(many, name)[0], equal_nan=True), name
    assert len(one) == 1 and len(many) == 1
    assert float(ref.angle_between(one.direction, u)) <= 64 * np.finfo(float).eps
    # delays in seconds: the same answer
    d = solve_delays(r / 1482.0, G, 1482.0, method)
    assert d.direction.shape == (3,)
    assert float(ref.angle_between(d.direction, u)) <= 1e-12


def test_empty_batch():
    for method in METHODS:
        sol = solve(np.zeros((0, 4)), G, method)
        assert sol.direction.shape == (0, 3) and sol.flags.shape == (0,)


def test_integer_input_is_accepted():
    sol = solve(np.array([1, 0, 0, 0]), regular_tetrahedron(4.0), "farfield")
    assert sol.ok and math.isclose(np.linalg.norm(sol.direction), 1.0)


@pytest.mark.parametrize("method", METHODS)
def test_stds_false_skips_only_the_stds(method):
    """``stds=False``: the same answers to the bit (sigma still drives exact's near/far choice), NaN stds."""
    rng = np.random.default_rng(41)
    p = ref.unit(rng.normal(size=(12, 3))) * rng.uniform(1.0, 30.0, size=(12, 1))
    r = range_differences(p, G) + 1e-4 * rng.standard_normal((12, 4))
    full = solve(r, G, method, sigma_m=1e-4)
    bare = solve(r, G, method, sigma_m=1e-4, stds=False)
    for k in ("direction", "azimuth", "elevation", "range_m", "consistency", "flags"):
        np.testing.assert_array_equal(getattr(bare, k), getattr(full, k), err_msg=k)
    assert np.all(np.isfinite(full.azimuth_std))
    assert np.all(np.isnan(bare.azimuth_std)) and np.all(np.isnan(bare.elevation_std))
    assert np.all(np.isnan(bare.range_std_m))
