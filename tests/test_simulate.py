"""Tests of the capture simulator (pipelines.simulate) and `tetraloc synth`.

The references here are independent of the simulator: delays and gains come
from numpy norms of the positions, waveforms from their closed forms, and
delays are measured back from the samples by the phase slope of the cross
spectrum.
"""

from __future__ import annotations

import json
import math
import os
import shlex

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from tetraloc import solver
from tetraloc.pipelines import cli
from tetraloc.pipelines import simulate as S

DATA = os.path.join(os.path.dirname(__file__), os.pardir, "data")

# The sampled closed-form Hann burst is not strictly band-limited: its f^-3
# sidelobes above fs/2 fold back. For f0 = fs/32 and a 4 ms burst at 192 kHz
# the folded part is measured at 5e-8 of the peak (2.6e-6 at 48 kHz); the
# simulator's own error is round-off (1e-12). 1e-6 of the peak corresponds to
# a timing error of 1e-6 / (2 pi f0) = 2.7e-11 s = 5e-6 sample.
ALIAS_TOL = 1e-6
# The brief's requirement for a delay measured back from a broadband capture;
# the Hann-windowed phase slope measures 1e-8 sample on these captures.
FRAC_DELAY_TOL_SAMPLES = 1e-3


def _hann_ping_ref(t, sig):
    """Closed-form ping train at times t (s)."""
    out = np.zeros_like(t)
    for start in sig.pulse_starts(float(t.min()) - 1.0, float(t.max()) + 1.0):
        tau = t - start
        out += S.pulse_window(tau / sig.pulse_s, sig.window, sig.taper) * np.sin(2 * np.pi * sig.f0_hz * tau)
    return out


def _geometry_delays(p, positions, centroid, c):
    """Independent reference: (|p - s_k| - |p - centroid|) / c and |p - centroid| / |p - s_k|."""
    L = np.linalg.norm(p - positions, axis=1)
    D = np.linalg.norm(p - centroid)
    return (L - D) / c, D / L


def _phase_slope_delays(y, fs, lo_hz, hi_hz):
    """Delay of each channel relative to channel 0 (s) from the cross-spectrum phase slope (Hann window)."""
    n = y.shape[0]
    X = np.fft.rfft(y * np.hanning(n)[:, None], axis=0)
    f = np.fft.rfftfreq(n, 1 / fs)
    band = (f > lo_hz) & (f < hi_hz)
    om = 2 * np.pi * f[band]
    out = [0.0]
    for k in range(1, y.shape[1]):
        cs = X[band, k] * np.conj(X[band, 0])
        ph = np.unwrap(np.angle(cs))
        w = np.abs(cs)
        out.append(float(-np.sum(w * om * ph) / np.sum(w * om * om)))
    return np.array(out)


# -- exact fractional delay ---------------------------------------------------------------
def test_fractional_delay_integer_shift_is_exact():
    rng = np.random.default_rng(1)
    x = np.zeros(500)
    x[100:300] = rng.standard_normal(200)
    y = S.fractional_delay(x, 7.0)
    err = np.max(np.abs(y[7:] - x[:-7]))
    assert err < 1e-12, f"integer delay error {err:.2e}"


def test_fractional_delay_matches_closed_form():
    fs, f0 = 192_000.0, 6_000.0
    n = 4000
    t = np.arange(n) / fs
    sig = S.Ping(f0_hz=f0, pulse_s=0.004, period_s=1.0, first_s=0.005, window="hann")
    x = _hann_ping_ref(t, sig)
    for d in (0.37, -2.81, 15.5):
        y = S.fractional_delay(x, d)
        err = np.max(np.abs(y - _hann_ping_ref(t - d / fs, sig)))
        assert err < ALIAS_TOL, f"delay {d} samples: error {err:.2e} of the peak"


def test_odd_fast_length():
    for n in (1, 2, 100, 12345, 1_000_003):
        N = S.odd_fast_length(n)
        assert N >= n and N % 2 == 1 and N < 2 * n + 10
        r = N
        for p in (3, 5, 7):
            while r % p == 0:
                r //= p
        assert r == 1


# -- propagation --------------------------------------------------------------------------
@pytest.mark.parametrize("range_m", [1.0, 3.0, 50.0])
def test_ping_capture_is_exact_spherical_wavefront(range_m):
    fs, c = 192_000.0, 343.0
    g = solver.regular_tetrahedron(0.5)
    sig = S.Ping(f0_hz=fs / 32, pulse_s=0.004, period_s=0.01, first_s=0.002, window="hann")
    az, el = math.radians(130.0), math.radians(-25.0)
    cap = S.simulate_capture(g, c, sig, azimuth=az, elevation=el, range_m=range_m, fs_hz=fs, duration_s=0.02)
    p = range_m * solver.direction_vector(az, el)
    delay, gain = _geometry_delays(p, g.positions_m, g.centroid_m, c)
    t = np.arange(cap.n_samples) / fs
    for k in range(4):
        err = np.max(np.abs(cap.clean[:, k] - gain[k] * _hann_ping_ref(t - delay[k], sig)))
        assert err < ALIAS_TOL, f"range {range_m} m, channel {k}: error {err:.2e} of the peak"
    np.testing.assert_allclose(cap.truth["delay_s"], delay, rtol=0, atol=1e-15)
    np.testing.assert_allclose(cap.truth["spreading_gain"], gain, rtol=1e-13)


@settings(max_examples=15)
@given(
    az=st.floats(0.0, 2 * math.pi),
    el=st.floats(-1.5, 1.5),
    log_r=st.floats(-0.2, 6.0),
)
def test_truth_delays_are_the_forward_model(az, el, log_r):
    """The truth's direct-path delays are the solver's exact range differences / c, for any source."""
    c = 1482.0
    g = solver.regular_tetrahedron(0.05)
    r = 10.0**log_r
    cap = S.simulate_capture(g, c, S.Ping(f0_hz=10_000.0, period_s=0.01, first_s=0.001), azimuth=az, elevation=el,
                             range_m=r, fs_hz=96_000.0, duration_s=0.006)
    rd = solver.range_differences(r * solver.direction_vector(az, el), g)
    np.testing.assert_allclose(np.array(cap.truth["delay_s"]) * c, rd, rtol=0, atol=1e-12 * g.aperture_m)
    assert cap.truth["azimuth_deg"] == pytest.approx(math.degrees(az) % 360, abs=1e-9)
    assert cap.truth["elevation_deg"] == pytest.approx(math.degrees(el), abs=1e-9)


def test_plane_wave_is_the_far_limit():
    g = solver.regular_tetrahedron(0.5)
    sig = S.BandNoise(200.0, 20_000.0)
    kw = dict(azimuth=math.radians(300.0), elevation=math.radians(20.0), fs_hz=48_000.0, duration_s=0.05)
    far = S.simulate_capture(g, 343.0, sig, range_m=1e9, **kw)
    inf = S.simulate_capture(g, 343.0, sig, **kw)
    assert inf.truth["plane_wave"] and inf.truth["range_m"] is None
    ff = solver.far_field_range_differences(solver.direction_vector(kw["azimuth"], kw["elevation"]), g) / 343.0
    np.testing.assert_allclose(inf.truth["delay_s"], ff, rtol=0, atol=1e-15)
    # near-field correction at 1e9 m is R^2 / (2 r c) ~ 1e-13 s
    np.testing.assert_allclose(far.truth["delay_s"], inf.truth["delay_s"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("range_m", [math.inf, 1.0])
def test_broadband_delay_measured_back_by_phase_slope(range_m):
    fs, c = 48_000.0, 343.0
    cap = S.simulate_capture("tetra:0.1", c, S.BandNoise(200.0, 20_000.0), azimuth=math.radians(200.0),
                             elevation=math.radians(-20.0), range_m=range_m, fs_hz=fs, duration_s=1.0, seed=3)
    d = np.array(cap.truth["delay_s"])
    measured = _phase_slope_delays(cap.clean, fs, 300.0, 19_000.0)
    err = np.max(np.abs(measured - (d - d[0]))) * fs
    assert err < FRAC_DELAY_TOL_SAMPLES, f"measured delay error {err:.2e} sample"


def test_delay_error_is_an_exact_fractional_shift():
    fs = 192_000.0
    sig = S.Ping(f0_hz=fs / 32, pulse_s=0.004, period_s=0.01, first_s=0.002, window="hann")
    extra = np.array([0.0, 0.0, 0.25 / fs, -1.7 / fs])
    kw = dict(azimuth=0.3, elevation=0.2, range_m=5.0, fs_hz=fs, duration_s=0.01)
    a = S.simulate_capture("tetra:0.5", 343.0, sig, **kw)
    b = S.simulate_capture("tetra:0.5", 343.0, sig, delay_error_s=extra, gain_error_db=[0, 6.0, 0, -3.0], **kw)
    t = np.arange(a.n_samples) / fs
    d, g = np.array(a.truth["delay_s"]), np.array(a.truth["spreading_gain"])
    for k, gdb in enumerate([0, 6.0, 0, -3.0]):
        ref = 10 ** (gdb / 20) * g[k] * _hann_ping_ref(t - d[k] - extra[k], sig)
        err = np.max(np.abs(b.clean[:, k] - ref))
        assert err < ALIAS_TOL, f"channel {k}: error {err:.2e}"
    np.testing.assert_allclose(b.truth["delay_s"], d + extra, atol=1e-18)


def test_position_errors_move_the_sensors():
    g = solver.regular_tetrahedron(0.5)
    sig = S.Ping(f0_hz=5_000.0, period_s=0.01, first_s=0.002)
    cap = S.simulate_capture(g, 343.0, sig, azimuth=1.0, elevation=0.1, range_m=2.0, fs_hz=48_000.0,
                             duration_s=0.01, position_error_m=0.003)
    off = np.array(cap.truth["position_error_m"])
    true = np.array(cap.truth["true_positions_m"])
    np.testing.assert_allclose(true, g.positions_m + off, atol=1e-15)
    assert 0 < np.max(np.abs(off)) < 5 * 0.003
    p = np.array(cap.truth["source_position_m"])
    delay, gain = _geometry_delays(p, true, g.centroid_m, 343.0)
    np.testing.assert_allclose(cap.truth["delay_s"], delay, atol=1e-15)
    np.testing.assert_allclose(cap.truth["spreading_gain"], gain, rtol=1e-12)
    # the nominal range differences the solver should see are those of the nominal array
    np.testing.assert_allclose(cap.truth["nominal_range_differences_m"], solver.range_differences(p, g), atol=1e-14)


def test_channel_map_routes_sensors():
    g = solver.ArrayGeometry(solver.regular_tetrahedron(0.5).positions_m, channels=(3, 2, 0, 1))
    sig = S.Ping(f0_hz=5_000.0, period_s=0.01, first_s=0.002)
    kw = dict(azimuth=1.0, elevation=0.1, range_m=2.0, fs_hz=48_000.0, duration_s=0.01)
    mapped = S.simulate_capture(g, 343.0, sig, **kw)
    plain = S.simulate_capture("tetra:0.5", 343.0, sig, **kw)
    for k, ch in enumerate(g.channels):
        np.testing.assert_array_equal(mapped.clean[:, ch], plain.clean[:, k])


# -- reflections --------------------------------------------------------------------------
def test_surface_echo_is_an_inverted_image_overlapping_the_pulse():
    fs, c, H = 192_000.0, 1482.0, 2.0
    g = solver.regular_tetrahedron(0.05)
    sig = S.Ping(f0_hz=fs / 32, pulse_s=0.004, period_s=0.02, first_s=0.002, window="hann")
    az, el, r = math.radians(60.0), math.radians(-5.0), 30.0
    cap = S.simulate_capture(g, c, sig, azimuth=az, elevation=el, range_m=r, fs_hz=fs, duration_s=0.012,
                             reflectors=[S.Plane.surface(H)])
    p = r * solver.direction_vector(az, el)
    img = p * np.array([1, 1, -1]) + np.array([0, 0, 2 * H])
    d0, g0 = _geometry_delays(p, g.positions_m, g.centroid_m, c)
    L1 = np.linalg.norm(img - g.positions_m, axis=1)
    d1, g1 = (L1 - r) / c, -r / L1
    assert np.all(d1 - d0 < sig.pulse_s), "the echo must arrive while the pulse is still on"
    assert np.all(d1 - d0 > 0.05 * sig.pulse_s)
    t = np.arange(cap.n_samples) / fs
    for k in range(4):
        ref = g0[k] * _hann_ping_ref(t - d0[k], sig) + g1[k] * _hann_ping_ref(t - d1[k], sig)
        err = np.max(np.abs(cap.clean[:, k] - ref))
        assert err < 2 * ALIAS_TOL, f"channel {k}: error {err:.2e}"
    echo = cap.truth["paths"][1]
    assert echo["kind"] == "surface" and echo["coefficient"] == -1.0
    np.testing.assert_allclose(echo["delay_s"], d1, atol=1e-15)
    np.testing.assert_allclose(echo["image_position_m"], img, atol=1e-12)


def test_plane_wave_reflection_matches_distant_source():
    sig = S.Ping(f0_hz=5_000.0, period_s=0.01, first_s=0.002)
    planes = [S.Plane.floor(1.5, 0.5), S.Plane((1.0, 0.0, 0.0), 4.0, 0.8, "wall")]
    kw = dict(azimuth=math.radians(200.0), elevation=math.radians(20.0), fs_hz=48_000.0, duration_s=0.01,
              reflectors=planes)
    # curvature of the wavefronts at 1e11 m across the ~10 m image offsets: ~1e-12 s
    far = S.simulate_capture("tetra:0.5", 343.0, sig, range_m=1e11, **kw)
    inf = S.simulate_capture("tetra:0.5", 343.0, sig, **kw)
    for pf, pi in zip(far.truth["paths"], inf.truth["paths"], strict=True):
        np.testing.assert_allclose(pf["delay_s"], pi["delay_s"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(pf["gain"], pi["gain"], rtol=1e-9)
    np.testing.assert_allclose(far.clean, inf.clean, atol=1e-7)


def test_planes_must_leave_array_and_source_on_one_side():
    sig = S.Ping(f0_hz=5_000.0)
    with pytest.raises(ValueError, match="passes through the array"):
        S.simulate_capture("tetra:0.5", 343.0, sig, azimuth=0, elevation=0, range_m=5,
                           reflectors=[S.Plane.surface(0.1)])
    with pytest.raises(ValueError, match="not on the array's side"):
        S.simulate_capture("tetra:0.5", 343.0, sig, azimuth=0, elevation=1.0, range_m=10,
                           reflectors=[S.Plane.surface(2.0)])
    with pytest.raises(ValueError, match="far side of the surface plane"):
        S.simulate_capture("tetra:0.5", 343.0, sig, azimuth=0, elevation=0.1, reflectors=[S.Plane.surface(2.0)])


# -- noise and SNR --------------------------------------------------------------------------
def _snr_tol_db(n):
    """Five standard deviations of a variance estimated from n Gaussian samples, in dB."""
    return 10 * math.log10(1 + 5 * math.sqrt(2.0 / n))


def test_realised_snr_continuous_noise():
    snr = 20.0
    cap = S.simulate_capture("tetra:0.1", 343.0, S.BandNoise(200.0, 20_000.0), azimuth=1.0, elevation=0.2,
                             fs_hz=48_000.0, duration_s=1.0, snr_db=snr, seed=11)
    noise = cap.samples - cap.clean
    n = noise.shape[0]
    tol = _snr_tol_db(n)
    for k in range(4):
        realised = 10 * math.log10(np.mean(cap.clean[:, k] ** 2) / np.var(noise[:, k]))
        assert realised == pytest.approx(snr, abs=tol + 0.01), f"channel {k}: realised SNR {realised:.3f} dB"
    assert np.var(noise) == pytest.approx(cap.truth["noise_std"] ** 2, rel=5 * math.sqrt(2.0 / noise.size))
    # noise independent across channels: correlation coefficients within 5 / sqrt(n)
    cc = np.corrcoef(noise.T)
    assert np.max(np.abs(cc - np.eye(4))) < 5 / math.sqrt(n)
    # and white: lag-1 autocorrelation within 5 / sqrt(n)
    r1 = np.mean(noise[1:] * noise[:-1]) / np.var(noise)
    assert abs(r1) < 5 / math.sqrt(n)


def test_realised_snr_ping_over_on_time():
    """SNR of a pulsed source counts the on-time only: measured from the noisy capture alone."""
    fs, snr = 96_000.0, 10.0
    sig = S.Ping(f0_hz=20_000.0, pulse_s=0.004, period_s=0.02, first_s=0.005)
    cap = S.simulate_capture("tetra:0.05", 1482.0, sig, azimuth=0.5, elevation=0.0, fs_hz=fs, duration_s=0.4,
                             snr_db=snr, seed=5)
    # Tukey window with taper a: mean of w^2 is 1 - 5a/8, times 1/2 for the sine
    assert cap.truth["signal_power"] == pytest.approx(0.5 * (1 - 5 * sig.taper / 8), rel=1e-3)
    t = np.arange(cap.n_samples) / fs
    y = cap.samples[:, 0]
    d0 = cap.truth["delay_s"][0]
    on = sig.on_mask(t - d0)
    # keep off-time samples well away from any pulse (the array transit is < 0.1 ms)
    off = ~sig.on_mask(t - d0 + 0.001) & ~sig.on_mask(t - d0 - 0.001) & ~on
    p_noise = np.mean(y[off] ** 2)
    p_sig = np.mean(y[on] ** 2) - p_noise
    realised = 10 * math.log10(p_sig / p_noise)
    # standard errors (noise variance 1, signal power P): mean y^2 over the on-time has variance
    # (2 + 4 P) / n_on, the off-time noise power 2 / n_off; five of them, linearised into dB
    n_on, n_off = int(on.sum()), int(off.sum())
    P = 10 ** (snr / 10)
    rel = math.sqrt(((2 + 4 * P) / n_on + 2 / n_off) / P**2 + 2 / n_off)
    tol_db = 5 * 10 / math.log(10) * rel
    assert abs(realised - snr) < tol_db, f"realised SNR {realised:.3f} dB on-time, wanted {snr} +- {tol_db:.3f}"


def test_seeds_reproduce_and_streams_are_independent():
    sig = S.BandNoise(200.0, 10_000.0)
    kw = dict(azimuth=1.0, elevation=0.2, fs_hz=48_000.0, duration_s=0.05,
              position_error_m=0.002, gain_error_db=0.5, delay_error_s=1e-6)
    a = S.simulate_capture("tetra:0.1", 343.0, sig, snr_db=20, seed=4, **kw)
    b = S.simulate_capture("tetra:0.1", 343.0, sig, snr_db=20, seed=4, **kw)
    np.testing.assert_array_equal(a.samples, b.samples)
    c = S.simulate_capture("tetra:0.1", 343.0, sig, snr_db=10, seed=4, **kw)
    for key in ("position_error_m", "channel_gain_error_db", "channel_delay_error_s"):
        assert a.truth[key] == c.truth[key]  # the SNR does not change the drawn errors
    d = S.simulate_capture("tetra:0.1", 343.0, sig, snr_db=20, seed=4, error_seed=99, **kw)
    assert d.truth["channel_gain_error_db"] != a.truth["channel_gain_error_db"]
    assert d.truth["signal_power"] == a.truth["signal_power"]  # same source waveform
    e = S.simulate_capture("tetra:0.1", 343.0, sig, snr_db=20, seed=5, **kw)
    assert not np.allclose(e.samples, a.samples)


# -- input errors --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(speed_m_s=-1.0), "finite positive number in m/s"),
        (dict(signal=S.Ping(f0_hz=37_500.0)), "Nyquist frequency 24000 Hz"),
        (dict(signal=S.BandNoise(100.0, 30_000.0)), "Nyquist"),
        (dict(gain_error_db=[1.0, 2.0]), "exactly 4 finite values in dB"),
        (dict(snr_db=math.nan), "SNR must be a finite number"),
        (dict(range_m=-3.0), "range must be a positive"),
        (dict(duration_s=0.0), "duration must be a positive"),
        (dict(signal=S.Ping(f0_hz=5_000.0, first_s=2.0)), "never on during"),
    ],
)
def test_bad_input_is_explained(kwargs, match):
    args = dict(geometry="tetra:0.5", speed_m_s=343.0, signal=S.Ping(f0_hz=5_000.0), azimuth=0.0, elevation=0.0,
                range_m=10.0, fs_hz=48_000.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        S.simulate_capture(**args)


def test_bad_signal_parameters():
    with pytest.raises(ValueError, match="longer than the repetition period"):
        S.Ping(f0_hz=1000.0, pulse_s=0.5, period_s=0.1)
    with pytest.raises(ValueError, match="lo < hi"):
        S.BandNoise(5000.0, 100.0)
    with pytest.raises(ValueError, match="unknown pulse window"):
        S.Chirp(f0_hz=1.0, f1_hz=2.0, window="kaiser")


# -- files and the CLI ----------------------------------------------------------------------
BASE = ["--array", "tetra:0.1", "--speed-m-s", "343", "--azimuth-deg", "30", "--elevation-deg", "10"]


def _run(argv, capsys):
    rc = cli.main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("name, subtype, lsb", [("c.wav", "PCM_24", 2.0**-23), ("c.flac", "PCM_16", 2.0**-15),
                                                 ("c.wav", "FLOAT", None)])
def test_synth_writes_audio_and_truth(tmp_path, capsys, monkeypatch, name, subtype, lsb):
    monkeypatch.chdir(tmp_path)
    argv = ["synth", name, *BASE, "--signal", "noise", "--duration-s", "0.1", "--snr-db", "20", "--seed", "7",
            "--subtype", subtype, "--floor-m", "3", "--gain-error-db", "0.3", "--delay-error-s", "0,1e-6,0,0"]
    rc, err = _run(argv, capsys)
    assert rc == 0, err
    x, rate = sf.read(name, dtype="float64")
    assert rate == 48000 and x.shape == (4800, 4)
    truth = json.load(open("c.json"))
    assert truth["file"]["subtype"] == subtype and truth["azimuth_deg"] == pytest.approx(30.0)
    cap = S.simulate_capture("tetra:0.1", 343.0, S.BandNoise(100.0, 0.45 * 48000), azimuth=math.radians(30),
                             elevation=math.radians(10), fs_hz=48000.0, duration_s=0.1, snr_db=20, seed=7,
                             reflectors=[S.Plane.floor(3.0)], gain_error_db=0.3,
                             delay_error_s=[0, 1e-6, 0, 0])
    scale = truth["file"]["scale"]
    if subtype == "FLOAT":  # unscaled float32: half an ulp of the largest sample
        assert scale == 1.0
        lsb = float(np.max(np.abs(x))) * 2.0**-24
    else:
        assert np.max(np.abs(x)) == pytest.approx(10 ** (-1 / 20), abs=2 * lsb)
    err_lsb = np.max(np.abs(x - scale * cap.samples)) / lsb
    assert err_lsb <= 1.0, f"file differs from the simulation by {err_lsb:.2f} LSB"
    # the recorded command re-makes the file
    words = shlex.split(truth["command"])
    assert words[:3] == ["tetraloc", "synth", name]
    os.rename(name, "first" + os.path.splitext(name)[1])
    rc, err = _run(words[1:], capsys)
    assert rc == 0, err
    np.testing.assert_array_equal(sf.read(name)[0], sf.read("first" + os.path.splitext(name)[1])[0])


def test_synth_ping_and_chirp_and_wav_source(tmp_path, capsys):
    out = str(tmp_path / "p.wav")
    rc, err = _run(["synth", out, *BASE, "--signal", "ping", "--f0-hz", "8000", "--period-s", "0.05",
                    "--duration-s", "0.1"], capsys)
    assert rc == 0, err
    assert json.load(open(tmp_path / "p.json"))["pulse_starts_s"] == pytest.approx([0.005, 0.055])
    rc, err = _run(["synth", str(tmp_path / "ch.wav"), *BASE, "--signal", "chirp", "--f0-hz", "2000",
                    "--f1-hz", "12000", "--duration-s", "0.1", "--period-s", "0.05"], capsys)
    assert rc == 0, err
    mono = tmp_path / "src.wav"
    sf.write(mono, np.sin(np.linspace(0, 300, 2205)) * np.hanning(2205), 22050)
    rc, err = _run(["synth", str(tmp_path / "w.wav"), *BASE, "--signal", "wav", "--source-wav", str(mono),
                    "--first-s", "0.01", "--duration-s", "0.2", "--snr-db", "30"], capsys)
    assert rc == 0, err
    t = json.load(open(tmp_path / "w.json"))
    assert t["signal"]["kind"] == "wav" and t["signal"]["n_samples"] == 4800  # 0.1 s resampled 22.05 -> 48 kHz


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--speed-m-s", "-343", "--signal", "noise"], "speed of propagation must be a finite positive"),
        (["--signal", "ping", "--f0-hz", "37500"], "Nyquist frequency 24000 Hz"),
        (["--signal", "pong"], "unknown --signal 'pong'; choose one of ping, chirp, noise, wav"),
        (["--signal", "ping"], "needs --f0-hz"),
        (["--signal", "chirp", "--f0-hz", "100"], "needs --f1-hz"),
        (["--signal", "wav"], "needs --source-wav"),
        (["--signal", "noise", "--array", "missing.json"], "array file 'missing.json' does not exist"),
        (["--signal", "noise", "--subtype", "PCM_8"], "unknown sample format"),
        (["--signal", "noise", "--plane", "1,2,3"], "five comma-separated numbers"),
        (["--signal", "noise", "--surface-m", "-2"], "--surface-m must be a positive distance"),
        (["--signal", "noise", "--gain-error-db", "a,b"], "--gain-error-db must be one number"),
    ],
)
def test_synth_errors_are_one_line(tmp_path, capsys, extra, match):
    rc, err = _run(["synth", str(tmp_path / "x.wav"), *BASE, *extra], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tetraloc: error: "), err
    assert match in lines[0]
    assert not (tmp_path / "x.wav").exists()


def test_synth_unwritable_path(tmp_path, capsys):
    rc, err = _run(["synth", str(tmp_path / "no" / "x.wav"), *BASE, "--signal", "noise"], capsys)
    assert rc == 2 and err.startswith("tetraloc: error: cannot write") and "does not exist" in err
    rc, err = _run(["synth", str(tmp_path / "x.mp3"), *BASE, "--signal", "noise"], capsys)
    assert rc == 2 and "use .wav or .flac" in err
    rc, err = _run(["synth", str(tmp_path / "x.flac"), *BASE, "--signal", "noise", "--subtype", "FLOAT"], capsys)
    assert rc == 2 and "FLAC holds integer samples only" in err


def test_synth_help_states_units():
    text = cli.build_parser()._subparsers._group_actions[0].choices["synth"].format_help()
    for word in ("m/s", "degrees", "metres", "Hz", "seconds", "dB", "SNR: 10 log10"):
        assert word in text


# -- bundled captures -----------------------------------------------------------------------
def _bundled():
    if not os.path.isdir(DATA):
        return []
    return sorted(f for f in os.listdir(DATA) if f.endswith((".wav", ".flac")))


def test_bundled_captures_are_small_and_listed():
    files = _bundled()
    assert len(files) >= 3, f"expected the three bundled captures in data/, found {files}"
    sizes = {f: os.path.getsize(os.path.join(DATA, f)) for f in files}
    assert all(s < 1_000_000 for s in sizes.values()), sizes
    assert sum(sizes.values()) < 3_000_000, sizes
    assert sorted(os.path.basename(p) for p in S.bundled_captures().values()) == files
    readme = open(os.path.join(DATA, "README.md"), encoding="utf-8").read()
    for f in files:
        assert f in readme
        truth = json.load(open(S.truth_path(os.path.join(DATA, f))))
        assert truth["command"].startswith("tetraloc synth ")


@pytest.mark.parametrize("name", _bundled())
def test_bundled_capture_remakes_from_its_command(tmp_path, capsys, monkeypatch, name):
    truth = json.load(open(S.truth_path(os.path.join(DATA, name))))
    words = shlex.split(truth["command"])
    words[2] = str(tmp_path / os.path.basename(words[2]))
    rc, err = _run(words[1:], capsys)
    assert rc == 0, err
    a, fa = sf.read(os.path.join(DATA, name), dtype="int32")
    b, fb = sf.read(words[2], dtype="int32")
    assert fa == fb and a.shape == b.shape
    bits = {"PCM_16": 16, "PCM_24": 24}[truth["file"]["subtype"]]
    lsb = 1 << (32 - bits)
    # identical up to a last-bit flip from FFT round-off on another machine
    assert np.max(np.abs(a.astype(np.int64) - b)) <= lsb
