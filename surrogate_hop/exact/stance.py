"""The hopper in stance: polar equations of motion, phase events, and the
DOP853 driver loop that integrates one phase to its first event.

Equations (docs/model.md, section 3; the paper's Eq. 2), hip relative to the foot
at l (-sin q, cos q), q measured from the vertical, positive with the foot
ahead of the hip::

    l''     = l q'^2 - cos q + F
    l q''   = -2 l' q' + sin q
    F       = P + beta (1 - l)       P = Pb in compression, Pt in restitution

The state carries two work integrals beside (l, l', q, q') so that the
energy of a step is integrated rather than assumed::

    W_spring' = beta (1 - l) |l'|          (the actuator's spring-like part)
    W_travel' = |l'|                       (leg travel; E_P = P * travel)

with |l'| written as -l' in compression and +l' in restitution.

Compression runs from touchdown to the first l' = 0 (rising), restitution
from there to l = 1 (rising). Failure events end a phase early: the leg
below LEG_FLOOR, the hip at the contact height (l cos q = 0), the leg
shortening again during restitution (l' = 0 falling).
"""
import numpy as np
from numba import njit

from . import dop853 as rk
from .status import LEG_FLOOR

# Indices of the stance state.
L, LD, Q, QD, W_SPRING, W_TRAVEL = 0, 1, 2, 3, 4, 5
N_STATE = 6

# Event functions of a phase (see event_value) ...
EV_LD = 0        # g = l'            (max compression rising, recompression falling)
EV_TAKEOFF = 1   # g = l - 1         (takeoff, rising)
EV_FLOOR = 2     # g = l - LEG_FLOOR (collapse, falling)
EV_HIP = 3       # g = l cos q       (hip at contact height, falling)
# ... with their directions, as arrays because numba functions have no
# attributes. The first event of each phase is its regular end.
COMPRESSION_EVENTS = np.array([EV_LD, EV_FLOOR, EV_HIP], dtype=np.int64)
COMPRESSION_DIRECTIONS = np.array([1, -1, -1], dtype=np.int64)
RESTITUTION_EVENTS = np.array([EV_TAKEOFF, EV_LD, EV_FLOOR, EV_HIP], dtype=np.int64)
RESTITUTION_DIRECTIONS = np.array([1, -1, -1, -1], dtype=np.int64)

# Outcomes of integrate_phase besides the index of the event that ended it.
PHASE_TIMEOUT = -1
PHASE_STEP_UNDERFLOW = -2
PHASE_TOO_MANY_STEPS = -3
MAX_STEPS = 100_000      # accepted + rejected steps per phase before giving up


@njit(cache=True)
def stance_rhs(s, force, sign, beta, out):
    """Right-hand side of the stance state.

    ``force`` is Pb or Pt; ``sign`` is -1 in compression and +1 in
    restitution, the sign l' keeps throughout the phase (the phase events end
    it where l' would change sign), so |l'| = sign * l' there. Written that
    way the work integrands stay smooth over the phase's last step, which
    overshoots the event; |l'| would put a kink inside it and cost ~1e-9.
    """
    l = s[L]
    ld = s[LD]
    q = s[Q]
    qd = s[QD]
    spring = beta * (1.0 - l)
    out[L] = ld
    out[LD] = l * qd * qd - np.cos(q) + force + spring
    out[Q] = qd
    out[QD] = (-2.0 * ld * qd + np.sin(q)) / l
    travel = sign * ld
    out[W_SPRING] = spring * travel
    out[W_TRAVEL] = travel


@njit(cache=True)
def event_value(kind, s):
    if kind == EV_LD:
        return s[LD]
    if kind == EV_TAKEOFF:
        return s[L] - 1.0
    if kind == EV_FLOOR:
        return s[L] - LEG_FLOOR
    return s[L] * np.cos(s[Q])


@njit(cache=True)
def _event_on_dense(kind, F, y_old, x, work):
    rk.dense_state(F, y_old, x, work)
    return event_value(kind, work)


@njit(cache=True)
def locate_event(kind, F, y_old, g_old, g_new, xtol, work):
    """Root of event ``kind`` on the dense output of the last step.

    Anderson-Bjorck false position on the fraction x in [0, 1] of the step,
    bracketed by g(0) = g_old and g(1) = g_new of opposite signs (or one
    zero); returns x with bracket width below ``xtol``. Its convergence is
    superlinear and it never leaves the bracket.
    """
    a, b = 0.0, 1.0
    fa, fb = g_old, g_new
    if fa == 0.0:
        return 0.0
    if fb == 0.0:
        return 1.0
    x = 0.5
    side = 0  # which end was kept last time: -1 a, +1 b
    for _ in range(rk.ROOT_MAXITER):
        x = (a * fb - b * fa) / (fb - fa)
        if not (a < x < b):
            x = 0.5 * (a + b)
        fx = _event_on_dense(kind, F, y_old, x, work)
        if fx == 0.0:
            return x
        if (fx > 0.0) == (fb > 0.0):
            m = 1.0 - fx / fb
            b, fb = x, fx
            if side == -1:  # a kept twice running: pull its value down
                fa *= m if m > 0.0 else 0.5
            side = -1
        else:
            m = 1.0 - fx / fa
            a, fa = x, fx
            if side == 1:
                fb *= m if m > 0.0 else 0.5
            side = 1
        if b - a <= xtol:
            break
    return x


@njit(cache=True)
def integrate_phase(s0, force, sign, beta, events, directions, t_max, rtol, atol,
                    s_end, rec_t, rec_y, rec_F):
    """Integrate stance from ``s0`` until the first of ``events`` or ``t_max``.

    Parameters
    ----------
    s0 : ndarray, shape (6,)
        State at the start of the phase (time 0).
    force : float
        Constant actuator force of the phase (Pb or Pt).
    sign : float
        Sign of l' in the phase: -1 compression, +1 restitution.
    events, directions : ndarray of int, shape (k,)
        Event kinds (EV_*) watched in this phase and their directions.
    t_max : float
        Phase time limit.
    s_end : ndarray, shape (6,)
        Output: the state at the end of the phase.
    rec_t, rec_y, rec_F : ndarray
        Optional record of the accepted steps for plotting: step start
        time and size (m, 2), start states (m, 6), dense coefficients
        (m, 7, 6); the last recorded step is cut by the caller at ``t_end``.
        Pass arrays of length 0 to record nothing.

    Returns
    -------
    outcome : int
        Index into ``events`` of the event that ended the phase, or
        PHASE_TIMEOUT / PHASE_STEP_UNDERFLOW / PHASE_TOO_MANY_STEPS. A phase
        whose first step underflows (rates so large that Hairer's initial
        step guess rounds to 0, ``dop853.initial_step_finish``) ends at once
        with PHASE_STEP_UNDERFLOW: no division by a zero step, which numba
        would raise as an exception from inside the kernel.
    t_end : float
        Phase duration.
    n_steps : int
        Accepted steps (recorded steps when recording).
    """
    n = N_STATE
    K = np.empty((rk.N_STAGES_EXTENDED, n))
    Fd = np.empty((rk.INTERPOLATOR_POWER, n))
    y = s0.copy()
    y_new = np.empty(n)
    tmp = np.empty(n)
    scale = np.empty(n)
    n_ev = events.shape[0]
    g_old = np.empty(n_ev)
    g_new = np.empty(n_ev)
    record = rec_t.shape[0] > 0
    max_rec = rec_t.shape[0]

    stance_rhs(y, force, sign, beta, K[0])
    for k in range(n_ev):
        g_old[k] = event_value(events[k], y)

    # Hairer's initial step (the f1 probe needs one right-hand side call).
    h0 = rk.initial_step_guess(y, K[0], rtol, atol, t_max, scale, tmp)
    stance_rhs(tmp, force, sign, beta, y_new)
    h_abs = rk.initial_step_finish(h0, K[0], y_new, scale, t_max)

    t = 0.0
    rejected = False
    n_acc = 0
    for _ in range(MAX_STEPS):
        if t >= t_max:
            s_end[:] = y
            return PHASE_TIMEOUT, t, n_acc
        min_step = 10.0 * (np.nextafter(t, np.inf) - t)
        if h_abs < min_step:
            s_end[:] = y
            return PHASE_STEP_UNDERFLOW, t, n_acc
        h = h_abs
        t_new = t + h
        if t_new > t_max:
            t_new = t_max
        h = t_new - t
        h_abs = h

        for s in range(1, rk.N_STAGES):
            rk.stage_state(y, h, K, s, tmp)
            stance_rhs(tmp, force, sign, beta, K[s])
        rk.propagate(y, h, K, y_new)
        stance_rhs(y_new, force, sign, beta, K[rk.N_STAGES])
        err = rk.error_norm(y, y_new, h, K, rtol, atol)
        factor = rk.step_factor(err, rejected)
        if err >= 1.0:
            h_abs *= factor
            rejected = True
            continue

        # Accepted: look for events between t and t_new.
        first = -1
        x_first = 2.0
        dense_ready = False
        for k in range(n_ev):
            g_new[k] = event_value(events[k], y_new)
            if rk.crossed(g_old[k], g_new[k], directions[k]):
                if not dense_ready:
                    _dense(y, y_new, h, K, Fd, force, sign, beta, tmp)
                    dense_ready = True
                x = locate_event(events[k], Fd, y, g_old[k], g_new[k],
                                 rk.ROOT_XTOL * max(1.0, t_new) / h, tmp)
                if x < x_first:
                    x_first = x
                    first = k
        if record and n_acc < max_rec:
            if not dense_ready:
                _dense(y, y_new, h, K, Fd, force, sign, beta, tmp)
                dense_ready = True
            rec_t[n_acc, 0] = t
            rec_t[n_acc, 1] = h
            rec_y[n_acc, :] = y
            rec_F[n_acc, :, :] = Fd
        n_acc += 1
        if first >= 0:
            rk.dense_state(Fd, y, x_first, s_end)
            return first, t + x_first * h, n_acc

        t = t_new
        y[:] = y_new
        K[0, :] = K[rk.N_STAGES, :]
        g_old[:] = g_new
        h_abs *= factor
        rejected = False
    s_end[:] = y
    return PHASE_TOO_MANY_STEPS, t, n_acc


@njit(cache=True)
def _dense(y, y_new, h, K, Fd, force, sign, beta, tmp):
    """Evaluate the three dense-output stages and the interpolant coefficients."""
    for s in range(rk.N_STAGES + 1, rk.N_STAGES_EXTENDED):
        rk.stage_state(y, h, K, s, tmp)
        stance_rhs(tmp, force, sign, beta, K[s])
    rk.dense_coefficients(y, y_new, h, K, Fd)
