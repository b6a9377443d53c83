"""Monte-Carlo check of docs/method.md section 3 (Cramer-Rao bound) and of the reported uncertainties."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import solver_reference as ref

from tetraloc import solver
from tetraloc.errors import InputError
from tetraloc.solver import angular_rms_bound, regular_tetrahedron, solve
from tetraloc.solver._solve import SIMD_MIN_ROWS

G = regular_tetrahedron(0.5)
P = G.positions_m
R = G.circumradius_m

TRIALS = 20000
SIGMA_M = 1e-4  # sigma / R = 3.3e-4: small enough that second-order effects are ~1e-4 relative
#: A sample RMS over N trials of a 2-dof chi-square has relative standard error
#: 1 / (2 sqrt(N)) = 0.35 % for N = 20000, a sample standard deviation 1/sqrt(2N) = 0.5 %;
#: 3 % is 6 to 8 standard errors: a real discrepancy fails, chance does not.
MC_RTOL = 0.03
#: The reported standard deviations are first-order propagation by central
#: differences (step 1e-6 of the aperture): exact to ~1e-6 for a linear estimator.
PROPAGATION_RTOL = 1e-3


def noisy_rows(u, seed):
    rng = np.random.default_rng(seed)
    r = ref.plane_wave(u, P)
    return r + rng.normal(scale=SIGMA_M, size=(TRIALS, 4))


def test_farfield_total_angular_rms_is_the_cramer_rao_bound():
    rng = np.random.default_rng(50)
    u = ref.unit(rng.normal(size=(TRIALS, 3)))  # a fresh direction each trial
    r = ref.plane_wave(u, P) + rng.normal(scale=SIGMA_M, size=(TRIALS, 4))
    sol = solve(r, G, "farfield")
    rms = float(np.sqrt(np.mean(ref.angle_between(sol.direction, u) ** 2)))
    bound = math.sqrt(1.5) * SIGMA_M / R
    ratio = rms / bound
    assert abs(ratio - 1.0) <= MC_RTOL, (
        f"MC angular RMS {rms:.5g} rad vs sqrt(3/2) sigma/R = {bound:.5g}: ratio {ratio:.4f}"
    )
    # the library's bound says the same, averaged and per direction
    assert math.isclose(angular_rms_bound(G, SIGMA_M), bound, rel_tol=1e-12)
    per = angular_rms_bound(G, SIGMA_M, u[:10])
    assert np.allclose(per, bound, rtol=1e-12, atol=0), per


@pytest.mark.parametrize("az_deg,el_deg", [(30.0, 20.0), (200.0, -50.0), (95.0, 5.0)])
def test_farfield_reported_std_matches_monte_carlo(az_deg, el_deg):
    az, el = math.radians(az_deg), math.radians(el_deg)
    u = ref.direction(az, el)
    sol = solve(noisy_rows(u, 51), G, "farfield", sigma_m=SIGMA_M)
    per_axis = math.sqrt(0.75) * SIGMA_M / R
    daz = np.angle(np.exp(1j * (sol.azimuth - az)))  # wrapped
    mc_az = float(np.std(daz)) * math.cos(el)
    mc_el = float(np.std(sol.elevation - el))
    for name, v in [("azimuth*cos(el)", mc_az), ("elevation", mc_el)]:
        assert abs(v / per_axis - 1) <= MC_RTOL, (
            f"MC {name} std {v:.5g} rad vs sqrt(3/4) sigma/R = {per_axis:.5g}: "
            f"ratio {v / per_axis:.4f}"
        )
    rep_az = sol.azimuth_std * np.cos(sol.elevation)
    rep_el = sol.elevation_std
    for name, v in [("azimuth_std*cos(el)", rep_az), ("elevation_std", rep_el)]:
        worst = float(np.max(np.abs(v / per_axis - 1)))
        assert worst <= MC_RTOL, f"reported {name} off sqrt(3/4) sigma/R by {worst:.4f}"
    # reported at the noiseless point: first-order exact
    clean = solve(ref.plane_wave(u, P), G, "farfield", sigma_m=SIGMA_M)
    for name, v in [("azimuth_std*cos(el)", clean.azimuth_std * math.cos(el)),
                    ("elevation_std", clean.elevation_std)]:
        assert abs(v / per_axis - 1) <= PROPAGATION_RTOL, f"{name}: {v / per_axis:.6f}"
    # and reported vs Monte-Carlo spread
    assert abs(float(np.median(rep_az)) / mc_az - 1) <= MC_RTOL
    assert abs(float(np.median(rep_el)) / mc_el - 1) <= MC_RTOL


def test_simplex_reported_std_matches_its_own_monte_carlo():
    """The propagation goes through the kernel: it must also hold for the paper's method."""
    az, el = math.radians(40.0), math.radians(15.0)
    u = ref.direction(az, el)
    sol = solve(noisy_rows(u, 52), G, "simplex", up_vertex=3, sigma_m=SIGMA_M)
    mc_az = float(np.std(np.angle(np.exp(1j * (sol.azimuth - az)))))
    mc_el = float(np.std(sol.elevation - el))
    rep_az = float(np.median(sol.azimuth_std))
    rep_el = float(np.median(sol.elevation_std))
    assert abs(rep_az / mc_az - 1) <= MC_RTOL, f"azimuth: reported {rep_az:.5g} MC {mc_az:.5g}"
    assert abs(rep_el / mc_el - 1) <= MC_RTOL, f"elevation: reported {rep_el:.5g} MC {mc_el:.5g}"
    # the paper's method is not efficient: no better than the bound
    rms = float(np.sqrt(np.mean(ref.angle_between(sol.direction, u) ** 2)))
    assert rms >= (1 - MC_RTOL) * math.sqrt(1.5) * SIGMA_M / R


# -- exact solver on noisy far sources (method.md section 4.4: no range where it is not observable)
EXACT_TRIALS = 4000
#: The kernel reports a range when the inverse range exceeds 3 of its standard
#: deviations: a one-sided 3-sigma test false-alarms on 0.135 % of far sources
#: (5.4 of 4000, standard deviation 2.3). 0.5 % is 6 standard deviations above that.
FALSE_RANGE_RATE = 0.005
#: A direction more than 10 per-axis standard deviations off is a gross error
#: (probability ~1e-22 for a Gaussian estimator): it must at least be flagged.
GROSS = 10.0


def _noisy_far(seed):
    rng = np.random.default_rng(seed)
    u = ref.unit(rng.normal(size=(EXACT_TRIALS, 3)))
    return u, ref.plane_wave(u, P) + rng.normal(scale=SIGMA_M, size=(EXACT_TRIALS, 4))


def test_exact_noisy_far_source_has_no_silent_gross_errors():
    u, r = _noisy_far(53)
    sol = solve(r, G, "exact", sigma_m=SIGMA_M)
    per_axis = math.sqrt(0.75) * SIGMA_M / R
    err = ref.angle_between(sol.direction, u)
    silent = (err > GROSS * per_axis) & ((sol.flags & 16) == 0)  # 16: AMBIGUOUS
    i = int(np.argmax(np.where(silent, err, 0.0)))
    assert not silent.any(), (
        f"{silent.sum()} of {EXACT_TRIALS} far sources (sigma {SIGMA_M} m, sigma_m given) came "
        f"back more than {GROSS} std off without the AMBIGUOUS flag; worst {err[i]:.3g} rad "
        f"({err[i] / per_axis:.0f} std) for r={r[i].tolist()}, truth u={u[i].tolist()}, got "
        f"{sol.direction[i].tolist()} at range {sol.range_m[i]:.4g} m, flags {int(sol.flags[i])}"
    )


def test_exact_noisy_far_source_rarely_reports_a_range():
    u, r = _noisy_far(54)
    sol = solve(r, G, "exact", sigma_m=SIGMA_M)
    rate = float(np.mean(np.isfinite(sol.range_m)))
    assert rate <= FALSE_RANGE_RATE, (
        f"{rate:.2%} of far sources got a range (3-sigma test should give ~0.14 %); "
        f"smallest {np.nanmin(sol.range_m):.3g} m"
    )


def _farfield_std_numpy(r, positions, az, el, sig):
    """The far-field stds with numpy, as first written: v = -pinv(S_c) r, and the azimuth and
    elevation unit vectors times pinv(S_c) / |v|."""
    sc = positions - positions.mean(axis=0)
    p = np.linalg.pinv(sc)
    v = -(r @ p.T)
    inv = 1.0 / np.linalg.norm(v, axis=1)
    e_az = np.stack([-np.sin(az), np.cos(az), np.zeros_like(az)], axis=1)
    e_el = np.stack([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], axis=1)
    return (sig * np.linalg.norm(e_az @ p, axis=1) * inv / np.cos(el),
            sig * np.linalg.norm(e_el @ p, axis=1) * inv)


@pytest.mark.parametrize("n_rows", [1, 7, 300, 60000])
def test_farfield_std_kernel_is_the_numpy_formula_whatever_the_batch(n_rows):
    """The kernel's stds equal numpy's formula within round-off; a row's values are the same alone and in
    a batch (serial or parallel build); NaN rows give NaN."""
    rng = np.random.default_rng(n_rows)
    u = rng.standard_normal((n_rows, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = u @ P.T * -1.0 + rng.normal(scale=SIGMA_M, size=(n_rows, 4)) + rng.normal(size=(n_rows, 1))
    if n_rows > 1:
        r[1, 2] = np.nan
    sig = np.full(n_rows, SIGMA_M)
    sol = solve(r, G, "farfield", sigma_m=sig)
    want_az, want_el = _farfield_std_numpy(r, P, sol.azimuth, sol.elevation, sig)
    np.testing.assert_allclose(sol.azimuth_std, want_az, rtol=1e-12)
    np.testing.assert_allclose(sol.elevation_std, want_el, rtol=1e-12)
    if n_rows > 1:
        assert np.isnan(sol.azimuth_std[1]) and np.isnan(sol.elevation_std[1])
    if n_rows >= SIMD_MIN_ROWS:  # the SIMD direction kernel: its own round-off; serial and parallel builds agree
        ser = solve(r, G, "farfield", sigma_m=sig, parallel=False)
        par = solve(r, G, "farfield", sigma_m=sig, parallel=True)
        assert np.array_equal(ser.azimuth_std, par.azimuth_std, equal_nan=True)
        assert np.array_equal(ser.elevation_std, par.elevation_std, equal_nan=True)
        return
    for i in (0, n_rows - 1):
        one = solve(r[i], G, "farfield", sigma_m=SIGMA_M)
        assert one.azimuth_std == sol.azimuth_std[i] and one.elevation_std == sol.elevation_std[i]


@pytest.mark.parametrize("method", ["farfield", "simplex", "exact"])
def test_scalar_sigma_gives_the_array_sigmas_results(method):
    """A scalar ``sigma_m`` (a pipeline's call) gives, to the bit, what the same noise per row gives;
    one row in gives the batch's first row."""
    rng = np.random.default_rng(5)
    g = solver.regular_tetrahedron(0.1)
    u = rng.standard_normal((3, 3))
    r = solver.far_field_range_differences(u / np.linalg.norm(u, axis=1)[:, None], g)
    r = r + 1e-4 * rng.standard_normal(r.shape)
    for sigma in (1e-4, np.float64(2e-4), 0):
        a = solver.solve(r, g, method, sigma_m=sigma)
        b = solver.solve(r, g, method, sigma_m=np.full(3, float(sigma)))
        one = solver.solve(r[0], g, method, sigma_m=sigma)
        for f in dataclasses.fields(a):
            va, vb, v1 = getattr(a, f.name), getattr(b, f.name), getattr(one, f.name)
            if f.name == "method":
                assert va == vb == v1
                continue
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
            np.testing.assert_array_equal(v1, va[0], err_msg=f.name)
            assert np.shape(v1) == np.shape(va[0]), f.name
    for bad in (-1e-4, float("nan"), float("inf")):
        with pytest.raises(InputError, match="sigma_m must be finite and >= 0 metres"):
            solver.solve(r, g, method, sigma_m=bad)
