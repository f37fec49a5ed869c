"""The live view in a real browser: `hrm serve --rerun serve=...` fed by a simulated robot,
its web viewer opened in headless Chromium (`clients.screenshot`), the screenshot checked.

Needs Debian's `chromium` and Playwright (`pip install playwright`); skips with a message
without them.  One test, about a minute: the viewer takes ~30-45 s to load and draw with
Chromium's software rasteriser on 2 cores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clients.screenshot import DRAWN_STD, missing_browser, shoot_live
from service.viz import CABLE_COLOURS

LAYER = "system"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

WHY = missing_browser()
pytestmark = pytest.mark.skipif(WHY is not None, reason=f"browser test: {WHY}")


def separator_columns(pixels: np.ndarray, rows: slice) -> list[int]:
    """x of the 1-pixel vertical lines that run through all of `rows`: columns of one
    colour over ≥ 97 % of them, unlike both neighbouring columns (the viewer's panel edges)."""
    band = pixels[rows].astype(int)
    alike = (np.abs(band - np.median(band, axis=0)).max(axis=2) <= 4).mean(axis=0)
    grey = band.mean(axis=2)
    left = np.abs(grey[:, 1:-1] - grey[:, :-2]).mean(axis=0)
    right = np.abs(grey[:, 1:-1] - grey[:, 2:]).mean(axis=0)
    return [x + 1 for x in np.flatnonzero((alike[1:-1] >= 0.97) & (left > 15) & (right > 15))]


def colour_pixels(pixels: np.ndarray, rgb: np.ndarray, tol: float = 40.0) -> int:
    """How many pixels are within `tol` (RGB distance) of colour `rgb`."""
    return int((np.linalg.norm(pixels.astype(float) - rgb, axis=2) < tol).sum())


def test_the_live_view_draws_its_layout_in_chromium(tmp_path: Path) -> None:
    """The web viewer draws (not blank), the 3-D view spans about two thirds of the width
    beside a column of three stacked plots, and the tension plot (top right) carries the
    four cables' colours, which the 3-D cables carry too."""
    shot = shoot_live(tmp_path / "live.png", "circle", rate=100.0, duration=2.0, size=(960, 540),
                      timeout=170.0, poll=3.0)
    px = shot.pixels
    h, w, _ = px.shape
    assert (h, w) == (540, 960) and shot.path.stat().st_size > 10_000
    assert px.mean(axis=2).std() > DRAWN_STD  # not a blank or loading page
    # one full-height edge between the 3-D view and the plots, at ~2/3 of the width
    edges = separator_columns(px, slice(int(0.15 * h), int(0.85 * h)))
    split = [x for x in edges if 0.1 * w < x < 0.9 * w]
    assert len(split) == 1 and 0.6 < split[0] / w < 0.72, edges
    x0 = split[0]
    # the right column: three plots stacked (two edges between them); the 3-D view: none
    right = separator_columns(np.transpose(px[:, x0 + 5:], (1, 0, 2)), slice(None))
    inner = [y for y in right if 0.15 * h < y < 0.9 * h]
    assert len(inner) == 2, right
    left = separator_columns(np.transpose(px[:, :x0 - 5], (1, 0, 2)), slice(None))
    assert not [y for y in left if 0.15 * h < y < 0.9 * h], left
    # the tension plot and the 3-D view both show every cable's colour
    tension_plot, robot = px[:inner[0], x0 + 1:], px[:, :x0]
    for rgb in CABLE_COLOURS:
        assert colour_pixels(tension_plot, rgb) >= 20, rgb
        assert colour_pixels(robot, rgb) >= 5, rgb
