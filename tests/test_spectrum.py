"""Tests of surrogate_hop.planner.spectrum: the floored spectrum against
numpy's whole eigendecomposition, the Householder reduction, and the
fallback."""
import numpy as np
import pytest

from surrogate_hop.planner.spectrum import (FULL, TRIDIAGONAL, floor_spectrum,
                                            floor_spectrum_with, tridiagonal_eigenvalues,
                                            tridiagonalise)

FLOOR_REL, FLOOR_ABS = 1e-6, 1e-8   # the SQP's EIG_FLOOR and CURVATURE_FLOOR


def _reference(A, floor_rel=FLOOR_REL, floor_abs=FLOOR_ABS):
    lam, V = np.linalg.eigh(A)
    floor = max(floor_rel * np.abs(lam).max(), floor_abs)
    return (V * np.maximum(np.abs(lam), floor)) @ V.T, lam[0], floor


def _symmetric(lam, seed):
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(lam.size, lam.size)))
    A = (Q * lam) @ Q.T
    return 0.5 * (A + A.T)


def _spectra(n, rng):
    """Mixed-sign, graded, clustered and near-zero spectra of size n."""
    yield rng.normal(size=n) * 10.0
    yield np.concatenate((-rng.uniform(1e-4, 1e-2, min(3, n)), rng.uniform(1e-5, 20.0, n)))[:n]
    yield np.sign(rng.normal(size=n)) * 10.0 ** rng.uniform(-9, 2, n)
    cluster = np.full(n, 5.0)
    cluster[: min(3, n)] = -1e-3          # a triple eigenvalue below the floor
    if n > 4:
        cluster[3] = 0.0                  # an exact zero, floored
        cluster[4] = 1e-7                 # above zero, below the floor
    yield cluster


@pytest.mark.parametrize("n", [1, 2, 3, 8, 24, 40])
def test_floored_spectrum_matches_the_whole_eigendecomposition(n):
    rng = np.random.default_rng(n)
    for k, lam in enumerate(_spectra(n, rng)):
        A = _symmetric(lam, seed=100 * n + k)
        want, lam_min, floor = _reference(A)
        B = np.full((n, n), np.nan)
        got_min, got_floor, path = floor_spectrum_with(A, FLOOR_REL, FLOOR_ABS, B, 60)
        assert path == TRIDIAGONAL
        scale = np.abs(lam).max()
        np.testing.assert_allclose(B, want, rtol=0, atol=1e-12 * scale)
        assert np.array_equal(B, B.T)
        assert got_min == pytest.approx(lam_min, abs=1e-12 * scale)
        assert got_floor == pytest.approx(floor, rel=1e-12)
        # B is positive definite with its least eigenvalue at the floor
        assert np.linalg.eigvalsh(B)[0] >= floor * (1 - 1e-6) - 1e-13 * scale


def test_only_the_upper_triangle_is_read():
    A = _symmetric(np.linspace(-3.0, 4.0, 10), seed=1)
    want, _, _ = _reference(A)
    lower_junk = A + np.tril(np.full_like(A, 7.0), -1)
    B = np.empty_like(A)
    floor_spectrum(lower_junk, FLOOR_REL, FLOOR_ABS, B)
    np.testing.assert_allclose(B, want, atol=1e-12 * 4)


def test_a_spectrum_above_the_floor_is_left_as_it_is():
    """No eigenvalue below the floor: no eigenvector is computed, B = A."""
    A = _symmetric(np.linspace(0.5, 30.0, 24), seed=2)
    A = np.triu(A) + np.triu(A, 1).T       # exactly symmetric
    B = np.empty_like(A)
    lam_min, floor = floor_spectrum(A, FLOOR_REL, FLOOR_ABS, B)
    assert np.array_equal(B, A)
    assert lam_min == pytest.approx(0.5, rel=1e-12) and floor == pytest.approx(30e-6)


def test_diagonal_and_tridiagonal_matrices_need_no_reflection():
    """Columns already reduced take the no-reflection branch; eigenvalues
    of a diagonal matrix with repeated entries below the floor still get an
    orthonormal basis."""
    A = np.diag([-2.0, -2.0, 3.0, -2.0, 1e-9, 5.0])
    B = np.empty_like(A)
    floor_spectrum(A, FLOOR_REL, FLOOR_ABS, B)
    np.testing.assert_allclose(B, np.diag([2.0, 2.0, 3.0, 2.0, 5e-6, 5.0]), atol=1e-14)
    T = np.diag(np.arange(1.0, 7.0)) + np.diag(np.full(5, -4.0), 1) + np.diag(np.full(5, -4.0), -1)
    floor_spectrum(T, FLOOR_REL, FLOOR_ABS, B)
    np.testing.assert_allclose(B, _reference(T)[0], atol=1e-12 * 10)


def test_householder_reduction_is_an_orthogonal_similarity():
    n = 12
    A = _symmetric(np.random.default_rng(3).normal(size=n), seed=3)
    W = A.copy()
    d, e, tau, p = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    V = np.zeros((n, n))
    tridiagonalise(W, d, e, V, tau, p)
    Q = np.eye(n)
    for k in range(n - 2):
        v = np.zeros(n)
        v[k + 1:] = V[k, k + 1:]
        assert v[k + 1] == 1.0
        Q = Q @ (np.eye(n) - tau[k] * np.outer(v, v))
    T = np.diag(d) + np.diag(e[:-1], 1) + np.diag(e[:-1], -1)
    np.testing.assert_allclose(Q.T @ Q, np.eye(n), atol=1e-14)
    np.testing.assert_allclose(Q @ T @ Q.T, A, atol=1e-13)
    assert e[-1] == 0.0
    lam = d.copy()
    assert tridiagonal_eigenvalues(lam, e.copy(), 60)
    np.testing.assert_allclose(np.sort(lam), np.linalg.eigvalsh(A), atol=1e-13)


def test_a_failed_reduction_falls_back_to_the_whole_eigendecomposition():
    """With no QL sweep allowed, the kernel takes numpy's eigh: the same B."""
    A = _symmetric(np.random.default_rng(4).normal(size=24) * 10.0, seed=4)
    want, lam_min, _ = _reference(A)
    B = np.empty_like(A)
    got_min, _, path = floor_spectrum_with(A, FLOOR_REL, FLOOR_ABS, B, 0)
    assert path == FULL
    np.testing.assert_allclose(B, want, atol=1e-12 * 30)
    assert np.array_equal(B, B.T) and got_min == pytest.approx(lam_min, abs=1e-12)


def test_the_sqp_convexification_of_a_planner_hessian_matches_eigh():
    """On the Lagrangian Hessian of a planner NLP (surrogate model, stairs,
    a cold start), the SQP's ``_convexify`` (the floored spectrum of
    (H + H')/2 + rho J_E'J_E) gives numpy's B, with eigenvalues to flip."""
    from surrogate_hop.planner import make_model, regions, sqp
    from surrogate_hop.planner.nlp import RECEDING, HorizonNLP, Limits
    from surrogate_hop.terrain import Terrain
    model, limits = make_model("surrogate"), Limits()
    z0, view = np.array([0.0, 1.1, 1.2]), Terrain.stairs(0).crop(0.0, 4.0)
    v_range = (model.domain_low[1], model.domain_high[1])
    seq, ranges = regions.sequences(z0, view, 3, 4.0, limits, v_range)[0]
    nlp = HorizonNLP(3, model, limits, terminal=RECEDING)
    nlp.set_problem(z0, view, {"x": 4.0, "xd_band": (0.8, 1.4), "y_rel_min": 1.0},
                    regions.foothold_boxes(view, seq), regions.clearances(view, seq, z0[0]))
    w = regions.cold_start(z0, view, 3, 4.0, ranges, v_range)
    _, _, _, jd = nlp.evaluate(w)
    jd = jd.copy()
    y = np.random.default_rng(5).normal(size=nlp.m)
    H = nlp.hessian(w, y).copy()
    eq = nlp.cl == nlp.cu
    J = np.zeros((nlp.m, nlp.n))
    J[nlp.jac_rows, nlp.jac_cols] = jd
    J[~eq] = 0.0
    rho = sqp.AUGMENT_RHO_MAX
    A = 0.5 * (H + H.T) + rho * J.T @ J
    want, lam_min, floor = _reference(A, sqp.EIG_FLOOR, sqp.CURVATURE_FLOOR)
    assert lam_min < floor                 # the flip is exercised
    B = np.empty_like(A)
    assert sqp._convexify(H, jd, nlp.jac_rows, nlp.jac_cols, eq, rho,
                          sqp.CURVATURE_FLOOR, B) == rho
    np.testing.assert_allclose(B, want, rtol=0, atol=1e-12 * np.abs(want).max())
