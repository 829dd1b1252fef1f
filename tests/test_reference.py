"""Physics checks of the scipy reference step map (surrogate_hop.exact.reference).

The reference is the yardstick for the fast map, so it is checked here only
against closed forms and physical invariants (docs/model.md, section 10, "Structure worth
exploiting"), never against another implementation.
"""
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from surrogate_hop.exact import reference
from surrogate_hop.exact.status import (
    BAD_INPUT,
    FELL_BACKWARD,
    HIP_GROUND,
    INTEGRATOR_FAILURE,
    LEG_COLLAPSE,
    NO_APEX,
    NO_TAKEOFF,
    NO_TOUCHDOWN,
    OK,
    TIMEOUT,
)

BETA = 40.0
D = math.radians


def typical_rows(n, seed, Pb=None, Pt=None):
    """Rows (xd, y_rel, theta, Pb, Pt) from the typical operating range."""
    rng = np.random.default_rng(seed)
    Q = np.column_stack([
        rng.uniform(0.8, 1.6, n),
        rng.uniform(1.0, 1.3, n),
        np.radians(rng.uniform(5.0, 30.0, n)),
        rng.uniform(0.0, 5.0, n) if Pb is None else np.full(n, Pb),
        rng.uniform(0.0, 5.0, n) if Pt is None else np.full(n, Pt),
    ])
    return Q


def ok_steps(Q):
    """Run the map on each row; return the (row, result) pairs that are OK."""
    out = []
    for q in Q:
        r = reference.step_flat(q)
        if r["status"] == OK:
            out.append((q, r))
    # Most of the typical range must hop; the corners (fast, low, small
    # theta, big Pb, small Pt) may legitimately fail.
    assert len(out) >= 0.6 * len(Q)
    return out


def apex_energy(xd, y_rel):
    return 0.5 * xd * xd + y_rel


# ---------------------------------------------------------------------------
# Energy invariants
# ---------------------------------------------------------------------------

def test_conservative_step_keeps_apex_energy():
    """Pb = Pt = 0: the stance force is a pure spring, apex energy is kept."""
    for q, r in ok_steps(typical_rows(12, seed=1, Pb=0.0, Pt=0.0)):
        before = apex_energy(q[0], q[1])
        after = apex_energy(r["xd_next"], r["y_rel_next"])
        assert after == pytest.approx(before, abs=1e-10)
        assert r["E_Pb"] == 0.0 and r["E_Pt"] == 0.0


def test_apex_energy_change_is_net_actuator_work():
    """Apex energy changes by exactly (Pt - Pb)(1 - l_min)."""
    for q, r in ok_steps(typical_rows(20, seed=2)):
        delta = 1.0 - r["l_min"]
        change = apex_energy(r["xd_next"], r["y_rel_next"]) - apex_energy(q[0], q[1])
        assert change == pytest.approx((q[4] - q[3]) * delta, abs=1e-10)


def test_work_integrals_closed_form():
    """E = (Pb + Pt) delta + beta delta^2, and each part separately."""
    for q, r in ok_steps(typical_rows(20, seed=3)):
        Pb, Pt = q[3], q[4]
        delta = 1.0 - r["l_min"]
        assert r["E"] == pytest.approx((Pb + Pt) * delta + BETA * delta ** 2, abs=1e-10)
        assert r["E_spring"] == pytest.approx(BETA * delta ** 2, abs=1e-10)
        assert r["E_Pb"] == pytest.approx(Pb * delta, abs=1e-10)
        assert r["E_Pt"] == pytest.approx(Pt * delta, abs=1e-10)
        assert r["E"] == pytest.approx(r["E_spring"] + r["E_Pb"] + r["E_Pt"], abs=1e-14)
        assert 0.0 < delta < 1.0 - 0.2
        assert r["t_comp"] > 0.0 and r["t_rest"] > 0.0


def test_flight_phases_closed_form():
    """Descent time, foothold and apex distance follow the ballistic formulas."""
    for q, r in ok_steps(typical_rows(8, seed=4)):
        xd, y_rel, theta = q[:3]
        t_td = math.sqrt(2.0 * (y_rel - math.cos(theta)))
        assert r["t_td"] == pytest.approx(t_td, abs=1e-15)
        assert r["foothold_offset"] == pytest.approx(xd * t_td + math.sin(theta), abs=1e-15)
        q_to = r["q_takeoff"]
        yd_to = math.sqrt(2.0 * (r["y_rel_next"] - math.cos(q_to)))
        dx = r["foothold_offset"] - math.sin(q_to) + r["xd_next"] * yd_to
        assert r["dx"] == pytest.approx(dx, abs=1e-12)
        assert r["dx"] > 0.0 and r["xd_next"] > 0.0


# ---------------------------------------------------------------------------
# Closed-form vertical hop and time-reversal symmetry
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("y_rel,Pb,Pt", [(1.2, 2.0, 3.0), (1.05, 0.0, 0.0),
                                         (1.3, 5.0, 1.0), (1.1, 0.5, 4.5)])
def test_vertical_hop_is_a_harmonic_oscillator(y_rel, Pb, Pt):
    """theta = 0 and xd -> 0: l'' = P - 1 + beta (1 - l), solved in closed form.

    With xd = 1e-9 the leg angle stays O(1e-9), so its effect on l is
    O(1e-18): the numerical step must match the oscillator to ~1e-12.
    """
    r = reference.step_flat((1e-9, y_rel, 0.0, Pb, Pt))
    assert r["status"] == OK
    w = math.sqrt(BETA)
    v0 = -math.sqrt(2.0 * (y_rel - 1.0))            # touchdown l'
    # Compression about the equilibrium compression e_c = (1 - Pb) / beta.
    e_c = (1.0 - Pb) / BETA
    A_c = math.hypot(e_c, v0 / w)
    delta = e_c + A_c
    t_comp = (math.pi - math.atan2(-v0 / w, e_c)) / w
    # Restitution from rest at l_min about e_r = (1 - Pt) / beta.
    e_r = (1.0 - Pt) / BETA
    A_r = delta - e_r
    t_rest = math.acos(-e_r / A_r) / w
    v_to = w * math.sqrt(A_r ** 2 - e_r ** 2)
    assert r["l_min"] == pytest.approx(1.0 - delta, abs=1e-12)
    assert r["t_comp"] == pytest.approx(t_comp, abs=1e-11)
    assert r["t_rest"] == pytest.approx(t_rest, abs=1e-11)
    assert r["y_rel_next"] == pytest.approx(1.0 + 0.5 * v_to ** 2, abs=1e-11)
    assert r["E"] == pytest.approx((Pb + Pt) * delta + BETA * delta ** 2, abs=1e-11)
    assert abs(r["q_takeoff"]) < 1e-8 and abs(r["dx"]) < 1e-8


def test_time_reversal_involution():
    """Reversing a step in time and mirroring it is again a step.

    The stance ODE is invariant under (t, q) -> (-t, -q): time reversal
    swaps compression and restitution (so Pb and Pt swap), mirroring keeps
    the forward speed positive. Hence from the next apex (xd', y') with leg
    angle -q_takeoff and controls (Pt, Pb) the map must return to
    (xd, y_rel) and take off at -theta, with the same l_min, E and dx.
    """
    for q, r in ok_steps(typical_rows(6, seed=5)):
        back = reference.step_flat((r["xd_next"], r["y_rel_next"], -r["q_takeoff"], q[4], q[3]))
        assert back["status"] == OK
        assert back["xd_next"] == pytest.approx(q[0], abs=1e-10)
        assert back["y_rel_next"] == pytest.approx(q[1], abs=1e-10)
        assert back["q_takeoff"] == pytest.approx(-q[2], abs=1e-10)
        assert back["l_min"] == pytest.approx(r["l_min"], abs=1e-10)
        assert back["E"] == pytest.approx(r["E"], abs=1e-10)
        assert back["dx"] == pytest.approx(r["dx"], abs=1e-10)
        assert back["t_comp"] == pytest.approx(r["t_rest"], abs=1e-10)
        assert back["t_rest"] == pytest.approx(r["t_comp"], abs=1e-10)


@pytest.mark.parametrize("xd,y_rel,P,bracket_deg", [(1.1, 1.2, 2.0, (5, 20)),
                                                    (1.3, 1.1, 3.3, (5, 15)),
                                                    (1.4, 1.25, 1.0, (10, 25))])
def test_symmetric_gait(xd, y_rel, P, bracket_deg):
    """Pb = Pt: the gait whose takeoff angle is -theta is mirror symmetric.

    Note that Pb == Pt alone does NOT give q_takeoff == -theta: the
    reversal symmetry maps a trajectory onto itself only if it passes
    through a fixed point of the involution (l' = 0 and q = 0 at the same
    instant). For a given (xd, y_rel, P) that happens at one theta, found
    here by root finding; there the step must return xd and y_rel and the
    two stance phases must last equally long.
    """
    def f(theta):
        return reference.step_flat((xd, y_rel, theta, P, P))["q_takeoff"] + theta

    theta = brentq(f, D(bracket_deg[0]), D(bracket_deg[1]), xtol=1e-15, rtol=1e-15)
    r = reference.step_flat((xd, y_rel, theta, P, P))
    assert r["status"] == OK
    assert r["xd_next"] == pytest.approx(xd, abs=1e-9)
    assert r["y_rel_next"] == pytest.approx(y_rel, abs=1e-9)
    assert r["t_comp"] == pytest.approx(r["t_rest"], abs=1e-9)
    # and the generic case is indeed not symmetric
    off = reference.step_flat((xd, y_rel, theta + D(3), P, P))
    assert abs(off["q_takeoff"] + theta + D(3)) > 1e-3


def test_tolerance_convergence():
    """Loosening the tolerances by 100x changes the outputs very little."""
    q = (1.2, 1.15, D(12), 2.5, 3.5)
    a = reference.step_flat(q)
    b = reference.step_flat(q, rtol=1e-10, atol=1e-10)
    assert a["status"] == b["status"] == OK
    for k in ("dx", "xd_next", "y_rel_next", "E", "l_min"):
        assert a[k] == pytest.approx(b[k], abs=1e-8)
    assert a["nfev"] > b["nfev"] > 0


# ---------------------------------------------------------------------------
# Failure statuses, each from a constructed input
# ---------------------------------------------------------------------------

FAILURES = [
    # bad input
    ((math.nan, 1.2, D(10), 1, 1), BETA, BAD_INPUT),
    ((1.1, math.inf, D(10), 1, 1), BETA, BAD_INPUT),
    ((0.0, 1.2, D(10), 1, 1), BETA, BAD_INPUT),
    ((-1.0, 1.2, D(10), 1, 1), BETA, BAD_INPUT),
    ((1.1, 1.2, math.pi / 2, 1, 1), BETA, BAD_INPUT),
    ((1.1, 1.2, -math.pi / 2, 1, 1), BETA, BAD_INPUT),
    ((1.1, 1.2, D(10), -0.1, 1), BETA, BAD_INPUT),
    ((1.1, 1.2, D(10), 1, -0.1), BETA, BAD_INPUT),
    # no touchdown: apex below the foot, exactly at it, or touchdown with l' > 0
    ((1.1, 0.9, D(10), 1, 1), BETA, NO_TOUCHDOWN),
    ((1.1, 1.0, 0.0, 1, 1), BETA, NO_TOUCHDOWN),
    ((1.0, math.cos(0.3) + 1e-3, -0.3, 0, 0), BETA, NO_TOUCHDOWN),
    # slow forward speed, leg far ahead: vaults backward
    ((0.3, 1.1, D(30), 1, 1), BETA, FELL_BACKWARD),
    ((0.2, 1.2, D(30), 0, 0), BETA, FELL_BACKWARD),
    # fast, low, steep leg, all braking, no thrust: takes off going down
    ((1.6, 1.0, D(5), 5, 0), BETA, NO_APEX),
    ((1.0, 1.05, D(5), 20, 0), BETA, NO_APEX),
    # slow, barely above the foot, all braking, no thrust: the leg stops
    # compressing at delta ~ 0.002, where the spring, beta delta, cannot
    # hold up gravity, so it shortens again at once (far from the takeoff
    # boundary near delta ~ 2 cos(theta) / beta, where the status flips
    # with rounding: (0.8, 1.0, D(5), 5, 0) gave no_apex on one processor)
    ((0.3, math.cos(D(5)) + 0.02, D(5), 5, 0), BETA, NO_TAKEOFF),
    # leg nearly horizontal at touchdown: the hip falls to the ground
    ((0.3, 1.0, D(80), 0, 0), BETA, HIP_GROUND),
    # soft leg (beta = 1), near-vertical drop: the leg folds below 0.2
    ((0.1, 1.5, 0.02, 0, 0), 1.0, LEG_COLLAPSE),
    ((0.1, 3.0, 0.05, 0, 0), 2.0, LEG_COLLAPSE),
    # very soft leg (beta = 0.01) with Pb = 1 holding up gravity: the
    # compression oscillation has a quarter period ~16 > STANCE_TIME_MAX
    ((1e-6, math.cos(1e-6) + 1e-4, 1e-6, 1, 1), 0.01, TIMEOUT),
]


def assert_failed(r, status):
    assert r["status"] == status
    assert isinstance(r["status"], int) and isinstance(r["nfev"], int)
    for k in reference.FLOAT_KEYS:
        assert math.isnan(r[k]), k


@pytest.mark.parametrize("q,beta,status", FAILURES)
def test_failure_status(q, beta, status):
    assert_failed(reference.step_flat(q, beta=beta), status)


def test_bad_shape_and_beta_are_bad_input():
    assert_failed(reference.step_flat((1.1, 1.2, 0.1, 1.0)), BAD_INPUT)
    assert_failed(reference.step_flat((1.1, 1.2, 0.1, 1.0, 1.0), beta=math.nan), BAD_INPUT)


def test_integrator_failure(monkeypatch):
    """No physical input was found that breaks DOP853, so the path is
    exercised by a right-hand side that turns NaN mid-stance (the solver
    then shrinks its step below the spacing of floats and gives up)."""
    rhs = reference._stance_rhs

    def nan_rhs(t, s, P, beta, sign):
        out = rhs(t, s, P, beta, sign)
        if t > 0.05:
            out[1] = math.nan
        return out

    monkeypatch.setattr(reference, "_stance_rhs", nan_rhs)
    r = reference.step_flat((1.1, 1.2, D(15), 2, 2))
    assert_failed(r, INTEGRATOR_FAILURE)
    assert r["nfev"] > 0


# ---------------------------------------------------------------------------
# Batch API
# ---------------------------------------------------------------------------

def test_batch_matches_single():
    Q = np.vstack([typical_rows(4, seed=6), [FAILURES[0][0], FAILURES[13][0]]])
    Y, status = reference.step_flat_batch(Q)
    assert Y.shape == (6, 4) and status.shape == (6,)
    assert np.issubdtype(status.dtype, np.integer)
    for i, q in enumerate(Q):
        r = reference.step_flat(q)
        assert status[i] == r["status"]
        expect = [r["dx"], r["xd_next"], r["y_rel_next"], r["E"]]
        np.testing.assert_array_equal(Y[i], expect)
    assert status[4] == BAD_INPUT and status[5] == NO_APEX
    assert np.isnan(Y[4:]).all() and np.isfinite(Y[status == OK]).all()
