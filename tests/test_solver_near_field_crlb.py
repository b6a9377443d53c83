"""The exact solver against the near-field Cramer-Rao bound (sigma_m given).

A maximum-likelihood solver reaches the CRLB wherever the range is observable;
the exact solver must decide per row between its near solution and the far
field (kappa = 0), and a wrong decision is a gross direction error. These
checks hold it to the near-field bound at 1.5 m and 5 m from the 0.5 m array
(the benchmark of benchmarks/crlb.py, 0.3 mm range-difference noise), and to
the far-field bound for far sources in directions where estimating the range
would cost the direction most.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import solver_reference as ref

from tetraloc.solver import angular_rms_bound, regular_tetrahedron, solve
from tetraloc.solver.flags import FARFIELD_FALLBACK

G = regular_tetrahedron(0.5)
P = G.positions_m
SIGMA_M = 3.0e-4
MIN_RANGE_M = 0.5
TRIALS = 2000
#: RMS over the near-field CRLB. An efficient estimator gives 1 within the sample
#: error of an RMS over 2000 trials (~2 %); the points are ones where the range is
#: well observable (inverse range 12 to 90 of its standard deviations from zero), so
#: the decision between near and far field must cost next to nothing there. (Where it
#: is only 5 to 7 standard deviations, e.g. 5 m at elevation -50 or 50 deg, the far
#: field cannot be ruled out reliably and the RMS stays above the bound; part 1 of
#: ``python -m benchmarks`` shows by how much.)
NEAR_FIELD_FACTOR = 1.5
#: Far sources: RMS over the far-field bound (docs/method.md section 3); the decision may add a few
#: per cent of mean squared error, 4000 trials measure the RMS to ~1.1 %.
FAR_FIELD_FACTOR = 1.05


def _rms(p_or_u, far: bool, seed: int, trials: int) -> float:
    rng = np.random.default_rng(seed)
    r0 = ref.plane_wave(p_or_u, P) if far else ref.spherical(p_or_u, P)
    r = r0[None, :] + rng.normal(scale=SIGMA_M, size=(trials, 4))
    sol = solve(r, G, "exact", sigma_m=SIGMA_M, min_range_m=MIN_RANGE_M)
    u = ref.unit(p_or_u)
    return float(np.sqrt(np.mean(ref.angle_between(sol.direction, u) ** 2)))


@pytest.mark.parametrize(
    "range_m,az_deg,el_deg",
    [(1.5, 0.0, 20.0), (1.5, 30.0, 50.0), (1.5, 30.0, 70.0), (1.5, 30.0, -90.0), (5.0, 30.0, 40.0),
     (5.0, 30.0, -60.0), (5.0, 60.0, 20.0)],
)
def test_exact_reaches_the_near_field_crlb(range_m, az_deg, el_deg):
    p = range_m * ref.direction(math.radians(az_deg), math.radians(el_deg))
    bound = ref.near_field_crlb(p, P, SIGMA_M)
    rms = _rms(p, False, 60, TRIALS)
    assert rms <= NEAR_FIELD_FACTOR * bound, (
        f"source at {range_m} m, az {az_deg} el {el_deg} deg: RMS {rms:.4g} rad is "
        f"{rms / bound:.3f} x the near-field CRLB {bound:.4g} rad (allowed {NEAR_FIELD_FACTOR})"
    )


@pytest.mark.parametrize("az_deg,el_deg", [(30.0, -40.0), (100.0, 20.0), (30.0, 60.0)])
def test_exact_stays_at_the_far_field_bound(az_deg, el_deg):
    u = ref.direction(math.radians(az_deg), math.radians(el_deg))
    bound = float(angular_rms_bound(G, SIGMA_M, u))
    rms = _rms(u, True, 61, 2 * TRIALS)
    assert rms <= FAR_FIELD_FACTOR * bound, (
        f"far source at az {az_deg} el {el_deg} deg: RMS {rms:.4g} rad is {rms / bound:.3f} x "
        f"the far-field bound (allowed {FAR_FIELD_FACTOR})"
    )


def test_near_field_crlb_reference_against_the_far_field_bound():
    """Sanity of the reference: one unknown more (the range) never lowers the bound of a
    distant source below the far-field one; at 1.5 m the two differ."""
    u = ref.direction(0.3, 0.2)
    far = float(angular_rms_bound(G, SIGMA_M, u))
    assert ref.near_field_crlb(1.5 * u, P, SIGMA_M) != pytest.approx(far, rel=1e-3)
    assert ref.near_field_crlb(1e4 * u, P, SIGMA_M) >= far * (1 - 1e-6)



def _rms_max_range(p, max_range_m, seed=62, trials=TRIALS):
    rng = np.random.default_rng(seed)
    r = ref.spherical(p, P)[None, :] + rng.normal(scale=SIGMA_M, size=(trials, 4))
    sol = solve(r, G, "exact", sigma_m=SIGMA_M, min_range_m=MIN_RANGE_M, max_range_m=max_range_m)
    return float(np.sqrt(np.mean(ref.angle_between(sol.direction, ref.unit(p)) ** 2))), sol


@pytest.mark.parametrize("range_m,az_deg,el_deg,without_min,with_max",
                         [(1.5, 90.0, 20.0, 10.0, 2.5), (5.0, 190.0, 20.0, 3.0, 1.3)])
def test_max_range_rules_out_the_far_field(range_m, az_deg, el_deg, without_min, with_max):
    """Where a near source fits barely better than a plane wave (benchmark part 1's worst
    points), the solver keeps the far-field fit and its curvature bias; a known maximum
    range rules the far field out and brings the error near the bound."""
    p = range_m * ref.direction(math.radians(az_deg), math.radians(el_deg))
    bound = ref.near_field_crlb(p, P, SIGMA_M)
    free, _ = _rms_max_range(p, math.inf)
    held, sol = _rms_max_range(p, 10.0)
    print(f"{range_m} m az {az_deg} el {el_deg}: RMS / CRLB {free / bound:.2f} without max_range_m, "
          f"{held / bound:.2f} with 10 m")
    assert free > without_min * bound  # the bias is there without the prior ...
    assert held < with_max * bound  # ... and gone with it
    assert np.mean(np.asarray(sol.flags) & FARFIELD_FALLBACK > 0) < 0.01


def test_max_range_keeps_far_sources_flagged_and_checks_its_argument():
    u = ref.direction(0.3, 0.2)
    sol = solve(ref.plane_wave(u, P), G, "exact", sigma_m=SIGMA_M, max_range_m=10.0)
    assert sol.flags & FARFIELD_FALLBACK and not np.isfinite(sol.range_m)  # nothing within 10 m fits
    with pytest.raises(ValueError, match="max_range_m must be a distance in metres above min_range_m"):
        solve(ref.plane_wave(u, P), G, "exact", min_range_m=2.0, max_range_m=1.0)
    with pytest.raises(ValueError, match="max_range_m"):
        solve(ref.plane_wave(u, P), G, "exact", max_range_m=float("nan"))
