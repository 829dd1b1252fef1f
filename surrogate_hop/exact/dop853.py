"""DOP853 building blocks as numba kernels: stages, error norm, step control,
dense output and event roots.

numba cannot cache a kernel that receives another jitted function as an
argument, so the integrator is split in two: the pieces here are written in
terms of stage values ``K`` (the right-hand side evaluated at each stage) and
know nothing of the ODE, and the driver loop that evaluates the right-hand
side lives beside the equations it integrates (``stance.py``). The algorithm
is Hairer's DOP853 as described in Hairer, Norsett & Wanner, "Solving
Ordinary Differential Equations I", Sec. II.4 (step size control) and II.10
(the 8(5,3) pair and its dense output); the step-size rules follow the
Fortran code and scipy's port so that both take the same steps.

Shapes: ``n`` is the number of states; ``K`` has shape (16, n), rows 0-11 the
stages of a step, row 12 f(t + h, y_new), rows 13-15 the dense-output stages;
``F`` has shape (7, n), the coefficients of the dense output polynomial.
"""
import numpy as np
from numba import njit

from . import dop853_coefficients as tab

A = np.ascontiguousarray(tab.A)
B = np.ascontiguousarray(tab.B)
C = np.ascontiguousarray(tab.C)
E3 = np.ascontiguousarray(tab.E3)
E5 = np.ascontiguousarray(tab.E5)
D = np.ascontiguousarray(tab.D)
N_STAGES = tab.N_STAGES
N_STAGES_EXTENDED = tab.N_STAGES_EXTENDED
INTERPOLATOR_POWER = tab.INTERPOLATOR_POWER

SAFETY = 0.9        # fraction of the optimal step actually taken
MIN_FACTOR = 0.2    # largest shrink of the step after a rejection
MAX_FACTOR = 10.0   # largest growth of the step after an acceptance
ERROR_EXPONENT = -1.0 / (tab.ERROR_ESTIMATOR_ORDER + 1)
EPS = np.finfo(np.float64).eps
ROOT_XTOL = 4.0 * EPS   # relative tolerance of event times (as scipy's brentq)
ROOT_MAXITER = 100


@njit(cache=True)
def stage_state(y, h, K, s, out):
    """Write the state at which stage ``s`` is evaluated:
    ``out = y + h * sum_{j<s} A[s, j] K[j]``."""
    n = y.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(s):
            acc += A[s, j] * K[j, i]
        out[i] = y[i] + h * acc


@njit(cache=True)
def propagate(y, h, K, out):
    """The 8th-order solution ``out = y + h * sum_j B[j] K[j]``."""
    n = y.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(N_STAGES):
            acc += B[j] * K[j, i]
        out[i] = y[i] + h * acc


@njit(cache=True)
def error_norm(y, y_new, h, K, rtol, atol):
    """Hairer's blended 5th/3rd-order error estimate, scaled RMS norm.

    err = |h| * ||e5||^2 / sqrt((||e5||^2 + 0.01 ||e3||^2) n), with each
    component divided by atol + rtol * max(|y|, |y_new|). A step is accepted
    when err < 1.
    """
    n = y.shape[0]
    e5 = 0.0
    e3 = 0.0
    for i in range(n):
        scale = atol + rtol * max(abs(y[i]), abs(y_new[i]))
        a5 = 0.0
        a3 = 0.0
        for j in range(N_STAGES + 1):
            a5 += E5[j] * K[j, i]
            a3 += E3[j] * K[j, i]
        a5 /= scale
        a3 /= scale
        e5 += a5 * a5
        e3 += a3 * a3
    if e5 == 0.0 and e3 == 0.0:
        return 0.0
    return abs(h) * e5 / np.sqrt((e5 + 0.01 * e3) * n)


@njit(cache=True)
def step_factor(err, rejected_before):
    """Factor by which to scale the step size after an error estimate.

    Grows by at most MAX_FACTOR after an accepted step, and does not grow at
    all right after a rejection (Hairer's rule against oscillating steps).
    """
    if err < 1.0:
        if err == 0.0:
            factor = MAX_FACTOR
        else:
            factor = min(MAX_FACTOR, SAFETY * err ** ERROR_EXPONENT)
        if rejected_before:
            factor = min(1.0, factor)
        return factor
    return max(MIN_FACTOR, SAFETY * err ** ERROR_EXPONENT)


@njit(cache=True)
def rms_scaled(v, scale):
    n = v.shape[0]
    acc = 0.0
    for i in range(n):
        r = v[i] / scale[i]
        acc += r * r
    return np.sqrt(acc / n)


@njit(cache=True)
def initial_step_guess(y0, f0, rtol, atol, t_span, scale, y1):
    """First half of Hairer's initial step selection (II.4): returns h0 and
    writes the Euler probe ``y1 = y0 + h0 f0`` at which the caller evaluates
    f1 for :func:`initial_step_finish`."""
    n = y0.shape[0]
    for i in range(n):
        scale[i] = atol + abs(y0[i]) * rtol
    d0 = rms_scaled(y0, scale)
    d1 = rms_scaled(f0, scale)
    if d0 < 1e-5 or d1 < 1e-5:
        h0 = 1e-6
    else:
        h0 = 0.01 * d0 / d1
    h0 = min(h0, t_span)
    for i in range(n):
        y1[i] = y0[i] + h0 * f0[i]
    return h0


@njit(cache=True)
def initial_step_finish(h0, f0, f1, scale, t_span):
    """Second half of the initial step selection, from f1 = f(t0 + h0, y1)."""
    if not h0 > 0.0:
        # the probe step underflowed (rates beyond the tolerances' scale):
        # no step can be taken, which the caller reports as a step underflow;
        # dividing by h0 below would raise inside the compiled kernel
        return 0.0
    n = f0.shape[0]
    acc = 0.0
    for i in range(n):
        r = (f1[i] - f0[i]) / scale[i]
        acc += r * r
    d2 = np.sqrt(acc / n) / h0
    d1 = rms_scaled(f0, scale)
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1.0 / (tab.ERROR_ESTIMATOR_ORDER + 1))
    return min(100.0 * h0, h1, t_span)


@njit(cache=True)
def dense_coefficients(y_old, y_new, h, K, F):
    """Coefficients of the 7th-order dense output of the last step.

    Needs K rows 0-15 (rows 13-15 are the dense-output stages, evaluated by the
    caller with :func:`stage_state`, and row 12 is f(t + h, y_new)).
    """
    n = y_old.shape[0]
    for i in range(n):
        dy = y_new[i] - y_old[i]
        F[0, i] = dy
        F[1, i] = h * K[0, i] - dy
        F[2, i] = 2.0 * dy - h * (K[N_STAGES, i] + K[0, i])
        for k in range(INTERPOLATOR_POWER - 3):
            acc = 0.0
            for j in range(N_STAGES_EXTENDED):
                acc += D[k, j] * K[j, i]
            F[3 + k, i] = h * acc


@njit(cache=True)
def dense_component(F, y_old, x, i):
    """Component ``i`` of the dense output at fraction ``x`` in [0, 1] of the step.

    Horner-like evaluation of the DOP853 interpolant, which alternates the
    factors x and (1 - x).
    """
    acc = 0.0
    for k in range(INTERPOLATOR_POWER - 1, -1, -1):
        acc += F[k, i]
        if (INTERPOLATOR_POWER - 1 - k) % 2 == 0:
            acc *= x
        else:
            acc *= 1.0 - x
    return y_old[i] + acc


@njit(cache=True)
def dense_state(F, y_old, x, out):
    """The whole dense-output state at fraction ``x`` of the step."""
    for i in range(y_old.shape[0]):
        out[i] = dense_component(F, y_old, x, i)


@njit(cache=True)
def crossed(g_old, g_new, direction):
    """True when an event function changes sign between two accepted steps in
    the requested direction (+1 rising, -1 falling, 0 either)."""
    up = g_old <= 0.0 and g_new >= 0.0 and g_old != g_new
    down = g_old >= 0.0 and g_new <= 0.0 and g_old != g_new
    if direction > 0:
        return up
    if direction < 0:
        return down
    return up or down
