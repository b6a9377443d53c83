"""Part 3: tetraloc against pyroomacoustics' DOA algorithms on the same reverberant captures.

Scenes: ``tests/test_locate_room.py::room_scene`` (pyroomacoustics shoebox
6 x 5 x 3 m, 0.2 m tetrahedron at a random position and random rotation,
broadband bursts 300 Hz - 12 kHz of 20 ms every 0.3 s, source 2 m away), with
RT60 cycling over :data:`RT60_S` and the sensor SNR over :data:`SNR_DB`.

- tetraloc: ``locate_scene`` (ping mode, exact solver), one estimate per burst;
- tetraloc_continuous: the same captures in continuous mode (0.1 s blocks, no
  onset gating, so the blocks' reverberation is in the GCC), exact solver, one
  estimate per block where a source is found -- what tetraloc does without the
  ping gate that keeps echoes out;
- pyroomacoustics 0.10 ``pra.doa.algorithms[name]`` with the four microphone
  positions in the array's own frame, ``dim=3``, an azimuth x colatitude grid
  of ``grid_deg`` steps, on the STFT (``pra.transform.stft.analysis``, 512
  points, hop 256) of the whole capture, 300 Hz - 12 kHz; one estimate per
  capture (the scene's single source).

Error: great-circle angle to the true direction, degrees. Time: processing
wall time (STFT included for the peers) per second of audio, on one core. A
grid method cannot do better than its grid: its quantisation alone is up to
about grid_deg / sqrt(2) (median ~ grid_deg / 3), so each peer's coarse peak is
refined by the same algorithm on a local 0.25 deg grid (:func:`_peer`); the
coarse-grid figures are kept in ``coarse_grid``.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

RT60_S = (0.2, 0.4, 0.7)
SNR_DB = (10.0, 20.0, 30.0)
PEERS = ("SRP", "MUSIC", "NormMUSIC", "TOPS")
NFFT = 512
FREQ_RANGE = (300.0, 12_000.0)


def _peer(name, x, g, grid_deg, fs, refine_deg=0.25):
    """(coarse az, el, seconds), (refined az, el, seconds): degrees; refined time includes the coarse stage.

    Refinement: the same algorithm on a local grid of ``refine_deg`` steps within
    1.5 coarse steps of the coarse peak (the STFT is reused), so the peers are not
    held to their coarse grid's quantisation.
    """
    from benchmarks.rooms import grid_doa, stft

    t = time.perf_counter()
    return grid_doa(name, stft(x, NFFT), g.centred_m, fs, grid_deg, refine_deg, t0=t, nfft=NFFT,
                    freq_range=FREQ_RANGE)


def locate_continuous(x, g, fs):
    """tetraloc without onset gating: continuous mode, 0.1 s blocks, the band given, exact solver."""
    from tetraloc.pipelines.locate import BlockCore, LocateOptions

    o = LocateOptions(g, 343.0, mode="continuous", method="exact", band_hz=FREQ_RANGE, block_s=0.1)
    core = BlockCore(o, fs, x.shape[1], "continuous")
    return [e for e in core.feed(x) + core.flush() if e.status == "ok"], int(x.shape[0] / (0.1 * fs))


def run(quick: bool = False, log=print) -> dict:
    from test_locate_room import FS, angle_deg, locate_scene, room_scene

    n_scenes = 20 if quick else 40
    grid_deg = 2.0 if quick else 1.0
    n_tops = 5 if quick else 20  # TOPS costs ~20x SRP
    per = {k: {"errors": [], "coarse_errors": [], "time_s": 0.0, "coarse_time_s": 0.0, "audio_s": 0.0,
               "scenes": 0, "missed": 0}
           for k in ("tetraloc", "tetraloc_continuous", *PEERS)}
    scenes = []
    # compile (or load from numba's cache) tetraloc's kernels before anything is timed
    x, g, _, _ = room_scene(0, rt60_s=RT60_S[0], snr_db=SNR_DB[0])
    locate_scene(x, g)
    locate_continuous(x, g, FS)
    for i in range(n_scenes):
        rt60 = RT60_S[i % len(RT60_S)]
        snr = SNR_DB[(i // len(RT60_S)) % len(SNR_DB)]
        x, g, az, el = room_scene(i, rt60_s=rt60, snr_db=snr)
        audio = x.shape[0] / FS
        t = time.perf_counter()
        est = locate_scene(x, g)
        dt = time.perf_counter() - t
        errs = [angle_deg(e.azimuth_deg, e.elevation_deg, az, el) for e in est]
        row = {"seed": i, "rt60_s": rt60, "snr_db": snr, "tetraloc": errs}
        p = per["tetraloc"]
        p["errors"] += errs
        p["time_s"] += dt
        p["audio_s"] += audio
        p["scenes"] += 1
        p["missed"] += max(0, 3 - len(errs))
        t = time.perf_counter()
        est_c, n_blocks = locate_continuous(x, g, FS)
        dt = time.perf_counter() - t
        row["tetraloc_continuous"] = [angle_deg(e.azimuth_deg, e.elevation_deg, az, el) for e in est_c]
        p = per["tetraloc_continuous"]
        p["errors"] += row["tetraloc_continuous"]
        p["time_s"] += dt
        p["audio_s"] += audio
        p["scenes"] += 1
        p["missed"] += n_blocks - len(est_c)
        for name in PEERS:
            if name == "TOPS" and i >= n_tops:
                continue
            coarse, fine = _peer(name, x, g, grid_deg, FS)
            err = angle_deg(fine[0], fine[1], az, el)
            row[name] = err
            row[name + "_coarse"] = angle_deg(coarse[0], coarse[1], az, el)
            p = per[name]
            p["errors"].append(err)
            p["coarse_errors"].append(row[name + "_coarse"])
            p["time_s"] += fine[2]
            p["coarse_time_s"] += coarse[2]
            p["audio_s"] += audio
            p["scenes"] += 1
        scenes.append(row)
        log(f"  scene {i:2d} RT60 {rt60:.1f} s SNR {snr:2.0f} dB: tetraloc "
            f"{np.round(errs, 2).tolist()} continuous median "
            f"{np.median(row['tetraloc_continuous']) if row['tetraloc_continuous'] else float('nan'):.2f} "
            + " ".join(f"{n} {row[n]:.2f}" for n in PEERS if n in row))
    out = {"n_scenes": n_scenes, "grid_deg": grid_deg, "rt60_s": list(RT60_S), "snr_db": list(SNR_DB),
           "note": (f"tetraloc: one estimate per burst (3 per scene); peers: one per capture, a {grid_deg:g} deg "
                    f"grid search refined on a local 0.25 deg grid (time includes both); TOPS on the first "
                    f"{n_tops} scenes only (cost)"),
           "scenes": scenes}
    for k, p in per.items():
        e = np.array(p["errors"])
        by_rt = {}
        for rt in RT60_S:
            v = [s[k] for s in scenes if s["rt60_s"] == rt and k in s]
            v = [y for z in v for y in (z if isinstance(z, list) else [z])]
            if v:
                by_rt[f"{rt:g}"] = {"median_deg": float(np.median(v)), "p95_deg": float(np.percentile(v, 95))}
        out[k] = {"n": int(e.size), "scenes": p["scenes"],
                  "median_deg": float(np.median(e)) if e.size else None,
                  "p95_deg": float(np.percentile(e, 95)) if e.size else None,
                  "max_deg": float(np.max(e)) if e.size else None,
                  "seconds_per_audio_second": p["time_s"] / p["audio_s"] if p["audio_s"] else None,
                  "by_rt60": by_rt}
        if k == "tetraloc":
            out[k]["missed_bursts"] = p["missed"]
        elif k == "tetraloc_continuous":
            out[k]["blocks_without_estimate"] = p["missed"]
        else:
            ce = np.array(p["coarse_errors"])
            out[k]["coarse_grid"] = {"median_deg": float(np.median(ce)), "p95_deg": float(np.percentile(ce, 95)),
                                     "seconds_per_audio_second": p["coarse_time_s"] / p["audio_s"]}
    return out


def plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["tetraloc", "tetraloc_continuous", *PEERS]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    for n in names:
        v = []
        for s in res["scenes"]:
            if n in s:
                v += s[n] if isinstance(s[n], list) else [s[n]]
        v = np.sort(np.maximum(v, 1e-3))
        if v.size:
            ax[0].step(v, np.arange(1, v.size + 1) / v.size, where="post", label=f"{n} (n={v.size})")
    ax[0].set_xscale("log")
    ax[0].set_xlabel("angular error, deg")
    ax[0].set_ylabel("fraction of estimates")
    ax[0].set_title(f"{res['n_scenes']} reverberant scenes (pyroomacoustics)")
    ax[0].grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    names = [n for n in names if res[n]["median_deg"] is not None]
    med = [res[n]["median_deg"] for n in names]
    spd = [res[n]["seconds_per_audio_second"] for n in names]
    ax[1].scatter(spd, med)
    for n, x, y in zip(names, spd, med, strict=True):
        ax[1].annotate(n, (x, y), textcoords="offset points", xytext=(4, 4))
    ax[1].set_xscale("log")
    ax[1].set_yscale("log")
    ax[1].set_xlabel("seconds of processing per second of audio (one core)")
    ax[1].set_ylabel("median error, deg")
    ax[1].set_title(f"accuracy vs cost (peers on a {res['grid_deg']:g} deg grid)")
    ax[1].grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
