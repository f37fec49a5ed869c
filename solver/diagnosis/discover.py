"""Physics outside the library: the dictionary's terms fitted through the full replay.

The library search (`select`) ends in a model.  The sparse inverse statics of a residual
(`inverse_statics.explain_residual`) then proposes terms; those the `discovered` unit can
run (a constant moment at a joint, a stiffening cable, a load-cell offset, a drift over
time, a force-sensor gain) are fitted like any effect, one coefficient each, by the same
Levenberg-Marquardt on the replay, and judged by the same rule (ΔBIC below -`BIC_TIE` on
the training samples, held-out SSE `HELD_GAIN` lower):

- *on top of* the library model, with the terms its residual asks for, when the library
  leaves a rest: a measured channel's held-out RMS above `REST` times its noise
  (`leaves_a_rest`);
- *instead of* it, with the terms the nominal residual asks for: when they explain the
  data better than the best library effect alone (lower BIC by more than `BIC_TIE`, lower
  held-out SSE), the library effects must then earn their place again on top of the terms,
  one round at a time.  So a constant moment at one joint is not reproduced by a fitted
  gravity and pretension that the robot lacks;
- *inside* it, on top of each shorter library model of the search (its first steps), with
  the terms that model's residual asks for, and that model's effects made as simple as
  the data allow once the terms are in (`_Discovery.simplest`: a uniform joint stiffness
  rather than one per joint, unless that one is materially better); the library effects
  the model leaves out must then earn their place again on top.  Kept when it beats the library
  model by the rule of every effect: a library effect that absorbed part of a term
  outside the library (a per-joint stiffness soft at a kinked joint) and the effect that
  mimicked the rest (a gravity the robot lacks) give way to the term.

A term is kept only when its coefficient differs from zero by `SIGNIFICANT` of its own
standard deviations (the model is refitted without the others).  The discovered terms of
a model are one step of the selection (one `discovered` finding), the most significant
first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from itertools import pairwise

import numpy as np

from ..effects import DISCOVERED
from .candidates import CANDIDATES, PREFIX
from .fit import Fit, fit_all
from .inverse_statics import explain_residual
from .parameters import values_of
from .problem import FitProblem
from .select import BIC_TIE, HELD_GAIN, Rejected, Selection, excluded, refit_job

#: at most this many library effects tried back on top of the discovered terms
MAX_LIBRARY = 3
#: a discovered term is kept when its coefficient is this many standard deviations from 0
SIGNIFICANT = 3.0
#: terms are fitted on top of a library model that leaves a channel above this × its noise
REST = 2.0


def leaves_a_rest(problem: FitProblem, f: Fit) -> bool:
    """True when fit `f` leaves one measured channel's held-out RMS (normalised residuals of
    the fit samples: tip 3 columns, markers, tensions 4) above `REST`."""
    r = f.residual[problem.held]
    widths = [3, r.shape[1] - 3 - (4 if problem.noise.tensions is not None else 0)]
    widths += [4] if problem.noise.tensions is not None else []
    edges = np.cumsum([0, *widths])
    for a, b in pairwise(edges):
        part = r[:, a:b]
        n = np.count_nonzero(part)
        if n and np.sqrt(np.sum(part**2) / n) > REST:
            return True
    return False


def proposed_terms(problem: FitProblem, f: Fit) -> tuple[str, ...]:
    """Fit candidates (`discovered:<term>`) of the terms the inverse statics of fit `f`'s
    residual proposes and the `discovered` unit can run, not already in `f`."""
    return tuple(name for t in explain_residual(problem, f)
                 if t["modelable"] and (name := PREFIX + str(t["term"])) not in f.names)


def is_discovered(name: str) -> bool:
    """True for a discovered term's fit candidate."""
    return name.startswith(PREFIX)


def better(f: Fit, than: Fit) -> bool:
    """The acceptance rule of every effect: BIC lower by more than `BIC_TIE`, held-out SSE
    lower by more than `HELD_GAIN`."""
    return f.bic < than.bic - BIC_TIE and f.sse_held < (1 - HELD_GAIN) * than.sse_held


def _rejected(effect: str, f: Fit, against: Fit, k: int, reason: str) -> Rejected:
    return Rejected(effect, k, float(f.bic - against.bic),
                    float(f.sse_held / max(against.sse_held, 1e-300) - 1.0), reason)


def _terms_text(names: Sequence[str]) -> str:
    return ", ".join(n.removeprefix(PREFIX) for n in names if is_discovered(n))


def simpler_of(name: str, n_joints: int) -> tuple[str, ...]:
    """The candidates of `name`'s unit that are searched, not one of its laws and have fewer
    parameters (for `n_joints` joints): the uniform joint stiffness for the per-joint one."""
    c = CANDIDATES[name]
    if c.law is not None:
        return ()
    return tuple(o.name for o in CANDIDATES.values()
                 if o.effect == c.effect and o.searched and o.law is None
                 and o.size_for(n_joints) < c.size_for(n_joints))


def _ordered(f: Fit, names: Sequence[str]) -> Fit:
    """Fit `f` with its effects in the order `names` (a permutation of `f.names`)."""
    return replace(f, names=tuple(names),
                   values=np.concatenate([values_of(f.names, f.values, n) for n in names]),
                   std=np.concatenate([values_of(f.names, f.std, n) for n in names]))


class _Discovery:
    """The fitting problem one discovery runs on, its round and its rejections."""

    def __init__(self, problem: FitProblem, k: int, progress: Callable[[int], None] | None) -> None:
        self.problem, self.k, self.progress = problem, k, progress
        self.rejected: list[Rejected] = []

    def fits(self, names: Sequence[Sequence[str]], like: Sequence[Fit]) -> list[Fit]:
        """The fits of effect sets `names`, each started from the matching `like`."""
        return fit_all(self.problem, [refit_job(self.problem, n, f)
                                      for n, f in zip(names, like, strict=True)], self.progress)

    def significant(self, f: Fit, without: Fit) -> Fit | None:
        """Fit `f` with its discovered terms ordered by significance |c|/σ (most first, after
        the library effects) and those below `SIGNIFICANT` dropped (refitted without them,
        listed as rejected); None when no term is left (`without`: the model then)."""
        z = {n: abs(values_of(f.names, f.values, n)[0]) / max(values_of(f.names, f.std, n)[0], 1e-300)
             for n in f.names if is_discovered(n)}
        keep = sorted((n for n in z if z[n] >= SIGNIFICANT), key=lambda n: -z[n])
        names = (*[n for n in f.names if not is_discovered(n)], *keep)
        if len(keep) == len(z):
            return _ordered(f, names)
        smaller = self.fits([names], [f])[0] if keep else without
        for n in z:
            if n not in keep:
                self.rejected.append(_rejected(DISCOVERED.name, f, smaller, self.k, (
                    f"the term {n.removeprefix(PREFIX)} is {z[n]:.1f} standard deviations from "
                    f"zero (at least {SIGNIFICANT:.0f} needed)")))
        return smaller if keep else None

    def simplest(self, f: Fit) -> Fit:
        """Fit `f` with each library effect replaced by a simpler candidate of its unit
        (`simpler_of`) unless `f` is materially better (`better`) than the simpler model;
        a replaced candidate is listed as rejected."""
        n_joints = self.problem.robot.n_joints
        for name in [n for n in f.names if not is_discovered(n)]:
            options = simpler_of(name, n_joints)
            if not options:
                continue
            trials = self.fits([tuple(o if n == name else n for n in f.names) for o in options],
                               [f] * len(options))
            best = min(trials, key=lambda t: t.bic)
            if not better(f, best):
                self.rejected.append(_rejected(name, f, best, self.k, (
                    f"with the discovered terms {_terms_text(f.names)} in the model, it does "
                    f"not explain the data materially better than the simpler "
                    f"{best.names[f.names.index(name)]}")))
                f = best
        return f


def discover(problem: FitProblem, sel: Selection,
             progress: Callable[[int], None] | None = None) -> Selection:
    """The selection with the discovered terms that the data support (module docstring);
    `sel` itself when none is.  The terms are one step, after the library effects they are
    fitted on top of, or first with the library effects that earn their place after them."""
    final = sel.final
    on_top = proposed_terms(problem, final) if leaves_a_rest(problem, final) else ()
    instead = proposed_terms(problem, sel.baseline) if sel.steps else ()
    jobs: dict[str, tuple[tuple[str, ...], Fit]] = {}
    if on_top:
        jobs["on top"] = ((*final.names, *on_top), final)
    if instead:
        jobs["instead"] = (instead, sel.baseline)
    if not jobs:
        return sel
    run = _Discovery(problem, len(sel.rounds) + 1, progress)
    fits = dict(zip(jobs, run.fits([j[0] for j in jobs.values()], [j[1] for j in jobs.values()]),
                    strict=True))
    chosen: list[Fit] | None = None  # the new steps
    alone = fits.get("instead")
    if alone is not None and (alone := run.significant(alone, sel.baseline)) is not None:
        best_single = sel.steps[0]
        if better(alone, best_single) and alone.sse_held < best_single.sse_held:
            chosen = _library_on_top(run, alone, final)
        else:
            run.rejected.append(_rejected(DISCOVERED.name, alone, best_single, run.k, (
                f"the terms {_terms_text(alone.names)} alone explain the data less well than "
                f"{best_single.names[-1]}")))
    top = fits.get("on top")
    if top is not None and (top := run.significant(top, final)) is not None \
            and (chosen is None or top.bic < chosen[-1].bic - BIC_TIE):
        if better(top, final):
            chosen = [*sel.steps, top]
        else:
            run.rejected.append(_rejected(DISCOVERED.name, top, final, run.k, (
                f"the terms {_terms_text(top.names)} do not lower the BIC by more than "
                f"{BIC_TIE:.0f} and the held-out error by more than {100 * HELD_GAIN:.0f} %")))
    for inside in _inside(run, sel):
        if better(inside[-1], final) and (chosen is None or inside[-1].bic < chosen[-1].bic - BIC_TIE):
            chosen = inside
    if chosen is None:
        return replace(sel, rejected=[*sel.rejected, *run.rejected])
    # a library effect tried earlier and now in the model is no longer rejected
    library = [n for n in chosen[-1].names if not is_discovered(n)]
    in_model = {*library, *(CANDIDATES[n].effect for n in library)}
    rejected = [r for r in [*sel.rejected, *run.rejected] if r.effect not in in_model]
    alt_of = {s.names[-1]: a for s, a in zip(sel.steps, sel.alternatives, strict=True)}
    return replace(sel, steps=chosen, rejected=rejected,
                   alternatives=[list(alt_of.get(s.names[-1], [])) for s in chosen])


def _inside(run: _Discovery, sel: Selection) -> list[list[Fit]]:
    """For each shorter library model of the search (its steps but the last), the steps of
    that model with the terms its residual proposes, made as simple as the data allow
    (`_Discovery.simplest`), and the final model's other library effects added back while
    they pass the rule (`_library_on_top`)."""
    final = sel.final
    bases = [(s, terms) for s in sel.steps[:-1] if (terms := proposed_terms(run.problem, s))]
    if not bases:
        return []
    out = []
    fits = run.fits([(*s.names, *terms) for s, terms in bases], [s for s, _ in bases])
    for (base, _), f in zip(bases, fits, strict=True):
        kept = run.significant(f, base)
        if kept is None:
            continue
        kept = run.simplest(kept)
        n_lib = len([n for n in kept.names if not is_discovered(n)])
        head = _steps_of(run, kept, n_lib)
        rest = [n for n in final.names if n not in base.names]
        out.append([*head[:-1], *_library_on_top(run, kept, final, rest)])
    return out


def _steps_of(run: _Discovery, f: Fit, n_lib: int) -> list[Fit]:
    """The nested fits of `f`'s first 1 .. `n_lib` library candidates, then `f` (its
    discovered terms one step)."""
    return [*run.fits([f.names[:i] for i in range(1, n_lib + 1)], [f] * n_lib), f]


def _library_on_top(run: _Discovery, alone: Fit, library: Fit,
                    pool: Sequence[str] | None = None) -> list[Fit]:
    """The steps from the discovered terms `alone`, with the library model's effects (or the
    candidates `pool`) added back one round at a time while one of them passes the rule
    (`better`); those that do not are listed as rejected, since the terms explain what they
    were fitted to."""
    steps = [alone]
    pool = [n for n in (library.names if pool is None else pool) if not is_discovered(n)
            and not excluded(n, alone.names)][:MAX_LIBRARY]
    while pool:
        current = steps[-1]
        trials = run.fits([(*current.names, n) for n in pool], [current] * len(pool))
        best = min(trials, key=lambda f: f.bic)
        if not better(best, current):
            for f in trials:
                run.rejected.append(_rejected(CANDIDATES[f.names[-1]].effect, f, current, run.k, (
                    f"the discovered terms {_terms_text(alone.names)} explain the data better, "
                    f"and {f.names[-1]} adds too little on top of them")))
            break
        steps.append(best)
        pool.remove(best.names[-1])
    return steps
