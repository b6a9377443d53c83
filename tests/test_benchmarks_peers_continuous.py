"""The peers part's continuous-source section (benchmarks/peers.py) and its report on old and new latest.json.

Needs pyroomacoustics (a test dependency). The section runs on two tiny scenes;
``python -m benchmarks --render`` runs in a subprocess (the benchmark pins its
process to one core on import).
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from benchmarks import peers  # noqa: E402

METHODS = ("tetraloc", "tetraloc_continuous", *peers.CONT_PEERS)


def test_design_balances_the_factors():
    d = peers.continuous_design(54)
    assert len({s for s, *_ in d}) == 54
    for k in range(6):  # every 9 scenes: each pair of (source, RT60, edge, distance) once
        for i, j in ((1, 2), (1, 3), (1, 4), (2, 3), (2, 4), (3, 4)):
            assert len({(r[i], r[j]) for r in d[9 * k:9 * k + 9]}) == 9, (k, i, j)
    for half in (d[:27], d[27:]):  # each (source, RT60, edge) once
        assert len({r[1:4] for r in half}) == 27
    first = {r[1:4]: r[4] for r in d[:27]}
    assert all(first[r[1:4]] != r[4] for r in d[27:])  # repeated at another distance


@pytest.fixture(scope="module")
def cont():
    return peers.run_continuous(n_scenes=2, duration_s=0.5, peer_blocks=1, log=lambda s: None)


def test_run_continuous_fields(cont):
    for k in METHODS:
        r = cont[k]
        for f in ("located_fraction", "median_deg", "p95_deg", "seconds_per_audio_second", "by_rt60", "by_source"):
            assert f in r, (k, f)
        assert 0.0 <= r["located_fraction"] <= 1.0
        assert r["seconds_per_audio_second"] > 0
    for p in peers.CONT_PEERS:
        assert cont[p]["located_fraction"] == 1.0 and cont[p]["n_blocks"] == 2
    for k in peers.CONT_MODES:
        assert set(cont[k]["wins"]) == set(peers.CONT_PEERS)
        assert all(0.0 <= cont[k]["wins"][p] <= cont[k]["wins_median"][p] <= 1.0 for p in peers.CONT_PEERS)
    assert len(cont["scenes"]) == 2 and cont["setup"]["peer_blocks"] == 1


def test_add_continuous_keeps_the_burst_keys(cont):
    burst = {"n": 3, "scenes": 1, "median_deg": 0.4, "p95_deg": 1.0, "max_deg": 1.1,
             "seconds_per_audio_second": 0.01, "by_rt60": {}, "blocks_without_estimate": 5}
    srp = {"n": 1, "median_deg": 0.7, "coarse_grid": {}}
    out = peers.add_continuous({"tetraloc_continuous": dict(burst), "SRP": dict(srp), "tetraloc": {"n": 3}}, cont)
    assert out["tetraloc_continuous"]["burst"] == burst
    assert out["tetraloc_continuous"]["located_fraction"] == cont["tetraloc_continuous"]["located_fraction"]
    assert peers.burst_figures(out, "tetraloc_continuous") == burst
    assert peers.burst_figures({"tetraloc_continuous": burst}, "tetraloc_continuous") == burst  # old layout
    assert {k: out["SRP"][k] for k in srp} == srp and out["SRP"]["continuous"] == cont["SRP"]
    assert out["tetraloc"]["n"] == 3 and "continuous" in out["tetraloc"] and "GCC-LS" in out
    assert out["continuous"]["scenes"] == cont["scenes"]


def _render(tmp_path, res):
    (tmp_path / "latest.json").write_text(json.dumps(res))
    subprocess.run([sys.executable, "-m", "benchmarks", "--render", "--out", str(tmp_path)], cwd=ROOT, check=True,
                   capture_output=True, timeout=120)
    return (tmp_path / "report.md").read_text(), (tmp_path / "README_performance.md").read_text()


def _old_results():
    row = {"n": 3, "scenes": 1, "median_deg": 0.1, "p95_deg": 0.3, "max_deg": 0.4, "seconds_per_audio_second": 0.01,
           "by_rt60": {"0.2": {"median_deg": 0.1, "p95_deg": 0.3}}}
    q = {"n_scenes": 1, "grid_deg": 2.0, "rt60_s": [0.2, 0.4, 0.7], "snr_db": [10.0], "note": "burst captures",
         "scenes": [{"seed": 0, "rt60_s": 0.2, "snr_db": 10.0, "tetraloc": [0.1, 0.1, 0.1], "tetraloc_continuous":
                     [0.4], "SRP": 0.7, "MUSIC": 0.8, "NormMUSIC": 0.6, "TOPS": 2.0}],
         "tetraloc": {**row, "missed_bursts": 0}, "tetraloc_continuous": {**row, "blocks_without_estimate": 20}}
    for k in ("SRP", "MUSIC", "NormMUSIC", "TOPS"):
        q[k] = {**row, "n": 1, "median_deg": 0.7, "coarse_grid": {}}
    machine = {k: "x" for k in ("date", "cpu", "cores", "measured_on_core", "python", "numpy", "numba",
                                "pyroomacoustics", "commit")}
    return {"quick": True, "machine": machine, "runtime_s": 1.0, "peers": q}


def test_render_an_old_latest_json(tmp_path):
    report, perf = _render(tmp_path, _old_results())
    assert "| tetraloc_continuous | 3 |" in report and "located fraction" not in report
    assert "located fraction" not in perf


def test_render_with_the_continuous_section(tmp_path, cont):
    res = _old_results()
    peers.add_continuous(res["peers"], cont)
    report, perf = _render(tmp_path, res)
    assert "| tetraloc_continuous | 3 |" in report  # the burst table still shows the burst figures
    for text in (report, perf):
        assert "| method | located fraction |" in text
        for name in ("tetraloc (auto)", "tetraloc_continuous", *peers.CONT_PEERS):
            assert f"\n| {name} | " in text.split("| method | located fraction |")[1], name
    assert "Continuous sources (2 scenes" in report  # the finding


def test_update_measures_one_part_and_keeps_the_others(tmp_path):
    res = _old_results()
    (tmp_path / "latest.json").write_text(json.dumps(res))
    cmd = [sys.executable, "-m", "benchmarks", "--update", "--parts", "6", "--out", str(tmp_path)]
    refused = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert refused.returncode != 0 and "is from a --quick run" in refused.stderr  # a full part in a quick file
    assert json.loads((tmp_path / "latest.json").read_text()) == res  # nothing written
    subprocess.run([*cmd, "--quick"], cwd=ROOT, check=True, capture_output=True, timeout=300)
    out = json.loads((tmp_path / "latest.json").read_text())
    assert out["peers"] == res["peers"] and out["machine"] == res["machine"]  # the first run's, as measured
    assert out["radio"]["rows"] and [u["parts"] for u in out["updates"]] == [[6]]
    report = (tmp_path / "report.md").read_text()
    assert "Part 6 re-measured" in report and "the other parts' figures are the first run's" in report
    assert "| tetraloc_continuous | 3 |" in report  # the kept part still rendered
