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
        if abs(s) > tol * (1.0 + q_scale):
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
    J = np.zeros((m, n))
    for k in range(jd.size):
        J[jac_rows[k], jac_cols[k]] = jd[k]
    Ps = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            Ps[i, j] = P[i, j]
            Ps[j, i] = P[i, j]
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
