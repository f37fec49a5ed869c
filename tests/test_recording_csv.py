"""SPEC §6 recordings: write, read back, and refuse files that are not recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clients.recording import read_recording, write_recording


def test_round_trip_with_optional_columns(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 7
    t, L, F, tip = np.arange(n) * 0.01, rng.random((n, 4)), rng.random((n, 3)), rng.random((n, 3))
    T, m = rng.random((n, 4)), rng.random((n, 10, 3))
    path = write_recording(tmp_path / "r.csv", t, L, F, tip, T, m, {"est_tip_x": rng.random(n)})
    r = read_recording(path)
    assert len(r) == n
    for a, b in ((r.t, t), (r.L, L), (r.F, F), (r.tip, tip), (r.T, T), (r.markers, m)):
        np.testing.assert_array_equal(a, b)  # full precision
    assert set(r.extra) == {"est_tip_x"}
    header = path.read_text().splitlines()[0].split(",")
    assert header[:11] == ["t", "L_0", "L_1", "L_2", "L_3", "F_x", "F_y", "F_z",
                           "tip_x", "tip_y", "tip_z"]
    assert "m10_z" in header and "T_3" in header


def test_minimal_recording_has_no_optional_parts(tmp_path: Path) -> None:
    path = write_recording(tmp_path / "m.csv", [0.0, 1.0], np.zeros((2, 4)), np.zeros((2, 3)),
                           np.zeros((2, 3)))
    r = read_recording(path)
    assert r.T is None and r.markers is None and r.extra == {}


@pytest.mark.parametrize(("text", "words"), [
    ("", "empty"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y\n", "missing required column(s) tip_z"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y,tip_z\n1,0,0,0,0,0,0,0,0,0,0\n"
     "0,0,0,0,0,0,0,0,0,0,0\n", "increasing"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y,tip_z,m1_x\n0,0,0,0,0,0,0,0,0,0,0,0\n",
     "marker columns"),
])
def test_bad_files_are_refused(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"bad\.csv") as info:
        read_recording(path)
    assert words in str(info.value)
