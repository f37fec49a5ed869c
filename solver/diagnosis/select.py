"""Which effects the data support: greedy forward selection by BIC, confirmed on held-out
blocks, each effect on its own evidence.

Every model carries the tracker registration, so an effect is credited only with what a
rigid change of the tracker frame cannot explain, and the registration with nothing a
physical effect explains better.  An effect of one cable or one joint is tried where the
residual points there (`located`); no fit may lower one measured channel's error by
raising another's (`_channel_worsened`); a time delay is judged on the holds, where a lag
predicts no error (`_delay_contradicted`); the friction law and slide rule are chosen
together once friction is found (`friction_law`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..identify import SPECS, nominal_values, values_of
from ..params import RobotParams
from ..recording import Recording
from .fit import Fit, Job, fit, fit_all
from .inverse_statics import explain_residual
from .locate import diverging_joint, offset_cable
from .noise import Noise
from .registration import map_points

#: ΔBIC below which two explanations count as equally good.
BIC_TIE = 10.0
#: two fits tie on held-out data when their held-out SSEs differ by less than this
#: fraction of the lower one and by less than `HELD_TIE` of the improvement it makes over
#: the current model (so a large unexplained rest does not make every candidate tie)
HELD_SSE_TIE = 0.02
HELD_TIE = 0.05
#: an effect is accepted when it lowers the held-out SSE by more than this fraction; no
#: measured channel's held-out SSE may rise by more
HELD_GAIN = 0.05
#: a held command whose residual RMS stays above this (× noise) contradicts a time delay
HOLD_RMS = 2.0
#: the candidates of the search: the effect units' searched candidates; those `located`
#: at a cable or a joint only where the current model's residual points there (`located`)
SEARCHED = tuple(n for n, c in SPECS.items() if c.searched)
#: units whose candidates may be fitted together (friction: capstan and constant = `both`);
#: of any other unit a model holds one candidate (uniform or per-joint stiffness)
COMBINABLE = ("cable_friction",)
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


def channel_sse(f: Fit, train: np.ndarray, noise: Noise) -> dict[str, float]:
    """Held-out SSE of the normalised residuals of fit `f` per measured channel (the
    residual's columns: tip 3, markers 3 per marker, tensions 4)."""
    r = f.residual[~train]
    out = {"tip": 3}
    if noise.markers is not None:
        out["markers"] = r.shape[1] - 3 - (4 if noise.tensions is not None else 0)
    if noise.tensions is not None:
        out["tensions"] = 4
    sse, start = {}, 0
    for name, width in out.items():
        sse[name] = float(np.sum(r[:, start:start + width] ** 2))
        start += width
    return sse


def _channel_worsened(f: Fit, current: Fit, train: np.ndarray, noise: Noise) -> str | None:
    """Why fit `f` explains one measured channel at the expense of another, or None: the
    channels are separate measurements of one physics, so an effect may not raise any
    channel's held-out SSE by more than `HELD_GAIN` (the margin an effect must win by)."""
    if f.residual is None or current.residual is None:
        return None
    before, after = channel_sse(current, train, noise), channel_sse(f, train, noise)
    worse = {k: after[k] / max(before[k], 1e-300) - 1.0 for k in before}
    k = max(worse, key=worse.get)
    if len(worse) > 1 and worse[k] > HELD_GAIN:
        return (f"it explains one measured channel at the expense of another: the {k} held-out "
                f"error rises by {100 * worse[k]:.0f} %")
    return None


def _delay_contradicted(f: Fit, data: Recording, idx: np.ndarray) -> str | None:
    """Why a fit whose newest effect is a time delay contradicts the holds, or None."""
    tau = float(values_of(f.names, f.values, "time_delay")[0])
    rms = hold_rms(f, held_samples(data, idx, tau))
    if rms is not None and rms > HOLD_RMS:
        return (f"a delay of {tau * 1e3:.1f} ms predicts no error once a command is held, but the "
                f"held samples keep {rms:.1f}× the noise")
    return None


def located(p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, f: Fit,
            slide: np.ndarray, noise: Noise) -> set[str]:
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
    for term in explain_residual(p, data, idx, f, slide, noise):
        if term["term"].endswith("_tension"):
            out.add("cable")
        elif term["joint"] is not None:
            out.add("joint")
    return out


def _excluded(name: str, names: Sequence[str]) -> bool:
    """True when a model with `names` cannot take candidate `name`: it is in, or another
    candidate of its unit is (unless the unit's candidates combine, `COMBINABLE`)."""
    unit = SPECS[name].effect
    return name in names or (unit not in COMBINABLE and any(SPECS[n].effect == unit for n in names))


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
    (after the first round only the `shortlist` best of the previous round, and the
    located candidates where the residual now points at them, `located`).  A time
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
        where = located(p, data, idx, train, current, slide, noise) if any(
            SPECS[n].located for n in candidates) else set()
        trials = fit_all(p, [
            refit_job(p, (*current.names, name), current)
            for name in pool
            if not _excluded(name, current.names) and SPECS[name].located in (None, *where)],
            data, idx, train, slide, noise, progress)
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
            why = why or _channel_worsened(f, current, train, noise)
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
        accepted = best.bic < current.bic - BIC_TIE and best.sse_held < (1 - HELD_GAIN) * current.sse_held
        for f in admissible:
            if f is best and accepted:
                continue
            if any(f is t for t in tied) and f is not best and accepted:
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
        pool += [n for n in candidates if SPECS[n].located and n not in pool]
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
    job = refit_job(p, names, like)
    return fit(p, job.names, data, idx, train, slide, noise, job.start, job.registration,
               progress=progress, theta_start=job.theta_start)


def refit_job(p: RobotParams, names: Sequence[str], like: Fit, slide: np.ndarray | None = None) -> Job:
    """The `refit` of `names` like `like` as a `Job` (for `fit_all`), with its own `slide`."""
    start = np.concatenate([
        values_of(like.names, like.values, n) if n in like.names else nominal_values(p, [n])
        for n in names]) if names else np.zeros(0)
    return Job(tuple(names), start, like.registration, like.channels.theta, slide)


def chain(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, final: Fit, progress: Callable[[int], None] | None,
) -> list[Fit]:
    """The nested fits names[:1], names[:2], ... ending in `final` (for the evidence)."""
    return [*fit_all(p, [refit_job(p, final.names[:i], final) for i in range(1, len(final.names))],
                     data, idx, train, slide, noise, progress), final]


def _prune(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, slide: np.ndarray,
    noise: Noise, steps: list[Fit], alternatives: list[list[str]],
    progress: Callable[[int], None] | None,
) -> tuple[list[Fit], list[list[str]]]:
    """Drop an effect that the others made redundant: refit without it and keep the
    smaller model when its BIC is no more than `BIC_TIE` worse.  When none is redundant,
    the effects are put in the order of their importance, the BIC the model loses without
    each, most first (a pretension change found before the cable offsets whose common mode
    it carries is listed after them)."""
    final = steps[-1]
    loss = {}
    for k, name in enumerate(final.names):
        keep = tuple(n for n in final.names if n != name)
        smaller = refit(p, keep, data, idx, train, slide, noise, final, progress)
        if smaller.bic <= final.bic + BIC_TIE:
            alts = [a for i, a in enumerate(alternatives) if i != k]
            return chain(p, data, idx, train, slide, noise, smaller, progress), alts
        loss[name] = smaller.bic - final.bic
    order = sorted(final.names, key=lambda n: -loss[n])
    if tuple(order) == final.names:
        return steps, alternatives
    alt_of = dict(zip(final.names, alternatives, strict=True))
    ordered = replace(final, names=tuple(order),
                      values=np.concatenate([values_of(final.names, final.values, n) for n in order]),
                      std=np.concatenate([values_of(final.names, final.std, n) for n in order]))
    return chain(p, data, idx, train, slide, noise, ordered, progress), [alt_of[n] for n in order]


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


#: the friction laws (SPEC §7 `law`), each with the candidates it fits
FRICTION_LAWS = {"capstan": ("cable_friction",), "constant": ("cable_friction_constant",),
                 "both": ("cable_friction", "cable_friction_constant")}


def friction_law(
    p: RobotParams, data: Recording, idx: np.ndarray, train: np.ndarray, noise: Noise,
    sel: Selection, slides: dict[str, np.ndarray], progress: Callable[[int], None] | None,
) -> tuple[Selection, str]:
    """The friction law and slide rule of a selection that found friction, decided by the
    data: the model is refitted with each law (capstan, constant) under each slide rule
    (`slides`, the first the default).  A law takes another slide rule when that lowers
    its BIC by more than `BIC_TIE` (same parameters, so the BIC compares SSE); the law of
    the lower BIC wins, the other is an alternative when within `BIC_TIE` of it (where
    tensions and loads barely vary the two hysteresis laws look alike: the capstan's grows
    with the tension and the wrap, the constant one does not).  Both laws together are
    kept by the rule of every effect added to a model (ΔBIC < -`BIC_TIE`, held-out SSE 5 %
    lower).  Returns the selection ending in the chosen model and its slide rule."""
    rules = list(slides)
    final = sel.final
    family = [n for n in final.names if SPECS[n].effect == "cable_friction"]
    if not family:
        return sel, rules[0]
    k = final.names.index(family[0])
    rest = [n for n in final.names if n not in family]

    def names_of(law: str) -> tuple[str, ...]:
        return (*rest[:k], *FRICTION_LAWS[law], *rest[k:])

    combos = [(law, rule) for law in ("capstan", "constant") for rule in rules]
    todo = [c for c in combos if not (names_of(c[0]) == final.names and c[1] == rules[0])]
    done = dict(zip(todo, fit_all(p, [refit_job(p, names_of(law), final, slides[rule]) for law, rule in todo],
                                  data, idx, train, slides[rules[0]], noise, progress), strict=True))
    fits = {c: done.get(c, final) for c in combos}

    def rule_of(law: str) -> str:
        other = min(rules[1:], key=lambda r: fits[law, r].bic, default=rules[0])
        return other if fits[law, other].bic < fits[law, rules[0]].bic - BIC_TIE else rules[0]

    by_law = {law: fits[law, rule_of(law)] for law in ("capstan", "constant")}
    law = min(by_law, key=lambda name: by_law[name].bic)
    other = "constant" if law == "capstan" else "capstan"
    chosen, rule = by_law[law], rule_of(law)
    rejected = [r for r in sel.rejected if r.effect not in FRICTION_LAWS["both"]]
    tied = by_law[other].bic < chosen.bic + BIC_TIE

    def reject(name: str, f: Fit, reason: str) -> None:
        rejected.append(Rejected(
            name, len(sel.rounds) + 1, float(f.bic - chosen.bic),
            float(f.sse_held / max(chosen.sse_held, 1e-300) - 1.0), reason))

    if not tied:
        reject(FRICTION_LAWS[other][0], by_law[other],
               f"the {other} friction law explains the data worse than the {law} law")
    names = names_of("both")
    start = np.concatenate([
        values_of(by_law[law].names, by_law[law].values, n) if n in by_law[law].names
        else values_of(by_law[other].names, by_law[other].values, n) for n in names])
    both = fit(p, names, data, idx, train, slides[rule], noise, start, chosen.registration,
               progress=progress, theta_start=chosen.channels.theta)
    if both.bic < chosen.bic - BIC_TIE and both.sse_held < (1 - HELD_GAIN) * chosen.sse_held:
        chosen, tied = both, False
    else:
        reject(FRICTION_LAWS[other][0] + " (with " + FRICTION_LAWS[law][0] + ")", both,
               "both friction laws together do not explain the data better than one")
    if chosen is final:
        return replace(sel, rejected=rejected), rule
    steps = chain(p, data, idx, train, slides[rule], noise, chosen, progress)
    alt_of = {s.names[-1]: a for s, a in zip(sel.steps, sel.alternatives, strict=True)}
    friction_alt = sorted(set(alt_of.get(family[0], [])) - set(FRICTION_LAWS["both"])
                          | ({FRICTION_LAWS[other][0]} if tied else set()))
    alternatives = [friction_alt if s.names[-1] == chosen.names[k] else list(alt_of.get(s.names[-1], []))
                    for s in steps]
    return replace(sel, steps=steps, alternatives=alternatives, rejected=rejected), rule
