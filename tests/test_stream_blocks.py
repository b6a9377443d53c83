"""locate_blocks: any iterable of real or complex blocks through the block core, the same estimates as
locate_file on the same samples, clear errors for bad blocks, and the runnable SDR example."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

import tetraloc
from tetraloc.pipelines import LocateError, LocateOptions, locate_blocks, locate_file, open_sigmf
from tetraloc.pipelines.simulate import BandNoise, Ping, simulate_capture
from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio, write_sigmf
from tetraloc.solver import regular_tetrahedron

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cuts(x, seed):
    """``x`` in blocks of random, varying lengths (some empty)."""
    rng = np.random.default_rng(seed)
    i = 0
    while i < x.shape[0]:
        n = int(rng.choice([0, 1, 17, 333, 4000, 12345]))
        yield x[i:i + n]
        i += n


@pytest.mark.parametrize("mode", ["continuous", "auto"])
def test_sound_samples_give_the_same_estimates_as_the_file(tmp_path, mode):
    g = regular_tetrahedron(0.5)
    cap = simulate_capture(g, 343.0, BandNoise(300.0, 7000.0), fs_hz=16000.0, duration_s=1.0, snr_db=20.0,
                           azimuth=math.radians(70.0), elevation=math.radians(10.0), seed=2)
    path = str(tmp_path / "x.wav")
    sf.write(path, 0.5 * cap.samples / np.max(np.abs(cap.samples)), 16000, subtype="FLOAT")
    opts = LocateOptions(geometry=g, speed_m_s=343.0, mode=mode)
    want = [e.to_dict() for e in locate_file(path, opts, read_block_s=0.3)]
    x, fs = sf.read(path, dtype="float64", always_2d=True)
    summary: dict = {}
    got = [e.to_dict() for e in locate_blocks(_cuts(x, 1), opts, fs, summary=summary)]
    assert want and got == want
    assert sum(e["status"] == "ok" for e in got) >= len(got) - 1
    assert summary["frames_read"] == x.shape[0] and summary["estimates"] == len(got)


@pytest.mark.parametrize("mode", ["ping", "auto"])
def test_pings_in_blocks_of_any_length_give_the_same_estimates_as_the_file(tmp_path, mode):
    """The pulse detector's envelope is summed as the samples arrive: the cuts must not show."""
    g = regular_tetrahedron(0.05)
    cap = simulate_capture(g, 1482.0, Ping(0.004, 0.1, 0.013, f0_hz=37_500.0), fs_hz=192_000.0, duration_s=0.7,
                           snr_db=20.0, azimuth=math.radians(60.0), elevation=math.radians(-5.0), seed=3)
    path = str(tmp_path / "p.wav")
    sf.write(path, 0.5 * cap.samples / np.max(np.abs(cap.samples)), 192_000, subtype="FLOAT")
    opts = LocateOptions(geometry=g, speed_m_s=1482.0, mode=mode)
    want = [e.to_dict() for e in locate_file(path, opts)]
    x, fs = sf.read(path, dtype="float64", always_2d=True)
    got = [e.to_dict() for e in locate_blocks(_cuts(x, 3), opts, fs)]
    assert got == want and sum(e["status"] == "ok" for e in want) >= 6
    assert all(e["kind"] == "ping" for e in want)


def test_complex_blocks_give_the_same_estimates_as_the_sigmf_file(tmp_path):
    cap = simulate_radio("tetra:1", Emitter("fm", 10e3, math.radians(40.0), math.radians(20.0)), center_hz=125e6,
                         fs_hz=250e3, duration_s=0.3, snr_db=20.0, seed=1)
    write_sigmf(cap, tmp_path / "x.sigmf-meta")
    opts = LocateOptions(geometry=regular_tetrahedron(1.0), speed_m_s=299_792_458.0)
    want = [e.to_dict() for e in locate_file(tmp_path / "x.sigmf-meta", opts)]
    with open_sigmf(tmp_path / "x.sigmf-meta") as f:
        x = f.read(f.frames)
    got = [e.to_dict() for e in locate_blocks(_cuts(x, 2), opts, 250e3, center_hz=125e6)]
    assert want and got == want
    assert all("carrier_phase" in e["flags"] for e in got)


def _blocks(*items):
    yield from items


@pytest.mark.parametrize("blocks, n_channels, text", [
    ((np.zeros((10, 4)), np.zeros((10, 3))), None, "block 1 has 3 channel(s) (shape (10, 3)); expected 4 like the "
                                                   "first block"),
    ((np.zeros((10, 4)), np.zeros(10)), None, "block 1 has shape (10,) and dtype float64; each block must be a 2-D"),
    ((np.zeros((10, 4)), np.array([["a"] * 4])), None, "block 1 has shape (1, 4) and dtype <U1"),
    ((np.zeros((10, 4)), np.zeros((10, 4), complex)), None, "block 1 is complex (complex128) but the first block "
                                                            "was real"),
    ((np.zeros((10, 5)),), 4, "block 0 has 5 channel(s) (shape (10, 5)); expected 4 like n_channels"),
])
def test_a_bad_block_says_which_and_what_was_expected(blocks, n_channels, text):
    opts = LocateOptions(geometry=regular_tetrahedron(0.5), speed_m_s=343.0, mode="continuous")
    with pytest.raises(LocateError) as exc:
        list(locate_blocks(_blocks(*blocks), opts, 16000.0, n_channels=n_channels))
    assert text in str(exc.value)


def test_ping_mode_refuses_complex_blocks_and_too_few_channels_are_refused():
    g = regular_tetrahedron(0.5)
    with pytest.raises(LocateError, match="ping mode takes real samples"):
        list(locate_blocks([np.zeros((10, 4), complex)], LocateOptions(g, speed_m_s=343.0, mode="ping"), 1e5))
    with pytest.raises(LocateError, match="capture has 2 channel"):
        list(locate_blocks([np.zeros((10, 2))], LocateOptions(g, speed_m_s=343.0, mode="continuous"), 1e5))
    with pytest.raises(LocateError, match="fs_hz must be a positive"):
        list(locate_blocks([], LocateOptions(g, speed_m_s=343.0), 0.0))
    assert list(locate_blocks([], LocateOptions(g, speed_m_s=343.0), 1e4)) == []


def test_top_level_api():
    assert tetraloc.locate_blocks is locate_blocks
    assert "locate_blocks" in tetraloc.__all__ and "open_sigmf" in tetraloc.pipelines.__all__


def test_the_sdr_example_runs(tmp_path):
    r = subprocess.run([sys.executable, "-P", os.path.join(ROOT, "examples", "sdr_iterator.py")], capture_output=True,
                       text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.splitlines()[1:]]
    az = [float(row[1]) for row in rows]
    assert len(az) == 6 and all(abs(a - 30.0) < 1.0 for a in az[:3]) and all(abs(a - 75.0) < 1.0 for a in az[3:]), \
        r.stdout
