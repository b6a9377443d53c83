"""Hypothesis properties of every solver (deterministic profile from conftest.py).

- a unit vector comes out;
- a common offset added to a row changes nothing beyond round-off scaled to it;
- rotating the array by one of its 12 symmetries (permuting the inputs) rotates
  the answer;
- far-field least squares equals the numpy reference.
"""

from __future__ import annotations

import math

import numpy as np
import solver_reference as ref
from hypothesis import given
from hypothesis import strategies as st
from solver_reference import EPS

from tetraloc.solver import (
    METHODS,
    ArrayGeometry,
    flags,
    range_differences,
    regular_tetrahedron,
    solve,
    tetrahedral_rotations,
)

G = regular_tetrahedron(0.5)
P = G.positions_m
R = G.circumradius_m
ROTS, PERMS = tetrahedral_rotations(G)

#: |u| - 1 after a normalisation: a few ulps.
UNIT_TOL = 8 * EPS
#: Round-off of a direction from well-conditioned inputs (see test_solver_methods).
DIR_TOL = 64 * EPS
#: Adding c to every r_k rounds each to about EPS |c|; the direction then moves by
#: about that over R (the far-field map has gain sqrt(3/4)/R per axis); 16 ulps margin.
OFFSET_GAIN = 16.0
#: Exact solver: position error in units of ||J^-1|| * EPS * R (test_solver_methods).
EXACT_TOL_UNITS = 64.0
FARFIELD_TOL = 1e-12

azimuths = st.floats(0.0, 2 * math.pi, allow_nan=False, exclude_max=True)
elevations = st.floats(-math.pi / 2, math.pi / 2, allow_nan=False)
methods = st.sampled_from(METHODS)
rotation_index = st.integers(0, 11)
offsets = st.floats(-1e3, 1e3, allow_nan=False)


def unit_vec(az, el):
    return ref.direction(az, el)


def _check(cond, msg):
    assert cond, msg


@given(
    st.lists(st.floats(-2 * R, 2 * R, allow_nan=False), min_size=4, max_size=4),
    methods,
)
def test_output_is_a_unit_vector_for_any_input(row, method):
    sol = solve(np.array(row), G, method)
    if not sol.ok:
        assert np.all(np.isnan(sol.direction)), (row, sol.direction)
        return
    err = abs(np.linalg.norm(sol.direction) - 1.0)
    assert err <= UNIT_TOL, f"{method}: |u| - 1 = {err:.3g} for {row}"
    assert 0.0 <= sol.azimuth < 2 * math.pi and abs(sol.elevation) <= math.pi / 2


@given(azimuths, elevations, offsets, st.sampled_from(["farfield", "simplex"]))
def test_common_offset_changes_nothing_far_field(az, el, c, method):
    u = unit_vec(az, el)
    r = ref.plane_wave(u, P)
    a = solve(r, G, method)
    b = solve(r + c, G, method)
    err = float(ref.angle_between(a.direction, b.direction))
    tol = OFFSET_GAIN * EPS * (abs(c) + R) / R
    if method == "simplex" and a.up_vertex == b.up_vertex:
        # a fixed vertex reading goes through arcsin(-r'_up / R): 1/cos(e_up) <= 1/cos(35.3 deg)
        tol *= 1.3
    assert err <= max(tol, DIR_TOL), f"{method}: offset {c} moved the direction by {err:.3g} rad"


@given(azimuths, elevations, offsets)
def test_common_offset_changes_nothing_exact_far_source(az, el, c):
    """docs/conventions.md section 4.1: every solver must be invariant to a common offset -- also the exact one."""
    u = unit_vec(az, el)
    r = ref.plane_wave(u, P)
    a = solve(r, G, "exact")
    b = solve(r + c, G, "exact")
    err = float(ref.angle_between(a.direction, b.direction))
    tol = max(OFFSET_GAIN * EPS * (abs(c) + R) / R, DIR_TOL)
    assert err <= tol, (
        f"exact: offset {c!r} m on a plane wave from u={u.tolist()} moved the direction by "
        f"{err:.3g} rad (flags {flags.flag_names(a.flags)} -> {flags.flag_names(b.flags)}, "
        f"range {a.range_m} -> {b.range_m} m)"
    )


@given(azimuths, elevations, st.floats(1.5, 50.0), st.floats(-100.0, 100.0))
def test_common_offset_changes_nothing_exact_near_source(az, el, dist, c):
    p = unit_vec(az, el) * dist
    r = range_differences(p, G)
    sols = ref.exact_sources(r, P)
    a = solve(r, G, "exact")
    b = solve(r + c, G, "exact")
    units = max(ref.exact_jacobian_norm(s, P) for s in sols) * EPS * (R + abs(c))
    if a.flags & flags.AMBIGUOUS or b.flags & flags.AMBIGUOUS:
        pa = {tuple(a.direction * a.range_m), tuple(a.alt_direction * a.alt_range_m)}
        pb = [b.direction * b.range_m, b.alt_direction * b.alt_range_m]
        err = max(min(np.linalg.norm(np.array(x) - y) for y in pb) for x in pa)
    else:
        err = float(np.linalg.norm(a.direction * a.range_m - b.direction * b.range_m))
    assert err <= EXACT_TOL_UNITS * units, (
        f"exact: offset {c} moved the source at {p.tolist()} by {err:.3g} m "
        f"({err / units:.3g} x ||J^-1|| EPS (R + |c|))"
    )


@given(azimuths, elevations, rotation_index, methods)
def test_symmetry_rotates_the_answer_far_field(az, el, i, method):
    q, perm = ROTS[i], PERMS[i]
    u = unit_vec(az, el)
    r = ref.plane_wave(u, P)
    x = np.empty(4)
    x[perm] = r  # sensor k's reading now comes from where sensor perm[k] sits
    a = solve(r, G, method)
    b = solve(x, G, method)
    err = float(ref.angle_between(b.direction, q @ a.direction))
    assert err <= DIR_TOL, f"{method}, rotation {i}: answer off by {err:.3g} rad"
    if method == "simplex":
        e = np.sort(np.abs(ref.vertex_elevations(r, P)))
        if e[1] - e[0] > 1e-9:
            assert b.up_vertex == perm[a.up_vertex], (a.up_vertex, b.up_vertex, perm)
    # the symmetry group maps the truth too (the references' far-field check)
    assert float(ref.angle_between(q @ a.direction, q @ u)) <= DIR_TOL


@given(azimuths, elevations, st.floats(1.5, 50.0), rotation_index)
def test_symmetry_rotates_the_answer_exact_near_field(az, el, dist, i):
    q, perm = ROTS[i], PERMS[i]
    p = unit_vec(az, el) * dist
    r = range_differences(p, G)
    x = np.empty(4)
    x[perm] = r
    a = solve(r, G, "exact")
    b = solve(x, G, "exact")
    sols = ref.exact_sources(r, P)
    units = max(ref.exact_jacobian_norm(s, P) for s in sols) * EPS * R
    qa = [q @ (a.direction * a.range_m)]
    pb = [b.direction * b.range_m]
    if a.flags & flags.AMBIGUOUS or b.flags & flags.AMBIGUOUS:
        qa.append(q @ (a.alt_direction * a.alt_range_m))
        pb.append(b.alt_direction * b.alt_range_m)
    err = max(min(np.linalg.norm(s - t) for t in pb) for s in qa)
    assert err <= EXACT_TOL_UNITS * units, (
        f"exact, rotation {i}, source {p.tolist()}: rotated answer off by {err:.3g} m "
        f"({err / units:.3g} x ||J^-1|| EPS R)"
    )


@given(
    azimuths,
    elevations,
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 0.02),
    st.floats(-10.0, 10.0),
)
def test_farfield_equals_reference(az, el, seed, jitter_m, c):
    """Any geometry (measured positions are never exact): u = -pinv(S_c) r'."""
    rng = np.random.default_rng(seed)
    pos = P + rng.normal(scale=jitter_m, size=P.shape) + rng.normal(size=3)
    g = ArrayGeometry(pos)
    r = ref.plane_wave(unit_vec(az, el), pos) + c + rng.normal(scale=0.01, size=4)
    got = solve(r, g, "farfield").direction
    want = ref.farfield_ls(r, pos)
    err = float(ref.angle_between(got, want))
    assert err <= FARFIELD_TOL, f"farfield vs numpy reference: {err:.3g} rad"
