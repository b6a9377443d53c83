"""Each solver method against its plain-numpy reference and against the truth.

The references are checked against the forward model first, so that a kernel
and a reference that agreed on a wrong answer would still fail.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import solver_reference as ref
from solver_reference import EPS

from tetraloc.solver import (
    ArrayGeometry,
    flags,
    range_differences,
    regular_tetrahedron,
    solve,
)

#: Direction round-off: inputs carry about EPS * R of error each and the far-field
#: map is well conditioned (all singular values of S_c equal 2R/sqrt(3)), so a
#: direction is good to a few ulps; 64 ulps leaves room for the trig of angles.
DIR_TOL = 64 * EPS
#: Far-field LS against its numpy reference: both are a few well-conditioned
#: operations on numbers of order 1 (docs/conventions.md section 2.3).
FARFIELD_TOL = 1e-12
#: arcsin(x) near |x| = 1 amplifies round-off by 1/cos(el): compare fixed-vertex
#: simplex readings only where the frame elevation is within 60 degrees (factor 2).
MAX_FRAME_EL = math.radians(60.0)
#: Exact solver: position error in units of ||J^-1|| * EPS * R (the round-off of
#: the range differences propagated through the Jacobian of the near-field map).
#: A converged solve is a few of these units off; 64 leaves margin for the
#: iteration's own round-off; a failure reports the worst value.
EXACT_TOL_UNITS = 64.0

G = regular_tetrahedron(0.5)
P = G.positions_m
R = G.circumradius_m


def random_directions(n: int, seed: int) -> np.ndarray:
    return ref.unit(np.random.default_rng(seed).normal(size=(n, 3)))


def perturbed_array(seed: int, scale_m: float = 0.005) -> ArrayGeometry:
    """A measured, not quite regular array: Table 1 plus a few mm of position error."""
    rng = np.random.default_rng(seed)
    return ArrayGeometry(P + rng.normal(scale=scale_m, size=P.shape))


# -- the references themselves --------------------------------------------------
def test_references_recover_far_sources():
    u = random_directions(500, 1)
    worst = {"ls": 0.0, "tetra": 0.0, "simplex-best": 0.0, "simplex-fixed": 0.0}
    for ui in u:
        r = ref.plane_wave(ui, P)
        worst["ls"] = max(worst["ls"], ref.angle_between(ref.farfield_ls(r, P), ui))
        worst["tetra"] = max(worst["tetra"], ref.angle_between(ref.farfield_tetra(r, P), ui))
        o = ref.simplex(r, P)
        worst["simplex-best"] = max(worst["simplex-best"], ref.angle_between(o["direction"], ui))
        for up in range(4):
            o = ref.simplex(r, P, up)
            if abs(o["frame_elevation"]) <= MAX_FRAME_EL:
                e = ref.angle_between(o["direction"], ui)
                worst["simplex-fixed"] = max(worst["simplex-fixed"], e)
    assert max(worst.values()) <= DIR_TOL, f"reference errors (rad): {worst}"


def test_reference_exact_contains_the_source():
    rng = np.random.default_rng(2)
    worst = 0.0
    for _ in range(300):
        p = ref.unit(rng.normal(size=3)) * rng.uniform(1.0, 10.0)
        sols = ref.exact_sources(range_differences(p, G), P)
        assert 1 <= len(sols) <= 2
        err = min(np.linalg.norm(s - p) for s in sols)
        units = err / (ref.exact_jacobian_norm(p, P) * EPS * R)
        worst = max(worst, units)
    assert worst <= EXACT_TOL_UNITS, f"reference exact error {worst:.3g} x ||J^-1|| EPS R"


# -- far field ------------------------------------------------------------------
@pytest.mark.parametrize("array", ["regular", "perturbed"])
def test_farfield_matches_reference(array):
    g = G if array == "regular" else perturbed_array(3)
    u = random_directions(1000, 4)
    r = ref.plane_wave(u, g.positions_m) + np.random.default_rng(5).normal(size=(1000, 1))
    sol = solve(r, g, "farfield")
    want = np.array([ref.farfield_ls(ri, g.positions_m) for ri in r])
    err = ref.angle_between(sol.direction, want)
    assert err.max() <= FARFIELD_TOL, f"farfield vs reference: max {err.max():.3g} rad"
    truth = ref.angle_between(sol.direction, u)
    assert truth.max() <= DIR_TOL, f"farfield vs truth: max {truth.max():.3g} rad"
    assert np.all(sol.flags == 0), np.unique(sol.flags)
    assert np.max(np.abs(sol.consistency - 1.0)) <= DIR_TOL
    # angles agree with the direction (docs/conventions.md section 3)
    az, el = sol.azimuth, sol.elevation
    assert np.all((az >= 0) & (az < 2 * np.pi))
    back = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    assert np.max(np.abs(back - sol.direction)) <= DIR_TOL


def test_farfield_closed_form_equals_pinv_for_tetrahedron():
    u = random_directions(200, 6)
    for ui in u:
        r = ref.plane_wave(ui, P)
        e = ref.angle_between(ref.farfield_tetra(r, P), ref.farfield_ls(r, P))
        assert e <= DIR_TOL, e


# -- simplex ----------------------------------------------------------------------
def test_simplex_best_range_matches_reference():
    u = random_directions(2000, 7)
    r = ref.plane_wave(u, P)
    sol = solve(r, G, "simplex")
    errs, face_errs, mismatched = [], [], 0
    for i, ri in enumerate(r):
        o = ref.simplex(ri, P)
        errs.append(ref.angle_between(sol.direction[i], o["direction"]))
        e = np.sort(np.abs(o["vertex_elevations"]))
        if e[1] - e[0] > 1e-9:  # a clear best vertex: both must pick it
            mismatched += int(sol.up_vertex[i] != o["up_vertex"])
            face_errs.append(abs(sol.face_elevation[i] - o["face_angle"]))
    errs = np.array(errs)
    assert errs.max() <= DIR_TOL, f"simplex best vs reference: max {errs.max():.3g} rad"
    assert mismatched == 0, f"{mismatched} rows chose another up vertex than the reference"
    fe = max(face_errs)
    # arccos near 1 (source near the face plane) turns EPS into sqrt(2 EPS)
    assert fe <= math.sqrt(32 * EPS), f"face elevation vs reference: {fe:.3g} rad"
    assert ref.angle_between(sol.direction, u).max() <= DIR_TOL
    assert np.all(sol.flags == 0), np.unique(sol.flags)


@pytest.mark.parametrize("up", range(4))
def test_simplex_fixed_vertex_matches_reference(up):
    u = random_directions(1500, 10 + up)
    r = ref.plane_wave(u, P)
    sol = solve(r, G, "simplex", up_vertex=up)
    assert np.all(sol.up_vertex == up)
    worst_ref = worst_truth = 0.0
    used = 0
    for i, ri in enumerate(r):
        o = ref.simplex(ri, P, up)
        if abs(o["frame_elevation"]) > MAX_FRAME_EL:
            continue
        used += 1
        worst_ref = max(worst_ref, ref.angle_between(sol.direction[i], o["direction"]))
        worst_truth = max(worst_truth, ref.angle_between(sol.direction[i], u[i]))
    assert used > 1000
    assert worst_ref <= DIR_TOL, f"up={up}: simplex vs reference max {worst_ref:.3g} rad"
    assert worst_truth <= DIR_TOL, f"up={up}: simplex vs truth max {worst_truth:.3g} rad"
    # everywhere (also near the up axis, where arcsin loses digits) the direction
    # stays within the arcsin conditioning: sqrt(2 * 64 EPS)
    all_err = ref.angle_between(sol.direction, u).max()
    assert all_err <= math.sqrt(128 * EPS), f"up={up}: worst anywhere {all_err:.3g} rad"


# -- exact ------------------------------------------------------------------------
def test_exact_far_field_falls_back_with_the_right_direction():
    u = random_directions(1000, 20)
    sol = solve(ref.plane_wave(u, P), G, "exact")
    err = ref.angle_between(sol.direction, u)
    assert err.max() <= DIR_TOL, f"exact on plane waves: max {err.max():.3g} rad"
    assert np.all(sol.flags & flags.FARFIELD_FALLBACK), np.unique(sol.flags)
    assert np.all(sol.flags & flags.NO_RANGE)
    assert np.all(np.isnan(sol.range_m))


def near_sources(n: int, seed: int, lo: float = 1.0, hi: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return ref.unit(rng.normal(size=(n, 3))) * rng.uniform(lo, hi, size=(n, 1))


def test_exact_recovers_unique_near_sources():
    p = near_sources(1500, 21)
    sol = solve(range_differences(p, G), G, "exact")
    worst = 0.0
    n_unique = 0
    for i, pi in enumerate(p):
        sols = ref.exact_sources(range_differences(pi, G), P)
        if len(sols) != 1:
            continue
        n_unique += 1
        assert not sol.flags[i] & flags.AMBIGUOUS, (pi, flags.flag_names(sol.flags[i]))
        assert sol.flags[i] == 0, (pi, flags.flag_names(sol.flags[i]))
        got = sol.direction[i] * sol.range_m[i]
        unit_err = ref.exact_jacobian_norm(pi, P) * EPS * R
        worst = max(worst, np.linalg.norm(got - pi) / unit_err)
        worst = max(worst, np.linalg.norm(got - sols[0]) / unit_err)
    assert n_unique > 300
    assert worst <= EXACT_TOL_UNITS, (
        f"exact position error up to {worst:.3g} x ||J^-1|| EPS R over {n_unique} sources"
    )


def _far_fit_reference(r: np.ndarray, positions: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """The far-field hypothesis of docs/method.md section 4.3: the unit vector u minimising the
    whitened residual of d_k = -u . (s_k - s_0), k = 1..3 (cov(d) ~ I + 1 1^T, so W = I - 1 1^T / 4),
    by Gauss-Newton on the sphere, iterated well past convergence."""
    e = positions[1:] - positions[0]
    d = r[1:] - r[0]
    w = np.eye(3) - 1.0 / 4.0
    u = ref.unit(u0)
    for _ in range(60):
        t1 = ref.unit(np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0]))
        t2 = np.cross(u, t1)
        f = -e @ u - d
        jac = -e @ np.column_stack([t1, t2])
        step = np.linalg.solve(jac.T @ w @ jac, -(jac.T @ w @ f))
        u = ref.unit(u + step[0] * t1 + step[1] * t2)
    return u


def test_exact_far_field_fit_on_noisy_differences_is_converged():
    """The Gauss-Newton stops once its step is a few ulps (the solver's EXACT_STEP_ULPS): on
    noisy far sources, where the far field is kept (FARFIELD_FALLBACK), the direction is the
    far-field hypothesis's own minimum, not a point a few steps short of it."""
    # an irregular tetrahedron: on a regular one the far-field minimum is the normalised least
    # squares solution itself (its Gram matrix is isotropic), the start, and no step is taken
    rng = np.random.default_rng(26)
    pos = P + rng.normal(0, 0.05, P.shape)
    geom = ArrayGeometry(pos)
    u = random_directions(400, 25)
    sigma = 1e-3
    r = ref.plane_wave(u, pos) + rng.normal(0, sigma, (len(u), 4))
    sol = solve(r, geom, "exact", sigma_m=sigma)
    kept = np.nonzero(sol.flags & flags.FARFIELD_FALLBACK)[0]
    assert len(kept) > 200, len(kept)
    err = np.array([ref.angle_between(sol.direction[i], _far_fit_reference(r[i], pos, u[i]))
                    for i in kept])
    # the kernel takes a step only where the residual falls in float64: near the minimum the
    # residual is flat to ~EPS relative, which resolves the direction to ~1e-9 rad here (the code
    # before the step tolerance: 6.0e-10), against a direction std of ~3e-3 rad
    assert err.max() <= 1e-8, f"far-field fit off its minimum by up to {err.max():.3g} rad"


def test_exact_ambiguous_pairs_contain_the_truth():
    p = near_sources(1500, 22)
    sol = solve(range_differences(p, G), G, "exact")
    worst = 0.0
    n_amb = 0
    for i, pi in enumerate(p):
        sols = ref.exact_sources(range_differences(pi, G), P)
        if len(sols) != 2:
            continue
        n_amb += 1
        f = sol.flags[i]
        assert f & flags.AMBIGUOUS, (pi, flags.flag_names(f))
        pair = [sol.direction[i] * sol.range_m[i], sol.alt_direction[i] * sol.alt_range_m[i]]
        unit_err = max(ref.exact_jacobian_norm(s, P) for s in sols) * EPS * R
        # the truth is one of the two
        e_truth = min(np.linalg.norm(q - pi) for q in pair)
        # and the pair is the reference's pair
        e_pair = min(
            np.linalg.norm(pair[0] - sols[0]) + np.linalg.norm(pair[1] - sols[1]),
            np.linalg.norm(pair[0] - sols[1]) + np.linalg.norm(pair[1] - sols[0]),
        )
        worst = max(worst, e_truth / unit_err, e_pair / unit_err)
    assert n_amb > 300
    assert worst <= EXACT_TOL_UNITS, f"ambiguous pairs off by {worst:.3g} x ||J^-1|| EPS R"


@pytest.mark.parametrize("distance_m", [1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6])
def test_exact_removes_near_field_error_on_paper_protocol(distance_m):
    """docs/method.md sections 4 and 10: noise-free, the exact solver has no near-field error."""
    az = np.radians(np.arange(0, 360, 5.0))
    el = np.radians(np.arange(-35, 36, 5.0))
    A, E = np.meshgrid(az, el)
    u = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    p = u * distance_m
    sol = solve(range_differences(p, G), G, "exact")
    err = ref.angle_between(sol.direction, u)
    alt = ref.angle_between(np.nan_to_num(sol.alt_direction), u)
    amb = (sol.flags & flags.AMBIGUOUS) != 0
    best = np.where(amb, np.minimum(err, alt), err)
    # direction round-off: ||J^-1|| EPS R over the distance, at least DIR_TOL
    tol = np.array([max(DIR_TOL, EXACT_TOL_UNITS * ref.exact_jacobian_norm(pi, P) * EPS * R
                        / distance_m) for pi in p])
    bad = best > tol
    assert not bad.any(), (
        f"{bad.sum()} of {len(u)} directions off at {distance_m} m; worst {best.max():.3g} rad "
        f"at az={np.degrees(A.ravel()[np.argmax(best)]):.0f} el="
        f"{np.degrees(E.ravel()[np.argmax(best)]):.0f} deg"
    )
    # the paper's protocol: the simplex method's near-field error, for contrast, is real
    if distance_m == 1.0:
        simp = solve(range_differences(p, G), G, "simplex", up_vertex=3)
        assert ref.angle_between(simp.direction, u).max() > 1e-3


def test_exact_with_delays_from_a_timestamp_offset():
    """docs/conventions.md section 4.1: delays may carry any common offset, e.g. seconds since the capture began.

    Plane waves from random directions, delays in water (1482 m/s) measured
    from a reference 0.1 s earlier: every range difference carries 148.2 m. The
    far-field and simplex methods lose only round-off (EPS * 148 m / R ~ 1e-13
    rad); the exact method must do no worse.
    """
    from tetraloc.solver import solve_delays

    u = random_directions(500, 30)
    tau = ref.plane_wave(u, P) / 1482.0 + 0.1
    tol = 16 * EPS * (148.2 + R) / R
    report = {}
    for method in ("farfield", "simplex", "exact"):
        sol = solve_delays(tau, G, 1482.0, method)
        err = ref.angle_between(sol.direction, u)
        i = int(np.argmax(err))
        report[method] = (f"{int(np.sum(err > tol))} bad, worst {err[i]:.3g} rad at "
                          f"u={np.round(u[i], 6).tolist()}, range {sol.range_m[i]:.4g} m, "
                          f"flags {flags.flag_names(sol.flags[i])}")
    assert all(v.startswith("0 bad") for v in report.values()), report
