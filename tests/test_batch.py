"""``tetraloc batch`` on a real Dask LocalCluster of 2 workers: results equal locate per file, nothing lost
when a worker dies mid-run, an interrupted batch resumed, a corrupt capture among good ones, spans against
one pass, other options refused."""

from __future__ import annotations

import json
import math
import os
import sys

import pytest

pytest.importorskip("distributed")

from tetraloc import solver  # noqa: E402
from tetraloc.pipelines import LocateOptions, locate_file  # noqa: E402
from tetraloc.pipelines._json import json_safe  # noqa: E402
from tetraloc.pipelines.batch import MANIFEST_NAME, BatchError, batch, expand_captures  # noqa: E402
from tetraloc.pipelines.simulate import BandNoise, simulate_capture, write_capture  # noqa: E402

ARRAY = "tetra:0.1"
C = 343.0
FS = 8000.0


def _opts(**kw) -> LocateOptions:
    return LocateOptions(solver.load_array(ARRAY), speed_m_s=C, **kw)


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Four short captures (0.4 s, fixed seeds) in a folder tree, one corrupt file, one long capture."""
    root = tmp_path_factory.mktemp("archive")
    (root / "sub").mkdir()
    good = []
    for i in range(4):
        cap = simulate_capture(ARRAY, C, BandNoise(300.0, 3000.0), azimuth=math.radians(40 + 70 * i),
                               elevation=math.radians(10), fs_hz=FS, duration_s=0.4, snr_db=20.0, seed=i)
        p = root / ("sub" if i % 2 else ".") / f"cap{i}.wav"
        write_capture(cap, p)
        good.append(str(p.resolve()))
    corrupt = root / "corrupt.wav"
    corrupt.write_bytes(b"RIFF\x00\x01\x00\x00WAVEfmt " + bytes(range(200)))
    long_cap = simulate_capture(ARRAY, C, BandNoise(300.0, 3000.0), azimuth=math.radians(200),
                                elevation=math.radians(-5), fs_hz=FS, duration_s=5.0, snr_db=12.0, seed=9)
    long_dir = tmp_path_factory.mktemp("long")
    write_capture(long_cap, long_dir / "long.wav")
    return {"root": root, "good": sorted(good), "corrupt": str(corrupt.resolve()),
            "long": str((long_dir / "long.wav").resolve())}


@pytest.fixture(scope="module")
def cluster():
    """One LocalCluster of 2 worker processes for the tests that pass its address as ``scheduler``."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env={"NUMBA_NUM_THREADS": "1"}, silence_logs=50) as lc, Client(lc) as client:
        yield lc, client


def _locate_rows(path: str, options: LocateOptions) -> list[dict]:
    return [json_safe(e.to_dict()) for e in locate_file(path, options)]


def _rows_of(out, capture: str) -> list[dict]:
    m = json.loads((out / MANIFEST_NAME).read_text())
    rows = [json.loads(line) for line in (out / m["captures"][capture]["results"]).read_text().splitlines()]
    assert all(r.pop("capture") == capture for r in rows)
    return rows


def test_results_equal_locate_per_file_and_a_corrupt_file_goes_on(archive, cluster, tmp_path):
    out = tmp_path / "out"
    opts = _opts()
    summary: dict = {}
    rows = batch([archive["root"]], opts, out, scheduler=cluster[0].scheduler_address, summary=summary)
    files = archive["good"] + [archive["corrupt"]]
    assert summary["files"] == 5 and summary["done"] == 4
    assert [p for p, _ in summary["failed"]] == [archive["corrupt"]]
    reason = summary["failed"][0][1]
    assert "\n" not in reason and "corrupt.wav" in reason, reason
    m = json.loads((out / MANIFEST_NAME).read_text())
    assert sorted(m["captures"]) == sorted(files)
    assert m["captures"][archive["corrupt"]]["state"] == "failed"
    assert m["captures"][archive["corrupt"]]["reason"] == reason
    combined = [json.loads(line) for line in (out / "combined.jsonl").read_text().splitlines()]
    assert combined == rows
    # the combined file is the rows as json.dumps writes them, one a line (its bytes are the workers')
    assert (out / "combined.jsonl").read_text() == "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows)
    want = []
    for p in archive["good"]:
        ref = _locate_rows(p, opts)
        assert ref and _rows_of(out, p) == ref, p
        want += [{**r, "capture": p} for r in ref]
    assert rows == want  # the combined table: every capture's rows, in capture order


def test_combine_joins_json_lines_files_whole(tmp_path):
    from tetraloc.pipelines.batch import _combine

    a, b, c = tmp_path / "a.jsonl", tmp_path / "b.jsonl", tmp_path / "c.jsonl"
    a.write_text('{"x": 1.5, "s": "\\u00e9"}\n\n{"x": 2}\n')
    b.write_text("")  # a capture with no estimates
    c.write_text('{"x": 0.1}')  # no newline after the last row
    rows = _combine([str(a), str(b), str(c)], str(tmp_path / "combined.jsonl"), "jsonl")
    assert rows == [{"x": 1.5, "s": "\u00e9"}, {"x": 2}, {"x": 0.1}]
    lines = (tmp_path / "combined.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines if line.strip()] == rows


@pytest.mark.parametrize("fmt", ["jsonl", "parquet"])
def test_combine_takes_the_results_read_as_units_came_in(tmp_path, fmt):
    """The batch reads each unit's results when it comes in (while the workers run the others): the
    combined table is then the same as from the files, which are not read again."""
    if fmt == "parquet":
        pytest.importorskip("pyarrow")
    from tetraloc.pipelines.batch import _combine, _read_unit, _write_rows

    paths = []
    for i, rows in enumerate([[{"x": 1.5, "s": "a"}, {"x": 2.0, "s": "b"}], [], [{"x": 0.1, "s": "c"}]]):
        paths.append(str(tmp_path / f"u{i}.{fmt}"))
        if rows or fmt == "jsonl":
            _write_rows(paths[-1], rows, fmt)
        else:
            _write_rows(paths[-1], [{"x": 0.0, "s": "z"}], fmt)
    want = _combine(paths, str(tmp_path / f"want.{fmt}"), fmt)
    loaded = {p: _read_unit(p, fmt) for p in paths[:2]}
    for p in paths[:2]:
        os.unlink(p)  # taken from what was read
    got = _combine(paths, str(tmp_path / f"got.{fmt}"), fmt, loaded)
    assert got == want
    assert (tmp_path / f"got.{fmt}").read_bytes() == (tmp_path / f"want.{fmt}").read_bytes()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_unit_sets_the_workers_malloc_thresholds(tmp_path):
    """Dask starts a worker with MALLOC_TRIM_THRESHOLD_=65536, which also freezes glibc's mmap threshold at
    128 KiB: every array above it is mapped and page-faulted afresh. A unit's first call sets both
    thresholds; counted here as page faults of 50 arrays of 800 kB, before and after, in such a process."""
    import subprocess

    code = (
        "import resource, numpy as np\n"
        "from tetraloc.pipelines.batch import _worker_malloc\n"
        "def faults():\n"
        "    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    for _ in range(50):\n"
        "        a = np.ones(100_000); del a\n"
        "    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0\n"
        "before = faults(); _worker_malloc(); faults(); print(before, faults())\n")
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    before, after = map(int, out.stdout.split())
    assert before > 5000 and after < 100, (before, after)


def test_parquet_rows_equal_locate(archive, cluster, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    opts = _opts()
    good = archive["good"][:2]
    rows = batch(good, opts, tmp_path, scheduler=cluster[0].scheduler_address, fmt="parquet")
    m = json.loads((tmp_path / MANIFEST_NAME).read_text())
    for p in good:
        got = pq.read_table(tmp_path / m["captures"][p]["results"]).to_pylist()
        ref = _locate_rows(p, opts)
        keys = ("time_s", "azimuth_deg", "elevation_deg", "azimuth_std_deg", "quality", "status", "flags")
        assert [{k: r[k] for k in keys} for r in got] == [{k: r[k] for k in keys} for r in ref]
    assert len(rows) == pq.read_table(tmp_path / "combined.parquet").num_rows


class _KillOnce:
    """A worker plugin that kills its worker process when the first unit starts executing (once: a marker
    file remembers it), so that the unit must be run again elsewhere."""

    name = "tetraloc-test-kill-once"

    def __init__(self, marker: str):
        self.marker = marker

    def setup(self, worker):
        pass

    def teardown(self, worker):
        pass

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and not os.path.exists(self.marker):
            with open(self.marker, "w") as fh:
                fh.write(str(key))
            os._exit(1)


def test_a_worker_killed_mid_run_has_its_unit_redone(archive, cluster, tmp_path):
    import cloudpickle
    from distributed import WorkerPlugin

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    lc, client = cluster
    marker = tmp_path / "killed"
    plugin = type("KillOnce", (_KillOnce, WorkerPlugin), {})(str(marker))
    client.register_plugin(plugin, name=_KillOnce.name)
    try:
        summary: dict = {}
        batch(archive["good"], _opts(), tmp_path / "out", scheduler=lc.scheduler_address, summary=summary)
    finally:
        client.unregister_worker_plugin(_KillOnce.name)
        client.wait_for_workers(2, timeout=60)
    assert marker.exists()  # a worker did die while running a unit
    assert summary["done"] == 4 and not summary["failed"]
    for p in archive["good"]:
        assert _rows_of(tmp_path / "out", p) == _locate_rows(p, _opts()), p


class _Stop(Exception):
    pass


def test_an_interrupted_batch_resumed_does_only_the_rest(archive, tmp_path):
    out = tmp_path / "out"
    seen: list[str] = []

    def stop_after_two(info):
        if info["event"] == "unit":
            seen.append(info["unit"])
            if len(seen) == 2:
                raise _Stop

    with pytest.raises(_Stop):  # a batch on its own LocalCluster of 2 workers
        batch(archive["good"], _opts(), out, workers=2, progress=stop_after_two)
    m = json.loads((out / MANIFEST_NAME).read_text())
    states = {p: c["state"] for p, c in m["captures"].items()}
    assert sorted(p for p, s in states.items() if s == "done") == sorted(seen)
    assert sorted(p for p, s in states.items() if s == "pending") == sorted(set(archive["good"]) - set(seen))
    mtimes = {p: os.stat(out / m["captures"][p]["results"]).st_mtime_ns for p in seen}

    again: list[str] = []
    summary: dict = {}
    rows = batch(archive["good"], _opts(), out, scheduler=None, workers=2, summary=summary,
                 progress=lambda i: again.append(i["unit"]) if i["event"] == "unit" else None)
    assert sorted(again) == sorted(set(archive["good"]) - set(seen))  # only the rest ran
    assert summary["skipped"] == 2 and summary["done"] == 4
    assert {p: os.stat(out / m["captures"][p]["results"]).st_mtime_ns for p in seen} == mtimes
    assert rows == [{**r, "capture": p} for p in archive["good"] for r in _locate_rows(p, _opts())]


def test_resume_with_other_options_is_refused(archive, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    # the manifest a batch with c = 343 m/s writes before any unit runs
    from tetraloc.pipelines.batch import _hash, _options_record

    rec = _options_record(_opts(), "jsonl", None, 5.0)
    (out / MANIFEST_NAME).write_text(json.dumps({"version": 1, "options_hash": _hash(rec), "options": rec,
                                                 "captures": {}}))
    with pytest.raises(BatchError, match=r"speed_m_s 343.0 -> 340.0.*--force") as ei:
        batch(archive["good"], LocateOptions(solver.load_array(ARRAY), speed_m_s=340.0), out)
    assert "\n" not in str(ei.value)
    with pytest.raises(BatchError, match=r"format \"jsonl\" -> \"parquet\""):
        batch(archive["good"], _opts(), out, fmt="parquet")


def test_spans_give_the_estimates_of_one_pass(archive, cluster, tmp_path):
    opts = _opts()
    summary: dict = {}
    rows = batch([archive["long"]], opts, tmp_path, scheduler=cluster[0].scheduler_address, span_s=1.5,
                 span_lead_s=1.0, summary=summary)
    m = json.loads((tmp_path / MANIFEST_NAME).read_text())
    c = m["captures"][archive["long"]]
    assert c["state"] == "done" and len(c["spans"]) == 4  # 1.5 s spans of a 5 s capture (block-aligned)
    assert c["handed"]["mode"] == "continuous" and c["handed"]["span_n"] == 12000
    ref = _locate_rows(archive["long"], opts)
    assert len(ref) == 50 and sum(r["status"] == "ok" for r in ref) > 40
    assert [{k: v for k, v in r.items() if k != "capture"} for r in rows] == ref


def test_captures_expand_and_an_empty_set_is_refused(archive, tmp_path):
    got = expand_captures([archive["root"], os.path.join(archive["root"], "sub", "*.wav")])
    assert got == sorted(archive["good"] + [archive["corrupt"]])
    (tmp_path / "notes.json").write_text("{}")
    with pytest.raises(BatchError, match="no captures to process"):
        expand_captures([tmp_path])
    with pytest.raises(BatchError, match="matches no file"):
        expand_captures([str(tmp_path / "*.flac")])


def test_cli_batch_summary_and_exit_code(archive, cluster, tmp_path, capsys):
    from tetraloc.pipelines.cli import main

    args = [*archive["good"][:2], archive["corrupt"], "--array", ARRAY, "--speed-m-s", "343", "--out",
            str(tmp_path), "--scheduler", cluster[0].scheduler_address]
    assert main(["batch", *args]) == 1  # a capture failed
    err = capsys.readouterr().err
    assert "2 of 3 captures done, 1 failed" in err and f"failed: {archive['corrupt']}: " in err
    assert "ETA" in err and "h of audio" in err
    with pytest.raises(SystemExit) as ei:
        main(["batch", *args, "--workers", "2"])
    assert ei.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    args[args.index("343")] = "300"
    assert main(["batch", *args]) == 2
    assert "other options (locate.speed_m_s 343.0 -> 300.0)" in capsys.readouterr().err
