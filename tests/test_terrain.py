"""Tests of surrogate_hop.terrain: validation, generators, files, true height,
the planner's smoothed height and terrain cost, the ppval kernel, and crop.

Expectations are computed here from the specification (docs/model.md, section 6, and
the module's stated constants), not read back from the code under test.
"""
import json
import math

import numpy as np
import pytest
from scipy.interpolate import PPoly

from surrogate_hop.errors import SurrogateHopError
from surrogate_hop.terrain import GENERATORS, Terrain, ppval

SEEDS = range(200)
TOL = 1e-9            # rounding allowance for lengths built from sums
MARGIN = 0.1          # EDGE_MARGIN as specified
HALF_WIDTH = 0.05     # SMOOTH_HALF_WIDTH as specified
RAMP = 0.05           # COST_RAMP as specified
END_HALF_WIDTH = 1.0  # open-ended forbidden zones, as documented


def _hand():
    """A ditch (2, 3), a stair edge down at x = 5, and a trailing ditch (7, 8)."""
    return Terrain([[0.0, 2.0, 0.0], [3.0, 5.0, 0.3], [5.0, 7.0, 0.1]], length=8.0)


def _s(r):
    return 3 * r ** 2 - 2 * r ** 3


def _ref_safe(blocks):
    """Safe intervals straight from the spec: each top minus the margin at both ends."""
    return [(a + MARGIN, b - MARGIN) for a, b, _ in blocks if b - a > 2 * MARGIN]


def _ref_cost(blocks, x):
    """The stated cost formula, point by point, from the safe intervals."""
    safe = _ref_safe(blocks)
    out = np.empty(len(x))
    for i, xi in enumerate(x):
        if any(l <= xi <= r for l, r in safe):
            out[i] = 0.0
            continue
        rights = [r for l, r in safe if r < xi]
        lefts = [l for l, r in safe if l > xi]
        if rights and lefts:
            r, l = max(rights), min(lefts)
            half = (l - r) / 2
            d = min(xi - r, l - xi)
        elif lefts:
            half, d = END_HALF_WIDTH, min(lefts) - xi
        else:
            half, d = END_HALF_WIDTH, xi - max(rights)
        w = min(RAMP, half)
        out[i] = 9 * _s(min(d / w, 1)) + 1 * _s(min(d / half, 1))
    return out


def _gaps(blocks):
    return blocks[1:, 0] - blocks[:-1, 1]


# ---------------------------------------------------------------------------
# Construction and validation

@pytest.mark.parametrize("blocks, length, words", [
    ([0.0, 1.0, 0.0], None, "shape"),
    ([[0.0, 1.0]], None, "shape"),
    (np.zeros((0, 3)), None, "at least one block"),
    ([[0.0, np.nan, 0.0]], None, "non-finite"),
    ([[0.0, 1.0, np.inf]], None, "non-finite"),
    ([[0.0, 1.0, 0.0], [2.0, 2.0, 0.0]], None, "non-positive length"),
    ([[0.0, 1.0, 0.0], [3.0, 2.5, 0.0]], None, "non-positive length"),
    ([[2.0, 3.0, 0.0], [0.0, 1.0, 0.0]], None, "not sorted"),
    ([[0.0, 2.0, 0.0], [1.5, 3.0, 0.2]], None, "overlap"),
    ([[0.0, 2.0, 0.0], [2.0 - 1e-9, 3.0, 0.2]], None, "overlap"),
    ([[-0.5, 2.0, 0.0]], None, "< 0"),
    ([[0.0, 2.0, 0.0]], 1.5, "shorter than the last block"),
    ([[0.0, 2.0, 0.0]], float("nan"), "finite"),
    ([[0.0, 2.0, 0.0]], "long", "number"),
    ([["a", 2.0, 0.0]], None, "numbers"),
    ([[0.0, 1.0, 0.0], [2.0, 3.0]], None, "numbers"),
])
def test_invalid_terrains_raise_useful_errors(blocks, length, words):
    with pytest.raises(SurrogateHopError, match=words):
        Terrain(blocks, length)


def test_blocks_are_float_c_contiguous_read_only_and_length_defaults():
    terr = Terrain([[0, 2, 0], [3, 5, 1]])
    assert terr.blocks.dtype == np.float64 and terr.blocks.flags.c_contiguous
    assert terr.length == 5.0
    with pytest.raises(ValueError):
        terr.blocks[0, 0] = 1.0
    for arr in (*terr.smooth_height_pp, *terr.cost_pp):
        assert arr.dtype == np.float64 and arr.flags.c_contiguous and not arr.flags.writeable


def test_touching_blocks_of_one_height_merge_and_near_touching_snap():
    merged = Terrain([[0.0, 1.0, 0.2], [1.0, 2.5, 0.2], [3.0, 4.0, 0.2]])
    np.testing.assert_array_equal(merged.blocks, [[0.0, 2.5, 0.2], [3.0, 4.0, 0.2]])
    snapped = Terrain([[0.0, 1.0, 0.0], [1.0 + 5e-13, 2.0, 0.3]])
    assert snapped.blocks[1, 0] == snapped.blocks[0, 1] == 1.0
    stair = Terrain([[0.0, 1.0, 0.0], [1.0, 2.0, 0.3]])
    assert stair.blocks.shape == (2, 3)


def test_equality_hash_and_repr():
    a = Terrain([[0.0, 2.0, 0.0], [3.0, 5.0, 0.1]], 6.0)
    b = Terrain([[0, 2, 0], [3, 5, 0.1]], 6)
    assert a == b and hash(a) == hash(b)
    assert a != Terrain([[0.0, 2.0, 0.0], [3.0, 5.0, 0.1]], 7.0)
    assert a != Terrain([[0.0, 2.0, 0.0], [3.0, 5.0, 0.2]], 6.0)
    assert eval(repr(a), {"Terrain": Terrain}) == a


# ---------------------------------------------------------------------------
# Generators

def _check_span(terr, length):
    b = terr.blocks
    assert terr.length == length
    assert b[0, 0] == 0.0 and b[-1, 1] == length
    assert np.all(b[:, 1] > b[:, 0])
    assert np.all(np.diff(b[:, 0]) > 0)
    assert np.all(_gaps(b) >= 0.0)


@pytest.mark.parametrize("length", [22.0, 16.0, 30.0])
def test_stepping_stones_ranges(length):
    for seed in SEEDS if length == 22.0 else range(20):
        terr = Terrain.stepping_stones(seed, length)
        b = terr.blocks
        _check_span(terr, length)
        stones = b[:, 1] - b[:, 0]
        ditches = _gaps(b)
        assert b.shape == (9, 3)
        assert np.all(b[:, 2] == 0.0)
        assert np.all((stones >= 0.7 - TOL) & (stones <= 3.0 + TOL)), (seed, stones)
        assert stones[0] >= 2.0 - TOL and stones[-1] >= 1.5 - TOL
        assert ditches.shape == (8,)
        assert np.all((ditches >= 0.8 - TOL) & (ditches <= 1.3 + TOL)), (seed, ditches)
        assert math.isclose(stones.sum() + ditches.sum(), length, abs_tol=1e-12)


@pytest.mark.parametrize("length", [22.0, 15.0, 30.0])
def test_stairs_ranges(length):
    for seed in SEEDS if length == 22.0 else range(20):
        terr = Terrain.stairs(seed, length)
        b = terr.blocks
        _check_span(terr, length)
        assert b.shape == (11, 3)
        assert np.all(_gaps(b) == 0.0), "landings and stairs touch"
        assert b[0, 2] == 0.0 and b[-1, 2] == 0.0
        lengths = b[:, 1] - b[:, 0]
        assert lengths[0] >= 2.0 - TOL and lengths[-1] >= 1.5 - TOL
        treads = lengths[1:-1]
        assert np.all((treads >= 1.2 - TOL) & (treads <= 2.1 + TOL)), (seed, treads)
        steps = np.diff(b[:, 2])
        rises, drops = steps[:5], -steps[5:]
        assert np.all((rises >= 0.1 - TOL) & (rises <= 0.25 + TOL)), (seed, rises)
        assert np.all((drops >= 0.1 - TOL) & (drops <= 0.25 + TOL)), (seed, drops)
        np.testing.assert_allclose(np.sort(drops), np.sort(rises), atol=1e-12)


def test_stairs_drops_are_shuffled_not_mirrored():
    mirrored = sum(np.allclose(-np.diff(t.blocks[:, 2])[5:], np.diff(t.blocks[:, 2])[:5][::-1])
                   for t in (Terrain.stairs(s) for s in range(50)))
    assert mirrored < 10


@pytest.mark.parametrize("length", [22.0, 8.0, 40.0])
def test_mixed_ranges(length):
    saw_ditch = saw_stair = saw_both = 0
    for seed in SEEDS if length == 22.0 else range(30):
        terr = Terrain.mixed(seed, length)
        b = terr.blocks
        _check_span(terr, length)
        lengths = b[:, 1] - b[:, 0]
        assert np.all((lengths >= 0.7 - TOL) & (lengths <= 3.0 + TOL)), (seed, lengths)
        assert lengths[0] >= 2.0 - TOL and b[0, 2] == 0.0
        assert lengths[-1] >= 1.5 - TOL
        assert b[-1, 2] == 0.0, "ends at height 0 so the start apex height is reachable"
        assert np.all((b[:, 2] >= 0.0) & (b[:, 2] <= 0.6 + 1e-12))
        np.testing.assert_allclose(b[:, 2] / 0.2, np.round(b[:, 2] / 0.2), atol=1e-9)
        gaps = _gaps(b)
        dh = np.abs(np.diff(b[:, 2]))
        stair = gaps == 0.0
        ditch = ~stair
        assert np.all((gaps[ditch] >= 0.5 - TOL) & (gaps[ditch] <= 1.2 + TOL)), (seed, gaps)
        np.testing.assert_allclose(dh[stair], 0.2, atol=1e-12)
        assert np.all(np.isclose(dh[ditch], 0.0, atol=1e-12) | np.isclose(dh[ditch], 0.2, atol=1e-12))
        saw_ditch += ditch.any()
        saw_stair += stair.any()
        saw_both += ditch.any() and stair.any()
    assert saw_both > 0.5 * (saw_ditch + saw_stair) / 2, "a random mix of both kinds"


def test_flat():
    terr = Terrain.flat()
    np.testing.assert_array_equal(terr.blocks, [[0.0, 22.0, 0.0]])
    assert terr.length == 22.0
    assert Terrain.flat(5.0).blocks[0, 1] == 5.0


@pytest.mark.parametrize("kind", ["stones", "stairs", "mixed"])
def test_generators_reproducible_and_seed_dependent(kind):
    terrains = [Terrain.generate(kind, seed) for seed in SEEDS]
    again = [GENERATORS[kind](seed, 22.0) for seed in SEEDS]
    assert terrains == again
    assert len({t.blocks.tobytes() for t in terrains}) == len(terrains)


def test_generate_registry():
    assert set(GENERATORS) == {"stones", "stairs", "mixed", "flat"}
    assert Terrain.generate("stones", 3) == Terrain.stepping_stones(3)
    assert Terrain.generate("stairs", 4, 20.0) == Terrain.stairs(4, 20.0)
    assert Terrain.generate("mixed", 5) == Terrain.mixed(5)
    assert Terrain.generate("flat", seed=7, length=9.0) == Terrain.flat(9.0)
    with pytest.raises(SurrogateHopError, match="unknown terrain kind 'hills'.*flat, mixed, stairs, stones"):
        Terrain.generate("hills")


@pytest.mark.parametrize("make, args, words", [
    (Terrain.stepping_stones, (-1,), "seed"),
    (Terrain.stepping_stones, (1.5,), "seed"),
    (Terrain.stairs, (True,), "seed"),
    (Terrain.mixed, ("0",), "seed"),
    (Terrain.stepping_stones, (0, 10.0), "length in"),
    (Terrain.stepping_stones, (0, 50.0), "length in"),
    (Terrain.stairs, (0, 12.0), "length"),
    (Terrain.mixed, (0, 3.0), "length"),
    (Terrain.flat, (-1.0,), "positive"),
    (Terrain.flat, (float("inf"),), "finite"),
])
def test_generator_argument_errors(make, args, words):
    with pytest.raises(SurrogateHopError, match=words):
        make(*args)


# ---------------------------------------------------------------------------
# JSON

def test_json_round_trip(tmp_path):
    for terr in (_hand(), Terrain.mixed(11), Terrain.stairs(2)):
        path = tmp_path / "t.json"
        terr.to_json(path)
        raw = json.loads(path.read_text())
        assert set(raw) == {"blocks", "length"}
        assert raw["blocks"] == terr.blocks.tolist() and raw["length"] == terr.length
        assert Terrain.from_json(path) == terr
        assert Terrain.from_dict(terr.to_dict()) == terr


@pytest.mark.parametrize("text, words", [
    ("{not json", "not valid JSON"),
    ("[[0, 1, 0]]", "JSON object"),
    ('{"length": 3}', "missing the key 'blocks'"),
    ('{"blocks": [[0, 1, 0]], "lenght": 3}', "unknown terrain key"),
    ('{"blocks": [[0, "x", 0]]}', "three numbers"),
    ('{"blocks": [[0, 1]]}', "three numbers"),
    ('{"blocks": 5}', "list"),
    ('{"blocks": [[0, 1, 0]], "length": "long"}', "must be a number"),
    ('{"blocks": [[0, NaN, 0]]}', "non-finite"),
    ('{"blocks": [[0, 2, 0], [1, 3, 0]]}', "overlap"),
    ('{"blocks": [[0, 2, 0]], "length": 1}', "shorter"),
])
def test_from_json_bad_files(tmp_path, text, words):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(SurrogateHopError, match=words) as err:
        Terrain.from_json(path)
    assert "bad.json" in str(err.value)


def test_from_json_missing_file_and_unwritable_path(tmp_path):
    with pytest.raises(SurrogateHopError, match="not found"):
        Terrain.from_json(tmp_path / "nope.json")
    with pytest.raises(SurrogateHopError, match="cannot write"):
        _hand().to_json(tmp_path / "no_such_dir" / "t.json")
    assert Terrain.from_dict({"blocks": [[0, 2, 0]]}).length == 2.0


# ---------------------------------------------------------------------------
# True height, edges, safe intervals

def test_height_on_tops_ditches_shared_points_and_outside():
    terr = _hand()
    x = np.array([0.0, 1.0, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 7.5, -0.1, 8.5, np.nan])
    want = [0.0, 0.0, 0.0, np.nan, 0.3, 0.3, 0.3, 0.1, 0.1, np.nan, np.nan, np.nan, np.nan]
    np.testing.assert_array_equal(terr.height(x), want)
    assert isinstance(terr.height(1.0), float) and terr.height(1.0) == 0.0
    assert terr.height(np.ones((2, 3))).shape == (2, 3)
    # the higher block wins at a shared point, whichever side it is on
    up = Terrain([[0.0, 1.0, 0.0], [1.0, 2.0, 0.4]])
    assert up.height(1.0) == 0.4
    with pytest.raises(SurrogateHopError, match="number"):
        terr.height("here")


def test_height_on_generated_terrains_matches_blocks():
    rng = np.random.default_rng(0)
    for seed in range(20):
        terr = Terrain.mixed(seed)
        b = terr.blocks
        for a, c, h in b:
            x = rng.uniform(a + 1e-9, c - 1e-9, 50)
            assert np.all(terr.height(x) == h)
        for (a0, c0, _), (a1, c1, _) in zip(b[:-1], b[1:]):
            if a1 > c0:
                assert np.all(np.isnan(terr.height(rng.uniform(c0 + 1e-9, a1 - 1e-9, 20))))


def test_edges_and_safe_intervals():
    terr = _hand()
    np.testing.assert_array_equal(terr.edges(), [0.0, 2.0, 3.0, 5.0, 7.0])
    np.testing.assert_allclose(terr.safe_intervals(), [[0.1, 1.9], [3.1, 4.9], [5.1, 6.9]])
    short = Terrain([[0.0, 2.0, 0.0], [2.0, 2.15, 0.2], [2.15, 4.0, 0.0]])
    np.testing.assert_allclose(short.safe_intervals(), [[0.1, 1.9], [2.25, 3.9]])
    safe = terr.is_safe_foothold([0.05, 0.1, 1.0, 1.95, 2.5, 3.2, 4.95, 5.05, 6.9, 7.5])
    np.testing.assert_array_equal(safe, [0, 1, 1, 0, 0, 1, 0, 0, 1, 0])
    assert terr.is_safe_foothold(1.0) is True
    none = Terrain([[0.0, 0.15, 0.0]])
    assert none.safe_intervals().shape == (0, 2)
    assert not none.is_safe_foothold(0.07)
    assert np.all(none.cost(np.linspace(-1, 1, 11)) == 10.0)


# ---------------------------------------------------------------------------
# Smoothed height

def _tops_and_transitions(terr):
    b = terr.blocks
    d = np.minimum(HALF_WIDTH, (b[:, 1] - b[:, 0]) / 4)
    return b, d


@pytest.mark.parametrize("terr", [_hand(), Terrain.stairs(1), Terrain.mixed(2),
                                  Terrain.stepping_stones(3), Terrain.flat()])
def test_smooth_height_flat_on_tops_and_smoothstep_across_edges(terr):
    b, d = _tops_and_transitions(terr)
    for (a, c, h), di in zip(b, d):
        x = np.linspace(a + HALF_WIDTH, c - HALF_WIDTH, 101)
        np.testing.assert_array_equal(terr.smooth_height(x), h)
        np.testing.assert_array_equal(terr.smooth_height(x, nu=1), 0.0)
    for i in range(len(b) - 1):
        k0, k1 = b[i, 1] - d[i], b[i + 1, 0] + d[i + 1]
        h0, h1 = b[i, 2], b[i + 1, 2]
        x = np.linspace(k0, k1, 401)
        hs = terr.smooth_height(x)
        # monotone between the neighbouring tops, no overshoot
        steps = np.diff(hs) * np.sign(h1 - h0)
        assert np.all(steps >= -1e-15)
        assert np.all((hs >= min(h0, h1) - 1e-15) & (hs <= max(h0, h1) + 1e-15))
        # a monotone Hermite piece with flat ends is the smoothstep
        np.testing.assert_allclose(hs, h0 + (h1 - h0) * _s((x - k0) / (k1 - k0)), atol=1e-12)
    # constant outside the blocks
    assert np.all(terr.smooth_height([-3.0, b[0, 0]]) == b[0, 2])
    assert np.all(terr.smooth_height([b[-1, 1], terr.length + 5.0]) == b[-1, 2])
    assert terr.smooth_height(-3.0, nu=1) == 0.0


def test_smooth_height_slope_matches_finite_differences():
    terr = Terrain.mixed(4)
    x = np.random.default_rng(1).uniform(-1, 23, 2000)
    h = 1e-6
    fd = (terr.smooth_height(x + h) - terr.smooth_height(x - h)) / (2 * h)
    np.testing.assert_allclose(terr.smooth_height(x, nu=1), fd, atol=1e-5)


def test_smooth_height_and_cost_reject_bad_nu():
    for f in (_hand().smooth_height, _hand().cost):
        with pytest.raises(SurrogateHopError, match="0 or 1"):
            f(1.0, nu=2)


# ---------------------------------------------------------------------------
# Terrain cost

COST_TERRAINS = [_hand(), Terrain([[0.0, 2.0, 0.0], [2.0, 2.15, 0.2], [2.15, 4.0, 0.0]]),
                 Terrain.stairs(5), Terrain.mixed(6), Terrain.mixed(7),
                 Terrain.stepping_stones(8), Terrain.flat(3.0)]


@pytest.mark.parametrize("terr", COST_TERRAINS)
def test_cost_matches_the_stated_formula(terr):
    x = np.concatenate((np.random.default_rng(2).uniform(-2.0, terr.length + 2.0, 3000),
                        terr.edges(), np.asarray(_ref_safe(terr.blocks)).ravel()))
    np.testing.assert_allclose(terr.cost(x), _ref_cost(terr.blocks, x), rtol=0, atol=1e-11)


@pytest.mark.parametrize("terr", COST_TERRAINS)
def test_cost_zero_on_safe_high_in_ditches_and_at_edges_never_negative(terr):
    b = terr.blocks
    for l, r in _ref_safe(b):
        assert np.all(terr.cost(np.linspace(l, r, 200)) == 0.0)
    centres = [(c0 + a1) / 2 for (_, c0, _), (a1, _, _) in zip(b[:-1], b[1:]) if a1 > c0]
    assert np.all(terr.cost(np.array(centres)) >= 9.0)
    assert np.all(terr.cost(terr.edges()) >= 9.0)     # ditch, stair and end edges
    x = np.linspace(-3.0, terr.length + 3.0, 400_001)
    c = terr.cost(x)
    assert np.all(c >= 0.0) and np.all(c <= 10.0 + 1e-12)
    # just left of a safe foothold the PPoly form cancels terms of size 10:
    # probe the last few hundred floats before every break
    near = [terr.cost_pp[0]]
    for _ in range(300):
        near.append(np.nextafter(near[-1], -np.inf))
    near = np.concatenate(near + [terr.cost_pp[0] + e for e in np.linspace(-1e-7, 1e-7, 401)])
    assert np.all(terr.cost(near) >= 0.0)


@pytest.mark.parametrize("terr", COST_TERRAINS)
def test_cost_is_c1_at_every_break(terr):
    breaks, coefs = terr.cost_pp
    assert coefs.shape == (4, breaks.size - 1)
    dx = np.diff(breaks)[:-1]
    left = coefs[:, :-1]
    value_left = ((left[0] * dx + left[1]) * dx + left[2]) * dx + left[3]
    slope_left = (3 * left[0] * dx + 2 * left[1]) * dx + left[2]
    np.testing.assert_allclose(value_left, coefs[3, 1:], atol=1e-9)
    np.testing.assert_allclose(slope_left, coefs[2, 1:], atol=1e-7 * np.abs(coefs[2]).max())
    # flat at both ends, so the flat extrapolation is C^1 too
    assert coefs[2, 0] == 0.0
    last = coefs[:, -1]
    t = breaks[-1] - breaks[-2]
    assert abs((3 * last[0] * t + 2 * last[1]) * t + last[2]) < 1e-9


@pytest.mark.parametrize("terr", COST_TERRAINS)
def test_cost_slope_matches_finite_differences(terr):
    breaks = terr.cost_pp[0]
    x = np.random.default_rng(3).uniform(-2.0, terr.length + 2.0, 4000)
    h = 1e-7
    x = x[np.min(np.abs(x[:, None] - breaks[None, :]), axis=1) > 10 * h]
    fd = (terr.cost(x + h) - terr.cost(x - h)) / (2 * h)
    np.testing.assert_allclose(terr.cost(x, nu=1), fd, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("terr", COST_TERRAINS)
def test_cost_slope_points_toward_the_nearer_safe_side(terr):
    safe = _ref_safe(terr.blocks)
    eps = 1e-6
    for (_, r), (l, _) in zip(safe[:-1], safe[1:]):
        mid = (r + l) / 2
        rising = np.linspace(r + eps, mid - eps, 300)
        falling = np.linspace(mid + eps, l - eps, 300)
        assert np.all(terr.cost(rising, nu=1) > 0.0)
        assert np.all(terr.cost(falling, nu=1) < 0.0)
        # strictly increasing with the distance to the nearer safe point
        assert np.all(np.diff(terr.cost(rising)) > 0.0)
        assert np.all(np.diff(terr.cost(falling)) < 0.0)
        assert terr.cost(mid) == pytest.approx(10.0, abs=1e-12)
    if safe:
        before = np.linspace(safe[0][0] - END_HALF_WIDTH + eps, safe[0][0] - eps, 200)
        after = np.linspace(safe[-1][1] + eps, safe[-1][1] + END_HALF_WIDTH - eps, 200)
        assert np.all(terr.cost(before, nu=1) < 0.0)
        assert np.all(terr.cost(after, nu=1) > 0.0)
        far = [safe[0][0] - END_HALF_WIDTH - 1.0, safe[-1][1] + END_HALF_WIDTH + 1.0]
        np.testing.assert_allclose(terr.cost(far), 10.0, atol=1e-12)


# ---------------------------------------------------------------------------
# ppval kernel

@pytest.mark.parametrize("which", ["cost_pp", "smooth_height_pp"])
def test_ppval_agrees_with_scipy_ppoly(which):
    for terr in (Terrain.mixed(9), Terrain.stairs(9), _hand()):
        breaks, coefs = getattr(terr, which)
        pp = PPoly(coefs, breaks, extrapolate=False)
        dpp = pp.derivative()
        x = np.random.default_rng(4).uniform(breaks[0], breaks[-1], 500)
        x = np.concatenate((x, breaks))
        got = np.array([ppval(breaks, coefs, xi, 0) for xi in x])
        slope = np.array([ppval(breaks, coefs, xi, 1) for xi in x])
        np.testing.assert_allclose(got, pp(x), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(slope, dpp(x), rtol=1e-11, atol=1e-9)
        # flat extrapolation: the end value, slope 0
        assert ppval(breaks, coefs, breaks[0] - 3.0, 0) == pytest.approx(pp(breaks[0]), abs=1e-15)
        assert ppval(breaks, coefs, breaks[-1] + 3.0, 0) == pytest.approx(pp(breaks[-1]), abs=1e-13)
        assert ppval(breaks, coefs, breaks[0] - 3.0, 1) == 0.0
        assert ppval(breaks, coefs, breaks[-1] + 3.0, 1) == 0.0
        assert math.isnan(ppval(breaks, coefs, math.nan, 0))
        # the vectorised methods and the scalar kernel agree
        method = terr.cost if which == "cost_pp" else terr.smooth_height
        xs = np.linspace(breaks[0] - 1.0, breaks[-1] + 1.0, 777)
        vec = method(xs)
        np.testing.assert_array_equal(vec, [method(float(xi)) for xi in xs])
        np.testing.assert_array_equal(vec, [ppval(breaks, coefs, xi, 0) for xi in xs])


def test_ppval_on_a_known_cubic():
    # p(x) = 2 (x-1)^3 - (x-1) + 4 on [1, 3]; 1 - x on [3, 4] local (x - 3)
    breaks = np.array([1.0, 3.0, 4.0])
    coefs = np.array([[2.0, 0.0], [0.0, 0.0], [-1.0, -1.0], [4.0, 18.0]])
    assert ppval(breaks, coefs, 2.0, 0) == 2 - 1 + 4
    assert ppval(breaks, coefs, 2.0, 1) == 6 - 1
    assert ppval(breaks, coefs, 3.5, 0) == 17.5
    assert ppval(breaks, coefs, 4.0, 0) == 17.0
    assert ppval(breaks, coefs, 9.0, 0) == 17.0
    assert ppval(breaks, coefs, 0.0, 0) == 4.0
    assert math.isnan(ppval(breaks, coefs, 2.0, 2))


# ---------------------------------------------------------------------------
# crop

def test_crop_on_hand_terrain():
    terr = _hand()
    np.testing.assert_array_equal(terr.crop(3.5, 6.0).blocks, [[3.0, 5.0, 0.3], [5.0, 6.0, 0.1]])
    assert terr.crop(3.5, 6.0).length == 6.0
    # window start in a ditch: the stone behind it is kept as context
    np.testing.assert_array_equal(terr.crop(2.5, 4.0).blocks, [[0.0, 2.0, 0.0], [3.0, 4.0, 0.3]])
    np.testing.assert_array_equal(terr.crop(0.05, 1.0).blocks, [[0.0, 1.0, 0.0]])
    # window end in a ditch: nothing beyond it
    np.testing.assert_array_equal(terr.crop(0.5, 2.7).blocks, [[0.0, 2.0, 0.0]])
    assert terr.crop(0.5, 2.7).length == 2.7
    assert terr.crop(4.0, 50.0).length == 8.0
    assert np.isnan(terr.crop(3.5, 6.0).height(6.5))
    assert terr.crop(3.5, 6.0).cost(6.0) >= 9.0


@pytest.mark.parametrize("args, words", [((3.0, 3.0), "x_from < x_to"),
                                         ((4.0, 3.0), "x_from < x_to"),
                                         ((np.nan, 3.0), "finite"),
                                         (("a", 3.0), "numbers")])
def test_crop_errors(args, words):
    with pytest.raises(SurrogateHopError, match=words):
        _hand().crop(*args)
    with pytest.raises(SurrogateHopError, match="no block"):
        Terrain([[1.0, 2.0, 0.0]], 3.0).crop(0.0, 0.5)


def test_crop_matches_full_terrain_inside_the_window():
    rng = np.random.default_rng(5)
    for seed in range(30):
        for terr in (Terrain.mixed(seed), Terrain.stepping_stones(seed), Terrain.stairs(seed)):
            full = terr.blocks
            for _ in range(4):
                x_from = rng.uniform(0.0, 20.0)
                x_to = x_from + rng.uniform(1.0, 6.0)
                crop = terr.crop(x_from, x_to)
                b = crop.blocks
                assert crop.length == min(x_to, terr.length)
                assert np.all(b[:, 1] <= x_to) and np.all(b[:, 0] < x_to)
                # every crop block is a full block, the last possibly cut at x_to
                idx = [int(np.flatnonzero(full[:, 0] == a)[0]) for a in b[:, 0]]
                assert idx == list(range(idx[0], idx[0] + len(idx)))
                np.testing.assert_array_equal(b[:-1], full[idx[:-1]])
                assert b[-1, 1] == min(full[idx[-1], 1], x_to)
                # nothing beyond x_to
                assert np.all(np.isnan(crop.height(np.linspace(x_to + 1e-9, x_to + 3, 20))))
                # the context behind x_from is the block of the last safe foothold
                # starting at or before x_from
                starts = [l for l, _ in _ref_safe(full) if l <= x_from]
                if starts:
                    holder = [a for a, c, _ in full if a + MARGIN == max(starts)
                              or (a < max(starts) < c)]
                    assert b[0, 0] == holder[0]
                else:
                    assert b[0, 0] == full[0, 0]
                safe = crop.safe_intervals()
                if safe.shape[0] == 0 or safe[-1, 1] < x_from:
                    continue
                x = np.linspace(x_from, safe[-1, 1], 2001)
                np.testing.assert_array_equal(crop.cost(x), terr.cost(x))
                np.testing.assert_array_equal(crop.smooth_height(x), terr.smooth_height(x))
                np.testing.assert_array_equal(crop.height(x), terr.height(x))


def test_crop_cutting_a_top_agrees_up_to_one_margin_before_the_window_end():
    for seed in range(30):
        terr = Terrain.mixed(seed)
        for a, c, _ in terr.blocks[1:]:
            if c - a <= 0.5:
                continue
            x_to = a + 0.25 + 0.5 * (c - a - 0.25)
            x_from = max(a - 3.0, 0.0)
            crop = terr.crop(x_from, x_to)
            x = np.linspace(x_from, x_to - MARGIN, 3001)
            np.testing.assert_array_equal(crop.cost(x), terr.cost(x))
            np.testing.assert_array_equal(crop.smooth_height(x), terr.smooth_height(x))
            assert crop.cost(x_to) >= 9.0 > terr.cost(x_to)
