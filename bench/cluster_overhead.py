"""Benchmark: what a Dask cluster costs the package's tasks.

    python bench/cluster_overhead.py [--workers 2] [--tasks 500]

Times starting a LocalCluster (``cluster.connect``), a round of
``map_ordered`` over tasks that do nothing (the overhead per task: submit,
schedule, run, gather, release, in order with the default window), the
first dataset chunk on every worker (its imports and kernel load) and the
shutdown.
"""
import argparse
import time


def nothing(x):
    return x


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tasks", type=int, default=500)
    args = ap.parse_args()
    from surrogate_hop import cluster, dataset
    t0 = time.perf_counter()
    with cluster.connect(workers=args.workers) as c:
        c.wait_for_workers(args.workers)
        t1 = time.perf_counter()
        print(f"LocalCluster of {args.workers} workers started in {t1 - t0:.2f} s")
        list(cluster.map_ordered(c, nothing, range(2 * args.workers)))
        t2 = time.perf_counter()
        for _ in cluster.map_ordered(c, nothing, range(args.tasks)):
            pass
        t3 = time.perf_counter()
        print(f"overhead per task (empty tasks, in order): {1e3 * (t3 - t2) / args.tasks:.2f} ms")
        kw = dict(n=args.workers * 8192)
        list(cluster.map_ordered(c, dataset._chunk_on_worker,
                                 [(k, kw) for k in range(args.workers)]))
        t4 = time.perf_counter()
        print(f"first dataset chunk on each worker (imports, kernel load, 8192 rows): "
              f"{t4 - t3:.2f} s")
        t5 = time.perf_counter()
    print(f"shutdown: {time.perf_counter() - t5:.2f} s")


if __name__ == "__main__":
    main()
