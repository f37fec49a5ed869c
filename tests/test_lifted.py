"""The lifted sparse step QP on OSQP (`solver.steps.lifted`): the lifting is exact, its size and
band grow linearly with n, its steps are the box QP's optimum, and OSQP is set up once."""

import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from solver import Estimator, RobotParams, cable_lengths, kinematic_angles
from solver.steps import LiftedStep, StructuredStep
from solver.steps.base import convexified_hessian
from solver.steps.lifted import EQ_SCALE, active_set_step, lifted_pattern, lifted_values
from solver.stops import joints_on_stops

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def step_qps(n, count, radius=0.05, seed=0):
    """Step QPs (K, M, lo, hi, held) of an n-joint robot near equilibria of random bends,
    loads and joints on limits, perturbed so that many bounds are active."""
    p, s = RobotParams(n_joints=n), n / 10
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        bx, by = rng.uniform(-110, 110, 2) * s
        L = cable_lengths(p, kinematic_angles(p, np.deg2rad(bx), np.deg2rad(by)))
        F = rng.normal(0, 0.3, 3)
        est = Estimator(p)
        est.update(L, F)
        est.reset(np.clip(est.joint_angles + rng.normal(0, 0.02, n), -p.joint_limit, p.joint_limit))
        theta = est.joint_angles
        _, terms = est.linearisation(L, F)
        lo = np.maximum(-p.joint_limit - theta, -radius)
        hi = np.minimum(p.joint_limit - theta, radius)
        out.append((terms.stiffness, terms.moments, lo, hi,
                    joints_on_stops(terms.moments, theta, p.joint_limit)))
    return out


def lifted_matrices(n, K, M, lo, hi, held):
    H, _ = convexified_hessian(K.hessian(), held)
    pat = lifted_pattern(n, H.Y.shape[1])
    Px, Ax, q, lower, upper = lifted_values(pat, H, H.factorised(), M, lo, hi, EQ_SCALE)
    P, A = pat.P.copy(), pat.A.copy()
    P.data, A.data = Px, Ax
    return H, pat, P, A, q, lower, upper


@pytest.mark.parametrize("n", [10, 50])
def test_lifting_is_exact(n):
    """For any δ, the auxiliary variables of the lifting (z = Lᵀδ, the scaled suffix sums)
    satisfy the equality rows, ½zᵀPz equals ½δᵀHδ up to the objective's scale, and the
    linear term is -Mᵀδ on the same scale."""
    rng = np.random.default_rng(1)
    for K, M, lo, hi, held in step_qps(n, 3):
        H, pat, P, A, q, lower, upper = lifted_matrices(n, K, M, lo, hi, held)
        scale = H.factorised().D.mean()
        eq = pat.rows - n
        Aeq = A[:eq]
        delta = rng.normal(size=n)
        # the rest of x from δ: solve the equality rows for (z, s̃), which they determine
        rest = sp.linalg.spsolve(Aeq[:, n:].tocsc(), -Aeq[:, :n] @ delta)
        x = np.concatenate([delta, rest])
        assert np.abs(Aeq @ x).max() < 1e-9 * np.abs(Aeq @ np.abs(x)).max()
        assert np.allclose(A[eq:] @ x, delta)  # the box rows read δ
        quad = x @ (P @ x)  # P: upper triangle, here diagonal
        assert quad * scale == pytest.approx(delta @ H.matvec(delta), rel=1e-9)
        assert q @ x * scale == pytest.approx(-M @ delta, rel=1e-12)
        assert np.array_equal(lower[eq:], lo) and np.array_equal(upper[eq:], hi)
        assert not lower[:eq].any() and not upper[:eq].any()


def test_lifted_qp_nonzeros_and_band_grow_linearly_in_n():
    """P's and A's nonzeros are a + b·n (the same b from n = 10 to 1000), and in the joint
    order OSQP's KKT matrix couples a joint's variables and rows only with its neighbours':
    block tridiagonal with blocks of at most 2(2 + r), so its LDLᵀ has O(n r²) entries."""
    r = 7
    sizes = [10, 20, 100, 1000]
    nnz = {n: lifted_pattern(n, r).nonzeros for n in sizes}
    per_joint = {(nnz[b] - nnz[a]) / (b - a) for a, b in itertools.pairwise(sizes)}
    assert len(per_joint) == 1 and per_joint.pop() <= 5 * r + 2
    for n in (10, 100):
        pat = lifted_pattern(n, r)
        kkt = pat.kkt().tocoo()
        joint = np.concatenate([pat.joint_of_variable(), pat.joint_of_row()])
        assert np.abs(joint[kkt.row] - joint[kkt.col]).max() == 1
        assert np.bincount(joint).max() <= 2 * (2 + r)


@pytest.mark.parametrize("n", [10, 50])
def test_lifted_step_is_the_box_qps_optimum(n):
    """On step QPs with many bounds active the lifted step equals the structured active-set
    optimum (run to completion) to 1e-9 relative; each QP takes ADMM iterations."""
    lifted, exact = LiftedStep(n), StructuredStep(n)
    exact.MAX_ROUNDS = 10 * n
    active = 0
    for K, M, lo, hi, held in step_qps(n, 8):
        a = exact.solve(K, M, lo, hi, held)
        b = lifted.solve(K, M, lo, hi, held)
        assert np.abs(a.step - b.step).max() <= 1e-9 * np.abs(a.step).max()
        assert b.curvature == pytest.approx(a.curvature, rel=1e-9) and b.shifted == a.shifted
        assert 0 < b.iterations <= 400
        active += int(((a.step <= lo) | (a.step >= hi)).sum())
    assert active > 8  # the box did matter


def test_osqp_is_set_up_once_and_warm_started():
    """One OSQP workspace per pattern serves every QP, and a QP solved again from its own
    solution (warm start) needs fewer ADMM iterations than the first time."""
    n = 20
    qps = step_qps(n, 4)
    lifted = LiftedStep(n)
    first = lifted.solve(*qps[0])
    workspace = lifted.solver(qps[0][0].hessian().Y.shape[1])[1]
    again = lifted.solve(*qps[0])
    assert again.iterations < first.iterations
    for qp in qps[1:]:
        lifted.solve(*qp)
    assert len(lifted._solvers) == 1 and lifted.solver(qps[0][0].hessian().Y.shape[1])[1] is workspace


def test_lifted_estimator_tracks_a_sweep_and_counts_admm_iterations():
    """The lifted step runs the real-time tick: on a 1 kHz sweep under a rising load every
    tick ends "ok" within 1e-6 of the robot's length of the dense step's estimate, and
    the estimate counts the QPs' ADMM iterations (at least one per QP)."""
    p = RobotParams(n_joints=20)
    lifted, dense = Estimator(p, step="lifted"), Estimator(p, step="dense")
    qps = 0
    for k in range(0, 301):
        s = 0.5 - 0.5 * np.cos(np.pi * k / 300)
        L = cable_lengths(p, kinematic_angles(p, np.deg2rad(90 * s), np.deg2rad(30 * s)))
        F = np.array([0.0, 0.4 * s, 0.0])
        a, b = lifted.update(L, F), dense.update(L, F)
        assert a.status == "ok", k
        assert np.linalg.norm(a.tip - b.tip) < 1e-6 * p.straight_tip_z
        assert a.qp_iterations >= a.qp_solves
        qps += a.qp_solves
    assert qps > 0


def test_active_set_step_is_exact_on_the_right_active_set_and_refuses_a_wrong_one():
    """The direct solve after ADMM: given duals that mark the optimum's active bounds it
    returns the optimum to round-off; with one of those bounds released (dual 0, iterate
    mid-box) or a free joint marked active, it fails the KKT test (None), and the step
    falls back on OSQP's polishing."""
    n = 20
    exact = StructuredStep(n)
    exact.MAX_ROUNDS = 10 * n
    tested = 0
    for K, M, lo, hi, held in step_qps(n, 6):
        H, _ = convexified_hessian(K.hessian(), held)
        opt = exact.solve(K, M, lo, hi, held).step
        at_lo, at_hi = opt <= lo, opt >= hi
        if not (at_lo | at_hi).any() or (at_lo | at_hi).all():
            continue
        y = np.where(at_hi, 1.0, np.where(at_lo, -1.0, 0.0))
        step = active_set_step(H, H.factorised(), M, lo, hi, opt, y)
        assert np.abs(step - opt).max() <= 1e-10 * np.abs(opt).max()
        gradient = H.matvec(opt) - M
        active = np.flatnonzero(at_lo | at_hi)
        if np.abs(gradient[active]).max() > 1e-6 * np.abs(M).max():  # a bound that matters
            k = active[np.argmax(np.abs(gradient[active]))]
            released = y.copy()
            released[k] = 0.0
            mid = opt.copy()
            mid[k] = 0.5 * (lo[k] + hi[k])
            assert active_set_step(H, H.factorised(), M, lo, hi, mid, released) is None
        free = np.flatnonzero(~(at_lo | at_hi) & (np.abs(gradient) < 1e-12 * np.abs(M).max()))
        k = free[0]
        wrong = y.copy()
        wrong[k] = 1.0 if opt[k] > 0 else -1.0
        assert active_set_step(H, H.factorised(), M, lo, hi, opt, wrong) is None
        tested += 1
    assert tested >= 3
