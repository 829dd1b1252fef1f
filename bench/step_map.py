"""Benchmark: the numba step map against scipy's solve_ivp(DOP853).

Same inputs, same events, same tolerances (1e-12), measured side by side in
one run. Prints a markdown table for BENCHMARKS.md.

    python bench/step_map.py [--n 20000] [--n-scipy 300]
"""
import argparse
import os
import platform
import subprocess
import sys
import time

import numpy as np


def inputs(n, seed):
    rng = np.random.default_rng(seed)
    lo = [0.7, 1.0, np.radians(5), 0.0, 0.0]
    hi = [1.7, 1.4, np.radians(30), 5.0, 5.0]
    return rng.uniform(lo, hi, size=(n, 5))


def cold_start_time(code):
    """Wall time of a fresh interpreter running ``code`` (warm numba cache)."""
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="rows for the numba timings")
    ap.add_argument("--n-scipy", type=int, default=300, help="rows for the scipy timing")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    t0 = time.perf_counter()
    from surrogate_hop import exact
    from surrogate_hop.exact import reference
    Q = inputs(args.n, 0)
    exact.step_flat_batch(Q[:4])
    exact.step_flat_batch(Q[:4], parallel=False)
    first_call = time.perf_counter() - t0
    from surrogate_hop.compare import median_time  # after the start-up measurement

    t_serial = median_time(lambda: exact.step_flat_batch(Q, parallel=False), args.repeats)
    t_par = median_time(lambda: exact.step_flat_batch(Q, parallel=True), args.repeats)
    Qs = Q[:args.n_scipy]
    t = time.perf_counter()
    Yr, sr = reference.step_flat_batch(Qs)
    t_scipy = (time.perf_counter() - t) / len(Qs)
    # numba on exactly the scipy rows, serial, for the ratio
    t_numba_same = median_time(lambda: exact.step_flat_batch(Qs, parallel=False),
                               args.repeats) / len(Qs)
    Y, s = exact.step_flat_batch(Qs)
    ok = (s == 0) & (sr == 0)
    diff = np.abs(Y[ok] - Yr[ok]).max(axis=0)
    cold = cold_start_time("import numpy as np; from surrogate_hop import exact, terrain; "
                           "exact.step([0, 1.1, 1.2], [0.26, 1, 1], np.array([[0., 22, 0]]))")

    print(f"machine: {platform.machine()} {platform.processor() or ''}, "
          f"{os.cpu_count()} cores, python {platform.python_version()}")
    print()
    print("| measure | value |")
    print("| --- | --- |")
    print(f"| numba, one core | {args.n / t_serial:,.0f} steps/s ({1e6 * t_serial / args.n:.1f} us/step) |")
    print(f"| numba, batch on {os.cpu_count()} cores | {args.n / t_par:,.0f} steps/s "
          f"(x{t_serial / t_par:.2f} over one core) |")
    print(f"| scipy solve_ivp(DOP853), same rows | {1e3 * t_scipy:.2f} ms/step |")
    print(f"| speed-up, one core vs scipy, same {len(Qs)} rows | x{t_scipy / t_numba_same:,.0f} |")
    print(f"| max abs difference (dx, xd_next, y_rel_next, E) | "
          f"{', '.join(f'{d:.1e}' for d in diff)} |")
    print(f"| same status on all rows | {bool(np.all(s == sr))} |")
    print(f"| import + first calls in this process (compile or cache load) | {first_call:.2f} s |")
    print(f"| fresh process: import + first exact.step (warm cache) | {cold:.2f} s |")


if __name__ == "__main__":
    main()
