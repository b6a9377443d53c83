"""The command-line grammar: usage per subcommand, one spelling per idea, checks before the work,
summaries that say what the rows say together, and one line per error."""

from __future__ import annotations

import csv
import io
import json
import shlex
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from tetraloc.pipelines import cli

ROOT = Path(__file__).resolve().parent.parent
AIR = str(ROOT / "data" / "noise_air.flac")
GOLD = ROOT / "tests" / "golden" / "captures"
LOC = ["--array", "tetra:0.1", "--speed-m-s", "343", "--no-progress"]


def _run(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_error(err: str, *parts: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tetraloc: error: "), err
    for p in parts:
        assert p in lines[0], err
    return lines[0]


def _noise(tmp_path, name="cap.wav", scale=1.0):
    x, fs = sf.read(AIR, dtype="float64")
    p = tmp_path / name
    sf.write(p, np.clip(x * scale, -1.0, 1.0), fs, subtype="FLOAT")
    return str(p)


# -- usage ---------------------------------------------------------------------------------
def test_unknown_flag_prints_the_subcommands_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["locate", "x.wav", "--methd", "exact"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: tetraloc locate "), err
    assert "--methd" in err and "did you mean --method?" in err


def test_unknown_flag_of_sweep_prints_sweeps_usage(capsys):
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--edges-m", "0.5"])
    assert capsys.readouterr().err.startswith("usage: tetraloc sweep ")


def test_bare_tetra_preset_needs_the_edge(capsys):
    code, _, err = _run(capsys, "locate", AIR, "--array", "tetra", "--speed-m-s", "343", "--no-progress")
    assert code == 2
    _one_error(err, "tetra:EDGE_M", "'tetra'")


# -- one spelling per idea -----------------------------------------------------------------
def test_band_is_lo_hi_everywhere_old_spellings_hidden(capsys, tmp_path):
    parser = cli.build_parser()
    helps = {name: p.format_help() for name, p in parser.parse_args([])._subparsers.items()}
    for name in ("locate", "listen", "synth"):
        assert "--band-hz LO:HI" in helps[name], name
    for name in ("synth", "pulse", "listen"):
        assert "--samplerate-hz" in helps[name] and "--fs " not in helps[name], name
    assert "--duration-s" in helps["listen"] and "--duration " not in helps["listen"]
    assert "--band " not in helps["locate"] and "--json" not in helps["locate"].split("--format")[0]
    # the old spellings still parse to the same values
    a = parser.parse_args(["locate", "x", "--array", "tetra:0.1", "--speed-m-s", "343", "--band", "200:900"])
    b = parser.parse_args(["locate", "x", "--array", "tetra:0.1", "--speed-m-s", "343", "--band-hz", "200:900"])
    assert a.band == b.band == (200.0, 900.0)
    old = ["synth", str(tmp_path / "o.wav"), "--array", "tetra:0.1", "--speed-m-s", "343", "--azimuth-deg", "0",
           "--elevation-deg", "0", "--signal", "noise", "--duration-s", "0.05", "--seed", "4"]
    assert cli.main([*old, "--fs", "16000", "--band-hz", "300", "3000"]) == 0
    first = sf.read(tmp_path / "o.wav")[0]
    cmd = json.loads((tmp_path / "o.json").read_text())["command"]
    assert "--band-hz 300.0:3000.0" in cmd and "--samplerate-hz 16000.0" in cmd and "--fs" not in cmd
    words = shlex.split(cmd)[1:]
    assert cli.main([*words, "--force"]) == 0  # the stored command re-makes the same samples
    assert np.array_equal(sf.read(tmp_path / "o.wav")[0], first)


def test_bundled_commands_use_todays_spelling():
    for name in ("noise_air", "pinger_water", "near_source"):
        cmd = json.loads((ROOT / "data" / f"{name}.json").read_text())["command"]
        words = shlex.split(cmd)
        assert "--samplerate-hz" in words and "--fs" not in words
        cli.build_parser().parse_args(words[1:])


def test_synth_refuses_to_overwrite(capsys, tmp_path):
    out = tmp_path / "s.wav"
    argv = ["synth", str(out), "--array", "tetra:0.1", "--speed-m-s", "343", "--azimuth-deg", "10",
            "--elevation-deg", "0", "--signal", "noise", "--duration-s", "0.02"]
    assert _run(capsys, *argv)[0] == 0
    before = out.read_bytes()
    code, _, err = _run(capsys, *argv, "--seed", "9")
    assert code == 2
    _one_error(err, str(out), "--force")
    assert out.read_bytes() == before
    assert _run(capsys, *argv, "--seed", "9", "--force")[0] == 0
    assert out.read_bytes() != before


def test_sweep_json_names_the_up_vertex(capsys):
    code, out, _ = _run(capsys, "sweep", "--distances-m", "10", "--json")
    assert code == 0 and json.loads(out)["up_vertex"] == "d"


# -- checks before the analysis ------------------------------------------------------------
def test_plot_to_a_missing_folder_fails_first(capsys, tmp_path, monkeypatch):
    called = []
    monkeypatch.setattr("tetraloc.pipelines._cli_locate.locate_file", lambda *a, **k: called.append(1) or iter(()))
    code, out, err = _run(capsys, "locate", AIR, *LOC, "--plot", str(tmp_path / "nope" / "p.png"))
    assert code == 2 and not called and out == ""
    _one_error(err, "nope", "does not exist")


def test_plot_without_matplotlib_fails_first(capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "matplotlib" else real(n, *a))
    code, out, err = _run(capsys, "locate", AIR, *LOC, "--plot", "p.png")
    assert code == 2 and out == ""
    _one_error(err, "matplotlib")


# -- summaries -----------------------------------------------------------------------------
def test_summary_starts_its_own_line_and_rows_end_clean(capsys):
    code, out, err = _run(capsys, "locate", AIR, *LOC)
    assert code == 0
    assert out.endswith("\n") and all(ln == ln.rstrip() for ln in out.splitlines())
    assert err.splitlines()[-1].startswith("continuous mode, 1.00 s at 48000 Hz: 10 of 10 estimates located")


def test_heavy_clipping_is_noted_and_warned(capsys, tmp_path):
    p = _noise(tmp_path, scale=200.0)
    code, out, err = _run(capsys, "locate", p, *LOC)
    assert code == 0
    rows = out.splitlines()[1:]
    assert rows and all("clipped: a " in r and "d " in r for r in rows)
    warn = [ln for ln in err.splitlines() if ln.startswith("tetraloc: warning:")]
    assert len(warn) == 1 and "channel(s) 0, 1, 2, 3 clipped" in warn[0] and "lower the input gain" in warn[0]


def test_extra_channels_are_named_and_chosen(capsys, tmp_path):
    x, fs = sf.read(AIR, dtype="float64")
    y = np.zeros((x.shape[0], 8))
    y[:, 4:] = x
    p = str(tmp_path / "eight.wav")
    sf.write(p, y, fs, subtype="FLOAT")
    code, out, err = _run(capsys, "locate", p, *LOC, "--format", "jsonl")
    assert code == 0 and "using channels a=0, b=1, c=2, d=3 of the capture's 8" in err
    assert "--channels" in err
    code, out2, err2 = _run(capsys, "locate", p, *LOC, "--format", "jsonl", "--channels", "4-7")
    assert code == 0 and "using channels a=4, b=5, c=6, d=7 of the capture's 8" in err2
    want = [json.loads(ln) for ln in _run(capsys, "locate", AIR, *LOC, "--json")[1].splitlines()]
    got = [json.loads(ln) for ln in out2.splitlines()]
    assert [g["azimuth_deg"] for g in got] == [w["azimuth_deg"] for w in want]
    assert [ch["channel"] for ch in got[0]["channels"]] == [4, 5, 6, 7]
    code, _, err3 = _run(capsys, "locate", p, *LOC, "--channels", "5-8")
    assert code == 2
    _one_error(err3, "only 8 channel(s)")
    code, _, err4 = _run(capsys, "locate", p, *LOC, "--channels", "4,5")
    assert code == 2
    _one_error(err4, "4 sensors")


def test_short_file_says_why_nothing_was_located(capsys, tmp_path):
    x, fs = sf.read(AIR, dtype="float64")
    p = str(tmp_path / "short.wav")
    sf.write(p, x[:100], fs, subtype="FLOAT")
    code, out, err = _run(capsys, "locate", p, *LOC, "--mode", "continuous")
    assert code == 0
    assert "0 of 0 estimates located: the capture (100 frames" in err and "--block-s" in err


def test_wrong_speed_is_said_in_the_summary(capsys):
    code, out, err = _run(capsys, "locate", str(GOLD / "noise_far.flac"), "--array", "tetra:0.1",
                          "--speed-m-s", "250", "--no-progress")
    assert code == 0
    summary, warn = err.splitlines()[-2:]
    assert "estimates located" in summary
    assert warn.startswith("tetraloc: warning: ") and "flagged inconsistent" in warn and "--speed-m-s 250" in warn
    assert "near 34" in warn  # the delays point at about 343 m/s


def test_a_near_twin_is_said_in_the_warnings(capsys, tmp_path):
    """A far source from a direction where a near one (0.4-1 m from the 0.1 m array) fits as well:
    the run warns, with the ranges and the options that decide; --min-range-m 50 silences it."""
    import math

    from tetraloc import solver
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture, write_capture

    cap = simulate_capture(solver.regular_tetrahedron(0.1), 343.0, BandNoise(), azimuth=math.radians(117),
                           elevation=0.0, duration_s=1.0, snr_db=20, seed=2)
    p = str(tmp_path / "twin.wav")
    write_capture(cap, p, subtype="FLOAT")
    code, out, err = _run(capsys, "locate", p, *LOC, "--mode", "continuous")
    assert code == 0
    warn = [w for w in err.splitlines() if "near_twin" in w]
    assert len(warn) == 1 and warn[0].startswith("tetraloc: warning: ")
    assert "0.4-1 m away for this array" in warn[0] and "--max-range-m" in warn[0] and "--min-range-m 50" in warn[0]
    code, out, err = _run(capsys, "locate", p, *LOC, "--mode", "continuous", "--min-range-m", "50")
    assert code == 0 and "near_twin" not in err


def test_a_near_source_is_said_in_the_warnings(capsys):
    """The default far-field solve of a source 1 m from a 0.5 m array carries its curvature: the run
    warns with the exact check's range and the directions' departure, which are the exact solver's
    (the same rows with --method exact), and names --method exact; with it, no such warning."""
    from tetraloc import solver
    from tetraloc.pipelines import LocateOptions, locate_file

    near = str(ROOT / "data" / "near_source.flac")
    args = ["--array", "tetra:0.5", "--speed-m-s", "343", "--no-progress"]
    code, out, err = _run(capsys, "locate", near, *args)
    warn = [w for w in err.splitlines() if "flagged near_field:" in w]
    assert code == 0 and len(warn) == 1 and warn[0].startswith("tetraloc: warning: 5 of 5 located")
    assert "about 1 m away" in warn[0] and "--method exact" in warn[0] and "--speed-m-s is off" in warn[0]
    g = solver.regular_tetrahedron(0.5)
    far = list(locate_file(near, LocateOptions(geometry=g, speed_m_s=343.0, mode="continuous")))
    exact = list(locate_file(near, LocateOptions(geometry=g, speed_m_s=343.0, mode="continuous", method="exact")))
    for f, x in zip(far, exact, strict=True):
        assert "near_field" in f.flags and abs(f.near_check_range_m - x.range_m) < 1e-9
        u, v = (solver.direction_vector(np.radians(e.azimuth_deg), np.radians(e.elevation_deg)) for e in (f, x))
        shift = np.degrees(np.arccos(np.clip(u @ v, -1.0, 1.0)))  # a few degrees: arccos is exact enough
        assert 2.0 < f.near_check_shift_deg < 5.0 and abs(f.near_check_shift_deg - shift) < 1e-6
        assert abs(x.range_m - 1.0) < 0.01 and f.azimuth_std_deg > f.near_check_shift_deg / 2
    code, out, err = _run(capsys, "locate", near, *args, "--method", "exact")
    assert code == 0 and "near_field" not in err


def test_unconfirmed_rows_are_counted_in_the_summary(capsys, tmp_path):
    """One block from another direction amid a steady source's: the summary counts it."""
    import math

    from tetraloc import solver
    from tetraloc.pipelines.simulate import BandNoise, simulate_capture

    g = solver.regular_tetrahedron(0.1)
    parts = [simulate_capture(g, 343.0, BandNoise(), azimuth=math.radians(az), elevation=math.radians(25),
                              duration_s=d, snr_db=10, seed=seed).samples
             for az, d, seed in ((100.0, 1.0, 5), (160.0, 0.1, 6), (100.0, 0.5, 7))]
    x = np.concatenate(parts)
    p = str(tmp_path / "lone.wav")
    sf.write(p, 0.5 * x / np.max(np.abs(x)), 48000, subtype="FLOAT")
    code, out, err = _run(capsys, "locate", p, *LOC, "--mode", "continuous")
    summary = [ln for ln in err.splitlines() if "estimates located" in ln]
    assert code == 0 and len(summary) == 1 and "16 of 16 estimates located (1 flagged unconfirmed" in summary[0]
    assert "section 8.15" in summary[0] and out.count("unconfirmed") == 1
    code, out, err = _run(capsys, "locate", AIR, *LOC)
    assert code == 0 and "unconfirmed" not in err


# -- formats -------------------------------------------------------------------------------
def test_csv_and_jsonl_carry_the_same_numbers(capsys):
    _, js, _ = _run(capsys, "locate", AIR, *LOC, "--json")
    _, cs, _ = _run(capsys, "locate", AIR, *LOC, "--format", "csv")
    _, cs2, _ = _run(capsys, "locate", AIR, *LOC, "--csv")
    assert cs == cs2
    recs = [json.loads(ln) for ln in js.splitlines()]
    rows = list(csv.DictReader(io.StringIO(cs)))
    assert len(rows) == len(recs) == 10
    for r, j in zip(rows, recs, strict=True):
        assert float(r["azimuth_deg"]) == j["azimuth_deg"] and r["status"] == j["status"]
        assert r["range_m"] == "" and r["flags"] == ";".join(j["flags"])


# -- errors --------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, part", [
    (["locate", "missing.wav", *LOC], "does not exist"),
    (["locate", AIR, "--array", "tetra:x", "--speed-m-s", "343"], "tetra:"),
    (["locate", AIR, *LOC, "--band-hz", "100:30000"], "Nyquist"),
    (["locate", AIR, *LOC, "--pfa", "0.7"], "pfa must be a false-alarm probability"),
    (["sonar", AIR, "--pulse", AIR, "--array", "tetra:0.1", "--speed-m-s", "1482", "--out", "p.txt"], ".csv"),
    (["pulse", "p.wav", "--f0-hz", "1000", "--duration-s", "0.01"], "--samplerate-hz"),
])
def test_every_error_is_one_line_exit_2(capsys, argv, part):
    code, _, err = _run(capsys, *argv)
    assert code == 2
    _one_error(err, part)


# -- the first compile is announced --------------------------------------------------------
def test_compile_notice_once_and_only_when_numba_compiles(capsys, monkeypatch):
    import numba

    cli.main(["locate", AIR, *LOC])  # every kernel locate needs is compiled (or loaded) now
    capsys.readouterr()
    monkeypatch.setattr(cli._CompileNotice, "said", False)
    code, _, err = _run(capsys, "locate", AIR, *LOC)
    assert code == 0 and "compiling" not in err, err  # nothing compiled: nothing said
    numba.njit(lambda v: v + 1)(1)  # a real compile: numba's compile event fires
    err = capsys.readouterr().err
    assert err.startswith("tetraloc: compiling kernels, once"), err
    numba.njit(lambda v: v + 2)(1)  # said once per process
    assert "compiling" not in capsys.readouterr().err


