"""tools/jack_feed.py plays a capture into a JACK dummy server, and `tetraloc listen` hears it
(the README's recipe for trying listen without hardware)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from jack_rig import JackServer, jack_missing

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(jack_missing() is not None, reason=str(jack_missing()))


def test_listen_hears_the_fed_capture():
    with JackServer(name="tetraloc-cli-tools").start() as srv:
        env = srv.env()
        feed = subprocess.Popen([sys.executable, str(ROOT / "tools" / "jack_feed.py"), str(ROOT / "data" /
                                 "noise_air.flac"), "--name", "fake_array", "--loop"],
                                env=env, stderr=subprocess.PIPE, text=True)
        try:
            assert "ready" in feed.stderr.readline()
            time.sleep(0.3)
            r = subprocess.run([sys.executable, "-P", "-m", "tetraloc.pipelines", "listen", "--device", "fake_array",
                                "--array", "tetra:0.1", "--speed-m-s", "343", "--mode", "continuous",
                                "--duration-s", "0.5", "--format", "jsonl"],
                               env=env, capture_output=True, text=True, timeout=120)
        finally:
            feed.terminate()
            feed.wait(timeout=10)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(ln) for ln in r.stdout.splitlines()]
    ok = [d for d in recs if d["status"] == "ok"]
    assert len(ok) >= 3
    for d in ok:  # the capture's truth: azimuth 40, elevation 15 degrees
        assert abs(d["azimuth_deg"] - 40.0) < 0.5 and abs(d["elevation_deg"] - 15.0) < 0.5
