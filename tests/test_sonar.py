"""Spherical sonar (pipelines.sonar, `tetraloc pulse`, `tetraloc sonar`): point reflectors from the
project's own exact simulator, the six first-order wall echoes of a pyroomacoustics room, the
round-trip solve, the pulse-length check, point files, and bad input as one clear line."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from tetraloc import solver
from tetraloc.pipelines import sonar as S
from tetraloc.pipelines.simulate import fractional_delay

FS = 192_000.0
C_WATER = 1500.0
GEOM = solver.regular_tetrahedron(0.5)

#: The issue's acceptance figures for simulated point reflectors.
RANGE_TOL = 0.02  # relative
ANGLE_TOL_DEG = 2.0


@pytest.fixture(scope="module")
def chirp():
    return S.make_pulse("chirp", FS, 0.002, 20_000.0, 60_000.0)


def _angle_deg(u, v):
    u = np.asarray(u) / np.linalg.norm(u)
    v = np.asarray(v) / np.linalg.norm(v)
    return math.degrees(math.acos(min(1.0, float(u @ v))))


def _reflectors(n=8, seed=7):
    """Reflectors 2.5..30 m away, all directions, ranges at least 0.8 m apart (distinct echoes)."""
    rng = np.random.default_rng(seed)
    r = np.linspace(2.5, 30.0, n) + rng.uniform(-0.3, 0.3, n)
    u = rng.standard_normal((n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * r[:, None]


def _match(points, truth):
    """For each true reflector, the nearest point: (range error rel, angle error deg)."""
    xyz = points.xyz_m
    out = []
    for p in truth:
        j = int(np.argmin(np.linalg.norm(xyz - p, axis=1)))
        out.append((abs(points.range_m[j] / np.linalg.norm(p) - 1), _angle_deg(xyz[j], p)))
    return np.array(out)


# -- point reflectors ------------------------------------------------------------------------
def test_point_reflectors_recovered(chirp):
    truth = _reflectors()
    # noise 1e-3 of the pulse amplitude; the 30 m echo is 1/900 of it: about 0 dB before compression
    x = S.simulate_echoes(GEOM, C_WATER, chirp, FS, truth, duration_s=0.05, noise_rms=1e-3, seed=11)
    res = S.sonar_capture(x, FS, chirp, S.SonarOptions(geometry=GEOM, speed_m_s=C_WATER))
    assert res.check.ok and not res.warnings, res.warnings
    err = _match(res.points, truth)
    report = "\n".join(f"  r={np.linalg.norm(p):6.2f} m: range err {e[0] * 100:.4f} %, angle err {e[1]:.4f} deg"
                       for p, e in zip(truth, err, strict=True))
    print(report)
    assert len(res.points) == len(truth), f"{len(res.points)} points for {len(truth)} reflectors\n{report}"
    assert np.all(err[:, 0] < RANGE_TOL) and np.all(err[:, 1] < ANGLE_TOL_DEG), report
    # what the data support is far better than the figures: a ~0.1 us timing error
    assert np.max(err[:, 0]) < 1e-3 and np.max(err[:, 1]) < 0.5, report


def test_near_reflector_needs_the_exact_round_trip(chirp):
    # at 1.2 m from a 0.5 m array the far-field shortcut (range = c mean(t) / 2, direction from a plane wave)
    # is off by centimetres; the exact solve is not (TOL 2 mm: timing noise only)
    p = np.array([[0.7, -0.6, 0.75]])
    x = S.simulate_echoes(GEOM, C_WATER, chirp, FS, p, duration_s=0.02, noise_rms=1e-4, seed=2)
    res = S.sonar_capture(x, FS, chirp, S.SonarOptions(geometry=GEOM, speed_m_s=C_WATER, blank_s=0.0012))
    assert len(res.points) == 1
    err = float(np.linalg.norm(res.points.xyz_m[0] - p[0]))
    t = res.points.arrivals_s[0]
    shortcut = solver.solve_delays(t - t.mean(), GEOM, C_WATER).direction * C_WATER * t.mean() / 2
    err_short = float(np.linalg.norm(shortcut - p[0]))
    assert err < 2e-3 < err_short, (err, err_short)


def test_round_trip_solve_is_exact_on_exact_times():
    rng = np.random.default_rng(0)
    u = rng.standard_normal((200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    p = u * rng.uniform(0.8, 500.0, 200)[:, None]
    t = S.round_trip_times(p, GEOM, C_WATER)
    est, res = S.solve_round_trip(t, GEOM, C_WATER)
    rel = np.linalg.norm(est - p, axis=1) / np.linalg.norm(p, axis=1)
    assert np.max(rel) < 1e-9, np.max(rel)  # TOL: round-off, amplified by range / aperture
    assert np.max(res) < 1e-9


def test_transmitter_off_centroid():
    q = (0.1, -0.05, 0.2)
    p = np.array([[4.0, 3.0, -2.0], [-1.5, 0.4, 1.0]])
    t = S.round_trip_times(p, GEOM, C_WATER, transmitter_m=q)
    est, _ = S.solve_round_trip(t, GEOM, C_WATER, transmitter_m=q)
    assert np.max(np.abs(est - p)) < 1e-9


def test_round_trip_and_echoes_are_the_solver_and_simulator_ones():
    # the sonar re-exports the round-trip solver (tetraloc.solver) and the echo simulator
    # (tetraloc.pipelines.simulate): one implementation of each
    from tetraloc.pipelines import simulate

    assert S.round_trip_times is solver.round_trip_times and S.solve_round_trip is solver.solve_round_trip
    assert S.simulate_echoes is simulate.simulate_echoes


def test_bad_transmitter_is_a_sonar_error(chirp):
    opts = S.SonarOptions(geometry=GEOM, speed_m_s=C_WATER, transmitter_m=(0.0, 1.0))
    with pytest.raises(S.SonarError, match=r"transmitter_m must be three finite coordinates.*\(0\.0, 1\.0\)"):
        S.SonarProcessor(chirp, FS, opts, 0.02)


def test_several_pings_give_one_map_each_and_a_combined_one(chirp):
    truth = _reflectors(4, seed=3) * 0.8
    T, t0 = 0.04, 0.0071
    x = S.simulate_echoes(GEOM, C_WATER, chirp, FS, truth, duration_s=0.16, t0_s=t0, period_s=T,
                          noise_rms=1e-3, seed=4)
    res = S.sonar_capture(x, FS, chirp, S.SonarOptions(geometry=GEOM, speed_m_s=C_WATER, t0_s=t0, period_s=T))
    assert [p.index for p in res.pings] == [0, 1, 2, 3]
    for pm in res.pings:
        assert abs(pm.transmit_s - (t0 + pm.index * T)) < 1e-12
        assert len(pm.points) == len(truth), (pm.index, len(pm.points))
        err = _match(pm.points, truth)
        assert np.all(err[:, 0] < RANGE_TOL) and np.all(err[:, 1] < ANGLE_TOL_DEG), err
        assert np.all((pm.points.time_s > pm.transmit_s) & (pm.points.time_s < pm.transmit_s + T))
        assert np.all(pm.points.ping == pm.index)
    assert len(res.points) == 4 * len(truth)


def test_high_sidelobe_pulse_gives_no_ghosts():
    # a rectangular chirp of time-bandwidth 20 has -13 dB range sidelobes; a strong near echo must not
    # spawn weaker ghost points around it, and a real weak echo 25 dB down further out is kept
    p = S.make_pulse("chirp", FS, 0.001, 30_000.0, 50_000.0, window="rect")
    truth = np.array([[3.0, 0.5, 0.2], [-2.0, -7.5, 1.0]])
    x = S.simulate_echoes(GEOM, C_WATER, p, FS, truth, strengths=[1.0, 0.35], duration_s=0.03,
                          noise_rms=1e-4, seed=5)
    res = S.sonar_capture(x, FS, p, S.SonarOptions(geometry=GEOM, speed_m_s=C_WATER))
    assert len(res.points) == 2, res.points.records()
    err = _match(res.points, truth)
    assert np.all(err[:, 0] < RANGE_TOL) and np.all(err[:, 1] < ANGLE_TOL_DEG), err


# -- the pulse-length check -------------------------------------------------------------------------
def test_pulse_check_uses_the_compressed_length(chirp):
    # the 2 ms chirp is 3 m long in water but compresses to ~4 cm: fine for a 0.5 m spacing
    ok = S.check_pulse(chirp, FS, GEOM, C_WATER)
    assert ok.ok and ok.length_m > 0.5 > 10 * ok.compressed_m, ok
    assert "compresses" in ok.message
    # a 1 ms CW burst compresses to ~0.6 ms, 0.9 m: breaks the paper's rule
    cw = S.make_pulse("cw", FS, 0.001, 30_000.0)
    bad = S.check_pulse(cw, FS, GEOM, C_WATER)
    assert not bad.ok and bad.compressed_m > 0.5, bad


def test_cw_pulse_warns_and_still_maps():
    # the best possible: envelope peaks of the long compressed pulse; looser angle (TOL 5 deg) than a chirp
    cw = S.make_pulse("cw", FS, 0.001, 30_000.0, window="hann")
    truth = np.array([[4.0, 2.0, 1.0], [-3.0, 8.0, -2.0]])
    x = S.simulate_echoes(GEOM, C_WATER, cw, FS, truth, duration_s=0.03, noise_rms=1e-4, seed=6)
    res = S.sonar_capture(x, FS, cw, S.SonarOptions(geometry=GEOM, speed_m_s=C_WATER))
    assert res.warnings and res.warnings[0].startswith("pulse check:"), res.warnings
    assert len(res.points) == 2
    err = _match(res.points, truth)
    print(err)
    assert np.all(err[:, 0] < RANGE_TOL) and np.all(err[:, 1] < 5.0), err


# -- pulses ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", S.PULSE_KINDS)
def test_make_pulse_frequencies(kind):
    # instantaneous frequency from the phase of the analytic signal, mid-pulse: TOL 2 % of f (window edges
    # excluded; a linear sweep is at (f0 + f1) / 2 there, a hyperbolic one at 2 f0 f1 / (f0 + f1))
    from scipy.signal import hilbert

    f0, f1, T = 20_000.0, 60_000.0, 0.004
    x = S.make_pulse(kind, FS, T, f0, f1 if kind != "cw" else None)
    assert x.size == round(T * FS) and abs(np.max(np.abs(x)) - 1) < 1e-12
    ph = np.unwrap(np.angle(hilbert(x)))
    f = np.diff(ph) * FS / (2 * np.pi)
    mid = f[x.size // 2 - 5:x.size // 2 + 5].mean()
    want = {"chirp": (f0 + f1) / 2, "hyperbolic": 2 * f0 * f1 / (f0 + f1), "cw": f0}[kind]
    assert abs(mid / want - 1) < 0.02, (mid, want)


@pytest.mark.parametrize(
    "args, msg",
    [(("chirp", FS, 0.002, 20e3, None), "needs an end frequency"),
     (("chirp", FS, 0.002, 20e3, 100e3), "Nyquist"),
     (("zap", FS, 0.002, 20e3, 30e3), "unknown pulse kind"),
     (("cw", FS, 1e-6, 20e3, None), "make it longer")],
)
def test_make_pulse_errors(args, msg):
    with pytest.raises(S.SonarError, match=msg):
        S.make_pulse(*args)


def test_simulate_echoes_matches_fractional_delay(chirp):
    # the sonar's own delay line against the capture simulator's: both delay the periodic band-limited
    # interpolant of the pulse samples, on grids of different lengths; the two interpolants differ by the
    # ringing of the pulse's edges around the grid (1e-8 of the peak here). TOL 1e-7 of the peak.
    p = np.array([[2.0, 1.0, -0.5]])
    x = S.simulate_echoes(GEOM, C_WATER, chirp, FS, p, strengths=2.0, duration_s=0.01, direct_blast=0.0)
    t = S.round_trip_times(p, GEOM, C_WATER)[0]
    gain = 2.0 / (np.linalg.norm(p) * np.linalg.norm(p - GEOM.positions_m, axis=1))
    base = np.zeros((x.shape[0], 4))
    base[: chirp.size] = chirp[:, None]
    ref = fractional_delay(base, t * FS) * gain
    err = np.max(np.abs(x - ref)) / np.max(np.abs(ref))
    assert err < 1e-7, err


# -- a room (pyroomacoustics) ---------------------------------------------------------------------
#: wall distances from the centroid differ by >= 0.4 m (2.3 ms of round trip, more than the 1.5 ms transit
#: across the array), so the six echoes do not overlap in time.
ROOM_DIMS = (4.8, 4.8, 4.0)
ROOM_CENTRE = (1.2, 2.0, 1.6)
ROOM_RANGE_TOL = 0.03  # relative: "a few per cent"; a wall is not a point (its echo is an image source)
ROOM_ANGLE_TOL_DEG = 3.0


def test_room_first_order_wall_echoes():
    import pyroomacoustics as pra  # a test dependency: the room test must run, not skip
    fs, c = 48_000, 343.0
    pulse = S.make_pulse("chirp", fs, 0.003, 2_000.0, 12_000.0)
    centre = np.array(ROOM_CENTRE)
    room = pra.ShoeBox(list(ROOM_DIMS), fs=fs, materials=pra.Material(0.2), max_order=1, air_absorption=False)
    room.add_source(centre, signal=pulse)
    room.add_microphone_array(pra.MicrophoneArray((GEOM.positions_m + centre).T, fs))
    room.simulate()
    x = room.mic_array.signals.T
    x = np.vstack([x, np.zeros((int(0.04 * fs), 4))])
    x = x + 1e-4 * np.random.default_rng(0).standard_normal(x.shape)
    # pyroomacoustics delays every path by half its fractional-delay filter: that is the transmit instant
    t0 = (pra.constants.get("frac_delay_length") // 2) / fs
    res = S.sonar_capture(x, fs, pulse, S.SonarOptions(geometry=GEOM, speed_m_s=c, t0_s=t0))
    feet = []
    for axis in range(3):
        for side in (0.0, ROOM_DIMS[axis]):
            f = np.zeros(3)
            f[axis] = side - centre[axis]
            feet.append(f)
    xyz = res.points.xyz_m
    lines = []
    worst_r = worst_a = 0.0
    for f in feet:
        j = int(np.argmin(np.linalg.norm(xyz - f, axis=1)))
        er = abs(res.points.range_m[j] / np.linalg.norm(f) - 1)
        ea = _angle_deg(xyz[j], f)
        worst_r, worst_a = max(worst_r, er), max(worst_a, ea)
        lines.append(f"  wall foot {np.round(f, 2)} (r {np.linalg.norm(f):.2f} m): point {np.round(xyz[j], 3)}, "
                     f"range err {er * 100:.2f} %, angle err {ea:.2f} deg")
    report = "\n".join(lines)
    print(report)
    assert worst_r < ROOM_RANGE_TOL and worst_a < ROOM_ANGLE_TOL_DEG, report
    assert len(res.points) == 6, f"{len(res.points)} points\n{report}"


# -- files and the CLI ------------------------------------------------------------------------------
def _run(*argv):
    p = subprocess.run([sys.executable, "-m", "tetraloc", *argv], capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr


def _clean_error(msg_part, code, err):
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tetraloc: error: "), err
    assert msg_part in lines[0], err


@pytest.fixture(scope="module")
def files(tmp_path_factory, chirp):
    d = tmp_path_factory.mktemp("sonar")
    code, _, err = _run("pulse", str(d / "chirp.wav"), "--kind", "chirp", "--f0-hz", "20000", "--f1-hz", "60000",
                        "--duration-s", "0.002", "--fs", "192000")
    assert code == 0, err
    truth = np.array([[3.0, 1.0, 0.5], [-6.0, 2.0, -1.0], [1.0, -9.0, 3.0]])
    x = S.simulate_echoes(GEOM, C_WATER, chirp, FS, truth, duration_s=0.06, period_s=0.03, noise_rms=1e-3, seed=1)
    sf.write(str(d / "cap.wav"), x / np.max(np.abs(x)) * 0.9, int(FS), subtype="FLOAT")
    return d, truth


def test_cli_pulse_writes_the_api_pulse(files, chirp):
    d, _ = files
    x, fs = S.load_pulse(d / "chirp.wav")
    assert fs == FS and np.max(np.abs(x - chirp)) < 1e-7  # FLOAT WAV: float32 round-off


def test_cli_sonar_csv_ply_json_plot(files):
    d, truth = files
    base = ["sonar", str(d / "cap.wav"), "--pulse", str(d / "chirp.wav"), "--array", "tetra:0.5",
            "--speed-m-s", str(C_WATER), "--period-s", "0.03"]
    code, out, err = _run(*base, "--out", str(d / "pts.csv"), "--plot", str(d / "map.png"))
    assert code == 0, err
    with open(d / "pts.csv") as fh:
        assert fh.readline().strip() == ",".join(["id", *S.POINT_COLUMNS, "kind", "surfaces"])
    csv = S.read_points(d / "pts.csv")
    assert len(csv["x_m"]) == 2 * len(truth)
    for k in (0, 1):
        per = S.read_points(d / f"pts_ping{k:03d}.csv")
        assert len(per["x_m"]) == len(truth)
    assert (d / "map.png").stat().st_size > 10_000
    code, _, err = _run(*base, "--out", str(d / "pts.ply"), "--json")
    ply = S.read_points(d / "pts.ply")
    assert list(ply)[:6] == ["x", "y", "z", "nx", "ny", "nz"] and set(S.POINT_COLUMNS) <= set(ply)
    for k in S.POINT_COLUMNS:
        assert np.allclose(ply[k], csv[k], atol=1e-6)
    assert np.array_equal(ply["x"], ply["x_m"])
    code, out, err = _run(*base, "--json")
    assert code == 0, err
    doc = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert len(doc["points"]) == 2 * len(truth) and len(doc["pings"]) == 2
    assert doc["pulse_check"]["ok"] is True
    xyz = np.array([[p["x_m"], p["y_m"], p["z_m"]] for p in doc["points"]])
    for p in truth:
        assert np.min(np.linalg.norm(xyz - p, axis=1)) < RANGE_TOL * np.linalg.norm(p)


def test_cli_sonar_warns_for_a_long_cw(files, tmp_path):
    d, _ = files
    code, _, err = _run("pulse", str(tmp_path / "cw.wav"), "--kind", "cw", "--f0-hz", "30000", "--duration-s",
                        "0.001", "--fs", "192000")
    assert code == 0, err
    code, _, err = _run("sonar", str(d / "cap.wav"), "--pulse", str(tmp_path / "cw.wav"), "--array", "tetra:0.5",
                        "--speed-m-s", str(C_WATER))
    assert code == 0, err
    assert "tetraloc: warning: pulse check: compressed pulse" in err, err


def test_bad_pulse_longer_than_capture(files, tmp_path):
    d, _ = files
    long = tmp_path / "long.wav"
    S.write_pulse(long, S.make_pulse("chirp", FS, 0.1, 20e3, 60e3), FS)
    short = tmp_path / "short.wav"
    sf.write(str(short), np.zeros((1000, 4)) + 1e-3, int(FS), subtype="FLOAT")
    _clean_error("is longer than the capture", *_run("sonar", str(short), "--pulse", str(long), "--array",
                                                      "tetra:0.5", "--speed-m-s", "1500")[::2])


def test_bad_pulse_rate(files, tmp_path):
    d, _ = files
    p96 = tmp_path / "p96.wav"
    S.write_pulse(p96, S.make_pulse("chirp", 96_000.0, 0.002, 20e3, 40e3), 96_000.0)
    code, _, err = _run("sonar", str(d / "cap.wav"), "--pulse", str(p96), "--array", "tetra:0.5",
                        "--speed-m-s", "1500")
    _clean_error("sampled at 96000 Hz but the capture at 192000 Hz", code, err)


def test_bad_empty_capture(files, tmp_path):
    d, _ = files
    e = tmp_path / "empty.wav"
    e.write_bytes(b"")
    _clean_error("is empty", *_run("sonar", str(e), "--pulse", str(d / "chirp.wav"), "--array", "tetra:0.5",
                                   "--speed-m-s", "1500")[::2])
    h = tmp_path / "header.wav"
    sf.write(str(h), np.zeros((0, 4)), int(FS))
    _clean_error("no samples", *_run("sonar", str(h), "--pulse", str(d / "chirp.wav"), "--array", "tetra:0.5",
                                     "--speed-m-s", "1500")[::2])


@pytest.mark.parametrize("case, msg", [
    ("missing_pulse", "does not exist"),
    ("stereo_pulse", "give the transmitted waveform as a mono file"),
    ("silent_pulse", "silent"),
    ("two_channels", "capture has 2 channel(s)"),
    ("bad_out", "use .csv or .ply"),
    ("t0_outside", "outside the capture"),
])
def test_bad_input_one_line(files, tmp_path, case, msg):
    d, _ = files
    cap, pulse, extra = str(d / "cap.wav"), str(d / "chirp.wav"), []
    if case == "missing_pulse":
        pulse = str(tmp_path / "nope.wav")
    elif case == "stereo_pulse":
        pulse = str(tmp_path / "st.wav")
        sf.write(pulse, np.ones((100, 2)) * 0.1, int(FS))
    elif case == "silent_pulse":
        pulse = str(tmp_path / "si.wav")
        sf.write(pulse, np.zeros(100), int(FS))
    elif case == "two_channels":
        cap = str(tmp_path / "two.wav")
        sf.write(cap, np.random.default_rng(0).standard_normal((20000, 2)) * 0.01, int(FS))
    elif case == "bad_out":
        extra = ["--out", str(tmp_path / "p.txt")]
    elif case == "t0_outside":
        extra = ["--t0-s", "5"]
    code, _, err = _run("sonar", cap, "--pulse", pulse, "--array", "tetra:0.5", "--speed-m-s", "1500", *extra)
    _clean_error(msg, code, err)
