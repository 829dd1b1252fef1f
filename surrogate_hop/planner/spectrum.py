r"""The SQP's Newton Hessian made positive definite, from a few eigenpairs.

The SQP (:mod:`.sqp`) replaces the augmented Lagrangian Hessian ``A``
(symmetric, ``n = 8 N``: 24 at N = 3) by

.. math::

    B = V \max(|\Lambda|, f) V', \qquad f = \max(f_{rel} \max_j |\lambda_j|, f_{abs}),

every eigenvalue's magnitude floored at ``f``. Only the eigenvalues below
the floor change: on the planner's problems 2.9 of the 24 on average, and
all but 6 of 4,781 Hessians had at least one. So

.. math::

    B = A + \sum_{\lambda_j < f} \bigl(\max(|\lambda_j|, f) - \lambda_j\bigr) v_j v_j'

needs all the eigenvalues but only those few eigenvectors. They are found
the classical way (Golub and Van Loan, *Matrix Computations*, 4th ed.,
8.3.1, 8.3.5 and 8.2.2; LAPACK's ``dsytd2``, ``dsteqr`` and ``dstein``):

1. a Householder reduction ``A = Q T Q'``, ``T`` tridiagonal,
   ``Q = H_0 H_1 ... H_{n-3}``, ``H_k = I - tau_k v_k v_k'``;
2. ``T``'s eigenvalues by the implicit QL method with Wilkinson's shift,
   without the eigenvectors (``O(n^2)`` instead of ``O(n^3)``), on ``T``
   reversed, whose small end is then where QL deflates;
3. for each eigenvalue below the floor, an eigenvector of ``T`` by inverse
   iteration (Gaussian elimination with partial pivoting of ``T - lambda I``),
   orthogonalised against the ones before it so that a cluster of eigenvalues
   gets an orthonormal basis; the eigenvalue is then taken as its Rayleigh
   quotient;
4. the vectors back in ``A``'s coordinates through the reflectors.

At n = 24 this takes about 22 us where numpy's ``eigh`` (LAPACK ``dsyevd``)
and the product ``V max(|Lambda|, f) V'`` took 44 us (``bench/``: on the
Hessians of nine benchmark runs; the two ``B`` agree to 5e-15 relative).

Every eigenvector is checked before it is used: its residual
``||T y - rho y||`` must be at most ``RESIDUAL_TOL`` times the largest
eigenvalue's magnitude. If a check fails, or the QL method needs more than
``max_sweeps`` sweeps for one eigenvalue, the kernel falls back to the whole
eigendecomposition (numpy's ``eigh``), so a hard matrix costs time, never
accuracy.
"""
import math

import numpy as np
from numba import njit

EPS = np.finfo(float).eps
QL_SWEEPS = 60            # QL sweeps allowed per eigenvalue (about 2 on the planner's Hessians)
INVERSE_SWEEPS = 3        # inverse-iteration solves per eigenvector
RESIDUAL_TOL = 1e-10      # ||T y - rho y|| / max|lambda| accepted for an eigenvector

TRIDIAGONAL, FULL = 1, 0  # which path ``floor_spectrum`` took


@njit(cache=True)
def tridiagonalise(A, d, e, V, tau, p):
    """Householder reduction of the symmetric ``A`` to tridiagonal form.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Only its upper triangle is read; it is overwritten.
    d, e : ndarray, shape (n,)
        Receive the diagonal and the superdiagonal (``e[n - 1] = 0``) of
        ``T = Q' A Q``.
    V : ndarray, shape (n, n)
        Row ``k`` receives the entries ``k + 1 ..`` of the reflector ``v_k``
        (zero before ``k + 1``, one at it) of ``H_k = I - tau_k v_k v_k'``,
        ``Q = H_0 ... H_{n-3}``; the rest of the row is not written.
    tau : ndarray, shape (n,)
        Receives ``tau_k`` (0 where column k needed no reflection).
    p : ndarray, shape (n,)
        Workspace.
    """
    n = A.shape[0]
    # The whole trailing block is kept (symmetric: the two products of an
    # entry and its mirror are the same), so that the products below are
    # axpys along rows, and they run over row views from index 0: numba
    # vectorises a loop over range(m), not over range(lo, hi) (its index
    # might be negative there). 6.8 -> 5.0 us at n = 24.
    for i in range(n):
        for j in range(i + 1, n):
            A[j, i] = A[i, j]
    for k in range(n - 2):
        d[k] = A[k, k]
        alpha = A[k, k + 1]
        m = n - k - 1            # the trailing block's order
        tail = A[k, k + 2:]
        s = 0.0
        for i in range(m - 1):
            s += tail[i] * tail[i]
        vk = V[k, k + 1:]
        vk[0] = 1.0
        if s == 0.0:
            tau[k] = 0.0
            e[k] = alpha
            for i in range(1, m):
                vk[i] = 0.0
            continue
        # H_k maps A[k, k+1:] to (beta, 0, ..., 0), beta = -sign(alpha) |x|
        norm = math.sqrt(alpha * alpha + s)
        beta = -norm if alpha >= 0.0 else norm
        t = (beta - alpha) / beta
        tau[k] = t
        scale = 1.0 / (alpha - beta)
        for i in range(m - 1):
            vk[i + 1] = tail[i] * scale
        e[k] = beta
        # the trailing block A22 <- H_k A22 H_k = A22 - v w' - w v', with
        # p = tau A22 v and w = p - (tau p'v / 2) v
        pk = p[k + 1:]
        for i in range(m):
            pk[i] = 0.0
        for j in range(m):
            vj = vk[j]
            row = A[k + 1 + j, k + 1:]
            for i in range(m):
                pk[i] += row[i] * vj
        pv = 0.0
        for i in range(m):
            pk[i] *= t
            pv += pk[i] * vk[i]
        c = 0.5 * t * pv
        for i in range(m):
            pk[i] -= c * vk[i]
        for j in range(m):
            vj, pj = vk[j], pk[j]
            row = A[k + 1 + j, k + 1:]
            for i in range(m):
                row[i] -= vk[i] * pj + pk[i] * vj
    for k in range(max(n - 2, 0), n):
        tau[k] = 0.0
    if n >= 2:
        d[n - 2] = A[n - 2, n - 2]
        e[n - 2] = A[n - 2, n - 1]
    d[n - 1] = A[n - 1, n - 1]
    e[n - 1] = 0.0


@njit(cache=True)
def tridiagonal_eigenvalues(d, e, max_sweeps):
    """Eigenvalues of the symmetric tridiagonal ``(d, e)`` by the implicit QL
    method with Wilkinson's shift, into ``d`` (unsorted); ``e`` (the
    superdiagonal, ``e[n - 1] = 0``) is destroyed. False if an eigenvalue
    needed more than ``max_sweeps`` sweeps."""
    n = d.size
    for l in range(n):
        sweeps = 0
        while True:
            # the first negligible superdiagonal entry at or after l
            m = l
            while m < n - 1:
                if abs(e[m]) <= EPS * (abs(d[m]) + abs(d[m + 1])):
                    break
                m += 1
            if m == l:
                break
            sweeps += 1
            if sweeps > max_sweeps:
                return False
            # Wilkinson's shift from the leading 2 x 2 block, then the chase
            # of the bulge from m up to l by plane rotations
            g = (d[l + 1] - d[l]) / (2.0 * e[l])
            r = math.sqrt(g * g + 1.0)
            g = d[m] - d[l] + e[l] / (g + (r if g >= 0.0 else -r))
            s, c, p = 1.0, 1.0, 0.0
            split = False
            for i in range(m - 1, l - 1, -1):
                f = s * e[i]
                b = c * e[i]
                r = math.sqrt(f * f + g * g)
                e[i + 1] = r
                if r == 0.0:
                    # the matrix splits: start again on the shorter block
                    d[i + 1] -= p
                    e[m] = 0.0
                    split = True
                    break
                s = f / r
                c = g / r
                g = d[i + 1] - p
                r = (d[i] - g) * s + 2.0 * c * b
                p = s * r
                d[i + 1] = g + p
                g = c * r - b
            if split:
                continue
            d[l] -= p
            e[l] = g
            e[m] = 0.0
    return True


@njit(cache=True)
def tridiagonal_eigenvector(d, e, shift, tiny, Y, k, diag, upper, upper2, mult, swapped):
    """An eigenvector of the tridiagonal ``(d, e)`` for the eigenvalue
    nearest ``shift``, by inverse iteration, into row ``k`` of ``Y`` (unit
    length, orthogonal to rows ``0 .. k-1``, which must be orthonormal).

    ``tiny`` replaces a zero pivot of ``T - shift I``. The other arguments
    are workspaces of length n (``swapped`` boolean). Returns the vector's
    Rayleigh quotient ``y' T y``.
    """
    n = d.size
    # T - shift I = P L U, U with two superdiagonals (LAPACK dgttrf)
    for i in range(n):
        diag[i] = d[i] - shift
        upper[i] = e[i]
        upper2[i] = 0.0
    for i in range(n - 1):
        if abs(diag[i]) >= abs(e[i]):
            if diag[i] == 0.0:
                diag[i] = tiny
            mult[i] = e[i] / diag[i]
            diag[i + 1] -= mult[i] * upper[i]
            swapped[i] = False
        else:
            mult[i] = diag[i] / e[i]
            diag[i] = e[i]
            t = diag[i + 1]
            diag[i + 1] = upper[i] - mult[i] * t
            upper[i] = t
            if i < n - 2:
                upper2[i] = upper[i + 1]
                upper[i + 1] = -mult[i] * upper2[i]
            swapped[i] = True
    for i in range(n):
        if abs(diag[i]) < tiny:
            diag[i] = tiny if diag[i] >= 0.0 else -tiny
    # a start with every component nonzero and no simple pattern
    y = Y[k]
    for i in range(n):
        y[i] = 1.0 + 0.1 * ((7 * i + 3 * k) % 11)
    for _ in range(INVERSE_SWEEPS):
        for i in range(n - 1):
            if swapped[i]:
                t = y[i]
                y[i] = y[i + 1]
                y[i + 1] = t - mult[i] * y[i + 1]
            else:
                y[i + 1] -= mult[i] * y[i]
        for i in range(n - 1, -1, -1):
            s = y[i]
            if i + 1 < n:
                s -= upper[i] * y[i + 1]
            if i + 2 < n:
                s -= upper2[i] * y[i + 2]
            y[i] = s / diag[i]
        for j in range(k):
            s = 0.0
            for i in range(n):
                s += Y[j, i] * y[i]
            for i in range(n):
                y[i] -= s * Y[j, i]
        s = 0.0
        for i in range(n):
            s += y[i] * y[i]
        s = 1.0 / math.sqrt(s)
        for i in range(n):
            y[i] *= s
    rq = 0.0
    for i in range(n):
        ty = d[i] * y[i]
        if i > 0:
            ty += e[i - 1] * y[i - 1]
        if i < n - 1:
            ty += e[i] * y[i + 1]
        rq += y[i] * ty
    return rq


@njit(cache=True)
def _residual(d, e, y, rq):
    """``||T y - rq y||_2`` for the tridiagonal ``(d, e)``."""
    n = d.size
    s = 0.0
    for i in range(n):
        r = (d[i] - rq) * y[i]
        if i > 0:
            r += e[i - 1] * y[i - 1]
        if i < n - 1:
            r += e[i] * y[i + 1]
        s += r * r
    return math.sqrt(s)


@njit(cache=True)
def _symmetric_from_upper(src, dst):
    """``dst`` symmetric with ``src``'s upper triangle."""
    n = src.shape[0]
    for i in range(n):
        for j in range(i, n):
            dst[i, j] = dst[j, i] = src[i, j]


@njit(cache=True)
def _floor_full(A, floor_rel, floor_abs, B):
    """``floor_spectrum`` by the whole eigendecomposition (upper triangle of A)."""
    n = A.shape[0]
    S = np.empty((n, n))
    _symmetric_from_upper(A, S)
    lam, V = np.linalg.eigh(S)
    floor = max(floor_rel * max(abs(lam[0]), abs(lam[n - 1])), floor_abs)
    lam_min = lam[0]
    for i in range(n):
        lam[i] = max(abs(lam[i]), floor)
    _symmetric_from_upper((V * lam) @ V.T, B)
    return lam_min, floor


@njit(cache=True)
def floor_spectrum_with(A, floor_rel, floor_abs, B, max_sweeps):
    """:func:`floor_spectrum` with the QL sweep limit given (a limit of 0
    forces the fallback, for tests); also returns the path taken."""
    n = A.shape[0]
    W = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            W[i, j] = A[i, j]
    d, e, tau, p = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    V = np.empty((n, n))
    tridiagonalise(W, d, e, V, tau, p)
    # The reduction leaves T graded, large at the top and small at the
    # bottom (on the planner's Hessians, every one); QL deflates from the
    # top and converges faster from the small end, so it runs on T
    # reversed (Golub and Van Loan 8.3.6; LAPACK's dsteqr chooses so
    # too): 13 us -> 9 us at n = 24. The eigenvalues are the same.
    lam, e_work = d[::-1].copy(), np.empty(n)
    for i in range(n - 1):
        e_work[i] = e[n - 2 - i]
    e_work[n - 1] = 0.0
    if not tridiagonal_eigenvalues(lam, e_work, max_sweeps):
        lam_min, floor = _floor_full(A, floor_rel, floor_abs, B)
        return lam_min, floor, FULL
    lam.sort()
    scale = max(abs(lam[0]), abs(lam[n - 1]))
    floor = max(floor_rel * scale, floor_abs)
    for i in range(n):
        for j in range(i, n):
            B[i, j] = A[i, j]
    Y = np.empty((n, n))
    diag, upper, upper2, mult = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    swapped = np.empty(n, dtype=np.bool_)
    v = np.empty(n)
    tiny = EPS * max(scale, floor_abs)
    k = 0
    while k < n and lam[k] < floor:
        rq = tridiagonal_eigenvector(d, e, lam[k], tiny, Y, k, diag, upper, upper2, mult,
                                     swapped)
        if not _residual(d, e, Y[k], rq) <= RESIDUAL_TOL * max(scale, floor_abs):
            lam_min, floor = _floor_full(A, floor_rel, floor_abs, B)
            return lam_min, floor, FULL
        # v = Q y = H_0 (H_1 (... H_{n-3} y))
        for i in range(n):
            v[i] = Y[k, i]
        # (over row views from index 0, so that the axpys vectorise: see
        # tridiagonalise)
        for r in range(n - 3, -1, -1):
            if tau[r] == 0.0:
                continue
            vr, tv = V[r, r + 1:], v[r + 1:]
            s = 0.0
            for i in range(n - r - 1):
                s += vr[i] * tv[i]
            s *= tau[r]
            for i in range(n - r - 1):
                tv[i] -= s * vr[i]
        coef = max(abs(rq), floor) - rq
        for i in range(n):
            ci = coef * v[i]
            Bi, vi = B[i, i:], v[i:]
            for j in range(n - i):
                Bi[j] += ci * vi[j]
        k += 1
    _symmetric_from_upper(B, B)
    return lam[0], floor, TRIDIAGONAL


@njit(cache=True)
def floor_spectrum(A, floor_rel, floor_abs, B):
    """``B = V max(|Lambda|, floor) V'`` for the symmetric ``A = V Lambda V'``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Symmetric; only its upper triangle is read.
    floor_rel, floor_abs : float
        The floor is ``max(floor_rel max|lambda|, floor_abs)``.
    B : ndarray, shape (n, n)
        Receives the result, exactly symmetric.

    Returns
    -------
    lam_min, floor : float
        ``A``'s least eigenvalue and the floor used.
    """
    lam_min, floor, _ = floor_spectrum_with(A, floor_rel, floor_abs, B, QL_SWEEPS)
    return lam_min, floor
