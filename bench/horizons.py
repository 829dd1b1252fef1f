"""The paper's comparison: MCOT for previews of 4, 6 and 8 against the
full-horizon baseline, and level ground against stones and stairs.

    python bench/horizons.py [--planner surrogate] [--seeds 0 1 2 3 4] [--extra-steps 1]

One row per terrain; then, per kind, the receding runs' MCOT against the
baseline's on the same terrain, and the kind's mean MCOT against level
ground. The baseline refines the receding runs of the row that arrived
(planner/baseline.py) and keeps the cheapest.
"""
import argparse

import numpy as np

from surrogate_hop.errors import SurrogateHopError
from surrogate_hop.planner import run, run_baseline
from surrogate_hop.terrain import Terrain

KINDS = ("stones", "stairs", "mixed")
WITHIN = 0.05   # the paper: receding horizon within 5 % of the baseline


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planner", default="surrogate", choices=("surrogate", "exact"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--horizons", type=float, nargs="+", default=[4.0, 6.0, 8.0])
    ap.add_argument("--extra-steps", type=int, default=0,
                    help="receding plans of up to this many more steps (planner.run)")
    args = ap.parse_args()
    print(f"planner {args.planner}, terrain seeds {' '.join(map(str, args.seeds))}"
          + (f", extra steps {args.extra_steps}" if args.extra_steps else ""))
    print()
    print("| terrain | " + " | ".join(f"horizon {h:g}" for h in args.horizons)
          + " | baseline | receding against baseline |")
    print("| --- |" + " --- |" * (len(args.horizons) + 2))
    flat = run(Terrain.flat(), planner=args.planner, horizon=args.horizons[0],
               extra_steps=args.extra_steps)
    ratios = {k: [] for k in KINDS}     # receding / baseline - 1, every horizon
    by_horizon = {h: [] for h in args.horizons}   # the same, per horizon
    mcots = {k: [] for k in KINDS}      # first horizon's MCOT, runs that arrived
    failed = {k: 0 for k in KINDS}      # runs (any horizon or baseline) that did not arrive
    for kind in KINDS:
        for seed in args.seeds:
            terr = Terrain.generate(kind, seed=seed)
            runs = {h: run(terr, planner=args.planner, horizon=h, extra_steps=args.extra_steps)
                    for h in args.horizons}
            cells = [f"{r.mcot:.4f}" if r.success else r.status for r in runs.values()]
            failed[kind] += sum(not r.success for r in runs.values())
            if runs[args.horizons[0]].success:
                mcots[kind].append(runs[args.horizons[0]].mcot)
            b, base = None, "-"
            if any(r.success for r in runs.values()):
                try:
                    b = run_baseline(terr, planner=args.planner,
                                     receding_results=list(runs.values()))
                    base = (f"{b.mcot:.4f} (from {b.counters['start_horizon']:g})"
                            if b.success else b.status)
                except SurrogateHopError as err:
                    base = f"no plan ({err})"
                failed[kind] += b is None or not b.success
            versus = "-"
            if b is not None and b.success:
                r = np.array([x.mcot for x in runs.values() if x.success]) / b.mcot - 1
                ratios[kind].extend(r)
                for h, x in runs.items():
                    if x.success:
                        by_horizon[h].append(x.mcot / b.mcot - 1)
                versus = f"{100 * r.min():+.1f} % to {100 * r.max():+.1f} %"
            print(f"| {kind} {seed} | " + " | ".join(cells) + f" | {base} | {versus} |",
                  flush=True)
    print()
    print(f"level ground (flat, horizon {args.horizons[0]:g}): MCOT {flat.mcot:.4f}"
          + ("" if flat.success else f" ({flat.status})"))
    print()
    print("| kind | receding within 5 % of the baseline | median receding against baseline "
          f"| mean MCOT, horizon {args.horizons[0]:g} | against level ground | runs that did not arrive |")
    print("| --- | --- | --- | --- | --- | --- |")
    for kind in KINDS:
        r = np.array(ratios[kind])
        within = f"{np.sum(np.abs(r) <= WITHIN)} of {r.size}" if r.size else "-"
        med = f"{100 * np.median(r):+.1f} %" if r.size else "-"
        m = np.mean(mcots[kind]) if mcots[kind] else np.nan
        print(f"| {kind} | {within} | {med} | {m:.4f} | {100 * (m / flat.mcot - 1):+.1f} % "
              f"| {failed[kind]} |")
    print()
    for h, r in by_horizon.items():
        if r:
            r = np.array(r)
            print(f"horizon {h:g}: median {100 * np.median(r):+.1f} % against the baseline, "
                  f"within 5 %: {np.sum(np.abs(r) <= WITHIN)} of {r.size}")


if __name__ == "__main__":
    main()
