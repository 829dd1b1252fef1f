"""Block terrain, its seeded generators, and the two smooth views the planner uses.

A terrain is a sorted list of solid blocks ``[x_left, x_right, height]`` in leg
lengths (docs/model.md, section 6). Between two blocks that do not touch lies a
ditch (no support); touching blocks of different heights form a stair edge.
The exact map simulates on the blocks themselves. The planner sees them through

- the smoothed height ``h(x)``: a pchip fit of the block profile, flat on each
  top (``Terrain.smooth_height``), and
- the terrain cost ``C(x)``: zero on safe footholds, about ``COST_HIGH`` in
  ditches and next to every edge, C^1 and never negative (``Terrain.cost``).

Both are exact piecewise cubics held as ``(breaks, coefs)`` pairs in scipy's
``PPoly`` convention, so the planner's numba hot loop can evaluate them with
:func:`ppval` without calling back into Python.

New terrain kinds are registered in :data:`GENERATORS` and nowhere else.
"""
import json
import math
import numbers

import numba
import numpy as np
from scipy.interpolate import CubicHermiteSpline, PchipInterpolator

from . import checks
from .errors import SurrogateHopError

# ---------------------------------------------------------------------------
# Geometry
TOUCH_TOLERANCE = 1e-12   # blocks closer (or overlapping) by at most this touch;
                          # it absorbs rounding from JSON files and sums of lengths
DEFAULT_LENGTH = 22.0     # terrain length D of the paper's three runs
FIRST_BLOCK_MIN = 2.0     # the first block holds the start (apex x = 0) and the
                          # first short steps before the first edge
LAST_BLOCK_MIN = 1.5      # the last block holds the final steps to x >= D
# Sane limits on a terrain, checked by the constructor (so by every generator
# and file): far beyond the paper's terrains (22 leg lengths, 9-20 blocks,
# rises of 0.25), and small enough that building the smooth views, planning
# and drawing a figure take seconds, not minutes.
LENGTH_MAX = 1000.0       # longest terrain, in leg lengths
BLOCKS_MAX = 1000         # most blocks
HEIGHT_MAX = 100.0        # largest |height| of a block, in leg lengths
JSON_BYTES_MAX = 10_000_000   # largest terrain file read (1000 blocks take ~70 kB)

# Stepping stones (paper Sec. 5.1): 9 stones, 8 ditches, all at height 0.
STONES_COUNT = 9
STONE_LENGTH = (0.7, 3.0)          # range of every stone's length
STONES_DITCH_LENGTH = (0.8, 1.3)   # range of every ditch's length

# Stairs (paper Sec. 5.2): start landing, 9 touching stairs up then down,
# end landing, all landings at height 0.
STAIRS_COUNT = 9
STAIRS_UP = 5                      # rises: landing -> stair 1 ... stair 4 -> stair 5;
                                   # the other 5 edges are drops back to the landing
STAIR_LENGTH = (1.2, 2.1)          # range of every stair's length
STAIR_RISE = (0.1, 0.25)           # range of every rise and every drop

# Mixed (paper Sec. 5.3): stones, ditches and stair edges of a fixed rise.
MIXED_BLOCK_LENGTH = (0.7, 3.0)    # range of every block's length
MIXED_DITCH_LENGTH = (0.5, 1.2)    # range of every ditch's length
MIXED_RISE = 0.2                   # every height change, up or down
MIXED_LEVELS = (0.0, 0.2, 0.4, 0.6)  # the allowed heights (multiples of MIXED_RISE),
                                     # written out so the top is exactly 0.6
MIXED_STAIR_PROBABILITY = 0.5      # chance that a junction is a stair edge, not a ditch
MIXED_ATTEMPTS = 1000              # redraws before giving up on a short length

# ---------------------------------------------------------------------------
# The planner's smooth view
SMOOTH_HALF_WIDTH = 0.05  # half-width of the smoothed height's transition at
                          # each edge: knots sit this far inside every block end
EDGE_MARGIN = 0.1         # forbidden strip beside every edge: the foot must not
                          # land this close to a block end (the leg would clip
                          # the stair face or slide off the stone)
COST_HIGH = 10.0          # terrain cost in the middle of a forbidden interval
COST_STEEP = 9.0          # part of COST_HIGH reached within COST_RAMP of a safe point
COST_RAMP = 0.05          # short ramp: the cost is already COST_STEEP this far
                          # from the nearest safe point (clipped to the half-width)
COST_END_HALF_WIDTH = 1.0  # the open-ended forbidden zones before the first and
                           # after the last safe foothold rise to COST_HIGH over
                           # this distance, so a foothold that strays off the
                           # terrain still feels a pull back
COST_ROUNDING_GUARD = 1e-13  # lifts each piece that falls to zero at its right
                             # end: there the PPoly form cancels terms of size
                             # COST_HIGH, and unlifted it evaluates to about
                             # -2e-15 just left of the safe foothold


# ---------------------------------------------------------------------------
# Piecewise-cubic kernels (scipy PPoly convention: coefs[0] is the cubic term,
# local coordinate x - breaks[i]).

@numba.njit(cache=True)
def ppval(breaks, coefs, x, nu):
    """Value (nu = 0) or slope (nu = 1) of a piecewise cubic at one point.

    Parameters
    ----------
    breaks : ndarray, shape (p + 1,)
        Strictly increasing break points.
    coefs : ndarray, shape (4, p)
        Cubic coefficients, highest power first, in the local coordinate
        ``x - breaks[i]`` (scipy ``PPoly`` convention).
    x : float
        Evaluation point.
    nu : int
        Derivative order, 0 or 1; any other value gives NaN.

    Returns
    -------
    float
        Inside ``[breaks[0], breaks[-1]]`` the piece value or slope. Beyond
        the ends the extrapolation is flat: the end piece's value at the end,
        slope 0. NaN for NaN ``x``.
    """
    p = breaks.shape[0] - 1
    if x != x or (nu != 0 and nu != 1):
        return np.nan
    if x < breaks[0]:
        if nu == 1:
            return 0.0
        return coefs[3, 0]
    if x > breaks[p]:
        if nu == 1:
            return 0.0
        i = p - 1
        t = breaks[p] - breaks[i]
        return ((coefs[0, i] * t + coefs[1, i]) * t + coefs[2, i]) * t + coefs[3, i]
    # last i with breaks[i] <= x, kept inside the pieces so x == breaks[p]
    # evaluates the last piece at its end
    lo = 0
    hi = p
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if breaks[mid] <= x:
            lo = mid
        else:
            hi = mid
    t = x - breaks[lo]
    if nu == 0:
        return ((coefs[0, lo] * t + coefs[1, lo]) * t + coefs[2, lo]) * t + coefs[3, lo]
    return (3.0 * coefs[0, lo] * t + 2.0 * coefs[1, lo]) * t + coefs[2, lo]


@numba.njit(cache=True)
def ppval_into(breaks, coefs, x, nu, out):
    """:func:`ppval` over ``x`` (shape (n,)), written into ``out`` (shape (n,))."""
    for k in range(x.shape[0]):
        out[k] = ppval(breaks, coefs, x[k], nu)


# ---------------------------------------------------------------------------
# Small helpers

def _smoothstep(r):
    """s(r) = 3 r^2 - 2 r^3: 0 -> 1 on [0, 1] with zero slope at both ends."""
    return r * r * (3.0 - 2.0 * r)


def _smoothstep_slope(r):
    """s'(r) = 6 r (1 - r)."""
    return 6.0 * r * (1.0 - r)


def _ramp(d, half_width):
    """Terrain cost and its slope dC/dd at distance d from the nearest safe point.

    C = COST_STEEP s(min(d/w, 1)) + (COST_HIGH - COST_STEEP) s(min(d/L, 1)),
    w = min(COST_RAMP, L), L the half-width of the forbidden interval. Both
    terms rise strictly on (0, L) with zero slope at d = 0 and d = L, which
    makes C^1 joins with the safe part and at the interval's middle.
    """
    w = min(COST_RAMP, half_width)
    r1 = min(d / w, 1.0)
    r2 = min(d / half_width, 1.0)
    value = COST_STEEP * _smoothstep(r1) + (COST_HIGH - COST_STEEP) * _smoothstep(r2)
    slope = (COST_STEEP * _smoothstep_slope(r1) / w
             + (COST_HIGH - COST_STEEP) * _smoothstep_slope(r2) / half_width)
    return value, slope


def _fit_to_total(x, lo, hi, total):
    """Move lengths ``x`` (each in [lo, hi]) so that they sum to ``total``.

    Bounded redistribution: when the sum is too large every length gives up
    the same fraction of its slack above ``lo``; when too small every length
    takes the same fraction of its room below ``hi``. Each length stays in its
    range and their order and relative spread survive (plain rescaling would
    push short pieces below ``lo``).

    Returns None when ``total`` is outside [sum(lo), sum(hi)].
    """
    x = np.clip(np.asarray(x, dtype=np.float64), lo, hi)
    lo_sum, hi_sum = float(np.sum(lo)), float(np.sum(hi))
    if not lo_sum <= total <= hi_sum:
        return None
    s = float(np.sum(x))
    if s > total:
        slack = x - lo
        x = lo + slack * ((total - lo_sum) / float(np.sum(slack)))
    elif s < total:
        room = hi - x
        x = hi - room * ((hi_sum - total) / float(np.sum(room)))
    return np.clip(x, lo, hi)


def _blocks_from_pieces(pieces, heights, length):
    """Blocks from alternating block/gap lengths ``[b0, g0, b1, ..., b_{n-1}]``.

    Gaps of zero length make touching blocks. The end is pinned to ``length``
    so that the terrain spans exactly [0, length] despite rounding in the sum.
    """
    pos = np.concatenate(([0.0], np.cumsum(pieces)))
    pos[-1] = length
    n = len(heights)
    blocks = np.empty((n, 3))
    blocks[:, 0] = pos[0:2 * n:2]
    blocks[:, 1] = pos[1:2 * n:2]
    blocks[:, 2] = heights
    return blocks


def _check_seed(seed):
    return checks.seed(seed, "terrain seed")


def _check_length(length, name, lo=None, hi=None):
    length = checks.real_number(length, f"{name}: length", 0.0, LENGTH_MAX, lo_open=True,
                                hint="a positive terrain length in leg lengths")
    hi = LENGTH_MAX if hi is None else min(hi, LENGTH_MAX)
    if (lo is not None and length < lo) or length > hi:
        allowed = f"in [{lo:g}, {hi:g}]" if lo is not None else f"<= {hi:g}"
        raise SurrogateHopError(
            f"{name}: cannot fit the terrain into length {length:g}; use a length {allowed}")
    return length


def _check_nu(nu):
    if isinstance(nu, bool) or not isinstance(nu, numbers.Integral) or nu not in (0, 1):
        raise SurrogateHopError(f"nu is the derivative order and must be 0 or 1, got {nu!r}")
    return int(nu)


def _as_points(x):
    """Query points as a float64 array and whether the input was a scalar
    (real numbers only: a complex or string x is refused, not converted)."""
    xa = checks.real_array(x, "x")
    return xa, xa.ndim == 0


def _evaluate(pp, x, nu):
    breaks, coefs = pp
    nu = _check_nu(nu)
    xa, scalar = _as_points(x)
    if scalar:
        return float(ppval(breaks, coefs, float(xa), nu))
    flat = np.ascontiguousarray(xa.ravel())
    out = np.empty(flat.shape[0])
    ppval_into(breaks, coefs, flat, nu, out)
    return out.reshape(xa.shape)


def _frozen(a):
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.flags.writeable = False
    return a


# ---------------------------------------------------------------------------

class Terrain:
    """Solid blocks on 0 <= x <= length, and the planner's smooth view of them.

    Parameters
    ----------
    blocks : array_like, shape (m, 3)
        Rows ``[x_left, x_right, height]`` in leg lengths, sorted by x, not
        overlapping, inside [0, length], m >= 1. Blocks that touch (gap or
        overlap at most ``TOUCH_TOLERANCE``) are snapped to share the exact
        same x; touching blocks of the same height (within the tolerance) are
        merged into one block, so after construction every block end is an
        edge: a ditch edge, a stair edge, or an end of the terrain.
    length : float, optional
        Terrain length D. Default: the last block's x_right.

    Attributes
    ----------
    blocks : ndarray, shape (m, 3)
        The validated, merged blocks (float64, C-contiguous, read-only).
    length : float
        Terrain length D.
    smooth_height_pp, cost_pp : tuple of ndarray
        ``(breaks, coefs)`` of the smoothed height and of the terrain cost,
        shapes (p + 1,) and (4, p), scipy ``PPoly`` convention, for
        :func:`ppval`.

    Raises
    ------
    SurrogateHopError
        If the blocks or the length are not a valid terrain.
    """

    def __init__(self, blocks, length=None):
        self._blocks = _frozen(self._validated_blocks(blocks))
        last = float(self._blocks[-1, 1])
        if length is None:
            length = last
        else:
            length = checks.real_number(length, "terrain length", 0.0, LENGTH_MAX,
                                        lo_open=True, hint="a positive length in leg lengths")
            if length < last - TOUCH_TOLERANCE:
                raise SurrogateHopError(
                    f"terrain length {length:g} is shorter than the last block's "
                    f"x_right {last:g}; give a length >= {last:g} or drop the length "
                    "to use the last block's end")
            length = max(length, last)
        self._length = length
        self._safe = _frozen(self._compute_safe_intervals())
        self._smooth_pp = self._build_smooth_height_pp()
        self._cost_pp = self._build_cost_pp()

    @staticmethod
    def _validated_blocks(blocks):
        b = checks.real_array(blocks, "terrain blocks",
                              hint="rows [x_left, x_right, height] of numbers")
        b = b + 0.0   # -0.0 -> 0.0, so equal terrains hash equal
        if b.size == 0:
            raise SurrogateHopError("a terrain needs at least one block [x_left, x_right, height]")
        if b.ndim != 2 or b.shape[1] != 3:
            raise SurrogateHopError(
                f"terrain blocks must have shape (m, 3), rows [x_left, x_right, height]; "
                f"got shape {b.shape}")
        if b.shape[0] == 0:
            raise SurrogateHopError("a terrain needs at least one block [x_left, x_right, height]")
        if b.shape[0] > BLOCKS_MAX:
            raise SurrogateHopError(
                f"a terrain may have at most {BLOCKS_MAX} blocks, got {b.shape[0]}; "
                "split it into shorter terrains")
        bad = ~np.isfinite(b).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise SurrogateHopError(
                f"terrain block {i} {b[i].tolist()} has a non-finite value; use finite numbers")
        far = (np.abs(b[:, :2]) > LENGTH_MAX).any(axis=1)
        if far.any():
            i = int(np.argmax(far))
            raise SurrogateHopError(
                f"terrain block {i} {b[i].tolist()} lies beyond x = {LENGTH_MAX:g}; "
                f"block ends must lie in [0, {LENGTH_MAX:g}] (leg lengths)")
        high = np.abs(b[:, 2]) > HEIGHT_MAX
        if high.any():
            i = int(np.argmax(high))
            raise SurrogateHopError(
                f"terrain block {i} {b[i].tolist()} has height {b[i, 2]:g}; heights must "
                f"lie in [-{HEIGHT_MAX:g}, {HEIGHT_MAX:g}] (leg lengths)")
        short = b[:, 1] - b[:, 0] <= TOUCH_TOLERANCE
        if short.any():
            i = int(np.argmax(short))
            raise SurrogateHopError(
                f"terrain block {i} {b[i].tolist()} has non-positive length "
                "(x_right must exceed x_left)")
        if b[0, 0] < -TOUCH_TOLERANCE:
            raise SurrogateHopError(
                f"terrain block 0 starts at x = {b[0, 0]:g} < 0; blocks must lie in [0, length]")
        b[0, 0] = max(b[0, 0], 0.0)
        for i in range(1, b.shape[0]):
            if b[i, 0] < b[i - 1, 0]:
                raise SurrogateHopError(
                    f"terrain blocks are not sorted: block {i} starts at x = {b[i, 0]:g}, "
                    f"before block {i - 1} at x = {b[i - 1, 0]:g}; sort them by x_left")
            gap = b[i, 0] - b[i - 1, 1]
            if gap < -TOUCH_TOLERANCE:
                raise SurrogateHopError(
                    f"terrain blocks {i - 1} and {i} overlap on [{b[i, 0]:g}, "
                    f"{min(b[i - 1, 1], b[i, 1]):g}]; blocks must not overlap")
            if abs(gap) <= TOUCH_TOLERANCE:
                b[i, 0] = b[i - 1, 1]   # exact touching: the exact map tests x equality
                if b[i, 1] - b[i, 0] <= TOUCH_TOLERANCE:
                    raise SurrogateHopError(
                        f"terrain block {i} {b[i].tolist()} has non-positive length")
        # merge touching blocks of one height: a stair edge of zero rise is no edge
        merged = [b[0].copy()]
        for row in b[1:]:
            last = merged[-1]
            if row[0] == last[1] and abs(row[2] - last[2]) <= TOUCH_TOLERANCE:
                last[1] = row[1]
            else:
                merged.append(row.copy())
        return np.array(merged)

    # -- basic protocol ----------------------------------------------------
    @property
    def blocks(self):
        """ndarray, shape (m, 3): rows [x_left, x_right, height], read-only."""
        return self._blocks

    @property
    def length(self):
        """float: terrain length D."""
        return self._length

    @property
    def smooth_height_pp(self):
        """tuple (breaks (p+1,), coefs (4, p)) of the smoothed height, PPoly convention."""
        return self._smooth_pp

    @property
    def cost_pp(self):
        """tuple (breaks (p+1,), coefs (4, p)) of the terrain cost, PPoly convention."""
        return self._cost_pp

    def __repr__(self):
        return f"Terrain(blocks={self._blocks.tolist()!r}, length={self._length!r})"

    def __eq__(self, other):
        if not isinstance(other, Terrain):
            return NotImplemented
        return (self._length == other._length
                and self._blocks.shape == other._blocks.shape
                and bool(np.array_equal(self._blocks, other._blocks)))

    def __hash__(self):
        return hash((self._blocks.tobytes(), self._length))

    # -- generators --------------------------------------------------------
    @classmethod
    def flat(cls, length=DEFAULT_LENGTH):
        """Level ground: one block [0, length] at height 0."""
        length = _check_length(length, "flat")
        return cls([[0.0, length, 0.0]], length)

    @classmethod
    def stepping_stones(cls, seed, length=DEFAULT_LENGTH):
        """Stepping stones at height 0 with ditches between them (paper Sec. 5.1).

        ``STONES_COUNT`` stones of length in ``STONE_LENGTH`` (the first at
        least ``FIRST_BLOCK_MIN``, the last at least ``LAST_BLOCK_MIN``) and
        one ditch of length in ``STONES_DITCH_LENGTH`` between each pair,
        spanning exactly [0, length]. Ditches are drawn uniformly; the stones
        are drawn uniformly and then moved to the remaining length by bounded
        redistribution (the ditches too, only if the stones alone cannot
        absorb the difference), so every length stays in its range.

        Parameters
        ----------
        seed : int
            Seed of ``numpy.random.default_rng``.
        length : float
            Terrain length.
        """
        seed = _check_seed(seed)
        n = STONES_COUNT
        s_lo = np.full(n, STONE_LENGTH[0])
        s_hi = np.full(n, STONE_LENGTH[1])
        s_lo[0], s_lo[-1] = FIRST_BLOCK_MIN, LAST_BLOCK_MIN
        g_lo = np.full(n - 1, STONES_DITCH_LENGTH[0])
        g_hi = np.full(n - 1, STONES_DITCH_LENGTH[1])
        length = _check_length(length, "stepping_stones",
                               s_lo.sum() + g_lo.sum(), s_hi.sum() + g_hi.sum())
        rng = np.random.default_rng(seed)
        ditches = rng.uniform(g_lo, g_hi)
        stones = rng.uniform(s_lo, s_hi)
        fitted = _fit_to_total(stones, s_lo, s_hi, length - ditches.sum())
        if fitted is None:
            both = _fit_to_total(np.concatenate((stones, ditches)),
                                 np.concatenate((s_lo, g_lo)),
                                 np.concatenate((s_hi, g_hi)), length)
            fitted, ditches = both[:n], both[n:]
        pieces = np.empty(2 * n - 1)
        pieces[0::2] = fitted
        pieces[1::2] = ditches
        return cls(_blocks_from_pieces(pieces, np.zeros(n), length), length)

    @classmethod
    def stairs(cls, seed, length=DEFAULT_LENGTH):
        """Stairs up and then down between two level landings (paper Sec. 5.2).

        A start landing at height 0 (at least ``FIRST_BLOCK_MIN`` long),
        ``STAIRS_COUNT`` touching stairs of length in ``STAIR_LENGTH`` going up
        ``STAIRS_UP`` rises and then down, and an end landing at height 0 (at
        least ``LAST_BLOCK_MIN``). Rises are uniform in ``STAIR_RISE``; the
        drops are a shuffled permutation of the rises, so the end landing is
        back at height 0. The landings take the rest of ``length``, split at
        random; the stairs are shortened by bounded redistribution only when
        the landings would not get their minimum lengths.

        Parameters
        ----------
        seed : int
            Seed of ``numpy.random.default_rng``.
        length : float
            Terrain length.
        """
        seed = _check_seed(seed)
        n = STAIRS_COUNT
        landing_min = FIRST_BLOCK_MIN + LAST_BLOCK_MIN
        length = _check_length(length, "stairs", n * STAIR_LENGTH[0] + landing_min)
        rng = np.random.default_rng(seed)
        lo = np.full(n, STAIR_LENGTH[0])
        hi = np.full(n, STAIR_LENGTH[1])
        treads = rng.uniform(lo, hi)
        if treads.sum() > length - landing_min:
            treads = _fit_to_total(treads, lo, hi, length - landing_min)
        extra = max(length - landing_min - treads.sum(), 0.0)
        split = rng.uniform()
        rises = rng.uniform(STAIR_RISE[0], STAIR_RISE[1], size=STAIRS_UP)
        drops = rng.permutation(rises)
        n_down = n - STAIRS_UP          # stairs after the top one
        if n_down != STAIRS_UP - 1:
            raise AssertionError("STAIRS_UP must leave one drop per stair after the top one")
        up = np.cumsum(rises)
        # heights on the way down as tail sums of the drops, so the last stair
        # is exactly one drop above the end landing
        down = np.cumsum(drops[::-1])[::-1][1:]
        heights = np.concatenate(([0.0], up, down, [0.0]))
        pieces = np.zeros(2 * (n + 2) - 1)
        pieces[0] = FIRST_BLOCK_MIN + split * extra
        pieces[2:2 * n + 1:2] = treads
        pieces[-1] = LAST_BLOCK_MIN + (1.0 - split) * extra
        return cls(_blocks_from_pieces(pieces, heights, length), length)

    @classmethod
    def mixed(cls, seed, length=DEFAULT_LENGTH):
        """Stones, ditches and stair edges in a random mix (paper Sec. 5.3).

        Blocks of length in ``MIXED_BLOCK_LENGTH`` (the first at least
        ``FIRST_BLOCK_MIN`` and at height 0, the last at least
        ``LAST_BLOCK_MIN``), joined either by a stair edge (probability
        ``MIXED_STAIR_PROBABILITY``, the blocks touch and the height changes by
        ``MIXED_RISE`` up or down) or by a ditch of length in
        ``MIXED_DITCH_LENGTH`` (the height across it stays or changes by
        ``MIXED_RISE``). Heights stay in ``MIXED_LEVELS``, and the last block
        is back at height 0 so the paper's final condition (apex height back
        to its start value) stays reachable. Blocks are drawn until they
        cover ``length``, then all lengths are fitted to it by bounded
        redistribution.

        Parameters
        ----------
        seed : int
            Seed of ``numpy.random.default_rng``.
        length : float
            Terrain length.
        """
        seed = _check_seed(seed)
        length = _check_length(length, "mixed", FIRST_BLOCK_MIN + LAST_BLOCK_MIN)
        rng = np.random.default_rng(seed)
        for _ in range(MIXED_ATTEMPTS):
            terrain = cls._draw_mixed(rng, length)
            if terrain is not None:
                return terrain
        raise SurrogateHopError(
            f"mixed: could not draw a terrain of length {length:g}; use a longer length")

    @classmethod
    def _draw_mixed(cls, rng, length):
        """One attempt of :meth:`mixed`; None when the draw cannot fit."""
        b_lo, b_hi = MIXED_BLOCK_LENGTH
        g_lo, g_hi = MIXED_DITCH_LENGTH
        blocks = [rng.uniform(FIRST_BLOCK_MIN, b_hi)]
        gaps, is_stair = [], []
        total = blocks[0]
        while total < length:
            stair = bool(rng.uniform() < MIXED_STAIR_PROBABILITY)
            gap = 0.0 if stair else rng.uniform(g_lo, g_hi)
            block = rng.uniform(b_lo, b_hi)
            is_stair.append(stair)
            gaps.append(gap)
            blocks.append(block)
            total += gap + block
        n = len(blocks)
        levels = cls._mixed_levels(rng, is_stair)
        if levels is None:
            return None
        lo = np.full(n, b_lo)
        hi = np.full(n, b_hi)
        lo[0] = FIRST_BLOCK_MIN
        lo[-1] = max(LAST_BLOCK_MIN, b_lo)   # n >= 2: length > the first block's maximum
        stair = np.array(is_stair, dtype=bool)
        # stair junctions have zero width and are not adjusted
        pieces_x = np.concatenate((blocks, np.asarray(gaps)[~stair]))
        pieces_lo = np.concatenate((lo, np.full((~stair).sum(), g_lo)))
        pieces_hi = np.concatenate((hi, np.full((~stair).sum(), g_hi)))
        fitted = _fit_to_total(pieces_x, pieces_lo, pieces_hi, length)
        if fitted is None:
            return None
        gap_arr = np.zeros(n - 1)
        gap_arr[~stair] = fitted[n:]
        pieces = np.empty(2 * n - 1)
        pieces[0::2] = fitted[:n]
        pieces[1::2] = gap_arr
        heights = np.array([MIXED_LEVELS[k] for k in levels])
        return cls(_blocks_from_pieces(pieces, heights, length), length)

    @staticmethod
    def _mixed_levels(rng, is_stair):
        """Height levels (indices into MIXED_LEVELS) from 0 back to 0.

        A stair edge must change the level by one; a ditch may keep it or
        change it by one. A backward pass marks the levels from which the
        end is still reachable, the forward pass picks uniformly among the
        moves that keep it reachable. None when no such path exists.
        """
        top = len(MIXED_LEVELS) - 1
        n = len(is_stair) + 1
        reach = np.zeros((n, top + 1), dtype=bool)
        reach[-1, 0] = True
        moves = [(-1, 1) if s else (-1, 0, 1) for s in is_stair]
        for j in range(n - 2, -1, -1):
            for lev in range(top + 1):
                reach[j, lev] = any(0 <= lev + m <= top and reach[j + 1, lev + m]
                                    for m in moves[j])
        if not reach[0, 0]:
            return None
        levels = [0]
        for j in range(n - 1):
            lev = levels[-1]
            ok = [lev + m for m in moves[j] if 0 <= lev + m <= top and reach[j + 1, lev + m]]
            levels.append(ok[int(rng.integers(len(ok)))])
        return levels

    @classmethod
    def generate(cls, kind, seed=0, length=DEFAULT_LENGTH):
        """A terrain from the registry :data:`GENERATORS` by its CLI name.

        Parameters
        ----------
        kind : str
            One of ``GENERATORS`` ("stones", "stairs", "mixed", "flat").
        seed : int
            Seed (ignored by "flat").
        length : float
            Terrain length.
        """
        try:
            make = GENERATORS[kind]
        except (KeyError, TypeError):
            raise SurrogateHopError(
                f"unknown terrain kind {kind!r}; choose one of {', '.join(sorted(GENERATORS))}"
            ) from None
        return make(seed, length)

    # -- files -------------------------------------------------------------
    def to_dict(self):
        """``{"blocks": [[x_left, x_right, height], ...], "length": D}`` (plain Python)."""
        return {"blocks": self._blocks.tolist(), "length": self._length}

    @classmethod
    def from_dict(cls, d):
        """A terrain from :meth:`to_dict` output; "length" may be omitted.

        Raises
        ------
        SurrogateHopError
            If ``d`` is not a mapping, lacks "blocks", has unknown keys, or
            holds values that are not a valid terrain.
        """
        if not isinstance(d, dict):
            raise SurrogateHopError(
                f"a terrain must be a JSON object with keys 'blocks' and 'length', "
                f"got {type(d).__name__}")
        unknown = set(d) - {"blocks", "length"}
        if unknown:
            raise SurrogateHopError(
                f"unknown terrain key(s) {sorted(map(str, unknown))}; "
                "allowed keys are 'blocks' and 'length'")
        if "blocks" not in d:
            raise SurrogateHopError(
                "terrain is missing the key 'blocks' (a list of [x_left, x_right, height])")
        length = d.get("length")
        if length is not None:
            length = checks.real_number(length, "terrain 'length'", 0.0, LENGTH_MAX,
                                        lo_open=True, hint="a positive length in leg lengths")
        blocks = d["blocks"]
        if not isinstance(blocks, (list, tuple, np.ndarray)):
            raise SurrogateHopError(
                f"terrain 'blocks' must be a list of [x_left, x_right, height], got {blocks!r}")
        if len(blocks) > BLOCKS_MAX:
            raise SurrogateHopError(
                f"a terrain may have at most {BLOCKS_MAX} blocks, got {len(blocks)}")
        rows = []
        for i, row in enumerate(blocks):
            if (not isinstance(row, (list, tuple, np.ndarray)) or len(row) != 3
                    or any(isinstance(v, bool) or not isinstance(v, numbers.Real) for v in row)):
                raise SurrogateHopError(
                    f"terrain block {checks.shown(row)} is not a list of three numbers "
                    "[x_left, x_right, height]")
            try:
                rows.append([float(v) for v in row])
            except OverflowError:   # JSON reads a 400-digit number as an int
                raise SurrogateHopError(
                    f"terrain block {i} {checks.shown(row)} holds a number too large for a "
                    f"float; block ends must lie in [0, {LENGTH_MAX:g}]") from None
        return cls(rows, length)

    def to_json(self, path):
        """Write :meth:`to_dict` as JSON to ``path``."""
        try:
            with open(path, "w", encoding="utf-8") as f:
                json.dump(self.to_dict(), f, indent=1)
                f.write("\n")
        except OSError as e:
            raise SurrogateHopError(f"cannot write terrain file {str(path)!r}: {e.strerror}; "
                                    "check that the folder exists and is writable") from None

    @classmethod
    def from_json(cls, path):
        """Read a terrain written by :meth:`to_json` (or by hand).

        Raises
        ------
        SurrogateHopError
            If the file is missing or unreadable, is not JSON, or does not
            describe a valid terrain.
        """
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read(JSON_BYTES_MAX + 1)
        except FileNotFoundError:
            raise SurrogateHopError(f"terrain file {str(path)!r} not found; check the path") from None
        except IsADirectoryError:
            raise SurrogateHopError(f"terrain file {str(path)!r} is a folder; give a .json "
                                    "file") from None
        except (OSError, UnicodeDecodeError, TypeError) as e:
            raise SurrogateHopError(f"cannot read terrain file {str(path)!r}: {e}") from None
        if len(text) > JSON_BYTES_MAX:
            raise SurrogateHopError(f"terrain file {str(path)!r} is over "
                                    f"{JSON_BYTES_MAX / 1e6:g} MB; a terrain of "
                                    f"{BLOCKS_MAX} blocks takes well under 1 MB")
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise SurrogateHopError(
                f"terrain file {str(path)!r} is not valid JSON ({e.msg} at line {e.lineno}); "
                'expected {"blocks": [[x_left, x_right, height], ...], "length": L}') from None
        except (ValueError, RecursionError) as e:   # e.g. an integer of over 4300 digits
            raise SurrogateHopError(f"terrain file {str(path)!r} cannot be read as a "
                                    f"terrain: {checks.shown(str(e), 120)}") from None
        try:
            return cls.from_dict(d)
        except SurrogateHopError as e:
            raise SurrogateHopError(f"terrain file {str(path)!r}: {e}") from None

    # -- true geometry -----------------------------------------------------
    def height(self, x):
        """True terrain height under ``x``.

        Parameters
        ----------
        x : float or array_like, shape (...)

        Returns
        -------
        float or ndarray, shape (...)
            The height of the block under ``x``; at a point shared by two
            touching blocks the higher one; NaN in a ditch, outside the
            blocks, and for NaN ``x``.
        """
        xa, scalar = _as_points(x)
        xl, xr, h = self._blocks[:, 0], self._blocks[:, 1], self._blocks[:, 2]
        m = xl.shape[0]
        j = np.searchsorted(xl, xa, side="right") - 1
        jc = np.clip(j, 0, m - 1)
        out = np.full(xa.shape, np.nan)
        inside = (j >= 0) & (xa <= xr[jc])
        out[inside] = h[jc[inside]]
        # a point shared by blocks j-1 and j (x == xr[j-1] == xl[j])
        jp = np.clip(j - 1, 0, m - 1)
        shared = (j >= 1) & (xa <= xr[jp])
        out[shared] = np.maximum(out[shared], h[jp[shared]])
        return float(out) if scalar else out

    def edges(self):
        """ndarray, shape (e,): x of every edge (every distinct block end), sorted.

        After merging every block end is an edge: a ditch edge, a stair edge
        (shared by two blocks, listed once) or an end of the terrain.
        """
        return np.unique(self._blocks[:, :2].ravel())

    def _compute_safe_intervals(self):
        a, b = self._blocks[:, 0], self._blocks[:, 1]
        keep = b - a > 2.0 * EDGE_MARGIN
        return np.column_stack((a[keep] + EDGE_MARGIN, b[keep] - EDGE_MARGIN)).reshape(-1, 2)

    def safe_intervals(self):
        """ndarray, shape (k, 2): the safe foothold intervals [left, right].

        Each block top minus ``EDGE_MARGIN`` at both ends (every block end is
        an edge); a block no longer than two margins gives none. The cost is
        zero exactly on these (closed) intervals.
        """
        return self._safe.copy()

    def is_safe_foothold(self, x):
        """Whether ``x`` lies in a safe foothold interval.

        Parameters
        ----------
        x : float or array_like, shape (...)

        Returns
        -------
        bool or ndarray of bool, shape (...)
        """
        xa, scalar = _as_points(x)
        if self._safe.shape[0] == 0:
            out = np.zeros(xa.shape, dtype=bool)
        else:
            left, right = self._safe[:, 0], self._safe[:, 1]
            j = np.searchsorted(left, xa, side="right") - 1
            out = (j >= 0) & (xa <= right[np.clip(j, 0, len(right) - 1)])
        return bool(out) if scalar else out

    # -- the planner's smooth view -----------------------------------------
    def _build_smooth_height_pp(self):
        """pchip through two knots per block top, pulled in from each end.

        Each block contributes two knots at its height, ``SMOOTH_HALF_WIDTH``
        inside its ends (a quarter of its length if shorter), so every knot
        has a neighbour of equal value: pchip then sets every knot slope to
        zero, which makes the fit exactly flat on each top, a monotone
        smoothstep across each edge and ditch, and local (a piece depends on
        its two knots only, so a cropped terrain agrees with the full one).
        """
        a, b, h = self._blocks[:, 0], self._blocks[:, 1], self._blocks[:, 2]
        delta = np.minimum(SMOOTH_HALF_WIDTH, (b - a) / 4.0)
        knots = np.column_stack((a + delta, b - delta)).ravel()
        values = np.repeat(h, 2)
        fit = PchipInterpolator(knots, values)
        return _frozen(fit.x), _frozen(fit.c)

    def _build_cost_pp(self):
        """Exact piecewise cubic of the terrain cost (see :func:`_ramp`).

        Break points sit at the safe interval ends, at ``COST_RAMP`` from
        them, and at the middle of each forbidden interval; each piece is a
        single cubic there, so cubic Hermite interpolation of the exact
        values and slopes at the breaks reproduces it exactly and C^1.
        """
        safe = self._safe
        if safe.shape[0] == 0:
            # nowhere to stand: the whole terrain is forbidden
            x0, x1 = float(self._blocks[0, 0]), float(self._blocks[-1, 1])
            return (_frozen([x0, x1]), _frozen([[0.0], [0.0], [0.0], [COST_HIGH]]))
        pts = []   # (x, C, dC/dx)

        def rising_from(anchor, direction, half_width):
            # points of one side of a forbidden interval, d = direction*(x - anchor)
            w = min(COST_RAMP, half_width)
            for d in ((w, half_width) if w < half_width else (half_width,)):
                value, slope = _ramp(d, half_width)
                pts.append((anchor + direction * d, value, direction * slope))

        rising_from(safe[0, 0], -1.0, COST_END_HALF_WIDTH)
        for k in range(safe.shape[0]):
            left, right = float(safe[k, 0]), float(safe[k, 1])
            pts.append((left, 0.0, 0.0))
            pts.append((right, 0.0, 0.0))
            if k + 1 < safe.shape[0]:
                nxt = float(safe[k + 1, 0])
                half = 0.5 * (nxt - right)
                w = min(COST_RAMP, half)
                if w < half:
                    value, slope = _ramp(w, half)
                    pts.append((right + w, value, slope))
                    pts.append((nxt - w, value, -slope))
                pts.append((0.5 * (right + nxt), COST_HIGH, 0.0))
        rising_from(safe[-1, 1], 1.0, COST_END_HALF_WIDTH)
        pts.sort()
        x = np.array([p[0] for p in pts])
        if not np.all(np.diff(x) > 0.0):
            raise AssertionError("terrain cost breaks must be strictly increasing")
        values = np.array([p[1] for p in pts])
        spline = CubicHermiteSpline(x, values, [p[2] for p in pts])
        coefs = np.array(spline.c)
        falling_to_zero = (values[1:] == 0.0) & (values[:-1] > 0.0)
        coefs[3, falling_to_zero] += COST_ROUNDING_GUARD
        return _frozen(spline.x), _frozen(coefs)

    def smooth_height(self, x, nu=0):
        """Smoothed height h(x) (nu = 0) or its slope h'(x) (nu = 1).

        A monotone piecewise-cubic Hermite fit of the block profile: exactly
        the block height on each top farther than ``SMOOTH_HALF_WIDTH`` from
        its ends, a monotone S-curve across each stair edge and each ditch
        (between the neighbouring tops), constant outside the blocks.

        Parameters
        ----------
        x : float or array_like, shape (...)
        nu : {0, 1}

        Returns
        -------
        float or ndarray, shape (...)
        """
        return _evaluate(self._smooth_pp, x, nu)

    def cost(self, x, nu=0):
        """Terrain cost C(x) (nu = 0) or its slope C'(x) (nu = 1).

        Zero on the safe footholds (:meth:`safe_intervals`). In each forbidden
        interval between two of them, with d the distance to the nearer safe
        point and L the interval's half-width,
        ``C = COST_STEEP s(min(d/w, 1)) + (COST_HIGH - COST_STEEP) s(min(d/L, 1))``,
        ``s(r) = 3 r^2 - 2 r^3``, ``w = min(COST_RAMP, L)``: C^1, never
        negative, strictly increasing in d up to the middle where it is
        ``COST_HIGH``, so its slope pushes a foothold toward the nearer safe
        side. Before the first and after the last safe foothold the same
        formula with ``L = COST_END_HALF_WIDTH``, constant ``COST_HIGH``
        beyond.

        Parameters
        ----------
        x : float or array_like, shape (...)
        nu : {0, 1}

        Returns
        -------
        float or ndarray, shape (...)
        """
        return _evaluate(self._cost_pp, x, nu)

    # -- what a planner with a preview window sees -------------------------
    def crop(self, x_from, x_to):
        """The terrain as a planner previewing the window [x_from, x_to] sees it.

        Nothing beyond ``x_to`` exists: blocks starting at or after ``x_to``
        are dropped and a block cut by ``x_to`` keeps its part inside (its
        cut end becomes an edge). Coordinates stay absolute and the length is
        ``min(x_to, self.length)``. Behind the window only the context the
        window's values depend on is kept: whole blocks from the one holding
        the last safe foothold that starts at or before ``x_from`` (or from
        the first block when there is none). Blocks are not cut at
        ``x_from``: a cut there would invent an edge, and a forbidden zone
        straddling ``x_from`` depends on where the safe foothold behind it
        ends.

        Consequently, for ``x_from <= x <= S``, S the right end of the crop's
        last safe interval, the crop's ``cost``, ``smooth_height`` and
        ``height`` equal the full terrain's. When ``x_to`` cuts a block top
        more than ``2 * EDGE_MARGIN`` from the top's left end,
        ``S = x_to - EDGE_MARGIN``. Beyond S the crop is forbidden: the
        planner cannot see a safe foothold there.

        Parameters
        ----------
        x_from, x_to : float
            Window, ``x_from < x_to``.

        Returns
        -------
        Terrain

        Raises
        ------
        SurrogateHopError
            If the window is empty or not finite, or holds no block.
        """
        try:
            x_from, x_to = float(x_from), float(x_to)
        except (TypeError, ValueError):
            raise SurrogateHopError("crop window ends must be numbers") from None
        if not (math.isfinite(x_from) and math.isfinite(x_to)) or not x_from < x_to:
            raise SurrogateHopError(
                f"crop window [{x_from:g}, {x_to:g}] must be finite with x_from < x_to")
        b = np.array(self._blocks)
        first = 0
        safe = self._safe
        if safe.shape[0] and safe[0, 0] <= x_from:
            k = int(np.searchsorted(safe[:, 0], x_from, side="right")) - 1
            # the block holding safe interval k
            first = int(np.searchsorted(b[:, 0], safe[k, 0], side="right")) - 1
        b = b[first:]
        b = b[b[:, 0] < x_to - TOUCH_TOLERANCE]   # a sliver at x_to is no block
        if b.shape[0] == 0:
            raise SurrogateHopError(
                f"crop window [{x_from:g}, {x_to:g}] holds no block; widen the window")
        b[-1, 1] = min(b[-1, 1], x_to)
        return Terrain(b, min(x_to, self._length))


# ---------------------------------------------------------------------------

def _flat(seed, length=DEFAULT_LENGTH):
    """Level ground; the seed is checked like every seed (a uniform signature)
    and otherwise ignored."""
    _check_seed(seed)
    return Terrain.flat(length)


GENERATORS = {
    "stones": Terrain.stepping_stones,
    "stairs": Terrain.stairs,
    "mixed": Terrain.mixed,
    "flat": _flat,
}
"""CLI name -> ``f(seed, length)`` returning a Terrain. Register new kinds here."""
