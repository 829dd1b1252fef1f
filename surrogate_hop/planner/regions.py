"""Multi-start over safe-region sequences: the planner's answer to the
non-convex terrain cost.

The terrain cost C(x_c) of the paper is smooth, but it has one valley per
safe foothold interval, so a local method converges to whichever valley its
start lies in. This module does not set up a mixed-integer program.
Instead:

1. It enumerates the few sequences of safe intervals that the N footholds
   of the preview can visit. Interval arithmetic on reachability and
   foothold spacing prunes the rest.
2. One SQP is started in each sequence, with each foothold bounded to its
   safe interval.
3. The planner keeps the cheapest converged solution.

Inside a start the cost is therefore zero at every feasible point. The
paper's cost remains in the objective and in the figures, and the exact
check of each executed step applies the same margins.
"""
import math
from functools import lru_cache

import numpy as np
from numba import njit

from ..terrain import EDGE_MARGIN, ppval
from .nlp import NV, PB, PT, THETA, V, X, XC, XD, Y

# Loose kinematic envelopes used only to prune sequences (not constraints).
FOOT_SPACING = (0.6, 2.8)     # distance between consecutive footholds
# Final apex ahead of the last foothold. The hop's descent and rise are each
# at most xd v + sin(theta) <= 1.53 m in the plans of 48 runs (1,077 usable
# solutions, relaxed bands included); 2.0 kept sequences no plan can finish.
LAST_FOOT_TO_APEX = (0.4, 1.6)
# Starts per N at most: where more sequences are feasible, those whose
# foothold ranges lie nearest an even gait (off_gait). Until 2026-12-14
# the first 12 in the order of their interval indices were kept, which on
# long previews (N = 5-7 at horizon 8, where most replans have more than
# 12) left out most of the sequences with footholds spread over the
# preview: on seeds 0-9, horizon 8 was within 5 % of the full-horizon
# baseline on 19 of 30 terrains (mean MCOT 0.2511) and is on 29 (0.2429).
# At horizon 4 no replan of the 150 benchmark terrains has more than 12.
MAX_SEQUENCES = 12
DEFAULT_CONTROLS = (np.radians(15.0), 1.0, 1.0)  # theta, Pb, Pt of a cold start
CLEARANCE_REACH = 1.5        # blocks this far before a foothold's block can be under the foot


@lru_cache(maxsize=8)
def _theta_grid(theta_lo, theta_hi):
    """cos and sin of the seven leg angles first_foothold_range tries."""
    th = np.linspace(theta_lo, theta_hi, 7)
    return np.cos(th), np.sin(th)


@njit(cache=True)
def _first_reach(x0, xd0, y0, height, cos_th, sin_th, drop_min, drop_max):
    """:func:`first_foothold_range`'s arithmetic; (NaN, NaN) for None."""
    lo, hi = np.inf, -np.inf
    for j in range(cos_th.size):
        drop = y0 - height - cos_th[j]
        if drop > drop_min:
            x = x0 + xd0 * math.sqrt(2 * min(drop, drop_max)) + sin_th[j]
            lo, hi = min(lo, x), max(hi, x)
    if lo > hi:
        return np.nan, np.nan
    return lo - 0.05, hi + 0.05


def first_foothold_range(z0, height, limits, v_range):
    """Where the first foot can land on a top at ``height``, from apex z0:
    the reach of seven leg angles evenly over ``limits.theta``, each from
    the touchdown speed its drop gives (capped at the domain's), widened by
    0.05; None if no angle leaves the foot a drop."""
    cos_th, sin_th = _theta_grid(*limits.theta)
    lo, hi = _first_reach(float(z0[0]), float(z0[1]), float(z0[2]), float(height),
                          cos_th, sin_th, 0.5 * v_range[0] ** 2, 0.5 * v_range[1] ** 2)
    return None if math.isnan(lo) else (lo, hi)


def even_footholds(x0, x_end, N):
    """N footholds spread evenly over [x0, x_end], the middles of its N
    equal parts (the cold start's ideal footholds)."""
    return [x0 + (i + 0.5) * (x_end - x0) / N for i in range(N)]


def off_gait(ideal, ranges):
    """How far a sequence's foothold ranges lie from the ideal footholds:
    the sum of each one's distance to its range (0 inside it)."""
    return sum(max(lo - x, x - hi, 0.0) for x, (lo, hi) in zip(ideal, ranges))


@njit(cache=True)
def _sequences_kernel(safe, heights, z0, cos_th, sin_th, drop_min, drop_max, N, x_last,
                      spacing_lo, spacing_hi, seqs, ranges):
    """The sequences of N safe intervals that the footholds can visit.

    Depth first, in the order of the interval indices, which never decrease
    along a sequence (two footholds may share an interval). The first
    foothold's range is its interval cut to where it can land on that
    interval's top (:func:`first_foothold_range`); each next one's is
    its interval cut to the last range shifted by the spacing limits, and
    the search along a sequence stops at the first interval beyond that
    shift. A complete sequence must reach ``x_last``; then a backward pass
    cuts each range to where the next foothold stays within the spacing,
    and the sequence is kept if no range is empty.

    Parameters
    ----------
    safe : ndarray, shape (K, 2)
        The safe intervals, sorted.
    heights : ndarray, shape (K,)
        The height of the block top under each.
    z0, cos_th, sin_th, drop_min, drop_max
        The apex and what :func:`first_foothold_range` reads of the limits
        and the domain: the first foothold's reach onto each top.
    seqs : ndarray of int64, shape (cap, N)
    ranges : ndarray, shape (cap, N, 2)
        Receive the kept sequences (lexicographic order) and their ranges.

    Returns
    -------
    int
        The number kept, or -1 if more than ``cap`` (nothing is then valid).
    """
    K = safe.shape[0]
    cap = seqs.shape[0]
    reach = np.empty((K, 2))
    for k in range(K):
        reach[k, 0], reach[k, 1] = _first_reach(z0[0], z0[1], z0[2], heights[k], cos_th,
                                                sin_th, drop_min, drop_max)
    seq = np.empty(N, dtype=np.int64)
    lo = np.empty(N)
    hi = np.empty(N)
    nxt = np.zeros(N, dtype=np.int64)   # the next interval to try at each depth
    count = 0
    d = 0
    while d >= 0:
        descended = False
        while nxt[d] < K:
            k = nxt[d]
            a, b = safe[k, 0], safe[k, 1]
            if d == 0:
                ok = not math.isnan(reach[k, 0])
                lo_k, hi_k = (max(a, reach[k, 0]), min(b, reach[k, 1])) if ok else (0.0, -1.0)
            else:
                lo_k, hi_k = max(a, lo[d - 1] + spacing_lo), min(b, hi[d - 1] + spacing_hi)
            if lo_k <= hi_k:
                seq[d], lo[d], hi[d] = k, lo_k, hi_k
                if d + 1 < N:
                    nxt[d + 1] = k
                    d += 1
                    descended = True
                    break
                if hi_k >= x_last:
                    if count == cap:
                        return -1
                    for i in range(N):
                        seqs[count, i] = seq[i]
                        ranges[count, i, 0] = lo[i]
                        ranges[count, i, 1] = hi[i]
                    # backward pass: room for the next foothold
                    ok = True
                    for i in range(N - 2, -1, -1):
                        ranges[count, i, 0] = max(ranges[count, i, 0],
                                                  ranges[count, i + 1, 0] - spacing_hi)
                        ranges[count, i, 1] = min(ranges[count, i, 1],
                                                  ranges[count, i + 1, 1] - spacing_lo)
                    for i in range(N):
                        ok = ok and ranges[count, i, 0] <= ranges[count, i, 1]
                    if ok:
                        count += 1
            if d > 0 and a > hi[d - 1] + spacing_hi:
                nxt[d] = K
            else:
                nxt[d] += 1
        if descended:
            continue
        # depth d is done: back to the interval tried at the depth above
        d -= 1
        if d >= 0:
            if d > 0 and safe[nxt[d], 0] > hi[d - 1] + spacing_hi:
                nxt[d] = K
            else:
                nxt[d] += 1
    return count


class Regions:
    """The safe regions of one preview window, read off it once.

    A replan asks the same view for the sequences of every N and for the
    boxes, clearances and cold start of every sequence; this holds what
    they share (the safe intervals, the block top under each, the blocks)
    as the arrays its kernels read: each query is one kernel call. The
    module's functions of the same names build one for a single call.
    """

    def __init__(self, view):
        self.view = view
        self._safe = view.safe_intervals()
        self._blocks = view.blocks
        K = self._safe.shape[0]
        self._tops, self._heights = np.empty((K, 3)), np.empty(K)
        _tops_kernel(self._blocks, self._safe, self._tops, self._heights)
        self._found = {}   # the search's output buffers, by N

    def sequences(self, z0, N, x_end, limits, v_range):
        """See :func:`sequences`."""
        if not self._safe.shape[0]:
            return []
        cos_th, sin_th = _theta_grid(*limits.theta)
        x_last = x_end - LAST_FOOT_TO_APEX[1]   # the last apex reaches x_end
        while True:
            seqs, ranges = self._found.get(N) or (np.empty((256, N), dtype=np.int64),
                                                  np.empty((256, N, 2)))
            count = _sequences_kernel(self._safe, self._heights, np.asarray(z0, dtype=float),
                                      cos_th, sin_th, 0.5 * v_range[0] ** 2,
                                      0.5 * v_range[1] ** 2, N, x_last, *FOOT_SPACING,
                                      seqs, ranges)
            if count >= 0:
                self._found[N] = seqs, ranges
                break
            self._found[N] = (np.empty((4 * seqs.shape[0], N), dtype=np.int64),
                              np.empty((4 * seqs.shape[0], N, 2)))
        found = list(zip(map(tuple, seqs[:count].tolist()), ranges[:count].copy()))
        if count > MAX_SEQUENCES:
            # the ones nearest an even gait: footholds spread evenly over
            # the preview, where the cold start puts them
            ideal = even_footholds(float(z0[0]), x_end, N)
            found.sort(key=lambda item: off_gait(ideal, item[1].tolist()))
            del found[MAX_SEQUENCES:]
            found.sort(key=lambda item: item[0])
        return found

    def cold_start(self, z0, N, x_end, ranges, v_range, final_state=None):
        """See :func:`cold_start`."""
        breaks, coefs = self.view.smooth_height_pp
        xd_last, y_last = (np.nan, np.nan) if final_state is None else final_state
        return _cold_start(float(z0[0]), float(z0[1]), float(z0[2]), breaks, coefs, int(N),
                           float(x_end), np.ascontiguousarray(ranges, dtype=float),
                           float(v_range[0]), float(v_range[1]), _COS_THETA0,
                           final_state is not None, float(xd_last), float(y_last))

    def start_bounds(self, seq, x0, backoff=(0.0, 0.0), cut=np.inf):
        """A start's foothold boxes and clearances, (N, 4): columns 0-1
        :meth:`foothold_boxes`, 2-3 :meth:`clearances` (one kernel call).

        ``backoff`` = (first, later): each box moved that far inward at
        both ends, or a quarter of its width where that is less (a short
        box keeps its middle half); a box that ends at the preview's
        ``cut`` less the edge margin keeps that end, which is no edge of
        the terrain (``planner/tightening.py``)."""
        out = np.empty((len(seq), 4))
        _start_bounds_kernel(self._safe, self._tops, self._blocks,
                             np.array(seq, dtype=np.int64), float(x0), float(backoff[0]),
                             float(backoff[1]), float(cut) - EDGE_MARGIN - 1e-9, out)
        return out

    def clearances(self, seq, x0):
        """See :func:`clearances`."""
        return self.start_bounds(seq, x0)[:, 2:].copy()

    def foothold_boxes(self, seq):
        """See :func:`foothold_boxes`."""
        return self._safe[list(seq)].reshape(-1, 2)

    def sequence_of(self, footholds, tol=1e-6):
        """See :func:`sequence_of`."""
        if not self._safe.shape[0]:
            return None
        x = np.ascontiguousarray(footholds, dtype=float).reshape(-1)
        out = np.empty(x.size, dtype=np.int64)
        if not _sequence_of_kernel(self._safe, x, tol, out):
            return None
        return tuple(out.tolist())


@njit(cache=True)
def _tops_kernel(blocks, safe, tops, heights):
    """The block top [x_left, x_right, height] under each safe interval
    into ``tops``, and their heights: the block whose left end is the last
    at or before the interval's middle."""
    for k in range(safe.shape[0]):
        mid = 0.5 * (safe[k, 0] + safe[k, 1])
        j = np.searchsorted(blocks[:, 0], mid, side="right") - 1
        if j < 0:
            j += blocks.shape[0]    # (numpy's index -1)
        tops[k, 0], tops[k, 1], tops[k, 2] = blocks[j, 0], blocks[j, 1], blocks[j, 2]
        heights[k] = blocks[j, 2]


@njit(cache=True)
def _start_bounds_kernel(safe, tops, blocks, seq, x0, back_first, back_later, cut_end, out):
    """:meth:`Regions.start_bounds`: per foothold i on interval k = seq[i],
    the interval (backed off; its right end kept where it reaches
    ``cut_end``), then (x_L, H) of :func:`clearances`: the tops of the
    blocks whose right end x_b lies in (start, x_L], start = max(x_L -
    CLEARANCE_REACH, x0 for the first foothold, else the left end of the
    previous foothold's interval), H their highest if above the landing
    top, else -inf."""
    for i in range(seq.size):
        k = seq[i]
        xl, h = tops[k, 0], tops[k, 2]
        start = max(xl - CLEARANCE_REACH, x0 if i == 0 else safe[seq[i - 1], 0])
        H = -np.inf
        for b in range(blocks.shape[0]):
            xb = blocks[b, 1]
            if start < xb <= xl + 1e-12:
                H = max(H, blocks[b, 2])
        b = min(back_first if i == 0 else back_later, 0.25 * (safe[k, 1] - safe[k, 0]))
        out[i, 0] = safe[k, 0] + b
        out[i, 1] = safe[k, 1] if safe[k, 1] >= cut_end else safe[k, 1] - b
        out[i, 2], out[i, 3] = xl, (H if H > h else -np.inf)


@njit(cache=True)
def _sequence_of_kernel(safe, x, tol, out):
    """:meth:`Regions.sequence_of` into ``out``: per foothold the first
    interval nearest it (distance max(a - x, x - b)); False if one is
    farther than ``tol`` from every interval."""
    for i in range(x.size):
        best, gap = 0, np.inf
        for k in range(safe.shape[0]):
            g = max(safe[k, 0] - x[i], x[i] - safe[k, 1])
            if g < gap:
                best, gap = k, g
        if gap > tol:
            return False
        out[i] = best
    return True


def load_kernels():
    """Load (or compile) the kernel of :meth:`Regions.sequence_of`, which a
    replan calls only when there is a previous plan to shift: a warm-up's
    plans have none."""
    out = np.empty(1, dtype=np.int64)
    return _sequence_of_kernel(np.array([[0.0, 1.0]]), np.array([0.5]), 1e-6, out)


def sequences(z0, view, N, x_end, limits, v_range):
    """Sequences of safe intervals for N footholds, with their feasible ranges.

    Returns
    -------
    list of (tuple of int, ndarray (N, 2))
        Interval indices (nondecreasing) and the range each foothold may
        take within its interval, after forward and backward pruning.
    """
    return Regions(view).sequences(z0, N, x_end, limits, v_range)


def cold_start(z0, view, N, x_end, ranges, v_range, final_state=None):
    """A rough start for one sequence: evenly spread footholds inside their
    ranges, apexes between footholds, apex heights above the tops as now."""
    return Regions(view).cold_start(z0, N, x_end, ranges, v_range, final_state)


_COS_THETA0 = float(np.cos(np.array([DEFAULT_CONTROLS[0]]))[0])   # as numpy gave it


@njit(cache=True)
def _cold_start(x0, xd0, y0, breaks, coefs, N, x_end, ranges, v_lo, v_hi, cos_theta,
                final, xd_last, y_last):
    """:func:`cold_start`'s arithmetic, in the order numpy did it."""
    w = np.empty(N * NV)
    feet = np.empty(N)
    for i in range(N):
        ideal = x0 + (i + 0.5) * (x_end - x0) / N   # even_footholds, in the kernel
        feet[i] = min(max(ideal, ranges[i, 0]), ranges[i, 1])
        if i > 0:   # keep the spacing envelope after clipping
            feet[i] = min(max(feet[i], feet[i - 1] + 1.0, ranges[i, 0]), ranges[i, 1])
    h0 = ppval(breaks, coefs, x0 + 0.5, 0)   # roughly the top under the first foot
    theta, pb, pt = DEFAULT_CONTROLS
    y_before = y0
    for i in range(N):
        r = NV * i
        height = ppval(breaks, coefs, feet[i], 0)
        w[r + THETA], w[r + PB], w[r + PT] = theta, pb, pt
        w[r + XC] = feet[i]
        w[r + X] = 0.5 * (feet[i] + feet[i + 1]) if i < N - 1 else max(x_end, feet[i] + 0.6)
        w[r + XD] = xd0
        w[r + Y] = height + (y0 - h0)
        if final and i == N - 1:
            w[r + XD], w[r + Y] = xd_last, y_last
        drop = y_before - height - cos_theta
        w[r + V] = min(max(np.sqrt(2 * max(drop, 0.0)), v_lo), v_hi)
        y_before = w[r + Y]
    return w


def clearances(view, seq, x0):
    """Per foothold (x_L, H): the left end of its block and the highest top
    among the blocks before it that can lie under the foot's fall, if that
    top is above the landing block's, else H = -inf (nothing to clear).

    The fall of step i starts past its apex, which lies past the previous
    foothold (for the first step, at x0); so only blocks whose right end
    lies beyond the previous foothold's interval (beyond x0), and within
    CLEARANCE_REACH of x_L, count. A step from a foothold on the landing
    block itself, or a first step from an apex already past x_L, has
    nothing to clear: the foot falls from x + sin(theta) forward (as in the
    exact map's touchdown search) and never passes over the edge behind it.
    The NLP binds every row given a finite H, so this is the one place
    where that is decided.
    """
    return Regions(view).clearances(seq, x0)


def foothold_boxes(view, seq):
    """Bounds for each foothold: its safe interval (the block top less the
    edge margins), so the terrain cost is zero at every feasible point."""
    return Regions(view).foothold_boxes(seq)


def sequence_of(view, footholds, tol=1e-6):
    """Indices of the safe intervals holding ``footholds`` (None if any is
    farther than ``tol`` from every one)."""
    return Regions(view).sequence_of(footholds, tol)
