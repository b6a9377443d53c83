"""The sonar in rooms (issue 13): random pyroomacoustics shoeboxes (tests/sonar_rooms.py), the issue's own
room through the CLI, multipath told from surfaces, a moving array's merged map and its planes, PLY read
back by plyfile, poses files."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

import sonar_rooms as R
from tetraloc.pipelines import sonar as S

#: The issue's figure: >= 95 % of first-order walls within max(0.15 m, 4 % of range), from one ping.
WALL_FRACTION = 0.95
ROOM_SEEDS = range(24)


def _one_ping(room, **kw):
    opts = S.SonarOptions(geometry=room.geometry, speed_m_s=room.speed_m_s, t0_s=room.t0_s, **kw)
    return S.sonar_capture(room.capture, room.fs_hz, room.pulse, opts)


def test_random_rooms_first_order_walls_from_one_ping():
    found, total, lines = 0, 0, []
    for seed in ROOM_SEEDS:
        room = R.make_room(seed)
        res = _one_ping(room)
        f, n, hits = R.score_room(room, res)
        found, total = found + f, total + n
        d = np.linalg.norm(room.feet_array(), axis=1)
        lines.append(f"  seed {seed}: edge {room.edge_m:.2f} m, absorption {room.absorption:.2f}, SNR "
                     f"{room.snr_db:.0f} dB: {f}/6; walls at {np.round(d, 2)} m, nearest point "
                     f"{[round(h[1], 3) for h in hits]} m")
        # found walls are found well: the mirror model puts a specular point within a few mm
        for (ok, dist), r in zip(hits, d, strict=True):
            assert not ok or dist < max(0.15, 0.04 * r)
    report = "\n".join(lines)
    print(report)
    assert found / total >= WALL_FRACTION, f"{found}/{total} walls\n{report}"


def test_arrivals_of_different_walls_interleave_in_these_rooms():
    # the case the association is for: with a 0.5 m array most rooms have two walls whose four
    # arrivals overlap within the array's transit time
    overlap = 0
    for seed in ROOM_SEEDS:
        room = R.make_room(seed, edge_m=0.5)
        t = S.round_trip_times(room.feet_array(), room.geometry, room.speed_m_s, model="mirror")
        span = [(row.min(), row.max()) for row in t]
        overlap += any(a[0] <= b[1] and b[0] <= a[1] for i, a in enumerate(span) for b in span[i + 1:])
    assert overlap > len(ROOM_SEEDS) / 2, overlap


# -- the issue's own room through the CLI ---------------------------------------------------------------
ISSUE_DIMS = (8.0, 6.0, 3.5)
ISSUE_CENTRE = (3.8, 1.8, 1.2)  # walls 3.8, 4.2, 1.8, 4.2, 1.2, 2.3 m away


def _run(*argv):
    p = subprocess.run([sys.executable, "-m", "tetraloc", *argv], capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def issue_room(tmp_path_factory):
    d = tmp_path_factory.mktemp("issue13")
    room = R.make_room(13, dims_m=ISSUE_DIMS, absorption=0.3, snr_db=30.0, edge_m=0.5, path_m=[ISSUE_CENTRE],
                       quaternions=[[1.0, 0.0, 0.0, 0.0]])
    # the transmit instant at sample 0, as the CLI takes it without --t0-s
    k = int(round(room.t0_s * room.fs_hz))
    x = room.capture[k:]
    sf.write(str(d / "capture.wav"), x / np.max(np.abs(x)) * 0.9, int(room.fs_hz), subtype="FLOAT")
    S.write_pulse(d / "pulse.wav", room.pulse, room.fs_hz)
    return d, room, float(np.max(np.abs(x)) / 0.9)


def test_issue_room_cli_finds_the_walls_and_labels_the_opposite_wall_paths(issue_room):
    # the issue's room, array upright (face abc horizontal): two side walls are both 4.2 m away and a
    # corner path 4.205 m, so three echoes coincide on the top receiver (it is equidistant from every
    # horizontal direction); one ping resolves five walls or six, more pings the rest (next test)
    d, room, _ = issue_room
    code, out, err = _run("sonar", str(d / "capture.wav"), "--pulse", str(d / "pulse.wav"), "--array", "tetra:0.5",
                          "--speed-m-s", "343", "--out", str(d / "points.csv"), "--json")
    assert code == 0, err
    doc = json.loads(out)
    pts = doc["points"]
    xyz = np.array([[p["x_m"], p["y_m"], p["z_m"]] for p in pts])
    kinds = np.array([p["kind"] for p in pts])
    feet = room.feet_array()
    surf = xyz[kinds != "multipath"]
    hits = R.wall_hits(surf, feet)
    # found within the issue's max(15 cm, 4 %); the four walls at distinct ranges to 2 cm (the mirror model)
    assert sum(h[0] for h in hits) >= 5 and max(hits[i][1] for i in (0, 2, 4, 5)) < 0.02, hits
    # the second-order paths between opposite walls: straight along an axis at half the wall-to-wall path
    by_id = {p["id"]: p for p in pts}
    seen = 0
    for axis, width in enumerate(ISSUE_DIMS):
        for sign in (-1.0, 1.0):
            # mirror images at 2 (a + b) = 2 x width: the reflection point at the room's width
            want = np.zeros(3)
            want[axis] = sign * width
            j = int(np.argmin(np.linalg.norm(xyz - want, axis=1)))
            if np.linalg.norm(xyz[j] - want) > 0.05 * width or not (hits[2 * axis][0] and hits[2 * axis + 1][0]):
                continue  # a path is labelled where both its walls were found ("where the geometry allows")
            seen += 1
            assert kinds[j] == "multipath", (want, pts[j])
            walls = set()
            for sid in pts[j]["surfaces"]:
                s_xyz = np.array([by_id[sid][c] for c in ("x_m", "y_m", "z_m")])
                walls.add(int(np.argmin(np.linalg.norm(feet - s_xyz, axis=1))))
            assert walls == {2 * axis, 2 * axis + 1}, (want, pts[j], [by_id[s] for s in pts[j]["surfaces"]])
    assert seen >= 3, seen
    # CSV: kind and surfaces columns
    csv = S.read_points(d / "points.csv")
    assert set(csv["kind"]) <= set(S.POINT_KINDS) and "multipath" in set(csv["kind"])


def test_issue_room_more_pings_find_every_wall():
    # four pings from the issue's array position, the array turning 5 degrees a ping, at eight orientations
    one = four = full = 0
    for seed in range(1, 9):
        room = R.make_room(seed, dims_m=ISSUE_DIMS, absorption=0.3, snr_db=30.0, edge_m=0.5,
                           path_m=[ISSUE_CENTRE] * 4, period_s=0.06)
        tab = room.poses_table()
        opts = S.SonarOptions(geometry=room.geometry, speed_m_s=room.speed_m_s, t0_s=room.t0_s, period_s=0.06,
                              poses=S.Poses(tab[:, 0], tab[:, 1:4], tab[:, 4:]))
        sm = S.sonar_capture(room.capture, room.fs_hz, room.pulse, opts).points.surface_map()
        n1 = sum(h[0] for h in R.wall_hits(sm.xyz_m[sm.ping == 0], room.feet_world(0)))
        n4 = sum(h[0] for h in R.wall_hits(sm.xyz_m, room.feet_world(0)))
        one, four, full = one + n1, four + n4, full + (n4 == 6)
    assert four >= one and four >= 0.95 * 48 and full >= 7, (one, four, full)


def test_issue_room_defaults_beat_the_old_cfar(issue_room):
    d, room, _ = issue_room
    base = ["sonar", str(d / "capture.wav"), "--pulse", str(d / "pulse.wav"), "--array", "tetra:0.5",
            "--speed-m-s", "343", "--json"]
    found = {}
    for name, extra in (("default", []), ("ca", ["--cfar", "ca"])):
        code, out, err = _run(*base, *extra)
        assert code == 0, err
        doc = json.loads(out)
        xyz = np.array([[p["x_m"], p["y_m"], p["z_m"]] for p in doc["points"] if p["kind"] != "multipath"])
        found[name] = sum(h[0] for h in R.wall_hits(xyz, room.feet_array()))
    assert found["default"] >= 5 and found["default"] > found["ca"], found


# -- multipath --------------------------------------------------------------------------------------------
def test_classify_echoes_mirror_and_sum_paths():
    # walls x = -2 and x = +3 (opposite), y = +1.5 (adjacent); transmitter at the origin
    f = np.array([[-2.0, 0, 0], [3.0, 0, 0], [0, 1.5, 0]])
    # x-walls' path: image of -2 through +3 is 2*3 - (-4) = 10 -> reflection point 5; corner path of
    # -2 and +1.5: image (-4, 3, 0) -> point (-2, 1.5, 0); and a point reflector off the walls
    p = np.vstack([f, [[5.0, 0, 0], [-5.0, 0, 0], [-2.0, 1.5, 0], [0.5, -0.7, 2.2]]])
    mirror = np.array([True, True, True, True, True, True, False])
    kind, sur = S.classify_echoes(p, mirror)
    assert kind.tolist() == ["surface"] * 3 + ["multipath"] * 3 + ["point"]
    assert sorted(sur[3].tolist()) == [0, 1] and sorted(sur[4].tolist()) == [0, 1]
    assert sorted(sur[5].tolist()) == [0, 2]
    assert sur[6].tolist() == [-1, -1]


# -- a moving array ---------------------------------------------------------------------------------------
MOVE_DIMS = (6.0, 5.0, 3.0)


@pytest.fixture(scope="module")
def moving(tmp_path_factory):
    d = tmp_path_factory.mktemp("moving")
    path = np.linspace([1.5, 1.5, 1.2], [4.5, 3.5, 1.8], 10)
    room = R.make_room(3, dims_m=MOVE_DIMS, path_m=path, period_s=0.08, absorption=0.3, snr_db=30.0, edge_m=0.4)
    k = int(round(room.t0_s * room.fs_hz))
    x = room.capture[k:]
    sf.write(str(d / "capture.wav"), x / np.max(np.abs(x)) * 0.9, int(room.fs_hz), subtype="FLOAT")
    S.write_pulse(d / "pulse.wav", room.pulse, room.fs_hz)
    tab = room.poses_table()
    tab[:, 0] -= k / room.fs_hz  # times relative to the file's sample 0
    with open(d / "poses.csv", "w") as fh:
        fh.write(",".join(S.POSE_COLUMNS) + "\n")
        for row in tab:
            fh.write(",".join(f"{v:.9f}" for v in row) + "\n")
    with open(d / "array.json", "w") as fh:
        json.dump({"positions_m": room.geometry.positions_m.tolist(), "channels": [0, 1, 2, 3]}, fh)
    return d, room


def _plane_error(pl, n_true, d_true):
    n = np.asarray(pl.normal if hasattr(pl, "normal") else pl[:3])
    off = pl.offset_m if hasattr(pl, "offset_m") else pl[3]
    if n @ n_true < 0:
        n, off = -n, -off
    return math.degrees(math.acos(min(1.0, float(n @ n_true)))), abs(off - d_true)


def test_moving_array_six_walls_as_planes(moving):
    d, room = moving
    code, out, err = _run("sonar", str(d / "capture.wav"), "--pulse", str(d / "pulse.wav"), "--array",
                          str(d / "array.json"), "--speed-m-s", "343", "--period-s", "0.08", "--poses",
                          str(d / "poses.csv"), "--planes", str(d / "planes.csv"), "--out", str(d / "map.ply"),
                          "--plot", str(d / "map.png"))
    assert code == 0, err
    assert "world frame" in err
    rows = np.loadtxt(d / "planes.csv", delimiter=",", skiprows=1, ndmin=2)
    lines = []
    for n_true, d_true in zip(room.normals, room.offsets, strict=True):
        # the best-supported plane near this wall
        errs = [(_plane_error(r, n_true, d_true), r) for r in rows]
        near = [(e, r) for e, r in errs if e[0] < 5.0 and e[1] < 0.1]
        assert near, f"no plane for wall n={n_true} d={d_true}:\n{rows}"
        (ang, off), r = max(near, key=lambda er: er[1][5])
        lines.append(f"  wall n={n_true} d={d_true}: angle {ang:.3f} deg, offset {off * 100:.2f} cm, "
                     f"RMS {r[4] * 100:.2f} cm, {int(r[5])} points from {int(r[6])} pings")
        assert r[4] < 0.02 and off < 0.02 and ang < 2.0, "\n".join(lines)  # the issue's 2 cm
        assert r[6] >= 2, "\n".join(lines)  # a plane of the merged map, not of one ping
    print("\n".join(lines))
    assert (d / "map.png").stat().st_size > 20_000


def test_moving_array_ply_reads_with_plyfile(moving):
    plyfile = pytest.importorskip("plyfile")  # a test dependency; skipped only outside the test extra
    d, room = moving
    if not (d / "map.ply").exists():
        _run("sonar", str(d / "capture.wav"), "--pulse", str(d / "pulse.wav"), "--array", str(d / "array.json"),
             "--speed-m-s", "343", "--period-s", "0.08", "--poses", str(d / "poses.csv"), "--out",
             str(d / "map.ply"))
    ply = plyfile.PlyData.read(str(d / "map.ply"))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    for k in ("x", "y", "z", "nx", "ny", "nz", "strength_db", "ping", "kind", "surface_a"):
        assert k in names, names
    assert v.count > 20
    pings = np.asarray(v["ping"])
    assert set(pings.tolist()) == set(range(room.positions_m.shape[0]))
    assert np.all(np.isfinite(np.asarray(v["strength_db"])))
    # world frame: the surface points lie on the room's walls (within 3 cm), but for higher-order echoes
    # whose surfaces that ping did not find (they cannot be told from a surface)
    kind = np.asarray(v["kind"])
    xyz = np.stack([np.asarray(v[c]) for c in "xyz"], axis=1)[kind == 0]
    inside = np.all((xyz > -0.03) & (xyz < np.array(MOVE_DIMS) + 0.03), axis=1)
    on_wall = inside & np.any((np.abs(xyz) < 0.03) | (np.abs(xyz - np.array(MOVE_DIMS)) < 0.03), axis=1)
    print(f"{on_wall.sum()} of {len(xyz)} surface points on a wall")
    assert on_wall.mean() > 0.6, (on_wall.sum(), len(xyz))


def test_static_pings_improve_the_map():
    # several pings from one pose: each has its own noise; the merged map holds at least what one ping found
    found1 = found3 = 0
    for seed in (5, 9, 16, 20):
        one = R.make_room(seed)
        pos = one.positions_m[0]
        room = R.make_room(seed, path_m=[pos] * 3, quaternions=[one.quaternions[0]] * 3, period_s=0.06,
                           edge_m=one.edge_m, dims_m=one.dims_m, absorption=one.absorption, snr_db=one.snr_db - 10)
        feet = room.feet_array(0)
        opts = S.SonarOptions(geometry=room.geometry, speed_m_s=room.speed_m_s, t0_s=room.t0_s, period_s=0.06)
        res = S.sonar_capture(room.capture, room.fs_hz, room.pulse, opts)
        sm = res.points.surface_map()
        first = sm.select(sm.ping == 0)
        found1 += sum(h[0] for h in R.wall_hits(first.xyz_m, feet))
        found3 += sum(h[0] for h in R.wall_hits(sm.xyz_m, feet))
    assert found3 >= found1 and found3 >= 0.95 * 24, (found1, found3)


# -- poses ------------------------------------------------------------------------------------------------
def test_poses_interpolate_and_refuse_bad_tables(tmp_path):
    q90 = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]  # 90 degrees about z
    P = S.Poses([0.0, 1.0], [[0, 0, 0], [2, 0, 0]], [[1, 0, 0, 0], q90])
    R_, pos = P.at(0.5)
    assert np.allclose(pos, [1, 0, 0])
    assert np.allclose(R_ @ [1, 0, 0], [math.cos(math.pi / 4), math.sin(math.pi / 4), 0])
    with pytest.raises(S.SonarError, match="no pose for the ping at 3"):
        P.at(3.0)
    with pytest.raises(S.SonarError, match="has norm 2"):
        S.Poses([0.0], [[0, 0, 0]], [[2.0, 0, 0, 0]])
    f = tmp_path / "p.csv"
    f.write_text("time_s,x_m,y_m,z_m,qw,qx,qy\n0,0,0,0,1,0,0\n")
    with pytest.raises(S.SonarError, match="lacks column.*qz"):
        S.load_poses(f)


def test_cli_bad_poses_file_is_one_line(issue_room, tmp_path):
    d, _, _ = issue_room
    f = tmp_path / "p.csv"
    f.write_text("time_s,x_m,y_m,z_m,qw,qx,qy,qz\n5,0,0,0,1,0,0,0\n")
    code, _, err = _run("sonar", str(d / "capture.wav"), "--pulse", str(d / "pulse.wav"), "--array", "tetra:0.5",
                        "--speed-m-s", "343", "--poses", str(f))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "no pose for the ping at 0 s" in lines[0], err
