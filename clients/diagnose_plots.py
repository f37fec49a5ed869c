"""Plots (matplotlib, Agg) and the optional Rerun file of `hrm diagnose`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from solver.diagnosis.pipeline import Diagnosis
from solver.diagnosis.registration import as_registration
from solver.diagnosis.replay import Channels
from solver.kinematics import bend_of
from solver.params import RobotParams
from solver.recording import Recording
from solver.sqp import kinematic_guess


def write_plots(out: Path, p: RobotParams, data: Recording, diag: Diagnosis) -> list[Path]:
    """tip_error_vs_bend.png, hysteresis.png and (with markers) segment_residuals.png.

    Predictions are mapped into the tracker frame by their fitted registration; outliers
    are drawn apart (grey crosses, nominal model) and enter no other series.
    """
    try:
        import matplotlib
    except ImportError:
        raise ValueError("--plots needs matplotlib: pip install 'hrm-estimator[diagnose]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    meas = diag.measured
    nominal, fitted = diag.nominal_tracker, diag.fitted_tracker
    bend, _ = bend_of(diag.nominal.theta)
    deg = np.rad2deg(bend)
    e0 = np.linalg.norm(meas.tip - nominal.tip, axis=1) * 1e3
    e1 = np.linalg.norm(meas.tip - fitted.tip, axis=1) * 1e3
    raw = np.linalg.norm(data.tip - diag.nominal.tip, axis=1) * 1e3
    paths = []
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(deg, raw, s=3, color="0.75", label="nominal model, tracker frame as recorded")
    ax.scatter(deg, e0, s=4, label="nominal model (registered)")
    ax.scatter(deg, e1, s=4, label="fitted model")
    if diag.outliers.any():
        ax.scatter(deg[diag.outliers], raw[diag.outliers], s=12, marker="x", color="0.4",
                   label=f"outliers ({int(diag.outliers.sum())}, left out)")
    ax.axhline(diag.noise.tip_floor * 1e3, color="k", ls="--", lw=1, label="noise floor")
    top = np.nanpercentile(np.r_[raw[~diag.outliers], e0, e1], 99.5) * 1.3
    ax.set(xlabel="modelled bending angle (deg)", ylabel="tip error (mm)",
           title="Tip error before and after", ylim=(0, top))
    ax.legend(fontsize=7)
    paths.append(out / "tip_error_vs_bend.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    # hysteresis: radial tip error (measured minus model, along the bend) against the
    # commanded bend, unloaded samples, split by bending up / straightening
    cmd_bend, _ = bend_of(np.array([kinematic_guess(p, L) for L in data.L]))
    rising = np.gradient(cmd_bend) >= 0
    unloaded = np.linalg.norm(data.F, axis=1) < 1e-3
    base = diag.registration
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, (label, ch) in zip(axes, (("nominal model", diag.nominal), ("fitted model", diag.fitted)),
                               strict=True):
        # measured points mapped into the base frame by the final registration
        m_base = as_registration(base).to_base(meas.tip)
        radial = (np.linalg.norm(m_base[:, :2], axis=1) - np.linalg.norm(ch.tip[:, :2], axis=1)) * 1e3
        for mask, name in ((rising, "bending up"), (~rising, "straightening")):
            m = mask & unloaded
            ax.scatter(np.rad2deg(cmd_bend[m]), radial[m], s=4, label=name)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(xlabel="commanded bend (deg)", title=f"vs {label}")
    axes[0].set_ylabel("measured - modelled radial tip position (mm)")
    axes[0].legend()
    fig.suptitle("Hysteresis: radial tip error while bending up and while straightening (no load)")
    paths.append(out / "hysteresis.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    if meas.markers is not None:
        fig, ax = plt.subplots(figsize=(6, 4))
        seg = np.arange(1, p.n_joints + 1)
        for label, ch in (("nominal", nominal), ("fitted", fitted)):
            err = np.linalg.norm(meas.markers - ch.markers, axis=2)
            ax.bar(seg + (0.2 if label == "fitted" else -0.2), 1e3 * np.nanmean(err, axis=0),
                   width=0.4, label=label)
        ax.set(xlabel="segment (joint) i", ylabel="mean marker error (mm)", title="Per-segment residuals")
        ax.legend()
        paths.append(out / "segment_residuals.png")
        fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
        plt.close(fig)
    return paths


#: colours of the diagnosis' shapes and series (RGB): measured (as the live view's), nominal, fitted
DIAGNOSE_COLOURS = {"measured": (0, 230, 110), "nominal": (150, 150, 160), "fitted": (240, 140, 40)}


def diagnose_blueprint() -> Any:
    """The layout of `hrm diagnose --rerun`: measured, nominal and fitted shapes in 3-D on
    two thirds of the window, beside the tip error of the nominal and the fitted model
    along the recording (with the noise floor), the fitted model's residual per axis, and
    the modelled bend for context."""
    import rerun as rr
    import rerun.blueprint as rrb

    everything = rrb.TimeAxis(view_range=rr.encodings.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))

    def plot(name: str, origin: str, legend: bool = True) -> Any:
        return rrb.TimeSeriesView(name=name, origin=origin, axis_x=everything,
                                  plot_legend=rrb.PlotLegend(corner="LeftTop", visible=legend))

    shapes = rrb.Spatial3DView(
        name="shapes and tip paths: measured (green), nominal (grey), fitted (orange)", origin="shape",
        eye_controls=rrb.EyeControls3D(position=(0.065, -0.08, 0.065), look_target=(0.0, 0.005, 0.03),
                                       eye_up=(0.0, 0.0, 1.0)))
    plots = rrb.Vertical(plot("tip error before and after (m)", "tip_error"),
                         plot("fitted model's residual, base frame (m)", "residual"),
                         plot("modelled bend (rad)", "bend", legend=False), row_shares=[3, 3, 2])
    return rrb.Blueprint(rrb.Horizontal(shapes, plots, column_shares=[2, 1]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="time"), auto_views=False)


def finite_runs(points: np.ndarray) -> list[np.ndarray]:
    """The runs of two or more consecutive finite rows of points (N, 3): a path broken
    where a point is missing."""
    ok = np.isfinite(points).all(axis=1)
    edges = np.flatnonzero(np.diff(np.r_[False, ok, False].astype(int)))
    return [points[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a > 1]


def write_rerun(path: Path, data: Recording, diag: Diagnosis, max_frames: int = 600) -> None:
    """A Rerun file of the diagnosis: measured, nominal and fitted shapes over time in the
    base frame (the measurements mapped in by the fitted registration; `shape/*`, decimated
    to `max_frames`) with their whole tip paths (`shape/*/tip_path`, static; the measured
    one as points), and on every sample the tip errors |measured - model| in the tracker
    frame, each model by its own registration, as `write_plots` draws them
    (`tip_error/nominal`, `tip_error/fitted`, `tip_error/noise_floor`), the fitted model's
    residual per base axis (`residual/{x,y,z}`) and the modelled bending angle (`bend`).
    Outliers are left out.  Lengths m, angles rad; timeline `time` (s from the first
    sample); the layout is `diagnose_blueprint`."""
    import rerun as rr

    rec = rr.RecordingStream("hrm_diagnose", recording_id="diagnose")
    rec.save(str(path))
    rec.send_blueprint(diagnose_blueprint())
    meas = diag.measured
    to_base = as_registration(diag.registration).to_base
    measured_base = Channels(to_base(meas.tip), np.empty(0) if meas.markers is None
                             else to_base(meas.markers), diag.fitted.tensions, diag.fitted.theta)
    styles = {"shape/measured": ("measured", DIAGNOSE_COLOURS["measured"]),
              "tip_error/nominal": ("nominal model", DIAGNOSE_COLOURS["nominal"]),
              "tip_error/fitted": ("fitted model", DIAGNOSE_COLOURS["fitted"]),
              "tip_error/noise_floor": ("noise floor", (230, 60, 60)),
              "residual/x": ("x", (230, 90, 80)), "residual/y": ("y", (90, 200, 90)),
              "residual/z": ("z", (80, 140, 240)), "bend": ("bend", (200, 200, 200))}
    shapes = {"nominal": diag.nominal, "fitted": diag.fitted, "measured": measured_base}
    for name, colour in DIAGNOSE_COLOURS.items():
        rec.log(f"shape/{name}", rr.LineStrips3D.from_fields(radii=2e-4, colors=colour), static=True)
        rec.log(f"shape/{name}/points", rr.Points3D.from_fields(radii=4e-4, colors=colour), static=True)
        tip = shapes[name].tip
        rec.log(f"shape/{name}/tip_path", rr.Points3D(tip[np.isfinite(tip).all(axis=1)], radii=1.2e-4,
                                                      colors=colour) if name == "measured"
                else rr.LineStrips3D(finite_runs(tip), radii=8e-5, colors=colour), static=True)
    for entity, (name, colour) in styles.items():
        if not entity.startswith("shape/"):
            rec.log(entity, rr.SeriesLines(names=name, colors=colour), static=True)

    t = data.t - data.t[0]
    time = [rr.TimeColumn("time", duration=t)]
    residual = measured_base.tip - diag.fitted.tip
    series = {"tip_error/nominal": np.linalg.norm(meas.tip - diag.nominal_tracker.tip, axis=1),
              "tip_error/fitted": np.linalg.norm(meas.tip - diag.fitted_tracker.tip, axis=1),
              "tip_error/noise_floor": np.full(len(t), diag.noise.tip_floor),
              "residual/x": residual[:, 0], "residual/y": residual[:, 1], "residual/z": residual[:, 2],
              "bend": bend_of(diag.nominal.theta)[0]}
    for entity, values in series.items():
        rec.send_columns(entity, indexes=time, columns=rr.Scalars.columns(scalars=values))

    step = max(1, len(data) // max_frames)
    for k in range(0, len(data), step):
        rec.set_time("time", duration=float(t[k]))
        for name, ch in shapes.items():
            marks = ch.markers[k] if ch.markers.size else None
            pts = np.vstack([np.zeros((1, 3)), *(() if marks is None else (marks,)), ch.tip[k][None]])
            pts = pts[np.isfinite(pts).all(axis=1)]  # outliers and missing markers left out
            rec.log(f"shape/{name}", rr.LineStrips3D.from_fields(strips=[pts]))
            rec.log(f"shape/{name}/points", rr.Points3D.from_fields(positions=pts[1:]))
    rec.flush()
    rec.disconnect()
