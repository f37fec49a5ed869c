"""`hrm bench diagnose`: the time of a messy recording's diagnosis, and where it goes."""

from __future__ import annotations

import re
import subprocess
import sys

LAYER = "system"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

STAGES = ("nominal replay", "outliers, noise, held-out blocks", "search",
          "full replays of the accepted models", "location and verdict", "report")


def test_bench_diagnose_prints_the_elapsed_time_and_its_stages() -> None:
    out = subprocess.run([sys.executable, "-m", "clients.cli", "bench", "diagnose", "--samples", "300"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    total = float(re.match(r"diagnosed 300 samples in ([0-9.]+) s", lines[0]).group(1))
    rows = [re.match(r"\s*([0-9.]+) s\s+([0-9]+) %  (.+)$", line) for line in lines[1:]]
    assert all(rows), out.stdout
    names = [m.group(3) for m in rows]
    assert all(s in names for s in STAGES), names
    seconds = sum(float(m.group(1)) for m in rows)
    assert abs(seconds - total) <= 0.05 * len(rows) + 0.01 * total  # the stages make up the whole
    assert abs(sum(int(m.group(2)) for m in rows) - 100) <= len(rows)
