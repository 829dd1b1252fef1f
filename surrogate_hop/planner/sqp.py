r"""Sequential quadratic programming for the receding-horizon planner.

The planner solves the same small nonlinear program hundreds of times a
second, each time from the previous solution.  This module is a lean SQP
method for that use: a dense Newton or quasi-Newton Hessian (n is 10 to
110), QPs solved by dense active-set methods (:mod:`.dualqp`,
:mod:`.qpcheck`) with one OSQP instance per problem, whose sparsity never
changes, for what they cannot certify, and an l1 merit line search.

Problem
-------
.. math::

    \min_x f(x) \quad\text{s.t.}\quad c_l \le c(x) \le c_u,
    \qquad x_l \le x \le x_u

Equality rows have ``cl == cu``; any bound may be infinite.  The problem
object (see :class:`SQPProblem`) returns ``f``, its gradient, ``c`` and the
values of the constraint Jacobian ``J`` on a sparsity pattern fixed for the
life of the problem, all from one ``evaluate(x)`` call.

Multipliers follow OSQP's sign convention.  The Lagrangian is
``L = f + y_c' c(x) + y_x' x``; a positive multiplier means the upper bound of
its row is active, a negative one the lower bound, and an equality row's
multiplier has either sign.  ``y`` stacks ``y_c`` (m rows) over ``y_x``
(n rows, one per variable bound), exactly as OSQP orders its rows.

QP subproblem
-------------
At the iterate ``x`` with ``g = grad f(x)``, ``c = c(x)``, ``J = J(x)`` the
step ``p`` solves

.. math::

    \min_p \tfrac12 p' B p + g' p \quad\text{s.t.}\quad
    c_l - c \le J p \le c_u - c, \qquad x_l - x \le p \le x_u - x,

and the QP multipliers are the new multiplier estimates (OSQP rows
``A = [J; I]``, so the QP dual is ``(y_c, y_x)`` directly).

The OSQP problem is set up once, in the constructor, with a fixed pattern:
``P`` is the full upper triangle of the dense ``n x n`` matrix (every entry is
structural even when its value is zero) and ``A`` is the Jacobian pattern
stacked on the identity.  Index arrays computed once map the dense ``B`` and
the Jacobian values to the CSC ``.data`` order, so an iteration only fills
preallocated arrays and calls ``update(Px=, Ax=, q=, l=, u=)`` -- no sparse
matrix is built in the loop (``scipy.sparse.triu`` of a dense array would
drop entries that happen to be zero and change the pattern).  The sizes of
the data arrays are asserted at every update.  OSQP recomputes its Ruiz
scaling on every matrix update, so the placeholder values used at setup do
not matter.  The QP is warm-started from the part of the previous step not
yet taken, ``(1 - alpha) p``, and the previous QP multipliers.  A QP on
which OSQP's adaptive rho runs out of :data:`ADAPTIVE_RHO_ITER` iterations
is solved again from the same start by a second instance with rho fixed
(``_solve_qp_data``; the constant's comment says why), unless
``fixed_rho_retry`` is off (the planner's setting).

With ``coarse_eps`` (the planner's setting), ADMM first stops at that
coarser accuracy, without OSQP's polishing, and :mod:`.qpcheck` solves the
QP on the active set read off the ADMM point, keeping the result only if it
passes the QP's optimality test (feasibility, stationarity, the signs of
the active rows' multipliers) to :data:`ACTIVE_SET_TOL`; a result that
fails gives the next active set, up to :data:`ACTIVE_SET_UPDATES` times.
One that still fails sends ADMM on from where it stopped, to the accuracy of
``osqp_settings``. (OSQP's own polish is no such test: it reports success
whenever it improves on the ADMM residuals, which a wrong active set can
do; taking its word at 1e-3 put feet in ditches on four of nine benchmark
runs.) With ``active_set_first`` (the planner's setting until the dual
method below replaced it), the active-set solve is first tried on the
active set of the QP's warm start, that is the last QP's; if its result
passes, OSQP is not called at all.
Both the ordinary and the restoration QPs are solved this way. A
restoration QP whose warm start fails then goes to the primal active-set
method (``qpcheck.primal_active_set_solve``) from ``p = 0``, which
satisfies its rows: its Hessian ``J_V'J_V`` is nearly singular, and there
the primal-dual steps cycle and ADMM crawls, while the primal method's
iterates stay feasible and its objective never rises.

With ``dual_active_set`` (the planner's setting), a QP that those do not
solve (every QP, without ``active_set_first``) goes to the dual active-set
method of Goldfarb and Idnani (:mod:`.dualqp`) before OSQP. It needs no
start, finds the exact solution of the strictly convex QP (``B`` is
positive definite; a restoration QP's Hessian is ``J_V'J_V`` plus a small
multiple of the identity) or proves the rows inconsistent, and its
solution is kept only if it passes the same optimality test. OSQP then
solves only what the dense method cannot certify. On the planner's QPs
(n = 8 N) the dual method takes about 30 us at N = 3, where OSQP's ADMM
took 300-600 us; on the 450 benchmark terrains of seeds 0-149 no QP was
left to OSQP (BENCHMARKS.md). Every inconsistency it reported on seeds
0-2 (56 QPs, with the warm start's active set tried first) was confirmed
by OSQP at eps 1e-9; ten of them the planner's OSQP at 1e-5 had called
solved, with rows violated by 3e-6 to 1e-3.

OSQP outcomes are handled as follows:

* solved, solved-inaccurate or time limit: the step is used if it is
  finite; the line search is the judge of its quality. Only a solved QP's
  multipliers become the new estimates: after the others the previous ones
  are kept.
* iteration limit, on both instances (or on the adaptive one, without
  ``fixed_rho_retry``): as primal infeasible (below), except
  for a held QP, whose step is used as above (see the comment at
  :data:`ADAPTIVE_RHO_ITER` for why).
* primal infeasible (the linearised constraints are inconsistent): the
  iteration takes a restoration step instead, the Gauss-Newton step of the
  violation (``_solve_restoration_qp``):

  .. math::

      \min_p \tfrac12 \|c_V + J_V p - b_V\|^2 + \tfrac\delta2 \|p\|^2
      \quad\text{s.t.}\quad c_l - c \le J_S p \le c_u - c,
      \qquad x_l - x \le p \le x_u - x,

  where ``V`` are the equality rows and the violated inequality rows (``b``
  the bound each should meet) and ``S`` the satisfied inequality rows, which
  stay satisfied to first order. ``p = 0`` is feasible, so this QP always has
  a solution, and it removes as much of the violation as the linearisation
  allows, in one step. It is judged by the same l1 merit line search and
  keeps the multipliers. The next iteration tries the ordinary QP again if
  the step's linear model removed the violation (to :data:`RESTORE_AGAIN`
  of it); if not, the linearisation was far from consistent, and will
  likely be so at the next point too, so the next iteration starts with
  the restoration QP. If
  the merit cannot be lowered along it, the status is ``"infeasible"``: the
  point is (locally) a stationary point of the violation. If the step
  removes (next to) none of the violation in the linear model (its
  linearisation is stationary, e.g. its gradient vanishes, as at a
  degenerate point), the held QP follows: the ordinary QP with each violated
  row allowed its current violation, so ``p = 0`` is feasible and the step
  moves on the objective alone; if that fails too (after the retries
  below), the status is ``"infeasible"``. A multi-start can drop a
  hopeless start: with ``stall_iterations`` set (the planner uses
  :data:`STALL_ITERATIONS`) the status is ``"infeasible"`` at once instead
  of the held QP (on 30 benchmark terrains the held QPs cost 30 % more ADMM
  iterations and raised the mean MCOT by 0.4 %), and so it is for a solve
  whose restoration steps are predicted to remove less than
  :data:`STALL_FRACTION` of the violation for that many consecutive
  iterations.

  (This replaced a ladder of QPs asking to remove the fractions 1, 0.1,
  0.01 and 0 of each violation: most inconsistent linearisations then took
  the rung 0.1 and removed a tenth of the violation per iteration. On 30
  benchmark terrains the restoration step took 28 % fewer SQP iterations
  and 56 % fewer ADMM iterations, and infeasible starts ended after 5
  iterations instead of 9.)
* dual infeasible, non-convex or any other failure: ``B`` is replaced by a
  multiple of the identity (a steepest-descent-like step, see
  :data:`REGULARISATION_BOOST`) and the QP is solved again; after
  :data:`MAX_RECOVERY` such attempts the status is ``"qp_failed"``.

Hessian model
-------------
``B`` is a dense BFGS approximation of the Hessian of the Lagrangian, with
Powell's damping: with ``s = x+ - x`` and ``d = grad_x L(x+, y+) -
grad_x L(x, y+)`` (the bound rows are linear and cancel), if
``s'd < 0.2 s'Bs`` then ``d`` is replaced by ``r = t d + (1 - t) B s`` with
``t = 0.8 s'Bs / (s'Bs - s'd)``, which makes ``s'r = 0.2 s'Bs > 0`` and keeps
``B`` positive definite.  The initial ``B`` is the diagonal ``hessian0`` if
given, else the identity rescaled at the first update by ``d'd / s'd``
(Shanno-Phua), which gives it the curvature's units.  ``B`` is kept between
calls to :meth:`SQPSolver.solve` (``keep_hessian=True``) because consecutive
planner problems are close; :meth:`SQPSolver.reset_hessian` starts afresh.

Globalisation
-------------
The merit function is the exact l1 penalty
``phi(x) = f(x) + mu * sum_i viol_i(c(x))`` with
``viol_i = max(0, cl_i - c_i, c_i - cu_i)``.  The variable bounds are not
penalised: iterates always satisfy them, because the QP step does and trial
points are clipped to the box.  ``mu`` starts at 0 in each solve; after each QP
it is set to ``max(mu_needed, (mu + mu_needed) / 2)`` with
``mu_needed = (1 + MERIT_MARGIN_REL) max|y_c| + MERIT_MARGIN_ABS``.  Being at
least ``max|y_c|`` makes the QP step a descent direction of ``phi``; letting
the excess decay (Powell's rule) keeps a penalty inflated by early multiplier
estimates from rejecting full steps near the solution (Maratos effect).
The directional derivative used by the Armijo test is the change of the
linear model of ``phi``, ``D = g'p + mu (||viol(c + J p)||_1 -
||viol(c)||_1)``.  Backtracking starts
at ``alpha = 1``, takes the minimiser of the quadratic interpolant of
``phi(x + alpha p)`` safeguarded to ``[0.1, 0.5] alpha``, and stops after
``max_line_search`` trials.  A failed line search triggers the same
regularised retry as a failed QP, then the status ``"line_search_failed"``
(after a restoration step: ``"infeasible"`` at once, see above).
A step with ``D >= 0`` (possible only through QP inexactness or a
restoration step that removes no violation) is not searched but counts as a
failed search, since accepting tiny steps within rounding noise would stall
the method. When the full step of an ordinary QP that OSQP solved fails the
Armijo test, one second-order correction is tried before backtracking (the
Maratos effect; ``_second_order_correction``). After a QP it did not finish
the step is only a direction, and a correction of it cost a second
unfinished QP: on a planner start whose QPs all ran out of ADMM iterations
(mixed seed 19), four fifths of its QP time.

Convergence
-----------
A pair ``(x, y)`` is accepted (status ``"converged"``) when all of:

* primal feasibility: every constraint row is violated by at most
  ``tol_feas * (1 + |b|)``, ``b`` the violated bound (bounds on ``x`` hold
  exactly by construction);
* stationarity: ``||g + J' y_c + y_x||_inf <= tol_opt``;
* complementarity and multiplier signs:
  ``max_i min(|y_i|, slack of the bound y_i points to) <= tol_opt``.

The test is applied at the start point (with ``y0``, or zeros), after each QP
at the current point with the new QP multipliers, and after each accepted
step at the new point.  A QP step with ``||p||_inf <= tol_step`` also ends the
solve: ``"converged"`` if the point is feasible, ``"infeasible"`` if not
(a stationary point of the infeasibility).  With ``stall_iterations`` set,
steps (ordinary or restoration) that leave the merit where it was
(:data:`FLAT_MERIT`) in that many consecutive iterations end it as
``"stalled"``, at the point reached, and so do that many consecutive
steps of at most :data:`SHORT_STEP` of their QPs' steps.
With ``cost_bound`` set (a multi-start's best cost so far, with a
margin), a solved ordinary QP at a point within :data:`DOMINATED_FEAS` of
feasible whose step's model still leaves the objective above the bound,
``f + min(g'p + p'Bp / 2, 0) > cost_bound``, ends the solve as
``"dominated"``: near a solution the Newton model's decrease estimates
what is left to gain, and this start would not beat the one it is
compared with. With ``cost_ceiling`` set (the best cost so far, with a
wide margin), a start still farther than :data:`DOMINATED_FEAS` from
feasible after :data:`CEILING_AFTER` iterations, at a point whose
objective exceeds the ceiling, ends as ``"unpromising"``: far from both
feasibility and the best cost, where the Newton model says nothing yet.
Otherwise the solve stops with
``"max_iter"`` after ``max_iter`` SQP iterations.

Counting
--------
``iterations`` is the number of SQP iterations (each builds one QP model; a
recovery re-solve counts in ``qp_iterations`` but not as a new iteration),
``qp_iterations`` the total of OSQP's ADMM iterations, ``osqp_solves`` the
QPs that reached OSQP (the dense methods above left them) and
``evaluations`` the exact number of ``problem.evaluate`` calls (one at the
start point plus one per line-search trial; the accepted trial's
derivatives are reused).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import osqp
from numba import njit
from scipy import sparse

from ..errors import SurrogateHopError
from .qpcheck import (active_set_solve, dense_jacobian, load_kernels as load_qp_kernels,
                      primal_active_set_solve)
from .dualqp import (FAILED as DUAL_FAILED, INFEASIBLE as DUAL_INFEASIBLE,
                     SOLVED as DUAL_SOLVED, dual_active_set_solve,
                     load_kernels as load_dual_kernels)
from .spectrum import floor_spectrum

# --- OSQP -------------------------------------------------------------------
# osqp >= 1.0 setting names (0.6 called polishing "polish").  The SQP's
# stationarity test can be no better than the QP's residuals, but polishing
# (an active-set solve after ADMM) normally makes them ~1e-13, so the ADMM
# tolerances are only the fallback accuracy: 1e-7 cost 2-5x more ADMM
# iterations near convergence than 1e-6 without saving an SQP iteration on
# the test problems.  Checking termination every 5 ADMM iterations (default
# 25) pays off because warm-started QPs often finish in a few dozen.
# 25 Ruiz scaling passes (default 10): on QPs captured from planner runs,
# 20 % fewer ADMM iterations and p99 errors 3e-3 instead of 5e-2 (the
# planner's Hessians span 5-6 decades; 50 or 100 passes gain nothing more).
# Primal infeasibility is declared at eps_prim_inf = 1e-3 (default 1e-4):
# on QPs captured from planner runs that halves the ADMM iterations spent on
# inconsistent linearisations without declaring any QP infeasible that the
# default solved (1e-2 did, on 11 of 400).
# Note: osqp 1.x prints "Polishing not needed - no active set ..." even with
# verbose off (osqp/osqp#785) when a QP has no active row; planner problems
# have equality rows, which are always active.
OSQP_DEFAULTS = {
    "verbose": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "polishing": True,
    "polish_refine_iter": 5,
    "max_iter": 4000,          # bounded: a stuck QP must not stall the planner
    "adaptive_rho": True,
    "check_termination": 5,
    "warm_starting": True,
    "scaling": 25,
    "eps_prim_inf": 1e-3,
}

# OSQP statuses whose primal-dual pair is still a usable (maybe inexact) step.
_QP_USABLE = frozenset(int(s) for s in (
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED,
))
# OSQP statuses saying the linearised constraints are inconsistent.
_QP_INFEASIBLE = frozenset(int(s) for s in (
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
))
_QP_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_QP_PRIMAL_INFEASIBLE_STATUS = int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE)
_QP_MAX_ITER = int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
# OSQP's adaptive rho can run away on the planner's QPs: on some, its
# estimate climbs to 1e3-1e6 and the dual residual stalls at 1e-2 until the
# iteration limit (10 % of the QPs, half of the QP time, on nine benchmark
# runs). Of 26 such QPs captured from a run, adaptive rho solved 6 within
# 4000 ADMM iterations; rho fixed at 1 solved 25, in a median of 202, but
# fixed rho is slower on the rest (1.8x the ADMM iterations over whole
# runs). So a QP gets ADAPTIVE_RHO_ITER iterations with adaptive rho, and
# one that runs out of them is solved again, from the same start, by a
# second OSQP instance with rho fixed at FIXED_RHO for the rest of
# max_iter. On the 30 terrains of seeds 0-9: ADMM iterations -20 %, replan
# median -10 to -13 % (500 or 2000 in place of 1000 cost 9-12 % more ADMM
# iterations; rho 0.3 or 3 made no clear difference).
#
# The QPs that neither instance solves (8 % on nine runs, a third of the QP
# time) are taken as inconsistent linearisations, and the iteration takes
# the restoration step: some of them are infeasible by 4e-6, too little for
# OSQP to certify at eps_prim_inf, and in the others the dual residual
# stalls while the multipliers grow, as where the constraints' gradients
# turn dependent. Stepping on their unfinished ADMM points instead cost
# 17 % more ADMM iterations and 16 % more time on the 30 terrains of seeds
# 0-9, side by side, for a mean MCOT within 0.1 % (on all 150: the same 149
# arrived, mean MCOT equal to 1e-4). Held QPs keep their unfinished steps:
# they are what is left once restoration has failed.
_NO_VALUES = np.empty(0)   # an empty array argument of _squares_finite

ADAPTIVE_RHO_ITER = 1000
FIXED_RHO = 1.0
# Optimality tolerance of the active-set solve (``coarse_eps`` and
# ``active_set_first``, see qpcheck): tighter than the ADMM accuracy it
# replaces, loose enough for the round-off of a dense solve.
ACTIVE_SET_TOL = 1e-7
# Primal-dual active-set steps after the first active set fails its test
# (qpcheck). On 12 benchmark runs (seeds 0-3; with coarse_eps, before
# active_set_first and RESTORE_AGAIN): 0, 1, 3, 8 and 20 steps left
# 1,562, 1,041, 738, 635 and 599 QPs to finish by ADMM (of about 6,300),
# for 1.12, 1.04, 0.86, 0.83 and 0.83 million ADMM iterations; the
# restoration QPs, nearly singular, gain most.
ACTIVE_SET_UPDATES = 8
# Limit on working-set changes of the primal active-set method
# (qpcheck.primal_active_set_solve), which the restoration QPs get from
# p = 0 when their warm start's active set fails: their Hessian J_V'J_V is
# nearly singular, and there the primal-dual steps cycle and ADMM crawls.
PRIMAL_ACTIVE_SET_ITER = 100
# Limit on active-set changes of the dual method (dualqp, dual_active_set).
DUAL_ACTIVE_SET_CHANGES = 200
# ... starting from the active set of the warm-start multipliers (dualqp's
# y_warm): ordinary QPs at N = 3 27.0 -> 19.8 us, replans -4.6 % (paired,
# seeds 0-9); False starts every QP cold, from the equalities alone
DUAL_WARM_START = True
_QP_OK, _QP_PRIMAL_INFEASIBLE, _QP_FAILED = 0, 1, 2
# The QP of an iteration: the ordinary one; the restoration QP, when that is
# infeasible; the held QP, when the restoration step cannot lower the merit.
_ORDINARY, _RESTORE, _HOLD = 0, 1, 2

# Hot-loop idiom, measured at n = 20: the ndarray methods (.dot, .max, .take)
# skip numpy's Python-level dispatch, which costs more than the arithmetic
# itself at these sizes (e.g. a.dot(a) 0.3 us, a @ a 0.55 us, np.max(a)
# 1.8 us, a.max() 0.75 us); what still cost more is in kernels below.

# --- globalisation ----------------------------------------------------------
ARMIJO_SLOPE = 1e-4        # fraction of the predicted merit decrease required
BACKTRACK_MIN = 0.1        # never shrink alpha by more than 10x per trial
BACKTRACK_MAX = 0.5        # ... nor by less than 2x, so the search terminates
MAX_LINE_SEARCH = 20       # default trial cap: 0.5**20 ~ 1e-6 of the QP step
MERIT_MARGIN_REL = 0.1     # mu exceeds max|y_c| by 10 % ...
MERIT_MARGIN_ABS = 1e-4    # ... plus this, so D < 0 survives an inexact QP
# Each iteration mu keeps this fraction of its excess over what the current
# multipliers need (Powell 1978).  A penalty left inflated by early, poor
# multiplier estimates makes the l1 merit reject full steps near the solution
# (the Maratos effect) and the method crawl.
MERIT_MU_RELAX = 0.5
MERIT_RHO = 0.5             # share of the violation decrease the penalty must cover
MERIT_ROUNDOFF = 1e2 * np.finfo(float).eps  # merit noise tolerated in Armijo

# --- recovery ---------------------------------------------------------------
# Levenberg-Marquardt term of the restoration QP, relative to the largest
# diagonal entry of J_V'J_V: it makes the step the least-norm one where the
# violated rows leave directions free (1e-5 lowered the MCOT less and cost
# 18 % more ADMM iterations on 30 benchmark terrains).
RESTORATION_REG = 1e-8
# A start whose restoration steps are predicted to remove less than
# STALL_FRACTION of its violation in STALL_ITERATIONS consecutive iterations
# is taken as infeasible: the linearisation then cannot even approach the
# constraints (0.05 and 0.3 did no better on 30 benchmark terrains).
STALL_FRACTION = 0.1
# A restoration step predicted to remove less than this fraction of the
# violation finds its linearisation stationary (the held QP follows).
RESTORATION_STATIONARY = 1e-6
# After a restoration step whose linear model left more than this fraction
# of the violation, the next iteration skips the ordinary QP (a QP that
# OSQP would most likely have to certify infeasible) and starts with the
# restoration QP. On the 30 terrains of seeds 0-9, side by side, twice
# with the cores swapped: ADMM iterations -27 %, SQP iterations +1.7 %,
# replan median -8 % and -16 %, p99 71 -> 57 and 72 -> 55 ms, one run's
# MCOT moved (stones:3, +1 %); 1e-3 did as well (ADMM -31 %), 0.1 less
# (on 12 runs: ADMM -19 %, against -23 % for 0.01). (Tried before the
# coarse ADMM and active-set solves made restoration QPs cheaper, it saved
# ADMM iterations but no time.) Such a restoration QP is warm-started from
# the last one's multipliers, not the last ordinary QP's: on seeds 0-9,
# twice side by side, ADMM iterations -8 %, replan median -13 % and -5 %,
# two runs' MCOT moved (stairs:7 -4.9 %, to the exact planner's; stones:3
# +0.5 %).
RESTORE_AGAIN = 0.01
STALL_ITERATIONS = 2
# Largest relative constraint violation (as in ``abandon``) at which the
# ``cost_bound`` test applies. Replayed by ``python bench/dominance.py
# --seeds $(seq 0 149)`` on the 7,342 replans of seeds 0-149 of each kind,
# recorded with the planner's stops off, with the bound the replan's best
# usable cost so far plus 2 % (horizon.DOMINANCE_MARGIN): 1e-3, 1e-2, 3e-2
# and 0.1 cut 10.9 %, 16.0 %, 19.2 % and 23.4 % of the SQP iterations, and
# the replan lost its cheapest plan in 6, 13, 57 and 217 (by up to 6.4 %
# and 13.7 %). Without the margin, 1e-2 lost it in 34.
DOMINATED_FEAS = 1e-2
# The ``cost_ceiling`` test applies from this iteration on, at points
# farther than DOMINATED_FEAS from feasible (where the cost_bound test does
# not). Replayed as above, with the dominance stop as set and the ceiling
# the best usable cost so far plus half its magnitude
# (horizon.UNPROMISING_MARGIN): from the first iteration on, both stops cut
# 31.9 % of the SQP iterations (16.0 % the dominance stop alone) and 14 of
# the 7,342 replans lose their cheapest plan (13 alone), by at most 6.4 %;
# from the second, 24.6 % and 13; at the start point itself, 39.3 % and
# 234: a cold start's first cost says little, its cost after one step a
# great deal.
CEILING_AFTER = 1
# A multi-start solve whose steps lower the l1 merit by at most
# FLAT_MERIT (relative) in STALL_ITERATIONS consecutive iterations stops
# with status "stalled" at the point reached: it is as good as the solve
# gets. Without this, planner starts that had stopped moving (violation
# ~2e-6: above tol_feas, well within the planner's usable bound) went on to
# max_iter, each iteration's QPs running out of ADMM iterations on both OSQP
# instances and its line search backtracking to alpha ~ 1e-10: over 1 s
# of one replan on mixed seeds 13 and 19. On the 150 benchmark terrains,
# side by side: ADMM iterations -18 %, whole benchmark -11 to -19 %, the
# longest replan 1.2-1.3 s -> 0.43-0.46 s, 8 runs' MCOT moved (mean
# -0.03 %). Restoration steps count too: on stairs seed 3 a start
# alternated ordinary QPs whose steps the line search rejected with
# restoration steps it accepted at alpha ~ 1e-12 (the merit's rounding
# noise), violation fixed at 1.9e-5, for 40 iterations and 0.47 s of one
# replan; it now stops after 9.
FLAT_MERIT = 1e-10
# ... and so does one whose line search takes at most SHORT_STEP of its
# QPs' steps in STALL_ITERATIONS consecutive iterations. On stairs
# seed 17 a start crept on like that, each QP "solved inaccurate" after
# 2,000 ADMM iterations and each step 0.4 % of its QP's, for 35 iterations
# and 0.12 s of one replan (on 33 benchmark runs three starts of 1,839 met
# the rule, none of which converged). The rule first held only after QPs
# that OSQP did not finish; on mixed seed 11 a start crept on 0.1-0.2 % of
# the steps of solved QPs (2,100 ADMM iterations each), its cost falling
# by 1e-5 an iteration at a violation of 3.6e-5, to the 50-iteration limit:
# 0.19 s of one replan. On the 150 benchmark terrains the rule now cuts 8
# starts, none of which converged (5 were their replan's cheapest plan, at
# the usable point they had reached). Steps of exactly 1 % count (two
# backtracks at the 0.1 floor; on stones seed 36 a start took 30 of them in
# a row, 0.17 s): 14 starts cut, none converged, the longest replan 173 ->
# 96 ms, three runs' MCOT +0.7 % to +3.1 %, the mean +0.03 %. Restoration
# steps count too: on stones seed 0 a warm start crept on restoration steps
# of 10 % and then 1 %, its violation 4.8e-4 -> 1.8e-4 (not usable), to the
# 50-iteration limit; on the 450 terrains of seeds 0-149 the rule now cuts
# two more starts, and no run's MCOT moved.
SHORT_STEP = 0.01
MAX_RECOVERY = 2            # regularised retries after a QP/line-search failure
REGULARISATION_BOOST = 10.0  # growth of the identity multiple per retry
REGULARISATION_MIN = 1e-8   # floor of that multiple, keeps P positive definite

# --- BFGS -------------------------------------------------------------------
EIG_FLOOR = 1e-6            # smallest eigenvalue kept, relative, in exact mode
CURVATURE_FLOOR = 1e-8      # absolute eigenvalue floor in exact mode: a proximal
                            # term that keeps flat directions from taking huge steps
# After a full ordinary step no longer than this (in every variable), the
# next iteration keeps the last Newton Hessian instead of building a new
# one: over so short a step the Lagrangian's Hessian hardly changes, and a
# Hessian one step old keeps the convergence superlinear (Shamanskii's
# lagged Newton). On seeds 0-9: Newton Hessians -20 % (5,935 -> 4,776),
# SQP iterations +0.4 %; at 0.1, -34 % and +3.3 %.
HESSIAN_REUSE_STEP = 1e-2
AUGMENT_RHO0 = 1e-2         # first weight of J_E'J_E added to the exact Hessian
AUGMENT_RHO_MAX = 1.0       # ... and the largest
POWELL_DAMPING = 0.2        # s'r >= 0.2 s'Bs after damping (Powell 1978)
SHANNO_SCALE_RANGE = (1e-6, 1e6)  # clamp of the first-update identity scale
BFGS_MIN_STEP = 1e-300      # s's below this: the update is pure roundoff


@runtime_checkable
class SQPProblem(Protocol):
    """What :class:`SQPSolver` needs from a problem (structural typing).

    Any object with these attributes works; subclassing is not required.
    The bounds are read again at every :meth:`SQPSolver.solve`, so a
    receding-horizon loop may change them in place between solves; the sizes
    and the Jacobian pattern are read once, by the solver's constructor.

    Attributes
    ----------
    n : int
        Number of variables.
    m : int
        Number of general constraints (rows of ``c``).
    xl, xu : ndarray, shape (n,)
        Variable bounds, ``xl <= xu``; entries may be ``-inf`` / ``inf``.
    cl, cu : ndarray, shape (m,)
        Constraint bounds, ``cl <= cu``; ``cl == cu`` for equality rows.
    jac_rows, jac_cols : ndarray of int, shape (nnz,)
        Row and column of each structurally nonzero entry of the constraint
        Jacobian ``dc/dx``; no duplicates.  Fixed for the life of the problem.
    """

    n: int
    m: int
    xl: np.ndarray
    xu: np.ndarray
    cl: np.ndarray
    cu: np.ndarray
    jac_rows: np.ndarray
    jac_cols: np.ndarray

    def evaluate(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray,
                                               np.ndarray]:
        """Objective, its gradient, constraints and Jacobian values at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        f : float
        grad_f : ndarray, shape (n,)
        c : ndarray, shape (m,)
        jac_data : ndarray, shape (nnz,)
            ``dc[jac_rows[k]] / dx[jac_cols[k]]``.  The solver copies all
            outputs, so ``evaluate`` may reuse its output buffers.

        A problem may also have ``evaluate_into(x, g, c, jd) -> f``, which
        writes every entry of ``grad_f``, ``c`` and ``jac_data`` into the
        given float arrays of those shapes; the solver then evaluates into
        buffers of its own and copies nothing.
        """
        ...


@njit(cache=True)
def _convexify(H, jd, jac_rows, jac_cols, eq_mask, rho, curvature_floor, B):
    """The Newton Hessian of ``SQPSolver._set_exact_hessian``, into ``B``.

    ``(H + H')/2 + rho J_E' J_E`` (J_E the rows of ``eq_mask``; rho grows
    tenfold from the given value until the spectrum's least eigenvalue
    reaches the floor, up to AUGMENT_RHO_MAX), then every eigenvalue's
    magnitude floored at ``max(EIG_FLOOR max|lambda|, curvature_floor)``
    (:func:`.spectrum.floor_spectrum`, which finds only the eigenvectors
    that change). Returns the rho used. (EIG_FLOOR and AUGMENT_RHO_MAX are
    read when numba compiles the kernel.)
    """
    n = H.shape[0]
    m = eq_mask.size
    J = dense_jacobian(jd, jac_rows, jac_cols, m, n)
    for i in range(m):
        if not eq_mask[i]:
            J[i, :] = 0.0
    JtJ = J.T @ J
    Hs = 0.5 * (H + H.T)
    has_eq = eq_mask.any()
    while True:
        Ht = Hs + rho * JtJ if has_eq else Hs
        lam_min, floor = floor_spectrum(Ht, EIG_FLOOR, curvature_floor, B)
        if lam_min >= floor or not has_eq or rho >= AUGMENT_RHO_MAX:
            break
        rho *= 10.0
    return rho


@njit(cache=True)
def _restoration_qp(jd, jac_rows, jac_cols, eq_mask, reg, l, u, P, q):
    """The restoration QP of ``SQPSolver._solve_restoration_qp`` from the
    ordinary QP's row bounds ``l, u`` (OSQP order: the m constraint rows,
    then the n variable bounds), in place.

    V are the equality rows and the rows the step's bounds say are violated
    (``l_i > 0`` or ``u_i < 0``), each with its residual ``r_i = c_i - b_i``
    (b the bound it violates; ``-l_i`` or ``-u_i``). Fills ``P = J_V'J_V``
    plus ``reg`` times its largest diagonal entry on the diagonal and ``q =
    J_V' r``, and frees the rows of V in ``l, u`` (they are in the cost).
    """
    n = q.size
    m = eq_mask.size
    J = dense_jacobian(jd, jac_rows, jac_cols, m, n)
    P[:, :] = 0.0
    q[:] = 0.0
    for i in range(m):
        if u[i] < 0.0:
            r = -u[i]
        elif l[i] > 0.0 or eq_mask[i]:
            r = -l[i]
        else:
            continue
        for a in range(n):
            ja = J[i, a]
            if ja != 0.0:
                q[a] += ja * r
                for b in range(n):
                    P[a, b] += ja * J[i, b]
        l[i] = -np.inf
        u[i] = np.inf
    d = 1e-300
    for a in range(n):
        d = max(d, P[a, a])
    for a in range(n):
        P[a, a] += reg * d


def _optional_number(value, name, what, valid):
    """``value`` as a float, or None; a SurrogateHopError naming ``name``
    and ``what`` it must be unless ``valid(float)`` holds."""
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not valid(number):
        raise SurrogateHopError(f"{name} must be {what} or None, got {value!r}")
    return number


# --- the loop's small measures, one kernel each -------------------------------
# Each replaced a few numpy calls whose dispatch cost more than their
# arithmetic (2-4 us a call, 30,000 calls in 30 benchmark runs). They give
# the same bits as the numpy they replaced: J'v and J p accumulate in the
# order of the Jacobian's entries, as np.bincount did, and the violation's
# sum is numpy's pairwise summation (_pairwise_sum), so the iterates did not
# change.

@njit(cache=True)
def _jacobian_product(jd, out_index, in_index, vec, out):
    """``out[out_index[k]] += jd[k] vec[in_index[k]]`` over the Jacobian's
    entries, ``out`` zeroed first: ``J p`` with (rows, cols), ``J' v`` with
    (cols, rows). (Filled in place: an array returned by a kernel costs
    about 0.5 us to hand back to Python.)"""
    out[:] = 0.0
    for k in range(jd.size):
        out[out_index[k]] += jd[k] * vec[in_index[k]]


@njit(cache=True)
def _abs_max(a):
    """``abs(a).max()`` (0 if empty, NaN if any entry is), without
    numpy's temporary and reduction wrapper: 0.2 us instead of 1.5."""
    r = 0.0
    for v in a:
        v = abs(v)
        if v > r or v != v:
            r = v
            if v != v:
                break
    return r


@njit(cache=True)
def _lagrangian_gradient(jd, jac_rows, jac_cols, g, y, jty, grad):
    """``jty = J' y_c`` and ``grad = g + jty + y_x`` (``y = (y_c, y_x)``, as
    numpy's two additions round it), in place; returns ``max |grad|``."""
    _jacobian_product(jd, jac_cols, jac_rows, y, jty)
    m = y.size - g.size
    for j in range(g.size):
        grad[j] = g[j] + jty[j] + y[m + j]
    return _abs_max(grad)


@njit(cache=True)
def _model_violation(jd, jac_rows, jac_cols, c, p, cl, cu, work):
    """The l1 violation of the linearised rows ``c + J p`` (``work``, size m,
    receives them)."""
    _jacobian_product(jd, jac_rows, jac_cols, p, work)
    for i in range(c.size):
        work[i] = c[i] + work[i]
    return _violation_kernel(cl, cu, work)


@njit(cache=True)
def _qp_measures(jd, jac_rows, jac_cols, g, c, p, y, B, cl, cu, jty, grad, work):
    """What the SQP loop reads off a QP's step ``p`` and multipliers ``y``
    at its point (one call for six kernels' results, each with their bits):
    ``max |grad L|`` (``jty`` and ``grad`` filled as by
    :func:`_lagrangian_gradient`), the l1 violation of the linearised rows
    (:func:`_model_violation`), ``max |p|``, ``max |y_c|``, ``g' p`` and the
    model's curvature ``p' B p`` along the step."""
    stat = _lagrangian_gradient(jd, jac_rows, jac_cols, g, y, jty, grad)
    viol_model = _model_violation(jd, jac_rows, jac_cols, c, p, cl, cu, work)
    return (stat, viol_model, _abs_max(p), _abs_max(y[:c.size]), np.dot(g, p),
            np.dot(p, np.dot(B, p)))


@njit(cache=True)
def _accepted_measures(jd, jac_rows, jac_cols, g, y, c, x_new, x, p, alpha, cl, cu,
                       cl_iscale, cu_iscale, jty, grad, p_ws):
    """What the SQP loop reads off an accepted step, at the new point:
    ``max |grad L|`` (:func:`_lagrangian_gradient`), the relative
    feasibility (:func:`_feasibility_kernel`) and ``max |x_new - x|``, and
    ``p_ws = (1 - alpha) p``, the part of the step the linear model says
    remains (each as numpy rounds it)."""
    stat = _lagrangian_gradient(jd, jac_rows, jac_cols, g, y, jty, grad)
    feas = _feasibility_kernel(cl, cu, cl_iscale, cu_iscale, c)
    dx = _abs_max(x_new - x)
    for i in range(p.size):
        p_ws[i] = (1.0 - alpha) * p[i]
    return stat, feas, dx


@njit(cache=True)
def _step_bounds_kernel(cl, cu, xl, xu, c, x, l, u):
    """``l = (cl - c, xl - x)``, ``u = (cu - c, xu - x)``: the QP's row
    bounds for a step from ``x`` (as numpy's four subtractions round them)."""
    m = c.size
    for i in range(m):
        l[i] = cl[i] - c[i]
        u[i] = cu[i] - c[i]
    for j in range(x.size):
        l[m + j] = xl[j] - x[j]
        u[m + j] = xu[j] - x[j]


@njit(cache=True)
def _trial_point(x, p, alpha, xl, xu, out):
    """``out = min(max(x + alpha p, xl), xu)``, as numpy rounds it."""
    for i in range(x.size):
        out[i] = min(max(x[i] + alpha * p[i], xl[i]), xu[i])


@njit(cache=True)
def _block_sum(a, lo, n):
    """``a[lo:lo + n].sum()`` for n <= 128 as numpy sums it: in order below
    8 entries, else in eight interleaved partial sums."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(a, lo, n):
    """``a[lo:lo + n].sum()`` exactly as numpy sums a contiguous float64
    array: blocks of up to 128 (:func:`_block_sum`), halves (rounded down
    to a multiple of 8) summed pairwise above that. numpy recurses; this
    walks the same tree with a stack (numba's cache does not survive a
    recursive kernel: loaded in a second process, it crashed)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    los = np.empty(128, dtype=np.int64)    # nodes to visit (a depth of 128
    ns = np.empty(128, dtype=np.int64)     # halvings is far beyond any n)
    seen = np.zeros(128, dtype=np.bool_)
    values = np.empty(128)                 # sums of the nodes done
    los[0], ns[0] = lo, n
    top, done = 1, 0
    while top:
        t = top - 1
        if ns[t] <= 128:
            values[done] = _block_sum(a, los[t], ns[t])
            done += 1
            top -= 1
        elif seen[t]:            # both halves done, the left one first
            values[done - 2] = values[done - 2] + values[done - 1]
            done -= 1
            top -= 1
        else:
            seen[t] = True
            half = ns[t] // 2
            half -= half % 8
            los[top], ns[top], seen[top] = los[t] + half, ns[t] - half, False
            los[top + 1], ns[top + 1], seen[top + 1] = los[t], half, False
            top += 2
    return values[0]


@njit(cache=True)
def _violation_kernel(cl, cu, c):
    """``sum_i max(0, cl_i - c_i, c_i - cu_i)``."""
    v = np.empty(c.size)
    for i in range(c.size):
        v[i] = max(max(cl[i] - c[i], c[i] - cu[i]), 0.0)
    return _pairwise_sum(v, 0, v.size)


@njit(cache=True)
def _feasibility_kernel(cl, cu, cl_iscale, cu_iscale, c):
    """Largest violation relative to ``1 + |bound|``, at least 0."""
    worst = 0.0
    for i in range(c.size):
        worst = max(worst, (cl[i] - c[i]) * cl_iscale[i], (c[i] - cu[i]) * cu_iscale[i])
    return worst


@njit(cache=True)
def _squares_finite(f, g, c, jd):
    """Whether ``f + g'g + c'c + jd'jd`` is finite: every entry is, barring
    entries beyond 1e154, which are as unusable as NaN. (Also the test of a
    QP's pair, ``f = 0`` and an empty ``jd``.)"""
    s = f
    for a in (g, c, jd):
        for i in range(a.size):
            s += a[i] * a[i]
    return np.isfinite(s)


@njit(cache=True)
def _max_violation_kernel(lo, hi, c, x):
    """The largest bound violation of the rows ``(c, x)`` stacked like
    OSQP's (bounds ``lo, hi``), at least 0."""
    m = c.size
    worst = 0.0
    for i in range(lo.size):
        zi = c[i] if i < m else x[i - m]
        worst = max(worst, lo[i] - zi, zi - hi[i])
    return worst


@njit(cache=True)
def _complementarity_kernel(lo, hi, c, x, y):
    """``max_i min(|y_i|, slack on the side y_i points to)``, at least 0, over
    the rows ``(c, x)`` stacked like OSQP's (bounds ``lo, hi``)."""
    m = c.size
    worst = 0.0
    for i in range(y.size):
        zi = c[i] if i < m else x[i - m]
        up = min(max(y[i], 0.0), hi[i] - zi)
        down = min(max(-y[i], 0.0), zi - lo[i])
        worst = max(worst, up, down)
    return worst


@njit(cache=True)
def _bounds_kernel(cl, cu, xl, xu, lo, hi, cl_iscale, cu_iscale, eq_mask):
    """Stack the bounds like OSQP's rows (``lo, hi``: constraints, then
    variables), fill ``1 / (1 + |bound|)`` of the rows' bounds (an infinite
    bound capped at 1e300, so that ``(-inf - c) * scale`` stays -inf, not
    NaN) and the rows' equality mask; False if some ``lo > hi`` or NaN."""
    m = cl.size
    for i in range(m):
        lo[i] = cl[i]
        hi[i] = cu[i]
        cl_iscale[i] = 1.0 / (1.0 + min(abs(cl[i]), 1e300))
        cu_iscale[i] = 1.0 / (1.0 + min(abs(cu[i]), 1e300))
        eq_mask[i] = cl[i] == cu[i]
    for i in range(xl.size):
        lo[m + i] = xl[i]
        hi[m + i] = xu[i]
    ok = True
    for i in range(lo.size):
        if not lo[i] <= hi[i]:
            ok = False
    return ok


def load_kernels():
    """Load (or, on a fresh install, compile) the numba kernels that a
    solve may call only on some problems: the restoration QP's assembly,
    the second-order correction's J p and the active-set methods. A
    planner's warm-up may meet no restoration QP or correction, and the
    first one inside a replan would pay for the load."""
    n, m = 1, 1
    P, q = np.empty((n, n)), np.empty(n)
    l, u = np.array([0.5, -1.0]), np.array([0.5, 1.0])
    idx = np.zeros(1, dtype=np.int64)
    _restoration_qp(np.ones(1), idx, idx, np.ones(m, dtype=np.bool_), RESTORATION_REG,
                    l, u, P, q)
    # J p of a second-order correction, called from Python only there
    _jacobian_product(np.ones(1), idx, idx, q, np.empty(m))
    return load_qp_kernels() and load_dual_kernels()


@dataclass
class SQPResult:
    """Outcome of :meth:`SQPSolver.solve`.

    Attributes
    ----------
    x : ndarray, shape (n,)
        Final iterate (the best point accepted by the line search).
    y : ndarray, shape (m + n,)
        Multipliers in OSQP's convention: ``y[:m]`` for the constraint rows
        (``y_c``), ``y[m:]`` for the variable bounds (``y_x``); positive means
        the upper bound is active.  Stationarity reads
        ``grad f + J' y_c + y_x = 0``.  Pass it back as ``y0`` to warm-start.
    f : float
        Objective at ``x``.
    success : bool
        ``status == "converged"``.
    status : str
        ``"converged"``, ``"max_iter"``, ``"line_search_failed"``,
        ``"qp_failed"``, ``"infeasible"``, or, with ``abandon``,
        ``stall_iterations``, ``cost_bound`` or ``cost_ceiling`` set,
        ``"abandoned"``, ``"stalled"``, ``"dominated"`` or
        ``"unpromising"`` (see the module docstring).
    iterations : int
        SQP iterations (QP models built).
    qp_iterations : int
        Total OSQP (ADMM) iterations, recovery re-solves included.
    osqp_solves : int
        QPs that reached OSQP (not solved by the dense active-set methods).
    evaluations : int
        Calls of ``problem.evaluate``.
    max_violation : float
        Largest absolute violation of a constraint or variable bound at ``x``.
    kkt : float
        Stationarity ``||grad f + J' y_c + y_x||_inf`` at ``(x, y)``.
    complementarity : float
        ``max_i min(|y_i|, slack)`` at ``(x, y)``; 0 for an exact KKT point.
    time_s : float
        Wall-clock time of the solve, seconds.
    """

    x: np.ndarray
    y: np.ndarray
    f: float
    success: bool
    status: str
    iterations: int
    qp_iterations: int
    osqp_solves: int
    evaluations: int
    max_violation: float
    kkt: float
    complementarity: float
    time_s: float

    @property
    def y_c(self) -> np.ndarray:
        """Constraint multipliers, ``y[:m]``."""
        return self.y[: self.y.size - self.x.size]

    @property
    def y_x(self) -> np.ndarray:
        """Variable-bound multipliers, ``y[m:]``."""
        return self.y[self.y.size - self.x.size:]


class SQPSolver:
    """Warm-startable SQP solver for one :class:`SQPProblem` instance.

    Parameters
    ----------
    problem : SQPProblem
        The nonlinear program; its sizes and Jacobian pattern are frozen here.
    max_iter : int, optional
        Maximum SQP iterations per solve.
    tol_opt : float, optional
        Stationarity and complementarity tolerance (absolute).
    tol_feas : float, optional
        Constraint violation tolerance, relative to ``1 + |bound|``.
    tol_step : float, optional
        A QP step with ``||p||_inf`` below this ends the solve.
    osqp_settings : dict, optional
        Overrides of :data:`OSQP_DEFAULTS` (osqp 1.x names).
    hessian0 : array_like, shape (n,), optional
        Positive diagonal of the initial Hessian model; default identity,
        rescaled at the first BFGS update.
    keep_hessian : bool, optional
        Keep the BFGS matrix from one solve to the next (default ``True``).
    max_line_search : int, optional
        Cap on merit evaluations per line search.
    abandon : (int, float), optional
        ``(k, v)``: give up (status ``"abandoned"``) once ``k`` iterations
        are done and the scaled constraint violation still exceeds ``v``.
    stall_iterations : int, optional
        Stop as ``"infeasible"`` after this many consecutive restoration
        steps predicted to remove less than :data:`STALL_FRACTION` of the
        violation, and as ``"stalled"`` after this many consecutive
        steps that lower the merit by at most :data:`FLAT_MERIT` or
        steps of at most :data:`SHORT_STEP` of their QPs' steps
        (a multi-start's cuts; default: never).
    cost_bound : float, optional
        Stop as ``"dominated"`` where the objective, less its QP model's
        predicted decrease, is above this at a point within
        :data:`DOMINATED_FEAS` of feasible (a multi-start's cut: the best
        cost found so far; default: never). Like ``abandon`` and
        ``stall_iterations``, it may be reset between solves.
    cost_ceiling : float, optional
        Stop as ``"unpromising"`` where, from :data:`CEILING_AFTER`
        iterations on, the objective is above this at a point farther than
        :data:`DOMINATED_FEAS` from feasible (a multi-start's cut: the best
        cost found so far with a wide margin; default: never). It may be
        reset between solves.
    hessian : {"bfgs", "exact"}, optional
        ``"bfgs"``: the damped BFGS model above. ``"exact"``: at every
        iteration that solves an ordinary QP, ``problem.hessian(x, y_c)``
        returns the dense Hessian of the Lagrangian ``f + y_c' c``, which is
        made positive definite by adding ``rho J_E' J_E`` (equality rows; it
        leaves the QP step unchanged) and flipping any eigenvalue still
        negative (Newton-SQP; the line search still globalises; see
        ``_set_exact_hessian``). An iteration that starts with the
        restoration QP (:data:`RESTORE_AGAIN`) needs no Hessian, but for the
        penalty's curvature term, for which the last one is kept; nor does
        one after a full ordinary step of at most
        :data:`HESSIAN_REUSE_STEP`, which keeps the last.
    coarse_eps : float, optional
        ADMM accuracy (OSQP's ``eps_abs`` and ``eps_rel``) of a first,
        coarse solve of each QP, finished by an active-set solve that is
        kept only if it passes the QP's optimality test (:mod:`.qpcheck`);
        otherwise ADMM goes on to the accuracy of ``osqp_settings``.
        Default: no coarse solve.
    active_set_first : bool, optional
        Before OSQP, try the active-set solve on the active set of the QP's
        warm start, kept only if it passes the same test. The warm start
        carries the last QP's multipliers, so that active set is the last
        QP's, which near a solution stays right. Default False.
    restore_first : float, optional
        A solve whose start point's l1 violation exceeds this begins with
        the restoration QP, not the ordinary one (whose linearisation is
        then likely inconsistent, and costs OSQP an infeasibility
        certificate to find so). Default None: never.
    fixed_rho_retry : bool, optional
        A QP on which adaptive rho runs out of :data:`ADAPTIVE_RHO_ITER`
        iterations is solved again by a second instance with rho fixed
        (default True). With False, it is taken as an inconsistent
        linearisation at once, as one that neither instance solves is, and
        the restoration step follows.
    dual_active_set : bool, optional
        Before OSQP, solve the QP by the Goldfarb-Idnani dual method
        (:func:`.dualqp.dual_active_set_solve`); its solution is kept if it
        passes the optimality test, and the QP is taken as inconsistent if
        the method proves it so. Needs a positive definite ``B``: the
        Newton Hessian, BFGS and the regularised retries all are; where
        the Cholesky factorisation fails, OSQP solves the QP. It starts
        from the active set of the QP's warm-start multipliers (the last
        QP's) unless DUAL_WARM_START is off. Default False.

    Attributes
    ----------
    qp : osqp.OSQP
        The OSQP instance, set up once; exposed for inspection only.
    qp_fixed_rho : osqp.OSQP or None
        The second instance, with rho fixed, for QPs on which adaptive rho
        runs out of iterations (:data:`ADAPTIVE_RHO_ITER`); None when
        ``max_iter`` leaves it none, adaptive rho is off or
        ``fixed_rho_retry`` is False.
    fixed_rho_solves : int
        QPs handed on to it, over the solver's life.
    active_set_solves : int
        QPs finished by the active-set solve (``coarse_eps``,
        ``active_set_first``), over the solver's life.
    warm_active_set_solves : int
        Those of them solved without OSQP: from the warm start, or by the
        primal method.
    primal_active_set_solves : int
        Those of them solved by the primal method (restoration QPs).
    dual_verdicts : dict
        Outcomes of the dual method (``dual_active_set``), over the solver's
        life: counts keyed by :data:`.dualqp.SOLVED`, ``INFEASIBLE`` and
        ``FAILED`` (the QP then went to OSQP).
    P_nnz, A_nnz : int
        Fixed number of stored entries of the QP matrices ``P`` and ``A``.
    max_iter, abandon, stall_iterations
        The constructor's budget; may be changed between solves.
    """

    def __init__(self, problem, *, max_iter=50, tol_opt=1e-6, tol_feas=1e-8,
                 tol_step=1e-10, osqp_settings=None, hessian0=None,
                 keep_hessian=True, max_line_search=MAX_LINE_SEARCH,
                 hessian="bfgs", abandon=None, stall_iterations=None, cost_bound=None,
                 cost_ceiling=None, coarse_eps=None, active_set_first=False, restore_first=None,
                 fixed_rho_retry=True, dual_active_set=False):
        n, m = int(problem.n), int(problem.m)
        if hessian not in ("bfgs", "exact"):
            raise SurrogateHopError(f"hessian must be 'bfgs' or 'exact', got {hessian!r}")
        if hessian == "exact" and not callable(getattr(problem, "hessian", None)):
            raise SurrogateHopError("hessian='exact' needs a problem.hessian(x, y_c) method")
        self.hessian_mode = hessian
        self.abandon = abandon
        self.second_order_correction = True
        self.soc_accepted = 0   # second-order corrections that were taken
        self.stall_iterations = stall_iterations
        self.cost_bound = _optional_number(cost_bound, "cost_bound", "a finite number",
                                           math.isfinite)
        self.cost_ceiling = _optional_number(cost_ceiling, "cost_ceiling", "a finite number",
                                             math.isfinite)
        self.coarse_eps = _optional_number(coarse_eps, "coarse_eps", "a positive number",
                                           lambda v: math.isfinite(v) and v > 0)
        self.active_set_solves = 0   # QPs finished by the active-set solve
        self.active_set_first = bool(active_set_first)
        self.restore_first = _optional_number(restore_first, "restore_first",
                                              "a violation >= 0", lambda v: v >= 0.0)
        self.fixed_rho_retry = bool(fixed_rho_retry)
        self.warm_active_set_solves = 0   # ... without OSQP
        self.dual_active_set = bool(dual_active_set)
        self.dual_verdicts = {DUAL_SOLVED: 0, DUAL_INFEASIBLE: 0, DUAL_FAILED: 0}
        self.primal_active_set_solves = 0   # ... of which by the primal method
        self._qp_stale = False   # OSQP's P and A lag behind the data arrays
        self._n_osqp = 0   # QPs that reached OSQP in this solve
        self.curvature_floor = globals()["CURVATURE_FLOOR"]
        if n < 1 or m < 0:
            raise SurrogateHopError(
                f"SQP problem needs n >= 1 variables and m >= 0 constraints, "
                f"got n={n}, m={m}")
        for name, value in (("max_iter", max_iter),
                            ("max_line_search", max_line_search)):
            if int(value) < 1:
                raise SurrogateHopError(f"{name} must be at least 1, got {value}")
        for name, value in (("tol_opt", tol_opt), ("tol_feas", tol_feas),
                            ("tol_step", tol_step)):
            if not value >= 0:
                raise SurrogateHopError(f"{name} must be >= 0, got {value}")
        self.problem = problem
        self.n, self.m = n, m
        self.max_iter = int(max_iter)
        self.tol_opt = float(tol_opt)
        self.tol_feas = float(tol_feas)
        self.tol_step = float(tol_step)
        self.keep_hessian = bool(keep_hessian)
        self.max_line_search = int(max_line_search)

        rows = np.asarray(problem.jac_rows)
        cols = np.asarray(problem.jac_cols)
        if (rows.ndim != 1 or rows.shape != cols.shape
                or (rows.size and not (np.issubdtype(rows.dtype, np.integer)
                                       and np.issubdtype(cols.dtype, np.integer)))):
            raise SurrogateHopError(
                "jac_rows and jac_cols must be 1-D integer arrays of equal "
                f"length, got shapes {rows.shape} and {cols.shape}")
        rows = rows.astype(np.int64)
        cols = cols.astype(np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= m
                          or cols.min() < 0 or cols.max() >= n):
            raise SurrogateHopError(
                f"Jacobian pattern entry out of range for m={m}, n={n}")
        if np.unique(rows * n + cols).size != rows.size:
            raise SurrogateHopError(
                "Jacobian pattern has duplicate (row, col) entries; list each "
                "entry once")
        self._jac_rows, self._jac_cols = rows, cols
        self.jac_nnz = rows.size

        if hessian0 is None:
            self._hessian0 = None
        else:
            h0 = np.asarray(hessian0, dtype=float)
            if h0.shape != (n,) or not np.all(np.isfinite(h0)) or np.any(h0 <= 0):
                raise SurrogateHopError(
                    f"hessian0 must be {n} positive finite numbers (the "
                    "diagonal of the initial Hessian model)")
            self._hessian0 = h0.copy()
        self._B = np.empty((n, n))
        self._B0 = np.diag(np.ones(n) if self._hessian0 is None else self._hessian0)
        self.reset_hessian()

        self._build_qp(osqp_settings)
        # The first QP's warm start without y0, and the dual method's cold
        # start: no multipliers. (Until 2026-12-15 a solve's first QP started
        # from the last solve's multipliers, those of another start: the dual
        # method then dropped most of that active set again; cold, replans
        # took 2-4 % less on seeds 0-19, with 0.3 % fewer SQP iterations.)
        self._y_zero = np.zeros(m + n)
        # evaluate_into's buffer sets (_evaluate), if the problem has it
        self._evaluate_into = getattr(problem, "evaluate_into", None)
        self._slots = (None if self._evaluate_into is None else
                       [(np.empty(n), np.empty(m), np.empty(rows.size)) for _ in range(3)])
        self._current_slot = 0
        self._rho_start = AUGMENT_RHO0   # see _set_exact_hessian
        # the bounds as _read_bounds stacks them at every solve, and what it
        # derives from them
        self._lo, self._hi = np.empty(m + n), np.empty(m + n)
        self._grad_work, self._row_work = np.empty(n), np.empty(m)   # kernels' scratch
        self._cl, self._xl = self._lo[:m], self._lo[m:]
        self._cu, self._xu = self._hi[:m], self._hi[m:]
        self._cl_iscale, self._cu_iscale = np.empty(m), np.empty(m)
        self._eq_mask = np.empty(m, dtype=np.bool_)

    # -- set-up --------------------------------------------------------------
    def _build_qp(self, osqp_settings):
        """Set up OSQP once, with the fixed patterns and index maps."""
        n, m = self.n, self.m
        # Upper triangle in CSC order: column j holds rows 0..j.  tril_indices
        # lists (i, j <= i) row by row, which transposed is exactly that.
        ptri_cols, ptri_rows = np.tril_indices(n)
        self._P_flat = ptri_rows * n + ptri_cols   # into B.ravel() (C order)
        self.P_nnz = ptri_rows.size
        p_indptr = np.concatenate(([0], np.cumsum(np.arange(1, n + 1))))
        # Placeholder values: all ones plus n on the diagonal is positive
        # definite, and nonzero so no entry can be mistaken for absent.
        p_data = np.ones(self.P_nnz)
        p_data[p_indptr[1:] - 1] += n
        P = sparse.csc_matrix((p_data, ptri_rows.astype(np.int64), p_indptr),
                              shape=(n, n))

        a_rows = np.concatenate((self._jac_rows, m + np.arange(n)))
        a_cols = np.concatenate((self._jac_cols, np.arange(n)))
        order = np.lexsort((a_rows, a_cols))       # CSC: by column, then row
        position = np.empty_like(order)
        position[order] = np.arange(order.size)
        self._jac_pos = position[: self.jac_nnz]    # Jacobian value k -> Ax slot
        self.A_nnz = order.size
        a_indptr = np.concatenate(([0], np.cumsum(np.bincount(a_cols,
                                                              minlength=n))))
        A = sparse.csc_matrix((np.ones(self.A_nnz), a_rows[order], a_indptr),
                              shape=(m + n, n))
        assert P.nnz == self.P_nnz and A.nnz == self.A_nnz

        # Preallocated QP data; the identity rows of A never change.
        self._Px = p_data.copy()   # OSQP may keep a reference to P.data
        self._Ax = np.ones(self.A_nnz)
        self._q = np.zeros(n)
        self._l = np.full(m + n, -np.inf)
        self._u = np.full(m + n, np.inf)

        settings = dict(OSQP_DEFAULTS)
        if osqp_settings:
            settings.update(osqp_settings)
        self.osqp_settings = settings
        self._polishing = bool(settings.get("polishing"))
        self._eps_fine = (float(settings["eps_abs"]), float(settings["eps_rel"]))
        self._P_restore = np.empty((n, n))   # a restoration QP's Hessian
        self._p_zero = np.zeros(n)         # the feasible point of a restoration QP
        self.fixed_rho_solves = 0   # QPs handed on to the fixed-rho instance
        self.qp = osqp.OSQP()
        self.qp_fixed_rho = None
        try:
            total = int(settings["max_iter"])
            adaptive = min(ADAPTIVE_RHO_ITER, total) if settings.get("adaptive_rho") else total
            # with coarse_eps the instance is kept at that accuracy between
            # QPs, without polishing; the fine settings are set only for a QP
            # that ADMM has to finish (_solve_qp_data)
            coarse = ({} if self.coarse_eps is None else
                      dict(eps_abs=self.coarse_eps, eps_rel=self.coarse_eps, polishing=False))
            self.qp.setup(P, self._q, A, np.full(m + n, -1.0),
                          np.full(m + n, 1.0), **dict(settings, max_iter=adaptive, **coarse))
            if adaptive < total and self.fixed_rho_retry:
                self.qp_fixed_rho = osqp.OSQP()
                self.qp_fixed_rho.setup(P, self._q, A, np.full(m + n, -1.0),
                                        np.full(m + n, 1.0),
                                        **dict(settings, adaptive_rho=False, rho=FIXED_RHO,
                                               max_iter=total - adaptive))
        except ValueError as err:
            raise SurrogateHopError(
                f"bad osqp_settings ({err}); use osqp 1.x setting names, "
                "e.g. 'polishing', 'warm_starting'") from err

    def reset_hessian(self):
        """Restart the quasi-Newton model from ``diag(hessian0)`` or ``I``."""
        np.copyto(self._B, self._B0)
        # The identity gets rescaled at the first update; a user diagonal not.
        self._fresh = self._hessian0 is None

    @property
    def hessian(self) -> np.ndarray:
        """A copy of the current BFGS matrix ``B``, shape (n, n)."""
        return self._B.copy()

    # -- evaluation and measures --------------------------------------------
    def _evaluate(self, x, at_start=False, slot=0):
        """Call ``problem.evaluate`` (copies, checks shapes) or, where the
        problem has it, ``evaluate_into`` buffer set ``slot``; None if not
        finite.

        Three buffer sets serve a solve: the current point's, a line-search
        trial's and a second-order correction's (:meth:`_next_slot`)."""
        self._n_eval += 1
        if self._slots is not None:
            g, c, jd = self._slots[slot]
            f = float(self._evaluate_into(x, g, c, jd))
        else:
            f, g, c, jd = self.problem.evaluate(x)
            f = float(f)
            g = np.array(g, dtype=float)
            c = np.array(c, dtype=float)
            jd = np.array(jd, dtype=float)
            if (g.shape != (self.n,) or c.shape != (self.m,)
                    or jd.shape != (self.jac_nnz,)):
                raise SurrogateHopError(
                    f"evaluate() returned grad_f {g.shape}, c {c.shape}, jac_data "
                    f"{jd.shape}; expected ({self.n},), ({self.m},), "
                    f"({self.jac_nnz},)")
        if not _squares_finite(f, g, c, jd):
            if at_start:
                raise SurrogateHopError(
                    "evaluate() returned non-finite values at the start point; "
                    "start from a point where the model is defined")
            return None
        return f, g, c, jd

    def _next_slot(self, skip):
        """A buffer set for an evaluation that holds nothing still read:
        ``skip`` = 1 for a line-search trial, 2 for a second-order
        correction (while the trial's constraint values are read), past the
        current point's."""
        return (self._current_slot + skip) % 3

    def _slot_of(self, g):
        """The buffer set of an accepted point, whose gradient is ``g``: a
        trial's or a correction's (0 without buffers)."""
        if self._slots is None:
            return 0
        k = self._next_slot(1)
        return k if self._slots[k][0] is g else self._next_slot(2)

    def _jt(self, jd, v):
        """``J' v`` from the Jacobian values, shape (n,)."""
        out = np.empty(self.n)
        _jacobian_product(jd, self._jac_cols, self._jac_rows, v, out)
        return out

    def _lagrangian(self, jd, g, y):
        """``(J' y_c, max |g + J' y_c + y_x|)``: the multipliers' part of the
        Lagrangian's gradient, and the largest magnitude of the gradient."""
        jty = np.empty(self.n)
        return jty, _lagrangian_gradient(jd, self._jac_rows, self._jac_cols, g, y, jty,
                                         self._grad_work)

    def _jp(self, jd, p):
        """``J p`` from the Jacobian values, shape (m,)."""
        out = np.empty(self.m)
        _jacobian_product(jd, self._jac_rows, self._jac_cols, p, out)
        return out

    def _violation_l1(self, c):
        """``sum_i max(0, cl_i - c_i, c_i - cu_i)``."""
        return _violation_kernel(self._cl, self._cu, c)

    def _feasibility(self, c):
        """Largest constraint violation relative to ``1 + |bound|``."""
        return _feasibility_kernel(self._cl, self._cu, self._cl_iscale, self._cu_iscale, c)

    def _complementarity(self, x, c, y):
        """``max_i min(|y_i|, slack on the side y_i points to)``, rows then bounds.

        Zero iff complementary; a multiplier pointing at an infinite bound
        counts in full (wrong sign for that row).
        """
        return _complementarity_kernel(self._lo, self._hi, c, x, y)

    def _kkt_test(self, x, c, stat, y, feas):
        """Convergence test at ``(x, y)``, ``stat`` the largest magnitude of
        the Lagrangian's gradient there (:meth:`_lagrangian`) and ``feas``
        the point's relative feasibility (:meth:`_feasibility`); cheapest
        measure first.

        On success the (stationarity, complementarity) pair is kept in
        ``self._passed`` for the result, so it is not computed twice.
        """
        if stat > self.tol_opt or feas > self.tol_feas:
            return False
        comp = self._complementarity(x, c, y)
        if comp > self.tol_opt:
            return False
        self._passed = (stat, comp)
        return True

    # -- QP ------------------------------------------------------------------
    def _step_bounds(self, c, x):
        """Fill the QP's ``l, u`` for a step from ``x``: the constraint rows'
        linearised bounds ``c_l - c, c_u - c`` and the box ``x_l - x, x_u - x``."""
        _step_bounds_kernel(self._cl, self._cu, self._xl, self._xu, c, x, self._l, self._u)

    def _solve_qp(self, g, c, jd, x, matrices, p_ws, y_ws, hold=False):
        """Set up the QP at ``x`` and solve it (:meth:`_solve_qp_data`);
        (code, p, y).

        ``hold``: the violated rows' linearisations may keep their current
        violation (not grow it), so ``p = 0`` is feasible.
        """
        np.copyto(self._q, g)
        self._step_bounds(c, x)
        if hold:
            lc, uc = self._l[:self.m], self._u[:self.m]
            np.minimum(lc, 0.0, out=lc)
            np.maximum(uc, 0.0, out=uc)
        # The pattern is frozen at setup: the data arrays must match it.
        assert self._Px.size == self.P_nnz and self._Ax.size == self.A_nnz
        status, p, y = self._solve_qp_data(p_ws, y_ws, self._B, jd, matrices=matrices)
        if status == _QP_MAX_ITER and not hold:
            # neither instance solved it: taken as inconsistent (see the
            # comment at ADAPTIVE_RHO_ITER)
            return _QP_PRIMAL_INFEASIBLE, None, None
        if status in _QP_INFEASIBLE:
            return _QP_PRIMAL_INFEASIBLE, None, None
        if status in _QP_USABLE:
            if _squares_finite(0.0, p, y, _NO_VALUES):
                self._qp_solved = status == _QP_SOLVED
                return _QP_OK, p, y
        return _QP_FAILED, None, None

    def _solve_qp_data(self, p_ws, y_ws, P, jd, polish=True, matrices=True, p_feasible=None):
        """Solve the QP with matrices ``P`` (dense) and ``jd`` (the Jacobian's
        values) and the data arrays ``_q``, ``_l``, ``_u`` from ``(p_ws,
        y_ws)``; returns ``(status, p, y)``, OSQP's status value and copies
        of its pair. ``matrices=False``: ``P`` and ``A`` are those of the
        last QP. OSQP's ``_Px`` and ``_Ax`` are filled from ``P`` and ``jd``
        only when a QP reaches OSQP.

        With ``active_set_first``, the active-set solve (:mod:`.qpcheck`)
        is tried first on the active set of ``(p_ws, y_ws)``; if its result
        passes the QP's optimality test, OSQP is not called (it loads the
        matrices it missed when it is next needed). With ``coarse_eps`` set,
        ADMM first stops at that accuracy and the active-set solve, from the
        ADMM pair, finishes the QP if its result passes; if not, ADMM goes
        on from where it stopped, to the full accuracy. If adaptive rho runs
        out of iterations, the QP is solved again with rho fixed
        (:data:`ADAPTIVE_RHO_ITER`), unless ``fixed_rho_retry`` is off.
        ``polish=False`` skips OSQP's polishing.
        ``p_feasible``: a point known to satisfy the QP's rows; with
        ``active_set_first``, a warm start whose active set fails is
        followed by the primal active-set method from it
        (:data:`PRIMAL_ACTIVE_SET_ITER`) before OSQP. With
        ``dual_active_set``, the dual method comes next, before OSQP; its
        proof of inconsistency returns OSQP's primal-infeasible status.
        """
        qp = self.qp
        if self.active_set_first:
            solution = self._active_set_solve(P, jd, p_ws, y_ws)
            if solution is None and p_feasible is not None:
                solution = self._primal_active_set_solve(P, jd, p_feasible, y_ws)
            if solution is not None:
                self.warm_active_set_solves += 1
                self._qp_stale |= matrices
                return (_QP_SOLVED,) + solution
        if self.dual_active_set:
            p_out, y_out = np.empty(self.n), np.empty(self.m + self.n)
            verdict = dual_active_set_solve(P, self._q, jd, self._jac_rows, self._jac_cols,
                                            self._l, self._u, ACTIVE_SET_TOL,
                                            DUAL_ACTIVE_SET_CHANGES, p_out, y_out,
                                            y_ws if DUAL_WARM_START else self._y_zero)
            self.dual_verdicts[verdict] += 1
            if verdict == DUAL_SOLVED:
                self._qp_stale |= matrices
                return _QP_SOLVED, p_out, y_out
            if verdict == DUAL_INFEASIBLE:
                self._qp_stale |= matrices
                return _QP_PRIMAL_INFEASIBLE_STATUS, None, None
        self._n_osqp += 1
        if matrices or self._qp_stale:
            # OSQP's copies of P and A are filled only here, where OSQP needs
            # them (a stale pair is the last QP's, which P and jd still are)
            P.take(self._P_flat, out=self._Px)   # flat indices into P
            self._Ax[self._jac_pos] = jd
            qp.update(Px=self._Px, Ax=self._Ax, q=self._q, l=self._l, u=self._u)
            self._qp_stale = False
        else:
            qp.update(q=self._q, l=self._l, u=self._u)
        status = None
        if self.coarse_eps is not None:
            qp.warm_start(x=p_ws, y=y_ws)
            res = qp.solve(raise_error=False)
            self._n_qp_iter += int(res.info.iter)
            status = int(res.info.status_val)
            if status in _QP_INFEASIBLE:
                return status, None, None
            if status == _QP_SOLVED:
                solution = self._active_set_solve(P, jd, res.x, res.y)
                if solution is not None:
                    return (status,) + solution
            if status != _QP_MAX_ITER:
                # ADMM goes on from there, to the fine accuracy
                qp.update_settings(eps_abs=self._eps_fine[0], eps_rel=self._eps_fine[1],
                                   polishing=self._polishing)
                res = self._run_osqp(qp, res.x, res.y, polish)
                status = int(res.info.status_val)
                qp.update_settings(eps_abs=self.coarse_eps, eps_rel=self.coarse_eps,
                                   polishing=False)
        else:
            res = self._run_osqp(qp, p_ws, y_ws, polish)
            status = int(res.info.status_val)
        if status == _QP_MAX_ITER and self.qp_fixed_rho is not None:
            self.qp_fixed_rho.update(Px=self._Px, Ax=self._Ax, q=self._q, l=self._l, u=self._u)
            res = self._run_osqp(self.qp_fixed_rho, p_ws, y_ws, polish)
            status = int(res.info.status_val)
            self.fixed_rho_solves += 1
        if status in _QP_INFEASIBLE:
            return status, None, None
        return status, np.array(res.x), np.array(res.y)

    def _active_set_solve(self, P, jd, x, y):
        """The QP in the data arrays solved on the active set of ``(x, y)``
        (:func:`.qpcheck.active_set_solve`): ``(p, y)`` if the result passes
        the QP's optimality test, else None."""
        p_out, y_out = np.empty(self.n), np.empty(self.m + self.n)
        if active_set_solve(P, self._q, jd, self._jac_rows, self._jac_cols, self._l,
                            self._u, x, y, ACTIVE_SET_TOL, ACTIVE_SET_UPDATES, p_out, y_out):
            self.active_set_solves += 1
            return p_out, y_out
        return None

    def _primal_active_set_solve(self, P, jd, p_feasible, y_guess):
        """The QP in the data arrays solved by the primal active-set method
        from the feasible ``p_feasible``, its working set guessed from the
        signs of ``y_guess`` (:func:`.qpcheck.primal_active_set_solve`):
        ``(p, y)`` if the result passes the QP's optimality test, else None."""
        p_out, y_out = np.empty(self.n), np.empty(self.m + self.n)
        if primal_active_set_solve(P, self._q, jd, self._jac_rows, self._jac_cols, self._l,
                                   self._u, p_feasible, y_guess, ACTIVE_SET_TOL,
                                   PRIMAL_ACTIVE_SET_ITER, p_out, y_out):
            self.active_set_solves += 1
            self.primal_active_set_solves += 1
            return p_out, y_out
        return None

    def _run_osqp(self, qp, p_ws, y_ws, polish):
        """One warm-started solve of an OSQP instance, ADMM iterations counted."""
        unpolished = self._polishing and not polish
        if unpolished:
            qp.update_settings(polishing=False)
        qp.warm_start(x=p_ws, y=y_ws)
        res = qp.solve(raise_error=False)
        if unpolished:
            qp.update_settings(polishing=True)
        self._n_qp_iter += int(res.info.iter)
        return res

    def _solve_restoration_qp(self, c, jd, x, p_ws, y_ws):
        """The Gauss-Newton step of the violation (module docstring); (code,
        p, y), ``y`` this QP's own multipliers (None if OSQP gave none), the
        warm start of a restoration QP that follows.

        Same OSQP instance and patterns: the violated rows move from the
        constraints into the cost (their bounds become infinite), so only the
        values of ``P``, ``q``, ``l`` and ``u`` change.
        """
        self._step_bounds(c, x)
        P = self._P_restore
        _restoration_qp(jd, self._jac_rows, self._jac_cols, self._eq_mask, RESTORATION_REG,
                        self._l, self._u, P, self._q)
        # a restoration QP may have no active row, which makes osqp print
        # "Polishing not needed" (osqp/osqp#785); its step needs no polish
        # p = 0 satisfies every row left in this QP
        status, p, y = self._solve_qp_data(p_ws, y_ws, P, jd, polish=False,
                                           p_feasible=self._p_zero)
        self._qp_solved = False     # no multipliers of the NLP in this QP
        if status in _QP_USABLE:
            if _squares_finite(0.0, p, _NO_VALUES, _NO_VALUES):
                return _QP_OK, p, y
        return _QP_FAILED, None, y

    def _second_order_correction(self, x, p, c_trial, phi0, decrease, noise, mu):
        """Try the full step corrected for the constraints' curvature.

        Near a solution the l1 merit can reject full SQP steps that are
        excellent (the Maratos effect): the linearisation misses the
        constraints' second-order change. The correction re-solves the QP
        with the constraint values c(x + p) - J p in place of c(x) (same B,
        same J, so only the vectors change) and tries x + p_soc once
        (Nocedal & Wright, Sec. 18.3).
        """
        g, c, jd, yq = self._soc_data
        c_soc = c_trial - self._jp(jd, p)
        code, p2, _ = self._solve_qp(g, c_soc, jd, x, False, p, yq)
        if code != _QP_OK:
            return None
        xt = x + p2
        np.minimum(np.maximum(xt, self._xl, out=xt), self._xu, out=xt)
        out = self._evaluate(xt, slot=self._next_slot(2))
        if out is None:
            return None
        viol = self._violation_l1(out[2])
        if out[0] + mu * viol <= phi0 + decrease + noise:
            self.soc_accepted += 1
            return 1.0, xt, out, viol
        return None

    def _regularise(self, level):
        """Replace B by a growing multiple of I: a steepest-descent-like step."""
        sigma = max(float(np.max(np.diag(self._B))), REGULARISATION_MIN)
        sigma *= REGULARISATION_BOOST ** (level - 1)
        self._B[...] = 0.0
        np.fill_diagonal(self._B, sigma)
        self._fresh = False

    def _set_exact_hessian(self, x, y_c, jd):
        """B = the problem's Lagrangian Hessian, made positive definite.

        First ``rho J_E' J_E`` is added, J_E the rows of the equality
        constraints: on the QP's feasible set ``J_E p = -c_E`` this adds only
        a constant, so the step is unchanged, but it lifts the directions the
        constraints already fix (rho grows tenfold until the spectrum is
        positive, from AUGMENT_RHO0 to AUGMENT_RHO_MAX; it starts where the
        last iteration's ended, in this solve or the last). Whatever
        curvature is still negative, in the constraints' null space, is
        flipped and floored at EIG_FLOOR relative to the largest eigenvalue.

        (Starting rho afresh at every iteration cost three eigendecompositions
        an iteration on the planner's problems, whose rho ended at
        AUGMENT_RHO_MAX in all 1,202 iterations of three benchmark runs; on
        30 benchmark terrains the two gave the same iterates. Starting it
        afresh at every solve still cost two extra at each solve's first
        iteration: 23 % of the eigendecompositions, for the same iterates on
        15 benchmark terrains. The work is one numba kernel, ``_convexify``:
        in numpy the assembly around the eigendecomposition cost two thirds
        as much again, about 35 us at n = 24.)
        """
        H = np.ascontiguousarray(self.problem.hessian(x, y_c), dtype=float)
        self._rho_start = _convexify(H, jd, self._jac_rows, self._jac_cols, self._eq_mask,
                                     self._rho_start, self.curvature_floor, self._B)
        self._fresh = False

    # -- line search and BFGS ------------------------------------------------
    def _line_search(self, x, p, phi0, slope, mu):
        """Backtracking Armijo search on the l1 merit.

        Returns ``(alpha, x_trial, evaluate_output, l1_violation)`` or None.
        """
        xl, xu = self._xl, self._xu
        alpha = 1.0
        decrease = ARMIJO_SLOPE * min(slope, 0.0)
        noise = MERIT_ROUNDOFF * (1.0 + abs(phi0))
        for _ in range(self.max_line_search):
            # The QP meets the bounds only to its tolerance; clip.
            xt = np.empty(x.size)
            _trial_point(x, p, alpha, xl, xu, xt)
            out = self._evaluate(xt, slot=self._next_slot(1))
            if out is None:                # left the model's domain: shrink hard
                alpha *= BACKTRACK_MIN
                continue
            viol = self._violation_l1(out[2])
            phit = out[0] + mu * viol
            if phit <= phi0 + alpha * decrease + noise:
                return alpha, xt, out, viol
            if alpha == 1.0 and self.second_order_correction and self._soc_data is not None:
                soc = self._second_order_correction(x, p, out[2], phi0, decrease, noise, mu)
                if soc is not None:
                    return soc
            # Minimiser of the quadratic through phi0, slope and phit.
            curvature = phit - phi0 - alpha * slope
            if slope < 0.0 and curvature > 0.0:
                trial = -slope * alpha * alpha / (2.0 * curvature)
            else:
                trial = BACKTRACK_MAX * alpha
            alpha = min(max(trial, BACKTRACK_MIN * alpha), BACKTRACK_MAX * alpha)
        return None

    def _bfgs_update(self, s, d):
        """Damped BFGS update of B with step ``s`` and gradient change ``d``."""
        if float(s.dot(s)) <= BFGS_MIN_STEP:
            return
        B = self._B
        Bs = B.dot(s)
        sBs = float(s.dot(Bs))
        sd = float(s.dot(d))
        if self._fresh:
            self._fresh = False
            if sd > 0.0:
                scale = min(max(float(d.dot(d)) / sd, SHANNO_SCALE_RANGE[0]),
                            SHANNO_SCALE_RANGE[1])
                B *= scale
                Bs *= scale
                sBs *= scale
        if not sBs > 0.0:
            return
        if sd < POWELL_DAMPING * sBs:
            t = (1.0 - POWELL_DAMPING) * sBs / (sBs - sd)
            r = t * d + (1.0 - t) * Bs
        else:
            r = d.copy()
        sr = float(s.dot(r))
        if not sr > 0.0:
            return
        # v_i v_j == v_j v_i exactly in floating point, so B stays symmetric.
        r *= 1.0 / math.sqrt(sr)
        Bs *= 1.0 / math.sqrt(sBs)
        B += r[:, None] * r
        B -= Bs[:, None] * Bs

    # -- driver --------------------------------------------------------------
    def _read_bounds(self):
        """Fetch the bounds (they may change between solves) and derived data."""
        n, m = self.n, self.m
        pr = self.problem
        xl = np.asarray(pr.xl, dtype=float)
        xu = np.asarray(pr.xu, dtype=float)
        cl = np.asarray(pr.cl, dtype=float)
        cu = np.asarray(pr.cu, dtype=float)
        if (xl.shape != (n,) or xu.shape != (n,) or cl.shape != (m,)
                or cu.shape != (m,)):
            raise SurrogateHopError(
                f"bounds have shapes xl {xl.shape}, xu {xu.shape}, cl "
                f"{cl.shape}, cu {cu.shape}; expected ({n},) and ({m},)")
        # Stacked like OSQP's rows: constraints, then variable bounds; the
        # rows' parts are views.
        lo, hi = self._lo, self._hi
        if not _bounds_kernel(cl, cu, xl, xu, lo, hi, self._cl_iscale, self._cu_iscale,
                              self._eq_mask):
            raise SurrogateHopError(
                "bounds need cl <= cu and xl <= xu, without NaN")

    def solve(self, x0, y0=None) -> SQPResult:
        """Solve the problem from ``x0``, reusing the OSQP instance and ``B``.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            Start point; clipped to the variable bounds.
        y0 : array_like, shape (m + n,), optional
            Start multipliers (``SQPResult.y`` of a previous solve).  Used for
            the convergence test at ``x0`` and as the first QP's dual warm
            start; without it both use zeros.

        Returns
        -------
        SQPResult
        """
        t_start = time.perf_counter()
        n, m = self.n, self.m
        self._read_bounds()
        x = np.array(x0, dtype=float).reshape(-1)
        if x.size != n or not math.isfinite(float(x.dot(x))):
            raise SurrogateHopError(f"x0 must be {n} finite numbers")
        np.minimum(np.maximum(x, self._xl, out=x), self._xu, out=x)   # (np.clip is slower)
        if y0 is None:
            y = np.zeros(m + n)
            y_ws = self._y_zero
        else:
            y = np.array(y0, dtype=float).reshape(-1)
            if y.size != m + n or not math.isfinite(float(y.dot(y))):
                raise SurrogateHopError(
                    f"y0 must be m + n = {m + n} finite multipliers "
                    "(constraint rows, then variable bounds)")
            y_ws = y
        if not self.keep_hessian:
            self.reset_hessian()
        self._n_eval = 0
        self._n_qp_iter = 0
        self._n_osqp = 0
        self._passed = None

        self._current_slot = 0
        f, g, c, jd = self._evaluate(x, at_start=True)
        viol = self._violation_l1(c)
        feas = self._feasibility(c)     # of the current point, kept with it
        converged = self._kkt_test(x, c, self._lagrangian(jd, g, y)[1], y, feas)
        status = "converged" if converged else None
        p_ws = np.zeros(n)
        mu = 0.0
        iterations = 0
        tol_step = self.tol_step
        # what every iteration reads, bound once (attribute reads add up)
        max_iter, abandon, cost_ceiling = self.max_iter, self.abandon, self.cost_ceiling
        cost_bound, stall_iterations = self.cost_bound, self.stall_iterations
        exact_hessian = self.hessian_mode == "exact"
        jac_rows, jac_cols, B = self._jac_rows, self._jac_cols, self._B
        cl, cu, cl_iscale, cu_iscale = self._cl, self._cu, self._cl_iscale, self._cu_iscale
        grad_work, row_work = self._grad_work, self._row_work
        stalled = 0   # consecutive restoration steps that could not remove STALL_FRACTION
        flat = 0      # consecutive steps that left the merit where it was
        short = 0     # consecutive short steps (ordinary or restoration)
        # start the next iteration with the restoration QP (at the start
        # point: if it is far from feasible, see restore_first)
        restore_next = self.restore_first is not None and viol > self.restore_first
        last_restored = False  # the last accepted step was a restoration step
        y_restore = None       # the last restoration QP's multipliers
        keep_newton_hessian = False   # the last step was short: B serves again
        while status is None:
            if iterations == max_iter:
                status = "max_iter"
                break
            if (abandon is not None and iterations >= abandon[0]
                    and feas > abandon[1]):
                # a multi-start can afford to drop a start that is still far
                # from feasible after this many iterations
                status = "abandoned"
                break
            if (cost_ceiling is not None and iterations >= CEILING_AFTER
                    and f > cost_ceiling and feas > DOMINATED_FEAS):
                status = "unpromising"
                break
            iterations += 1
            stage = _RESTORE if restore_next else _ORDINARY
            recoveries = 0
            matrices = True
            # The Newton Hessian is built where an ordinary QP needs it. An
            # iteration that starts with the restoration QP uses B only in
            # the penalty's curvature term, where the last one serves.
            hessian_due = exact_hessian and not keep_newton_hessian
            if hessian_due and stage != _RESTORE:
                self._set_exact_hessian(x, y[:m], jd)
                hessian_due = False
            step = None
            while step is None and status is None:
                restoring = stage == _RESTORE
                if restoring:
                    # after a restoration step, the last restoration QP's
                    # multipliers, whose active set is likely this one's,
                    # are the better warm start (see RESTORE_AGAIN)
                    y_rs = y_restore if last_restored and y_restore is not None else y_ws
                    code, p, y_restore = self._solve_restoration_qp(c, jd, x, p_ws, y_rs)
                    yq = y     # the multipliers stay as they are
                else:
                    if hessian_due:
                        self._set_exact_hessian(x, y[:m], jd)
                        hessian_due = False
                    code, p, yq = self._solve_qp(g, c, jd, x, matrices, p_ws, y_ws,
                                                 hold=stage == _HOLD)
                if code == _QP_PRIMAL_INFEASIBLE:
                    if stage == _HOLD:     # p = 0 is feasible: only in rounding
                        status = "infeasible"
                    stage = _RESTORE
                    continue
                if code == _QP_FAILED:
                    if recoveries == MAX_RECOVERY:
                        status = "qp_failed"
                    else:
                        recoveries += 1
                        self._regularise(recoveries)
                        matrices = True
                    continue
                if not restoring:
                    y_ws = yq
                qp_solved = self._qp_solved   # (a second-order correction's QP resets it)
                jty = np.empty(n)
                stat, viol_model, p_max, y_max, gp, curv_p = _qp_measures(
                    jd, jac_rows, jac_cols, g, c, p, yq, B, cl, cu, jty, grad_work, row_work)
                # KKT test at the current point with the new multipliers (a
                # restoration step is taken only at an infeasible point).
                if not restoring and self._kkt_test(x, c, stat, yq, feas):
                    y = yq
                    status = "converged"
                    break
                if restoring and (p_max <= tol_step or
                                  viol_model > (1.0 - RESTORATION_STATIONARY) * viol):
                    # The violation's linearisation is stationary (its
                    # gradient vanishes, say). A multi-start drops the
                    # start; otherwise move on the objective instead,
                    # holding the violation.
                    if stall_iterations is not None:
                        status = "infeasible"
                        break
                    stage = _HOLD
                    matrices = True
                    continue
                if p_max <= tol_step:
                    y = yq
                    self._passed = None    # measures not computed: see below
                    status = "converged" if feas <= self.tol_feas else "infeasible"
                    break
                dominance_test = (cost_bound is not None and qp_solved and not restoring
                                  and feas <= DOMINATED_FEAS)
                # the model's curvature along p, where it is needed
                curv = curv_p if viol > 0.0 or dominance_test else 0.0
                if dominance_test and f + min(gp + 0.5 * curv, 0.0) > cost_bound:
                    status = "dominated"
                    break
                mu_needed = (1.0 + MERIT_MARGIN_REL) * y_max + MERIT_MARGIN_ABS
                if viol > 0.0:
                    # Nocedal & Wright (18.36): a penalty large enough that
                    # the model's decrease of the violation outweighs the
                    # model's increase of f along p, so steps that trade
                    # objective for feasibility are not rejected.
                    mu_needed = max(mu_needed, (gp + 0.5 * max(curv, 0.0))
                                    / ((1.0 - MERIT_RHO) * viol))
                mu = max(mu_needed, MERIT_MU_RELAX * mu
                         + (1.0 - MERIT_MU_RELAX) * mu_needed)
                slope = gp + mu * (viol_model - viol)
                # A step that the linear model says cannot lower the merit is
                # not searched: tiny accepted steps would stall the method.
                # (The second-order correction re-solves the ordinary QP: not
                # for restoration steps, nor after a QP OSQP did not finish.)
                self._soc_data = (g, c, jd, yq) if qp_solved and not restoring else None
                step = (self._line_search(x, p, f + mu * viol, slope, mu)
                        if slope < 0.0 else None)
                if step is None:
                    if restoring:
                        # The violation's own Gauss-Newton step cannot lower
                        # it: (locally) a stationary point of the violation.
                        status = "infeasible"
                    elif recoveries == MAX_RECOVERY:
                        infeasible = stage == _HOLD and feas > self.tol_feas
                        status = ("infeasible" if infeasible
                                  else "line_search_failed")
                    else:
                        recoveries += 1
                        self._regularise(recoveries)
                        matrices = True
            if status is not None:
                break

            viol_before = viol
            restore_next = restoring and viol_model > RESTORE_AGAIN * viol_before
            last_restored = restoring
            alpha, x_new, (f_new, g_new, c_new, jd_new), viol = step
            stalled = (stalled + 1 if restoring and
                       viol_model > (1.0 - STALL_FRACTION) * viol_before else 0)
            phi_before = f + mu * viol_before
            flat = (flat + 1 if phi_before - (f_new + mu * viol)
                    <= FLAT_MERIT * (1.0 + abs(phi_before)) else 0)
            # (two backtracks at the 0.1 floor give alpha = 0.1 * 0.1, which
            # rounds above 0.01: the rule means "at most", rounding aside)
            short = (short + 1 if alpha <= SHORT_STEP * (1.0 + 1e-9)
                     else 0)
            # Only a solved QP's duals become the multipliers: those of an
            # unfinished ADMM can be far off, and through the Newton Hessian
            # of the next iteration they fed back (a worse QP, worse duals:
            # its eigenvalues grew from 60 to 1e29 in 20 iterations on one
            # start).
            if qp_solved:
                y = yq
            # the new point's measures, and the part of p that the linear
            # model says remains (the next QP's warm start)
            jty_new, p_ws = np.empty(n), np.empty(n)
            stat, feas_new, dx_max = _accepted_measures(
                jd_new, jac_rows, jac_cols, g_new, y, c_new, x_new, x, p, alpha, cl, cu,
                cl_iscale, cu_iscale, jty_new, grad_work, p_ws)
            if self.hessian_mode == "bfgs":
                # both gradients of the Lagrangian with the same multipliers
                jty_old = jty if qp_solved else self._jt(jd, y[:m])
                self._bfgs_update(x_new - x, (g_new + jty_new) - (g + jty_old))
            keep_newton_hessian = (not restoring and alpha == 1.0 and recoveries == 0
                                   and dx_max <= HESSIAN_REUSE_STEP)
            x, f, g, c, jd, feas = x_new, f_new, g_new, c_new, jd_new, feas_new
            self._current_slot = self._slot_of(g)
            if self._kkt_test(x, c, stat, y, feas):
                status = "converged"
            elif stall_iterations is not None and stalled >= stall_iterations:
                status = "infeasible"
            elif stall_iterations is not None and (flat >= stall_iterations or
                                                   short >= stall_iterations):
                status = "stalled"

        # Measures at the returned pair: those of the passing KKT test, or
        # computed afresh (the pair may predate the last QP).
        if status == "converged" and self._passed is not None:
            stat, comp = self._passed
        else:
            stat = self._lagrangian(jd, g, y)[1]
            comp = self._complementarity(x, c, y)
        max_violation = _max_violation_kernel(self._lo, self._hi, c, x)
        return SQPResult(
            x=x.copy(), y=np.array(y, dtype=float), f=float(f),
            success=status == "converged", status=status,
            iterations=iterations, qp_iterations=self._n_qp_iter,
            osqp_solves=self._n_osqp,
            evaluations=self._n_eval, max_violation=max_violation,
            kkt=stat, complementarity=comp,
            time_s=time.perf_counter() - t_start)
