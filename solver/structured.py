"""The stiffness K = ∂M/∂θ and the step QP's Hessian in O(n) form, and their O(n) algebra.

Every term of K has a generator form (`statics.with_stiffness_terms` builds them):

- cables: -Σ_j k_j g_j g_jᵀ over taut cables (g_j = ∂l_j/∂θ) plus the diagonal -Σ_j T_j d²g_j;
- a base-frame tip force and gravity: for a ≤ b, K_ab = ω_a·v_b (every joint distal to a
  moves the load rigidly), mirrored, plus a diagonal (the contact point's rolling);
- a tip-frame (follower) force: the rank-3 product (F × J) ωᵀ;
- capstan friction: the friction factors row-weight the cable product, and
  μ·Σ_j T_ij·g'_ij·∂E_ij/∂θ_m is strictly lower triangular with per-column generators;
- joint stiffness and other diagonal effects: a diagonal.

So K is quasiseparable: `Stiffness` keeps a diagonal d and generators with

    K_aa = d_a,   K_ab = S_a·T_b + U_a·V_b  (a < b),   K_ba = S_a·T_b + P_b·Q_a  (a < b),

(S, T the symmetric pieces, stored once), and H = -sym(K) is symmetric semiseparable,
H_ab = X_a·Y_b for a < b (`Hessian`).  A matvec costs O(n r), an LDLᵀ factorisation
O(n r²) with r <= 15 generators: H = L D Lᵀ with L_ba = Y_b·W_a (b > a), computed by one
scan with an r×r state (compiled by numba, cached on disk), which also gives H's inertia.
`box_qp` solves the step QP min ½δᵀHδ - Mᵀδ on a box by a primal active-set method whose
every round is one such factorisation; `lowest_eigenpair` finds H's most negative
eigenvalue and its vector by inertia bisection and inverse iteration (the saddle escape).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .jit import NUMBA

_EMPTY = np.zeros((0, 0))


def _compiled(fn):
    """`fn` compiled by numba (cached on disk) when numba runs (`jit.NUMBA`), else as it is."""
    return fn if NUMBA is None else NUMBA.njit(cache=True, nogil=True)(fn)


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _columns(n: int, *blocks: np.ndarray) -> np.ndarray:
    """Generators side by side (n, Σ r), C-contiguous; (n, 0) when there are none."""
    parts = [b for b in blocks if b.shape[1]]
    if not parts:
        return np.zeros((n, 0))
    return np.ascontiguousarray(parts[0] if len(parts) == 1 else np.hstack(parts))


Pair = tuple[np.ndarray, np.ndarray]


def _join(a: Pair, b: Pair) -> Pair:
    """Two generator pairs (A, B) whose products add; pairs on the same column generator
    (e.g. the tip force and gravity, both on the joint axes ω) share it."""
    if not a[0].shape[1]:
        return b
    if not b[0].shape[1]:
        return a
    if a[0] is b[0]:
        return a[0], a[1] + b[1]
    return np.hstack([a[0], b[0]]), np.hstack([a[1], b[1]])


@lru_cache(maxsize=8)
def _triangles(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the strictly upper and strictly lower triangle of an (n,n) matrix (read-only)."""
    up = np.triu(np.ones((n, n), dtype=bool), 1)
    low = np.ascontiguousarray(up.T)
    up.flags.writeable = low.flags.writeable = False
    return up, low


@dataclass(frozen=True)
class Stiffness:
    """K (n,n) N·m/rad as a diagonal and generators, see the module docstring.

    d (n,); symmetric pair (S, T) (n, r): K_ab = K_ba = S_a·T_b for a < b; upper pair (U, V):
    K_ab += U_a·V_b for a < b; lower pair (P, Q): K_ba += P_b·Q_a for a < b.
    """

    d: np.ndarray
    sym: tuple[np.ndarray, np.ndarray] = (_EMPTY, _EMPTY)
    upper: tuple[np.ndarray, np.ndarray] = (_EMPTY, _EMPTY)
    lower: tuple[np.ndarray, np.ndarray] = (_EMPTY, _EMPTY)

    @property
    def n(self) -> int:
        return self.d.shape[0]

    @staticmethod
    def symmetric(d: np.ndarray, S: np.ndarray, T: np.ndarray) -> Stiffness:
        """diag(d) plus K_ab = K_ba = S_a·T_b (a < b)."""
        return Stiffness(d, sym=(S, T))

    @staticmethod
    def low_rank(X: np.ndarray, W: np.ndarray) -> Stiffness:
        """The full product X Wᵀ (diagonal included)."""
        return Stiffness(_rowdot(X, W), upper=(X, W), lower=(X, W))

    @staticmethod
    def strictly_lower(d: np.ndarray, P: np.ndarray, Q: np.ndarray) -> Stiffness:
        """diag(d) plus K_ba = P_b·Q_a for a < b (nothing above the diagonal)."""
        return Stiffness(d, lower=(P, Q))

    def __add__(self, other: Stiffness) -> Stiffness:
        return Stiffness(
            self.d + other.d, _join(self.sym, other.sym), _join(self.upper, other.upper),
            _join(self.lower, other.lower),
        )

    def plus_diagonal(self, d: np.ndarray | float) -> Stiffness:
        """K + diag(d): how a diagonal effect (a joint's own stiffness) enters."""
        return Stiffness(self.d + d, self.sym, self.upper, self.lower)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """K x in O(n r)."""
        y = self.d * x
        for A, B, up, low in ((*self.sym, True, True), (*self.upper, True, False),
                              (*self.lower[::-1], False, True)):
            if not A.shape[1]:
                continue
            if up:  # Σ_{b>a} A_a·B_b x_b
                after = np.cumsum((B * x[:, None])[::-1], axis=0)[::-1]
                y[:-1] += _rowdot(A[:-1], after[1:])
            if low:  # row b: Σ_{a<b} B_b·A_a x_a (the lower pair (P, Q) enters as A = Q, B = P)
                before = np.cumsum(A * x[:, None], axis=0)
                y[1:] += _rowdot(B[1:], before[:-1])
        return y

    def dense(self) -> np.ndarray:
        """K as an (n,n) array: O(n²), for callers that need the matrix itself."""
        K = np.diag(self.d)
        up, low = _triangles(self.n)
        S, T = self.sym
        if S.shape[1]:
            A = S @ T.T
            K += np.where(up, A, 0.0) + np.where(low, A.T, 0.0)
        U, V = self.upper
        if U.shape[1]:
            K += np.where(up, U @ V.T, 0.0)
        P, Q = self.lower
        if P.shape[1]:
            K += np.where(low, P @ Q.T, 0.0)
        return K

    def hessian(self) -> Hessian:
        """H = -½(K + Kᵀ) in generator form: H_ab = X_a·Y_b (a < b), X = [S, U, Q],
        Y = -[T, V/2, P/2]."""
        S, T = self.sym
        U, V = self.upper
        P, Q = self.lower
        n = self.n
        return Hessian(-self.d, _columns(n, S, U, Q), _columns(n, -T, -0.5 * V, -0.5 * P))


@dataclass(frozen=True)
class Hessian:
    """A symmetric semiseparable matrix: H_aa = d_a, H_ab = H_ba = X_a·Y_b for a < b."""

    d: np.ndarray
    X: np.ndarray
    Y: np.ndarray

    @property
    def n(self) -> int:
        return self.d.shape[0]

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """H x in O(n r)."""
        y = np.empty(self.n)
        _matvec(self.d, self.X, self.Y, np.ascontiguousarray(x, dtype=float), y)
        return y

    def dense(self) -> np.ndarray:
        """H as an (n,n) array (O(n²))."""
        A = np.triu(self.X @ self.Y.T, 1)
        return A + A.T + np.diag(self.d)

    def solve(self, b: np.ndarray, free: np.ndarray | None = None) -> np.ndarray:
        """H[free, free]⁻¹ b[free] (zero off `free`) by one LDLᵀ, O(n r²); H positive
        definite there."""
        free = _all_free(self.n) if free is None else np.ascontiguousarray(free)
        x = np.empty(self.n)
        _factor_solve(self.d, self.X, self.Y, free, np.ascontiguousarray(b, dtype=float), x)
        return x

    def factorised(self, free: np.ndarray | None = None) -> Factor:
        """The LDLᵀ factorisation of H[free, free] (L_ba = Y_b·W_a), O(n r²); its pivots D
        are positive exactly when H is positive definite there."""
        free = _all_free(self.n) if free is None else np.ascontiguousarray(free)
        D, W = np.empty(self.n), np.empty(self.X.shape)
        _factor(self.d, self.X, self.Y, free, 0.0, D, W)
        return Factor(self, free, D, W)

    def decoupled(self, held: np.ndarray, value: float) -> Hessian:
        """H with the joints in `held` cut from the rest and given the diagonal `value`."""
        if not held.any():
            return self
        keep = (~held)[:, None]
        return Hessian(np.where(held, value, self.d), self.X * keep, self.Y * keep)

    def shifted(self, s: float) -> Hessian:
        """H + s·I."""
        return Hessian(self.d + s, self.X, self.Y)

    def is_positive_definite(self, floor: float = 0.0) -> bool:
        """True when H - floor·I is positive definite (all LDLᵀ pivots positive)."""
        return _negative_pivots(self.d, self.X, self.Y, _all_free(self.n), -floor) == 0

    def norm_bound(self) -> float:
        """‖d‖ + √2·‖X‖_F·‖Y‖_F >= ‖H‖_F >= every |λ(H)| (Σ_{a<b} (X_a·Y_b)² <= ‖X‖²‖Y‖²)."""
        with np.errstate(over="ignore", invalid="ignore"):
            cross_terms = np.linalg.norm(self.X) * np.linalg.norm(self.Y)
            return float(np.linalg.norm(self.d) + np.sqrt(2.0) * cross_terms)

    def lowest_eigenvalue_below(
        self, free: np.ndarray | None = None, rel: float = 1e-3, count: np.ndarray | None = None
    ) -> float:
        """λ_lo < λ_min(H[free, free]) within a relative `rel` of it (by bisection on the
        LDLᵀ inertia), for an H that is not positive definite there; the factorisations it
        took are added to count[0] when a `count` array is given."""
        free = _all_free(self.n) if free is None else np.ascontiguousarray(free)
        tally = np.zeros(1, dtype=np.int64) if count is None else count
        return _lowest_eigenvalue_below(self.d, self.X, self.Y, free, self.norm_bound(), rel, tally)

    def lowest_eigenpair(
        self, free: np.ndarray | None = None, count: np.ndarray | None = None
    ) -> tuple[float, np.ndarray] | None:
        """(λ_min, unit eigenvector) of H[free, free] (zero off `free`), or None when it is
        positive definite: the eigenvalue bracketed by inertia bisection, the vector by
        inverse iteration shifted just below it (the factorisations added to count[0])."""
        free = _all_free(self.n) if free is None else np.ascontiguousarray(free)
        tally = np.zeros(1, dtype=np.int64) if count is None else count
        if not free.any():
            return None
        tally[0] += 1
        if _negative_pivots(self.d, self.X, self.Y, free, 0.0) == 0:
            return None
        below = _lowest_eigenvalue_below(self.d, self.X, self.Y, free, self.norm_bound(), 1e-9, tally)
        tally[0] += 1
        v = _inverse_iteration(self.d, self.X, self.Y, free, -below, 30)
        return float(v @ self.matvec(v)), v


def _all_free(n: int) -> np.ndarray:
    return np.ones(n, dtype=bool)


@lru_cache(maxsize=1)
def warm_up() -> None:
    """Load (or compile, the first time on a machine) every kernel: ~0.5-1 s once per
    process, to be paid at start-up rather than by the first tick."""
    rng = np.random.default_rng(0)
    H = Hessian(np.full(4, 3.0), rng.normal(size=(4, 2)), rng.normal(size=(4, 2)))
    H.lowest_eigenpair()
    Hp = H.shifted(1.0 - H.lowest_eigenvalue_below())
    box_qp(Hp, np.ones(4), np.full(4, -0.1), np.full(4, 0.1), np.zeros(4, dtype=np.int8), 8)[3].solve(
        np.ones(4))
    Hp.matvec(np.ones(4))
    Hp.solve(np.ones(4))


class NotDefinite(np.linalg.LinAlgError):
    """`box_qp` met an LDLᵀ pivot <= its floor: H is not safely positive definite."""


@dataclass(frozen=True)
class Factor:
    """An LDLᵀ factorisation of H[free, free] (`_factor`'s D and W) that solves in O(n r)."""

    H: Hessian
    free: np.ndarray
    D: np.ndarray
    W: np.ndarray

    def solve(self, b: np.ndarray) -> np.ndarray:
        """H[free, free]⁻¹ b[free], zero off `free`."""
        x = np.empty(self.H.n)
        _solve(self.D, self.W, self.H.Y, self.free, np.ascontiguousarray(b, dtype=float), x)
        return x

    def detached(self) -> Factor:
        """This factorisation with its own copy of the generators it solves with (H's Y may
        be a view on a workspace that is refilled), valid for as long as it is kept."""
        return Factor(Hessian(self.H.d, self.H.X, self.H.Y.copy()), self.free, self.D, self.W)


def box_qp(
    H: Hessian, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, side: np.ndarray, max_rounds: int,
    floor: float = 0.0,
) -> tuple[np.ndarray, int, bool, Factor]:
    """argmin ½δᵀHδ - Mᵀδ on lo <= δ <= hi (lo <= 0 <= hi) for a positive definite H, by a
    primal active-set method from δ = 0 with the joints in `side` (-1 at lo, +1 at hi,
    0 free) held on their bounds: each round is a Newton step on the free joints (one
    O(n r²) factorisation of H[free, free]), cut at the first bound it meets (which then
    joins the held set), or, when it is not cut, a release of the held joint whose
    multiplier has the wrong sign.  Every iterate is feasible and lowers the objective, so
    after `max_rounds` the last one is still a descent step.

    The first factorisation doubles as the test of H: a pivot <= `floor` raises NotDefinite
    (all pivots > floor > 0 make H positive definite; λ_min(H) >= floor makes every pivot
    >= floor).  Returns (δ, rounds, whether the KKT conditions hold, the last round's
    factorisation); `side` is updated in place.
    """
    n, r = H.X.shape
    x, D, W, free = np.empty(n), np.empty(n), np.empty((n, r)), np.empty(n, dtype=bool)
    rounds, status = _box_qp(H.d, H.X, H.Y, M, lo, hi, side, int(max_rounds), float(floor),
                             x, D, W, free)
    if status < 0:
        raise NotDefinite("box_qp: H is not safely positive definite on the free joints")
    return x, rounds, status == 1, Factor(H, free, D, W)


# -- compiled kernels: one scan each, O(n r) or O(n r²) -------------------------------------


@_compiled
def _matvec(d, X, Y, x, y):  # pragma: no cover - compiled
    n, r = X.shape
    acc = np.zeros(r)
    for a in range(n):  # below the diagonal: row a gets Y_a·Σ_{b<a} X_b x_b
        s = 0.0
        for k in range(r):
            s += Y[a, k] * acc[k]
        y[a] = d[a] * x[a] + s
        for k in range(r):
            acc[k] += X[a, k] * x[a]
    acc[:] = 0.0
    for a in range(n - 1, -1, -1):  # above: X_a·Σ_{b>a} Y_b x_b
        s = 0.0
        for k in range(r):
            s += X[a, k] * acc[k]
        y[a] += s
        for k in range(r):
            acc[k] += Y[a, k] * x[a]


@_compiled
def _factor(d, X, Y, free, shift, D, W, floor=0.0):  # pragma: no cover - compiled
    """LDLᵀ of (H + shift·I)[free, free]: pivots D, L_ba = Y_b·W_a; the joints off `free`
    get D = 1, W = 0.  Returns the number of pivots <= `floor` (with floor 0 the negative
    inertia, counting zeros)."""
    n, r = X.shape
    S = np.zeros((r, r))  # Σ_{c<a} D_c W_c W_cᵀ
    Sy = np.empty(r)
    u = np.empty(r)
    negative = 0
    for a in range(n):
        if not free[a]:
            D[a] = 1.0
            for i in range(r):
                W[a, i] = 0.0
            continue
        q = 0.0
        for i in range(r):
            s = 0.0
            for j in range(r):
                s += S[i, j] * Y[a, j]
            Sy[i] = s
            u[i] = X[a, i] - s
            q += Y[a, i] * s
        Da = d[a] + shift - q
        if Da <= floor:
            negative += 1
            if Da == 0.0:
                Da = -1e-300
        D[a] = Da
        for i in range(r):
            W[a, i] = u[i] / Da
        for i in range(r):
            for j in range(r):
                S[i, j] += u[i] * W[a, j]
    return negative


@_compiled
def _solve(D, W, Y, free, b, x):  # pragma: no cover - compiled
    """x = (L D Lᵀ)⁻¹ b on `free` (zero elsewhere) from `_factor`'s D, W."""
    n, r = W.shape
    t = np.zeros(r)
    for a in range(n):
        if not free[a]:
            x[a] = 0.0
            continue
        s = 0.0
        for k in range(r):
            s += Y[a, k] * t[k]
        z = b[a] - s
        for k in range(r):
            t[k] += W[a, k] * z
        x[a] = z / D[a]
    t[:] = 0.0
    for a in range(n - 1, -1, -1):
        if not free[a]:
            continue
        s = 0.0
        for k in range(r):
            s += W[a, k] * t[k]
        x[a] -= s
        for k in range(r):
            t[k] += Y[a, k] * x[a]


@_compiled
def _factor_solve(d, X, Y, free, b, x):  # pragma: no cover - compiled
    n, r = X.shape
    D, W = np.empty(n), np.empty((n, r))
    _factor(d, X, Y, free, 0.0, D, W)
    _solve(D, W, Y, free, b, x)


@_compiled
def _negative_pivots(d, X, Y, free, shift):  # pragma: no cover - compiled
    n, r = X.shape
    return _factor(d, X, Y, free, shift, np.empty(n), np.empty((n, r)))


@_compiled
def _lowest_eigenvalue_below(d, X, Y, free, norm, rel, count):  # pragma: no cover - compiled
    """λ_lo <= λ_min(H[free, free]) with H - λ_lo·I positive definite there, within the
    relative `rel`; 0 when H is positive semidefinite (the caller asks only when it is not
    safely definite).  Bisection in log|λ| on the count of negative pivots; count[0] gets
    the factorisations it took added."""
    n, r = X.shape
    D, W = np.empty(n), np.empty((n, r))
    count[0] += 1
    if _factor(d, X, Y, free, 0.0, D, W) == 0:
        return 0.0
    if not np.isfinite(norm):
        return -np.inf
    top = norm * (1.0 + 1e-9) + 1e-300  # H + top·I is positive definite
    bottom = top * 1e-15
    count[0] += 1
    if _factor(d, X, Y, free, bottom, D, W) == 0:
        return -bottom
    while top > bottom * (1.0 + rel):
        mid = np.sqrt(top * bottom)
        count[0] += 1
        if _factor(d, X, Y, free, mid, D, W) == 0:
            top = mid
        else:
            bottom = mid
    return -top


@_compiled
def _inverse_iteration(d, X, Y, free, shift, iterations):  # pragma: no cover - compiled
    """Unit vector of (H + shift·I)[free, free]'s smallest eigenvalue by inverse iteration
    (positive definite: shift from `_lowest_eigenvalue_below`)."""
    n, r = X.shape
    D, W = np.empty(n), np.empty((n, r))
    _factor(d, X, Y, free, shift, D, W)
    v = np.zeros(n)
    for a in range(n):  # a start with weight on every free joint, no symmetry of its own
        if free[a]:
            v[a] = 1.0 + 0.01 * np.sin(1.0 + a)
    v /= np.sqrt(v @ v)
    w = np.empty(n)
    for _ in range(iterations):
        _solve(D, W, Y, free, v, w)
        w /= np.sqrt(w @ w)
        change = min(np.abs(w - v).max(), np.abs(w + v).max())
        v[:] = w
        if change < 1e-13:
            break
    return v


@_compiled
def _box_qp(d, X, Y, M, lo, hi, side, max_rounds, floor, x, D, W, free):  # pragma: no cover
    """The active-set loop of `box_qp` (compiled), the last factorisation left in D, W, free;
    returns (rounds, status): 1 optimal, 0 out of rounds, -1 a pivot <= floor in the first
    factorisation (or <= 0 in a later one)."""
    n = X.shape[0]
    g, p, reach = np.empty(n), np.empty(n), np.empty(n)
    scale = 0.0
    for i in range(n):
        x[i] = lo[i] if side[i] < 0 else (hi[i] if side[i] > 0 else 0.0)
        scale = max(scale, abs(M[i]))
    tol = 1e-13 * scale + 1e-300
    rounds = 0
    while rounds < max_rounds:
        rounds += 1
        held = 0
        for i in range(n):
            free[i] = side[i] == 0
            held += side[i] != 0
        if held:
            _matvec(d, X, Y, x, g)
            for i in range(n):
                g[i] = M[i] - g[i]  # -(gradient)
        else:  # x = 0 while no joint is held
            for i in range(n):
                g[i] = M[i]
        if _factor(d, X, Y, free, 0.0, D, W, floor if rounds == 1 else 0.0) > 0:
            return rounds, -1
        _solve(D, W, Y, free, g, p)
        alpha = 1.0
        for i in range(n):
            reach[i] = 2.0
            if free[i] and p[i] > 0.0:
                reach[i] = (hi[i] - x[i]) / p[i]
            elif free[i] and p[i] < 0.0:
                reach[i] = (lo[i] - x[i]) / p[i]
            alpha = min(alpha, reach[i])
        alpha = max(alpha, 0.0)
        for i in range(n):
            if free[i]:
                x[i] += alpha * p[i]
        if alpha < 1.0:
            for i in range(n):
                if free[i] and reach[i] <= alpha * (1.0 + 1e-12) + 1e-300:
                    side[i] = 1 if p[i] > 0.0 else -1
                    x[i] = hi[i] if p[i] > 0.0 else lo[i]
            continue
        if not held:
            return rounds, 1  # the free Newton step: optimal
        _matvec(d, X, Y, x, g)
        worst, violation = -1, tol
        for i in range(n):
            if side[i] != 0:
                v = side[i] * (g[i] - M[i])
                if v > violation:
                    worst, violation = i, v
        if worst < 0:
            return rounds, 1
        side[worst] = 0
    return rounds, 0
