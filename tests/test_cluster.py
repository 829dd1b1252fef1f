"""Datasets and sweeps on a Dask LocalCluster of 2 workers: the dataset
equals the in-process one column for column, a sweep's tables equal the
sequential ones, a killed worker's chunk is computed again, a failing task
is named and the rest completes, a stop leaves the file resumable, and the
options' errors.

One cluster serves the whole module (it takes a few seconds to start)."""
import functools
import os
import signal
import sys
import time

import h5py
import numpy as np
import pytest

distributed = pytest.importorskip("distributed")
import cloudpickle  # noqa: E402 - a dependency of distributed

from hdf5_files import assert_same_dataset
from surrogate_hop import SurrogateHopError, cluster, compare, dataset  # noqa: E402
from surrogate_hop.cli import main  # noqa: E402
from surrogate_hop.planner import RunSpec, run_all  # noqa: E402

# The workers cannot import this test module: its task functions go by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

SETTINGS = dict(n=6000, seed=3, chunk_size=1000)


@pytest.fixture(scope="module")
def client():
    with cluster.connect(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        yield c


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    dataset.generate(path, progress=False, **SETTINGS)
    return path


def test_workers_are_single_threaded(client):
    env = client.run(lambda: {k: os.environ.get(k) for k in cluster.WORKER_ENV})
    assert len(env) == 2
    for worker_env in env.values():
        assert worker_env == cluster.WORKER_ENV
    assert set(client.nthreads().values()) == {1}


def test_local_workers_leave_ctrl_c_to_the_client(client):
    ignored = client.run(lambda: signal.getsignal(signal.SIGINT) == signal.SIG_IGN)
    assert list(ignored.values()) == [True, True]


def test_dataset_on_the_cluster_equals_the_in_process_one(client, reference, tmp_path):
    path = tmp_path / "cl.h5"
    info = dataset.generate(path, progress=False, client=client, **SETTINGS)
    assert info.complete and info.n_computed == SETTINGS["n"]
    assert_same_dataset(reference, path, attrs=True)


def test_a_latin_hypercube_on_the_cluster_equals_the_in_process_one(client, tmp_path):
    kw = dict(n=2500, seed=5, chunk_size=1000, sampler="lhs", progress=False)
    dataset.generate(tmp_path / "a.h5", **kw)
    dataset.generate(tmp_path / "b.h5", client=client, **kw)
    assert_same_dataset(tmp_path / "a.h5", tmp_path / "b.h5", attrs=True)


def test_compute_chunk_is_the_chunk_of_the_file(reference):
    rows = dataset.compute_chunk(4, parallel=False, **SETTINGS)
    assert rows["chunk"] == 4 and rows["rows"] == (4000, 5000)
    with h5py.File(reference, "r") as f:
        for name in ("inputs", "outputs", "status", "stance"):
            assert rows[name].tobytes() == f[name][4000:5000].tobytes(), name
    with pytest.raises(SurrogateHopError, match="chunk"):
        dataset.compute_chunk(6, **SETTINGS)


def _dies_once(marker, task):
    """The worker running chunk 1 dies the first time (its process exits
    mid-task, like a node lost); the retry computes the chunk."""
    k, kwargs = task
    if k == 1:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.close(fd)
            os._exit(1)
    return dataset._chunk_on_worker(task)


def test_a_killed_workers_chunk_is_computed_again(client, reference, tmp_path):
    marker = tmp_path / "killed"
    path = tmp_path / "cl.h5"
    info = dataset.generate(path, progress=False, client=client,
                            _task=functools.partial(_dies_once, str(marker)), **SETTINGS)
    assert marker.exists()          # a worker did die
    assert info.complete
    assert_same_dataset(reference, path, attrs=True)
    client.wait_for_workers(2, timeout=60)   # the nanny restarted it


def _fails_on_chunk_2(task):
    if task[0] == 2:
        raise ValueError("a bad chunk")
    return dataset._chunk_on_worker(task)


def test_a_failing_chunk_is_named_the_rest_written_and_resume_completes(
        client, reference, tmp_path, capsys):
    path = tmp_path / "cl.h5"
    with pytest.raises(SurrogateHopError) as e:
        dataset.generate(path, progress=False, client=client, _task=_fails_on_chunk_2,
                         **SETTINGS)
    msg = str(e.value)
    assert "chunk 2 (rows 2000-2999)" in msg and "a bad chunk" in msg
    assert "5000 of 6000 rows" in msg and "--resume" in msg
    with h5py.File(path, "r") as f:
        assert f["chunk_done"][:].tolist() == [True, True, False, True, True, True]
        assert not f.attrs["complete"]
    info = dataset.generate(path, progress=False, resume=True, **SETTINGS)
    assert info.n_computed == 1000 and info.complete
    assert_same_dataset(reference, path, attrs=True)


def _interrupts_the_client(pid, task):
    """Chunk 1 sends SIGINT to the writing process (a Ctrl-C) and dawdles."""
    if task[0] == 1:
        os.kill(pid, signal.SIGINT)
        time.sleep(1.0)
    return dataset._chunk_on_worker(task)


def test_ctrl_c_stops_and_leaves_the_file_resumable(client, tmp_path):
    kw = dict(n=20_000, seed=3, chunk_size=1000)
    path = tmp_path / "cl.h5"
    with pytest.raises(KeyboardInterrupt):
        dataset.generate(path, progress=False, client=client,
                         _task=functools.partial(_interrupts_the_client, os.getpid()), **kw)
    with h5py.File(path, "r") as f:
        done = f["chunk_done"][:]
        assert not done.all() and not f.attrs["complete"]
    # nothing of the stopped run is left running on the cluster
    deadline = time.time() + 30
    while client.processing() and any(client.processing().values()) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(client.processing().values())
    info = dataset.generate(path, progress=False, resume=True, client=client, **kw)
    assert info.complete and info.n_computed == 1000 * int((~done).sum())
    dataset.generate(tmp_path / "ref.h5", progress=False, **kw)
    assert_same_dataset(tmp_path / "ref.h5", path, attrs=True)


def test_the_cli_dataset_on_a_running_scheduler_equals_the_in_process_one(
        client, reference, tmp_path, capsys):
    path = tmp_path / "cli.h5"
    code = main(["dataset", str(path), "-n", "6000", "--seed", "3", "--chunk", "1000",
                 "--quiet", "--scheduler", client.scheduler.address])
    assert code == 0, capsys.readouterr().err
    assert_same_dataset(reference, path, attrs=True)


TERRAINS = (("stones", 1), ("mixed", 2))
DETERMINISTIC = ("terrain", "seed", "planner", "arrived", "status", "steps", "mcot", "repairs",
                 "exact_steps_per_replan")


def test_a_sweeps_table_equals_the_sequential_one(client):
    seq = compare.runs_table(TERRAINS, progress=lambda msg: None)
    messages = []
    par = compare.runs_table(TERRAINS, progress=messages.append, client=client)
    assert len(messages) == 2 * len(TERRAINS)
    assert len(seq) == len(par) == 2 * len(TERRAINS)
    for a, b in zip(seq, par):
        assert {k: a[k] for k in DETERMINISTIC} == {k: b[k] for k in DETERMINISTIC}
        assert len(a["replan_times_s"]) == len(b["replan_times_s"])


def test_a_failing_run_is_named_and_the_others_complete(client, capsys):
    specs = [RunSpec(terrain="stones", seed=0),
             RunSpec(terrain="stairs", seed=0, surrogate="/nonexistent/sur.h5"),
             RunSpec(terrain="mixed", seed=0)]
    sweep = run_all(specs, client=client)
    assert [r is None for r in sweep.records] == [False, True, False]
    assert [i for i, _ in sweep.failures] == [1]
    err = sweep.failures[0][1]
    assert isinstance(err, cluster.TaskFailed) and err.label == specs[1].label
    assert "stairs seed 0" in str(err) and "nonexistent" in str(err)
    assert specs[1].label in capsys.readouterr().err
    with pytest.raises(SurrogateHopError, match="stairs seed 0.*the other 2 runs completed"):
        sweep.raise_failures()
    # the records are the in-process ones
    here = specs[0].execute()
    for key in ("success", "status", "mcot", "counters"):
        assert sweep.records[0][key] == here[key], key


def test_a_run_spec_is_picklable_and_validated():
    import pickle
    s = RunSpec(terrain="stones", seed=4, plant={"apex_noise": 0.01}, options={"recovery": False})
    t = pickle.loads(pickle.dumps(s))
    assert t == s and t.plant.apex_noise == (0.01, 0.01) and t.options.recovery is False
    assert "plant: apex noise" in s.label
    b = RunSpec(blocks=s.make_terrain().blocks, length=s.make_terrain().length)
    assert np.array_equal(b.make_terrain().blocks, s.make_terrain().blocks)
    for kwargs, words in [({}, "terrain kind"), ({"terrain": "moon"}, "unknown terrain"),
                          ({"terrain": "stones", "planner": "x"}, "unknown planner"),
                          ({"terrain": "stones", "horizon": -1}, "horizon")]:
        with pytest.raises(SurrogateHopError, match=words):
            RunSpec(**kwargs)


def test_options_are_checked(monkeypatch):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", "2s")
    with pytest.raises(SurrogateHopError, match="give one of them"):
        cluster.check_options(2, "tcp://127.0.0.1:1")
    with pytest.raises(SurrogateHopError, match="workers"):
        cluster.check_options(0)
    with pytest.raises(SurrogateHopError, match="cannot reach the scheduler"):
        with cluster.connect(scheduler="tcp://127.0.0.1:9"):
            pass


def test_without_dask_the_cluster_options_are_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)    # import fails
    path = tmp_path / "ds.h5"
    assert main(["dataset", str(path), "-n", "100", "--workers", "2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--workers needs dask.distributed" in err and "pip install" in err
    assert not path.exists()
    # without the options nothing needs dask
    assert main(["dataset", str(path), "-n", "100", "--quiet"]) == 0
