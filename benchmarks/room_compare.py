"""tetraloc against pyroomacoustics' SRP-PHAT and MUSIC on the reverberant-room captures.

The captures are those of tests/test_locate_room.py (pyroomacoustics shoebox,
RT60 0.4 s, broadband bursts 2 m from a 0.2 m tetrahedron, random position and
rotation). pyroomacoustics.doa runs on the four microphone positions in the
array's own frame, 3-D, over a spherical grid (azimuth x colatitude, GRID_DEG
steps), on the STFT of the whole capture (300 Hz - 12 kHz). Prints per-method
median and worst error (degrees) and seconds of processing per second of audio.

Run: python benchmarks/room_compare.py [n_scenes]

Measured (12 scenes, one core of an Intel Xeon, another session loading the machine):

    method                      n   median    worst  s / audio s
    tetraloc (ping, exact)     36    0.025    0.273       0.0436
    SRP-PHAT                   12    0.853    1.433       4.5852
    MUSIC                      12    1.208  149.544       7.5114

Before the detector/gate fixes tetraloc located 12 of 18 bursts of 6 scenes with a
median of 0.49 deg and a worst of 62.5 deg.
"""

import math
import os
import sys
import time

import numpy as np
import pyroomacoustics as pra

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from test_locate_room import FS, angle_deg, locate_scene, room_scene  # noqa: E402

GRID_DEG = 1.0
NFFT = 512
FREQ_RANGE = (300.0, 12_000.0)


def doa_errors(name, x, g, az, el):
    grid_az = np.radians(np.arange(0.0, 360.0, GRID_DEG))
    grid_col = np.radians(np.arange(0.0, 180.0 + GRID_DEG / 2, GRID_DEG))
    algo = pra.doa.algorithms[name](g.centred_m.T, FS, NFFT, c=343.0, num_src=1, dim=3,
                                    azimuth=grid_az, colatitude=grid_col)
    t = time.perf_counter()
    X = np.array([pra.transform.stft.analysis(x[:, k], NFFT, NFFT // 2).T for k in range(x.shape[1])])
    algo.locate_sources(X, freq_range=list(FREQ_RANGE))
    dt = time.perf_counter() - t
    a = math.degrees(float(algo.azimuth_recon[0]))
    e = 90.0 - math.degrees(float(algo.colatitude_recon[0]))
    return [angle_deg(a, e, az, el)], dt


def main(n_scenes=12):
    rows = {"tetraloc (ping, exact)": ([], 0.0), "SRP-PHAT": ([], 0.0), "MUSIC": ([], 0.0)}
    audio_s = 0.0
    for seed in range(n_scenes):
        x, g, az, el = room_scene(seed)
        audio_s += x.shape[0] / FS
        t = time.perf_counter()
        est = locate_scene(x, g)
        dt = time.perf_counter() - t
        errs = [angle_deg(e.azimuth_deg, e.elevation_deg, az, el) for e in est]
        r = rows["tetraloc (ping, exact)"]
        rows["tetraloc (ping, exact)"] = (r[0] + errs, r[1] + dt)
        for name, key in (("SRP", "SRP-PHAT"), ("MUSIC", "MUSIC")):
            e, dt = doa_errors(name, x, g, az, el)
            rows[key] = (rows[key][0] + e, rows[key][1] + dt)
        print(f"scene {seed}: tetraloc {np.round(errs, 3).tolist()}, SRP {rows['SRP-PHAT'][0][-1]:.3f}, "
              f"MUSIC {rows['MUSIC'][0][-1]:.3f}", flush=True)
    print(f"\n{n_scenes} scenes, {audio_s:.1f} s of audio at {FS} Hz; errors in degrees "
          f"(tetraloc: per burst; pyroomacoustics: per capture, {GRID_DEG:g} deg grid)")
    print(f"{'method':24s} {'n':>4s} {'median':>8s} {'worst':>8s} {'s / audio s':>12s}")
    for key, (errs, dt) in rows.items():
        print(f"{key:24s} {len(errs):4d} {np.median(errs):8.3f} {np.max(errs):8.3f} {dt / audio_s:12.4f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 12)
