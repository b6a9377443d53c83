"""Play a capture file into a running JACK server as a four-output client, for ``tetraloc listen``.

No sound card is needed: with ``jackd -d dummy`` running, this client shows up in
``tetraloc devices`` under its name, and ``tetraloc listen --device NAME`` connects to
it and receives the file's samples unchanged (float32). Playing starts once all
outputs are connected; ``--loop`` repeats the file until the client is stopped
(Ctrl-C or SIGTERM). Needs ``pip install JACK-Client soundfile``; see README.md,
"Trying listen without hardware".

    python tools/jack_feed.py data/noise_air.flac --name tetra_array --loop
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("capture", help="sound file with one channel per output (WAV, FLAC, ...)")
    p.add_argument("--name", default="tetra_array", help="JACK client name = the device name (default tetra_array)")
    p.add_argument("--loop", action="store_true", help="repeat the file until stopped")
    a = p.parse_args(argv)

    import jack
    import soundfile as sf

    data, fs = sf.read(a.capture, dtype="float32", always_2d=True)
    client = jack.Client(a.name, no_start_server=True)
    if client.samplerate != fs:
        print(f"jack_feed: error: {a.capture} is at {fs:g} Hz but the JACK server runs at {client.samplerate} Hz; "
              f"start jackd with -r {fs:g}", file=sys.stderr)
        client.close()
        return 2
    ports = [client.outports.register(f"out_{k + 1}") for k in range(data.shape[1])]
    state = {"pos": 0, "started": False}
    done = threading.Event()

    @client.set_process_callback
    def process(frames: int) -> None:
        bufs = [q.get_array() for q in ports]
        if not state["started"] and not all(q.number_of_connections > 0 for q in ports):
            for b in bufs:
                b.fill(0.0)
            return
        state["started"] = True
        pos = state["pos"]
        n = min(frames, data.shape[0] - pos)
        for k, b in enumerate(bufs):
            b[:n] = data[pos:pos + n, k]
            b[n:] = 0.0
        state["pos"] = pos + n
        if state["pos"] >= data.shape[0]:
            if a.loop:
                state["pos"] = 0
            else:
                done.set()

    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with client:
        print(f"jack_feed: {a.name!r} ready: {data.shape[1]} outputs, {data.shape[0] / fs:.2f} s at {fs:g} Hz"
              + (", looped" if a.loop else ""), file=sys.stderr, flush=True)
        try:
            while not done.wait(0.1):
                pass
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
