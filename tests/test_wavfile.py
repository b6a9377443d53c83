"""The memory-mapped WAV reader against soundfile: the same frames and the same values to the bit.

Every fast subtype with 1-8 channels, reads of every size across the end (with and without
``out=``), seeks, odd and zero lengths, chunks before and after the data (odd sizes with their
pad byte), the EXTENSIBLE header, a data chunk cut short, corrupt headers and the formats that
stay with soundfile; raw samples and ``convert``; a Hypothesis property over built files; and
``locate_file`` on a PCM_24 capture, estimate for estimate, with either reader.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from tetraloc import solver
from tetraloc.pipelines import _wavkernels, files, wavfile
from tetraloc.pipelines.locate import LocateError, LocateOptions
from tetraloc.pipelines.simulate import BandNoise, Ping, simulate_capture
from tetraloc.pipelines.wavfile import WavReader, convert, open_wav

SUBTYPES = ("PCM_16", "PCM_24", "PCM_32", "FLOAT", "DOUBLE")
#: Bits per sample and format tag of each subtype.
BITS = {"PCM_16": (16, 1), "PCM_24": (24, 1), "PCM_32": (32, 1), "FLOAT": (32, 3), "DOUBLE": (64, 3)}
GUID_TAIL = bytes.fromhex("000000001000800000aa00389b71")


def _signal(n, ch, seed=0):
    """Samples in [-1, 1) with full-scale ends, so every bit of every subtype is exercised."""
    x = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, ch))
    if n:
        x[0, 0], x[-1, -1] = -1.0, 1.0 - 2.0**-31
    return x


# -- a WAV file built byte by byte -------------------------------------------------------------------
def _stored(x, subtype):
    """The data chunk's bytes of samples x (n, ch) in subtype, and the ints / floats stored."""
    if subtype in ("FLOAT", "DOUBLE"):
        v = x.astype("<f4" if subtype == "FLOAT" else "<f8")
        return v.tobytes(), v.astype(np.float64)
    bits = BITS[subtype][0]
    v = np.clip(np.round(x * 2.0 ** (bits - 1)), -(2 ** (bits - 1)), 2 ** (bits - 1) - 1).astype(np.int64)
    if subtype == "PCM_24":
        b = (v & 0xFFFFFF).astype("<u4").view(np.uint8).reshape(-1, 4)[:, :3]
        return b.tobytes(), v / 2.0**23
    return v.astype("<i2" if bits == 16 else "<i4").tobytes(), v / 2.0 ** (bits - 1)


def _chunk(tag, body, pad=True):
    return tag + struct.pack("<I", len(body)) + body + (b"\0" if pad and len(body) % 2 else b"")


def _fmt(subtype, ch, fs, extensible=False, valid=None):
    bits, tag = BITS[subtype]
    align = ch * bits // 8
    body = struct.pack("<HHIIHH", 0xFFFE if extensible else tag, ch, fs, fs * align, align, bits)
    if extensible:
        body += struct.pack("<HHI", 22, bits if valid is None else valid, 0) + struct.pack("<H", tag) + GUID_TAIL
    return _chunk(b"fmt ", body)


def _wav(path, chunks, riff_size=None):
    body = b"WAVE" + b"".join(chunks)
    path.write_bytes(b"RIFF" + struct.pack("<I", len(body) if riff_size is None else riff_size) + body)
    return str(path)


# -- the reference: soundfile ------------------------------------------------------------------------
def _same_as_soundfile(path, dtype="float64"):
    """open_wav(path) reads what soundfile reads: header figures and every value."""
    r = open_wav(path)
    assert r is not None, f"{path}: not read by the fast reader"
    with r, sf.SoundFile(path) as g:
        assert (r.samplerate, r.channels, r.frames, r.format, r.subtype) == (
            g.samplerate, g.channels, g.frames, g.format, g.subtype)
        a, b = r.read(dtype=dtype, always_2d=True), g.read(dtype=dtype, always_2d=True)
    assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), (
        f"{path}: {np.count_nonzero(a != b)} values differ" if a.shape == b.shape else f"{a.shape} != {b.shape}")
    return a


@pytest.mark.parametrize("subtype", SUBTYPES)
@pytest.mark.parametrize("ch", range(1, 9))
def test_every_subtype_and_channel_count_equals_soundfile(tmp_path, subtype, ch):
    p = str(tmp_path / "x.wav")
    sf.write(p, _signal(37 + ch, ch, seed=ch), 48_000 + ch, subtype=subtype)
    for dtype in ("float64", "float32"):
        _same_as_soundfile(p, dtype)


@pytest.mark.parametrize("subtype", SUBTYPES)
def test_values_are_the_stored_samples_over_a_power_of_two(tmp_path, subtype):
    """Independent of soundfile: the ints (or floats) written, scaled by 2**-(bits - 1)."""
    x = _signal(101, 3, seed=7)
    data, want = _stored(x, subtype)
    p = _wav(tmp_path / "b.wav", [_fmt(subtype, 3, 44_100), _chunk(b"data", data)])
    got = _same_as_soundfile(p)
    assert np.array_equal(got, want)


@pytest.mark.parametrize("subtype", SUBTYPES)
def test_reads_of_every_size_across_the_end_with_and_without_out(tmp_path, subtype):
    n, ch = 23, 3
    p = str(tmp_path / "r.wav")
    sf.write(p, _signal(n, ch, seed=3), 8000, subtype=subtype)
    for size in range(0, n + 3):
        for use_out in (False, True):
            with open_wav(p) as r, sf.SoundFile(p) as g:
                for _ in range(n // max(size, 1) + 2):
                    if use_out:
                        a = r.read(size, dtype="float64", always_2d=True, out=np.full((size, ch), 7.0))
                        b = g.read(size, dtype="float64", always_2d=True, out=np.full((size, ch), 7.0))
                    else:
                        a = r.read(size, dtype="float64", always_2d=True)
                        b = g.read(size, dtype="float64", always_2d=True)
                    assert a.shape == b.shape and np.array_equal(a, b), (subtype, size, use_out, r.tell())
                    assert r.tell() == g.tell()


def test_out_is_filled_in_place_and_checked_like_soundfile(tmp_path):
    p = str(tmp_path / "o.wav")
    sf.write(p, _signal(50, 4), 8000, subtype="PCM_24")
    want = sf.read(p, always_2d=True)[0]
    with open_wav(p) as r:
        out = np.zeros((64, 4))
        got = r.read(10, out=out)  # at most frames; a view of out
        assert np.shares_memory(got, out) and got.shape == (10, 4) and np.array_equal(out[:10], want[:10])
        assert not np.any(out[10:])
        got = r.read(out=out)  # the rest: 40 frames
        assert got.shape == (40, 4) and np.array_equal(got, want[10:])
        r.seek(0)
        out32 = np.empty((50, 4), dtype=np.float32)
        assert np.array_equal(r.read(out=out32), sf.read(p, dtype="float32")[0])
        r.seek(0)
        with pytest.raises(ValueError, match="Invalid shape"):
            r.read(out=np.empty((5, 3)))
        with pytest.raises(ValueError, match="C-contiguous"):
            r.read(out=np.empty((4, 5)).T)
        with pytest.raises(ValueError, match="dtype must be one of"):  # soundfile's own check and words
            r.read(3, dtype="int8")
        assert r.tell() == 0


def test_one_channel_shapes_fill_value_and_integer_reads_as_soundfile(tmp_path):
    p = str(tmp_path / "m.wav")
    sf.write(p, _signal(30, 1, seed=2), 8000, subtype="PCM_16")
    with open_wav(p) as r, sf.SoundFile(p) as g:
        for kw in ({}, {"always_2d": True}, {"frames": 40, "fill_value": 0.5}, {"frames": 5, "dtype": "int16"},
                   {"frames": 4, "dtype": "int32", "always_2d": True}, {"out": np.zeros(8)}):
            r.seek(3)
            g.seek(3)
            a, b = r.read(**kw), g.read(**{k: v.copy() if k == "out" else v for k, v in kw.items()})
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), kw
            assert r.tell() == g.tell(), kw


def test_seek_and_tell_as_soundfile(tmp_path):
    p = str(tmp_path / "s.wav")
    sf.write(p, _signal(40, 2), 8000, subtype="FLOAT")
    with open_wav(p) as r, sf.SoundFile(p) as g:
        assert len(r) == len(g) == 40 and r.seekable()
        for args in ((0,), (40,), (17,), (-10, sf.SEEK_END), (-20, sf.SEEK_CUR), (3, sf.SEEK_CUR), (0, sf.SEEK_END)):
            assert r.seek(*args) == g.seek(*args), args
            assert np.array_equal(r.read(6), g.read(6)), args
        for args in ((41,), (-1,), (1, sf.SEEK_END), (-100, sf.SEEK_CUR)):
            with pytest.raises(RuntimeError):
                g.seek(*args)
            with pytest.raises(RuntimeError, match="cannot seek to frame"):
                r.seek(*args)


@pytest.mark.parametrize("subtype", SUBTYPES)
def test_chunks_before_and_after_data_odd_sizes_and_the_extensible_header(tmp_path, subtype):
    x = _signal(21, 4, seed=11)
    data, want = _stored(x, subtype)
    before = [_chunk(b"LIST", b"INFOISFT\x05\x00\x00\x00tool\x00"), _chunk(b"JUNK", b"abc"),  # odd: pad byte
              _chunk(b"fact", struct.pack("<I", 21))]
    after = [_chunk(b"LIST", b"x" * 7), _chunk(b"id3 ", b"\x01\x02")]
    for k, chunks in enumerate([
        [_fmt(subtype, 4, 96_000), *before, _chunk(b"data", data), *after],
        [*before, _fmt(subtype, 4, 96_000, extensible=True), _chunk(b"data", data)],
        [_chunk(b"JUNK", b"1"), _fmt(subtype, 4, 96_000), _chunk(b"data", data + b"\x00"), *after],  # odd data
    ]):
        p = _wav(tmp_path / f"c{k}.wav", chunks)
        assert np.array_equal(_same_as_soundfile(p), want), k


def test_non_finite_floats_at_the_ends_are_read_as_stored(tmp_path):
    p = str(tmp_path / "nan.wav")
    x = _signal(40, 4)
    x[0, 1], x[-1, 2], x[20, 0] = np.nan, np.inf, -np.inf
    sf.write(p, x, 8000, subtype="FLOAT")
    with open_wav(p) as r:  # libsndfile's check of the first and last frames takes NaN as NaN
        got = r.read(always_2d=True)
    assert np.array_equal(got, sf.read(p, always_2d=True)[0], equal_nan=True)
    assert np.isnan(got[0, 1]) and got[-1, 2] == np.inf and got[20, 0] == -np.inf


def test_soundfile_extensible_files(tmp_path):
    for subtype in SUBTYPES:
        p = str(tmp_path / f"{subtype}.wav")
        sf.write(p, _signal(33, 6, seed=4), 48_000, subtype=subtype, format="WAVEX")
        _same_as_soundfile(p)


@pytest.mark.parametrize("subtype", SUBTYPES)
def test_a_data_chunk_cut_short_gives_the_whole_frames_there_as_soundfile(tmp_path, subtype):
    p = tmp_path / "full.wav"
    sf.write(str(p), _signal(40, 3, seed=5), 8000, subtype=subtype)
    whole = p.read_bytes()
    q = tmp_path / "cut.wav"
    frame = 3 * BITS[subtype][0] // 8
    head = len(whole) - 40 * frame
    for cut in (head + 1, head + frame + 1, len(whole) // 2, len(whole) // 2 + 1, len(whole) - 1):
        q.write_bytes(whole[:cut])
        got = _same_as_soundfile(str(q))
        assert got.shape[0] == (cut - head) // frame < 40
    for cut in (head, head - 3, head - 8, 30, 12):  # no whole frame or no data chunk: soundfile decides
        q.write_bytes(whole[:cut])
        r = open_wav(str(q))
        if r is not None:
            with r, sf.SoundFile(str(q)) as g:
                assert r.frames == g.frames == 0
        with pytest.raises(LocateError, match="no samples|not a sound file"):
            files.open_capture(q)


def test_a_cut_capture_is_located_as_far_as_it_goes(tmp_path):
    """The file pipeline's summary says how far it read, with either reader (the CLI's 'ended after')."""
    g = solver.regular_tetrahedron(0.1)
    cap = simulate_capture(g, 343.0, BandNoise(200.0, 12_000.0), azimuth=0.7, elevation=0.2, fs_hz=48_000.0,
                           duration_s=0.5, snr_db=20.0, seed=5)
    p = tmp_path / "trunc.wav"
    sf.write(str(p), 0.3 * cap.samples / np.max(np.abs(cap.samples)), 48_000, subtype="PCM_16")
    p.write_bytes(p.read_bytes()[:30_044])
    sums = []
    for fast in (True, False):
        files._FAST_WAV = fast
        try:
            summary: dict = {}
            ests = [e.to_dict() for e in files.locate_file(p, LocateOptions(g, 343.0), summary=summary)]
        finally:
            files._FAST_WAV = True
        sums.append((summary["frames_read"], summary["frames_expected"], ests))
    assert sums[0] == sums[1] and sums[0][0] == sums[0][1] == 30_000 // 8


_FMT16 = _fmt("PCM_16", 2, 8000)


@pytest.mark.parametrize("name, bytes_", [
    ("batch's corrupt file", b"RIFF\x00\x01\x00\x00WAVEfmt " + bytes(range(200))),
    ("not RIFF", b"RIFX" + bytes(100)),
    ("short fmt", b"RIFF\x20\x00\x00\x00WAVEfmt \x08\x00\x00\x00" + bytes(8) + b"data\x04\x00\x00\x00" + bytes(4)),
    ("no data", b"RIFF\x24\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000)),
    ("binary chunk id", b"RIFF\x40\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000) + b"\x01\x02\x03\x04\x04\x00\x00\x00"
     + bytes(4) + _chunk(b"data", bytes(16))),
    ("chunk past the end", b"RIFF\x40\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000) + b"JUNK\xff\x00\x00\x00"
     + bytes(4) + _chunk(b"data", bytes(16))),
    ("data before fmt", b"RIFF\x40\x00\x00\x00WAVE" + _chunk(b"data", bytes(16)) + _fmt("PCM_16", 2, 8000)),
    ("two fmt", b"RIFF\x40\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000) + _fmt("PCM_24", 2, 8000)
     + _chunk(b"data", bytes(24))),
    ("zero channels", b"RIFF\x40\x00\x00\x00WAVE" + _FMT16.replace(b"\x02\x00\x40\x1f", b"\x00\x00\x40\x1f")
     + _chunk(b"data", bytes(16))),
    ("wrong block align", b"RIFF\x40\x00\x00\x00WAVE" + _FMT16.replace(b"\x04\x00\x10\x00", b"\x06\x00\x10\x00")
     + _chunk(b"data", bytes(24))),
    ("extensible with 20 valid bits", b"RIFF\x40\x00\x00\x00WAVE" + _fmt("PCM_24", 2, 8000, True, valid=20)
     + _chunk(b"data", bytes(24))),
    ("data size 0, never closed", b"RIFF\x08\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000) + b"data\x00\x00\x00\x00"
     + bytes(16)),
    ("bad PEAK after the data (libsndfile refuses it)", b"RIFF\x40\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000)
     + _chunk(b"data", bytes(16)) + _chunk(b"PEAK", bytes(4))),
    ("unpadded odd chunk", b"RIFF\x40\x00\x00\x00WAVE" + _fmt("PCM_16", 2, 8000) + _chunk(b"JUNK", b"abc", pad=False)
     + _chunk(b"data", bytes(16))),
])
def test_corrupt_or_unusual_headers_are_soundfiles_to_judge(tmp_path, name, bytes_):
    """Either the fast reader reads exactly what soundfile reads, or it leaves the file to soundfile,
    whose verdict (and error message) open_capture passes on as before."""
    p = tmp_path / "h.wav"
    p.write_bytes(bytes_)
    r = open_wav(p)
    if r is not None:
        r.close()
        _same_as_soundfile(str(p))
    try:
        with sf.SoundFile(str(p)) as g:
            want: object = (g.frames, g.read(always_2d=True).tolist())
    except sf.LibsndfileError:
        want = "not a sound file"
    if want == "not a sound file" or want[0] == 0:  # type: ignore[index]
        files._FAST_WAV = False
        try:
            with pytest.raises(LocateError) as ref:
                files.open_capture(p)
        finally:
            files._FAST_WAV = True
        with pytest.raises(LocateError) as exc:
            files.open_capture(p)
        assert str(exc.value) == str(ref.value), name
    else:
        with files.open_capture(p) as f:
            assert (f.frames, f.read(always_2d=True).tolist()) == want, name


@pytest.mark.parametrize("subtype, fmt, endian", [
    ("PCM_U8", "WAV", "FILE"), ("ULAW", "WAV", "FILE"), ("MS_ADPCM", "WAV", "FILE"), ("PCM_24", "RF64", "FILE"),
    ("PCM_24", "W64", "FILE"), ("PCM_24", "WAV", "BIG"), ("PCM_24", "FLAC", "FILE"), ("PCM_16", "AIFF", "FILE"),
])
def test_other_formats_stay_with_soundfile(tmp_path, subtype, fmt, endian):
    p = str(tmp_path / f"o.{fmt.lower()}")
    ch = 2 if "ADPCM" in subtype else 4
    sf.write(p, _signal(64, ch), 8000, subtype=subtype, format=fmt, endian=endian)
    assert open_wav(p) is None
    with files.open_capture(p) as f, sf.SoundFile(p) as g:
        assert isinstance(f, sf.SoundFile) and f.frames == g.frames > 0


def test_open_capture_takes_the_fast_reader_and_keeps_its_errors(tmp_path):
    p = str(tmp_path / "a.wav")
    sf.write(p, _signal(64, 4), 8000, subtype="PCM_24")
    with files.open_capture(p) as f:
        assert isinstance(f, WavReader) and f.name == p
    with pytest.raises(LocateError, match="does not exist"):
        files.open_capture(tmp_path / "nope.wav")
    with pytest.raises(LocateError, match="is a folder"):
        files.open_capture(tmp_path)
    (tmp_path / "e.wav").write_bytes(b"")
    with pytest.raises(LocateError, match="is empty"):
        files.open_capture(tmp_path / "e.wav")
    h = str(tmp_path / "h.wav")
    sf.write(h, np.zeros((0, 4)), 8000, subtype="PCM_24")
    with pytest.raises(LocateError, match="has a header but no samples"):
        files.open_capture(h)


@pytest.mark.parametrize("subtype", SUBTYPES)
def test_raw_frames_and_convert(tmp_path, subtype):
    x = _signal(30, 4, seed=9)
    data, want = _stored(x, subtype)
    p = _wav(tmp_path / "w.wav", [_fmt(subtype, 4, 8000), _chunk(b"data", data)])
    with open_wav(p) as r:
        v = r.raw(5, 17)
        assert r.tell() == 0 and not v.flags.writeable
        assert v.shape == ((12, 4, 3) if subtype == "PCM_24" else (12, 4))
        assert v.tobytes() == data[5 * len(data) // 30:17 * len(data) // 30]
        assert np.array_equal(convert(v), want[5:17])
        out = np.empty((12, 4), dtype=np.float32)
        assert convert(v, out) is out and np.array_equal(out, want[5:17].astype(np.float32))
        assert r.raw().shape[0] == 30 and r.raw(30, 30).shape[0] == 0
        with pytest.raises(ValueError, match="0 <= start <= stop <= 30"):
            r.raw(10, 31)
        with pytest.raises(ValueError, match="out has shape"):
            convert(v, np.empty((12, 3)))
    with pytest.raises(ValueError, match="expected native int16"):
        convert(np.zeros((3, 4), dtype=np.int64))
    with pytest.raises(ValueError, match="raw has shape"):
        convert(np.zeros((3, 4, 2), dtype=np.uint8))


def test_pages_read_are_unmapped_and_come_back_when_touched(tmp_path):
    """read() gives the pages it has read back to the kernel (bounded resident memory); a view of raw
    samples taken before still reads the file's values."""
    p = str(tmp_path / "big.wav")
    sf.write(p, _signal(20_000, 4, seed=8), 48_000, subtype="PCM_24")
    want = sf.read(p, always_2d=True)[0]
    with open_wav(p) as r:
        v = r.raw()
        before = convert(v[:5000]).copy()
        for _ in range(7):
            r.read(3001, out=np.empty((3001, 4)))
        assert np.array_equal(convert(v), want) and np.array_equal(before, want[:5000])
        r.seek(0)
        assert np.array_equal(r.read(always_2d=True), want)


def test_close_releases_and_a_held_raw_view_stays_valid(tmp_path):
    p = str(tmp_path / "c.wav")
    sf.write(p, _signal(30, 4), 8000, subtype="PCM_16")
    r = open_wav(p)
    v = r.raw(0, 30)
    r.close()
    r.close()  # twice is fine
    assert r.closed and np.array_equal(convert(v), sf.read(p)[0])
    with pytest.raises(RuntimeError, match="closed file"):
        r.read(3)
    with open_wav(p) as r:
        r.read(3)
    assert r.closed


def test_kernels_are_their_plain_python_sources():
    """The jitted kernels against their own source run by Python (NUMBA_DISABLE_JIT's path)."""
    rng = np.random.default_rng(1)
    for kern, src in [(_wavkernels.pcm16, rng.integers(-2**15, 2**15, 40).astype(np.int16)),
                      (_wavkernels.pcm24, rng.integers(0, 256, 60).astype(np.uint8)),
                      (_wavkernels.pcm32, rng.integers(-2**31, 2**31, 40).astype(np.int32)),
                      (_wavkernels.copy, rng.normal(size=40).astype(np.float32))]:
        for dt in (np.float64, np.float32):
            a = np.empty(20 if kern is _wavkernels.pcm24 else 40, dtype=dt)
            b = np.empty_like(a)
            kern(src, a)
            kern.py_func(src, b)
            assert np.array_equal(a, b), (kern, dt)


def test_pcm24_word_kernel_is_the_byte_kernel_at_every_length_and_alignment():
    """PCM_24 unpacked four samples from three words (the build for little-endian hosts) against
    the three-byte loop, to the bit: every remainder of four, every offset of the words, both
    output types, the extremes of the 24-bit range."""
    rng = np.random.default_rng(2)
    buf = rng.integers(0, 256, 3 * 64 + 3, dtype=np.uint8)
    buf[3:9] = [0, 0, 0x80, 0xFF, 0xFF, 0x7F]  # -2**23 and 2**23 - 1
    for offset in range(4):
        for n in list(range(14)) + [61]:
            src = buf[offset:offset + 3 * n]
            for dt in (np.float64, np.float32):
                a = np.empty(n, dtype=dt)
                b = np.empty(n, dtype=dt)
                _wavkernels.pcm24(src, a)
                _wavkernels.pcm24_bytes(src, b)
                assert np.array_equal(a, b), (offset, n, dt)
                _wavkernels.pcm24.py_func(src, b)
                assert np.array_equal(a, b), (offset, n, dt)
    ends = np.empty(2)
    _wavkernels.pcm24(buf[3:9], ends)
    assert ends.tolist() == [-1.0, 1.0 - 2.0 ** -23]


#: Chunks libsndfile skips whatever they hold, and PEAK, which it refuses when it is not one.
_CHUNK_IDS = st.sampled_from([b"LIST", b"JUNK", b"bext", b"cue ", b"inst", b"id3 ", b"abcd", b"PEAK"])


@settings(max_examples=100)
@given(subtype=st.sampled_from(SUBTYPES), ch=st.integers(1, 8), n=st.integers(0, 40),
       extensible=st.booleans(), before=st.lists(st.tuples(_CHUNK_IDS, st.integers(0, 9)), max_size=3),
       after=st.lists(st.tuples(_CHUNK_IDS, st.integers(0, 9)), max_size=2),
       cut=st.one_of(st.none(), st.integers(1, 400)), block=st.integers(1, 50), seed=st.integers(0, 99))
def test_built_files_read_as_soundfile_reads_them(tmp_path_factory, subtype, ch, n, extensible, before, after, cut,
                                                   block, seed):
    data, _ = _stored(_signal(n, ch, seed), subtype)
    chunks = [_chunk(t, bytes(range(k))) for t, k in before]
    chunks += [_fmt(subtype, ch, 16_000, extensible), _chunk(b"data", data)]
    chunks += [_chunk(t, bytes(k)) for t, k in after]
    p = _wav(tmp_path_factory.mktemp("h") / "p.wav", chunks)
    if cut is not None:
        whole = open(p, "rb").read()
        open(p, "wb").write(whole[:len(whole) - min(cut, len(data) + 8)])
    r = open_wav(p)
    if r is None:  # left to soundfile: a data chunk of size 0 or whose header is cut, or a file libsndfile refuses
        try:
            sf.info(p)
        except sf.LibsndfileError:
            return
        assert n == 0 or (cut is not None and cut > len(data) and not after), (n, cut, len(data))
        return
    with sf.SoundFile(p) as g:
        with r:
            assert (r.frames, r.channels, r.samplerate) == (g.frames, g.channels, g.samplerate)
            for _ in range(math.ceil(r.frames / block) + 1):
                a, b = r.read(block, always_2d=True), g.read(block, always_2d=True)
                assert a.shape == b.shape and np.array_equal(a, b)


def test_locate_file_gives_the_same_estimates_with_either_reader(tmp_path):
    """A PCM_24 capture in both modes: the estimates of the fast reader equal soundfile's exactly."""
    g = solver.regular_tetrahedron(0.05)
    fs = 192_000.0
    cap = simulate_capture(g, 1482.0, Ping(0.004, 0.1, 0.01, f0_hz=37_500.0), azimuth=math.radians(60.0),
                           elevation=math.radians(-5.0), fs_hz=fs, duration_s=0.45, snr_db=20.0, seed=3)
    p = str(tmp_path / "ping.wav")
    sf.write(p, 0.5 * cap.samples / np.max(np.abs(cap.samples)), int(fs), subtype="PCM_24")
    with files.open_capture(p) as f:
        assert isinstance(f, WavReader)
    for mode, block_s in (("ping", 1.0), ("continuous", 0.1)):
        got = []
        for fast in (True, False):
            files._FAST_WAV = fast
            try:
                opts = LocateOptions(g, 1482.0, mode=mode)
                got.append([e.to_dict() for e in files.locate_file(p, opts, read_block_s=block_s)])
            finally:
                files._FAST_WAV = True
        assert got[0] and got[0] == got[1], mode
        assert sum(e["status"] == "ok" for e in got[0]) >= (4 if mode == "ping" else 1), mode
        # the default read (in ping mode READ_BLOCK_BYTES: 0.256 s of these four channels) changes nothing
        assert [e.to_dict() for e in files.locate_file(p, LocateOptions(g, 1482.0, mode=mode))] == got[0], mode
    assert files.READ_BLOCK_BYTES // (8 * 4) == 49_152
    assert files.read_block_frames(fs, 4, "ping") == 49_152 and files.read_block_frames(fs, 4, "continuous") == 192_000
    assert files.read_block_frames(fs, 4, None) == 192_000 and files.read_block_frames(fs, 4, "ping", 1.0) == 192_000


def test_public_names():
    assert set(wavfile.__all__) == {"FAST_SUBTYPES", "WavReader", "open_wav", "convert"}
    assert wavfile.FAST_SUBTYPES == SUBTYPES


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes here")
def test_a_pipe_is_left_to_soundfile(tmp_path):
    """Not opened (a read would take the header from the stream soundfile then reads)."""
    fifo = tmp_path / "fifo.wav"
    os.mkfifo(fifo)
    assert open_wav(fifo) is None


def test_a_file_that_shrinks_between_reads_raises_instead_of_killing_the_process(tmp_path):
    """A mapped page past the end of a file cut short since it was opened would raise SIGBUS; the
    reader checks the size first. In a child process, so that a regression shows as a signal."""
    import subprocess
    import sys

    p = tmp_path / "cut.wav"
    sf.write(p, np.zeros((48000, 4)), 48000, subtype="PCM_16")
    code = (
        "import os, numpy as np\n"
        "from tetraloc.pipelines.wavfile import open_wav\n"
        f"p = {str(p)!r}\n"
        "r = open_wav(p)\n"
        "out = np.empty((4096, 4))\n"
        "r.read(4096, out=out)\n"
        "os.truncate(p, 44 + 8 * 8192)\n"
        "try:\n"
        "    r.read(40000)\n"
        "except OSError as exc:\n"
        "    print('OSError', exc)\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, (run.returncode, run.stderr)
    assert run.stdout.startswith("OSError") and "shrank while it was being read" in run.stdout, run.stdout
