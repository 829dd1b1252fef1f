"""The durability half of the fault suite: full disks, failed writes, kills,
two writers, corrupt chunks and damaged files.

After every fault the file must be honest: each chunk marked done holds
exactly the rows an uninterrupted run writes, ``complete`` only when every
chunk is done, and ``--resume`` must then finish it byte for byte equal to
a clean file. The command line must end with one line on stderr (exit 2)
that says what failed and how to continue.

Write errors are injected by replacing the writer's small functions
(``dataset._write_chunk``, ``_sync``, ``_mark_done``, the atomic writer's
file object), by a real file-size limit (RLIMIT_FSIZE, which needs no
privileges: libhdf5 then gets EFBIG from write(2) exactly as it would get
ENOSPC from a full disk), and by a fake ``statvfs``.
"""
import errno
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from hdf5_files import flip_chunk
from surrogate_hop import SurrogateHopError, compare, dataset, exact, files, surrogate
from surrogate_hop.cli import main

REPO = Path(__file__).resolve().parents[1]
KW = dict(n=2000, seed=5, chunk_size=250, progress=False)      # 8 chunks
OPTS = ["-n", "2000", "--seed", "5", "--chunk", "250", "--quiet"]
ROWS = ("inputs", "outputs", "status", "stance")
TIMEOUT = 300   # s, for subprocesses (a cold numba cache compiles the kernels first)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted file of the options KW."""
    path = tmp_path_factory.mktemp("reference") / "ref.h5"
    dataset.generate(path, **KW)
    return path


def chunk_of(k):
    a = k * KW["chunk_size"]
    return a, min(KW["n"], a + KW["chunk_size"])


def assert_honest(path, reference):
    """No chunk marked done holds anything but the reference rows; 'complete'
    only with every chunk done. Returns the done flags."""
    with h5py.File(path, "r") as f, h5py.File(reference, "r") as r:
        done = f["chunk_done"][:]
        for k in np.flatnonzero(done):
            a, b = chunk_of(k)
            for name in ROWS:
                assert f[name][a:b].tobytes() == r[name][a:b].tobytes(), (k, name)
        assert bool(f.attrs["complete"]) == bool(done.all())
    return done


def assert_same(path, reference):
    with h5py.File(path, "r") as f, h5py.File(reference, "r") as r:
        for name in (*ROWS, "chunk_done"):
            assert f[name][:].tobytes() == r[name][:].tobytes(), name
        assert bool(f.attrs["complete"])


def cli(capsys, *argv):
    """main(argv) in-process: exit status, stdout, the stderr lines."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err, err
    return rc, out, [line for line in err.splitlines() if line.strip()]


def no_temporaries(folder):
    return not [p for p in os.listdir(folder) if p.startswith(files.TEMP_PREFIX)]


def run_python(code, *, preexec_fn=None, timeout=TIMEOUT):
    """A second Python process running ``code`` with this worktree's package."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=preexec_fn)


# -- a full disk and other failed writes, in the middle of a run --------------

def _fail_at(chunk, monkeypatch, where):
    """Make the write of chunk ``chunk`` fail at ``where``; returns the words
    the error must contain."""
    real_write, real_sync, real_mark = dataset._write_chunk, dataset._sync, dataset._mark_done
    state = {"writing": None}

    def write(f, a, b, rows):
        state["writing"] = a // KW["chunk_size"]
        if state["writing"] == chunk:
            if where == "write":
                raise OSError(errno.ENOSPC, "No space left on device")
            if where == "lost":          # the library says nothing, the rows never arrive
                return
            if where == "partial":       # one array written, then the disk is full
                f["inputs"][a:b] = rows["inputs"]
                raise OSError(errno.ENOSPC, "No space left on device")
            if where == "hdf5":          # how h5py reports libhdf5's failed write(2)
                raise ValueError("Unable to synchronously write data (file write failed: "
                                 "time = now\n, errno = 28, error message = 'No space left "
                                 "on device', offset = 123)")
        real_write(f, a, b, rows)

    def sync(f):
        if where == "flush" and state["writing"] == chunk:
            state["writing"] = None
            raise OSError(errno.EIO, "Input/output error")
        real_sync(f)

    def mark(f, k):
        if where == "flag" and k == chunk:
            raise OSError(errno.EIO, "Input/output error")
        real_mark(f, k)

    monkeypatch.setattr(dataset, "_write_chunk", write)
    monkeypatch.setattr(dataset, "_sync", sync)
    monkeypatch.setattr(dataset, "_mark_done", mark)
    return {"write": ["No space left on device", "the disk or a quota is full"],
            "partial": ["No space left on device"],
            "hdf5": ["No space left on device", "the disk or a quota is full"],
            "lost": ["reads back different from what was written to /inputs"],
            "flush": ["Input/output error"],
            "flag": ["Input/output error"]}[where]


@pytest.mark.parametrize("where", ["write", "partial", "hdf5", "lost", "flush", "flag"])
def test_a_failed_write_stops_with_one_line_and_resume_completes(
        tmp_path, reference, monkeypatch, capsys, where):
    """Before: a full disk printed '200000 of 200000 rows done (complete)' for a
    file holding 16-33k rows, then libhdf5 segfaulted."""
    path = tmp_path / "full.h5"
    words = _fail_at(3, monkeypatch, where)
    rc, out, err = cli(capsys, "dataset", path, *OPTS)
    assert rc == 2 and len(err) == 1 and "complete" not in out
    line = err[0]
    assert line.startswith(f"surrogate-hop dataset: error: writing {path} failed at chunk 3 "
                           "(rows 750-999): ")
    for w in words + ["marked incomplete and holds 750 of 2000 rows",
                      f"surrogate-hop dataset {path} -n 2000 --seed 5 --chunk 250 --resume"]:
        assert w in line, line
    done = assert_honest(path, reference)
    assert done.tolist() == [True] * 3 + [False] * 5
    with pytest.raises(SurrogateHopError, match="incomplete"):
        surrogate.read_dataset(path)          # fit refuses it with the way out
    monkeypatch.undo()
    rc, out, err = cli(capsys, "dataset", path, *OPTS, "--resume")
    assert rc == 0 and "2000 of 2000 rows done (complete)" in out and not err
    assert_same(path, reference)
    assert no_temporaries(tmp_path)


def test_a_disk_too_small_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    class Full:
        f_bavail, f_frsize = 100, 4096          # 0.4 MB free

    monkeypatch.setattr(files.os, "statvfs", lambda path: Full())
    path = tmp_path / "d.h5"
    rc, _, err = cli(capsys, "dataset", path, "-n", "50000", "--quiet")
    assert rc == 2 and len(err) == 1
    assert "not enough free space for the dataset" in err[0] and "0.4 MB are free" in err[0]
    assert not path.exists() and no_temporaries(tmp_path)
    old = tmp_path / "old.h5"
    old.write_bytes(b"the old file")
    rc, _, err = cli(capsys, "dataset", old, "-n", "50000", "--force", "--quiet")
    assert rc == 2 and "not enough free space" in err[0]
    assert old.read_bytes() == b"the old file"


def _file_size_limit(nbytes):
    def limit():
        import resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return limit


def test_a_real_file_size_limit_is_refused_before_any_work(tmp_path):
    path = tmp_path / "d.h5"
    r = run_python(f"""
        import sys
        from surrogate_hop.cli import main
        sys.exit(main(["dataset", {str(path)!r}, "-n", "200000", "--quiet"]))
    """, preexec_fn=_file_size_limit(1_000_000))
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"surrogate-hop dataset: error: the dataset {path} needs about 25.5 MB, over this "
        "process's file-size limit of 1.0 MB (ulimit -f); raise the limit or use a smaller -n"]
    assert not path.exists()


def test_a_real_write_error_while_creating_keeps_the_old_file(tmp_path):
    """The space check switched off, libhdf5 itself hits the limit (EFBIG from
    write(2), what a full disk gives as ENOSPC) while it allocates the file:
    one line, the old file untouched, no temporary file left."""
    path = tmp_path / "old.h5"
    path.write_bytes(b"the old file")
    r = run_python(f"""
        import sys
        from surrogate_hop import files
        from surrogate_hop.cli import main
        files.ensure_space = lambda *args, **kwargs: None
        sys.exit(main(["dataset", {str(path)!r}, "-n", "200000", "--force", "--quiet"]))
    """, preexec_fn=_file_size_limit(300_000))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert lines[0].startswith(f"surrogate-hop dataset: error: writing {path} failed: File too "
                               "large (the disk or a quota is full, or a file-size limit")
    assert "an existing file is unchanged" in lines[0]
    assert path.read_bytes() == b"the old file" and no_temporaries(tmp_path)


# -- kills at the worst moments --------------------------------------------------

@pytest.mark.parametrize("moment", ["before the flag", "between two arrays"])
def test_sigkill_at_the_worst_moment_then_resume(tmp_path, reference, capsys, moment):
    """SIGKILL when chunk 3's rows are on disk but its flag is not, or when
    only its inputs are: the file keeps chunks 0-2, and --resume completes it."""
    path = tmp_path / "killed.h5"
    patch = {"before the flag": (
        "real = dataset._mark_done\n"
        "def mark(f, k):\n"
        "    if k == 3:\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    real(f, k)\n"
        "dataset._mark_done = mark\n"),
        "between two arrays": (
        "real = dataset._write_chunk\n"
        "def write(f, a, b, rows):\n"
        "    if a == 750:\n"
        "        f['inputs'][a:b] = rows['inputs']\n"
        "        f.flush()\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    real(f, a, b, rows)\n"
        "dataset._write_chunk = write\n")}[moment]
    r = run_python("import os, signal\n"
                   "from surrogate_hop import dataset\n"
                   + patch +
                   f"dataset.generate({str(path)!r}, n=2000, seed=5, chunk_size=250, "
                   "progress=False)\n")
    assert r.returncode == -signal.SIGKILL, r.stderr
    done = assert_honest(path, reference)
    assert done.tolist() == [True] * 3 + [False] * 5
    part = dataset.load(path)
    assert len(part) == 750 and not part.complete
    rc, out, err = cli(capsys, "dataset", path, *OPTS, "--resume")
    assert rc == 0 and "(complete)" in out
    assert_same(path, reference)
    assert not (tmp_path / "killed.h5.lock").exists()   # the resume removed the stale sidecar


# -- two writers -------------------------------------------------------------------

HOLD_LOCK = """
    import sys
    from surrogate_hop.files import OutputLock
    lock = OutputLock({path!r}, "dataset").acquire()
    print("locked", flush=True)
    sys.stdin.read()          # hold it until the test closes our stdin
    lock.release()
"""


def test_force_never_touches_a_file_another_process_holds(tmp_path, reference, capsys):
    """Before: a second writer with --force truncated the file, then said 'open in
    another process'; the first writer crashed and the file was unreadable."""
    path = tmp_path / "held.h5"
    shutil.copy(reference, path)
    before = path.read_bytes()
    holder = subprocess.Popen([sys.executable, "-c",
                               textwrap.dedent(HOLD_LOCK.format(path=str(path)))],
                              cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        for extra in (["--force"], ["--resume"]):
            rc, _, err = cli(capsys, "dataset", path, *OPTS, *extra)
            assert rc == 2 and len(err) == 1, err
            assert f"{path} is in use by another process" in err[0]
            assert "nothing was changed" in err[0]
            assert path.read_bytes() == before
        with pytest.raises(SurrogateHopError, match="in use by another process"):
            surrogate.load().save(path, force=True)      # a surrogate over it: refused too
        assert path.read_bytes() == before
    finally:
        holder.stdin.close()
        holder.wait(TIMEOUT)
    assert holder.returncode == 0 and not (tmp_path / "held.h5.lock").exists()
    info = dataset.generate(path, force=True, **KW)      # free again
    assert info.complete


def test_a_sidecar_left_by_a_killed_writer_does_not_block(tmp_path, reference):
    path = tmp_path / "stale.h5"
    holder = subprocess.Popen([sys.executable, "-c",
                               textwrap.dedent(HOLD_LOCK.format(path=str(path)))],
                              cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    holder.kill()
    holder.wait(TIMEOUT)
    assert (tmp_path / "stale.h5.lock").exists()           # left behind, but unlocked
    dataset.generate(path, **KW)
    assert_same(path, reference)
    assert not (tmp_path / "stale.h5.lock").exists()


def test_a_second_writer_during_a_real_run_is_refused_and_the_first_finishes(tmp_path):
    path = tmp_path / "busy.h5"
    n, chunk = 60_000, 1000
    proc = subprocess.Popen([sys.executable, "-m", "surrogate_hop.cli", "dataset", str(path),
                             "-n", str(n), "--chunk", str(chunk), "--quiet"], cwd=REPO,
                            env=dict(os.environ, PYTHONPATH=str(REPO)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            try:
                with h5py.File(path, "r", locking=False) as f:
                    if f["chunk_done"][:].sum() >= 1:
                        break
            except (OSError, KeyError):
                pass
            time.sleep(0.01)
        assert proc.poll() is None, "the first writer finished before the second could try"
        for force in (True, False):
            with pytest.raises(SurrogateHopError, match="in use by another process"):
                dataset.generate(path, n=n, chunk_size=chunk, force=force, resume=not force,
                                 progress=False)
        out, err = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"{n} of {n} rows done (complete)" in out
    ds = dataset.load(path)                     # whole, checksums and all
    assert ds.complete and len(ds) == n
    rows = np.random.default_rng(0).choice(n, 50, replace=False)
    Y, status = exact.step_flat_batch(ds.inputs[rows])
    assert np.array_equal(status, ds.status[rows])
    assert np.array_equal(Y, ds.outputs[rows], equal_nan=True)


# -- corrupt chunks and damaged files -----------------------------------------------

@pytest.mark.parametrize("name", ROWS)
@pytest.mark.parametrize("k", [0, 7])
def test_a_corrupt_chunk_is_named_and_recomputed_by_resume(tmp_path, reference, capsys, name, k):
    """Before: --resume called a bit-flipped file complete, and fit crashed on it."""
    path = tmp_path / "flipped.h5"
    shutil.copy(reference, path)
    flip_chunk(path, name, k, offset=40, mask=0x5A)
    a, b = chunk_of(k)
    with pytest.raises(SurrogateHopError) as exc:
        dataset.load(path)
    assert f"chunk {k} (rows {a}-{b - 1}) of /{name} fails its checksum" in str(exc.value)
    assert "--resume" in str(exc.value)
    rc, out, err = cli(capsys, "fit", path, "-o", tmp_path / "s.h5", "--quiet")
    assert rc == 2 and f"chunk {k} (rows {a}-{b - 1}) of /{name}" in err[0]
    rc, out, err = cli(capsys, "dataset", path, *OPTS, "--resume")
    assert rc == 0, err
    assert err == [f"surrogate-hop dataset: {path}: chunk {k} (rows {a}-{b - 1}) fails its "
                   "checksum; computing it again"]
    assert f"recomputed 1 damaged chunk: {k}" in out and "250 rows" in out
    assert_same(path, reference)


def test_a_chunk_marked_done_but_never_computed_is_recomputed(tmp_path, reference, capsys):
    """A flag set without its rows (the failure this file format guards against)."""
    path = tmp_path / "flag.h5"
    shutil.copy(reference, path)
    with h5py.File(path, "a") as f:
        for name in ROWS:
            fill = -1 if name == "status" else np.nan
            f[name][750:1000] = fill
    with pytest.raises(SurrogateHopError, match=r"chunk 3 \(rows 750-999\) is marked done but"):
        dataset.load(path)
    rc, out, err = cli(capsys, "dataset", path, *OPTS, "--resume")
    assert rc == 0 and "chunk 3 (rows 750-999) is marked done but its status column" in err[0]
    assert_same(path, reference)


def test_changed_inputs_in_a_done_chunk_are_recomputed(tmp_path, reference, capsys):
    path = tmp_path / "inputs.h5"
    shutil.copy(reference, path)
    with h5py.File(path, "a") as f:    # rewritten through HDF5: the checksum is valid
        f["inputs"][1000] = f["inputs"][1000] * 1.5
    rc, out, err = cli(capsys, "dataset", path, *OPTS, "--resume")
    assert rc == 0 and "chunk 4 (rows 1000-1249) holds inputs that differ from the design" in err[0]
    assert_same(path, reference)


@pytest.mark.parametrize("damage, words", [
    (lambda p: p.write_bytes(b"\0" * 8 + p.read_bytes()[8:]), "not an HDF5 file"),
    (lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]), "damaged"),
    (lambda p: p.write_bytes(b""), "not an HDF5 file"),
], ids=["superblock", "truncated", "empty"])
def test_a_damaged_file_is_one_line_everywhere(tmp_path, reference, capsys, damage, words):
    path = tmp_path / "damaged.h5"
    shutil.copy(reference, path)
    damage(path)
    for call in (lambda: dataset.load(path), lambda: dataset.read_attrs(path),
                 lambda: dataset.generate(path, resume=True, **KW)):
        with pytest.raises(SurrogateHopError, match=words):
            call()
    for argv in (["dataset", path, *OPTS, "--resume"], ["fit", path, "-o", tmp_path / "s.h5"]):
        rc, _, err = cli(capsys, *argv)
        assert rc == 2 and len(err) == 1 and words in err[0]


def test_version_1_files_are_still_read_and_resumed(tmp_path, reference):
    """Files of format version 1 (gzip chunks, no checksum) from before this
    change: read as before, and an incomplete one is resumed (each chunk
    still checked by its status and design)."""
    path = tmp_path / "v1.h5"
    with h5py.File(reference, "r") as r, h5py.File(path, "w") as f:
        for name in ROWS:
            f.create_dataset(name, data=r[name][:], chunks=r[name].chunks, compression="gzip",
                             compression_opts=4, shuffle=True)
        f["chunk_done"] = r["chunk_done"][:]
        for key, value in r.attrs.items():
            f.attrs[key] = value
        f.attrs["format_version"] = 1
        f["chunk_done"][5:] = False
        f.attrs["complete"] = False
        for name in ROWS:
            f[name][1250:] = -1 if name == "status" else np.nan
    part = dataset.load(path)
    assert len(part) == 1250 and part.attrs["format_version"] == 1
    info = dataset.generate(path, resume=True, **KW)
    assert info.complete and info.n_computed == 750
    assert_same(path, reference)


# -- whole files: surrogates, figures, compare's outputs -------------------------------

class _FullDisk:
    """A file object whose writes fail as on a full disk."""

    def __init__(self, fh):
        self._fh = fh

    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()
        return False


def _full_disk(monkeypatch):
    real = os.fdopen
    monkeypatch.setattr(files.os, "fdopen", lambda fd, *a, **k: _FullDisk(real(fd, *a, **k)))


def test_a_surrogate_written_on_a_full_disk_keeps_the_old_file(tmp_path, monkeypatch):
    sur = surrogate.load()
    path = tmp_path / "s.h5"
    path.write_bytes(b"the old surrogate")
    _full_disk(monkeypatch)
    with pytest.raises(SurrogateHopError) as exc:
        sur.save(path, force=True)
    assert str(exc.value) == (f"writing {path} failed: No space left on device (the disk or a "
                              "quota is full, or a file-size limit is reached); the old file, "
                              "if any, is unchanged")
    assert path.read_bytes() == b"the old surrogate" and no_temporaries(tmp_path)
    monkeypatch.undo()
    sur.save(path, force=True)
    again = surrogate.load(path)
    assert np.array_equal(again.coefficients, sur.coefficients)


def test_fit_on_a_full_disk_is_one_line(tmp_path, reference, monkeypatch, capsys):
    _full_disk(monkeypatch)
    out = tmp_path / "s.h5"
    rc, _, err = cli(capsys, "fit", reference, "-o", out, "--degrees", "1", "--cells",
                     "xd=1,v_td=1,theta=1,Pb=1,Pt=1", "--quiet")
    assert rc == 2 and len(err) == 1 and "No space left on device" in err[0]
    assert not out.exists() and no_temporaries(tmp_path)


def test_compare_outputs_on_a_full_disk_leave_no_part(tmp_path, monkeypatch):
    result = {"step_map": [{"method": "m", "time_per_step_s": 1e-6, "rms": [1e-3] * 4,
                            "p99": [float("nan")] * 4, "max": [1e-3] * 4}],
              "runs": [], "scipy_replans": []}
    paths = compare.write_outputs(result, "table", tmp_path)
    assert [Path(p).name for p in paths] == ["compare.json", "compare.md", "compare.png"]
    text = Path(paths[0]).read_text()
    assert "NaN" not in text and '"p99": [\n    null' in text     # strict JSON
    before = {p: Path(p).read_bytes() for p in paths}
    _full_disk(monkeypatch)
    with pytest.raises(SurrogateHopError, match="No space left on device"):
        compare.write_outputs(result, "other table", tmp_path)
    assert {p: Path(p).read_bytes() for p in paths} == before and no_temporaries(tmp_path)
