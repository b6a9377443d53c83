"""Continuous sources in reverberant rooms: an estimate for nearly every block, right,
and "no source" in a diffuse field with no source.

Scenes from benchmarks/rooms.py (pyroomacoustics shoeboxes, seeded; random array
position and rotation; white noise sources; sensor noise 20 dB below the direct
sound). Before the band stopped following the room's diffuse coherence these cells
located 0-55 % of their blocks.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

from tetraloc import solver
from tetraloc.pipelines.locate import BlockCore, LocateOptions

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import rooms  # noqa: E402

#: Issue targets: >= 95 % of the blocks that hold the source located (cells with DRR >= -10 dB);
#: <= 1 % of a diffuse field's blocks taken for a source.
MIN_AVAILABILITY = 0.95
MAX_FALSE_ALARMS = 0.01
#: A far-field solve of a source 2 m away carries the plane wave's curvature bias (up to
#: ~0.6 deg on these arrays) on top of the reverberation's error.
MAX_MEDIAN_DEG = 1.0


def _located(x, g, fs):
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous"), fs, x.shape[1], "continuous")
    return core.feed(x) + core.flush()


@pytest.mark.parametrize("seed, rt60_s, edge_m, dist_m", [(3, 0.8, 0.1, 2.0), (4, 0.8, 0.05, 2.0),
                                                          (3, 0.4, 0.2, 2.0)])
def test_reverberant_room_every_block_answers_and_right(seed, rt60_s, edge_m, dist_m):
    sc = rooms.scene(seed, rt60_s, edge_m, dist_m, "white", duration_s=1.0)
    est = _located(sc.x, sc.geometry, sc.fs)
    held = [e for e, h in zip(est, sc.holds, strict=False) if h]
    ok = [e for e in held if e.status == "ok"]
    assert len(ok) >= MIN_AVAILABILITY * len(held), (
        f"DRR {sc.drr_db:.1f} dB: {len(ok)} of {len(held)} blocks located; "
        f"{[e.reason for e in held if e.status != 'ok'][:3]}")
    u0 = solver.direction_vector(math.radians(sc.azimuth_deg), math.radians(sc.elevation_deg))
    err = [math.degrees(math.acos(min(1.0, float(u0 @ solver.direction_vector(
        math.radians(e.azimuth_deg), math.radians(e.elevation_deg)))))) for e in ok]
    assert np.median(err) < MAX_MEDIAN_DEG, f"DRR {sc.drr_db:.1f} dB: median error {np.median(err):.2f} deg"


@pytest.mark.parametrize("edge_m", [0.05, 0.1, 0.2])
@pytest.mark.parametrize("spectrum", ["white", "pink"])
def test_diffuse_noise_without_a_source_is_no_source(edge_m, spectrum):
    n_blocks = n_false = 0
    for seed in range(3):
        x, g = rooms.diffuse_noise(seed, edge_m, spectrum=spectrum, duration_s=2.0)
        est = _located(x, g, rooms.FS)
        n_blocks += len(est)
        n_false += sum(e.status == "ok" for e in est)
    assert n_false <= MAX_FALSE_ALARMS * n_blocks, f"{n_false} of {n_blocks} blocks of a diffuse field located"


def _errors_and_z(est, sc):
    """Angular errors (deg) and error / reported std of the located blocks, azimuth and elevation apart."""
    ok = [e for e in est if e.status == "ok"]
    u0 = solver.direction_vector(math.radians(sc.azimuth_deg), math.radians(sc.elevation_deg))
    err = np.array([math.degrees(math.acos(min(1.0, float(u0 @ solver.direction_vector(
        math.radians(e.azimuth_deg), math.radians(e.elevation_deg)))))) for e in ok])
    z = np.array([[((e.azimuth_deg - sc.azimuth_deg + 180) % 360 - 180) / e.azimuth_std_deg,
                   (e.elevation_deg - sc.elevation_deg) / e.elevation_std_deg] for e in ok])
    return ok, err, z


def _run(sc, **kw):
    o = LocateOptions(sc.geometry, 343.0, mode="continuous", **kw)
    core = BlockCore(o, sc.fs, sc.x.shape[1], "continuous")
    return core.feed(sc.x) + core.flush()


def test_curvature_bias_is_said_and_exact_removes_it():
    """1 m from a 0.2 m array the far-field answer is ~1.4 deg off by the wavefront's curvature
    alone: the default flags it (near_field) and its std covers it; --method exact removes it."""
    sc = rooms.scene(7, 0.2, 0.2, 1.0, "white", duration_s=1.0)
    ok, err, z = _errors_and_z(_run(sc), sc)
    assert len(ok) >= 9
    assert np.median(err) > 1.0  # the bias is there
    assert all("near_field" in e.flags for e in ok)
    rms_z = float(np.sqrt(np.mean(z**2)))
    assert 0.5 <= rms_z <= 2.0, f"RMS error/std {rms_z:.2f}"
    ok, err, _ = _errors_and_z(_run(sc, method="exact"), sc)
    assert len(ok) >= 9 and np.median(err) < 0.2, f"exact: median {np.median(err):.3f} deg"
    assert not any("near_field" in e.flags for e in ok)


def test_curvature_too_weak_for_the_test_is_still_in_the_std():
    """2 m from a 0.1 m array in a dry room the curvature biases the far-field answer by ~0.35 deg,
    17 times its noise std, but the exact solver's test keeps the far field (no near_field flag):
    the curvature profile (docs/method.md section 4.5) widens the std so that it covers the bias.
    Before it, RMS error/std was 14 in azimuth and 11 in elevation on this scene."""
    sc = rooms.scene(4000, 0.2, 0.1, 2.0, "white", duration_s=1.0)
    ok, err, z = _errors_and_z(_run(sc), sc)
    assert len(ok) >= 9 and np.median(err) > 0.25  # the bias is there
    assert not any("near_field" in e.flags for e in ok)
    rms_z = float(np.sqrt(np.mean(z**2)))
    assert 0.4 <= rms_z <= 2.0, f"RMS error/std {rms_z:.2f}"


def test_std_scales_with_how_badly_the_delays_fit_a_plane_wave():
    """A speech-like source 2 m from a 0.05 m array in a room of RT60 0.4 s (DRR -2 dB): the
    reverberation's errors in the delays are larger than the GCC noise the std comes from, and
    the far-field fit's chi-squared says so; its Birge ratio scales the std (docs/method.md
    section 7.3). RMS error/std 3.7 without it."""
    sc = rooms.scene(10000, 0.4, 0.05, 2.0, "speechlike", duration_s=2.0)
    ok, err, z = _errors_and_z(_run(sc), sc)
    assert len(ok) >= 15
    rms_z = float(np.sqrt(np.mean(z**2)))
    assert 0.5 <= rms_z <= 2.5, f"RMS error/std {rms_z:.2f}"


@pytest.mark.parametrize("min_range_m, lo, hi", [(0.0, 0.02, 0.5), (50.0, 0.6, 2.0)])
def test_curvature_profile_floor_is_min_range(min_range_m, lo, hi):
    """A plane wave in free field from a direction (az 117, el 0) where a 0.1 m tetrahedron's
    curvature is almost all tilt: with no range known, a source 1 m away (ten apertures) 0.5 deg
    off fits as well, so the std covers it and RMS error/std falls well below 1 (0.14 when only
    fits within one unit of chi-squared counted, 0.06 with the weight up to four units: the stds
    0.1-0.3 -> 0.3-0.7 deg, about the near answer's 0.5); with ``min_range_m`` 50 (the source is
    known to be far) the std is the noise's again."""
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.regular_tetrahedron(0.1)
    cap = simulate_capture(g, 343.0, BandNoise(), azimuth=math.radians(117), elevation=0.0,
                           duration_s=1.0, snr_db=0, seed=2)
    o = LocateOptions(g, 343.0, mode="continuous", min_range_m=min_range_m)
    est = BlockCore(o, 48000, 4, "continuous").feed(cap.samples)
    ok = [e for e in est if e.status == "ok"]
    assert len(ok) >= 9
    z = np.array([[(e.azimuth_deg - 117.0) / e.azimuth_std_deg, e.elevation_deg / e.elevation_std_deg]
                  for e in ok])
    rms_z = float(np.sqrt(np.mean(z**2)))
    assert lo <= rms_z <= hi, f"RMS error/std {rms_z:.2f}"


def test_curvature_profile_weight_has_no_edge():
    """A profile fit just past one unit of chi-squared of the best no longer drops its whole
    departure from the std: the departure is weighted, 1 up to PROFILE_FULL_CHI2 and 0 from
    PROFILE_NONE_CHI2 (docs/method.md section 4.5). Before, a fused row of a room scene (pink noise
    2 m from a 0.2 m array) whose 2 m profile fit was at 1.06 units got a std of 0.014 deg where its
    neighbours, at 0.94-0.78 units, got 0.525, for an error of 0.54: RMS error/std 6.9 over the
    scene (benchmarks/results/rooms/std-honesty-10.txt)."""
    from tetraloc.pipelines.core import shared

    g = solver.regular_tetrahedron(0.2)
    o = LocateOptions(g, 343.0, mode="continuous")
    u = solver.direction_vector(math.radians(-175.0), math.radians(-50.0))
    r = solver.far_field_range_differences(u, g)[None, :]  # a plane wave: the far field fits exactly
    far = solver.solve(r, g, "farfield")
    floor = shared.NEAR_CHECK_MIN_APERTURES * g.aperture_m
    _, rss = solver.fixed_range_fits(r, g, [floor], far.direction)
    sigma_edge = math.sqrt(float(rss[0, 0])) / 343.0  # the floor's fit (the widest departure) at 1 unit

    def d_az(dchi2_floor):
        return float(shared._curvature_profile(o, r / 343.0, g, sigma_edge / math.sqrt(dchi2_floor), far)[0][0])

    inside, outside = d_az(0.999), d_az(1.001)
    assert inside > 0 and abs(outside - inside) <= 0.01 * inside, (inside, outside)
    assert d_az(0.5) == pytest.approx(inside, rel=1e-2)  # within one unit: the departure in full
    # far past the 95 % interval every fixed-range fit is ruled out: the far field's own std alone
    assert d_az(1e3) == 0.0
    # between, the departure falls with the fits' weights, never above the full one
    mid = d_az(2.5)
    assert 0.0 < mid < inside


def test_a_fused_row_at_the_profiles_edge_keeps_its_std():
    """The room scene of the test above, end to end: every row's error within its std's reach."""
    sc = rooms.scene(7002, 0.2, 0.2, 2.0, "pink", duration_s=3.0)
    ok, err, z = _errors_and_z(_run(sc), sc)
    assert len(ok) >= 28 and np.median(err) > 0.5  # the curvature bias is there, and so is the std
    assert float(np.max(np.abs(z))) < 3.0, f"largest |error/std| {np.max(np.abs(z)):.1f}"
    rms_z = float(np.sqrt(np.mean(z**2)))
    assert 0.5 <= rms_z <= 2.0, f"RMS error/std {rms_z:.2f}"


def test_a_near_twin_is_flagged_and_max_range_makes_the_std_cover_it():
    """A 0.2 m array 1 m from white noise (5 apertures; RT60 0.8 s; one of the room bench's scenes,
    benchmarks/results/rooms/std-honesty-10.txt): the far-field answer is 1.46 deg off with a std of
    0.05 deg, as the peers are off, because a far source fits the delays about as well as the true
    one; the exact check keeps the far field. Every such row is flagged near_twin. With the room's
    size given (max_range_m) the std covers the near answer; with the exact method it is the answer."""
    sc = rooms.scene(24006, 0.8, 0.2, 1.0, "white", duration_s=1.0)

    def run(**kw):
        core = BlockCore(LocateOptions(sc.geometry, 343.0, mode="continuous", **kw), sc.fs, 4, "continuous")
        ok = [e for e in core.feed(sc.x) + core.flush() if e.status == "ok"]
        assert len(ok) >= 9
        err = np.array([rooms.angle_deg(e.azimuth_deg, e.elevation_deg, sc.azimuth_deg, sc.elevation_deg)
                        for e in ok])
        z = np.array([((e.azimuth_deg - sc.azimuth_deg + 180) % 360 - 180) / e.azimuth_std_deg for e in ok])
        return ok, err, float(np.sqrt(np.mean(z**2)))

    ok, err, z = run()
    assert all("near_twin" in e.flags for e in ok) and 1.2 < np.median(err) < 1.7 and z > 10
    ok, err, z = run(max_range_m=15.0)
    assert not any("near_twin" in e.flags for e in ok) and all("near_field" in e.flags for e in ok)
    assert 0.5 <= z <= 2.0
    ok, err, z = run(method="exact", min_range_m=0.5, max_range_m=15.0)
    assert np.median(err) < 0.2


def test_a_far_source_with_a_near_twin_is_flagged_unless_known_far():
    """Free field, 20 dB, a 0.1 m tetrahedron, from az 117 el 0, where a source 0.4-1 m away (4-10
    apertures) fits a far source's delays as well: flagged near_twin (its std stays the noise's);
    with min_range_m 50 no row is; from az 30 el 10 none is."""
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.regular_tetrahedron(0.1)

    def twins(az, el, **kw):
        cap = simulate_capture(g, 343.0, BandNoise(), azimuth=math.radians(az), elevation=math.radians(el),
                               duration_s=1.0, snr_db=20, seed=2)
        ok = [e for e in BlockCore(LocateOptions(g, 343.0, mode="continuous", **kw), 48000, 4,
                                   "continuous").feed(cap.samples) if e.status == "ok"]
        assert len(ok) >= 9
        return sum("near_twin" in e.flags for e in ok), ok

    n, ok = twins(117, 0)
    assert n >= 5 and max(e.azimuth_std_deg for e in ok) < 0.05
    assert twins(117, 0, min_range_m=50.0)[0] == 0
    assert twins(30, 10)[0] == 0


def test_door_slam_is_located_on_its_own_band_or_not_at_all():
    """A door slam (a thump below 200 Hz) in a room, auto mode (continuous): the band is the
    thump's (docs/method.md section 8.8), not the whole spectrum, where a 0.2 m array's
    noise-whitened bins gave 9-35 deg errors on every block. Blocks the diffuse-field test
    cannot tell from reverberation stay silent; those located are right."""
    from tetraloc.pipelines.locate import decide_mode

    errs = []
    for args in [(1, 0.2, 0.2, 4.0), (0, 0.2, 0.2, 4.0)]:
        sc = rooms.scene(*args, "door", duration_s=2.0)
        mode = decide_mode(sc.x, sc.fs)
        assert mode == "continuous"
        core = BlockCore(LocateOptions(sc.geometry, 343.0), sc.fs, 4, mode)
        errs += _errors_and_z(core.feed(sc.x) + core.flush(), sc)[1].tolist()
    assert len(errs) >= 8
    assert np.median(errs) < 3.0 and max(errs) < 10.0, np.round(sorted(errs), 1)


def test_door_slam_on_a_small_array_is_located_from_its_onsets():
    """On a 0.1 m array a door's thump (below 200 Hz) is as coherent as a diffuse field, so no
    block passes the detection test (these scenes located none); the window from each slam's
    onset, direct sound, needs no diffuse allowance (docs/method.md section 8.11) and locates it."""
    from tetraloc.pipelines.locate import decide_mode

    errs, n_onset = [], 0
    for args in [(0, 0.4, 0.1, 1.0), (0, 0.2, 0.1, 2.0)]:
        sc = rooms.scene(*args, "door", duration_s=3.0)
        core = BlockCore(LocateOptions(sc.geometry, 343.0), sc.fs, 4, decide_mode(sc.x, sc.fs))
        est = core.feed(sc.x) + core.flush()
        ok, err, _ = _errors_and_z(est, sc)
        n_onset += sum("onset" in e.flags for e in ok)
        errs += err.tolist()
    assert n_onset >= 8 and len(errs) >= 8
    assert np.median(errs) < 3.0 and max(errs) < 8.0, np.round(sorted(errs), 1)


def test_onset_windows_do_not_depend_on_how_the_samples_arrive():
    """The onset detector's floor and re-arm time carry over between feeds: the door scene fed in
    uneven pieces (as a live stream or a reader delivers it) gives the estimates of one feed."""
    sc = rooms.scene(0, 0.4, 0.1, 1.0, "door", duration_s=1.5)
    o = LocateOptions(sc.geometry, 343.0, mode="continuous")
    core = BlockCore(o, sc.fs, 4, "continuous")
    whole = [e.to_dict() for e in core.feed(sc.x) + core.flush()]
    core = BlockCore(o, sc.fs, 4, "continuous")
    cuts = np.cumsum(np.random.default_rng(1).integers(1, 3000, 200))
    cuts = cuts[cuts < sc.x.shape[0]]
    pieces = []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, sc.x.shape[0]], strict=True):
        pieces += core.feed(sc.x[a:b])
    pieces += core.flush()
    assert any("onset" in e["flags"] for e in whole)
    got = [e.to_dict() for e in pieces]
    assert [(e["status"], e["flags"], e["samples"] if "samples" in e else None) for e in got] == \
        [(e["status"], e["flags"], e["samples"] if "samples" in e else None) for e in whole]
    # the numbers to round-off: numpy's vector maths varies in the last bit with the rows in a batch
    for g, w in zip(got, whole, strict=True):
        for k in ("azimuth_deg", "elevation_deg", "azimuth_std_deg", "elevation_std_deg"):
            assert g[k] == (None if w[k] is None else pytest.approx(w[k], rel=1e-12, abs=1e-12))


def test_far_source_is_not_flagged_near():
    """A plane wave in free field: the exact solver keeps the far field, no near_field flag."""
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.regular_tetrahedron(0.1)
    cap = simulate_capture(g, 343.0, BandNoise(), azimuth=math.radians(123), elevation=math.radians(25),
                           duration_s=1.0, snr_db=20, seed=5)
    est = BlockCore(LocateOptions(g, 343.0, mode="continuous"), 48000, 4, "continuous").feed(cap.samples)
    ok = [e for e in est if e.status == "ok"]
    assert len(ok) >= 9 and not any("near_field" in e.flags for e in ok)


def test_integrate_s_one_estimate_per_block_with_less_noise():
    """--integrate-s: one estimate per block, each from the window that ends with it; at low SNR a
    steady source's reported and actual scatter halve over 4 blocks; pieces of any size give the
    same estimates. (In a room the reverberation's part of the error is the same in every block
    of a steady source and does not average out.)"""
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.regular_tetrahedron(0.1)
    cap = simulate_capture(g, 343.0, BandNoise(), azimuth=math.radians(123), elevation=math.radians(25),
                           duration_s=1.5, snr_db=-5, seed=5)
    x = 0.5 * cap.samples / np.max(np.abs(cap.samples))

    def run(x, pieces=None, **kw):
        core = BlockCore(LocateOptions(g, 343.0, mode="continuous", **kw), 48000, 4, "continuous")
        step = pieces or x.shape[0]
        out = []
        for a in range(0, x.shape[0], step):
            out += core.feed(x[a:a + step])
        return out + core.flush()

    one, four = run(x, fuse_s=None), run(x, integrate_s=0.4)
    assert len(one) == len(four) == 15
    assert [e.samples[1] for e in one] == [e.samples[1] for e in four]
    assert [e.samples[0] for e in four[4:]] == [e.samples[1] - 19200 for e in four[4:]]
    assert [e.samples[0] for e in four[:4]] == [0, 0, 0, 0]
    for est in (one, four):
        assert all(e.status == "ok" for e in est)
    (rms1, s1), (rms4, s4) = _elevation_rms_and_std(one[4:]), _elevation_rms_and_std(four[4:])
    assert rms4 < 0.6 * rms1
    assert 0.4 * s1 < s4 < 0.6 * s1, (s1, s4)
    # the same estimates from pieces (the solver batches other rows together: round-off)
    pieces = run(x, 3001, integrate_s=0.4)
    assert [(e.samples, e.status, e.flags) for e in pieces] == [(e.samples, e.status, e.flags) for e in four]
    for a, b in zip(pieces, four, strict=True):
        for k in ("azimuth_deg", "elevation_deg", "azimuth_std_deg", "elevation_std_deg", "consistency"):
            assert getattr(a, k) == pytest.approx(getattr(b, k), rel=1e-9, abs=1e-12)


def test_integrate_s_shorter_than_a_block_is_refused():
    with pytest.raises(ValueError, match="at least the block length"):
        LocateOptions(solver.regular_tetrahedron(0.1), 343.0, integrate_s=0.05)


def test_fallback_window_answers_every_block_of_a_weak_reverberant_source():
    """DRR -10 dB, a 0.05 m array 4 m from the source: alone, 3 of 10 blocks pass the detection
    test; with the default fallback (the last 0.4 s, at a tenth of pfa) every block answers, the
    ones that needed it flagged ``integrated``, and within a few degrees."""
    sc = rooms.scene(5, 0.8, 0.05, 4.0, "white", duration_s=1.0)
    alone = _run(sc, fallback_s=None)
    est = _run(sc)
    assert sum(e.status == "ok" for e in alone) <= 5
    ok, err, _ = _errors_and_z(est, sc)
    assert len(ok) == 10 and sum("integrated" in e.flags for e in ok) >= 5
    assert all(e.samples[1] - e.samples[0] <= 19200 for e in ok)
    assert np.median(err) < 5.0, np.median(err)
    for e in ok:
        if "integrated" in e.flags:
            assert e.samples[0] == max(0, e.samples[1] - 19200) and e.samples[1] % 4800 == 0


def test_widened_fallback_answers_a_talker_at_low_drr_and_right():
    """Real speech (espeak-ng) 4 m from a 0.1 m array, RT60 0.4 s, DRR -7.8 dB (the room bench's cell
    scene): four voiced blocks find no source on their own 0.1 s nor on the 0.4 s fallback; the
    block's energy stands above the quietest of the last 0.8 s, and that window answers them
    within a few degrees. Without the fallback none of the four answers."""
    sc = rooms.scene(14001, 0.4, 0.1, 4.0, "speech")
    est = _run(sc)
    alone = _run(sc, fallback_s=None)
    widened = [k for k, e in enumerate(est) if e.status == "ok" and e.samples[1] - e.samples[0] == 38400]
    assert {7, 9, 16, 23} <= set(widened), widened
    assert all(alone[k].status == "no_source" for k in (7, 9, 16, 23))
    ok, err, _ = _errors_and_z([est[k] for k in widened], sc)
    assert all("integrated" in e.flags for e in ok) and np.max(err) < 8.0, err
    voiced = [e for e, v in zip(est, sc.voiced, strict=False) if v]
    assert sum(e.status == "ok" for e in voiced) >= 0.9 * len(voiced)
    # the same estimates however the samples arrive (the windows are cut by absolute block)
    o = LocateOptions(sc.geometry, 343.0, mode="continuous")
    core = BlockCore(o, sc.fs, 4, "continuous")
    cuts = np.cumsum(np.random.default_rng(2).integers(1, 9000, 100))
    got = []
    for a, b in zip(np.r_[0, cuts[cuts < sc.x.shape[0]]], np.r_[cuts[cuts < sc.x.shape[0]], sc.x.shape[0]],
                    strict=True):
        got += core.feed(sc.x[a:b])
    got += core.flush()
    assert [(e.status, e.flags, e.samples) for e in got] == [(e.status, e.flags, e.samples) for e in est]


def test_widened_fallback_is_not_tried_on_a_stationary_diffuse_field(monkeypatch):
    """The 0.8 s window's test is not calibrated for a diffuse field (its allowance is too small
    there): without the activity condition two blocks of this diffuse field pass it; with it none,
    since a stationary field's blocks stay within a few dB of each other."""
    from tetraloc.pipelines.core import continuous

    x, g = rooms.diffuse_noise(1, 0.05, spectrum="white", duration_s=3.0)
    assert not any(e.status == "ok" for e in _located(x, g, rooms.FS))
    monkeypatch.setattr(continuous, "ACTIVE_DB", -100.0)
    late = [e for e in _located(x, g, rooms.FS) if e.status == "ok"]
    assert late and all(e.samples[1] - e.samples[0] == 38400 for e in late)
    # integrate_s as long as fallback_s turns both fallback windows off, the widened one too
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous", integrate_s=0.5), rooms.FS, 4, "continuous")
    assert all(e.samples[1] - e.samples[0] <= 24000 for e in core.feed(x) + core.flush())


def test_block_whose_delays_fit_no_direction_is_tried_on_its_fallback():
    """A voiced block whose own delays fit no single direction (a reflection as strong as the
    direct sound in a pair; far-field consistency 0.44) answers from its 0.4 s fallback window,
    whose delays do (0.98), flagged ``integrated``; without the fallback it stays "no source"."""
    sc = rooms.scene(11001, 0.4, 0.05, 4.0, "speech")
    alone = _run(sc, fallback_s=None)
    est = _run(sc)
    for k in (6, 17):
        assert alone[k].status == "no_source" and alone[k].reason.startswith("the delays fit no single direction")
        assert est[k].status == "ok" and "integrated" in est[k].flags and est[k].consistency >= 0.5
        assert est[k].samples == (est[k].samples[1] - 19200, 4800 * (k + 1))
    ok, err, _ = _errors_and_z([est[6], est[17]], sc)
    assert np.max(err) < 8.0, err


def test_fallback_option_is_checked():
    with pytest.raises(ValueError, match="fallback integration time"):
        LocateOptions(solver.regular_tetrahedron(0.1), 343.0, fallback_s=0.01)


def _steady(seed=5, snr_db=-5, azimuth_deg=123.0, duration_s=1.5):
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.regular_tetrahedron(0.1)
    cap = simulate_capture(g, 343.0, BandNoise(), azimuth=math.radians(azimuth_deg), elevation=math.radians(25),
                           duration_s=duration_s, snr_db=snr_db, seed=seed)
    return g, 0.5 * cap.samples / np.max(np.abs(cap.samples))


def _elevation_rms_and_std(est, elevation_deg=25.0):
    """RMS elevation error and median reported elevation std (deg) of estimates of a still source."""
    err = np.array([e.elevation_deg - elevation_deg for e in est])
    return float(np.sqrt(np.mean(err**2))), float(np.median([e.elevation_std_deg for e in est]))


def _blocks(g, x, **kw):
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous", **kw), 48000, 4, "continuous")
    return core.feed(x) + core.flush()


def test_fusion_of_a_still_source_lowers_the_scatter_and_says_so():
    """The default fuses a block's delays with the last 0.5 s of blocks that agree: a steady source
    at low SNR scatters about sqrt(5) less once 5 blocks are in, the reported std follows, the
    estimates are flagged ``fused``, and each keeps its own block's samples."""
    g, x = _steady()
    alone, fused = _blocks(g, x, fuse_s=None), _blocks(g, x)
    assert len(alone) == len(fused) == 15
    assert [e.samples for e in alone] == [e.samples for e in fused]
    assert all(e.status == "ok" for e in alone + fused)
    assert not any("fused" in e.flags for e in alone)
    assert "fused" not in fused[0].flags and all("fused" in e.flags for e in fused[1:])
    assert [e.blocks_fused for e in fused] == [1, 2, 3, 4] + [5] * 11
    (rms1, s1), (rms5, s5) = _elevation_rms_and_std(alone[5:]), _elevation_rms_and_std(fused[5:])
    assert rms5 < 0.7 * rms1
    assert 0.35 * s1 < s5 < 0.6 * s1, (s1, s5)
    # honest: the fused estimates' errors over their std (elevation) stay near 1
    z = np.array([(e.elevation_deg - 25) / e.elevation_std_deg for e in fused[5:]])
    assert 0.4 <= float(np.sqrt(np.mean(z**2))) <= 2.0


def test_fusion_lets_go_of_a_source_that_jumps():
    """A source that jumps 40 deg in azimuth: the gate keeps the old blocks out, so the block after
    the jump already points at the new direction, and none lands between the two."""
    g, a = _steady(seed=5, snr_db=10, azimuth_deg=100.0, duration_s=1.0)
    _, b = _steady(seed=6, snr_db=10, azimuth_deg=140.0, duration_s=1.0)
    est = _blocks(g, np.concatenate([a, b]))
    assert len(est) == 20 and all(e.status == "ok" for e in est)
    az = np.array([e.azimuth_deg for e in est])
    assert np.all(np.abs(az[:10] - 100.0) < 1.0), az[:10]
    assert np.all(np.abs(az[10:] - 140.0) < 1.0), az[10:]
    assert "fused" not in est[10].flags and all("fused" in e.flags for e in est[11:])
    assert [e.blocks_fused for e in est[10:15]] == [1, 2, 3, 4, 5]
    # the first block of the new direction agrees with none before it: one block cannot tell a new
    # source from a wrong peak, so its std covers the old direction (section 8.15); the next fuse
    assert "unconfirmed" in est[10].flags and est[10].azimuth_std_deg > 35.0
    assert not any("unconfirmed" in e.flags for e in est[:10] + est[11:])
    assert all(e.azimuth_std_deg < 2.0 for e in est[:10] + est[11:])


def test_a_lone_block_far_from_the_fused_ones_says_it_is_unconfirmed():
    """One block from another direction amid a steady source's (a wrong peak, a reflection that won
    one block): flagged ``unconfirmed``, its std widened to cover the fused direction before it, so its
    error / std is below 1 where it would be tens; the blocks after it fuse with the earlier ones.
    In a room (the bench's speech-like source, RT60 0.8 s, 0.05 m array 2 m away, DRR -6 dB) such a
    block is 49 deg off in azimuth with a std of 1.8 deg (error / std 27); flagged, its std is 49 deg."""
    g, a = _steady(seed=5, snr_db=10, azimuth_deg=100.0, duration_s=1.0)
    _, b = _steady(seed=6, snr_db=10, azimuth_deg=160.0, duration_s=0.1)
    _, c = _steady(seed=7, snr_db=10, azimuth_deg=100.0, duration_s=0.5)
    est = _blocks(g, np.concatenate([a, b, c]))
    assert len(est) == 16 and all(e.status == "ok" for e in est)
    lone = est[10]
    assert abs(lone.azimuth_deg - 160.0) < 1.0 and lone.flags == ["unconfirmed"]
    assert 0.5 < 60.0 / lone.azimuth_std_deg < 1.05  # the std: hypot(its own, 60 deg of azimuth)
    assert all("fused" in e.flags and "unconfirmed" not in e.flags for e in est[11:])
    assert all(abs(e.azimuth_deg - 100.0) < 1.0 and e.azimuth_std_deg < 2.0 for e in est[11:])
    assert est[11].blocks_fused == 4  # the blocks of a within 0.5 s (three) and itself; not the lone one
    # without fusion there is nothing to confirm against: no flag
    x = np.concatenate([a, b, c])
    assert not any("unconfirmed" in e.flags for e in _blocks(g, x, fuse_s=None))
    # fed in uneven pieces (one block at a time, or several), the same rows
    core = BlockCore(LocateOptions(g, 343.0, mode="continuous"), 48000, 4, "continuous")
    cuts = np.cumsum(np.random.default_rng(2).integers(1, 12000, 100))
    got = []
    for lo, hi in zip(np.r_[0, cuts[cuts < len(x)]], np.r_[cuts[cuts < len(x)], len(x)], strict=True):
        got += core.feed(x[lo:hi])
    got += core.flush()
    def rows(es):
        return [(e.flags, round(e.azimuth_std_deg, 9)) for e in es]

    assert rows(got) == rows(est)

    cell = (0.8, 0.05, 2.0)
    sc = rooms.scene(1000 * rooms.CELLS.index(cell) + 5, *cell, "speechlike", duration_s=3.0)  # the bench's
    est = _located(sc.x[:int(1.2 * sc.fs)], sc.geometry, sc.fs)  # its first 1.2 s (the core is causal)
    ok = [e for e in est if e.status == "ok"]
    err = [rooms._wrap(e.azimuth_deg - sc.azimuth_deg) for e in ok]
    bad = [(e, d) for e, d in zip(ok, err, strict=True) if abs(d) > 10.0]
    assert len(bad) == 1 and bad[0][0].flags == ["unconfirmed"], [(e.time_s, d, e.flags) for e, d in bad]
    assert abs(bad[0][1]) > 40.0 and abs(bad[0][1]) / bad[0][0].azimuth_std_deg < 1.2
    # a fallback window's answer is never fused, so nothing confirms it: compared the same way (the
    # speech-like source 4 m from a 0.05 m array, DRR -8 dB: 79 deg off at 1.0 s)
    cell = (0.8, 0.05, 4.0)
    sc = rooms.scene(1000 * rooms.CELLS.index(cell) + 5, *cell, "speechlike", duration_s=3.0)
    est = _located(sc.x[:int(1.2 * sc.fs)], sc.geometry, sc.fs)
    ok = [e for e in est if e.status == "ok"]
    err = [rooms.angle_deg(e.azimuth_deg, e.elevation_deg, sc.azimuth_deg, sc.elevation_deg) for e in ok]
    flagged = [(e, d) for e, d in zip(ok, err, strict=True) if "unconfirmed" in e.flags]
    assert flagged and all("integrated" in e.flags and d > 40.0 for e, d in flagged), [d for _, d in flagged]
    assert all(d < 10.0 for e, d in zip(ok, err, strict=True) if "unconfirmed" not in e.flags)


def test_fusion_is_off_with_integration_and_checked():
    g, x = _steady(duration_s=0.5)
    assert not any("fused" in e.flags for e in _blocks(g, x, integrate_s=0.4))
    with pytest.raises(ValueError, match="fusion time must be at least the block length"):
        LocateOptions(g, 343.0, fuse_s=0.05)
    with pytest.raises(ValueError, match="fusion time"):
        LocateOptions(g, 343.0, fuse_s=math.inf)


def test_fusion_does_not_count_blocks_that_err_alike_as_independent():
    """Blocks whose delays agree far more closely than their noise says (here the same 0.1 s of
    samples again and again: errors correlated from block to block, as a steady source's
    reverberation makes them) keep their own std; independent blocks' std falls as sqrt(N)."""
    g, x = _steady(snr_db=0, duration_s=0.1)
    same = np.tile(x[:4800], (10, 1))
    alone, fused = _blocks(g, same, fuse_s=None), _blocks(g, same)
    assert all("fused" in e.flags and e.blocks_fused == 5 for e in fused[4:])
    for a, f in zip(alone[4:], fused[4:], strict=True):
        assert f.azimuth_deg == pytest.approx(a.azimuth_deg, abs=1e-9)
        assert f.elevation_std_deg == pytest.approx(a.elevation_std_deg, rel=1e-6)


@pytest.mark.parametrize("args", [(3220, 0.2, 0.2, 2.0), (1706, 0.2, 0.2, 4.0)])
def test_a_claps_reverberant_tail_is_no_source(args):
    """The blocks after a clap hold its reflections, not its direct sound: a strong one (a wall, the
    ceiling) fits a direction 100 deg off with a std of a degree. Such a block, 5 dB or more below the
    clap's and from another direction, answers "reverberant tail" (docs/method.md section 8.14);
    the clap's own blocks stay located and right."""
    sc = rooms.scene(*args, "clap", duration_s=2.0)

    def run(**kw):
        core = BlockCore(LocateOptions(sc.geometry, 343.0, mode="continuous", **kw), sc.fs, 4, "continuous")
        est = core.feed(sc.x) + core.flush()
        err = [rooms.angle_deg(e.azimuth_deg, e.elevation_deg, sc.azimuth_deg, sc.elevation_deg)
               for e in est if e.status == "ok"]
        return est, np.array(err)

    est, err = run()
    tails = [e for e in est if (e.reason or "").startswith("reverberant tail")]
    assert tails and all(e.azimuth_deg is None and e.status == "no_source" for e in tails)
    assert "deg away" in tails[0].reason and "--tail-s" in tails[0].reason
    assert err.size >= 6 and err.max() < 3.0, np.round(err, 1)
    off, err_off = run(tail_s=None)
    assert not any((e.reason or "").startswith("reverberant tail") for e in off)
    assert err_off.max() > 20.0  # what the test removes
    assert err_off.size > err.size


def test_a_quieter_source_right_after_a_louder_one_waits_out_the_tail():
    """The price of the test: a source 10 dB quieter than one located just before it, from another
    direction, is taken for the louder one's tail for the first tail_s; then it is located. In free
    field there is no tail, and ``tail_s=None`` locates it at once."""
    g, a = _steady(seed=5, snr_db=20, azimuth_deg=100.0, duration_s=1.0)
    _, b = _steady(seed=6, snr_db=20, azimuth_deg=160.0, duration_s=1.0)
    x = np.concatenate([a, 10 ** (-10 / 20) * b])
    est = _blocks(g, x)
    assert all(e.status == "ok" for e in est[:10])
    late = [e.status for e in est[10:]]
    assert late[:3] == ["no_source"] * 3 and all(s == "ok" for s in late[4:]), late
    assert all(abs(e.azimuth_deg - 160.0) < 1.0 for e in est[10:] if e.status == "ok")
    assert all(e.status == "ok" for e in _blocks(g, x, tail_s=None))


def test_tail_option_is_checked():
    g = solver.regular_tetrahedron(0.1)
    for bad in (0.0, -0.1, math.inf):
        with pytest.raises(ValueError, match="reverberant-tail time must be > 0 s"):
            LocateOptions(g, 343.0, tail_s=bad)
