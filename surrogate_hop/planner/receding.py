"""The receding-horizon loop: replan at every apex, check the first step on
the exact map, execute it on the exact map, repeat until x >= D.
"""
import gc
import math
from dataclasses import dataclass, field

import numpy as np

from .. import exact
from ..errors import SurrogateHopError
from . import check as chk
from . import regions, sqp
from .horizon import HorizonPlanner
from .model import ExactModel, SurrogateModel
from .nlp import Limits

GRAVITY = 9.81          # m/s^2, for the real-time budget of a hopper of given leg length
MAX_STEPS = 80          # a run that has not arrived by then has failed
MAX_EXTRA_STEPS = 2     # the first doubles the replan time; a second gained nothing on seeds 0-9
START = {"x": 0.0, "xd": 1.1, "y": 1.2}   # paper's start apex (y above the first block)


@dataclass
class RunResult:
    """A whole traversal, exact-map values (see API.md, "The run record")."""
    success: bool
    status: str
    planner: str
    horizon: float
    baseline: bool
    terrain: object
    start: dict
    steps: list
    leg_length: float
    counters: dict = field(default_factory=dict)
    extra_steps: int = 0

    @property
    def distance(self):
        if not self.steps:
            return 0.0
        return self.steps[-1]["next_apex"][0] - self.start["x"]

    @property
    def energy(self):
        return float(sum(s["energy"] for s in self.steps))

    @property
    def mcot(self):
        d = self.distance
        return self.energy / d if d > 0 else math.nan

    def plan_times(self):
        return np.array([s["plan_time_s"] for s in self.steps if s["plan_time_s"] is not None])

    def realtime(self):
        """The time each replan had (apex to touchdown, for a leg of
        ``leg_length`` metres) against the time it took."""
        unit = math.sqrt(self.leg_length / GRAVITY)
        budgets = np.array([s["touchdown_time"] * unit for s in self.steps])
        times = np.array([s["plan_time_s"] or 0.0 for s in self.steps])
        return {"leg_length_m": self.leg_length, "time_unit_s": unit,
                "budget_s": _stats(budgets), "missed": int(np.sum(times > budgets))}

    def to_dict(self):
        t = self.plan_times()
        return {
            "success": bool(self.success), "status": self.status,
            "planner": self.planner, "horizon": self.horizon, "extra_steps": self.extra_steps,
            "baseline": self.baseline,
            "terrain": {"blocks": self.terrain.blocks.tolist(), "length": self.terrain.length},
            "start": dict(self.start), "steps": self.steps,
            "distance": self.distance, "energy": self.energy, "mcot": self.mcot,
            "plan_time_s": _stats(t), "realtime": self.realtime(),
            "counters": dict(self.counters),
        }


def _stats(a):
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {"median": None, "p99": None, "max": None, "total": 0.0}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "total": float(a.sum())}


def new_counters():
    """A run's work counters, all zero: SQP solves (starts), SQP and OSQP
    (ADMM) iterations, QPs that reached OSQP, exact checks that needed a
    repair, steps taken from a candidate other than the cheapest, replans
    with no feasible plan, and exact-map steps spent planning and checking."""
    return {"solves": 0, "sqp_iterations": 0, "admm_iterations": 0, "osqp_solves": 0,
            "repairs": 0, "fallbacks": 0, "infeasible_plans": 0,
            "exact_evaluations_planning": 0, "exact_evaluations_check": 0}


def make_model(planner, surrogate=None, beta=exact.BETA):
    """The step model for a planner name: 'surrogate' or 'exact'."""
    from .. import surrogate as surrogate_mod
    if planner == "surrogate":
        sur = surrogate if surrogate is not None and not isinstance(surrogate, str) \
            else surrogate_mod.load(surrogate)
        return SurrogateModel(sur)
    if planner == "exact":
        if surrogate is None:
            return ExactModel(beta=beta)
        sur = surrogate if not isinstance(surrogate, str) else surrogate_mod.load(surrogate)
        # same margins and domain as the surrogate: the two planners solve the same NLP
        return ExactModel(beta=beta, margins=sur.margins, domain=sur.domain)
    raise SurrogateHopError(f"unknown planner {planner!r}: use 'surrogate' or 'exact'")


def warm_up(model, limits=None):
    """Plan on level ground with a planner of its own, a receding plan from
    the start and a final one near the end, and discard the plans: the first
    replan in a process loads every numba kernel a replan calls from the
    cache (about 0.3 s), or compiles them on a fresh install, and without a
    warm-up that time lands in the run's replans. The exact map of the
    check and the plant is run once too (its compilation, about 8 s on a
    fresh install, would stall the first step). A hopper would do this
    before its first apex. Nothing carries over into later planners.

    Last, the objects alive by then (numba's dispatchers and types, the
    modules: about 140,000) are moved out of the garbage collector's
    generations (``gc.freeze``). A full collection walks every object it
    tracks: after a warm-up it took 60-100 ms, and fell inside a replan once
    in about 30 runs; with the frozen objects left out it takes under 1 ms.
    Frozen objects are still freed when their last reference goes; only
    cycles among them are never collected."""
    from ..terrain import Terrain
    terr = Terrain.flat()
    goal = (START["xd"], START["y"], START["y"])
    hp = HorizonPlanner(model, limits or Limits(), 4.0)
    # a receding plan from the start, and a final one near the end
    for x in (START["x"], terr.length - 1.5):
        z = np.array([x, START["xd"], START["y"]])
        hp.plan(z, terr.crop(x, x + 4.0), terr.length, goal)
    sqp.load_kernels()   # the restoration QP's kernels, if these plans needed none
    regions.load_kernels()   # and the shifted plan's (these plans have none to shift)
    exact.step(np.array([START["x"], START["xd"], START["y"]]),
               np.array([np.radians(15.0), 1.0, 1.0]), terr)
    gc.freeze()


def step_record(z0, res, plan_time, check, planner_N):
    return {
        "apex": [float(v) for v in z0],
        "control": [float(v) for v in res.control],
        "foothold": [float(v) for v in res.foothold],
        "energy": float(res.energy),
        "energy_parts": [float(v) for v in res.energy_parts],
        "next_apex": [float(v) for v in res.next_apex],
        "plan_steps": int(planner_N),
        "plan_time_s": None if plan_time is None else float(plan_time),
        "check": check,
        "touchdown_time": float(res.t_touchdown),
    }


def check_extra_steps(k):
    """``k`` as an int if it is a whole number from 0 to MAX_EXTRA_STEPS;
    SurrogateHopError otherwise (``run``'s and the command line's check)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) \
            or not 0 <= k <= MAX_EXTRA_STEPS:
        raise SurrogateHopError(f"extra steps must be a whole number from 0 to "
                                f"{MAX_EXTRA_STEPS}, got {k!r}")
    return int(k)


def check_options(horizon=4.0, leg_length=1.0, extra_steps=0, limits=None):
    """``run``'s scalar options checked, as ``(horizon, leg_length,
    extra_steps)`` (floats and an int); SurrogateHopError naming the first
    bad one. The command line calls it before any work: loading the
    planner's kernels can take 30 s."""
    limits = limits or Limits()
    if not (np.isfinite(horizon) and horizon > 0):
        raise SurrogateHopError(f"horizon must be a positive distance, got {horizon!r}")
    if horizon < limits.step_length[0]:
        raise SurrogateHopError(f"horizon {horizon} is shorter than the shortest step "
                                f"{limits.step_length[0]}: nothing to plan")
    if not (np.isfinite(leg_length) and leg_length > 0):
        raise SurrogateHopError(f"leg length must be positive (metres), got {leg_length!r}")
    return float(horizon), float(leg_length), check_extra_steps(extra_steps)


def run(terr, planner="surrogate", horizon=4.0, *, surrogate=None, start=None,
        limits=None, leg_length=1.0, beta=exact.BETA, max_steps=MAX_STEPS, progress=None,
        extra_steps=0):
    """Traverse ``terr`` with the receding-horizon planner.

    Parameters
    ----------
    terr : Terrain
    planner : {"surrogate", "exact"} or a step model
        The step model inside the NLP (a name, or a model object of
        ``planner/model.py``); the plant is always the exact map.
    horizon : float
        Preview distance d.
    surrogate : Surrogate or path, optional
        Default: the shipped surrogate.
    start : dict, optional
        Start apex {"x", "xd", "y"}, y measured above the first block's top;
        the run must end with the same xd and y.
    leg_length : float
        Leg length in metres, for the real-time budget only.
    progress : callable, optional
        Called with (x, length) after every step.
    extra_steps : int
        Receding plans of up to this many more steps than MODEL.md's
        floor(d / D_min) are solved too (``HorizonPlanner.problems``):
        at a preview of 4, K = 1 gives cheaper gaits (mean MCOT -2.2 % on
        450 terrains) at about twice the replan time; 0 keeps to MODEL.md.

    Returns
    -------
    RunResult
    """
    limits = limits or Limits()
    horizon, leg_length, extra_steps = check_options(horizon, leg_length, extra_steps, limits)
    model = planner if hasattr(planner, "evaluate_into") else make_model(planner, surrogate, beta)
    planner = getattr(model, "name", planner)
    start = dict(START if start is None else start)
    ground = float(terr.blocks[0, 2])
    goal = (start["xd"], start["y"] + ground, start["y"])  # speed, height, height above ground
    z = np.array([start["x"], start["xd"], start["y"] + ground])
    hp = HorizonPlanner(model, limits, horizon, extra_steps=extra_steps)
    hp.prepare()    # every N's QP set up before the first apex
    steps, status = [], "max_steps"
    counters = new_counters()
    for _ in range(max_steps):
        if z[0] >= terr.length:
            status = "ok"
            break
        view = terr.crop(z[0], z[0] + horizon)
        e0 = model.exact_evaluations
        plan = hp.plan(z, view, terr.length, goal)
        counters["exact_evaluations_planning"] += model.exact_evaluations - e0
        counters["solves"] += plan.solves
        counters["sqp_iterations"] += plan.iterations
        counters["admm_iterations"] += plan.qp_iterations
        counters["osqp_solves"] += plan.osqp_solves
        if not plan.candidates:
            status = "no_plan"
            break
        executed = None
        for rank, cand in enumerate(plan.candidates):
            u, feet, apexes = hp.unpack(cand, z)
            final = cand.terminal == "final" and cand.N == 1
            res, check, evals = chk.check_step(z, u[0], apexes[1], terr, limits, beta, final,
                                               foothold=feet[0])
            counters["exact_evaluations_check"] += evals
            if check in chk.EXECUTABLE:
                executed = (cand, res, check, rank)
                break
        if executed is None:
            status = check
            break
        cand, res, check, rank = executed
        counters["repairs"] += check != "ok"
        counters["fallbacks"] += rank > 0
        counters["infeasible_plans"] += plan.fallback
        hp.previous = cand
        steps.append(step_record(z, res, plan.time_s, check, cand.N))
        steps[-1]["plan_feasible"] = not plan.fallback
        z = res.next_apex.copy()
        if progress is not None:
            progress(z[0], terr.length)
    success = (status == "ok" and bool(steps)
               and abs(z[1] - goal[0]) <= chk.FINAL_TOLERANCE
               and abs(z[2] - goal[1]) <= chk.FINAL_TOLERANCE)
    if status == "ok" and not success:
        status = "final_conditions_missed"
    return RunResult(success=success, status=status, planner=planner, horizon=float(horizon),
                     baseline=False, terrain=terr, start=start, steps=steps,
                     leg_length=float(leg_length), counters=counters,
                     extra_steps=extra_steps)
