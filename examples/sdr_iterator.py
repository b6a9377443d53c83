"""Feed tetraloc from an SDR-like reader: any iterator of complex blocks goes to ``locate_blocks``.

A real four-channel coherent receiver's library hands out blocks of IQ samples, often of
varying length; here a generator plays that part with a simulated FM emitter
(``simulate_radio``) that moves from one bearing to another halfway through. Replace
``sdr_reader`` by your library's read loop (shape (n, 4), complex) and keep the rest.

Run:  python examples/sdr_iterator.py
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

import tetraloc
from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio

FS_HZ = 250e3  # complex samples per second
CENTER_HZ = 125e6  # the receiver's tuning
ARRAY = tetraloc.regular_tetrahedron(1.0)  # 1 m edge: under half a wavelength at 125 MHz


def sdr_reader(seconds_per_bearing: float = 0.3) -> Iterator[np.ndarray]:
    """Blocks of (n, 4) complex IQ, n varying like a USB transfer's, from an emitter at two bearings."""
    rng = np.random.default_rng(7)
    for k, azimuth_deg in enumerate((30.0, 75.0)):
        emitter = Emitter("fm", 12e3, math.radians(azimuth_deg), math.radians(15.0), deviation_hz=3000.0)
        cap = simulate_radio(ARRAY, emitter, center_hz=CENTER_HZ, fs_hz=FS_HZ, duration_s=seconds_per_bearing,
                             snr_db=20.0, seed=k)
        x = cap.samples.astype(np.complex64)  # what a receiver delivers
        i = 0
        while i < x.shape[0]:
            n = int(rng.integers(2000, 20000))
            yield x[i:i + n]
            i += n


def main() -> None:
    options = tetraloc.LocateOptions(ARRAY, speed_m_s=299_792_458.0, mode="continuous", block_s=0.1)
    print(f"{'time_s':>7} {'azimuth_deg':>11} {'elevation_deg':>13}  flags")
    for e in tetraloc.locate_blocks(sdr_reader(), options, FS_HZ, center_hz=CENTER_HZ):
        if e.status == "ok":
            print(f"{e.time_s:7.2f} {e.azimuth_deg:11.2f} {e.elevation_deg:13.2f}  {','.join(e.flags)}")
        else:
            print(f"{e.time_s:7.2f} {'-':>11} {'-':>13}  {e.status}: {e.reason}")


if __name__ == "__main__":
    main()
