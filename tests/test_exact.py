"""The numba step map against independent references: scipy's DOP853,
closed-form flight, energy bookkeeping, a periodic gait, and block geometry."""
import numpy as np
import pytest
from scipy.optimize import fsolve

from surrogate_hop import SurrogateHopError, exact
from surrogate_hop.exact import dop853_coefficients as tab
from surrogate_hop.exact import reference
from surrogate_hop.exact.status import (BAD_INPUT, FOOT_IN_DITCH, NO_TOUCHDOWN, STATUS_CODE,
                                        OK, STATUS, TRIP)

D = np.radians
BETA = 40.0


def random_inputs(n, seed, wide=False):
    """Rows (xd, y_rel, theta, Pb, Pt) over the operating range (wider with
    ``wide``, where many steps fail)."""
    rng = np.random.default_rng(seed)
    if wide:
        lo, hi = [0.2, 0.85, D(-5), 0.0, 0.0], [2.2, 1.8, D(40), 6.0, 6.0]
    else:
        lo, hi = [0.7, 1.0, D(5), 0.0, 0.0], [1.7, 1.4, D(30), 5.0, 5.0]
    return rng.uniform(lo, hi, size=(n, 5))


# -- the tableau -------------------------------------------------------------

def test_tableau_invariants():
    assert tab.A.shape == (16, 16) and tab.B.shape == (12,) and tab.D.shape == (4, 16)
    assert np.sum(tab.B) == pytest.approx(1.0, abs=1e-14)
    # rows of A sum to the nodes (every stage is consistent)
    np.testing.assert_allclose(tab.A.sum(axis=1), tab.C, atol=1e-14)
    # explicit method: A strictly lower triangular
    assert np.all(np.triu(tab.A) == 0.0)
    # the error estimates are differences of two consistent methods
    assert abs(tab.E5.sum()) < 1e-14 and abs(tab.E3.sum()) < 1e-14
    # order conditions up to 8 for the quadrature part: sum b c^k = 1/(k+1)
    for k in range(8):
        assert np.dot(tab.B, tab.C[:12] ** k) == pytest.approx(1.0 / (k + 1), abs=1e-13)


# -- agreement with scipy ------------------------------------------------------

@pytest.mark.parametrize("wide", [False, True])
def test_matches_scipy_dop853(wide):
    """Several hundred inputs: same status, outputs to 1e-9 (both at 1e-12)."""
    Q = random_inputs(150, seed=11 + wide, wide=wide)
    Y, status = exact.step_flat_batch(Q)
    Yr, status_r = reference.step_flat_batch(Q)
    np.testing.assert_array_equal(status, status_r)
    ok = status == OK
    assert ok.sum() > 40 and (wide is False or (~ok).sum() > 20)
    assert np.max(np.abs(Y[ok] - Yr[ok])) < 1e-9
    assert np.all(np.isnan(Y[~ok]))
    F, _ = exact.step_flat_batch(Q, full=True)
    took_off = np.isin(status, [STATUS_CODE["no_apex"], STATUS_CODE["fell_backward"]])
    assert np.all(np.isfinite(F[took_off, 4:])) and np.all(np.isnan(F[took_off, :4]))


def test_parallel_equals_serial():
    Q = random_inputs(200, seed=3, wide=True)
    Yp, sp = exact.step_flat_batch(Q, parallel=True)
    Ys, ss = exact.step_flat_batch(Q, parallel=False)
    np.testing.assert_array_equal(sp, ss)
    np.testing.assert_array_equal(np.isnan(Yp), np.isnan(Ys))
    np.testing.assert_array_equal(Yp[sp == OK], Ys[ss == OK])


# -- energy bookkeeping --------------------------------------------------------

def test_passive_step_conserves_apex_energy():
    Q = random_inputs(200, seed=5)
    Q[:, 3:] = 0.0
    Y, status = exact.step_flat_batch(Q)
    ok = status == OK
    assert ok.sum() > 150
    before = 0.5 * Q[ok, 0] ** 2 + Q[ok, 1]
    after = 0.5 * Y[ok, 1] ** 2 + Y[ok, 2]
    assert np.max(np.abs(after - before)) < 1e-10


def test_energy_change_and_work_closed_forms():
    Q = random_inputs(300, seed=6)
    F, status = exact.step_flat_batch(Q, full=True)
    ok = status == OK
    cols = exact.FULL_COLUMNS
    delta = 1.0 - F[ok, cols.index("l_min")]
    Pb, Pt = Q[ok, 3], Q[ok, 4]
    change = (0.5 * F[ok, 1] ** 2 + F[ok, 2]) - (0.5 * Q[ok, 0] ** 2 + Q[ok, 1])
    assert np.max(np.abs(change - (Pt - Pb) * delta)) < 1e-10
    # integrated work against the closed forms of docs/model.md
    assert np.max(np.abs(F[ok, cols.index("E_spring")] - BETA * delta ** 2)) < 1e-10
    assert np.max(np.abs(F[ok, cols.index("E_Pb")] - Pb * delta)) < 1e-10
    assert np.max(np.abs(F[ok, cols.index("E_Pt")] - Pt * delta)) < 1e-10
    assert np.max(np.abs(F[ok, 3] - ((Pb + Pt) * delta + BETA * delta ** 2))) < 1e-10


# -- closed-form flight ----------------------------------------------------------

def test_flight_phases_are_ballistic():
    terr = np.array([[0.0, 10.0, 0.3]])
    z, u = np.array([1.0, 1.2, 1.45]), np.array([D(18), 1.5, 2.0])
    res = exact.step(z, u, terr)
    assert res.success
    t_td = np.sqrt(2 * (z[2] - 0.3 - np.cos(u[0])))
    assert res.t_touchdown == pytest.approx(t_td, abs=1e-14)
    assert res.foothold[0] == pytest.approx(z[0] + z[1] * t_td + np.sin(u[0]), abs=1e-14)
    assert res.foothold[1] == 0.3
    tr = exact.step_trajectory(z, u, terr)
    desc, stance, asc = tr["phase"] == 0, (tr["phase"] == 1) | (tr["phase"] == 2), tr["phase"] == 3
    t = tr["t"]
    np.testing.assert_allclose(tr["y"][desc], z[2] - 0.5 * t[desc] ** 2, atol=1e-14)
    # the hip path is continuous at touchdown and takeoff (dense output meets flight)
    i_td = np.flatnonzero(stance)[0]
    assert tr["x"][i_td] == pytest.approx(z[0] + z[1] * t_td, abs=1e-12)
    assert tr["y"][i_td] == pytest.approx(z[2] - 0.5 * t_td ** 2, abs=1e-12)
    # the ascent ends at the next apex with zero vertical speed
    assert tr["x"][asc][-1] == pytest.approx(res.next_apex[0], abs=1e-12)
    assert tr["y"][asc][-1] == pytest.approx(res.next_apex[2], abs=1e-12)
    assert np.max(tr["y"][asc]) == pytest.approx(res.next_apex[2], abs=1e-12)
    assert np.all(tr["l"][stance] <= 1 + 1e-12) and tr["l"][stance].min() == pytest.approx(res.l_min, abs=1e-6)


# -- a periodic gait ---------------------------------------------------------------

def test_periodic_gait_is_a_fixed_point():
    """With Pb = Pt the apex energy is conserved; a root solve over (xd, y_rel)
    finds a gait that repeats itself, and time-reversal symmetry says it must
    take off at -theta."""
    theta, P = D(16), 1.2

    def residual(v):
        Y, s = exact.step_flat_batch([[v[0], v[1], theta, P, P]])
        return [Y[0, 1] - v[0], Y[0, 2] - v[1]] if s[0] == OK else [1e3, 1e3]

    # energy is conserved, so the two residuals are dependent: fix the apex
    # energy by fixing y_rel and solve for xd in the forward-speed equation.
    y_rel = 1.2

    def speed_residual(xd):
        return residual([xd[0], y_rel])[0]

    xd_star = fsolve(speed_residual, [1.1], xtol=1e-14)[0]
    z = [xd_star, y_rel, theta, P, P]
    F, s = exact.step_flat_batch([z], full=True)
    assert s[0] == OK
    assert F[0, 1] == pytest.approx(xd_star, abs=1e-10)
    assert F[0, 2] == pytest.approx(y_rel, abs=1e-10)
    assert F[0, exact.FULL_COLUMNS.index("q_takeoff")] == pytest.approx(-theta, abs=1e-8)
    t_c = F[0, exact.FULL_COLUMNS.index("t_compression")]
    t_r = F[0, exact.FULL_COLUMNS.index("t_restitution")]
    assert t_c == pytest.approx(t_r, abs=1e-8)
    # and it repeats on block terrain, step after step
    terr = np.array([[0.0, 50.0, 0.0]])
    apex = np.array([0.0, xd_star, y_rel])
    for _ in range(5):
        res = exact.step(apex, [theta, P, P], terr)
        assert res.success
        np.testing.assert_allclose(res.next_apex[1:], [xd_star, y_rel], atol=1e-9)
        apex = res.next_apex


# -- block terrain ---------------------------------------------------------------

def test_vertical_shift_invariance():
    """The map depends on the apex height above the contact only."""
    z_rel = np.array([1.15, 1.22])
    u = np.array([D(14), 2.0, 1.0])
    Y, s = exact.step_flat_batch([[z_rel[0], z_rel[1], *u]])
    for h in (0.0, 0.2, -0.35, 3.0):
        res = exact.step([2.0, z_rel[0], h + z_rel[1]], u, np.array([[0.0, 9.0, h]]))
        assert res.success
        np.testing.assert_allclose(res.next_apex, [2.0 + Y[0, 0], Y[0, 1], h + Y[0, 2]], atol=1e-12)
        assert res.energy == pytest.approx(Y[0, 3], abs=1e-12)


def foot_path_x(z, theta, h):
    """Where the foot tip reaches height h (closed form)."""
    return z[0] + np.sin(theta) + z[1] * np.sqrt(2 * (z[2] - np.cos(theta) - h))


def test_blocks_touchdown_cases():
    theta = D(15)
    z = np.array([0.0, 1.1, 1.25])
    x_land0 = foot_path_x(z, theta, 0.0)           # where it would land at height 0
    u = [theta, 1.0, 1.0]
    # lands on the stone it falls on
    r = exact.step(z, u, np.array([[-1.0, x_land0 + 0.5, 0.0]]))
    assert r.success and r.foothold[0] == pytest.approx(x_land0, abs=1e-13)
    # a ditch under the landing point: the foot falls into it
    r = exact.step(z, u, np.array([[-1.0, x_land0 - 0.2, 0.0], [x_land0 + 0.3, 9.0, 0.0]]))
    assert r.status == FOOT_IN_DITCH and np.all(np.isnan(r.next_apex))
    # nothing ahead at all
    assert exact.step(z, u, np.array([[-1.0, 0.1, 0.0]])).status == FOOT_IN_DITCH
    # a higher stair ahead of the landing point whose face the foot strikes
    x_edge = x_land0 - 0.05
    r = exact.step(z, u, np.array([[-1.0, x_edge, 0.0], [x_edge, 9.0, 0.2]]))
    # foot height at the edge is below 0.2, so it trips on the face
    t_edge = (x_edge - np.sin(theta)) / z[1]
    assert z[2] - np.cos(theta) - 0.5 * t_edge ** 2 < 0.2
    assert r.status == TRIP
    # the same stair further back: the foot passes above its edge and lands on its top
    x_edge = x_land0 - 0.3
    r = exact.step(z, u, np.array([[-1.0, x_edge, 0.0], [x_edge, 9.0, 0.05]]))
    assert r.success and r.foothold[1] == 0.05
    assert r.foothold[0] == pytest.approx(foot_path_x(z, theta, 0.05), abs=1e-13)
    # across a ditch onto a higher stone, striking its face above the near top: trip
    r = exact.step(z, u, np.array([[-1.0, x_land0 - 0.3, 0.0], [x_land0 - 0.1, 9.0, 0.4]]))
    assert r.status == TRIP
    # foot already at or below the surface at the apex
    assert exact.step([0.0, 1.1, 0.9], u, np.array([[-1.0, 9.0, 0.0]])).status == NO_TOUCHDOWN
    # a lower stone after a ditch, cleared by the foot: it lands there
    r = exact.step(z, u, np.array([[-1.0, 0.4, 0.0], [0.5, 9.0, -0.3]]))
    assert r.success and r.foothold[1] == -0.3


def test_bad_input():
    with pytest.raises(SurrogateHopError):
        exact.step_flat_batch(np.zeros((3, 4)))
    with pytest.raises(SurrogateHopError):
        exact.step_flat_batch(np.zeros((3, 5)), rtol=-1)
    with pytest.raises(SurrogateHopError):
        exact.step([0, 1, 1], [0.1, 1], np.array([[0, 1, 0]]))
    Y, s = exact.step_flat_batch([[np.nan, 1.2, 0.2, 1, 1], [1.1, 1.2, 0.2, -1, 1],
                                  [-1.0, 1.2, 0.2, 1, 1]])
    assert np.all(s == BAD_INPUT) and np.all(np.isnan(Y))
    assert STATUS[exact.step([0, 1.1, np.inf], [0.2, 1, 1], np.array([[0, 9, 0]])).status] == "bad_input"
