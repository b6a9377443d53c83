"""Live input: a four-input device through sounddevice (PortAudio), estimates as they are made.

The same block core as the file pipeline (:class:`~pipelines.locate.BlockCore`)
is fed from a PortAudio input stream::

    PortAudio callback  --(copy, bounded queue)-->  worker thread  -->  estimates
    (records status.input_overflow;                 (BlockCore.feed,     (iterator, or
     a full queue drops the block, counted)          watchdog)            on_estimate callback)

The core cuts its frames by absolute sample index, so a stream gives exactly
the estimates that :func:`~pipelines.files.locate_file` gives for the same
samples, however PortAudio chunks them. Time ``time_s`` counts from the first
sample of the stream.

Overflows: the callback never waits. PortAudio's ``input_overflow`` flags and
blocks dropped because the worker fell behind are counted; each estimate
carries the running total in ``overflows``. Dropped blocks are fed to the core
as NaN samples, so the time base stays right and the frames that lost samples
come out as ``bad_block`` with a reason saying so, and the stream goes on.

A device that goes away (unplugged, its JACK server stopped) ends the stream
with :class:`DeviceLostError` after ``watchdog_s`` without samples. PortAudio's
``stop()``/``close()`` can hang on such a stream, so it is abandoned instead
(see docs/audio-server.md section 4) and sounddevice's exit handler, which would
hang the same way, is unregistered.

sounddevice is imported only when a stream or the device list is first
needed: PortAudio lists JACK clients (and finds the JACK host API at all) only
when it initialises, see :func:`rescan_devices`.

Example (needs a device, so not run as a doctest)::

    opts = LocateOptions(solver.load_array("tetra:0.1"), 343.0, mode="continuous")
    with LiveStream(opts, device="my interface", duration_s=10) as s:
        for e in s:
            print(e.time_s, e.azimuth_deg, e.elevation_deg, e.overflows, e.latency_s)
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from tetraloc.errors import DeviceError, InputError
from tetraloc import dsp

from .locate import BlockCore, CoreStarter, Estimate, LocateError, LocateOptions

__all__ = [
    "LiveStream",
    "LiveEstimate",
    "InputDevice",
    "StreamError",
    "DeviceLostError",
    "listen",
    "input_devices",
    "find_input_device",
    "rescan_devices",
    "warmup",
    "STANDARD_RATES_HZ",
]

#: Rates ``input_devices`` checks each device against, Hz.
STANDARD_RATES_HZ = (8000, 16000, 22050, 44100, 48000, 88200, 96000, 192000)


class StreamError(DeviceError):
    """A live input that cannot be opened or that stopped; the message says why and what to do."""


class DeviceLostError(StreamError):
    """The input device stopped delivering samples (disconnected, or its server went away)."""


@dataclass
class LiveEstimate(Estimate):
    """An :class:`~pipelines.locate.Estimate` from a live stream.

    ``overflows``: input overflows reported by PortAudio plus blocks dropped
    because the worker fell behind, counted since the stream started.
    ``latency_s``: seconds from the arrival of the block holding the
    estimate's last sample (the PortAudio callback) to the estimate.
    """

    overflows: int = 0
    latency_s: float | None = None

    def to_dict(self) -> dict:
        d = super().to_dict()
        d["overflows"] = int(self.overflows)
        d["latency_s"] = None if self.latency_s is None else float(self.latency_s)
        return d


@dataclass(frozen=True)
class InputDevice:
    """A PortAudio input device: ``index`` and ``name`` select it."""

    index: int
    name: str
    hostapi: str
    max_input_channels: int
    default_samplerate_hz: float
    rates_hz: tuple[int, ...]  # of STANDARD_RATES_HZ, those it accepts with its input channels

    def to_dict(self) -> dict:
        return {"index": self.index, "name": self.name, "hostapi": self.hostapi,
                "max_input_channels": self.max_input_channels,
                "default_samplerate_hz": self.default_samplerate_hz, "rates_hz": list(self.rates_hz)}


# -- devices -----------------------------------------------------------------------------
def _sd():
    try:
        import sounddevice
    except (ImportError, OSError) as exc:
        raise StreamError(
            f"live input needs sounddevice and the PortAudio library ({exc}); install them with "
            "`pip install sounddevice` and `apt-get install libportaudio2`"
        ) from None
    return sounddevice


def rescan_devices() -> None:
    """Make PortAudio list the devices again (it lists JACK clients only when it starts).

    Call it with no stream open, e.g. after a JACK client or a USB interface appeared.
    """
    sd = _sd()
    sd._terminate()
    sd._initialize()


def _rates(sd, index: int, channels: int) -> tuple[int, ...]:
    ok = []
    for r in STANDARD_RATES_HZ:
        try:
            sd.check_input_settings(device=index, channels=channels, samplerate=r, dtype="float32")
        except Exception:  # noqa: BLE001 - PortAudio says no in several ways
            continue
        ok.append(r)
    return tuple(ok)


def input_devices(rescan: bool = False) -> list[InputDevice]:
    """The devices with at least one input, their channel counts and the standard rates they accept."""
    sd = _sd()
    if rescan:
        rescan_devices()
    apis = sd.query_hostapis()
    out = []
    for d in sd.query_devices():
        n = int(d["max_input_channels"])
        if n <= 0:
            continue
        out.append(InputDevice(int(d["index"]), str(d["name"]), str(apis[d["hostapi"]]["name"]), n,
                               float(d["default_samplerate"]), _rates(sd, int(d["index"]), n)))
    return out


def _describe(devs: list[InputDevice]) -> str:
    if not devs:
        return "there are no input devices"
    return "input devices: " + "; ".join(
        f"{d.index} {d.name!r} ({d.max_input_channels} in, {d.default_samplerate_hz:g} Hz)" for d in devs)


def find_input_device(device: int | str | None, channels: int = 4,
                      samplerate_hz: float | None = None) -> tuple[InputDevice, float]:
    """The input device ``device`` (index, name or unique part of a name; None: the default).

    Checks that it has ``channels`` inputs and can record at ``samplerate_hz``
    (default: its default rate). Returns the device and the rate.

    Raises
    ------
    StreamError
        No such device, too few inputs, or a rate it cannot do; the message
        names what the device has.
    """
    sd = _sd()
    devs = input_devices()
    if isinstance(device, str) and device.strip().lstrip("-").isdigit():
        device = int(device)
    if device is None:
        idx = sd.default.device[0]
        if idx is None or idx < 0:
            raise StreamError(f"no default input device; choose one with --device ({_describe(devs)})")
        matches = [d for d in devs if d.index == idx]
    elif isinstance(device, int):
        matches = [d for d in devs if d.index == device]
    else:
        exact = [d for d in devs if d.name == device]
        matches = exact or [d for d in devs if device.lower() in d.name.lower()]
    if not matches:
        raise StreamError(f"no input device {device!r}; {_describe(devs)} (`tetraloc devices` lists them)")
    if len(matches) > 1:
        raise StreamError(f"input device {device!r} is ambiguous: it matches "
                          + ", ".join(f"{d.index} {d.name!r}" for d in matches) + "; give the index")
    d = matches[0]
    if d.max_input_channels < channels:
        raise StreamError(
            f"input device {d.index} {d.name!r} has {d.max_input_channels} input channel(s); the array "
            f"needs {channels} (a tetrahedral array: 4 inputs, or a channel map that fits the device)"
        )
    fs = float(samplerate_hz) if samplerate_hz is not None else d.default_samplerate_hz
    try:
        sd.check_input_settings(device=d.index, channels=channels, samplerate=fs, dtype="float32")
    except Exception as exc:  # noqa: BLE001
        can = ", ".join(f"{r:g}" for r in _rates(sd, d.index, channels)) or "none of the standard rates"
        raise StreamError(
            f"input device {d.index} {d.name!r} cannot record {channels} channels at {fs:g} Hz ({exc}); "
            f"its default rate is {d.default_samplerate_hz:g} Hz, rates it can do: {can}"
        ) from None
    return d, fs


# -- warm-up -----------------------------------------------------------------------------
def _warmup_signals(fs_hz: float, n_channels: int) -> list[tuple[str, NDArray]]:
    """Short inputs that take the core down each of its paths: coherent noise, one dead channel, pulses."""
    rng = np.random.default_rng(0)
    n = int(0.6 * fs_hz)
    lags = [0, 1, 2, 3] + [0] * max(0, n_channels - 4)
    src = rng.standard_normal(n + 8)
    noise = np.stack([src[8 - lags[k]: 8 - lags[k] + n] for k in range(n_channels)], axis=1)
    noise += 0.01 * rng.standard_normal(noise.shape)
    dead = noise.copy()
    dead[:, min(3, n_channels - 1)] = 0.0
    t = np.arange(int(4e-3 * fs_hz)) / fs_hz
    tone = np.sin(2 * np.pi * 0.2 * fs_hz * t)
    pings, clicks = (1e-3 * rng.standard_normal((n, n_channels)) for _ in range(2))
    at = int(0.3 * fs_hz)
    for k in range(n_channels):
        pings[at + lags[k]: at + lags[k] + t.size, k] += tone
        clicks[at + lags[k]: at + lags[k] + t.size, k] += src[: t.size]
    return [("continuous", noise), ("continuous", dead), ("ping", pings), ("ping", clicks)]


def warmup(options: LocateOptions | None = None, fs_hz: float = 48_000.0, n_channels: int = 4) -> None:
    """Compile, before a device opens, every numba kernel the stream will call.

    ``dsp.warmup()``, then the core run once on short synthetic inputs through
    each of its paths (continuous, a dead channel: degraded solver, pinger
    tone bursts, broadband pulses) with ``options``' solver method, so that the
    kernels it uses are compiled (or loaded from numba's cache). The other
    solver builds (``solver.warmup()``: every method, serial and parallel,
    about two minutes from a cold cache) are not needed by the stream.
    """
    dsp.warmup()
    if options is None:
        return
    for mode, x in _warmup_signals(fs_hz, n_channels):
        try:
            core = BlockCore(options, fs_hz, n_channels, mode)
            core.feed(x)
            core.flush()
        except (ValueError, ArithmeticError):  # the core's own checks come again at the real start
            pass


# -- the stream --------------------------------------------------------------------------
_END = object()


class LiveStream:
    """Estimates from a live four-input device, as they are made.

    Use as a context manager; iterate for estimates, or give ``on_estimate``
    and call :meth:`wait`. Numba kernels are compiled in :meth:`start`
    before the device opens.

    Parameters
    ----------
    options : LocateOptions
        As for the file pipeline; ``mode="auto"`` decides from the first
        2 s of input (estimates start after those).
    device : int or str, optional
        PortAudio device index, exact name or a unique part of it; default:
        the default input device.
    samplerate_hz : float, optional
        Default: the device's default rate.
    blocksize : int > 0
        Frames per PortAudio callback (1024 at 48 kHz: 21 ms).
    queue_blocks : int > 0
        Blocks the callback can queue for the worker before it drops them.
    estimate_queue : int > 0
        Estimates held for a slow reader; when full the worker waits, its
        input queue fills and blocks are dropped (counted in ``overflows``).
    watchdog_s : float > 0
        No samples for this long (or PortAudio reports the stream inactive)
        ends the stream with :class:`DeviceLostError`. The first block may
        take ``watchdog_s + 2`` s.
    duration_s : float, optional
        Stop after this many seconds of input (exactly that many frames).
    on_estimate : callable(LiveEstimate), optional
        Called in the worker thread for each estimate instead of queueing it
        for iteration; a slow callback delays the worker (blocks are then
        dropped and counted). An exception in it ends the stream.
    on_block : callable(samples, first_frame), optional
        Called in the worker with each block (frames, channels) as it is fed
        to the core, and the stream index of its first frame (e.g. to record).
    """

    def __init__(
        self,
        options: LocateOptions,
        device: int | str | None = None,
        *,
        samplerate_hz: float | None = None,
        blocksize: int = 1024,
        queue_blocks: int = 64,
        estimate_queue: int = 256,
        watchdog_s: float = 1.0,
        duration_s: float | None = None,
        on_estimate: Callable[[LiveEstimate], None] | None = None,
        on_block: Callable[[NDArray, int], None] | None = None,
    ):
        if not isinstance(options, LocateOptions):
            raise InputError(f"options must be LocateOptions; got {type(options).__name__}")
        for name, v in (("blocksize", blocksize), ("queue_blocks", queue_blocks),
                        ("estimate_queue", estimate_queue)):
            if not (isinstance(v, int) and v > 0):
                raise LocateError(f"{name} must be a positive integer; got {v!r}")
        if not (math.isfinite(watchdog_s) and watchdog_s > 0):
            raise LocateError(f"watchdog must be a positive number of seconds; got {watchdog_s!r}")
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise LocateError(f"duration must be a positive number of seconds; got {duration_s!r}")
        self.options = options
        self.device = device
        self.samplerate_hz = samplerate_hz
        self.blocksize = blocksize
        self.watchdog_s = float(watchdog_s)
        self.duration_s = duration_s
        self.on_estimate = on_estimate
        self.on_block = on_block
        self.n_channels = max(options.geometry.channels) + 1
        self.fs_hz: float | None = None
        self.device_info: InputDevice | None = None
        self.mode: str | None = None if options.mode == "auto" else options.mode
        # shared with the PortAudio callback (it only appends, sets and counts)
        self._in_q: queue.Queue = queue.Queue(maxsize=queue_blocks)
        self._out_q: queue.Queue = queue.Queue(maxsize=estimate_queue)
        self._frames_in = 0  # frames delivered by PortAudio (dropped ones included)
        self._input_overflows = 0
        self._dropped_blocks = 0
        self._dropped_frames = 0
        self._callbacks = 0
        self._last_cb = 0.0
        # worker state
        self._stream = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._closing = threading.Event()  # stop() was called
        self._close_lock = threading.Lock()
        self._ended = threading.Event()
        self._error: BaseException | None = None
        self._abandoned = False
        self._n_estimates = 0
        self._started_at = 0.0
        self.core: BlockCore | None = None
        self._frames_limit: int | None = None

    # -- public ---------------------------------------------------------------------------
    @property
    def overflows(self) -> int:
        """Input overflows (PortAudio) plus dropped blocks, so far."""
        return self._input_overflows + self._dropped_blocks

    @property
    def stats(self) -> dict:
        """Counters: frames, callbacks, input_overflows, dropped_blocks, dropped_frames, estimates."""
        return {
            "frames": self._frames_in if self._frames_limit is None else min(self._frames_in, self._frames_limit),
            "callbacks": self._callbacks,
            "input_overflows": self._input_overflows,
            "dropped_blocks": self._dropped_blocks,
            "dropped_frames": self._dropped_frames,
            "overflows": self.overflows,
            "estimates": self._n_estimates,
            "mode": self.mode,
            "fs_hz": self.fs_hz,
            "device": None if self.device_info is None else self.device_info.name,
            "skipped_nonfinite": 0 if self.core is None else self.core.skipped_nonfinite,
        }

    @property
    def error(self) -> BaseException | None:
        """Why the stream ended early (None while it runs or after a normal end)."""
        return self._error

    def start(self) -> LiveStream:
        """Check the device, compile the kernels, open and start the stream."""
        if self._stream is not None:
            raise StreamError("the stream was already started")
        sd = _sd()
        info, fs = find_input_device(self.device, self.n_channels, self.samplerate_hz)
        self.device_info, self.fs_hz = info, fs
        # the core checks the band against Nyquist and the channels against the array
        BlockCore(self.options, fs, self.n_channels, self.mode or "continuous")
        warmup(self.options, fs, self.n_channels)
        self._frames_limit = None if self.duration_s is None else int(round(self.duration_s * fs))
        self._worker = threading.Thread(target=self._work, name="tetraloc-live-worker", daemon=True)
        try:
            stream = sd.InputStream(device=info.index, channels=self.n_channels, samplerate=fs,
                                    blocksize=self.blocksize, dtype="float32",
                                    callback=self._audio_callback)
            self._stream = stream
        except Exception as exc:  # noqa: BLE001 - PortAudioError and friends
            self._stream = None
            raise StreamError(f"could not open input device {info.index} {info.name!r} at {fs:g} Hz: {exc}") from None
        self._started_at = self._last_cb = time.monotonic()
        self._worker.start()
        try:
            stream.start()
        except Exception as exc:  # noqa: BLE001
            self._stop.set()
            raise StreamError(f"could not start input device {info.index} {info.name!r}: {exc}") from None
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the stream (the worker finishes what it has and flushes the core)."""
        self._closing.set()
        self._stop.set()
        if self._worker is not None and self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout_s + 2 * self.watchdog_s)
        self._close_stream(timeout_s)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the stream ends (duration reached, :meth:`stop`, or an error, raised here).

        Returns False if ``timeout_s`` passed first.
        """
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._ended.wait(0.1):
            if end is not None and time.monotonic() >= end:
                return False
        if self._error is not None:
            raise self._error
        return True

    def __enter__(self) -> LiveStream:
        if self._stream is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __iter__(self) -> Iterator[LiveEstimate]:
        if self.on_estimate is not None:
            raise StreamError("this stream delivers estimates to on_estimate; call wait() instead of iterating")
        if self._stream is None:
            self.start()
        while True:
            try:
                item = self._out_q.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is _END:
                self._out_q.put(_END)  # later iterations end too
                if self._error is not None:
                    raise self._error
                return
            yield item

    # -- PortAudio callback: copy, count, never wait -------------------------------------------
    def _audio_callback(self, indata, frames, time_info, status) -> None:
        now = time.monotonic()
        self._last_cb = now
        start = self._frames_in
        if self._stop.is_set() or (self._frames_limit is not None and start >= self._frames_limit):
            return  # the worker has what it needs: nothing more to queue or to count
        self._callbacks += 1
        if status.input_overflow:
            self._input_overflows += 1
        self._frames_in += frames
        try:
            self._in_q.put_nowait((indata.copy(), start, now))
        except queue.Full:
            self._dropped_blocks += 1
            self._dropped_frames += frames

    # -- worker -------------------------------------------------------------------------------
    def _device_lost(self) -> str | None:
        now = time.monotonic()
        s = self._stream
        if s is not None and self._callbacks > 0 and not s.active and not self._stop.is_set():
            return "PortAudio reports the stream inactive"
        limit = self.watchdog_s + (2.0 if self._callbacks == 0 else 0.0)
        if now - self._last_cb > limit:
            return f"no samples for {now - self._last_cb:.1f} s"
        return None

    def _deliver(self, e: LiveEstimate) -> None:
        self._n_estimates += 1
        if self.on_estimate is not None:
            self.on_estimate(e)
            return
        while True:  # a slow reader: wait here (backpressure: the callback then drops, counted)
            try:
                self._out_q.put(e, timeout=0.1)
                return
            except queue.Full:
                if self._closing.is_set():
                    return  # the reader has stopped the stream: nobody takes it
                why = self._device_lost() if not self._stop.is_set() else None
                if why:
                    raise DeviceLostError(self._lost_message(why)) from None

    def _lost_message(self, why: str) -> str:
        d = self.device_info
        name = f"{d.index} {d.name!r}" if d else repr(self.device)
        return (f"input device {name} stopped delivering samples ({why}) after "
                f"{self._frames_in / (self.fs_hz or 1):.2f} s of input: it was disconnected or its audio server "
                "stopped; the stream was ended")

    def _work(self) -> None:
        fs = self.fs_hz
        assert fs is not None  # start() sets the rate before it starts this worker
        starter = CoreStarter(self.options, fs, self.n_channels)  # auto: decides from the first seconds
        next_frame = 0  # stream index of the next frame the core gets
        arrivals: collections.deque = collections.deque(maxlen=4096)  # (end frame, arrival time)
        gaps: collections.deque = collections.deque(maxlen=256)  # (start, stop) of dropped frames
        limit = self._frames_limit

        def emit(ests: list[Estimate]) -> None:
            now = time.monotonic()
            for e in ests:
                end = e.samples[1]
                lat = None
                for fend, t in arrivals:
                    if fend >= end:
                        lat = now - t
                        break
                le = LiveEstimate(**{f.name: getattr(e, f.name) for f in fields(Estimate)},
                                  overflows=self.overflows, latency_s=lat)
                a, b = e.samples
                lost = sum(min(b, g1) - max(a, g0) for g0, g1 in gaps if g0 < b and g1 > a)
                if lost > 0 and le.status == "bad_block":
                    le.reason = (f"{lost} samples lost (the worker fell behind and blocks were dropped): "
                                 "skipped")
                    le.flags = [*le.flags, "dropped_samples"]
                self._deliver(le)

        def feed(x: NDArray, start: int, t: float) -> None:
            if self.on_block is not None:
                self.on_block(x, start)
            arrivals.append((start + x.shape[0], t))
            ests = starter.feed(x)
            self.mode, self.core = starter.mode, starter.core
            emit(ests)

        try:
            self.core = starter.core
            while True:
                if (limit is not None and next_frame >= limit) or (self._stop.is_set() and self._in_q.empty()):
                    break
                try:
                    blk, start, t = self._in_q.get(timeout=0.05)
                except queue.Empty:
                    if self._stop.is_set():
                        break
                    why = self._device_lost()
                    if why:
                        raise DeviceLostError(self._lost_message(why)) from None
                    continue
                if start > next_frame:  # blocks were dropped: keep the time base, mark them lost
                    gap = start - next_frame
                    if limit is not None:
                        gap = min(gap, limit - next_frame)
                    gaps.append((next_frame, next_frame + gap))
                    step = max(1, int(fs))  # in pieces of 1 s: a long stall does not need a long array
                    for k in range(0, gap, step):
                        n = min(step, gap - k)
                        feed(np.full((n, self.n_channels), np.nan, dtype=np.float32), next_frame + k, t)
                    next_frame += gap
                    if limit is not None and next_frame >= limit:
                        break
                if limit is not None and start + blk.shape[0] > limit:
                    blk = blk[: limit - start]
                feed(blk, start, t)
                next_frame = start + blk.shape[0]
            # normal end: what is left, as the file pipeline's flush
            ests = starter.flush()
            self.mode, self.core = starter.mode, starter.core
            emit(ests)
        except BaseException as exc:  # noqa: BLE001 - handed to the reader
            self._error = exc
            if isinstance(exc, DeviceLostError):
                self._abandon()
        finally:
            self._stop.set()
            self._ended.set()
            while True:  # the reader takes what is queued, then the end marker
                try:
                    self._out_q.put(_END, timeout=0.1)
                    break
                except queue.Full:
                    if self._closing.is_set():  # nobody reads any more: make room
                        with contextlib.suppress(queue.Empty):
                            self._out_q.get_nowait()

    # -- closing ------------------------------------------------------------------------------
    def _abandon(self) -> None:
        """Leave a dead stream alone: PortAudio's stop/close (and its exit handler) would hang on it."""
        self._abandoned = True
        try:
            sd = _sd()
            atexit.unregister(sd._exit_handler)
        except Exception:  # noqa: BLE001  # pragma: no cover
            pass

    def _close_stream(self, timeout_s: float) -> None:
        with self._close_lock:  # two concurrent Pa_CloseStream calls abort the process
            s = self._stream
            if s is None or self._abandoned:
                return

            def close():
                try:
                    s.stop()
                finally:
                    s.close()

            t = threading.Thread(target=close, name="tetraloc-live-close", daemon=True)
            t.start()
            t.join(timeout_s)
            if t.is_alive():
                self._abandon()
                if self._error is None:
                    self._error = DeviceLostError(
                        self._lost_message(f"closing the stream took over {timeout_s:g} s"))
            else:
                self._stream = None


def listen(options: LocateOptions, device: int | str | None = None, **kwargs) -> Iterator[LiveEstimate]:
    """Estimates from a live device as a generator (see :class:`LiveStream` for the parameters).

    The stream stops when the generator is closed or exhausted.
    """
    with LiveStream(options, device, **kwargs) as s:
        yield from s
