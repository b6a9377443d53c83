"""Live-stream speed: ``latency_s`` and CPU share of :class:`pipelines.stream.LiveStream`.

Set-up: a JACK server with the dummy driver (no sound card) at 48 kHz with
1024-frame periods (tests/jack_rig.py), a feeder client *in its own process*
looping a simulated 4-channel capture (broadband noise, SNR 20 dB, tetra:0.1,
c = 343 m/s), and in this process a ``LiveStream`` in continuous mode
(0.1 s analysis blocks, 1024-frame PortAudio blocks) reading it for
``--seconds`` (default 60).

Measured:

- ``latency_s`` of every estimate: from the PortAudio callback that delivered
  the estimate's last sample to the estimate (median, 95th, 99th percentile,
  max);
- CPU share of one core used by this process (PortAudio's JACK thread, the
  callback, the worker and the reader) over the run: (user + system CPU
  seconds) / wall seconds, from ``os.times`` after the warm-up; the server and
  the feeder are other processes and not counted;
- overflows (must be 0) and estimates located.

Run:  python benchmarks/stream_latency.py [--seconds 60] [--threads 1]
Prints a table. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--blocksize", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=1, help="NUMBA_NUM_THREADS for the stream (default 1)")
    a = ap.parse_args()
    os.environ["NUMBA_NUM_THREADS"] = str(a.threads)
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[v] = str(a.threads)

    import jack_rig
    import numpy as np

    from tetraloc import solver
    from tetraloc.pipelines import simulate as S
    from tetraloc.pipelines.locate import LocateOptions

    fs = 48_000
    cap = S.simulate_capture("tetra:0.1", 343.0, S.BandNoise(300.0, 12_000.0), azimuth=math.radians(60),
                             elevation=math.radians(10), fs_hz=fs, duration_s=5.0, snr_db=20.0, seed=1)
    tmp = tempfile.mkdtemp(prefix="tetraloc-bench-")
    npy = os.path.join(tmp, "capture.npy")
    np.save(npy, cap.samples.astype(np.float32))

    srv = jack_rig.JackServer(rate_hz=fs, period=a.blocksize, name="tetraloc-bench").start()
    os.environ.update(srv.env({}))
    feeder = subprocess.Popen([sys.executable, jack_rig.__file__, "feed", npy, "--name", "bench_feeder", "--loop"],
                              env=srv.env(), stdout=subprocess.PIPE, text=True)
    try:
        assert feeder.stdout.readline().startswith("ready")
        from tetraloc.pipelines.stream import LiveStream, warmup

        opts = LocateOptions(solver.load_array("tetra:0.1"), 343.0, mode="continuous")
        warmup(opts, fs, 4)  # as LiveStream.start does; outside the timed part
        lat, n_ok, n = [], 0, 0
        s = LiveStream(opts, "bench_feeder", blocksize=a.blocksize, duration_s=a.seconds)
        s.start()
        t0, c0 = time.monotonic(), os.times()
        for e in s:
            n += 1
            n_ok += e.status == "ok"
            if e.latency_s is not None:
                lat.append(e.latency_s)
        t1, c1 = time.monotonic(), os.times()
        s.stop()
        st = s.stats
    finally:
        if feeder.poll() is None:
            feeder.terminate()
            feeder.wait(5)
        import sounddevice as sd

        while sd._initialized:
            sd._terminate()
        srv.stop()
    wall = t1 - t0
    cpu = (c1.user - c0.user) + (c1.system - c0.system)
    q = np.percentile(lat, [50, 95, 99])
    print(f"tetraloc live stream, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"NUMBA_NUM_THREADS={a.threads}, {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"{a.seconds:g} s at {fs} Hz, {a.blocksize}-frame blocks, continuous mode, 0.1 s analysis blocks")
    print(f"{'estimates':>10} {'located':>8} {'overflows':>9} {'lat_p50_ms':>10} {'lat_p95_ms':>10} "
          f"{'lat_p99_ms':>10} {'lat_max_ms':>10} {'cpu_share':>9} {'wall_s':>7}")
    print(f"{n:>10d} {n_ok:>8d} {st['overflows']:>9d} {1e3 * q[0]:>10.2f} {1e3 * q[1]:>10.2f} {1e3 * q[2]:>10.2f} "
          f"{1e3 * max(lat):>10.2f} {cpu / wall:>9.3f} {wall:>7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
