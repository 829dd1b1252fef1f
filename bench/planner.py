"""Benchmark: whole receding-horizon runs, surrogate planner against the
exact-map planner, on the same terrains in one run.

    python bench/planner.py [--seeds 0 1 2] [--kinds stones stairs mixed] [--planners surrogate exact]
    python bench/planner.py --seeds $(seq 0 49) --planners surrogate --json runs.json
    python bench/planner.py --seeds $(seq 0 49) --workers 2     # one task per run on Dask

Prints one row per run and a summary per planner (success, MCOT, replan
time median / p99, exact checks that needed repair, SQP and ADMM iterations
per replan), as markdown; --json
also writes every run's numbers (after each run, so an interrupted
benchmark keeps what it measured). --workers N (a local Dask cluster) or
--scheduler ADDRESS (a running one) runs one task per run (planner.RunSpec)
and gathers the same table; a run that fails is named and left out, and
the script then exits non-zero.
"""
import argparse
import json
import os
import platform
import time

import numpy as np

from surrogate_hop.planner import RunSpec, run_all
from surrogate_hop.planner.spec import mcot, plan_times


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--kinds", nargs="+", default=["stones", "stairs", "mixed"])
    ap.add_argument("--planners", nargs="+", default=["surrogate", "exact"])
    ap.add_argument("--horizon", type=float, default=4.0)
    ap.add_argument("--extra-steps", type=int, default=0,
                    help="receding plans of up to this many more steps (planner.run)")
    ap.add_argument("--json", help="write every run's numbers here")
    ap.add_argument("--workers", type=int, help="run on a local Dask cluster of N workers")
    ap.add_argument("--scheduler", help="run on the Dask cluster of this scheduler address")
    args = ap.parse_args()
    records = []
    t_start = time.perf_counter()

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    print()
    print("| terrain | seed | planner | arrived | steps | MCOT | replan median | replan p99 | repairs | infeasible plans | wall |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    summary = {p: {"ok": 0, "n": 0, "times": [], "mcot": [], "sqp": 0, "admm": 0}
               for p in args.planners}
    # one spec per (terrain, planner), each terrain by one planner and then the other
    specs = [RunSpec(terrain=kind, seed=seed, planner=name, horizon=args.horizon,
                     extra_steps=args.extra_steps)
             for kind in args.kinds for seed in args.seeds for name in args.planners]

    def done(i, spec, res):
        if res is None:
            return
        times = plan_times(res)
        s = summary[spec.planner]
        s["n"] += 1
        s["ok"] += res["success"]
        s["times"] += list(times)
        s["sqp"] += res["counters"]["sqp_iterations"]
        s["admm"] += res["counters"]["admm_iterations"]
        if res["success"]:
            s["mcot"].append(res["mcot"])
        records.append({"kind": spec.terrain, "seed": spec.seed, "planner": spec.planner,
                        "success": bool(res["success"]), "status": res["status"],
                        "steps": len(res["steps"]), "mcot": mcot(res),
                        "plan_times_s": [float(t) for t in times],
                        "counters": res["counters"], "wall_s": res["wall_s"]})
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(records, fh, indent=1)
        print(f"| {spec.terrain} | {spec.seed} | {spec.planner} | "
              f"{res['success'] if res['success'] else res['status']} | "
              f"{len(res['steps'])} | {mcot(res):.4f} | {1e3 * np.median(times):.1f} ms | "
              f"{1e3 * np.percentile(times, 99):.1f} ms | {res['counters']['repairs']} | "
              f"{res['counters']['infeasible_plans']} | {res['wall_s']:.1f} s |", flush=True)

    sweep = run_all(specs, workers=args.workers, scheduler=args.scheduler, progress=done)
    print()
    where = (f"{args.workers} local Dask worker(s)" if args.workers else
             f"the Dask cluster at {args.scheduler}" if args.scheduler else "this process")
    print(f"{len(specs)} runs in {time.perf_counter() - t_start:.1f} s on {where}")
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
    if sweep.failures:
        for i, err in sweep.failures:
            print(f"failed: {err}")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
