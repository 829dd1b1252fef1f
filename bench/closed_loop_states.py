"""Do closed-loop runs stay inside the surrogate's sampled box?

Runs the surrogate planner on stones, stairs and mixed terrains and checks
every executed step's exact-map input row (xd, y_rel above the contact,
theta, Pb, Pt) against the shipped surrogate's domain.

    python bench/closed_loop_states.py [--seeds 0 1 2]
"""
import argparse

import numpy as np

from surrogate_hop import surrogate
from surrogate_hop.planner import run
from surrogate_hop.terrain import Terrain


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    sur = surrogate.load()
    rows = []
    for kind in ("stones", "stairs", "mixed"):
        for seed in args.seeds:
            res = run(Terrain.generate(kind, seed=seed), planner="surrogate")
            for s in res.steps:
                x, xd, y = s["apex"]
                rows.append([xd, y - s["foothold"][1], *s["control"]])
    Q = np.array(rows)
    inside = sur.in_domain(Q)
    lo, hi = sur.domain.low, sur.domain.high
    v = np.sqrt(2 * np.maximum(Q[:, 1] - np.cos(Q[:, 2]), 0))
    S = np.column_stack([Q[:, 0], v, Q[:, 2], Q[:, 3], Q[:, 4]])
    print(f"executed steps: {len(Q)}, inside the sampled box: {inside.sum()} "
          f"({100 * inside.mean():.1f}%)")
    print("| input | box | reached min | reached max |")
    print("| --- | --- | --- | --- |")
    for k, name in enumerate(("xd", "v_td", "theta", "Pb", "Pt")):
        scale = 180 / np.pi if name == "theta" else 1.0
        print(f"| {name}{' [deg]' if scale != 1 else ''} | [{lo[k] * scale:.3g}, {hi[k] * scale:.3g}] "
              f"| {S[:, k].min() * scale:.3g} | {S[:, k].max() * scale:.3g} |")


if __name__ == "__main__":
    main()
