"""Array geometry: Table 1, the paper's equalities (4.1.1), loading, errors, symmetries."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from solver_reference import EPS, table1_vertices, vertex_up_frame

from tetraloc.solver import (
    ArrayGeometry,
    GeometryError,
    far_field_range_differences,
    load_array,
    regular_tetrahedron,
    solve,
    tetrahedral_rotations,
    vertex_up_rotation,
)

#: Vertex coordinates are a handful of float64 operations on R: a few ulps of R.
COORD_TOL = 8 * EPS
#: Products of a few 3x3 rotation matrices built from sines and cosines.
ROT_TOL = 64 * EPS

EDGES = [0.5, 0.05, 2.0]


@pytest.mark.parametrize("edge", EDGES)
def test_table1_vertices_and_equalities(edge):
    g = regular_tetrahedron(edge)
    R = math.sqrt(6.0) / 4.0 * edge
    err = np.max(np.abs(g.positions_m - table1_vertices(R)))
    assert err <= COORD_TOL * R, f"Table 1 vertices off by {err:.3g} m"
    s = g.positions_m
    edges = [np.linalg.norm(s[i] - s[j]) for i, j in itertools.combinations(range(4), 2)]
    assert np.max(np.abs(np.array(edges) - edge)) <= COORD_TOL * edge, edges
    # R = sqrt(6)/4 l: every vertex at distance R from the centroid (the origin)
    assert np.max(np.abs(g.positions_m.mean(axis=0))) <= COORD_TOL * R
    radii = np.linalg.norm(s, axis=1)
    assert np.max(np.abs(radii - R)) <= COORD_TOL * R, radii
    assert abs(g.circumradius_m - R) <= COORD_TOL * R
    assert abs(g.edge_m - edge) <= COORD_TOL * edge
    # t = sqrt(6)/3 l: height of d over the face abc; R = 3/4 t
    t = s[3, 2] - s[0, 2]
    assert abs(t - math.sqrt(6.0) / 3.0 * edge) <= COORD_TOL * edge, t
    assert abs(R - 0.75 * t) <= COORD_TOL * edge
    # Eq. 1: sum of squared distances 4 R^2 = 1.5 l^2
    ssq = float(np.sum(radii**2))
    assert abs(ssq - 1.5 * edge**2) <= COORD_TOL * edge**2, ssq
    assert abs(4 * R**2 - 1.5 * edge**2) <= COORD_TOL * edge**2
    # face circumradius R_f = l / sqrt(3) = 2 sqrt(2) R / 3 (erratum 4.1.1)
    face = s[:3] - s[:3].mean(axis=0)
    rf = np.linalg.norm(face, axis=1)
    assert np.max(np.abs(rf - edge / math.sqrt(3.0))) <= COORD_TOL * edge, rf
    assert abs(edge / math.sqrt(3.0) - 2 * math.sqrt(2.0) * R / 3.0) <= COORD_TOL * edge
    # Eq. 2: the face's sum of squares 3 R_f^2 = l^2
    assert abs(np.sum(rf**2) - edge**2) <= COORD_TOL * edge**2
    # face abc flat, d up, channels 0..3
    assert np.ptp(s[:3, 2]) == 0.0 and s[3, 2] > 0
    assert g.channels == (0, 1, 2, 3)
    assert g.is_regular_tetrahedron


def test_json_loading_without_and_with_channels(tmp_path):
    pos = table1_vertices(0.3) + np.array([1.0, -2.0, 0.5])
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"positions_m": pos.tolist()}))
    g = load_array(plain)
    assert np.array_equal(g.positions_m, pos)
    assert g.channels == (0, 1, 2, 3)

    mapped = tmp_path / "mapped.json"
    mapped.write_text(json.dumps({"positions_m": pos.tolist(), "channels": [2, 0, 3, 1],
                                  "name": "rig"}))
    g2 = ArrayGeometry.from_json(mapped)
    assert g2.channels == (2, 0, 3, 1)
    assert g2.name == "rig"
    assert np.array_equal(g2.positions_m, pos)
    # a round trip through to_dict keeps everything
    again = ArrayGeometry.from_dict(g2.to_dict())
    assert again.channels == g2.channels and np.array_equal(again.positions_m, pos)
    # an offset origin gives the same directions as the centred array
    u = np.array([0.6, 0.0, 0.8])
    r = far_field_range_differences(u, g)
    assert np.max(np.abs(solve(r, g).direction - u)) <= 64 * EPS


def test_presets():
    g = load_array("tetra:0.25")
    assert abs(g.edge_m - 0.25) <= COORD_TOL
    for bare in ("tetra", "tetra:"):  # the edge is required: no silent 0.5 m
        with pytest.raises(GeometryError, match="tetra:EDGE_M"):
            load_array(bare)
    assert load_array(g) is g


BAD_ARRAYS = [
    ("fewer than 3", [[0, 0, 0], [1, 0, 0]], "at least 3 sensors"),
    ("coincident", [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], "same position"),
    ("colinear", [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], "one line"),
    ("nan", [[0, 0, 0], [1, 0, 0], [0, np.nan, 0], [0, 0, 1]], "not finite"),
    ("inf", [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.inf]], "not finite"),
    ("wrong width", [[0, 0], [1, 0], [0, 1]], "shape (M, 3)"),
]


@pytest.mark.parametrize("label,pos,needle", BAD_ARRAYS, ids=[b[0] for b in BAD_ARRAYS])
def test_bad_positions_are_refused_clearly(label, pos, needle):
    with pytest.raises(GeometryError) as exc:
        ArrayGeometry(np.array(pos, dtype=float))
    assert needle in str(exc.value), f"{label}: message was {exc.value!s}"


def test_coplanar_array_refused_for_3d_solves():
    g = ArrayGeometry([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])  # accepted as an array
    assert g.is_coplanar
    for method in ("farfield", "exact"):
        with pytest.raises(GeometryError) as exc:
            solve(np.zeros(4), g, method)
        msg = str(exc.value)
        assert "one plane" in msg and "solve_degraded" in msg, msg
    with pytest.raises(GeometryError, match="one plane"):
        g.require_3d()


def test_simplex_needs_regular_tetrahedron():
    pos = table1_vertices(0.3)
    pos[3, 2] += 0.05
    g = ArrayGeometry(pos)
    with pytest.raises(GeometryError) as exc:
        solve(np.zeros(4), g, "simplex")
    msg = str(exc.value)
    assert "regular tetrahedron" in msg and "farfield" in msg, msg


def test_file_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{positions_m: [[0, 0, 0]")
    with pytest.raises(GeometryError) as exc:
        load_array(bad)
    assert "not valid JSON" in str(exc.value) and "bad.json" in str(exc.value), str(exc.value)

    missing = tmp_path / "nope.json"
    with pytest.raises(GeometryError) as exc:
        load_array(missing)
    assert "does not exist" in str(exc.value) and "nope.json" in str(exc.value), str(exc.value)

    nokey = tmp_path / "nokey.json"
    nokey.write_text(json.dumps({"pos": [[0, 0, 0]]}))
    with pytest.raises(GeometryError) as exc:
        load_array(nokey)
    assert "positions_m" in str(exc.value), str(exc.value)

    few = tmp_path / "few.json"
    few.write_text(json.dumps({"positions_m": [[0, 0, 0], [1, 0, 0]]}))
    with pytest.raises(GeometryError) as exc:
        load_array(few)
    assert "few.json" in str(exc.value) and "at least 3" in str(exc.value), str(exc.value)

    badch = tmp_path / "badch.json"
    badch.write_text(json.dumps({"positions_m": table1_vertices(0.3).tolist(),
                                 "channels": [0, 1, 2]}))
    with pytest.raises(GeometryError) as exc:
        load_array(badch)
    assert "channels" in str(exc.value), str(exc.value)


@pytest.mark.parametrize("spec", ["tetra:abc", "tetra:-1", "tetra:nan", "nonsense"])
def test_bad_presets(spec):
    with pytest.raises(GeometryError) as exc:
        load_array(spec)
    msg = str(exc.value)
    assert spec.partition(":")[2] in msg or spec in msg, msg
    assert "tetra:0.5" in msg or "edge" in msg, msg


def test_tetrahedral_rotations_form_the_group():
    g = regular_tetrahedron(0.5)
    rots, perms = tetrahedral_rotations(g)
    s = g.centred_m
    assert rots.shape == (12, 3, 3) and perms.shape == (12, 4)
    for q, p in zip(rots, perms, strict=True):
        err = np.max(np.abs(q @ q.T - np.eye(3)))
        assert err <= ROT_TOL, f"not orthonormal by {err:.3g}"
        assert abs(np.linalg.det(q) - 1.0) <= ROT_TOL, "not a proper rotation"
        # maps the vertex set onto itself, as the permutation says
        moved = s @ q.T
        assert np.max(np.abs(moved - s[p])) <= ROT_TOL * g.circumradius_m
        assert sorted(p) == [0, 1, 2, 3]
    # distinct
    for i, j in itertools.combinations(range(12), 2):
        assert np.max(np.abs(rots[i] - rots[j])) > 0.5, (i, j)
    assert len({tuple(p) for p in perms}) == 12
    # closed under products and inverses: a group (the even permutations, A4)
    for a, b in itertools.product(range(12), repeat=2):
        prod = rots[a] @ rots[b]
        d = np.max(np.abs(rots - prod), axis=(1, 2))
        assert d.min() <= ROT_TOL, f"R{a} R{b} is not in the set (nearest {d.min():.3g})"
    for p in perms:
        inversions = sum(p[i] > p[j] for i, j in itertools.combinations(range(4), 2))
        assert inversions % 2 == 0, f"odd permutation {p}: a reflection, not a rotation"


@pytest.mark.parametrize("vertex", range(4))
def test_vertex_up_rotation(vertex):
    g = regular_tetrahedron(0.5)
    R = g.circumradius_m
    q, roles = vertex_up_rotation(g, vertex)
    assert roles[3] == vertex and sorted(roles) == [0, 1, 2, 3]
    assert abs(np.linalg.det(q) - 1.0) <= ROT_TOL
    up = q @ g.centred_m[vertex]
    assert np.max(np.abs(up - [0.0, 0.0, R])) <= ROT_TOL * R, up
    # the whole array lands on Table 1 with the roles given
    moved = g.centred_m[list(roles)] @ q.T
    err = np.max(np.abs(moved - table1_vertices(R)))
    assert err <= ROT_TOL * R, f"vertex-up frame differs from Table 1 by {err:.3g} m"
    # and the test suite's own construction agrees on where the up vertex goes
    q2, roles2 = vertex_up_frame(g.positions_m, vertex)
    moved2 = g.centred_m[list(roles2)] @ q2.T
    assert np.max(np.abs(moved2 - table1_vertices(R))) <= ROT_TOL * R
    assert np.max(np.abs(q2 @ g.centred_m[vertex] - up)) <= ROT_TOL * R


def test_vertex_up_rotation_of_a_turned_array():
    g0 = regular_tetrahedron(0.5)
    rng = np.random.default_rng(7)
    a, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a *= np.sign(np.linalg.det(a))
    g = g0.rotated(a)
    for vertex in range(4):
        q, roles = vertex_up_rotation(g, vertex)
        moved = g.centred_m[list(roles)] @ q.T
        err = np.max(np.abs(moved - table1_vertices(g.circumradius_m)))
        assert err <= ROT_TOL * g.circumradius_m, f"vertex {vertex}: {err:.3g} m"
    with pytest.raises(ValueError, match="vertex must be 0, 1, 2 or 3"):
        vertex_up_rotation(g, 4)
