"""The bad-input half of the fault suite: every entry refuses bad values with
one clear line, before any work.

Command line (``main(argv)`` in-process, never reaching the planner): exit
status 2 and exactly one line on stderr, "surrogate-hop CMD: error: ...",
naming the value. Python API: one SurrogateHopError (never a TypeError,
OverflowError, MemoryError, numpy's or h5py's errors, and never a silent
conversion) whose message names the value. Each case is a value that used
to give a traceback, a hang or a silent acceptance, or a neighbour of one.

The durability half (full disk, kills, two writers, corrupt chunks) is in
``test_durability.py``.
"""
import json
import os
import shutil

import h5py
import numpy as np
import pytest

from hdf5_files import flip_chunk
from surrogate_hop import SurrogateHopError, compare, dataset, exact, surrogate
from surrogate_hop.cli import main
from surrogate_hop.surrogate.fit import fit_arrays, parse_cells
from surrogate_hop.terrain import BLOCKS_MAX, Terrain

Q_OK = [1.1, 1.2, 0.26, 1.0, 1.0]          # xd, y_rel, theta, Pb, Pt: a good step
SMALL = dict(n=1000, seed=3, chunk_size=250, progress=False)


# -- files the cases point at ------------------------------------------------

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A folder of good and bad inputs, made once (a few seconds in all)."""
    d = tmp_path_factory.mktemp("faults")
    paths = {"dir": d}
    paths["ds"] = d / "ds.h5"
    dataset.generate(paths["ds"], **SMALL)
    paths["text"] = d / "notes.h5"
    paths["text"].write_text("not HDF5\n")
    paths["other"] = d / "other.h5"
    with h5py.File(paths["other"], "w") as f:
        f["x"] = np.zeros(3)
    paths["blocker"] = d / "a-file"        # a file where a folder should be
    paths["blocker"].write_text("x")
    paths["existing"] = d / "existing.h5"
    paths["existing"].write_text("keep me")
    # an incomplete dataset: two of four chunks
    paths["incomplete"] = d / "incomplete.h5"
    shutil.copy(paths["ds"], paths["incomplete"])
    with h5py.File(paths["incomplete"], "a") as f:
        f["chunk_done"][2:] = False
        f.attrs["complete"] = False
    # a dataset with a flipped byte inside a chunk of /outputs
    paths["flipped"] = d / "flipped.h5"
    shutil.copy(paths["ds"], paths["flipped"])
    flip_chunk(paths["flipped"], "outputs", 1)
    # a dataset whose attribute n is text
    paths["bad_attr"] = d / "bad_attr.h5"
    shutil.copy(paths["ds"], paths["bad_attr"])
    with h5py.File(paths["bad_attr"], "a") as f:
        f.attrs["n"] = "many"
    # surrogates: a NaN coefficient, a flipped byte, a dataset in its place
    shipped = surrogate.default_path()
    paths["sur_nan"] = d / "sur_nan.h5"
    shutil.copy(shipped, paths["sur_nan"])
    with h5py.File(paths["sur_nan"], "a") as f:
        c = f["coefficients"][()]
        c[3, 1, 2] = np.nan
        del f["coefficients"]
        f["coefficients"] = c
    paths["sur_flip"] = d / "sur_flip.h5"
    shutil.copy(shipped, paths["sur_flip"])
    flip_chunk(paths["sur_flip"], "coefficients", 0)
    return paths


def one_line_cli(capsys, argv):
    """Run the command in-process; the exit status and its one stderr line."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:     # argparse exits itself
        rc = exc.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    return rc, lines[0]


def expand(args, files, tmp_path):
    """Case arguments with placeholders: {ds} -> a file of the fixture, {tmp} -> tmp_path."""
    out = []
    for a in args:
        a = str(a)
        for key, p in files.items():
            a = a.replace("{" + key + "}", str(p))
        out.append(a.replace("{tmp}", str(tmp_path)))
    return out


# -- the command line --------------------------------------------------------

DATASET_CASES = [
    # (arguments after "dataset OUT", words the error must contain)
    (["-n", "0"], ["n must be a whole number in [1, 100000000]", "got 0"]),
    (["-n", "-5"], ["n must be", "got -5"]),
    (["-n", "100000001"], ["n must be", "100000001"]),
    (["-n", "2000000000", "--sampler", "lhs"], ["n must be", "2000000000"]),
    (["-n", "20000000", "--sampler", "lhs"], ["--sampler lhs", "10000000"]),
    (["-n", "2e9"], ["-n", "'2e9'"]),
    (["-n", "abc"], ["-n", "'abc'"]),
    (["-n", ""], ["-n", "''"]),
    (["--seed", "-1"], ["seed must be a whole number in [0, 9223372036854775807]", "-1"]),
    (["--seed", str(2 ** 63)], ["seed", str(2 ** 63)]),
    (["--seed", str(2 ** 70)], ["seed", str(2 ** 70)]),
    (["--seed", "1.5"], ["--seed", "'1.5'"]),
    (["--seed", "x"], ["--seed", "'x'"]),
    (["--sampler", "halton"], ["--sampler", "'halton'"]),
    (["--sampler", ""], ["--sampler", "''"]),
    (["--box="], ["empty box"]),
    (["--box", ","], ["empty box"]),
    (["--box", "xd"], ["'xd'", "name=low:high"]),
    (["--box", "xd=1"], ["'xd=1'", "two numbers"]),
    (["--box", "xd=a:b"], ["'xd=a:b'", "two numbers"]),
    (["--box", "xd=2:1"], ["xd=2:1", "lower end must be below"]),
    (["--box", "xd=-1:1"], ["xd=-1:1", "positive"]),
    (["--box", "xd=0:1"], ["xd=0:1", "positive"]),
    (["--box", "theta=5:30"], ["theta_deg"]),
    (["--box", "theta_deg=-5:30"], ["theta_deg=-5:30", "0 <= theta_deg < 90"]),
    (["--box", "theta_deg=5:95"], ["theta_deg=5:95", "0 <= theta_deg < 90"]),
    (["--box", "Pb=-1:5"], ["Pb=-1:5", "forces must be >= 0"]),
    (["--box", "Pt=-2:-1"], ["Pt=-2:-1", "forces must be >= 0"]),
    (["--box", "v_td=-0.1:1"], ["v_td=-0.1:1", ">= 0"]),
    (["--box", "speed=1:2"], ["unknown box coordinate 'speed'"]),
    (["--box", "xd=1:2,xd=1:3"], ["'xd' is given twice"]),
    (["--box", "xd=nan:1"], ["xd=nan:1", "finite"]),
    (["--box", "xd=0.5:inf"], ["xd=0.5:inf", "finite"]),
    (["--box", "xd=1e400:1e401"], ["finite"]),
    (["--beta", "0"], ["beta must be in [0.01, 100000]", "got 0.0"]),
    (["--beta", "-1"], ["beta must be", "-1.0"]),
    (["--beta", "nan"], ["beta must be a finite number", "nan"]),
    (["--beta", "inf"], ["beta must be a finite number", "inf"]),
    (["--beta", "1e6"], ["beta must be in", "1000000.0"]),
    (["--beta", "1e-3"], ["beta must be in", "0.001"]),
    (["--beta", "abc"], ["--beta", "'abc'"]),
    (["--rtol", "1"], ["rtol must be in [2.3e-14, 0.0001]", "got 1.0"]),
    (["--rtol", "0.5"], ["rtol must be in", "0.5"]),
    (["--rtol", "0"], ["rtol must be in", "0.0"]),
    (["--rtol=-1e-12"], ["rtol must be in", "-1e-12"]),
    (["--rtol", "1e-16"], ["rtol must be in", "1e-16"]),
    (["--rtol", "nan"], ["rtol must be a finite number", "nan"]),
    (["--atol", "0"], ["atol must be in [1e-20, 0.0001]", "0.0"]),
    (["--atol", "1"], ["atol must be in", "1.0"]),
    (["--atol", "1e-30"], ["atol must be in", "1e-30"]),
    (["--atol", "inf"], ["atol must be a finite number", "inf"]),
    (["--atol", "x"], ["--atol", "'x'"]),
    (["--chunk", "0"], ["chunk_size must be a whole number in [1, 16777216]", "got 0"]),
    (["--chunk", "-1"], ["chunk_size", "-1"]),
    (["--chunk", str(2 ** 24 + 1)], ["chunk_size", str(2 ** 24 + 1)]),
    (["--chunk", "1.5"], ["--chunk", "'1.5'"]),
    (["--resume", "--force"], ["exclude each other"]),
    (["--bogus"], ["unrecognized arguments: --bogus"]),
    (["extra-positional"], ["unrecognized arguments: extra-positional"]),
]


@pytest.mark.parametrize("args, words", DATASET_CASES, ids=[" ".join(c[0]) or "empty"
                                                             for c in DATASET_CASES])
def test_dataset_option_is_refused_in_one_line(capsys, tmp_path, args, words):
    out = tmp_path / "out.h5"
    rc, line = one_line_cli(capsys, ["dataset", out, "--quiet", *args])
    assert rc == 2 and line.startswith("surrogate-hop dataset: error: ")
    for w in words:
        assert w in line, line
    assert not out.exists()          # refused before anything was written


DATASET_PATH_CASES = [
    # (output path, extra arguments, words)
    ("{dir}", [], ["is a folder"]),
    ("{blocker}/ds.h5", [], ["a-file is a file, not a folder"]),
    ("{blocker}/sub/ds.h5", [], ["a-file is a file, not a folder"]),
    ("{tmp}/missing/ds.h5", [], ["does not exist"]),
    ("{ds}", [], ["exists; use --force to overwrite it or --resume"]),
    ("{existing}", [], ["exists; use --force"]),
    ("{text}", ["--resume"], ["not an HDF5 file"]),
    ("{other}", ["--resume"], ["not a surrogate-hop dataset"]),
    ("{bad_attr}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "250"],
     ["damaged dataset", "attribute 'n'", "'many'"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "4", "--chunk", "250"],
     ["seed=3, not seed=4"]),
    ("{ds}", ["--resume", "-n", "1001", "--seed", "3", "--chunk", "250"], ["n=1000, not n=1001"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "200"],
     ["chunk_size=250, not chunk_size=200"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "250", "--sampler", "lhs"],
     ["sampler=sobol, not sampler=lhs"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "250", "--beta", "30"],
     ["beta=40.0, not beta=30.0"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "250", "--rtol", "1e-10"],
     ["rtol=1e-12, not rtol=1e-10"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "250", "--atol", "1e-10"],
     ["atol=1e-12, not atol=1e-10"]),
    ("{ds}", ["--resume", "-n", "1000", "--seed", "3", "--chunk", "250", "--box", "Pt=0:4"],
     ["box=xd=0.5:1.9", "Pt=0:4"]),
]


@pytest.mark.parametrize("path, args, words", DATASET_PATH_CASES)
def test_dataset_path_is_refused_in_one_line(capsys, files, tmp_path, path, args, words):
    path, *args = expand([path, *args], files, tmp_path)
    before = open(path, "rb").read() if files["dir"] != path and _is_file(path) else None
    rc, line = one_line_cli(capsys, ["dataset", path, "--quiet", *args])
    assert rc == 2 and line.startswith("surrogate-hop dataset: error: ")
    for w in words:
        assert w in line, line
    if before is not None:
        assert open(path, "rb").read() == before     # a refused command changes nothing


def _is_file(p):
    import os
    return os.path.isfile(p)


FIT_CASES = [
    # (arguments after "fit", words)
    (["{tmp}/missing.h5"], ["missing.h5 does not exist"]),
    (["{dir}"], ["is a folder"]),
    (["{text}"], ["not an HDF5 file"]),
    (["{other}"], ["not a surrogate-hop dataset"]),
    (["{incomplete}"], ["incomplete", "500 of 1000 rows", "--resume"]),
    (["{flipped}"], ["damaged", "chunk 1 (rows 250-499) of /outputs", "--resume"]),
    (["{bad_attr}"], ["damaged dataset", "attribute 'n'"]),
    (["{ds}", "-o", "{dir}"], ["is a folder"]),
    (["{ds}", "-o", "{blocker}/s.h5"], ["a-file is a file, not a folder"]),
    (["{ds}", "-o", "{tmp}/missing/s.h5"], ["does not exist"]),
    (["{ds}", "-o", "{existing}"], ["existing.h5 exists; pass --force"]),
    (["{ds}", "-o", "{ds}", "--force"], ["would overwrite the dataset"]),
    (["{ds}", "-o", "{tmp}/s.h5", "--figures", "{blocker}/figs"], ["a-file is a file"]),
    (["{ds}", "--degrees", "0"], ["degrees must lie in 1..8", "'0'"]),
    (["{ds}", "--degrees", "9"], ["degrees must lie in 1..8", "'9'"]),
    (["{ds}", "--degrees", "a"], ["expected a range like 2-6", "'a'"]),
    (["{ds}", "--degrees", "3-2"], ["degrees must lie in 1..8", "'3-2'"]),
    (["{ds}", "--degrees", ""], ["--degrees"]),
    (["{ds}", "--degrees", "2-"], ["'2-'"]),
    (["{ds}", "--cells="], ["cells: empty"]),
    (["{ds}", "--cells", "xd"], ["cells: expected name=count", "'xd'"]),
    (["{ds}", "--cells", "xd=0"], ["cells of xd must be a whole number in [1, 12]", "got 0"]),
    (["{ds}", "--cells", "xd=13"], ["cells of xd", "got 13"]),
    (["{ds}", "--cells", "xd=-1"], ["cells of xd", "got -1"]),
    (["{ds}", "--cells", "xd=a"], ["cells: xd needs an integer count", "'a'"]),
    (["{ds}", "--cells", "foo=3"], ["unknown input(s) ['foo']"]),
    (["{ds}", "--cells", "xd=2,xd=3"], ["xd is given twice"]),
    (["{ds}", "--seed", "-1"], ["seed of the split must be a whole number", "-1"]),
    (["{ds}", "--seed", str(2 ** 64)], ["seed of the split", str(2 ** 64)]),
    (["{ds}", "--seed", "x"], ["--seed", "'x'"]),
    (["{ds}", "--bogus"], ["unrecognized arguments: --bogus"]),
]


@pytest.mark.parametrize("args, words", FIT_CASES, ids=[" ".join(c[0]) for c in FIT_CASES])
def test_fit_input_is_refused_in_one_line(capsys, files, tmp_path, args, words):
    args = expand(args, files, tmp_path)
    if "-o" not in args:
        args += ["-o", str(tmp_path / "s.h5")]
    rc, line = one_line_cli(capsys, ["fit", *args, "--quiet"])
    assert rc == 2 and line.startswith("surrogate-hop fit: error: ")
    for w in expand(words, files, tmp_path):
        assert w in line, line
    assert not (tmp_path / "s.h5").exists()


COMPARE_CASES = [
    (["--terrains", "foo:1"], ["unknown terrain kind 'foo'"]),
    (["--terrains", "stones"], ["kind:seed"]),
    (["--terrains", "stones:x"], ["kind:seed"]),
    (["--terrains", "stones:1.5"], ["kind:seed"]),
    (["--terrains", "stones:1:2"], ["kind:seed"]),
    (["--terrains", ":1"], ["unknown terrain kind ''"]),
    (["--terrains", "stones:-1"], ["seed of terrain 'stones' must be a whole number", "-1"]),
    (["--terrains", "flat:-3"], ["seed of terrain 'flat'", "-3"]),
    (["--terrains", f"mixed:{2 ** 70}"], ["seed of terrain 'mixed'", str(2 ** 70)]),
    (["--terrains", "stones:0", "bogus:0"], ["unknown terrain kind 'bogus'"]),
    (["--scipy-replans", "-1"], ["replan count must be a whole number in [0, 50]", "-1"]),
    (["--scipy-replans", "51"], ["replan count", "51"]),
    (["--scipy-replans", "x"], ["--scipy-replans", "'x'"]),
    (["--scipy-replans", "1.5"], ["--scipy-replans", "'1.5'"]),
    (["--out", "{blocker}"], ["a-file is a file, not a folder"]),
    (["--out", "{blocker}/sub"], ["a-file is a file, not a folder"]),
    (["--bogus"], ["unrecognized arguments: --bogus"]),
]


@pytest.mark.parametrize("args, words", COMPARE_CASES, ids=[" ".join(c[0]) for c in COMPARE_CASES])
def test_compare_option_is_refused_before_any_work(capsys, files, tmp_path, args, words):
    args = expand(args, files, tmp_path)
    if "--out" not in args:
        args += ["--out", str(tmp_path / "cmp")]
    rc, line = one_line_cli(capsys, ["compare", "--scipy-replans", "0", *args])
    assert rc == 2 and line.startswith("surrogate-hop compare: error: ")
    for w in words:
        assert w in line, line
    assert not (tmp_path / "cmp").exists()


# Terrain files: the same list feeds ``run --terrain-file`` (refused before
# any planning) and ``Terrain.from_json``.
TERRAIN_FILES = [
    # (file text, words)
    ("", ["not valid JSON"]),
    ("{blocks: []}", ["not valid JSON"]),
    ("[[0, 22, 0]]", ["must be a JSON object"]),
    ('{"length": 22}', ["missing the key 'blocks'"]),
    ('{"blocks": [[0, 22, 0]], "length": 22, "seed": 1}', ["unknown terrain key(s) ['seed']"]),
    ('{"blocks": "0 22 0"}', ["'blocks' must be a list"]),
    ('{"blocks": []}', ["at least one block"]),
    ('{"blocks": [[0, 22]]}', ["[0, 22] is not a list of three numbers"]),
    ('{"blocks": [[0, 22, 0, 1]]}', ["is not a list of three numbers"]),
    ('{"blocks": [[0, "22", 0]]}', ["is not a list of three numbers"]),
    ('{"blocks": [[0, 22, true]]}', ["is not a list of three numbers"]),
    ('{"blocks": [[0, 22, null]]}', ["is not a list of three numbers"]),
    ('{"blocks": [0, 22, 0]}', ["0 is not a list of three numbers"]),
    ('{"blocks": [[0, NaN, 0]]}', ["non-finite value"]),
    ('{"blocks": [[0, Infinity, 0]]}', ["non-finite value"]),
    ('{"blocks": [[0, 1e300, 0]]}', ["beyond x = 1000"]),
    ('{"blocks": [[0, 1001, 0]]}', ["beyond x = 1000"]),
    ('{"blocks": [[0, 22, 1e300]]}', ["height 1e+300", "[-100, 100]"]),
    ('{"blocks": [[0, 22, -101]]}', ["height -101", "[-100, 100]"]),
    ('{"blocks": [[0, 22, 0]], "length": ' + "9" * 400 + "}",
     ["terrain 'length' must be a number in (0, 1000]", "(400 chars)"]),
    ('{"blocks": [[0, ' + "9" * 400 + ", 0]]}", ["too large for a float"]),
    ('{"blocks": [[0, 22, 0]], "length": ' + "9" * 5000 + "}", ["cannot be read as a terrain"]),
    ('{"blocks": [[0, 22, 0]], "length": -5}', ["terrain 'length' must be in (0, 1000]"]),
    ('{"blocks": [[0, 22, 0]], "length": 0}', ["terrain 'length' must be in (0, 1000]"]),
    ('{"blocks": [[0, 22, 0]], "length": "22"}', ["terrain 'length' must be a number"]),
    ('{"blocks": [[0, 22, 0]], "length": true}', ["terrain 'length' must be a number"]),
    ('{"blocks": [[0, 22, 0]], "length": 1e9}', ["terrain 'length' must be in (0, 1000]"]),
    ('{"blocks": [[0, 22, 0]], "length": 10}', ["shorter than the last block"]),
    ('{"blocks": [[0, 5, 0], [4, 22, 0]]}', ["overlap"]),
    ('{"blocks": [[5, 22, 0], [0, 4, 0]]}', ["not sorted"]),
    ('{"blocks": [[0, 0, 0]]}', ["non-positive length"]),
    ('{"blocks": [[3, 1, 0]]}', ["non-positive length"]),
    ('{"blocks": [[-1, 22, 0]]}', ["starts at x = -1 < 0"]),
    (json.dumps({"blocks": [[i, i + 0.5, 0] for i in range(BLOCKS_MAX + 1)]}),
     [f"at most {BLOCKS_MAX} blocks, got {BLOCKS_MAX + 1}"]),
    ('{"blocks": [[0, 22, 0]], "pad": "' + "x" * 10_000_001 + '"}', ["is over 10 MB"]),
    ("\udcff", ["cannot read terrain file"]),
]


def _write_terrain(tmp_path, text):
    path = tmp_path / "terrain.json"
    with open(path, "w", encoding="utf-8", errors="surrogateescape") as fh:
        fh.write(text)
    return path


@pytest.mark.parametrize("text, words", TERRAIN_FILES, ids=[f"file{i}" for i in range(len(TERRAIN_FILES))])
def test_run_terrain_file_is_refused_before_any_planning(capsys, tmp_path, text, words):
    path = _write_terrain(tmp_path, text)
    rc, line = one_line_cli(capsys, ["run", "--terrain-file", path, "--quiet",
                                     "--out", tmp_path / "run"])
    assert rc == 2 and line.startswith("surrogate-hop run: error: ")
    for w in words:
        assert w in line, line


RUN_CASES = [
    # options of run that are refused before any planning (run's own checks
    # of --horizon etc. are the planner's; these are the terrain's and the
    # surrogate file's)
    (["--terrain", "stones", "--seed", "-1"], ["terrain seed must be a whole number", "-1"]),
    (["--terrain", "mixed", "--seed", str(2 ** 70)], ["terrain seed", str(2 ** 70)]),
    (["--terrain", "flat", "--seed", "-2"], ["terrain seed", "-2"]),
    (["--terrain-file", "{tmp}/missing.json"], ["missing.json' not found"]),
    (["--terrain-file", "{dir}"], ["is a folder"]),
    (["--surrogate", "{tmp}/missing.h5"], ["missing.h5 not found"]),
    (["--surrogate", "{dir}"], ["is a folder"]),
    (["--surrogate", "{text}"], ["not an HDF5 file"]),
    (["--surrogate", "{ds}"], ["not a surrogate file"]),
    (["--surrogate", "{sur_nan}"], ["damaged surrogate", "finite", "(3, 1, 2)"]),
    (["--surrogate", "{sur_flip}"], ["damaged surrogate"]),
]


@pytest.mark.parametrize("args, words", RUN_CASES, ids=[" ".join(c[0]) for c in RUN_CASES])
def test_run_input_is_refused_before_any_planning(capsys, files, tmp_path, args, words):
    args = expand(args, files, tmp_path)
    rc, line = one_line_cli(capsys, ["run", "--terrain", "flat", *args, "--quiet",
                                     "--out", tmp_path / "run"]
                            if "--terrain" not in args and "--terrain-file" not in args
                            else ["run", *args, "--quiet", "--out", tmp_path / "run"])
    assert rc == 2 and line.startswith("surrogate-hop run: error: ")
    for w in words:
        assert w in line, line


# -- the Python API ------------------------------------------------------------

def refused(call, *words):
    with pytest.raises(SurrogateHopError) as exc:
        call()
    msg = str(exc.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


Q_BAD = [
    # (Q, words): refused, never converted
    (np.array([Q_OK], dtype=complex), ["complex numbers"]),
    (np.array([Q_OK]).astype(str), ["strings"]),
    ([[str(v) for v in Q_OK]], ["strings"]),
    (np.array([Q_OK]).astype(bytes), ["byte strings"]),
    (np.ones((1, 5), dtype=bool), ["booleans"]),
    ([[1.1, 1.2, None, 1.0, 1.0]], ["None"]),
    ([[1.1, 1.2, 0.26, 1.0, "1"]], ["strings"]),
    (np.zeros((3, 4)), ["shape (n, 5)", "(3, 4)"]),
    (np.zeros((1, 1, 5)), ["shape (n, 5)", "(1, 1, 5)"]),
    (np.zeros(4), ["shape (n, 5)", "(4,)"]),
    (1.0, ["shape (n, 5)", "()"]),
    (None, ["array of numbers", "None"]),
    ("1.1,1.2,0.26,1,1", ["array of numbers", "str"]),
    ({"xd": 1.1}, ["array of numbers", "dict"]),
    ([[1, 2, 3, 4, 5], [1, 2]], ["rectangular"]),
    (np.array([[np.datetime64("2020-01-01")] * 5]), ["dates"]),
]


@pytest.mark.parametrize("Q, words", Q_BAD, ids=[f"Q{i}" for i in range(len(Q_BAD))])
def test_step_flat_batch_refuses_bad_rows(Q, words):
    refused(lambda: exact.step_flat_batch(Q), *words)


@pytest.mark.parametrize("Q, words", Q_BAD[:6], ids=[f"Q{i}" for i in range(6)])
def test_surrogate_refuses_bad_rows(Q, words):
    sur = surrogate.load()
    refused(lambda: sur.predict(Q), *words)
    refused(lambda: sur.jacobian(Q), *words)


PARAMETERS_BAD = [
    (dict(beta="40"), ["beta must be a number", "'40'"]),
    (dict(beta=None), ["beta must be a number", "None"]),
    (dict(beta=0.0), ["beta must be in [0.01, 100000]"]),
    (dict(beta=-1.0), ["beta must be in"]),
    (dict(beta=np.nan), ["beta must be a finite number"]),
    (dict(beta=1e6), ["beta must be in"]),
    (dict(beta=40 + 0j), ["beta must be a number", "complex"]),
    (dict(beta=True), ["beta must be a number", "bool"]),
    (dict(rtol=1.0), ["rtol must be in [2.3e-14, 0.0001]", "1.0"]),
    (dict(rtol=0.0), ["rtol must be in"]),
    (dict(rtol=1e-16), ["rtol must be in"]),
    (dict(rtol=np.inf), ["rtol must be a finite number"]),
    (dict(rtol="1e-12"), ["rtol must be a number", "'1e-12'"]),
    (dict(atol=0.0), ["atol must be in [1e-20, 0.0001]"]),
    (dict(atol=1e-300), ["atol must be in"]),
    (dict(atol=1.0), ["atol must be in"]),
    (dict(atol=None), ["atol must be a number", "None"]),
    (dict(full="yes"), ["full must be True or False", "'yes'"]),
    (dict(parallel=1), ["parallel must be True or False", "1"]),
]


@pytest.mark.parametrize("kwargs, words", PARAMETERS_BAD, ids=[str(c[0]) for c in PARAMETERS_BAD])
def test_step_flat_batch_refuses_bad_parameters(kwargs, words):
    refused(lambda: exact.step_flat_batch([Q_OK], **kwargs), *words)


STEP_BAD = [
    (dict(z=[0.0, 1.1]), ["apex z = (x, xd, y) must have 3 entries"]),
    (dict(z=[0.0, 1.1, 1.2, 0.0]), ["apex z", "3 entries"]),
    (dict(z=np.array([0, 1.1, 1.2], dtype=complex)), ["apex z", "complex numbers"]),
    (dict(z=["0", "1.1", "1.2"]), ["apex z", "strings"]),
    (dict(z=None), ["apex z", "None"]),
    (dict(u=[0.26, 1.0]), ["control u = (theta, Pb, Pt) must have 3 entries"]),
    (dict(u=["0.26", "1", "1"]), ["control u", "strings"]),
    (dict(u=[0.26, 1.0, 1j]), ["control u", "complex numbers"]),
    (dict(terr=None), ["terrain blocks", "None"]),
    (dict(terr=np.zeros((0, 3))), ["need 1 to 1000 rows"]),
    (dict(terr=np.zeros((2, 2))), ["terrain blocks must have shape (n, 3)"]),
    (dict(terr=[[5.0, 22.0, 0.0], [0.0, 4.0, 0.0]]), ["sorted"]),
    (dict(terr=[[0.0, 5.0, 0.0], [4.0, 22.0, 0.0]]), ["without overlapping"]),
    (dict(terr=[[0.0, np.nan, 0.0]]), ["finite numbers", "nan"]),
    (dict(terr=[["0", "22", "0"]]), ["terrain blocks", "strings"]),
    (dict(terr=[[i, i + 0.5, 0.0] for i in range(BLOCKS_MAX + 1)]), ["need 1 to 1000 rows"]),
    (dict(terr=[[0.0, 1e300, 0.0]]), ["|x| <= 1000"]),
    (dict(terr=[[0.0, 22.0, 1e3]]), ["|height| <= 100"]),
    (dict(beta=-1.0), ["beta must be in"]),
    (dict(rtol=1.0), ["rtol must be in"]),
]


@pytest.mark.parametrize("change, words", STEP_BAD, ids=[f"step{i}" for i in range(len(STEP_BAD))])
def test_step_refuses_bad_arguments(change, words):
    kwargs = dict(z=[0.0, 1.1, 1.2], u=[0.26, 1.0, 1.0], terr=Terrain.flat())
    kwargs.update(change)
    refused(lambda: exact.step(**kwargs), *words)


BLOCKS_BAD = [
    (np.array([[0, 22, 0]], dtype=complex), ["complex numbers"]),
    ([["0", "22", "0"]], ["strings"]),
    ([[False, True, False]], ["booleans"]),
    ([[0, 22, None]], ["None"]),
    ([[0, 22]], ["shape (m, 3)"]),
    ([], ["at least one block"]),
    (np.zeros((0, 3)), ["at least one block"]),
    ([[0, int("9" * 400), 0]], ["too large for a float"]),
    ([[0, 1e300, 0]], ["beyond x = 1000"]),
    ([[0, 22, 1e300]], ["has height 1e+300"]),
    ([[0, np.inf, 0]], ["non-finite value"]),
    ([[i, i + 0.5, 0] for i in range(20_000)], ["at most 1000 blocks, got 20000"]),
    ([[0, 5, 0], [4, 22, 0]], ["overlap"]),
    ([[5, 22, 0], [0, 4, 0]], ["not sorted"]),
    ([[-3, 22, 0]], ["starts at x = -3"]),
]


@pytest.mark.parametrize("blocks, words", BLOCKS_BAD, ids=[f"blocks{i}" for i in range(len(BLOCKS_BAD))])
def test_terrain_refuses_bad_blocks(blocks, words):
    refused(lambda: Terrain(blocks), *words)


LENGTH_BAD = [("22", ["must be a number", "'22'"]), (-1.0, ["must be in (0, 1000]"]),
              (0.0, ["must be in (0, 1000]"]), (np.nan, ["finite"]), (np.inf, ["finite"]),
              (1e300, ["must be in (0, 1000]"]), (22 + 0j, ["complex"]), (True, ["bool"]),
              (int("9" * 400), ["too large for a float", "(400 chars)"])]


@pytest.mark.parametrize("length, words", LENGTH_BAD, ids=[f"len{i}" for i in range(len(LENGTH_BAD))])
def test_terrain_refuses_a_bad_length(length, words):
    refused(lambda: Terrain([[0.0, 10.0, 0.0]], length), "terrain length", *words)
    refused(lambda: Terrain.flat(length), "flat: length", *words)


GENERATOR_BAD = [
    (Terrain.stepping_stones, dict(seed=-1), ["terrain seed must be a whole number", "-1"]),
    (Terrain.stepping_stones, dict(seed=1.5), ["terrain seed", "1.5"]),
    (Terrain.stepping_stones, dict(seed="1"), ["terrain seed", "'1'"]),
    (Terrain.stepping_stones, dict(seed=2 ** 70), ["terrain seed", str(2 ** 70)]),
    (Terrain.stepping_stones, dict(seed=None), ["terrain seed", "None"]),
    (Terrain.stepping_stones, dict(seed=True), ["terrain seed", "bool"]),
    (Terrain.stairs, dict(seed=-1), ["terrain seed"]),
    (Terrain.mixed, dict(seed=-1), ["terrain seed"]),
    (Terrain.stepping_stones, dict(seed=0, length=5.0), ["cannot fit the terrain into length 5"]),
    (Terrain.stepping_stones, dict(seed=0, length=1e4), ["length must be in (0, 1000]"]),
    (Terrain.stairs, dict(seed=0, length="22"), ["length must be a number", "'22'"]),
    (Terrain.stairs, dict(seed=0, length=1e300), ["length must be in (0, 1000]"]),
    (Terrain.mixed, dict(seed=0, length=np.nan), ["length must be a finite number"]),
    (Terrain.mixed, dict(seed=0, length=3.0), ["cannot fit"]),
    (Terrain.generate, dict(kind="foo"), ["unknown terrain kind 'foo'"]),
    (Terrain.generate, dict(kind=["stones"]), ["unknown terrain kind"]),
    (Terrain.generate, dict(kind="flat", seed=-1), ["terrain seed"]),
]


@pytest.mark.parametrize("make, kwargs, words", GENERATOR_BAD,
                         ids=[f"gen{i}" for i in range(len(GENERATOR_BAD))])
def test_generators_refuse_bad_arguments(make, kwargs, words):
    refused(lambda: make(**kwargs), *words)


@pytest.mark.parametrize("text, words", TERRAIN_FILES, ids=[f"file{i}" for i in range(len(TERRAIN_FILES))])
def test_from_json_refuses_bad_files(tmp_path, text, words):
    path = _write_terrain(tmp_path, text)
    refused(lambda: Terrain.from_json(path), "terrain", *words)


@pytest.mark.parametrize("x, words", [("1.5", ["x must be an array of numbers", "'1.5'"]),
                                      (1 + 2j, ["x must hold real numbers", "complex"]),
                                      ([1.0, "a"], ["x must hold real numbers", "strings"]),
                                      (None, ["x must be an array of numbers"])])
@pytest.mark.parametrize("view", ["height", "smooth_height", "cost", "is_safe_foothold"])
def test_terrain_views_refuse_bad_points(view, x, words):
    terr = Terrain.flat()
    refused(lambda: getattr(terr, view)(x), *words)


SURROGATE_FILES_BAD = [
    ("{tmp}/missing.h5", ["missing.h5 not found"]),
    ("{dir}", ["is a folder"]),
    ("{text}", ["not an HDF5 file"]),
    ("{ds}", ["not a surrogate file"]),
    ("{sur_nan}", ["damaged surrogate file", "coefficients must hold finite numbers", "(3, 1, 2)"]),
    ("{sur_flip}", ["damaged surrogate file"]),
]


@pytest.mark.parametrize("path, words", SURROGATE_FILES_BAD,
                         ids=[c[0] for c in SURROGATE_FILES_BAD])
def test_surrogate_load_refuses_bad_files(files, tmp_path, path, words):
    (path,) = expand([path], files, tmp_path)
    refused(lambda: surrogate.load(path), *words)


@pytest.mark.parametrize("edit, words", [
    (lambda f: f.attrs.__setitem__("beta", np.nan), ["surrogate beta must be a finite number"]),
    (lambda f: f.attrs.__setitem__("beta", 0.0), ["surrogate beta must be in"]),
    (lambda f: f.attrs.__setitem__("cells", np.array([5, 5, 3, 3])), ["cells: need 5 counts"]),
    (lambda f: f.attrs.__setitem__("cells", np.array([5, 5, 3, 3, -2])), ["cells must be"]),
    (lambda f: f.attrs.__setitem__("format_version", "one"), ["damaged surrogate file"]),
    (lambda f: f.__delitem__("coefficients"), ["damaged surrogate file", "coefficients"]),
    (lambda f: f.__delitem__("validity"), ["damaged surrogate file"]),
    (lambda f: _replace(f, "cell_edges", lambda e: np.where(np.isfinite(e), e * 0, e)),
     ["increasing cell faces"]),
    (lambda f: _replace(f, "cell_edges", lambda e: np.full_like(e, np.inf)),
     ["cell faces must hold finite numbers"]),
    (lambda f: _replace(f, "exponents", lambda e: e + 5), ["exponents must be whole numbers"]),
])
def test_surrogate_load_refuses_damaged_contents(tmp_path, edit, words):
    path = tmp_path / "sur.h5"
    shutil.copy(surrogate.default_path(), path)
    with h5py.File(path, "a") as f:
        edit(f)
    refused(lambda: surrogate.load(path), str(path), *words)


def _replace(f, name, change):
    data = change(f[name][()])
    del f[name]
    f[name] = data


GENERATE_BAD = [
    (dict(n=0), ["n must be a whole number in [1, 100000000]", "got 0"]),
    (dict(n=-1), ["n must be", "-1"]),
    (dict(n=1.5), ["n must be a whole number", "1.5"]),
    (dict(n="100"), ["n must be a whole number", "'100'"]),
    (dict(n=True), ["n must be a whole number", "bool"]),
    (dict(n=None), ["n must be a whole number", "None"]),
    (dict(n=10 ** 12, sampler="lhs"), ["n must be", str(10 ** 12)]),
    (dict(n=2 * 10 ** 7, sampler="lhs"), ["too large for --sampler lhs"]),
    (dict(seed=-1), ["seed must be a whole number in [0, 9223372036854775807]"]),
    (dict(seed=2 ** 64), ["seed must be", str(2 ** 64)]),
    (dict(seed=1.0), ["seed must be a whole number", "1.0"]),
    (dict(seed="0"), ["seed must be", "'0'"]),
    (dict(sampler="halton"), ["unknown sampler 'halton'"]),
    (dict(sampler=None), ["unknown sampler None"]),
    (dict(sampler=1), ["unknown sampler 1"]),
    (dict(box="xd=1:2"), ["dataset.Box"]),
    (dict(box=[0, 1, 2, 3, 4]), ["dataset.Box"]),
    (dict(beta="40"), ["beta must be a number", "'40'"]),
    (dict(beta=0.0), ["beta must be in"]),
    (dict(rtol=1.0), ["rtol must be in"]),
    (dict(atol=-1.0), ["atol must be in"]),
    (dict(chunk_size=0), ["chunk_size must be a whole number in [1, 16777216]"]),
    (dict(chunk_size=2 ** 25), ["chunk_size", str(2 ** 25)]),
    (dict(chunk_size=512.0), ["chunk_size must be a whole number"]),
    (dict(resume="yes"), ["resume must be True or False"]),
    (dict(force=1), ["force must be True or False"]),
    (dict(progress=None), ["progress must be True or False"]),
    (dict(resume=True, force=True), ["exclude each other"]),
]


@pytest.mark.parametrize("change, words", GENERATE_BAD, ids=[str(c[0]) for c in GENERATE_BAD])
def test_generate_refuses_bad_options(tmp_path, change, words):
    kwargs = dict(n=100, progress=False)
    kwargs.update(change)
    path = tmp_path / "d.h5"
    refused(lambda: dataset.generate(path, **kwargs), *words)
    assert not path.exists()


@pytest.mark.parametrize("path, words", [
    (None, ["the dataset path must be a file name", "None"]),
    (123.5, ["the dataset path must be a file name"]),
    ("{dir}", ["is a folder"]),
    ("{blocker}/d.h5", ["is a file, not a folder"]),
    ("{tmp}/missing/d.h5", ["does not exist"]),
])
def test_generate_refuses_bad_paths(files, tmp_path, path, words):
    if isinstance(path, str):
        (path,) = expand([path], files, tmp_path)
    refused(lambda: dataset.generate(path, n=100, progress=False), *words)


READER_FILES_BAD = [
    ("{tmp}/missing.h5", ["does not exist"]),
    ("{dir}", ["is a folder"]),
    ("{text}", ["not an HDF5 file"]),
    ("{other}", ["not a surrogate-hop dataset"]),
    ("{bad_attr}", ["damaged dataset: attribute 'n'", "'many'"]),
    (None, ["the dataset path must be a file name"]),
]


@pytest.mark.parametrize("reader, path, words", [
    *((dataset.load, p, w) for p, w in READER_FILES_BAD),
    *((dataset.read_attrs, p, w) for p, w in READER_FILES_BAD),
    # read_attrs reads no chunk; load reads them all, through their checksums
    (dataset.load, "{flipped}", ["is damaged: chunk 1 (rows 250-499) of /outputs fails its "
                                 "checksum", "--resume"]),
], ids=lambda v: getattr(v, "__name__", None) or str(v))
def test_dataset_readers_refuse_bad_files(files, tmp_path, reader, path, words):
    if isinstance(path, str):
        (path,) = expand([path], files, tmp_path)
    refused(lambda: reader(path), *words)


def test_load_refuses_a_bad_flag(files):
    refused(lambda: dataset.load(files["ds"], include_incomplete="yes"),
            "include_incomplete must be True or False")


BOX_TEXTS_BAD = [
    ("", ["empty box"]), (",,", ["empty box"]), ("xd", ["not name=low:high"]),
    ("xd=1", ["two numbers"]), ("xd=1:2:3", ["two numbers"]), ("xd=:", ["two numbers"]),
    ("xd=2:2", ["lower end must be below"]), ("theta=5:30", ["theta_deg"]),
    ("theta_deg=0:90", ["0 <= theta_deg < 90"]), ("v_td=-1:1", ["v_td must be >= 0"]),
    ("Pb=-1:1", ["forces must be >= 0"]), ("xd=nan:2", ["finite"]),
    ("XD=1:2", ["unknown box coordinate 'XD'"]), ("xd=1:2,xd=1:2", ["given twice"]),
]


@pytest.mark.parametrize("text, words", BOX_TEXTS_BAD, ids=[c[0] or "empty" for c in BOX_TEXTS_BAD])
def test_parse_box_refuses_bad_text(text, words):
    refused(lambda: dataset.parse_box(text), *words)


@pytest.mark.parametrize("low, words", [
    ([0.5, 0.02, 0.1, 0, 0j], ["complex numbers"]), (["0.5", 0.02, 0.1, 0, 0], ["strings"]),
    ([0.5, 0.02, 0.1, 0], ["5 lower and 5 upper ends"]),
])
def test_box_refuses_bad_ends(low, words):
    refused(lambda: dataset.Box(low, [1.9, 1.1, 0.5, 5, 5]), *words)


FIT_API_BAD = [
    (dict(degrees=()), ["at least one degree"]),
    (dict(degrees=(0,)), ["degree must be a whole number in [1, 8]", "got 0"]),
    (dict(degrees=(9,)), ["degree must be", "9"]),
    (dict(degrees=("a",)), ["degree must be a whole number", "'a'"]),
    (dict(degrees=(2.5,)), ["degree must be a whole number", "2.5"]),
    (dict(degrees="2-6"), ["degrees must be a sequence"]),
    (dict(degrees=3), ["degrees must be a sequence"]),
    (dict(cells=""), ["cells: empty"]),
    (dict(cells="xd=0"), ["cells of xd must be a whole number in [1, 12]"]),
    (dict(cells=(1, 2, 3)), ["need 5 counts"]),
    (dict(cells=(1, 1, 1, 1, 1.5)), ["cells of Pt must be a whole number", "1.5"]),
    (dict(cells={"foo": 1}), ["unknown input(s) ['foo']"]),
    (dict(cells=7), ["need 5 counts"]),
    (dict(seed=-1), ["seed of the split must be a whole number", "-1"]),
    (dict(seed=1.5), ["seed of the split", "1.5"]),
    (dict(seed="0"), ["seed of the split", "'0'"]),
    (dict(force="yes"), ["force must be True or False"]),
    (dict(progress=2), ["progress must be True or False"]),
]


@pytest.mark.parametrize("change, words", FIT_API_BAD, ids=[str(c[0]) for c in FIT_API_BAD])
def test_fit_dataset_refuses_bad_options_before_the_fit(files, tmp_path, change, words):
    kwargs = dict(progress=False)
    kwargs.update(change)
    out = tmp_path / "s.h5"
    refused(lambda: surrogate.fit_dataset(files["ds"], out, **kwargs), *words)
    assert not out.exists()


@pytest.mark.parametrize("arrays, words", [
    (dict(inputs=np.zeros((200, 5), dtype=complex)), ["inputs must hold real numbers"]),
    (dict(status=np.full(200, 99)), ["status must hold exact.STATUS codes", "99"]),
    (dict(status=np.full(200, "0")), ["status must hold real numbers", "strings"]),
    (dict(inputs=np.full((200, 5), np.nan)), ["inputs must be finite"]),
    (dict(outputs=np.zeros((200, 3))), ["fit needs inputs (n, 5), outputs (n, 4)"]),
    (dict(beta=np.inf), ["beta must be a finite number"]),
])
def test_fit_arrays_refuses_bad_arrays(arrays, words):
    kw = dict(inputs=np.ones((200, 5)), outputs=np.zeros((200, 4)), status=np.zeros(200),
              stance=np.zeros((200, 6)), box_low=dataset.DEFAULT_BOX.low,
              box_high=dataset.DEFAULT_BOX.high, beta=40.0)
    kw.update(arrays)
    refused(lambda: fit_arrays(**kw), *words)


def test_parse_cells_keeps_its_defaults_only_for_none():
    assert parse_cells(None) == surrogate.DEFAULT_CELLS
    refused(lambda: parse_cells(" "), "cells: empty")


@pytest.mark.parametrize("terrains, replans, words", [
    ([("stones", -1)], 0, ["seed of terrain 'stones'", "-1"]),
    ([("stones", 1.5)], 0, ["seed of terrain 'stones' must be a whole number", "1.5"]),
    ([("stones", "0")], 0, ["seed of terrain", "'0'"]),
    ([("foo", 0)], 0, ["unknown terrain kind 'foo'"]),
    ([("stones",)], 0, ["(kind, seed) pairs"]),
    ("stones:0", 0, ["terrains must be a list of (kind, seed) pairs"]),
    ([], 0, ["at least one terrain"]),
    ([("flat", 0)] * 501, 0, ["at most 500 terrains"]),
    ([("flat", 0)], -1, ["replan count must be a whole number in [0, 50]"]),
    ([("flat", 0)], 51, ["replan count", "51"]),
    ([("flat", 0)], 1.5, ["replan count", "1.5"]),
    ([("flat", 0)], True, ["replan count", "bool"]),
])
def test_compare_check_arguments_refuses(terrains, replans, words):
    refused(lambda: compare.check_arguments(terrains, replans), *words)


# -- the kernels: no uninitialised row, no exception ----------------------------

def test_non_finite_and_huge_rows_are_bad_input_with_nan_in_any_batch():
    """Before: xd >= 1e140 raised SystemError alone, and in a parallel batch left
    half the rows uninitialised, some flagged ok with finite garbage."""
    n = 10_000
    Q = np.tile(Q_OK, (n, 1))
    bad = np.zeros(n, dtype=bool)
    for col, value, every in ((0, 1e140, 7), (1, 1e300, 11), (3, np.nan, 13), (4, -np.inf, 17),
                              (2, 2e6, 19), (0, 1e7, 23)):
        Q[col::every, col] = value      # offsets differ so the columns mix
        bad[col::every] = True
    Y, status = exact.step_flat_batch(Q)
    Y1, status1 = exact.step_flat_batch(Q, parallel=False)
    ref, ref_status = exact.step_flat_batch([Q_OK])
    assert np.all(status[bad] == exact.STATUS_CODE["bad_input"]) and np.isnan(Y[bad]).all()
    assert np.all(status[~bad] == ref_status[0]) and np.all(Y[~bad] == ref[0])
    assert np.array_equal(status, status1) and np.array_equal(Y, Y1, equal_nan=True)


def test_exact_step_is_bad_input_beyond_the_input_limit():
    flat = Terrain.flat()
    for z, u in (([1e300, 1.1, 1.2], [0.26, 1, 1]), ([0, 1e140, 1.2], [0.26, 1, 1]),
                 ([0, 1.1, 1.2], [0.26, 1e7, 1]), ([0, 1.1, np.nan], [0.26, 1, 1])):
        res = exact.step(z, u, flat)
        assert res.status_name == "bad_input" and np.isnan(res.next_apex).all()


def test_a_kernel_that_raises_leaves_no_row_unwritten(monkeypatch):
    """A kernel that raises part-way (numba's ZeroDivisionError, a prange thread
    stopping): the rows it did not write are run again one by one, and a row
    that raises on its own is integrator_failure with NaN outputs."""
    from surrogate_hop.exact import stepmap as sm

    Q = np.tile(Q_OK, (6, 1))
    Q[4, 3] = 2.0                        # the row the fake kernel cannot compute
    real_serial = sm.flat_step_serial_kernel

    def batch(Q, beta, rtol, atol, out, status):
        status[0] = exact.OK            # one row written, then the kernel dies
        real_serial(Q[:1], beta, rtol, atol, out[:1], status[:1])
        raise SystemError("returned a result with an exception set")

    def serial(Q, beta, rtol, atol, out, status):
        if Q.shape[0] == 1 and Q[0, 3] == 2.0:
            raise ZeroDivisionError("division by zero")
        return real_serial(Q, beta, rtol, atol, out, status)

    monkeypatch.setattr(sm, "flat_step_batch_kernel", batch)
    monkeypatch.setattr(sm, "flat_step_serial_kernel", serial)
    Y, status = exact.step_flat_batch(Q)
    ref, _ = exact.step_flat_batch([Q_OK], parallel=False)
    assert status.tolist() == [0, 0, 0, 0, exact.STATUS_CODE["integrator_failure"], 0]
    assert np.isnan(Y[4]).all() and np.all(Y[[0, 1, 2, 3, 5]] == ref[0])


def test_the_initial_step_guard_returns_a_zero_step():
    """The root cause of the SystemError: a probe step that rounds to 0 was a
    division by zero inside the kernel; now it is a zero step (a step underflow)."""
    from surrogate_hop.exact import dop853

    f0 = np.ones(6)
    assert dop853.initial_step_finish(0.0, f0, f0, np.ones(6), 10.0) == 0.0
    assert dop853.initial_step_finish(1e-6, f0, f0, np.ones(6), 10.0) > 0.0


# -- damaged dataset attributes: every reader and writer names the attribute --------

ATTRIBUTES_BAD = [
    # (attribute, value or None to delete it, words)
    ("n", "many", ["attribute 'n'", "'many'"]),
    ("n", -5, ["attribute 'n'", "-5"]),
    ("n", 2 ** 40, ["attribute 'n'", str(2 ** 40)]),
    ("n", 1.5, ["attribute 'n'", "1.5"]),
    ("chunk_size", 0, ["attribute 'chunk_size'", "got 0"]),
    ("seed", -1, ["attribute 'seed'", "-1"]),
    ("sampler", "grid", ["attribute 'sampler'", "'grid'"]),
    ("beta", "x", ["attribute 'beta'", "'x'"]),
    ("rtol", -1.0, ["attribute 'rtol'", "-1.0"]),
    ("box_low", np.zeros(4), ["attribute 'box_low'", "shape (5,)"]),
    ("box_low", np.full(5, np.nan), ["attribute 'box_low'", "finite"]),
    ("box_high", np.zeros(5), ["attribute 'box_low'", "lower end must be below"]),
    ("status_names", "{", ["attribute 'status_names'", "JSON"]),
    ("format_version", "2", ["unknown dataset format version '2'"]),
    ("format_version", 99, ["format version 99, newer than"]),
    ("format", "something-else", ["not a surrogate-hop dataset"]),
    ("seed", None, ["attribute 'seed' is missing"]),
    ("box_high", None, ["attribute 'box_high' is missing"]),
]


@pytest.fixture(params=ATTRIBUTES_BAD, ids=[f"{a}={v!r}" for a, v, _ in ATTRIBUTES_BAD])
def bad_attrs(request, files, tmp_path):
    key, value, words = request.param
    path = tmp_path / "attrs.h5"
    shutil.copy(files["ds"], path)
    with h5py.File(path, "a") as f:
        if value is None:
            del f.attrs[key]
        else:
            f.attrs[key] = value
    return path, words


@pytest.mark.parametrize("entry", ["load", "read_attrs", "resume"])
def test_damaged_attributes_are_named_by_the_api(bad_attrs, entry):
    path, words = bad_attrs
    call = {"load": lambda: dataset.load(path), "read_attrs": lambda: dataset.read_attrs(path),
            "resume": lambda: dataset.generate(path, resume=True, **SMALL)}[entry]
    before = path.read_bytes()
    refused(call, *words)
    assert path.read_bytes() == before


@pytest.mark.parametrize("command", ["fit", "dataset"])
def test_damaged_attributes_are_one_line_on_the_command_line(capsys, tmp_path, bad_attrs,
                                                             command):
    path, words = bad_attrs
    argv = (["fit", path, "-o", tmp_path / "s.h5"] if command == "fit" else
            ["dataset", path, "-n", SMALL["n"], "--seed", SMALL["seed"], "--chunk",
             SMALL["chunk_size"], "--resume"])
    rc, line = one_line_cli(capsys, [*argv, "--quiet"])
    assert rc == 2 and line.startswith(f"surrogate-hop {command}: error: ")
    for w in words:
        assert w in line, line


# -- read-only output folders: refused before any work ------------------------------

READ_ONLY_CASES = [
    (["dataset", "{ro}/ds.h5", "-n", "100"], "dataset", "cannot write the dataset in folder"),
    (["fit", "{ds}", "-o", "{ro}/s.h5"], "fit", "cannot write the surrogate in folder"),
    (["fit", "{ds}", "-o", "{tmp}/s.h5", "--figures", "{ro}/figs"], "fit",
     "cannot write the figures in folder"),
    (["compare", "--terrains", "flat:0", "--scipy-replans", "0", "--out", "{ro}/cmp"],
     "compare", "cannot write the compare output in folder"),
    (["compare", "--terrains", "flat:0", "--scipy-replans", "0", "--out", "{ro}"], "compare",
     "cannot write the compare output in folder"),
]


def _read_only_cli(capsys, files, tmp_path, args, command, words):
    ro = tmp_path / "ro"
    ro.mkdir(exist_ok=True)
    args = [a.replace("{ro}", str(ro)) for a in expand(args, files, tmp_path)]
    rc, line = one_line_cli(capsys, [*args, "--quiet"])
    assert rc == 2 and line.startswith(f"surrogate-hop {command}: error: {words} ")
    assert "choose another path" in line
    assert sorted(os.listdir(ro)) == [] and not (tmp_path / "s.h5").exists()


@pytest.mark.parametrize("args, command, words", READ_ONLY_CASES,
                         ids=[" ".join(c[0][:2]) + str(i) for i, c in enumerate(READ_ONLY_CASES)])
def test_a_read_only_folder_is_refused_before_any_work(capsys, files, tmp_path, monkeypatch,
                                                       args, command, words):
    """A folder no file can be created in (the probe's file creation fails as it
    does on a read-only folder; running as root, permission bits alone would
    not stop it). Before: compare and fit failed only after the work."""
    import tempfile

    real = tempfile.mkstemp
    ro = str(tmp_path / "ro")

    def mkstemp(*a, dir=None, **k):
        if dir is not None and os.path.abspath(str(dir)) == ro:
            raise PermissionError(13, "Permission denied")
        return real(*a, dir=dir, **k)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    _read_only_cli(capsys, files, tmp_path, args, command, words)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only folder")
@pytest.mark.parametrize("args, command, words", READ_ONLY_CASES,
                         ids=[" ".join(c[0][:2]) + str(i) for i, c in enumerate(READ_ONLY_CASES)])
def test_a_real_read_only_folder_is_refused_before_any_work(capsys, files, tmp_path, args,
                                                            command, words):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _read_only_cli(capsys, files, tmp_path, args, command, words)
    finally:
        ro.chmod(0o755)
