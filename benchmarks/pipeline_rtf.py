"""File pipeline speed: marginal real-time factor of ``locate_file`` and ``tetraloc locate`` on one core.

Cases (the issue's floor: marginal RTF >= 100x real time on one core):

- ``pinger``: 4 channels at 192 kHz, 37.5 kHz tone bursts of 4 ms every 1 s,
  SNR 20 dB, tetra:0.05, c = 1482 m/s, ``--mode ping``;
- ``noise``: 4 channels at 48 kHz, broadband noise, SNR 20 dB, tetra:0.1,
  c = 343 m/s, ``--mode continuous``.

Each case is simulated (``tetraloc synth``, not timed) at a short and a long
duration (default 2 s and 60 s) into a temporary folder, then located:

- ``api``: ``pipelines.files.locate_file`` in a fresh worker process (the
  estimates are consumed and turned into dicts; the worker first runs the short
  file once so numba caches and imports are loaded, then times one run);
- ``cli``: ``tetraloc locate CAPTURE --json > /dev/null`` as a subprocess,
  start-up included;
- ``read only``: the reader the pipeline uses (``open_capture``: the memory-mapped
  WAV reader of ``pipelines.wavfile`` for PCM WAV, soundfile for FLAC) reading the
  capture in the pipeline's blocks (1 s; ``READ_BLOCK_BYTES`` at most in ping mode) into one reused float64 buffer, as
  ``locate_file`` decodes into the core's buffer, with nothing else (the reader's
  ceiling for any pipeline);
- ``soundfile read``: soundfile's own read of the same blocks into the same buffer,
  beside it; the ratio of the two marginal RTFs is printed for each case, by wall
  time and by the process's CPU time (which a loaded machine disturbs less).

Each capture is timed as PCM_24 WAV and as FLAC (``--formats``). FLAC decoding of
the 192 kHz capture alone runs at only ~70-145x real time on one core, so the
100x floor is judged on WAV (PCM_24 reads at ~250x with soundfile, several
thousand times real time with the memory-mapped reader: docs/speed.md section 1);
FLAC rows show what the decoder leaves.

Every process runs on one core: ``os.sched_setaffinity(0, {0})`` and
NUMBA/OMP/MKL/OPENBLAS threads = 1. RTF = audio seconds / wall seconds;
marginal RTF = (long - short audio seconds) / (long wall - short wall), so the
start-up (imports, numba cache loading) cancels. Peak memory is each process's
``ru_maxrss``: bounded memory shows as long ~ short.

Run:  python benchmarks/pipeline_rtf.py [--repeat 3] [--short-s 2] [--long-s 60] [--keep DIR]
Prints tables and ratios. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time

ONE_CORE_ENV = {
    "NUMBA_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}
#: The issue's floor, times real time.
FLOOR_RTF = 100.0
CORE = 0

CASES = {
    "pinger": {
        "synth": ["--array", "tetra:0.05", "--speed-m-s", "1482", "--azimuth-deg", "60",
                  "--elevation-deg", "-5", "--signal", "ping", "--f0-hz", "37500", "--pulse-s", "0.004",
                  "--period-s", "1", "--fs", "192000", "--snr-db", "20", "--seed", "2"],
        "locate": ["--array", "tetra:0.05", "--speed-m-s", "1482", "--mode", "ping"],
        "array": "tetra:0.05", "speed_m_s": 1482.0, "mode": "ping",
    },
    "noise": {
        "synth": ["--array", "tetra:0.1", "--speed-m-s", "343", "--azimuth-deg", "40",
                  "--elevation-deg", "15", "--signal", "noise", "--fs", "48000", "--snr-db", "20",
                  "--seed", "1"],
        "locate": ["--array", "tetra:0.1", "--speed-m-s", "343", "--mode", "continuous"],
        "array": "tetra:0.1", "speed_m_s": 343.0, "mode": "continuous",
    },
}


def _one_core() -> None:
    os.environ.update(ONE_CORE_ENV)
    try:
        os.sched_setaffinity(0, {CORE})
    except (AttributeError, OSError):  # not Linux: threads = 1 still holds
        pass


def _child_env() -> dict:
    env = dict(os.environ)
    env.update(ONE_CORE_ENV)
    return env


def _run_timed(cmd: list[str], stdout=subprocess.DEVNULL) -> tuple[float, float, str]:
    """Run ``cmd`` pinned to one core; (wall s, peak RSS MB of that child, stderr)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=stdout, stderr=subprocess.PIPE, env=_child_env(),
                         preexec_fn=lambda: os.sched_setaffinity(0, {CORE}))
    err = p.stderr.read().decode(errors="replace")
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {err.strip()}")
    return wall, ru.ru_maxrss / 1024.0, err


# -- worker (a fresh process per measurement, so ru_maxrss is its own) -----------------------
def worker(kind: str, case: str, path: str, warm: str) -> None:
    _one_core()
    import numpy as np  # after the thread settings
    import soundfile as sf

    c = CASES[case.split("/")[0]]
    if kind in ("read", "sfread"):
        from tetraloc.pipelines.files import open_capture, read_block_frames

        def opener(p):
            return open_capture(p) if kind == "read" else sf.SoundFile(p)

        with opener(warm) as f:  # imports, the numba cache of the conversion kernels
            f.read(1000, dtype="float64", always_2d=True)
        with opener(path) as f:
            n = read_block_frames(f.samplerate, f.channels, c["mode"])  # locate_file's default read
            buf = np.empty((n, f.channels))  # one buffer, as the core's: no fresh pages per block
            t0, c0 = time.perf_counter(), time.process_time()
            frames = 0
            while True:
                b = f.read(n, dtype="float64", always_2d=True, out=buf)
                if b.shape[0] == 0:
                    break
                frames += b.shape[0]
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            reader = type(f).__name__
        out = {"wall_s": wall, "cpu_s": cpu, "estimates": 0, "ok": 0, "frames": frames, "reader": reader}
    else:
        from tetraloc import solver
        from tetraloc.pipelines.files import locate_file
        from tetraloc.pipelines.locate import LocateOptions

        opts = LocateOptions(geometry=solver.load_array(c["array"]), speed_m_s=c["speed_m_s"],
                             mode=c["mode"])
        for e in locate_file(warm, opts):  # imports, numba caches, first-call costs
            e.to_dict()
        t0 = time.perf_counter()
        n_est = n_ok = 0
        for e in locate_file(path, opts):
            e.to_dict()
            n_est += 1
            n_ok += e.status == "ok"
        wall = time.perf_counter() - t0
        out = {"wall_s": wall, "estimates": n_est, "ok": n_ok}
    out["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(out))


def _worker_run(kind: str, case: str, path: str, warm: str) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind, case, path, warm]
    p = subprocess.run(cmd, capture_output=True, text=True, env=_child_env(),
                       preexec_fn=lambda: os.sched_setaffinity(0, {CORE}))
    if p.returncode != 0:
        raise RuntimeError(f"worker {kind} {case} {path} failed: {p.stderr.strip()}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _tetraloc() -> list[str]:
    exe = shutil.which("tetraloc")
    return [exe] if exe else [sys.executable, "-m", "tetraloc"]


def cpu_name() -> str:
    """The processor's model name (from /proc/cpuinfo where there is one)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def _machine() -> str:
    import numba
    import numpy as np
    import scipy
    import soundfile as sf

    cpu = cpu_name()
    return (f"machine: {cpu}, {os.cpu_count()} cores (measured on core {CORE} only), python "
            f"{platform.python_version()}, numba {numba.__version__}, numpy {np.__version__}, scipy "
            f"{scipy.__version__}, libsndfile {sf.__libsndfile_version__}\n"
            f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timings per measurement; the best is kept")
    ap.add_argument("--short-s", type=float, default=2.0, help="short capture, seconds (default 2)")
    ap.add_argument("--long-s", type=float, default=60.0, help="long capture, seconds (default 60)")
    ap.add_argument("--cases", default="pinger,noise", help="comma-separated: pinger, noise")
    ap.add_argument("--formats", default="wav,flac", help="comma-separated: wav (PCM_24), flac")
    ap.add_argument("--keep", metavar="DIR", help="write the captures here and keep them (default: a temp folder)")
    ap.add_argument("--no-cli", action="store_true", help="skip the CLI timings")
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(*args.worker)
        return 0
    _one_core()
    print(_machine())
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    folder = args.keep or tempfile.mkdtemp(prefix="tetraloc_rtf_")
    os.makedirs(folder, exist_ok=True)
    durations = (args.short_s, args.long_s)
    print(f"captures: {folder} (simulated with tetraloc synth, generation not timed); best of "
          f"{args.repeat}\n")
    try:
        import soundfile as sf

        formats = [f.strip() for f in args.formats.split(",") if f.strip()]
        files = {}
        for base in cases:
            for d in durations:
                path = os.path.join(folder, f"{base}_{d:g}s.flac")
                if not os.path.exists(path):
                    subprocess.run([*_tetraloc(), "synth", path, *CASES[base]["synth"], "--duration-s", f"{d:g}"],
                                   check=True, capture_output=True, env=_child_env())
                for fmt in formats:
                    p = path if fmt == "flac" else path[:-5] + ".wav"
                    if fmt == "wav" and not os.path.exists(p):
                        x, fs = sf.read(path)
                        sf.write(p, x, fs, subtype="PCM_24")
                    files[f"{base}/{fmt}", d] = p
        cases = [f"{base}/{fmt}" for base in cases for fmt in formats]

        rows = []
        for case in cases:
            warm = files[case, args.short_s]
            for kind in ("read", "sfread", "api", "cli"):
                if kind == "cli" and args.no_cli:
                    continue
                res = {}
                for d in durations:
                    best = None
                    for _ in range(args.repeat):
                        if kind == "cli":
                            wall, rss, err = _run_timed([*_tetraloc(), "locate", files[case, d],
                                                         *CASES[case.split("/")[0]]["locate"], "--json",
                                                         "--no-progress"])
                            r = {"wall_s": wall, "maxrss_mb": rss, "note": err.strip().splitlines()[-1]}
                        else:
                            r = _worker_run(kind, case, files[case, d], warm)
                        if best is None or r["wall_s"] < best["wall_s"]:
                            best = r
                    res[d] = best
                rows.append((case, kind, res))

        label = {"read": "read only", "sfread": "soundfile read", "api": "locate_file",
                 "cli": "tetraloc locate --json"}
        print(f"{'case':12} {'interface':23} {'audio s':>8} {'wall s':>8} {'RTF':>8} {'marginal RTF':>13} "
              f"{'x floor':>8} {'peak MB':>8}  estimates")
        for case, kind, res in rows:
            s, lg = res[args.short_s], res[args.long_s]
            dt = lg["wall_s"] - s["wall_s"]
            marg = (args.long_s - args.short_s) / dt if dt > 0 else float("inf")
            for d in durations:
                r = res[d]
                what = r.get("note") or (f"{r['ok']} of {r['estimates']} located" if kind == "api" else
                                         r.get("reader", ""))
                m = f"{marg:13.1f}" if d == args.long_s else f"{'':13}"
                x = f"{marg / FLOOR_RTF:8.2f}" if d == args.long_s else f"{'':8}"
                print(f"{case:12} {label[kind]:23} {d:8g} {r['wall_s']:8.3f} {d / r['wall_s']:8.1f} {m} {x} "
                      f"{r['maxrss_mb']:8.0f}  {what}")
        print(f"\nfloor: marginal RTF >= {FLOOR_RTF:g}x real time on one core; 'x floor' = marginal RTF / "
              f"{FLOOR_RTF:g}. Peak MB: ru_maxrss of the process (bounded memory: {args.long_s:g} s ~ "
              f"{args.short_s:g} s).")
        def marginal(res, key="wall_s"):
            return (args.long_s - args.short_s) / max(res[args.long_s][key] - res[args.short_s][key], 1e-12)

        for case, kind, res in rows:
            if kind == "read":
                sfr = next(r for c, k, r in rows if c == case and k == "sfread")
                print(f"{case:12} {'read only':23} reader / soundfile: {marginal(res) / marginal(sfr):5.1f}x "
                      f"(marginal RTF {marginal(res):.0f} vs {marginal(sfr):.0f}; {res[args.long_s]['reader']}); "
                      f"by CPU time {marginal(res, 'cpu_s') / marginal(sfr, 'cpu_s'):5.1f}x "
                      f"({marginal(res, 'cpu_s'):.0f} vs {marginal(sfr, 'cpu_s'):.0f})")
        for case, kind, res in rows:
            if kind in ("read", "sfread"):
                continue
            rd = next(r for c, k, r in rows if c == case and k == "read")
            t_read = rd[args.long_s]["wall_s"] - rd[args.short_s]["wall_s"]
            t_all = res[args.long_s]["wall_s"] - res[args.short_s]["wall_s"]
            print(f"{case:12} {label[kind]:23} decoding is {t_read / t_all:5.1%} of the marginal time")
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
