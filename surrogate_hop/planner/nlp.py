"""The receding-horizon NLP of MODEL.md (the paper's Eq. 4) for a fixed N.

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
                the last apex's speed near the goal speed
                (TERMINAL_SPEED_BAND in horizon.py),
                or, where the preview reaches the end, x_N >= D,
                xd_N = xd_goal, y_N = y_goal (from 1 m before the preview
                reaches D, FINAL_EARLY in horizon.py: MODEL.md waits for the
                preview to reach D, by when the hopper is often too near
                the end to shed its speed and height in the steps left).

Cost: sum_i E_i / (x_N - x_0) + sum_i C(x_ci) (energy per distance plus the
smooth terrain cost; h and C are the terrain's smoothed height and cost as
piecewise cubics, evaluated by a numba kernel).

Second derivatives (for the SQP's Newton mode) are assembled per step from
the model's Hessians in S (which is linear in w), the closed-form curvature
of the foothold and touchdown rows, and C'' by a difference of C' taken inside
the foothold's bounds (C is only C^1 at a safe interval's edge). Terms in
h'' are left out: h is exactly flat on every block top, where footholds are
confined, and bends only inside the edge margins.
"""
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
def _terrain_at(hb, hc, cb, cc, xc, h, dh, cost, dcost):
    for i in range(xc.shape[0]):
        h[i] = ppval(hb, hc, xc[i], 0)
        dh[i] = ppval(hb, hc, xc[i], 1)
        cost[i] = ppval(cb, cc, xc[i], 0)
        dcost[i] = ppval(cb, cc, xc[i], 1)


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


class HorizonNLP:
    """The NLP for N steps, with a fixed Jacobian pattern, in SQPProblem form.

    Set the measured apex, the terrain view and the terminal target with
    :meth:`set_problem` before each solve; the bounds arrays are updated in
    place (the SQP reads them at every solve).
    """

    def __init__(self, N, model, limits, terminal=RECEDING):
        self.N, self.model, self.limits, self.terminal = N, model, limits, terminal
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
        self.h, self.dh = np.empty(N), np.empty(N)
        self.h_apex, self.dh_apex = np.empty(N), np.empty(N)
        self.cost, self.dcost = np.empty(N), np.empty(N)
        self.block = np.zeros((N, NR, NC))
        self.c = np.empty(self.m)
        self.grad = np.empty(self.n)
        self.H = np.zeros((self.n, self.n))
        self.z0 = np.zeros(3)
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
        # Hessian scatter: entry (a, b) of step i's element Hessian (flat
        # index into Hel) adds to H[g_a, g_b] (flat index into H); consecutive
        # elements share variables, so the sum is a bincount
        src, dst = [], []
        for i in range(self.N):
            g = self._gidx[i]
            for a in range(NC):
                for b in range(NC):
                    if g[a] >= 0 and g[b] >= 0:
                        src.append((i * NC + a) * NC + b)
                        dst.append(g[a] * self.n + g[b])
        self._hess_src = np.array(src, dtype=np.int64)
        self._hess_dst = np.array(dst, dtype=np.int64)
        # gradient of sum E_i: entry a of step i's element gradient adds to g_a
        ok = self._gidx >= 0
        self._grad_src = np.flatnonzero(ok.ravel())
        self._grad_dst = self._gidx[ok]
        self.jac_data = np.empty(self.jac_rows.size)
        self.jac_data[-self._n_term:] = 1.0

    def _static_bounds(self):
        lim, lo, hi = self.limits, self.model.domain_low, self.model.domain_high
        self._xd_domain = []
        for i in range(self.N):
            b = NV * i
            self.xl[b + THETA], self.xu[b + THETA] = max(lim.theta[0], lo[2]), min(lim.theta[1], hi[2])
            self.xl[b + PB], self.xu[b + PB] = max(lim.Pb[0], lo[3]), min(lim.Pb[1], hi[3])
            self.xl[b + PT], self.xu[b + PT] = max(lim.Pt[0], lo[4]), min(lim.Pt[1], hi[4])
            self.xl[b + V], self.xu[b + V] = lo[1], hi[1]
            if i < self.N - 1:  # the final apex feeds no step: its speed is free
                self.xl[b + XD], self.xu[b + XD] = lo[0], hi[0]
            else:
                self.xl[b + XD] = 0.0
            self._xd_domain.append((self.xl[b + XD], self.xu[b + XD]))
            r = NR * i
            self.cl[r + R_LEN], self.cu[r + R_LEN] = lim.step_length
            self.cl[r + R_G0:r + R_G0 + N_MARGINS] = 0.0
            self.cu[r + R_G0:r + R_G0 + N_MARGINS] = np.inf
        # dynamics, foothold and touchdown rows are equalities (0 already)

    # -- per-solve data ---------------------------------------------------------
    def set_problem(self, z0, view, target, foothold_bounds=None, clearance=None):
        """Measured apex, terrain view, terminal target, foothold boxes.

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
        self.z0[:] = z0
        hb, hcoef = view.smooth_height_pp
        cb, ccoef = view.cost_pp
        self._pp = (hb, hcoef, cb, ccoef)
        self._w_evaluated = None
        t = self.m_steps
        if self.terminal == RECEDING:
            self.cl[t], self.cu[t] = target["x"], np.inf
        else:
            self.cl[t], self.cu[t] = target["x"], np.inf
            self.cl[t + 1] = self.cu[t + 1] = target["xd"]
            self.cl[t + 2] = self.cu[t + 2] = target["y"]
        for i in range(self.N):
            lo, hi = (-np.inf, np.inf) if foothold_bounds is None else foothold_bounds[i]
            self.xl[NV * i + XC], self.xu[NV * i + XC] = lo, hi
        if clearance is None:
            self.clear_x[:], self.clear_h[:] = 0.0, -np.inf
        else:
            self.clear_x[:], self.clear_h[:] = clearance[:, 0], clearance[:, 1]
        active = np.isfinite(self.clear_h)
        rows = NR * np.arange(self.N) + R_CLR
        self.cl[rows] = np.where(active, 0.0, -np.inf)
        self.cu[rows] = np.inf
        self._clear_active = active
        # every planned apex stays in the band around the goal speed and above
        # the floor of apex heights (the final one is pinned in a final plan)
        lo, hi = target.get("xd_band", (-np.inf, np.inf))
        last = self.N - 1 if self.terminal == FINAL else self.N
        for i in range(last):
            b = NV * i + XD
            self.xl[b] = max(self._xd_domain[i][0], lo)
            self.xu[b] = min(self._xd_domain[i][1], hi)
        if self.terminal == RECEDING and "xd_last_band" in target:
            b = NV * (self.N - 1) + XD
            lo, hi = target["xd_last_band"]
            self.xl[b], self.xu[b] = max(self.xl[b], lo), min(self.xu[b], hi)
        if self.terminal == FINAL:
            # the apexes before the last stay far enough behind the end of the
            # terrain that one more step still has a foothold on it
            for i in range(self.N - 1):
                self.xu[NV * i + X] = target["x"] - FINAL_APEX_GAP
        rows = NR * np.arange(self.N) + R_APEX
        self.cl[rows] = target.get("y_rel_min", -np.inf)
        self.cu[rows] = np.inf

    # -- evaluation ----------------------------------------------------------------
    def _previous_apexes(self, W):
        prev = np.empty((self.N, 3))
        prev[0] = self.z0
        prev[1:] = W[:-1, X:Y + 1]
        return prev

    def evaluate(self, w):
        self.evaluations += 1
        N = self.N
        W = w.reshape(N, NV)
        theta, xc, v = W[:, THETA], W[:, XC], W[:, V]
        prev = self._previous_apexes(W)
        x_prev, xd_prev, y_prev = prev[:, 0], prev[:, 1], prev[:, 2]
        hb, hcoef, cb, ccoef = self._pp
        h, dh, cost, dcost = self.h, self.dh, self.cost, self.dcost
        _terrain_at(hb, hcoef, cb, ccoef, np.ascontiguousarray(xc), h, dh, cost, dcost)

        S = self.S
        S[:, 0] = xd_prev
        S[:, 1] = v
        S[:, 2] = theta
        S[:, 3] = W[:, PB]
        S[:, 4] = W[:, PT]
        Ym, J, G, JG = self.Ym, self.J, self.G, self.JG
        self.model.evaluate_into(S, Ym, J, G, JG)

        st, ct = np.sin(theta), np.cos(theta)
        c = self.c
        cs = c[:self.m_steps].reshape(N, NR)
        cs[:, R_DX] = W[:, X] - x_prev - Ym[:, 0]
        cs[:, R_XD] = W[:, XD] - Ym[:, 1]
        cs[:, R_Y] = W[:, Y] - h - Ym[:, 2]
        cs[:, R_FOOT] = xc - x_prev - xd_prev * v - st
        cs[:, R_LEN] = W[:, X] - x_prev
        cs[:, R_TD] = y_prev - h - ct - 0.5 * v * v
        act = self._clear_active
        # time for the foot to reach the landing block; 0 when the foot
        # starts past its edge, which it then crossed on the way up
        a = np.maximum(self.clear_x - x_prev - st, 0.0)
        ratio = a / xd_prev
        cs[:, R_CLR] = np.where(act, y_prev - ct - 0.5 * ratio * ratio
                                - np.where(act, self.clear_h, 0.0) - CLEARANCE, 0.0)
        ha = self.h_apex
        dha = self.dh_apex
        for i in range(N):
            ha[i] = ppval(hb, hcoef, W[i, X], 0)
            dha[i] = ppval(hb, hcoef, W[i, X], 1)
        cs[:, R_APEX] = W[:, Y] - ha
        cs[:, R_G0:R_G0 + N_MARGINS] = G
        xN = W[-1, X]
        c[self.m_steps] = xN
        if self.terminal == FINAL:
            c[self.m_steps + 1] = W[-1, XD]
            c[self.m_steps + 2] = W[-1, Y]

        B = self.block
        B[:] = 0.0
        cols = list(S_COLUMNS)
        for r, k in ((R_DX, 0), (R_XD, 1), (R_Y, 2)):
            B[:, r, cols] = -J[:, k, :]
        B[:, R_DX, X] = 1.0
        B[:, R_DX, C_X0] = -1.0
        B[:, R_XD, XD] = 1.0
        B[:, R_Y, Y] = 1.0
        B[:, R_Y, XC] = -dh
        B[:, R_FOOT, XC] = 1.0
        B[:, R_FOOT, C_X0] = -1.0
        B[:, R_FOOT, C_XD0] = -v
        B[:, R_FOOT, V] = -xd_prev
        B[:, R_FOOT, THETA] = -ct
        B[:, R_LEN, X] = 1.0
        B[:, R_LEN, C_X0] = -1.0
        B[:, R_TD, C_Y0] = 1.0
        B[:, R_TD, XC] = -dh
        B[:, R_TD, THETA] = st
        B[:, R_TD, V] = -v
        B[:, R_APEX, Y] = 1.0
        B[:, R_APEX, X] = -self.dh_apex
        B[:, R_CLR, C_Y0] = act * 1.0
        B[:, R_CLR, C_X0] = act * ratio / xd_prev
        B[:, R_CLR, C_XD0] = act * ratio * ratio / xd_prev
        B[:, R_CLR, THETA] = act * (st + ratio * ct / xd_prev)
        for k in range(N_MARGINS):
            B[:, R_G0 + k, cols] = JG[:, k, :]
        self.jac_data[:-self._n_term] = B.reshape(-1)[self._take]

        # cost: energy per distance + terrain cost
        dist = xN - self.z0[0]
        E_sum = Ym[:, 3].sum()
        f = E_sum / dist + cost.sum()
        g = self.grad
        g[:] = 0.0
        gW = g.reshape(N, NV)
        dE = J[:, 3, :] / dist
        gW[:, V] += dE[:, 1]
        gW[:, THETA] += dE[:, 2]
        gW[:, PB] += dE[:, 3]
        gW[:, PT] += dE[:, 4]
        gW[:, XC] += dcost
        gW[:-1, XD] += dE[1:, 0]   # xd_i of step i feeds S_i: it is step i-1's variable
        gW[-1, X] += -E_sum / dist ** 2
        self._w_evaluated = w.copy()
        return f, g, c, self.jac_data

    def hessian(self, w, y_c):
        """Dense Hessian of the Lagrangian f + y_c' c at ``w`` (module doc)."""
        if self._w_evaluated is None or not np.array_equal(w, self._w_evaluated):
            self.evaluate(w)
        N = self.N
        HY, HG = self.model.hessians(self.S)
        yr = np.asarray(y_c[:self.m_steps]).reshape(N, NR)
        W = w.reshape(N, NV)
        st, ct = np.sin(W[:, THETA]), np.cos(W[:, THETA])
        dist = W[-1, X] - self.z0[0]
        # weighted model Hessians in S of each step's element
        M = (-yr[:, R_DX, None, None] * HY[:, 0] - yr[:, R_XD, None, None] * HY[:, 1]
             - yr[:, R_Y, None, None] * HY[:, 2] + HY[:, 3] / dist)
        for k in range(N_MARGINS):
            M += yr[:, R_G0 + k, None, None] * HG[:, k]
        Hel = np.zeros((N, NC, NC))
        cols = np.array(S_COLUMNS)
        Hel[:, cols[:, None], cols[None, :]] = M
        # foothold row: -xd_i v_i - sin(theta); touchdown row: -cos(theta) - v^2/2
        Hel[:, C_XD0, V] -= yr[:, R_FOOT]
        Hel[:, V, C_XD0] -= yr[:, R_FOOT]
        Hel[:, THETA, THETA] += yr[:, R_FOOT] * st + yr[:, R_TD] * ct
        Hel[:, V, V] -= yr[:, R_TD]
        # clearance row: y - cos(theta) - a^2 / (2 xd^2), a = x_L - x - sin(theta)
        xd0 = self.S[:, 0]
        a = self.clear_x - self._previous_apexes(W)[:, 0] - st
        wc = yr[:, R_CLR] * self._clear_active * (a > 0.0)   # no a^2 term once clipped
        a = np.maximum(a, 0.0)
        q = np.zeros((N, 3, 3))   # Hessian of a^2 / (2 xd^2) in (x, xd, theta)
        q[:, 0, 0] = 1.0 / xd0 ** 2
        q[:, 0, 1] = q[:, 1, 0] = 2.0 * a / xd0 ** 3
        q[:, 0, 2] = q[:, 2, 0] = ct / xd0 ** 2
        q[:, 1, 1] = 3.0 * a * a / xd0 ** 4
        q[:, 1, 2] = q[:, 2, 1] = 2.0 * a * ct / xd0 ** 3
        q[:, 2, 2] = (ct * ct + a * st) / xd0 ** 2
        qc = [C_X0, C_XD0, THETA]
        Hel[:, np.array(qc)[:, None], np.array(qc)[None, :]] -= wc[:, None, None] * q
        # the -cos(theta) term curves whether or not a is clipped
        Hel[:, THETA, THETA] += yr[:, R_CLR] * self._clear_active * ct
        # terrain cost curvature, by a difference of C' inside the foothold's
        # bounds: C is C^1 only, and at a bound on a safe interval's edge (a
        # common optimum) a central difference would pick up the ramp's
        # curvature outside it, a spurious 1e4 that no feasible point sees
        cb, ccoef = self._pp[2], self._pp[3]
        for i in range(N):
            k = NV * i + XC
            lo = max(W[i, XC] - 1e-6, self.xl[k])
            hi = min(W[i, XC] + 1e-6, self.xu[k])
            if hi > lo:
                Hel[i, XC, XC] += (ppval(cb, ccoef, hi, 1) - ppval(cb, ccoef, lo, 1)) / (hi - lo)
        n = self.n
        H = self.H
        H[...] = np.bincount(self._hess_dst, weights=Hel.ravel()[self._hess_src],
                             minlength=n * n).reshape(n, n)
        dE = np.zeros((N, NC))   # gradient of sum E_i, for the 1/dist coupling
        dE[:, cols] = self.J[:, 3]
        gE = np.bincount(self._grad_dst, weights=dE.ravel()[self._grad_src], minlength=n)
        xN = NV * (N - 1) + X
        E_sum = self.Ym[:, 3].sum()
        H[xN, :] -= gE / dist ** 2
        H[:, xN] -= gE / dist ** 2
        H[xN, xN] += 2.0 * E_sum / dist ** 3
        return H
