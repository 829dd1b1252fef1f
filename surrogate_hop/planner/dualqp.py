r"""The dual active-set method of Goldfarb and Idnani for the SQP's QPs.

The QPs of :mod:`.sqp` are small and dense (``n`` = 8 N variables, a few
dozen rows) and, with the Newton Hessian made positive definite, strictly
convex:

.. math::

    \min_p \tfrac12 p' P p + q' p \quad\text{s.t.}\quad l \le A p \le u,
    \qquad A = [J; I],

in OSQP's row order and sign convention (:mod:`.qpcheck`). For such a QP the
dual method of D. Goldfarb and A. Idnani (Math. Programming 27, 1983) needs
no feasible start and no warm start: it begins at the unconstrained minimum
``-P^{-1} q`` and adds violated constraints one at a time, dropping any
active one whose multiplier would turn negative, so that every iterate is
the optimum of the QP on the constraints active so far. The dual objective
rises with every change of the active set, so the method ends after finitely
many changes: at the solution, or where a violated constraint cannot be
added because no active inequality can make way for it, which proves the QP
infeasible (an inconsistent linearisation, in the SQP).

The implementation follows the paper's numerically stable form: with ``P =
L L'``, it keeps ``H = L^{-T} Q`` and an upper triangular ``R`` with ``H' N
= [R; 0]``, ``N`` the active constraints' normals, updated by Givens
rotations when a constraint is added or dropped (O(n^2) each). The primal
step direction is ``H_2 H_2' n`` (the columns of ``H`` beyond the active
count), the change of the active multipliers ``R^{-1} H_1' n``.

Equality rows are never dropped, and they are added first, all at once
(the method may as well begin from the minimum on them): each takes one
Householder reflection of ``H``'s trailing columns instead of a sequence
of rotations, and no primal step; the point and multipliers on them
follow from two triangular solves with ``R``. On the SQP's QPs (15
equality rows of 24 variables at N = 3) this phase took 14 of an ordinary
QP's 35 us one row at a time; the QPs took 22 % less, with the same
verdicts on 1,915 QPs captured from six benchmark runs, and solutions
within 2.3e-9 relative (on the worst-conditioned QP).

The SQP's next QP is much like the last, so the method may also start
from the last QP's active inequalities (``y_warm``). They are added after
the equalities in the same way, the minimum on the active rows is computed,
and while an inequality's multiplier there is negative the most negative is
dropped: what is left is an optimum on its active set with multipliers >=
0, as every iterate of the method is, so the method goes on from it
unchanged. A warm start changes only the work: the same verdict, and the
same solution up to rounding (the QP is strictly convex). On the planner's
ordinary QPs at N = 3 it took 27.0 -> 19.8 us; restoration QPs, whose
active sets move more, were unchanged.

The result is returned only if it passes the optimality test of
:func:`.qpcheck.active_set_solve` (:func:`.qpcheck._kkt_holds`), so rounding
in a nearly degenerate QP makes the method fail, never mislead: the caller
then hands the QP to OSQP.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .qpcheck import _dense, _kkt_holds, _row_value

SOLVED = 1
INFEASIBLE = -1
FAILED = 0

# A constraint's normal is taken as dependent on the active normals when the
# squared length of its part outside their span is below this fraction of
# its own squared length (both in the metric of P^{-1}): a length ratio of
# 1e-6.
DEPENDENT = 1e-12
# A row is taken as violated beyond this fraction of the optimality test's
# tolerance, so the result passes the test's feasibility part.
VIOLATION_SHARE = 0.1


@njit(cache=True)
def _norm2(a, b):
    """``sqrt(a^2 + b^2)``, as ``math.hypot`` but without its care for
    overflow unless the squares underflow (hypot costs 20-40 ns a call, a
    third of a restoration QP's time in its rotations)."""
    h = math.sqrt(a * a + b * b)
    if h < 1e-150:
        return math.hypot(a, b)
    return h


@njit(cache=True)
def _normal(J, i, sign, out):
    """``sign`` times row ``i`` of ``A = [J; I]``, into ``out``."""
    m, n = J.shape
    if i < m:
        for j in range(n):
            out[j] = sign * J[i, j]
    else:
        for j in range(n):
            out[j] = 0.0
        out[i - m] = sign


@njit(cache=True)
def _nonzeros(normal, nonzero):
    """The indices of ``normal``'s nonzero entries into ``nonzero``; their count."""
    k = 0
    for j in range(normal.size):
        if normal[j] != 0.0:
            nonzero[k] = j
            k += 1
    return k


@njit(cache=True)
def _times_normal(T, normal, nonzero, n_nonzero, d):
    """``d = T normal`` (``H' n``) over the normal's nonzero entries; returns
    ``|d|^2``."""
    d_norm = 0.0
    for j in range(T.shape[0]):
        s = 0.0
        for i in range(n_nonzero):
            s += T[j, nonzero[i]] * normal[nonzero[i]]
        d[j] = s
        d_norm += s * s
    return d_norm


@njit(cache=True)
def _rotate(T, j, k, c, s):
    """Columns ``j, k`` of ``H`` times the rotation ``[[c, -s], [s, c]]``,
    on ``T = H'`` (rows ``j, k``, contiguous)."""
    for r in range(T.shape[1]):
        a, b = T[j, r], T[k, r]
        T[j, r] = c * a + s * b
        T[k, r] = -s * a + c * b


@njit(cache=True)
def _drop(T, R, active, sign, mult, n_active, k):
    """Remove the active constraint at position ``k``; the new count.

    Deleting column ``k`` of ``R`` leaves it upper Hessenberg from column
    ``k`` on; rotations of rows ``j, j + 1`` restore the triangle, and the
    same rotations of the columns of ``H`` keep ``H' N = [R; 0]``.
    """
    for j in range(k, n_active - 1):
        active[j], sign[j], mult[j] = active[j + 1], sign[j + 1], mult[j + 1]
        for r in range(n_active):
            R[r, j] = R[r, j + 1]
    n_active -= 1
    for r in range(R.shape[0]):
        R[r, n_active] = 0.0
    for j in range(k, n_active):
        a, b = R[j, j], R[j + 1, j]
        if b == 0.0:
            continue
        h = _norm2(a, b)
        c, s = a / h, b / h
        for col in range(j, n_active):
            ra, rb = R[j, col], R[j + 1, col]
            R[j, col] = c * ra + s * rb
            R[j + 1, col] = -s * ra + c * rb
        R[j + 1, j] = 0.0
        _rotate(T, j, j + 1, c, s)
    return n_active


@njit(cache=True)
def _inverse_cholesky(Ps, L, T):
    """``P = L L'`` (Cholesky) and ``T = L^{-1}``, both lower triangular,
    into ``L`` and ``T`` (zero above the diagonal on entry). False if ``P``
    is not positive definite."""
    n = Ps.shape[0]
    for j in range(n):
        s = Ps[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = Ps[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    # L T = I, a row of T at a time: T_i = (e_i - sum_k<i L_ik T_k) / L_ii
    for i in range(n):
        for k in range(i):
            lik = L[i, k]
            if lik != 0.0:
                for c in range(k + 1):
                    T[i, c] -= lik * T[k, c]
        T[i, i] = 1.0
        inv = 1.0 / L[i, i]
        for c in range(i + 1):
            T[i, c] *= inv
    return True


@njit(cache=True)
def _append(J, pick, sign, T, R, n_active, normal, nonzero, d, w):
    """Make row ``pick`` of ``A = [J; I]`` (times ``sign``) the active
    constraint number ``n_active``, without a primal step.

    It adds the column ``d = H' n`` to ``R``: one Householder reflection
    maps its tail ``d[n_active:]`` onto its first entry and is applied to
    the rows ``n_active ..`` of ``T = H'``, so ``H' N = [R; 0]`` holds.
    False, and nothing changed, if the normal lies in the span of the
    active ones (``DEPENDENT``).
    """
    n = T.shape[0]
    _normal(J, pick, sign, normal)
    d_norm = _times_normal(T, normal, nonzero, _nonzeros(normal, nonzero), d)
    tail = 0.0
    for j in range(n_active, n):
        tail += d[j] * d[j]
    if tail <= DEPENDENT * d_norm:
        return False
    alpha = d[n_active]
    rest = tail - alpha * alpha
    beta = alpha
    if rest > 0.0:
        # (I - tau v v') d_tail = (beta, 0, ...), v = d_tail - beta e_1
        norm = math.sqrt(tail)
        beta = -norm if alpha >= 0.0 else norm
        d[n_active] = alpha - beta
        tau = 2.0 / (d[n_active] * d[n_active] + rest)
        for c in range(n):
            w[c] = 0.0
        for j in range(n_active, n):
            dj = d[j]
            if dj != 0.0:
                for c in range(n):
                    w[c] += dj * T[j, c]
        for j in range(n_active, n):
            dj = tau * d[j]
            if dj != 0.0:
                for c in range(n):
                    T[j, c] -= dj * w[c]
    for j in range(n_active):
        R[j, n_active] = d[j]
    R[n_active, n_active] = beta
    return True


@njit(cache=True)
def _add_equalities(J, l, u, T, R, active, sign, state, implied, normal, nonzero, d, w):
    """Make every equality row of ``A = [J; I]`` active, in order
    (:func:`_append`). A row whose normal lies in the span of those before
    it is put in ``implied`` instead. Returns the number of active rows and
    of implied ones.
    """
    m, n = J.shape
    n_active = 0
    n_implied = 0
    for pick in range(m + n):
        if l[pick] != u[pick]:
            continue
        if not _append(J, pick, 1.0, T, R, n_active, normal, nonzero, d, w):
            implied[n_implied] = pick
            n_implied += 1
            continue
        active[n_active], sign[n_active] = pick, 1.0
        state[pick] = 1
        n_active += 1
    return n_active, n_implied


@njit(cache=True)
def _active_point(T, R, q, l, u, active, sign, n_active, x, mult, w, b):
    """The minimum on the active rows, each held at its bound, and their
    multipliers.

    In ``w = H' x`` the objective is ``|w|^2 / 2 + (H' q)' w`` and the rows
    read ``R' w_1 = b`` (``b_j = l_i`` for a row held at its lower bound,
    ``-u_i`` at its upper, whose normal is the row negated): so ``w_1 =
    R^{-T} b``, ``w_2 = -(H' q)_2`` and, from stationarity ``P x + q = N
    mult``, ``R mult = w_1 + (H' q)_1``.
    """
    n = q.size
    for j in range(n):
        s = 0.0
        for c in range(n):
            s += T[j, c] * q[c]
        w[j] = s
    for j in range(n_active):
        i = active[j]
        s = l[i] if sign[j] > 0.0 else -u[i]
        for k in range(j):
            s -= R[k, j] * b[k]
        b[j] = s / R[j, j]
    for j in range(n_active - 1, -1, -1):
        s = b[j] + w[j]
        for k in range(j + 1, n_active):
            s -= R[j, k] * mult[k]
        mult[j] = s / R[j, j]
    for c in range(n):
        x[c] = 0.0
    for j in range(n):
        wj = b[j] if j < n_active else -w[j]
        if wj != 0.0:
            for c in range(n):
                x[c] += wj * T[j, c]


@njit(cache=True)
def _add_warm_rows(J, l, u, y_warm, T, R, active, sign, mult, state, n_active, x, q,
                   normal, nonzero, d, w, b):
    """Start from the active inequalities of ``y_warm`` (a nonzero
    multiplier: lower bound held if negative, upper if positive), added
    after the equalities; then, while an inequality's multiplier at the
    minimum on the active rows is negative, drop the most negative. What is
    left is the optimum on its active set with multipliers >= 0, a start
    the dual method may take as it takes any of its iterates. Returns the
    active count and the changes made; a row dependent on those before it
    is left out."""
    m, n = J.shape
    n_eq = n_active
    changes = 0
    for i in range(m + n):
        if state[i] != 0 or l[i] == u[i] or y_warm[i] == 0.0 or n_active == n:
            continue
        s = 1.0 if y_warm[i] < 0.0 else -1.0
        if (s > 0.0 and l[i] == -np.inf) or (s < 0.0 and u[i] == np.inf):
            continue
        if _append(J, i, s, T, R, n_active, normal, nonzero, d, w):
            active[n_active], sign[n_active] = i, s
            state[i] = 1
            n_active += 1
            changes += 1
    if n_active == n_eq:
        return n_active, changes
    while True:
        _active_point(T, R, q, l, u, active, sign, n_active, x, mult, w, b)
        k_drop, worst = -1, 0.0
        for j in range(n_eq, n_active):
            if mult[j] < worst:
                k_drop, worst = j, mult[j]
        if k_drop < 0:
            return n_active, changes
        state[active[k_drop]] = 0
        n_active = _drop(T, R, active, sign, mult, n_active, k_drop)
        changes += 1


@njit(cache=True)
def dual_active_set_solve(P, q, jd, jac_rows, jac_cols, l, u, tol, max_changes,
                          x_out, y_out, y_warm):
    """Solve the strictly convex QP by the Goldfarb-Idnani dual method.

    Parameters
    ----------
    P, q, jd, jac_rows, jac_cols, l, u
        The QP, as for :func:`.qpcheck.active_set_solve` (only the upper
        triangle of ``P`` is read; it must be positive definite).
    tol : float
        The optimality test's tolerance (:func:`.qpcheck._kkt_holds`); rows
        are added while violated by more than ``VIOLATION_SHARE`` of it.
    max_changes : int
        Limit on the active set's changes (additions and drops).
    x_out, y_out : ndarray, shapes (n,) and (m + n,)
        Receive the solution, with OSQP's multipliers (``y_i > 0``: upper
        bound of row ``i`` active, ``y_i < 0``: lower).
    y_warm : ndarray, shape (m + n,)
        Multipliers in the same convention whose active inequalities the
        method starts from (:func:`_add_warm_rows`), as a similar QP's
        solution is; zeros for the cold start from ``-P^{-1} q`` on the
        equalities. Only the work depends on it, not the solution.

    Returns
    -------
    int
        :data:`SOLVED` if ``(x_out, y_out)`` passed the optimality test;
        :data:`INFEASIBLE` if a violated row could not be added (the QP's
        rows are inconsistent, up to rounding); :data:`FAILED` if ``P`` is
        not positive definite, the change limit was reached or the result
        failed the test.
    """
    n = q.size
    m = l.size - n
    J, Ps = _dense(P, jd, jac_rows, jac_cols, m, n)
    # P = L L', and H = L^{-T}: T = H' = L^{-1}, row j of T is column j of H
    L = np.zeros((n, n))
    T = np.zeros((n, n))
    if not _inverse_cholesky(Ps, L, T):
        return FAILED

    # the rows' nonzeros (by row) and lengths, for the search for violated rows
    row_start = np.zeros(m + 1, dtype=np.int64)
    row_col = np.empty(m * n, dtype=np.int64)
    row_val = np.empty(m * n)
    row_norm = np.zeros(m)
    k = 0
    for i in range(m):
        for j in range(n):
            if J[i, j] != 0.0:
                row_col[k], row_val[k] = j, J[i, j]
                row_norm[i] += J[i, j] * J[i, j]
                k += 1
        row_start[i + 1] = k
        row_norm[i] = math.sqrt(row_norm[i])
    R = np.zeros((n, n))
    active = np.empty(n, dtype=np.int64)   # the active rows, in order
    sign = np.empty(n)                     # +1: l <= a'p held, -1: a'p <= u
    mult = np.empty(n)                     # their multipliers, >= 0 if inequality
    state = np.zeros(m + n, dtype=np.int64)   # 1 active, 2 implied equality
    normal = np.empty(n)
    nonzero = np.empty(n, dtype=np.int64)   # the normal's nonzero entries
    d = np.empty(n)
    z = np.empty(n)
    r = np.empty(n)

    # the equality rows first, all at once, then the point they fix; an
    # equality the others imply must hold there, else the rows conflict
    implied = np.empty(m + n, dtype=np.int64)
    n_active, n_implied = _add_equalities(J, l, u, T, R, active, sign, state, implied,
                                          normal, nonzero, d, z)
    changes = n_active + n_implied
    if changes > max_changes:
        return FAILED
    x = np.empty(n)
    _active_point(T, R, q, l, u, active, sign, n_active, x, mult, z, r)
    for j in range(n_implied):
        i = implied[j]
        if abs(_row_value(J, x, i) - l[i]) > VIOLATION_SHARE * tol * (1.0 + abs(l[i])):
            return INFEASIBLE
        state[i] = 2
    n_active, warm_changes = _add_warm_rows(J, l, u, y_warm, T, R, active, sign, mult, state,
                                            n_active, x, q, normal, nonzero, d, z, r)
    changes += warm_changes

    while True:
        # the next row to add: the most violated inequality (violation over
        # the row's length)
        pick, pick_sign = -1, 0.0
        worst = 0.0
        for i in range(m + n):
            if state[i] != 0:
                continue
            a = x[i - m] if i >= m else 0.0
            norm = 1.0
            if i < m:
                for k in range(row_start[i], row_start[i + 1]):
                    a += row_val[k] * x[row_col[k]]
                norm = row_norm[i]
                if norm == 0.0:
                    # an empty row: violated, no step can mend it
                    if (l[i] > VIOLATION_SHARE * tol * (1.0 + abs(l[i]))
                            or u[i] < -VIOLATION_SHARE * tol * (1.0 + abs(u[i]))):
                        return INFEASIBLE
                    continue
            if l[i] - a > VIOLATION_SHARE * tol * (1.0 + abs(l[i])):
                v = (l[i] - a) / norm
                if v > worst:
                    worst, pick, pick_sign = v, i, 1.0
            elif a - u[i] > VIOLATION_SHARE * tol * (1.0 + abs(u[i])):
                v = (a - u[i]) / norm
                if v > worst:
                    worst, pick, pick_sign = v, i, -1.0
        if pick < 0:
            break
        _normal(J, pick, pick_sign, normal)
        n_nonzero = _nonzeros(normal, nonzero)
        bound = l[pick] if pick_sign > 0.0 else -u[pick]
        new_mult = 0.0
        while True:            # steps towards adding row ``pick``
            changes += 1
            if changes > max_changes:
                return FAILED
            d_norm = _times_normal(T, normal, nonzero, n_nonzero, d)
            z_norm = 0.0
            for i in range(n):
                z[i] = 0.0
            for j in range(n_active, n):
                z_norm += d[j] * d[j]
                dj = d[j]
                for i in range(n):
                    z[i] += dj * T[j, i]
            for j in range(n_active - 1, -1, -1):
                s = d[j]
                for k in range(j + 1, n_active):
                    s -= R[j, k] * r[k]
                r[j] = s / R[j, j]
            slack = -bound
            for j in range(n):
                slack += normal[j] * x[j]
            # the longest step before an active inequality's multiplier
            # reaches zero (partial), and the one that satisfies the row (full)
            t_partial, k_drop = np.inf, -1
            for j in range(n_active):
                if r[j] > 0.0 and l[active[j]] != u[active[j]]:
                    ratio = max(mult[j], 0.0) / r[j]
                    if ratio < t_partial:
                        t_partial, k_drop = ratio, j
            dependent = z_norm <= DEPENDENT * d_norm
            t_full = np.inf if dependent else max(-slack, 0.0) / z_norm
            t = min(t_partial, t_full)
            if t == np.inf:
                return INFEASIBLE
            if not dependent:
                for i in range(n):
                    x[i] += t * z[i]
            for j in range(n_active):
                mult[j] -= t * r[j]
            new_mult += t
            if t_full <= t_partial:
                # add the row: rotate d's tail into its first entry, then
                # d's head is the new column of R
                for j in range(n - 1, n_active, -1):
                    if d[j] == 0.0:
                        continue
                    h = _norm2(d[j - 1], d[j])
                    c, s = d[j - 1] / h, d[j] / h
                    d[j - 1], d[j] = h, 0.0
                    _rotate(T, j - 1, j, c, s)
                for j in range(n_active + 1):
                    R[j, n_active] = d[j]
                active[n_active], sign[n_active], mult[n_active] = pick, pick_sign, new_mult
                n_active += 1
                state[pick] = 1
                break
            state[active[k_drop]] = 0
            n_active = _drop(T, R, active, sign, mult, n_active, k_drop)

    side = np.zeros(m + n, dtype=np.int64)
    for i in range(m + n):
        y_out[i] = 0.0
        if l[i] == u[i]:
            side[i] = 2
    for j in range(n_active):
        i = active[j]
        y_out[i] = -sign[j] * mult[j]
        if l[i] != u[i]:
            side[i] = -1 if sign[j] > 0.0 else 1
    for j in range(n):
        x_out[j] = x[j]
    if _kkt_holds(Ps, q, J, l, u, side, x_out, y_out, tol):
        return SOLVED
    return FAILED


def load_kernels():
    """Solve ``min (x - 1)^2 / 2, 0 <= x <= 0.5``: this loads the kernel from
    numba's cache (or compiles it on a fresh install) before a replan needs
    it. True if it found x = 0.5."""
    P, q = np.ones((1, 1)), np.array([-1.0])
    jd, idx = np.empty(0), np.empty(0, dtype=np.int64)
    l, u = np.array([0.0]), np.array([0.5])
    x_out, y_out = np.empty(1), np.empty(1)
    status = dual_active_set_solve(P, q, jd, idx, idx, l, u, 1e-9, 10, x_out, y_out,
                                   np.zeros(1))
    return status == SOLVED and abs(x_out[0] - 0.5) < 1e-12
