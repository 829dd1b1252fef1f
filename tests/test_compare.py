"""The accuracy-against-speed trade-off, held in place without timing."""
import json
import subprocess
import sys

import numpy as np
import pytest

from surrogate_hop.planner import run
from surrogate_hop.planner.check import EXACT_STEP_BUDGET
from surrogate_hop.terrain import Terrain

MCOT_MARGIN = 0.01   # the surrogate planner's MCOT within 1 % of the exact planner's


@pytest.fixture(scope="module")
def mixed_runs():
    terr = Terrain.mixed(0)
    return run(terr, planner="surrogate"), run(terr, planner="exact")


def test_surrogate_planner_matches_exact_planner_mcot(mixed_runs):
    sur, ex = mixed_runs
    assert sur.success and ex.success
    assert abs(sur.mcot / ex.mcot - 1) <= MCOT_MARGIN


def test_surrogate_planner_exact_step_budget(mixed_runs):
    """Planning uses no exact step at all; each replan's exact check stays
    within its stated budget (the exact planner, for contrast, spends
    thousands)."""
    sur, ex = mixed_runs
    assert sur.counters["exact_evaluations_planning"] == 0
    assert sur.counters["exact_evaluations_check"] <= EXACT_STEP_BUDGET * len(sur.steps)
    assert ex.counters["exact_evaluations_planning"] > 100 * len(ex.steps)


def test_compare_command_runs(tmp_path):
    r = subprocess.run([sys.executable, "-m", "surrogate_hop.cli", "compare", "--terrains",
                        "flat:0", "--scipy-replans", "0", "--quiet", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "compare.json").read_text())
    methods = {row["method"]: row for row in res["step_map"]}
    shipped = next(v for k, v in methods.items() if "shipped" in k)
    deg2 = next(v for k, v in methods.items() if "degree 2" in k)
    # the comparison can fail: a degree-2 surrogate is measurably worse
    assert np.all(np.array(deg2["p99"]) > 3 * np.array(shipped["p99"]))
    assert shipped["speedup_vs_scipy"] > 1.0
    assert (tmp_path / "compare.png").stat().st_size > 10_000
    assert res["runs"][0]["arrived"] and res["runs"][1]["arrived"]
