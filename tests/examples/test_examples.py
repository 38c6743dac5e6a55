"""The runnable examples run and do what they say."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_closed_loop_example_tracks_the_lemniscate():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "closed_loop.py"), "--duration", "20"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    m = re.search(r"rmse ([\d.]+) m, tail ([\d.]+) m, max\|u\| ([\d.]+), fallbacks (\d+)", out)
    assert m, out
    rmse, tail, umax, fallbacks = float(m[1]), float(m[2]), float(m[3]), int(m[4])
    # the gust blows at 10-13 s; the tail (last 25 %: 15-20 s) is after it
    assert tail < 0.02 and rmse < 0.1  # back on the path despite the gain error and the gust
    assert umax <= 1.0 and fallbacks == 0
