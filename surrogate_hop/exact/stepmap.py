"""The exact step-to-step (Poincare) map of the hopper, apex to apex.

One step (docs/model.md, section 3; the paper's Eqs. 1-3):

1. descent, closed form: from the apex (x, xd, y) the foot tip falls along
   (x + xd t + sin theta, y - t^2/2 - cos theta); on a flat top at h_c the
   touchdown time is t_td = sqrt(2 (y - h_c - cos theta));
2. stance, integrated (``stance.py``): compression with Pb to l' = 0, then
   restitution with Pt to l = 1;
3. ascent, closed form: ballistic flight from takeoff to the next apex.

Kernels here are pure ``@njit(cache=True)`` functions writing into
preallocated outputs; ``exact/__init__.py`` holds the validating Python API.
"""
import numpy as np
from numba import njit, prange

from . import stance as st
from .status import (BAD_INPUT, FELL_BACKWARD, FOOT_IN_DITCH, HIP_GROUND, INPUT_LIMIT,
                     INTEGRATOR_FAILURE, LEG_COLLAPSE, NO_APEX, NO_TAKEOFF,
                     NO_TOUCHDOWN, OK, STANCE_TIME_MAX, TIMEOUT, TRIP)

# Columns of the full per-step output vector of flat_step.
DX, XD_NEXT, Y_REL_NEXT, ENERGY = 0, 1, 2, 3          # the four map outputs
E_SPRING, E_PB, E_PT = 4, 5, 6                        # parts of ENERGY
L_MIN, T_TOUCHDOWN, T_COMPRESSION, T_RESTITUTION = 7, 8, 9, 10
FOOTHOLD_OFFSET = 11    # x_c - x: foothold ahead of the apex
Q_TAKEOFF = 12          # leg angle at takeoff (negative: foot behind the hip)
XD_TAKEOFF, YD_TAKEOFF = 13, 14
N_STEPS = 15            # accepted integrator steps in stance
N_OUT = 16


@njit(cache=True)
def _phase_failure(outcome, events):
    """Status of a phase that ended other than by its regular event."""
    if outcome == st.PHASE_TIMEOUT:
        return TIMEOUT
    if outcome < 0:
        return INTEGRATOR_FAILURE
    kind = events[outcome]
    if kind == st.EV_FLOOR:
        return LEG_COLLAPSE
    if kind == st.EV_HIP:
        return HIP_GROUND
    return NO_TAKEOFF  # l' = 0 falling in restitution


@njit(cache=True)
def flat_step(xd, y_rel, theta, Pb, Pt, beta, rtol, atol, out,
              rec_t, rec_y, rec_F, rec_t2, rec_y2, rec_F2):
    """One apex-to-apex step onto flat ground at height 0 below the apex.

    Parameters
    ----------
    xd, y_rel : float
        Apex forward speed and apex height above the contact height.
    theta, Pb, Pt : float
        Leg angle (rad, positive = foot ahead), braking and thrust forces.
    beta, rtol, atol : float
        Leg gain and integrator tolerances.
    out : ndarray, shape (N_OUT,)
        Output, columns DX ... N_STEPS. DX, XD_NEXT, Y_REL_NEXT and ENERGY
        are NaN unless the step succeeds; the stance columns (E_SPRING ...
        N_STEPS) are set whenever the leg took off (status OK, NO_APEX or
        FELL_BACKWARD) and NaN otherwise.
    rec_* : ndarray
        Optional records of the compression (rec_t, rec_y, rec_F) and
        restitution (rec_t2, ...) integrator steps, for plotting; length 0
        records nothing (see ``stance.integrate_phase``).

    Returns
    -------
    status : int
        OK or a failure code of ``status.py``.
    """
    out[:] = np.nan
    # finite and at most INPUT_LIMIT in size (NaN fails every comparison)
    if not (abs(xd) <= INPUT_LIMIT and abs(y_rel) <= INPUT_LIMIT and abs(theta) <= INPUT_LIMIT
            and abs(Pb) <= INPUT_LIMIT and abs(Pt) <= INPUT_LIMIT):
        return BAD_INPUT
    if xd <= 0.0 or abs(theta) >= 0.5 * np.pi or Pb < 0.0 or Pt < 0.0:
        return BAD_INPUT

    # Descent: the foot tip drops y_rel - cos(theta) before it meets the ground.
    drop = y_rel - np.cos(theta)
    if drop <= 0.0:
        return NO_TOUCHDOWN
    t_td = np.sqrt(2.0 * drop)
    c, s = np.cos(theta), np.sin(theta)
    ld0 = -xd * s - t_td * c
    if ld0 >= 0.0:
        return NO_TOUCHDOWN
    s0 = np.empty(st.N_STATE)
    s0[st.L] = 1.0
    s0[st.LD] = ld0
    s0[st.Q] = theta
    s0[st.QD] = -xd * c + t_td * s
    s0[st.W_SPRING] = 0.0
    s0[st.W_TRAVEL] = 0.0

    s_mid = np.empty(st.N_STATE)
    outcome, t_comp, n1 = st.integrate_phase(
        s0, Pb, -1.0, beta, st.COMPRESSION_EVENTS, st.COMPRESSION_DIRECTIONS,
        STANCE_TIME_MAX, rtol, atol, s_mid, rec_t, rec_y, rec_F)
    if outcome != 0:
        return _phase_failure(outcome, st.COMPRESSION_EVENTS)
    travel_c = s_mid[st.W_TRAVEL]

    s_to = np.empty(st.N_STATE)
    outcome, t_rest, n2 = st.integrate_phase(
        s_mid, Pt, 1.0, beta, st.RESTITUTION_EVENTS, st.RESTITUTION_DIRECTIONS,
        STANCE_TIME_MAX, rtol, atol, s_to, rec_t2, rec_y2, rec_F2)
    if outcome != 0:
        return _phase_failure(outcome, st.RESTITUTION_EVENTS)

    # Takeoff at l = 1: hip velocity from the polar rates.
    q = s_to[st.Q]
    ld = s_to[st.LD]
    qd = s_to[st.QD]
    xd_to = -ld * np.sin(q) - qd * np.cos(q)
    yd_to = ld * np.cos(q) - qd * np.sin(q)
    # The stance columns are filled whenever the leg took off, even when the
    # flight that follows fails: surrogates fit them across the failure
    # boundaries, which are just xd_to = 0 and yd_to = 0.
    out[E_SPRING] = s_to[st.W_SPRING]
    out[E_PB] = Pb * travel_c
    out[E_PT] = Pt * (s_to[st.W_TRAVEL] - travel_c)
    out[L_MIN] = s_mid[st.L]
    out[T_TOUCHDOWN] = t_td
    out[T_COMPRESSION] = t_comp
    out[T_RESTITUTION] = t_rest
    out[FOOTHOLD_OFFSET] = xd * t_td + s
    out[Q_TAKEOFF] = q
    out[XD_TAKEOFF] = xd_to
    out[YD_TAKEOFF] = yd_to
    out[N_STEPS] = n1 + n2
    if xd_to <= 0.0:
        return FELL_BACKWARD
    if yd_to <= 0.0:
        return NO_APEX

    # Ascent: hip leaves from (x_c - sin q, cos q), apex after yd_to.
    out[DX] = out[FOOTHOLD_OFFSET] - np.sin(q) + xd_to * yd_to
    out[XD_NEXT] = xd_to
    out[Y_REL_NEXT] = np.cos(q) + 0.5 * yd_to * yd_to
    out[ENERGY] = out[E_SPRING] + out[E_PB] + out[E_PT]
    return OK


@njit(cache=True)
def flat_step_row(q, beta, rtol, atol, out):
    """flat_step on one input row q = (xd, y_rel, theta, Pb, Pt), no record."""
    r1 = np.empty((0, 2))
    r2 = np.empty((0, st.N_STATE))
    r3 = np.empty((0, 7, st.N_STATE))
    return flat_step(q[0], q[1], q[2], q[3], q[4], beta, rtol, atol, out,
                     r1, r2, r3, r1, r2, r3)


@njit(cache=True, parallel=True)
def flat_step_batch_kernel(Q, beta, rtol, atol, out, status):
    """flat_step over the rows of Q in parallel; out (n, N_OUT), status (n,)."""
    for i in prange(Q.shape[0]):
        status[i] = flat_step_row(Q[i], beta, rtol, atol, out[i])


@njit(cache=True)
def flat_step_serial_kernel(Q, beta, rtol, atol, out, status):
    """The same on one thread (benchmarks per core, and small batches)."""
    for i in range(Q.shape[0]):
        status[i] = flat_step_row(Q[i], beta, rtol, atol, out[i])


@njit(cache=True)
def touchdown_on_blocks(x, xd, y, theta, blocks):
    """Where the falling foot first meets the blocks.

    The foot tip follows (xf0 + xd t, yf0 - t^2/2) with xf0 = x + sin theta,
    yf0 = y - cos theta. The path is walked segment by segment (block tops
    and the ditches between them) from xf0 forward: it lands on the first
    top it comes down on; crossing into a block below its top is a trip on
    the block's vertical face, or a fall into the ditch when the foot is
    also below the top it came from.

    Parameters
    ----------
    blocks : ndarray, shape (m, 3)
        Sorted, non-overlapping [x_left, x_right, height].

    Returns
    -------
    status : int
        OK, NO_TOUCHDOWN (the foot starts at or below the surface under it),
        TRIP or FOOT_IN_DITCH.
    x_c, h_c : float
        Foothold and contact height (NaN unless OK).
    """
    xf0 = x + np.sin(theta)
    yf0 = y - np.cos(theta)
    m = blocks.shape[0]
    # First block whose right end lies beyond the foot (touching ends go to the next).
    k = 0
    while k < m and blocks[k, 1] <= xf0:
        k += 1
    # The top the foot is above at the start (-inf over a ditch).
    if k < m and blocks[k, 0] <= xf0:
        h_here = blocks[k, 2]
        if k > 0 and blocks[k - 1, 1] == xf0 and blocks[k - 1, 2] > h_here:
            h_here = blocks[k - 1, 2]
        if yf0 <= h_here:
            return NO_TOUCHDOWN, np.nan, np.nan
        on_block = True
    else:
        on_block = False
    prev_top = blocks[k - 1, 2] if (k > 0 and not on_block) else -np.inf
    while True:
        if on_block:
            h = blocks[k, 2]
            t_h = np.sqrt(2.0 * (yf0 - h))
            x_h = xf0 + xd * t_h
            if x_h <= blocks[k, 1]:
                return OK, x_h, h
            # passes over the far end of this block
            b = blocks[k, 1]
            prev_top = h
            if k + 1 < m and blocks[k + 1, 0] == b:
                k_next = k + 1
            else:
                k_next = -1  # a ditch follows
            if k_next < 0:
                k += 1
                on_block = False
                continue
        else:
            if k >= m:
                return FOOT_IN_DITCH, np.nan, np.nan  # nothing ahead: falls for ever
            b = blocks[k, 0]
            k_next = k
        # The foot reaches x = b, the left face of block k_next.
        tb = (b - xf0) / xd
        yb = yf0 - 0.5 * tb * tb
        if yb <= blocks[k_next, 2]:
            if not on_block and yb <= prev_top:
                return FOOT_IN_DITCH, np.nan, np.nan
            return TRIP, np.nan, np.nan
        k = k_next
        on_block = True
