"""One whole run as a picklable unit of work, and sweeps of them on a cluster.

``RunSpec`` names everything a run depends on (terrain, planner, horizon,
plant, options); ``RunSpec.execute()`` runs it in the calling process and
returns the run record (API.md, "The run record"), plus ``wall_s``. It is
what ``run_all`` sends to a Dask cluster (one task per run), and what a
user drives from their own Dask or Ray code:

>>> from surrogate_hop.planner import RunSpec, Plant
>>> specs = [RunSpec(terrain="stones", seed=s, plant=Plant(apex_noise=0.01))
...          for s in range(10)]
>>> records = [s.execute() for s in specs]                        # doctest: +SKIP
>>> futures = client.map(RunSpec.execute, specs, pure=False)      # doctest: +SKIP

The step model of each (planner, surrogate) is loaded and warmed up
(``warm_up``) once per process and kept in a module-level cache, so a
worker pays the kernels' load once, not per run. Nothing else carries over
between runs: a run's record is the same in any process, in any order.
"""
import dataclasses
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from .. import checks
from ..errors import SurrogateHopError
from .options import PlannerOptions
from .plant import Plant

__all__ = ["RunSpec", "run_all", "SweepResult"]

_MODELS = {}     # (planner, surrogate path) -> a warmed-up model, one per process


def cached_model(planner="surrogate", surrogate=None):
    """The step model of ``planner``, made and warmed up once per process."""
    from .receding import make_model, warm_up
    key = (planner, surrogate)
    model = _MODELS.get(key)
    if model is None:
        model = make_model(planner, surrogate)
        warm_up(model)
        _MODELS[key] = model
    return model


@dataclass(frozen=True)
class RunSpec:
    """A whole receding-horizon run, by value: picklable, hashable, validated.

    Parameters
    ----------
    terrain : str, optional
        A generated terrain kind (``terrain.GENERATORS``: stones, stairs,
        mixed, flat), drawn with ``seed``; or give ``blocks``.
    seed : int
        The generated terrain's seed.
    blocks : tuple of (x_left, x_right, height), optional
        The terrain's blocks instead (``length`` optional).
    length : float, optional
        Terrain length (default: the generator's, or the last block's end).
    planner : {"surrogate", "exact"}
    surrogate : str, optional
        Surrogate file (default the shipped one); it must be readable where
        the run executes.
    horizon : float
    extra_steps : int
    plant : Plant or dict of its fields
    options : PlannerOptions or dict of its fields
    label : str, optional
        Names the run in progress and error messages (default: terrain, seed,
        planner, and the plant if it is not nominal).
    """
    terrain: str = None
    seed: int = 0
    blocks: tuple = None
    length: float = None
    planner: str = "surrogate"
    surrogate: str = None
    horizon: float = 4.0
    extra_steps: int = 0
    plant: Plant = dataclasses.field(default_factory=Plant)
    options: PlannerOptions = dataclasses.field(default_factory=PlannerOptions)
    label: str = None

    def __post_init__(self):
        from ..terrain import GENERATORS
        from .receding import check_options
        set_ = lambda k, v: object.__setattr__(self, k, v)
        if (self.terrain is None) == (self.blocks is None):
            raise SurrogateHopError("a run needs a terrain kind (terrain=...) or its blocks "
                                    "(blocks=...), not both")
        if self.terrain is not None and self.terrain not in GENERATORS:
            raise SurrogateHopError(f"unknown terrain kind {self.terrain!r}; use "
                                    f"{', '.join(GENERATORS)}")
        set_("seed", checks.seed(self.seed, "seed"))
        if self.blocks is not None:
            blocks = np.asarray(self.blocks, dtype=float)
            set_("blocks", tuple(tuple(float(v) for v in b) for b in blocks.reshape(-1, 3)))
        if self.length is not None:
            set_("length", float(checks.real_number(self.length, "length", 0.0,
                                                    lo_open=True)))
        if self.planner not in ("surrogate", "exact"):
            raise SurrogateHopError(f"unknown planner {self.planner!r}: use 'surrogate' or "
                                    "'exact'")
        horizon, _, extra = check_options(self.horizon, 1.0, self.extra_steps)
        set_("horizon", horizon)
        set_("extra_steps", extra)
        if isinstance(self.plant, dict):
            set_("plant", Plant(**self.plant))
        if isinstance(self.options, dict):
            set_("options", PlannerOptions(**self.options))
        if not isinstance(self.plant, Plant):
            raise SurrogateHopError(f"plant must be a planner.Plant or a dict of its fields, "
                                    f"got {type(self.plant).__name__}")
        if not isinstance(self.options, PlannerOptions):
            raise SurrogateHopError(f"options must be a planner.PlannerOptions or a dict of "
                                    f"its fields, got {type(self.options).__name__}")
        if self.label is None:
            where = (f"{self.terrain} seed {self.seed}" if self.terrain is not None
                     else f"terrain of {len(self.blocks)} blocks")
            plant = "" if self.plant.nominal else f", plant: {self.plant.describe()}"
            set_("label", f"run {where}, {self.planner} planner{plant}")

    def make_terrain(self):
        """The Terrain of this run."""
        from ..terrain import Terrain
        if self.terrain is not None:
            if self.length is None:
                return Terrain.generate(self.terrain, seed=self.seed)
            return Terrain.generate(self.terrain, seed=self.seed, length=self.length)
        return Terrain(np.array(self.blocks), self.length)

    def execute(self):
        """Run it here: the run record (``RunResult.to_dict()``) with
        ``wall_s``, the run's wall time (the model's warm-up excluded)."""
        from .receding import run
        model = cached_model(self.planner, self.surrogate)
        terr = self.make_terrain()
        t = time.perf_counter()
        r = run(terr, planner=model, horizon=self.horizon, extra_steps=self.extra_steps,
                plant=self.plant, options=self.options)
        record = r.to_dict()
        record["wall_s"] = time.perf_counter() - t
        return record


def _execute(spec):
    return spec.execute()


@dataclass
class SweepResult:
    """What ``run_all`` gathered: ``records[i]`` is spec i's run record, or
    None where its task failed; ``failures`` lists (i, cluster.TaskFailed
    or the exception) in spec order."""
    records: list
    failures: list

    def raise_failures(self):
        """SurrogateHopError naming the failed runs, if any."""
        if self.failures:
            i, err = self.failures[0]
            more = (f" (and {len(self.failures) - 1} more run"
                    f"{'s' * (len(self.failures) > 2)})") if len(self.failures) > 1 else ""
            raise SurrogateHopError(f"{err}{more}; the other "
                                    f"{sum(r is not None for r in self.records)} runs completed")


def run_all(specs, *, workers=None, scheduler=None, client=None, progress=None,
            stop_on_error=False):
    """Execute every RunSpec: in this process (no cluster option), or one
    task per run on a Dask cluster (``cluster.connect``); results come back
    in spec order.

    A run that raises is reported (on stderr, and in ``failures``, naming
    the run) and the others complete; with ``stop_on_error`` the first
    failure is raised instead (in-process only: a bug shows its traceback).
    ``progress(i, spec, record_or_None)`` is called as each run finishes.

    Returns
    -------
    SweepResult
    """
    from .. import cluster
    specs = list(specs)
    for s in specs:
        if not isinstance(s, RunSpec):
            raise SurrogateHopError(f"run_all takes RunSpecs, got {type(s).__name__}")
    records = [None] * len(specs)
    failures = []

    def report(i, record, error):
        records[i] = record
        if error is not None:
            failures.append((i, error))
            print(f"surrogate-hop: {error}", file=sys.stderr)
        if progress is not None:
            progress(i, specs[i], record)

    with cluster.connect(workers, scheduler, client=client) as c:
        if c is None:
            for i, s in enumerate(specs):
                try:
                    record = s.execute()
                except Exception as exc:  # noqa: BLE001 - reported, the others go on
                    if stop_on_error:
                        raise
                    report(i, None, cluster.TaskFailed(s.label, exc))
                else:
                    report(i, record, None)
        else:
            for i, record, error in cluster.map_ordered(c, _execute, specs,
                                                        labels=[s.label for s in specs]):
                report(i, record, error)
    return SweepResult(records, failures)


def plan_times(record):
    """The replan times of a run record, as an array (RunResult.plan_times)."""
    return np.array([s["plan_time_s"] for s in record["steps"] if s["plan_time_s"] is not None])


def mcot(record):
    """The record's MCOT, NaN where it has none."""
    v = record["mcot"]
    return math.nan if v is None else v
