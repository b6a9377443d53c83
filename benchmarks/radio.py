"""Radio carrier phase (issue 15, part 2): whole cycles and accuracy against the Cramer-Rao bound.

Three cases, each simulated by ``simulate_radio`` (plane wave, white circular noise at
``SNR_DB`` per channel over the capture's whole baseband, ``FS_HZ`` complex samples a
second), written as SigMF (cf32_le) and located by ``pipelines.locate_file`` (the file
path of ``tetraloc locate``) in 0.1 s blocks, over several directions:

- ``airfield_am_1m``: AM voice at 121.5 MHz (+ 2 kHz), tetrahedron of edge 1 m (0.41
  wavelength: no whole cycles);
- ``am_2lambda``: the same emitter on a tetrahedron of edge 2 wavelengths (4.93 m): the
  carrier phases are ambiguous by whole cycles and the envelope (3 kHz of voice) cannot
  tell them apart: the far-field consistency does (docs/method.md section 14.5);
- ``nbfm_marine_1m``: narrowband FM (2.5 kHz peak deviation, the same voice) on marine
  VHF channel 16, 156.8 MHz (+ 1 kHz), edge 1 m (0.52 wavelength: just ambiguous).

The bound (docs/method.md section 14.6): each channel's carrier phase has variance
``1 / (2 N SNR)`` (N samples of the block, SNR over the baseband: ``2 E / N0`` with
``N0 = sigma^2 / fs``), a delay ``sigma_phi / (2 pi f)``, through the far-field
least-squares bound ``solver.angular_rms_bound``. Printed per case: blocks located, RMS
angular error of the blocks whose whole cycles are right (deg), the bound (deg), their
ratio, the RMS over all blocks, the blocks with wrong whole cycles, the blocks flagged
``cycle_ambiguous`` (and how many of those are wrong), those chosen by tracking
(``cycle_tracked``), and the RMS error over the RMS reported std (1 when the std is
honest; over the right, unflagged blocks). Quick: four fixed directions, 0.6 s each; full:
40 random directions, 2 s each.

    python -m benchmarks.radio [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile

import numpy as np

C = 299_792_458.0
FS_HZ = 25_000.0
SNR_DB = 10.0
BLOCK_S = 0.1
#: azimuth, elevation (degrees) of the quick run; the full run takes :data:`N_RANDOM` directions
#: uniform on the sphere (seeded). Not an edge's direction (0, 0): on the 2-wavelength tetrahedron
#: every channel's phase is then the same, and twelve directions fit (section 14.5).
DIRECTIONS_DEG = ((30.0, 10.0), (250.0, -35.0), (130.0, 55.0), (200.0, 25.0))
N_RANDOM = 40


def random_directions(n: int, seed: int = 7) -> list[tuple[float, float]]:
    """n directions (azimuth, elevation in degrees) uniform on the sphere."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0.0, 360.0)), math.degrees(math.asin(rng.uniform(-1.0, 1.0)))) for _ in range(n)]

#: name -> (signal, centre Hz, offset Hz, edge m or None for 2 wavelengths, FM deviation Hz)
CASES = {
    "airfield_am_1m": ("am", 121.5e6, 2000.0, 1.0, 0.0),
    "am_2lambda": ("am", 121.5e6, 2000.0, None, 0.0),
    "nbfm_marine_1m": ("fm", 156.8e6, 1000.0, 1.0, 2500.0),
}
#: A whole-cycle error moves some channel's delay by at least one period; a right pick stays far
#: below half a period (10 dB, 0.1 s: about 1e-3 of a period), so this splits them.
_WRONG_CYCLES_DEG = 1.0


def _angle(e, u) -> float:
    from tetraloc.solver import direction_vector

    v = direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
    return math.acos(min(1.0, max(-1.0, float(np.dot(u, v)))))


def run_case(name: str, quick: bool = False, directions=None, duration_s: float | None = None,
             snr_db: float = SNR_DB) -> dict:
    """One case's row: errors, bound, whole-cycle counts."""
    from tetraloc import solver
    from tetraloc.pipelines.files import locate_file
    from tetraloc.pipelines.locate import LocateOptions
    from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio, write_sigmf

    kind, fc, off, edge, dev = CASES[name]
    f = fc + off
    if edge is None:
        edge = 2.0 * C / f
    g = solver.load_array(f"tetra:{edge!r}")
    dirs = directions if directions is not None else (DIRECTIONS_DEG if quick else random_directions(N_RANDOM))
    dur = duration_s if duration_s is not None else (0.6 if quick else 2.0)
    n = int(round(BLOCK_S * FS_HZ))
    sigma_phi = 1.0 / math.sqrt(2.0 * n * 10.0 ** (snr_db / 10.0))
    sigma_tau = sigma_phi / (2.0 * math.pi * f)
    e2, e2_all, stds, n_ok, n_blocks, wrong, amb, amb_wrong, tracked = [], [], [], 0, 0, 0, 0, 0, 0
    bounds, e2_std = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (az, el) in enumerate(dirs):
            u = np.asarray(solver.direction_vector(math.radians(az), math.radians(el)))
            em = Emitter(kind, off, math.radians(az), math.radians(el), deviation_hz=dev or 5000.0)
            cap = simulate_radio(g, em, center_hz=fc, fs_hz=FS_HZ, duration_s=dur, snr_db=snr_db, seed=1000 + k)
            path = os.path.join(tmp, f"{name}_{k}.sigmf-meta")
            write_sigmf(cap, path)
            o = LocateOptions(g, C, mode="continuous", block_s=BLOCK_S)
            ests = [e for e in locate_file(path, o) if e.samples[1] - e.samples[0] == n]
            bound = float(solver.angular_rms_bound(g, C * sigma_tau, u))
            for e in ests:
                n_blocks += 1
                if e.status != "ok":
                    continue
                n_ok += 1
                a = _angle(e, u)
                e2_all.append(a * a)
                bad = math.degrees(a) > _WRONG_CYCLES_DEG
                wrong += bad
                flagged = "cycle_ambiguous" in e.flags
                if flagged:
                    amb += 1
                    amb_wrong += bad
                tracked += "cycle_tracked" in e.flags
                if not bad:
                    e2.append(a * a)
                    bounds.append(bound * bound)
                if not (bad or flagged):  # a flagged pick's std covers its runner-up too
                    # the reported std as an angle: azimuth's scaled by cos(el), and elevation's
                    sa = math.radians(e.azimuth_std_deg or 0.0) * math.cos(math.radians(e.elevation_deg))
                    stds.append(sa * sa + math.radians(e.elevation_std_deg or 0.0) ** 2)
                    e2_std.append(a * a)
    rms = math.sqrt(np.mean(e2)) if e2 else float("nan")
    bnd = math.sqrt(np.mean(bounds)) if bounds else float("nan")
    return {"case": name, "signal": kind, "frequency_hz": f, "edge_m": edge, "edge_wavelengths": edge * f / C,
            "snr_db": snr_db, "block_s": BLOCK_S, "fs_hz": FS_HZ, "directions": len(dirs), "blocks": n_blocks,
            "located": n_ok, "rms_deg": math.degrees(rms), "bound_deg": math.degrees(bnd), "ratio": rms / bnd,
            "rms_all_deg": math.degrees(math.sqrt(np.mean(e2_all))) if e2_all else float("nan"),
            "wrong_cycles": wrong, "ambiguous": amb, "ambiguous_wrong": amb_wrong, "tracked": tracked,
            "rms_over_std": math.sqrt(np.mean(e2_std) / np.mean(stds)) if stds else float("nan")}


def run(quick: bool = False) -> dict:
    """Every case's row (module notes)."""
    return {"snr_db": SNR_DB, "block_s": BLOCK_S, "fs_hz": FS_HZ,
            "rows": [run_case(name, quick) for name in CASES]}


def table(res: dict) -> str:
    out = [f"radio carrier phase: {res['snr_db']:g} dB per channel over {res['fs_hz'] / 1e3:g} kHz, "
           f"{res['block_s']:g} s blocks; bound: sigma_phi^2 = 1 / (2 N SNR) per channel through the far-field bound",
           "case             edge/lambda  located  RMS deg   bound deg  ratio  RMS all deg  wrong cycles  "
           "ambiguous (wrong)  tracked  RMS/std"]
    for r in res["rows"]:
        out.append(f"{r['case']:16s} {r['edge_wavelengths']:10.2f}  {r['located']:3d}/{r['blocks']:<4d} "
                   f"{r['rms_deg']:8.4f}  {r['bound_deg']:9.4f}  {r['ratio']:5.2f}  {r['rms_all_deg']:11.3f}  "
                   f"{r['wrong_cycles']:5d}/{r['located']:<6d}  {r['ambiguous']:9d} ({r['ambiguous_wrong']})  "
                   f"{r['tracked']:7d}  {r['rms_over_std']:7.2f}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--case", choices=list(CASES), help="one case only")
    args = ap.parse_args(argv)
    if args.case:
        res = {"snr_db": SNR_DB, "block_s": BLOCK_S, "fs_hz": FS_HZ, "rows": [run_case(args.case, args.quick)]}
    else:
        res = run(args.quick)
    print(table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
