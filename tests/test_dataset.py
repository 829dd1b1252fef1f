"""The dataset writer/reader: designs, the box, the HDF5 round trip against the
exact map, the vertical-shift invariance behind storing y_rel only,
interrupt/kill-and-resume bit-identity, and clear errors."""
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import warnings

import h5py
import numpy as np
import pytest

from hdf5_files import assert_same_dataset
from surrogate_hop import SurrogateHopError, dataset, exact

SMALL = dict(n=3000, seed=1, chunk_size=512, progress=False)
# The kill/interrupt runs: many small chunks, so a run is long enough
# (a few seconds) to be stopped after its first chunk and before its last.
BIG = dict(n=120_000, chunk_size=2000)
TIMEOUT = 300  # s; generous: a cold numba cache compiles the kernels first


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("small") / "ds.h5"
    info = dataset.generate(path, **SMALL)
    return path, info


@pytest.fixture(scope="module")
def big_reference(tmp_path_factory):
    """An uninterrupted in-process run with the arguments of the CLI runs."""
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    dataset.generate(path, progress=False, **BIG)
    return path


def cli(*args):
    return [sys.executable, "-m", "surrogate_hop.cli", "dataset", *map(str, args)]


def wait_for_chunks(path, proc, at_least=1):
    """Poll a file being written by ``proc`` until ``at_least`` chunks are done.

    Read-only with HDF5 locking off: the writer holds an exclusive lock, and
    a half-flushed file may not open yet (retry).
    """
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the writer ended early: {proc.communicate()}"
        try:
            with h5py.File(path, "r", locking=False) as f:
                done = f["chunk_done"][:]
            if done.sum() >= at_least:
                return done
        except (OSError, KeyError):
            pass
        time.sleep(0.005)
    proc.kill()
    raise AssertionError("no chunk finished in time")


# -- box and design --------------------------------------------------------

def test_default_box_matches_the_brief():
    b = dataset.DEFAULT_BOX
    np.testing.assert_array_equal(b.low, [0.5, 0.02, math.radians(5), 0, 0])
    np.testing.assert_array_equal(b.high, [1.9, 1.1, math.radians(30), 5, 5])
    assert b.names == ("xd", "v_td", "theta", "Pb", "Pt")
    assert dataset.parse_box(b.to_text()) == b
    with pytest.raises((AttributeError, TypeError)):
        b.low = np.zeros(5)  # frozen
    with pytest.raises(ValueError):
        b.low[0] = 1.0        # read-only arrays


def test_parse_box_overrides_a_subset():
    b = dataset.parse_box(" theta_deg = 10:20 , Pt=1:2.5")
    assert b.low[2] == math.radians(10) and b.high[2] == math.radians(20)
    assert (b.low[4], b.high[4]) == (1.0, 2.5)
    for i in (0, 1, 3):
        assert b.low[i] == dataset.DEFAULT_BOX.low[i] and b.high[i] == dataset.DEFAULT_BOX.high[i]
    full = dataset.parse_box("xd=0.5:1.9,v_td=0.02:1.1,theta_deg=5:30,Pb=0:5,Pt=0:5")
    assert full == dataset.DEFAULT_BOX


@pytest.mark.parametrize("text, words", [
    ("speed=1:2", "unknown box coordinate"),
    ("xd=1:x", "expected two numbers"),
    ("xd=1", "expected two numbers"),
    ("xd", "not name=low:high"),
    ("", "empty box"),
    ("theta=0.1:0.2", "theta_deg"),
    ("xd=1:2,xd=1:3", "twice"),
    ("xd=2:1", "lower end must be below"),
    ("xd=0:1", "positive"),
    ("v_td=-1:1", ">= 0"),
    ("theta_deg=5:90", "0 <= theta_deg < 90"),
    ("theta_deg=-5:20", "0 <= theta_deg < 90"),
    ("Pb=-1:5", "forces"),
    ("Pt=0:inf", "finite"),
    ("Pt=nan:1", "finite"),
])
def test_parse_box_errors(text, words):
    with pytest.raises(SurrogateHopError, match=words) as exc:
        dataset.parse_box(text)
    assert "\n" not in str(exc.value)


def test_box_maps_to_inputs_and_back():
    b = dataset.DEFAULT_BOX
    U = dataset.design(1000, seed=3)
    Q = b.to_inputs(U)
    S = b.low + U * b.width
    np.testing.assert_array_equal(Q[:, [0, 2, 3, 4]], S[:, [0, 2, 3, 4]])
    np.testing.assert_array_equal(Q[:, 1], np.cos(S[:, 2]) + 0.5 * S[:, 1] ** 2)
    np.testing.assert_allclose(b.sampling_coordinates(Q), S, rtol=0, atol=1e-13)
    np.testing.assert_allclose(b.to_unit(Q), U, rtol=0, atol=1e-12)
    assert b.contains(Q).all()
    assert not b.contains(b.to_inputs(np.full((1, 5), 1.01))).any()
    with pytest.raises(SurrogateHopError, match=r"shape \(n, 5\)"):
        b.to_inputs(np.zeros((3, 4)))


@pytest.mark.parametrize("sampler", dataset.SAMPLERS)
def test_design_chunks_are_slices_of_the_whole(sampler):
    n = 5000
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no Sobol balance warning leaks out
        U = dataset.design(n, 7, sampler)
        parts = [dataset.design(n, 7, sampler, start=a, stop=min(n, a + 768))
                 for a in range(0, n, 768)]
    assert U.shape == (n, 5) and np.all((U >= 0) & (U < 1))
    assert np.concatenate(parts).tobytes() == U.tobytes()
    assert not np.array_equal(U, dataset.design(n, 8, sampler))
    if sampler == "lhs":  # one point per 1/n stratum in every coordinate
        for j in range(5):
            assert np.array_equal(np.sort(np.floor(U[:, j] * n)), np.arange(n))


def test_design_errors():
    with pytest.raises(SurrogateHopError, match="sampler"):
        dataset.design(10, 0, "grid")
    with pytest.raises(SurrogateHopError, match=r"n must be a whole number in \[1, 100000000\], got 0"):
        dataset.design(0, 0)
    with pytest.raises(SurrogateHopError, match="seed"):
        dataset.design(10, -1)
    with pytest.raises(SurrogateHopError, match="outside"):
        dataset.design(10, 0, start=5, stop=11)


# -- the file against the exact map ------------------------------------------

def test_round_trip_layout_and_attributes(small):
    path, info = small
    assert info.complete and info.n == info.n_done == SMALL["n"] and info.n_computed == SMALL["n"]
    assert sum(info.status_counts.values()) == SMALL["n"]
    assert info.rows_per_second > 0
    ds = dataset.load(path)
    n = SMALL["n"]
    assert ds.inputs.shape == (n, 5) and ds.inputs.dtype == np.float64
    assert ds.outputs.shape == (n, 4) and ds.outputs.dtype == np.float64
    assert ds.status.shape == (n,) and ds.status.dtype == np.int8
    assert ds.stance.shape == (n, 6) and ds.stance.dtype == np.float64
    assert ds.complete and ds.done.all() and len(ds) == n
    np.testing.assert_array_equal(ds.rows, np.arange(n))
    assert ds.box == dataset.DEFAULT_BOX
    assert ds.status_counts() == info.status_counts
    a = ds.attrs
    assert a == dataset.read_attrs(path)
    assert a["format"] == "surrogate-hop-dataset" and a["format_version"] == 2
    assert a["complete"] is True
    assert (a["n"], a["seed"], a["sampler"], a["chunk_size"]) == (n, 1, "sobol", 512)
    assert (a["beta"], a["rtol"], a["atol"]) == (40.0, 1e-12, 1e-12)
    assert a["box_coordinates"] == ["xd", "v_td", "theta", "Pb", "Pt"]
    assert a["input_columns"] == list(exact.INPUT_COLUMNS)
    assert a["output_columns"] == list(exact.OUTPUT_COLUMNS)
    assert a["stance_columns"] == list(dataset.STANCE_COLUMNS)
    assert a["status_names"] == exact.STATUS
    import numba
    import scipy
    import surrogate_hop
    assert a["version"] == surrogate_hop.__version__
    assert a["numba_version"] == numba.__version__ and a["scipy_version"] == scipy.__version__
    with h5py.File(path, "r") as f:
        assert json.loads(f.attrs["status_names"])["0"] == "ok"
        for name in ("inputs", "outputs", "status", "stance"):
            # format 2: a checksum per chunk, no compression, all allocated up front
            assert f[name].chunks[0] == 512 and f[name].fletcher32
            assert f[name].compression is None
            assert f[name].id.get_create_plist().get_alloc_time() == h5py.h5d.ALLOC_TIME_EARLY
        assert f["chunk_done"].shape == (-(-n // 512),)


def test_rows_equal_the_exact_map(small):
    path, _ = small
    ds = dataset.load(path)
    rows = np.random.default_rng(0).choice(len(ds), 400, replace=False)
    F, status = exact.step_flat_batch(ds.inputs[rows], full=True, parallel=False)
    np.testing.assert_array_equal(ds.status[rows], status)
    np.testing.assert_array_equal(ds.outputs[rows], F[:, :4])  # NaN == NaN here
    cols = [exact.FULL_COLUMNS.index(c) for c in dataset.STANCE_COLUMNS]
    np.testing.assert_array_equal(ds.stance[rows], F[:, cols])
    # failed steps have NaN outputs; stance columns exist iff the leg took off
    ok = ds.ok
    assert ok.mean() > 0.5
    assert np.isfinite(ds.outputs[ok]).all() and np.isnan(ds.outputs[~ok]).all()
    took_off = np.isin(ds.status, [exact.STATUS_CODE[s] for s in ("ok", "no_apex", "fell_backward")])
    assert np.isfinite(ds.stance[took_off]).all() and np.isnan(ds.stance[~took_off]).all()


def test_inputs_follow_the_design_and_cover_the_box(small):
    path, _ = small
    ds = dataset.load(path)
    box = ds.box
    U = dataset.design(SMALL["n"], SMALL["seed"], "sobol")
    assert box.to_inputs(U).tobytes() == ds.inputs.tobytes()
    S = ds.sampling_coordinates()
    # y_rel = cos(theta) + v_td^2 / 2 with v_td in the box
    np.testing.assert_allclose(ds.inputs[:, 1], np.cos(S[:, 2]) + 0.5 * S[:, 1] ** 2,
                               rtol=0, atol=1e-15)
    assert box.contains(ds.inputs).all()
    margin = 0.01 * box.width
    assert np.all(S.min(axis=0) < box.low + margin)
    assert np.all(S.max(axis=0) > box.high - margin)


def test_vertical_shift_invariance_of_the_flat_map(small):
    """A block at height h and an apex h + y_rel above ground: the same step,
    shifted by h. This is why the dataset stores y_rel only."""
    path, _ = small
    ds = dataset.load(path)
    rng = np.random.default_rng(1)
    ok_rows = rng.choice(np.flatnonzero(ds.ok), 12, replace=False)
    fail_rows = rng.choice(np.flatnonzero(~ds.ok), 4, replace=False)
    for h in (-0.6, 0.0, 0.35, 2.5):
        blocks = np.array([[-10.0, 40.0, h]])
        for i in np.concatenate([ok_rows, fail_rows]):
            xd, y_rel, theta, Pb, Pt = ds.inputs[i]
            res = exact.step([0.3, xd, h + y_rel], [theta, Pb, Pt], blocks)
            assert res.status == ds.status[i]
            if not res.success:
                continue
            dx, xd_next, y_rel_next, E = ds.outputs[i]
            assert res.next_apex[0] - 0.3 == pytest.approx(dx, abs=1e-12)
            assert res.next_apex[1] == pytest.approx(xd_next, abs=1e-12)
            assert res.next_apex[2] - h == pytest.approx(y_rel_next, abs=1e-12)
            assert res.energy == pytest.approx(E, abs=1e-12)
            assert res.foothold[1] == h


def test_lhs_file_round_trip(tmp_path):
    path = tmp_path / "lhs.h5"
    box = dataset.parse_box("Pb=1:2")
    dataset.generate(path, n=1500, seed=4, sampler="lhs", box=box, chunk_size=400,
                     progress=False)
    ds = dataset.load(path)
    assert ds.attrs["sampler"] == "lhs" and ds.box == box
    assert ds.inputs.tobytes() == box.to_inputs(dataset.design(1500, 4, "lhs")).tobytes()


# -- resume and interrupts ---------------------------------------------------

def test_interrupt_in_process_keeps_finished_chunks_and_resume_matches(tmp_path, small,
                                                                       monkeypatch):
    ref_path, _ = small
    path = tmp_path / "part.h5"
    real = exact.step_flat_batch
    calls = []

    def failing(Q, *args, **kwargs):
        if len(Q):
            calls.append(len(Q))
            if len(calls) == 3:  # as if Ctrl-C raised inside the third chunk
                raise KeyboardInterrupt
        return real(Q, *args, **kwargs)

    old_term = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(exact, "step_flat_batch", failing)
    with pytest.raises(KeyboardInterrupt):
        dataset.generate(path, **SMALL)
    monkeypatch.setattr(exact, "step_flat_batch", real)
    assert signal.getsignal(signal.SIGTERM) is old_term

    attrs = dataset.read_attrs(path)
    assert attrs["complete"] is False
    part = dataset.load(path)
    assert not part.complete and len(part) == 2 * 512
    everything = dataset.load(path, include_incomplete=True)
    assert len(everything) == SMALL["n"] and everything.done.sum() == 2 * 512
    assert np.all(everything.status[~everything.done] == dataset.NOT_COMPUTED)
    assert np.isnan(everything.outputs[~everything.done]).all()

    # the hint names the way out
    with pytest.raises(SurrogateHopError, match="--resume"):
        dataset.generate(path, **SMALL)
    info = dataset.generate(path, resume=True, **SMALL)
    assert info.complete and info.n_computed == SMALL["n"] - 2 * 512
    assert_same_dataset(path, ref_path)

    again = dataset.generate(path, resume=True, **SMALL)
    assert again.complete and again.n_computed == 0
    assert "already complete" in again.summary()


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signal handlers need the main thread")
def test_sigterm_in_process_finishes_the_chunk_then_stops(tmp_path, monkeypatch):
    path = tmp_path / "term.h5"
    real = exact.step_flat_batch
    calls = []

    def terminated(Q, *args, **kwargs):
        out = real(Q, *args, **kwargs)
        if len(Q):
            calls.append(len(Q))
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGTERM)
        return out

    old_term, old_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(exact, "step_flat_batch", terminated)
    with pytest.raises(KeyboardInterrupt):
        dataset.generate(path, **SMALL)
    assert signal.getsignal(signal.SIGTERM) is old_term
    assert signal.getsignal(signal.SIGINT) is old_int
    with h5py.File(path, "r") as f:
        done = f["chunk_done"][:]
        assert not f.attrs["complete"]
    # the chunk in flight when the signal came is kept, nothing after it
    np.testing.assert_array_equal(done, np.arange(len(done)) < 2)


def test_incomplete_summary_gives_the_resume_command(tmp_path):
    info = dataset.DatasetInfo(path="x.h5", n=10, n_done=4, complete=False,
                               status_counts={"ok": 3, "no_apex": 1}, elapsed=1.0,
                               rows_per_second=4.0, n_computed=4,
                               settings=dict(n=10, seed=2, sampler="sobol", beta=40.0,
                                             rtol=1e-12, atol=1e-12, chunk_size=8192,
                                             box=dataset.parse_box("Pb=0:1")))
    text = info.summary()
    assert "4 of 10 rows" in text and "75.00%" in text and "no_apex 1" in text
    assert ("surrogate-hop dataset x.h5 -n 10 --seed 2 --box "
            "'xd=0.5:1.9,v_td=0.02:1.1,theta_deg=5:30,Pb=0:1,Pt=0:5' --resume") in text


def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path, big_reference):
    path = tmp_path / "killed.h5"
    args = [path, "-n", BIG["n"], "--chunk", BIG["chunk_size"], "--quiet"]
    proc = subprocess.Popen(cli(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for_chunks(path, proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # readable right after the kill (the kernel drops a dead writer's lock)
    part = dataset.load(path, include_incomplete=True)
    n_chunks = -(-BIG["n"] // BIG["chunk_size"])
    done_chunks = part.done[::BIG["chunk_size"]]
    assert 1 <= done_chunks.sum() < n_chunks and not part.complete

    out = subprocess.run(cli(*args, "--resume"), capture_output=True, text=True,
                         timeout=TIMEOUT)
    assert out.returncode == 0, out.stderr
    assert "complete" in out.stdout
    assert_same_dataset(path, big_reference)


def _default_signals():
    # A shell that starts a job in the background ignores SIGINT in it, and
    # children inherit that; the CLI rightly keeps a signal its parent
    # ignores, so the writer must start with the default handlers.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_cli_interrupt_records_finished_chunks(tmp_path, big_reference, sig):
    path = tmp_path / "stopped.h5"
    proc = subprocess.Popen(cli(path, "-n", BIG["n"], "--chunk", BIG["chunk_size"], "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)
    try:
        wait_for_chunks(path, proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "surrogate-hop dataset: interrupted"
    assert "Traceback" not in err
    with h5py.File(path, "r") as f:  # closed cleanly: opens with locking on
        done = f["chunk_done"][:]
        assert not f.attrs["complete"]
    assert 1 <= done.sum() < len(done)
    # finished chunks are a prefix (the run stops after the chunk in flight)
    assert done[:done.sum()].all()
    dataset.generate(path, resume=True, progress=False, **BIG)
    assert_same_dataset(path, big_reference)


# -- errors ------------------------------------------------------------------

def test_resume_with_other_arguments_names_the_attribute(small):
    path, _ = small
    cases = [(dict(seed=2), "seed=1, not seed=2"), (dict(n=4000), "n=3000"),
             (dict(chunk_size=256), "chunk_size=512"), (dict(sampler="lhs"), "sampler=sobol"),
             (dict(beta=30.0), "beta=40.0"), (dict(rtol=1e-10), "rtol"),
             (dict(atol=1e-10), "atol"),
             (dict(box=dataset.parse_box("Pt=0:4")), "box=xd=0.5:1.9")]
    before = os.path.getmtime(path)
    for change, words in cases:
        kwargs = {**SMALL, **change}
        with pytest.raises(SurrogateHopError, match=words) as exc:
            dataset.generate(path, resume=True, **kwargs)
        assert "--force" in str(exc.value)
    assert os.path.getmtime(path) == before


def test_user_errors(tmp_path, small):
    existing, _ = small
    with pytest.raises(SurrogateHopError, match="use --force to overwrite it or --resume"):
        dataset.generate(existing, **SMALL)
    with pytest.raises(SurrogateHopError, match="does not exist"):
        dataset.generate(tmp_path / "no" / "such" / "ds.h5", **SMALL)
    with pytest.raises(SurrogateHopError, match="is a folder"):
        dataset.generate(tmp_path, **SMALL)
    with pytest.raises(SurrogateHopError, match=r"n must be a whole number in \[1, 100000000\], got 0"):
        dataset.generate(tmp_path / "a.h5", n=0, progress=False)
    with pytest.raises(SurrogateHopError, match=r"chunk_size must be a whole number in \[1, 16777216\], got 0"):
        dataset.generate(tmp_path / "a.h5", n=10, chunk_size=0, progress=False)
    with pytest.raises(SurrogateHopError, match="whole number"):
        dataset.generate(tmp_path / "a.h5", n=10.5, progress=False)
    with pytest.raises(SurrogateHopError, match="sampler"):
        dataset.generate(tmp_path / "a.h5", n=10, sampler="halton", progress=False)
    with pytest.raises(SurrogateHopError, match="beta"):
        dataset.generate(tmp_path / "a.h5", n=10, beta=-1.0, progress=False)
    with pytest.raises(SurrogateHopError, match="exclude each other"):
        dataset.generate(existing, resume=True, force=True, **SMALL)
    with pytest.raises(SurrogateHopError, match="Box"):
        dataset.generate(tmp_path / "a.h5", n=10, box="xd=1:2", progress=False)
    assert not (tmp_path / "a.h5").exists()

    text = tmp_path / "notes.h5"
    text.write_text("not a dataset\n")
    for call in (lambda: dataset.load(text), lambda: dataset.read_attrs(text),
                 lambda: dataset.generate(text, resume=True, **SMALL)):
        with pytest.raises(SurrogateHopError, match="not an HDF5 file"):
            call()
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(SurrogateHopError, match="not a surrogate-hop dataset"):
        dataset.load(other)
    with pytest.raises(SurrogateHopError, match="not a surrogate-hop dataset"):
        dataset.generate(other, resume=True, **SMALL)
    with pytest.raises(SurrogateHopError, match="does not exist"):
        dataset.load(tmp_path / "missing.h5")


def test_force_overwrites(tmp_path):
    path = tmp_path / "f.h5"
    path.write_text("old")
    info = dataset.generate(path, n=600, chunk_size=256, force=True, progress=False)
    assert info.complete and dataset.load(path).inputs.shape == (600, 5)


def test_damaged_dataset_is_reported(tmp_path, small):
    src, _ = small
    path = tmp_path / "damaged.h5"
    with h5py.File(src, "r") as a, h5py.File(path, "w") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v
        b["inputs"] = a["inputs"][:]
    with pytest.raises(SurrogateHopError, match="damaged"):
        dataset.load(path)


@pytest.mark.parametrize("extra, words", [
    ((), "exists; use --force to overwrite it or --resume"),
    (("--box", "speed=1:2"), "unknown box coordinate"),
    (("--resume", "--seed", "5"), "seed=1, not seed=5"),
])
def test_cli_prints_one_line_errors(small, tmp_path, extra, words):
    path, _ = small
    args = [path, "-n", SMALL["n"], "--chunk", SMALL["chunk_size"], "--seed", 1, *extra]
    out = subprocess.run(cli(*args), capture_output=True, text=True, timeout=TIMEOUT)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("surrogate-hop dataset: error: ")
    assert words in lines[0]


def test_cli_missing_folder(tmp_path):
    out = subprocess.run(cli(tmp_path / "nope" / "ds.h5", "-n", 10), capture_output=True,
                         text=True, timeout=TIMEOUT)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "does not exist" in out.stderr and len(out.stderr.strip().splitlines()) == 1
