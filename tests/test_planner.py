"""The horizon NLP's derivatives, the Newton-SQP on it, and whole runs with
the exact-map planner (the surrogate planner is exercised where the shipped
surrogate exists)."""
import gc
import subprocess
import sys

import numpy as np
import osqp
import pytest

from surrogate_hop.errors import SurrogateHopError
from surrogate_hop.planner import PlannerOptions, horizon, regions
from surrogate_hop.planner.check import EXECUTABLE, FINAL_TOLERANCE, foothold_is_safe
from surrogate_hop.planner.horizon import (APEX_HEIGHT_BAND, APEX_SPEED_BAND,
                                           FEASIBLE_TOL, FINAL_EARLY, QP_ADMM_LIMITS,
                                           RELAXED_BAND_SCALE, TERMINAL_HEIGHT_BAND,
                                           TERMINAL_REACH, TERMINAL_SPEED_BAND,
                                           UNPROMISING_MARGIN, HorizonPlanner)
from surrogate_hop.planner.model import ExactModel
from surrogate_hop.planner.nlp import (FINAL, FINAL_APEX_GAP, NR, NV, R_APEX, R_CLR, RECEDING,
                                        THETA, X, XC, XD, HorizonNLP, Limits)
from surrogate_hop.planner.receding import make_model, run, warm_up
from surrogate_hop.planner.sqp import SQPSolver
from surrogate_hop.terrain import EDGE_MARGIN, Terrain

LIM = Limits()


@pytest.fixture(scope="module")
def model():
    return ExactModel()


STAIR_DOWN = Terrain([[0.0, 1.5, 0.3], [1.5, 6.0, 0.0]])


def nlp_at(model, terminal, N=3, terr=None, z0=(0.0, 1.1, 1.2), seq=None):
    terr = terr or Terrain.stairs(0)
    z0 = np.array(z0)
    view = terr.crop(0.0, 4.0)
    v_range = (model.domain_low[1], model.domain_high[1])
    seqs = dict(regions.sequences(z0, view, N, 4.0, LIM, v_range))
    seq = seq or max(seqs)
    r = seqs[seq]
    nlp = HorizonNLP(N, model, LIM, terminal=terminal)
    target = {"x": 4.0, "xd": 1.1, "y": 1.2, "xd_band": (0.8, 1.4), "y_rel_min": 1.0}
    nlp.set_problem(z0, view, target, regions.foothold_boxes(view, seq),
                    regions.clearances(view, seq, z0[0]))
    w = regions.cold_start(z0, view, N, 4.0, r, v_range) + 0.01
    return nlp, w


def clipped_clearance(nlp, w):
    """Steps whose clearance row binds with the foot starting past the
    landing block's edge (the row's distance clipped at 0)."""
    W = w.reshape(nlp.N, -1)
    x_prev = np.concatenate([[nlp.z0[0]], W[:-1, X]])
    return np.isfinite(nlp.clear_h) & (nlp.clear_x - x_prev - np.sin(W[:, THETA]) <= 0.0)


@pytest.mark.parametrize("terminal,stair_down,seq", [(RECEDING, False, None), (FINAL, False, None),
                                                     (RECEDING, True, None),
                                                     (RECEDING, True, (0, 1, 1))])
def test_nlp_derivatives_match_finite_differences(model, terminal, stair_down, seq):
    if stair_down:   # a stair down ahead: the clearance rows are active
        nlp, w = nlp_at(model, terminal, terr=STAIR_DOWN, z0=(0.0, 1.1, 1.5), seq=seq)
        assert np.isfinite(nlp.clear_h).any()
        # (0, 1, 1): the second step falls from an apex past the edge, where
        # only the clearance row's -cos(theta) term curves
        assert clipped_clearance(nlp, w).any() == (seq is not None)
    else:
        nlp, w = nlp_at(model, terminal)
    f, g, c, jd = nlp.evaluate(w)
    g, c, jd = g.copy(), c.copy(), jd.copy()
    J = np.zeros((nlp.m, nlp.n))
    J[nlp.jac_rows, nlp.jac_cols] = jd
    y = np.random.default_rng(1).normal(size=nlp.m)
    H = nlp.hessian(w, y).copy()

    def grad_lagrangian(x):
        _, gx, _, jx = nlp.evaluate(x)
        Jx = np.zeros((nlp.m, nlp.n))
        Jx[nlp.jac_rows, nlp.jac_cols] = jx
        return gx + Jx.T @ y

    for k in range(nlp.n):
        e = 1e-6
        wp, wm = w.copy(), w.copy()
        wp[k] += e
        wm[k] -= e
        fp, _, cp, _ = nlp.evaluate(wp)
        cp = cp.copy()
        fm, _, cm, _ = nlp.evaluate(wm)
        np.testing.assert_allclose((cp - cm) / (2 * e), J[:, k], atol=1e-6)
        assert (fp - fm) / (2 * e) == pytest.approx(g[k], abs=1e-6)
        e = 1e-5
        wp, wm = w.copy(), w.copy()
        wp[k] += e
        wm[k] -= e
        np.testing.assert_allclose((grad_lagrangian(wp) - grad_lagrangian(wm)) / (2 * e),
                                   H[:, k], atol=2e-3 * max(1.0, np.abs(H).max()))


def test_terrain_curvature_is_taken_inside_the_foothold_bounds(model):
    # A foothold on the edge of its safe interval (a common optimum): the
    # terrain cost is zero on the interval and ramps up just outside, and C
    # is only C^1 there. The Hessian must see the inside (zero curvature);
    # a central difference straddling the edge reads the ramp's 1e4.
    nlp, w = nlp_at(model, RECEDING)
    w = np.clip(w, nlp.xl, nlp.xu)
    k = XC                       # the first foothold
    w[k] = nlp.xu[k]
    H = nlp.hessian(w, np.zeros(nlp.m))
    e = 1e-5
    inside, outside = w.copy(), w.copy()
    inside[k] -= e
    outside[k] += e
    g0 = nlp.evaluate(w)[1][k]
    g_in = nlp.evaluate(inside)[1][k]
    g_out = nlp.evaluate(outside)[1][k]
    assert H[k, k] == pytest.approx((g0 - g_in) / e, abs=1e-6)
    assert (g_out - g_in) / (2 * e) > 1e3          # what a straddling difference sees


def test_clearance_binds_only_steps_that_fall_past_the_edge(model):
    """Below a stair down the foot must clear the higher top only on a step
    whose fall starts before the edge; a step from a foothold already on the
    lower block never passes over it (the exact map walks the foot forward
    from x + sin(theta) only)."""
    terr = Terrain([[0.0, 3.0, 0.3], [3.0, 9.0, 0.0]])
    view = terr.crop(1.5, 5.5)
    rows = R_CLR + NR * np.arange(3)
    for z0, seq, binding in (((1.5, 1.1, 1.5), (0, 1, 1), [False, True, False]),
                             ((1.5, 1.1, 1.5), (1, 1, 1), [True, False, False]),
                             ((3.2, 1.1, 1.2), (1, 1, 1), [False, False, False])):
        nlp = HorizonNLP(3, model, LIM, RECEDING)
        target = {"x": z0[0] + 4.0, "xd_band": (0.9, 1.3), "y_rel_min": 1.1}
        nlp.set_problem(np.array(z0), view, target, regions.foothold_boxes(view, seq),
                        regions.clearances(view, seq, z0[0]))
        assert list(np.isfinite(nlp.cl[rows])) == binding, (z0, seq)


def test_clearance_counts_only_tops_that_can_lie_under_the_fall():
    """Down a flight of stairs, the foot landing on the third flight must
    clear the second; the first is under the fall only if the step starts
    above it (its apex, or the previous foothold, before its end)."""
    terr = Terrain([[0.0, 2.0, 0.7], [2.0, 3.0, 0.5], [3.0, 9.0, 0.3]])
    assert np.allclose(terr.safe_intervals()[:, 0], [0.1, 2.1, 3.1])
    # first step from an apex above the second flight, or above the first
    assert regions.clearances(terr, (2,), 2.5)[0].tolist() == [3.0, 0.5]
    assert regions.clearances(terr, (2,), 1.0)[0].tolist() == [3.0, 0.7]
    # a later step: from a foothold on the second flight, or on the first
    assert regions.clearances(terr, (1, 2), 0.0)[1].tolist() == [3.0, 0.5]
    assert regions.clearances(terr, (0, 2), 0.0)[1].tolist() == [3.0, 0.7]
    # one Regions asked all of them in turn (it keeps what it has read)
    regs = regions.Regions(terr)
    for seq, x0 in (((2,), 2.5), ((2,), 1.0), ((1, 2), 0.0), ((0, 2), 0.0), ((2,), 2.5)):
        assert np.array_equal(regs.clearances(seq, x0), regions.clearances(terr, seq, x0))


def test_first_foothold_range_gives_the_bits_of_its_numpy_form():
    """The reach of the first foothold (a kernel's scalar arithmetic) is
    the numpy arithmetic it replaced to the last bit (the sequences, and
    so every start, depend on it)."""
    rng = np.random.default_rng(3)
    th = np.linspace(LIM.theta[0], LIM.theta[1], 7)
    cos_th, sin_th = np.cos(th), np.sin(th)
    v_range = (0.05, 4.0)
    for _ in range(200):
        z0 = np.array([rng.uniform(0, 20), rng.uniform(0.5, 2.0), rng.uniform(0.9, 2.0)])
        height = float(rng.uniform(-0.5, 0.8))
        drop = z0[2] - height - cos_th
        ok = drop > 0.5 * v_range[0] ** 2
        got = regions.first_foothold_range(z0, height, LIM, v_range)
        if not ok.any():
            assert got is None
            continue
        v = np.sqrt(2 * np.minimum(drop[ok], 0.5 * v_range[1] ** 2))
        reach = z0[0] + z0[1] * v + sin_th[ok]
        assert got == (float(reach.min()) - 0.05, float(reach.max()) + 0.05)


def test_regions_of_a_view_answer_as_the_view_does():
    """One Regions per replan serves every query; each answer is the one
    computed from the view's own safe intervals and blocks."""
    terr = Terrain.generate("mixed", seed=4)
    view = terr.crop(3.0, 7.0)
    regs = regions.Regions(view)
    safe = view.safe_intervals()
    seqs = regs.sequences(np.array([3.0, 1.1, 1.2]), 2, 7.0, LIM, (0.05, 4.0))
    assert seqs
    for seq, ranges in seqs:
        assert np.all(ranges[:, 0] >= safe[list(seq), 0])
        assert np.all(ranges[:, 1] <= safe[list(seq), 1])
        assert np.array_equal(regs.foothold_boxes(seq), safe[list(seq)])
        mid = ranges.mean(axis=1)
        assert regs.sequence_of(mid) == seq
        tops = view.blocks[[int(np.searchsorted(view.blocks[:, 0], m, side="right")) - 1
                            for m in mid]]
        assert np.array_equal(regs.clearances(seq, 3.0)[:, 0], tops[:, 0])
    assert regs.sequence_of([safe[0, 0] - 0.1]) is None


def _sequences_by_recursion(safe, reach, N, x_last, spacing):
    """The sequence search written plainly (the kernel's reference): every
    nondecreasing sequence of intervals, the ranges cut forward by the
    reach and the spacing, the search along a sequence stopped at the
    first interval beyond the spacing, then the backward pass."""
    found = []

    def extend(seq, ranges):
        if len(seq) == N:
            if ranges[-1][1] >= x_last:
                r = [list(pair) for pair in ranges]
                for i in range(N - 2, -1, -1):
                    r[i][0] = max(r[i][0], r[i + 1][0] - spacing[1])
                    r[i][1] = min(r[i][1], r[i + 1][1] - spacing[0])
                if all(lo <= hi for lo, hi in r):
                    found.append((tuple(seq), r))
            return
        for k in range(seq[-1] if seq else 0, len(safe)):
            a, b = safe[k]
            if not seq:
                if reach[k] is None:
                    continue
                lo, hi = max(a, reach[k][0]), min(b, reach[k][1])
            else:
                lo, hi = max(a, ranges[-1][0] + spacing[0]), min(b, ranges[-1][1] + spacing[1])
            if lo <= hi:
                extend(seq + [k], ranges + [(lo, hi)])
            if seq and a > ranges[-1][1] + spacing[1]:
                break

    extend([], [])
    return found


def test_the_sequence_search_finds_what_plain_recursion_finds():
    """On random intervals, reaches and lengths, the kernel keeps the same
    sequences with the same ranges, to the bit; with too little room it
    says so (-1) instead of returning part of them."""
    rng = np.random.default_rng(11)
    spacing, v_range = regions.FOOT_SPACING, (0.05, 4.0)
    overflowed = unreachable = 0
    for trial in range(600):
        K = int(rng.integers(1, 9))
        edges = np.cumsum(rng.uniform(0.2, 1.5, 2 * K))
        safe = edges.reshape(K, 2)
        heights = rng.choice([-0.2, 0.0, 0.2, 0.6], K)     # 0.6: out of reach at times
        z0 = np.array([rng.uniform(-1.0, 1.0), rng.uniform(0.8, 1.6), rng.uniform(0.9, 1.3)])
        reach = [regions.first_foothold_range(z0, h, LIM, v_range) for h in heights]
        N = int(rng.integers(1, 6))
        x_last = float(rng.uniform(0.0, edges[-1]))
        want = _sequences_by_recursion(safe.tolist(), reach, N, x_last, spacing)
        cap = 64 if trial % 2 else 2
        seqs, ranges = np.empty((cap, N), dtype=np.int64), np.empty((cap, N, 2))
        cos_th, sin_th = regions._theta_grid(*LIM.theta)
        count = regions._sequences_kernel(safe, heights, z0, cos_th, sin_th,
                                          0.5 * v_range[0] ** 2, 0.5 * v_range[1] ** 2, N,
                                          x_last, *spacing, seqs, ranges)
        unreachable += reach.count(None)
        if len(want) > cap:
            assert count == -1
            overflowed += 1
            continue
        assert count == len(want)
        for i, (seq, r) in enumerate(want):
            assert tuple(seqs[i]) == seq
            assert ranges[i].tolist() == r
    assert overflowed > 10 and unreachable > 10


def test_a_views_regions_answer_as_plain_python_does():
    """Each start's boxes and clearances, and the sequence of a shifted
    plan's footholds, come from kernels: on random views of every kind,
    the same numbers as the definitions written plainly."""
    rng = np.random.default_rng(5)
    checked = 0
    for kind in ("stones", "stairs", "mixed"):
        terr = Terrain.generate(kind, seed=int(rng.integers(100)))
        for _ in range(20):
            x0 = float(rng.uniform(0.0, terr.length - 5.0))
            view = terr.crop(x0, x0 + 4.0)
            regs = regions.Regions(view)
            safe, blocks = view.safe_intervals().tolist(), view.blocks.tolist()
            if not safe:
                continue
            mids = [0.5 * (a + b) for a, b in safe]
            tops = [max((blk for blk in blocks if blk[0] <= m), key=lambda blk: blk[0])
                    for m in mids]
            seq = tuple(sorted(rng.integers(0, len(safe), int(rng.integers(1, 5))).tolist()))
            want = []
            for i, k in enumerate(seq):
                xl, h = tops[k][0], tops[k][2]
                start = max(xl - regions.CLEARANCE_REACH, x0 if i == 0 else safe[seq[i - 1]][0])
                H = max((hb for _, xb, hb in blocks if start < xb <= xl + 1e-12),
                        default=-np.inf)
                want.append(safe[k] + [xl, H if H > h else -np.inf])
            assert regs.start_bounds(seq, x0).tolist() == want
            assert regs.foothold_boxes(seq).tolist() == [w[:2] for w in want]
            assert regs.clearances(seq, x0).tolist() == [w[2:] for w in want]
            feet = [rng.uniform(safe[k][0], safe[k][1]) for k in seq]
            assert regs.sequence_of(np.array(feet)) == seq
            off = feet[-1] + rng.choice([-1.0, 1.0]) * 2e-6
            gaps = [max(a - off, off - b) for a, b in safe]
            near = regs.sequence_of(np.array(feet[:-1] + [off]))
            assert near == (None if min(gaps) > 1e-6 else seq[:-1] + (int(np.argmin(gaps)),))
            checked += 1
    assert checked > 40


def test_set_target_and_set_start_write_the_bounds_of_their_definitions():
    """The NLP's bounds after set_problem, written by two kernels, against
    the definitions of docs/model.md written plainly, for receding and final
    targets with and without their bands."""
    rng = np.random.default_rng(8)
    model = ExactModel()
    view = Terrain.stairs(0).crop(0.0, 4.0)
    for terminal in (RECEDING, FINAL):
        for N in (1, 2, 4):
            nlp = HorizonNLP(N, model, LIM, terminal)
            xl0, xu0 = nlp.xl.copy(), nlp.xu.copy()
            for trial in range(6):
                target = {"x": float(rng.uniform(3, 5))}
                if terminal == FINAL:
                    target.update(xd=float(rng.uniform(0.8, 1.4)), y=float(rng.uniform(1, 1.3)))
                if trial % 2:
                    target.update(xd_band=(0.9, 1.3), y_rel_min=float(rng.uniform(0.9, 1.1)),
                                  xd_last_band=(0.95, 1.25), y_rel_last_min=1.05)
                boxes = np.sort(rng.uniform(0, 4, (N, 2)), axis=1)
                clear = np.column_stack([rng.uniform(0, 4, N),
                                         np.where(rng.random(N) < 0.5, 0.3, -np.inf)])
                nlp.set_problem(np.array([0.0, 1.1, 1.2]), view, target, boxes, clear)
                xl, xu = xl0.copy(), xu0.copy()
                cl, cu = nlp.cl.copy(), nlp.cu.copy()
                for i in range(N):
                    xl[NV * i + XC], xu[NV * i + XC] = boxes[i]
                    apex = i == N - 1
                    if not (apex and terminal == FINAL):
                        lo, hi = target.get("xd_band", (-np.inf, np.inf))
                        if apex and terminal == RECEDING:
                            lo = max(lo, target.get("xd_last_band", (-np.inf,))[0])
                            hi = min(hi, target.get("xd_last_band", (0, np.inf))[1])
                        xl[NV * i + XD] = max(xl0[NV * i + XD], lo)
                        xu[NV * i + XD] = min(xu0[NV * i + XD], hi)
                    if terminal == FINAL and not apex:
                        xu[NV * i + X] = target["x"] - FINAL_APEX_GAP
                    y_min = target.get("y_rel_min", -np.inf)
                    if apex and terminal == RECEDING:
                        y_min = max(y_min, target.get("y_rel_last_min", -np.inf))
                    assert cl[NR * i + R_APEX] == y_min and cu[NR * i + R_APEX] == np.inf
                    assert cl[NR * i + R_CLR] == (0.0 if np.isfinite(clear[i, 1]) else -np.inf)
                t = NR * N
                assert cl[t] == target["x"] and cu[t] == np.inf
                if terminal == FINAL:
                    assert cl[t + 1] == cu[t + 1] == target["xd"]
                    assert cl[t + 2] == cu[t + 2] == target["y"]
                assert np.array_equal(nlp.xl, xl) and np.array_equal(nlp.xu, xu)
                assert np.array_equal(nlp.clear_x, clear[:, 0])
                assert np.array_equal(nlp.clear_h, clear[:, 1])


def test_the_shifted_plan_drops_the_executed_step_and_adds_one_like_the_last():
    """The warm start of the next replan: the last plan without its first
    step; for as many steps as before, one more step as long as the last
    (its apex and foothold moved on by it); the last apex on the target."""
    rng = np.random.default_rng(2)
    hp = HorizonPlanner(ExactModel(), LIM, 4.0)
    assert hp._shifted(3, RECEDING, {"x": 5.0}) is None
    W = rng.normal(size=(3, NV))
    W[:, X] = [1.0, 2.2, 3.5]
    hp.previous = horizon.Candidate(3, RECEDING, (0, 1, 2), W.reshape(-1), 1.0, "converged",
                                    4, 0.0, True)
    fewer = hp._shifted(2, RECEDING, {"x": 5.0}).reshape(2, NV)
    assert np.array_equal(fewer[0], W[1]) and fewer[1, X] == 5.0
    assert np.array_equal(np.delete(fewer[1], X), np.delete(W[2], X))
    same = hp._shifted(3, FINAL, {"x": 4.0, "xd": 0.9, "y": 1.1}).reshape(3, NV)
    assert np.array_equal(same[:2], W[1:])
    step = W[2, X] - W[1, X]
    assert same[2, XC] == W[2, XC] + step and same[2, X] == max(W[2, X] + step, 4.0)
    assert (same[2, XD], same[2, 7]) == (0.9, 1.1)
    assert hp._shifted(1, RECEDING, {"x": 5.0}) is None      # two steps fewer
    assert hp._shifted(4, RECEDING, {"x": 5.0}) is None      # one more than that
    hp.previous = horizon.Candidate(1, RECEDING, (0,), W[0], 1.0, "converged", 4, 0.0, True)
    assert hp._shifted(1, RECEDING, {"x": 5.0}) is None      # nothing left to shift


def test_a_capped_multi_start_keeps_the_sequences_nearest_an_even_gait(monkeypatch):
    """Where more than MAX_SEQUENCES sequences are feasible (stones every
    0.7 m, five footholds over 8 m: 206), the ones kept lie nearest an
    even gait: no sequence left out has its ranges nearer the evenly
    spread footholds than one kept. They are solved in the order of their
    interval indices."""
    blocks = [[0.0, 1.0, 0.0]] + [[1.3 + 0.7 * k, 1.7 + 0.7 * k, 0.0] for k in range(20)]
    regs = regions.Regions(Terrain(blocks, 16.0).crop(0.0, 8.0))
    z0, v_range = np.array([0.0, 1.1, 1.2]), (0.05, 4.0)
    kept = regs.sequences(z0, 5, 8.0, LIM, v_range)
    monkeypatch.setattr(regions, "MAX_SEQUENCES", 10 ** 6)
    every = regs.sequences(z0, 5, 8.0, LIM, v_range)
    assert len(kept) == 12 < len(every)
    ideal = [(i + 0.5) * 8.0 / 5 for i in range(5)]

    def distance(ranges):
        return sum(max(lo - x, x - hi, 0.0) for x, (lo, hi) in zip(ideal, ranges))

    kept_seqs = [seq for seq, _ in kept]
    assert kept_seqs == sorted(kept_seqs)
    worst_kept = max(distance(r) for _, r in kept)
    assert all(distance(r) >= worst_kept for seq, r in every if seq not in kept_seqs)
    # the first 12 by index, which the cap kept before, are farther off
    assert sum(distance(r) for _, r in every[:12]) > sum(distance(r) for _, r in kept)


def test_final_plan_below_a_stair_down_is_feasible(monkeypatch):
    """stairs seed 7, 3.9 m before the end and just above a 0.14 m stair
    down: final plans over the lower block exist (a clearance on every step
    over it, against the edge behind, left none and the run fell in), for
    more than one N (with no start cut for its cost, which would drop the
    dearer N here)."""
    monkeypatch.setattr(horizon, "UNPROMISING_MARGIN", np.inf)
    terr = Terrain.generate("stairs", seed=7)
    z0 = np.array([18.0949, 1.1483, 1.2418])
    hp = HorizonPlanner(make_model("surrogate"), LIM, 4.0)
    plan = hp.plan(z0, terr.crop(z0[0], z0[0] + 4.0), terr.length, (1.1, 1.2, 1.2))
    assert not plan.fallback and not plan.relaxed
    assert plan.best.terminal == FINAL
    assert len({c.N for c in plan.candidates}) >= 2


def test_newton_sqp_solves_a_cold_start(model):
    nlp, w = nlp_at(model, RECEDING)
    solver = SQPSolver(nlp, max_iter=60, tol_opt=1e-6, tol_feas=1e-9, hessian="exact")
    res = solver.solve(np.clip(w, nlp.xl, nlp.xu))
    assert res.success, res.status
    assert res.iterations <= 40                       # budget, not a timing
    f, g, c, _ = nlp.evaluate(res.x)
    assert np.all(c >= nlp.cl - 1e-8) and np.all(c <= nlp.cu + 1e-8)
    assert np.all(res.x >= nlp.xl) and np.all(res.x <= nlp.xu)


def test_flat_run_with_exact_planner(model):
    terr = Terrain.flat()
    res = run(terr, planner=model, horizon=4.0)
    rec = res.to_dict()
    assert res.success, rec["status"]
    assert rec["distance"] >= terr.length
    for s in rec["steps"]:
        assert s["check"] in ("ok", "repaired")
        assert foothold_is_safe(terr, s["foothold"][0])
        assert s["foothold"][1] == 0.0
    last = rec["steps"][-1]["next_apex"]
    assert last[0] >= terr.length
    assert abs(last[1] - 1.1) <= 1e-3 and abs(last[2] - 1.2) <= 1e-3
    # the record of API.md
    for key in ("success", "status", "planner", "horizon", "terrain", "start", "steps",
                "distance", "energy", "mcot", "plan_time_s"):
        assert key in rec
    for key in ("apex", "control", "foothold", "energy", "next_apex", "plan_steps",
                "plan_time_s", "check"):
        assert key in rec["steps"][0]
    # energy bookkeeping: the record's energy is the sum of the steps'
    assert rec["energy"] == pytest.approx(sum(s["energy"] for s in rec["steps"]))
    assert rec["mcot"] == pytest.approx(rec["energy"] / rec["distance"])
    # work counters: every executed step comes from a replan that solved a
    # start, in SQP iterations; ADMM iterations come only from QPs that
    # reached OSQP (the dense active-set methods take none)
    c = rec["counters"]
    assert c["sqp_iterations"] > 0
    assert (c["admm_iterations"] > 0) == (c["osqp_solves"] > 0)
    assert c["solves"] >= len(rec["steps"])


def test_warm_up_leaves_the_runs_after_it_unchanged():
    """The warm-up plans with a planner of its own: a run after it takes the
    same steps as one before it."""
    model = make_model("surrogate")
    terr = Terrain.stairs(1)
    before = run(terr, planner=model).to_dict()["steps"]
    warm_up(model)
    after = run(terr, planner=model).to_dict()["steps"]
    assert len(after) == len(before) > 0
    for a, b in zip(after, before):
        assert a["control"] == b["control"] and a["next_apex"] == b["next_apex"]


def test_warm_up_takes_the_objects_alive_out_of_the_collectors_generations():
    """A full collection after the warm-up does not walk what was alive
    before it: the warm-up freezes it (gc.freeze)."""
    alive = []
    alive.append(alive)        # a container the collector tracks
    gc.unfreeze()
    assert any(o is alive for o in gc.get_objects())
    warm_up(make_model("surrogate"))
    assert gc.get_freeze_count() > 0
    assert not any(o is alive for o in gc.get_objects())


def test_warm_up_loads_the_kernels_a_run_needs_in_a_fresh_process():
    """The kernels of the restoration QP (its assembly, the primal method),
    the active-set solve and the dual method are loaded by the warm-up,
    though its plans on level ground may need no restoration: otherwise a
    replan pays for the load, or for the compilation on a fresh install.
    So is the exact map of the check and the plant, and so are the small
    kernels of every replan (the cold starts, the SQP loop's measures)."""
    code = ("from surrogate_hop.planner import (dualqp, make_model, nlp, qpcheck, regions, run,"
            " sqp, warm_up)\n"
            "from surrogate_hop.terrain import Terrain\n"
            "from surrogate_hop.exact import stepmap\n"
            "kernels = (qpcheck.active_set_solve, qpcheck.primal_active_set_solve,"
            " sqp._restoration_qp, stepmap.touchdown_on_blocks, regions._cold_start,"
            " sqp._jacobian_product, sqp._violation_kernel, sqp._feasibility_kernel,"
            " sqp._trial_point, sqp._step_bounds_kernel, sqp._bounds_kernel,"
            " sqp._complementarity_kernel, sqp._squares_finite, sqp._max_violation_kernel,"
            " sqp._lagrangian_gradient, sqp._qp_measures,"
            " sqp._accepted_measures,"
            " dualqp.dual_active_set_solve, nlp._same_point, nlp._start_kernel,"
            " regions._start_bounds_kernel, regions._sequence_of_kernel, regions._tops_kernel, nlp._target_kernel)\n"
            "model = make_model('surrogate')\n"
            "warm_up(model)\n"
            "print(*[len(k.signatures) for k in kernels])\n"
            "calls = []\n"
            "real = sqp.SQPSolver._solve_restoration_qp\n"
            "sqp.SQPSolver._solve_restoration_qp = (\n"
            "    lambda self, *args: calls.append(1) or real(self, *args))\n"
            "run(Terrain.generate('mixed', seed=3), planner=model, max_steps=3)\n"
            "print(*[len(k.signatures) for k in kernels], min(len(calls), 1))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    # loaded by the warm-up, with the signatures that a run's restoration
    # QPs and exact steps then use (no new compilation in them)
    assert out.stdout.split() == ["1"] * 49


def test_evaluating_into_the_sqps_buffers_changes_nothing(monkeypatch):
    """The NLP evaluates into the SQP's three buffer sets (the current
    point's, a trial's, a second-order correction's) instead of returning
    its own arrays for the SQP to copy: whole runs give the same steps and
    counters to the bit, with second-order corrections among them."""
    model = make_model("surrogate")
    terr = Terrain.generate("stairs", seed=3)
    socs = []
    real_soc = SQPSolver._second_order_correction

    def counted(self, *args):
        out = real_soc(self, *args)
        socs.append(out is not None)
        return out

    monkeypatch.setattr(SQPSolver, "_second_order_correction", counted)
    into = run(terr, planner=model)

    class Copying(SQPSolver):
        """The solver as for a problem without evaluate_into."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._evaluate_into = self._slots = None

    monkeypatch.setattr(horizon, "SQPSolver", Copying)
    copied = run(terr, planner=model)
    assert sum(socs) > 0
    assert into.mcot == copied.mcot and into.counters == copied.counters
    assert [s["foothold"] for s in into.steps] == [s["foothold"] for s in copied.steps]


def test_every_solver_a_run_needs_is_set_up_before_its_first_replan(monkeypatch):
    """run() sets up the QP of every (N, terminal) a replan may ask for
    before the first one (HorizonPlanner.prepare): no replan pays for a
    setup. The run asks for receding and final plans of several N."""
    prepared, asked = [], set()
    real_prepare, real_solver = HorizonPlanner.prepare, HorizonPlanner.solver

    def prepare(self):
        real_prepare(self)
        prepared.append(set(self._solvers))

    def solver(self, N, terminal):
        if prepared:
            asked.add((N, terminal))
        return real_solver(self, N, terminal)

    monkeypatch.setattr(HorizonPlanner, "prepare", prepare)
    monkeypatch.setattr(HorizonPlanner, "solver", solver)
    res = run(Terrain.generate("mixed", seed=3), planner=make_model("surrogate"))
    assert res.success and len(prepared) == 1
    assert asked <= prepared[0]
    assert {t for _, t in asked} == {RECEDING, FINAL} and len(asked) >= 4


def test_planner_reads_only_its_preview(model):
    """Two terrains equal on the first preview window, different beyond it,
    give the same first plan."""
    a = Terrain.flat()
    b = Terrain([[0.0, 6.0, 0.0], [7.0, 22.0, 0.0]])
    ra = run(a, planner=model, horizon=4.0, max_steps=1)
    rb = run(b, planner=model, horizon=4.0, max_steps=1)
    np.testing.assert_array_equal(ra.steps[0]["control"], rb.steps[0]["control"])
    np.testing.assert_array_equal(ra.steps[0]["next_apex"], rb.steps[0]["next_apex"])


def test_full_horizon_baseline_on_flat_ground(model):
    """One NLP over the whole terrain, started from the receding run, is at
    least as cheap (it is a local refinement of a feasible start) and is
    executed with every step checked."""
    from surrogate_hop.planner import run_baseline
    terr = Terrain.flat()
    rh = run(terr, planner=model, horizon=4.0)
    base = run_baseline(terr, planner=model, receding_results=[rh])
    assert base.success, base.status
    assert base.baseline and len(base.steps) == len(rh.steps)
    assert base.mcot <= rh.mcot * (1 + 1e-3)
    assert all(s["check"] in ("ok", "repaired") for s in base.steps)
    assert all(foothold_is_safe(terr, s["foothold"][0]) for s in base.steps)


def assert_arrived_safely(res, terr):
    """Every executed step checked on the exact map, every foothold safe on
    the real blocks, the end reached at the start's speed and height."""
    assert res.success, res.status
    for s in res.steps:
        assert s["check"] in EXECUTABLE
        assert foothold_is_safe(terr, s["foothold"][0])
    last = res.steps[-1]["next_apex"]
    assert last[0] >= terr.length
    assert abs(last[1] - res.start["xd"]) <= FINAL_TOLERANCE
    assert abs(last[2] - terr.blocks[0, 2] - res.start["y"]) <= FINAL_TOLERANCE


@pytest.mark.parametrize("kind", ["stones", "stairs", "mixed"])
def test_surrogate_planner_arrives_on_several_seeds(kind, monkeypatch):
    per_solve = []   # ADMM iterations of every OSQP call
    real_solve = osqp.OSQP.solve

    def solve(self, *args, **kwargs):
        res = real_solve(self, *args, **kwargs)
        per_solve.append(res.info.iter)
        return res

    monkeypatch.setattr(osqp.OSQP, "solve", solve)
    admm = sqp_iterations = 0
    for seed in (1, 2):
        terr = Terrain.generate(kind, seed=seed)
        res = run(terr, planner="surrogate")
        assert_arrived_safely(res, terr)
        admm += res.counters["admm_iterations"]
        sqp_iterations += res.counters["sqp_iterations"]
    # A budget, not a timing: the dense active-set methods (planner/qpcheck.py,
    # planner/dualqp.py) leave OSQP at most one QP in a hundred SQP
    # iterations (none on the 450 benchmark terrains; before the dual
    # method, these runs took 85-150 ADMM iterations per SQP iteration)
    assert len(per_solve) <= 0.01 * sqp_iterations
    assert admm == sum(per_solve)
    # and no QP that does reach OSQP gets more ADMM iterations than the
    # planner allows (before QP_ADMM_LIMITS, some went on to the 1000 of
    # adaptive rho)
    assert max(per_solve, default=0) <= QP_ADMM_LIMITS["max_iter"]


def test_preview_of_six_crosses_stepping_stones_seed_9():
    """With the duals of iteration-limited QPs taken as multipliers, a
    start here blew its Newton Hessian up to 1e29, the replan found only a
    near miss, and the run fell in a ditch at x = 6."""
    terr = Terrain.generate("stones", seed=9)
    assert_arrived_safely(run(terr, planner="surrogate", horizon=6.0), terr)


def test_receding_plans_do_not_end_below_the_goal_speed_on_stones_seed_42():
    """With a terminal band symmetric about the goal speed, a plan from
    x = 2.1 ended at 1.0 m/s at the far end of the stone at 5.5-6.4, and
    from the apex before it no plan reached the stone at 7.85 (no_plan)."""
    terr = Terrain.generate("stones", seed=42)
    assert_arrived_safely(run(terr, planner="surrogate"), terr)


def test_baseline_reaches_the_end_of_stepping_stones():
    """Executed open loop, the baseline's surrogate plan drifted into a
    ditch on this terrain; re-solved from each apex reached, it arrives, and
    its plan of the whole terrain is no dearer than the receding run it
    started from (a local refinement of it)."""
    from surrogate_hop.planner import run_baseline
    terr = Terrain.generate("stones", seed=0)
    rh = run(terr, planner="surrogate")
    base = run_baseline(terr, planner="surrogate", receding_results=[rh])
    assert_arrived_safely(base, terr)
    assert len(base.steps) == len(rh.steps)
    assert base.counters["solves"] == len(base.steps)   # one full solve, then re-solves
    assert base.mcot <= rh.mcot * (1 + 1e-3)


def test_baseline_keeps_the_cheapest_refinement():
    """Refined from two receding runs, the baseline keeps the plan of lower
    cost: no dearer than the better of the two refinements made alone."""
    from surrogate_hop.planner import run_baseline
    terr = Terrain.flat()
    runs = [run(terr, planner="surrogate", horizon=h) for h in (4.0, 6.0)]
    alone = [run_baseline(terr, planner="surrogate", receding_results=[r]) for r in runs]
    both = run_baseline(terr, planner="surrogate", receding_results=runs[::-1])
    costs = [a.counters["plan_cost"] for a in alone]
    assert both.counters["plan_cost"] == pytest.approx(min(costs), rel=1e-9)
    assert both.counters["start_horizon"] == alone[int(np.argmin(costs))].counters["start_horizon"]
    assert both.success


def test_receding_target_stops_short_of_an_unseen_far_side(model):
    """Where the preview ends in a ditch, the plan must reach TERMINAL_REACH
    past the last safe foothold it shows, not the end of the preview."""
    hp = HorizonPlanner(model, LIM, 4.0)
    goal = (1.1, 1.2, 1.2)
    terr = Terrain([[0.0, 2.5, 0.0], [5.0, 22.0, 0.0]])
    terminal, target, Ns = hp.problems(np.array([0.0, 1.1, 1.2]), terr.crop(0.0, 4.0),
                                       terr.length, goal)
    assert terminal == RECEDING
    assert target["x"] == pytest.approx(2.5 - EDGE_MARGIN + TERMINAL_REACH)
    assert Ns == LIM.steps_for(target["x"])
    _, target, Ns = hp.problems(np.array([0.0, 1.1, 1.2]), Terrain.flat().crop(0.0, 4.0),
                                22.0, goal)
    assert target["x"] == 4.0 and Ns == LIM.steps_for(4.0)


def test_extra_steps_widen_only_the_receding_step_counts(model):
    goal = (1.1, 1.2, 1.2)
    terr = Terrain.flat()
    z0 = np.array([0.0, 1.1, 1.2])
    default, extra = HorizonPlanner(model, LIM, 4.0), HorizonPlanner(model, LIM, 4.0, extra_steps=1)
    assert default.problems(z0, terr.crop(0.0, 4.0), terr.length, goal)[2] == [2, 3]
    assert extra.problems(z0, terr.crop(0.0, 4.0), terr.length, goal)[2] == [2, 3, 4]
    z_end = np.array([terr.length - 2.0, 1.1, 1.2])     # a final plan: as before
    assert extra.problems(z_end, terr.crop(z_end[0], z_end[0] + 4.0), terr.length, goal) == \
        default.problems(z_end, terr.crop(z_end[0], z_end[0] + 4.0), terr.length, goal)


def test_an_extra_step_lets_level_ground_take_shorter_cheaper_steps():
    """At d = 4, docs/model.md's N <= floor(4 / 1.05) = 3 makes every plan's
    steps average at least 4 / 3; with one more step allowed, the plans take
    four, the executed steps are shorter, and the run costs less."""
    model = make_model("surrogate")
    terr = Terrain.flat()
    plain = run(terr, planner=model)
    extra = run(terr, planner=model, extra_steps=1)
    assert plain.success and extra.success
    assert plain.to_dict()["extra_steps"] == 0 and extra.to_dict()["extra_steps"] == 1
    steady = slice(3, -4)      # away from the start and the final plans
    assert max(s["plan_steps"] for s in plain.steps[steady]) <= 3
    assert all(s["plan_steps"] == 4 for s in extra.steps[steady])
    length = [s["next_apex"][0] - s["apex"][0] for s in extra.steps[steady]]
    assert max(length) < 4.0 / 3.0
    assert extra.mcot < 0.95 * plain.mcot


@pytest.mark.parametrize("k", [-1, 3, 1.5, True])
def test_extra_steps_must_be_a_small_whole_number(k):
    with pytest.raises(SurrogateHopError, match="extra steps"):
        run(Terrain.flat(), planner=ExactModel(), extra_steps=k)


def test_final_plan_starts_before_the_preview_reaches_the_end():
    """From FINAL_EARLY before the preview reaches D, the plan ends past D at
    the goal speed and height, with every foothold inside the preview. (At
    0.05 past the switch a final plan that ends 0.1 past D, the default
    arrival margin, needs a foothold beyond the preview: the replan then
    solves the receding problem, as the next test shows; 0.02 fits.)"""
    hp = HorizonPlanner(make_model("surrogate"), LIM, 4.0,
                        options=PlannerOptions(arrival_margin=0.02))
    goal = (1.1, 1.2, 1.2)
    terr = Terrain.flat()
    x_switch = terr.length - FINAL_EARLY - 4.0
    for x0, expected in ((x_switch - 0.05, RECEDING), (x_switch + 0.05, FINAL)):
        terminal, _, _ = hp.problems(np.array([x0, 1.1, 1.2]), terr.crop(x0, x0 + 4.0),
                                     terr.length, goal)
        assert terminal == expected
    z0 = np.array([x_switch + 0.05, 1.1, 1.2])
    assert z0[0] + 4.0 < terr.length           # the end itself is not in view
    plan = hp.plan(z0, terr.crop(z0[0], z0[0] + 4.0), terr.length, goal)
    assert plan.candidates and not plan.fallback
    best = plan.best
    _, feet, apexes = hp.unpack(best, z0)
    assert best.terminal == FINAL
    assert apexes[-1, 0] >= terr.length and np.all(apexes[1:-1, 0] < terr.length)
    assert apexes[-1, 1] == pytest.approx(1.1, abs=1e-6)
    assert apexes[-1, 2] == pytest.approx(1.2, abs=1e-6)
    assert np.all(feet <= z0[0] + 4.0)


def test_an_early_final_window_without_a_final_plan_plans_the_preview():
    """On stairs seed 5, from x = 17 the preview ends FINAL_EARLY short of
    D: the final window is open, but no final plan fits; the planner then
    plans the preview, as docs/model.md does until the preview reaches D,
    rather than falling back on a final plan's near miss."""
    hp = HorizonPlanner(make_model("surrogate"), LIM, 4.0)
    goal = (1.1, 1.2, 1.2)
    terr = Terrain.generate("stairs", seed=5)
    z0 = np.array([17.0, 1.15, 1.775])
    view = terr.crop(z0[0], z0[0] + 4.0)
    assert hp.problems(z0, view, terr.length, goal)[0] == FINAL
    plan = hp.plan(z0, view, terr.length, goal)
    finals = [c for c in plan.tried if c.terminal == FINAL]
    assert finals and not any(c.usable for c in finals)
    assert plan.final_deferred and not plan.fallback and not plan.relaxed
    assert plan.candidates and all(c.terminal == RECEDING for c in plan.candidates)
    _, _, apexes = hp.unpack(plan.best, z0)
    assert apexes[-1, 0] >= z0[0] + 4.0 - 1e-6


def test_plan_keeps_apexes_in_the_band_and_ends_near_the_goal_speed():
    hp = HorizonPlanner(make_model("surrogate"), LIM, 4.0)
    # from 1.25, a plan free at its end would finish at the band's top (1.3)
    terr = Terrain.generate("stairs", seed=2)
    z0 = np.array([0.0, 1.25, 1.2])
    plan = hp.plan(z0, terr.crop(0.0, 4.0), terr.length, (1.1, 1.2, 1.2))
    assert plan.candidates and not plan.fallback and not plan.relaxed
    _, _, apexes = hp.unpack(plan.best, z0)
    tol = 1e-6
    assert np.all(np.abs(apexes[1:, 1] - 1.1) <= APEX_SPEED_BAND + tol)
    below, above = TERMINAL_SPEED_BAND
    assert 1.1 - below - tol <= apexes[-1, 1] <= 1.1 + above + tol
    ground = terr.smooth_height(apexes[1:, 0])
    assert np.all(apexes[1:, 2] - ground >= 1.2 - APEX_HEIGHT_BAND - tol)
    # the last one back at the start's height above the ground; the band
    # lets the others lower (energy per distance falls as they do)
    assert apexes[-1, 2] - ground[-1] >= 1.2 - TERMINAL_HEIGHT_BAND - tol
    assert np.min(apexes[1:-1, 2] - ground[:-1]) < 1.2 - TERMINAL_HEIGHT_BAND - 0.01


def test_relaxed_plan_keeps_to_the_widened_band():
    """From an apex faster than the band allows, no plan fits the band; the
    re-solve widens it (RELAXED_BAND_SCALE) instead of dropping it."""
    hp = HorizonPlanner(make_model("surrogate"), LIM, 4.0)
    z0 = np.array([0.0, 1.6, 1.2])
    plan = hp.plan(z0, Terrain.flat().crop(0.0, 4.0), 22.0, (1.1, 1.2, 1.2))
    assert plan.relaxed and not plan.fallback
    _, _, apexes = hp.unpack(plan.best, z0)
    k, tol = RELAXED_BAND_SCALE, 1e-6
    assert np.all(np.abs(apexes[1:, 1] - 1.1) <= k * APEX_SPEED_BAND + tol)
    below, above = TERMINAL_SPEED_BAND
    assert 1.1 - k * below - tol <= apexes[-1, 1] <= 1.1 + k * above + tol
    assert np.all(apexes[1:, 2] >= 1.2 - k * APEX_HEIGHT_BAND - tol)


def test_starts_are_ordered_and_cut_by_the_best_plan_so_far(monkeypatch):
    """The first usable plan bounds the later starts' costs
    (DOMINANCE_MARGIN, UNPROMISING_MARGIN), so the likely winners go first:
    the larger N (the cheaper in 403 of 422 replans with two on seeds 0-9),
    and within an N the shifted last plan."""
    replans = []
    real_plan = HorizonPlanner.plan

    def plan(self, *args):
        result = real_plan(self, *args)
        replans.append(result.tried)
        return result

    monkeypatch.setattr(HorizonPlanner, "plan", plan)
    res = run(Terrain.generate("stones", seed=1), planner=make_model("surrogate"))
    assert res.success
    for tried in replans:
        Ns = [c.N for c in tried]
        assert Ns == sorted(Ns, reverse=True)
        for N in set(Ns):
            group = [c for c in tried if c.N == N]
            assert not any(c.warm for c in group[1:])
    # not vacuous: replans with two N, and warm starts behind a larger N's starts
    assert any(len({c.N for c in tried}) > 1 for tried in replans)
    assert any(c.warm and tried[0].N > c.N for tried in replans for c in tried)
    # the starts cut as unpromising came after a usable plan, cost more than
    # the best before them by UNPROMISING_MARGIN, and were far from feasible
    cut = 0
    for tried in replans:
        best = None
        for c in tried:
            if c.status == "unpromising":
                cut += 1
                assert best is not None and c.f > best + UNPROMISING_MARGIN * abs(best)
                assert c.max_violation > FEASIBLE_TOL
            elif c.usable:
                best = c.f if best is None else min(best, c.f)
    assert cut > 0