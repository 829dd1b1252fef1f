"""The accuracy-against-speed trade-off, held in place without timing."""
import json
import subprocess
import sys

import numpy as np
import pytest

from surrogate_hop import compare
from surrogate_hop.errors import SurrogateHopError
from surrogate_hop.cli import build_parser
from surrogate_hop.planner import run
from surrogate_hop.planner.check import EXACT_STEP_BUDGET
from surrogate_hop.planner.horizon import HorizonPlanner
from surrogate_hop.planner.nlp import XC, Limits
from surrogate_hop.planner.receding import make_model
from surrogate_hop.terrain import Terrain

MCOT_MARGIN = 0.01   # the surrogate planner's MCOT within 1 % of the exact planner's
PLAN_COST_MARGIN = 2e-4  # the same replan's optimal cost, surrogate against exact (measured 1-5e-5)


@pytest.fixture(scope="module")
def flat_runs():
    terr = Terrain.flat()
    return run(terr, planner="surrogate"), run(terr, planner="exact")


def test_surrogate_planner_matches_exact_planner_mcot(flat_runs):
    """Whole runs on level ground, where the two planners face the same
    choices. (On stones and stairs a near-tie between two step sequences can
    send the planners down different, equally valid, paths: their MCOT is
    compared over many terrains in bench/planner.py, and the replan-level
    test below holds the model's share of the difference.)"""
    sur, ex = flat_runs
    assert sur.success and ex.success
    assert abs(sur.mcot / ex.mcot - 1) <= MCOT_MARGIN


@pytest.mark.parametrize("kind,seed", [("stones", 0), ("stairs", 1), ("mixed", 0)])
def test_surrogate_replan_cost_matches_exact(kind, seed):
    """The same replan (state, preview, N and safe-region sequence) solved on
    the surrogate and on the exact map: the optima agree to PLAN_COST_MARGIN
    in cost, and their first footholds within millimetres."""
    terr = Terrain.generate(kind, seed=seed)
    z0 = np.array([0.0, 1.1, 1.2 + terr.blocks[0, 2]])
    goal = (1.1, z0[2], 1.2)
    view = terr.crop(0.0, 4.0)
    plans = [HorizonPlanner(make_model(name), Limits(), 4.0).plan(z0, view, terr.length, goal)
             for name in ("surrogate", "exact")]
    best = {(c.N, c.sequence): c for c in reversed(plans[1].candidates)}
    common = [c for c in plans[0].candidates if (c.N, c.sequence) in best]
    assert common
    for c in common:
        e = best[(c.N, c.sequence)]
        assert abs(c.f / e.f - 1) <= PLAN_COST_MARGIN
        assert abs(c.w[XC] - e.w[XC]) <= 5e-3    # the first foothold


def test_surrogate_planner_exact_step_budget(flat_runs):
    """Planning uses no exact step at all; each replan's exact check stays
    within its stated budget (the exact planner, for contrast, spends
    thousands)."""
    sur, ex = flat_runs
    assert sur.counters["exact_evaluations_planning"] == 0
    assert sur.counters["exact_evaluations_check"] <= EXACT_STEP_BUDGET * len(sur.steps)
    assert ex.counters["exact_evaluations_planning"] > 100 * len(ex.steps)


def test_compare_command_runs(tmp_path):
    r = subprocess.run([sys.executable, "-m", "surrogate_hop.cli", "compare", "--terrains",
                        "flat:0", "--scipy-replans", "0", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    # the progress bar counts every task: the step map's two, the two runs
    assert compare.task_count([("flat", 0)], 0) == 4 and "4/4 [" in r.stderr
    res = json.loads((tmp_path / "compare.json").read_text())
    methods = {row["method"]: row for row in res["step_map"]}
    shipped = next(v for k, v in methods.items() if "shipped" in k)
    deg2 = next(v for k, v in methods.items() if "degree 2" in k)
    # the comparison can fail: a degree-2 surrogate is measurably worse
    assert np.all(np.array(deg2["p99"]) > 3 * np.array(shipped["p99"]))
    assert shipped["speedup_vs_scipy"] > 1.0
    assert (tmp_path / "compare.png").stat().st_size > 10_000
    # the printed step-map table gives each output's RMS, p99 and max: those of the JSON
    report = (tmp_path / "compare.md").read_text()
    row = next(line for line in report.splitlines() if line.startswith(f"| {shipped['method']} |"))
    cells = [c.strip() for c in row.strip("|").split("|")][3:]
    assert len(cells) == 4
    for k, cell in enumerate(cells):
        assert [float(v) for v in cell.split(" / ")] == pytest.approx(
            [shipped["rms"][k], shipped["p99"][k], shipped["max"][k]], rel=0.06)
    assert res["runs"][0]["arrived"] and res["runs"][1]["arrived"]


def test_the_cli_default_terrains_are_compares():
    args = build_parser().parse_args(["compare"])
    assert [tuple(t.split(":")) for t in args.terrains] == [
        (kind, str(seed)) for kind, seed in compare.DEFAULT_TERRAINS]


def test_the_pooled_speed_up_is_the_ratio_of_pooled_medians():
    rows = [{"planner": p, "arrived": True, "mcot": m, "replan_times_s": t}
            for p, m, t in (("surrogate", 0.25, [1.0, 2.0, 3.0]), ("exact", 0.26, [40.0, 50.0]),
                            ("surrogate", 0.27, [4.0]), ("exact", 0.28, [60.0, 70.0]))]
    s = compare.runs_summary(rows)
    assert s["surrogate"]["replans"] == 4 and s["surrogate"]["replan_median_s"] == 2.5
    assert s["exact"]["replan_median_s"] == 55.0 and s["speedup_vs_exact"] == 22.0
    assert s["surrogate"]["mean_mcot"] == 0.26 and s["exact"]["arrived"] == 2


def test_compare_without_terrains_is_an_error_before_any_work():
    with pytest.raises(SurrogateHopError, match="at least one terrain"):
        compare.check_arguments([], 0)
