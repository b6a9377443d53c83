"""The paper's simplex method (docs/method.md section 2): Eq. 14 check, best range, the paper's protocol."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import solver_reference as ref
from solver_reference import EPS

from tetraloc.solver import flags, range_differences, regular_tetrahedron, solve

G = regular_tetrahedron(0.5)
P = G.positions_m
R = G.circumradius_m
S = P - P.mean(axis=0)
AXES = S / np.linalg.norm(S, axis=1)[:, None]

#: Half the dihedral angle: some vertex axis is always within this of the source's
#: equator (paper Section 6, docs/method.md section 2.5).
HALF_DIHEDRAL = math.acos(1.0 / 3.0) / 2.0
#: |e_k| from arcsin of a reading good to a few ulps.
E_TOL = 64 * EPS
#: Eq. 14 gives the face angle as arccos(|Q| / sqrt(1.5 R_f^2)); near 0 arccos turns
#: an error of k ulps in its argument into sqrt(2 k EPS): k = 16 gives 8.4e-8.
FACE_TOL = math.sqrt(32 * EPS)
DIR_TOL = 64 * EPS


def paper_protocol_directions():
    az = np.radians(np.arange(0.0, 360.0, 5.0))
    el = np.radians(np.arange(-35.0, 35.1, 5.0))
    A, E = np.meshgrid(az, el, indexing="ij")
    return A.ravel(), E.ravel()


def test_paper_protocol_with_d_up_recovers_far_sources():
    az, el = paper_protocol_directions()
    u = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    sol = solve(ref.plane_wave(u, P), G, "simplex", up_vertex=3)
    assert np.all(sol.up_vertex == 3)
    assert np.all(sol.flags == 0), np.unique(sol.flags)
    err = ref.angle_between(sol.direction, u)
    daz = np.abs(np.angle(np.exp(1j * (sol.azimuth - az))))
    delv = np.abs(sol.elevation - el)
    assert err.max() <= DIR_TOL, f"protocol: worst direction error {err.max():.3g} rad"
    assert daz.max() <= DIR_TOL / math.cos(math.radians(35)), f"azimuth error {daz.max():.3g}"
    assert delv.max() <= DIR_TOL, f"elevation error {delv.max():.3g} rad"
    # the paper-literal reference gives the same on every grid point
    worst = max(
        float(ref.angle_between(sol.direction[i], ref.simplex(ref.plane_wave(u[i], P), P, 3)[
            "direction"])) for i in range(len(u))
    )
    assert worst <= DIR_TOL, f"protocol: kernel vs paper-literal reference {worst:.3g} rad"
    # in the d-up frame the elevation is the vertex reading of d (Eq. 8)
    assert np.max(np.abs(sol.elevation - np.arcsin(u[:, 2]))) <= DIR_TOL


def test_face_elevation_is_the_angle_to_the_face_plane():
    u = ref.unit(np.random.default_rng(80).normal(size=(3000, 3)))
    r = ref.plane_wave(u, P)
    worst = {}
    for mode in ["best", 0, 1, 2, 3]:
        sol = solve(r, G, "simplex", up_vertex=mode)
        up = sol.up_vertex.astype(int)
        want = np.abs(np.arcsin(np.sum(u * AXES[up], axis=1)))  # |angle to face opposite up|
        worst[mode] = float(np.max(np.abs(sol.face_elevation - want)))
    assert max(worst.values()) <= FACE_TOL, f"face_elevation vs |angle to face plane|: {worst}"


def test_face_elevation_zero_when_S_below_one():
    """Eq. 14: S < 1 (possible in the near field) means 0, not NaN."""
    p = np.array([-0.82682051, -0.40724464, 0.0270022])  # 0.92 m away, near the plane of abc
    r = range_differences(p, G)
    # S = sqrt(1.5 R_f^2) / |Q| from the paper-literal face readings
    _, theta, q = ref.face_bearing(r[:3], 2 * math.sqrt(2) * R / 3)
    f = r[:3] - r[:3].mean()
    s_factor = math.sqrt(1.5 * (2 * math.sqrt(2) * R / 3) ** 2) / np.linalg.norm(f)
    assert s_factor < 1.0, s_factor  # the case this test is about
    assert theta == 0.0
    sol = solve(r, G, "simplex", up_vertex=3)
    assert sol.face_elevation == 0.0, sol.face_elevation


def edge_midpoint_directions():
    """Worst case of Section 6: all four |e_k| equal half the dihedral angle."""
    out = []
    for i, j in itertools.combinations(range(4), 2):
        m = ref.unit(S[i] + S[j])
        out += [m, -m]
    return np.array(out)


def test_best_range_never_reads_beyond_half_dihedral():
    rng = np.random.default_rng(81)
    u = np.concatenate([ref.unit(rng.normal(size=(5000, 3))), edge_midpoint_directions()])
    r = ref.plane_wave(u, P)
    sol = solve(r, G, "simplex")
    e_true = np.arcsin(u @ AXES.T)  # (N, 4): elevation over each vertex's normal plane
    e_used = np.abs(e_true[np.arange(len(u)), sol.up_vertex.astype(int)])
    worst = float(e_used.max())
    assert worst <= HALF_DIHEDRAL + E_TOL, (
        f"best range used a vertex at |e| = {math.degrees(worst):.6f} deg > "
        f"{math.degrees(HALF_DIHEDRAL):.6f} deg"
    )
    # the edge-midpoint directions attain the bound (the bound is tight, and is what
    # the test is about); there all four vertices tie
    tight = e_used[-12:]
    assert np.max(np.abs(tight - HALF_DIHEDRAL)) <= E_TOL, np.degrees(tight)
    # and it is the vertex with the smallest |e_k| wherever that is clear
    srt = np.sort(np.abs(e_true), axis=1)
    clear = srt[:, 1] - srt[:, 0] > 1e-9
    want = np.argmin(np.abs(e_true), axis=1)
    assert np.array_equal(sol.up_vertex[clear], want[clear])
    err = ref.angle_between(sol.direction, u)
    assert err.max() <= DIR_TOL, f"best range: worst direction error {err.max():.3g} rad"
    assert np.all(sol.flags == 0)


@pytest.mark.parametrize("vertex", range(4))
def test_source_on_a_vertex_axis(vertex):
    """Along a vertex axis the face gives no bearing; the up vertex alone fixes u."""
    for sign in (1.0, -1.0):
        u = sign * AXES[vertex]
        sol = solve(ref.plane_wave(u, P), G, "simplex")
        assert sol.ok, flags.flag_names(sol.flags)
        err = float(ref.angle_between(sol.direction, u))
        assert err <= math.sqrt(128 * EPS), f"vertex {vertex} axis {sign:+}: {err:.3g} rad"


def test_near_field_reading_beyond_R_is_clipped_and_flagged():
    # a source 0.1 m beyond vertex d: |r'_d| = 1.19 R, beyond what a far source gives
    p = AXES[3] * (R + 0.1)
    r = range_differences(p, G)
    assert abs(r[3] - r.mean()) > R
    sol = solve(r, G, "simplex", up_vertex=3)
    assert sol.flags & flags.CLIPPED, flags.flag_names(sol.flags)
    assert sol.ok and abs(np.linalg.norm(sol.direction) - 1) <= 8 * EPS
    assert float(ref.angle_between(sol.direction, AXES[3])) <= math.sqrt(128 * EPS)
