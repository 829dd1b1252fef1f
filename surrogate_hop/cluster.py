"""Work on a Dask cluster: a client from ``--workers N`` / ``--scheduler
ADDRESS``, tasks mapped in order, a clean shutdown.

dask.distributed is optional (``pip install "surrogate-hop[cluster]"``) and
imported only here, and only when a cluster is asked for: without
``workers`` and ``scheduler`` everything runs in-process as before.

>>> from surrogate_hop import cluster
>>> with cluster.connect(workers=2) as client:              # doctest: +SKIP
...     for i, result, error in cluster.map_ordered(client, fn, items):
...         ...

Workers compute single-threaded: a LocalCluster has one thread per worker
process, with NUMBA_NUM_THREADS=1 and OMP_NUM_THREADS=1 in its environment
(a worker started by hand should be given the same, see docs/cluster.md),
and the package's tasks call the serial kernels anyway. A worker lost
mid-task (killed, out of memory) is retried by the scheduler on another
worker (``distributed.scheduler.allowed-failures``, default 3); a task that
raises comes back from ``map_ordered`` as its error, the others go on.
"""
import contextlib
import logging
import uuid

from . import checks
from .errors import SurrogateHopError

__all__ = ["connect", "map_ordered", "check_options", "WORKER_ENV", "TaskFailed"]

WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
              "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              # the worker's statistical profiler samples the task's stack every
              # 10 ms under the GIL: a tenth of the time of a whole run
              "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}
MAX_WORKERS = 1024
CONNECT_TIMEOUT = "20s"
INSTALL_HINT = "pip install \"surrogate-hop[cluster]\" (or \"dask[distributed]>=2024.1\")"


class TaskFailed(Exception):
    """A task that raised (or whose workers kept dying): ``label`` names
    the chunk or run, ``error`` is the task's exception."""

    def __init__(self, label, error):
        self.label = label
        self.error = error
        super().__init__(f"{label}: {type(error).__name__}: {error}")


def _distributed(option):
    try:
        import distributed
    except ImportError:
        raise SurrogateHopError(f"{option} needs dask.distributed, which is not installed: "
                                f"{INSTALL_HINT}") from None
    return distributed


def check_options(workers=None, scheduler=None):
    """``(workers, scheduler)`` checked: at most one, workers a whole number
    from 1 to MAX_WORKERS, scheduler a non-empty address; SurrogateHopError
    otherwise. Also that dask.distributed is installed if either is given."""
    if workers is not None and scheduler is not None:
        raise SurrogateHopError("--workers starts a local cluster and --scheduler uses a "
                                "running one: give one of them")
    if workers is not None:
        workers = checks.whole_number(workers, "workers", 1, MAX_WORKERS,
                                      hint="worker processes of the local cluster")
        _distributed("--workers")
    if scheduler is not None:
        if not isinstance(scheduler, str) or not scheduler.strip():
            raise SurrogateHopError(f"--scheduler needs an address like tcp://host:8786, got "
                                    f"{scheduler!r}")
        scheduler = scheduler.strip()
        _distributed("--scheduler")
    return workers, scheduler


@contextlib.contextmanager
def connect(workers=None, scheduler=None, *, client=None, quiet=True):
    """A dask.distributed Client for the options, closed on exit; None when
    neither is given (run in-process).

    Parameters
    ----------
    workers : int, optional
        Start a LocalCluster of this many single-threaded worker processes
        (stopped on exit, Ctrl-C included).
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``); the cluster
        is left running.
    client : distributed.Client, optional
        Use this client as it is (not closed on exit).
    quiet : bool
        Keep the cluster's logs below errors.
    """
    if client is not None:
        yield client
        return
    workers, scheduler = check_options(workers, scheduler)
    if workers is None and scheduler is None:
        yield None
        return
    distributed = _distributed("--workers" if workers is not None else "--scheduler")
    cluster = None
    level = logging.ERROR if quiet else logging.WARNING
    try:
        if scheduler is not None:
            try:
                c = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError) as exc:
                raise SurrogateHopError(f"cannot reach the scheduler at {scheduler} "
                                        f"({type(exc).__name__}: {exc}); is it running?") from None
        else:
            import dask
            # No queuing on the scheduler: map_ordered's window already bounds
            # the tasks in flight, and a worker that holds its next task starts
            # it at once instead of after a round trip to the scheduler (on a
            # busy machine that round trip cost a fifth of the throughput).
            with dask.config.set({"distributed.scheduler.worker-saturation": float("inf"),
                                  "distributed.worker.profile.enabled": False}):
                cluster = distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    env=dict(WORKER_ENV), dashboard_address=None, silence_logs=level,
                    preload=[__name__])     # dask_setup below, in every worker
            c = distributed.Client(cluster)
    except BaseException:
        if cluster is not None:
            _quietly(cluster.close)
        raise
    try:
        yield c
    finally:
        _quietly(c.close)
        if cluster is not None:
            _quietly(cluster.close)


def dask_setup(worker):
    """Run by a LocalCluster's workers as they start (``preload``): Ctrl-C in
    a terminal reaches every process of the group, and the client alone
    handles it (cancels the tasks, closes the file, stops the workers), so
    the workers ignore SIGINT instead of dying mid-task with a traceback."""
    import signal
    import threading
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _quietly(close):
    with contextlib.suppress(Exception):
        close()


def map_ordered(client, fn, items, *, labels=None, window=None, stop=None, poll=0.25):
    """Run ``fn(item)`` for every item on the cluster; yield ``(i, result,
    error)`` in item order as each comes (error None, or a TaskFailed
    naming the item, result then None).

    At most ``window`` tasks are in flight (default: twice the cluster's
    threads plus 2), so results are held only briefly. ``stop``, a callable,
    is polled every ``poll`` seconds while waiting: when it returns True the
    tasks still pending are cancelled and KeyboardInterrupt is raised. On
    any exit (Ctrl-C, an error of the caller, the generator closed) the
    pending tasks are cancelled.
    """
    distributed = _distributed("a cluster")
    items = list(items)
    labels = list(labels) if labels is not None else [f"task {i}" for i in range(len(items))]
    if window is None:
        try:
            threads = sum(client.nthreads().values())
        except Exception:  # noqa: BLE001 - a cluster still starting: a small window
            threads = 1
        window = 2 * max(threads, 1) + 2
    run_id = uuid.uuid4().hex[:12]
    # Results are gathered in the background as tasks finish (as_completed
    # with results), not fetched one round trip at a time.
    done = distributed.as_completed(with_results=True, raise_errors=False)
    index = {}        # future key -> item number
    futures = {}      # item number -> future, in flight or not yet yielded
    ready = {}        # item number -> (result, error), finished, waiting for its turn
    nxt = 0

    def submit_up_to(limit):
        nonlocal nxt
        while nxt < len(items) and nxt < limit:
            # pure=False: a retried run is a new task, never a cached result
            fut = client.submit(fn, items[nxt], pure=False,
                                key=f"{_name(fn)}-{run_id}-{nxt}")
            index[fut.key] = nxt
            futures[nxt] = fut
            done.add(fut)
            nxt += 1

    try:
        for i in range(len(items)):
            submit_up_to(i + window)
            while i not in ready:
                batch = done.next_batch(block=False)
                if not batch:
                    if stop is not None and stop():
                        raise KeyboardInterrupt
                    _wait_for_one(done, poll)
                    continue
                for fut, result in batch:
                    j = index.pop(fut.key)
                    if fut.status == "finished":
                        ready[j] = (result, None)
                    else:        # "error", or "cancelled" by someone else
                        try:
                            exc = fut.exception()
                        except Exception as e:  # noqa: BLE001 - cancelled: no exception
                            exc = e
                        ready[j] = (None, TaskFailed(labels[j], exc))
            result, error = ready.pop(i)
            futures.pop(i).release()
            yield i, result, error
    finally:
        if futures:
            _quietly(lambda: client.cancel(list(futures.values())))


def _wait_for_one(done, timeout):
    """Block until ``done`` (an as_completed) may have a result, at most timeout s."""
    cond = getattr(done, "thread_condition", None)
    if cond is None:
        import time
        time.sleep(min(timeout, 0.005))
        return
    with cond:
        if not done.has_ready():
            cond.wait(timeout=timeout)


def _name(fn):
    return getattr(fn, "__name__", type(fn).__name__).replace("_", "-")
