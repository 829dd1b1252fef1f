"""Recovery: a safe step when no plan's first step passes the exact check.

A plant that is not the model can leave the hopper at an apex from which
the planner finds no plan within its bands, or only plans whose first
step the check refuses. Rather than stop there, the loop takes one step
chosen on the nominal exact map itself (so it is checked by construction)
and replans from where it lands:

1. the leg angles whose foot lands FOOT_CLEARANCE or more inside a block
   top are found on a fine grid (the descent is closed form), and a few
   of them, the deepest landings first, are run with every force on a
   grid over the bounds on the exact map over the real blocks;
2. a step is a candidate if it succeeds, lands safely and moves forward;
3. candidates whose next apex speed lies in SPEED_RANGE come first; then
   they are ranked by how deep inside the block the foot lands (up to
   DEPTH_ENOUGH) and how near the next apex is to the start's gait
   (speed, and height above the block it left);
4. of the best LOOKAHEAD whose next apex still has a safe foothold
   (:func:`viable`), the first from which the planner finds a plan is
   taken, else the first of them; with no candidate, there is no safe
   step.
"""
from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import exact
from ..exact import stepmap as _sm
from . import check as chk

THETA_POINTS = 61      # leg angles whose touchdowns are tried (closed form: cheap)
THETA_TRIED = 9        # ... of which the deepest-landing ones are integrated
FORCE_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)  # Pb and Pt tried, as fractions of their bounds
DEPTH_ENOUGH = 0.3     # a foot this far inside its block is as good as any deeper
GAIT_SCALE = 0.2       # a speed or height this far off the start's costs as much as DEPTH_ENOUGH
LOOKAHEAD = 4          # best candidates tried for a plan from their next apex
VIABLE_THETAS = 31     # leg angles tried for a foothold from a disturbed apex (0.8 deg apart)
VIABLE_SPEED_MIN = 0.4  # slower apexes vault backward at most leg angles (exact/status.py)
SPEED_RANGE = (0.6, 1.8)   # next apex speeds a recovery aims within, where it can


@dataclass
class Recovery:
    """A recovery step: its exact result and how it was chosen."""
    result: object          # exact.StepResult on the nominal map
    plannable: bool         # the planner found a plan from its next apex
    tried: int              # exact steps run in the search


def _angles(z, terr, limits):
    """Leg angles whose foot lands safely from apex ``z``, the deepest
    landings first, at most THETA_TRIED spread over the safe ones."""
    found = []
    for th in np.linspace(limits.theta[0], limits.theta[1], THETA_POINTS):
        status, x_c, _ = _sm.touchdown_on_blocks(z[0], z[1], z[2], th, terr.blocks)
        if status == exact.OK:
            depth = chk.edge_distance(terr, x_c)
            if depth >= chk.FOOT_CLEARANCE:
                found.append((min(depth, DEPTH_ENOUGH), th))
    found.sort(key=lambda item: -item[0])
    step = max(1, len(found) // THETA_TRIED)
    return [th for _, th in found[::step][:THETA_TRIED]]


def search(z, terr, limits, goal, beta=exact.BETA, plannable=None, margin=None):
    """The recovery step from apex ``z``, or None where no safe step exists.

    Parameters
    ----------
    z : ndarray, shape (3,)
        The apex (x, xd, y).
    terr : Terrain
        The real blocks.
    limits : nlp.Limits
        The control bounds (the physical ones, not the planner's backed-off).
    goal : tuple
        (xd, y, y above the ground) of the start apex: the gait to return to.
    plannable : callable, optional
        ``plannable(apex) -> bool``: whether the planner finds a plan from
        an apex; without it the ranking alone decides.
    margin : (float, float), optional
        Keep only steps whose next apex is :func:`viable` under this
        disturbance.

    Returns
    -------
    Recovery or None
    """
    ranked = []
    tried = 0
    pb = [limits.Pb[0] + f * (limits.Pb[1] - limits.Pb[0]) for f in FORCE_LEVELS]
    pt = [limits.Pt[0] + f * (limits.Pt[1] - limits.Pt[0]) for f in FORCE_LEVELS]
    for th in _angles(z, terr, limits):
        for b in pb:
            for t in pt:
                res = exact.step(z, np.array([th, b, t]), terr, beta)
                tried += 1
                if not res.success or res.next_apex[0] <= z[0]:
                    continue
                depth = chk.edge_distance(terr, res.foothold[0])
                if not depth >= chk.FOOT_CLEARANCE:
                    continue
                xd, y_rel = res.next_apex[1], res.next_apex[2] - res.foothold[1]
                in_range = SPEED_RANGE[0] <= xd <= SPEED_RANGE[1]
                off_gait = (abs(xd - goal[0]) + abs(y_rel - goal[2])) / GAIT_SCALE
                ranked.append((in_range, min(depth, DEPTH_ENOUGH) / DEPTH_ENOUGH - off_gait,
                               res))
    ranked.sort(key=lambda item: (not item[0], -item[1]))
    # the best LOOKAHEAD whose next apex still has a safe foothold (under
    # ``margin``, where one is given), in rank order
    best = []
    for *_, res in ranked:
        if viable(res.next_apex, terr, limits, margin or (0.0, 0.0)):
            best.append(res)
            if len(best) == LOOKAHEAD:
                break
    if not best:
        # from every safe step's apex no foot lands safely: the next apex
        # is as far as the hopper gets (a margin asked for, none at all)
        return None if margin is not None or not ranked else Recovery(ranked[0][2], False, tried)
    if plannable is not None:
        for res in best:
            if plannable(res.next_apex):
                return Recovery(res, True, tried)
    return Recovery(best[0], False, tried)


def viable(z, terr, limits, margin):
    """Whether a foot can still land safely from apex ``z`` disturbed by up
    to ``margin`` = (dxd, dy): from each corner of that box (from ``z``
    itself where the margin is zero) some leg angle within the bounds puts
    the foot down FOOT_CLEARANCE or more inside a block top (the descent is
    closed form: no integration), and the speed is at least
    VIABLE_SPEED_MIN. An apex at or past the end of the terrain is viable.

    A plan can be cheap and still leave an apex from which a small error
    leaves no safe foothold at all (a low apex before a stair up, a fast one
    near a block's end)."""
    if z[0] >= terr.length:
        return True
    thetas = np.linspace(limits.theta[0], limits.theta[1], VIABLE_THETAS)
    dxds = (-margin[0], margin[0]) if margin[0] > 0 else (0.0,)
    dys = (-margin[1], margin[1]) if margin[1] > 0 else (0.0,)
    for dxd in dxds:
        for dy in dys:
            if not _lands_safely(float(z[0]), float(z[1] + dxd), float(z[2] + dy), thetas,
                                 terr.blocks, chk.FOOT_CLEARANCE):
                return False
    return True


@njit(cache=True)
def _lands_safely(x, xd, y, thetas, blocks, clearance):
    """Whether some leg angle of ``thetas`` lands the foot ``clearance`` or
    more inside a block top from apex (x, xd, y)."""
    if not xd >= VIABLE_SPEED_MIN:
        return False
    for th in thetas:
        status, x_c, _ = _sm.touchdown_on_blocks(x, xd, y, th, blocks)
        if status != exact.OK:
            continue
        j = np.searchsorted(blocks[:, 0], x_c, side="right") - 1
        if j >= 0 and min(x_c - blocks[j, 0], blocks[j, 1] - x_c) >= clearance:
            return True
    return False
