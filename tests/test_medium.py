"""Speed of sound from the medium (tetraloc.solver.medium) against published check values, the CLI's
ways of giving it, and the capture's own scale (pipelines.scale)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tetraloc.errors import InputError
from tetraloc.solver import speed_of_sound_air, speed_of_sound_water, water_formula

ROOT = Path(__file__).resolve().parents[1]
AIR = str(ROOT / "data" / "noise_air.flac")
GOLD = ROOT / "tests" / "golden" / "captures"


# -- formulas against published values ------------------------------------------------------
def test_mackenzie_check_value():
    # Mackenzie (1981), JASA 70(3), 807-812: his own check value
    assert speed_of_sound_water(25.0, 35.0, 1000.0) == pytest.approx(1550.744, abs=5e-4)


def test_mackenzie_terms():
    # at 35 ppt and the surface only the temperature cubic is left: 1448.96 m/s at 0 C
    assert speed_of_sound_water(0.0, 35.0, 0.0) == pytest.approx(1448.96, abs=1e-9)
    # salinity: +1.340 m/s per ppt at 0 C; depth: +0.0163 m/s per metre near the surface
    assert speed_of_sound_water(0.0, 36.0) - speed_of_sound_water(0.0, 35.0) == pytest.approx(1.340, abs=1e-9)
    assert speed_of_sound_water(10.0, 35.0, 1.0) - speed_of_sound_water(10.0, 35.0) == pytest.approx(0.0163, abs=1e-4)
    # the range's ends are accepted
    for t, s, d in ((-2.0, 25.0, 0.0), (30.0, 40.0, 8000.0)):
        assert 1400 < speed_of_sound_water(t, s, d) < 1700


def test_fresh_water_marczak():
    # Marczak (1997), JASA 102(5), 2776-2779: pure water 1402.385 m/s at 0 C, about 1482 m/s at 20 C
    assert speed_of_sound_water(0.0, 0.0) == pytest.approx(1402.385, abs=1e-9)
    assert speed_of_sound_water(20.0, 0.0) == pytest.approx(1482.38, abs=0.01)
    assert abs(speed_of_sound_water(20.0, 0.0) - 1482.0) < 0.5
    # the maximum of pure water's sound speed, about 1555 m/s near 74 C
    peak = max(range(60, 90), key=lambda t: speed_of_sound_water(float(t), 0.0))
    assert 70 <= peak <= 78 and speed_of_sound_water(float(peak), 0.0) == pytest.approx(1555.0, abs=1.0)
    assert speed_of_sound_water(20.0, 0.0, 100.0) == speed_of_sound_water(20.0, 0.0)
    assert water_formula(0.0) == "Marczak 1997" and water_formula(35) == "Mackenzie 1981"


def test_air_cramer():
    # Cramer (1993), JASA 93(5), 2510-2516, with 0.0004 CO2: 331.45 m/s dry at 0 C (Cramer's own
    # zero-frequency figure), 343.36 m/s dry at 20 C -- within 0.2 m/s of the rounded 343.2 m/s of
    # ISO 9613-1 and of the ideal gas 331.3 sqrt(1 + T/273.15)
    assert speed_of_sound_air(0.0) == pytest.approx(331.45, abs=0.01)
    c20 = speed_of_sound_air(20.0)
    assert c20 == pytest.approx(343.36, abs=0.01)
    assert abs(c20 - 343.2) < 0.2 and abs(c20 - 331.3 * math.sqrt(1 + 20 / 273.15)) < 0.2
    # humidity makes air faster (about 0.6 m/s at 20 C, 50 %); pressure hardly matters
    wet = speed_of_sound_air(20.0, relative_humidity=0.5)
    assert 0.5 < wet - c20 < 0.8
    assert speed_of_sound_air(20.0, relative_humidity=1.0) > wet
    assert abs(speed_of_sound_air(20.0, pressure_kpa=80.0) - c20) < 0.1
    # about 0.6 m/s per degree
    assert speed_of_sound_air(21.0) - c20 == pytest.approx(0.59, abs=0.02)


@pytest.mark.parametrize("call, words", [
    (lambda: speed_of_sound_air(-5.0), ["-5", "0 to 30 C", "Cramer", "--speed-m-s"]),
    (lambda: speed_of_sound_air(35.0), ["35", "0 to 30 C"]),
    (lambda: speed_of_sound_air(20.0, relative_humidity=50.0), ["50", "fraction", "0.5 for 50 %"]),
    (lambda: speed_of_sound_air(20.0, pressure_kpa=50.0), ["50", "75 to 102 kPa"]),
    (lambda: speed_of_sound_air(float("nan")), ["temperature_c", "nan"]),
    (lambda: speed_of_sound_air("warm"), ["temperature_c", "'warm'"]),  # type: ignore[arg-type]
    (lambda: speed_of_sound_water(31.0, 35.0), ["31", "-2 to 30 C", "Mackenzie"]),
    (lambda: speed_of_sound_water(10.0, 20.0), ["20 ppt", "25 to 40", "0 for fresh water", "--speed-m-s"]),
    (lambda: speed_of_sound_water(10.0, 35.0, 9000.0), ["9000", "0 to 8000 m"]),
    (lambda: speed_of_sound_water(10.0, 35.0, -1.0), ["depth_m", "-1", ">= 0"]),
    (lambda: speed_of_sound_water(10.0, -1.0), ["-1", "ppt"]),
    (lambda: speed_of_sound_water(10.0, 0.0, 200.0), ["200", "0 to 100 m", "atmospheric pressure"]),
    (lambda: speed_of_sound_water(99.0, 0.0), ["99", "0 to 95 C", "Marczak"]),
])
def test_out_of_range_is_a_clear_error(call, words):
    with pytest.raises(InputError) as info:
        call()
    for w in words:
        assert w in str(info.value), (w, str(info.value))


# -- the command line ----------------------------------------------------------------------
def _run(capsys, *argv: str) -> tuple[int, str, str]:
    from tetraloc.pipelines.cli import main

    code = main(list(argv))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


LOC = ["--array", "tetra:0.1", "--no-progress", "--json"]


def test_locate_takes_the_speed_from_air_temperature(capsys):
    code, out, err = _run(capsys, "locate", AIR, *LOC, "--temperature-c", "20")
    assert code == 0
    assert "tetraloc: speed of sound 343.4 m/s from 20 C air (Cramer 1993)" in err.splitlines()
    # the same rows as that speed given directly
    _, want, _ = _run(capsys, "locate", AIR, *LOC, "--speed-m-s", repr(speed_of_sound_air(20.0)))
    assert out == want


def test_locate_takes_the_speed_from_water(capsys):
    pinger = str(ROOT / "data" / "pinger_water.flac")
    code, _, err = _run(capsys, "locate", pinger, "--array", "tetra:0.05", "--no-progress", "--json",
                        "--temperature-c", "25", "--salinity-ppt", "35", "--depth-m", "1000")
    assert code == 0 and "speed of sound 1550.7 m/s from 25 C water of 35 ppt at 1000 m (Mackenzie 1981)" in err
    code, _, err = _run(capsys, "locate", pinger, "--array", "tetra:0.05", "--no-progress", "--json",
                        "--temperature-c", "20", "--salinity-ppt", "0")
    assert code == 0 and "speed of sound 1482.4 m/s from 20 C fresh water (Marczak 1997)" in err


@pytest.mark.parametrize("extra, words", [
    ([], ["needs the speed of sound", "--speed-m-s C", "--temperature-c T"]),
    (["--speed-m-s", "343", "--temperature-c", "20"], ["one way", "--speed-m-s 343", "--temperature-c 20", "not both"]),
    (["--salinity-ppt", "35"], ["--salinity-ppt 35 needs --temperature-c"]),
    (["--depth-m", "5", "--salinity-ppt", "35"], ["needs --temperature-c"]),
    (["--temperature-c", "20", "--depth-m", "5"], ["--depth-m 5 is for water", "--salinity-ppt"]),
    (["--temperature-c", "45"], ["air temperature 45 C", "0 to 30 C", "Cramer"]),
    (["--temperature-c", "20", "--salinity-ppt", "10"], ["salinity 10 ppt", "25 to 40"]),
])
def test_speed_given_wrongly_is_one_line(capsys, extra, words):
    code, out, err = _run(capsys, "locate", AIR, "--array", "tetra:0.1", "--no-progress", *extra)
    assert code == 2 and out == ""
    line = err.strip().splitlines()[-1]
    for w in words:
        assert w in line, (w, err)


def test_a_temperature_that_is_no_number_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        _run(capsys, "locate", AIR, "--array", "tetra:0.1", "--temperature-c", "warm")
    err = capsys.readouterr().err
    assert info.value.code == 2 and "--temperature-c: 'warm' is not a number (degrees Celsius)" in err


@pytest.mark.parametrize("command", ["sonar", "synth"])
def test_sonar_and_synth_need_one_way_too(capsys, tmp_path, command):
    argv = {"sonar": ["sonar", AIR, "--pulse", AIR, "--array", "tetra:0.1"],
            "synth": ["synth", str(tmp_path / "o.wav"), "--array", "tetra:0.1", "--azimuth-deg", "0",
                      "--elevation-deg", "0", "--signal", "noise", "--duration-s", "0.1"]}[command]
    code, _, err = _run(capsys, *argv)
    assert code == 2 and f"tetraloc {command} needs the speed of sound" in err
    code, _, err = _run(capsys, *argv, "--speed-m-s", "343", "--temperature-c", "20")
    assert code == 2 and "not both" in err


def test_synth_from_temperature_writes_the_speed_it_used(capsys, tmp_path):
    import json

    out = tmp_path / "o.wav"
    code, _, err = _run(capsys, "synth", str(out), "--array", "tetra:0.1", "--azimuth-deg", "0", "--elevation-deg",
                        "0", "--signal", "noise", "--duration-s", "0.1", "--temperature-c", "20")
    assert code == 0 and "343.4 m/s from 20 C air" in err
    truth = json.loads((tmp_path / "o.json").read_text())
    cmd = truth["command"]
    assert f"--speed-m-s {speed_of_sound_air(20.0)!r}" in cmd and "--temperature-c" not in cmd


# -- the capture's own scale ---------------------------------------------------------------
def _rows(qs, **kw):
    from tetraloc.pipelines import Estimate

    return [Estimate(time_s=0.1 * i, status="ok", mode="full", consistency=q, **kw) for i, q in enumerate(qs)]


def test_capture_scale_reads_the_consistency_as_c_or_array_size():
    from tetraloc.pipelines.scale import capture_scale

    # q = (s c / c_true)^2: a true 343 m/s located at 250 m/s gives q = (250/343)^2
    q = (250.0 / 343.0) ** 2
    s = capture_scale(_rows([q * f for f in (0.999, 1.0, 1.001, 1.0, 1.0005, 0.9995)]), 250.0)
    assert s.reported and s.n == 6
    assert s.implied_speed_m_s == pytest.approx(343.0, rel=1e-9)
    assert s.array_scale == pytest.approx(250.0 / 343.0, rel=1e-9)
    assert 0 < s.implied_speed_std_m_s < 0.2 and 0 < s.consistency_std < 1e-3
    assert "the capture implies c = 343.0" in s.describe() and "times its stated size" in s.describe()
    assert s.to_dict()["implied_speed_m_s"] == pytest.approx(343.0)


def test_capture_scale_counts_fused_estimates_as_the_blocks_they_share():
    """Fused estimates (docs/method.md section 8.13) average up to ``blocks_fused`` blocks, and
    successive ones share them: their median's standard error is sqrt(blocks_fused) wider than
    that of as many independent estimates with the same scatter."""
    from tetraloc.pipelines.scale import capture_scale

    qs = [0.999, 1.0, 1.001, 1.0, 1.0005, 0.9995]
    alone = capture_scale(_rows(qs), 343.0)
    fused = capture_scale(_rows(qs, blocks_fused=4), 343.0)
    assert fused.consistency == alone.consistency
    assert fused.consistency_std == pytest.approx(2.0 * alone.consistency_std, rel=1e-12)
    assert fused.implied_speed_std_m_s == pytest.approx(2.0 * alone.implied_speed_std_m_s, rel=1e-12)


def test_capture_scale_is_not_reported_where_it_means_nothing():
    from tetraloc.pipelines.scale import capture_scale

    assert "5 needed" in capture_scale(_rows([1.0] * 4), 343.0).describe()
    assert "exact solver" in capture_scale(_rows([1.0] * 9), 343.0, "exact").describe()
    # degraded rows, rows at the delay bound and rows not located are left out
    rows = _rows([1.0] * 4) + _rows([0.5] * 3, flags=["delay_at_bound"]) + _rows([0.5] * 3)
    for e in rows[-3:]:
        e.mode = "degraded"
    assert capture_scale(rows, 343.0).n == 4
    # rows flagged near_field: a near source's curvature and a wrong speed move the consistency
    # alike; the scale is reported (a wrong speed flags rows near_field too) and says so
    near = capture_scale(_rows([0.93] * 8, flags=["near_field"]) + _rows([0.93] * 2), 343.0)
    assert near.reported and near.near_field == 8 and "or a source: 8 of them" in near.describe()
    # with the aperture: curvature moves q by at most 0.42 aperture / range, so q = 0.93 on a 0.2 m
    # aperture is a source within 1.2 m or a wrong speed, and q = 0.53 on a 0.1 m one (a speed
    # 27 % off) no source outside the array
    near_rows = _rows([0.93] * 8, flags=["near_field"])
    close = capture_scale(near_rows, 343.0, aperture_m=0.2)
    assert close.near_range_m == pytest.approx(0.42 * 0.2 / 0.07)
    assert "or a source within about 1.2 m: 8 of them" in close.describe()
    off = capture_scale(_rows([0.53] * 5, flags=["near_field"]), 250.0, aperture_m=0.1)
    assert off.reported and off.near_field == 5 and off.near_range_m < 0.1
    assert "near_field" not in off.describe()
    # fewer than half flagged: no remark
    assert "near_field" not in capture_scale(_rows([0.93] * 6, flags=["near_field"]) + _rows([0.93] * 7),
                                             343.0).describe()
    nan = capture_scale(_rows([1.0] * 4), 343.0).to_dict()
    assert nan["implied_speed_m_s"] is None and nan["reason"]


def test_locate_summary_says_the_capture_scale(capsys):
    code, out, err = _run(capsys, "locate", str(GOLD / "noise_far.flac"), "--array", "tetra:0.1", "--speed-m-s",
                          "250", "--no-progress", "--json")
    assert code == 0 and len(out.splitlines()) == 5  # the rows only: nothing new on stdout
    summary = [ln for ln in err.splitlines() if "estimates located" in ln][0]
    c = float(summary.split("the capture implies c = ")[1].split()[0])
    assert abs(c - 343.0) < 0.5
    code, _, err = _run(capsys, "locate", AIR, "--array", "tetra:0.1", "--speed-m-s", "343", "--no-progress",
                        "--method", "exact")
    assert code == 0 and "no capture scale: the exact solver" in err.splitlines()[-1]
