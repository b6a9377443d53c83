"""Continuous sources in reverberant rooms: an estimate for nearly every block, right,
and "no source" in a diffuse field with no source.

Scenes from benchmarks/rooms.py (pyroomacoustics shoeboxes, seeded; random array
position and rotation; white noise sources; sensor noise 20 dB below the direct
sound). Before the band stopped following the room's diffuse coherence these cells
located 0-55 % of their blocks.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

from tetraloc import solver
from tetraloc.pipelines.locate import BlockCore, LocateOptions

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import rooms  # noqa: E402

#: Issue targets: >= 95 % of the blocks that hold the source located (cells with DRR >= -10 dB);
#: <= 1 % of a diffuse field's blocks taken for a source.
MIN_AVAILABILITY = 0.95
MAX_FALSE_ALARMS = 0.01
#: A far-field solve of a source 2 m away carries the plane wave's curvature bias (up to
#: ~0.6 deg on these arrays) on top of the reverberation's error.
MAX_MEDIAN_DEG = 1.0


def _located(x, g, fs):
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous"), fs, x.shape[1], "continuous")
    return core.feed(x) + core.flush()


@pytest.mark.parametrize("seed, rt60_s, edge_m, dist_m", [(3, 0.8, 0.1, 2.0), (4, 0.8, 0.05, 2.0),
                                                          (3, 0.4, 0.2, 2.0)])
def test_reverberant_room_every_block_answers_and_right(seed, rt60_s, edge_m, dist_m):
    sc = rooms.scene(seed, rt60_s, edge_m, dist_m, "white", duration_s=1.0)
    est = _located(sc.x, sc.geometry, sc.fs)
    held = [e for e, h in zip(est, sc.holds, strict=False) if h]
    ok = [e for e in held if e.status == "ok"]
    assert len(ok) >= MIN_AVAILABILITY * len(held), (
        f"DRR {sc.drr_db:.1f} dB: {len(ok)} of {len(held)} blocks located; "
        f"{[e.reason for e in held if e.status != 'ok'][:3]}")
    u0 = solver.direction_vector(math.radians(sc.azimuth_deg), math.radians(sc.elevation_deg))
    err = [math.degrees(math.acos(min(1.0, float(u0 @ solver.direction_vector(
        math.radians(e.azimuth_deg), math.radians(e.elevation_deg)))))) for e in ok]
    assert np.median(err) < MAX_MEDIAN_DEG, f"DRR {sc.drr_db:.1f} dB: median error {np.median(err):.2f} deg"


@pytest.mark.parametrize("edge_m", [0.05, 0.1, 0.2])
@pytest.mark.parametrize("spectrum", ["white", "pink"])
def test_diffuse_noise_without_a_source_is_no_source(edge_m, spectrum):
    n_blocks = n_false = 0
    for seed in range(3):
        x, g = rooms.diffuse_noise(seed, edge_m, spectrum=spectrum, duration_s=2.0)
        est = _located(x, g, rooms.FS)
        n_blocks += len(est)
        n_false += sum(e.status == "ok" for e in est)
    assert n_false <= MAX_FALSE_ALARMS * n_blocks, f"{n_false} of {n_blocks} blocks of a diffuse field located"
