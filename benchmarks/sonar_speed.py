"""Sonar speed: pings per second processed by ``pipelines.sonar`` on one core.

Case (issue 5): 4 channels at 192 kHz, 50 ms listening windows (one ping every
50 ms, ranges to ~36 m in water), tetra:0.5, c = 1500 m/s, a 2 ms 20-60 kHz
chirp, 8 point reflectors 3-30 m away per ping and white noise (1e-3 of the
pulse amplitude). Ten different scenes are simulated with
``pipelines.sonar.simulate_echoes`` (not timed) and tiled into a capture of
``--pings`` pings.

Timed, after one warm-up run (numba compilation, FFT plans):

- ``memory``: :func:`pipelines.sonar.sonar_capture` on the capture held in memory;
- ``file``: :func:`pipelines.sonar.sonar_file` on the same capture as a FLOAT
  WAV (reading one listening window at a time);
- per stage of one ping (mean over the pings): matched filter, detection
  (CFAR, peaks, sidelobes, sub-sample times), association, round-trip solve.

Rooms (issue 13): ``--rooms`` seeded random shoeboxes of tests/sonar_rooms.py
(pyroomacoustics, image sources to order 2, absorption 0.1-0.5, SNR 20-40 dB,
tetrahedra of 0.2-0.5 m at random positions and orientations, a 1 ms 2-12 kHz
chirp at 48 kHz, c = 343 m/s), one ping each, default settings: the fraction of
first-order walls whose specular point (the foot of the perpendicular from the
centroid) is in the map (multipath left out) within max(0.15 m, 4 % of range),
and pings and points per second of :func:`pipelines.sonar.sonar_capture` on
those captures (the simulation is not timed).

Every figure is measured on one core (``sched_setaffinity`` to core 0, BLAS /
numba threads = 1, set before numpy loads). Real-time factor = audio seconds /
wall seconds = pings/s x 0.05 s.

Run:  python benchmarks/sonar_speed.py [--pings 400] [--repeat 3] [--rooms 40]
Prints a table. Not a test: nothing here asserts.
"""

from __future__ import annotations

import os

for _k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

FS = 192_000.0
C = 1500.0
PERIOD_S = 0.05


def _capture(n_pings: int, seed: int = 0):
    from tetraloc import solver
    from tetraloc.pipelines import sonar as S

    g = solver.regular_tetrahedron(0.5)
    pulse = S.make_pulse("chirp", FS, 0.002, 20_000.0, 60_000.0)
    rng = np.random.default_rng(seed)
    n = int(round(PERIOD_S * FS))
    scenes = []
    for k in range(10):
        u = rng.standard_normal((8, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        p = u * rng.uniform(3.0, 30.0, 8)[:, None]
        scenes.append(S.simulate_echoes(g, C, pulse, FS, p, duration_s=PERIOD_S, noise_rms=1e-3, seed=k)[:n])
    x = np.vstack([scenes[i % 10] for i in range(n_pings)])
    return g, pulse, x


def _stages(proc, x, n_pings):
    from tetraloc import dsp

    t = {"matched filter": 0.0, "detection": 0.0, "candidates": 0.0, "solve and packing": 0.0}
    n = proc.n
    for m in range(n_pings):
        win = x[m * int(PERIOD_S * FS): m * int(PERIOD_S * FS) + n]
        if win.shape[0] < n:
            break
        t0 = time.perf_counter()
        proc.mf(dsp.remove_dc(win))
        t1 = time.perf_counter()
        times, amps = proc.detect(win, 0.0, win.shape[0])
        t2 = time.perf_counter()
        proc.candidates(times)
        t3 = time.perf_counter()
        proc.associate(times, amps)  # candidates again, both echo models solved, the packing
        t4 = time.perf_counter()
        t["matched filter"] += t1 - t0
        t["detection"] += (t2 - t1) - (t1 - t0)  # detect() runs the matched filter itself
        t["candidates"] += t3 - t2
        t["solve and packing"] += (t4 - t3) - (t3 - t2)
    return {k: v / n_pings for k, v in t.items()}


def rooms(n_rooms: int = 40, seed0: int = 1000) -> dict:
    """Surfaces found, pings/s and points/s over ``n_rooms`` random rooms (see the module docstring)."""
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if root not in sys.path:
        sys.path.insert(0, root)
    from tests import sonar_rooms as R

    from tetraloc.pipelines import sonar as S

    found = total = n_points = 0
    wall_s = 0.0
    per_room = []
    for seed in range(seed0, seed0 + n_rooms):
        room = R.make_room(seed)
        opts = S.SonarOptions(geometry=room.geometry, speed_m_s=room.speed_m_s, t0_s=room.t0_s)
        if seed == seed0:  # warm-up (FFT plans, the solver's first call)
            S.sonar_capture(room.capture, room.fs_hz, room.pulse, opts)
        t0 = time.perf_counter()
        res = S.sonar_capture(room.capture, room.fs_hz, room.pulse, opts)
        wall_s += time.perf_counter() - t0
        f, n, _ = R.score_room(room, res)
        found, total, n_points = found + f, total + n, n_points + len(res.points)
        per_room.append(f)
    return {"rooms": n_rooms, "walls": total, "walls_found": found, "surfaces_found_fraction": found / total,
            "rooms_all_six": sum(f == 6 for f in per_room), "pings_per_s": n_rooms / wall_s,
            "points_per_s": n_points / wall_s, "points_per_ping": n_points / n_rooms, "wall_s": wall_s,
            "seeds": [seed0, seed0 + n_rooms - 1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pings", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rooms", type=int, default=40, help="random rooms for the surfaces-found fraction (0: none)")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {0})
    except (AttributeError, OSError):  # pragma: no cover
        pass
    import soundfile as sf

    from tetraloc.pipelines import sonar as S

    g, pulse, x = _capture(args.pings)
    opts = S.SonarOptions(geometry=g, speed_m_s=C, period_s=PERIOD_S)
    res = S.sonar_capture(x[: int(5 * PERIOD_S * FS)], FS, pulse, opts)  # warm-up
    rows = []
    best = np.inf
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = S.sonar_capture(x, FS, pulse, opts)
        best = min(best, time.perf_counter() - t0)
    n = len(res.pings)
    rows.append(("memory (sonar_capture)", n, best))
    with tempfile.TemporaryDirectory() as d:
        cap, pw = os.path.join(d, "cap.wav"), os.path.join(d, "pulse.wav")
        sf.write(cap, x, int(FS), subtype="FLOAT")
        S.write_pulse(pw, pulse, FS)
        S.sonar_file(cap, pw, opts)
        best_f = np.inf
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            resf = S.sonar_file(cap, pw, opts)
            best_f = min(best_f, time.perf_counter() - t0)
        rows.append(("file (sonar_file, FLOAT WAV)", len(resf.pings), best_f))
    proc = S.SonarProcessor(pulse, FS, opts, PERIOD_S)
    st = _stages(proc, x, min(n, 100))
    print(f"sonar speed, one core ({platform.processor() or platform.machine()}, numpy {np.__version__}); "
          f"4 ch x 192 kHz, 50 ms windows, 8 reflectors/ping; {len(res.points)} points from {n} pings "
          f"({len(res.points) / n:.2f} per ping)")
    print(f"{'case':32} {'pings':>6} {'wall s':>8} {'pings/s':>8} {'x real time':>11}")
    for name, k, t in rows:
        print(f"{name:32} {k:6d} {t:8.3f} {k / t:8.1f} {k * PERIOD_S / t:11.2f}")
    tot = sum(st.values())
    print("per ping, ms: " + ", ".join(f"{k} {v * 1e3:.2f}" for k, v in st.items()) + f" (sum {tot * 1e3:.2f})")
    if args.rooms > 0:
        r = rooms(args.rooms)
        print(f"rooms: {r['walls_found']} of {r['walls']} first-order walls found in {r['rooms']} random rooms "
              f"(fraction {r['surfaces_found_fraction']:.4f}; all six in {r['rooms_all_six']}), one ping each, "
              f"4 ch x 48 kHz: {r['pings_per_s']:.1f} pings/s, {r['points_per_s']:.0f} points/s "
              f"({r['points_per_ping']:.1f} points per ping)")


if __name__ == "__main__":
    main()
