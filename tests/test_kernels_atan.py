"""The kernels' inline atan2 (and the SIMD kernels' one-division form) against numpy.arctan2
(the reference)."""

import numpy as np
import pytest
from numba import njit

from tetraloc.solver import _kernels as K

#: allowed error in units in the last place of the reference
MAX_ULP = 4


@njit
def _atan2_array(y, x, out):
    for i in range(y.size):
        out[i] = K._atan2(y[i], x[i])


@njit
def _atan2_simd_array(y, x, out):
    for i in range(y.size):
        out[i] = K._atan2_simd(y[i], x[i])


@pytest.fixture(params=["_atan2", "_atan2_simd"], autouse=True)
def _which(request):
    global _kernel
    _kernel = _atan2_array if request.param == "_atan2" else _atan2_simd_array


_kernel = _atan2_array


def _run(y, x):
    out = np.empty_like(y)
    _kernel(np.ascontiguousarray(y), np.ascontiguousarray(x), out)
    return out


def test_random_over_many_magnitudes():
    rng = np.random.default_rng(7)
    n = 400_000
    y = rng.normal(size=n) * 10.0 ** rng.uniform(-12, 12, n)
    x = rng.normal(size=n) * 10.0 ** rng.uniform(-12, 12, n)
    got = _run(y, x)
    ref = np.arctan2(y, x)
    ulp = np.abs(got - ref) / np.spacing(np.abs(ref))
    assert ulp.max() <= MAX_ULP, f"worst error {ulp.max():.1f} ulp at y={y[ulp.argmax()]}, x={x[ulp.argmax()]}"


def test_near_the_reduction_boundaries():
    # a = tan(pi/8) switches the reduction; |y| = |x| swaps the arguments
    t = np.tan(np.pi / 8)
    a = np.concatenate([np.linspace(t * (1 - 1e-9), t * (1 + 1e-9), 1001), np.linspace(1 - 1e-9, 1 + 1e-9, 1001)])
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            got = _run(sy * a, sx * np.ones_like(a))
            ref = np.arctan2(sy * a, sx * np.ones_like(a))
            assert np.max(np.abs(got - ref) / np.spacing(np.abs(ref))) <= MAX_ULP


@pytest.mark.parametrize(
    "y, x",
    [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 1.0), (-1.0, -1.0),
     (np.inf, 1.0), (1.0, np.inf), (-3.0, 4.0)],
)
def test_special_values(y, x):
    assert _run(np.array([y]), np.array([x]))[0] == pytest.approx(np.arctan2(y, x), abs=1e-15)


def test_nan_propagates():
    assert np.isnan(_run(np.array([np.nan]), np.array([1.0]))[0])
    assert np.isnan(_run(np.array([1.0]), np.array([np.nan]))[0])
