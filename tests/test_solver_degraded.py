"""Degraded mode (docs/method.md section 5, paper 7.2) and range from height (docs/method.md section 6)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import solver_reference as ref
from solver_reference import EPS

from tetraloc.solver import flags, range_from_height, regular_tetrahedron, solve_degraded

G = regular_tetrahedron(0.5)
P = G.positions_m
FACES = [(0, 1, 2), (1, 2, 3), (0, 2, 3), (0, 1, 3)]
#: Readings of a face give the in-plane part h of u to round-off; the out-of-plane
#: part sqrt(1 - |h|^2) then loses accuracy as 1/sin(face angle). Keep sources at
#: least 5 degrees off the face plane: 64 ulps / sin(5 deg) ~ 1.6e-13.
MIN_FACE_ANGLE = math.radians(5.0)
DIR_TOL = 64 * EPS / math.sin(MIN_FACE_ANGLE)


def directions_off_face(face, n, seed):
    up = ({0, 1, 2, 3} - set(face)).pop()
    axis = ref.unit(P[up] - P.mean(axis=0))
    u = ref.unit(np.random.default_rng(seed).normal(size=(4 * n, 3)))
    keep = np.abs(u @ axis) >= math.sin(MIN_FACE_ANGLE)
    return u[keep][:n], axis


@pytest.mark.parametrize("face", FACES)
def test_both_mirrors_returned_and_truth_is_one(face):
    u, axis = directions_off_face(face, 500, 60 + face[0] + face[2])
    r = ref.plane_wave(u, P)
    sol = solve_degraded(r, G, face)  # (N, 4) in, sensors named
    sol3 = solve_degraded(r[:, list(face)], G.subset(face))  # (N, 3) on a 3-sensor array
    assert np.allclose(sol3.direction, sol.direction, atol=DIR_TOL) or np.allclose(
        sol3.direction, sol.mirror, atol=DIR_TOL
    )
    e1 = ref.angle_between(sol.direction, u)
    e2 = ref.angle_between(sol.mirror, u)
    worst = float(np.max(np.minimum(e1, e2)))
    assert worst <= DIR_TOL, f"face {face}: truth not among the mirrors, worst {worst:.3g} rad"
    # mirrors of each other in the face plane
    refl = sol.direction - 2 * np.outer(sol.direction @ sol.normal, sol.normal)
    assert np.max(np.abs(refl - sol.mirror)) <= DIR_TOL
    # the normal points to the vertex left out; unresolved, direction is on its side
    assert float(sol.normal @ axis) > 0.999
    assert np.all(sol.direction @ sol.normal >= 0)
    # flags as documented: DEGRADED always, AMBIGUOUS while unresolved
    assert np.all(sol.flags & flags.DEGRADED)
    assert np.all(sol.flags & flags.AMBIGUOUS)
    assert not np.any(sol.resolved)
    # face angle = |angle to the face plane| (Eq. 14 corrected)
    fa = np.abs(np.arcsin(u @ axis))
    assert np.max(np.abs(sol.face_angle - fa)) <= DIR_TOL
    # the paper-literal reference gives the same pair
    for i in range(0, len(u), 25):
        above, below = ref.degraded_pair(r[i, list(face)], P, face)
        assert float(ref.angle_between(sol.direction[i], above)) <= DIR_TOL, i
        assert float(ref.angle_between(sol.mirror[i], below)) <= DIR_TOL, i


def test_height_sign_and_previous_pick_the_truth():
    u, axis = directions_off_face((0, 1, 2), 400, 70)
    u = u[np.abs(u[:, 2]) > 1e-3]
    r = ref.plane_wave(u, P)
    hs = np.sign(u[:, 2])
    by_height = solve_degraded(r, G, (0, 1, 2), height_sign=hs)
    err = ref.angle_between(by_height.direction, u)
    assert err.max() <= DIR_TOL, f"height_sign picked the wrong mirror: {err.max():.3g} rad"
    assert np.all(by_height.resolved)
    assert np.all(by_height.flags == flags.DEGRADED), np.unique(by_height.flags)
    # scalar hint for a whole batch of sources above the array
    above = u[:, 2] > 0
    s = solve_degraded(r[above], G, (0, 1, 2), height_sign=1.0)
    assert ref.angle_between(s.direction, u[above]).max() <= DIR_TOL

    rng = np.random.default_rng(71)
    prev = ref.unit(u + rng.normal(scale=0.05, size=u.shape))  # an earlier, rougher fix
    by_prev = solve_degraded(r, G, (0, 1, 2), previous=prev)
    err = ref.angle_between(by_prev.direction, u)
    assert err.max() <= DIR_TOL, f"previous picked the wrong mirror: {err.max():.3g} rad"
    assert np.all(by_prev.flags == flags.DEGRADED)

    # a face whose plane is tilted: height sign still resolves where the mirrors differ in z
    u2, _ = directions_off_face((1, 2, 3), 400, 72)
    r2 = ref.plane_wave(u2, P)
    s2 = solve_degraded(r2, G, (1, 2, 3), height_sign=np.sign(u2[:, 2]))
    differ = np.sign(s2.direction[:, 2]) != np.sign(s2.mirror[:, 2])
    assert differ.sum() > 50
    err = ref.angle_between(s2.direction[differ], u2[differ])
    assert err.max() <= DIR_TOL, f"tilted face: {err.max():.3g} rad"
    # where both mirrors have the same sign of z, the height cannot tell: still ambiguous
    assert np.all(s2.flags[~differ] & flags.AMBIGUOUS)


def test_in_plane_source_has_no_mirror():
    u = ref.direction(0.4, 0.0)
    sol = solve_degraded(ref.plane_wave(u, P), G, (0, 1, 2))
    assert float(ref.angle_between(sol.direction, u)) <= DIR_TOL
    assert np.array_equal(sol.direction, sol.mirror)
    assert sol.flags == flags.DEGRADED, flags.flag_names(sol.flags)


def test_degraded_single_row_shapes():
    u = ref.direction(1.0, 0.3)
    sol = solve_degraded(ref.plane_wave(u, P)[:3], G.subset([0, 1, 2]))
    assert sol.direction.shape == (3,) and sol.mirror.shape == (3,)
    assert np.shape(sol.flags) == () and np.shape(sol.face_angle) == ()


# -- range from height -------------------------------------------------------------
def test_range_from_height():
    el = np.radians([30.0, -45.0, 10.0, 89.0])
    h = np.array([10.0, -7.0, 1.0, 3.0])
    rng_m, obs = range_from_height(h, el)
    assert np.all(obs)
    want = h / np.sin(el)
    assert np.max(np.abs(rng_m - want) / want) <= 4 * EPS, rng_m
    assert math.isclose(float(range_from_height(10.0, math.radians(30.0))[0]), 20.0,
                        rel_tol=4 * EPS)


def test_range_from_height_near_zero_elevation_is_not_divided():
    el = np.array([0.0, 1e-12, -1e-6, math.radians(0.5), math.radians(30.0), -0.3])
    h = np.array([5.0, 5.0, -5.0, 5.0, -5.0, 2.0])  # last two: height and elevation disagree
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a division by ~0 would warn
        rng_m, obs = range_from_height(h, el)
    assert not obs.any(), obs
    assert np.all(np.isnan(rng_m)), rng_m
    # the threshold is the caller's
    rng_m, obs = range_from_height(5.0, math.radians(0.5), min_elevation=math.radians(0.1))
    assert obs and math.isclose(float(rng_m), 5.0 / math.sin(math.radians(0.5)), rel_tol=4 * EPS)
    # non-finite inputs: not observable, no crash
    rng_m, obs = range_from_height([np.nan, 1.0], [0.5, np.inf])
    assert not obs.any() and np.all(np.isnan(rng_m))
