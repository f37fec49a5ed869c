"""The whole diagnosis of one recording: `diagnose`.

1. the nominal model replayed on every sample (continuation);
2. outliers (jumps away from the neighbours) set aside as gaps, noise levels from the data;
3. held-out blocks stratified by motion, bending direction and load; the fits use every
   s-th sample (at most `max_fit_samples`);
4. the search over the effect library, every model with the tracker registration;
5. the dictionary's terms outside the library fitted like effects where the data ask
   for them (`discover`): on top of the library model, instead of it, or on top of its
   first steps; then the final model's effects re-tested one by one (`findings`): only
   real findings stay;
6. every accepted model replayed on every sample: held-out figures, improvements;
7. when the final model stays above twice the noise floor: where the rest lives, and the
   dictionary terms that would explain it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..effects import SLIDE_RULES, Effects
from ..params import RobotParams
from ..recording import Recording
from ..robust import robust_sigma
from ..sqp import kinematic_guess
from .discover import discover
from .findings import confirm_findings
from .fit import initial_registration, mapped
from .heldout import heldout_blocks, strata
from .inverse_statics import explain_residual
from .locate import locate, unexplained_location
from .noise import Noise, estimate_noise
from .outliers import point_outliers
from .parameters import physical_model, slide_keys
from .problem import FitProblem
from .replay import Channels, replay, slide_directions, warm_starts
from .select import Selection, choose_law, select_effects
from .stages import Stages
from .usable import check_diagnosable
from .workers import run_all

#: smallest position noise (m) the outlier test assumes: no tracker resolves better
OUTLIER_SIGMA_FLOOR = 1e-6
#: the final model explains the recording when every channel's held-out error is at most
#: this many times its noise floor (`heldout_excess`)
EXPLAINED = 2.0
#: at most this many outlier rows are listed
MAX_ROWS = 100


@dataclass
class Diagnosis:
    """Everything `hrm diagnose` reports.

    noise; nominal and fitted predictions on every sample (base frame); the tracker
    registration ν = (t, ρ) of the nominal (`baseline_registration`) and of the final
    model, with its std; the held-out mask; the search; the nominal model's location;
    the fitted physical model; the measured data with outliers set to `nan` (`measured`)
    and the outlier mask; sample counts; held-out mean tip errors of the nominal model and
    of each accepted step, from full replays; whether the final model leaves more than
    the noise (and by how much per channel), where, and the dictionary terms that would
    explain it; the seconds each stage took.
    """

    noise: Noise
    nominal: Channels
    fitted: Channels
    baseline_registration: np.ndarray
    registration: np.ndarray
    registration_std: np.ndarray
    heldout: np.ndarray
    selection: Selection
    location: dict[str, object]
    robot: RobotParams
    effects: Effects
    measured: Recording
    outliers: np.ndarray
    samples: dict[str, object]
    chain_heldout: list[float]
    unexplained: bool = False
    unexplained_location: dict[str, object] | None = None
    candidates: list[dict[str, object]] = field(default_factory=list)
    excess: dict[str, float] = field(default_factory=dict)
    #: wall-clock seconds per stage (`Stages`)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def nominal_tracker(self) -> Channels:
        """The nominal prediction in the tracker frame (its own registration)."""
        return mapped(self.nominal, self.baseline_registration)

    @property
    def fitted_tracker(self) -> Channels:
        """The fitted prediction in the tracker frame."""
        return mapped(self.fitted, self.registration)


def remove_outliers(data: Recording, nominal: Channels) -> tuple[Recording, np.ndarray]:
    """`data` with outlying tip and marker points set to `nan`, and the mask of samples
    that had one (`outliers.point_outliers` against the nominal model)."""
    s = max(robust_sigma(data.tip - nominal.tip), OUTLIER_SIGMA_FLOOR)
    bad_tip = point_outliers(data.tip, nominal.tip, s)
    tip = np.where(bad_tip[:, None], np.nan, data.tip)
    bad = bad_tip.copy()
    markers = data.markers
    if markers is not None:
        sm = max(robust_sigma((markers - nominal.markers).reshape(len(data), -1)), OUTLIER_SIGMA_FLOOR)
        bad_m = point_outliers(markers, nominal.markers, sm)
        markers = np.where(bad_m[:, :, None], np.nan, markers)
        bad |= bad_m.any(axis=1)
    return data.with_measured(tip, markers, data.T), bad


def fit_subsample(n_samples: int, max_fit_samples: int) -> np.ndarray:
    """Every s-th sample, s chosen so that at most `max_fit_samples` remain."""
    return np.arange(0, n_samples, max(1, int(np.ceil(n_samples / max_fit_samples))))


def heldout_tip_error(data: Recording, pred: Channels, held: np.ndarray) -> float:
    """Mean tip error (m) over held-out samples with a measured tip (outliers excluded)."""
    err = np.linalg.norm(data.tip - pred.tip, axis=1)
    use = held & np.isfinite(err)
    return float(err[use].mean()) if use.any() else float("nan")


def heldout_excess(data: Recording, pred: Channels, held: np.ndarray, noise: Noise) -> dict[str, float]:
    """Held-out error of each measured channel over its noise floor: mean tip error and mean
    marker error over 2σ√(2/π), tension RMS error over σ_T (1 = noise)."""
    floor = 2 * np.sqrt(2 / np.pi)
    out = {"tip": heldout_tip_error(data, pred, held) / noise.tip_floor}
    if noise.markers is not None:
        err = np.linalg.norm(data.markers[held] - pred.markers[held], axis=2)
        out["markers"] = float(np.nanmean(err)) / (floor * noise.markers)
    if noise.tensions is not None:
        dT = data.T[held] - pred.tensions[held]
        out["tensions"] = float(np.sqrt(np.nanmean(dT**2))) / noise.tensions
    return out


def _samples(data: Recording, outliers: np.ndarray) -> dict[str, object]:
    """SPEC §7 `samples`."""
    rows = data.rows[outliers]
    return {"total": data.total_rows, "used": len(data), "skipped_rows": len(data.skipped_rows),
            "missing_tip": int(data.tip_missing.sum()), "outliers": int(outliers.sum()),
            "outlier_rows": [int(r) for r in rows[:MAX_ROWS]]}


def diagnose(
    p: RobotParams,
    data: Recording,
    max_fit_samples: int = 140,
    progress: Callable[[int], None] | None = None,
) -> Diagnosis:
    """Baseline, location, attribution, registration and the fitted model for `data`;
    ValueError (`check_diagnosable`) for a recording it cannot judge."""
    check_diagnosable(p, data)
    stages = Stages()
    N = len(data)
    every = np.arange(N)
    use_m = data.markers is not None and bool(np.isfinite(data.markers).any())
    use_T = data.T is not None and bool(np.isfinite(data.T).any())
    slide0 = slide_directions(data.L)
    nominal = replay(p, (), np.zeros(0), data, every, slide0, False, use_m, progress).channels
    slide = slide_directions(data.L, p, nominal.theta, nominal.tensions)
    stages.done("nominal replay")
    # outliers and noise against the nominal model in a first guess of the tracker frame
    # (equal weights), so that a large registration does not read as model motion
    rough = Noise(1.0, 1.0 if use_m else None, None)
    seen = mapped(nominal, initial_registration(data, every, np.ones(N, dtype=bool), nominal, rough))
    clean, outliers = remove_outliers(data, seen)
    if not use_m:
        clean = clean.with_measured(clean.tip, None, clean.T)
    if not use_T:
        clean = clean.with_measured(clean.tip, clean.markers, None)
    noise = estimate_noise(clean, seen, use_m, use_T)
    held = heldout_blocks(strata(np.array([kinematic_guess(p, x) for x in data.L]), data.F))
    idx = fit_subsample(N, max_fit_samples)
    train = ~held[idx]
    stages.done("outliers, noise, held-out blocks")
    problem = FitProblem(p, clean, idx, train, slide, noise)
    sel = select_effects(problem, progress=progress, theta_start=nominal.theta[idx])
    stages.done("search")
    slides = dict(zip(SLIDE_RULES, (slide, slide0), strict=True))
    sel, rule = choose_law(problem, sel, slides, progress)
    problem = problem.with_slide(slides[rule])
    slide = problem.slide
    if slide_keys(sel.final.names):
        stages.done("friction law and slide rule")
    sel = discover(problem, sel, progress)
    stages.done("discovered terms")
    sel = confirm_findings(problem, sel, progress)
    stages.done("findings re-tested")
    final = sel.final
    keys = slide_keys(final.names)
    robot, effects = physical_model(p, final.names, final.values)
    effects = effects.replace(**dict.fromkeys(keys, rule))
    if effects.discovered:  # the live estimator runs the drifts as at the recording's end
        effects = effects.replace(discovered_frozen_at=float(data.t[-1] - data.t[0]))
    base_nu = sel.baseline.registration
    chain_held = [heldout_tip_error(clean, mapped(nominal, base_nu), held)]
    fitted = nominal
    for step, rep in zip(sel.steps, run_all(replay, [
            ((p, step.names, step.values, clean, every, slide, False, use_m),
             {"theta_start": warm_starts(nominal.theta, idx, step.channels.theta)})
            for step in sel.steps], progress), strict=True):
        fitted = rep.channels
        chain_held.append(heldout_tip_error(clean, mapped(fitted, step.registration), held))
    stages.done("full replays of the accepted models")
    diag = Diagnosis(noise, nominal, fitted, base_nu, final.registration, final.registration_std,
                     held, sel, locate(p, clean, mapped(nominal, base_nu)), robot, effects, clean,
                     outliers, _samples(data, outliers), chain_held)
    diag.excess = heldout_excess(clean, diag.fitted_tracker, held, noise)
    if max(diag.excess.values()) > EXPLAINED:
        diag.unexplained = True
        diag.candidates = explain_residual(problem, final)
        where = unexplained_location(locate(p, clean, diag.fitted_tracker), noise, chain_held[-1],
                                     diag.excess, diag.candidates)
        where["candidates"] = diag.candidates
        if diag.candidates:
            where["text"] += " Terms that would explain the rest: " + "; ".join(
                f"{c['meaning']} ({c['value']:.3g} {c['unit']}, {100 * c['explained']:.0f} % of "
                "the residual)" for c in diag.candidates) + "."
        diag.unexplained_location = where
    stages.done("location and verdict")
    diag.timings = stages.seconds
    return diag

