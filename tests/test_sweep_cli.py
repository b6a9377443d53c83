"""The paper's simulation sweep and the command line around it."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tetraloc.pipelines import cli
from tetraloc.pipelines.sweep import PAPER_DISTANCES_M, run_sweep

# The far-field bias of the paper's method for the 0.5 m array: about R^2 / 2x
# in range, so a positional error that does not shrink with distance. Measured
# maximum 8.839 cm; the paper reports it as roughly constant.
SIMPLEX_MAX_CM = (8.0, 9.5)


@pytest.fixture(scope="module")
def simplex():
    return run_sweep("simplex")


@pytest.fixture(scope="module")
def exact():
    return run_sweep("exact")


def test_simplex_positional_error_is_constant_with_distance(simplex):
    far = [r for r in simplex.rows if r.distance_m >= 10]
    for r in far:
        assert SIMPLEX_MAX_CM[0] < r.max_cm < SIMPLEX_MAX_CM[1], r
    avg = np.array([r.avg_cm for r in far])
    assert np.ptp(avg) / avg.mean() < 0.01, avg


def test_simplex_bearing_error_has_threefold_symmetry(simplex):
    grid = simplex.rows[3].bearing_error_deg  # 1000 m; rows of the grid are bearings
    step = int(round(120 / (simplex.bearings_deg[1] - simplex.bearings_deg[0])))
    np.testing.assert_allclose(np.roll(grid, step, axis=0), grid, atol=1e-9)
    # the elevation error is read from vertex d: it depends on elevation, hardly on bearing
    e = simplex.rows[3].elevation_error_deg
    assert np.max(np.ptp(e, axis=0)) < 0.01 * np.max(np.abs(e))


def test_simplex_best_vertex_option_runs_and_is_no_worse_far_out():
    best = run_sweep("simplex", distances_m=(1000.0,), up_vertex="best")
    assert best.rows[0].max_cm < SIMPLEX_MAX_CM[1]


def test_exact_is_at_round_off_where_the_solution_is_unique(exact):
    for r in exact.rows:
        limit = 1e-2 if r.distance_m <= 100_000 else 1e-1
        assert r.max_cm_unambiguous < limit, (r.distance_m, r.max_cm_unambiguous)
        # resolving each flagged ambiguity towards the truth, as a hint would
        assert r.max_cm_resolved < limit, (r.distance_m, r.max_cm_resolved)
        if r.distance_m >= 100 and r.distance_m != 10_000:
            assert r.max_cm < limit, (r.distance_m, r.max_cm)


def test_far_twin_is_flagged_and_both_solutions_fit():
    # At 10 km, bearing 90, elevation 35 (near a direction where the range is not
    # observable to first order) a second source 12.4 km away gives the same
    # differences: the solver must say so and return both.
    from tetraloc import solver

    g = solver.regular_tetrahedron(0.5)
    u = solver.direction_vector(np.radians(90.0), np.radians(35.0))
    r = solver.range_differences(10_000.0 * u, g)
    s = solver.solve(r, g, "exact")
    assert solver.flag_names(s.flags) == ["ambiguous"]
    cands = [(s.direction, s.range_m), (s.alt_direction, s.alt_range_m)]
    for d, rng in cands:
        fit = solver.range_differences(rng * d, g)
        np.testing.assert_allclose(fit - fit.mean(), r - r.mean(), atol=1e-15)
    errs = [np.arccos(min(1.0, float(d @ u))) for d, _ in cands]
    assert min(errs) < 1e-12


def test_exact_far_below_the_paper_method(exact, simplex):
    for re_, rs in zip(exact.rows, simplex.rows, strict=True):
        if re_.distance_m >= 100:
            assert re_.max_cm < 1e-2 * rs.max_cm


def test_sweep_json_schema(capsys):
    assert cli.main(["sweep", "--method", "exact", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    d = json.loads(out[0])
    assert d["method"] == "exact" and d["edge_m"] == 0.5
    assert [r["distance_m"] for r in d["rows"]] == list(PAPER_DISTANCES_M)
    for r in d["rows"]:
        assert {"distance_m", "min_cm", "avg_cm", "max_cm"} <= set(r)
        assert r["min_cm"] <= r["avg_cm"] <= r["max_cm"]


def test_sweep_table_and_plots(tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="plots are an optional extra: pip install '.[plot]'")
    assert cli.main(["sweep", "--distances-m", "10", "1000", "--plot", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "max_cm" in out and "1,000" in out
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["sweep_simplex_1000m.png", "sweep_simplex_10m.png", "sweep_simplex_summary.png"]
    for p in tmp_path.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sweep", "--edge-m", "-1"], "must be a positive number of metres"),
        (["sweep", "--edge-m", "abc"], "is not a number"),
        (["sweep", "--method", "magic"], "invalid choice"),
        (["sweep", "--distances-m", "0"], "must be a positive number"),
    ],
)
def test_bad_arguments_give_one_clear_line(argv, message):
    p = subprocess.run([sys.executable, "-m", "tetraloc", *argv], capture_output=True, text=True)
    assert p.returncode == 2
    assert message in p.stderr
    assert "Traceback" not in p.stderr


def test_no_command_prints_help():
    p = subprocess.run([sys.executable, "-m", "tetraloc"], capture_output=True, text=True)
    assert p.returncode == 2 and "COMMAND" in p.stdout


def test_demo_runs(capsys):
    assert cli.main(["demo"]) == 0
    out = capsys.readouterr().out
    assert "method simplex" in out and "method exact" in out


def test_json_output_never_has_nan():
    got = cli.dump_json({"a": float("nan"), "b": [1.0, float("inf")]})
    assert got == '{"a": null, "b": [1.0, null]}'
