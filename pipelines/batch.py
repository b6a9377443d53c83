"""Archives of captures on a Dask cluster: ``tetraloc batch`` and :func:`batch`.

Work units are files (or, with ``span_s``, spans of long files). They run on
``dask.distributed``: a :class:`~distributed.LocalCluster` of ``workers``
processes (one thread each, ``NUMBA_NUM_THREADS=1``) by default, or an existing
cluster by its scheduler's address. There is no scheduler, queue or retry loop
of our own: the units are Dask futures, a unit whose worker dies is run again
by Dask's scheduler (``distributed.scheduler.allowed-failures`` times, default
3), and the driver only writes down what comes back.

Output in ``out_dir`` (docs/batch.md):

- one results file per capture (JSON lines or Parquet), the fields of
  ``tetraloc locate --json`` plus ``capture`` (the capture's absolute path);
- ``combined.jsonl`` / ``combined.parquet``: every capture's rows, in capture order;
- ``manifest.json``: each unit ``done``, ``failed`` (with its one-line reason) or
  ``pending``, and a hash of the options. Resuming with the same options skips
  what is done; other options are refused, naming the options that differ.

Every file is written whole: a temporary name in the same folder, then
:func:`os.replace`. An existing cluster must share the file system with the
driver (the workers write the results files).
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import math
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Literal

import numpy as np

from tetraloc.errors import InputError

from ._json import json_safe
from .files import locate_file, open_capture
from .locate import AUTO_DECIDE_S, BlockCore, CoreStarter, LocateError, LocateOptions, decide_mode
from .radio import is_sigmf_path

__all__ = ["batch", "local_cluster", "expand_captures", "print_progress", "BatchError", "MANIFEST_NAME",
           "SPAN_LEAD_S", "SQUELCH_LEAD_S", "Format"]

Format = Literal["jsonl", "parquet"]

#: The manifest's file name in the output folder.
MANIFEST_NAME = "manifest.json"
#: Seconds of input read before a span (from the previous span) to bring the core's state
#: (detector floors, onset tracking, whole-cycle tracks, learnt priors) to where one pass has it.
SPAN_LEAD_S = 5.0
#: The lead-in with ``squelch_db``: the squelch's noise floor is the quietest block of the last 30 s.
SQUELCH_LEAD_S = 31.0
_MANIFEST_VERSION = 1


#: glibc's trim threshold in the local cluster's workers, bytes (Dask's default, 64 KiB, slows the core).
WORKER_MALLOC_TRIM = 1 << 28
#: glibc's mmap threshold in the local cluster's workers, bytes: the largest that glibc's own dynamic
#: threshold reaches on 64-bit (32 MiB). Setting any ``MALLOC_*_`` threshold, as the trim above does,
#: switches the dynamic threshold off and leaves it at 128 KiB, so that every block's larger arrays
#: were mapped and page-faulted afresh (64,000 faults and 40 % more time per 30 s capture).
WORKER_MALLOC_MMAP = 1 << 25


class BatchError(InputError):
    """A batch that cannot start or go on: no captures, other options than the manifest's, no Dask."""


# -- captures ---------------------------------------------------------------------------------------
def _sound_extensions() -> set[str]:
    import soundfile as sf

    return {"." + k.lower() for k in sf.available_formats()} | {".sigmf-meta"}


def expand_captures(captures: str | os.PathLike | Iterable[str | os.PathLike]) -> list[str]:
    """The capture files of files, folders (searched recursively) and glob patterns, sorted, absolute.

    A folder gives the files in it whose extension soundfile reads (``.wav``, ``.flac``, ...) and
    SigMF recordings (``.sigmf-meta``); a file named explicitly or matched by a pattern is taken
    whatever its extension (a corrupt or unreadable one fails as its own unit).

    Raises
    ------
    BatchError
        A name that is neither a file, a folder nor a pattern that matches something, or no
        capture at all.
    """
    if isinstance(captures, (str, os.PathLike)):
        captures = [captures]
    exts = _sound_extensions()
    found: set[str] = set()
    for c in captures:
        p = os.fspath(c)
        if os.path.isdir(p):
            for root, dirs, files in os.walk(p):
                dirs.sort()
                found.update(os.path.abspath(os.path.join(root, f)) for f in files
                             if os.path.splitext(f)[1].lower() in exts and not f.startswith("."))
        elif os.path.exists(p):
            found.add(os.path.abspath(p))
        elif glob.has_magic(p):
            hits = glob.glob(p, recursive=True)
            if not hits:
                raise BatchError(f"pattern {p!r} matches no file; check the pattern (quote it so the shell does "
                                 "not expand it)")
            for h in hits:
                if os.path.isdir(h):
                    found.update(expand_captures([h]))
                else:
                    found.add(os.path.abspath(h))
        else:
            raise BatchError(f"capture {p!r} does not exist; give files, folders or glob patterns")
    if not found:
        raise BatchError("no captures to process: the folders hold no sound file (WAV, FLAC, ...) or SigMF "
                         "recording; give files, folders or glob patterns that match some")
    return sorted(found)


# -- options and the manifest -------------------------------------------------------------------------
def _canonical(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _canonical(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    return json_safe(obj)


def _options_record(options: LocateOptions, fmt: str, span_s: float | None, span_lead_s: float) -> dict:
    return {"locate": _canonical(options), "format": fmt, "span_s": span_s,
            "span_lead_s": span_lead_s if span_s else None}


def _hash(record: dict) -> str:
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k} {json.dumps(a)} -> {json.dumps(b)}")
    return out


def _write_whole(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` under a temporary name in the same folder, then rename."""
    tmp = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _results_name(capture: str, fmt: str, span: int | None = None) -> str:
    stem = os.path.splitext(os.path.basename(capture))[0]
    if stem.endswith(".sigmf"):
        stem = stem[:-6]
    tag = hashlib.sha1(capture.encode()).hexdigest()[:8]
    ext = "jsonl" if fmt == "jsonl" else "parquet"
    return (f"{stem}-{tag}.{ext}" if span is None else os.path.join("spans", f"{stem}-{tag}.span{span:05d}.{ext}"))


def _write_rows(path: str, rows: list[dict], fmt: str) -> None:
    if fmt == "jsonl":
        _write_whole(path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows).encode())
        return
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pylist(rows), buf)
    _write_whole(path, buf.getvalue())


def _parse_jsonl(data: bytes) -> list[dict]:
    """The rows of a JSON-lines file's bytes (blank lines skipped), parsed as one JSON array: a third
    faster than one ``json.loads`` per line, the same values."""
    lines = [line for line in data.decode("utf-8").splitlines() if line.strip()]
    return json.loads("[" + ",".join(lines) + "]") if lines else []


def _read_rows(path: str, fmt: str) -> list[dict]:
    if fmt == "jsonl":
        with open(path, "rb") as fh:
            return _parse_jsonl(fh.read())
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def _read_unit(path: str, fmt: str) -> tuple[bytes | None, list[dict]]:
    """A results file as :func:`_combine` takes it: its bytes (JSON lines, ending with a newline; None
    for Parquet) and its rows."""
    if fmt != "jsonl":
        return None, _read_rows(path, fmt)
    with open(path, "rb") as fh:
        data = fh.read()
    if data and not data.endswith(b"\n"):
        data += b"\n"
    return data, _parse_jsonl(data)


def _combine(paths: list[str], cpath: str, fmt: str, loaded: dict | None = None) -> list[dict]:
    """The rows of the results files ``paths`` in order, written whole to ``cpath`` as one table.

    JSON lines are joined as the bytes the workers wrote (each row a line of ``json.dumps``, which
    a parse and dump would give back unchanged): on 20 files of 300 rows this took the batch's
    serial tail from 0.28 to 0.1 s, a twentieth of a two-worker run's wall time. ``loaded``: the
    files already read (:func:`_read_unit`, by path), as the batch reads each unit's results when it
    comes in, while the workers run the others; the rest are read here."""
    loaded = {} if loaded is None else loaded
    rows: list[dict] = []
    chunks = []
    for path in paths:
        data, r = loaded[path] if path in loaded else _read_unit(path, fmt)
        rows += r
        chunks.append(data)
    if fmt == "jsonl":
        _write_whole(cpath, b"".join(chunks))  # type: ignore[arg-type]
    else:
        _write_rows(cpath, rows, fmt)
    return rows


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    msg = text[0] if text else ""
    return msg if isinstance(exc, InputError) else f"{type(exc).__name__}: {msg}".rstrip(": ")


# -- the units (run on the workers) --------------------------------------------------------------------
def _row(e, capture: str, offset_n: int = 0, fs: float = 1.0) -> dict:
    d = json_safe(e.to_dict())
    if offset_n:
        if e.kind == "continuous":  # the core's own formula on absolute indices: bit-identical to one pass
            a, b = e.samples
            d["time_s"] = (a + offset_n + (b - a) / 2) / fs
        else:
            d["time_s"] = (e.time_s * fs + offset_n) / fs
    d["capture"] = capture
    return d


_MALLOC_SET = False


def _worker_malloc() -> None:
    """Set glibc's trim and mmap thresholds in this worker process, once (``mallopt``; nothing where the C
    library has none). The local cluster starts its workers with them in the environment; this does
    the same on an existing cluster's workers, which Dask starts with a 64 KiB trim threshold."""
    global _MALLOC_SET
    if _MALLOC_SET:
        return
    _MALLOC_SET = True
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    mallopt(m_mmap_threshold, WORKER_MALLOC_MMAP)
    mallopt(m_trim_threshold, WORKER_MALLOC_TRIM)


def _run_file(capture: str, options: LocateOptions, out_dir: str, fmt: str) -> dict:
    """One whole capture through :func:`locate_file`; its results file written whole."""
    _worker_malloc()
    t0 = time.perf_counter()
    summary: dict = {}
    try:
        rows = [_row(e, capture) for e in locate_file(capture, options, summary=summary)]
        name = _results_name(capture, fmt)
        _write_rows(os.path.join(out_dir, name), rows, fmt)
    except Exception as exc:  # a corrupt or unreadable capture is this unit's failure, not the batch's
        return {"state": "failed", "reason": _one_line(exc), "duration_s": summary.get("duration_s", 0.0),
                "seconds": time.perf_counter() - t0}
    return {"state": "done", "results": name, "estimates": len(rows), "duration_s": summary.get("duration_s"),
            "mode": summary.get("mode"), "warnings": summary.get("warnings", []),
            "seconds": time.perf_counter() - t0}


def _grid_quantum(core: BlockCore) -> int:
    """Span boundaries are multiples of this many samples: the estimator's blocks or frames and its
    envelope steps are cut at absolute multiples of theirs, so a span starts where one pass cuts."""
    est: Any = core.estimator
    parts = [est.env_n, est.block_n] if core.mode == "continuous" else [est.env_n, est.frame_n]
    return math.lcm(*(int(p) for p in parts))


def _overlap_n(core: BlockCore, q: int) -> int:
    """Samples read past a span's end so that every estimate timed inside the span is complete."""
    est: Any = core.estimator
    if core.mode == "continuous":
        need = max(est.window_n, est.fallback_n, est.block_n) + est.block_n
    else:
        need = est.frame_n + est.tail_n + est.head_n
    return q * (-(-need // q) + 1)


def _run_span(capture: str, options: LocateOptions, out_dir: str, fmt: str, span_n: int | None, index: int,
              lead_s: float, handed: dict | None) -> dict:
    """One span of a capture: [index * span_n, (index + 1) * span_n) by absolute sample index.

    Span 0 (``handed`` None) decides the mode from the capture's first seconds, as one pass does,
    and the span grid from it (``span_n`` rounded to the mode's quantum); it returns both, with the
    pinger's learnt period, to be handed to the other spans. A later span starts reading ``lead_s``
    before its start (rounded to the quantum) and keeps the estimates timed inside it.
    """
    _worker_malloc()
    t0 = time.perf_counter()
    try:
        with open_capture(capture) as f:
            fs = float(f.samplerate)
            frames = f.frames
            if options.band_hz is not None and options.band_hz[1] > fs / 2:
                raise LocateError(f"band {options.band_hz[0]:g}:{options.band_hz[1]:g} Hz reaches above the "
                                  f"Nyquist frequency {fs / 2:g} Hz of this {fs:g} Hz capture")
            if f.channels < 3:
                raise LocateError(f"capture has {f.channels} channel(s); a tetrahedral array needs 4 (or 3 for "
                                  "the degraded mode)")
            n_read = max(1, int(round(fs)))
            info: dict = {}
            if handed is None:
                head = f.read(min(frames, int(round(AUTO_DECIDE_S * fs))), dtype="float64", always_2d=True)
                mode: Any = options.mode if options.mode != "auto" else decide_mode(head, fs)
                f.seek(0)
                opts = dataclasses.replace(options, mode=mode)
            else:
                mode = handed["mode"]
                opts = dataclasses.replace(options, mode=mode, period_s=handed.get("period_s") or options.period_s)
            core = CoreStarter(opts, fs, f.channels)
            block = core.core
            assert block is not None
            q = _grid_quantum(block)
            if handed is None:
                span_n = q * max(1, int(round(span_n / q)))  # type: ignore[operator]
            assert span_n is not None
            a, b = index * span_n, min((index + 1) * span_n, frames)
            lead_n = 0 if index == 0 else q * (-(-int(math.ceil(lead_s * fs)) // q))
            start = max(0, a - lead_n)
            stop = min(frames, b + _overlap_n(block, q))
            f.seek(start)
            rows: list[dict] = []
            lo, hi = a / fs, b / fs
            pos = start
            ests = []
            while pos < stop:
                blk = f.read(min(n_read, stop - pos), dtype="float64", always_2d=True)
                if blk.shape[0] == 0:
                    break
                pos += blk.shape[0]
                ests += core.feed(blk)
            ests += core.flush()
            for e in ests:
                r = _row(e, capture, start, fs)
                if lo <= r["time_s"] < hi or (b == frames and r["time_s"] >= hi and lo <= r["time_s"]):
                    rows.append(r)
            if handed is None:
                est: Any = block.estimator
                info = {"mode": mode, "span_n": span_n, "frames": frames, "fs_hz": fs,
                        "period_s": getattr(est, "period_s", None) if options.period_s is None else None}
            name = _results_name(capture, fmt, index)
            os.makedirs(os.path.join(out_dir, "spans"), exist_ok=True)
            _write_rows(os.path.join(out_dir, name), rows, fmt)
    except Exception as exc:
        return {"state": "failed", "reason": _one_line(exc), "duration_s": 0.0, "seconds": time.perf_counter() - t0}
    return {"state": "done", "results": name, "estimates": len(rows), "duration_s": (b - a) / fs,
            "seconds": time.perf_counter() - t0, **info}


# -- the driver ----------------------------------------------------------------------------------------
def _capture_seconds(path: str) -> float:
    """The capture's length in seconds from its header (0 when it cannot be read: it will fail as a unit)."""
    if is_sigmf_path(path):
        return 0.0
    try:
        import soundfile as sf

        i = sf.info(path)
        return float(i.frames) / float(i.samplerate)
    except Exception:
        return 0.0


def _load_manifest(path: str, record: dict, force: bool) -> dict | None:
    if not os.path.exists(path) or force:
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            m = json.load(fh)
    except (OSError, ValueError) as exc:
        raise BatchError(f"manifest {path!r} cannot be read ({exc}); move it away or give --force to start "
                         "over") from None
    if m.get("options_hash") != _hash(record):
        diff = _differences(m.get("options", {}), record)
        raise BatchError(f"{path!r} was written with other options ({'; '.join(diff[:3]) or 'unknown'}"
                         f"{'; ...' if len(diff) > 3 else ''}); resume with the same options, use another --out, "
                         "or give --force to start over")
    return m


def _client(workers: int | None, scheduler: str | None):
    try:
        from distributed import Client
    except ImportError:
        raise BatchError("tetraloc batch runs on Dask: pip install 'tetraloc[batch]' (dask[distributed], "
                         "pyarrow)") from None
    if scheduler is not None:
        if workers is not None:
            raise BatchError("give --workers N (a local cluster) or --scheduler ADDRESS (an existing one), not "
                             "both")
        try:
            return Client(scheduler, timeout=30), None
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"no Dask scheduler at {scheduler!r} ({exc}); start one (dask scheduler) or leave "
                             "out --scheduler for a local cluster") from None
    n = workers if workers is not None else max(1, os.cpu_count() or 1)
    if int(n) != n or n < 1:
        raise BatchError(f"workers must be a positive number of processes; got {workers!r}")
    cluster = local_cluster(int(n))
    return Client(cluster), cluster


def local_cluster(n_workers: int, *, dashboard: bool = True, silence_logs: int = 40):
    """The ``dask.distributed.LocalCluster`` that ``batch`` starts: ``n_workers`` processes of one
    thread each, one numba (and BLAS) thread each, and glibc's trim and mmap thresholds at
    :data:`WORKER_MALLOC_TRIM` and :data:`WORKER_MALLOC_MMAP`."""
    import dask
    from distributed import LocalCluster

    # Dask spawns its workers with MALLOC_TRIM_THRESHOLD_=65536, so that glibc hands every freed
    # block of more than 64 KiB back to the system: each analysis block's new arrays then
    # page-fault afresh, and the core ran 2.5 times slower in a worker than in one process; and any
    # threshold set switches off glibc's dynamic mmap threshold (1.7 times slower with the trim alone)
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": WORKER_MALLOC_TRIM,
                          "distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": WORKER_MALLOC_MMAP}):
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                            env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                                 "MKL_NUM_THREADS": "1"},
                            dashboard_address=":0" if dashboard else None, silence_logs=silence_logs)


def batch(
    captures: str | os.PathLike | Sequence[str | os.PathLike],
    options: LocateOptions,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    fmt: Format = "jsonl",
    span_s: float | None = None,
    span_lead_s: float | None = None,
    force: bool = False,
    progress: Callable[[dict], None] | None = None,
    summary: dict | None = None,
) -> list[dict]:
    """Locate every capture of an archive on a Dask cluster; resumable.

    Parameters
    ----------
    captures : path, glob pattern or folder, or a sequence of them
        Folders are searched recursively for sound files and SigMF recordings (:func:`expand_captures`).
    options : LocateOptions
        As for :func:`~.files.locate_file`, the same for every capture.
    out_dir : path
        Created if missing; holds the results files, the combined table and the manifest.
    workers : int > 0, optional
        Processes of the local cluster (default: the machine's cores), one thread each.
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:8786``) instead of a local cluster;
        its workers must see the same file system. Start them with ``NUMBA_NUM_THREADS=1``
        and one thread per process for one core per unit.
    fmt : {"jsonl", "parquet"}
        Results files: JSON lines, or Parquet (needs pyarrow).
    span_s : float > 0, optional
        Split captures longer than this many seconds into spans (rounded to the mode's block or
        frame grid) that run as their own units; docs/batch.md says what stays equal to one pass.
        SigMF recordings are not split.
    span_lead_s : float >= 0, optional
        Seconds read before each span after the first to bring the core's state up (default
        :data:`SPAN_LEAD_S`, :data:`SQUELCH_LEAD_S` with a squelch).
    force : bool
        Start over: ignore (and replace) a manifest of other options or an unreadable one.
    progress : callable(dict), optional
        Called after each unit with ``files_done``, ``files_total``, ``failed``, ``hours_done``,
        ``hours_total``, ``eta_s`` (None until known), ``unit`` and ``state``; an exception
        it raises stops the batch (the manifest holds what was done).
    summary : dict, optional
        Filled with ``files``, ``done``, ``failed`` (list of ``(capture, reason)``), ``skipped`` (done
        before), ``estimates``, ``audio_s``, ``elapsed_s``, ``startup_s`` (cluster start-up),
        ``dashboard`` (address or None), ``manifest`` and ``combined`` (paths).

    Returns
    -------
    list of dict
        The combined table: one row per estimate of every capture done, in capture order, with
        the fields of ``tetraloc locate --json`` plus ``capture`` (absolute path). A list of
        plain dicts so that no table library is needed; ``pyarrow.Table.from_pylist`` or
        ``pandas.DataFrame`` take it as it is.

    Raises
    ------
    BatchError
        No captures; a manifest written with other options (the message names them); no Dask.
    """
    if fmt not in ("jsonl", "parquet"):
        raise BatchError(f"format must be jsonl or parquet; got {fmt!r}")
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise BatchError("--format parquet needs pyarrow: pip install 'tetraloc[batch]'") from None
    if span_s is not None and not (math.isfinite(span_s) and span_s > 0):
        raise BatchError(f"span_s must be a positive number of seconds; got {span_s!r}")
    lead = (SQUELCH_LEAD_S if options.squelch_db is not None else SPAN_LEAD_S) if span_lead_s is None \
        else float(span_lead_s)
    if not (math.isfinite(lead) and lead >= 0):
        raise BatchError(f"span_lead_s must be a number of seconds >= 0; got {span_lead_s!r}")
    files = expand_captures(captures)
    out = os.fspath(out_dir)
    if os.path.exists(out) and not os.path.isdir(out):
        raise BatchError(f"--out {out!r} is a file; give a folder for the results")
    os.makedirs(out, exist_ok=True)
    record = _options_record(options, fmt, span_s, lead)
    mpath = os.path.join(out, MANIFEST_NAME)
    old = _load_manifest(mpath, record, force)
    caps: dict[str, dict] = {} if old is None else old.get("captures", {})
    seconds = {p: _capture_seconds(p) for p in files}
    for p in files:
        c = caps.setdefault(p, {"state": "pending"})
        if c["state"] == "done" and not os.path.exists(os.path.join(out, c.get("results", ""))):
            c["state"] = "pending"
        if c["state"] != "done":
            c["state"] = "pending"
        if c.get("spans"):
            for s in c["spans"].values():
                if s["state"] != "done" or not os.path.exists(os.path.join(out, s.get("results", ""))):
                    s["state"] = "pending"
    manifest = {"version": _MANIFEST_VERSION, "options_hash": _hash(record), "options": record, "captures": caps}

    def save() -> None:
        _write_whole(mpath, (json.dumps(json_safe(manifest), indent=1, sort_keys=True) + "\n").encode())

    save()
    todo = [p for p in files if caps[p]["state"] != "done"]
    skipped = len(files) - len(todo)
    hours_total = sum(seconds.values()) / 3600
    state = {"files_done": skipped, "failed": 0, "audio_s": sum(seconds[p] for p in files if p not in todo),
             "run_s": 0.0}
    t_start = time.perf_counter()
    client = cluster = None
    loaded: dict[str, tuple[bytes | None, list[dict]]] = {}  # results read as their units came in
    startup = 0.0
    dashboard = None
    try:
        if todo:
            t0 = time.perf_counter()
            client, cluster = _client(workers, scheduler)
            startup = time.perf_counter() - t0
            dashboard = client.dashboard_link if cluster is not None or scheduler else None
            if progress is not None:
                progress({"event": "started", "dashboard": dashboard, "startup_s": startup, "files_total": len(files),
                          "skipped": skipped})
        t_run = time.perf_counter()
        _run(client, todo, options, out, fmt, span_s, lead, caps, seconds, state, save, progress,
             len(files), hours_total, t_run, loaded)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        save()
    cpath = os.path.join(out, f"combined.{fmt}")
    rows = _combine([os.path.join(out, caps[p]["results"]) for p in files if caps[p]["state"] == "done"], cpath,
                    fmt, loaded)
    if summary is not None:
        failed = [(p, caps[p].get("reason", "")) for p in files if caps[p]["state"] == "failed"]
        summary.update(files=len(files), done=sum(caps[p]["state"] == "done" for p in files), failed=failed,
                       skipped=skipped, estimates=len(rows), audio_s=sum(seconds[p] for p in files
                                                                         if caps[p]["state"] == "done"),
                       elapsed_s=time.perf_counter() - t_start, startup_s=startup, dashboard=dashboard,
                       manifest=mpath, combined=cpath)
    return rows


def _run(client, todo: list[str], options: LocateOptions, out: str, fmt: str, span_s: float | None, lead: float,
         caps: dict, seconds: dict, state: dict, save: Callable[[], None], progress, n_files: int,
         hours_total: float, t_run: float, loaded: dict | None = None) -> None:
    """Submit the units as Dask futures and write down each result as it comes (no queue of our own).
    ``loaded``: where each whole-file unit's results are read (:func:`_read_unit`) as it comes in."""
    if not todo:
        return
    from distributed import as_completed

    futures = {}

    def submit(p: str, index: int | None, handed: dict | None):
        c = caps[p]
        if index is None:
            fut = client.submit(_run_file, p, options, out, fmt, pure=False, key=f"file-{uuid.uuid4().hex}")
        else:
            assert handed is not None  # spans after the first run with what the first decided
            fut = client.submit(_run_span, p, options, out, fmt, handed["span_n"], index, lead, handed, pure=False,
                                key=f"span-{index}-{uuid.uuid4().hex}")
        futures[fut] = (p, index)
        c["state"] = "pending"
        return fut

    def span_n_guess(p: str) -> int:
        import soundfile as sf

        return int(round(float(span_s or 0.0) * sf.info(p).samplerate))

    first = []
    for p in todo:
        c = caps[p]
        spans = c.get("spans")
        if span_s and spans and c.get("handed"):  # resumed: span 0 decided the grid already
            for k, s in sorted(spans.items(), key=lambda kv: int(kv[0])):
                if s["state"] != "done":
                    first.append(submit(p, int(k), c["handed"]))
            if all(s["state"] == "done" for s in spans.values()):
                _merge(p, caps, out, fmt)
        elif span_s and not is_sigmf_path(p) and seconds[p] > span_s:
            try:
                n0 = span_n_guess(p)
            except Exception:
                first.append(submit(p, None, None))
                continue
            fut = client.submit(_run_span, p, options, out, fmt, n0, 0, lead, None, pure=False,
                                key=f"span-0-{uuid.uuid4().hex}")
            futures[fut] = (p, 0)
            first.append(fut)
        else:
            first.append(submit(p, None, None))
    ac = as_completed(first)
    for fut in ac:
        p, index = futures.pop(fut)
        c = caps[p]
        try:
            res = fut.result()
        except Exception as exc:  # the unit's worker died allowed-failures times (KilledWorker), or the like
            res = {"state": "failed", "reason": f"the unit could not be run: {_one_line(exc)}", "duration_s": 0.0}
        finished = False
        if index is None:
            c.update({k: v for k, v in res.items() if k in ("state", "reason", "results", "estimates", "mode",
                                                            "duration_s", "warnings")})
            finished = True
            if loaded is not None and c["state"] == "done":
                rpath = os.path.join(out, c["results"])
                try:  # for the combined table, while the workers run the other units
                    loaded[rpath] = _read_unit(rpath, fmt)
                except (OSError, ValueError):
                    pass  # read again (and any error raised) by _combine
        else:
            spans = c.setdefault("spans", {})
            if index == 0 and res["state"] == "done":
                handed = {k: res[k] for k in ("mode", "span_n", "period_s")}
                c["handed"] = handed
                n_spans = max(1, -(-int(res["frames"]) // int(res["span_n"])))
                for k in range(1, n_spans):
                    spans[str(k)] = {"state": "pending"}
                    ac.add(submit(p, k, handed))
            spans[str(index)] = {k: v for k, v in res.items() if k in ("state", "reason", "results", "estimates",
                                                                        "duration_s")}
            if res["state"] == "failed":
                if c["state"] != "failed":
                    c.update(state="failed", reason=res["reason"] if index == 0 else
                             f"span {index}: {res['reason']}")
                    finished = True
            elif all(s["state"] == "done" for s in spans.values()) and c["state"] != "failed":
                _merge(p, caps, out, fmt)
                finished = True
        if finished:
            state["files_done"] += 1
            state["failed"] += c["state"] == "failed"
        state["audio_s"] += float(res.get("duration_s") or 0.0)
        state["run_s"] += float(res.get("duration_s") or 0.0)
        save()
        if progress is not None:
            elapsed = time.perf_counter() - t_run
            left = hours_total * 3600 - state["audio_s"]
            eta = elapsed / state["run_s"] * max(0.0, left) if state["run_s"] > 0 else None
            progress({"event": "unit", "files_done": state["files_done"], "files_total": n_files,
                      "failed": state["failed"],
                      "hours_done": state["audio_s"] / 3600, "hours_total": hours_total, "eta_s": eta,
                      "unit": p if index is None else f"{p} span {index}", "state": res["state"],
                      "reason": res.get("reason")})


def _merge(p: str, caps: dict, out: str, fmt: str) -> None:
    """The spans' rows of one capture, in span order, into its results file (written whole)."""
    c = caps[p]
    rows: list[dict] = []
    for _k, s in sorted(c["spans"].items(), key=lambda kv: int(kv[0])):
        rows += _read_rows(os.path.join(out, s["results"]), fmt)
    name = _results_name(p, fmt)
    _write_rows(os.path.join(out, name), rows, fmt)
    c.update(state="done", results=name, estimates=len(rows), mode=c["handed"]["mode"],
             duration_s=sum(float(s.get("duration_s") or 0.0) for s in c["spans"].values()))


def print_progress(info: dict, file=None) -> None:
    """The progress line of ``tetraloc batch`` on stderr: files and audio hours done, ETA, the dashboard."""
    file = sys.stderr if file is None else file
    if info.get("event") == "started":
        where = f"; Dask dashboard at {info['dashboard']}" if info.get("dashboard") else ""
        done = f", {info['skipped']} done before" if info.get("skipped") else ""
        print(f"tetraloc batch: {info['files_total']} files{done}; cluster up in {info['startup_s']:.1f} s{where}",
              file=file, flush=True)
        return
    eta = info.get("eta_s")
    eta_s = "?" if eta is None else time.strftime("%H:%M:%S", time.gmtime(eta))
    failed = f" ({info['failed']} failed)" if info.get("failed") else ""
    note = f"; failed: {info['unit']}: {info['reason']}" if info.get("state") == "failed" else ""
    print(f"tetraloc batch: {info['files_done']}/{info['files_total']} files{failed}, "
          f"{info['hours_done']:.3f}/{info['hours_total']:.3f} h of audio, ETA {eta_s}{note}", file=file, flush=True)
