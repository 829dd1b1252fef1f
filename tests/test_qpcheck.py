"""Tests of the active-set solve of a QP from a primal-dual guess (qpcheck).

References: QPs built from a chosen primal-dual solution (so the KKT
conditions hold by construction), and OSQP itself at high accuracy.
"""
import numpy as np
import osqp
import pytest
from scipy import sparse

from surrogate_hop.planner.qpcheck import active_set_solve

TOL = 1e-7


def qp_with_known_solution(seed, n=8, m=5):
    """A strictly convex QP whose solution (x, y) is chosen first.

    Rows 0-1 are equalities, row 2 active at its upper bound (y > 0), row 3
    active at its lower bound (y < 0), row 4 inactive; variable 0 sits at
    its upper bound, variable 1 at its lower bound, the rest are free.
    """
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    P = M @ M.T + np.eye(n)
    J = rng.normal(size=(m, n))
    x = rng.normal(size=n)
    a = J @ x
    y = np.zeros(m + n)
    y[:2] = rng.normal(size=2)
    y[2], y[3] = 0.5 + rng.random(), -0.5 - rng.random()
    y[m + 0], y[m + 1] = 0.3 + rng.random(), -0.3 - rng.random()
    l = np.full(m + n, -np.inf)
    u = np.full(m + n, np.inf)
    l[:2] = u[:2] = a[:2]
    u[2], l[2] = a[2], a[2] - 1.0
    l[3] = a[3]
    l[4], u[4] = a[4] - 1.0, a[4] + 1.0
    u[m + 0] = x[0]
    l[m + 1] = x[1]
    l[m + 2:], u[m + 2:] = x[2:] - 2.0, x[2:] + 2.0
    q = -(P @ x + J.T @ y[:m] + y[m:])
    rows, cols = np.indices((m, n))
    return dict(P=P, q=q, J=J, jd=J.ravel(), rows=rows.ravel().astype(np.int64),
                cols=cols.ravel().astype(np.int64), l=l, u=u, x=x, y=y)


def bounded_parabola():
    """min (x - 1)^2 / 2 s.t. x >= 0: the solution x = 1 leaves the bound
    inactive."""
    return dict(P=np.ones((1, 1)), q=np.array([-1.0]), jd=np.empty(0),
                rows=np.empty(0, np.int64), cols=np.empty(0, np.int64),
                l=np.array([0.0]), u=np.array([np.inf]), x=np.ones(1), y=np.zeros(1))


def call(qp, x, y, P=None, updates=0):
    n, mn = qp["x"].size, qp["y"].size
    x_out, y_out = np.empty(n), np.empty(mn)
    ok = active_set_solve(qp["P"] if P is None else P, qp["q"], qp["jd"], qp["rows"],
                          qp["cols"], qp["l"], qp["u"], x, y, TOL, updates, x_out, y_out)
    return ok, x_out, y_out


@pytest.mark.parametrize("seed", range(5))
def test_recovers_the_solution_from_a_nearby_admm_pair(seed):
    qp = qp_with_known_solution(seed)
    rng = np.random.default_rng(100 + seed)
    # a coarse ADMM pair: 1e-3 off, but on the right side of every bound
    x = qp["x"] + 1e-3 * rng.normal(size=qp["x"].size)
    y = qp["y"] + 1e-3 * rng.normal(size=qp["y"].size) * (qp["y"] != 0)
    ok, x_out, y_out = call(qp, x, y)
    assert ok
    np.testing.assert_allclose(x_out, qp["x"], atol=1e-10)
    np.testing.assert_allclose(y_out, qp["y"], atol=1e-9)


def test_only_the_upper_triangle_of_p_is_read():
    qp = qp_with_known_solution(0)
    lower_garbage = np.triu(qp["P"]) + np.tril(np.full_like(qp["P"], 1e3), -1)
    ok, x_out, _ = call(qp, qp["x"], qp["y"], P=lower_garbage)
    assert ok
    np.testing.assert_allclose(x_out, qp["x"], atol=1e-10)


def test_agrees_with_osqp_on_a_random_qp():
    # no solution known in advance: the reference is OSQP at 1e-10
    rng = np.random.default_rng(3)
    n, m = 10, 6
    M = rng.normal(size=(n, n))
    P = M @ M.T + 0.1 * np.eye(n)
    q = 3.0 * rng.normal(size=n)
    J = rng.normal(size=(m, n))
    l = np.concatenate((-np.ones(m), -0.5 * np.ones(n)))
    u = np.concatenate((np.ones(m), 0.5 * np.ones(n)))
    l[0] = u[0] = 0.2
    A = sparse.csc_matrix(np.vstack((J, np.eye(n))))
    ref = osqp.OSQP()
    ref.setup(sparse.csc_matrix(np.triu(P)), q, A, l, u, verbose=False,
              eps_abs=1e-10, eps_rel=1e-10, max_iter=100000, polishing=False)
    exact = ref.solve(raise_error=False)
    coarse = osqp.OSQP()
    coarse.setup(sparse.csc_matrix(np.triu(P)), q, A, l, u, verbose=False,
                 eps_abs=1e-3, eps_rel=1e-3, polishing=False)
    res = coarse.solve(raise_error=False)
    assert res.info.iter < exact.info.iter
    rows, cols = np.indices((m, n))
    x_out, y_out = np.empty(n), np.empty(m + n)
    ok = active_set_solve(P, q, J.ravel(), rows.ravel().astype(np.int64),
                          cols.ravel().astype(np.int64), l, u, res.x, res.y, TOL, 0,
                          x_out, y_out)
    assert ok
    assert np.sum(np.abs(exact.y) > 1e-6) >= 3     # a few rows are active
    np.testing.assert_allclose(x_out, exact.x, atol=1e-7)
    np.testing.assert_allclose(y_out, exact.y, atol=1e-6)


def test_a_row_wrongly_taken_as_active_fails_the_sign_test():
    # min (x - 1)^2 / 2 s.t. x >= 0: the bound is inactive at x = 1. A pair
    # that claims it active (x = 0, y < 0) gives x = 0 with y = +1, a lower
    # bound's multiplier of the wrong sign.
    qp = bounded_parabola()
    ok, x_out, y_out = call(qp, np.array([0.0]), np.array([-0.5]))
    assert not ok and x_out[0] == 0.0 and y_out[0] == pytest.approx(1.0)
    ok, x_out, _ = call(qp, np.array([0.9]), np.array([0.0]))
    assert ok and x_out[0] == pytest.approx(1.0)


def test_a_row_wrongly_left_out_fails_the_feasibility_test():
    qp = qp_with_known_solution(1)
    y = qp["y"].copy()
    x = qp["x"].copy()
    # row 3 is active at its lower bound; an ADMM pair well inside it
    # drops it from the active set, and the solution then violates it
    x_in = x + 0.5 * np.linalg.lstsq(qp["J"][3:4], [1.0], rcond=None)[0]
    y[3] = 0.0
    ok, x_out, _ = call(qp, x_in, y)
    assert not ok
    assert qp["J"][3] @ x_out < qp["l"][3] - 1e-6


def test_dependent_active_rows_are_rejected():
    qp = qp_with_known_solution(2)
    J = qp["J"].copy()
    J[1] = J[0]             # two equality rows with the same gradient
    qp.update(J=J, jd=J.ravel())
    qp["l"][1] = qp["u"][1] = qp["l"][0]
    ok, _, _ = call(qp, qp["x"], qp["y"])
    assert not ok


def test_active_set_steps_repair_a_row_left_out():
    # the pair of test_a_row_wrongly_left_out_fails_the_feasibility_test, with
    # primal-dual active-set steps allowed: the violated row joins the
    # active set and the solution is found
    qp = qp_with_known_solution(1)
    y = qp["y"].copy()
    x_in = qp["x"] + 0.5 * np.linalg.lstsq(qp["J"][3:4], [1.0], rcond=None)[0]
    y[3] = 0.0
    ok, x_out, y_out = call(qp, x_in, y, updates=3)
    assert ok
    np.testing.assert_allclose(x_out, qp["x"], atol=1e-10)
    np.testing.assert_allclose(y_out, qp["y"], atol=1e-9)


def test_active_set_steps_drop_a_row_of_the_wrong_sign():
    qp = bounded_parabola()
    ok, x_out, y_out = call(qp, np.array([0.0]), np.array([-0.5]), updates=1)
    assert ok and x_out[0] == pytest.approx(1.0) and y_out[0] == 0.0
