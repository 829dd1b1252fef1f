"""The paper's full-horizon baseline: one NLP over the whole terrain.

The same formulation as a receding-horizon replan (``nlp.py``), with the
final condition at the end of the terrain and N about 15, solved once from
the apex at the start. A multi-start over every safe-region sequence of the
whole terrain is out of reach (their number grows exponentially with N), so
the baseline refines one start: the run of the receding-horizon planner on
the same terrain, whose footholds fix the sequence of safe intervals. The
plan is then executed step by step on the exact map, each step checked and,
where it misses the plan, repaired by Newton corrections of its controls
toward the planned apex (``check.py``), as in the receding loop.
"""
import time

import numpy as np

from .. import exact
from ..errors import SurrogateHopError
from . import check as chk
from . import regions
from .horizon import ARRIVAL_MARGIN, FEASIBLE_TOL, HorizonPlanner, QP_SETTINGS
from .nlp import FINAL, NV, PB, PT, THETA, V, X, XC, Y, HorizonNLP, Limits
from .receding import RunResult, make_model, run, step_record
from .sqp import SQPSolver

BASELINE_MAX_ITER = 200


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
                 leg_length=1.0, beta=exact.BETA, receding_result=None, progress=None):
    """Plan the whole terrain at once, then execute the plan with exact checks.

    Parameters
    ----------
    receding_result : RunResult, optional
        A successful receding-horizon run on ``terr`` to start from; run
        with the same planner (horizon 4) when not given.

    Returns
    -------
    RunResult
        ``baseline`` True; the first step carries the time of the one solve.
    """
    limits = limits or Limits()
    model = planner if hasattr(planner, "evaluate_into") else make_model(planner, surrogate, beta)
    name = getattr(model, "name", planner)
    rh = receding_result or run(terr, planner=model, horizon=4.0, start=start, limits=limits,
                                leg_length=leg_length, beta=beta)
    if not rh.success:
        raise SurrogateHopError(
            f"the full-horizon baseline starts from a receding-horizon run, and that run "
            f"did not arrive ({rh.status}); try another seed or terrain")
    start = dict(rh.start)
    ground = float(terr.blocks[0, 2])
    goal = (start["xd"], start["y"] + ground, start["y"])
    z0 = np.array([start["x"], start["xd"], start["y"] + ground])
    N = len(rh.steps)
    w0 = initial_guess(rh.steps, terr)
    seq = regions.sequence_of(terr, w0.reshape(N, NV)[:, XC], tol=chk.FOOTHOLD_TOLERANCE)
    if seq is None:
        raise SurrogateHopError("the receding-horizon footholds are not all in safe intervals; "
                                "cannot fix the baseline's sequence")

    t0 = time.perf_counter()
    nlp = HorizonNLP(N, model, limits, FINAL)
    target = dict(HorizonPlanner._band(goal), x=terr.length + ARRIVAL_MARGIN,
                  xd=goal[0], y=goal[1])
    nlp.set_problem(z0, terr, target, regions.foothold_boxes(terr, seq),
                    regions.clearances(terr, seq))
    solver = SQPSolver(nlp, max_iter=BASELINE_MAX_ITER, tol_opt=1e-5, tol_feas=1e-9,
                       hessian="exact", osqp_settings=QP_SETTINGS)
    res = solver.solve(np.clip(w0, nlp.xl, nlp.xu))
    solve_time = time.perf_counter() - t0
    counters = {"solves": 1, "sqp_iterations": res.iterations, "repairs": 0, "fallbacks": 0,
                "infeasible_plans": int(res.max_violation > 1e-4),
                "exact_evaluations_planning": 0, "exact_evaluations_check": 0,
                "sqp_status": res.status}
    # a solve that ended infeasible is no plan: keep its start, the receding run
    plan = res.x if res.max_violation <= FEASIBLE_TOL else w0
    counters["plan"] = "solved" if plan is res.x else "receding_start"
    W = plan.reshape(N, NV)
    steps, status, z = [], "ok", z0.copy()
    for i in range(N):
        u = W[i, THETA:PT + 1]
        planned = W[i, X:Y + 1]
        step, check, evals = chk.check_step(z, u, planned, terr, limits, beta,
                                            final=(i == N - 1), foothold=W[i, XC])
        counters["exact_evaluations_check"] += evals
        if check not in chk.EXECUTABLE:
            status = check
            break
        counters["repairs"] += check != "ok"
        steps.append(step_record(z, step, solve_time if i == 0 else None, check, N - i))
        z = step.next_apex.copy()
        if progress is not None:
            progress(z[0], terr.length)
    arrived = status == "ok" and z[0] >= terr.length
    if status == "ok" and not arrived:
        status = "not_arrived"
    success = (arrived and abs(z[1] - goal[0]) <= chk.FINAL_TOLERANCE
               and abs(z[2] - goal[1]) <= chk.FINAL_TOLERANCE)
    if arrived and not success:
        status = "final_conditions_missed"
    return RunResult(success=success, status=status, planner=name, horizon=float(terr.length),
                     baseline=True, terrain=terr, start=start, steps=steps,
                     leg_length=float(leg_length), counters=counters)
