"""Directions in a reverberant room simulated with pyroomacoustics (RT60 0.4 s).

Source: broadband noise bursts (300 Hz - 12 kHz, 20 ms, every 0.3 s), 2 m from a
0.2 m tetrahedron at a random position and rotation in a 6 x 5 x 3 m room; sensor
noise 30 dB below the direct sound. Ping mode gates each burst on its first arrival
(paper Section 7.1): each channel's GCC window runs from just before its own direct
arrival to 1 ms after it, so reflections, which arrive >= ~1 ms later in these
scenes, fall outside it; ``exact`` removes the near-field curvature error of a 2 m
source (a far-field solve would be biased by ~0.7 deg on this array). The first
burst starts 0.05 s into the capture (the detector has little noise to learn from)
and the last one's reverberation runs into the end of the capture: both must work.

``room_scene`` is shared with benchmarks/room_compare.py.
"""

import math

import numpy as np
import pytest

from tetraloc import solver
from tetraloc.pipelines.locate import BlockCore, LocateOptions

import pyroomacoustics as pra  # a test dependency (pip install '.[test]'): the room target

#: Issue targets for the room.
ROOM_MEDIAN_DEG = 0.3
ROOM_WORST_DEG = 1.0
FS = 48_000
EDGE_M = 0.2
PERIOD_S = 0.3
C = 343.0


def room_scene(seed, *, fs=FS, edge_m=EDGE_M, rt60_s=0.4, room_m=(6.0, 5.0, 3.0), dist_m=2.0,
               snr_db=30.0, n_bursts=3, burst_s=0.02, band_hz=(300.0, 12_000.0)):
    """A capture (n, 4), the array in its own frame, and the true (azimuth, elevation) in degrees."""
    from scipy import signal as ss
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    dim = np.array(room_m)
    g = solver.regular_tetrahedron(edge_m)
    rot = Rotation.random(random_state=seed).as_matrix()
    while True:  # array >= 1 m from the walls, source 2 m away and >= 0.5 m from them
        centre = rng.uniform([1.0, 1.0, 0.8], dim - [1.0, 1.0, 0.8])
        u = rng.standard_normal(3)
        src = centre + dist_m * u / np.linalg.norm(u)
        if np.all(src > 0.5) and np.all(src < dim - 0.5):
            break
    e_abs, max_order = pra.inverse_sabine(rt60_s, dim)
    room = pra.ShoeBox(dim, fs=fs, materials=pra.Material(e_abs), max_order=max_order)
    n = int((n_bursts * PERIOD_S + 0.1) * fs)
    sig = np.zeros(n)
    sos = ss.butter(4, band_hz, btype="bandpass", fs=fs, output="sos")
    L = int(burst_s * fs)
    for b in range(n_bursts):
        i0 = int((0.05 + b * PERIOD_S) * fs)
        sig[i0:i0 + L] = ss.sosfilt(sos, rng.standard_normal(L))
    room.add_source(src, signal=sig)
    room.add_microphone_array((centre + g.positions_m @ rot.T).T)
    room.simulate()
    x = room.mic_array.signals.T[:n].copy()
    p_direct = np.mean(sig[sig != 0] ** 2) / (4 * np.pi * dist_m) ** 2
    x += math.sqrt(p_direct / 10 ** (snr_db / 10)) * np.random.default_rng(seed + 1000).standard_normal(x.shape)
    d = rot.T @ (src - centre)
    az = math.degrees(math.atan2(d[1], d[0])) % 360.0
    el = math.degrees(math.asin(d[2] / np.linalg.norm(d)))
    return 0.5 * x / np.max(np.abs(x)), g, az, el


def room_options(g):
    return LocateOptions(g, C, mode="ping", method="exact", carrier_hz=0.0, period_s=PERIOD_S,
                         broadband_window_s=1e-3)


def locate_scene(x, g, fs=FS):
    core = BlockCore(room_options(g), fs, x.shape[1], "ping")
    return [e for e in core.feed(x) + core.flush() if e.status == "ok"]


def angle_deg(az1, el1, az2, el2):
    u = solver.direction_vector(math.radians(az1), math.radians(el1))
    v = solver.direction_vector(math.radians(az2), math.radians(el2))
    return math.degrees(math.acos(min(1.0, float(u @ v))))


@pytest.fixture(scope="module")
def errors():
    out = []
    for seed in range(6):
        x, g, az, el = room_scene(seed)
        est = locate_scene(x, g)
        out.append([angle_deg(e.azimuth_deg, e.elevation_deg, az, el) for e in est])
    return out


def test_room_bursts_are_located(errors):
    n = sum(len(e) for e in errors)
    print("room: per-scene burst errors (deg):", [np.round(e, 3).tolist() for e in errors])
    assert n >= 2 * len(errors), f"only {n} bursts located in {len(errors)} scenes"


def test_room_median_and_worst(errors):
    flat = np.concatenate([np.asarray(e, dtype=float) for e in errors])
    med, worst = float(np.median(flat)), float(np.max(flat))
    print(f"room: {flat.size} bursts, median {med:.3f} deg, worst {worst:.3f} deg")
    assert med < ROOM_MEDIAN_DEG and worst < ROOM_WORST_DEG, (med, worst)
