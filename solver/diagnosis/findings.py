"""What makes a finding real (SPEC §7): the final model's effects re-tested one by one.

An effect of the final model is a finding when the data show it:

1. its parameters differ from nominal by at least `SIGNIFICANCE` (3) of their own
   standard deviations: |π − π₀|/σ for one parameter; for several, the χ² of π − π₀ on
   their covariance, read as the normal deviate of the same two-sided tail probability
   (2·Φ(−3) = 0.27 %), so one number says how far from nominal an effect is;
2. the final model without it, refitted, fits the held-out samples materially worse:
   the held-out SSE rises by more than the margin an effect must win by to be accepted
   (`select.HELD_GAIN`, the model with it lower by 5 %), and the BIC by more than
   `select.BIC_TIE`.

First an effect that reduces to a smaller one here is replaced by it (`reduced_model`,
`Candidate.contains`: gravity whose segments carry no mass is a tip weight, a constant tip
force like a force bias) unless what it adds lowers the held-out SSE by more than
`NESTED_GAIN` (2.5 %) and the BIC by more than `select.BIC_TIE`; the two are alternatives
when the data cannot tell them apart.  The test runs on the final model
(after the law is chosen) until every effect passes:
the failing effect whose removal costs least is dropped, the model is its removal fit,
and the rest are tested again.  Every dropped effect goes to `rejected` with its
reason.  The findings are ordered by what removing each costs (the rise of the held-out
SSE), the verdict first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import gammaln
from scipy.stats import chi2, norm

from .candidates import CANDIDATES
from .fit import Fit, fit_all
from .parameters import nominal_values, slice_of, values_of
from .problem import FitProblem
from .select import (
    BIC_TIE,
    HELD_GAIN,
    Alternative,
    Rejected,
    Selection,
    channel_rms,
    refit,
    refit_job,
    separated_by,
    tied,
)

#: a finding's parameters lie at least this many of their standard deviations from nominal
SIGNIFICANCE = 3.0
#: what a candidate adds to a smaller one it `contains` (gravity's segment masses to its tip
#: weight) is kept when it lowers the held-out SSE by more than this fraction (half an added
#: effect's margin: the two models share the rest) and the BIC by more than `BIC_TIE`
NESTED_GAIN = HELD_GAIN / 2


def significance(f: Fit, names: Sequence[str], p_nominal: np.ndarray) -> float:
    """How many standard deviations the parameters of candidates `names` in fit `f` lie from
    their nominal values `p_nominal` (concatenated in the order of `names`): |Δ|/σ for one
    parameter; for several the normal deviate z with 2·Φ(−z) = P(χ²_k > ΔᵀC⁺Δ), C their
    covariance block and k its rank."""
    idx = np.concatenate([np.arange(f.values.size)[slice_of(f.names, f.values.size, n)] for n in names])
    d = f.values[idx] - p_nominal
    C = f.covariance[np.ix_(idx, idx)]
    if d.size == 1:
        return float(abs(d[0]) / np.sqrt(C[0, 0])) if C[0, 0] > 0 else np.inf
    scale = np.sqrt(np.maximum(np.diag(C), 1e-300))  # a well-conditioned pseudo-inverse
    Cn = C / np.outer(scale, scale)
    k = int(np.linalg.matrix_rank(Cn, tol=1e-10))
    if k == 0:
        return np.inf
    q = float((d / scale) @ np.linalg.pinv(Cn, rcond=1e-10, hermitian=True) @ (d / scale))
    log_tail = float(chi2.logsf(q, k))
    if not np.isfinite(log_tail):  # far out: ln Γ(k/2, q/2)/Γ(k/2) ≈ (k/2 − 1)·ln(q/2) − q/2 − ln Γ(k/2)
        log_tail = (k / 2 - 1) * np.log(q / 2) - q / 2 - float(gammaln(k / 2))
    return _normal_deviate(log_tail + np.log(0.5))


def _normal_deviate(log_tail: float) -> float:
    """z with ln Φ(−z) = `log_tail`, also where Φ(−z) underflows (Mills' ratio,
    ln Φ(−z) ≈ −z²/2 − ln(z·√(2π)), iterated)."""
    if log_tail > -700:
        return float(norm.isf(np.exp(log_tail)))
    z = np.sqrt(-2 * log_tail)
    for _ in range(4):
        z = np.sqrt(-2 * (log_tail + np.log(z * np.sqrt(2 * np.pi))))
    return float(z)


@dataclass(frozen=True)
class Removal:
    """The final test of one effect of a model: its candidates there, how far from nominal
    its parameters are (standard deviations), the model refitted without it, the rise of
    the held-out SSE and of the BIC that removing it costs, and why it is not a finding
    (None: it is one)."""

    effect: str
    names: tuple[str, ...]
    sigma: float
    without: Fit
    heldout_cost: float
    bic_cost: float
    reason: str | None


def effects_of(names: Sequence[str]) -> list[str]:
    """The effects (SPEC §7 names) of candidates `names`, in their first order."""
    return list(dict.fromkeys(CANDIDATES[n].effect for n in names))


def removals(problem: FitProblem, model: Fit, baseline: Fit,
             progress: Callable[[int], None] | None = None) -> list[Removal]:
    """The final test of every effect of `model` (the model without effects is `baseline`)."""
    effects = effects_of(model.names)
    keeps = [tuple(n for n in model.names if CANDIDATES[n].effect != e) for e in effects]
    jobs = [refit_job(problem, keep, model) for keep in keeps if keep]
    refits = iter(fit_all(problem, jobs, progress))
    out = []
    for effect, keep in zip(effects, keeps, strict=True):
        without = next(refits) if keep else baseline
        names = tuple(n for n in model.names if n not in keep)
        z = significance(model, names, nominal_values(problem.robot, names))
        cost = without.sse_held / max(model.sse_held, 1e-300) - 1.0
        bic = without.bic - model.bic
        reason = None
        if z < SIGNIFICANCE:
            reason = (f"in the final model its parameters are {z:.1f} standard deviations from "
                      f"nominal (a finding needs {SIGNIFICANCE:.0f})")
        elif not model.sse_held < (1 - HELD_GAIN) * without.sse_held:
            reason = (f"removing it from the final model raises the held-out error by "
                      f"{100 * cost:.1f} % only (a finding needs {100 * HELD_GAIN / (1 - HELD_GAIN):.1f} %)")
        elif bic <= BIC_TIE:
            reason = (f"removing it from the final model raises the BIC by {bic:.0f} only (a "
                      f"finding needs {BIC_TIE:.0f})")
        out.append(Removal(effect, names, z, without, cost, bic, reason))
    return out


def reduced_model(
    problem: FitProblem, model: Fit, round_: int, progress: Callable[[int], None] | None = None,
) -> tuple[Fit, list[Rejected], dict[str, list[Alternative]]]:
    """`model` with every candidate that `contains` a smaller one (gravity: a force bias,
    its tip weight without segment masses) replaced by it unless what the larger adds is
    real: the smaller model fits the held-out samples worse (held-out SSE up by more than
    `NESTED_GAIN`'s margin) and its BIC is higher by more than `BIC_TIE`; a replaced
    candidate is the smaller one's alternative when the data cannot tell them apart
    (`tied`), else rejected."""
    rejected: list[Rejected] = []
    alternatives: dict[str, list[Alternative]] = {}
    for name in [n for n in model.names if CANDIDATES[n].contains]:
        for small in CANDIDATES[name].contains:
            if small in model.names:
                continue
            names = tuple(small if n == name else n for n in model.names)
            other = refit(problem, names, model, progress)
            if model.sse_held < (1 - NESTED_GAIN) * other.sse_held and other.bic - model.bic > BIC_TIE:
                continue
            dbic = float(model.bic - other.bic)
            if tied(model, other, problem):
                alternatives[small] = [Alternative(name, dbic, channel_rms(model, problem),
                                                   separated_by(small, name, problem))]
            else:
                rejected.append(Rejected(
                    name, round_, dbic, float(model.sse_held / max(other.sse_held, 1e-300) - 1.0),
                    f"the {CANDIDATES[small].effect} it reduces to here explains the data as well "
                    "with fewer parameters (what it adds is not a finding)"))
            model = other
            break
    return model, rejected, alternatives


def confirm_findings(problem: FitProblem, sel: Selection,
                     progress: Callable[[int], None] | None = None) -> Selection:
    """`sel` with its final model re-tested until every effect is a finding (`removals`),
    the dropped effects in `rejected` with the reason, the findings ordered by what
    removing each costs (held-out SSE, most first) with their nested fits as the steps."""
    model = sel.final
    rejected = list(sel.rejected)
    final_round = len(sel.rounds) + 1
    model, dropped, alternatives = reduced_model(problem, model, final_round, progress)
    rejected = [r for r in rejected if r.effect not in model.names] + dropped  # tried early, found now
    while model.names:
        tests = removals(problem, model, sel.baseline, progress)
        failing = [t for t in tests if t.reason is not None]
        if not failing:
            break
        worst = min(failing, key=lambda t: t.heldout_cost)
        rejected.append(Rejected(
            worst.effect, final_round, float(model.bic - worst.without.bic),
            float(model.sse_held / max(worst.without.sse_held, 1e-300) - 1.0), worst.reason))
        model = worst.without
    if not model.names:
        return replace(sel, steps=[], alternatives=[], rejected=rejected, confirmed={})
    order = [n for t in sorted(tests, key=lambda t: -t.heldout_cost) for n in t.names]
    alt_of = {s.names[-1]: a for s, a in zip(sel.steps, sel.alternatives, strict=True)}
    for small, alts in alternatives.items():
        if small in model.names:
            alt_of[small] = [*alt_of.get(small, []), *alts]
    if tuple(order) != model.names:
        model = replace(model, names=tuple(order),
                        values=np.concatenate([values_of(model.names, model.values, n) for n in order]),
                        std=np.concatenate([values_of(model.names, model.std, n) for n in order]),
                        covariance=_reordered(model, order))
    steps = sel.steps if model is sel.final else _steps(problem, model, progress)
    return replace(sel, steps=steps, alternatives=[list(alt_of.get(s.names[-1], [])) for s in steps],
                   rejected=rejected, confirmed={t.effect: t for t in tests})


def _steps(problem: FitProblem, model: Fit, progress: Callable[[int], None] | None) -> list[Fit]:
    """The nested fits ending in `model`, one step per candidate, except that candidates of
    one effect that do not combine (the terms of one `discovered` finding) share one step."""
    ends = [i + 1 for i, n in enumerate(model.names)
            if i + 1 == len(model.names) or CANDIDATES[n].combinable
            or CANDIDATES[model.names[i + 1]].effect != CANDIDATES[n].effect]
    jobs = [refit_job(problem, model.names[:e], model) for e in ends[:-1]]
    return [*fit_all(problem, jobs, progress), model]


def _reordered(model: Fit, order: Sequence[str]) -> np.ndarray:
    """The covariance of `model`'s π with its candidates in `order`."""
    idx = np.concatenate([np.arange(model.values.size)[slice_of(model.names, model.values.size, n)]
                          for n in order])
    return model.covariance[np.ix_(idx, idx)]
