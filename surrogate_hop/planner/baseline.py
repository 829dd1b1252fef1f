"""The paper's full-horizon baseline: one NLP over the whole terrain.

The same formulation as a receding-horizon replan (``nlp.py``), with the
final condition at the end of the terrain and N about 15, solved once from
the apex at the start. A multi-start over every safe-region sequence of the
whole terrain is out of reach (their number grows exponentially with N), so
the baseline refines a few starts: runs of the receding-horizon planner on
the same terrain with the previews of the paper's comparison, 4, 6 and 8
(START_HORIZONS), each of whose footholds fix a sequence of safe intervals
and N. Their refinements are local optima of the whole-terrain problem, and
the cheapest is kept: a refinement of the horizon-4 run alone is often dearer
than the horizon-8 run itself, which chose other stones. The plan is then
executed step by step on the exact map, each step checked and,
where it misses the plan, repaired by Newton corrections of its controls
toward the planned apex (``check.py``), as in the receding loop.

A plan made on the surrogate drifts from the exact map it is executed on
(about 1e-4 per step), and executed open loop the drift adds up: on stones
a late step lands in a ditch, on stairs the run misses the final speed and
height. So after each step the rest of the plan is solved again from the
apex actually reached, over the whole remaining terrain: the same NLP with
the same safe intervals and one step fewer, warm-started from the rest of
the plan (a shrinking horizon). It stays a full-horizon plan; the re-solves
only keep it on the real trajectory, and their MCOT is within rounding of
the first solve's. A re-solve that does not reach a feasible plan leaves
the previous plan's remaining steps in place.
"""
import time

import numpy as np

from .. import exact
from ..errors import SurrogateHopError
from . import check as chk
from . import regions
from .horizon import ARRIVAL_MARGIN, FEASIBLE_TOL, HorizonPlanner, QP_SETTINGS
from .nlp import FINAL, NV, PB, PT, THETA, V, X, XC, Y, HorizonNLP, Limits
from .receding import RunResult, make_model, new_counters, run, step_record
from .sqp import SQPSolver

BASELINE_MAX_ITER = 200
START_HORIZONS = (4.0, 6.0, 8.0)   # previews of the receding runs the baseline refines
BASELINE_RESOLVE_MAX_ITER = 50   # a re-solve starts from the rest of a plan: near its solution


def initial_guess(steps, view):
    """The decision vector of a run's executed steps (exact-map values)."""
    N = len(steps)
    w = np.empty(N * NV)
    W = w.reshape(N, NV)
    for i, s in enumerate(steps):
        theta, Pb, Pt = s["control"]
        x_c, h_c = s["foothold"]
        y = s["apex"][2]
        W[i, THETA], W[i, PB], W[i, PT] = theta, Pb, Pt
        W[i, XC] = x_c
        W[i, V] = np.sqrt(max(2.0 * (y - h_c - np.cos(theta)), 0.0))
        W[i, X:Y + 1] = s["next_apex"]
    return w


def run_baseline(terr, planner="surrogate", *, surrogate=None, start=None, limits=None,
                 leg_length=1.0, beta=exact.BETA, receding_results=None, progress=None,
                 extra_steps=0):
    """Plan the whole terrain at once, then execute the plan with exact checks.

    Parameters
    ----------
    receding_results : list of RunResult, optional
        Receding-horizon runs on ``terr`` to start from (those that did not
        arrive are skipped); by default runs with the same planner at each
        of START_HORIZONS, with ``extra_steps`` (see ``run``).

    Returns
    -------
    RunResult
        ``baseline`` True; the first step carries the time of the full
        solves, each later one the time of its re-solve. ``counters`` adds
        ``start_horizon`` (the preview of the run whose refinement was kept)
        and ``plan_cost`` (that plan's NLP cost).
    """
    limits = limits or Limits()
    model = planner if hasattr(planner, "evaluate_into") else make_model(planner, surrogate, beta)
    name = getattr(model, "name", planner)
    if receding_results is None:
        receding_results = [run(terr, planner=model, horizon=h, start=start, limits=limits,
                                leg_length=leg_length, beta=beta, extra_steps=extra_steps)
                            for h in START_HORIZONS]
    arrived = [r for r in receding_results if r.success]
    if not arrived:
        raise SurrogateHopError(
            "the full-horizon baseline starts from receding-horizon runs, and none arrived ("
            + ", ".join(f"horizon {r.horizon:g}: {r.status}" for r in receding_results)
            + "); try another seed or terrain")
    start = dict(arrived[0].start)
    ground = float(terr.blocks[0, 2])
    goal = (start["xd"], start["y"] + ground, start["y"])
    z0 = np.array([start["x"], start["xd"], start["y"] + ground])
    target = dict(HorizonPlanner._band(goal), x=terr.length + ARRIVAL_MARGIN,
                  xd=goal[0], y=goal[1])
    counters = new_counters()
    e0 = model.exact_evaluations
    regs = regions.Regions(terr)   # the whole terrain's, read once for every solve

    def solve(z, W_start, seq, max_iter):
        """Solve the last len(W_start) steps of a plan, on the last safe
        intervals of ``seq``, from the apex z; (plan rows, SQP result,
        whether the result is a usable plan)."""
        n = W_start.shape[0]
        rest = seq[-n:]
        nlp = HorizonNLP(n, model, limits, FINAL)
        nlp.set_target(z, terr, target)
        nlp.set_start(regs.start_bounds(rest, z[0]))
        solver = SQPSolver(nlp, max_iter=max_iter, tol_opt=1e-5, tol_feas=1e-9,
                           hessian="exact", osqp_settings=QP_SETTINGS)
        res = solver.solve(np.clip(W_start.reshape(-1), nlp.xl, nlp.xu))
        counters["solves"] += 1
        counters["sqp_iterations"] += res.iterations
        counters["admm_iterations"] += res.qp_iterations
        counters["osqp_solves"] += res.osqp_solves
        usable = res.max_violation <= FEASIBLE_TOL and np.isfinite(res.f)
        # a solve that ended infeasible is no plan: keep its start
        return (res.x.reshape(n, NV) if usable else W_start), res, usable

    t0 = time.perf_counter()
    best = None   # (cost, horizon, plan rows, safe-interval sequence)
    for rh in arrived:
        N = len(rh.steps)
        w0 = initial_guess(rh.steps, terr)
        seq = regs.sequence_of(w0.reshape(N, NV)[:, XC], tol=chk.FOOTHOLD_TOLERANCE)
        if seq is None:   # a repaired foothold just outside its interval
            continue
        W, res, usable = solve(z0, w0.reshape(N, NV), seq, BASELINE_MAX_ITER)
        if usable and (best is None or res.f < best[0]):
            best = (float(res.f), rh.horizon, W, seq)
    if best is None:
        raise SurrogateHopError(
            f"no full-horizon plan: the whole-terrain NLP found no feasible plan from the "
            f"{len(arrived)} receding run(s) that arrived")
    counters["plan_cost"], counters["start_horizon"], W, seq = best
    solve_time = time.perf_counter() - t0
    N = W.shape[0]
    steps, status, z = [], "ok", z0.copy()
    for i in range(N):
        if i:
            t0 = time.perf_counter()
            W, _, usable = solve(z, W[1:], seq, BASELINE_RESOLVE_MAX_ITER)
            counters["infeasible_plans"] += not usable
            solve_time = time.perf_counter() - t0
        u = W[0, THETA:PT + 1]
        planned = W[0, X:Y + 1]
        step, check, evals = chk.check_step(z, u, planned, terr, limits, beta,
                                            final=(i == N - 1), foothold=W[0, XC])
        counters["exact_evaluations_check"] += evals
        if check not in chk.EXECUTABLE:
            status = check
            break
        counters["repairs"] += check != "ok"
        steps.append(step_record(z, step, solve_time, check, N - i))
        z = step.next_apex.copy()
        if progress is not None:
            progress(z[0], terr.length)
    counters["exact_evaluations_planning"] = model.exact_evaluations - e0
    arrived = status == "ok" and z[0] >= terr.length
    if status == "ok" and not arrived:
        status = "not_arrived"
    success = (arrived and abs(z[1] - goal[0]) <= chk.FINAL_TOLERANCE
               and abs(z[2] - goal[1]) <= chk.FINAL_TOLERANCE)
    if arrived and not success:
        status = "final_conditions_missed"
    return RunResult(success=success, status=status, planner=name, horizon=float(terr.length),
                     baseline=True, terrain=terr, start=start, steps=steps,
                     leg_length=float(leg_length), counters=counters,
                     extra_steps=int(extra_steps))
