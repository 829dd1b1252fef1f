"""The receding-horizon NLP of docs/model.md (the paper's Eq. 4) for a fixed N.

Decision variables, 8 per step i = 0..N-1 (z_0 is the measured apex)::

    w = [theta_i, Pb_i, Pt_i, x_ci, v_i, x_{i+1}, xd_{i+1}, y_{i+1}]_i

The apex states, controls and footholds are the paper's; v_i, the touchdown
vertical speed of step i, is added so that the descent's square root
t_td = sqrt(2 (y_i - h(x_ci) - cos theta_i)) never appears: it becomes the
smooth equality y_i - h(x_ci) - cos theta_i - v_i^2 / 2 = 0. Energy-optimal
hops land with little vertical speed, where that square root has curvature
~1 / v^3 and wrecks any Newton or quasi-Newton model; in v the step model is
a smooth function of inputs that are linear in w.

Pieces (towr-style: each fills its own rows of c and its block of dc/dw):

- dynamics      z_{i+1} = F(z_i, u_i, h(x_ci)) through the step model on
                S_i = (xd_i, v_i, theta_i, Pb_i, Pt_i):
                x_{i+1} - x_i - dx = 0, xd_{i+1} - xd_next = 0,
                y_{i+1} - h(x_ci) - y_rel_next = 0;
- foothold      x_ci - x_i - xd_i v_i - sin theta_i = 0 (t_td = v_i);
- touchdown     y_i - h(x_ci) - cos theta_i - v_i^2 / 2 = 0;
- step length   D_min <= x_{i+1} - x_i <= D_max;
- clearance     where a higher block precedes the foothold's block (a stair
                down, or a ditch after a higher stone), the falling foot must
                pass above it: its height where the landing block begins,
                y_i - cos theta_i - (max(x_L - x_i - sin theta_i, 0) / xd_i)^2 / 2,
                exceeds that block's top by CLEARANCE (the paper's edge
                margins alone let the foot strike a stair edge). Only for a
                step whose fall can begin before x_L: not when the previous
                foothold (the apex, for the first step) is already past it
                (``regions.clearances`` gives such a step H = -inf).
                Clipping the distance at 0 keeps the row C^1 and, for a foot
                that starts past x_L, asks its apex height to clear the top:
                conservative, as the exact map only walks the foot forward;
- validity      the model's margins G(S_i) >= 0 (takeoff forward, vertical
                and leg speed: where the exact map succeeds);
- domain        bounds on xd_i and v_i: the model's sampled box;
- apex band     every planned apex keeps its speed within a band of the
                goal speed and its height above the ground under it, y_i -
                h(x_i), above a floor (APEX_SPEED_BAND, APEX_HEIGHT_BAND in
                horizon.py): a recoverable set (see there);
- terminal      x_N >= x_0 + d (receding horizon: the plan covers the
                preview; the paper asks x_N = x_0 + d, which on stepping stones
                often puts the last apex where no hop can end; where the
                preview ends in a ditch, a little past its last safe
                foothold instead: TERMINAL_REACH in horizon.py),
                the last apex's speed at or a little above the goal speed
                and its height back at the start's above the ground
                (TERMINAL_SPEED_BAND, TERMINAL_HEIGHT_BAND in horizon.py),
                or, where the preview reaches the end, x_N >= D,
                xd_N = xd_goal, y_N = y_goal (from 1 m before the preview
                reaches D, FINAL_EARLY in horizon.py: docs/model.md waits for the
                preview to reach D, by when the hopper is often too near
                the end to shed its speed and height in the steps left).

Cost: sum_i E_i / (x_N - x_0) + sum_i C(x_ci) (energy per distance plus the
smooth terrain cost; h and C are the terrain's smoothed height and cost as
piecewise cubics).

Second derivatives (for the SQP's Newton mode) are assembled per step from
the model's Hessians in S (which is linear in w), the closed-form curvature
of the foothold and touchdown rows, and C'' by a difference of C' taken inside
the foothold's bounds (C is only C^1 at a safe interval's edge). Terms in
h'' are left out: h is exactly flat on every block top, where footholds are
confined, and bends only inside the edge margins.

The rows, their Jacobian, the cost's gradient and the Hessian are assembled
by numba kernels, one loop over the steps each (``_rows_kernel``,
``_hessian_kernel``); the step model is called between them, so the same
kernels serve the surrogate and the exact map. At these sizes (N <= 5) the
numpy form of the same sums cost more in per-call dispatch than in
arithmetic: at N = 3 with the surrogate, an evaluation took 67 us and a
Hessian 111 us in numpy, 6 us and 21 us as kernels.
"""
import math

import numpy as np
from numba import njit

from ..terrain import ppval

# Offsets of a step's variables in w.
THETA, PB, PT, XC, V, X, XD, Y = range(8)
NV = 8
# Rows of a step's constraints (R_G0 .. R_G0 + 2 are the margins).
R_DX, R_XD, R_Y, R_FOOT, R_LEN, R_TD, R_CLR, R_APEX, R_G0 = range(9)
N_MARGINS = 3
NR = R_G0 + N_MARGINS
# Columns of a step's Jacobian block: its own 8 variables, then z_i's.
C_X0, C_XD0, C_Y0 = 8, 9, 10
NC = 11
# Which local column feeds each model input S = (xd, v, theta, Pb, Pt).
S_COLUMNS = (C_XD0, V, THETA, PB, PT)

RECEDING, FINAL = "receding", "final"
FINAL_APEX_GAP = 0.5   # in a final plan, apexes before the last stay this far before D
CLEARANCE = 0.02   # the foot passes this far above a higher block before the foothold's


@njit(cache=True)
def _same_point(a, b):
    """``np.array_equal(a, b)`` for two 1-D float arrays, without its
    dispatch (the Hessian asks it at every SQP iteration)."""
    if a.size != b.size:
        return False
    for i in range(a.size):
        if a[i] != b[i]:
            return False
    return True


@njit(cache=True)
def _inputs_kernel(z0, W, S):
    """Step model inputs S_i = (xd_i, v_i, theta_i, Pb_i, Pt_i); xd_i is the
    speed of the apex before step i (z_0's for the first)."""
    for i in range(W.shape[0]):
        S[i, 0] = z0[1] if i == 0 else W[i - 1, XD]
        S[i, 1] = W[i, V]
        S[i, 2] = W[i, THETA]
        S[i, 3] = W[i, PB]
        S[i, 4] = W[i, PT]


@njit(cache=True)
def _rows_kernel(z0, W, Ym, J, G, JG, hb, hc, cb, cc, clear_x, clear_h, final,
                 c, B, take, jac_data, grad):
    """Constraint rows c, their Jacobian values and the cost's value and
    gradient at W, from the step model's outputs Ym, J, G, JG in S (module
    docstring; the row and column layout of B is R_* by local column)."""
    N = W.shape[0]
    B[:] = 0.0
    grad[:] = 0.0
    dist = W[N - 1, X] - z0[0]
    E_sum = 0.0
    cost_sum = 0.0
    for i in range(N):
        E_sum += Ym[i, 3]
    for i in range(N):
        if i == 0:
            x_p, xd_p, y_p = z0[0], z0[1], z0[2]
        else:
            x_p, xd_p, y_p = W[i - 1, X], W[i - 1, XD], W[i - 1, Y]
        th, xc, v = W[i, THETA], W[i, XC], W[i, V]
        st, ct = np.sin(th), np.cos(th)
        h, dh = ppval(hb, hc, xc, 0), ppval(hb, hc, xc, 1)
        ha, dha = ppval(hb, hc, W[i, X], 0), ppval(hb, hc, W[i, X], 1)
        cost_sum += ppval(cb, cc, xc, 0)
        r = NR * i
        c[r + R_DX] = W[i, X] - x_p - Ym[i, 0]
        c[r + R_XD] = W[i, XD] - Ym[i, 1]
        c[r + R_Y] = W[i, Y] - h - Ym[i, 2]
        c[r + R_FOOT] = xc - x_p - xd_p * v - st
        c[r + R_LEN] = W[i, X] - x_p
        c[r + R_TD] = y_p - h - ct - 0.5 * v * v
        c[r + R_APEX] = W[i, Y] - ha
        for k in range(N_MARGINS):
            c[r + R_G0 + k] = G[i, k]
        Bi = B[i]
        for s in range(5):
            col = S_COLUMNS[s]
            Bi[R_DX, col] = -J[i, 0, s]
            Bi[R_XD, col] = -J[i, 1, s]
            Bi[R_Y, col] = -J[i, 2, s]
            for k in range(N_MARGINS):
                Bi[R_G0 + k, col] = JG[i, k, s]
        Bi[R_DX, X] = 1.0
        Bi[R_DX, C_X0] = -1.0
        Bi[R_XD, XD] = 1.0
        Bi[R_Y, Y] = 1.0
        Bi[R_Y, XC] = -dh
        Bi[R_FOOT, XC] = 1.0
        Bi[R_FOOT, C_X0] = -1.0
        Bi[R_FOOT, C_XD0] = -v
        Bi[R_FOOT, V] = -xd_p
        Bi[R_FOOT, THETA] = -ct
        Bi[R_LEN, X] = 1.0
        Bi[R_LEN, C_X0] = -1.0
        Bi[R_TD, C_Y0] = 1.0
        Bi[R_TD, XC] = -dh
        Bi[R_TD, THETA] = st
        Bi[R_TD, V] = -v
        Bi[R_APEX, Y] = 1.0
        Bi[R_APEX, X] = -dha
        if np.isfinite(clear_h[i]):
            # time for the foot to reach the landing block; 0 when the foot
            # starts past its edge, which it then crossed on the way up
            ratio = max(clear_x[i] - x_p - st, 0.0) / xd_p
            c[r + R_CLR] = y_p - ct - 0.5 * ratio * ratio - clear_h[i] - CLEARANCE
            Bi[R_CLR, C_Y0] = 1.0
            Bi[R_CLR, C_X0] = ratio / xd_p
            Bi[R_CLR, C_XD0] = ratio * ratio / xd_p
            Bi[R_CLR, THETA] = st + ratio * ct / xd_p
        else:
            c[r + R_CLR] = 0.0
        # cost: energy per distance + terrain cost
        g = NV * i
        grad[g + V] += J[i, 3, 1] / dist
        grad[g + THETA] += J[i, 3, 2] / dist
        grad[g + PB] += J[i, 3, 3] / dist
        grad[g + PT] += J[i, 3, 4] / dist
        grad[g + XC] += ppval(cb, cc, xc, 1)
        if i > 0:   # xd_i feeds S_i: it is step i-1's variable
            grad[g - NV + XD] += J[i, 3, 0] / dist
    grad[NV * (N - 1) + X] -= E_sum / (dist * dist)
    t = NR * N
    c[t] = W[N - 1, X]
    if final:
        c[t + 1] = W[N - 1, XD]
        c[t + 2] = W[N - 1, Y]
    Bf = B.reshape(-1)
    for k in range(take.shape[0]):
        jac_data[k] = Bf[take[k]]
    for k in range(take.shape[0], jac_data.size):
        jac_data[k] = 1.0   # the terminal rows': d x_N / d x_N, ...
    return E_sum / dist + cost_sum


@njit(cache=True)
def _hessian_kernel(z0, W, S, HY, HG, yc, Ym, J, clear_x, clear_h, cb, cc,
                    xc_lo, xc_hi, gidx, Hel, H):
    """The Lagrangian Hessian f + yc' c (module docstring) into H, from the
    step model's outputs Ym, Jacobian J and second derivatives HY, HG in S;
    Hel is an (NC, NC) work array."""
    N = W.shape[0]
    H[:] = 0.0
    E_sum = 0.0
    for i in range(N):
        E_sum += Ym[i, 3]
    dist = W[N - 1, X] - z0[0]
    xN = NV * (N - 1) + X
    for i in range(N):
        r = NR * i
        th = W[i, THETA]
        st, ct = np.sin(th), np.cos(th)
        Hel[:] = 0.0
        # weighted model Hessians in S
        for a in range(5):
            for b in range(5):
                m = (-yc[r + R_DX] * HY[i, 0, a, b] - yc[r + R_XD] * HY[i, 1, a, b]
                     - yc[r + R_Y] * HY[i, 2, a, b] + HY[i, 3, a, b] / dist)
                for k in range(N_MARGINS):
                    m += yc[r + R_G0 + k] * HG[i, k, a, b]
                Hel[S_COLUMNS[a], S_COLUMNS[b]] = m
        # foothold row: -xd_i v_i - sin(theta); touchdown row: -cos(theta) - v^2/2
        y_foot, y_td = yc[r + R_FOOT], yc[r + R_TD]
        Hel[C_XD0, V] -= y_foot
        Hel[V, C_XD0] -= y_foot
        Hel[THETA, THETA] += y_foot * st + y_td * ct
        Hel[V, V] -= y_td
        # clearance row: y - cos(theta) - a^2 / (2 xd^2), a = x_L - x - sin(theta);
        # no a^2 term once a is clipped at 0
        x_p = z0[0] if i == 0 else W[i - 1, X]
        a = clear_x[i] - x_p - st
        if np.isfinite(clear_h[i]) and a > 0.0:
            wc = yc[r + R_CLR]
            xd0 = S[i, 0]
            q00 = 1.0 / xd0 ** 2
            q01 = 2.0 * a / xd0 ** 3
            q02 = ct / xd0 ** 2
            q11 = 3.0 * a * a / xd0 ** 4
            q12 = 2.0 * a * ct / xd0 ** 3
            q22 = (ct * ct + a * st) / xd0 ** 2
            Hel[C_X0, C_X0] -= wc * q00
            Hel[C_X0, C_XD0] -= wc * q01
            Hel[C_XD0, C_X0] -= wc * q01
            Hel[C_X0, THETA] -= wc * q02
            Hel[THETA, C_X0] -= wc * q02
            Hel[C_XD0, C_XD0] -= wc * q11
            Hel[C_XD0, THETA] -= wc * q12
            Hel[THETA, C_XD0] -= wc * q12
            Hel[THETA, THETA] += wc * (ct - q22)
        elif np.isfinite(clear_h[i]):
            Hel[THETA, THETA] += yc[r + R_CLR] * ct
        # terrain cost curvature, by a difference of C' inside the foothold's
        # bounds: C is C^1 only, and at a bound on a safe interval's edge (a
        # common optimum) a central difference would pick up the ramp's
        # curvature outside it, a spurious 1e4 that no feasible point sees
        lo = max(W[i, XC] - 1e-6, xc_lo[i])
        hi = min(W[i, XC] + 1e-6, xc_hi[i])
        if hi > lo:
            Hel[XC, XC] += (ppval(cb, cc, hi, 1) - ppval(cb, cc, lo, 1)) / (hi - lo)
        for a in range(NC):
            ga = gidx[i, a]
            if ga < 0:
                continue
            for b in range(NC):
                gb = gidx[i, b]
                if gb >= 0:
                    H[ga, gb] += Hel[a, b]
        # the 1/dist coupling of sum E_i with x_N
        for s in range(5):
            gs = gidx[i, S_COLUMNS[s]]
            if gs >= 0:
                d = J[i, 3, s] / (dist * dist)
                H[xN, gs] -= d
                H[gs, xN] -= d
    H[xN, xN] += 2.0 * E_sum / dist ** 3


class Limits:
    """Bounds of the planning problem (the paper's values by default)."""

    def __init__(self, theta=(np.radians(5.0), np.radians(30.0)), Pb=(0.0, 5.0),
                 Pt=(0.0, 5.0), step_length=(1.05, 2.2)):
        self.theta, self.Pb, self.Pt = tuple(theta), tuple(Pb), tuple(Pt)
        self.step_length = tuple(step_length)

    def steps_for(self, distance):
        """Admissible numbers of steps for a preview distance."""
        lo = int(np.ceil(distance / self.step_length[1] - 1e-9))
        hi = int(np.floor(distance / self.step_length[0] + 1e-9))
        return list(range(max(lo, 1), hi + 1))


_FREE = (-np.inf, np.inf)   # a band the target does not give


@njit(cache=True)
def _target_kernel(xl, xu, cl, cu, xd_domain, final, t, x, xd, y, band_lo, band_hi,
                   last_lo, last_hi, y_min, y_last_min):
    """:meth:`HorizonNLP.set_target`'s writes: the terminal rows (from row
    ``t``: x_N >= x, and in a final plan xd_N = xd, y_N = y); every apex
    speed in its domain and the band, the last one's (receding) also in its
    own band; in a final plan the apexes before the last FINAL_APEX_GAP
    before x; every apex height row above ``y_min``, the last one's
    (receding) above ``y_last_min`` too. (A band or floor the target does
    not give is infinite here.)"""
    N = xd_domain.shape[0]
    cl[t], cu[t] = x, np.inf
    if final:
        cl[t + 1] = cu[t + 1] = xd
        cl[t + 2] = cu[t + 2] = y
    last = N - 1 if final else N
    for i in range(last):
        b = NV * i + XD
        xl[b] = max(xd_domain[i, 0], band_lo)
        xu[b] = min(xd_domain[i, 1], band_hi)
    if not final:
        b = NV * (N - 1) + XD
        xl[b], xu[b] = max(xl[b], last_lo), min(xu[b], last_hi)
    else:
        for i in range(N - 1):
            xu[NV * i + X] = x - FINAL_APEX_GAP
    for i in range(N):
        cl[NR * i + R_APEX] = y_min
        cu[NR * i + R_APEX] = np.inf
    if not final:
        r = NR * (N - 1) + R_APEX
        cl[r] = max(cl[r], y_last_min)


@njit(cache=True)
def _start_kernel(bounds, xl, xu, cl, cu, xc_lo, xc_hi, clear_x, clear_h):
    """:meth:`HorizonNLP.set_start`'s writes: the foothold boxes into the
    variable bounds (and contiguous copies ``xc_lo``, ``xc_hi`` for the
    Hessian's kernel), the clearances, and each clearance row bound
    (``c >= 0``) where its top is finite, else free."""
    for i in range(bounds.shape[0]):
        xl[NV * i + XC], xu[NV * i + XC] = bounds[i, 0], bounds[i, 1]
        xc_lo[i], xc_hi[i] = bounds[i, 0], bounds[i, 1]
        clear_x[i], clear_h[i] = bounds[i, 2], bounds[i, 3]
        r = NR * i + R_CLR
        cl[r] = 0.0 if math.isfinite(bounds[i, 3]) else -np.inf
        cu[r] = np.inf


class HorizonNLP:
    """The NLP for N steps, with a fixed Jacobian pattern, in SQPProblem form.

    Set the measured apex, the terrain view and the terminal target with
    :meth:`set_problem` before each solve; the bounds arrays are updated in
    place (the SQP reads them at every solve).
    """

    def __init__(self, N, model, limits, terminal=RECEDING, touchdown_speed_min=0.0):
        self.N, self.model, self.limits, self.terminal = N, model, limits, terminal
        self.touchdown_speed_min = float(touchdown_speed_min)   # v_i's floor, if above the domain's
        self.n = NV * N
        self.m_steps = NR * N
        # terminal rows: receding x_N; final (x_N, xd_N, y_N)
        self._term_pattern = [(0, X)] if terminal == RECEDING else [(0, X), (1, XD), (2, Y)]
        self._n_term = len(self._term_pattern)
        self.m = self.m_steps + self._n_term
        # global index of each local column of a step's block (-1: z_0, fixed)
        g = np.full((N, NC), -1, dtype=np.int64)
        for i in range(N):
            g[i, :NV] = NV * i + np.arange(NV)
            if i > 0:
                g[i, NV:] = NV * (i - 1) + np.array([X, XD, Y])
        self._gidx = g
        self._pattern()
        self.xl = np.full(self.n, -np.inf)
        self.xu = np.full(self.n, np.inf)
        self.cl = np.zeros(self.m)
        self.cu = np.zeros(self.m)
        self._static_bounds()
        # work arrays for the hot loop
        self.S = np.empty((N, 5))
        self.Ym = np.empty((N, 4))
        self.J = np.empty((N, 4, 5))
        self.G = np.empty((N, N_MARGINS))
        self.JG = np.empty((N, N_MARGINS, 5))
        self.block = np.zeros((N, NR, NC))
        self._hel = np.zeros((NC, NC))
        self.c = np.empty(self.m)
        self.grad = np.empty(self.n)
        self.H = np.zeros((self.n, self.n))
        self.z0 = np.zeros(3)
        self._xc_lo = np.full(N, -np.inf)  # the foothold boxes, contiguous
        self._xc_hi = np.full(N, np.inf)
        self.clear_x = np.zeros(N)       # left end of each foothold's block
        self.clear_h = np.full(N, -np.inf)  # top to clear before it (-inf: none)
        self.evaluations = 0
        self._w_evaluated = None

    # -- structure ------------------------------------------------------------
    def _pattern(self):
        rows, cols, take = [], [], []
        for i in range(self.N):
            for r in range(NR):
                for cc in range(NC):
                    if self._gidx[i, cc] < 0:
                        continue
                    rows.append(NR * i + r)
                    cols.append(self._gidx[i, cc])
                    take.append((i * NR + r) * NC + cc)
        xN = NV * (self.N - 1)
        for k, v in self._term_pattern:
            rows.append(self.m_steps + k)
            cols.append(xN + v)
        self.jac_rows = np.array(rows, dtype=np.int64)
        self.jac_cols = np.array(cols, dtype=np.int64)
        self._take = np.array(take, dtype=np.int64)
        self.jac_data = np.empty(self.jac_rows.size)
        self.jac_data[-self._n_term:] = 1.0

    def _static_bounds(self):
        lim, lo, hi = self.limits, self.model.domain_low, self.model.domain_high
        self._xd_domain = np.empty((self.N, 2))   # each apex speed's domain
        for i in range(self.N):
            b = NV * i
            self.xl[b + THETA], self.xu[b + THETA] = max(lim.theta[0], lo[2]), min(lim.theta[1], hi[2])
            self.xl[b + PB], self.xu[b + PB] = max(lim.Pb[0], lo[3]), min(lim.Pb[1], hi[3])
            self.xl[b + PT], self.xu[b + PT] = max(lim.Pt[0], lo[4]), min(lim.Pt[1], hi[4])
            self.xl[b + V], self.xu[b + V] = max(lo[1], self.touchdown_speed_min), hi[1]
            if i < self.N - 1:  # the final apex feeds no step: its speed is free
                self.xl[b + XD], self.xu[b + XD] = lo[0], hi[0]
            else:
                self.xl[b + XD] = 0.0
            self._xd_domain[i] = self.xl[b + XD], self.xu[b + XD]
            r = NR * i
            self.cl[r + R_LEN], self.cu[r + R_LEN] = lim.step_length
            self.cl[r + R_G0:r + R_G0 + N_MARGINS] = 0.0
            self.cu[r + R_G0:r + R_G0 + N_MARGINS] = np.inf
        # dynamics, foothold and touchdown rows are equalities (0 already)

    # -- per-solve data ---------------------------------------------------------
    def set_problem(self, z0, view, target, foothold_bounds=None, clearance=None):
        """Measured apex, terrain view, terminal target, foothold boxes:
        :meth:`set_target` then :meth:`set_start`.

        Parameters
        ----------
        z0 : array_like (3,)
            Apex (x, xd, y) the plan starts from.
        view : Terrain
            What the planner sees (the preview window).
        target : dict
            ``{"x": x_0 + d}`` (receding) or ``{"x": D, "xd": ..., "y": ...}`` (final).
        foothold_bounds : ndarray (N, 2), optional
            Interval each foothold is confined to (a start's safe-region
            sequence); unbounded when None.
        clearance : ndarray (N, 2), optional
            Per step (x_L, H): the landing block's left end and the highest
            top the foot must clear before it (H = -inf: nothing to clear);
            a row binds wherever H is finite. Which tops a step's fall can
            pass over is the caller's to decide (``regions.clearances``).
        """
        self.set_target(z0, view, target)
        n = self.N
        boxes = (np.tile([-np.inf, np.inf], (n, 1)) if foothold_bounds is None
                 else np.asarray(foothold_bounds, dtype=float).reshape(n, 2))
        clear = (np.tile([0.0, -np.inf], (n, 1)) if clearance is None
                 else np.asarray(clearance, dtype=float).reshape(n, 2))
        self.set_start(np.hstack((boxes, clear)))

    def set_target(self, z0, view, target):
        """The part of :meth:`set_problem` that the starts of one replan
        share: the apex, the view and the target's rows and bounds."""
        self.z0[:] = z0
        hb, hcoef = view.smooth_height_pp
        cb, ccoef = view.cost_pp
        self._pp = (hb, hcoef, cb, ccoef)
        self._w_evaluated = None
        band = target.get("xd_band", _FREE)
        last_band = target.get("xd_last_band", _FREE)
        _target_kernel(self.xl, self.xu, self.cl, self.cu, self._xd_domain,
                       self.terminal == FINAL, self.m_steps, target["x"],
                       target.get("xd", np.nan), target.get("y", np.nan), band[0], band[1],
                       last_band[0], last_band[1], target.get("y_rel_min", -np.inf),
                       target.get("y_rel_last_min", -np.inf))

    def set_start(self, bounds):
        """The part of :meth:`set_problem` that is a start's own: ``bounds``
        (N, 4) holds per foothold its box (columns 0-1) and its clearance
        (x_L, H) (columns 2-3), as ``regions.Regions.start_bounds`` gives
        them."""
        self._w_evaluated = None
        _start_kernel(bounds, self.xl, self.xu, self.cl, self.cu, self._xc_lo, self._xc_hi,
                      self.clear_x, self.clear_h)

    # -- evaluation ----------------------------------------------------------------
    def evaluate(self, w):
        f = self.evaluate_into(w, self.grad, self.c, self.jac_data)
        return f, self.grad, self.c, self.jac_data

    def evaluate_into(self, w, grad, c, jac_data):
        """:meth:`evaluate` into the given arrays (the SQP's own buffers:
        ``sqp.SQPProblem``); returns f."""
        self.evaluations += 1
        W = w.reshape(self.N, NV)
        _inputs_kernel(self.z0, W, self.S)
        self.model.evaluate_into(self.S, self.Ym, self.J, self.G, self.JG)
        hb, hcoef, cb, ccoef = self._pp
        f = _rows_kernel(self.z0, W, self.Ym, self.J, self.G, self.JG, hb, hcoef, cb, ccoef,
                         self.clear_x, self.clear_h, self.terminal == FINAL, c,
                         self.block, self._take, jac_data, grad)
        self._w_evaluated = w.copy()
        return f

    def hessian(self, w, y_c):
        """Dense Hessian of the Lagrangian f + y_c' c at ``w`` (module doc)."""
        if self._w_evaluated is None or not _same_point(w, self._w_evaluated):
            self.evaluate(w)
        HY, HG = self.model.hessians(self.S)
        W = w.reshape(self.N, NV)
        _hessian_kernel(self.z0, W, self.S, HY, HG, np.asarray(y_c, dtype=float),
                        self.Ym, self.J,
                        self.clear_x, self.clear_h, self._pp[2], self._pp[3],
                        self._xc_lo, self._xc_hi, self._gidx, self._hel, self.H)
        return self.H
