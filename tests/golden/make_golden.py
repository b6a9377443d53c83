"""Make the golden captures and the ``tetraloc locate --json`` output they must keep giving.

Run once, with the code whose estimates are the reference::

    python tests/golden/make_golden.py

It writes ``tests/golden/captures/*`` once (short simulated captures, each beside the
``tetraloc synth`` command that made it, some post-processed: a dead channel,
non-finite samples, clipping, an 8-channel file) and ``tests/golden/cases.json``:
per case, the capture, the ``locate`` options and the JSON lines they gave.
``tests/test_golden.py`` runs the same options on the same files and requires the
same lines to round-off. Re-run it only when a change of estimates is intended, and
say so in the commit.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import soundfile as sf

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
CAP = HERE / "captures"

#: (name, synth arguments) -- every capture is short so that the test stays fast.
SYNTH = {
    "noise_far": "--array tetra:0.1 --speed-m-s 343 --azimuth-deg 123 --elevation-deg 25 --signal noise "
                 "--snr-db 15 --duration-s 0.5 --seed 11",
    "noise_near": "--array tetra:0.2 --speed-m-s 343 --azimuth-deg 300 --elevation-deg -10 --range-m 1.5 "
                  "--signal noise --snr-db 25 --duration-s 0.4 --seed 12",
    "noise_planes": "--array tetra:0.1 --speed-m-s 343 --azimuth-deg 200 --elevation-deg 5 --range-m 3 "
                    "--signal noise --band-hz 300 8000 --snr-db 20 --duration-s 0.4 --seed 13 "
                    "--surface-m 1.2 --floor-m 1.0 --floor-coef 0.7",
    "chirp_air": "--array tetra:0.2 --speed-m-s 343 --azimuth-deg 75 --elevation-deg 30 --range-m 4 "
                 "--signal chirp --f0-hz 2000 --f1-hz 12000 --pulse-s 0.005 --period-s 0.2 --snr-db 25 "
                 "--duration-s 0.65 --seed 14 --floor-m 1.0",
    "pinger_deep": "--array tetra:0.05 --speed-m-s 1482 --azimuth-deg 250 --elevation-deg -20 --range-m 50 "
                   "--signal ping --f0-hz 30000 --pulse-s 0.004 --period-s 0.1 --first-s 0.01 --snr-db 25 "
                   "--fs 192000 --duration-s 0.62 --seed 15 --surface-m 3",
    "pinger_wide": "--array tetra:0.1 --speed-m-s 1482 --azimuth-deg 10 --elevation-deg 40 --range-m 20 "
                   "--signal ping --f0-hz 37500 --pulse-s 0.006 --period-s 0.12 --first-s 0.02 --snr-db 30 "
                   "--fs 192000 --duration-s 0.3 --seed 16 --position-error-m 0.0005",
    "noise_errors": "--array tetra:0.1 --speed-m-s 343 --azimuth-deg 45 --elevation-deg -30 --signal noise "
                    "--snr-db 10 --duration-s 0.4 --seed 17 --gain-error-db 1 --delay-error-s 2e-6",
    "noise_lowsnr": "--array tetra:0.1 --speed-m-s 343 --azimuth-deg 160 --elevation-deg 60 --signal noise "
                    "--snr-db -3 --duration-s 0.4 --seed 18",
}

#: (case name, capture file, locate arguments).
CASES = [
    ("bundled_noise_air", "data/noise_air.flac", "--array tetra:0.1 --speed-m-s 343"),
    ("bundled_pinger_water", "data/pinger_water.flac", "--array tetra:0.05 --speed-m-s 1482"),
    ("bundled_near_exact", "data/near_source.flac", "--array tetra:0.5 --speed-m-s 343 --method exact"),
    ("bundled_near_simplex", "data/near_source.flac", "--array tetra:0.5 --speed-m-s 343 --method simplex"),
    ("noise_far_auto", "noise_far.flac", "--array tetra:0.1 --speed-m-s 343"),
    ("noise_far_phat_band", "noise_far.flac",
     "--array tetra:0.1 --speed-m-s 343 --mode continuous --weighting phat --band 200:15000 --block-s 0.05"),
    ("noise_far_hard_limiter", "noise_far.flac",
     "--array tetra:0.1 --speed-m-s 343 --mode continuous --limiter hard"),
    ("noise_near_exact", "noise_near.flac", "--array tetra:0.2 --speed-m-s 343 --method exact"),
    ("noise_near_exact_maxrange", "noise_near.flac",
     "--array tetra:0.2 --speed-m-s 343 --method exact --max-range-m 10 --min-range-m 0.3"),
    ("noise_planes_soft_limiter", "noise_planes.flac",
     "--array tetra:0.1 --speed-m-s 343 --limiter soft --weighting roth"),
    ("noise_planes_ht", "noise_planes.flac", "--array tetra:0.1 --speed-m-s 343 --weighting ht --block-s 0.2"),
    ("chirp_air_ping", "chirp_air.flac", "--array tetra:0.2 --speed-m-s 343 --mode ping --method exact"),
    ("chirp_air_auto", "chirp_air.flac", "--array tetra:0.2 --speed-m-s 343"),
    ("chirp_air_continuous", "chirp_air.flac", "--array tetra:0.2 --speed-m-s 343 --mode continuous"),
    ("pinger_deep_auto", "pinger_deep.flac", "--array tetra:0.05 --speed-m-s 1482"),
    ("pinger_deep_given", "pinger_deep.flac",
     "--array tetra:0.05 --speed-m-s 1482 --mode ping --period-s 0.1 --carrier-hz 30000 --method simplex"),
    ("pinger_deep_broadband", "pinger_deep.flac",
     "--array tetra:0.05 --speed-m-s 1482 --mode ping --carrier-hz 0 --edge-window-s 0.0005"),
    ("pinger_wide_exact", "pinger_wide.flac", "--array tetra:0.1 --speed-m-s 1482 --method exact"),
    ("pinger_wide_limiter", "pinger_wide.flac", "--array tetra:0.1 --speed-m-s 1482 --limiter hard"),
    ("noise_errors", "noise_errors.flac", "--array tetra:0.1 --speed-m-s 343"),
    ("noise_lowsnr", "noise_lowsnr.flac", "--array tetra:0.1 --speed-m-s 343"),
    ("degraded_dead_c", "degraded_dead_c.flac", "--array tetra:0.1 --speed-m-s 343 --mode continuous"),
    ("degraded_dead_c_up", "degraded_dead_c.flac",
     "--array tetra:0.1 --speed-m-s 343 --mode continuous --height-sign 1"),
    ("degraded_pinger", "degraded_pinger.flac", "--array tetra:0.05 --speed-m-s 1482 --height-sign -1"),
    ("three_channels", "three_channels.flac", "--array tetra:0.1 --speed-m-s 343 --mode continuous"),
    ("health_nonfinite_clip", "health.wav", "--array tetra:0.1 --speed-m-s 343 --mode continuous"),
    ("eight_channels_map", "eight_channels.wav", "--array eight_channels_array.json --speed-m-s 343"),
    ("speed_wrong", "noise_far.flac", "--array tetra:0.1 --speed-m-s 300"),
]


def _synth(name: str, args: str) -> None:
    out = CAP / f"{name}.flac"
    cmd = [sys.executable, "-m", "tetraloc", "synth", str(out), *shlex.split(args), "--subtype", "PCM_16"]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def _derived() -> None:
    """Captures post-processed from the simulated ones (health, channel maps)."""
    x, fs = sf.read(CAP / "noise_far.flac", always_2d=True)
    y = x.copy()
    y[:, 2] = 0.0  # sensor c dead: the degraded three-sensor mode
    sf.write(CAP / "degraded_dead_c.flac", y, fs, subtype="PCM_16")
    sf.write(CAP / "three_channels.flac", x[:, [0, 1, 3, 2]][:, :3], fs, subtype="PCM_16")
    p, fsp = sf.read(CAP / "pinger_deep.flac", always_2d=True)
    p = p.copy()
    p[:, 1] *= 1e-9  # sensor b dead
    sf.write(CAP / "degraded_pinger.flac", p, fsp, subtype="PCM_16")
    h = x.astype(np.float32)
    n = h.shape[0]
    h[n // 5: n // 5 + 10, 1] = np.nan  # one block with non-finite samples
    h[int(0.6 * n):, 3] = np.clip(h[int(0.6 * n):, 3] * 40.0, -1.0, 1.0)  # clipping on d from 60 %
    h[int(0.8 * n):, 0] = 0.0  # a dead channel a at the end
    sf.write(CAP / "health.wav", h, fs, subtype="FLOAT")
    # eight channels, the sensors on 5, 2, 7, 0 and noise elsewhere
    rng = np.random.default_rng(5)
    e = 0.01 * rng.standard_normal((n, 8))
    for k, c in enumerate((5, 2, 7, 0)):
        e[:, c] = x[:, k]
    sf.write(CAP / "eight_channels.wav", e, fs, subtype="PCM_16")
    edge = 0.1
    r = np.sqrt(6) / 4 * edge
    pos = [[0, 2 * np.sqrt(2) * r / 3, -r / 3], [np.sqrt(6) * r / 3, -np.sqrt(2) * r / 3, -r / 3],
           [-np.sqrt(6) * r / 3, -np.sqrt(2) * r / 3, -r / 3], [0, 0, r]]
    (CAP / "eight_channels_array.json").write_text(json.dumps({"positions_m": pos, "channels": [5, 2, 7, 0]}))


def _locate(capture: str, args: str) -> list[dict]:
    path = capture if capture.startswith("data/") else str(CAP / capture)
    argv = shlex.split(args)
    for i, a in enumerate(argv):
        if a == "--array" and argv[i + 1].endswith(".json"):
            argv[i + 1] = str(CAP / argv[i + 1])
    cmd = [sys.executable, "-m", "tetraloc", "locate", path, *argv, "--json", "--no-progress"]
    r = subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, text=True)
    return [json.loads(line) for line in r.stdout.splitlines() if line.strip()]


def main() -> None:
    CAP.mkdir(parents=True, exist_ok=True)
    if not all((CAP / f"{name}.flac").exists() for name in SYNTH):  # the captures are kept once made
        for name, args in SYNTH.items():
            _synth(name, args)
        _derived()
    cases = []
    for name, capture, args in CASES:
        rows = _locate(capture, args)
        ok = sum(r["status"] == "ok" for r in rows)
        print(f"{name:28s} {len(rows):3d} rows, {ok:3d} ok", flush=True)
        cases.append({"name": name, "capture": capture, "args": args, "rows": rows})
    synth = {k: v for k, v in SYNTH.items()}
    (HERE / "cases.json").write_text(json.dumps({"synth": synth, "cases": cases}, indent=None) + "\n")
    size = sum(os.path.getsize(p) for p in CAP.iterdir())
    print(f"captures: {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
