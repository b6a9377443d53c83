"""Radio front end (issue 15, part 2c): the squelch of a keyed channel, first-arrival gating on the complex
envelope, real IF formats read as baseband, the radio CLI's bad inputs, and the detection test on complex noise."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.signal import hilbert

from tetraloc import dsp, solver
from tetraloc.errors import InputError
from tetraloc.pipelines import _cli_locate
from tetraloc.pipelines.cli import main
from tetraloc.pipelines.core import BlockCore
from tetraloc.pipelines.files import locate_file
from tetraloc.pipelines.locate import LocateError, LocateOptions
from tetraloc.pipelines.radio import RadioError, open_iq, open_sigmf
from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio, write_sigmf

from radio_signals import AZ, EL, C
from radio_signals import angle_err as _angle_err


def _opts(edge=1.0, **kw):
    return LocateOptions(solver.load_array(f"tetra:{edge}"), C, mode="continuous", **kw)


# -- the squelch ------------------------------------------------------------------------------------------------
def _squelch_naive(powers, open_db, hyst, history, floor=None):
    """Reference: the floor the least of the last ``history`` powers (current included), hysteresis."""
    out, is_open = [], False
    for i, p in enumerate(powers):
        f = floor if floor is not None else min(powers[max(0, i - history + 1): i + 1])
        level = 10 * math.log10(p / f)
        is_open = level >= (open_db - hyst if is_open else open_db)
        out.append(is_open)
    return out


def test_squelch_against_reference():
    rng = np.random.default_rng(5)
    powers = list(np.exp(rng.normal(0, 0.8, 300)) * np.where(rng.random(300) < 0.3, 10.0, 1.0))
    for open_db, hyst, history in ((6.0, 3.0, 20), (3.0, 0.0, 1), (10.0, 9.0, 300)):
        got = dsp.squelch_blocks(powers, open_db, hysteresis_db=hyst, history=history)
        assert got.tolist() == _squelch_naive(powers, open_db, hyst, history)
    got = dsp.squelch_blocks(powers, 6.0, noise_power=0.5)
    assert got.tolist() == _squelch_naive(powers, 6.0, 3.0, 1, floor=0.5)


def test_squelch_hysteresis_and_power():
    sq = dsp.Squelch(6.0, hysteresis_db=3.0)
    levels = [0.0, 7.0, 4.0, 2.9, 5.0, 6.0]  # dB over a floor of 1: opens at 6, stays open down to 3
    got = [sq.update_power(1.0 if lv == 0 else 10 ** (lv / 10)).open for lv in levels]
    assert got == [False, True, True, False, False, True]
    d = sq.update_power(10.0)
    assert d.noise_power == 1.0 and d.level_db == pytest.approx(10.0)
    # envelope power: |x|^2 for complex, x^2 for real, averaged over samples and channels
    z = np.full((10, 4), 3 + 4j)
    assert dsp.block_power(z) == pytest.approx(25.0)
    assert dsp.block_power(np.full((10, 2), -2.0)) == pytest.approx(4.0)
    with pytest.raises(InputError, match="never close"):
        dsp.Squelch(3.0, hysteresis_db=3.0)
    with pytest.raises(InputError, match="history"):
        dsp.Squelch(6.0, history=0)
    with pytest.raises(LocateError, match="--squelch-db"):
        _opts(squelch_db=-3.0)


def test_squelch_keyed_am_voice(tmp_path):
    """An AM voice keyed 0.5 s on / 0.5 s off at 10 dB SNR, with a weak CW interferer (20 dB below it, another
    direction) always on. Without the squelch the off-blocks are answered: from the fallback window reaching
    back into the last over, or at the interferer; with it (6 dB) every off-block is "no source" (squelch)
    and every on-block is located."""
    intf = Emitter("cw", -8000.0, math.radians(200.0), math.radians(-10.0), 0.1)
    keyed = Emitter("am", 5000.0, AZ, EL, key_on_s=0.5, key_off_s=0.5, key_start_s=0.3)
    cap = simulate_radio("tetra:1", keyed, center_hz=125e6, fs_hz=40e3, duration_s=3.3, snr_db=10.0, seed=2,
                         interferer=intf)
    write_sigmf(cap, tmp_path / "k.sigmf-meta")

    def on_fraction(i):
        t = 0.1 * i + np.arange(100) / 1000.0 - 0.3
        return float(np.mean((t >= 0) & (np.mod(t, 1.0) < 0.5)))

    plain = list(locate_file(tmp_path / "k.sigmf-meta", _opts()))
    sq = list(locate_file(tmp_path / "k.sigmf-meta", _opts(squelch_db=6.0)))
    frac = [on_fraction(i) for i in range(len(sq))]
    on = [i for i, f in enumerate(frac) if f == 1.0]
    off = [i for i, f in enumerate(frac) if f == 0.0]
    assert len(on) == 15 and len(off) == 18  # three blocks before the first key-up
    # without: off-blocks give directions (the interferer's, or the last over's from the fallback window)
    answered = [plain[i] for i in off if plain[i].status == "ok"]
    assert len(answered) >= 10, [plain[i].reason for i in off]
    assert any(_angle_err(e, 200.0, -10.0) < 3.0 for e in answered)
    # with: squelched, saying so with the levels; the on-blocks located as before
    for i in off:
        assert sq[i].status == "no_source" and sq[i].reason.startswith("squelch closed: block power"), sq[i].reason
        assert "dB over the noise floor" in sq[i].reason and "--squelch-db" in sq[i].reason
    for i in on:
        assert sq[i].status == "ok" and _angle_err(sq[i]) < 1.0, (i, sq[i].reason)


# -- first-arrival gating on the complex envelope ------------------------------------------------------------------
def test_complex_envelope_gate_rejects_multipath():
    """Key-up of a carrier at 10 MHz sampling, a reflection 3 us later (0.8 of the direct amplitude, another
    direction): the pair phases over the gate (leading edge + transit + 2 us) give the direct path's delays;
    over the whole block the reflection pulls them by tens of picoseconds."""
    fs, fc, fo, n, t0 = 10e6, 125e6, 0.4e6, 4000, 1000
    g = solver.load_array("tetra:1")
    pos = g.centred_m
    tau = -(pos @ solver.direction_vector(AZ, EL)) / C
    tau_r = -(pos @ solver.direction_vector(math.radians(250.0), math.radians(-30.0))) / C + 3e-6
    t = np.arange(n) / fs
    rng = np.random.default_rng(3)

    def path(delays, a, ph):
        on = (t[:, None] - t0 / fs - delays[None, :]) >= 0
        return a * on * np.exp(2j * np.pi * fo * (t[:, None] - delays[None, :])
                               - 2j * np.pi * fc * delays[None, :] + 1j * ph)

    x = path(tau, 1.0, 0.0) + path(tau_r, 0.8, 1.0)
    x += 0.02 * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape))
    gt = dsp.gate(x, fs, g.max_transit_s(C), margin_s=2 / fs, window_s=2e-6, pre_s=0.0, smooth_s=2e-7)
    assert gt is not None and abs(gt.first_sample - t0) <= 2
    assert gt.stop - gt.start <= 25  # transit (3 ns) + margin + 2 us at 10 MHz

    pairs = dsp.channel_pairs(4)
    truth = tau[pairs[:, 0]] - tau[pairs[:, 1]]

    def pair_delays(y):
        ph = np.angle(np.sum(y[:, pairs[:, 0]] * np.conj(y[:, pairs[:, 1]]), axis=0))
        return -ph / (2 * np.pi * (fc + fo))

    gated = np.max(np.abs(pair_delays(gt.apply(x)[2:]) - truth))
    whole = np.max(np.abs(pair_delays(x[t0 + 40:]) - truth))
    assert gated < 30e-12 < 300e-12 < whole, (gated, whole)  # measured 10 ps against 2.2 ns
    with pytest.raises(InputError, match="zero crossings"):
        dsp.first_arrivals(x, fs, mode="zero_crossing")


def test_key_up_gate_in_locate_keeps_the_direct_path():
    """``gate_s`` with the squelch: the key-up block's carrier phases come from the first microseconds
    after the first arrival, before a reflection 3 us later (0.8 of the direct amplitude): 0.16 deg off
    (measured); over the whole block, or a 10 us gate, the two paths fit no single direction."""
    fs, fc, fo, bn = 10e6, 125e6, 0.4e6, 10_000
    g = solver.load_array("tetra:1")
    pos = g.centred_m
    tau = -(pos @ solver.direction_vector(AZ, EL)) / C
    tau_r = -(pos @ solver.direction_vector(math.radians(250.0), math.radians(-30.0))) / C + 3e-6
    n, t0 = 5 * bn, 3 * bn + 4000  # three blocks of noise, then the key-up inside the fourth
    t = np.arange(n) / fs
    rng = np.random.default_rng(3)

    def path(delays, a, ph):
        on = (t[:, None] - t0 / fs - delays[None, :]) >= 0
        return a * on * np.exp(2j * np.pi * fo * (t[:, None] - delays[None, :]) - 2j * np.pi * fc * delays[None, :]
                               + 1j * ph)

    x = path(tau, 1.0, 0.0) + path(tau_r, 0.8, 1.0)
    x += 0.02 * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape))

    def key_up(**kw):
        o = _opts(center_hz=fc, signal_hz=fo, block_s=bn / fs, fallback_s=None, squelch_db=6.0, **kw)
        core = BlockCore(o, fs, 4, "continuous")
        est = core.feed(x) + core.flush()
        assert [e.status for e in est[:3]] == ["no_source"] * 3  # squelched noise
        return est[3]

    gated, whole, late = key_up(gate_s=2e-6), key_up(), key_up(gate_s=1e-5)
    assert gated.status == "ok" and "gated" in gated.flags and _angle_err(gated) < 0.5, _angle_err(gated)
    # the whole block, and a gate long enough to hold the reflection, fit no single direction
    assert whole.status == late.status == "no_source" and "inconsistent" in whole.flags + late.flags
    with pytest.raises(LocateError, match="give squelch_db too"):
        _opts(gate_s=1e-6)


# -- real IF samples --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt, elem, scale", [("rf32", "<f4", 1.0), ("ri16", "<i2", 2.0 ** -15),
                                               ("ri8", "i1", 2.0 ** -7)])
def test_raw_real_formats(tmp_path, fmt, elem, scale):
    rng = np.random.default_rng(0)
    x = np.clip(rng.standard_normal((3000, 4)) * 0.2, -0.99, 0.99)
    q = x if elem == "<f4" else np.round(x / scale)
    p = tmp_path / "x.raw"
    q.astype(elem).tofile(p)
    with open_iq(p, fmt, 48e3, None) as f:
        assert f.frames == 3000 and not f.is_complex and f.real_samples
        got = f.read(10**6)
    assert got.dtype == np.float64 and np.allclose(got, q.astype(elem).astype(np.float64) * scale)
    # as baseband: the analytic signal, read in any pieces, against scipy's (FFT) one away from the ends
    for piece in (7, 1000, 10**6):
        with open_iq(p, fmt, 48e3, None, real_as_baseband=True) as f:
            assert f.is_complex
            parts = []
            while (b := f.read(piece)).shape[0]:
                parts.append(b)
        z = np.concatenate(parts)
        assert z.shape == (3000, 4) and np.array_equal(z.real, got)
    ref = hilbert(got - got.mean(0), axis=0)
    band = np.fft.fftfreq(3000)
    keep = (np.abs(band) > 0.03) & (np.abs(band) < 0.47)  # the transformer's band
    zf, rf = np.fft.fft(z - z.mean(0), axis=0), np.fft.fft(ref, axis=0)
    assert np.linalg.norm((zf - rf)[keep]) < 0.05 * np.linalg.norm(rf[keep])


def test_real_if_sigmf_located_with_limiter(tmp_path):
    """Real IF samples (the in-phase part of a capture whose emitters sit at +60 kHz): as real samples the
    phases are RF phases, not delays at the IF, and nothing is located; read as their analytic signal they
    are complex baseband about core:frequency. An AM interferer 6 dB below the FM emitter: --limiter hard
    and soft on the real IF (unit modulus of its analytic signal) lower the direction error."""
    intf = Emitter("am", 61e3, math.radians(200.0), math.radians(10.0), 10 ** (-6 / 20))
    cap = simulate_radio("tetra:1", Emitter("fm", 60e3, AZ, EL, deviation_hz=5000.0), center_hz=125e6,
                         fs_hz=250e3, duration_s=0.3, snr_db=20.0, seed=1, interferer=intf)
    write_sigmf(cap, tmp_path / "r.sigmf-meta", datatype="rf32_le")
    as_real = list(locate_file(open_sigmf(tmp_path / "r.sigmf-meta"), _opts()))
    assert all(e.status != "ok" for e in as_real)
    # a path is read as the CLI reads it: the analytic signal
    by_path = list(locate_file(tmp_path / "r.sigmf-meta", _opts()))
    assert by_path and all(e.status == "ok" and "carrier_phase" in e.flags for e in by_path)

    def errs(limiter):
        est = list(locate_file(open_sigmf(tmp_path / "r.sigmf-meta", real_as_baseband=True), _opts(limiter=limiter)))
        assert all(e.status == "ok" and "carrier_phase" in e.flags for e in est), [e.reason for e in est]
        return float(np.median([_angle_err(e) for e in est]))

    plain, hard, soft = errs(None), errs("hard"), errs("soft")
    assert hard * 2 < plain and soft < plain, (plain, hard, soft)  # measured ~2.7, ~0.4, ~0.9 deg


# -- the radio CLI's bad inputs -----------------------------------------------------------------------------------
def _iq(tmp_path, n=5000, fmt="<f4", complex_=True):
    rng = np.random.default_rng(1)
    p = tmp_path / "x.iq"
    (rng.standard_normal((n, 8 if complex_ else 4)) * 0.1).astype(fmt).tofile(p)
    return p


def _one_line(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tetraloc: error:"), err
    for w in words:
        assert w in err[0], err[0]
    return err[0]


def test_cli_closes_capture_when_options_fail(tmp_path, capsys, monkeypatch):
    """The radio capture is opened first (its metadata errors are the line said); an option or geometry
    check that fails after it must still close it."""
    opened = []

    def spy(*a, **kw):
        rc = open_iq(*a, **kw)
        opened.append(rc)
        return rc

    monkeypatch.setattr(_cli_locate, "open_iq", spy)
    p = _iq(tmp_path)
    base = ["locate", str(p), "--iq", "cf32", "--samplerate-hz", "10000", "--array", "tetra:1", "--no-progress"]
    for extra, words in ((["--channels", "0,1,2,7"], ("only 4 channel",)),
                         (["--squelch-db", "-1"], ("--squelch-db",)),
                         (["--block-s", "-1"], ("block length",)),
                         (["--band-hz", "0:9000"], ("leaves the -5000..5000 Hz",))):
        assert main(base + extra) == 2
        _one_line(capsys, *words)
        assert opened[-1]._fh.closed
    assert len(opened) == 4


@pytest.mark.parametrize("case, words", [
    ("sigmf_no_rate", ("no core:sample_rate",)),
    ("sigmf_two_channels", ("core:num_channels = 2",)),
    ("sigmf_short", ("cut short",)),
    ("iq_no_rate", ("--samplerate-hz",)),
    ("iq_missing", ("does not exist",)),
    ("iq_bad_centre", ("--center-hz",)),
    ("iq_empty", ("no samples",)),
    ("wav_with_rate", ("are for radio captures",)),
])
def test_cli_bad_radio_input_one_line(tmp_path, capsys, case, words):
    cap = simulate_radio("tetra:1", Emitter("cw", 1000.0, AZ, EL), center_hz=125e6, fs_hz=10e3, duration_s=0.05,
                         snr_db=20.0)
    meta = tmp_path / "m.sigmf-meta"
    write_sigmf(cap, meta)
    doc = json.loads(meta.read_text())
    args = ["locate", str(meta)]
    if case == "sigmf_no_rate":
        del doc["global"]["core:sample_rate"]
    elif case == "sigmf_two_channels":
        doc["global"]["core:num_channels"] = 2
    elif case == "sigmf_short":
        data = tmp_path / "m.sigmf-data"
        data.write_bytes(data.read_bytes()[:4000])
    elif case.startswith("iq"):
        p = _iq(tmp_path)
        if case == "iq_missing":
            p = tmp_path / "none.iq"
        if case == "iq_empty":
            p.write_bytes(b"")
        args = ["locate", str(p), "--iq", "ci16"] + ([] if case == "iq_no_rate" else ["--samplerate-hz", "1e4"])
        if case == "iq_bad_centre":
            args += ["--center-hz", "-5"]
    elif case == "wav_with_rate":
        import soundfile as sf

        sf.write(tmp_path / "n.wav", np.zeros((4800, 4)), 48000)
        args = ["locate", str(tmp_path / "n.wav"), "--samplerate-hz", "48000"]
    meta.write_text(json.dumps(doc))
    assert main(args + ["--array", "tetra:1", "--no-progress"]) == 2
    _one_line(capsys, *words)


def test_negative_band(tmp_path, capsys):
    """A baseband band below 0 Hz: taken for complex captures (with or without a centre frequency), refused
    in one line for real samples (a sound file; the options on real blocks)."""
    cap = simulate_radio("tetra:1", Emitter("fm", -2000.0, AZ, EL, deviation_hz=1000.0), center_hz=125e6,
                         fs_hz=20e3, duration_s=0.2, snr_db=20.0, seed=4)
    p = tmp_path / "x.iq"
    cap.samples.astype(np.complex64).tofile(p)
    for centre in ([], ["--center-hz", "125e6"]):
        assert main(["locate", str(p), "--iq", "cf32", "--samplerate-hz", "20000", "--array", "tetra:1",
                     *(["--band-hz", "-5000:1000"] if centre else ["--band-hz=-5000:1000"]), "--format", "jsonl",
                     "--no-progress", "--mode", "continuous", *centre]) == 0
        rows = [json.loads(r) for r in capsys.readouterr().out.splitlines()]
        assert len(rows) == 2 and all(r["status"] == "ok" for r in rows), rows
    import soundfile as sf

    sf.write(tmp_path / "n.wav", np.zeros((4800, 4)), 48000)
    assert main(["locate", str(tmp_path / "n.wav"), "--array", "tetra:1", "--speed-m-s", "343",
                 "--band-hz", "-20000:20000"]) == 2
    _one_line(capsys, "below 0 Hz", "complex baseband")
    with pytest.raises(LocateError, match="below 0 Hz, but the samples are real"):
        list(locate_file(tmp_path / "n.wav", LocateOptions(solver.load_array("tetra:1"), 343.0,
                                                           band_hz=(-2000.0, 2000.0))))
    with pytest.raises(LocateError, match="LO < HI"):
        _opts(band_hz=(5.0, -5.0))


def test_real_raw_iq_cli(tmp_path, capsys):
    cap = simulate_radio("tetra:1", Emitter("fm", 60e3, AZ, EL, deviation_hz=5000.0), center_hz=125e6,
                         fs_hz=250e3, duration_s=0.2, snr_db=20.0, seed=6)
    p = tmp_path / "x.raw"
    (cap.samples.real / np.abs(cap.samples.real).max() * 20000).astype("<i2").tofile(p)
    assert main(["locate", str(p), "--iq", "ri16", "--samplerate-hz", "250000", "--center-hz", "125e6",
                 "--array", "tetra:1", "--format", "jsonl", "--no-progress", "--limiter", "hard"]) == 0
    rows = [json.loads(r) for r in capsys.readouterr().out.splitlines()]
    assert len(rows) == 2 and all(r["status"] == "ok" and "carrier_phase" in r["flags"] for r in rows)
    assert all(abs(r["azimuth_deg"] - 40) < 1 and abs(r["elevation_deg"] - 20) < 1 for r in rows)
    with pytest.raises(RadioError, match="not a raw IQ format"):
        open_iq(p, "rf16", 1e3, None)


# -- the detection test on complex noise -----------------------------------------------------------------------
def test_false_alarm_rate_complex_noise():
    """Noise alone, four complex channels: at most pfa of the 0.1 s blocks pass the detection test
    (binomial limits; here 0.05 over 400 blocks: 20 +- 4.4). The threshold is that of the maximum
    of |GCC|, a Rayleigh envelope (docs/method.md section 14.9): with the real correlation's,
    198 of 200 blocks passed. It errs on the safe side (5 of 400 measured), not by orders."""
    fs, pfa, nblk = 20e3, 0.05, 400
    core = BlockCore(_opts(pfa=pfa, fallback_s=None, center_hz=125e6), fs, 4, "continuous")
    rng = np.random.default_rng(7)
    x = (rng.standard_normal((nblk * 2000, 4)) + 1j * rng.standard_normal((nblk * 2000, 4))) / np.sqrt(2)
    est = core.feed(x) + core.flush()
    passed = sum(not (e.reason or "").startswith("no coherent source") for e in est)
    sd = math.sqrt(nblk * pfa * (1 - pfa))
    assert nblk * pfa / 10 <= passed <= nblk * pfa + 4 * sd, (passed, nblk * pfa)


def test_synth_keyed_emitter_and_its_bad_options(tmp_path, capsys):
    """``tetraloc synth --key-s ON,OFF`` keys the emitter (the squelch's test case from the command line);
    malformed --key-s / --channel-delays-s get one line and exit 2."""
    out = str(tmp_path / "k.sigmf-meta")
    base = ["synth", out, "--array", "tetra:1", "--signal", "am", "--signal-hz", "10000", "--azimuth-deg", "40",
            "--elevation-deg", "20", "--center-hz", "125e6", "--samplerate-hz", "50e3", "--duration-s", "1",
            "--snr-db", "10", "--seed", "3"]
    assert main([*base, "--key-s", "0.5,0.5"]) == 0
    with open(tmp_path / "k.json") as f:
        truth = json.load(f)
    assert truth["emitter"]["key_on_s"] == 0.5 and truth["emitter"]["key_off_s"] == 0.5
    x = open_sigmf(out).read(50_000)
    p = np.mean(np.abs(x) ** 2, axis=1)
    assert np.mean(p[5_000:20_000]) > 5 * np.mean(p[30_000:45_000])  # on, then off
    capsys.readouterr()
    for opt, val, word in [("--key-s", "0.5", "2 comma-separated"), ("--key-s", "0,1", "ON > 0"),
                           ("--channel-delays-s", "1,2,x,4", "4 comma-separated")]:
        assert main([*base, "--force", opt, val]) == 2
        _one_line(capsys, opt, word)


def test_raw_iq_not_a_whole_number_of_frames_is_refused(tmp_path, capsys):
    """A raw IQ file whose size is no whole number of frames is a wrong --iq format or channel count:
    one line and exit 2 (it was cut to whole frames without a word)."""
    p = tmp_path / "odd.iq"
    (np.random.default_rng(1).standard_normal(8 * 1000 + 3) * 0.1).astype("<f4").tofile(p)
    assert main(["locate", str(p), "--iq", "cf32", "--samplerate-hz", "1e5", "--center-hz", "1e8",
                 "--array", "tetra:1"]) == 2
    _one_line(capsys, "not a whole number", "32-byte frames", "--iq")
