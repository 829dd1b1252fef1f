"""Tests of the Goldfarb-Idnani dual active-set method (dualqp).

References: QPs built from a chosen primal-dual solution (so the KKT
conditions hold by construction), OSQP at high accuracy, and OSQP's own
infeasibility certificate for QPs whose rows are inconsistent.
"""
import numpy as np
import osqp
import pytest
from scipy import sparse

from surrogate_hop.planner.dualqp import (FAILED, INFEASIBLE, SOLVED,
                                          dual_active_set_solve)
from surrogate_hop.planner.qpcheck import dense_jacobian

from test_qpcheck import qp_with_known_solution

TOL = 1e-7


def call(qp, P=None, max_changes=200, y_warm=None):
    n = qp["q"].size
    x_out, y_out = np.empty(n), np.empty(qp["l"].size)
    warm = np.zeros(qp["l"].size) if y_warm is None else y_warm
    verdict = dual_active_set_solve(qp["P"] if P is None else P, qp["q"], qp["jd"],
                                    qp["rows"], qp["cols"], qp["l"], qp["u"], TOL,
                                    max_changes, x_out, y_out, warm)
    return verdict, x_out, y_out


def random_qp(seed):
    """A random strictly convex QP with sparse rows, some of them equalities,
    some one-sided, and bounds on every variable; often infeasible."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 30)), int(rng.integers(0, 40))
    M = rng.normal(size=(n, n))
    P = M @ M.T + 1e-3 * np.eye(n)
    J = np.where(rng.random((m, n)) < 0.3, rng.normal(size=(m, n)), 0.0)
    rows, cols = np.nonzero(J)
    centre = rng.normal(size=m)
    l = np.concatenate([centre - 2 * rng.random(m) * (rng.random(m) < 0.8),
                        -3 * np.abs(rng.normal(size=n))])
    u = np.concatenate([centre + 2 * rng.random(m) * (rng.random(m) < 0.8),
                        3 * np.abs(rng.normal(size=n))])
    l[rng.random(m + n) < 0.2] = -np.inf
    return dict(P=np.triu(P), q=rng.normal(size=n), J=J, jd=J[rows, cols],
                rows=rows.astype(np.int64), cols=cols.astype(np.int64), l=l, u=u)


def osqp_solve(qp):
    n = qp["q"].size
    m = qp["l"].size - n
    A = sparse.vstack([sparse.csc_matrix(dense_jacobian(qp["jd"], qp["rows"], qp["cols"],
                                                        m, n)),
                       sparse.eye(n)]).tocsc()
    solver = osqp.OSQP()
    solver.setup(sparse.csc_matrix(np.triu(qp["P"])), qp["q"], A, qp["l"], qp["u"],
                 eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True,
                 verbose=False)
    return solver.solve(raise_error=False)


@pytest.mark.parametrize("seed", range(5))
def test_finds_a_known_solution(seed):
    qp = qp_with_known_solution(seed)
    verdict, x, y = call(qp)
    assert verdict == SOLVED
    np.testing.assert_allclose(x, qp["x"], atol=1e-9)
    np.testing.assert_allclose(y, qp["y"], atol=1e-8)


def test_agrees_with_osqp_on_random_qps():
    solved = infeasible = 0
    for seed in range(120):
        qp = random_qp(seed)
        verdict, x, _ = call(qp)
        ref = osqp_solve(qp)
        if ref.info.status_val == osqp.SolverStatus.OSQP_SOLVED:
            assert verdict == SOLVED, seed
            np.testing.assert_allclose(x, ref.x, atol=1e-6 * (1 + np.abs(ref.x).max()))
            solved += 1
        else:
            assert ref.info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, seed
            assert verdict == INFEASIBLE, seed
            infeasible += 1
    # both outcomes are exercised
    assert solved > 30 and infeasible > 30


def test_agrees_with_osqp_where_bounds_fix_variables():
    """Variable bounds with l = u are equality rows too (added with the
    others, before any inequality)."""
    solved = 0
    for seed in range(60):
        qp = random_qp(1000 + seed)
        n, m = qp["q"].size, qp["l"].size - qp["q"].size
        rng = np.random.default_rng(seed)
        fixed = m + np.flatnonzero(rng.random(n) < 0.3)
        qp["l"][fixed] = qp["u"][fixed] = rng.uniform(-1.0, 1.0, fixed.size)
        verdict, x, _ = call(qp)
        ref = osqp_solve(qp)
        if ref.info.status_val == osqp.SolverStatus.OSQP_SOLVED:
            assert verdict == SOLVED, seed
            np.testing.assert_allclose(x, ref.x, atol=1e-6 * (1 + np.abs(ref.x).max()))
            np.testing.assert_allclose(x[fixed - m], qp["l"][fixed], atol=1e-12)
            solved += 1
        else:
            assert verdict == INFEASIBLE, seed
    assert solved > 15


def test_equality_rows_and_fixed_variables_give_the_kkt_solution():
    """Rows x0 + x1 = 1 and x2 = 0.3 and the bound x2 = 0.3 (implied by the
    row before it): the solution of the KKT system of the two rows."""
    rng = np.random.default_rng(7)
    n = 4
    M = rng.normal(size=(n, n))
    P, q = M @ M.T + np.eye(n), rng.normal(size=n)
    A = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    b = np.array([1.0, 0.3])
    kkt = np.block([[P, A.T], [A, np.zeros((2, 2))]])
    want = np.linalg.solve(kkt, np.concatenate([-q, b]))[:n]
    rows, cols = np.nonzero(A)
    l = np.concatenate([b, [-10.0, -10.0, 0.3, -10.0]])
    u = np.concatenate([b, [10.0, 10.0, 0.3, 10.0]])
    qp = dict(P=np.triu(P), q=q, jd=A[rows, cols], rows=rows.astype(np.int64),
              cols=cols.astype(np.int64), l=l, u=u)
    verdict, x, y = call(qp)
    assert verdict == SOLVED
    np.testing.assert_allclose(x, want, atol=1e-12)
    # stationarity: P x + q + A' y_rows + y_bounds = 0
    np.testing.assert_allclose(P @ x + q + A.T @ y[:2] + y[2:], 0.0, atol=1e-12)


def test_only_the_upper_triangle_of_p_is_read():
    qp = qp_with_known_solution(1)
    garbage = np.triu(qp["P"]) + np.tril(np.full_like(qp["P"], 1e3), -1)
    verdict, x, _ = call(qp, P=garbage)
    assert verdict == SOLVED
    np.testing.assert_allclose(x, qp["x"], atol=1e-9)


def test_contradictory_equalities_are_infeasible():
    # x0 + x1 = 1 and x0 + x1 = 2, with wide bounds
    qp = dict(P=np.eye(2), q=np.zeros(2), jd=np.ones(4),
              rows=np.array([0, 0, 1, 1]), cols=np.array([0, 1, 0, 1]),
              l=np.array([1.0, 2.0, -10.0, -10.0]), u=np.array([1.0, 2.0, 10.0, 10.0]))
    assert call(qp)[0] == INFEASIBLE


def test_a_repeated_equality_is_implied_not_infeasible():
    # x0 + x1 = 1 twice, and min (x0 - 2)^2 / 2 + x1^2 / 2: x = (1.5, -0.5)
    qp = dict(P=np.eye(2), q=np.array([-2.0, 0.0]), jd=np.ones(4),
              rows=np.array([0, 0, 1, 1]), cols=np.array([0, 1, 0, 1]),
              l=np.array([1.0, 1.0, -10.0, -10.0]), u=np.array([1.0, 1.0, 10.0, 10.0]))
    verdict, x, y = call(qp)
    assert verdict == SOLVED
    np.testing.assert_allclose(x, [1.5, -0.5], atol=1e-12)
    # the two rows' multipliers share the one multiplier, 0.5
    assert y[0] + y[1] == pytest.approx(0.5, abs=1e-12)


def test_bounds_that_cannot_meet_a_row_are_infeasible():
    # x0 + x1 >= 3 with 0 <= x <= 1
    qp = dict(P=np.eye(2), q=np.zeros(2), jd=np.ones(2),
              rows=np.array([0, 0]), cols=np.array([0, 1]),
              l=np.array([3.0, 0.0, 0.0]), u=np.array([np.inf, 1.0, 1.0]))
    assert call(qp)[0] == INFEASIBLE


def test_an_indefinite_hessian_fails():
    qp = qp_with_known_solution(2)
    P = qp["P"].copy()
    P[0, 0] = -1.0
    assert call(qp, P=P)[0] == FAILED


def test_the_change_limit_fails_rather_than_returns_a_wrong_point():
    qp = qp_with_known_solution(3)
    assert call(qp, max_changes=1)[0] == FAILED
    assert call(qp)[0] == SOLVED


def test_a_warm_start_from_the_solution_needs_no_further_change():
    """From the solution's own multipliers the method adds its active rows
    and stops: as many changes as active rows, where the cold start needs
    more; the same point."""
    fewer = 0
    for seed in range(120):
        qp = random_qp(seed)
        verdict, x, y = call(qp)
        if verdict != SOLVED:
            continue
        n_active = int(np.count_nonzero(y))
        warm = call(qp, max_changes=n_active, y_warm=y)
        assert warm[0] == SOLVED, seed
        np.testing.assert_allclose(warm[1], x, atol=1e-9 * (1 + np.abs(x).max()))
        fewer += call(qp, max_changes=n_active)[0] == FAILED
    assert fewer > 20


def test_any_warm_start_gives_the_cold_start_verdict_and_point():
    """Warm multipliers on arbitrary rows, with either sign (so some point
    at infinite bounds, some rows are not active at the solution and some
    normals depend on others): only the work changes."""
    for seed in range(120):
        qp = random_qp(seed)
        rng = np.random.default_rng(500 + seed)
        verdict, x, _ = call(qp)
        y_warm = np.where(rng.random(qp["l"].size) < 0.4, rng.normal(size=qp["l"].size), 0.0)
        warm = call(qp, y_warm=y_warm)
        assert warm[0] == verdict, seed
        if verdict == SOLVED:
            np.testing.assert_allclose(warm[1], x, atol=1e-7 * (1 + np.abs(x).max()))
