"""The ``surrogate-hop`` command: run, dataset, fit, compare.

Each subcommand parses its options here and calls one function of the
package; errors a user can cause (SurrogateHopError, a missing file) are
printed on one line and exit with status 2, an interrupt with 130.
"""
import argparse
import math
import os
import sys

from . import __version__
from .errors import SurrogateHopError

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _add_common(p):
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _add_cluster(p, what):
    g = p.add_argument_group("cluster", f"compute {what} on a Dask cluster (needs "
                             "'pip install \"surrogate-hop[cluster]\"'; see docs/cluster.md)")
    g = g.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_whole(1, 1024), metavar="N",
                   help="start a local cluster of N single-threaded worker processes")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="use the running cluster of this scheduler, e.g. tcp://host:8786")


def _user_errors(cmd):
    """A subcommand whose operating-system and memory errors are one-line errors
    too (SurrogateHopError, which ``main`` prints), not tracebacks."""
    import functools

    @functools.wraps(cmd)
    def wrapped(args):
        try:
            return cmd(args)
        except SurrogateHopError:
            raise
        except OSError as exc:
            from .files import reason
            where = getattr(exc, "filename", None)
            raise SurrogateHopError(f"{reason(exc)}: {where}" if where else reason(exc)) from None
        except MemoryError:
            raise SurrogateHopError("out of memory; use smaller options (-n, --terrains)") from None
    return wrapped


def _one_line_errors(parser):
    """argparse's errors on one line, like every other error of the command
    (no usage block; --help has it), unknown options included (which argparse
    would leave to the top-level parser)."""
    def error(message):
        parser.exit(EXIT_USAGE, f"{parser.prog}: error: {message} (see '{parser.prog} "
                                "--help')\n")

    parse_known_args = parser.parse_known_args

    def parse_all_args(args=None, namespace=None):
        # everything after the subcommand's name is the subcommand's to parse
        namespace, extras = parse_known_args(args, namespace)
        if extras:
            error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras

    parser.error = error
    parser.parse_known_args = parse_all_args
    return parser


@_user_errors
def _cmd_run(args):
    import json

    from . import files, planner, plots
    from .planner.receding import check_options
    from .terrain import Terrain

    # before any work: loading the kernels can take 30 s
    check_options(args.horizon, args.leg_length, args.extra_steps)
    if args.terrain_file and args.seed is not None:
        raise SurrogateHopError("--seed draws a generated terrain; a --terrain-file has none")
    plant = planner.Plant(beta=args.plant_beta, force_scale=args.force_scale,
                          angle_scale=args.angle_scale, apex_noise=args.noise,
                          pushes=tuple(args.push), seed=args.noise_seed)
    given = {"foothold_backoff": args.foothold_backoff, "max_steps": args.max_steps,
             "theta_backoff": None if args.theta_backoff is None
             else math.radians(args.theta_backoff)}
    options = planner.PlannerOptions(recovery=not args.no_recovery,
                                     **{k: v for k, v in given.items() if v is not None})
    if args.baseline and not plant.nominal:
        raise SurrogateHopError("--baseline executes on the nominal plant: drop the plant "
                                "options (--noise, --plant-beta, --force-scale, "
                                "--angle-scale, --push)")
    if args.terrain_file:
        terr = Terrain.from_json(args.terrain_file)
        name = os.path.splitext(os.path.basename(args.terrain_file))[0]
    else:
        seed = 0 if args.seed is None else args.seed
        terr = Terrain.generate(args.terrain, seed=seed)
        name = f"{args.terrain}-{seed}"
    out = files.output_folder(args.out or os.path.join("runs", name), "run output")
    # the model once, and its kernels loaded before the first apex, so that
    # the replan times are planning times
    model = planner.make_model(args.planner, args.surrogate)
    if not args.quiet and not args.json:
        print("loading the planner's kernels (compiled on a machine's first run, "
              "about 30 s)", file=sys.stderr)
    planner.warm_up(model)
    bar = None
    if not args.quiet and not args.json:
        from tqdm import tqdm
        bar = tqdm(total=round(terr.length, 2), unit="m", desc="hopping", file=sys.stderr,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} [{elapsed}]")

    def progress(x, length):
        if bar is not None:
            bar.n = round(min(x, length), 2)
            bar.refresh()

    try:
        if args.baseline:
            if bar is not None:
                bar.write("baseline: first the receding-horizon runs it refines, at horizons "
                          + ", ".join(f"{h:g}" for h in planner.baseline.START_HORIZONS))
            result = planner.run_baseline(terr, planner=model, leg_length=args.leg_length,
                                          progress=progress, extra_steps=args.extra_steps)
        else:
            result = planner.run(terr, planner=model, horizon=args.horizon,
                                 leg_length=args.leg_length, progress=progress,
                                 extra_steps=args.extra_steps, plant=plant, options=options)
    finally:
        if bar is not None:     # an error's line then starts a line of its own
            bar.close()
    rec = result.to_dict()
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise files.write_error(out, exc) from None
    files.write_bytes_atomic(out / "run.json", json.dumps(rec, indent=1, allow_nan=False)
                             .encode(), "run record")
    fig = None if args.no_figure else plots.run_figure(rec, out / "run.png")
    if args.json:
        print(json.dumps(rec, allow_nan=False))
        return 0 if result.success else 1
    t = rec["plan_time_s"]
    rt = rec["realtime"]
    ms = lambda v: "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{1e3 * v:.2f} ms"
    print(f"terrain      {name} (length {terr.length:g}, {len(terr.blocks)} blocks)")
    extra = (f", plans of up to {args.extra_steps} extra step{'s' * (args.extra_steps > 1)}"
             if args.extra_steps else "")
    print(f"planner      {args.planner}, "
          + ("full-horizon baseline" if args.baseline else f"horizon {args.horizon:g}") + extra)
    if not plant.nominal:
        print(f"plant        {plant.describe()}")
    stop = rec["status"] + (f" ({rec['status_detail']})" if rec["status_detail"] else "")
    print(f"result       {'success' if result.success else 'FAILED: ' + stop}, "
          f"{len(rec['steps'])} steps, distance {rec['distance']:.3f}")
    mcot = "n/a" if rec["mcot"] is None else f"{rec['mcot']:.4f}"
    print(f"energy       {rec['energy']:.4f}   MCOT {mcot}")
    if args.baseline and rec["steps"]:
        c = rec["counters"]
        print(f"full plan    {ms(rec['steps'][0]['plan_time_s'])}, refined from the horizon "
              f"{c['start_horizon']:g} run (cost {c['plan_cost']:.4f}); then a re-solve per step")
    print(f"replan time  median {ms(t['median'])}, p99 {ms(t['p99'])}, max {ms(t['max'])}")
    print(f"real time    leg {rt['leg_length_m']:g} m: apex-to-touchdown budget median "
          f"{ms(rt['budget_s']['median'])}; replans over budget: {rt['missed']}")
    checks = {}
    for st in rec["steps"]:
        checks[st["check"]] = checks.get(st["check"], 0) + 1
    print(f"exact checks {', '.join(f'{k} {v}' for k, v in sorted(checks.items())) or 'none'}"
          + (" (recovery: a safe step searched on the exact map where no plan's first "
             "step passed)" if "recovery" in checks else ""))
    print(f"wrote        {os.path.join(out, 'run.json')}" + (f", {fig}" if fig else ""))
    return 0 if result.success else 1


@_user_errors
def _cmd_dataset(args):
    from . import dataset

    # "--box=" is an empty box (an error), not the default
    box = dataset.parse_box(args.box) if args.box is not None else None
    info = dataset.generate(
        args.out, n=args.n, seed=args.seed, sampler=args.sampler, box=box,
        beta=args.beta, rtol=args.rtol, atol=args.atol, chunk_size=args.chunk,
        resume=args.resume, force=args.force, progress=not args.quiet,
        workers=args.workers, scheduler=args.scheduler)
    print(info.summary())
    return 0


@_user_errors
def _cmd_fit(args):
    from . import surrogate

    report = surrogate.fit_dataset(
        args.dataset, args.out, degrees=args.degrees, cells=args.cells,
        seed=args.seed, figures_dir=args.figures, force=args.force,
        progress=not args.quiet)
    print(report.table())
    return 0


@_user_errors
def _cmd_compare(args):
    import os

    from . import compare, files

    try:
        terrains = [(kind, int(seed)) for kind, seed in (t.split(":") for t in args.terrains)]
    except ValueError:
        raise SurrogateHopError("terrains are kind:seed with a whole-number seed, e.g. "
                                "stones:0 stairs:1") from None
    # before any work: the step-map table alone takes seconds, the runs minutes
    terrains, replans = compare.check_arguments(terrains, args.scipy_replans)
    from . import cluster
    cluster.check_options(args.workers, args.scheduler)
    out = files.output_folder(args.out, "compare output")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise files.write_error(out, exc) from None
    bar = None
    if not args.quiet:
        from tqdm import tqdm
        bar = tqdm(total=compare.task_count(terrains, replans), unit="task", file=sys.stderr,
                   dynamic_ncols=True)

    started = []

    def progress(msg):
        # a task starts: the one before it is done
        if bar is not None:
            if started:
                bar.update(1)
            started.append(msg)
            bar.set_description(msg)

    try:
        result = compare.compare(terrains, replans, progress=progress, workers=args.workers,
                                 scheduler=args.scheduler)
    finally:
        if bar is not None:
            bar.update(bar.total - bar.n)
            bar.close()
    text = compare.format_tables(result)
    print(text)
    paths = compare.write_outputs(result, text, out)
    print(f"\nwrote {', '.join(map(str, paths))}")
    return 0


def _degree_range(text):
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-"))
            degrees = tuple(range(lo, hi + 1))
        else:
            degrees = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a range like 2-6 or a list like 3,5; got {text!r}")
    if not degrees or min(degrees) < 1 or max(degrees) > 8:
        raise argparse.ArgumentTypeError(f"degrees must lie in 1..8; got {text!r}")
    return degrees


def _bounded(convert, what, lo, hi):
    """An argparse type: ``convert(text)``, finite and in [lo, hi]."""
    def parse(text):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"must lie in [{lo}, {hi}], got {text!r}")
        return v
    return parse


def _number(lo, hi):
    """An argparse type: a finite float in [lo, hi]."""
    return _bounded(float, "a number", lo, hi)


def _whole(lo, hi):
    """An argparse type: a whole number in [lo, hi]."""
    return _bounded(int, "a whole number", lo, hi)


def _pair(lo, hi):
    """An argparse type: ``A`` or ``A,B``, finite floats in [lo, hi], as a pair."""
    one = _number(lo, hi)

    def parse(text):
        parts = text.split(",")
        if len(parts) > 2:
            raise argparse.ArgumentTypeError(f"expected A or A,B; got {text!r}")
        values = [one(p) for p in parts]
        return (values[0], values[-1])
    return parse


def _push(text):
    """``X:DXD`` -> (x, dxd)."""
    try:
        x, d = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a push is X:DXD, e.g. 8:-0.3; got {text!r}") from None
    if not (math.isfinite(x) and x >= 0 and math.isfinite(d) and abs(d) <= 1.0):
        raise argparse.ArgumentTypeError(f"a push needs X >= 0 and |DXD| <= 1, got {text!r}")
    return x, d


def _extra_steps(text):
    """``run``'s check, before any work (the kernels' warm-up can take 30 s)."""
    from .planner.receding import check_extra_steps
    try:
        k = int(text)
    except ValueError:
        k = text        # not a whole number: the check says so
    try:
        return check_extra_steps(k)
    except SurrogateHopError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_run_parser(sub):
    """The ``run`` subcommand's options."""
    p = sub.add_parser(
        "run", help="traverse a terrain with the receding-horizon planner (the main job)",
        description="Traverse a terrain with the receding-horizon planner: at every apex plan "
                    "the preview (every admissible number of steps, SQP over the step model), "
                    "check the first step on the nominal exact map, let the plant (the exact "
                    "map, or a perturbed hopper: see the plant options) execute it, replan. "
                    "Where no plan's first step passes the check, a safe step is searched on "
                    "the exact map. Prints a summary and writes run.json and run.png.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--terrain", choices=("stones", "stairs", "mixed", "flat"), default="mixed",
                     help="generated terrain kind (default mixed)")
    src.add_argument("--terrain-file", help="terrain JSON {blocks: [[x_left, x_right, height]...], length}")
    p.add_argument("--seed", type=int, help="seed of the generated terrain (default 0)")
    p.add_argument("--planner", choices=("surrogate", "exact"), default="surrogate",
                   help="step model inside the planner (default surrogate; the check is always "
                        "the exact map)")
    p.add_argument("--horizon", type=float, default=4.0, help="preview distance (default 4)")
    p.add_argument("--baseline", action="store_true",
                   help="full-horizon optimisation of the whole terrain at once (refining "
                        "the receding-horizon runs at horizons 4, 6 and 8 and keeping the "
                        "cheapest), executed with exact checks and re-solved from each apex")
    p.add_argument("--extra-steps", type=_extra_steps, default=0, metavar="K",
                   help="also solve receding plans of up to K more steps than the preview's "
                        "floor(d / D_min) (docs/model.md's range; default 0): shorter steps, a "
                        "cheaper gait, about twice the replan time for K = 1")
    p.add_argument("--surrogate", help="surrogate file (default: the shipped one)")
    p.add_argument("--leg-length", type=float, default=1.0,
                   help="leg length in metres, for the real-time budget (default 1)")
    p.add_argument("--out", help="output folder (default ./runs/<terrain>-<seed>)")
    p.add_argument("--json", action="store_true", help="print the run record as JSON instead of the summary")
    p.add_argument("--no-figure", action="store_true", help="write run.json only, no run.png")
    p.add_argument("--max-steps", type=_whole(1, 100_000), metavar="K",
                   help="stop a run that has not arrived after K steps (default 2 D / D_min + 10)")
    g = p.add_argument_group(
        "plant", "a hopper that is not the planner's model (default: the nominal exact "
                 "map); the planner and its exact check keep the nominal model")
    g.add_argument("--noise", type=_number(0.0, 0.5), default=0.0, metavar="SIGMA",
                   help="Gaussian noise of this sigma on the apex xd and y after every step")
    g.add_argument("--noise-seed", type=_whole(0, 2 ** 63 - 1), default=0, metavar="K",
                   help="seed of the noise (default 0): a run is reproducible from it")
    g.add_argument("--plant-beta", type=_number(1.0, 400.0), default=40.0, metavar="B",
                   help="the plant's leg gain (default 40, the model's)")
    g.add_argument("--force-scale", type=_number(0.5, 1.5), default=1.0, metavar="S",
                   help="the executed Pb and Pt are the commanded ones times S")
    g.add_argument("--angle-scale", type=_number(0.5, 1.5), default=1.0, metavar="S",
                   help="the executed leg angle is the commanded one times S")
    g.add_argument("--push", type=_push, action="append", default=[], metavar="X:DXD",
                   help="at the first apex at or past X, xd changes by DXD (repeatable)")
    g = p.add_argument_group("robustness of the plans")
    g.add_argument("--foothold-backoff", type=_pair(0.0, 0.5), metavar="FIRST[,LATER]",
                   help="planned footholds keep this far inside their safe intervals: the "
                        "first one, and the later ones, which grow further with the apex error "
                        "the planner measures (default 0.05,0.05)")
    g.add_argument("--theta-backoff", type=_number(0.0, 10.0), metavar="DEG",
                   help="planned leg angles keep DEG degrees inside their bounds (default 0)")
    g.add_argument("--no-recovery", action="store_true",
                   help="stop when no plan passes the exact check, instead of taking a safe "
                        "step searched on the exact map")
    _add_common(p)
    _one_line_errors(p)
    p.set_defaults(func=_cmd_run)



def build_parser():
    parser = argparse.ArgumentParser(
        prog="surrogate-hop",
        description="Fast receding-horizon planning for a 2D point-mass hopper on "
                    "stepping stones and stairs: exact numba step map, polynomial "
                    "surrogates, SQP on OSQP.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    _add_run_parser(sub)

    p = sub.add_parser(
        "dataset", help="sample the exact step map into an HDF5 dataset",
        description="Sample the exact flat-contact step map (xd, y_rel, theta, Pb, Pt) -> "
                    "(dx, xd_next, y_rel_next, E) over a space-filling design and write it "
                    "to HDF5 in checksummed chunks (the file's space is reserved before any "
                    "work). Interrupted or failed runs lose at most the chunk in flight: "
                    "finish them with --resume, which also recomputes a chunk that fails "
                    "its checksum.")
    p.add_argument("out", help="HDF5 file to write")
    p.add_argument("-n", type=int, default=200_000, help="number of samples (default 200000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the design (default 0)")
    p.add_argument("--sampler", choices=("sobol", "lhs"), default="sobol",
                   help="scrambled Sobol sequence or Latin hypercube (default sobol)")
    p.add_argument("--box", help="input box in sampling coordinates, e.g. "
                   "'xd=0.5:1.9,v_td=0.02:1.1,theta_deg=5:30,Pb=0:5,Pt=0:5' "
                   "(v_td = touchdown vertical speed; default: the package's box)")
    p.add_argument("--beta", type=float, default=40.0, help="leg gain (default 40)")
    p.add_argument("--rtol", type=float, default=1e-12, help="DOP853 rtol (default 1e-12)")
    p.add_argument("--atol", type=float, default=1e-12, help="DOP853 atol (default 1e-12)")
    p.add_argument("--chunk", type=int, default=8192, help="rows per chunk (default 8192)")
    p.add_argument("--resume", action="store_true", help="complete an interrupted file (chunks "
                   "that fail their checksum are computed again)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file (refused "
                   "while another process writes it)")
    _add_cluster(p, "the chunks (this process writes the file, as without a cluster)")
    _add_common(p)
    _one_line_errors(p)
    p.set_defaults(func=_cmd_dataset)

    p = sub.add_parser(
        "fit", help="fit polynomial surrogates to a dataset",
        description="Fit piecewise polynomial surrogates of the stance map to an HDF5 "
                    "dataset, choose the degree on held-out data, print the accuracy "
                    "table and write the surrogate file (and accuracy figures).")
    p.add_argument("dataset", help="HDF5 dataset written by 'surrogate-hop dataset'")
    p.add_argument("-o", "--out", default="surrogate.h5", help="surrogate file (default surrogate.h5)")
    p.add_argument("--degrees", type=_degree_range, default=(2, 3, 4, 5, 6),
                   help="polynomial degrees to try, e.g. 2-6 (default) or 4,5")
    p.add_argument("--cells", help="cells per input, e.g. 'xd=3,v_td=3,theta=2,Pb=2,Pt=2' "
                   "(default: the package's choice)")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/validation/test split")
    p.add_argument("--figures", help="folder for the accuracy figures (default: beside the output)")
    p.add_argument("--force", action="store_true", help="overwrite an existing surrogate file")
    _add_common(p)
    _one_line_errors(p)
    p.set_defaults(func=_cmd_fit)
    p = sub.add_parser(
        "compare", help="accuracy against speed: exact map, surrogates, planners",
        description="Step map: scipy, numba and surrogates (shipped, and degree 2 and 3 fitted "
                    "on fresh samples): error on fresh exact points against time per step. "
                    "Whole runs: surrogate against exact-map planner. Plain scipy: SLSQP on "
                    "solve_ivp for a few replans. Prints tables, writes JSON, markdown and a figure.")
    # compare.DEFAULT_TERRAINS (not imported here: it loads the planner)
    default_terrains = [f"{kind}:{seed}" for kind in ("stones", "stairs", "mixed")
                        for seed in (0, 1, 2)]
    p.add_argument("--terrains", nargs="+", default=default_terrains,
                   help="kind:seed pairs for the whole runs, each run by both planners "
                        f"(default {' '.join(default_terrains)})")
    p.add_argument("--scipy-replans", type=int, default=2,
                   help="plain-scipy replans to time, each several seconds (default 2; 0 skips)")
    p.add_argument("--out", default="compare", help="output folder (default ./compare)")
    _add_cluster(p, "the whole runs (one task per run)")
    _add_common(p)
    _one_line_errors(p)
    p.set_defaults(func=_cmd_compare)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except SurrogateHopError as exc:
        print(f"surrogate-hop {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        print(f"surrogate-hop {args.command}: error: {exc.strerror or exc}: "
              f"{exc.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"surrogate-hop {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader of stdout went away (``| head``): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
