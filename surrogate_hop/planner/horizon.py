"""One replan: solve the horizon NLP for every admissible N and every
safe-region start, and keep the cheapest solution.

The QP structure is set up once per (N, terminal kind) and reused for the
whole run (``HorizonNLP`` + ``SQPSolver``); the previous plan, shifted by
one step, warm-starts the start of the sequence it belongs to. The starts
of the larger N go first, the warm start first among its N's. Once a
start has a usable plan, the later ones get a smaller budget, and stop as
"dominated" where their Newton model says they cannot come within
DOMINANCE_MARGIN of it, or as "unpromising" where, still far from
feasible after a step, their cost exceeds it by UNPROMISING_MARGIN.
"""
import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import regions
from .nlp import FINAL, NV, RECEDING, HorizonNLP, X, XC, XD, Y
from .options import PlannerOptions
from .sqp import STALL_ITERATIONS, SQPSolver

FEASIBLE_TOL = 1e-4   # max constraint violation of a usable plan: only its first step is
                      # executed, and that one is checked on the exact map
SQP_MAX_ITER = 50
SQP_TOL_OPT = 1e-5    # stationarity; the cost is O(0.1-1) per replan
SQP_ABANDON = (20, 1e-2)  # drop a start still this infeasible after this many iterations
# Budget of one start: (max SQP iterations, abandon rule, stall rule; see
# sqp.py). Once a replan has a usable plan, the starts after it get the
# smaller one; before that, a start that ends as a near miss may be all the
# replan gets, so it may go on longer while infeasible. Stalled starts are
# cut short in both: on the 150 benchmark terrains, cutting them before the
# first plan too saved 6 % of the SQP iterations and moved the MCOT of 17
# runs by under 0.1 % (abandoning at 12 instead of 20 saved 10 % but lost
# stones seed 42).
BUDGET_FIRST = (SQP_MAX_ITER, SQP_ABANDON, STALL_ITERATIONS)
BUDGET_WITH_PLAN = (40, (12, 1e-2), STALL_ITERATIONS)
# Once a replan has a usable plan, a later start stops as "dominated" where
# its cost, less what its Newton model still promises, exceeds the best so
# far by this fraction (sqp.py, cost_bound and DOMINATED_FEAS). The costs of
# every N and sequence are the same function (energy per distance plus the
# terrain cost), so any start's plan bounds the others' (bench/dominance.py
# replays the rule at other settings). When it came in (with the warm start
# first whatever its N, and no "unpromising" stop), on seeds 0-149 of
# each kind (450 terrains): all arrive, 13 runs' MCOT moved (mean -0.0 %),
# SQP iterations per replan -7.5 %; on seeds 0-9, the codes one after the
# other on one core, three times: replan median -5 %, -9 %, -12 %, p99
# +11 %, +4 %, +7 % (one run took another path).
DOMINANCE_MARGIN = 0.02
# ... and a later start still far from feasible after its first iteration
# (sqp.py, cost_ceiling and CEILING_AFTER) stops as "unpromising" where its
# cost exceeds the best so far by this fraction: the dominance test reads
# the Newton model, which means little far from feasible, but the cost
# after one step already tells the hopeless starts. Replayed on the 7,342
# replans of seeds 0-149 (bench/dominance.py, with the dominance stop as
# set): 0.3, 0.4, 0.5, 0.6 and 0.7 cut 41 %, 37 %, 32 %, 26 % and 22 % of
# the SQP iterations, and 120, 30, 14, 13 and 13 replans lose their
# cheapest plan (13 with the dominance stop alone). Closed loop on the 450
# terrains: all arrive, SQP iterations per replan -19 %, 12 runs' MCOT
# moved by more than 0.1 % (4 cheaper and 1 dearer by more than 2 %).
UNPROMISING_MARGIN = 0.5
QP_SETTINGS = {"eps_abs": 1e-5, "eps_rel": 1e-5}  # ADMM accuracy; polishing refines
# Each QP's ADMM first stops at this accuracy, and an active-set solve
# finishes it if the result passes the QP's optimality test (sqp.py,
# coarse_eps; qpcheck.py); otherwise ADMM goes on to QP_SETTINGS. On the
# 30 terrains of seeds 0-9, side by side: ADMM iterations -33 %, replan
# median -26 %, all 30 arrive, mean MCOT +0.3 % (7 runs moved; stairs:3
# and stairs:9 +6 %, stones:2 -2.7 %). 1e-2 and 1e-4 cut fewer ADMM
# iterations (on nine runs, in a prototype: -21 % and -11 %, against -30 %).
QP_COARSE_EPS = 1e-3
# Every QP goes to the dual active-set method (sqp.py, dual_active_set;
# dualqp.py) before OSQP, which solves only what that method cannot certify.
# Against OSQP with the active-set solve on the warm start's active set
# first (active_set_first, and the restoration QPs' primal method) and the
# dual method after it: seeds 0-9 twice, paired in one process, replan
# median -8.5 %, mean -7.6 %, SQP iterations +0.2 %; on the 450 terrains of
# seeds 0-149 all arrive, the same mean MCOT, 5 runs moved by more than
# 0.1 % (stairs:41 +8.1 %, stairs:101 -8.1 %). That combination had in turn
# taken the replan median -26 % and -24 % (seeds 0-9 twice, paired) from
# the warm active set and OSQP alone. On the 450 terrains no QP is left to
# OSQP. (The baseline's solves, N about 15, keep plain OSQP.)
QP_ACTIVE_SET_FIRST = False
QP_DUAL_ACTIVE_SET = True
# A start whose l1 violation exceeds this takes the restoration step first
# (sqp.py, restore_first): at the starts of seeds 0-9 above 3, 70 % of the
# first QPs were inconsistent, between 1 and 3 43 %, between 0.3 and 1 20 %,
# and OSQP needs about 500 us to tell. On seeds 0-9, the codes one after the
# other on one core, three times: replan median -11 %, -15 %, -20 %, p99
# -24 %, -21 %, -27 %, ADMM iterations -33 %, SQP iterations +4 %; five
# runs' MCOT moved (mixed:9 +9 %, mixed:2 -2 %), mean +0.5 %. On all 150:
# 150 arrive, 42 runs moved, mean MCOT +0.13 %. (3.0: ADMM iterations -8 %,
# the same runs moved.)
RESTORE_FIRST = 1.0
# A QP on which OSQP's adaptive rho runs out of its 1000 iterations is taken
# as an inconsistent linearisation at once, and the restoration step follows
# (sqp.py, fixed_rho_retry), rather than handed to a second instance with
# rho fixed for 3000 more (3.8 ms a QP on 12 runs). That retry paid when
# restoration QPs went to OSQP too; now they take the primal method's 60-90
# us. On all 150, the codes one after the other on one core, three times:
# replan p99 -17 %, -14 %, -23 %, median within the noise, ADMM iterations
# -19 %; one run's MCOT moved (mixed:27 +0.3 %).
QP_FIXED_RHO_RETRY = False
# ADMM's budget per QP in the receding planner (the baseline's larger QPs
# keep OSQP_DEFAULTS): a QP still unsolved after 300 ADMM iterations is
# taken as inconsistent (above), and adaptive rho may adapt every 10
# iterations instead of OSQP's 50. A planner QP that ADMM solves at all
# is usually solved well within 300, and the default interval left many
# warm-started QPs, which need a few dozen iterations, at the rho they
# started with. On seeds 0-9, the codes one after the other on one core,
# four times: replan p99 -14 %, -14 %, -23 %, -14 %, the longest replan
# 66-76 -> 25-31 ms, median within the noise (-8 % to +6 %), ADMM
# iterations -31 %, SQP iterations unchanged, four runs' MCOT moved (mean
# +0.1 %). Either change alone did less: 300 at interval 50 kept p99 and
# the longest replan where they were; interval 10 at 1000 cut the longest
# replan but not p99; 200 at 10 cut p99 as much, the longest replan less.
QP_ADMM_LIMITS = {"max_iter": 300, "adaptive_rho_interval": 10}
# Feasibility a converged start must reach, relative to 1 + |bound|. Only
# the first step is executed, after the exact check (tolerance 1e-2 on the
# next apex), and a usable plan may miss by FEASIBLE_TOL: 1e-7 is still far
# below the surrogate's error (held-out p99 1e-4 to 2e-4). On the 450
# terrains of seeds 0-149, against 1e-9: all arrive, SQP iterations per
# replan -5.3 %, 9 runs' MCOT moved by more than 0.1 % (two cheaper by more
# than 2 %, none dearer), mean -0.04 %.
SQP_TOL_FEAS = 1e-7
# A receding plan is free at its far end, and energy per distance falls as the
# hopper goes faster and lower, so unconstrained previews drift step after step
# toward fast, low apexes: cheap on the flat, but the states from which no
# stair can be climbed and no ditch after a short stone crossed, and from
# which the paper's final condition (back to the start speed and height within
# one preview) is out of reach. Every planned apex is therefore kept in a band
# around the start state: speed within APEX_SPEED_BAND of the goal speed and
# height above the ground under it at least the start's less APEX_HEIGHT_BAND.
# (Speed band, on the 150 benchmark terrains with the planner of 2026-12-13:
# 0.25 128 arrived, 0.2 134, 0.175 132 and 0.15 131; the MCOT rises as the
# band narrows, +0.4 % at 0.2, +2.6 % at 0.15.)
APEX_SPEED_BAND = 0.2
# The last apex of a receding plan, like its speed (below), comes back: to at
# least the start's height above the ground, less TERMINAL_HEIGHT_BAND. A
# plan may dip as low as the band allows where that is cheap, but it must
# show the way back to the start's gait within its preview, so no preview
# ends in a low, fast state that the next cannot recover from. With that
# terminal floor the band's floor could go down from 0.1 to 0.2, which at
# the start apex of the benchmarks (y = 1.2) is the leg length. On 450
# terrains (seeds 0-149 of each kind, 2026-12-14): all 450 arrive before and
# after, mean MCOT 0.3089 -> 0.2609 (-15.5 %; seeds 0-49, 50-99, 100-149:
# 0.3088 -> 0.2605, 0.3079 -> 0.2616, 0.3099 -> 0.2606). On seeds 0-49:
# floor 0.2 without the terminal floor, or with it at 0.1, 149 arrived
# (mixed:32 rode the band's low, fast corner into its last ditches: no
# plan); 0.18 150 (0.2667); 0.22 137 and 0.25 122, their apexes below the
# leg length; floor 0.12 without the terminal floor 150 (0.2960), 0.15 149.
APEX_HEIGHT_BAND = 0.2
TERMINAL_HEIGHT_BAND = 0.0
# The last apex of a receding plan ends nearer the goal speed still, and not
# below it: (below, above) the goal speed. Without an upper side, plans ride
# the top of the band (energy per distance falls with speed) and the final
# window, which must bring the hopper back to the start speed within one
# preview, opens at a speed it cannot shed in time. Without the lower one
# (it was 0.1, a band symmetric about the goal), a plan may end slow at the
# far end of a stone, cheap within its preview but short of the reach the
# next, unseen stone needs: on stones seed 42 a plan from x = 2.1 ended at
# 1.0 m/s on the stone at 5.5-6.4, and from the apex before it no plan
# reached the stone at 7.85. With the lower side at 0 all 150 benchmark
# terrains arrive (149 before) and the mean MCOT is 0.3 % lower.
TERMINAL_SPEED_BAND = (0.0, 0.1)
RELAXED_BAND_SCALE = 2.0   # the bands' widening when no plan fits them
FALLBACK_CANDIDATES = 3  # near-miss plans whose first step may be tried when none is feasible
ARRIVAL_MARGIN = 0.02  # the baseline's plans end this far past D (> check tolerance 1e-2)
# The last foothold of a final plan lies between D - 1.53 (a plan's last
# apex is at most that far past its foothold, regions.LAST_FOOT_TO_APEX) and
# D - 0.1 (the edge margin): with the preview ending 1 m short of D, half a
# metre of that stretch is in view. (2 m leaves none: most final plans then
# fail, 84 of 150 runs arrived.) Where no final plan fits that early, the
# replan solves the receding problem instead (plan()): on the 450 terrains
# of seeds 0-149, 15 runs met such an apex; all 450 arrive before and
# after, and those 15 runs' MCOT moved by -17 % to +4.9 % (5 cheaper and 1
# dearer by more than 2 %; mean over all -0.08 %).
FINAL_EARLY = 1.0
# A receding plan whose preview ends in a ditch (or on a block it cuts
# short) ends this far past the last safe foothold it sees (problems()).
# On the 150 benchmark terrains, with the planner of 2026-12-14 (the value
# 1.0 dates from the first planner): 0.5, 0.6, 0.7, 0.8 and 1.0 arrived on
# 149, 150, 150, 149 and 150, mean MCOT 0.3085, 0.3087, 0.3088, 0.3092 and
# 0.3106. At 0.7 against 1.0, 80 runs moved, all on stones and mixed
# terrain (stairs have no ditch), 23 by more than 2 % down and 6 by more
# than 2 % up; the mean on stones -1.2 %. A plan that ends nearer the last
# foothold it can see does not buy its cheap apexes with a fast, low last
# one that the next, unseen stone then has to pay for. (With the apex
# height floor below at 0.2 and the terminal height floor: 0.7 and 1.0
# arrive on 150 and 149 (mixed:36), mean MCOT 0.2605 and 0.2607.)
TERMINAL_REACH = 0.7
SQP_HESSIAN = "exact"  # Newton-SQP on the model's second derivatives (see nlp.py)


@dataclass
class Candidate:
    """A solved start: the plan and how the solve went."""
    N: int
    terminal: str
    sequence: tuple
    w: np.ndarray
    f: float
    status: str
    iterations: int
    max_violation: float
    warm: bool

    @property
    def usable(self):
        return self.max_violation <= FEASIBLE_TOL and math.isfinite(self.f)


@dataclass
class Plan:
    """The outcome of one replan: usable candidates, cheapest first."""
    candidates: list
    solves: int = 0
    iterations: int = 0
    qp_iterations: int = 0   # OSQP (ADMM) iterations over all starts
    osqp_solves: int = 0     # QPs that reached OSQP, over all starts
    time_s: float = 0.0
    tried: list = field(default_factory=list)
    fallback: bool = False   # candidates are near misses, not feasible plans
    relaxed: bool = False    # feasible only in the widened apex band
    final_deferred: bool = False  # no early final plan fitted: a receding one was solved

    @property
    def best(self):
        return self.candidates[0] if self.candidates else None


class HorizonPlanner:
    """Solves the receding-horizon problem at an apex (docs/model.md).

    Parameters
    ----------
    model : SurrogateModel or ExactModel
    limits : nlp.Limits
    horizon : float
        Preview distance d.
    extra_steps : int
        Receding plans of up to this many steps more than docs/model.md's
        floor(d / D_min) are solved too (see :meth:`problems`); 0, the
        default, keeps to docs/model.md.
    options : PlannerOptions, optional
        Its back-offs tighten what the plans are held to: the leg-angle
        bounds (``self.limits`` are the tightened ones) and every foothold's
        box.
    """

    def __init__(self, model, limits, horizon, extra_steps=0, options=None):
        self.options = PlannerOptions() if options is None else options
        self.model, self.horizon = model, float(horizon)
        self.limits = self.options.planning_limits(limits)
        self.extra_steps = int(extra_steps)
        self._solvers = {}
        self.previous = None  # the candidate executed last time

    def solver(self, N, terminal):
        key = (N, terminal)
        if key not in self._solvers:
            nlp = HorizonNLP(N, self.model, self.limits, terminal,
                             self.options.touchdown_speed_min)
            max_iter, abandon, stall = BUDGET_FIRST   # reset before every solve
            settings = dict(QP_SETTINGS, **QP_ADMM_LIMITS)
            self._solvers[key] = (nlp, SQPSolver(nlp, max_iter=max_iter, tol_opt=SQP_TOL_OPT,
                                                 tol_feas=SQP_TOL_FEAS, hessian=SQP_HESSIAN,
                                                 abandon=abandon, stall_iterations=stall,
                                                 osqp_settings=settings,
                                                 coarse_eps=QP_COARSE_EPS,
                                                 active_set_first=QP_ACTIVE_SET_FIRST,
                                                 restore_first=RESTORE_FIRST,
                                                 fixed_rho_retry=QP_FIXED_RHO_RETRY,
                                                 dual_active_set=QP_DUAL_ACTIVE_SET))
        return self._solvers[key]

    def prepare(self):
        """Set up the NLP and SQP solver of every (N, terminal) that
        :meth:`problems` can ask for, about 2 ms each, so that no replan pays
        for it: a hopper does this before its first apex. Receding plans
        cover between one step and the preview, so N runs from 1 to the
        most steps of the shortest length in the preview; final plans start
        when at most FINAL_EARLY more than the preview is left, and take up
        to half a shortest step more than that."""
        d_min = self.limits.step_length[0]
        n_receding = max(self.limits.steps_for(self.horizon), default=1) + self.extra_steps
        n_final = max(1, int(np.floor((self.horizon + FINAL_EARLY + 0.5 * d_min) / d_min)))
        for N in range(1, n_receding + 1):
            self.solver(N, RECEDING)
        for N in range(1, n_final + 1):
            self.solver(N, FINAL)

    def problems(self, z0, view, length, goal, final_early=True):
        """(terminal, target, [N ...]) for the apex z0 on a terrain of ``length``.

        A receding plan must reach the end of the preview, x_0 + d, or, when
        the preview ends in a ditch or on a block it cuts short (its cut end
        is an edge), TERMINAL_REACH past the last safe foothold it shows: no
        step can land beyond that, and stretching the plan to x_0 + d over
        the unseen part forces low, fast apexes from which the next stone
        may be out of reach.

        The final plan (x_N past D at the goal speed and height) starts once
        the preview ends within FINAL_EARLY of D, not only once it reaches
        D: a step earlier, the hopper has one more step to shed speed and
        height, and waiting strands it too near the end, where no foothold
        is left for a final hop. ``final_early=False``: only once it
        reaches D, as docs/model.md has it (see :meth:`plan`).

        A receding plan has N in [ceil(d / D_max), floor(d / D_min)] steps
        (docs/model.md), and ``extra_steps`` more. Since the plan must reach at
        least x_0 + d, not exactly there, N = floor(d / D_min) + 1 steps are
        feasible too, and at d = 4 they are what lets a plan take steps
        shorter than d / 3 = 1.33: on level ground the steady gait of a
        preview of 6 takes steps of 1.14 and costs 7 % less per metre. With
        ``extra_steps=1``, on seeds 0-9 of each kind: mean MCOT -2.5 %,
        horizon 4 within 5 % of the full-horizon baseline on 18 of 30
        terrains instead of 5, at about twice the replan time
        (BENCHMARKS.md).
        """
        x0 = z0[0]
        if x0 + self.horizon < length - (FINAL_EARLY if final_early else 0.0):
            x_end = x0 + self.horizon
            safe = view.safe_intervals()
            if safe.shape[0]:
                x_end = min(x_end, max(safe[-1, 1] + TERMINAL_REACH,
                                       x0 + self.limits.step_length[0]))
            Ns = self.limits.steps_for(x_end - x0)
            if Ns and self.extra_steps:
                Ns = list(range(Ns[0], Ns[-1] + 1 + self.extra_steps))
            return RECEDING, dict(self._band(goal), x=x_end), Ns
        remaining = max(length - x0, 1e-3)
        d_min, d_max = self.limits.step_length
        lo = max(1, int(np.ceil(remaining / d_max - 1e-9)))
        hi = max(lo, int(np.floor((remaining + 0.5 * d_min) / d_min)))
        # aim past D by more than the exact check's tolerance, so that a step
        # that passes the check has really arrived
        target = dict(self._band(goal), x=length + self.options.arrival_margin,
                      xd=goal[0], y=goal[1])
        return FINAL, target, list(range(lo, min(hi, lo + 2) + 1))

    @staticmethod
    def _band(goal, scale=1.0):
        """The apex band around the goal (the start apex), widened by ``scale``."""
        speed = scale * APEX_SPEED_BAND
        below, above = (scale * b for b in TERMINAL_SPEED_BAND)
        return {"xd_band": (goal[0] - speed, goal[0] + speed),
                "y_rel_min": goal[2] - scale * APEX_HEIGHT_BAND,
                "y_rel_last_min": goal[2] - scale * TERMINAL_HEIGHT_BAND,
                "xd_last_band": (goal[0] - below, goal[0] + above)}

    def _shifted(self, N, terminal, target):
        """The previous plan moved on by one step, as a start for N steps."""
        prev = self.previous
        if prev is None or prev.N - 1 not in (N - 1, N) or prev.N == 1:
            return None
        Wp = prev.w.reshape(prev.N, NV)
        W = np.empty((N, NV))
        W[:prev.N - 1] = Wp[1:]
        if prev.N == N:
            # one step more, as long as the last one
            step = Wp[-1, X] - (Wp[-2, X] if prev.N > 2 else Wp[-1, X] - 1.3)
            W[-1] = Wp[-1]
            W[-1, X] += step
            W[-1, XC] += step
        if terminal == RECEDING:
            W[-1, X] = target["x"]
        else:
            W[-1, X] = max(W[-1, X], target["x"])
            W[-1, XD], W[-1, Y] = target["xd"], target["y"]
        return W.reshape(-1)

    def plan(self, z0, view, length, goal, backoff=None):
        """Solve every start for every N and return the usable candidates.

        ``backoff``: (first, later) foothold back-off for this replan
        (``planner/tightening.py``); default the options' fixed one."""
        t0 = time.perf_counter()
        z0 = np.asarray(z0, dtype=float)
        backoff = self.options.foothold_backoff if backoff is None else backoff
        terminal, target, Ns = self.problems(z0, view, length, goal)
        plan = Plan(candidates=[])
        self._solve_all(plan, z0, view, terminal, target, Ns, goal, length, backoff)
        if not plan.candidates and terminal == FINAL and z0[0] + self.horizon < length:
            # The early final window (FINAL_EARLY) is a policy too: where no
            # final plan fits from here, plan the preview instead, until it
            # reaches D. Whether the window has opened can turn on a
            # millimetre: on stairs seed 5 the exact-map planner's apex at
            # x = 17.001 opened it, no final plan fitted, and the near miss
            # it fell back on cost 0.2 more energy than the surrogate
            # planner's receding plan from x = 17.000 (MCOT +11 %).
            terminal, target, Ns = self.problems(z0, view, length, goal, final_early=False)
            self._solve_all(plan, z0, view, terminal, target, Ns, goal, length, backoff)
            plan.final_deferred = True
        if not plan.candidates:
            # The apex band is a policy, not physics: when no plan keeps to
            # it, solve once more in a wider band before falling back on near
            # misses. (Dropping the band altogether lets the plan buy
            # feasibility now with fast, low apexes that strand the hopper a
            # few steps later.)
            relaxed = dict(target, **self._band(goal, RELAXED_BAND_SCALE))
            self._solve_all(plan, z0, view, terminal, relaxed, Ns, goal, length, backoff)
            plan.relaxed = bool(plan.candidates)
        plan.candidates.sort(key=lambda c: c.f)
        if not plan.candidates and plan.tried:
            # Nothing met the constraints: fall back on the nearest misses.
            # Only their first step is used, and only if it passes the exact
            # check; the next replan starts again from the real state.
            plan.fallback = True
            plan.candidates = sorted(plan.tried, key=lambda c: c.max_violation)[:FALLBACK_CANDIDATES]
        plan.time_s = time.perf_counter() - t0
        return plan

    def _solve_all(self, plan, z0, view, terminal, target, Ns, goal, length, backoff):
        """Every start of every N; usable solutions go to plan.candidates."""
        cut = view.length if view.length < length else np.inf   # the preview's end
        v_range = (max(self.model.domain_low[1], self.options.touchdown_speed_min),
                   self.model.domain_high[1])
        final_state = (goal[0], goal[1]) if terminal == FINAL else None
        regs = regions.Regions(view)
        starts = []      # (N, sequence, start point, warm)
        for N in Ns:
            seqs = regs.sequences(z0, N, target["x"], self.limits, v_range)
            if not seqs:
                continue
            w_shift = self._shifted(N, terminal, target)
            warm_seq = (regs.sequence_of(w_shift.reshape(N, NV)[:, XC])
                        if w_shift is not None else None)
            starts += [(N, seq, w_shift, True) if seq == warm_seq else
                       (N, seq, regs.cold_start(z0, N, target["x"], r, v_range, final_state),
                        False)
                       for seq, r in seqs]
        # The larger N first, and within an N the warm start (the shifted
        # last plan): the first usable plan bounds the later starts' costs
        # (DOMINANCE_MARGIN), and of the 422 replans of seeds 0-9 that
        # solve two N, the larger N's plan is the cheaper in 403. On all
        # 450 terrains (seeds 0-149), against the warm start first whatever
        # its N: all arrive, SQP iterations per replan -6.5 %, 7 runs' MCOT
        # moved by more than 0.1 % (on stones: mean +0.07 %).
        starts.sort(key=lambda s: (-s[0], not s[3]))
        targeted = set()   # the NLPs whose apex, view and target are set
        best = min((c.f for c in plan.candidates), default=None)   # the cheapest so far
        for N, seq, w_start, warm in starts:
            nlp, solver = self.solver(N, terminal)
            if N not in targeted:
                nlp.set_target(z0, view, target)
                targeted.add(N)
            nlp.set_start(regs.start_bounds(seq, z0[0], backoff, cut))  # (solve clips w_start)
            if not warm:
                solver.reset_hessian()
            solver.max_iter, solver.abandon, solver.stall_iterations = (
                BUDGET_WITH_PLAN if plan.candidates else BUDGET_FIRST)
            solver.cost_bound = None if best is None else best + DOMINANCE_MARGIN * abs(best)
            solver.cost_ceiling = (None if best is None else
                                   best + UNPROMISING_MARGIN * abs(best))
            res = solver.solve(w_start)
            plan.solves += 1
            plan.iterations += res.iterations
            plan.qp_iterations += res.qp_iterations
            plan.osqp_solves += res.osqp_solves
            cand = Candidate(N, terminal, seq, res.x, float(res.f), res.status,
                             res.iterations, float(res.max_violation), warm)
            plan.tried.append(cand)
            if cand.usable:
                plan.candidates.append(cand)
                best = cand.f if best is None else min(best, cand.f)

    def unpack(self, cand, z0):
        """Controls (N,3), footholds (N,), apexes (N+1,3) of a candidate."""
        W = cand.w.reshape(cand.N, NV)
        return W[:, 0:3].copy(), W[:, XC].copy(), np.vstack([z0, W[:, X:Y + 1]])
