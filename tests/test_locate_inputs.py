"""`tetraloc locate` on bad input: one clear line and a non-zero exit, or a flagged result
and exit 0; never a traceback, never NaN in the output."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from tetraloc.pipelines import cli
from tetraloc.pipelines.simulate import BandNoise, simulate_capture

ARRAY = "tetra:0.1"
C = 343.0
AZ, EL = 40.0, 15.0


@pytest.fixture(scope="module")
def capture():
    cap = simulate_capture(ARRAY, C, BandNoise(200.0, 12_000.0), azimuth=math.radians(AZ),
                           elevation=math.radians(EL), fs_hz=48_000.0, duration_s=0.5, snr_db=20.0,
                           seed=5)
    return 0.3 * cap.samples / np.max(np.abs(cap.samples))


def _write(path, x, fs=48_000, subtype="FLOAT"):
    sf.write(str(path), x, fs, subtype=subtype)
    return str(path)


def _run(*argv):
    """The CLI in a subprocess: exit code, stdout lines, stderr."""
    p = subprocess.run([sys.executable, "-m", "tetraloc", *argv], capture_output=True, text=True)
    return p.returncode, p.stdout.splitlines(), p.stderr


def _locate(path, *extra):
    return _run("locate", path, "--array", ARRAY, "--speed-m-s", str(C), "--json", *extra)


def _no_constants(name):
    raise AssertionError(f"{name} in the JSON output")


def _records(lines):
    return [json.loads(line, parse_constant=_no_constants) for line in lines]


def _angle_err(rec):
    u = np.array([math.cos(math.radians(EL)) * math.cos(math.radians(AZ)),
                  math.cos(math.radians(EL)) * math.sin(math.radians(AZ)), math.sin(math.radians(EL))])
    a, e = math.radians(rec["azimuth_deg"]), math.radians(rec["elevation_deg"])
    v = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    return math.degrees(math.acos(min(1.0, float(u @ v))))


def _clean_error(msg_part, code, err):
    assert code == 2, err
    # the first run to need a kernel that numba's cache lacks says so first (pipelines/cli.py)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("tetraloc: compiling kernels")]
    assert len(lines) == 1 and lines[0].startswith("tetraloc: error: "), err
    assert msg_part in lines[0], err
    assert "Traceback" not in err


def test_missing_file(tmp_path):
    code, _, err = _locate(str(tmp_path / "nope.wav"))
    _clean_error("does not exist", code, err)


def test_empty_file(tmp_path):
    p = tmp_path / "empty.wav"
    p.write_bytes(b"")
    _clean_error("is empty", *_locate(str(p))[::2])


def test_garbage_file(tmp_path):
    p = tmp_path / "garbage.wav"
    p.write_bytes(np.random.default_rng(0).bytes(5000))
    _clean_error("not a sound file", *_locate(str(p))[::2])


def test_header_only(tmp_path, capture):
    p = _write(tmp_path / "header.wav", capture[:0], subtype="PCM_16")
    _clean_error("no samples", *_locate(p)[::2])


def test_truncated_data_gives_what_is_there_and_says_so(tmp_path, capture):
    p = tmp_path / "trunc.wav"
    _write(p, capture, subtype="PCM_16")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])  # the header still promises the whole capture
    code, out, err = _locate(str(p))
    assert code == 0, err
    recs = _records(out)
    ok = [r for r in recs if r["status"] == "ok"]
    assert ok and all(_angle_err(r) < 0.5 for r in ok)
    assert "Traceback" not in err


def test_wrong_channel_count_names_it(tmp_path, capture):
    p = _write(tmp_path / "stereo.wav", capture[:, :2])
    _clean_error("capture has 2 channel(s); a tetrahedral array needs 4 (or 3", *_locate(p)[::2])


def test_three_channels_use_the_degraded_mode(tmp_path, capture):
    p = _write(tmp_path / "three.wav", capture[:, :3])
    code, out, err = _locate(p)
    assert code == 0, err
    recs = _records(out)
    assert recs and all(r["mode"] == "degraded" for r in recs if r["status"] == "ok")
    assert all(r["channels"][3]["state"] == "missing" for r in recs)


def test_nan_and_inf_blocks_are_skipped_and_counted(tmp_path, capture):
    x = capture.copy()
    x[1000, 2] = np.nan
    x[20_000, 0] = np.inf
    p = _write(tmp_path / "nan.wav", x)
    code, out, err = _locate(p)
    assert code == 0, err
    recs = _records(out)
    bad = [r for r in recs if r["status"] == "bad_block"]
    assert len(bad) == 2, recs
    assert all(r["azimuth_deg"] is None and "non-finite" in r["reason"] for r in bad)
    assert "2 skipped for NaN/inf samples" in err
    assert all(_angle_err(r) < 0.5 for r in recs if r["status"] == "ok")


def test_silence_says_so_with_null_angles(tmp_path):
    p = _write(tmp_path / "silence.wav", np.zeros((24_000, 4)))
    code, out, err = _locate(p)
    assert code == 0, err
    recs = _records(out)
    assert recs and all(r["status"] == "no_source" and r["azimuth_deg"] is None for r in recs)
    assert all("silence" in r["reason"] for r in recs)


def test_noise_only_is_no_source(tmp_path):
    x = 0.1 * np.random.default_rng(3).normal(size=(24_000, 4))
    code, out, err = _locate(_write(tmp_path / "noise.wav", x), "--mode", "continuous")
    recs = _records(out)
    assert code == 0 and recs and all(r["status"] == "no_source" for r in recs), recs


def _directions(path, *extra):
    code, out, err = _locate(path, "--mode", "continuous", *extra)
    assert code == 0, err
    return np.array([[r["azimuth_deg"], r["elevation_deg"]] for r in _records(out)
                     if r["status"] == "ok"])


def test_dc_offset_is_removed(tmp_path, capture):
    a = _directions(_write(tmp_path / "a.wav", capture))
    b = _directions(_write(tmp_path / "b.wav", capture + np.array([0.2, -0.1, 0.05, 0.3])))
    np.testing.assert_allclose(a, b, atol=1e-3)


def test_int16_and_float32_give_the_same_answer(tmp_path, capture):
    a = _directions(_write(tmp_path / "f.wav", capture, subtype="FLOAT"))
    b = _directions(_write(tmp_path / "i.wav", capture, subtype="PCM_16"))
    np.testing.assert_allclose(a, b, atol=0.02)  # 16-bit quantisation noise only


def test_clipping_is_reported(tmp_path, capture):
    x = np.clip(capture / np.max(np.abs(capture)) * 3.0, -1.0, 1.0)
    code, out, err = _locate(_write(tmp_path / "clip.wav", x, subtype="PCM_16"))
    assert code == 0, err
    recs = _records(out)
    assert all(any(ch["clip_fraction"] > 0 for ch in r["channels"]) for r in recs)
    assert any(ch["state"] == "clipped" for r in recs for ch in r["channels"])


def test_bad_array_file(tmp_path, capture):
    p = _write(tmp_path / "ok.wav", capture)
    bad = tmp_path / "array.json"
    bad.write_text('{"positions_m": [[0, 0, 0], [1, 0, 0]]}')
    code, _, err = _run("locate", p, "--array", str(bad), "--speed-m-s", "343")
    _clean_error("at least 3 sensors", code, err)
    code, _, err = _run("locate", p, "--array", "tetra:abc", "--speed-m-s", "343")
    _clean_error("tetra:", code, err)


@pytest.mark.parametrize("speed", ["0", "-343", "nan"])
def test_zero_or_negative_speed(tmp_path, capture, speed):
    p = _write(tmp_path / "ok.wav", capture)
    code, _, err = _run("locate", p, "--array", ARRAY, "--speed-m-s", speed)
    assert code == 2 and "speed" in err and "Traceback" not in err


def test_band_outside_nyquist(tmp_path, capture):
    p = _write(tmp_path / "ok.wav", capture)
    code, _, err = _locate(p, "--band", "100:30000")
    _clean_error("above the Nyquist frequency 24000 Hz", code, err)
    code, _, err = _locate(p, "--band", "5000:100")
    assert code == 2 and "LO < HI" in err


def test_table_output_without_json(tmp_path, capture, capsys):
    p = _write(tmp_path / "ok.wav", capture)
    assert cli.main(["locate", p, "--array", ARRAY, "--speed-m-s", str(C), "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "az_deg" in out.out.splitlines()[0]
    assert "estimates located" in out.err


def test_plot_is_written(tmp_path, capture, capsys):
    pytest.importorskip("matplotlib", reason="plots are an optional extra: pip install '.[plot]'")
    p = _write(tmp_path / "ok.wav", capture)
    png = tmp_path / "out.png"
    assert cli.main(["locate", p, "--array", ARRAY, "--speed-m-s", str(C), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_range_limits(tmp_path, capture):
    p = _write(tmp_path / "ok.wav", capture)
    code, _, err = _locate(p, "--method", "exact", "--min-range-m", "3", "--max-range-m", "2")
    _clean_error("--min-range-m < --max-range-m", code, err)
    code, out, err = _locate(p, "--method", "exact", "--max-range-m", "50", "--json")
    assert code == 0, err
