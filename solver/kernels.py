"""Compiled kernels of the real-time tick (numba) and the workspace they fill.

At n = 10 the physics of one tick is a few thousand floating-point operations; done as
dozens of small numpy calls (`kinematics`, `cables`, `statics`, the numpy reference) it
costs far more in call overhead than in arithmetic.  Here the same quantities come from
two fused loops compiled by numba (`cache=True`: compiled once, then loaded from the
on-disk cache next to this file, or in `NUMBA_CACHE_DIR`):

- `configuration_kernel`: the product-of-exponentials scan over the 2n half-motions
  (frames {i_up}, contact frames, axes ω_i, contacts c_i, markers, centres of mass, tip),
  the cable spans g_ij with dg/dθ_i and d²g/dθ_i², the tip Jacobian rows, the contact
  rolling ω × ∂c/∂θ and the gravity moments and their Jacobian: `statics.configuration_terms`;
- `moments_kernel` and `stiffness_kernel`: tensions T, moments M and K = ∂M/∂θ for the
  inputs L, F: `statics.combine_terms` and `statics.with_stiffness_terms`; K in its O(n)
  generator form (`structured.Stiffness`: a diagonal, the symmetric pair [g | ω],
  [-k·g | J × F + Q] and, for a follower force, the pair (F × J, ω)).

They write into a `CompiledWorkspace` allocated once per estimator, in the manner of
Pinocchio's model/data split: the robot's constants are an immutable float vector, and
each of two configuration slots (the current estimate and the trial) is one flat buffer
with fixed views on it, reused every tick.  The numpy functions stay the reference that
the tests compare these with (equal to round-off).

Set HRM_NO_JIT=1 (or run without numba) to use the numpy path everywhere: `available()`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .cables import cable_geometry
from .geometry import Geometry
from .jit import NO_JIT_VARIABLE as NO_JIT_VARIABLE  # re-exported: the switch's name
from .jit import NUMBA, available
from .kinematics import Frames
from .model import Model, State
from .params import RobotParams
from .statics import StaticsTerms, with_stiffness_terms
from .stops import LIMIT_SLACK
from .structured import Hessian, Stiffness

_NUMBA = NUMBA


def _kernel(signature: str):
    """Decorator: the function compiled by numba for `signature` (nopython, cached on disk,
    so compiled once and loaded at import afterwards), or left as it is without numba.

    Explicit signatures (C-contiguous float64 arrays) compile or load every kernel at
    import, never in a tick; callers pass contiguous float arrays."""

    def decorate(fn):
        if _NUMBA is None:
            return fn
        try:
            return _NUMBA.njit(signature, cache=True, nogil=True)(fn)
        except RuntimeError:  # no writable cache directory: compile in every process instead
            warnings.warn(f"numba cannot cache {fn.__name__} (set NUMBA_CACHE_DIR to a writable "
                          "directory); it is compiled at every start", RuntimeWarning, stacklevel=2)
            return _NUMBA.njit(signature, nogil=True)(fn)

    return decorate


#: numba types of the kernels' arguments: C-contiguous float64 vectors and matrices
_V, _A = "float64[::1]", "float64[:, ::1]"


# --- the model vector: robot constants, immutable -------------------------------------------
def supports(model: Model) -> bool:
    """True when the compiled tick covers the model's effect units: every unit's statics
    terms take the forms the kernels fold in (`effects.CompiledForm`: one linear spring κ
    at every joint, in `moments_kernel` and `stiffness_kernel`; a tension factor along the
    cables, such as capstan friction, the `fac` of `moments_kernel`, whose stiffness is the
    numpy reference's; a tension offset per cable, lumped friction, the `off` of both),
    input-side units being applied before the tick.  Otherwise the estimator runs the numpy
    reference."""
    return model.compiled_form is not None


def model_vector(p: RobotParams) -> np.ndarray:
    """The constants the kernels read: r, d, h, L_ee, masses, g, gravity switch, T_pre, k,
    then σ·p and c of every (joint, cable) pair (`cables.cable_geometry`), (12 + 8n,)."""
    geo = cable_geometry(p)
    head = [p.rolling_radius, p.d, p.segment_height, p.tip_offset, p.segment_mass, p.tip_mass,
            *p.gravity, float(p.has_gravity), p.pretension, p.k]
    return np.concatenate([np.asarray(head, dtype=float), geo.sp.ravel(), geo.c.ravel()])


# --- one configuration slot: a flat buffer and its layout -------------------------------------
#: fields of a slot buffer in order, with their shapes for n joints
_FIELDS = ("theta", "R_up", "o_up", "axes", "contacts", "markers", "com", "tip", "spans",
           "lengths", "dg", "d2g", "tip_jacobian", "contact_roll", "gravity_moments",
           "gravity_q", "gravity_diag", "moments", "tensions", "stiff_d", "sym_S", "sym_T", "follow_X",
           "hess_d", "hess_Y", "hess_X_tip", "hess_Y_tip")
#: generators of K's symmetric part: 4 cables, then the 3 of the loads on the axes ω
_RANK = 7


def _shapes(n: int) -> tuple[tuple[int, ...], ...]:
    return ((n,), (n + 1, 3, 3), (n + 1, 3), (n, 3), (n, 3), (n, 3), (n, 3), (3,), (n, 4), (4,),
            (n, 4), (n, 4), (n, 3), (n, 3), (n,), (n, 3), (n,), (n,), (4,), (n,), (n, _RANK),
            (n, _RANK), (n, 3), (n,), (n, _RANK), (n, _RANK + 6), (n, _RANK + 6))


@_kernel("int64[::1](int64)")
def _offsets(n):
    """Start of every field of `_FIELDS` in a slot buffer, and its total size (last entry)."""
    sizes = (n, 9 * (n + 1), 3 * (n + 1), 3 * n, 3 * n, 3 * n, 3 * n, 3, 4 * n, 4, 4 * n, 4 * n,
             3 * n, 3 * n, n, 3 * n, n, n, 4, n, 7 * n, 7 * n, 3 * n, n, 7 * n, 13 * n, 13 * n)
    out = np.zeros(len(sizes) + 1, dtype=np.int64)
    for i in range(len(sizes)):
        out[i + 1] = out[i] + sizes[i]
    return out


@_kernel(f"{_A}({_V}, int64[::1], int64, int64, int64)")
def _field(buf, o, i, n, width):
    """Field i of a slot buffer as an (n, width) view (offsets o)."""
    return buf[o[i]:o[i + 1]].reshape((n, width))


@_kernel(f"void({_V}, float64, {_V}, {_V}, {_A})")
def _add_weight(p, m, g, PxF, PF):
    """Add the weight f = m·g at point p to the sums Σ p × f and Σ p fᵀ."""
    f0, f1, f2 = m * g[0], m * g[1], m * g[2]
    PxF[0] += p[1] * f2 - p[2] * f1
    PxF[1] += p[2] * f0 - p[0] * f2
    PxF[2] += p[0] * f1 - p[1] * f0
    for a in range(3):
        PF[a, 0] += p[a] * f0
        PF[a, 1] += p[a] * f1
        PF[a, 2] += p[a] * f2


@_kernel(f"void({_V}, {_V}, {_A}, {_A}, {_A}, {_A}, {_V}, {_A}, {_V})")
def _gravity_terms(model, tip, w, c, com, roll, M, Qout, diag):
    """Gravity moments M (n,) and their Jacobian's generators into M, Qout (n,3) and diag
    (n,): K_ab = ω_a·Q_b (a < b), mirrored, K_bb = diag_b (see `configuration_kernel`)."""
    n = w.shape[0]
    g = model[6:9]
    m_seg, m_tip = model[4], model[5]
    Fs = np.zeros(3)
    PxF = np.zeros(3)
    PF = np.zeros((3, 3))
    G = np.empty((3, 3))
    Q = np.empty(3)
    for b in range(n - 1, -1, -1):
        for a in range(3):
            f = m_seg * g[a]
            Fs[a] += f
        _add_weight(com[b], m_seg, g, PxF, PF)
        if b == n - 1:
            for a in range(3):
                Fs[a] += m_tip * g[a]
            _add_weight(tip, m_tip, g, PxF, PF)
        cx = (c[b, 1] * Fs[2] - c[b, 2] * Fs[1], c[b, 2] * Fs[0] - c[b, 0] * Fs[2],
              c[b, 0] * Fs[1] - c[b, 1] * Fs[0])
        M[b] = w[b, 0] * (PxF[0] - cx[0]) + w[b, 1] * (PxF[1] - cx[1]) + w[b, 2] * (PxF[2] - cx[2])
        for a in range(3):
            for e in range(3):
                G[a, e] = PF[a, e] - c[b, a] * Fs[e]
        trace = G[0, 0] + G[1, 1] + G[2, 2]
        for a in range(3):
            Q[a] = G[a, 0] * w[b, 0] + G[a, 1] * w[b, 1] + G[a, 2] * w[b, 2] - trace * w[b, a]
        for a in range(3):
            Qout[b, a] = Q[a]
        diag[b] = (w[b, 0] * Q[0] + w[b, 1] * Q[1] + w[b, 2] * Q[2]
                   - Fs[0] * roll[b, 0] - Fs[1] * roll[b, 1] - Fs[2] * roll[b, 2])


@_kernel(f"void({_V}, {_V}, int64[::1], {_V})")
def configuration_kernel(theta, model, o, buf):
    """Fill a slot buffer (field offsets o) with everything the statics needs at θ (rad):
    the numbers of `statics.configuration_terms`, by one product-of-exponentials scan.

    Joint i (0-based; even = pan about x, odd = tilt about y) composes, from U_{i-1}, the
    contact frame C_i = U_{i-1}·Rot(θ_i/2) (origin o_i, z towards c_i = o_i + r·z) and
    U_i = C_i·Tz(2r)·Rot(θ_i/2)·Tz(-d).  Gravity: suffix sums over the segments distal to
    each joint of the weights f, p × f and p fᵀ give M_b = ω_b·(Σ p×f - c_b × Σ f) and
    K_ab = ω_a·Q_b (a <= b), Q_b = (G_b - tr G_b·I)·ω_b, G_b = Σ (p - c_b) fᵀ, with the
    diagonal's contact rolling -Σf·(ω_b × ∂c_b/∂θ_b).  Flat indexing throughout (a view
    costs more than the arithmetic at small n).
    """
    n = theta.shape[0]
    r, d, h, tip_off = model[0], model[1], model[2], model[3]
    t_, R_, O_, W_, C_, MK_, COM_, TIP_ = o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7]
    G_, LEN_, DG_, D2G_, J_, ROLL_ = o[8], o[9], o[10], o[11], o[12], o[13]
    SP_, CC_ = 12, 12 + 4 * n  # σ·p and c of every (joint, cable) pair, in the model vector
    for a in range(9):
        buf[R_ + a] = 1.0 if a % 4 == 0 else 0.0
    for a in range(3):
        buf[O_ + a] = 0.0
    for j in range(4):
        buf[LEN_ + j] = 0.0
    c0 = c1 = c2 = 0.0  # one row of the contact frame C_i
    for i in range(n):
        buf[t_ + i] = theta[i]
        half = 0.5 * theta[i]
        c, s = np.cos(half), np.sin(half)
        U, N, Oi, On = R_ + 9 * i, R_ + 9 * i + 9, O_ + 3 * i, O_ + 3 * i + 3
        pan = i % 2 == 0
        for a in range(3):
            u0, u1, u2 = buf[U + 3 * a], buf[U + 3 * a + 1], buf[U + 3 * a + 2]
            if pan:  # Rot_x(θ/2) = [[1,0,0],[0,c,-s],[0,s,c]], applied twice
                c0, c1, c2 = u0, c * u1 + s * u2, c * u2 - s * u1
                n0, n1, n2 = c0, c * c1 + s * c2, c * c2 - s * c1
                buf[W_ + 3 * i + a] = c0
            else:  # Rot_y(θ/2) = [[c,0,s],[0,1,0],[-s,0,c]]
                c0, c1, c2 = c * u0 - s * u2, u1, s * u0 + c * u2
                n0, n1, n2 = c * c0 - s * c2, c1, s * c0 + c * c2
                buf[W_ + 3 * i + a] = c1
            buf[N + 3 * a], buf[N + 3 * a + 1], buf[N + 3 * a + 2] = n0, n1, n2
            contact = buf[Oi + a] + r * c2
            buf[C_ + 3 * i + a] = contact
            buf[ROLL_ + 3 * i + a] = -0.5 * (contact - buf[Oi + a])
            origin = buf[Oi + a] + 2.0 * r * c2 - d * n2
            buf[On + a] = origin
            buf[MK_ + 3 * i + a] = origin + n2 * (d - r)
            buf[COM_ + 3 * i + a] = origin + n2 * (d + h / 2 - r)
        for j in range(4):
            cs, ss = model[CC_ + 4 * i + j] * c, model[SP_ + 4 * i + j] * s
            g = 2.0 * r - 2.0 * cs + 2.0 * ss
            buf[G_ + 4 * i + j] = g
            buf[DG_ + 4 * i + j] = model[CC_ + 4 * i + j] * s + model[SP_ + 4 * i + j] * c
            buf[D2G_ + 4 * i + j] = 0.5 * (cs - ss)
            buf[LEN_ + j] += g
    for a in range(3):
        buf[TIP_ + a] = buf[O_ + 3 * n + a] + buf[R_ + 9 * n + 3 * a + 2] * (d + tip_off - r)
    p0, p1, p2 = buf[TIP_], buf[TIP_ + 1], buf[TIP_ + 2]
    for i in range(n):
        w, c = W_ + 3 * i, C_ + 3 * i
        x, y, z = p0 - buf[c], p1 - buf[c + 1], p2 - buf[c + 2]
        buf[J_ + 3 * i] = buf[w + 1] * z - buf[w + 2] * y
        buf[J_ + 3 * i + 1] = buf[w + 2] * x - buf[w] * z
        buf[J_ + 3 * i + 2] = buf[w] * y - buf[w + 1] * x
    if model[9] != 0.0:
        _gravity_terms(model, buf[TIP_:TIP_ + 3], _field(buf, o, 3, n, 3), _field(buf, o, 4, n, 3),
                       _field(buf, o, 6, n, 3), _field(buf, o, 13, n, 3), buf[o[14]:o[15]],
                       _field(buf, o, 15, n, 3), buf[o[16]:o[17]])


@_kernel(f"void({_V}, int64[::1], int64, {_V}, boolean, {_V})")
def _base_force(buf, o, n, F, tip_frame, out):
    """F in the base frame: R_tip·F for a tip-frame (follower) force, else F."""
    if tip_frame:
        R = o[1] + 9 * n
        for a in range(3):
            out[a] = buf[R + 3 * a] * F[0] + buf[R + 3 * a + 1] * F[1] + buf[R + 3 * a + 2] * F[2]
    else:
        for a in range(3):
            out[a] = F[a]


@_kernel(f"void({_V}, int64[::1], {_V}, {_V}, {_V}, boolean, float64, {_A}, {_V})")
def moments_kernel(model, o, buf, L, F, tip_frame, kappa, fac, off):
    """Tensions T_j = max(0, T_pre + k(l_j - L_j)) and joint moments
    M_i = -Σ_j (fac_ij·T_j - off_j)·∂g_ij/∂θ_i + J_i·F_base + M_grav,i - κθ_i into the slot
    buffer, for commands L (m), tip force F (N; `tip_frame`: a follower force), the capstan
    factors `fac` (n,4) (ones without friction) and the cables' tension offsets `off` (4,) N
    (lumped friction; zeros without): `statics.combine_terms`."""
    n = fac.shape[0]
    t_, LEN_, DG_, J_, GM_, M_, T_ = o[0], o[9], o[10], o[12], o[14], o[17], o[18]
    pre, k = model[10], model[11]
    for j in range(4):
        buf[T_ + j] = max(0.0, pre + k * (buf[LEN_ + j] - L[j]))
    T0, T1, T2, T3 = buf[T_], buf[T_ + 1], buf[T_ + 2], buf[T_ + 3]
    Fb = np.empty(3)
    _base_force(buf, o, n, F, tip_frame, Fb)
    gravity = model[9] != 0.0
    for i in range(n):
        g, J = DG_ + 4 * i, J_ + 3 * i
        m = -((fac[i, 0] * T0 - off[0]) * buf[g] + (fac[i, 1] * T1 - off[1]) * buf[g + 1]
              + (fac[i, 2] * T2 - off[2]) * buf[g + 2] + (fac[i, 3] * T3 - off[3]) * buf[g + 3])
        m += buf[J] * Fb[0] + buf[J + 1] * Fb[1] + buf[J + 2] * Fb[2]
        if gravity:
            m += buf[GM_ + i]
        buf[M_ + i] = m - kappa * buf[t_ + i]


@_kernel(f"void({_V}, int64[::1], {_V}, {_V}, boolean, float64, {_V}, {_V})")
def stiffness_kernel(model, o, buf, F, tip_frame, kappa, off, gain):
    """K = ∂M/∂θ N·m/rad in generator form into the slot buffer, O(n), from the tensions
    `moments_kernel` left there (no tension factor; the cables' offsets `off` (4,) N with
    ∂off/∂T `gain` (4,), zeros without): the diagonal d, the symmetric pair S = [g' | ω],
    T = [-k[T_j>0](1 - gain_j)·g' | J × F_base + Q_grav] (K_ab = K_ba = S_a·T_b, a < b:
    the springs' rank 4 and the loads', the tip force F·∂²p_tip/∂θ_a∂θ_b = ω_a·(J_b × F))
    and, for a follower force, X = F_base × J (K += X ωᵀ): `statics.with_stiffness_terms`.
    Also the step's H = -sym(K) in the generator form of `structured.Hessian`."""
    n = o[1] - o[0]
    W_, DG_, D2G_, J_, ROLL_, GQ_, GD_ = o[3], o[10], o[11], o[12], o[13], o[15], o[16]
    T_, D_, S_, TT_, X_ = o[18], o[19], o[20], o[21], o[22]
    HD_, HB_, HX_, HY_ = o[23], o[24], o[25], o[26]
    k = model[11]
    Fb = np.empty(3)
    _base_force(buf, o, n, F, tip_frame, Fb)
    f0, f1, f2 = Fb[0], Fb[1], Fb[2]
    gravity = model[9] != 0.0
    for a in range(n):
        g, c, S, T = DG_ + 4 * a, D2G_ + 4 * a, S_ + _RANK * a, TT_ + _RANK * a
        d = -kappa
        for j in range(4):
            tj = buf[T_ + j]
            dT = k * (1.0 - gain[j]) if tj > 0 else 0.0
            buf[S + j] = buf[g + j]
            buf[T + j] = -dT * buf[g + j]
            d -= dT * buf[g + j] * buf[g + j] + (tj - off[j]) * buf[c + j]
        w, J, rl = W_ + 3 * a, J_ + 3 * a, ROLL_ + 3 * a
        v0 = buf[J + 1] * f2 - buf[J + 2] * f1  # J_a × F
        v1 = buf[J + 2] * f0 - buf[J] * f2
        v2 = buf[J] * f1 - buf[J + 1] * f0
        d += buf[w] * v0 + buf[w + 1] * v1 + buf[w + 2] * v2
        d -= buf[rl] * f0 + buf[rl + 1] * f1 + buf[rl + 2] * f2
        if gravity:
            q = GQ_ + 3 * a
            v0, v1, v2 = v0 + buf[q], v1 + buf[q + 1], v2 + buf[q + 2]
            d += buf[GD_ + a]
        buf[S + 4], buf[S + 5], buf[S + 6] = buf[w], buf[w + 1], buf[w + 2]
        buf[T + 4], buf[T + 5], buf[T + 6] = v0, v1, v2
        if tip_frame:
            X = X_ + 3 * a
            buf[X] = f1 * buf[J + 2] - f2 * buf[J + 1]  # F_base × J_a
            buf[X + 1] = f2 * buf[J] - f0 * buf[J + 2]
            buf[X + 2] = f0 * buf[J + 1] - f1 * buf[J]
            d += buf[X] * buf[w] + buf[X + 1] * buf[w + 1] + buf[X + 2] * buf[w + 2]
        buf[D_ + a] = d
        # the step's H = -½(K + Kᵀ) (`Stiffness.hessian`): d_H = -d, H_ab = X_a·Y_b (a < b) with
        # X = S, Y = -T; a follower force adds the columns X += [F×J | ω], Y += -[ω/2 | F×J/2]
        buf[HD_ + a] = -d
        if tip_frame:
            X, Y = HX_ + (_RANK + 6) * a, HY_ + (_RANK + 6) * a
            for c in range(_RANK):
                buf[X + c] = buf[S + c]
                buf[Y + c] = -buf[T + c]
            for c in range(3):
                buf[X + _RANK + c] = buf[X_ + 3 * a + c]
                buf[X + _RANK + 3 + c] = buf[w + c]
                buf[Y + _RANK + c] = -0.5 * buf[w + c]
                buf[Y + _RANK + 3 + c] = -0.5 * buf[X_ + 3 * a + c]
        else:
            for c in range(_RANK):
                buf[HB_ + _RANK * a + c] = -buf[T + c]


@_kernel(f"float64({_V}, {_V}, float64, float64)")
def moment_residual_kernel(moments, theta, limit, slack):
    """max |M_i| over joints, where a moment pushing a joint into its stop counts as zero:
    `stops.moment_residual`."""
    out = 0.0
    for i in range(theta.shape[0]):
        m = moments[i]
        if theta[i] >= limit - slack:
            m = min(m, 0.0)
        if theta[i] <= -limit + slack:
            m = max(m, 0.0)
        if not abs(m) <= out:  # also propagates NaN
            out = abs(m)
    return out


@_kernel(f"void({_V}, {_V}, float64, float64, boolean[::1])")
def on_stops_kernel(moments, theta, limit, slack, held):
    """held_i: joint i rests on a stop with its moment pushing into it (`stops.joints_on_stops`)."""
    for i in range(theta.shape[0]):
        held[i] = ((theta[i] >= limit - slack and moments[i] > 0)
                   or (theta[i] <= -limit + slack and moments[i] < 0))


@_kernel(f"void({_V}, {_V}, {_V}, {_V}, float64, float64, float64, float64, {_V}, {_V}, {_V}, boolean[::1])")
def step_frame_kernel(theta, lengths, L, T, limit, radius, pre, k, lo, hi, T_lin, taut):
    """The step QP's box lo, hi = max(-θ_max - θ, -Δ), min(θ_max - θ, Δ), the cables' spring
    law T_pre + k(l - L) before the clamp and which cables are taut (T > 0)."""
    for i in range(theta.shape[0]):
        lo[i] = max(-limit - theta[i], -radius)
        hi[i] = min(limit - theta[i], radius)
    for j in range(4):
        T_lin[j] = pre + k * (lengths[j] - L[j])
        taut[j] = T[j] > 0


@_kernel(f"boolean({_V}, float64, {_V}, {_A}, boolean[::1], boolean[::1])")
def cables_crossing_kernel(T_lin, k, step, dg, taut, ends_taut):
    """ends_taut_j: cable j taut after the step by its linearised tension
    T_lin_j + k·Σ_i dg_ij δ_i; returns whether that differs from `taut` (a cable crossed the
    kink of max(0, ·))."""
    changed = False
    for j in range(4):
        t = 0.0
        for i in range(step.shape[0]):
            t += step[i] * dg[i, j]
        ends_taut[j] = T_lin[j] + k * t > 0
        changed = changed or ends_taut[j] != taut[j]
    return changed


@_kernel(f"float64({_V}, {_V}, {_A}, {_A}, {_A}, {_V}, {_V}, float64, boolean, {_V}, {_V})")
def predictor_rhs_kernel(d_now, d_last, dg, J, R, tensions, moments, k, tip_frame, tangent, parabola):
    """The right-hand sides whose H⁻¹ moves the last estimate θ_k onto the equilibrium path
    at the new inputs (`tick.predicted_start`), for the inputs u = (L, F/k)'s change
    d_now since the last tick and d_last in it (zeros: unknown).

    tangent = ∂M/∂u·d_now + M_k.  When d_now = s·d_last (up to 10 % off that line,
    0 < s <= 2) the path may be taken as the parabola through θ_(k-1):
    parabola = ∂M/∂u·(d_now + s² d_last) + (1 - s²)·M_k, and s² is returned (the caller
    subtracts s²(θ_k - θ_(k-1))); otherwise 0 is returned and `parabola` is left as it was.
    ∂M/∂u·du = k·(Σ_j ∂l_j/∂θ dL_j over the taut cables (T_j = T_pre + k(l_j - L_j),
    M = -Σ T_j ∂l_j/∂θ) + J·dF), with R·dF for a force in the tip frame: exact for the
    nominal model (friction's factors on the tension are left out: it feeds a predictor)."""
    last2, cross, now2 = 0.0, 0.0, 0.0
    for i in range(7):
        last2 += d_last[i] * d_last[i]
        cross += d_now[i] * d_last[i]
        now2 += d_now[i] * d_now[i]
    s2 = 0.0
    if last2 > 0.0:
        s = cross / last2
        off2 = 0.0
        for i in range(7):
            o = d_now[i] - s * d_last[i]
            off2 += o * o
        if 0.0 < s <= 2.0 and off2 <= 0.01 * now2:
            s2 = s * s
    n = tangent.shape[0]
    for pass_ in range(2 if s2 > 0.0 else 1):
        w = s2 if pass_ else 0.0
        dL, f = np.empty(4), np.empty(3)
        for j in range(4):
            dL[j] = d_now[j] + w * d_last[j] if tensions[j] > 0.0 else 0.0
        for a in range(3):
            f[a] = d_now[4 + a] + w * d_last[4 + a]
        if tip_frame:
            f0, f1, f2 = f[0], f[1], f[2]
            for a in range(3):
                f[a] = R[a, 0] * f0 + R[a, 1] * f1 + R[a, 2] * f2
        out = parabola if pass_ else tangent
        for i in range(n):
            v = 0.0
            for j in range(4):
                v += dg[i, j] * dL[j]
            for a in range(3):
                v += J[i, a] * f[a]
            out[i] = k * v + (1.0 - w) * moments[i]
    return s2


@_kernel(f"boolean({_V}, {_V}, {_V})")
def closer_kernel(a, b, x):
    """max_i |a_i - x_i| < max_i |b_i - x_i|: whether a is the closer of a, b to x."""
    da, db = 0.0, 0.0
    for i in range(x.shape[0]):
        da = max(da, abs(a[i] - x[i]))
        db = max(db, abs(b[i] - x[i]))
    return da < db


@dataclass(frozen=True)
class _Prepared(Stiffness):
    """A slot's K whose H = -sym(K) `stiffness_kernel` has built along with it."""

    prepared: Hessian | None = None

    def hessian(self) -> Hessian:
        """H = -½(K + Kᵀ) as `Stiffness.hessian` builds it, without building it."""
        return self.prepared


class _Slot:
    """One configuration's data: a flat buffer, named views on it and the `Geometry` and
    `StaticsTerms` objects over those views (built once)."""

    def __init__(self, p: RobotParams) -> None:
        n = p.n_joints
        offsets = _offsets(n)
        self.buffer = np.zeros(int(offsets[-1]))
        views = {name: self.buffer[offsets[i]:offsets[i + 1]].reshape(shape)
                 for i, (name, shape) in enumerate(zip(_FIELDS, _shapes(n), strict=True))}
        for v in views.values():
            assert v.base is self.buffer  # a view, so the kernels' writes show through
        frames = Frames(views["R_up"], views["o_up"], views["axes"], views["contacts"],
                        views["markers"], views["com"], views["tip"])
        gravity = None
        if p.has_gravity:
            gravity = (views["gravity_moments"],
                       Stiffness.symmetric(views["gravity_diag"], views["axes"], views["gravity_q"]))
        self.geometry = Geometry(views["theta"], frames, views["spans"], views["lengths"],
                                 views["dg"], views["d2g"], views["tip_jacobian"],
                                 views["contact_roll"], gravity)
        self.terms = StaticsTerms(views["moments"], None, views["tensions"], frames)
        #: the span law of the last `CompiledWorkspace.terms` in this slot (None: none)
        self.law = None
        sym, turn = (views["sym_S"], views["sym_T"]), (views["follow_X"], views["axes"])
        K = _Prepared(views["stiff_d"], sym,
                      prepared=Hessian(views["hess_d"], views["sym_S"], views["hess_Y"]))
        # the follower force's X ωᵀ above and below the diagonal
        follower = _Prepared(views["stiff_d"], sym, turn, turn,
                             prepared=Hessian(views["hess_d"], views["hess_X_tip"], views["hess_Y_tip"]))
        #: the statics with K, for a base-frame and a tip-frame force
        self.stiff_terms = {
            frame: StaticsTerms(views["moments"], stiffness, views["tensions"], frames)
            for frame, stiffness in (("base", K), ("tip", follower))
        }


class CompiledWorkspace:
    """The compiled statics of one model (a `workspace.StaticsWorkspace`): the robot's
    constants (`model_vector`) and two configuration slots, the current estimate and the
    trial, reused every tick.

    A `Geometry` or `StaticsTerms` it returns is a view on a slot: it stays valid until
    that slot is filled again, i.e. while it is passed as `keep` to `configuration`.
    """

    compiled = True

    def __init__(self, model: Model) -> None:
        if not available():
            raise RuntimeError("the compiled kernels are off (numba missing or HRM_NO_JIT set)")
        form = model.compiled_form
        if form is None:
            raise ValueError(f"the compiled tick does not cover the effects {model.effects!r}")
        #: the model the kernels run (robot and effects), its units in their compiled forms
        self.model = model
        p = self.params = model.params
        #: the robot's constants as the kernels read them (`model_vector`)
        self.constants = model_vector(p)
        #: where each field of `_FIELDS` starts in a slot buffer (the kernels index it flat)
        self.layout = _offsets(p.n_joints)
        self._slots = (_Slot(p), _Slot(p))
        self._ones = np.ones((p.n_joints, 4))  # the tension factors without a span law
        self._zeros = np.zeros(4)  # the tension offsets and their gains without one
        #: whether a unit's span law is a tension offset (then read at the tick's tensions)
        self._offset = form.tension_offset
        self._kappa = form.joint_spring
        self._k = p.k
        self._held = np.zeros(p.n_joints, dtype=bool)
        n = p.n_joints
        self._frame = (np.empty(n), np.empty(n), np.empty(4), np.empty(4, dtype=bool))

    def held(self, moments: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """`stops.joints_on_stops` into the workspace's mask (valid until the next call)."""
        on_stops_kernel(moments, theta, self.params.joint_limit, LIMIT_SLACK, self._held)
        return self._held

    def residual(self, moments: np.ndarray, theta: np.ndarray) -> float:
        """`stops.moment_residual` at the robot's joint limit (N·m)."""
        return moment_residual_kernel(moments, theta, self.params.joint_limit, LIMIT_SLACK)

    def step_frame(self, geo: Geometry, terms: StaticsTerms, L: np.ndarray, theta: np.ndarray,
                   radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The step's box (lo, hi), spring law and taut cables (`step_frame_kernel`) into
        the workspace's arrays (valid until the next call)."""
        p = self.params
        step_frame_kernel(theta, geo.lengths, L, terms.tensions, p.joint_limit, radius, p.pretension,
                          self._k, *self._frame)
        return self._frame

    def cables_crossing(self, T_lin: np.ndarray, step: np.ndarray, geo: Geometry,
                        taut: np.ndarray) -> tuple[bool, np.ndarray]:
        """Whether the step takes a cable across its kink, and the cables taut after it."""
        ends_taut = np.empty(4, dtype=bool)
        return cables_crossing_kernel(T_lin, self._k, step, geo.dg, taut, ends_taut), ends_taut

    def _slot_of(self, geo: Geometry) -> _Slot | None:
        for slot in self._slots:
            if slot.geometry is geo:
                return slot
        return None

    def configuration(self, theta: np.ndarray, keep: Geometry | None = None) -> Geometry:
        """`statics.configuration_terms` at θ (rad), in the slot that does not hold `keep`."""
        slot = self._slots[1] if self._slots[0].geometry is keep else self._slots[0]
        configuration_kernel(theta, self.constants, self.layout, slot.buffer)
        return slot.geometry

    def terms(
        self, geo: Geometry, L: np.ndarray, F: np.ndarray, frame: str, units: State | None = None,
    ) -> StaticsTerms:
        """M and T at `geo` (a slot's) for L (m), F (N) in `frame`, the effect units in
        `units`: `statics.combine_terms` without the stiffness."""
        slot = self._slot_of(geo)
        # a tension-factor law (`CompiledForm.tension_factor`) does not read the tensions; a
        # tension offset (`tension_offset`) is read at the springs' tensions
        T = np.maximum(0.0, self.params.pretension + self._k * (geo.lengths - L)) if self._offset else None
        slot.law = law = self.model.span_law(geo, units, T, False)
        fac = self._ones if law is None or law.factor is None else law.factor
        off = self._zeros if law is None or law.shift is None else np.array(law.shift[0])  # writable
        moments_kernel(self.constants, self.layout, slot.buffer, L, F, frame == "tip", self._kappa, fac, off)
        return slot.terms

    def stiffened(
        self, geo: Geometry, terms: StaticsTerms, F: np.ndarray, frame: str,
        units: State | None = None,
    ) -> StaticsTerms:
        """`terms` (from `terms` at `geo`, same inputs and state) with K = ∂M/∂θ:
        `statics.with_stiffness_terms` (by numpy under a tension factor: its θ-derivative
        adds a lower triangle)."""
        if terms.stiffness is not None:
            return terms
        slot = self._slot_of(geo)
        law = slot.law
        if law is not None and law.factor is not None:
            return with_stiffness_terms(self.model, geo, terms, F, frame, units)
        off, gain = (self._zeros, self._zeros) if law is None or law.shift is None else (
            np.array(law.shift[0]), np.array(law.dshift[0]))
        stiffness_kernel(self.constants, self.layout, slot.buffer, F, frame == "tip", self._kappa, off, gain)
        return slot.stiff_terms[frame]
