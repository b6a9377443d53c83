"""On a terminal the progress bar (stderr) and the table rows (stdout) never share a line."""

from __future__ import annotations

import fcntl
import os
import re
import select
import struct
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("tqdm")


def _screen(raw: str) -> list[str]:
    """What a terminal shows: carriage returns overwrite from column 0, ANSI sequences dropped."""
    raw = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", raw)
    lines, cur, col = [], [], 0
    for ch in raw:
        if ch == "\n":
            lines.append("".join(cur).rstrip())
            cur, col = [], 0
        elif ch == "\r":
            col = 0
        else:
            if col < len(cur):
                cur[col] = ch
            else:
                cur.append(ch)
            col += 1
    lines.append("".join(cur).rstrip())
    return lines


def test_bar_and_rows_keep_apart_on_a_pty(tmp_path):
    x, fs = sf.read(ROOT / "data" / "noise_air.flac", dtype="float64")
    long = tmp_path / "long.flac"
    sf.write(long, np.tile(x, (4, 1)), fs, subtype="PCM_16")  # 4 s: several reads, several bar updates
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))  # a 160-column terminal
    env = {**os.environ, "COLUMNS": "160"}
    proc = subprocess.Popen(
        [sys.executable, "-P", "-m", "tetraloc.pipelines", "locate", str(long), "--array", "tetra:0.1",
         "--speed-m-s", "343"], stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=env)
    os.close(slave)
    chunks = []
    while True:
        r, _, _ = select.select([master], [], [], 60)
        if not r:
            break
        try:
            data = os.read(master, 65536)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=60) == 0
    raw = b"".join(chunks).decode("utf-8", "replace")
    assert "locating" in raw and "s of audio" in raw, raw  # the bar was shown, counting seconds
    screen = _screen(raw)
    rows = [ln for ln in screen if re.match(r"^\s+\d+\.\d{4}\s", ln)]
    assert len(rows) == 40, screen
    for ln in screen:
        assert not ("locating" in ln and re.search(r"\d+\.\d{4}\s+\d", ln)), ln
    assert any(ln.startswith("continuous mode, 4.00 s") for ln in screen), screen
