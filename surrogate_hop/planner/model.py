"""Step models the planner optimises over: the surrogate and the exact map.

Both give, for rows S = (xd, v_td, theta, Pb, Pt) (the sampling
coordinates: v_td is the touchdown vertical speed, y_rel = cos(theta) +
v_td^2 / 2), the map outputs Y = (dx, xd_next, y_rel_next, E), their
Jacobian J (n, 4, 5) in S, the validity
margins G = (xd_to - m_x, yd_to - m_y, ld_to - m_l) that must stay >= 0
(takeoff forward, vertical and leg speed; their zero sets are the failure
boundaries fell_backward, no_apex and no_takeoff), and the margins'
Jacobian JG (n, 3, 5), through one call ``evaluate_into(S, Y, J, G, JG)``, and their second
derivatives through ``hessians(S)``.

The surrogate's derivatives are analytic. The exact model differentiates the
numba map by central differences: 11 exact steps per row, which is what makes
the exact-map planner the slow accuracy reference.
"""
import numpy as np

from .. import exact
from ..exact import stepmap as _sm

FD_STEP = 1e-6  # central-difference step; the map is accurate to ~1e-13
EXACT_HESSIAN_FD_STEP = 1e-4  # second differences of the exact map (noise 1e-13 / h^2)
DEFAULT_MARGINS = (0.1, 0.1, 0.1)  # used by the exact model when no surrogate gives them


class SurrogateModel:
    """The polynomial surrogate behind the planner's model interface."""

    name = "surrogate"

    def __init__(self, surrogate):
        self.surrogate = surrogate
        self.domain_low, self.domain_high = _domain_arrays(surrogate.domain)
        self.margins = np.asarray(surrogate.margins, dtype=float)
        self.exact_evaluations = 0  # exact-map steps spent planning: none

    def evaluate_into(self, S, Y, J, G, JG):
        # the surrogate's own coordinates: one kernel call, no conversion
        self.surrogate.evaluate_sampling_into(S, Y, J, G, JG)

    def hessians(self, Q):
        """Second derivatives in S of Y and G, (n,4,5,5) and (n,3,5,5),
        analytic (one kernel call)."""
        return self.surrogate.sampling_hessians(Q)


class ExactModel:
    """The exact numba map, differentiated by central differences."""

    name = "exact"

    def __init__(self, beta=exact.BETA, rtol=exact.RTOL, atol=exact.ATOL,
                 margins=DEFAULT_MARGINS, domain=None):
        self.beta, self.rtol, self.atol = float(beta), float(rtol), float(atol)
        self.margins = np.asarray(margins, dtype=float)
        if domain is None:
            from ..dataset import DEFAULT_BOX
            domain = DEFAULT_BOX
        self.domain_low, self.domain_high = _domain_arrays(domain)
        self.exact_evaluations = 0

    def _full(self, Ss):
        Qs = to_inputs(Ss)
        out = np.empty((Qs.shape[0], _sm.N_OUT))
        status = np.empty(Qs.shape[0], dtype=np.int64)
        _sm.flat_step_serial_kernel(Qs, self.beta, self.rtol, self.atol, out, status)
        self.exact_evaluations += Qs.shape[0]
        return out

    def _outputs(self, F):
        """Map outputs and margins from full exact-map columns (n, N_OUT)."""
        q = F[:, _sm.Q_TAKEOFF]
        xto, yto = F[:, _sm.XD_TAKEOFF], F[:, _sm.YD_TAKEOFF]
        ld = -xto * np.sin(q) + yto * np.cos(q)
        # outputs past a failure boundary are continued by the stance values
        # (set whenever the leg took off) so that differences stay finite.
        Y = np.column_stack([
            F[:, _sm.FOOTHOLD_OFFSET] - np.sin(q) + xto * yto, xto,
            np.cos(q) + 0.5 * yto * yto,
            F[:, _sm.E_SPRING] + F[:, _sm.E_PB] + F[:, _sm.E_PT]])
        G = np.column_stack([xto, yto, ld]) - self.margins
        return Y, G

    def hessians(self, Q):
        """Second derivatives in S of Y and G by second differences."""
        return _exact_hessians(self, Q)

    def evaluate_into(self, Q, Y, J, G, JG):
        """Q here is S (sampling coordinates); see the module docstring."""
        n = Q.shape[0]
        h = FD_STEP * np.maximum(1.0, np.abs(Q))
        # rows: centre, then +h and -h for each of the 5 inputs; at a force
        # bound (Pb or Pt = 0, where -h is not a valid input) the stencil
        # moves forward to (Q, Q + h): first order, error ~1e-6
        lo = np.zeros_like(Q)
        lo[:, 3:] = np.where(Q[:, 3:] - h[:, 3:] < 0.0, 0.0, h[:, 3:])
        lo[:, :3] = h[:, :3]
        Qs = np.repeat(Q[:, None, :], 11, axis=1)
        for k in range(5):
            Qs[:, 1 + 2 * k, k] += h[:, k]
            Qs[:, 2 + 2 * k, k] -= lo[:, k]
        Yall, Gall = self._outputs(self._full(Qs.reshape(-1, 5)))
        Yall = Yall.reshape(n, 11, 4)
        Gall = Gall.reshape(n, 11, 3)
        Y[:] = Yall[:, 0]
        G[:] = Gall[:, 0]
        for k in range(5):
            span = (h[:, k] + lo[:, k])[:, None]
            J[:, :, k] = (Yall[:, 1 + 2 * k] - Yall[:, 2 + 2 * k]) / span
            JG[:, :, k] = (Gall[:, 1 + 2 * k] - Gall[:, 2 + 2 * k]) / span
        self._invalidate(Y, J, G, JG)

    @staticmethod
    def _invalidate(Y, J, G, JG):
        # a step with no takeoff has no stance values: make it visibly invalid
        bad = ~np.isfinite(Y).all(axis=1)
        if bad.any():
            G[bad] = -1.0
            JG[bad] = 0.0
            Y[bad] = 0.0
            J[bad] = 0.0


def to_inputs(S):
    """Rows (xd, v_td, theta, Pb, Pt) -> map inputs (xd, y_rel, theta, Pb, Pt)."""
    Q = np.array(S, dtype=float)
    Q[:, 1] = np.cos(S[:, 2]) + 0.5 * S[:, 1] * S[:, 1]
    return Q


def to_sampling_jacobian(S, J):
    """In place: d/dQ -> d/dS, with dy_rel/dv = v and dy_rel/dtheta = -sin(theta)."""
    dy = J[:, :, 1].copy()
    J[:, :, 1] = dy * S[:, 1, None]
    J[:, :, 2] -= dy * np.sin(S[:, 2])[:, None]


def _domain_arrays(domain):
    """(low, high) in sampling coordinates (xd, v_td, theta, Pb, Pt)."""
    low = np.asarray(getattr(domain, "low", None) if not isinstance(domain, dict)
                     else domain["low"], dtype=float)
    high = np.asarray(getattr(domain, "high", None) if not isinstance(domain, dict)
                      else domain["high"], dtype=float)
    return low, high


def _exact_hessians(model, Q):
    """Second differences of the exact map's outputs and margins in Q."""
    n = Q.shape[0]
    h = EXACT_HESSIAN_FD_STEP
    pts = []
    for j in range(5):
        for k in range(j, 5):
            for sj, sk in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                d = np.zeros(5)
                d[j] += sj * h
                d[k] += sk * h
                pts.append(d)
    pts = np.array(pts)                      # (60, 5): j == k gives +-2h and 0
    # forces within 2h of their bound 0: centre the stencil at 2h instead
    # (the curvature there is that of the map just inside its domain)
    Qc = Q.copy()
    Qc[:, 3:] = np.maximum(Qc[:, 3:], 2 * h)
    Qs = (Qc[:, None, :] + pts[None]).reshape(-1, 5)
    Yall, Gall = model._outputs(model._full(Qs))
    Yall = Yall.reshape(n, -1, 4)
    Gall = Gall.reshape(n, -1, 3)
    HY = np.zeros((n, 4, 5, 5)); HG = np.zeros((n, 3, 5, 5))
    p = 0
    for j in range(5):
        for k in range(j, 5):
            combo = Yall[:, p] - Yall[:, p + 1] - Yall[:, p + 2] + Yall[:, p + 3]
            comboG = Gall[:, p] - Gall[:, p + 1] - Gall[:, p + 2] + Gall[:, p + 3]
            HY[:, :, j, k] = HY[:, :, k, j] = combo / (4 * h * h)
            HG[:, :, j, k] = HG[:, :, k, j] = comboG / (4 * h * h)
            p += 4
    bad = ~np.isfinite(HY).all(axis=(1, 2, 3)) | ~np.isfinite(HG).all(axis=(1, 2, 3))
    HY[bad] = 0.0
    HG[bad] = 0.0
    return HY, HG
