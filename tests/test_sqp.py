"""Tests of the SQP-on-OSQP solver against independent references.

References: the KKT linear system of an equality-constrained QP (numpy),
the published optimum of Hock-Schittkowski 71 and scipy's SLSQP.  Budgets are
iteration and evaluation counts, never wall-clock times.
"""
from types import SimpleNamespace

import numpy as np
import osqp
import pytest
from scipy.optimize import minimize

from surrogate_hop.errors import SurrogateHopError
from surrogate_hop.planner import sqp
from surrogate_hop.planner.sqp import SQPResult, SQPSolver


# --- test problems ------------------------------------------------------------
class DenseProblem:
    """Problem with a dense Jacobian pattern, from plain callables.

    Counts its own ``evaluate`` calls, independently of the solver.
    """

    def __init__(self, n, m, fun, xl=None, xu=None, cl=None, cu=None):
        self.n, self.m = n, m
        self._fun = fun
        self.xl = np.full(n, -np.inf) if xl is None else np.asarray(xl, float)
        self.xu = np.full(n, np.inf) if xu is None else np.asarray(xu, float)
        self.cl = np.full(m, -np.inf) if cl is None else np.asarray(cl, float)
        self.cu = np.full(m, np.inf) if cu is None else np.asarray(cu, float)
        rows, cols = np.indices((m, n))
        self.jac_rows, self.jac_cols = rows.ravel(), cols.ravel()
        self.calls = 0

    def evaluate(self, x):
        self.calls += 1
        f, g, c, jac = self._fun(np.asarray(x, float))
        return f, g, c, np.asarray(jac, float).ravel()


def hs071_fun(x):
    """Hock-Schittkowski problem 71 (the IPOPT tutorial problem)."""
    s = x[0] + x[1] + x[2]
    f = x[0] * x[3] * s + x[2]
    g = np.array([x[3] * (s + x[0]), x[0] * x[3], x[0] * x[3] + 1.0, x[0] * s])
    c = np.array([x[0] * x[1] * x[2] * x[3], x @ x])
    jac = np.array([[x[1] * x[2] * x[3], x[0] * x[2] * x[3],
                     x[0] * x[1] * x[3], x[0] * x[1] * x[2]],
                    2.0 * x])
    return f, g, c, jac


HS071_X = np.array([1.0, 4.74299963, 3.82114998, 1.37940829])
HS071_F = 17.0140173
HS071_START = np.array([1.0, 5.0, 5.0, 1.0])


def hs071(xl0=1.0):
    return DenseProblem(4, 2, hs071_fun, xl=[xl0, 1, 1, 1], xu=[5, 5, 5, 5],
                        cl=[25.0, 40.0], cu=[np.inf, 40.0])


def rosenbrock_fun(x):
    """Rosenbrock valley with the disc constraint x0^2 + x1^2 <= 1.5."""
    f = 100.0 * (x[1] - x[0] ** 2) ** 2 + (1.0 - x[0]) ** 2
    g = np.array([-400.0 * x[0] * (x[1] - x[0] ** 2) - 2.0 * (1.0 - x[0]),
                  200.0 * (x[1] - x[0] ** 2)])
    return f, g, np.array([x @ x]), 2.0 * x[None, :]


def rosenbrock_disc():
    return DenseProblem(2, 1, rosenbrock_fun, cu=[1.5])


def slsqp_reference(fun, x0, problem):
    """SLSQP solution of the same problem, tight tolerance."""
    cons = []
    for i in range(problem.m):
        lo, hi = problem.cl[i], problem.cu[i]

        def ci(x, i=i):
            return fun(x)[2][i]

        def ji(x, i=i):
            return np.atleast_2d(fun(x)[3])[i]

        if lo == hi:
            cons.append({"type": "eq", "fun": lambda x, ci=ci, lo=lo: ci(x) - lo,
                         "jac": ji})
            continue
        if np.isfinite(lo):
            cons.append({"type": "ineq", "fun": lambda x, ci=ci, lo=lo: ci(x) - lo,
                         "jac": ji})
        if np.isfinite(hi):
            cons.append({"type": "ineq", "fun": lambda x, ci=ci, hi=hi: hi - ci(x),
                         "jac": lambda x, ji=ji: -ji(x)})
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(b) else b)
              for a, b in zip(problem.xl, problem.xu)]
    res = minimize(lambda x: fun(x)[0], x0, jac=lambda x: fun(x)[1],
                   method="SLSQP", bounds=bounds, constraints=cons,
                   options={"ftol": 1e-10, "maxiter": 500})
    assert res.success, res.message
    return res.x


def kkt_residual(problem, res):
    """Independent stationarity check: grad f + J' y_c + y_x."""
    _, g, _, jd = problem.evaluate(res.x)
    problem.calls -= 1
    jty = np.bincount(problem.jac_cols, weights=jd * res.y_c[problem.jac_rows],
                      minlength=problem.n)
    return np.max(np.abs(g + jty + res.y_x))


# --- (1) equality-constrained convex QP vs. its KKT system ---------------------
def test_equality_qp_matches_kkt_solve():
    rng = np.random.default_rng(7)
    n, m = 6, 3
    M = rng.normal(size=(n, n))
    Q = M @ M.T + np.eye(n)
    q = rng.normal(size=n)
    A = rng.normal(size=(m, n))
    b = rng.normal(size=m)

    def fun(x):
        return 0.5 * x @ Q @ x + q @ x, Q @ x + q, A @ x, A

    problem = DenseProblem(n, m, fun, cl=b, cu=b)
    # KKT: [Q A'; A 0] [x; y] = [-q; b], y in the solver's sign convention.
    K = np.block([[Q, A.T], [A, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([-q, b]))
    x_ref, y_ref = sol[:n], sol[n:]

    res = SQPSolver(problem).solve(np.zeros(n))
    assert res.success and res.status == "converged"
    np.testing.assert_allclose(res.x, x_ref, atol=1e-7)
    np.testing.assert_allclose(res.y_c, y_ref, atol=1e-5)
    np.testing.assert_allclose(res.y_x, 0.0, atol=1e-8)
    assert res.max_violation < 1e-8
    assert res.iterations <= 15


# --- (2) nonlinear problems vs. known optimum and SLSQP ------------------------
def test_hs071_known_optimum_and_slsqp():
    problem = hs071()
    res = SQPSolver(problem).solve(HS071_START)
    assert res.success, res.status
    assert abs(res.f - HS071_F) < 1e-6
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    x_slsqp = slsqp_reference(hs071_fun, HS071_START, problem)
    np.testing.assert_allclose(res.x, x_slsqp, atol=1e-6)
    assert res.max_violation < 1e-7
    assert kkt_residual(problem, res) < 1e-6
    # x0 = 1 is at its lower bound (negative bound multiplier), the product
    # constraint at its lower bound (negative), the equality row active.
    assert res.y_x[0] < -1e-3 and np.all(np.abs(res.y_x[1:]) < 1e-8)
    assert res.y_c[0] < -1e-3 and abs(res.y_c[1]) > 1e-3
    assert res.iterations <= 20


def test_qps_cut_short_by_adaptive_rho_are_finished_with_rho_fixed(monkeypatch):
    # One adaptive-rho ADMM iteration per QP, then the fixed-rho instance:
    # the solve must still reach the known optimum, through that instance.
    monkeypatch.setattr(sqp, "ADAPTIVE_RHO_ITER", 1)
    solver = SQPSolver(hs071())
    assert solver.qp_fixed_rho is not None
    res = solver.solve(HS071_START)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert res.iterations <= 20 and solver.fixed_rho_solves >= res.iterations - 1
    # with adaptive rho off there is nothing to hand on
    assert SQPSolver(hs071(), osqp_settings={"adaptive_rho": False}).qp_fixed_rho is None


def _qp_events(monkeypatch, solver):
    """Solve HS071 from its start, recording each OSQP instance's solves
    (name, status) and each restoration QP, in order."""
    events = []
    for name, qp in (("adaptive", solver.qp), ("fixed", solver.qp_fixed_rho)):
        if qp is None:
            continue

        def recording_solve(qp_solve=qp.solve, name=name, **kw):
            res = qp_solve(**kw)
            events.append((name, int(res.info.status_val)))
            return res
        monkeypatch.setattr(qp, "solve", recording_solve)
    restore = solver._solve_restoration_qp

    def recording_restore(*args):
        events.append(("restoration", None))
        return restore(*args)

    monkeypatch.setattr(solver, "_solve_restoration_qp", recording_restore)
    solver.solve(HS071_START)
    return events


def test_a_qp_neither_instance_solves_is_taken_as_inconsistent(monkeypatch):
    # Two ADMM iterations in all, one per instance, cannot solve HS071's first
    # QP, which is consistent: the iteration must not step on the unfinished
    # ADMM point but take the restoration step, as for an infeasible QP.
    monkeypatch.setattr(sqp, "ADAPTIVE_RHO_ITER", 1)
    solver = SQPSolver(hs071(), max_iter=1, osqp_settings={"max_iter": 2})
    events = _qp_events(monkeypatch, solver)
    max_iter = int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
    assert events[:3] == [("adaptive", max_iter), ("fixed", max_iter), ("restoration", None)]


def test_without_the_fixed_rho_retry_a_qp_adaptive_rho_cannot_solve_is_inconsistent(monkeypatch):
    # As above, one adaptive-rho iteration cannot solve HS071's first QP:
    # with fixed_rho_retry=False there is no second instance, and the
    # restoration step follows the adaptive instance at once. (With the
    # default 1000 iterations the solve reaches the optimum.)
    res = SQPSolver(hs071(), fixed_rho_retry=False).solve(HS071_START)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    monkeypatch.setattr(sqp, "ADAPTIVE_RHO_ITER", 1)
    solver = SQPSolver(hs071(), max_iter=1, fixed_rho_retry=False)
    assert solver.qp_fixed_rho is None
    events = _qp_events(monkeypatch, solver)
    max_iter = int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
    assert events[:2] == [("adaptive", max_iter), ("restoration", None)]
    assert solver.fixed_rho_solves == 0


def test_rosenbrock_disc_matches_slsqp():
    problem = rosenbrock_disc()
    x0 = np.array([-1.2, 1.0])
    res = SQPSolver(problem).solve(x0)
    assert res.success, res.status
    x_ref = slsqp_reference(rosenbrock_fun, x0, problem)
    np.testing.assert_allclose(res.x, x_ref, atol=1e-6)
    assert abs(res.x @ res.x - 1.5) < 1e-8        # the disc is active
    assert res.y_c[0] > 0                          # upper bound active
    assert kkt_residual(problem, res) < 1e-6
    assert res.iterations <= 50


# --- (3) globalisation: far start -----------------------------------------------
@pytest.mark.parametrize("x0", [[-8.0, 12.0], [10.0, -10.0]])
def test_far_start_rosenbrock_reaches_optimum(x0):
    problem = rosenbrock_disc()
    x_ref = slsqp_reference(rosenbrock_fun, np.array([-1.2, 1.0]), problem)
    res = SQPSolver(problem).solve(np.array(x0))
    assert res.success, res.status
    np.testing.assert_allclose(res.x, x_ref, atol=1e-6)
    # The line search did work: more evaluations than full steps would need.
    assert res.evaluations > res.iterations + 1


@pytest.mark.parametrize("x0", [[5.0, 5.0, 5.0, 5.0], [1.0, 1.0, 1.0, 1.0]])
def test_far_start_hs071_reaches_optimum(x0):
    # Both starts are infeasible; from (5, 5, 5, 5) the first linearisation
    # is even inconsistent, so the relaxed QP is exercised too.  (Starts such
    # as (1, 5, 1, 5) lead to other local minima, correctly.)
    problem = hs071()
    res = SQPSolver(problem).solve(np.array(x0))
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert abs(res.f - HS071_F) < 1e-6


# --- (4) warm start ---------------------------------------------------------------
def test_warm_start_from_solution():
    problem = hs071()
    solver = SQPSolver(problem)
    cold = solver.solve(HS071_START)
    assert cold.success
    again = solver.solve(cold.x, cold.y)
    assert again.success and again.iterations <= 2
    again_no_y = solver.solve(cold.x)
    assert again_no_y.success and again_no_y.iterations <= 2
    np.testing.assert_allclose(again_no_y.x, cold.x, atol=1e-7)


def test_warm_start_after_bound_change_beats_cold():
    problem = hs071()
    solver = SQPSolver(problem)
    first = solver.solve(HS071_START)
    assert first.success
    # Move the active bound x0 >= 1 a little, in place, as the planner does.
    problem.xl[0] = 1.05
    warm = solver.solve(first.x, first.y)
    cold = SQPSolver(hs071(xl0=1.05)).solve(HS071_START)
    assert warm.success and cold.success
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-6)
    assert warm.x[0] == pytest.approx(1.05)
    assert warm.iterations < cold.iterations


def test_keep_hessian_false_resets():
    problem = hs071()
    solver = SQPSolver(problem, keep_hessian=False)
    solver.solve(HS071_START)
    assert np.any(solver.hessian != np.eye(4))
    solver.reset_hessian()
    np.testing.assert_array_equal(solver.hessian, np.eye(4))


# --- (5) fixed sparsity ---------------------------------------------------------
class SparseZeroJacobian:
    """Jacobian entries that are exactly zero at the start point x = 0.

    min (x0-1)^2 + (x1-2)^2 + (x2+1)^2
    s.t. x0^2 + x1 + x2 = 1,  -2 <= x0 x1 <= 2,  x2 >= -0.5
    """

    n, m = 3, 2
    xl = np.array([-np.inf, -np.inf, -0.5])
    xu = np.full(3, np.inf)
    cl = np.array([1.0, -2.0])
    cu = np.array([1.0, 2.0])
    jac_rows = np.array([0, 0, 0, 1, 1])
    jac_cols = np.array([0, 1, 2, 0, 1])

    def evaluate(self, x):
        f = (x[0] - 1) ** 2 + (x[1] - 2) ** 2 + (x[2] + 1) ** 2
        g = np.array([2 * (x[0] - 1), 2 * (x[1] - 2), 2 * (x[2] + 1)])
        c = np.array([x[0] ** 2 + x[1] + x[2], x[0] * x[1]])
        jd = np.array([2 * x[0], 1.0, 1.0, x[1], x[0]])
        return f, g, c, jd


def test_qp_pattern_fixed_with_zero_jacobian_entries():
    problem = SparseZeroJacobian()
    solver = SQPSolver(problem)
    n, m = problem.n, problem.m
    assert solver.P_nnz == n * (n + 1) // 2
    assert solver.A_nnz == problem.jac_rows.size + n
    seen = []
    original_update = solver.qp.update

    def recording_update(**kw):
        if "Px" in kw:
            seen.append((kw["Px"].copy(), kw["Ax"].copy()))
        return original_update(**kw)

    solver.qp.update = recording_update
    res = solver.solve(np.zeros(3))
    assert res.success, res.status
    assert len(seen) == res.iterations
    for Px, Ax in seen:
        assert Px.size == solver.P_nnz and Ax.size == solver.A_nnz
    # At x = 0 the Jacobian has exact zeros, and B = I has zero off-diagonals:
    # they are still stored (structural), not dropped.
    Px0, Ax0 = seen[0]
    assert np.sum(Ax0 == 0.0) == 3 and np.sum(Px0 == 0.0) == 3
    # The OSQP matrices themselves keep their stored size.
    cache = solver.qp._derivative_cache
    assert cache["P"].nnz == solver.P_nnz and cache["A"].nnz == solver.A_nnz
    # Reference: SLSQP on the same problem.
    cons = [{"type": "eq", "fun": lambda x: x[0] ** 2 + x[1] + x[2] - 1},
            {"type": "ineq", "fun": lambda x: 2 - x[0] * x[1]},
            {"type": "ineq", "fun": lambda x: x[0] * x[1] + 2}]
    ref = minimize(lambda x: problem.evaluate(x)[0], np.array([0.1, 0.1, 0.1]),
                   jac=lambda x: problem.evaluate(x)[1], method="SLSQP",
                   bounds=[(None, None), (None, None), (-0.5, None)],
                   constraints=cons, options={"ftol": 1e-10})
    np.testing.assert_allclose(res.x, ref.x, atol=1e-6)


# --- (6) counters -----------------------------------------------------------------
def test_counters_are_exact():
    problem = hs071()
    solver = SQPSolver(problem)
    qp_iters = []
    original_solve = solver.qp.solve

    def counting_solve(**kw):
        out = original_solve(**kw)
        qp_iters.append(out.info.iter)
        return out

    solver.qp.solve = counting_solve
    res = solver.solve(HS071_START)
    assert isinstance(res, SQPResult)
    assert res.evaluations == problem.calls
    assert res.qp_iterations == sum(qp_iters)
    assert res.iterations == len(qp_iters)       # no recovery re-solves here
    assert res.time_s > 0
    assert res.y.shape == (problem.m + problem.n,)
    assert res.kkt < 1e-6 and res.complementarity < 1e-6
    # Second solve: counters restart.
    problem.calls = 0
    qp_iters.clear()
    res2 = solver.solve(res.x + 0.01)
    assert res2.evaluations == problem.calls
    assert res2.qp_iterations == sum(qp_iters)
    assert res2.iterations == len(qp_iters)


def test_max_iter_status():
    problem = rosenbrock_disc()
    res = SQPSolver(problem, max_iter=2).solve(np.array([-8.0, 12.0]))
    assert res.status == "max_iter" and not res.success
    assert res.iterations == 2
    assert res.evaluations == problem.calls


def test_only_solved_qps_give_multipliers():
    """An iteration-limited ADMM still gives a step, but its duals are not
    taken as multiplier estimates (in the planner they fed back through the
    Newton Hessian and blew up): with every QP cut at 25 ADMM iterations the
    estimates stay at their start, zero; with solved QPs they move."""
    cut = SQPSolver(hs071(), max_iter=5, osqp_settings={"max_iter": 25, "eps_abs": 1e-14,
                                                        "eps_rel": 1e-14, "polishing": False})
    res = cut.solve(HS071_START)
    assert not res.success and res.evaluations > 1     # steps were taken
    assert np.all(res.y == 0.0)
    full = SQPSolver(hs071(), max_iter=5).solve(HS071_START)
    assert np.abs(full.y).max() > 1e-3


def test_inconsistent_linearisation_at_a_degenerate_point_is_left():
    # c = x0 x1 >= 1 has a zero gradient at the origin: the QP is infeasible
    # there and the restoration step is zero, so the held QP must move off
    # the degenerate point along the objective.
    def fun(x):
        f = (x[0] - 2) ** 2 + (x[1] - 0.5) ** 2
        g = np.array([2 * (x[0] - 2), 2 * (x[1] - 0.5)])
        return f, g, np.array([x[0] * x[1]]), np.array([[x[1], x[0]]])

    problem = DenseProblem(2, 1, fun, xl=[0, 0], xu=[5, 5], cl=[1.0])
    res = SQPSolver(problem).solve(np.zeros(2))
    assert res.success, res.status
    ref = slsqp_reference(fun, np.array([1.0, 1.0]), problem)
    np.testing.assert_allclose(res.x, ref, atol=1e-6)


def test_user_errors_raise_package_error():
    problem = hs071()
    problem.jac_rows = np.array([0, 0])
    problem.jac_cols = np.array([1, 1])
    with pytest.raises(SurrogateHopError, match="duplicate"):
        SQPSolver(problem)
    with pytest.raises(SurrogateHopError, match="osqp"):
        SQPSolver(hs071(), osqp_settings={"bogus": 1})
    with pytest.raises(SurrogateHopError, match="coarse_eps"):
        SQPSolver(hs071(), coarse_eps=0.0)
    with pytest.raises(SurrogateHopError, match="cost_bound"):
        SQPSolver(hs071(), cost_bound=float("nan"))
    with pytest.raises(SurrogateHopError, match="cost_ceiling"):
        SQPSolver(hs071(), cost_ceiling=float("inf"))
    solver = SQPSolver(hs071())
    with pytest.raises(SurrogateHopError, match="x0"):
        solver.solve(np.zeros(3))
    assert isinstance(hs071(), sqp.SQPProblem)


def test_restoration_step_is_the_bounded_gauss_newton_step():
    # x0 + x1^2 = 3 from (0, 0.1) in the box [0, 1] x [0, 2]: the linearised
    # equality asks p0 + 0.2 p1 = 2.99, out of reach inside the box (at most
    # 1.38), so the QP is infeasible. The least-squares step of the violation
    # then goes to the box's corner (1, 2), where the linearisation is
    # consistent again; the solve ends on the constraint, at the point of
    # least objective (x1 as small as it can be: x0 = 1, x1 = sqrt 2).
    def fun(x):
        return (1e-3 * x[1] ** 2, np.array([0.0, 2e-3 * x[1]]),
                np.array([x[0] + x[1] ** 2]), np.array([[1.0, 2.0 * x[1]]]))

    problem = DenseProblem(2, 1, fun, xl=[0, 0], xu=[1, 2], cl=[3.0], cu=[3.0])
    first = SQPSolver(problem, max_iter=1).solve(np.array([0.0, 0.1]))
    np.testing.assert_allclose(first.x, [1.0, 2.0], atol=1e-6)
    res = SQPSolver(problem).solve(np.array([0.0, 0.1]))
    assert res.success, res.status
    np.testing.assert_allclose(res.x, [1.0, np.sqrt(2.0)], atol=1e-6)


def test_restoration_qps_are_solved_by_the_primal_method_without_osqp(monkeypatch):
    # The problem of the test above, with the active-set solves of the
    # planner's setting. With the primal-dual steps made to fail, each
    # restoration QP (p = 0 is feasible in it) is solved by the primal
    # active-set method from p = 0: the same Gauss-Newton step, and OSQP
    # not called for it.
    def fun(x):
        return (1e-3 * x[1] ** 2, np.array([0.0, 2e-3 * x[1]]),
                np.array([x[0] + x[1] ** 2]), np.array([[1.0, 2.0 * x[1]]]))

    problem = DenseProblem(2, 1, fun, xl=[0, 0], xu=[1, 2], cl=[3.0], cu=[3.0])
    monkeypatch.setattr(sqp, "active_set_solve", lambda *args: False)
    solver = SQPSolver(problem, max_iter=1, coarse_eps=1e-3, active_set_first=True)
    osqp_in_restoration = []
    real_restore, real_solve = solver._solve_restoration_qp, solver.qp.solve

    def restore(*args):
        solver.qp.solve = lambda **kw: osqp_in_restoration.append(1) or real_solve(**kw)
        try:
            return real_restore(*args)
        finally:
            solver.qp.solve = real_solve

    monkeypatch.setattr(solver, "_solve_restoration_qp", restore)
    first = solver.solve(np.array([0.0, 0.1]))
    np.testing.assert_allclose(first.x, [1.0, 2.0], atol=1e-9)
    assert solver.primal_active_set_solves == 1 and not osqp_in_restoration


def test_restoration_qp_kernel_matches_its_definition():
    # V: the equality rows and the rows the step's bounds say are violated;
    # P = J_V'J_V (+ reg times its largest diagonal entry), q = J_V' r with
    # r = c - b, the rows of V freed. The reference is the dense numpy form.
    rng = np.random.default_rng(7)
    m, n = 30, 16
    rows, cols = np.nonzero(rng.random((m, n)) < 0.3)
    jd = rng.normal(size=rows.size)
    eq = np.zeros(m, dtype=bool)
    eq[:12] = True
    l = rng.normal(size=m + n)
    u = l + np.abs(rng.normal(size=m + n))
    l[:12] = u[:12]
    J = np.zeros((m, n))
    J[rows, cols] = jd
    violated = eq | (l[:m] > 0) | (u[:m] < 0)
    r = np.where(u[:m] < 0, -u[:m], -l[:m])[violated]
    P_ref = J[violated].T @ J[violated]
    P_ref += 1e-3 * P_ref.diagonal().max() * np.eye(n)
    P, q = np.empty((n, n)), np.empty(n)
    lk, uk = l.copy(), u.copy()
    sqp._restoration_qp(jd, rows, cols, eq, 1e-3, lk, uk, P, q)
    np.testing.assert_allclose(P, P_ref, atol=1e-12)
    np.testing.assert_allclose(q, J[violated].T @ r, atol=1e-12)
    assert np.all(np.isneginf(lk[:m][violated])) and np.all(np.isposinf(uk[:m][violated]))
    np.testing.assert_array_equal(lk[:m][~violated], l[:m][~violated])
    np.testing.assert_array_equal(lk[m:], l[m:])
    assert 0 < violated.sum() - eq.sum() < m - eq.sum()   # some rows of each kind



def test_loop_kernels_give_numpys_bits():
    """J'v, J p, the l1 violation, the relative feasibility, the largest
    magnitude, the line search's trial point, the QP's row bounds, the
    stacked bounds and their scales, the complementarity measure, the
    largest bound violation, the Lagrangian's gradient and the linearised
    rows' violation, each a numba kernel (and the loop's two calls that
    fuse several), against numpy: the same bits, so
    the kernels leave the iterates as they were (the violation's sum is
    numpy's pairwise summation, whose blocks change at 8 and 128 entries)."""
    rng = np.random.default_rng(3)
    for m in (1, 7, 8, 9, 34, 127, 128, 129, 300):
        n = 16
        rows, cols = np.nonzero(rng.random((m, n)) < 0.4)
        jd = rng.normal(size=rows.size) * 10.0 ** rng.uniform(-6, 6, rows.size)
        v, p = rng.normal(size=m), rng.normal(size=n)
        jtv, jp = np.full(n, np.nan), np.full(m, np.nan)   # the kernel zeroes them
        sqp._jacobian_product(jd, cols, rows, v, jtv)
        sqp._jacobian_product(jd, rows, cols, p, jp)
        assert np.array_equal(jtv, np.bincount(cols, weights=jd * v[rows], minlength=n))
        assert np.array_equal(jp, np.bincount(rows, weights=jd * p[cols], minlength=m))
        J = np.zeros((m, n))
        J[rows, cols] = jd
        np.testing.assert_allclose(jtv, J.T @ v, rtol=1e-12, atol=1e-12 * np.abs(J).max())
        assert sqp._abs_max(v) == abs(v).max()
        xl, xu = -np.abs(rng.normal(size=m)), np.abs(rng.normal(size=m))
        trial = np.empty(m)
        sqp._trial_point(v, v[::-1].copy(), 0.37, xl, xu, trial)
        assert np.array_equal(trial, np.minimum(np.maximum(v + 0.37 * v[::-1], xl), xu))
        c = rng.normal(size=m) * 10.0 ** rng.uniform(-8, 4, m)
        cl = np.where(rng.random(m) < 0.3, -np.inf, rng.normal(size=m))
        cu = np.where(rng.random(m) < 0.3, np.inf, cl + np.abs(rng.normal(size=m)))
        cu[:m // 4] = cl[:m // 4]                 # equality rows
        excess = np.maximum(np.maximum(cl - c, c - cu), 0.0)
        assert sqp._violation_kernel(cl, cu, c) == np.add.reduce(excess)
        iscale_l = 1.0 / (1.0 + np.minimum(np.abs(cl), 1e300))
        iscale_u = 1.0 / (1.0 + np.minimum(np.abs(cu), 1e300))
        rel = max(float(np.maximum((cl - c) * iscale_l, (c - cu) * iscale_u).max()), 0.0)
        assert sqp._feasibility_kernel(cl, cu, iscale_l, iscale_u, c) == rel
        bl, bu = -np.abs(rng.normal(size=n)), np.abs(rng.normal(size=n))
        l, u = np.empty(m + n), np.empty(m + n)
        sqp._step_bounds_kernel(cl, cu, bl, bu, c, p, l, u)
        assert np.array_equal(l, np.concatenate((cl - c, bl - p), dtype=float))
        assert np.array_equal(u, np.concatenate((cu - c, bu - p), dtype=float))
        lo, hi = np.empty(m + n), np.empty(m + n)
        isl, isu, eq = np.empty(m), np.empty(m), np.empty(m, dtype=bool)
        assert sqp._bounds_kernel(cl, cu, bl, bu, lo, hi, isl, isu, eq)
        assert np.array_equal(lo, np.concatenate((cl, bl))) and np.array_equal(
            hi, np.concatenate((cu, bu)))
        assert np.array_equal(isl, iscale_l) and np.array_equal(isu, iscale_u)
        assert np.array_equal(eq, cl == cu)
        y = rng.normal(size=m + n)
        z = np.concatenate((c, p))
        comp = np.maximum(np.minimum(np.maximum(y, 0.0), hi - z),
                          np.minimum(np.maximum(-y, 0.0), z - lo))
        assert sqp._complementarity_kernel(lo, hi, c, p, y) == max(float(comp.max()), 0.0)
        worst = max(float(np.maximum(lo - z, z - hi).max()), 0.0)
        assert sqp._max_violation_kernel(lo, hi, c, p) == worst
        g = rng.normal(size=n)
        jty, grad = np.empty(n), np.empty(n)
        stat = sqp._lagrangian_gradient(jd, rows, cols, g, y, jty, grad)
        jty_np = np.bincount(cols, weights=jd * y[rows], minlength=n)
        assert np.array_equal(jty, jty_np) and np.array_equal(grad, g + jty_np + y[m:])
        assert stat == abs(grad).max()
        work = np.empty(m)
        assert sqp._model_violation(jd, rows, cols, c, p, cl, cu, work) == np.add.reduce(
            np.maximum(np.maximum(cl - (c + jp), (c + jp) - cu), 0.0))
        # the loop's two fused calls: the same numbers as the parts, and numpy's
        jty2, grad2 = np.empty(n), np.empty(n)
        Bq = rng.normal(size=(n, n))
        Bq = Bq @ Bq.T
        measures = sqp._qp_measures(jd, rows, cols, g, c, p, y, Bq, cl, cu, jty2, grad2,
                                    work)
        assert measures == (stat, sqp._model_violation(jd, rows, cols, c, p, cl, cu, work),
                            abs(p).max(), abs(y[:m]).max(), g.dot(p), p.dot(Bq.dot(p)))
        assert np.array_equal(jty2, jty) and np.array_equal(grad2, grad)
        step, p_ws = rng.normal(size=n), np.empty(n)
        x_new = p + 1e-3 * step
        accepted = sqp._accepted_measures(jd, rows, cols, g, y, c, x_new, p, step, 0.3, cl,
                                          cu, iscale_l, iscale_u, jty2, grad2, p_ws)
        assert accepted == (stat, rel, abs(x_new - p).max())
        assert np.array_equal(p_ws, (1.0 - 0.3) * step)
        bad = bl.copy()
        bad[n // 2] = np.nan
        assert not sqp._bounds_kernel(cl, cu, bad, bu, lo, hi, isl, isu, eq)
        assert not sqp._bounds_kernel(cl, cu, bu + 1.0, bu, lo, hi, isl, isu, eq)


def test_an_evaluation_is_finite_only_if_every_entry_is():
    g, c, jd = np.ones(3), np.ones(2), np.ones(4)
    assert sqp._squares_finite(1.0, g, c, jd)
    assert sqp._squares_finite(1.0, g, np.zeros(0), jd)      # m = 0
    assert not sqp._squares_finite(np.nan, g, c, jd)
    for a in (g, c, jd):
        for bad in (np.nan, np.inf, -np.inf, 1e200):   # 1e200 squared overflows
            keep = a[1]
            a[1] = bad
            assert not sqp._squares_finite(1.0, g, c, jd)
            a[1] = keep


def test_the_largest_magnitude_kernels_propagate_nan_and_take_empty_arrays():
    # as abs(a).max() does for NaN; 0 for no entries (the problem with m = 0)
    a = np.array([1.0, np.nan, -3.0])
    assert np.isnan(sqp._abs_max(a))
    assert sqp._abs_max(np.empty(0)) == 0.0


def test_inconsistent_constraints_report_infeasible():
    # x0 >= 1 and x0 <= 0 cannot both hold: the QP is infeasible and the
    # restoration step (to x0 = 0.5, where the l1 violation is the same)
    # cannot lower the merit.
    def fun(x):
        return x @ x, 2 * x, np.array([x[0], x[0]]), np.array([[1.0, 0], [1, 0]])

    problem = DenseProblem(2, 2, fun, cl=[1.0, -np.inf], cu=[np.inf, 0.0])
    res = SQPSolver(problem).solve(np.array([0.5, 0.3]))
    assert res.status == "infeasible" and not res.success
    assert res.max_violation > 0.1


def _degenerate_problem():
    # x0 >= 1 and x0 <= 0 again, from x0 = 0.5 (the least-squares point),
    # now beside a Rosenbrock valley in (x1, x2): the restoration step is
    # zero, only the held QP is consistent, and each of its steps still
    # lowers the objective.
    def fun(x):
        r = 1.0 - x[1]
        s = x[2] - x[1] ** 2
        f = r * r + 100.0 * s * s
        g = np.array([0.0, -2.0 * r - 400.0 * x[1] * s, 200.0 * s])
        return f, g, np.array([x[0], x[0]]), np.array([[1.0, 0, 0], [1.0, 0, 0]])

    return DenseProblem(3, 2, fun, cl=[1.0, -np.inf], cu=[np.inf, 0.0])


def test_stationary_violation_ends_a_multi_start_at_once():
    x0 = np.array([0.5, -1.2, 1.0])
    stopped = SQPSolver(_degenerate_problem(), max_iter=200,
                        stall_iterations=sqp.STALL_ITERATIONS).solve(x0)
    assert stopped.status == "infeasible" and stopped.iterations == 1
    full = SQPSolver(_degenerate_problem(), max_iter=200).solve(x0)  # held QPs
    assert full.status == "infeasible"
    assert full.iterations > 4 * sqp.STALL_ITERATIONS
    assert full.f < 0.5 * stopped.f        # the held steps went down the valley
    np.testing.assert_allclose(full.x[0], 0.5)   # ... holding the violation


def _slow_restoration_problem():
    # exp(x0) = 1e6 from x0 = 0 in [0, 20]: the linearisation reaches at
    # most exp(x0) (1 + 20 - x0), far below 1e6, so the QPs are infeasible
    # and each restoration step is predicted to remove a few 1e-5 of the
    # violation; the line search then takes a short part of it. The solve
    # creeps up to x0 = ln 1e6 unless the stall rule stops it.
    def fun(x):
        e = np.exp(x[0])
        return 0.0, np.zeros(1), np.array([e]), np.array([[e]])

    return DenseProblem(1, 1, fun, xl=[0.0], xu=[20.0], cl=[1e6], cu=[1e6])


def test_restoration_follows_restoration_while_the_linearisation_is_inconsistent(monkeypatch):
    # The restoration steps of this problem are predicted to leave most of
    # the violation until x0 nears ln 1e6 - 3, where the linearisation can
    # meet the constraint: until then the next iteration goes straight to
    # the restoration QP, with no ordinary QP that OSQP finds infeasible.
    ordinary = []
    real = SQPSolver._solve_qp

    def counted(self, *args, **kwargs):
        ordinary.append(1)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(SQPSolver, "_solve_qp", counted)
    res = SQPSolver(_slow_restoration_problem(), max_iter=200).solve(np.zeros(1))
    assert res.success, res.status
    np.testing.assert_allclose(res.x[0], np.log(1e6), rtol=1e-8)
    skipping, iterations = len(ordinary), res.iterations
    assert skipping <= iterations / 2
    # without the rule every iteration starts with an ordinary QP, for the
    # same iterates
    ordinary.clear()
    monkeypatch.setattr(sqp, "RESTORE_AGAIN", np.inf)
    full = SQPSolver(_slow_restoration_problem(), max_iter=200).solve(np.zeros(1))
    assert full.success and full.iterations == iterations
    np.testing.assert_allclose(full.x, res.x, rtol=1e-12)
    assert len(ordinary) >= iterations >= 2 * skipping
    assert full.qp_iterations > res.qp_iterations


def test_a_start_far_from_feasible_begins_with_the_restoration_qp(monkeypatch):
    # exp(x0) = 1e6 from x0 = 0: the start's violation is about 1e6. With
    # restore_first below it the first QP is the restoration QP, with no
    # ordinary QP before it; above it (or None), the ordinary QP comes first
    # (and is inconsistent). Both reach the solution.
    kinds = []
    real_qp, real_restore = SQPSolver._solve_qp, SQPSolver._solve_restoration_qp

    def ordinary(self, *args, **kwargs):
        kinds.append("ordinary")
        return real_qp(self, *args, **kwargs)

    def restoration(self, *args, **kwargs):
        kinds.append("restoration")
        return real_restore(self, *args, **kwargs)

    monkeypatch.setattr(SQPSolver, "_solve_qp", ordinary)
    monkeypatch.setattr(SQPSolver, "_solve_restoration_qp", restoration)
    for threshold, first in ((1.0, "restoration"), (1e7, "ordinary"), (None, "ordinary")):
        kinds.clear()
        res = SQPSolver(_slow_restoration_problem(), max_iter=200,
                        restore_first=threshold).solve(np.zeros(1))
        assert res.success, res.status
        np.testing.assert_allclose(res.x[0], np.log(1e6), rtol=1e-8)
        assert kinds[0] == first
        if first == "ordinary":
            assert kinds[1] == "restoration"    # it was inconsistent
    with pytest.raises(SurrogateHopError, match="restore_first"):
        SQPSolver(_slow_restoration_problem(), restore_first=-1.0)


def test_the_newton_hessian_is_built_only_for_ordinary_qps(monkeypatch):
    # Newton mode on the slow restoration problem: most iterations start
    # with the restoration QP (RESTORE_AGAIN), which needs no Hessian. One
    # is built at each point where an ordinary QP is solved, and nowhere
    # else (none kept after short steps here: see the test below).
    monkeypatch.setattr(sqp, "HESSIAN_REUSE_STEP", 0.0)

    class WithHessian(DenseProblem):
        points = []

        def hessian(self, x, y_c):
            self.points.append(float(x[0]))
            return np.array([[y_c[0] * np.exp(x[0])]])

    ordinary = set()
    real = SQPSolver._solve_qp

    def counted(self, g, c, jd, x, *args, **kwargs):
        ordinary.add(float(x[0]))
        return real(self, g, c, jd, x, *args, **kwargs)

    monkeypatch.setattr(SQPSolver, "_solve_qp", counted)
    base = _slow_restoration_problem()
    problem = WithHessian(1, 1, base._fun, xl=base.xl, xu=base.xu, cl=base.cl, cu=base.cu)
    res = SQPSolver(problem, max_iter=200, hessian="exact").solve(np.zeros(1))
    assert res.success, res.status
    np.testing.assert_allclose(res.x[0], np.log(1e6), rtol=1e-8)
    assert set(problem.points) == ordinary
    assert len(problem.points) == len(ordinary)       # one per point
    assert 2 <= len(problem.points) <= res.iterations / 2


def test_a_restoration_qp_after_a_restoration_step_starts_from_its_multipliers(monkeypatch):
    seen = []
    real = SQPSolver._solve_restoration_qp

    def recording(self, c, jd, x, p_ws, y_ws):
        seen.append(np.array(y_ws))
        out = real(self, c, jd, x, p_ws, y_ws)
        seen.append(np.array(out[2]))
        return out

    monkeypatch.setattr(SQPSolver, "_solve_restoration_qp", recording)
    res = SQPSolver(_slow_restoration_problem(), max_iter=200).solve(np.zeros(1))
    assert res.success
    # pairs (warm start, result) of consecutive restoration QPs: each one
    # after the first starts from the multipliers the one before returned
    starts, results = seen[0::2], seen[1::2]
    assert len(starts) >= 3
    for k in range(1, len(starts)):
        np.testing.assert_array_equal(starts[k], results[k - 1])


def test_stalled_restoration_stops_early():
    x0 = np.zeros(1)
    stopped = SQPSolver(_slow_restoration_problem(), max_iter=200,
                        stall_iterations=sqp.STALL_ITERATIONS).solve(x0)
    assert stopped.status == "infeasible"
    assert stopped.iterations == sqp.STALL_ITERATIONS
    assert 0.0 < stopped.x[0] < np.log(1e6) - 1.0   # steps were taken
    full = SQPSolver(_slow_restoration_problem(), max_iter=200).solve(x0)
    assert full.success, full.status
    np.testing.assert_allclose(full.x[0], np.log(1e6), rtol=1e-8)
    assert full.iterations > 2 * sqp.STALL_ITERATIONS


def test_a_multi_start_stops_where_the_merit_stops_falling():
    """Tolerances no iterate can meet (zero) keep the convergence tests from
    ever passing, as inaccurate QPs do on some planner starts. A standalone
    solve goes on until its line search fails or its iterations run out
    (which comes first turns on rounding noise in the merit at the
    optimum, and differs between processors); a multi-start's solve stops
    once the merit has stopped falling, sooner, at the same optimum."""
    settings = dict(max_iter=60, tol_opt=0.0, tol_feas=0.0, tol_step=0.0)
    full = SQPSolver(hs071(), **settings).solve(HS071_START)
    assert full.status in ("line_search_failed", "max_iter")
    cut = SQPSolver(hs071(), stall_iterations=sqp.STALL_ITERATIONS, **settings).solve(HS071_START)
    assert cut.status == "stalled"
    assert cut.iterations < full.iterations
    for res in (full, cut):
        np.testing.assert_allclose(res.x, HS071_X, rtol=1e-7)
        assert res.f == pytest.approx(HS071_F, rel=1e-8)
        assert res.max_violation < 1e-9


def _tiny_steps(monkeypatch):
    """Let the line search take only 1e-12 of each step, as rounding noise
    in the merit let it do on a planner start (stairs seed 3)."""
    real = SQPSolver._line_search

    def tiny(self, x, p, phi0, slope, mu):
        return real(self, x, 1e-12 * p, phi0, 1e-12 * slope, mu)

    monkeypatch.setattr(SQPSolver, "_line_search", tiny)


def _square_root_problem():
    # x0^2 = 4 with x0 <= 1.5: from x0 = 1 the linearisation asks for
    # x0 = 2.5, so the QP is infeasible, and the restoration step (to the
    # bound) is predicted to remove a third of the violation
    def fun(x):
        return 0.0, np.zeros(1), np.array([x[0] ** 2]), np.array([[2.0 * x[0]]])

    return DenseProblem(1, 1, fun, xl=[0.0], xu=[1.5], cl=[4.0], cu=[4.0])


def test_restoration_steps_that_leave_the_merit_flat_stop_a_multi_start(monkeypatch):
    _tiny_steps(monkeypatch)
    x0 = np.ones(1)
    cut = SQPSolver(_square_root_problem(), max_iter=30,
                    stall_iterations=sqp.STALL_ITERATIONS).solve(x0)
    assert cut.status == "stalled" and cut.iterations == sqp.STALL_ITERATIONS
    full = SQPSolver(_square_root_problem(), max_iter=30).solve(x0)
    assert full.status == "max_iter"
    np.testing.assert_allclose([cut.x[0], full.x[0]], 1.0, atol=1e-9)  # no progress


def test_coarse_admm_finished_by_the_active_set_solve():
    """With coarse_eps the QPs stop ADMM at 1e-3 and the active-set solve
    finishes them: the same optimum, fewer ADMM iterations."""
    fine = SQPSolver(hs071())
    ref = fine.solve(HS071_START)
    coarse = SQPSolver(hs071(), coarse_eps=1e-3)
    res = coarse.solve(HS071_START)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert kkt_residual(hs071(), res) < 1e-6
    assert coarse.active_set_solves >= res.iterations - 1
    assert fine.active_set_solves == 0
    assert res.qp_iterations < ref.qp_iterations


def test_an_active_set_that_fails_its_test_goes_back_to_admm(monkeypatch):
    # every active-set result rejected: ADMM must finish each QP as before
    monkeypatch.setattr(sqp, "active_set_solve", lambda *args: False)
    solver = SQPSolver(hs071(), coarse_eps=1e-3)
    res = solver.solve(HS071_START)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert solver.active_set_solves == 0


def test_active_set_first_skips_osqp_near_the_solution():
    """From the warm start's active set (the last QP's), the QPs near the
    solution are solved without OSQP: the same optimum, fewer OSQP solves."""
    calls = {}
    results = {}
    for first in (False, True):
        solver = SQPSolver(hs071(), coarse_eps=1e-3, active_set_first=first)
        real = solver.qp.solve
        calls[first] = []

        def counted(real=real, log=calls[first], **kw):
            log.append(1)
            return real(**kw)

        solver.qp.solve = counted
        results[first] = solver.solve(HS071_START), solver
    (ref, _), (res, solver) = results[False], results[True]
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert solver.warm_active_set_solves >= 2
    assert len(calls[True]) < len(calls[False])


def _osqp_calls(solver):
    """Count the calls of the solver's OSQP instance."""
    calls = []
    real = solver.qp.solve

    def counted(**kw):
        calls.append(1)
        return real(**kw)

    solver.qp.solve = counted
    return calls


def test_the_dual_method_leaves_no_qp_to_osqp():
    """With the dual method after the warm start's active set, HS071's QPs
    are all solved without OSQP, and the solve reaches the known optimum."""
    solver = SQPSolver(hs071(), coarse_eps=1e-3, active_set_first=True, dual_active_set=True)
    calls = _osqp_calls(solver)
    res = solver.solve(HS071_START)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert solver.dual_verdicts[sqp.DUAL_SOLVED] >= 1
    assert calls == [] and res.qp_iterations == 0


def test_a_qp_the_dual_method_proves_inconsistent_skips_osqp():
    # x0 >= 1 and x0 <= 0 (test_inconsistent_constraints_report_infeasible)
    def fun(x):
        return x @ x, 2 * x, np.array([x[0], x[0]]), np.array([[1.0, 0], [1, 0]])

    problem = DenseProblem(2, 2, fun, cl=[1.0, -np.inf], cu=[np.inf, 0.0])
    solver = SQPSolver(problem, active_set_first=True, dual_active_set=True)
    calls = _osqp_calls(solver)
    res = solver.solve(np.array([0.5, 0.3]))
    assert res.status == "infeasible"
    assert solver.dual_verdicts[sqp.DUAL_INFEASIBLE] >= 1
    assert calls == []


def test_a_qp_the_dual_method_fails_on_goes_to_osqp(monkeypatch):
    monkeypatch.setattr(sqp, "dual_active_set_solve", lambda *args: sqp.DUAL_FAILED)
    monkeypatch.setattr(sqp, "active_set_solve", lambda *args: False)
    # (without coarse_eps: one OSQP solve per QP)
    solver = SQPSolver(hs071(), active_set_first=True, dual_active_set=True)
    calls = _osqp_calls(solver)
    res = solver.solve(HS071_START)
    assert res.success, res.status
    np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
    assert solver.dual_verdicts[sqp.DUAL_FAILED] == len(calls) > 0


def test_osqp_gets_the_matrices_it_missed(monkeypatch):
    """A QP solved without OSQP leaves OSQP's P and A behind; the next QP
    that OSQP solves with the same matrices (matrices=False, as for a
    second-order correction) must load them first."""
    x1 = HS071_START.astype(float)
    x2 = x1 + np.array([0.0, -0.2, 0.1, 0.1])
    zeros_p, zeros_y = np.zeros(4), np.zeros(6)
    real = sqp.active_set_solve
    never = lambda *args: False     # noqa: E731  (the active-set solve fails)

    def qp_at(solver, x, matrices, p_ws, y_ws):
        f, g, c, jd = solver._evaluate(x)
        return solver._solve_qp(g, c, jd, x, matrices, p_ws, y_ws)

    solvers = []
    for _ in range(2):
        solver = SQPSolver(hs071(), coarse_eps=1e-3, active_set_first=True)
        solver._read_bounds()
        solver._n_eval = solver._n_qp_iter = 0      # as solve() sets them
        solvers.append(solver)
    reference, solver = solvers
    monkeypatch.setattr(sqp, "active_set_solve", never)
    code, p_ref, y_ref = qp_at(reference, x2, True, zeros_p, zeros_y)
    assert code == sqp._QP_OK
    qp_at(solver, x1, True, zeros_p, zeros_y)          # OSQP now holds x1's QP
    monkeypatch.setattr(sqp, "active_set_solve", real)
    code, p, _ = qp_at(solver, x2, True, p_ref, y_ref)  # x2's, without OSQP
    assert code == sqp._QP_OK and solver.warm_active_set_solves == 1
    np.testing.assert_allclose(p, p_ref, atol=1e-5)
    monkeypatch.setattr(sqp, "active_set_solve", never)
    code, p_osqp, _ = qp_at(solver, x2, False, zeros_p, zeros_y)
    assert code == sqp._QP_OK
    np.testing.assert_allclose(p_osqp, p_ref, atol=1e-5)


@pytest.mark.parametrize("qps", ["unfinished", "solved", "inconsistent"])
def test_short_steps_stop_a_multi_start(monkeypatch, qps):
    """Every step cut to 1 % of its QP's: along QPs that OSQP reports
    "solved inaccurate", along solved ones, or, where every ordinary QP is
    inconsistent, along restoration steps (whose linear model still
    promises to remove the violation, so the restoration's own stall rule
    stays quiet). A multi-start's solve stops as "stalled" after two such
    iterations, though the merit still falls; a standalone solve goes on."""
    real_qp = SQPSolver._solve_qp_data
    inaccurate = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

    def unfinished(self, *args, **kwargs):
        status, p, y = real_qp(self, *args, **kwargs)
        return (inaccurate if status == sqp._QP_SOLVED else status), p, y

    real_ls = SQPSolver._line_search

    def short(self, x, p, phi0, slope, mu):
        # two backtracks at the 0.1 floor: alpha = 0.1 * 0.1, a hair above
        # 0.01 in floating point, which the rule counts as 1 %
        out = real_ls(self, x, 0.1 * 0.1 * p, phi0, 0.1 * 0.1 * slope, mu)
        return None if out is None else (0.1 * 0.1 * out[0],) + tuple(out[1:])

    if qps == "unfinished":
        monkeypatch.setattr(SQPSolver, "_solve_qp_data", unfinished)
    elif qps == "inconsistent":
        monkeypatch.setattr(SQPSolver, "_solve_qp",
                            lambda self, *a, **k: (sqp._QP_PRIMAL_INFEASIBLE, None, None))
    monkeypatch.setattr(SQPSolver, "_line_search", short)
    cut = SQPSolver(hs071(), max_iter=30, stall_iterations=sqp.STALL_ITERATIONS).solve(HS071_START)
    assert cut.status == "stalled" and cut.iterations == sqp.STALL_ITERATIONS
    full = SQPSolver(hs071(), max_iter=30).solve(HS071_START)
    assert full.status == "max_iter"
    assert full.max_violation < cut.max_violation    # it was still moving


class MaratosProblem(DenseProblem):
    """Nocedal & Wright, Example 15.4: min 2 (x0^2 + x1^2 - 1) - x0 on the
    unit circle; solution (1, 0), multiplier 3/2. From a point on the
    circle the full SQP step raises both f and the violation: the l1 merit
    rejects it (the Maratos effect) unless it is corrected."""

    def __init__(self):
        def fun(x):
            r = x @ x
            return 2.0 * (r - 1.0) - x[0], 4.0 * x - np.array([1.0, 0.0]), \
                np.array([r - 1.0]), 2.0 * x[None, :]
        super().__init__(2, 1, fun, cl=[0.0], cu=[0.0])

    def hessian(self, x, y_c):
        return (4.0 + 2.0 * y_c[0]) * np.eye(2)


class HS071Exact(DenseProblem):
    """HS071 with its Lagrangian's Hessian, counting its calls."""

    def __init__(self):
        super().__init__(4, 2, hs071_fun, xl=[1, 1, 1, 1], xu=[5, 5, 5, 5],
                         cl=[25.0, 40.0], cu=[np.inf, 40.0])
        self.hessians = 0

    def hessian(self, x, y_c):
        self.hessians += 1
        s = x[0] + x[1] + x[2]
        hf = np.array([[2 * x[3], x[3], x[3], s + x[0]],
                       [x[3], 0.0, 0.0, x[0]],
                       [x[3], 0.0, 0.0, x[0]],
                       [s + x[0], x[0], x[0], 0.0]])
        h_product = np.array([[0.0 if i == j else
                               np.prod([x[k] for k in range(4) if k not in (i, j)])
                               for j in range(4)] for i in range(4)])
        return hf + y_c[0] * h_product + 2.0 * y_c[1] * np.eye(4)


def test_a_short_full_step_keeps_the_newton_hessian(monkeypatch):
    """After a full ordinary step of at most HESSIAN_REUSE_STEP the next iteration
    keeps the last Newton Hessian: fewer Hessians, the same solution, and
    (on these starts) the same number of iterations as building one at
    every iteration."""
    for start in (HS071_START, np.ones(4)):
        kept = HS071Exact()
        res = SQPSolver(kept, hessian="exact").solve(start)
        with monkeypatch.context() as mp:
            mp.setattr(sqp, "HESSIAN_REUSE_STEP", 0.0)
            every = HS071Exact()
            ref = SQPSolver(every, hessian="exact").solve(start)
        assert res.success and ref.success
        np.testing.assert_allclose(res.x, HS071_X, atol=1e-6)
        np.testing.assert_allclose(ref.x, HS071_X, atol=1e-6)
        assert kept.hessians < every.hessians
        assert res.iterations == ref.iterations


MARATOS_START = np.array([np.cos(0.3), np.sin(0.3)])
MARATOS_Y0 = np.array([-1.5, 0.0, 0.0])   # OSQP's sign: L = f + y'c


def test_second_order_correction_overcomes_the_maratos_effect():
    solver = SQPSolver(MaratosProblem(), hessian="exact")
    res = solver.solve(MARATOS_START, MARATOS_Y0)
    assert res.success
    np.testing.assert_allclose(res.x, [1.0, 0.0], atol=1e-6)
    assert solver.soc_accepted >= 1


def test_second_order_correction_only_after_a_solved_qp(monkeypatch):
    """The correction re-solves the QP to refine an exact step; after a QP
    OSQP did not finish (here every one is reported "solved inaccurate")
    the step is only a direction, and its correction is not tried. From
    this start, with the right multiplier, the first full step is the one
    the merit rejects."""
    real = SQPSolver._solve_qp_data
    solved = int(osqp.SolverStatus.OSQP_SOLVED)
    inaccurate = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
    tried = []

    def unfinished(self, *args, **kwargs):
        status, p, y = real(self, *args, **kwargs)
        return (inaccurate if status == solved else status), p, y

    real_soc = SQPSolver._second_order_correction

    def counted(self, *args, **kwargs):
        tried.append(1)
        return real_soc(self, *args, **kwargs)

    monkeypatch.setattr(SQPSolver, "_solve_qp_data", unfinished)
    monkeypatch.setattr(SQPSolver, "_second_order_correction", counted)
    res = SQPSolver(MaratosProblem(), hessian="exact", max_iter=10).solve(MARATOS_START,
                                                                         MARATOS_Y0)
    assert res.iterations > 1 and not tried
    # with the statuses as they are, that step is corrected
    monkeypatch.setattr(SQPSolver, "_solve_qp_data", real)
    SQPSolver(MaratosProblem(), hessian="exact", max_iter=10).solve(MARATOS_START, MARATOS_Y0)
    assert tried


def test_line_search_failure_is_reported_and_counted():
    # The model is undefined away from the start point: every trial fails,
    # the solver retries with a regularised B, then gives up.
    x_start = np.array([1.0, 2.0])

    def fun(x):
        nan = 0.0 if np.array_equal(x, x_start) else np.nan
        return (x @ x + nan, 2 * x, np.array([x.sum()]),
                np.array([[1.0, 1.0]]))

    problem = DenseProblem(2, 1, fun, cl=[0.0], cu=[0.0])
    solver = SQPSolver(problem, max_line_search=4)
    res = solver.solve(x_start)
    assert res.status == "line_search_failed" and not res.success
    np.testing.assert_array_equal(res.x, x_start)
    assert res.iterations == 1
    assert res.evaluations == problem.calls == 1 + (1 + sqp.MAX_RECOVERY) * 4


def test_bounds_only_problem_is_clipped_minimiser():
    # m = 0: A is the identity alone.  min 0.5 sum d_i (x_i - a_i)^2 on a box
    # has the closed-form solution clip(a, xl, xu).
    d = np.array([1.0, 4.0, 0.5, 2.0])
    a = np.array([2.0, -3.0, 0.3, 0.9])

    def fun(x):
        return (0.5 * d @ (x - a) ** 2, d * (x - a), np.zeros(0),
                np.zeros((0, 4)))

    problem = DenseProblem(4, 0, fun, xl=[-1, -1, -1, -1], xu=[1, 1, 1, 1])
    res = SQPSolver(problem, hessian0=d).solve(np.zeros(4))
    assert res.success, res.status
    np.testing.assert_allclose(res.x, np.clip(a, -1, 1), atol=1e-9)
    # Bound multipliers: y_x = -(grad f) at the solution.
    np.testing.assert_allclose(res.y_x, -d * (res.x - a), atol=1e-7)
    assert res.iterations <= 3


def test_a_start_that_cannot_beat_the_cost_bound_stops_as_dominated():
    """With cost_bound below what a start can reach, it stops as
    "dominated" once a solved QP's point is near feasible; above the
    optimum, the bound changes nothing."""
    free = SQPSolver(hs071()).solve(HS071_START)
    loose = SQPSolver(hs071(), cost_bound=HS071_F + 1.0)
    res = loose.solve(HS071_START)
    assert res.status == "converged" and res.iterations == free.iterations
    np.testing.assert_array_equal(res.x, free.x)

    problem = hs071()
    tight = SQPSolver(problem)
    tight.cost_bound = HS071_F - 1.0        # 1 below the optimum, set between solves
    res = tight.solve(HS071_START)
    assert res.status == "dominated" and not res.success
    assert res.iterations < free.iterations
    assert res.f > tight.cost_bound         # its point is no better than the bound
    c = problem.evaluate(res.x)[2]
    assert tight._feasibility(np.asarray(c, dtype=float)) <= sqp.DOMINATED_FEAS


def test_a_start_far_from_feasible_and_above_the_ceiling_stops_as_unpromising():
    """With cost_ceiling set, a start still farther than DOMINATED_FEAS
    from feasible after CEILING_AFTER iterations, at a cost above the
    ceiling, stops as "unpromising"; one whose cost is below it, or whose
    point is near feasible, goes on; a ceiling above every iterate changes
    nothing."""
    free = SQPSolver(hs071()).solve(HS071_START)
    assert free.status == "converged" and free.iterations > sqp.CEILING_AFTER
    high = SQPSolver(hs071(), cost_ceiling=1e3).solve(HS071_START)
    assert high.status == "converged" and high.iterations == free.iterations
    np.testing.assert_array_equal(high.x, free.x)

    problem = hs071()
    solver = SQPSolver(problem, cost_ceiling=HS071_F - 1.0)
    res = solver.solve(HS071_START)
    assert res.status == "unpromising" and not res.success
    assert res.iterations == sqp.CEILING_AFTER
    assert res.f > solver.cost_ceiling
    c = np.asarray(problem.evaluate(res.x)[2], dtype=float)
    assert solver._feasibility(c) > sqp.DOMINATED_FEAS
    # from (1, 1, 1, 1) the first iterate costs less than the ceiling: on
    res = SQPSolver(hs071(), cost_ceiling=HS071_F - 1.0).solve(np.ones(4))
    assert res.iterations > sqp.CEILING_AFTER
    # at the optimum, feasible, its cost above the ceiling does not stop it
    res = solver.solve(HS071_X)
    assert res.status == "converged" and res.f > solver.cost_ceiling
