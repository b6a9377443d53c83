"""A real JACK server with the dummy driver, and a client that plays known samples into it.

Used by the streaming tests (see docs/audio-server.md). No sound card
is needed: ``jackd -d dummy`` runs the graph on a timer, and :class:`Feeder`
is a JACK client with output ports that plays a given float32 array,
bit-exact, from the first cycle in which all its ports are connected.
PortAudio lists the feeder as an input device named after the client.

Each server gets its own name (``JACK_DEFAULT_SERVER``), so that tests never
touch another server on the machine, and only the PID this module started is
ever stopped.

Run as a script, it is a feeder in its own process (for the tests that kill
the server, so that the test process holds no client of a dying server)::

    python tests/jack_rig.py feed CAPTURE.npy --name CLIENT [--loop]
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

__all__ = ["JackServer", "Feeder", "INSTALL_HINT", "jack_missing"]

INSTALL_HINT = (
    "the streaming tests need a JACK server: install it with "
    "`DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends jackd2 libportaudio2 "
    "libsndfile1 jack-tools` and `pip install sounddevice JACK-Client` (.ci/run does this)"
)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def jack_missing() -> str | None:
    """What is missing to run a server here (a message with the fix), or None."""
    missing = [p for p in ("jackd", "jack_wait") if shutil.which(p) is None]
    try:
        import jack  # noqa: F401
    except (ImportError, OSError):
        missing.append("the Python module jack (JACK-Client)")
    if missing:
        return f"{', '.join(missing)} not found; {INSTALL_HINT}"
    return None


class JackServer:
    """``jackd --no-realtime -d dummy`` in a session of its own, stopped by its PID.

    Parameters
    ----------
    rate_hz : int
        Sampling rate of the server.
    period : int
        Frames per JACK cycle.
    name : str
        Server name. JACK keeps at most 8 servers in its shared registry and
        reclaims the entry of a dead server only when a server of the same
        name starts, so the tests use a few fixed names (a server killed with
        SIGKILL would otherwise leave its entry for good). A name in use by a
        running server (another test run) is skipped for ``name-2``, ``name-3``...
    """

    def __init__(self, rate_hz: int = 48000, period: int = 1024, name: str = "tetraloc-test"):
        self.rate_hz = int(rate_hz)
        self.period = int(period)
        self.base_name = name
        self.name = name
        self.proc: subprocess.Popen | None = None
        self.log_path = ""

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def env(self, base: dict | None = None) -> dict:
        """An environment whose JACK clients (and PortAudio) connect to this server."""
        e = dict(os.environ if base is None else base)
        e["JACK_DEFAULT_SERVER"] = self.name
        e["JACK_NO_AUDIO_RESERVATION"] = "1"
        e["JACK_NO_START_SERVER"] = "1"
        return e

    def start(self, timeout_s: float = 15.0, tries: int = 4) -> JackServer:
        why = jack_missing()
        if why:
            raise RuntimeError(why)
        for k in range(tries):
            self.name = self.base_name if k == 0 else f"{self.base_name}-{k + 1}"
            if self._running():  # another run's server: leave it alone
                continue
            if self._start(timeout_s):
                return self
            if "already active" not in self.log():
                break
        raise RuntimeError(f"jackd did not come up within {timeout_s:g} s: {self.log()[-2000:]}")

    def _running(self) -> bool:
        r = subprocess.run(["jack_wait", "-c"], env=self.env(), capture_output=True, text=True, timeout=10)
        return "not running" not in r.stdout

    def _start(self, timeout_s: float) -> bool:
        self.log_path = os.path.join(tempfile.gettempdir(), f"{self.name}.log")
        cmd = ["jackd", "-n", self.name, "--no-realtime", "-d", "dummy",
               "-r", str(self.rate_hz), "-p", str(self.period), "-C", "4", "-P", "4"]
        with open(self.log_path, "wb") as log:
            # a session of its own (setsid): Ctrl-C on the test's terminal does not reach it
            # before the fixture stops it; and it gets SIGTERM if the test process dies
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env=self.env(), start_new_session=True, preexec_fn=_die_with_parent)
        r = subprocess.run(["jack_wait", "-w", "-t", str(int(timeout_s))], env=self.env(),
                           capture_output=True, text=True, timeout=timeout_s + 5)
        if r.returncode == 0 and self.proc.poll() is None:
            return True
        self.stop()
        return False

    def log(self) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                return f.read()
        except OSError:
            return ""

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the server this object started (and nothing else)."""
        if self.proc and self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout_s)
        self.proc = None

    def __enter__(self) -> JackServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class Feeder:
    """A JACK client with ``n_ports`` output ports that plays armed samples.

    :meth:`play` arms an array (frames, n_ports); playing starts at the first
    cycle in which every port is connected and goes on until the array ends
    (zeros before and after). ``loop=True`` repeats it until :meth:`stop_playing`.

    The client must be created in an environment pointing at the server (see
    :meth:`JackServer.env`); ``server`` names it explicitly.
    """

    def __init__(self, name: str = "tetraloc_feeder", n_ports: int = 4, server: str | None = None):
        import jack

        self.client = jack.Client(name, no_start_server=True, servername=server)
        self.name = self.client.name
        self.ports = [self.client.outports.register(f"out_{k + 1}") for k in range(n_ports)]
        self._data: np.ndarray | None = None
        self._pos = 0
        self._loop = False
        self.started = threading.Event()
        self.done = threading.Event()
        self.start_frame: int | None = None  # JACK frame time of the first played sample
        self.cycles_played = 0
        self.client.set_process_callback(self._process)
        self.client.activate()

    def play(self, data: np.ndarray, loop: bool = False) -> None:
        data = np.ascontiguousarray(data, dtype=np.float32)
        if data.ndim != 2 or data.shape[1] != len(self.ports):
            raise ValueError(f"need (frames, {len(self.ports)}) samples; got {data.shape}")
        self.started.clear()
        self.done.clear()
        self._pos = 0
        self._loop = loop
        self.start_frame = None
        self._data = data

    def stop_playing(self) -> None:
        self._data = None
        self.done.set()

    def _process(self, frames: int) -> None:
        bufs = [p.get_array() for p in self.ports]
        data = self._data
        if data is None or self.done.is_set():
            for b in bufs:
                b.fill(0.0)
            return
        if not self.started.is_set():
            if not all(p.number_of_connections > 0 for p in self.ports):
                for b in bufs:
                    b.fill(0.0)
                return
            self.start_frame = self.client.last_frame_time
            self.started.set()
        n = min(frames, data.shape[0] - self._pos)
        for k, b in enumerate(bufs):
            b[:n] = data[self._pos:self._pos + n, k]
            b[n:] = 0.0
        self._pos += n
        self.cycles_played += 1
        if self._pos >= data.shape[0]:
            if self._loop:
                self._pos = 0
            else:
                self.done.set()

    def close(self) -> None:
        try:
            self.client.deactivate()
        finally:
            self.client.close()

    def __enter__(self) -> Feeder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FeederProcess:
    """A :class:`Feeder` in a process of its own, driven through its stdin (stopped by its PID).

    A feeder in the test process would run its JACK callback under the test
    process's GIL: a busy test thread makes it late, JACK reports an xrun and
    PortAudio flags ``input_overflow`` on the stream under test. In its own
    process it is never held up by the code under test.

    Same interface as :class:`Feeder`: :meth:`play`, :meth:`stop_playing`,
    ``done`` (an Event), ``name``.
    """

    def __init__(self, name: str, n_ports: int, env: dict, workdir: str):
        self.name = name
        self.n_ports = n_ports
        self.workdir = workdir
        self.done = threading.Event()
        self.started = threading.Event()
        self._ack = threading.Event()
        self._files: dict[int, str] = {}
        self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "serve", "--name", name,
                                      "--ports", str(n_ports)], env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            self.close()
            raise RuntimeError(f"feeder {name!r} did not start: {line!r}")
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        for line in self.proc.stdout:
            word = line.strip()
            if word == "started":
                self.started.set()
            elif word == "done":
                self.done.set()
            elif word == "ok":
                self.done.clear()
                self._ack.set()

    def play(self, data: np.ndarray, loop: bool = False) -> None:
        key = id(data)
        if key not in self._files:
            path = os.path.join(self.workdir, f"{self.name}-{len(self._files)}.npy")
            np.save(path, np.ascontiguousarray(data, dtype=np.float32))
            self._files[key] = path
        self.started.clear()
        self._send(f"play {'loop' if loop else 'once'} {self._files[key]}")

    def stop_playing(self) -> None:
        self._send("stop")

    def _send(self, cmd: str, timeout_s: float = 10.0) -> None:
        """Send a command and wait until the feeder process has applied it."""
        self._ack.clear()
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        if not self._ack.wait(timeout_s):
            raise RuntimeError(f"feeder {self.name!r} did not take {cmd.split()[0]!r} within {timeout_s:g} s")

    def close(self, timeout_s: float = 5.0) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout_s)


def _main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(description="a JACK feeder client in its own process")
    sub = p.add_subparsers(dest="cmd", required=True)
    f1 = sub.add_parser("feed", help="play a (frames, ports) .npy array (once or looped) until killed")
    f1.add_argument("capture")
    f1.add_argument("--name", default="tetraloc_feeder")
    f1.add_argument("--loop", action="store_true")
    f2 = sub.add_parser("serve", help="take 'play once|loop FILE.npy' and 'stop' lines on stdin")
    f2.add_argument("--name", default="tetraloc_feeder")
    f2.add_argument("--ports", type=int, default=4)
    a = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))  # stopped by its PID
    if a.cmd == "feed":
        data = np.load(a.capture)
        f = Feeder(a.name, n_ports=data.shape[1])
        f.play(data, loop=a.loop)
        print(f"ready {f.name}", flush=True)
        while True:
            time.sleep(0.2)
            if f.done.is_set() and not a.loop:
                print("done", flush=True)
                f.done.clear()
    f = Feeder(a.name, n_ports=a.ports)
    print(f"ready {f.name}", flush=True)

    def report():
        while True:
            f.started.wait()
            print("started", flush=True)
            f.done.wait()
            f.started.clear()
            print("done", flush=True)

    threading.Thread(target=report, daemon=True).start()
    for line in sys.stdin:
        words = line.split()
        if words[:1] == ["play"]:
            f.play(np.load(words[2]), loop=words[1] == "loop")
        elif words[:1] == ["stop"]:
            f.stop_playing()
            time.sleep(0.05)  # let the "done" of this play go out before the ack
        print("ok", flush=True)
    os._exit(0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main(sys.argv[1:]))
