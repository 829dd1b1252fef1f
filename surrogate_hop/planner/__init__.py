"""Receding-horizon planning (docs/model.md, section 7).

- ``nlp.py``       the NLP for fixed N: variables, constraint pieces, cost,
                   derivatives, stacked into one SQP problem;
- ``sqp.py``       the SQP method (Newton Hessian, l1 merit, warm starts);
- ``dualqp.py``    its QPs by the Goldfarb-Idnani dual active-set method;
- ``qpcheck.py``   the QP optimality test, and the active-set solves that
                   finish OSQP's fallback solves;
- ``regions.py``   the multi-start over safe-region sequences;
- ``horizon.py``   one replan: every N, every start, cheapest wins;
- ``check.py``     the exact-map check (and repair) of the step to execute;
- ``recovery.py``  a safe step on the exact map when no plan passes the check;
- ``plant.py``     what executes the checked step (the model, or a perturbed hopper);
- ``options.py``   the planner's settings a user tunes (back-offs, recovery);
- ``model.py``     the step models: surrogate and exact map;
- ``receding.py``  the loop over apexes and the run record;
- ``spec.py``      a run as a picklable unit of work (RunSpec), sweeps on a cluster;
- ``baseline.py``  the full-horizon baseline (one NLP over the whole terrain).
"""
from .baseline import run_baseline
from .nlp import Limits
from .options import PlannerOptions
from .plant import Plant
from .receding import RunResult, make_model, run, warm_up
from .spec import RunSpec, SweepResult, run_all

__all__ = ["Limits", "Plant", "PlannerOptions", "RunResult", "RunSpec", "SweepResult",
           "make_model", "run", "run_all", "run_baseline", "warm_up"]
