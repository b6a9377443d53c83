"""The room test bench itself (benchmarks/rooms.py): DRR, block masks, diffuse field, the GCC-PHAT peer, a scene.

benchmarks/rooms.py is imported from its folder (as benchmarks/peers.py imports
tests/test_locate_room.py); it needs pyroomacoustics (a test dependency).
"""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import rooms  # noqa: E402

FS = rooms.FS


def test_drr_of_a_pure_delta_is_infinite():
    h = np.zeros(4800)
    h[300] = 1.0
    assert rooms.drr_db(h, 300, FS) == math.inf


def test_drr_of_a_known_direct_and_tail():
    h = np.zeros(9600)
    h[500] = 1.0  # direct energy 1
    tail = np.exp(-np.arange(3000) / 800.0) * np.random.default_rng(0).standard_normal(3000)
    h[700:3700] = tail  # starts 200 samples (4.2 ms) after the direct arrival: outside +-1 ms
    expected = 10 * math.log10(1.0 / float(np.sum(tail ** 2)))
    assert rooms.drr_db(h, 500, FS) == pytest.approx(expected, abs=1e-9)
    # several responses: the ratio of the summed energies
    assert rooms.drr_db([h, h], [500, 500], FS) == pytest.approx(expected, abs=1e-9)


def test_voiced_and_holds_masks():
    n = int(0.1 * FS)
    levels_db = [0.0, -10.0, -25.0, -40.0, -200.0]
    rng = np.random.default_rng(1)
    x = np.concatenate([10 ** (d / 20) * rng.standard_normal(n) for d in levels_db])
    x[-n:] = 0.0
    holds, voiced = rooms.block_masks(x, FS)
    assert voiced.tolist() == [True, True, False, False, False]
    assert holds.tolist() == [True, True, True, False, False]
    # a delay shifts the blocks
    holds_d, _ = rooms.block_masks(x, FS, delay_n=n)
    assert holds_d.tolist() == [False, True, True, True, False]


def test_diffuse_noise_has_the_spherical_coherence():
    from scipy import signal as ss

    x, g = rooms.diffuse_noise(3, 0.1, FS, duration_s=4.0, spectrum="white", snr_db=60.0)
    p = g.centred_m
    for i, j in ((0, 1), (1, 3)):
        f, pxy = ss.csd(x[:, i], x[:, j], fs=FS, nperseg=256)
        _, pxx = ss.welch(x[:, i], fs=FS, nperseg=256)
        _, pyy = ss.welch(x[:, j], fs=FS, nperseg=256)
        coh = np.real(pxy) / np.sqrt(pxx * pyy)
        d = np.linalg.norm(p[i] - p[j])
        want = np.sinc(2 * f * d / rooms.C)
        band = (f > 100) & (f < 20_000)
        assert np.max(np.abs(coh[band] - want[band])) < 0.08, (i, j)
        assert np.mean(np.abs(coh[band] - want[band])) < 0.03, (i, j)


def test_gcc_phat_ls_on_a_free_field_capture():
    from tetraloc import solver

    g = solver.regular_tetrahedron(0.1)
    rng = np.random.default_rng(4)
    n = int(0.1 * FS)
    s = rng.standard_normal(n + 2000)
    f = np.fft.rfftfreq(s.size, 1 / FS)
    S = np.fft.rfft(s)
    for az, el in ((30.0, 10.0), (200.0, -40.0), (300.0, 65.0)):
        u = solver.direction_vector(math.radians(az), math.radians(el))
        t = -(g.centred_m @ u) / rooms.C  # plane wave from direction u
        x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * tk), s.size) for tk in t], axis=1)[1000:1000 + n]
        x += 1e-3 * rng.standard_normal(x.shape)
        a, e = rooms.gcc_phat_ls(x, g.centred_m, FS)
        assert rooms.angle_deg(a, e, az, el) < 0.5, (az, el, a, e)


def test_small_room_scene_end_to_end():
    sc = rooms.scene(7, rt60_s=0.2, edge_m=0.1, dist_m=1.0, source="white", duration_s=1.0)
    assert sc.x.shape == (FS, 4) and np.all(np.isfinite(sc.x))
    assert sc.holds.all() and sc.voiced.all()
    assert -10.0 < sc.drr_db < 20.0
    # the source is where the scene says: straight-through GCC-PHAT on a block finds it
    a, e = rooms.gcc_phat_ls(sc.x[:4800], sc.geometry.centred_m, FS)
    assert rooms.angle_deg(a, e, sc.azimuth_deg, sc.elevation_deg) < 10.0
    r = rooms.evaluate(sc, peer_blocks=1, modes=("auto",))
    t = r["tetraloc"]["auto"]
    assert r["n_eval"] == 10 and 0 <= t["n_located"] <= 10
    assert set(r["peers"]) == set(rooms.PEERS) and all(len(v["errors"]) == 1 for v in r["peers"].values())
    row = rooms.summarise([r], speech=False)
    assert row["n_blocks"] == 10 and 0.0 <= row["auto"]["availability"] <= 1.0


def test_chance_failure_of_an_exact_std_matches_its_closed_form():
    """Two scenes a cell, one shared error per scene and angle: RMS z^2 is chi2(2) / 2 per angle, in
    [0.25, 4] with probability e^-0.25 - e^-4 for each of the two angles."""
    p_one = math.exp(-0.25) - math.exp(-4.0)
    assert abs(rooms.chance_failure(2, draws=100_000) - (1.0 - p_one**2)) < 0.01
    assert rooms.chance_failure(10, draws=100_000) < 0.05


def test_std_honesty_table_of_one_cell():
    lines = []
    out = rooms.std_honesty(1, kinds=("white",), cells=[(0.2, 0.1, 2.0)], duration_s=1.0, log=lines.append)
    (row,) = out["tables"]["white"]
    assert row["n_located"] >= 5 and math.isfinite(row["rms_z_az"]) and math.isfinite(row["drr_db"])
    assert row["honest"] == (0.5 <= row["rms_z_az"] <= 2 and 0.5 <= row["rms_z_el"] <= 2)
    assert any("honest in" in s for s in lines)
    g = out["gross"]["white"]
    assert g["located"] == row["n_located"] and 0 <= g["gross_within_std"] <= g["gross"] <= g["located"]
    assert any("deg off" in s and "confidently wrong" in s for s in lines)
