"""Plots (matplotlib, Agg) and the optional Rerun file of `hrm diagnose`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from solver.diagnosis.locate import bend_of
from solver.diagnosis.pipeline import Diagnosis
from solver.diagnosis.registration import as_registration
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
    bend, _ = bend_of(p, diag.nominal.theta)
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
    cmd_bend, _ = bend_of(p, np.array([kinematic_guess(p, L) for L in data.L]))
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


def write_rerun(path: Path, data: Recording, diag: Diagnosis, max_frames: int = 600) -> None:
    """Measured, nominal and fitted shapes side by side over time (decimated)."""
    import rerun as rr

    rr.init("hrm_diagnose", recording_id="diagnose")
    rr.save(str(path))
    step = max(1, len(data) // max_frames)
    for k in range(0, len(data), step):
        rr.set_time("time", duration=float(data.t[k] - data.t[0]))
        for name, tip, marks in (
            ("nominal", diag.nominal.tip[k], diag.nominal.markers[k] if diag.nominal.markers.size else None),
            ("fitted", diag.fitted.tip[k], diag.fitted.markers[k] if diag.fitted.markers.size else None),
            ("measured", data.tip[k], None if data.markers is None else data.markers[k]),
        ):
            pts = np.vstack([np.zeros(3), marks, tip]) if marks is not None else np.vstack([np.zeros(3), tip])
            rr.log(f"shape/{name}", rr.LineStrips3D([pts]))
    rr.disconnect()
