"""The polynomial stance surrogate: Jacobians against finite differences,
accuracy against the exact map on fresh points (the errors the files state),
continuity across cell faces, the validity model, the file format, the fit."""
import h5py
import numpy as np
import pytest
from scipy.stats import qmc

from surrogate_hop import SurrogateHopError, cli, dataset, exact, surrogate
from surrogate_hop.surrogate import fit as sfit
from surrogate_hop.surrogate import model as smodel

FRESH_SEED = 20240611     # a Sobol seed no dataset of fit/README.md uses
P99_ALLOWANCE = 1.5       # fresh-point p99 may exceed the stored one by this factor
                          # (sampling noise of a p99 over ~10^4 points is ~10 %)


def fresh_rows(n, seed, box=dataset.DEFAULT_BOX):
    """Sobol rows uniform in the sampling coordinates of ``box``, as Q rows."""
    U = qmc.Sobol(5, scramble=True, seed=seed).random(n)
    return dataset.sampling_to_inputs(box.low + U * (box.high - box.low))


def exact_full(Q):
    """Exact outputs, status and the dataset's stance columns of rows Q."""
    F, status = exact.step_flat_batch(Q, full=True)
    cols = [exact.FULL_COLUMNS.index(c) for c in dataset.STANCE_COLUMNS]
    return F[:, :4].copy(), status, F[:, cols].copy()


def p99_error(model, Q, Y, status):
    ok = status == 0
    return np.percentile(np.abs(model.predict(Q[ok]) - Y[ok]), 99, axis=0)


@pytest.fixture(scope="module")
def shipped():
    return surrogate.load()


@pytest.fixture(scope="module")
def fresh():
    """16384 fresh points of the default box with their exact values."""
    Q = fresh_rows(2 ** 14, FRESH_SEED)
    Y, status, stance = exact_full(Q)
    return Q, Y, status, stance


@pytest.fixture(scope="module")
def small():
    """A small regenerated dataset (its own seed) fitted at degrees 2 and 4
    on a coarse grid: the fit's whole pipeline in a few seconds."""
    Q = fresh_rows(2 ** 15, 7)
    Y, status, stance = exact_full(Q)
    box = dataset.DEFAULT_BOX
    res = surrogate.fit_arrays(Q, Y, status, stance, box_low=box.low, box_high=box.high,
                               beta=exact.BETA, degrees=(2, 4), cells=(2, 2, 1, 2, 1),
                               seed=3, timing=False, continuity=False)
    return res


def domain_rows(model, n, seed, near_faces=False):
    """Rows inside the model's domain; with ``near_faces`` every row sits in a
    blending band of some interior face (where cells overlap)."""
    rng = np.random.default_rng(seed)
    lo, hi = model.domain.low, model.domain.high
    S = lo + (hi - lo) * rng.uniform(0.02, 0.98, size=(n, 5))
    if near_faces:
        dims = [j for j in range(5) if model.cells[j] > 1]
        for i in range(n):
            j = dims[i % len(dims)]
            k = rng.integers(1, model.cells[j])
            h = model.blend[j][k]
            S[i, j] = model.edges[j][k] + rng.uniform(-0.9, 0.9) * h
    return dataset.sampling_to_inputs(S)


def assert_close_to_fd(A, A_fd, rel=1e-6):
    """Elementwise |A - A_fd| <= rel (1 + |A_fd|): the central differences
    (step 1e-6) are good to about 1e-7 of that scale, even where d/dy_rel is
    large (v_td small)."""
    np.testing.assert_array_less(np.abs(A - A_fd), rel * (1 + np.abs(A_fd)))


def central_difference(f, Q, h):
    """d f / d Q by central differences: shape (n, m, 5)."""
    cols = []
    for k in range(5):
        Qp, Qm = Q.copy(), Q.copy()
        Qp[:, k] += h
        Qm[:, k] -= h
        cols.append((f(Qp) - f(Qm)) / (2 * h))
    return np.stack(cols, axis=-1)


# -- derivatives --------------------------------------------------------------

@pytest.mark.parametrize("near_faces", [False, True])
def test_jacobian_matches_central_differences(shipped, near_faces):
    Q = domain_rows(shipped, 300, 1, near_faces)
    J = shipped.jacobian(Q)
    assert_close_to_fd(J, central_difference(shipped.predict, Q, 1e-6))


@pytest.mark.parametrize("near_faces", [False, True])
def test_margin_jacobian_matches_central_differences(shipped, near_faces):
    Q = domain_rows(shipped, 300, 2, near_faces)
    _, _, G, JG = shipped.evaluate(Q)
    np.testing.assert_allclose(G, shipped.margins_of(Q), rtol=0, atol=0)
    assert_close_to_fd(JG, central_difference(shipped.margins_of, Q, 1e-6))


def test_jacobian_of_a_fresh_fit(small):
    """The same checks on a model fitted here (other cells, faces, degree)."""
    model = small.surrogate
    Q = domain_rows(model, 200, 8, near_faces=True)
    _, J, _, JG = model.evaluate(Q)
    assert_close_to_fd(J, central_difference(model.predict, Q, 1e-6))
    assert_close_to_fd(JG, central_difference(model.margins_of, Q, 1e-6))


def test_finite_and_smooth_below_the_touchdown_corner(shipped):
    """Where y_rel - cos(theta) falls below V_FLOOR^2 / 2 (outside the box:
    v_td < 0.01, down to no touchdown at all) v_td continues linearly in the
    drop, so an optimiser that strays there still sees finite, C^1 values."""
    theta = np.radians(12.0)
    drops = np.array([-0.01, -1e-4, 0.0, 2e-5, 0.5 * smodel.V_FLOOR ** 2, 1e-4, 1e-3])
    Q = np.array([[1.1, np.cos(theta) + d, theta, 2.0, 2.0] for d in drops])
    Y, J, G, JG = shipped.evaluate(Q)
    assert np.all(np.isfinite(Y)) and np.all(np.isfinite(J)) and np.all(np.isfinite(G))
    assert_close_to_fd(J, central_difference(shipped.predict, Q, 1e-8), rel=1e-4)
    np.testing.assert_array_equal(shipped.in_domain(Q),
                                  drops >= 0.5 * shipped.domain.low[1] ** 2)


def test_sampling_jacobian_matches_central_differences(shipped):
    Q = domain_rows(shipped, 200, 3, near_faces=True)
    S = dataset.inputs_to_sampling(Q)
    Y, J, G, JG = shipped.evaluate_sampling(S)
    np.testing.assert_allclose(Y, shipped.predict(Q), rtol=1e-12, atol=1e-12)
    f_y = lambda S_: shipped.evaluate_sampling(S_)[0]
    f_g = lambda S_: shipped.evaluate_sampling(S_)[2]
    for A, f in ((J, f_y), (JG, f_g)):
        assert_close_to_fd(A, central_difference(f, S, 1e-6))


def second_difference(f, S, h):
    """d^2 f / dS_j dS_k from values only (four-point stencil): (n, m, 5, 5)."""
    n = S.shape[0]
    out = None
    for j in range(5):
        for k in range(5):
            vals = []
            for sj, sk in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                Sx = S.copy()
                Sx[:, j] += sj * h
                Sx[:, k] += sk * h
                vals.append(f(Sx))
            d = (vals[0] - vals[1] - vals[2] + vals[3]) / (4 * h * h)
            if out is None:
                out = np.empty((n, d.shape[1], 5, 5))
            out[:, :, j, k] = d
    return out


def test_sampling_hessians_match_second_differences_of_the_values(shipped):
    """The planner's Newton Hessians (analytic) against values differenced
    twice, on rows in the blending bands, where the cells' weights vary."""
    S = np.ascontiguousarray(dataset.inputs_to_sampling(
        domain_rows(shipped, 40, 6, near_faces=True)))
    HY, HG = shipped.sampling_hessians(S)
    np.testing.assert_allclose(HY, np.swapaxes(HY, -1, -2), rtol=0, atol=1e-12)
    f_y = lambda S_: shipped.evaluate_sampling(S_)[0]
    f_g = lambda S_: shipped.evaluate_sampling(S_)[2]
    for H, f in ((HY, f_y), (HG, f_g)):
        ref = second_difference(f, S, 1e-4)    # truncation ~1e-8, rounding ~1e-8
        np.testing.assert_array_less(np.abs(H - ref), 1e-4 * (1 + np.abs(ref)))
    assert np.abs(HY).max() > 1.0               # the map is curved: the test can fail


def band_edge_distance(model, S):
    """Each row's distance to the nearest edge of a blending band, where the
    weights' second derivative jumps (the smoothstep is C^1 only)."""
    d = np.full(S.shape[0], np.inf)
    for j in range(5):
        e, b = model.edges[j], model.blend[j]
        for k in range(1, e.size - 1):
            if b[k] > 0:
                for side in (-1.0, 1.0):
                    d = np.minimum(d, np.abs(S[:, j] - (e[k] + side * b[k])))
    return d


def test_sampling_hessians_match_differences_of_the_analytic_jacobian(shipped):
    """Tighter: central differences (step 1e-6) of the analytic Jacobian, on
    rows in the bands and inside cells, away from the bands' edges."""
    S = np.concatenate([dataset.inputs_to_sampling(domain_rows(shipped, 200, 7)),
                        dataset.inputs_to_sampling(domain_rows(shipped, 200, 8, near_faces=True))])
    S = np.ascontiguousarray(S[band_edge_distance(shipped, S) > 1e-4])
    assert S.shape[0] > 300
    HY, HG = shipped.sampling_hessians(S)
    for H, col in ((HY, 1), (HG, 3)):
        ref = central_difference(lambda S_: shipped.evaluate_sampling(S_)[col], S, 1e-6)
        # ref[:, t, j, k] = d/dS_k of J[:, t, j]
        np.testing.assert_array_less(np.abs(H - ref), 1e-6 * (1 + np.abs(ref)))


def test_evaluate_paths_agree(shipped):
    """evaluate, evaluate_into, predict/jacobian, the parallel batch path and
    the sampling-coordinate path give the same numbers."""
    Q = domain_rows(shipped, 3000, 4)      # above PARALLEL_MIN_ROWS: parallel kernel
    Y, J, G, JG = shipped.evaluate(Q)
    np.testing.assert_array_equal(Y, shipped.predict(Q))
    np.testing.assert_array_equal(J, shipped.jacobian(Q))
    for n in (1, 2, 15):
        q = np.ascontiguousarray(Q[:n])
        out = (np.empty((n, 4)), np.empty((n, 4, 5)), np.empty((n, 3)), np.empty((n, 3, 5)))
        shipped.evaluate_into(q, *out)
        for a, b in zip(out, (Y[:n], J[:n], G[:n], JG[:n])):
            np.testing.assert_array_equal(a, b)
    # chain rule between the two Jacobians: d/dv = d/dy_rel * v, d/dtheta picks -sin
    S = dataset.inputs_to_sampling(Q[:50])
    _, JS, _, _ = shipped.evaluate_sampling(S)
    np.testing.assert_allclose(JS[:, :, 1], J[:50, :, 1] * S[:, 1, None], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(JS[:, :, 2], J[:50, :, 2] - J[:50, :, 1] * np.sin(S[:, 2])[:, None],
                               rtol=1e-10, atol=1e-10)


def test_continuous_across_cell_faces(shipped):
    """The partition of unity leaves no jump in Y or J at a face (the same
    cells unblended jump by about their fit error)."""
    jumps = sfit.face_jumps(shipped, n_per_face=50)
    assert np.all(jumps["blended_Y"] < 1e-6)
    assert jumps["blended_J"] < 1e-4
    assert np.max(jumps["hard_Y"]) > 100 * np.max(jumps["blended_Y"])


def test_energy_balance_holds_exactly(shipped):
    """y_rel_next comes from the apex energy balance: with delta recovered from
    E, 0.5 xd'^2 + y' - (0.5 xd^2 + y) = (Pt - Pb) delta to rounding."""
    Q = domain_rows(shipped, 500, 5)
    Y = shipped.predict(Q)
    Pb, Pt, E = Q[:, 3], Q[:, 4], Y[:, 3]
    delta = (-(Pb + Pt) + np.sqrt((Pb + Pt) ** 2 + 4 * shipped.beta * E)) / (2 * shipped.beta)
    gain = 0.5 * Y[:, 1] ** 2 + Y[:, 2] - 0.5 * Q[:, 0] ** 2 - Q[:, 1]
    np.testing.assert_allclose(gain, (Pt - Pb) * delta, atol=1e-12)


# -- accuracy against the exact map -------------------------------------------

def test_shipped_meets_its_stated_error_on_fresh_points(shipped, fresh):
    Q, Y, status, _ = fresh
    stated = np.asarray(shipped.metrics["p99"])
    assert stated.shape == (4,) and np.all(stated > 0)
    p99 = p99_error(shipped, Q, Y, status)
    assert np.all(p99 <= P99_ALLOWANCE * stated), (p99, stated)
    # and the project's accuracy targets
    assert np.all(p99[:3] <= 1e-3)
    assert p99[3] <= 0.01 * np.median(Y[status == 0, 3])


def test_shipped_metrics_and_attrs(shipped):
    m = shipped.metrics
    assert m["chosen_degree"] == shipped.degree
    assert list(m["degrees"]) == sorted(m["degrees"])
    assert tuple(m["cells"]) == shipped.cells
    assert "dx" in m["table"] and "p99" in m["table"]
    a = shipped.attrs
    assert a["format"] == dataset.FORMAT and float(a["beta"]) == shipped.beta
    np.testing.assert_allclose(a["box_low"], shipped.domain.low)
    assert smodel.default_path().is_file()


def test_small_refit_agrees_with_shipped(small, shipped, fresh):
    """An independent small dataset and a low-degree fit agree with the shipped
    model within the small model's own (larger) stated error."""
    Q, Y, status, _ = fresh
    model = small.surrogate
    assert model.degree == 4
    stated_small = np.asarray(model.metrics["p99"])
    stated_shipped = np.asarray(shipped.metrics["p99"])
    ok = status == 0
    diff = np.abs(model.predict(Q[ok]) - shipped.predict(Q[ok]))
    assert np.all(np.percentile(diff, 99, axis=0)
                  <= P99_ALLOWANCE * (stated_small + stated_shipped))
    assert np.all(p99_error(model, Q, Y, status) <= P99_ALLOWANCE * stated_small)


def test_degree_two_is_measurably_worse(small, shipped, fresh):
    Q, Y, status, _ = fresh
    quadratic = small.models[2]
    p2 = p99_error(quadratic, Q, Y, status)
    p_shipped = p99_error(shipped, Q, Y, status)
    assert np.all(p2 > 5 * p_shipped), (p2, p_shipped)
    # the report's choice follows validation: the higher degree wins here
    assert small.report.chosen_degree == 4
    assert np.all(small.report.test[2]["p99"] > small.report.test[4]["p99"])


# -- validity and domain ------------------------------------------------------

def test_validity_rates_on_fresh_points_match_the_stored_ones(shipped, fresh):
    Q, _, status, _ = fresh
    rates = sfit.validity_rates(shipped, Q, status)
    v = shipped.validity
    n_acc = rates["predicted_valid"]
    fa_tol = 3 * np.sqrt(max(v["false_accept_rate"], 1 / n_acc) / n_acc) + 1e-3
    assert rates["false_accept_rate"] <= v["false_accept_rate"] + fa_tol
    n_ok = rates["exact_ok"]
    fr = v["false_reject_rate"]
    assert abs(rates["false_reject_rate"] - fr) <= 3 * np.sqrt(fr * (1 - fr) / n_ok) + 5e-3
    # the margin rule is conservative: every accepted fresh step succeeds
    assert rates["false_accepts"] <= 2


def test_margins_track_the_failure_boundaries(shipped, fresh):
    """Where the exact step took off, the margins are the exact takeoff
    quantities (minus the margins) up to the fit error."""
    Q, _, status, stance = fresh
    took = np.isfinite(stance[:, 0]) & shipped.in_domain(Q)
    G = shipped.margins_of(Q[took])
    q, xt, yt = stance[took, 0], stance[took, 1], stance[took, 2]
    exact_raw = np.column_stack([xt, yt, -xt * np.sin(q) + yt * np.cos(q)])
    near = np.all(np.abs(exact_raw) < 0.3, axis=1) | (status[took] == 0)
    err = np.abs(G + shipped.margins - exact_raw)[near]
    assert np.percentile(err, 99) < 0.01
    assert np.all(shipped.margins > 0) and np.all(shipped.margins <= 0.2)


def test_in_domain_flags_rows_outside_the_box(shipped):
    Q = domain_rows(shipped, 50, 6)
    assert shipped.in_domain(Q).all()
    lo, hi = shipped.domain.low, shipped.domain.high
    S = dataset.inputs_to_sampling(Q)
    for j in range(5):
        for side, value in ((-1, lo[j] - 1e-3 * (hi[j] - lo[j])), (1, hi[j] + 1e-3 * (hi[j] - lo[j]))):
            Sj = S.copy()
            Sj[:, j] = value
            assert not shipped.in_domain(dataset.sampling_to_inputs(Sj)).any(), (j, side)
    # below the foot-reaches-the-ground bound, and NaN rows
    Qb = Q.copy()
    Qb[:, 1] = np.cos(Qb[:, 2]) - 0.01
    assert not shipped.in_domain(Qb).any()
    Qn = Q.copy()
    Qn[0, 3] = np.nan
    assert not shipped.in_domain(Qn)[0] and shipped.in_domain(Qn)[1:].all()
    # the box faces themselves are inside
    S_face = S.copy()
    S_face[:, 1] = lo[1]
    assert shipped.in_domain(dataset.sampling_to_inputs(S_face)).all()
    y_lo, y_hi = shipped.domain.y_rel_bounds(S[:, 2])
    np.testing.assert_allclose(y_lo, dataset.sampling_to_inputs(S_face)[:, 1])
    assert np.all(y_hi > y_lo)
    assert not np.any(shipped.valid(Qb))


# -- files ----------------------------------------------------------------------

def test_round_trip_gives_identical_predictions(small, tmp_path):
    model = small.surrogate
    path = model.save(tmp_path / "s.h5")
    back = surrogate.load(path)
    Q = domain_rows(model, 400, 7, near_faces=True)
    for a, b in zip(model.evaluate(Q), back.evaluate(Q)):
        np.testing.assert_array_equal(a, b)
    assert back.degree == model.degree and back.cells == model.cells
    np.testing.assert_array_equal(back.margins, model.margins)
    assert back.metrics["table"] == model.metrics["table"]
    assert back.validity["false_accept_rate"] == model.validity["false_accept_rate"]
    with pytest.raises(SurrogateHopError, match="exists"):
        model.save(path)
    model.save(path, force=True)


def test_bad_files_raise_clear_errors(tmp_path, small):
    with pytest.raises(SurrogateHopError, match="not found"):
        surrogate.load(tmp_path / "missing.h5")
    text = tmp_path / "notes.h5"
    text.write_text("not an HDF5 file")
    with pytest.raises(SurrogateHopError, match="not an HDF5 file"):
        surrogate.load(text)
    other = tmp_path / "dataset.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "surrogate-hop-dataset"
    with pytest.raises(SurrogateHopError, match="not a surrogate file"):
        surrogate.load(other)
    newer = tmp_path / "newer.h5"
    small.surrogate.save(newer)
    with h5py.File(newer, "a") as f:
        f.attrs["format_version"] = surrogate.FORMAT_VERSION + 1
    with pytest.raises(SurrogateHopError, match="format version"):
        surrogate.load(newer)
    broken = tmp_path / "broken.h5"
    small.surrogate.save(broken)
    with h5py.File(broken, "a") as f:
        del f["coefficients"]
    with pytest.raises(SurrogateHopError, match="damaged"):
        surrogate.load(broken)
    with pytest.raises(SurrogateHopError, match="is a folder"):
        surrogate.load(tmp_path)
    with pytest.raises(SurrogateHopError, match="not found"):
        surrogate.load(tmp_path / "missing.h5")


def test_bad_rows_raise(shipped):
    with pytest.raises(SurrogateHopError, match="shape"):
        shipped.predict(np.zeros((3, 4)))
    assert shipped.predict(np.array([1.1, 1.2, 0.2, 1.0, 1.0])).shape == (1, 4)
    assert np.isnan(shipped.predict(np.array([[np.nan, 1.2, 0.2, 1.0, 1.0]]))).all()


# -- the fit ----------------------------------------------------------------------

def test_parse_cells():
    assert sfit.parse_cells(None) == sfit.DEFAULT_CELLS
    assert sfit.parse_cells("xd=4,v_td=3") == (4, 3) + tuple(sfit.DEFAULT_CELLS[2:])
    assert sfit.parse_cells([1, 2, 3, 4, 5]) == (1, 2, 3, 4, 5)
    for bad in ("xd=4,speed=2", "xd", "xd=two", (1, 2, 3), (0, 1, 1, 1, 1)):
        with pytest.raises(SurrogateHopError):
            sfit.parse_cells(bad)


def test_fit_refuses_too_few_samples_per_cell():
    Q = fresh_rows(512, 9)
    Y, status, stance = exact_full(Q)
    box = dataset.DEFAULT_BOX
    with pytest.raises(SurrogateHopError, match="too few"):
        surrogate.fit_arrays(Q, Y, status, stance, box_low=box.low, box_high=box.high,
                             beta=exact.BETA, degrees=(6,), cells=(3, 3, 2, 2, 2),
                             timing=False, continuity=False)


def test_fit_command_end_to_end(tmp_path, capsys):
    """surrogate-hop dataset + surrogate-hop fit on a tiny file: table,
    surrogate file, figures, and the refusal to overwrite."""
    data = tmp_path / "tiny.h5"
    dataset.generate(data, n=6000, seed=11, chunk_size=2048, progress=False)
    out = tmp_path / "tiny_surrogate.h5"
    argv = ["fit", str(data), "-o", str(out), "--degrees", "2,3",
            "--cells", "xd=2,v_td=2,theta=1,Pb=1,Pt=1", "--quiet"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "y_rel_next" in printed and "false-accept" in printed and "*" in printed
    model = surrogate.load(out)
    assert model.cells == (2, 2, 1, 1, 1) and model.degree in (2, 3)
    assert (tmp_path / "tiny_surrogate_predicted_vs_exact.png").is_file()
    assert (tmp_path / "tiny_surrogate_error_vs_degree.png").is_file()
    assert cli.main(argv) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(["fit", str(tmp_path / "nothing.h5"), "-o", str(tmp_path / "x.h5"),
                     "--quiet"]) == 2
