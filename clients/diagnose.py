"""`hrm diagnose RECORDING`: find the physics the model left out (SPEC §6, §7).

Baseline (nominal model replayed by continuation), location of the mismatch, a
search over the effect library (`solver.diagnosis`), the fitted model as a model file
(`solver.model_file`), a JSON report, PNG plots and optionally a Rerun file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from clients.bag_options import add_bag_arguments, is_bag
from clients.recording import read_recording
from solver.diagnosis.candidates import CANDIDATES
from solver.diagnosis.fit import Fit
from solver.diagnosis.noise import served_accuracy
from solver.diagnosis.parameters import report_parameters
from solver.diagnosis.pipeline import Diagnosis, diagnose
from solver.diagnosis.registration import as_registration
from solver.diagnosis.select import Alternative
from solver.diagnosis.usable import check_diagnosable
from solver.effects import combined_law
from solver.measurement import Measurement, NoiseLevels
from solver.model_file import model_toml, read_model_file
from solver.params import RobotParams
from solver.recording import Recording

#: what tells a physical effect from the tracker's registration
REGISTRATION_SEPARATED_BY = ("a registered tracker: the tracker's pose in the base frame measured "
                             "beforehand (a calibration pose)")


def alternative_entry(alt: Alternative) -> dict[str, object]:
    """The SPEC §7 entry {effect, evidence, separated_by} of a tied alternative (with its
    `law` when it is one law of the finding's effect)."""
    c = CANDIDATES[alt.name]
    channels = ", ".join(f"{k} {v:.2f}×" for k, v in alt.heldout.items())
    entry = {"effect": c.effect,
             "evidence": (f"{c.meaning} explains the data as well: ΔBIC {alt.delta_bic:+.0f} against "
                          f"the finding, held-out error {channels} the noise (fit samples)"),
             "separated_by": alt.separated_by}
    return entry | ({"law": c.law} if c.law else {})


def registration_alternative(name: str) -> dict[str, object]:
    """The alternative entry of an effect `name` that the registration can mimic."""
    return {"effect": "registration",
            "evidence": (f"the parameters of {CANDIDATES[name].effect} are uncertain by more than "
                         "3× as much when the tracker registration is fitted with them"),
            "separated_by": REGISTRATION_SEPARATED_BY}


def effect_parameters(fit: Fit, name: str) -> dict[str, object]:
    """SPEC §7 parameters of effect `name` in `fit`, with `<name>_std` uncertainties; for an
    effect reported as a list of `terms` (a discovered term), the terms of every candidate
    of that effect in `fit`, as one finding."""
    own = report_parameters(fit.names, fit.values, fit.std, name)
    if "terms" not in own:
        return own
    effect = CANDIDATES[name].effect
    return {"terms": [t for n in fit.names if CANDIDATES[n].effect == effect
                      for t in report_parameters(fit.names, fit.values, fit.std, n)["terms"]]}


def _tip_errors(measured: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    return np.linalg.norm(measured - predicted, axis=1)


def _mean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _max(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else float("nan")


def measurement_entry(diag: Diagnosis) -> dict[str, object]:
    """The SPEC §7 `measurement` entry of the fitted registration."""
    nu, std = diag.registration, diag.registration_std
    shift = float(np.linalg.norm(nu[:3]))
    angle = float(np.rad2deg(np.linalg.norm(nu[3:])))
    confounded = diag.selection.final.confounded
    alt = (f" It cannot be told apart from {', '.join(confounded)} on this recording: their "
           f"parameters are uncertain by more than 3× as much when the registration is fitted "
           f"with them." if confounded else "")
    return {
        "effect": "registration",
        "parameters": {"translation": nu[:3].tolist(), "rotation": nu[3:].tolist(),
                       "translation_std": std[:3].tolist(), "rotation_std": std[3:].tolist()},
        "evidence": (f"Fitted with the physics on every model: the tracker frame is {shift * 1e3:.3f} mm "
                     f"and {angle:.3f} deg from the base frame (tracker = R·base + translation). "
                     f"Measured positions are mapped into the base frame with it.{alt}"),
        "alternatives": [{"effect": CANDIDATES[n].effect,
                          "evidence": f"{CANDIDATES[n].meaning} moves the tracked points as it does",
                          "separated_by": REGISTRATION_SEPARATED_BY} for n in confounded],
    }


def build_report(data: Recording, diag: Diagnosis) -> dict[str, object]:
    """The SPEC §7 report of a diagnosis.

    `baseline` is the nominal model against the data as recorded (tracker frame taken as
    the base frame); every other figure uses the fitted registration, and every held-out
    figure comes from a replay of all samples, outliers and gaps excluded.
    """
    meas = diag.measured
    e0 = _tip_errors(data.tip, diag.nominal.tip)
    e0r = _tip_errors(meas.tip, diag.nominal_tracker.tip)
    e1 = _tip_errors(meas.tip, diag.fitted_tracker.tip)
    held = diag.heldout
    sel = diag.selection
    chain = diag.chain_heldout
    findings: list[dict[str, object]] = []
    prev = sel.baseline
    for k, (step, alternatives) in enumerate(zip(sel.steps, sel.alternatives, strict=True)):
        name = step.names[-1]
        effect = CANDIDATES[name].effect
        meaning = CANDIDATES[name].meaning if effect != "discovered" else "; ".join(
            CANDIDATES[n].meaning for n in step.names if n not in prev.names)
        alternatives = [*(alternative_entry(a) for a in alternatives),
                        *([registration_alternative(name)] if name in step.confounded else [])]
        rival = (" The data cannot tell it from " + ", ".join(
            a["effect"] + (f" ({a['law']} law)" if "law" in a else "") for a in alternatives)
            + "." if alternatives else "")
        check = sel.confirmed.get(effect)
        real = (f" In the final model its parameters are {check.sigma:.1f} standard deviations from "
                f"nominal and removing it raises the held-out error by {100 * check.heldout_cost:.0f} %."
                if check is not None else "")
        evidence = (
            f"Adding {meaning} lowers the held-out residual from {prev.held_rms:.2f} "
            f"to {step.held_rms:.2f} times the noise (fit samples) and the held-out mean tip "
            f"error from {chain[k] * 1e3:.3f} to {chain[k + 1] * 1e3:.3f} mm (all samples; "
            f"ΔBIC {step.bic - prev.bic:.0f}).{real}{rival}")
        improvement = float((chain[k] - chain[k + 1]) / max(chain[0], 1e-12))
        prev = step
        # the final model's values; two candidates of one unit (both friction laws) are one finding
        key = CANDIDATES[name].slide_key
        parameters = effect_parameters(sel.final, name) | (
            {"slide": getattr(diag.effects, key)} if key else {})
        same = next((f for f in findings if f["effect"] == effect), None)
        if same is not None:
            law = combined_law(same["parameters"]["law"], parameters["law"]) if "law" in parameters else None
            same["parameters"] |= parameters | ({"law": law} if law else {})
            same["evidence"] += " " + evidence
            same["improvement"] += improvement
            same["alternatives"] += [a for a in alternatives if a not in same["alternatives"]]
            continue
        findings.append({"effect": effect, "parameters": parameters, "evidence": evidence,
                         "location": diag.location, "improvement": improvement,
                         "alternatives": alternatives})
    unexplained = bool(diag.unexplained)
    verdict = findings[0]["effect"] if findings else ("unexplained" if unexplained else "none")
    n_held = int((held & np.isfinite(e1)).sum())
    return {
        "baseline": {"mean_tip_error": _mean(e0), "max_tip_error": _max(e0)},
        "findings": findings,
        "final": {"mean_tip_error": _mean(e1), "max_tip_error": _max(e1),
                  "heldout_mean_tip_error": chain[-1]},
        "verdict": verdict,
        "measurement": [measurement_entry(diag)],
        "samples": diag.samples | {
            "heldout": n_held,
            "heldout_rule": (
                "held-out: about a quarter of every phase of the recording (a sweep leg in one "
                "direction, a load level) in contiguous blocks, replayed with all samples; "
                "outliers and samples without a tip are left out of every held-out figure"),
        },
        "unexplained": unexplained,
        "unexplained_location": diag.unexplained_location or {"text": "", "cable": None, "joint": None},
        "rejected": [
            {"effect": r.effect, "round": r.round, "delta_bic": r.delta_bic,
             "heldout_change": r.heldout_change, "reason": r.reason} for r in sel.rejected],
        "noise": {"tip_std": diag.noise.tip, "tip_floor": diag.noise.tip_floor,
                  "marker_std": diag.noise.markers, "tension_std": diag.noise.tensions},
        "baseline_registered": {"mean_tip_error": _mean(e0r), "max_tip_error": _max(e0r),
                                "heldout_mean_tip_error": chain[0]},
        "baseline_heldout_mean_tip_error": chain[0],
        "location": diag.location,
    }


def fitted_model_text(diag: Diagnosis, report: dict[str, object], source: str) -> str:
    """The fitted model file: robot, effects, the tracker registration and the noise levels
    the live health should judge by: what the fitted model, run as the service runs it,
    leaves of the recording (`served_accuracy`, at least the tracker's noise)."""
    names = [f["effect"] for f in report["findings"]] or [report["verdict"]]
    n = diag.noise
    tip, markers = served_accuracy(diag.measured, diag.robot, diag.effects, diag.registration, n)
    levels = NoiseLevels(tip, markers, n.tensions)
    return model_toml(diag.robot, diag.effects, f"fitted by hrm diagnose {source}: {', '.join(names)}",
                      Measurement(as_registration(diag.registration), levels))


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
        terms = f["parameters"].get("terms")
        params = "; ".join(
            f"{t['term']} = {_fmt(t['coefficient'])} ± {_fmt(t['coefficient_std'])} {t['unit']} "
            f"({t['meaning']})" for t in terms) if terms else ", ".join(
            f"{k}={_fmt(v)}" for k, v in f["parameters"].items() if not k.endswith("_std"))
        lines.append(f"  {f['effect']}: {params}")
        lines.append(f"    {f['evidence']}")
    floor = report["noise"]["tip_floor"]
    if not report["findings"] and not report["unexplained"]:
        lines.append(f"  the nominal model fits within the noise "
                     f"(tip noise {report['noise']['tip_std'] * 1e3:.3f} mm per axis)")
    for m in report["measurement"]:
        par = m["parameters"]
        mm = _fmt([x * 1e3 for x in par["translation"]])
        lines.append(f"measurement: {m['effect']} translation {mm} mm, "
                     f"rotation {_fmt([float(np.rad2deg(x)) for x in par['rotation']])} deg")
    s = report["samples"]
    lines.append(f"samples: {s['used']} of {s['total']} rows used, {s['skipped_rows']} skipped, "
                 f"{s['missing_tip']} without a tip, {s['outliers']} outliers left out")
    b, fin = report["baseline"], report["final"]
    lines.append(f"tip error before: mean {b['mean_tip_error'] * 1e3:.3f} mm, "
                 f"max {b['max_tip_error'] * 1e3:.3f} mm; "
                 f"after: mean {fin['mean_tip_error'] * 1e3:.3f} mm, "
                 f"max {fin['max_tip_error'] * 1e3:.3f} mm, "
                 f"held-out mean {fin['heldout_mean_tip_error'] * 1e3:.3f} mm "
                 f"({fin['heldout_mean_tip_error'] / floor:.1f}× the noise floor)")
    if report["unexplained"]:
        lines.append("UNEXPLAINED: " + report["unexplained_location"]["text"])
    if report["rejected"]:
        lines.append("tried and rejected: " + "; ".join(
            f"{r['effect']} (ΔBIC {r['delta_bic']:+.0f}, held-out {100 * r['heldout_change']:+.0f} %)"
            for r in report["rejected"]))
    return "\n".join(lines)


def run_diagnosis(p: RobotParams, data: Recording, show_progress: bool = True) -> Diagnosis:
    """`diagnosis.pipeline.diagnose` with a tqdm progress bar (stderr) counting replayed samples."""
    from tqdm import tqdm
    with tqdm(desc="diagnose", unit="solve", file=sys.stderr, disable=not show_progress,
              mininterval=0.5) as bar:
        return diagnose(p, data, progress=bar.update)


def starting_robot(path: str) -> RobotParams:
    """The robot a diagnosis starts from: a robot file, or the robot part of a model file
    (`--model-out` of an earlier diagnosis), whose effects are then said to be set aside:
    the diagnosis looks for every effect afresh."""
    p, effects, _measurement = read_model_file(path)
    if not effects.is_nominal:
        print(f"hrm diagnose: --robot {path} is a model file: its robot parameters are the "
              f"starting point; its effects ({', '.join(effects.values)}) are set aside "
              "and looked for again", file=sys.stderr)
    return p


def run(args: argparse.Namespace) -> int:
    """Entry point of `hrm diagnose`."""
    t0 = time.perf_counter()
    for option, out in (("--report", args.report), ("--model-out", args.model_out),
                        ("--rerun", args.rerun)):  # said now, not after the work
        if out and not Path(out).resolve().parent.is_dir():
            raise ValueError(f"{option} {out}: the directory {Path(out).parent} does not exist")
        if out and Path(out).is_dir():
            raise ValueError(f"{option} {out}: is a directory; give the file to write")
    p = starting_robot(args.robot) if args.robot else RobotParams()
    if is_bag(args.recording):
        from clients.bag import bag_topics, read_bag  # rosbags only when there is a bag to read
        data, alignment = read_bag(args.recording, bag_topics(args), args.align)
    else:
        data, alignment = read_recording(args.recording, progress=not args.quiet), None
    check_diagnosable(p, data, args.recording)
    diag = run_diagnosis(p, data, not args.quiet)
    report = build_report(data, diag)
    if alignment is not None:
        print(alignment.text)
        report["alignment"] = alignment.details
    report["elapsed_s"] = time.perf_counter() - t0
    print("\n".join(location_sentences(diag.location)))
    print(summary(report))
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
    if args.model_out:
        Path(args.model_out).write_text(fitted_model_text(diag, report, args.recording))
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
        allow_abbrev=False,  # `--model FILE` (serve's option) must not mean --model-out
        description="Compare the model with a SPEC §6 recording, locate the mismatch, fit a "
                    "library of physical effects, choose the simplest set that explains the data "
                    "to its noise, and write the report (SPEC §7), plots and a fitted model file.")
    sp.add_argument("recording", help="SPEC §6 CSV recording, or a rosbag2 bag (.mcap file or bag "
                                      "directory; see docs/rosbag.md)")
    sp.add_argument("--robot", help="robot TOML file, or the model file of an earlier diagnosis "
                    "(its robot part; its effects are looked for again); default: SPEC §1 "
                    "defaults")
    sp.add_argument("--report", help="write the JSON report here")
    sp.add_argument("--plots", help="write PNG plots into this directory")
    sp.add_argument("--rerun", help="write a Rerun .rrd file of measured/nominal/fitted shapes")
    sp.add_argument("--model-out", help="write the fitted model file (for hrm serve --model)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    add_bag_arguments(sp, align=True)
    sp.set_defaults(func=run)
