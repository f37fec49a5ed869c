"""`hrm diagnose RECORDING`: find the physics the model left out (SPEC §6, §7).

Baseline (nominal model replayed by continuation), location of the mismatch, a
search over the effect library (`solver.identify`), the fitted model as a model file
(`solver.model_file`), a JSON report, PNG plots and optionally a Rerun file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from clients.recording import read_recording
from solver import identify as ident
from solver.identify import SPECS, Diagnosis, Fit, gravity_from_weights, values_of
from solver.model_file import model_toml
from solver.params import RobotParams
from solver.recording import Recording

#: what each effect does, for the evidence sentences
MEANING = {
    "cable_friction": "capstan friction at the holes (hauling and paying out differ)",
    "gravity": "segment and tip masses under gravity",
    "cable_stiffness": "an effective cable stiffness other than E·A/l",
    "pretension": "a pretension other than the robot file's",
    "hole_radius": "a hole radius other than the robot file's",
    "joint_stiffness": "a restoring moment at every joint",
    "force_bias": "a constant offset of the force sensor",
    "time_delay": "measurements lagging the commands",
}


def effect_parameters(fit: Fit, name: str) -> dict[str, object]:
    """SPEC §7 parameters of effect `name` in `fit`, with `<name>_std` uncertainties."""
    v = values_of(fit.names, fit.values, name)
    s = values_of(fit.names, fit.std, name)
    if name == "gravity":
        out = gravity_from_weights(v)
        out["weights_std"] = s.tolist()
        return out
    if name == "force_bias":
        return {"force_bias": v.tolist(), "force_bias_std": s.tolist()}
    label = SPECS[name].labels[0]
    return {label: float(v[0]), f"{label}_std": float(s[0])}


def _tip_errors(measured: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    return np.linalg.norm(measured - predicted, axis=1)


def build_report(data: Recording, diag: Diagnosis) -> dict[str, object]:
    """The SPEC §7 report of a diagnosis."""
    e0 = _tip_errors(data.tip, diag.nominal.tip)
    e1 = _tip_errors(data.tip, diag.fitted.tip)
    held = diag.heldout
    sel = diag.selection
    findings = []
    prev = sel.baseline
    for step, alternatives in zip(sel.steps, sel.alternatives, strict=True):
        name = step.names[-1]
        rival = f" {', '.join(alternatives)} explain(s) the data equally well." if alternatives else ""
        findings.append({
            "effect": name,
            "parameters": effect_parameters(step, name) | (
                {"slide": diag.effects.cable_friction_slide} if name == "cable_friction" else {}),
            "evidence": (
                f"Adding {MEANING[name]} lowers the held-out residual from {prev.held_rms:.2f} to "
                f"{step.held_rms:.2f} times the noise and the held-out mean tip error from "
                f"{prev.heldout_tip_error * 1e3:.3f} to {step.heldout_tip_error * 1e3:.3f} mm "
                f"(ΔBIC {step.bic - prev.bic:.0f}).{rival}"
            ),
            "location": diag.location,
            "improvement": float((prev.heldout_tip_error - step.heldout_tip_error)
                                 / max(sel.baseline.heldout_tip_error, 1e-12)),
            "alternatives": alternatives,
        })
        prev = step
    return {
        "baseline": {"mean_tip_error": float(e0.mean()), "max_tip_error": float(e0.max())},
        "findings": findings,
        "final": {
            "mean_tip_error": float(e1.mean()), "max_tip_error": float(e1.max()),
            "heldout_mean_tip_error": float(e1[held].mean()) if held.any() else float(e1.mean()),
        },
        "verdict": findings[0]["effect"] if findings else "none",
        "noise": {"tip_std": diag.noise.tip, "tip_floor": diag.noise.tip_floor,
                  "marker_std": diag.noise.markers, "tension_std": diag.noise.tensions},
        "baseline_heldout_mean_tip_error": float(e0[held].mean()) if held.any() else float(e0.mean()),
        "location": diag.location,
    }


def location_sentences(loc: dict[str, object]) -> list[str]:
    """Plain sentences of where the mismatch lives."""
    out = []
    by_bend = loc["by_bend_deg"]
    if by_bend:
        worst = max(by_bend, key=by_bend.get)
        out.append(f"Tip error grows with the bend: worst at {worst} deg ({by_bend[worst] * 1e3:.3f} mm).")
    radial = loc.get("mean_radial_error", 0.0)
    out.append(f"The robot bends {'less' if radial < 0 else 'more'} than the model "
               f"(mean radial error {radial * 1e3:+.3f} mm).")
    g, s = loc.get("radial_error_growing"), loc.get("radial_error_shrinking")
    if g is not None and s is not None:
        out.append(f"Radial error while bending up {g * 1e3:+.3f} mm, while straightening "
                   f"{s * 1e3:+.3f} mm (hysteresis {abs(g - s) * 1e3:.3f} mm).")
    by_load = loc["by_load_N"]
    if len(by_load) > 1:
        out.append("By tip load: " + ", ".join(f"{k} N {v * 1e3:.3f} mm" for k, v in by_load.items()) + ".")
    if "segment_with_largest_error_growth" in loc:
        out.append(f"Marker error grows most at segment {loc['segment_with_largest_error_growth']}.")
    if "tension_error_rms" in loc:
        out.append(f"Measured tensions differ from the model's by {loc['tension_error_rms']:.3f} N RMS.")
    return out


def _fmt(v: object) -> str:
    """A number, or a list of numbers, to 4 significant digits."""
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def summary(report: dict[str, object]) -> str:
    """The short terminal summary."""
    lines = [f"verdict: {report['verdict']}"]
    for f in report["findings"]:
        params = ", ".join(f"{k}={_fmt(v)}" for k, v in f["parameters"].items()
                           if not k.endswith("_std"))
        lines.append(f"  {f['effect']}: {params}")
        lines.append(f"    {f['evidence']}")
    if not report["findings"]:
        lines.append(f"  the nominal model fits within the noise "
                     f"(tip noise {report['noise']['tip_std'] * 1e3:.3f} mm per axis)")
    b, fin = report["baseline"], report["final"]
    lines.append(f"tip error before: mean {b['mean_tip_error'] * 1e3:.3f} mm, "
                 f"max {b['max_tip_error'] * 1e3:.3f} mm; "
                 f"after: mean {fin['mean_tip_error'] * 1e3:.3f} mm, "
                 f"max {fin['max_tip_error'] * 1e3:.3f} mm, "
                 f"held-out mean {fin['heldout_mean_tip_error'] * 1e3:.3f} mm")
    return "\n".join(lines)


def run_diagnosis(p: RobotParams, data: Recording, show_progress: bool = True) -> Diagnosis:
    """`identify.diagnose` with a tqdm progress bar (stderr) counting replayed samples."""
    from tqdm import tqdm
    with tqdm(desc="diagnose", unit="solve", file=sys.stderr, disable=not show_progress,
              mininterval=0.5) as bar:
        return ident.diagnose(p, data, progress=bar.update)


def run(args: argparse.Namespace) -> int:
    """Entry point of `hrm diagnose`."""
    t0 = time.perf_counter()
    p = RobotParams.from_toml(args.robot) if args.robot else RobotParams()
    data = read_recording(args.recording)
    diag = run_diagnosis(p, data, not args.quiet)
    report = build_report(data, diag)
    report["elapsed_s"] = time.perf_counter() - t0
    print("\n".join(location_sentences(diag.location)))
    print(summary(report))
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
    if args.model_out:
        names = [f["effect"] for f in report["findings"]] or ["none"]
        Path(args.model_out).write_text(model_toml(
            diag.robot, diag.effects, f"fitted by hrm diagnose {args.recording}: {', '.join(names)}"))
    if args.plots:
        from clients.diagnose_plots import write_plots
        write_plots(Path(args.plots), p, data, diag)
    if args.rerun:
        from clients.diagnose_plots import write_rerun
        write_rerun(Path(args.rerun), data, diag)
    print(f"diagnosed {len(data)} samples in {report['elapsed_s']:.1f} s", file=sys.stderr)
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm diagnose`."""
    sp = subparsers.add_parser(
        "diagnose", help="find the physics the model left out of a recording",
        description="Compare the model with a SPEC §6 recording, locate the mismatch, fit a "
                    "library of physical effects, choose the simplest set that explains the data "
                    "to its noise, and write the report (SPEC §7), plots and a fitted model file.")
    sp.add_argument("recording", help="SPEC §6 CSV recording")
    sp.add_argument("--robot", help="robot TOML file (default: SPEC §1 defaults)")
    sp.add_argument("--report", help="write the JSON report here")
    sp.add_argument("--plots", help="write PNG plots into this directory")
    sp.add_argument("--rerun", help="write a Rerun .rrd file of measured/nominal/fitted shapes")
    sp.add_argument("--model-out", help="write the fitted model file (for hrm serve --model)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=run)
