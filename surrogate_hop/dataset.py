"""Sampling designs over the flat-contact step map and the HDF5 writer/reader.

The exact map (``exact.step_flat_batch``) takes rows (xd, y_rel, theta, Pb,
Pt). The design is laid out in *sampling coordinates* (xd, v_td, theta, Pb,
Pt) instead, where

    v_td = sqrt(2 (y_rel - cos theta))

is the vertical speed at touchdown (docs/model.md, section 3). The map has a
square-root corner in y_rel at y_rel = cos theta; in v_td it is smooth, and
the surrogates are polynomials in v_td, so the design is uniform in v_td. The
stored input column is y_rel = cos theta + v_td^2 / 2, the map's own input.

Only the apex height *relative to the contact height* is sampled: the flat map
is invariant under a vertical shift of apex and ground together (tested in
``tests/test_dataset.py``), so one flat map serves every block height.

File layout (format "surrogate-hop-dataset", version 2)::

    /inputs      (n, 5) float64   xd, y_rel, theta [rad], Pb, Pt
    /outputs     (n, 4) float64   dx, xd_next, y_rel_next, E   (NaN: failed step)
    /status      (n,)   int8      exact.STATUS code; -1 = not computed yet
    /stance      (n, 6) float64   q_takeoff, xd_takeoff, yd_takeoff, l_min,
                                  t_compression, t_restitution (NaN unless the
                                  leg took off)
    /chunk_done  (n_chunks,) bool chunk k holds rows [k c, (k+1) c), c = chunk_size

The four row arrays are chunked by c rows, each chunk with a fletcher32
checksum, and allocated in full when the file is created (version 1, still
read and resumed, had gzip-compressed chunks allocated as written). Root
attributes hold everything needed to reproduce or resume the file (beta,
tolerances, box, sampler, seed, versions, column names, ``complete``).

Crash safety: the file is created whole (all its space, filled with NaN and
status -1) under a temporary name and renamed into place, so a full disk is
found before any work and ``--force`` replaces an old file only by a
complete skeleton. A chunk's rows are then written, flushed, synced to disk
and read back before its ``chunk_done`` flag is set, flushed and synced, so
a killed run (even SIGKILL) or a failed write loses at most the chunk in
flight and the file never marks rows done that it does not hold;
``generate(..., resume=True)`` reads back the chunks marked done (a damaged
one is named and computed again) and recomputes exactly the missing ones;
any chunk of the design can be drawn on its own, so the resumed file equals
an uninterrupted one byte for byte. A writer holds an exclusive lock on the
sidecar file ``PATH.lock`` from before it opens, creates or replaces the
file, so a second writer (``--force`` included) is refused and changes
nothing; HDF5 file locking stays on too (it stops a reader and a writer).
The kernel drops the locks of a dead process, so a killed file needs no
clean-up. To peek at a file while it is being written, open it with
``h5py.File(path, "r", locking=False)``.

>>> from surrogate_hop import dataset
>>> info = dataset.generate("ds.h5", n=20_000)          # doctest: +SKIP
>>> ds = dataset.load("ds.h5")                          # doctest: +SKIP
>>> ds.inputs.shape, ds.outputs.shape                   # doctest: +SKIP
((20000, 5), (20000, 4))
"""
import contextlib
import errno
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from . import checks, exact, files
from .errors import SurrogateHopError

__all__ = ["Box", "DEFAULT_BOX", "parse_box", "design", "generate", "compute_chunk",
           "DatasetInfo",
           "load", "Dataset", "read_attrs", "SAMPLERS", "SAMPLING_COORDINATES",
           "INPUT_COLUMNS", "OUTPUT_COLUMNS", "STANCE_COLUMNS", "FORMAT",
           "FORMAT_VERSION", "NOT_COMPUTED"]

FORMAT = "surrogate-hop-dataset"   # root attribute that marks our files
FORMAT_VERSION = 2                 # bump on any change of layout or meaning:
# 1: gzip-compressed chunks, allocated as they are written;
# 2: uncompressed chunks with fletcher32 checksums, all allocated when the
#    file is created (a full disk is found before any work, and a chunk is
#    rewritten in place). Files of version 1 are still read and resumed.
READ_FORMAT_VERSIONS = (1, 2)

SAMPLING_COORDINATES = ("xd", "v_td", "theta", "Pb", "Pt")
INPUT_COLUMNS = exact.INPUT_COLUMNS      # (xd, y_rel, theta, Pb, Pt)
OUTPUT_COLUMNS = exact.OUTPUT_COLUMNS    # (dx, xd_next, y_rel_next, E)
# Stance columns kept beside the map outputs: the takeoff state and the phase
# times let a surrogate model the stance alone and keep the flights exact,
# and they exist (unlike the outputs) for steps that fail only in flight.
STANCE_COLUMNS = ("q_takeoff", "xd_takeoff", "yd_takeoff", "l_min",
                  "t_compression", "t_restitution")
_STANCE_INDEX = [exact.FULL_COLUMNS.index(c) for c in STANCE_COLUMNS]
_OUTPUT_INDEX = [exact.FULL_COLUMNS.index(c) for c in OUTPUT_COLUMNS]

SAMPLERS = ("sobol", "lhs")
NOT_COMPUTED = -1          # status fill value: the row's chunk is not done yet
SOBOL_MAX_POINTS = 2 ** 30  # scipy's Sobol engine with its default 30 bits
N_MAX = 100_000_000        # most rows of a dataset: a 12 GB file, hours on 2 cores
LHS_MAX_POINTS = 10_000_000  # a Latin hypercube is drawn whole: 400 MB at this n
# HDF5 caps a chunk at 4 GiB; far below that a huge chunk already defeats
# the point of chunks (progress, and the work lost to an interrupt).
MAX_CHUNK_SIZE = 2 ** 24
CHECKSUM = dict(fletcher32=True)
# A checksum per chunk and no compression (format 2): a corrupt chunk is
# found on reading and named, and with a fixed chunk size all space is
# allocated at creation. Compression saved ~20 % (gzip barely shrinks random
# doubles) at the price of allocating as the chunks come, where a full disk
# shows up mid-run.

# The row arrays: columns (None: a vector), dtype, fill value.
_ROW_LAYOUT = {"inputs": (5, np.float64, np.nan), "outputs": (4, np.float64, np.nan),
               "status": (None, np.int8, -1), "stance": (6, np.float64, np.nan)}
_ROW_ARRAYS = tuple(_ROW_LAYOUT)

# Attributes that must match for --resume to append to a file.
_RESUME_KEYS = ("n", "seed", "sampler", "chunk_size", "beta", "rtol", "atol", "box")


# ---------------------------------------------------------------------------
# The input box
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Box:
    """Axis-aligned box in sampling coordinates (xd, v_td, theta, Pb, Pt).

    Parameters
    ----------
    low, high : array_like, shape (5,)
        Lower and upper ends per coordinate; theta in radians. Stored as
        read-only float64 arrays.
    """
    low: np.ndarray
    high: np.ndarray
    names = SAMPLING_COORDINATES

    def __post_init__(self):
        low = checks.real_array(self.low, "the box's lower ends").reshape(-1).copy()
        high = checks.real_array(self.high, "the box's upper ends").reshape(-1).copy()
        if low.shape != (5,) or high.shape != (5,):
            raise SurrogateHopError(
                f"a box needs 5 lower and 5 upper ends {self.names}, got "
                f"{low.size} and {high.size}")
        for i, name in enumerate(self.names):
            lo, hi = low[i], high[i]
            shown = _bounds_text(name, lo, hi)
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise SurrogateHopError(f"box {shown}: the ends must be finite numbers")
            if not lo < hi:
                raise SurrogateHopError(f"box {shown}: the lower end must be below the upper end")
        if low[0] <= 0:
            raise SurrogateHopError(f"box {_bounds_text('xd', low[0], high[0])}: the apex "
                                    "speed must be positive (the hopper moves forward)")
        if low[1] < 0:
            raise SurrogateHopError(f"box {_bounds_text('v_td', low[1], high[1])}: the "
                                    "touchdown speed v_td must be >= 0")
        if low[2] < 0 or high[2] >= 0.5 * np.pi:
            raise SurrogateHopError(f"box {_bounds_text('theta', low[2], high[2])}: the leg "
                                    "angle must lie in 0 <= theta_deg < 90")
        for i in (3, 4):
            if low[i] < 0:
                raise SurrogateHopError(f"box {_bounds_text(self.names[i], low[i], high[i])}: "
                                        "forces must be >= 0")
        low.flags.writeable = False
        high.flags.writeable = False
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    def __eq__(self, other):
        if not isinstance(other, Box):
            return NotImplemented
        return bool(np.array_equal(self.low, other.low) and np.array_equal(self.high, other.high))

    def __hash__(self):
        return hash((self.low.tobytes(), self.high.tobytes()))

    def __repr__(self):
        return f"Box({self.to_text()!r})"

    @property
    def width(self):
        """ndarray, shape (5,): high - low."""
        return self.high - self.low

    def to_text(self):
        """The box as ``parse_box`` reads it (theta in degrees)."""
        return ",".join(_bounds_text(name, lo, hi)
                        for name, lo, hi in zip(self.names, self.low, self.high))

    def to_inputs(self, U):
        """Map unit-cube samples to exact-map input rows.

        Parameters
        ----------
        U : array_like, shape (n, 5)
            Points of [0, 1)^5, columns in the order of ``names``.

        Returns
        -------
        Q : ndarray, shape (n, 5)
            (xd, y_rel, theta, Pb, Pt) with y_rel = cos(theta) + v_td^2 / 2.
        """
        U = _as_rows(U, "U")
        return sampling_to_inputs(self.low + U * self.width)

    def sampling_coordinates(self, Q):
        """Exact-map input rows -> sampling coordinates (inverse of the y_rel map).

        Parameters
        ----------
        Q : array_like, shape (n, 5)
            (xd, y_rel, theta, Pb, Pt).

        Returns
        -------
        S : ndarray, shape (n, 5)
            (xd, v_td, theta, Pb, Pt); v_td is NaN where y_rel < cos(theta).
        """
        return inputs_to_sampling(Q)

    def to_unit(self, Q):
        """Exact-map input rows -> coordinates scaled to the unit cube, shape (n, 5)."""
        return (inputs_to_sampling(Q) - self.low) / self.width

    def contains(self, Q, rtol=1e-12):
        """Whether each input row lies in the box (up to ``rtol`` of the widths).

        Returns
        -------
        ndarray of bool, shape (n,)
        """
        S = inputs_to_sampling(Q)
        slack = rtol * self.width
        return np.all((S >= self.low - slack) & (S <= self.high + slack), axis=1)


def _bounds_text(name, lo, hi):
    """'name=lo:hi' with theta shown in degrees, as parse_box reads it."""
    if name == "theta":
        name, lo, hi = "theta_deg", math.degrees(lo), math.degrees(hi)
    return f"{name}={lo:.10g}:{hi:.10g}"


def sampling_to_inputs(S):
    """(xd, v_td, theta, Pb, Pt) -> (xd, y_rel, theta, Pb, Pt), shape (n, 5)."""
    Q = np.array(_as_rows(S, "S"), dtype=np.float64)
    Q[:, 1] = np.cos(Q[:, 2]) + 0.5 * Q[:, 1] ** 2
    return Q


def inputs_to_sampling(Q):
    """(xd, y_rel, theta, Pb, Pt) -> (xd, v_td, theta, Pb, Pt), shape (n, 5).

    The drop y_rel - cos(theta) is clipped at 0 only against rounding (a
    relative 1e-12 of y_rel); a clearly negative drop gives NaN.
    """
    S = np.array(_as_rows(Q, "Q"), dtype=np.float64)
    drop = S[:, 1] - np.cos(S[:, 2])
    rounding = drop < 0
    rounding &= drop > -1e-12 * np.maximum(np.abs(S[:, 1]), 1.0)
    drop[rounding] = 0.0
    with np.errstate(invalid="ignore"):
        S[:, 1] = np.sqrt(2.0 * drop)
    return S


def _as_rows(A, name):
    A = checks.real_array(A, name)
    if A.ndim == 1 and A.shape[0] == 5:
        A = A[None, :]
    if A.ndim != 2 or A.shape[1] != 5:
        raise SurrogateHopError(f"{name} must have shape (n, 5), got shape {A.shape}")
    return A


# Default sampled domain, one constant (the planner's operating range).
# - theta in [5, 30] deg, Pb and Pt in [0, 5]: the paper's control bounds,
#   which the planner enforces, so the surrogate never leaves them in theta/Pb/Pt.
# - xd in [0.5, 1.9]: around the start and final speed 1.1 with room for the
#   speed changes the planner uses on stones and stairs (short steps at low
#   speed, long ones over ditches at high speed).
# - v_td in [0.02, 1.1]: energy-optimal hops have a low apex close to cos
#   theta (v_td -> 0), so the box reaches down to it; 0 itself is a touchdown
#   with no vertical speed (degenerate descent), hence 0.02. The top covers an
#   apex 1.2 above a top stepping down a 0.25 stair at theta = 30 deg:
#   sqrt(2 (1.45 - cos 30deg)) = 1.08.
# The planner engineer checks this box against closed-loop apex states.
DEFAULT_BOX = Box(low=[0.5, 0.02, math.radians(5.0), 0.0, 0.0],
                  high=[1.9, 1.1, math.radians(30.0), 5.0, 5.0])

_BOX_KEYS = {"xd": 0, "v_td": 1, "theta_deg": 2, "Pb": 3, "Pt": 4}


def parse_box(text, base=None):
    """Parse a box like ``"xd=0.5:1.9,v_td=0.02:1.1,theta_deg=5:30,Pb=0:5,Pt=0:5"``.

    Parameters
    ----------
    text : str
        Comma-separated ``name=low:high``; names xd, v_td, theta_deg (leg
        angle in degrees), Pb, Pt. Any subset: the others keep ``base``.
    base : Box, optional
        The box to override (default ``DEFAULT_BOX``).

    Returns
    -------
    Box
    """
    base = DEFAULT_BOX if base is None else base
    low, high = base.low.copy(), base.high.copy()
    known = ", ".join(_BOX_KEYS)
    seen = set()
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise SurrogateHopError(f"empty box {text!r}: give name=low:high pairs for {known}")
    for part in parts:
        name, eq, bounds = (s.strip() for s in part.partition("="))
        if not eq:
            raise SurrogateHopError(f"box entry {part!r} is not name=low:high (names: {known})")
        if name == "theta":
            raise SurrogateHopError("give the leg angle in degrees as theta_deg=low:high "
                                    f"(box entry {part!r})")
        if name not in _BOX_KEYS:
            raise SurrogateHopError(f"unknown box coordinate {name!r}; use {known}")
        if name in seen:
            raise SurrogateHopError(f"box coordinate {name!r} is given twice")
        seen.add(name)
        lo_text, colon, hi_text = bounds.partition(":")
        try:
            if not colon:
                raise ValueError
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            raise SurrogateHopError(f"box entry {part!r}: expected two numbers as "
                                    f"{name}=low:high") from None
        if name == "theta_deg":
            lo, hi = math.radians(lo), math.radians(hi)
        i = _BOX_KEYS[name]
        low[i], high[i] = lo, hi
    return Box(low, high)


# ---------------------------------------------------------------------------
# Designs
# ---------------------------------------------------------------------------

def design(n, seed=0, sampler="sobol", *, start=0, stop=None):
    """Rows ``start:stop`` of an n-point space-filling design of [0, 1)^5.

    Any slice is computed without the rest (Sobol: ``fast_forward``; a Latin
    hypercube depends on n as a whole and is regenerated from the seed, which
    is cheap), so chunk k of a resumed run is bit-identical to the same
    chunk of an uninterrupted run.

    Parameters
    ----------
    n : int
        Points in the whole design.
    seed : int
        Seed of the scrambling (Sobol) or of the permutations (LHS).
    sampler : {"sobol", "lhs"}
        Scrambled Sobol sequence (the first n points; n need not be a power
        of 2) or Latin hypercube.
    start, stop : int
        Row range, 0 <= start <= stop <= n (default: all rows).

    Returns
    -------
    U : ndarray, shape (stop - start, 5)
    """
    from scipy.stats import qmc

    n = checks.whole_number(n, "n", 1, N_MAX)
    seed = _seed(seed)
    sampler = _sampler(sampler, n)
    stop = n if stop is None else checks.whole_number(stop, "stop")
    start = checks.whole_number(start, "start")
    if not 0 <= start <= stop <= n:
        raise SurrogateHopError(f"design rows {start}:{stop} are outside 0:{n}")
    if sampler == "lhs":
        return qmc.LatinHypercube(d=5, seed=seed).random(n)[start:stop]
    engine = qmc.Sobol(d=5, scramble=True, seed=seed)
    if start:
        engine.fast_forward(start)
    with warnings.catch_warnings():
        # Balance needs 2^m points from the start; the first n points of the
        # sequence are still a low-discrepancy set, which is all we need.
        warnings.filterwarnings("ignore", message=".*balance properties of Sobol",
                                category=UserWarning)
        return engine.random(stop - start)


# ---------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------

def compute_chunk(k, n, *, seed=0, sampler="sobol", box=None, beta=exact.BETA,
                  rtol=exact.RTOL, atol=exact.ATOL, chunk_size=8192, U=None,
                  parallel=True):
    """Chunk k of the dataset ``generate`` writes with these options: the
    unit of work of a dataset, for a cluster (``generate(..., workers=N)``)
    or a user's own Dask or Ray code.

    Any chunk is computed on its own and equals the same chunk of an
    in-process run byte for byte (the serial and the parallel kernel
    compute every row alike). Pure: it reads and writes no file.

    Parameters
    ----------
    k : int
        Chunk number, 0 <= k < ceil(n / chunk_size); rows k c .. min(n, (k+1) c) - 1.
    n, seed, sampler, box, beta, rtol, atol, chunk_size
        As for ``generate``.
    U : array_like, shape (rows, 5), optional
        The chunk's design rows, if the caller drew them (a Latin hypercube
        is drawn whole, once: pass ``design(n, seed, "lhs")[a:b]``); default
        drawn here (Sobol: from the seed alone; LHS: the whole design).
    parallel : bool
        Over all cores (numba prange) or on one thread (what a worker of a
        cluster should do).

    Returns
    -------
    dict
        ``chunk`` (k), ``rows`` ((a, b)), and the row arrays ``inputs``
        (b - a, 5), ``outputs`` (b - a, 4), ``status`` int8 (b - a,),
        ``stance`` (b - a, 6), as written to the file.
    """
    settings = _settings(n, seed, sampler, box, beta, rtol, atol, chunk_size)
    n, chunk_size = settings["n"], settings["chunk_size"]
    k = checks.whole_number(k, "chunk", 0, -(-n // chunk_size) - 1,
                            hint="the chunk number")
    a, b = _chunk_rows(k, n, chunk_size)
    if U is None:
        U = design(n, settings["seed"], settings["sampler"], start=a, stop=b) \
            if settings["sampler"] == "sobol" else design(n, settings["seed"], "lhs")[a:b]
    else:
        U = _as_rows(U, "U")
        if U.shape[0] != b - a:
            raise SurrogateHopError(f"chunk {k} has {b - a} rows, got U of {U.shape[0]}")
    Q = settings["box"].to_inputs(U)
    F, status = exact.step_flat_batch(Q, settings["beta"], settings["rtol"], settings["atol"],
                                      full=True, parallel=checks.flag(parallel, "parallel"))
    return {"chunk": k, "rows": (a, b), "inputs": Q, "outputs": F[:, _OUTPUT_INDEX],
            "status": status.astype(np.int8), "stance": F[:, _STANCE_INDEX]}


def _chunk_on_worker(task):
    """compute_chunk on one thread, for a cluster's worker: task is (k, kwargs)."""
    k, kwargs = task
    return compute_chunk(k, parallel=False, **kwargs)

@dataclass
class DatasetInfo:
    """What ``generate`` did.

    Attributes
    ----------
    path : str
    n : int
        Rows of the full design.
    n_done : int
        Rows computed so far (over all runs on the file).
    complete : bool
    status_counts : dict of str -> int
        Over the rows done, every name of ``exact.STATUS``.
    elapsed : float
        Wall time of this call [s].
    rows_per_second : float
        Rows computed by this call per second of computing (NaN if none).
    n_computed : int
        Rows computed by this call.
    settings : dict
        The options the file was written with (for the resume hint).
    repaired : list of (int, str)
        Chunks that were marked done but failed their check on ``resume``
        (checksum, status or inputs), and why; they were computed again.
    """
    path: str
    n: int
    n_done: int
    complete: bool
    status_counts: dict
    elapsed: float
    rows_per_second: float
    n_computed: int = 0
    settings: dict = field(default_factory=dict, repr=False)
    repaired: list = field(default_factory=list)

    @property
    def success_rate(self):
        """Fraction of the done rows whose step reached the next apex."""
        return self.status_counts.get("ok", 0) / self.n_done if self.n_done else float("nan")

    def summary(self):
        """A few human-readable lines."""
        state = "complete" if self.complete else "incomplete"
        lines = [f"{self.path}: {self.n_done} of {self.n} rows done ({state})"]
        if self.n_done:
            lines.append(f"  steps ok: {self.status_counts.get('ok', 0)} "
                         f"({100 * self.success_rate:.2f}%)")
            fails = [f"{name} {c}" for name, c in self.status_counts.items()
                     if name != "ok" and c]
            if fails:
                lines.append("  failed: " + ", ".join(fails))
        if self.repaired:
            lines.append(f"  recomputed {len(self.repaired)} damaged chunk"
                         f"{'s' * (len(self.repaired) > 1)}: "
                         + ", ".join(str(k) for k, _ in self.repaired))
        if self.n_computed:
            lines.append(f"  computed {self.n_computed} rows in {self.elapsed:.1f} s "
                         f"({self.rows_per_second:,.0f} rows/s)")
        elif self.complete:
            lines.append("  already complete: nothing to compute")
        if not self.complete:
            lines.append("  finish it with: " + _resume_command(self.path, self.settings))
        return "\n".join(lines)


def generate(path, n=200_000, *, seed=0, sampler="sobol", box=None, beta=exact.BETA,
             rtol=exact.RTOL, atol=exact.ATOL, chunk_size=8192, resume=False,
             force=False, progress=True, workers=None, scheduler=None, client=None,
             _task=None):
    """Sample the exact flat-contact step map into an HDF5 file, chunk by chunk.

    The file is created whole first (every chunk allocated, filled with NaN
    and status NOT_COMPUTED, the attributes written) in a temporary file
    that is then renamed onto ``path``, so a disk too small is found before
    any work and an existing file is replaced only by a complete skeleton.
    Each chunk of ``chunk_size`` design rows is then computed in parallel
    over the cores, written in place, flushed and synced to disk, read back
    and compared (every chunk carries a fletcher32 checksum), and only then
    marked in ``/chunk_done`` (flushed and synced again). So a crash, a kill
    or a failed write loses at most the chunk in flight, the file never
    marks rows done that it does not hold, and ``resume=True`` computes
    exactly the missing chunks, bit-identical to an uninterrupted run.

    ``resume=True`` first reads back every chunk marked done: one that fails
    its checksum, holds no computed status or differs from the design is
    named on stderr and computed again.

    A lock on the sidecar file ``PATH.lock`` is taken before the file is
    opened, created or replaced: a second writer (``force`` included) is
    refused and changes nothing.

    Ctrl-C and SIGTERM finish writing the chunk in flight, close the file and
    raise KeyboardInterrupt (a second signal raises at once; the file is still
    closed). The handlers are installed only during the call.

    Parameters
    ----------
    path : str or Path
        HDF5 file to write.
    n : int
        Rows of the design, 1 <= n <= N_MAX (LHS_MAX_POINTS for "lhs").
    seed : int
        Seed of the design, 0 <= seed <= 2**63 - 1.
    sampler : {"sobol", "lhs"}
        See ``design``.
    box : Box, optional
        Sampled box in sampling coordinates (default ``DEFAULT_BOX``).
    beta, rtol, atol : float
        Leg gain and DOP853 tolerances of the exact map, within
        ``exact.BETA_RANGE``, ``RTOL_RANGE``, ``ATOL_RANGE``.
    chunk_size : int
        Rows per work chunk and per HDF5 chunk, 1 .. MAX_CHUNK_SIZE.
    resume : bool
        Complete an existing file written with the same options (n, seed,
        sampler, box, beta, rtol, atol, chunk_size); a missing file is started.
    force : bool
        Overwrite an existing file.
    progress : bool
        Show a progress bar (rows/s) on stderr.
    workers : int, optional
        Compute the chunks on a local Dask cluster of this many
        single-threaded worker processes (``cluster.connect``), started
        once the file is open and stopped before returning.
    scheduler : str, optional
        Compute them on the running cluster of this scheduler address.
    client : distributed.Client, optional
        Compute them with this client (left open).

    On a cluster every chunk to do is a task (``compute_chunk``) and this
    process writes the results in chunk order as they come, exactly as an
    in-process run does: same file, same checks, same resume. A task that
    fails is named and the other chunks are still written; the call then
    raises SurrogateHopError with the resume command.

    Returns
    -------
    DatasetInfo

    Raises
    ------
    SurrogateHopError
        Bad options, an unwritable path, too little free space, an existing
        file without ``force`` or ``resume``, a file another process is
        writing, a file that cannot be resumed, or a failed write (the
        message says how many rows the file holds and how to resume it).
    KeyboardInterrupt
        On Ctrl-C or SIGTERM, after the finished chunks are safely recorded.
    """
    t_start = time.perf_counter()
    resume = checks.flag(resume, "resume")
    force = checks.flag(force, "force")
    progress = checks.flag(progress, "progress")
    settings = _settings(n, seed, sampler, box, beta, rtol, atol, chunk_size)
    n, chunk_size = settings["n"], settings["chunk_size"]
    box = settings["box"]
    if resume and force:
        raise SurrogateHopError("--resume and --force exclude each other: resume keeps "
                                "the file, force starts it over")
    path = _writable_path(path)
    shown = str(path)
    settings["path"] = shown
    if path.exists() and not (resume or force):
        raise SurrogateHopError(f"{shown} exists; use --force to overwrite it or "
                                "--resume to complete it")
    from . import cluster
    on_cluster = client is not None or workers is not None or scheduler is not None
    if client is None:
        workers, scheduler = cluster.check_options(workers, scheduler)
    if not on_cluster:
        # Loads the compiled kernel, so that the progress bar times the work only.
        exact.step_flat_batch(np.empty((0, 5)), settings["beta"], settings["rtol"],
                              settings["atol"], full=True)

    n_computed = 0
    t_compute = 0.0
    # The lock comes before anything opens, creates or replaces the file; the
    # signal guard spans opening to closing, so no signal can land between
    # the last write and the close.
    with files.OutputLock(path, "dataset"), _StopOnSignal() as stop:
        if resume and path.exists():
            f, repaired = _open_for_resume(path, settings)
        else:
            files.ensure_space(path, _file_bytes(n, chunk_size), "dataset")
            f, repaired = _create(path, settings), []
        bar = None
        k = None
        done = None
        try:
            with _writing():
                done = np.asarray(f["chunk_done"][:], dtype=bool)
                todo = np.flatnonzero(~done)
                if len(todo) and bool(f.attrs.get("complete", False)):
                    f.attrs["complete"] = False
                    _sync(f)
            if len(todo):
                from tqdm import tqdm

                # A Latin hypercube is one object of n points: draw it once.
                U_all = design(n, settings["seed"], "lhs") if settings["sampler"] == "lhs" else None
                bar = tqdm(total=n, initial=int(_row_mask(done, n, chunk_size).sum()),
                           unit="rows", unit_scale=True, desc="dataset", file=sys.stderr,
                           disable=not progress, dynamic_ncols=True, smoothing=0.1)
            failed = []
            with contextlib.ExitStack() as stack:
                if len(todo):
                    chunks = _chunks_in_process(todo, settings, U_all)
                    if on_cluster:
                        c = stack.enter_context(cluster.connect(workers, scheduler,
                                                                client=client))
                        if stop.requested:
                            raise KeyboardInterrupt
                        chunks = _chunks_on_cluster(c, todo, settings, U_all,
                                                    _task or _chunk_on_worker, stop)
                        stack.callback(chunks.close)   # cancels its tasks still pending
                    t0 = time.perf_counter()
                    for k, rows, error in chunks:
                        if error is not None:
                            failed.append((int(k), error))
                            bar.write(f"surrogate-hop dataset: {error}", file=sys.stderr)
                            continue
                        a, b = rows["rows"]
                        with _writing():
                            _write_chunk(f, a, b, rows)
                            _sync(f)
                            problem = _chunk_problem(f, a, b, rows)
                            if problem:
                                raise _WriteCheckFailed(problem)
                            # Marked only once the rows are on disk and read back: a
                            # kill or a failed write before this line leaves the chunk
                            # to be recomputed, never half-trusted.
                            _mark_done(f, k)
                            _sync(f)
                        done[k] = True
                        n_computed += b - a
                        bar.update(b - a)
                        if stop.requested:
                            raise KeyboardInterrupt
                    t_compute = time.perf_counter() - t0
            k = None
            with _writing():
                complete = bool(np.asarray(f["chunk_done"][:], dtype=bool).all())
                if complete != done.all():
                    raise _WriteCheckFailed("the chunk flags read back differ from the ones "
                                            "written")
                f.attrs["complete"] = complete
                _sync(f)
                rows_done = _row_mask(done, n, chunk_size)
                counts = _status_counts(f["status"][:], rows_done)
        except _WriteCheckFailed as exc:
            raise _write_failure(shown, settings, exc.args[0], k, done) from None
        finally:
            if bar is not None:
                bar.close()
            _close(f)
    if failed:
        raise _cluster_failure(shown, settings, failed, done)
    # A signal that came after the last chunk stops nothing: the work is done.
    return DatasetInfo(
        path=shown, n=n, n_done=int(rows_done.sum()), complete=complete, status_counts=counts,
        elapsed=time.perf_counter() - t_start,
        rows_per_second=n_computed / t_compute if n_computed else float("nan"),
        n_computed=n_computed, settings=settings, repaired=repaired)


def _chunks_in_process(todo, settings, U_all):
    """(k, rows, None) for every chunk to do, computed here over all cores."""
    kwargs = _chunk_kwargs(settings)
    for k in todo:
        a, b = _chunk_rows(k, settings["n"], settings["chunk_size"])
        yield k, compute_chunk(k, U=None if U_all is None else U_all[a:b], **kwargs), None


def _chunks_on_cluster(client, todo, settings, U_all, task, stop):
    """(k, rows, error) for every chunk to do, in chunk order, each computed
    by a task on the cluster; error is a cluster.TaskFailed naming the chunk."""
    from . import cluster
    kwargs = _chunk_kwargs(settings)
    n, chunk_size = settings["n"], settings["chunk_size"]
    tasks, labels = [], []
    for k in todo:
        a, b = _chunk_rows(k, n, chunk_size)
        kw = dict(kwargs, U=U_all[a:b]) if U_all is not None else kwargs
        tasks.append((int(k), kw))
        labels.append(f"chunk {int(k)} (rows {a}-{b - 1})")
    for i, rows, error in cluster.map_ordered(client, task, tasks, labels=labels,
                                              stop=lambda: stop.requested):
        yield todo[i], rows, error


def _chunk_kwargs(settings):
    return {key: settings[key] for key in ("n", "seed", "sampler", "box", "beta", "rtol",
                                           "atol", "chunk_size")}


def _cluster_failure(path, settings, failed, done):
    """The one-line error of chunks that failed on a cluster."""
    n, chunk_size = settings["n"], settings["chunk_size"]
    first = failed[0][1]
    more = f" and {len(failed) - 1} more chunk{'s' * (len(failed) > 2)}" if len(failed) > 1 else ""
    return SurrogateHopError(
        f"{path}: {first}{more} failed on the cluster; the other chunks are written and "
        f"the file holds {int(_row_mask(done, n, chunk_size).sum())} of {n} rows; continue "
        "it with: " + _resume_command(path, settings))


class _WriteCheckFailed(Exception):
    """A write failed (args[0]: the exception or the reason), or a chunk read
    back differs from what was written (a write lost silently)."""


@contextlib.contextmanager
def _writing():
    """Turn h5py's errors of a failed write or read-back into _WriteCheckFailed:
    h5py raises OSError, ValueError or RuntimeError for what libhdf5 reports
    (a full disk, an I/O error), so only the file operations are wrapped."""
    try:
        yield
    except _WriteCheckFailed:
        raise
    except (OSError, ValueError, RuntimeError) as exc:
        raise _WriteCheckFailed(exc) from None


def _write_chunk(f, a, b, rows):
    """Rows a:b of every row array, in place: the one place a chunk's rows
    are written (tests replace it to inject write errors)."""
    for name in _ROW_ARRAYS:
        f[name][a:b] = rows[name]


def _mark_done(f, k):
    """Set chunk k's flag in /chunk_done (a byte rewritten in place)."""
    f["chunk_done"][k] = True


def _sync(f):
    """Flush HDF5's buffers to the file and the file to the disk (fsync)."""
    f.flush()
    try:
        fd = f.id.get_vfd_handle()
    except Exception:  # noqa: BLE001 - a driver without a file descriptor: flush only
        return
    if isinstance(fd, int) and fd >= 0:
        os.fsync(fd)


def _close(f):
    """Close after a failure too; the file's flags are already what is on disk."""
    try:
        f.close()
    except Exception:  # noqa: BLE001 - the close of a failed file must not hide its error
        pass


def _chunk_problem(f, a, b, rows=None):
    """Why rows a:b of the file cannot be trusted, or None.

    Reads every row array back (with the chunk cache off the read comes from
    the file, and HDF5 checks the chunk's fletcher32 checksum); with ``rows``,
    compares the bytes with what was written; without, checks that the
    status column holds step codes and the outputs are finite exactly where
    the step is ok.
    """
    try:
        got = {name: f[name][a:b] for name in _ROW_ARRAYS}
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        if "filter" in str(exc):    # HDF5's words for a failed fletcher32 (or gzip) check
            return "fails its checksum"
        return f"cannot be read back ({_reason(exc)})"
    if rows is not None:
        for name in _ROW_ARRAYS:
            if got[name].tobytes() != np.ascontiguousarray(rows[name], got[name].dtype).tobytes():
                return f"reads back different from what was written to /{name}"
        return None
    status = got["status"].astype(np.int64)
    if not np.isin(status, list(exact.STATUS)).all():
        return "is marked done but its status column holds codes of no step"
    ok = status == exact.OK
    finite = np.isfinite(got["outputs"]).all(axis=1)
    nan = np.isnan(got["outputs"]).all(axis=1)
    if not (np.array_equal(finite, ok) and np.all(nan | ok)):
        return "holds outputs that do not match its status column"
    return None


_reason = files.reason


def _write_failure(path, settings, exc, k, done):
    """The one-line error of a failed write: where, why, what the file holds."""
    n, chunk_size = settings["n"], settings["chunk_size"]
    where = ""
    if k is not None:
        a, b = _chunk_rows(k, n, chunk_size)
        where = f" at chunk {int(k)} (rows {a}-{b - 1})"
    reason = exc if isinstance(exc, str) else _reason(exc)
    if done is None:
        held = "the file's chunks marked done are checked"
    else:
        held = (f"the file is marked incomplete and holds "
                f"{int(_row_mask(done, n, chunk_size).sum())} of {n} rows, each checked")
    return SurrogateHopError(
        f"writing {path} failed{where}: {reason}; {held}; fix the cause, then continue it "
        "with: " + _resume_command(path, settings))


def _chunk_rows(k, n, chunk_size):
    """Row range [a, b) of chunk k."""
    a = int(k) * chunk_size
    return a, min(n, a + chunk_size)


def _row_mask(chunk_done, n, chunk_size):
    """ndarray of bool, shape (n,): rows whose chunk is done."""
    return np.repeat(np.asarray(chunk_done, dtype=bool), chunk_size)[:n]


def _status_counts(status, rows):
    """dict name -> count of ``status`` over the rows selected by the mask ``rows``."""
    codes = np.asarray(status)[rows].astype(np.int64)
    return {name: int(np.count_nonzero(codes == code)) for code, name in exact.STATUS.items()}


class _StopOnSignal:
    """Turn SIGINT and SIGTERM into a stop after the chunk in flight.

    The step map runs in compiled code that Python signal handlers cannot
    interrupt anyway; deferring the stop to the end of the chunk keeps its
    work and never interrupts an HDF5 write. A second signal raises
    KeyboardInterrupt at once (the caller still closes the file). Handlers
    are installed only from the main thread (the only one allowed to), not
    over a signal the process ignores, and restored on exit.
    """

    def __init__(self):
        self.requested = False
        self._old = {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old = signal.getsignal(sig)
                if old is signal.SIG_IGN:
                    continue
                self._old[sig] = old
                signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            # None: a handler installed outside Python; the default is the
            # best we can put back.
            signal.signal(sig, signal.SIG_DFL if old is None else old)
        return False


def _settings(n, seed, sampler, box, beta, rtol, atol, chunk_size):
    """Validated options, as stored in (and compared against) the file."""
    n = checks.whole_number(n, "n", 1, N_MAX, hint="the number of samples")
    chunk_size = checks.whole_number(chunk_size, "chunk_size", 1, MAX_CHUNK_SIZE,
                                     hint="rows per chunk; a few thousand is plenty")
    box = DEFAULT_BOX if box is None else box
    if not isinstance(box, Box):
        raise SurrogateHopError(f"box must be a dataset.Box (see parse_box), got "
                                f"{type(box).__name__}")
    beta, rtol, atol = exact.check_parameters(beta, rtol, atol)
    return dict(n=n, seed=_seed(seed), sampler=_sampler(sampler, n), box=box,
                chunk_size=chunk_size, beta=beta, rtol=rtol, atol=atol)


def _seed(v):
    return checks.seed(v, "seed")


def _sampler(v, n):
    v = checks.choice(v, "sampler", SAMPLERS)
    if v == "sobol" and n > SOBOL_MAX_POINTS:
        raise SurrogateHopError(f"n={n} exceeds the {SOBOL_MAX_POINTS} points of the Sobol "
                                "engine; use a smaller n or --sampler lhs")
    if v == "lhs" and n > LHS_MAX_POINTS:
        raise SurrogateHopError(f"n={n} is too large for --sampler lhs, which draws the whole "
                                f"design in memory: use n <= {LHS_MAX_POINTS} or --sampler sobol")
    return v


def _writable_path(path):
    """Path of a file we may create or rewrite, or a clear error (before any work)."""
    return files.output_file(path, "dataset", force=True)


def _file_bytes(n, chunk_size):
    """Size of a dataset file of version 2 (all space allocated at creation)."""
    n_chunks = -(-n // chunk_size)
    row = 8 * (5 + 4 + len(STANCE_COLUMNS)) + 1
    return n * row + n_chunks * (4 * 4 + 1 + 200) + 64_000


def _open_h5(path, mode, **kwargs):
    """h5py.File with clear errors for the usual ways of failing.

    HDF5 file locks (flock) are kept: they stop a reader and a writer from
    using one file at once, and the kernel releases them when a writer dies,
    even by SIGKILL, so a killed run can always be resumed. "best-effort"
    ignores file systems without locks (some NFS mounts).
    """
    import h5py

    if mode != "w" and not h5py.is_hdf5(path):
        raise SurrogateHopError(f"{path} is not an HDF5 file; give a dataset written by "
                                "'surrogate-hop dataset'")
    try:
        return h5py.File(path, mode, locking="best-effort", **kwargs)
    except BlockingIOError:
        raise SurrogateHopError(f"{path} is open in another process (is another "
                                "'surrogate-hop dataset' writing it?); wait for it to "
                                "finish or stop it") from None
    except OSError as exc:
        if mode == "w":
            raise
        if files.errno_of(exc) in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise SurrogateHopError(f"cannot open {path} ({_reason(exc)}); check its "
                                    "permissions or choose another path") from None
        raise SurrogateHopError(f"cannot open {path} as HDF5 ({_reason(exc)}); the file "
                                "is damaged: start over with --force") from None


def _create(path, settings):
    """A new dataset file with all its space allocated and all attributes.

    Written as a temporary file beside ``path``, synced, and renamed onto
    it: an existing file is replaced only by a complete skeleton, and a
    failure (a full disk) leaves it as it was. Returned open for writing,
    with the chunk cache off (writes and read-backs go to the file).
    """
    import h5py
    import numba
    import scipy

    n, chunk_size = settings["n"], settings["chunk_size"]
    rows = min(chunk_size, n)    # an HDF5 chunk may not exceed a fixed dimension
    tmp = None
    f = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=files.TEMP_PREFIX, suffix=".h5")
        os.close(fd)
        f = _open_h5(tmp, "w", rdcc_nbytes=0)
        for name, (cols, dtype, fill) in _ROW_LAYOUT.items():
            shape = (n,) if cols is None else (n, cols)
            chunks = (rows,) if cols is None else (rows, cols)
            dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
            dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
            f.create_dataset(name, shape=shape, dtype=dtype, chunks=chunks, fillvalue=fill,
                             dcpl=dcpl, **CHECKSUM)
        # Contiguous: marking a chunk done rewrites one byte in place.
        f.create_dataset("chunk_done", data=np.zeros(-(-n // chunk_size), dtype=bool))
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["n"] = n
        a["chunk_size"] = chunk_size
        a["seed"] = settings["seed"]
        a["sampler"] = settings["sampler"]
        a["beta"] = settings["beta"]
        a["rtol"] = settings["rtol"]
        a["atol"] = settings["atol"]
        a["box_low"] = settings["box"].low
        a["box_high"] = settings["box"].high
        a["box_coordinates"] = list(SAMPLING_COORDINATES)
        a["box_text"] = settings["box"].to_text()
        a["input_columns"] = list(INPUT_COLUMNS)
        a["output_columns"] = list(OUTPUT_COLUMNS)
        a["stance_columns"] = list(STANCE_COLUMNS)
        a["status_names"] = json.dumps({str(c): name for c, name in exact.STATUS.items()})
        a["version"] = __version__
        a["numba_version"] = numba.__version__
        a["scipy_version"] = scipy.__version__
        a["numpy_version"] = np.__version__
        a["h5py_version"] = h5py.__version__
        a["hdf5_version"] = h5py.version.hdf5_version
        a["complete"] = False
        _sync(f)
        os.replace(tmp, path)
        tmp = None
        files.fsync_folder(path.parent)
    except SurrogateHopError:
        if f is not None:
            _close(f)
        raise
    except (OSError, ValueError, RuntimeError) as exc:   # h5py's errors of a failed write
        if f is not None:
            _close(f)
        raise files.write_error(path, exc, "nothing was computed; an existing file is "
                                           "unchanged") from None
    except BaseException:
        if f is not None:
            _close(f)
        raise
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return f


def _stored_settings(path, f):
    """The file's format checked and its attributes as validated settings.

    Raises SurrogateHopError, naming the attribute, for a file that is not
    a dataset of a version this package reads, or whose attributes or
    arrays are missing, of the wrong type or out of range.
    """
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode(errors="replace")
    if fmt != FORMAT:
        raise SurrogateHopError(f"{path} is an HDF5 file but not a surrogate-hop dataset "
                                "(no format attribute); give a file written by "
                                "'surrogate-hop dataset'")
    raw = _decode_attrs(f.attrs)
    version = raw.get("format_version")
    if isinstance(version, (int, np.integer)) and not isinstance(version, bool) \
            and version > FORMAT_VERSION:
        raise SurrogateHopError(f"{path} has dataset format version {version}, newer than "
                                f"this surrogate-hop ({__version__}) reads; upgrade the package")
    if version not in READ_FORMAT_VERSIONS or isinstance(version, bool):
        raise SurrogateHopError(f"{path} has unknown dataset format version "
                                f"{checks.shown(version)}; this package reads versions "
                                f"{', '.join(map(str, READ_FORMAT_VERSIONS))}")

    def attr(key, convert):
        if key not in raw:
            raise SurrogateHopError(f"{path} is a damaged dataset: attribute {key!r} is "
                                    "missing; generate it again with --force")
        try:
            return convert(raw[key])
        except SurrogateHopError as exc:
            raise SurrogateHopError(f"{path} is a damaged dataset: attribute {key!r}: {exc}; "
                                    "generate it again with --force") from None

    def floats(v):
        return float(checks.real_number(v, "the value", 0.0, lo_open=True))

    def box_ends(v):
        return checks.real_array(v, "the box ends", shape=(5,), finite=True)

    s = dict(
        version=int(version),
        n=attr("n", lambda v: checks.whole_number(v, "n", 1, N_MAX)),
        chunk_size=attr("chunk_size", lambda v: checks.whole_number(v, "chunk_size", 1,
                                                                     MAX_CHUNK_SIZE)),
        seed=attr("seed", lambda v: checks.seed(v)),
        sampler=attr("sampler", lambda v: checks.choice(v, "sampler", SAMPLERS)),
        beta=attr("beta", floats), rtol=attr("rtol", floats), atol=attr("atol", floats),
    )
    low, high = attr("box_low", box_ends), attr("box_high", box_ends)
    s["box"] = attr("box_low", lambda _: Box(low, high))
    status_names = attr("status_names", _status_names)
    n, chunk_size = s["n"], s["chunk_size"]
    n_chunks = -(-n // chunk_size)
    shapes = {"inputs": (n, 5), "outputs": (n, 4), "status": (n,),
              "stance": (n, len(STANCE_COLUMNS)), "chunk_done": (n_chunks,)}
    for name, shape in shapes.items():
        try:
            ok = name in f and f[name].shape == shape
        except (KeyError, OSError, RuntimeError, ValueError, TypeError):
            ok = False
        if not ok:
            raise SurrogateHopError(f"{path} is a damaged dataset: /{name} is missing or "
                                    f"not of shape {shape}; generate it again with --force")
    raw["status_names"] = status_names
    return s, raw


def _status_names(v):
    try:
        names = {int(c): str(name) for c, name in json.loads(v).items()}
    except (TypeError, ValueError, AttributeError):
        raise SurrogateHopError(f"{checks.shown(v)} is not a JSON object of status "
                                "names") from None
    return names


def _read_done(path, f):
    """/chunk_done as bool; a flag byte other than 0 or 1 reads as not done."""
    try:
        raw = f["chunk_done"][:]
    except (OSError, KeyError, RuntimeError, ValueError) as exc:
        raise SurrogateHopError(f"{path} is a damaged dataset: /chunk_done cannot be read "
                                f"({_reason(exc)}); start over with --force") from None
    return np.asarray(raw, dtype=bool)


def _open_for_resume(path, settings):
    """Open an existing dataset for writing after checking it matches settings
    and reading back every chunk marked done.

    The checks read the file read-only, so a refused resume leaves it
    untouched. A chunk that fails its read-back (checksum, status column,
    outputs against status, inputs against the design) is named on stderr,
    its flag is cleared, and ``generate`` computes it again.

    Returns
    -------
    f : h5py.File, open for writing
    repaired : list of (int, str)
    """
    n, chunk_size = settings["n"], settings["chunk_size"]
    try:
        with _open_h5(path, "r", rdcc_nbytes=0) as f:
            stored, raw = _stored_settings(path, f)
            for key in _RESUME_KEYS:
                if key == "box":
                    same = stored["box"] == settings["box"]
                    old = stored["box"].to_text()
                    new = settings["box"].to_text()
                else:
                    old, new = stored[key], settings[key]
                    same = old == new
                if not same:
                    raise SurrogateHopError(
                        f"{path} was written with {key}={old}, not {key}={new}; resume with "
                        "the same options, or use --force to start over")
            done = _read_done(path, f)
            bad = []
            readable = []
            for k in np.flatnonzero(done):
                a, b = _chunk_rows(k, n, chunk_size)
                why = _chunk_problem(f, a, b)
                if why:
                    bad.append((int(k), why))
                else:
                    readable.append(int(k))
            mismatched = _design_mismatches(f, settings, readable)
            if readable and len(mismatched) == len(readable):
                # Every chunk differs: not damage but another design engine.
                raise SurrogateHopError(
                    f"{path}: this installation draws a different design than the one "
                    f"that wrote the file (scipy {raw.get('scipy_version')} then, "
                    f"{_scipy_version()} now); resume with that scipy or start over with --force")
            bad += [(k, "holds inputs that differ from the design") for k in mismatched]
    except SurrogateHopError:
        raise
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise SurrogateHopError(f"{path} is a damaged dataset ({_reason(exc)}); start over "
                                "with --force") from None
    if stored["version"] < FORMAT_VERSION:
        # The file grows as its chunks are written (version 1 allocates them
        # then): check the space for the missing ones.
        missing = int((~done).sum()) + len(bad)
        files.ensure_space(path, missing * chunk_size * (8 * 15 + 1), "dataset")
    f = _open_h5(path, "r+", rdcc_nbytes=0)
    try:
        for k, why in sorted(bad):
            a, b = _chunk_rows(k, n, chunk_size)
            print(f"surrogate-hop dataset: {path}: chunk {k} (rows {a}-{b - 1}) {why}; "
                  "computing it again", file=sys.stderr)
            f["chunk_done"][k] = False
        if bad:
            f.attrs["complete"] = False
            _sync(f)
    except (OSError, ValueError, RuntimeError) as exc:
        _close(f)
        raise files.write_error(path, exc, "the file is as it was") from None
    return f, sorted(bad)


def _design_mismatches(f, settings, chunks):
    """The chunks among ``chunks`` whose stored inputs differ from the design."""
    n, chunk_size = settings["n"], settings["chunk_size"]
    if not chunks:
        return []
    U_all = design(n, settings["seed"], "lhs") if settings["sampler"] == "lhs" else None
    out = []
    for k in chunks:
        a, b = _chunk_rows(k, n, chunk_size)
        U = U_all[a:b] if U_all is not None else design(n, settings["seed"], "sobol",
                                                        start=a, stop=b)
        if not np.array_equal(settings["box"].to_inputs(U), f["inputs"][a:b]):
            out.append(k)
    return out


def _scipy_version():
    import scipy
    return scipy.__version__


def _resume_command(path, settings):
    """The command line that completes the file (non-default options only)."""
    words = ["surrogate-hop", "dataset", str(path)]
    defaults = dict(n=200_000, seed=0, sampler="sobol", beta=exact.BETA, rtol=exact.RTOL,
                    atol=exact.ATOL, chunk_size=8192)
    flags = dict(n="-n", seed="--seed", sampler="--sampler", beta="--beta", rtol="--rtol",
                 atol="--atol", chunk_size="--chunk")
    for key, flag in flags.items():
        if key in settings and settings[key] != defaults[key]:
            words += [flag, f"{settings[key]!r}" if isinstance(settings[key], float)
                      else str(settings[key])]
    box = settings.get("box")
    if box is not None and box != DEFAULT_BOX:
        words += ["--box", f"'{box.to_text()}'"]
    return " ".join(words + ["--resume"])


# ---------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------

@dataclass
class Dataset:
    """Rows of a dataset file (see the module docstring for the columns).

    Attributes
    ----------
    path : str
    inputs : ndarray, shape (m, 5)
        (xd, y_rel, theta [rad], Pb, Pt).
    outputs : ndarray, shape (m, 4)
        (dx, xd_next, y_rel_next, E); NaN where the step failed.
    status : ndarray of int8, shape (m,)
        ``exact.STATUS`` codes; NOT_COMPUTED (-1) for rows not computed yet.
    stance : ndarray, shape (m, 6)
        STANCE_COLUMNS; NaN unless the leg took off.
    done : ndarray of bool, shape (m,)
        Whether each row is computed (all True unless loaded with
        ``include_incomplete``).
    rows : ndarray of int, shape (m,)
        Row numbers in the file.
    attrs : dict
        The file's attributes (see ``read_attrs``).
    box : Box
        The sampled box.
    complete : bool
        Whether the whole file is computed.
    """
    path: str
    inputs: np.ndarray
    outputs: np.ndarray
    status: np.ndarray
    stance: np.ndarray
    done: np.ndarray
    rows: np.ndarray
    attrs: dict
    box: Box
    complete: bool

    def __len__(self):
        return self.inputs.shape[0]

    @property
    def ok(self):
        """ndarray of bool, shape (m,): rows whose step reached the next apex."""
        return self.status == exact.OK

    def sampling_coordinates(self):
        """(xd, v_td, theta, Pb, Pt) of the rows, shape (m, 5)."""
        return self.box.sampling_coordinates(self.inputs)

    def status_counts(self):
        """dict name -> count over the computed rows."""
        return _status_counts(self.status, self.done)


def _decode_attrs(attrs):
    """HDF5 attributes -> plain Python values (str, int, float, bool, list).

    An attribute that cannot be read is left out (the checks of
    ``_stored_settings`` then report it as missing).
    """
    out = {}
    try:
        keys = list(attrs.keys())
    except (OSError, RuntimeError, ValueError, TypeError, KeyError):
        return out
    for key in keys:
        try:
            v = attrs[key]
        except (OSError, RuntimeError, ValueError, TypeError, KeyError):
            continue
        if isinstance(v, bytes):
            v = v.decode(errors="replace")
        elif isinstance(v, np.ndarray):
            v = [x.decode(errors="replace") if isinstance(x, bytes) else x for x in v.tolist()]
        elif isinstance(v, np.generic):
            v = v.item()
        out[key] = v
    return out


_DAMAGE = (OSError, KeyError, RuntimeError, ValueError, TypeError)   # what h5py raises on
                                                                     # a damaged file


def _damaged(path, exc):
    return SurrogateHopError(f"{path} is a damaged dataset ({_reason(exc)}); generate it "
                             "again with --force")


def read_attrs(path):
    """The attributes of a dataset file, as plain Python values.

    ``status_names`` is decoded to a dict code -> name; ``box_low`` and
    ``box_high`` are lists (theta in radians).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict

    Raises
    ------
    SurrogateHopError
        Not a dataset file, or one with damaged or missing attributes.
    """
    path = _readable_path(path)
    try:
        with _open_h5(path, "r") as f:
            return _stored_settings(path, f)[1]
    except SurrogateHopError:
        raise
    except _DAMAGE as exc:
        raise _damaged(path, exc) from None


def _readable_path(path):
    try:
        path = Path(os.fspath(path)).expanduser()
    except TypeError:
        raise SurrogateHopError(f"the dataset path must be a file name, got "
                                f"{checks.shown(path)}") from None
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "does not exist"
        raise SurrogateHopError(f"dataset {path} {what}; give a file written by "
                                "'surrogate-hop dataset'")
    return path


def load(path, *, include_incomplete=False):
    """Read a dataset file, checking what it holds.

    Every chunk is read through its checksum (files of version 2), and the
    chunks marked done must hold step codes in /status and finite outputs
    exactly where the step is ok: a chunk that fails is named in the error,
    with the command that computes it again.

    Parameters
    ----------
    path : str or Path
    include_incomplete : bool
        Return every row, with ``done`` telling which are computed (the
        others hold NaN and status NOT_COMPUTED); by default only the rows
        of completed chunks are returned.

    Returns
    -------
    Dataset

    Raises
    ------
    SurrogateHopError
        Not a dataset file, or a damaged one (the message names the chunk).
    """
    include_incomplete = checks.flag(include_incomplete, "include_incomplete")
    path = _readable_path(path)
    try:
        with _open_h5(path, "r") as f:
            settings, attrs = _stored_settings(path, f)
            n, chunk_size = settings["n"], settings["chunk_size"]
            chunk_done = _read_done(path, f)
            arrays = {}
            for name in _ROW_ARRAYS:
                try:
                    arrays[name] = f[name][:]
                except OSError:
                    raise _damaged_chunks(path, settings, [
                        (k, f"of /{name} fails its checksum or cannot be read")
                        for k in _unreadable_chunks(f, name, n, chunk_size)]) from None
    except SurrogateHopError:
        raise
    except _DAMAGE as exc:
        raise _damaged(path, exc) from None
    done = _row_mask(chunk_done, n, chunk_size)
    status = arrays["status"].astype(np.int64)
    ok = status == exact.OK
    wrong = done & (~np.isin(status, list(exact.STATUS))
                    | (np.isfinite(arrays["outputs"]).all(axis=1) != ok)
                    | ~np.isfinite(arrays["inputs"]).all(axis=1))
    if wrong.any():
        ks = np.unique(np.flatnonzero(wrong) // chunk_size)
        raise _damaged_chunks(path, settings, [
            (int(k), "is marked done but its inputs, status or outputs are not those of "
                     "computed steps") for k in ks])
    rows = np.arange(n)
    if not include_incomplete:
        arrays = {k: v[done] for k, v in arrays.items()}
        rows = rows[done]
        done = done[done]
    return Dataset(path=str(path), done=done, rows=rows, attrs=attrs, box=settings["box"],
                   complete=bool(chunk_done.all()), **arrays)


def _unreadable_chunks(f, name, n, chunk_size):
    """The chunks of /name whose read fails (a checksum, a damaged filter stream)."""
    out = []
    for k in range(-(-n // chunk_size)):
        a, b = _chunk_rows(k, n, chunk_size)
        try:
            f[name][a:b]
        except OSError:
            out.append(k)
    return out or [0]


def _damaged_chunks(path, settings, chunks):
    """The error for damaged chunks: the first named, the count, the way out."""
    k, why = chunks[0]
    a, b = _chunk_rows(k, settings["n"], settings["chunk_size"])
    more = f" (and {len(chunks) - 1} more chunk{'s' * (len(chunks) > 2)})" if len(chunks) > 1 else ""
    return SurrogateHopError(
        f"{path} is damaged: chunk {k} (rows {a}-{b - 1}) {why}{more}; compute it again "
        f"with: {_resume_command(path, settings)}")
