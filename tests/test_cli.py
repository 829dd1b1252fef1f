"""The command line: one-line errors with exit 2, and a real run record."""
import json
import subprocess
import sys

import pytest


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "surrogate_hop.cli", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


@pytest.mark.parametrize("args, words", [
    (("run", "--terrain-file", "no-such-file.json"), "no-such-file.json"),
    (("run", "--horizon", "-1"), "horizon"),
    (("run", "--terrain", "flat", "--leg-length", "0"), "leg length"),
    (("run", "--surrogate", "no-such-surrogate.h5"), "no-such-surrogate.h5"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, args, words):
    r = cli(*args, "--quiet", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert words in lines[0]


@pytest.mark.parametrize("args, words", [
    (("run", "--extra-steps", "5"), "--extra-steps"),
    (("run", "--horizon", "-1"), "horizon must be in (0, 30]"),
    (("run", "--horizon", "1e9"), "horizon must be in (0, 30]"),
    (("run", "--horizon", "0.5"), "shorter than the shortest step"),
    (("run", "--leg-length", "0"), "leg length"),
    # a negative count used to run no replans, silently; a bad terrain was
    # found only after the step-map table's seconds
    (("compare", "--scipy-replans", "-1"), "replan count"),
    (("compare", "--terrains", "foo:1"), "unknown terrain kind 'foo'"),
    (("compare", "--terrains", "stones"), "kind:seed"),
])
def test_a_bad_option_is_refused_before_any_work(tmp_path, args, words):
    # without --quiet: a refusal before any work prints neither run's
    # "loading the planner's kernels" line, nor a progress bar, nor compare's
    # progress, and ends on the error (argparse's own checks print their
    # usage lines first); no output folder is made
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert words in lines[-1] and (len(lines) == 1 or lines[0].startswith("usage:")), r.stderr
    assert not any(w in r.stderr for w in ("loading", "hopping", "..."))
    assert not (tmp_path / "runs").exists() and not (tmp_path / "compare").exists()


def test_bad_terrain_json_is_one_line(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"blocks": [[0, 1, 0], [0.5, 2, 0]], "length": 2}))
    r = cli("run", "--terrain-file", str(f), "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_run_writes_the_record_and_figure(tmp_path):
    r = cli("run", "--terrain", "flat", "--planner", "exact", "--json", "--quiet",
            "--out", str(tmp_path / "flat"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout)
    assert rec["success"] and rec["planner"] == "exact"
    assert json.loads((tmp_path / "flat" / "run.json").read_text()) == rec
    assert (tmp_path / "flat" / "run.png").stat().st_size > 10_000
    assert rec["realtime"]["leg_length_m"] == 1.0
