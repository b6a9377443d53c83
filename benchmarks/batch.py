"""Batch throughput (issue 14): an archive on a Dask LocalCluster of 1 and of 2 workers.

    python -m benchmarks.batch [--quick] [--files N] [--seconds S] [--rounds R]

A synthetic archive (broadband noise, 4 channels, 48 kHz, continuous mode) is located
with ``tetraloc.batch`` on 1 worker and on 2 (one process each, one numba thread each).
Each cluster's start-up is timed apart; the archive is run once on it first (numba's
cache loaded in every worker, files in the page cache), then timed on the two clusters in
turn, ``--rounds`` times. Prints files/s, audio
hours per hour per worker and the 1 -> 2 worker ratio, and what 100 such workers would need
to read for a year of 4-channel 192 kHz recordings.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import time

YEAR_S = 365 * 86400.0


def make_archive(folder: str, n_files: int, seconds: float, fs_hz: float = 48000.0) -> list[str]:
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture, write_capture

    paths = []
    for i in range(n_files):
        cap = simulate_capture("tetra:0.1", 343.0, BandNoise(300.0, 8000.0), azimuth=math.radians(17 * i),
                               elevation=math.radians(5), fs_hz=fs_hz, duration_s=seconds, snr_db=15.0, seed=i)
        p = os.path.join(folder, f"cap{i:03d}.wav")
        write_capture(cap, p, subtype="PCM_16")
        paths.append(p)
    return paths


def _cluster(n_workers: int, paths: list[str], work: str, stack) -> dict:
    """Start a cluster of ``n_workers`` (timed: its start-up) and run the archive on it once (numba's
    cache loaded in every worker, the files in the page cache)."""
    from tetraloc.pipelines.batch import local_cluster

    # no Client of our own on it: tetraloc.batch connects by address, and an idle client's
    # heartbeats would only add work on the two cores
    t0 = time.perf_counter()
    lc = stack.enter_context(local_cluster(n_workers, dashboard=False, silence_logs=50))
    startup = time.perf_counter() - t0
    warm: dict = {}
    _batch(lc.scheduler_address, paths, os.path.join(work, f"warm{n_workers}"), warm)
    return {"workers": n_workers, "address": lc.scheduler_address, "startup_s": startup,
            "warm_s": warm["elapsed_s"], "walls_s": []}


def _batch(address: str, paths: list[str], out: str, summary: dict) -> float:
    import tetraloc
    from tetraloc.pipelines import LocateOptions

    opts = LocateOptions(tetraloc.load_array("tetra:0.1"), speed_m_s=343.0, mode="continuous")
    t = time.perf_counter()
    tetraloc.batch(paths, opts, out, scheduler=address, summary=summary)
    return time.perf_counter() - t


def run(quick: bool = False, files: int | None = None, seconds: float | None = None,
        rounds: int | None = None) -> dict:
    """Measure 1 and 2 workers on one archive; the dict printed by :func:`table`.

    Both clusters are started and warmed first, then the archive is timed on each in turn,
    ``rounds`` times: a shared machine's speed drifts by tens of per cent over a minute, and
    alternating puts both sides of each ratio in the same minute. The ratio reported is the
    median of the rounds' ratios; the best round of each is printed beside it."""
    import contextlib
    import statistics

    n = files or (8 if quick else 20)
    sec = seconds or (4.0 if quick else 30.0)
    n_rounds = rounds or (2 if quick else 3)
    work = tempfile.mkdtemp(prefix="tetraloc-batch-bench-")
    try:
        old = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        if old is not None:  # the benchmarks pin themselves to one core: the workers need the machine's
            os.sched_setaffinity(0, range(os.cpu_count() or 1))
        try:
            paths = make_archive(work, n, sec)
            with contextlib.ExitStack() as stack:
                runs = [_cluster(k, paths, work, stack) for k in (1, 2)]
                for i in range(n_rounds):
                    for r in runs:
                        s: dict = {}
                        r["walls_s"].append(_batch(r["address"], paths, os.path.join(work, f"run{r['workers']}-{i}"),
                                                   s))
                        r["files"], r["audio_h"] = s["done"], s["audio_s"] / 3600
        finally:
            if old is not None:
                os.sched_setaffinity(0, old)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for r in runs:
        del r["address"]
        r["wall_s"] = min(r["walls_s"])
        r["files_per_s"] = r["files"] / r["wall_s"]
        r["audio_h_per_h_per_worker"] = r["audio_h"] / (r["wall_s"] / 3600) / r["workers"]
    one, two = runs
    ratios = [a / b for a, b in zip(one["walls_s"], two["walls_s"], strict=True)]
    res = {"quick": quick, "files": n, "seconds_per_file": sec, "fs_hz": 48000.0, "cores": os.cpu_count(),
           "runs": runs, "rounds": n_rounds, "ratios": ratios, "ratio_2_over_1": statistics.median(ratios),
           "ratio_best": one["wall_s"] / two["wall_s"]}
    # a year of 4-channel 192 kHz 16-bit recordings on 100 workers, the cost per sample taken as measured
    # here at 48 kHz (an assumption: the pinger path at 192 kHz does other work per sample)
    rtf_192 = two["audio_h_per_h_per_worker"] * 48000.0 / 192000.0
    year_bytes = YEAR_S * 192000 * 4 * 2
    res["year_192k"] = {"bytes": year_bytes, "workers": 100, "rtf_per_worker_192k": rtf_192,
                        "days": YEAR_S / (100 * rtf_192) / 86400,
                        "read_mb_s": 100 * rtf_192 * 192000 * 4 * 2 / 1e6}
    return res


def table(res: dict) -> str:
    lines = [f"batch: {res['files']} files x {res['seconds_per_file']:g} s, 4 ch, 48 kHz PCM_16, continuous, on "
             f"{res['cores']} cores"]
    for r in res["runs"]:
        walls = ", ".join(f"{w:.2f}" for w in r["walls_s"])
        lines.append(f"  {r['workers']} worker(s): start-up {r['startup_s']:.1f} s (apart), first run "
                     f"{r['warm_s']:.1f} s (warm-up), timed {walls} s; best {r['files_per_s']:.2f} files/s, "
                     f"{r['audio_h_per_h_per_worker']:.0f} audio h per h per worker")
    per_round = ", ".join(f"{x:.2f}" for x in res["ratios"])
    lines.append(f"  2 workers / 1 worker: {res['ratio_2_over_1']:.2f}x (median of {res['rounds']} alternating rounds: "
                 f"{per_round}; best against best {res['ratio_best']:.2f}x)")
    y = res["year_192k"]
    lines.append(f"  a year of 4-ch 192 kHz 16-bit ({y['bytes'] / 1e12:.1f} TB; 24-bit {y['bytes'] * 1.5 / 1e12:.1f} "
                 f"TB) on {y['workers']} workers at {y['rtf_per_worker_192k']:.0f}x each (48 kHz cost scaled by the "
                 f"rate): {y['days']:.1f} days, reading {y['read_mb_s']:.0f} MB/s (16-bit) from storage")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--files", type=int)
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--rounds", type=int, help="alternating timed runs of each cluster (default 3, --quick 2)")
    a = ap.parse_args(argv)
    print(table(run(a.quick, a.files, a.seconds, a.rounds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
