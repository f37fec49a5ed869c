"""SPEC §6 recordings: write, read back, and refuse files that are not recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clients.recording import read_recording, write_recording

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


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
     "0,0,0,0,0,0,0,0,0,0,0\n2,0,0,0,0,0,0,0,0,0,abc\n", "data row 2 (line 4), column tip_z: 'abc'"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y,tip_z\n0,0,0,0,0,0,0,0,0,0,inf\n",
     "data row 0 (line 2), column tip_z: 'inf' is not finite"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y,tip_z\n0,0,0,0,0,0,0,0,0,0\n",
     "data row 0 (line 2) has 10 values"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y,tip_z\n,0,0,0,0,0,0,0,0,0,0\n", "no usable rows"),
    ("t,L_0,L_1,L_2,L_3,F_x,F_y,F_z,tip_x,tip_y,tip_z,m1_x\n0,0,0,0,0,0,0,0,0,0,0,0\n",
     "marker columns"),
])
def test_bad_files_are_refused(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"bad\.csv") as info:
        read_recording(path)
    assert words in str(info.value)


def test_gaps_are_kept_and_rows_without_inputs_skipped(tmp_path: Path) -> None:
    """SPEC §6: an empty or nan measured cell is a gap (the sample keeps its other channels);
    a row with a missing input, or whose t is not after the previous row's, is skipped and
    counted."""
    rng = np.random.default_rng(1)
    n = 12
    t, L, F, tip = np.arange(n) * 0.1, rng.random((n, 4)), rng.random((n, 3)), rng.random((n, 3))
    T, m = rng.random((n, 4)), rng.random((n, 2, 3))
    tip[3] = np.nan  # a tracker dropout: written as empty cells
    m[5, 1] = np.nan  # one marker out of view
    T[7, 2] = np.nan
    path = write_recording(tmp_path / "g.csv", t, L, F, tip, T, m)
    lines = path.read_text().splitlines()
    assert lines[4].split(",")[8:11] == ["", "", ""]
    cells = lines[9].split(",")
    cells[2] = "nan"  # row 8: a missing command
    lines[9] = ",".join(cells)
    cells = lines[11].split(",")
    cells[0] = "0.5"  # row 10: t goes back
    lines[11] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    r = read_recording(path)
    assert len(r) == n - 2 and r.skipped_rows == (8, 10) and r.total_rows == n
    assert list(r.rows) == [0, 1, 2, 3, 4, 5, 6, 7, 9, 11]
    assert r.tip_missing.tolist() == [k == 3 for k in range(n - 2)]
    assert np.isnan(r.markers[5, 1]).all() and np.isfinite(r.markers[5, 0]).all()
    assert np.isnan(r.T[7, 2]) and np.isfinite(r.T[7, [0, 1, 3]]).all()
    np.testing.assert_array_equal(r.L[8], L[9])


def test_a_recording_too_long_to_diagnose_is_refused(tmp_path, monkeypatch):
    """Up front from its size when it cannot fit MAX_ROWS rows of its columns, else at the
    row that passes the limit while streaming; a file within the limit reads in blocks."""
    import clients.recording as rec_mod

    monkeypatch.setattr(rec_mod, "MAX_ROWS", 100)
    monkeypatch.setattr(rec_mod, "BLOCK_ROWS", 16)
    header = ",".join(rec_mod.REQUIRED) + "\n"
    big = tmp_path / "big.csv"  # 1,000 rows of long numbers: larger than 100 rows can be
    big.write_text(header + "".join(f"{k * 0.001!r}," + ",".join(["0.123456789012"] * 10) + "\n"
                                    for k in range(1000)))
    with pytest.raises(ValueError, match=r"big.csv: 0.2 MB, more than 100 rows of its 11 columns"):
        read_recording(big)
    small_cells = tmp_path / "long.csv"  # short cells: within the size bound, too many rows
    small_cells.write_text(header + "".join(f"{k}," + ",".join(["0"] * 10) + "\n" for k in range(1000)))
    with pytest.raises(ValueError, match="more than 100 rows: hrm reads at most 100 rows"):
        read_recording(small_cells)
    ok = tmp_path / "ok.csv"
    ok.write_text(header + "".join(f"{k}," + ",".join(["0"] * 10) + "\n" for k in range(90)))
    r = read_recording(ok)
    assert len(r) == 90 and r.t[-1] == 89 and list(r.rows) == list(range(90))
