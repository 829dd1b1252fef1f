"""Slow, independent reference implementation of the hopper's step map.

This module is the yardstick against which the fast (numba) exact map is
tested and benchmarked. It is written from the equations alone, in plain
Python with :func:`scipy.integrate.solve_ivp` (``method="DOP853"``, the
Hairer 8(5,3) Runge-Kutta with dense output) and shares no code with the
fast map apart from the status codes and physical limits in
:mod:`surrogate_hop.exact.status`. It is deliberately simple and slow: the
right-hand side is a Python function called once per stage.

The equations are those of ``docs/model.md`` (section 3, "One step, apex to apex"),
on flat ground, in the coordinates of one step relative to its contact:

1. **Descent** (analytic). From an apex at height ``y_rel`` above the contact,
   with forward speed ``xd`` and leg angle ``theta`` (positive = foot ahead of
   the hip), touchdown happens after ``t_td = sqrt(2 (y_rel - cos theta))``
   with touchdown leg velocities ``l' = -xd sin theta - t_td cos theta`` and
   ``l q' = -xd cos theta + t_td sin theta``.
2. **Stance** in polar coordinates about the foot (docs/model.md, section 3)::

       l''   = l q'^2 - cos q + F
       l q'' = -2 l' q' + sin q

   with ``F = Pb + beta (1 - l)`` in compression (until ``l' = 0``) and
   ``F = Pt + beta (1 - l)`` in restitution (until ``l = 1``). Two work
   integrals ride along: ``W_spring' = beta (1 - l) |l'|`` and
   ``W_travel' = |l'|`` (docs/model.md, section 4).
3. **Ascent** (analytic): ballistic flight to the next apex.

Every failure is a status code, never an exception; all float outputs of a
failed step are NaN.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from .status import (
    BAD_INPUT,
    BETA,
    FELL_BACKWARD,
    HIP_GROUND,
    INTEGRATOR_FAILURE,
    LEG_COLLAPSE,
    LEG_FLOOR,
    NO_APEX,
    NO_TAKEOFF,
    NO_TOUCHDOWN,
    OK,
    STANCE_TIME_MAX,
    TIMEOUT,
)

__all__ = ["step_flat", "step_flat_batch", "FLOAT_KEYS"]

FLOAT_KEYS = ("dx", "xd_next", "y_rel_next", "E", "E_spring", "E_Pb", "E_Pt",
              "l_min", "t_td", "t_comp", "t_rest", "foothold_offset",
              "q_takeoff")
"""Names of the float outputs of :func:`step_flat` (all NaN on failure)."""


def _stance_rhs(t, s, P, beta, sign):
    """Right-hand side of the stance ODE (docs/model.md, section 3).

    Parameters
    ----------
    t : float
        Time since the start of the phase (unused: the system is autonomous).
    s : ndarray, shape (6,)
        State ``(l, ld, q, qd, W_spring, W_travel)``.
    P : float
        Constant actuator force of the phase (``Pb`` or ``Pt``).
    beta : float
        Leg gain ``k l0 / (m g)``.
    sign : float
        -1 in compression, +1 in restitution: the sign of ``l'`` throughout
        the phase (its events end it where ``l'`` would change sign), so
        ``|l'| = sign * l'`` there. Writing the integrand that way keeps it
        smooth across the phase's last step, which may overshoot the event.

    Returns
    -------
    list of float
        Time derivative of ``s``.
    """
    l, ld, q, qd = float(s[0]), float(s[1]), float(s[2]), float(s[3])
    spring = beta * (1.0 - l)
    F = P + spring
    ald = sign * ld
    return [ld,
            l * qd * qd - math.cos(q) + F,
            qd,
            (-2.0 * ld * qd + math.sin(q)) / l,
            spring * ald,
            ald]


def _event(fun, direction):
    """Mark ``fun`` as a terminal event with the given crossing direction."""
    fun.terminal = True
    fun.direction = direction
    return fun


def _ev_ld_up(t, s):
    """Maximum compression: ``l'`` crosses zero upward."""
    return s[1]


def _ev_ld_down(t, s):
    """Renewed shortening in restitution: ``l'`` crosses zero downward."""
    return s[1]


def _ev_takeoff(t, s):
    """Takeoff: ``l`` reaches 1 from below."""
    return s[0] - 1.0


def _ev_collapse(t, s):
    """Leg collapse: ``l`` falls below ``LEG_FLOOR``."""
    return s[0] - LEG_FLOOR


def _ev_hip(t, s):
    """Hip reaches the contact height: ``l cos q`` falls to zero."""
    return s[0] * math.cos(s[2])


_COMPRESSION_EVENTS = (
    (_event(_ev_ld_up, 1.0), None),          # None = phase ended normally
    (_event(_ev_collapse, -1.0), LEG_COLLAPSE),
    (_event(_ev_hip, -1.0), HIP_GROUND),
)

_RESTITUTION_EVENTS = (
    (_event(_ev_takeoff, 1.0), None),
    (_event(_ev_ld_down, -1.0), NO_TAKEOFF),
    (_event(_ev_collapse, -1.0), LEG_COLLAPSE),
    (_event(_ev_hip, -1.0), HIP_GROUND),
)


def _phase(s0, P, beta, rtol, atol, events, sign):
    """Integrate one stance phase until its first terminal event.

    Parameters
    ----------
    s0 : ndarray, shape (6,)
        State at the start of the phase.
    P : float
        Constant actuator force of the phase.
    beta : float
        Leg gain.
    rtol, atol : float
        DOP853 tolerances.
    events : sequence of (callable, int or None)
        Terminal events and the status each one means (``None``: the phase
        ended as it should).
    sign : float
        Sign of ``l'`` in the phase (see :func:`_stance_rhs`).

    Returns
    -------
    status : int or None
        ``None`` if the phase ended normally, else a failure status.
    t_end : float
        Duration of the phase (NaN on failure).
    s_end : ndarray, shape (6,)
        State at the end event (NaN on failure).
    nfev : int
        Right-hand-side evaluations used.
    """
    nan_state = np.full(6, np.nan)
    try:
        sol = solve_ivp(lambda t, s: _stance_rhs(t, s, P, beta, sign),
                        (0.0, STANCE_TIME_MAX), s0,
                        method="DOP853", rtol=rtol, atol=atol,
                        events=[ev for ev, _ in events])
    except (ValueError, ArithmeticError, FloatingPointError):
        return INTEGRATOR_FAILURE, np.nan, nan_state, 0
    nfev = int(sol.nfev)
    if sol.status == -1:
        return INTEGRATOR_FAILURE, np.nan, nan_state, nfev
    if sol.status == 0:
        return TIMEOUT, np.nan, nan_state, nfev
    # A terminal event: scipy keeps only the events up to the earliest
    # terminal root of the step, so the earliest recorded one is the cause.
    best = None
    for i, t_ev in enumerate(sol.t_events):
        if len(t_ev) and (best is None or t_ev[0] < sol.t_events[best][0]):
            best = i
    if best is None:  # should not happen with status 1
        return INTEGRATOR_FAILURE, np.nan, nan_state, nfev
    status = events[best][1]
    if status is not None:
        return status, np.nan, nan_state, nfev
    s_end = np.array(sol.y_events[best][0], dtype=float)
    if not np.all(np.isfinite(s_end)):
        return INTEGRATOR_FAILURE, np.nan, nan_state, nfev
    return None, float(sol.t_events[best][0]), s_end, nfev


def _failed(status, nfev=0):
    """Output dict of a failed step: the status, NaN floats, ``nfev``."""
    out = {k: math.nan for k in FLOAT_KEYS}
    out["status"] = int(status)
    out["nfev"] = int(nfev)
    return out


def step_flat(q, beta=BETA, rtol=1e-12, atol=1e-12):
    """One apex-to-apex step of the hopper on flat ground (reference).

    Parameters
    ----------
    q : array_like, shape (5,)
        ``(xd, y_rel, theta, Pb, Pt)``: apex forward speed, apex height above
        the contact, leg angle from vertical in radians (positive = foot
        ahead of the hip), braking force in compression, thrust force in
        restitution.
    beta : float, optional
        Leg gain ``k l0 / (m g)`` (default 40).
    rtol, atol : float, optional
        DOP853 relative and absolute tolerances (default 1e-12).

    Returns
    -------
    dict
        ``status`` (int, see :mod:`surrogate_hop.exact.status`);
        ``dx`` apex-to-apex distance; ``xd_next`` next apex speed;
        ``y_rel_next`` next apex height above the same contact;
        ``E`` actuator work ``E_spring + E_Pb + E_Pt``; ``E_spring`` the
        integral of ``beta (1 - l) |l'|`` over stance; ``E_Pb = Pb * (leg
        travel in compression)``; ``E_Pt = Pt * (leg travel in
        restitution)``; ``l_min`` leg length at maximum compression;
        ``t_td`` descent time; ``t_comp``, ``t_rest`` phase durations;
        ``foothold_offset`` foot position minus apex hip position
        ``xd t_td + sin theta``; ``q_takeoff`` leg angle at takeoff;
        ``nfev`` total right-hand-side evaluations. On failure every float
        is NaN.

    Notes
    -----
    Descent and ascent are closed-form (docs/model.md, section 3); stance is
    integrated with ``solve_ivp(method="DOP853")`` and terminal events whose
    roots scipy refines on the dense output. Compression ends when ``l'``
    crosses zero upward; restitution starts from that state with the time
    reset and ends when ``l`` reaches 1. ``l < LEG_FLOOR`` is a leg
    collapse, ``l cos q <= 0`` puts the hip on the ground, ``l'`` turning
    negative again in restitution is no takeoff, and a phase longer than
    ``STANCE_TIME_MAX`` is a timeout.
    """
    try:
        xd, y_rel, theta, Pb, Pt = (float(v) for v in np.asarray(q, dtype=float).reshape(5))
    except (TypeError, ValueError):
        return _failed(BAD_INPUT)
    beta = float(beta)
    if not all(math.isfinite(v) for v in (xd, y_rel, theta, Pb, Pt, beta)):
        return _failed(BAD_INPUT)
    if xd <= 0.0 or abs(theta) >= 0.5 * math.pi or Pb < 0.0 or Pt < 0.0:
        return _failed(BAD_INPUT)

    # Descent (docs/model.md, section 3).
    drop = y_rel - math.cos(theta)
    if drop <= 0.0:
        return _failed(NO_TOUCHDOWN)
    t_td = math.sqrt(2.0 * drop)
    st, ct = math.sin(theta), math.cos(theta)
    ld0 = -xd * st - t_td * ct
    qd0 = -xd * ct + t_td * st          # l q' with l = 1
    if ld0 >= 0.0:
        return _failed(NO_TOUCHDOWN)

    # Compression.
    s0 = np.array([1.0, ld0, theta, qd0, 0.0, 0.0])
    status, t_comp, s_c, nfev_c = _phase(s0, Pb, beta, rtol, atol,
                                         _COMPRESSION_EVENTS, -1.0)
    if status is not None:
        return _failed(status, nfev_c)
    l_min = float(s_c[0])
    travel_c = float(s_c[5])

    # Restitution: same state, time reset to 0.
    status, t_rest, s_r, nfev_r = _phase(s_c, Pt, beta, rtol, atol,
                                         _RESTITUTION_EVENTS, 1.0)
    nfev = nfev_c + nfev_r
    if status is not None:
        return _failed(status, nfev)
    travel_r = float(s_r[5]) - travel_c
    E_spring = float(s_r[4])
    E_Pb = Pb * travel_c
    E_Pt = Pt * travel_r

    # Takeoff (l = 1) and ascent (docs/model.md, section 3).
    # The takeoff event puts l at 1 (to root precision); use l = 1 exactly.
    ld_to, q_to, qd_to = float(s_r[1]), float(s_r[2]), float(s_r[3])
    xd_to = -ld_to * math.sin(q_to) - qd_to * math.cos(q_to)
    yd_to = ld_to * math.cos(q_to) - qd_to * math.sin(q_to)
    if xd_to <= 0.0:
        return _failed(FELL_BACKWARD, nfev)
    if yd_to <= 0.0:
        return _failed(NO_APEX, nfev)

    foothold = xd * t_td + st
    return {
        "status": OK,
        "dx": foothold - math.sin(q_to) + xd_to * yd_to,
        "xd_next": xd_to,
        "y_rel_next": math.cos(q_to) + 0.5 * yd_to * yd_to,
        "E": E_spring + E_Pb + E_Pt,
        "E_spring": E_spring,
        "E_Pb": E_Pb,
        "E_Pt": E_Pt,
        "l_min": l_min,
        "t_td": t_td,
        "t_comp": t_comp,
        "t_rest": t_rest,
        "foothold_offset": foothold,
        "q_takeoff": q_to,
        "nfev": nfev,
    }


def step_flat_batch(Q, beta=BETA, rtol=1e-12, atol=1e-12):
    """Apply :func:`step_flat` to each row of ``Q`` (a plain Python loop).

    Parameters
    ----------
    Q : array_like, shape (n, 5)
        Rows ``(xd, y_rel, theta, Pb, Pt)``.
    beta : float, optional
        Leg gain (default 40).
    rtol, atol : float, optional
        DOP853 tolerances (default 1e-12).

    Returns
    -------
    Y : ndarray, shape (n, 4)
        Columns ``(dx, xd_next, y_rel_next, E)``; NaN rows for failed steps.
    status : ndarray of int, shape (n,)
        Status code of each row.
    """
    Q = np.asarray(Q, dtype=float)
    if Q.ndim == 1:
        Q = Q.reshape(1, -1)
    n = Q.shape[0]
    Y = np.full((n, 4), np.nan)
    status = np.empty(n, dtype=np.int64)
    for i in range(n):
        r = step_flat(Q[i], beta=beta, rtol=rtol, atol=atol)
        status[i] = r["status"]
        if r["status"] == OK:
            Y[i] = (r["dx"], r["xd_next"], r["y_rel_next"], r["E"])
    return Y, status
