"""The dominance stop, simulated: how many SQP iterations it would cut, and
how often a replan would lose its cheapest plan, for each threshold.

Runs the surrogate planner with the stop off, records at every solved
ordinary QP of every start the test's two numbers (the point's relative
violation and its cost less the QP model's promised decrease), then replays
each replan's starts in order with the rule of `sqp.py` (cost_bound,
DOMINATED_FEAS) and `horizon.py` (DOMINANCE_MARGIN) at other settings.

    python bench/dominance.py [--seeds 0 1 2 3 4 5 6 7 8 9]
"""
import argparse

import numpy as np

from surrogate_hop.planner import horizon, make_model, run, sqp, warm_up
from surrogate_hop.terrain import Terrain

FEAS = (1e-3, 1e-2, 3e-2, 1e-1)
MARGINS = (0.0, 0.01, 0.02, 0.05)


def record(seeds):
    """Per replan (each `_solve_all`), its starts in order: final cost,
    usable, SQP iterations and the test's (violation, bound) per solved QP."""
    horizon.DOMINANCE_MARGIN = float("inf")     # the stop off
    trace, starts, replans = [None], [], []
    line_search, solve = sqp.SQPSolver._line_search, sqp.SQPSolver.solve
    solve_all = horizon.HorizonPlanner._solve_all

    def traced_line_search(self, x, p, phi0, slope, mu):
        # _soc_data is set just before, for a solved ordinary QP only: the
        # QPs the dominance test reads
        if trace[0] is not None and self._soc_data is not None:
            g, c, _, _ = self._soc_data
            f = phi0 - mu * self._violation_l1(c)
            model = float(g.dot(p) + 0.5 * p.dot(self._B.dot(p)))
            trace[0].append((self._feasibility(c), f + min(model, 0.0)))
        return line_search(self, x, p, phi0, slope, mu)

    def traced_solve(self, x0, y0=None):
        trace[0] = []
        res = solve(self, x0, y0)
        starts.append((float(res.f), res.max_violation <= horizon.FEASIBLE_TOL,
                       res.iterations, trace[0]))
        trace[0] = None
        return res

    def traced_solve_all(self, *args):
        starts.clear()
        solve_all(self, *args)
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
    return replans


def replay(replans, feas, margin):
    """(share of SQP iterations cut, replans that lose their cheapest plan,
    the largest such loss)."""
    total = sum(it for starts in replans for _, _, it, _ in starts)
    cut, lost, worst = 0, 0, 0.0
    for starts in replans:
        best = np.inf
        for f, usable, iterations, tests in starts:
            stopped = False
            if np.isfinite(best):
                for k, (violation, bound) in enumerate(tests):
                    if violation <= feas and bound > best * (1.0 + margin):
                        stopped, cut = True, cut + iterations - (k + 1)
                        if usable and f < best:
                            lost, worst = lost + 1, max(worst, best / f - 1.0)
                        break
            if usable and not stopped:
                best = min(best, f)
    return cut / total, lost, worst


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    args = ap.parse_args()
    replans = record(args.seeds)
    n_starts = sum(len(s) for s in replans)
    print(f"{len(replans)} replans, {n_starts} starts (stones, stairs, mixed; "
          f"seeds {' '.join(map(str, args.seeds))})")
    print()
    print("| relative violation at most | margin | SQP iterations cut | "
          "replans that lose their cheapest plan | largest loss |")
    print("| --- | --- | --- | --- | --- |")
    for feas in FEAS:
        for margin in MARGINS:
            share, lost, worst = replay(replans, feas, margin)
            print(f"| {feas:g} | {100 * margin:g} % | {100 * share:.1f} % | {lost} | "
                  f"{100 * worst:.1f} % |")


if __name__ == "__main__":
    main()
