"""Where a replan's time goes: its SQP iterations, and each iteration's
QP solves (by the path that solved them), Newton Hessians and evaluations.

Runs the surrogate planner on the given terrains with timers wrapped
around three methods of `sqp.SQPSolver` (`_solve_qp_data`, the QP solve by
any path; `_set_exact_hessian`; `_evaluate`, the NLP at a point) and
around `horizon.HorizonPlanner.plan`. The three parts are disjoint; "the
rest" is the replan time less their sum: the SQP loop's own Python, line
searches and tests, the regions' sequences and cold starts. The timers
themselves cost a little, so the replan times here run a little above
`bench/planner.py`'s; the iteration and QP counts are the same.

A QP is solved by the first of these that works (`sqp.py`, module
docstring): with `active_set_first` (not the planner's setting now), the
active-set solve on its warm start's active set and, for a restoration
QP, the primal active-set method from p = 0; the dual active-set method
(Goldfarb-Idnani, `dualqp.py`), which may also prove it inconsistent;
OSQP's ADMM to 1e-3, then the active-set solve from ADMM's point; ADMM on
to 1e-5.

    python bench/replan_time.py [--seeds 0 1 2 3 4 5 6 7 8 9] [--kinds stones stairs mixed]
"""
import argparse
import time
from collections import Counter

import numpy as np

from surrogate_hop.planner import horizon, make_model, run, sqp, warm_up
from surrogate_hop.terrain import Terrain

_SOLVED = sqp._QP_SOLVED


def instrument():
    """Wrap the methods; returns (counts, seconds) Counters keyed by part,
    and the per-replan list of (time s, SQP iterations)."""
    counts, seconds, replans = Counter(), Counter(), []

    def timed(name, method):
        def wrapper(self, *args, **kwargs):
            t0 = time.perf_counter()
            out = method(self, *args, **kwargs)
            counts[name] += 1
            seconds[name] += time.perf_counter() - t0
            return out
        return wrapper

    solve_qp_data = sqp.SQPSolver._solve_qp_data

    def qp(self, p_ws, y_ws, P, jd, polish=True, matrices=True, p_feasible=None):
        warm, primal, finished = (self.warm_active_set_solves, self.primal_active_set_solves,
                                  self.active_set_solves)
        dual = dict(self.dual_verdicts)
        admm = self._n_qp_iter
        t0 = time.perf_counter()
        out = solve_qp_data(self, p_ws, y_ws, P, jd, polish, matrices, p_feasible)
        dt = time.perf_counter() - t0
        kind = "restoration" if p_feasible is not None else "ordinary"
        if self.primal_active_set_solves > primal:
            path = "primal active set from p = 0"
        elif self.warm_active_set_solves > warm:
            path = "active set of the warm start"
        elif self.dual_verdicts[sqp.DUAL_SOLVED] > dual[sqp.DUAL_SOLVED]:
            path = "dual active set"
        elif self.dual_verdicts[sqp.DUAL_INFEASIBLE] > dual[sqp.DUAL_INFEASIBLE]:
            path = "dual active set: inconsistent"
        elif self.active_set_solves > finished:
            path = "ADMM to 1e-3, then active set"
        elif out[0] == _SOLVED:
            path = "ADMM to 1e-5"
        elif out[0] in sqp._QP_INFEASIBLE:
            path = "ADMM: inconsistent"
        else:
            path = "ADMM: unfinished"
        key = f"QP {kind}: {path}"
        counts[key] += 1
        seconds[key] += dt
        counts[key + " (ADMM)"] += self._n_qp_iter - admm
        return out

    plan = horizon.HorizonPlanner.plan

    def timed_plan(self, *args):
        out = plan(self, *args)
        replans.append((out.time_s, out.iterations))
        return out

    sqp.SQPSolver._solve_qp_data = qp
    sqp.SQPSolver._set_exact_hessian = timed("Newton Hessian (second derivatives, "
                                             "convexification)",
                                             sqp.SQPSolver._set_exact_hessian)
    sqp.SQPSolver._evaluate = timed("NLP evaluations (surrogate, rows, Jacobian)",
                                    sqp.SQPSolver._evaluate)
    horizon.HorizonPlanner.plan = timed_plan
    return counts, seconds, replans


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--kinds", nargs="+", default=["stones", "stairs", "mixed"])
    args = ap.parse_args()
    model = make_model("surrogate")
    warm_up(model)
    counts, seconds, replans = instrument()
    for kind in args.kinds:
        for seed in args.seeds:
            run(Terrain.generate(kind, seed=seed), planner=model)
    # the warm-up's replans ran before the timers: none are counted
    t = np.array([r[0] for r in replans])
    its = np.array([r[1] for r in replans])
    total = t.sum()
    n = t.size
    print(f"{len(args.kinds) * len(args.seeds)} runs, {n} replans; per replan: "
          f"median {1e3 * np.median(t):.2f} ms, mean {1e3 * t.mean():.2f} ms; "
          f"SQP iterations median {np.median(its):.0f}, mean {its.mean():.1f}, "
          f"p99 {np.percentile(its, 99):.0f}; "
          f"{1e6 * total / max(its.sum(), 1):.0f} us per SQP iteration\n")
    print("| part | calls per replan | us per call | share of replan time | ADMM iterations per call |")
    print("| --- | --- | --- | --- | --- |")
    for k in sorted(seconds, key=lambda k: -seconds[k]):
        admm = counts.get(k + " (ADMM)")
        print(f"| {k} | {counts[k] / n:.2f} | {1e6 * seconds[k] / counts[k]:.0f} | "
              f"{100 * seconds[k] / total:.1f} % | "
              f"{'' if admm is None else f'{admm / counts[k]:.0f}'} |")
    rest = total - sum(seconds.values())
    print(f"| the rest (the SQP loop's Python, line searches, tests, regions) | | | "
          f"{100 * rest / total:.1f} % | |")


if __name__ == "__main__":
    main()
