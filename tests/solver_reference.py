"""Slow, plain-numpy reference implementations of the solvers (docs/method.md).

Written from docs/method.md and the paper (Acres & Barca, sections 4-6), not from the
numba kernels, so that the tests are an independent check of the kernels' math.
Every function handles one row at a time with ordinary numpy; clarity beats speed.

Conventions (docs/conventions.md sections 3 and 4.3): u = (cos el cos az, cos el sin az, sin el) points
from the array centroid towards the source; for a far source the range
differences are r_k = -(u . s_k) + const.
"""

from __future__ import annotations

import math

import numpy as np

EPS = float(np.finfo(np.float64).eps)

#: Azimuths of the face vertices a, b, c seen from the face centre in the
#: vertex-up frame of Table 1: a = (0, +), b = (+, -), c = (-, -).
FACE_PHI = np.radians([90.0, -30.0, 210.0])


# -- geometry ----------------------------------------------------------------------
def table1_vertices(circumradius_m: float) -> np.ndarray:
    """The paper's Table 1 (docs/conventions.md section 2.2) vertices a, b, c, d, shape (4, 3)."""
    R = circumradius_m
    return np.array(
        [
            [0.0, 2.0 * math.sqrt(2.0 * R * R) / 3.0, -R / 3.0],
            [math.sqrt(6.0) * R / 3.0, -math.sqrt(2.0 * R * R) / 3.0, -R / 3.0],
            [-math.sqrt(6.0) * R / 3.0, -math.sqrt(2.0 * R * R) / 3.0, -R / 3.0],
            [0.0, 0.0, R],
        ]
    )


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def direction(az: float, el: float) -> np.ndarray:
    """u = (cos el cos az, cos el sin az, sin el)."""
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def angles(u: np.ndarray) -> tuple[float, float]:
    """(azimuth in [0, 2 pi), elevation) of a unit vector, radians."""
    az = math.atan2(u[1], u[0]) % (2.0 * math.pi)
    el = math.asin(max(-1.0, min(1.0, u[2] / np.linalg.norm(u))))
    return az, el


def angle_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between unit vectors (rows), radians, accurate for tiny angles."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    cross = np.linalg.norm(np.cross(u, v), axis=-1)
    dot = np.sum(u * v, axis=-1)
    return np.arctan2(cross, dot)


def plane_wave(u: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Far-field range differences r_k = -(u . s_k), s_k about the centroid."""
    s = positions - positions.mean(axis=0)
    return -(np.asarray(u) @ s.T)


def spherical(p: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Exact range differences |p - s_k| - |p - centroid| for a source at p (array frame)."""
    p = np.asarray(p, dtype=np.float64)
    c = positions.mean(axis=0)
    return np.linalg.norm(p[..., None, :] - positions, axis=-1) - np.linalg.norm(
        p - c, axis=-1
    )[..., None]


def vertex_up_frame(positions: np.ndarray, up: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Rotation into the frame where vertex ``up`` is d = (0, 0, R) (docs/method.md section 2.5).

    Built directly: z' along the up vertex, y' along the part of the lowest-index
    other vertex perpendicular to z' (that vertex plays a, which Table 1 puts at
    x = 0, y > 0), x' = y' x z'. Of the remaining two, the one at x' > 0 is b.

    Returns (Q, roles): ``Q @ s`` maps array-frame vectors into the vertex-up frame;
    ``roles`` are the sensors playing a, b, c, d.
    """
    s = positions - positions.mean(axis=0)
    others = [k for k in range(4) if k != up]
    ez = unit(s[up])
    ya = s[others[0]] - (s[others[0]] @ ez) * ez
    ey = unit(ya)
    ex = np.cross(ey, ez)
    Q = np.array([ex, ey, ez])
    rest = others[1:]
    if (Q @ s[rest[0]])[0] > 0.0:
        b, c = rest
    else:
        c, b = rest
    return Q, (others[0], b, c, up)


# -- method.md section 3: far-field least squares ----------------------------------
def farfield_ls(r: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """u_hat = -pinv(S_c) r' normalised, via numpy's least squares, for any geometry."""
    s = positions - positions.mean(axis=0)
    rp = np.asarray(r, dtype=np.float64) - np.mean(r)
    u, *_ = np.linalg.lstsq(s, -rp, rcond=None)
    return u / np.linalg.norm(u)


def farfield_tetra(r: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Regular tetrahedron closed form: u_hat = -(3 / (4 R^2)) sum_k r'_k s_k, normalised."""
    s = positions - positions.mean(axis=0)
    R2 = np.mean(np.sum(s * s, axis=1))
    rp = np.asarray(r, dtype=np.float64) - np.mean(r)
    u = -(3.0 / (4.0 * R2)) * sum(rp[k] * s[k] for k in range(4))
    return u / np.linalg.norm(u)


# -- method.md section 2: the paper's simplex method, literally --------------------
def face_bearing(f: np.ndarray, face_radius: float) -> tuple[float, float, np.ndarray]:
    """Paper 4.1.3 on the three readings of the face a, b, c (vertex-up frame).

    Steps: subtract the minimum, subtract the mean (Eq. 10), project onto the
    plane normal to (1,1,1)/sqrt(3) (Eq. 12), scale to sum of squares
    1.5 R_f^2 (Eq. 11, 13); each vertex then reads az = phi_k +- arccos(-q_k/R_f)
    (erratum 4.1.3 step 4); the three readings fix the sign.

    Returns (azimuth in the face plane, angle to the face plane from the
    corrected Eq. 14, the scaled values q).
    """
    f = np.asarray(f, dtype=np.float64).copy()
    f = f - f.min()  # step 1
    f = f - f.mean()  # step 2, Eq. 10
    N = np.ones(3) / math.sqrt(3.0)
    Qv = f - (f @ N) * N  # Eq. 12
    qn = float(np.linalg.norm(Qv))
    if qn == 0.0:
        return math.nan, math.pi / 2.0, np.full(3, math.nan)
    S = math.sqrt(1.5 * face_radius**2) / qn  # Eq. 13-14
    q = S * Qv
    theta = math.acos(1.0 / S) if S >= 1.0 else 0.0  # Eq. 14 corrected
    alpha = np.arccos(np.clip(-q / face_radius, -1.0, 1.0))  # step 4, corrected
    # Resolve the sign: take the best-conditioned vertex (|q_k| smallest, so
    # arccos is far from +-1) and keep the candidate the other two readings confirm.
    k = int(np.argmin(np.abs(q)))
    best = None
    for cand in (FACE_PHI[k] + alpha[k], FACE_PHI[k] - alpha[k]):
        mismatch = float(np.sum((np.cos(cand - FACE_PHI) + q / face_radius) ** 2))
        if best is None or mismatch < best[0]:
            best = (mismatch, cand)
    az = best[1] % (2.0 * math.pi)
    return az, theta, q


def vertex_elevations(r: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Eq. 7-8: e_k = arcsin(-r'_k / R), elevation over the plane normal to vertex k."""
    s = positions - positions.mean(axis=0)
    radii = np.linalg.norm(s, axis=1)
    rp = np.asarray(r, dtype=np.float64) - np.mean(r)  # Eq. 7: P at infinity
    return np.arcsin(np.clip(-rp / radii, -1.0, 1.0))


def simplex(r: np.ndarray, positions: np.ndarray, up: int | None = None) -> dict:
    """The paper's method in the vertex-up frame, rotated back to the array frame.

    ``up=None``: best range (Section 6), the vertex with the smallest |e_k|.
    Returns a dict with direction, azimuth, elevation (array frame), up vertex,
    face_angle (Eq. 14) and the vertex elevations e_k.
    """
    r = np.asarray(r, dtype=np.float64)
    e = vertex_elevations(r, positions)
    if up is None:
        up = int(np.argmin(np.abs(e)))
    Q, roles = vertex_up_frame(positions, up)
    s = positions - positions.mean(axis=0)
    R = float(np.linalg.norm(s[up]))
    Rf = 2.0 * math.sqrt(2.0) * R / 3.0
    rp = r - r.mean()
    el_up = math.asin(max(-1.0, min(1.0, -rp[up] / R)))  # Eq. 8 at the up vertex
    az_up, theta, _ = face_bearing(r[list(roles[:3])], Rf)
    u_up = direction(az_up, el_up)
    u = Q.T @ u_up  # rotate back to the array frame
    az, el = angles(u)
    return {
        "direction": u,
        "azimuth": az,
        "elevation": el,
        "up_vertex": up,
        "face_angle": theta,
        "vertex_elevations": e,
        "frame_azimuth": az_up,
        "frame_elevation": el_up,
    }


# -- method.md section 5: degraded mode ---------------------------------------------
def degraded_pair(f: np.ndarray, positions: np.ndarray, face: tuple[int, int, int]):
    """Both mirror directions from the three readings of a tetrahedron face.

    Face bearing and |angle to the face plane| from :func:`face_bearing`, in the
    frame where the vertex left out is up; returns (above, below) in the array
    frame, ``above`` on the side of the vertex left out.
    """
    up = ({0, 1, 2, 3} - set(face)).pop()
    Q, roles = vertex_up_frame(positions, up)
    s = positions - positions.mean(axis=0)
    Rf = 2.0 * math.sqrt(2.0) * float(np.linalg.norm(s[up])) / 3.0
    by_sensor = dict(zip(face, np.asarray(f, dtype=np.float64), strict=True))
    az, theta, _ = face_bearing(np.array([by_sensor[k] for k in roles[:3]]), Rf)
    return Q.T @ direction(az, theta), Q.T @ direction(az, -theta)


# -- method.md section 4.1: exact near-field closed form ----------------------------
def exact_sources(r: np.ndarray, positions: np.ndarray) -> list[np.ndarray]:
    """All admissible source positions (about the centroid) fitting four range differences.

    d_k = r_k - r_0; 2 (s_k - s_0) . p = |s_k|^2 - |s_0|^2 - d_k^2 - 2 r_0 d_k
    gives p = m + r_0 n; r_0^2 = |p - s_0|^2 is a quadratic in r_0 (docs/method.md section 4.1).
    A root is admissible when r_0 >= 0 and every r_0 + d_k >= 0 (distances).
    """
    s = positions - positions.mean(axis=0)
    r = np.asarray(r, dtype=np.float64)
    d = r[1:] - r[0]
    A = 2.0 * (s[1:] - s[0])
    b = np.sum(s[1:] ** 2, axis=1) - np.sum(s[0] ** 2) - d**2
    m = np.linalg.solve(A, b)
    n = np.linalg.solve(A, -2.0 * d)
    w = m - s[0]
    qa = n @ n - 1.0
    qb = 2.0 * (w @ n)
    qc = w @ w
    roots: list[float] = []
    if qa == 0.0:
        if qb != 0.0:
            roots = [-qc / qb]
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc >= 0.0:
            # stable form: no cancellation between -qb and sqrt(disc)
            t = -0.5 * (qb + math.copysign(math.sqrt(disc), qb))
            roots = [t / qa] + ([qc / t] if t != 0.0 else [])
    out = []
    scale = float(np.max(np.linalg.norm(s, axis=1)))
    for r0 in roots:
        slack = 1e-12 * (scale + abs(r0))
        if r0 < -slack or np.any(r0 + d < -slack):
            continue
        p = _polish(m + r0 * n, s, d)
        # the equations were squared: keep only true solutions
        if not np.allclose(np.linalg.norm(p - s, axis=1) - np.linalg.norm(p - s[0]), np.r_[0, d],
                           rtol=0, atol=1e-9 * (scale + abs(r0))):
            continue
        if not any(np.allclose(p, o, rtol=1e-12, atol=0) for o in out):
            out.append(p)
    return out


def _polish(p: np.ndarray, s: np.ndarray, d: np.ndarray, iters: int = 5) -> np.ndarray:
    """Newton steps on |p - s_k| - |p - s_0| = d_k (k = 1..3) from the closed-form root.

    The closed form loses digits where its quadratic is badly conditioned; a few
    Newton steps on the defining equations bring the root to the accuracy the
    equations themselves allow (their Jacobian's conditioning times round-off).
    """
    for _ in range(iters):
        v = p - s
        dist = np.linalg.norm(v, axis=1)
        # |p - s_k| - |p - s_0| as a difference of squares over a sum: no
        # cancellation for distant roots
        num = np.sum(s[1:] ** 2, axis=1) - s[0] @ s[0] - 2.0 * (s[1:] - s[0]) @ p
        f = num / (dist[1:] + dist[0]) - d
        J = v[1:] / dist[1:, None] - v[0] / dist[0]
        try:
            step = np.linalg.solve(J, f)
        except np.linalg.LinAlgError:
            break
        p = p - step
    return p


def exact_jacobian_norm(p: np.ndarray, positions: np.ndarray) -> float:
    """||J^-1||_2 of the map p -> (d_1, d_2, d_3): metres of position per metre of range difference.

    Round-off of about EPS * R in each range difference moves the solution by up
    to about this times EPS * R; used to scale the exact solver's tolerances.
    """
    s = positions - positions.mean(axis=0)
    v = np.asarray(p, dtype=np.float64) - s
    n = v / np.linalg.norm(v, axis=1)[:, None]
    return float(np.linalg.norm(np.linalg.inv(n[1:] - n[0]), 2))


# -- Cramer-Rao bounds -------------------------------------------------------------
def near_field_crlb(p: np.ndarray, positions: np.ndarray, sigma_m: float) -> float:
    """Cramer-Rao bound on the angular RMS error of a source at p (array frame), radians.

    Unknowns: the source position (two tangent angles and the range) and a common
    offset of the range differences; independent Gaussian noise of ``sigma_m`` on
    each range difference. The Fisher matrix is H^T H / sigma^2 with H the
    Jacobian of the exact range differences (central differences) in a tangent
    basis at the direction, so the bound holds at the poles too.
    """
    p = np.asarray(p, dtype=np.float64)
    c = positions.mean(axis=0)
    rho = float(np.linalg.norm(p - c))
    u = (p - c) / rho
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = unit(np.cross(u, a))
    t2 = np.cross(u, t1)

    def model(x):
        return spherical(c + (rho + x[2]) * unit(u + x[0] * t1 + x[1] * t2), positions)

    h = np.array([1e-6, 1e-6, 1e-6 * rho])
    cols = [(model(h[i] * np.eye(3)[i]) - model(-h[i] * np.eye(3)[i])) / (2 * h[i]) for i in range(3)]
    H = np.column_stack(cols + [np.ones(len(positions))])
    C = sigma_m**2 * np.linalg.inv(H.T @ H)
    return float(math.sqrt(C[0, 0] + C[1, 1]))
