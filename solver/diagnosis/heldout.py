"""Held-out blocks that cover every part of a recording (stratified).

Each sample gets a stratum from its inputs alone: the commanded bend growing, shrinking
or held; the bending direction (quadrant of (Θ_x, Θ_y), or
straight); loaded or not.
A *phase* is a run of samples with one stratum (one leg of a sweep in one direction,
one load level at one pose).  Every phase is cut into `every` contiguous parts and one
of them is held out, a different one from one phase of a stratum to the next; a phase
shorter than `every` samples is held out whole every `every`-th time its stratum comes.
So sweeps in each direction, bending up and down, and every load are all represented,
in about 1/`every` of the samples.
"""

from __future__ import annotations

import numpy as np

#: a bend change per sample below this (rad) counts as held
STILL_BEND = 1e-5
#: a bend below this (rad) counts as straight
STRAIGHT = np.deg2rad(3.0)
#: a tip load above this (N) counts as loaded
LOADED = 0.02


def strata(theta: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Stratum code per sample (N,) of the commanded configurations θ (N,n) (the kinematic
    ones, `sqp.kinematic_guess`, so a load moves no sample between strata) and the tip
    loads F (N,3): motion of the bend |(Θ_x, Θ_y)| (0 held, 1 growing, 2 shrinking) ×
    direction (0 straight, 1-4 quadrant) × load (0 unloaded, 1 loaded)."""
    bx, by = theta[:, 0::2].sum(axis=1), theta[:, 1::2].sum(axis=1)
    bend, direction = np.hypot(bx, by), np.arctan2(by, bx)
    d = np.diff(bend, prepend=bend[:1])
    motion = np.where(d > STILL_BEND, 1, np.where(d < -STILL_BEND, 2, 0))
    quadrant = np.where(bend < STRAIGHT, 0, 1 + ((np.rad2deg(direction) + 45.0) % 360 // 90).astype(int))
    loaded = (np.linalg.norm(F, axis=1) > LOADED).astype(int)
    return motion * 10 + quadrant * 2 + loaded


def heldout_blocks(codes: np.ndarray, every: int = 4) -> np.ndarray:
    """Held-out mask (N,) over phases of equal stratum codes (see the module)."""
    n = codes.shape[0]
    starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
    ends = np.r_[starts[1:], n]
    held = np.zeros(n, dtype=bool)
    seen: dict[int, int] = {}  # phases of each stratum so far, so every stratum rotates
    for a, b in zip(starts, ends, strict=True):
        k = seen.get(int(codes[a]), 0)
        seen[int(codes[a])] = k + 1
        m = b - a
        if m >= every:
            part = k % every
            held[a + part * m // every: a + (part + 1) * m // every] = True
        elif k % every == every - 1:
            held[a:b] = True
    return held
