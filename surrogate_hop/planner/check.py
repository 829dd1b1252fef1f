"""The exact-map check of a planned step, and its repair.

Before a step is executed its controls are run on the nominal exact map
over the real blocks. The step passes when the exact map succeeds, the
foot lands on a block top at least FOOT_CLEARANCE from its ends (the
physical safety rule; the planner itself keeps its footholds outside the
wider edge margins of the terrain cost, and farther in by its back-off),
and the next apex is the planned one to within CHECK_TOLERANCE. A step
that fails only the last test is repaired by Newton corrections of its
controls on the exact map toward the planned apex; a step whose foothold
is unsafe is never executed.
"""
import numpy as np

from .. import exact
from ..exact import stepmap as _sm

CHECK_TOLERANCE = 1e-2     # next apex may differ from the plan by this (inf-norm)
FINAL_TOLERANCE = 1e-3     # ... and on the final step, speed and height by this
FOOTHOLD_TOLERANCE = 1e-3  # a foothold this close to a safe interval lies in it
FOOT_CLEARANCE = 0.02      # a safe foot lands this far inside its block top (half a foot)
NEWTON_ITERATIONS = 4
NEWTON_TOL = 1e-9
FD_STEP = 1e-7
# exact steps one check may integrate: the step, 4 Newton iterations of a
# 3-control finite-difference Jacobian and a trial each (a foothold repair
# takes at most 2 instead)
EXACT_STEP_BUDGET = 1 + NEWTON_ITERATIONS * 4
EXECUTABLE = ("ok", "repaired", "repaired_foothold", "deviates")  # checks a step may pass with
FOOTHOLD_INSET = 0.01      # a repaired foothold lands this far inside its safe interval


def edge_distance(terr, x_c):
    """How far ``x_c`` lies inside the block top it is on: the distance to
    the nearer end of that block; negative (or NaN) off every block."""
    b = terr.blocks
    if not np.isfinite(x_c):
        return np.nan
    j = int(np.searchsorted(b[:, 0], x_c, side="right")) - 1
    if j < 0:
        return float(x_c - b[0, 0])
    return float(min(x_c - b[j, 0], b[j, 1] - x_c))


def foothold_is_safe(terr, x_c):
    """The check's physical rule: the foot on a block top, FOOT_CLEARANCE
    or more from its ends."""
    d = edge_distance(terr, x_c)
    return bool(np.isfinite(d) and d >= FOOT_CLEARANCE)


def deviation(res, z1, final):
    """Inf-norm gap between the exact next apex and the plan (scaled on the
    final step, whose speed and height must meet the goal more tightly)."""
    if not res.success:
        return np.inf
    gap = np.abs(res.next_apex - z1)
    if final:
        return max(gap[0] / CHECK_TOLERANCE, gap[1] / FINAL_TOLERANCE, gap[2] / FINAL_TOLERANCE)
    return gap.max() / CHECK_TOLERANCE


def _foothold_theta(z0, theta0, target, terr, limits):
    """Leg angle that puts the first foothold at ``target``, or None.

    The foothold moves forward monotonically with theta while it stays on
    one block; the search starts from the planned angle ``theta0`` and
    brackets toward the target, shrinking the far end until the foot lands
    on a block there (not in a ditch).
    """
    x0, xd0, y0 = z0

    def foot(th):
        status, x_c, _ = _sm.touchdown_on_blocks(x0, xd0, y0, th, terr.blocks)
        return x_c if status == exact.OK else np.nan

    f0 = foot(theta0)
    if not np.isfinite(f0):
        return None
    far = limits.theta[1] if target > f0 else limits.theta[0]
    for _ in range(30):   # pull the far end in until it lands past the target
        ff = foot(far)
        if np.isfinite(ff) and (ff - target) * (f0 - target) <= 0:
            break
        far = 0.5 * (far + theta0)
    else:
        return None
    a, b = theta0, far
    for _ in range(50):
        mid = 0.5 * (a + b)
        fm = foot(mid)
        if not np.isfinite(fm):
            b = mid
            continue
        if (fm - target) * (f0 - target) > 0:
            a = mid
        else:
            b = mid
    return b


def repair_foothold(z0, u0, foothold, terr, limits, beta=exact.BETA):
    """Move an unsafe first foothold to the nearest safe point by the leg
    angle alone (forces kept): the descent is closed form, so this is a
    one-dimensional root solve on the real blocks.

    Returns
    -------
    result : exact.StepResult or None
    steps : int
        Exact (integrated) steps spent: at most 2.
    """
    safe = terr.safe_intervals()
    if safe.shape[0] == 0 or not np.isfinite(foothold):
        return None, 0
    near = np.clip(foothold, safe[:, 0] + FOOTHOLD_INSET, safe[:, 1] - FOOTHOLD_INSET)
    order = np.argsort(np.abs(near - foothold))
    steps = 0
    for k in order[:2]:
        th = _foothold_theta(z0, u0[0], near[k], terr, limits)
        if th is None:
            continue
        u = np.array([th, u0[1], u0[2]])
        res = exact.step(z0, u, terr, beta)
        steps += 1
        if res.success and foothold_is_safe(terr, res.foothold[0]):
            return res, steps
    return None, steps


def check_step(z0, u0, z1, terr, limits, beta=exact.BETA, final=False, foothold=None):
    """Run a planned step on the exact map; repair it if it misses the plan.

    Returns
    -------
    result : exact.StepResult
        The step to execute (exact values), or the failing one.
    check : str
        "ok", "repaired" (Newton corrections made it pass),
        "repaired_foothold" (the leg angle moved an unsafe foothold to the
        nearest safe point; then it is executed as it lands), "deviates" (safe,
        but still off the plan after repair: executed, the next replan starts
        from where it really lands), "unsafe_foothold" or an exact-map status
        name (not executable).
    evaluations : int
        Exact (integrated) steps spent, at most EXACT_STEP_BUDGET.
    """
    u = np.asarray(u0, dtype=float).copy()
    res = exact.step(z0, u, terr, beta)
    evals = 1
    if not res.success or not foothold_is_safe(terr, res.foothold[0]):
        target = foothold if foothold is not None else res.foothold[0]
        fixed, used = repair_foothold(z0, u, target, terr, limits, beta)
        evals += used
        if fixed is None:
            return res, (res.status_name if not res.success else "unsafe_foothold"), evals
        return fixed, "repaired_foothold", evals
    if res.success and deviation(res, z1, final) <= 1.0:
        return res, "ok", evals
    lo = np.array([limits.theta[0], limits.Pb[0], limits.Pt[0]])
    hi = np.array([limits.theta[1], limits.Pb[1], limits.Pt[1]])
    best, best_dev = (res if res.success else None), deviation(res, z1, final)
    for _ in range(NEWTON_ITERATIONS):
        if not res.success:
            break
        r = res.next_apex - z1
        if np.max(np.abs(r)) < NEWTON_TOL:
            break
        Jm = np.empty((3, 3))
        for k in range(3):
            du = np.zeros(3)
            du[k] = FD_STEP
            rk = exact.step(z0, u + du, terr, beta)
            evals += 1
            if not rk.success:
                return _finish(best, best_dev, terr, evals, res)
            Jm[:, k] = (rk.next_apex - res.next_apex) / FD_STEP
        try:
            step = np.linalg.solve(Jm, -r)
        except np.linalg.LinAlgError:
            break
        u = np.clip(u + step, lo, hi)
        res = exact.step(z0, u, terr, beta)
        evals += 1
        dev = deviation(res, z1, final)
        if res.success and foothold_is_safe(terr, res.foothold[0]) and dev < best_dev:
            best, best_dev = res, dev
    return _finish(best, best_dev, terr, evals, res)


def _finish(best, best_dev, terr, evals, last):
    if best is None:
        return last, last.status_name if not last.success else "unsafe_foothold", evals
    if not foothold_is_safe(terr, best.foothold[0]):
        return best, "unsafe_foothold", evals
    return best, ("repaired" if best_dev <= 1.0 else "deviates"), evals
