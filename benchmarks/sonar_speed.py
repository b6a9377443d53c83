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

Every figure is measured on one core (``sched_setaffinity`` to core 0, BLAS /
numba threads = 1, set before numpy loads). Real-time factor = audio seconds /
wall seconds = pings/s x 0.05 s.

Run:  python benchmarks/sonar_speed.py [--pings 400] [--repeat 3]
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
    from tetraloc.solver import solve_round_trip

    t = {"matched filter": 0.0, "detection": 0.0, "association": 0.0, "solve": 0.0}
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
        T, _ = proc.associate(times, amps)
        t3 = time.perf_counter()
        solve_round_trip(T, proc.geometry, proc.c)
        t4 = time.perf_counter()
        t["matched filter"] += t1 - t0
        t["detection"] += (t2 - t1) - (t1 - t0)  # detect() runs the matched filter itself
        t["association"] += t3 - t2
        t["solve"] += t4 - t3
    return {k: v / n_pings for k, v in t.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pings", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=3)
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


if __name__ == "__main__":
    main()
