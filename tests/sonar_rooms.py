"""Seeded shoebox rooms for the sonar (pyroomacoustics): captures of a centroid transmitter and the truth.

Shared by tests/test_sonar_rooms.py and benchmarks/sonar_speed.py (the fraction of surfaces found).

A room is a pyroomacoustics ``ShoeBox`` (axis-aligned, corner at the origin) with one absorption
coefficient on every wall, image sources up to ``order``; a regular tetrahedron of edge ``edge_m`` at a
random position (at least ``margin_m`` from every wall) and a random orientation; the transmitter at
the array centroid (pyroomacoustics' source) and the four receivers around it (its microphones). The
truth of each first-order echo is the foot of the perpendicular from the centroid to the wall: a
specular echo from wall w comes back as from the transmitter's mirror image through w, i.e. from the
direction of the foot, at round-trip range 2 d_w.

Timing: pyroomacoustics delays every path by half its fractional-delay filter
(``frac_delay_length // 2`` samples, 40 at its default length 81); that is the transmit instant
``t0_s`` of each ping in the capture.

Noise: white Gaussian, its level set by ``snr_db`` relative to the median first-order echo as it
arrives (image-source amplitude ``sqrt(1 - absorption) / (4 pi 2 d)`` times the pulse's RMS), before
pulse compression.

Poses: a unit quaternion (w, x, y, z) rotating the array frame into the world frame
(docs/conventions.md section 6); world = room coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tetraloc import solver
from tetraloc.pipelines import sonar as S

FS = 48_000.0
C_AIR = 343.0


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed unit quaternion (w, x, y, z)."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotation(q) -> np.ndarray:
    """The 3x3 rotation matrix of the unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass
class Room:
    """One simulated room capture and its truth (world = room coordinates, metres)."""

    seed: int
    dims_m: np.ndarray              # (3,)
    absorption: float
    order: int
    snr_db: float
    edge_m: float
    geometry: solver.ArrayGeometry  # the array frame (centroid at the origin)
    fs_hz: float
    speed_m_s: float
    pulse: np.ndarray
    capture: np.ndarray             # (n, 4)
    t0_s: float                     # transmit instant of ping 0
    period_s: float | None
    positions_m: np.ndarray         # (P, 3) centroid of each ping, world
    quaternions: np.ndarray         # (P, 4) array frame -> world, each ping

    @property
    def normals(self) -> np.ndarray:
        """(6, 3) inward unit normals of the walls x=0, x=Lx, y=0, y=Ly, z=0, z=Lz (world)."""
        n = np.zeros((6, 3))
        for a in range(3):
            n[2 * a, a] = 1.0
            n[2 * a + 1, a] = -1.0
        return n

    @property
    def offsets(self) -> np.ndarray:
        """(6,) plane offsets d with n . x = d for the inward normals (world)."""
        d = np.zeros(6)
        for a in range(3):
            d[2 * a] = 0.0
            d[2 * a + 1] = -self.dims_m[a]
        return d

    def feet_world(self, ping: int = 0) -> np.ndarray:
        """(6, 3) feet of the perpendiculars from ping's centroid to the six walls, world frame."""
        p = self.positions_m[ping]
        f = np.repeat(p[None], 6, axis=0)
        for a in range(3):
            f[2 * a, a] = 0.0
            f[2 * a + 1, a] = self.dims_m[a]
        return f

    def feet_array(self, ping: int = 0) -> np.ndarray:
        """(6, 3) the same feet in the array frame of that ping."""
        R = rotation(self.quaternions[ping])
        return (self.feet_world(ping) - self.positions_m[ping]) @ R  # R^T (f - p), row-wise

    def poses_table(self) -> np.ndarray:
        """(P, 8) rows time_s, x_m, y_m, z_m, qw, qx, qy, qz: the --poses file's content."""
        per = self.period_s or 0.0
        t = self.t0_s + per * np.arange(self.positions_m.shape[0])
        return np.column_stack([t, self.positions_m, self.quaternions])


def _simulate_ping(dims, absorption, order, fs, pulse, centre, mics_world):
    import pyroomacoustics as pra

    room = pra.ShoeBox(list(dims), fs=int(fs), materials=pra.Material(float(absorption)), max_order=int(order),
                       air_absorption=False)
    room.add_source(np.asarray(centre, dtype=np.float64), signal=pulse)
    room.add_microphone_array(pra.MicrophoneArray(np.asarray(mics_world, dtype=np.float64).T, int(fs)))
    room.simulate()
    return room.mic_array.signals.T.copy(), (pra.constants.get("frac_delay_length") // 2) / fs


def make_room(
    seed: int,
    *,
    order: int = 2,
    fs_hz: float = FS,
    speed_m_s: float = C_AIR,
    pulse: np.ndarray | None = None,
    dims_m=None,
    absorption: float | None = None,
    snr_db: float | None = None,
    edge_m: float | None = None,
    margin_m: float = 0.9,
    path_m=None,
    quaternions=None,
    period_s: float = 0.1,
    listen_s: float | None = None,
) -> Room:
    """A seeded random room capture; see the module docstring.

    Unset figures are drawn from the seed: dims 3.5-9 x 3-7 x 2.5-4 m, absorption 0.1-0.5,
    SNR 20-40 dB, edge 0.2-0.5 m, a uniformly random position (>= ``margin_m`` from every wall)
    and orientation. ``path_m`` (P, 3) (and ``quaternions`` (P, 4), else one random orientation
    turned a little at each ping) makes P pings ``period_s`` apart, one pose each (the array is
    still during a ping).
    """
    rng = np.random.default_rng(seed)
    dims = np.asarray(dims_m if dims_m is not None else
                      [rng.uniform(3.5, 9.0), rng.uniform(3.0, 7.0), rng.uniform(2.5, 4.0)], dtype=np.float64)
    alpha = float(absorption if absorption is not None else rng.uniform(0.1, 0.5))
    snr = float(snr_db if snr_db is not None else rng.uniform(20.0, 40.0))
    edge = float(edge_m if edge_m is not None else rng.uniform(0.2, 0.5))
    p = pulse if pulse is not None else S.make_pulse("chirp", fs_hz, 0.001, 2_000.0, 12_000.0)
    g = solver.regular_tetrahedron(edge)
    if path_m is None:
        pos = np.array([[rng.uniform(margin_m, L - margin_m) for L in dims]])
    else:
        pos = np.atleast_2d(np.asarray(path_m, dtype=np.float64))
    n_p = pos.shape[0]
    if quaternions is None:
        q0 = random_quaternion(rng)
        if n_p == 1:
            quats = q0[None]
        else:  # a slow turn about a random axis, 5 degrees a ping
            ax = rng.standard_normal(3)
            ax /= np.linalg.norm(ax)
            quats = []
            for m in range(n_p):
                h = math.radians(5.0 * m) / 2
                dq = np.array([math.cos(h), *(math.sin(h) * ax)])
                quats.append(_qmul(dq, q0))
            quats = np.array(quats)
    else:
        quats = np.atleast_2d(np.asarray(quaternions, dtype=np.float64))
    diag = float(np.linalg.norm(dims))
    listen = listen_s if listen_s is not None else min(period_s, 2.0 * diag / speed_m_s + 0.01)
    n_ping = int(round(period_s * fs_hz)) if n_p > 1 else int(round(listen * fs_hz))
    # one listening window a ping, and no room for a further ping without a pose
    x = np.zeros((n_ping * n_p if n_p > 1 else n_ping + 200, 4))
    t0 = 0.0
    for m in range(n_p):
        R = rotation(quats[m])
        mics = pos[m] + g.positions_m @ R.T
        sig, t0 = _simulate_ping(dims, alpha, order, fs_hz, p, pos[m], mics)
        a = m * n_ping
        k = min(sig.shape[0], x.shape[0] - a)
        x[a:a + k] += sig[:k]
    # noise relative to the median first-order echo (before compression)
    d = np.concatenate([pos[0], dims - pos[0]])
    amp = math.sqrt(1.0 - alpha) / (4 * math.pi * 2.0 * float(np.median(d)))
    sigma = amp * float(np.sqrt(np.mean(p * p))) / 10.0 ** (snr / 20.0)
    x = x + sigma * rng.standard_normal(x.shape)
    return Room(seed=seed, dims_m=dims, absorption=alpha, order=order, snr_db=snr, edge_m=edge, geometry=g,
                fs_hz=fs_hz, speed_m_s=speed_m_s, pulse=p, capture=x, t0_s=t0,
                period_s=period_s if n_p > 1 else None, positions_m=pos, quaternions=quats)


def _qmul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def wall_hits(xyz_m: np.ndarray, feet_m: np.ndarray, *, abs_tol_m: float = 0.15, rel_tol: float = 0.04):
    """For each foot: (found, distance to the nearest point) with the issue's tolerance max(abs, rel * range)."""
    feet = np.asarray(feet_m)
    out = []
    for f in feet:
        if len(xyz_m) == 0:
            out.append((False, math.inf))
            continue
        dist = float(np.min(np.linalg.norm(np.asarray(xyz_m) - f, axis=1)))
        out.append((dist <= max(abs_tol_m, rel_tol * float(np.linalg.norm(f))), dist))
    return out


def score_room(room: Room, result, ping: int = 0) -> tuple[int, int, list]:
    """Walls found for one ping of a one-ping room: (found, 6, per-wall (found, distance))."""
    pts = result.points
    sel = (pts.ping == ping)
    if hasattr(pts, "kind"):
        sel &= pts.kind != "multipath"
    hits = wall_hits(pts.xyz_m[sel], room.feet_array(ping))
    return sum(h[0] for h in hits), 6, hits
