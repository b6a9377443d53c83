"""Accuracy of the file pipeline on simulated captures (the project issue's targets).

Each capture is simulated with a fixed seed, written as a FLOAT WAV and read back
by :func:`pipelines.files.locate_file`, so the whole file path is exercised. Errors
are great-circle angles between the estimated and the true direction, degrees.
"""

import math

import numpy as np
import pytest
import soundfile as sf

from tetraloc import solver
from tetraloc.pipelines.files import locate_file
from tetraloc.pipelines.locate import LocateOptions
from tetraloc.pipelines.simulate import BandNoise, Ping, Plane, simulate_capture

#: Target 1: broadband in air, tetra:0.1, 48 kHz, SNR 20 dB, free field.
AIR_MEDIAN_DEG = 0.1
#: Target 2: 37.5 kHz pinger, tetra:0.05, 192 kHz, 4 ms pulses, SNR 20 dB.
PINGER_MEDIAN_DEG = 0.2
PINGER_WORST_DEG = 0.4
#: Target 4: exact solver range error, as a fraction of the true range.
NEAR_RANGE_FRACTION = 0.05
#: Honest uncertainty: the RMS of error / reported std (per axis) must be unit-scale.
#: With ~40-50 estimates the RMS of a unit normal scatters by about +-10 %; a factor
#: of two either way means the std is wrong, not unlucky.
Z_RMS_RANGE = (0.5, 2.0)


def _write(tmp_path, name, x, fs):
    path = tmp_path / name
    sf.write(str(path), x / max(1.0, 1.01 * float(np.max(np.abs(x)))), int(fs), subtype="FLOAT")
    return path


def _angle_deg(e, az_deg, el_deg):
    u = solver.direction_vector(math.radians(az_deg), math.radians(el_deg))
    v = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
    return math.degrees(math.acos(min(1.0, float(u @ v))))


def _z(e, az_deg, el_deg):
    """Azimuth (on the sphere) and elevation errors over the reported std."""
    daz = (e.azimuth_deg - az_deg + 180.0) % 360.0 - 180.0
    return daz / e.azimuth_std_deg, (e.elevation_deg - el_deg) / e.elevation_std_deg


def _locate(path, opts):
    return [e for e in locate_file(path, opts) if e.status == "ok"]


# -- target 1 --------------------------------------------------------------------------
def test_broadband_air_free_field_median_under_0p1_deg_and_honest_std(tmp_path):
    g = solver.regular_tetrahedron(0.1)
    rng = np.random.default_rng(11)
    err, z = [], []
    for seed in range(8):
        az = float(rng.uniform(0, 360))
        el = math.degrees(math.asin(rng.uniform(-0.9, 0.9)))
        cap = simulate_capture(g, 343.0, BandNoise(100.0, 20_000.0), azimuth=math.radians(az),
                               elevation=math.radians(el), fs_hz=48_000.0, duration_s=0.5,
                               snr_db=20.0, seed=seed)
        est = _locate(_write(tmp_path, f"air{seed}.wav", cap.samples, 48_000),
                      LocateOptions(g, 343.0, mode="continuous"))
        assert len(est) >= 4, f"seed {seed}: only {len(est)} blocks located"
        err += [_angle_deg(e, az, el) for e in est]
        z += [_z(e, az, el) for e in est]
    med = float(np.median(err))
    z_rms = np.sqrt(np.mean(np.square(z), axis=0))
    print(f"air: {len(err)} blocks, median {med:.4f} deg, worst {max(err):.4f} deg, z rms {z_rms}")
    assert med < AIR_MEDIAN_DEG, f"median error {med:.4f} deg over {len(err)} blocks"
    assert np.all((z_rms > Z_RMS_RANGE[0]) & (z_rms < Z_RMS_RANGE[1])), (
        f"error / reported std has RMS {z_rms} (az, el); the std is not honest")


# -- target 2 --------------------------------------------------------------------------
def _pinger_scenes():
    """(azimuth, elevation, range, surface height or None): free field and surface echoes
    0.4-2.5 ms after the direct path (while the 4 ms pulse is still on)."""
    return [
        (229.0, -19.0, 30.0, None),
        (63.0, 5.0, 40.0, None),
        (60.0, -5.0, 30.0, 2.0),     # the bundled capture's geometry: echo 0.40 ms
        (263.0, -8.0, 25.0, 4.4),
        (108.0, -13.0, 35.0, 2.4),
        (320.0, -21.0, 30.0, 2.3),
        (146.0, -22.0, 30.0, 3.7),
        (300.0, -10.0, 45.0, 4.0),
    ]


def test_pinger_in_water_with_surface_echo(tmp_path):
    g = solver.regular_tetrahedron(0.05)
    fs = 192_000.0
    err, z, where = [], [], []
    for k, (az, el, rng_m, surf) in enumerate(_pinger_scenes()):
        refl = [Plane.surface(surf)] if surf else []
        cap = simulate_capture(g, 1482.0, Ping(0.004, 0.1, 0.01, f0_hz=37_500.0),
                               azimuth=math.radians(az), elevation=math.radians(el), range_m=rng_m,
                               fs_hz=fs, duration_s=0.5, snr_db=20.0, seed=100 + k, reflectors=refl)
        if surf:
            echo_ms = 1e3 * (min(cap.truth["paths"][1]["delay_s"]) - min(cap.truth["paths"][0]["delay_s"]))
            assert 0.3 < echo_ms < 4.0, f"scene {k}: echo {echo_ms:.2f} ms is not while the pulse is on"
        est = _locate(_write(tmp_path, f"ping{k}.wav", cap.samples, fs), LocateOptions(g, 1482.0, mode="ping"))
        assert len(est) == 5, f"scene {k}: {len(est)} of 5 pulses located"
        for e in est:
            err.append(_angle_deg(e, az, el))
            z.append(_z(e, az, el))
            where.append(k)
    err = np.array(err)
    med = float(np.median(err))
    worst = int(np.argmax(err))
    z_rms = np.sqrt(np.mean(np.square(z), axis=0))
    print(f"pinger: {len(err)} pulses, median {med:.4f} deg, worst {err[worst]:.4f} deg "
          f"(scene {where[worst]}), z rms {z_rms}")
    assert len(err) >= 40
    assert med < PINGER_MEDIAN_DEG, f"median error {med:.4f} deg over {len(err)} pulses"
    assert err[worst] < PINGER_WORST_DEG, f"pulse of scene {where[worst]}: {err[worst]:.4f} deg"
    assert np.all((z_rms > Z_RMS_RANGE[0]) & (z_rms < Z_RMS_RANGE[1])), (
        f"error / reported std has RMS {z_rms} (az, el); the std is not honest")


def test_bundled_pinger_capture():
    from tetraloc.pipelines.simulate import bundled_captures

    path = bundled_captures()["pinger_water"]
    g = solver.regular_tetrahedron(0.05)
    est = _locate(path, LocateOptions(g, 1482.0))
    err = [_angle_deg(e, 60.0, -5.0) for e in est]
    print("bundled pinger errors (deg):", np.round(err, 4), "std:", [round(e.azimuth_std_deg, 3) for e in est])
    assert len(err) == 3
    assert max(err) < PINGER_WORST_DEG, f"errors {err}"
    # the echo arrives 0.40 ms after the direct path: the reported std must say the
    # window was short (not the ~0.007 deg of a residual-based figure)
    assert all(e.azimuth_std_deg > 0.05 for e in est), [e.azimuth_std_deg for e in est]


# -- target 4 --------------------------------------------------------------------------
def test_near_source_range_within_5_percent(tmp_path):
    g = solver.regular_tetrahedron(0.5)
    for seed, (az, el) in enumerate([(225.0, 20.0), (30.0, -10.0), (130.0, 5.0)]):
        cap = simulate_capture(g, 343.0, BandNoise(100.0, 20_000.0), azimuth=math.radians(az),
                               elevation=math.radians(el), range_m=1.0, fs_hz=48_000.0, duration_s=0.5,
                               snr_db=30.0, seed=seed)
        est = _locate(_write(tmp_path, f"near{seed}.wav", cap.samples, 48_000),
                      LocateOptions(g, 343.0, mode="continuous", method="exact"))
        ranges = [e.range_m for e in est]
        print(f"near source {az:g}/{el:g}: ranges {ranges}")
        assert len(est) >= 4
        assert all(r is not None and abs(r - 1.0) < NEAR_RANGE_FRACTION for r in ranges), ranges


# -- target 5 --------------------------------------------------------------------------
def _impulsive(x, rng, rate_hz, fs, level):
    """Add clicks: single-sample impulses at Poisson times, independent per channel (level in
    units of the source amplitude; 30 is 50 dB over the sensor noise)."""
    y = x.copy()
    for k in range(x.shape[1]):
        n = rng.poisson(rate_hz * x.shape[0] / fs)
        idx = rng.integers(0, x.shape[0], n)
        y[idx, k] += level * rng.choice([-1.0, 1.0], n)
    return y


@pytest.mark.parametrize("limiter", ["hard", "soft"])
def test_limiter_improves_directions_under_impulsive_noise(tmp_path, limiter):
    g = solver.regular_tetrahedron(0.1)
    cap = simulate_capture(g, 343.0, BandNoise(300.0, 12_000.0), azimuth=math.radians(70.0),
                           elevation=math.radians(10.0), fs_hz=48_000.0, duration_s=1.0, snr_db=20.0,
                           seed=7)
    x = _impulsive(cap.samples, np.random.default_rng(3), 200.0, 48_000.0, 30.0)
    path = _write(tmp_path, "clicks.wav", x, 48_000)
    med = {}
    for lim in (None, limiter):
        est = locate_file(path, LocateOptions(g, 343.0, mode="continuous", limiter=lim, band_hz=(300.0, 12_000.0)))
        err = [_angle_deg(e, 70.0, 10.0) if e.status == "ok" else 180.0 for e in est]
        med[lim] = float(np.median(err))
    print(f"impulsive noise: median error without limiter {med[None]:.3f} deg, with {limiter} {med[limiter]:.3f} deg")
    # "better" must be clear, not round-off: at least a factor of two
    assert med[limiter] < 0.5 * med[None], med


# -- target 6 --------------------------------------------------------------------------
@pytest.mark.parametrize("fault", ["dead", "clipped"])
def test_one_bad_channel_falls_back_to_degraded_mode(tmp_path, fault):
    g = solver.regular_tetrahedron(0.1)
    az, el = 40.0, 15.0
    cap = simulate_capture(g, 343.0, BandNoise(100.0, 20_000.0), azimuth=math.radians(az),
                           elevation=math.radians(el), fs_hz=48_000.0, duration_s=0.5, snr_db=20.0, seed=1)
    x = 0.5 * cap.samples / np.max(np.abs(cap.samples))
    if fault == "dead":
        x[:, 2] = 0.0
    else:
        x[:, 2] = np.clip(20.0 * x[:, 2], -1.0, 1.0)
    path = tmp_path / f"{fault}.wav"
    sf.write(str(path), x, 48_000, subtype="FLOAT")
    est = [e for e in locate_file(path, LocateOptions(g, 343.0, mode="continuous"))]
    ok = [e for e in est if e.status == "ok"]
    assert len(ok) >= 4
    for e in ok:
        assert e.mode == "degraded", (e.mode, e.flags)
        assert "degraded" in e.flags
        assert e.channels[2]["state"] == fault and not e.channels[2]["ok"]
        assert e.reason and "degraded" in e.reason, e.reason
        d = e.to_dict()
        assert d["mirror_azimuth_deg"] is not None
        both = [
            _angle_deg(e, az, el),
            _angle_deg(type(e)(0.0, "ok", azimuth_deg=e.mirror_azimuth_deg,
                               elevation_deg=e.mirror_elevation_deg), az, el),
        ]
        assert min(both) < 1.0, f"neither mirror is the truth: {both}"
