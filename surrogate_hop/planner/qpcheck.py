r"""An active-set solve of a QP from a primal-dual guess, and its KKT test.

The SQP's QPs (:mod:`.sqp`) are

.. math::

    \min_p \tfrac12 p' P p + q' p \quad\text{s.t.}\quad l \le A p \le u,
    \qquad A = [J; I],

in OSQP's row order (the ``m`` constraint rows, then one row per variable)
and sign convention (``y_i > 0``: the upper bound of row ``i`` is active,
``y_i < 0``: the lower one). :func:`active_set_solve` reads an active set
off a primal-dual pair with OSQP's polishing rule, solves the
equality-constrained QP on it densely, and accepts the result only if it
satisfies the QP's optimality conditions to ``tol``: primal feasibility of
every row, stationarity, and the sign of every active row's multiplier. A
wrong active set fails one of them; the same rule read off the failed
solution then gives the next active set (violated rows join it, rows whose
multiplier has the wrong sign leave: a primal-dual active-set step, as in
Hintermueller, Ito and Kunisch, SIAM J. Optim. 13, 2002), a few times.

:class:`~.sqp.SQPSolver` calls it twice per QP at most: on the QP's warm
start, which carries the last QP's multipliers (``active_set_first``), and,
if that fails, on OSQP's ADMM pair stopped at a coarse accuracy
(``coarse_eps``): ADMM needs several times more iterations to reach 1e-5
than 1e-3, yet at 1e-3 it has usually found the active set. If neither
passes, ADMM goes on to full accuracy. (OSQP's own polish reports success
whenever it improves on the ADMM residuals, which a wrong active set can
do.)

:func:`primal_active_set_solve` is the textbook primal active-set method
for a QP whose feasible point is known, as ``p = 0`` is for the SQP's
restoration QPs. Their Hessian is nearly singular, and there the
primal-dual steps cycle; the primal method's iterates stay feasible and
its objective never rises, so it can cycle only on degenerate ties.

The problems here are small and dense (``n`` up to about 110), so the
reduced KKT system is solved by Gaussian elimination with partial pivoting
in a numba kernel; variables at an active bound are fixed there and drop out.
"""
from __future__ import annotations

import numpy as np
from numba import njit

# A pivot below this, relative to the largest entry of the reduced KKT
# matrix, means dependent active rows: the active set is rejected.
PIVOT_FLOOR = 1e-13
# Relative size of a row's change along a step taken as rounding noise by the
# primal method's ratio test (a few hundred ulps of the products summed).
ROUNDING = 1e-13


@njit(cache=True)
def _classify(J, l, u, x, y, side, target):
    """OSQP's active-set rule (polish.c, form_Ared), with z = A x: row i is
    lower-active if z_i - l_i < -y_i, upper-active if u_i - z_i < y_i; an
    equality row is always active. Fills ``side`` (-1 lower, +1 upper,
    2 equality, 0 inactive) and ``target`` (the bound held); returns whether
    ``side`` changed."""
    m, n = J.shape
    changed = False
    for i in range(m + n):
        a = x[i - m] if i >= m else 0.0
        if i < m:
            for j in range(n):
                a += J[i, j] * x[j]
        if l[i] == u[i]:
            s, t = 2, l[i]
        elif a - l[i] < -y[i]:
            s, t = -1, l[i]
        elif u[i] - a < y[i]:
            s, t = 1, u[i]
        else:
            s, t = 0, 0.0
        if s != side[i]:
            changed = True
        side[i] = s
        target[i] = t
    return changed


@njit(cache=True)
def _equality_qp(Ps, q, J, side, target, x_out, y_out):
    """Solve the QP with the rows of ``side`` held at ``target`` as
    equalities (the variables at a bound drop out); False if the reduced
    KKT matrix is singular to PIVOT_FLOOR."""
    m, n = J.shape
    free = np.empty(n, dtype=np.int64)
    n_free = 0
    for j in range(n):
        x_out[j] = target[m + j] if side[m + j] != 0 else 0.0
        if side[m + j] == 0:
            free[n_free] = j
            n_free += 1
    rows = np.empty(m, dtype=np.int64)
    n_rows = 0
    for i in range(m):
        if side[i] != 0:
            rows[n_rows] = i
            n_rows += 1
    k = n_free + n_rows
    K = np.zeros((k, k))
    rhs = np.empty(k)
    for a in range(n_free):
        ja = free[a]
        s = -q[ja]
        for j in range(n):
            if side[m + j] != 0:
                s -= Ps[ja, j] * x_out[j]
        rhs[a] = s
        for b in range(n_free):
            K[a, b] = Ps[ja, free[b]]
        for r in range(n_rows):
            K[a, n_free + r] = J[rows[r], ja]
            K[n_free + r, a] = J[rows[r], ja]
    for r in range(n_rows):
        s = target[rows[r]]
        for j in range(n):
            if side[m + j] != 0:
                s -= J[rows[r], j] * x_out[j]
        rhs[n_free + r] = s
    # Gaussian elimination with partial pivoting
    scale = 0.0
    for a in range(k):
        for b in range(k):
            scale = max(scale, abs(K[a, b]))
    if k and scale == 0.0:
        return False
    for c in range(k):
        piv = c
        for a in range(c + 1, k):
            if abs(K[a, c]) > abs(K[piv, c]):
                piv = a
        if abs(K[piv, c]) <= PIVOT_FLOOR * scale:
            return False
        if piv != c:
            for b in range(c, k):
                K[c, b], K[piv, b] = K[piv, b], K[c, b]
            rhs[c], rhs[piv] = rhs[piv], rhs[c]
        for a in range(c + 1, k):
            f = K[a, c] / K[c, c]
            if f != 0.0:
                for b in range(c + 1, k):
                    K[a, b] -= f * K[c, b]
                rhs[a] -= f * rhs[c]
    sol = np.empty(k)
    for c in range(k - 1, -1, -1):
        s = rhs[c]
        for b in range(c + 1, k):
            s -= K[c, b] * sol[b]
        sol[c] = s / K[c, c]
    for a in range(n_free):
        x_out[free[a]] = sol[a]
    for i in range(m + n):
        y_out[i] = 0.0
    for r in range(n_rows):
        y_out[rows[r]] = sol[n_free + r]
    # the fixed variables' bound multipliers close the stationarity
    # equation P x + q + J' y_c + y_x = 0
    for j in range(n):
        if side[m + j] != 0:
            s = q[j]
            for i in range(n):
                s += Ps[j, i] * x_out[i]
            for i in range(m):
                s += J[i, j] * y_out[i]
            y_out[m + j] = -s
    return True


@njit(cache=True)
def _kkt_holds(Ps, q, J, l, u, side, x, y, tol):
    """The QP's optimality conditions at ``(x, y)`` to ``tol`` (see
    active_set_solve)."""
    m, n = J.shape
    q_scale = 0.0
    for j in range(n):
        q_scale = max(q_scale, abs(q[j]))
    for j in range(n):
        s = q[j] + y[m + j]
        for i in range(n):
            s += Ps[j, i] * x[i]
        for i in range(m):
            s += J[i, j] * y[i]
        if not abs(s) <= tol * (1.0 + q_scale):   # (NaN fails too)
            return False
    y_scale = 0.0
    for i in range(m + n):
        y_scale = max(y_scale, abs(y[i]))
    y_tol = tol * (1.0 + y_scale)
    for i in range(m + n):
        a = x[i - m] if i >= m else 0.0
        if i < m:
            for j in range(n):
                a += J[i, j] * x[j]
        if a < l[i] - tol * (1.0 + abs(l[i])) or a > u[i] + tol * (1.0 + abs(u[i])):
            return False
        if side[i] == -1 and y[i] > y_tol:
            return False
        if side[i] == 1 and y[i] < -y_tol:
            return False
    return True


@njit(cache=True)
def dense_jacobian(jd, jac_rows, jac_cols, m, n):
    """The dense Jacobian (m, n) from its values on the pattern."""
    J = np.zeros((m, n))
    for k in range(jd.size):
        J[jac_rows[k], jac_cols[k]] = jd[k]
    return J


@njit(cache=True)
def _dense(P, jd, jac_rows, jac_cols, m, n):
    """The dense Jacobian J (m, n) from its values, and P made symmetric
    from its upper triangle (the only part read, as OSQP does)."""
    J = dense_jacobian(jd, jac_rows, jac_cols, m, n)
    Ps = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            Ps[i, j] = P[i, j]
            Ps[j, i] = P[i, j]
    return J, Ps


@njit(cache=True)
def active_set_solve(P, q, jd, jac_rows, jac_cols, l, u, x, y, tol, max_updates,
                     x_out, y_out):
    """Solve the QP on the active set of the pair ``(x, y)``; test it.

    Parameters
    ----------
    P : ndarray, shape (n, n)
        The QP Hessian; only its upper triangle is read (as OSQP does).
    q : ndarray, shape (n,)
    jd, jac_rows, jac_cols : ndarray, shape (nnz,)
        The values of ``J`` and their (row, column) indices.
    l, u : ndarray, shape (m + n,)
        Row bounds in OSQP's order; infinite where a row is one-sided.
    x, y : ndarray, shapes (n,) and (m + n,)
        The primal-dual pair (a warm start, or an ADMM point) the active
        set is read from.
    tol : float
        Tolerance of the optimality test: primal violation ``<= tol (1 +
        |bound|)``, stationarity ``<= tol (1 + max|q|)``, an active row's
        multiplier on the wrong side ``<= tol (1 + max|y|)``.
    max_updates : int
        When a solution fails the test, the same rule read off it gives the
        next active set (a primal-dual active-set step: violated rows join,
        rows whose multiplier has the wrong sign leave); at most this many
        times.
    x_out, y_out : ndarray, shapes (n,) and (m + n,)
        Receive the solution (written also when the test fails).

    Returns
    -------
    bool
        True if ``(x_out, y_out)`` passed the test: it is the QP's solution.
    """
    n = q.size
    m = l.size - n
    J, Ps = _dense(P, jd, jac_rows, jac_cols, m, n)
    side = np.zeros(m + n, dtype=np.int64)
    target = np.zeros(m + n)
    _classify(J, l, u, x, y, side, target)
    for update in range(max_updates + 1):
        if not _equality_qp(Ps, q, J, side, target, x_out, y_out):
            return False
        if _kkt_holds(Ps, q, J, l, u, side, x_out, y_out, tol):
            return True
        if update == max_updates or not _classify(J, l, u, x_out, y_out, side, target):
            return False
    return False


@njit(cache=True)
def _row_value(J, x, i):
    """Row ``i`` of ``A = [J; I]`` times ``x``."""
    m, n = J.shape
    if i >= m:
        return x[i - m]
    a = 0.0
    for j in range(n):
        a += J[i, j] * x[j]
    return a


@njit(cache=True)
def primal_active_set_solve(P, q, jd, jac_rows, jac_cols, l, u, x0, y0, tol, max_iter,
                            x_out, y_out):
    """Solve the QP from a feasible point by the primal active-set method.

    Nocedal and Wright, Numerical Optimization, Algorithm 16.3: the
    working set starts as the rows active at ``x0`` whose multiplier in
    ``y0`` is on that bound's side (equality rows always). Each iteration
    solves the QP with the working set held as equalities; the step towards
    that solution is cut where it would cross a row outside the set, which
    then joins it; once the solution is reached, the row whose multiplier
    has the wrong sign by most leaves it. Every iterate stays feasible and
    the objective never rises, so unlike the primal-dual steps of
    :func:`active_set_solve` this cannot cycle between active sets on an
    ill-conditioned ``P`` (only on degenerate ties, which ``max_iter``
    bounds).

    Parameters are those of :func:`active_set_solve`, except ``x0``, which
    must satisfy every row to ``tol`` (False is returned otherwise), and
    ``max_iter``, the limit on working-set changes. Returns True if
    ``(x_out, y_out)`` passed the same optimality test.
    """
    n = q.size
    m = l.size - n
    J, Ps = _dense(P, jd, jac_rows, jac_cols, m, n)
    side = np.zeros(m + n, dtype=np.int64)
    target = np.zeros(m + n)
    x = x0.copy()
    for i in range(m + n):
        a = _row_value(J, x, i)
        if a < l[i] - tol * (1.0 + abs(l[i])) or a > u[i] + tol * (1.0 + abs(u[i])):
            return False
        if l[i] == u[i]:
            side[i], target[i] = 2, l[i]
        elif y0[i] < 0.0 and l[i] > -np.inf and a - l[i] <= tol * (1.0 + abs(l[i])):
            side[i], target[i] = -1, l[i]
        elif y0[i] > 0.0 and u[i] < np.inf and u[i] - a <= tol * (1.0 + abs(u[i])):
            side[i], target[i] = 1, u[i]
    # a row's change along a step within rounding of zero (a row parallel
    # to the working set's, say) does not block it
    row_scale = np.ones(m + n)
    for i in range(m):
        row_scale[i] = 0.0
        for j in range(n):
            row_scale[i] += abs(J[i, j])
    x_eq = np.empty(n)
    for it in range(max_iter):
        if not _equality_qp(Ps, q, J, side, target, x_eq, y_out):
            if it > 0:
                return False
            # the guessed rows are dependent: start from the equality rows
            for i in range(m + n):
                if side[i] != 2:
                    side[i], target[i] = 0, 0.0
            if not _equality_qp(Ps, q, J, side, target, x_eq, y_out):
                return False
        d_max = 0.0
        x_max = 1.0
        for j in range(n):
            d_max = max(d_max, abs(x_eq[j] - x[j]))
            x_max = max(x_max, abs(x[j]))
        if d_max <= tol * x_max:
            # at the working set's solution: a row whose multiplier says
            # the objective falls by leaving its bound leaves the set
            y_scale = 0.0
            for i in range(m + n):
                y_scale = max(y_scale, abs(y_out[i]))
            worst, drop = tol * (1.0 + y_scale), -1
            for i in range(m + n):
                wrong = y_out[i] if side[i] == -1 else (-y_out[i] if side[i] == 1 else 0.0)
                if wrong > worst:
                    worst, drop = wrong, i
            if drop < 0:
                for j in range(n):
                    x_out[j] = x_eq[j]
                return _kkt_holds(Ps, q, J, l, u, side, x_out, y_out, tol)
            side[drop], target[drop] = 0, 0.0
            continue
        # longest feasible fraction of the step, and the row that blocks it
        t, block, block_side = 1.0, -1, 0
        for i in range(m + n):
            if side[i] != 0:
                continue
            a = _row_value(J, x, i)
            da = _row_value(J, x_eq, i) - a
            if abs(da) <= ROUNDING * row_scale[i] * d_max:
                continue
            if da > 0.0 and u[i] < np.inf:
                s = max(u[i] - a, 0.0) / da
                if s < t:
                    t, block, block_side = s, i, 1
            elif da < 0.0 and l[i] > -np.inf:
                s = max(a - l[i], 0.0) / -da
                if s < t:
                    t, block, block_side = s, i, -1
        for j in range(n):
            x[j] += t * (x_eq[j] - x[j])
        if block >= 0:
            side[block] = block_side
            target[block] = u[block] if block_side == 1 else l[block]
    return False


def load_kernels():
    """Solve a one-variable QP with each method (min (x - 1)^2 / 2, x >= 0):
    this loads their numba kernels from the cache, or compiles them on a
    fresh install, which the first call inside a replan would otherwise pay
    for. A planner's warm-up may see no QP that needs the primal method."""
    P, q = np.ones((1, 1)), np.array([-1.0])
    jd, idx = np.empty(0), np.empty(0, dtype=np.int64)
    l, u = np.array([0.0]), np.array([np.inf])
    x, y = np.zeros(1), np.zeros(1)
    x_out, y_out = np.empty(1), np.empty(1)
    ok = active_set_solve(P, q, jd, idx, idx, l, u, x, y, 1e-9, 1, x_out, y_out)
    ok &= primal_active_set_solve(P, q, jd, idx, idx, l, u, x, y, 1e-9, 3, x_out, y_out)
    return bool(ok)
