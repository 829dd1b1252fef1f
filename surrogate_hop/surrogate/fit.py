"""Fitting the stance surrogate to a dataset, the held-out accuracy table, figures.

The fit (scikit-learn, one ``Pipeline(PolynomialFeatures, Ridge)`` per cell,
all four stance targets at once) runs offline; evaluation uses only the
stored coefficients (``model.py``). See ``model.py`` for what is fitted and
how the step outputs are composed from it, and ``fit/README.md`` for the
measurements behind the defaults below.
"""
import itertools
import os
import time
from dataclasses import dataclass, field

import numpy as np

from .. import checks, exact, files
from ..dataset import inputs_to_sampling
from ..errors import SurrogateHopError
from ..plots import save_figure
from .model import (MARGIN_COLUMNS, MAX_DEGREE, N_TARGET, OUTPUT_COLUMNS, SAMPLING_COLUMNS, Box,
                    Surrogate)

# Defaults, measured on 1M Sobol samples of the package's box (fit/README.md).
DEFAULT_CELLS = (5, 5, 3, 3, 2)   # cells along (xd, v_td, theta, Pb, Pt): the error
                                  # falls fastest with cells along xd, v_td and Pb
DEFAULT_DEGREES = (2, 3, 4, 5, 6)
DEFAULT_GRADING = (1.5, 1.5, 1.3, 1.0, 1.6)   # cell spacing exponents (graded_edges):
                     # smaller cells at low xd, v_td, theta and Pt, where the stance is
                     # long and the takeoff near grazing (the errors concentrate there)
BLEND = 0.1          # half-width of the blending band about each interior face,
                     # as a fraction of the cell width
OVERLAP = 0.0        # extra margin (fraction of the cell width) beyond the blending
                     # band on which each cell is fitted; measured: any overlap makes
                     # the fit worse inside the cell (p99 of dx +8 % at 0.05, +20 %
                     # at 0.1, +85 % at 0.2)
RIDGE_ALPHA = 1e-9   # ridge penalty on the monomial coefficients (per sample
                     # weight 1): only guards the normal equations against
                     # near-collinear columns in sparse corner cells (1e-6 gives
                     # the same errors to three digits)
BAND = 0.0           # also train on steps that took off but failed in flight
                     # (no_apex, fell_backward) with xd_to, yd_to > -BAND; measured:
                     # it only costs accuracy (0.2: same p99, 2.5x the max error;
                     # all of them: 5x the p99), the stance there is long and curved
LD_TRAIN_MIN = 0.08  # leave out samples whose leg extension rate at takeoff is
                     # below this: near grazing the takeoff time has a square-root
                     # singularity that no polynomial follows, and the planner is
                     # kept away from it by the ld margin (0.1)
MARGINS = (0.1, 0.1, 0.1)    # (m_x, m_y, m_l) of G = (xd_to, yd_to, ld_to) - m >= 0
SPLIT = (0.70, 0.15, 0.15)   # train / validation / test
MIN_SAMPLES_FACTOR = 3.0     # a cell's fit needs this many samples per coefficient ...
MAX_GROW = 1.0               # ... and may widen its region by up to this many cell widths
                             # to get them (cells that are mostly failure region),
GROW_STEPS = 10              # in this many steps
SELECTION_TOLERANCE = 1.25   # the lowest degree within this factor of the best
                             # validation score is chosen (cheaper evaluation)
ERROR_SCALE = (1e-3, 1e-3, 1e-3, None)   # accuracy targets of (dx, xd_next,
                                         # y_rel_next); E: 1 % of its median
TIMING_ROWS = 20000          # rows timed per degree for the per-step cost
FIGURE_POINTS = 15000        # test rows drawn in the predicted-vs-exact figure
MAX_FILE_BYTES = 2_000_000   # degrees whose coefficients would not fit are not tried:
                             # the shipped file stays small, and its evaluation fast
MAX_CELLS = 12               # most cells along one input


def stance_targets(stance):
    """The four fitted targets from the dataset's stance columns
    (q_takeoff, xd_takeoff, yd_takeoff, l_min, t_compression, t_restitution)."""
    stance = np.asarray(stance, dtype=np.float64)
    return np.column_stack([stance[:, 0], stance[:, 1], stance[:, 2], 1.0 - stance[:, 3]])


def takeoff_extension_rate(T):
    """ld_to = -xd_to sin(q_to) + yd_to cos(q_to) of target rows T."""
    return -T[:, 1] * np.sin(T[:, 0]) + T[:, 2] * np.cos(T[:, 0])


def graded_edges(low, high, cells, grading=None):
    """Cell faces along each sampling coordinate: e_k = low + (high - low) (k/K)^p.

    p = grading[j] > 1 packs the cells toward the low end (p = 1: uniform).
    """
    grading = DEFAULT_GRADING if grading is None else grading
    out = []
    for j in range(5):
        u = np.linspace(0.0, 1.0, int(cells[j]) + 1) ** float(grading[j])
        out.append(low[j] + (high[j] - low[j]) * u)
    return out


def blend_widths(edges, blend=BLEND):
    """Half-width of the blending band at every face: ``blend`` times the
    narrower of the two cells that meet there (0 at the outer faces)."""
    out = []
    for e in edges:
        width = np.diff(e)
        b = np.zeros(e.size)
        if e.size > 2:
            b[1:-1] = blend * np.minimum(width[1:], width[:-1])
        out.append(b)
    return out


def parse_cells(cells):
    """Cells per sampling coordinate from None, a 5-sequence, a dict or a
    string 'xd=3,v_td=3,theta=2,Pb=2,Pt=2' (missing names keep the default)."""
    if cells is None:
        return tuple(DEFAULT_CELLS)
    if isinstance(cells, str):
        d = {}
        parts = [p for p in cells.replace(" ", "").split(",") if p]
        if not parts:
            # "--cells=" used to fall back to the defaults silently
            raise SurrogateHopError(f"cells: empty {cells!r}; give name=count pairs like "
                                    "'xd=3,v_td=3,theta=2,Pb=2,Pt=2', or leave the option out "
                                    "for the default")
        for part in parts:
            name, sep, val = part.partition("=")
            if not sep:
                raise SurrogateHopError(f"cells: expected name=count pairs like "
                                        f"'xd=3,v_td=3', got {part!r}")
            if name in d:
                raise SurrogateHopError(f"cells: {name} is given twice")
            try:
                d[name] = int(val)
            except ValueError:
                raise SurrogateHopError(f"cells: {name} needs an integer count in "
                                        f"1..{MAX_CELLS}, got {val!r}") from None
        cells = d
    if isinstance(cells, dict):
        unknown = set(cells) - set(SAMPLING_COLUMNS)
        if unknown:
            raise SurrogateHopError(f"cells: unknown input(s) {sorted(map(str, unknown))}; "
                                    f"use {', '.join(SAMPLING_COLUMNS)}")
        cells = tuple(cells.get(name, DEFAULT_CELLS[j]) for j, name in enumerate(SAMPLING_COLUMNS))
    try:
        cells = tuple(cells)
    except TypeError:
        raise SurrogateHopError(f"cells: need 5 counts for {SAMPLING_COLUMNS}, got "
                                f"{checks.shown(cells)}") from None
    if len(cells) != 5:
        raise SurrogateHopError(f"cells: need 5 counts in 1..{MAX_CELLS} for "
                                f"{SAMPLING_COLUMNS}, got {checks.shown(cells)}")
    return tuple(checks.whole_number(c, f"cells of {name}", 1, MAX_CELLS)
                 for c, name in zip(cells, SAMPLING_COLUMNS))


def parse_degrees(degrees):
    """Polynomial degrees to try: a non-empty sequence of whole numbers in
    1..MAX_DEGREE, sorted and without repeats."""
    if isinstance(degrees, (str, bytes)) or not hasattr(degrees, "__iter__"):
        raise SurrogateHopError(f"degrees must be a sequence of whole numbers in "
                                f"1..{MAX_DEGREE}, got {checks.shown(degrees)}")
    out = tuple(sorted({checks.whole_number(d, "degree", 1, MAX_DEGREE) for d in degrees}))
    if not out:
        raise SurrogateHopError(f"degrees: give at least one degree in 1..{MAX_DEGREE}")
    return out


# ---------------------------------------------------------------------------
# The per-cell least squares

def fit_cells(S, T, edges, degree, blend_w, overlap=OVERLAP, alpha=RIDGE_ALPHA,
              min_samples_factor=MIN_SAMPLES_FACTOR):
    """Least-squares polynomial of every target in every cell.

    Parameters
    ----------
    S : ndarray, shape (n, 5)
        Training rows in sampling coordinates.
    T : ndarray, shape (n, 4)
        Their stance targets.
    edges : list of 5 arrays
        Cell faces along each coordinate.
    degree : int
    blend_w : list of 5 arrays
        Blending half-widths at every face (:func:`blend_widths`); a cell is
        fitted on the samples inside it widened on each interior side by the
        band at that face plus ``overlap`` times its width.

    Returns
    -------
    coefficients : ndarray, shape (n_cells, 4, n_terms)
    exponents : ndarray, shape (n_terms, 5)
    counts : ndarray, shape (n_cells,)
        Training samples per cell.
    grown : ndarray, shape (n_cells,)
        Extra overlap (fraction of the cell width) a sparse cell was given.
    """
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import PolynomialFeatures

    cells = [e.size - 1 for e in edges]
    features = PolynomialFeatures(degree, include_bias=False).fit(np.zeros((1, 5)))
    exponents = np.vstack([np.zeros((1, 5), dtype=np.int64), features.powers_.astype(np.int64)])
    n_terms = exponents.shape[0]
    n_cells = int(np.prod(cells))
    coefficients = np.zeros((n_cells, N_TARGET, n_terms))
    counts = np.zeros(n_cells, dtype=np.int64)
    grown = np.zeros(n_cells)
    for c, idx in enumerate(itertools.product(*[range(k) for k in cells])):
        # Cells mostly outside the region where the leg takes off hold few
        # samples: widen their training region until the fit is well posed.
        for step in range(GROW_STEPS + 1):
            grow = MAX_GROW * step / GROW_STEPS
            sel = np.ones(S.shape[0], dtype=bool)
            for j in range(5):
                e, k = edges[j], idx[j]
                width = e[k + 1] - e[k]
                ext = (overlap + grow) * width
                if k > 0:
                    sel &= S[:, j] >= e[k] - blend_w[j][k] - ext
                if k < cells[j] - 1:
                    sel &= S[:, j] <= e[k + 1] + blend_w[j][k + 1] + ext
            n_sel = int(sel.sum())
            if n_sel >= min_samples_factor * n_terms:
                break
        counts[c] = n_sel
        grown[c] = grow
        if n_sel < min_samples_factor * n_terms:
            raise SurrogateHopError(
                f"cell {idx} holds {n_sel} training samples, too few for degree {degree} "
                f"({n_terms} coefficients per target): use fewer cells, a lower degree "
                "or a larger dataset")
        center = np.array([0.5 * (edges[j][idx[j]] + edges[j][idx[j] + 1]) for j in range(5)])
        half = np.array([0.5 * (edges[j][idx[j] + 1] - edges[j][idx[j]]) for j in range(5)])
        Z = (S[sel] - center) / half
        model = Pipeline([("features", PolynomialFeatures(degree, include_bias=False)),
                          ("ridge", Ridge(alpha=alpha, solver="cholesky"))])
        model.fit(Z, T[sel])
        ridge = model.named_steps["ridge"]
        coefficients[c, :, 0] = ridge.intercept_
        coefficients[c, :, 1:] = ridge.coef_
    return coefficients, exponents, counts, grown


# ---------------------------------------------------------------------------
# Errors, validity, continuity

def error_summary(Y_pred, Y_true, E_scale):
    """RMS, p99 and max abs error per output, E also relative to ``E_scale``."""
    err = np.abs(Y_pred - Y_true)
    bad = ~np.isfinite(err)
    if np.any(bad):   # a non-finite prediction is an infinite error, never silently dropped
        err = np.where(bad, np.inf, err)
    return {"rms": np.sqrt(np.mean(err ** 2, axis=0)),
            "p99": np.percentile(err, 99, axis=0),
            "max": err.max(axis=0),
            "E_rel_rms": float(np.sqrt(np.mean(err[:, 3] ** 2)) / E_scale),
            "E_rel_p99": float(np.percentile(err[:, 3], 99) / E_scale),
            "E_rel_max": float(err[:, 3].max() / E_scale),
            "n": int(err.shape[0])}


def score(summary, E_scale):
    """Worst p99 over the outputs, each divided by its accuracy target."""
    scale = np.array([s if s is not None else 0.01 * E_scale for s in ERROR_SCALE])
    return float(np.max(summary["p99"] / scale))


def validity_rates(model, Q, status, stance=None):
    """False-accept and false-reject rates of ``model.valid`` against the exact status.

    false_accept_rate: of the rows predicted valid, the fraction where the exact
    step fails (what the planner would trust wrongly); false_reject_rate: of the
    rows where the exact step succeeds, the fraction predicted invalid. With
    the exact ``stance`` columns, also how well the margins are predicted near
    their boundaries: the p99 and max error of each raw margin quantity on
    successful rows where the exact value lies in [m, 3m] (the band the margin
    has to protect), and the fraction of successful rows each margin rejects.
    """
    Q = np.asarray(Q, dtype=np.float64)
    status = np.asarray(status)
    Y, _, G, _ = model._run(np.ascontiguousarray(Q), False)
    pred = model.domain.contains(Q, rtol=1e-9) & np.all(G >= 0.0, axis=1)
    ok = status == 0
    n_acc = int(pred.sum())
    n_ok = int(ok.sum())
    fa = int((pred & ~ok).sum())
    fr = int((~pred & ok).sum())
    out = {"false_accept_rate": fa / max(n_acc, 1), "false_reject_rate": fr / max(n_ok, 1),
           "false_accepts": fa, "false_rejects": fr, "predicted_valid": n_acc,
           "exact_ok": n_ok, "failures_accepted_rate": fa / max(int((~ok).sum()), 1),
           "n": int(ok.size), "rule": "in_domain and all(G >= 0)"}
    if stance is not None:
        T = stance_targets(stance)
        raw = np.column_stack([T[:, 1], T[:, 2], takeoff_extension_rate(T)])
        err = np.abs(G + model.margins - raw)
        p99, mx, rej = np.zeros(3), np.zeros(3), np.zeros(3)
        for k in range(3):
            mk = model.margins[k]
            near = ok & (raw[:, k] >= mk) & (raw[:, k] <= 3 * mk)
            if near.any():
                p99[k] = np.percentile(err[near, k], 99)
                mx[k] = err[near, k].max()
            rej[k] = float(np.mean(G[ok, k] < 0))
        out.update(margin_error_p99_near=p99, margin_error_max_near=mx, rejected_by=rej)
    return out


def face_jumps(model, n_per_face=200, seed=0):
    """Largest jumps of Y and J across the cell faces, and of the unblended cells.

    Points are drawn on every interior face and evaluated at +-1e-9 (relative)
    on either side. Returns per output the max |jump| of the blended surrogate
    (numerically zero for a C^1 blend: what is left is the slope times 2e-9)
    and of the same cells without blending (the jump the partition of unity
    removes), and the max jump of the Jacobians; the unblended jumps are also
    given over the face points the surrogate predicts valid (G >= 0), where
    the planner works: elsewhere cells extrapolate beyond their data.
    """
    rng = np.random.default_rng(seed)
    low, high = model.domain.low, model.domain.high
    hard = Surrogate(model.coefficients, model.exponents, model.edges,
                     [np.zeros_like(e) for e in model.edges], model.beta, model.margins)
    eps = 1e-9
    out = {"blended_Y": np.zeros(4), "blended_J": 0.0, "hard_Y": np.zeros(4), "hard_J": 0.0,
           "hard_valid_Y": np.zeros(4), "hard_valid_J": 0.0}
    for j in range(5):
        for face in model.edges[j][1:-1]:
            S = low + (high - low) * rng.random((n_per_face, 5))
            S[:, j] = face
            valid = np.all(model.evaluate_sampling(S)[2] >= 0, axis=1)
            for m, key in ((model, "blended"), (hard, "hard")):
                Sm, Sp = S.copy(), S.copy()
                Sm[:, j] -= eps * max(1.0, abs(face))
                Sp[:, j] += eps * max(1.0, abs(face))
                Ym, Jm, _, _ = m.evaluate_sampling(Sm)
                Yp, Jp, _, _ = m.evaluate_sampling(Sp)
                dY = np.abs(Yp - Ym)
                dJ = np.abs(Jp - Jm).reshape(len(S), -1).max(axis=1)
                out[key + "_Y"] = np.maximum(out[key + "_Y"], dY.max(axis=0))
                out[key + "_J"] = max(out[key + "_J"], float(dJ.max()))
                if key == "hard" and valid.any():
                    out["hard_valid_Y"] = np.maximum(out["hard_valid_Y"], dY[valid].max(axis=0))
                    out["hard_valid_J"] = max(out["hard_valid_J"], float(dJ[valid].max()))
    return out


def time_per_step(model, Q, repeats=3):
    """Seconds per row of model.evaluate on one thread (batch) and per
    planner-sized call of 15 rows via evaluate_into."""
    Q = np.ascontiguousarray(Q[:TIMING_ROWS])
    n = Q.shape[0]
    Y = np.empty((n, 4)); J = np.empty((n, 4, 5)); G = np.empty((n, 3)); JG = np.empty((n, 3, 5))
    model.evaluate_into(Q[:2], Y[:2], J[:2], G[:2], JG[:2])   # compile / warm up
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        model.evaluate_into(Q, Y, J, G, JG)
        best = min(best, (time.perf_counter() - t) / n)
    q15 = np.ascontiguousarray(Q[:15])
    y, j, g, jg = Y[:15].copy(), J[:15].copy(), G[:15].copy(), JG[:15].copy()
    calls = 2000
    best_call = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            model.evaluate_into(q15, y, j, g, jg)
        best_call = min(best_call, (time.perf_counter() - t) / calls)
    return best, best_call


# ---------------------------------------------------------------------------
# Reports

@dataclass
class FitReport:
    """What a fit measured. ``table()`` is the printed accuracy table."""
    degrees: tuple
    cells: tuple
    chosen_degree: int
    validation: dict              # degree -> error summary on the validation split
    test: dict                    # degree -> error summary on the test split
    test_in_margins: dict         # degree -> the same on test rows with G >= 0
    time_per_step: dict           # degree -> seconds per row, batch on one thread
    time_per_call: dict           # degree -> seconds per 15-row evaluate_into call
    validity: dict
    continuity: dict
    E_scale: float
    n_train: int
    n_validation: int
    n_test: int
    fit_seconds: float
    skipped: dict = field(default_factory=dict)   # degree -> why it was not fitted
    grading: tuple = None
    out_path: str = None
    figures: list = field(default_factory=list)

    def table(self):
        lines = []
        grading = "" if self.grading is None or all(g == 1 for g in self.grading) else \
            f", spacing exponents {tuple(self.grading)}"
        lines.append(f"Surrogate fit: cells {self.cells} along (xd, v_td, theta, Pb, Pt){grading}; "
                     f"{self.n_train} training rows (of the train split, those that took off "
                     f"and are usable), validation/test {self.n_validation}/{self.n_test} rows; "
                     f"{self.fit_seconds:.0f} s")
        lines.append(f"Held-out test errors on steps the exact map completes (abs; E also "
                     f"relative to its median {self.E_scale:.3f}); * = chosen on validation")
        head = f"{'deg':>4} {'output':<11} {'RMS':>9} {'p99':>9} {'max':>9}   {'time/step':>9}"
        lines.append(head)
        lines.append("-" * len(head))
        for d in self.degrees:
            t = self.test[d]
            mark = "*" if d == self.chosen_degree else " "
            for k, name in enumerate(OUTPUT_COLUMNS):
                tstep = f"{self.time_per_step[d] * 1e6:7.2f} us" if k == 0 else ""
                lines.append(f"{d:>3}{mark} {name:<11} {t['rms'][k]:9.2e} {t['p99'][k]:9.2e} "
                             f"{t['max'][k]:9.2e}   {tstep:>9}")
            lines.append(f"{'':>4} {'E relative':<11} {t['E_rel_rms']:9.3%} {t['E_rel_p99']:9.3%} "
                         f"{t['E_rel_max']:9.3%}")
        for d, why in sorted(self.skipped.items()):
            lines.append(f"{d:>4} not fitted: {why}")
        d = self.chosen_degree
        tin = self.test_in_margins[d]
        lines.append(f"Chosen degree {d}: on the {tin['n']} test rows inside the margins "
                     "(G >= 0, where the planner works), p99 / max: " + ", ".join(
                         f"{n} {p:.2e} / {x:.1e}" for n, p, x in zip(
                             OUTPUT_COLUMNS, tin["p99"], tin["max"])))
        lines.append(f"  evaluate (Y, J, G, JG): {self.time_per_step[d] * 1e6:.2f} us per step "
                     f"(batch, one thread), {self.time_per_call[d] * 1e6:.1f} us per 15-row "
                     "evaluate_into call")
        v = self.validity
        margins = ", ".join(f"{n} >= {m:g}" for n, m in zip(MARGIN_COLUMNS, v["margins"]))
        lines.append(f"  validity ({margins}): "
                     f"false-accept {v['false_accept_rate']:.3%} "
                     f"({v['false_accepts']}/{v['predicted_valid']} predicted valid), "
                     f"false-reject {v['false_reject_rate']:.2%} "
                     f"({v['false_rejects']}/{v['exact_ok']} exact ok)")
        if "margin_error_max_near" in v:
            lines.append("    margin quantity error where the exact value is in [m, 3m] (p99 / max): "
                         + ", ".join(f"{n} {p:.1e} / {x:.1e}" for n, p, x in zip(
                             MARGIN_COLUMNS, v["margin_error_p99_near"],
                             v["margin_error_max_near"]))
                         + "; share of ok steps each rejects: " + ", ".join(
                             f"{r:.2%}" for r in v["rejected_by"]))
        c = self.continuity
        lines.append("  jump across cell faces, blended: " + ", ".join(
            f"{n} {x:.1e}" for n, x in zip(OUTPUT_COLUMNS, c["blended_Y"]))
                     + f"; Jacobian {c['blended_J']:.1e}")
        lines.append("  (the same cells unblended would jump by up to " + ", ".join(
            f"{n} {x:.1e}" for n, x in zip(OUTPUT_COLUMNS, c["hard_valid_Y"]))
                     + f", Jacobian {c['hard_valid_J']:.1e} where G >= 0;")
        lines.append("   over the whole box, failure regions included: " + ", ".join(
            f"{n} {x:.1e}" for n, x in zip(OUTPUT_COLUMNS, c["hard_Y"]))
                     + f", Jacobian {c['hard_J']:.1e})")
        if self.out_path:
            lines.append(f"Wrote {self.out_path}")
        for p in self.figures:
            lines.append(f"Wrote {p}")
        return "\n".join(lines)

    def metrics(self):
        """The table as plain arrays (stored in the surrogate file)."""
        deg = list(self.degrees)
        stack = lambda split, key: np.array([split[d][key] for d in deg])
        return {
            "degrees": np.array(deg), "chosen_degree": int(self.chosen_degree),
            "cells": np.array(self.cells), "output_columns": list(OUTPUT_COLUMNS),
            "grading": np.array(self.grading if self.grading is not None else [1.0] * 5),
            "skipped_degrees": np.array(sorted(self.skipped), dtype=np.int64),
            "test_rms": stack(self.test, "rms"), "test_p99": stack(self.test, "p99"),
            "test_max": stack(self.test, "max"),
            "test_E_rel_rms": stack(self.test, "E_rel_rms"),
            "test_E_rel_p99": stack(self.test, "E_rel_p99"),
            "test_E_rel_max": stack(self.test, "E_rel_max"),
            "validation_p99": stack(self.validation, "p99"),
            "test_in_margins_p99": stack(self.test_in_margins, "p99"),
            "time_per_step_s": np.array([self.time_per_step[d] for d in deg]),
            "time_per_call_15_s": np.array([self.time_per_call[d] for d in deg]),
            "p99": np.asarray(self.test[self.chosen_degree]["p99"]),
            "rms": np.asarray(self.test[self.chosen_degree]["rms"]),
            "max": np.asarray(self.test[self.chosen_degree]["max"]),
            "E_scale": float(self.E_scale),
            "n_train": self.n_train, "n_validation": self.n_validation, "n_test": self.n_test,
            "jump_blended_Y": np.asarray(self.continuity["blended_Y"]),
            "jump_blended_J": float(self.continuity["blended_J"]),
            "jump_unblended_Y": np.asarray(self.continuity["hard_Y"]),
            "jump_unblended_J": float(self.continuity["hard_J"]),
            "jump_unblended_valid_Y": np.asarray(self.continuity["hard_valid_Y"]),
            "jump_unblended_valid_J": float(self.continuity["hard_valid_J"]),
            "table": self.table(),
        }


@dataclass
class FitResult:
    surrogate: Surrogate           # the chosen degree
    report: FitReport
    models: dict                   # degree -> Surrogate (every degree tried)
    split: tuple                   # (train, validation, test) row indices


# ---------------------------------------------------------------------------
# The fit

def split_rows(n, seed, fractions=SPLIT):
    perm = np.random.default_rng(seed).permutation(n)
    a = int(round(fractions[0] * n))
    b = a + int(round(fractions[1] * n))
    return perm[:a], perm[a:b], perm[b:]


def fit_arrays(inputs, outputs, status, stance, *, box_low, box_high, beta,
               degrees=DEFAULT_DEGREES, cells=None, grading=None, seed=0, blend=BLEND,
               overlap=OVERLAP,
               alpha=RIDGE_ALPHA, band=BAND, ld_train_min=LD_TRAIN_MIN, margins=MARGINS,
               max_file_bytes=MAX_FILE_BYTES, attrs=None, progress=False, timing=True,
               continuity=True):
    """Fit surrogates of several degrees to in-memory data and choose one.

    Parameters
    ----------
    inputs : ndarray, shape (n, 5)
        (xd, y_rel, theta, Pb, Pt) rows of the exact map.
    outputs : ndarray, shape (n, 4)
        Exact (dx, xd_next, y_rel_next, E), NaN where the step failed.
    status : ndarray, shape (n,)
        Exact status codes (0 = ok).
    stance : ndarray, shape (n, 6)
        (q_takeoff, xd_takeoff, yd_takeoff, l_min, t_compression,
        t_restitution), NaN where the leg did not take off.
    box_low, box_high : array_like, shape (5,)
        The sampled box in sampling coordinates (xd, v_td, theta, Pb, Pt).
    beta : float
        Leg gain of the data.
    degrees : sequence of int
        Polynomial degrees to fit (all on the same cells); the chosen one is
        the lowest degree whose validation score (worst p99 over the outputs
        relative to ERROR_SCALE) is within SELECTION_TOLERANCE of the best.
        Degrees whose coefficients exceed ``max_file_bytes``, or that leave a
        cell with too few samples, are skipped and reported.
    cells : see :func:`parse_cells`
    grading : sequence of 5 floats, optional
        Cell spacing exponents (:func:`graded_edges`); default DEFAULT_GRADING.
    seed : int
        Seed of the train/validation/test split (SPLIT).
    blend, overlap, alpha, band, ld_train_min, margins :
        See the module constants BLEND ... MARGINS.
    max_file_bytes : int
        Budget for the coefficient array of one degree.
    attrs : dict, optional
        The dataset's attributes, stored in the surrogate.
    progress : bool
        A progress bar over the degrees.
    timing, continuity : bool
        Measure the evaluation time per step and the jumps across cell faces.

    Returns
    -------
    FitResult
    """
    t_start = time.perf_counter()
    inputs = checks.real_array(inputs, "inputs")
    outputs = checks.real_array(outputs, "outputs")
    status = checks.real_array(status, "status")
    stance = checks.real_array(stance, "stance")
    n = inputs.shape[0] if inputs.ndim else 0
    if inputs.ndim != 2 or inputs.shape[1] != 5 or outputs.shape != (n, 4) \
            or status.shape != (n,) or stance.ndim != 2 or stance.shape[0] != n \
            or stance.shape[1] < 4:
        raise SurrogateHopError(
            f"fit needs inputs (n, 5), outputs (n, 4), status (n,) and stance (n, 6); got "
            f"{inputs.shape}, {outputs.shape}, {status.shape}, {stance.shape}")
    if not np.all(np.isin(status, list(exact.STATUS))):
        raise SurrogateHopError("status must hold exact.STATUS codes (0 = ok); got "
                                f"{checks.shown(np.unique(status[~np.isin(status, list(exact.STATUS))]).tolist())}")
    status = status.astype(np.int64)
    if not np.isfinite(inputs).all():
        raise SurrogateHopError("inputs must be finite (a damaged dataset?)")
    degrees = parse_degrees(degrees)
    seed = checks.seed(seed, "seed of the split")
    beta = checks.real_number(beta, "beta", *exact.BETA_RANGE)
    cells = parse_cells(cells)
    if grading is not None:
        grading = tuple(float(g) for g in grading)
        if len(grading) != 5 or not all(0.2 <= g <= 5 for g in grading):
            raise SurrogateHopError(f"grading: need 5 spacing exponents in [0.2, 5], got {grading}")
    box = Box(box_low, box_high)
    edges = graded_edges(box.low, box.high, cells, grading)
    blend_w = blend_widths(edges, blend)

    S = inputs_to_sampling(inputs)
    T = stance_targets(stance)
    took = np.all(np.isfinite(T), axis=1)
    ok = status == 0
    if ok.sum() < 100:
        raise SurrogateHopError(f"the data hold only {int(ok.sum())} successful steps; "
                                "need a larger dataset")
    ld = np.where(took, takeoff_extension_rate(np.where(took[:, None], T, 0.0)), np.nan)
    with np.errstate(invalid="ignore"):
        trainable = took & (ok | ((T[:, 1] > -band) & (T[:, 2] > -band))) & (ld > ld_train_min)
    tr, va, te = split_rows(n, seed)
    tr_fit = tr[trainable[tr]]
    va_ok = va[ok[va]]
    te_ok = te[ok[te]]
    E_scale = float(np.median(outputs[ok, 3]))

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(degrees), desc="fit", unit="degree")
    models, val, test, test_in, tstep, tcall = {}, {}, {}, {}, {}, {}
    skipped = {}
    n_cells = int(np.prod(cells))
    for d in degrees:
        n_terms = int(np.prod(range(d + 1, d + 6)) // 120)     # C(d + 5, 5)
        size = n_cells * N_TARGET * n_terms * 8
        if size > max_file_bytes:
            skipped[d] = (f"{n_cells} cells x {n_terms} monomials: a {size / 1e6:.1f} MB file, "
                          f"over the {max_file_bytes / 1e6:.1f} MB budget")
        else:
            try:
                coef, expo, _, _ = fit_cells(S[tr_fit], T[tr_fit], edges, d, blend_w, overlap,
                                             alpha)
            except SurrogateHopError as exc:
                skipped[d] = str(exc)
        if d in skipped:
            if bar is not None:
                bar.update(1)
            continue
        model = Surrogate(coef, expo, edges, blend_w, beta, margins, attrs=attrs)
        models[d] = model
        val[d] = error_summary(model.predict(inputs[va_ok]), outputs[va_ok], E_scale)
        Y_te, _, G_te, _ = model._run(inputs[te_ok], False)
        test[d] = error_summary(Y_te, outputs[te_ok], E_scale)
        inside = np.all(G_te >= 0, axis=1)
        test_in[d] = error_summary(Y_te[inside], outputs[te_ok][inside], E_scale)
        if timing:
            tstep[d], tcall[d] = time_per_step(model, inputs[te_ok])
        else:
            tstep[d] = tcall[d] = float("nan")
        if bar is not None:
            bar.update(1)
            bar.set_postfix(degree=d, p99_dx=f"{test[d]['p99'][0]:.1e}")
    if bar is not None:
        bar.close()
    if not models:
        raise SurrogateHopError("no degree could be fitted: " + "; ".join(
            f"degree {d}: {why}" for d, why in skipped.items()))
    fitted = tuple(sorted(models))
    scores = {d: score(val[d], E_scale) for d in fitted}
    best = min(scores.values())
    chosen = min(d for d in fitted if scores[d] <= SELECTION_TOLERANCE * best)
    model = models[chosen]
    validity = validity_rates(model, inputs[te], status[te], stance[te])
    validity["margins"] = np.asarray(margins, dtype=np.float64)
    cont = face_jumps(model, seed=seed) if continuity else {
        k: (np.full(4, np.nan) if k.endswith("Y") else np.nan)
        for k in ("blended_Y", "blended_J", "hard_Y", "hard_J", "hard_valid_Y", "hard_valid_J")}
    report = FitReport(degrees=fitted, cells=cells, chosen_degree=chosen, validation=val,
                       test=test, test_in_margins=test_in, time_per_step=tstep,
                       time_per_call=tcall, validity=validity, continuity=cont,
                       E_scale=E_scale, n_train=int(tr_fit.size), n_validation=int(va.size),
                       n_test=int(te.size), fit_seconds=time.perf_counter() - t_start,
                       skipped=skipped, grading=tuple(float(g) for g in (
                           DEFAULT_GRADING if grading is None else grading)))
    v_store = {k: x for k, x in validity.items() if k != "margins"}
    v_store["scores_validation"] = np.array([scores[d] for d in fitted])
    model.validity = v_store
    model.metrics = report.metrics()
    return FitResult(surrogate=model, report=report, models=models, split=(tr, va, te))


# ---------------------------------------------------------------------------
# Datasets and the command

def read_dataset(path):
    """The arrays and attributes of a complete dataset file (``dataset.load``).

    Returns
    -------
    dict with inputs, outputs, status, stance (ndarrays) and attrs (dict).
    """
    from .. import dataset

    ds = dataset.load(path)
    if not ds.complete:
        raise SurrogateHopError(f"{ds.path} is incomplete ({len(ds)} of {ds.attrs['n']} rows "
                                "computed); finish it with 'surrogate-hop dataset --resume' "
                                "and the same options")
    return {"inputs": ds.inputs, "outputs": ds.outputs, "status": ds.status,
            "stance": ds.stance, "attrs": dict(ds.attrs), "path": ds.path}


def fit_dataset(dataset_path, out_path, *, degrees=DEFAULT_DEGREES, cells=None, seed=0,
                figures_dir=None, force=False, progress=True):
    """Fit a dataset file, print nothing, write the surrogate file and figures.

    Parameters
    ----------
    dataset_path : path
        HDF5 dataset of ``surrogate-hop dataset``.
    out_path : path
        Surrogate file to write (refused if it exists, unless ``force``).
    degrees, cells, seed : see :func:`fit_arrays`
    figures_dir : path, optional
        Folder for the figures (default: beside ``out_path``).

    Returns
    -------
    FitReport

    Raises
    ------
    SurrogateHopError
        Bad options, an output that cannot be written (checked before the
        fit: the folder, a trial file in it, an existing file without
        ``force``, the dataset itself), a dataset that is missing,
        incomplete or damaged, or a failed write (the old file is kept).
    """
    from .. import dataset as _dataset

    force = checks.flag(force, "force")
    progress = checks.flag(progress, "progress")
    degrees = parse_degrees(degrees)
    cells = parse_cells(cells)
    seed = checks.seed(seed, "seed of the split")
    # Every output checked before the work (the fit takes minutes).
    src = _dataset._readable_path(dataset_path)
    out = files.output_file(out_path, "surrogate", force=force)
    if out.exists() and os.path.samefile(out, src):
        raise SurrogateHopError(f"the surrogate {out} would overwrite the dataset it is "
                                "fitted to; choose another output path")
    out_path = os.fspath(out)
    out_dir = os.fspath(out.parent.resolve())
    fig_dir = os.fspath(files.output_folder(figures_dir, "figures")) if figures_dir else out_dir
    data = read_dataset(src)
    attrs = data["attrs"]
    result = fit_arrays(data["inputs"], data["outputs"], data["status"], data["stance"],
                        box_low=np.asarray(attrs["box_low"], dtype=np.float64),
                        box_high=np.asarray(attrs["box_high"], dtype=np.float64),
                        beta=float(attrs["beta"]), degrees=degrees, cells=cells, seed=seed,
                        attrs=attrs, progress=progress)
    report = result.report
    model = result.surrogate
    report.out_path = out_path
    stem = os.path.splitext(os.path.basename(out_path))[0]
    report.figures = write_figures(result, data, fig_dir, stem)
    model.metrics["table"] = report.table()   # as printed, with the files written
    model.save(out_path, force=force)
    return report


def write_figures(result, data, folder, stem):
    """Predicted vs exact (test rows, chosen degree) and test p99 vs degree.

    Uses matplotlib's object API (Agg canvas), so pyplot's backend and state in
    the caller's session are left alone.
    """
    from matplotlib.figure import Figure

    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise files.write_error(folder, exc, "no figure was written") from None
    report, model = result.report, result.surrogate
    te = result.split[2]
    te = te[np.asarray(data["status"])[te] == 0]
    if te.size > FIGURE_POINTS:   # enough to show the spread; keeps the PNG small
        te = np.sort(np.random.default_rng(0).choice(te, FIGURE_POINTS, replace=False))
    Y_true = np.asarray(data["outputs"])[te]
    Y_pred = model.predict(np.asarray(data["inputs"])[te])
    paths = []
    fig = Figure(figsize=(16, 7.5))
    axes = fig.subplots(2, 4, sharex="col")
    for k, name in enumerate(OUTPUT_COLUMNS):
        ax, ax_err = axes[0, k], axes[1, k]
        ax.plot(Y_true[:, k], Y_pred[:, k], ".", ms=1, alpha=0.3)
        lo, hi = np.nanmin(Y_true[:, k]), np.nanmax(Y_true[:, k])
        ax.plot([lo, hi], [lo, hi], "k-", lw=0.5)
        ax.set_ylabel(f"{name}, surrogate")
        ax.set_title(f"{name}: p99 |error| {report.test[report.chosen_degree]['p99'][k]:.1e}")
        # the errors are far below what the top row can show
        ax_err.plot(Y_true[:, k], Y_pred[:, k] - Y_true[:, k], ".", ms=1, alpha=0.3)
        p99 = report.test[report.chosen_degree]["p99"][k]
        ax_err.axhline(p99, color="r", lw=0.7, ls="--", label="+-p99")
        ax_err.axhline(-p99, color="r", lw=0.7, ls="--")
        ax_err.set_yscale("symlog", linthresh=0.1 * p99)
        ax_err.set_xlabel(f"{name}, exact")
        ax_err.set_ylabel("surrogate - exact")
        ax_err.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Surrogate (degree {report.chosen_degree}, cells {report.cells}) on "
                 f"{te.size} held-out steps the exact map completes (random subset)")
    fig.tight_layout()
    p = os.path.join(folder, f"{stem}_predicted_vs_exact.png")
    save_figure(fig, p, dpi=80)
    paths.append(p)

    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    deg = list(report.degrees)
    for k, name in enumerate(OUTPUT_COLUMNS):
        ax.semilogy(deg, [report.test[d]["p99"][k] for d in deg], "o-", label=name)
    ax.axvline(report.chosen_degree, color="gray", ls=":", label="chosen")
    ax.set_xlabel("polynomial degree")
    ax.set_ylabel("test p99 |error|")
    ax.set_xticks(deg)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title(f"cells {report.cells}")
    fig.tight_layout()
    p = os.path.join(folder, f"{stem}_error_vs_degree.png")
    save_figure(fig, p, dpi=110)
    paths.append(p)
    return paths
