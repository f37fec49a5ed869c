"""The O(n) stiffness and step QP (solver/structured.py): the generator form of K against the
dense formulas and finite differences, its matvec, the LDLᵀ solve, inertia and lowest
eigenpair against numpy, the box QP's KKT conditions; at n = 10, 50 and 200."""

import numpy as np
import pytest

from solver import Effects, Model, RobotParams, State, cable_lengths
from solver.cables import span_terms
from solver.effects import friction_factors, hole_count, smooth_abs
from solver.geometry import gravity_loads
from solver.kinematics import cross
from solver.statics import (
    combine_terms,
    configuration_terms,
    joint_moments,
    tension_switch,
)
from solver.structured import Hessian, NotDefinite, Stiffness, box_qp

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

NS = [10, 50, 200]


def robot(n, gravity=False):
    if gravity:
        return RobotParams(n_joints=n, segment_mass=2e-4, tip_mass=2e-3, gravity=(0.0, -9.81, 1.0))
    return RobotParams(n_joints=n)


def case(p, rng, slack=True, on_limits=True):
    """A configuration with some joints on their stops, commands with cable 1 slack."""
    theta = rng.uniform(-0.3, 0.3, p.n_joints) * min(1.0, 20 / p.n_joints)
    if on_limits:
        theta[::7] = p.joint_limit * np.sign(rng.normal(size=theta[::7].size))
    L = cable_lengths(p, theta) + rng.normal(0, 5e-5, 4)
    if slack:
        L[1] += 1e-3  # far more than T_pre/k: cable 1 is slack
    return theta, L, rng.normal(0, 0.5, 3)


def model_state(p, effects, slide):
    """The model of robot p with `effects` and its state with friction's `slide`."""
    model = Model(p, effects)
    return model, (State(model) if slide is None else State(model, slide=slide))


def dense_stiffness(p, theta, L, F, frame, effects, slide):
    """K by the dense formulas (the reference the generator form replaced): n×n products."""
    geo = configuration_terms(p, theta)
    fk, G = geo.frames, geo.dg
    model, state = model_state(p, effects, slide)
    T = combine_terms(model, geo, L, F, frame, state, with_stiffness=False).tensions
    dT = p.k * (T > 0)
    n = p.n_joints
    if effects.cable_friction and slide is not None and np.any(slide):
        mu = effects.cable_friction
        a, da = smooth_abs(theta)
        s = np.broadcast_to(np.asarray(slide, float), (hole_count(n), 4))
        E = np.cumsum(s * np.repeat(a / 2, 2)[: hole_count(n), None], axis=0)[0::2]
        fac = np.exp(-mu * E)
        dE = np.zeros((n, n, 4))  # ∂E_ij/∂θ_m
        for i in range(n):
            for m in range(i + 1):
                dE[i, m] = s[2 * m] * da[m] / 2 + (s[2 * m + 1] * da[m] / 2 if m < i else 0.0)
        K = -(fac * G * dT) @ G.T - np.diag((T * fac * geo.d2g).sum(axis=1))
        K += mu * np.einsum("ij,imj->im", T * fac * G, dE)
    else:
        K = -(G * dT) @ G.T - np.diag(geo.d2g @ T)
    F_base = fk.tip_rotation @ F if frame == "tip" else F
    w = fk.axes
    A = w @ cross(geo.tip_jacobian, F_base).T
    upper = np.triu(np.ones((n, n), dtype=bool))
    K += np.where(upper, A, A.T) - np.diag(geo.contact_roll @ F_base)
    if frame == "tip":
        K += cross(F_base, geo.tip_jacobian) @ w.T
    if p.has_gravity:
        Fs, _, PF = (np.cumsum(x[::-1], axis=0)[::-1] for x in gravity_loads(p, fk))
        Gm = PF - fk.contacts[:, :, None] * Fs[:, None, :]
        Q = np.einsum("nij,nj->ni", Gm, w) - np.einsum("nii->n", Gm)[:, None] * w
        Ag = w @ Q.T
        K += np.where(upper, Ag, Ag.T) - np.diag(np.einsum("ni,ni->n", Fs, geo.contact_roll))
    return K - effects.joint_stiffness * np.eye(n)


EFFECTS = {
    "nominal": (Effects(), None),
    "friction-per-cable": (Effects(cable_friction=0.15, joint_stiffness=0.01),
                           np.array([1.0, -1.0, 0.0, 1.0])),
    "friction-per-hole": (Effects(cable_friction=0.1), "holes"),
}


@pytest.mark.parametrize("n", NS)
@pytest.mark.parametrize("frame", ["base", "tip"])
@pytest.mark.parametrize("effect", list(EFFECTS))
@pytest.mark.parametrize("gravity", [False, True], ids=["no-gravity", "gravity"])
def test_structured_stiffness_is_the_dense_stiffness(n, frame, effect, gravity):
    """Loads in both frames, gravity, friction, a slack cable, joints on their limits: the
    generator form's matrix and matvec equal the dense formulas to round-off."""
    rng = np.random.default_rng(n)
    p = robot(n, gravity)
    effects, slide = EFFECTS[effect]
    if isinstance(slide, str):
        slide = np.sign(rng.normal(size=(hole_count(n), 4)))
    theta, L, F = case(p, rng)
    model, state = model_state(p, effects, slide)
    terms = combine_terms(model, configuration_terms(p, theta), L, F, frame, state)
    assert terms.tensions[1] == 0.0  # the slack cable
    K = terms.stiffness
    ref = dense_stiffness(p, theta, L, F, frame, effects, slide)
    scale = np.abs(ref).max()
    assert np.abs(K.dense() - ref).max() < 1e-12 * scale
    x = rng.normal(size=n)
    assert np.abs(K.matvec(x) - ref @ x).max() < 1e-12 * scale * np.abs(x).sum()
    H = K.hessian()
    assert np.abs(H.dense() + 0.5 * (ref + ref.T)).max() < 1e-12 * scale
    assert np.abs(H.matvec(x) + 0.5 * (ref + ref.T) @ x).max() < 1e-12 * scale * np.abs(x).sum()


@pytest.mark.parametrize("frame", ["base", "tip"])
def test_structured_stiffness_matches_finite_differences(frame):
    """K = ∂M/∂θ at n = 50 with everything on, against central differences of M."""
    rng = np.random.default_rng(3)
    p = robot(50, gravity=True)
    effects, slide = Effects(cable_friction=0.1, joint_stiffness=0.01), np.sign(rng.normal(size=(99, 4)))
    theta, L, F = case(p, rng, on_limits=False)
    model, state = model_state(p, effects, slide)
    K = combine_terms(model, configuration_terms(p, theta), L, F, frame, state).stiffness.dense()
    h = 1e-6
    fd = np.empty_like(K)
    for i in range(p.n_joints):
        e = np.zeros(p.n_joints)
        e[i] = h
        fd[:, i] = (joint_moments(p, theta + e, L, F, frame, effects, slide)
                    - joint_moments(p, theta - e, L, F, frame, effects, slide)) / (2 * h)
    assert np.abs(K - fd).max() < 1e-7 * np.abs(K).max()


@pytest.mark.parametrize("n", NS)
def test_tension_switch_in_generator_form(n):
    """ΔK of the tension switch (a slack cable made taut, a taut one slack) in generator form
    equals its dense product."""
    rng = np.random.default_rng(n + 1)
    p = robot(n)
    theta, L, F = case(p, rng)
    for effects, slide in (EFFECTS["nominal"], EFFECTS["friction-per-cable"]):
        geo = configuration_terms(p, theta)
        model, state = model_state(p, effects, slide)
        terms = combine_terms(model, geo, L, F, "base", state)
        taut = np.array([True, True, False, True])
        _, dK = tension_switch(model, geo, terms, L, taut, state)
        switched = taut.astype(float) - (terms.tensions > 0)
        T_model = np.where(taut, p.pretension + p.k * (geo.lengths - L), 0.0)
        dT = T_model - terms.tensions
        fac = np.ones((n, 4))
        if slide is not None:
            fac = friction_factors(theta, effects.cable_friction, slide, False)[0]
        dense = -p.k * (fac * geo.dg * switched) @ geo.dg.T - np.diag((fac * geo.d2g) @ dT)
        if slide is None:
            assert np.abs(dK.dense() - dense).max() < 1e-12 * np.abs(dense).max()
        else:  # the friction part adds a lower triangle: check the rank-4 and diagonal part
            strict_upper = np.triu(np.ones((n, n), dtype=bool), 1)
            assert np.abs((dK.dense() - dense)[strict_upper]).max() < 1e-12 * np.abs(dense).max()


def random_hessian(n, rng, r=7, definite=True):
    X, Y = rng.normal(size=(n, r)), rng.normal(size=(n, r)) / n
    H = Hessian(rng.uniform(1.0, 2.0, n), X, Y)
    lam = np.linalg.eigvalsh(H.dense())
    # definite: λ_min = 1; else one negative eigenvalue, halfway below the next one
    return H.shifted(1.0 - lam[0] if definite else -0.5 * (lam[0] + lam[1]))


@pytest.mark.parametrize("n", NS)
def test_inertia_and_lowest_eigenpair(n):
    """Positive definiteness by the LDLᵀ pivots, the lowest eigenvalue bracketed from below
    and its vector, on a free subset too, against numpy's eigh."""
    rng = np.random.default_rng(n + 2)
    H = random_hessian(n, rng, definite=False)
    Hd = H.dense()
    lam, vec = np.linalg.eigh(Hd)
    assert lam[0] < 0 and not H.is_positive_definite()
    assert H.shifted(-lam[0] + 1e-9 * abs(lam[0])).is_positive_definite()
    assert not H.shifted(-lam[0] - 1e-6 * abs(lam[0])).is_positive_definite()
    below = H.lowest_eigenvalue_below()
    assert below < lam[0] and below > lam[0] - 2e-3 * abs(lam[0])
    value, v = H.lowest_eigenpair()
    assert value == pytest.approx(lam[0], rel=1e-9)
    assert abs(abs(v @ vec[:, 0]) - 1) < 1e-9
    free = np.ones(n, dtype=bool)
    free[rng.choice(n, 3, replace=False)] = False
    H = H.shifted(-0.5 * (lam[3] + lam[4]))  # four negative eigenvalues: the block keeps one
    Hd = H.dense()
    sub = np.linalg.eigh(Hd[np.ix_(free, free)])
    assert sub[0][0] < 0
    value, v = H.lowest_eigenpair(free)
    assert value == pytest.approx(sub[0][0], rel=1e-9)
    assert np.all(v[~free] == 0) and abs(abs(v[free] @ sub[1][:, 0]) - 1) < 1e-9
    assert H.shifted(1.0 - lam[0]).lowest_eigenpair() is None


@pytest.mark.parametrize("n", NS)
def test_box_qp_meets_the_kkt_conditions(n):
    """The active-set QP on a box with many bounds active, held joints, and a free solve:
    the KKT conditions hold to round-off; without active bounds it is H⁻¹M."""
    rng = np.random.default_rng(n + 3)
    H = random_hessian(n, rng)
    Hd = H.dense()
    M = rng.normal(size=n)
    free_solution = np.linalg.solve(Hd, M)
    x, rounds, ok, factor = box_qp(H, M, np.full(n, -1e3), np.full(n, 1e3), np.zeros(n, np.int8), 5)
    assert ok and rounds == 1 and np.abs(x - free_solution).max() < 1e-10 * np.abs(free_solution).max()
    assert np.abs(factor.solve(M) - free_solution).max() < 1e-10 * np.abs(free_solution).max()
    radius = 0.5 * np.median(np.abs(free_solution))
    lo, hi = np.full(n, -radius), np.full(n, radius)
    lo[0], hi[1] = 0.0, 0.0  # two joints on their stops
    side = np.zeros(n, np.int8)
    side[1] = 1
    x, rounds, ok, factor = box_qp(H, M, lo, hi, side, 10 * n)
    assert ok and np.all(x >= lo) and np.all(x <= hi)
    assert rounds > 1 and not factor.free[1]  # the held joint stays on its stop
    g = Hd @ x - M
    tol = 1e-10 * np.abs(M).max()
    inside = (x > lo) & (x < hi)
    assert np.abs(g[inside]).max() < tol
    assert np.all(g[x == lo] >= -tol) and np.all(g[x == hi] <= tol)
    assert (~inside).sum() > n // 4  # the box does bind
    # a pivot below the floor (pivots of a definite H are <= its diagonal) or below zero is
    # refused by the first factorisation
    lam = np.linalg.eigvalsh(Hd)[0]
    near = H.shifted(-lam + 1e-3)
    with pytest.raises(NotDefinite):
        box_qp(near, M, lo, hi, np.zeros(n, np.int8), 5, floor=1.01 * float(near.d.min()))
    with pytest.raises(NotDefinite):
        box_qp(H.shifted(-lam - 1e-3), M, lo, hi, np.zeros(n, np.int8), 5)


def test_generators_add_and_share():
    """Pieces on the same column generator share it (rank stays), diagonals just add."""
    rng = np.random.default_rng(5)
    n = 12
    w = rng.normal(size=(n, 3))
    a = Stiffness.symmetric(rng.normal(size=n), w, rng.normal(size=(n, 3)))
    b = Stiffness.symmetric(rng.normal(size=n), w, rng.normal(size=(n, 3)))
    s = (a + b).plus_diagonal(0.3)
    assert s.sym[0].shape == (n, 3)
    assert np.abs(s.dense() - a.dense() - b.dense() - 0.3 * np.eye(n)).max() < 1e-12


def test_span_generators_are_the_cable_jacobian():
    """g_j = ∂l_j/∂θ, the cable generators, are the spans' own-joint derivatives."""
    p = robot(50)
    theta = np.random.default_rng(6).uniform(-0.3, 0.3, 50)
    h = 1e-6
    fd = np.stack([(cable_lengths(p, theta + h * e) - cable_lengths(p, theta - h * e)) / (2 * h)
                   for e in np.eye(50)])
    assert np.abs(span_terms(p, theta)[1] - fd).max() < 1e-9
