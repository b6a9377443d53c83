"""Radio captures (issue 15, part 1): SigMF and raw IQ readers, complex baseband through the core,
carrier phase, the FM-capture limiter, --height-m and the speed default."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tetraloc import dsp, solver
from tetraloc.pipelines.cli import main
from tetraloc.pipelines.files import locate_file
from tetraloc.pipelines.locate import LocateOptions
from tetraloc.pipelines.radio import RadioError, open_iq, open_sigmf
from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio, write_sigmf

from radio_signals import AZ, EL, C
from radio_signals import angle_err as _angle_err


def _cap(kind="cw", edge=1.0, fs=250e3, offset=10e3, dur=0.3, snr=20.0, **kw):
    return simulate_radio(f"tetra:{edge}", Emitter(kind, offset, AZ, EL, deviation_hz=kw.pop("dev", 5000.0)),
                          center_hz=125e6, fs_hz=fs, duration_s=dur, snr_db=snr, seed=kw.pop("seed", 1), **kw)


@pytest.mark.parametrize("datatype", ["cf32_le", "ci16_le", "ci8", "rf32_le"])
def test_sigmf_round_trip(tmp_path, datatype):
    cap = _cap(dur=0.05)
    truth = write_sigmf(cap, tmp_path / "x.sigmf-meta", datatype=datatype)
    for name in ("x.sigmf-meta", "x.sigmf-data", "x"):
        with open_sigmf(tmp_path / name) as f:
            assert (f.fs_hz, f.center_hz, f.n_channels, f.frames) == (250e3, 125e6, 4, cap.samples.shape[0])
            a = f.read(1000)
            b = f.read(10**9)
    x = np.concatenate([a, b]) / truth["file"]["scale"]
    want = cap.samples if datatype.startswith("c") else cap.samples.real
    assert x.dtype == (np.complex128 if datatype.startswith("c") else np.float64)
    tol = {"cf32_le": 1e-6, "ci16_le": 1e-4, "ci8": 2e-2, "rf32_le": 1e-6}[datatype]
    assert np.max(np.abs(x - want)) <= tol * np.max(np.abs(want))


def test_raw_iq_round_trip(tmp_path):
    cap = _cap(dur=0.02)
    p = tmp_path / "x.iq"
    cap.samples.astype(np.complex64).tofile(p)
    with open_iq(p, "cf32", 250e3, 125e6) as f:
        x = f.read(10**9)
    assert x.shape == cap.samples.shape and np.allclose(x, cap.samples, atol=1e-6)
    q = np.round(np.stack([cap.samples.real, cap.samples.imag], -1) / np.abs(cap.samples).max() * 16000)
    q.astype("<i2").tofile(p)
    with open_iq(p, "ci16", 250e3, None) as f:
        assert f.center_hz is None
        assert np.allclose(f.read(10**9) * 32768 / 16000 * np.abs(cap.samples).max(), cap.samples, atol=1e-3)


def _meta(tmp_path, **glob):
    cap = _cap(dur=0.01)
    write_sigmf(cap, tmp_path / "m.sigmf-meta")
    meta = json.loads((tmp_path / "m.sigmf-meta").read_text())
    for k, v in glob.items():
        if v is None:
            meta["global"].pop(k, None)
        else:
            meta["global"][k] = v
    (tmp_path / "m.sigmf-meta").write_text(json.dumps(meta))
    return tmp_path / "m.sigmf-meta"


@pytest.mark.parametrize("change, text", [
    ({"core:sample_rate": None}, "no core:sample_rate"),
    ({"core:num_channels": 1}, "core:num_channels = 1"),
    ({"core:datatype": "cf16_le"}, "datatype 'cf16_le' is not read"),
])
def test_sigmf_metadata_errors(tmp_path, change, text):
    with pytest.raises(RadioError, match=text):
        open_sigmf(_meta(tmp_path, **change))


def test_sigmf_short_and_unreadable(tmp_path, capsys):
    p = _meta(tmp_path)
    data = tmp_path / "m.sigmf-data"
    data.write_bytes(data.read_bytes()[:1000])
    with pytest.raises(RadioError, match="cut short"):
        open_sigmf(p)
    p.write_text("{not json")
    with pytest.raises(RadioError, match="unreadable"):
        open_sigmf(p)
    assert main(["locate", str(p), "--array", "tetra:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unreadable" in err[0]
    with pytest.raises(RadioError, match="does not exist"):
        open_sigmf(tmp_path / "none.sigmf-meta")
    with pytest.raises(RadioError, match="--samplerate-hz"):
        open_iq(data, "cf32", None, None)
    with pytest.raises(RadioError, match="not a raw IQ format"):
        open_iq(data, "cu4", 1e6, None)


def _locate(path, edge, **kw):
    o = LocateOptions(solver.load_array(f"tetra:{edge}"), C, mode="continuous", **kw)
    return list(locate_file(path, o))


def test_cw_carrier_phase_125mhz(tmp_path):
    """Edge 1 m at 125 MHz (0.42 wavelength): the carrier phase gives the delays, unambiguous."""
    cap = _cap("cw", snr=10.0, phase_offsets_deg=None)
    write_sigmf(cap, tmp_path / "cw.sigmf-meta")
    est = _locate(tmp_path / "cw.sigmf-meta", 1.0)
    assert len(est) == 3 and all(e.status == "ok" and "carrier_phase" in e.flags for e in est)
    errs = [_angle_err(e) for e in est]
    assert max(errs) < 0.3, errs  # measured 0.03-0.08 deg at 10 dB per channel over 0.1 s blocks
    assert all(0.01 < e.azimuth_std_deg < 0.2 for e in est)


def test_fm_by_envelope_gcc(tmp_path):
    """A wideband FM emitter on a 60 m tetrahedron (250 wavelengths): the envelope (GCC on complex
    baseband) delays are fine enough to pick the carrier phases' whole cycles (part 2, docs/method.md
    section 14.5; part 1 stopped at the envelope delays, median error under 2 deg)."""
    cap = _cap("fm", edge=60.0, fs=1e6, offset=0.0, dev=300e3, dur=0.3, snr=10.0)
    write_sigmf(cap, tmp_path / "fm.sigmf-meta")
    est = _locate(tmp_path / "fm.sigmf-meta", 60.0)
    assert all(e.status == "ok" and {"carrier_phase", "cycle_resolved"} <= set(e.flags) for e in est)
    assert not any("cycle_ambiguous" in e.flags for e in est)
    errs = [_angle_err(e) for e in est]
    assert max(errs) < 0.01, errs  # measured 0.0003-0.0012 deg (seeds 1-3); the envelope alone: ~1 deg


def test_baseband_pair_delays_exact():
    fs, n = 1e6, 8000
    rng = np.random.default_rng(0)
    m = rng.standard_normal(n + 200) + 1j * rng.standard_normal(n + 200)
    taus = np.array([0.0, 0.37e-6, -1.2e-6, 2.1e-6])
    f = np.fft.fftfreq(m.shape[0], 1 / fs)
    x = np.stack([np.fft.ifft(np.fft.fft(m) * np.exp(-2j * np.pi * f * t)) * np.exp(-2j * np.pi * 1e8 * t)
                  for t in taus], 1)[100:-100]
    pd = dsp.baseband_pair_delays(x, fs, max_lag_s=5e-6)
    i, j = pd.pairs.T
    assert np.allclose(pd.delays_s, taus[i] - taus[j], atol=2e-9)
    with pytest.raises(ValueError, match="complex"):
        dsp.baseband_pair_delays(x.real, fs)


def test_limiter_fm_capture(tmp_path):
    """An AM interferer 6 dB below the wanted FM emitter (co-channel, 1 kHz off its carrier):
    unit-modulus limiting (--limiter hard) captures the FM signal and lowers the direction error."""
    intf = Emitter("am", 1000.0, math.radians(200.0), math.radians(10.0), 10 ** (-6 / 20))
    cap = _cap("fm", offset=0.0, snr=20.0, dur=0.5, interferer=intf)
    write_sigmf(cap, tmp_path / "fm.sigmf-meta")
    plain = np.median([_angle_err(e) for e in _locate(tmp_path / "fm.sigmf-meta", 1.0)])
    hard = np.median([_angle_err(e) for e in _locate(tmp_path / "fm.sigmf-meta", 1.0, limiter="hard")])
    # measured: about 2.3 deg without, 0.3-0.5 deg with (ratio ~5)
    assert hard * 2.5 < plain, (plain, hard)


def test_height_on_sound_capture(tmp_path):
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture, write_capture

    cap = simulate_capture("tetra:0.5", 343.0, BandNoise(300.0, 8000.0), azimuth=0.5, elevation=math.radians(30),
                           fs_hz=48000.0, duration_s=0.3, snr_db=20.0)
    write_capture(cap, tmp_path / "s.wav")
    o = LocateOptions(solver.load_array("tetra:0.5"), 343.0, mode="continuous", height_m=50.0)
    est = [e for e in locate_file(tmp_path / "s.wav", o) if e.status == "ok"]
    assert est and all("range_from_height" in e.flags for e in est)
    for e in est:
        assert e.range_m == pytest.approx(50.0 / math.sin(math.radians(e.elevation_deg)))
        assert 90 < e.range_m < 110


def test_speed_default_message(tmp_path, capsys):
    write_sigmf(_cap(dur=0.25), tmp_path / "cw.sigmf-meta")
    assert main(["locate", str(tmp_path / "cw.sigmf-meta"), "--array", "tetra:1", "--format", "jsonl",
                 "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert "speed 299792458 m/s (the speed of light" in err
    assert "SigMF capture at 125 MHz" in err
    assert len(out.strip().splitlines()) == 3  # two blocks and the last quarter-full one
    # sound files still need it
    wav = tmp_path / "n.wav"
    import soundfile as sf

    sf.write(wav, np.zeros((4800, 4)), 48000)
    assert main(["locate", str(wav), "--array", "tetra:1"]) == 2
    assert "needs the speed of sound" in capsys.readouterr().err


def test_synth_cli_and_iq_locate(tmp_path, capsys):
    out = tmp_path / "am.sigmf-meta"
    assert main(["synth", str(out), "--array", "tetra:1", "--center-hz", "125e6", "--signal", "am",
                 "--signal-hz", "5000", "--azimuth-deg", "40", "--elevation-deg", "20", "--snr-db", "15",
                 "--samplerate-hz", "100000", "--duration-s", "0.3", "--phase-offsets-deg", "0,0,0,0"]) == 0
    truth = json.loads((tmp_path / "am.json").read_text())
    assert truth["emitter"]["signal"] == "am" and truth["command"].startswith("tetraloc synth")
    # the same samples as raw IQ
    with open_sigmf(out) as f:
        x = f.read(10**9)
    x.astype(np.complex64).tofile(tmp_path / "am.iq")
    capsys.readouterr()
    assert main(["locate", str(tmp_path / "am.iq"), "--iq", "cf32", "--samplerate-hz", "100000",
                 "--center-hz", "125e6", "--array", "tetra:1", "--format", "jsonl", "--no-progress"]) == 0
    rows = [json.loads(r) for r in capsys.readouterr().out.splitlines()]
    assert len(rows) == 3 and all(r["status"] == "ok" and "carrier_phase" in r["flags"] for r in rows)
    assert all(abs(r["azimuth_deg"] - 40) < 1 and abs(r["elevation_deg"] - 20) < 1 for r in rows)


def test_carrier_phase_std_is_the_scatter(tmp_path):
    """The std of carrier-phase directions is the noise's: RMS error over RMS std near 1 over 20 blocks
    (AM voice on the airfield's 1 m array, from az 117, el 0, where a tetrahedron's curvature is
    almost all tilt). Radio emitters are taken as far: the rooms' curvature
    profile (docs/method.md section 4.5), whose floor of ten apertures would be 10 m here, once
    widened these stds to 3-12 times the scatter."""
    cap = simulate_radio("tetra:1", Emitter("am", 2000.0, math.radians(117.0), 0.0), center_hz=121.5e6,
                         fs_hz=25e3, duration_s=2.0, snr_db=10.0, seed=5)
    write_sigmf(cap, tmp_path / "am.sigmf-meta")
    est = [e for e in _locate(tmp_path / "am.sigmf-meta", 1.0) if e.status == "ok"]
    assert len(est) >= 18 and all("carrier_phase" in e.flags for e in est)
    err = np.array([[e.azimuth_deg - 117.0, e.elevation_deg] for e in est])
    std = np.array([[e.azimuth_std_deg, e.elevation_std_deg] for e in est])
    ratio = float(np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(std**2)))
    assert 0.5 < ratio < 2.0, ratio
