"""The round-trip (echo) solver as a solver function: exact on exact times, every method, clear refusals.

References are independent of the solver: round-trip times are numpy norms of the positions.
"""

from __future__ import annotations

import numpy as np
import pytest

from tetraloc.errors import InputError
from tetraloc.solver import (
    METHODS,
    ArrayGeometry,
    GeometryError,
    regular_tetrahedron,
    round_trip_times,
    solve_round_trip,
    transmitter_position,
)

G = regular_tetrahedron(0.5)
C = 1500.0


def _points(n, seed, r_lo=0.8, r_hi=200.0):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(r_lo, r_hi, n)[:, None]


def test_forward_model_is_out_and_back():
    p = np.array([[3.0, -2.0, 1.0]])
    q = np.array([0.1, 0.0, -0.05])
    t = round_trip_times(p, G, C, transmitter_m=q)
    want = (np.linalg.norm(p[0] - q) + np.linalg.norm(p[0] - G.positions_m, axis=1)) / C
    assert t.shape == (1, 4)
    assert np.max(np.abs(t[0] - want)) < 1e-18  # TOL: the same arithmetic, round-off of a 5 ms time
    assert np.array_equal(round_trip_times(p[0], G, C), round_trip_times(p, G, C))


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_round_trip_recovers_the_point(method):
    p = _points(50, seed=int(METHODS.index(method)))
    t = round_trip_times(p, G, C)
    est, res = solve_round_trip(t, G, C, method=method)
    assert est.shape == (50, 3) and res.shape == (50,)
    assert np.max(np.linalg.norm(est - p, axis=1)) < 1e-9  # TOL 1e-9 m: round-off only
    assert np.max(res) < 1e-9


def test_off_centroid_transmitter_and_one_row():
    q = (0.2, 0.1, -0.3)
    p = np.array([2.0, -7.0, 0.5])
    est, res = solve_round_trip(round_trip_times(p, G, C, transmitter_m=q)[0], G, C, transmitter_m=q)
    assert est.shape == (1, 3) and np.linalg.norm(est[0] - p) < 1e-9


def test_noisy_times_give_their_misfit():
    p = _points(20, seed=9, r_lo=3.0, r_hi=30.0)
    t = round_trip_times(p, G, C)
    t = t + 1e-7 * np.random.default_rng(1).standard_normal(t.shape)  # 0.1 us: 0.15 mm of path
    est, res = solve_round_trip(t, G, C)
    assert np.all(res > 0) and np.all(res < 1.5e-4 * 2)
    # geometric dilution over a 0.5 m array: TOL 5 cm at up to 30 m for 0.15 mm of path noise
    assert np.max(np.linalg.norm(est - p, axis=1)) < 0.05


def test_empty_and_bad_rows():
    est, res = solve_round_trip(np.zeros((0, 4)), G, C)
    assert est.shape == (0, 3) and res.shape == (0,)
    t = round_trip_times(_points(3, seed=2), G, C)
    t[1, 2] = np.nan
    est, _ = solve_round_trip(t, G, C)
    assert np.all(np.isfinite(est[[0, 2]])) and np.all(np.isnan(est[1]))


def test_default_transmitter_is_the_centroid():
    assert np.array_equal(transmitter_position(G), G.centroid_m)
    assert np.array_equal(transmitter_position(G, [1, 2, 3]), [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    "kwargs, err, msg",
    [
        (dict(arrivals_s=np.zeros((2, 3))), InputError, r"arrivals_s must have shape \(N, 4\)"),
        (dict(arrivals_s=np.zeros((2, 4)) + 1j), InputError, "complex"),
        (dict(speed_m_s=-1.0), InputError, "speed of propagation"),
        (dict(transmitter_m=(0.0, 1.0)), InputError, r"transmitter_m must be three finite coordinates.*\(0\.0, 1\.0\)"),
        (dict(transmitter_m=(0.0, np.nan, 1.0)), InputError, "three finite coordinates"),
        (dict(method="newton"), InputError, "method must be one of simplex, farfield, exact; got 'newton'"),
        (dict(iterations=0), InputError, "iterations must be a whole number >= 1.*got 0"),
        (dict(iterations=2.5), InputError, "got 2.5"),
        (dict(geometry="tetra:0.5"), GeometryError, "geometry must be an ArrayGeometry.*'tetra:0.5'"),
        (dict(geometry=ArrayGeometry([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])), GeometryError,
         "not all in one plane"),
    ],
)
def test_bad_input_is_refused_clearly(kwargs, err, msg):
    args = dict(arrivals_s=np.full((2, 4), 0.01), geometry=G, speed_m_s=C)
    args.update(kwargs)
    with pytest.raises(err, match=msg):
        solve_round_trip(args.pop("arrivals_s"), args.pop("geometry"), args.pop("speed_m_s"), **args)


def test_bad_points_are_refused_clearly():
    with pytest.raises(InputError, match=r"points_m must have shape \(N, 3\)"):
        round_trip_times(np.zeros((2, 2)), G, C)
    with pytest.raises(InputError, match="speed of propagation"):
        round_trip_times(np.zeros((1, 3)), G, 0.0)
