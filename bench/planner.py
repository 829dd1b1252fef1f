"""Benchmark: whole receding-horizon runs, surrogate planner against the
exact-map planner, on the same terrains in one run.

    python bench/planner.py [--seeds 0 1 2] [--kinds stones stairs mixed] [--planners surrogate exact]
    python bench/planner.py --seeds $(seq 0 49) --planners surrogate --json runs.json

Prints one row per run and a summary per planner (success, MCOT, replan
time median / p99, exact checks that needed repair, SQP and ADMM iterations
per replan), as markdown; --json
also writes every run's numbers (after each run, so an interrupted
benchmark keeps what it measured).
"""
import argparse
import json
import os
import platform
import time

import numpy as np

from surrogate_hop.planner import make_model, run, warm_up
from surrogate_hop.terrain import Terrain


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--kinds", nargs="+", default=["stones", "stairs", "mixed"])
    ap.add_argument("--planners", nargs="+", default=["surrogate", "exact"])
    ap.add_argument("--horizon", type=float, default=4.0)
    ap.add_argument("--extra-steps", type=int, default=0,
                    help="receding plans of up to this many more steps (planner.run)")
    ap.add_argument("--json", help="write every run's numbers here")
    args = ap.parse_args()
    records = []

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    print()
    print("| terrain | seed | planner | arrived | steps | MCOT | replan median | replan p99 | repairs | infeasible plans | wall |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    summary = {p: {"ok": 0, "n": 0, "times": [], "mcot": [], "sqp": 0, "admm": 0}
               for p in args.planners}
    models = {p: make_model(p) for p in args.planners}
    for model in models.values():
        warm_up(model)    # kernels loaded before the first timed replan
    for kind in args.kinds:
        for seed in args.seeds:
            terr = Terrain.generate(kind, seed=seed)
            for name in args.planners:
                t = time.perf_counter()
                res = run(terr, planner=models[name], horizon=args.horizon,
                          extra_steps=args.extra_steps)
                wall = time.perf_counter() - t
                times = res.plan_times()
                s = summary[name]
                s["n"] += 1
                s["ok"] += res.success
                s["times"] += list(times)
                s["sqp"] += res.counters["sqp_iterations"]
                s["admm"] += res.counters["admm_iterations"]
                if res.success:
                    s["mcot"].append(res.mcot)
                records.append({"kind": kind, "seed": seed, "planner": name,
                                "success": bool(res.success), "status": res.status,
                                "steps": len(res.steps), "mcot": res.mcot,
                                "plan_times_s": [float(t) for t in times],
                                "counters": res.counters, "wall_s": wall})
                if args.json:
                    with open(args.json, "w") as fh:
                        json.dump(records, fh, indent=1)
                print(f"| {kind} | {seed} | {name} | {res.success if res.success else res.status} | "
                      f"{len(res.steps)} | {res.mcot:.4f} | {1e3 * np.median(times):.1f} ms | "
                      f"{1e3 * np.percentile(times, 99):.1f} ms | {res.counters['repairs']} | "
                      f"{res.counters['infeasible_plans']} | {wall:.1f} s |", flush=True)
    print()
    # the iteration counts are deterministic: unlike the times, they compare
    # across runs and machines
    print("| planner | arrived | mean MCOT (arrived) | replan median | replan p99 | "
          "SQP iterations / replan | ADMM iterations / replan |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, s in summary.items():
        t = np.array(s["times"])
        print(f"| {name} | {s['ok']}/{s['n']} | "
              f"{np.mean(s['mcot']) if s['mcot'] else float('nan'):.4f} | "
              f"{1e3 * np.median(t):.1f} ms | {1e3 * np.percentile(t, 99):.1f} ms | "
              f"{s['sqp'] / t.size:.1f} | {s['admm'] / t.size:,.0f} |")


if __name__ == "__main__":
    main()
