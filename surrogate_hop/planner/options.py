"""Settings of the receding-horizon planner that a user may tune.

Frozen and validated: an unknown field is a TypeError, a value out of its
range a SurrogateHopError naming it. The measured reasons for the defaults
are in docs/tuning.md.
"""
import math
from dataclasses import dataclass, fields

import numpy as np

from ..errors import SurrogateHopError
from ..terrain import EDGE_MARGIN
from .nlp import Limits


@dataclass(frozen=True)
class PlannerOptions:
    """How the receding-horizon planner leaves room for a plant that is not
    its model, and what it does when no plan passes the exact check.

    Parameters
    ----------
    foothold_backoff : float
        Planned footholds keep this far inside their safe intervals (which
        already lie ``terrain.EDGE_MARGIN`` inside the block ends), or a
        quarter of an interval's width from its ends where that is less.
    theta_backoff : float
        Planned leg angles keep this far (radians) inside the leg-angle
        bounds, so the next replan can still move the foot either way.
    viability_margin : (float, float)
        The disturbance (xd, y) an executed step's next apex must absorb:
        from every corner of that box a safe foothold must remain
        (``recovery.viable``). Among the plans whose first step passes the
        exact check, the cheapest viable one is executed; where none is
        viable, a viable recovery step is taken instead if one exists.
        (0, 0) turns the test off.
    touchdown_speed_min : float
        Planned touchdowns come down at least this fast (v_td), so that an
        apex a little lower than planned, or a leg angle a little off,
        still touches down.
    recovery : bool
        When no plan's first step passes the exact check, search one step
        on the exact map that lands deep on a reachable block and leaves an
        apex the planner can plan from (``planner/recovery.py``).
    max_steps : int or None
        A run that has not arrived after this many steps stops with status
        "max_steps"; None: 2 D / D_min + 10 for a terrain of length D.
    """
    foothold_backoff: float = 0.05
    theta_backoff: float = 0.0
    viability_margin: tuple = (0.0, 0.0)
    touchdown_speed_min: float = 0.0
    recovery: bool = True
    max_steps: object = None

    def __post_init__(self):
        _in_range(self.foothold_backoff, "foothold_backoff", 0.0, 0.5)
        _in_range(self.theta_backoff, "theta_backoff", 0.0, math.radians(10.0))
        m = self.viability_margin
        if not isinstance(m, (tuple, list)) or len(m) != 2:
            raise SurrogateHopError(f"option viability_margin must be a pair (dxd, dy), "
                                    f"got {m!r}")
        _in_range(m[0], "viability_margin dxd", 0.0, 0.5)
        _in_range(m[1], "viability_margin dy", 0.0, 0.5)
        object.__setattr__(self, "viability_margin", (float(m[0]), float(m[1])))
        _in_range(self.touchdown_speed_min, "touchdown_speed_min", 0.0, 0.5)
        if not isinstance(self.recovery, bool):
            raise SurrogateHopError(f"option recovery must be True or False, "
                                    f"got {self.recovery!r}")
        if self.max_steps is not None and (
                isinstance(self.max_steps, bool)
                or not isinstance(self.max_steps, (int, np.integer))
                or not 1 <= self.max_steps <= 100_000):
            raise SurrogateHopError(f"option max_steps must be a whole number from 1 to "
                                    f"100000 or None, got {self.max_steps!r}")

    def planning_limits(self, limits):
        """``limits`` with the leg-angle bounds the planner plans against."""
        lo, hi = limits.theta
        b = min(self.theta_backoff, 0.25 * (hi - lo))
        return Limits(theta=(lo + b, hi - b), Pb=limits.Pb, Pt=limits.Pt,
                      step_length=limits.step_length)

    def step_cap(self, length, limits):
        """The most steps a run of ``length`` may take."""
        if self.max_steps is not None:
            return int(self.max_steps)
        return int(2 * length / limits.step_length[0]) + 10

    def to_dict(self):
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _in_range(value, name, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not (math.isfinite(value) and lo <= value <= hi):
        raise SurrogateHopError(f"option {name} must be a number in [{lo:g}, {hi:g}], "
                                f"got {value!r}")


def shrink_boxes(bounds, backoff, cut=np.inf):
    """Foothold boxes (columns 0-1 of ``bounds``) moved inward at both ends
    by ``backoff``, or by a quarter of a box's width where that is less
    (a short box keeps its middle half), in place. A box that ends at the
    preview's ``cut`` (less the edge margin) keeps that end: the cut is no
    edge of the terrain, and the next replan sees past it."""
    if backoff <= 0.0:
        return bounds
    b = np.minimum(backoff, 0.25 * (bounds[:, 1] - bounds[:, 0]))
    bounds[:, 0] += b
    bounds[:, 1] -= np.where(bounds[:, 1] >= cut - EDGE_MARGIN - 1e-9, 0.0, b)
    return bounds
