"""Phase calibration of coherent receivers (issue 15, part 2b): each channel's phase and delay from a
common reference, written into the array JSON and undone by locate on radio captures."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import soundfile as sf

from tetraloc import dsp, solver
from tetraloc.pipelines import calibrate as C
from tetraloc.pipelines.cli import main
from tetraloc.pipelines.files import PHASE_CAL_OFF_CENTRE, locate_file
from tetraloc.pipelines.locate import LocateOptions
from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio, write_sigmf
from tetraloc.solver.geometry import ArrayGeometry, GeometryError

LIGHT = 299_792_458.0
FC, FS = 125e6, 250e3
ARRAY = "tetra:1"  # 1 m edge: under half a wavelength at 125 MHz, so the carrier phase gives the delays
PHASES_DEG = (0.0, 35.0, -110.0, 160.0)
DELAYS_S = (0.0, 4e-7, -1.2e-6, 2e-6)
AZ, EL = 40.0, 20.0


def _reference(path, kind="noise", *, snr=20.0, seed=3, channels=None, phases=PHASES_DEG, delays=DELAYS_S, dur=0.1):
    cap = simulate_radio(ARRAY, Emitter(kind, 10e3 if kind == "cw" else 0.0), center_hz=FC, fs_hz=FS, duration_s=dur,
                         snr_db=snr, phase_offsets_deg=phases, channel_delays_s=delays, reference=True, seed=seed)
    if channels is not None:
        cap.samples = cap.samples[:, :channels]
    write_sigmf(cap, path)
    return str(path)


def _source(path, *, center_hz=FC, seed=4):
    cap = simulate_radio(ARRAY, Emitter("cw", 10e3, math.radians(AZ), math.radians(EL)), center_hz=center_hz,
                         fs_hz=FS, duration_s=0.3, snr_db=20.0, phase_offsets_deg=PHASES_DEG,
                         channel_delays_s=DELAYS_S, seed=seed)
    write_sigmf(cap, path)
    return str(path)


def _angle_deg(e) -> float:
    u = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
    v = solver.direction_vector(math.radians(AZ), math.radians(EL))
    return math.degrees(math.acos(min(1.0, float(u @ v))))


def _errors(path, geometry):
    ests = list(locate_file(path, LocateOptions(geometry=geometry, speed_m_s=LIGHT, mode="continuous")))
    assert ests
    return [_angle_deg(e) if e.status == "ok" else math.inf for e in ests], ests


@pytest.mark.parametrize("seed", [3, 11])
def test_wideband_reference_recovers_phases_and_delays_within_their_std(tmp_path, seed):
    pc = C.measure_phase_cal(_reference(tmp_path / "ref.sigmf-meta", seed=seed), ARRAY)
    r = pc.response
    assert r.delay_s is not None and r.delay_std_s is not None
    true_ph = np.radians(PHASES_DEG)
    dph = np.angle(np.exp(1j * (r.phase_rad - true_ph)))
    z_ph = dph[1:] / r.phase_std_rad[1:]
    z_d = (r.delay_s - np.array(DELAYS_S))[1:] / r.delay_std_s[1:]
    # within a few std, and the std are not so large that this is empty: a tenth of a degree, a few ns
    assert np.all(np.abs(z_ph) < 4.0) and np.all(np.abs(z_d) < 4.0), (z_ph, z_d)
    assert np.all(r.phase_std_rad[1:] < math.radians(0.2)) and np.all(r.delay_std_s[1:] < 5e-9)
    assert r.phase_rad[0] == 0.0 and r.delay_s[0] == 0.0
    g = pc.corrected
    assert g.phase_cal_center_hz == FC
    assert np.allclose(g.phase_offsets_rad, r.phase_rad) and np.allclose(g.phase_cal_delays_s, r.delay_s)


def test_cw_reference_gives_the_phase_at_its_frequency_and_says_the_delay_is_not_measured(tmp_path):
    pc = C.measure_phase_cal(_reference(tmp_path / "cw.sigmf-meta", "cw"), ARRAY)
    r = pc.response
    assert r.delay_s is None and pc.corrected.phase_cal_delays_s is None
    assert any("NOT measured" in n for n in pc.notes)
    # the channel's phase at the CW's baseband frequency 10 kHz: phi_k - 2 pi f d_k
    want = np.radians(PHASES_DEG) - 2 * np.pi * 10e3 * np.array(DELAYS_S)
    dph = np.angle(np.exp(1j * (r.phase_rad - want)))
    assert np.all(np.abs(dph[1:]) < 4 * r.phase_std_rad[1:] + 1e-9), np.degrees(dph)


def test_equalise_spectrum_undoes_the_channel_response():
    rng = np.random.default_rng(0)
    f = np.linspace(-1e5, 1e5, 64)
    ph, d = rng.uniform(-3, 3, 4), rng.uniform(-1e-6, 1e-6, 4)
    X = rng.standard_normal((64, 4)) + 1j * rng.standard_normal((64, 4))
    H = np.exp(1j * (ph[None, :] - 2 * np.pi * f[:, None] * d[None, :]))
    assert np.allclose(dsp.equalise_spectrum(X * H, f, ph, d), X)
    assert np.allclose(dsp.equalise_spectrum(X * np.exp(1j * ph), f, ph), X)


def test_cw_source_is_accurate_with_the_calibrated_array_and_off_without(tmp_path):
    pc = C.measure_phase_cal(_reference(tmp_path / "ref.sigmf-meta"), ARRAY)
    src = _source(tmp_path / "src.sigmf-meta")
    err_cal, ests = _errors(src, pc.corrected)
    err_raw, _ = _errors(src, solver.load_array(ARRAY))
    # measured (seeds 3/4): 0.02-0.06 degrees with the calibration; without it the phase offsets point the
    # array elsewhere (118 degrees off here)
    assert max(err_cal) < 0.3, err_cal
    assert min(err_raw) > 20.0, err_raw
    assert all("carrier_phase" in e.flags and PHASE_CAL_OFF_CENTRE not in e.flags for e in ests)


def test_a_capture_tuned_elsewhere_is_flagged_and_warned(tmp_path):
    pc = C.measure_phase_cal(_reference(tmp_path / "ref.sigmf-meta"), ARRAY)
    src = _source(tmp_path / "src.sigmf-meta", center_hz=FC + 1e6)
    summary: dict = {}
    ests = list(locate_file(src, LocateOptions(geometry=pc.corrected, speed_m_s=LIGHT, mode="continuous"),
                            summary=summary))
    assert ests and all(PHASE_CAL_OFF_CENTRE in e.flags for e in ests)
    (w,) = summary["warnings"]
    assert "126 MHz" in w and "125 MHz" in w


def test_delay_offsets_are_not_corrected_twice(tmp_path):
    """An array whose delay_offsets_s already hold the channels' delays gets them reduced by what the
    equaliser now removes: the total delay correction stays the same."""
    base = solver.load_array(ARRAY)
    old = ArrayGeometry(base.positions_m, delay_offsets_s=[0.0, 4.5e-7, -1.0e-6, 2e-6])
    pc = C.measure_phase_cal(_reference(tmp_path / "ref.sigmf-meta"), old)
    g = pc.corrected
    assert np.allclose(g.delay_offsets_s + g.phase_cal_delays_s, old.delay_offsets_s, atol=1e-15)
    assert any("corrected twice" in n for n in pc.notes)


def test_json_round_trip_and_old_files_unchanged(tmp_path):
    base = solver.load_array(ARRAY)
    g = ArrayGeometry(base.positions_m, (0, 1, 2, 3), "x", phase_offsets_rad=np.radians(PHASES_DEG),
                      phase_cal_delays_s=DELAYS_S, phase_cal_center_hz=FC)
    p = tmp_path / "a.json"
    p.write_text(json.dumps(g.to_dict()))
    h = ArrayGeometry.from_json(p)
    assert np.allclose(h.phase_offsets_rad, g.phase_offsets_rad) and h.phase_cal_center_hz == FC
    assert np.array_equal(h.phase_cal_delays_s, g.phase_cal_delays_s)
    assert json.loads(p.read_text())["phase_offsets_deg"] == pytest.approx(list(PHASES_DEG))
    assert h.subset([0, 1, 3]).phase_offsets_rad.shape == (3,)
    plain = base.to_dict()
    assert not any(k.startswith("phase") for k in plain)
    assert ArrayGeometry.from_dict(plain).phase_offsets_rad is None


@pytest.mark.parametrize("extra, text", [
    ({"phase_offsets_deg": [0, 1]}, "phase_offsets_deg has 2 value(s) but the array has 4 sensors"),
    ({"phase_offsets_deg": [0, 1, 2, None]}, "phase_offsets_deg"),
    ({"phase_cal_center_hz": 1e8}, "give phase_offsets_rad (phase_offsets_deg in JSON) too"),
    ({"phase_offsets_deg": [0, 0, 0, 0], "phase_cal_center_hz": 0}, "phase_cal_center_hz must be"),
    ({"phase_offsets_deg": [0, 0, 0, 0], "phase_cal_delays_s": [0, 0, 0, 1.0]}, "phase_cal_delays_s[3] = 1"),
])
def test_bad_phase_cal_fields_are_refused(extra, text):
    d = {**solver.load_array(ARRAY).to_dict(), **extra}
    with pytest.raises(GeometryError) as exc:
        ArrayGeometry.from_dict(d)
    assert text in str(exc.value)


def test_cli_writes_the_calibrated_array_and_locate_uses_it(tmp_path, capsys):
    ref = _reference(tmp_path / "ref.sigmf-meta")
    out = tmp_path / "phase.json"
    assert main(["calibrate", "--phase-cal", ref, "--array", ARRAY, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "phase_deg" in text and "std_ns" in text and "(reference)" in text
    g = ArrayGeometry.from_json(out)
    assert g.phase_cal_center_hz == FC and g.phase_cal_delays_s is not None
    assert main(["calibrate", "--phase-cal", ref, "--array", ARRAY, "--format", "json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["delay_measured"] and len(d["phase_offsets_std_deg"]) == 4 and d["phase_cal_delays_std_s"][1] > 0


def _one_line_error(capsys, argv, text):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tetraloc: error:") and text in err[0], err


def test_cli_bad_references_give_one_line(tmp_path, capsys):
    wav = tmp_path / "ref.wav"
    sf.write(str(wav), np.random.default_rng(0).standard_normal((4800, 4)) * 0.1, 48000)
    _one_line_error(capsys, ["calibrate", "--phase-cal", str(wav), "--array", ARRAY], "is not a radio capture")
    three = _reference(tmp_path / "three.sigmf-meta", channels=3)
    _one_line_error(capsys, ["calibrate", "--phase-cal", three, "--array", ARRAY], "has 3 channel(s)")
    noise = simulate_radio(ARRAY, Emitter("noise", amplitude=0.0), center_hz=FC, fs_hz=FS, duration_s=0.1,
                           snr_db=None, reference=True, seed=1)
    noise.samples = (np.random.default_rng(2).standard_normal(noise.samples.shape)
                     + 1j * np.random.default_rng(3).standard_normal(noise.samples.shape))
    write_sigmf(noise, tmp_path / "noise.sigmf-meta")
    _one_line_error(capsys, ["calibrate", "--phase-cal", str(tmp_path / "noise.sigmf-meta"), "--array", ARRAY],
                    "no common reference")
    cap = simulate_radio(ARRAY, Emitter("noise"), center_hz=FC, fs_hz=FS, duration_s=0.1, reference=True)
    write_sigmf(cap, tmp_path / "real.sigmf-meta", datatype="rf32_le")
    _one_line_error(capsys, ["calibrate", "--phase-cal", str(tmp_path / "real.sigmf-meta"), "--array", ARRAY],
                    "holds real samples")
    _one_line_error(capsys, ["calibrate", "--array", ARRAY], "or --phase-cal")


def test_phase_calibration_from_the_command_line_alone(tmp_path, capsys):
    """The whole flow from the CLI: ``tetraloc synth --reference`` writes a common-reference capture with
    per-channel phases and delays, ``calibrate --phase-cal`` measures them, and a CW source with the same
    receivers is located with the calibrated array (and is ~170 deg off, inconsistent, without it)."""
    rx = ["--phase-offsets-deg", "0,35,-110,160", "--channel-delays-s", "0,4e-7,-1.2e-6,2e-6"]
    common = ["--array", "tetra:1", "--center-hz", "125e6", "--samplerate-hz", "250e3", "--duration-s", "0.3",
              "--snr-db", "20", *rx]
    ref, cw, cal = (str(tmp_path / n) for n in ("ref.sigmf-meta", "cw.sigmf-meta", "cal.json"))
    assert main(["synth", ref, "--signal", "noise", "--reference", "--azimuth-deg", "0", "--elevation-deg", "0",
                 "--seed", "1", *common]) == 0
    with open(tmp_path / "ref.json") as f:  # the truth file's command re-makes the capture, flags included
        assert "--reference --channel-delays-s 0,4e-7,-1.2e-6,2e-6" in json.load(f)["command"]
    assert main(["calibrate", "--phase-cal", ref, "--array", "tetra:1", "--out", cal]) == 0
    got = solver.load_array(cal)
    assert np.degrees(got.phase_offsets_rad) == pytest.approx([0, 35, -110, 160], abs=0.2)
    assert main(["synth", cw, "--signal", "cw", "--signal-hz", "20000", "--azimuth-deg", "40", "--elevation-deg",
                 "20", "--seed", "2", *common]) == 0
    capsys.readouterr()

    def located(array):
        assert main(["locate", cw, "--array", array, "--json"]) == 0
        return [json.loads(line) for line in capsys.readouterr().out.splitlines()]

    good, bad = located(cal), located("tetra:1")
    assert len(good) == 3 and all(e["status"] == "ok" for e in good)
    assert max(abs(e["azimuth_deg"] - 40) + abs(e["elevation_deg"] - 20) for e in good) < 0.2
    assert all(abs(e["azimuth_deg"] - 40) > 90 for e in bad)
