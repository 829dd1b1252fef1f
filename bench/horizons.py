"""The paper's comparison: MCOT for previews of 4, 6 and 8 against the
full-horizon baseline, and level ground against stones and stairs.

    python bench/horizons.py [--planner surrogate] [--seed 0]
"""
import argparse

import numpy as np

from surrogate_hop.planner import run, run_baseline
from surrogate_hop.terrain import Terrain


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planner", default="surrogate", choices=("surrogate", "exact"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizons", type=float, nargs="+", default=[4.0, 6.0, 8.0])
    args = ap.parse_args()
    print(f"planner {args.planner}, terrain seed {args.seed}")
    print()
    print("| terrain | " + " | ".join(f"horizon {h:g}" for h in args.horizons)
          + " | baseline | level ground (horizon 4) |")
    print("| --- |" + " --- |" * (len(args.horizons) + 2))
    flat = run(Terrain.flat(), planner=args.planner, horizon=4.0)
    for kind in ("stones", "stairs", "mixed"):
        terr = Terrain.generate(kind, seed=args.seed)
        cells, first = [], None
        for h in args.horizons:
            r = run(terr, planner=args.planner, horizon=h)
            cells.append(f"{r.mcot:.4f}" if r.success else r.status)
            if first is None and r.success and h == 4.0:
                first = r
        if first is not None:
            b = run_baseline(terr, planner=args.planner, receding_result=first)
            base = f"{b.mcot:.4f}" if b.success else b.status
            if b.success:
                ratio = np.array([float(c) for c in cells if c[0].isdigit()]) / b.mcot - 1
                base += f" (receding {100 * ratio.min():+.1f}% to {100 * ratio.max():+.1f}%)"
        else:
            base = "no receding run to start from"
        level = (f"{flat.mcot:.4f}, {kind} "
                 + (f"{100 * (float(cells[0]) / flat.mcot - 1):+.1f}%" if cells[0][0].isdigit() else "-"))
        print(f"| {kind} | " + " | ".join(cells) + f" | {base} | {level} |", flush=True)


if __name__ == "__main__":
    main()
