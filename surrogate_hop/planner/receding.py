"""The receding-horizon loop: replan at every apex, check the first step on
the exact map, execute it on the exact map, repeat until x >= D.
"""
import dataclasses
import gc
import math
from dataclasses import dataclass, field

import numpy as np

from .. import checks, exact
from ..errors import SurrogateHopError
from . import check as chk
from . import recovery, regions, sqp, tightening
from .horizon import HorizonPlanner
from .model import ExactModel, SurrogateModel
from .nlp import Limits
from .options import PlannerOptions
from .plant import Plant

GRAVITY = 9.81          # m/s^2, for the real-time budget of a hopper of given leg length
MAX_EXTRA_STEPS = 2     # the first doubles the replan time; a second gained nothing on seeds 0-9
MAX_HORIZON = 30.0      # previews past this plan NLPs of 30 steps and more: minutes a replan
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
    plant: Plant = field(default_factory=Plant)
    options: PlannerOptions = field(default_factory=PlannerOptions)
    status_detail: str = None    # what stopped a failed run (the check's or the plant's status)
    failed_step: dict = None     # the step on which the plant fell, if it did
    final_error: list = None     # the arrival apex's speed and height less the goal's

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
        budgets = np.array([(s["touchdown_time"] or 0.0) * unit for s in self.steps])
        times = np.array([s["plan_time_s"] or 0.0 for s in self.steps])
        return {"leg_length_m": self.leg_length, "time_unit_s": unit,
                "budget_s": _stats(budgets), "missed": int(np.sum(times > budgets))}

    def to_dict(self):
        """The run record (API.md): strict JSON, None where a number is
        undefined (the MCOT of a run with no step)."""
        t = self.plan_times()
        return {
            "success": bool(self.success), "status": self.status,
            "status_detail": self.status_detail,
            "planner": self.planner, "horizon": self.horizon, "extra_steps": self.extra_steps,
            "baseline": self.baseline,
            "plant": self.plant.to_dict(), "options": self.options.to_dict(),
            "terrain": {"blocks": self.terrain.blocks.tolist(), "length": self.terrain.length},
            "start": dict(self.start), "steps": self.steps, "failed_step": self.failed_step,
            "final_error": self.final_error,
            "distance": self.distance, "energy": self.energy,
            "mcot": _none_if_nan(self.mcot),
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
    with no feasible plan, recovery steps (``planner/recovery.py``), steps
    executed although their next apex was not viable (no viable one), and
    exact-map steps spent planning, checking and recovering."""
    return {"solves": 0, "sqp_iterations": 0, "admm_iterations": 0, "osqp_solves": 0,
            "repairs": 0, "fallbacks": 0, "infeasible_plans": 0, "recoveries": 0,
            "fragile_steps": 0,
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
    recovery.viable(np.array([START["x"], START["xd"], START["y"]]), terr, Limits(), (0.0, 0.0))
    exact.step(np.array([START["x"], START["xd"], START["y"]]),
               np.array([np.radians(15.0), 1.0, 1.0]), terr)
    gc.freeze()


def _floats(a):
    """A list of floats for JSON, None for NaN."""
    return [_none_if_nan(v) for v in a]


def step_record(z0, res, plan_time, check, planner_N, done=None, next_apex=None,
                disturbance=(0.0, 0.0), executor=None, edge_distance=None):
    """One executed step for the run record.

    ``res`` is the checked step (nominal exact map); ``done`` what the plant
    did with its controls (``res`` itself for the nominal plant), and
    ``next_apex`` the apex measured after it (the plant's, plus noise and
    pushes). The foothold, energy and next apex are the plant's."""
    done = res if done is None else done
    next_apex = done.next_apex if next_apex is None else next_apex
    executed = res.control if executor is None else executor.executed_control(res.control)
    return {
        "apex": _floats(z0),
        "control": _floats(res.control),
        "executed_control": _floats(executed),
        "foothold": _floats(done.foothold),
        "edge_distance": _none_if_nan(edge_distance),
        "energy": _none_if_nan(done.energy),
        "energy_parts": _floats(done.energy_parts),
        "next_apex": _floats(next_apex),
        "disturbance": _floats(disturbance),
        "plan_steps": int(planner_N),
        "plan_time_s": None if plan_time is None else float(plan_time),
        "check": check,
        "plant_status": done.status_name,
        "touchdown_time": _none_if_nan(res.t_touchdown),
    }


def _none_if_nan(v):
    return float(v) if v is not None and math.isfinite(v) else None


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
    horizon = checks.real_number(horizon, "horizon", 0.0, MAX_HORIZON, lo_open=True,
                                 hint="the preview must be a positive distance (a preview of "
                                      "d plans up to d / D_min steps at once)")
    if horizon < limits.step_length[0]:
        raise SurrogateHopError(f"horizon {horizon} is shorter than the shortest step "
                                f"{limits.step_length[0]}: nothing to plan")
    leg_length = checks.real_number(leg_length, "leg length", 0.0, 100.0, lo_open=True,
                                    hint="in metres")
    return float(horizon), float(leg_length), check_extra_steps(extra_steps)


def check_start(start, model, terr):
    """The start apex {"x", "xd", "y"} as floats: above the first block, its
    speed inside the model's sampled domain, its height above the first
    block's top enough for a foot to reach it; SurrogateHopError naming
    the bad one."""
    if not isinstance(start, dict) or set(start) != {"x", "xd", "y"}:
        raise SurrogateHopError(f"start must be a dict with keys x, xd, y, got {start!r}")
    lo, hi = float(model.domain_low[0]), float(model.domain_high[0])
    return {"x": checks.real_number(start["x"], "start x", 0.0, float(terr.blocks[0, 1]),
                                    hint="the start apex lies above the first block"),
            "xd": checks.real_number(start["xd"], "start xd", lo, hi,
                                     hint="the planner's model is sampled there"),
            "y": checks.real_number(start["y"], "start y", 1.0, 3.0,
                                    hint="height above the first block's top")}


def run(terr, planner="surrogate", horizon=4.0, *, surrogate=None, start=None,
        limits=None, leg_length=1.0, beta=exact.BETA, max_steps=None, progress=None,
        extra_steps=0, plant=None, options=None):
    """Traverse ``terr`` with the receding-horizon planner.

    Parameters
    ----------
    terr : Terrain
    planner : {"surrogate", "exact"} or a step model
        The step model inside the NLP (a name, or a model object of
        ``planner/model.py``).
    horizon : float
        Preview distance d.
    surrogate : Surrogate or path, optional
        Default: the shipped surrogate.
    start : dict, optional
        Start apex {"x", "xd", "y"}, y measured above the first block's top;
        the run must end with the same xd and y.
    leg_length : float
        Leg length in metres, for the real-time budget only.
    beta : float
        The leg gain of the planner's exact map and of its check.
    max_steps : int, optional
        Overrides ``options.max_steps``.
    progress : callable, optional
        Called with (x, length) after every step.
    extra_steps : int
        Receding plans of up to this many more steps than the preview's
        floor(d / D_min) are solved too (``HorizonPlanner.problems``).
    plant : Plant, optional
        What executes each checked step; default the nominal exact map.
    options : PlannerOptions, optional
        Back-offs, recovery and the step cap.

    Returns
    -------
    RunResult
    """
    limits = limits or Limits()
    plant = Plant() if plant is None else plant
    options = PlannerOptions() if options is None else options
    if not isinstance(plant, Plant):
        raise SurrogateHopError(f"plant must be a planner.Plant, got {type(plant).__name__}")
    if not isinstance(options, PlannerOptions):
        raise SurrogateHopError(f"options must be a planner.PlannerOptions, "
                                f"got {type(options).__name__}")
    if max_steps is not None:
        options = dataclasses.replace(options, max_steps=max_steps)
    horizon, leg_length, extra_steps = check_options(horizon, leg_length, extra_steps, limits)
    model = planner if hasattr(planner, "evaluate_into") else make_model(planner, surrogate, beta)
    planner = getattr(model, "name", planner)
    start = check_start(START if start is None else start, model, terr)
    ground = float(terr.blocks[0, 2])
    goal = (start["xd"], start["y"] + ground, start["y"])  # speed, height, height above ground
    z = np.array([start["x"], start["xd"], start["y"] + ground])
    hp = HorizonPlanner(model, limits, horizon, extra_steps=extra_steps, options=options)
    hp.prepare()    # every N's QP set up before the first apex
    executor = plant.start()
    nominal = plant.nominal     # then the checked step is what the plant does
    errors = tightening.DisturbanceEstimate()
    steps, status, detail, failed = [], "max_steps", None, None
    counters = new_counters()
    for _ in range(options.step_cap(terr.length, limits)):
        if z[0] >= terr.length:
            status = "ok"
            break
        view = terr.crop(z[0], z[0] + horizon)
        e0 = model.exact_evaluations
        sigma = errors.sigma
        margin = tightening.viability_margin(options, sigma)
        plan = hp.plan(z, view, terr.length, goal, tightening.backoffs(options, sigma))
        counters["exact_evaluations_planning"] += model.exact_evaluations - e0
        counters["solves"] += plan.solves
        counters["sqp_iterations"] += plan.iterations
        counters["admm_iterations"] += plan.qp_iterations
        counters["osqp_solves"] += plan.osqp_solves
        choice = choose_step(hp, plan, z, terr, limits, beta, goal, options, margin, counters)
        if choice.result is None:
            status = "no_safe_step" if options.recovery else choice.refusal
            detail = choice.refusal
            break
        res, check = choice.result, choice.check
        hp.previous = choice.candidate     # None after a recovery: nothing to shift
        plan_steps = choice.candidate.N if choice.candidate is not None else 0
        if nominal:
            done, z_next, disturbance = res, res.next_apex.copy(), np.zeros(2)
        else:
            done, z_next, disturbance = executor.execute(z, res.control, terr)
        record = step_record(z, res, plan.time_s, check, plan_steps, done, z_next,
                             disturbance, executor, chk.edge_distance(terr, done.foothold[0]))
        record["plan_feasible"] = not plan.fallback and choice.candidate is not None
        if check == "recovery":
            record["recovery_before"] = choice.refusal
        if not done.success:
            # the plant fell: what it did is recorded, but it is no step taken
            status, detail, failed = "fell", done.status_name, record
            break
        steps.append(record)
        errors.add(res.next_apex, z_next)
        z = z_next
        if progress is not None:
            progress(z[0], terr.length)
    # The last step's check held it to the goal speed and height on the
    # nominal map. The nominal plant must meet them too; a perturbed one
    # cannot be asked to (its noise comes after the last step): it succeeds
    # by arriving, and its final apex error is recorded.
    success = status == "ok" and bool(steps)
    if success and nominal:
        success = (abs(z[1] - goal[0]) <= chk.FINAL_TOLERANCE
                   and abs(z[2] - goal[1]) <= chk.FINAL_TOLERANCE)
    if status == "ok" and not success:
        status = "final_conditions_missed"
    final_error = ([float(z[1] - goal[0]), float(z[2] - goal[1])]
                   if status in ("ok", "final_conditions_missed") else None)
    return RunResult(success=success, status=status, planner=planner, horizon=float(horizon),
                     baseline=False, terrain=terr, start=start, steps=steps,
                     leg_length=float(leg_length), counters=counters,
                     extra_steps=extra_steps, plant=plant, options=options,
                     status_detail=detail, failed_step=failed, final_error=final_error)


@dataclass
class Choice:
    """The step to execute at an apex, and how it was chosen."""
    result: object          # exact.StepResult on the nominal map: what the check ran
    check: str              # the check's verdict, or "recovery"
    candidate: object       # the plan it is the first step of (None: a recovery step)
    refusal: str = None     # why no plan's first step was taken (a recovery's reason, or a stop's)


def choose_step(hp, plan, z, terr, limits, beta, goal, options, margin, counters):
    """The step to execute at apex ``z`` (a Choice whose result is None
    where no step is safe, with the last refusal).

    The plans' first steps go through the exact check, cheapest first. The
    first that passes and leaves a next apex viable under ``margin``
    (``recovery.viable``: with a zero margin, a safe foothold from the next
    apex itself) is taken.
    Where none passes, or none that passes is viable, a recovery step is
    searched (viable under the margin in the second case); where there is
    none, the cheapest step that passed is taken all the same."""
    refusal = "no_plan" if not plan.candidates else None
    fragile = None
    for rank, cand in enumerate(plan.candidates):
        u, feet, apexes = hp.unpack(cand, z)
        final = cand.terminal == "final" and cand.N == 1
        res, check, evals = chk.check_step(z, u[0], apexes[1], terr, limits, beta, final,
                                           foothold=feet[0])
        counters["exact_evaluations_check"] += evals
        if check not in chk.EXECUTABLE:
            refusal = check
            continue
        taken = Choice(res, check, cand)
        if not recovery.viable(res.next_apex, terr, limits, margin):
            fragile = fragile or taken
            continue
        return _count(taken, rank, plan, counters)
    if options.recovery:
        rec = _recover(hp, z, terr, limits, beta, goal, margin if fragile else None)
        if rec is not None:
            counters["recoveries"] += 1
            counters["exact_evaluations_check"] += rec.tried
            return Choice(rec.result, "recovery", None,
                          "not_viable" if fragile else refusal)
    if fragile is not None:
        counters["fragile_steps"] += 1     # no viable step at all: the plan's is the best left
        return _count(fragile, plan.candidates.index(fragile.candidate), plan, counters)
    return Choice(None, None, None, refusal)


def _count(choice, rank, plan, counters):
    counters["repairs"] += choice.check != "ok"
    counters["fallbacks"] += rank > 0
    counters["infeasible_plans"] += plan.fallback
    return choice


def _recover(hp, z, terr, limits, beta, goal, margin=None):
    """:func:`recovery.search` from ``z``, its candidates' next apexes
    judged by whether ``hp`` finds a plan from them (and, with ``margin``,
    whether they are viable under that disturbance: then None if none
    is)."""
    def plannable(apex):
        if apex[0] >= terr.length:
            return True
        view = terr.crop(apex[0], apex[0] + hp.horizon)
        keep, hp.previous = hp.previous, None
        try:
            return bool(hp.plan(apex, view, terr.length, goal).candidates)
        finally:
            hp.previous = keep
    return recovery.search(z, terr, limits, goal, beta, plannable, margin)
