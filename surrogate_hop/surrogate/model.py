"""The piecewise-polynomial stance surrogate: numba evaluation and the file format.

Only the stance is approximated; descent and ascent stay exact (docs/model.md,
"Structure worth exploiting"). A row Q = (xd, y_rel, theta, Pb, Pt) is
mapped to the sampling coordinates

    s = (xd, v_td, theta, Pb, Pt),   v_td = sqrt(2 (y_rel - cos theta)),

in which the stance quantities are smooth: the square-root corner of the
descent at v_td -> 0 stays in the exact change of coordinates. Four stance
targets are polynomials in s, piecewise on a tensor grid of cells:

    T = (q_to, xd_to, yd_to, delta)   takeoff leg angle, takeoff velocity,
                                      peak compression delta = 1 - l_min,

and the step outputs are composed from them in closed form:

    dx         = xd v_td + sin(theta) - sin(q_to) + xd_to yd_to
    xd_next    = xd_to
    y_rel_next = xd^2/2 + y_rel + (Pt - Pb) delta - xd_to^2/2
    E          = (Pb + Pt) delta + beta delta^2

``y_rel_next`` uses the exact apex energy balance (the apex energy
xd^2/2 + y changes by (Pt - Pb) delta) instead of cos(q_to) + yd_to^2/2:
it needs only the two most accurate targets, which makes it about three
times more accurate. The validity margins are

    G = (xd_to - m_x, yd_to - m_y, ld_to - m_l),
    ld_to = -xd_to sin(q_to) + yd_to cos(q_to)    (leg extension rate at takeoff),

whose zero sets are the failure boundaries fell_backward, no_apex and
no_takeoff (grazing takeoff).

Neighbouring cells are blended by a partition of unity: along each input the
weight of a cell falls from 1 to 0 across a band of half-width ``blend`` about
each interior face with the C^1 smoothstep 3r^2 - 2r^3, and the tensor
product of the 1D weights sums to one. The surrogate and its Jacobian are
therefore continuous across faces (C^1); both cells of a band were fitted on
samples covering it. The second derivatives (the planner's Newton Hessian,
:func:`sampling_hessians_kernel`) are analytic too, and jump at the edges of
the bands, where the smoothstep's second derivative does.

Kernels are ``@njit(cache=True)``, write into preallocated outputs and do no
validation; :class:`Surrogate` is the checking Python API over them.
"""
import json
import os
from dataclasses import dataclass
from importlib import resources

import numpy as np
from numba import njit, prange

from .. import checks, files
from .. import dataset as _dataset
from .. import exact
from ..errors import SurrogateHopError

FORMAT = "surrogate-hop-surrogate"    # root attribute "format" of every surrogate file
FORMAT_VERSION = 1                    # bumped on any incompatible change of the layout
INPUT_COLUMNS = exact.INPUT_COLUMNS
OUTPUT_COLUMNS = ("dx", "xd_next", "y_rel_next", "E")
SAMPLING_COLUMNS = ("xd", "v_td", "theta", "Pb", "Pt")
TARGET_COLUMNS = ("q_takeoff", "xd_takeoff", "yd_takeoff", "delta")
MARGIN_COLUMNS = ("xd_takeoff", "yd_takeoff", "ld_takeoff")
N_IN, N_OUT, N_TARGET, N_MARGIN = 5, 4, 4, 3
DEFAULT_RESOURCE = "default_surrogate.h5"   # in surrogate_hop/data
MAX_DEGREE = 8          # highest polynomial degree a surrogate file may hold
V_FLOOR = 0.01          # below this touchdown speed (half the sampled minimum) v_td
                        # continues linearly in the drop y_rel - cos(theta), so the
                        # surrogate stays finite and C^1 where sqrt has its corner
PARALLEL_MIN_ROWS = 2048    # batches at least this long run on all cores ...
CHUNK = 256                 # ... in chunks of this many rows
DOMAIN_TOLERANCE = 1e-9     # relative slack of in_domain at the box faces (rounding
                            # of y_rel <-> v_td near v_td = 0.02 is ~1e-13)
FASTMATH = {"reassoc", "contract"}  # lets the dot products vectorise; no nnan/ninf:
                                    # NaN inputs must give NaN outputs

# Layout of the float parameter vector passed to the kernels.
P_BETA, P_MX, P_MY, P_ML, P_VFLOOR = 0, 1, 2, 3, 4
N_FPAR = 5


# ---------------------------------------------------------------------------
# Kernels

@njit(cache=True, inline="always")
def _tables(itab, geom):
    """The kernels' tables unpacked (:func:`evaluate_kernel`, Parameters):
    parent, var, ncell, strides, n_dterms, edges, blend, center, half."""
    return (itab[0], itab[1], itab[2, 0:5], itab[2, 5:10], itab[2, 10],
            geom[0], geom[1], geom[2], geom[3])


@njit(cache=True, inline="always")
def _local_coordinates(comb, cnt, idx, s, strides, center, half, bsel, ih, z):
    """The flat index of cell number ``comb`` of those that s blends (bit j
    of ``comb`` picks one of coordinate j's two cells, where it has two);
    per coordinate, which one (``bsel``), 1 / its half-width (``ih``) and
    s in its local coordinates (``z``)."""
    code = comb
    cell = 0
    for j in range(5):
        b = 0
        if cnt[j] == 2:
            b = code & 1
            code >>= 1
        bsel[j] = b
        kj = idx[j, b]
        cell += strides[j] * kj
        ih[j] = 1.0 / half[j, kj]
        z[j] = (s[j] - center[j, kj]) * ih[j]
    return cell


@njit(cache=True, inline="always")
def _cell_values(A, cell, z, parent, var, m, val, W, T):
    """The monomials ``m`` of z and the cell's four target polynomials
    (rows 0..3 of its coefficient block) at z, into ``val``, and ``W`` times
    them added to ``T``: contiguous dot products over shared monomials,
    which vectorise."""
    m[0] = 1.0
    for i in range(1, m.size):
        m[i] = m[parent[i]] * z[var[i]]
    for t in range(N_TARGET):
        acc = 0.0
        for i in range(m.size):
            acc += A[cell, t, i] * m[i]
        val[t] = acc
        T[t] += W * acc


@njit(cache=True, inline="always")
def _cell_gradients(A, cell, m, n_dterms, grad):
    """d target_t / d z_j of the cell's polynomials (rows 4 + 5 t + j, on
    the monomials of degree < d), into ``grad[t, j]``."""
    for t in range(N_TARGET):
        for j in range(5):
            r = N_TARGET + 5 * t + j
            acc = 0.0
            for i in range(n_dterms):
                acc += A[cell, r, i] * m[i]
            grad[t, j] = acc


@njit(cache=True, inline="always")
def _cell_weights(s, ncell, edges, blend, cnt, idx, w, dw, d2w):
    """The cells that a point s of sampling coordinates blends, per coordinate.

    Along coordinate j, ``cnt[j]`` (1 or 2) cells ``idx[j, :cnt[j]]`` with
    partition-of-unity weights ``w[j]`` and their first and second
    derivatives in s_j, ``dw[j]``, ``d2w[j]``: 1 inside a cell; across the
    band of half-width h about a face, 1 - t and t with the smoothstep
    t = 3r^2 - 2r^3 of r = (s_j - (face - h)) / 2h. Returns the number of
    cells blended, the product of the counts.
    """
    ncomb = 1
    for j in range(5):
        K = ncell[j]
        x = s[j]
        k = 0
        while k < K - 1 and x >= edges[j, k + 1]:
            k += 1
        cnt[j] = 1
        idx[j, 0] = k
        w[j, 0] = 1.0
        dw[j, 0] = 0.0
        d2w[j, 0] = 0.0
        lo_cell = -1
        r = 0.0
        h = blend[j, k + 1]
        if k < K - 1 and h > 0.0 and x > edges[j, k + 1] - h:
            lo_cell = k
            r = (x - (edges[j, k + 1] - h)) / (2.0 * h)
        else:
            h = blend[j, k]
            if k > 0 and h > 0.0 and x < edges[j, k] + h:
                lo_cell = k - 1
                r = (x - (edges[j, k] - h)) / (2.0 * h)
        if lo_cell >= 0:
            t = r * r * (3.0 - 2.0 * r)
            dt = 6.0 * r * (1.0 - r) / (2.0 * h)
            d2t = (6.0 - 12.0 * r) / (4.0 * h * h)
            cnt[j] = 2
            idx[j, 0] = lo_cell
            idx[j, 1] = lo_cell + 1
            w[j, 0] = 1.0 - t
            w[j, 1] = t
            dw[j, 0] = -dt
            dw[j, 1] = dt
            d2w[j, 0] = -d2t
            d2w[j, 1] = d2t
        ncomb *= cnt[j]
    return ncomb


@njit(cache=True, fastmath=FASTMATH)
def evaluate_kernel(Q, Y, J, G, JG, A, itab, geom, fpar, want_jac, sampling):
    """Surrogate outputs, margins and (with ``want_jac``) Jacobians of rows Q.

    One function with the row loop inside: the per-row work is a few hundred
    flops, so passing arrays to a per-row function (reference counts, array
    structs) would cost as much as the polynomials.

    Parameters
    ----------
    Q : ndarray, shape (n, 5)
        Rows (xd, y_rel, theta, Pb, Pt), or with ``sampling`` the sampling
        coordinates (xd, v_td, theta, Pb, Pt); J and JG are then d/dS.
    Y, J, G, JG : ndarray, shapes (n, 4), (n, 4, 5), (n, 3), (n, 3, 5)
        Outputs; J and JG are written only with ``want_jac``.
    A : ndarray, shape (n_cells, 24, n_terms)
        Per cell: rows 0..3 the coefficients of the four targets on the
        monomials of the local coordinates z = (s - center) / half; row
        4 + 5 t + j those of d target_t / d z_j on the first itab[2, 10]
        monomials (the ones of degree < d; zero beyond).
    itab : ndarray of int64, shape (3, max(n_terms, 11))
        Row 0 ``parent``, row 1 ``var``: monomial i is monomial parent[i]
        times z[var[i]] (i >= 1; term 0 is 1). Row 2: ncell (5 entries,
        cells along each coordinate), strides (5; flat cell index = sum_j
        strides[j] k_j, C order), the number of monomials of degree < d.
    geom : ndarray, shape (4, 5, k_max + 1)
        Per coordinate: the cell faces ``edges``; the half-width ``blend`` of
        the partition-of-unity band about each face (0 at the outer faces);
        the ``center`` and ``half`` width of every cell.
    fpar : ndarray, shape (N_FPAR,)
        beta, margins (m_x, m_y, m_l), V_FLOOR.
    want_jac, sampling : bool

    Notes
    -----
    The tables are packed into few arguments because numba's dispatch costs
    about 0.1 us per array argument, which the planner pays on every call.
    """
    # scratch, once per call: monomials, sampling coordinates, 1D cells and
    # weights, targets and their gradients, composed Jacobians in s
    m = np.empty(A.shape[2])
    s = np.empty(5)
    cnt = np.empty(5, dtype=np.int64)
    idx = np.empty((5, 2), dtype=np.int64)
    w = np.empty((5, 2))
    dw = np.empty((5, 2))
    d2w = np.empty((5, 2))
    T = np.empty(N_TARGET)
    dT = np.empty((N_TARGET, 5))
    z = np.empty(5)
    ih = np.empty(5)
    bsel = np.empty(5, dtype=np.int64)
    dW = np.empty(5)
    val = np.empty(N_TARGET)
    gA = np.empty((N_TARGET, 5))
    Ys = np.empty((4, 5))
    Gs = np.empty((3, 5))
    parent, var, ncell, strides, n_dterms, edges, blend, center, half = _tables(itab, geom)
    for row in range(Q.shape[0]):
        xd = Q[row, 0]
        th = Q[row, 2]
        Pb = Q[row, 3]
        Pt = Q[row, 4]
        cth = np.cos(th)
        sth = np.sin(th)
        if sampling:
            v = Q[row, 1]
            y_rel = cth + 0.5 * v * v
            dv_ddrop = 0.0
        else:
            y_rel = Q[row, 1]
            drop = y_rel - cth
            vf = fpar[P_VFLOOR]
            if drop >= 0.5 * vf * vf:
                v = np.sqrt(2.0 * drop)
                dv_ddrop = 1.0 / v
            else:
                v = vf + (drop - 0.5 * vf * vf) / vf
                dv_ddrop = 1.0 / vf
        s[0] = xd
        s[1] = v
        s[2] = th
        s[3] = Pb
        s[4] = Pt

        ncomb = _cell_weights(s, ncell, edges, blend, cnt, idx, w, dw, d2w)

        for t in range(N_TARGET):
            T[t] = 0.0
            for j in range(5):
                dT[t, j] = 0.0
        for comb in range(ncomb):
            cell = _local_coordinates(comb, cnt, idx, s, strides, center, half, bsel, ih, z)
            W = 1.0
            for j in range(5):
                dW[j] = dw[j, bsel[j]]      # d w_j / d s_j for now; products below
                W *= w[j, bsel[j]]
            # the cell's polynomials and their gradients in s
            _cell_values(A, cell, z, parent, var, m, val, W, T)
            if not want_jac:
                continue
            for j in range(5):
                pw = dW[j]
                if pw != 0.0:   # d(prod_i w_i)/ds_j: only a blended coordinate has one
                    for i in range(5):
                        if i != j:
                            pw *= w[i, bsel[i]]
                    for t in range(N_TARGET):
                        dT[t, j] += pw * val[t]
            if W != 0.0:
                _cell_gradients(A, cell, m, n_dterms, gA)
                for t in range(N_TARGET):
                    for j in range(5):
                        dT[t, j] += W * gA[t, j] * ih[j]

        # Compose the step outputs (exact descent and ascent, energy balance)
        q_to = T[0]
        xt = T[1]
        yt = T[2]
        de = T[3]
        beta = fpar[P_BETA]
        cq = np.cos(q_to)
        sq = np.sin(q_to)
        Y[row, 0] = xd * v + sth - sq + xt * yt
        Y[row, 1] = xt
        Y[row, 2] = 0.5 * xd * xd + y_rel + (Pt - Pb) * de - 0.5 * xt * xt
        Y[row, 3] = (Pb + Pt) * de + beta * de * de
        ld = -xt * sq + yt * cq
        G[row, 0] = xt - fpar[P_MX]
        G[row, 1] = yt - fpar[P_MY]
        G[row, 2] = ld - fpar[P_ML]
        if not want_jac:
            continue
        # d/ds of the outputs and margins, then the chain rule to the Q columns:
        # ds1/dy_rel = dv/ddrop, ds1/dtheta = sin(theta) dv/ddrop, the rest identity.
        for j in range(5):
            dq = dT[0, j]
            dxt = dT[1, j]
            dyt = dT[2, j]
            dde = dT[3, j]
            Ys[0, j] = -cq * dq + yt * dxt + xt * dyt
            Ys[1, j] = dxt
            Ys[2, j] = (Pt - Pb) * dde - xt * dxt
            Ys[3, j] = (Pb + Pt + 2.0 * beta * de) * dde
            Gs[0, j] = dxt
            Gs[1, j] = dyt
            Gs[2, j] = -dxt * sq + dyt * cq - (xt * cq + yt * sq) * dq
        Ys[0, 0] += v
        Ys[0, 1] += xd
        Ys[0, 2] += cth
        Ys[2, 0] += xd
        Ys[2, 3] -= de
        Ys[2, 4] += de
        Ys[3, 3] += de
        Ys[3, 4] += de
        if sampling:   # y_rel = cos(theta) + v^2/2 in the energy balance
            Ys[2, 1] += v
            Ys[2, 2] -= sth
            for r in range(4):
                for j in range(5):
                    J[row, r, j] = Ys[r, j]
            for r in range(3):
                for j in range(5):
                    JG[row, r, j] = Gs[r, j]
            continue
        for r in range(4):
            J[row, r, 0] = Ys[r, 0]
            J[row, r, 1] = Ys[r, 1] * dv_ddrop
            J[row, r, 2] = Ys[r, 2] + Ys[r, 1] * sth * dv_ddrop
            J[row, r, 3] = Ys[r, 3]
            J[row, r, 4] = Ys[r, 4]
        J[row, 2, 1] += 1.0   # the explicit y_rel of the energy balance
        for r in range(3):
            JG[row, r, 0] = Gs[r, 0]
            JG[row, r, 1] = Gs[r, 1] * dv_ddrop
            JG[row, r, 2] = Gs[r, 2] + Gs[r, 1] * sth * dv_ddrop
            JG[row, r, 3] = Gs[r, 3]
            JG[row, r, 4] = Gs[r, 4]


@njit(cache=True, parallel=True)
def evaluate_kernel_parallel(Q, Y, J, G, JG, A, itab, geom, fpar, want_jac, sampling):
    """:func:`evaluate_kernel` over chunks of CHUNK rows in parallel (large batches)."""
    n = Q.shape[0]
    n_chunks = (n + CHUNK - 1) // CHUNK
    for c in prange(n_chunks):
        a = c * CHUNK
        b = min(n, a + CHUNK)
        evaluate_kernel(Q[a:b], Y[a:b], J[a:b], G[a:b], JG[a:b], A, itab, geom, fpar,
                        want_jac, sampling)


@njit(cache=True, fastmath=FASTMATH)
def sampling_hessians_kernel(S, HY, HG, A, A2, itab, geom, fpar):
    """Second derivatives in the sampling coordinates S of the step outputs
    and the margins, into HY (n, 4, 5, 5) and HG (n, 3, 5, 5); analytic.

    Per blended cell, the product rule on W P (W the cells' weight product,
    P a target's polynomial): d2(W P) = P d2W + dW dP' + dP dW' + W d2P;
    then the chain rule through the closed-form outputs of the module
    docstring. A2 (n_cells, 15 N_TARGET, n_d2terms): per cell, row 15 t + p
    the coefficients of d2 target_t / dz_j dz_k on the monomials of degree
    < d - 1, p enumerating the pairs j <= k in order. The other tables are
    :func:`evaluate_kernel`'s.
    """
    m = np.empty(A.shape[2])
    s = np.empty(5)
    cnt = np.empty(5, dtype=np.int64)
    idx = np.empty((5, 2), dtype=np.int64)
    bsel = np.empty(5, dtype=np.int64)
    w = np.empty((5, 2))
    dw = np.empty((5, 2))
    d2w = np.empty((5, 2))
    z = np.empty(5)
    ih = np.empty(5)
    wj = np.empty(5)     # the chosen cells' weights, derivatives, second derivatives
    dwj = np.empty(5)
    d2wj = np.empty(5)
    gW = np.empty(5)     # d W / d s
    HW = np.empty((5, 5))
    val = np.empty(N_TARGET)
    gP = np.empty((N_TARGET, 5))
    T = np.empty(N_TARGET)
    dT = np.empty((N_TARGET, 5))
    HT = np.empty((N_TARGET, 5, 5))
    n_d2terms = A2.shape[2]
    parent, var, ncell, strides, n_dterms, edges, blend, center, half = _tables(itab, geom)
    beta = fpar[P_BETA]
    for row in range(S.shape[0]):
        xd = S[row, 0]
        v = S[row, 1]
        th = S[row, 2]
        Pb = S[row, 3]
        Pt = S[row, 4]
        for j in range(5):
            s[j] = S[row, j]
        ncomb = _cell_weights(s, ncell, edges, blend, cnt, idx, w, dw, d2w)
        T[:] = 0.0
        dT[:] = 0.0
        HT[:] = 0.0
        for comb in range(ncomb):
            cell = _local_coordinates(comb, cnt, idx, s, strides, center, half, bsel, ih, z)
            for j in range(5):
                wj[j] = w[j, bsel[j]]
                dwj[j] = dw[j, bsel[j]]
                d2wj[j] = d2w[j, bsel[j]]
            # W and its derivatives: products of the 1D weights, one factor
            # differentiated (or two)
            W = 1.0
            for j in range(5):
                W *= wj[j]
            for j in range(5):
                g = dwj[j]
                hjj = d2wj[j]
                for i in range(5):
                    if i != j:
                        g *= wj[i]
                        hjj *= wj[i]
                gW[j] = g
                HW[j, j] = hjj
                for k in range(j + 1, 5):
                    hjk = dwj[j] * dwj[k]
                    for i in range(5):
                        if i != j and i != k:
                            hjk *= wj[i]
                    HW[j, k] = hjk
                    HW[k, j] = hjk
            _cell_values(A, cell, z, parent, var, m, val, W, T)
            _cell_gradients(A, cell, m, n_dterms, gP)
            for t in range(N_TARGET):
                for j in range(5):
                    gP[t, j] *= ih[j]     # in s
            for t in range(N_TARGET):
                for j in range(5):
                    dT[t, j] += gW[j] * val[t] + W * gP[t, j]
                p = 0
                for j in range(5):
                    for k in range(j, 5):
                        acc = 0.0
                        for i in range(n_d2terms):
                            acc += A2[cell, 15 * t + p, i] * m[i]
                        p += 1
                        hv = (HW[j, k] * val[t] + gW[j] * gP[t, k] + gW[k] * gP[t, j]
                              + W * acc * ih[j] * ih[k])
                        HT[t, j, k] += hv
        for t in range(N_TARGET):
            for j in range(5):
                for k in range(j + 1, 5):
                    HT[t, k, j] = HT[t, j, k]

        # the chain rule through the outputs (module docstring):
        # dx = xd v + sin(theta) - sin(q_to) + xd_to yd_to, xd_next = xd_to,
        # y_rel_next = xd^2/2 + cos(theta) + v^2/2 + (Pt - Pb) delta - xd_to^2/2,
        # E = (Pb + Pt) delta + beta delta^2, and the margins of xd_to, yd_to
        # and ld_to = -xd_to sin(q_to) + yd_to cos(q_to)
        xt = T[1]
        yt = T[2]
        de = T[3]
        cq = np.cos(T[0])
        sq = np.sin(T[0])
        cf = Pb + Pt + 2.0 * beta * de
        for j in range(5):
            gq, gx, gy, gd = dT[0, j], dT[1, j], dT[2, j], dT[3, j]
            for k in range(5):
                hq, hx, hy, hd = HT[0, j, k], HT[1, j, k], HT[2, j, k], HT[3, j, k]
                kq, kx, ky, kd = dT[0, k], dT[1, k], dT[2, k], dT[3, k]
                HY[row, 0, j, k] = (-cq * hq + sq * gq * kq + xt * hy + yt * hx
                                    + gx * ky + gy * kx)
                HY[row, 1, j, k] = hx
                HY[row, 2, j, k] = (Pt - Pb) * hd - xt * hx - gx * kx
                HY[row, 3, j, k] = cf * hd + 2.0 * beta * gd * kd
                HG[row, 0, j, k] = hx
                HG[row, 1, j, k] = hy
                HG[row, 2, j, k] = (-sq * hx + cq * hy - (xt * cq + yt * sq) * hq
                                    + (xt * sq - yt * cq) * gq * kq
                                    - cq * (gq * kx + gx * kq) - sq * (gq * ky + gy * kq))
        # the explicit terms: d2(xd v), d2 sin(theta), and the forces' products
        HY[row, 0, 0, 1] += 1.0
        HY[row, 0, 1, 0] += 1.0
        HY[row, 0, 2, 2] -= np.sin(th)
        HY[row, 2, 0, 0] += 1.0
        HY[row, 2, 1, 1] += 1.0
        HY[row, 2, 2, 2] -= np.cos(th)
        for k in range(5):
            gd = dT[3, k]
            HY[row, 2, 4, k] += gd
            HY[row, 2, k, 4] += gd
            HY[row, 2, 3, k] -= gd
            HY[row, 2, k, 3] -= gd
            HY[row, 3, 3, k] += gd
            HY[row, 3, k, 3] += gd
            HY[row, 3, 4, k] += gd
            HY[row, 3, k, 4] += gd


# ---------------------------------------------------------------------------
# Domain

@dataclass(frozen=True, eq=False, repr=False)
class Box(_dataset.Box):
    """The sampled input box, in sampling coordinates (xd, v_td, theta, Pb, Pt).

    The dataset's box (``low``, ``high``, ``contains``, ``sampling_coordinates``)
    plus what the planner needs. ``v_td = sqrt(2 (y_rel - cos theta))`` is the
    touchdown vertical speed; theta is in radians. In the Q columns the box is
    not a box: the bounds on y_rel depend on theta (:meth:`y_rel_bounds`).
    """

    def y_rel_bounds(self, theta):
        """Bounds (low, high) on the apex height above the contact for leg angle
        theta: y_rel = cos(theta) + v_td^2 / 2 with v_td in the box's range."""
        c = np.cos(theta)
        return c + 0.5 * self.low[1] ** 2, c + 0.5 * self.high[1] ** 2

    def q_bounds(self):
        """Bounds on (xd, y_rel, theta, Pb, Pt) that hold over the whole box
        (y_rel over every theta of the box): necessary, not sufficient."""
        lo, hi = self.low.copy(), self.high.copy()
        lo[1] = np.cos(self.high[2]) + 0.5 * self.low[1] ** 2
        hi[1] = np.cos(self.low[2]) + 0.5 * self.high[1] ** 2
        return lo, hi

    def from_sampling(self, S):
        """Q rows (xd, y_rel, theta, Pb, Pt) of sampling coordinates S."""
        return _dataset.sampling_to_inputs(S)

    def to_dict(self):
        return {"low": self.low.tolist(), "high": self.high.tolist(),
                "columns": list(self.names)}

    def __getitem__(self, key):   # dict-style access: domain["low"]
        if key not in ("low", "high"):
            raise KeyError(key)
        return getattr(self, key)


# ---------------------------------------------------------------------------
# The surrogate

def _monomial_tables(exponents):
    """parent/var tables so that monomial i = monomial parent[i] * z[var[i]], and
    the index of every exponent row (the order must be graded: each term's
    parents come before it, as sklearn's PolynomialFeatures writes them)."""
    index = {tuple(e): i for i, e in enumerate(exponents)}
    parent = np.zeros(len(exponents), dtype=np.int64)
    var = np.zeros(len(exponents), dtype=np.int64)
    for i, e in enumerate(exponents):
        if i == 0:
            if any(e):
                raise SurrogateHopError("corrupt surrogate: the first monomial must be the constant")
            continue
        j = int(np.flatnonzero(e)[0])
        p = list(e)
        p[j] -= 1
        pi = index.get(tuple(p))
        if pi is None or pi >= i:
            raise SurrogateHopError("corrupt surrogate: the monomials are not in graded order")
        parent[i], var[i] = pi, j
    return parent, var, index


class Surrogate:
    """Piecewise-polynomial surrogate of the flat-contact step map.

    Build one with :func:`load` (a file) or the fitting functions of
    ``surrogate_hop.surrogate``; the constructor takes the raw arrays.

    Parameters
    ----------
    coefficients : ndarray, shape (n_cells, 4, n_terms)
        Per cell, the coefficients of the targets TARGET_COLUMNS on the
        monomials ``exponents`` of the cell's local coordinates.
    exponents : ndarray of int, shape (n_terms, 5)
        Graded (constant first, then degree 1, ...).
    edges : sequence of 5 increasing arrays
        Cell faces along each sampling coordinate; the outer faces are the
        domain box.
    blend : sequence of 5 arrays
        Half-width of the blending band about every face along each input,
        shaped like ``edges`` (0: hard faces; the outer faces are ignored).
    beta : float
        Leg gain of the data (enters E).
    margins : array_like, shape (3,)
        (m_x, m_y, m_l) of the margin constraints G >= 0.
    metrics, validity, attrs : dict
        Held-out error table, validity-model statistics, the dataset's
        attributes; stored in the file, not used in evaluation.
    """

    def __init__(self, coefficients, exponents, edges, blend, beta, margins,
                 metrics=None, validity=None, attrs=None, path=None):
        # Finite numbers everywhere: a NaN coefficient would make every
        # prediction of its cell NaN, which the planner could only report as
        # "non-finite values at the start point".
        coefficients = checks.real_array(coefficients, "corrupt surrogate: coefficients",
                                         finite=True)
        exponents = checks.real_array(exponents, "corrupt surrogate: exponents", finite=True)
        if np.any(exponents != np.round(exponents)) or np.any(exponents < 0) \
                or (exponents.size and exponents.sum(axis=-1).max() > MAX_DEGREE):
            raise SurrogateHopError(f"corrupt surrogate: exponents must be whole numbers >= 0 "
                                    f"of total degree <= {MAX_DEGREE}")
        exponents = np.ascontiguousarray(exponents, dtype=np.int64)
        try:
            edges = [checks.real_array(e, "corrupt surrogate: cell faces",
                                       finite=True).reshape(-1) for e in edges]
        except TypeError:
            raise SurrogateHopError("corrupt surrogate: need cell faces along 5 inputs") from None
        if len(edges) != 5 or any(e.size < 2 or np.any(np.diff(e) <= 0) for e in edges):
            raise SurrogateHopError("corrupt surrogate: need increasing cell faces along 5 inputs")
        cells = tuple(e.size - 1 for e in edges)
        n_cells = int(np.prod(cells))
        if (coefficients.ndim != 3 or coefficients.shape[:2] != (n_cells, N_TARGET)
                or exponents.shape != (coefficients.shape[2], 5)):
            raise SurrogateHopError(
                f"corrupt surrogate: coefficients {coefficients.shape} and exponents "
                f"{exponents.shape} do not fit {n_cells} cells x {N_TARGET} targets")
        self.coefficients = coefficients
        self.exponents = exponents
        self.degree = int(exponents.sum(axis=1).max())
        self.cells = cells
        self.edges = edges
        try:
            blend = [checks.real_array(b, "corrupt surrogate: blending half-widths")
                     .reshape(-1).copy() for b in blend]
        except TypeError:
            raise SurrogateHopError("corrupt surrogate: need blending half-widths along 5 "
                                    "inputs") from None
        if len(blend) != 5 or any(b.shape != e.shape for b, e in zip(blend, edges)):
            raise SurrogateHopError("corrupt surrogate: need a blending half-width for every "
                                    "cell face")
        for b in blend:
            b[0] = b[-1] = 0.0
        self.blend = blend
        self.beta = checks.real_number(beta, "surrogate beta", *exact.BETA_RANGE)
        self.margins = checks.real_array(margins, "surrogate margins", shape=(3,), finite=True)
        self.domain = Box(np.array([e[0] for e in edges]), np.array([e[-1] for e in edges]))
        self.metrics = dict(metrics or {})
        self.validity = dict(validity or {})
        self.attrs = dict(attrs or {})
        self.path = path
        widths = [np.diff(e) for e in edges]
        if any(np.any(~(b >= 0)) or np.any(b[1:] + b[:-1] > wj)
               for b, wj in zip(self.blend, widths)):
            raise SurrogateHopError("corrupt surrogate: the blending bands on the two faces "
                                    "of a cell overlap")
        self._build_kernel_arrays()

    # -- kernel arrays -------------------------------------------------------
    def _build_kernel_arrays(self):
        k_max = max(self.cells)
        edges = np.full((5, k_max + 1), np.inf)
        blend = np.zeros((5, k_max + 1))
        center = np.ones((5, k_max))
        half = np.ones((5, k_max))
        for j, e in enumerate(self.edges):
            edges[j, :e.size] = e
            blend[j, :e.size] = self.blend[j]
            center[j, :e.size - 1] = 0.5 * (e[1:] + e[:-1])
            half[j, :e.size - 1] = 0.5 * (e[1:] - e[:-1])
        ncell = np.array(self.cells, dtype=np.int64)
        strides = np.array([int(np.prod(self.cells[j + 1:])) for j in range(5)], dtype=np.int64)
        parent, var, index = _monomial_tables(self.exponents)
        n_terms = self.exponents.shape[0]
        n_dterms = int(np.sum(self.exponents.sum(axis=1) <= self.degree - 1))
        # derivative coefficients: d/dz_j of c z^e is c e_j z^(e - u_j); the
        # graded order puts every z^(e - u_j) among the first n_dterms monomials
        A = np.zeros((self.coefficients.shape[0], N_TARGET * 6, n_terms))
        A[:, :N_TARGET] = self.coefficients
        for i, e in enumerate(self.exponents):
            for j in range(5):
                if e[j] == 0:
                    continue
                d = e.copy()
                d[j] -= 1
                k = index[tuple(d)]
                for t in range(N_TARGET):
                    A[:, N_TARGET + 5 * t + j, k] += e[j] * self.coefficients[:, t, i]
        # second-derivative coefficients, row 15 t + p for the p-th pair j <= k:
        # d2/dz_j dz_k of c z^e is c e_j (e_k - [j = k]) z^(e - u_j - u_k),
        # among the first n_d2terms monomials (degree < d - 1)
        n_d2terms = int(np.sum(self.exponents.sum(axis=1) <= self.degree - 2))
        A2 = np.zeros((self.coefficients.shape[0], N_TARGET * 15, max(n_d2terms, 1)))
        for i, e in enumerate(self.exponents):
            p = 0
            for j in range(5):
                for k in range(j, 5):
                    d = e.copy()
                    d[j] -= 1
                    d[k] -= 1
                    if d[j] >= 0 and d[k] >= 0:
                        f = e[j] * (e[k] - (j == k))
                        c = index[tuple(d)]
                        for t in range(N_TARGET):
                            A2[:, 15 * t + p, c] += f * self.coefficients[:, t, i]
                    p += 1
        itab = np.zeros((3, max(n_terms, 11)), dtype=np.int64)
        itab[0, :n_terms] = parent
        itab[1, :n_terms] = var
        itab[2, 0:5] = ncell
        itab[2, 5:10] = strides
        itab[2, 10] = n_dterms
        geom = np.ascontiguousarray(np.stack([edges, blend, np.pad(center, ((0, 0), (0, 1))),
                                              np.pad(half, ((0, 0), (0, 1)), constant_values=1.0)]))
        fpar = np.zeros(N_FPAR)
        fpar[P_BETA] = self.beta
        fpar[P_MX:P_ML + 1] = self.margins
        fpar[P_VFLOOR] = V_FLOOR
        self._kargs = (A, itab, geom, fpar)
        self._hargs = (A, A2, itab, geom, fpar)

    # -- evaluation ----------------------------------------------------------
    def _check_rows(self, Q):
        return exact.as_input_rows(Q)

    def _run(self, Q, want_jac, sampling=False):
        n = Q.shape[0]
        Y = np.empty((n, N_OUT))
        G = np.empty((n, N_MARGIN))
        J = np.empty((n, N_OUT, N_IN))      # left unwritten without want_jac
        JG = np.empty((n, N_MARGIN, N_IN))
        kernel = evaluate_kernel_parallel if n >= PARALLEL_MIN_ROWS else evaluate_kernel
        kernel(Q, Y, J, G, JG, *self._kargs, want_jac, sampling)
        return Y, J, G, JG

    def predict(self, Q):
        """Step outputs of rows Q.

        Parameters
        ----------
        Q : array_like, shape (n, 5)
            Columns (xd, y_rel, theta, Pb, Pt), theta in rad.

        Returns
        -------
        Y : ndarray, shape (n, 4)
            (dx, xd_next, y_rel_next, E), the columns of ``exact.step_flat_batch``.
            Outside the domain the polynomials extrapolate (finite, not
            meaningful); check :meth:`in_domain` and :meth:`valid`.
        """
        return self._run(self._check_rows(Q), False)[0]

    def jacobian(self, Q):
        """Analytic Jacobian dY/dQ, shape (n, 4, 5)."""
        return self._run(self._check_rows(Q), True)[1]

    def margins_of(self, Q):
        """Margins G (n, 3) = (xd_to - m_x, yd_to - m_y, ld_to - m_l); the step
        is trusted where all three are >= 0."""
        return self._run(self._check_rows(Q), False)[2]

    def evaluate(self, Q):
        """Everything the planner needs in one kernel call.

        Returns
        -------
        Y : ndarray, shape (n, 4)
        J : ndarray, shape (n, 4, 5)
            dY/dQ.
        G : ndarray, shape (n, 3)
            Margins (xd_to - m_x, yd_to - m_y, ld_to - m_l).
        JG : ndarray, shape (n, 3, 5)
            dG/dQ.
        """
        return self._run(self._check_rows(Q), True)

    def evaluate_into(self, Q, Y, J, G, JG):
        """:meth:`evaluate` into preallocated arrays, without any check.

        For the planner's hot loop. Q must be C-contiguous float64 (N, 5); Y
        (N, 4), J (N, 4, 5), G (N, 3), JG (N, 3, 5) C-contiguous float64.
        Runs on one thread; a call costs about 1.5 us plus 0.5-1 us per row.
        """
        evaluate_kernel(Q, Y, J, G, JG, *self._kargs, True, False)

    def evaluate_sampling(self, S):
        """:meth:`evaluate` on rows of sampling coordinates S = (xd, v_td, theta,
        Pb, Pt); J and JG are derivatives with respect to S. No square root:
        smooth also where v_td -> 0 (where d/dy_rel is infinite)."""
        return self._run(self._check_rows(S), True, True)

    def evaluate_sampling_into(self, S, Y, J, G, JG):
        """:meth:`evaluate_sampling` into preallocated arrays, without any check
        (same layout rules as :meth:`evaluate_into`)."""
        evaluate_kernel(S, Y, J, G, JG, *self._kargs, True, True)

    def sampling_hessians(self, S):
        """Second derivatives in sampling coordinates of the step outputs and
        the margins, (n, 4, 5, 5) and (n, 3, 5, 5), analytic (no check of S;
        C-contiguous float64 rows)."""
        n = S.shape[0]
        HY = np.empty((n, N_OUT, N_IN, N_IN))
        HG = np.empty((n, N_MARGIN, N_IN, N_IN))
        sampling_hessians_kernel(S, HY, HG, *self._hargs)
        return HY, HG

    def in_domain(self, Q):
        """True for each row of Q inside the sampled box (sampling coordinates)."""
        return self.domain.contains(self._check_rows(Q), rtol=DOMAIN_TOLERANCE)

    def valid(self, Q):
        """Predicted success of the exact map: inside the box and all margins >= 0.

        This is the validity model whose false-accept and false-reject rates
        ``.validity`` reports (measured on held-out data).
        """
        Q = self._check_rows(Q)
        G = self._run(Q, False)[2]
        return self.domain.contains(Q, rtol=DOMAIN_TOLERANCE) & np.all(G >= 0.0, axis=1)

    def __repr__(self):
        return (f"Surrogate(degree={self.degree}, cells={self.cells}, "
                f"path={self.path!r})")

    # -- files ---------------------------------------------------------------
    def save(self, path, force=False):
        """Write the surrogate to an HDF5 file; refuses to overwrite without ``force``.

        The file is built in memory and written whole (``files.write_bytes_atomic``:
        a temporary file, synced, renamed into place) under the output's lock:
        a reader sees the old file or the new one, and a failed write (a full
        disk) leaves the old file and no part of the new one.
        """
        import io

        import h5py

        force = checks.flag(force, "force")
        path = os.fspath(files.output_file(path, "surrogate", force=force,
                                           flag="force=True (--force)"))
        k_max = max(self.cells)
        edges = np.full((5, k_max + 1), np.nan)   # NaN padding where a coordinate has
        blend = np.full((5, k_max + 1), np.nan)   # fewer cells than k_max
        center = np.full((5, k_max), np.nan)
        half = np.full((5, k_max), np.nan)
        for j, e in enumerate(self.edges):
            edges[j, :e.size] = e
            blend[j, :e.size] = self.blend[j]
            center[j, :e.size - 1] = 0.5 * (e[1:] + e[:-1])
            half[j, :e.size - 1] = 0.5 * (e[1:] - e[:-1])
        buffer = io.BytesIO()
        with h5py.File(buffer, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["degree"] = self.degree
            f.attrs["cells"] = np.array(self.cells, dtype=np.int64)
            f.attrs["beta"] = self.beta
            f.attrs["input_columns"] = list(INPUT_COLUMNS)
            f.attrs["output_columns"] = list(OUTPUT_COLUMNS)
            f.attrs["sampling_columns"] = list(SAMPLING_COLUMNS)
            f.attrs["target_columns"] = list(TARGET_COLUMNS)
            f.attrs["description"] = (
                "Piecewise polynomial surrogate of the hopper's stance: targets "
                "(q_takeoff, xd_takeoff, yd_takeoff, delta) are polynomials in the local "
                "coordinates z = (s - cell_center) / cell_half_width of each cell, "
                "s = (xd, v_td, theta, Pb, Pt), v_td = sqrt(2 (y_rel - cos theta)); "
                "cells blend over bands of half-width blend_half_width about interior "
                "faces with the smoothstep 3r^2 - 2r^3. Outputs: dx = xd v_td + sin theta "
                "- sin q_to + xd_to yd_to, xd_next = xd_to, y_rel_next = xd^2/2 + y_rel + "
                "(Pt - Pb) delta - xd_to^2/2, E = (Pb + Pt) delta + beta delta^2.")
            from .. import __version__
            f.attrs["package_version"] = __version__
            opts = dict(compression="gzip", compression_opts=9, shuffle=True, fletcher32=True)
            f.create_dataset("coefficients", data=self.coefficients, **opts)
            f.create_dataset("exponents", data=self.exponents.astype(np.int8))
            f.create_dataset("cell_edges", data=edges)
            f.create_dataset("cell_center", data=center)
            f.create_dataset("cell_half_width", data=half)
            f.create_dataset("blend_half_width", data=blend)
            d = f.create_group("domain")
            d.attrs["low"] = self.domain.low
            d.attrs["high"] = self.domain.high
            d.attrs["columns"] = list(SAMPLING_COLUMNS)
            v = f.create_group("validity")
            v.attrs["margins"] = self.margins
            v.attrs["margin_columns"] = list(MARGIN_COLUMNS)
            _write_dict(v, self.validity)
            _write_dict(f.create_group("metrics"), self.metrics)
            a = f.create_group("dataset_attrs")
            for k, val in self.attrs.items():
                if isinstance(val, dict):   # e.g. status_names: code -> name
                    val = json.dumps({str(c): x for c, x in val.items()})
                try:
                    a.attrs[k] = val
                except TypeError:
                    a.attrs[k] = str(val)
        with files.OutputLock(path, "surrogate"):
            files.write_bytes_atomic(path, buffer.getvalue(), "surrogate")
        self.path = path
        return path


def _write_dict(group, d):
    """A flat-ish dict into HDF5: arrays and lists as datasets, scalars and
    strings as attributes, nested dicts as subgroups."""
    for k, val in d.items():
        if isinstance(val, dict):
            _write_dict(group.create_group(k), val)
        elif isinstance(val, (list, tuple, np.ndarray)) and not (
                isinstance(val, (list, tuple)) and val and isinstance(val[0], str)):
            group.create_dataset(k, data=np.asarray(val))
        else:
            group.attrs[k] = val


def _read_dict(group):
    import h5py

    out = {}
    for k, val in group.attrs.items():
        out[k] = _plain(val)
    for k, item in group.items():
        out[k] = _read_dict(item) if isinstance(item, h5py.Group) else _plain(item[()])
    return out


def _plain(val):
    if isinstance(val, bytes):
        return val.decode()
    if isinstance(val, np.ndarray) and val.dtype.kind in "OS":
        return [v.decode() if isinstance(v, bytes) else v for v in val.tolist()]
    if isinstance(val, np.generic):
        return val.item()
    return val


def default_path():
    """Path of the shipped default surrogate (may not exist in a source tree
    that has not been fitted yet)."""
    return resources.files("surrogate_hop").joinpath("data", DEFAULT_RESOURCE)


def load(path=None):
    """Load a surrogate file; ``path=None`` loads the shipped default.

    Raises
    ------
    SurrogateHopError
        The file is missing, is not HDF5, or is not a surrogate file of a
        supported format version.
    """
    import h5py

    if path is None:
        ref = default_path()
        with resources.as_file(ref) as p:
            if not p.is_file():
                raise SurrogateHopError(
                    f"the shipped surrogate {p} is missing; reinstall the package or fit one "
                    "with 'surrogate-hop fit' (see fit/README.md) and pass its path")
            return _load_file(os.fspath(p), h5py)
    try:
        path = os.fspath(path)
    except TypeError:
        raise SurrogateHopError(f"the surrogate path must be a file name, got "
                                f"{checks.shown(path)}") from None
    if os.path.isdir(path):
        raise SurrogateHopError(f"surrogate file {path} is a folder; give a file written by "
                                "'surrogate-hop fit'")
    if not os.path.isfile(path):
        raise SurrogateHopError(f"surrogate file {path} not found")
    return _load_file(path, h5py)


def _load_file(path, h5py):
    if not h5py.is_hdf5(path):
        raise SurrogateHopError(f"{path} is not an HDF5 file; expected a surrogate written "
                                "by 'surrogate-hop fit'")
    try:
        f = h5py.File(path, "r")
    except BlockingIOError:
        raise SurrogateHopError(f"{path} is open for writing in another process; wait for "
                                "it to finish") from None
    except OSError as exc:
        raise SurrogateHopError(f"{path} cannot be opened as HDF5 ({_dataset._reason(exc)}); "
                                "the file is damaged: refit it or fetch it again") from None
    try:
        return _read_surrogate(path, f)
    except SurrogateHopError as exc:
        if str(exc).startswith(path):
            raise
        raise SurrogateHopError(f"{path} is a damaged surrogate file ({exc}); refit it") from None
    except (OSError, KeyError, IndexError, ValueError, TypeError, RuntimeError,
            AttributeError) as exc:
        raise SurrogateHopError(f"{path} is a damaged surrogate file "
                                f"({_dataset._reason(exc)}); refit it") from None
    finally:
        f.close()


def _read_surrogate(path, f):
    """The surrogate held by an open file (``load``'s checks)."""
    fmt = _plain(f.attrs.get("format", None))
    if fmt != FORMAT:
        raise SurrogateHopError(
            f"{path} is not a surrogate file (format attribute {fmt!r}, expected "
            f"{FORMAT!r}); a dataset is fitted with 'surrogate-hop fit'")
    version = int(f.attrs.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise SurrogateHopError(f"{path} has surrogate format version {version}; this "
                                f"package reads version {FORMAT_VERSION}: refit it")
    coefficients = f["coefficients"][()]
    exponents = f["exponents"][()]
    raw_edges = f["cell_edges"][()]
    cells = [checks.whole_number(c, "cells", 1, 64) for c in f.attrs["cells"]]
    if len(cells) != 5:
        raise SurrogateHopError(f"cells: need 5 counts, got {len(cells)}")
    edges = [raw_edges[j, :cells[j] + 1] for j in range(5)]
    raw_blend = f["blend_half_width"][()]
    blend = [raw_blend[j, :cells[j] + 1] for j in range(5)]
    beta = f.attrs["beta"]
    validity = _read_dict(f["validity"])
    margins = validity.pop("margins")
    validity.pop("margin_columns", None)
    metrics = _read_dict(f["metrics"])
    attrs = {k: _plain(v) for k, v in f["dataset_attrs"].attrs.items()}
    return Surrogate(coefficients, exponents, edges, blend, beta, margins,
                     metrics=metrics, validity=validity, attrs=attrs, path=path)
