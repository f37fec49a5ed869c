"""Which effects the data support: greedy forward selection by BIC, confirmed on held-out
blocks, each effect on its own evidence; ties only where the data cannot tell two
explanations apart (`tied`).

Every model carries the tracker registration, so an effect is credited only with what a
rigid change of the tracker frame cannot explain, and the registration with nothing a
physical effect explains better.  An effect of one cable or one joint is tried where the
residual points there (`located`); no fit may lower one measured channel's error by
raising another's (`_channel_worsened`); a candidate's own test may contradict its fit
(`Candidate.contradiction`: a time delay is judged on the holds, where a lag predicts no
error); an effect's law and slide rule are chosen together once it is found (`choose_law`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from typing import TYPE_CHECKING

import numpy as np

from ..params import RobotParams
from .candidates import CANDIDATES, Change
from .fit import Fit, Job, fit, fit_all
from .inverse_statics import explain_residual
from .locate import diverging_joint, offset_cable
from .parameters import nominal_values, values_of
from .problem import FitProblem
from .registration import map_points

if TYPE_CHECKING:
    from .findings import Removal

#: ΔBIC margin: an effect is accepted when it lowers the BIC by more than this, and two
#: explanations can tie only when their BICs are closer than this
BIC_TIE = 10.0
#: an effect is accepted when it lowers the held-out SSE by more than this fraction; no
#: measured channel's held-out SSE may rise by more
HELD_GAIN = 0.05
#: a channel's held-out error is within its noise when its RMS (normalised by the noise σ)
#: is at most this, the level at which the diagnosis calls a recording explained
#: (`pipeline.EXPLAINED`)
WITHIN_NOISE = 2.0
#: the candidates of the search: the effect units' searched candidates; those `located`
#: at a cable or a joint only where the current model's residual points there (`located`)
SEARCHED = tuple(n for n, c in CANDIDATES.items() if c.searched)


@dataclass
class Rejected:
    """An effect tried and not accepted: ΔBIC and held-out SSE change against the model it
    was added to (fit subsample), and why."""

    effect: str
    round: int
    delta_bic: float
    heldout_change: float
    reason: str


@dataclass(frozen=True)
class Alternative:
    """An explanation the data cannot tell apart from a finding (`tied`): its candidate, its
    BIC minus the finding's, each channel's held-out RMS (1 = noise) and the measurement
    that would separate the two (`separated_by`)."""

    name: str
    delta_bic: float
    heldout: dict[str, float]
    separated_by: str


@dataclass
class Selection:
    """Outcome of the search: the accepted fits in order, each round's candidates, the
    tied alternatives per accepted effect and every rejected trial."""

    baseline: Fit
    steps: list[Fit]
    rounds: list[list[Fit]]
    alternatives: list[list[Alternative]]
    rejected: list[Rejected] = field(default_factory=list)
    #: the final test of each finding, by effect (`findings.confirm_findings`)
    confirmed: dict[str, Removal] = field(default_factory=dict)

    @property
    def final(self) -> Fit:
        """The accepted model (the baseline when nothing was accepted)."""
        return self.steps[-1] if self.steps else self.baseline


def _channel_columns(problem: FitProblem, width: int) -> dict[str, slice]:
    """The residual's columns of each measured channel: tip 3, markers 3 per marker,
    tensions 4 (`width` columns in all)."""
    noise = problem.noise
    out = {"tip": slice(0, 3)}
    if noise.markers is not None:
        out["markers"] = slice(3, width - (4 if noise.tensions is not None else 0))
    if noise.tensions is not None:
        out["tensions"] = slice(width - 4, width)
    return out


def channel_sse(f: Fit, problem: FitProblem) -> dict[str, float]:
    """Held-out SSE of the normalised residuals of fit `f` per measured channel."""
    r = f.residual[problem.held]
    return {k: float(np.sum(r[:, c] ** 2)) for k, c in _channel_columns(problem, r.shape[1]).items()}


def channel_rms(f: Fit, problem: FitProblem) -> dict[str, float]:
    """Held-out RMS of the normalised residuals of fit `f` per measured channel (1 = noise;
    missing measurements left out)."""
    r = f.residual[problem.held]
    return {k: float(np.sqrt(np.sum(r[:, c] ** 2) / max(np.count_nonzero(r[:, c]), 1)))
            for k, c in _channel_columns(problem, r.shape[1]).items()}


def tied(a: Fit, b: Fit, problem: FitProblem) -> bool:
    """True when the data cannot tell fits `a` and `b` apart: their BICs within `BIC_TIE`
    and every measured channel's held-out error within its noise (`WITHIN_NOISE`) in both.
    Outside a tie the evidence decides (parsimony is in the BIC already)."""
    if abs(a.bic - b.bic) >= BIC_TIE or a.residual is None or b.residual is None:
        return False
    return all(max(channel_rms(f, problem).values()) <= WITHIN_NOISE for f in (a, b))


def separated_by(name: str, rival: str, problem: FitProblem) -> str:
    """The measurement that would tell candidate `name` from `rival`: what either candidate
    says (`Candidate.separated_by`, by the other's effect), else the channels this
    recording lacks."""
    a, b = CANDIDATES[name], CANDIDATES[rival]
    said = a.separated_by.get(b.effect) or b.separated_by.get(a.effect)
    if said:
        return said
    data = problem.recording
    missing = [what for what, absent in (
        ("markers along the body", problem.noise.markers is None),
        ("cable tensions", problem.noise.tensions is None),
        ("tip loads at several bends", float(np.ptp(data.F, axis=0).max()) < 1e-3 if len(data) else True))
        if absent]
    return " or ".join(missing) if missing else "a recording over wider bends and loads"


def alternative(f: Fit, best: Fit, problem: FitProblem) -> Alternative:
    """Fit `f`, tied with `best`, as an alternative to `best`'s newest effect."""
    return Alternative(f.names[-1], float(f.bic - best.bic), channel_rms(f, problem),
                       separated_by(best.names[-1], f.names[-1], problem))


def _channel_worsened(f: Fit, current: Fit, problem: FitProblem) -> str | None:
    """Why fit `f` explains one measured channel at the expense of another, or None: the
    channels are separate measurements of one physics, so an effect may not raise any
    channel's held-out SSE by more than `HELD_GAIN` (the margin an effect must win by)."""
    if f.residual is None or current.residual is None:
        return None
    before, after = channel_sse(current, problem), channel_sse(f, problem)
    worse = {k: after[k] / max(before[k], 1e-300) - 1.0 for k in before}
    k = max(worse, key=worse.get)
    if len(worse) > 1 and worse[k] > HELD_GAIN:
        return (f"it explains one measured channel at the expense of another: the {k} held-out "
                f"error rises by {100 * worse[k]:.0f} %")
    return None


def contradiction(f: Fit, problem: FitProblem) -> str | None:
    """Why the newest effect of fit `f` contradicts the data by its own test
    (`Candidate.contradiction`), or None."""
    c = CANDIDATES[f.names[-1]]
    if c.contradiction is None:
        return None
    return c.contradiction(values_of(f.names, f.values, c.name), f, problem)


def located(problem: FitProblem, f: Fit) -> set[str]:
    """Where the residual of fit `f` points: "cable" when one cable's tension is off, "joint"
    when one joint is unlike the others.  A cable's zeroing error shows in that cable's
    tension residual, the same at every pose: the mean tension residual of one cable over
    the training samples, the common mode (`pretension`'s) removed, exceeds twice the
    tension noise (`locate.offset_cable`).  A joint shows in the markers, whose mean error
    grows after it by more than twice their noise floor (`locate.diverging_joint`).  And
    either shows in the inverse statics of the residual (`inverse_statics.explain_residual`):
    a term of the sparse fit that is a tension offset of one cable, or a moment at one joint."""
    out: set[str] = set()
    ch = f.channels
    if ch is None:
        return out
    data, idx, train, noise = problem.recording, problem.samples, problem.train, problem.noise
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if noise.tensions is not None:
            mean = np.nan_to_num(np.nanmean(data.T[idx][train] - ch.tensions[train], axis=0))
            if offset_cable(mean - mean.mean(), noise.tensions) is not None:
                out.add("cable")
        if noise.markers is not None and ch.markers.size:
            err = np.linalg.norm(data.markers[idx][train] - map_points(ch.markers[train], f.registration),
                                 axis=2)
            if diverging_joint(np.nan_to_num(np.nanmean(err, axis=0)), noise.markers) is not None:
                out.add("joint")
    for term in explain_residual(problem, f):
        if term["term"].endswith("_tension"):
            out.add("cable")
        elif term["joint"] is not None:
            out.add("joint")
    return out


def excluded(name: str, names: Sequence[str]) -> bool:
    """True when a model with `names` cannot take candidate `name`: it is in, another
    candidate of its unit is (unless the unit's candidates combine, `Candidate.combinable`),
    or one of its unit that sets a key it sets (`_clash`)."""
    c = CANDIDATES[name]
    return name in names or any(_clash(name, n) for n in names) or (
        not c.combinable and any(CANDIDATES[n].effect == c.effect for n in names))


@cache
def _keys(name: str) -> frozenset[str]:
    """The robot-file and `[effects]` keys candidate `name` sets."""
    change = Change()
    CANDIDATES[name].realise(nominal_values(RobotParams(), [name]), RobotParams(), change)
    return frozenset(change.robot) | frozenset(change.effects)


def _clash(a: str, b: str) -> bool:
    """True when candidates a and b of one unit set one key (a friction force placed two
    ways: the constant and lumped laws), so one model cannot hold both (candidates of two
    units may add to one input: gravity's tip weight and a force bias)."""
    return CANDIDATES[a].effect == CANDIDATES[b].effect and bool(_keys(a) & _keys(b))


def select_effects(
    problem: FitProblem,
    candidates: Sequence[str] = SEARCHED,
    max_effects: int = 3,
    explained_rms: float = 1.03,
    shortlist: int = 7,
    progress: Callable[[int], None] | None = None,
    theta_start: np.ndarray | None = None,
) -> Selection:
    """Greedy forward selection of effects by BIC, confirmed on held-out samples.

    Each round fits every remaining candidate together with the effects accepted so far
    (after the first round only the `shortlist` best of the previous round, and the
    located candidates where the residual now points at them, `located`).  A fit its
    candidate's own test contradicts is not admissible (`contradiction`).
    The winner is the admissible fit of the lowest BIC (the evidence decides; parsimony is
    in the BIC); the fits the data cannot tell from it (`tied`) are its alternatives.  It
    is accepted when it lowers the BIC by more than `BIC_TIE` and the held-out SSE by more
    than 5 %.  The search stops when the held-out RMS falls below `explained_rms`.  The
    accepted model is then re-tested effect by effect (`findings.confirm_findings`).
    """
    current = fit(problem, (), progress=progress, theta_start=theta_start)
    baseline = current
    steps: list[Fit] = []
    rounds: list[list[Fit]] = []
    alternatives: list[list[Alternative]] = []
    last_try: dict[str, Rejected] = {}
    pool = list(candidates)
    while len(steps) < max_effects and current.held_rms > explained_rms:
        where = located(problem, current) if any(CANDIDATES[n].located for n in candidates) else set()
        trials = fit_all(problem, [
            refit_job(problem, (*current.names, name), current)
            for name in pool
            if not excluded(name, current.names) and CANDIDATES[name].located in (None, *where)],
            progress)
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
            why = contradiction(f, problem) or _channel_worsened(f, current, problem)
            if why:
                record(f, why)
            else:
                admissible.append(f)
        if not admissible:
            break
        best = admissible[0]
        ties = [f for f in admissible[1:] if tied(f, best, problem)]
        accepted = best.bic < current.bic - BIC_TIE and best.sse_held < (1 - HELD_GAIN) * current.sse_held
        for f in admissible:
            if f is best and accepted:
                continue
            if any(f is t for t in ties) and accepted:
                record(f, f"the data cannot tell it from {best.names[-1]} (ΔBIC {f.bic - best.bic:+.0f}, "
                          "every channel within its noise): its alternative")
            elif accepted and f.bic < current.bic - BIC_TIE:
                record(f, f"{best.names[-1]} explains the data better (ΔBIC {f.bic - best.bic:+.0f})")
            elif f.bic >= current.bic - BIC_TIE:
                record(f, "does not lower the BIC by more than 10")
            else:
                record(f, "does not lower the held-out error by more than 5 %")
        if not accepted:
            break
        alternatives.append([alternative(f, best, problem) for f in ties])
        last_try.pop(best.names[-1], None)
        steps.append(best)
        current = best
        pool = [f.names[-1] for f in trials if f is not best][:shortlist]
        pool += [n for n in candidates if CANDIDATES[n].located and n not in pool]
    if len(steps) >= 2:
        # rivals: first-round fits that would have been accepted alone
        runners_up = [f.names[-1] for f in rounds[0][:4] if f.bic < baseline.bic - BIC_TIE]
        steps, alternatives = _swap(problem, steps, alternatives, runners_up, progress)
    chosen = set(steps[-1].names) if steps else set()
    rejected = [r for name, r in last_try.items() if name not in chosen]
    return Selection(baseline, steps, rounds, alternatives, rejected)


def refit(
    problem: FitProblem, names: Sequence[str], like: Fit, progress: Callable[[int], None] | None,
) -> Fit:
    """Fit `names`, starting from the values `like` has for them (nominal otherwise), its
    registration and its equilibria."""
    job = refit_job(problem, names, like)
    return fit(problem, job.names, job.start, job.registration, progress=progress,
               theta_start=job.theta_start)


def refit_job(problem: FitProblem, names: Sequence[str], like: Fit, slide: np.ndarray | None = None) -> Job:
    """The `refit` of `names` like `like` as a `Job` (for `fit_all`), with its own `slide`."""
    start = np.concatenate([
        values_of(like.names, like.values, n) if n in like.names else nominal_values(problem.robot, [n])
        for n in names]) if names else np.zeros(0)
    return Job(tuple(names), start, like.registration, like.channels.theta, slide)


def chain(problem: FitProblem, final: Fit, progress: Callable[[int], None] | None) -> list[Fit]:
    """The nested fits names[:1], names[:2], ... ending in `final` (for the evidence)."""
    return [*fit_all(problem, [refit_job(problem, final.names[:i], final)
                               for i in range(1, len(final.names))], progress), final]


def _swap(
    problem: FitProblem, steps: list[Fit], alternatives: list[list[str]], rivals: list[str],
    progress: Callable[[int], None] | None,
) -> tuple[list[Fit], list[list[str]]]:
    """Replace an accepted effect by a rival no larger (one of the first round's best) when
    the model with the rival has the lower BIC, by more than `BIC_TIE` for a rival of as
    many parameters (the greedy order may have taken the effect first, alone the better
    fit, where the rival explains the data better beside the effects found after it, and
    the effect refitted from the rival's fit must lose to it as well: a better optimum of
    the effects beside them is kept, not credited to the rival); it is then the rival's
    alternative when the two are `tied`."""
    final = steps[-1]
    n_joints = problem.robot.n_joints
    for k, name in enumerate(final.names):
        for rival in rivals:
            size, own = CANDIDATES[rival].size_for(n_joints), CANDIDATES[name].size_for(n_joints)
            if rival in final.names or size > own:
                continue
            names = tuple(rival if n == name else n for n in final.names)
            other = refit(problem, names, final, progress)
            c = CANDIDATES[rival]
            if c.contradiction is not None and c.contradiction(
                    values_of(other.names, other.values, rival), other, problem):
                continue
            if size == own and other.bic < final.bic - BIC_TIE:
                # the rival's fit may only have moved the effects beside it to a better
                # optimum: the effect refitted from there must lose to the rival too
                back = refit(problem, final.names, other, progress)
                if back.bic < other.bic + BIC_TIE:
                    if back.bic < final.bic:  # the same model at a better optimum
                        return chain(problem, back, progress), alternatives
                    continue
            if other.bic < final.bic - (BIC_TIE if size == own else 0.0):
                alts = [list(a) for a in alternatives]
                alts[k] = [a for a in alts[k] if a.name != rival]
                if tied(final, other, problem):
                    rms = channel_rms(final, problem)
                    alts[k].append(Alternative(name, float(final.bic - other.bic), rms,
                                               separated_by(rival, name, problem)))
                return chain(problem, other, progress), alts
    return steps, alternatives


def laws_of(effect: str) -> dict[str, str]:
    """The laws of `effect` the diagnosis chooses among (SPEC §7 `law`; its `searched`
    candidates), each with the candidate that fits it."""
    return {c.law: c.name for c in CANDIDATES.values()
            if c.effect == effect and c.law is not None and c.searched}


def with_variants(
    problem: FitProblem, chosen: Fit, rejected: list[Rejected], round_: int,
    progress: Callable[[int], None] | None,
) -> tuple[Fit, list[Rejected]]:
    """`chosen` with each candidate's `variants` (same parameters, another rule of its unit:
    lumped friction that also holds a slack cable) tried in its place, kept when that
    lowers the BIC by more than `BIC_TIE` (the SSE, as for a slide rule); the one not kept
    is listed as rejected."""
    rejected = list(rejected)
    for name in [n for n in chosen.names if CANDIDATES[n].variants]:
        for twin in CANDIDATES[name].variants:
            names = tuple(twin if n == name else n for n in chosen.names)
            other = fit(problem, names, chosen.values.copy(), chosen.registration, progress=progress,
                        theta_start=chosen.channels.theta)
            keep = other.bic < chosen.bic - BIC_TIE
            loser, winner = (chosen, other) if keep else (other, chosen)
            lost = name if keep else twin
            rejected.append(Rejected(
                lost, round_, float(loser.bic - winner.bic),
                float(loser.sse_held / max(winner.sse_held, 1e-300) - 1.0),
                f"explains the data worse than {twin if keep else name} (its other rule)"))
            if keep:
                chosen = other
                break
    return chosen, rejected


def choose_law(
    problem: FitProblem, sel: Selection, slides: dict[str, np.ndarray],
    progress: Callable[[int], None] | None,
) -> tuple[Selection, str]:
    """The law and slide rule of an effect with several laws (`Candidate.law`: friction's
    capstan, constant and lumped) in a selection that found it, decided by the data: the
    model is refitted with each law under each slide rule (`slides`, the first the
    default).  A law takes another slide rule when that lowers its BIC by more than
    `BIC_TIE` (same parameters, so the BIC compares SSE); the law of the lowest BIC wins,
    another is an alternative when the data cannot tell it from the winner (`tied`: where
    tensions and loads barely vary the hysteresis laws look alike: the capstan's grows with
    the tension and the wrap, the force laws' do not; the constant force is shared by the
    holes, the lumped one acts on the whole cable).  The winner and the best other law it
    does not `_clash` with (capstan with either force law) are kept together, when the laws
    are `combinable`, by the rule of every effect added to a model (ΔBIC < -`BIC_TIE`,
    held-out SSE 5 % lower);
    the partner is then not listed as rejected.  Last, each chosen law's `variants` are
    tried in its place (`with_variants`: lumped friction that also holds a slack cable).
    Returns the selection ending in the chosen model and its slide rule."""
    rules = list(slides)
    final = sel.final
    family = [n for n in final.names if CANDIDATES[n].law is not None]
    if not family:
        return sel, rules[0]
    effect = CANDIDATES[family[0]].effect
    laws = laws_of(effect)
    family = [n for n in final.names if CANDIDATES[n].effect == effect]
    k = final.names.index(family[0])
    rest = [n for n in final.names if n not in family]

    def names_of(*chosen: str) -> tuple[str, ...]:
        return (*rest[:k], *(laws[law] for law in chosen), *rest[k:])

    combos = [(law, rule) for law in laws for rule in rules]
    todo = [c for c in combos if not (names_of(c[0]) == final.names and c[1] == rules[0])]
    done = dict(zip(todo, fit_all(problem, [refit_job(problem, names_of(law), final, slides[rule])
                                            for law, rule in todo], progress), strict=True))
    fits = {c: done.get(c, final) for c in combos}

    def rule_of(law: str) -> str:
        other = min(rules[1:], key=lambda r: fits[law, r].bic, default=rules[0])
        return other if fits[law, other].bic < fits[law, rules[0]].bic - BIC_TIE else rules[0]

    by_law = {law: fits[law, rule_of(law)] for law in laws}
    law = min(by_law, key=lambda name: by_law[name].bic)
    chosen, rule = by_law[law], rule_of(law)
    others = sorted((o for o in laws if o != law), key=lambda o: by_law[o].bic)
    rejected = [r for r in sel.rejected if r.effect not in laws.values()]
    ties = [o for o in others if tied(by_law[o], chosen, problem)]

    def reject(name: str, f: Fit, reason: str) -> None:
        rejected.append(Rejected(
            name, len(sel.rounds) + 1, float(f.bic - chosen.bic),
            float(f.sse_held / max(chosen.sse_held, 1e-300) - 1.0), reason))

    for other in others:
        if other not in ties:
            reject(laws[other], by_law[other], f"the {other} law of {effect} explains the data worse "
                   f"than the {law} law")
    ruled = problem.with_slide(slides[rule])
    other = next((o for o in others if not _clash(laws[law], laws[o])), None)
    if other is not None and CANDIDATES[laws[law]].combinable:
        names = names_of(*(o for o in laws if o in (law, other)))
        start = np.concatenate([
            values_of(by_law[law].names, by_law[law].values, n) if n in by_law[law].names
            else values_of(by_law[other].names, by_law[other].values, n) for n in names])
        both = fit(ruled, names, start, chosen.registration,
                   progress=progress, theta_start=chosen.channels.theta)
        if both.bic < chosen.bic - BIC_TIE and both.sse_held < (1 - HELD_GAIN) * chosen.sse_held:
            chosen, ties = both, []
            rejected = [r for r in rejected if r.effect != laws[other]]
        else:
            reject(f"{laws[other]} (with {laws[law]})", both,
                   f"the {law} and {other} laws of {effect} together do not explain the data "
                   "better than one")
    chosen, rejected = with_variants(ruled, chosen, rejected, len(sel.rounds) + 1, progress)
    steps = sel.steps if chosen is final else chain(ruled, chosen, progress)
    alt_of = {s.names[-1]: a for s, a in zip(sel.steps, sel.alternatives, strict=True)}
    law_alt = [a for a in alt_of.get(family[0], []) if a.name not in laws.values()] + [
        Alternative(laws[o], float(by_law[o].bic - chosen.bic), channel_rms(by_law[o], problem),
                    separated_by(chosen.names[k], laws[o], problem)) for o in ties]
    alternatives = [law_alt if s.names[-1] == chosen.names[k] else list(alt_of.get(s.names[-1], []))
                    for s in steps]
    return replace(sel, steps=steps, alternatives=alternatives, rejected=rejected), rule
