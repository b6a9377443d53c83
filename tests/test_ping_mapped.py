"""Ping mode on a memory-mapped WAV (``FileWindow``: frames converted only where they are taken)
gives what the float64 buffer gives: the envelope blocks and the samples to the bit, and
``locate_file``'s estimates, summary and progress equal to the plain path's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import soundfile as sf
from dsp_signals import C_WATER, pinger_capture, random_directions, tetra_positions

from tetraloc import dsp, solver
from tetraloc.pipelines import locate_file
from tetraloc.pipelines.core import block as core_block
from tetraloc.pipelines.core import buffer as core_buffer
from tetraloc.pipelines.locate import LocateOptions
from tetraloc.pipelines.wavfile import convert, open_wav

FS = 192_000.0
POS = tetra_positions(0.05)


def _pinger_wav(path, subtype="PCM_24", n_pings=3, seed=0):
    u = random_directions(1, seed=seed)[0]
    x, _ = pinger_capture(POS, u, C_WATER, FS, snr_db=20.0, seed=seed)
    n = int(FS)  # one ping a second: the capture's ping placed in silence-plus-noise seconds
    rng = np.random.default_rng(seed)
    y = 1e-3 * rng.standard_normal((n * n_pings, 4))
    for k in range(n_pings):
        y[k * n + 1000:k * n + 1000 + x.shape[0]] += x
    sf.write(path, 0.5 * y / np.max(np.abs(y)), int(FS), subtype=subtype)
    return path


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


@pytest.mark.parametrize("subtype", ["PCM_16", "PCM_24", "PCM_32", "FLOAT"])
def test_window_energy_and_samples_are_the_buffers(tmp_path, monkeypatch, subtype):
    p = tmp_path / "a.wav"
    rng = np.random.default_rng(3)
    x = 0.3 * rng.standard_normal((5000, 4))
    if subtype == "FLOAT":
        x[777, 2] = np.nan  # a non-finite sample goes the kernel's slow path in both
        x[2500, 0] = np.inf
    sf.write(p, x, 48_000, subtype=subtype)
    monkeypatch.setattr(core_buffer, "_SCAN_ROWS", 300)  # many pieces, not multiples of the block
    with open_wav(p) as r:
        full = convert(r.raw())
        w = core_buffer.FileWindow(r, convert)
        w.feed_reserved(4000)
        for a, b, L in [(0, 4000, 12), (36, 3999, 12), (0, 4000, 7), (12, 36, 12), (12, 20, 12), (0, 9000, 1)]:
            ref = dsp.block_energy(full[a:min(b, 4000)], L)
            assert _same(w.block_energy(a, b, L), ref), (a, b, L)
        assert _same(w.take(10, 20), full[10:20])
        w.trim(1000)
        assert w.start == 1000
        assert _same(w.take(0, 1010), full[1000:1010])  # clipped to what is kept, like SampleBuffer
        assert _same(w.take(3990, 4500), full[3990:4000])
        w.feed_reserved(10**6)
        assert w.n_fed == 5000


@pytest.mark.parametrize("subtype", ["PCM_24", "PCM_16"])
def test_locate_file_mapped_equals_the_buffer_path(tmp_path, monkeypatch, subtype):
    p = _pinger_wav(tmp_path / "p.wav", subtype)
    o = LocateOptions(geometry=solver.load_array("tetra:0.05"), speed_m_s=C_WATER, mode="ping")

    def run(block_s):
        prog, summ = [], {}
        ests = list(locate_file(p, o, read_block_s=block_s, progress=lambda a, b: prog.append((a, b)), summary=summ))
        return [dataclasses.asdict(e) for e in ests], prog, summ

    calls = []
    real = core_block.BlockCore.read_from
    monkeypatch.setattr(core_block.BlockCore, "read_from",
                        lambda self, r, c: calls.append(real(self, r, c)) or calls[-1])
    mapped = [run(s) for s in (1.0, 0.37)]
    assert calls == [True, True]  # the mapped path was taken
    monkeypatch.setattr(core_block.BlockCore, "read_from", lambda self, r, c: False)
    plain = [run(s) for s in (1.0, 0.37)]
    for (em, pm, sm), (ep, pp, sp) in zip(mapped, plain, strict=True):
        assert len(em) == 3 and sum(e["status"] == "ok" for e in em) == 3
        assert pm == pp and sm == sp
        for a, b in zip(em, ep, strict=True):
            assert a.keys() == b.keys()
            for k in a:
                assert _same(a[k], b[k]) if isinstance(a[k], float | np.ndarray) else a[k] == b[k], k


def test_mapped_only_in_ping_mode_with_the_sensors_in_order(tmp_path):
    p = _pinger_wav(tmp_path / "p.wav", n_pings=1)
    g = solver.load_array("tetra:0.05")

    def core(mode, n_channels=4):
        return core_block.BlockCore(LocateOptions(geometry=g, speed_m_s=C_WATER, mode=mode), FS, n_channels, mode)

    with open_wav(p) as r:
        assert core("ping").read_from(r, convert)
        assert not core("continuous").read_from(r, convert)
        fed = core("ping")
        fed.feed(np.zeros((10, 4)))
        assert not fed.read_from(r, convert)  # samples already in its buffer
        assert not core("ping", 5).read_from(r, convert)  # a capture channel that is no sensor: copied as before
