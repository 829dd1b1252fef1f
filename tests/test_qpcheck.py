"""Tests of the active-set solve of a QP from a primal-dual guess (qpcheck).

References: QPs built from a chosen primal-dual solution (so the KKT
conditions hold by construction), and OSQP itself at high accuracy.
"""
import numpy as np
import osqp
import pytest
from scipy import sparse

from surrogate_hop.planner.qpcheck import active_set_solve, primal_active_set_solve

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


def qp_feasible_at_zero(seed, n=8, m=6, least_eigenvalue=1.0):
    """A QP like a restoration QP: p = 0 satisfies every row, the solution
    (x, y) is chosen first, and P's eigenvalues run from 1 down to
    ``least_eigenvalue`` (J_V'J_V is nearly singular in the planner).

    Rows 0-1 are active at their lower bound (y < 0), row 2 at its upper
    bound (y > 0), rows 3-5 inactive; variable 0 sits at its upper bound,
    variable 1 at its lower bound, the rest are free. Each active row's
    sign is chosen so that its bound lies on the far side of 0.
    """
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    P = (Q * np.logspace(0.0, np.log10(least_eigenvalue), n)) @ Q.T
    x = rng.normal(size=n)
    x[0], x[1] = abs(x[0]) + 0.1, -abs(x[1]) - 0.1
    J = rng.normal(size=(m, n))
    a = J @ x
    J[:2] *= np.where(a[:2] > 0, -1.0, 1.0)[:, None]    # lower bounds below 0
    J[2] *= -1.0 if a[2] < 0 else 1.0                    # upper bound above 0
    a = J @ x
    y = np.zeros(m + n)
    y[:2] = -0.5 - rng.random(2)
    y[2] = 0.5 + rng.random()
    y[m + 0], y[m + 1] = 0.3 + rng.random(), -0.3 - rng.random()
    l = np.full(m + n, -np.inf)
    u = np.full(m + n, np.inf)
    l[:2] = a[:2]
    u[2] = a[2]
    l[3:m] = np.minimum(a[3:m], 0.0) - 1.0
    u[3:m] = np.maximum(a[3:m], 0.0) + 1.0
    u[m + 0] = x[0]
    l[m + 1] = x[1]
    l[m + 2:] = np.minimum(x[2:], 0.0) - 2.0
    u[m + 2:] = np.maximum(x[2:], 0.0) + 2.0
    q = -(P @ x + J.T @ y[:m] + y[m:])
    rows, cols = np.indices((m, n))
    return dict(P=P, q=q, J=J, jd=J.ravel(), rows=rows.ravel().astype(np.int64),
                cols=cols.ravel().astype(np.int64), l=l, u=u, x=x, y=y)


def call_primal(qp, x0, y0, max_iter=100):
    n, mn = qp["x"].size, qp["y"].size
    x_out, y_out = np.empty(n), np.empty(mn)
    ok = primal_active_set_solve(qp["P"], qp["q"], qp["jd"], qp["rows"], qp["cols"],
                                 qp["l"], qp["u"], x0, y0, TOL, max_iter, x_out, y_out)
    return ok, x_out, y_out


@pytest.mark.parametrize("least_eigenvalue", [1.0, 1e-8])
@pytest.mark.parametrize("seed", range(4))
def test_primal_method_finds_the_solution_from_zero(seed, least_eigenvalue):
    # from p = 0 with no guess of the active set (y0 = 0): every active row
    # must be found by a blocked step, and variable 0 and 1 must end fixed
    qp = qp_feasible_at_zero(seed, least_eigenvalue=least_eigenvalue)
    n, mn = qp["x"].size, qp["y"].size
    ok, x_out, y_out = call_primal(qp, np.zeros(n), np.zeros(mn))
    assert ok
    np.testing.assert_allclose(x_out, qp["x"], atol=1e-9)
    np.testing.assert_allclose(y_out, qp["y"], atol=1e-9)


def test_primal_method_where_the_primal_dual_steps_fail():
    # The same start for both: on these nearly singular QPs the primal-dual
    # steps of active_set_solve do not settle within 8 updates, while the
    # primal method, whose iterates stay feasible, ends at the solution.
    failed = 0
    for seed in range(8):
        qp = qp_feasible_at_zero(seed, least_eigenvalue=1e-8)
        n, mn = qp["x"].size, qp["y"].size
        ok_pdas, _, _ = call(qp, np.zeros(n), np.zeros(mn), updates=8)
        ok, x_out, _ = call_primal(qp, np.zeros(n), np.zeros(mn))
        assert ok
        np.testing.assert_allclose(x_out, qp["x"], atol=1e-9)
        failed += not ok_pdas
    assert failed >= 6


def test_primal_method_takes_the_guessed_rows_and_drops_wrong_ones():
    qp = qp_feasible_at_zero(2)
    n, mn = qp["x"].size, qp["y"].size
    # start at the solution, guessing every row active that is at a bound
    # there: the right set, in one solve
    ok, x_out, y_out = call_primal(qp, qp["x"], qp["y"], max_iter=1)
    assert ok
    np.testing.assert_allclose(y_out, qp["y"], atol=1e-9)
    # wrong guesses at p = 0: rows 3 and 4 claimed active, though 0 is
    # inside their bounds, cannot enter the working set; variable 2, free
    # at the solution, is given a bound through 0 on the side away from
    # it, claimed active: it starts in the set and must leave it
    j = 6 + 2
    side = 1.0 if qp["x"][2] < 0 else -1.0
    if side > 0:
        qp["u"][j] = 0.0
    else:
        qp["l"][j] = 0.0
    y_guess = np.zeros(mn)
    y_guess[3], y_guess[4], y_guess[j] = -1.0, 1.0, side
    ok, x_out, y_out = call_primal(qp, np.zeros(n), y_guess)
    assert ok
    np.testing.assert_allclose(x_out, qp["x"], atol=1e-9)
    assert y_out[j] == 0.0


def test_primal_method_needs_a_feasible_start():
    qp = qp_feasible_at_zero(0)
    n, mn = qp["x"].size, qp["y"].size
    x0 = np.zeros(n)
    x0[1] = qp["l"][6 + 1] - 0.1      # below variable 1's lower bound
    ok, _, _ = call_primal(qp, x0, np.zeros(mn))
    assert not ok


def test_primal_method_ignores_guesses_on_unbounded_sides_and_dependent_rows():
    # Row 5 made free (both bounds infinite) with a multiplier guess: no
    # bound to hold, so it stays out (held at -inf it made NaNs that once
    # passed the optimality test). Row 3 is duplicated as row 4 with both
    # claimed active at a bound through 0: dependent rows, so the working
    # set starts afresh from the equality rows (here none) instead.
    qp = qp_feasible_at_zero(1)
    n, mn = qp["x"].size, qp["y"].size
    qp["l"][5], qp["u"][5] = -np.inf, np.inf
    J = qp["J"]
    J[4] = J[3]
    qp["l"][3] = qp["l"][4] = 0.0
    qp["u"][3] = qp["u"][4] = 5.0
    qp["jd"] = J.ravel()
    y_guess = np.zeros(mn)
    y_guess[5] = -1.0
    y_guess[3] = y_guess[4] = -1.0
    ok, x_out, y_out = call_primal(qp, np.zeros(n), y_guess)
    assert ok and np.all(np.isfinite(x_out)) and np.all(np.isfinite(y_out))
    # the reference: OSQP at high accuracy
    A = sparse.csc_matrix(np.vstack((J, np.eye(n))))
    ref = osqp.OSQP()
    ref.setup(sparse.csc_matrix(np.triu(qp["P"])), qp["q"], A, np.maximum(qp["l"], -1e30),
              np.minimum(qp["u"], 1e30), verbose=False, eps_abs=1e-11, eps_rel=1e-11,
              max_iter=200000, polishing=True)
    exact = ref.solve(raise_error=False)
    np.testing.assert_allclose(x_out, exact.x, atol=1e-7)
