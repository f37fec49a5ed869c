"""Where a mismatch between model and measurement lives, in numbers and words.

`locate` bins the tip error of a prediction by bend, bending direction, tip load, motion
(bend growing or shrinking) and time in the recording, and gives marker errors per segment and tension
errors per cable; `unexplained_location` reads the same numbers for what the final
model leaves: the cable whose tension is off, the joint after which the markers
diverge, and where the error is largest.  Gaps are skipped everywhere.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from ..kinematics import bend_of
from ..params import RobotParams
from ..recording import Recording
from .noise import Noise
from .replay import Channels

BEND_EDGES = np.array([0, 15, 30, 45, 60, 75, 180.0])
#: the recording is cut into this many equal spans of time for `by_time_s`
TIME_BINS = 8
LOAD_EDGES = np.array([0, 0.05, 0.3, 0.6, 0.9, 10.0])


def _mean(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def locate(p: RobotParams, data: Recording, pred: Channels) -> dict[str, object]:
    """Where prediction `pred` (tip and markers in the tracker frame) misses the data
    (SPEC §7 `location`).

    Mean tip error (m) by bending angle (deg bins), bending direction (45° sectors),
    tip load (N bins), time since the recording's start (`TIME_BINS` equal spans, s), and
    while the bend grows (cables hauled in) or shrinks (paid
    out); the mean radial error (m, negative: the robot bends less than the model);
    per-segment marker errors and per-cable tension errors where recorded.
    """
    err = np.linalg.norm(data.tip - pred.tip, axis=1)
    ok = np.isfinite(err)
    bend, direction = bend_of(pred.theta)
    deg = np.rad2deg(bend)
    out: dict[str, object] = {}

    def binned(values: np.ndarray, edges: np.ndarray, fmt: str) -> dict[str, float]:
        k = np.digitize(values, edges[1:-1])
        return {fmt.format(edges[i], edges[i + 1]): float(err[ok & (k == i)].mean())
                for i in range(len(edges) - 1) if np.any(ok & (k == i))}

    out["by_bend_deg"] = binned(deg, BEND_EDGES, "{:.0f}-{:.0f}")
    sector = np.rad2deg(direction) % 360
    bent = deg > 3.0
    k_dir = np.digitize(sector, np.arange(22.5, 360, 45.0)) % 8
    out["by_direction_deg"] = {
        f"{(45.0 * i - 22.5) % 360:.1f}-{45.0 * i + 22.5:.1f}": float(err[ok & bent & (k_dir == i)].mean())
        for i in range(8) if np.any(ok & bent & (k_dir == i))}
    load = np.linalg.norm(data.F, axis=1)
    out["by_load_N"] = binned(load, LOAD_EDGES, "{:.2f}-{:.2f}")
    elapsed = data.t - data.t[0]
    out["by_time_s"] = binned(elapsed, np.linspace(0.0, elapsed[-1] + 1e-9, TIME_BINS + 1),
                              "{:.1f}-{:.1f}")
    growing = np.diff(bend, prepend=bend[:1]) > 1e-5
    shrinking = np.diff(bend, prepend=bend[:1]) < -1e-5
    out["bend_growing_mean_error"] = float(err[ok & growing].mean()) if (ok & growing).any() else None
    out["bend_shrinking_mean_error"] = float(err[ok & shrinking].mean()) if (ok & shrinking).any() else None
    # radial error: (measured - model) lateral tip displacement along the model's lateral direction
    lat_model = pred.tip[:, :2]
    r_model = np.linalg.norm(lat_model, axis=1)
    use = (r_model > 1e-3) & ok
    unit = lat_model[use] / r_model[use, None]
    radial = np.einsum("ij,ij->i", data.tip[use, :2] - lat_model[use], unit)
    out["mean_radial_error"] = float(radial.mean()) if use.any() else 0.0

    def mean_or_none(mask: np.ndarray) -> float | None:
        return float(radial[mask].mean()) if mask.any() else None

    out["radial_error_growing"] = mean_or_none(growing[use])
    out["radial_error_shrinking"] = mean_or_none(shrinking[use])
    if data.markers is not None and pred.markers.size:
        seg = _mean(np.linalg.norm(data.markers - pred.markers, axis=2), axis=0)
        seg = np.nan_to_num(seg)
        out["marker_error_by_segment"] = seg.tolist()
        growth = np.diff(seg, prepend=0.0)
        out["segment_with_largest_error_growth"] = int(np.argmax(growth)) + 1
    if data.T is not None:
        dT = data.T - pred.tensions
        out["tension_error_mean_by_cable"] = np.nan_to_num(_mean(dT, axis=0)).tolist()
        out["tension_error_rms"] = float(np.sqrt(_mean(dT**2)))
    return out


def offset_cable(tension_error_mean: np.ndarray, sigma_T: float) -> int | None:
    """The cable (from 0) whose mean tension error (4,) N is the largest in size, when it
    exceeds twice the tension noise σ_T; None otherwise."""
    j = int(np.argmax(np.abs(tension_error_mean)))
    return j if abs(tension_error_mean[j]) > 2 * sigma_T else None


def diverging_joint(marker_error: np.ndarray, sigma_m: float) -> int | None:
    """The joint (from 1) after which the mean marker error (n,) m grows most, when it grows
    there by more than twice the marker noise floor 2σ√(2/π); None otherwise."""
    growth = np.diff(marker_error, prepend=0.0)
    i = int(np.argmax(growth))
    return i + 1 if growth[i] > 2 * sigma_m * 2 * np.sqrt(2 / np.pi) else None


def _worst(bins: dict[str, float]) -> tuple[str, float] | None:
    return max(bins.items(), key=lambda kv: kv[1]) if bins else None


def unexplained_location(
    loc: dict[str, object], noise: Noise, heldout_error: float, excess: dict[str, float],
    candidates: Sequence[dict[str, object]] = (),
) -> dict[str, object]:
    """SPEC §7 `unexplained_location` from `locate` of the final model and the dictionary
    terms that would explain the rest (`inverse_statics.explain_residual`): the cable whose
    mean tension error exceeds twice the tension noise (the largest), else the cable of
    the first term that names one; the joint of the first term that names one (the
    inverse statics of the measured shapes put the missing moment there), else the joint
    after which the marker error grows most (when it grows by more than twice the marker
    noise floor); and the bend, direction, load, motion and time (s since the recording's
    start) where the tip error is largest."""
    out: dict[str, object] = {"cable": None, "joint": None, "heldout_over_noise": excess}
    words = [f"The final model leaves a held-out tip error of {heldout_error * 1e3:.3f} mm, "
             f"{heldout_error / noise.tip_floor:.1f}× the noise floor ({noise.tip_floor * 1e3:.3f} mm)"
             + "".join(f", the {k} {v:.1f}× theirs" for k, v in excess.items() if k != "tip") + "."]
    if "tension_error_mean_by_cable" in loc and noise.tensions is not None:
        dT = np.asarray(loc["tension_error_mean_by_cable"])
        j = offset_cable(dT, noise.tensions)
        out["tension_error_mean_by_cable"] = dT.tolist()
        if j is not None:
            out["cable"] = j
            words.append(f"Cable {j} carries {abs(dT[j]):.2f} N {'more' if dT[j] > 0 else 'less'} "
                         f"than the model on average (the other cables within "
                         f"{np.max(np.abs(np.delete(dT, j))):.2f} N).")
    if "marker_error_by_segment" in loc and noise.markers is not None:
        seg = np.asarray(loc["marker_error_by_segment"])
        growth = np.diff(seg, prepend=0.0)
        joint = diverging_joint(seg, noise.markers)
        out["marker_error_by_segment"] = seg.tolist()
        if joint is not None:
            i = joint - 1
            out["joint"] = joint
            words.append(f"The markers diverge after joint {i + 1}: the mean marker error grows by "
                         f"{growth[i] * 1e3:.3f} mm from marker {i} to marker {i + 1} "
                         f"(to {seg[i] * 1e3:.3f} mm; {seg[-1] * 1e3:.3f} mm at the last).")
    for key, label in (("cable", "Cable"), ("joint", "Joint")):
        term = next((c for c in candidates if c[key] is not None), None)
        if term is None or (key == "cable" and out["cable"] is not None) or out[key] == term[key]:
            continue
        out[key] = term[key]
        words.append(f"{label} {term[key]}: the inverse statics of the measured shapes point there "
                     f"({term['meaning']}).")
    where = []
    for key, label, unit in (("by_bend_deg", "bend", "deg"), ("by_direction_deg", "direction", "deg"),
                             ("by_load_N", "tip load", "N"), ("by_time_s", "time", "s")):
        w = _worst(loc.get(key, {}))
        if w and key == "by_time_s":  # SPEC §7 `time`: [from, to] s since the recording's start
            out["time"] = [float(x) for x in w[0].split("-")]
            where.append(f"{label} {w[0]} {unit} of the recording ({w[1] * 1e3:.3f} mm)")
        elif w:
            out[f"worst_{key[3:]}"] = w[0]
            where.append(f"{label} {w[0]} {unit} ({w[1] * 1e3:.3f} mm)")
    g, s = loc.get("bend_growing_mean_error"), loc.get("bend_shrinking_mean_error")
    if g is not None and s is not None:
        out["worst_motion"] = "bend growing" if g >= s else "bend shrinking"
        where.append(f"while the bend {'grows' if g >= s else 'shrinks'} "
                     f"({max(g, s) * 1e3:.3f} mm against {min(g, s) * 1e3:.3f} mm)")
    if where:
        words.append("The error is largest at " + ", ".join(where) + ".")
    out["text"] = " ".join(words)
    return out
