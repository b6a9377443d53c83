"""Run every benchmark and write latest.json, report.md and the plots.

    python -m benchmarks [--quick] [--out benchmarks/results] [--core 1] [--parts 1,2,3,4,5,6,7]

Everything runs on one core (``--core``, default 1; every subprocess inherits
the affinity) with BLAS / OpenMP / numba threads = 1. ``--quick`` uses fewer
trials, a coarser grid for the grid-search peers and shorter captures, and
finishes in a few minutes. ``--update --parts 3`` measures part 3 only and puts it
into the latest.json already in ``--out`` (the other parts' figures kept; the
report's header says which parts were re-measured, when, at which commit).
"""

from __future__ import annotations

import os
import sys


def _pin(core: int) -> None:
    try:
        os.sched_setaffinity(0, {core})
    except (AttributeError, OSError):  # not Linux
        pass
    for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[k] = "1"


def _core_arg(argv) -> int:
    for i, a in enumerate(argv):
        if a == "--core" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--core="):
            return int(a.split("=", 1)[1])
    return 1


# pin before numpy / numba load (their thread pools read the environment at import)
_pin(_core_arg(sys.argv[1:]))

import argparse  # noqa: E402
import contextlib  # noqa: E402
import datetime  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


#: The latest.json keys each part writes (``--update`` replaces these).
PART_KEYS = {1: ("crlb",), 2: ("pipeline",), 3: ("peers",), 4: ("speed", "sonar"), 5: ("sphere",),
             6: ("radio",), 7: ("batch",)}


def machine(core: int) -> dict:
    import numba
    import numpy as np
    import scipy

    from benchmarks.pipeline_rtf import cpu_name

    cpu = cpu_name()
    try:
        import pyroomacoustics as pra
        pra_v = pra.__version__
    except ImportError:  # pragma: no cover
        pra_v = None
    try:
        commit = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip() or None
    except OSError:
        commit = None
    return {"cpu": cpu, "cores": os.cpu_count(), "measured_on_core": core, "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__,
            "pyroomacoustics": pra_v, "platform": platform.platform(), "commit": commit,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}


# -- part 4: speed ------------------------------------------------------------------------
def _num(s: str) -> float:
    return float(s.replace(",", ""))


def solver_speed(quick: bool) -> dict:
    from benchmarks import solver_throughput as st

    rows = "400000" if quick else "4000000"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        st.main(["--rows", rows, "--repeat", "2" if quick else "3", "--lstsq-rows", "5000" if quick else "20000"])
    text = buf.getvalue()
    rates = {}
    for line in text.splitlines():
        m = re.match(r"^(.+?)\s+([\d,]+)\s+([\d.]+)\s+([\d.]+)\s*$", line)
        if m and not line.startswith("case"):
            rates[m.group(1).strip()] = {"solutions_per_s": _num(m.group(2)), "x_numpy_ls": float(m.group(3)),
                                         "x_memory_copy": float(m.group(4))}
    best = {}
    for line in text.splitlines():
        m = re.match(r"^(\w+)\s+best\s+([\d.]+)x numpy vectorised LS,\s+([\d,]+)x per-row lstsq, "
                     r"([\d.]+) of a memory copy", line)
        if m:
            best[m.group(1)] = {"x_numpy_ls": float(m.group(2)), "x_lstsq_per_row": _num(m.group(3)),
                                "of_memory_copy": float(m.group(4))}
    return {"rows": int(rows), "rates": rates, "best": best, "text": text}


def rtf_speed(quick: bool, core: int) -> dict:
    """Marginal real-time factor of locate_file (benchmarks/pipeline_rtf.py's cases and worker).

    The worker runs in this process (its affinity set to ``core``): the captures are
    simulated with ``tetraloc synth`` (not timed); marginal RTF = (long - short audio
    s) / (long - short wall s), so imports and caches cancel.
    """
    from benchmarks import pipeline_rtf as pr

    pr.CORE = core
    short_s, long_s = (2.0, 20.0) if quick else (2.0, 60.0)
    formats = ("wav",) if quick else ("wav", "flac")
    repeat = 2 if quick else 3
    folder = tempfile.mkdtemp(prefix="tetraloc_bench_rtf_")
    out = {"short_s": short_s, "long_s": long_s, "floor_rtf": pr.FLOOR_RTF, "repeat": repeat, "cases": {}}
    try:
        import soundfile as sf

        for base in pr.CASES:
            for d in (short_s, long_s):
                path = os.path.join(folder, f"{base}_{d:g}s.flac")
                subprocess.run([*pr._tetraloc(), "synth", path, *pr.CASES[base]["synth"], "--duration-s", f"{d:g}"],
                               check=True, capture_output=True, env=pr._child_env())
                x, fs = sf.read(path)
                sf.write(path[:-5] + ".wav", x, fs, subtype="PCM_24")
            for fmt in formats:
                case = f"{base}/{fmt}"
                ext = ".wav" if fmt == "wav" else ".flac"
                f_short = os.path.join(folder, f"{base}_{short_s:g}s{ext}")
                f_long = os.path.join(folder, f"{base}_{long_s:g}s{ext}")
                res = {}
                for kind in ("read", "api"):
                    walls = {}
                    for d, f in ((short_s, f_short), (long_s, f_long)):
                        best = math.inf
                        for _ in range(repeat):
                            buf = io.StringIO()
                            with contextlib.redirect_stdout(buf):
                                pr.worker(kind, case, f, f_short)
                            r = json.loads(buf.getvalue().strip().splitlines()[-1])
                            best = min(best, r["wall_s"])
                            if kind == "api":
                                res["located"] = f"{r['ok']} of {r['estimates']}"
                        walls[d] = best
                    dt = walls[long_s] - walls[short_s]
                    res[kind] = {"wall_short_s": walls[short_s], "wall_long_s": walls[long_s],
                                 "rtf_long": long_s / walls[long_s],
                                 "marginal_rtf": (long_s - short_s) / dt if dt > 0 else math.inf}
                res["x_floor"] = res["api"]["marginal_rtf"] / pr.FLOOR_RTF
                res["decoding_share"] = ((res["read"]["wall_long_s"] - res["read"]["wall_short_s"])
                                         / (res["api"]["wall_long_s"] - res["api"]["wall_short_s"]))
                out["cases"][case] = res
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return out


def sonar_speed(quick: bool, core: int) -> dict:
    from benchmarks import sonar_speed as ss

    real = os.sched_setaffinity
    argv = sys.argv
    buf = io.StringIO()
    try:
        os.sched_setaffinity = lambda pid, cpus: real(pid, {core})  # the script pins to core 0
        sys.argv = ["sonar_speed.py", "--pings", "50" if quick else "400", "--repeat", "1" if quick else "3",
                    "--rooms", "0"]
        with contextlib.redirect_stdout(buf):
            ss.main()
    finally:
        os.sched_setaffinity = real
        sys.argv = argv
    text = buf.getvalue()
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^(.+?)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s*$", line)
        if m:
            rows[m.group(1).strip()] = {"pings": int(m.group(2)), "wall_s": float(m.group(3)),
                                        "pings_per_s": float(m.group(4)), "x_real_time": float(m.group(5))}
    # rooms (issue 13): random shoeboxes, one ping each: 40 in a quick run, 200 in a full one (the
    # fraction over 40 rooms, 240 walls, is uncertain by about 1.5 %)
    old = os.sched_getaffinity(0)
    try:
        real(0, {core})
        rooms = ss.rooms(40 if quick else 200)
    finally:
        real(0, old)
    return {"rows": rows, "text": text, "rooms": rooms}


def sonar_summary(so: dict) -> dict:
    """The ``sonar`` entry of latest.json: surfaces found over the random rooms, pings/s and points/s there."""
    r = so.get("rooms", {})
    return {"surfaces_found_fraction": r.get("surfaces_found_fraction"), "rooms": r.get("rooms"),
            "walls": r.get("walls"), "walls_found": r.get("walls_found"), "rooms_all_six": r.get("rooms_all_six"),
            "pings_per_s": r.get("pings_per_s"), "points_per_s": r.get("points_per_s"),
            "points_per_ping": r.get("points_per_ping"),
            "water_pings_per_s": so.get("rows", {}).get("memory (sonar_capture)", {}).get("pings_per_s")}


def speed(quick: bool, core: int, log) -> dict:
    out = {}
    for name, fn in (("solver", lambda: solver_speed(quick)), ("pipeline_rtf", lambda: rtf_speed(quick, core)),
                     ("sonar", lambda: sonar_speed(quick, core))):
        t = time.perf_counter()
        try:
            out[name] = fn()
        except Exception as exc:  # keep the other parts
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
        log(f"  speed/{name}: {time.perf_counter() - t:.1f} s")
    return out


# -- report --------------------------------------------------------------------------------
def _f(x, fmt="{:.3g}") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "inf"
    return fmt.format(x)


def tables(res: dict) -> dict[str, str]:
    import numpy as np

    t = {}
    c = res.get("crlb")
    if c:
        lines = ["| method | far field: max | far field: mean | 5 m: max | 5 m: median | 1.5 m: max | 1.5 m: median "
                 "| 1.5 m: max vs the far-field bound |",
                 "|---|---|---|---|---|---|---|---|"]
        for m in ("farfield", "simplex", "exact"):
            r5, r15 = _nf_ratios(c, m, "5m"), _nf_ratios(c, m, "1.5m")
            lines.append(f"| {m} | {_f(c[m]['max_ratio'])} | {_f(c[m]['mean_ratio'])} | "
                         f"{_f(float(np.max(r5)))} | {_f(float(np.median(r5)))} | {_f(float(np.max(r15)))} | "
                         f"{_f(float(np.median(r15)))} | {_f(c[m]['by_range']['1.5m']['max_ratio'])} |")
        t["crlb"] = "\n".join(lines)
    p = res.get("pipeline")
    if p:
        lines = ["| signal | threshold SNR (dB) | max ratio above threshold | lowest SNR within 1.5x (dB) | "
                 "max ratio above it | SNRs above it over 1.5x | RMS at 30 dB (deg) | bound at 30 dB (deg) |",
                 "|---|---|---|---|---|---|---|---|"]
        for k in _pipeline_cases(p):
            r30 = p[k]["rows"][-1]
            over = ", ".join(f"{s:g}" for s in p[k]["snr_db_over_floor"]) or "none"
            lines.append(f"| {k} | {_f(p[k]['threshold_snr_db'], '{:g}')} | {_f(p[k]['ratio_above_threshold'])} | "
                         f"{_f(p[k]['low_snr_threshold_db'], '{:g}')} | {_f(p[k]['max_ratio_above_low_threshold'])} | "
                         f"{over} | {_f(r30['rms_deg'])} | {_f(r30['bound_deg'])} |")
        t["pipeline"] = "\n".join(lines)
    q = res.get("peers")
    if q:
        from benchmarks.peers import burst_figures

        lines = ["| method | estimates | median (deg) | p95 (deg) | max (deg) | s per audio s | "
                 + " | ".join(f"median RT60 {rt:g} s" for rt in q["rt60_s"]) + " |",
                 "|---|---|---|---|---|---|" + "---|" * len(q["rt60_s"])]
        for k in ("tetraloc", "tetraloc_continuous", "SRP", "MUSIC", "NormMUSIC", "TOPS"):
            r = burst_figures(q, k)
            lines.append(f"| {k} | {r['n']} | {_f(r['median_deg'])} | {_f(r['p95_deg'])} | {_f(r['max_deg'])} | "
                         f"{_f(r['seconds_per_audio_second'])} | "
                         + " | ".join(_f(r["by_rt60"].get(f"{rt:g}", {}).get("median_deg")) for rt in q["rt60_s"])
                         + " |")
        t["peers"] = "\n".join(lines)
        if "continuous" in q:
            t["peers_continuous"] = _continuous_table(q)
    s = res.get("speed")
    if s:
        lines = []
        sv = s.get("solver", {})
        if "best" in sv:
            lines += [f"Solver throughput ({sv['rows']:,} rows, one core):", "",
                      "| method | x numpy vectorised LS | x per-row lstsq | of a memory copy |", "|---|---|---|---|"]
            for m, b in sv["best"].items():
                lines.append(f"| {m} | {b['x_numpy_ls']:.2f} | {b['x_lstsq_per_row']:,.0f} | "
                             f"{b['of_memory_copy']:.3f} |")
            lines.append("")
        rt = s.get("pipeline_rtf", {})
        if "cases" in rt:
            lines += [f"File pipeline (`locate_file`, {rt['short_s']:g} s and {rt['long_s']:g} s captures):", "",
                      "| case | marginal RTF | x the 100x floor | decoder-only marginal RTF | decoding share |",
                      "|---|---|---|---|---|"]
            for k, r in rt["cases"].items():
                lines.append(f"| {k} | {r['api']['marginal_rtf']:.0f} | {r['x_floor']:.2f} | "
                             f"{r['read']['marginal_rtf']:.0f} | {r['decoding_share']:.0%} |")
            lines.append("")
        so = s.get("sonar", {})
        if "rows" in so:
            lines += ["Sonar (4 ch x 192 kHz, 50 ms windows):", "", "| case | pings/s | x real time |", "|---|---|---|"]
            for k, r in so["rows"].items():
                lines.append(f"| {k} | {r['pings_per_s']:.1f} | {r['x_real_time']:.2f} |")
        ro = so.get("rooms")
        if ro:
            lines += ["", f"Sonar in {ro['rooms']} random pyroomacoustics rooms (order 2, one ping each, "
                      f"4 ch x 48 kHz): {ro['walls_found']} of {ro['walls']} first-order walls found "
                      f"({ro['surfaces_found_fraction']:.1%}; all six in {ro['rooms_all_six']} rooms), "
                      f"{ro['pings_per_s']:.1f} pings/s, {ro['points_per_s']:.0f} points/s."]
        for k in ("solver", "pipeline_rtf", "sonar"):
            if "error" in s.get(k, {}):
                lines.append(f"\n{k}: failed ({s[k]['error']})")
        t["speed"] = "\n".join(lines)
    return t


def _continuous_table(q: dict) -> str:
    """The peers part's continuous-source table (benchmarks/peers.py's ``run_continuous``)."""
    from benchmarks.peers import CONT_PEERS

    rts = q["continuous"]["rt60_s"]
    lines = ["| method | located fraction | median (deg) | p95 (deg) | s per audio s | "
             + " | ".join(f"median RT60 {rt:g} s" for rt in rts) + " | "
             + " | ".join(f"wins vs {p}" for p in CONT_PEERS) + " |",
             "|---|---|---|---|---|" + "---|" * (len(rts) + len(CONT_PEERS))]
    rows = [("tetraloc (auto)", q["tetraloc"]["continuous"]), ("tetraloc_continuous", q["tetraloc_continuous"]),
            *((("tetraloc_exact (speed known, --method exact --min-range-m 0.5 --max-range-m 15)",
                q["tetraloc_exact"]),) if "tetraloc_exact" in q else ()),
            *((p, q[p]["continuous"]) for p in CONT_PEERS)]
    for name, r in rows:
        wins = [f"{r['wins'][p]:.0%} ({r['wins_median'][p]:.0%})" if "wins" in r else "-" for p in CONT_PEERS]
        lines.append(f"| {name} | {_f(r['located_fraction'])} | {_f(r['median_deg'])} | {_f(r['p95_deg'])} | "
                     f"{_f(r['seconds_per_audio_second'])} | "
                     + " | ".join(_f(r["by_rt60"].get(f"{rt:g}", {}).get("median_deg")) for rt in rts) + " | "
                     + " | ".join(wins) + " |")
    return "\n".join(lines)


def write_report(res: dict, out: str) -> None:
    t = tables(res)
    mc = res["machine"]
    head = (f"Measured {mc['date']} on {mc['cpu']} ({mc['cores']} cores; every figure on core "
            f"{mc['measured_on_core']} only), Python {mc['python']}, numpy {mc['numpy']}, numba {mc['numba']}, "
            f"pyroomacoustics {mc['pyroomacoustics']}, commit {mc['commit']}; "
            f"`python -m benchmarks{' --quick' if res['quick'] else ''}` took {res['runtime_s']:.0f} s."
            + (f" Text and tables rendered from that run's latest.json by commit {res['rendered_by']} "
               "(`--render`)." if res.get("rendered_by") else "")
            + "".join(f" Part{'s' if len(u['parts']) > 1 else ''} {', '.join(map(str, u['parts']))} re-measured "
                      f"{u['date']} at commit {u['commit']} (`--update --parts {','.join(map(str, u['parts']))}`, "
                      f"{u['runtime_s']:.0f} s); the other parts' figures are the first run's."
                      for u in res.get("updates", ())))
    md = ["# tetraloc benchmarks", "", head, ""]
    if "crlb" in t:
        c = res["crlb"]
        md += ["## 1. Solvers against the Cramer-Rao bound", "",
               f"0.5 m tetrahedron, exact range differences plus Gaussian noise sigma_r = {c['sigma_r_m'] * 1e3:g} mm "
               f"per sensor, {c['trials']} trials per direction; RMS angular error divided by the far-field bound "
               f"sqrt(3/2) sigma_r / R = {c['bound_deg']:.4f} deg (docs/method.md section 3). Sweeps: elevation at "
               "bearing 30 deg and bearing at elevation 20 deg; plane wave and sources 5 m and 1.5 m away. The 5 m and "
               "1.5 m columns divide by the near-field CRLB instead (azimuth, elevation, range and the common offset "
               "unknown; max and median over the sweep points), the last by the far-field bound (what a plane-wave "
               "model's curvature bias costs).", "",
               t["crlb"], "", "![solvers vs CRLB](crlb.png)", ""]
    if "pipeline" in t:
        md += ["## 2. Whole pipeline against the bound", "",
               "Simulated captures through `BlockCore` (the file pipeline's core). Bound: the delay CRLB for the "
               "signal and SNR (Gaussian broadband signal in white noise, M = 4 channels, "
               "sigma_tau^2 = 1 / (M 8 pi^2 T int f^2 s^2/(1 + M s) df), the M-channel form of Carter 1987; "
               "pinger: sigma_tau^2 = 1 / ((2 pi f0)^2 2E/N0)) propagated through `solver.angular_rms_bound` "
               "with sigma_r = c sigma_tau. Threshold: the lowest SNR from which on RMS / bound <= 1.5 at every "
               "higher SNR (points with fewer than half the estimates located count as off the bound). "
               "Cases: `broadband` (band given, the default SCOT weighting), `broadband_auto` (no band: the "
               "pipeline's band finder, as `tetraloc locate` does by default), `broadband_phat` (band given, "
               "GCC-PHAT), `pinger` (ping mode, carrier phase).", "",
               t["pipeline"], "", "![pipeline vs CRLB](pipeline.png)", ""]
        for k in _pipeline_cases(res["pipeline"]):
            md += [f"{k}:", "", "| SNR dB | located | RMS deg | median deg | bound deg | ratio |",
                   "|---|---|---|---|---|---|"]
            for r in res["pipeline"][k]["rows"]:
                md.append(f"| {r['snr_db']} | {r['located']}/{r['expected']} | {_f(r['rms_deg'])} | "
                          f"{_f(r['median_deg'])} | {_f(r['bound_deg'])} | {_f(r['ratio'])} |")
            md.append("")
    if "peers" in t:
        md += ["## 3. Against pyroomacoustics' DOA algorithms", "", res["peers"]["note"] + ".", "",
               t["peers"], "", "![peers](peers.png)", ""]
        if "peers_continuous" in t:
            md += ["Continuous sources: " + res["peers"]["continuous"]["note"] + ".", "", t["peers_continuous"], ""]
    if "speed" in t:
        md += ["## 4. Speed", "", t["speed"], ""]
    if res.get("findings"):
        md += ["## Findings", ""] + [f"- {x}" for x in res["findings"]] + [""]
    with open(os.path.join(out, "report.md"), "w") as fh:
        fh.write("\n".join(md))
    perf = ["<!-- generated by python -m benchmarks; paste into README.md's Performance section -->", "",
            head, "Full report: [benchmarks/results/report.md](benchmarks/results/report.md).", ""]
    for key, title in (("crlb", "Solvers: RMS error / Cramer-Rao bound (0.5 m tetrahedron)"),
                       ("pipeline", "Whole pipeline against the bound"),
                       ("peers", "Reverberant rooms: tetraloc vs pyroomacoustics DOA"),
                       ("peers_continuous", "Reverberant rooms, continuous sources (0.1 s blocks)"),
                       ("speed", "Speed")):
        if key in t:
            perf += [f"**{title}**", "", t[key], ""]
    perf += ["![pipeline vs CRLB](benchmarks/results/pipeline.png)", "",
             "![peers](benchmarks/results/peers.png)", ""]
    with open(os.path.join(out, "README_performance.md"), "w") as fh:
        fh.write("\n".join(perf))


def _nf_ratios(c: dict, method: str, key: str, median: bool = False):
    """RMS (or median-based) error of ``method`` over the near-field CRLB at every sweep point of range ``key``."""
    import numpy as np

    sw = c["sweeps"][key]
    name = method + ("_median" if median else "")
    v = np.array(sw["vs_elevation"][name] + sw["vs_bearing"][name], dtype=float)
    nf = np.array(sw["vs_elevation"]["nf_bound_over_ff"] + sw["vs_bearing"]["nf_bound_over_ff"], dtype=float)
    return v / nf


def _pipeline_cases(p: dict) -> list[str]:
    from benchmarks.pipeline_bound import CASES

    return [k for k in CASES if k in p]


def findings(res: dict) -> list[str]:
    import numpy as np

    f = []
    c = res.get("crlb")
    if c:
        ff, sx, ex = c["farfield"], c["simplex"], c["exact"]
        f.append(f"Far field: farfield is at the bound (RMS / bound max {ff['max_ratio']:.2f}, mean "
                 f"{ff['mean_ratio']:.2f}); exact the same (max {ex['max_ratio']:.2f}, mean {ex['mean_ratio']:.2f}: "
                 f"it keeps the far-field fit unless a finite range is clearly better); simplex (the paper's direct "
                 f"method) up to {100 * (sx['max_ratio'] / ff['max_ratio'] - 1):.0f}% above "
                 f"farfield (max {sx['max_ratio']:.2f}, mean {sx['mean_ratio']:.2f}).")
        for key, label in (("5m", "5 m"), ("1.5m", "1.5 m")):
            rf, rs, re_ = (_nf_ratios(c, m, key) for m in ("farfield", "simplex", "exact"))
            better = int(np.sum(re_ < rf))
            gain = np.median(rf / re_)
            med = _nf_ratios(c, "exact", key, median=True)
            f.append(f"Source {label} away (near-field CRLB: azimuth, elevation, range and the offset unknown): "
                     f"farfield and simplex carry the plane wave's curvature bias, RMS up to {np.max(rf):.1f}x and "
                     f"{np.max(rs):.1f}x the near-field CRLB; exact has a median of {np.median(re_):.2f}x over the "
                     f"sweep points and a worst of {np.max(re_):.2f}x, better than farfield at {better} of "
                     f"{re_.size} points (median factor {gain:.1f}). "
                     + (f"Its worst point is a few gross errors, not a wide core (median error there "
                        f"{med[int(np.argmax(re_))]:.2f}x what the bound implies): a direction where noise lets a "
                        "far source fit as well as the near one, which no threshold separates without giving up "
                        "far-field accuracy." if med[int(np.argmax(re_))] < 2.0 else
                        f"At its worst point the error is a bias, not noise (median error "
                        f"{med[int(np.argmax(re_))]:.2f}x what the bound implies): there the near solution fits "
                        "the range differences better than a plane wave only by about what noise gives a far "
                        "source, so the solver keeps the far-field fit and its curvature bias (with noise-free "
                        "delays too); the CRLB is that of an estimator told that the source is near, which "
                        "solver.solve's max_range_m (tetraloc locate --max-range-m) does."))
    p = res.get("pipeline")
    if p:
        for k in _pipeline_cases(p):
            if p[k]["threshold_snr_db"] is not None:
                f.append(f"Pipeline, {k}: threshold SNR {p[k]['threshold_snr_db']:g} dB; above it RMS / bound "
                         f"<= {_f(p[k]['ratio_above_threshold'])} (floor 1.5).")
            else:
                f.append(f"Pipeline, {k}: no threshold in the issue's sense: the ratio first reaches 1.5 at "
                         f"{_f(p[k]['low_snr_threshold_db'], '{:g}')} dB but exceeds it again at "
                         f"{', '.join(f'{s:g}' for s in p[k]['snr_db_over_floor'])} dB (max "
                         f"{_f(p[k]['max_ratio_above_low_threshold'])}): an error floor above the bound at high SNR.")
        bc = p.get("bound_check", {})
        if bc:
            f.append("Delay bounds checked by Monte Carlo of ideal estimators (std / bound): " + "; ".join(
                f"{k}: " + ", ".join(f"{a} {v:.2f}" for a, v in d.items() if a not in ("snr_db", "trials"))
                for k, d in bc.items()) + ".")
    q = res.get("peers")
    if q:
        t = q["tetraloc"]
        best = min(("SRP", "MUSIC", "NormMUSIC", "TOPS"), key=lambda k: q[k]["median_deg"])
        f.append(f"Rooms: tetraloc median {t['median_deg']:.3f} deg, p95 {t['p95_deg']:.3f} deg at "
                 f"{t['seconds_per_audio_second']:.3f} s per audio s; best peer {best} median "
                 f"{q[best]['median_deg']:.3f} deg, p95 {q[best]['p95_deg']:.3f} deg at "
                 f"{q[best]['seconds_per_audio_second']:.3f} s per audio s ({q['grid_deg']:g} deg grid). "
                 f"tetraloc missed {t['missed_bursts']} of {3 * t['scenes']} bursts; the peers always return a "
                 "direction. The peers' steering model is a plane wave: at the scenes' 2 m range on a 0.2 m "
                 "array that alone biases a far-field direction by up to ~0.7 deg (tests/test_locate_room.py), "
                 "which tetraloc's exact solver removes.")
        wins = []
        for sc in q["scenes"]:
            tm = float(np.median(sc["tetraloc"])) if sc["tetraloc"] else math.inf
            for k in ("SRP", "MUSIC", "NormMUSIC", "TOPS"):
                if k in sc and sc[k] < tm:
                    wins.append(f"{k} in scene {sc['seed']} ({sc[k]:.2f} vs {tm:.2f} deg)")
        f.append("A peer beat tetraloc's per-scene median error in " + (
            f"{len(wins)} case(s): " + "; ".join(wins) if wins else "no scene") + ".")
        from benchmarks.peers import burst_figures

        tc = burst_figures(q, "tetraloc_continuous")
        if tc:
            # (a capture's last, partial block may answer too: never fewer blocks than estimates)
            n_blocks = max(tc["n"], tc["n"] + tc["blocks_without_estimate"])
            f.append(f"Without the ping gate (continuous mode, 0.1 s blocks, the same burst captures) tetraloc "
                     f"located {tc['n']} blocks of {n_blocks} (about {3 * tc['scenes']} of them hold a burst's "
                     f"direct sound), median {_f(tc['median_deg'])} deg, p95 {_f(tc['p95_deg'])} deg; by RT60: "
                     + ", ".join(f"{k} s {_f(v['median_deg'])}" for k, v in tc["by_rt60"].items())
                     + (". Between the bursts it answers from the reverberant tail and from the last 0.4 s "
                        "(the fallback window), hence the p95" if tc["p95_deg"] > 10.0 else
                        ". Between the bursts the blocks of a burst's reverberant tail answer no source (the tail "
                        "test, docs/method.md section 8.14), the others from the last 0.4 s (the fallback window)")
                     + "; auto mode takes ping mode for such captures, and "
                     "SRP on the whole capture gives a median of " + _f(q["SRP"]["median_deg"]) + " deg.")
        qc = q.get("continuous")
        if qc:
            from benchmarks.peers import CONT_PEERS

            a, c = q["tetraloc"]["continuous"], q["tetraloc_continuous"]
            best = min(CONT_PEERS, key=lambda k: q[k]["continuous"]["median_deg"] or math.inf)
            b = q[best]["continuous"]
            f.append(f"Continuous sources ({qc['n_scenes']} scenes, white/pink noise and speech-like, RT60 "
                     f"{', '.join(f'{v:g}' for v in qc['rt60_s'])} s): tetraloc (default options; auto mode picked "
                     + ", ".join(f"{m} in {n}" for m, n in a["resolved"].items())
                     + f") located {_f(a['located_fraction'], '{:.0%}')} of the evaluated blocks, median "
                     f"{_f(a['median_deg'])} deg, p95 {_f(a['p95_deg'])} deg; continuous mode located "
                     f"{_f(c['located_fraction'], '{:.0%}')}, median {_f(c['median_deg'])}, p95 {_f(c['p95_deg'])}; "
                     f"best peer "
                     f"{best} median {_f(b['median_deg'])} deg, p95 {_f(b['p95_deg'])} deg at "
                     f"{_f(b['seconds_per_audio_second'])} s per audio s against tetraloc's "
                     f"{_f(a['seconds_per_audio_second'])}. On a peer's blocks that it located, tetraloc's median "
                     "error is below the peer's in "
                     + ", ".join(f"{a['wins_median'][p]:.0%} of the scenes against {p}" for p in CONT_PEERS)
                     + "; with its located fraction on target too in "
                     + ", ".join(f"{a['wins'][p]:.0%}" for p in CONT_PEERS) + ".")
    return f


def _clean(x):
    """JSON-ready: numpy scalars to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="tetraloc benchmarks: CRLB, pipeline, peers, speed")
    ap.add_argument("--quick", action="store_true", help="fewer trials; finishes in a few minutes")
    ap.add_argument("--out", default=os.path.join(HERE, "results"), help="output folder")
    ap.add_argument("--core", type=int, default=1, help="the one CPU core everything runs on (default 1)")
    ap.add_argument("--parts", default="1,2,3,4,5,6,7",
                    help="comma-separated subset of 1,2,3,4,5,6,7 (5: rigid sphere, 6: radio carrier phase, 7: batch "
                         "on 1 and 2 Dask workers, which use every core)")
    ap.add_argument("--update", action="store_true",
                    help="measure only --parts and put them into the latest.json already in --out, keeping the "
                         "other parts' figures; the report says which parts were re-measured, at which commit")
    ap.add_argument("--render", action="store_true",
                    help="measure nothing: rewrite the findings, report.md and README_performance.md from the "
                         "latest.json in --out (after a change to the report's text)")
    args = ap.parse_args(argv)
    if args.render:
        path = os.path.join(args.out, "latest.json")
        with open(path) as fh:
            res = json.load(fh)
        res["rendered_by"] = machine(args.core)["commit"]
        res["findings"] = findings(res)
        with open(path, "w") as fh:
            json.dump(_clean(res), fh, indent=1, allow_nan=False)
        write_report(res, args.out)
        print(f"rendered {args.out}/report.md and README_performance.md from {path}")
        return 0
    parts = {int(x) for x in args.parts.split(",") if x.strip()}
    if not parts <= set(PART_KEYS):
        ap.error(f"--parts takes numbers among {sorted(PART_KEYS)}; got {args.parts!r}")
    previous = None
    if args.update:
        path = os.path.join(args.out, "latest.json")
        try:
            with open(path) as fh:
                previous = json.load(fh)
        except (OSError, ValueError) as exc:
            ap.error(f"--update needs the latest.json of an earlier run in --out ({path}): {exc}")
        if bool(previous.get("quick")) != args.quick:
            ap.error(f"{path} is from a {'--quick' if previous.get('quick') else 'full'} run: update it with "
                     f"{'--quick' if previous.get('quick') else 'no --quick'}, or run every part")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    res = {"quick": args.quick, "machine": machine(args.core), "timings_s": {}}
    log(f"machine: {res['machine']['cpu']}, core {args.core}")
    from benchmarks import crlb, peers, pipeline_bound

    accuracy = ((1, "crlb", crlb, "solvers vs CRLB", lambda: crlb.run(quick=args.quick)),
                (2, "pipeline", pipeline_bound, "pipeline vs CRLB", lambda: pipeline_bound.run(quick=args.quick)),
                (3, "peers", peers, "pyroomacoustics peers", lambda: peers.run(quick=args.quick, log=log)))
    for part, key, module, title, run in accuracy:
        if part not in parts:
            continue
        t = time.perf_counter()
        res[key] = run()
        module.plot(res[key], os.path.join(args.out, f"{key}.png"))
        res["timings_s"][key] = time.perf_counter() - t
        log(f"part {part} ({title}) done")
    if 4 in parts:
        t = time.perf_counter()
        res["speed"] = speed(args.quick, args.core, log)
        res["timings_s"]["speed"] = time.perf_counter() - t
        if "rooms" in res["speed"].get("sonar", {}):
            res["sonar"] = sonar_summary(res["speed"]["sonar"])
        log("part 4 (speed) done")
    if 5 in parts:  # rigid-sphere arrays (issue 12): the sphere fit against its bound, the free-field bias
        from benchmarks import sphere

        t = time.perf_counter()
        res["sphere"] = sphere.run(quick=args.quick)
        res["timings_s"]["sphere"] = time.perf_counter() - t
        print(sphere.table(res["sphere"]), flush=True)
        log("part 5 (rigid sphere) done")
    if 6 in parts:  # radio carrier phase (issue 15): whole cycles and the Cramer-Rao bound
        from benchmarks import radio

        t = time.perf_counter()
        res["radio"] = radio.run(quick=args.quick)
        res["timings_s"]["radio"] = time.perf_counter() - t
        print(radio.table(res["radio"]), flush=True)
        log("part 6 (radio carrier phase) done")
    if 7 in parts:  # batch throughput on a Dask LocalCluster (issue 14); skipped without dask[distributed]
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            log("part 7 (batch) skipped: pip install 'tetraloc[batch]'")
        else:
            from benchmarks import batch as batch_bench

            t = time.perf_counter()
            res["batch"] = batch_bench.run(quick=args.quick)
            res["timings_s"]["batch"] = time.perf_counter() - t
            print(batch_bench.table(res["batch"]), flush=True)
            log("part 7 (batch) done")
    res["runtime_s"] = time.perf_counter() - t0
    if previous is not None:  # the other parts' figures stay as measured; say what was measured when
        m = res["machine"]
        upd = {"parts": sorted(parts), "commit": m["commit"], "date": m["date"], "runtime_s": res["runtime_s"]}
        for part in parts:
            for key in PART_KEYS[part]:
                if key in res:
                    previous[key] = res[key]
                else:
                    previous.pop(key, None)
                if key in res["timings_s"]:
                    previous.setdefault("timings_s", {})[key] = res["timings_s"][key]
        previous["updates"] = [*previous.get("updates", []), upd]
        previous.pop("rendered_by", None)
        res = previous
    res["findings"] = findings(res)
    with open(os.path.join(args.out, "latest.json"), "w") as fh:
        json.dump(_clean(res), fh, indent=1, allow_nan=False)
    write_report(res, args.out)
    for line in res["findings"]:
        print("-", line)
    log(f"wrote {args.out}/latest.json, report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
