"""The multi-start's two stops, simulated: how many SQP iterations they
would cut, and how often a replan would lose its cheapest plan, for each
setting.

Runs the surrogate planner with both stops off and records, for every
start of every replan: its final cost, whether it is usable, its SQP
iterations, the relative violation and cost at every iterate, and at
every solved ordinary QP the dominance test's two numbers (the point's
relative violation, and its cost less the QP model's promised decrease).
Then it replays each replan's starts in order with the rules of `sqp.py`
and `horizon.py` at other settings:

- "dominated" (cost_bound, DOMINATED_FEAS, DOMINANCE_MARGIN): at a solved
  QP's point within the violation bound, the cost less the model's
  decrease above the best plan so far plus the margin;
- "unpromising" (cost_ceiling, CEILING_AFTER, UNPROMISING_MARGIN): from
  that iteration on, at a point farther than DOMINATED_FEAS from
  feasible, the cost above the best plan so far plus the margin;

and with the starts in other orders (the planner's, the larger N first
and the warm start first within it; the warm start first whatever its N;
and the cheapest plan first, which no planner knows).

    python bench/dominance.py [--seeds 0 1 2 3 4 5 6 7 8 9]
"""
import argparse
import math

import numpy as np

from surrogate_hop.planner import horizon, make_model, run, sqp, warm_up
from surrogate_hop.terrain import Terrain

FEAS = (1e-3, 1e-2, 3e-2, 1e-1)
MARGINS = (0.0, 0.01, 0.02, 0.05)
CEILING_MARGINS = (0.3, 0.4, 0.5, 0.6, 0.7)
CEILING_AFTER = (0, 1, 2)
# the planner's settings, before record() turns the stops off
DOMINANCE_MARGIN, UNPROMISING_MARGIN = horizon.DOMINANCE_MARGIN, horizon.UNPROMISING_MARGIN


def record(seeds):
    """Per replan (each `_solve_all`), its starts in the planner's order, each
    a dict: cost f, usable, iterations, N, warm, iterates [(violation,
    cost)], dominance tests [(iterate, violation, bound)]."""
    horizon.DOMINANCE_MARGIN = horizon.UNPROMISING_MARGIN = math.inf   # both stops off
    current, starts, replans = [None], [], []
    line_search, solve = sqp.SQPSolver._line_search, sqp.SQPSolver.solve
    solve_all = horizon.HorizonPlanner._solve_all

    def traced_line_search(self, x, p, phi0, slope, mu):
        # one call per iteration that reached a step, at its point x
        trace = current[0]
        if trace is not None:
            _, _, c, _ = self.problem.evaluate(x)
            f = phi0 - mu * self._violation_l1(c)
            trace["iterates"].append((self._feasibility(c), f))
            # _soc_data is set just before, for a solved ordinary QP only:
            # the QPs the dominance test reads
            if self._soc_data is not None:
                g = self._soc_data[0]
                model = float(g.dot(p) + 0.5 * p.dot(self._B.dot(p)))
                trace["tests"].append((len(trace["iterates"]) - 1,
                                       self._feasibility(c), f + min(model, 0.0)))
        return line_search(self, x, p, phi0, slope, mu)

    def traced_solve(self, x0, y0=None):
        current[0] = {"iterates": [], "tests": []}
        res = solve(self, x0, y0)
        trace, current[0] = current[0], None
        trace.update(f=float(res.f), usable=res.max_violation <= horizon.FEASIBLE_TOL,
                     iterations=res.iterations, N=self.problem.N)
        starts.append(trace)
        return res

    def traced_solve_all(self, plan, *args):
        starts.clear()
        n0 = len(plan.tried)
        solve_all(self, plan, *args)
        for start, cand in zip(starts, plan.tried[n0:]):
            start["warm"] = cand.warm
        replans.append(list(starts))

    sqp.SQPSolver._line_search = traced_line_search
    sqp.SQPSolver.solve = traced_solve
    horizon.HorizonPlanner._solve_all = traced_solve_all
    model = make_model("surrogate")
    warm_up(model)
    replans.clear()
    for kind in ("stones", "stairs", "mixed"):
        for seed in seeds:
            run(Terrain.generate(kind, seed=seed), planner=model)
    horizon.DOMINANCE_MARGIN, horizon.UNPROMISING_MARGIN = DOMINANCE_MARGIN, UNPROMISING_MARGIN
    sqp.SQPSolver._line_search, sqp.SQPSolver.solve = line_search, solve
    horizon.HorizonPlanner._solve_all = solve_all
    return replans


def replay(replans, feas=sqp.DOMINATED_FEAS, margin=DOMINANCE_MARGIN,
           ceiling=math.inf, after=sqp.CEILING_AFTER, order=None):
    """(share of SQP iterations cut, replans that lose their cheapest plan,
    the largest such loss) with the stops at these settings and the starts
    in ``order`` (a sort key; None: as the planner solved them)."""
    total = sum(s["iterations"] for starts in replans for s in starts)
    cut, lost, worst = 0, 0, 0.0
    for starts in replans:
        cheapest = min((s["f"] for s in starts if s["usable"]), default=math.inf)
        best = math.inf
        for s in (starts if order is None else sorted(starts, key=order)):
            stop = None
            if math.isfinite(best):
                for k, (violation, f) in enumerate(s["iterates"]):
                    if k >= after and violation > sqp.DOMINATED_FEAS and \
                            f > best + ceiling * abs(best):
                        stop = k
                        break
                for k, violation, bound in s["tests"]:
                    if violation <= feas and bound > best + margin * abs(best):
                        stop = k + 1 if stop is None else min(stop, k + 1)
                        break
            if stop is not None:
                cut += max(s["iterations"] - stop, 0)
            elif s["usable"]:
                best = min(best, s["f"])
        if best > cheapest * (1.0 + 1e-12):
            lost, worst = lost + 1, max(worst, best / cheapest - 1.0)
    return cut / total, lost, worst


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    args = ap.parse_args()
    replans = record(args.seeds)
    n_starts = sum(len(s) for s in replans)
    print(f"{len(replans)} replans, {n_starts} starts (stones, stairs, mixed; "
          f"seeds {' '.join(map(str, args.seeds))})")
    unpromising = dict(ceiling=UNPROMISING_MARGIN)

    def row(cells, result):
        share, lost, worst = result
        print("| " + " | ".join(cells) + f" | {100 * share:.1f} % | {lost} | {100 * worst:.1f} % |")

    print("\nThe dominance stop alone:\n")
    print("| relative violation at most | margin | SQP iterations cut | "
          "replans that lose their cheapest plan | largest loss |")
    print("| --- | --- | --- | --- | --- |")
    for feas in FEAS:
        for margin in MARGINS:
            row([f"{feas:g}", f"{100 * margin:g} %"], replay(replans, feas, margin))
    print("\nWith the dominance stop as set, the \"unpromising\" stop:\n")
    print("| from iteration | margin | SQP iterations cut | "
          "replans that lose their cheapest plan | largest loss |")
    print("| --- | --- | --- | --- | --- |")
    for after in CEILING_AFTER:
        for ceiling in CEILING_MARGINS:
            row([str(after), f"{100 * ceiling:g} %"],
                replay(replans, ceiling=ceiling, after=after))
    print("\nBoth stops as set, the starts in other orders:\n")
    print("| order | SQP iterations cut | replans that lose their cheapest plan | "
          "largest loss |")
    print("| --- | --- | --- | --- |")
    orders = {"the planner's (the larger N first, the warm start first within it)": None,
              "the warm start first whatever its N, then the larger N": lambda s: not s["warm"],
              "the cheapest plan first": lambda s: s["f"] if s["usable"] else math.inf}
    for name, order in orders.items():
        row([name], replay(replans, order=order, **unpromising))


if __name__ == "__main__":
    main()
