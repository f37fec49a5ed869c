"""Which effects the data support: greedy forward selection by BIC, confirmed on held-out
blocks, with a time delay judged on the holds.

Every model carries the tracker registration, so an effect is credited only with what a
rigid change of the tracker frame cannot explain, and the registration with nothing a
physical effect explains better.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..identify import SPECS, nominal_values, values_of
from ..params import RobotParams
from ..recording import Recording
from .fit import Fit, fit
from .noise import Noise

#: ΔBIC below which two explanations count as equally good.
BIC_TIE = 10.0
#: two fits tie on held-out data when their held-out SSEs differ by less than this
#: fraction of the lower one and by less than `HELD_TIE` of the improvement it makes over
#: the current model (so a large unexplained rest does not make every candidate tie)
HELD_SSE_TIE = 0.02
HELD_TIE = 0.05
#: a held command whose residual RMS stays above this (× noise) contradicts a time delay
HOLD_RMS = 2.0
#: a stiffness per joint is tried after the search, where the markers can show it
PER_JOINT = "joint_stiffness_per_joint"
#: the candidates of the search: the effect units' searched candidates (`cable_offset` took
#: a stiff joint's place and the constant friction law a plain capstan's on the test
#: recordings, so neither is searched yet)
SEARCHED = tuple(n for n, c in SPECS.items() if c.searched)
#: fewest held samples that can judge a delay
MIN_HOLDS = 10
#: input changes smaller than these count as held: commands (m), forces (N)
HELD_L, HELD_F = 1e-7, 1e-3


@dataclass
class Rejected:
    """An effect tried and not accepted: ΔBIC and held-out SSE change against the model it
    was added to (fit subsample), and why."""

    effect: str
    round: int
    delta_bic: float
    heldout_change: float
    reason: str


@dataclass
class Selection:
    """Outcome of the search: the accepted fits in order, each round's candidates, the
    tied alternatives per accepted effect and every rejected trial."""

    baseline: Fit
    steps: list[Fit]
    rounds: list[list[Fit]]
    alternatives: list[list[str]]
    rejected: list[Rejected] = field(default_factory=list)

    @property
    def final(self) -> Fit:
        """The accepted model (the baseline when nothing was accepted)."""
        return self.steps[-1] if self.steps else self.baseline


def held_samples(data: Recording, idx: np.ndarray, delay: float) -> np.ndarray:
    """(len(idx),) True where every input has been constant for at least 2τ + one sample
    interval: a measurement lag τ predicts no error there."""
    dL = np.abs(np.diff(data.L, axis=0)).max(axis=1) > HELD_L
    dF = np.abs(np.diff(data.F, axis=0)).max(axis=1) > HELD_F
    change = np.r_[True, dL | dF]
    last = np.maximum.accumulate(np.where(change, np.arange(len(data)), 0))
    dt = float(np.median(np.diff(data.t))) if len(data) > 1 else 0.0
    return (data.t[idx] - data.t[last[idx]]) >= 2 * delay + dt


def hold_rms(f: Fit, holds: np.ndarray) -> float | None:
    """RMS of the normalised residuals of fit `f` on held samples (None: too few)."""
    if holds.sum() < MIN_HOLDS or f.residual is None:
        return None
    r = f.residual[holds]
    n = np.count_nonzero(r)
    return float(np.sqrt(np.sum(r**2) / max(n, 1)))


def _delay_contradicted(f: Fit, data: Recording, idx: np.ndarray) -> str | None:
    """Why a fit whose newest effect is a time delay contradicts the holds, or None."""
    tau = float(values_of(f.names, f.values, "time_delay")[0])
    rms = hold_rms(f, held_samples(data, idx, tau))
    if rms is not None and rms > HOLD_RMS:
        return (f"a delay of {tau * 1e3:.1f} ms predicts no error once a command is held, but the "
                f"held samples keep {rms:.1f}× the noise")
    return None


def select_effects(
    p: RobotParams,
    data: Recording,
    idx: np.ndarray,
    train: np.ndarray,
    slide: np.ndarray,
    noise: Noise,
    candidates: Sequence[str] = SEARCHED,
    max_effects: int = 3,
    explained_rms: float = 1.03,
    shortlist: int = 7,
    progress: Callable[[int], None] | None = None,
    theta_start: np.ndarray | None = None,
) -> Selection:
    """Greedy forward selection of effects by BIC, confirmed on held-out samples.

    Each round fits every remaining candidate together with the effects accepted so far
    (after the first round only the `shortlist` best of the previous round).  A time
    delay whose held samples keep the error is not admissible (`_delay_contradicted`).
    The winner is the simplest admissible fit tied with the lowest BIC (within `BIC_TIE`)
    or the lowest held-out SSE (within `HELD_SSE_TIE` of it and `HELD_TIE` of its
    improvement); it is accepted when
    it lowers the BIC by more than `BIC_TIE` and the held-out SSE by more than 5 %.  The
    search stops when the held-out RMS falls below `explained_rms`.
    """
    current = fit(p, (), data, idx, train, slide, noise, progress=progress, theta_start=theta_start)
    baseline = current
    steps: list[Fit] = []
    rounds: list[list[Fit]] = []
    alternatives: list[list[str]] = []
    last_try: dict[str, Rejected] = {}
    pool = list(candidates)
    while len(steps) < max_effects and current.held_rms > explained_rms:
        trials = []
        for name in pool:
            if name in current.names:
                continue
            start = np.concatenate([current.values, nominal_values(p, [name])])
            trials.append(fit(p, (*current.names, name), data, idx, train, slide, noise, start,
                              current.registration, progress=progress,
                              theta_start=current.channels.theta))
        if not trials:
            break
        trials.sort(key=lambda f: f.bic)
        rounds.append(trials)
        k = len(rounds)

        def record(f: Fit, reason: str, k: int = k, current: Fit = current) -> None:
            last_try[f.names[-1]] = Rejected(
                f.names[-1], k, float(f.bic - current.bic),
                float(f.sse_held / max(current.sse_held, 1e-300) - 1.0), reason)

        admissible = []
        for f in trials:
            why = _delay_contradicted(f, data, idx) if f.names[-1] == "time_delay" else None
            if why:
                record(f, why)
            else:
                admissible.append(f)
        if not admissible:
            break
        lowest_bic, lowest_sse = admissible[0].bic, min(f.sse_held for f in admissible)
        gain = max(current.sse_held - lowest_sse, 0.0)
        window = min(HELD_SSE_TIE * lowest_sse, HELD_TIE * gain)
        tied = [f for f in admissible if f.bic < lowest_bic + BIC_TIE or f.sse_held <= lowest_sse + window]
        best = min(tied, key=lambda f: (f.n_params, f.bic))
        accepted = best.bic < current.bic - BIC_TIE and best.sse_held < 0.95 * current.sse_held
        for f in admissible:
            if f is best and accepted:
                continue
            if f in tied and f is not best and accepted:
                record(f, f"explains the data as well as {best.names[-1]}, which is simpler or scores better")
            elif f.bic >= current.bic - BIC_TIE:
                record(f, "does not lower the BIC by more than 10")
            else:
                record(f, "does not lower the held-out error by more than 5 %")
        if not accepted:
            break
        alternatives.append([f.names[-1] for f in tied if f is not best])
        last_try.pop(best.names[-1], None)
        steps.append(best)
        current = best
        pool = [f.names[-1] for f in trials if f is not best][:shortlist]
    if len(steps) >= 2:
        steps, alternatives = _prune(p, data, idx, train, slide, noise, steps, alternatives, progress)
        # rivals: first-round fits that would have been accepted alone
        runners_up = [f.names[-1] for f in rounds[0][:4] if f.bic < baseline.bic - BIC_TIE]
        steps, alternatives = _swap(p, data, idx, train, slide, noise, steps, alternatives,
                                    runners_up, progress)
    chosen = set(steps[-1].names) if steps else set()
    rejected = [r for name, r in last_try.items() if name not in chosen]
    return Selection(baseline, steps, rounds, alternatives, rejected)


def refit(
    p: RobotParams, names: Sequence[str], data: Recording, idx: np.ndarray, train: np.ndarray,
    slide: np.ndarray, noise: Noise, like: Fit, progress: Callable[[int], None] | None,
) -> Fit:
    """Fit `names`, starting from the values `like` has for them (nominal otherwise), its
    registration and its equilibria."""
    start = np.concatenate([
        values_of(like.names, like.values, n) if n in like.names else nominal_values(p, [n])
        for n in names]) if names else np.zeros(0)
    return fit(p, names, data, idx, train, slide, noise, start, like.registration,
               progress=progress, theta_start=like.channels.theta)


def chain(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, final: Fit, progress: Callable[[int], None] | None,
) -> list[Fit]:
    """The nested fits names[:1], names[:2], ... ending in `final` (for the evidence)."""
    return [*(refit(p, final.names[:i], data, idx, train, slide, noise, final, progress)
              for i in range(1, len(final.names))), final]


def _prune(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, steps: list[Fit], alternatives: list[list[str]],
    progress: Callable[[int], None] | None,
) -> tuple[list[Fit], list[list[str]]]:
    """Drop an effect that the others made redundant: refit without it and keep the
    smaller model when its BIC is no more than `BIC_TIE` worse."""
    final = steps[-1]
    for k, name in enumerate(final.names):
        keep = tuple(n for n in final.names if n != name)
        smaller = refit(p, keep, data, idx, train, slide, noise, final, progress)
        if smaller.bic <= final.bic + BIC_TIE:
            alts = [a for i, a in enumerate(alternatives) if i != k]
            return chain(p, data, idx, train, slide, noise, smaller, progress), alts
    return steps, alternatives


def _swap(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, steps: list[Fit], alternatives: list[list[str]], rivals: list[str],
    progress: Callable[[int], None] | None,
) -> tuple[list[Fit], list[list[str]]]:
    """Replace an accepted effect by a simpler rival (one of the first round's best) when
    the model with the rival is no more than `BIC_TIE` worse: the simplest explanation."""
    final = steps[-1]
    for k, name in enumerate(final.names):
        for rival in rivals:
            if rival in final.names or (SPECS[rival].size_for(p.n_joints)
                                        >= SPECS[name].size_for(p.n_joints)):
                continue
            names = tuple(rival if n == name else n for n in final.names)
            other = refit(p, names, data, idx, train, slide, noise, final, progress)
            if rival == "time_delay" and _delay_contradicted(other, data, idx):
                continue
            if other.bic <= final.bic + BIC_TIE:
                alts = [list(a) for a in alternatives]
                alts[k] = sorted({*alts[k], name} - {rival})
                return chain(p, data, idx, train, slide, noise, other, progress), alts
    return steps, alternatives


def per_joint_stiffness(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, sel: Selection, progress: Callable[[int], None] | None,
) -> Selection:
    """A stiffness per joint where the markers show that one joint differs: in place of an
    accepted uniform `joint_stiffness`, or added when the final model's held-out residual
    stays above 1.2× the noise; kept by the rule of every other effect (ΔBIC < -`BIC_TIE`, held-out SSE 5 %
    lower), recorded in `rejected` otherwise."""
    final = sel.final
    if noise.markers is None or PER_JOINT not in SPECS or PER_JOINT in final.names:
        return sel
    if "joint_stiffness" in final.names:
        names = tuple(PER_JOINT if n == "joint_stiffness" else n for n in final.names)
    elif final.held_rms > 1.2 and len(final.names) < 3:
        names = (*final.names, PER_JOINT)
    else:
        return sel
    start = np.concatenate([
        np.full(p.n_joints, float(values_of(final.names, final.values, "joint_stiffness")[0]))
        if n == PER_JOINT and "joint_stiffness" in final.names
        else nominal_values(p, [n]) if n == PER_JOINT else values_of(final.names, final.values, n)
        for n in names])
    other = fit(p, names, data, idx, train, slide, noise, start, final.registration,
                progress=progress, theta_start=final.channels.theta)
    if other.bic < final.bic - BIC_TIE and other.sse_held < 0.95 * final.sse_held:
        steps = chain(p, data, idx, train, slide, noise, other, progress)
        alternatives = sel.alternatives + [[]] * (len(steps) - len(sel.alternatives))
        return replace(sel, steps=steps, alternatives=alternatives)
    sel.rejected.append(Rejected(
        "joint_stiffness (per joint)", len(sel.rounds) + 1, float(other.bic - final.bic),
        float(other.sse_held / max(final.sse_held, 1e-300) - 1.0),
        "a stiffness per joint does not explain the data better than the model without it"))
    return sel
