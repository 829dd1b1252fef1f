"""The exact step-to-step map of the hopper (numba DOP853, events, blocks).

Python API over the kernels of ``stepmap.py``: these wrappers validate and
convert input, allocate outputs, and call the compiled kernels.

>>> import numpy as np
>>> from surrogate_hop import exact
>>> Q = np.array([[1.1, 1.2, np.radians(15), 1.0, 1.0]])  # xd, y_rel, theta, Pb, Pt
>>> Y, status = exact.step_flat_batch(Q)                  # dx, xd_next, y_rel_next, E
"""
from dataclasses import dataclass, field

import numpy as np

from .. import checks
from ..errors import SurrogateHopError
from . import stance as _st
from . import stepmap as _sm
from .status import (ATOL_RANGE, BETA, BETA_RANGE, INPUT_LIMIT, LEG_FLOOR, OK, RTOL_RANGE,
                     STATUS, STATUS_CODE, STANCE_TIME_MAX)

__all__ = ["STATUS", "STATUS_CODE", "OK", "BETA", "LEG_FLOOR", "STANCE_TIME_MAX",
           "INPUT_LIMIT", "BETA_RANGE", "RTOL_RANGE", "ATOL_RANGE",
           "INPUT_COLUMNS", "OUTPUT_COLUMNS", "step_flat_batch", "step",
           "StepResult", "step_trajectory", "check_parameters", "as_input_rows"]

INPUT_COLUMNS = ("xd", "y_rel", "theta", "Pb", "Pt")
OUTPUT_COLUMNS = ("dx", "xd_next", "y_rel_next", "E")
FULL_COLUMNS = ("dx", "xd_next", "y_rel_next", "E", "E_spring", "E_Pb", "E_Pt",
                "l_min", "t_touchdown", "t_compression", "t_restitution",
                "foothold_offset", "q_takeoff", "xd_takeoff", "yd_takeoff",
                "n_steps")
RTOL = ATOL = 1e-12   # the paper's integrator tolerances


def check_parameters(beta, rtol, atol):
    """The map's leg gain and DOP853 tolerances as floats, each checked
    against its range (``BETA_RANGE``, ``RTOL_RANGE``, ``ATOL_RANGE``);
    SurrogateHopError naming the value and its range otherwise. The command
    line's ``--beta``, ``--rtol`` and ``--atol`` are checked here too."""
    key = (type(beta), beta, type(rtol), rtol, type(atol), atol)
    try:
        return _CHECKED_PARAMETERS[key]     # exact.step sits in the planner's loop
    except (KeyError, TypeError):
        pass
    checked = (checks.real_number(beta, "beta", *BETA_RANGE, hint="the leg gain k l0 / (m g)"),
               checks.real_number(rtol, "rtol", *RTOL_RANGE,
                                  hint="DOP853's relative tolerance (default 1e-12)"),
               checks.real_number(atol, "atol", *ATOL_RANGE,
                                  hint="DOP853's absolute tolerance (default 1e-12)"))
    if len(_CHECKED_PARAMETERS) < 64:
        _CHECKED_PARAMETERS[key] = checked
    return checked


_CHECKED_PARAMETERS = {}    # parameter triples already checked (valid ones only)


def as_input_rows(Q, name="Q"):
    """Validate and convert input rows: a C-contiguous float64 array (n, 5)
    with columns INPUT_COLUMNS (a single row of 5 is accepted).

    Real numbers only: complex, boolean, string and object entries are
    refused (SurrogateHopError), not converted. Non-finite entries are
    accepted: such a row is a ``bad_input`` step, not an error.
    """
    Q = checks.real_array(Q, name, hint=f"columns {INPUT_COLUMNS}")
    if Q.ndim == 1 and Q.shape[0] == 5:
        Q = Q[None, :]
    if Q.ndim != 2 or Q.shape[1] != 5:
        raise SurrogateHopError(f"{name} must have shape (n, 5) with columns {INPUT_COLUMNS}, "
                                f"got shape {Q.shape}")
    return Q


def _run_rows(kernel, Q, beta, rtol, atol, out, status):
    """Run a row kernel so that every row ends with a status and, if failed, NaN.

    ``out`` and ``status`` come in filled with NaN and NOT_RUN. A compiled
    kernel that raises (numba raises ZeroDivisionError where Python would)
    stops its thread's rows, and a parallel kernel may not even report it:
    whatever rows are still NOT_RUN afterwards are run again one by one, and
    a row that raises on its own is an integrator failure with NaN outputs.
    """
    try:
        kernel(Q, beta, rtol, atol, out, status)
    except Exception:       # noqa: BLE001 - any failure of the compiled code; see below
        pass
    for i in np.flatnonzero(status == NOT_RUN):
        row_out = np.full((1, _sm.N_OUT), np.nan)
        row_status = np.full(1, NOT_RUN, dtype=np.int64)
        try:
            _sm.flat_step_serial_kernel(Q[i:i + 1], beta, rtol, atol, row_out, row_status)
        except Exception:   # noqa: BLE001
            row_status[0] = NOT_RUN
        if row_status[0] == NOT_RUN:
            out[i] = np.nan
            status[i] = STATUS_CODE["integrator_failure"]
        else:
            out[i] = row_out[0]
            status[i] = row_status[0]


NOT_RUN = -1    # status of a row before its kernel wrote it


def step_flat_batch(Q, beta=BETA, rtol=RTOL, atol=ATOL, *, full=False, parallel=True):
    """Flat-contact step map over many inputs, in parallel over rows.

    Parameters
    ----------
    Q : array_like, shape (n, 5)
        Columns (xd, y_rel, theta, Pb, Pt): apex speed, apex height above the
        contact height, leg angle [rad], braking and thrust force.
    beta, rtol, atol : float
        Leg gain and DOP853 tolerances.
    full : bool
        Return all FULL_COLUMNS (energy parts, l_min, phase times, ...)
        instead of the four map outputs.
    parallel : bool
        Run over rows with numba's prange (all cores); False runs one thread.

    Returns
    -------
    Y : ndarray, shape (n, 4) or (n, 16) with ``full``
        Columns (dx, xd_next, y_rel_next, E): apex-to-apex distance, next
        apex speed, next apex height above the same contact height, actuator
        work. NaN where the step failed. With ``full`` the stance columns
        (E_spring ... n_steps) are also given for steps that took off but
        failed in flight (no_apex, fell_backward).
    status : ndarray of int64, shape (n,)
        0 = ok, else a code of ``STATUS``. A row with a non-finite entry
        or one beyond ``INPUT_LIMIT`` in size is ``bad_input``; a row the
        integrator cannot compute is ``integrator_failure``; both have NaN
        outputs.

    Raises
    ------
    SurrogateHopError
        Q is not an (n, 5) array of real numbers, or beta, rtol or atol is
        outside its range (``BETA_RANGE``, ``RTOL_RANGE``, ``ATOL_RANGE``).
    """
    beta, rtol, atol = check_parameters(beta, rtol, atol)
    full = checks.flag(full, "full")
    parallel = checks.flag(parallel, "parallel")
    Q = as_input_rows(Q)
    # Filled, not empty: no row can come back with memory the kernel never wrote.
    out = np.full((Q.shape[0], _sm.N_OUT), np.nan)
    status = np.full(Q.shape[0], NOT_RUN, dtype=np.int64)
    kernel = _sm.flat_step_batch_kernel if parallel else _sm.flat_step_serial_kernel
    _run_rows(kernel, Q, beta, rtol, atol, out, status)
    return (out if full else out[:, :4].copy()), status


@dataclass(frozen=True)
class StepResult:
    """One step on real block terrain, exact-map values.

    ``next_apex`` and all float fields are NaN unless ``success``.
    """
    status: int
    apex: np.ndarray                  # (x, xd, y) before the step
    control: np.ndarray               # (theta [rad], Pb, Pt)
    next_apex: np.ndarray             # (x, xd, y) after the step
    foothold: np.ndarray              # (x_c, h_c)
    energy: float                     # actuator work E of the step
    energy_parts: np.ndarray          # (E_spring, E_Pb, E_Pt)
    l_min: float                      # peak compression is 1 - l_min
    t_touchdown: float                # apex to touchdown
    t_stance: float                   # touchdown to takeoff
    q_takeoff: float                  # leg angle at takeoff [rad]
    extra: dict = field(default_factory=dict, repr=False)

    @property
    def success(self):
        return self.status == OK

    @property
    def status_name(self):
        return STATUS[self.status]


def _blocks_of(terr):
    """The blocks of a Terrain, or an (m, 3) array of blocks checked: finite
    real numbers, 1 to ``terrain.BLOCKS_MAX`` rows, each of positive length,
    sorted and not overlapping, within the terrain module's size limits.
    (Unlike a Terrain, an array may start at x < 0 and is not merged.)"""
    from ..terrain import Terrain

    if type(terr) is Terrain or isinstance(terr, Terrain):
        return terr.blocks
    from .. import terrain as _terrain
    b = checks.real_array(getattr(terr, "blocks", terr), "terrain blocks", shape=(None, 3),
                          finite=True, hint="a Terrain or rows [x_left, x_right, height]")
    if not 1 <= b.shape[0] <= _terrain.BLOCKS_MAX:
        raise SurrogateHopError(f"terrain blocks: need 1 to {_terrain.BLOCKS_MAX} rows "
                                f"[x_left, x_right, height], got {b.shape[0]}")
    if np.any(np.abs(b[:, :2]) > _terrain.LENGTH_MAX) or np.any(
            np.abs(b[:, 2]) > _terrain.HEIGHT_MAX):
        raise SurrogateHopError(f"terrain blocks must lie within |x| <= "
                                f"{_terrain.LENGTH_MAX:g} and |height| <= "
                                f"{_terrain.HEIGHT_MAX:g} (leg lengths)")
    if np.any(b[:, 1] <= b[:, 0]) or np.any(b[1:, 0] < b[:-1, 1]):
        raise SurrogateHopError("terrain blocks must each have x_left < x_right and be "
                                "sorted by x without overlapping")
    return b


def _as_vector(v, n, name):
    a = checks.real_array(v, name)
    if a.size != n:
        raise SurrogateHopError(f"{name} must have {n} entries, got shape {a.shape}")
    return a.reshape(n)


def step(z, u, terr, beta=BETA, rtol=RTOL, atol=ATOL):
    """One exact step from apex ``z`` with controls ``u`` on block terrain.

    Parameters
    ----------
    z : array_like, shape (3,)
        Apex (x, xd, y), absolute coordinates.
    u : array_like, shape (3,)
        Controls (theta [rad], Pb, Pt).
    terr : Terrain or ndarray, shape (m, 3)
        The blocks themselves (not the planner's smoothed view).

    Returns
    -------
    StepResult
    """
    beta, rtol, atol = check_parameters(beta, rtol, atol)
    z = _as_vector(z, 3, "apex z = (x, xd, y)")
    u = _as_vector(u, 3, "control u = (theta, Pb, Pt)")
    blocks = _blocks_of(terr)
    nan3 = np.full(3, np.nan)
    fail = dict(apex=z, control=u, next_apex=nan3, energy=np.nan,
                energy_parts=nan3, l_min=np.nan, t_touchdown=np.nan,
                t_stance=np.nan, q_takeoff=np.nan)
    # NaN fails the comparison: non-finite is out of range too
    if not all(abs(v) <= INPUT_LIMIT for v in (*z.tolist(), *u.tolist())) or z[1] <= 0:
        return StepResult(status=STATUS_CODE["bad_input"], foothold=np.full(2, np.nan), **fail)
    status, x_c, h_c = _sm.touchdown_on_blocks(z[0], z[1], z[2], u[0], blocks)
    if status != OK:
        return StepResult(status=int(status), foothold=np.full(2, np.nan), **fail)
    out = np.full(_sm.N_OUT, np.nan)
    try:
        status = int(_sm.flat_step_row(np.array([z[1], z[2] - h_c, u[0], u[1], u[2]]),
                                       beta, rtol, atol, out))
    except Exception:       # noqa: BLE001 - a row the compiled code cannot compute
        status = STATUS_CODE["integrator_failure"]
    if status != OK:
        return StepResult(status=int(status), foothold=np.array([x_c, h_c]), **fail)
    return StepResult(
        status=OK, apex=z, control=u,
        next_apex=np.array([z[0] + out[_sm.DX], out[_sm.XD_NEXT], h_c + out[_sm.Y_REL_NEXT]]),
        foothold=np.array([x_c, h_c]), energy=float(out[_sm.ENERGY]),
        energy_parts=out[[_sm.E_SPRING, _sm.E_PB, _sm.E_PT]].copy(),
        l_min=float(out[_sm.L_MIN]), t_touchdown=float(out[_sm.T_TOUCHDOWN]),
        t_stance=float(out[_sm.T_COMPRESSION] + out[_sm.T_RESTITUTION]),
        q_takeoff=float(out[_sm.Q_TAKEOFF]),
        extra={name: float(out[i]) for i, name in enumerate(FULL_COLUMNS)})


def step_trajectory(z, u, terr, beta=BETA, rtol=RTOL, atol=ATOL, points_per_phase=60):
    """Dense time history of one successful step, for figures.

    Returns
    -------
    dict of ndarray
        ``t``, hip ``x`` and ``y``, leg length ``l``, leg angle ``q``, and
        ``phase`` (0 descent, 1 compression, 2 restitution, 3 ascent), each of
        shape (k,), plus ``foothold`` (x_c, h_c) and the StepResult ``result``.
    """
    res = step(z, u, terr, beta, rtol, atol)
    if not res.success:
        raise SurrogateHopError(f"the step fails on the exact map ({res.status_name}); "
                                "nothing to draw")
    x0, xd0, y0 = res.apex
    theta, Pb, Pt = res.control
    x_c, h_c = res.foothold
    t_td = res.t_touchdown
    m = 2000
    recs = [(np.full((m, 2), np.inf), np.empty((m, _st.N_STATE)), np.empty((m, 7, _st.N_STATE)))
            for _ in range(2)]
    out = np.empty(_sm.N_OUT)
    _sm.flat_step(xd0, y0 - h_c, theta, Pb, Pt, float(beta), float(rtol), float(atol), out,
                  *recs[0], *recs[1])
    from .dop853 import dense_state

    t_parts, x_parts, y_parts, l_parts, q_parts, ph_parts = [], [], [], [], [], []
    td = np.linspace(0.0, t_td, points_per_phase)
    t_parts.append(td); x_parts.append(x0 + xd0 * td); y_parts.append(y0 - 0.5 * td ** 2)
    l_parts.append(np.ones_like(td)); q_parts.append(np.full_like(td, theta))
    ph_parts.append(np.zeros(td.shape, dtype=int))
    t_start = t_td
    durations = (out[_sm.T_COMPRESSION], out[_sm.T_RESTITUTION])
    for phase, ((rt, ry, rF), dur) in enumerate(zip(recs, durations), start=1):
        ts = np.linspace(0.0, dur, points_per_phase)
        n_rec = int(np.isfinite(rt[:, 0]).sum())  # steps the kernel recorded
        s = np.empty(_st.N_STATE)
        ls, qs = np.empty_like(ts), np.empty_like(ts)
        for j, tt in enumerate(ts):
            k = min(max(int(np.searchsorted(rt[:n_rec, 0], tt, side="right")) - 1, 0), n_rec - 1)
            xfrac = (tt - rt[k, 0]) / rt[k, 1]
            dense_state(rF[k], ry[k], min(max(xfrac, 0.0), 1.0), s)
            ls[j], qs[j] = s[_st.L], s[_st.Q]
        t_parts.append(t_start + ts); l_parts.append(ls); q_parts.append(qs)
        x_parts.append(x_c - ls * np.sin(qs)); y_parts.append(h_c + ls * np.cos(qs))
        ph_parts.append(np.full(ts.shape, phase))
        t_start += dur
    yd_to = out[_sm.YD_TAKEOFF]
    ta = np.linspace(0.0, yd_to, points_per_phase)
    q_to = out[_sm.Q_TAKEOFF]
    t_parts.append(t_start + ta)
    x_parts.append(x_c - np.sin(q_to) + out[_sm.XD_TAKEOFF] * ta)
    y_parts.append(h_c + np.cos(q_to) + yd_to * ta - 0.5 * ta ** 2)
    l_parts.append(np.ones_like(ta)); q_parts.append(np.full_like(ta, q_to))
    ph_parts.append(np.full(ta.shape, 3))
    return dict(t=np.concatenate(t_parts), x=np.concatenate(x_parts),
                y=np.concatenate(y_parts), l=np.concatenate(l_parts),
                q=np.concatenate(q_parts), phase=np.concatenate(ph_parts),
                foothold=res.foothold, result=res)
