"""Benchmark: closed-loop robustness, the planner on a plant that is not its model.

    python bench/robustness.py [--seeds 0 1 ... 9] [--noise-seeds 0 1 2 3] [--workers 2]
    python bench/robustness.py --scheduler tcp://host:8786
    python bench/robustness.py --only noise --json robustness.json

For every terrain (stones, stairs and mixed, the seeds given) and every
perturbation of the plant (planner.Plant): apex noise on xd and y at four
sigmas (each with every noise seed), the plant's leg gain, its executed
forces and its executed leg angle scaled, and pushes on xd at the sixth
apex of the unperturbed run. Prints one row per perturbation (runs that
arrived, runs that needed a recovery step, how the others stopped, mean
MCOT of the arrived) as markdown; --json writes every run.

--workers N (a local Dask cluster of N single-threaded workers) or
--scheduler ADDRESS (a running one) runs one task per run
(planner.RunSpec); without either the runs go one after another here. A
run that fails is named and left out of the table, and the script then
exits non-zero.
"""
import argparse
import json
import os
import platform
import sys
import time
from collections import Counter

import numpy as np

KINDS = ("stones", "stairs", "mixed")
NOISE = (0.005, 0.01, 0.02, 0.05)
BETA_SCALE = (0.9, 0.95, 1.05, 1.1)
FORCE_SCALE = (0.9, 0.95, 1.05, 1.1)
ANGLE_SCALE = (0.97, 1.03)
PUSHES = (-0.5, -0.3, 0.3, 0.5)
PUSH_APEX = 6            # the push comes at this apex of the unperturbed run


def spec_of(task):
    """A task (group, label, kind, seed, plant fields, options fields) as
    the planner.RunSpec that runs it."""
    from surrogate_hop import planner
    group, label, kind, seed, plant, options = task
    return planner.RunSpec(terrain=kind, seed=seed, plant=planner.Plant(**plant),
                           options=planner.PlannerOptions(**options),
                           label=f"run {kind} seed {seed}, {label}")


def summarize(task, r):
    """A task's run record -> its summary row."""
    group, label, kind, seed, plant, options = task
    steps = r["steps"]
    return {"group": group, "label": label, "kind": kind, "seed": seed, "plant": plant,
            "success": bool(r["success"]), "status": r["status"],
            "detail": r["status_detail"],
            "steps": len(steps), "mcot": r["mcot"] if r["success"] else None,
            "recoveries": r["counters"]["recoveries"],
            # stopped at the apex right after a disturbance of 0.1 or more in
            # xd or y: the disturbance itself left no safe step
            "stopped_after_kick": bool(steps and not r["success"]
                                       and max(map(abs, steps[-1]["disturbance"])) >= 0.1),
            "push_x": steps[min(PUSH_APEX, len(steps) - 1)]["apex"][0] if steps else 0.0,
            "plan_times_s": [float(s["plan_time_s"]) for s in steps
                             if s["plan_time_s"] is not None]}


def run_one(task):
    """One run here: (group, label, kind, seed, plant fields, options fields) ->
    its summary."""
    return summarize(task, spec_of(task).execute())


FAILED = []     # (task, error) of the runs that raised


def _map(tasks, workers=None, scheduler=None):
    """The summaries of the tasks that ran, in task order (one Dask task per
    run with workers or scheduler); the failed ones are named on stderr and
    kept in FAILED."""
    from surrogate_hop.planner import run_all
    sweep = run_all([spec_of(t) for t in tasks], workers=workers, scheduler=scheduler)
    FAILED.extend((tasks[i], err) for i, err in sweep.failures)
    return [summarize(t, r) for t, r in zip(tasks, sweep.records) if r is not None]


def tasks_for(groups, terrains, noise_seeds, push_x, options):
    """The perturbed runs of every terrain, as run_one's tasks."""
    tasks = []
    for k, s in terrains:
        t = []
        if "noise" in groups:
            for sigma in NOISE:
                t += [("noise", f"apex noise sigma {sigma:g}", {"apex_noise": sigma, "seed": ns})
                      for ns in noise_seeds]
        if "beta" in groups:
            t += [("beta", f"leg gain beta x{f:g}", {"beta": 40.0 * f}) for f in BETA_SCALE]
        if "force" in groups:
            t += [("force", f"executed forces x{f:g}", {"force_scale": f}) for f in FORCE_SCALE]
        if "angle" in groups:
            t += [("angle", f"executed leg angle x{f:g}", {"angle_scale": f})
                  for f in ANGLE_SCALE]
        if "push" in groups:
            t += [("push", f"push on xd at apex {PUSH_APEX}: {d:+g}",
                   {"pushes": ((push_x[(k, s)], d),)}) for d in PUSHES]
        tasks += [(group, label, k, s, plant, options) for group, label, plant in t]
    return tasks


def _option(text):
    """NAME=VALUE -> (name, value): true/false, a number, or A,B a pair."""
    name, _, value = text.partition("=")
    if value.lower() in ("true", "false"):
        return name, value.lower() == "true"
    vals = [float(v) for v in value.split(",")]
    return name, (tuple(vals) if len(vals) > 1 else vals[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--noise-seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--only", nargs="+", default=["nominal", "noise", "beta", "force", "angle",
                                                   "push"])
    ap.add_argument("--workers", type=int, help="run on a local Dask cluster of N workers "
                    "(default: one run after another in this process)")
    ap.add_argument("--scheduler", help="run on the Dask cluster of this scheduler address")
    ap.add_argument("--json", help="write every run here")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                    help="a PlannerOptions field for every run, e.g. foothold_backoff=0.1 "
                         "or viability_margin=0.03,0.03 (repeatable)")
    args = ap.parse_args()
    options = dict(_option(o) for o in args.option)
    terrains = [(k, s) for k in KINDS for s in args.seeds]
    t0 = time.perf_counter()
    nominal = _map([("nominal", "none", k, s, {}, options) for k, s in terrains],
                   args.workers, args.scheduler)
    push_x = {(r["kind"], r["seed"]): r["push_x"] for r in nominal}
    # a terrain whose nominal run failed has no push position: no push runs
    groups = [g for g in args.only if g != "push" or len(push_x) == len(terrains)]
    results = nominal + _map(tasks_for(groups, terrains, args.noise_seeds, push_x, options),
                             args.workers, args.scheduler)
    if options:
        print(f"options: {options}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; {len(results)} runs in "
          f"{time.perf_counter() - t0:.0f} s "
          + (f"with {args.workers} Dask worker(s)" if args.workers else
             f"on the Dask cluster at {args.scheduler}" if args.scheduler else "in this process"))
    print()
    print("| perturbation of the plant | arrived | with a recovery | how the others stopped "
          "| mean MCOT (arrived) |")
    print("| --- | --- | --- | --- | --- |")
    rows = {}
    for r in results:
        if r["group"] in args.only:
            rows.setdefault(r["label"], []).append(r)
    for label, rs in rows.items():
        ok = [r for r in rs if r["success"]]
        # MCOT is energy over distance: mean over the runs that arrived
        stops = Counter(f"{r['status']}" + (f" ({r['detail']})" if r["detail"] else "")
                        + (" right after a disturbance >= 0.1" if r["stopped_after_kick"]
                           else "")
                        for r in rs if not r["success"])
        print(f"| {label} | {len(ok)} / {len(rs)} | {sum(r['recoveries'] > 0 for r in rs)} | "
              f"{', '.join(f'{k} {v}' for k, v in stops.most_common()) or '-'} | "
              f"{np.mean([r['mcot'] for r in ok]) if ok else float('nan'):.4f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    for task, err in FAILED:
        print(f"failed: {err}", file=sys.stderr)
    if FAILED:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
