"""numba kernels of the solvers. They check nothing: the public functions in
:mod:`solver._solve` validate shapes, dtypes and geometry first.

Each kernel is written once as a plain Python function and compiled twice,
serial and ``parallel=True`` (``prange`` is ``range`` in the serial build), so
that ``NUMBA_DISABLE_JIT=1`` runs the very same source as a reference.

Every kernel loops over rows ``n`` of an (N, M) array of range differences in
metres and writes its outputs in place. Directions are unit vectors from the
array centroid towards the source; flags are the bits of :mod:`solver._flags`.
"""

from __future__ import annotations

import math
import types

import numpy as np
from numba import prange

from .._numba import njit

from .._numba import CACHE, FASTMATH
from ._flags import (
    AMBIGUOUS,
    CLIPPED,
    DEGENERATE,
    FARFIELD_FALLBACK,
    INCONSISTENT,
    INVALID,
    NO_RANGE,
)

TWO_PI = 2.0 * math.pi
EPS = 2.220446049250313e-16  # float64 machine epsilon
DBL_MAX = 1.7976931348623157e308  # largest finite float64
#: A range is reported when the inverse range exceeds this many of its standard
#: deviations; below, only the direction is (a false range 1 time in 3.5 million for
#: Gaussian noise). A near solution that fits better than the far field by this
#: squared (in sigma^2, whitened) is always taken for the direction.
KAPPA_SIGNIFICANCE = 5.0
#: With sigma given, a near solution replaces the far-field direction where the chance
#: that a far source fits a near solution that much better, times the squared angle
#: between the two, stays below this fraction of the far-field direction variance
#: (see _near_wins), so that far sources lose only that fraction of mean squared
#: error. The loss comes as rare gross errors (a far source taken for a near twin
#: many standard deviations away), which dominate an RMS over a few thousand rows;
#: a larger value gains near sources little. benchmarks/crlb.py (part 1 of
#: ``python -m benchmarks``) measures both sides (docs/method.md section 4.3).
FAR_FIELD_EXCESS = 0.002
#: ... and only where it fits better by at least this, in sigma^2 (Akaike's penalty
#: for the one parameter more, kappa).
NEAR_LR_MIN = 2.0
#: The exact solver's Gauss-Newton stops where a step would move the direction by no more than
#: this many machine epsilons (radians) and the inverse range by as many over the array's size
#: (the modelled differences by a few ulps of it): beyond, it only traded ulps, up to its 12
#: iterations, each ending in 8 failed halvings. 8: on 320,000 varied rows (docs/speed.md
#: section 9) no flag and no choice of solution changed, directions moved by < 1e-13 rad;
#: with 16, 57 of 200,000 far rows without a given noise lost an AMBIGUOUS flag decided on
#: round-off.
EXACT_STEP_ULPS = 8.0
#: Rows of the exact solver that share one set of scratch arrays (and one task of the
#: parallel build).
EXACT_CHUNK_ROWS = 256
#: The exact solver's number of sensors, fixed when it is compiled: 0 in the build for any
#: number (read from the rows), 4 in the build for tetrahedra (``exact4``; see _compile).
_EXACT_SENSORS = 0
#: Rows per task of the SIMD kernels' parallel build: input and outputs (82-91 bytes a
#: row) well within a core's L2 cache.
SIMD_CHUNK_ROWS = 4096
_TAN_PI_8 = 0.41421356237309503
_PI_4 = math.pi / 4.0
_PI_2 = math.pi / 2.0
# atan(t) = t + t z P(z), z = t^2, |t| <= tan(pi/8): coefficients from tools/fit_atan.py
# (Chebyshev fit, worst relative error 1.1e-16 in float64)
_ATAN_P = (
    -0.3333333333333333,
    0.19999999999999804,
    -0.14285714285659828,
    0.11111111105155447,
    -0.09090908753500877,
    0.07692296375032143,
    -0.06666424885738255,
    0.05878928997834775,
    -0.05230454270650244,
    0.04551593220626549,
    -0.034570561981427744,
    0.016285756855221028,
)


def _atan_unreduce(t, big, swap, x, y):
    """atan2(y, x) from the reduced argument t (|t| <= tan(pi/8)) of :func:`_atan2` and
    :func:`_atan2_simd`: the minimax polynomial, then the reductions undone."""
    z = t * t
    p = _ATAN_P[11]
    p = p * z + _ATAN_P[10]
    p = p * z + _ATAN_P[9]
    p = p * z + _ATAN_P[8]
    p = p * z + _ATAN_P[7]
    p = p * z + _ATAN_P[6]
    p = p * z + _ATAN_P[5]
    p = p * z + _ATAN_P[4]
    p = p * z + _ATAN_P[3]
    p = p * z + _ATAN_P[2]
    p = p * z + _ATAN_P[1]
    p = p * z + _ATAN_P[0]
    r = t + t * z * p
    r = r + _PI_4 if big else r
    r = _PI_2 - r if swap else r
    r = math.pi - r if x < 0.0 else r
    return math.copysign(r, y)


def _atan2(y, x):
    """atan2 to within about one ulp, with no call into libm and no branch.

    numba's math.atan2 calls the C library once per element, which costs more
    than numpy's vectorised arctan2; this polynomial form inlines into the
    kernels instead (benchmarks/solver_throughput.py times the solvers). The
    octant reduction is written with selects, so that a loop over rows compiles
    to SIMD code (a data-dependent branch per octant was mispredicted half the
    time and kept the loop scalar); the arithmetic is the same as with branches,
    to the bit. Checked against numpy.arctan2 in tests/test_kernels_atan.py.
    """
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    num = ax if swap else ay
    den = ay if swap else ax
    a = num / (den if den != 0.0 else 1.0)  # atan2(0, 0) = 0
    big = a > _TAN_PI_8
    # both reductions are computed and one is kept: a division costs less than a branch
    # that the data decide
    t = (a - 1.0) / (a + 1.0) if big else a
    return _atan_unreduce(t, big, swap, x, y)


def _atan2_simd(y, x):
    """_atan2 with one division instead of two, for the SIMD kernels (_farfield4_rows,
    _simplex4_rows): above tan(pi/8) the reduced argument (a - 1) / (a + 1), a = num / den,
    is taken as (num - den) / (num + den), which rounds once instead of twice (about 20 % off
    a far-field row). Held to the same few ulps of numpy.arctan2 as _atan2
    (tests/test_kernels_atan.py), but not the same bits.
    """
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    num = ax if swap else ay
    den = ay if swap else ax
    big = num > _TAN_PI_8 * den
    tn = num - den if big else num
    td = num + den if big else (den if den != 0.0 else 1.0)  # atan2(0, 0) = 0 / 1
    t = tn / td
    return _atan_unreduce(t, big, swap, x, y)


def _store_far4(n, ux, uy, uz, good, ss, g00, g01, g02, g10, g11, g12, g20, g21, g22, df, out_az, out_el, out_q):
    """The SIMD kernels' row output: unit vector u (flat ``df``), its azimuth and elevation, and the
    consistency ratio ``ss / u^T G u`` (G's entries as scalars, hoisted by the caller), NaN where
    not ``good``; returns the ratio (selects, no branches)."""
    az = _azimuth_simd(ux, uy)
    el = _atan2_simd(uz, math.sqrt(ux * ux + uy * uy))
    quad = (
        ux * (g00 * ux + g01 * uy + g02 * uz)
        + uy * (g10 * ux + g11 * uy + g12 * uz)
        + uz * (g20 * ux + g21 * uy + g22 * uz)
    )
    q = ss / quad
    df[3 * n] = ux if good else np.nan
    df[3 * n + 1] = uy if good else np.nan
    df[3 * n + 2] = uz if good else np.nan
    out_az[n] = az if good else np.nan
    out_el[n] = el if good else np.nan
    out_q[n] = q if good else np.nan
    return q


def _azimuth_simd(x, y):
    """_azimuth with _atan2_simd."""
    az = _atan2_simd(y, x)
    az = az + TWO_PI if az < 0.0 else az
    return az - TWO_PI if az >= TWO_PI else az


def _azimuth(x, y):
    """Azimuth of (x, y) in [0, 2 pi), radians."""
    az = _atan2(y, x)
    az = az + TWO_PI if az < 0.0 else az
    return az - TWO_PI if az >= TWO_PI else az


def _row_is_finite(r, n, m):
    for k in range(m):
        v = r[n, k]
        if not (v - v == 0.0):  # False for NaN and +-inf, also under fastmath without nnan
            return False
    return True


def _write_direction(x, y, z, n, out_dir, out_az, out_el):
    """Store a unit vector and its azimuth in [0, 2 pi) and elevation (radians)."""
    out_dir[n, 0] = x
    out_dir[n, 1] = y
    out_dir[n, 2] = z
    out_az[n] = _azimuth(x, y)
    out_el[n] = _atan2(z, math.sqrt(x * x + y * y))


def _invalidate(n, flag, out_dir, out_az, out_el, out_q, out_flags):
    for i in range(3):
        out_dir[n, i] = np.nan
    out_az[n] = np.nan
    out_el[n] = np.nan
    out_q[n] = np.nan
    out_flags[n] = flag


def _quad(ux, uy, uz, gram):
    """u^T S_c^T S_c u: sum r'^2 that a far source in direction u would give."""
    return (
        ux * (gram[0, 0] * ux + gram[0, 1] * uy + gram[0, 2] * uz)
        + uy * (gram[1, 0] * ux + gram[1, 1] * uy + gram[1, 2] * uz)
        + uz * (gram[2, 0] * ux + gram[2, 1] * uy + gram[2, 2] * uz)
    )


def _consistency(rc, m, ux, uy, uz, gram):
    """sum r'^2 over the same for a far source in direction u: 1 when consistent."""
    s = 0.0
    for k in range(m):
        s += rc[k] * rc[k]
    return s / _quad(ux, uy, uz, gram)


def _farfield_rows(r, pinv, gram, tol, out_dir, out_az, out_el, out_q, out_flags):
    """Far-field least squares (docs/method.md section 3): u = -pinv(S_c) r', normalised.

    r : (N, M) range differences, m.  pinv : (3, M) pseudo-inverse of the
    centred positions.  gram : (3, 3) S_c^T S_c.  tol : consistency tolerance.
    """
    nrows, m = r.shape
    for n in prange(nrows):
        if not _row_is_finite(r, n, m):
            _invalidate(n, INVALID, out_dir, out_az, out_el, out_q, out_flags)
            continue
        mean = 0.0
        for k in range(m):
            mean += r[n, k]
        mean /= m
        ux = 0.0
        uy = 0.0
        uz = 0.0
        ss = 0.0
        for k in range(m):
            v = r[n, k] - mean
            ss += v * v
            ux -= pinv[0, k] * v
            uy -= pinv[1, k] * v
            uz -= pinv[2, k] * v
        norm = math.sqrt(ux * ux + uy * uy + uz * uz)
        if not norm > 0.0:
            _invalidate(n, DEGENERATE, out_dir, out_az, out_el, out_q, out_flags)
            continue
        ux /= norm
        uy /= norm
        uz /= norm
        _write_direction(ux, uy, uz, n, out_dir, out_az, out_el)
        q = ss / _quad(ux, uy, uz, gram)
        out_q[n] = q
        out_flags[n] = INCONSISTENT if abs(q - 1.0) > tol else 0


def _finite4(r0, r1, r2, r3):
    """All four values finite (not NaN, not +-inf), without a branch."""
    return (abs(r0) <= DBL_MAX) & (abs(r1) <= DBL_MAX) & (abs(r2) <= DBL_MAX) & (abs(r3) <= DBL_MAX)


def _farfield4_rows(r, pinv, gram, tol, out_dir, out_az, out_el, out_q, out_flags):
    """_farfield_rows for four sensors, written so that the loop over rows compiles to SIMD code.

    The same formulas, row by row, as _farfield_rows (to round-off: the compiler orders
    the unrolled sums differently, and atan2 is _atan2_simd); the differences are in how
    it is spelled for the compiler: the four sensors and the constants are unrolled into
    scalars, the 2-D arrays are read and written through flat views (so that the
    distance between rows is a constant and the loop has no unknown memory
    dependence), the divisions need no zero check (numpy error model) and the
    NaN rows are chosen with selects instead of a branch out of the loop.
    """
    nrows = r.shape[0]
    rf = r.reshape(nrows * 4)
    df = out_dir.reshape(nrows * 3)
    p00 = pinv[0, 0]
    p01 = pinv[0, 1]
    p02 = pinv[0, 2]
    p03 = pinv[0, 3]
    p10 = pinv[1, 0]
    p11 = pinv[1, 1]
    p12 = pinv[1, 2]
    p13 = pinv[1, 3]
    p20 = pinv[2, 0]
    p21 = pinv[2, 1]
    p22 = pinv[2, 2]
    p23 = pinv[2, 3]
    g00 = gram[0, 0]
    g01 = gram[0, 1]
    g02 = gram[0, 2]
    g10 = gram[1, 0]
    g11 = gram[1, 1]
    g12 = gram[1, 2]
    g20 = gram[2, 0]
    g21 = gram[2, 1]
    g22 = gram[2, 2]
    for n in range(nrows):  # the parallel build runs chunks of rows (_simd_chunks)
        r0 = rf[4 * n]
        r1 = rf[4 * n + 1]
        r2 = rf[4 * n + 2]
        r3 = rf[4 * n + 3]
        finite = _finite4(r0, r1, r2, r3)
        mean = (r0 + r1 + r2 + r3) / 4.0
        v0 = r0 - mean
        v1 = r1 - mean
        v2 = r2 - mean
        v3 = r3 - mean
        ss = v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
        ux = -(_dot4(p00, p01, p02, p03, v0, v1, v2, v3))
        uy = -(_dot4(p10, p11, p12, p13, v0, v1, v2, v3))
        uz = -(_dot4(p20, p21, p22, p23, v0, v1, v2, v3))
        norm = math.sqrt(ux * ux + uy * uy + uz * uz)
        good = finite & (norm > 0.0)
        ux /= norm
        uy /= norm
        uz /= norm
        q = _store_far4(n, ux, uy, uz, good, ss, g00, g01, g02, g10, g11, g12, g20, g21, g22, df, out_az, out_el,
                        out_q)
        flag = INCONSISTENT if abs(q - 1.0) > tol else 0
        out_flags[n] = flag if good else (DEGENERATE if finite else INVALID)


def _dot4(a0, a1, a2, a3, v0, v1, v2, v3):
    """a . v for four components, in order."""
    return a0 * v0 + a1 * v1 + a2 * v2 + a3 * v3


def _pick4(k, a0, a1, a2, a3):
    """The k-th of four values (k in 0..3), with selects."""
    return a0 if k == 0 else (a1 if k == 1 else (a2 if k == 2 else a3))


def _face_coefs(face_pinv, k):
    """face_pinv[k] as a flat tuple of 12 (row-major), for the loop to hold in registers."""
    return (
        face_pinv[k, 0, 0], face_pinv[k, 0, 1], face_pinv[k, 0, 2], face_pinv[k, 0, 3],
        face_pinv[k, 1, 0], face_pinv[k, 1, 1], face_pinv[k, 1, 2], face_pinv[k, 1, 3],
        face_pinv[k, 2, 0], face_pinv[k, 2, 1], face_pinv[k, 2, 2], face_pinv[k, 2, 3],
    )


def _simplex4_rows(
    r, axes, radii, face_pinv, gram, up_mode, tol, out_dir, out_az, out_el, out_q, out_flags, out_up,
    out_face,
):
    """The paper's direct method (docs/method.md section 2), written in the array frame.

    axes : (4, 3) unit vectors from the centroid to each vertex.  radii : (4,)
    their distances.  face_pinv : (4, 3, 4) for each up vertex k, the
    pseudo-inverse of the opposite face's vertices about the face centre, placed
    in the columns of the face's sensors (column k is zero): ``-face_pinv[k] @ r``
    is the source direction projected on the face plane (Eq. 10-13).
    up_mode : -1 for the best-range vertex (the paper's Section 6; docs/method.md
    section 2.5), else the fixed up vertex.

    _simplex_rows written, like _farfield4_rows, so that the loop over rows compiles to
    SIMD code: the up vertex's constants are chosen with selects (_pick4) from scalars
    held out of the loop, and the NaN rows with selects instead of a branch.
    """
    nrows = r.shape[0]
    rf = r.reshape(nrows * 4)
    df = out_dir.reshape(nrows * 3)
    f0 = _face_coefs(face_pinv, 0)
    f1 = _face_coefs(face_pinv, 1)
    f2 = _face_coefs(face_pinv, 2)
    f3 = _face_coefs(face_pinv, 3)
    ra0 = radii[0]
    ra1 = radii[1]
    ra2 = radii[2]
    ra3 = radii[3]
    a0x, a0y, a0z = axes[0, 0], axes[0, 1], axes[0, 2]
    a1x, a1y, a1z = axes[1, 0], axes[1, 1], axes[1, 2]
    a2x, a2y, a2z = axes[2, 0], axes[2, 1], axes[2, 2]
    a3x, a3y, a3z = axes[3, 0], axes[3, 1], axes[3, 2]
    g00, g01, g02 = gram[0, 0], gram[0, 1], gram[0, 2]
    g10, g11, g12 = gram[1, 0], gram[1, 1], gram[1, 2]
    g20, g21, g22 = gram[2, 0], gram[2, 1], gram[2, 2]
    for n in range(nrows):  # the parallel build runs chunks of rows (_simd_chunks)
        r0 = rf[4 * n]
        r1 = rf[4 * n + 1]
        r2 = rf[4 * n + 2]
        r3 = rf[4 * n + 3]
        finite = _finite4(r0, r1, r2, r3)
        mean = 0.25 * (r0 + r1 + r2 + r3)  # Eq. 7 offset: P at infinity
        v0 = r0 - mean
        v1 = r1 - mean
        v2 = r2 - mean
        v3 = r3 - mean
        ss = v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
        # Eq. 8: elevation of the source over the plane normal to vertex k's axis; the
        # best vertex is the first one nearest its equator
        e0 = abs(v0 / ra0)
        e1 = abs(v1 / ra1)
        e2 = abs(v2 / ra2)
        e3 = abs(v3 / ra3)
        kb = 0
        eb = e0
        kb = 1 if e1 < eb else kb
        eb = e1 if e1 < eb else eb
        kb = 2 if e2 < eb else kb
        eb = e2 if e2 < eb else eb
        kb = 3 if e3 < eb else kb
        up = kb if up_mode < 0 else up_mode
        s = -_pick4(up, v0, v1, v2, v3) / _pick4(up, ra0, ra1, ra2, ra3)
        clipped = (s > 1.0) | (s < -1.0)
        s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
        c = math.sqrt(1.0 - s * s)
        # Eq. 9-13: bearing in the face plane.
        hx = -_pick4(
            up, _dot4(f0[0], f0[1], f0[2], f0[3], v0, v1, v2, v3),
            _dot4(f1[0], f1[1], f1[2], f1[3], v0, v1, v2, v3),
            _dot4(f2[0], f2[1], f2[2], f2[3], v0, v1, v2, v3), _dot4(f3[0], f3[1], f3[2], f3[3], v0, v1, v2, v3),
        )
        hy = -_pick4(
            up, _dot4(f0[4], f0[5], f0[6], f0[7], v0, v1, v2, v3),
            _dot4(f1[4], f1[5], f1[6], f1[7], v0, v1, v2, v3),
            _dot4(f2[4], f2[5], f2[6], f2[7], v0, v1, v2, v3), _dot4(f3[4], f3[5], f3[6], f3[7], v0, v1, v2, v3),
        )
        hz = -_pick4(
            up, _dot4(f0[8], f0[9], f0[10], f0[11], v0, v1, v2, v3),
            _dot4(f1[8], f1[9], f1[10], f1[11], v0, v1, v2, v3),
            _dot4(f2[8], f2[9], f2[10], f2[11], v0, v1, v2, v3),
            _dot4(f3[8], f3[9], f3[10], f3[11], v0, v1, v2, v3),
        )
        ax = _pick4(up, a0x, a1x, a2x, a3x)
        ay = _pick4(up, a0y, a1y, a2y, a3y)
        az = _pick4(up, a0z, a1z, a2z, a3z)
        along = hx * ax + hy * ay + hz * az
        hx -= along * ax
        hy -= along * ay
        hz -= along * az
        hn = math.sqrt(hx * hx + hy * hy + hz * hz)
        # Eq. 14 (corrected): magnitude of the angle to the face plane, arccos(1/S).
        face = _atan2_simd(math.sqrt(1.0 - hn * hn), hn) if hn < 1.0 else 0.0
        has_h = hn > 0.0
        ux = s * ax + c * hx / hn if has_h else s * ax
        uy = s * ay + c * hy / hn if has_h else s * ay
        uz = s * az + c * hz / hn if has_h else s * az
        good = finite & (has_h | (c < 1e-12))
        q = _store_far4(n, ux, uy, uz, good, ss, g00, g01, g02, g10, g11, g12, g20, g21, g22, df, out_az, out_el,
                        out_q)
        out_face[n] = face if finite else np.nan
        out_up[n] = up if finite else -1
        flag = (CLIPPED if clipped else 0) | (INCONSISTENT if abs(q - 1.0) > tol else 0)
        out_flags[n] = flag if good else (DEGENERATE if finite else INVALID)


def _simplex_rows(
    r, axes, radii, face_pinv, gram, up_mode, tol, out_dir, out_az, out_el, out_q, out_flags, out_up,
    out_face,
):
    """The paper's direct method (docs/method.md section 2), written in the array frame.

    axes : (4, 3) unit vectors from the centroid to each vertex.  radii : (4,)
    their distances.  face_pinv : (4, 3, 4) for each up vertex k, the
    pseudo-inverse of the opposite face's vertices about the face centre, placed
    in the columns of the face's sensors (column k is zero): ``-face_pinv[k] @ r``
    is the source direction projected on the face plane (Eq. 10-13).
    up_mode : -1 for the best-range vertex (the paper's Section 6; docs/method.md
    section 2.5), else the fixed up vertex.
    """
    nrows = r.shape[0]
    for n in prange(nrows):
        if not _row_is_finite(r, n, 4):
            _invalidate(n, INVALID, out_dir, out_az, out_el, out_q, out_flags)
            out_up[n] = -1
            out_face[n] = np.nan
            continue
        mean = 0.25 * (r[n, 0] + r[n, 1] + r[n, 2] + r[n, 3])  # Eq. 7 offset: P at infinity
        # Eq. 8: elevation of the source over the plane normal to vertex k's axis.
        up = up_mode
        best = math.inf
        ss = 0.0
        for k in range(4):
            v = r[n, k] - mean
            ss += v * v
            if up_mode < 0:
                e = abs(v / radii[k])
                if e < best:
                    best = e
                    up = k
        flag = 0
        s = -(r[n, up] - mean) / radii[up]
        if s > 1.0:
            s = 1.0
            flag |= CLIPPED
        elif s < -1.0:
            s = -1.0
            flag |= CLIPPED
        c = math.sqrt(1.0 - s * s)
        # Eq. 9-13: bearing in the face plane.
        hx = 0.0
        hy = 0.0
        hz = 0.0
        for k in range(4):
            v = r[n, k] - mean
            hx -= face_pinv[up, 0, k] * v
            hy -= face_pinv[up, 1, k] * v
            hz -= face_pinv[up, 2, k] * v
        ax = axes[up, 0]
        ay = axes[up, 1]
        az = axes[up, 2]
        along = hx * ax + hy * ay + hz * az
        hx -= along * ax
        hy -= along * ay
        hz -= along * az
        hn = math.sqrt(hx * hx + hy * hy + hz * hz)
        # Eq. 14 (corrected): magnitude of the angle to the face plane, arccos(1/S).
        out_face[n] = _atan2(math.sqrt(1.0 - hn * hn), hn) if hn < 1.0 else 0.0
        out_up[n] = up
        if hn > 0.0:
            ux = s * ax + c * hx / hn
            uy = s * ay + c * hy / hn
            uz = s * az + c * hz / hn
        elif c < 1e-12:
            ux = s * ax
            uy = s * ay
            uz = s * az
        else:
            _invalidate(n, DEGENERATE, out_dir, out_az, out_el, out_q, out_flags)
            continue
        _write_direction(ux, uy, uz, n, out_dir, out_az, out_el)
        q = ss / _quad(ux, uy, uz, gram)
        out_q[n] = q
        if abs(q - 1.0) > tol:
            flag |= INCONSISTENT
        out_flags[n] = flag


def _exact_model_step(rc, pos, sq, m, ux, uy, uz, kappa, fix_kappa, out):
    """One Gauss-Newton step of the exact TDOA model in (direction, inverse range).

    The model of d_k = |p - s_k| - |p - s_0| for p = u / kappa is written without
    cancellation,  d_k = (kappa (|s_k|^2 - |s_0|^2) - 2 u . (s_k - s_0))
    / (|u - kappa s_k| + |u - kappa s_0|),  which stays well conditioned down to
    kappa = 0 (a source at infinity). Writes into ``out[4:12]`` the residual
    sum of squares at (u, kappa), the variance factor of kappa
    (``[(J^T J)^-1]_kk``, inf with kappa fixed), the Gauss-Newton step (du_x, du_y,
    du_z, dkappa), the relative increase of the direction variance that
    estimating kappa costs at this point (0 where direction and range decouple)
    and the variance factor of the direction with kappa fixed (trace, rad^2 per
    sigma^2).
    """
    # tangent basis t1, t2 at u
    if abs(uz) < 0.9:
        t1x = -uy
        t1y = ux
        t1z = 0.0
    else:
        t1x = 0.0
        t1y = -uz
        t1z = uy
    tn = math.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
    t1x /= tn
    t1y /= tn
    t1z /= tn
    t2x = uy * t1z - uz * t1y
    t2y = uz * t1x - ux * t1z
    t2z = ux * t1y - uy * t1x
    a00 = 0.0
    a01 = 0.0
    a02 = 0.0
    a11 = 0.0
    a12 = 0.0
    a22 = 0.0
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    rss = 0.0
    sj0 = 0.0
    sj1 = 0.0
    sj2 = 0.0
    sf = 0.0
    v0x = ux - kappa * pos[0, 0]
    v0y = uy - kappa * pos[0, 1]
    v0z = uz - kappa * pos[0, 2]
    n0 = math.sqrt(v0x * v0x + v0y * v0y + v0z * v0z)
    for k in range(1, m):
        ex = pos[k, 0] - pos[0, 0]
        ey = pos[k, 1] - pos[0, 1]
        ez = pos[k, 2] - pos[0, 2]
        vx = ux - kappa * pos[k, 0]
        vy = uy - kappa * pos[k, 1]
        vz = uz - kappa * pos[k, 2]
        nk = math.sqrt(vx * vx + vy * vy + vz * vz)
        num = kappa * (sq[k] - sq[0]) - 2.0 * (ux * ex + uy * ey + uz * ez)
        den = nk + n0
        model = num / den
        f = model - (rc[k] - rc[0])
        rss += f * f
        gx = (-2.0 * ex - model * (vx / nk + v0x / n0)) / den
        gy = (-2.0 * ey - model * (vy / nk + v0y / n0)) / den
        gz = (-2.0 * ez - model * (vz / nk + v0z / n0)) / den
        dd = -(pos[k, 0] * vx + pos[k, 1] * vy + pos[k, 2] * vz) / nk - (
            pos[0, 0] * v0x + pos[0, 1] * v0y + pos[0, 2] * v0z
        ) / n0
        j0 = gx * t1x + gy * t1y + gz * t1z
        j1 = gx * t2x + gy * t2y + gz * t2z
        j2 = ((sq[k] - sq[0]) - model * dd) / den
        a00 += j0 * j0
        a01 += j0 * j1
        a02 += j0 * j2
        a11 += j1 * j1
        a12 += j1 * j2
        a22 += j2 * j2
        b0 += j0 * f
        b1 += j1 * f
        b2 += j2 * f
        sj0 += j0
        sj1 += j1
        sj2 += j2
        sf += f
    # whiten: d_k = r_k - r_0 share r_0's noise, cov(d) = sigma^2 (I + 1 1^T), whose
    # inverse is I - 1 1^T / m; so rss is chi-squared in units of sigma^2 and
    # var_k the variance of kappa per sigma^2
    a00 -= sj0 * sj0 / m
    a01 -= sj0 * sj1 / m
    a02 -= sj0 * sj2 / m
    a11 -= sj1 * sj1 / m
    a12 -= sj1 * sj2 / m
    a22 -= sj2 * sj2 / m
    b0 -= sj0 * sf / m
    b1 -= sj1 * sf / m
    b2 -= sj2 * sf / m
    rss -= sf * sf / m
    s2 = 0.0
    # 3x3 symmetric inverse by cofactors
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    if fix_kappa:
        s0 = -(a11 * b0 - a01 * b1) / c22
        s1 = -(a00 * b1 - a01 * b0) / c22
        var_k = np.inf
    else:
        s0 = -(c00 * b0 + c01 * b1 + c02 * b2) / det
        s1 = -(c01 * b0 + c11 * b1 + c12 * b2) / det
        s2 = -(c02 * b0 + c12 * b1 + c22 * b2) / det
        var_k = c22 / det
    out[4] = rss
    out[5] = var_k
    out[6] = s0 * t1x + s1 * t2x
    out[7] = s0 * t1y + s1 * t2y
    out[8] = s0 * t1z + s1 * t2z
    out[9] = s2
    # relative increase of the direction variance when kappa is estimated too:
    # trace of the direction block of the 3x3 inverse over that of the 2x2 one, minus 1
    out[10] = (c00 + c11) * c22 / (det * (a00 + a11)) - 1.0
    # variance factor of the direction with kappa fixed: trace of the 2x2 inverse
    out[11] = (a00 + a11) / c22


def _exact_rss(rc, pos, sq, m, ux, uy, uz, kappa):
    """Whitened residual sum of squares of the exact model at (u, kappa); see _exact_model_step."""
    v0x = ux - kappa * pos[0, 0]
    v0y = uy - kappa * pos[0, 1]
    v0z = uz - kappa * pos[0, 2]
    n0 = math.sqrt(v0x * v0x + v0y * v0y + v0z * v0z)
    rss = 0.0
    sf = 0.0
    for k in range(1, m):
        vx = ux - kappa * pos[k, 0]
        vy = uy - kappa * pos[k, 1]
        vz = uz - kappa * pos[k, 2]
        nk = math.sqrt(vx * vx + vy * vy + vz * vz)
        num = kappa * (sq[k] - sq[0]) - 2.0 * (
            ux * (pos[k, 0] - pos[0, 0]) + uy * (pos[k, 1] - pos[0, 1]) + uz * (pos[k, 2] - pos[0, 2])
        )
        f = num / (nk + n0) - (rc[k] - rc[0])
        rss += f * f
        sf += f
    return rss - sf * sf / m  # whitened, as in _exact_model_step


def _exact_refine(rc, pos, sq, m, ux, uy, uz, kappa, fix_kappa, iters, tol_u, tol_k, out):
    """Damped Gauss-Newton from a start, kappa kept >= 0.

    A step is taken only if it lowers the residual (halving it up to 8 times),
    so the iteration cannot run away where the range is poorly determined; an
    inverse range that would go negative stops at 0 (a source at infinity).
    The iteration also stops where the step itself is no larger than ``tol_u``
    (radians) and ``tol_k`` (1/m): at round-off, where the step only moves the
    point by ulps and its halvings, each a residual evaluation, rarely pass; and,
    with ``tol_k > 0``, at once where a start at kappa = 0 steps to negative kappa
    (0, 0: only the tests above stop it).
    Leaves (ux, uy, uz, kappa) in ``out[0:4]`` and, at that point, the residual
    sum of squares and the variance factor of kappa in ``out[4:6]``.
    """
    cx = ux
    cy = uy
    cz = uz
    ck = kappa
    fresh = False  # out[4:12] holds the model step at (cx, cy, cz, ck)
    for it in range(iters):
        _exact_model_step(rc, pos, sq, m, cx, cy, cz, ck, fix_kappa, out)
        fresh = True
        rss0 = out[4]
        if not (rss0 == rss0) or not (out[6] == out[6]) or not (out[9] == out[9]):
            break
        if (out[6] * out[6] + out[7] * out[7] + out[8] * out[8] <= tol_u * tol_u
                and abs(out[9]) <= tol_k):
            break
        if it == 0 and ck == 0.0 and out[9] < 0.0 and tol_k > 0.0:
            # started at infinity and pointed beyond it: every halving would hold kappa at 0
            # and move the direction by the coupled step, which seldom helps; the caller fits
            # the far field with kappa fixed instead
            break
        lam = 1.0
        moved = False
        for _h in range(8):
            tx = cx + lam * out[6]
            ty = cy + lam * out[7]
            tz = cz + lam * out[8]
            tn = math.sqrt(tx * tx + ty * ty + tz * tz)
            tx /= tn
            ty /= tn
            tz /= tn
            tk = ck + lam * out[9]
            if tk < 0.0:
                tk = 0.0
            if _exact_rss(rc, pos, sq, m, tx, ty, tz, tk) <= rss0:
                moved = tx != cx or ty != cy or tz != cz or tk != ck
                cx = tx
                cy = ty
                cz = tz
                ck = tk
                break
            lam *= 0.5
        if not moved:
            break
        fresh = False
    if not fresh:  # (where the iteration stopped, not moving, the last step was made here)
        _exact_model_step(rc, pos, sq, m, cx, cy, cz, ck, fix_kappa, out)
    out[0] = cx
    out[1] = cy
    out[2] = cz
    out[3] = ck


def _exact_rows(
    r, pos, ainv, sq, pinv, gram, sigma, kmax, kmin, tol, out_dir, out_az, out_el, out_q, out_flags,
    out_range, out_alt, out_alt_range,
):
    """Near-field solve (docs/method.md section 4): closed form for a start, then Gauss-Newton in
    (direction, inverse range); range only where it is observable.

    pos : (M, 3) positions about the centroid.  ainv : (3, M-1) pseudo-inverse of
    the rows 2 (s_k - s_0).  sq : (M,) |s_k|^2.  sigma : (N,) range-difference
    noise in metres (0: round-off only). The near solution is taken for the
    direction where it fits better than the far field (kappa = 0) by more than
    the noise explains: with sigma given by the test of _near_wins, without it
    by KAPPA_SIGNIFICANCE^2 sigma^2 of round-off; its range is reported where
    the inverse range also exceeds KAPPA_SIGNIFICANCE standard deviations.
    kmax : largest admissible inverse range (1 / the caller's minimum range).  kmin :
    smallest (1 / the caller's maximum range; 0: none). With kmin > 0 the far field is
    ruled out by the caller: the best admissible near solution is taken whatever its
    likelihood ratio, and the far-field fit only when there is none (FARFIELD_FALLBACK).
    out_alt, out_alt_range : the other solution where two fit within 25 sigma^2
    (flag AMBIGUOUS; the far field has range inf), else NaN.
    """
    nrows = r.shape[0]
    # the number of sensors: a constant in the build for four (the inlined model steps' loops over
    # the sensors unroll, about 12 % faster), else the rows' width
    m = _EXACT_SENSORS if _EXACT_SENSORS > 0 else r.shape[1]
    scale = 0.0
    for k in range(m):
        scale = max(scale, math.sqrt(sq[k]))
    # a step this small moves the modelled differences by a few ulps of the array's size
    tol_u = EXACT_STEP_ULPS * EPS
    tol_k = EXACT_STEP_ULPS * EPS / scale
    # scratch per chunk of rows, not per row
    nchunks = (nrows + EXACT_CHUNK_ROWS - 1) // EXACT_CHUNK_ROWS
    for chunk in prange(nchunks):
        rc = np.empty(m)
        work = np.empty(12)
        best = np.empty(12)
        alt = np.empty(12)
        far = np.empty(12)
        cand = np.empty((3, 12))
        for n in range(chunk * EXACT_CHUNK_ROWS, min(nrows, (chunk + 1) * EXACT_CHUNK_ROWS)):
            for i in range(3):
                out_alt[n, i] = np.nan
            out_alt_range[n] = np.nan
            if not _row_is_finite(r, n, m):
                _invalidate(n, INVALID, out_dir, out_az, out_el, out_q, out_flags)
                out_range[n] = np.nan
                continue
            mean = 0.0
            for k in range(m):
                mean += r[n, k]
            mean /= m
            amax = 0.0
            for k in range(m):
                rc[k] = r[n, k] - mean
                amax = max(amax, abs(r[n, k]))  # the input as given: its round-off survives centring
            # far-field start (least squares), used when the closed form has no root
            fx = 0.0
            fy = 0.0
            fz = 0.0
            for k in range(m):
                fx -= pinv[0, k] * rc[k]
                fy -= pinv[1, k] * rc[k]
                fz -= pinv[2, k] * rc[k]
            fn = math.sqrt(fx * fx + fy * fy + fz * fz)
            if not fn > 0.0:
                _invalidate(n, DEGENERATE, out_dir, out_az, out_el, out_q, out_flags)
                out_range[n] = np.nan
                continue
            fx /= fn
            fy /= fn
            fz /= fn
            # closed form: p = mv + r0 nv, r0 = |p - s_0| a root of a quadratic
            mx = 0.0
            my = 0.0
            mz = 0.0
            nx = 0.0
            ny = 0.0
            nz = 0.0
            for k in range(1, m):
                d = rc[k] - rc[0]
                b = sq[k] - sq[0] - d * d
                g = 2.0 * d
                mx += ainv[0, k - 1] * b
                my += ainv[1, k - 1] * b
                mz += ainv[2, k - 1] * b
                nx -= ainv[0, k - 1] * g
                ny -= ainv[1, k - 1] * g
                nz -= ainv[2, k - 1] * g
            wx = mx - pos[0, 0]
            wy = my - pos[0, 1]
            wz = mz - pos[0, 2]
            qa = nx * nx + ny * ny + nz * nz - 1.0
            qb = wx * nx + wy * ny + wz * nz
            qc = wx * wx + wy * wy + wz * wz
            disc = qb * qb - qa * qc
            x1 = np.nan
            x2 = np.nan
            if disc >= 0.0:
                sd = math.sqrt(disc)
                t = -(qb + math.copysign(sd, qb))
                if qa != 0.0:
                    x1 = t / qa
                if t != 0.0:
                    x2 = qc / t
            # noise floor of the range differences: the given sigma, or round-off
            sig = max(sigma[n], EPS * (amax + scale))
            # Refine from each start: the closed form's admissible roots and the far
            # field. Keep the converged candidates whose fit is as good as the best one
            # within the noise; several distinct ones mean the delays do not decide.
            nc = 0
            flag = 0
            have_far = False
            for start in range(3):
                if start < 2:
                    x = x1 if start == 0 else x2
                    if not _admissible(x, rc, m):
                        continue
                    px = mx + x * nx
                    py = my + x * ny
                    pz = mz + x * nz
                    pn = math.sqrt(px * px + py * py + pz * pz)
                    if not pn > 0.0:
                        continue
                    _exact_refine(rc, pos, sq, m, px / pn, py / pn, pz / pn, 1.0 / pn, False, 12, tol_u, tol_k, work)
                else:
                    # from the far field: finds the far solution when round-off in the
                    # quadratic's leading coefficient has lost it (very distant sources)
                    _exact_refine(rc, pos, sq, m, fx, fy, fz, 0.0, False, 12, tol_u, tol_k, work)
                    if work[3] <= 0.0 or not (work[3] == work[3]):
                        # beyond infinity is infinity: the far-field fit with kappa = 0
                        vk = work[5]
                        _exact_refine(rc, pos, sq, m, fx, fy, fz, 0.0, True, 6, tol_u, tol_k, work)
                        work[3] = 0.0
                        for i in range(12):
                            far[i] = work[i]
                        have_far = True
                        work[5] = vk
                if not (work[0] == work[0]) or not (work[3] == work[3]) or work[3] < 0.0:
                    continue
                if work[3] > kmax or work[3] < kmin:
                    continue  # nearer than the caller's minimum range, or beyond its maximum
                if work[4] > 1e4 * m * sig * sig:
                    continue  # did not converge to a solution of the equations
                dup = False
                for c in range(nc):
                    if (
                        abs(work[0] - cand[c, 0]) + abs(work[1] - cand[c, 1]) + abs(work[2] - cand[c, 2])
                        < 1e-7
                        and abs(work[3] - cand[c, 3])
                        <= 1e-6 * max(work[3], cand[c, 3]) + 10.0 * sig * math.sqrt(max(work[5], cand[c, 5]))
                    ):
                        dup = True
                        if work[4] < cand[c, 4]:
                            for i in range(12):
                                cand[c, i] = work[i]
                if not dup:
                    for i in range(12):
                        cand[nc, i] = work[i]
                    nc += 1
            # The far-field fit (kappa = 0), the hypothesis a near solution is tested against
            # (already made above when the far-field start ran into kappa = 0).
            if not have_far:
                _exact_refine(rc, pos, sq, m, fx, fy, fz, 0.0, True, 6, tol_u, tol_k, far)
            # Two sources can give the same three independent differences: a property
            # of four sensors, not of the solver. Of the near solutions (kappa > 0) that fit
            # as well as the best one within the noise (25 sigma^2, whitened), keep the one
            # nearer the far-field least-squares direction (the other mostly lies within a
            # few array sizes of the centroid, or is a twin near a direction where the range
            # is barely observable); the runner-up is the alternative.
            rmin = np.inf
            for c in range(nc):
                if cand[c, 3] > 0.0:
                    rmin = min(rmin, cand[c, 4])
            thr = rmin + 25.0 * sig * sig
            ib = -1
            ia = -1
            db = -2.0
            da = -2.0
            for c in range(nc):
                if not cand[c, 3] > 0.0 or cand[c, 4] > thr:
                    continue
                dot = cand[c, 0] * fx + cand[c, 1] * fy + cand[c, 2] * fz
                if dot > db:
                    ia = ib
                    da = db
                    ib = c
                    db = dot
                elif dot > da:
                    ia = c
                    da = dot
            near = False
            if ib >= 0 and kmin > 0.0:
                near = True  # the caller rules out the far field
            elif ib >= 0:
                # likelihood ratio of the near solution over the far field, in sigma^2
                lr = (far[4] - cand[ib, 4]) / (sig * sig)
                if sigma[n] > 0.0:
                    ddx = cand[ib, 0] - far[0]
                    ddy = cand[ib, 1] - far[1]
                    ddz = cand[ib, 2] - far[2]
                    near = _near_wins(lr, (ddx * ddx + ddy * ddy + ddz * ddz) / (sig * sig * far[11]))
                else:
                    near = lr > KAPPA_SIGNIFICANCE * KAPPA_SIGNIFICANCE
            if near:
                for i in range(12):
                    best[i] = cand[ib, i]
                if ia >= 0:
                    flag |= AMBIGUOUS
                    for i in range(12):
                        alt[i] = cand[ia, i]
                elif kmin == 0.0 and far[4] <= best[4] + 25.0 * sig * sig:
                    flag |= AMBIGUOUS  # the far field fits as well
                    for i in range(12):
                        alt[i] = far[i]
            else:
                # no near solution fits better than the far field by more than the noise
                # explains: estimating the range would only add its noise to the direction
                for i in range(12):
                    best[i] = far[i]
                flag |= FARFIELD_FALLBACK
                if ib >= 0 and cand[ib, 4] <= far[4] + 25.0 * sig * sig:
                    flag |= AMBIGUOUS
                    for i in range(12):
                        alt[i] = cand[ib, i]
            if flag & AMBIGUOUS:
                for i in range(3):
                    out_alt[n, i] = alt[i]
                out_alt_range[n] = 1.0 / alt[3] if alt[3] > 0.0 else np.inf
            sx = best[0]
            sy = best[1]
            sz = best[2]
            kappa = best[3]
            kstd = sig * math.sqrt(best[5]) if best[5] > 0.0 else np.inf
            if near and kappa > KAPPA_SIGNIFICANCE * kstd:
                # the inverse range differs from 0 by more than KAPPA_SIGNIFICANCE standard
                # deviations (of the given noise, or of round-off): report it
                out_range[n] = 1.0 / kappa
            else:
                flag |= NO_RANGE
                out_range[n] = np.nan
            if not (sx == sx):
                _invalidate(n, DEGENERATE, out_dir, out_az, out_el, out_q, out_flags)
                out_range[n] = np.nan
                continue
            _write_direction(sx, sy, sz, n, out_dir, out_az, out_el)
            q = _consistency(rc, m, sx, sy, sz, gram)
            out_q[n] = q
            if abs(q - 1.0) > tol and flag & FARFIELD_FALLBACK:
                flag |= INCONSISTENT
            out_flags[n] = flag


def _near_wins(lr, cost):
    """Whether a near solution replaces the far-field one (sigma given).

    lr : likelihood ratio of the near fit over the far field (kappa = 0), the drop
    of the whitened residual sum of squares in units of sigma^2.  cost : squared
    angle between the two directions over the far-field direction variance: what
    taking the near solution costs if the source is in fact far.

    For a far source the far-field residual is chi-squared with one degree of
    freedom, so a near solution fits better by lr or more with probability
    erfc(sqrt(lr / 2)) at most. The near solution is taken when that probability
    times its cost stays below FAR_FIELD_EXCESS (so that, summed over the outcomes,
    far sources lose about that fraction of mean squared direction error) and
    the fit is better by more than NEAR_LR_MIN. A near solution whose direction
    is close to the far field's is nearly free and is taken at a small likelihood
    ratio; one far from it (a twin, or a direction strongly coupled to the range)
    only when the data leave little doubt. From KAPPA_SIGNIFICANCE^2 on it always wins.
    """
    if not lr > NEAR_LR_MIN:
        return False
    if lr >= KAPPA_SIGNIFICANCE * KAPPA_SIGNIFICANCE:
        return True
    return math.erfc(math.sqrt(0.5 * lr)) * cost < FAR_FIELD_EXCESS


def _admissible(x, rc, m):
    if not (x == x) or x < 0.0 or math.isinf(x):
        return False
    # allow for round-off in the differences, relative to the range itself
    slack = 1e-9 * (1.0 + x)
    for k in range(1, m):
        if x + (rc[k] - rc[0]) < -slack:
            return False
    return True


def _face_rows(r, face_pinv, normal, out_up, out_down, out_flags):
    """Three-sensor (degraded) mode (docs/method.md section 5): both mirror solutions.

    r : (N, 3) range differences of one face.  face_pinv : (3, 3) pseudo-inverse
    of the face's positions about its centre.  normal : (3,) unit face normal.
    """
    nrows = r.shape[0]
    for n in prange(nrows):
        if not _row_is_finite(r, n, 3):
            for i in range(3):
                out_up[n, i] = np.nan
                out_down[n, i] = np.nan
            out_flags[n] = INVALID
            continue
        mean = (r[n, 0] + r[n, 1] + r[n, 2]) / 3.0
        vx = 0.0
        vy = 0.0
        vz = 0.0
        for k in range(3):
            q = r[n, k] - mean
            vx -= face_pinv[0, k] * q
            vy -= face_pinv[1, k] * q
            vz -= face_pinv[2, k] * q
        hn2 = vx * vx + vy * vy + vz * vz
        flag = AMBIGUOUS
        if hn2 > 1.0:
            hn = math.sqrt(hn2)
            vx /= hn
            vy /= hn
            vz /= hn
            h = 0.0
            flag |= CLIPPED
        else:
            h = math.sqrt(1.0 - hn2)
        if hn2 == 0.0 and h == 0.0:
            flag = DEGENERATE
        out_up[n, 0] = vx + h * normal[0]
        out_up[n, 1] = vy + h * normal[1]
        out_up[n, 2] = vz + h * normal[2]
        out_down[n, 0] = vx - h * normal[0]
        out_down[n, 1] = vy - h * normal[1]
        out_down[n, 2] = vz - h * normal[2]
        out_flags[n] = flag


def _profile_rows(r, pos, sq, kappas, start, iters, out_dir, out_rss):
    """The exact model fitted with the inverse range held at each of ``kappas`` (1/m), the
    direction alone free, damped Gauss-Newton from the row's ``start`` direction: per row and
    inverse range, the direction ``out_dir[n, j]`` and the whitened residual sum of squares
    ``out_rss[n, j]`` (m^2; NaN where the fit fails). Rows are range differences (m)."""
    m = r.shape[1]
    work = np.empty(12)
    for n in prange(r.shape[0]):
        rc = r[n]
        for j in range(kappas.shape[0]):
            if not (start[n, 0] == start[n, 0]):
                out_dir[n, j, 0] = np.nan
                out_dir[n, j, 1] = np.nan
                out_dir[n, j, 2] = np.nan
                out_rss[n, j] = np.nan
                continue
            _exact_refine(rc, pos, sq, m, start[n, 0], start[n, 1], start[n, 2], kappas[j], True, iters, 0.0, 0.0,
                          work)
            out_dir[n, j, 0] = work[0]
            out_dir[n, j, 1] = work[1]
            out_dir[n, j, 2] = work[2]
            out_rss[n, j] = work[4]


def _farfield_std_rows(r, pinv, az, el, sig, out_az, out_el):
    """First-order azimuth and elevation standard deviations of far-field rows (radians).

    u = v / |v| with v = -pinv r, so du/dr = -(I - u u^T) pinv / |v|; projected on the
    azimuth and elevation unit vectors (orthogonal to u) the projector drops out:
    az_std = sig |e_az^T pinv| / (|v| cos el), el_std = sig |e_el^T pinv| / |v|. Per row,
    each sum in a fixed order (a row's values do not depend on the batch). NaN rows
    give NaN.
    """
    n, m = r.shape
    for i in prange(n):
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        for k in range(m):
            v0 -= r[i, k] * pinv[0, k]
            v1 -= r[i, k] * pinv[1, k]
            v2 -= r[i, k] * pinv[2, k]
        inv = 1.0 / math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        sa = math.sin(az[i])
        ca = math.cos(az[i])
        se = math.sin(el[i])
        ce = math.cos(el[i])
        qa = 0.0
        qe = 0.0
        for k in range(m):
            ga = -sa * pinv[0, k] + ca * pinv[1, k]
            ge = -se * ca * pinv[0, k] - se * sa * pinv[1, k] + ce * pinv[2, k]
            qa += ga * ga
            qe += ge * ge
        out_az[i] = sig[i] * math.sqrt(qa) * inv / ce
        out_el[i] = sig[i] * math.sqrt(qe) * inv


def _farfield4_chunks(r, pinv, gram, tol, out_dir, out_az, out_el, out_q, out_flags):
    """Parallel build of _farfield4_rows: the serial kernel on chunks of rows, one task each.

    A loop over rows compiles to SIMD code in a function of its own, not as the body of a
    parallel loop (numba's parallel loops hide the arrays' bounds from the vectoriser).
    """
    nrows = r.shape[0]
    for c in prange((nrows + SIMD_CHUNK_ROWS - 1) // SIMD_CHUNK_ROWS):
        lo = c * SIMD_CHUNK_ROWS
        hi = min(nrows, lo + SIMD_CHUNK_ROWS)
        _farfield4_serial(
            r[lo:hi], pinv, gram, tol, out_dir[lo:hi], out_az[lo:hi], out_el[lo:hi], out_q[lo:hi], out_flags[lo:hi]
        )


def _simplex4_chunks(
    r, axes, radii, face_pinv, gram, up_mode, tol, out_dir, out_az, out_el, out_q, out_flags, out_up,
    out_face,
):
    """Parallel build of _simplex4_rows, as _farfield4_chunks."""
    nrows = r.shape[0]
    for c in prange((nrows + SIMD_CHUNK_ROWS - 1) // SIMD_CHUNK_ROWS):
        lo = c * SIMD_CHUNK_ROWS
        hi = min(nrows, lo + SIMD_CHUNK_ROWS)
        _simplex4_serial(
            r[lo:hi], axes, radii, face_pinv, gram, up_mode, tol, out_dir[lo:hi], out_az[lo:hi], out_el[lo:hi],
            out_q[lo:hi], out_flags[lo:hi], out_up[lo:hi], out_face[lo:hi],
        )


def _compile(fn, parallel, fastmath=FASTMATH, constants=None):
    """numba build of a row kernel; ``constants``: module globals the build sees with other values
    (numba compiles globals in as constants), e.g. ``{"_EXACT_SENSORS": 4}``."""
    if parallel or constants:
        # numba's on-disk cache is keyed by the function's qualified name, not by the
        # parallel flag or the globals: without a name of its own the parallel build would load
        # the serial one from the cache and run on one thread
        suffix = "".join(f"_{k.strip('_').lower()}{v}" for k, v in (constants or {}).items())
        # (a copy of the globals only for other constants: it holds the names bound so far)
        fn = types.FunctionType(fn.__code__, {**fn.__globals__, **constants} if constants else fn.__globals__,
                                fn.__name__ + suffix + ("_parallel" if parallel else ""),
                                fn.__defaults__, fn.__closure__)
        fn.__qualname__ = fn.__name__
    # numpy's error model: a division by zero gives inf or NaN, which the kernels check
    # for, instead of a test and branch before every division (which also kept loops
    # from compiling to SIMD code)
    return njit(fastmath=fastmath, cache=CACHE, parallel=parallel, nogil=True, error_model="numpy")(fn)


_inline = njit(fastmath=FASTMATH, cache=CACHE, inline="always", error_model="numpy")
_atan_unreduce = _inline(_atan_unreduce)
_atan2 = _inline(_atan2)
_atan2_simd = _inline(_atan2_simd)
_azimuth_simd = _inline(_azimuth_simd)
_store_far4 = _inline(_store_far4)
_azimuth = _inline(_azimuth)
_finite4 = _inline(_finite4)
_dot4 = _inline(_dot4)
_pick4 = _inline(_pick4)
_face_coefs = _inline(_face_coefs)
_row_is_finite = _inline(_row_is_finite)
_write_direction = _inline(_write_direction)
_invalidate = _inline(_invalidate)
_quad = _inline(_quad)
_consistency = _inline(_consistency)
_admissible = _inline(_admissible)
_near_wins = _inline(_near_wins)
_exact_model_step = _inline(_exact_model_step)
_exact_rss = _inline(_exact_rss)
_exact_refine = _inline(_exact_refine)

#: (serial, parallel) builds of each row kernel
farfield = (_compile(_farfield_rows, False), _compile(_farfield_rows, True))
_farfield4_serial = _compile(_farfield4_rows, False)
farfield4 = (_farfield4_serial, _compile(_farfield4_chunks, True))
simplex = (_compile(_simplex_rows, False), _compile(_simplex_rows, True))
_simplex4_serial = _compile(_simplex4_rows, False)
simplex4 = (_simplex4_serial, _compile(_simplex4_chunks, True))
exact = (_compile(_exact_rows, False), _compile(_exact_rows, True))
#: the exact solver built for four sensors (the same source, the loops over sensors unrolled)
exact4 = (_compile(_exact_rows, False, constants={"_EXACT_SENSORS": 4}),
          _compile(_exact_rows, True, constants={"_EXACT_SENSORS": 4}))
face = (_compile(_face_rows, False), _compile(_face_rows, True))
profile = (_compile(_profile_rows, False), _compile(_profile_rows, True))
#: no fast-math here: with it the serial build's row loop vectorises, and a row's std would depend
#: on whether it fell in a vector lane or the scalar remainder (its batch's size)
farfield_std = (_compile(_farfield_std_rows, False, fastmath=False),
                _compile(_farfield_std_rows, True, fastmath=False))
