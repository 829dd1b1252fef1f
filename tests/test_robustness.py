"""A plant that is not the model: the Plant, the tightening the planner
measures, the check's physical rule, the recovery step, and closed-loop
runs that must still cross."""
import json

import numpy as np
import pytest

from surrogate_hop import exact
from surrogate_hop.cli import main
from surrogate_hop.errors import SurrogateHopError
from surrogate_hop.planner import Plant, PlannerOptions, recovery, regions, tightening
from surrogate_hop.planner import check as chk
from surrogate_hop.planner.nlp import Limits
from surrogate_hop.planner.receding import make_model, run
from surrogate_hop.terrain import Terrain

LIM = Limits()
GOAL = (1.1, 1.2, 1.2)


@pytest.fixture(scope="module")
def model():
    return make_model("surrogate")


# -- the plant ------------------------------------------------------------------

def test_the_default_plant_is_the_nominal_exact_map():
    assert Plant().nominal and not Plant(apex_noise=0.01).nominal
    assert Plant(apex_noise=0.02).apex_noise == (0.02, 0.02)
    assert Plant(apex_noise=(0.01, 0.03)).apex_noise == (0.01, 0.03)
    # pushes are kept in the order of their positions
    assert Plant(pushes=((9, 0.1), (3, -0.2))).pushes == ((3.0, -0.2), (9.0, 0.1))


@pytest.mark.parametrize("fields, words", [
    ({"beta": 0.0}, "beta"), ({"beta": np.nan}, "beta"), ({"beta": "forty"}, "beta"),
    ({"force_scale": 2.0}, "force_scale"), ({"force_scale": -1.0}, "force_scale"),
    ({"angle_scale": 0.1}, "angle_scale"), ({"angle_scale": np.inf}, "angle_scale"),
    ({"apex_noise": -0.01}, "apex_noise"), ({"apex_noise": 1.0}, "apex_noise"),
    ({"apex_noise": (0.01, 0.02, 0.03)}, "apex_noise"), ({"apex_noise": None}, "apex_noise"),
    ({"pushes": ((1.0,),)}, "push"), ({"pushes": ((1.0, 5.0),)}, "push dxd"),
    ({"pushes": ((np.nan, 0.1),)}, "push position"), ({"pushes": (3,)}, "push"),
    ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"seed": True}, "seed"),
    ({"seed": 2 ** 70}, "seed"),
])
def test_a_bad_plant_is_refused_by_name(fields, words):
    with pytest.raises(SurrogateHopError, match=words):
        Plant(**fields)


def test_the_plant_executes_scaled_controls_and_disturbs_the_apex():
    terr = Terrain.flat()
    z, u = np.array([0.0, 1.1, 1.2]), np.array([np.radians(12.0), 2.0, 3.0])
    plant = Plant(beta=36.0, force_scale=1.1, angle_scale=0.97, apex_noise=(0.01, 0.02),
                  pushes=((1.0, 0.3),), seed=4)
    ex = plant.start()
    done, apex, d = ex.execute(z, u, terr)
    # the plant's step is the exact map with its own gain and the scaled controls
    ref = exact.step(z, [u[0] * 0.97, u[1] * 1.1, u[2] * 1.1], terr, beta=36.0)
    np.testing.assert_array_equal(done.next_apex, ref.next_apex)
    # the noise is the seed's first pair, scaled; the push falls at the first
    # apex past x = 1
    assert ref.next_apex[0] >= 1.0
    noise = np.random.default_rng(4).normal(0.0, 1.0, 2) * [0.01, 0.02]
    np.testing.assert_allclose(d, noise + [0.3, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(apex, ref.next_apex + [0.0, *d], rtol=0, atol=1e-15)
    # a push is applied once
    _, _, d2 = ex.execute(apex, u, terr)
    assert abs(d2[0]) < 0.1


# -- the planner's measured tightening ------------------------------------------

def test_the_error_scale_is_the_median_absolute_error_and_ignores_one_push():
    est = tightening.DisturbanceEstimate()
    assert np.all(est.sigma == 0.0)
    errs = [0.01, -0.02, 0.03, -0.01, 0.02, -0.03, 0.01]
    for e in errs:
        est.add([0.0, 1.0, 1.0], [0.0, 1.0 + e, 1.0 - 2 * e])
    expect = 1.4826 * np.median(np.abs(errs))
    np.testing.assert_allclose(est.sigma, [expect, 2 * expect], rtol=1e-12)
    est.add([0.0, 1.0, 1.0], [0.0, 1.5, 1.0])        # a push of 0.5
    assert est.sigma[0] < 0.05


def test_no_error_no_tightening_and_the_later_footholds_grow_with_it():
    opt = PlannerOptions(foothold_backoff=(0.0, 0.05), backoff_gain=3.0, backoff_max=0.2)
    assert tightening.backoffs(opt, np.zeros(2)) == (0.0, 0.05)
    assert tightening.backoffs(opt, np.array([0.01, 0.02])) == pytest.approx((0.0, 0.14))
    assert tightening.backoffs(opt, np.array([0.1, 0.1])) == (0.0, 0.2)
    assert tightening.viability_margin(opt, np.zeros(2)) == (0.0, 0.0)


def test_backed_off_boxes_keep_a_quarter_and_the_preview_cut():
    # safe intervals [0.1, 2.9], [4.1, 4.3], [5.1, 7.9] (edge margin 0.1);
    # the view is cut at 8.0
    view = Terrain([[0.0, 3.0, 0.0], [4.0, 4.4, 0.0], [5.0, 8.0, 0.0]], length=8.0)
    regs = regions.Regions(view)
    b = regs.start_bounds((0, 1, 2), 0.0, backoff=(0.05, 0.3), cut=8.0)
    np.testing.assert_allclose(b[:, :2], [[0.15, 2.85], [4.15, 4.25], [5.4, 7.9]])
    np.testing.assert_array_equal(regs.start_bounds((0, 1, 2), 0.0)[:, :2],
                                  view.safe_intervals())


# -- the check's physical rule ----------------------------------------------------

def test_a_safe_foothold_is_on_a_block_top_clear_of_its_ends():
    terr = Terrain([[0.0, 2.0, 0.0], [3.0, 5.0, 0.2], [5.0, 8.0, 0.0]])
    d = [chk.edge_distance(terr, x) for x in (1.0, 1.99, 2.5, 3.01, 5.5, 8.5, -0.1)]
    np.testing.assert_allclose(d, [1.0, 0.01, -0.5, 0.01, 0.5, -0.5, -0.1], atol=1e-12)
    safe = [chk.foothold_is_safe(terr, x) for x in (1.0, 1.99, 2.5, 1.97, np.nan)]
    assert safe == [True, False, False, True, False]


def test_the_check_never_passes_a_step_that_lands_in_a_ditch():
    """Random apexes and controls on stepping stones, each planned apex the
    exact one perturbed: every step the check lets through is an exact-map
    success whose foot lands on a block top, clear of its ends."""
    terr = Terrain.stepping_stones(3)
    rng = np.random.default_rng(0)
    passed = 0
    for _ in range(150):
        z = np.array([rng.uniform(0.0, 19.0), rng.uniform(0.8, 1.5), rng.uniform(1.0, 1.4)])
        u = np.array([rng.uniform(*LIM.theta), rng.uniform(0, 5), rng.uniform(0, 5)])
        ref = exact.step(z, u, terr)
        z1 = (ref.next_apex if ref.success else z + [1.3, 0, 0]) + rng.normal(0, 0.02, 3)
        res, check, _ = chk.check_step(z, u, z1, terr, LIM)
        if check in chk.EXECUTABLE:
            passed += 1
            assert res.success and exact.step(z, res.control, terr).success
            assert chk.edge_distance(terr, res.foothold[0]) >= chk.FOOT_CLEARANCE
    assert passed > 30      # the test saw steps pass, not only refusals


# -- recovery -------------------------------------------------------------------

def test_a_recovery_step_lands_deep_and_near_the_gait():
    terr = Terrain.flat()
    rec = recovery.search(np.array([0.0, 1.1, 1.2]), terr, LIM, GOAL)
    r = rec.result
    assert r.success and chk.edge_distance(terr, r.foothold[0]) >= recovery.DEPTH_ENOUGH
    assert recovery.SPEED_RANGE[0] <= r.next_apex[1] <= recovery.SPEED_RANGE[1]
    assert not rec.plannable and rec.tried > 0


def test_no_recovery_where_every_foot_falls_into_the_ditch():
    terr = Terrain([[0.0, 1.0, 0.0], [5.0, 22.0, 0.0]])
    z = np.array([0.95, 1.1, 1.2])        # even the steepest leg lands past x = 1
    assert recovery.search(z, terr, LIM, GOAL) is None
    assert not recovery.viable(z, terr, LIM, (0.0, 0.0))
    assert recovery.viable(np.array([0.0, 1.1, 1.2]), terr, LIM, (0.05, 0.05))


# -- closed loop ----------------------------------------------------------------

def test_a_noisy_run_crosses_and_is_reproducible_from_its_seed(model):
    terr = Terrain.stepping_stones(0)
    plant = Plant(apex_noise=0.01, seed=2)
    a = run(terr, planner=model, plant=plant)
    assert a.success, a.status
    b = run(terr, planner=model, plant=plant)
    assert [s["next_apex"] for s in a.steps] == [s["next_apex"] for s in b.steps]
    c = run(terr, planner=model, plant=Plant(apex_noise=0.01, seed=3))
    assert [s["next_apex"] for s in c.steps] != [s["next_apex"] for s in a.steps]
    # every executed step: the checked controls, what the plant did, the noise
    for s in a.steps:
        assert s["check"] in chk.EXECUTABLE + ("recovery",)
        assert s["edge_distance"] >= chk.FOOT_CLEARANCE
        assert np.hypot(*s["disturbance"]) < 0.1


def test_a_push_that_leaves_no_plan_is_recovered_and_recorded(model):
    """On stones seed 1 a push of +0.5 on the sixth apex leaves no plan whose
    first step the check passes; a recovery step on the exact map gets the
    hopper across. Without recovery the run stops there."""
    terr = Terrain.stepping_stones(1)
    plant = Plant(pushes=((8.7, 0.5),))
    r = run(terr, planner=model, plant=plant)
    assert r.success, r.status
    rec = r.to_dict()
    recovered = [s for s in rec["steps"] if s["check"] == "recovery"]
    assert len(recovered) == rec["counters"]["recoveries"] >= 1
    for s in recovered:
        assert s["plan_steps"] == 0 and s["recovery_before"] is not None
        assert s["edge_distance"] >= chk.FOOT_CLEARANCE
    stopped = run(terr, planner=model, plant=plant, options=PlannerOptions(recovery=False))
    assert not stopped.success and stopped.counters["recoveries"] == 0
    assert stopped.status == recovered[0]["recovery_before"]


def test_the_plant_is_in_the_run_record(model, tmp_path):
    plant = Plant(beta=38.0, force_scale=1.05, angle_scale=0.98, apex_noise=(0.01, 0.005),
                  pushes=((6.0, -0.2),), seed=7)
    r = run(Terrain.flat(), planner=model, plant=plant)
    rec = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert Plant.from_dict(rec["plant"]) == plant
    assert rec["options"]["recovery"] is True and rec["counters"]["recoveries"] >= 0
    s = rec["steps"][0]
    np.testing.assert_allclose(s["executed_control"],
                               np.array(s["control"]) * [0.98, 1.05, 1.05], rtol=1e-15)
    pushed = [s for s in rec["steps"] if abs(s["disturbance"][0]) > 0.1]
    assert len(pushed) == 1 and pushed[0]["next_apex"][0] >= 6.0


def test_a_failed_run_record_is_strict_json(model):
    r = run(Terrain.flat(), planner=model, max_steps=1)
    assert not r.success and r.status == "max_steps"
    json.dumps(r.to_dict(), allow_nan=False)


@pytest.mark.parametrize("start, words", [
    ({"x": 0.0, "xd": 0.0, "y": 1.2}, "start xd"), ({"x": 0.0, "xd": 5.0, "y": 1.2}, "start xd"),
    ({"x": 0.0, "xd": 1.1, "y": 0.5}, "start y"), ({"x": -1.0, "xd": 1.1, "y": 1.2}, "start x"),
    ({"x": 0.0, "xd": "1.1", "y": 1.2}, "start xd"), ({"x": 0.0, "xd": 1.1}, "keys"),
])
def test_a_bad_start_is_refused_by_name(model, start, words):
    with pytest.raises(SurrogateHopError, match=words):
        run(Terrain.flat(), planner=model, start=start)


def test_bad_options_are_refused_by_name():
    for fields, words in (({"foothold_backoff": (0.1, 0.2, 0.3)}, "foothold_backoff"),
                          ({"foothold_backoff": -1}, "foothold_backoff"),
                          ({"viability_sigmas": np.nan}, "viability_sigmas"),
                          ({"recovery": 1}, "recovery"), ({"max_steps": 0}, "max_steps"),
                          ({"arrival_margin": 0.0}, "arrival_margin")):
        with pytest.raises(SurrogateHopError, match=words):
            PlannerOptions(**fields)
    with pytest.raises(TypeError):
        PlannerOptions(no_such_option=1)
    with pytest.raises(SurrogateHopError, match="plant"):
        run(Terrain.flat(), planner="exact", plant={"beta": 40})


@pytest.mark.parametrize("args, words", [
    (["--noise", "-0.1"], "--noise"), (["--noise", "nan"], "--noise"),
    (["--noise-seed", "-3"], "--noise-seed"), (["--plant-beta", "0"], "--plant-beta"),
    (["--force-scale", "3"], "--force-scale"), (["--angle-scale", "x"], "--angle-scale"),
    (["--push", "8"], "--push"), (["--push", "8:2"], "--push"), (["--push", "a:b"], "--push"),
    (["--max-steps", "0"], "--max-steps"), (["--foothold-backoff", "1,2,3"], "--foothold"),
    (["--baseline", "--noise", "0.01"], "nominal plant"),
])
def test_bad_plant_options_are_one_line_errors(args, words, capsys, tmp_path):
    try:
        code = main(["run", "--quiet", "--out", str(tmp_path / "o"), *args])
    except SystemExit as exc:      # argparse's own checks
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and words in err.strip().splitlines()[-1]
    assert not (tmp_path / "o").exists()      # refused before any work
