"""Accuracy against speed: the exact map, its surrogates and the planners.

``compare()`` measures three things side by side in one run:

1. the step map: scipy's solve_ivp(DOP853), the numba map and polynomial
   surrogates (the shipped one, and degree 2 and 3 fits on a fresh small
   dataset): error on fresh exact samples against time per step;
2. whole runs on fixed terrains: the surrogate planner against the exact-map
   planner (arrived, MCOT, replan time, exact checks that needed repair);
3. the plain-scipy version of the paper's method, a few replans only:
   scipy.optimize.minimize(SLSQP) on the same NLP, with the step map
   integrated by solve_ivp and differentiated by finite differences.
"""
import json
import math
import os
import time

import numpy as np

from . import checks, dataset, exact, files, surrogate
from .errors import SurrogateHopError
from .exact import reference
from .planner.horizon import HorizonPlanner
from .planner.model import ExactModel, to_inputs
from .planner.nlp import Limits
from .plots import save_figure
from .terrain import Terrain

FRESH_SEED = 7                 # Sobol seed of the fresh test points (the fit used 0)
FIT_POINTS = 2 ** 17           # exact steps behind the low-degree comparison fits
# three of each kind: about 150 replans per planner, so that the pooled
# replan medians (and their ratio) move by a few per cent between runs, not
# by the 30 % that one terrain's 16 replans can
DEFAULT_TERRAINS = tuple((kind, seed) for kind in ("stones", "stairs", "mixed")
                         for seed in (0, 1, 2))
SCIPY_REPLANS = 2              # plain-scipy replans timed (each takes seconds)
TERRAINS_MAX = 500             # most terrains for the whole runs (each ~2 x 3 s)
SCIPY_REPLANS_MAX = 50         # most plain-scipy replans (each several seconds)


class ReferenceModel(ExactModel):
    """The exact map as a user without this package would write it:
    solve_ivp(DOP853) per row, central differences for the Jacobian."""

    name = "scipy"

    def _full(self, Ss):
        Q = to_inputs(Ss)
        out = np.full((Q.shape[0], 16), np.nan)
        for i, q in enumerate(Q):
            r = reference.step_flat(q, self.beta, self.rtol, self.atol)
            if np.isfinite(r["l_min"]):
                out[i, 4:7] = r["E_spring"], r["E_Pb"], r["E_Pt"]
                out[i, 11] = r["foothold_offset"]
                out[i, 12] = r["q_takeoff"]
                # takeoff velocity from the apex it reaches (ascent is ballistic)
                q_to = r["q_takeoff"]
                yd = np.sqrt(max(2 * (r["y_rel_next"] - np.cos(q_to)), 0.0)) if np.isfinite(r["y_rel_next"]) else np.nan
                out[i, 13], out[i, 14] = r["xd_next"], yd
        self.exact_evaluations += Q.shape[0]
        return out


def _errors(Y, Yx):
    e = np.abs(Y - Yx)
    return {"rms": np.sqrt(np.mean(e ** 2, axis=0)).tolist(),
            "p99": np.percentile(e, 99, axis=0).tolist(), "max": e.max(axis=0).tolist()}


def median_time(fn, repeats=3):
    """Median wall time of ``repeats`` calls of ``fn`` (shared machines are noisy)."""
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def step_map_table(n=4096, n_scipy=200, progress=print):
    """Errors on fresh exact samples and time per step for each method."""
    progress("step map: timing the numba map and scipy's solve_ivp on fresh points")
    sur = surrogate.load()
    box = dataset.Box(sur.domain.low, sur.domain.high)
    Q = box.to_inputs(dataset.design(n, FRESH_SEED, "sobol"))
    Yx, st = exact.step_flat_batch(Q)
    ok = (st == exact.OK) & sur.valid(Q)      # where the planner may use the models
    rows = []
    t_exact = median_time(lambda: exact.step_flat_batch(Q, parallel=False)) / n
    t = time.perf_counter()
    Yr, _ = reference.step_flat_batch(Q[:n_scipy])
    t_scipy = (time.perf_counter() - t) / n_scipy
    okr = ok[:n_scipy]
    rows.append({"method": "scipy solve_ivp(DOP853)", "time_per_step_s": t_scipy,
                 **_errors(Yr[okr], Yx[:n_scipy][okr])})
    rows.append({"method": "numba exact map", "time_per_step_s": t_exact,
                 "rms": [0.0] * 4, "p99": [0.0] * 4, "max": [0.0] * 4})
    progress(f"fitting degree 2 and 3 surrogates on {FIT_POINTS} fresh exact steps")
    U = dataset.design(FIT_POINTS, FRESH_SEED + 1, "sobol")
    Qf = box.to_inputs(U)
    F, sf = exact.step_flat_batch(Qf, full=True)
    stance = F[:, [12, 13, 14, 7, 9, 10]]
    fitted = surrogate.fit_arrays(Qf, F[:, :4], sf, stance, box_low=box.low, box_high=box.high,
                                  beta=exact.BETA, degrees=(2, 3), timing=False,
                                  continuity=False)
    models = [(f"surrogate degree {d} (same cells)", m) for d, m in sorted(fitted.models.items())]
    models.append((f"surrogate degree {sur.degree} (shipped)", sur))
    for name, m in models:
        Y = m.predict(Q)
        m.evaluate(Q[:64])
        t_s = median_time(lambda: m.evaluate(Q), 5) / n
        rows.append({"method": name, "time_per_step_s": t_s, **_errors(Y[ok], Yx[ok])})
    for r in rows:
        r["speedup_vs_scipy"] = t_scipy / r["time_per_step_s"]
    return rows


def runs_table(terrains=DEFAULT_TERRAINS, progress=print, *, workers=None, scheduler=None,
               client=None):
    """Whole runs, surrogate planner against exact-map planner: one
    ``planner.RunSpec`` per (terrain, planner), in this process or one task
    each on a Dask cluster (``workers``, ``scheduler`` or ``client``; the
    replan times are then those of the workers). A run that fails is named
    and the others complete; then SurrogateHopError names the failed runs."""
    from .planner import RunSpec, run_all
    specs = [RunSpec(terrain=kind, seed=seed, planner=planner,
                     label=f"run {kind} seed {seed} with the {planner} planner")
             for kind, seed in terrains for planner in ("surrogate", "exact")]
    if specs:
        progress(specs[0].label)

    def done(i, spec, record):
        if i + 1 < len(specs):
            progress(specs[i + 1].label)

    sweep = run_all(specs, workers=workers, scheduler=scheduler, client=client,
                    progress=done, stop_on_error=True)
    sweep.raise_failures()
    rows = []
    for spec, r in zip(specs, sweep.records):
        t = [s["plan_time_s"] for s in r["steps"] if s["plan_time_s"] is not None]
        c = r["counters"]
        rows.append({"terrain": spec.terrain, "seed": spec.seed, "planner": spec.planner,
                     "replan_times_s": [float(v) for v in t],
                     "arrived": bool(r["success"]), "status": r["status"],
                     "steps": len(r["steps"]),
                     "mcot": math.nan if r["mcot"] is None else r["mcot"],
                     "replan_median_s": float(np.median(t)),
                     "replan_p99_s": float(np.percentile(t, 99)),
                     "repairs": c["repairs"],
                     "exact_steps_per_replan": (c["exact_evaluations_planning"]
                                                + c["exact_evaluations_check"])
                     / max(len(r["steps"]), 1)})
    exact_rows = {(r["terrain"], r["seed"]): r for r in rows if r["planner"] == "exact"}
    for r in rows:
        ref = exact_rows[(r["terrain"], r["seed"])]
        r["mcot_vs_exact"] = (r["mcot"] / ref["mcot"] - 1) if (r["arrived"] and ref["arrived"]) else None
        r["speedup_vs_exact"] = ref["replan_median_s"] / r["replan_median_s"]
    return rows


def runs_summary(rows):
    """Per planner over all its runs: arrived, mean MCOT of the arrived,
    replans, and the median and p99 of all their replan times pooled; the
    surrogate's speed-up is the ratio of the pooled medians."""
    out = {}
    for planner in ("surrogate", "exact"):
        mine = [r for r in rows if r["planner"] == planner]
        t = np.concatenate([r["replan_times_s"] for r in mine])
        arrived = [r for r in mine if r["arrived"]]
        out[planner] = {"runs": len(mine), "arrived": len(arrived),
                        "mean_mcot": float(np.mean([r["mcot"] for r in arrived])) if arrived else None,
                        "replans": int(t.size), "replan_median_s": float(np.median(t)),
                        "replan_p99_s": float(np.percentile(t, 99))}
    out["speedup_vs_exact"] = (out["exact"]["replan_median_s"]
                               / out["surrogate"]["replan_median_s"])
    return out


def scipy_replans(k=SCIPY_REPLANS, progress=print):
    """The paper's method in plain scipy: SLSQP on the same NLP over the
    solve_ivp map, against this package's first replan, same states."""
    from scipy.optimize import minimize

    terr = Terrain.generate("stones", seed=0)
    goal = (1.1, 1.2, 1.2)
    rows = []
    z = np.array([0.0, 1.1, 1.2])
    for i in range(k):
        view = terr.crop(z[0], z[0] + 4.0)
        ours = HorizonPlanner(ExactModel(), Limits(), 4.0)
        sur = HorizonPlanner(surrogate_model(), Limits(), 4.0)
        ours.prepare()   # QPs set up before the timed replan, as in a run
        sur.prepare()
        t = time.perf_counter()
        plan_s = sur.plan(z, view, terr.length, goal)
        t_sur = time.perf_counter() - t
        plan_e = ours.plan(z, view, terr.length, goal)
        best = plan_e.best or plan_s.best
        # SLSQP from the same start the package's best plan came from, N and sequence fixed
        ref_planner = HorizonPlanner(ReferenceModel(), Limits(), 4.0)
        nlp, _ = ref_planner.solver(best.N, best.terminal)
        from .planner import regions
        _, target, _ = ref_planner.problems(z, view, terr.length, goal)
        regs = regions.Regions(view)
        v_range = (nlp.model.domain_low[1], nlp.model.domain_high[1])
        nlp.set_target(z, view, target)
        nlp.set_start(regs.start_bounds(best.sequence, z[0]))
        seqs = dict(regs.sequences(z, best.N, target["x"], Limits(), v_range))
        w0 = np.clip(regs.cold_start(z, best.N, target["x"], seqs[best.sequence], v_range),
                     nlp.xl, nlp.xu)
        eq = nlp.cl == nlp.cu
        cache = {}

        def ev(w):
            key = w.tobytes()
            if key not in cache:
                f, g, c, jd = nlp.evaluate(w)
                J = np.zeros((nlp.m, nlp.n))
                J[nlp.jac_rows, nlp.jac_cols] = jd
                cache.clear()
                cache[key] = (float(f), g.copy(), c.copy(), J)
            return cache[key]

        lo_rows = np.flatnonzero(~eq & np.isfinite(nlp.cl))
        hi_rows = np.flatnonzero(~eq & np.isfinite(nlp.cu))
        cons = [{"type": "eq", "fun": lambda w: ev(w)[2][eq] - nlp.cl[eq],
                 "jac": lambda w: ev(w)[3][eq]},
                {"type": "ineq", "fun": lambda w: np.concatenate(
                    [ev(w)[2][lo_rows] - nlp.cl[lo_rows], nlp.cu[hi_rows] - ev(w)[2][hi_rows]]),
                 "jac": lambda w: np.vstack([ev(w)[3][lo_rows], -ev(w)[3][hi_rows]])}]
        progress(f"plain-scipy replan {i + 1}/{k} (SLSQP on solve_ivp; slow)")
        t = time.perf_counter()
        res = minimize(lambda w: ev(w)[0], w0, jac=lambda w: ev(w)[1], method="SLSQP",
                       bounds=list(zip(nlp.xl, nlp.xu)), constraints=cons,
                       options={"maxiter": 100, "ftol": 1e-8})
        t_scipy = time.perf_counter() - t
        rows.append({"apex": z.tolist(), "N": best.N, "scipy_time_s": t_scipy,
                     "scipy_success": bool(res.success), "scipy_cost": float(res.fun),
                     "surrogate_planner_time_s": t_sur,
                     "surrogate_cost": float(plan_s.best.f) if plan_s.best else None,
                     "exact_planner_time_s": plan_e.time_s,
                     "exact_cost": float(plan_e.best.f) if plan_e.best else None})
        z = exact.step(z, best.w[:3], terr).next_apex
    return rows


def surrogate_model():
    from .planner.model import SurrogateModel
    return SurrogateModel(surrogate.load())


def check_arguments(terrains, scipy_replan_count):
    """The terrains as (kind, seed) pairs, each generated once to check it,
    and the plain-scipy replan count, a whole number >= 0;
    SurrogateHopError otherwise (``compare``'s check, which the command
    line calls before any work)."""
    pairs = []
    if isinstance(terrains, (str, bytes)) or not hasattr(terrains, "__iter__"):
        raise SurrogateHopError(f"terrains must be a list of (kind, seed) pairs, got "
                                f"{checks.shown(terrains)}")
    for pair in terrains:
        try:
            kind, seed = pair
        except (TypeError, ValueError):
            raise SurrogateHopError(
                f"terrains are (kind, seed) pairs, e.g. ('stones', 0); got "
                f"{checks.shown(pair)}") from None
        seed = checks.seed(seed, f"the seed of terrain {checks.shown(kind)}")
        Terrain.generate(kind, seed=seed)   # an unknown kind says so here
        pairs.append((kind, seed))
        if len(pairs) > TERRAINS_MAX:
            raise SurrogateHopError(f"compare takes at most {TERRAINS_MAX} terrains (each is "
                                    "run by both planners); split the comparison")
    if not pairs:
        raise SurrogateHopError("compare needs at least one terrain for its whole runs")
    count = checks.whole_number(scipy_replan_count, "the plain-scipy replan count", 0,
                                SCIPY_REPLANS_MAX, hint="each replan takes several seconds")
    return pairs, count


def task_count(terrains, scipy_replan_count):
    """How many times :func:`compare` calls ``progress``: once as each task
    starts (two for the step map, one per run, one per scipy replan)."""
    return 2 + 2 * len(terrains) + scipy_replan_count


def compare(terrains=DEFAULT_TERRAINS, scipy_replan_count=SCIPY_REPLANS, progress=print, *,
            workers=None, scheduler=None, client=None):
    """All three tables as one dict (see the module docstring); ``progress``
    is called with a message as each task starts (:func:`task_count`). With
    ``workers``, ``scheduler`` or ``client`` the whole runs are Dask tasks
    (``runs_table``); the step map and plain-scipy timings stay here."""
    from . import cluster
    terrains, scipy_replan_count = check_arguments(terrains, scipy_replan_count)
    if client is None:
        cluster.check_options(workers, scheduler)
    step_map = step_map_table(progress=progress)
    runs = runs_table(terrains, progress=progress, workers=workers, scheduler=scheduler,
                      client=client)
    return {"step_map": step_map, "runs": runs, "runs_summary": runs_summary(runs),
            "scipy_replans": scipy_replans(scipy_replan_count, progress=progress) if scipy_replan_count else []}


def _ms(seconds):
    """A time in milliseconds to two or three significant digits."""
    v = 1e3 * seconds
    return f"{v:.2f} ms" if v < 1 else f"{v:.1f} ms" if v < 10 else f"{v:.0f} ms"


def format_tables(result):
    """The printed report (markdown tables)."""
    out = ["Step map: error on fresh exact samples (where the planner may use the models) "
           "and time per step; each output's error as RMS / p99 / max", "",
           "| method | time/step | x vs scipy | "
           + " | ".join(exact.OUTPUT_COLUMNS) + " |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["step_map"]:
        errors = (f"{a:.1e} / {b:.1e} / {c:.1e}" for a, b, c in zip(r["rms"], r["p99"], r["max"]))
        out.append(f"| {r['method']} | {1e6 * r['time_per_step_s']:.2f} us | "
                   f"{r['speedup_vs_scipy']:,.0f} | " + " | ".join(errors) + " |")
    out += ["", "Whole runs (horizon 4)", "",
            "| terrain | seed | planner | arrived | steps | MCOT | vs exact | replan median | x faster than exact | replan p99 | repairs | exact steps/replan |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["runs"]:
        vs = "-" if r["mcot_vs_exact"] is None else f"{100 * r['mcot_vs_exact']:+.2f}%"
        faster = "-" if r["planner"] == "exact" else f"{r['speedup_vs_exact']:.1f}"
        out.append(f"| {r['terrain']} | {r['seed']} | {r['planner']} | "
                   f"{r['arrived'] if r['arrived'] else r['status']} | {r['steps']} | {r['mcot']:.4f} | {vs} | "
                   f"{_ms(r['replan_median_s'])} | {faster} | {_ms(r['replan_p99_s'])} | "
                   f"{r['repairs']} | {r['exact_steps_per_replan']:.1f} |")
    summary = result.get("runs_summary")
    if summary:
        out += ["", "All runs pooled", "",
                "| planner | arrived | mean MCOT | replans | replan median | replan p99 | x faster than exact |",
                "| --- | --- | --- | --- | --- | --- | --- |"]
        for planner in ("surrogate", "exact"):
            sm = summary[planner]
            mcot = "-" if sm["mean_mcot"] is None else f"{sm['mean_mcot']:.4f}"
            faster = f"{summary['speedup_vs_exact']:.1f}" if planner == "surrogate" else "-"
            out.append(f"| {planner} | {sm['arrived']}/{sm['runs']} | {mcot} | {sm['replans']} | "
                       f"{_ms(sm['replan_median_s'])} | {_ms(sm['replan_p99_s'])} | {faster} |")
    if result["scipy_replans"]:
        out += ["", "Plain scipy (SLSQP on solve_ivp, one start) against this package's replan, same apex",
                "", "| apex x | N | scipy time | scipy cost | exact planner time | surrogate planner time | x faster (surrogate vs scipy) |",
                "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in result["scipy_replans"]:
            out.append(f"| {r['apex'][0]:.2f} | {r['N']} | {r['scipy_time_s']:.1f} s | "
                       f"{r['scipy_cost']:.4f} ({'ok' if r['scipy_success'] else 'not converged'}) | "
                       f"{_ms(r['exact_planner_time_s'])} | {_ms(r['surrogate_planner_time_s'])} | "
                       f"{r['scipy_time_s'] / r['surrogate_planner_time_s']:.0f} |")
    return "\n".join(out)


def _plain_json(v):
    """JSON-safe copy: NaN and infinities become null (strict JSON has neither),
    numpy scalars and arrays plain Python."""
    if isinstance(v, dict):
        return {str(k): _plain_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain_json(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_outputs(result, text, folder):
    """compare.json (strict JSON), compare.md and compare.png in ``folder``, each
    written whole (``files.write_bytes_atomic``); returns their paths."""
    paths = [os.path.join(folder, name) for name in ("compare.json", "compare.md")]
    files.write_bytes_atomic(paths[0], json.dumps(_plain_json(result), indent=1,
                                                  allow_nan=False).encode(), "compare JSON")
    files.write_bytes_atomic(paths[1], (text + "\n").encode(), "compare table")
    return paths + [figure(result, os.path.join(folder, "compare.png"))]


def figure(result, path):
    """Error (p99 of dx) against time per step, one point per method; the PNG
    is drawn in memory and written whole."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for r in result["step_map"]:
        err = max(r["p99"][0], 1e-16)
        ax.loglog(1e6 * r["time_per_step_s"], err, "o")
        ax.annotate(r["method"], (1e6 * r["time_per_step_s"], err), fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel("time per step [us]")
    ax.set_ylabel("p99 |dx error| (exact = 1e-16 floor)")
    ax.set_title("step map: accuracy against speed")
    save_figure(fig, path, "compare figure", dpi=120, bbox_inches="tight")
    return path
