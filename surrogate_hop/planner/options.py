"""Settings of the receding-horizon planner that a user may tune.

Frozen and validated: an unknown field is a TypeError, a value out of its
range a SurrogateHopError naming it. The measured reasons for the defaults
are in docs/tuning.md.
"""
import math
from dataclasses import dataclass, fields

from .. import checks
from ..errors import SurrogateHopError
from .nlp import Limits


@dataclass(frozen=True)
class PlannerOptions:
    """How the receding-horizon planner leaves room for a plant that is not
    its model, and what it does when no plan passes the exact check.

    Parameters
    ----------
    foothold_backoff : (float, float)
        Planned footholds keep this far inside their safe intervals (which
        already lie ``terrain.EDGE_MARGIN`` inside the block ends), or a
        quarter of an interval's width from its ends where that is less:
        the first foothold by the first value, the later ones by the second.
        The first step starts from the measured apex; the later ones from
        apexes that a disturbance may move, so they need more room (the
        tightening grows along the horizon, as in tube MPC).
    backoff_gain : float
        The later footholds keep this many metres more per unit of the
        apex error the planner has measured (its speed and height errors'
        scales added; ``planner/tightening.py``), up to ``backoff_max``.
    backoff_max : float
        The most the later footholds are backed off by.
    theta_backoff : float
        Planned leg angles keep this far (radians) inside the leg-angle
        bounds, so the next replan can still move the foot either way.
    viability_margin : (float, float)
        The least disturbance (xd, y) an executed step's next apex must
        absorb: from every corner of that box a safe foothold must remain
        (``recovery.viable``). Among the plans whose first step passes the
        exact check, the cheapest viable one is executed; where none is
        viable, a viable recovery step is taken instead if one exists.
    viability_sigmas : float
        ... and at least this many times the measured apex error scale.
        With both zero (on the nominal plant the error is zero) the test
        is off.
    touchdown_speed_min : float
        Planned touchdowns come down at least this fast (v_td), so that an
        apex a little lower than planned, or a leg angle a little off,
        still touches down.
    arrival_margin : float
        Final plans end this far past D: more than the check's tolerance,
        and enough that a plant that steps a little short still arrives.
    recovery : bool
        When no plan's first step passes the exact check, search one step
        on the exact map that lands deep on a reachable block and leaves an
        apex the planner can plan from (``planner/recovery.py``).
    max_steps : int or None
        A run that has not arrived after this many steps stops with status
        "max_steps"; None: 2 D / D_min + 10 for a terrain of length D.
    """
    foothold_backoff: tuple = (0.05, 0.05)
    backoff_gain: float = 3.0
    backoff_max: float = 0.3
    theta_backoff: float = 0.0
    viability_margin: tuple = (0.0, 0.0)
    viability_sigmas: float = 1.0
    touchdown_speed_min: float = 0.1
    arrival_margin: float = 0.1
    recovery: bool = True
    max_steps: object = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)
        set_("foothold_backoff", _pair(self.foothold_backoff, "foothold_backoff", 0.0, 0.5))
        _number(self.theta_backoff, "theta_backoff", 0.0, math.radians(10.0))
        _number(self.backoff_gain, "backoff_gain", 0.0, 100.0)
        _number(self.backoff_max, "backoff_max", 0.0, 0.5)
        _number(self.viability_sigmas, "viability_sigmas", 0.0, 10.0)
        set_("viability_margin", _pair(self.viability_margin, "viability_margin", 0.0, 0.5))
        _number(self.touchdown_speed_min, "touchdown_speed_min", 0.0, 0.5)
        _number(self.arrival_margin, "arrival_margin", 0.011, 0.5)
        checks.flag(self.recovery, "option recovery")
        if self.max_steps is not None:
            checks.whole_number(self.max_steps, "option max_steps", 1, 100_000,
                                hint="or None: 2 D / D_min + 10")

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


def _number(value, name, lo, hi):
    return checks.real_number(value, f"option {name}", lo, hi)


def _pair(value, name, lo, hi):
    """``value`` as a pair of floats in [lo, hi] (one number stands for both)."""
    pair = tuple(value) if isinstance(value, (tuple, list)) else (value, value)
    if len(pair) != 2:
        raise SurrogateHopError(f"option {name} must be a number or a pair, got {value!r}")
    return tuple(_number(v, name, lo, hi) for v in pair)
