"""Live input against a real JACK server (dummy driver, no sound card): tests/jack_rig.py.

A feeder client plays a simulated four-channel capture into four JACK ports;
``tetraloc listen`` and :class:`pipelines.stream.LiveStream` open the feeder
as a four-input PortAudio device. Checked: the same directions as
``tetraloc locate`` on the same capture, bit-exact samples and identical
estimates from the block core, counted overflows with a slow consumer, clear
device errors, Ctrl-C, and a bounded-time error when the server is killed
(in subprocesses with a timeout, because PortAudio can hang on a dead server).

Without jackd these tests fail (not skip) with the install command: CI must run them.
"""

from __future__ import annotations

import json
import math
import re
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import jack_rig  # noqa: E402

FS = 48_000
PERIOD = 1024  # JACK frames per cycle = PortAudio block
ARRAY = "tetra:0.1"
C = 343.0
AZ_DEG, EL_DEG = 60.0, 10.0
CAPTURE_S = 2.0
#: the issue's figure: mean angle between live and file directions
MEAN_TOL_DEG = 0.1
#: seconds a subprocess may take to end after the server is killed (watchdog 1 s + exit)
KILL_TIMEOUT_S = 10.0
LISTEN_TIMEOUT_S = 90.0
FEEDER = "tetraloc_feeder"
TWO_CH = "two_ch_feeder"


# -- fixtures ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A broadband source at (60, 10) deg, 40 dB SNR, 2 s at 48 kHz: float32 samples and a FLOAT WAV."""
    import soundfile as sf

    from tetraloc.pipelines import simulate as S

    cap = S.simulate_capture(ARRAY, C, S.BandNoise(300.0, 12_000.0), azimuth=math.radians(AZ_DEG),
                             elevation=math.radians(EL_DEG), fs_hz=FS, duration_s=CAPTURE_S, snr_db=40.0, seed=7)
    x = cap.samples.astype(np.float32)
    d = tmp_path_factory.mktemp("stream")
    wav = d / "capture.wav"
    sf.write(wav, x, FS, subtype="FLOAT")
    npy = d / "capture.npy"
    np.save(npy, x)
    return {"x": x, "wav": str(wav), "npy": str(npy), "dir": d}


@pytest.fixture(scope="module")
def locate_ref(capture):
    """``tetraloc locate --json`` on the capture: the reference directions."""
    r = subprocess.run(["tetraloc", "locate", capture["wav"], "--array", ARRAY, "--speed-m-s", str(C),
                        "--mode", "continuous", "--json", "--no-progress"],
                       capture_output=True, text=True, timeout=LISTEN_TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    return [json.loads(line) for line in r.stdout.splitlines()]


@pytest.fixture(scope="module")
def jack(tmp_path_factory):
    """A JACK server and a four-port feeder (in a process of its own); PortAudio sees it."""
    why = jack_rig.jack_missing()
    if why:
        pytest.fail(why)
    srv = jack_rig.JackServer(rate_hz=FS, period=PERIOD, name="tetraloc-test").start()
    saved = {k: os.environ.get(k) for k in ("JACK_DEFAULT_SERVER", "JACK_NO_AUDIO_RESERVATION",
                                            "JACK_NO_START_SERVER")}
    os.environ.update(srv.env({}))
    feeders = []
    try:
        # in processes of their own: under this process's GIL their callbacks could be late (xruns)
        work = str(tmp_path_factory.mktemp("feeders"))
        feeders = [jack_rig.FeederProcess(FEEDER, 4, srv.env(), work)]
        from tetraloc.pipelines.stream import rescan_devices

        rescan_devices()  # PortAudio lists JACK clients (and the JACK host API) only when it starts
        yield {"server": srv, "feeder": feeders[0], "env": srv.env(), "work": work}
    finally:
        for f in feeders:
            f.close()
        if "sounddevice" in sys.modules:  # PortAudio must let go before its server stops
            sd = sys.modules["sounddevice"]
            while sd._initialized:
                sd._terminate()
        srv.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def two_ch(jack):
    """A two-port feeder, only for the tests that need it (every client in the graph can cause xruns)."""
    from tetraloc.pipelines.stream import rescan_devices

    f = jack_rig.FeederProcess(TWO_CH, 2, jack["env"], jack["work"])
    try:
        rescan_devices()
        yield f
    finally:
        f.close()
        rescan_devices()


def _opts(**kw):
    from tetraloc import solver
    from tetraloc.pipelines.locate import LocateOptions

    return LocateOptions(solver.load_array(ARRAY), C, **{"mode": "continuous", **kw})


# -- helpers -----------------------------------------------------------------------------
def _unit(az_deg, el_deg):
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def _angle_deg(a: dict, b: dict) -> float:
    u, v = _unit(a["azimuth_deg"], a["elevation_deg"]), _unit(b["azimuth_deg"], b["elevation_deg"])
    return math.degrees(math.acos(max(-1.0, min(1.0, float(u @ v)))))


def _align(live: list[dict], ref: list[dict], block_s: float = 0.1, max_lead_s: float = 1.0):
    """Pair live estimates with the file's by time, for the leading offset (whole JACK periods) that fits best.

    The live stream may start with silence before the feeder plays; its
    time_s then runs ahead of the file's by that offset. Returns (offset_s,
    pairs, mean angle in degrees).
    """
    ref_ok = [r for r in ref if r["status"] == "ok"]
    live_ok = [e for e in live if e["status"] == "ok"]
    best = None
    for k in range(int(max_lead_s * FS / PERIOD) + 1):
        off = k * PERIOD / FS
        pairs = []
        for e in live_ok:
            t = e["time_s"] - off
            r = min(ref_ok, key=lambda r: abs(r["time_s"] - t))
            if abs(r["time_s"] - t) <= block_s / 2 + 1e-9:
                pairs.append((e, r))
        if len(pairs) < 0.9 * len(ref_ok):
            continue
        err = float(np.mean([_angle_deg(e, r) for e, r in pairs]))
        if best is None or err < best[2]:
            best = (off, pairs, err)
    assert best is not None, f"no offset pairs the live estimates with the file's: {len(live_ok)} live, " \
                             f"{len(ref_ok)} file estimates located"
    return best


def _listen_cmd(*extra: str) -> list[str]:
    return ["tetraloc", "listen", "--array", ARRAY, "--speed-m-s", str(C), "--mode", "continuous", *extra]


# -- tests -------------------------------------------------------------------------------
def test_live_estimate_dict_has_overflows_and_latency():
    from tetraloc.pipelines.stream import LiveEstimate

    d = LiveEstimate(time_s=0.05, status="ok", overflows=3, latency_s=0.004).to_dict()
    assert d["overflows"] == 3 and d["latency_s"] == 0.004
    assert {"time_s", "azimuth_deg", "elevation_deg", "quality", "status"} <= set(d)


def test_devices_lists_inputs_with_channels_and_rates(jack, two_ch):
    r = subprocess.run(["tetraloc", "devices", "--json"], env=jack["env"], capture_output=True, text=True,
                       timeout=LISTEN_TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    devs = {d["name"]: d for d in map(json.loads, r.stdout.splitlines())}
    assert devs[FEEDER]["max_input_channels"] == 4, devs
    assert devs[TWO_CH]["max_input_channels"] == 2, devs
    assert devs[FEEDER]["rates_hz"] == [FS] and devs[FEEDER]["default_samplerate_hz"] == FS
    table = subprocess.run(["tetraloc", "devices"], env=jack["env"], capture_output=True, text=True,
                           timeout=LISTEN_TIMEOUT_S)
    assert table.returncode == 0 and FEEDER in table.stdout and "fewer than 4 inputs" in table.stdout


def test_listen_cli_matches_locate(jack, capture, locate_ref):
    """``tetraloc listen --json`` on the capture played through JACK = ``tetraloc locate`` on the file."""
    for _attempt in range(3):  # a machine loaded by other work can make JACK report an overflow
        jack["feeder"].play(capture["x"])
        r = subprocess.run(_listen_cmd("--device", FEEDER, "--duration", str(CAPTURE_S + 0.5), "--json"),
                           env=jack["env"], capture_output=True, text=True, timeout=LISTEN_TIMEOUT_S)
        assert r.returncode == 0, r.stderr
        assert jack["feeder"].done.is_set(), "the feeder did not play the whole capture"
        live = [json.loads(line) for line in r.stdout.splitlines()]
        if all(e["overflows"] == 0 for e in live):
            break
    off, pairs, err = _align(live, locate_ref)
    print(f"listen vs locate: {len(pairs)} pairs, leading offset {off:.4f} s, mean angle {err:.2e} deg, "
          f"latency median {np.median([e['latency_s'] for e in live]):.4f} s")
    assert err <= MEAN_TOL_DEG, f"mean angle between listen and locate {err:.4f} deg > {MEAN_TOL_DEG}"
    assert all(e["overflows"] == 0 for e in live), [e["overflows"] for e in live]
    assert all(e["latency_s"] is not None and e["latency_s"] >= 0 for e in live)
    assert "0 overflow(s)" in r.stderr


def test_api_iterator_identical_samples_identical_estimates(jack, capture, locate_ref):
    """The API receives the capture bit-exactly, and its estimates equal the core's on those samples."""
    from tetraloc.pipelines.locate import BlockCore
    from tetraloc.pipelines.stream import LiveStream

    x = capture["x"]
    for _attempt in range(3):  # a machine loaded by other work can make JACK report an overflow
        blocks: list[tuple[int, np.ndarray]] = []
        jack["feeder"].play(x)
        with LiveStream(_opts(), FEEDER, duration_s=CAPTURE_S + 0.5,
                        on_block=lambda b, i, blocks=blocks: blocks.append((i, b.copy()))) as s:
            live = list(s)
            stats = s.stats
        if stats["overflows"] == 0:
            break
    rec = np.concatenate([b for _, b in blocks])
    assert [i for i, _ in blocks] == list(np.cumsum([0] + [len(b) for _, b in blocks[:-1]]))
    assert rec.shape[0] == int(round((CAPTURE_S + 0.5) * FS))
    lead = int(np.argmax(np.any(rec != 0, axis=1)))
    assert np.array_equal(rec[lead:lead + len(x)], x), "samples through JACK differ from the capture"
    assert not np.any(rec[:lead]) and not np.any(rec[lead + len(x):])
    # identical samples -> identical estimates, whatever the chunking (here 4800-frame pieces)
    core = BlockCore(_opts(), FS, 4, "continuous")
    ref = [e for k in range(0, len(rec), 4800) for e in core.feed(rec[k:k + 4800])] + core.flush()
    got = [{k: v for k, v in e.to_dict().items() if k not in ("overflows", "latency_s")} for e in live]
    assert got == [e.to_dict() for e in ref]
    assert stats["overflows"] == 0 and all(e.overflows == 0 for e in live), stats
    # and the same directions as `tetraloc locate` on the file
    off, pairs, err = _align([e.to_dict() for e in live], locate_ref)
    assert abs(off - lead / FS) < 1e-9, (off, lead)
    print(f"API vs locate: leading silence {lead} frames, mean angle {err:.2e} deg over {len(pairs)}")
    assert err <= MEAN_TOL_DEG


def test_api_callback_option_and_auto_mode(jack, capture, locate_ref):
    """``on_estimate`` + ``wait()``; ``auto`` decides from the first 2 s, then the same estimates come."""
    from tetraloc.pipelines.stream import LiveStream

    for _attempt in range(3):  # a machine loaded by other work can make JACK report an overflow
        got: list = []
        jack["feeder"].play(capture["x"])
        s = LiveStream(_opts(mode="auto"), FEEDER, duration_s=CAPTURE_S + 0.3, on_estimate=got.append)
        with s:
            assert s.wait(timeout_s=LISTEN_TIMEOUT_S)
            with pytest.raises(Exception, match="on_estimate"):
                next(iter(s))
        if s.stats["overflows"] == 0:
            break
    off, pairs, err = _align([e.to_dict() for e in got], locate_ref)
    assert err <= MEAN_TOL_DEG and s.stats["overflows"] == 0 and s.mode == "continuous"
    assert s.stats["estimates"] == len(got) == 23  # 2.3 s in 0.1 s blocks


def test_slow_consumer_counts_dropped_blocks_and_goes_on(jack, capture):
    """A reader that stalls: the worker waits, the callback drops blocks (counted), the stream survives."""
    from tetraloc.pipelines.stream import LiveStream

    jack["feeder"].play(capture["x"], loop=True)
    live = []
    try:
        with LiveStream(_opts(), FEEDER, duration_s=3.0, queue_blocks=4, estimate_queue=1) as s:
            for e in s:
                live.append(e)
                if len(live) == 3:
                    time.sleep(0.6)  # about 28 blocks of audio arrive meanwhile; the queue holds 4
    finally:
        jack["feeder"].stop_playing()
    st = s.stats
    print(f"slow consumer: {st}")
    assert st["dropped_blocks"] > 0 and st["overflows"] >= st["dropped_blocks"], st
    assert live[-1].overflows == st["overflows"] and live[0].overflows == 0
    lost = [e for e in live if "dropped_samples" in e.flags]
    assert lost and all(e.status == "bad_block" and "lost" in e.reason for e in lost)
    # the time base kept running through the gap: 3 s of 0.1 s blocks, every one accounted for
    assert [round(e.time_s, 4) for e in live] == [round(0.05 + 0.1 * k, 4) for k in range(30)]
    after = [e for e in live if e.time_s > lost[-1].time_s]
    assert after and all(e.status == "ok" for e in after[1:]), [(e.time_s, e.status) for e in after]


def test_slow_audio_callback_counts_input_overflow(jack, capture):
    """PortAudio's ``input_overflow`` (a late callback: 80 ms once) is counted and the stream goes on."""
    from tetraloc.pipelines.stream import LiveStream

    class LateOnce(LiveStream):
        slept = False

        def _audio_callback(self, indata, frames, time_info, status):
            if self._callbacks == 20 and not self.slept:
                self.slept = True
                time.sleep(0.08)
            super()._audio_callback(indata, frames, time_info, status)

    jack["feeder"].play(capture["x"], loop=True)
    try:
        with LateOnce(_opts(), FEEDER, duration_s=2.0) as s:
            live = list(s)
    finally:
        jack["feeder"].stop_playing()
    st = s.stats
    print(f"late callback: {st}")
    assert st["input_overflows"] >= 1 and live[-1].overflows >= 1, st
    assert len(live) == 20 and sum(e.status == "ok" for e in live) >= 18


def test_device_errors_name_what_the_device_has(jack, two_ch):
    from tetraloc.pipelines.stream import StreamError, find_input_device

    with pytest.raises(StreamError, match=r"has 2 input channel\(s\); the array needs 4"):
        find_input_device(TWO_CH, 4)
    with pytest.raises(StreamError, match=r"cannot record 4 channels at 44100 Hz.*default rate is 48000 Hz, "
                                          r"rates it can do: 48000"):
        find_input_device(FEEDER, 4, 44100)
    with pytest.raises(StreamError, match=rf"no input device 'no such card'; input devices: .*{FEEDER}"):
        find_input_device("no such card", 4)
    d, fs = find_input_device(FEEDER, 4)
    assert d.name == FEEDER and fs == FS
    assert find_input_device(d.index, 4)[0] == d and find_input_device(str(d.index), 4)[0] == d
    r = subprocess.run(_listen_cmd("--device", TWO_CH, "--duration", "1"), env=jack["env"],
                       capture_output=True, text=True, timeout=LISTEN_TIMEOUT_S)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("tetraloc: error: input device") and \
        "has 2 input channel(s)" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_live_display_on_a_terminal_and_ctrl_c(jack, capture):
    """On a terminal: one line rewritten in place with bearing, elevation, quality; Ctrl-C ends it cleanly."""
    import pty
    import select

    jack["feeder"].play(capture["x"], loop=True)
    master, slave = pty.openpty()
    # Ctrl-C's default action in the child even where this run inherited SIGINT ignored (a shell's
    # background job ignores it, and Python then installs no KeyboardInterrupt handler)
    p = subprocess.Popen(_listen_cmd("--device", FEEDER), env=jack["env"], stdout=slave, stderr=subprocess.PIPE,
                         stdin=subprocess.DEVNULL, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    os.close(slave)
    shown = b""
    try:
        end = time.monotonic() + LISTEN_TIMEOUT_S
        while shown.count(b"\r\x1b[K") < 3 and time.monotonic() < end and p.poll() is None:
            if select.select([master], [], [], 0.5)[0]:
                shown += os.read(master, 4096)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=KILL_TIMEOUT_S)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        os.close(master)
        jack["feeder"].stop_playing()
    text = shown.decode(errors="replace")
    assert text.count("\r\x1b[K") >= 3 and "\n" not in text.split("\r\x1b[K", 1)[1], text
    last = text.split("\r\x1b[K")[3]
    assert re.search(r"bearing +\d+\.\d deg +elevation [+-]\d+\.\d deg +quality \d\.\d\d", last), text
    assert p.returncode == 130, err
    assert "stopped by Ctrl-C" in err and "Traceback" not in err, err


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_server_killed_mid_stream_ends_with_error(capture, sig):
    """Own server, a feeder process and ``tetraloc listen``; the server dies: a clear error in bounded time."""
    why = jack_rig.jack_missing()
    if why:
        pytest.fail(why)
    srv = jack_rig.JackServer(rate_hz=FS, period=PERIOD, name="tetraloc-test-kill").start()
    env = srv.env()
    feeder = listen = None
    try:
        feeder = subprocess.Popen([sys.executable, jack_rig.__file__, "feed", capture["npy"], "--name", FEEDER,
                                   "--loop"], env=env, stdout=subprocess.PIPE, text=True)
        assert feeder.stdout.readline().startswith("ready"), "the feeder did not start"
        listen = subprocess.Popen(_listen_cmd("--device", FEEDER, "--json"), env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        for _ in range(3):
            line = listen.stdout.readline()
            assert line, listen.stderr.read()
            assert json.loads(line)["status"] in ("ok", "no_source")
        t0 = time.monotonic()
        srv.kill(sig)
        out, err = listen.communicate(timeout=KILL_TIMEOUT_S)
        took = time.monotonic() - t0
    finally:
        for p in (listen, feeder):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        srv.stop()
    print(f"server killed ({signal.Signals(sig).name}): listen ended after {took:.2f} s: {err.splitlines()[-1]}")
    assert listen.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert re.match(rf"tetraloc: error: input device \d+ '{FEEDER}' stopped delivering samples", last), err
    assert "Traceback" not in err


def test_stop_from_another_thread_flushes(jack, capture):
    """``stop()`` while iterating ends the iteration after the last complete block (and the flush)."""
    from tetraloc.pipelines.stream import LiveStream

    jack["feeder"].play(capture["x"])
    s = LiveStream(_opts(), FEEDER)
    with s:
        threading.Timer(1.0, s.stop).start()
        live = list(s)
    assert s.error is None and 5 <= len(live) <= 20
    assert [round(e.time_s, 4) for e in live[:-1]] == [round(0.05 + 0.1 * k, 4) for k in range(len(live) - 1)]


def test_missing_jack_fails_with_the_install_command(monkeypatch):
    """Without jackd the stream tests fail with the fix (pytest.fail in the fixtures), never skip."""
    monkeypatch.setenv("PATH", "/nonexistent")
    why = jack_rig.jack_missing()
    assert why and "jackd" in why and "apt-get install" in why and "jackd2" in why, why


def test_watchdog_ends_a_silent_stream_without_a_device():
    """A stream that stays 'active' but delivers nothing (a stuck driver) ends with DeviceLostError."""
    from tetraloc.pipelines.stream import DeviceLostError, InputDevice, LiveStream

    class Stuck:  # what PortAudio shows of a stream whose callbacks stopped
        active = True

    s = LiveStream(_opts(), "stuck", watchdog_s=0.5)
    s.fs_hz, s.device_info = float(FS), InputDevice(7, "stuck card", "test", 4, float(FS), (FS,))
    s._stream = Stuck()
    s._callbacks = 1  # it had started
    s._last_cb = time.monotonic()
    s._worker = threading.Thread(target=s._work, daemon=True)
    s._worker.start()
    with pytest.raises(DeviceLostError, match=r"input device 7 'stuck card' stopped delivering samples "
                                              r"\(no samples for 0\.\d s\)"):
        next(iter(s))
    assert s._abandoned  # PortAudio's stop/close are not called on it


@pytest.fixture(scope="module")
def room_capture(tmp_path_factory):
    """A speech-like source 2 m away in a reverberant room (RT60 0.6 s), benchmarks/rooms.py, seeded."""
    import soundfile as sf

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    import rooms

    sc = rooms.scene(21, 0.6, 0.1, 2.0, "speechlike", duration_s=CAPTURE_S)
    x = sc.x.astype(np.float32)
    d = tmp_path_factory.mktemp("room")
    return {"x": x, "dir": d, "sf": sf, "drr_db": sc.drr_db}


def _same_rows(a: list[dict], b: list[dict]) -> bool:
    """The same estimates: equal rows, numbers to round-off (the solver batches rows as they come)."""
    def same(x, y):
        if isinstance(x, float) and isinstance(y, float):
            return math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12)
        if isinstance(x, dict) and isinstance(y, dict):
            return x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
        if isinstance(x, list) and isinstance(y, list):
            return len(x) == len(y) and all(same(u, v) for u, v in zip(x, y, strict=True))
        return x == y
    return same(a, b)


def test_listen_on_a_reverberant_capture_equals_locate(jack, room_capture):
    """``tetraloc listen`` on a room capture played through JACK gives exactly the estimates of
    ``tetraloc locate`` on the file with the same leading silence (the stream's blocks start when
    it opens, the feeder a whole number of JACK periods later)."""
    from tetraloc import solver
    from tetraloc.pipelines.locate import BlockCore, LocateOptions

    x = room_capture["x"]
    for _attempt in range(3):  # a machine loaded by other work can make JACK report an overflow
        jack["feeder"].play(x)
        r = subprocess.run(_listen_cmd("--device", FEEDER, "--duration", str(CAPTURE_S + 0.5), "--json"),
                           env=jack["env"], capture_output=True, text=True, timeout=LISTEN_TIMEOUT_S)
        assert r.returncode == 0, r.stderr
        live = [json.loads(line) for line in r.stdout.splitlines()]
        if all(e["overflows"] == 0 for e in live):
            break
    assert jack["feeder"].done.is_set()
    live_rows = [{k: v for k, v in e.items() if k not in ("overflows", "latency_s")} for e in live]
    n_live = int(round((CAPTURE_S + 0.5) * FS))
    # the leading silence: the whole number of periods whose padded capture gives these estimates
    opts = LocateOptions(solver.load_array(ARRAY), C, mode="continuous")
    lead = None
    for k in range(int(1.0 * FS / PERIOD) + 1):
        padded = np.zeros((n_live, 4), np.float32)
        padded[k * PERIOD:k * PERIOD + len(x)] = x[:n_live - k * PERIOD]
        core = BlockCore(opts, FS, 4, "continuous")
        if _same_rows([e.to_dict() for e in core.feed(padded) + core.flush()], live_rows):
            lead = k * PERIOD
            break
    assert lead is not None, "no leading silence makes the file's estimates equal the live ones"
    padded = np.zeros((n_live, 4), np.float32)
    padded[lead:lead + len(x)] = x[:n_live - lead]
    wav = room_capture["dir"] / "room.wav"
    room_capture["sf"].write(wav, padded, FS, subtype="FLOAT")
    f = subprocess.run(["tetraloc", "locate", str(wav), "--array", ARRAY, "--speed-m-s", str(C), "--mode",
                        "continuous", "--json", "--no-progress"], capture_output=True, text=True,
                       timeout=LISTEN_TIMEOUT_S)
    assert f.returncode == 0, f.stderr
    assert _same_rows([json.loads(line) for line in f.stdout.splitlines()], live_rows)
    ok = [e for e in live_rows if e["status"] == "ok"]
    print(f"room DRR {room_capture['drr_db']:.1f} dB: lead {lead} frames, {len(ok)} of {len(live_rows)} "
          "live blocks located, identical to locate")
    assert len(ok) >= 10
